"""Non-Cartesian ISMRMRD (issue "Real inputs", part 2): stored trajectories, their units,
2D spiral, stack-of-stars and a 3D golden-angle kooshball with motion.

Truths: closed-form phantom k-space at arbitrary k (mocorecon.sim.phantom), the band-limited
truth of the same phantom, and the trajectory formula of DESIGN section 3 written out here.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
import torch

from mocorecon.io.ismrmrd import read_ismrmrd, write_ismrmrd
from mocorecon.io.rawdata import RawData
from mocorecon.kspace.trajectory import trajectory_kspace
from mocorecon.pipeline.run import reconstruct
from mocorecon.pipeline.validate import nrmse, support_centroid_mm
from mocorecon.sim import phantom as ph
from mocorecon.sim.simulate import bandlimited_truth, simulate

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")


def test_trajectory_units() -> None:
    """cycles per FOV: k = 2 pi traj / FOV; normalized [-0.5, 0.5] files are scaled by the
    matrix first; auto tells them apart by max |traj| <= 0.5."""
    rng = np.random.default_rng(0)
    mat, fov = np.array([32, 24, 16]), np.array([220.0, 200.0, 160.0])
    cyc = rng.uniform(-0.5, 0.5, (5, 7, 3)) * mat
    k_true = 2 * math.pi * cyc / fov
    k1, u1 = trajectory_kspace(cyc, mat, fov)
    k2, u2 = trajectory_kspace(cyc / mat, mat, fov)
    k3, u3 = trajectory_kspace(cyc / mat, mat, fov, units="cycles_per_fov")
    assert (u1, u2, u3) == ("cycles_per_fov", "normalized", "cycles_per_fov")
    np.testing.assert_allclose(k1.numpy(), k_true, rtol=1e-12)
    np.testing.assert_allclose(k2.numpy(), k_true, rtol=1e-12)
    np.testing.assert_allclose(k3.numpy(), k_true / mat, rtol=1e-12)
    # stack-of-stars: 2D traj in-plane, kspace_encode_step_2 through-plane
    e2 = np.arange(5)
    k4, _ = trajectory_kspace(cyc[..., :2], mat, fov, e2=e2, center_e2=2)
    np.testing.assert_allclose(k4[..., 2].numpy(), (2 * math.pi * (e2 - 2) / fov[2])[:, None] * np.ones(7))


def _spiral(N: int, interleaves: int, samples: int) -> np.ndarray:
    """Archimedean interleaved spiral in cycles per FOV (R, S, 2), Nyquist-spaced turns."""
    t = np.linspace(0.0, 1.0, samples)
    turns = (N / 2) / interleaves
    arms = []
    for i in range(interleaves):
        r = (N / 2) * t
        a = 2 * math.pi * turns * t + 2 * math.pi * i / interleaves
        arms.append(np.stack([r * np.cos(a), r * np.sin(a)], -1))
    return np.stack(arms)


def _raw2d(path: Path, traj: np.ndarray, N: int, fov: float, C: int = 4, trajectory: str = "spiral",
           e2: np.ndarray | None = None, nz: int = 1, fovz: float = 5.0) -> tuple[Path, list, np.ndarray]:
    """An ISMRMRD file with closed-form k-space of a phantom at the stored trajectory."""
    dv = fov / N
    k = 2 * math.pi * traj / fov
    if nz == 1:
        objs = ph.shepp_logan_2d((fov, fov)) + [ph.Ellipse((40.0, -25.0), (10.0, 5.0), 0.3, 0.5)]
        coils = ph.CoilBasis.birdcage_like(C, (fov, fov), 2, seed=2)
        y = ph.kspace_with_coils(torch.from_numpy(k), objs, coils).permute(1, 0, 2).numpy() / dv**2
        truth = bandlimited_truth(objs, (N, N), (dv, dv))
        enc = np.array([N, N, 1])
        fovs = np.array([fov, fov, fovz])
    else:
        objs = ph.shepp_logan_3d((fov, fov, fovz))
        coils = ph.CoilBasis.birdcage_like(C, (fov, fov, fovz), 3, seed=2, order=1)
        kz = 2 * math.pi * (e2 - nz // 2) / fovz
        k3 = np.concatenate([k, np.broadcast_to(kz[:, None, None], (*k.shape[:2], 1))], -1)
        dvz = fovz / nz
        y = ph.kspace_with_coils(torch.from_numpy(k3), objs, coils).permute(1, 0, 2).numpy() / (dv**2 * dvz)
        truth = bandlimited_truth(objs, (N, N, nz), (dv, dv, dvz))
        enc = np.array([N, N, nz])
        fovs = np.array([fov, fov, fovz])
    R, S = traj.shape[:2]
    raw = RawData(kspace=y.astype(np.complex64), e1=np.arange(R), e2=np.zeros(R, np.int64) if e2 is None else e2,
                  slice=np.zeros(R, np.int64), time_s=36000.0 + 0.01 * np.arange(R),
                  center_sample=np.zeros(R, np.int64), read_dir=(1.0, 0.0, 0.0), phase_dir=(0.0, 1.0, 0.0),
                  slice_dir=(0.0, 0.0, 1.0), position=(0.0, 0.0, 0.0), encoded_matrix=enc, encoded_fov_mm=fovs,
                  recon_matrix=enc, recon_fov_mm=fovs, center_e1=0, center_e2=0 if e2 is None else nz // 2,
                  e1_limits=(0, R - 1), e2_limits=(0, 0 if e2 is None else nz - 1), trajectory=trajectory,
                  traj=traj.astype(np.float32), vendor="test", patient_position="HFS")
    return write_ismrmrd(path, raw), objs, truth


def test_2d_spiral_against_the_closed_form(tmp_path: Path) -> None:
    N, fov = 32, 220.0
    traj = _spiral(N, 12, 400)
    path, _, truth = _raw2d(tmp_path / "spiral.h5", traj, N, fov)
    raw = read_ismrmrd(str(path))
    assert raw.trajectory == "spiral" and raw.traj.shape == (12, 400, 2)
    res = reconstruct({"kspace": str(path), "lambda": 0.1, "iterations": 20})
    img = res.image.numpy()[:, :, 0] if res.image.ndim == 3 else res.image.numpy()
    assert nrmse(img, truth) < 0.25
    assert nrmse(img, truth) < 0.5 * min(nrmse(img[::-1], truth), nrmse(img.T, truth))
    assert any("spiral trajectory, traj read as cycles_per_fov" in w for w in res.stats["warnings"])


def test_normalized_units_give_the_same_image(tmp_path: Path) -> None:
    N, fov = 24, 220.0
    traj = _spiral(N, 10, 300)
    p1, _, _ = _raw2d(tmp_path / "cyc.h5", traj, N, fov)
    raw = read_ismrmrd(str(p1))
    import dataclasses

    p2 = write_ismrmrd(tmp_path / "norm.h5", dataclasses.replace(raw, traj=(raw.traj / N).astype(np.float32)))
    a = reconstruct({"kspace": str(p1), "lambda": 0.1, "iterations": 10}).image
    b = reconstruct({"kspace": str(p2), "lambda": 0.1, "iterations": 10})
    assert float((b.image - a).abs().norm() / a.abs().norm()) < 1e-4
    assert any("normalized (auto" in w for w in b.stats["warnings"])


def test_stack_of_stars_against_the_closed_form(tmp_path: Path) -> None:
    N, fov, nz, fovz = 24, 220.0, 8, 80.0
    n_spokes = 40
    ang = np.arange(n_spokes) * math.pi * (3 - math.sqrt(5)) / 1  # golden-angle (111.25 deg) increments
    r = np.arange(-N, N) / 2.0  # twice oversampled along the spoke, cycles per FOV
    spokes = np.stack([np.outer(np.cos(ang), r), np.outer(np.sin(ang), r)], -1)  # (spokes, 2N, 2)
    traj = np.tile(spokes, (nz, 1, 1))
    e2 = np.repeat(np.arange(nz), n_spokes)
    path, _, truth = _raw2d(tmp_path / "sos.h5", traj, N, fov, e2=e2, nz=nz, fovz=fovz, trajectory="radial")
    res = reconstruct({"kspace": str(path), "lambda": 0.1, "iterations": 20})
    img = res.image.numpy()
    assert img.shape == (N, N, nz)
    assert nrmse(img, truth) < 0.3
    assert nrmse(img, truth) < 0.6 * nrmse(img[:, :, ::-1], truth)


def test_kooshball_motion_correction(tmp_path: Path) -> None:
    """simulate --trajectory radial: golden-angle 3D radial with motion, corrected close to the
    motion-free recon and clearly better than uncorrected."""
    sim = simulate(tmp_path, trajectory="radial", matrix=(16, 16, 16), fov_mm=(220.0, 220.0, 220.0), n_coils=4,
                   motion="moderate", max_rotation_deg=8.0, max_translation_mm=6.0)
    raw = read_ismrmrd(str(sim.kspace))
    assert raw.trajectory == "radial" and raw.traj.shape[1:] == (32, 3)
    assert raw.traj.shape[0] == round(math.pi / 2 * 16**2)
    kw = {"iterations": 15}  # lambda: auto (0.2 for density-compensated samples)
    out = {}
    for name, cfg in (("mf", sim.static_config), ("un", sim.uncorrected_config), ("mc", sim.config)):
        reconstruct({**_cfg(cfg), **kw, "output": str(tmp_path / f"{name}.nii.gz")}, write=True)
        out[name] = nib.load(str(tmp_path / f"{name}.nii.gz"))
    solver = json.loads((tmp_path / "mc.json").read_text())["solver"][0]
    assert solver["lambda"] == 0.2 and solver["density_compensation"] == "ramp (|k|^2 x the spokes' solid angle shares)"
    mf, un, mc = (np.abs(np.asarray(out[k].dataobj)) for k in ("mf", "un", "mc"))
    e_mc, e_un = nrmse(mc, mf), nrmse(un, mf)
    assert e_mc < 0.06
    assert e_un > 3 * e_mc
    c = np.linalg.norm(support_centroid_mm(mc, out["mc"].affine) - support_centroid_mm(mf, out["mf"].affine))
    assert c < 0.75


def _cfg(path: Path) -> dict:
    from mocorecon.pipeline.validate import _config_dict

    return _config_dict(Path(path))
