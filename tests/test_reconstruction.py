"""Whole reconstructions on analytic phantoms (closed-form k-space: no inverse crime)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from mocorecon import phantom as ph
from mocorecon.coils import estimate_coil_maps, motion_states, resample_maps, walsh_maps
from mocorecon.kspace import cartesian_kspace
from mocorecon.reconstruction import ReconOptions, reconstruct_samples


def nrmse(a: torch.Tensor, b: torch.Tensor, mask: torch.Tensor | None = None) -> float:
    """NRMSE of magnitudes after a least-squares scale fit of ``a`` onto ``b``."""
    a, b = a.abs().double(), b.abs().double()
    if mask is not None:
        a, b = a[mask], b[mask]
    s = (a * b).sum() / (a * a).sum()
    return float((s * a - b).norm() / b.norm())


def _motion_2d(n: int, max_deg: float, max_mm: float, seed: int) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    ang = np.deg2rad(rng.uniform(-max_deg, max_deg, n))
    B = torch.zeros(n, 3, 3, dtype=torch.float64)
    B[:, 0, 0] = B[:, 1, 1] = torch.from_numpy(np.cos(ang))
    B[:, 0, 1] = torch.from_numpy(-np.sin(ang))
    B[:, 1, 0] = torch.from_numpy(np.sin(ang))
    B[:, :2, 2] = torch.from_numpy(rng.uniform(-max_mm, max_mm, (n, 2)))
    B[:, 2, 2] = 1
    return B


def _motion_3d(n: int, max_deg: float, max_mm: float, seed: int) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    R = Rotation.from_euler("xyz", rng.uniform(-max_deg, max_deg, (n, 3)), degrees=True).as_matrix()
    B = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    B[:, :3, :3] = torch.from_numpy(R)
    B[:, :3, 3] = torch.from_numpy(rng.uniform(-max_mm, max_mm, (n, 3)))
    return B


@pytest.fixture(scope="module")
def case_2d() -> dict:
    N, fov = 48, 200.0
    dv = fov / N
    objs = ph.shepp_logan_2d((fov, fov))
    coils = ph.CoilBasis.birdcage_like(4, (fov, fov), 2, seed=1)
    k = cartesian_kspace(N, N // 2, torch.arange(N), None, N // 2, 0, (fov, fov, 5.0))[..., :2]
    B = _motion_2d(N, 6.0, 6.0, seed=2)
    scale = 1 / dv**2
    static = ph.kspace_with_coils(k, objs, coils) * scale
    moving = ph.kspace_with_coils(k, objs, coils, motion=B[:, None], coils_fixed_to="scanner") * scale
    truth = ph.rasterize(objs, (N, N), (dv, dv))
    return dict(N=N, dv=dv, k=k, B=B, static=static.permute(1, 0, 2), moving=moving.permute(1, 0, 2),
                truth=truth, coils=coils)


def test_2d_rotation_translation_per_shot(case_2d: dict) -> None:
    c = case_2d
    opt = ReconOptions(max_iterations=40, lam=1e-4)
    kw = dict(matrix=(c["N"], c["N"]), voxel_size_mm=(c["dv"], c["dv"]), options=opt)
    ref = reconstruct_samples(c["static"], c["k"], **kw)
    uncorr = reconstruct_samples(c["moving"], c["k"], **kw)
    corr = reconstruct_samples(c["moving"], c["k"], motion=c["B"], **kw)
    mask = c["truth"] > 0
    e_ref = nrmse(ref.image, c["truth"], mask)
    e_unc = nrmse(uncorr.image, ref.image, mask)
    e_cor = nrmse(corr.image, ref.image, mask)
    assert e_ref < 0.2  # Gibbs ringing of a 48x48 Shepp-Logan
    assert e_cor < 0.12, e_cor
    assert e_unc > 3 * e_cor, (e_unc, e_cor)
    assert corr.stats["dropped_samples"] > 0
    assert corr.stats["backend"] in ("finufft", "torchkbnufft")
    # the default stop (image within 1% of where more iterations would take it) came first
    assert 5 <= corr.stats["iterations"] <= 40 and len(corr.stats["residuals"]) == corr.stats["iterations"] + 1
    assert set(corr.stats["timings_s"]) >= {"coil_maps_s", "operator_and_rhs_s", "cg_s", "total_s"}


def test_2d_exact_model_converges_to_motion_free(case_2d: dict) -> None:
    """Translation-only motion keeps every sample on the grid: the corrected recon then equals
    the motion-free one (same samples, same maps) up to solver tolerance."""
    c = case_2d
    B = c["B"].clone()
    B[:, :2, :2] = torch.eye(2, dtype=torch.float64)
    objs = ph.shepp_logan_2d((200.0, 200.0))
    moving = ph.kspace_with_coils(c["k"], objs, c["coils"], motion=B[:, None],
                                  coils_fixed_to="object").permute(1, 0, 2) / c["dv"] ** 2
    maps = c["coils"].evaluate((c["N"],) * 2, (c["dv"],) * 2).to(torch.complex64)
    maps = maps / torch.sqrt((maps.abs() ** 2).sum(0, keepdim=True))
    opt = ReconOptions(max_iterations=60, lam=1e-6, tolerance=1e-7)
    kw = dict(matrix=(c["N"], c["N"]), voxel_size_mm=(c["dv"], c["dv"]), coil_maps=maps,
              coil_maps_frame="reference", options=opt)
    ref = reconstruct_samples(c["static"], c["k"], **kw)
    corr = reconstruct_samples(moving, c["k"], motion=B, **kw)
    assert corr.stats["dropped_samples"] == 0
    assert nrmse(corr.image, ref.image) < 2e-3


def test_maps_only_stops_after_the_coil_model(case_2d: dict) -> None:
    """``maps_only`` returns the coil model the full recon solves with (the maps of every motion
    state and their poses), without an image: what the calibration refinement's model takes."""
    c = case_2d
    kw = dict(matrix=(c["N"], c["N"]), voxel_size_mm=(c["dv"],) * 2, motion=c["B"],
              options=ReconOptions(max_iterations=2, lam=1e-3, coil_mode="states", max_states=4))
    full = reconstruct_samples(c["moving"], c["k"], **kw)
    model = reconstruct_samples(c["moving"], c["k"], maps_only=True, **kw)
    assert model.image is None and full.image is not None
    assert model.coil_maps.shape[0] == full.coil_maps.shape[0] > 1
    assert torch.equal(model.coil_maps, full.coil_maps)
    assert model.state_motion is not None and full.state_motion is not None
    assert torch.equal(model.state_motion, full.state_motion)
    for key in ("coil_mode", "coil_maps", "motion_states", "data_scale"):
        assert model.stats[key] == full.stats[key]
    assert "iterations" not in model.stats


