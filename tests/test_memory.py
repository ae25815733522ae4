"""The memory bound (``max_memory``, ``--max-memory``): sizes, refusals, and a bounded run whose
measured peak resident memory stays under the bound."""

from __future__ import annotations

import json
import platform
import subprocess
import sys
from pathlib import Path

import pytest
from safety_helpers import one_line_error

from mocorecon.memory import estimate_recon_bytes, memory_bound, parse_size, plan_coil_chunk
from mocorecon.sim.simulate import simulate


@pytest.mark.parametrize(("text", "value"), [("8G", 8 * 2**30), ("512M", 512 * 2**20), ("1.5GiB", 3 * 2**29),
                                             ("100 MB", 100 * 2**20), ("4096", 4096), (2048, 2048)])
def test_sizes_parse_in_binary_units(text: str | int, value: int) -> None:
    assert parse_size(text) == value


@pytest.mark.parametrize("text", ["lots", "-1G", "0", "0.5", "8Q", "", "nanG", True])
def test_bad_sizes_are_refused(text: str | bool) -> None:
    with pytest.raises(ValueError, match="a size such as"):
        parse_size(text)


def test_auto_bound_is_a_share_of_the_available_memory(monkeypatch: pytest.MonkeyPatch) -> None:
    import mocorecon.memory as memory

    monkeypatch.setattr(memory, "available_memory_bytes", lambda: 16 * 2**30)
    assert memory_bound("auto", jobs=1) == 12 * 2**30
    monkeypatch.setenv("MOCORECON_JOBS", "4")
    assert memory_bound("auto") == 3 * 2**30
    assert memory_bound("2G") == 2 * 2**30  # an explicit size is not divided
    monkeypatch.setenv("MOCORECON_JOBS", "abc")  # not a count: one job
    assert memory_bound("auto") == 12 * 2**30


def test_the_coil_chunk_shrinks_to_fit_and_none_fits_below_the_minimum() -> None:
    grid, coils, samples, states = (96, 48, 48), 16, 96 * 48 * 48, 4
    full = estimate_recon_bytes(grid, coils, samples, states, coil_chunk=8)
    least = estimate_recon_bytes(grid, coils, samples, states, coil_chunk=1)
    assert least < full
    assert plan_coil_chunk(None, grid, coils, samples, states, 0) == (8, full)
    assert plan_coil_chunk(full, grid, coils, samples, states, 0) == (8, full)
    chunk, need = plan_coil_chunk(least + 1, grid, coils, samples, states, 0)
    assert chunk == 1 and need == least
    assert plan_coil_chunk(least - 1, grid, coils, samples, states, 0) == (0, least)


@pytest.fixture(scope="module")
def moving(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("memory_data")
    simulate(out, matrix=(32, 32, 24), n_coils=8, seed=5)
    return out


def test_a_bound_below_the_minimum_is_refused_before_the_solve(moving: Path, tmp_path: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "o.nii.gz"
    rc, err = one_line_error(["recon", moving / "recon.yaml", "--max-memory", "64M", "--out", out], capsys)
    assert rc == 1 and "needs at least" in err and "64.0 MiB allowed (max_memory)" in err and "default" not in err
    assert not out.exists()


def test_a_malformed_bound_is_a_config_error(moving: Path, tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    rc, err = one_line_error(["recon", moving / "recon.yaml", "--max-memory", "lots",
                              "--out", tmp_path / "o.nii.gz"], capsys)
    assert rc == 2 and "max_memory" in err and "a size such as" in err


_BOUNDED_RUN = r"""
import json, sys, warnings
warnings.simplefilter("ignore")
import mocorecon.memory as memory
import mocorecon.pipeline.run as run

seen = {"tuned": memory.tune_allocator() if sys.argv[2] == "tuned" else False}
plan = memory.plan_coil_chunk
def tight(bound, grid, coils, samples, states, raw_bytes, baseline=0):
    # the tightest bound the estimate allows: just above its minimum (one coil at a time)
    least = memory.estimate_recon_bytes(grid, coils, samples, states, 1, raw_bytes) + baseline
    seen["bound"] = least + 1
    chunk, need = plan(seen["bound"], grid, coils, samples, states, raw_bytes, baseline)
    seen["chunk"] = chunk
    return chunk, need

memory.plan_coil_chunk = tight
run.reconstruct(sys.argv[1], write=True)
# VmHWM: this process's own peak (ru_maxrss would include the forking parent's, Linux keeps it
# across exec)
with open("/proc/self/status") as fh:
    seen["peak"] = next(int(line.split()[1]) * 1024 for line in fh if line.startswith("VmHWM:"))
print(json.dumps(seen))
"""


@pytest.mark.parametrize("allocator", ["default", "tuned"])
def test_a_run_bounded_at_its_estimate_stays_under_it(moving: Path, tmp_path: Path, allocator: str) -> None:
    """The estimate's minimum as the bound: the run goes one coil at a time and its
    measured peak resident memory (VmHWM) is under the bound, with malloc as it is and as the
    CLI tunes it (:func:`mocorecon.memory.tune_allocator`: freed blocks kept for reuse)."""
    if not Path("/proc/self/status").exists():
        pytest.skip("needs Linux /proc to measure the peak")
    cfg = tmp_path / "recon.yaml"
    import yaml

    doc = yaml.safe_load((moving / "recon.yaml").read_text())
    for key in ("kspace", "tracking", "cross_calibration"):
        if isinstance(doc.get(key), str) and not Path(doc[key]).is_absolute():
            doc[key] = str(moving / doc[key])
    doc["output"] = str(tmp_path / "o.nii.gz")
    doc["motion_plot"] = None
    cfg.write_text(yaml.safe_dump(doc))
    proc = subprocess.run([sys.executable, "-c", _BOUNDED_RUN, str(cfg), allocator], capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    seen = json.loads(proc.stdout.strip().splitlines()[-1])
    assert seen["chunk"] == 1
    assert seen["tuned"] is (allocator == "tuned" and platform.libc_ver()[0] == "glibc")
    assert seen["peak"] <= seen["bound"], seen
    assert (tmp_path / "o.nii.gz").exists()
