"""Motion states: readouts binned by pose (k-means on pose features).

A state's representative motion is always a pose that a readout actually has (the readout
nearest to the cluster centre), never a per-feature median or mean, which can be a pose no
readout has (a 50/50 split between the identity and (8 deg, 3, -2 mm) has the per-feature
median (0 deg, 0, -2 mm)).

Pose features: translation (mm) and ``radius_mm`` times the rotation vector, so that the
Euclidean distance between features approximates the largest displacement (mm) of a point
``radius_mm`` from the FOV centre.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ..geometry.rotations import matrix_to_quaternion

__all__ = ["MotionStates", "motion_states", "dominant_state", "medoid_readout", "pose_features"]


@dataclass
class MotionStates:
    """Readouts binned into motion states.

    Attributes
    ----------
    index : Tensor of int (R,)
        Motion state of every readout.
    motion : Tensor (S, nd+1, nd+1)
        Representative logical-frame motion of each state: the motion of readout
        ``representative[s]``.
    representative : Tensor of int (S,)
        Readout whose pose represents each state (nearest to the cluster centre).
    counts : Tensor of int (S,)
        Readouts per state.
    spread_mm : float
        Largest feature distance between a readout and its state's representative, mm.
    distance_mm : Tensor (R,)
        Feature distance of every readout from its state's representative, mm (its maximum is
        ``spread_mm``).
    """

    index: Tensor
    motion: Tensor
    representative: Tensor
    counts: Tensor
    spread_mm: float
    distance_mm: Tensor


def pose_features(B: Tensor, radius_mm: float) -> Tensor:
    """(R, nd+1, nd+1) -> (R, 6) in 3D or (R, 3) in 2D: translation (mm) and ``radius_mm``
    times the rotation vector (rad)."""
    nd = B.shape[-1] - 1
    if nd == 2:
        ang = torch.atan2(B[:, 1, 0], B[:, 0, 0])
        return torch.cat([B[:, :2, 2], radius_mm * ang[:, None]], dim=1)
    q = matrix_to_quaternion(B[:, :3, :3])
    vnorm = torch.linalg.vector_norm(q[:, 1:], dim=1, keepdim=True)
    angle = 2 * torch.atan2(vnorm, q[:, :1])
    rotvec = torch.where(vnorm > 1e-12, q[:, 1:] / vnorm.clamp_min(1e-12) * angle, 2 * q[:, 1:])
    return torch.cat([B[:, :3, 3], radius_mm * rotvec], dim=1)


def _farthest_point_centres(f: Tensor, k: int, min_neighbours: int, radius: float,
                            candidates: int = 256) -> Tensor:
    """``k`` initial centres (k, F): the point nearest to the median, then repeatedly the point
    farthest from the centres so far. With ``min_neighbours > 1``, only a point with at least
    that many points within ``radius`` qualifies (of the ``candidates`` farthest, the first
    that does; else the farthest): a readout acquired during a sudden move is far from every
    hold's pose but has few neighbours, and a centre there leaves two holds in one state."""
    med = f.median(dim=0).values
    centres = f[torch.cdist(f, med[None])[:, 0].argmin()][None]
    for _ in range(1, k):
        d = torch.cdist(f, centres).min(dim=1).values
        pick = int(d.argmax())
        if min_neighbours > 1:  # the farthest of the candidates with enough neighbours, if any
            cand = torch.argsort(d, descending=True)[:candidates]
            dense = (torch.cdist(f[cand], f) <= radius).sum(1) >= min_neighbours
            if bool(dense.any()):
                pick = int(cand[int(dense.to(torch.int8).argmax())])
        centres = torch.cat([centres, f[pick][None]], dim=0)
    return centres


def _lloyd(f: Tensor, centres: Tensor, iterations: int) -> tuple[Tensor, Tensor]:
    """Lloyd iterations with per-cluster medians from ``centres`` (k, F), then every centre
    snapped to its nearest member (a pose a readout has) and the points re-assigned. Returns the
    index per point (R,) and the representative point of each cluster (k,)."""
    k = centres.shape[0]
    for _ in range(iterations if k > 1 else 0):
        idx = torch.cdist(f, centres).argmin(dim=1)
        new = torch.stack([f[idx == j].median(dim=0).values if (idx == j).any() else centres[j]
                           for j in range(k)])
        if torch.equal(new, centres):
            break
        centres = new
    idx = torch.cdist(f, centres).argmin(dim=1)
    reps = []
    for j in range(k):
        members = torch.nonzero(idx == j)[:, 0]
        if members.numel() == 0:
            continue
        reps.append(members[torch.cdist(f[members], centres[j][None])[:, 0].argmin()])
    rep = torch.stack(reps)
    idx = torch.cdist(f, f[rep]).argmin(dim=1)
    return idx, rep


