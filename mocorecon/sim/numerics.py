"""The simulator's own physics in numpy: rotations, poses, interpolation, k-space, affine.

Nothing here imports the engine (``geometry``, ``motion``, ``kspace``, ``operators``,
``coils``): a check that shares code with what it checks cannot catch that code's mistakes.
The formulas follow DESIGN.md directly:

- column vectors, ``A @ B`` = B first; rigid 4x4 matrices ``[[R, t], [0, 1]]``;
- quaternions ``(w, x, y, z)``, scalar first, ``R(q) v``;
- SLERP on the shorter arc, linear translation;
- slice matrix ``S0 = [[M^T, -M^T p], [0, 1]]``, ``M = [read | phase | slice]``;
- Cartesian ``k = 2 pi (index - centre) / FOV_enc`` (rad/mm);
- affine ``affine_lps[:3,:3] = M diag(dv)``, ``affine_lps[:3,3] = p - M (dv * (N//2))``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = [
    "rotation_about", "rotation_from_rotvec", "rigid", "inv_rigid", "about", "quat_to_matrix",
    "matrix_to_quat", "rotation_angle_deg", "slerp_poses", "slice_matrix", "cartesian_k", "affine_lps",
    "unit",
]


def unit(v: Sequence[float] | np.ndarray) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    return a / np.linalg.norm(a)


def rotation_about(axis: Sequence[float] | np.ndarray, angle_rad: Any) -> np.ndarray:
    """Right-handed rotations about a fixed axis (Rodrigues), shape ``angle.shape + (3, 3)``."""
    n = unit(axis)
    a = np.asarray(angle_rad, dtype=np.float64)[..., None, None]
    K = np.array([[0.0, -n[2], n[1]], [n[2], 0.0, -n[0]], [-n[1], n[0], 0.0]])
    return np.eye(3) + np.sin(a) * K + (1.0 - np.cos(a)) * (K @ K)


def rotation_from_rotvec(rotvec: np.ndarray) -> np.ndarray:
    """Rotations (..., 3, 3) from rotation vectors (..., 3) (axis times angle, rad)."""
    theta = np.linalg.norm(rotvec, axis=-1)[..., None, None]
    safe = np.where(theta > 0, theta, 1.0)
    k = rotvec / safe[..., 0]
    zero = np.zeros(rotvec.shape[:-1])
    K = np.stack([np.stack([zero, -k[..., 2], k[..., 1]], -1),
                  np.stack([k[..., 2], zero, -k[..., 0]], -1),
                  np.stack([-k[..., 1], k[..., 0], zero], -1)], -2)
    return np.eye(3) + np.sin(theta) * K + (1.0 - np.cos(theta)) * (K @ K)


def rigid(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Homogeneous matrices (..., 4, 4) from rotations (..., 3, 3) and translations (..., 3)."""
    R, t = np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64)
    batch = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    out = np.zeros((*batch, 4, 4))
    out[..., :3, :3] = R
    out[..., :3, 3] = t
    out[..., 3, 3] = 1.0
    return out


