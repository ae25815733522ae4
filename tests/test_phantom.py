"""Tests of the analytic phantoms against brute-force quadrature (numpy, independent of torch)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.special
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from mocorecon.phantom import (
    CoilBasis,
    Ellipse,
    Ellipsoid,
    analytic_kspace,
    bessel_j1,
    ellipse_kspace,
    ellipsoid_kspace,
    image_grid_coordinates,
    kspace_with_coils,
    phantom_with_features,
    rasterize,
    shepp_logan_2d,
    shepp_logan_3d,
    unit_ball_ft,
    unit_disc_ft,
)

# ---------------------------------------------------------------------------------------------
# Independent truth: midpoint-rule quadrature on a box, numpy only
# ---------------------------------------------------------------------------------------------


def _inside(points: np.ndarray, center, semi_axes, rotation) -> np.ndarray:
    """Indicator of an ellipse/ellipsoid at points (..., n), straight from the definition."""
    z = (points - np.asarray(center)) @ np.asarray(rotation) / np.asarray(semi_axes)
    return (z**2).sum(-1) <= 1.0


def _box_of(center, semi_axes, rotation, B: np.ndarray | None = None):
    """A box that contains the (moved) object: the moved corners of a box around it."""
    n = len(center)
    r = float(max(semi_axes))
    corners = np.array(np.meshgrid(*([[-r, r]] * n), indexing="ij")).reshape(n, -1).T
    corners = corners + np.asarray(center)
    if B is not None:
        corners = corners @ B[:n, :n].T + B[:n, n]
    return corners.min(0) - 0.5, corners.max(0) + 0.5


def _quadrature(lo, hi, n_pts, inside_fn, ks: np.ndarray, weight_fn=None) -> np.ndarray:
    """sum_u 1[inside(u)] w(u) exp(-i k.u) h^n over a midpoint grid of the box [lo, hi].

    ``w`` may return (P,) or (P, C); the result is (K,) or (C, K).
    """
    n = len(lo)
    axes = [lo[i] + (np.arange(n_pts) + 0.5) * (hi[i] - lo[i]) / n_pts for i in range(n)]
    U = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, n)
    cell = np.prod((np.asarray(hi) - np.asarray(lo)) / n_pts)
    U = U[inside_fn(U)]
    E = np.exp(-1j * U @ np.asarray(ks).T)  # (P, K)
    if weight_fn is None:
        return E.sum(0) * cell
    return (weight_fn(U).T @ E) * cell


def _coil_numpy(basis: CoilBasis, points: np.ndarray) -> np.ndarray:
    """C_c(u) = sum_j a_cj exp(i q_j.u) at points (P, n) -> (P, C)."""
    a = basis.coefficients.numpy()
    q = basis.frequencies.numpy()
    return np.exp(1j * points @ q.T) @ a.T


def _affine(F: np.ndarray, d) -> np.ndarray:
    n = F.shape[0]
    B = np.eye(n + 1)
    B[:n, :n] = F
    B[:n, n] = d
    return B


ELLIPSE = Ellipse(center_mm=(6.0, -4.0), semi_axes_mm=(9.0, 4.0), angle_rad=0.6, intensity=1.0)
ELLIPSOID = Ellipsoid(
    center_mm=(3.0, -2.0, 4.0),
    semi_axes_mm=(7.0, 4.0, 5.5),
    rotation=Rotation.from_euler("zyx", [0.5, -0.3, 0.8]).as_matrix(),
    intensity=1.0,
)
K2 = np.array([[0.0, 0.0], [0.2, 0.1], [-0.3, 0.45], [0.6, -0.25], [0.05, -0.9]])
K3 = np.array([[0.0, 0.0, 0.0], [0.2, 0.1, -0.15], [-0.35, 0.3, 0.2], [0.1, -0.5, 0.4], [0.6, 0.0, 0.1]])


def _assert_close(num, ana, scale, rtol=1e-2, atol=3e-3):
    np.testing.assert_allclose(ana, num, rtol=rtol, atol=atol * scale)


# ---------------------------------------------------------------------------------------------
# Special functions
# ---------------------------------------------------------------------------------------------


def test_unit_transforms_at_zero_and_small_q():
    q = torch.tensor([0.0, 1e-12, 1e-4, 0.3, 0.5 - 1e-12, 0.5, 0.7], dtype=torch.float64)
    ball = unit_ball_ft(q).numpy()
    disc = unit_disc_ft(q).numpy()
    assert ball[0] == pytest.approx(4 * math.pi / 3, rel=1e-15)
    assert disc[0] == pytest.approx(math.pi, rel=1e-15)
    qn = q.numpy()[3:]
    closed = 4 * np.pi * (np.sin(qn) - qn * np.cos(qn)) / qn**3
    np.testing.assert_allclose(ball[3:], closed, rtol=1e-11)
    qd = q.numpy()[1:]
    np.testing.assert_allclose(disc[1:], 2 * np.pi * scipy.special.j1(qd) / qd, rtol=1e-12)
    assert np.all(np.isfinite(ball)) and np.all(np.isfinite(disc))


def test_bessel_j1_matches_scipy():
    x = torch.linspace(-40.0, 600.0, 20001, dtype=torch.float64)
    np.testing.assert_allclose(bessel_j1(x).numpy(), scipy.special.j1(x.numpy()), atol=1e-11)
    q = torch.linspace(0.6, 300.0, 5001, dtype=torch.float64)
    ball = 4 * np.pi * (np.sin(q.numpy()) - q.numpy() * np.cos(q.numpy())) / q.numpy() ** 3
    np.testing.assert_allclose(unit_ball_ft(q).numpy(), ball, rtol=1e-12, atol=1e-14)


def test_gradients_finite_at_k_zero():
    k = torch.zeros(2, 3, dtype=torch.float64, requires_grad=True)
    ellipsoid_kspace(k, [ELLIPSOID]).real.sum().backward()
    assert torch.isfinite(k.grad).all()
    k2 = torch.zeros(2, 2, dtype=torch.float64, requires_grad=True)
    ellipse_kspace(k2, [ELLIPSE]).abs().sum().backward()
    assert torch.isfinite(k2.grad).all()


def test_gradcheck_motion_parameters():
    k = torch.tensor([[0.1, -0.2, 0.3], [0.0, 0.0, 0.0], [0.4, 0.1, -0.2]], dtype=torch.float64)

    def f(F, d):
        B = torch.eye(4, dtype=torch.float64).repeat(3, 1, 1)
        B = torch.cat([torch.cat([F, d[..., None]], -1), B[:, 3:]], -2)
        return torch.view_as_real(ellipsoid_kspace(k, [ELLIPSOID], motion=B))

    F = torch.eye(3, dtype=torch.float64) + 0.1 * torch.randn(3, 3, 3, dtype=torch.float64)
    d = torch.randn(3, 3, dtype=torch.float64)
    assert torch.autograd.gradcheck(f, (F.requires_grad_(), d.requires_grad_()))


# ---------------------------------------------------------------------------------------------
# Static objects vs quadrature
# ---------------------------------------------------------------------------------------------


def test_ellipse_matches_quadrature_and_area():
    e = ELLIPSE
    lo, hi = _box_of(e.center_mm, e.semi_axes_mm, e.rotation)
    num = _quadrature(lo, hi, 400, lambda U: _inside(U, e.center_mm, e.semi_axes_mm, e.rotation), K2)
    ana = ellipse_kspace(torch.from_numpy(K2), [e]).numpy()
    area = math.pi * 9.0 * 4.0
    assert ana[0] == pytest.approx(area, rel=1e-14)
    _assert_close(num, ana, area)


def test_ellipsoid_matches_quadrature_and_volume():
    e = ELLIPSOID
    lo, hi = _box_of(e.center_mm, e.semi_axes_mm, e.rotation)
    num = _quadrature(lo, hi, 96, lambda U: _inside(U, e.center_mm, e.semi_axes_mm, e.rotation), K3)
    ana = ellipsoid_kspace(torch.from_numpy(K3), e).numpy()
    vol = 4.0 / 3.0 * math.pi * 7.0 * 4.0 * 5.5
    assert ana[0] == pytest.approx(vol, rel=1e-14)
    _assert_close(num, ana, vol)


def test_complex_intensity_and_superposition():
    e1 = Ellipse((0.0, 0.0), (5.0, 3.0), 0.0, 1.0)
    e2 = Ellipse((2.0, 1.0), (1.0, 2.0), 0.3, 0.5 - 0.25j)
    k = torch.from_numpy(K2)
    both = ellipse_kspace(k, [e1, e2])
    torch.testing.assert_close(
        both,
        ellipse_kspace(k, e1) + (0.5 - 0.25j) * ellipse_kspace(k, Ellipse((2.0, 1.0), (1.0, 2.0), 0.3, 1.0)),
    )
    img = rasterize([e1, e2], (32, 32), 0.5)
    assert img.dtype == torch.complex128


# ---------------------------------------------------------------------------------------------
# Motion
# ---------------------------------------------------------------------------------------------


def test_rigid_motion_equals_explicitly_moved_ellipsoid():
    R = Rotation.from_rotvec([0.2, -0.4, 0.3]).as_matrix()
    d = np.array([3.0, -5.0, 2.0])
    e = ELLIPSOID
    moved = Ellipsoid(R @ np.asarray(e.center_mm) + d, e.semi_axes_mm, R @ np.asarray(e.rotation))
    k = torch.from_numpy(K3 * 1.7)
    B = torch.from_numpy(_affine(R, d))
    torch.testing.assert_close(ellipsoid_kspace(k, e, motion=B), ellipsoid_kspace(k, moved))
    torch.testing.assert_close(ellipsoid_kspace(k, e.transformed(B)), ellipsoid_kspace(k, moved))
    # 2D: rotation by t moves the angle by t
    t = 0.7
    R2 = np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])
    moved2 = Ellipse(R2 @ np.asarray(ELLIPSE.center_mm) + d[:2], ELLIPSE.semi_axes_mm, 0.6 + t)
    k2 = torch.from_numpy(K2)
    torch.testing.assert_close(
        ellipse_kspace(k2, ELLIPSE, motion=_affine(R2, d[:2])), ellipse_kspace(k2, moved2)
    )


def test_affine_shear_motion_matches_quadrature_2d():
    F = np.array([[1.1, 0.35], [-0.1, 0.9]])
    B = _affine(F, [4.0, -3.0])
    Binv = np.linalg.inv(B)
    e = ELLIPSE
    lo, hi = _box_of(e.center_mm, e.semi_axes_mm, e.rotation, B)

    def moved(U):
        U0 = U @ Binv[:2, :2].T + Binv[:2, 2]
        return _inside(U0, e.center_mm, e.semi_axes_mm, e.rotation)

    num = _quadrature(lo, hi, 400, moved, K2)
    ana = ellipse_kspace(torch.from_numpy(K2), e, motion=torch.from_numpy(B)).numpy()
    area = e.area_mm2 * abs(np.linalg.det(F))
    assert ana[0] == pytest.approx(area, rel=1e-13)
    _assert_close(num, ana, area)
    # the SVD re-parametrisation of the moved ellipse gives the same k-space
    torch.testing.assert_close(ellipse_kspace(torch.from_numpy(K2), e.transformed(B)), torch.from_numpy(ana))


def test_affine_shear_motion_matches_quadrature_3d():
    F = np.array([[1.0, 0.3, 0.0], [0.0, 1.05, -0.2], [0.1, 0.0, 0.92]])
    B = _affine(F, [2.0, 1.0, -3.0])
    Binv = np.linalg.inv(B)
    e = ELLIPSOID
    lo, hi = _box_of(e.center_mm, e.semi_axes_mm, e.rotation, B)

    def moved(U):
        U0 = U @ Binv[:3, :3].T + Binv[:3, 3]
        return _inside(U0, e.center_mm, e.semi_axes_mm, e.rotation)

    num = _quadrature(lo, hi, 96, moved, K3)
    ana = ellipsoid_kspace(torch.from_numpy(K3), e, motion=B).numpy()
    vol = e.volume_mm3 * abs(np.linalg.det(F))
    _assert_close(num, ana, vol)
    torch.testing.assert_close(
        ellipsoid_kspace(torch.from_numpy(K3), e.transformed(B)), torch.from_numpy(ana)
    )


def test_motion_broadcasts_per_shot():
    rng = np.random.default_rng(3)
    n_shots, n_ro = 4, 7
    k = torch.from_numpy(rng.normal(scale=0.3, size=(n_shots, n_ro, 3)))
    Bs = np.stack(
        [
            _affine(Rotation.from_rotvec(rng.normal(scale=0.1, size=3)).as_matrix(), rng.normal(size=3))
            for _ in range(n_shots)
        ]
    )
    Bt = torch.from_numpy(Bs)[:, None]  # (S, 1, 4, 4)
    out = ellipsoid_kspace(k, ELLIPSOID, motion=Bt)
    assert out.shape == (n_shots, n_ro)
    for s in range(n_shots):
        torch.testing.assert_close(out[s], ellipsoid_kspace(k[s], ELLIPSOID, motion=Bs[s]))
    torch.testing.assert_close(
        ellipsoid_kspace(k, ELLIPSOID, motion=torch.eye(4, dtype=torch.float64)),
        ellipsoid_kspace(k, ELLIPSOID),
    )
    coils = CoilBasis.birdcage_like(3, 100.0, ndim=3)
    for mode in ("scanner", "object"):
        multi = kspace_with_coils(k, ELLIPSOID, coils, motion=Bt, coils_fixed_to=mode)
        assert multi.shape == (3, n_shots, n_ro)
        torch.testing.assert_close(
            multi[:, 1], kspace_with_coils(k[1], ELLIPSOID, coils, motion=Bs[1], coils_fixed_to=mode)
        )


def test_accepts_mocorecon_transform():
    from mocorecon.geometry import Transform

    R = torch.from_numpy(Rotation.from_rotvec([0.1, -0.2, 0.3]).as_matrix())
    T = Transform.from_rotation_translation(R, torch.tensor([1.0, -2.0, 3.0], dtype=torch.float64))
    k = torch.from_numpy(K3)
    torch.testing.assert_close(
        ellipsoid_kspace(k, ELLIPSOID, motion=T), ellipsoid_kspace(k, ELLIPSOID, motion=T.matrix)
    )
    assert ELLIPSOID.transformed(T) == ELLIPSOID.transformed(T.matrix.numpy())


@settings(max_examples=40, deadline=None)
@given(
    d=st.lists(st.floats(-30, 30), min_size=3, max_size=3),
    k=st.lists(st.floats(-2, 2), min_size=3, max_size=3),
)
def test_translation_is_a_phase_ramp(d, k):
    kt = torch.tensor([k], dtype=torch.float64)
    B = _affine(np.eye(3), d)
    moved = ellipsoid_kspace(kt, ELLIPSOID, motion=B)
    ramp = np.exp(-1j * np.dot(d, k))
    torch.testing.assert_close(moved, ramp * ellipsoid_kspace(kt, ELLIPSOID), rtol=1e-10, atol=1e-10)


# ---------------------------------------------------------------------------------------------
# Coils
# ---------------------------------------------------------------------------------------------


def _rigid2(t, d):
    return _affine(np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]]), d)


@pytest.mark.parametrize("fixed_to", ["scanner", "object"])
def test_coil_signal_matches_quadrature_2d(fixed_to):
    coils = CoilBasis.birdcage_like(4, 64.0, ndim=2, seed=1)
    e = Ellipse((5.0, -3.0), (14.0, 8.0), 0.4, 1.0)
    B = (
        _rigid2(0.3, [4.0, -3.0])
        if fixed_to == "scanner"
        else _affine(np.array([[1.05, 0.2], [0.0, 0.95]]), [2.0, 3.0])
    )
    Binv = np.linalg.inv(B)
    lo, hi = _box_of(e.center_mm, e.semi_axes_mm, e.rotation, B)

    def moved(U):
        return _inside(U @ Binv[:2, :2].T + Binv[:2, 2], e.center_mm, e.semi_axes_mm, e.rotation)

    def coil(U):
        # scanner-fixed coils multiply m_t(u) where it is; object-fixed ones move with it
        return _coil_numpy(coils, U if fixed_to == "scanner" else U @ Binv[:2, :2].T + Binv[:2, 2])

    ks = K2 * 0.8
    num = _quadrature(lo, hi, 400, moved, ks, coil)
    ana = kspace_with_coils(
        torch.from_numpy(ks), e, coils, motion=torch.from_numpy(B), coils_fixed_to=fixed_to
    ).numpy()
    assert ana.shape == (4, len(ks))
    scale = np.abs(num).max()
    _assert_close(num, ana, scale)


def test_coil_signal_matches_quadrature_3d():
    q = 2 * np.pi / 64.0 * np.array([[0, 0, 0], [1, -1, 0], [0, 1, 1]], dtype=float)
    a = np.array([[1.0, 0.5j, -0.3], [0.7, -0.2, 0.4 + 0.1j]])
    coils = CoilBasis(torch.from_numpy(a), torch.from_numpy(q))
    R = Rotation.from_rotvec([0.1, 0.25, -0.2]).as_matrix()
    B = _affine(R, [2.0, -1.0, 3.0])
    Binv = np.linalg.inv(B)
    e = ELLIPSOID
    lo, hi = _box_of(e.center_mm, e.semi_axes_mm, e.rotation, B)

    def moved(U):
        return _inside(U @ Binv[:3, :3].T + Binv[:3, 3], e.center_mm, e.semi_axes_mm, e.rotation)

    num = _quadrature(lo, hi, 96, moved, K3, lambda U: _coil_numpy(coils, U))
    ana = kspace_with_coils(torch.from_numpy(K3), [e], coils, motion=B).numpy()
    _assert_close(num, ana, np.abs(num).max())


def test_coil_modes_agree_without_motion_and_differ_with_it():
    coils = CoilBasis.birdcage_like(3, 200.0, ndim=3, seed=0)
    sl = shepp_logan_3d(200.0)
    k = torch.from_numpy(K3 * 0.3)
    a = kspace_with_coils(k, sl, coils, coils_fixed_to="scanner")
    b = kspace_with_coils(k, sl, coils, coils_fixed_to="object")
    torch.testing.assert_close(a, b)
    # one coil equal to 1 everywhere gives the object's own k-space
    one = CoilBasis(torch.ones(1, 1, dtype=torch.complex128), torch.zeros(1, 3))
    torch.testing.assert_close(kspace_with_coils(k, sl, one)[0], ellipsoid_kspace(k, sl))
    B = _affine(Rotation.from_rotvec([0.0, 0.0, 0.2]).as_matrix(), [5.0, 0.0, 0.0])
    a = kspace_with_coils(k, sl, coils, motion=B, coils_fixed_to="scanner")
    b = kspace_with_coils(k, sl, coils, motion=B, coils_fixed_to="object")
    assert (a - b).abs().max() > 1e-3 * a.abs().max()


def test_coil_evaluate_with_motion_is_formula_at_Bu():
    coils = CoilBasis.birdcage_like(5, (96.0, 80.0), ndim=2, seed=2)
    matrix, dv = (12, 10), (8.0, 8.0)
    u = np.stack(
        np.meshgrid((np.arange(12) - 6) * 8.0, (np.arange(10) - 5) * 8.0, indexing="ij"), -1
    ).reshape(-1, 2)
    B = _affine(np.array([[0.98, -0.2], [0.2, 0.98]]), [3.0, -7.0])
    expect = _coil_numpy(coils, u @ B[:2, :2].T + B[:2, 2]).T.reshape(5, *matrix)
    got = coils.evaluate(matrix, dv, motion=torch.from_numpy(B))
    np.testing.assert_allclose(got.numpy(), expect, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(
        coils.evaluate(matrix, dv).numpy(),
        _coil_numpy(coils, u).T.reshape(5, *matrix),
        atol=1e-12,
    )
    batch = coils.evaluate(matrix, dv, motion=np.stack([np.eye(3), B]))
    assert batch.shape == (2, 5, *matrix)
    np.testing.assert_allclose(batch[1].numpy(), expect, atol=1e-12)


def test_birdcage_is_deterministic_smooth_and_distinct():
    fov = 160.0
    a = CoilBasis.birdcage_like(8, fov, ndim=3, seed=4)
    b = CoilBasis.birdcage_like(8, fov, ndim=3, seed=4)
    c = CoilBasis.birdcage_like(8, fov, ndim=3, seed=5)
    torch.testing.assert_close(a.coefficients, b.coefficients)
    assert not torch.allclose(a.coefficients, c.coefficients)
    assert a.n_coils == 8 and a.ndim == 3
    assert a.frequencies.abs().max() <= 2 * math.pi / fov + 1e-12
    maps = a.evaluate((16, 16, 16), fov / 16)
    assert maps.shape == (8, 16, 16, 16)
    rss_centre = maps[:, 8, 8, 8].abs().pow(2).sum().sqrt()
    assert rss_centre.item() == pytest.approx(1.0, rel=1e-12)
    flat = maps.reshape(8, -1)
    flat = flat / torch.linalg.vector_norm(flat, dim=1, keepdim=True)
    corr = (flat @ flat.conj().T).abs() - torch.eye(8)
    assert corr.max() < 0.95
    assert torch.linalg.cond(flat @ flat.conj().T) < 1e4
    maps2d = CoilBasis.birdcage_like(4, fov, ndim=2).evaluate((8, 8), fov / 8)
    assert maps2d.shape == (4, 8, 8)


# ---------------------------------------------------------------------------------------------
# Rasterisation and Shepp-Logan
# ---------------------------------------------------------------------------------------------


def test_rasterize_volume_and_centre_convention():
    e = Ellipsoid((5.0, -3.0, 2.5), (9.0, 6.0, 4.0), Rotation.from_rotvec([0.3, 0.2, 0.1]).as_matrix())
    dv = (1.0, 1.25, 1.5)
    img = rasterize(e, (32, 28, 20), dv)
    assert img.dtype == torch.float64
    vox = math.prod(dv)
    assert img.sum().item() * vox == pytest.approx(e.volume_mm3, rel=5e-3)
    u = image_grid_coordinates((32, 28, 20), dv)
    centroid = (img[..., None] * u).sum((0, 1, 2)) / img.sum()
    np.testing.assert_allclose(centroid.numpy(), e.center_mm, atol=0.02)
    assert u[16, 14, 10].abs().max() == 0.0
    e2 = Ellipse((3.0, -2.0), (7.0, 3.0), 0.5)
    img2 = rasterize(e2, (40, 36), 0.5, supersample=8)
    assert img2.sum().item() * 0.25 == pytest.approx(e2.area_mm2, rel=2e-3)
    # the rasterised image's DFT on the recon grid is close to the analytic FT at low k
    u2 = image_grid_coordinates((40, 36), 0.5).reshape(-1, 2).numpy()
    ks = np.array([[0.1, 0.2], [-0.4, 0.3]])
    dft = (img2.reshape(-1).numpy() @ np.exp(-1j * u2 @ ks.T)) * 0.25
    np.testing.assert_allclose(dft, ellipse_kspace(torch.from_numpy(ks), e2).numpy(), atol=1e-2 * e2.area_mm2)


def test_rasterize_with_motion_is_rasterize_of_moved_object():
    B = _affine(Rotation.from_rotvec([0.0, 0.1, 0.3]).as_matrix(), [2.0, -3.0, 1.0])
    objs = [ELLIPSOID, Ellipsoid((0.0, 0.0, 0.0), (3.0, 3.0, 3.0), intensity=0.5)]
    a = rasterize(objs, (24, 24, 24), 1.0, supersample=2, motion=B)
    b = rasterize([o.transformed(B) for o in objs], (24, 24, 24), 1.0, supersample=2)
    torch.testing.assert_close(a, b)
    assert a.sum().item() == pytest.approx(sum(o.intensity * o.volume_mm3 for o in objs), rel=1e-2)


@pytest.mark.parametrize("ndim", [2, 3])
def test_shepp_logan_fits_fov_and_is_non_negative(ndim):
    fov = (240.0, 220.0) if ndim == 2 else (240.0, 240.0, 200.0)
    sl = shepp_logan_2d(fov) if ndim == 2 else shepp_logan_3d(fov)
    assert len(sl) == 10
    for o in sl:
        L = o.axes_matrix
        ext = np.abs(np.asarray(o.center_mm)) + np.sqrt((L * L).sum(1))
        assert np.all(ext <= 0.45 * np.asarray(fov) + 1e-9)
    outer = sl[0]
    assert max(np.sqrt((outer.axes_matrix**2).sum(1)) / np.asarray(fov)) == pytest.approx(0.45)
    matrix = (48, 44) if ndim == 2 else (24, 24, 20)
    dv = np.asarray(fov) / np.asarray(matrix)
    img = rasterize(sl, matrix, dv, supersample=2)
    assert img.min().item() > -1e-12
    assert 0.5 < img.max().item() <= 1.0 + 1e-12
    total = sum(o.intensity * o.volume_mm3 for o in sl)
    assert img.sum().item() * np.prod(dv) == pytest.approx(total, rel=2e-2)
    k = torch.zeros(1, ndim, dtype=torch.float64)
    assert analytic_kspace(k, sl)[0].real.item() == pytest.approx(total, rel=1e-12)
    features = phantom_with_features(fov, ndim=ndim)
    assert len(features) == 14 and type(features[-1]) is type(sl[0])


# ---------------------------------------------------------------------------------------------
# Validation
# ---------------------------------------------------------------------------------------------


def test_invalid_inputs_raise():
    with pytest.raises(ValueError, match="orthonormal"):
        Ellipsoid((0, 0, 0), (1, 1, 1), np.diag([1.0, 2.0, 1.0]))
    with pytest.raises(ValueError, match="positive"):
        Ellipse((0, 0), (1, -1))
    with pytest.raises(TypeError):
        analytic_kspace(torch.zeros(1, 2), [ELLIPSE, ELLIPSOID])
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        ellipsoid_kspace(torch.zeros(4, 2), ELLIPSOID)
    with pytest.raises(TypeError):
        ellipse_kspace(torch.zeros(4, 3), ELLIPSOID)
    bad = np.eye(4)
    bad[3, 0] = 0.5
    with pytest.raises(ValueError, match="affine"):
        ellipsoid_kspace(torch.zeros(1, 3), ELLIPSOID, motion=bad)
    coils = CoilBasis.birdcage_like(2, 100.0, ndim=2)
    with pytest.raises(ValueError, match="coils_fixed_to"):
        kspace_with_coils(torch.zeros(1, 2), ELLIPSE, coils, coils_fixed_to="patient")
    with pytest.raises(ValueError, match="2D coils"):
        kspace_with_coils(torch.zeros(1, 2), ELLIPSE, CoilBasis.birdcage_like(2, 100.0, 3))
    with pytest.raises(ValueError, match="2D matrix"):
        rasterize(ELLIPSE, (8, 8, 8), 1.0)
