"""The circulant preconditioner against a dense truth, and preconditioned CG."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import torch

from mocorecon.operators.preconditioner import circulant_eigenvalues, circulant_preconditioner
from mocorecon.operators.toeplitz import toeplitz_kernel
from mocorecon.solvers import cg


def _dense_normal(omega: np.ndarray, w: np.ndarray, N: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Dense ``F^H W F`` (V, V) with ``F[j, n] = exp(-i omega_j . (n - N//2))``, and the grid."""
    grids = np.meshgrid(*[np.arange(n) - n // 2 for n in N], indexing="ij")
    u = np.stack([g.reshape(-1) for g in grids])  # (nd, V)
    F = np.exp(-1j * omega.T @ u)
    return F.conj().T @ (w[:, None] * F), np.stack([g.reshape(-1) for g in np.meshgrid(
        *[np.arange(n) for n in N], indexing="ij")])


def test_eigenvalues_are_those_of_the_frobenius_optimal_circulant() -> None:
    """T. Chan's circulant: the average of the dense matrix along each wrapped diagonal."""
    rng = np.random.default_rng(0)
    N = (6, 5)
    omega = rng.uniform(-math.pi, math.pi, size=(2, 40))
    w = rng.uniform(0.2, 2.0, size=40)
    T, idx = _dense_normal(omega, w, N)
    V = T.shape[0]
    c = np.zeros(N, dtype=complex)
    for a, b in itertools.product(range(V), range(V)):
        j = tuple((idx[:, a] - idx[:, b]) % np.array(N))
        c[j] += T[a, b] / V
    expected = np.fft.fftn(c).real
    kern = toeplitz_kernel(torch.from_numpy(omega), N, torch.from_numpy(w), backend="finufft",
                           dtype=torch.complex128)
    got = circulant_eigenvalues(kern, N).numpy()
    assert np.allclose(got, expected, rtol=1e-6, atol=1e-6 * np.abs(expected).max())
    # and it is the best circulant: any perturbation of its eigenvalues is farther from T
    F = np.exp(-2j * np.pi * sum(np.outer(idx[d], idx[d]) / N[d] for d in range(2)))  # DFT matrix (V, V)
    circ = F.conj().T @ np.diag(expected.reshape(-1)) @ F / V
    other = F.conj().T @ np.diag(expected.reshape(-1) * 1.05) @ F / V
    assert np.linalg.norm(circ - T) < np.linalg.norm(other - T)


def test_the_preconditioner_inverts_a_circulant_system_exactly() -> None:
    """Fully sampled Cartesian positions with unit weights: T is the identity times the sample
    count, its circulant is T itself, and M^-1 (T + lam) is the identity."""
    N = (8, 6)
    ky, kx = np.meshgrid(*[2 * np.pi * (np.arange(n) - n // 2) / n for n in N], indexing="ij")
    omega = torch.from_numpy(np.stack([ky.reshape(-1), kx.reshape(-1)]))
    kern = toeplitz_kernel(omega, N, backend="finufft", dtype=torch.complex128)
    lam = 0.5
    M = circulant_preconditioner(kern, N, lam)
    x = torch.randn(*N, dtype=torch.complex128)
    assert torch.allclose(M(x * (math.prod(N) + lam)), x, atol=1e-6)


def test_preconditioned_cg_reaches_the_same_solution_in_fewer_iterations() -> None:
    """A strongly non-uniform density (radial-like, no compensation): PCG and CG solve the same
    system; PCG needs fewer iterations to the same residual."""
    from mocorecon.operators import ToeplitzNormal

    rng = np.random.default_rng(1)
    N = (24, 24)
    r = np.linspace(-math.pi, math.pi, 48, endpoint=False)
    ang = rng.uniform(0, math.pi, 60)
    omega = torch.from_numpy(np.stack([np.outer(np.cos(ang), r).reshape(-1), np.outer(np.sin(ang), r).reshape(-1)]))
    kern = toeplitz_kernel(omega, N, backend="finufft", dtype=torch.complex64)
    maps = torch.ones(1, 1, *N, dtype=torch.complex64)
    T = ToeplitzNormal(kern[None], maps)
    lam = 1e-2 * omega.shape[1]
    b = torch.randn(*N, dtype=torch.complex64)

    def A(v: torch.Tensor) -> torch.Tensor:
        return T(v) + lam * v

    plain = cg(A, b, max_iterations=300, tolerance=1e-4, stall_iterations=300)
    pre = cg(A, b, max_iterations=300, tolerance=1e-4, stall_iterations=300,
             preconditioner=circulant_preconditioner(kern, N, lam))
    assert bool(plain.converged) and bool(pre.converged)
    assert pre.iterations < 0.7 * plain.iterations, (pre.iterations, plain.iterations)
    assert torch.linalg.vector_norm(pre.x - plain.x) <= 1e-3 * torch.linalg.vector_norm(plain.x)
    assert float(torch.linalg.vector_norm(A(pre.x) - b) / torch.linalg.vector_norm(b)) <= 2e-4


def test_recon_option_and_flag_are_validated() -> None:
    from mocorecon.errors import ConfigError
    from mocorecon.reconstruction import ReconOptions

    ReconOptions(preconditioner="circulant").validate()
    with pytest.raises(ConfigError, match="preconditioner"):
        ReconOptions(preconditioner="jacobi").validate()
