"""Readers and writers for motion-tracking logs and the cross-calibration (DESIGN section 5).

A tracking log is a time series of marker poses ``P(t)``: 4x4 homogeneous transforms that map
marker coordinates to device coordinates (mm). The engine only ever uses the relative motion
``A_dev(t) = P(t) P(t_ref)^-1`` (DESIGN section 2), so a log may give poses relative to any
fixed reference, as XPACE logs do.

Formats (``read_tracking(path, format)``):

``csv``
    Header row ``time,tx,ty,tz,qw,qx,qy,qz``; then one row per sample: time (s), translation
    (mm), unit quaternion with the scalar first. Fields are separated by commas, tabs,
    semicolons or spaces (the header's separator is used for every row). Blank lines and
    ``#`` comment lines are skipped. The rows are parsed in one vectorised pass (a 10^6-row
    log in about a second); only a file with a bad row is read again line by line, for a
    message naming that line.
``xpace``
    The libXPACE log of the Moire Phase Tracking system. Line layouts::

        # libXPACE log file                                  (first line, magic)
        # ... free comment lines ...
        @x y z ( qx qy qz ) q0                                (initial pose, once)
        frame time_us x y z ( qx qy qz ) q0 status diff_distance diff_rotation decision
        [n] - -.-- -.-- -.-- ( -.-- -.-- -.-- ) -.-- - -.-- -.-- -

    ``status`` is ``+`` (ok), ``~`` (suspect) or ``!`` (error); ``decision`` is ``+``
    (accept), ``-`` (reject) or ``*`` (off). The ``[n] ...`` lines mark a non-critical
    error (``n`` errors, e.g. no marker in view). Samples with status ``!``, decision ``-`` and
    the ``[n]`` lines are dropped and counted in :attr:`TrackingLog.n_missing`; suspect
    samples are kept. Poses are relative to the initial pose and in scanner (device)
    coordinates; the absolute marker pose is ``pose @ initial_pose`` (as XPaceTools composes
    them: ``t_abs = R_rel t0 + t_rel``, ``q_abs = q_rel q0``).
``matrices``
    One sample per line: time (s) followed by the 16 row-major entries of the 4x4 pose
    (whitespace- or comma-separated). ``#`` starts a comment. The pose may be affine.

Every error is an :class:`~mocorecon.errors.InputError` with a one-line message of the form
``"<file>:<line>: <cause>"``. Values are checked to be plausible, not only finite: times within
:data:`MAX_ABS_TIME_S`, translations within :data:`MAX_ABS_TRANSLATION_MM`, quaternion norms
within a factor :data:`QUATERNION_NORM_RANGE` of 1 (so that nothing overflows later).
Files may start with a UTF-8 byte-order mark.
"""

from __future__ import annotations

import io
import math
import os
import re
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..options import TRACKING_FORMATS as _ALL_FORMATS
from .atomic import write_text_atomic

__all__ = [
    "CSV_HEADER",
    "TRACKING_FORMATS",
    "TrackingLog",
    "TrackingWarning",
    "detect_format",
    "read_cross_calibration",
    "read_tracking",
    "write_cross_calibration",
    "write_tracking_csv",
    "write_tracking_xpace",
]

PathLike = str | os.PathLike

CSV_HEADER = ("time", "tx", "ty", "tz", "qw", "qx", "qy", "qz")
"""Column names of the csv tracking format, in order."""


#: Concrete formats (``auto`` detects one of them).
TRACKING_FORMATS = tuple(f for f in _ALL_FORMATS if f != "auto")
"""Tracking-log formats :func:`read_tracking` reads (besides ``"auto"``)."""

XPACE_MAGIC = "# libXPACE log file"

#: Quaternion norms further than this from 1 are normalised with a :class:`TrackingWarning`.
QUATERNION_NORM_TOL = 1e-3
#: Cross-calibration rigidity tolerance on ``R^T R - I`` (max abs) and on the last row.
RIGID_TOL = 1e-4
#: Tolerance on the last row ``[0, 0, 0, 1]`` of a pose in the matrices format.
LAST_ROW_TOL = 1e-6
#: Largest plausible |time| in a log, s (about 3000 years; epoch seconds are 1.7e9).
MAX_ABS_TIME_S = 1e11
#: Largest plausible |translation| in a log, mm (1 km).
MAX_ABS_TRANSLATION_MM = 1e6
#: A quaternion norm outside [1/r, r] is an error, not something to normalise.
QUATERNION_NORM_RANGE = 1e6
#: Rigidity tolerance of poses the pipeline interpolates (``R^T R - I``, max abs).
POSE_RIGID_TOL = 1e-4
#: Separators a csv log may use, tried in this order on the header.
CSV_DELIMITERS = (",", "\t", ";", None)

_XPACE_STATUS = {"+": "ok", "~": "suspect", "!": "error"}
_XPACE_DECISION = {"+": "accept", "-": "reject", "*": "off"}
_XPACE_MISSING_RE = re.compile(r"^\[\d+\]$")


class TrackingWarning(UserWarning):
    """A tracking log was readable but needed a repair (e.g. quaternions normalised)."""


