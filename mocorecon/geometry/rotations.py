"""Batched, differentiable rotation conversions (pure functions).

All functions work on the last axes of torch tensors with any leading batch dimensions,
keep dtype and device, and are differentiable. Quaternions are ``(w, x, y, z)``, scalar first,
and rotate column vectors: ``R(q) @ v``. Angles are in radians.
"""

from __future__ import annotations

import torch
from torch import Tensor

from ..errors import InputError

__all__ = [
    "quaternion_to_matrix",
    "matrix_to_quaternion",
    "canonical_quaternion",
    "axis_angle_to_matrix",
    "euler_to_matrix",
    "rotation_angle",
    "matrix_to_euler_xyz",
]


def _check_last(x: Tensor, shape: tuple[int, ...], name: str) -> None:
    if tuple(x.shape[-len(shape) :]) != shape:
        raise InputError(f"{name}: expected shape (..., {', '.join(map(str, shape))}), "
                         f"got {tuple(x.shape)}")


def quaternion_to_matrix(q_wxyz: Tensor) -> Tensor:
    """Rotation matrices from quaternions.

    Parameters
    ----------
    q_wxyz : Tensor, shape (..., 4)
        Quaternions, scalar first. They are normalised here; a zero or non-finite quaternion
        is an error.

    Returns
    -------
    Tensor, shape (..., 3, 3)
        Rotation matrices acting on column vectors.
    """
    q_wxyz = torch.as_tensor(q_wxyz)
    _check_last(q_wxyz, (4,), "quaternion")
    if not torch.isfinite(q_wxyz).all():
        raise InputError("quaternion: contains a non-finite value")
    norm = torch.linalg.vector_norm(q_wxyz, dim=-1, keepdim=True)
    if (norm <= torch.finfo(q_wxyz.dtype).eps * 10).any():
        raise InputError("quaternion: has zero norm")
    w, x, y, z = (q_wxyz / norm).unbind(-1)
    row0 = torch.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1)
    row1 = torch.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1)
    row2 = torch.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1)
    return torch.stack([row0, row1, row2], dim=-2)


def canonical_quaternion(q_wxyz: Tensor) -> Tensor:
    """Flip quaternions to the canonical sign: ``w > 0``, ties broken by the first non-zero of
    ``x, y, z`` being positive. Shape (..., 4) in and out."""
    sign = torch.ones_like(q_wxyz[..., :1])
    # Walk from the last component to the first so that the first non-zero one decides.
    for i in (3, 2, 1, 0):
        c = q_wxyz[..., i : i + 1]
        sign = torch.where(c.abs() > 1e-12, torch.sign(c), sign)
    return q_wxyz * sign


def _sqrt_positive(x: Tensor) -> Tensor:
    """sqrt(max(x, 0)) with a zero (not infinite) gradient at x <= 0."""
    out = torch.zeros_like(x)
    pos = x > 0
    return torch.where(pos, torch.sqrt(torch.where(pos, x, torch.ones_like(x))), out)


def matrix_to_quaternion(R: Tensor) -> Tensor:
    """Quaternions (scalar first, canonical sign ``w >= 0``) from rotation matrices.

    Parameters
    ----------
    R : Tensor, shape (..., 3, 3)
        Proper rotation matrices.

    Returns
    -------
    Tensor, shape (..., 4)
        Unit quaternions ``(w, x, y, z)``, sign fixed by :func:`canonical_quaternion`.

    Notes
    -----
    Shepperd's method: of the four candidate formulas the best-conditioned one is chosen per
    matrix, so it is stable for all angles and safe to differentiate.
    """
    R = torch.as_tensor(R)
    _check_last(R, (3, 3), "rotation matrix")
    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    q_abs = _sqrt_positive(
        torch.stack(
            [
                1.0 + m00 + m11 + m22,
                1.0 + m00 - m11 - m22,
                1.0 - m00 + m11 - m22,
                1.0 - m00 - m11 + m22,
            ],
            dim=-1,
        )
    )
    # Each row is 2*q_abs[i] times the quaternion, computed from the i-th formula.
    candidates = torch.stack(
        [
            torch.stack([q_abs[..., 0] ** 2, m21 - m12, m02 - m20, m10 - m01], dim=-1),
            torch.stack([m21 - m12, q_abs[..., 1] ** 2, m10 + m01, m02 + m20], dim=-1),
            torch.stack([m02 - m20, m10 + m01, q_abs[..., 2] ** 2, m12 + m21], dim=-1),
            torch.stack([m10 - m01, m20 + m02, m21 + m12, q_abs[..., 3] ** 2], dim=-1),
        ],
        dim=-2,
    )
    floor = torch.tensor(0.1, dtype=q_abs.dtype, device=q_abs.device)
    candidates = candidates / (2.0 * torch.maximum(q_abs[..., None], floor))
    best = q_abs.argmax(dim=-1)
    idx = best[..., None, None].expand(*best.shape, 1, 4)
    q = torch.gather(candidates, -2, idx).squeeze(-2)
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    return canonical_quaternion(q)


