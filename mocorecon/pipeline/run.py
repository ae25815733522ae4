"""The end-to-end pipeline: ISMRMRD and tracking log in, image + affine + stats out.

:func:`reconstruct` validates every input first (paths, log, cross-calibration, coverage of
the scan by the log), then reconstructs each volume (3D) or slice (2D) with
:func:`mocorecon.reconstruction.reconstruct_samples`, crops the readout oversampling away,
and, only when asked to, writes the NIfTI, its JSON sidecar and the motion plot.

Choices where DESIGN is silent
------------------------------
- Readout (and phase) oversampling is handled exactly: the problem is solved on a grid that
  spans the encoded FOV with the recon voxel size, then cropped to the reconSpace matrix.
- Averages are not averaged before the solve: every repeat is a separate sample (at its own
  pose), which is the least-squares average when nothing moved.
- 2D stacks: each slice is solved on its own with the in-plane part of its ``B`` (rotation
  about the slice axis, read/phase translation); the through-plane part is reported.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import os
import time
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..coils.compression import svd_compression
from ..errors import ConfigError, InputError
from ..geometry.frames import (
    PATIENT_POSITION_DEVICE,
    magnet_cross_calibration,
    patient_to_logical_motion,
    slice_matrix,
)
from ..geometry.grid import affine_lps, affine_ras, centre_crop, centre_pad, stack_affine
from ..io.detect import read_raw
from ..io.ismrmrd.header import sequence_info
from ..io.nifti import read_nifti
from ..io.outputs import (
    OutputPlan,
    generated_by,
    group_path,
    plan_outputs,
    software_versions,
    sources,
    write_outputs,
)
from ..io.rawdata import RawData
from ..io.tracking import read_cross_calibration, read_tracking
from ..kspace.cartesian import cartesian_kspace
from ..kspace.trajectory import trajectory_kspace
from ..motion.readout_motion import inplane_motion, motion_parameters, motion_summary, readout_motion
from ..reconstruction import ReconOptions, reconstruct_samples
from .config import ReconConfig, check_refine, config_from_dict, load_config

__all__ = ["reconstruct", "refine_calibration", "Reconstruction", "cross_calibration_for"]

log = logging.getLogger("mocorecon")

@dataclass(repr=False)
class Reconstruction:
    """Result of :func:`reconstruct`.

    Attributes
    ----------
    image : Tensor (N0, N1, N2[, V]), complex64
        The object in its reference pose; axes (read, phase, slice[, volume]). For a 2D stack
        that had to be split (non-uniform spacing or mixed orientations) this is the first
        group; ``stats["slice_groups"]`` lists them and ``write=True`` writes one file each.
    affine : ndarray (4, 4)
        Voxel -> RAS mm, as written to the NIfTI (sform and qform).
    affine_lps : ndarray (4, 4)
        Voxel -> patient LPS mm.
    stats : dict
        Everything the JSON sidecar records.
    outputs : list of Path
        Files written (empty unless ``write=True`` or :meth:`save`).
    config : ReconConfig or None
        The validated config the result was made from (paths absolute).
    """

    image: Tensor
    affine: np.ndarray
    affine_lps: np.ndarray
    stats: dict[str, Any] = field(default_factory=dict)
    outputs: list[Path] = field(default_factory=list)
    config: ReconConfig | None = None
    #: every slice group as (image, affine_lps): what the NIfTI files hold
    _groups: list[tuple[Tensor, np.ndarray]] = field(default_factory=list)
    #: the motion plot's data (times, rotations, translations, reference time, title), if one is configured
    _plot: dict[str, Any] | None = None
    _refined_x: Any = field(default=None, repr=False)

    def __repr__(self) -> str:
        shape = "x".join(str(n) for n in self.image.shape)
        dtype = str(self.image.dtype).removeprefix("torch.")
        rows = "; ".join(" ".join(f"{v:.4g}" for v in row) for row in np.asarray(self.affine)[:3])
        its = [int(r["iterations"]) for r in self.stats.get("solver", [])]
        it_text = "?" if not its else str(its[0]) if len(its) == 1 else f"{min(its)}..{max(its)} over {len(its)} solves"
        return f"Reconstruction(image {shape} {dtype}, affine_ras [{rows}], iterations {it_text})"

    def save(self, path: str | os.PathLike[str], *, complex_output: bool | None = None) -> list[Path]:
        """Write the NIfTI and its JSON sidecar exactly as ``mocorecon recon`` does.

        The outputs are checked first (none may overwrite an input; extensions and folders as
        for ``recon``), then written together, all or none (:mod:`mocorecon.io.outputs`). A
        split 2D stack also writes ``<name>_group<N>`` files, and a ``motion_plot`` in the config
        is written too. The sidecar records ``path`` as the output.

        Parameters
        ----------
        path : str or os.PathLike
            ``.nii`` or ``.nii.gz``; the sidecar goes next to it (``out.nii.gz`` -> ``out.json``).
        complex_output : bool, optional
            complex64 instead of magnitude float32; default: the config's ``complex``.

        Returns
        -------
        list of Path
            The NIfTI files, then the plot (also in :attr:`outputs`).
        """
        if self.config is None or not self._groups:
            raise ValueError("Reconstruction.save needs the result of mocorecon.reconstruct (it has no config)")
        changes: dict[str, Any] = {"output": Path(os.path.abspath(os.fspath(path)))}
        if complex_output is not None:
            changes["complex"] = bool(complex_output)
        cfg = dataclasses.replace(self.config, **changes)
        plan = plan_outputs(cfg)
        stats = {k: v for k, v in self.stats.items() if k != "provenance"}
        stats["parameters"] = cfg.to_dict()
        if cfg.motion_plot is not None and self._plot is None:
            msg = _no_plot_message(cfg)
            stats["warnings"] = [*stats.get("warnings", []), msg]
            warnings.warn(msg, UserWarning, stacklevel=2)
        self.outputs = self._write(plan, stats, cfg)
        return self.outputs

    def _write(self, plan: OutputPlan, stats: dict[str, Any], cfg: ReconConfig) -> list[Path]:
        """Every output of ``plan``: the slice groups' NIfTIs, their sidecars and the motion plot."""
        figure = None
        if self._plot is not None and plan.motion_plot is not None:
            from ..io.plots import motion_plot_figure

            figure = motion_plot_figure(**self._plot)
        stats["warnings"] = list(dict.fromkeys(stats.get("warnings", [])))
        return write_outputs(plan, [(img.numpy(), aff) for img, aff in self._groups], stats,
                             complex_output=cfg.complex, motion_plot=figure, refined_calibration=self._refined_x)