@dataclass
class TrackingLog:
    """Marker poses over time, as read from a tracking log.

    Attributes
    ----------
    times_s : numpy.ndarray, shape (N,), float64
        Sample times on the log's own clock, in seconds, strictly increasing. Scanner time is
        ``times_s + clock_offset`` (DESIGN section 2).
    poses : numpy.ndarray, shape (N, 4, 4), float64
        Marker pose ``P(t)``: maps marker coordinates to device coordinates, mm. For XPACE
        logs these are the logged poses, relative to :attr:`initial_pose`.
    format : str
        The format the file was read as: ``"csv"``, ``"xpace"`` or ``"matrices"``.
    source : str
        The file the log was read from.
    n_missing : int
        Samples dropped because the log marks them missing or invalid (XPACE ``[n]`` lines,
        status error, reject decision). Always 0 for csv and matrices.
    frame_ids : numpy.ndarray, shape (N,), int64, optional
        Tracking-system frame counters of the kept samples (XPACE only).
    initial_pose : numpy.ndarray, shape (4, 4), float64, optional
        XPACE initial (reference) marker pose in device coordinates, mm, from the ``@`` line.
    line_numbers : sequence of int, optional
        1-based line of each kept sample in :attr:`source`, for messages.
    """

    times_s: np.ndarray
    poses: np.ndarray
    format: str
    source: str
    n_missing: int = 0
    frame_ids: np.ndarray | None = None
    initial_pose: np.ndarray | None = None
    line_numbers: Sequence[int] | None = None

    def __post_init__(self) -> None:
        self.times_s = np.asarray(self.times_s, dtype=np.float64)
        self.poses = np.asarray(self.poses, dtype=np.float64)
        n = self.times_s.shape[0] if self.times_s.ndim == 1 else -1
        if n < 0 or self.poses.shape != (n, 4, 4):
            raise InputError(
                f"{self.source}: tracking log needs times (N,) and poses (N, 4, 4), got "
                f"{self.times_s.shape} and {self.poses.shape}"
            )
        if self.frame_ids is not None:
            self.frame_ids = np.asarray(self.frame_ids, dtype=np.int64)
        if self.initial_pose is not None:
            self.initial_pose = np.asarray(self.initial_pose, dtype=np.float64)

    def __len__(self) -> int:
        return int(self.times_s.shape[0])

    def line_of(self, i: int) -> str:
        """``"<source>:<line>"`` of sample ``i`` (or ``"<source>: sample <i>"``)."""
        if self.line_numbers is not None:
            return f"{self.source}:{self.line_numbers[i]}"
        return f"{self.source}: sample {i + 1}"

    def require_rigid(self, tol: float = POSE_RIGID_TOL) -> None:
        """Raise :class:`InputError` naming the line of the first pose that is not a rotation
        plus a translation (the pipeline interpolates rigid poses only)."""
        R = self.poses[:, :3, :3]
        if R.shape[0] == 0:
            return
        dev = np.abs(np.swapaxes(R, -1, -2) @ R - np.eye(3)).max(axis=(-1, -2))
        det = np.linalg.det(R)
        bad = np.flatnonzero(~(dev <= tol) | ~(det > 0))
        if bad.size:
            i = int(bad[0])
            why = (f"R^T R deviates from I by {dev[i]:.2g}" if not dev[i] <= tol
                   else f"its rotation part is a reflection, det {det[i]:.3g}")
            raise InputError(f"{self.line_of(i)}: pose is not rigid ({why}); motion correction needs "
                             f"rigid poses ({bad.size} of {len(self)} are not)")

    def absolute_poses(self) -> np.ndarray:
        """Absolute marker poses ``poses @ initial_pose``, shape (N, 4, 4), device frame, mm.

        Equal to :attr:`poses` when the log has no initial pose. The relative motion
        ``A_dev(t) = P(t) P(t_ref)^-1`` is the same for both.
        """
        if self.initial_pose is None:
            return self.poses.copy()
        return self.poses @ self.initial_pose


# --------------------------------------------------------------------------------- helpers


def _name(path: PathLike) -> str:
    return os.fspath(path)


def _read_lines(path: PathLike, limit: int | None = None) -> list[str]:
    """All lines (or the first ``limit``) of a text file without line terminators (CRLF or LF);
    a UTF-8 byte-order mark is dropped."""
    name = _name(path)
    try:
        with open(path, encoding="utf-8-sig", newline=None) as fh:
            if limit is None:
                text = fh.read()
            else:
                return [line.rstrip("\r\n") for _, line in zip(range(limit), fh)]
    except FileNotFoundError:
        raise InputError(f"{name}: file not found") from None
    except IsADirectoryError:
        raise InputError(f"{name}: is a directory, not a tracking log") from None
    except UnicodeDecodeError as exc:
        raise InputError(f"{name}: not a text file ({exc.reason} at byte {exc.start})") from None
    except OSError as exc:
        raise InputError(f"{name}: cannot read ({exc.strerror})") from None
    return text.splitlines()