def axis_angle_to_matrix(rotvec: Tensor) -> Tensor:
    """Rotation matrices from rotation vectors (axis times angle in radians), Rodrigues' formula.

    Parameters
    ----------
    rotvec : Tensor, shape (..., 3)
        Rotation vector: unit axis times angle (rad), right-hand rule.

    Returns
    -------
    Tensor, shape (..., 3, 3)
    """
    rotvec = torch.as_tensor(rotvec)
    _check_last(rotvec, (3,), "rotation vector")
    theta2 = (rotvec * rotvec).sum(-1)
    small = theta2 < 1e-12
    theta2_safe = torch.where(small, torch.ones_like(theta2), theta2)
    theta = torch.sqrt(theta2_safe)
    # a = sin(t)/t, b = (1 - cos t)/t^2 with Taylor series near zero.
    a = torch.where(small, 1 - theta2 / 6, torch.sin(theta) / theta)
    b = torch.where(small, 0.5 - theta2 / 24, (1 - torch.cos(theta)) / theta2_safe)
    x, y, z = rotvec.unbind(-1)
    zero = torch.zeros_like(x)
    K = torch.stack(
        [
            torch.stack([zero, -z, y], -1),
            torch.stack([z, zero, -x], -1),
            torch.stack([-y, x, zero], -1),
        ],
        dim=-2,
    )
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device).expand(K.shape)
    return eye + a[..., None, None] * K + b[..., None, None] * (K @ K)


def _elementary(axis: str, angle: Tensor) -> Tensor:
    c, s = torch.cos(angle), torch.sin(angle)
    one, zero = torch.ones_like(angle), torch.zeros_like(angle)
    if axis == "x":
        rows = [[one, zero, zero], [zero, c, -s], [zero, s, c]]
    elif axis == "y":
        rows = [[c, zero, s], [zero, one, zero], [-s, zero, c]]
    else:
        rows = [[c, -s, zero], [s, c, zero], [zero, zero, one]]
    return torch.stack([torch.stack(r, -1) for r in rows], dim=-2)


def euler_to_matrix(seq: str, angles: Tensor) -> Tensor:
    """Rotation matrices from Euler angles, with scipy's naming.

    Parameters
    ----------
    seq : str
        Three (or fewer) letters from ``xyz`` (extrinsic: rotations about the fixed axes, the
        first letter applied first) or from ``XYZ`` (intrinsic: about the moving axes). Mixing
        cases is an error. ``"xyz"`` gives ``Rz(c) @ Ry(b) @ Rx(a)``; ``"XYZ"`` gives
        ``Rx(a) @ Ry(b) @ Rz(c)``.
    angles : Tensor, shape (..., len(seq))
        Angles in radians.

    Returns
    -------
    Tensor, shape (..., 3, 3)
    """
    if not (1 <= len(seq) <= 3) or not (set(seq) <= set("xyz") or set(seq) <= set("XYZ")):
        raise InputError(f"euler sequence {seq!r}: use up to 3 letters, all from 'xyz' "
                         "(extrinsic) or all from 'XYZ' (intrinsic)")
    angles = torch.as_tensor(angles)
    if angles.ndim == 0:
        angles = angles[None]
    _check_last(angles, (len(seq),), f"euler angles for {seq!r}")
    mats = [_elementary(ax.lower(), angles[..., i]) for i, ax in enumerate(seq)]
    out = mats[0]
    for m in mats[1:]:
        out = m @ out if seq.islower() else out @ m
    return out


def rotation_angle(R: Tensor) -> Tensor:
    """Rotation angle in radians, in [0, pi], of rotation matrices (..., 3, 3) -> (...)."""
    q = matrix_to_quaternion(R)
    return 2 * torch.atan2(torch.linalg.vector_norm(q[..., 1:], dim=-1), q[..., 0].abs())


def matrix_to_euler_xyz(R: Tensor) -> Tensor:
    """Extrinsic x-y-z Euler angles (rad) of rotations, ``R = Rz(c) Ry(b) Rx(a)``.

    Used for human-readable motion plots and summaries. Shape (..., 3, 3) -> (..., 3).
    """
    b = torch.asin(torch.clamp(-R[..., 2, 0], -1.0, 1.0))
    a = torch.atan2(R[..., 2, 1], R[..., 2, 2])
    c = torch.atan2(R[..., 1, 0], R[..., 0, 0])
    return torch.stack([a, b, c], dim=-1)
