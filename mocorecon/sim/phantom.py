"""Analytic phantoms: closed-form k-space of ellipses and ellipsoids, with motion and coils.

These phantoms give test data without the inverse crime: the k-space signal is evaluated from
the continuous Fourier transform of the object, never from an FFT or NUFFT of a rasterised image.

Conventions (DESIGN sections 3 and 4)
-------------------------------------
- Points ``u`` are logical coordinates (read, phase[, slice]) in mm, with the origin at the FOV
  centre. k-space ``k`` is in rad/mm.
- Signal: ``s(k) = integral C(u) m(u) exp(-i k.u) du`` (ISMRMRD sign).
- Motion is a homogeneous matrix ``B = [[F, d], [0, 1]]`` in the logical frame, of shape
  ``(..., ndim + 1, ndim + 1)``: a point at ``u0`` at the reference time is at ``B u0`` at the
  readout, so ``m_t(u) = m_0(B^-1 u)`` and, exactly for any affine ``F``,
  ``S_t(k) = |det F| exp(-i d.k) S_0(F^T k)``. A rigid ``B`` has ``|det F| = 1``.
- Overlapping ellipses/ellipsoids add their intensities (Shepp-Logan convention).
- Image grid: voxel index ``i`` sits at ``(i - N // 2) * dv`` mm on every axis.
- All numerics are float64 / complex128 and pure torch (device-agnostic, differentiable with
  respect to ``k`` and the motion matrices).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import partial
from typing import Any, ClassVar, Literal

import numpy as np
import torch

__all__ = [
    "CoilBasis",
    "Ellipse",
    "Ellipsoid",
    "analytic_kspace",
    "bessel_j1",
    "ellipse_kspace",
    "ellipsoid_kspace",
    "image_grid_coordinates",
    "kspace_with_coils",
    "phantom_with_features",
    "rasterize",
    "shepp_logan_2d",
    "shepp_logan_3d",
    "unit_ball_ft",
    "unit_disc_ft",
]

_F64 = torch.float64
_C128 = torch.complex128


# --------------------------------------------------------------------------------------------
# Objects
# --------------------------------------------------------------------------------------------


def _float_tuple(value: Any, n: int, name: str) -> tuple[float, ...]:
    arr = np.asarray(
        value.detach().cpu().numpy() if isinstance(value, torch.Tensor) else value, dtype=float
    ).reshape(-1)
    if arr.shape != (n,):
        raise ValueError(f"{name} must have {n} entries, got shape {tuple(arr.shape)}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr.tolist()}")
    return tuple(float(v) for v in arr)


def _intensity(value: Any) -> float | complex:
    if isinstance(value, torch.Tensor):
        value = value.item()
    if isinstance(value, complex | np.complexfloating):
        return complex(value)
    return float(value)


def _motion_matrix_np(motion: Any, ndim: int) -> np.ndarray:
    mat = getattr(motion, "matrix", motion)
    if isinstance(mat, torch.Tensor):
        mat = mat.detach().cpu().numpy()
    mat = np.asarray(mat, dtype=float)
    if mat.shape != (ndim + 1, ndim + 1):
        raise ValueError(f"motion must be a single ({ndim + 1}, {ndim + 1}) matrix here, got {mat.shape}")
    last = np.zeros(ndim + 1)
    last[-1] = 1.0
    if not np.allclose(mat[-1], last, atol=1e-12):
        raise ValueError(f"motion must be affine (last row {last.tolist()}), got {mat[-1]}")
    return mat


def _similarity_scale(F: np.ndarray) -> float | None:
    """``s`` if ``F = s R`` with ``R`` a proper rotation and ``s > 0``, else None."""
    n = F.shape[0]
    if float(np.linalg.det(F)) <= 0:
        return None
    s = math.sqrt(float(np.trace(F.T @ F)) / n)
    return s if np.allclose(F.T @ F, s * s * np.eye(n), rtol=0, atol=1e-12 * s * s) else None


def _proper_axes_from_matrix(L: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split an axes matrix ``L`` (image of the unit ball is ``L`` ball) into ``Q diag(a)``."""
    U, S, _ = np.linalg.svd(L)
    if np.linalg.det(U) < 0:  # the unit ball is symmetric: flip one principal axis
        U[:, -1] *= -1.0
    return U, S


