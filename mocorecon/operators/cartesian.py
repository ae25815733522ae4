"""Motion-free Cartesian fast path: a centred FFT with a sampling mask.

Same semantics and scaling as :class:`~mocorecon.operators.nufft.NUFFT` for on-grid samples
(``omega = 2 pi (m) / N``): the forward transform is the unnormalised centred DFT
``y[m] = sum_n x[n] exp(-2 pi i m (n - N//2) / N)``, and the adjoint is its exact adjoint.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .base import LinearOperator

__all__ = ["CartesianSenseOp", "fftc", "ifftc"]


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
