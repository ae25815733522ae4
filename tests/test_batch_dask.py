"""Issue 11, item 5: batch jobs on Dask. A real scheduler with two worker processes on 127.0.0.1,
started here, runs three jobs (one broken) through ``main(["batch", ..., "--scheduler", ...])``;
``--jobs 2`` starts a local cluster; a worker with another mocorecon version is refused; an
interrupt cancels the queued jobs and stops the running ones on a cluster that stays up."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path
from typing import Any

import distributed  # a dependency of mocorecon
import pytest
from safety_helpers import hidden_files, make_dataset, one_line_error, run_cli

from mocorecon import __version__
from mocorecon.pipeline import batch as dask_batch


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_dataset(tmp_path_factory)


@pytest.fixture(scope="module")
def cluster(tmp_path_factory: pytest.TempPathFactory) -> Any:
    """A scheduler and two single-threaded worker processes on 127.0.0.1, as a user would start
    them (``dask scheduler --scheduler-file`` / ``dask worker``); the batch connects to them by
    address or by the scheduler file, which the scheduler writes when it starts (the file that
    ``Client.write_scheduler_file`` writes after tasks ran can fail: the workers' metrics then have
    tuple keys, which ``json`` refuses)."""
    import logging

    quiet = logging.getLogger("distributed")  # its own handler, on pytest's captured stderr
    level = quiet.level
    quiet.setLevel(logging.ERROR)
    sched_file = tmp_path_factory.mktemp("dask") / "scheduler.json"
    try:
        # the scheduler's HTTP server on a free port: dashboard_address=None means 8787, and
        # when that is taken Dask warns (an error here) and leaves a socket unclosed
        with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                      dashboard_address="127.0.0.1:0",
                                      scheduler_kwargs={"dashboard": False, "scheduler_file": str(sched_file)},
                                      memory_limit=0, silence_logs=logging.ERROR) as lc, \
                distributed.Client(lc, set_as_default=False) as client:
            client.wait_for_workers(2)
            yield lc, client, sched_file
    finally:
        quiet.setLevel(level)


def _jobs(folder: Path, data: Path, lines: list[str]) -> Path:
    text = ("defaults:\n  iterations: 2\n  tracking_format: csv\n"
            f"  cross_calibration: {data / 'xcal.txt'}\n  clock_offset: 12.5\njobs:\n")
    path = folder / "jobs.yaml"
    path.write_text(text + "".join(f"  - {j}\n" for j in lines))
    return path


def _three_jobs(folder: Path, data: Path) -> Path:
    return _jobs(folder, data, [
        f"{{name: good1, kspace: {data / 'kspace.h5'}, tracking: {data / 'motion.csv'}, output: o1.nii.gz}}",
        f"{{name: broken, kspace: {folder / 'missing.h5'}, output: o2.nii.gz}}",
        f"{{name: good2, kspace: {data / 'kspace_static.h5'}, motion_correction: false, output: o3.nii.gz}}",
    ])


def test_scheduler_runs_three_jobs_one_broken(dataset: Path, cluster: Any, tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    lc, client, sched_file = cluster
    jobs = _three_jobs(tmp_path, dataset)
    rc, out, err = run_cli(["batch", jobs, "--scheduler", lc.scheduler_address], capsys)
    assert rc == 1, out + err
    assert (tmp_path / "o1.nii.gz").exists() and (tmp_path / "o3.nii.gz").exists()
    assert not (tmp_path / "o2.nii.gz").exists() and hidden_files(tmp_path) == []
    assert "3 jobs: 2 ok, 1 failed (broken)" in out
    row = next(line for line in out.splitlines() if line.startswith("broken"))
    assert "failed" in row and "missing.h5" in row
    side = json.loads((tmp_path / "o1.json").read_text())
    assert side["GeneratedBy"][0]["Version"] == __version__ and side["provenance"]["config_sha256"]
    # the workers that ran a job were told how many run at once on their host (memory_bound)
    told = {v for v in client.run(lambda: os.environ.get("MOCORECON_JOBS")).values() if v is not None}
    assert told == {"2"}
    # --resume through a scheduler file: the two outputs are up to date, the broken job fails again
    rc, out, err = run_cli(["batch", jobs, "--scheduler", sched_file, "--resume"], capsys)
    assert rc == 1 and "3 jobs: 2 skipped (up to date), 1 failed (broken)" in out, out + err


def test_local_cluster_with_two_workers(dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    seen: dict[str, Any] = {}
    close = dask_batch.DaskBatch.close

    def probe_then_close(self: dask_batch.DaskBatch) -> None:  # what the workers were given
        if self.client is not None:
            seen["workers"] = self.client.run(lambda: (os.environ.get("OMP_NUM_THREADS"), os.getpid(),
                                                       os.environ.get("MOCORECON_JOBS")))
            seen["threads"] = self.threads
        close(self)

    monkeypatch.setattr(dask_batch.DaskBatch, "close", probe_then_close)
    jobs = _three_jobs(tmp_path, dataset)
    rc, out, err = run_cli(["batch", jobs, "--jobs", "2"], capsys)
    assert rc == 1 and "3 jobs: 2 ok, 1 failed (broken)" in out, out + err
    assert (tmp_path / "o1.nii.gz").exists() and (tmp_path / "o3.nii.gz").exists()
    workers = seen["workers"]
    assert len(workers) == 2 and len({pid for _, pid, _ in workers.values()} | {os.getpid()}) == 3
    assert seen["threads"] == dask_batch.threads_per_job(2)
    assert {omp for omp, _, _ in workers.values()} == {str(seen["threads"])}
    assert {jobs for _, _, jobs in workers.values()} == {"2"}  # set before the workers started


def test_worker_with_another_version_is_refused(dataset: Path, cluster: Any, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    lc, client, _ = cluster
    jobs = _three_jobs(tmp_path, dataset)
    worker = sorted(client.nthreads())[0]
    client.run(lambda: setattr(__import__("mocorecon"), "__version__", "0.0.1-other"), workers=[worker])
    try:
        rc, line = one_line_error(["batch", jobs, "--scheduler", lc.scheduler_address], capsys)
    finally:
        client.run(lambda v=__version__: setattr(__import__("mocorecon"), "__version__", v), workers=[worker])
    assert rc == 2
    assert f"Dask worker {worker} runs mocorecon 0.0.1-other, this is mocorecon {__version__}" in line
    assert "same version" in line and "no job was run" in line
    assert not list(tmp_path.glob("*.nii.gz"))


def test_scheduler_usage_errors(dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                capsys: pytest.CaptureFixture[str]) -> None:
    jobs = _three_jobs(tmp_path, dataset)
    rc, line = one_line_error(["batch", jobs, "--scheduler", "tcp://127.0.0.1:8786", "--jobs", "2"], capsys)
    assert rc == 2 and "--jobs or --scheduler" in line
    rc, line = one_line_error(["batch", jobs, "--scheduler", str(tmp_path / "no-such-file.json")], capsys)
    assert rc == 2 and "not a Dask scheduler address" in line
    monkeypatch.setattr(dask_batch, "CONNECT_TIMEOUT_S", 1.0)
    rc, line = one_line_error(["batch", jobs, "--scheduler", "127.0.0.1:9"], capsys)  # nothing listens there
    assert rc == 2 and "cannot connect to the Dask scheduler" in line and "tcp://127.0.0.1:9" in line
    assert dask_batch.scheduler_kwargs("node7:8786") == {"address": "tcp://node7:8786"}
    assert not list(tmp_path.glob("*.nii.gz"))


def _slow_solver(mark: str) -> Any:
    """Sent to the workers: their solver reports a CG iteration every 50 ms for a minute (and
    writes a mark), so the test can interrupt jobs that are surely running."""

    def install() -> None:
        import time as _time
        from pathlib import Path as _Path

        import torch

        import mocorecon.pipeline.run as run

        real = run.reconstruct_samples

        def slow(*args: Any, callback: Any = None, **kwargs: Any) -> Any:
            _Path(mark, str(os.getpid())).write_text("running")
            for _ in range(1200):
                callback(0, None, torch.ones(1))
                _time.sleep(0.05)
            return real(*args, callback=callback, **kwargs)

        slow.real = real  # type: ignore[attr-defined]
        run.reconstruct_samples = slow

    return install


def _restore_solver() -> Any:
    def restore() -> None:
        import mocorecon.pipeline.run as run

        run.reconstruct_samples = getattr(run.reconstruct_samples, "real", run.reconstruct_samples)

    return restore


def test_interrupt_cancels_queued_and_stops_running_jobs(dataset: Path, cluster: Any, tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    lc, client, _ = cluster
    mark = tmp_path / "mark"
    mark.mkdir()
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    jobs = _jobs(out_dir, dataset, [f"{{name: j{i}, kspace: {dataset / 'kspace.h5'}, tracking: "
                                    f"{dataset / 'motion.csv'}, output: j{i}.nii.gz}}" for i in range(3)])

    def interrupt_when_both_run() -> None:
        deadline = time.monotonic() + 60
        while len(list(mark.iterdir())) < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGINT)

    client.run(_slow_solver(str(mark)))
    sender = threading.Thread(target=interrupt_when_both_run, daemon=True)
    try:
        sender.start()
        t0 = time.monotonic()
        rc, out, err = run_cli(["batch", jobs, "--scheduler", lc.scheduler_address], capsys)
        sender.join(5)
    finally:
        client.run(_restore_solver())
    assert rc == 130, out + err
    assert out.count("stopped by SIGINT") == 2 and "cancelled" in out and "not finished" in out, out
    assert time.monotonic() - t0 < 30
    assert not list(out_dir.glob("*.nii.gz")) and hidden_files(out_dir) == []
    # the cluster is not ours: it stays up, with both workers, and takes the next batch
    assert len(client.nthreads()) == 2
    rc, out, err = run_cli(["batch", jobs, "--scheduler", lc.scheduler_address], capsys)
    assert rc == 0 and "3 jobs: 3 ok" in out, out + err