@dataclass(frozen=True)
class Ellipsoid:
    """A uniform solid ellipsoid in the 3D logical frame.

    The object is ``m(u) = intensity`` where ``|diag(1/a) Q^T (u - c)| <= 1`` and 0 elsewhere.

    Attributes
    ----------
    center_mm : tuple of 3 float
        Centre ``c``, logical frame (read, phase, slice), mm.
    semi_axes_mm : tuple of 3 float
        Semi-axis lengths ``a`` (> 0), mm, along the columns of ``rotation``.
    rotation : tuple of 3 tuples of 3 float
        Orientation ``Q`` (3, 3), orthonormal; its columns are the principal axes in logical
        coordinates (identity: axes aligned with read, phase, slice).
    intensity : float or complex
        Value inside the ellipsoid (dimensionless; overlapping objects add).

    Inputs may be any array-likes (numpy, torch, lists); they are stored as tuples of floats
    so that instances are hashable and comparable.
    """

    center_mm: Any
    semi_axes_mm: Any
    rotation: Any = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    intensity: Any = 1.0

    ndim: ClassVar[int] = 3

    def __post_init__(self) -> None:
        object.__setattr__(self, "center_mm", _float_tuple(self.center_mm, 3, "center_mm"))
        axes = _float_tuple(self.semi_axes_mm, 3, "semi_axes_mm")
        if min(axes) <= 0:
            raise ValueError(f"semi_axes_mm must be positive, got {axes}")
        object.__setattr__(self, "semi_axes_mm", axes)
        flat = _float_tuple(self.rotation, 9, "rotation")
        Q = np.asarray(flat).reshape(3, 3)
        if not np.allclose(Q.T @ Q, np.eye(3), atol=1e-6):
            raise ValueError(f"rotation must be orthonormal, got {Q.tolist()}")
        object.__setattr__(self, "rotation", tuple(tuple(row) for row in Q.tolist()))
        object.__setattr__(self, "intensity", _intensity(self.intensity))

    @property
    def axes_matrix(self) -> np.ndarray:
        """``L = Q diag(a)`` (3, 3), mm: the ellipsoid is ``{c + L z : |z| <= 1}``."""
        return np.asarray(self.rotation) * np.asarray(self.semi_axes_mm)[None, :]

    @property
    def volume_mm3(self) -> float:
        """Volume ``4/3 pi a0 a1 a2``, mm^3."""
        a = self.semi_axes_mm
        return 4.0 / 3.0 * math.pi * a[0] * a[1] * a[2]

    def transformed(self, motion: Any) -> Ellipsoid:
        """The ellipsoid moved by an affine ``B`` (4, 4), logical frame: ``{B u : u in self}``.

        Parameters
        ----------
        motion : array-like or Transform, shape (4, 4)
            Homogeneous affine ``[[F, d], [0, 1]]`` (anything with ``.matrix`` is accepted).

        Returns
        -------
        Ellipsoid
            Centre ``F c + d``, axes from the SVD of ``F Q diag(a)``; same intensity. For a
            rigid ``B`` this is centre ``R c + d`` and orientation ``R Q``.
        """
        B = _motion_matrix_np(motion, 3)
        F, d = B[:3, :3], B[:3, 3]
        center = F @ np.asarray(self.center_mm) + d
        sim = _similarity_scale(F)
        if sim is not None:  # rotation times isotropic zoom: keep the axis order
            return Ellipsoid(
                center,
                sim * np.asarray(self.semi_axes_mm),
                F @ np.asarray(self.rotation) / sim,
                self.intensity,
            )
        Q, a = _proper_axes_from_matrix(F @ self.axes_matrix)
        return Ellipsoid(center, a, Q, self.intensity)


@dataclass(frozen=True)
class Ellipse:
    """A uniform filled ellipse in the 2D logical frame (read, phase).

    The object is ``m(u) = intensity`` where ``|diag(1/a) Q^T (u - c)| <= 1`` with
    ``Q = [[cos t, -sin t], [sin t, cos t]]`` (the first semi-axis points along angle ``t``,
    counter-clockwise from the read axis towards the phase axis).

    Attributes
    ----------
    center_mm : tuple of 2 float
        Centre ``c``, logical frame, mm.
    semi_axes_mm : tuple of 2 float
        Semi-axis lengths ``a`` (> 0), mm.
    angle_rad : float
        Orientation ``t`` of the first semi-axis, radians.
    intensity : float or complex
        Value inside the ellipse (overlapping objects add).
    """

    center_mm: Any
    semi_axes_mm: Any
    angle_rad: float = 0.0
    intensity: Any = 1.0

    ndim: ClassVar[int] = 2

    def __post_init__(self) -> None:
        object.__setattr__(self, "center_mm", _float_tuple(self.center_mm, 2, "center_mm"))
        axes = _float_tuple(self.semi_axes_mm, 2, "semi_axes_mm")
        if min(axes) <= 0:
            raise ValueError(f"semi_axes_mm must be positive, got {axes}")
        object.__setattr__(self, "semi_axes_mm", axes)
        object.__setattr__(self, "angle_rad", _float_tuple(self.angle_rad, 1, "angle_rad")[0])
        object.__setattr__(self, "intensity", _intensity(self.intensity))

    @property
    def rotation(self) -> np.ndarray:
        """Orientation ``Q`` (2, 2); columns are the principal axes in logical coordinates."""
        c, s = math.cos(self.angle_rad), math.sin(self.angle_rad)
        return np.array([[c, -s], [s, c]])

    @property
    def axes_matrix(self) -> np.ndarray:
        """``L = Q diag(a)`` (2, 2), mm: the ellipse is ``{c + L z : |z| <= 1}``."""
        return self.rotation * np.asarray(self.semi_axes_mm)[None, :]

    @property
    def area_mm2(self) -> float:
        """Area ``pi a0 a1``, mm^2."""
        return math.pi * self.semi_axes_mm[0] * self.semi_axes_mm[1]

    @property
    def volume_mm3(self) -> float:
        """Alias of :attr:`area_mm2` (the "volume" in 2D), for dimension-generic code."""
        return self.area_mm2

    def transformed(self, motion: Any) -> Ellipse:
        """The ellipse moved by an affine ``B`` (3, 3), logical frame: ``{B u : u in self}``.

        Parameters
        ----------
        motion : array-like, shape (3, 3)
            Homogeneous 2D affine ``[[F, d], [0, 1]]``.

        Returns
        -------
        Ellipse
            Centre ``F c + d``, axes from the SVD of ``F Q diag(a)``; same intensity.
        """
        B = _motion_matrix_np(motion, 2)
        F, d = B[:2, :2], B[:2, 2]
        center = F @ np.asarray(self.center_mm) + d
        sim = _similarity_scale(F)
        if sim is not None:  # rotation times isotropic zoom: keep the axis order
            angle = self.angle_rad + math.atan2(F[1, 0], F[0, 0])
            return Ellipse(center, sim * np.asarray(self.semi_axes_mm), angle, self.intensity)
        Q, a = _proper_axes_from_matrix(F @ self.axes_matrix)
        return Ellipse(center, a, math.atan2(Q[1, 0], Q[0, 0]), self.intensity)


Shape = Ellipse | Ellipsoid


def _as_objects(objects: Shape | Sequence[Shape]) -> tuple[tuple[Shape, ...], int]:
    objs = (objects,) if isinstance(objects, Ellipse | Ellipsoid) else tuple(objects)
    if not objs:
        raise ValueError("at least one Ellipse or Ellipsoid is needed")
    kinds = {type(o) for o in objs}
    if len(kinds) != 1 or not issubclass(kinds.pop(), Ellipse | Ellipsoid):
        raise TypeError("objects must be all Ellipse (2D) or all Ellipsoid (3D)")
    return objs, objs[0].ndim


