"""Pipeline: validated configs, the end-to-end reconstruction, simulation and the demo."""

from .config import BatchJob, ReconConfig, config_from_dict, load_batch, load_config
from .run import Reconstruction, reconstruct, refine_calibration

__all__ = ["BatchJob", "ReconConfig", "Reconstruction", "config_from_dict", "load_batch", "load_config",
           "reconstruct", "refine_calibration"]
