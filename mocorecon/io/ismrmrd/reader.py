"""Read ISMRMRD HDF5 raw data into :class:`~mocorecon.io.rawdata.RawData` (read-only)."""

from __future__ import annotations

import math
import os
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from ...errors import ConfigError, InputError
from ..rawdata import RawData
from .flags import (
    _CHUNK_BYTES,
    _DAY_S,
    _IS_FLAGS,
    _MIDNIGHT_JUMP_S,
    _ORTHO_TOL,
    _UNIT_TOL,
    KSPACE_SIGN_OPTIONS,
    SKIPPED_FLAGS,
    _has,
    _one_line,
)
from .header import _Header, _parse_header

# ============================================================================ file access


def _open_h5(src: str) -> h5py.File:
    """Open ``src`` read-only, with one-line InputErrors for the usual failures."""
    p = Path(src)
    if not p.exists():
        raise InputError(f"{src}: file not found")
    if p.is_dir():
        raise InputError(f"{src}: is a folder, not an ISMRMRD file")
    try:
        with open(p, "rb") as fh:
            fh.read(8)
    except OSError as exc:
        raise InputError(f"{src}: cannot read ({exc.strerror or _one_line(exc)})") from None
    try:
        is_hdf5 = h5py.is_hdf5(src)
    except OSError:
        is_hdf5 = False
    if not is_hdf5:
        raise InputError(f"{src}: not an HDF5 file (ISMRMRD raw data are HDF5)")
    try:
        return h5py.File(src, "r")
    except OSError as exc:
        if "lock" in str(exc).lower():  # read-only media or NFS without locking support
            try:
                return h5py.File(src, "r", locking=False)
            except (OSError, TypeError, ValueError):
                pass
        raise InputError(f"{src}: unreadable HDF5 file ({_one_line(exc)})") from None


def _read_xml(src: str, group: h5py.Group, dataset: str) -> str:
    if "xml" not in group:
        raise InputError(f"{src}: /{dataset}/xml missing (no ISMRMRD header)")
    try:
        value = group["xml"][()]
        if isinstance(value, np.ndarray):
            value = value.reshape(-1)[0]
    except Exception as exc:  # any h5py failure is an unreadable header
        raise InputError(f"{src}: /{dataset}/xml: unreadable ({_one_line(exc)})") from None
    if isinstance(value, bytes):
        value = value.decode("utf-8", errors="replace")
    return str(value)


def _acq_table(src: str, group: h5py.Group, dataset: str) -> h5py.Dataset:
    if "data" not in group:
        raise InputError(f"{src}: /{dataset}/data missing (no acquisitions)")
    table = group["data"]
    names = table.dtype.names if isinstance(table, h5py.Dataset) else None
    if not names or not {"head", "data"} <= set(names):
        raise InputError(
            f"{src}: /{dataset}/data is not an ISMRMRD acquisition table "
            f"(fields: {', '.join(names) if names else 'none'})"
        )
    if table.ndim != 1 or table.shape[0] == 0:
        raise InputError(f"{src}: /{dataset}/data: no acquisitions")
    head_names = table.dtype["head"].names or ()
    needed = ("flags", "number_of_samples", "active_channels", "center_sample",
              "acquisition_time_stamp", "position", "read_dir", "phase_dir", "slice_dir", "idx")
    missing = [n for n in needed if n not in head_names]
    if missing:
        raise InputError(
            f"{src}: /{dataset}/data: acquisition header lacks {', '.join(missing)}"
        )
    return table


# ============================================================================ scan


@dataclass
class _Scan:
    """Everything the reader and the summary learn from the headers, before any sample."""

    src: str
    dataset: str
    xml: str
    header: _Header
    heads: np.ndarray
    n_acq: int
    img: np.ndarray
    cal: np.ndarray
    noise: np.ndarray
    counts: dict[str, int]
    time_all_s: np.ndarray
    notes: list[str]
    n_coils: int
    n_samples_raw: int
    discard_pre: int
    discard_post: int
    traj_dims: int
    center_sample: np.ndarray
    read_dir: np.ndarray
    phase_dir: np.ndarray
    slice_dir: np.ndarray
    position: np.ndarray
    has_timestamps: bool

    @property
    def n_samples(self) -> int:
        return self.n_samples_raw - self.discard_pre - self.discard_post


