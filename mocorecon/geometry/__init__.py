"""Geometry: homogeneous transforms, rotation conversions and reference frames."""

from .frames import (
    ProspectiveUpdate,
    device_motion,
    logical_cross_calibration,
    logical_motion,
    patient_motion,
    prospective_updates,
    slice_matrix,
)
from .rotations import (
    axis_angle_to_matrix,
    canonical_quaternion,
    euler_to_matrix,
    matrix_to_euler_xyz,
    matrix_to_quaternion,
    quaternion_to_matrix,
    rotation_angle,
)
from .transforms import Transform

__all__ = [
    "Transform",
    "ProspectiveUpdate",
    "axis_angle_to_matrix",
    "canonical_quaternion",
    "device_motion",
    "euler_to_matrix",
    "logical_cross_calibration",
    "logical_motion",
    "matrix_to_euler_xyz",
    "matrix_to_quaternion",
    "patient_motion",
    "prospective_updates",
    "quaternion_to_matrix",
    "rotation_angle",
    "slice_matrix",
]
