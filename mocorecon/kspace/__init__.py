"""k-space: Cartesian coordinates from encoding indices, stored trajectories, augmented k-space per shot."""

from .augmented import AugmentedKspace, augment_kspace, grid_box_mask, to_rad_per_voxel
from .cartesian import cartesian_kspace
from .trajectory import resolve_trajectory_units, trajectory_kspace

__all__ = ["AugmentedKspace", "augment_kspace", "cartesian_kspace", "grid_box_mask", "resolve_trajectory_units",
           "to_rad_per_voxel", "trajectory_kspace"]
