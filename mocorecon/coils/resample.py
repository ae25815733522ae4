"""Coil maps on image grids: masks, dilation, normalisation, extension and resampling.

Frames (DESIGN section 3): maps estimated from data are fixed to the scanner (the logical
frame of the prescription). Seen from the reference pose of a moving object they are
``C(B u0)``; :func:`resample_maps` performs that resampling. Voxel positions come from
:mod:`mocorecon.geometry.grid` (index ``N//2`` is the FOV centre).
"""

from __future__ import annotations

import math
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from ..geometry.grid import voxel_coordinates, voxel_index

__all__ = ["dilate", "upsample_centered", "normalize_maps", "resample_maps", "resample_mask",
           "resample_unit_maps", "reference_direction", "extend_maps", "box_average"]


def box_average(x: Tensor, size: int, stride: int = 1) -> Tensor:
    """Box average over the trailing spatial dims of real ``x`` (B, *N), output on a strided
    grid. Separable: one 1D average per axis (windows clipped at the border)."""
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


def _as_channels(x: Tensor) -> Tensor:
    """Complex (B, *N) -> real (2B, *N) (real and imaginary parts interleaved per map)."""
    return torch.view_as_real(x).movedim(-1, 1).reshape(x.shape[0] * 2, *x.shape[1:])


