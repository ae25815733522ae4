"""Moved to :mod:`mocorecon.sim.simulate` (kept importable for now)."""

from ..sim.simulate import *  # noqa: F401,F403
from ..sim.simulate import __all__  # noqa: F401
