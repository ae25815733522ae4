"""Augmented SENSE encoding against explicit DFTs and the Fourier shift/rotation theorems.

Conventions (DESIGN sections 3 and 4): voxel ``n`` sits at ``u = (n - N//2) dv`` (axis 0 read
= x, axis 1 phase = y, axis 2 slice = z); a point at ``u0`` at ``t_ref`` is at ``B u0`` at time
``t``, so the moved object is ``m_t(u) = m0(B^-1 u)`` and its data are
``s(k) = exp(-i d.k) FT(m0)(R^T k)``. The operator samples the reference object at the rotated
positions ``R^T k`` and applies ``exp(-i phi)`` with ``phi = d.k``.
"""

from __future__ import annotations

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

from mocorecon import Transform
from mocorecon.kspace import augment_kspace, cartesian_kspace, grid_box_mask, to_rad_per_voxel
from mocorecon.operators import CartesianSenseOp, EncodingOperator, available_backends, fftc, ifftc

CPU_BACKENDS = available_backends("cpu")


def _case(im_size, C, S, K, seed, with_phase=True):
    rng = np.random.default_rng(seed)
    maps = torch.from_numpy(rng.standard_normal((S, C, *im_size))
                            + 1j * rng.standard_normal((S, C, *im_size)))
    omega = torch.from_numpy(rng.uniform(-np.pi, np.pi, (len(im_size), K)))
    phi = torch.from_numpy(rng.uniform(-10, 10, K)) if with_phase else None
    state = torch.from_numpy(rng.integers(0, S, K)) if S > 1 else None
    return (maps if S > 1 else maps[0]), omega, phi, state


def _dense_encoding(maps, omega, phi, state, x):
    """y[c, j] = exp(-i phi_j) sum_n C_{s(j), c}[n] x[n] exp(-i omega_j . (n - N//2))."""
    maps = maps.numpy()
    if maps.ndim == omega.shape[0] + 1:
        maps = maps[None]
    S, C = maps.shape[:2]
    K = omega.shape[1]
    F = dft_matrix(maps.shape[2:], omega)
    st_ = np.zeros(K, dtype=int) if state is None else state.numpy()
    y = np.zeros((C, K), dtype=np.complex128)
    for j in range(K):
        y[:, j] = (maps[st_[j]].reshape(C, -1) * x.numpy().ravel()) @ F[j]
    if phi is not None:
        y = y * np.exp(-1j * phi.numpy())
    return y


# --------------------------------------------------------------------- against dense truth
@pytest.mark.parametrize("backend", CPU_BACKENDS)
@pytest.mark.parametrize(("im_size", "S", "with_phase"),
                         [((8, 7), 1, False), ((8, 7), 2, True), ((5, 4, 6), 1, True),
                          ((5, 4, 6), 2, True)],
                         ids=["2d", "2d-motion", "3d-phase", "3d-motion"])
def test_encoding_matches_dense_model(backend, im_size, S, with_phase) -> None:
    C, K = 3, 40
    maps, omega, phi, state = _case(im_size, C, S, K, seed=len(im_size) + S, with_phase=with_phase)
    E = EncodingOperator(maps, omega, phi, state=state, backend=backend, dtype=torch.complex128)
    x = random_complex(im_size, seed=1)
    y = E(x)
    assert y.shape == (C, K)
    y_ref = _dense_encoding(maps, omega, phi, state, x)
    assert rel_err(y, y_ref) < DFT_TOL[backend]
    # adjoint against the dense adjoint, by the dot test on the dense side
    v = random_complex((C, K), seed=2)
    lhs = np.vdot(y_ref, v.numpy())
    rhs = np.vdot(x.numpy(), E.adjoint(v).numpy())
    assert abs(lhs - rhs) / (np.linalg.norm(y_ref) * np.linalg.norm(v.numpy())) < DFT_TOL[backend]


@pytest.mark.parametrize("backend", CPU_BACKENDS)
@pytest.mark.parametrize(("im_size", "S", "with_phase"),
                         [((8, 7), 1, False), ((8, 7), 2, True), ((5, 4, 6), 1, False),
                          ((5, 4, 6), 2, True)],
                         ids=["2d", "2d-motion", "3d", "3d-motion"])
