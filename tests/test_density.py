"""Analytic radial density compensation (mocorecon.kspace.density) and the automatic lambda.

Truths: the trajectory kind is known by construction; the ramp is judged by shell counts, since
density-compensated samples must fill every shell of a uniform kooshball in proportion to its
volume; the spokes' direction shares by Monte Carlo solid angles (nearest direction of random
unit vectors) and by hand-computed arcs in 2D; rotation invariance uses scipy rotations.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from mocorecon.errors import InputError
from mocorecon.kspace.density import radial_dimensions, radial_ramp, spoke_direction_weights, spoke_spacing
from mocorecon.reconstruction import ReconOptions, reconstruct_samples


def _kooshball(n_spokes: int, n: int) -> np.ndarray:
    """Golden-means kooshball (n_spokes, 2n, 3), cycles/FOV, full spokes through the centre."""
    i = np.arange(n_spokes)
    cos_pol = np.modf(i * 0.4656)[0] * 2 - 1
    az = 2 * math.pi * np.modf(i * 0.6823)[0]
    s = np.sqrt(1 - cos_pol**2)
    d = np.stack([s * np.cos(az), s * np.sin(az), cos_pol], -1)
    r = np.arange(-n, n) / 2.0
    return d[:, None, :] * r[None, :, None]


def test_trajectory_kinds() -> None:
    koosh = torch.from_numpy(_kooshball(200, 16))
    assert radial_dimensions(koosh) == 3
    ang = torch.arange(30) * 2.39996
    r = torch.arange(-16, 16) / 2.0
    spokes2d = torch.stack([torch.outer(torch.cos(ang), r), torch.outer(torch.sin(ang), r)], -1)
    assert radial_dimensions(spokes2d) == 2
    kz = torch.arange(8.0).repeat_interleave(30) - 4
    sos = torch.cat([spokes2d.repeat(8, 1, 1), kz[:, None, None].expand(-1, 32, 1)], -1)
    assert radial_dimensions(sos) == 2  # stack-of-stars: spokes in the read/phase plane
    t = torch.linspace(0, 1, 64)
    spiral = torch.stack([t * 8 * torch.cos(20 * t), t * 8 * torch.sin(20 * t)], -1)[None].repeat(4, 1, 1)
    assert radial_dimensions(spiral) == 0
    ky, kx = torch.meshgrid(torch.arange(-8.0, 8), torch.arange(-8.0, 8), indexing="ij")
    cart = torch.stack([kx, ky], -1)  # one line per ky: only ky = 0 passes through the centre
    assert radial_dimensions(cart) == 0
    assert spoke_spacing(koosh, 3) == 0.5


def test_ramp_fills_shells_by_volume() -> None:
    n = 16
    k = torch.from_numpy(_kooshball(int(round(math.pi / 2 * (2 * n) ** 2)), n)).reshape(-1, 3).T
    w = radial_ramp(k, 3, 0.5).numpy()
    r = k.norm(dim=0).numpy()
    radii = np.arange(2.0, n / 2, 0.5)  # the sample radii, away from the centre and the spoke tips
    lo, hi = radii - 0.25, radii + 0.25  # one shell around each
    mass = np.array([w[(r >= a) & (r < b)].sum() for a, b in zip(lo, hi)])
    volume = 4 / 3 * math.pi * (hi**3 - lo**3)
    ratio = mass / volume
    assert np.ptp(ratio) / ratio.mean() < 0.05
    unweighted = np.array([((r >= a) & (r < b)).sum() for a, b in zip(lo, hi)]) / volume
    assert np.ptp(unweighted) / unweighted.mean() > 1.0  # without weights the centre dominates
    assert abs(w.mean() - 1) < 1e-9


def test_ramp_is_rotation_invariant() -> None:
    k = torch.from_numpy(_kooshball(300, 12)).reshape(-1, 3).T
    R = torch.from_numpy(Rotation.from_rotvec([0.3, -0.2, 0.5]).as_matrix())
    torch.testing.assert_close(radial_ramp(R @ k, 3, 0.5), radial_ramp(k, 3, 0.5))


def _spokes_along(u: np.ndarray, n: int = 8, full: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """Spokes (R, 2n or n, d) along unit vectors ``u`` (R, d), and an all-true mask."""
    r = np.arange(-n, n) / 2.0 if full else np.arange(n) / 2.0
    k = torch.from_numpy(u[:, None, :] * r[None, :, None])
    return k, torch.ones(k.shape[:2], dtype=torch.bool)


def test_direction_shares_are_the_solid_angles_of_the_directions() -> None:
    rng = np.random.default_rng(3)
    u = rng.normal(size=(60, 3)) * np.array([1.0, 0.6, 0.3])  # bunched towards +-x: unequal cells
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    k, valid = _spokes_along(u)
    w = spoke_direction_weights(k, valid, 3).numpy()
    pts = np.concatenate([u, -u])  # a full spoke stands for both of its directions
    probe = rng.normal(size=(400_000, 3))
    owner = (probe @ pts.T).argmax(1)  # the nearest direction on the sphere: its Voronoi cell
    solid = np.bincount(owner, minlength=len(pts)) / len(probe) * len(pts)  # relative to the mean cell
    sigma = np.sqrt(solid * len(pts) / len(probe))  # binomial counting error of each estimate
    assert (np.abs(w[:, 9] - solid[:60]) < 5 * sigma[:60]).all()  # sample 9 lies on +u
    assert (np.abs(w[:, 0] - solid[60:]) < 5 * sigma[60:]).all()  # sample 0 on -u
    assert np.ptp(solid) > 2.0  # the directions are far from uniform
    assert np.allclose(w[:, 8], 0.5 * (w[:, 0] + w[:, 9]))  # the centre sample takes the mean


def test_direction_shares_in_2d_are_the_arcs_by_hand() -> None:
    ang = np.array([0.0, 0.2, 1.0])
    k, valid = _spokes_along(np.stack([np.cos(ang), np.sin(ang)], -1))
    w = spoke_direction_weights(k, valid, 2).numpy()[:, -1]  # the +u half of each spoke
    pi = math.pi  # directions 0, 0.2, 1.0, pi, pi + 0.2, pi + 1.0; a cell is half of both gaps
    arcs = np.array([(pi - 1.0) + 0.2, 0.2 + 0.8, 0.8 + (pi - 1.0)]) / 2
    np.testing.assert_allclose(w, arcs / (2 * pi / 6), rtol=1e-9)


def test_direction_shares_of_repeats_rotations_and_centre_out_spokes() -> None:
    i = np.arange(400)  # full spokes on a Fibonacci hemisphere: +-u cover the sphere evenly
    z = (i + 0.5) / 400
    az = i * math.pi * (3 - math.sqrt(5))
    u = np.stack([np.sqrt(1 - z**2) * np.cos(az), np.sqrt(1 - z**2) * np.sin(az), z], -1)
    koosh, valid = _spokes_along(u)
    w = spoke_direction_weights(koosh, valid, 3)
    assert float(w.std()) < 0.05 and abs(float(w.mean()) - 1) < 1e-9
    R = torch.from_numpy(Rotation.from_rotvec([0.4, -0.1, 0.7]).as_matrix())
    torch.testing.assert_close(spoke_direction_weights(koosh @ R.T, valid, 3), w)
    twice = torch.cat([koosh, koosh[:1]])  # spoke 0 acquired twice: the copies share its cell
    w2 = spoke_direction_weights(twice, torch.ones(twice.shape[:2], dtype=torch.bool), 3)
    cell = 4 * math.pi / 800  # mean cell of 400 full spokes; the repeat adds no direction
    torch.testing.assert_close(w2[0] * 4 * math.pi / 802, w[0] * cell / 2)
    torch.testing.assert_close(w2[400], w2[0])
    torch.testing.assert_close(w2[1:400] * 4 * math.pi / 802, w[1:] * cell)
    rng = np.random.default_rng(0)
    u = rng.normal(size=(300, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    out, ok = _spokes_along(u, full=False)  # centre-out: each spoke stands for +u only
    ok[:5, 4:] = False  # readouts cut short keep their direction
    w3 = spoke_direction_weights(out, ok, 3).numpy()
    pts = u
    probe = rng.normal(size=(200_000, 3))
    solid = np.bincount((probe @ pts.T).argmax(1), minlength=300) / len(probe) * 300
    assert (np.abs(w3[:, 3] - solid) < 5 * np.sqrt(solid * 300 / len(probe))).all()
    assert (w3[:5, 4:] == 1).all()


def test_ramp_on_a_cartesian_trajectory_is_refused() -> None:
    n = 8
    ky, kx = torch.meshgrid(torch.arange(-n // 2, n // 2.0), torch.arange(-n // 2, n // 2.0), indexing="ij")
    k = torch.stack([kx, ky], -1) * (2 * math.pi / n)  # rad/mm at 1 mm voxels, one readout per ky
    y = torch.randn(n, 1, n, dtype=torch.complex64)
    maps = torch.ones(1, n, n, dtype=torch.complex64)
    with pytest.raises(InputError, match="density_compensation ramp needs a radial trajectory"):
        reconstruct_samples(y, k, matrix=(n, n), voxel_size_mm=(1.0, 1.0), coil_maps=maps,
                            options=ReconOptions(density_compensation="ramp"))


def test_lambda_auto_follows_the_samples() -> None:
    """lambda: auto is 1e-3 without motion, 0.01 with motion (Cartesian), 0.2 for radial samples;
    a number overrides it (the sidecar's ``lambda``)."""
    n = 16
    ky, kx = torch.meshgrid(torch.arange(-n // 2, n // 2.0), torch.arange(-n // 2, n // 2.0), indexing="ij")
    k_cart = torch.stack([kx, ky], -1) * (2 * math.pi / n)  # rad/mm at 1 mm voxels
    ang = torch.arange(2 * n) * 2.39996
    r = torch.arange(-n, n) / 2.0 * (2 * math.pi / n)
    k_rad = torch.stack([torch.outer(torch.cos(ang), r), torch.outer(torch.sin(ang), r)], -1)
    maps = torch.ones(1, n, n, dtype=torch.complex64)
    opt = ReconOptions(max_iterations=2)

    def lam(k: torch.Tensor, motion: torch.Tensor | None = None, **kw: object) -> float:
        y = torch.randn(k.shape[0], 1, k.shape[1], dtype=torch.complex64)
        res = reconstruct_samples(y, k, matrix=(n, n), voxel_size_mm=(1.0, 1.0), coil_maps=maps, motion=motion,
                                  options=ReconOptions(max_iterations=2, **kw))
        return res.stats["lambda"]

    still = torch.eye(3, dtype=torch.float64).expand(n, 3, 3)
    assert lam(k_cart) == 1e-3 and opt.lam is None
    assert lam(k_cart, still) == 1e-2
    assert lam(k_rad) == 0.2
    assert lam(k_cart, still, lam=0.05) == 0.05
