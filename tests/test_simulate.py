"""Tests of ``mocorecon.sim.simulate``: files, formats, and the ground truth checked
against independent computations (numpy FFT, scipy rotations and SLERP, nibabel affines)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation, Slerp

from mocorecon.errors import ConfigError
from mocorecon.geometry.siemens import slice_matrix_from_siemens
from mocorecon.io.ismrmrd import read_ismrmrd
from mocorecon.io.nifti import read_nifti
from mocorecon.io.tracking import read_cross_calibration, read_tracking
from mocorecon.phantom import rasterize
from mocorecon.sim.simulate import (
    MOTION_PROFILES,
    SimulationResult,
    patient_motion_profile,
    simulate,
)

MATRIX = (32, 28, 16)  # non-square, so that a swapped axis order cannot pass
N_COILS = 4


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> SimulationResult:
    lines: list[str] = []
    result = simulate(tmp_path_factory.mktemp("sim") / "out", matrix=MATRIX, n_coils=N_COILS,
                      progress=lines.append)
    assert lines and lines[-1].startswith("simulate: done")
    return result


@pytest.fixture(scope="module")
def paper(tmp_path_factory: pytest.TempPathFactory) -> SimulationResult:
    return simulate(tmp_path_factory.mktemp("paper"), scenario="paper", matrix=(24, 24, 20),
                    n_coils=N_COILS)


# ----------------------------------------------------------------------------- helpers


def cartesian_fft_recon(path: Path) -> tuple[np.ndarray, object]:
    """Coil images (C, N0, N1, N2) by a centred inverse FFT, readout oversampling cropped."""
    raw = read_ismrmrd(path)
    n_s = raw.n_samples
    grid = np.zeros((raw.n_coils, n_s, raw.encoded_matrix[1], raw.encoded_matrix[2]), complex)
    grid[:, :, raw.e1, raw.e2] = raw.kspace.transpose(1, 2, 0)  # (C, sample, e1, e2)
    axes = (1, 2, 3)
    img = np.fft.fftshift(np.fft.ifftn(np.fft.ifftshift(grid, axes=axes), axes=axes), axes=axes)
    n0 = int(raw.recon_matrix[0])
    start = n_s // 2 - n0 // 2
    return img[:, start:start + n0], raw


def combine(coil_images: np.ndarray, result: SimulationResult) -> np.ndarray:
    """Optimal coil combination with the known (scanner-fixed) coil maps."""
    maps = result.coils.evaluate(tuple(int(n) for n in result.recon_matrix),
                                 tuple(float(d) for d in result.voxel_size_mm)).numpy()
    return (np.conj(maps) * coil_images).sum(0) / (np.abs(maps) ** 2).sum(0)


def correlation(x: np.ndarray, y: np.ndarray) -> float:
    x, y = np.ravel(x), np.ravel(y)
    return float(np.dot(x, y) / (np.linalg.norm(x) * np.linalg.norm(y)))


def nrmse_after_scale(x: np.ndarray, y: np.ndarray) -> float:
    x, y = np.ravel(x), np.ravel(y)
    s = np.dot(x, y) / np.dot(x, x)
    return float(np.linalg.norm(s * x - y) / np.linalg.norm(y))


def mirror(img: np.ndarray, axis: int) -> np.ndarray:
    """Point mirror u -> -u along one axis on the fftshift grid (index i -> (N - i) mod N)."""
    return np.roll(np.flip(img, axis), 1, axis)


def motion_from_log(result: SimulationResult, query_scanner_s: np.ndarray) -> np.ndarray:
    """Patient-frame motion from the stored log, with scipy (independent of the engine)."""
    log = read_tracking(result.tracking, result.tracking_format)
    rot = Slerp(log.times_s, Rotation.from_matrix(log.poses[:, :3, :3]))
    tq = np.concatenate([[result.reference_time_s], query_scanner_s]) - result.clock_offset_s
    P = np.zeros((tq.size, 4, 4))
    P[:, :3, :3] = rot(tq).as_matrix()
    P[:, :3, 3] = np.stack([np.interp(tq, log.times_s, log.poses[:, i, 3]) for i in range(3)], -1)
    P[:, 3, 3] = 1.0
    A_dev = P[1:] @ np.linalg.inv(P[0])
    X = read_cross_calibration(result.cross_calibration)
    return X @ A_dev @ np.linalg.inv(X)


def slice_matrix_np(read: np.ndarray, phase: np.ndarray, slc: np.ndarray, pos: np.ndarray) -> np.ndarray:
    M = np.stack([read, phase, slc], axis=1)
    S0 = np.eye(4)
    S0[:3, :3] = M.T
    S0[:3, 3] = -M.T @ pos
    return S0


# ----------------------------------------------------------------------------- files


def test_files_exist(sim: SimulationResult) -> None:
    for name in ("kspace.h5", "kspace_static.h5", "motion.csv", "xcal.txt", "truth.nii.gz",
                 "truth.json", "motion_truth.npz", "recon.yaml", "static.yaml",
                 "uncorrected.yaml"):
        assert (sim.outdir / name).is_file(), name
    assert all(p.is_file() for p in sim.paths.values())
    assert not list(sim.outdir.glob(".*"))  # no temporary files left behind
    assert "motion 'nod'" in sim.summary()


def test_ismrmrd_reads_back(sim: SimulationResult) -> None:
    raw = read_ismrmrd(sim.kspace)
    n0, n1, n2 = MATRIX
    assert raw.recon_matrix.tolist() == [n0, n1, n2]
    assert raw.encoded_matrix.tolist() == [2 * n0, n1, n2]
    np.testing.assert_allclose(raw.recon_fov_mm, [240.0, 240.0, 160.0])
    np.testing.assert_allclose(raw.encoded_fov_mm, [480.0, 240.0, 160.0])
    assert raw.oversampling == 2.0
    assert raw.n_samples == 2 * n0 and np.all(raw.center_sample == n0)
    assert (raw.center_e1, raw.center_e2) == (n1 // 2, n2 // 2)
    assert raw.n_readouts == n1 * n2 and raw.n_coils == N_COILS
    # e2 outer loop, e1 inner, linear
    np.testing.assert_array_equal(raw.e1, np.tile(np.arange(n1), n2))
    np.testing.assert_array_equal(raw.e2, np.repeat(np.arange(n2), n1))
    # times: float64 scanner seconds on the tick grid, one TR apart, starting at 36000 s
    assert raw.time_s.dtype == np.float64
    ticks = raw.time_s / 2.5e-3
    np.testing.assert_allclose(ticks, np.round(ticks), rtol=0, atol=1e-6)
    np.testing.assert_allclose(np.diff(raw.time_s), 0.01, atol=1e-9)
    assert raw.time_s[0] == 36000.0
    np.testing.assert_array_equal(raw.time_s, sim.readout_times_s)
    # noise readouts, header
    assert raw.noise is not None and raw.noise.shape[1] == N_COILS and raw.noise.shape[0] >= 100
    assert raw.counts_by_flag["noise"] > 0
    assert raw.patient_position == "HFS"
    assert raw.vendor == "mocorecon-sim" and raw.kspace_sign == "ismrmrd"
    assert raw.trajectory == "cartesian" and raw.is_3d


def test_noise_readouts_have_the_data_noise_level(sim: SimulationResult) -> None:
    raw = read_ismrmrd(sim.kspace_static)
    noise_std = np.sqrt(np.mean(np.abs(raw.noise) ** 2))
    assert 0.5 * sim.noise_sigma < noise_std < 1.5 * sim.noise_sigma
    assert sim.noise_sigma < 0.01 * np.abs(raw.kspace).max()  # "a little" noise
    cov = np.cov(raw.noise.T)
    assert np.all(np.abs(cov[np.arange(N_COILS - 1), np.arange(1, N_COILS)]) > 0.05 * noise_std**2)


def test_oblique_geometry(sim: SimulationResult) -> None:
    raw = read_ismrmrd(sim.kspace)
    M = np.stack([raw.read_dir[0], raw.phase_dir[0], raw.slice_dir[0]], axis=1)
    np.testing.assert_allclose(M.T @ M, np.eye(3), atol=1e-6)
    angle = math.degrees(Rotation.from_matrix(M).magnitude())
    assert 10.0 < angle < 30.0
    # rotated about two axes: no direction cosine is a patient axis
    assert np.sum(np.abs(M) > 1e-6) >= 7
    assert 10.0 < np.linalg.norm(raw.position[0]) < 100.0
    np.testing.assert_allclose(sim.logical_from_patient,
                               slice_matrix_np(raw.read_dir[0], raw.phase_dir[0],
                                               raw.slice_dir[0], raw.position[0]), atol=1e-5)


# ----------------------------------------------------------------------------- tracking


def test_tracking_log(sim: SimulationResult) -> None:
    log = read_tracking(sim.tracking, "csv")
    assert log.format == "csv" and len(log) > 100
    scanner = log.times_s + 12.5
    assert scanner[0] <= sim.readout_times_s[0] - 0.9
    assert scanner[-1] >= sim.readout_times_s[-1] + 0.9
    np.testing.assert_allclose(np.diff(log.times_s), 1 / 80, atol=1e-9)
    table = np.loadtxt(sim.tracking, delimiter=",", skiprows=1)
    flipped = np.mean(table[:, 4] < 0)
    assert 0.15 < flipped < 0.45  # q and -q: the same rotation, both occur
    np.testing.assert_allclose(np.linalg.norm(table[:, 4:8], axis=1), 1.0, atol=1e-12)


def test_cross_calibration_is_rigid_and_not_identity(sim: SimulationResult) -> None:
    X = read_cross_calibration(sim.cross_calibration)
    R = X[:3, :3]
    np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    assert 20.0 < math.degrees(Rotation.from_matrix(R).magnitude()) < 60.0
    assert 50.0 < np.linalg.norm(X[:3, 3]) < 200.0
    np.testing.assert_allclose(X, sim.patient_from_device)


def test_log_reproduces_the_ground_truth_motion(sim: SimulationResult) -> None:
    A = motion_from_log(sim, sim.readout_times_s)
    np.testing.assert_allclose(A, sim.motion_patient, rtol=0, atol=1e-6)
    # the analytic profile differs only by the 80 Hz sampling of the log
    np.testing.assert_allclose(A, sim.motion_patient_analytic, rtol=0, atol=1e-3)
    np.testing.assert_allclose(A[0], np.eye(4), atol=1e-9)  # t_ref = first readout
    # a real nod: 4 degrees about the patient LR axis by the end of the scan
    rotvec = Rotation.from_matrix(A[-1, :3, :3]).as_rotvec()
    assert math.degrees(np.linalg.norm(rotvec)) == pytest.approx(4.0, abs=1e-3)
    np.testing.assert_allclose(rotvec / np.linalg.norm(rotvec), [1.0, 0.0, 0.0], atol=1e-6)
    # logical frame: B = S0 A S0^-1
    S0 = sim.logical_from_patient
    np.testing.assert_allclose(sim.motion_logical, S0 @ A @ np.linalg.inv(S0), atol=1e-6)
    stored = np.load(sim.motion_file)
    np.testing.assert_array_equal(stored["motion_patient"], sim.motion_patient)
    np.testing.assert_array_equal(stored["readout_times_s"], sim.readout_times_s)


def test_xpace_log(tmp_path: Path) -> None:
    res = simulate(tmp_path, matrix=(16, 16, 8), n_coils=2, tracking_format="xpace",
                   motion="drift", seed=3)
    assert res.tracking.name == "motion.log"
    log = read_tracking(res.tracking, "auto")
    assert log.format == "xpace" and log.initial_pose is not None
    np.testing.assert_allclose(log.initial_pose, res.initial_marker_pose, atol=1e-12)
    # XPACE logs are in scanner coordinates: X is the HFS patient-position transform
    X = read_cross_calibration(res.cross_calibration)
    np.testing.assert_allclose(X, np.diag([1.0, -1.0, -1.0, 1.0]), atol=0)
    A = motion_from_log(res, res.readout_times_s)
    np.testing.assert_allclose(A, res.motion_patient, rtol=0, atol=1e-6)
    cfg = yaml.safe_load(res.config.read_text())
    assert cfg["tracking"] == "motion.log" and cfg["tracking_format"] == "xpace"
    assert cfg["cross_calibration"] == "xcal.txt"
    assert any(line.split()[10].startswith("-") for line in res.tracking.read_text().splitlines()
               if line[:1].isdigit())  # some q0 < 0


# ----------------------------------------------------------------------------- configs


def test_configs(sim: SimulationResult) -> None:
    cfg = yaml.safe_load(sim.config.read_text())
    assert cfg == {
        "kspace": "kspace.h5", "tracking": "motion.csv", "tracking_format": "csv",
        "cross_calibration": "xcal.txt", "clock_offset": 12.5, "tick": 0.0025,
        "output": "recon.nii.gz", "iterations": 15,
    }
    for key in ("kspace", "tracking", "cross_calibration"):
        assert (sim.config.parent / cfg[key]).is_file()
    static = yaml.safe_load(sim.static_config.read_text())
    assert static["kspace"] == "kspace_static.h5" and static["motion_correction"] is False
    assert static["output"] == "static.nii.gz"
    unc = yaml.safe_load(sim.uncorrected_config.read_text())
    assert unc["kspace"] == "kspace.h5" and unc["motion_correction"] is False
    assert unc["output"] == "uncorrected.nii.gz"


# ----------------------------------------------------------------------------- image truth


def test_static_fft_matches_truth(sim: SimulationResult) -> None:
    """Independent geometry and sign check: FFT of the motion-free data vs the NIfTI truth."""
    coil_images, raw = cartesian_fft_recon(sim.kspace_static)
    truth, aff = read_nifti(sim.truth)
    assert truth.shape == MATRIX
    image = combine(coil_images, sim)
    assert np.abs(image.imag).max() < 0.05 * np.abs(image.real).max()
    rec = image.real
    c = correlation(rec, truth)
    assert c > 0.9
    assert nrmse_after_scale(rec, truth) < 0.3
    # intensity: the data are divided by the voxel volume, so the scale is about 1
    assert np.dot(rec.ravel(), truth.ravel()) / np.dot(rec.ravel(), rec.ravel()) == pytest.approx(
        1.0, abs=0.15)
    rss = np.sqrt((np.abs(coil_images) ** 2).sum(0))
    assert correlation(rss, truth) > 0.9
    # a wrong Fourier sign mirrors every axis (u -> -u)
    assert correlation(rec, mirror(mirror(mirror(truth, 0), 1), 2)) < c - 0.04
    # orientation of each axis: the parts antisymmetric along it must agree (the phantom is
    # nearly symmetric along read, so a plain correlation would barely notice a read flip)
    for axis in range(3):
        odd_rec, odd_truth = rec - mirror(rec, axis), truth - mirror(truth, axis)
        assert correlation(odd_rec, odd_truth) > 0.5, axis
    # the NIfTI affine: DESIGN section 4, from the ISMRMRD geometry
    M = np.stack([raw.read_dir[0], raw.phase_dir[0], raw.slice_dir[0]], axis=1)
    dv = raw.recon_fov_mm / raw.recon_matrix
    expected = np.eye(4)
    expected[:3, :3] = M @ np.diag(dv)
    expected[:3, 3] = raw.position[0] - M @ (dv * (raw.recon_matrix // 2))
    np.testing.assert_allclose(aff, expected, atol=1e-4)


def test_siemens_vendor_stores_conjugated_samples(tmp_path: Path) -> None:
    plain = simulate(tmp_path / "plain", matrix=(12, 12, 6), n_coils=2, motion="none")
    siemens = simulate(tmp_path / "siemens", matrix=(12, 12, 6), n_coils=2, motion="none",
                       vendor="SIEMENS")
    a = read_ismrmrd(plain.kspace)
    b = read_ismrmrd(siemens.kspace)  # auto: conjugated on reading
    c = read_ismrmrd(siemens.kspace, kspace_sign="ismrmrd")  # as stored
    assert b.kspace_sign == "conjugate"
    np.testing.assert_allclose(b.kspace, a.kspace, rtol=0, atol=1e-4 * np.abs(a.kspace).max())
    np.testing.assert_allclose(c.kspace, np.conj(a.kspace), rtol=0, atol=1e-4 * np.abs(a.kspace).max())


# ----------------------------------------------------------------------------- paper scenario


def test_paper_geometry(paper: SimulationResult) -> None:
    raw = read_ismrmrd(paper.kspace)
    read, phase, slc = raw.read_dir[0], raw.phase_dir[0], raw.slice_dir[0]
    np.testing.assert_allclose(slc, [1.0, 0.0, 0.0], atol=1e-6)  # sagittal
    c, s = math.cos(math.radians(15)), math.sin(math.radians(15))
    # rotated 15 degrees about the slice axis: phase from A>>P, read from H>>F
    np.testing.assert_allclose(phase, [0.0, c, -s], atol=1e-6)
    np.testing.assert_allclose(read, [0.0, s, c], atol=1e-6)
    np.testing.assert_allclose(np.cross(read, phase), -slc, atol=1e-6)  # Siemens: left-handed
    np.testing.assert_allclose(raw.position[0], [19.3, 21.0, 10.0], atol=1e-4)
    S0 = slice_matrix_from_siemens((1.0, 0.0, 0.0), math.radians(15.0), (19.3, 21.0, 10.0)).numpy()
    np.testing.assert_allclose(paper.logical_from_patient, S0, atol=1e-12)
    assert np.diff(raw.time_s)[0] == pytest.approx(0.01)


def test_paper_motion(paper: SimulationResult) -> None:
    axis = np.array([1.0, 1.0, 0.0]) / math.sqrt(2.0)
    A = paper.motion_patient
    rotvec = Rotation.from_matrix(A[:, :3, :3]).as_rotvec()
    np.testing.assert_allclose(np.degrees(np.linalg.norm(rotvec, axis=1)), 60.0, atol=1e-6)
    np.testing.assert_allclose(rotvec / np.linalg.norm(rotvec, axis=1, keepdims=True),
                               np.broadcast_to(axis, rotvec.shape), atol=1e-9)
    np.testing.assert_allclose(A[:, :3, 3], 10.0, atol=1e-6)
    np.testing.assert_allclose(motion_from_log(paper, paper.readout_times_s), A, atol=1e-6)
    # reference pose: position 1, inside the log and before the move
    cfg = yaml.safe_load(paper.config.read_text())
    t_ref = cfg["reference_time"]
    assert t_ref == paper.reference_time_s
    log = read_tracking(paper.tracking)
    assert log.times_s[0] + paper.clock_offset_s < t_ref < paper.readout_times_s[0] - 2.0
    before = motion_from_log(paper, np.array([t_ref - 0.5, t_ref + 0.5]))
    np.testing.assert_allclose(before, np.broadcast_to(np.eye(4), before.shape), atol=1e-9)


def test_paper_images(paper: SimulationResult) -> None:
    """The whole scan sees position 2; the truth is position 1."""
    truth, _ = read_nifti(paper.truth)
    shape, dv = tuple(int(n) for n in paper.recon_matrix), tuple(paper.voxel_size_mm)
    moved = rasterize(paper.phantom, shape, dv, supersample=2, motion=paper.motion_logical[0]).numpy()
    static = combine(cartesian_fft_recon(paper.kspace_static)[0], paper).real
    moving = combine(cartesian_fft_recon(paper.kspace)[0], paper).real
    assert correlation(static, truth) > 0.9
    assert correlation(moving, moved) > 0.9
    assert correlation(moving, truth) < 0.8
    inverse = rasterize(paper.phantom, shape, dv, supersample=2,
                        motion=np.linalg.inv(paper.motion_logical[0])).numpy()
    assert correlation(moving, inverse) < 0.8  # the motion is not applied backwards


# ----------------------------------------------------------------------------- profiles


@pytest.mark.parametrize("profile", MOTION_PROFILES)
def test_motion_profiles(profile: str) -> None:
    t = np.linspace(95.0, 111.0, 1601)
    A = patient_motion_profile(profile, t, scan_start_s=100.0, scan_end_s=110.0,
                               fov_centre_mm=(10.0, -20.0, 30.0), max_rotation_deg=5.0,
                               max_translation_mm=3.0, seed=1)
    assert A.shape == (t.size, 4, 4)
    R = A[:, :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    angles = np.degrees(Rotation.from_matrix(R).magnitude())
    if profile == "none":
        np.testing.assert_allclose(A, np.broadcast_to(np.eye(4), A.shape))
        return
    if profile == "two_positions":
        np.testing.assert_allclose(A[t <= 97.0], np.broadcast_to(np.eye(4), A[t <= 97.0].shape))
        np.testing.assert_allclose(angles[t >= 99.0], 5.0, atol=1e-9)
        np.testing.assert_allclose(A[t >= 99.0, :3, 3], 3.0, atol=1e-9)
        return
    np.testing.assert_allclose(A[t <= 100.0], np.broadcast_to(np.eye(4), A[t <= 100.0].shape),
                               atol=1e-12)
    assert angles.max() == pytest.approx(5.0, rel=1e-3)


def test_bad_arguments(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="scenario"):
        simulate(tmp_path, scenario="nope")
    with pytest.raises(ConfigError, match="motion profile"):
        simulate(tmp_path, motion="wobble")
    with pytest.raises(ConfigError, match="tracking_format"):
        simulate(tmp_path, tracking_format="matrices")
    with pytest.raises(ConfigError, match="matrix"):
        simulate(tmp_path, matrix=(16, 16))
