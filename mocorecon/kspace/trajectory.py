"""Non-Cartesian k-space positions from a stored ISMRMRD trajectory (DESIGN section 3).

ISMRMRD's ``traj`` (``trajectory_dimensions`` 2 or 3 per sample) is in cycles per encoded FOV:
``k = 2 pi traj / FOV_enc`` per axis (rad/mm), so Cartesian-equivalent samples have
``|traj| <= N/2``. Files normalised to ``[-0.5, 0.5]`` are multiplied by the encoded matrix
first (``trajectory_units``: ``auto`` | ``cycles_per_fov`` | ``normalized``; ``auto`` means
normalized when ``max |traj| <= 0.5``). Stack-of-stars: a 2D ``traj`` in-plane and the
Cartesian ``kspace_encode_step_2`` through-plane.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from ..errors import InputError
from ..options import TRAJECTORY_UNITS

__all__ = ["trajectory_kspace", "resolve_trajectory_units"]


def resolve_trajectory_units(traj: Tensor, units: str) -> str:
    """``auto`` -> ``normalized`` when ``max |traj| <= 0.5``, else ``cycles_per_fov``."""
    if units not in TRAJECTORY_UNITS:
        raise InputError(f"trajectory_units {units!r}: choose one of {', '.join(TRAJECTORY_UNITS)}")
    if units != "auto":
        return units
    peak = float(traj.abs().max()) if traj.numel() else 0.0
    return "normalized" if peak <= 0.5 else "cycles_per_fov"


def trajectory_kspace(traj: Any, encoded_matrix: Any, encoded_fov_mm: Any, *, units: str = "auto",
                      e2: Any | None = None, center_e2: float = 0.0, ndim: int = 3,
                      dtype: torch.dtype = torch.float64) -> tuple[Tensor, str]:
    """k-space positions (rad/mm, logical frame) of stored trajectory samples.

    Parameters
    ----------
    traj : array-like (R, S, D), D = 2 or 3
        Stored trajectory, file units.
    encoded_matrix, encoded_fov_mm : array-like (3,)
        encodedSpace matrix and field of view (mm).
    units : {"auto", "cycles_per_fov", "normalized"}
    e2 : array-like (R,), optional
        ``kspace_encode_step_2`` of each readout (stack-of-stars: D = 2 and a 3D encoding).
    center_e2 : float
        Its centre.
    ndim : int
        Dimension of the problem (2 for a 2D slice, 3 for a 3D volume).

    Returns
    -------
    k : Tensor (R, S, ndim), rad/mm
    units : str
        The units used (``auto`` resolved).
    """
    t = torch.as_tensor(traj, dtype=dtype)
    if t.ndim != 3 or t.shape[-1] not in (2, 3):
        raise InputError(f"trajectory: shape {tuple(t.shape)}, expected (readouts, samples, 2 or 3)")
    if not torch.isfinite(t).all():
        raise InputError("trajectory: non-finite values")
    used = resolve_trajectory_units(t, units)
    mat = torch.as_tensor(encoded_matrix, dtype=dtype)
    fov = torch.as_tensor(encoded_fov_mm, dtype=dtype)
    D = t.shape[-1]
    cycles = t * mat[:D] if used == "normalized" else t
    k = 2 * torch.pi * cycles / fov[:D]
    if ndim == 2:
        return k[..., :2], used
    if D == 3:
        return k, used
    if e2 is None:
        raise InputError("trajectory: a 3D problem with a 2D trajectory needs kspace_encode_step_2 (stack-of-stars)")
    e2t = torch.as_tensor(e2, dtype=dtype).reshape(-1)
    kz = (2 * torch.pi * (e2t - center_e2) / fov[2])[:, None].expand(t.shape[0], t.shape[1])
    return torch.cat([k, kz[..., None]], dim=-1), used