def _is_complex(objs: Sequence[Shape]) -> bool:
    return any(isinstance(o.intensity, complex) for o in objs)


# --------------------------------------------------------------------------------------------
# Special functions (pure torch, differentiable, stable at 0)
# --------------------------------------------------------------------------------------------

_J1_SWITCH = 12.0  # power series below, Hankel asymptotic expansion above (both ~1e-12 abs)


def _piecewise(x2: torch.Tensor, small: torch.Tensor, f_small: Any, f_large: Any) -> torch.Tensor:
    """``where(small, f_small(x2), f_large(x2))``, evaluating each branch only where it is used.

    Both branches go through ``masked_scatter`` so that autograd stays exact and never sees a
    value (or NaN) from the branch not taken.
    """
    zeros = torch.zeros_like(x2)
    lo = zeros.masked_scatter(small, f_small(x2[small]))
    hi = zeros.masked_scatter(~small, f_large(x2[~small]))
    return torch.where(small, lo, hi)


def _horner(coeffs: Sequence[float], t: torch.Tensor) -> torch.Tensor:
    out = torch.full_like(t, coeffs[-1])
    for c in reversed(coeffs[:-1]):
        out = out * t + c
    return out


# J1(x)/x = sum_m c_m (x^2)^m with c_m = (-1/4)^m / (2 m! (m+1)!)
_J1_SERIES = tuple((-0.25) ** m / (2.0 * math.factorial(m) * math.factorial(m + 1)) for m in range(40))


