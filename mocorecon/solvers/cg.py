"""Conjugate gradients for Hermitian positive-definite systems, batched and complex.

Scale-safe: the system is solved for ``b / ||b||`` (norms computed overflow-safely) and the
solution scaled back, so right-hand sides of any magnitude neither overflow nor underflow
float32 dot products. It stops at ``max_iterations``, when every relative residual is below
``tolerance``, when a residual has not decreased over ``stall_iterations`` iterations, or
(``image_tolerance``) when the image is estimated to be within that fraction of where more
iterations would take it.
"""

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


#: Slowest tail convergence assumed by the ``image_tolerance`` rule (per iteration).
_RHO_FLOOR = 0.9


def _dot(a: Tensor, b: Tensor, dims: tuple[int, ...]) -> Tensor:
    return (a.conj() * b).sum(dim=dims)


def _norm(a: Tensor, dims: tuple[int, ...]) -> Tensor:
    """Euclidean norm over ``dims`` without overflow or underflow (divided by the peak
    magnitude before squaring). Returns the batch shape."""
    peak = a.abs().amax(dim=dims) if a.numel() else a.new_zeros(a.shape[: len(a.shape) - len(dims)]).real
    safe = torch.where(peak > 0, peak, torch.ones_like(peak))
    scaled = a / safe.reshape(*safe.shape, *([1] * len(dims))).to(a.dtype)
    return torch.sqrt(_dot(scaled, scaled, dims).real) * peak


def cg(normal_op: Callable[[Tensor], Tensor], rhs: Tensor, *, x0: Tensor | None = None,
       max_iterations: int = 30, tolerance: float = 1e-6, batch_ndim: int = 0,
       stall_iterations: int = 10, image_tolerance: float | None = None,
       preconditioner: Callable[[Tensor], Tensor] | None = None,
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
    image_tolerance : float, optional
        Also stop a system when its image is estimated to be within this relative distance
        of where more iterations would take it: with update norms ``u_k = |alpha_k| ||p_k||``
        shrinking by ``rho`` per iteration (the geometric mean of the last five ratios, but
        at least :data:`_RHO_FLOOR`: CG's tail converges slowly, long after the first fast
        iterations), the remaining change is ``u_k rho / (1 - rho)``; the system stops when
        that is below ``image_tolerance * ||x_k||`` (from the fifth iteration on). Measured
        against 100-iteration references on seven validation scenarios (default lambda),
        ``0.01`` stops within 0.19-0.73% of them (README, "Stopping rule"); a floor of 0.85
        would leave one of them 1.3% away.
    stall_iterations : int
        A system also stops when the best residual of the last ``stall_iterations``
        iterations is no better than the best before them (checked from iteration
        ``2 * stall_iterations`` on: CG's residual need not fall every iteration).
    preconditioner : callable, optional
        Applies ``M^-1``, Hermitian positive definite, approximating ``A^-1`` (preconditioned
        CG; for example :func:`mocorecon.operators.preconditioner.circulant_preconditioner`).
        The stopping rules still use the true residual ``||b - A x|| / ||b||``.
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

    # Solve for b / ||b|| (any scale of b is safe in float32), scale back at the end.
    beta = _norm(rhs, dims)
    beta_safe = torch.where(beta > 0, beta, torch.ones_like(beta))
    b = rhs / expand(beta_safe).to(rhs.dtype)

    def unscale(v: Tensor) -> Tensor:
        return v * expand(beta_safe).to(v.dtype)

    x = torch.zeros_like(b) if x0 is None else x0.clone().to(b.dtype) / expand(beta_safe).to(b.dtype)
    r = b - normal_op(x) if x0 is not None else b.clone()
    b_norm = torch.sqrt(_dot(b, b, dims).real).clamp_min(torch.finfo(b.real.dtype).tiny)
    M = preconditioner if preconditioner is not None else (lambda v: v)
    z = M(r) if preconditioner is not None else r
    p = z.clone()
    rs = _dot(r, z, dims).real  # r^H M^-1 r
    rr = _dot(r, r, dims).real if preconditioner is not None else rs
    rel = torch.sqrt(rr) / b_norm
    residuals = [rel.detach()]
    active = (rel > tolerance) & (beta > 0)
    updates: list[Tensor] = []
    it = 0
    while it < max_iterations and bool(active.any()):
        Ap = normal_op(p)
        pAp = _dot(p, Ap, dims).real
        alpha = torch.where(active & (pAp > 0), rs / torch.where(pAp > 0, pAp, torch.ones_like(pAp)),
                            torch.zeros_like(rs))
        x = x + expand(alpha).to(x.dtype) * p
        if image_tolerance is not None:
            updates.append(alpha.abs() * _norm(p, dims))
        r = r - expand(alpha).to(r.dtype) * Ap
        z = M(r) if preconditioner is not None else r
        rs_new = _dot(r, z, dims).real
        beta_cg = torch.where(active, rs_new / torch.where(rs > 0, rs, torch.ones_like(rs)),
                              torch.zeros_like(rs))
        p = torch.where(expand(active), z + expand(beta_cg).to(r.dtype) * p, p)
        rs = torch.where(active, rs_new, rs)
        rr_new = _dot(r, r, dims).real if preconditioner is not None else rs_new
        rr = torch.where(active, rr_new, rr)
        rel = torch.sqrt(rr) / b_norm
        residuals.append(rel.detach())
        stalled = torch.zeros_like(active)
        if it + 1 >= 2 * stall_iterations:  # the last window's best is no better than before it
            hist = torch.stack(residuals)
            stalled = hist[-stall_iterations:].amin(0) >= hist[:-stall_iterations].amin(0)
        done = torch.zeros_like(active)
        if image_tolerance is not None and len(updates) >= 5:
            u = torch.stack(updates[-6:])  # (<= 6, *batch)
            ratios = (u[1:] / u[:-1].clamp_min(1e-300)).clamp(1e-6, 0.999)
            rho = torch.exp(torch.log(ratios).mean(0)).clamp_min(_RHO_FLOOR)
            remaining = u[-1] * rho / (1 - rho)
            done = remaining <= image_tolerance * _norm(x, dims)
        active = active & (rel > tolerance) & ~stalled & (pAp > 0) & ~done
        it += 1
        if callback is not None:
            callback(it, unscale(x), rel)
    converged = rel <= tolerance
    return CGResult(x=unscale(x), iterations=it, residuals=residuals, converged=converged)
