"""ISMRMRD reader, writer and summary (DESIGN section 5).

Files are generated in ``tmp_path``: by :func:`write_ismrmrd`, and independently by the official
``ismrmrd`` package API (``ismrmrd.Dataset.append_acquisition`` with ``ismrmrd.xsd`` headers), so
the reader is checked against a writer that is not our own.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

import h5py
import ismrmrd
import ismrmrd.xsd as xsd
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocorecon.errors import ConfigError, InputError
from mocorecon.io.ismrmrd import read_ismrmrd, summarize_ismrmrd, write_ismrmrd
from mocorecon.io.rawdata import RawData

# --------------------------------------------------------------------------- helpers


def _cplx(rng: np.random.Generator, *shape: int) -> np.ndarray:
    return (rng.standard_normal(shape) + 1j * rng.standard_normal(shape)).astype(np.complex64)


def _oblique() -> np.ndarray:
    """A proper rotation; its columns serve as read, phase, slice directions."""
    return Rotation.from_euler("xyz", [20.0, -35.0, 50.0], degrees=True).as_matrix()


def _raw(
    rng: np.random.Generator,
    *,
    n_coils: int = 3,
    n_samples: int = 16,
    e1: np.ndarray | None = None,
    vendor: str = "",
    kspace_sign: str = "ismrmrd",
    **kw: object,
) -> RawData:
    """Small 2D single-slice RawData with sensible geometry and increasing times."""
    e1 = np.arange(8) if e1 is None else np.asarray(e1)
    n = e1.size
    args: dict = dict(
        kspace=_cplx(rng, n, n_coils, n_samples),
        e1=e1,
        e2=np.zeros(n, dtype=int),
        slice=np.zeros(n, dtype=int),
        time_s=100.0 + 0.005 * np.arange(n),
        center_sample=n_samples // 2,
        read_dir=(1.0, 0.0, 0.0),
        phase_dir=(0.0, 1.0, 0.0),
        slice_dir=(0.0, 0.0, 1.0),
        position=(0.0, 0.0, 0.0),
        encoded_matrix=(n_samples, 8, 1),
        encoded_fov_mm=(400.0, 200.0, 5.0),
        recon_matrix=(n_samples // 2, 8, 1),
        recon_fov_mm=(200.0, 200.0, 5.0),
        center_e1=4,
        center_e2=0,
        vendor=vendor,
        kspace_sign=kspace_sign,
    )
    args.update(kw)
    return RawData(**args)


def _header(
    *,
    matrix: tuple[int, int, int],
    fov: tuple[float, float, float],
    recon_matrix: tuple[int, int, int],
    recon_fov: tuple[float, float, float],
    e1: tuple[int, int, int],
    e2: tuple[int, int, int],
    vendor: str | None = None,
    position: str | None = "HFS",
    n_coils: int = 3,
) -> str:
    """An XML header built with the official ``ismrmrd.xsd`` classes."""

    def space(m: tuple[int, int, int], f: tuple[float, float, float]) -> xsd.encodingSpaceType:
        return xsd.encodingSpaceType(
            matrixSize=xsd.matrixSizeType(x=m[0], y=m[1], z=m[2]),
            fieldOfView_mm=xsd.fieldOfViewMm(x=f[0], y=f[1], z=f[2]),
        )

    hdr = xsd.ismrmrdHeader(
        experimentalConditions=xsd.experimentalConditionsType(H1resonanceFrequency_Hz=63_500_000),
        acquisitionSystemInformation=xsd.acquisitionSystemInformationType(
            systemVendor=vendor, receiverChannels=n_coils
        ),
        encoding=[
            xsd.encodingType(
                encodedSpace=space(matrix, fov),
                reconSpace=space(recon_matrix, recon_fov),
                encodingLimits=xsd.encodingLimitsType(
                    kspace_encoding_step_1=xsd.limitType(minimum=e1[0], maximum=e1[1],
                                                         center=e1[2]),
                    kspace_encoding_step_2=xsd.limitType(minimum=e2[0], maximum=e2[1],
                                                         center=e2[2]),
                ),
                trajectory=xsd.trajectoryType.CARTESIAN,
            )
        ],
    )
    if position is not None:
        hdr.measurementInformation = xsd.measurementInformationType(
            patientPosition=xsd.patientPositionType(position)
        )
    return xsd.ToXML(hdr)


def _acq(
    data: np.ndarray,
    *,
    flags: tuple[int, ...] = (),
    e1: int = 0,
    e2: int = 0,
    slice_: int = 0,
    average: int = 0,
    stamp: int = 0,
    center: int = 0,
    dirs: np.ndarray | None = None,
    position: tuple[float, float, float] = (0.0, 0.0, 0.0),
    **kw: object,
) -> ismrmrd.Acquisition:
    """An acquisition built with the official ``ismrmrd.Acquisition`` API."""
    acq = ismrmrd.Acquisition.from_array(
        np.ascontiguousarray(data, dtype=np.complex64),
        acquisition_time_stamp=stamp,
        center_sample=center,
        **kw,
    )
    for b in flags:
        acq.set_flag(b)
    acq.idx.kspace_encode_step_1 = e1
    acq.idx.kspace_encode_step_2 = e2
    acq.idx.slice = slice_
    acq.idx.average = average
    m = np.eye(3) if dirs is None else dirs
    acq.read_dir[:] = m[:, 0].tolist()
    acq.phase_dir[:] = m[:, 1].tolist()
    acq.slice_dir[:] = m[:, 2].tolist()
    acq.position[:] = list(position)
    return acq


def _digest(path: Path) -> tuple[str, int]:
    return hashlib.sha256(path.read_bytes()).hexdigest(), path.stat().st_mtime_ns


# --------------------------------------------------------------------------- independent writer


@pytest.fixture
def official_3d(tmp_path: Path, rng: np.random.Generator) -> dict:
    """3D oblique Cartesian file written with the official ismrmrd API, with extras to skip."""
    path = tmp_path / "official_3d.h5"
    c, ns = 3, 24
    m = _oblique()
    pos = (12.5, -30.25, 41.0)
    tick = 1e-3
    stamp0 = 34_000_000  # large stamps: float64 seconds must be exact to the tick
    ds = ismrmrd.Dataset(str(path), "dataset", create_if_needed=True)
    ds.write_xml_header(
        _header(matrix=(ns, 10, 6), fov=(240.0, 120.0, 60.0), recon_matrix=(ns // 2, 10, 6),
                recon_fov=(120.0, 120.0, 60.0), e1=(0, 9, 5), e2=(0, 5, 3), position="FFS")
    )
    expect: dict = {"kspace": [], "e1": [], "e2": [], "average": [], "stamp": [], "flags": []}
    noise = [_cplx(rng, c, 20), _cplx(rng, c, 20)]
    stamp = stamp0
    for nz in noise:
        ds.append_acquisition(_acq(nz, flags=(ismrmrd.ACQ_IS_NOISE_MEASUREMENT,), stamp=stamp))
        stamp += 1
    ds.append_acquisition(_acq(_cplx(rng, c, ns), flags=(ismrmrd.ACQ_IS_DUMMYSCAN_DATA,),
                               stamp=stamp, dirs=m, position=pos, center=ns // 2))
    calib = []
    for e1 in (4, 5, 6):  # calibration-only lines (separate reference)
        d = _cplx(rng, c, ns)
        calib.append((e1, d))
        ds.append_acquisition(_acq(d, flags=(ismrmrd.ACQ_IS_PARALLEL_CALIBRATION,), e1=e1,
                                   e2=3, stamp=stamp, dirs=m, position=pos, center=ns // 2))
        stamp += 1
    for e2 in range(6):
        for e1 in range(10):
            fl: tuple[int, ...] = ()
            if 4 <= e1 <= 6 and 2 <= e2 <= 4:  # embedded ACS: calibration AND imaging
                fl = (ismrmrd.ACQ_IS_PARALLEL_CALIBRATION,
                      ismrmrd.ACQ_IS_PARALLEL_CALIBRATION_AND_IMAGING)
            for avg in range(2 if (e1, e2) == (5, 3) else 1):
                d = _cplx(rng, c, ns)
                ds.append_acquisition(_acq(d, flags=fl, e1=e1, e2=e2, average=avg, stamp=stamp,
                                           dirs=m, position=pos, center=ns // 2 - 2,
                                           sample_time_us=5.0))
                expect["kspace"].append(d)
                expect["e1"].append(e1)
                expect["e2"].append(e2)
                expect["average"].append(avg)
                expect["stamp"].append(stamp)
                expect["flags"].append(fl)
                stamp += 3
            if (e1, e2) == (9, 2):  # a navigator and a phase-correction line mid-scan
                ds.append_acquisition(_acq(_cplx(rng, c, 8), flags=(ismrmrd.ACQ_IS_NAVIGATION_DATA,),
                                           stamp=stamp, dirs=m, position=pos))
                ds.append_acquisition(_acq(_cplx(rng, c, ns), flags=(ismrmrd.ACQ_IS_PHASECORR_DATA,),
                                           stamp=stamp, dirs=m, position=pos))
    ds.close()
    expect.update(path=path, dirs=m, pos=pos, tick=tick, noise=noise, calib=calib, ns=ns, c=c)
    return expect


def test_official_writer_3d_oblique(official_3d: dict) -> None:
    e = official_3d
    raw = read_ismrmrd(e["path"], tick_s=e["tick"])
    n = len(e["kspace"])
    assert raw.n_readouts == n == 61
    assert raw.kspace.dtype == np.complex64
    assert raw.kspace.shape == (n, e["c"], e["ns"])
    np.testing.assert_array_equal(raw.kspace, np.stack(e["kspace"]))  # no vendor: no conjugation
    assert raw.kspace_sign == "ismrmrd"
    np.testing.assert_array_equal(raw.e1, e["e1"])
    np.testing.assert_array_equal(raw.e2, e["e2"])
    np.testing.assert_array_equal(raw.average, e["average"])
    for name in ("e1", "e2", "slice", "average", "repetition", "contrast", "segment",
                 "center_sample"):
        assert getattr(raw, name).dtype == np.int64
    assert np.all(raw.center_sample == e["ns"] // 2 - 2)

    # time: float64 seconds, stamp * tick exactly
    assert raw.time_s.dtype == np.float64
    np.testing.assert_array_equal(raw.time_s, np.asarray(e["stamp"], dtype=np.float64) * 1e-3)
    assert raw.has_timestamps
    assert raw.time_span_s == pytest.approx((e["stamp"][-1] - e["stamp"][0]) * 1e-3)
    assert raw.tick_s == 1e-3

    # geometry: float64, patient frame, as stored (float32 precision)
    m = e["dirs"]
    for name, col in (("read_dir", 0), ("phase_dir", 1), ("slice_dir", 2)):
        arr = getattr(raw, name)
        assert arr.dtype == np.float64 and arr.shape == (n, 3)
        np.testing.assert_allclose(arr, np.broadcast_to(m[:, col], (n, 3)), atol=1e-7)
    np.testing.assert_allclose(raw.position, np.broadcast_to(e["pos"], (n, 3)), atol=1e-5)

    # header
    np.testing.assert_array_equal(raw.encoded_matrix, [24, 10, 6])
    np.testing.assert_allclose(raw.encoded_fov_mm, [240.0, 120.0, 60.0])
    np.testing.assert_array_equal(raw.recon_matrix, [12, 10, 6])
    np.testing.assert_allclose(raw.recon_fov_mm, [120.0, 120.0, 60.0])
    assert raw.oversampling == pytest.approx(2.0)
    assert (raw.center_e1, raw.center_e2) == (5, 3)
    assert raw.e1_limits == (0, 9) and raw.e2_limits == (0, 5)
    assert raw.is_3d and raw.n_slices == 1 and raw.n_coils == 3
    assert raw.trajectory == "cartesian"
    assert raw.patient_position == "FFS"
    assert raw.vendor == ""
    assert raw.sample_time_us == pytest.approx(5.0)
    assert "ismrmrdHeader" in raw.header_xml
    assert raw.source == str(e["path"])

    # calibration-only lines go to the calibration arrays; embedded ACS stays imaging
    assert raw.calib_kspace is not None
    np.testing.assert_array_equal(raw.calib_kspace, np.stack([d for _, d in e["calib"]]))
    np.testing.assert_array_equal(raw.calib_e1, [4, 5, 6])
    np.testing.assert_array_equal(raw.calib_e2, [3, 3, 3])
    np.testing.assert_array_equal(raw.calib_slice, [0, 0, 0])
    acs = np.array([bool(f) for f in e["flags"]])
    assert acs.sum() == 10  # 3 x 3 lines, one of them twice (averages)
    bit = np.uint64(1) << np.uint64(ismrmrd.ACQ_IS_PARALLEL_CALIBRATION_AND_IMAGING - 1)
    np.testing.assert_array_equal((raw.flags & bit) != 0, acs)

    # noise readouts stacked (samples, coils)
    assert raw.noise is not None and raw.noise.shape == (40, 3)
    np.testing.assert_array_equal(raw.noise, np.concatenate([nz.T for nz in e["noise"]]))

    counts = raw.counts_by_flag
    assert counts["total"] == 2 + 1 + 3 + 61 + 2
    assert counts["imaging"] == 61
    assert counts["calibration"] == 3
    assert counts["noise"] == 2
    assert counts["skipped"] == 3
    assert counts["ACQ_IS_NOISE_MEASUREMENT"] == 2
    assert counts["ACQ_IS_DUMMYSCAN_DATA"] == 1
    assert counts["ACQ_IS_NAVIGATION_DATA"] == 1
    assert counts["ACQ_IS_PHASECORR_DATA"] == 1
    assert counts["ACQ_IS_PARALLEL_CALIBRATION"] == 3 + 10
    assert counts["ACQ_IS_PARALLEL_CALIBRATION_AND_IMAGING"] == 10
    # acquisition_index points back into the file: the first imaging readout is acquisition 6
    assert raw.acquisition_index[0] == 6
    assert raw.warnings == []


def test_official_writer_summary(official_3d: dict) -> None:
    text = summarize_ismrmrd(official_3d["path"], tick_s=1e-3)
    assert "encoded matrix: 24 x 10 x 6, FOV 240 x 120 x 60 mm" in text
    assert "recon matrix:   12 x 10 x 6, FOV 120 x 120 x 60 mm" in text
    assert "readout oversampling: 2" in text
    assert "trajectory: cartesian, 3D" in text
    assert "patient position: FFS" in text
    assert "coils: 3" in text
    assert "imaging readouts: 61 of 69 acquisitions" in text
    assert "ACQ_IS_NAVIGATION_DATA 1" in text
    assert "center_sample 10" in text
    assert "e1 0..9 (centre 5), e2 0..5 (centre 3)" in text
    assert "averages 2" in text
    assert "read_dir  (" in text and "position  (12.50, -30.25, 41.00) mm" in text
    assert "time span: 0.180 s" in text
    assert "noise readouts: 2 (40 samples per coil)" in text
    assert "calibration-only readouts: 3" in text


def test_official_writer_discard_and_header_centre(tmp_path: Path, rng: np.random.Generator
                                                    ) -> None:
    """discard_pre/post samples are removed and center_sample shifts with discard_pre."""
    path = tmp_path / "discard.h5"
    ds = ismrmrd.Dataset(str(path), create_if_needed=True)
    ds.write_xml_header(
        _header(matrix=(16, 4, 1), fov=(200.0, 100.0, 4.0), recon_matrix=(8, 4, 1),
                recon_fov=(100.0, 100.0, 4.0), e1=(0, 3, 2), e2=(0, 0, 0), vendor="GE")
    )
    full = [_cplx(rng, 2, 20) for _ in range(4)]
    for i, d in enumerate(full):
        ds.append_acquisition(_acq(d, e1=i, center=10, discard_pre=3, discard_post=1, stamp=i))
    ds.close()
    raw = read_ismrmrd(path)
    assert raw.kspace.shape == (4, 2, 16)
    np.testing.assert_array_equal(raw.kspace, np.stack([d[:, 3:19] for d in full]))
    assert np.all(raw.center_sample == 7)
    assert raw.kspace_sign == "ismrmrd"  # GE: auto keeps the sign


# --------------------------------------------------------------------------- own writer


def test_roundtrip_3d_oblique_and_official_reader(tmp_path: Path, rng: np.random.Generator
                                                  ) -> None:
    m = _oblique()
    e1, e2 = np.meshgrid(np.arange(6), np.arange(4), indexing="ij")
    e1, e2 = e1.ravel(), e2.ravel()
    n = e1.size
    raw = _raw(
        rng, e1=e1, e2=e2, read_dir=m[:, 0], phase_dir=m[:, 1], slice_dir=m[:, 2],
        position=(3.0, -4.5, 10.0), encoded_matrix=(16, 6, 4), encoded_fov_mm=(320, 160, 80),
        recon_matrix=(8, 6, 4), recon_fov_mm=(160, 160, 80), center_e1=3, center_e2=2,
        repetition=np.arange(n) % 2, contrast=np.arange(n) % 3, segment=np.arange(n) % 4,
        patient_position="HFP", noise=_cplx(rng, 37, 3),
        calib_kspace=_cplx(rng, 2, 3, 16), calib_e1=[2, 3], calib_e2=[2, 2], calib_slice=[0, 0],
        time_s=250.0 + 0.0025 * np.arange(n) * 4,
    )
    path = tmp_path / "own.h5"
    assert write_ismrmrd(path, raw) == path
    back = read_ismrmrd(path)
    np.testing.assert_array_equal(back.kspace, raw.kspace)
    for name in ("e1", "e2", "slice", "average", "repetition", "contrast", "segment",
                 "center_sample", "encoded_matrix", "recon_matrix"):
        np.testing.assert_array_equal(getattr(back, name), getattr(raw, name), err_msg=name)
    np.testing.assert_allclose(back.time_s, raw.time_s, rtol=0, atol=1e-9)
    for name in ("read_dir", "phase_dir", "slice_dir", "position"):
        np.testing.assert_allclose(getattr(back, name), getattr(raw, name), atol=1e-6)
    np.testing.assert_allclose(back.encoded_fov_mm, raw.encoded_fov_mm)
    np.testing.assert_allclose(back.recon_fov_mm, raw.recon_fov_mm)
    assert (back.center_e1, back.center_e2) == (3, 2)
    assert back.patient_position == "HFP" and back.is_3d
    np.testing.assert_array_equal(back.noise, raw.noise)  # 37 samples in readouts of 16
    np.testing.assert_array_equal(back.calib_kspace, raw.calib_kspace)
    np.testing.assert_array_equal(back.calib_e1, [2, 3])
    assert back.counts_by_flag["noise"] == 3 and back.counts_by_flag["calibration"] == 2

    # the official package reads our file
    ds = ismrmrd.Dataset(str(path), "dataset", mode="r")
    try:
        hdr = xsd.CreateFromDocument(ds.read_xml_header())
        n_acq = ds.number_of_acquisitions()
        first = ds.read_acquisition(0)
        img0 = ds.read_acquisition(n_acq - n)
    finally:
        ds.close()
    assert n_acq == 3 + 2 + n
    assert first.is_flag_set(ismrmrd.ACQ_IS_NOISE_MEASUREMENT)
    np.testing.assert_array_equal(img0.data, raw.kspace[0])
    assert img0.idx.kspace_encode_step_1 == e1[0]
    assert img0.center_sample == 8
    np.testing.assert_allclose(img0.read_dir, m[:, 0], atol=1e-7)
    enc = hdr.encoding[0]
    assert (enc.encodedSpace.matrixSize.x, enc.encodedSpace.matrixSize.z) == (16, 4)
    assert enc.reconSpace.fieldOfView_mm.x == pytest.approx(160.0)
    assert enc.encodingLimits.kspace_encoding_step_1.center == 3
    assert enc.trajectory == xsd.trajectoryType.CARTESIAN
    assert hdr.acquisitionSystemInformation.receiverChannels == 3
    assert hdr.measurementInformation.patientPosition == xsd.patientPositionType.HFP


def test_2d_multislice_positions(tmp_path: Path, rng: np.random.Generator) -> None:
    m = _oblique()
    order = [0, 2, 1]  # interleaved slice acquisition order
    centre = np.array([5.0, -7.0, 20.0])
    pos_of = {s: centre + (s - 1) * 6.0 * m[:, 2] for s in range(3)}
    sl = np.repeat(order, 8)
    e1 = np.tile(np.arange(8), 3)
    raw = _raw(rng, e1=e1, slice=sl, position=np.stack([pos_of[s] for s in sl]),
               read_dir=m[:, 0], phase_dir=m[:, 1], slice_dir=m[:, 2],
               encoded_fov_mm=(400.0, 200.0, 4.0), recon_fov_mm=(200.0, 200.0, 4.0))
    path = tmp_path / "ms.h5"
    write_ismrmrd(path, raw)
    back = read_ismrmrd(path)
    assert not back.is_3d and back.n_slices == 3 and back.slice_limits == (0, 2)
    assert back.recon_fov_mm[2] == pytest.approx(4.0)  # 2D: z FOV is the slice thickness
    for s in range(3):
        np.testing.assert_allclose(back.position[back.slice == s], np.tile(pos_of[s], (8, 1)),
                                   atol=1e-5)
    # first/last-in-slice flags were set by the writer
    first = np.uint64(1) << np.uint64(ismrmrd.ACQ_FIRST_IN_SLICE - 1)
    assert np.count_nonzero(back.flags & first) == 3
    text = summarize_ismrmrd(path)
    assert "slices: 3" in text and "trajectory: cartesian, 2D" in text
    assert "slice 2: position (" in text
    assert f"{float(np.dot(pos_of[2], m[:, 2])):.2f} mm along slice_dir" in text


def test_extra_acquisitions_are_skipped(tmp_path: Path, rng: np.random.Generator) -> None:
    raw = _raw(rng)
    extras = [
        _acq(_cplx(rng, 3, 16), flags=(ismrmrd.ACQ_IS_NAVIGATION_DATA,)),
        _acq(_cplx(rng, 3, 16), flags=(ismrmrd.ACQ_IS_DUMMYSCAN_DATA,)),
        _acq(_cplx(rng, 3, 4), flags=(ismrmrd.ACQ_IS_RTFEEDBACK_DATA,)),
        _acq(_cplx(rng, 3, 16), flags=(ismrmrd.ACQ_IS_HPFEEDBACK_DATA,)),
        _acq(_cplx(rng, 3, 16), flags=(ismrmrd.ACQ_IS_SURFACECOILCORRECTIONSCAN_DATA,)),
    ]
    path = tmp_path / "extras.h5"
    write_ismrmrd(path, raw, extra_acquisitions=extras)
    back = read_ismrmrd(path)
    np.testing.assert_array_equal(back.kspace, raw.kspace)
    assert back.counts_by_flag["skipped"] == 5 and back.counts_by_flag["total"] == 13


# --------------------------------------------------------------------------- sign convention


def test_siemens_sign(tmp_path: Path, rng: np.random.Generator) -> None:
    raw = _raw(rng, vendor="Siemens Healthineers", kspace_sign="ismrmrd")  # file holds kspace
    path = tmp_path / "siemens.h5"
    write_ismrmrd(path, raw)
    auto = read_ismrmrd(path)
    assert auto.kspace_sign == "conjugate" and auto.vendor == "Siemens Healthineers"
    np.testing.assert_array_equal(auto.kspace, np.conj(raw.kspace))
    keep = read_ismrmrd(path, kspace_sign="ismrmrd")
    assert keep.kspace_sign == "ismrmrd"
    np.testing.assert_array_equal(keep.kspace, raw.kspace)
    forced = read_ismrmrd(path, kspace_sign="conjugate")
    np.testing.assert_array_equal(forced.kspace, np.conj(raw.kspace))

    # round trip of what was read is the identity, and reproduces the file's samples
    again = tmp_path / "siemens_again.h5"
    write_ismrmrd(again, auto)
    back = read_ismrmrd(again)
    np.testing.assert_array_equal(back.kspace, auto.kspace)
    np.testing.assert_array_equal(read_ismrmrd(again, kspace_sign="ismrmrd").kspace, raw.kspace)


def test_siemens_noise_and_calibration_conjugated(tmp_path: Path, rng: np.random.Generator
                                                  ) -> None:
    raw = _raw(rng, vendor="SIEMENS", kspace_sign="ismrmrd", noise=_cplx(rng, 10, 3),
               calib_kspace=_cplx(rng, 1, 3, 16), calib_e1=[4])
    path = tmp_path / "s.h5"
    write_ismrmrd(path, raw)
    auto = read_ismrmrd(path)
    np.testing.assert_array_equal(auto.noise, np.conj(raw.noise))
    np.testing.assert_array_equal(auto.calib_kspace, np.conj(raw.calib_kspace))


def test_other_vendor_auto_keeps_sign_and_conjugate_option(tmp_path: Path,
                                                           rng: np.random.Generator) -> None:
    raw = _raw(rng, vendor="Philips")
    path = tmp_path / "p.h5"
    write_ismrmrd(path, raw)
    np.testing.assert_array_equal(read_ismrmrd(path).kspace, raw.kspace)
    forced = read_ismrmrd(path, kspace_sign="conjugate")
    assert forced.kspace_sign == "conjugate"
    np.testing.assert_array_equal(forced.kspace, np.conj(raw.kspace))


def test_bad_options(tmp_path: Path, rng: np.random.Generator) -> None:
    path = tmp_path / "x.h5"
    write_ismrmrd(path, _raw(rng))
    with pytest.raises(ConfigError, match="kspace_sign"):
        read_ismrmrd(path, kspace_sign="flip")
    with pytest.raises(ValueError, match="tick_s"):
        read_ismrmrd(path, tick_s=0.0)


# --------------------------------------------------------------------------- degenerate headers


def test_zero_direction_cosines_warn(tmp_path: Path, rng: np.random.Generator) -> None:
    raw = _raw(rng, read_dir=(0, 0, 0), phase_dir=(0, 0, 0), slice_dir=(0, 0, 0))
    path = tmp_path / "zero_dirs.h5"
    write_ismrmrd(path, raw)
    with pytest.warns(UserWarning, match="all-zero direction cosines; assuming identity") as rec:
        back = read_ismrmrd(path)
    assert len(rec) == 1  # once, not per readout
    np.testing.assert_array_equal(back.read_dir, np.tile([1.0, 0, 0], (8, 1)))
    np.testing.assert_array_equal(back.phase_dir, np.tile([0, 1.0, 0], (8, 1)))
    np.testing.assert_array_equal(back.slice_dir, np.tile([0, 0, 1.0], (8, 1)))
    assert any("all-zero direction cosines" in w for w in back.warnings)


def test_partly_zero_direction_is_an_error(tmp_path: Path, rng: np.random.Generator) -> None:
    raw = _raw(rng, read_dir=(0, 0, 0))
    path = tmp_path / "bad_dirs.h5"
    write_ismrmrd(path, raw)
    with pytest.raises(InputError, match=r"bad_dirs\.h5: acquisition 0: read_dir has length 0"):
        read_ismrmrd(path)


def test_zero_time_stamps_warn(tmp_path: Path, rng: np.random.Generator) -> None:
    raw = _raw(rng, time_s=np.zeros(8))
    assert raw.has_timestamps is False
    path = tmp_path / "no_time.h5"
    write_ismrmrd(path, raw)
    with pytest.warns(UserWarning, match="acquisition_time_stamp .* is 0"):
        back = read_ismrmrd(path)
    assert back.has_timestamps is False
    assert back.time_s.dtype == np.float64 and np.all(back.time_s == 0)
    assert "no time stamps" in summarize_ismrmrd(path)


def test_time_stamps_wrap_at_midnight(tmp_path: Path, rng: np.random.Generator) -> None:
    tick = 2.5e-3
    day = 34_560_000  # ticks in 24 h
    stamps = np.array([day - 2, day - 1, 0, 1, 2, 3, 4, 5])
    raw = _raw(rng, time_s=stamps * tick)
    path = tmp_path / "midnight.h5"
    write_ismrmrd(path, raw)
    with pytest.warns(UserWarning, match="midnight"):
        back = read_ismrmrd(path)
    np.testing.assert_allclose(np.diff(back.time_s), tick, rtol=0, atol=1e-9)
    assert back.time_s[2] == pytest.approx(86_400.0)


def test_center_sample_zero_everywhere_warns(tmp_path: Path, rng: np.random.Generator) -> None:
    path = tmp_path / "c0.h5"
    write_ismrmrd(path, _raw(rng, center_sample=0))
    with pytest.warns(UserWarning, match="center_sample is 0"):
        back = read_ismrmrd(path)
    assert np.all(back.center_sample == 8)


# --------------------------------------------------------------------------- bad files


def test_not_hdf5(tmp_path: Path) -> None:
    path = tmp_path / "notes.txt"
    path.write_text("this is not an ISMRMRD file\n")
    with pytest.raises(InputError, match=r"notes\.txt: not an HDF5 file") as exc:
        read_ismrmrd(path)
    assert "\n" not in str(exc.value)
    with pytest.raises(InputError, match=r"notes\.txt"):
        summarize_ismrmrd(path)


def test_missing_file_and_folder(tmp_path: Path) -> None:
    with pytest.raises(InputError, match=r"absent\.h5: file not found"):
        read_ismrmrd(tmp_path / "absent.h5")
    with pytest.raises(InputError, match="is a folder"):
        read_ismrmrd(tmp_path)


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root reads any file")
def test_unreadable_file(tmp_path: Path, rng: np.random.Generator) -> None:
    path = tmp_path / "locked.h5"
    write_ismrmrd(path, _raw(rng))
    path.chmod(0)
    try:
        with pytest.raises(InputError, match=r"locked\.h5: cannot read"):
            read_ismrmrd(path)
    finally:
        path.chmod(0o644)


def test_truncated_hdf5_is_unreadable(tmp_path: Path, rng: np.random.Generator) -> None:
    good = tmp_path / "good.h5"
    write_ismrmrd(good, _raw(rng))
    path = tmp_path / "cut.h5"
    path.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(InputError, match=r"cut\.h5: unreadable HDF5 file") as exc:
        read_ismrmrd(path)
    assert "\n" not in str(exc.value)


def test_other_encoding_space_skipped(tmp_path: Path, rng: np.random.Generator) -> None:
    raw = _raw(rng)
    path = tmp_path / "enc1.h5"
    write_ismrmrd(path, raw, extra_acquisitions=[_acq(_cplx(rng, 3, 16), encoding_space_ref=1)])
    with pytest.warns(UserWarning, match="encoding_space_ref != 0 skipped"):
        back = read_ismrmrd(path)
    np.testing.assert_array_equal(back.kspace, raw.kspace)
    assert back.counts_by_flag["other_encoding"] == 1


def test_no_dataset_group(tmp_path: Path) -> None:
    path = tmp_path / "other.h5"
    with h5py.File(path, "w") as f:
        f.create_group("images")
    with pytest.raises(InputError, match=r"other\.h5: no '/dataset' group"):
        read_ismrmrd(path)


def test_no_acquisitions(tmp_path: Path) -> None:
    path = tmp_path / "empty.h5"
    xml = _header(matrix=(8, 8, 1), fov=(1.0, 1.0, 1.0), recon_matrix=(8, 8, 1),
                  recon_fov=(1.0, 1.0, 1.0), e1=(0, 7, 4), e2=(0, 0, 0))
    ds = ismrmrd.Dataset(str(path), create_if_needed=True)
    ds.write_xml_header(xml)
    ds.close()
    with pytest.raises(InputError, match=r"empty\.h5: /dataset/data missing"):
        read_ismrmrd(path)
    with h5py.File(path, "a") as f:
        f["dataset"].create_dataset("data", (0,), maxshape=(None,),
                                    dtype=ismrmrd.hdf5.acquisition_dtype)
    with pytest.raises(InputError, match=r"empty\.h5: /dataset/data: no acquisitions"):
        read_ismrmrd(path)


def test_only_noise_is_no_imaging(tmp_path: Path, rng: np.random.Generator) -> None:
    path = tmp_path / "noise_only.h5"
    ds = ismrmrd.Dataset(str(path), create_if_needed=True)
    ds.write_xml_header(_header(matrix=(8, 8, 1), fov=(1.0, 1.0, 1.0), recon_matrix=(8, 8, 1),
                                recon_fov=(1.0, 1.0, 1.0), e1=(0, 7, 4), e2=(0, 0, 0)))
    ds.append_acquisition(_acq(_cplx(rng, 2, 8), flags=(ismrmrd.ACQ_IS_NOISE_MEASUREMENT,)))
    ds.close()
    with pytest.raises(InputError, match=r"noise_only\.h5: no imaging acquisitions among 1"):
        read_ismrmrd(path)


def test_missing_header_field(tmp_path: Path, rng: np.random.Generator) -> None:
    path = tmp_path / "hdr.h5"
    write_ismrmrd(path, _raw(rng))
    with h5py.File(path, "a") as f:
        xml = f["dataset/xml"][0].decode()
        start = xml.index("<reconSpace>")
        stop = xml.index("</reconSpace>") + len("</reconSpace>")
        f["dataset/xml"][0] = (xml[:start] + xml[stop:]).encode()
    with pytest.raises(InputError, match=r"hdr\.h5: header: encoding\[0\]\.reconSpace missing"):
        read_ismrmrd(path)
    with h5py.File(path, "a") as f:
        f["dataset/xml"][0] = b"<ismrmrdHeader><encoding>"
    with pytest.raises(InputError, match=r"hdr\.h5: header: not valid XML"):
        read_ismrmrd(path)


@pytest.mark.parametrize(
    ("shape", "message"),
    [
        ((3, 12), r"acquisition 8: number_of_samples 12 differs from 16 of acquisition 0"),
        ((2, 16), r"acquisition 8: active_channels 2 differs from 3 of acquisition 0"),
        ((3, 0), r"acquisition 8: number_of_samples 0"),
    ],
)
def test_inconsistent_readouts(tmp_path: Path, rng: np.random.Generator,
                               shape: tuple[int, int], message: str) -> None:
    path = tmp_path / "scan.h5"
    write_ismrmrd(path, _raw(rng), extra_acquisitions=[_acq(_cplx(rng, *shape), center=0)])
    with pytest.raises(InputError, match=r"scan\.h5: " + message):
        read_ismrmrd(path)


def test_truncated_sample_array(tmp_path: Path, rng: np.random.Generator) -> None:
    path = tmp_path / "trunc.h5"
    write_ismrmrd(path, _raw(rng))
    with h5py.File(path, "a") as f:
        row = f["dataset/data"][3]
        row["data"] = row["data"][:-2]
        f["dataset/data"][3] = row
    with pytest.raises(InputError, match=r"trunc\.h5: acquisition 3: data holds 94 floats"):
        read_ismrmrd(path)


# --------------------------------------------------------------------------- read-only, atomic


def test_inputs_never_modified(tmp_path: Path, official_3d: dict) -> None:
    path: Path = official_3d["path"]
    before = _digest(path)
    read_ismrmrd(path, tick_s=1e-3)
    summarize_ismrmrd(path, tick_s=1e-3)
    assert _digest(path) == before
    path.chmod(0o444)
    try:
        raw = read_ismrmrd(path, tick_s=1e-3)
        summarize_ismrmrd(path)
    finally:
        path.chmod(0o644)
    assert raw.n_readouts == 61
    assert _digest(path) == before
    assert sorted(p.name for p in path.parent.iterdir()) == [path.name]


def test_write_is_atomic(tmp_path: Path, rng: np.random.Generator) -> None:
    path = tmp_path / "out.h5"
    write_ismrmrd(path, _raw(rng))
    first = read_ismrmrd(path)
    before = _digest(path)
    bad = _raw(rng, flags=np.full(8, np.uint64(1) << np.uint64(ismrmrd.ACQ_IS_NOISE_MEASUREMENT
                                                                   - 1)))
    with pytest.raises(ValueError, match="ACQ_IS_NOISE_MEASUREMENT"):
        write_ismrmrd(path, bad)
    assert _digest(path) == before
    second = _raw(rng)
    write_ismrmrd(path, second)  # replaces the existing file
    np.testing.assert_array_equal(read_ismrmrd(path).kspace, second.kspace)
    assert not np.array_equal(first.kspace, second.kspace)
    assert [p.name for p in tmp_path.iterdir()] == ["out.h5"]


# --------------------------------------------------------------------------- container


def test_rawdata_validation(rng: np.random.Generator) -> None:
    raw = _raw(rng)
    assert raw.n_readouts == 8 and raw.n_coils == 3 and raw.n_samples == 16
    assert raw.read_dir.shape == (8, 3) and raw.center_sample.dtype == np.int64
    assert raw.e1_limits == (0, 7) and raw.calib_kspace is None and raw.noise is None
    with pytest.raises(ValueError, match="time_s"):
        _raw(rng, time_s=np.zeros(8, dtype=np.float32))
    with pytest.raises(ValueError, match="kspace_sign"):
        _raw(rng, kspace_sign="auto")
    with pytest.raises(ValueError, match="e2"):
        _raw(rng, e1=np.arange(8), e2=np.zeros(7))
    with pytest.raises(ValueError, match="center_sample"):
        _raw(rng, center_sample=16)