def test_encoding_adjointness(backend, im_size, S, with_phase) -> None:
    C, K = 2, 50
    maps, omega, phi, state = _case(im_size, C, S, K, seed=7, with_phase=with_phase)
    E = EncodingOperator(maps, omega, phi, state=state, backend=backend, dtype=torch.complex128,
                         toeplitz=False)
    check_linearity(E, im_size)
    check_adjoint(E, im_size, (C, K), torch.complex128, ADJ_TOL[backend])
    check_adjoint(E, (2, *im_size), (2, C, K), torch.complex128, ADJ_TOL[backend], seed=4)
    check_normal(E, im_size, torch.complex128, 1e-12)
    Et = EncodingOperator(maps, omega, phi, state=state, backend=backend, dtype=torch.complex128)
    check_normal(Et, im_size, torch.complex128, 1e-2 if backend == "torchkbnufft" else 1e-5)


@settings(max_examples=10, deadline=None)
@given(n0=st.integers(2, 8), n1=st.integers(2, 8), three_d=st.booleans(), C=st.integers(1, 3),
       S=st.integers(1, 3), K=st.integers(1, 40), seed=st.integers(0, 2**16))
def test_encoding_adjointness_random_shapes(n0, n1, three_d, C, S, K, seed) -> None:
    im_size = (n0, n1, 3) if three_d else (n0, n1)
    rng = np.random.default_rng(seed)
    maps = torch.from_numpy(rng.standard_normal((S, C, *im_size)) + 0j)
    omega = torch.from_numpy(rng.uniform(-np.pi, np.pi, (len(im_size), K)))
    phi = torch.from_numpy(rng.uniform(-5, 5, K))
    # every state has at least one sample (the empty-state case has its own test)
    S = min(S, K)
    maps = maps[:S]
    state = torch.from_numpy(rng.permutation(np.concatenate([np.arange(S), rng.integers(0, S, K - S)])))
    E = EncodingOperator(maps, omega, phi, state=state, backend="finufft", dtype=torch.complex128,
                         toeplitz=False)
    check_adjoint(E, im_size, (C, K), torch.complex128, 1e-5, seed=seed)


def test_encoding_with_empty_motion_state() -> None:
    """A motion state with no samples (e.g. all of them dropped outside the k-space box) must
    contribute nothing rather than crash."""
    im_size = (6, 5)
    maps, omega, phi, _ = _case(im_size, 2, 3, 20, seed=3)
    state = torch.from_numpy(np.random.default_rng(3).integers(0, 2, 20))  # state 2 is empty
    E = EncodingOperator(maps, omega, phi, state=state, backend="finufft", dtype=torch.complex128)
    x = random_complex(im_size, seed=5)
    y = E(x)
    assert rel_err(y, _dense_encoding(maps, omega, phi, state, x)) < 1e-5
    check_adjoint(E, im_size, (2, 20), torch.complex128, 1e-5)
    # relative to the whole vector (finufft's eps is a norm-wise accuracy, not an elementwise one)
    assert rel_err(E.normal(x), E.adjoint(y)) < 1e-5


def test_phase_gradient_flows() -> None:
    """PhaseOp: d/dphi_j |exp(-i phi_j) a_j - v_j|^2 = 2 Re(conj(r_j) (-i) exp(-i phi_j) a_j)."""
    im_size = (6, 5)
    maps, omega, phi, _ = _case(im_size, 1, 1, 15, seed=4)
    phi = phi.clone().requires_grad_(True)
    E = EncodingOperator(maps, omega, phi, backend="finufft", dtype=torch.complex128)
    x = random_complex(im_size, seed=6)
    v = random_complex((1, 15), seed=7)
    loss = (E(x) - v).abs().square().sum()
    (g,) = torch.autograd.grad(loss, phi)
    with torch.no_grad():
        a = EncodingOperator(maps, omega, None, backend="finufft", dtype=torch.complex128)(x)
        pa = torch.exp(-1j * phi) * a
        expected = (2 * ((pa - v).conj() * (-1j) * pa).real).sum(0)
    torch.testing.assert_close(g, expected, rtol=1e-8, atol=1e-8)


