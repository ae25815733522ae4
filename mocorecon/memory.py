"""How much memory a reconstruction needs, estimated from its sizes before any allocation.

The estimate is the resident memory of the process when the data have been read
(``baseline``, the data as read included), plus the whitened copy of the data
(``raw_bytes``), plus a model of the peak of one solve (one volume in 3D, one slice in 2D),
in complex64 units (8 bytes) of ``G`` (voxels of the solve grid) and ``G2 = 2**ndim * G``
(the Toeplitz grid)::

    8 * (G2 * (31 + 1.5 * coil_chunk + 1.5 * n_states) + 10 * n_coils * G)
      + n_samples * (8 * n_coils + 20)

times :data:`OVERHEAD`, plus :data:`FIXED`. The constants were fitted to the measured peak resident memory
(``ru_maxrss``) of 48^3 (2x readout oversampling) recons with 4 and 16 coils, 1 and 4 motion
states, coil chunks 1 to 8, Walsh and ESPIRiT maps (the fixed part is the coil-map estimation,
the Toeplitz kernels' NUFFT workspace and heap fragmentation). ``tests/test_memory.py``
checks that a run bounded just above its estimate stays under the bound.

``max_memory`` (default ``auto``: 75% of the memory available, divided by ``MOCORECON_JOBS``,
which ``batch --jobs N`` sets) bounds it: the coil chunk (coils the NUFFTs and the Toeplitz
operator process together, at most 8) is the largest whose estimate fits, and a run that does
not fit one coil at a time is refused before the solve, naming the minimum.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence

__all__ = [
    "tune_allocator",
    "OVERHEAD", "OVERHEAD_PERCENT", "available_memory_bytes", "estimate_recon_bytes", "format_bytes",
    "parse_size", "memory_bound", "plan_coil_chunk", "process_rss_bytes", "espirit_chunk_voxels",
    "jobs_from_environment",
]

#: Margin over the fitted model (see the module docstring).
OVERHEAD_PERCENT = 115
OVERHEAD = OVERHEAD_PERCENT / 100
#: Bytes the solve adds whatever its size: NUFFT and FFT libraries and plans, the heap arenas of
#: the worker threads (measured: 100 to 250 MB over the baseline on a 64x32x24 grid).
FIXED = 256 * 2**20
#: complex64.
_C64 = 8


def estimate_recon_bytes(grid: Sequence[int], n_coils: int, n_samples: int, n_states: int = 1,
                         coil_chunk: int = 8, raw_bytes: int = 0) -> int:
    """Estimated peak memory (bytes) of one solve.

    Parameters
    ----------
    grid : sequence of int
        Solve grid, voxels per axis (2 or 3 axes).
    n_coils : int
        Receive coils (after any coil compression).
    n_samples : int
        k-space samples of one solve (readouts x samples per readout).
    n_states : int
        Motion states (each has its own maps and Toeplitz kernel); 1 without motion.
    coil_chunk : int
        Coils the Toeplitz operator and the NUFFTs process together.
    raw_bytes : int
        The whitened copy of the data (outside the overhead factor; the data as read are in
        the caller's baseline).

    Returns
    -------
    int
        Bytes, as an exact Python integer (no overflow for absurd sizes).

    Examples
    --------
    >>> estimate_recon_bytes((64, 64, 64), 8, 64**3) // 2**20
    1282
    """
    g = math.prod(int(n) for n in grid)
    g2 = (2 ** len(grid)) * g
    c = max(1, int(n_coils))
    st = max(1, int(n_states))
    k = max(1, min(c, int(coil_chunk)))
    solve = _C64 * (g2 * (62 + 3 * k + 3 * st) // 2 + 10 * c * g) + int(n_samples) * (_C64 * c + 20)
    return solve * OVERHEAD_PERCENT // 100 + int(raw_bytes) + FIXED  # exact integers


def espirit_chunk_voxels(n_coils: int, coil_chunk: int) -> int:
    """Voxels whose C x C ESPIRiT matrices are held at once: 2^17 for 8 coils at a coil chunk
    of 8, fewer with more coils (C^2 grows) or a smaller chunk (a tighter memory bound)."""
    c = max(1, int(n_coils))
    return max(2048, int(2**17 * min(8, max(1, coil_chunk)) / 8 * min(1.0, 64 / (c * c))))


_UNITS = {"": 1, "B": 1, "K": 2**10, "KB": 2**10, "KIB": 2**10, "M": 2**20, "MB": 2**20, "MIB": 2**20,
          "G": 2**30, "GB": 2**30, "GIB": 2**30, "T": 2**40, "TB": 2**40, "TIB": 2**40}


def parse_size(text: str | int | float) -> int:
    """``"8G"``, ``"512M"``, ``"1.5GiB"`` or a number of bytes -> bytes (binary units).

    Raises
    ------
    ValueError
        For anything else (the message says what is accepted).
    """
    if isinstance(text, bool):
        raise ValueError("a size such as 8G, 512M or a number of bytes")
    if isinstance(text, int | float):
        value, unit = float(text), ""
    else:
        t = str(text).strip().upper().replace(" ", "")
        i = len(t)
        while i > 0 and t[i - 1].isalpha():
            i -= 1
        try:
            value, unit = float(t[:i]), t[i:]
        except ValueError:
            raise ValueError(f"{text!r}: a size such as 8G, 512M or a number of bytes") from None
    if unit not in _UNITS or not math.isfinite(value) or value * _UNITS[unit] < 1:
        raise ValueError(f"{text!r}: a size such as 8G, 512M or a number of bytes")
    return int(value * _UNITS[unit])


def process_rss_bytes() -> int:
    """Resident memory of this process now (libraries, the interpreter, what is loaded)."""
    try:
        with open("/proc/self/statm", encoding="ascii") as fh:
            return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError, AttributeError):
        return 0


def memory_bound(setting: str | int | float | None, jobs: int | None = None, baseline: int = 0) -> int | None:
    """The bound in bytes on the whole process: an explicit size, or (``auto``/None) what it
    holds now (``baseline``, bytes) plus 75% of the memory available now (``MemAvailable``,
    which excludes the baseline), divided by the number of parallel jobs (``MOCORECON_JOBS``,
    set by ``batch --jobs N``). None when the available memory is unknown."""
    if setting not in (None, "auto"):
        return parse_size(setting)  # type: ignore[arg-type]
    have = available_memory_bytes()
    if have is None:
        return None
    n = jobs if jobs is not None else jobs_from_environment()
    return int(baseline) + int(0.75 * have / max(1, n))


def jobs_from_environment() -> int:
    """``MOCORECON_JOBS`` as a count of parallel jobs (1 when unset or not a positive integer)."""
    text = os.environ.get("MOCORECON_JOBS", "").strip()
    try:
        n = int(text) if text else 1
    except ValueError:
        return 1
    return max(1, n)


def plan_coil_chunk(bound: int | None, grid: Sequence[int], n_coils: int, n_samples: int, n_states: int,
                    raw_bytes: int, baseline: int = 0) -> tuple[int, int]:
    """The largest coil chunk (<= 8) whose estimate plus ``baseline`` (the process as it is,
    :func:`process_rss_bytes`) fits ``bound``, and that total.

    Returns ``(chunk, bytes)``; ``chunk`` is 0 when even one coil at a time does not fit
    (``bytes`` is then the minimum needed)."""
    for chunk in range(min(8, max(1, n_coils)), 0, -1):
        need = estimate_recon_bytes(grid, n_coils, n_samples, n_states, chunk, raw_bytes) + baseline
        if bound is None or need <= bound:
            return chunk, need
    return 0, estimate_recon_bytes(grid, n_coils, n_samples, n_states, 1, raw_bytes) + baseline


def available_memory_bytes() -> int | None:
    """Memory the system can give a new allocation now (``MemAvailable``), or None if unknown."""
    try:
        with open("/proc/meminfo", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (AttributeError, ValueError, OSError):
        return None


def format_bytes(n: float) -> str:
    """``1536`` -> ``'1.5 KiB'``; binary prefixes up to EiB."""
    n = float(n)
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if abs(n) < 1024:
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n:.1f} EiB"


def tune_allocator(threshold_bytes: int = 1 << 30) -> bool:
    """Let glibc's malloc keep freed blocks up to ``threshold_bytes`` for reuse, instead of
    returning every block above 32 MB to the system and faulting its pages in again on the next
    allocation (the FFT outputs of every CG iteration: 268 MB each at 64^3 with 8 coils).

    Sets ``M_MMAP_THRESHOLD`` and ``M_TRIM_THRESHOLD`` (``mallopt``) for the whole process;
    the ``mocorecon`` CLI calls it at start (``MOCORECON_MALLOC=default`` in the environment
    leaves malloc as it is). Measured on the 64^3 CLI bench: CG 4.7-5.3 s -> 3.2-3.5 s, the
    whole CLI 12.5-13.5 s -> 9.1-10.1 s (README, "Performance"). Returns False where it cannot
    apply (not glibc) or was turned off."""
    if os.environ.get("MOCORECON_MALLOC", "").lower() == "default":
        return False
    try:
        import ctypes

        libc = ctypes.CDLL("libc.so.6")
        value = ctypes.c_int(min(int(threshold_bytes), 2**31 - 1))
        return bool(libc.mallopt(-3, value)) and bool(libc.mallopt(-1, value))  # M_MMAP_, M_TRIM_THRESHOLD
    except (OSError, AttributeError):
        return False
