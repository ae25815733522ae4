"""Cartesian k-space coordinates, augmented k-space and the k-space box (DESIGN section 3)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from mocorecon import Transform
from mocorecon.kspace import augment_kspace, cartesian_kspace, grid_box_mask, to_rad_per_voxel


# ------------------------------------------------------------------------ cartesian_kspace
def test_cartesian_kspace_hand_computed_3d_asymmetric_echo() -> None:
    n_samples, center_sample = 7, 2  # asymmetric echo: k = 0 is sample 2, not 3
    e1, e2 = [0, 3, 5], [1, 0, 2]
    center_e1, center_e2 = 2, 1
    fov = (220.0, 180.0, 60.0)
    k = cartesian_kspace(n_samples, center_sample, e1, e2, center_e1, center_e2, fov)
    assert k.shape == (3, n_samples, 3) and k.dtype == torch.float64
    for r in range(3):
        for n in range(n_samples):
            expected = (2 * math.pi * (n - center_sample) / fov[0],
                        2 * math.pi * (e1[r] - center_e1) / fov[1],
                        2 * math.pi * (e2[r] - center_e2) / fov[2])
            np.testing.assert_allclose(k[r, n].numpy(), expected, rtol=1e-14, atol=1e-15)
    # k = 0 on the readout exactly at center_sample
    assert torch.all(k[:, center_sample, 0] == 0)


def test_cartesian_kspace_per_readout_center_sample() -> None:
    cs = [3, 1]
    fov = (100.0, 80.0, 5.0)
    k = cartesian_kspace(6, cs, [2, 4], None, 4, 0, fov)
    for r in range(2):
        np.testing.assert_allclose(k[r, :, 0].numpy(),
                                   [2 * math.pi * (n - cs[r]) / fov[0] for n in range(6)], rtol=1e-14)
        np.testing.assert_allclose(k[r, :, 1].numpy(), 2 * math.pi * ([2, 4][r] - 4) / fov[1])


def test_cartesian_kspace_2d_has_zero_kz() -> None:
    k = cartesian_kspace(8, 4, [0, 1, 2, 3], None, 2, 0, (200.0, 160.0, 4.0))
    assert k.shape == (4, 8, 3)
    assert torch.all(k[..., 2] == 0)
    np.testing.assert_allclose(k[:, 0, 1].numpy(), [2 * math.pi * (e - 2) / 160.0 for e in range(4)])


def test_cartesian_kspace_2d_kz_is_zero_whatever_center_e2() -> None:
    """The docstring promises ``k_e2 = 0`` when ``e2`` is None, i.e. for 2D, independent of the
    (meaningless for 2D) ``center_e2``."""
    k = cartesian_kspace(8, 4, [0, 1, 2], None, 1, 3.0, (200.0, 160.0, 4.0))
    assert torch.all(k[..., 2] == 0), f"k_e2 = {k[0, 0, 2].item():.4g} rad/mm for 2D data"


def test_cartesian_kspace_float32() -> None:
    k = cartesian_kspace(4, 2, [0, 1], [0, 0], 1, 0, (100.0, 100.0, 10.0), dtype=torch.float32)
    assert k.dtype == torch.float32


# --------------------------------------------------------------------------- augment_kspace
def _loop_reference(k: torch.Tensor, B: torch.Tensor, phi0: torch.Tensor | None = None):
    """Independent path: Transform.transform_kspace, one readout and one sample at a time."""
    R, S, _ = k.shape
    out = torch.empty(R, S, 4, dtype=torch.float64)
    for r in range(R):
        T = Transform.from_matrix(B[r])
        for s in range(S):
            p0 = 0.0 if phi0 is None else float(phi0[r, s])
            out[r, s] = T.transform_kspace(torch.cat([k[r, s], torch.tensor([p0], dtype=k.dtype)]))
    return out


def _motions(R: int, seed: int) -> torch.Tensor:
    Rm = torch.from_numpy(Rotation.random(R, random_state=seed).as_matrix())
    t = torch.from_numpy(np.random.default_rng(seed).uniform(-20, 20, (R, 3)))
    return Transform.from_rotation_translation(Rm, t).matrix


def test_augment_kspace_matches_per_readout_transform() -> None:
    R, S = 5, 7
    k = cartesian_kspace(S, 3, [0, 2, 4, 6, 7], [1, 0, 2, 1, 3], 4, 1, (220.0, 200.0, 40.0))
    B = _motions(R, seed=1)
    phi0 = torch.from_numpy(np.random.default_rng(2).uniform(-1, 1, (R, S)))
    for p0 in (None, phi0):
        aug = augment_kspace(k, B, p0)
        ref = _loop_reference(k, B, p0)
        assert aug.k_rotated.shape == (R, S, 3) and aug.phi.shape == (R, S)
        torch.testing.assert_close(aug.k_rotated, ref[..., :3], rtol=1e-12, atol=1e-14)
        torch.testing.assert_close(aug.phi, ref[..., 3], rtol=1e-12, atol=1e-12)
    # and the closed form (R^T k, d.k + phi0), written out with numpy
    aug = augment_kspace(k, Transform.from_matrix(B), phi0)
    Bn, kn = B.numpy(), k.numpy()
    for r in range(R):
        Rr, d = Bn[r, :3, :3], Bn[r, :3, 3]
        np.testing.assert_allclose(aug.k_rotated[r].numpy(), kn[r] @ Rr, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(aug.phi[r].numpy(), kn[r] @ d + phi0[r].numpy(), rtol=1e-12,
                                   atol=1e-12)


@settings(max_examples=25, deadline=None)
@given(R=st.integers(1, 4), S=st.integers(1, 6), seed=st.integers(0, 2**16))
def test_augment_kspace_random(R: int, S: int, seed: int) -> None:
    k = torch.from_numpy(np.random.default_rng(seed).uniform(-2, 2, (R, S, 3)))
    B = _motions(R, seed)
    aug = augment_kspace(k, B)
    ref = _loop_reference(k, B)
    torch.testing.assert_close(aug.k_rotated, ref[..., :3], rtol=1e-12, atol=1e-13)
    torch.testing.assert_close(aug.phi, ref[..., 3], rtol=1e-12, atol=1e-12)


def test_augment_kspace_single_motion_broadcasts() -> None:
    k = cartesian_kspace(5, 2, [0, 1, 2], [0, 0, 1], 1, 0, (100.0, 100.0, 20.0))
    B = _motions(1, seed=3)[0]
    aug = augment_kspace(k, B)
    ref = _loop_reference(k, B.expand(3, 4, 4))
    torch.testing.assert_close(aug.k_rotated, ref[..., :3])
    torch.testing.assert_close(aug.phi, ref[..., 3])


def test_augment_kspace_preserves_norm_for_rigid_motion() -> None:
    k = torch.from_numpy(np.random.default_rng(4).uniform(-1, 1, (4, 6, 3)))
    aug = augment_kspace(k, _motions(4, seed=5))
    torch.testing.assert_close(aug.k_rotated.norm(dim=-1), k.norm(dim=-1))


def test_augment_kspace_2d_in_plane() -> None:
    """2D k (R, S, 2) with 3x3 in-plane motion [[R2, d2], [0, 1]]."""
    rng = np.random.default_rng(6)
    R, S = 3, 4
    k = torch.from_numpy(rng.uniform(-1, 1, (R, S, 2)))
    a = rng.uniform(-np.pi, np.pi, R)
    d = rng.uniform(-10, 10, (R, 2))
    B = torch.zeros(R, 3, 3, dtype=torch.float64)
    B[:, 0, 0], B[:, 0, 1], B[:, 1, 0], B[:, 1, 1] = (torch.from_numpy(np.cos(a)),
                                                      torch.from_numpy(-np.sin(a)),
                                                      torch.from_numpy(np.sin(a)),
                                                      torch.from_numpy(np.cos(a)))
    B[:, :2, 2] = torch.from_numpy(d)
    B[:, 2, 2] = 1
    aug = augment_kspace(k, B)
    for r in range(R):
        Rr = B[r, :2, :2].numpy()
        np.testing.assert_allclose(aug.k_rotated[r].numpy(), k[r].numpy() @ Rr, atol=1e-14)
        np.testing.assert_allclose(aug.phi[r].numpy(), k[r].numpy() @ d[r], atol=1e-13)
    with pytest.raises(ValueError, match="shape"):
        augment_kspace(k, _motions(R, seed=7))  # 4x4 for 2D k


def test_augment_kspace_no_motion() -> None:
    k = torch.from_numpy(np.random.default_rng(8).uniform(-1, 1, (2, 3, 3)))
    aug = augment_kspace(k, None)
    torch.testing.assert_close(aug.k_rotated, k)
    torch.testing.assert_close(aug.phi, torch.zeros(2, 3, dtype=torch.float64))
    ident = augment_kspace(k, Transform.identity(2))
    torch.testing.assert_close(ident.k_rotated, k)
    torch.testing.assert_close(ident.phi, torch.zeros(2, 3, dtype=torch.float64))


def test_augment_kspace_gradient_reaches_motion() -> None:
    k = torch.from_numpy(np.random.default_rng(9).uniform(-1, 1, (2, 3, 3)))
    t = torch.tensor([[1.0, 2.0, 3.0], [-1.0, 0.5, 0.0]], dtype=torch.float64, requires_grad=True)
    B = Transform.from_translation(t)
    (g,) = torch.autograd.grad(augment_kspace(k, B).phi.sum(), t)
    torch.testing.assert_close(g, k.sum(dim=1))  # d(d.k)/dd = k


# ------------------------------------------------------------------------------ k-space box
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_grid_box_mask_edges(dtype: torch.dtype) -> None:
    dv = (2.0, 2.5, 3.0)
    for axis in range(3):
        def sample(v: float, axis: int = axis) -> torch.Tensor:
            k = torch.zeros(3, dtype=dtype)
            k[axis] = v / dv[axis]
            return k

        pts = torch.stack([sample(-math.pi), sample(math.pi), sample(math.pi * (1 + 1e-4)),
                           sample(-math.pi * (1 + 1e-4)), sample(0.0), sample(3.0)])
        mask = grid_box_mask(pts, dv)
        assert mask.dtype == torch.bool and mask.shape == (6,)
        assert mask.tolist() == [True, True, False, False, True, True], f"axis {axis}"


def test_grid_box_mask_any_axis_outside_drops() -> None:
    dv = (1.0, 2.0)
    k = torch.tensor([[[3.0, 1.5], [3.0, 1.6], [3.2, 0.0]]], dtype=torch.float64)
    assert grid_box_mask(k, dv).tolist() == [[True, False, False]]


def test_grid_box_mask_cartesian_grid_is_inside() -> None:
    """Every sample of a fully sampled Cartesian grid (incl. the -pi row of even N) is kept."""
    N, dv = (8, 6, 4), (1.5, 2.0, 3.0)
    fov = [n * d for n, d in zip(N, dv)]
    e1, e2 = (g.ravel() for g in np.meshgrid(np.arange(N[1]), np.arange(N[2]), indexing="ij"))
    k = cartesian_kspace(N[0], N[0] // 2, e1, e2, N[1] // 2, N[2] // 2, fov)
    assert bool(grid_box_mask(k, dv).all())
    omega = to_rad_per_voxel(k, dv)
    assert float(omega.min()) == pytest.approx(-math.pi)
    np.testing.assert_allclose(omega.numpy(), k.numpy() * np.asarray(dv))
