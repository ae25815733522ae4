"""The homogeneous transform type: one batched ``(..., 4, 4)`` tensor (paper Eqs. 1, 12).

Conventions (DESIGN section 1): points are column vectors, ``A @ r`` applies ``A``, and
``A @ B`` means "B first, then A". Lengths are in mm. A transform is named after the frames
it maps, to-from: ``patient_from_device``.

>>> import torch
>>> from mocorecon import Transform
>>> A = Transform.from_axis_angle(torch.tensor([0.0, 0.0, torch.pi / 2]), t=torch.tensor([1.0, 0, 0]))
>>> A.apply(torch.tensor([1.0, 0.0, 0.0])).round(decimals=6)
tensor([1., 1., 0.])
>>> (A.inverse() @ A).is_rigid().item()
True
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..errors import InputError
from .rotations import (
    axis_angle_to_matrix,
    euler_to_matrix,
    matrix_to_quaternion,
    quaternion_to_matrix,
)

__all__ = ["Transform"]


def _as_float_tensor(x: Any, like: Tensor | None = None) -> Tensor:
    t = torch.as_tensor(x)
    if like is not None:
        return t.to(dtype=like.dtype, device=like.device)
    if not torch.is_floating_point(t):
        t = t.to(torch.float64)
    return t


class Transform:
    """Immutable batch of homogeneous 4x4 transforms.

    Parameters
    ----------
    matrix : Tensor, shape (..., 4, 4)
        Float32 or float64, any device; gradients flow through. The last row must be
        ``[0, 0, 0, 1]``. The upper-left 3x3 block may be any invertible linear map
        (rigid: a rotation; affine: shear and scaling too, paper section "Affine motion").

    Notes
    -----
    Construct with :meth:`from_matrix` or the other ``from_*`` constructors; the constructor
    validates shape, finiteness and the last row.
    """

    __slots__ = ("_matrix",)

    def __init__(self, matrix: Tensor, *, _validate: bool = True) -> None:
        matrix = _as_float_tensor(matrix)
        if _validate:
            if matrix.ndim < 2 or tuple(matrix.shape[-2:]) != (4, 4):
                raise InputError(f"Transform: expected shape (..., 4, 4), got {tuple(matrix.shape)}")
            if not torch.is_floating_point(matrix) or torch.is_complex(matrix):
                raise InputError(f"Transform: expected a real floating dtype, got {matrix.dtype}")
            with torch.no_grad():
                if not torch.isfinite(matrix).all():
                    raise InputError("Transform: matrix contains a non-finite value")
                bottom = matrix[..., 3, :]
                expected = torch.tensor([0, 0, 0, 1], dtype=matrix.dtype, device=matrix.device)
                dev = (bottom - expected).abs()
                if dev.numel() and dev.max() > 1e-6:
                    raise InputError(
                        f"Transform: last row must be [0 0 0 1], deviates by {dev.max().item():.3g}"
                    )
        object.__setattr__(self, "_matrix", matrix)

    def __setattr__(self, name: str, value: Any) -> None:  # immutability
        raise AttributeError("Transform is immutable")

    # ----------------------------------------------------------------- constructors
    @classmethod
    def from_matrix(cls, matrix: Any) -> Transform:
        """Wrap a ``(..., 4, 4)`` matrix (tensor, array or nested list; float64 if not float)."""
        if isinstance(matrix, Transform):
            return matrix
        return cls(_as_float_tensor(matrix))

    @classmethod
    def from_rotation_translation(cls, R: Any, t: Any | None = None) -> Transform:
        """From a linear part ``R`` (..., 3, 3) and a translation ``t`` (..., 3) in mm.

        ``R`` may be any invertible 3x3 matrix (rotation for rigid motion, or affine).
        Leading dimensions broadcast.
        """
        R = _as_float_tensor(R)
        if R.ndim < 2 or tuple(R.shape[-2:]) != (3, 3):
            raise InputError(f"Transform: rotation must have shape (..., 3, 3), got {tuple(R.shape)}")
        if t is None:
            t = torch.zeros(R.shape[:-1], dtype=R.dtype, device=R.device)
        t = _as_float_tensor(t, like=R)
        if t.shape[-1:] != (3,):
            raise InputError(f"Transform: translation must have shape (..., 3), got {tuple(t.shape)}")
        batch = torch.broadcast_shapes(R.shape[:-2], t.shape[:-1])
        R = R.expand(*batch, 3, 3)
        t = t.expand(*batch, 3)
        top = torch.cat([R, t[..., None]], dim=-1)
        bottom = torch.zeros(*batch, 1, 4, dtype=R.dtype, device=R.device)
        bottom[..., 0, 3] = 1
        return cls(torch.cat([top, bottom], dim=-2))

    @classmethod
    def from_quaternion(cls, q_wxyz: Any, t: Any | None = None) -> Transform:
        """From unit quaternions ``(w, x, y, z)`` (..., 4), scalar first, and translations (mm).

        Non-unit quaternions are normalised; zero or non-finite ones are an error.
        """
        q = _as_float_tensor(q_wxyz)
        return cls.from_rotation_translation(quaternion_to_matrix(q), t)

    @classmethod
    def from_axis_angle(cls, axis: Any, angle: Any | None = None, t: Any | None = None) -> Transform:
        """From a rotation vector (..., 3) (axis times angle, rad), or from ``axis`` and ``angle``.

        With ``angle`` given, ``axis`` (..., 3) is normalised and ``angle`` (...) is in radians.
        """
        axis = _as_float_tensor(axis)
        if angle is not None:
            angle = _as_float_tensor(angle, like=axis)
            norm = torch.linalg.vector_norm(axis, dim=-1, keepdim=True)
            if (norm == 0).any():
                raise InputError("Transform.from_axis_angle: zero-length axis")
            axis = axis / norm * angle[..., None]
        return cls.from_rotation_translation(axis_angle_to_matrix(axis), t)

    @classmethod
    def from_euler(cls, seq: str, angles: Any, t: Any | None = None, *, degrees: bool = False) -> Transform:
        """From Euler angles with scipy's letters (lowercase extrinsic, uppercase intrinsic).

        ``angles`` (..., len(seq)) in radians, or degrees with ``degrees=True``.
        """
        angles = _as_float_tensor(angles)
        if degrees:
            angles = torch.deg2rad(angles)
        return cls.from_rotation_translation(euler_to_matrix(seq, angles), t)

    @classmethod
    def from_translation(cls, t: Any) -> Transform:
        """Pure translations ``t`` (..., 3) in mm."""
        t = _as_float_tensor(t)
        eye = torch.eye(3, dtype=t.dtype, device=t.device).expand(*t.shape[:-1], 3, 3)
        return cls.from_rotation_translation(eye, t)

    @classmethod
    def identity(
        cls,
        batch_shape: int | Sequence[int] = (),
        *,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ) -> Transform:
        """Identity transforms of the given batch shape."""
        if isinstance(batch_shape, int):
            batch_shape = (batch_shape,)
        eye = torch.eye(4, dtype=dtype, device=device)
        return cls(eye.expand(*batch_shape, 4, 4).clone(), _validate=False)

    # -------------------------------------------------------------------- accessors
    @property
    def matrix(self) -> Tensor:
        """The homogeneous matrices, shape (..., 4, 4)."""
        return self._matrix

    @property
    def rotation(self) -> Tensor:
        """The linear (rotation or affine) part, shape (..., 3, 3)."""
        return self._matrix[..., :3, :3]

    @property
    def translation(self) -> Tensor:
        """The translation, shape (..., 3), in mm."""
        return self._matrix[..., :3, 3]

    @property
    def batch_shape(self) -> torch.Size:
        return self._matrix.shape[:-2]

    @property
    def shape(self) -> torch.Size:
        return self._matrix.shape

    @property
    def dtype(self) -> torch.dtype:
        return self._matrix.dtype

    @property
    def device(self) -> torch.device:
        return self._matrix.device

    def __len__(self) -> int:
        if not self.batch_shape:
            raise TypeError("len() of an unbatched Transform")
        return self.batch_shape[0]

    def __getitem__(self, index: Any) -> Transform:
        if not isinstance(index, tuple):
            index = (index,)
        return Transform(self._matrix[(*index, slice(None), slice(None))], _validate=False)

    def to(self, *args: Any, **kwargs: Any) -> Transform:
        """Move or cast like :meth:`torch.Tensor.to`."""
        return Transform(self._matrix.to(*args, **kwargs), _validate=False)

    def detach(self) -> Transform:
        return Transform(self._matrix.detach(), _validate=False)

    def __array__(self, dtype: Any = None, copy: Any = None) -> np.ndarray:
        arr = self._matrix.detach().cpu().numpy()
        return arr.astype(dtype) if dtype is not None else arr

    def __repr__(self) -> str:
        return (f"Transform(batch_shape={tuple(self.batch_shape)}, dtype={self.dtype}, "
                f"device={self.device})")

    # --------------------------------------------------------------------- algebra
    def __matmul__(self, other: Transform) -> Transform:
        """Composition with broadcasting: ``(self @ other)`` applies ``other`` first."""
        if isinstance(other, Transform):
            return Transform(self._matrix @ other._matrix.to(self._matrix), _validate=False)
        return NotImplemented

    def is_rigid(self, tol: float = 1e-5) -> Tensor:
        """Whether the linear part is a proper rotation: ``R^T R = I`` and ``det R = +1``.

        Returns a bool tensor of the batch shape.
        """
        R = self.rotation
        eye = torch.eye(3, dtype=R.dtype, device=R.device)
        ortho = ((R.transpose(-1, -2) @ R) - eye).abs().amax(dim=(-1, -2)) <= tol
        return ortho & (torch.linalg.det(R) > 0)

    def inverse(self) -> Transform:
        """The inverse in closed form (paper section "Rigid body motion").

        Rigid: ``[[R^T, -R^T d], [0, 1]]``. Otherwise (affine): ``[[F^-1, -F^-1 d], [0, 1]]``
        with a 3x3 inverse. The choice is made once for the whole batch.
        """
        R, d = self.rotation, self.translation
        with torch.no_grad():
            rigid = bool(self.is_rigid(1e-6).all()) if R.numel() else True
        Rinv = R.transpose(-1, -2) if rigid else torch.linalg.inv(R)
        return Transform.from_rotation_translation(Rinv, -(Rinv @ d[..., None])[..., 0])

    def apply(self, points: Any) -> Tensor:
        """Apply to points (..., 3) in mm: ``R r + d``. Leading dimensions broadcast."""
        p = _as_float_tensor(points, like=self._matrix)
        if p.shape[-1:] != (3,):
            raise InputError(f"Transform.apply: points must have shape (..., 3), got {tuple(p.shape)}")
        return (self.rotation @ p[..., None])[..., 0] + self.translation

    def apply_direction(self, vectors: Any) -> Tensor:
        """Apply the linear part only to direction vectors (..., 3): ``R v``."""
        v = _as_float_tensor(vectors, like=self._matrix)
        if v.shape[-1:] != (3,):
            raise InputError(f"Transform.apply_direction: expected (..., 3), got {tuple(v.shape)}")
        return (self.rotation @ v[..., None])[..., 0]

    def transform_kspace(self, k4: Any) -> Tensor:
        """Augmented k-space transform ``A^T k4`` (paper Eq. 12).

        Parameters
        ----------
        k4 : Tensor, shape (..., 4) or (..., 3)
            Augmented k-space ``(k, phi0)`` with ``k`` in rad/mm and ``phi0`` in rad; a
            3-vector means ``phi0 = 0``. Leading dimensions broadcast with the batch.

        Returns
        -------
        Tensor, shape (..., 4)
            ``(R^T k, d.k + phi0)``: the rotated k-vector (rad/mm) and the sample's phase (rad),
            applied as ``exp(-i phi)`` (DESIGN section 3).
        """
        k4 = _as_float_tensor(k4, like=self._matrix)
        if k4.shape[-1] == 3:
            k4 = torch.cat([k4, torch.zeros_like(k4[..., :1])], dim=-1)
        if k4.shape[-1:] != (4,):
            raise InputError(f"Transform.transform_kspace: expected (..., 4), got {tuple(k4.shape)}")
        return (self._matrix.transpose(-1, -2) @ k4[..., None])[..., 0]

    def to_quaternion(self) -> Tensor:
        """Quaternions ``(w, x, y, z)`` (..., 4) of the rotation part, canonical sign ``w >= 0``.

        Only defined for rigid transforms.
        """
        with torch.no_grad():
            if not bool(self.is_rigid(1e-4).all()):
                raise InputError("Transform.to_quaternion: transform is not rigid")
        return matrix_to_quaternion(self.rotation)
