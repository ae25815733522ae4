"""Benchmark of the augmented SENSE core against the FFT floor (and BART, where installed).

Reference problem: 3D, 64^3 (``--size 128`` for 128^3), 8 coils, a Cartesian grid of N x N
readouts of N samples, each readout with its own rigid motion (up to 5 degrees, 5 mm), 30 CG
iterations. Data come from the analytic phantom (closed-form ellipsoid k-space, scanner-fixed
band-limited coils); ``--fast-sim`` computes them with a high-accuracy NUFFT of a rasterised
phantom with object-fixed coils instead (the inverse crime; fine for timing, used
automatically at 128^3).

Every ratio is against ``floor_iter_s`` = C x (FFT + IFFT on the 2x grid), timed in this
process. ``--json FILE`` writes the same figures.

    python scripts/bench.py [--size 64] [--json bench.json]

``--operator-only`` (automatic from 256^3) times only what a large problem's CG is made of, on
the same positions: the Toeplitz kernel build and a few applications of the normal operator,
with smooth synthetic coil maps and a random image (no simulation, no recon), the coil chunk
chosen to fit ``--max-memory``; it reports the peak resident memory (VmHWM) with the time per
application. The floor is then one coil's FFT + IFFT on the 2x grid times the coils.

    python scripts/bench.py --size 256 --coils 32 --max-memory 20G --no-bart --backends finufft
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from bart_cfl import readcfl, writecfl
from scipy.spatial.transform import Rotation

from mocorecon import phantom as ph
from mocorecon.kspace import augment_kspace, cartesian_kspace, grid_box_mask, to_rad_per_voxel
from mocorecon.operators import NUFFT, EncodingOperator, available_backends
from mocorecon.reconstruction import ReconOptions, reconstruct_samples


def _timeit(fn, reps: int, device: torch.device) -> float:
    fn()
    if device.type == "cuda":
        torch.cuda.synchronize()
    t = time.perf_counter()
    for _ in range(reps):
        fn()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return (time.perf_counter() - t) / reps


def _fft_floor(n_coils: int, N: int, device: torch.device) -> float:
    """Seconds for n_coils x (FFT + IFFT) on the (2N)^3 grid."""
    grid = torch.randn(n_coils, 2 * N, 2 * N, 2 * N, dtype=torch.complex64, device=device)
    dims = (-3, -2, -1)
    return _timeit(lambda: torch.fft.ifftn(torch.fft.fftn(grid, dim=dims), dim=dims), 3, device)


def _motion(n: int, max_deg: float, max_mm: float, seed: int) -> torch.Tensor:
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = np.deg2rad(rng.uniform(0, max_deg, n))
    d = rng.normal(size=(n, 3))
    d *= (rng.uniform(0, max_mm, n) / np.linalg.norm(d, axis=1))[:, None]
    B = torch.eye(4, dtype=torch.float64).repeat(n, 1, 1)
    B[:, :3, :3] = torch.from_numpy(Rotation.from_rotvec(axis * angle[:, None]).as_matrix())
    B[:, :3, 3] = torch.from_numpy(d)
    return B


def simulate(N: int, n_coils: int, fast: bool, device: torch.device) -> dict:
    fov = 4.0 * N
    dv = fov / N
    objs = ph.shepp_logan_3d((fov,) * 3)
    coils = ph.CoilBasis.birdcage_like(n_coils, (fov,) * 3, 3, seed=0, order=1)
    e1, e2 = torch.meshgrid(torch.arange(N), torch.arange(N), indexing="ij")
    k = cartesian_kspace(N, N // 2, e1.reshape(-1), e2.reshape(-1), N // 2, N // 2, (fov,) * 3)
    B = _motion(N * N, 5.0, 5.0, seed=1)
    t = time.perf_counter()
    if not fast:
        chunks = []
        for r0 in range(0, k.shape[0], 256):  # bounded memory
            chunks.append(ph.kspace_with_coils(k[r0 : r0 + 256], objs, coils, motion=B[r0 : r0 + 256, None],
                                               coils_fixed_to="scanner"))
        y = torch.cat(chunks, dim=1) / dv**3  # (C, R, S)
        how = "analytic"
    else:
        # Inverse-crime shortcut for timing at large sizes: coils move with the object, data
        # from a high-accuracy NUFFT of the rasterised phantom at the rotated positions.
        m0 = ph.rasterize(objs, (N,) * 3, (dv,) * 3, supersample=2).to(torch.complex128)
        maps = coils.evaluate((N,) * 3, (dv,) * 3)
        aug = augment_kspace(k, B)
        om = to_rad_per_voxel(aug.k_rotated.reshape(-1, 3), dv).T.contiguous()
        y = NUFFT((N,) * 3, om, backend="finufft", eps=1e-9, dtype=torch.complex128)(maps * m0)
        y = (y * torch.exp(-1j * aug.phi.reshape(-1))).reshape(n_coils, *k.shape[:2])
        how = "nufft"
    sim_s = time.perf_counter() - t
    truth = ph.rasterize(objs, (N,) * 3, (dv,) * 3)
    return dict(N=N, dv=dv, k=k, B=B, y=y.permute(1, 0, 2).to(torch.complex64), truth=truth,
                sim=how, sim_s=sim_s)


def nrmse(a: torch.Tensor, b: torch.Tensor, mask: torch.Tensor) -> float:
    a, b = a.abs().double()[mask], b.abs().double()[mask]
    s = (a * b).sum() / (a * a).sum()
    return float((s * a - b).norm() / b.norm())


def run_bart(prob: dict, maps: torch.Tensor, lam_abs: float, iterations: int) -> dict | None:
    """bart pics on the same problem: phases demodulated, trajectory rotated."""
    exe = shutil.which("bart")
    if exe is None:
        return None
    N, dv = prob["N"], prob["dv"]
    aug = augment_kspace(prob["k"], prob["B"])
    inside = grid_box_mask(aug.k_rotated, dv)
    y = prob["y"].permute(1, 0, 2)[:, inside].to(torch.complex128)  # (C, K)
    y = y * torch.exp(1j * aug.phi[inside])  # demodulate exp(-i phi)
    traj = (aug.k_rotated[inside] * dv * N / (2 * math.pi)).T  # BART: grid units
    with tempfile.TemporaryDirectory() as tmp:
        K = y.shape[1]
        t_path = writecfl(os.path.join(tmp, "traj"), traj.numpy().reshape(3, K, 1))
        d_path = writecfl(os.path.join(tmp, "data"), y.T.numpy().reshape(1, K, 1, -1))
        s_path = writecfl(os.path.join(tmp, "sens"), maps.permute(1, 2, 3, 0).numpy())
        out = os.path.join(tmp, "out")
        cmd = [exe, "pics", "-S", "-l2", "-r", f"{lam_abs:g}", "-i", str(iterations), "-t", t_path,
               d_path, s_path, out]
        t = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True)
        wall = time.perf_counter() - t
        if proc.returncode != 0:
            return {"bart_error": proc.stderr.strip().splitlines()[-1:] or ["failed"]}
        img = readcfl(out)
        img = torch.from_numpy(np.ascontiguousarray(img.reshape(img.shape[:3], order="F")))
    return {"bart_s": wall, "bart_image": img}


def _vm_hwm_mb() -> float:
    """Peak resident memory of this process (VmHWM), MB; ru_maxrss where /proc is absent."""
    try:
        with open("/proc/self/status") as fh:
            return next(int(line.split()[1]) / 1024 for line in fh if line.startswith("VmHWM:"))
    except (OSError, StopIteration):
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _smooth_maps(n_coils: int, N: int, device: torch.device) -> torch.Tensor:
    """Unit-norm smooth maps (C, N, N, N), complex64: Gaussian profiles centred on a sphere
    around the FOV, each with a linear phase; built one coil at a time (bounded temporaries)."""
    u = (torch.arange(N, dtype=torch.float32, device=device) - N // 2) / N
    rng = np.random.default_rng(0)
    centres = rng.normal(size=(n_coils, 3))
    centres = 0.6 * centres / np.linalg.norm(centres, axis=1, keepdims=True)
    maps = torch.empty(n_coils, N, N, N, dtype=torch.complex64, device=device)
    sos = torch.zeros(N, N, N, dtype=torch.float32, device=device)
    for c in range(n_coils):
        a, b, d = (float(v) for v in centres[c])
        mag = torch.exp(-((u[:, None, None] - a) ** 2 + (u[None, :, None] - b) ** 2 + (u[None, None, :] - d) ** 2)
                        / (2 * 0.35**2))
        ph = 2.0 * (a * u[:, None, None] + b * u[None, :, None] + d * u[None, None, :])
        maps[c] = torch.polar(mag, ph)
        sos += mag**2
    maps /= sos.sqrt()
    return maps


def operator_only(N: int, C: int, bound: int | None, backend: str, device: torch.device, reps: int) -> dict:
    """Kernel build and normal-operator applications at size N with C coils (see the docstring)."""
    from mocorecon.memory import format_bytes
    from mocorecon.operators import ToeplitzNormal
    from mocorecon.operators.toeplitz import toeplitz_kernel

    fov = 4.0 * N
    dv = fov / N
    g, g2 = N**3, 8 * N**3
    e1, e2 = torch.meshgrid(torch.arange(N), torch.arange(N), indexing="ij")
    k = cartesian_kspace(N, N // 2, e1.reshape(-1), e2.reshape(-1), N // 2, N // 2, (fov,) * 3)
    B = _motion(N * N, 5.0, 5.0, seed=1)
    aug = augment_kspace(k, B)
    del k
    inside = grid_box_mask(aug.k_rotated, dv)
    omega = to_rad_per_voxel(aug.k_rotated[inside], dv).T.contiguous().to(device)
    del aug, inside
    # chunk: maps + kernel + image vectors + the padded input and the two FFT outputs per coil
    fixed = 8 * (C * g + g2 + 6 * g) + 24 * omega.shape[1] + 400 * 2**20
    per_coil = 3 * 8 * g2
    chunk = 8 if bound is None else max(0, min(8, (bound - fixed) // per_coil))
    res: dict = {"size": N, "coils": C, "samples": int(omega.shape[1]), "coil_chunk": int(chunk),
                 "max_memory": None if bound is None else format_bytes(bound),
                 "estimate": format_bytes(fixed + per_coil * max(chunk, 1))}
    if chunk == 0:
        res["refused"] = f"needs at least {format_bytes(fixed + per_coil)}"
        return res
    print(f"# operator-only {N}^3, {C} coils, {omega.shape[1]} samples, coil chunk {chunk} "
          f"(estimate {res['estimate']}, bound {res['max_memory']})", flush=True)
    t = time.perf_counter()  # the kernel first: its NUFFT workspace is freed before the maps exist
    kern = toeplitz_kernel(omega, (N,) * 3, backend=backend)
    res["kernel_s"] = time.perf_counter() - t
    res["peak_after_kernel_mb"] = _vm_hwm_mb()
    print(f"# kernel built in {res['kernel_s']:.1f} s (peak {res['peak_after_kernel_mb']:.0f} MB)", flush=True)
    del omega
    t = time.perf_counter()
    maps = _smooth_maps(C, N, device)
    res["maps_s"] = time.perf_counter() - t
    T = ToeplitzNormal(kern[None], maps[None], coil_chunk=int(chunk))
    x = torch.randn(N, N, N, dtype=torch.complex64, device=device)
    times = []
    for i in range(reps):
        t = time.perf_counter()
        x = T(x)
        x = x / x.abs().max()
        if device.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t)
        print(f"# normal operator application {i + 1}/{reps}: {times[-1]:.1f} s", flush=True)
    res["normal_iter_s"] = min(times)
    one = torch.randn(2 * N, 2 * N, 2 * N, dtype=torch.complex64, device=device)
    res["floor_iter_s"] = C * _timeit(lambda: torch.fft.ifftn(torch.fft.fftn(one)), 2, device)
    res["peak_rss_mb"] = _vm_hwm_mb()
    return res


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--coils", type=int, default=8)
    ap.add_argument("--iterations", type=int, default=30)
    ap.add_argument("--lam", type=float, default=1e-3)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--backends", default=None, help="comma list (default: all available)")
    ap.add_argument("--fast-sim", action="store_true", help="simulate with a NUFFT (default at 128^3)")
    ap.add_argument("--no-bart", action="store_true")
    ap.add_argument("--json", type=Path, default=None)
    ap.add_argument("--operator-only", action="store_true",
                    help="time the kernel build and normal-operator applications only (default from 256^3)")
    ap.add_argument("--max-memory", default=None, help="bound for --operator-only (e.g. 20G): picks the coil chunk")
    ap.add_argument("--reps", type=int, default=3, help="normal-operator applications of --operator-only")
    args = ap.parse_args(argv)
    dev = torch.device(args.device)
    backends = args.backends.split(",") if args.backends else available_backends(dev)
    N, C = args.size, args.coils
    if args.operator_only or N >= 256:
        from mocorecon.memory import parse_size

        bound = parse_size(args.max_memory) if args.max_memory else None
        res = operator_only(N, C, bound, backends[0], dev, args.reps)
        if "refused" in res:
            print(f"refused: {res['refused']} (max memory {res['max_memory']})")
            return 1
        f = res["floor_iter_s"]
        print(f"{'quantity':<32}{'seconds':>12}{'ratio':>10}")
        for name in ("floor_iter_s", "normal_iter_s"):
            print(f"{name:<32}{res[name]:>12.2f}{res[name] / f:>10.2f}")
        for name in ("kernel_s", "maps_s"):
            print(f"{name:<32}{res[name]:>12.2f}")
        print(f"coil_chunk: {res['coil_chunk']}; estimate {res['estimate']}; max_memory {res['max_memory']}; "
              f"peak_rss_mb: {res['peak_rss_mb']:.0f} (after the kernel build: {res['peak_after_kernel_mb']:.0f})")
        if args.json:
            args.json.write_text(json.dumps(res, indent=2))
        return 0
    print(f"# mocorecon bench: {N}^3, {C} coils, {N * N} readouts x {N} samples, per-readout motion "
          f"<= 5 deg / 5 mm, {args.iterations} CG iterations, device {dev}, "
          f"{torch.get_num_threads()} threads", flush=True)
    prob = simulate(N, C, args.fast_sim or N >= 128, dev)
    print(f"# data: {prob['sim']} simulation in {prob['sim_s']:.1f} s", flush=True)

    # FFT floor: C x (FFT + IFFT) on the 2x grid.
    floor = _fft_floor(C, N, dev)

    res: dict = {"size": N, "coils": C, "iterations": args.iterations, "device": str(dev),
                 "threads": torch.get_num_threads(), "floor_iter_s": floor, "nufft_pair_iter_s": {}}
    opt = ReconOptions(max_iterations=args.iterations, tolerance=1e-30, image_tolerance=None, lam=args.lam,
                       coil_mode="dominant", backend=backends[0], device=str(dev))
    t = time.perf_counter()
    rec = reconstruct_samples(prob["y"], prob["k"], matrix=(N,) * 3, voxel_size_mm=(prob["dv"],) * 3,
                              motion=prob["B"], options=opt)
    res["total_s"] = time.perf_counter() - t
    ts = rec.stats["timings_s"]
    res["oneoff_s"] = ts["kspace_s"] + ts["coil_maps_s"] + ts["operator_and_rhs_s"]
    res["cg_s"] = ts["cg_s"]
    res["backend"] = rec.stats["backend"]
    res["dropped_samples"] = rec.stats["dropped_samples"]
    mask = prob["truth"] > 0
    res["nrmse_vs_truth"] = nrmse(rec.image.cpu(), prob["truth"], mask)

    # Per-iteration costs of the normal operator: Toeplitz vs a NUFFT pair, per backend.
    aug = augment_kspace(prob["k"], prob["B"])
    inside = grid_box_mask(aug.k_rotated, prob["dv"])
    omega = to_rad_per_voxel(aug.k_rotated[inside], prob["dv"]).T.contiguous().to(dev)
    phi = aug.phi[inside].to(dev)
    maps = rec.coil_maps[0]
    x = rec.image.to(torch.complex64)
    print(f"# recon done in {res['total_s']:.1f} s; timing the normal operators", flush=True)
    for b in backends:
        E = EncodingOperator(maps, omega, phi, backend=b)
        if b == backends[0]:
            # Shared machines are noisy: time floor and Toeplitz interleaved, keep the best of each.
            E.toeplitz_normal()
            floors, toeps = [res["floor_iter_s"]], []
            for _ in range(3):
                toeps.append(_timeit(lambda E=E: E.normal(x), 2, dev))
                floors.append(_fft_floor(C, N, dev))
            res["floor_iter_s"], res["toeplitz_iter_s"] = min(floors), min(toeps)
        reps = 2 if b != "torchkbnufft" else 1
        res["nufft_pair_iter_s"][b] = _timeit(lambda E=E: E.adjoint(E(x)), reps, dev)
        del E
    res["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024

    if not args.no_bart and dev.type == "cpu":
        print("# running bart pics", flush=True)
        bart = run_bart(prob, maps.cpu(), rec.stats["lambda_abs"], args.iterations)
        if bart is not None and "bart_s" in bart:
            res["bart_s"] = bart["bart_s"]
            res["nrmse_vs_bart"] = nrmse(rec.image.cpu(), bart["bart_image"], mask)
            res["bart_nrmse_vs_truth"] = nrmse(bart["bart_image"], prob["truth"], mask)
        elif bart is not None:
            res["bart_error"] = bart["bart_error"]

    f = res["floor_iter_s"]
    rows = [("floor_iter_s", f, 1.0), ("toeplitz_iter_s", res["toeplitz_iter_s"], res["toeplitz_iter_s"] / f)]
    rows += [(f"nufft_pair_iter_s[{b}]", v, v / f) for b, v in res["nufft_pair_iter_s"].items()]
    rows += [("oneoff_s", res["oneoff_s"], res["oneoff_s"] / f), ("cg_s", res["cg_s"], res["cg_s"] / f),
             ("total_s", res["total_s"], res["total_s"] / (args.iterations * f))]
    if "bart_s" in res:
        rows.append(("bart_s", res["bart_s"], res["bart_s"] / (args.iterations * f)))
    print(f"{'quantity':<32}{'seconds':>12}{'ratio':>10}")
    for name, v, r in rows:
        print(f"{name:<32}{v:>12.3f}{r:>10.2f}")
    print("(ratios: per-iteration rows / floor_iter_s; total_s and bart_s / (iterations x floor_iter_s))")
    for key in ("backend", "nrmse_vs_truth", "nrmse_vs_bart", "bart_nrmse_vs_truth", "bart_error",
                "dropped_samples", "peak_rss_mb"):
        if key in res:
            print(f"{key}: {res[key]}")
    ok_t = res["toeplitz_iter_s"] <= 1.5 * f
    ok_total = res["total_s"] <= 2.5 * args.iterations * f
    print(f"targets: toeplitz <= 1.5 floor: {'yes' if ok_t else 'NO'}; "
          f"total <= 2.5 x {args.iterations} floor: {'yes' if ok_total else 'NO'}"
          + (f"; faster than BART: {'yes' if res['total_s'] < res['bart_s'] else 'NO'}" if "bart_s" in res else ""))
    if args.json:
        args.json.write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
