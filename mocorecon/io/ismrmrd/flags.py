"""ISMRMRD acquisition flags and reader constants."""

from __future__ import annotations

import ismrmrd
import numpy as np

from ...options import KSPACE_SIGNS as KSPACE_SIGN_OPTIONS

__all__ = ["KSPACE_SIGN_OPTIONS", "SKIPPED_FLAGS"]



#: ISMRMRD flags whose acquisitions are not imaging data and are skipped.
SKIPPED_FLAGS = (
    "ACQ_IS_NAVIGATION_DATA",
    "ACQ_IS_PHASECORR_DATA",
    "ACQ_IS_DUMMYSCAN_DATA",
    "ACQ_IS_RTFEEDBACK_DATA",
    "ACQ_IS_HPFEEDBACK_DATA",
    "ACQ_IS_SURFACECOILCORRECTIONSCAN_DATA",
    "ACQ_IS_PHASE_STABILIZATION_REFERENCE",
    "ACQ_IS_PHASE_STABILIZATION",
)

#: Every ``ACQ_IS_*`` flag of the installed ``ismrmrd`` package, name -> bit number.
_IS_FLAGS: dict[str, int] = {
    name: int(getattr(ismrmrd, name)) for name in sorted(dir(ismrmrd)) if name.startswith("ACQ_IS_")
}

_ISMRMRD_NS = "http://www.ismrm.org/ISMRMRD"
#: Placeholder proton frequency of headers written from scratch (3 T), Hz.
_DEFAULT_H1_HZ = 127_740_000
#: Bytes of k-space gathered per chunk while reading.
_CHUNK_BYTES = 64 * 2**20
#: A backwards jump of more than this between consecutive time stamps is a wrap at midnight, s.
_MIDNIGHT_JUMP_S = 43_200.0
_DAY_S = 86_400.0
#: Tolerances on direction cosines (stored as float32).
_UNIT_TOL = 1e-2
_ORTHO_TOL = 1e-2


def _bit(name: str) -> np.uint64:
    """Mask of the ISMRMRD flag ``name`` (bit ``b`` is ``1 << (b - 1)``)."""
    return np.uint64(1) << np.uint64(int(getattr(ismrmrd, name)) - 1)


def _has(flags: np.ndarray, name: str) -> np.ndarray:
    return (flags & _bit(name)) != 0


def _one_line(text: object) -> str:
    return " ".join(str(text).split())


