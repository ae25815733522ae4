"""Read, write and summarise ISMRMRD HDF5 raw data (DESIGN section 5).

File layout
-----------
An ISMRMRD file is HDF5 with a group ``/dataset`` holding ``xml`` (the XML header, one
variable-length string) and ``data``, a 1-D compound table with fields ``head`` (the 340-byte
acquisition header), ``traj`` and ``data`` (variable-length float32; ``data`` is interleaved
real/imag of shape ``(active_channels, number_of_samples)``). The reader opens the file with
``h5py`` in mode ``"r"`` (never read-write) and reads the header table in one go, so header
fields are sliced out as numpy arrays without a per-acquisition Python loop; only the
variable-length sample arrays are gathered row by row, in bounded chunks.

Which acquisitions go where
---------------------------
Flag bit ``b`` (the ``ismrmrd.ACQ_*`` constants) is set when ``flags & (1 << (b - 1))``.

- ``ACQ_IS_NOISE_MEASUREMENT``: stacked into :attr:`RawData.noise`.
- Navigator, phase-correction, dummy-scan, RT/HP feedback, surface-coil-correction and
  phase-stabilisation(-reference) acquisitions: skipped (counted in ``counts_by_flag``).
- ``ACQ_IS_PARALLEL_CALIBRATION`` without ``ACQ_IS_PARALLEL_CALIBRATION_AND_IMAGING``:
  calibration arrays only.
- Everything else whose ``encoding_space_ref`` is 0 (calibration-and-imaging lines included):
  imaging readouts in :attr:`RawData.kspace`. Acquisitions of another encoding space are skipped
  with a warning.

``discard_pre`` / ``discard_post`` samples are removed from imaging and calibration readouts
(``center_sample`` shifts by ``discard_pre``), as the ISMRMRD format defines them; readout
oversampling is kept.

Sign convention
---------------
``kspace_sign="auto"`` conjugates the samples (imaging, calibration and noise) when the header's
``systemVendor`` contains ``SIEMENS`` (any case), so that :attr:`RawData.kspace` follows the
section-3 model; ``"ismrmrd"`` never conjugates and ``"conjugate"`` always does. The step applied
is recorded in :attr:`RawData.kspace_sign`, and :func:`write_ismrmrd` undoes it, so writing what
was read reproduces the file's samples.
"""

from __future__ import annotations

import math
import os
import warnings
import xml.etree.ElementTree as ET
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import ismrmrd
import ismrmrd.xsd
import numpy as np

from mocorecon.errors import ConfigError, InputError
from mocorecon.io.atomic import atomic_output
from mocorecon.io.rawdata import RawData

__all__ = [
    "KSPACE_SIGN_OPTIONS",
    "SKIPPED_FLAGS",
    "read_ismrmrd",
    "summarize_ismrmrd",
    "write_ismrmrd",
]

#: Accepted values of the ``kspace_sign`` option.
KSPACE_SIGN_OPTIONS = ("auto", "ismrmrd", "conjugate")

#: ISMRMRD flags whose acquisitions are not imaging data and are skipped.
SKIPPED_FLAGS = (
    "ACQ_IS_NAVIGATION_DATA",
    "ACQ_IS_PHASECORR_DATA",
    "ACQ_IS_DUMMYSCAN_DATA",
    "ACQ_IS_RTFEEDBACK_DATA",
    "ACQ_IS_HPFEEDBACK_DATA",
    "ACQ_IS_SURFACECOILCORRECTIONSCAN_DATA",
    "ACQ_IS_PHASE_STABILIZATION_REFERENCE",
    "ACQ_IS_PHASE_STABILIZATION",
)

#: Every ``ACQ_IS_*`` flag of the installed ``ismrmrd`` package, name -> bit number.
_IS_FLAGS: dict[str, int] = {
    name: int(getattr(ismrmrd, name)) for name in sorted(dir(ismrmrd)) if name.startswith("ACQ_IS_")
}

