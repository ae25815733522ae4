"""End-to-end pipeline checks on analytic data: Siemens sign, 2D multi-slice stacks, the API."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from mocorecon import load_config, reconstruct
from mocorecon import phantom as ph
from mocorecon.errors import InputError
from mocorecon.io.ismrmrd import read_ismrmrd, write_ismrmrd
from mocorecon.io.rawdata import RawData
from mocorecon.io.tracking import write_tracking_csv
from mocorecon.metrics import nrmse
from mocorecon.pipeline.config import config_from_dict
from mocorecon.sim.simulate import simulate


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory):
    out = tmp_path_factory.mktemp("sim3d")
    return simulate(out, matrix=(16, 16, 10), n_coils=4, seed=7, max_rotation_deg=6.0, max_translation_mm=5.0)


def test_api_has_no_side_effects_and_matches_truth(sim, tmp_path: Path) -> None:
    before = sorted(p.name for p in Path(sim.outdir).iterdir())
    cfg = load_config(sim.config, {"iterations": 12})
    res = reconstruct(cfg)
    assert res.outputs == [] and sorted(p.name for p in Path(sim.outdir).iterdir()) == before
    assert res.image.shape == tuple(sim.recon_matrix)
    truth = nib.load(sim.truth)
    np.testing.assert_allclose(res.affine, truth.affine, atol=1e-4)
    np.testing.assert_allclose(res.affine_lps, sim.affine_lps, atol=1e-6)
    static = reconstruct(load_config(sim.static_config, {"iterations": 12}))
    unc = reconstruct(load_config(sim.config, {"iterations": 12, "motion_correction": False}))
    t = np.asarray(truth.dataobj)
    assert nrmse(res.image, t) < nrmse(static.image, t) + 0.02
    assert nrmse(unc.image, t) > nrmse(res.image, t) + 0.03
    assert res.stats["motion"]["max_rotation_deg"] == pytest.approx(6.0, abs=0.3)


def _as_siemens(src: Path, dst: Path) -> None:
    """The same acquisition as a Siemens converter would store it: conjugated k-space."""
    raw = read_ismrmrd(str(src), kspace_sign="ismrmrd")
    write_ismrmrd(dst, dataclasses.replace(raw, vendor="SIEMENS", kspace_sign="conjugate"))


def _mirror(x: np.ndarray) -> np.ndarray:
    """u -> -u on the fftshift grid: index i -> (N - i) mod N on every axis."""
    for ax in range(x.ndim):
        x = np.roll(np.flip(x, ax), 1, axis=ax)
    return x


def test_siemens_sign_auto_conjugates_and_wrong_sign_mirrors(sim, tmp_path: Path) -> None:
    _as_siemens(Path(sim.kspace_static), tmp_path / "siemens_static.h5")
    _as_siemens(Path(sim.kspace), tmp_path / "siemens.h5")
    base = dict(iterations=12, tracking=str(sim.tracking), tracking_format="csv",
                cross_calibration=str(sim.cross_calibration), clock_offset=sim.clock_offset_s)
    ref = reconstruct(config_from_dict({"kspace": str(sim.kspace_static), "iterations": 12}))
    auto = reconstruct(config_from_dict({"kspace": str(tmp_path / "siemens_static.h5"), "iterations": 12}))
    assert auto.stats["kspace_sign"] == "conjugate"
    assert nrmse(auto.image, ref.image) < 1e-3
    wrong = reconstruct(config_from_dict({"kspace": str(tmp_path / "siemens_static.h5"), "iterations": 12,
                                          "kspace_sign": "ismrmrd"}))
    assert nrmse(wrong.image, ref.image) > 0.3  # mirrored on every axis ...
    assert nrmse(_mirror(wrong.image.abs().numpy()), ref.image) < 0.05  # ... and only that
    # with motion: auto corrects as well as the ISMRMRD-convention file does; the wrong sign
    # turns every rotation into its mirror image and the correction fails
    good = reconstruct(config_from_dict({"kspace": str(tmp_path / "siemens.h5"), **base}))
    bad = reconstruct(config_from_dict({"kspace": str(tmp_path / "siemens.h5"), "kspace_sign": "ismrmrd", **base}))
    obj = ref.image.abs() > 0.01 * ref.image.abs().max()  # the object (background ringing aside)
    assert nrmse(good.image, ref.image, obj) < 0.1
    assert nrmse(_mirror(bad.image.abs().numpy()), ref.image, obj) > 2 * nrmse(good.image, ref.image, obj)


def test_xpace_log_and_reference_time(tmp_path: Path) -> None:
    s = simulate(tmp_path / "x", matrix=(12, 12, 8), n_coils=2, seed=1, tracking_format="xpace")
    cfg = load_config(s.config, {"iterations": 5})
    assert cfg.tracking_format == "xpace"
    res = reconstruct(cfg)
    assert res.stats["motion"]["log_format"] == "xpace"
    later = reconstruct(load_config(s.config, {"iterations": 5, "reference_time": float(s.readout_times_s[-1])}))
    assert later.stats["motion"]["reference_time_s"] == pytest.approx(float(s.readout_times_s[-1]))


def test_zero_time_stamps_refuse_motion_correction(sim, tmp_path: Path) -> None:
    raw = read_ismrmrd(str(sim.kspace))
    write_ismrmrd(tmp_path / "nots.h5", dataclasses.replace(raw, time_s=np.zeros_like(raw.time_s)))
    cfg = config_from_dict({"kspace": str(tmp_path / "nots.h5"), "tracking": str(sim.tracking),
                            "cross_calibration": str(sim.cross_calibration), "iterations": 2})
    with pytest.warns(UserWarning, match="acquisition_time_stamp"), pytest.raises(InputError, match="no time stamps"):
        reconstruct(cfg)
    with pytest.warns(UserWarning, match="acquisition_time_stamp"):
        out = reconstruct(dataclasses.replace(cfg, motion_correction=False))
    assert out.image.shape == tuple(sim.recon_matrix)


# ----------------------------------------------------------------------- 2D multi-slice
def _stack_2d(tmp_path: Path, *, n_slices: int = 3, N: int = 32, fov: float = 192.0, gap: float = 6.0,
              max_deg: float = 8.0, max_mm: float = 6.0, order: list[int] | None = None) -> dict:
    """An oblique 2D multi-slice ISMRMRD file with in-plane motion and its csv log (X = I)."""
    M = Rotation.from_euler("xyz", [12, -8, 20], degrees=True).as_matrix()
    read, phase, slc = M[:, 0], M[:, 1], M[:, 2]
    p0 = np.array([5.0, -12.0, 30.0])
    thickness = 4.0
    order = order or list(range(n_slices))
    positions = np.stack([p0 + k * gap * slc for k in range(n_slices)])
    coils = ph.CoilBasis.birdcage_like(4, (fov, fov), 2, seed=2)
    objs = ph.shepp_logan_2d((fov, fov))
    dv = fov / N
    n_samp = 2 * N  # readout oversampling 2
    tr, t0 = 0.02, 5000.0
    lines = np.arange(N)
    R = N * n_slices
    times = t0 + tr * np.arange(R)
    # motion: rotation about the stack axis (through p0 along slice_dir) + in-plane shift
    ang = np.deg2rad(max_deg) * np.sin(np.linspace(0, np.pi, R)) ** 2
    shift = max_mm * np.sin(np.linspace(0, 2 * np.pi, R))[:, None] * (0.6 * read + 0.8 * phase)
    rot = Rotation.from_rotvec(ang[:, None] * slc)
    Rm = rot.as_matrix()
    A = np.tile(np.eye(4), (R, 1, 1))
    A[:, :3, :3] = Rm
    A[:, :3, 3] = p0 - np.einsum("rij,j->ri", Rm, p0) + shift
    # A above is indexed by acquisition slot (A[0] = I at the first acquired readout);
    # readout r of the natural (slice-major) order is acquired in slot pos[r]
    e1 = np.tile(lines, n_slices)
    sl = np.repeat(np.arange(n_slices), N)
    acq_order = np.concatenate([np.nonzero(sl == i)[0] for i in order])
    pos = np.argsort(acq_order)
    A_acq, A = A, A[pos]
    kspace = np.zeros((R, 4, n_samp), np.complex64)
    static = np.zeros_like(kspace)
    k_ro = 2 * np.pi * (np.arange(n_samp) - n_samp // 2) / (2 * fov)
    for r in range(R):
        i = sl[r]
        S0 = np.eye(4)
        S0[:3, :3] = M.T
        S0[:3, 3] = -M.T @ positions[i]
        B = S0 @ A[r] @ np.linalg.inv(S0)
        B2 = np.eye(3)
        B2[:2, :2], B2[:2, 2] = B[:2, :2], B[:2, 3]
        assert abs(B[2, 3]) < 1e-9 and abs(B[2, 2] - 1) < 1e-12  # purely in-plane
        k = np.stack([k_ro, np.full(n_samp, 2 * np.pi * (e1[r] - N // 2) / fov)], -1)
        kt = torch.from_numpy(k)
        kspace[r] = ph.kspace_with_coils(kt, objs, coils, motion=torch.from_numpy(B2),
                                         coils_fixed_to="scanner").numpy() / dv**2
        static[r] = ph.kspace_with_coils(kt, objs, coils).numpy() / dv**2

    def raw(data: np.ndarray) -> RawData:
        return RawData(kspace=data[acq_order], e1=e1[acq_order], e2=np.zeros(R, np.int64), slice=sl[acq_order],
                       time_s=times, center_sample=np.full(R, n_samp // 2), read_dir=np.tile(read, (R, 1)),
                       phase_dir=np.tile(phase, (R, 1)), slice_dir=np.tile(slc, (R, 1)),
                       position=positions[sl[acq_order]], encoded_matrix=np.array([n_samp, N, 1]),
                       encoded_fov_mm=np.array([2 * fov, fov, thickness]), recon_matrix=np.array([N, N, 1]),
                       recon_fov_mm=np.array([fov, fov, thickness]), center_e1=N // 2, center_e2=0,
                       patient_position="HFS", slice_limits=(0, n_slices - 1))

    A_t = A_acq  # motion at the acquisition times
    write_ismrmrd(tmp_path / "ms.h5", raw(kspace))
    write_ismrmrd(tmp_path / "ms_static.h5", raw(static))
    # A in patient frame, X = I: P(t) = A(t) with P(t_ref) = I. Log 100 Hz around the scan.
    t_log = np.arange(times[0] - 0.5, times[-1] + 0.5, 0.01)
    idx = np.clip(np.searchsorted(times, t_log), 0, R - 1)
    q = Rotation.from_matrix(A_t[idx, :3, :3]).as_quat(scalar_first=True)
    # piecewise-constant motion between readouts is fine for a 100 Hz log of a 50 Hz scan
    write_tracking_csv(tmp_path / "ms.csv", t_log, q, A_t[idx, :3, 3])
    truth = ph.rasterize(objs, (N, N), (dv, dv))
    return dict(positions=positions, M=M, dv=dv, N=N, gap=gap, truth=truth)


def test_2d_multislice_stack_inplane_correction_and_affine(tmp_path: Path) -> None:
    st = _stack_2d(tmp_path, order=[2, 0, 1])
    base = {"iterations": 20, "lambda": 1e-4}
    ref = reconstruct(config_from_dict({"kspace": str(tmp_path / "ms_static.h5"), **base}))
    cor = reconstruct(config_from_dict({"kspace": str(tmp_path / "ms.h5"), "tracking": str(tmp_path / "ms.csv"),
                                        "cross_calibration": "identity", "out_of_range": "clamp", **base}))
    unc = reconstruct(config_from_dict({"kspace": str(tmp_path / "ms.h5"), **base}))
    assert ref.image.shape == (st["N"], st["N"], 3)
    for z in range(3):
        e_c = nrmse(cor.image[..., z], ref.image[..., z])
        e_u = nrmse(unc.image[..., z], ref.image[..., z])
        assert e_c < 0.12 and e_u > 2 * e_c, (z, e_c, e_u)
        assert nrmse(ref.image[..., z], st["truth"]) < 0.25
    # affine: slices ordered along slice_dir, third column = slice spacing, centres right
    aff = cor.affine_lps
    np.testing.assert_allclose(aff[:3, 2], st["gap"] * st["M"][:, 2], atol=1e-6)
    N = st["N"]
    for z in range(3):
        centre = aff @ np.array([N // 2, N // 2, z, 1.0])
        np.testing.assert_allclose(centre[:3], st["positions"][z], atol=1e-6)
    assert cor.stats["motion"]["max_through_plane_translation_mm"] < 1e-4


def test_repetitions_become_4th_axis(sim, tmp_path: Path) -> None:
    raw = read_ismrmrd(str(sim.kspace_static))
    n = raw.n_readouts
    two = dataclasses.replace(
        raw, kspace=np.concatenate([raw.kspace, 0.5 * raw.kspace]), e1=np.tile(raw.e1, 2), e2=np.tile(raw.e2, 2),
        slice=np.tile(raw.slice, 2), time_s=np.concatenate([raw.time_s, raw.time_s + 100.0]),
        center_sample=np.tile(raw.center_sample, 2), read_dir=np.tile(raw.read_dir, (2, 1)),
        phase_dir=np.tile(raw.phase_dir, (2, 1)), slice_dir=np.tile(raw.slice_dir, (2, 1)),
        position=np.tile(raw.position, (2, 1)), repetition=np.repeat([0, 1], n), average=None, contrast=None,
        segment=None, phase=None, set=None, flags=None, acquisition_index=None)
    write_ismrmrd(tmp_path / "reps.h5", two)
    out = tmp_path / "reps.nii.gz"
    res = reconstruct(config_from_dict({"kspace": str(tmp_path / "reps.h5"), "iterations": 8, "output": str(out)}),
                      write=True)
    assert res.image.shape == (*sim.recon_matrix, 2)
    assert nib.load(out).shape == (*sim.recon_matrix, 2)
    a, b = res.image[..., 0].abs(), res.image[..., 1].abs()
    assert float((b - 0.5 * a).norm() / (0.5 * a).norm()) < 1e-3


def test_calibration_lines_feed_coil_maps(sim, tmp_path: Path) -> None:
    """R=2 undersampled imaging lines plus fully sampled calibration-only centre lines: the maps
    come from the calibration lines, which the undersampled data alone cannot give."""
    raw = read_ismrmrd(str(sim.kspace_static))
    c1 = raw.center_e1
    keep = raw.e1 % 2 == 0
    cal = np.abs(raw.e1 - c1) < 4
    under = dataclasses.replace(
        raw, kspace=raw.kspace[keep], e1=raw.e1[keep], e2=raw.e2[keep], slice=raw.slice[keep],
        time_s=raw.time_s[keep], center_sample=raw.center_sample[keep], read_dir=raw.read_dir[keep],
        phase_dir=raw.phase_dir[keep], slice_dir=raw.slice_dir[keep], position=raw.position[keep],
        average=None, repetition=None, contrast=None, segment=None, phase=None, set=None, flags=None,
        acquisition_index=None)
    with_cal = dataclasses.replace(under, calib_kspace=raw.kspace[cal], calib_e1=raw.e1[cal],
                                   calib_e2=raw.e2[cal], calib_slice=raw.slice[cal])
    write_ismrmrd(tmp_path / "under.h5", under)
    write_ismrmrd(tmp_path / "under_cal.h5", with_cal)
    ref = reconstruct(config_from_dict({"kspace": str(sim.kspace_static), "iterations": 15}))
    kw = {"iterations": 15, "calibration_size": 8}
    a = reconstruct(config_from_dict({"kspace": str(tmp_path / "under.h5"), **kw}))
    b = reconstruct(config_from_dict({"kspace": str(tmp_path / "under_cal.h5"), **kw}))
    assert read_ismrmrd(str(tmp_path / "under_cal.h5")).calib_kspace.shape[0] == int(cal.sum())
    e_a, e_b = nrmse(a.image, ref.image), nrmse(b.image, ref.image)
    assert e_b < 0.8 * e_a, (e_a, e_b)
