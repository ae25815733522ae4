"""Motion-free Cartesian fast path: a centred FFT with a sampling mask.

Same semantics and scaling as :class:`~mocorecon.operators.nufft.NUFFT` for on-grid samples
(``omega = 2 pi (m) / N``): the forward transform is the unnormalised centred DFT
``y[m] = sum_n x[n] exp(-2 pi i m (n - N//2) / N)``, and the adjoint is its exact adjoint.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from .base import LinearOperator

__all__ = ["CartesianSenseOp", "fftc", "ifftc", "grid_samples", "on_grid_indices"]


def fftc(x: Tensor, ndim: int) -> Tensor:
    """Centred, unnormalised forward FFT over the last ``ndim`` axes."""
    dims = tuple(range(-ndim, 0))
    return torch.fft.fftshift(torch.fft.fftn(torch.fft.ifftshift(x, dim=dims), dim=dims), dim=dims)


def ifftc(X: Tensor, ndim: int) -> Tensor:
    """Centred inverse FFT without the 1/N factor: the exact adjoint of :func:`fftc`."""
    dims = tuple(range(-ndim, 0))
    return torch.fft.fftshift(torch.fft.ifftn(torch.fft.ifftshift(X, dim=dims), dim=dims, norm="forward"),
                              dim=dims)


class CartesianSenseOp(LinearOperator):
    """``x (..., *N) -> mask * fftc(C x)`` of shape ``(..., C, *N)``.

    Parameters
    ----------
    maps : Tensor, shape (C, *N)
        Coil sensitivities.
    mask : Tensor, shape (*N)
        Real sampling weights ``w`` on the Cartesian grid (1 sampled, 0 not). The normal
        operator weighs by ``w^2``, so repeats counted ``n`` times take ``w = sqrt(n)``
        (with the data summed and divided by ``sqrt(n)``).
    """

    def __init__(self, maps: Tensor, mask: Tensor) -> None:
        super().__init__(tuple(maps.shape[1:]), tuple(maps.shape))
        self.nd = maps.ndim - 1
        self.register_buffer("maps", maps, persistent=False)
        self.register_buffer("mask", mask.to(maps.real.dtype), persistent=False)
        self.backend = "cartesian-fft"

    def forward(self, x: Tensor) -> Tensor:
        return fftc(x.unsqueeze(-self.nd - 1) * self.maps, self.nd) * self.mask

    def adjoint(self, y: Tensor) -> Tensor:
        return (ifftc(y * self.mask, self.nd) * self.maps.conj()).sum(-self.nd - 1)

    def normal(self, x: Tensor) -> Tensor:
        k = fftc(x.unsqueeze(-self.nd - 1) * self.maps, self.nd) * (self.mask * self.mask)
        return (ifftc(k, self.nd) * self.maps.conj()).sum(-self.nd - 1)


def on_grid_indices(omega: Tensor, im_size: tuple[int, ...]) -> Tensor | None:
    """Integer Cartesian indices (ndim, K) if every position (rad/voxel) is on the grid."""
    n = torch.as_tensor(im_size, dtype=omega.dtype, device=omega.device)[:, None]
    m = omega * n / (2 * math.pi)
    mr = torch.round(m)
    if m.numel() == 0 or (m - mr).abs().max() > 1e-4:
        return None
    idx = mr.long() + (n.long() // 2)
    if (idx < 0).any() or (idx >= n.long()).any():
        return None
    return idx


def grid_samples(y: Tensor, omega: Tensor, im_size: tuple[int, ...]) -> tuple[Tensor, Tensor] | None:
    """Put on-grid samples on the Cartesian grid for :class:`CartesianSenseOp`.

    Parameters
    ----------
    y : Tensor (C, K)
    omega : Tensor (ndim, K), rad/voxel

    Returns
    -------
    ygrid : Tensor (C, *N)
        Repeats summed and divided by ``sqrt(n)``; zero where nothing was sampled.
    weight : Tensor (*N)
        ``sqrt(n)``, the mask of :class:`CartesianSenseOp`. None when a sample is off the grid.
    """
    idx = on_grid_indices(omega, im_size)
    if idx is None:
        return None
    dev = y.device
    lin = torch.zeros(idx.shape[1], dtype=torch.long, device=dev)
    for d in range(len(im_size)):
        lin = lin * im_size[d] + idx[d]
    total = math.prod(im_size)
    counts = torch.zeros(total, dtype=torch.float64, device=dev).index_add_(
        0, lin, torch.ones(lin.numel(), dtype=torch.float64, device=dev)).reshape(im_size)
    ygrid = torch.zeros(y.shape[0], total, dtype=y.dtype, device=dev).index_add_(1, lin, y).reshape(
        y.shape[0], *im_size)
    weight = torch.sqrt(counts)
    ygrid = torch.where(counts > 0, ygrid / weight.clamp_min(1).to(y.dtype), torch.zeros_like(ygrid))
    return ygrid, weight
