"""Augmented k-space per shot (paper Eqs. 9-13; DESIGN section 3).

Each readout ``r`` has a logical-frame motion ``B_r = [[R, d], [0, 1]]``. Its samples
``k4 = (k, phi0)`` become ``B_r^T k4 = (R^T k, d.k + phi0)``: the rotated position at which
the reference-pose object is sampled, and the phase applied as ``exp(-i phi)``. One batched
call covers all readouts.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from ..errors import InputError
from ..geometry.transforms import Transform

__all__ = ["augment_kspace", "grid_box_mask", "to_rad_per_voxel", "AugmentedKspace"]

# Relative slack on the |k dv| <= pi box so that samples exactly on its edge, computed with
# rounding, stay inside.
_BOX_SLACK = 1e-6


@dataclass
class AugmentedKspace:
    """Rotated sample positions and phases of all readouts.

    Attributes
    ----------
    k_rotated : Tensor (R, S, ndim)
        ``R^T k`` in rad/mm (logical frame of the reference pose).
    phi : Tensor (R, S)
        Phase in rad (``d.k + phi0``), applied as ``exp(-i phi)``.
    """

    k_rotated: Tensor
    phi: Tensor


def augment_kspace(k: Tensor, motion: Transform | Tensor | None, phi0: Tensor | None = None
                   ) -> AugmentedKspace:
    """Transform the samples of each readout with its motion, ``k4' = B^T k4``.

    Parameters
    ----------
    k : Tensor, shape (R, S, ndim)
        Nominal k-vectors in rad/mm, logical frame; ndim is 2 or 3.
    motion : Transform or Tensor, shape (R, ndim+1, ndim+1), or None
        Logical-frame motion ``B`` per readout (a 2D problem takes 3x3 in-plane matrices).
        Leading dimensions broadcast (one matrix for all readouts is fine).
    phi0 : Tensor, shape (R, S), optional
        Initial phases (default zero).

    Returns
    -------
    AugmentedKspace
    """
    nd = k.shape[-1]
    if phi0 is None:
        phi0 = torch.zeros(k.shape[:-1], dtype=k.dtype, device=k.device)
    if motion is None:
        return AugmentedKspace(k, phi0)
    B: Any = motion.matrix if isinstance(motion, Transform) else torch.as_tensor(motion)
    B = B.to(dtype=k.dtype, device=k.device)
    if B.shape[-2:] != (nd + 1, nd + 1):
        raise InputError(f"augment_kspace: motion must have shape (..., {nd + 1}, {nd + 1}) for {nd}D k-space, "
                         f"got {tuple(B.shape)}")
    while B.ndim < 3:
        B = B[None]
    k4 = torch.cat([k, phi0[..., None]], dim=-1)  # (R, S, nd+1)
    out = torch.einsum("rji,rsj->rsi", B, k4)  # B^T k4 for every sample of readout r
    return AugmentedKspace(out[..., :nd], out[..., nd])


def to_rad_per_voxel(k_rad_per_mm: Tensor, voxel_size_mm: Any) -> Tensor:
    """k (..., ndim) in rad/mm to rad/voxel: ``k * dv``."""
    dv = torch.as_tensor(voxel_size_mm, dtype=k_rad_per_mm.dtype, device=k_rad_per_mm.device)
    return k_rad_per_mm * dv


def grid_box_mask(k_rad_per_mm: Tensor, voxel_size_mm: Any) -> Tensor:
    """Samples inside the grid's k-space box, ``|k dv| <= pi`` on every axis (-pi is inside).

    Shape (..., ndim) -> bool (...).
    """
    omega = to_rad_per_voxel(k_rad_per_mm, voxel_size_mm)
    return (omega.abs() <= torch.pi * (1 + _BOX_SLACK)).all(dim=-1)
