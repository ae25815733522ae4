"""The simulator: analytic phantoms and data sets written independently of the engine.

- :mod:`.numerics`: its own numpy physics (rotations, SLERP, slice matrix, k-space, affine);
- :mod:`.phantom`: closed-form ellipse/ellipsoid k-space and band-limited coils;
- :mod:`.simulate`: complete data sets (ISMRMRD, tracking log, cross-calibration, truth).

It imports nothing from ``geometry``, ``motion``, ``kspace``, ``operators`` or ``coils``;
only the ISMRMRD, NIfTI and log *writers* are shared with the engine.
"""

from .simulate import MOTION_PROFILES, SCENARIOS, SimulationResult, patient_motion_profile, simulate

__all__ = ["MOTION_PROFILES", "SCENARIOS", "SimulationResult", "patient_motion_profile", "simulate"]
