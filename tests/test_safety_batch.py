"""Issue 8, items 3, 4, 8 and 9: batch jobs are validated (and duplicate outputs refused) before
the first one runs, interrupts stop every worker and clean up, and ``--resume`` skips a job only
when its parameters, inputs and mocorecon version are unchanged."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import pytest
from safety_helpers import (
    alive,
    hidden_files,
    make_dataset,
    one_line_error,
    run_cli,
    start,
    subprocess_env,
    wait_dead,
    wait_for_marks,
    write_wrapper,
)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_dataset(tmp_path_factory)


def _batch(folder: Path, data: Path, jobs: list[str], defaults: str = "") -> Path:
    text = ("defaults:\n  iterations: 2\n  tracking_format: csv\n"
            f"  cross_calibration: {data / 'xcal.txt'}\n  clock_offset: 12.5\n" + defaults + "jobs:\n")
    text += "".join(f"  - {j}\n" for j in jobs)
    path = folder / "jobs.yaml"
    path.write_text(text)
    return path


def _job(name: str, data: Path, output: str, extra: str = "") -> str:
    return (f"{{name: {name}, kspace: {data / 'kspace.h5'}, tracking: {data / 'motion.csv'}, "
            f"output: {output}{extra}}}")


# ----------------------------------------------------------------- 3. duplicate outputs
def test_duplicate_outputs_are_refused_before_the_first_job(dataset: Path, tmp_path: Path,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "sub").mkdir()
    jobs = _batch(tmp_path, dataset, [_job("a", dataset, "o.nii.gz"), _job("b", dataset, "sub/../o.nii.gz")])
    rc, err = one_line_error(["batch", jobs, "--jobs", "2"], capsys)
    assert rc == 2 and "'a'" in err and "'b'" in err
    assert not (tmp_path / "o.nii.gz").exists()
    # through a symbolic link, and for the plot, too
    (tmp_path / "link").symlink_to(tmp_path / "sub")
    jobs = _batch(tmp_path, dataset, [_job("a", dataset, "sub/x.nii.gz"), _job("b", dataset, "link/x.nii.gz")])
    rc, err = one_line_error(["batch", jobs], capsys)
    assert rc == 2 and "both write" in err
    jobs = _batch(tmp_path, dataset, [_job("a", dataset, "a.nii.gz", ", motion_plot: m.png"),
                                      _job("b", dataset, "b.nii.gz", ", motion_plot: m.png")])
    rc, err = one_line_error(["batch", jobs], capsys)
    assert rc == 2 and "m.png" in err
    assert not any(tmp_path.glob("*.nii.gz"))


def test_invalid_jobs_and_defaults_stop_the_batch_before_it_starts(dataset: Path, tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    jobs = _batch(tmp_path, dataset, [_job("good", dataset, "good.nii.gz"),
                                      _job("bad", dataset, "bad.nii.gz", ", iteratons: 3")])
    rc, err = one_line_error(["batch", jobs], capsys)
    assert rc == 2 and "iteratons" in err and "jobs[1]" in err
    jobs = _batch(tmp_path, dataset, [_job("good", dataset, "good.nii.gz", ", lambda: 0.1")],
                  defaults="  lambda: lots\n")
    rc, err = one_line_error(["batch", jobs], capsys)
    assert rc == 2 and "defaults" in err and "lambda" in err
    jobs = _batch(tmp_path, dataset, [_job("good", dataset, "good.nii.gz"),
                                      _job("self", dataset, "self.nii.gz", f", motion_plot: {dataset / 'motion.csv'}")])
    rc, err = one_line_error(["batch", jobs], capsys)
    assert rc == 2 and "motion_plot" in err
    assert not (tmp_path / "good.nii.gz").exists()


@pytest.mark.parametrize("n", ["0", "-3"])
def test_jobs_must_be_positive(dataset: Path, tmp_path: Path, n: str, capsys: pytest.CaptureFixture[str]) -> None:
    jobs = _batch(tmp_path, dataset, [_job("a", dataset, "a.nii.gz")])
    rc, err = one_line_error(["batch", jobs, "--jobs", n], capsys)
    assert rc == 2 and "--jobs" in err


# --------------------------------------------------------------------------- 8. resume
def test_resume_skips_only_when_config_inputs_and_version_match(dataset: Path, tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str],
                                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    import shutil

    data = tmp_path / "data"
    shutil.copytree(dataset, data)
    jobs = _batch(tmp_path, data, [_job("a", data, "a.nii.gz")])
    rc, out, err = run_cli(["batch", jobs, "-q"], capsys)
    assert rc == 0, out + err

    def resumed(*extra: str) -> bool:
        rc, out, _ = run_cli(["batch", jobs, "--resume", "-q", *extra], capsys)
        assert rc == 0, out
        return "skipped" in out

    assert resumed()
    assert not resumed("--set", "iterations=3")  # the case: a changed parameter
    assert resumed("--set", "iterations=3")  # ... which is now the stored one
    xcal = data / "xcal.txt"
    stat = xcal.stat()
    xcal.write_text(xcal.read_text() + "# edited\n")  # same numbers, other bytes, old mtime
    os.utime(xcal, ns=(stat.st_atime_ns, stat.st_mtime_ns))
    assert not resumed("--set", "iterations=3")
    import mocorecon.io.outputs as outputs

    monkeypatch.setattr(outputs, "__version__", "99.0")
    assert not resumed("--set", "iterations=3")
    monkeypatch.undo()
    (tmp_path / "a.nii.gz").write_bytes(b"not the image the sidecar describes")
    assert not resumed("--set", "iterations=3")


# ---------------------------------------------------------------------- 4. interrupts
def _slow_batch(dataset: Path, tmp_path: Path, n_jobs: int) -> tuple[Path, Path, Path]:
    out = tmp_path / "out"
    out.mkdir()
    jobs = _batch(out, dataset, [_job(f"j{i}", dataset, f"j{i}.nii.gz") for i in range(n_jobs)])
    mark = tmp_path / "mark"
    mark.mkdir()
    return out, jobs, mark


def _kill(proc: object, pids: list[int]) -> None:
    """Leave no process behind, even when the test fails (the old code's workers went on)."""
    for pid in [getattr(proc, "pid", None), *pids]:
        if pid is not None and alive(pid):
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


@pytest.mark.parametrize("signum, code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_signal_stops_parallel_batch_and_its_workers(dataset: Path, tmp_path: Path, signum: int, code: int) -> None:
    out, jobs, mark = _slow_batch(dataset, tmp_path, 3)
    proc = start(["batch", jobs, "--jobs", "2"], write_wrapper(tmp_path), subprocess_env(mark))
    workers = wait_for_marks(mark, 2, proc)  # both workers are writing an output; the third job waits
    assert all(pid != proc.pid for pid in workers)
    proc.send_signal(signum)
    try:
        stdout, stderr = proc.communicate(timeout=60)
        left = wait_dead(workers)
    finally:
        _kill(proc, workers)
    assert proc.returncode == code, stdout + stderr
    assert left == [], "workers outlived the batch"
    assert stdout.count("interrupted") >= 2 and "cancelled" in stdout and "not finished" in stdout
    assert not list(out.glob("*.nii.gz")) and hidden_files(out) == []


def test_signal_stops_a_sequential_batch(dataset: Path, tmp_path: Path) -> None:
    out, jobs, mark = _slow_batch(dataset, tmp_path, 2)
    proc = start(["batch", jobs], write_wrapper(tmp_path), subprocess_env(mark))
    wait_for_marks(mark, 1, proc)
    proc.send_signal(signal.SIGINT)
    stdout, stderr = proc.communicate(timeout=60)
    assert proc.returncode == 130, stdout + stderr
    assert "j0" in stdout and "interrupted" in stdout and "cancelled" in stdout
    assert not list(out.glob("*.nii.gz")) and hidden_files(out) == []


def test_workers_do_not_outlive_a_killed_parent(dataset: Path, tmp_path: Path) -> None:
    out, jobs, mark = _slow_batch(dataset, tmp_path, 2)
    proc = start(["batch", jobs, "--jobs", "2"], write_wrapper(tmp_path), subprocess_env(mark))
    workers = wait_for_marks(mark, 2, proc)
    proc.send_signal(signal.SIGKILL)
    try:
        proc.communicate(timeout=30)
        left = wait_dead(workers)
    finally:
        _kill(proc, workers)
    assert left == [], "workers went on after their parent was killed"
    assert all(not alive(p) for p in workers)
    assert not list(out.glob("*.nii.gz")) and hidden_files(out) == []
