"""Tell raw-data and image files apart by content, not by extension, and read raw data.

- ISMRMRD: HDF5 (the 8-byte signature ``\\x89HDF\\r\\n\\x1a\\n``).
- Siemens twix (``.dat``): VD/VE files start with a multi-RAID header whose first two
  little-endian uint32 are 0 and the number of measurements (1..64); VB files start with the
  header length (a uint32 of a few kB to a few MB) followed by the ``Config`` buffer name.
- NIfTI-1: ``sizeof_hdr`` 348 (either byte order), possibly gzip-compressed (``\\x1f\\x8b``).
"""

from __future__ import annotations

import gzip
import os
import struct
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .rawdata import RawData

__all__ = ["detect_format", "read_raw", "FORMAT_NAMES"]

#: What :func:`detect_format` returns, with a description for messages.
FORMAT_NAMES = {
    "ismrmrd": "an ISMRMRD (HDF5) file",
    "twix": "a Siemens twix (.dat) raw-data file",
    "nifti": "a NIfTI image (an output, not raw k-space)",
    "text": "a text file (a tracking log or a config?)",
    "unknown": "not a recognised raw-data file",
}

_HDF5 = b"\x89HDF\r\n\x1a\n"


def _is_nifti(head: bytes) -> bool:
    if len(head) < 348:
        return False
    le, be = struct.unpack("<i", head[:4])[0], struct.unpack(">i", head[:4])[0]
    return 348 in (le, be) and head[344:348] in (b"n+1\x00", b"ni1\x00")


def detect_format(path: str | os.PathLike[str]) -> str:
    """``ismrmrd``, ``twix``, ``nifti``, ``text`` or ``unknown`` (a folder or missing file
    raises ``OSError`` as ``open`` does)."""
    p = Path(path)
    with open(p, "rb") as fh:
        head = fh.read(4096)
    if head.startswith(_HDF5):
        return "ismrmrd"
    if head[:2] == b"\x1f\x8b":
        try:
            with gzip.open(p, "rb") as gz:
                if _is_nifti(gz.read(352)):
                    return "nifti"
        except OSError:
            return "unknown"
        return "unknown"
    if _is_nifti(head):
        return "nifti"
    if len(head) >= 8:
        a, b = struct.unpack("<II", head[:8])
        if a == 0 and 1 <= b <= 64:  # VD/VE multi-RAID header
            return "twix"
        if 32 <= a <= 64 * 2**20 and b"Config" in head[4:64]:  # VB: header length, then "Config"
            return "twix"
    try:
        head.decode("utf-8")
        return "text"
    except UnicodeDecodeError:
        return "unknown"


def read_raw(path: str | os.PathLike[str], *, tick_s: float = 2.5e-3, kspace_sign: str = "auto") -> RawData:
    """Read raw k-space from an ISMRMRD or Siemens twix file (detected by content) into
    :class:`~mocorecon.io.rawdata.RawData`; anything else is a one-line error saying what the
    file is."""
    from ..errors import InputError

    src = os.fspath(path)
    try:
        kind = detect_format(src)
    except IsADirectoryError:
        raise InputError(f"{src}: is a folder, not a raw-data file") from None
    except OSError as exc:
        raise InputError(f"{src}: cannot read ({exc.strerror or exc})") from None
    if kind == "ismrmrd":
        from .ismrmrd import read_ismrmrd

        return read_ismrmrd(src, tick_s=tick_s, kspace_sign=kspace_sign)
    if kind == "twix":
        from .twix import read_twix

        return read_twix(src, tick_s=tick_s, kspace_sign=kspace_sign)
    raise InputError(f"{src}: {FORMAT_NAMES[kind]}; kspace must be an ISMRMRD (.h5) or Siemens twix (.dat) file")
