"""Motion-corrected reconstruction from k-space samples (no I/O): the app layer.

:func:`reconstruct_samples` takes samples, their nominal logical-frame k-space positions and
one logical-frame motion matrix per readout, and solves the augmented SENSE problem

    (E^H E + lambda_abs I) x = E^H y,    E = Phase . NUFFT(R^T k) . C

with conjugate gradients on the Toeplitz normal operator. The image is the object in its
reference pose on the nominal grid (DESIGN sections 3-4). The steps, each in its own module:

1. augmented k-space ``B^T k4`` (:mod:`mocorecon.kspace.augmented`);
2. coil maps from the data (:mod:`mocorecon.coils.calibration`, ESPIRiT by default) and the
   coil model under motion (:mod:`mocorecon.coils.motion_model`);
3. the encoding operator and its Toeplitz normal operator (:mod:`mocorecon.operators`), or
   masked FFTs for motion-free Cartesian data;
4. CG (:mod:`mocorecon.solvers.cg`).

Scale: the recon is linear in the data. The samples are divided by their root-mean-square
(computed in float64) before any float32 step and the image is multiplied back at the end,
so files at any scale (raw ADC units, whitened SNR units) give the same image up to the
factor, without float32 overflow or underflow.

``lam`` is relative to the diagonal of ``E^H E``: ``lambda_abs = lam * mean over the support
of sum_s K_s sum_c |C_sc|^2`` (``K_s`` kept samples of state ``s``), which is ``lam * K`` for
maps with ``sum_c |C_c|^2 = 1`` and scales with user-supplied maps. ``lam=None`` (config
``lambda: auto``) picks :data:`LAMBDA_STILL` for motion-free Cartesian samples,
:data:`LAMBDA_MOVING` for motion-corrected (rotated) Cartesian ones and
:data:`LAMBDA_WEIGHTED` for density-compensated non-Cartesian ones (README, "Choices").
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .coils.calibration import COIL_MAP_METHODS, _on_grid_fraction, calibration_pose, estimate_coil_maps, pipe_menon_dcf
from .coils.motion_model import COIL_MODES, fewest_states, reference_maps
from .coils.resample import normalize_maps
from .errors import ConfigError, InputError
from .kspace.augmented import augment_kspace, grid_box_mask, to_rad_per_voxel
from .kspace.density import radial_dimensions, radial_ramp, spoke_direction_weights, spoke_spacing
from .memory import espirit_chunk_voxels
from .motion.states import pose_features
from .operators.cartesian import CartesianSenseOp, grid_samples
from .operators.encoding import EncodingOperator
from .operators.nufft import fast_options, resolve_backend
from .operators.preconditioner import circulant_preconditioner
from .operators.support import box_of_maps
from .options import DENSITY_COMPENSATIONS, PRECONDITIONERS
from .solvers.cg import cg

__all__ = ["LAMBDA_MOVING", "LAMBDA_STILL", "LAMBDA_WEIGHTED", "ReconOptions", "ReconResult", "reconstruct_samples",
           "resolve_device"]

#: ``lambda: auto`` for motion-free Cartesian samples (on the grid: a fully sampled scan is
#: solved exactly, up to the factor ``1 / (1 + lambda)``).
LAMBDA_STILL = 1e-3
#: ``lambda: auto`` for motion-corrected Cartesian samples. Measured on the moderate-motion 40^3
#: and 64^3 scans: the same or lower NRMSE against the truth than 1e-3, and the image within 1%
#: of its converged value after 8 instead of 28 CG iterations at 64^3 (motion leaves the
#: rotated samples unevenly spread; the poorly sampled directions converge slowly and carry
#: mostly noise).
LAMBDA_MOVING = 1e-2
#: ``lambda: auto`` for density-compensated non-Cartesian samples. Measured on the 40^3
#: golden-angle kooshball with the ramp weights alone: corrected vs motion-free 0.051 (0.1:
#: 0.061, 0.01: 0.15; 0.4: 0.056); with the spokes' direction shares too: 0.0485.
LAMBDA_WEIGHTED = 0.2


#: Warn when more than this fraction of the samples lie outside the grid's k-space box at their
#: nominal (acquired) positions: a trajectory in the wrong units, or the wrong field of view.
_NOMINAL_OUTSIDE_WARN = 0.25


@dataclass
class ReconOptions:
    """Solver and model options.

    Attributes
    ----------
    lam : float or None
        Tikhonov weight relative to the diagonal of ``E^H E``; None: by trajectory (see the
        module docstring).
    max_iterations : int
        CG iteration cap (>= 1).
    tolerance : float
        CG stop on the relative residual (> 0).
    image_tolerance : float or None
        CG stop when the image is estimated to be within this fraction of where more
        iterations would take it (default 1%; None or 0: off). See :func:`mocorecon.solvers.cg`.
    backend : str
        NUFFT backend: ``auto`` (fastest available), ``finufft``, ``cufinufft``, ``torchkbnufft``.
    coil_mode : str
        How scanner-fixed coil maps enter the model of a moving object (see
        :mod:`mocorecon.coils.motion_model`): ``static``, ``dominant``, ``states`` or ``auto``
        (``states`` with as few states as the motion needs; see :func:`_auto_coil_mode`).
    coil_maps_method : str
        ``auto`` (ESPIRiT where a fully sampled calibration region exists, else Walsh),
        ``espirit`` or ``walsh``.
    max_states, state_tolerance_mm, state_radius_mm :
        Motion-state binning (see :func:`mocorecon.motion.states.motion_states`).
    state_map_tolerance : float
        ``coil_mode: auto`` keeps one state when every state's maps are within this relative
        RMS mismatch of the largest state's, at the maps' own resolution (the central
        ``calibration_size`` Fourier coefficients; :func:`mocorecon.coils.motion_model.fewest_states`).
    toeplitz : bool
        Use the Toeplitz normal operator (else a NUFFT pair per iteration).
    calibration_size : int
        Width (in recon k-space lines) of the central region used to estimate coil maps.
    pose_windows : bool
        Under motion, when the readouts near the calibration pose do not fully sample a
        calibration region: ESPIRiT from every readout in the calibration windows whose samples
        share one pose (within a tenth of a voxel; :func:`mocorecon.coils.espirit.consistent_windows`)
        before Walsh on the motion-blurred data. Measured on the refinement's validation case
        (three sudden moves, 32^3): the maps' mean subspace error against the simulator's 0.0046
        -> 0.0019, the true-calibration recon 0.0536 -> 0.0518 against the motion-free one.
    density_compensation : str
        ``auto`` (none for Cartesian data, rotated or not; the analytic ramp for radial
        trajectories; Pipe-Menon weights for other non-Cartesian ones), ``none``,
        ``pipe_menon`` or ``ramp`` (:mod:`mocorecon.kspace.density`): the weighted least-squares problem
        ``E^H W E x = E^H W y`` converges in a few CG iterations where the plain one needs
        hundreds (the centre of radial k-space is sampled hundreds of times more densely
        than its edge).
    coil_chunk : int
        Coils processed together by the NUFFTs and the Toeplitz operator (bounds memory;
        ``max_memory`` picks it).
    support_box : bool
        Solve on the bounding box of the maps' support, where the image can be non-zero
        (:mod:`mocorecon.operators.support`): exact, and about half the grid with 2x readout
        oversampling. False: the whole grid (for comparisons).
    device : str
        ``cpu``, ``cuda`` or ``auto``.
    dtype : torch.dtype
        Complex working precision.
    """

    lam: float | None = None
    max_iterations: int = 100
    tolerance: float = 1e-6
    image_tolerance: float | None = 0.01
    backend: str = "auto"
    coil_mode: str = "auto"
    coil_maps_method: str = "auto"
    max_states: int = 4
    state_tolerance_mm: float = 2.0
    state_map_tolerance: float = 0.075
    state_radius_mm: float = 60.0
    toeplitz: bool = True
    calibration_size: int = 24
    pose_windows: bool = True
    density_compensation: str = "auto"
    preconditioner: str = "none"
    coil_chunk: int = 8
    support_box: bool = True
    device: str = "cpu"
    dtype: torch.dtype = torch.complex64

    def validate(self) -> None:
        if self.coil_mode not in COIL_MODES:
            raise ConfigError(f"coil_mode {self.coil_mode!r}: choose one of {', '.join(COIL_MODES)}")
        if self.coil_maps_method not in COIL_MAP_METHODS:
            raise ConfigError(f"coil_maps_method {self.coil_maps_method!r}: choose one of "
                              f"{', '.join(COIL_MAP_METHODS)}")
        if self.lam is not None and not (self.lam >= 0 and math.isfinite(self.lam)):
            raise ConfigError(f"lambda must be finite and >= 0, got {self.lam}")
        if self.max_iterations < 1:
            raise ConfigError(f"iterations must be >= 1, got {self.max_iterations}")
        if not (self.tolerance > 0 and math.isfinite(self.tolerance)):
            raise ConfigError(f"tolerance must be > 0, got {self.tolerance}")
        if self.max_states < 1:
            raise ConfigError(f"max_states must be >= 1, got {self.max_states}")
        if self.calibration_size < 2:
            raise ConfigError(f"calibration_size must be >= 2, got {self.calibration_size}")
        if self.density_compensation not in DENSITY_COMPENSATIONS:
            raise ConfigError(f"density_compensation {self.density_compensation!r}: choose "
                              f"{', '.join(DENSITY_COMPENSATIONS)}")
        if self.preconditioner not in PRECONDITIONERS:
            raise ConfigError(f"preconditioner {self.preconditioner!r}: choose one of {', '.join(PRECONDITIONERS)}")


@dataclass
class ReconResult:
    """Image in the reference pose and statistics.

    Attributes
    ----------
    image : Tensor (*N), complex, or None
        Reconstruction on the grid (logical frame, fftshift convention), in the data's units
        (None from ``reconstruct_samples(..., maps_only=True)``).
    coil_maps : Tensor (S, C, *N)
        Maps used, per motion state (reference pose).
    state_motion : Tensor (S, nd+1, nd+1) or None
        Logical-frame motion ``B`` each state's maps were resampled with (None: not resampled).
    stats : dict
        ``iterations``, ``residuals``, ``dropped_samples``, ``kept_samples``, ``backend``,
        ``coil_mode``, ``coil_maps``, ``motion_states``, ``lambda`` (relative, as resolved
        from ``auto``), ``lambda_abs``, ``data_scale``,
        ``timings_s`` (per stage).
    """

    image: Tensor | None
    coil_maps: Tensor
    stats: dict[str, Any] = field(default_factory=dict)
    state_motion: Tensor | None = None


def resolve_device(device: str) -> torch.device:
    """``auto`` picks CUDA when available."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError("device 'cuda' requested but CUDA is not available")
    return dev


