"""mocorecon: retrospective motion-corrected MRI reconstruction with homogeneous transforms.

Public API (DESIGN section 6): :class:`Transform`, :func:`interpolate_poses`,
:func:`slice_matrix`, :func:`load_config`, :func:`reconstruct`, :func:`refine_calibration`.
"""

from __future__ import annotations

import os
from typing import Any

from ._version import __version__
from .geometry import Transform, slice_matrix
from .motion import interpolate_poses

__all__ = ["Transform", "interpolate_poses", "slice_matrix", "load_config", "reconstruct",
           "refine_calibration", "__version__"]


def __getattr__(name: str) -> Any:
    # The pipeline pulls in the I/O stack; import it only when asked for.
    if name in ("load_config", "reconstruct"):
        from . import pipeline

        return getattr(pipeline, name)
    raise AttributeError(f"module 'mocorecon' has no attribute {name!r}")


def refine_calibration(data: Any, *args: Any, **kwargs: Any) -> Any:
    """Refine the clock offset and/or the cross-calibration ``X`` from the k-space.

    Two forms, told apart by the first argument:

    - a config (:class:`~mocorecon.pipeline.ReconConfig`, a YAML path or a dict of its keys):
      :func:`mocorecon.pipeline.refine_calibration`, the data read as ``recon --refine`` reads
      them (keywords ``refine``, ``progress``);
    - the samples themselves (an array or tensor ``(R, C, S)``):
      :func:`mocorecon.refine.refine_calibration`, the engine's function on arrays.

    Both return a :class:`~mocorecon.refine.RefinementResult` whose ``cross_calibration``
    (4, 4) and ``clock_offset_s`` (s) are the values to use (refined if accepted); it unpacks as
    ``X, clock_offset_s = mocorecon.refine_calibration(cfg)``.
    """
    from .pipeline import ReconConfig

    if isinstance(data, ReconConfig | str | os.PathLike | dict):
        from .pipeline import refine_calibration as from_config

        return from_config(data, *args, **kwargs)
    from .refine import refine_calibration as from_arrays

    return from_arrays(data, *args, **kwargs)