def cross_calibration_for(cfg: ReconConfig, raw: RawData | None, fmt: str,
                          notes: list[str] | None = None) -> np.ndarray:
    """``X = patient_from_device`` from the config, or the XPACE default.

    The config gives a file, an inline 4x4 list or the word ``identity``. Without one, XPACE
    logs (in the magnet's frame) take the patient-position matrix of the header, and that choice
    is appended to ``notes`` (the sidecar's ``warnings``) and warned about; csv and matrices logs
    are a usage error naming ``cross_calibration``, because a silent identity gives a wrong
    correction.
    """
    if cfg.cross_calibration is not None:
        src = cfg.cross_calibration
        if isinstance(src, str) and src == "identity":
            return np.eye(4)
        origin = f"{cfg.source}: cross_calibration"
        return read_cross_calibration(src if isinstance(src, list) else str(src), origin=origin)
    if fmt == "xpace":
        pos = (raw.patient_position if raw is not None else "").upper()
        if pos not in PATIENT_POSITION_DEVICE:
            raise ConfigError(f"{cfg.source}: key 'cross_calibration': XPACE logs are in scanner "
                              f"coordinates and the patient position {pos or '(none)'!r} is not one of "
                              f"{', '.join(PATIENT_POSITION_DEVICE)}; give cross_calibration explicitly")
        X = magnet_cross_calibration(pos)
        msg = (f"{cfg.tracking}: no cross_calibration given; using the XPACE default for patient position "
               f"{pos}, patient_from_device = diag({', '.join(f'{v:g}' for v in np.diag(X)[:3])}) (set "
               "cross_calibration to your site's calibration to override)")
        if notes is not None:
            notes.append(msg)
        warnings.warn(msg, UserWarning, stacklevel=3)
        return X
    raise ConfigError(f"{cfg.source}: key 'cross_calibration' is required with a {fmt} tracking log "
                      f"({cfg.tracking}): give the 4x4 patient_from_device matrix (a text file or an inline list), "
                      "or 'identity' if the log is already in patient coordinates (--cross-calibration identity)")


def _read_log(cfg: ReconConfig) -> Any:
    """The tracking log, checked to hold rigid poses (errors name the file and line)."""
    log_data = read_tracking(str(cfg.tracking), cfg.tracking_format)
    log_data.require_rigid()
    return log_data


def _check_raw(cfg: ReconConfig, raw: RawData, nd: int, grid: tuple[int, ...], use_motion: bool) -> int:
    """Data checks before the solve: some signal, and a problem that fits in memory.

    The memory bound is ``max_memory`` (default: 75% of the memory available, divided by the
    parallel jobs of a batch). Returns the coil chunk that keeps the estimate under it (the
    Toeplitz operator and the NUFFTs process that many coils at a time); a problem that does
    not fit even one coil at a time is refused here, before the solve, naming the minimum."""
    from ..memory import format_bytes, memory_bound, plan_coil_chunk, process_rss_bytes

    if not np.any(raw.kspace):
        raise InputError(f"{cfg.kspace}: every imaging k-space sample is zero ({raw.n_readouts} readouts of "
                         f"{raw.n_coils} coils): there is no signal to reconstruct")
    n_solves = len(set(raw.slice.tolist())) if nd == 2 else 1
    n_states = cfg.max_states if use_motion and cfg.coil_mode in ("auto", "states") else 1
    baseline = process_rss_bytes()  # the process now: libraries and the data as read
    try:
        bound = memory_bound(cfg.max_memory, baseline=baseline)
    except ValueError as exc:
        raise ConfigError(f"{cfg.source}: key 'max_memory': {exc}") from None
    raw_bytes = int(raw.kspace.nbytes)  # the whitened copy
    coils = int(cfg.virtual_coils) if cfg.virtual_coils else raw.n_coils
    chunk, need = plan_coil_chunk(bound, grid, coils, raw.n_readouts * raw.n_samples // n_solves, n_states,
                                  raw_bytes, baseline)
    if chunk == 0:
        em = "x".join(str(int(v)) for v in raw.encoded_matrix)
        rm = "x".join(str(int(v)) for v in raw.recon_matrix)
        field = ("reconSpace.matrixSize " + rm) if np.prod(raw.recon_matrix.astype(float)) >= np.prod(
            raw.encoded_matrix.astype(float)) else ("encodedSpace.matrixSize " + em)
        raise InputError(f"{cfg.kspace}: header: encoding[0].{field}: the reconstruction needs at least "
                         f"{format_bytes(need)} of memory (solve grid {'x'.join(map(str, grid))}, {coils} "
                         f"coils, one coil at a time), more than the {format_bytes(bound or 0)} allowed "
                         + ("(max_memory)" if cfg.max_memory not in (None, "auto") else
                            "(max_memory, default 75% of the available memory)"))
    return chunk


def _check_inputs(cfg: ReconConfig, write: bool) -> OutputPlan | None:
    """Cheap checks before any expensive work: the inputs exist and, when writing, every output
    path is resolved and checked against the inputs and its destination
    (:func:`mocorecon.io.outputs.plan_outputs`); returns that plan."""
    for key in ("kspace", "tracking", "coil_maps"):
        p = getattr(cfg, key)
        if p is None:
            continue
        if not Path(p).exists():
            raise InputError(f"{p}: {key} file not found")
        if Path(p).is_dir():
            raise InputError(f"{p}: {key} is a folder, not a file")
    if isinstance(cfg.cross_calibration, Path):
        if not cfg.cross_calibration.exists():
            raise InputError(f"{cfg.cross_calibration}: cross_calibration file not found")
        if cfg.cross_calibration.is_dir():
            raise InputError(f"{cfg.cross_calibration}: cross_calibration is a folder, not a file")
    return plan_outputs(cfg) if write else None


