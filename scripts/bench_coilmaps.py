"""Coil-map estimation time: mocorecon's ESPIRiT against ``bart ecalib`` on the same data.

Both get the same fully sampled Cartesian k-space (oversampled readout included) and the
same parameters (BART's ``ecalib`` defaults: kernel 6, calibration region 24, threshold
0.001, crop 0.8, one map). Prints a table of seconds and the ratio, per data set:

    python scripts/bench_coilmaps.py                      # 3D 64^3 simulated + 2D 128^2 generator
    python scripts/bench_coilmaps.py --file scan.h5       # any ISMRMRD file (its first volume)

The maps are also compared (mean |<C_mocorecon, C_bart>| inside both supports), so a fast
wrong answer shows.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch
from bart_cfl import readcfl, writecfl

from mocorecon.coils.calibration import calibration_region, fully_sampled_box
from mocorecon.coils.espirit import espirit_maps
from mocorecon.io.ismrmrd import read_ismrmrd


def _kspace_grid(path: Path) -> np.ndarray:
    """(x, y, z, coils) Cartesian k-space of the first repetition (zeros where not sampled)."""
    raw = read_ismrmrd(str(path))
    nx, ny, nz = raw.n_samples, int(raw.encoded_matrix[1]), int(raw.encoded_matrix[2])
    ks = np.zeros((nx, ny, nz, raw.n_coils), np.complex64)
    sel = raw.repetition == raw.repetition.min()
    ks[:, raw.e1[sel], raw.e2[sel], :] = raw.kspace[sel].transpose(2, 0, 1)
    return ks


def _ours(ks: np.ndarray, cal: int = 24) -> tuple[float, np.ndarray]:
    y = torch.from_numpy(np.moveaxis(ks, -1, 0))  # (C, x, y, z)
    nd = 3 if ks.shape[2] > 1 else 2
    y = y if nd == 3 else y[..., 0]
    grid = tuple(y.shape[1:])
    t0 = time.perf_counter()
    # the same path the recon takes: gather the central region, find its fully sampled box
    C = y.shape[0]
    idx = torch.stack(torch.meshgrid(*[torch.arange(n) for n in grid], indexing="ij"), 0).reshape(nd, -1)
    omega = (idx - torch.tensor([n // 2 for n in grid])[:, None]).to(torch.float64) * 2 * np.pi / torch.tensor(
        grid, dtype=torch.float64)[:, None]
    flat = y.reshape(C, -1)
    sampled = flat.abs().amax(0) > 0
    region, counts = calibration_region(flat[:, sampled], omega[:, sampled], grid, tuple(min(cal, n) for n in grid))
    box = fully_sampled_box(counts, minimum=8)
    lo = [s // 2 - b // 2 for s, b in zip(region.shape[1:], box)]
    calib = region[(slice(None), *[slice(a, a + b) for a, b in zip(lo, box)])]
    res = espirit_maps(calib, grid)
    return time.perf_counter() - t0, res.maps.numpy()


def _bart(ks: np.ndarray) -> tuple[float, np.ndarray] | None:
    if shutil.which("bart") is None:
        return None
    with tempfile.TemporaryDirectory() as tmp:
        src, dst = Path(tmp) / "ks", Path(tmp) / "sens"
        writecfl(src, ks)
        t0 = time.perf_counter()
        subprocess.run(["bart", "ecalib", "-m1", "-r24", "-k6", "-t0.001", "-c0.8", str(src), str(dst)],
                       check=True, capture_output=True)
        dt = time.perf_counter() - t0
        maps = readcfl(dst)
    maps = np.moveaxis(maps.reshape(*ks.shape[:3], ks.shape[3]), -1, 0)
    return dt, maps if ks.shape[2] > 1 else maps[..., 0]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--file", type=Path, action="append", help="ISMRMRD file(s) to use instead of the defaults")
    args = ap.parse_args(argv)
    warnings.simplefilter("ignore")
    files = args.file
    with tempfile.TemporaryDirectory() as tmp:
        if not files:
            from mocorecon.sim.simulate import simulate

            files = [simulate(Path(tmp) / "sim64", matrix=(64, 64, 64), fov_mm=(240.0, 240.0, 240.0),
                              motion="none", n_coils=8).kspace_static]
            gen = shutil.which("ismrmrd_generate_cartesian_shepp_logan")
            if gen:
                f2 = Path(tmp) / "gen2d.h5"
                subprocess.run([gen, "-m", "128", "-c", "8", "-o", str(f2)], check=True, capture_output=True)
                files.append(f2)
        print(f"{'data':<28} {'grid (x,y,z,coils)':<22} {'mocorecon s':>11} {'bart s':>8} {'ratio':>7} {'agree':>6}")
        for f in files:
            ks = _kspace_grid(Path(f))
            t_ours, m_ours = _ours(ks)
            got = _bart(ks)
            shape = "x".join(str(n) for n in ks.shape)
            if got is None:
                print(f"{Path(f).name:<28} {shape:<22} {t_ours:>11.2f} {'-':>8} {'-':>7} {'-':>6}")
                continue
            t_bart, m_bart = got
            both = (np.abs(m_ours).sum(0) > 0) & (np.abs(m_bart).sum(0) > 0)
            agree = float(np.abs((np.conj(m_ours) * m_bart).sum(0))[both].mean())
            print(f"{Path(f).name:<28} {shape:<22} {t_ours:>11.2f} {t_bart:>8.2f} {t_ours / t_bart:>7.3f} "
                  f"{agree:>6.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
