"""End to end: the ``mocorecon recon`` CLI against BART ``ecalib`` + ``pics`` on the same data.

The data come from mocorecon's independent simulator (``mocorecon.sim``: closed-form ellipsoid
k-space, scanner-fixed coils, an oblique slab, 2x readout oversampling, noise readouts, a csv
camera log with a cross-calibration and a clock offset) with moderate intra-scan motion
(a smooth rotation up to 6 deg about an oblique axis with 5 mm of translation, then a small step).

- ``cli_s``: the wall time of ``mocorecon recon recon.yaml --iterations 100`` (the default cap:
  the stopping rule decides) in a subprocess, as a user runs it
  (reading, whitening, coil maps, the motion model, CG with the default stopping rule, writing).
- BART (Debian ``bart``): ``ecalib -m1 -r 24`` on the zero-filled Cartesian k-space, then
  ``pics -l2 0.001 -i 30`` on the same samples with the motion applied by hand (each sample's
  rotated position as a trajectory, its translation phase demodulated), i.e. BART's solver
  given mocorecon's motion model. Both are timed as subprocesses; the data conversion is not.
- time to BART's NRMSE: the CLI capped at 1, 2, ... iterations (``--iterations k
  --image-tolerance 0``) until its NRMSE against the truth is at most BART's, timed the same way.
- ``floor_iter_s``: C x (FFT + IFFT) on the 2x grid of the solve grid (the encoded FOV: twice
  the matrix along the readout), timed in this process: what one Toeplitz CG iteration on the
  whole solve grid cannot beat. CG runs on the maps' support box (``solve_box`` in the sidecar,
  about half the readout axis here), so it can; ``floor_box_iter_s`` is the same floor on that
  box, the overhead's measure.

NRMSE: least-squares-scaled, against the analytic truth, inside ``|truth| > 1%`` (the
validation suite's metric). BART's image is matched to the truth over the axis mirrors
(``i -> N-1-i`` and ``i -> -i mod N``: its FFT sign convention may mirror the image) before
scoring, the best match counting.

    python scripts/bench_cli.py [--size 64] [--coils 8] [--no-bart] [--json out.json]
"""

from __future__ import annotations

import argparse
import itertools
import json
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from bart_cfl import readcfl, writecfl

from mocorecon.memory import tune_allocator


def _fft_floor(n_coils: int, grid: tuple[int, ...]) -> float:
    tune_allocator()  # malloc as the CLI sets it (freed FFT buffers kept for reuse)
    x = torch.randn(n_coils, *(2 * n for n in grid), dtype=torch.complex64)
    dims = (-3, -2, -1)
    torch.fft.ifftn(torch.fft.fftn(x, dim=dims), dim=dims)
    best = float("inf")
    for _ in range(3):
        t = time.perf_counter()
        torch.fft.ifftn(torch.fft.fftn(x, dim=dims), dim=dims)
        best = min(best, time.perf_counter() - t)
    return best


def _bart_inputs(config: Path) -> dict:
    """Whitened samples (R, C, S), the rotated positions ``k_rot`` (R, S, 3; rad/mm, logical frame)
    and translation phases ``phi`` (R, S; rad, applied as exp(-i phi)) of every sample, computed
    with mocorecon's own readers and frame chain (the motion BART is given)."""
    from mocorecon.geometry import slice_matrix
    from mocorecon.geometry.frames import patient_to_logical_motion
    from mocorecon.io.detect import read_raw
    from mocorecon.kspace import augment_kspace, cartesian_kspace
    from mocorecon.motion.readout_motion import readout_motion
    from mocorecon.pipeline import run
    from mocorecon.pipeline.config import load_config

    cfg = load_config(config)
    raw = read_raw(str(cfg.kspace), tick_s=cfg.tick, kspace_sign=cfg.kspace_sign)
    kspace, _, _ = run._prewhiten(raw)
    log = run._read_log(cfg)
    X = run.cross_calibration_for(cfg, raw, log.format)
    motion = readout_motion(raw.time_s, log.times_s, log.poses, X, clock_offset_s=cfg.clock_offset,
                            reference_time_s=cfg.reference_time, out_of_range=cfg.out_of_range)
    S0 = slice_matrix(*run._slice_geometry(raw, None, str(cfg.kspace)))
    B = patient_to_logical_motion(S0, motion.patient)
    grid, dv, matrix = run._grid(raw, 3)
    k = cartesian_kspace(raw.n_samples, raw.center_sample, raw.e1, raw.e2, raw.center_e1, raw.center_e2,
                         raw.encoded_fov_mm)[..., :3]
    aug = augment_kspace(k, B)
    return {"raw": raw, "kspace": kspace, "k_rot": aug.k_rotated.numpy(), "phi": aug.phi.numpy(), "grid": grid,
            "dv": np.asarray(dv), "matrix": matrix}


