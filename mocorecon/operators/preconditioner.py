"""A circulant preconditioner for the Toeplitz normal operator (T. Chan's optimal circulant).

With unit-norm coil maps (``sum_c |C_c|^2 = 1``) the normal operator
``E^H W E = sum_s sum_c C_sc^H T_s C_sc`` is close to ``sum_s T_s``, a Toeplitz matrix with
generator ``K[m] = sum_j w_j exp(+i omega_j . m)``. Its best circulant approximation in the
Frobenius norm (T. Chan 1988; block-circulant in several dimensions) has the generator

    c[j] = sum_{m = j mod N} prod_d (1 - |m_d| / N_d) K[m],   m in [-N+1, N-1],

whose DFT gives the eigenvalues ``c_hat``. The preconditioner applies
``M^-1 = F^H diag(1 / (c_hat + lambda)) F`` with two FFTs on the image grid (the normal
operator costs two per coil and state on the 2x grid). Eigenvalues are floored at
``floor * max(c_hat)``, so directions the samples barely reach are not amplified without bound.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
from torch import Tensor

__all__ = ["circulant_eigenvalues", "circulant_preconditioner"]


def circulant_eigenvalues(kernels: Tensor, im_size: Sequence[int]) -> Tensor:
    """Eigenvalues (*N), real, of T. Chan's circulant approximation of ``sum_s T_s``.

    Parameters
    ----------
    kernels : Tensor, shape (S, *2N) or (*2N), complex
        Kernel FFTs from :func:`mocorecon.operators.toeplitz.toeplitz_kernel` (circular
        index ``i`` holds ``K[m]`` with ``m = i`` for ``i < N`` and ``m = i - 2N`` above).
    im_size : sequence of int
        The image grid ``N``.
    """
    N = tuple(int(n) for n in im_size)
    nd = len(N)
    k = kernels.reshape(-1, *kernels.shape[-nd:]).sum(0)
    gen = torch.fft.ifftn(k, dim=tuple(range(-nd, 0)))  # K[m] at circular indices, (*2N)
    for d, n in enumerate(N):
        i = torch.arange(2 * n, device=gen.device)
        m = torch.where(i < n, i, i - 2 * n).to(gen.real.dtype)
        w = (1 - m.abs() / n).clamp_min(0)
        shape = [1] * nd
        shape[d] = 2 * n
        gen = gen * w.reshape(shape).to(gen.dtype)
        # fold i and i + N (m and m - N) onto j = m mod N
        gen = gen.movedim(d, 0)
        gen = (gen[:n] + gen[n:]).movedim(0, d)
    return torch.fft.fftn(gen, dim=tuple(range(-nd, 0))).real


def circulant_preconditioner(kernels: Tensor, im_size: Sequence[int], lam_abs: float, *,
                             floor: float = 1e-2) -> Callable[[Tensor], Tensor]:
    """``v -> F^H diag(1 / (max(c_hat, floor max c_hat) + lam_abs)) F v`` on images (..., *N).

    ``kernels`` and ``im_size`` as in :func:`circulant_eigenvalues`; ``lam_abs`` the absolute
    Tikhonov weight of the system ``(E^H W E + lam_abs I) x = b``."""
    nd = len(tuple(im_size))
    ev = circulant_eigenvalues(kernels, im_size)
    ev = torch.maximum(ev, floor * ev.max()) + float(lam_abs)
    inv = (1.0 / ev).to(kernels.dtype)
    dims = tuple(range(-nd, 0))

    def apply(v: Tensor) -> Tensor:
        return torch.fft.ifftn(torch.fft.fftn(v, dim=dims) * inv, dim=dims)

    return apply
