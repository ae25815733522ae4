"""mocorecon: retrospective motion-corrected MRI reconstruction with homogeneous transforms.

Public API (DESIGN section 6): :class:`Transform`, :func:`interpolate_poses`,
:func:`slice_matrix`, :func:`load_config`, :func:`reconstruct`.
"""

from __future__ import annotations

from typing import Any

from ._version import __version__
from .geometry import Transform, slice_matrix
from .motion import interpolate_poses

__all__ = ["Transform", "interpolate_poses", "slice_matrix", "load_config", "reconstruct",
           "__version__"]


def __getattr__(name: str) -> Any:
    # The pipeline pulls in the I/O stack; import it only when asked for.
    if name in ("load_config", "reconstruct"):
        from . import pipeline

        return getattr(pipeline, name)
    raise AttributeError(f"module 'mocorecon' has no attribute {name!r}")