def _check_plausible(value: float, where: str, what: str, limit: float, unit: str) -> float:
    if abs(value) > limit:
        raise InputError(f"{where}: {what} {value:.6g} {unit} is not plausible (more than {limit:g} {unit})")
    return value


def _float(token: str, where: str, what: str) -> float:
    try:
        value = float(token)
    except ValueError:
        raise InputError(f"{where}: {what} is not a number: {token!r}") from None
    if not math.isfinite(value):
        raise InputError(f"{where}: {what} is not finite: {token!r}")
    return value


def _check_increasing(times: np.ndarray, line_nos: Sequence[int], name: str,
                      hint: Callable[[float, float], str] | None = None) -> None:
    """Error naming the first line whose time is not after the previous sample's time."""
    if times.size < 2:
        return
    bad = np.flatnonzero(np.diff(times) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        prev, cur = float(times[i - 1]), float(times[i])
        kind = "duplicate" if cur == prev else "decreasing"
        extra = hint(prev, cur) if hint is not None else ""
        raise InputError(
            f"{name}:{line_nos[i]}: {kind} time {cur!r} s (previous sample, line "
            f"{line_nos[i - 1]}, at {prev!r} s); times must be strictly increasing{extra}"
        )


def _norms(q: np.ndarray) -> np.ndarray:
    """Row norms of (N, 4) finite values without overflow or underflow: rows whose squared norm
    leaves the float64 range are recomputed scaled by their largest component."""
    n2 = np.einsum("ij,ij->i", q, q)
    odd = np.flatnonzero(~np.isfinite(n2) | (n2 < 1e-250))
    n2 = np.sqrt(n2, out=n2)
    if odd.size:
        sub = q[odd]
        scale = np.abs(sub).max(axis=-1)
        safe = np.where(scale > 0, scale, 1.0)
        n2[odd] = scale * np.sqrt(np.square(sub / safe[:, None]).sum(axis=-1))
    return n2


def _normalise_quaternions(q: np.ndarray, line_nos: Sequence[int], name: str, *,
                           in_place: bool = False) -> np.ndarray:
    """Unit quaternions from finite ones (N, 4); zero norm or a norm outside
    [1/QUATERNION_NORM_RANGE, QUATERNION_NORM_RANGE] is an error, a far-off norm warns.
    ``in_place`` divides ``q`` itself (no copy of a large log)."""
    norm = _norms(q)
    zero = np.flatnonzero(norm <= 1e-12)
    if zero.size:
        raise InputError(f"{name}:{line_nos[int(zero[0])]}: quaternion has zero norm")
    absurd = np.flatnonzero((norm > QUATERNION_NORM_RANGE) | (norm < 1.0 / QUATERNION_NORM_RANGE))
    if absurd.size:
        i = int(absurd[0])
        raise InputError(f"{name}:{line_nos[i]}: quaternion norm {norm[i]:.3g} is not close to 1 "
                         "(expected a unit quaternion)")
    dev = np.abs(norm - 1.0)
    off = np.flatnonzero(dev > QUATERNION_NORM_TOL)
    if off.size:
        worst = int(off[np.argmax(dev[off])])
        warnings.warn(
            f"{name}: {off.size} quaternion(s) deviate from unit norm by more than "
            f"{QUATERNION_NORM_TOL:g} (worst |q| = {norm[worst]:.6g} at line {line_nos[worst]}); "
            "normalised",
            TrackingWarning,
            stacklevel=4,
        )
    if in_place:
        q /= norm[:, None]
        return q
    return q / norm[:, None]


def _poses_from_quaternions(q_wxyz: np.ndarray, t_mm: np.ndarray) -> np.ndarray:
    """Homogeneous poses (N, 4, 4) float64 from unit quaternions (N, 4) wxyz and mm (N, 3).

    The rotation of a unit quaternion ``(w, x, y, z)`` (Hamilton, active), written straight
    into one preallocated array: a 10^6-sample log needs 128 MB here and no copies.
    """
    w, x, y, z = (np.ascontiguousarray(q_wxyz[:, i], dtype=np.float64) for i in range(4))
    n = w.shape[0]
    poses = np.zeros((n, 4, 4), dtype=np.float64)
    poses[:, 0, 0] = 1.0 - 2.0 * (y * y + z * z)
    poses[:, 0, 1] = 2.0 * (x * y - w * z)
    poses[:, 0, 2] = 2.0 * (x * z + w * y)
    poses[:, 1, 0] = 2.0 * (x * y + w * z)
    poses[:, 1, 1] = 1.0 - 2.0 * (x * x + z * z)
    poses[:, 1, 2] = 2.0 * (y * z - w * x)
    poses[:, 2, 0] = 2.0 * (x * z - w * y)
    poses[:, 2, 1] = 2.0 * (y * z + w * x)
    poses[:, 2, 2] = 1.0 - 2.0 * (x * x + y * y)
    poses[:, :3, 3] = t_mm
    poses[:, 3, 3] = 1.0
    return poses


def _content_lines(lines: Sequence[str]) -> Iterator[tuple[int, str]]:
    """(1-based line number, stripped line) of the non-blank, non-comment lines."""
    for i, raw in enumerate(lines, start=1):
        line = raw.strip()
        if line and not line.startswith("#"):
            yield i, line


def _csv_delimiter(line: str) -> str | None | bool:
    """The separator of a csv header line (``","``, ``"\\t"``, ``";"`` or None for spaces), or
    False when the line is not the csv header."""
    for d in CSV_DELIMITERS:
        fields = line.split(d) if d is not None else line.split()
        if tuple(f.strip().lower() for f in fields) == CSV_HEADER:
            return d
    return False


def _is_csv_header(line: str) -> bool:
    return _csv_delimiter(line) is not False


def _is_matrices_line(line: str) -> bool:
    tokens = line.split("#", 1)[0].replace(",", " ").split()
    if len(tokens) != 17:
        return False
    try:
        [float(t) for t in tokens]
    except ValueError:
        return False
    return True


# --------------------------------------------------------------------------------- readers


def detect_format(path: PathLike) -> str:
    """Tell a tracking log's format from its first lines.

    Parameters
    ----------
    path : str or os.PathLike
        The tracking log.

    Returns
    -------
    str
        ``"xpace"`` if the first non-blank line is ``# libXPACE log file``; otherwise, skipping
        blank and ``#`` comment lines, ``"csv"`` if the first content line is the csv header
        ``time,tx,ty,tz,qw,qx,qy,qz`` (separated by commas, tabs, semicolons or spaces), and
        ``"matrices"`` if it holds 17 numbers.

    Raises
    ------
    InputError
        When no format fits: the message names the line and lists the formats tried.
    """
    name = _name(path)
    first = True
    for line_no, raw in enumerate(_read_lines(path, limit=10_000), start=1):
        line = raw.strip()
        if not line:
            continue
        if first and line == XPACE_MAGIC:
            return "xpace"
        first = False
        if line.startswith("#"):
            continue
        if _is_csv_header(line):
            return "csv"
        if _is_matrices_line(line):
            return "matrices"
        shown = line if len(line) <= 60 else line[:57] + "..."
        raise InputError(
            f"{name}:{line_no}: cannot tell the tracking-log format from {shown!r}; tried xpace (first line "
            f"{XPACE_MAGIC!r}), csv (header {','.join(CSV_HEADER)}, separated by commas, tabs, semicolons "
            "or spaces) and matrices (time and 16 pose entries per line); set tracking_format")
    raise InputError(f"{name}: no content lines: not a tracking log (tried xpace, csv and matrices)")


def read_tracking(path: PathLike, format: str = "auto") -> TrackingLog:
    """Read a tracking log.

    Parameters
    ----------
    path : str or os.PathLike
        The log file; it is opened read-only.
    format : str
        ``"csv"``, ``"xpace"``, ``"matrices"`` or ``"auto"`` (:func:`detect_format`).
        Case-insensitive.

    Returns
    -------
    TrackingLog
        Times in seconds (log clock, float64) and marker poses ``P(t)`` (marker -> device,
        mm), with missing samples dropped.

    Raises
    ------
    InputError
        Unknown format, unreadable file, or malformed content (the message names the line).
    """
    fmt = str(format).strip().lower()
    if fmt == "auto":
        fmt = detect_format(path)
    readers = {"csv": _read_csv, "xpace": _read_xpace, "matrices": _read_matrices}
    if fmt not in readers:
        raise InputError(
            f"{_name(path)}: unknown tracking format {format!r} "
            f"(valid: auto, {', '.join(TRACKING_FORMATS)})"
        )
    return readers[fmt](path)


_DELIMITER_NAMES = {",": "comma", "\t": "tab", ";": "semicolon", None: "space"}


def _csv_header(path: PathLike) -> tuple[int, str | None]:
    """(line number, separator) of the csv header: the first non-blank, non-comment line."""
    name = _name(path)
    for line_no, raw in enumerate(_read_lines(path, limit=10_000), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        d = _csv_delimiter(line)
        if d is False:
            raise InputError(
                f"{name}:{line_no}: expected the header {','.join(CSV_HEADER)}, got {line!r}"
            )
        return line_no, d  # type: ignore[return-value]
    raise InputError(f"{name}: empty file, expected the header {','.join(CSV_HEADER)}")


class _ContentLineNumbers:
    """Line numbers of the data rows after line ``after``, found (once) only when asked for:
    row ``i`` is on line ``after + 1 + i`` unless blank or comment lines come between."""

    def __init__(self, path: PathLike, after: int, n: int) -> None:
        self._path, self._after, self._n = path, after, n
        self._lines: list[int] | None = None

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i: int) -> int:
        if self._lines is None:
            lines = _read_lines(self._path)
            self._lines = [k for k, line in enumerate(lines, start=1) if k > self._after
                           and line.strip() and not line.strip().startswith("#")]
        return self._lines[i]


def _read_csv(path: PathLike) -> TrackingLog:
    name = _name(path)
    header_line, delim = _csv_header(path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # loadtxt warns on no data
            data = np.loadtxt(path, delimiter=delim, comments="#", dtype=np.float64, ndmin=2,
                              skiprows=header_line, encoding="utf-8")
    except (ValueError, OSError, UnicodeDecodeError):
        data = None
    if (data is None or data.shape[0] == 0 or data.shape[1] != len(CSV_HEADER)
            or not np.isfinite(data).all() or np.abs(data[:, 0]).max() > MAX_ABS_TIME_S
            or np.abs(data[:, 1:4]).max() > MAX_ABS_TRANSLATION_MM):
        return _read_csv_lines(path, header_line, delim)  # names the line at fault
    line_nos = _ContentLineNumbers(path, header_line, data.shape[0])
    return _csv_log(name, data, line_nos)


def _csv_log(name: str, data: np.ndarray, line_nos: Sequence[int]) -> TrackingLog:
    """Times and poses from the (N, 8) rows (``data`` is used up: normalised in place)."""
    times = data[:, 0].copy()
    _check_increasing(times, line_nos, name)
    q = _normalise_quaternions(data[:, 4:8], line_nos, name, in_place=True)
    poses = _poses_from_quaternions(q, data[:, 1:4])
    del data, q
    return TrackingLog(times_s=times, poses=poses, format="csv", source=name, n_missing=0,
                       line_numbers=line_nos)


def _read_csv_lines(path: PathLike, header_line: int, delim: str | None) -> TrackingLog:
    """The same as :func:`_read_csv`, one line at a time: slow, for the message naming the line."""
    name = _name(path)
    sep = _DELIMITER_NAMES[delim]
    values: list[list[float]] = []
    line_nos: list[int] = []
    for line_no, line in _content_lines(_read_lines(path)):
        if line_no <= header_line:
            continue
        fields = line.split(delim) if delim is not None else line.split()
        where = f"{name}:{line_no}"
        if len(fields) != len(CSV_HEADER):
            raise InputError(
                f"{where}: expected {len(CSV_HEADER)} {sep}-separated fields "
                f"({','.join(CSV_HEADER)}), got {len(fields)}"
            )
        row = [_float(f.strip(), where, col) for f, col in zip(fields, CSV_HEADER)]
        _check_plausible(row[0], where, "time", MAX_ABS_TIME_S, "s")
        for v, col in zip(row[1:4], CSV_HEADER[1:4]):
            _check_plausible(v, where, col, MAX_ABS_TRANSLATION_MM, "mm")
        values.append(row)
        line_nos.append(line_no)
    if not values:
        raise InputError(f"{name}: no data rows after the header")
    return _csv_log(name, np.asarray(values, dtype=np.float64), line_nos)


def _parse_xpace_pose(tokens: Sequence[str], where: str) -> tuple[list[float], list[float]]:
    """``x y z ( qx qy qz ) q0`` (9 tokens) -> (t_mm, q_wxyz)."""
    if len(tokens) != 9 or tokens[3] != "(" or tokens[7] != ")":
        got = " ".join(tokens)
        raise InputError(f"{where}: expected a pose 'x y z ( qx qy qz ) q0', got {got!r}")
    labels = ("x", "y", "z", None, "qx", "qy", "qz", None, "q0")
    vals = {lab: _float(tok, where, lab) for tok, lab in zip(tokens, labels) if lab is not None}
    for lab in ("x", "y", "z"):
        _check_plausible(vals[lab], where, lab, MAX_ABS_TRANSLATION_MM, "mm")
    return [vals["x"], vals["y"], vals["z"]], [vals["q0"], vals["qx"], vals["qy"], vals["qz"]]


def _xpace_wrap_hint(prev: float, cur: float) -> str:
    if (prev - cur) * 1e6 > 2.0**31:
        return " (the microsecond counter may have wrapped at 2^32)"
    return ""


def _parse_xpace_sample(tokens: Sequence[str], where: str
                        ) -> tuple[int, float, list[float], list[float]] | None:
    """One XPACE data line -> (frame, time_us, t_mm, q_wxyz), or None if error or rejected.
    The line is ``frame time_us x y z ( qx qy qz ) q0 status`` (12 fields) and, usually,
    ``diff_distance diff_rotation decision``; a line without the decision (13 or 14 fields)
    counts as 'off' (``*``), and fields after the decision are ignored."""
    if len(tokens) < 12 or tokens[5] != "(" or tokens[9] != ")":
        raise InputError(
            f"{where}: expected 'frame time_us x y z ( qx qy qz ) q0 status diff_distance "
            f"diff_rotation decision' (15 fields, at least the first 12), got {len(tokens)}"
        )
    status = tokens[11]
    if status not in _XPACE_STATUS:
        raise InputError(f"{where}: unknown status {status!r} (expected one of + ~ !)")
    decision = tokens[14] if len(tokens) >= 15 else "*"
    if decision not in _XPACE_DECISION:
        raise InputError(f"{where}: unknown accept decision {decision!r} (expected one of + - *)")
    if _XPACE_STATUS[status] == "error" or _XPACE_DECISION[decision] == "reject":
        return None
    try:
        frame = int(tokens[0])
    except ValueError:
        raise InputError(f"{where}: frame number is not an integer: {tokens[0]!r}") from None
    time_us = _float(tokens[1], where, "time_us")
    _check_plausible(time_us, where, "time_us", MAX_ABS_TIME_S * 1e6, "us")
    t, q = _parse_xpace_pose(tokens[2:11], where)
    return frame, time_us, t, q


def _read_xpace(path: PathLike) -> TrackingLog:
    name = _name(path)
    lines = _read_lines(path)
    if not lines or lines[0].strip() != XPACE_MAGIC:
        got = lines[0].strip() if lines else ""
        raise InputError(
            f"{name}:1: not a libXPACE log: first line must be {XPACE_MAGIC!r}, got {got!r}"
        )
    initial: tuple[list[float], list[float]] | None = None
    initial_line = 0
    frames: list[int] = []
    times_us: list[float] = []
    ts: list[list[float]] = []
    qs: list[list[float]] = []
    line_nos: list[int] = []
    n_missing = 0
    content = list(_content_lines(lines))
    last_line_no = content[-1][0] if content else 0
    widest = 0  # the most fields of a data line so far
    for line_no, line in content:
        where = f"{name}:{line_no}"
        if line.startswith("@"):
            if initial is not None:
                raise InputError(f"{where}: second initial pose (first at line {initial_line})")
            if frames or n_missing:
                raise InputError(f"{where}: initial pose after the first data line")
            initial = _parse_xpace_pose(line[1:].split(), where)
            initial_line = line_no
            continue
        tokens = line.split()
        if _XPACE_MISSING_RE.match(tokens[0]):
            n_missing += 1
            continue
        if initial is None:
            raise InputError(
                f"{where}: data line before the initial pose line '@x y z ( qx qy qz ) q0'"
            )
        try:
            if line_no == last_line_no and frames and len(tokens) < 15 <= widest:
                # no decision where the lines before have one: cut off after the status
                raise InputError(f"{where}: {len(tokens)} fields where the lines before have {widest}")
            sample = _parse_xpace_sample(tokens, where)
        except InputError as exc:
            if line_no != last_line_no or not frames:
                raise
            # A log cut off while being written ends in a partial line: drop it, loudly.
            warnings.warn(f"{exc}; dropped the truncated last line", TrackingWarning, stacklevel=3)
            n_missing += 1
            continue
        widest = max(widest, len(tokens))
        if sample is None:
            n_missing += 1
            continue
        frame, time_us, t, q = sample
        frames.append(frame)
        times_us.append(time_us)
        ts.append(t)
        qs.append(q)
        line_nos.append(line_no)
    if initial is None:
        raise InputError(f"{name}: no initial pose line '@x y z ( qx qy qz ) q0' and no data lines")
    if not frames:
        raise InputError(
            f"{name}: no valid data lines (truncated log?); {n_missing} missing sample(s)"
        )
    times = np.asarray(times_us, dtype=np.float64) / 1e6
    _check_increasing(times, line_nos, name, hint=_xpace_wrap_hint)
    q = _normalise_quaternions(np.asarray(qs, dtype=np.float64), line_nos, name)
    poses = _poses_from_quaternions(q, np.asarray(ts, dtype=np.float64))
    q0 = _normalise_quaternions(np.asarray([initial[1]], dtype=np.float64), [initial_line], name)
    initial_pose = _poses_from_quaternions(q0, np.asarray([initial[0]], dtype=np.float64))[0]
    return TrackingLog(
        times_s=times,
        poses=poses,
        format="xpace",
        source=name,
        n_missing=n_missing,
        frame_ids=np.asarray(frames, dtype=np.int64),
        initial_pose=initial_pose,
        line_numbers=line_nos,
    )


def _read_matrices(path: PathLike) -> TrackingLog:
    name = _name(path)
    times: list[float] = []
    mats: list[list[float]] = []
    line_nos: list[int] = []
    for line_no, raw in enumerate(_read_lines(path), start=1):
        line = raw.split("#", 1)[0].replace(",", " ").strip()
        if not line:
            continue
        where = f"{name}:{line_no}"
        tokens = line.split()
        if len(tokens) != 17:
            raise InputError(
                f"{where}: expected 17 values (time and 16 row-major pose entries), "
                f"got {len(tokens)}"
            )
        labels = ["time"] + [f"pose[{r},{c}]" for r in range(4) for c in range(4)]
        vals = [_float(tok, where, lab) for tok, lab in zip(tokens, labels)]
        _check_plausible(vals[0], where, "time", MAX_ABS_TIME_S, "s")
        for k in (4, 8, 12):
            _check_plausible(vals[k], where, labels[k], MAX_ABS_TRANSLATION_MM, "mm")
        last = vals[13:17]
        if max(abs(a - b) for a, b in zip(last, (0.0, 0.0, 0.0, 1.0))) > LAST_ROW_TOL:
            raise InputError(f"{where}: last row of the pose must be [0 0 0 1], got {last}")
        times.append(vals[0])
        mats.append(vals[1:])
        line_nos.append(line_no)
    if not times:
        raise InputError(f"{name}: no data lines (expected time and 16 pose entries per line)")
    t = np.asarray(times, dtype=np.float64)
    _check_increasing(t, line_nos, name)
    poses = np.asarray(mats, dtype=np.float64).reshape(-1, 4, 4)
    poses[:, 3, :] = (0.0, 0.0, 0.0, 1.0)
    return TrackingLog(times_s=t, poses=poses, format="matrices", source=name, n_missing=0,
                       line_numbers=line_nos)


# ------------------------------------------------------------------------ cross-calibration


def _validate_rigid(m: np.ndarray, origin: str, what: str = "cross-calibration") -> np.ndarray:
    if m.shape != (4, 4):
        raise InputError(f"{origin}: {what} must be a 4x4 matrix, got shape {m.shape}")
    if not np.isfinite(m).all():
        raise InputError(f"{origin}: {what} contains a non-finite value")
    last_dev = float(np.max(np.abs(m[3] - np.array([0.0, 0.0, 0.0, 1.0]))))
    if last_dev > RIGID_TOL:
        raise InputError(f"{origin}: {what} last row must be [0 0 0 1], got {m[3].tolist()}")
    R = m[:3, :3]
    ortho_dev = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if ortho_dev > RIGID_TOL:
        raise InputError(
            f"{origin}: {what} is not rigid (R^T R deviates from I by {ortho_dev:.1e})"
        )
    det = float(np.linalg.det(R))
    if det < 0:
        raise InputError(
            f"{origin}: {what} is not rigid (rotation part is a reflection, det {det:.4g})"
        )
    out = m.astype(np.float64, copy=True)
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out


def read_cross_calibration(source: Any, *, origin: str = "<inline>") -> np.ndarray:
    """Read and validate the cross-calibration ``X = patient_from_device``.

    Parameters
    ----------
    source : str, os.PathLike, nested list or numpy.ndarray
        A path to a 4x4 text matrix (``numpy.loadtxt`` format, ``#`` comments), or the
        matrix itself as a nested list (e.g. from YAML) or array.
    origin : str
        Where an inline matrix came from (e.g. ``"job.yaml: cross_calibration"``), for error
        messages. Ignored for paths, which name themselves.

    Returns
    -------
    numpy.ndarray, shape (4, 4), float64
        Rigid transform mapping device coordinates to patient (LPS) coordinates, mm.

    Raises
    ------
    InputError
        Unreadable file, wrong shape, non-finite entries, last row not ``[0, 0, 0, 1]``, or a
        rotation part that is not orthonormal with det +1 (tolerance 1e-4).
    """
    if isinstance(source, (str, os.PathLike)):
        origin = _name(source)
        path = Path(source)
        if not path.is_file():
            raise InputError(f"{origin}: cross-calibration file not found")
        try:
            with open(path, encoding="utf-8-sig") as fh:  # a byte-order mark is fine, as in logs
                text = fh.read(1 << 16)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # loadtxt warns on an empty file
                m = np.loadtxt(io.StringIO(text), dtype=np.float64, comments="#", ndmin=2)
        except (ValueError, OSError, UnicodeDecodeError) as exc:
            msg = " ".join(str(exc).split())
            raise InputError(
                f"{origin}: cannot parse the cross-calibration matrix ({msg})"
            ) from None
    else:
        try:
            m = np.asarray(source, dtype=np.float64)
        except (ValueError, TypeError):
            raise InputError(
                f"{origin}: cross-calibration must be a 4x4 list of numbers (4 rows of 4)"
            ) from None
    return _validate_rigid(m, origin)


# --------------------------------------------------------------------------------- writers


def _check_series(path: PathLike, times_s: Any, q_wxyz: Any, t_mm: Any
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    name = _name(path)
    times = np.asarray(times_s, dtype=np.float64)
    q = np.asarray(q_wxyz, dtype=np.float64)
    t = np.asarray(t_mm, dtype=np.float64)
    if times.ndim != 1 or q.shape != (times.size, 4) or t.shape != (times.size, 3):
        raise InputError(
            f"{name}: need times (N,), quaternions (N, 4) and translations (N, 3), got "
            f"{times.shape}, {q.shape} and {t.shape}"
        )
    if not (np.isfinite(times).all() and np.isfinite(q).all() and np.isfinite(t).all()):
        raise InputError(f"{name}: cannot write non-finite times or poses")
    if times.size > 1 and np.any(np.diff(times) <= 0):
        raise InputError(f"{name}: times must be strictly increasing")
    if np.any(np.linalg.norm(q, axis=-1) <= 1e-12):
        raise InputError(f"{name}: cannot write a zero quaternion")
    return times, q, t


def _r(x: float) -> str:
    """Shortest text that reads back to the same float64."""
    return repr(float(x))


def write_tracking_csv(path: PathLike, times_s: Any, q_wxyz: Any, t_mm: Any) -> None:
    """Write a csv tracking log that :func:`read_tracking` reads back exactly.

    Parameters
    ----------
    path : str or os.PathLike
        Output file, written atomically.
    times_s : array_like, shape (N,)
        Sample times in seconds (log clock), strictly increasing.
    q_wxyz : array_like, shape (N, 4)
        Marker orientation (marker -> device), quaternion with the scalar first.
    t_mm : array_like, shape (N, 3)
        Marker position in the device frame, mm.
    """
    times, q, t = _check_series(path, times_s, q_wxyz, t_mm)
    out = [",".join(CSV_HEADER)]
    for i in range(times.size):
        out.append(",".join(_r(v) for v in (times[i], *t[i], *q[i])))
    write_text_atomic(path, "\n".join(out) + "\n")


def write_tracking_xpace(
    path: PathLike,
    times_s: Any,
    q_wxyz: Any,
    t_mm: Any,
    *,
    initial_pose_q: Any = None,
    initial_pose_t: Any = None,
    missing_every: int = 0,
) -> None:
    """Write a libXPACE-style log that :func:`read_tracking` reads back.

    Parameters
    ----------
    path : str or os.PathLike
        Output file, written atomically.
    times_s : array_like, shape (N,)
        Sample times in seconds, >= 0, strictly increasing. Written as integer microseconds,
        so they read back rounded to 1 us.
    q_wxyz : array_like, shape (N, 4)
        Marker rotation relative to the initial pose, scalar first (written ``( x y z ) w``).
    t_mm : array_like, shape (N, 3)
        Marker translation relative to the initial pose, device (scanner) frame, mm.
    initial_pose_q : array_like, shape (4,), optional
        Initial marker orientation, scalar first. Default identity.
    initial_pose_t : array_like, shape (3,), optional
        Initial marker position, mm. Default zero.
    missing_every : int
        If > 0, a missing-sample line ``[1] - -.-- ...`` follows every ``missing_every``-th
        sample (they read back as ``n_missing``). 0 writes none.
    """
    times, q, t = _check_series(path, times_s, q_wxyz, t_mm)
    name = _name(path)
    us = np.rint(times * 1e6)
    if times.size and us[0] < 0:
        raise InputError(f"{name}: XPACE times must be >= 0 s")
    if us.size > 1 and np.any(np.diff(us) <= 0):
        raise InputError(f"{name}: XPACE times must be at least 1 us apart")
    q_init = np.asarray((1.0, 0.0, 0.0, 0.0) if initial_pose_q is None else initial_pose_q,
                        dtype=np.float64)
    t_init = np.asarray((0.0, 0.0, 0.0) if initial_pose_t is None else initial_pose_t,
                        dtype=np.float64)
    if q_init.shape != (4,) or t_init.shape != (3,):
        raise InputError(f"{name}: initial pose needs q (4,) and t (3,), got {q_init.shape}, "
                         f"{t_init.shape}")
    if int(missing_every) < 0:
        raise InputError(f"{name}: missing_every must be >= 0, got {missing_every}")

    def pose(tt: np.ndarray, qq: np.ndarray) -> str:
        return (f"{_r(tt[0])} {_r(tt[1])} {_r(tt[2])} ( {_r(qq[1])} {_r(qq[2])} {_r(qq[3])} ) "
                f"{_r(qq[0])}")

    out = [
        XPACE_MAGIC,
        "# frame time x_mm y_mm z_mm ( qx qy qz ) q0 status diff_distance diff_rotation "
        "accept_decision",
        "# the data are in scanner coordinates, see start log file for transform",
        "# status(+ ~ !)=(ok suspect error) decision(+ - *)=(accept reject off)",
        "# [n] - --.- ... marks a non-critical error (e.g. missing tracking data), n is the "
        "number of errors",
        "# pose data listed are relative to the initital pose",
        "@" + pose(t_init, q_init),
        "#",
    ]
    missing = "[1] - -.-- -.-- -.-- ( -.-- -.-- -.-- ) -.-- - -.-- -.-- -"
    for i in range(times.size):
        out.append(f"{i + 1} {int(us[i])} {pose(t[i], q[i])} + 0 0 *")
        if missing_every > 0 and (i + 1) % missing_every == 0:
            out.append(missing)
    write_text_atomic(path, "\n".join(out) + "\n")


def cross_calibration_text(matrix: Any, path: PathLike | None = None) -> str:
    """The text of a cross-calibration file (see :func:`write_cross_calibration`); ``path``
    names the file in the error for a matrix that is not rigid."""
    m = _validate_rigid(np.asarray(matrix, dtype=np.float64), _name(path) if path is not None else "matrix")
    import io

    buf = io.StringIO()
    np.savetxt(
        buf,
        m,
        fmt="%.17g",
        header="mocorecon cross-calibration X = patient_from_device (4x4, rigid, mm; "
        "device coordinates -> patient LPS coordinates)",
    )
    return buf.getvalue()


def write_cross_calibration(path: PathLike, matrix: Any) -> None:
    """Write the cross-calibration ``X = patient_from_device`` as a 4x4 text matrix.

    Parameters
    ----------
    path : str or os.PathLike
        Output file (``numpy.loadtxt`` format with a ``#`` header), written atomically.
    matrix : array_like, shape (4, 4)
        Rigid transform, device -> patient (LPS) coordinates, mm. Validated like
        :func:`read_cross_calibration`.
    """
    write_text_atomic(path, cross_calibration_text(matrix, path))
