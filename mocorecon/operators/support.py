"""The solve box: the bounding box of the coil maps' support, where the image can be non-zero.

Estimated maps are zero outside the object's support, so ``E x`` ignores the image there and
``E^H`` never writes there: CG's iterates (``x_0 = 0``, updates in the range of ``E^H``) stay
zero outside it. The problem can be solved on the support's bounding box instead of the whole
grid, exactly. With the usual 2x readout oversampling the object fills about half the
readout axis, so the Toeplitz FFTs, kernels and NUFFT grids shrink by nearly 2x.

On a box of size ``Nb`` at index offset ``o`` of the grid ``N``, the encoding of a voxel ``n = o + n'``
is ``exp(-i omega . (n - N//2)) = exp(-i omega . (n' - Nb//2)) exp(-i omega . d)`` with
``d = o + Nb//2 - N//2`` (voxels): the box's NUFFT plus one extra phase per sample
(:meth:`SupportBox.phase`), which ``E^H E`` cancels (the Toeplitz kernel depends only on the
sample positions).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["SupportBox", "box_of_maps", "support_box"]

#: Keep the whole grid unless the box has at most this fraction of its voxels.
_MIN_GAIN = 0.9


def _smooth_size(n: int) -> int:
    """Smallest integer >= n with no prime factor above 5 (fast FFT lengths, also when doubled)."""
    m = max(1, int(n))
    while True:
        k = m
        for p in (2, 3, 5):
            while k % p == 0:
                k //= p
        if k == 1:
            return m
        m += 1


@dataclass(frozen=True)
class SupportBox:
    """A sub-box of the grid ``grid`` (voxel index ``start`` to ``start + size``, per axis)."""

    grid: tuple[int, ...]
    start: tuple[int, ...]
    size: tuple[int, ...]

    @property
    def slices(self) -> tuple[slice, ...]:
        return tuple(slice(s, s + n) for s, n in zip(self.start, self.size))

    @property
    def shift_voxels(self) -> tuple[int, ...]:
        """``d = start + size//2 - grid//2`` per axis: the box centre's offset (voxels)."""
        return tuple(s + n // 2 - g // 2 for s, n, g in zip(self.start, self.size, self.grid))

    def crop(self, x: Tensor) -> Tensor:
        """(..., *grid) -> (..., *size)."""
        return x[(Ellipsis, *self.slices)]

    def embed(self, x: Tensor) -> Tensor:
        """(..., *size) -> (..., *grid), zero outside the box."""
        nd = len(self.grid)
        out = x.new_zeros(*x.shape[: x.ndim - nd], *self.grid)
        out[(Ellipsis, *self.slices)] = x
        return out

    def phase(self, omega: Tensor) -> Tensor:
        """``omega . d`` (K,), rad, for sample positions ``omega`` (nd, K) in rad/voxel: the
        phase (applied as ``exp(-i phase)``, like the translation phase) that makes the box's
        encoding equal the grid's."""
        d = torch.as_tensor(self.shift_voxels, dtype=omega.dtype, device=omega.device)
        return (omega * d[:, None]).sum(0)


def support_box(support: Tensor) -> SupportBox | None:
    """The solve box of a support mask (*N, bool): its bounding box, each size rounded up to an
    FFT-friendly length and centred on the bounding box (clipped to the grid). None when the
    mask is empty or the box keeps more than 90% of the grid."""
    grid = tuple(int(n) for n in support.shape)
    if not bool(support.any()):
        return None
    start, size = [], []
    for a, n in enumerate(grid):
        other = tuple(i for i in range(len(grid)) if i != a)
        idx = torch.nonzero(support.any(dim=other) if other else support).flatten()
        lo, hi = int(idx.min()), int(idx.max()) + 1
        m = min(n, _smooth_size(hi - lo))
        s = min(max(0, lo - (m - (hi - lo)) // 2), n - m)
        start.append(s)
        size.append(m)
    frac = 1.0
    for m, n in zip(size, grid):
        frac *= m / n
    if frac > _MIN_GAIN:
        return None
    return SupportBox(grid, tuple(start), tuple(size))


def box_of_maps(maps: Tensor, grid: Sequence[int]) -> SupportBox | None:
    """:func:`support_box` of maps (..., *grid): wherever any map of any coil is non-zero."""
    nd = len(grid)
    lead = tuple(range(maps.ndim - nd))
    return support_box((maps != 0).any(dim=lead) if lead else maps != 0)
