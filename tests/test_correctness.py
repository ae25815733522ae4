"""Correct on data the engine did not shape: scale, whitening, ESPIRiT, coil model, lambda,
affine amplitude, the Siemens complex phase, and the independent data in ../shared/data/outside.

Truths are independent of the engine: the simulator's own numpy physics, closed-form phantom
k-space, the ISMRMRD project's own generator, and files written by others.
"""

from __future__ import annotations

import dataclasses
import math
import shutil
import subprocess
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
from conftest import SHARED_DATA
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.ndimage import binary_dilation

from mocorecon.coils import dominant_state, espirit_maps, motion_states
from mocorecon.io.ismrmrd import read_ismrmrd, write_ismrmrd
from mocorecon.pipeline.run import reconstruct
from mocorecon.pipeline.validate import nrmse, support_centroid_mm
from mocorecon.reconstruction import ReconOptions, reconstruct_samples
from mocorecon.sim import phantom as ph
from mocorecon.sim.simulate import simulate

OUTSIDE = SHARED_DATA / "outside"
GENERATOR = shutil.which("ismrmrd_generate_cartesian_shepp_logan")

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")

_MOD = {"motion": "moderate", "max_rotation_deg": 6.0, "max_translation_mm": 5.0}


def _cfg(sim, **kw):
    d = sim.outdir
    return {"kspace": str(d / "kspace.h5"), "tracking": str(sim.tracking),
            "cross_calibration": str(sim.cross_calibration),
            "clock_offset": sim.clock_offset_s, "iterations": 20, **kw}


# ----------------------------------------------------------------------------- scale


@pytest.fixture(scope="module")
def small_sim(tmp_path_factory) -> object:
    d = tmp_path_factory.mktemp("scale")
    return simulate(d, matrix=(16, 16, 12), fov_mm=(200.0, 200.0, 150.0), n_coils=4, **_MOD)


def _scaled_copy(src: Path, dst: Path, scale: float, noise: bool) -> Path:
    raw = read_ismrmrd(str(src))
    raw.kspace = (raw.kspace.astype(np.complex128) * scale).astype(np.complex64)
    raw.noise = (raw.noise.astype(np.complex128) * scale).astype(np.complex64) if noise else None
    raw.kspace_sign = "ismrmrd"
    return write_ismrmrd(dst, raw)


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(exponent=st.integers(min_value=-8, max_value=8), noise=st.booleans(), motion=st.booleans())
def test_image_is_linear_in_the_data_at_any_scale(small_sim, tmp_path_factory, exponent, noise, motion) -> None:
    """1e-8 .. 1e8: the same image up to the factor (no factor with noise readouts: whitening
    puts the data in SNR units); relative difference < 1e-4; never a non-finite voxel."""
    d = tmp_path_factory.mktemp("s")
    scale = 10.0**exponent
    base = _scaled_copy(small_sim.kspace, d / "base.h5", 1.0, noise)
    scaled = _scaled_copy(small_sim.kspace, d / "scaled.h5", scale, noise)
    common = _cfg(small_sim, motion_correction=motion)
    a = reconstruct({**common, "kspace": str(base)}).image
    b = reconstruct({**common, "kspace": str(scaled)}).image
    assert torch.isfinite(torch.view_as_real(b)).all()
    factor = 1.0 if noise else scale
    rel = float((b.to(torch.complex128) / factor - a).abs().norm() / a.abs().norm())
    assert rel < 1e-4


def test_cg_is_scale_safe() -> None:
    from mocorecon.solvers.cg import cg

    A = torch.diag(torch.linspace(1.0, 4.0, 50, dtype=torch.float32)).to(torch.complex64)
    b = torch.ones(50, dtype=torch.complex64)
    ref = cg(lambda v: A @ v, b, max_iterations=60, tolerance=1e-6).x
    for s in (1e-30, 1e30):
        res = cg(lambda v: A @ v, b * s, max_iterations=60, tolerance=1e-6)
        assert res.iterations > 0
        assert torch.allclose(res.x / s, ref, rtol=1e-4, atol=1e-6)


