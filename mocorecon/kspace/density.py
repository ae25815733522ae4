"""Analytic density compensation of radial trajectories (kooshball, 2D radial, stack-of-stars).

A readout is a *spoke* when its nominal positions lie on a line through the k-space origin (in
the radial plane: the first two logical axes for stack-of-stars, whose third coordinate is
constant per readout). The weights have two factors:

- the radial ramp ``max(|k|, dk / 2)^(d-1)`` (``d`` = the dimensions the spokes span, ``dk``
  the median sample spacing along a spoke): for spokes spread evenly over directions, the
  sample density falls as ``|k|^-(d-1)``;
- the share of directions each spoke stands for (:func:`spoke_direction_weights`): the solid
  angle (3D) or angle (2D) of its direction's Voronoi cell on the unit sphere (circle), over
  the mean. Golden-angle spokes are near-uniform (factors near 1); motion-rotated spokes are
  not: they bunch up in some directions and leave gaps in others.

Both factors depend only on the positions actually sampled, after the motion's rotation. Unlike
weights fitted by a gridding kernel (Pipe-Menon), neither blurs the density across the edge of
the sampled sphere or the oversampled centre. Measured on the 40^3 golden-angle validation
kooshball (README, "Non-Cartesian data"): corrected vs motion-free NRMSE 0.061 with Pipe-Menon,
0.051 with the ramp alone, 0.048 with both factors.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

__all__ = ["radial_dimensions", "radial_ramp", "spoke_direction_weights", "spoke_spacing"]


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


def _cell_measures(points: np.ndarray) -> np.ndarray:
    """Voronoi cell measure of unit vectors ``points`` (M, 2 or 3) on the circle (angle, rad)
    or the sphere (solid angle, sr). Repeated directions share one cell equally. A set with too
    few distinct directions for cells (or, on the sphere, all in one plane) gets equal shares."""
    m, dims = points.shape
    total = 2 * math.pi if dims == 2 else 4 * math.pi
    uniq, inverse, counts = np.unique(np.round(points, 9), axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    u = uniq / np.linalg.norm(uniq, axis=1, keepdims=True)
    if len(u) < dims + 2:
        return np.full(m, total / m)
    if dims == 2:
        ang = np.arctan2(u[:, 1], u[:, 0])
        order = np.argsort(ang)
        a = ang[order]
        gaps = np.diff(np.concatenate([a, a[:1] + 2 * math.pi]))  # gap after each sorted direction
        cell = np.empty(len(u))
        cell[order] = 0.5 * (gaps + np.roll(gaps, 1))
    else:
        from scipy.spatial import SphericalVoronoi

        try:
            cell = SphericalVoronoi(u, radius=1.0, threshold=1e-6).calculate_areas()
        except (ValueError, RuntimeError):  # coplanar or degenerate directions: no cells
            return np.full(m, total / m)
    return cell[inverse] / counts[inverse]


def spoke_direction_weights(k: Tensor, valid: Tensor, dims: int, groups: Tensor | None = None) -> Tensor:
    """Relative direction share of every sample's spoke (R, S), float64, mean 1 per group.

    A spoke through the centre (samples on both sides) stands for the directions ``u`` and
    ``-u``, a centre-out spoke for ``u`` only; each sample takes the Voronoi cell of the
    direction it lies on, over the mean cell ``4 pi / M`` (``2 pi / M`` for 2D spokes; ``M``
    directions in the group). Samples at the origin take the mean of their spoke's cells.

    Parameters
    ----------
    k : Tensor (R, S, nd)
        Sample positions as sampled (rotated by the motion), any unit; the first ``dims``
        components are the radial ones.
    valid : Tensor of bool (R, S)
        Samples that exist; readouts without one get factor 1.
    dims : int
        2 or 3, from :func:`radial_dimensions`.
    groups : Tensor of long (R,), optional
        Readouts whose directions share one sphere or circle (stack-of-stars: one group per
        partition). Default: all readouts.
    """
    kr = torch.where(valid[..., None], k[..., :dims].to(torch.float64), torch.zeros((), dtype=torch.float64,
                                                                                    device=k.device))
    radius = kr.norm(dim=-1)  # (R, S)
    far = radius.argmax(dim=1)
    rows = torch.arange(k.shape[0], device=k.device)
    tip = kr[rows, far]  # (R, dims)
    reach = tip.norm(dim=-1)
    has = reach > 0
    u = tip / reach.clamp_min(1e-300)[:, None]
    along = (kr * u[:, None]).sum(-1)  # (R, S) signed position along the spoke
    back = torch.where(valid, -along, torch.zeros((), dtype=torch.float64, device=k.device)).amax(dim=1)
    both = has & (back > 0.25 * reach)  # samples on the far side too: a full spoke
    g = np.zeros(k.shape[0], dtype=np.int64) if groups is None else groups.cpu().numpy()
    u_np, has_np, both_np = u.cpu().numpy(), has.cpu().numpy(), both.cpu().numpy()
    plus = np.ones(k.shape[0])
    minus = np.ones(k.shape[0])
    for gid in np.unique(g[has_np]):
        members = np.nonzero((g == gid) & has_np)[0]
        twin = members[both_np[members]]
        pts = np.concatenate([u_np[members], -u_np[twin]])
        cell = _cell_measures(pts)
        cell = cell / cell.mean()
        plus[members] = cell[: len(members)]
        minus[members] = plus[members]  # centre-out spokes: their few negative samples share +u's cell
        minus[twin] = cell[len(members):]
    p = torch.as_tensor(plus, device=k.device)[:, None]
    q = torch.as_tensor(minus, device=k.device)[:, None]
    share = torch.where(along > 0, p, torch.where(along < 0, q, 0.5 * (p + q)))
    return torch.where(valid, share, torch.ones((), dtype=torch.float64, device=k.device))