def about(R: np.ndarray, pivot: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``r -> R (r - pivot) + pivot + t``: rotation about ``pivot``, then a translation ``t``."""
    return rigid(R, pivot - np.einsum("...ij,j->...i", R, pivot) + t)


def inv_rigid(T: np.ndarray) -> np.ndarray:
    R = np.swapaxes(T[..., :3, :3], -1, -2)
    return rigid(R, -np.einsum("...ij,...j->...i", R, T[..., :3, 3])) + 0.0  # no -0.0


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) from quaternions (..., 4), scalar first (normalised)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4), scalar first, ``w >= 0``, from rotations (..., 3, 3) (Shepperd)."""
    R = np.asarray(R, dtype=np.float64)
    m = R.reshape(-1, 3, 3)
    out = np.empty((m.shape[0], 4))
    tr = np.trace(m, axis1=1, axis2=2)
    for i, (M, t) in enumerate(zip(m, tr)):
        cands = [t, M[0, 0], M[1, 1], M[2, 2]]
        j = int(np.argmax(cands))
        if j == 0:
            s = 2.0 * math.sqrt(max(1.0 + t, 0.0))
            q = [0.25 * s, (M[2, 1] - M[1, 2]) / s, (M[0, 2] - M[2, 0]) / s, (M[1, 0] - M[0, 1]) / s]
        elif j == 1:
            s = 2.0 * math.sqrt(max(1.0 + M[0, 0] - M[1, 1] - M[2, 2], 0.0))
            q = [(M[2, 1] - M[1, 2]) / s, 0.25 * s, (M[0, 1] + M[1, 0]) / s, (M[0, 2] + M[2, 0]) / s]
        elif j == 2:
            s = 2.0 * math.sqrt(max(1.0 + M[1, 1] - M[0, 0] - M[2, 2], 0.0))
            q = [(M[0, 2] - M[2, 0]) / s, (M[0, 1] + M[1, 0]) / s, 0.25 * s, (M[1, 2] + M[2, 1]) / s]
        else:
            s = 2.0 * math.sqrt(max(1.0 + M[2, 2] - M[0, 0] - M[1, 1], 0.0))
            q = [(M[1, 0] - M[0, 1]) / s, (M[0, 2] + M[2, 0]) / s, (M[1, 2] + M[2, 1]) / s, 0.25 * s]
        q = np.asarray(q)
        out[i] = q / np.linalg.norm(q) * (1.0 if q[0] >= 0 else -1.0)
    return out.reshape(*R.shape[:-2], 4)


def rotation_angle_deg(R: np.ndarray) -> np.ndarray:
    """Rotation angle (degrees) of rotations (..., 3, 3)."""
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def slerp_poses(times: np.ndarray, q_wxyz: np.ndarray, t_mm: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Poses (Q, 4, 4) at ``query`` times: SLERP of the quaternions on the shorter arc and
    linear translation between the bracketing samples (times strictly increasing)."""
    times = np.asarray(times, dtype=np.float64)
    query = np.asarray(query, dtype=np.float64)
    i = np.clip(np.searchsorted(times, query, side="right") - 1, 0, times.size - 2)
    f = np.clip((query - times[i]) / (times[i + 1] - times[i]), 0.0, 1.0)
    q0 = q_wxyz[i] / np.linalg.norm(q_wxyz[i], axis=1, keepdims=True)
    q1 = q_wxyz[i + 1] / np.linalg.norm(q_wxyz[i + 1], axis=1, keepdims=True)
    dot = np.sum(q0 * q1, axis=1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    small = theta < 1e-8
    sin = np.where(small, 1.0, np.sin(theta))
    w0 = np.where(small, 1.0 - f, np.sin((1.0 - f) * theta) / sin)
    w1 = np.where(small, f, np.sin(f * theta) / sin)
    q = w0[:, None] * q0 + w1[:, None] * q1
    t = (1.0 - f)[:, None] * t_mm[i] + f[:, None] * t_mm[i + 1]
    return rigid(quat_to_matrix(q), t)


def slice_matrix(read: np.ndarray, phase: np.ndarray, slc: np.ndarray, position: np.ndarray) -> np.ndarray:
    """``S0 = logical_from_patient = [[M^T, -M^T p], [0, 1]]`` (4, 4)."""
    M = np.stack([read, phase, slc], axis=1).astype(np.float64)
    out = np.eye(4)
    out[:3, :3] = M.T
    out[:3, 3] = -M.T @ np.asarray(position, dtype=np.float64)
    return out


def cartesian_k(index: np.ndarray, centre: float, fov_mm: float) -> np.ndarray:
    """``k = 2 pi (index - centre) / FOV`` in rad/mm."""
    return 2.0 * np.pi * (np.asarray(index, dtype=np.float64) - centre) / float(fov_mm)


def affine_lps(read: np.ndarray, phase: np.ndarray, slc: np.ndarray, position: np.ndarray,
               voxel_mm: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """Voxel index -> patient LPS mm (4, 4), fftshift convention (index ``N//2`` at ``p``)."""
    M = np.stack([read, phase, slc], axis=1).astype(np.float64)
    dv = np.asarray(voxel_mm, dtype=np.float64)
    N = np.asarray(matrix, dtype=np.int64)
    out = np.eye(4)
    out[:3, :3] = M @ np.diag(dv)
    out[:3, 3] = np.asarray(position, dtype=np.float64) - M @ (dv * (N // 2))
    return out
