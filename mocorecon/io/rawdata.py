"""I/O-free container for Cartesian (or trajectory-carrying) raw MR data.

:class:`RawData` holds what :func:`mocorecon.io.ismrmrd.read_ismrmrd` extracts from an ISMRMRD
file, as plain numpy arrays: the imaging readouts, their encoding counters, time stamps and slice
geometry, plus optional noise and parallel-imaging calibration readouts and the encoding
information of the XML header. It does no I/O and no physics; it only checks that the arrays fit
together.

Frames and units (DESIGN sections 1 and 3)
------------------------------------------
- ``read_dir``, ``phase_dir``, ``slice_dir`` and ``position`` are in the patient frame **P**
  (ISMRMRD LPS, mm, relative to isocentre), one row per readout.
- ``time_s`` is scanner time in seconds, float64: ``acquisition_time_stamp * tick_s``.
- ``kspace`` is always in the section-3 sign convention (the image is the centred *inverse* FFT
  of motion-free Cartesian data). ``kspace_sign`` records how the file's samples were turned into
  that convention: ``"ismrmrd"`` (kept as stored) or ``"conjugate"`` (complex-conjugated on
  reading, as for Siemens data). Writers undo that step, so a read/write round trip reproduces
  the file's samples.
- The readout is the full encoded readout: oversampling is *not* removed and
  ``center_sample`` indexes the k-space centre within it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

__all__ = ["RawData"]

_KSPACE_SIGNS = ("ismrmrd", "conjugate")


def _int_vector(name: str, value: Any, n: int) -> np.ndarray:
    """Return ``value`` as an int64 array of shape ``(n,)`` (``None`` gives zeros)."""
    if value is None:
        return np.zeros(n, dtype=np.int64)
    arr = np.asarray(value)
    if arr.ndim == 0:
        arr = np.full(n, arr)
    if arr.shape != (n,):
        raise ValueError(f"RawData.{name}: shape {arr.shape}, expected ({n},)")
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        if not np.all(np.isfinite(arr)) or not np.all(arr == np.round(arr)):
            raise ValueError(f"RawData.{name}: values must be integers")
    return arr.astype(np.int64, copy=False)


def _vec3_rows(name: str, value: Any, n: int) -> np.ndarray:
    """Return ``value`` as a float64 array of shape ``(n, 3)``; a ``(3,)`` vector is repeated."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape == (3,):
        arr = np.broadcast_to(arr, (n, 3)).copy()
    if arr.shape != (n, 3):
        raise ValueError(f"RawData.{name}: shape {arr.shape}, expected ({n}, 3) or (3,)")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"RawData.{name}: non-finite values")
    return arr


def _triple(name: str, value: Any, dtype: type) -> np.ndarray:
    arr = np.asarray(value, dtype=dtype)
    if arr.shape != (3,):
        raise ValueError(f"RawData.{name}: shape {arr.shape}, expected (3,)")
    return arr


def _limits(name: str, value: Any, data: np.ndarray) -> tuple[int, int]:
    if value is None:
        if data.size == 0:
            return (0, 0)
        return (int(data.min()), int(data.max()))
    lo, hi = (int(v) for v in value)
    return (lo, hi)


