"""Analytic phantoms (moved to :mod:`mocorecon.sim.phantom`; this name stays importable)."""

from .sim.phantom import *  # noqa: F401,F403
from .sim.phantom import __all__  # noqa: F401