def test_backends_agree_on_recon(case_2d: dict) -> None:
    c = case_2d
    out = {}
    for backend in ("finufft", "torchkbnufft"):
        opt = ReconOptions(max_iterations=10, lam=1e-3, backend=backend, coil_mode="static")
        out[backend] = reconstruct_samples(c["moving"], c["k"], matrix=(c["N"], c["N"]),
                                           voxel_size_mm=(c["dv"],) * 2, motion=c["B"], options=opt).image
    assert nrmse(out["finufft"], out["torchkbnufft"]) < 1e-2


@pytest.mark.slow
def test_3d_rotation_translation_per_shot() -> None:
    N, fov = 20, 160.0
    dv = fov / N
    objs = ph.shepp_logan_3d((fov,) * 3)
    coils = ph.CoilBasis.birdcage_like(4, (fov,) * 3, 3, seed=3, order=1)
    e1, e2 = torch.meshgrid(torch.arange(N), torch.arange(N), indexing="ij")
    k = cartesian_kspace(N, N // 2, e1.reshape(-1), e2.reshape(-1), N // 2, N // 2, (fov,) * 3)
    B = _motion_3d(N * N, 4.0, 4.0, seed=4)
    scale = 1 / dv**3
    static = (ph.kspace_with_coils(k, objs, coils) * scale).permute(1, 0, 2)
    moving = (ph.kspace_with_coils(k, objs, coils, motion=B[:, None], coils_fixed_to="object")
              * scale).permute(1, 0, 2)
    opt = ReconOptions(max_iterations=25, lam=1e-4)
    kw = dict(matrix=(N,) * 3, voxel_size_mm=(dv,) * 3, options=opt)
    ref = reconstruct_samples(static, k, **kw)
    corr = reconstruct_samples(moving, k, motion=B, **kw)
    uncorr = reconstruct_samples(moving, k, **kw)
    mask = ph.rasterize(objs, (N,) * 3, (dv,) * 3) > 0
    e_cor, e_unc = nrmse(corr.image, ref.image, mask), nrmse(uncorr.image, ref.image, mask)
    assert e_cor < 0.15, e_cor
    assert e_unc > 2 * e_cor, (e_unc, e_cor)


def test_walsh_recovers_smooth_known_maps() -> None:
    N, fov = 48, 200.0
    dv = fov / N
    objs = ph.shepp_logan_2d((fov, fov))
    coils = ph.CoilBasis.birdcage_like(6, (fov, fov), 2, seed=5)
    true = coils.evaluate((N, N), (dv, dv))
    true = true / torch.sqrt((true.abs() ** 2).sum(0, keepdim=True))
    k = cartesian_kspace(N, N // 2, torch.arange(N), None, N // 2, 0, (fov, fov, 5.0))[..., :2]
    y = ph.kspace_with_coils(k, objs, coils).reshape(6, -1) / dv**2
    omega = (k.reshape(-1, 2) * dv).T
    est = estimate_coil_maps(y.to(torch.complex64), omega, (N, N), backend="finufft", method="walsh",
                             calibration_size=24)
    maps, mask = est.maps, est.mask
    obj = ph.rasterize(objs, (N, N), (dv, dv)) > 0.1
    assert bool(mask[obj].all())  # generous: covers the object
    norm = (maps.abs() ** 2).sum(0)
    np.testing.assert_allclose(norm[mask].numpy(), 1.0, atol=1e-4)
    # maps are defined up to a voxel-wise common phase (it goes into the image): compare
    # both relative to the phase of one coil
    m, t = maps[:, obj].to(torch.complex128), true[:, obj]
    err = float((_rel_phase(m) - _rel_phase(t)).norm() / t.norm())
    assert err < 0.1, err


def _rel_phase(maps: torch.Tensor, ref: int = 0) -> torch.Tensor:
    return maps * (maps[ref].conj() / maps[ref].abs().clamp_min(1e-12))


def test_walsh_direct_on_images() -> None:
    """Coil images = smooth maps times a positive object: Walsh returns the maps."""
    N = 32
    x = torch.linspace(-1, 1, N)
    X, Y = torch.meshgrid(x, x, indexing="ij")
    obj = (X**2 + Y**2 < 0.8).to(torch.complex64) * (1 + 0.3 * X)
    true = torch.stack([torch.exp(-((X - 0.9) ** 2 + Y**2)) * torch.exp(1j * 0.5 * Y),
                        torch.exp(-((X + 0.9) ** 2 + Y**2)) * torch.exp(-1j * 0.3 * X),
                        torch.exp(-(X**2 + (Y - 0.9) ** 2)) + 0j]).to(torch.complex64)
    true = true / torch.sqrt((true.abs() ** 2).sum(0, keepdim=True))
    maps = walsh_maps(true * obj, mask=obj.abs() > 0)
    inside = obj.abs() > 0
    m, t = maps[:, inside], true[:, inside]
    assert float((_rel_phase(m) - _rel_phase(t)).norm() / t.norm()) < 0.05


def test_motion_states_two_positions() -> None:
    """Inter-scan motion (the paper's two-position experiment) gives exactly two states."""
    B = torch.eye(4, dtype=torch.float64).repeat(100, 1, 1)
    R = Rotation.from_rotvec(np.deg2rad(60) * np.array([1, 1, 0]) / np.sqrt(2)).as_matrix()
    B[60:, :3, :3] = torch.from_numpy(R)
    B[60:, :3, 3] = 10.0
    st = motion_states(B, max_states=4, tolerance_mm=1.0)
    assert st.motion.shape[0] == 2
    assert st.spread_mm < 1e-6
    assert torch.equal(st.index[:60], st.index[:1].expand(60))
    assert int(st.index[60]) != int(st.index[0])
    got = {round(float(m[0, 3]), 6) for m in st.motion}
    assert got == {0.0, 10.0}
    np.testing.assert_allclose(st.motion[int(st.index[-1])][:3, :3].numpy(), R, atol=1e-9)


def test_motion_states_sudden_moves_keep_every_hold() -> None:
    """Three sudden moves (the simulator's ``sudden`` profile: 12 deg / 8 mm, each ramping within
    0.1 s, 1024 readouts 10 ms apart): every hold gets its own state. A farthest-point start
    from any readout put one centre on 3 readouts of a ramp and merged two holds 6 deg apart
    (the validation case at the true calibration: 517 readouts in one state)."""
    from mocorecon.sim.simulate import patient_motion_profile

    t = 100.0 + 0.01 * np.arange(1024)
    A = patient_motion_profile("sudden", t, scan_start_s=t[0], scan_end_s=t[-1], fov_centre_mm=np.zeros(3),
                               max_rotation_deg=12.0, max_translation_mm=8.0)
    st = motion_states(torch.from_numpy(A), max_states=4, tolerance_mm=2.0)
    assert st.motion.shape[0] == 4
    assert int(st.counts.min()) > 200, st.counts.tolist()
    # the readouts of each hold (a quarter of the scan, away from the ramps) share one state
    for q in range(4):
        hold = st.index[q * 256 + 20:(q + 1) * 256 - 20]
        assert torch.equal(hold, hold[:1].expand_as(hold)), q
    assert len({int(st.index[q * 256 + 128]) for q in range(4)}) == 4


def test_resample_maps_matches_analytic_coils() -> None:
    N, fov = 32, 200.0
    dv = fov / N
    coils = ph.CoilBasis.birdcage_like(3, (fov,) * 3, 3, seed=0, order=1)
    B = torch.eye(4, dtype=torch.float64)
    B[:3, :3] = torch.from_numpy(Rotation.from_euler("xyz", [5, -8, 12], degrees=True).as_matrix())
    B[:3, 3] = torch.tensor([3.0, -5.0, 7.0])
    maps = coils.evaluate((N,) * 3, (dv,) * 3).to(torch.complex64)
    want = coils.evaluate((N,) * 3, (dv,) * 3, motion=B)
    got = resample_maps(maps, B, (dv,) * 3)
    inner = (slice(None),) + (slice(4, N - 4),) * 3
    assert float((got - want)[inner].norm() / want[inner].norm()) < 5e-3
    assert math.isclose(float(resample_maps(maps, torch.eye(4), (dv,) * 3).sub(maps).abs().max()), 0.0,
                        abs_tol=1e-5)


def test_samples_beyond_the_grid_as_acquired_are_dropped_with_a_warning(case_2d: dict) -> None:
    """A trajectory in the wrong units (here: positions 3x too large) puts most samples outside
    the grid's k-space box before any motion: they are dropped, counted and warned about; the
    positions as given, and the motion's rotated corners, are not."""
    N, dv = case_2d["N"], case_2d["dv"]
    opts = ReconOptions(max_iterations=3)
    with pytest.warns(UserWarning, match=r"samples lie outside the grid's k-space box as acquired.*trajectory_units"):
        r = reconstruct_samples(case_2d["static"], case_2d["k"] * 3.0, matrix=(N, N), voxel_size_mm=(dv, dv),
                                options=opts)
    n = case_2d["k"].shape[0] * case_2d["k"].shape[1]
    assert r.stats["dropped_samples"] > n // 2 and r.stats["dropped_samples"] + r.stats["kept_samples"] == n
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=".*as acquired.*")
        reconstruct_samples(case_2d["moving"], case_2d["k"], matrix=(N, N), voxel_size_mm=(dv, dv),
                            motion=case_2d["B"], options=opts)