def _data_scale(y: Tensor) -> float:
    """Root-mean-square magnitude of the samples, in float64 (overflow-safe), or 0."""
    if y.numel() == 0:
        return 0.0
    a = y.abs().to(torch.float64)
    peak = float(a.max())
    if not math.isfinite(peak):
        raise InputError("reconstruct: the k-space holds non-finite samples")
    if peak == 0:
        return 0.0
    return peak * float(torch.sqrt(((a / peak) ** 2).mean()))


def _auto_coil_mode(B: Tensor, opt: ReconOptions) -> str:
    """The coil model ``auto`` uses: ``states``, with as few states as keep every readout
    within ``state_tolerance_mm`` of its state's pose (at most ``max_states``), then one state
    when every state's maps are within ``state_map_tolerance`` (relative RMS) of the largest
    state's (:func:`~mocorecon.coils.motion_model.fewest_states`).

    Measured (README "Coil model"; the mismatch at the maps' resolution): up to 0.066 (3D
    Cartesian moderate motion, 40^3 to 128^3, R=2 included) one state costs at most 0.8% NRMSE
    and halves the time or better; at 0.091 (a 2D stack, 0.0228 vs 0.0283 against motion-free)
    and 0.132 (3D, three sudden moves up to 12 deg, 0.0509 vs 0.0535) the states are needed.
    Each extra state costs one Toeplitz kernel and its FFTs per CG iteration.
    """
    return "states"


