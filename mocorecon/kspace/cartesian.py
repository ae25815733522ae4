"""Cartesian k-space coordinates from encoding indices (DESIGN section 3).

    k_ro = 2 pi (n  - center_sample) / FOV_enc,x
    k_e1 = 2 pi (e1 - center_e1)     / FOV_enc,y
    k_e2 = 2 pi (e2 - center_e2)     / FOV_enc,z

All in rad/mm, in the logical frame (read, phase, slice).
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

__all__ = ["cartesian_kspace"]


def cartesian_kspace(n_samples: int, center_sample: Any, e1: Any, e2: Any | None,
                     center_e1: float, center_e2: float, encoded_fov_mm: Any, *,
                     dtype: torch.dtype = torch.float64, device: torch.device | str | None = None
                     ) -> Tensor:
    """k-space positions of Cartesian readouts.

    Parameters
    ----------
    n_samples : int
        Samples per readout.
    center_sample : int or array-like (R,)
        Index of the k = 0 sample along the readout (asymmetric echo: not ``n_samples // 2``).
    e1, e2 : array-like (R,)
        Phase and partition encoding indices; ``e2=None`` for 2D (then ``k_e2 = 0``).
    center_e1, center_e2 : float
        Encoding centres (``encodingLimits`` centre).
    encoded_fov_mm : array-like (3,)
        encodedSpace field of view in mm (read, phase, slice).

    Returns
    -------
    Tensor, shape (R, n_samples, 3)
        Logical-frame k-vectors in rad/mm.
    """
    two_d = e2 is None
    e1 = torch.as_tensor(e1, dtype=dtype, device=device).reshape(-1)
    R = e1.shape[0]
    e2 = torch.zeros(R, dtype=dtype, device=device) if e2 is None else \
        torch.as_tensor(e2, dtype=dtype, device=device).reshape(-1)
    cs = torch.as_tensor(center_sample, dtype=dtype, device=device).reshape(-1).expand(R)
    fov = torch.as_tensor(encoded_fov_mm, dtype=dtype, device=device)
    n = torch.arange(n_samples, dtype=dtype, device=device)
    two_pi = 2 * torch.pi
    k_ro = two_pi * (n[None, :] - cs[:, None]) / fov[0]
    k_e1 = (two_pi * (e1 - center_e1) / fov[1])[:, None].expand(R, n_samples)
    k_e2 = (two_pi * (e2 - center_e2) / fov[2])[:, None].expand(R, n_samples)
    if two_d:
        k_e2 = torch.zeros_like(k_e2)
    return torch.stack([k_ro, k_e1, k_e2], dim=-1)
