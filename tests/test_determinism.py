"""Identical input and thread count give bit-identical CPU output (issue "Nothing lost", 12).

finufft's multithreaded type-1 spreading adds the threads' subgrids in the order they finish;
mocorecon spreads one transform per thread instead (operators/nufft.py), so two runs write the
same bytes. The problem here is large enough for finufft to use both threads.
"""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from pathlib import Path

import pytest

from mocorecon.sim.simulate import simulate

pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")


def test_two_runs_write_the_same_bytes(tmp_path: Path) -> None:
    sim = simulate(tmp_path / "sim", matrix=(24, 24, 20), fov_mm=(220.0, 220.0, 183.0), n_coils=6,
                   motion="moderate", max_rotation_deg=6.0, max_translation_mm=5.0)
    env = {**os.environ, "OMP_NUM_THREADS": "2"}
    digests = []
    for i in range(2):
        out = tmp_path / f"run{i}.nii"
        subprocess.run([sys.executable, "-m", "mocorecon.cli.main", "recon", str(sim.config), "--out", str(out),
                        "--set", "complex=true", "-q"], check=True, env=env, cwd=tmp_path)
        digests.append(hashlib.sha256(out.read_bytes()).hexdigest())
    assert digests[0] == digests[1]