@dataclass
class _Calibration:
    """Samples for coil-map estimation (scanner-fixed nominal positions)."""

    y: Tensor  # (C, K)
    omega: Tensor  # (nd, K) rad/voxel
    readout: Tensor | None  # (K,) index into ``motion`` (None: no motion known)
    motion: Tensor | None  # (Rm, nd+1, nd+1)


def _calibration_samples(y_all: Tensor, valid: Tensor, omega_nominal: Tensor, B: Tensor | None,
                         calibration: tuple[Tensor, ...] | None, dv: Tensor, scale: float,
                         opt: ReconOptions) -> _Calibration:
    """Imaging samples plus calibration-only readouts, with the motion of each readout.

    Calibration readouts without a motion are taken to be at the reference pose."""
    dev = y_all.device
    C, R, S = y_all.shape
    nd = omega_nominal.shape[0]
    ys, oms = [y_all[:, valid]], [omega_nominal]
    readout = torch.arange(R, device=dev)[:, None].expand(R, S)[valid]
    readouts = [readout]
    motions = [B] if B is not None else []
    if calibration is not None and calibration[0].shape[0]:
        ck, kk = calibration[0], calibration[1]
        Rc = ck.shape[0]
        ys.append(ck.to(dev, opt.dtype).permute(1, 0, 2).reshape(C, -1) / scale)
        oms.append(to_rad_per_voxel(kk.to(dev, torch.float64).reshape(-1, nd), dv).T)
        readouts.append(R + torch.arange(Rc, device=dev)[:, None].expand(Rc, ck.shape[2]).reshape(-1))
        if B is not None:
            cm = calibration[2] if len(calibration) > 2 and calibration[2] is not None else \
                torch.eye(nd + 1, dtype=torch.float64, device=dev).expand(Rc, nd + 1, nd + 1)
            motions.append(torch.as_tensor(cm).to(dev, torch.float64))
    return _Calibration(torch.cat(ys, 1), torch.cat(oms, 1).contiguous(),
                        torch.cat(readouts) if B is not None else None,
                        torch.cat(motions) if B is not None else None)


