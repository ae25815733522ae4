"""A reusable battery of linear-operator checks, plus an explicit (dense) DFT for ground truth.

Every check draws random complex inputs from its own seeded generator, so the checks do not
depend on the global torch seed. They work with anything that has ``forward`` (or
``__call__``), ``adjoint`` and, for :func:`check_normal`, ``normal``; leading batch
dimensions are just part of ``x_shape``/``y_shape``.

The dense DFT helpers are written from the NUFFT definition in DESIGN section 3 /
``mocorecon.operators.nufft``, independently of any library code:

    y_j = sum_n x[n] exp(-i omega_j . (n - N//2))
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "check_adjoint",
    "check_linearity",
    "check_normal",
    "dft_matrix",
    "grid_positions",
    "inner",
    "random_complex",
    "rel_err",
]


def random_complex(shape: Sequence[int], dtype: torch.dtype = torch.complex128, *,
                   seed: int = 0) -> Tensor:
    """Standard complex Gaussian samples of ``shape`` (seeded, independent of the global seed)."""
    g = torch.Generator().manual_seed(seed)
    real = torch.float64 if dtype == torch.complex128 else torch.float32
    re = torch.randn(tuple(shape), generator=g, dtype=real)
    im = torch.randn(tuple(shape), generator=g, dtype=real)
    return torch.complex(re, im).to(dtype)


def inner(a: Tensor, b: Tensor) -> complex:
    """``<a, b> = sum conj(a) b``, accumulated in complex128."""
    return complex((a.to(torch.complex128).conj() * b.to(torch.complex128)).sum())


def rel_err(a: Any, b: Any) -> float:
    """``||a - b|| / ||b||`` in float64 (numpy or torch inputs)."""
    a = np.asarray(a.detach().cpu() if isinstance(a, Tensor) else a, dtype=np.complex128)
    b = np.asarray(b.detach().cpu() if isinstance(b, Tensor) else b, dtype=np.complex128)
    assert a.shape == b.shape, f"shape mismatch {a.shape} vs {b.shape}"
    denom = np.linalg.norm(b)
    return float(np.linalg.norm(a - b) / (denom if denom > 0 else 1.0))


def _apply(op: Any, x: Tensor) -> Tensor:
    return op(x) if callable(op) else op.forward(x)


def check_linearity(op: Any, x_shape: Sequence[int], dtype: torch.dtype = torch.complex128, *,
                    rtol: float | None = None, seed: int = 0) -> float:
    """``A(a x1 + b x2) == a A x1 + b A x2`` for random complex ``x1, x2`` and scalars ``a, b``.

    Returns the relative error; asserts it is below ``rtol`` (default: a few hundred ulps).
    """
    if rtol is None:
        rtol = 1e-10 if dtype == torch.complex128 else 1e-4
    x1 = random_complex(x_shape, dtype, seed=seed)
    x2 = random_complex(x_shape, dtype, seed=seed + 1)
    a, b = 0.7 - 1.3j, -2.1 + 0.4j
    lhs = _apply(op, a * x1 + b * x2)
    rhs = a * _apply(op, x1) + b * _apply(op, x2)
    err = rel_err(lhs, rhs)
    assert err <= rtol, f"linearity violated: relative error {err:.3e} > {rtol:.1e}"
    # Homogeneity on its own, including the purely imaginary direction (catches conj() bugs).
    err_i = rel_err(_apply(op, 1j * x1), 1j * _apply(op, x1))
    assert err_i <= rtol, f"A(i x) != i A(x): relative error {err_i:.3e} > {rtol:.1e}"
    return max(err, err_i)


def check_adjoint(op: Any, x_shape: Sequence[int], y_shape: Sequence[int],
                  dtype: torch.dtype = torch.complex128, rtol: float = 1e-10, *,
                  seed: int = 0) -> float:
    """Dot test ``<A x, y> == <x, A^H y>`` with random complex ``x`` and ``y``.

    The error is measured against ``||A x|| ||y||`` (the Cauchy-Schwarz bound of both sides),
    which is the natural scale of rounding errors; a wrong adjoint (missing conjugate, wrong
    sign, wrong scaling) gives an O(1 / sqrt(n)) error on this scale. Also checks shapes.
    Returns the relative error.
    """
    x = random_complex(x_shape, dtype, seed=seed)
    y = random_complex(y_shape, dtype, seed=seed + 7)
    Ax = _apply(op, x)
    AHy = op.adjoint(y)
    assert tuple(Ax.shape) == tuple(y_shape), f"forward shape {tuple(Ax.shape)} != {tuple(y_shape)}"
    assert tuple(AHy.shape) == tuple(x_shape), f"adjoint shape {tuple(AHy.shape)} != {tuple(x_shape)}"
    lhs = inner(Ax, y)
    rhs = inner(x, AHy)
    scale = float(torch.linalg.vector_norm(Ax.to(torch.complex128))
                  * torch.linalg.vector_norm(y.to(torch.complex128)))
    err = abs(lhs - rhs) / max(scale, 1e-300)
    assert err <= rtol, (f"adjoint test failed: <Ax,y>={lhs:.6g}, <x,A^H y>={rhs:.6g}, "
                         f"relative error {err:.3e} > {rtol:.1e}")
    return err


def check_normal(op: Any, x_shape: Sequence[int], dtype: torch.dtype = torch.complex128,
                 rtol: float = 1e-10, *, seed: int = 0) -> float:
    """``op.normal(x) == op.adjoint(op(x))`` for a random complex ``x``; also that the normal
    operator is Hermitian positive semi-definite on that sample (``<x, A^H A x>`` real, >= 0).

    Returns the relative error.
    """
    x = random_complex(x_shape, dtype, seed=seed)
    n = op.normal(x)
    ref = op.adjoint(_apply(op, x))
    assert tuple(n.shape) == tuple(ref.shape) == tuple(x_shape)
    err = rel_err(n, ref)
    assert err <= rtol, f"normal != adjoint(forward): relative error {err:.3e} > {rtol:.1e}"
    q = inner(x, n)
    scale = float(torch.linalg.vector_norm(x.to(torch.complex128))
                  * torch.linalg.vector_norm(n.to(torch.complex128)))
    assert abs(q.imag) <= max(rtol, 1e-12) * scale, f"<x, A^H A x> not real: {q}"
    assert q.real >= -max(rtol, 1e-12) * scale, f"<x, A^H A x> negative: {q}"
    return err


# ----------------------------------------------------------------------- explicit DFT
def grid_positions(im_size: Sequence[int]) -> np.ndarray:
    """Centred integer positions ``n - N//2`` of every voxel, shape (ndim, prod N), C order."""
    axes = [np.arange(n) - n // 2 for n in im_size]
    grids = np.meshgrid(*axes, indexing="ij")
    return np.stack([g.ravel() for g in grids]).astype(np.float64)


def dft_matrix(im_size: Sequence[int], omega: Any) -> np.ndarray:
    """Dense ``F[j, n] = exp(-i omega_j . (n - N//2))``, shape (K, prod N), complex128.

    ``omega`` is (ndim, K) in rad/voxel (numpy or torch).
    """
    om = np.asarray(omega.detach().cpu() if isinstance(omega, Tensor) else omega, dtype=np.float64)
    return np.exp(-1j * (om.T @ grid_positions(im_size)))


# Relative accuracy against the exact DFT: finufft is asked for eps=1e-6; torchkbnufft's
# default Kaiser-Bessel table (6 neighbours, 2x grid) gives about 1e-3.
DFT_TOL = {"finufft": 1e-5, "torchkbnufft": 1e-2}
# Dot-test tolerance: finufft's type 1 and type 2 are each accurate to eps, so they are
# adjoint to about eps; torchkbnufft's interpolation and its adjoint share one table.
ADJ_TOL = {"finufft": 1e-5, "torchkbnufft": 1e-5}