_ISMRMRD_NS = "http://www.ismrm.org/ISMRMRD"
#: Placeholder proton frequency of headers written from scratch (3 T), Hz.
_DEFAULT_H1_HZ = 127_740_000
#: Bytes of k-space gathered per chunk while reading.
_CHUNK_BYTES = 64 * 2**20
#: A backwards jump of more than this between consecutive time stamps is a wrap at midnight, s.
_MIDNIGHT_JUMP_S = 43_200.0
_DAY_S = 86_400.0
#: Tolerances on direction cosines (stored as float32).
_UNIT_TOL = 1e-2
_ORTHO_TOL = 1e-2


def _bit(name: str) -> np.uint64:
    """Mask of the ISMRMRD flag ``name`` (bit ``b`` is ``1 << (b - 1)``)."""
    return np.uint64(1) << np.uint64(int(getattr(ismrmrd, name)) - 1)


def _has(flags: np.ndarray, name: str) -> np.ndarray:
    return (flags & _bit(name)) != 0


def _one_line(text: object) -> str:
    return " ".join(str(text).split())


# ============================================================================ header


@dataclass
class _Header:
    """Encoding information of ``encoding[0]`` of the XML header."""

    encoded_matrix: np.ndarray
    encoded_fov_mm: np.ndarray
    recon_matrix: np.ndarray
    recon_fov_mm: np.ndarray
    limits: dict[str, tuple[int | None, int | None, int | None]]
    trajectory: str
    vendor: str
    patient_position: str
    receiver_channels: int | None
    n_encodings: int
    notes: list[str] = field(default_factory=list)


def _local(tag: str) -> str:
    return tag.rsplit("}", 1)[-1]


def _child(elem: ET.Element | None, name: str) -> ET.Element | None:
    if elem is None:
        return None
    for c in elem:
        if _local(c.tag) == name:
            return c
    return None


def _find(elem: ET.Element | None, path: str) -> ET.Element | None:
    for name in path.split("."):
        elem = _child(elem, name)
    return elem


def _text(elem: ET.Element | None, path: str) -> str | None:
    node = _find(elem, path)
    if node is None or node.text is None:
        return None
    text = node.text.strip()
    return text or None


def _number(src: str, elem: ET.Element, path: str, label: str, kind: type) -> Any:
    """Parse the number at ``path`` below ``elem``; InputError naming ``label`` if absent/bad."""
    text = _text(elem, path)
    if text is None:
        raise InputError(f"{src}: header: {label} missing")
    try:
        value = float(text)
    except ValueError:
        raise InputError(f"{src}: header: {label} {text!r} is not a number") from None
    if not math.isfinite(value):
        raise InputError(f"{src}: header: {label} {text!r} is not finite")
    if kind is int:
        if value != round(value):
            raise InputError(f"{src}: header: {label} {text!r} is not an integer")
        return int(round(value))
    return value


def _space(src: str, enc: ET.Element, name: str) -> tuple[np.ndarray, np.ndarray]:
    space = _child(enc, name)
    if space is None:
        raise InputError(f"{src}: header: encoding[0].{name} missing")
    matrix = []
    fov = []
    for ax in "xyz":
        m = _number(src, space, f"matrixSize.{ax}", f"encoding[0].{name}.matrixSize.{ax}", int)
        if m < 1:
            raise InputError(f"{src}: header: encoding[0].{name}.matrixSize.{ax} {m} < 1")
        matrix.append(m)
        f = _number(
            src, space, f"fieldOfView_mm.{ax}", f"encoding[0].{name}.fieldOfView_mm.{ax}", float
        )
        if f <= 0:
            raise InputError(f"{src}: header: encoding[0].{name}.fieldOfView_mm.{ax} {f} <= 0")
        fov.append(f)
    return np.array(matrix, dtype=np.int64), np.array(fov, dtype=np.float64)


