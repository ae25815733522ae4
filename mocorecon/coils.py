"""Coil sensitivities: estimation (Walsh), resampling into the reference pose, motion states.

Estimation uses Walsh's adaptive combination (Walsh, Gmitro & Marcellin 2000, as refined by
Inati): the map at each voxel is the dominant eigenvector of the locally averaged coil
covariance of low-resolution coil images. It was chosen over ESPIRiT because it needs no
calibration-matrix SVD, vectorises as batched 4x4..32x32 power iterations on a coarse grid, and
is accurate for the smooth maps of head arrays. The covariance is averaged and the eigenvectors
are computed on a grid subsampled by ``stride``; the maps are then interpolated back, which
keeps 128^3 estimation cheap.

Frames (DESIGN section 3): maps estimated from data are fixed to the scanner (the logical
frame of the prescription). Seen from the reference pose of a moving object they are
``C(B u0)``; :func:`resample_maps` performs that resampling, and :func:`motion_states` bins
readouts into a few motion states, each of which gets its own maps.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from .geometry.rotations import axis_angle_to_matrix, matrix_to_quaternion

__all__ = [
    "walsh_maps",
    "object_mask",
    "dilate",
    "upsample_centered",
    "resample_maps",
    "motion_states",
    "MotionStates",
    "normalize_maps",
    "COIL_MODES",
]

COIL_MODES = ("auto", "static", "dominant", "states")


def _box(x: Tensor, size: int, stride: int) -> Tensor:
    """Box average over the trailing spatial dims of ``x`` (B, *N), output on a strided grid.

    Separable: one 1D average per axis (windows clipped at the border), so the cost does not
    grow with the cube of ``size``.
    """
    nd = x.ndim - 1
    pool = F.avg_pool3d if nd == 3 else F.avg_pool2d
    pad = size // 2
    out = x[:, None]
    for axis in range(nd):
        k = [1] * nd
        s = [1] * nd
        p = [0] * nd
        k[axis], s[axis], p[axis] = size, stride, pad
        out = pool(out, kernel_size=tuple(k), stride=tuple(s), padding=tuple(p), count_include_pad=False)
    return out[:, 0]


def object_mask(coil_images: Tensor, *, threshold: float = 0.05, dilate_voxels: int = 4) -> Tensor:
    """A generous support mask from coil images (C, *N): smoothed root-sum-of-squares above
    ``threshold`` times its maximum, dilated by ``dilate_voxels``. Returns bool (*N)."""
    sos = torch.sqrt((coil_images.abs() ** 2).sum(0))
    sos = _box(sos[None].float(), 5, 1)[0]
    mask = sos > threshold * sos.max()
    return dilate(mask, dilate_voxels)


def dilate(mask: Tensor, voxels: int) -> Tensor:
    """Binary dilation of a bool mask (*N) by a box of half-width ``voxels`` (separable)."""
    if voxels <= 0:
        return mask
    nd = mask.ndim
    pool = F.max_pool3d if nd == 3 else F.max_pool2d
    out = mask[None, None].float()
    for axis in range(nd):
        k, p = [1] * nd, [0] * nd
        k[axis], p[axis] = 2 * voxels + 1, voxels
        out = pool(out, kernel_size=tuple(k), stride=1, padding=tuple(p))
    return out[0, 0] > 0


def upsample_centered(x: Tensor, shape: tuple[int, ...]) -> Tensor:
    """Resample (B, *Nc) from a coarse grid to (B, *shape) spanning the same FOV, with the
    fftshift convention on both (index ``N//2`` at the centre); linear, border-clamped.
    Complex input is resampled as real and imaginary parts."""
    Nc = x.shape[1:]
    cplx = torch.is_complex(x)
    src = torch.view_as_real(x).movedim(-1, 1).reshape(x.shape[0] * 2, *Nc) if cplx else x
    coords = []
    for n, nc in zip(shape, Nc):
        i = torch.arange(n, dtype=torch.float64, device=x.device)
        j = (i - n // 2) * nc / n + nc // 2  # coarse index at the same position
        coords.append(-1 + 2 * j / max(nc - 1, 1))
    grid = torch.stack(torch.meshgrid(*coords, indexing="ij")[::-1], dim=-1)[None].float()
    out = F.grid_sample(src[None].float(), grid, mode="bilinear", padding_mode="border", align_corners=True)[0]
    if cplx:
        out = torch.view_as_complex(out.reshape(x.shape[0], 2, *shape).movedim(1, -1).contiguous()).to(x.dtype)
    return out


def normalize_maps(maps: Tensor, mask: Tensor | None = None) -> Tensor:
    """Scale maps (C, *N) so that ``sum_c |C_c|^2 = 1`` at every voxel (zero outside ``mask``)."""
    norm = torch.sqrt((maps.abs() ** 2).sum(0, keepdim=True))
    out = torch.where(norm > 0, maps / torch.where(norm > 0, norm, torch.ones_like(norm)),
                      torch.zeros_like(maps))
    if mask is not None:
        out = out * mask.to(out.real.dtype)
    return out


def walsh_maps(coil_images: Tensor, *, kernel_size: int | None = None, stride: int | None = None,
               power_iterations: int = 20, mask: Tensor | None = None) -> Tensor:
    """Coil maps by Walsh's adaptive method.

    Parameters
    ----------
    coil_images : Tensor, shape (C, *N), complex
        Low-resolution coil images on the reconstruction grid (2D or 3D).
    kernel_size : int, optional
        Width of the local averaging box in voxels (odd). Default: about a tenth of the
        largest grid dimension, at least 3.
    stride : int, optional
        Subsampling of the grid on which eigenvectors are computed. Default: 1 below 48
        voxels per axis, then about one coarse voxel per 32nd of the grid.
    power_iterations : int
        Power-iteration steps for the dominant eigenvector.
    mask : Tensor of bool, shape (*N), optional
        Support; maps are zero outside it. Default: :func:`object_mask`.

    Returns
    -------
    Tensor, shape (C, *N), complex
        Maps with ``sum_c |C_c|^2 = 1`` inside the mask, phase relative to the strongest coil.
    """
    C, *N = coil_images.shape
    cdtype = coil_images.dtype
    imgs = coil_images
    # Local covariance R_ij = <I_i conj(I_j)>, averaged by a box and subsampled.
    prod = imgs[:, None] * imgs[None].conj()  # (C, C, *N)
    flat = torch.view_as_real(prod.reshape(C * C, *N)).movedim(-1, 1).reshape(C * C * 2, *N)
    if kernel_size is None:
        kernel_size = max(3, int(round(max(N) / 10)) // 2 * 2 + 1)
    if stride is None:
        stride = max(1, max(N) // 32) if max(N) >= 48 else 1
    # one box filter pass over the fine grid, evaluated on the strided coarse grid
    pooled = _box(flat.float(), kernel_size | 1, stride)
    Nc = pooled.shape[1:]
    pooled = pooled.reshape(C * C, 2, *Nc).movedim(1, -1).contiguous()
    Rc = torch.view_as_complex(pooled).reshape(C, C, -1).permute(2, 0, 1).contiguous()  # (V, C, C)
    v = torch.full((Rc.shape[0], C), C**-0.5, dtype=Rc.dtype, device=Rc.device)
    for _ in range(power_iterations):
        v = (Rc * v[:, None, :]).sum(-1)  # batched 'vij,vj->vi' without tiny-matrix bmm
        v = v * torch.rsqrt(torch.view_as_real(v).square().sum((-1, -2)).clamp_min(1e-30))[:, None]
    ref = (imgs.abs() ** 2).reshape(C, -1).sum(1).argmax()
    phase = v[:, ref] / v[:, ref].abs().clamp_min(1e-30)
    v = (v * phase.conj()[:, None]).T.reshape(C, *Nc)
    # Back to the fine grid: coarse index j sits at fine index j * stride.
    fine = [torch.arange(n, dtype=torch.float32, device=imgs.device) for n in N]
    grids = torch.meshgrid(*fine, indexing="ij")
    coords = [(-1 + 2 * (g / stride) / max(nc - 1, 1)) for g, nc in zip(grids, Nc)]
    grid = torch.stack(coords[::-1], dim=-1)[None]  # grid_sample wants (x=W, y=H, z=D)
    re_im = torch.view_as_real(v).movedim(-1, 1).reshape(1, C * 2, *Nc).float()
    up = F.grid_sample(re_im, grid, mode="bilinear", padding_mode="border", align_corners=True)
    up = up.reshape(C, 2, *N).movedim(1, -1).contiguous()
    maps = torch.view_as_complex(up).to(cdtype)
    if mask is None:
        mask = object_mask(coil_images)
    return normalize_maps(maps, mask)


def resample_maps(maps: Tensor, motion: Tensor, voxel_size_mm: Any) -> Tensor:
    """Scanner-fixed maps seen from the reference pose: ``C_ref(u0) = C(B u0)``.

    Parameters
    ----------
    maps : Tensor, shape (C, *N)
        Maps in the scanner-fixed logical frame on the reconstruction grid.
    motion : Tensor, shape (S, nd+1, nd+1) or (nd+1, nd+1)
        Logical-frame motion ``B`` of each motion state.
    voxel_size_mm : array-like (nd,)

    Returns
    -------
    Tensor, shape (S, C, *N) (or (C, *N) for a single matrix)
        Trilinear (bilinear in 2D) resampling; positions that leave the grid get zero maps.
    """
    single = motion.ndim == 2
    B = motion[None] if single else motion
    C, *N = maps.shape
    nd = len(N)
    dev = maps.device
    dv = torch.as_tensor(voxel_size_mm, dtype=torch.float64, device=dev)
    Nt = torch.tensor(N, dtype=torch.float64, device=dev)
    idx = torch.meshgrid(*[torch.arange(n, dtype=torch.float64, device=dev) for n in N], indexing="ij")
    u0 = (torch.stack(idx, -1) - torch.floor(Nt / 2)) * dv  # (*N, nd) logical mm
    B = B.to(torch.float64).to(dev)
    u = torch.einsum("sij,...j->s...i", B[:, :nd, :nd], u0) + B[:, None, :nd, nd].reshape(
        B.shape[0], *([1] * nd), nd)
    n = u / dv + torch.floor(Nt / 2)
    norm = -1 + 2 * n / (Nt - 1).clamp_min(1)
    grid = norm.flip(-1).float()  # (S, *N, nd) in grid_sample's (W, H, D) order
    S = B.shape[0]
    re_im = torch.view_as_real(maps).movedim(-1, 1).reshape(1, C * 2, *N).float().expand(S, -1, *N)
    out = F.grid_sample(re_im, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    out = torch.view_as_complex(out.reshape(S, C, 2, *N).movedim(2, -1).contiguous()).to(maps.dtype)
    return out[0] if single else out


@dataclass
class MotionStates:
    """Readouts binned into motion states.

    Attributes
    ----------
    index : Tensor of int (R,)
        Motion state of every readout.
    motion : Tensor (S, nd+1, nd+1)
        Representative logical-frame motion of each state (feature-wise median).
    spread_mm : float
        Largest displacement between a readout's motion and its state's, at ``radius_mm``.
    """

    index: Tensor
    motion: Tensor
    spread_mm: float


def _features(B: Tensor, radius_mm: float) -> Tensor:
    """(R, nd+1, nd+1) -> (R, 6) or (R, 3): translation (mm) and radius * rotation vector."""
    nd = B.shape[-1] - 1
    if nd == 2:
        ang = torch.atan2(B[:, 1, 0], B[:, 0, 0])
        return torch.cat([B[:, :2, 2], radius_mm * ang[:, None]], dim=1)
    q = matrix_to_quaternion(B[:, :3, :3])
    vnorm = torch.linalg.vector_norm(q[:, 1:], dim=1, keepdim=True)
    angle = 2 * torch.atan2(vnorm, q[:, :1])
    rotvec = torch.where(vnorm > 1e-12, q[:, 1:] / vnorm.clamp_min(1e-12) * angle,
                         2 * q[:, 1:])
    return torch.cat([B[:, :3, 3], radius_mm * rotvec], dim=1)


def _from_features(f: Tensor, radius_mm: float, nd: int) -> Tensor:
    out = torch.eye(nd + 1, dtype=f.dtype, device=f.device).repeat(f.shape[0], 1, 1)
    if nd == 2:
        ang = f[:, 2] / radius_mm
        c, s = torch.cos(ang), torch.sin(ang)
        out[:, 0, 0], out[:, 0, 1], out[:, 1, 0], out[:, 1, 1] = c, -s, s, c
        out[:, :2, 2] = f[:, :2]
    else:
        out[:, :3, :3] = axis_angle_to_matrix(f[:, 3:] / radius_mm)
        out[:, :3, 3] = f[:, :3]
    return out


def motion_states(motion: Tensor, *, max_states: int = 4, tolerance_mm: float = 2.0,
                  radius_mm: float = 60.0, n_states: int | None = None,
                  iterations: int = 20) -> MotionStates:
    """Bin per-readout motion into at most ``max_states`` states (k-means on pose features).

    Parameters
    ----------
    motion : Tensor (R, nd+1, nd+1)
        Logical-frame rigid motion per readout.
    max_states : int
        Upper bound on the number of states.
    tolerance_mm : float
        Stop adding states once every readout lies within this displacement of its state
        (translation plus ``radius_mm`` times the rotation angle).
    radius_mm : float
        Lever arm converting rotation to displacement (about the object's radius).
    n_states : int, optional
        Force exactly this many states (``min(n_states, R)``).

    Returns
    -------
    MotionStates
        State index per readout, representative motion per state (S, nd+1, nd+1), spread (mm).
    """
    nd = motion.shape[-1] - 1
    f = _features(motion.to(torch.float64), radius_mm)
    R = f.shape[0]
    ks = [min(n_states, R)] if n_states else list(range(1, min(max_states, R) + 1))
    best = None
    for k in ks:
        # deterministic farthest-point initialisation, then Lloyd iterations
        centers = f.median(dim=0).values[None]
        for _ in range(1, k):
            d = torch.cdist(f, centers).min(dim=1).values
            centers = torch.cat([centers, f[d.argmax()][None]], dim=0)
        for _ in range(iterations if k > 1 else 0):
            idx = torch.cdist(f, centers).argmin(dim=1)
            centers = torch.stack([f[idx == j].median(dim=0).values if (idx == j).any() else centers[j]
                                   for j in range(k)])
        idx = torch.cdist(f, centers).argmin(dim=1)
        spread = float(torch.linalg.vector_norm(f - centers[idx], dim=1).max()) if R else 0.0
        best = (idx, centers, spread)
        if spread <= tolerance_mm:
            break
    if best is None:
        raise ValueError(f"motion_states: need max_states >= 1 and at least one readout, got {max_states}, {R}")
    idx, centers, spread = best
    used, idx = torch.unique(idx, return_inverse=True)
    return MotionStates(index=idx, motion=_from_features(centers[used], radius_mm, nd).to(motion.dtype),
                        spread_mm=spread)
