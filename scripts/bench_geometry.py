"""Time the vectorised frame chain: prospective updates for a long, fast tracking log.

The reference case is an 80 Hz log of one hour (288,000 poses) times 50 slices. Run:

    python scripts/bench_geometry.py [--poses 288000] [--slices 50]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from scipy.spatial.transform import Rotation

from mocorecon import Transform
from mocorecon.geometry import prospective_updates, slice_matrix


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=288_000)
    ap.add_argument("--slices", type=int, default=50)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    R = Rotation.from_rotvec(rng.normal(scale=0.02, size=(args.poses, 3))).as_matrix()
    P = Transform.from_rotation_translation(torch.from_numpy(R),
                                            torch.from_numpy(rng.normal(size=(args.poses, 3))))
    M = Rotation.from_euler("x", 15, degrees=True).as_matrix()
    pos = np.zeros((args.slices, 3))
    pos[:, 2] = np.arange(args.slices) * 3.0
    S0 = slice_matrix(M[:, 0], M[:, 1], M[:, 2], pos)
    X = Transform.from_euler("xyz", torch.tensor([0.1, -0.2, 0.3], dtype=torch.float64),
                             t=torch.tensor([10.0, 20.0, 30.0], dtype=torch.float64))
    t0 = time.perf_counter()
    upd = prospective_updates(S0, X, P, P[0])
    dt = time.perf_counter() - t0
    n = args.poses * args.slices
    print(f"prospective_updates: {args.poses} poses x {args.slices} slices = {n:,} updates "
          f"in {dt:.2f} s ({n / dt / 1e6:.1f} M updates/s, {torch.get_num_threads()} threads)")
    assert upd.logical_motion.shape == (args.poses, args.slices, 4, 4)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
