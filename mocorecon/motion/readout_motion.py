"""Motion at each readout: clock matching, interpolation, frame chain (DESIGN section 2).

Log time + ``clock_offset`` = scanner time. Poses are interpolated at every readout's
scanner time; the device motion is ``A_dev = P(t) P(t_ref)^-1``; in the patient frame
``A = X A_dev X^-1``; in each slice's logical frame ``B = S0 A S0^-1``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..errors import InputError
from ..geometry.frames import device_motion, patient_motion
from ..geometry.rotations import matrix_to_euler_xyz, rotation_angle
from ..geometry.transforms import Transform
from .interpolation import interpolate_poses

__all__ = ["ReadoutMotion", "readout_motion", "motion_summary", "inplane_motion"]


@dataclass
class ReadoutMotion:
    """Per-readout motion.

    Attributes
    ----------
    device : Tensor (R, 4, 4)
        ``A_dev(t_r) = P(t_r) P(t_ref)^-1`` in the device frame.
    patient : Tensor (R, 4, 4)
        ``A(t_r) = X A_dev X^-1`` in the patient frame (LPS, mm).
    t_ref_s : float
        Reference scanner time (s).
    log_span_s : tuple of float
        Span of the log in scanner time (s).
    """

    device: Tensor
    patient: Tensor
    t_ref_s: float
    log_span_s: tuple[float, float]


def readout_motion(readout_times_s: Any, log_times_s: Any, log_poses: Any, cross_calibration: Any, *,
                   clock_offset_s: float = 0.0, reference_time_s: float | None = None,
                   out_of_range: str = "error", source: str = "tracking log") -> ReadoutMotion:
    """Match log and scanner clocks and compute the motion of every readout.

    Parameters
    ----------
    readout_times_s : array-like (R,)
        Scanner time of every readout, float64 s.
    log_times_s : array-like (N,)
        Log time of every pose, float64 s.
    log_poses : array-like (N, 4, 4)
        Marker poses ``P`` (marker -> device, mm).
    cross_calibration : array-like (4, 4)
        ``X = patient_from_device``.
    clock_offset_s : float
        Log time + offset = scanner time.
    reference_time_s : float, optional
        Scanner time of the reference pose (default: the first readout).
    out_of_range : {"error", "clamp"}
        Readouts outside the log's span are an error naming both spans, or use the end poses.
    source : str
        Name of the log for error messages.

    Returns
    -------
    ReadoutMotion
        Device- and patient-frame motion per readout (R, 4, 4), the reference time and the
        log's span in scanner time.
    """
    t_read = np.asarray(readout_times_s, dtype=np.float64)
    t_log = np.asarray(log_times_s, dtype=np.float64) + float(clock_offset_s)
    if t_read.size == 0:
        raise InputError(f"{source}: no readouts to match")
    t_ref = float(t_read.min()) if reference_time_s is None else float(reference_time_s)
    lo, hi = float(t_log[0]), float(t_log[-1])
    r_lo, r_hi = float(t_read.min()), float(t_read.max())
    if out_of_range == "error":
        if r_lo < lo or r_hi > hi:
            raise InputError(
                f"{source}: the log covers scanner time [{lo:.3f}, {hi:.3f}] s (log time + clock "
                f"offset {clock_offset_s:g} s) but the readouts span [{r_lo:.3f}, {r_hi:.3f}] s; "
                "check clock_offset, or set out_of_range: clamp")
        if not lo <= t_ref <= hi:
            raise InputError(f"{source}: reference time {t_ref:.3f} s is outside the log's span "
                             f"[{lo:.3f}, {hi:.3f}] s (scanner time)")
    P = Transform.from_matrix(torch.as_tensor(np.asarray(log_poses, dtype=np.float64)))
    query = np.concatenate([[t_ref], t_read])
    try:
        P_q = interpolate_poses(t_log, P, query, out_of_range=out_of_range)  # type: ignore[arg-type]
    except InputError as exc:
        raise InputError(f"{source}: {exc}") from None
    A_dev = device_motion(P_q[1:], P_q[0])
    X = Transform.from_matrix(torch.as_tensor(np.asarray(cross_calibration, dtype=np.float64)))
    A = patient_motion(X, A_dev)
    return ReadoutMotion(device=A_dev.matrix, patient=A.matrix, t_ref_s=t_ref, log_span_s=(lo, hi))


def motion_summary(A: Tensor) -> dict[str, float]:
    """Largest rotation (deg) and translation (mm) of transforms (R, 4, 4) relative to identity."""
    if A.shape[0] == 0:
        return {"max_rotation_deg": 0.0, "max_translation_mm": 0.0}
    ang = rotation_angle(A[:, :3, :3])
    trans = torch.linalg.vector_norm(A[:, :3, 3], dim=-1)
    return {"max_rotation_deg": float(torch.rad2deg(ang).max()), "max_translation_mm": float(trans.max())}


def motion_parameters(A: Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Six parameters for plots: extrinsic x-y-z angles (deg) and translation (mm); (R,3) each."""
    return (torch.rad2deg(matrix_to_euler_xyz(A[:, :3, :3])).numpy(), A[:, :3, 3].numpy())


def inplane_motion(B: Tensor) -> tuple[Tensor, dict[str, float]]:
    """Split logical-frame motion (R, 4, 4) of a 2D slice into its in-plane part and the rest.

    Returns
    -------
    B2 : Tensor (R, 3, 3)
        In-plane rigid motion (rotation about the slice axis, read/phase translation).
    through_plane : dict
        Largest through-plane rotation (deg: tilt of the slice normal) and translation (mm)
        (these cannot be corrected in 2D and are reported).
    """
    Rm = B[:, :3, :3]
    ang = torch.atan2(Rm[:, 1, 0] - Rm[:, 0, 1], Rm[:, 0, 0] + Rm[:, 1, 1])
    B2 = torch.zeros(B.shape[0], 3, 3, dtype=B.dtype, device=B.device)
    B2[:, 0, 0] = B2[:, 1, 1] = torch.cos(ang)
    B2[:, 0, 1] = -torch.sin(ang)
    B2[:, 1, 0] = torch.sin(ang)
    B2[:, :2, 2] = B[:, :2, 3]
    B2[:, 2, 2] = 1
    tilt = torch.rad2deg(torch.acos(Rm[:, 2, 2].clamp(-1, 1)))
    through = {
        "max_through_plane_rotation_deg": float(tilt.max()) if B.shape[0] else 0.0,
        "max_through_plane_translation_mm": float(B[:, 2, 3].abs().max()) if B.shape[0] else 0.0,
    }
    return B2, through
