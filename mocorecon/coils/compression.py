"""SVD coil compression (Buehrer 2007, Huang 2008): one linear map over coils for every sample.

The coil covariance of all samples, ``sum y y^H``, is accumulated in float64 in blocks
(bounded memory) and eigen-decomposed; its strongest eigenvectors ``U`` (C, V) give virtual
coils ``U^H y``. Being one map over coils, it is exact under motion: calibration data and coil
maps take the same map.
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["svd_compression"]


def svd_compression(y: Tensor, *, coil_dim: int = 0, virtual_coils: int = 0, energy: float = 0.0,
                    block: int = 1 << 16) -> tuple[Tensor, int, float]:
    """The compression matrix of samples ``y`` (complex, coils on ``coil_dim``, any other axes).

    ``virtual_coils`` (> 0) keeps that many; otherwise the fewest that keep ``energy`` (a
    fraction in (0, 1]) of the samples' energy. Returns ``U^H`` (V, C) complex64, ``V`` and the
    fraction of the energy kept."""
    yc = y.movedim(coil_dim, 0)
    C = yc.shape[0]
    flat = yc.reshape(C, -1) if yc.is_contiguous() else None
    cov = torch.zeros(C, C, dtype=torch.complex128, device=y.device)
    if flat is not None:
        for k0 in range(0, flat.shape[1], block):
            blk = flat[:, k0:k0 + block].to(torch.complex128)
            cov += blk @ blk.conj().T
    else:  # blocks along the first other axis (no full copy of a strided view)
        step = max(1, block // max(1, yc[0, :1].numel()))
        for r0 in range(0, yc.shape[1], step):
            blk = yc[:, r0:r0 + step].reshape(C, -1).to(torch.complex128)
            cov += blk @ blk.conj().T
    evals, evecs = torch.linalg.eigh(cov)
    evals, evecs = evals.flip(0).clamp_min(0), evecs.flip(1)
    frac = torch.cumsum(evals, 0) / evals.sum().clamp_min(1e-300)
    if virtual_coils > 0:
        n = min(int(virtual_coils), C)
    else:
        n = int(torch.searchsorted(frac, torch.tensor([min(float(energy), 1.0)], dtype=frac.dtype,
                                                       device=frac.device)).item()) + 1
        n = min(max(n, 1), C)
    return evecs[:, :n].conj().T.to(torch.complex64), n, float(frac[n - 1])
