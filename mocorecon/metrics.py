"""Image-quality metrics against a reference (for the demo, tests and benchmarks)."""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["nrmse", "ssim"]


def _mag(x: Any) -> Tensor:
    return torch.as_tensor(x).abs().to(torch.float64)


def nrmse(image: Any, reference: Any, mask: Any | None = None) -> float:
    """``||s |x| - |ref||| / ||ref||`` with the least-squares scale ``s`` (intensity units of a
    reconstruction are arbitrary), over ``mask`` if given."""
    a, b = _mag(image), _mag(reference)
    if mask is not None:
        m = torch.as_tensor(mask, dtype=torch.bool)
        a, b = a[m], b[m]
    s = (a * b).sum() / (a * a).sum().clamp_min(1e-30)
    return float((s * a - b).norm() / b.norm().clamp_min(1e-30))


def ssim(image: Any, reference: Any, *, window: int = 7) -> float:
    """Mean structural similarity of magnitudes (2D or 3D), after the same scale fit as
    :func:`nrmse`; uniform ``window``-voxel neighbourhoods, data range = max of the reference."""
    a, b = _mag(image), _mag(reference)
    a = a * (a * b).sum() / (a * a).sum().clamp_min(1e-30)
    a, b = a.squeeze(), b.squeeze()
    nd = a.ndim
    pool = F.avg_pool3d if nd == 3 else F.avg_pool2d
    L = float(b.max()) or 1.0
    c1, c2 = (0.01 * L) ** 2, (0.03 * L) ** 2
    x, y = a[None, None], b[None, None]
    k = min(window, *a.shape)

    def mean(t: Tensor) -> Tensor:
        return pool(t, kernel_size=k, stride=1)

    mx, my = mean(x), mean(y)
    vx, vy, cxy = mean(x * x) - mx**2, mean(y * y) - my**2, mean(x * y) - mx * my
    s = ((2 * mx * my + c1) * (2 * cxy + c2)) / ((mx**2 + my**2 + c1) * (vx + vy + c2))
    return float(s.mean())
