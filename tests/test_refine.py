"""Calibration refinement (experimental, ``refine``): the NUFFT's derivative in its sample
positions against an explicit DFT, the refinement problem's gradient against finite
differences, the no-motion refusal, and the outputs of ``recon --refine`` end to end."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from safety_helpers import one_line_error

from mocorecon.cli.main import main
from mocorecon.io.detect import read_raw
from mocorecon.motion.interpolation import PoseLog
from mocorecon.operators.nufft import nufft_forward
from mocorecon.sim.simulate import simulate


def _dft(x: torch.Tensor, omega: torch.Tensor) -> torch.Tensor:
    """Explicit type-2 DFT ``y_j = sum_n x[n] exp(-i omega_j . (n - N//2))`` (autograd-able)."""
    grids = torch.meshgrid(*[torch.arange(n, dtype=torch.float64) - n // 2 for n in x.shape], indexing="ij")
    u = torch.stack([g.reshape(-1) for g in grids])  # (nd, V)
    phase = omega.T @ u  # (K, V)
    return torch.exp(-1j * phase) @ x.reshape(-1).to(torch.complex128)


@pytest.mark.parametrize("backend", ["finufft", "torchkbnufft"])
@pytest.mark.parametrize("shape", [(6, 5), (5, 6, 4)])
def test_position_gradient_matches_an_explicit_dft(backend: str, shape: tuple[int, ...]) -> None:
    gen = torch.Generator().manual_seed(1)
    x = torch.randn(*shape, dtype=torch.complex128, generator=gen).to(torch.complex64)
    omega = (torch.rand(len(shape), 17, dtype=torch.float64, generator=gen) * 2 - 1) * 3.0
    target = torch.randn(17, dtype=torch.complex128, generator=gen)

    om_a = omega.clone().requires_grad_(True)
    x_a = x.clone().requires_grad_(True)
    loss = (nufft_forward(x_a, om_a, backend=backend).to(torch.complex128) - target).abs().pow(2).sum()
    g_om, g_x = torch.autograd.grad(loss, (om_a, x_a))

    om_b = omega.clone().requires_grad_(True)
    x_b = x.to(torch.complex128).clone().requires_grad_(True)
    ref = (_dft(x_b, om_b) - target).abs().pow(2).sum()
    r_om, r_x = torch.autograd.grad(ref, (om_b, x_b))

    tol = 1e-4 if backend == "finufft" else 3e-3  # torchkbnufft's default Kaiser-Bessel table: ~1e-3
    assert float(loss.detach()) == pytest.approx(float(ref.detach()), rel=tol)
    assert torch.allclose(g_om.to(torch.float64), r_om, rtol=10 * tol, atol=10 * tol * float(r_om.abs().max()))
    assert torch.allclose(g_x.to(torch.complex128), r_x, rtol=10 * tol, atol=10 * tol * float(r_x.abs().max()))


def test_position_gradient_matches_finite_differences() -> None:
    gen = torch.Generator().manual_seed(2)
    x = torch.randn(8, 7, 6, dtype=torch.complex64, generator=gen)
    omega = (torch.rand(3, 30, dtype=torch.float64, generator=gen) * 2 - 1) * 2.5
    w = torch.randn(30, dtype=torch.complex64, generator=gen)

    def f(om: torch.Tensor) -> torch.Tensor:
        return (nufft_forward(x, om, backend="finufft") * w.conj()).real.sum().to(torch.float64)

    om = omega.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(f(om), om)
    g = g.detach()
    h = 1e-3
    for d, j in [(0, 3), (1, 11), (2, 29)]:
        e = torch.zeros_like(omega)
        e[d, j] = h
        fd = (f(omega + e) - f(omega - e)) / (2 * h)
        assert float(g[d, j]) == pytest.approx(float(fd), rel=2e-3, abs=2e-3 * float(g.abs().max()))


def _tilting_log(max_deg: float, shift_mm: list[float]) -> tuple[PoseLog, torch.Tensor]:
    """A 41-sample log (87.5 .. 91.5 s, device clock) tilting steadily to ``max_deg`` about a
    fixed oblique axis while shifting by ``shift_mm``, and a cross-calibration X (4, 4) with a
    rotation and a 24 mm translation."""
    from scipy.spatial.transform import Rotation

    log_t = torch.linspace(-1.0, 3.0, 41, dtype=torch.float64) + 87.5
    poses = np.tile(np.eye(4), (41, 1, 1))
    ang = np.linspace(0, max_deg, 41)
    poses[:, :3, :3] = Rotation.from_rotvec(np.radians(ang)[:, None] * np.array([0.3, 0.8, 0.5])).as_matrix()
    poses[:, :3, 3] = np.linspace(0, 1, 41)[:, None] * np.array(shift_mm)
    X0 = np.eye(4)
    X0[:3, :3] = Rotation.from_rotvec([0.2, -0.1, 0.3]).as_matrix()
    X0[:3, 3] = [10.0, -5.0, 20.0]
    return PoseLog(log_t, torch.as_tensor(poses)), torch.as_tensor(X0)


def test_refinement_residual_gradient_matches_finite_differences() -> None:
    """d residual / d theta (clock, rotation, translation of X) by autograd through the pose
    interpolation, the frame chain, the augmented k-space and the NUFFT, against central
    differences of the same residual."""
    from mocorecon.refine import _Problem

    gen = torch.Generator().manual_seed(3)
    N, C, R, S = (8, 8, 6), 2, 12, 8
    maps = torch.randn(C, *N, dtype=torch.complex64, generator=gen)
    x = torch.randn(*N, dtype=torch.complex64, generator=gen)
    dv = torch.tensor([2.0, 2.0, 3.0], dtype=torch.float64)
    ky, kz = torch.meshgrid(torch.arange(4) - 2, torch.arange(3) - 1, indexing="ij")
    kx = torch.arange(S) - S // 2
    k = torch.zeros(R, S, 3, dtype=torch.float64)
    k[..., 0] = kx[None] * 2 * math.pi / (N[0] * dv[0])
    k[..., 1] = (ky.reshape(-1, 1) * 2 * math.pi / (N[1] * dv[1])).expand(R, S)
    k[..., 2] = (kz.reshape(-1, 1) * 2 * math.pi / (N[2] * dv[2])).expand(R, S)
    times = torch.linspace(0.0, 1.1, R, dtype=torch.float64) + 100.0
    log, X0 = _tilting_log(6.0, [2.0, -1.0, 3.0])
    y = torch.zeros(C, R, S, dtype=torch.complex64)
    prob = _Problem(y, k, times, log, X0, 12.5, 100.0, torch.eye(4, dtype=torch.float64), maps, dv, "finufft",
                    torch.complex64)
    rows = torch.arange(R)
    mask = torch.ones(R, S, dtype=torch.bool)
    with torch.no_grad():  # data of the model at theta = 0 (a small residual: float32 differences resolve)
        om, phi = prob.positions(torch.zeros(7, dtype=torch.float64), rows, mask)
        pred = nufft_forward(maps * x, om, backend="finufft") * torch.polar(torch.ones_like(phi), -phi).to(
            torch.complex64)
        prob.y = pred.reshape(C, R, S) + 0.01 * torch.randn(C, R, S, dtype=torch.complex64, generator=gen)
    theta = torch.tensor([1.5, 0.7, -0.4, 0.9, 0.5, -1.2, 0.8], dtype=torch.float64)  # 15 ms, deg, mm
    th = theta.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(prob.residual(th, x, rows, mask), th)
    g = g.detach()
    h = 0.02  # 0.2 ms, 0.02 deg, 0.02 mm
    for i in range(7):
        e = torch.zeros(7, dtype=torch.float64)
        e[i] = h
        with torch.no_grad():
            fd = (prob.residual(theta + e, x, rows, mask) - prob.residual(theta - e, x, rows, mask)) / (2 * h)
        assert float(g[i]) == pytest.approx(float(fd), rel=2e-2, abs=1e-2 * float(g.abs().max())), i
    assert float(g.abs().min()) > 1e-3 * float(g.abs().max())  # every parameter matters here


def test_reduced_curvature_is_the_hessian_of_the_projected_residual() -> None:
    """The variable-projection curvature (x re-solved at every theta) against second differences
    of the projected residual ``min_x ||E(theta) x - y||^2 + lam ||x||^2`` (over ``||y||^2``),
    each ``x`` an exact dense solve, at noise-free data of theta = 0 (where Gauss-Newton is
    exact). The curvature at fixed x (the first term alone) is several times too large here."""

    from mocorecon.refine import _Problem

    gen = torch.Generator().manual_seed(4)
    N, C = (4, 4, 3), 2
    ny, nz, S = 4, 3, 6
    R = ny * nz
    maps = torch.randn(C, *N, dtype=torch.complex128, generator=gen)
    x_true = torch.randn(*N, dtype=torch.complex128, generator=gen)
    dv = torch.tensor([5.0, 5.0, 6.0], dtype=torch.float64)
    ky, kz = torch.meshgrid(torch.arange(ny) - ny // 2, torch.arange(nz) - nz // 2, indexing="ij")
    k = torch.zeros(R, S, 3, dtype=torch.float64)
    k[..., 0] = ((torch.arange(S) - S // 2) * 2 * math.pi / (S * dv[0]))[None]
    k[..., 1] = (ky.reshape(-1, 1) * 2 * math.pi / (N[1] * dv[1])).expand(R, S)
    k[..., 2] = (kz.reshape(-1, 1) * 2 * math.pi / (N[2] * dv[2])).expand(R, S)
    k = k * 0.8  # inside the k-space box
    times = torch.linspace(0.0, 1.1, R, dtype=torch.float64) + 100.0
    log, X0 = _tilting_log(10.0, [4.0, -2.0, 6.0])
    y0 = torch.zeros(C, R, S, dtype=torch.complex128)
    prob = _Problem(y0, k, times, log, X0, 12.5, 100.0, torch.eye(4, dtype=torch.float64), maps, dv, "finufft",
                    torch.complex128)
    rows, mask = torch.arange(R), torch.ones(R, S, dtype=torch.bool)
    grids = torch.meshgrid(*[torch.arange(n, dtype=torch.float64) - n // 2 for n in N], indexing="ij")
    u = torch.stack([g.reshape(-1) for g in grids])  # (3, V)

    def dense(theta: torch.Tensor) -> np.ndarray:
        om, phi = prob.positions(theta, rows, mask)
        F = torch.exp(-1j * (om.T @ u)) * torch.exp(-1j * phi)[:, None]  # (K, V)
        return torch.cat([F * maps[c].reshape(1, -1) for c in range(C)]).numpy()  # (C K, V)

    with torch.no_grad():
        y = dense(torch.zeros(7, dtype=torch.float64)) @ x_true.reshape(-1).numpy()
    prob.y = torch.from_numpy(y.reshape(C, R, S))
    lam_rel = 1e-4
    lam = lam_rel * R * S
    norm = float(np.vdot(y, y).real)

    def projected(theta: torch.Tensor) -> float:
        with torch.no_grad():
            E = dense(theta)
        x = np.linalg.solve(E.conj().T @ E + lam * np.eye(E.shape[1]), E.conj().T @ y)
        return float((np.linalg.norm(E @ x - y) ** 2 + lam * np.linalg.norm(x) ** 2) / norm)

    free = [0, 1, 5]
    zero = torch.zeros(7, dtype=torch.float64)
    with torch.no_grad():
        x0 = torch.from_numpy(np.linalg.solve(dense(zero).conj().T @ dense(zero) + lam * np.eye(x_true.numel()),
                                              dense(zero).conj().T @ y).reshape(N))
    H, W = prob.reduced_curvature_and_response(zero, x0, rows, mask, free, lam_rel, iterations=200)
    h = 0.05

    def solved(theta: torch.Tensor) -> np.ndarray:
        with torch.no_grad():
            E = dense(theta)
        return np.linalg.solve(E.conj().T @ E + lam * np.eye(E.shape[1]), E.conj().T @ y)

    # the response of the solution, x(theta) ~ x0 - sum_i theta_i W_i (the joint stage's warm start),
    # against central differences of the exact solves (measured: 2-3e-4 apart)
    for a, i in enumerate(free):
        e = torch.zeros(7, dtype=torch.float64)
        e[i] = h
        dx = (solved(e) - solved(-e)) / (2 * h)
        assert np.linalg.norm(-W[a].reshape(-1).numpy() - dx) < 2e-3 * np.linalg.norm(dx), (i, W[a], dx)
    ref = np.zeros((3, 3))
    for a, i in enumerate(free):
        for b, j in enumerate(free):
            ei, ej = torch.zeros(7, dtype=torch.float64), torch.zeros(7, dtype=torch.float64)
            ei[i], ej[j] = h, h
            ref[a, b] = (projected(ei + ej) - projected(ei - ej) - projected(ej - ei)
                         + projected(-ei - ej)) / (4 * h * h)
    assert np.allclose(H, ref, rtol=1e-3, atol=1e-4 * np.abs(ref).max()), (H, ref)  # measured: 1e-5 apart
    # the fixed-x Gauss-Newton curvature (the steps'), against second differences of the
    # residual at fixed x (near-zero residual: Gauss-Newton is the Hessian there) ...
    fixed = prob.gauss_newton(prob.jacobian(zero, x0, rows, mask, free), rows, mask)

    def at_x0(theta: torch.Tensor) -> float:
        with torch.no_grad():
            return float(prob.residual(theta, x0, rows, mask))

    ref_fixed = np.zeros((3, 3))
    for a, i in enumerate(free):
        for b, j in enumerate(free):
            ei, ej = torch.zeros(7, dtype=torch.float64), torch.zeros(7, dtype=torch.float64)
            ei[i], ej[j] = h, h
            ref_fixed[a, b] = (at_x0(ei + ej) - at_x0(ei - ej) - at_x0(ej - ei) + at_x0(-ei - ej)) / (4 * h * h)
    assert np.allclose(fixed, ref_fixed, rtol=5e-2, atol=1e-2 * np.abs(ref_fixed).max()), (fixed, ref_fixed)
    # ... is not the projected problem's (2.4x here)
    assert (np.diag(fixed) > 1.5 * np.diag(ref)).all()


@pytest.fixture(scope="module")
def still(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("refine_still")
    simulate(out, matrix=(20, 20, 12), n_coils=4, seed=4, motion="none")
    return out


def _recon(folder: Path, out: Path, *extra: str) -> list[str]:
    return ["recon", str(folder / "recon.yaml"), "--out", str(out), "--iterations", "8", "-q", *extra]


def test_without_motion_refinement_is_refused_and_the_calibration_kept(
        still: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out, xr = tmp_path / "o.nii.gz", tmp_path / "x_refined.txt"
    rc = main(_recon(still, out, "--refine", "clock_offset,cross_calibration", "--refined-calibration-out",
                     str(xr)))
    capsys.readouterr()
    assert rc == 0
    ref = json.loads(out.with_suffix("").with_suffix(".json").read_text())["refinement"]
    assert ref["accepted"] is False
    assert ref["identifiable"] == [] or "rejected" in ref["residual"]["reason"]
    x_in = np.loadtxt(still / "xcal.txt")
    assert np.allclose(np.loadtxt(xr), x_in, atol=1e-12)  # the initial X, unchanged
    assert np.allclose(ref["cross_calibration_used"], x_in, atol=1e-12)
    assert ref["clock_offset_used_s"] == pytest.approx(12.5, abs=1e-12)


def test_refined_calibration_out_needs_refine(still: Path, tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    rc, err = one_line_error(_recon(still, tmp_path / "o.nii.gz", "--refined-calibration-out",
                                    str(tmp_path / "x.txt")), capsys)
    assert rc == 2 and "refined_calibration_out" in err and "refine" in err


def test_refined_calibration_out_may_not_replace_the_input(still: Path, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    before = (still / "xcal.txt").read_bytes()
    rc, err = one_line_error(_recon(still, tmp_path / "o.nii.gz", "--refine", "clock_offset",
                                    "--refined-calibration-out", str(still / "xcal.txt")), capsys)
    assert rc == 2 and "xcal.txt" in err
    assert (still / "xcal.txt").read_bytes() == before


def test_refinement_records_its_outcome_in_the_sidecar(tmp_path_factory: pytest.TempPathFactory, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    """A nodding head and a clock offset 60 ms off: the refined clock comes back within 10 ms of
    the truth; the sidecar has the initial and refined values, the held-out residuals and test,
    and the decision; the X file is the one used (X is not refined here)."""
    data = tmp_path_factory.mktemp("refine_nod")
    simulate(data, matrix=(24, 24, 12), n_coils=4, seed=2, motion="nod")
    out, xr = tmp_path / "o.nii.gz", tmp_path / "x_refined.txt"
    rc = main(_recon(data, out, "--refine", "clock_offset", "--clock-offset", "12.44",
                     "--refined-calibration-out", str(xr)))
    capsys.readouterr()
    assert rc == 0
    side = json.loads((tmp_path / "o.json").read_text())
    ref = side["refinement"]
    assert {"accepted", "initial", "refined", "delta", "identifiable", "residual", "timings_s"} <= set(ref)
    # the model's maps: estimated (never the windows of one pose; docs/refinement.md, "The maps of
    # the refinement's model")
    assert ref["model_maps"]["method"] in ("walsh", "espirit")
    assert ref["model_maps"].get("calibration_readouts") != "all, in windows of one pose"
    # a continuous nod: one set of maps (docs/refinement.md, "The coil model of a clock-only refinement")
    assert ref["model_maps"]["coil_mode"] == "dominant" and ref["model_maps"]["readouts_at_held_poses"] < 0.98
    assert ref["initial"]["clock_offset_s"] == pytest.approx(12.44)
    assert {"held_out_before", "held_out_after", "held_out_z", "reason"} <= set(ref["residual"])
    res = ref["residual"]
    # the decision names both held-out tests (a slow nod: 60 ms moves no readout by a tenth of a
    # voxel, so the set of moved readouts is empty and the set of all 29 decides)
    assert res["readouts_moved"] < 2 and res["held_out_readouts_moved"] == 0 and res["held_out_z_moved"] == 0.0
    assert f"{res['held_out_z_all']:.1f} over all {res['held_out_readouts_tested']}" in res["reason"]
    assert ref["accepted"] == (res["held_out_z_all"] > 3 and res["held_out_after"] < res["held_out_before"])
    assert len(ref["identifiable"]) == 1  # the clock
    # with x free (re-solved for every clock) the clock is less certain than at fixed x
    assert ref["identifiable"][0]["std_projected_units"] > ref["identifiable"][0]["std_units"]
    assert ref["refined"]["clock_offset_s"] == pytest.approx(12.5, abs=0.01)  # the truth
    scan = ref["clock_search"]  # the clock scan: its best candidate, where the local steps start
    assert scan["step_s"] == pytest.approx(0.02) and scan["best_correction_s"] in scan["candidates_s"]
    assert abs(scan["best_correction_s"] - 0.06) <= 0.02 + 1e-9  # the truth: 60 ms
    # the coarse scan's basin spans several steps, but the full grid's judge cannot tell its
    # clocks apart under this continuous motion (docs/refinement.md, "The clock's plateau on the
    # coarse grid"): they do not compete, and the coarse steps may move the clock
    assert scan["basin_s"][1] - scan["basin_s"][0] >= 0.04 - 1e-9
    assert not scan["basin_resolved"] and not scan["coarse_steps_hold_clock"]
    # the scan's curve; the candidates are its minima, each refined between its neighbours
    c, v = np.array(scan["scan_corrections_s"]), np.array(scan["scan_residuals"])
    assert len(c) == len(v) > 13 and (np.diff(c) > 0).all()  # every fourth step (13) and more beside the minima
    assert min(abs(np.array(scan["candidates_s"]) - c[v.argmin()])) <= 0.02 + 1e-9
    assert ref["delta"]["rotation_deg"] == [0.0, 0.0, 0.0]  # not refined: left at the start
    used = ref["refined"]["clock_offset_s"] if ref["accepted"] else 12.44
    assert ref["clock_offset_used_s"] == pytest.approx(used)
    assert side["motion"]["clock_offset_s"] == pytest.approx(used)
    assert np.allclose(np.loadtxt(xr), np.loadtxt(data / "xcal.txt"), atol=1e-9)
    # the Python API on the same config: the same values, without writing anything
    import mocorecon
    from mocorecon.pipeline import load_config

    cfg = load_config(data / "recon.yaml", overrides={"clock_offset": 12.44})
    before = sorted(p.name for p in data.iterdir())
    api = mocorecon.refine_calibration(cfg, refine="clock_offset")  # a string, as in the config
    X_api, clock_api = api  # unpacks as the values to use
    assert clock_api == pytest.approx(ref["clock_offset_used_s"], abs=1e-9)
    assert np.allclose(X_api, ref["cross_calibration_used"], atol=1e-12)
    assert api.accepted == ref["accepted"] and api.refined["clock_offset_s"] == pytest.approx(
        ref["refined"]["clock_offset_s"], abs=1e-9)
    assert api.model_maps == ref["model_maps"] and api.warnings == side["warnings"]
    assert sorted(p.name for p in data.iterdir()) == before


def test_refine_calibration_api_forms_and_errors(still: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``mocorecon.refine_calibration``: a config (path, dict or ReconConfig) goes through the
    pipeline; arrays go to the engine's function; a config without a log, or an unknown
    parameter, is a one-line error naming the key."""
    import mocorecon
    import mocorecon.refine as MR
    from mocorecon.errors import ConfigError

    # no motion: nothing identifiable, the config's values come back
    X_in = np.loadtxt(still / "xcal.txt")
    res = mocorecon.refine_calibration(str(still / "recon.yaml"))
    X, clock = res
    assert not res.accepted and np.allclose(X, X_in, atol=1e-12) and clock == pytest.approx(12.5, abs=1e-12)
    with pytest.raises(ConfigError, match=r"key 'refine'.*not focus"):
        mocorecon.refine_calibration(still / "recon.yaml", refine=["focus"])
    with pytest.raises(ConfigError, match=r"key 'refine'.*got \[\]"):
        mocorecon.refine_calibration(still / "recon.yaml", refine=[])
    with pytest.raises(ConfigError, match=r"key 'tracking'.*needs a tracking log"):
        mocorecon.refine_calibration({"kspace": str(still / "kspace.h5")})
    # arrays: the engine's function, with the arguments as given
    seen: dict[str, Any] = {}
    monkeypatch.setattr(MR, "refine_calibration", lambda *a, **k: seen.update(args=a, kwargs=k) or "engine")
    y = np.zeros((3, 2, 4), np.complex64)
    assert mocorecon.refine_calibration(y, "k", refine=("clock_offset",)) == "engine"
    assert seen["args"][0] is y and seen["args"][1] == "k" and seen["kwargs"] == {"refine": ("clock_offset",)}


def _clock_only_refinement(tmp_path: Path, capsys: pytest.CaptureFixture[str], motion: str,
                           clock_offset_s: float) -> dict[str, Any]:
    """The sidecar's ``refinement`` of a clock-only refinement of a 32x32x24 scan (4 coils, seed
    1, ``motion`` up to 6 deg / 5 mm; the true clock offset 12.5 s) given ``clock_offset_s``."""
    data = tmp_path / "d"
    simulate(data, matrix=(32, 32, 24), n_coils=4, seed=1, motion=motion, max_rotation_deg=6.0,
             max_translation_mm=5.0)
    out = tmp_path / "o.nii.gz"
    assert main(_recon(data, out, "--refine", "clock_offset", "--clock-offset", str(clock_offset_s))) == 0
    capsys.readouterr()
    return json.loads((tmp_path / "o.json").read_text())["refinement"]


def test_a_clock_only_refinement_of_held_poses_models_the_coils_per_state(tmp_path: Path,
                                                                          capsys: pytest.CaptureFixture[str]) -> None:
    """One instantaneous step at mid-scan (6 deg / 5 mm; the object holds two poses): the clock
    alone, 100 ms off, comes back within 10 ms with one set of maps per motion state. Measured:
    with one set (the dominant pose's, right for a continuous nod) the clock ended 570 ms off."""
    ref = _clock_only_refinement(tmp_path, capsys, "step", 12.4)  # truth: 12.5
    assert ref["model_maps"]["readouts_at_held_poses"] >= 0.98
    assert ref["model_maps"]["coil_mode"] == "states"
    assert ref["refined"]["clock_offset_s"] == pytest.approx(12.5, abs=0.01)
    assert ref["accepted"]


def test_a_clock_under_continuous_motion_is_found_on_the_full_grid(tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    """A smooth move and then a 1 deg step (``moderate``), the clock 150 ms off: the coarse grid
    cannot see the clock and every readout moves with it, and the coarse scan's minima all lie
    near -130 ms (the wrong way). Clocks spread over the bounds, judged on the full grid, and a
    local scan there bring it within 10 ms (before: 249 ms off). Whether it is used is the
    held-out test's call (z 2.8 here: this small scan is kept)."""
    ref = _clock_only_refinement(tmp_path, capsys, "moderate", 12.35)  # truth: 12.5
    scan = ref["clock_search"]
    assert scan["scan_grid"] == "coarse" and scan["candidates_judged"] == "fit per candidate"
    assert len(scan["spread_candidates_s"]) == 11
    c, v = np.array(scan["scan_corrections_s"]), np.array(scan["scan_residuals"])
    assert c[v.argmin()] < 0  # the coarse scan's lowest clock: the wrong way (the truth: +150 ms)
    assert ref["refined"]["clock_offset_s"] == pytest.approx(12.5, abs=0.01)
    used = ref["refined"]["clock_offset_s"] if ref["accepted"] else 12.35
    assert ref["clock_offset_used_s"] == pytest.approx(used)


def test_refinement_finds_a_clock_the_coarse_grid_cannot_see(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    """Three sudden moves whose 0.1 s ramps fall on readouts outside the coarse grid's central
    k-space (24x24x16 at TR 20 ms; so it was at 96^3 on the validation case): at the start the
    clock's curvature on the coarse grid is 0, and before, the refinement found "no identifiable
    direction" and left the clock 100 ms off. The clock is now scanned on the full grid (x fitted
    to the readouts no clock of the scan moves, the others' residual at that x) and judged there."""
    data = tmp_path / "d"
    simulate(data, matrix=(24, 24, 16), tr_s=0.02, n_coils=4, seed=1, motion="sudden", max_rotation_deg=12.0,
             max_translation_mm=8.0, fov_mm=(220.0, 220.0, 220.0))
    out = tmp_path / "o.nii.gz"
    png = tmp_path / "motion.png"
    assert main(_recon(data, out, "--refine", "clock_offset", "--clock-offset", "12.4",
                       "--motion-plot", str(png))) == 0  # truth: 12.5
    capsys.readouterr()
    ref = json.loads((tmp_path / "o.json").read_text())["refinement"]
    assert png.stat().st_size > 0  # accepted: the motion with the refined clock, and dashed with the initial one
    scan = ref["clock_search"]
    assert scan["full_grid_std_units"] < 0.35  # identifiable on the full grid at the scan's choice
    assert abs(scan["best_correction_s"] - 0.1) <= 0.02 + 1e-9
    assert [e["grid"] for e in ref["identifiable"]] == ["full"]
    assert ref["identifiable"][0]["direction"]["clock_offset_s"] == 1.0
    assert ref["accepted"] and ref["refined"]["clock_offset_s"] == pytest.approx(12.5, abs=0.01)


def test_refinement_with_joint_maps_records_them_and_guards_the_result(tmp_path: Path,
                                                                      capsys: pytest.CaptureFixture[str]) -> None:
    """``--refine clock_offset,cross_calibration,coil_maps`` on the validation case's scan at
    16^3 (three sudden moves; X 3 deg / 3 mm and the clock 100 ms off): the maps are estimated
    jointly (their fit residual falls from round to round) and the sidecar says how. The joint
    result replaces the steps' only if it predicts the held-out readouts significantly better,
    each with the maps fitted at it, and never when it lies on a bound. Measured here: the joint
    stage runs X's rotation and translation to their bounds on this coarse grid, and the steps'
    result is kept; its X is on a bound too, so X is left at its start."""
    from mocorecon.io.tracking import write_cross_calibration
    from mocorecon.pipeline import validate as V
    from mocorecon.sim import numerics as nm

    sim = simulate(tmp_path / "d", matrix=(16, 16, 16), **V._SUDDEN)
    e = V.REFINE_ERROR
    err = nm.about(nm.rotation_about(nm.unit(e["axis"]), math.radians(e["rotation_deg"])), np.zeros(3),
                   e["translation_mm"] * nm.unit(e["direction"]))
    write_cross_calibration(tmp_path / "xw.txt", err @ sim.patient_from_device)
    out = tmp_path / "o.nii.gz"
    rc = main(_recon(tmp_path / "d", out, "--refine", "clock_offset,cross_calibration,coil_maps",
                     "--cross-calibration", str(tmp_path / "xw.txt"), "--clock-offset", "12.4"))
    capsys.readouterr()
    assert rc == 0
    ref = json.loads((tmp_path / "o.json").read_text())["refinement"]
    joint = ref["joint_maps"]
    assert "polynomial of order 4" in joint["model"] and joint["states"] >= 2 and joint["box_fraction"] == 0.9
    fits = joint["fit_residuals"]  # two fit rounds at the steps' result, one after each alternation's steps
    assert len(fits) == 4 and fits[1] < fits[0] and fits[-1] < fits[0]
    assert ref["timings_s"]["joint_maps_s"] > 0
    better = joint["held_out_joint_result"] < joint["held_out_steps_result"] * (1 - 1e-3)
    assert joint["used"] == (better and joint["held_out_z"] > 3.0 and not joint["at_bound"])
    # measured: the joint result's rotation and translation at their bounds (5 deg, 5 mm), z 2.7
    assert joint["at_bound"] and not joint["used"]
    kept = joint["steps_result"]
    # the steps' result is kept, and it too has X's rotation on a bound on this coarse grid
    # (measured: -5.0 deg about z): X goes back to its start and the clock alone is tested
    res = ref["residual"]
    path = res["path_result"]
    assert path["rotation_deg"] == kept["rotation_deg"] and path["clock_s"] == kept["clock_s"]
    assert path["translation_mm"] == kept["translation_mm"]
    assert res["at_bound"] and res["reset_to_start"] == ["cross_calibration"]
    assert ref["delta"]["rotation_deg"] == [0.0, 0.0, 0.0] and ref["delta"]["translation_mm"] == [0.0, 0.0, 0.0]
    assert ref["delta"]["clock_s"] == kept["clock_s"]
    assert res["reason"].startswith("cross_calibration left at the start")


def test_resume_rewrites_a_missing_refined_calibration(still: Path, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    from mocorecon.io.outputs import up_to_date
    from mocorecon.pipeline.config import load_config

    out, xr = tmp_path / "o.nii.gz", tmp_path / "x_refined.txt"
    args = ["--refine", "clock_offset", "--refined-calibration-out", str(xr)]
    assert main(_recon(still, out, *args)) == 0
    capsys.readouterr()
    cfg = load_config(still / "recon.yaml", overrides={"output": str(out), "iterations": 8, "refine": "clock_offset",
                                                        "refined_calibration_out": str(xr)})
    assert up_to_date(cfg)[0]
    xr.unlink()
    ok, why = up_to_date(cfg)
    assert not ok and "refined cross-calibration" in why



def test_refinement_of_an_r2_scan_uses_its_acs_lines(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    """R=2 with calibration-only ACS lines, a nodding head and the clock 60 ms off.

    - The maps of the refinement's model come from the ACS lines (with their motion), as the
      main recon's do. They predict the held-out readouts (relative residual 0.33 at the start;
      without the ACS lines 2.7, and no direction was identifiable), and the clock moves
      towards the truth (this scan is too small and slow for the held-out test to accept it: no
      held-out readout moves by a tenth of a voxel).
    - The ACS lines' motion is recomputed with the calibration the recon uses, the same as the
      imaging readouts'. Checked through the motion the recon computes for them."""
    import mocorecon.pipeline.run as run_mod

    sim = simulate(tmp_path / "d", matrix=(24, 24, 12), n_coils=4, seed=2, motion="nod", acceleration=2, acs_lines=12)
    seen: list[tuple[int, float]] = []
    calls: list[tuple[int, bool]] = []
    real_motion, real_recon = run_mod.readout_motion, run_mod.reconstruct_samples

    def motion_spy(times, *args, **kw):  # the readouts and clock offset of every motion computation
        seen.append((len(times), float(kw["clock_offset_s"])))
        return real_motion(times, *args, **kw)

    def recon_spy(*args, **kw):  # the refinement's first recon stops after the coil model
        calls.append((bool(kw.get("maps_only")), kw.get("calibration") is not None))
        return real_recon(*args, **kw)

    monkeypatch.setattr(run_mod, "readout_motion", motion_spy)
    monkeypatch.setattr(run_mod, "reconstruct_samples", recon_spy)
    rc = main(_recon(tmp_path / "d", tmp_path / "o.nii.gz", "--clock-offset", "12.44", "--refine", "clock_offset"))
    capsys.readouterr()
    assert rc == 0
    ref = json.loads((tmp_path / "o.json").read_text())["refinement"]
    assert calls[0] == (True, True) and all(has_cal for _, has_cal in calls)  # the refinement's maps: ACS lines
    assert calls[1][0] is False  # the final recon: an image
    assert ref["residual"]["held_out_before"] < 0.5
    assert len(ref["identifiable"]) == 1  # the clock
    assert abs(ref["refined"]["clock_offset_s"] - 12.5) < 0.5 * abs(12.44 - 12.5)
    used = ref["clock_offset_used_s"]
    raw = read_raw(sim.kspace)
    n_img, n_acs = len(raw.time_s), len(raw.calib_time_s)
    assert 0 < n_acs < n_img
    # imaging readouts and ACS lines with the given clock, then both again with the clock used
    assert [n for n, _ in seen] == [n_img, n_acs, n_img, n_acs]
    assert [c for _, c in seen] == [pytest.approx(12.44)] * 2 + [pytest.approx(used)] * 2


def test_clock_candidates_take_the_minima_and_a_plateau() -> None:
    from mocorecon.refine import clock_candidates

    bumpy = np.array([5, 4, 3, 4, 5, 2, 5, 6, 1.5, 6, 7.0])  # local minima at 2, 5 and 8
    assert clock_candidates(bumpy) == [8, 5, 2]  # lowest first; no plateau beyond the lowest
    assert clock_candidates(bumpy, best=1) == [8]
    flat = np.array([3, 2, 1, 1, 1, 1, 1, 1, 1, 2, 3.0])  # clocks 2..8 cannot be told apart
    got = clock_candidates(flat)
    assert len(set(got)) == len(got) and set(got) <= set(range(2, 9))
    assert {2, 8} <= set(got) and len(got) >= 5  # the plateau's ends and points between them


def test_basin_span_is_the_run_around_the_lowest_value() -> None:
    """The run of scan values around the lowest within 1% of the scan's range above it: a flat
    bottom (what the coarse grid makes of clocks it cannot resolve) spans it, a parabola whose
    neighbouring points lie 4% of the range above does not, and a second basin as low elsewhere
    is not part of it."""
    from mocorecon.refine import basin_span

    flat = np.array([9, 8, 5, 1.0002, 1.0001, 1.0, 1.0003, 1.0002, 4, 9, 9.0])
    assert basin_span(flat) == (3, 7)
    c = np.linspace(-5, 5, 11)
    assert basin_span(1 + c ** 2) == (5, 5)  # the next points lie 1/25 of the range above
    assert basin_span(np.array([1.0, 5, 9, 5, 1.0, 1.0, 9])) == (0, 0)  # ties elsewhere: the first lowest
    assert basin_span(np.full(5, 2.0)) == (0, 4)  # all flat


def _refine_the_validation_error(tmp_path: Path, **spec: Any) -> dict[str, Any]:
    """The validation case's moves (``V._SUDDEN``) at ``spec``'s shape, refined through the CLI from
    its error (X 3 deg / 3 mm, the clock +100 ms): the sidecar's ``refinement`` and the clock's truth."""
    from mocorecon.io.tracking import write_cross_calibration
    from mocorecon.pipeline import validate as V
    from mocorecon.sim import numerics as nm

    sim = simulate(tmp_path / "d", **{**V._SUDDEN, **spec})
    e = V.REFINE_ERROR
    err = nm.about(nm.rotation_about(nm.unit(e["axis"]), math.radians(e["rotation_deg"])), np.zeros(3),
                   e["translation_mm"] * nm.unit(e["direction"]))
    write_cross_calibration(tmp_path / "xw.txt", err @ sim.patient_from_device)
    assert main(_recon(tmp_path / "d", tmp_path / "o.nii.gz", "--refine", "clock_offset,cross_calibration",
                       "--cross-calibration", str(tmp_path / "xw.txt"),
                       "--clock-offset", str(sim.clock_offset_s + e["clock_s"]))) == 0
    ref = json.loads((tmp_path / "o.json").read_text())["refinement"]
    return {**ref, "true_clock_s": sim.clock_offset_s, "given_error_s": e["clock_s"]}


@pytest.mark.parametrize("spec", [
    # non-cubic: the coarse scan flat (within 0.06% of its range) from -200 to -100 ms; before, the
    # full grid judged only -195 and -150 ms of it and the clock ended 23 ms off (the image 1.19 of
    # its target; now 0.6 ms, 0.95)
    {"matrix": (40, 32, 24), "fov_mm": (240.0, 200.0, 160.0)},
    # the seed paper's sagittal slab (left-handed read/phase/slice): the coarse minimum at -212 ms,
    # the truth 0.7% of the scan's range above it; before, rejected with the clock 100 ms off (the
    # image 1.35 of its target; now 1.2 ms, 0.92)
    {"scenario": "paper", "matrix": (32, 32, 28), "fov_mm": (240.0, 240.0, 200.0), "motion": "sudden"},
], ids=["40x32x24", "sagittal"])
def test_the_clocks_of_the_coarse_scans_basin_are_judged_on_the_full_grid(
        spec: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """Every 20 ms step across the coarse scan's basin (within 1% of its range around the lowest)
    and one beside it is judged on the full grid, which resolves it, and the coarse steps hold the
    clock there (docs/refinement.md, "The clock's plateau on the coarse grid")."""
    ref = _refine_the_validation_error(tmp_path, **spec)
    capsys.readouterr()
    scan = ref["clock_search"]
    lo, hi = scan["basin_s"]
    assert hi - lo >= 0.04 - 1e-9 and lo - 0.02 <= -ref["given_error_s"] <= hi + 0.02  # wide, around the truth
    steps = np.arange(lo - scan["step_s"], hi + scan["step_s"] + 1e-9, scan["step_s"])
    judged = np.array(scan["candidates_s"])
    assert all(np.abs(judged - c).min() < 1e-9 for c in steps)  # every step across it and one beside
    assert scan["basin_resolved"] and scan["coarse_steps_hold_clock"]
    assert ref["accepted"] and abs(ref["refined"]["clock_offset_s"] - ref["true_clock_s"]) <= 0.01


_SMALL_N = (8, 8, 6)
_SMALL_R = _SMALL_N[1] * _SMALL_N[2]


def _two_state_problem(gen: torch.Generator, move_from: float, move_to: float, *, data: bool) -> Any:
    """A small refinement problem (:class:`mocorecon.refine._Problem`): two sets of random maps
    (2 coils, grid ``_SMALL_N``, 5 x 5 x 6 mm voxels), random positions inside 80% of the k-space
    box, ``_SMALL_R`` readouts over 1 s, and a log with one move of 8 deg / 3.6 mm between the
    fractions ``move_from`` and ``move_to`` of the scan; random data if ``data`` (else zeros)."""
    from scipy.spatial.transform import Rotation

    from mocorecon.refine import _Problem

    C, N, R, S = 2, _SMALL_N, _SMALL_R, _SMALL_N[0]
    maps = torch.randn(2, C, *N, dtype=torch.complex128, generator=gen)
    dv = torch.tensor([5.0, 5.0, 6.0], dtype=torch.float64)
    k = (torch.rand(R, S, 3, dtype=torch.float64, generator=gen) - 0.5) * 2 * math.pi / dv * 0.8
    times = torch.linspace(0.0, 1.0, R, dtype=torch.float64) + 100.0
    log_t = torch.tensor([80.0, 87.5 + move_from, 87.5 + move_to, 95.0], dtype=torch.float64)
    poses = np.tile(np.eye(4), (4, 1, 1))
    poses[2:, :3, :3] = Rotation.from_rotvec(np.radians(8.0) * np.array([0.0, 0.6, 0.8])).as_matrix()
    poses[2:, :3, 3] = [3.0, 0.0, -2.0]
    y = torch.randn(C, R, S, dtype=torch.complex128, generator=gen) if data else \
        torch.zeros(C, R, S, dtype=torch.complex128)
    return _Problem(y, k, times, PoseLog(log_t, torch.as_tensor(poses)), torch.eye(4, dtype=torch.float64), 12.5,
                    100.0, torch.eye(4, dtype=torch.float64), maps, dv, "finufft", torch.complex128)


def test_one_state_gives_every_readout_the_dominant_states_maps() -> None:
    """The clock candidates' cheaper model: one set of maps, that of the state most readouts
    take, for all of them, on the same box; the problem it came from is left as it was."""
    from mocorecon.motion.states import pose_features

    gen = torch.Generator().manual_seed(5)
    prob = _two_state_problem(gen, 0.7, 0.75, data=False)  # a move 70% in
    N, R, S = _SMALL_N, _SMALL_R, _SMALL_N[0]
    zero = torch.zeros(7, dtype=torch.float64)
    motion = prob.motion(zero)
    # the moved state first: the dominant one (70% of the readouts) is index 1
    prob.state_features = pose_features(torch.stack([motion[-1], motion[0]]), 60.0)
    rows, mask = torch.arange(R), torch.ones(R, S, dtype=torch.bool)
    st = prob.states(zero, rows, mask)
    assert 0.6 < float((st == 1).double().mean()) < 0.8
    one = prob.one_state(zero, rows, mask)
    assert one.maps.shape[0] == 1 and torch.equal(one.maps[0], prob.maps[1]) and one.box is prob.box
    assert (one.states(zero, rows, mask) == 0).all() and prob.maps.shape[0] == 2  # the original unchanged
    x = torch.randn(*N, dtype=torch.complex128, generator=gen)
    om, phi = prob.positions(zero, rows, mask)
    np.testing.assert_allclose(one.predict(x, om, phi, torch.zeros_like(st)).numpy(),
                               prob.predict(x, om, phi, torch.ones_like(st)).numpy(), rtol=1e-12)


def test_fit_residual_and_the_cached_motion_agree_with_the_direct_ones() -> None:
    """The scan, the candidates and the line search take the residual of each fit from its own
    operator (:meth:`_Problem.fit`), and the line search compares it with the autograd one
    (:meth:`_Problem.residual`): the two must agree. The motion is cached for the last theta
    without gradient: a new theta must not get a stale one, and a theta with gradient gets
    its graph."""
    from mocorecon.motion.states import pose_features

    gen = torch.Generator().manual_seed(9)
    prob = _two_state_problem(gen, 0.5, 0.6, data=True)
    R, S = _SMALL_R, _SMALL_N[0]
    a = torch.tensor([0.3, 0.5, -0.2, 0.1, 0.4, 0.0, -0.3], dtype=torch.float64)
    b = torch.tensor([-1.0, 0.0, 0.7, 0.0, 0.0, 0.9, 0.2], dtype=torch.float64)
    prob.state_features = pose_features(torch.stack([prob._motion(a)[0], prob._motion(a)[-1]]), 60.0)
    rows, mask = torch.arange(R), torch.rand(R, S, generator=gen) > 0.2
    st = prob.states(b, rows, mask)
    assert 0 < int(st.sum()) < len(st)  # both states in use
    x, r = prob.fit(b, rows, mask, None, 1e-3, 3)
    assert r == pytest.approx(float(prob.residual(b, x, rows, mask)), rel=1e-6)
    assert 0.0 < r < 1.0
    for theta in (a, b, a):  # each after the other's cached motion
        np.testing.assert_array_equal(prob.motion(theta).numpy(), prob._motion(theta).numpy())
    g = b.clone().requires_grad_(True)
    assert prob.motion(g).requires_grad


def test_positions_skip_the_readouts_without_samples() -> None:
    """:meth:`_Problem.positions` augments only the readouts with samples in the mask (the
    coarse grid keeps about a quarter of them): the positions and phases, and the residual and
    its gradient, are those of the whole set of readouts masked afterwards."""
    from mocorecon.kspace.augmented import augment_kspace

    gen = torch.Generator().manual_seed(12)
    prob = _two_state_problem(gen, 0.5, 0.6, data=True)
    R, S = _SMALL_R, _SMALL_N[0]
    rows = torch.arange(R)
    mask = torch.rand(R, S, generator=gen) > 0.3
    mask[::3] = False  # every third readout without samples
    theta = torch.tensor([0.2, 0.4, -0.3, 0.1, 0.5, -0.2, 0.3], dtype=torch.float64)
    om, phi = prob.positions(theta, rows, mask)
    aug = augment_kspace(prob.k_nom[rows], prob.motion(theta)[rows])
    om_ref = (aug.k_rotated * prob.dv)[mask].T.clamp(-math.pi, math.pi)
    phi_ref = aug.phi[mask] if prob.box is None else aug.phi[mask] + prob.box.phase(om_ref)
    np.testing.assert_array_equal(om.numpy(), om_ref.numpy())
    np.testing.assert_array_equal(phi.numpy(), phi_ref.numpy())
    x = torch.randn(*prob.im_size, dtype=torch.complex128, generator=gen)
    th = theta.clone().requires_grad_(True)
    loss = prob.residual(th, x, rows, mask)
    g, = torch.autograd.grad(loss, th)
    keep = mask.any(1)
    th2 = theta.clone().requires_grad_(True)
    loss2 = prob.residual(th2, x, rows[keep], mask[keep])
    g2, = torch.autograd.grad(loss2, th2)
    assert float(loss.detach()) == pytest.approx(float(loss2.detach()), rel=1e-12)
    np.testing.assert_allclose(g.numpy(), g2.numpy(), rtol=1e-9, atol=1e-15)


def test_joint_maps_recover_scanner_fixed_polynomial_maps_posed_per_state() -> None:
    """``coil_maps``: the maps are scanner-fixed polynomials ``C(u)`` (logical coordinates, mm)
    that each motion state sees at its pose, ``C(B_s r)``. Data made with known such maps
    (evaluated here directly at ``B_s r``) and a known image give them back by the linear
    least-squares fit, at the states' poses at theta; and re-posed at another theta they follow
    that theta's motion."""
    from mocorecon.motion.states import pose_features
    from mocorecon.refine import _PolynomialMaps

    gen = torch.Generator().manual_seed(21)
    prob = _two_state_problem(gen, 0.5, 0.6, data=False)
    R, S = _SMALL_R, _SMALL_N[0]
    theta = torch.tensor([0.3, 0.5, -0.2, 0.1, 0.4, 0.0, -0.3], dtype=torch.float64)
    prob.state_features = pose_features(torch.stack([prob._motion(theta)[0], prob._motion(theta)[-1]]), 60.0)
    rows, mask = torch.arange(R), torch.rand(R, S, generator=gen) > 0.2
    poly = _PolynomialMaps(prob, theta, rows)
    assert len(poly.powers) == 35 and len(poly.reps) == 2

    def true_maps(th: torch.Tensor) -> torch.Tensor:  # (states, 2 coils, *N) at the states' poses
        n = [np.arange(k) - k // 2 for k in _SMALL_N]
        r0 = np.stack(np.meshgrid(*n, indexing="ij"), -1) * np.array([5.0, 5.0, 6.0])  # voxel centres, mm
        out = []
        for B in prob._motion(th)[poly.reps].numpy():
            u = r0 @ B[:3, :3].T + B[:3, 3]  # scanner-frame (logical) positions of the voxels
            c0 = 1.0 + 0.01 * u[..., 0] - 2e-4 * u[..., 1] * u[..., 2] + 1j * 3e-3 * u[..., 2]
            c1 = (0.5 + 4e-3j * u[..., 1]) ** 2 - 1e-7 * u[..., 0] ** 4
            out.append(np.stack([c0, c1]))
        return torch.as_tensor(np.stack(out))

    x = torch.randn(*_SMALL_N, dtype=torch.complex128, generator=gen)
    prob.maps, prob.state_features = true_maps(theta), pose_features(prob._motion(theta)[poly.reps], 60.0)
    st = prob.states(theta, rows, mask)
    assert 0 < int(st.sum()) < len(st)  # both states in use
    y = torch.zeros(2, R, S, dtype=torch.complex128)
    y[:, mask] = prob.predict(x, *prob.positions(theta, rows, mask), st)
    prob.y = y
    poly.fit(theta, x, rows, mask)
    fitted = poly.problem(theta)
    # finufft at 1e-4 and float32 monomials
    np.testing.assert_allclose(fitted.maps.numpy(), true_maps(theta).numpy(), atol=2e-4)
    assert float(fitted.residual(theta, x, rows, mask)) < 1e-6
    other = theta + torch.tensor([0.0, 2.0, 0.0, -1.0, 0.0, 1.0, 0.0], dtype=torch.float64)
    np.testing.assert_allclose(poly.problem(other).maps.numpy(), true_maps(other).numpy(), atol=2e-4)
    # the posed problems are kept for the last two thetas, and dropped by a new fit
    assert poly.problem(theta) is fitted and poly.problem(other.clone()) is poly.problem(other)
    poly.fit(theta, 2 * x, rows, mask)  # the same data, twice the image: half the maps
    np.testing.assert_allclose(poly.problem(theta).maps.numpy(), 0.5 * true_maps(theta).numpy(), atol=2e-4)


def test_preconditioned_fit_converges_to_the_same_solution() -> None:
    """The joint stage's fits run CG with the circulant preconditioner of the operator's Toeplitz
    kernels: it changes the path, not the solution. Both against a dense solve of ``(E^H E +
    lam) x = E^H y`` (the explicit encoding matrix, two motion states)."""
    from mocorecon.motion.states import pose_features

    gen = torch.Generator().manual_seed(17)
    prob = _two_state_problem(gen, 0.4, 0.5, data=True)
    R, S = _SMALL_R, _SMALL_N[0]
    theta = torch.tensor([0.2, -0.4, 0.3, 0.0, 0.5, -0.2, 0.1], dtype=torch.float64)
    prob.state_features = pose_features(torch.stack([prob._motion(theta)[0], prob._motion(theta)[-1]]), 60.0)
    rows, mask = torch.arange(R), torch.rand(R, S, generator=gen) > 0.3
    st = prob.states(theta, rows, mask)
    assert 0 < int(st.sum()) < len(st)
    om, phi = prob.positions(theta, rows, mask)
    grids = torch.meshgrid(*[torch.arange(n, dtype=torch.float64) - n // 2 for n in prob.im_size], indexing="ij")
    u = torch.stack([g.reshape(-1) for g in grids])
    F = torch.exp(-1j * (om.T @ u)) * torch.exp(-1j * phi)[:, None]  # (K, V)
    E = torch.cat([F * prob.maps[st, c].reshape(len(st), -1) for c in range(prob.maps.shape[1])]).numpy()
    yv = prob.y[:, rows][:, mask].reshape(-1).numpy()
    lam_rel = 1e-2
    lam = lam_rel * int(mask.sum())
    exact = np.linalg.solve(E.conj().T @ E + lam * np.eye(E.shape[1]), E.conj().T @ yv)
    for precondition in (False, True):
        x, r = prob.fit(theta, rows, mask, None, lam_rel, 300, precondition=precondition)
        err = np.linalg.norm(x.reshape(-1).numpy() - exact) / np.linalg.norm(exact)
        assert err < 1e-3, (precondition, err)  # finufft at 1e-4
        assert r == pytest.approx(float(np.linalg.norm(E @ exact - yv) ** 2 / np.linalg.norm(yv) ** 2), rel=1e-3)


def _held_out_case(seed: int) -> tuple[Any, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """A small two-state problem with data for the held-out test: (problem, theta0, theta,
    training rows, held-out rows (every 10th), sample mask (95% of the samples))."""
    gen = torch.Generator().manual_seed(seed)
    prob = _two_state_problem(gen, 0.4, 0.5, data=True)
    theta0 = torch.zeros(7, dtype=torch.float64)
    theta = torch.tensor([0.0, 0.5, -0.3, 0.2, 0.4, 0.0, -0.3], dtype=torch.float64)
    rows = torch.arange(_SMALL_R)
    mask = torch.rand(_SMALL_R, _SMALL_N[0], generator=gen) > 0.05
    return prob, theta0, theta, rows[rows % 10 != 5], rows[rows % 10 == 5], mask


def test_held_out_fits_stop_at_the_tolerance(monkeypatch: pytest.MonkeyPatch) -> None:
    """The held-out test's two fits run CG until its relative residual is below
    ``_HELD_OUT_TOLERANCE`` (each converged as far as the other, whatever the sampling), not for
    a fixed count: both end below it before the cap, and with a tolerance no fit reaches they
    run to the cap."""
    import mocorecon.refine as MR

    runs: list[tuple[int, float]] = []
    real_cg = MR.cg

    def recording_cg(*args: Any, **kwargs: Any) -> Any:
        out = real_cg(*args, **kwargs)
        runs.append((out.iterations, float(out.residuals[-1])))
        return out

    monkeypatch.setattr(MR, "cg", recording_cg)
    prob, theta0, theta, train, hold, mask = _held_out_case(23)
    prob.maps = torch.full_like(prob.maps, 1 / math.sqrt(2)) * torch.exp(
        1j * torch.linspace(0, 1, prob.maps.shape[-1], dtype=torch.float64))  # smooth, unit norm
    MR._paired_z(prob, theta0, prob, theta, train, mask[train], hold, mask[hold], 0.1)
    assert len(runs) == 2
    for its, rel in runs:
        assert rel <= MR._HELD_OUT_TOLERANCE and 1 < its < MR._HELD_OUT_ITERATIONS, (its, rel)
    runs.clear()
    monkeypatch.setattr(MR, "_HELD_OUT_TOLERANCE", 1e-12)
    MR._paired_z(prob, theta0, prob, theta, train, mask[train], hold, mask[hold], 0.1)
    assert [its for its, _ in runs] == [MR._HELD_OUT_ITERATIONS] * 2


def test_held_out_statistics_over_two_sets_come_from_one_pair_of_fits(monkeypatch: pytest.MonkeyPatch) -> None:
    """The acceptance test's two sets of held-out readouts (those the change moves, and all of
    them) share one pair of fits; each set's statistic is the paired mean of the log residual
    ratios over its standard error, computed here independently from the per-readout
    residuals of the same two fits."""
    import mocorecon.refine as MR

    runs: list[int] = []
    real_cg = MR.cg

    def counting_cg(*args: Any, **kwargs: Any) -> Any:
        runs.append(1)
        return real_cg(*args, **kwargs)

    monkeypatch.setattr(MR, "cg", counting_cg)
    prob, theta0, theta, train, hold, mask = _held_out_case(5)
    some = np.arange(len(hold)) % 2 == 0
    before, after, ((z_some, n_some), (z_all, n_all)) = MR._paired_zs(
        prob, theta0, prob, theta, train, mask[train], hold, mask[hold], 0.1, [some, None])
    assert len(runs) == 2  # one fit at each theta, for both sets
    assert (n_some, n_all) == (int(some.sum()), len(hold))
    # the same fits, by hand
    fit = {}
    for name, th in (("a", theta0), ("b", theta)):
        x = prob.solve_x(th, train, mask[train], None, 0.1, MR._HELD_OUT_ITERATIONS,
                         precondition=MR._HELD_OUT_PRECONDITION, tolerance=MR._HELD_OUT_TOLERANCE)
        fit[name] = prob.residual_per_readout(th, x, hold, mask[hold]).numpy()
    d = np.log(fit["a"]) - np.log(fit["b"])
    for keep, z in ((some, z_some), (np.ones(len(hold), dtype=bool), z_all)):
        dk = d[keep]
        assert z == pytest.approx(dk.mean() / (dk.std(ddof=1) / math.sqrt(len(dk))), rel=1e-6, abs=1e-9)
    energy = prob.data_energy(hold, mask[hold])
    assert before == pytest.approx(fit["a"].sum() / energy, rel=1e-6)
    assert after == pytest.approx(fit["b"].sum() / energy, rel=1e-6)
    # the single-set form is the same statistic
    assert MR._paired_z(prob, theta0, prob, theta, train, mask[train], hold, mask[hold], 0.1, some)[2:] == \
        pytest.approx((z_some, n_some), rel=1e-6)


@pytest.mark.parametrize(("first_mean", "folds"), [(0.5, 1), (0.15, 4), (0.12, 1), (0.02, 1)])
def test_an_inconclusive_held_out_test_pools_more_folds(first_mean: float, folds: int,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """Fold 1 (readouts 5, 15, ...) decides alone when its z passes or lies below
    ``_MORE_FOLDS_Z``; between the two, ``_HELD_OUT_FOLDS`` folds (other offsets, each x fitted on
    the rest) are pooled: the statistic is the one-sample t of every fold's log residual ratios
    together (scipy), the moved set likewise, judged at 3 + ``_POOLED_Z_MARGIN``."""
    from scipy import stats

    import mocorecon.refine as MR

    R, S = 400, 3
    gen = np.random.default_rng(3)
    calls: list[tuple[np.ndarray, np.ndarray]] = []
    ratios: dict[int, np.ndarray] = {}

    def fake_fold(pa: Any, ta: Any, pb: Any, tb: Any, train: torch.Tensor, m_tr: torch.Tensor, hold: torch.Tensor,
                  m_ho: torch.Tensor, lam: float) -> dict[str, Any]:
        calls.append((train.numpy(), hold.numpy()))
        mean = first_mean if len(calls) == 1 else 0.12
        e = gen.standard_normal(len(hold))
        # log(ra / rb) of each held-out readout, its z exactly mean / (0.4 / sqrt(n))
        d = mean + 0.4 * (e - e.mean()) / e.std(ddof=1)
        ratios[len(calls)] = d
        rb = 1.0 + gen.random(len(hold))
        return {"ra": rb * np.exp(d), "rb": rb, "norm": 10.0, "has": np.ones(len(hold), bool)}

    monkeypatch.setattr(MR, "_held_out_fold", fake_fold)
    monkeypatch.setattr(MR._Problem, "in_band", lambda self, thetas, rows, mask: mask)
    moved = np.arange(R) % 3 == 0
    theta0, theta = torch.zeros(7, dtype=torch.float64), torch.full((7,), 0.1, dtype=torch.float64)
    out = MR._held_out_test(MR._Problem.__new__(MR._Problem), theta0, theta, 10, torch.ones(R, S, dtype=torch.bool),
                            moved, 0.1, 3.0)
    assert out["folds"] == len(calls) == folds
    offsets = [int(h[0]) % 10 for _, h in calls]
    assert offsets == [5, 7, 0, 3][:folds]
    for train, hold in calls:  # every fold: its held-out readouts, x fitted on all the others
        assert (hold % 10 == hold[0] % 10).all() and len(hold) == R // 10
        assert np.array_equal(np.sort(np.concatenate([train, hold])), np.arange(R))
    d = np.concatenate([ratios[i + 1] for i in range(folds)])
    held = np.concatenate([h for _, h in calls])
    assert out["z_all"] == pytest.approx(stats.ttest_1samp(d, 0.0).statistic, rel=1e-9)
    assert out["z_moved"] == pytest.approx(stats.ttest_1samp(d[moved[held]], 0.0).statistic, rel=1e-9)
    assert out["n_all"] == len(d) and out["n_held"] == len(held)
    needed = 3.0 if folds == 1 else 3.0 + MR._POOLED_Z_MARGIN
    assert out["passed"] == (max(out["z_all"], out["z_moved"]) > needed and out["after"] < out["before"] * (1 - 1e-3))
    z1 = stats.ttest_1samp(ratios[1], 0.0).statistic
    if folds > 1:
        assert out["first_fold"]["held_out_z_all"] == pytest.approx(z1, rel=1e-9)
        assert MR._MORE_FOLDS_Z < z1 < 3.0 and out["passed"]  # inconclusive alone, significant pooled
    else:
        assert "first_fold" not in out and (z1 > 3.0 or z1 < MR._MORE_FOLDS_Z)


def test_noise_std_is_the_scatter_of_the_least_squares_estimate() -> None:
    """``_noise_std`` from the refinement's own definitions (the Gauss-Newton curvature of the
    relative residual, :meth:`_Problem.gauss_newton`, and the noise variance per complex sample
    in units of ``||y||^2``) against the Monte Carlo scatter of the least-squares estimate of a
    real parameter in complex Gaussian noise: ``y = a theta + n``."""
    import mocorecon.refine as MR

    gen = np.random.default_rng(7)
    R, S, sigma, theta = 40, 8, 0.3, 0.7
    a = torch.from_numpy(gen.standard_normal((1, R * S)) + 1j * gen.standard_normal((1, R * S))).to(torch.complex128)
    rows, mask = torch.arange(R), torch.ones(R, S, dtype=torch.bool)
    estimates, stds = [], []
    for _ in range(400):
        n = sigma / math.sqrt(2) * (gen.standard_normal(R * S) + 1j * gen.standard_normal(R * S))
        y = a[0] * theta + torch.from_numpy(n)
        prob = MR._Problem.__new__(MR._Problem)
        prob.y = y.reshape(1, R, S)
        est = float((a[0].conj() @ y).real / (a[0].abs() ** 2).sum())
        H = prob.gauss_newton(a[None], rows, mask)[0, 0]  # J = d(a theta)/d theta = a: (f, C, K)
        sigma2 = float(((y - a[0] * est).abs() ** 2).sum() / (y.abs() ** 2).sum()) / (R * S)
        estimates.append(est)
        stds.append(float(MR._noise_std(sigma2, H)))
    assert np.std(estimates) == pytest.approx(np.mean(stds), rel=0.1)
    assert np.mean(stds) == pytest.approx(sigma / math.sqrt(2 * float((a.abs() ** 2).sum())), rel=0.02)


def test_scan_vertex_is_the_parabolas_minimum_between_the_neighbours() -> None:
    from mocorecon.refine import scan_vertex

    c = np.array([-0.4, -0.2, 0.0, 0.1, 0.3])  # unequal spacing
    v = 2.0 + 3.0 * (c - 0.037) ** 2
    assert scan_vertex(c, v, 2) == pytest.approx(0.037, abs=1e-12)  # exact for a parabola
    assert scan_vertex(c, v, 0) == c[0] and scan_vertex(c, v, 4) == c[4]  # the ends stay
    flat = np.array([1.0, 1.0, 1.0, 1.0, 2.0])
    assert scan_vertex(c, flat, 2) == c[2]  # a plateau: no vertex
    steep = np.array([5.0, 1.0, 1.0 + 1e-12, 3.0, 4.0])  # nearly a plateau to the right
    assert c[1] <= scan_vertex(c, steep, 1) <= c[2]
    assert scan_vertex(c, -v, 2) == c[2]  # a maximum is not refined


def test_in_band_keeps_the_samples_whose_moved_positions_stay_inside_the_grid() -> None:
    """The refinement's samples of a stage: those whose positions at theta, ``R^T k`` of each
    readout's rotation ``R``, stay inside the grid's box ``|k dv| <= pi`` (the recon's rule) with
    the refinement's slack; the grid cannot represent the others. Checked against scipy's
    rotation of the nominal positions."""
    from scipy.spatial.transform import Rotation

    from mocorecon.refine import _BAND_SLACK, _Problem

    gen = torch.Generator().manual_seed(11)
    C, N = 1, (8, 8, 6)
    R, S = N[1] * N[2], 32
    dv = torch.tensor([5.0, 5.0, 6.0], dtype=torch.float64)
    k = (torch.rand(R, S, 3, dtype=torch.float64, generator=gen) - 0.5) * 2 * math.pi / dv * 0.98
    times = torch.linspace(0.0, 1.0, R, dtype=torch.float64) + 100.0
    log_t = torch.tensor([80.0, 87.5 + 0.7, 87.5 + 0.7001, 95.0], dtype=torch.float64)  # a step 70% in
    rot = Rotation.from_rotvec(np.radians(15.0) * np.array([0.36, 0.48, 0.8]))
    poses = np.tile(np.eye(4), (4, 1, 1))
    poses[2:, :3, :3] = rot.as_matrix()
    poses[2:, :3, 3] = [3.0, 0.0, -2.0]
    eye = torch.eye(4, dtype=torch.float64)
    prob = _Problem(torch.zeros(C, R, S, dtype=torch.complex128), k, times, PoseLog(log_t, torch.as_tensor(poses)),
                    eye, 12.5, 100.0, eye, torch.ones(C, *N, dtype=torch.complex128), dv, "finufft",
                    torch.complex128)
    rows = torch.arange(R)
    mask = torch.rand(R, S, generator=gen) > 0.2
    got = prob.in_band([torch.zeros(7, dtype=torch.float64)], rows, mask).numpy()
    moved = (times > 100.7001).numpy()
    k_np = k.numpy()
    k_moved = rot.inv().apply(k_np.reshape(-1, 3)).reshape(R, S, 3)  # R^T k
    at = np.where(moved[:, None, None], k_moved, k_np)
    expected = mask.numpy() & (np.abs(at * dv.numpy()) <= math.pi * (1 + _BAND_SLACK)).all(-1)
    assert moved.mean() == pytest.approx(0.3, abs=0.05)
    assert (~expected & mask.numpy()).sum() > 30  # the rotation takes corners out of the box
    np.testing.assert_array_equal(got, expected)


def test_held_out_reach_counts_the_readouts_a_change_within_the_bounds_moves() -> None:
    """A direction is refined only if a change along it within the bounds moves at least 2
    held-out readouts by a tenth of a voxel (:func:`mocorecon.refine._held_out_reach`). One
    move of 8 deg about the axis (0, 0.6, 0.8) halfway through the scan: X's translation along
    that axis leaves every motion as it is (it enters only through ``(I - R) t``); across it,
    the 5 mm bound moves each readout after the move by ``|(I - R) t|`` = 0.70 mm (above a
    tenth of the 5 mm voxel) and none before it."""
    from scipy.spatial.transform import Rotation

    from mocorecon.refine import _held_out_reach

    gen = torch.Generator().manual_seed(3)
    prob = _two_state_problem(gen, 0.5, 0.6, data=False)
    R = _SMALL_R
    rows = torch.arange(R)
    hold = rows[rows % 10 == 5]
    zero = torch.zeros(7, dtype=torch.float64)
    bounds = np.array([50.0, 5.0, 5.0, 5.0, 5.0, 5.0, 5.0])
    dv = prob.dv
    axis = np.array([0.0, 0.6, 0.8])
    assert _held_out_reach(prob, zero, hold, [4, 5, 6], axis, bounds, dv) == 0
    Rm = Rotation.from_rotvec(np.radians(8.0) * axis).as_matrix()
    across = np.array([1.0, 0.0, 0.0])
    assert np.linalg.norm((np.eye(3) - Rm) @ (5.0 * across)) == pytest.approx(0.70, abs=0.01)
    t = (torch.linspace(0.0, 1.0, R, dtype=torch.float64))[hold].numpy()
    after, during = int((t >= 0.6).sum()), int(((t > 0.5) & (t < 0.6)).sum())
    n = _held_out_reach(prob, zero, hold, [4, 5, 6], across, bounds, dv)
    assert after >= 2 and after <= n <= after + during
    # the clock: +-0.5 s moves the readouts near the move, within half a second of it
    n_clock = _held_out_reach(prob, zero, hold, [0], np.array([1.0]), bounds, dv)
    assert int(((t > 0.5) & (t < 0.6)).sum()) <= n_clock and n_clock >= 2
    assert _held_out_reach(prob, zero, hold, [4, 5, 6], np.zeros(3), bounds, dv) == 0


def test_anchored_scan_needs_readouts_no_clock_moves() -> None:
    """The full grid's clock scan fits ``x`` to the readouts that no clock of the scan moves. A
    move over 5% of the scan and clocks within 50 ms leave most of them (a scan function);
    clocks within 0.5 s move 94% of them, too few are left (None: the coarse grid's scan runs
    instead; on the outside data's drift none was left, ``x`` was fitted to nothing and the scan
    ran to its bound)."""
    from mocorecon.refine import _anchored_scan

    R, S = _SMALL_R, _SMALL_N[0]
    rows, zero = torch.arange(R), torch.zeros(7, dtype=torch.float64)
    mask = torch.ones(R, S, dtype=torch.bool)
    clocks = np.linspace(-5.0, 5.0, 11)  # +-50 ms
    short = _two_state_problem(torch.Generator().manual_seed(1), 0.45, 0.5, data=True)
    anchored = _anchored_scan(short, zero, rows, mask, clocks, 1e-3, short.dv)
    assert anchored is not None and math.isfinite(anchored[0](0.0))
    assert anchored[1].shape == short.im_size
    assert _anchored_scan(short, zero, rows, mask, 10 * clocks, 1e-3, short.dv) is None


def test_anchored_judge_picks_the_clock_the_data_were_made_with() -> None:
    """The clock candidates are judged anchored: ``x`` fitted once to the readouts no candidate
    moves, then each candidate's residual of the others at that ``x``. On data made by the model
    itself at a clock 30 ms from the start (one move over 5% of the scan), the residual is lowest
    at that clock, well below that of the candidates 50 ms before it, 20 ms after it and the start."""
    from mocorecon.refine import _anchored_scan

    R, S = _SMALL_R, _SMALL_N[0]
    gen = torch.Generator().manual_seed(3)
    prob = _two_state_problem(gen, 0.45, 0.5, data=False)
    rows, zero = torch.arange(R), torch.zeros(7, dtype=torch.float64)
    mask = torch.ones(R, S, dtype=torch.bool)
    true = zero.clone()
    true[0] = 3.0  # 30 ms
    x_true = torch.randn(*_SMALL_N, dtype=torch.complex128, generator=gen)
    om, phi = prob.positions(true, rows, mask)
    prob.y = prob.predict(x_true, om, phi, prob.states(true, rows, mask)).reshape(-1, R, S)
    candidates = np.array([-2.0, 0.0, 3.0, 5.0])
    anchored = _anchored_scan(prob, zero, rows, mask, candidates, 1e-9, prob.dv)
    assert anchored is not None
    scan, x = anchored
    values = [scan(float(c)) for c in candidates]
    assert int(np.argmin(values)) == 2 and values[2] < 0.5 * min(values[:2] + values[3:])
    assert x.shape == prob.im_size


@pytest.mark.parametrize("extent", [0.8, 1.0])
def test_jacobian_matches_differences_of_an_explicit_dft(extent: float, monkeypatch: pytest.MonkeyPatch) -> None:
    """``d E(theta) x / d theta`` (the NUFFT's derivative in the positions times the geometry's)
    against central differences of the same model written as an explicit DFT (complex128),
    with two motion states' maps, a solve box smaller than the grid and the readouts of a
    tilting log, for all 7 parameters (the NUFFTs at 1e-10, not the predictions' 1e-4). With the
    whole k-space box (``extent`` 1), some rotated samples leave it and are held on its edge:
    their positions do not move there."""
    import mocorecon.refine as refine
    from mocorecon.refine import _Problem

    monkeypatch.setattr(refine, "_PREDICT_EPS", 1e-10)
    gen = torch.Generator().manual_seed(5)
    N, C, R, S = (10, 8, 6), 2, 12, 8
    maps = torch.zeros(2, C, *N, dtype=torch.complex128)
    maps[:, :, 2:8] = torch.randn(2, C, 6, *N[1:], dtype=torch.complex128, generator=gen)  # a box of 6 along x
    dv = torch.tensor([2.0, 2.5, 3.0], dtype=torch.float64)
    ky, kz = torch.meshgrid(torch.arange(4) - 2, torch.arange(3) - 1, indexing="ij")
    k = torch.zeros(R, S, 3, dtype=torch.float64)
    k[..., 0] = ((torch.arange(S) - S // 2) * 2 * math.pi / (S * dv[0]))[None]
    k[..., 1] = (ky.reshape(-1, 1) * 2 * math.pi / (N[1] * dv[1])).expand(R, S)
    k[..., 2] = (kz.reshape(-1, 1) * 2 * math.pi / (N[2] * dv[2])).expand(R, S)
    k = k * extent  # 0.8: inside the k-space box at every pose below
    times = torch.linspace(0.0, 1.1, R, dtype=torch.float64) + 100.0
    log, X0 = _tilting_log(8.0, [3.0, -2.0, 4.0])
    y = torch.zeros(C, R, S, dtype=torch.complex128)
    theta = torch.tensor([1.5, 0.7, -0.4, 0.9, 0.5, -1.2, 0.8], dtype=torch.float64)  # 15 ms, deg, mm

    def problem(poses: torch.Tensor | None) -> _Problem:
        return _Problem(y, k, times, log, X0, 12.5, 100.0, torch.eye(4, dtype=torch.float64), maps, dv, "finufft",
                        torch.complex128, state_poses=poses)

    with torch.no_grad():  # two states: the first readout's pose and the last one's
        prob = problem(problem(None).motion(theta)[[0, -1]])
    assert prob.box is not None and prob.im_size == (6, 8, 6)
    x = torch.randn(*prob.im_size, dtype=torch.complex128, generator=gen)
    rows = torch.arange(R)
    mask = torch.ones(R, S, dtype=torch.bool)
    mask[0, :3] = False
    mask[1] = False  # a readout without samples (:meth:`_Problem.positions` skips it)
    st = prob.states(theta, rows, mask)
    assert len(torch.unique(st)) == 2
    edge = int((prob.positions(theta, rows, mask)[0].abs() >= math.pi).sum())
    assert (edge > 0) == (extent == 1.0), edge
    grids = torch.meshgrid(*[torch.arange(n, dtype=torch.float64) - n // 2 for n in prob.im_size], indexing="ij")
    u = torch.stack([g.reshape(-1) for g in grids])  # (3, V) voxels, the box's centre at 0

    def dft(th: torch.Tensor) -> torch.Tensor:  # (C, K): the model, each sample with its state's maps
        om, phi = prob.positions(th, rows, mask)
        F = torch.exp(-1j * (om.T @ u)) * torch.exp(-1j * phi)[:, None]  # (K, V)
        cx = (prob.maps * x).reshape(2, C, -1)[:, :, None, :]  # (states, C, 1, V)
        return (F[None, None] * cx).sum(-1).gather(0, st[None, None].expand(1, C, -1))[0]

    with torch.no_grad():
        J = prob.jacobian(theta, x, rows, mask, list(range(7)))
        h = 1e-3
        for i in range(7):
            e = torch.zeros(7, dtype=torch.float64)
            e[i] = h
            ref = (dft(theta + e) - dft(theta - e)) / (2 * h)
            assert float(ref.norm()) > 0
            # (measured: 1e-10 for the translation, 7e-9 for the clock, 1.3e-7 for the rotation:
            # the geometry's central differences; finite differences of the NUFFT's predictions at
            # their tolerance 1e-4 in complex64 are 2e-3 to 5e-3 off on the validation case)
            assert float((J[i] - ref).norm()) < 1e-6 * float(ref.norm()), i