def _idx(heads: np.ndarray, name: str) -> np.ndarray:
    return heads["idx"][name].astype(np.int64)


def _first_mismatch(values: np.ndarray, rows: np.ndarray) -> tuple[int, int] | None:
    """(file row, value) of the first entry of ``values`` differing from ``values[0]``."""
    bad = np.flatnonzero(values != values[0])
    if bad.size == 0:
        return None
    return int(rows[bad[0]]), int(values[bad[0]])


def _geometry(
    src: str, heads: np.ndarray, rows: np.ndarray, notes: list[str]
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Direction cosines and positions (float64, patient LPS) of the rows ``rows``."""
    read = heads["read_dir"].astype(np.float64)
    phase = heads["phase_dir"].astype(np.float64)
    sl = heads["slice_dir"].astype(np.float64)
    pos = heads["position"].astype(np.float64)
    for name, arr in (("read_dir", read), ("phase_dir", phase), ("slice_dir", sl),
                      ("position", pos)):
        bad = np.flatnonzero(~np.all(np.isfinite(arr), axis=1))
        if bad.size:
            raise InputError(f"{src}: acquisition {rows[bad[0]]}: {name} is not finite")
    all_zero = ~(np.any(read != 0, axis=1) | np.any(phase != 0, axis=1) | np.any(sl != 0, axis=1))
    if np.any(all_zero):
        notes.append(
            f"{src}: all-zero direction cosines; assuming identity orientation "
            f"(read=(1,0,0), phase=(0,1,0), slice=(0,0,1)) for {int(all_zero.sum())} of "
            f"{rows.size} imaging readouts"
        )
        read[all_zero] = (1.0, 0.0, 0.0)
        phase[all_zero] = (0.0, 1.0, 0.0)
        sl[all_zero] = (0.0, 0.0, 1.0)
    for name, arr in (("read_dir", read), ("phase_dir", phase), ("slice_dir", sl)):
        norm = np.linalg.norm(arr, axis=1)
        bad = np.flatnonzero(np.abs(norm - 1.0) > _UNIT_TOL)
        if bad.size:
            raise InputError(
                f"{src}: acquisition {rows[bad[0]]}: {name} has length {norm[bad[0]]:.4g}, "
                "not a unit vector"
            )
    for (na, a), (nb, b) in ((("read_dir", read), ("phase_dir", phase)),
                             (("read_dir", read), ("slice_dir", sl)),
                             (("phase_dir", phase), ("slice_dir", sl))):
        dot = np.abs(np.sum(a * b, axis=1))
        bad = np.flatnonzero(dot > _ORTHO_TOL)
        if bad.size:
            raise InputError(
                f"{src}: acquisition {rows[bad[0]]}: {na} and {nb} are not orthogonal "
                f"(|dot| {dot[bad[0]]:.3g})"
            )
    return read, phase, sl, pos


def _times(src: str, stamps: np.ndarray, tick_s: float, notes: list[str]) -> np.ndarray:
    """Scanner time, float64 s, of every acquisition in file order (midnight wraps unwrapped)."""
    t = stamps.astype(np.float64) * tick_s
    if t.size > 1:
        jumps = np.diff(t) < -_MIDNIGHT_JUMP_S
        if np.any(jumps):
            first = int(np.flatnonzero(jumps)[0]) + 1
            notes.append(
                f"{src}: acquisition_time_stamp wraps around (midnight) at acquisition {first}; "
                "added 24 h to the later time stamps"
            )
            t[1:] += np.cumsum(jumps) * _DAY_S
    return t


#: Imaging readouts with encode indices outside the header's limits: above this fraction the
#: file is refused, below it they are dropped with a warning.
MAX_OUTSIDE_LIMITS_FRACTION = 0.01


def _drop_outside_limits(src: str, header: _Header, heads: np.ndarray, img: np.ndarray,
                         notes: list[str], counts: dict[str, int]) -> np.ndarray:
    """Imaging rows whose ``kspace_encode_step_1``/``_2`` lie outside ``encodingLimits``: an
    error when they are more than 1% of the imaging readouts, else dropped with a note that
    names the first acquisition, the field and the count. Returns the new imaging mask."""
    rows = np.flatnonzero(img)
    if rows.size == 0:
        return img
    outside = np.zeros(rows.size, dtype=bool)
    first: tuple[int, str, int, int | None, int | None] | None = None
    for idx_name, lim_name in (("kspace_encode_step_1", "kspace_encoding_step_1"),
                               ("kspace_encode_step_2", "kspace_encoding_step_2")):
        lo, hi, _ = header.limits.get(lim_name, (None, None, None))
        if lo is None and hi is None:
            continue
        v = heads["idx"][idx_name][rows].astype(np.int64)
        bad = np.zeros(rows.size, dtype=bool)
        if lo is not None:
            bad |= v < lo
        if hi is not None:
            bad |= v > hi
        if bad.any():
            j = int(np.flatnonzero(bad)[0])
            if first is None or rows[j] < first[0]:
                first = (int(rows[j]), idx_name, int(v[j]), lo, hi)
        outside |= bad
    n = int(outside.sum())
    if n == 0 or first is None:
        return img
    acq, idx_name, value, lo, hi = first
    what = (f"acquisition {acq}: idx.{idx_name} {value} is outside encoding[0].encodingLimits "
            f"[{lo}, {hi}]; {n} of {rows.size} imaging readouts are outside the limits")
    if n > MAX_OUTSIDE_LIMITS_FRACTION * rows.size:
        raise InputError(f"{src}: {what} (more than {MAX_OUTSIDE_LIMITS_FRACTION:.0%}: the header or the "
                         "indices are wrong)")
    notes.append(f"{src}: {what}; dropped them")
    counts["outside_limits"] = n
    img = img.copy()
    img[rows[outside]] = False
    return img


def _scan(src: str, f: h5py.File, dataset: str, tick_s: float) -> tuple[_Scan, h5py.Dataset]:
    if dataset not in f or not isinstance(f[dataset], h5py.Group):
        top = ", ".join(sorted(f.keys())) or "nothing"
        raise InputError(f"{src}: no '/{dataset}' group (top level holds: {top})")
    group = f[dataset]
    xml_text = _read_xml(src, group, dataset)
    header = _parse_header(src, xml_text)
    table = _acq_table(src, group, dataset)
    try:
        heads = table.fields("head")[()]
    except Exception as exc:  # h5py failure: unreadable table
        raise InputError(
            f"{src}: /{dataset}/data: unreadable acquisition headers ({_one_line(exc)})"
        ) from None
    n_acq = int(heads.shape[0])
    notes = list(header.notes)
    flags = heads["flags"].astype(np.uint64)

    counts: dict[str, int] = {"total": n_acq}
    for name in _IS_FLAGS:
        c = int(np.count_nonzero(_has(flags, name)))
        if c:
            counts[name] = c

    noise = _has(flags, "ACQ_IS_NOISE_MEASUREMENT")
    skip = np.zeros(n_acq, dtype=bool)
    for name in SKIPPED_FLAGS:
        if name in _IS_FLAGS:
            skip |= _has(flags, name)
    skip &= ~noise
    cal_only = _has(flags, "ACQ_IS_PARALLEL_CALIBRATION") & ~_has(
        flags, "ACQ_IS_PARALLEL_CALIBRATION_AND_IMAGING"
    )
    rest = ~(noise | skip)
    enc_ref = heads["encoding_space_ref"].astype(np.int64) if "encoding_space_ref" in (
        heads.dtype.names or ()
    ) else np.zeros(n_acq, dtype=np.int64)
    other_enc = rest & (enc_ref != 0)
    if np.any(other_enc):
        notes.append(
            f"{src}: {int(other_enc.sum())} acquisitions of encoding_space_ref != 0 skipped "
            "(only encoding 0 is read)"
        )
        counts["other_encoding"] = int(other_enc.sum())
    cal = rest & cal_only & ~other_enc
    img = rest & ~cal_only & ~other_enc
    img = _drop_outside_limits(src, header, heads, img, notes, counts)
    counts["imaging"] = int(img.sum())
    counts["calibration"] = int(cal.sum())
    counts["noise"] = int(noise.sum())
    counts["skipped"] = int(n_acq - img.sum() - cal.sum() - noise.sum())

    if not np.any(img):
        others = ", ".join(f"{k} {v}" for k, v in counts.items() if k not in ("total", "imaging"))
        raise InputError(
            f"{src}: no imaging acquisitions among {n_acq} ({others or 'none flagged'})"
        )

    rows = np.flatnonzero(img)
    h = heads[rows]
    ns = h["number_of_samples"].astype(np.int64)
    nc = h["active_channels"].astype(np.int64)
    for name, vals in (("number_of_samples", ns), ("active_channels", nc)):
        bad = np.flatnonzero(vals <= 0)
        if bad.size:
            raise InputError(f"{src}: acquisition {rows[bad[0]]}: {name} {vals[bad[0]]}")
    for name, vals in (("number_of_samples", ns), ("active_channels", nc)):
        mm = _first_mismatch(vals, rows)
        if mm is not None:
            raise InputError(
                f"{src}: acquisition {mm[0]}: {name} {mm[1]} differs from {vals[0]} of "
                f"acquisition {rows[0]} (imaging readouts must agree)"
            )
    dp = h["discard_pre"].astype(np.int64) if "discard_pre" in h.dtype.names else 0 * ns
    dq = h["discard_post"].astype(np.int64) if "discard_post" in h.dtype.names else 0 * ns
    for name, vals in (("discard_pre", dp), ("discard_post", dq)):
        mm = _first_mismatch(vals, rows)
        if mm is not None:
            raise InputError(
                f"{src}: acquisition {mm[0]}: {name} {mm[1]} differs from {vals[0]} of "
                f"acquisition {rows[0]} (imaging readouts must agree)"
            )
    n_samples = int(ns[0] - dp[0] - dq[0])
    if n_samples <= 0:
        raise InputError(
            f"{src}: acquisition {rows[0]}: discard_pre {dp[0]} + discard_post {dq[0]} leave "
            f"no samples of number_of_samples {ns[0]}"
        )
    td = h["trajectory_dimensions"].astype(np.int64) if (
        "trajectory_dimensions" in h.dtype.names
    ) else 0 * ns
    mm = _first_mismatch(td, rows)
    if mm is not None:
        raise InputError(
            f"{src}: acquisition {mm[0]}: trajectory_dimensions {mm[1]} differs from {td[0]} of "
            f"acquisition {rows[0]}"
        )

    center = h["center_sample"].astype(np.int64) - dp
    bad = np.flatnonzero((center < 0) | (center >= n_samples))
    if bad.size:
        raise InputError(
            f"{src}: acquisition {rows[bad[0]]}: center_sample {center[bad[0]] + dp[bad[0]]} "
            f"outside the {n_samples} kept samples (discard_pre {dp[bad[0]]})"
        )
    if header.trajectory == "cartesian" and n_samples > 1 and np.all(center == 0):
        notes.append(
            f"{src}: center_sample is 0 on every imaging readout; assuming a symmetric echo, "
            f"center_sample {n_samples // 2}"
        )
        center = np.full_like(center, n_samples // 2)

    # Calibration readouts must fit the imaging layout to be stacked.
    if np.any(cal):
        crow = np.flatnonzero(cal)
        ch = heads[crow]
        same = (
            (ch["number_of_samples"].astype(np.int64) == ns[0])
            & (ch["active_channels"].astype(np.int64) == nc[0])
            & (ch["discard_pre"].astype(np.int64) == dp[0])
            & (ch["discard_post"].astype(np.int64) == dq[0])
        )
        if not np.all(same):
            first = int(crow[np.flatnonzero(~same)[0]])
            notes.append(
                f"{src}: calibration readouts (e.g. acquisition {first}) differ from the imaging "
                "readouts in samples or channels; calibration data ignored"
            )
            cal = np.zeros_like(cal)
    if np.any(noise):
        nrow = np.flatnonzero(noise)
        nch = heads[nrow]["active_channels"].astype(np.int64)
        if np.any(nch != nc[0]):
            first = int(nrow[np.flatnonzero(nch != nc[0])[0]])
            notes.append(
                f"{src}: noise acquisition {first} has active_channels "
                f"{int(heads[first]['active_channels'])}, imaging {nc[0]}; noise data ignored"
            )
            noise = np.zeros_like(noise)

    read, phase, sl, pos = _geometry(src, h, rows, notes)
    time_all = _times(src, heads["acquisition_time_stamp"], tick_s, notes)
    has_ts = bool(np.any(h["acquisition_time_stamp"] != 0))
    if not has_ts:
        notes.append(
            f"{src}: every acquisition_time_stamp of the imaging readouts is 0; time_s is all "
            "zeros (has_timestamps=False)"
        )
    if "ACQ_IS_REVERSE" in counts and np.any(_has(flags[rows], "ACQ_IS_REVERSE")):
        notes.append(
            f"{src}: {int(np.count_nonzero(_has(flags[rows], 'ACQ_IS_REVERSE')))} imaging "
            "readouts flagged ACQ_IS_REVERSE are kept in stored sample order"
        )

    scan = _Scan(
        src=src, dataset=dataset, xml=xml_text, header=header, heads=heads, n_acq=n_acq,
        img=img, cal=cal, noise=noise, counts=counts, time_all_s=time_all, notes=notes,
        n_coils=int(nc[0]), n_samples_raw=int(ns[0]), discard_pre=int(dp[0]),
        discard_post=int(dq[0]), traj_dims=int(td[0]), center_sample=center, read_dir=read,
        phase_dir=phase, slice_dir=sl, position=pos, has_timestamps=has_ts,
    )
    return scan, table


# ============================================================================ reader


def _check_options(kspace_sign: str, tick_s: float) -> None:
    if kspace_sign not in KSPACE_SIGN_OPTIONS:
        raise ConfigError(
            f"kspace_sign: {kspace_sign!r} is not one of {', '.join(KSPACE_SIGN_OPTIONS)}"
        )
    try:
        ok = math.isfinite(float(tick_s)) and float(tick_s) > 0
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ConfigError(f"tick_s: {tick_s!r} must be a positive number of seconds")


def _resolve_sign(kspace_sign: str, vendor: str) -> str:
    if kspace_sign == "auto":
        return "conjugate" if "SIEMENS" in vendor.upper() else "ismrmrd"
    return kspace_sign


def _gather(scan: _Scan, table: h5py.Dataset) -> dict[str, Any]:
    """Read the sample arrays of imaging, calibration and noise rows, in bounded chunks."""
    src = scan.src
    c, ns_raw, n = scan.n_coils, scan.n_samples_raw, scan.n_samples
    lo, hi = scan.discard_pre, ns_raw - scan.discard_post
    expected = 2 * c * ns_raw
    img_rows = np.flatnonzero(scan.img)
    cal_rows = np.flatnonzero(scan.cal)
    noise_rows = np.flatnonzero(scan.noise)
    kspace = np.empty((img_rows.size, c, n), dtype=np.complex64)
    calib = np.empty((cal_rows.size, c, n), dtype=np.complex64) if cal_rows.size else None
    traj = (
        np.empty((img_rows.size, n, scan.traj_dims), dtype=np.float32)
        if scan.traj_dims > 0 and "traj" in (table.dtype.names or ())
        else None
    )
    noise_parts: list[np.ndarray] = []
    img_pos = np.cumsum(scan.img) - 1
    cal_pos = np.cumsum(scan.cal) - 1
    wanted = scan.img | scan.cal | scan.noise
    heads = scan.heads

    step = max(1, _CHUNK_BYTES // max(1, 8 * c * ns_raw))
    for start in range(0, scan.n_acq, step):
        stop = min(scan.n_acq, start + step)
        sel = np.flatnonzero(wanted[start:stop])
        if sel.size == 0:
            continue
        try:
            objs = table.fields("data")[start:stop]
            tobjs = table.fields("traj")[start:stop] if traj is not None else None
        except Exception as exc:  # h5py failure: unreadable samples
            raise InputError(
                f"{src}: acquisitions {start}..{stop - 1}: unreadable samples ({_one_line(exc)})"
            ) from None
        for kind, mask, pos_map, out in (("img", scan.img, img_pos, kspace),
                                         ("cal", scan.cal, cal_pos, calib)):
            rows = np.flatnonzero(mask[start:stop])
            if rows.size == 0 or out is None:
                continue
            lens = np.fromiter((np.size(objs[j]) for j in rows), dtype=np.int64, count=rows.size)
            bad = np.flatnonzero(lens != expected)
            if bad.size:
                raise InputError(
                    f"{src}: acquisition {start + rows[bad[0]]}: data holds {lens[bad[0]]} floats, "
                    f"expected 2 x active_channels x number_of_samples = {expected}"
                )
            block = np.stack([np.asarray(objs[j], dtype=np.float32) for j in rows])
            block = block.view(np.complex64).reshape(rows.size, c, ns_raw)[:, :, lo:hi]
            finite = np.all(np.isfinite(block), axis=(1, 2))
            if not np.all(finite):
                first = start + rows[np.flatnonzero(~finite)[0]]
                raise InputError(f"{src}: acquisition {first}: non-finite k-space samples")
            out[pos_map[start + rows]] = block
            if kind == "img" and traj is not None and tobjs is not None:
                tl = np.fromiter((np.size(tobjs[j]) for j in rows), dtype=np.int64,
                                 count=rows.size)
                tbad = np.flatnonzero(tl != ns_raw * scan.traj_dims)
                if tbad.size:
                    raise InputError(
                        f"{src}: acquisition {start + rows[tbad[0]]}: traj holds "
                        f"{tl[tbad[0]]} floats, expected number_of_samples x "
                        f"trajectory_dimensions = {ns_raw * scan.traj_dims}"
                    )
                tblock = np.stack([np.asarray(tobjs[j], dtype=np.float32) for j in rows])
                traj[pos_map[start + rows]] = tblock.reshape(rows.size, ns_raw,
                                                             scan.traj_dims)[:, lo:hi]
        for j in np.flatnonzero(scan.noise[start:stop]):
            i = start + j
            hd = heads[i]
            nsn = int(hd["number_of_samples"])
            arr = np.asarray(objs[j], dtype=np.float32)
            if arr.size != 2 * c * nsn:
                raise InputError(
                    f"{src}: acquisition {i}: data holds {arr.size} floats, expected 2 x "
                    f"active_channels x number_of_samples = {2 * c * nsn}"
                )
            a, b = int(hd["discard_pre"]), nsn - int(hd["discard_post"])
            part = arr.view(np.complex64).reshape(c, nsn)[:, a:max(a, b)].T
            if not np.all(np.isfinite(part)):
                raise InputError(f"{src}: acquisition {i}: non-finite noise samples")
            noise_parts.append(part)
    noise = np.concatenate(noise_parts, axis=0).astype(np.complex64) if noise_parts else None
    if noise is not None and noise.shape[0] == 0:
        noise = None
    if noise_rows.size == 0:
        noise = None
    return {"kspace": kspace, "calib": calib, "noise": noise, "traj": traj}


def _limit_pair(
    header: _Header, name: str, data: np.ndarray
) -> tuple[int, int]:
    lo, hi, _ = header.limits.get(name, (None, None, None))
    if lo is None:
        lo = int(data.min())
    if hi is None:
        hi = int(data.max())
    return (int(lo), int(hi))


def _centre(header: _Header, name: str, axis: int, src: str, notes: list[str]) -> int:
    _, _, centre = header.limits.get(name, (None, None, None))
    if centre is not None:
        return int(centre)
    size = int(header.encoded_matrix[axis])
    if size > 1:
        notes.append(
            f"{src}: header: encoding[0].encodingLimits.{name}.center missing; assuming "
            f"{size // 2} (encoded matrix {size})"
        )
        return size // 2
    return 0


def read_ismrmrd(
    path: str | os.PathLike[str],
    *,
    tick_s: float = 2.5e-3,
    kspace_sign: str = "auto",
    dataset: str = "dataset",
) -> RawData:
    """Read the imaging readouts of an ISMRMRD HDF5 file, read-only.

    Parameters
    ----------
    path : str or os.PathLike
        ISMRMRD HDF5 file. It is opened with ``h5py`` in mode ``"r"`` and never modified.
    tick_s : float, optional
        Length of one ``acquisition_time_stamp`` tick, s (default 2.5 ms, the Siemens tick).
    kspace_sign : {"auto", "ismrmrd", "conjugate"}, optional
        ``"auto"`` conjugates the samples when ``systemVendor`` contains ``SIEMENS``;
        ``"ismrmrd"`` never conjugates; ``"conjugate"`` always does (DESIGN section 5).
    dataset : str, optional
        Name of the HDF5 group holding ``xml`` and ``data`` (default ``"dataset"``).

    Returns
    -------
    RawData
        Imaging readouts ``(n_readouts, n_coils, n_samples)`` in file order with encoding
        counters, float64 scanner times in s, patient-frame (LPS, mm) geometry, calibration and
        noise readouts, and ``encoding[0]`` of the header. See :class:`RawData`.

    Raises
    ------
    InputError
        If the file is missing, unreadable, not HDF5, lacks ``/<dataset>``, its XML header or its
        acquisitions, has no imaging readouts, or has inconsistent or malformed readouts. The
        one-line message names the file and, where it applies, the acquisition and the field.
    ConfigError
        For a ``kspace_sign`` or ``tick_s`` value that is not allowed (names the option).

    Warns
    -----
    UserWarning
        All-zero direction cosines (identity orientation assumed), all-zero time stamps
        (``has_timestamps=False``), time stamps wrapping at midnight, missing header centres,
        ``center_sample`` 0 everywhere, ignored calibration or noise readouts, other encoding
        spaces. The messages are also kept in :attr:`RawData.warnings`.

    Notes
    -----
    Header fields are read for all acquisitions at once and sliced as numpy arrays; only the
    variable-length sample arrays are gathered per row, in chunks of about 64 MiB.
    """
    _check_options(kspace_sign, tick_s)
    tick_s = float(tick_s)
    src = os.fspath(path)
    with _open_h5(src) as f:
        scan, table = _scan(src, f, dataset, tick_s)
        arrays = _gather(scan, table)

    header = scan.header
    notes = scan.notes
    sign = _resolve_sign(kspace_sign, header.vendor)
    kspace, calib, noise = arrays["kspace"], arrays["calib"], arrays["noise"]
    if sign == "conjugate":
        for arr in (kspace, calib, noise):
            if arr is not None:
                np.conjugate(arr, out=arr)

    rows = np.flatnonzero(scan.img)
    h = scan.heads[rows]
    e1, e2, sl = _idx(h, "kspace_encode_step_1"), _idx(h, "kspace_encode_step_2"), _idx(h, "slice")
    center_e1 = _centre(header, "kspace_encoding_step_1", 1, src, notes)
    center_e2 = _centre(header, "kspace_encoding_step_2", 2, src, notes)
    crow = np.flatnonzero(scan.cal)
    ch = scan.heads[crow]
    sample_time = float(h["sample_time_us"][0]) if "sample_time_us" in h.dtype.names else 0.0
    nrow = np.flatnonzero(scan.noise)
    noise_time = float(scan.heads[nrow]["sample_time_us"][0]) if (
        nrow.size and "sample_time_us" in h.dtype.names) else 0.0

    for msg in notes:
        warnings.warn(msg, UserWarning, stacklevel=2)

    return RawData(
        kspace=kspace,
        e1=e1,
        e2=e2,
        slice=sl,
        time_s=scan.time_all_s[rows],
        center_sample=scan.center_sample,
        read_dir=scan.read_dir,
        phase_dir=scan.phase_dir,
        slice_dir=scan.slice_dir,
        position=scan.position,
        encoded_matrix=header.encoded_matrix,
        encoded_fov_mm=header.encoded_fov_mm,
        recon_matrix=header.recon_matrix,
        recon_fov_mm=header.recon_fov_mm,
        center_e1=center_e1,
        center_e2=center_e2,
        average=_idx(h, "average"),
        repetition=_idx(h, "repetition"),
        contrast=_idx(h, "contrast"),
        segment=_idx(h, "segment"),
        phase=_idx(h, "phase"),
        set=_idx(h, "set"),
        flags=h["flags"].astype(np.uint64),
        acquisition_index=rows.astype(np.int64),
        calib_kspace=calib,
        calib_e1=_idx(ch, "kspace_encode_step_1") if calib is not None else None,
        calib_e2=_idx(ch, "kspace_encode_step_2") if calib is not None else None,
        calib_slice=_idx(ch, "slice") if calib is not None else None,
        calib_time_s=scan.time_all_s[crow] if calib is not None else None,
        noise=noise,
        traj=arrays["traj"],
        e1_limits=_limit_pair(header, "kspace_encoding_step_1", e1),
        e2_limits=_limit_pair(header, "kspace_encoding_step_2", e2),
        slice_limits=_limit_pair(header, "slice", sl),
        vendor=header.vendor,
        patient_position=header.patient_position,
        trajectory=header.trajectory,
        kspace_sign=sign,
        source=src,
        tick_s=tick_s,
        header_xml=scan.xml,
        counts_by_flag=dict(scan.counts),
        warnings=list(notes),
        has_timestamps=scan.has_timestamps,
        sample_time_us=sample_time,
        noise_sample_time_us=noise_time,
    )


