"""A human-readable summary of an ISMRMRD file (``mocorecon info``)."""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np

from .reader import _centre, _check_options, _idx, _limit_pair, _open_h5, _resolve_sign, _scan

# ============================================================================ summary


def _fmt_vec(v: Sequence[float] | np.ndarray, digits: int = 4) -> str:
    return "(" + ", ".join(f"{float(a):.{digits}f}" for a in v) + ")"


def _fmt3(v: np.ndarray, fmt: str = "g") -> str:
    return " x ".join(format(float(a) if fmt != "d" else int(a), fmt) for a in v)


def summarize_ismrmrd(
    path: str | os.PathLike[str],
    *,
    tick_s: float = 2.5e-3,
    kspace_sign: str = "auto",
    dataset: str = "dataset",
) -> str:
    """Human-readable multi-line summary of an ISMRMRD file (for ``mocorecon info``).

    Only the XML header and the acquisition headers are read (no samples), read-only.

    Parameters
    ----------
    path : str or os.PathLike
        ISMRMRD HDF5 file.
    tick_s : float, optional
        Time-stamp tick, s (default 2.5 ms).
    kspace_sign : {"auto", "ismrmrd", "conjugate"}, optional
        Used only to report which sign step reading would apply.
    dataset : str, optional
        HDF5 group name (default ``"dataset"``).

    Returns
    -------
    str
        Lines: matrices and FOVs (mm), readout oversampling, trajectory, vendor and sign step,
        patient position, coils, readout counts by flag, samples and ``center_sample``, encoding
        limits and centres, slices (with per-slice positions for 2D), counters, first-readout
        geometry (patient LPS), time span (s), calibration and noise readouts, and any notes.

    Raises
    ------
    InputError, ConfigError
        As :func:`read_ismrmrd`.
    """
    _check_options(kspace_sign, tick_s)
    tick_s = float(tick_s)
    src = os.fspath(path)
    with _open_h5(src) as f:
        scan, _ = _scan(src, f, dataset, tick_s)
    hd = scan.header
    rows = np.flatnonzero(scan.img)
    h = scan.heads[rows]
    notes = list(scan.notes)
    center_e1 = _centre(hd, "kspace_encoding_step_1", 1, src, notes)
    center_e2 = _centre(hd, "kspace_encoding_step_2", 2, src, notes)
    e1, e2, sl = _idx(h, "kspace_encode_step_1"), _idx(h, "kspace_encode_step_2"), _idx(h, "slice")
    is_3d = bool(hd.encoded_matrix[2] > 1)
    sign = _resolve_sign(kspace_sign, hd.vendor)
    t = scan.time_all_s[rows]
    os_factor = hd.encoded_fov_mm[0] / hd.recon_fov_mm[0]

    lines = [f"ISMRMRD file: {src}"]
    lines.append(f"  acquisitions: {scan.n_acq} in /{dataset}/data")
    lines.append(
        f"  encoded matrix: {_fmt3(hd.encoded_matrix, 'd')}, FOV {_fmt3(hd.encoded_fov_mm)} mm"
    )
    lines.append(
        f"  recon matrix:   {_fmt3(hd.recon_matrix, 'd')}, FOV {_fmt3(hd.recon_fov_mm)} mm"
    )
    lines.append(f"  readout oversampling: {os_factor:.3g} (encoded / recon FOV in x)")
    lines.append(f"  trajectory: {hd.trajectory}, {'3D' if is_3d else '2D'}")
    lines.append(
        f"  vendor: {hd.vendor or '(none)'}; k-space sign on reading ({kspace_sign}): {sign}"
    )
    lines.append(f"  patient position: {hd.patient_position or '(none)'}")
    rc = f" (header receiverChannels {hd.receiver_channels})" if hd.receiver_channels else ""
    lines.append(f"  coils: {scan.n_coils}{rc}")
    lines.append(f"  imaging readouts: {rows.size} of {scan.n_acq} acquisitions")
    lines.append(
        "  counts by flag: " + ", ".join(f"{k} {v}" for k, v in scan.counts.items())
    )
    cs = scan.center_sample
    cs_text = str(int(cs[0])) if np.all(cs == cs[0]) else f"{int(cs.min())}..{int(cs.max())}"
    discard = (
        f" (after discard_pre {scan.discard_pre}, discard_post {scan.discard_post})"
        if scan.discard_pre or scan.discard_post else ""
    )
    lines.append(f"  samples per readout: {scan.n_samples}{discard}, center_sample {cs_text}")
    e1l = _limit_pair(hd, "kspace_encoding_step_1", e1)
    e2l = _limit_pair(hd, "kspace_encoding_step_2", e2)
    sll = _limit_pair(hd, "slice", sl)
    lines.append(
        f"  encoding limits: e1 {e1l[0]}..{e1l[1]} (centre {center_e1}), "
        f"e2 {e2l[0]}..{e2l[1]} (centre {center_e2}), slice {sll[0]}..{sll[1]}"
    )
    lines.append(
        f"  lines sampled: e1 {np.unique(e1).size}, e2 {np.unique(e2).size}, "
        f"readouts per (e1, e2, slice) up to "
        f"{int(np.unique(np.stack([e1, e2, sl]), axis=1, return_counts=True)[1].max())}"
    )
    slices = np.unique(sl)
    lines.append(f"  slices: {slices.size}")
    if not is_3d:
        n0 = scan.slice_dir[0]
        for s in slices:
            r = int(np.flatnonzero(sl == s)[0])
            p = scan.position[r]
            lines.append(
                f"    slice {int(s)}: position {_fmt_vec(p, 2)} mm, "
                f"{float(np.dot(p, n0)):.2f} mm along slice_dir"
            )
    counters = []
    for name in ("average", "repetition", "contrast", "phase", "set", "segment"):
        counters.append(f"{name}s {np.unique(_idx(h, name)).size}")
    lines.append("  " + ", ".join(counters))
    lines.append("  geometry of the first imaging readout (patient LPS):")
    lines.append(f"    read_dir  {_fmt_vec(scan.read_dir[0])}")
    lines.append(f"    phase_dir {_fmt_vec(scan.phase_dir[0])}")
    lines.append(f"    slice_dir {_fmt_vec(scan.slice_dir[0])}")
    lines.append(f"    position  {_fmt_vec(scan.position[0], 2)} mm")
    if scan.has_timestamps:
        lines.append(
            f"  time span: {float(t.max() - t.min()):.3f} s (tick {tick_s * 1e3:g} ms, first "
            f"readout at {float(t[0]):.3f} s)"
        )
    else:
        lines.append("  time span: no time stamps (all zero)")
    lines.append(f"  calibration-only readouts: {int(scan.cal.sum())}")
    n_noise = int(scan.noise.sum())
    if n_noise:
        ns_noise = int(scan.heads[scan.noise]["number_of_samples"].astype(np.int64).sum())
        lines.append(f"  noise readouts: {n_noise} ({ns_noise} samples per coil)")
    else:
        lines.append("  noise readouts: 0")
    for msg in notes:
        lines.append(f"  note: {msg}")
    return "\n".join(lines)

