"""Motion-corrected reconstruction from k-space samples (no I/O).

:func:`reconstruct_samples` takes samples, their nominal logical-frame k-space positions and
one logical-frame motion matrix per readout, and solves the augmented SENSE problem

    (E^H E + lambda_abs I) x = E^H y,    E = Phase . NUFFT(R^T k) . C

with conjugate gradients on the Toeplitz normal operator. The image is the object in its
reference pose on the nominal grid (DESIGN sections 3-4).

``lam`` is relative: ``lambda_abs = lam * K`` with ``K`` the number of kept samples, which
is the diagonal of ``E^H E`` for maps with ``sum_c |C_c|^2 = 1``.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from .coils import (
    COIL_MODES,
    dilate,
    motion_states,
    normalize_maps,
    object_mask,
    resample_maps,
    upsample_centered,
    walsh_maps,
)
from .errors import ConfigError, InputError
from .kspace.augmented import augment_kspace, grid_box_mask, to_rad_per_voxel
from .operators.cartesian import CartesianSenseOp
from .operators.encoding import EncodingOperator
from .operators.nufft import NUFFT, resolve_backend
from .solvers.cg import cg

__all__ = ["ReconOptions", "ReconResult", "reconstruct_samples", "estimate_coil_maps"]


@dataclass
class ReconOptions:
    """Solver and model options.

    Attributes
    ----------
    lam : float
        Tikhonov weight relative to the diagonal of ``E^H E`` (see module docstring).
    max_iterations : int
        CG iteration cap.
    tolerance : float
        CG stop on the relative residual.
    backend : str
        NUFFT backend: ``auto`` (fastest available), ``finufft``, ``cufinufft``, ``torchkbnufft``.
    coil_mode : str
        How scanner-fixed coil maps enter the model of a moving object:
        ``static`` (maps used as estimated: coils move with the object),
        ``dominant`` (maps resampled with the median motion state; exact for inter-scan motion),
        ``states`` (readouts binned into motion states, each with its own resampled maps and
        Toeplitz kernel), ``auto`` (``states`` with as few states as keep every readout within
        ``state_tolerance_mm`` of its state, at most ``max_states``; one state when motion is
        small). Default ``auto``.
    max_states, state_tolerance_mm, state_radius_mm :
        Motion-state binning parameters (see :func:`mocorecon.coils.motion_states`).
    toeplitz : bool
        Use the Toeplitz normal operator (else a NUFFT pair per iteration).
    calibration_size : int
        Width (in k-space lines) of the central region used to estimate coil maps.
    mask_dilation : int, optional
        Extra dilation (voxels) of the coil-map support; default grows with the motion.
    device : str
        ``cpu``, ``cuda`` or ``auto``.
    dtype : torch.dtype
        Complex working precision.
    """

    lam: float = 1e-3
    max_iterations: int = 30
    tolerance: float = 1e-6
    backend: str = "auto"
    coil_mode: str = "auto"
    max_states: int = 4
    state_tolerance_mm: float = 2.0
    state_radius_mm: float = 60.0
    toeplitz: bool = True
    calibration_size: int = 24
    mask_dilation: int | None = None
    device: str = "cpu"
    dtype: torch.dtype = torch.complex64

    def validate(self) -> None:
        if self.coil_mode not in COIL_MODES:
            raise ConfigError(f"coil_mode {self.coil_mode!r}: choose one of {', '.join(COIL_MODES)}")
        if not (self.lam >= 0 and math.isfinite(self.lam)):
            raise ConfigError(f"lambda must be finite and >= 0, got {self.lam}")
        if self.max_iterations < 0:
            raise ConfigError(f"iterations must be >= 0, got {self.max_iterations}")
        if self.max_states < 1:
            raise ConfigError(f"max_states must be >= 1, got {self.max_states}")
        if self.calibration_size < 2:
            raise ConfigError(f"calibration_size must be >= 2, got {self.calibration_size}")


@dataclass
class ReconResult:
    """Image in the reference pose and statistics.

    Attributes
    ----------
    image : Tensor (*N), complex
        Reconstruction on the grid (logical frame, fftshift convention).
    coil_maps : Tensor (S, C, *N)
        Maps used, per motion state (reference pose).
    stats : dict
        ``iterations``, ``residuals``, ``dropped_samples``, ``kept_samples``, ``backend``,
        ``coil_mode``, ``motion_states``, ``lambda_abs``, ``timings_s`` (per stage).
    """

    image: Tensor
    coil_maps: Tensor
    stats: dict[str, Any] = field(default_factory=dict)


def resolve_device(device: str) -> torch.device:
    """``auto`` picks CUDA when available."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(device)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError("device 'cuda' requested but CUDA is not available")
    return dev