# ----------------------------------------------------------------------------- whitening


def test_dwell_time_scales_the_noise_covariance(tmp_path) -> None:
    """Noise read at twice the dwell time has half the variance per sample; the whitened data
    (SNR units) must not depend on the noise bandwidth."""
    a = simulate(tmp_path / "a", matrix=(16, 16, 8), fov_mm=(200.0, 200.0, 100.0), n_coils=4, motion="none", seed=3)
    b = simulate(tmp_path / "b", matrix=(16, 16, 8), fov_mm=(200.0, 200.0, 100.0), n_coils=4, motion="none", seed=3,
                 noise_dwell_ratio=4.0)
    ra, rb = read_ismrmrd(str(a.kspace_static)), read_ismrmrd(str(b.kspace_static))
    assert rb.noise_sample_time_us == pytest.approx(4 * ra.noise_sample_time_us)
    ia = reconstruct({"kspace": str(a.kspace_static)}).image
    ib = reconstruct({"kspace": str(b.kspace_static)}).image
    # same image up to the (noise-estimate) scale; without the dwell correction it is 2x off
    ratio = float(ib.abs().sum() / ia.abs().sum())
    assert ratio == pytest.approx(1.0, rel=0.15)


def test_whitened_sense_beats_unwhitened_on_correlated_noise(tmp_path) -> None:
    sim = simulate(tmp_path, matrix=(32, 32, 16), fov_mm=(220.0, 220.0, 110.0), motion="none", acceleration=2,
                   acs_lines=12, noise_level=0.03, noise_correlation=0.8, noise_gain_spread=0.6, seed=5)
    import nibabel as nib

    truth = np.asarray(nib.load(str(sim.truth)).dataobj)
    w = reconstruct({"kspace": str(sim.kspace_static)}).image.numpy()
    u = reconstruct({"kspace": str(sim.kspace_static), "prewhiten": False}).image.numpy()
    assert nrmse(w, truth) < nrmse(u, truth) - 0.005


# ----------------------------------------------------------------------------- ESPIRiT


def _centred_fft(x: np.ndarray, axes: tuple[int, ...]) -> np.ndarray:
    return np.fft.fftshift(np.fft.fftn(np.fft.ifftshift(x, axes=axes), axes=axes), axes=axes)


