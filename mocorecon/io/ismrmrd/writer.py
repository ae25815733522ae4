"""Write :class:`~mocorecon.io.rawdata.RawData` as an ISMRMRD HDF5 file."""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path

import h5py
import ismrmrd
import numpy as np

from ..atomic import atomic_output
from ..rawdata import RawData
from .flags import (
    SKIPPED_FLAGS,
    _bit,
    _has,
)
from .header import _header_xml


def _channel_mask(n_coils: int) -> np.ndarray:
    mask = np.zeros(16, dtype=np.uint64)
    for c in range(min(n_coils, 16 * 64)):
        mask[c // 64] |= np.uint64(1) << np.uint64(c % 64)
    return mask


def _default_imaging_flags(raw: RawData) -> np.ndarray:
    flags = np.zeros(raw.n_readouts, dtype=np.uint64)
    for s in np.unique(raw.slice):
        rows = np.flatnonzero(raw.slice == s)
        flags[rows[0]] |= _bit("ACQ_FIRST_IN_SLICE")
        flags[rows[-1]] |= _bit("ACQ_LAST_IN_SLICE")
    if raw.n_readouts:
        flags[-1] |= _bit("ACQ_LAST_IN_MEASUREMENT")
    return flags


def _stamps(raw: RawData) -> np.ndarray:
    ticks = np.round(raw.time_s / raw.tick_s)
    if ticks.size and (ticks.min() < 0 or ticks.max() > np.iinfo(np.uint32).max):
        raise ValueError(
            "RawData.time_s: time stamps outside the uint32 range of acquisition_time_stamp "
            f"(tick {raw.tick_s} s)"
        )
    return ticks.astype(np.uint32)


def write_ismrmrd(
    path: str | os.PathLike[str],
    raw: RawData,
    *,
    extra_acquisitions: Iterable[ismrmrd.Acquisition] | None = None,
) -> Path:
    """Write ``raw`` as an ISMRMRD HDF5 file that the official ``ismrmrd`` package can read.

    Parameters
    ----------
    path : str or os.PathLike
        Output file. It is written to a temporary file in the same folder and renamed onto
        ``path`` (``os.replace``), so an existing file is replaced only by a complete one.
    raw : RawData
        Data to write. ``raw.kspace`` is in the section-3 convention; the sign step recorded in
        ``raw.kspace_sign`` is undone on writing (``"conjugate"``: the samples are conjugated
        back, as the file of a Siemens scanner holds them), so ``read_ismrmrd`` with the same
        option returns ``raw.kspace`` again.
    extra_acquisitions : iterable of ismrmrd.Acquisition, optional
        Written as they are, after all other acquisitions (navigators, dummy scans, or
        deliberately malformed readouts for tests).

    Returns
    -------
    pathlib.Path
        The output path.

    Notes
    -----
    Acquisition order: noise readouts (``ACQ_IS_NOISE_MEASUREMENT``; ``raw.noise`` cut into
    readouts of ``n_samples`` samples), then calibration readouts (``ACQ_IS_PARALLEL_CALIBRATION``,
    with the geometry of the first imaging readout of their slice), then the imaging readouts in
    order, then ``extra_acquisitions``. ``acquisition_time_stamp = round(time_s / tick_s)``;
    noise and calibration readouts get the earliest imaging time stamp. Imaging readouts keep
    ``raw.flags``; when those are all zero, ``ACQ_FIRST/LAST_IN_SLICE`` and
    ``ACQ_LAST_IN_MEASUREMENT`` are set. The header keeps the other content of
    ``raw.header_xml`` when that parses; otherwise it is built from scratch with a placeholder
    ``H1resonanceFrequency_Hz`` of 127.74 MHz (3 T). The table uses the exact compound dtype of
    ``ismrmrd.hdf5.acquisition_dtype``.

    Raises
    ------
    ValueError
        If imaging flags mark readouts as noise, calibration-only or skipped data, or time
        stamps do not fit ``uint32``.
    InputError
        If the output folder cannot be written.
    """
    n, c, ns = raw.n_readouts, raw.n_coils, raw.n_samples
    conj = raw.kspace_sign == "conjugate"
    stamps = _stamps(raw)
    first_stamp = np.uint32(stamps.min()) if stamps.size else np.uint32(0)

    flags = np.asarray(raw.flags, dtype=np.uint64)
    if not np.any(flags):
        flags = _default_imaging_flags(raw)
    forbidden = ("ACQ_IS_NOISE_MEASUREMENT", *SKIPPED_FLAGS)
    for name in forbidden:
        if np.any(_has(flags, name)):
            raise ValueError(f"RawData.flags: imaging readouts flagged {name}")
    cal_only = _has(flags, "ACQ_IS_PARALLEL_CALIBRATION") & ~_has(
        flags, "ACQ_IS_PARALLEL_CALIBRATION_AND_IMAGING"
    )
    if np.any(cal_only):
        raise ValueError(
            "RawData.flags: imaging readouts flagged ACQ_IS_PARALLEL_CALIBRATION without "
            "ACQ_IS_PARALLEL_CALIBRATION_AND_IMAGING"
        )

    # --- noise readouts
    noise_blocks: list[np.ndarray] = []
    if raw.noise is not None and raw.noise.shape[0]:
        seg = max(1, min(ns, 65535))
        for a in range(0, raw.noise.shape[0], seg):
            noise_blocks.append(raw.noise[a:a + seg].T)  # (C, n)
    n_noise = len(noise_blocks)
    n_cal = 0 if raw.calib_kspace is None else raw.calib_kspace.shape[0]
    extras = list(extra_acquisitions or [])
    total = n_noise + n_cal + n + len(extras)

    dtype = ismrmrd.hdf5.acquisition_dtype
    table = np.zeros(total, dtype=dtype)
    head = table["head"]
    head["version"] = 1
    head["scan_counter"] = np.arange(1, total + 1, dtype=np.uint32)
    head["sample_time_us"] = raw.sample_time_us
    data_obj = np.empty(total, dtype=object)
    traj_obj = np.empty(total, dtype=object)
    empty = np.zeros(0, dtype=np.float32)
    mask = _channel_mask(c)

    def fill_common(sl: slice) -> None:
        head["available_channels"][sl] = c
        head["active_channels"][sl] = c
        head["channel_mask"][sl] = mask

    # noise
    for i, blk in enumerate(noise_blocks):
        head["number_of_samples"][i] = blk.shape[1]
        head["flags"][i] = _bit("ACQ_IS_NOISE_MEASUREMENT")
        head["acquisition_time_stamp"][i] = first_stamp
        if raw.noise_sample_time_us > 0:
            head["sample_time_us"][i] = raw.noise_sample_time_us
        b = np.ascontiguousarray(np.conj(blk) if conj else blk, dtype=np.complex64)
        data_obj[i] = b.view(np.float32).reshape(-1)
        traj_obj[i] = empty
    fill_common(slice(0, n_noise))

    # calibration
    k0 = n_noise
    if n_cal:
        assert raw.calib_kspace is not None and raw.calib_slice is not None
        cs = slice(k0, k0 + n_cal)
        ref = np.zeros(n_cal, dtype=np.int64)
        for j, s in enumerate(raw.calib_slice):
            hits = np.flatnonzero(raw.slice == s)
            ref[j] = hits[0] if hits.size else 0
        head["number_of_samples"][cs] = ns
        head["flags"][cs] = _bit("ACQ_IS_PARALLEL_CALIBRATION")
        head["acquisition_time_stamp"][cs] = first_stamp if raw.calib_time_s is None else np.round(
            raw.calib_time_s / raw.tick_s).astype(np.uint32)
        head["center_sample"][cs] = raw.center_sample[ref]
        head["idx"]["kspace_encode_step_1"][cs] = raw.calib_e1
        head["idx"]["kspace_encode_step_2"][cs] = raw.calib_e2
        head["idx"]["slice"][cs] = raw.calib_slice
        for name in ("read_dir", "phase_dir", "slice_dir", "position"):
            head[name][cs] = getattr(raw, name)[ref]
        ck = np.conj(raw.calib_kspace) if conj else raw.calib_kspace
        ck = np.ascontiguousarray(ck, dtype=np.complex64).view(np.float32).reshape(n_cal, -1)
        for j in range(n_cal):
            data_obj[k0 + j] = ck[j]
            traj_obj[k0 + j] = empty
        fill_common(cs)

    # imaging
    k1 = k0 + n_cal
    im = slice(k1, k1 + n)
    head["number_of_samples"][im] = ns
    head["flags"][im] = flags
    head["acquisition_time_stamp"][im] = stamps
    head["center_sample"][im] = raw.center_sample
    for name, arr in (("kspace_encode_step_1", raw.e1), ("kspace_encode_step_2", raw.e2),
                      ("slice", raw.slice), ("average", raw.average), ("contrast", raw.contrast),
                      ("phase", raw.phase), ("repetition", raw.repetition), ("set", raw.set),
                      ("segment", raw.segment)):
        head["idx"][name][im] = arr
    for name in ("read_dir", "phase_dir", "slice_dir", "position"):
        head[name][im] = getattr(raw, name)
    k = np.conj(raw.kspace) if conj else raw.kspace
    k = np.ascontiguousarray(k, dtype=np.complex64).view(np.float32).reshape(n, -1)
    tr = None
    if raw.traj is not None:
        head["trajectory_dimensions"][im] = raw.traj.shape[2]
        tr = np.ascontiguousarray(raw.traj, dtype=np.float32).reshape(n, -1)
    for j in range(n):
        data_obj[k1 + j] = k[j]
        traj_obj[k1 + j] = tr[j] if tr is not None else empty
    fill_common(im)

    # extras, as given
    k2 = k1 + n
    for j, acq in enumerate(extras):
        head[k2 + j] = np.frombuffer(acq.getHead(), dtype=ismrmrd.hdf5.acquisition_header_dtype)[0]
        data_obj[k2 + j] = np.ascontiguousarray(acq.data, dtype=np.complex64).view(
            np.float32
        ).reshape(-1)
        traj_obj[k2 + j] = np.ascontiguousarray(acq.traj, dtype=np.float32).reshape(-1)

    table["data"] = data_obj
    table["traj"] = traj_obj
    xml_text = _header_xml(raw)

    target = Path(os.fspath(path))
    with atomic_output(target) as tmp:
        with h5py.File(tmp, "w") as f:
            g = f.create_group("dataset")
            xml_ds = g.create_dataset("xml", shape=(1,), dtype=h5py.special_dtype(vlen=bytes))
            xml_ds[0] = xml_text.encode("utf-8")
            g.create_dataset("data", data=table, maxshape=(None,), chunks=True)
    return target


