"""Slice geometry from a Siemens protocol (``sNormal``, ``dInPlaneRot``, ``sPosition``).

This follows the rules of the Siemens gradient system library (GSL) as described by the
public ports of ``fGSLClassOri`` and ``fGSLCalcPRS`` (spec2nii ``spec2nii/GSL/gslfunctions.py``
and retroMoCoBox ``fatnavtools/getSiemensRotMatAndShift.m``).

Frames and units
----------------
- **Siemens SCT / PCS** (patient coordinate system) vectors are ``(dSag, dCor, dTra)``. Their
  positive directions are Left, Posterior and Head, so they are the DICOM / ISMRMRD LPS
  patient frame **P** of DESIGN section 1, for every patient position (the PCS is fixed to
  the patient; ``tPatientPosition`` only enters between the PCS and the magnet's device
  frame XYZ, for instance ``diag(1, -1, -1)`` for head-first supine). siemens_to_ismrmrd
  copies ``sSlicePosVec`` (Sag, Cor, Tra) into ``position`` unchanged, which relies on the
  same identity. Positions are in mm.
- Angles are in radians (``dInPlaneRot`` is stored in radians in the protocol).

Axis and sign conventions
-------------------------
With ``n`` the normalised slice normal:

1. The main orientation is the axis with the largest ``|component|`` of ``n``. Components
   within ``1e-6`` of each other count as equal (``fGSLAlmEqual``); ties go to transverse
   over coronal and sagittal, and to coronal over sagittal.
2. The initial phase-encoding vector ``p0`` is the unit vector perpendicular to ``n`` in the
   plane spanned by ``n`` and one patient axis: transverse ``(0, n_tra, -n_cor)``, coronal
   ``(n_cor, -n_sag, 0)``, sagittal ``(-n_cor, n_sag, 0)``, each normalised. For pure
   normals this is A>>P (``+P``) for transverse and sagittal, R>>L (``+L``) for coronal.
3. ``read0 = n x p0`` (GSL: ``GR = GS x GP``).
4. The in-plane rotation ``phi`` gives ``phase = cos(phi) p0 - sin(phi) read0`` and
   ``read = n x phase = cos(phi) read0 + sin(phi) p0``: both vectors turn by ``-phi`` about
   ``n`` by the right-hand rule.

Hence ``phase x read = slice`` and **``read x phase = -slice``**: ``M = [read | phase |
slice]`` has determinant -1. ``[phase | read | slice]`` is the proper rotation whose
quaternion Siemens stores in the MDH (``aflQuaternion``), and siemens_to_ismrmrd writes its
columns to ``phase_dir``, ``read_dir`` and ``slice_dir``; so the vectors here are the ISMRMRD
``read_dir``, ``phase_dir`` and ``slice_dir`` of the same acquisition (checked against the
MDH of a real VE twix file in the tests).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import numpy.typing as npt
import torch

from ..errors import InputError
from .frames import slice_matrix

__all__ = [
    "GSL_EQUAL_TOLERANCE",
    "classify_orientation",
    "siemens_prs_directions",
    "slice_matrix_from_siemens",
]

Orientation = Literal["sagittal", "coronal", "transverse"]

#: Two ``|components|`` of the unit normal closer than this count as equal (``fGSLAlmEqual``).
GSL_EQUAL_TOLERANCE = 1e-6

_SAGITTAL, _CORONAL, _TRANSVERSE = 0, 1, 2
_NAMES = np.array(["sagittal", "coronal", "transverse"])


def _unit_normal(normal_sct: npt.ArrayLike) -> np.ndarray:
    """Validate and normalise Siemens normals of shape (..., 3)."""
    try:
        n = np.asarray(normal_sct, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"Siemens sNormal is not numeric: {exc}") from None
    if n.ndim == 0 or n.shape[-1] != 3:
        raise InputError(f"Siemens sNormal must have shape (..., 3) as (dSag, dCor, dTra), "
                         f"got {n.shape}")
    if not np.isfinite(n).all():
        raise InputError("Siemens sNormal contains a non-finite value")
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    if (norm == 0).any():
        raise InputError("Siemens sNormal is the zero vector; it must be a non-zero "
                         "(dSag, dCor, dTra)")
    return n / norm


def _orientation_codes(n: np.ndarray) -> np.ndarray:
    """GSL main orientation (0 sagittal, 1 coronal, 2 transverse) of unit normals (..., 3)."""
    s, c, t = np.abs(n[..., 0]), np.abs(n[..., 1]), np.abs(n[..., 2])
    tol = GSL_EQUAL_TOLERANCE
    eq_sc, eq_st, eq_ct = np.abs(s - c) <= tol, np.abs(s - t) <= tol, np.abs(c - t) <= tol
    # The fGSLClassOri conditions, with the terms implied by others dropped; evaluated in
    # the GSL's order (transverse, then coronal, then sagittal).
    tra = ((eq_sc & eq_st) | (eq_sc & (s < t)) | (eq_st & (s > c)) | (eq_ct & (c > s))
           | ((t > s) & (t > c)))
    cor = ~tra & ((eq_sc & (s > t)) | (eq_st & (s < c)) | ((c > s) & (c > t)))
    sag = ~tra & ~cor & ((eq_ct & (c < s)) | ((s > c) & (s > t)))
    if not (tra | cor | sag).all():  # not reachable for finite input; kept as a guard
        bad = n[~(tra | cor | sag)][0]
        raise InputError(f"Siemens sNormal {bad.tolist()} has no GSL main orientation")
    return np.where(tra, _TRANSVERSE, np.where(cor, _CORONAL, _SAGITTAL))


def classify_orientation(normal: npt.ArrayLike) -> Orientation | np.ndarray:
    """Main orientation of a slice normal by the Siemens GSL rules (``fGSLClassOri``).

    Parameters
    ----------
    normal : array-like, shape (3,) or (..., 3)
        Slice normal ``(dSag, dCor, dTra)`` in the Siemens patient frame (= LPS). Any
        non-zero length; it is normalised first, so the GSL equality tolerance
        (:data:`GSL_EQUAL_TOLERANCE`) applies to unit-vector components.

    Returns
    -------
    str or numpy.ndarray of str, shape (...)
        ``"sagittal"``, ``"coronal"`` or ``"transverse"``: the axis with the largest
        absolute component, ties going to transverse, then coronal, then sagittal. A single
        normal gives a ``str``; a batch gives an array of the leading shape.

    Raises
    ------
    InputError
        If the normal is not finite, is zero, or does not have 3 components.

    Examples
    --------
    >>> classify_orientation([1.0, 0.0, 1.0])
    'transverse'
    >>> classify_orientation([1.0, 1.0, 0.0])
    'coronal'
    """
    codes = _orientation_codes(_unit_normal(normal))
    names = _NAMES[codes]
    return str(names) if names.ndim == 0 else names


def siemens_prs_directions(
    normal_sct: npt.ArrayLike, inplane_rot_rad: npt.ArrayLike = 0.0
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Read, phase and slice direction cosines from ``sNormal`` and ``dInPlaneRot``.

    This is ``fGSLCalcPRS``: main orientation, initial phase vector, ``read = slice x
    phase``, then the in-plane rotation (see the module docstring for every sign).

    Parameters
    ----------
    normal_sct : array-like, shape (..., 3)
        ``sNormal`` as ``(dSag, dCor, dTra)``, Siemens patient frame (= LPS). Normalised here.
    inplane_rot_rad : array-like, shape (...)
        ``dInPlaneRot`` in radians (absent in the protocol means 0). Broadcasts against the
        leading shape of ``normal_sct``.

    Returns
    -------
    read_dir, phase_dir, slice_dir : numpy.ndarray, float64, shape (..., 3)
        Unit vectors in the patient frame (LPS). ``slice_dir`` is the normalised normal,
        ``read_dir = slice_dir x phase_dir``, so ``read_dir x phase_dir = -slice_dir``
        (a left-handed ``[read | phase | slice]``, as in ISMRMRD data converted from
        Siemens).

    Raises
    ------
    InputError
        If the normal is not finite, is zero, or the rotation is not finite, or the shapes
        do not broadcast.

    Examples
    --------
    >>> r, p, s = siemens_prs_directions([0.0, 0.0, 1.0], 0.0)
    >>> r.tolist(), p.tolist(), s.tolist()
    ([-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0])
    """
    n = _unit_normal(normal_sct)
    try:
        phi = np.asarray(inplane_rot_rad, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"Siemens dInPlaneRot is not numeric: {exc}") from None
    if not np.isfinite(phi).all():
        raise InputError("Siemens dInPlaneRot contains a non-finite value")
    try:
        shape = np.broadcast_shapes(n.shape[:-1], phi.shape)
    except ValueError:
        raise InputError(f"Siemens sNormal {n.shape} and dInPlaneRot {phi.shape} do not "
                         f"broadcast") from None
    n = np.broadcast_to(n, (*shape, 3))
    phi = np.broadcast_to(phi, shape)[..., None]

    codes = _orientation_codes(n)[..., None]
    ns, nc, nt = n[..., 0], n[..., 1], n[..., 2]
    zero = np.zeros_like(ns)
    # Each candidate is perpendicular to n; only the selected one is normalised, and its
    # norm is at least 1/sqrt(3) (the main component is the largest), so no division by 0.
    p0 = np.where(codes == _TRANSVERSE, np.stack([zero, nt, -nc], axis=-1),
                  np.where(codes == _CORONAL, np.stack([nc, -ns, zero], axis=-1),
                           np.stack([-nc, ns, zero], axis=-1)))
    p0 = p0 / np.linalg.norm(p0, axis=-1, keepdims=True)
    r0 = np.cross(n, p0)
    phase = np.cos(phi) * p0 - np.sin(phi) * r0
    read = np.cross(n, phase)
    return read + 0.0, phase + 0.0, n + 0.0  # + 0.0: fresh arrays without negative zeros


