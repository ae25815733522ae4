"""Reference frames and the motion frame chain (paper Eqs. 2-5, Fig. 2; DESIGN sections 1-2).

Frames
------
- **D**, device: the tracking system's own coordinates (camera or navigator), mm.
- **P**, patient: ISMRMRD patient coordinates, LPS, mm, relative to isocentre.
- **L**, logical: axes (read, phase, slice), origin at the acquisition's ``position``.

Transforms are named to-from: ``S0 = logical_from_patient``, ``X = patient_from_device``,
``Y = logical_from_device = S0 X`` (Eq. 3). Motion ``A`` maps a point's position at the
reference time to its position at time ``t`` in one frame.

Every function here is batched: leading dimensions broadcast (for example slices against
time points), and each accepts :class:`Transform` objects or ``(..., 4, 4)`` tensors. The
result is a :class:`Transform` if any input was one, else a plain tensor.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..errors import InputError
from .transforms import Transform

__all__ = [
    "PATIENT_POSITION_DEVICE",
    "magnet_cross_calibration",
    "patient_to_logical_motion",
    "slice_matrix",
    "logical_cross_calibration",
    "device_motion",
    "patient_motion",
    "logical_motion",
    "prospective_updates",
    "ProspectiveUpdate",
]

TransformLike = Transform | Tensor


def _to_transform(x: Any) -> Transform:
    return x if isinstance(x, Transform) else Transform.from_matrix(x)


def _wrap(result: Transform, *inputs: Any) -> TransformLike:
    return result if any(isinstance(i, Transform) for i in inputs) else result.matrix


def _vec3(x: Any, name: str) -> Tensor:
    t = torch.as_tensor(x, dtype=torch.float64) if not torch.is_tensor(x) else x.to(torch.float64)
    if t.shape[-1:] != (3,):
        raise InputError(f"slice_matrix: {name} must have shape (..., 3), got {tuple(t.shape)}")
    if not torch.isfinite(t).all():
        raise InputError(f"slice_matrix: {name} contains a non-finite value")
    return t


def slice_matrix(read_dir: Any, phase_dir: Any, slice_dir: Any, position: Any,
                 *, tol: float = 1e-4) -> Tensor:
    """The slice matrix ``S0 = logical_from_patient`` of an acquisition (paper Eq. 2).

    Parameters
    ----------
    read_dir, phase_dir, slice_dir : array-like, shape (..., 3)
        Unit direction cosines of the logical axes in the patient frame (LPS).
    position : array-like, shape (..., 3)
        Centre of the FOV in the patient frame (LPS, mm).
    tol : float
        Tolerance for unit length and orthogonality.

    Returns
    -------
    Tensor, shape (..., 4, 4), float64
        ``[[M^T, -M^T p], [0, 1]]`` with ``M = [read | phase | slice]`` (columns). Maps
        patient coordinates (mm) to logical coordinates (mm along read, phase, slice).

    Notes
    -----
    Both handednesses of ``(read, phase, slice)`` are accepted (scanners and converters
    differ); ``M`` only has to be orthonormal.
    """
    r, ph, s, p = (_vec3(read_dir, "read_dir"), _vec3(phase_dir, "phase_dir"),
                   _vec3(slice_dir, "slice_dir"), _vec3(position, "position"))
    r, ph, s, p = torch.broadcast_tensors(r, ph, s, p)
    for name, v in (("read_dir", r), ("phase_dir", ph), ("slice_dir", s)):
        dev = (torch.linalg.vector_norm(v, dim=-1) - 1).abs()
        if dev.numel() and dev.max() > tol:
            raise InputError(f"slice_matrix: {name} is not a unit vector "
                             f"(|norm - 1| = {dev.max().item():.3g})")
    for (na, a), (nb, b) in ((("read_dir", r), ("phase_dir", ph)),
                             (("read_dir", r), ("slice_dir", s)),
                             (("phase_dir", ph), ("slice_dir", s))):
        dot = (a * b).sum(-1).abs()
        if dot.numel() and dot.max() > tol:
            raise InputError(f"slice_matrix: {na} and {nb} are not orthogonal "
                             f"(|dot| = {dot.max().item():.3g})")
    M = torch.stack([r, ph, s], dim=-1)  # columns
    Mt = M.transpose(-1, -2)
    return Transform.from_rotation_translation(Mt, -(Mt @ p[..., None])[..., 0]).matrix


def logical_cross_calibration(S0: TransformLike, X: TransformLike) -> TransformLike:
    """``Y = S0 X = logical_from_device`` (paper Eq. 3), batched over slices."""
    return _wrap(_to_transform(S0) @ _to_transform(X), S0, X)


def device_motion(P: TransformLike, P_ref: TransformLike) -> TransformLike:
    """Motion seen by the device, ``A_dev = P P_ref^-1`` (paper Eq. 4).

    ``P`` (..., 4, 4) are marker poses (marker -> device) at the times of interest and
    ``P_ref`` the pose at the reference time.
    """
    return _wrap(_to_transform(P) @ _to_transform(P_ref).inverse(), P, P_ref)


def patient_motion(X: TransformLike, A_dev: TransformLike) -> TransformLike:
    """Motion in the patient frame, ``A = X A_dev X^-1`` (DESIGN section 2)."""
    Xt = _to_transform(X)
    return _wrap(Xt @ _to_transform(A_dev) @ Xt.inverse(), X, A_dev)


def logical_motion(Y: TransformLike, A_dev: TransformLike) -> TransformLike:
    """Motion in the logical frame, ``B = Y A_dev Y^-1`` (paper Eq. 5).

    Equivalently ``S0 A S0^-1`` with ``A`` the patient-frame motion. Broadcast ``Y`` of shape
    (S, 1, 4, 4) against ``A_dev`` (T, 4, 4) to get per-slice, per-time motion.
    """
    Yt = _to_transform(Y)
    return _wrap(Yt @ _to_transform(A_dev) @ Yt.inverse(), Y, A_dev)


def patient_to_logical_motion(S0: TransformLike, A: TransformLike) -> TransformLike:
    """``B = S0 A S0^-1``: patient-frame motion ``A`` (..., 4, 4) in the logical frame of the
    slice matrix ``S0`` (paper Eq. 5, written with ``A = X A_dev X^-1``)."""
    St = _to_transform(S0)
    return _wrap(St @ _to_transform(A) @ St.inverse(), S0, A)


#: ``device_from_patient`` of the magnet's own frame for each patient position (HFS, HFP, FFS
#: from twixtools, DESIGN section 2; FFP is their product, not checked against data). Each is
#: its own inverse, so it is also ``patient_from_device``: the default cross-calibration of
#: logs in scanner (magnet) coordinates, such as XPACE's.
PATIENT_POSITION_DEVICE: dict[str, np.ndarray] = {
    "HFS": np.diag([1.0, -1.0, -1.0, 1.0]),
    "HFP": np.diag([-1.0, 1.0, -1.0, 1.0]),
    "FFS": np.diag([-1.0, -1.0, 1.0, 1.0]),
    "FFP": np.diag([1.0, 1.0, 1.0, 1.0]),
}


def magnet_cross_calibration(patient_position: str) -> np.ndarray:
    """``patient_from_device`` (4, 4) of a log in magnet coordinates for a patient position.

    Raises
    ------
    KeyError
        For positions without a known transform (see :data:`PATIENT_POSITION_DEVICE`).
    """
    return PATIENT_POSITION_DEVICE[patient_position.upper()].copy()


@dataclass(frozen=True)
class ProspectiveUpdate:
    """Updated slice geometry that keeps slices locked to the moving object (paper Fig. 2).

    All fields have leading shape ``(T, S)``: time points, then slices.

    Attributes
    ----------
    logical_from_patient : Tensor (T, S, 4, 4)
        ``S(t) = S0 A(t)^-1``.
    read_dir, phase_dir, slice_dir : Tensor (T, S, 3)
        Updated direction cosines, patient frame (LPS).
    position : Tensor (T, S, 3)
        Updated FOV centre, patient frame (LPS, mm).
    logical_motion : Tensor (T, S, 4, 4)
        ``B(t) = Y A_dev(t) Y^-1``, motion in each slice's initial logical frame.
    """

    logical_from_patient: Tensor
    read_dir: Tensor
    phase_dir: Tensor
    slice_dir: Tensor
    position: Tensor
    logical_motion: Tensor


def prospective_updates(S0: TransformLike, X: TransformLike, device_poses: TransformLike,
                        reference_pose: TransformLike) -> ProspectiveUpdate:
    """Slice updates for prospective correction, vectorised over time and slices.

    Parameters
    ----------
    S0 : (S, 4, 4) or (4, 4)
        Initial ``logical_from_patient`` per slice.
    X : (4, 4)
        ``patient_from_device`` cross-calibration.
    device_poses : (T, 4, 4)
        Marker poses in the device frame.
    reference_pose : (4, 4)
        Marker pose at the reference time.

    Returns
    -------
    ProspectiveUpdate
        Per time point and slice: ``S(t) = S0 A(t)^-1`` and the matching direction cosines
        and position, plus ``B(t)``. A point fixed to the marker keeps constant logical
        coordinates under ``S(t)``.
    """
    S0m = _to_transform(S0).matrix
    if S0m.ndim == 2:
        S0m = S0m[None]
    Xt = _to_transform(X).to(S0m.dtype)
    P = _to_transform(device_poses).to(S0m.dtype)
    P_ref = _to_transform(reference_pose).to(S0m.dtype)
    A = Xt @ (P @ P_ref.inverse()) @ Xt.inverse()  # patient-frame motion, (T, 4, 4)
    S0_inv = Transform(S0m, _validate=False).inverse().matrix  # patient_from_logical, (S, 4, 4)
    # Every output is linear in the 16 entries of A (or A^-1), so each one is a single GEMM
    # against a per-slice Kronecker factor: row-major vec(L X R) = (L kron R^T) vec(X).
    eye = torch.eye(4, dtype=S0m.dtype, device=S0m.device)
    T, n_s = A.matrix.shape[0], S0m.shape[0]

    def chain(X_t: Tensor, left: Tensor, right: Tensor) -> Tensor:
        kron = torch.einsum("sij,skl->sikjl", left, right.transpose(-1, -2)).reshape(n_s * 16, 16)
        return (X_t.reshape(T, 16) @ kron.T).reshape(T, n_s, 4, 4)

    S_t = chain(A.inverse().matrix, S0m, eye.expand_as(S0m))  # S0 A^-1
    patient_from_logical_t = chain(A.matrix, eye.expand_as(S0m), S0_inv)  # A S0^-1
    B = chain(A.matrix, S0m, S0_inv)  # S0 A S0^-1
    M_t = patient_from_logical_t[..., :3, :3]
    return ProspectiveUpdate(
        logical_from_patient=S_t,
        read_dir=M_t[..., 0],
        phase_dir=M_t[..., 1],
        slice_dir=M_t[..., 2],
        position=patient_from_logical_t[..., :3, 3],
        logical_motion=B,
    )