def _kmeans(f: Tensor, k: int, iterations: int, tolerance: float = 2.0) -> tuple[Tensor, Tensor]:
    """Deterministic k-medians on features (R, F), from two farthest-point initialisations
    (:func:`_farthest_point_centres`: any point, and only points with neighbours within
    ``tolerance``), keeping the one whose points lie nearest their representatives in sum.
    Measured on a sudden-move case (4 holds, 36 of 1024 readouts during the ramps): from any
    point, one centre fell on 3 ramp readouts and two holds 6 deg apart shared a state.
    Returns the index per point (R,) and the representative point of each cluster (k,)."""
    best: tuple[float, Tensor, Tensor] | None = None
    dense = max(5, (f.shape[0] + 20 * k - 1) // (20 * k))  # 5% of a state's share
    for min_neighbours in (1, dense):
        idx, rep = _lloyd(f, _farthest_point_centres(f, k, min_neighbours, tolerance), iterations)
        cost = float(torch.linalg.vector_norm(f - f[rep][idx], dim=1).sum())
        if best is None or cost < best[0] - 1e-9 * max(cost, 1.0):
            best = (cost, idx, rep)
    assert best is not None
    return best[1], best[2]


def motion_states(motion: Tensor, *, max_states: int = 4, tolerance_mm: float = 2.0,
                  radius_mm: float = 60.0, n_states: int | None = None,
                  iterations: int = 20) -> MotionStates:
    """Bin per-readout motion into at most ``max_states`` states.

    Parameters
    ----------
    motion : Tensor (R, nd+1, nd+1)
        Logical-frame rigid motion per readout.
    max_states : int
        Upper bound on the number of states.
    tolerance_mm : float
        Stop adding states once every readout lies within this displacement of its state's
        representative pose.
    radius_mm : float
        Lever arm converting rotation to displacement (about the object's radius).
    n_states : int, optional
        Force exactly this many states (``min(n_states, R)``; fewer if poses coincide).

    Returns
    -------
    MotionStates
    """
    f = pose_features(motion.to(torch.float64), radius_mm)
    R = f.shape[0]
    if R == 0 or max_states < 1:
        raise ValueError(f"motion_states: need max_states >= 1 and at least one readout, got {max_states}, {R}")
    ks = [min(n_states, R)] if n_states else list(range(1, min(max_states, R) + 1))
    best = None
    for k in ks:
        idx, rep = _kmeans(f, k, iterations, tolerance_mm)
        dist = torch.linalg.vector_norm(f - f[rep][idx], dim=1)
        best = (idx, rep, dist)
        if float(dist.max()) <= tolerance_mm:
            break
    assert best is not None
    idx, rep, dist = best
    used, idx = torch.unique(idx, return_inverse=True)
    rep = rep[used]
    counts = torch.bincount(idx, minlength=rep.numel())
    return MotionStates(index=idx, motion=motion[rep], representative=rep, counts=counts,
                        spread_mm=float(dist.max()), distance_mm=dist)


def medoid_readout(features: Tensor, iterations: int = 100) -> int:
    """The readout nearest to the geometric median of pose features (R, F).

    The geometric median (Weiszfeld's iteration) minimises the summed distance to all poses,
    so it sits in the largest cluster when one holds most readouts (inter-scan motion, a
    70/30 split), in one of two equal clusters, and at the centre of dispersed motion. The
    readout nearest to it approximates the medoid (a pose the readouts actually have) in
    O(R) instead of O(R^2)."""
    f = features.to(torch.float64)
    x = f.median(dim=0).values
    for _ in range(iterations):
        d = torch.linalg.vector_norm(f - x, dim=1).clamp_min(1e-9)
        w = 1.0 / d
        new = (w[:, None] * f).sum(0) / w.sum()
        if float(torch.linalg.vector_norm(new - x)) < 1e-6:
            x = new
            break
        x = new
    return int(torch.linalg.vector_norm(f - x, dim=1).argmin())


def dominant_state(motion: Tensor, *, radius_mm: float = 60.0) -> tuple[int, Tensor]:
    """The pose the readouts share most: the medoid readout (see :func:`medoid_readout`).

    Returns
    -------
    readout : int
        Index of that readout.
    motion : Tensor (nd+1, nd+1)
        Its motion.
    """
    r = medoid_readout(pose_features(motion.to(torch.float64), radius_mm))
    return r, motion[r]