def _calibration_window(omega: Tensor, lines: tuple[int, ...], size: int) -> Tensor:
    """Hann window over the central ``size`` k-space lines -> weights (K,).

    ``omega`` (ndim, K) is in rad/voxel; ``lines[d]`` is the number of lines spanning
    ``[-pi, pi)`` along axis ``d`` of the *recon* matrix (with readout oversampling the solve
    grid is longer along read, but the window must cover the same k-extent).
    """
    w = torch.ones(omega.shape[1], dtype=omega.dtype, device=omega.device)
    for d, n in enumerate(lines):
        half = math.pi * min(size, n) / n  # rad/voxel
        r = (omega[d].abs() / half).clamp(max=1.0)
        w = w * torch.cos(0.5 * math.pi * r) ** 2
    return w


def estimate_coil_maps(y: Tensor, omega: Tensor, im_size: tuple[int, ...], *, backend: str,
                       calibration_size: int = 24, dilate_voxels: int = 4, lines: tuple[int, ...] | None = None,
                       dtype: torch.dtype = torch.complex64) -> tuple[Tensor, Tensor]:
    """Walsh maps from the k-space centre, in the frame of the given positions.

    Parameters
    ----------
    y : Tensor (C, K)
        Samples.
    omega : Tensor (ndim, K)
        Their nominal positions in rad/voxel (scanner-fixed logical frame).
    lines : tuple of int, optional
        Lines per axis that ``calibration_size`` counts in (the recon matrix; default ``im_size``).

    Returns
    -------
    maps : Tensor (C, *N)
    mask : Tensor of bool (*N)
    """
    lines = lines or im_size
    w = _calibration_window(omega, lines, calibration_size)
    keep = w > 1e-6
    # The low-resolution image is band-limited: compute it, and the maps, on a coarse grid over
    # the same FOV (twice the Nyquist rate of the window), then interpolate. This keeps map
    # estimation cheap at any matrix size.
    coarse = tuple(min(g, 2 * math.ceil(g * min(calibration_size, n) / n)) for g, n in zip(im_size, lines))
    scale = torch.tensor([g / c for g, c in zip(im_size, coarse)], dtype=omega.dtype, device=omega.device)
    nufft = NUFFT(coarse, omega[:, keep] * scale[:, None], backend=backend, dtype=dtype)
    low = nufft.adjoint(y[:, keep] * w[keep].to(dtype))
    factor = max(g / c for g, c in zip(im_size, coarse))
    mask_c = object_mask(low, dilate_voxels=0)
    maps_c = walsh_maps(low, mask=torch.ones(coarse, dtype=torch.bool, device=low.device))
    sos = upsample_centered(mask_c[None].float(), im_size)[0]
    mask = dilate(sos > 0.25, dilate_voxels + int(math.ceil(factor)))
    maps = upsample_centered(maps_c, im_size)
    return normalize_maps(maps, mask), mask