def _prewhiten(raw: RawData) -> tuple[np.ndarray, np.ndarray | None, float]:
    """Whiten coils with the noise covariance ``Psi = E[n n^H] = L L^H``: ``y <- L^-1 y``.

    The noise readouts' covariance is scaled by the ratio of their dwell time to the imaging
    readouts' (``sample_time_us``): noise power per sample grows with the bandwidth, and
    scanners often acquire noise at another bandwidth. Computed in float64.

    Returns the whitened k-space, ``L^-1`` (None when there is too little noise data) and the
    root-mean-square noise standard deviation of the coils, ``sqrt(trace(Psi) / C)``: the
    image is divided by it, so whitened reconstructions are in SNR units (noise standard
    deviation of one coil sample = 1) and do not depend on the file's scale.
    """
    if raw.noise is None or raw.noise.shape[0] < 2 * raw.n_coils:
        return raw.kspace, None, 1.0
    n = torch.from_numpy(raw.noise.astype(np.complex128))
    peak = float(n.abs().max())
    if not (peak > 0 and np.isfinite(peak)):
        warnings.warn(f"{raw.source}: noise readouts are all zero; not pre-whitening", UserWarning, stacklevel=3)
        return raw.kspace, None, 1.0
    ns = n / peak  # covariance of O(1) numbers, then scaled back: no under- or overflow
    psi = (ns.conj().T @ ns).T / n.shape[0]
    if raw.noise_sample_time_us > 0 and raw.sample_time_us > 0:
        psi = psi * (raw.noise_sample_time_us / raw.sample_time_us)
    try:
        L = torch.linalg.cholesky(psi)
    except RuntimeError:
        warnings.warn(f"{raw.source}: noise covariance is not positive definite; not pre-whitening",
                      UserWarning, stacklevel=3)
        return raw.kspace, None, 1.0
    Linv = torch.linalg.inv(L) / peak  # L^-1 of the unscaled covariance
    y = torch.einsum("ij,rjs->ris", Linv.to(torch.complex64), torch.from_numpy(raw.kspace))
    noise_rms = peak * float(torch.sqrt(torch.diagonal(psi).real.mean()))
    return y.numpy(), Linv.to(torch.complex64).numpy(), noise_rms


def _compress_coils(kspace: np.ndarray, cfg: ReconConfig) -> tuple[np.ndarray, np.ndarray | None, dict[str, Any]]:
    """SVD coil compression (:func:`mocorecon.coils.compression.svd_compression`) of (whitened)
    k-space (R, C, S) to ``virtual_coils``, or to the fewest that keep ``coil_compression`` of
    the energy. Returns the compressed k-space, ``U^H`` (None when off) and the sidecar entry."""
    C = kspace.shape[1]
    want_n, want_e = int(cfg.virtual_coils or 0), float(cfg.coil_compression or 0.0)
    if (want_n <= 0 and want_e <= 0) or C <= 1:
        return kspace, None, {}
    if want_n > C:
        warnings.warn(f"{cfg.kspace}: virtual_coils {want_n} is more than the {C} coils of the data: "
                      f"compressing to {C} (no compression)", UserWarning, stacklevel=2)
    y = torch.from_numpy(kspace)
    Uh, n, kept = svd_compression(y, coil_dim=1, virtual_coils=want_n, energy=want_e)  # (V, C)
    out = torch.einsum("vc,rcs->rvs", Uh, y).numpy()
    return out, Uh.numpy(), {"coil_compression": {"physical_coils": C, "virtual_coils": n,
                                                  "energy_retained": kept}}


def _load_maps(cfg: ReconConfig, raw: RawData, nd: int, matrix: tuple[int, ...],
               whiten: np.ndarray | None) -> np.ndarray | None:
    """User coil maps, ``(C, *matrix)`` in 3D or ``(C, N0, N1, n_slices)`` in 2D (slices in
    ``idx.slice`` order), whitened like the data."""
    if cfg.coil_maps is None:
        return None
    p = str(cfg.coil_maps)
    try:
        if p.endswith(".npy"):
            maps = np.load(p)
        else:
            data, _ = read_nifti(p)
            maps = np.moveaxis(data, -1, 0)
    except (OSError, ValueError) as exc:
        raise InputError(f"{p}: coil_maps: cannot read ({exc})") from None
    n_slices = len(set(raw.slice.tolist()))
    want = (raw.n_coils, *matrix) if nd == 3 else (raw.n_coils, *matrix, n_slices)
    if tuple(maps.shape) != want:
        raise InputError(f"{p}: coil_maps: shape {tuple(maps.shape)}, expected {want} (coils, read, phase, "
                         f"{'slice' if nd == 3 else 'slices'})")
    if not np.isfinite(maps).all():
        raise InputError(f"{p}: coil_maps: contains non-finite values")
    maps = maps.astype(np.complex64)
    if raw.kspace_sign == "conjugate":  # maps in the file's (vendor) convention, like its data
        maps = np.conj(maps)
    if whiten is not None:  # the maps must see the same coil mixing as the data
        maps = np.einsum("ij,j...->i...", whiten, maps).astype(np.complex64)
    if nd == 2:  # index by idx.slice
        order = sorted(set(raw.slice.tolist()))
        full = np.zeros((*maps.shape[:-1], max(order) + 1), np.complex64)
        full[..., order] = maps
        maps = full
    return maps