# ----------------------------------------------------------- physics: translation and rotation
def _cartesian_samples(im_size, dv):
    """Fully sampled Cartesian k-space of the grid, via cartesian_kspace: (R, N0, 3) rad/mm and
    the (e1, e2) of each readout. Readouts in C order of (e1, e2)."""
    fov = [n * d for n, d in zip(im_size, dv)] + [1.0] * (3 - len(im_size))
    if len(im_size) == 2:
        e1 = np.arange(im_size[1])
        e2 = None
        k = cartesian_kspace(im_size[0], im_size[0] // 2, e1, None, im_size[1] // 2, 0, fov)
        return k, e1, e2
    e1, e2 = (g.ravel() for g in np.meshgrid(np.arange(im_size[1]), np.arange(im_size[2]),
                                             indexing="ij"))
    k = cartesian_kspace(im_size[0], im_size[0] // 2, e1, e2, im_size[1] // 2, im_size[2] // 2, fov)
    return k, e1, e2


def _centred_fft_samples(img, e1, e2):
    """numpy centred DFT of img, read at the samples of _cartesian_samples (R, N0)."""
    X = np.fft.fftshift(np.fft.fftn(np.fft.ifftshift(img)))
    if e2 is None:
        return X[:, e1].T
    return np.stack([X[:, a, b] for a, b in zip(e1, e2)])


def _apply_motion(k, B, dv, nd):
    """augment_kspace -> rotated omega (nd, K) rad/voxel, phi (K,), and the box mask."""
    aug = augment_kspace(k, B)
    kr = aug.k_rotated[..., :nd]
    keep = grid_box_mask(kr, dv)
    omega = to_rad_per_voxel(kr, dv).reshape(-1, nd).T
    return omega, aug.phi.reshape(-1), keep.reshape(-1)


def _image(im_size, seed):
    """A random complex object that vanishes near the grid edges."""
    img = random_complex(im_size, seed=seed).numpy()
    inner = tuple(slice(1, n - 1) for n in im_size)
    out = np.zeros_like(img)
    out[inner] = img[inner]
    return out


@pytest.mark.parametrize("backend", CPU_BACKENDS)
def test_translation_3d_is_fourier_shift(backend) -> None:
    im_size, dv = (8, 6, 4), (1.5, 2.0, 3.0)
    shift_vox = (2, -1, 1)
    d = torch.tensor([s * v for s, v in zip(shift_vox, dv)], dtype=torch.float64)
    k, e1, e2 = _cartesian_samples(im_size, dv)
    B = Transform.from_translation(d).matrix.expand(k.shape[0], 4, 4)
    omega, phi, keep = _apply_motion(k, B, dv, 3)
    assert bool(keep.all())
    # the translation does not move the samples, it only adds the phase d.k
    torch.testing.assert_close(omega, to_rad_per_voxel(k, dv).reshape(-1, 3).T)
    torch.testing.assert_close(phi, (k @ d).reshape(-1))

    img = _image(im_size, seed=3)
    E = EncodingOperator(torch.ones((1, *im_size), dtype=torch.complex128), omega, phi,
                         backend=backend, dtype=torch.complex128)
    y = E(torch.from_numpy(img))[0].reshape(k.shape[0], im_size[0])
    moved = np.roll(img, shift_vox, axis=(0, 1, 2))  # m_t(u) = m0(u - d)
    assert rel_err(y, _centred_fft_samples(moved, e1, e2)) < DFT_TOL[backend]
    # the opposite sign is clearly wrong (the test can tell them apart)
    wrong = np.roll(img, tuple(-s for s in shift_vox), axis=(0, 1, 2))
    assert rel_err(y, _centred_fft_samples(wrong, e1, e2)) > 0.1


@pytest.mark.parametrize("use_4x4", [True, False], ids=["4x4", "3x3"])
def test_translation_2d_with_coils(use_4x4) -> None:
    im_size, dv = (12, 10), (2.0, 2.5)
    shift_vox = (-3, 2)
    k, e1, _ = _cartesian_samples(im_size, dv)
    R = k.shape[0]
    d = [s * v for s, v in zip(shift_vox, dv)]
    if use_4x4:
        B = Transform.from_translation(torch.tensor([*d, 7.0], dtype=torch.float64)).matrix
        kk = k  # k_z = 0, so the slice translation has no effect
    else:
        B = torch.tensor([[1.0, 0, d[0]], [0, 1.0, d[1]], [0, 0, 1.0]], dtype=torch.float64)
        kk = k[..., :2]
    omega, phi, keep = _apply_motion(kk, B.expand(R, *B.shape), dv, 2)
    assert bool(keep.all())
    img = _image(im_size, seed=4)
    maps = random_complex((3, *im_size), seed=5)
    E = EncodingOperator(maps, omega, phi, backend="finufft", dtype=torch.complex128)
    y = E(torch.from_numpy(img)).reshape(3, R, im_size[0])
    # coil maps are fixed in the reference frame (DESIGN small-motion approximation), so the
    # data are the shifted product C_c m0
    for c in range(3):
        moved = np.roll(maps[c].numpy() * img, shift_vox, axis=(0, 1))
        assert rel_err(y[c], _centred_fft_samples(moved, e1, None)) < 1e-5


def test_rot90_direction_on_a_single_point() -> None:
    """Work out the grid convention: +90 deg about z maps u=(a,0) to (0,a), i.e. the voxel
    (c+2, c) to (c, c+2); np.rot90(axes=(0, 1)) does exactly this on an odd grid."""
    N = 11
    c = N // 2
    img = np.zeros((N, N))
    img[c + 2, c] = 1.0
    A = Transform.from_axis_angle(torch.tensor([0.0, 0.0, np.pi / 2], dtype=torch.float64))
    u0 = torch.tensor([2.0, 0.0, 0.0], dtype=torch.float64)
    u1 = A.apply(u0)
    torch.testing.assert_close(u1, torch.tensor([0.0, 2.0, 0.0], dtype=torch.float64))
    rot = np.rot90(img, k=1, axes=(0, 1))
    assert rot[c, c + 2] == 1.0 and rot.sum() == 1.0
    # on an even grid the centre index N//2 is not the array centre: rot90 plus a roll by one
    M = 12
    c = M // 2
    img = np.zeros((M, M))
    img[c + 2, c] = 1.0
    rot = np.roll(np.rot90(img, k=1, axes=(0, 1)), 1, axis=0)
    assert rot[c, c + 2] == 1.0


def _rotate_grid(img):
    """m_t(u) = m0(R^T u) for R = +90 deg about z, on the fftshift grid (see the test above)."""
    rot = np.rot90(img, k=1, axes=(0, 1))
    return rot if img.shape[0] % 2 else np.roll(rot, 1, axis=0)


@pytest.mark.parametrize("backend", CPU_BACKENDS)
@pytest.mark.parametrize("N", [11, 12])
def test_rotation_90_degrees_in_plane(backend, N) -> None:
    im_size, dv = (N, N), (2.0, 2.0)
    k, e1, _ = _cartesian_samples(im_size, dv)
    B = Transform.from_axis_angle(torch.tensor([0.0, 0.0, np.pi / 2], dtype=torch.float64))
    omega, phi, keep = _apply_motion(k, B.matrix.expand(k.shape[0], 4, 4), dv, 2)
    assert bool(keep.all())  # a 90-degree rotation maps the square box onto itself
    torch.testing.assert_close(phi, torch.zeros_like(phi), rtol=0, atol=1e-12)
    img = _image(im_size, seed=6)
    E = EncodingOperator(torch.ones((1, N, N), dtype=torch.complex128), omega, phi,
                         backend=backend, dtype=torch.complex128)
    y = E(torch.from_numpy(img))[0].reshape(N, N)
    assert rel_err(y, _centred_fft_samples(_rotate_grid(img), e1, None)) < DFT_TOL[backend]
    # the other direction does not match
    wrong = np.rot90(img, k=-1, axes=(0, 1))
    assert rel_err(y, _centred_fft_samples(wrong, e1, None)) > 0.1


def test_rotation_then_translation() -> None:
    """B = [[R, d], [0, 1]]: m_t(u) = m0(R^T (u - d)), i.e. rotate, then shift."""
    N, dv = 11, 1.5
    k, e1, _ = _cartesian_samples((N, N), (dv, dv))
    shift_vox = (1, -2)
    d = torch.tensor([shift_vox[0] * dv, shift_vox[1] * dv, 0.0], dtype=torch.float64)
    B = Transform.from_axis_angle(torch.tensor([0.0, 0.0, np.pi / 2], dtype=torch.float64), t=d)
    omega, phi, _ = _apply_motion(k, B.matrix, (dv, dv), 2)
    img = _image((N, N), seed=7)
    E = EncodingOperator(torch.ones((1, N, N), dtype=torch.complex128), omega, phi,
                         backend="finufft", dtype=torch.complex128)
    y = E(torch.from_numpy(img))[0].reshape(N, N)
    moved = np.roll(_rotate_grid(img), shift_vox, axis=(0, 1))
    assert rel_err(y, _centred_fft_samples(moved, e1, None)) < 1e-5


# ------------------------------------------------------------------------ Cartesian fast path
@pytest.mark.parametrize("im_size", [(8, 6), (7, 5), (4, 6, 5)], ids=["8x6", "7x5", "3d"])
def test_cartesian_sense_matches_encoding_on_grid(im_size) -> None:
    rng = np.random.default_rng(8)
    C = 3
    maps = random_complex((C, *im_size), seed=9)
    mask = torch.from_numpy(rng.random(im_size) < 0.6)
    op = CartesianSenseOp(maps, mask)
    # on-grid positions of the sampled points, C order: omega = 2 pi (m - N//2) / N
    idx = np.argwhere(mask.numpy()).T  # (nd, K)
    omega = torch.from_numpy(np.stack([2 * np.pi * (idx[i] - n // 2) / n
                                       for i, n in enumerate(im_size)]))
    E = EncodingOperator(maps, omega, backend="finufft", dtype=torch.complex128)
    x = random_complex(im_size, seed=10)
    y = op(x)
    assert y.shape == (C, *im_size)
    assert rel_err(y[(slice(None), *idx)], E(x)) < 1e-5
    assert torch.count_nonzero(y[:, ~mask]) == 0
    # adjoint: same as the encoding adjoint of the sampled values
    v = random_complex((C, *im_size), seed=11) * mask
    assert rel_err(op.adjoint(v), E.adjoint(v[(slice(None), *idx)])) < 1e-5
    check_linearity(op, im_size)
    check_adjoint(op, im_size, (C, *im_size), torch.complex128, 1e-12)
    check_normal(op, im_size, torch.complex128, 1e-12)


@pytest.mark.parametrize("im_size", [(8, 6), (7, 5), (4, 6, 5)], ids=["8x6", "7x5", "3d"])
def test_cartesian_sense_forward_is_centred_fft(im_size) -> None:
    C = 2
    nd = len(im_size)
    maps = random_complex((C, *im_size), seed=12)
    op = CartesianSenseOp(maps, torch.ones(im_size))
    x = random_complex((2, *im_size), seed=13)
    y = op(x)
    assert y.shape == (2, C, *im_size)
    axes = tuple(range(-nd, 0))
    coil_imgs = x.numpy()[:, None] * maps.numpy()
    ref = np.fft.fftshift(np.fft.fftn(np.fft.ifftshift(coil_imgs, axes=axes), axes=axes), axes=axes)
    assert rel_err(y, ref) < 1e-12
    # fully sampled, the adjoint is prod(N) times the centred inverse FFT
    ref_inv = np.fft.fftshift(np.fft.ifftn(np.fft.ifftshift(ref, axes=axes), axes=axes), axes=axes)
    assert rel_err(ifftc(y, nd), np.prod(im_size) * ref_inv) < 1e-12
    assert rel_err(fftc(x, nd), np.fft.fftshift(np.fft.fftn(np.fft.ifftshift(x.numpy(), axes=axes),
                                                            axes=axes), axes=axes)) < 1e-12


# ------------------------------------------------------------ operator algebra and coils op
def test_adjoint_composition_and_sensitivity_op() -> None:
    """``.H`` swaps forward and adjoint; ``A @ B`` applies B first; SensitivityOp is exact."""
    from mocorecon.operators import NUFFT, ComposedOperator, SensitivityOp

    torch.manual_seed(3)
    N = (6, 5)
    maps = torch.randn(3, *N, dtype=torch.complex128)
    S = SensitivityOp(maps)
    omega = (torch.rand(2, 17, dtype=torch.float64) * 2 - 1) * np.pi
    F = NUFFT(N, omega, backend="finufft", dtype=torch.complex128)
    E = F @ S
    assert isinstance(E, ComposedOperator) and E.ishape == N and E.oshape == (3, 17)
    x = torch.randn(*N, dtype=torch.complex128)
    y = torch.randn(3, 17, dtype=torch.complex128)
    torch.testing.assert_close(E(x), F(maps * x))
    torch.testing.assert_close(S(x), maps * x)
    torch.testing.assert_close(S.adjoint(S(x)), S.normal(x))
    torch.testing.assert_close(E.H(y), E.adjoint(y))
    assert E.H.H is E
    lhs = (E(x).conj() * y).sum()
    rhs = (x.conj() * E.H(y)).sum()
    torch.testing.assert_close(lhs, rhs)
    with pytest.raises(ValueError, match="cannot compose"):
        S @ F
    assert "ishape" in repr(E)
