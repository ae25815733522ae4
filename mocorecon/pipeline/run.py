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

import logging
import os
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .. import __version__
from ..errors import ConfigError, InputError
from ..geometry.frames import slice_matrix
from ..geometry.transforms import Transform
from ..io.ismrmrd import read_ismrmrd
from ..io.nifti import affine_lps, affine_ras, read_nifti, stack_affine, write_nifti
from ..io.rawdata import RawData
from ..io.tracking import read_cross_calibration, read_tracking
from ..kspace.cartesian import cartesian_kspace
from ..motion.readout_motion import inplane_motion, motion_parameters, motion_summary, readout_motion
from ..reconstruction import ReconOptions, reconstruct_samples
from .config import ReconConfig, config_from_dict, load_config

__all__ = ["reconstruct", "Reconstruction", "cross_calibration_for", "PATIENT_POSITION_DEVICE"]

log = logging.getLogger("mocorecon")

#: ``device_from_patient`` of the magnet's own frame for each patient position (HFS, HFP, FFS
#: from twixtools; FFP is their product, not checked against data); each is its own inverse,
#: so it is also ``patient_from_device``.
PATIENT_POSITION_DEVICE = {
    "HFS": np.diag([1.0, -1.0, -1.0, 1.0]),
    "HFP": np.diag([-1.0, 1.0, -1.0, 1.0]),
    "FFS": np.diag([-1.0, -1.0, 1.0, 1.0]),
    "FFP": np.diag([1.0, 1.0, 1.0, 1.0]),
}


