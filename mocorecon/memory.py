"""How much memory a reconstruction needs, estimated from its sizes before any allocation.

The estimate counts the large arrays of one solve (one volume in 3D, one slice in 2D), all
complex64 (8 bytes):

- coil maps, one set per motion state: ``n_states * n_coils * G``;
- Toeplitz kernels on the 2x oversampled grid, one per state: ``n_states * G2``;
- the FFT workspace of the Toeplitz normal operator, applied to at most 8 coils at a time,
  input and output: ``2 * min(n_coils, 8) * G2``;
- the CG vectors and the right-hand side (x, r, p, Ap, b, image): ``6 * G``;
- the samples (one complex value per coil) and their augmented k-space coordinates
  (4 float32) with the box mask: ``n_samples * (8 * n_coils + 20)`` bytes;

where ``G`` is the number of voxels of the solve grid and ``G2 = 2**ndim * G``. The sum is
multiplied by :data:`OVERHEAD` for temporaries and library workspaces (NUFFT plans, FFT
plans, the data as read). It is a lower-bound style estimate meant to catch impossible
requests (a 100000^3 matrix) early with a clear message, and to back ``--max-memory``.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence

__all__ = ["OVERHEAD", "available_memory_bytes", "estimate_recon_bytes", "format_bytes"]

#: Factor over the counted arrays for temporaries and library workspaces.
OVERHEAD = 2.0
#: complex64.
_C64 = 8


def estimate_recon_bytes(grid: Sequence[int], n_coils: int, n_samples: int, n_states: int = 1) -> int:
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

    Returns
    -------
    int
        Bytes, as an exact Python integer (no overflow for absurd sizes).

    Examples
    --------
    >>> estimate_recon_bytes((64, 64, 64), 8, 64**3) // 2**20
    642
    """
    g = math.prod(int(n) for n in grid)
    g2 = (2 ** len(grid)) * g
    c = max(1, int(n_coils))
    s = max(1, int(n_states))
    arrays = _C64 * (s * c * g + s * g2 + 2 * min(c, 8) * g2 + 6 * g) + int(n_samples) * (_C64 * c + 20)
    return int(math.ceil(arrays * OVERHEAD))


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