@pytest.mark.parametrize("ndim", [2, 3])
def test_espirit_recovers_smooth_maps(ndim: int) -> None:
    """Maps of a known object and coils: the estimate matches the true normalised maps up to a
    common phase inside the object, the eigenvalue is ~1 there and below the crop outside."""
    N = (48, 48) if ndim == 2 else (32, 32, 24)
    fov = (220.0,) * ndim
    dv = [f / n for f, n in zip(fov, N)]
    objs = ph.shepp_logan_2d(fov) if ndim == 2 else ph.shepp_logan_3d(fov)
    coils = ph.CoilBasis.birdcage_like(6, fov, ndim, seed=2)
    img = ph.rasterize(objs, N, dv, supersample=2).numpy()
    maps = coils.evaluate(N, dv).numpy()
    ks = _centred_fft(maps * img, axes=tuple(range(1, ndim + 1)))
    cal = 20 if ndim == 2 else 16
    sl = tuple(slice(n // 2 - cal // 2, n // 2 - cal // 2 + cal) for n in N)
    for scale in (1e-20, 1.0, 1e20):
        res = espirit_maps(torch.from_numpy(ks[(slice(None), *sl)] * scale), N)
        est = res.maps.numpy()
        inside = img > 0.2
        truth_n = maps / np.sqrt((np.abs(maps) ** 2).sum(0))
        agree = np.abs((np.conj(est) * truth_n).sum(0))
        assert agree[inside].mean() > 0.995
        assert res.eigenvalue.numpy()[inside].mean() > 0.95
        far = ~binary_dilation(img > 0, iterations=4)  # background, away from the object's edge
        assert (res.eigenvalue.numpy()[far] < 0.8).mean() > 0.9


def test_espirit_in_windows_of_one_pose_after_a_sudden_move() -> None:
    """Calibration data acquired across a sudden move (10 deg / 6 mm at the middle partition;
    closed-form k-space of the simulator's phantom and scanner-fixed coils): ESPIRiT in the
    windows whose samples share one pose recovers the maps, and far better than Walsh on the
    motion-blurred data (the recon's choice before)."""
    from scipy.spatial.transform import Rotation

    from mocorecon.coils import estimate_coil_maps
    from mocorecon.coils.espirit import consistent_windows
    from mocorecon.motion.states import pose_features

    N, fov = (24, 24, 24), (220.0,) * 3
    dv = np.array(fov) / np.array(N)
    objs = ph.shepp_logan_3d(fov)
    coils = ph.CoilBasis.birdcage_like(6, fov, 3, seed=1, order=1)
    grids = np.meshgrid(*[np.arange(n) - n // 2 for n in N], indexing="ij")
    m = np.stack([g.reshape(-1) for g in grids], 1)  # (K, 3) k indices; readout = (e1, e2) line
    k = 2 * np.pi * m / np.array(fov)  # rad/mm
    B = np.eye(4)
    B[:3, :3] = Rotation.from_rotvec(np.radians(10.0) * np.array([0.6, 0.3, 0.74]) / np.linalg.norm([0.6, 0.3, 0.74])
                                     ).as_matrix()
    B[:3, 3] = [4.0, -3.0, 3.0]
    moved = m[:, 2] >= 0  # the second half of the partitions after the move
    motion = np.where(moved[:, None, None], B, np.eye(4))
    y = ph.kspace_with_coils(torch.from_numpy(k), objs, coils, motion=torch.from_numpy(motion),
                             coils_fixed_to="scanner").to(torch.complex64)
    omega = torch.from_numpy((m * 2 * np.pi / np.array(N)).T.copy())  # rad/voxel
    feats = pose_features(torch.from_numpy(motion), 60.0)
    est = estimate_coil_maps(y, omega, N, method="espirit", calibration_size=24, pose_features=feats,
                             pose_tolerance_mm=0.1 * float(dv.min()))
    assert "calibration_windows" in est.info
    blurred = estimate_coil_maps(y, omega, N, method="walsh", calibration_size=24)
    img = ph.rasterize(objs, N, list(dv), supersample=1).numpy()
    truth = coils.evaluate(N, list(dv)).numpy()
    truth = truth / np.sqrt((np.abs(truth) ** 2).sum(0))
    inside = img > 0.2
    err = {}
    for name, e in (("windows", est.maps.numpy()), ("walsh", blurred.maps.numpy())):
        agree = np.abs((np.conj(e) * truth).sum(0)) / np.sqrt((np.abs(e) ** 2).sum(0)).clip(1e-12)
        err[name] = float((1 - agree[inside] ** 2).mean())
    assert err["windows"] < 1e-3, err  # measured: 1.6e-4, Walsh 1.7e-3
    assert err["windows"] < 0.25 * err["walsh"], err
    # the windows straddling the move (partitions 7 and 8 of this block) are the ones left out
    f = feats.reshape(*N, -1)[4:20, 4:20, 4:20].float()
    win = consistent_windows(f, 6, 0.1)
    assert not win[:, :, 3:8].any() and win[:, :, :3].all() and win[:, :, 8:].all()


def test_recon_after_sudden_moves_calibrates_in_windows_of_one_pose(tmp_path: Path) -> None:
    """End to end (the simulator's file, three sudden moves, 32 partitions): the recon's maps
    come from ESPIRiT in the windows of one pose, and the sidecar says so."""
    import json

    import yaml

    from mocorecon.sim.simulate import simulate

    sim = simulate(tmp_path / "d", matrix=(24, 24, 32), fov_mm=(220.0, 220.0, 220.0), n_coils=4,
                   motion="sudden", max_rotation_deg=12.0, max_translation_mm=8.0)
    cfg = yaml.safe_load(Path(sim.config).read_text())
    for key in ("kspace", "tracking", "cross_calibration"):
        cfg[key] = str(Path(sim.config).parent / cfg[key])
    reconstruct({**cfg, "iterations": 3, "output": str(tmp_path / "r.nii.gz")}, write=True)
    maps = json.loads((tmp_path / "r.json").read_text())["solver"][0]["coil_maps"]
    assert maps["method"] == "espirit" and maps["calibration_readouts"] == "all, in windows of one pose", maps
    n, total = (int(v) for v in maps["calibration_windows"].split()[:3:2])
    assert 0 < n < total


@pytest.fixture(scope="module")
def generator_files(tmp_path_factory) -> dict[str, Path]:
    if GENERATOR is None:
        pytest.skip("ismrmrd_generate_cartesian_shepp_logan not installed (Debian package ismrmrd-tools)")
    d = tmp_path_factory.mktemp("gen")
    out = {}
    for name, args in (("r2", ["-a", "2", "-w", "24", "-C"]), ("full", [])):
        f = d / f"{name}.h5"
        subprocess.run([GENERATOR, "-m", "128", "-c", "8", *args, "-o", str(f)], check=True, capture_output=True)
        out[name] = f
    return out


def _phantom(path: Path) -> np.ndarray:
    with h5py.File(path, "r") as f:
        p = f["dataset/phantom"][0]
    return np.abs(p["real"] + 1j * p["imag"]).T  # (x=read, y=phase)


def test_espirit_on_ismrmrds_own_generator(generator_files) -> None:
    """R=2 with 24 calibration lines: <= 0.15 per repetition against the file's own phantom
    (BART ecalib + pics: 0.13). Fully sampled: 0.082, which equals the recon with the
    generator's own maps normalised to sum |C|^2 = 1 (the noise-free value is the 0.057 floor
    of that normalisation)."""
    truth = _phantom(generator_files["r2"])
    img = reconstruct({"kspace": str(generator_files["r2"])}).image.numpy()
    assert img.ndim == 4 and img.shape[-1] == 2
    for rep in range(2):
        assert nrmse(img[:, :, 0, rep], truth) <= 0.15
    full = reconstruct({"kspace": str(generator_files["full"])}).image.numpy()
    assert nrmse(full[:, :, 0], _phantom(generator_files["full"])) <= 0.085


# ----------------------------------------------------------------------------- coil model


def test_dominant_pose_is_a_pose_the_readouts_have() -> None:
    """A 50/50 split between the identity and (8 deg, 3, -2 mm): the per-feature median
    would be (0 deg, 0, -2 mm); the dominant state must be one of the two poses."""
    from scipy.spatial.transform import Rotation

    B = torch.eye(4, dtype=torch.float64).repeat(100, 1, 1)
    B[50:, :3, :3] = torch.from_numpy(Rotation.from_euler("x", 8, degrees=True).as_matrix())
    B[50:, :3, 3] = torch.tensor([3.0, 0.0, -2.0], dtype=torch.float64)
    B[:50, :3, 3] = torch.tensor([0.0, 0.0, -2.0], dtype=torch.float64) * 0  # identity
    _, pose = dominant_state(B)
    assert any(torch.allclose(pose, B[i]) for i in (0, 99))
    st_ = motion_states(B, max_states=2)
    for s, r in enumerate(st_.representative.tolist()):
        assert torch.allclose(st_.motion[s], B[r])


def test_auto_coil_mode_never_loses_to_static(tmp_path) -> None:
    sim = simulate(tmp_path, matrix=(24, 24, 20), fov_mm=(220.0, 220.0, 183.0), n_coils=6, **_MOD)
    mf = reconstruct({"kspace": str(sim.kspace_static), "motion_correction": False}).image.numpy()
    err = {m: nrmse(reconstruct(_cfg(sim, coil_mode=m)).image.numpy(), mf) for m in ("auto", "static")}
    assert err["auto"] <= err["static"] + 0.002
    assert err["auto"] < 0.06


def test_missing_cross_calibration_is_a_usage_error(tmp_path) -> None:
    from mocorecon.errors import ConfigError

    sim = simulate(tmp_path, matrix=(16, 16, 8), fov_mm=(200.0, 200.0, 100.0), n_coils=2, **_MOD)
    cfg = _cfg(sim)
    del cfg["cross_calibration"]
    with pytest.raises(ConfigError, match="cross_calibration"):
        reconstruct(cfg)


# ----------------------------------------------------------------------------- lambda, affine


def _cartesian_case(N=(24, 24), fov=(200.0, 200.0), coils=3):
    dv = [f / n for f, n in zip(fov, N)]
    objs = ph.shepp_logan_2d(fov)
    basis = ph.CoilBasis.birdcage_like(coils, fov, 2, seed=4)
    e1 = torch.arange(N[1])
    kro = 2 * math.pi * (torch.arange(N[0]) - N[0] // 2) / fov[0]
    k1 = 2 * math.pi * (e1 - N[1] // 2) / fov[1]
    k = torch.stack(torch.broadcast_tensors(kro[None, :], k1[:, None]), -1).to(torch.float64)  # (R, S, 2)
    return dv, objs, basis, k


def test_lambda_is_relative_to_the_actual_diagonal() -> None:
    """User maps at another scale (e.g. whitened, 1/sigma) give the same image: lambda_abs
    follows the diagonal of E^H E, not the number of samples."""
    dv, objs, basis, k = _cartesian_case()
    N = (24, 24)
    y = (ph.kspace_with_coils(k, objs, basis) / (dv[0] * dv[1])).permute(1, 0, 2)
    maps = basis.evaluate(N, dv).to(torch.complex64)
    opt = ReconOptions(lam=0.05, max_iterations=50, tolerance=1e-8)
    a = reconstruct_samples(y, k, matrix=N, voxel_size_mm=dv, coil_maps=maps, options=opt)
    b = reconstruct_samples(y * 100, k, matrix=N, voxel_size_mm=dv, coil_maps=maps * 100, options=opt)
    assert b.stats["lambda_abs"] == pytest.approx(a.stats["lambda_abs"] * 1e4, rel=1e-3)
    assert float((b.image - a.image).abs().norm() / a.image.abs().norm()) < 1e-3


def test_affine_motion_has_no_jacobian() -> None:
    """The paper's Eqs. 14-15: s(k) = exp(-i d.k) S_0(F^T k) (spins conserved). A 0.95
    compression must reconstruct at amplitude 1, not 1/0.95^2 = 1.108."""
    dv, objs, basis, k = _cartesian_case(N=(32, 32), coils=1)
    N = (32, 32)
    F = torch.tensor([[0.95, 0.0], [0.0, 0.95]], dtype=torch.float64)
    B = torch.eye(3, dtype=torch.float64).repeat(k.shape[0], 1, 1)
    B[:, :2, :2] = F
    kF = k @ F  # (F^T k) as row vectors
    y = (ph.analytic_kspace(kF, objs) / (dv[0] * dv[1]))[:, None, :]  # one coil, uniform
    maps = torch.ones(1, *N, dtype=torch.complex64)
    opt = ReconOptions(lam=1e-4, max_iterations=60)
    res = reconstruct_samples(y, k, matrix=N, voxel_size_mm=dv, motion=B, coil_maps=maps,
                              coil_maps_frame="reference", options=opt)
    y0 = (ph.analytic_kspace(k, objs) / (dv[0] * dv[1]))[:, None, :]
    ref = reconstruct_samples(y0, k, matrix=N, voxel_size_mm=dv, coil_maps=maps, options=opt)
    # the object's integral (its k = 0 sample) is the same with or without the compression
    ratio = float(res.image.sum().real / ref.image.sum().real)
    assert ratio == pytest.approx(1.0, abs=0.02)


# ----------------------------------------------------------------------------- Siemens phase


def test_siemens_complex_output_follows_the_files_convention(tmp_path) -> None:
    """The same acquisition stored with the Siemens Fourier sign: the complex image comes
    back conjugated (its phase follows the vendor's convention), the magnitude is the same,
    and user maps given in the vendor convention are conjugated along with the data."""
    sim = simulate(tmp_path / "a", matrix=(16, 16, 8), fov_mm=(200.0, 200.0, 100.0), n_coils=4, motion="none")
    raw = read_ismrmrd(str(sim.kspace_static))
    sie = write_ismrmrd(tmp_path / "siemens.h5", _as_vendor(raw, "SIEMENS"))
    a = reconstruct({"kspace": str(sim.kspace_static), "complex": True}).image
    b = reconstruct({"kspace": str(sie), "complex": True}).image
    assert float((b - a.conj()).abs().norm() / a.abs().norm()) < 1e-4
    maps = reconstruct({"kspace": str(sim.kspace_static)})  # maps the engine would estimate
    del maps
    true = sim.coils.evaluate(tuple(int(n) for n in sim.recon_matrix), tuple(sim.voxel_size_mm)).numpy()
    np.save(tmp_path / "maps.npy", true.astype(np.complex64))
    np.save(tmp_path / "maps_vendor.npy", np.conj(true).astype(np.complex64))
    c = reconstruct({"kspace": str(sim.kspace_static), "complex": True, "coil_maps": str(tmp_path / "maps.npy")}).image
    d = reconstruct({"kspace": str(sie), "complex": True, "coil_maps": str(tmp_path / "maps_vendor.npy")}).image
    assert float((d - c.conj()).abs().norm() / c.abs().norm()) < 1e-4


def _as_vendor(raw, vendor: str):
    import dataclasses

    hdr = raw.header_xml.replace("<systemVendor>mocorecon-sim</systemVendor>", f"<systemVendor>{vendor}</systemVendor>")
    return dataclasses.replace(raw, vendor=vendor, kspace_sign="conjugate", header_xml=hdr)


# ----------------------------------------------------------------------------- outside data


@pytest.mark.skipif(not OUTSIDE.exists(), reason="../shared/data/outside is absent")
def test_outside_data_with_shipped_defaults(tmp_path) -> None:
    """Data written independently of mocorecon: the motion-free recon matches the truth
    (<= 0.08), the corrected moving recon the motion-free one (<= 0.05), centroids agree."""
    import json

    import nibabel as nib

    meta = json.loads((OUTSIDE / "axial-moving" / "meta.json").read_text())
    truth = nib.load(str(OUTSIDE / "axial-still" / "truth.nii.gz"))
    still = reconstruct({"kspace": str(OUTSIDE / "axial-still" / "scan.h5"), "output": str(tmp_path / "s.nii.gz")},
                        write=True)
    d = OUTSIDE / "axial-moving"
    moving = reconstruct({"kspace": str(d / "scan.h5"), "tracking": str(d / "tracking.csv"),
                          "cross_calibration": str(d / "xcal.txt"), "clock_offset": meta["clock_offset_s"],
                          "output": str(tmp_path / "m.nii.gz")}, write=True)
    s = nib.load(str(tmp_path / "s.nii.gz"))
    m = nib.load(str(tmp_path / "m.nii.gz"))
    np.testing.assert_allclose(s.affine, truth.affine, atol=1e-3)
    T, S, M = (np.abs(np.asarray(x.dataobj)) for x in (truth, s, m))
    assert nrmse(S, T) <= 0.08
    assert nrmse(M, S) <= 0.05
    assert np.linalg.norm(support_centroid_mm(M, m.affine) - support_centroid_mm(S, s.affine)) <= 0.75
    assert np.linalg.norm(support_centroid_mm(S, s.affine) - support_centroid_mm(T, truth.affine)) <= 2.0
    assert still.stats["prewhitened"] and moving.stats["motion_correction"]


@pytest.mark.skipif(not OUTSIDE.exists(), reason="../shared/data/outside is absent")
def test_outside_data_refinement_never_makes_the_image_worse(tmp_path) -> None:
    """The calibration refinement on data written independently of mocorecon (moderate motion,
    up to 6.5 deg, mostly a slow drift about one axis), from the true calibration and from one
    3 deg / 3 mm and 100 ms off: whatever it finds, the image it leads to is no worse than the
    one without it, and from the wrong values the clock's fix is found and used. Measured: from
    the truth, the model (Walsh maps from the moving data) puts X 7.2 deg away (the image there:
    0.083 against 0.057), and X goes back to its start from its bound; nothing is left to test,
    so that image is the unrefined one."""
    import json

    import nibabel as nib
    from scipy.spatial.transform import Rotation

    d = OUTSIDE / "axial-moving"
    meta = json.loads((d / "meta.json").read_text())
    X = np.loadtxt(d / "xcal.txt")
    dX = np.eye(4)
    dX[:3, :3] = Rotation.from_rotvec(np.radians(3.0) * np.array([1.0, -2.0, 0.5]) / math.sqrt(5.25)).as_matrix()
    dX[:3, 3] = np.array([2.0, -1.5, 1.6]) * 3.0 / math.sqrt(4 + 2.25 + 2.56)
    np.savetxt(tmp_path / "wrong.txt", dX @ X)
    still = reconstruct({"kspace": str(OUTSIDE / "axial-still" / "scan.h5"), "output": str(tmp_path / "s.nii.gz")},
                        write=True)
    del still
    S = np.abs(np.asarray(nib.load(str(tmp_path / "s.nii.gz")).dataobj))
    for name, xcal, clock in (("true", d / "xcal.txt", meta["clock_offset_s"]),
                              ("wrong", tmp_path / "wrong.txt", meta["clock_offset_s"] + 0.1)):
        err = {}
        for refine in ([], ["clock_offset", "cross_calibration"]):
            out = tmp_path / f"{name}_{len(refine)}.nii.gz"
            res = reconstruct({"kspace": str(d / "scan.h5"), "tracking": str(d / "tracking.csv"),
                               "cross_calibration": str(xcal), "clock_offset": clock, "output": str(out),
                               **({"refine": refine} if refine else {})}, write=True)
            err[len(refine)] = nrmse(np.abs(np.asarray(nib.load(str(out)).dataobj)), S)
            if refine:
                ref = res.stats["refinement"]
                assert "reason" in ref["residual"] and isinstance(ref["not_identifiable"], list)
        assert err[2] <= 1.02 * err[0], (name, err)
        if name == "wrong":
            # the clock's fix moves 11 of 1280 readouts by a tenth of a voxel, one of them held
            # out: judged over every held-out readout, it is accepted (X goes back to its start
            # from its bound). Measured: 0.0723 -> 0.0674, the clock 3 ms off.
            assert ref["accepted"], ref["residual"]["reason"]
            assert abs(ref["clock_offset_used_s"] - meta["clock_offset_s"]) <= 0.01
            assert err[2] <= 0.97 * err[0], err


# ----------------------------------------------------------------------------- validate


def test_validate_quick_passes(capsys) -> None:
    """The shipped validation suite, quick version, through the CLI (as CI runs it)."""
    from mocorecon.cli.main import main

    assert main(["validate", "--quick", "-q"]) == 0
    out = capsys.readouterr().out
    assert "6/6 scenarios passed" in out
    for name in ("moderate", "multislice", "siemens", "scale", "kooshball", "r2_acs"):
        assert name in out


def test_validate_reports_a_missed_threshold(monkeypatch, capsys) -> None:
    """A scenario that misses its threshold makes validate exit non-zero and says which."""
    from mocorecon.cli.main import main
    from mocorecon.pipeline import validate as v

    strict = tuple(dataclasses.replace(s, limits={**s.limits, "scale_rel": 0.0}) if s.name == "scale" else s
                   for s in v.QUICK)
    monkeypatch.setattr(v, "QUICK", strict)
    assert main(["validate", "--quick", "--only", "scale", "-q"]) == 1
    assert "FAILED: scale_rel" in capsys.readouterr().out
