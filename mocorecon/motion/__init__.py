"""Motion: pose interpolation at readout times and per-readout motion in each frame."""

from .interpolation import interpolate_poses, slerp

__all__ = ["interpolate_poses", "slerp"]
