"""Walsh's adaptive coil maps (Walsh, Gmitro & Marcellin 2000, as refined by Inati).

The map at each voxel is the dominant eigenvector of the locally averaged coil covariance of
low-resolution coil images. The covariance is averaged and the eigenvectors computed on a
grid subsampled by ``stride``; the maps are then interpolated back. Scale-safe: the images
are divided by their largest magnitude first, so the covariance is O(1) in float32.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from .resample import box_average, dilate, normalize_maps

__all__ = ["walsh_maps", "object_mask"]


def object_mask(coil_images: Tensor, *, threshold: float = 0.05, dilate_voxels: int = 4) -> Tensor:
    """A generous support mask from coil images (C, *N): smoothed root-sum-of-squares above
    ``threshold`` times its maximum, dilated by ``dilate_voxels``. Returns bool (*N)."""
    peak = coil_images.abs().max()
    imgs = coil_images / torch.where(peak > 0, peak, torch.ones_like(peak))
    sos = torch.sqrt((imgs.abs() ** 2).sum(0))
    sos = box_average(sos[None].float(), 5, 1)[0]
    mask = sos > threshold * sos.max()
    return dilate(mask, dilate_voxels)


def walsh_maps(coil_images: Tensor, *, kernel_size: int | None = None, stride: int | None = None,
               power_iterations: int = 20, mask: Tensor | None = None) -> Tensor:
    """Coil maps by Walsh's adaptive method.

    Parameters
    ----------
    coil_images : Tensor, shape (C, *N), complex
        Low-resolution coil images on the reconstruction grid (2D or 3D), any scale.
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
        Maps with ``sum_c |C_c|^2 = 1`` inside the mask, phase relative to a virtual body coil.
    """
    C, *N = coil_images.shape
    cdtype = coil_images.dtype
    peak = coil_images.abs().max()
    imgs = coil_images / torch.where(peak > 0, peak, torch.ones_like(peak))
    # Local covariance R_ij = <I_i conj(I_j)>, averaged by a box and subsampled; one row i
    # at a time, so the full-resolution products (C, *N) are never held for all C^2 pairs.
    if kernel_size is None:
        kernel_size = max(3, int(round(max(N) / 10)) // 2 * 2 + 1)
    if stride is None:
        stride = max(1, max(N) // 32) if max(N) >= 48 else 1
    rows = []
    for i in range(C):
        prod = imgs[i : i + 1] * imgs.conj()  # (C, *N)
        flat = torch.view_as_real(prod).movedim(-1, 1).reshape(C * 2, *N)
        rows.append(box_average(flat.float(), kernel_size | 1, stride))  # (2C, *Nc)
        del prod, flat
    pooled = torch.stack(rows)  # (C, 2C, *Nc)
    del rows
    Nc = pooled.shape[2:]
    pooled = pooled.reshape(C * C, 2, *Nc).movedim(1, -1).contiguous()
    Rc = torch.view_as_complex(pooled).reshape(C, C, -1).permute(2, 0, 1).contiguous()  # (V, C, C)
    del pooled
    scale = torch.diagonal(Rc, dim1=-2, dim2=-1).real.sum(-1, keepdim=True).clamp_min(1e-30)
    Rc = Rc / scale[..., None]  # trace 1 per voxel: the power iteration cannot overflow
    v = torch.full((Rc.shape[0], C), C**-0.5, dtype=Rc.dtype, device=Rc.device)
    step = max(1024, (1 << 22) // (C * C))  # voxels per chunk: temporaries of ~32 MB
    for v0 in range(0, Rc.shape[0], step):
        R, u = Rc[v0 : v0 + step], v[v0 : v0 + step]
        for _ in range(power_iterations):
            u = (R * u[:, None, :]).sum(-1)  # batched 'vij,vj->vi' without tiny-matrix bmm
            u = u / torch.linalg.vector_norm(u, dim=-1, keepdim=True).clamp_min(1e-30)
        v[v0 : v0 + step] = u
    # Phase relative to a virtual body coil (the first principal component of the images):
    # smooth everywhere, unlike one physical coil's phase, which is singular where that coil
    # sees nothing (and then breaks interpolation and resampling of the maps).
    flat_imgs = imgs.reshape(C, -1)
    _, U = torch.linalg.eigh((flat_imgs @ flat_imgs.conj().T).to(torch.complex128))
    u = U[:, -1].to(v.dtype)
    ref = (v * u.conj()[None, :]).sum(-1)
    phase = torch.where(ref.abs() > 0, ref / ref.abs().clamp_min(1e-30), torch.ones_like(ref))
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
