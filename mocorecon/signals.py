"""SIGINT and SIGTERM as exceptions, so that an interrupted run unwinds and cleans up.

Python turns SIGINT into :class:`KeyboardInterrupt`, but SIGTERM (what ``kill``, ``timeout``,
systemd and batch schedulers send) kills the process on the spot and leaves its temporary files
behind. :func:`signals_as_exceptions` makes both raise :class:`Interrupted` in the main thread,
so ``finally`` blocks and :class:`mocorecon.io.atomic.AtomicGroup` remove what a run staged,
and the CLI exits with ``128 + signal number`` (130 for SIGINT, 143 for SIGTERM).
"""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

__all__ = ["Interrupted", "exit_code_for", "held_signals", "ignored_signals", "signals_as_exceptions"]

_HANDLED = (signal.SIGINT, signal.SIGTERM)


class Interrupted(KeyboardInterrupt):
    """The run was stopped by a signal (a :class:`KeyboardInterrupt`, so it is not an error).

    Attributes
    ----------
    signum : int
        The signal (``signal.SIGINT`` or ``signal.SIGTERM``).
    """

    def __init__(self, signum: int) -> None:
        self.signum = int(signum)
        super().__init__(signal.Signals(self.signum).name)

    @property
    def exit_code(self) -> int:
        """``128 + signum``: 130 for SIGINT, 143 for SIGTERM (the shell convention)."""
        return 128 + self.signum


def exit_code_for(exc: BaseException) -> int:
    """Exit status of an interrupted run: 130 for a plain ``KeyboardInterrupt``."""
    return exc.exit_code if isinstance(exc, Interrupted) else 128 + int(signal.SIGINT)


def _raise(signum: int, frame: Any) -> None:
    raise Interrupted(signum)


@contextmanager
def signals_as_exceptions() -> Iterator[None]:
    """Within the block, SIGINT and SIGTERM raise :class:`Interrupted` in the main thread.

    Outside the main thread (where handlers cannot be installed) this does nothing. The
    previous handlers are restored on exit, so in-process callers (tests) are unaffected.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.getsignal(s) for s in _HANDLED}
    try:
        for s in _HANDLED:
            if previous[s] is not signal.SIG_IGN:  # a parent that asked us to ignore it wins
                signal.signal(s, _raise)
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)


@contextmanager
def held_signals() -> Iterator[None]:
    """Hold SIGINT and SIGTERM back during a critical section (the renames that replace a run's
    outputs, the cleanup after an interrupt); they are delivered when the block ends.

    Works in the main thread on POSIX (``signal.pthread_sigmask``); elsewhere it does nothing.
    """
    mask = getattr(signal, "pthread_sigmask", None)
    if mask is None or threading.current_thread() is not threading.main_thread():
        yield
        return
    old = mask(signal.SIG_BLOCK, set(_HANDLED))
    try:
        yield
    finally:
        mask(signal.SIG_SETMASK, old)


@contextmanager
def ignored_signals() -> Iterator[None]:
    """Ignore SIGINT and SIGTERM during a block (the cleanup and report after an interrupt, which
    a second Ctrl-C must not cut short); the previous handlers come back at its end."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.getsignal(s) for s in _HANDLED}
    try:
        for s in _HANDLED:
            signal.signal(s, signal.SIG_IGN)
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)
