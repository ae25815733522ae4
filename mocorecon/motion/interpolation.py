"""Pose interpolation at readout times (DESIGN section 2).

Rotations are interpolated with SLERP along the shorter arc (logs may flip a quaternion's
sign between samples), translations linearly. Times are float64 seconds.
"""

from __future__ import annotations

from typing import Any, Literal

import torch
from torch import Tensor

from ..errors import InputError
from ..geometry.rotations import matrix_to_quaternion, quaternion_to_matrix
from ..geometry.transforms import Transform

__all__ = ["interpolate_poses", "slerp", "PoseLog"]


def slerp(q0: Tensor, q1: Tensor, w: Tensor) -> Tensor:
    """Spherical linear interpolation of unit quaternions along the shorter arc.

    Parameters
    ----------
    q0, q1 : Tensor, shape (..., 4)
        Unit quaternions, scalar first. ``q1`` is flipped where ``q0 . q1 < 0``.
    w : Tensor, shape (...)
        Interpolation weight in [0, 1]; 0 gives ``q0``.

    Returns
    -------
    Tensor, shape (..., 4)
        Unit quaternions. Nearly equal inputs fall back to normalised linear interpolation.
    """
    dot = (q0 * q1).sum(-1, keepdim=True)
    q1 = torch.where(dot < 0, -q1, q1)
    dot = dot.abs().clamp(max=1.0)
    w = w[..., None].to(q0.dtype)
    theta = torch.acos(dot)
    sin_theta = torch.sin(theta)
    near = sin_theta < 1e-6
    safe = torch.where(near, torch.ones_like(sin_theta), sin_theta)
    a = torch.where(near, 1 - w, torch.sin((1 - w) * theta) / safe)
    b = torch.where(near, w, torch.sin(w * theta) / safe)
    q = a * q0 + b * q1
    return q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)


class PoseLog:
    """A tracking log prepared once for many interpolations (quaternions and translations
    precomputed; times and poses checked as in :func:`interpolate_poses`), for callers that
    query the same log over and over, such as the calibration refinement's clock.

    Parameters
    ----------
    times : Tensor, shape (N,)
        float64 seconds, strictly increasing.
    poses : Tensor, shape (N, 4, 4)
        Rigid poses at ``times`` in any one frame, translations in mm (the refinement's: the
        tracking log's marker -> device poses); the poses returned are in that frame.
    """

    def __init__(self, times: Any, poses: Tensor, *, _validated: bool = False) -> None:
        if not _validated:
            interpolate_poses(times, poses, torch.as_tensor(times, dtype=torch.float64)[:1])  # the checks
        self.times = torch.as_tensor(times, dtype=torch.float64, device=poses.device).contiguous()
        self.poses = poses
        self.q = matrix_to_quaternion(poses[:, :3, :3])
        self.d = poses[:, :3, 3]

    def at(self, query_times: Tensor) -> Tensor:
        """Poses (M, 4, 4) at ``query_times`` (M,) float64 s, clamped to the end poses outside
        the log (differentiable in the query times and the poses)."""
        t = self.times
        tq = query_times.reshape(-1).clamp(t[0], t[-1])
        if t.numel() == 1:
            return self.poses.expand(tq.numel(), 4, 4).clone()
        idx = torch.searchsorted(t, tq.detach(), right=True).clamp(1, t.numel() - 1)
        t0, t1 = t[idx - 1], t[idx]
        w = ((tq - t0) / (t1 - t0)).to(self.poses.dtype)
        q_i = slerp(self.q[idx - 1], self.q[idx], w)
        d_i = self.d[idx - 1] + w[:, None] * (self.d[idx] - self.d[idx - 1])
        return Transform.from_rotation_translation(quaternion_to_matrix(q_i), d_i).matrix


def interpolate_poses(
    times: Any,
    poses: Transform | Tensor,
    query_times: Any,
    out_of_range: Literal["error", "clamp"] = "error",
) -> Transform | Tensor:
    """Rigid poses interpolated at query times.

    Parameters
    ----------
    times : array-like, shape (N,)
        Sample times, float64 seconds, strictly increasing.
    poses : Transform or Tensor, shape (N, 4, 4)
        Rigid poses at ``times``.
    query_times : array-like, shape (M,)
        Times to interpolate at, float64 seconds, in the same clock as ``times``.
    out_of_range : {"error", "clamp"}
        A query outside ``[times[0], times[-1]]`` is an error naming the span and the time,
        or takes the nearest end pose with ``"clamp"``.

    Returns
    -------
    Transform or Tensor, shape (M, 4, 4)
        Same type as ``poses``, dtype of ``poses``.
    """
    if out_of_range not in ("error", "clamp"):
        raise InputError(f"interpolate_poses: out_of_range must be 'error' or 'clamp', "
                         f"got {out_of_range!r}")
    P = poses if isinstance(poses, Transform) else Transform.from_matrix(poses)
    t = torch.as_tensor(times, dtype=torch.float64, device=P.device).contiguous()
    tq = torch.as_tensor(query_times, dtype=torch.float64, device=P.device).contiguous()
    scalar_query = tq.ndim == 0
    tq = tq.reshape(-1)
    if t.ndim != 1 or P.matrix.ndim != 3 or P.matrix.shape[0] != t.shape[0]:
        raise InputError(f"interpolate_poses: need times (N,) and poses (N, 4, 4); got "
                         f"{tuple(t.shape)} and {tuple(P.shape)}")
    if t.numel() == 0:
        raise InputError("interpolate_poses: no poses given")
    if not torch.isfinite(t).all() or not torch.isfinite(tq).all():
        raise InputError("interpolate_poses: times contain a non-finite value")
    steps = t[1:] - t[:-1]
    if (steps <= 0).any():
        i = int(torch.nonzero(steps <= 0)[0]) + 1
        kind = "duplicate" if steps[i - 1] == 0 else "unsorted"
        raise InputError(f"interpolate_poses: {kind} times at sample {i} "
                         f"({t[i - 1].item():.6f} s then {t[i].item():.6f} s)")
    if not bool(P.is_rigid(1e-4).all()):
        raise InputError("interpolate_poses: poses must be rigid (rotation + translation)")
    lo, hi = t[0], t[-1]
    outside = (tq < lo) | (tq > hi)
    if outside.any() and out_of_range == "error":
        bad = tq[outside]
        raise InputError(
            f"interpolate_poses: {int(outside.sum())} query time(s) outside the log span "
            f"[{lo.item():.6f}, {hi.item():.6f}] s (first: {bad[0].item():.6f} s); "
            "use clamping to extrapolate with the end poses"
        )
    out = PoseLog(t, P.matrix, _validated=True).at(tq)
    if scalar_query:
        out = out[0]
    return Transform(out, _validate=False) if isinstance(poses, Transform) else out