@dataclass
class RawData:
    """Imaging readouts of one ISMRMRD encoding, with geometry, timing and header information.

    All per-readout arrays share the first axis (``n_readouts``), in file order.

    Attributes
    ----------
    kspace : numpy.ndarray
        complex64, ``(n_readouts, n_coils, n_samples)``. Imaging readouts (including those
        flagged ``ACQ_IS_PARALLEL_CALIBRATION_AND_IMAGING``), section-3 sign convention, full
        encoded readout (oversampling not removed).
    e1, e2, slice : numpy.ndarray
        int64, ``(n_readouts,)``. ``idx.kspace_encode_step_1``, ``_2`` and ``idx.slice``.
    time_s : numpy.ndarray
        float64, ``(n_readouts,)``. Scanner time, s: ``acquisition_time_stamp * tick_s``.
    center_sample : numpy.ndarray
        int64, ``(n_readouts,)``. Index of the k-space centre sample within each readout
        (a scalar is broadcast).
    read_dir, phase_dir, slice_dir : numpy.ndarray
        float64, ``(n_readouts, 3)``. Unit direction cosines in the patient frame (LPS). A
        ``(3,)`` vector is repeated for every readout.
    position : numpy.ndarray
        float64, ``(n_readouts, 3)``. Centre of the excited slice or slab, patient frame (LPS),
        mm. A ``(3,)`` vector is repeated.
    encoded_matrix : numpy.ndarray
        int64, ``(3,)``. ``encoding[0].encodedSpace.matrixSize`` (x = readout, incl.
        oversampling).
    encoded_fov_mm : numpy.ndarray
        float64, ``(3,)``. ``encodedSpace.fieldOfView_mm``, mm (z is the slice thickness for 2D).
    recon_matrix : numpy.ndarray
        int64, ``(3,)``. ``reconSpace.matrixSize``.
    recon_fov_mm : numpy.ndarray
        float64, ``(3,)``. ``reconSpace.fieldOfView_mm``, mm.
    center_e1, center_e2 : int
        k-space centre line / partition (``encodingLimits.kspace_encoding_step_1/2.center``).
    average, repetition, contrast, segment, phase, set : numpy.ndarray or None
        int64, ``(n_readouts,)``. The other encoding counters; ``None`` gives zeros.
    flags : numpy.ndarray or None
        uint64, ``(n_readouts,)``. ISMRMRD acquisition flags of each readout; ``None`` gives
        zeros (writers then set the usual first/last flags).
    acquisition_index : numpy.ndarray or None
        int64, ``(n_readouts,)``. Index of each readout among all acquisitions of the source
        file (for messages); ``None`` gives ``arange(n_readouts)``.
    calib_kspace : numpy.ndarray or None
        complex64, ``(n_cal, n_coils, n_samples)``. Readouts flagged
        ``ACQ_IS_PARALLEL_CALIBRATION`` only (not imaging), same sign convention; ``None`` if
        there are none.
    calib_e1, calib_e2, calib_slice : numpy.ndarray or None
        int64, ``(n_cal,)``. Their encoding counters.
    calib_time_s : numpy.ndarray or None
        float64, ``(n_cal,)``. Scanner time of each calibration readout, s (so that motion
        can be matched to them); ``None`` gives the time of the first imaging readout.
    noise : numpy.ndarray or None
        complex64, ``(n_noise_samples, n_coils)``. Samples of all noise readouts stacked, same
        sign convention; ``None`` if there are none.
    traj : numpy.ndarray or None
        float32, ``(n_readouts, n_samples, trajectory_dimensions)``. Stored trajectory of
        non-Cartesian data, in the file's units; ``None`` when the file stores none.
    e1_limits, e2_limits, slice_limits : tuple of int or None
        ``(minimum, maximum)`` from ``encodingLimits``; ``None`` uses the data's range.
    vendor : str
        ``acquisitionSystemInformation.systemVendor`` or ``""``.
    patient_position : str
        ``measurementInformation.patientPosition`` (``"HFS"``, ...) or ``""``.
    trajectory : str
        ``encoding[0].trajectory`` (``"cartesian"``, ``"radial"``, ...).
    kspace_sign : str
        ``"ismrmrd"`` or ``"conjugate"``: the sign step applied on reading (see module notes).
    source : str
        Path of the file the data came from (``""`` if built in memory).
    tick_s : float
        Length of one time-stamp tick, s (2.5 ms by default).
    header_xml : str
        The ISMRMRD XML header as stored (``""`` if built in memory).
    counts_by_flag : dict of str to int
        Acquisition counts of the source file: ``"total"``, ``"imaging"`` (readouts kept here),
        ``"calibration"``, ``"noise"``, ``"skipped"``, and each ``ACQ_IS_*`` flag name that occurs.
    warnings : list of str
        Warnings issued while reading.
    has_timestamps : bool or None
        False when every imaging time stamp is zero; ``None`` computes it from ``time_s``.
    sample_time_us : float
        Dwell time of the imaging readouts, µs (0 if unknown).
    noise_sample_time_us : float
        Dwell time of the noise readouts, µs (0 if unknown: taken equal to the imaging one).
    """

    kspace: npt.NDArray[np.complex64]
    e1: npt.NDArray[np.int64]
    e2: npt.NDArray[np.int64]
    slice: npt.NDArray[np.int64]
    time_s: npt.NDArray[np.float64]
    center_sample: npt.NDArray[np.int64]
    read_dir: npt.NDArray[np.float64]
    phase_dir: npt.NDArray[np.float64]
    slice_dir: npt.NDArray[np.float64]
    position: npt.NDArray[np.float64]
    encoded_matrix: npt.NDArray[np.int64]
    encoded_fov_mm: npt.NDArray[np.float64]
    recon_matrix: npt.NDArray[np.int64]
    recon_fov_mm: npt.NDArray[np.float64]
    center_e1: int
    center_e2: int
    average: npt.NDArray[np.int64] | None = None
    repetition: npt.NDArray[np.int64] | None = None
    contrast: npt.NDArray[np.int64] | None = None
    segment: npt.NDArray[np.int64] | None = None
    phase: npt.NDArray[np.int64] | None = None
    set: npt.NDArray[np.int64] | None = None
    flags: npt.NDArray[np.uint64] | None = None
    acquisition_index: npt.NDArray[np.int64] | None = None
    calib_kspace: npt.NDArray[np.complex64] | None = None
    calib_e1: npt.NDArray[np.int64] | None = None
    calib_e2: npt.NDArray[np.int64] | None = None
    calib_slice: npt.NDArray[np.int64] | None = None
    calib_time_s: npt.NDArray[np.float64] | None = None
    noise: npt.NDArray[np.complex64] | None = None
    traj: npt.NDArray[np.float32] | None = None
    e1_limits: tuple[int, int] | None = None
    e2_limits: tuple[int, int] | None = None
    slice_limits: tuple[int, int] | None = None
    vendor: str = ""
    patient_position: str = ""
    trajectory: str = "cartesian"
    kspace_sign: str = "ismrmrd"
    source: str = ""
    tick_s: float = 2.5e-3
    header_xml: str = ""
    counts_by_flag: dict[str, int] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    has_timestamps: bool | None = None
    sample_time_us: float = 0.0
    noise_sample_time_us: float = 0.0

    def __post_init__(self) -> None:
        k = np.asarray(self.kspace)
        if k.ndim != 3:
            raise ValueError(
                f"RawData.kspace: shape {k.shape}, expected (n_readouts, n_coils, n_samples)"
            )
        self.kspace = k.astype(np.complex64, copy=False)
        n, n_coils, n_samples = self.kspace.shape

        for name in ("e1", "e2", "slice", "center_sample", "average", "repetition", "contrast",
                     "segment", "phase", "set"):
            setattr(self, name, _int_vector(name, getattr(self, name), n))
        if self.acquisition_index is None:
            self.acquisition_index = np.arange(n, dtype=np.int64)
        else:
            self.acquisition_index = _int_vector("acquisition_index", self.acquisition_index, n)
        if self.flags is None:
            self.flags = np.zeros(n, dtype=np.uint64)
        else:
            flags = np.asarray(self.flags)
            if flags.ndim == 0:
                flags = np.full(n, flags)
            if flags.shape != (n,):
                raise ValueError(f"RawData.flags: shape {flags.shape}, expected ({n},)")
            self.flags = flags.astype(np.uint64, copy=False)

        t = np.asarray(self.time_s)
        if t.ndim == 0:
            t = np.full(n, t, dtype=np.float64)
        if t.shape != (n,):
            raise ValueError(f"RawData.time_s: shape {t.shape}, expected ({n},)")
        if t.dtype != np.float64 and np.issubdtype(t.dtype, np.floating) and t.dtype.itemsize < 8:
            # Refuse silently degraded clocks: float32 cannot hold scanner time to 2.5 ms.
            raise ValueError("RawData.time_s: must be float64 (float32 cannot hold scanner time)")
        self.time_s = t.astype(np.float64, copy=False)
        if not np.all(np.isfinite(self.time_s)):
            raise ValueError("RawData.time_s: non-finite values")

        for name in ("read_dir", "phase_dir", "slice_dir", "position"):
            setattr(self, name, _vec3_rows(name, getattr(self, name), n))

        self.encoded_matrix = _triple("encoded_matrix", self.encoded_matrix, np.int64)
        self.recon_matrix = _triple("recon_matrix", self.recon_matrix, np.int64)
        self.encoded_fov_mm = _triple("encoded_fov_mm", self.encoded_fov_mm, np.float64)
        self.recon_fov_mm = _triple("recon_fov_mm", self.recon_fov_mm, np.float64)
        self.center_e1 = int(self.center_e1)
        self.center_e2 = int(self.center_e2)

        if n and (np.any(self.center_sample < 0) or np.any(self.center_sample >= n_samples)):
            raise ValueError(f"RawData.center_sample: outside 0..{n_samples - 1}")

        if self.calib_kspace is not None:
            ck = np.asarray(self.calib_kspace)
            if ck.ndim != 3 or ck.shape[1:] != (n_coils, n_samples):
                raise ValueError(
                    f"RawData.calib_kspace: shape {ck.shape}, expected (n_cal, {n_coils}, "
                    f"{n_samples})"
                )
            self.calib_kspace = ck.astype(np.complex64, copy=False)
            n_cal = ck.shape[0]
            for name in ("calib_e1", "calib_e2", "calib_slice"):
                setattr(self, name, _int_vector(name, getattr(self, name), n_cal))
            first = float(np.min(self.time_s)) if n else 0.0
            ct = np.full(n_cal, first) if self.calib_time_s is None else np.asarray(self.calib_time_s, np.float64)
            if ct.ndim == 0:
                ct = np.full(n_cal, float(ct))
            if ct.shape != (n_cal,) or not np.all(np.isfinite(ct)):
                raise ValueError(f"RawData.calib_time_s: shape {ct.shape} or values invalid, "
                                 f"expected ({n_cal},) finite")
            self.calib_time_s = ct
        else:
            self.calib_e1 = self.calib_e2 = self.calib_slice = self.calib_time_s = None

        if self.noise is not None:
            nz = np.asarray(self.noise)
            if nz.ndim != 2 or nz.shape[1] != n_coils:
                raise ValueError(
                    f"RawData.noise: shape {nz.shape}, expected (n_noise_samples, {n_coils})"
                )
            self.noise = nz.astype(np.complex64, copy=False)

        if self.traj is not None:
            tr = np.asarray(self.traj)
            if tr.ndim != 3 or tr.shape[:2] != (n, n_samples):
                raise ValueError(
                    f"RawData.traj: shape {tr.shape}, expected ({n}, {n_samples}, dims)"
                )
            self.traj = tr.astype(np.float32, copy=False)

        self.e1_limits = _limits("e1_limits", self.e1_limits, self.e1)
        self.e2_limits = _limits("e2_limits", self.e2_limits, self.e2)
        self.slice_limits = _limits("slice_limits", self.slice_limits, self.slice)

        if self.kspace_sign not in _KSPACE_SIGNS:
            raise ValueError(
                f"RawData.kspace_sign: {self.kspace_sign!r}, expected one of {_KSPACE_SIGNS}"
            )
        self.tick_s = float(self.tick_s)
        if not (np.isfinite(self.tick_s) and self.tick_s > 0):
            raise ValueError(f"RawData.tick_s: {self.tick_s} must be a positive number")
        if self.has_timestamps is None:
            self.has_timestamps = bool(np.any(self.time_s != 0))
        self.sample_time_us = float(self.sample_time_us)
        self.noise_sample_time_us = float(self.noise_sample_time_us)

    # ------------------------------------------------------------------ properties
    @property
    def n_readouts(self) -> int:
        """Number of imaging readouts."""
        return int(self.kspace.shape[0])

    @property
    def n_coils(self) -> int:
        """Number of receive channels (``active_channels``)."""
        return int(self.kspace.shape[1])

    @property
    def n_samples(self) -> int:
        """Samples per readout (full encoded readout, oversampling included)."""
        return int(self.kspace.shape[2])

    @property
    def n_slices(self) -> int:
        """Number of distinct ``idx.slice`` values among the imaging readouts."""
        return int(np.unique(self.slice).size)

    @property
    def is_3d(self) -> bool:
        """True for a 3D encoding (``encoded_matrix[2] > 1``)."""
        return bool(self.encoded_matrix[2] > 1)

    @property
    def time_span_s(self) -> float:
        """``max(time_s) - min(time_s)`` over the imaging readouts, s (0 when empty)."""
        if self.time_s.size == 0:
            return 0.0
        return float(self.time_s.max() - self.time_s.min())

    @property
    def oversampling(self) -> float:
        """Readout oversampling factor: encoded over recon FOV along x (1 when unknown)."""
        if self.recon_fov_mm[0] > 0:
            return float(self.encoded_fov_mm[0] / self.recon_fov_mm[0])
        return 1.0

    def __repr__(self) -> str:
        return (
            f"RawData(n_readouts={self.n_readouts}, n_coils={self.n_coils}, "
            f"n_samples={self.n_samples}, encoded_matrix={self.encoded_matrix.tolist()}, "
            f"recon_matrix={self.recon_matrix.tolist()}, n_slices={self.n_slices}, "
            f"trajectory={self.trajectory!r}, vendor={self.vendor!r}, "
            f"kspace_sign={self.kspace_sign!r}, source={self.source!r})"
        )
