"""``mocorecon demo``: simulate, reconstruct three ways, compare with the truth.

1. :func:`~mocorecon.sim.simulate.simulate` writes a moving analytic phantom (ISMRMRD,
   tracking log, cross-calibration, truth).
2. Three reconstructions: motion-free data, moving data uncorrected, moving data corrected.
3. NRMSE and SSIM of each against the truth, printed, and a PNG with three orthogonal slices
   of each, side by side (like the seed paper's Figure 3), each named by the patient plane
   (sagittal, coronal, axial) the slab's direction cosines put it closest to.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from ..io.nifti import read_nifti
from ..io.plots import write_comparison_png
from ..metrics import nrmse, ssim
from ..sim.simulate import simulate
from .config import load_config
from .run import reconstruct

__all__ = ["run_demo", "SIMULATION"]

TITLES = {"default": "mocorecon demo: analytic phantom, nodding motion during the scan (per-readout correction)",
          "paper": "mocorecon demo: the seed paper's experiment (60 deg + 10 mm between two positions)"}

#: What the demo simulates: the default scenario with clearly visible nodding motion.
SIMULATION: dict[str, Any] = {"motion": "nod", "max_rotation_deg": 8.0, "max_translation_mm": 6.0}


def run_demo(outdir: str | Path = "mocorecon_demo", *, iterations: int = 15, device: str = "cpu",
             scenario: str = "default", progress: Any = None, quiet: bool = False) -> dict[str, dict[str, float]]:
    """Run the demo; returns ``{name: {"nrmse": ..., "ssim": ...}}`` and writes files in ``outdir``.

    Outputs: ``data/`` (the simulated dataset), ``motion_free.nii.gz``, ``uncorrected.nii.gz``,
    ``corrected.nii.gz`` (each with its JSON sidecar) and ``demo_comparison.png``.
    """
    out = Path(outdir)
    t0 = time.perf_counter()

    def say(text: str) -> None:
        if progress is not None:
            progress.line(text, final=True)

    say(f"simulating a moving phantom in {out / 'data'} ...")
    sim = simulate(out / "data", scenario=scenario, progress=say, **(SIMULATION if scenario == "default" else {}))
    say(f"simulated in {time.perf_counter() - t0:.1f} s")
    cg = progress.cg if progress is not None else None
    common = {"iterations": iterations, "device": device}
    jobs = {
        "motion-free": load_config(sim.static_config, {**common, "output": str(out / "motion_free.nii.gz")}),
        "uncorrected": load_config(sim.config, {**common, "motion_correction": False,
                                                "output": str(out / "uncorrected.nii.gz")}),
        "corrected": load_config(sim.config, {**common, "output": str(out / "corrected.nii.gz"),
                                              "motion_plot": str(out / "motion.png")}),
    }
    truth, truth_lps = read_nifti(sim.truth)
    volumes: dict[str, np.ndarray] = {"truth": np.abs(truth)}
    metrics: dict[str, dict[str, float]] = {}
    stats: dict[str, Any] = {}
    for name, cfg in jobs.items():
        t = time.perf_counter()
        res = reconstruct(cfg, write=True, progress=(lambda s, i, n, r, name=name: cg(name, i, n, r)) if cg else None)
        img = res.image.abs().numpy()
        t_abs = np.abs(truth)
        volumes[name] = img * float((img * t_abs).sum() / max((img * img).sum(), 1e-30))  # shown on truth scale
        metrics[name] = {"nrmse": nrmse(img, truth), "ssim": ssim(img, truth), "seconds": time.perf_counter() - t}
        stats[name] = res.stats
    text = {k: f"NRMSE {v['nrmse']:.3f}  SSIM {v['ssim']:.3f}" for k, v in metrics.items()}
    # panels named by the patient plane they show, from the slab's direction cosines
    png = write_comparison_png(out / "demo_comparison.png", volumes, metrics=text, affine_lps=truth_lps,
                               title=TITLES.get(scenario, "mocorecon demo"))
    if not quiet:
        m = stats["corrected"].get("motion", {})
        print(f"\nmotion: up to {m.get('max_rotation_deg', 0):.2f} deg and {m.get('max_translation_mm', 0):.2f} mm "
              f"(patient frame, relative to the reference pose at {m.get('reference_time_s', 0):.2f} s)")
        print(f"{'reconstruction':<14} {'NRMSE':>7} {'SSIM':>7} {'time':>7}")
        for k, v in metrics.items():
            print(f"{k:<14} {v['nrmse']:>7.3f} {v['ssim']:>7.3f} {v['seconds']:>6.1f}s")
        print(f"\nwrote {png} and the NIfTIs in {out}/ ({time.perf_counter() - t0:.0f} s in all)")
    return metrics
