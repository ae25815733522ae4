"""BART's ``.cfl``/``.hdr`` file pair (complex64, column-major), for the benchmarks that run BART."""

from __future__ import annotations

import os

import numpy as np


def writecfl(base: str | os.PathLike[str], array: np.ndarray) -> str:
    """Write ``array`` as ``base.cfl`` (complex64, Fortran order) and ``base.hdr``; returns ``base``."""
    arr = np.asarray(array, dtype=np.complex64)
    with open(f"{base}.hdr", "w") as fh:
        fh.write("# Dimensions\n" + " ".join(str(n) for n in arr.shape) + "\n")
    arr.ravel(order="F").tofile(f"{base}.cfl")
    return str(base)


def readcfl(base: str | os.PathLike[str]) -> np.ndarray:
    """Read ``base.cfl`` with the dimensions of ``base.hdr`` (all of them, trailing ones included)."""
    with open(f"{base}.hdr") as fh:
        fh.readline()
        dims = [int(v) for v in fh.readline().split()]
    return np.fromfile(f"{base}.cfl", dtype=np.complex64, count=int(np.prod(dims))).reshape(dims, order="F")