def reconstruct_samples(
    kspace: Tensor | np.ndarray,
    k_logical: Tensor | np.ndarray,
    *,
    matrix: tuple[int, ...],
    voxel_size_mm: Any,
    motion: Tensor | np.ndarray | None = None,
    coil_maps: Tensor | np.ndarray | None = None,
    coil_maps_frame: str = "scanner",
    sample_mask: Tensor | np.ndarray | None = None,
    calibration: tuple[Any, ...] | None = None,
    calibration_fallback: tuple[Tensor, Tensor] | None = None,
    whitening: Tensor | np.ndarray | None = None,
    recon_matrix: tuple[int, ...] | None = None,
    options: ReconOptions | None = None,
    callback: Callable[[int, Tensor, Tensor], None] | None = None,
    maps_only: bool = False,
) -> ReconResult:
    """Reconstruct one volume (or slice) in the reference pose.

    Parameters
    ----------
    kspace : Tensor or ndarray (R, C, S), complex
        Samples of R readouts, C coils, S samples per readout (section-3 sign convention),
        any scale.
    k_logical : Tensor or ndarray (R, S, ndim)
        Nominal sample positions, rad/mm, logical frame (read, phase[, slice]).
    matrix : tuple of int (ndim,)
        Reconstruction (solve) grid.
    voxel_size_mm : array-like (ndim,)
    motion : Tensor or ndarray (R, ndim+1, ndim+1), optional
        Logical-frame motion ``B`` of every readout (None: no motion correction). General
        affine matrices are accepted; no Jacobian enters (spins are conserved, paper
        Eqs. 14-15).
    coil_maps : Tensor or ndarray (C, *matrix), optional
        User maps (used at their own scale); estimated from the k-space if absent.
    coil_maps_frame : {"scanner", "reference"}
        Frame of ``coil_maps``: ``scanner`` maps (like estimated ones) follow ``coil_mode``;
        ``reference`` maps are used as given.
    sample_mask : Tensor or ndarray of bool (R, S), optional
        Samples to use (False: not acquired).
    calibration : tuple (Tensor (Rc, C, S), Tensor (Rc, S, ndim)[, Tensor (Rc, ndim+1, ndim+1)])
        Calibration-only readouts, their nominal positions (rad/mm) and, optionally, their
        motion: used to estimate coil maps, not in the data-consistency term.
    calibration_fallback : (Tensor (C, K2), Tensor (ndim, K2)), optional
        More calibration samples in the same units as ``kspace`` (nominal positions in
        rad/voxel), used for ESPIRiT when they enlarge the fully sampled region (other
        repetitions of an interleaved acquisition).
    whitening : Tensor or ndarray (V, C), optional
        The coil transform already applied to ``kspace`` (and to user maps): the whitening
        ``W = L^-1``, possibly followed by coil compression (``U^H W``, V <= C virtual coils).
        Maps estimated from the data are normalised to unit root-sum-of-squares in the
        receiver's own coil space (``sum_c |(W^+ C)_c|^2 = 1``, ``W^+`` the pseudo-inverse)
        and transformed back, so the image intensity is the same with or without whitening
        or compression; only the noise weighting changes.
    recon_matrix : tuple of int, optional
        The matrix the output is cropped to (``matrix`` spans the encoded FOV, which is larger
        with oversampling); ``calibration_size`` counts its lines. Default ``matrix``.
    options : ReconOptions
    callback : callable, optional
        ``callback(iteration, x, relative_residual)`` from CG (``x`` in normalised units).
    maps_only : bool
        Stop after the coil model (the maps per motion state and their poses): the result's
        ``image`` is None and ``stats`` has the coil model's entries only (``coil_mode``,
        ``coil_maps``, ``motion_states``, ``data_scale``, ``timings_s``). The calibration
        refinement's model needs no image: measured at 48^3, the operator, right-hand side and
        one CG iteration it skips took 0.9 of 2.1 s.

    Returns
    -------
    ReconResult
    """
    opt = options or ReconOptions()
    opt.validate()
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    dev = resolve_device(opt.device)
    backend = resolve_backend(opt.backend, dev)
    im_size = tuple(int(n) for n in matrix)
    lines = tuple(int(n) for n in (recon_matrix or im_size))
    nd = len(im_size)
    kspace = torch.as_tensor(kspace)
    k_logical = torch.as_tensor(k_logical)
    if k_logical.shape[-1] != nd or kspace.ndim != 3 or k_logical.shape[:2] != (kspace.shape[0], kspace.shape[2]):
        raise InputError(f"reconstruct: kspace {tuple(kspace.shape)} and k-space positions "
                         f"{tuple(k_logical.shape)} do not match a {nd}D grid")
    R, C, S = kspace.shape
    dv = torch.as_tensor(voxel_size_mm, dtype=torch.float64).to(dev)
    k_nom = k_logical.to(dev, torch.float64)
    valid = torch.ones(R, S, dtype=torch.bool, device=dev) if sample_mask is None \
        else torch.as_tensor(sample_mask).to(dev)
    B = None if motion is None else torch.as_tensor(motion).to(dev, torch.float64)
    if B is not None and B.shape != (R, nd + 1, nd + 1):
        raise InputError(f"reconstruct: motion must have shape ({R}, {nd + 1}, {nd + 1}), "
                         f"got {tuple(B.shape)}")

    # ---- scale, augmented k-space ---------------------------------------------------------
    raw = kspace.to(dev)
    scale = _data_scale(raw.permute(1, 0, 2)[:, valid])
    if scale == 0:
        raise InputError("reconstruct: every k-space sample is zero")
    y_all = (raw.to(torch.complex128) / scale).to(opt.dtype).permute(1, 0, 2)  # (C, R, S), O(1)
    aug = augment_kspace(k_nom, B)
    inside = grid_box_mask(aug.k_rotated, dv) & valid
    dropped = int((valid & ~inside).sum())
    outside_nominal = dropped if B is None else int((valid & ~grid_box_mask(k_nom, dv)).sum())
    if outside_nominal > _NOMINAL_OUTSIDE_WARN * max(int(valid.sum()), 1):
        # not motion (the rotated corners): the positions as acquired lie beyond the grid
        warnings.warn(f"reconstruct: {outside_nominal} of {int(valid.sum())} samples lie outside the grid's k-space "
                      "box as acquired (|k dv| > pi; the recon drops what stays outside it): check the "
                      "trajectory's units (trajectory_units) and the encoded field of view", UserWarning, stacklevel=2)
    y = y_all[:, inside]  # (C, K)
    omega = to_rad_per_voxel(aug.k_rotated[inside], dv).T.contiguous()  # (nd, K)
    phi = aug.phi[inside]
    K = omega.shape[1]
    if K == 0:
        raise InputError("reconstruct: no samples left inside the grid's k-space box")
    omega_nominal = to_rad_per_voxel(k_nom[valid], dv).T.contiguous()
    readout_of_sample = torch.arange(R, device=dev)[:, None].expand(R, S)[inside]
    timings["kspace_s"] = time.perf_counter() - t0

    # ---- coil maps and the coil model ------------------------------------------------------
    t1 = time.perf_counter()
    map_info: dict[str, Any] = {}
    normalize = True
    cal_pose = None
    W = None if whitening is None else torch.as_tensor(whitening).to(dev, opt.dtype)
    chunk_vox = espirit_chunk_voxels(C, opt.coil_chunk)
    if coil_maps is None:
        cal = _calibration_samples(y_all, valid, omega_nominal, B, calibration, dv, scale, opt)
        keep = None
        if B is not None and cal.motion is not None and cal.readout is not None:
            keep, cal_pose = calibration_pose(cal.omega, cal.readout, cal.motion, im_size, lines=lines,
                                              calibration_size=opt.calibration_size,
                                              tolerance_mm=opt.state_tolerance_mm, radius_mm=opt.state_radius_mm)
        fb = None
        if calibration_fallback is not None:
            fb = (torch.as_tensor(calibration_fallback[0]).to(dev, opt.dtype) / scale,
                  torch.as_tensor(calibration_fallback[1]).to(dev, torch.float64))
        est = None
        if keep is not None and not bool(keep.all()) and opt.coil_maps_method != "walsh":
            # ESPIRiT from the readouts near the calibration pose, if they fully sample a region
            try:
                est = estimate_coil_maps(cal.y[:, keep], cal.omega[:, keep], im_size, method="espirit",
                                         calibration_size=opt.calibration_size, lines=lines, backend=backend,
                                         dtype=opt.dtype, max_chunk_voxels=chunk_vox)
                est.info["calibration_readouts"] = "near the calibration pose"
            except ValueError:
                est = None  # not fully sampled near that pose: every readout (motion-blurred)
        if est is None and keep is not None and not bool(keep.all()) and opt.coil_maps_method != "walsh" \
                and opt.pose_windows:
            # ESPIRiT from every readout, in the calibration windows whose samples share one pose
            # (within a tenth of a voxel): the signal subspace is the scanner-fixed maps', the same
            # in every pose; after sudden moves every window inside one hold qualifies
            try:
                feats = pose_features(cal.motion.to(torch.float64), opt.state_radius_mm)[cal.readout]
                est = estimate_coil_maps(cal.y, cal.omega, im_size, method="espirit",
                                         calibration_size=opt.calibration_size, lines=lines, backend=backend,
                                         dtype=opt.dtype, max_chunk_voxels=chunk_vox, pose_features=feats,
                                         pose_tolerance_mm=0.1 * float(dv.min()))
                est.info["calibration_readouts"] = "all, in windows of one pose"
            except ValueError:
                est = None  # too few such windows (continuous motion): every readout (motion-blurred)
        if est is None:
            # Motion-blurred calibration data break ESPIRiT's k-space consistency; Walsh's local
            # covariance averages over the blur, so ``auto`` uses it there.
            blurred = keep is not None and not bool(keep.all())
            method = "walsh" if (blurred and opt.coil_maps_method == "auto") else opt.coil_maps_method
            est = estimate_coil_maps(cal.y, cal.omega, im_size, method=method,
                                     calibration_size=opt.calibration_size, lines=lines, backend=backend,
                                     dtype=opt.dtype, fallback=fb, max_chunk_voxels=chunk_vox)
            if blurred:
                est.info["calibration_readouts"] = "all (motion-blurred)"
        maps_scanner, support = est.maps, est.mask
        if W is not None:  # to the receiver's own coil space, unit root-sum-of-squares there
            maps_scanner = normalize_maps(torch.einsum("ij,j...->i...", torch.linalg.pinv(W), maps_scanner),
                                          support)
        frame = "scanner"
        map_info = {"method": est.method, **est.info}
    else:
        maps_scanner = torch.as_tensor(coil_maps).to(dev, opt.dtype)
        if tuple(maps_scanner.shape) != (C, *im_size):
            raise InputError(f"coil maps have shape {tuple(maps_scanner.shape)}, expected "
                             f"{(C, *im_size)}")
        support = (maps_scanner.abs() > 0).any(0)
        frame = coil_maps_frame
        normalize = False
        map_info = {"method": "user", "frame": frame}
    mode = opt.coil_mode
    if B is not None and mode == "auto":
        mode = _auto_coil_mode(B, opt)
    if B is None or frame == "reference":
        maps = maps_scanner[None]
        state_index, state_motion = None, None
        mode_used = "no-motion" if B is None else "as-given"
    else:
        model = reference_maps(maps_scanner, support, mode=mode, motion=B, calibration_pose=cal_pose,
                               voxel_size_mm=dv, max_states=opt.max_states, tolerance_mm=opt.state_tolerance_mm,
                               radius_mm=opt.state_radius_mm, physical=not normalize)
        if model.mode == "states":  # auto: one state when the maps barely differ; states: recorded only
            model = fewest_states(model, opt.state_map_tolerance if opt.coil_mode == "auto" else -1.0,
                                   opt.calibration_size)
        maps, state_index, mode_used, state_motion = model.maps, model.state, model.mode, model.poses
        map_info.update(model.info)
    if W is not None and coil_maps is None:  # estimated maps see the data's coil mixing
        maps = torch.einsum("ij,sj...->si...", W, maps)
    state = torch.zeros(K, dtype=torch.long, device=dev) if state_index is None \
        else state_index.to(dev)[readout_of_sample]
    n_states = maps.shape[0]
    timings["coil_maps_s"] = time.perf_counter() - t1
    if maps_only:
        timings["total_s"] = time.perf_counter() - t0
        return ReconResult(image=None, coil_maps=maps, state_motion=state_motion,
                           stats={"coil_mode": mode_used, "coil_maps": map_info, "motion_states": int(n_states),
                                  "data_scale": scale, "device": str(dev), "timings_s": timings})

    # ---- operator, right-hand side, normal operator, lambda ------------------------------
    t2 = time.perf_counter()
    weights = None
    nominal_cartesian = _on_grid_fraction(omega_nominal, im_size) >= 0.9
    dcf = opt.density_compensation
    spoke_dims = radial_dimensions(k_nom[valid.any(1)]) if dcf == "ramp" or (dcf == "auto" and not nominal_cartesian) \
        else 0
    if dcf == "auto":
        dcf = "none" if nominal_cartesian else "ramp" if spoke_dims else "pipe_menon"
    if dcf == "ramp" and not spoke_dims:
        raise InputError("reconstruct: density_compensation ramp needs a radial trajectory (readouts on lines "
                         "through the k-space centre)")
    if dcf == "ramp":
        partitions = None
        if spoke_dims < nd:  # stack-of-stars: each partition's spokes fill their own circle
            partitions = torch.unique(torch.round(k_nom[:, 0, spoke_dims:] * 1e6), dim=0, return_inverse=True)[1]
        share = spoke_direction_weights(aug.k_rotated, valid, spoke_dims, partitions)[inside]
        weights = radial_ramp(aug.k_rotated[inside].T, spoke_dims, spoke_spacing(k_nom, spoke_dims)) * share
        weights = weights / weights.mean()
    elif dcf == "pipe_menon":
        weights = pipe_menon_dcf(omega, im_size)
        weights = weights / weights.mean()
    if dcf != "none":
        map_info["density_compensation"] = dcf if dcf == "pipe_menon" else \
            f"ramp (|k|^{spoke_dims - 1} x the spokes' {'solid ' if spoke_dims == 3 else ''}angle shares)"
    per_sample = torch.ones(K, dtype=torch.float64, device=dev) if weights is None else weights.to(torch.float64)
    k_per_state = torch.zeros(n_states, dtype=torch.float64, device=dev).index_add_(0, state, per_sample)
    energy = (maps.abs().to(torch.float64) ** 2).sum(1)  # (S, *N)
    diag = (k_per_state.reshape(-1, *([1] * nd)) * energy).sum(0)
    on = diag > 0
    lam_rel = opt.lam if opt.lam is not None else LAMBDA_WEIGHTED if weights is not None \
        else LAMBDA_STILL if B is None else LAMBDA_MOVING
    lam_abs = lam_rel * (float(diag[on].mean()) if bool(on.any()) else float(K))
    gridded = grid_samples(y, omega, im_size) if (B is None and n_states == 1) else None
    box = None
    if gridded is not None:  # motion-free Cartesian fast path: masked FFTs
        ygrid, weight = gridded
        op: Any = CartesianSenseOp(maps[0], weight)
        rhs = op.adjoint(ygrid)
        normal = op.normal
        backend_used = "cartesian-fft"
    else:
        box = box_of_maps(maps, im_size) if opt.support_box else None
        phi_solve = phi if B is not None else None
        if box is not None:  # the image is zero outside the maps' support: solve on its box
            phi_solve = box.phase(omega) if phi_solve is None else phi_solve + box.phase(omega)
            map_info["solve_box"] = {"start": list(box.start), "size": list(box.size)}
        op = EncodingOperator(maps if box is None else box.crop(maps), omega, phi_solve, state=state,
                              backend=backend, toeplitz=opt.toeplitz, dtype=opt.dtype, weights=weights,
                              coil_chunk=opt.coil_chunk, **(fast_options(opt.dtype) if opt.toeplitz else {}))
        rhs = op.weighted_adjoint(y)  # (with the Toeplitz kernel's accuracy: E^H W E's)
        if opt.toeplitz:
            op.toeplitz_normal()  # kernels now, so the timing says where time goes
        normal = op.normal
        backend_used = op.backend
    timings["operator_and_rhs_s"] = time.perf_counter() - t2

    precond = None
    if opt.preconditioner == "circulant" and isinstance(op, EncodingOperator) and opt.toeplitz:
        precond = circulant_preconditioner(op.toeplitz_normal().kernels, op.im_size, lam_abs)
    cg_callback = callback
    if box is not None and callback is not None:
        def cg_callback(it: int, x: Tensor, rel: Tensor) -> None:
            callback(it, box.embed(x), rel)
    t3 = time.perf_counter()
    res = cg(lambda x: normal(x) + lam_abs * x, rhs, max_iterations=opt.max_iterations,
             tolerance=opt.tolerance, image_tolerance=opt.image_tolerance or None, preconditioner=precond,
             callback=cg_callback)
    if dev.type == "cuda":  # pragma: no cover
        torch.cuda.synchronize()
    timings["cg_s"] = time.perf_counter() - t3
    x = res.x if box is None else box.embed(res.x)
    image = (x.to(torch.complex128) * scale).to(opt.dtype)
    if not bool(torch.isfinite(torch.view_as_real(image)).all()):
        raise InputError("reconstruct: the image has non-finite voxels")
    if not bool((image != 0).any()):
        raise InputError("reconstruct: the image is all zero")
    timings["total_s"] = time.perf_counter() - t0
    stats = {
        "iterations": res.iterations,
        "residuals": [float(r) for r in res.residuals],
        "dropped_samples": dropped,
        "kept_samples": K,
        "backend": backend_used,
        "coil_mode": mode_used,
        "coil_maps": map_info,
        "motion_states": int(n_states),
        "lambda": lam_rel,
        "lambda_abs": lam_abs,
        "data_scale": scale,
        "device": str(dev),
        "timings_s": timings,
    }
    return ReconResult(image=image, coil_maps=maps, stats=stats, state_motion=state_motion)
