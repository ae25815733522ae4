"""Analytic radial density compensation (mocorecon.kspace.density) and the automatic lambda.

Truths: the trajectory kind is known by construction; the ramp is judged by shell counts, since
density-compensated samples must fill every shell of a uniform kooshball in proportion to its
volume; rotation invariance uses scipy rotations.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from mocorecon.errors import InputError
from mocorecon.kspace.density import radial_dimensions, radial_ramp, spoke_spacing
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