def run_bart(config: Path, iterations: int, lam: float) -> dict:
    exe = shutil.which("bart")
    if exe is None:
        return {}
    d = _bart_inputs(config)
    raw, y = d["raw"], d["kspace"]  # (R, C, S)
    nx, ny, nz = raw.n_samples, int(raw.encoded_matrix[1]), int(raw.encoded_matrix[2])
    out: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        ks = np.zeros((nx, ny, nz, raw.n_coils), np.complex64)
        ks[:, raw.e1, raw.e2, :] = y.transpose(2, 0, 1)
        writecfl(f"{tmp}/ks", ks)
        t = time.perf_counter()
        subprocess.run([exe, "ecalib", "-m1", "-r", "24", f"{tmp}/ks", f"{tmp}/sens"], check=True,
                       capture_output=True)
        out["bart_ecalib_s"] = time.perf_counter() - t
        grid = np.asarray(d["grid"])
        traj = (d["k_rot"] * d["dv"] * grid / (2 * np.pi)).reshape(-1, 3).T  # grid units
        inside = (np.abs(traj) <= grid[:, None] / 2 - 0.5).all(0)
        data = (y.transpose(1, 0, 2).reshape(raw.n_coils, -1) * np.exp(1j * d["phi"].reshape(-1)))[:, inside]
        K = int(inside.sum())
        writecfl(f"{tmp}/traj", traj[:, inside].reshape(3, K, 1))
        writecfl(f"{tmp}/data", data.T.reshape(1, K, 1, raw.n_coils))
        t = time.perf_counter()
        subprocess.run([exe, "pics", "-l2", "-r", f"{lam:g}", "-i", str(iterations), "-t", f"{tmp}/traj",
                        f"{tmp}/data", f"{tmp}/sens", f"{tmp}/img"], check=True, capture_output=True)
        out["bart_pics_s"] = time.perf_counter() - t
        img = readcfl(f"{tmp}/img").reshape(nx, ny, nz)
    m = d["matrix"]
    lo = [(g - n) // 2 for g, n in zip(img.shape, m)]
    out["image"] = img[lo[0]:lo[0] + m[0], lo[1]:lo[1] + m[1], lo[2]:lo[2] + m[2]]
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--coils", type=int, default=8)
    ap.add_argument("--bart-iterations", type=int, default=30)
    ap.add_argument("--no-bart", action="store_true")
    ap.add_argument("--keep", type=Path, default=None,
                    help="keep the data and images here (a simulation already there is reused)")
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)

    import nibabel as nib

    from mocorecon.pipeline.validate import nrmse
    from mocorecon.sim.simulate import simulate

    N, C = args.size, args.coils
    work = Path(tempfile.mkdtemp(prefix="mocorecon_bench_cli_")) if args.keep is None else args.keep
    work.mkdir(parents=True, exist_ok=True)
    print(f"# bench_cli: {N}^3, {C} coils, moderate motion, {torch.get_num_threads()} threads; data in {work}",
          flush=True)
    config, truth_path = work / "recon.yaml", work / "truth.nii.gz"
    if not (config.exists() and truth_path.exists()):  # --keep DIR reuses a simulation there
        t = time.perf_counter()
        simulate(work, matrix=(N, N, N), n_coils=C, motion="moderate", max_rotation_deg=6.0,
                 max_translation_mm=5.0, seed=0)
        print(f"# simulated in {time.perf_counter() - t:.1f} s", flush=True)
    truth = np.abs(np.asarray(nib.load(str(truth_path)).dataobj)).astype(np.float64)
    exe = [sys.executable, "-c", "import sys; from mocorecon.cli.main import main; sys.exit(main())"]
    out = work / "moco.nii.gz"
    t = time.perf_counter()
    # the defaults decide when CG stops (the simulator's config caps it at 15 iterations)
    subprocess.run([*exe, "recon", str(config), "--out", str(out), "-q", "--iterations", "100"], check=True)
    res: dict = {"size": N, "coils": C, "threads": torch.get_num_threads(), "cli_s": time.perf_counter() - t}
    side = json.loads(out.with_suffix("").with_suffix(".json").read_text())
    res["cli_iterations"] = int(side["solver"][0]["iterations"])
    res["cli_motion_states"] = int(side["motion_states"])
    res["cli_engine_s"] = {k: float(v) for k, v in side["timings_s"][0].items()}
    res["cli_nrmse_vs_truth"] = nrmse(np.asarray(nib.load(str(out)).dataobj), truth)
    grid = (2 * N, N, N)
    res["floor_iter_s"] = _fft_floor(C, grid)
    box = side["solver"][0].get("solve_box")
    if box is not None:  # CG ran on the maps' support box: its own FFT floor, for the overhead
        res["solve_box"] = box["size"]
        res["floor_box_iter_s"] = _fft_floor(C, tuple(box["size"]))
    if not args.no_bart and shutil.which("bart"):
        print("# running bart ecalib + pics", flush=True)
        b = run_bart(config, args.bart_iterations, 1e-3)
        img = np.abs(b.pop("image"))
        def mirrored(flips: tuple[int, ...]) -> np.ndarray:  # index i -> -i (mod n) on the flipped axes
            out = img
            for ax, f in enumerate(flips):
                if f:
                    out = np.roll(np.flip(out, ax), 1, ax)
            return out

        best = min(min(nrmse(mirrored(flips), truth), nrmse(img[tuple(slice(None, None, -1) if f else slice(None)
                                                                       for f in flips)], truth))
                   for flips in itertools.product([0, 1], repeat=3))
        res.update(b)
        res["bart_total_s"] = b["bart_ecalib_s"] + b["bart_pics_s"]
        res["bart_nrmse_vs_truth"] = best
        # time to BART's quality: the CLI with an iteration cap of 1, 2, ... until its image is as
        # close to the truth as BART's (each a full CLI run, timed like the default one)
        for k in range(1, res["cli_iterations"] + 1):
            out_k = work / f"moco_it{k}.nii.gz"
            t = time.perf_counter()
            subprocess.run([*exe, "recon", str(config), "--out", str(out_k), "-q", "--iterations", str(k),
                            "--image-tolerance", "0"], check=True)
            dt = time.perf_counter() - t
            e = nrmse(np.asarray(nib.load(str(out_k)).dataobj), truth)
            if e <= best:
                res.update(cli_to_bart_nrmse_s=dt, cli_to_bart_nrmse_iterations=k, cli_to_bart_nrmse=e)
                break
    f = res["floor_iter_s"]
    print(f"{'quantity':<28}{'seconds':>10}{'ratio':>12}")
    print(f"{'floor_iter_s':<28}{f:>10.3f}{1.0:>12.2f}")
    print(f"{'mocorecon recon (CLI)':<28}{res['cli_s']:>10.2f}{res['cli_s'] / f:>10.1f} x floor")
    if "bart_total_s" in res:
        for key, name in (("bart_ecalib_s", "bart ecalib"), ("bart_pics_s", "bart pics"),
                          ("bart_total_s", "bart ecalib + pics")):
            print(f"{name:<28}{res[key]:>10.2f}{res[key] / f:>10.1f} x floor")
        print(f"CLI / (ecalib + pics) = {res['cli_s'] / res['bart_total_s']:.2f} (target <= 0.2); "
              f"CLI / pics = {res['cli_s'] / res['bart_pics_s']:.2f} (target <= 1)")
        print(f"NRMSE vs truth: mocorecon {res['cli_nrmse_vs_truth']:.4f} ({res['cli_iterations']} CG iterations), "
              f"BART {res['bart_nrmse_vs_truth']:.4f} ({args.bart_iterations} iterations)")
        if "cli_to_bart_nrmse_s" in res:
            print(f"time to BART's NRMSE: {res['cli_to_bart_nrmse_s']:.2f} s ({res['cli_to_bart_nrmse_iterations']} "
                  f"CG iterations, NRMSE {res['cli_to_bart_nrmse']:.4f}) = "
                  f"{res['cli_to_bart_nrmse_s'] / res['bart_total_s']:.2f} x BART's total")
    else:
        print(f"NRMSE vs truth: mocorecon {res['cli_nrmse_vs_truth']:.4f} ({res['cli_iterations']} CG iterations)")
    eng = res["cli_engine_s"]
    per_state = eng["cg_s"] / max(res["cli_iterations"], 1) / res["cli_motion_states"]
    res["cg_iter_per_state_over_floor"] = per_state / f
    print(f"engine: coil maps {eng['coil_maps_s']:.2f} s, kernels and rhs {eng['operator_and_rhs_s']:.2f} s, "
          f"CG {eng['cg_s']:.2f} s ({res['cli_motion_states']} motion state(s): "
          f"{res['cg_iter_per_state_over_floor']:.2f} x floor per iteration per state, target <= 1.2)")
    if "floor_box_iter_s" in res:
        fb = res["floor_box_iter_s"]
        res["cg_iter_per_state_over_box_floor"] = per_state / fb
        print(f"solve box {'x'.join(map(str, res['solve_box']))} of {'x'.join(map(str, grid))}: its own floor "
              f"{fb:.3f} s, CG {res['cg_iter_per_state_over_box_floor']:.2f} x that per iteration per state")
    print(f"CLI / floor_iter_s = {res['cli_s'] / f:.1f} (128^3 target <= 25)")
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))
    if args.keep is None:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