def _slice_geometry(raw: RawData, rows: np.ndarray | None, src: str
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(read, phase, slice, position) of a slab or slice, checked to be the same on every readout
    and re-orthonormalised (converters round the direction cosines)."""
    sel = np.arange(raw.n_readouts) if rows is None else np.nonzero(rows)[0]
    dirs = [raw.read_dir[sel], raw.phase_dir[sel], raw.slice_dir[sel], raw.position[sel]]
    for name, d, tol in zip(("read_dir", "phase_dir", "slice_dir", "position"), dirs, (1e-3, 1e-3, 1e-3, 1e-2)):
        dev = np.abs(d - d[0]).max()
        if dev > tol:
            bad = int(sel[np.nonzero(np.abs(d - d[0]).max(axis=1) > tol)[0][0]])
            acq = int(raw.acquisition_index[bad]) if raw.acquisition_index is not None else bad
            raise InputError(f"{src}: acquisition {acq}: {name} differs from the "
                             f"first readout of its slice by {dev:.3g} (prospectively updated geometry is not "
                             "supported)")
    r, p_, s_, pos = (d[0].astype(np.float64) for d in dirs)
    r = r / np.linalg.norm(r)
    p_ = p_ - (p_ @ r) * r
    p_ = p_ / np.linalg.norm(p_)
    hand = np.sign(np.dot(np.cross(r, p_), s_)) or 1.0
    return r, p_, hand * np.cross(r, p_), pos


def _calibration(raw: RawData, whiten: np.ndarray | None, slice_index: int | None, nd: int
                 ) -> tuple[Tensor, Tensor, np.ndarray] | None:
    """Calibration-only readouts (for coil maps) of one slice (2D) or all (3D): samples,
    nominal positions (rad/mm) and their rows in ``raw.calib_*``."""
    if raw.calib_kspace is None or raw.calib_kspace.shape[0] == 0 or raw.calib_kspace.shape[2] != raw.n_samples:
        return None
    sel = np.ones(raw.calib_kspace.shape[0], bool) if slice_index is None else raw.calib_slice == slice_index
    if not sel.any():
        return None
    data = raw.calib_kspace[sel]
    if whiten is not None:
        data = np.einsum("ij,rjs->ris", whiten, data)
    k = cartesian_kspace(raw.n_samples, int(raw.center_sample[0]), raw.calib_e1[sel],
                         raw.calib_e2[sel] if nd == 3 else None, raw.center_e1, raw.center_e2,
                         raw.encoded_fov_mm)[..., :nd]
    return torch.from_numpy(np.ascontiguousarray(data)), k, np.nonzero(sel)[0]


def _central_samples(kspace: np.ndarray, k_all: Tensor, rows: np.ndarray, acquired: Tensor,
                     dv: tuple[float, ...], matrix: tuple[int, ...], size: int) -> tuple[Tensor, Tensor] | None:
    """Samples of ``rows`` whose phase encodes lie in the central ``size`` lines: (C, K) and
    their nominal positions (nd, K) in rad/voxel (for gathering ACS across repetitions)."""
    if rows.size == 0:
        return None
    nd = len(matrix)
    k = k_all[rows]  # (r, S, nd) rad/mm
    kv = k * torch.tensor(dv, dtype=k.dtype)
    half = torch.tensor([np.pi * min(size, m) / m for m in matrix], dtype=k.dtype)
    central = (kv[:, :, 1:].abs() <= half[1:]).all(-1) & acquired[rows]  # (r, S)
    if not bool(central.any()):
        return None
    y = torch.from_numpy(np.ascontiguousarray(kspace[rows])).permute(1, 0, 2)[:, central]
    return y, kv[central].T.contiguous().reshape(nd, -1)


def _grid(raw: RawData, nd: int) -> tuple[tuple[int, ...], tuple[float, ...], tuple[int, ...]]:
    """Solve grid (encoded FOV at recon voxel size), voxel size (mm) and recon matrix."""
    rm = [int(v) for v in raw.recon_matrix[:nd]]
    dv = [float(raw.recon_fov_mm[i]) / rm[i] for i in range(nd)]
    grid = [max(rm[i], int(round(float(raw.encoded_fov_mm[i]) / dv[i]))) for i in range(nd)]
    return tuple(grid), tuple(dv), tuple(rm)


def _no_plot_message(cfg: ReconConfig) -> str:
    why = "motion_correction is false" if not cfg.motion_correction else "no tracking log is given"
    return f"{cfg.motion_plot}: motion plot not written: {why}, so there is no motion to plot"


def _count(n: int, noun: str) -> str:
    """``1 iteration``, ``2 iterations``."""
    return f"{n} {noun}{'' if n == 1 else 's'}"


def _volume_label(key: tuple[int, ...], keys: list[tuple[int, ...]], s: int | None, slices: list[Any]) -> str:
    """What progress and errors call one solve: its slice and the counters (repetition,
    contrast, phase, set) that vary, 1-based (``"slice 3/10, repetition 2/4"``); ``"volume"``
    (3D) or ``"slice"`` (one 2D slice) when nothing varies."""
    parts = [f"slice {slices.index(s) + 1}/{len(slices)}"] if s is not None and len(slices) > 1 else []
    for i, name in enumerate(("repetition", "contrast", "phase", "set")):
        values = sorted({k[i] for k in keys})
        if len(values) > 1:
            parts.append(f"{name} {values.index(key[i]) + 1}/{len(values)}")
    return ", ".join(parts) or ("volume" if s is None else "slice")


#: A clock-only refinement models the coils with one set of maps per motion state when at least
#: this fraction of the readouts lie near their state's pose (:func:`_held_pose_fraction`: the
#: motion is a few held poses), else with one set (docs/refinement.md, "The coil model of a clock-only
#: refinement").
_HELD_POSES_MIN_FRACTION = 0.98
#: ... within this fraction of the states' tolerance (0.5 mm of the default 2 mm).
_HELD_POSE_TOLERANCE = 0.25


def _held_pose_fraction(B: Tensor, opt: ReconOptions) -> float:
    """The fraction of readouts whose logical-frame motion ``B`` (R, 4, 4) lies within
    :data:`_HELD_POSE_TOLERANCE` times ``opt.state_tolerance_mm`` (feature distance in mm at
    ``opt.state_radius_mm``) of the pose of their motion state (:func:`~mocorecon.motion.states.motion_states`, at most
    ``opt.max_states``): near 1 when the object holds a few poses (steps, sudden moves), lower
    under continuous motion (a nod, a drift)."""
    from ..motion.states import motion_states

    st = motion_states(B, max_states=opt.max_states, tolerance_mm=opt.state_tolerance_mm,
                       radius_mm=opt.state_radius_mm)
    return float((st.distance_mm <= _HELD_POSE_TOLERANCE * opt.state_tolerance_mm).double().mean())


def _refine(cfg: ReconConfig, raw: RawData, kspace: np.ndarray, whiten: np.ndarray | None, log_data: Any,
            X: np.ndarray, motion: Any, motion_cal: Any, grid: tuple[int, ...], dv: tuple[float, ...],
            matrix: tuple[int, ...], S0: Tensor, k_all: Tensor, acquired: Tensor, opt: ReconOptions,
            progress: Callable[..., None] | None) -> tuple[Any, Any, dict[str, Any]]:
    """Refine the clock offset and/or cross-calibration from the first volume (3D), then
    recompute every readout's motion with the result (see :mod:`mocorecon.refine`). The coil
    maps of the refinement's model come from a first recon of that volume with the same
    calibration data as the main recon: the calibration-only readouts (ACS lines of an
    undersampled scan) with their motion, and the other volumes' central samples."""
    from ..refine import refine_calibration

    if not raw.is_3d:
        raise ConfigError(f"{cfg.source}: key 'refine': calibration refinement needs a 3D volume (this is a 2D stack)")
    counters = np.stack([raw.repetition, raw.contrast, raw.phase, raw.set], axis=1)
    rows = np.nonzero((counters == counters[0]).all(axis=1))[0]
    B = patient_to_logical_motion(S0, motion.patient[rows])
    cal = _calibration(raw, whiten, None, 3) if raw.traj is None else None
    if cal is not None:
        cal = cal[:2] if motion_cal is None else \
            (cal[0], cal[1], patient_to_logical_motion(S0, motion_cal.patient[cal[2]]))
    others = np.nonzero(~(counters == counters[0]).all(axis=1))[0]
    fallback = _central_samples(kspace, k_all, others, acquired, dv, matrix, cfg.calibration_size)
    # The coil model of the refinement's forward model. Measured (docs/refinement.md, the
    # paragraph before "The coil model of a clock-only refinement"): refining X after sudden
    # moves, one set of maps per motion state (the readouts take the maps of the state nearest
    # to their motion at the current theta) brings the image from 0.089 to 0.055 against the
    # motion-free one; refining the clock alone of a continuous nod, the per-state maps bias the
    # clock by 40 ms where one set (the dominant pose) does not.
    # But the clock alone of a scan whose motion is a few held poses (a step) needs them: with one
    # set the clock ended 570 ms off (docs/refinement.md, "The coil model of a clock-only refinement").
    held = _held_pose_fraction(B, opt)
    mode = "states" if "cross_calibration" in cfg.refine or held >= _HELD_POSES_MIN_FRACTION else "dominant"
    # The maps of the refinement's model: Walsh's from the motion-blurred calibration data, not
    # ESPIRiT's from the windows of one pose that the recons use (ReconOptions.pose_windows).
    # Measured on the validation case (docs/refinement.md, "The maps of the refinement's model"): with
    # those, X ended 1.70 / 1.43 deg off at 32^3 / 48^3 instead of 0.36 / 0.34, and the 48^3
    # image missed its target (1.03).
    first = reconstruct_samples(torch.from_numpy(np.ascontiguousarray(kspace[rows])), k_all[rows], matrix=grid,
                                voxel_size_mm=dv, motion=B, sample_mask=acquired[rows], calibration=cal,
                                calibration_fallback=fallback, whitening=whiten, recon_matrix=matrix,
                                options=dataclasses.replace(opt, coil_mode=mode, pose_windows=False), maps_only=True)
    poses = first.state_motion.cpu().numpy() if first.coil_maps.shape[0] > 1 else None
    res = refine_calibration(kspace[rows], k_all[rows], raw.time_s[rows], log_data.times_s, log_data.poses, X,
                             cfg.clock_offset, motion.t_ref_s, S0.numpy(), first.coil_maps if poses is not None
                             else first.coil_maps[0], dv, coil_poses=poses,
                             refine=tuple(cfg.refine), sample_mask=acquired[rows], backend=opt.backend)
    log.info("refinement %s: clock offset %.4f s, cross-calibration delta %s", "accepted" if res.accepted else
             "rejected", res.clock_offset_s, res.delta)
    new = readout_motion(raw.time_s, log_data.times_s, log_data.poses, res.cross_calibration,
                         clock_offset_s=res.clock_offset_s, reference_time_s=motion.t_ref_s,
                         out_of_range=cfg.out_of_range, source=str(cfg.tracking))
    # how the maps of the refinement's model were estimated (the final recon's are in "solver")
    model_maps = {**{k: first.stats["coil_maps"][k] for k in ("method", "calibration_readouts")
                     if k in first.stats["coil_maps"]}, "coil_mode": first.stats["coil_mode"],
                  "readouts_at_held_poses": round(held, 4)}
    res.model_maps = model_maps
    return res, new, res.to_dict()


def reconstruct(config: ReconConfig | str | os.PathLike[str] | dict[str, Any], *, write: bool = False,
                progress: Callable[[str, int, int, float], None] | None = None) -> Reconstruction:
    """Reconstruct a dataset described by a validated config.

    Parameters
    ----------
    config : ReconConfig, path or dict
        From :func:`mocorecon.load_config` (a path is loaded with it), or a mapping of config
        keys (validated with :func:`mocorecon.pipeline.config.config_from_dict`).
    write : bool
        Write the NIfTI, its sidecar and (if configured) the motion plot. Without it there are
        no side effects.
    progress : callable, optional
        ``progress(stage, iteration, total, relative_residual)`` during CG, where ``stage``
        names the volume or slice (``"slice 3/10, repetition 2/4"``, ``"volume"`` when there is
        one) and ``total`` is the iteration cap; then once more at the end of each solve with
        ``iteration == total ==`` the iterations it took. Motion-free Cartesian data (masked
        FFTs, done in one or a few iterations) report only that last call.

    Returns
    -------
    Reconstruction

    Notes
    -----
    The warnings mocorecon raises about the input while it works (in the reader, the engine
    or here) are passed on as usual and recorded, once each, in ``stats["warnings"]`` (the
    sidecar's ``warnings``); warnings the caller's filters ignore or turn into errors are not.
    """
    notes: list[str] = []
    with _collect_warnings(notes):
        result = _reconstruct(config, write=write, progress=progress, notes=notes)
    result.stats["warnings"] = list(dict.fromkeys(notes))
    return result


_PACKAGE_DIR = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@contextlib.contextmanager
def _collect_warnings(notes: list[str]) -> Iterator[None]:
    """Append the text of every ``UserWarning`` raised from mocorecon's own modules to
    ``notes``, once each, and show every warning as before. Entering a fresh
    ``catch_warnings`` also resets Python's once-per-location memory, so a warning that an
    earlier run in this process showed (a batch job's) is seen and recorded again."""
    with warnings.catch_warnings():
        shown = warnings.showwarning

        def show(message: Warning | str, category: type[Warning], filename: str, lineno: int,
                 file: Any = None, line: str | None = None) -> None:
            if issubclass(category, UserWarning) and os.path.abspath(filename).startswith(_PACKAGE_DIR + os.sep):
                text = str(message)
                if text not in notes:
                    notes.append(text)
            shown(message, category, filename, lineno, file, line)

        warnings.showwarning = show
        yield


def refine_calibration(config: ReconConfig | str | os.PathLike[str] | dict[str, Any], *,
                       refine: str | Sequence[str] | None = None,
                       progress: Callable[[str, int, int, float], None] | None = None) -> Any:
    """Refine a dataset's clock offset and/or cross-calibration from its k-space, as
    ``mocorecon recon --refine`` does, without the final recon (nothing is written).

    Parameters
    ----------
    config : ReconConfig, path or dict
        As for :func:`reconstruct`; it needs a tracking log (``motion_correction`` on) and a 3D
        scan.
    refine : str or sequence of str, optional
        Any of ``clock_offset``, ``cross_calibration`` (and ``coil_maps``), a list or a
        comma-separated string as in the config; default: the
        config's ``refine``, or both parameters when it has none.
    progress : callable, optional
        As for :func:`reconstruct`.

    Returns
    -------
    mocorecon.refine.RefinementResult
        ``cross_calibration`` (4, 4) ``patient_from_device`` and ``clock_offset_s`` (s) to use:
        the refined values if the held-out test accepted them, else the config's; it unpacks
        as ``X, clock_offset_s = refine_calibration(cfg)``. ``accepted``, ``refined``, ``delta``
        and the rest are those of the sidecar's ``refinement``, ``warnings`` the sidecar's
        warnings; :func:`mocorecon.io.tracking.write_cross_calibration` writes X for later scans.
    """
    if isinstance(config, str | os.PathLike):
        config = load_config(config)
    elif isinstance(config, dict):
        config = config_from_dict(config)
    items = check_refine(refine, "refine_calibration(refine=...)") if refine is not None else \
        (config.refine or ["clock_offset", "cross_calibration"])
    if not items:
        raise ConfigError("refine_calibration(refine=...): key 'refine': expected clock_offset and/or "
                          f"cross_calibration, got {refine!r}")
    cfg = dataclasses.replace(config, refine=items, refined_calibration_out=None)
    if not cfg.motion_correction or cfg.tracking is None:
        raise ConfigError(f"{cfg.source}: key 'tracking': calibration refinement needs a tracking log "
                          "(and motion_correction on)")
    notes: list[str] = []
    with _collect_warnings(notes):
        res = _reconstruct(cfg, write=False, progress=progress, notes=notes, refine_only=True)
    res.warnings = list(dict.fromkeys(notes))
    return res


def _reconstruct(config: ReconConfig | str | os.PathLike[str] | dict[str, Any], *, write: bool,
                 progress: Callable[[str, int, int, float], None] | None, notes: list[str],
                 refine_only: bool = False) -> Any:
    """The work of :func:`reconstruct`; ``notes`` collects the sidecar's warnings. With
    ``refine_only``, returns the calibration refinement's result instead (:func:`refine_calibration`)."""
    if isinstance(config, str | os.PathLike):
        config = load_config(config)
    elif isinstance(config, dict):
        config = config_from_dict(config)
    cfg = config
    t_start = time.perf_counter()
    plan = _check_inputs(cfg, write)

    # ---- cheap inputs first: the log and the cross-calibration ----------------------------
    log_data = None
    use_motion = cfg.motion_correction and cfg.tracking is not None
    X = None
    if use_motion:
        log_data = _read_log(cfg)
        if cfg.cross_calibration is not None or log_data.format != "xpace":
            X = cross_calibration_for(cfg, None, log_data.format)  # validated before the k-space

    # ---- k-space ----------------------------------------------------------------------------
    raw = read_raw(str(cfg.kspace), tick_s=cfg.tick, kspace_sign=cfg.kspace_sign)
    notes += list(raw.warnings)
    cartesian = raw.traj is None
    if cartesian and raw.trajectory.lower() not in ("cartesian", "epi", ""):
        raise InputError(f"{cfg.kspace}: trajectory {raw.trajectory!r} but no traj stored with the readouts "
                         "(non-Cartesian data need their per-sample trajectory)")
    nd = 3 if raw.is_3d else 2
    grid, dv, matrix = _grid(raw, nd)
    coil_chunk = _check_raw(cfg, raw, nd, grid, use_motion)
    motion = None
    if use_motion:
        assert log_data is not None
        if not raw.has_timestamps:
            raise InputError(f"{cfg.kspace}: acquisitions have no time stamps; motion correction needs them "
                             "(set motion_correction: false to reconstruct without)")
        if X is None:
            X = cross_calibration_for(cfg, raw, log_data.format, notes=notes)
        motion = readout_motion(raw.time_s, log_data.times_s, log_data.poses, X,
                                clock_offset_s=cfg.clock_offset, reference_time_s=cfg.reference_time,
                                out_of_range=cfg.out_of_range, source=str(cfg.tracking))
    motion_cal = None
    if motion is not None and raw.calib_time_s is not None and raw.calib_time_s.size:
        assert log_data is not None
        # calibration readouts only inform the coil maps: beyond the log they take its end poses
        motion_cal = readout_motion(raw.calib_time_s, log_data.times_s, log_data.poses, X,
                                    clock_offset_s=cfg.clock_offset, reference_time_s=motion.t_ref_s,
                                    out_of_range="clamp", source=str(cfg.tracking))
    kspace, whiten, noise_rms = _prewhiten(raw) if cfg.prewhiten else (raw.kspace, None, 1.0)
    prewhitened = whiten is not None
    kspace, compress, compression = _compress_coils(kspace, cfg)
    if compress is not None:  # one coil transform for data, calibration and maps: U^H W
        whiten = compress if whiten is None else (compress @ whiten).astype(np.complex64)
    maps_user = _load_maps(cfg, raw, nd, matrix, whiten)

    lam = None if cfg.lambda_ == "auto" else float(cfg.lambda_)
    opt = ReconOptions(lam=lam, max_iterations=cfg.iterations, tolerance=cfg.tolerance,
                       image_tolerance=cfg.image_tolerance or None, coil_chunk=coil_chunk,
                       preconditioner=cfg.preconditioner, density_compensation=cfg.density_compensation,
                       backend=cfg.backend, coil_mode=cfg.coil_mode, max_states=cfg.max_states,
                       calibration_size=cfg.calibration_size, device=cfg.device,
                       coil_maps_method=cfg.coil_maps_method)
    opt.validate()

    # ---- groups: volumes (repetition, contrast, phase, set) and, in 2D, slices -------------
    counters = np.stack([raw.repetition, raw.contrast, raw.phase, raw.set], axis=1)
    vol_keys = sorted({tuple(int(v) for v in row) for row in counters})
    slices = sorted(set(raw.slice.tolist())) if nd == 2 else [None]
    if cartesian:
        k_all = cartesian_kspace(raw.n_samples, raw.center_sample, raw.e1, raw.e2 if nd == 3 else None,
                                 raw.center_e1, raw.center_e2, raw.encoded_fov_mm)[..., :nd]
    else:  # stored trajectory (radial, spiral, stack-of-stars): units resolved, noted in the sidecar
        k_all, units = trajectory_kspace(raw.traj, raw.encoded_matrix, raw.encoded_fov_mm,
                                         units=cfg.trajectory_units, e2=raw.e2 if nd == 3 else None,
                                         center_e2=raw.center_e2, ndim=nd)
        notes.append(f"{cfg.kspace}: {raw.trajectory} trajectory, traj read as {units}"
                     + (" (auto: max |traj| <= 0.5)" if cfg.trajectory_units == "auto" and units == "normalized"
                        else ""))
    # Samples stored as exact zeros on every coil were not acquired (zero-filled by a converter).
    acquired = torch.from_numpy(np.abs(kspace).max(axis=1) > 0)
    geometry = {s: _slice_geometry(raw, None if s is None else raw.slice == s, str(cfg.kspace)) for s in slices}
    S0 = {s: slice_matrix(*geometry[s]) for s in slices}
    refinement = None
    motion_initial = motion  # before a calibration refinement (the motion plot shows both)
    clock_used = cfg.clock_offset
    if cfg.refine and motion is not None:
        assert log_data is not None and X is not None
        res, motion, refinement = _refine(cfg, raw, kspace, whiten, log_data, X, motion, motion_cal, grid, dv,
                                          matrix, S0[None], k_all, acquired, opt, progress)
        if refine_only:
            return res
        X, clock_used = res.cross_calibration, res.clock_offset_s
        if motion_cal is not None:  # the calibration readouts' motion, with the refined calibration
            motion_cal = readout_motion(raw.calib_time_s, log_data.times_s, log_data.poses, X,
                                        clock_offset_s=clock_used, reference_time_s=motion.t_ref_s,
                                        out_of_range="clamp", source=str(cfg.tracking))
    images: dict[tuple[Any, ...], Tensor] = {}
    per_recon: list[dict[str, Any]] = []
    through: dict[str, float] = {"max_through_plane_rotation_deg": 0.0, "max_through_plane_translation_mm": 0.0}
    total = len(vol_keys) * len(slices)
    done = 0
    for s in slices:
        calibration = _calibration(raw, whiten, s, nd) if cartesian else None
        maps_s = None if maps_user is None else centre_pad(
            torch.from_numpy(maps_user[..., s] if nd == 2 else maps_user), grid)
        for vk in vol_keys:
            sel = (counters == np.array(vk)).all(axis=1)
            if s is not None:
                sel &= raw.slice == s
            rows = np.nonzero(sel)[0]
            if rows.size == 0:
                continue
            B = None
            cal_s = calibration
            if motion is not None:
                S = S0[s]
                B4 = patient_to_logical_motion(S, motion.patient[rows])
                if nd == 2:
                    B, tp = inplane_motion(B4)
                    for key in through:
                        through[key] = max(through[key], tp[key])
                else:
                    B = B4
                if calibration is not None and motion_cal is not None:
                    Bc = patient_to_logical_motion(S, motion_cal.patient[calibration[2]])
                    cal_s = (calibration[0], calibration[1], inplane_motion(Bc)[0] if nd == 2 else Bc)
            if cal_s is not None:
                cal_s = cal_s if len(cal_s) == 3 and motion is not None else cal_s[:2]
            same_slice = np.ones(raw.n_readouts, bool) if s is None else raw.slice == s
            others = np.nonzero(same_slice & ~sel)[0]
            fallback = _central_samples(kspace, k_all, others, acquired, dv, matrix, cfg.calibration_size) \
                if maps_s is None else None
            done += 1
            label = _volume_label(vk, vol_keys, s, slices)
            # motion-free Cartesian data take the masked-FFT path (done in one or a few iterations):
            # no bar against the iteration cap, only the final line
            bar = B is not None or raw.traj is not None

            def cb(it: int, x: Tensor, rel: Tensor, label: str = label, bar: bool = bar) -> None:
                if progress is not None and bar and it < cfg.iterations:
                    progress(label, it, cfg.iterations, float(rel.max()))

            try:
                res = reconstruct_samples(
                    torch.from_numpy(np.ascontiguousarray(kspace[rows])), k_all[rows],
                    matrix=grid, voxel_size_mm=dv, motion=B, sample_mask=acquired[rows], calibration=cal_s,
                    calibration_fallback=fallback, whitening=whiten, recon_matrix=matrix, coil_maps=maps_s,
                    coil_maps_frame=cfg.coil_maps_frame, options=opt,
                    callback=cb)
            except InputError as exc:
                raise InputError(f"{cfg.kspace}: {label}: {exc}") from None
            if progress is not None:  # the end of this solve: iteration == total == iterations taken
                progress(label, res.stats["iterations"], res.stats["iterations"], res.stats["residuals"][-1])
            missing = int((~acquired[rows]).sum())
            img = centre_crop(res.image.cpu(), matrix)
            if prewhitened:  # SNR units: the image no longer depends on the file's scale
                img = (img.to(torch.complex128) / noise_rms).to(img.dtype)
            # complex output follows the file's own convention (conjugated back, DESIGN section 4)
            images[(vk, s)] = torch.conj_physical(img) if raw.kspace_sign == "conjugate" else img
            per_recon.append({"volume": list(vk), "slice": s, "unacquired_samples": missing, **res.stats})
            log.info("%s: %d/%d done (%s, backend %s)", label, done, total,
                     _count(res.stats["iterations"], "CG iteration"), res.stats["backend"])
    vol_keys = [vk for vk in vol_keys if all((vk, s) in images for s in slices)]

    # ---- assemble (read, phase, slice[, volume]) and the affine ----------------------------
    if nd == 3:
        vols = [images[(vk, None)] for vk in vol_keys]
        aff = affine_lps(*geometry[None], np.array(dv), np.array(matrix))
        groups_out = [(torch.stack(vols, -1) if len(vols) > 1 else vols[0], aff)]
    else:
        rdirs, pdirs, sdirs, pos = (np.stack([geometry[s][i] for s in slices]) for i in range(4))
        thickness = float(raw.encoded_fov_mm[2])
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            groups = stack_affine(rdirs, pdirs, sdirs, pos, np.array(dv), np.array(matrix),
                                  slice_thickness_mm=thickness)
        for w in caught:
            notes.append(str(w.message))
            warnings.warn(str(w.message), UserWarning, stacklevel=2)
        groups_out = []
        for g in groups:
            vols = [torch.stack([images[(vk, slices[j])] for j in g.indices], dim=2) for vk in vol_keys]
            groups_out.append((torch.stack(vols, -1) if len(vols) > 1 else vols[0], g.affine_lps))
    image, aff_lps = groups_out[0]
    slice_groups = None if nd == 3 else [[int(slices[j]) for j in g.indices] for g in groups]

    wall = time.perf_counter() - t_start
    # BIDS keys first (GeneratedBy, Sources, the acquisition's parameters from its header), then
    # mocorecon's own; each fact once (the input paths are in Sources and parameters)
    stats: dict[str, Any] = {
        "GeneratedBy": generated_by(),
        "Sources": sources(cfg),
        **sequence_info(raw.header_xml),
        "parameters": cfg.to_dict(),
        "software_versions": software_versions(),
        "motion_correction": motion is not None,
        "kspace_sign": raw.kspace_sign,
        "prewhitened": prewhitened,
        **compression,
        "image_units": "snr (noise standard deviation of one coil sample = 1)" if prewhitened
        else "data (the file's k-space units)",
        "matrix": list(matrix), "solve_grid": list(grid), "voxel_size_mm": list(dv),
        "dropped_samples": int(sum(r["dropped_samples"] for r in per_recon)),
        "unacquired_samples": int(sum(r["unacquired_samples"] for r in per_recon)),
        "slice_groups": slice_groups,
        "solver": [{"volume": r["volume"], "slice": r["slice"], "iterations": r["iterations"],
                    "residual_history": r["residuals"], "lambda": r["lambda"],
                    "density_compensation": r["coil_maps"].get("density_compensation", "none"),
                    # the support's bounding box CG solved on (null: the whole solve grid)
                    "solve_box": r["coil_maps"].get("solve_box"),
                    # how the maps were estimated (or "user"), and from which calibration data
                    "coil_maps": {k: r["coil_maps"][k] for k in ("method", "calibration_readouts",
                                                                 "calibration_windows", "calibration_region")
                                  if k in r["coil_maps"]}}
                   for r in per_recon],
        "backend": per_recon[0]["backend"], "coil_mode": per_recon[0]["coil_mode"],
        "motion_states": max(r["motion_states"] for r in per_recon),
        # the largest relative RMS mismatch between motion states' maps (coil_mode auto keeps one
        # state below state_map_tolerance); null without motion states
        "coil_map_mismatch": max((r["coil_maps"]["map_mismatch"] for r in per_recon
                                  if "map_mismatch" in r["coil_maps"]), default=None),
        "device": per_recon[0]["device"],
        "timings_s": [r["timings_s"] for r in per_recon],
        "wall_time_s": wall,
        "warnings": notes,
    }
    if motion is not None:
        assert log_data is not None and X is not None
        stats["motion"] = {
            **motion_summary(motion.patient),
            "reference_time_s": motion.t_ref_s,
            "log_span_scanner_s": list(motion.log_span_s),
            "log_format": log_data.format, "log_samples": len(log_data), "log_missing": log_data.n_missing,
            "cross_calibration": X.tolist(),
        }
        if refinement is not None:
            stats["refinement"] = refinement
            stats["motion"]["clock_offset_s"] = clock_used
        if nd == 2:
            stats["motion"].update(through)
            if through["max_through_plane_translation_mm"] > 0.5 or through["max_through_plane_rotation_deg"] > 0.5:
                msg = (f"{cfg.kspace}: through-plane motion up to {through['max_through_plane_translation_mm']:.2f} mm "
                       f"/ {through['max_through_plane_rotation_deg']:.2f} deg cannot be corrected in 2D")
                notes.append(msg)
                warnings.warn(msg, UserWarning, stacklevel=2)
    plot = None
    if cfg.motion_plot is not None and motion is not None:
        order = np.argsort(raw.time_s)
        rot, trans = motion_parameters(motion.patient[torch.from_numpy(order)])
        t0 = float(raw.time_s[order][0])
        plot = {"times_s": raw.time_s[order] - t0, "rotations_deg": rot, "translations_mm": trans,
                "t_ref_s": motion.t_ref_s - t0, "title": f"motion (patient frame, LPS) - {Path(cfg.kspace).name}"}
        if refinement is not None and refinement["accepted"]:  # the initial calibration's motion, dashed
            plot["before"] = motion_parameters(motion_initial.patient[torch.from_numpy(order)])
            plot["title"] += " - refined calibration (solid)"
    elif cfg.motion_plot is not None and write:
        msg = _no_plot_message(cfg)
        notes.append(msg)
        warnings.warn(msg, UserWarning, stacklevel=2)
    refined_x = None
    if cfg.refined_calibration_out is not None:
        if refinement is not None:
            refined_x = X  # the refined X if accepted, else the initial one (the sidecar says which)
        elif write:
            msg = (f"{cfg.refined_calibration_out}: refined cross-calibration not written: there was no motion "
                   "correction to refine")
            notes.append(msg)
            warnings.warn(msg, UserWarning, stacklevel=2)
    result = Reconstruction(image=image, affine=affine_ras(aff_lps), affine_lps=aff_lps, stats=stats, config=cfg,
                            _groups=groups_out, _plot=plot, _refined_x=refined_x)
    if write:  # every output staged, then all renamed (sidecars last), or none: io/outputs.py
        assert plan is not None
        stats["wall_time_s"] = time.perf_counter() - t_start
        result.outputs = result._write(plan, stats, cfg)
    return result


def _group_path(out: Path, gi: int) -> Path:
    return group_path(out, gi)