def _on_grid_indices(omega: Tensor, im_size: tuple[int, ...]) -> Tensor | None:
    """Integer Cartesian indices (ndim, K) if every position is on the grid, else None."""
    n = torch.as_tensor(im_size, dtype=omega.dtype, device=omega.device)[:, None]
    m = omega * n / (2 * math.pi)
    mr = torch.round(m)
    if (m - mr).abs().max() > 1e-4:
        return None
    idx = mr.long() + (n.long() // 2)
    if (idx < 0).any() or (idx >= n.long()).any():
        return None
    return idx


def reconstruct_samples(
    kspace: Tensor,
    k_logical: Tensor,
    *,
    matrix: tuple[int, ...],
    voxel_size_mm: Any,
    motion: Tensor | None = None,
    coil_maps: Tensor | None = None,
    coil_maps_frame: str = "scanner",
    sample_mask: Tensor | None = None,
    calibration: tuple[Tensor, Tensor] | None = None,
    recon_matrix: tuple[int, ...] | None = None,
    options: ReconOptions | None = None,
    callback: Callable[[int, Tensor, Tensor], None] | None = None,
) -> ReconResult:
    """Reconstruct one volume (or slice) in the reference pose.

    Parameters
    ----------
    kspace : Tensor (R, C, S), complex
        Samples of R readouts, C coils, S samples per readout (section-3 sign convention).
    k_logical : Tensor (R, S, ndim)
        Nominal sample positions, rad/mm, logical frame (read, phase[, slice]).
    matrix : tuple of int (ndim,)
        Reconstruction grid.
    voxel_size_mm : array-like (ndim,)
    motion : Tensor (R, ndim+1, ndim+1), optional
        Logical-frame motion ``B`` of every readout (None: no motion correction).
    coil_maps : Tensor (C, *matrix), optional
        User maps; estimated from the k-space centre if absent.
    coil_maps_frame : {"scanner", "reference"}
        Frame of ``coil_maps``: ``scanner`` maps (like estimated ones) are resampled according
        to ``coil_mode``; ``reference`` maps are used as given.
    sample_mask : Tensor of bool (R, S), optional
        Samples to use (False: not acquired).
    calibration : (Tensor (Rc, C, S), Tensor (Rc, S, ndim)), optional
        Extra calibration-only readouts and their nominal positions (rad/mm): used, with the
        imaging data, to estimate coil maps, but not in the data-consistency term.
    recon_matrix : tuple of int, optional
        The matrix the output is cropped to (``matrix`` spans the encoded FOV, which is larger
        with oversampling); ``calibration_size`` counts its lines. Default ``matrix``.
    options : ReconOptions
    callback : callable, optional
        ``callback(iteration, x, relative_residual)`` from CG.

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
    nd = len(im_size)
    if k_logical.shape[-1] != nd or kspace.ndim != 3 or k_logical.shape[:2] != (kspace.shape[0], kspace.shape[2]):
        raise InputError(f"reconstruct: kspace {tuple(kspace.shape)} and k-space positions "
                         f"{tuple(k_logical.shape)} do not match a {nd}D grid")
    R, C, S = kspace.shape
    dv = torch.as_tensor(voxel_size_mm, dtype=torch.float64)
    k_nom = k_logical.to(dev, torch.float64)
    y_all = kspace.to(dev, opt.dtype).permute(1, 0, 2)  # (C, R, S)
    valid = torch.ones(R, S, dtype=torch.bool, device=dev) if sample_mask is None else sample_mask.to(dev)
    B = None if motion is None else torch.as_tensor(motion).to(dev, torch.float64)
    if B is not None and B.shape != (R, nd + 1, nd + 1):
        raise InputError(f"reconstruct: motion must have shape ({R}, {nd + 1}, {nd + 1}), "
                         f"got {tuple(B.shape)}")

    if B is not None:
        det = torch.linalg.det(B[:, :nd, :nd]).abs()
        if ((det - 1).abs() > 1e-6).any():  # affine motion: s = |det F| e^{-i d.k} M0(F^T k)
            y_all = y_all / det.to(y_all.real.dtype)[None, :, None]
    aug = augment_kspace(k_nom, B)
    inside = grid_box_mask(aug.k_rotated, dv.to(dev)) & valid
    dropped = int((valid & ~inside).sum())
    y = y_all[:, inside]  # (C, K)
    omega = to_rad_per_voxel(aug.k_rotated[inside], dv.to(dev)).T.contiguous()  # (nd, K)
    phi = aug.phi[inside]
    K = omega.shape[1]
    if K == 0:
        raise InputError("reconstruct: no samples left inside the grid's k-space box")
    omega_nominal = to_rad_per_voxel(k_nom[valid], dv.to(dev)).T.contiguous()
    timings["kspace_s"] = time.perf_counter() - t0

    # ---- coil maps -----------------------------------------------------------------------
    t1 = time.perf_counter()
    readout_of_sample = torch.arange(R, device=dev)[:, None].expand(R, S)[inside]
    state_index = torch.zeros(K, dtype=torch.long, device=dev)
    mode = opt.coil_mode
    max_motion_mm = 0.0  # largest displacement of a point at state_radius_mm from the centre
    if B is not None and R:
        shift = B[:, :nd, nd].norm(dim=1)
        eye = torch.eye(nd, dtype=B.dtype, device=B.device)
        spin = torch.linalg.matrix_norm(B[:, :nd, :nd] - eye, ord=2)  # = 2 sin(angle / 2) if rigid
        max_motion_mm = float((shift + opt.state_radius_mm * spin).max())
    if coil_maps is None:
        dil = opt.mask_dilation
        if dil is None:
            dil = min(4 + int(math.ceil(max_motion_mm / float(dv.min()))), max(im_size) // 4)
        y_cal, om_cal = y_all[:, valid], omega_nominal
        if calibration is not None and calibration[0].shape[0]:
            ck, kk = calibration
            y_cal = torch.cat([y_cal, ck.to(dev, opt.dtype).permute(1, 0, 2).reshape(C, -1)], dim=1)
            om_c = to_rad_per_voxel(kk.to(dev, torch.float64).reshape(-1, nd), dv.to(dev)).T
            om_cal = torch.cat([om_cal, om_c], dim=1)
        maps_scanner, _ = estimate_coil_maps(y_cal, om_cal.contiguous(), im_size, backend=backend,
                                             calibration_size=opt.calibration_size, lines=recon_matrix,
                                             dilate_voxels=dil, dtype=opt.dtype)
        frame = "scanner"
    else:
        maps_scanner = coil_maps.to(dev, opt.dtype)
        if tuple(maps_scanner.shape) != (C, *im_size):
            raise InputError(f"coil maps have shape {tuple(maps_scanner.shape)}, expected "
                             f"{(C, *im_size)}")
        frame = coil_maps_frame
    n_states = 1
    if B is None or frame == "reference" or mode == "static":
        maps = maps_scanner[None]
        mode_used = "static" if B is not None and frame == "scanner" else "no-motion" if B is None else "as-given"
    elif mode == "dominant":
        st = motion_states(B, n_states=1, radius_mm=opt.state_radius_mm)
        maps = resample_maps(maps_scanner, st.motion, dv)
        mode_used = "dominant"
    else:  # "states": exactly max_states; "auto": as few as keep readouts within tolerance
        st = motion_states(B, max_states=opt.max_states, tolerance_mm=opt.state_tolerance_mm,
                           radius_mm=opt.state_radius_mm, n_states=opt.max_states if mode == "states" else None)
        maps = resample_maps(maps_scanner, st.motion, dv)
        state_index = st.index.to(dev)[readout_of_sample]
        n_states = maps.shape[0]
        mode_used = "states"
    timings["coil_maps_s"] = time.perf_counter() - t1

    # ---- operator, right-hand side, normal operator --------------------------------------
    t2 = time.perf_counter()
    lam_abs = opt.lam * K
    cart_idx = _on_grid_indices(omega, im_size) if (B is None and n_states == 1) else None
    if cart_idx is not None:
        # Motion-free Cartesian fast path: grid the data (repeats accumulate), plain FFTs.
        flat = torch.zeros(int(torch.tensor(im_size).prod()), dtype=torch.float64, device=dev)
        lin = torch.zeros(K, dtype=torch.long, device=dev)
        for d in range(nd):
            lin = lin * im_size[d] + cart_idx[d]
        flat.index_add_(0, lin, torch.ones(K, dtype=torch.float64, device=dev))
        counts = flat.reshape(im_size)
        ygrid = torch.zeros(C, flat.numel(), dtype=opt.dtype, device=dev)
        ygrid.index_add_(1, lin, y)
        ygrid = ygrid.reshape(C, *im_size)
        weight = torch.sqrt(counts)
        op = CartesianSenseOp(maps[0], weight)
        ygrid = torch.where(counts > 0, ygrid / weight.clamp_min(1).to(opt.dtype), torch.zeros_like(ygrid))
        rhs = op.adjoint(ygrid)
        normal = op.normal
        backend_used = "cartesian-fft"
    else:
        op = EncodingOperator(maps, omega, phi if B is not None else None, state=state_index,
                              backend=backend, toeplitz=opt.toeplitz, dtype=opt.dtype)
        rhs = op.adjoint(y)
        if opt.toeplitz:
            op.toeplitz_normal()  # kernels now, so the timing says where time goes
        normal = op.normal
        backend_used = op.backend
    timings["operator_and_rhs_s"] = time.perf_counter() - t2

    t3 = time.perf_counter()
    res = cg(lambda x: normal(x) + lam_abs * x, rhs, max_iterations=opt.max_iterations,
             tolerance=opt.tolerance, callback=callback)
    if dev.type == "cuda":  # pragma: no cover
        torch.cuda.synchronize()
    timings["cg_s"] = time.perf_counter() - t3
    timings["total_s"] = time.perf_counter() - t0
    stats = {
        "iterations": res.iterations,
        "residuals": [float(r) for r in res.residuals],
        "dropped_samples": dropped,
        "kept_samples": K,
        "backend": backend_used,
        "coil_mode": mode_used,
        "motion_states": int(maps.shape[0]),
        "lambda_abs": lam_abs,
        "device": str(dev),
        "timings_s": timings,
    }
    return ReconResult(image=res.x, coil_maps=maps, stats=stats)
