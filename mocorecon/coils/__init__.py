"""Coil sensitivities: estimation (ESPIRiT, Walsh), resampling, and the model under motion.

- :mod:`.espirit`: ESPIRiT maps from a fully sampled calibration region (the default).
- :mod:`.walsh`: Walsh's adaptive maps from a low-resolution image (any trajectory).
- :mod:`.calibration`: the calibration region, method choice and calibration pose.
- :mod:`.resample`: masks, normalisation, smooth extension, resampling into the reference pose.
- :mod:`.motion_model`: maps per motion state in the reference frame (``coil_mode``).
- :mod:`.compression`: SVD coil compression (virtual coils).
"""

from ..motion.states import MotionStates, dominant_state, motion_states
from .calibration import (
    COIL_MAP_METHODS,
    CoilMapEstimate,
    calibration_pose,
    calibration_region,
    estimate_coil_maps,
    fully_sampled_box,
    lowres_coil_images,
)
from .compression import svd_compression
from .espirit import EspiritResult, espirit_maps
from .motion_model import COIL_MODES, CoilModel, reference_maps
from .resample import (
    box_average,
    dilate,
    extend_maps,
    normalize_maps,
    resample_maps,
    resample_mask,
    upsample_centered,
)
from .walsh import object_mask, walsh_maps

__all__ = [
    "COIL_MAP_METHODS", "COIL_MODES", "CoilMapEstimate", "CoilModel", "EspiritResult", "MotionStates",
    "box_average", "calibration_pose", "calibration_region", "dilate", "dominant_state", "espirit_maps",
    "estimate_coil_maps", "extend_maps", "fully_sampled_box", "lowres_coil_images", "motion_states",
    "normalize_maps", "object_mask", "reference_maps", "resample_mask", "resample_maps",
    "svd_compression", "upsample_centered", "walsh_maps",
]
