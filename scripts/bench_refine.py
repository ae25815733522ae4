"""The calibration refinement's validation case at any size: time against a plain recon, and error.

The case is the ``refinement`` scenario of ``mocorecon validate`` (three sudden moves of up to
12 deg / 8 mm, 6 scanner-fixed coils, X given 3 deg / 3 mm off about an oblique axis and the
clock 100 ms off; ``mocorecon.sim`` makes the data) at the matrix asked for, run through the same
code as the suite (``_refine_scenario``). It is not in the suite above 48^3 because it takes
minutes: 64^3 takes about 4 minutes on 2 cores, 96^3 12-14 minutes.

Printed, for each size:

- ``plain_s``: the recon of the refinement's input without refinement, after a first recon (the
  reference of the ratio: the mean of that recon timed just before and just after the refined
  one, ``plain_before_s`` and ``plain_after_s``, so that a machine whose speed drifts does not
  bias the ratio), and ``refined_s`` with ``--refine clock_offset,cross_calibration``: both
  through the pipeline in this process, warm;
- ``ratio``: ``refined_s / plain_s`` (the issue's target: 5);
- the image against its target (``NRMSE_refined / (1.1 NRMSE_true + 0.005)``, both against the
  motion-free recon: at most 1), the clock's error, the rotation error of the X used, whether the
  refinement was accepted;
- the refinement's own stages (the sidecar's ``refinement.timings_s``).

    python scripts/bench_refine.py [--size 32 48 64] [--seed 0] [--workdir DIR] [--json out.json] [--joint-maps]

``--joint-maps`` refines with ``coil_maps`` too (the maps estimated jointly: slow).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import warnings
from pathlib import Path

from mocorecon.pipeline import validate as V
from mocorecon.sim.simulate import simulate


def run_case(size: int, seed: int | None, workdir: Path,
             joint_maps: bool = False) -> dict[str, float | dict[str, float]]:
    """The refinement scenario at ``size``^3 in ``workdir``: its metrics and stage timings."""
    spec = {"matrix": (size, size, size), **V._SUDDEN}
    if seed is not None:
        spec["seed"] = seed
    sc = V.Scenario(f"refinement_{size}", f"{size}^3", spec, "refine", V._REFINE_LIMITS)
    d = workdir / sc.name
    d.mkdir(parents=True, exist_ok=True)
    metrics: dict[str, float] = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sim = simulate(d / "data", **sc.simulate)
        V._refine_scenario(sc, d, sim, metrics, ("clock_offset", "cross_calibration")
                           + (("coil_maps",) if joint_maps else ()))
    stages = json.loads((d / "refined.json").read_text())["refinement"]["timings_s"]
    return {**metrics, "stages_s": stages}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, nargs="+", default=[32, 48], help="matrix sides (default 32 48)")
    ap.add_argument("--seed", type=int, default=None, help="simulator seed (default: the suite's)")
    ap.add_argument("--workdir", type=Path, default=None, help="keep the data and images here")
    ap.add_argument("--json", type=Path, default=None, help="also write the results here")
    ap.add_argument("--joint-maps", action="store_true", help="refine with coil_maps too (the maps jointly)")
    args = ap.parse_args(argv)
    results: dict[str, dict[str, float | dict[str, float]]] = {}
    with tempfile.TemporaryDirectory(prefix="mocorecon-bench-refine-") as tmp:
        root = args.workdir if args.workdir is not None else Path(tmp)
        for n in args.size:
            print(f"{n}^3 ...", file=sys.stderr, flush=True)
            results[f"{n}^3"] = run_case(n, args.seed, root, args.joint_maps)
    head = (f"{'size':>6} {'plain_s':>8} {'(before':>7} {'after)':>7} {'refined_s':>9} {'ratio':>6} "
            f"{'image/target':>12} {'clock_ms':>8} {'X_deg':>6} {'accepted':>8}")
    print(head)
    print("-" * len(head))
    for name, m in results.items():
        print(f"{name:>6} {m['plain_s']:>8.2f} {m['plain_before_s']:>7.2f} {m['plain_after_s']:>7.2f} "
              f"{m['refined_s']:>9.2f} {m['time_ratio']:>6.2f} "
              f"{m['refined_over_target']:>12.3f} {m['clock_error_ms']:>8.2f} {m['rotation_error_deg']:>6.2f} "
              f"{'no' if m['rejected'] else 'yes':>8}")
    print("\nrefinement stages (s):")
    for name, m in results.items():
        stages = m["stages_s"]
        assert isinstance(stages, dict)
        print(f"{name:>6} " + ", ".join(f"{k.removesuffix('_s')} {v:.1f}" for k, v in stages.items()))
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