def _parse_header(src: str, xml_text: str) -> _Header:
    """Parse the parts of the ISMRMRD XML header that mocorecon uses (namespace-agnostic)."""
    try:
        root = ET.fromstring(xml_text)
    except ET.ParseError as exc:
        raise InputError(f"{src}: header: not valid XML ({_one_line(exc)})") from None
    encodings = [c for c in root if _local(c.tag) == "encoding"]
    if not encodings:
        raise InputError(f"{src}: header: encoding missing")
    enc = encodings[0]
    enc_matrix, enc_fov = _space(src, enc, "encodedSpace")
    rec_matrix, rec_fov = _space(src, enc, "reconSpace")
    for i, ax in enumerate("xyz"):  # the image cannot extend beyond what the encoding resolves
        if rec_fov[i] > enc_fov[i] * (1 + 1e-3):
            raise InputError(
                f"{src}: header: encoding[0].reconSpace.fieldOfView_mm.{ax} {rec_fov[i]:g} is larger than "
                f"encodedSpace.fieldOfView_mm.{ax} {enc_fov[i]:g} (the reconstructed FOV must lie within the "
                "encoded one)"
            )

    limits: dict[str, tuple[int | None, int | None, int | None]] = {}
    lim_root = _child(enc, "encodingLimits")
    for name in ("kspace_encoding_step_0", "kspace_encoding_step_1", "kspace_encoding_step_2",
                 "slice", "average", "contrast", "phase", "repetition", "set", "segment"):
        node = _child(lim_root, name)
        if node is None:
            continue
        vals: list[int | None] = []
        for part in ("minimum", "maximum", "center"):
            text = _text(node, part)
            if text is None:
                vals.append(None)
                continue
            try:
                vals.append(int(text))
            except ValueError:
                raise InputError(
                    f"{src}: header: encoding[0].encodingLimits.{name}.{part} {text!r} "
                    "is not an integer"
                ) from None
        lo, hi, centre = vals
        field_ = f"encoding[0].encodingLimits.{name}"
        if lo is not None and hi is not None and hi < lo:
            raise InputError(f"{src}: header: {field_}.maximum {hi} is below its minimum {lo}")
        if centre is not None and name.startswith("kspace_encoding_step") and (
                (lo is not None and centre < lo) or (hi is not None and centre > hi)):
            raise InputError(
                f"{src}: header: {field_}.center {centre} is outside [minimum {lo}, maximum {hi}] "
                "(the k-space centre must be one of the encoded lines)"
            )
        limits[name] = (lo, hi, centre)

    notes: list[str] = []
    trajectory = _text(enc, "trajectory")
    if trajectory is None:
        notes.append(f"{src}: header: encoding[0].trajectory missing; assuming cartesian")
        trajectory = "cartesian"
    channels_text = _text(root, "acquisitionSystemInformation.receiverChannels")
    try:
        channels = int(channels_text) if channels_text is not None else None
    except ValueError:
        channels = None
    return _Header(
        encoded_matrix=enc_matrix,
        encoded_fov_mm=enc_fov,
        recon_matrix=rec_matrix,
        recon_fov_mm=rec_fov,
        limits=limits,
        trajectory=trajectory.lower(),
        vendor=_text(root, "acquisitionSystemInformation.systemVendor") or "",
        patient_position=_text(root, "measurementInformation.patientPosition") or "",
        receiver_channels=channels,
        n_encodings=len(encodings),
        notes=notes,
    )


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


# ============================================================================ writer


def _limit(lo: int, hi: int, centre: int) -> Any:
    x = ismrmrd.xsd
    return x.limitType(minimum=int(lo), maximum=int(hi), center=int(centre))


def _space_xsd(matrix: np.ndarray, fov: np.ndarray) -> Any:
    x = ismrmrd.xsd
    return x.encodingSpaceType(
        matrixSize=x.matrixSizeType(x=int(matrix[0]), y=int(matrix[1]), z=int(matrix[2])),
        fieldOfView_mm=x.fieldOfViewMm(x=float(fov[0]), y=float(fov[1]), z=float(fov[2])),
    )