@dataclass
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
        Files written (empty unless ``write=True``).
    """

    image: Tensor
    affine: np.ndarray
    affine_lps: np.ndarray
    stats: dict[str, Any] = field(default_factory=dict)
    outputs: list[Path] = field(default_factory=list)


def cross_calibration_for(cfg: ReconConfig, raw: RawData | None, fmt: str) -> np.ndarray:
    """``X = patient_from_device`` from the config, or the default for the log format."""
    if cfg.cross_calibration is not None:
        src = cfg.cross_calibration
        origin = f"{cfg.source}: cross_calibration"
        return read_cross_calibration(src if isinstance(src, list) else str(src), origin=origin)
    if fmt == "xpace":
        pos = (raw.patient_position if raw is not None else "").upper()
        if pos not in PATIENT_POSITION_DEVICE:
            raise ConfigError(f"{cfg.source}: key 'cross_calibration': XPACE logs are in scanner "
                              f"coordinates and the patient position {pos or '(none)'!r} is not one of "
                              f"{', '.join(PATIENT_POSITION_DEVICE)}; give cross_calibration explicitly")
        return PATIENT_POSITION_DEVICE[pos].copy()
    return np.eye(4)


def _check_inputs(cfg: ReconConfig, write: bool) -> None:
    """Cheap checks before any expensive work (paths exist, output folder writable)."""
    for key in ("kspace", "tracking", "coil_maps"):
        p = getattr(cfg, key)
        if p is None:
            continue
        if not Path(p).exists():
            raise InputError(f"{p}: {key} file not found")
        if Path(p).is_dir():
            raise InputError(f"{p}: {key} is a folder, not a file")
    if isinstance(cfg.cross_calibration, Path) and not cfg.cross_calibration.exists():
        raise InputError(f"{cfg.cross_calibration}: cross_calibration file not found")
    if write:
        folder = Path(cfg.output).resolve().parent
        try:
            folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"{folder}: cannot create the output folder ({exc.strerror})") from None
        if not os.access(folder, os.W_OK):
            raise InputError(f"{folder}: output folder is not writable")


def _prewhiten(raw: RawData) -> tuple[np.ndarray, np.ndarray | None]:
    """Whiten coils with the noise covariance ``Psi = E[n n^H] = L L^H``: ``y <- L^-1 y``.

    Returns the whitened k-space and ``L^-1`` (None when there is too little noise data).
    """
    if raw.noise is None or raw.noise.shape[0] < 2 * raw.n_coils:
        return raw.kspace, None
    n = torch.from_numpy(raw.noise.astype(np.complex128))
    psi = (n.conj().T @ n).T / n.shape[0]
    try:
        L = torch.linalg.cholesky(psi)
    except RuntimeError:
        warnings.warn(f"{raw.source}: noise covariance is not positive definite; not pre-whitening",
                      UserWarning, stacklevel=3)
        return raw.kspace, None
    Linv = torch.linalg.inv(L).to(torch.complex64)
    y = torch.einsum("ij,rjs->ris", Linv, torch.from_numpy(raw.kspace))
    return y.numpy(), Linv.numpy()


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
                 ) -> tuple[Tensor, Tensor] | None:
    """Calibration-only readouts (for coil maps) of one slice (2D) or all (3D), with positions."""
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
    return torch.from_numpy(np.ascontiguousarray(data)), k


def _grid(raw: RawData, nd: int) -> tuple[tuple[int, ...], tuple[float, ...], tuple[int, ...]]:
    """Solve grid (encoded FOV at recon voxel size), voxel size (mm) and recon matrix."""
    rm = [int(v) for v in raw.recon_matrix[:nd]]
    dv = [float(raw.recon_fov_mm[i]) / rm[i] for i in range(nd)]
    grid = [max(rm[i], int(round(float(raw.encoded_fov_mm[i]) / dv[i]))) for i in range(nd)]
    return tuple(grid), tuple(dv), tuple(rm)


def _crop(img: Tensor, grid: tuple[int, ...], matrix: tuple[int, ...]) -> Tensor:
    idx = tuple(slice(g // 2 - n // 2, g // 2 - n // 2 + n) for g, n in zip(grid, matrix))
    return img[idx]


def _pad_maps(maps: np.ndarray, grid: tuple[int, ...]) -> Tensor:
    """User maps on the recon matrix, edge-padded to the solve grid."""
    m = torch.from_numpy(maps)
    shape = m.shape[1:]
    if tuple(shape) == tuple(grid):
        return m
    pads: list[int] = []
    for g, n in reversed(list(zip(grid, shape))):
        before = g // 2 - n // 2
        pads += [before, g - n - before]
    re = torch.nn.functional.pad(m.real[None], pads, mode="replicate")[0]
    im = torch.nn.functional.pad(m.imag[None], pads, mode="replicate")[0]
    return torch.complex(re, im)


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
        ``progress(stage, iteration, total, relative_residual)`` during CG.

    Returns
    -------
    Reconstruction
    """
    if isinstance(config, str | os.PathLike):
        config = load_config(config)
    elif isinstance(config, dict):
        config = config_from_dict(config)
    cfg = config
    t_start = time.perf_counter()
    _check_inputs(cfg, write)
    notes: list[str] = []

    # ---- cheap inputs first: the log and the cross-calibration ----------------------------
    log_data = None
    use_motion = cfg.motion_correction and cfg.tracking is not None
    X = None
    if use_motion:
        log_data = read_tracking(str(cfg.tracking), cfg.tracking_format)
        if cfg.cross_calibration is not None:
            X = cross_calibration_for(cfg, None, log_data.format)  # validated before the k-space

    # ---- k-space ----------------------------------------------------------------------------
    raw = read_ismrmrd(str(cfg.kspace), tick_s=cfg.tick, kspace_sign=cfg.kspace_sign)
    notes += list(raw.warnings)
    if raw.trajectory.lower() != "cartesian":
        raise InputError(f"{cfg.kspace}: trajectory {raw.trajectory!r} is not supported yet (Cartesian only)")
    nd = 3 if raw.is_3d else 2
    grid, dv, matrix = _grid(raw, nd)
    motion = None
    if use_motion:
        assert log_data is not None
        if not raw.has_timestamps:
            raise InputError(f"{cfg.kspace}: acquisitions have no time stamps; motion correction needs them "
                             "(set motion_correction: false to reconstruct without)")
        if X is None:
            X = cross_calibration_for(cfg, raw, log_data.format)
        motion = readout_motion(raw.time_s, log_data.times_s, log_data.poses, X,
                                clock_offset_s=cfg.clock_offset, reference_time_s=cfg.reference_time,
                                out_of_range=cfg.out_of_range, source=str(cfg.tracking))
    kspace, whiten = _prewhiten(raw) if cfg.prewhiten else (raw.kspace, None)
    maps_user = _load_maps(cfg, raw, nd, matrix, whiten)

    opt = ReconOptions(lam=cfg.lambda_, max_iterations=cfg.iterations, tolerance=cfg.tolerance,
                       backend=cfg.backend, coil_mode=cfg.coil_mode, max_states=cfg.max_states,
                       calibration_size=cfg.calibration_size, device=cfg.device)
    opt.validate()

    # ---- groups: volumes (repetition, contrast, phase, set) and, in 2D, slices -------------
    counters = np.stack([raw.repetition, raw.contrast, raw.phase, raw.set], axis=1)
    vol_keys = sorted({tuple(int(v) for v in row) for row in counters})
    slices = sorted(set(raw.slice.tolist())) if nd == 2 else [None]
    k_all = cartesian_kspace(raw.n_samples, raw.center_sample, raw.e1, raw.e2 if nd == 3 else None,
                             raw.center_e1, raw.center_e2, raw.encoded_fov_mm)[..., :nd]
    # Samples stored as exact zeros on every coil were not acquired (zero-filled by a converter).
    acquired = torch.from_numpy(np.abs(kspace).max(axis=1) > 0)
    geometry = {s: _slice_geometry(raw, None if s is None else raw.slice == s, str(cfg.kspace)) for s in slices}
    S0 = {s: slice_matrix(*geometry[s]) for s in slices}
    images: dict[tuple[Any, ...], Tensor] = {}
    per_recon: list[dict[str, Any]] = []
    through: dict[str, float] = {"max_through_plane_rotation_deg": 0.0, "max_through_plane_translation_mm": 0.0}
    total = len(vol_keys) * len(slices)
    done = 0
    for s in slices:
        calibration = _calibration(raw, whiten, s, nd)
        maps_s = None if maps_user is None else _pad_maps(maps_user[..., s] if nd == 2 else maps_user, grid)
        for vk in vol_keys:
            sel = (counters == np.array(vk)).all(axis=1)
            if s is not None:
                sel &= raw.slice == s
            rows = np.nonzero(sel)[0]
            if rows.size == 0:
                continue
            B = None
            if motion is not None:
                A = motion.patient[rows]
                S = S0[s]
                B4 = S[None] @ A @ Transform.from_matrix(S).inverse().matrix[None]
                if nd == 2:
                    B, tp = inplane_motion(B4)
                    for key in through:
                        through[key] = max(through[key], tp[key])
                else:
                    B = B4
            done += 1
            label = "volume " + ",".join(map(str, vk)) + (f" slice {s}" if s is not None else "")

            def cb(it: int, x: Tensor, rel: Tensor, label: str = label) -> None:
                if progress is not None:
                    progress(label, it, cfg.iterations, float(rel.max()))

            try:
                res = reconstruct_samples(
                    torch.from_numpy(np.ascontiguousarray(kspace[rows])), k_all[rows],
                    matrix=grid, voxel_size_mm=dv, motion=B, sample_mask=acquired[rows], calibration=calibration,
                    recon_matrix=matrix, coil_maps=maps_s, coil_maps_frame=cfg.coil_maps_frame, options=opt,
                    callback=cb)
            except InputError as exc:
                raise InputError(f"{cfg.kspace}: {label}: {exc}") from None
            if progress is not None and res.stats["iterations"] < cfg.iterations:  # converged early
                progress(label, res.stats["iterations"], res.stats["iterations"], res.stats["residuals"][-1])
            missing = int((~acquired[rows]).sum())
            images[(vk, s)] = _crop(res.image.cpu(), grid, matrix)
            per_recon.append({"volume": list(vk), "slice": s, "unacquired_samples": missing, **res.stats})
            log.info("%s: %d/%d done (%d CG iterations, backend %s)", label, done, total,
                     res.stats["iterations"], res.stats["backend"])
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
    stats: dict[str, Any] = {
        "mocorecon_version": __version__,
        "inputs": {"kspace": str(cfg.kspace), "tracking": str(cfg.tracking) if cfg.tracking else None,
                   "cross_calibration": (str(cfg.cross_calibration) if isinstance(cfg.cross_calibration, Path)
                                         else cfg.cross_calibration),
                   "coil_maps": str(cfg.coil_maps) if cfg.coil_maps else None},
        "parameters": cfg.to_dict(),
        "motion_correction": motion is not None,
        "kspace_sign": raw.kspace_sign,
        "prewhitened": whiten is not None,
        "matrix": list(matrix), "solve_grid": list(grid), "voxel_size_mm": list(dv),
        "dropped_samples": int(sum(r["dropped_samples"] for r in per_recon)),
        "unacquired_samples": int(sum(r["unacquired_samples"] for r in per_recon)),
        "slice_groups": slice_groups,
        "solver": [{"volume": r["volume"], "slice": r["slice"], "iterations": r["iterations"],
                    "residual_history": r["residuals"]} for r in per_recon],
        "backend": per_recon[0]["backend"], "coil_mode": per_recon[0]["coil_mode"],
        "motion_states": max(r["motion_states"] for r in per_recon), "device": per_recon[0]["device"],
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
            "cross_calibration": X.tolist(), "clock_offset_s": cfg.clock_offset,
        }
        if nd == 2:
            stats["motion"].update(through)
            if through["max_through_plane_translation_mm"] > 0.5 or through["max_through_plane_rotation_deg"] > 0.5:
                msg = (f"{cfg.kspace}: through-plane motion up to {through['max_through_plane_translation_mm']:.2f} mm "
                       f"/ {through['max_through_plane_rotation_deg']:.2f} deg cannot be corrected in 2D")
                notes.append(msg)
                warnings.warn(msg, UserWarning, stacklevel=2)
    result = Reconstruction(image=image, affine=affine_ras(aff_lps), affine_lps=aff_lps, stats=stats)
    if write:
        out = Path(cfg.output)
        for gi, (img, aff) in enumerate(groups_out):
            path = out if gi == 0 else _group_path(out, gi)
            stats["wall_time_s"] = time.perf_counter() - t_start
            result.outputs.append(write_nifti(path, img.numpy(), aff, complex_output=cfg.complex,
                                              sidecar={**stats, "output": str(path), "slice_group": gi}))
        if cfg.motion_plot is not None and motion is not None:
            from ..io.plots import write_motion_plot

            order = np.argsort(raw.time_s)
            rot, trans = motion_parameters(motion.patient[torch.from_numpy(order)])
            t0 = float(raw.time_s[order][0])
            result.outputs.append(write_motion_plot(cfg.motion_plot, raw.time_s[order] - t0, rot, trans,
                                                    t_ref_s=motion.t_ref_s - t0,
                                                    title=f"motion (patient frame, LPS) - {Path(cfg.kspace).name}"))
    return result


def _group_path(out: Path, gi: int) -> Path:
    name = out.name
    ext = ".nii.gz" if name.endswith(".nii.gz") else ".nii"
    return out.with_name(name[: -len(ext)] + f"_group{gi + 1}{ext}")