def _hankel_coefficients(n_terms: int) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """``P = sum p_m x^(-2m)``, ``Q = sum q_m x^(-2m-1)`` for J1 (mu = 4)."""
    a, coef = 1.0, []
    for k in range(n_terms):
        if k > 0:
            a *= (4.0 - (2 * k - 1) ** 2) / (k * 8.0)
        coef.append(a)
    p = tuple((-1) ** m * coef[2 * m] for m in range(n_terms // 2))
    q = tuple((-1) ** m * coef[2 * m + 1] for m in range(n_terms // 2))
    return p, q


_J1_HANKEL_P, _J1_HANKEL_Q = _hankel_coefficients(24)


def _j1_over_x_small(x2: torch.Tensor) -> torch.Tensor:
    return _horner(_J1_SERIES, x2)


def _j1_over_x_large(x2: torch.Tensor) -> torch.Tensor:
    # Hankel expansion: J1(x) = sqrt(2/(pi x)) (P cos chi - Q sin chi), chi = x - 3 pi / 4
    x = torch.sqrt(x2)
    w = 1.0 / x2
    p = _horner(_J1_HANKEL_P, w)
    q = _horner(_J1_HANKEL_Q, w) / x
    chi = x - 0.75 * math.pi
    return torch.sqrt(2.0 / (math.pi * x)) * (p * torch.cos(chi) - q * torch.sin(chi)) / x


def _j1_over_x_from_sq(x2: torch.Tensor) -> torch.Tensor:
    """``J1(x) / x`` as a function of ``x^2`` (no sqrt at 0, so gradients stay finite)."""
    return _piecewise(x2, x2 < _J1_SWITCH**2, _j1_over_x_small, _j1_over_x_large)


def bessel_j1(x: torch.Tensor) -> torch.Tensor:
    """Bessel function of the first kind, order 1, float64, pure torch (differentiable).

    Accurate to about 1e-12 absolute on the real line (power series for ``|x| < 12``, Hankel
    asymptotic expansion beyond), unlike ``torch.special.bessel_j1`` (about 5e-7 near x = 5,
    and without autograd).

    Parameters
    ----------
    x : torch.Tensor, shape (...)
        Argument (real).

    Returns
    -------
    torch.Tensor, shape (...), float64
    """
    x = torch.as_tensor(x, dtype=_F64)
    return x * _j1_over_x_from_sq(x * x)


_BALL_SWITCH = 0.5  # series in q^2 below, closed form above


# (sin q - q cos q) / q^3 = sum_{n>=1} (-1)^(n+1) 2n / (2n+1)! (q^2)^(n-1)
_BALL_SERIES = tuple((-1) ** (n + 1) * 2.0 * n / math.factorial(2 * n + 1) for n in range(1, 10))


def _ball_large(q2: torch.Tensor) -> torch.Tensor:
    q = torch.sqrt(q2)
    return (torch.sin(q) - q * torch.cos(q)) / (q2 * q)


def _ball_ft_from_sq(q2: torch.Tensor) -> torch.Tensor:
    small = q2 < _BALL_SWITCH**2
    return 4.0 * math.pi * _piecewise(q2, small, partial(_horner, _BALL_SERIES), _ball_large)


def _disc_ft_from_sq(q2: torch.Tensor) -> torch.Tensor:
    return 2.0 * math.pi * _j1_over_x_from_sq(q2)


def unit_ball_ft(q: torch.Tensor) -> torch.Tensor:
    """Fourier transform of the indicator of the unit ball in 3D at radius ``q = |k|``.

    ``4 pi (sin q - q cos q) / q^3``, with a series near 0 (value ``4 pi / 3`` at 0).

    Parameters
    ----------
    q : torch.Tensor, shape (...)
        Radial spatial frequency, rad per unit length (dimensionless for the unit ball).

    Returns
    -------
    torch.Tensor, shape (...), float64
    """
    q = torch.as_tensor(q, dtype=_F64)
    return _ball_ft_from_sq(q * q)


def unit_disc_ft(q: torch.Tensor) -> torch.Tensor:
    """Fourier transform of the indicator of the unit disc in 2D: ``2 pi J1(q) / q`` (pi at 0).

    Parameters
    ----------
    q : torch.Tensor, shape (...)
        Radial spatial frequency.

    Returns
    -------
    torch.Tensor, shape (...), float64
    """
    q = torch.as_tensor(q, dtype=_F64)
    return _disc_ft_from_sq(q * q)


# --------------------------------------------------------------------------------------------
# Analytic k-space
# --------------------------------------------------------------------------------------------


def _as_k(k: Any, ndim: int) -> torch.Tensor:
    k = torch.as_tensor(k)
    if k.is_complex():
        raise TypeError("k must be real (rad/mm)")
    k = k.to(_F64)
    if k.ndim < 1 or k.shape[-1] != ndim:
        raise ValueError(f"k must have shape (..., {ndim}), got {tuple(k.shape)}")
    return k


def _as_motion(motion: Any, ndim: int, like: torch.Tensor) -> torch.Tensor:
    mat = getattr(motion, "matrix", motion)
    mat = torch.as_tensor(mat, device=like.device)
    if mat.is_complex():
        raise TypeError("motion must be real")
    mat = mat.to(_F64)
    n = ndim + 1
    if mat.ndim < 2 or mat.shape[-2:] != (n, n):
        raise ValueError(f"motion must have shape (..., {n}, {n}), got {tuple(mat.shape)}")
    last = torch.zeros(n, dtype=_F64, device=like.device)
    last[-1] = 1.0
    if not torch.allclose(mat[..., -1, :].detach(), last.expand_as(mat[..., -1, :]), atol=1e-12):
        raise ValueError("motion must be affine: last row [0, ..., 0, 1]")
    return mat


def _moving_frame_k(k: torch.Tensor, motion: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor | None]:
    """``(F^T k, |det F| exp(-i d.k))`` broadcast over leading dimensions."""
    if motion is None:
        return k, None
    n = k.shape[-1]
    F = motion[..., :n, :n]
    d = motion[..., :n, n]
    k_ref = torch.einsum("...ji,...j->...i", F, k)  # F^T k
    jac = torch.linalg.det(F).abs()
    factor = jac * torch.exp(-1j * (d * k).sum(-1))
    return k_ref, factor


def _static_kspace(k: torch.Tensor, objs: Sequence[Shape], ndim: int) -> torch.Tensor:
    """Sum of the objects' FTs at ``k`` (..., ndim) in the reference pose."""
    ft = _ball_ft_from_sq if ndim == 3 else _disc_ft_from_sq
    out = torch.zeros(k.shape[:-1], dtype=_C128, device=k.device)
    for obj in objs:
        L = torch.as_tensor(obj.axes_matrix, dtype=_F64, device=k.device)
        c = torch.as_tensor(obj.center_mm, dtype=_F64, device=k.device)
        kl = k @ L  # (L^T k) as a row vector
        mag = ft((kl * kl).sum(-1)) * math.prod(obj.semi_axes_mm)  # |det L| = prod(a)
        out = out + obj.intensity * mag * torch.exp(-1j * (k @ c))
    return out


def analytic_kspace(k: Any, objects: Shape | Sequence[Shape], *, motion: Any | None = None) -> torch.Tensor:
    """Closed-form k-space of ellipses (2D) or ellipsoids (3D), optionally moved.

    ``S_t(k) = |det F| exp(-i d.k) sum_e I_e |det L_e| exp(-i (F^T k).c_e) G(|L_e^T F^T k|)``
    with ``L_e = Q_e diag(a_e)`` and ``G`` the unit ball or disc FT.

    Parameters
    ----------
    k : array-like, shape (..., ndim)
        k-space positions, logical frame, rad/mm.
    objects : Ellipse or Ellipsoid, or a sequence of them (all the same kind)
        The object in its reference pose.
    motion : array-like or Transform, shape (..., ndim + 1, ndim + 1), optional
        Affine ``B`` (logical frame) of the readout time, broadcastable against ``k``'s
        leading dimensions; ``m_t(u) = m_0(B^-1 u)``.

    Returns
    -------
    torch.Tensor, shape broadcast(k.shape[:-1], motion.shape[:-2]), complex128
        Signal in (intensity x mm^ndim), on ``k``'s device.
    """
    objs, ndim = _as_objects(objects)
    kt = _as_k(k, ndim)
    mot = None if motion is None else _as_motion(motion, ndim, kt)
    k_ref, factor = _moving_frame_k(kt, mot)
    out = _static_kspace(k_ref, objs, ndim)
    return out if factor is None else out * factor


def ellipsoid_kspace(
    k: Any, ellipsoids: Ellipsoid | Sequence[Ellipsoid], *, motion: Any | None = None
) -> torch.Tensor:
    """Closed-form 3D k-space of a sum of ellipsoids, optionally under affine motion.

    Parameters
    ----------
    k : array-like, shape (..., 3)
        k-space positions, logical frame (read, phase, slice), rad/mm.
    ellipsoids : Ellipsoid or sequence of Ellipsoid
        Object at the reference time.
    motion : array-like or Transform, shape (..., 4, 4), optional
        Logical-frame affine ``B`` per sample, broadcastable to ``k.shape[:-1]``.

    Returns
    -------
    torch.Tensor, complex128, shape broadcast(k.shape[:-1], motion.shape[:-2])
        ``integral m_t(u) exp(-i k.u) du`` (intensity x mm^3).
    """
    objs, ndim = _as_objects(ellipsoids)
    if ndim != 3:
        raise TypeError("ellipsoid_kspace needs Ellipsoid objects; use ellipse_kspace for 2D")
    return analytic_kspace(k, objs, motion=motion)


def ellipse_kspace(
    k: Any, ellipses: Ellipse | Sequence[Ellipse], *, motion: Any | None = None
) -> torch.Tensor:
    """Closed-form 2D k-space of a sum of ellipses, optionally under affine motion.

    Parameters
    ----------
    k : array-like, shape (..., 2)
        k-space positions, logical frame (read, phase), rad/mm.
    ellipses : Ellipse or sequence of Ellipse
        Object at the reference time.
    motion : array-like, shape (..., 3, 3), optional
        2D homogeneous affine ``B`` per sample, broadcastable to ``k.shape[:-1]``.

    Returns
    -------
    torch.Tensor, complex128, shape broadcast(k.shape[:-1], motion.shape[:-2])
        ``integral m_t(u) exp(-i k.u) du`` (intensity x mm^2).
    """
    objs, ndim = _as_objects(ellipses)
    if ndim != 2:
        raise TypeError("ellipse_kspace needs Ellipse objects; use ellipsoid_kspace for 3D")
    return analytic_kspace(k, objs, motion=motion)


# --------------------------------------------------------------------------------------------
# Image grid and rasterisation
# --------------------------------------------------------------------------------------------


def _per_axis(value: Any, ndim: int, name: str) -> tuple[float, ...]:
    arr = np.asarray(value, dtype=float).reshape(-1)
    if arr.size == 1:
        arr = np.repeat(arr, ndim)
    if arr.shape != (ndim,) or np.any(arr <= 0):
        raise ValueError(f"{name} must be positive, scalar or {ndim} values, got {value!r}")
    return tuple(float(v) for v in arr)


def _matrix(matrix: Sequence[int]) -> tuple[int, ...]:
    shape = tuple(int(n) for n in matrix)
    if len(shape) not in (2, 3) or min(shape) < 1:
        raise ValueError(f"matrix must be 2 or 3 positive sizes, got {matrix!r}")
    return shape


def image_grid_coordinates(
    matrix: Sequence[int],
    voxel_size_mm: float | Sequence[float],
    *,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Logical coordinates of the voxel centres of a recon grid (DESIGN section 4).

    Parameters
    ----------
    matrix : sequence of int, (N0, N1[, N2])
        Grid size.
    voxel_size_mm : float or sequence of float
        Voxel size ``dv`` per axis, mm.
    device : torch device, optional

    Returns
    -------
    torch.Tensor, shape (*matrix, ndim), float64
        ``u[i, j, ...] = ((i - N0 // 2) dv0, (j - N1 // 2) dv1, ...)``, mm.
    """
    shape = _matrix(matrix)
    dv = _per_axis(voxel_size_mm, len(shape), "voxel_size_mm")
    axes = [(torch.arange(n, dtype=_F64, device=device) - n // 2) * d for n, d in zip(shape, dv)]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1)


def rasterize(
    objects: Shape | Sequence[Shape],
    matrix: Sequence[int],
    voxel_size_mm: float | Sequence[float],
    *,
    supersample: int = 4,
    motion: Any | None = None,
    device: torch.device | str | None = None,
) -> torch.Tensor:
    """Truth image: each voxel's average of the object over a supersampled sub-grid.

    Parameters
    ----------
    objects : Ellipse or Ellipsoid, or a sequence of them
        The object (reference pose); 2D objects need a 2D ``matrix``, 3D a 3D one.
    matrix : sequence of int, (N0, N1[, N2])
        Grid size; voxel ``i`` is centred at ``(i - N // 2) dv`` (logical frame, mm).
    voxel_size_mm : float or sequence of float
        Voxel size per axis, mm.
    supersample : int, default 4
        Sub-samples per voxel and axis (mid-points of ``supersample`` equal sub-intervals);
        1 gives point sampling at the voxel centre.
    motion : array-like, shape (ndim + 1, ndim + 1), optional
        Rasterise the moved object ``m_0(B^-1 u)`` instead (one affine ``B``).
    device : torch device, optional

    Returns
    -------
    torch.Tensor, shape matrix, float64 (complex128 if any intensity is complex)
        Image (intensity units, not scaled by the voxel volume).
    """
    objs, ndim = _as_objects(objects)
    shape = _matrix(matrix)
    if len(shape) != ndim:
        raise ValueError(f"{ndim}D objects need a {ndim}D matrix, got {shape}")
    dv = _per_axis(voxel_size_mm, ndim, "voxel_size_mm")
    s = int(supersample)
    if s < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    if motion is not None:
        objs = tuple(o.transformed(motion) for o in objs)
    dtype = _C128 if _is_complex(objs) else _F64
    img = torch.zeros(shape, dtype=dtype, device=device)
    dv_t = torch.tensor(dv, dtype=_F64, device=device)
    # sub-sample offsets inside a voxel, (s**ndim, ndim), mm
    sub1 = (torch.arange(s, dtype=_F64, device=device) + 0.5) / s - 0.5
    offsets = torch.stack(torch.meshgrid(*([sub1] * ndim), indexing="ij"), -1).reshape(-1, ndim)
    offsets = offsets * dv_t
    half_diag = 0.5 * math.sqrt(sum(d * d for d in dv))
    max_points = 1 << 22  # sub-samples per chunk
    for obj in objs:
        L = obj.axes_matrix
        L_inv = torch.as_tensor(np.linalg.inv(L), dtype=_F64, device=device)
        c = obj.center_mm
        ext = np.sqrt(np.sum(L * L, axis=1))  # half-extent of the bounding box, mm
        lo, hi = [], []
        for i in range(ndim):
            lo.append(max(0, math.floor((c[i] - ext[i]) / dv[i] - 0.5) + shape[i] // 2))
            hi.append(min(shape[i], math.ceil((c[i] + ext[i]) / dv[i] + 0.5) + shape[i] // 2 + 1))
        if any(h <= l for l, h in zip(lo, hi)):
            continue
        axes = [
            (torch.arange(lo[i], hi[i], dtype=_F64, device=device) - shape[i] // 2) * dv[i] - c[i]
            for i in range(ndim)
        ]
        rel = torch.stack(torch.meshgrid(*axes, indexing="ij"), -1)  # voxel centre - c, mm
        # normalised radius at the voxel centres; within a voxel it changes by at most r
        rho = torch.linalg.vector_norm(rel @ L_inv.T, dim=-1)
        r = half_diag / min(obj.semi_axes_mm)
        frac = (rho + r <= 1.0).to(_F64)
        edge = ((rho + r > 1.0) & (rho - r < 1.0)).nonzero(as_tuple=True)
        if edge[0].numel():
            centres = rel[edge]  # (E, ndim)
            step = max(1, max_points // offsets.shape[0])
            parts = []
            for e0 in range(0, centres.shape[0], step):
                pts = centres[e0 : e0 + step, None, :] + offsets[None]  # (Ec, s^n, ndim)
                z2 = ((pts @ L_inv.T) ** 2).sum(-1)
                parts.append((z2 <= 1.0).to(_F64).mean(-1))
            frac[edge] = torch.cat(parts)
        index = tuple(slice(lo[i], hi[i]) for i in range(ndim))
        img[index] += obj.intensity * frac
    return img


# --------------------------------------------------------------------------------------------
# Coils
# --------------------------------------------------------------------------------------------


@dataclass(eq=False)
class CoilBasis:
    """Band-limited coil sensitivities with analytic k-space.

    ``C_c(u) = sum_j a_cj exp(i q_j . u)`` in the scanner-fixed logical frame.

    Attributes
    ----------
    coefficients : torch.Tensor, shape (C, J), complex128
        Weights ``a_cj`` (dimensionless).
    frequencies : torch.Tensor, shape (J, ndim), float64
        Spatial frequencies ``q_j``, logical frame, rad/mm (shared by all coils).
    """

    coefficients: torch.Tensor
    frequencies: torch.Tensor

    _max_chunk: ClassVar[int] = 1 << 24  # complex basis values held at once in evaluate_at

    def __post_init__(self) -> None:
        self.coefficients = torch.as_tensor(self.coefficients).to(_C128)
        self.frequencies = torch.as_tensor(self.frequencies).to(device=self.coefficients.device, dtype=_F64)
        if self.coefficients.ndim != 2 or self.frequencies.ndim != 2:
            raise ValueError("coefficients must be (C, J) and frequencies (J, ndim)")
        if self.coefficients.shape[1] != self.frequencies.shape[0]:
            raise ValueError(
                f"coefficients {tuple(self.coefficients.shape)} and frequencies "
                f"{tuple(self.frequencies.shape)} disagree on J"
            )
        if self.frequencies.shape[1] not in (2, 3):
            raise ValueError("frequencies must have 2 or 3 columns")

    @property
    def n_coils(self) -> int:
        """Number of coils ``C``."""
        return int(self.coefficients.shape[0])

    @property
    def ndim(self) -> int:
        """Spatial dimension (2 or 3)."""
        return int(self.frequencies.shape[1])

    def to(self, device: torch.device | str) -> CoilBasis:
        """A copy on ``device``."""
        return CoilBasis(self.coefficients.to(device), self.frequencies.to(device))

    def evaluate_at(self, points: Any) -> torch.Tensor:
        """Coil maps at arbitrary logical points.

        Parameters
        ----------
        points : array-like, shape (..., P, ndim)
            Logical coordinates (scanner-fixed frame), mm.

        Returns
        -------
        torch.Tensor, shape (..., C, P), complex128
        """
        u = torch.as_tensor(points, device=self.coefficients.device).to(_F64)
        if u.ndim < 2 or u.shape[-1] != self.ndim:
            raise ValueError(f"points must be (..., P, {self.ndim}), got {tuple(u.shape)}")
        n_pts = u.shape[-2]
        batch = int(np.prod(u.shape[:-2])) if u.ndim > 2 else 1
        J = self.frequencies.shape[0]
        step = max(1, self._max_chunk // max(1, n_pts * batch))
        out = torch.zeros((*u.shape[:-2], n_pts, self.n_coils), dtype=_C128, device=u.device)
        for j0 in range(0, J, step):
            q = self.frequencies[j0 : j0 + step]  # (Jc, ndim)
            basis = torch.exp(1j * (u @ q.T))  # (..., P, Jc)
            out = out + basis @ self.coefficients[:, j0 : j0 + step].T
        return out.transpose(-1, -2)

    def evaluate(
        self,
        matrix: Sequence[int],
        voxel_size_mm: float | Sequence[float],
        motion: Any | None = None,
    ) -> torch.Tensor:
        """Coil maps on the recon grid, optionally seen from the reference pose.

        Parameters
        ----------
        matrix : sequence of int, (N0, N1[, N2])
            Grid (DESIGN section 4: voxel ``i`` at ``(i - N // 2) dv`` mm).
        voxel_size_mm : float or sequence of float
            Voxel size, mm.
        motion : array-like or Transform, shape (..., ndim + 1, ndim + 1), optional
            Affine ``B`` (logical frame). If given, returns ``C_c(B u)``: the scanner-fixed
            coils as seen by the object point that was at ``u`` at the reference time.

        Returns
        -------
        torch.Tensor, shape (..., C, *matrix), complex128
            Leading dims are the motion's batch dims (none without motion).
        """
        shape = _matrix(matrix)
        if len(shape) != self.ndim:
            raise ValueError(f"{self.ndim}D coils need a {self.ndim}D matrix, got {shape}")
        dev = self.coefficients.device
        u = image_grid_coordinates(shape, voxel_size_mm, device=dev).reshape(-1, self.ndim)
        if motion is not None:
            B = _as_motion(motion, self.ndim, u)
            n = self.ndim
            u = u @ B[..., :n, :n].transpose(-1, -2) + B[..., None, :n, n]
        maps = self.evaluate_at(u)
        return maps.reshape(*maps.shape[:-1], *shape)

    @classmethod
    def birdcage_like(
        cls,
        n_coils: int,
        fov_mm: float | Sequence[float],
        ndim: int,
        seed: int = 0,
        *,
        order: int = 2,
    ) -> CoilBasis:
        """Smooth, distinct coil maps resembling a receive array around the object.

        Coil ``c`` approximates a Gaussian profile (width 0.4 FOV) centred on a ring of radius
        0.6 FOV in the read-phase plane (3D: alternately at +-0.25 FOV along slice), with a
        tangential phase ramp of about pi across the FOV and a random constant phase. The
        profile is replaced by its Fourier series of period 2 FOV truncated to
        ``|n| <= order`` per axis, so ``|q_axis| <= order * pi / FOV`` and the maps are exactly
        band-limited. Coefficients are scaled so that the root-sum-of-squares at the FOV
        centre is 1. Deterministic per ``seed``.

        Parameters
        ----------
        n_coils : int
            Number of coils ``C`` (>= 1).
        fov_mm : float or sequence of float
            Field of view per axis, mm.
        ndim : {2, 3}
            Spatial dimension.
        seed : int, default 0
            Seed of the ring jitter and of the coil phases.
        order : int, default 2
            Highest harmonic per axis (``J = (2 order + 1) ** ndim`` terms).

        Returns
        -------
        CoilBasis
        """
        if ndim not in (2, 3):
            raise ValueError(f"ndim must be 2 or 3, got {ndim}")
        if n_coils < 1:
            raise ValueError(f"n_coils must be >= 1, got {n_coils}")
        fov = np.asarray(_per_axis(fov_mm, ndim, "fov_mm"))
        rng = np.random.default_rng(seed)
        period = 2.0 * fov
        harmonics = np.arange(-order, order + 1)
        grids = np.meshgrid(*([harmonics] * ndim), indexing="ij")
        freqs = np.stack([g.reshape(-1) for g in grids], axis=1) * (2 * np.pi / period)
        sigma = 0.4 * fov
        coeffs = np.zeros((n_coils, freqs.shape[0]), dtype=complex)
        for c in range(n_coils):
            theta = 2 * np.pi * c / n_coils + rng.uniform(-0.15, 0.15)
            centre = np.zeros(ndim)
            centre[0] = 0.6 * fov[0] * np.cos(theta)
            centre[1] = 0.6 * fov[1] * np.sin(theta)
            if ndim == 3:
                centre[2] = 0.25 * fov[2] * (1 if c % 2 == 0 else -1)
            beta = np.zeros(ndim)  # tangential phase ramp, rad/mm
            beta[0] = -np.sin(theta) * np.pi / fov[0]
            beta[1] = np.cos(theta) * np.pi / fov[1]
            phase0 = rng.uniform(0, 2 * np.pi)
            # FT of exp(-|u-p|^2 / 2 s^2) exp(i beta.(u-p)) is
            # prod sqrt(2 pi) s exp(-s^2 (q - beta)^2 / 2) * exp(-i q.p)
            gauss = np.prod(np.sqrt(2 * np.pi) * sigma * np.exp(-0.5 * (sigma * (freqs - beta)) ** 2), axis=1)
            coeffs[c] = gauss * np.exp(-1j * freqs @ centre + 1j * phase0) / np.prod(period)
        coeffs /= np.sqrt(np.sum(np.abs(coeffs.sum(axis=1)) ** 2))
        return cls(torch.from_numpy(coeffs), torch.from_numpy(freqs))


_COIL_CHUNK = 1 << 21  # k-space samples x basis terms evaluated at once


def kspace_with_coils(
    k: Any,
    objects: Shape | Sequence[Shape],
    coil_basis: CoilBasis,
    *,
    motion: Any | None = None,
    coils_fixed_to: Literal["scanner", "object"] = "scanner",
) -> torch.Tensor:
    """Closed-form multi-coil k-space of a moving analytic object.

    - ``coils_fixed_to="scanner"`` (physical): ``s_c(k) = integral C_c(u) m_t(u) e^{-ik.u} du
      = sum_j a_cj S_t(k - q_j)``, with ``S_t`` the moved object's FT.
    - ``coils_fixed_to="object"`` (small-motion approximation, DESIGN section 3): the product
      ``C_c m_0`` moves with the object, ``s_c(k) = |det F| e^{-i d.k} sum_j a_cj
      S_0(F^T k - q_j)``.

    Without motion both are the same.

    Parameters
    ----------
    k : array-like, shape (..., ndim)
        k-space positions, logical frame, rad/mm.
    objects : Ellipse or Ellipsoid, or a sequence of them
        Object at the reference time (2D or 3D, matching ``coil_basis.ndim``).
    coil_basis : CoilBasis
        Coil sensitivities (scanner-fixed logical frame).
    motion : array-like or Transform, shape (..., ndim + 1, ndim + 1), optional
        Affine ``B`` per sample (logical frame), broadcastable to ``k.shape[:-1]``.
    coils_fixed_to : {"scanner", "object"}, default "scanner"

    Returns
    -------
    torch.Tensor, shape (C, *batch), complex128
        ``batch = broadcast(k.shape[:-1], motion.shape[:-2])``.
    """
    objs, ndim = _as_objects(objects)
    if coil_basis.ndim != ndim:
        raise ValueError(f"{ndim}D objects need {ndim}D coils, got {coil_basis.ndim}D")
    if coils_fixed_to not in ("scanner", "object"):
        raise ValueError(f"coils_fixed_to must be 'scanner' or 'object', got {coils_fixed_to!r}")
    kt = _as_k(k, ndim)
    mot = None if motion is None else _as_motion(motion, ndim, kt)
    basis = coil_basis.to(kt.device)
    a = basis.coefficients
    q = basis.frequencies
    if coils_fixed_to == "object":
        k_ref, factor = _moving_frame_k(kt, mot)
        mot_j = None
    else:
        k_ref, factor = kt, None
        mot_j = None if mot is None else mot.unsqueeze(-3)  # (..., 1, n+1, n+1) over J
    batch = torch.broadcast_shapes(k_ref.shape[:-1], () if mot is None else mot.shape[:-2])
    n_batch = max(1, math.prod(batch))
    step = max(1, _COIL_CHUNK // n_batch)  # basis terms per chunk
    out = torch.zeros((*batch, a.shape[0]), dtype=_C128, device=kt.device)
    for j0 in range(0, q.shape[0], step):
        kj = k_ref.unsqueeze(-2) - q[j0 : j0 + step]  # (..., Jc, ndim)
        kj_ref, fj = _moving_frame_k(kj, mot_j)
        term = _static_kspace(kj_ref, objs, ndim)  # (..., Jc)
        if fj is not None:
            term = term * fj
        out = out + term @ a[:, j0 : j0 + step].T
    out = out.movedim(-1, 0)
    return out if factor is None else out * factor


# --------------------------------------------------------------------------------------------
# Shepp-Logan
# --------------------------------------------------------------------------------------------

# Modified (Toft) 2D Shepp-Logan: intensity, a, b, x0, y0, phi (deg), unit square [-1, 1]^2.
_SL2D = (
    (1.0, 0.69, 0.92, 0.0, 0.0, 0.0),
    (-0.8, 0.6624, 0.874, 0.0, -0.0184, 0.0),
    (-0.2, 0.11, 0.31, 0.22, 0.0, -18.0),
    (-0.2, 0.16, 0.41, -0.22, 0.0, 18.0),
    (0.1, 0.21, 0.25, 0.0, 0.35, 0.0),
    (0.1, 0.046, 0.046, 0.0, 0.1, 0.0),
    (0.1, 0.046, 0.046, 0.0, -0.1, 0.0),
    (0.1, 0.046, 0.023, -0.08, -0.605, 0.0),
    (0.1, 0.023, 0.023, 0.0, -0.606, 0.0),
    (0.1, 0.023, 0.046, 0.06, -0.605, 0.0),
)

# Modified 3D Shepp-Logan (Schabel's phantom3d): intensity, a, b, c, x0, y0, z0, phi (deg).
# The in-plane angle phi is used as a rotation about the slice axis (psi, 10 deg for the two
# ventricles in phantom3d, is dropped) so that the central slice matches the 2D phantom.
_SL3D = (
    (1.0, 0.69, 0.92, 0.81, 0.0, 0.0, 0.0, 0.0),
    (-0.8, 0.6624, 0.874, 0.78, 0.0, -0.0184, 0.0, 0.0),
    (-0.2, 0.11, 0.31, 0.22, 0.22, 0.0, 0.0, -18.0),
    (-0.2, 0.16, 0.41, 0.28, -0.22, 0.0, 0.0, 18.0),
    (0.1, 0.21, 0.25, 0.41, 0.0, 0.35, -0.15, 0.0),
    (0.1, 0.046, 0.046, 0.05, 0.0, 0.1, 0.25, 0.0),
    (0.1, 0.046, 0.046, 0.05, 0.0, -0.1, 0.25, 0.0),
    (0.1, 0.046, 0.023, 0.05, -0.08, -0.605, 0.0, 0.0),
    (0.1, 0.023, 0.023, 0.02, 0.0, -0.606, 0.0, 0.0),
    (0.1, 0.023, 0.046, 0.02, 0.06, -0.605, 0.0, 0.0),
)

_SL_EXTENT = 0.92  # largest half-extent of the unit phantom
_SL_FILL = 0.9  # fraction of the FOV the phantom spans along its longest axis


def _unit_to_mm(fov_mm: float | Sequence[float], ndim: int) -> np.ndarray:
    fov = np.asarray(_per_axis(fov_mm, ndim, "fov_mm"))
    return np.diag(np.append(_SL_FILL * fov / 2.0 / _SL_EXTENT, 1.0))


def shepp_logan_2d(fov_mm: float | Sequence[float]) -> list[Ellipse]:
    """Modified (Toft) 2D Shepp-Logan phantom in mm, intensities in [0, 1].

    Unit-square coordinates (x, y) map to (read, phase) as ``u_i = s_i x_i`` with
    ``s_i = 0.45 FOV_i / 0.92``, so the head spans 90% of the FOV along phase (and scales
    anisotropically with an anisotropic FOV, like MATLAB's ``phantom``).

    Parameters
    ----------
    fov_mm : float or sequence of 2 float
        Field of view (read, phase), mm.

    Returns
    -------
    list of Ellipse
    """
    scale = _unit_to_mm(fov_mm, 2)
    out = []
    for inten, a, b, x0, y0, phi in _SL2D:
        e = Ellipse((x0, y0), (a, b), math.radians(phi), inten)
        out.append(e.transformed(scale))
    return out


def _rot_z(phi: float) -> np.ndarray:
    c, s = math.cos(phi), math.sin(phi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def shepp_logan_3d(fov_mm: float | Sequence[float]) -> list[Ellipsoid]:
    """Modified 3D Shepp-Logan phantom in mm (ten ellipsoids, intensities in [0, 1]).

    Geometry and intensities of the "modified Shepp-Logan" of Schabel's ``phantom3d``, with
    (x, y, z) -> (read, phase, slice) and ``u_i = 0.45 FOV_i / 0.92 * x_i``: the head spans
    90% of the FOV along phase and about 79% along slice.

    Parameters
    ----------
    fov_mm : float or sequence of 3 float
        Field of view (read, phase, slice), mm.

    Returns
    -------
    list of Ellipsoid
    """
    scale = _unit_to_mm(fov_mm, 3)
    out = []
    for inten, a, b, c, x0, y0, z0, phi in _SL3D:
        e = Ellipsoid((x0, y0, z0), (a, b, c), _rot_z(math.radians(phi)), inten)
        out.append(e.transformed(scale))
    return out


def phantom_with_features(fov_mm: float | Sequence[float], ndim: int = 3) -> list[Ellipse] | list[Ellipsoid]:
    """Shepp-Logan plus four small round features of decreasing size (resolution targets).

    The features (intensity 0.3, radii 5%, 3.5%, 2.5% and 1.5% of the unit half-FOV) sit in
    a row at unit y = 0.7 inside the brain, at the central slice in 3D.

    Parameters
    ----------
    fov_mm : float or sequence of float
        Field of view per axis, mm.
    ndim : {2, 3}, default 3

    Returns
    -------
    list of Ellipse (2D) or Ellipsoid (3D)
    """
    if ndim not in (2, 3):
        raise ValueError(f"ndim must be 2 or 3, got {ndim}")
    scale = _unit_to_mm(fov_mm, ndim)
    base: list[Any] = list(shepp_logan_2d(fov_mm) if ndim == 2 else shepp_logan_3d(fov_mm))
    for x0, r in ((-0.25, 0.05), (-0.08, 0.035), (0.08, 0.025), (0.25, 0.015)):
        if ndim == 2:
            base.append(Ellipse((x0, 0.7), (r, r), 0.0, 0.3).transformed(scale))
        else:
            base.append(Ellipsoid((x0, 0.7, 0.0), (r, r, r), intensity=0.3).transformed(scale))
    return base
