"""extend_maps: nearest-neighbour growth of coil maps beyond their support, against a direct
value-copying implementation written out here; resample_unit_maps restricted to a support."""

from __future__ import annotations

import math

import torch

from mocorecon.coils.resample import extend_maps, normalize_maps, resample_unit_maps


def _grow_values(maps: torch.Tensor, mask: torch.Tensor, voxels: int) -> torch.Tensor:
    """The rule written out on the values: each pass, axis by axis and direction by direction,
    every unknown voxel next to a known one takes that neighbour's coil vector."""
    nd = mask.ndim
    x = maps * mask
    known = mask.clone()
    for _ in range(voxels):
        for axis in range(nd):
            for step in (1, -1):
                x_new, k_new = x.clone(), known.clone()
                for idx in torch.cartesian_prod(*[torch.arange(n) for n in mask.shape]).tolist():
                    j = list(idx)
                    j[axis] -= step
                    if not 0 <= j[axis] < mask.shape[axis]:
                        continue
                    if known[tuple(j)] and not known[tuple(idx)]:
                        x_new[(slice(None), *idx)] = x[(slice(None), *j)]
                        k_new[tuple(idx)] = True
                x, known = x_new, k_new
    return normalize_maps(x, known)


def test_growth_matches_the_rule_on_values() -> None:
    torch.manual_seed(0)
    N = (7, 6, 5)
    g = torch.meshgrid(*[torch.arange(n) - n / 2 + 0.5 for n in N], indexing="ij")
    mask = (g[0] / 2.5) ** 2 + (g[1] / 2) ** 2 + (g[2] / 1.5) ** 2 < 1
    maps = torch.randn(3, *N, dtype=torch.complex64)
    for voxels in (0, 1, 2, 5):
        torch.testing.assert_close(extend_maps(maps, mask, voxels), _grow_values(maps, mask, voxels))
    grown = extend_maps(maps, mask, 1)
    assert bool(((grown.abs() > 0).any(0) & ~mask).any())  # it did grow
    torch.testing.assert_close((grown.abs() ** 2).sum(0)[mask], torch.ones(int(mask.sum())))


def test_resampling_only_the_kept_support_is_exact() -> None:
    """resample_unit_maps(where=support) equals the full resampling cut to the support."""
    torch.manual_seed(1)
    N = (10, 9, 8)
    g = torch.meshgrid(*[torch.arange(n) - n / 2 + 0.5 for n in N], indexing="ij")
    support = (g[0] / 4) ** 2 + (g[1] / 3.5) ** 2 + (g[2] / 3) ** 2 < 1
    maps = normalize_maps(torch.randn(4, *N, dtype=torch.complex64), torch.ones(N, dtype=torch.bool))
    c, s = math.cos(0.1), math.sin(0.1)
    B = torch.tensor([[[c, -s, 0, 0.7], [s, c, 0, -0.4], [0, 0, 1, 0.3], [0, 0, 0, 1]],
                      [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]]], dtype=torch.float64)
    full = resample_unit_maps(maps, B, (2.0, 2.0, 2.5))
    kept = resample_unit_maps(maps, B, (2.0, 2.0, 2.5), where=support)
    torch.testing.assert_close(kept, full * support, rtol=1e-5, atol=1e-6)  # float32 rounding
    assert bool((kept[:, :, ~support] == 0).all()) and bool((kept[:, :, support].abs() > 0).any())


def test_normalize_maps_at_any_scale() -> None:
    """Unit root-sum-of-squares at scales where the plain norm overflows or underflows in
    float32 (1e25, 1e-25) as at O(1); zero outside the mask and where every coil is zero."""
    torch.manual_seed(2)
    N = (6, 5)
    base = torch.randn(3, *N, dtype=torch.complex64)
    base[:, 0, 0] = 0
    mask = torch.ones(N, dtype=torch.bool)
    mask[5, 4] = False
    direction = base / torch.linalg.vector_norm(base.to(torch.complex128), dim=0).clamp_min(1e-300).to(torch.float32)
    for scale in (1.0, 1e25, 1e-25):  # (float32's normal range: denormal maps are out of scope)
        out = normalize_maps(base * scale, mask)
        assert bool(torch.isfinite(torch.view_as_real(out)).all())
        rss = (out.abs().to(torch.float64) ** 2).sum(0)
        on = mask.clone()
        on[0, 0] = False
        torch.testing.assert_close(rss[on], torch.ones(int(on.sum()), dtype=torch.float64), rtol=1e-5, atol=1e-5)
        assert float(rss[~on].abs().max()) == 0.0
        torch.testing.assert_close(out[:, on], direction[:, on], rtol=1e-4, atol=1e-5)
