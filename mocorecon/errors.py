"""Exception types with the exit codes the CLI maps them to.

Every error message is one line that names the file, the key or the line, and the cause.
"""

from __future__ import annotations


class MocoreconError(Exception):
    """Base class of every error mocorecon raises on purpose.

    Attributes
    ----------
    exit_code : int
        Exit status the CLI uses for this error.
    """

    exit_code = 1


class InputError(MocoreconError, ValueError):
    """A data problem: unreadable or malformed input file, inconsistent data (exit 1)."""

    exit_code = 1


class ConfigError(MocoreconError, ValueError):
    """A usage or configuration problem: unknown key, wrong type, bad flag (exit 2)."""

    exit_code = 2
