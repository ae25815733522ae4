"""Conjugate gradients for Hermitian positive-definite systems, batched and complex."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import torch
from torch import Tensor

__all__ = ["cg", "CGResult"]


@dataclass
class CGResult:
    """Outcome of :func:`cg`.

    Attributes
    ----------
    x : Tensor
        Solution, shape of ``rhs``.
    iterations : int
        Iterations run (the largest over the batch).
    residuals : list of Tensor
        Relative residual ``||b - A x|| / ||b||`` per iteration (index 0 = start), each of
        shape ``batch_shape``.
    converged : Tensor of bool, shape ``batch_shape``
    """

    x: Tensor
    iterations: int
    residuals: list[Tensor] = field(default_factory=list)
    converged: Tensor | None = None

    @property
    def residual_history(self) -> list[list[float]] | list[float]:
        """Residuals as plain floats (one list per batch element when batched)."""
        hist = torch.stack(self.residuals).cpu().movedim(0, -1)
        return hist.tolist()


def _dot(a: Tensor, b: Tensor, dims: tuple[int, ...]) -> Tensor:
    return (a.conj() * b).sum(dim=dims)


def cg(normal_op: Callable[[Tensor], Tensor], rhs: Tensor, *, x0: Tensor | None = None,
       max_iterations: int = 30, tolerance: float = 1e-6, batch_ndim: int = 0,
       callback: Callable[[int, Tensor, Tensor], None] | None = None) -> CGResult:
    """Solve ``A x = b`` for Hermitian positive-definite ``A`` by conjugate gradients.

    Parameters
    ----------
    normal_op : callable
        Applies ``A`` (for example ``x -> E^H E x + lambda x``).
    rhs : Tensor
        ``b``; its first ``batch_ndim`` axes index independent systems.
    x0 : Tensor, optional
        Warm start (default zeros).
    max_iterations : int
        Iteration cap.
    tolerance : float
        Stop when every system's relative residual ``||r|| / ||b||`` is below this.
    batch_ndim : int
        Number of leading batch axes. Each system gets its own step sizes and stops
        updating once converged.
    callback : callable, optional
        Called as ``callback(iteration, x, relative_residual)`` after every iteration.

    Returns
    -------
    CGResult
    """
    dims = tuple(range(batch_ndim, rhs.ndim))
    bshape = rhs.shape[:batch_ndim]

    def expand(v: Tensor) -> Tensor:
        return v.reshape(*bshape, *([1] * (rhs.ndim - batch_ndim)))

    x = torch.zeros_like(rhs) if x0 is None else x0.clone().to(rhs.dtype)
    r = rhs - normal_op(x) if x0 is not None else rhs.clone()
    b_norm = torch.sqrt(_dot(rhs, rhs, dims).real).clamp_min(torch.finfo(rhs.real.dtype).tiny)
    p = r.clone()
    rs = _dot(r, r, dims).real
    rel = torch.sqrt(rs) / b_norm
    residuals = [rel.detach()]
    active = rel > tolerance
    it = 0
    while it < max_iterations and bool(active.any()):
        Ap = normal_op(p)
        pAp = _dot(p, Ap, dims).real
        alpha = torch.where(active & (pAp > 0), rs / torch.where(pAp > 0, pAp, torch.ones_like(pAp)),
                            torch.zeros_like(rs))
        x = x + expand(alpha).to(x.dtype) * p
        r = r - expand(alpha).to(r.dtype) * Ap
        rs_new = _dot(r, r, dims).real
        beta = torch.where(active, rs_new / torch.where(rs > 0, rs, torch.ones_like(rs)),
                           torch.zeros_like(rs))
        p = torch.where(expand(active), r + expand(beta).to(r.dtype) * p, p)
        rs = torch.where(active, rs_new, rs)
        rel = torch.sqrt(rs) / b_norm
        residuals.append(rel.detach())
        active = active & (rel > tolerance)
        it += 1
        if callback is not None:
            callback(it, x, rel)
    return CGResult(x=x, iterations=it, residuals=residuals, converged=~active)
