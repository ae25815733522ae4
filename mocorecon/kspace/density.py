"""Analytic density compensation of radial trajectories (kooshball, 2D radial, stack-of-stars).

A readout is a *spoke* when its nominal positions lie on a line through the k-space origin (in
the radial plane: the first two logical axes for stack-of-stars, whose third coordinate is
constant per readout). For spokes spread evenly over directions, the sample density falls as
``|k|^-(d-1)`` (``d`` = the dimensions the spokes span), so the weights are the ramp
``max(|k|, dk / 2)^(d-1)``, ``dk`` the median sample spacing along a spoke.

Unlike weights fitted to the sampled positions (Pipe-Menon), the ramp depends only on ``|k|``,
which a rotation keeps: motion-corrected (rotated) spokes get the same weights as motion-free
ones, and a local gap left by the rotated spokes is not amplified by larger weights at its
edge. Measured on the 40^3 golden-angle validation kooshball (README, "Non-Cartesian data").
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["radial_dimensions", "radial_ramp", "spoke_spacing"]


def _spokes(k: Tensor, tol: float) -> bool:
    """Whether every readout of ``k`` (R, S, d) lies on a line through the origin."""
    if k.shape[1] < 2:
        return False
    far = k.norm(dim=-1).argmax(dim=1)  # (R,) the sample farthest from the origin fixes the direction
    d = k[torch.arange(k.shape[0]), far]  # (R, d)
    n = d.norm(dim=-1, keepdim=True)
    if bool((n[:, 0] == 0).any()):
        return False
    u = d / n
    off = k - (k * u[:, None]).sum(-1, keepdim=True) * u[:, None]  # (R, S, d) distance from the line
    scale = float(k.norm(dim=-1).max())
    return bool(off.norm(dim=-1).max() <= tol * scale)


def radial_dimensions(k_nominal: Tensor, *, tol: float = 1e-3) -> int:
    """How many leading logical axes the spokes of a radial trajectory span: ``nd`` (3D
    kooshball, 2D radial), 2 (stack-of-stars: spokes in the read/phase plane, the third
    coordinate constant per readout), or 0 (not radial: spiral, Cartesian, other).

    ``k_nominal`` (R, S, nd): nominal (not motion-rotated) positions, any unit."""
    k = k_nominal.to(torch.float64)
    nd = k.shape[-1]
    if _spokes(k, tol):
        return nd
    if nd == 3:
        flat_z = (k[..., 2] - k[..., 2:3].mean(1, keepdim=True)[..., 0]).abs().max()
        if float(flat_z) <= tol * float(k.norm(dim=-1).max()) and _spokes(k[..., :2], tol):
            return 2
    return 0


def radial_ramp(omega: Tensor, dims: int, spacing: float) -> Tensor:
    """Ramp weights ``max(|k_r|, spacing / 2)^(dims-1)`` (K,), mean 1.

    ``omega`` (nd, K): sample positions (rotated or not; any unit, the same as ``spacing``);
    ``k_r`` their first ``dims`` components; ``spacing``: sample spacing along a spoke."""
    r = omega[:dims].to(torch.float64).norm(dim=0).clamp_min(spacing / 2)
    w = r ** (dims - 1)
    return w / w.mean()


def spoke_spacing(k_nominal: Tensor, dims: int) -> float:
    """Median spacing of consecutive samples along the spokes (the unit of ``k_nominal``)."""
    k = k_nominal[..., :dims].to(torch.float64)
    step = (k[:, 1:] - k[:, :-1]).norm(dim=-1)
    step = step[step > 0]
    return float(step.median()) if step.numel() else 0.0
