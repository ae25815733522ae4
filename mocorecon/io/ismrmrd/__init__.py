"""Read, write and summarise ISMRMRD HDF5 raw data (DESIGN section 5).

File layout
-----------
An ISMRMRD file is HDF5 with a group ``/dataset`` holding ``xml`` (the XML header, one
variable-length string) and ``data``, a 1-D compound table with fields ``head`` (the 340-byte
acquisition header), ``traj`` and ``data`` (variable-length float32; ``data`` is interleaved
real/imag of shape ``(active_channels, number_of_samples)``). The reader opens the file with
``h5py`` in mode ``"r"`` (never read-write) and reads the header table in one go, so header
fields are sliced out as numpy arrays without a per-acquisition Python loop; only the
variable-length sample arrays are gathered row by row, in bounded chunks.

Which acquisitions go where
---------------------------
Flag bit ``b`` (the ``ismrmrd.ACQ_*`` constants) is set when ``flags & (1 << (b - 1))``.

- ``ACQ_IS_NOISE_MEASUREMENT``: stacked into :attr:`RawData.noise`.
- Navigator, phase-correction, dummy-scan, RT/HP feedback, surface-coil-correction and
  phase-stabilisation(-reference) acquisitions: skipped (counted in ``counts_by_flag``).
- ``ACQ_IS_PARALLEL_CALIBRATION`` without ``ACQ_IS_PARALLEL_CALIBRATION_AND_IMAGING``:
  calibration arrays only.
- Everything else whose ``encoding_space_ref`` is 0 (calibration-and-imaging lines included):
  imaging readouts in :attr:`RawData.kspace`. Acquisitions of another encoding space are skipped
  with a warning.

``discard_pre`` / ``discard_post`` samples are removed from imaging and calibration readouts
(``center_sample`` shifts by ``discard_pre``), as the ISMRMRD format defines them; readout
oversampling is kept.

Sign convention
---------------
``kspace_sign="auto"`` conjugates the samples (imaging, calibration and noise) when the header's
``systemVendor`` contains ``SIEMENS`` (any case), so that :attr:`RawData.kspace` follows the
section-3 model; ``"ismrmrd"`` never conjugates and ``"conjugate"`` always does. The step applied
is recorded in :attr:`RawData.kspace_sign`, and :func:`write_ismrmrd` undoes it, so writing what
was read reproduces the file's samples.
"""

from .flags import KSPACE_SIGN_OPTIONS, SKIPPED_FLAGS
from .reader import read_ismrmrd
from .summary import summarize_ismrmrd
from .writer import write_ismrmrd

__all__ = [
    "KSPACE_SIGN_OPTIONS",
    "SKIPPED_FLAGS",
    "read_ismrmrd",
    "summarize_ismrmrd",
    "write_ismrmrd",
]