def _header_xml(raw: RawData) -> str:
    """XML header for ``raw``: its stored header (when valid) with the encoding fields updated."""
    x = ismrmrd.xsd
    hdr = None
    if raw.header_xml:
        try:
            hdr = x.CreateFromDocument(raw.header_xml)
        except Exception:  # unparsable stored header: rebuild
            hdr = None
    if hdr is None:
        hdr = x.ismrmrdHeader(
            version=2,
            experimentalConditions=x.experimentalConditionsType(
                H1resonanceFrequency_Hz=_DEFAULT_H1_HZ
            ),
        )

    def span(a: np.ndarray) -> tuple[int, int]:
        return (int(a.min()), int(a.max())) if a.size else (0, 0)

    centre_sample = int(np.median(raw.center_sample)) if raw.n_readouts else 0
    limits = x.encodingLimitsType(
        kspace_encoding_step_0=_limit(0, raw.n_samples - 1, centre_sample),
        kspace_encoding_step_1=_limit(*raw.e1_limits, raw.center_e1),
        kspace_encoding_step_2=_limit(*raw.e2_limits, raw.center_e2),
        slice=_limit(*raw.slice_limits, 0),
        average=_limit(*span(raw.average), 0),
        contrast=_limit(*span(raw.contrast), 0),
        phase=_limit(*span(raw.phase), 0),
        repetition=_limit(*span(raw.repetition), 0),
        set=_limit(*span(raw.set), 0),
        segment=_limit(*span(raw.segment), 0),
    )
    try:
        traj = x.trajectoryType(raw.trajectory.lower())
    except ValueError:
        traj = x.trajectoryType.OTHER
    encoding = x.encodingType(
        encodedSpace=_space_xsd(raw.encoded_matrix, raw.encoded_fov_mm),
        reconSpace=_space_xsd(raw.recon_matrix, raw.recon_fov_mm),
        encodingLimits=limits,
        trajectory=traj,
    )
    if hdr.encoding:
        old = hdr.encoding[0]
        encoding.trajectoryDescription = old.trajectoryDescription
        encoding.parallelImaging = old.parallelImaging
        encoding.echoTrainLength = old.echoTrainLength
        hdr.encoding[0] = encoding
    else:
        hdr.encoding = [encoding]

    if hdr.acquisitionSystemInformation is None:
        hdr.acquisitionSystemInformation = x.acquisitionSystemInformationType()
    hdr.acquisitionSystemInformation.systemVendor = raw.vendor or None
    hdr.acquisitionSystemInformation.receiverChannels = raw.n_coils
    if raw.patient_position:
        try:
            pp = x.patientPositionType(raw.patient_position)
        except ValueError:
            raise ValueError(
                f"RawData.patient_position: {raw.patient_position!r} is not an ISMRMRD patient "
                "position"
            ) from None
        if hdr.measurementInformation is None:
            hdr.measurementInformation = x.measurementInformationType(patientPosition=pp)
        else:
            hdr.measurementInformation.patientPosition = pp
    return x.ToXML(hdr)


