"""Solving on the maps' support box (mocorecon.operators.support) is exact.

Truth: the explicit DFT of the whole grid, ``exp(-i omega . (n - N//2))`` summed over every
voxel, for maps that are zero outside a box. The box operator (its own smaller grid, plus the
offset phase) must give the same samples, its adjoint the same image inside the box, and its
Toeplitz normal operator the same ``E^H E x``. End to end, a motion-corrected recon with and
without the box gives the same image.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from operator_checks import dft_matrix

from mocorecon.operators import EncodingOperator
from mocorecon.operators.support import SupportBox, _smooth_size, box_of_maps, support_box


@pytest.mark.parametrize("n,expected", [(1, 1), (7, 8), (11, 12), (13, 15), (49, 50), (68, 72), (97, 100)])
def test_smooth_sizes(n: int, expected: int) -> None:
    assert _smooth_size(n) == expected


def test_box_of_a_mask() -> None:
    mask = torch.zeros(40, 16, 12, dtype=torch.bool)
    mask[9:22, 3:14, 0:12] = True
    box = support_box(mask)
    assert box is not None and box.grid == (40, 16, 12)
    # axis 0: 13 voxels -> 15, centred (one voxel each side); axis 1: 11 -> 12 (the extra voxel after); axis 2 full
    assert box.size == (15, 12, 12) and box.start == (8, 3, 0)
    assert bool(box.crop(mask).sum() == mask.sum())
    assert box.shift_voxels == (8 + 7 - 20, 3 + 6 - 8, 0)
    # a box at the edge is clipped into the grid
    edge = torch.zeros(40, 16, dtype=torch.bool)
    edge[35:40, 0:16] = True
    b = support_box(edge)
    assert b is not None and b.start[0] + b.size[0] == 40 and b.size == (5, 16)
    # nothing to gain, or nothing there: the whole grid
    assert support_box(torch.ones(40, 16, dtype=torch.bool)) is None
    assert support_box(torch.zeros(40, 16, dtype=torch.bool)) is None


def _maps_in_box(grid: tuple[int, ...], box: tuple[slice, ...], C: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    maps = torch.zeros(C, *grid, dtype=torch.complex128)
    inner = torch.randn(C, *(s.stop - s.start for s in box), generator=g, dtype=torch.complex128)
    maps[(slice(None), *box)] = inner
    return maps


@pytest.mark.parametrize("grid,box", [((24, 10, 8), (slice(5, 17), slice(1, 9), slice(0, 8))),
                                      ((21, 9), (slice(3, 12), slice(2, 7)))])
def test_box_operator_is_the_grid_operator(grid: tuple[int, ...], box: tuple[slice, ...]) -> None:
    rng = np.random.default_rng(3)
    C, K = 3, 300
    maps = _maps_in_box(grid, box, C, 1)
    omega = torch.from_numpy(rng.uniform(-np.pi, np.pi, (len(grid), K)))
    phi = torch.from_numpy(rng.uniform(-5, 5, K))
    x = torch.from_numpy(rng.standard_normal(grid) + 1j * rng.standard_normal(grid))
    # truth: the whole grid's DFT of C x, with the translation phase
    F = dft_matrix(grid, omega)
    y_true = np.exp(-1j * phi.numpy()) * (F @ (maps.numpy() * x.numpy()).reshape(C, -1).T).T  # (C, K)

    sb = box_of_maps(maps, grid)
    assert sb is not None and torch.equal(sb.embed(sb.crop(maps)), maps)
    op = EncodingOperator(sb.crop(maps), omega, phi + sb.phase(omega), backend="torchkbnufft",
                          dtype=torch.complex128)
    y = op(sb.crop(x)).numpy()
    assert np.linalg.norm(y - y_true) / np.linalg.norm(y_true) < 1e-2  # torchkbnufft's accuracy
    # adjoint: the grid's E^H y, which is zero outside the box
    adj_true = (maps.numpy().conj() * (F.conj().T @ (np.exp(1j * phi.numpy()) * y_true).T).T.reshape(C, *grid)).sum(0)
    adj = sb.embed(op.adjoint(torch.from_numpy(y_true))).numpy()
    assert np.linalg.norm(adj - adj_true) / np.linalg.norm(adj_true) < 1e-2
    # Toeplitz normal operator on the box = the grid's E^H E (phases cancel)
    F_box = dft_matrix(grid, omega)
    gram = (maps.numpy().conj() * (F_box.conj().T @ (F_box @ (maps.numpy() * x.numpy()).reshape(C, -1).T)).T
            .reshape(C, *grid)).sum(0)
    norm_box = sb.embed(op.normal(sb.crop(x))).numpy()
    assert np.linalg.norm(norm_box - gram) / np.linalg.norm(gram) < 1e-2


def test_exact_with_finufft_too() -> None:
    pytest.importorskip("finufft")
    rng = np.random.default_rng(5)
    grid, box = (32, 12, 10), (slice(9, 21), slice(0, 12), slice(2, 9))
    maps = _maps_in_box(grid, box, 2, 2)
    omega = torch.from_numpy(rng.uniform(-np.pi, np.pi, (3, 500)))
    x = torch.from_numpy(rng.standard_normal(grid) + 1j * rng.standard_normal(grid))
    F = dft_matrix(grid, omega)
    y_true = (F @ (maps.numpy() * x.numpy()).reshape(2, -1).T).T
    sb = box_of_maps(maps, grid)
    assert sb is not None
    op = EncodingOperator(sb.crop(maps), omega, sb.phase(omega), backend="finufft", dtype=torch.complex128)
    y = op(sb.crop(x)).numpy()
    assert np.linalg.norm(y - y_true) / np.linalg.norm(y_true) < 1e-5


def test_embed_crop_round_trip() -> None:
    sb = SupportBox((10, 8), (2, 1), (5, 6))
    x = torch.randn(3, 5, 6, dtype=torch.complex64)
    full = sb.embed(x)
    assert full.shape == (3, 10, 8) and torch.equal(sb.crop(full), x)
    assert float(full.abs().sum()) == pytest.approx(float(x.abs().sum()), rel=1e-6)


@pytest.mark.parametrize("backend,tol", [("finufft", 1e-4), ("torchkbnufft", 3e-3)])
def test_recon_with_and_without_the_box(backend: str, tol: float) -> None:
    """A moving 3D scan with 2x readout oversampling: the maps' support covers about half the
    readout axis; the image is the same either way, to the NUFFT's accuracy (torchkbnufft's
    interpolation error, about 1e-3, depends on the grid)."""
    from mocorecon.operators import available_backends

    if backend not in available_backends("cpu"):
        pytest.skip(f"{backend} is not installed")
    from mocorecon import Transform
    from mocorecon.kspace import cartesian_kspace
    from mocorecon.reconstruction import ReconOptions, reconstruct_samples

    N = (32, 12, 12)  # readout oversampled: the object lies in the central half
    dv = (2.0, 4.0, 4.0)
    u = [(torch.arange(n, dtype=torch.float64) - n // 2) * d for n, d in zip(N, dv)]
    X, Y, Z = torch.meshgrid(*u, indexing="ij")
    obj = (((X / 14) ** 2 + (Y / 18) ** 2 + (Z / 16) ** 2) < 1).to(torch.complex128)
    R = N[1] * N[2]
    k = cartesian_kspace(N[0], N[0] // 2, np.repeat(np.arange(N[1]), N[2]), np.tile(np.arange(N[2]), N[1]),
                         N[1] // 2, N[2] // 2, tuple(n * d for n, d in zip(N, dv)))  # (R, S, 3) rad/mm
    angles = torch.linspace(0, 4, R, dtype=torch.float64)
    motion = torch.stack([Transform.from_euler("z", float(a), degrees=True).matrix for a in angles])
    coils = torch.stack([torch.exp(1j * (X * c / 40 + Y / 50)) * (1 + 0.3 * c) for c in range(4)])
    # data from the explicit DFT of each readout's rotated positions (coils move with the scanner)
    from mocorecon.kspace import augment_kspace, to_rad_per_voxel

    aug = augment_kspace(k[..., :3], motion)
    om = to_rad_per_voxel(aug.k_rotated.reshape(-1, 3), torch.tensor(dv, dtype=torch.float64)).T
    F = torch.from_numpy(dft_matrix(N, om))
    y = (F @ (coils * obj).reshape(4, -1).T).T.reshape(4, R, N[0]) * torch.exp(-1j * aug.phi.reshape(1, R, N[0]))
    kspace = y.permute(1, 0, 2).to(torch.complex64)
    images = {}
    for use_box in (True, False):
        res = reconstruct_samples(kspace, k[..., :3], matrix=N, voxel_size_mm=dv, motion=motion,
                                  options=ReconOptions(max_iterations=8, image_tolerance=None, support_box=use_box,
                                                       backend=backend, coil_mode="dominant"))
        images[use_box] = res.image
        if use_box:
            box = res.stats["coil_maps"].get("solve_box")
            assert box is not None and box["size"][0] < N[0]
    diff = torch.linalg.vector_norm(images[True] - images[False]) / torch.linalg.vector_norm(images[False])
    assert float(diff) < tol
