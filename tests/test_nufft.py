"""NUFFT backends against an explicit DFT written here (independent truth), and each other."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from operator_checks import (
    ADJ_TOL,
    DFT_TOL,
    check_adjoint,
    check_linearity,
    check_normal,
    dft_matrix,
    random_complex,
    rel_err,
)

from mocorecon.errors import ConfigError
from mocorecon.operators import NUFFT, available_backends, resolve_backend

CPU_BACKENDS = available_backends("cpu")

SIZES_2D = [(12, 10), (11, 9), (9, 12)]
SIZES_3D = [(8, 6, 10), (7, 6, 5)]
DTYPES = [torch.complex128, torch.complex64]


def _omega(ndim: int, K: int, seed: int) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    return torch.from_numpy(rng.uniform(-np.pi, np.pi, (ndim, K)))


def test_cpu_backends_installed() -> None:
    assert "finufft" in CPU_BACKENDS
    assert "torchkbnufft" in CPU_BACKENDS
    assert CPU_BACKENDS[0] == "finufft"  # fastest first
    assert resolve_backend("auto", "cpu") == "finufft"


def test_resolve_backend_unknown_raises_config_error() -> None:
    with pytest.raises(ConfigError, match="nope"):
        resolve_backend("nope")
    with pytest.raises(ConfigError):
        NUFFT((4, 4), _omega(2, 3, 0), backend="nope")


def test_resolve_backend_cufinufft_on_cpu_is_config_error() -> None:
    with pytest.raises(ConfigError, match="not available"):
        resolve_backend("cufinufft", "cpu")


def test_omega_shape_checked() -> None:
    with pytest.raises(ValueError, match="omega"):
        NUFFT((4, 4), _omega(3, 5, 0), backend="finufft")
    with pytest.raises(ValueError, match="omega"):
        NUFFT((4, 4), torch.zeros(5), backend="finufft")


@pytest.mark.parametrize("backend", CPU_BACKENDS)
@pytest.mark.parametrize("dtype", DTYPES, ids=["c128", "c64"])
@pytest.mark.parametrize("im_size", SIZES_2D + SIZES_3D, ids=lambda s: "x".join(map(str, s)))
def test_forward_and_adjoint_match_explicit_dft(backend: str, dtype: torch.dtype,
                                                im_size: tuple[int, ...]) -> None:
    K = 60
    omega = _omega(len(im_size), K, seed=sum(im_size))
    F = dft_matrix(im_size, omega)  # (K, prod N)
    op = NUFFT(im_size, omega, backend=backend, dtype=dtype)
    x = random_complex(im_size, dtype, seed=1)
    y = random_complex((K,), dtype, seed=2)

    y_op = op(x)
    assert y_op.shape == (K,) and y_op.dtype == dtype
    y_ref = F @ x.to(torch.complex128).numpy().ravel()
    assert rel_err(y_op, y_ref) < DFT_TOL[backend]

    x_op = op.adjoint(y)
    assert x_op.shape == im_size and x_op.dtype == dtype
    x_ref = (F.conj().T @ y.to(torch.complex128).numpy()).reshape(im_size)
    assert rel_err(x_op, x_ref) < DFT_TOL[backend]


@pytest.mark.skipif("finufft" not in CPU_BACKENDS, reason="finufft not installed")
@pytest.mark.parametrize("eps", [1e-6, 1e-9])
@pytest.mark.parametrize("estimate", [True, False], ids=["floor_estimated", "floor_found_by_retrying"])
def test_finufft_tolerance_below_its_floor_runs_at_the_floor(eps: float, estimate: bool, capfd: Any,
                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    """complex64 on a 64-point side: eps 1e-6 (the default) and 1e-9 are below finufft's
    round-off floor there (about 3e-6). finufft >= 2.6 refuses such a plan; the NUFFT asks for
    the floor instead (estimated up front, so finufft prints nothing; or, without the estimate,
    found by loosening the tolerance until finufft takes it) and is as accurate as float32
    allows."""
    import mocorecon.operators.nufft as nufft_module

    if not estimate:
        monkeypatch.setattr(nufft_module, "_F32_FLOOR_PER_MODE", 0.0)
    im_size = (64, 4, 3)
    omega = _omega(3, 40, seed=7)
    for upsampfac in (None, 1.25):
        op = NUFFT(im_size, omega, backend="finufft", dtype=torch.complex64, eps=eps, upsampfac=upsampfac)
        x = random_complex(im_size, torch.complex64, seed=4)
        y_ref = dft_matrix(im_size, omega) @ x.to(torch.complex128).numpy().ravel()
        assert rel_err(op(x), y_ref) < 1e-4
        y = random_complex((40,), torch.complex64, seed=5)
        x_ref = (dft_matrix(im_size, omega).conj().T @ y.to(torch.complex128).numpy()).reshape(im_size)
        assert rel_err(op.adjoint(y), x_ref) < 1e-4
    if estimate:
        assert "check_sigma" not in capfd.readouterr().err


@pytest.mark.parametrize("backend", CPU_BACKENDS)
def test_samples_on_the_box_edge(backend: str) -> None:
    """omega = -pi and +pi exactly (the edge of the box, kept by the pipeline)."""
    im_size = (8, 7)
    omega = torch.tensor([[-np.pi, np.pi, 0.0, np.pi, -np.pi],
                          [0.0, np.pi, -np.pi, -np.pi, 0.5]], dtype=torch.float64)
    op = NUFFT(im_size, omega, backend=backend, dtype=torch.complex128)
    x = random_complex(im_size, seed=3)
    y_ref = dft_matrix(im_size, omega) @ x.numpy().ravel()
    assert rel_err(op(x), y_ref) < DFT_TOL[backend]


@pytest.mark.parametrize("backend", CPU_BACKENDS)
@pytest.mark.parametrize("im_size", [(12, 10), (6, 5, 4)], ids=["2d", "3d"])
def test_adjointness_and_normal(backend: str, im_size: tuple[int, ...]) -> None:
    K = 40
    op = NUFFT(im_size, _omega(len(im_size), K, 5), backend=backend, dtype=torch.complex128)
    check_linearity(op, im_size)
    check_adjoint(op, im_size, (K,), torch.complex128, ADJ_TOL[backend])
    check_adjoint(op.H, (K,), im_size, torch.complex128, ADJ_TOL[backend], seed=3)
    check_normal(op, im_size, torch.complex128, 1e-12)
    # complex64 too, with a single-precision tolerance
    op32 = NUFFT(im_size, _omega(len(im_size), K, 5), backend=backend, dtype=torch.complex64)
    check_adjoint(op32, im_size, (K,), torch.complex64, 1e-4)


@settings(max_examples=10, deadline=None)
@given(n0=st.integers(2, 9), n1=st.integers(2, 9), n2=st.one_of(st.none(), st.integers(2, 5)),
       K=st.integers(1, 30), seed=st.integers(0, 2**16))
def test_finufft_adjointness_random_shapes(n0: int, n1: int, n2: int | None, K: int,
                                           seed: int) -> None:
    im_size = (n0, n1) if n2 is None else (n0, n1, n2)
    omega = _omega(len(im_size), K, seed)
    op = NUFFT(im_size, omega, backend="finufft", dtype=torch.complex128)
    check_adjoint(op, (2, *im_size), (2, K), torch.complex128, 1e-5, seed=seed)
    # and against the explicit DFT
    x = random_complex(im_size, seed=seed)
    assert rel_err(op(x), dft_matrix(im_size, omega) @ x.numpy().ravel()) < 1e-5


@pytest.mark.parametrize("dtype", DTYPES, ids=["c128", "c64"])
@pytest.mark.parametrize("im_size", [(12, 10), (8, 6, 10)], ids=["2d", "3d"])
def test_backends_have_the_same_scaling(dtype: torch.dtype, im_size: tuple[int, ...]) -> None:
    K = 50
    omega = _omega(len(im_size), K, 11)
    a = NUFFT(im_size, omega, backend="finufft", dtype=dtype)
    b = NUFFT(im_size, omega, backend="torchkbnufft", dtype=dtype)
    x = random_complex(im_size, dtype, seed=4)
    y = random_complex((K,), dtype, seed=5)
    ya, yb = a(x), b(x)
    xa, xb = a.adjoint(y), b.adjoint(y)
    assert rel_err(yb, ya) < 1e-2
    assert rel_err(xb, xa) < 1e-2
    # the scale factor itself (a scaled backend would be consistent in direction only)
    ratio = float(torch.linalg.vector_norm(yb) / torch.linalg.vector_norm(ya))
    assert abs(ratio - 1) < 1e-2
    ratio = float(torch.linalg.vector_norm(xb) / torch.linalg.vector_norm(xa))
    assert abs(ratio - 1) < 1e-2


@pytest.mark.parametrize("backend", CPU_BACKENDS)
@pytest.mark.parametrize("im_size", [(6, 5), (4, 5, 3)], ids=["2d", "3d"])
def test_leading_batch_dimensions(backend: str, im_size: tuple[int, ...]) -> None:
    K = 25
    omega = _omega(len(im_size), K, 8)
    op = NUFFT(im_size, omega, backend=backend, dtype=torch.complex128)
    x = random_complex((2, 3, *im_size), seed=6)
    y = random_complex((2, 3, K), seed=7)
    Y = op(x)
    X = op.adjoint(y)
    assert Y.shape == (2, 3, K)
    assert X.shape == (2, 3, *im_size)
    # each batch element is its own transform (no mixing between them)
    F = dft_matrix(im_size, omega)
    Y_ref = (F @ x.reshape(6, -1).numpy().T).T.reshape(2, 3, K)
    X_ref = (F.conj().T @ y.reshape(6, K).numpy().T).T.reshape(2, 3, *im_size)
    assert rel_err(Y, Y_ref) < DFT_TOL[backend]
    assert rel_err(X, X_ref) < DFT_TOL[backend]
    torch.testing.assert_close(Y[1, 2], op(x[1, 2]), rtol=1e-10, atol=1e-10)
    torch.testing.assert_close(X[1, 2], op.adjoint(y[1, 2]), rtol=1e-10, atol=1e-10)
    check_adjoint(op, (2, 3, *im_size), (2, 3, K), torch.complex128, ADJ_TOL[backend])


@pytest.mark.parametrize("backend", CPU_BACKENDS)
def test_gradient_of_data_energy_is_two_AHAx(backend: str) -> None:
    """d/dx* of sum |A x|^2 is 2 A^H A x (PyTorch's convention for real losses)."""
    im_size = (6, 5)
    K = 30
    omega = _omega(2, K, 9)
    op = NUFFT(im_size, omega, backend=backend, dtype=torch.complex128)
    x = random_complex(im_size, seed=8).requires_grad_(True)
    loss = op(x).abs().square().sum()
    (grad,) = torch.autograd.grad(loss, x)
    with torch.no_grad():
        expected = 2 * op.adjoint(op(x))
    torch.testing.assert_close(grad, expected, rtol=1e-10, atol=1e-10)
    F = dft_matrix(im_size, omega)
    dense = 2 * (F.conj().T @ (F @ x.detach().numpy().ravel())).reshape(im_size)
    assert rel_err(grad, dense) < DFT_TOL[backend]


@pytest.mark.parametrize("backend", CPU_BACKENDS)
def test_gradient_through_adjoint(backend: str) -> None:
    """d/dy* of sum |A^H y|^2 is 2 A A^H y: the adjoint's backward is the forward."""
    im_size = (5, 6)
    K = 20
    op = NUFFT(im_size, _omega(2, K, 10), backend=backend, dtype=torch.complex128)
    y = random_complex((K,), seed=9).requires_grad_(True)
    (grad,) = torch.autograd.grad(op.adjoint(y).abs().square().sum(), y)
    with torch.no_grad():
        expected = 2 * op(op.adjoint(y))
    torch.testing.assert_close(grad, expected, rtol=1e-10, atol=1e-10)


def test_finufft_gradcheck() -> None:
    im_size = (3, 2)
    omega = _omega(2, 4, 12)
    op = NUFFT(im_size, omega, backend="finufft", dtype=torch.complex128, eps=1e-12)
    x = random_complex(im_size, seed=10).requires_grad_(True)
    y = random_complex((4,), seed=11).requires_grad_(True)
    # full Jacobian for the forward, a random projection (fast mode) for the adjoint
    assert torch.autograd.gradcheck(op.forward, (x,), eps=1e-6, atol=1e-7, rtol=1e-6)
    assert torch.autograd.gradcheck(op.adjoint, (y,), eps=1e-6, atol=1e-7, rtol=1e-6,
                                    fast_mode=True)


@pytest.mark.parametrize("backend", CPU_BACKENDS)
def test_real_input_is_promoted(backend: str) -> None:
    im_size = (6, 6)
    omega = _omega(2, 10, 13)
    op = NUFFT(im_size, omega, backend=backend, dtype=torch.complex128)
    x = torch.randn(im_size, dtype=torch.float64)
    y = op(x)
    assert y.dtype == torch.complex128
    assert rel_err(y, dft_matrix(im_size, omega) @ x.numpy().ravel()) < DFT_TOL[backend]


@pytest.mark.parametrize("backend", CPU_BACKENDS)
def test_zero_samples(backend: str) -> None:
    """An empty sample set (a motion state whose samples were all dropped) is a valid operator:
    the forward gives an empty vector, the adjoint gives zeros."""
    im_size = (6, 5)
    op = NUFFT(im_size, torch.zeros(2, 0, dtype=torch.float64), backend=backend,
               dtype=torch.complex128)
    x = random_complex((3, *im_size), seed=12)
    assert op(x).shape == (3, 0)
    out = op.adjoint(torch.zeros(3, 0, dtype=torch.complex128))
    assert out.shape == (3, *im_size)
    assert torch.count_nonzero(out) == 0


@pytest.mark.skipif("finufft" not in available_backends("cpu"), reason="finufft not installed")
def test_finufft_batched_adjoint_is_deterministic_and_equals_single_transforms() -> None:
    """A batch of type-1 transforms large enough for threads: two runs give the same bytes,
    each transform the same bytes as on its own (finufft 2.6 spreads a batch with all threads,
    which is not deterministic; mocorecon runs single-threaded plans side by side instead)."""
    g = torch.Generator().manual_seed(4)
    omega = (torch.rand(3, 40000, generator=g, dtype=torch.float64) * 2 - 1) * math.pi
    y = torch.randn(5, 40000, dtype=torch.complex64, generator=g)
    N = (32, 32, 24)  # 40000 x 24576 points and modes: above the single-thread threshold
    a = NUFFT(N, omega, backend="finufft", eps=1e-4).adjoint(y)
    b = NUFFT(N, omega, backend="finufft", eps=1e-4).adjoint(y)
    assert torch.equal(a, b)
    for i in (0, 3, 4):
        assert torch.equal(a[i], NUFFT(N, omega, backend="finufft", eps=1e-4).adjoint(y[i:i + 1])[0])