def _channel_mask(n_coils: int) -> np.ndarray:
    mask = np.zeros(16, dtype=np.uint64)
    for c in range(min(n_coils, 16 * 64)):
        mask[c // 64] |= np.uint64(1) << np.uint64(c % 64)
    return mask


def _default_imaging_flags(raw: RawData) -> np.ndarray:
    flags = np.zeros(raw.n_readouts, dtype=np.uint64)
    for s in np.unique(raw.slice):
        rows = np.flatnonzero(raw.slice == s)
        flags[rows[0]] |= _bit("ACQ_FIRST_IN_SLICE")
        flags[rows[-1]] |= _bit("ACQ_LAST_IN_SLICE")
    if raw.n_readouts:
        flags[-1] |= _bit("ACQ_LAST_IN_MEASUREMENT")
    return flags


def _stamps(raw: RawData) -> np.ndarray:
    ticks = np.round(raw.time_s / raw.tick_s)
    if ticks.size and (ticks.min() < 0 or ticks.max() > np.iinfo(np.uint32).max):
        raise ValueError(
            "RawData.time_s: time stamps outside the uint32 range of acquisition_time_stamp "
            f"(tick {raw.tick_s} s)"
        )
    return ticks.astype(np.uint32)


def write_ismrmrd(
    path: str | os.PathLike[str],
    raw: RawData,
    *,
    extra_acquisitions: Iterable[ismrmrd.Acquisition] | None = None,
) -> Path:
    """Write ``raw`` as an ISMRMRD HDF5 file that the official ``ismrmrd`` package can read.

    Parameters
    ----------
    path : str or os.PathLike
        Output file. It is written to a temporary file in the same folder and renamed onto
        ``path`` (``os.replace``), so an existing file is replaced only by a complete one.
    raw : RawData
        Data to write. ``raw.kspace`` is in the section-3 convention; the sign step recorded in
        ``raw.kspace_sign`` is undone on writing (``"conjugate"``: the samples are conjugated
        back, as the file of a Siemens scanner holds them), so ``read_ismrmrd`` with the same
        option returns ``raw.kspace`` again.
    extra_acquisitions : iterable of ismrmrd.Acquisition, optional
        Written as they are, after all other acquisitions (navigators, dummy scans, or
        deliberately malformed readouts for tests).

    Returns
    -------
    pathlib.Path
        The output path.

    Notes
    -----
    Acquisition order: noise readouts (``ACQ_IS_NOISE_MEASUREMENT``; ``raw.noise`` cut into
    readouts of ``n_samples`` samples), then calibration readouts (``ACQ_IS_PARALLEL_CALIBRATION``,
    with the geometry of the first imaging readout of their slice), then the imaging readouts in
    order, then ``extra_acquisitions``. ``acquisition_time_stamp = round(time_s / tick_s)``;
    noise and calibration readouts get the earliest imaging time stamp. Imaging readouts keep
    ``raw.flags``; when those are all zero, ``ACQ_FIRST/LAST_IN_SLICE`` and
    ``ACQ_LAST_IN_MEASUREMENT`` are set. The header keeps the other content of
    ``raw.header_xml`` when that parses; otherwise it is built from scratch with a placeholder
    ``H1resonanceFrequency_Hz`` of 127.74 MHz (3 T). The table uses the exact compound dtype of
    ``ismrmrd.hdf5.acquisition_dtype``.

    Raises
    ------
    ValueError
        If imaging flags mark readouts as noise, calibration-only or skipped data, or time
        stamps do not fit ``uint32``.
    InputError
        If the output folder cannot be written.
    """
    n, c, ns = raw.n_readouts, raw.n_coils, raw.n_samples
    conj = raw.kspace_sign == "conjugate"
    stamps = _stamps(raw)
    first_stamp = np.uint32(stamps.min()) if stamps.size else np.uint32(0)

    flags = np.asarray(raw.flags, dtype=np.uint64)
    if not np.any(flags):
        flags = _default_imaging_flags(raw)
    forbidden = ("ACQ_IS_NOISE_MEASUREMENT", *SKIPPED_FLAGS)
    for name in forbidden:
        if np.any(_has(flags, name)):
            raise ValueError(f"RawData.flags: imaging readouts flagged {name}")
    cal_only = _has(flags, "ACQ_IS_PARALLEL_CALIBRATION") & ~_has(
        flags, "ACQ_IS_PARALLEL_CALIBRATION_AND_IMAGING"
    )
    if np.any(cal_only):
        raise ValueError(
            "RawData.flags: imaging readouts flagged ACQ_IS_PARALLEL_CALIBRATION without "
            "ACQ_IS_PARALLEL_CALIBRATION_AND_IMAGING"
        )

    # --- noise readouts
    noise_blocks: list[np.ndarray] = []
    if raw.noise is not None and raw.noise.shape[0]:
        seg = max(1, min(ns, 65535))
        for a in range(0, raw.noise.shape[0], seg):
            noise_blocks.append(raw.noise[a:a + seg].T)  # (C, n)
    n_noise = len(noise_blocks)
    n_cal = 0 if raw.calib_kspace is None else raw.calib_kspace.shape[0]
    extras = list(extra_acquisitions or [])
    total = n_noise + n_cal + n + len(extras)

    dtype = ismrmrd.hdf5.acquisition_dtype
    table = np.zeros(total, dtype=dtype)
    head = table["head"]
    head["version"] = 1
    head["scan_counter"] = np.arange(1, total + 1, dtype=np.uint32)
    head["sample_time_us"] = raw.sample_time_us
    data_obj = np.empty(total, dtype=object)
    traj_obj = np.empty(total, dtype=object)
    empty = np.zeros(0, dtype=np.float32)
    mask = _channel_mask(c)

    def fill_common(sl: slice) -> None:
        head["available_channels"][sl] = c
        head["active_channels"][sl] = c
        head["channel_mask"][sl] = mask

    # noise
    for i, blk in enumerate(noise_blocks):
        head["number_of_samples"][i] = blk.shape[1]
        head["flags"][i] = _bit("ACQ_IS_NOISE_MEASUREMENT")
        head["acquisition_time_stamp"][i] = first_stamp
        if raw.noise_sample_time_us > 0:
            head["sample_time_us"][i] = raw.noise_sample_time_us
        b = np.ascontiguousarray(np.conj(blk) if conj else blk, dtype=np.complex64)
        data_obj[i] = b.view(np.float32).reshape(-1)
        traj_obj[i] = empty
    fill_common(slice(0, n_noise))

    # calibration
    k0 = n_noise
    if n_cal:
        assert raw.calib_kspace is not None and raw.calib_slice is not None
        cs = slice(k0, k0 + n_cal)
        ref = np.zeros(n_cal, dtype=np.int64)
        for j, s in enumerate(raw.calib_slice):
            hits = np.flatnonzero(raw.slice == s)
            ref[j] = hits[0] if hits.size else 0
        head["number_of_samples"][cs] = ns
        head["flags"][cs] = _bit("ACQ_IS_PARALLEL_CALIBRATION")
        head["acquisition_time_stamp"][cs] = first_stamp if raw.calib_time_s is None else np.round(
            raw.calib_time_s / raw.tick_s).astype(np.uint32)
        head["center_sample"][cs] = raw.center_sample[ref]
        head["idx"]["kspace_encode_step_1"][cs] = raw.calib_e1
        head["idx"]["kspace_encode_step_2"][cs] = raw.calib_e2
        head["idx"]["slice"][cs] = raw.calib_slice
        for name in ("read_dir", "phase_dir", "slice_dir", "position"):
            head[name][cs] = getattr(raw, name)[ref]
        ck = np.conj(raw.calib_kspace) if conj else raw.calib_kspace
        ck = np.ascontiguousarray(ck, dtype=np.complex64).view(np.float32).reshape(n_cal, -1)
        for j in range(n_cal):
            data_obj[k0 + j] = ck[j]
            traj_obj[k0 + j] = empty
        fill_common(cs)

    # imaging
    k1 = k0 + n_cal
    im = slice(k1, k1 + n)
    head["number_of_samples"][im] = ns
    head["flags"][im] = flags
    head["acquisition_time_stamp"][im] = stamps
    head["center_sample"][im] = raw.center_sample
    for name, arr in (("kspace_encode_step_1", raw.e1), ("kspace_encode_step_2", raw.e2),
                      ("slice", raw.slice), ("average", raw.average), ("contrast", raw.contrast),
                      ("phase", raw.phase), ("repetition", raw.repetition), ("set", raw.set),
                      ("segment", raw.segment)):
        head["idx"][name][im] = arr
    for name in ("read_dir", "phase_dir", "slice_dir", "position"):
        head[name][im] = getattr(raw, name)
    k = np.conj(raw.kspace) if conj else raw.kspace
    k = np.ascontiguousarray(k, dtype=np.complex64).view(np.float32).reshape(n, -1)
    tr = None
    if raw.traj is not None:
        head["trajectory_dimensions"][im] = raw.traj.shape[2]
        tr = np.ascontiguousarray(raw.traj, dtype=np.float32).reshape(n, -1)
    for j in range(n):
        data_obj[k1 + j] = k[j]
        traj_obj[k1 + j] = tr[j] if tr is not None else empty
    fill_common(im)

    # extras, as given
    k2 = k1 + n
    for j, acq in enumerate(extras):
        head[k2 + j] = np.frombuffer(acq.getHead(), dtype=ismrmrd.hdf5.acquisition_header_dtype)[0]
        data_obj[k2 + j] = np.ascontiguousarray(acq.data, dtype=np.complex64).view(
            np.float32
        ).reshape(-1)
        traj_obj[k2 + j] = np.ascontiguousarray(acq.traj, dtype=np.float32).reshape(-1)

    table["data"] = data_obj
    table["traj"] = traj_obj
    xml_text = _header_xml(raw)

    target = Path(os.fspath(path))
    with atomic_output(target) as tmp:
        with h5py.File(tmp, "w") as f:
            g = f.create_group("dataset")
            xml_ds = g.create_dataset("xml", shape=(1,), dtype=h5py.special_dtype(vlen=bytes))
            xml_ds[0] = xml_text.encode("utf-8")
            g.create_dataset("data", data=table, maxshape=(None,), chunks=True)
    return target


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
