"""Toeplitz normal operator against dense F^H W F (explicit DFT) and against a NUFFT pair."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from operator_checks import check_adjoint, dft_matrix, random_complex, rel_err

from mocorecon.operators import EncodingOperator, ToeplitzNormal, available_backends, toeplitz_kernel

CPU_BACKENDS = available_backends("cpu")
DENSE_TOL = {"finufft": 1e-5, "torchkbnufft": 1e-2}


def _omega(ndim: int, K: int, seed: int) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    return torch.from_numpy(rng.uniform(-np.pi, np.pi, (ndim, K)))


# ------------------------------------------------------------------ kernel vs dense F^H W F
@pytest.mark.parametrize("backend", CPU_BACKENDS)
@pytest.mark.parametrize("im_size", [(6, 5), (5, 4)], ids=["6x5", "5x4"])
def test_toeplitz_matches_dense_normal_matrix(backend: str, im_size: tuple[int, int]) -> None:
    K = 40
    omega = _omega(2, K, 3)
    w = torch.from_numpy(np.random.default_rng(4).uniform(0.2, 2.0, K))
    F = dft_matrix(im_size, omega)
    G = F.conj().T @ (w.numpy()[:, None] * F)  # dense F^H W F, (prod N, prod N)

    kern = toeplitz_kernel(omega, im_size, w, backend=backend, dtype=torch.complex128)
    assert kern.shape == tuple(2 * n for n in im_size)
    T = ToeplitzNormal(kern[None], torch.ones((1, 1, *im_size), dtype=torch.complex128))
    # apply to every basis vector at once: the operator's matrix, column by column
    P = int(np.prod(im_size))
    basis = torch.eye(P, dtype=torch.complex128).reshape(P, *im_size)
    M = T(basis).reshape(P, P).T.numpy()
    assert rel_err(M, G) < DENSE_TOL[backend]
    # unweighted kernel
    kern1 = toeplitz_kernel(omega, im_size, backend=backend, dtype=torch.complex128)
    T1 = ToeplitzNormal(kern1[None], torch.ones((1, 1, *im_size), dtype=torch.complex128))
    x = random_complex(im_size, seed=5)
    ref = (F.conj().T @ (F @ x.numpy().ravel())).reshape(im_size)
    assert rel_err(T1(x), ref) < DENSE_TOL[backend]


def test_toeplitz_with_coils_and_states_matches_dense() -> None:
    """sum_s sum_c C_sc^H F_s^H F_s C_sc on a tiny 2D grid, coil chunking irrelevant."""
    im_size = (5, 6)
    S, C = 2, 3
    omegas = [_omega(2, 30, 6), _omega(2, 20, 7)]
    maps = random_complex((S, C, *im_size), seed=8)
    kernels = torch.stack([toeplitz_kernel(o, im_size, backend="finufft", dtype=torch.complex128)
                           for o in omegas])
    x = random_complex((2, *im_size), seed=9)  # with a batch axis
    ref = np.zeros((2, int(np.prod(im_size))), dtype=np.complex128)
    for s in range(S):
        F = dft_matrix(im_size, omegas[s])
        for c in range(C):
            m = maps[s, c].numpy().ravel()
            ref += (m.conj()[:, None] * (F.conj().T @ (F @ (m[:, None] * x.reshape(2, -1).numpy().T)))).T
    ref = ref.reshape(2, *im_size)
    for chunk in (1, 2, 8):
        T = ToeplitzNormal(kernels, maps, coil_chunk=chunk)
        out = T(x)
        assert out.shape == (2, *im_size)
        assert rel_err(out, ref) < 1e-5
    # Hermitian (self-adjoint) operator
    check_adjoint(ToeplitzNormal(kernels, maps), im_size, im_size, torch.complex128, 1e-12)


# -------------------------------------------------------- EncodingOperator: Toeplitz vs pair
def _encoding_case(im_size: tuple[int, ...], C: int, S: int, K: int, seed: int):
    rng = np.random.default_rng(seed)
    nd = len(im_size)
    maps = torch.from_numpy(rng.standard_normal((S, C, *im_size))
                            + 1j * rng.standard_normal((S, C, *im_size)))
    omega = torch.from_numpy(rng.uniform(-np.pi, np.pi, (nd, K)))
    phi = torch.from_numpy(rng.uniform(-20, 20, K))
    state = torch.from_numpy(rng.integers(0, S, K)) if S > 1 else None
    if S == 1:
        maps = maps[0]
    return maps, omega, phi, state


CASES = [
    ((12, 10), 3, 1), ((11, 9), 4, 2),  # 2D, odd/even, one or two motion states
    ((6, 5, 4), 2, 1), ((5, 6, 4), 3, 2),  # 3D
]


@pytest.mark.parametrize("dtype", [torch.complex128, torch.complex64], ids=["c128", "c64"])
@pytest.mark.parametrize(("im_size", "C", "S"), CASES,
                         ids=["2d-1state", "2d-2states", "3d-1state", "3d-2states"])
def test_encoding_toeplitz_normal_equals_nufft_pair(im_size, C, S, dtype) -> None:
    maps, omega, phi, state = _encoding_case(im_size, C, S, 150, seed=sum(im_size) + S)
    kw = dict(state=state, backend="finufft", dtype=dtype)
    Et = EncodingOperator(maps, omega, phi, toeplitz=True, **kw)
    En = EncodingOperator(maps, omega, phi, toeplitz=False, **kw)
    x = random_complex((2, *im_size), dtype, seed=10)
    out = Et.normal(x)
    ref = En.adjoint(En(x))
    assert out.shape == (2, *im_size) and out.dtype == dtype
    assert rel_err(out, ref) < 1e-4
    # the phases cancel: the normal operator does not depend on them
    E0 = EncodingOperator(maps, omega, None, toeplitz=False, **kw)
    assert rel_err(E0.adjoint(E0(x)), ref) < 1e-5
    # the kernel is cached: a second application gives the same answer
    assert Et.toeplitz_normal() is Et.toeplitz_normal()
    torch.testing.assert_close(Et.normal(x), out)


def test_encoding_toeplitz_normal_dense_truth_with_states() -> None:
    """Toeplitz normal vs the explicit dense sum_j over states/coils, phases included."""
    im_size = (6, 5)
    maps, omega, phi, state = _encoding_case(im_size, 2, 2, 50, seed=11)
    x = random_complex(im_size, seed=12)
    ref = np.zeros(int(np.prod(im_size)), dtype=np.complex128)
    F = dft_matrix(im_size, omega)
    ph = np.exp(-1j * phi.numpy())
    for s in range(2):
        sel = state.numpy() == s
        Fs = ph[sel, None] * F[sel]
        for c in range(2):
            m = maps[s, c].numpy().ravel()
            ref += m.conj() * (Fs.conj().T @ (Fs @ (m * x.numpy().ravel())))
    for backend in CPU_BACKENDS:
        E = EncodingOperator(maps, omega, phi, state=state, backend=backend, dtype=torch.complex128)
        assert rel_err(E.normal(x), ref.reshape(im_size)) < DENSE_TOL[backend]


@pytest.mark.skipif("finufft" not in CPU_BACKENDS, reason="finufft not installed")
def test_state_kernels_side_by_side_are_each_states_own_kernel() -> None:
    """With several motion states, finufft's kernels are computed one state per thread: each is
    bit for bit the kernel of that state's samples alone (and its weights), in state order."""
    rng = np.random.default_rng(8)
    K, S, N = 3000, 3, (10, 8, 6)
    omega = torch.from_numpy(rng.uniform(-np.pi, np.pi, (3, K)))
    state = torch.from_numpy(rng.integers(0, S, K))
    w = torch.from_numpy(rng.uniform(0.2, 2.0, K))
    maps = torch.ones(S, 1, *N, dtype=torch.complex64)
    op = EncodingOperator(maps, omega, state=state, backend="finufft", weights=w)
    kernels = op.toeplitz_normal().kernels
    for s in range(S):
        sel = state == s
        own = toeplitz_kernel(omega[:, sel], N, w[sel].float(), backend="finufft", dtype=torch.complex64)
        assert torch.equal(kernels[s], own)