def _from_channels(x: Tensor, dtype: torch.dtype) -> Tensor:
    B2, *N = x.shape
    return torch.view_as_complex(x.reshape(B2 // 2, 2, *N).movedim(1, -1).contiguous()).to(dtype)


def upsample_centered(x: Tensor, shape: tuple[int, ...]) -> Tensor:
    """Resample (B, *Nc) from a coarse grid to (B, *shape) spanning the same FOV, with the
    fftshift convention on both (index ``N//2`` at the centre); linear, border-clamped.
    Complex input is resampled as real and imaginary parts."""
    Nc = x.shape[1:]
    cplx = torch.is_complex(x)
    src = _as_channels(x) if cplx else x
    coords = []
    for n, nc in zip(shape, Nc):
        i = torch.arange(n, dtype=torch.float64, device=x.device)
        j = (i - n // 2) * nc / n + nc // 2  # coarse index at the same position
        coords.append(-1 + 2 * j / max(nc - 1, 1))
    grid = torch.stack(torch.meshgrid(*coords, indexing="ij")[::-1], dim=-1)[None].float()
    out = F.grid_sample(src[None].float(), grid, mode="bilinear", padding_mode="border", align_corners=True)[0]
    return _from_channels(out, x.dtype) if cplx else out


def normalize_maps(maps: Tensor, mask: Tensor | None = None) -> Tensor:
    """Scale maps (..., C, *N) so that ``sum_c |C_c|^2 = 1`` at every voxel (zero outside
    ``mask`` (*N) and where all coils are zero). Overflow-safe: where the plain norm could
    overflow or underflow, each voxel is divided by its largest coil magnitude before squaring."""
    nd = mask.ndim if mask is not None else maps.ndim - 1
    cdim = maps.ndim - nd - 1
    mag = maps.abs()
    peak = mag.amax(cdim, keepdim=True)
    norm = torch.sqrt(mag.square_().sum(cdim, keepdim=True))
    low = torch.finfo(norm.dtype).tiny ** 0.4  # squares of coils this small could underflow
    if bool(torch.isfinite(norm).all()) and not bool(((peak > 0) & (norm < low)).any()):
        # the usual case (maps O(1), e.g. unit eigenvectors): no overflow or underflow possible
        inv = torch.where(norm > 0, norm.reciprocal(), torch.zeros_like(norm))  # (1/0 = inf, not taken)
        if mask is not None:
            inv = inv * mask.to(inv.dtype)
        return maps * inv
    safe = torch.where(peak > 0, peak, torch.ones_like(peak))
    scaled = maps / safe
    norm = torch.sqrt((scaled.abs() ** 2).sum(cdim, keepdim=True))
    out = torch.where(peak > 0, scaled / torch.where(norm > 0, norm, torch.ones_like(norm)), torch.zeros_like(maps))
    if mask is not None:
        out = out * mask.to(out.real.dtype)
    return out


def extend_maps(maps: Tensor, mask: Tensor, voxels: int) -> Tensor:
    """Extend maps (C, *N) beyond ``mask`` (*N) by ``voxels`` (nearest-neighbour growth).

    Each pass gives the unknown voxels next to the known region the value of a known
    neighbour (axis by axis), so maps that are valid only where the object was during
    calibration can be sampled where it is in another motion state. Values are copied, never
    averaged: averaging unit vectors whose common phase varies (near a phase singularity of
    the reference) would cancel them. The growth runs on a map of source voxels (one index
    per voxel, not C complex values) and the maps are gathered once at the end. Returns the
    maps on the grown support (zero beyond)."""
    nd = mask.ndim
    N = tuple(mask.shape)
    known = mask.clone()
    source = torch.arange(math.prod(N), device=mask.device).reshape(N)  # the voxel each one copies
    for _ in range(max(0, int(voxels))):
        if bool(known.all()):
            break
        for axis in range(nd):
            for step in (1, -1):
                src = [slice(None)] * nd
                dst = [slice(None)] * nd
                if step == 1:
                    src[axis], dst[axis] = slice(0, -1), slice(1, None)
                else:
                    src[axis], dst[axis] = slice(1, None), slice(0, -1)
                fill = known[tuple(src)] & ~known[tuple(dst)]
                if not bool(fill.any()):
                    continue
                view = source[tuple(dst)]
                view.copy_(torch.where(fill, source[tuple(src)], view))
                known[tuple(dst)] |= fill
    x = (maps * mask.to(maps.real.dtype)).reshape(maps.shape[0], -1)[:, source.reshape(-1)].reshape(maps.shape)
    return normalize_maps(x, known)


def _sample_grid(motion: Tensor, N: tuple[int, ...], voxel_size_mm: Any, device: torch.device) -> Tensor:
    """grid_sample coordinates of ``B u0`` for every voxel ``u0`` of the grid, (S, *N, nd)."""
    n = _voxel_coordinates(motion, N, voxel_size_mm, device)
    Nt = torch.tensor(N, dtype=torch.float64, device=device)
    norm = -1 + 2 * n / (Nt - 1).clamp_min(1)
    return norm.flip(-1).float()  # grid_sample's (W, H, D) order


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
    grid = _sample_grid(B, tuple(N), voxel_size_mm, maps.device)
    S = B.shape[0]
    re_im = _as_channels(maps).float()[None].expand(S, -1, *N)
    out = F.grid_sample(re_im, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    out = torch.stack([_from_channels(o, maps.dtype) for o in out])
    return out[0] if single else out


def resample_mask(mask: Tensor, motion: Tensor, voxel_size_mm: Any) -> Tensor:
    """A scanner-frame support mask (*N) seen from the reference pose: ``M(B u0) > 0.5``
    for one motion matrix (nd+1, nd+1)."""
    grid = _sample_grid(motion[None], tuple(mask.shape), voxel_size_mm, mask.device)
    out = F.grid_sample(mask[None, None].float(), grid, mode="bilinear", padding_mode="zeros", align_corners=True)
    return out[0, 0] > 0.5


def _voxel_coordinates(motion: Tensor, N: tuple[int, ...], voxel_size_mm: Any, device: torch.device) -> Tensor:
    """Fractional voxel indices of ``B u0`` for every voxel ``u0`` (S, *N, nd)."""
    nd = len(N)
    u0 = voxel_coordinates(N, voxel_size_mm, device=device)  # (*N, nd) logical mm
    B = motion.to(device, torch.float64)
    u = torch.einsum("sij,...j->s...i", B[:, :nd, :nd], u0) + B[:, None, :nd, nd].reshape(B.shape[0], *([1] * nd), nd)
    return voxel_index(u, N, voxel_size_mm)


def reference_direction(maps: Tensor) -> Tensor:
    """The maps' first principal component over voxels (C,): a virtual body coil."""
    flat = maps.reshape(maps.shape[0], -1).to(torch.complex128)
    _, U = torch.linalg.eigh(flat @ flat.conj().T)
    return U[:, -1].to(maps.dtype)


def resample_unit_maps(maps: Tensor, motion: Tensor, voxel_size_mm: Any, *, chunk: int | None = None,
                       where: Tensor | None = None) -> Tensor:
    """Resample unit-norm maps (C, *N) with ``C(B u0)``, interpolating phase-aligned.

    Normalised maps carry a per-voxel common phase (relative to a virtual body coil) that
    is singular where that coil sees nothing; plain (tri)linear interpolation across such a
    point cancels the maps to near zero. Here each corner's vector is first aligned in phase
    with the heaviest corner, then combined with the (tri)linear weights; finally every voxel
    is given the phase that makes the virtual body coil ``u^H C`` real positive, the same rule
    for every motion state (so the image's phase factor is consistent across states).

    Parameters
    ----------
    maps : Tensor (C, *N), unit norm where nonzero
    motion : Tensor (S, nd+1, nd+1)
    voxel_size_mm : array-like (nd,)
    where : Tensor of bool (*N), optional
        Only these voxels are computed (the others are zero): the support the caller keeps.

    Returns
    -------
    Tensor (S, C, *N); positions off the grid get zero maps.
    """
    C, *N = maps.shape
    nd = len(N)
    dev = maps.device
    u = reference_direction(maps)
    Nt = torch.tensor(N, device=dev)
    flat = maps.reshape(C, -1)
    strides = torch.tensor([math.prod(N[d + 1:]) for d in range(nd)], device=dev)
    out = torch.zeros(motion.shape[0], C, math.prod(N), dtype=maps.dtype, device=dev)
    if chunk is None:  # voxels per step: the corner vectors (2^nd, C, V) and their products ~8 MB each
        chunk = max(2048, (1 << 20) // (C << nd))
    coords = _voxel_coordinates(motion, tuple(N), voxel_size_mm, dev).reshape(motion.shape[0], -1, nd)
    voxels = torch.arange(coords.shape[1], device=dev) if where is None else torch.nonzero(where.reshape(-1))[:, 0]
    for s in range(motion.shape[0]):
        for v0 in range(0, len(voxels), chunk):
            sel = voxels[v0 : v0 + chunk]
            n = coords[s, sel]  # (V, nd)
            base = torch.floor(n)
            frac = (n - base).to(maps.real.dtype)
            base = base.long()
            corners = []
            for bits in range(1 << nd):
                off = torch.tensor([(bits >> d) & 1 for d in range(nd)], device=dev)
                idx = base + off
                w = torch.prod(torch.where(off.bool(), frac, 1 - frac), dim=1)
                ok = ((idx >= 0) & (idx < Nt)).all(1)
                lin = (idx.clamp_min(0) * strides).sum(1).clamp(max=flat.shape[1] - 1)
                vec = flat[:, lin] * ok.to(maps.real.dtype)  # (C, V)
                corners.append((w * ok.to(w.dtype), vec))
            wts = torch.stack([w for w, _ in corners])  # (2^nd, V)
            vecs = torch.stack([v for _, v in corners])  # (2^nd, C, V)
            ref = vecs[wts.argmax(0), :, torch.arange(vecs.shape[2], device=dev)].T  # (C, V)
            inner = (vecs * ref.conj()[None]).sum(1)  # (2^nd, V)
            align = torch.where(inner.abs() > 0, inner.conj() / inner.abs().clamp_min(1e-30), torch.ones_like(inner))
            out[s, :, sel] = (vecs * (wts * align)[:, None, :]).sum(0)
    out = out.reshape(motion.shape[0], C, *N)
    b = torch.einsum("c,sc...->s...", u.conj(), out)
    phase = torch.where(b.abs() > 0, b / b.abs().clamp_min(1e-30), torch.ones_like(b))
    return out * phase.conj()[:, None]
