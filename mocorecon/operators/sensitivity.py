"""Coil-sensitivity and per-sample phase operators."""

from __future__ import annotations

import torch
from torch import Tensor

from .base import LinearOperator

__all__ = ["SensitivityOp", "PhaseOp"]


class SensitivityOp(LinearOperator):
    """Multiply an image by coil sensitivities: ``x (..., *N) -> (..., C, *N)``.

    Parameters
    ----------
    maps : Tensor, shape (C, *N)
        Complex coil sensitivities on the reconstruction grid (reference-pose logical frame).
    """

    def __init__(self, maps: Tensor) -> None:
        super().__init__(tuple(maps.shape[1:]), tuple(maps.shape))
        self.register_buffer("maps", maps, persistent=False)

    def forward(self, x: Tensor) -> Tensor:
        return x.unsqueeze(-len(self.ishape) - 1) * self.maps

    def adjoint(self, y: Tensor) -> Tensor:
        return (y * self.maps.conj()).sum(dim=-len(self.ishape) - 1)

    def normal(self, x: Tensor) -> Tensor:
        return x * (self.maps.abs() ** 2).sum(0)


class PhaseOp(LinearOperator):
    """Per-sample phase ``exp(-i phi)`` (DESIGN section 3): ``y (..., K) -> y * exp(-i phi)``.

    Parameters
    ----------
    phi : Tensor, shape (K,)
        Phase in rad, the 4th component of the transformed augmented k-vector ``B^T k4``.
        Gradients flow to ``phi`` (and from there to the motion parameters).
    """

    def __init__(self, phi: Tensor) -> None:
        super().__init__((phi.shape[-1],), (phi.shape[-1],))
        self.register_buffer("phi", phi, persistent=False)  # moves with .to(); keeps its graph

    def _phasor(self, dtype: torch.dtype) -> Tensor:
        return torch.polar(torch.ones_like(self.phi), -self.phi).to(dtype)

    def forward(self, y: Tensor) -> Tensor:
        return y * self._phasor(y.dtype)

    def adjoint(self, y: Tensor) -> Tensor:
        return y * self._phasor(y.dtype).conj()

    def normal(self, y: Tensor) -> Tensor:
        return y
