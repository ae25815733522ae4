"""Conjugate gradients against dense solves of random Hermitian positive-definite systems."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from operator_checks import random_complex, rel_err

from mocorecon.operators import EncodingOperator
from mocorecon.solvers import CGResult, cg

N = 40


def _hpd(n: int, cond: float, seed: int, dtype=torch.complex128) -> torch.Tensor:
    """Q diag(lambda) Q^H with a random unitary Q and eigenvalues spread over [1, cond]."""
    Q, _ = torch.linalg.qr(random_complex((n, n), seed=seed))
    lam = torch.logspace(0, np.log10(cond), n, dtype=torch.float64)
    A = (Q * lam.to(Q.dtype)) @ Q.conj().T
    A = 0.5 * (A + A.conj().T)  # exactly Hermitian
    return A.to(dtype)


def _batched_op(A: torch.Tensor):
    """x (B, n) -> A_b x_b; counts its calls."""
    calls = []

    def op(x: torch.Tensor) -> torch.Tensor:
        calls.append(1)
        return torch.einsum("bij,bj->bi", A, x)

    op.calls = calls  # type: ignore[attr-defined]
    return op


def _true_residual(A: torch.Tensor, x: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    return torch.linalg.vector_norm(b - A @ x) / torch.linalg.vector_norm(b)


def test_solves_dense_hpd_system() -> None:
    A = _hpd(N, 50.0, seed=0)
    b = random_complex((N,), seed=1)
    res = cg(lambda v: A @ v, b, max_iterations=300, tolerance=1e-12)
    assert isinstance(res, CGResult)
    x_ref = torch.linalg.solve(A, b)
    assert rel_err(res.x, x_ref) < 1e-8
    assert bool(res.converged)
    assert res.iterations == len(res.residuals) - 1
    assert res.iterations <= 3 * N
    assert res.residuals[-1] <= 1e-12
    # the reported residual is the true one
    assert abs(float(res.residuals[-1]) - float(_true_residual(A, res.x, b))) < 1e-10


def test_residual_history() -> None:
    A = _hpd(N, 100.0, seed=2)
    b = random_complex((N,), seed=3)
    xs: list[torch.Tensor] = []
    res = cg(lambda v: A @ v, b, max_iterations=300, tolerance=1e-10,
             callback=lambda it, x, rel: xs.append(x.clone()))
    hist = np.array(res.residual_history, dtype=float)
    assert hist.shape == (res.iterations + 1,)
    assert hist[0] == pytest.approx(1.0, abs=1e-15)  # x0 = 0: r0 = b
    assert hist[-1] <= 1e-10
    assert np.all(hist[:-1] > 1e-10)  # stops at the first iterate below tolerance
    # monotone-ish: the residual never climbs far above the best one seen so far
    running_min = np.minimum.accumulate(hist)
    assert np.all(hist <= 10 * running_min)
    assert np.all(np.diff(running_min[::5]) < 0)  # and keeps making progress
    # every reported residual is ||b - A x_k|| / ||b|| for the iterate at that step
    for k, x in enumerate(xs, start=1):
        assert abs(hist[k] - float(_true_residual(A, x, b))) < 1e-8 * max(1.0, hist[k] * 1e3)


def test_callback_once_per_iteration() -> None:
    A = _hpd(N, 10.0, seed=4)
    b = random_complex((N,), seed=5)
    seen: list[tuple[int, float]] = []
    res = cg(lambda v: A @ v, b, max_iterations=100, tolerance=1e-8,
             callback=lambda it, x, rel: seen.append((it, float(rel))))
    assert [s[0] for s in seen] == list(range(1, res.iterations + 1))
    np.testing.assert_allclose([s[1] for s in seen], [float(r) for r in res.residuals[1:]])


def test_warm_start_from_the_solution_takes_no_iterations() -> None:
    A = _hpd(N, 20.0, seed=6)
    b = random_complex((N,), seed=7)
    x_ref = torch.linalg.solve(A, b)
    calls = []
    res = cg(lambda v: calls.append(1) or A @ v, b, x0=x_ref, tolerance=1e-8,
             callback=lambda *a: pytest.fail("callback called"))
    assert res.iterations == 0
    assert len(res.residuals) == 1 and float(res.residuals[0]) < 1e-8
    assert bool(res.converged)
    torch.testing.assert_close(res.x, x_ref)
    assert len(calls) == 1  # just the initial residual b - A x0
    # and the warm start is not modified in place
    x0 = x_ref.clone()
    cg(lambda v: A @ v, b, x0=x0 + 1, max_iterations=5)
    torch.testing.assert_close(x0, x_ref, rtol=0, atol=0)


def test_warm_start_residual_is_relative_to_rhs() -> None:
    A = _hpd(N, 20.0, seed=8)
    b = random_complex((N,), seed=9)
    x0 = random_complex((N,), seed=10)
    res = cg(lambda v: A @ v, b, x0=x0, max_iterations=0)
    assert res.iterations == 0
    assert float(res.residuals[0]) == pytest.approx(float(_true_residual(A, x0, b)), rel=1e-12)


def test_max_iterations_cap() -> None:
    A = _hpd(N, 1e4, seed=11)
    b = random_complex((N,), seed=12)
    calls = []
    res = cg(lambda v: calls.append(1) or A @ v, b, max_iterations=3, tolerance=1e-14)
    assert res.iterations == 3
    assert len(res.residuals) == 4
    assert not bool(res.converged)
    assert len(calls) == 3  # one operator application per iteration (x0 = 0 needs none)


def test_zero_rhs() -> None:
    A = _hpd(10, 5.0, seed=13)
    res = cg(lambda v: A @ v, torch.zeros(10, dtype=torch.complex128), max_iterations=5)
    assert res.iterations == 0
    assert bool(res.converged)
    assert torch.count_nonzero(res.x) == 0


def test_batched_systems_converge_independently() -> None:
    easy = _hpd(N, 2.0, seed=14)
    hard = _hpd(N, 1e3, seed=15)
    A = torch.stack([easy, hard])
    b = torch.stack([random_complex((N,), seed=16), random_complex((N,), seed=17)])
    tol = 1e-10
    op = _batched_op(A)
    xs: list[torch.Tensor] = []
    res = cg(op, b, max_iterations=400, tolerance=tol, batch_ndim=1,
             callback=lambda it, x, rel: xs.append(x.clone()))
    assert res.converged.shape == (2,) and bool(res.converged.all())
    for i in range(2):
        assert rel_err(res.x[i], torch.linalg.solve(A[i], b[i])) < 1e-7
    hist = torch.stack(res.residuals)  # (iterations + 1, 2)
    assert hist.shape == (res.iterations + 1, 2)
    torch.testing.assert_close(hist[0], torch.ones(2, dtype=hist.dtype))
    # iteration at which each system first met the tolerance
    n_easy = int(np.argmax(hist[:, 0].numpy() <= tol))
    n_hard = int(np.argmax(hist[:, 1].numpy() <= tol))
    assert 0 < n_easy < n_hard == res.iterations
    # each converged to tolerance on its own step sizes; the unbatched solve agrees
    single = cg(lambda v: easy @ v, b[0], max_iterations=400, tolerance=tol)
    assert single.iterations == n_easy
    torch.testing.assert_close(res.x[0], single.x, rtol=1e-10, atol=1e-12)
    # the easy system stops updating: its residual and its iterate are frozen after n_easy
    assert torch.all(hist[n_easy:, 0] == hist[n_easy, 0])
    for x in xs[n_easy:]:
        torch.testing.assert_close(x[0], xs[n_easy - 1][0], rtol=0, atol=0)
    # while the hard one kept moving
    assert not torch.equal(xs[n_easy][1], xs[-1][1])
    # flattening the history per system gives the same counts
    flat = hist.T.reshape(-1).numpy()
    assert int(np.argmax(flat[: len(hist)] <= tol)) == n_easy
    assert int(np.argmax(flat[len(hist):] <= tol)) == n_hard


def test_residual_history_layout() -> None:
    """CGResult.residual_history: plain floats; documented as one list per batch element."""
    A = torch.stack([_hpd(12, 2.0, seed=25), _hpd(12, 50.0, seed=26)])
    b = torch.stack([random_complex((12,), seed=27), random_complex((12,), seed=28)])
    res = cg(_batched_op(A), b, max_iterations=100, tolerance=1e-8, batch_ndim=1)
    single = cg(lambda v: A[0] @ v, b[0], max_iterations=100, tolerance=1e-8)
    assert single.residual_history == pytest.approx([float(r) for r in single.residuals])
    assert all(isinstance(v, float) for v in single.residual_history)
    hist = res.residual_history
    assert len(hist) == 2, f"expected one list per batch element, got {len(hist)} lists"
    for i in range(2):
        assert len(hist[i]) == res.iterations + 1
        assert hist[i] == pytest.approx([float(r[i]) for r in res.residuals])


def test_batched_with_one_zero_rhs() -> None:
    A = torch.stack([_hpd(10, 5.0, seed=18), _hpd(10, 5.0, seed=19)])
    b = torch.stack([torch.zeros(10, dtype=torch.complex128), random_complex((10,), seed=20)])
    res = cg(_batched_op(A), b, max_iterations=100, tolerance=1e-10, batch_ndim=1)
    assert bool(res.converged.all())
    assert torch.count_nonzero(res.x[0]) == 0
    assert rel_err(res.x[1], torch.linalg.solve(A[1], b[1])) < 1e-8


def test_real_spd_system() -> None:
    g = torch.Generator().manual_seed(21)
    M = torch.randn(N, N, generator=g, dtype=torch.float64)
    A = M @ M.T + N * torch.eye(N, dtype=torch.float64)
    b = torch.randn(N, generator=g, dtype=torch.float64)
    res = cg(lambda v: A @ v, b, max_iterations=200, tolerance=1e-12)
    assert res.x.dtype == torch.float64
    assert rel_err(res.x, torch.linalg.solve(A, b)) < 1e-9


def test_cg_on_encoding_normal_equations() -> None:
    """(E^H E + lambda I) x = E^H y with the Toeplitz normal operator, vs a dense solve."""
    rng = np.random.default_rng(22)
    im_size = (6, 5)
    maps = random_complex((3, *im_size), seed=23)
    omega = torch.from_numpy(rng.uniform(-np.pi, np.pi, (2, 60)))
    phi = torch.from_numpy(rng.uniform(-5, 5, 60))
    E = EncodingOperator(maps, omega, phi, backend="finufft", dtype=torch.complex128)
    y = random_complex((3, 60), seed=24)
    lam = 0.5
    rhs = E.adjoint(y)
    res = cg(lambda v: E.normal(v) + lam * v, rhs, max_iterations=200, tolerance=1e-10)
    # dense truth
    P = int(np.prod(im_size))
    basis = torch.eye(P, dtype=torch.complex128).reshape(P, *im_size)
    Emat = E(basis).reshape(P, -1).T  # (C*K, P)
    G = Emat.conj().T @ Emat + lam * torch.eye(P, dtype=torch.complex128)
    x_ref = torch.linalg.solve(G, Emat.conj().T @ y.reshape(-1)).reshape(im_size)
    assert bool(res.converged)
    assert rel_err(res.x, x_ref) < 1e-5