def slice_matrix_from_siemens(
    normal_sct: npt.ArrayLike, inplane_rot_rad: npt.ArrayLike, position_sct: npt.ArrayLike
) -> torch.Tensor:
    """Slice matrix ``S0 = logical_from_patient`` of a Siemens slice or slab.

    Parameters
    ----------
    normal_sct : array-like, shape (..., 3)
        ``sNormal`` ``(dSag, dCor, dTra)``, Siemens patient frame (= LPS); normalised here.
    inplane_rot_rad : array-like, shape (...)
        ``dInPlaneRot``, radians.
    position_sct : array-like, shape (..., 3)
        ``sPosition`` ``(dSag, dCor, dTra)``: centre of the slice or slab, patient frame
        (LPS), mm. Absent protocol entries mean 0.

    Returns
    -------
    torch.Tensor, float64, shape (..., 4, 4)
        ``[[M^T, -M^T p], [0, 1]]`` with ``M = [read | phase | slice]`` from
        :func:`siemens_prs_directions` and ``p`` the position: maps patient coordinates (mm)
        to logical (read, phase, slice) coordinates (mm) with the origin at the position.
        Leading shapes broadcast.

    Raises
    ------
    InputError
        On a zero or non-finite normal, non-finite rotation or position, or shapes that do
        not broadcast.
    """
    read, phase, slc = siemens_prs_directions(normal_sct, inplane_rot_rad)
    try:
        pos = np.asarray(position_sct, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"Siemens sPosition is not numeric: {exc}") from None
    if pos.ndim == 0 or pos.shape[-1] != 3:
        raise InputError(f"Siemens sPosition must have shape (..., 3) as (dSag, dCor, dTra), "
                         f"got {pos.shape}")
    if not np.isfinite(pos).all():
        raise InputError("Siemens sPosition contains a non-finite value")
    try:
        np.broadcast_shapes(read.shape, pos.shape)
    except ValueError:
        raise InputError(f"Siemens sPosition {pos.shape} does not broadcast against the "
                         f"directions {read.shape}") from None
    return slice_matrix(*(torch.from_numpy(np.ascontiguousarray(v))
                          for v in (read, phase, slc, pos)))
