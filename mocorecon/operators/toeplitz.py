"""Toeplitz normal operator: ``F^H W F`` as a convolution on the 2x grid (DESIGN section 3).

For sample positions ``omega`` (rad/voxel) and weights ``w``, ``F^H W F x`` is the linear
convolution of ``x`` with ``K[m] = sum_j w_j exp(+i omega_j . m)``, ``m`` in ``[-N, N-1]``.
Embedding it in a circular convolution on the ``2N`` grid makes it two FFTs per coil. Without autograd, the padded input
lives in a buffer reused across calls, so an iteration costs little more than two bare FFTs
per coil (see ``scripts/bench.py``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from .base import LinearOperator
from .nufft import NUFFT, fast_options

__all__ = ["toeplitz_kernel", "ToeplitzNormal"]


def toeplitz_kernel(omega: Tensor, im_size: Sequence[int], weights: Tensor | None = None, *,
                    backend: str = "auto", dtype: torch.dtype = torch.complex64) -> Tensor:
    """The FFT of the Toeplitz kernel on the 2x grid.

    Parameters
    ----------
    omega : Tensor, shape (ndim, K)
        Sample positions, rad/voxel (the rotated positions; translations do not enter).
    im_size : sequence of int
        Image grid ``N``.
    weights : Tensor, shape (K,), optional
        Real sample weights (default: ones).

    Returns
    -------
    Tensor, shape (*2N), complex
        ``fft(ifftshift(K))``, ready for :class:`ToeplitzNormal`.
    """
    im_size = tuple(int(n) for n in im_size)
    grid2 = tuple(2 * n for n in im_size)
    w = torch.ones(omega.shape[1], dtype=dtype, device=omega.device) if weights is None \
        else weights.to(dtype)
    # complex64: finufft at upsampfac 1.25 and eps 3e-5 (the float32 floor there), 3.6x faster on
    # the 2x grid than the default, kernel FFT within 5e-5 of an exact one (measured at 128x64x64)
    K = NUFFT(grid2, omega, backend=backend, dtype=dtype, **fast_options(dtype)).adjoint(w)  # m + N holds K[m]
    K = torch.fft.ifftshift(K)
    return torch.fft.fftn(K)


class ToeplitzNormal(LinearOperator):
    """``E^H E x = sum_s sum_c C_sc^H T_s C_sc x`` with two FFTs per coil and state.

    Parameters
    ----------
    kernels : Tensor, shape (S, *2N)
        Kernel FFTs from :func:`toeplitz_kernel`, one per motion state.
    maps : Tensor, shape (S, C, *N)
        Coil sensitivities per motion state.
    coil_chunk : int
        Coils processed together (bounds memory on large grids).
    """

    def __init__(self, kernels: Tensor, maps: Tensor, *, coil_chunk: int = 8) -> None:
        im_size = tuple(maps.shape[2:])
        super().__init__(im_size, im_size)
        self.im_size = im_size
        self.coil_chunk = coil_chunk
        self.register_buffer("kernels", kernels, persistent=False)
        self.register_buffer("maps", maps, persistent=False)

    def forward(self, x: Tensor) -> Tensor:
        if torch.is_grad_enabled() and (x.requires_grad or self.maps.requires_grad):
            return self._forward_autograd(x)
        lead = x.shape[: x.ndim - len(self.im_size)]
        xb = x.reshape(-1, *self.im_size)
        out = torch.stack([self._forward_workspace(v) for v in xb])
        return out.reshape(*lead, *self.im_size)

    def _workspace(self, n: int, dtype: torch.dtype, device: torch.device) -> Tensor:
        """Zero-padded input buffer (n, *2N), reused across calls: only its first octant is
        ever written, so the rest stays zero."""
        ws = getattr(self, "_ws", None)
        if ws is None or ws.shape[0] != n or ws.dtype != dtype or ws.device != device:
            ws = torch.zeros(n, *(2 * m for m in self.im_size), dtype=dtype, device=device)
            self._ws = ws
        return ws

    def _forward_workspace(self, x: Tensor) -> Tensor:
        """One image (*N) without autograd: the padded input buffer is reused.

        The FFTs allocate their outputs: measured on the 2-core CPU, writing into preallocated
        outputs (``out=``) is slower at 128^3 (an extra copy), and no faster at 64^3.
        """
        nd = len(self.im_size)
        dims = tuple(range(-nd, 0))
        crop = (slice(None),) + tuple(slice(0, m) for m in self.im_size)
        out = torch.zeros_like(x)
        chunk = min(self.coil_chunk, self.maps.shape[1])
        pad = self._workspace(chunk, x.dtype, x.device)
        for s in range(self.maps.shape[0]):
            kern = self.kernels[s]
            for c0 in range(0, self.maps.shape[1], chunk):
                m = self.maps[s, c0 : c0 + chunk]
                c = m.shape[0]
                torch.mul(m, x, out=pad[crop][:c])
                if c < chunk:
                    pad[c:].zero_()
                spec = torch.fft.fftn(pad, dim=dims)
                spec.mul_(kern)
                spec = torch.fft.ifftn(spec, dim=dims)
                out += (spec[crop][:c] * m.conj()).sum(0)
        return out

    def _forward_autograd(self, x: Tensor) -> Tensor:
        nd = len(self.im_size)
        dims = tuple(range(-nd, 0))
        grid2 = tuple(2 * m for m in self.im_size)
        crop = (Ellipsis,) + tuple(slice(0, m) for m in self.im_size)
        out = torch.zeros_like(x)
        for s in range(self.maps.shape[0]):
            m = self.maps[s]
            xc = x.unsqueeze(-nd - 1) * m  # (..., C, *N)
            y = torch.fft.ifftn(torch.fft.fftn(xc, s=grid2, dim=dims) * self.kernels[s], dim=dims)[crop]
            out = out + (y * m.conj()).sum(-nd - 1)
        return out

    def adjoint(self, y: Tensor) -> Tensor:
        return self.forward(y)  # self-adjoint
