"""Linear operators: NUFFT backends, coils, phases, augmented SENSE encoding, Toeplitz."""

from .base import AdjointOperator, ComposedOperator, LinearOperator
from .cartesian import CartesianSenseOp, fftc, ifftc
from .encoding import EncodingOperator
from .nufft import NUFFT, available_backends, resolve_backend
from .sensitivity import PhaseOp, SensitivityOp
from .toeplitz import ToeplitzNormal, toeplitz_kernel

__all__ = [
    "AdjointOperator",
    "CartesianSenseOp",
    "ComposedOperator",
    "EncodingOperator",
    "LinearOperator",
    "NUFFT",
    "PhaseOp",
    "SensitivityOp",
    "ToeplitzNormal",
    "available_backends",
    "fftc",
    "ifftc",
    "resolve_backend",
    "toeplitz_kernel",
]
