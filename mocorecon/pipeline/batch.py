"""Batch jobs: one job's run (:func:`run_job`) and many jobs on a Dask cluster (:class:`DaskBatch`).

``mocorecon batch`` validates every job, refuses duplicate outputs and applies ``--resume`` in
its own process (:mod:`mocorecon.cli.main`); then it runs the jobs in that process (``--jobs 1``),
or submits them, one Dask task each, to a ``LocalCluster`` of N single-threaded worker processes
that it starts (``--jobs N``) or to an existing cluster (``--scheduler ADDRESS``). A task runs one
job through :func:`run_job`, that is through the same atomic output path as ``recon``, and returns
its outcome; a job that fails fails alone. Each job's worker process has ``MOCORECON_JOBS`` set to
the number of jobs that run at once on its host (N on a local cluster; on an external one, the
task slots of the workers on that host when the batch started), which divides the automatic
memory bound (:func:`mocorecon.memory.memory_bound`), and cores / that number torch and finufft
threads on an external cluster (cores / N on a local one).

The workers need the inputs and the outputs on a filesystem they share with the submitting
machine, and the same mocorecon version: :meth:`DaskBatch.start` asks every worker for its
``mocorecon.__version__`` and refuses the batch when one differs, and each task checks it again
(a worker that joins later).

An interrupt (:meth:`DaskBatch.stop`) cancels the queued tasks and asks the running jobs to stop:
each stops at its next CG iteration (:class:`JobStopped`), removes its temporaries and reports
``interrupted``; what is still running after a grace period is killed with its worker process
on a local cluster (the temporaries are removed afterwards), and left to stop by itself on an
external one. A local worker process whose parent dies (the batch was killed) exits, removing the
temporaries of its running job first.
"""

from __future__ import annotations

import logging
import os
import re
import threading
import time
import traceback
import uuid
import warnings
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .._version import __version__
from ..errors import ConfigError, MocoreconError

__all__ = ["DaskBatch", "JobStopped", "Outcome", "run_job", "threads_per_job", "usable_cores"]

log = logging.getLogger("mocorecon")

#: One job's outcome: (status, detail, seconds it ran or None).
Outcome = tuple[str, str, float | None]

#: Seconds a running job is given to stop after an interrupt before a local worker is killed
#: (an external cluster's job is left to stop by itself at its next CG iteration).
STOP_GRACE_S = {"local": 2.0, "external": 10.0}
#: Seconds to connect to an external scheduler.
CONNECT_TIMEOUT_S = 20.0


def _run(cfg: Any, progress: Callable[..., None] | None, debug: bool) -> tuple[Outcome, list[str]]:
    from .run import reconstruct

    t = time.perf_counter()
    try:
        res = reconstruct(cfg, write=True, progress=progress)
        return ("ok", str(res.outputs[0]), time.perf_counter() - t), list(res.stats.get("warnings") or [])
    except MocoreconError as exc:
        return ("failed", str(exc), time.perf_counter() - t), []
    except Exception as exc:  # noqa: BLE001 - a batch reports every failure and goes on
        if debug:
            traceback.print_exc()
        return ("failed", f"{type(exc).__name__}: {exc}", time.perf_counter() - t), []


def run_job(cfg: Any, progress: Callable[..., None] | None = None, debug: bool = False) -> Outcome:
    """Run one job (writing its outputs); returns ``(status, detail, seconds)``: ``("ok", the
    image path, s)`` or ``("failed", the reason, s)``. Never raises an error (a batch reports
    every failure); an interrupt (:class:`KeyboardInterrupt`) propagates."""
    return _run(cfg, progress, debug)[0]


def usable_cores() -> int:
    """The CPU cores this process may run on (its affinity mask: a SLURM or cgroup allotment)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def threads_per_job(n_jobs: int, cores: int | None = None) -> int:
    """Torch and finufft threads for each of ``n_jobs`` jobs run at once: cores / N, at least 1."""
    return max(1, (cores or usable_cores()) // max(1, n_jobs))


class JobStopped(KeyboardInterrupt):
    """Raised inside a job on a Dask worker when its batch was stopped (at a CG iteration); like
    any interrupt, it unwinds the job and removes its temporaries. ``args[0]`` says by what."""


# ------------------------------------------------------------------------------ worker side
_LOCK = threading.Lock()
#: Jobs running in this worker process: task key -> (batch id, config, start time).
_RUNNING: dict[str, tuple[str, Any, float]] = {}
#: Batches asked to stop: batch id -> by what ("SIGINT").
_STOPPED: dict[str, str] = {}
_EXIT_HOOKED: list[bool] = []


@dataclass(frozen=True)
class _Task:
    """What a worker needs besides the config to run one job of a batch."""

    batch_id: str
    key: str
    name: str
    version: str  # the submitting mocorecon's
    threads: int | None  # None: the worker's cores / the jobs run at once on its host
    inputs: tuple[str, ...]  # input files the submitting machine sees
    debug: bool = False
    #: (host, task slots of the workers there): the jobs run at once on a host, which
    #: ``MOCORECON_JOBS`` tells :func:`mocorecon.memory.memory_bound` (a host not listed, a
    #: worker that joined later: its own slots)
    jobs_by_host: tuple[tuple[str, int], ...] = ()


def _hook_exit() -> None:
    """Make this worker process remove the temporaries of its running jobs when Dask ends it
    with ``os._exit`` (its nanny or parent process died, so nobody else will)."""
    with _LOCK:
        if _EXIT_HOOKED:
            return
        from ..io.outputs import remove_temporaries

        real_exit = os._exit

        def _exit(code: int) -> None:
            try:
                for _, cfg, _t in list(_RUNNING.values()):
                    remove_temporaries(cfg)
            except BaseException:  # noqa: BLE001 - exiting anyway
                pass
            real_exit(code)

        os._exit = _exit  # type: ignore[assignment]
        _EXIT_HOOKED.append(True)


def _set_threads(n: int) -> None:
    """Torch threads now; OpenMP (finufft) and BLAS threads for libraries not loaded yet (the
    local cluster's workers get the same variables before they start)."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ[var] = str(n)
    import torch

    if torch.get_num_threads() != n:
        torch.set_num_threads(n)


def _host(address: str) -> str:
    from distributed.comm import get_address_host

    try:
        return str(get_address_host(address))
    except Exception:  # noqa: BLE001 - an address Dask cannot parse: its own host
        return address


def _jobs_on_host(worker: Any, jobs_by_host: Sequence[tuple[str, int]]) -> int:
    """The jobs that run at once on this worker's host: the task slots of the workers there
    when the batch started, at least this worker's own."""
    own = max(1, int(getattr(worker.state, "nthreads", 1) or 1))
    return max(own, dict(jobs_by_host).get(_host(worker.address), own))


def _still_wanted(worker: Any, key: str) -> bool:
    """False when the scheduler released this task (it was cancelled, or its client went away)."""
    try:
        ts = worker.state.tasks.get(key)
        return ts is not None and ts.state not in ("cancelled", "released", "forgotten")
    except Exception:  # noqa: BLE001 - no such worker state: assume it is wanted
        return True


def _no_show(*args: Any, **kwargs: Any) -> None:
    """``warnings.showwarning`` during a job on a worker: the warnings go back to the batch,
    which prints them (and they are in the sidecar), not to the worker's log."""


def _worker_job(task: _Task, cfg: Any) -> tuple[str, str, float | None, list[str]]:
    """The Dask task of one job: ``(status, detail, seconds, warnings)``. Never raises."""
    from distributed import get_worker

    import mocorecon

    from ..memory import tune_allocator

    tune_allocator()  # as the CLI does, in the worker's own process
    worker = get_worker()
    where = f"Dask worker {worker.address}"
    version = getattr(mocorecon, "__version__", None)
    if version != task.version:
        return ("failed", f"{where} runs mocorecon {version}, the batch {task.version}; every worker needs the "
                          "same version", 0.0, [])
    missing = [p for p in task.inputs if not os.path.exists(p)]
    if missing:
        return ("failed", f"{missing[0]}: not found on {where} (the workers need the inputs and outputs on a "
                          "filesystem they share)", 0.0, [])
    _hook_exit()
    with _LOCK:
        if task.batch_id in _STOPPED:
            return "cancelled", "not started", None, []
        _RUNNING[task.key] = (task.batch_id, cfg, time.perf_counter())
    t0 = time.perf_counter()
    try:
        jobs = _jobs_on_host(worker, task.jobs_by_host)
        os.environ["MOCORECON_JOBS"] = str(jobs)  # memory_bound: the available memory / the jobs at once
        _set_threads(task.threads or threads_per_job(jobs))

        def check(*_: Any) -> None:
            what = _STOPPED.get(task.batch_id)
            if what is None and not _still_wanted(worker, task.key):
                what = "the Dask scheduler (the task was released)"
            if what is not None:
                raise JobStopped(what)

        with warnings.catch_warnings():
            warnings.showwarning = _no_show
            (status, detail, seconds), notes = _run(cfg, check, task.debug)
        return status, detail, seconds, notes
    except JobStopped as exc:
        from ..io.outputs import remove_temporaries

        remove_temporaries(cfg)
        return "interrupted", f"stopped by {exc.args[0]}", time.perf_counter() - t0, []
    finally:
        with _LOCK:
            _RUNNING.pop(task.key, None)


def _stop_batch(batch_id: str, what: str) -> dict[str, float]:
    """Run on every worker at an interrupt: mark the batch stopped (a running job stops at its
    next CG iteration, a task that starts later does nothing); returns the running jobs' task
    keys and how long each has run."""
    now = time.perf_counter()
    with _LOCK:
        _STOPPED[batch_id] = what
        return {key: now - t0 for key, (b, _, t0) in _RUNNING.items() if b == batch_id}


def _exit_if_running(batch_id: str) -> bool:
    """Run on a local worker after the stop grace: end this process (``os._exit``, which removes
    the temporaries of its running jobs) when it still runs a job of the batch."""
    with _LOCK:
        busy = any(b == batch_id for b, _, _ in _RUNNING.values())
    if busy:
        threading.Timer(0.05, os._exit, args=(1,)).start()  # after the reply
    return busy


def _no_restart(dask_worker: Any) -> None:
    """Run on a local nanny before its busy worker ends itself: do not start a new one."""
    dask_worker.close_gracefully(reason="mocorecon batch stopped")


def _version_probe() -> Callable[[], str | None]:
    """A function, sent by value (it is defined here, inside a function), that returns the
    worker's ``mocorecon.__version__``, or None when mocorecon is not installed there."""

    def mocorecon_version() -> str | None:
        try:
            import mocorecon
        except ImportError:
            return None
        return str(getattr(mocorecon, "__version__", None))

    return mocorecon_version


def _local_worker_plugin() -> Any:
    """A worker plugin for the local cluster's workers (defined here, so it is sent by value):
    they ignore SIGINT, since a terminal's Ctrl-C reaches the whole process group and the batch
    decides what stops (as :class:`DaskBatch` does)."""
    from distributed.diagnostics.plugin import WorkerPlugin

    class IgnoreSigint(WorkerPlugin):
        name = "mocorecon-ignore-sigint"

        def setup(self, worker: Any) -> None:
            import signal as _signal
            import threading as _threading

            if _threading.current_thread() is _threading.main_thread():
                _signal.signal(_signal.SIGINT, _signal.SIG_IGN)

    return IgnoreSigint()


# ------------------------------------------------------------------------------ client side
def scheduler_kwargs(address: str) -> dict[str, str]:
    """``Client`` arguments for ``--scheduler``: an address (``tcp://host:8786``, ``host:8786``,
    any ``protocol://``) or the path of a scheduler file (``dask scheduler --scheduler-file``)."""
    text = address.strip()
    if not text:
        raise ConfigError("--scheduler: expected a Dask scheduler address (tcp://host:8786) or a scheduler file")
    if "://" in text:
        return {"address": text}
    path = Path(text).expanduser()
    if path.is_file():
        return {"scheduler_file": str(path.resolve())}
    if re.fullmatch(r"[\w.\-]+:\d+|\[[0-9a-fA-F:]+\]:\d+", text):
        return {"address": f"tcp://{text}"}
    raise ConfigError(f"--scheduler {text}: not a Dask scheduler address (tcp://host:8786) nor an existing "
                      "scheduler file")


@contextmanager
def _quiet_dask(level: int) -> Iterator[None]:
    """Dask's own loggers at ``level`` (errors only unless ``-v``) for the batch's duration."""
    loggers = [logging.getLogger(n) for n in ("distributed", "tornado")]
    old = [lg.level for lg in loggers]
    for lg in loggers:
        lg.setLevel(level)
    try:
        yield
    finally:
        for lg, lv in zip(loggers, old):
            lg.setLevel(lv)


def _call_with_timeout(fn: Callable[[], Any], timeout: float) -> Any:
    """``fn()`` in a helper thread; None when it has not returned within ``timeout`` seconds."""
    box: list[Any] = []

    def target() -> None:
        try:
            box.append(fn())
        except Exception as exc:  # noqa: BLE001 - the caller decides
            log.debug("dask call failed: %s", exc)

    t = threading.Thread(target=target, name="mocorecon-dask-call", daemon=True)
    t.start()
    t.join(timeout)
    return box[0] if box else None


class DaskBatch:
    """Run batch jobs as Dask tasks on a local cluster it starts or on an existing one.

    Parameters
    ----------
    scheduler : str, optional
        An existing scheduler's address or scheduler file; None starts a ``LocalCluster``.
    n_workers : int
        Workers of the local cluster (single-threaded processes, each job with
        :func:`threads_per_job` threads).
    debug : bool
        Workers print the traceback of a job's unexpected error.
    verbose : bool
        Keep Dask's warnings in the log.
    """

    def __init__(self, scheduler: str | None = None, n_workers: int = 2, *, debug: bool = False,
                 verbose: bool = False) -> None:
        self.scheduler = scheduler
        self.kind = "local" if scheduler is None else "external"
        self.n_workers = n_workers
        self.threads = threads_per_job(n_workers) if scheduler is None else None
        self.debug = debug
        self.batch_id = uuid.uuid4().hex[:12]
        self.cluster: Any = None
        self.client: Any = None
        self.futures: dict[str, Any] = {}  # task key -> future, while not collected
        self.names: dict[str, str] = {}  # task key -> job name
        self.configs: dict[str, Any] = {}  # task key -> config
        self.start_s: float | None = None
        self._quiet = _quiet_dask(logging.WARNING if verbose else logging.ERROR)
        self._quieted = False

    # ---------------------------------------------------------------- start
    def start(self, message: Callable[[str], None] | None = None) -> None:
        """Start or connect to the cluster and check every worker's mocorecon version.

        Raises
        ------
        ConfigError
            The scheduler cannot be reached, or a worker runs another mocorecon version (or
            none): nothing was submitted.
        """
        import dask
        import distributed

        if not self._quieted:
            self._quiet.__enter__()
            self._quieted = True
        t = time.perf_counter()
        if self.scheduler is None:
            n = self.threads or 1
            env = {v: str(n) for v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
            env["MOCORECON_JOBS"] = str(self.n_workers)  # memory_bound: the available memory / N
            # a job that kills its worker (out of memory) fails; it is not run again elsewhere
            with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
                self.cluster = distributed.LocalCluster(
                    n_workers=self.n_workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                    # no dashboard; the scheduler's HTTP server (which starts anyway) on a free
                    # port of 127.0.0.1: dashboard_address=None would mean port 8787, and when that
                    # is taken (another cluster) Dask warns and binds another
                    dashboard_address="127.0.0.1:0", scheduler_kwargs={"dashboard": False},
                    memory_limit=0, silence_logs=logging.getLogger("distributed").level, env=env)
            self.client = distributed.Client(self.cluster, set_as_default=False)
            self.client.register_plugin(_local_worker_plugin())
        else:
            kwargs = scheduler_kwargs(self.scheduler)
            where = kwargs.get("address") or kwargs.get("scheduler_file")
            try:
                self.client = distributed.Client(**kwargs, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
            except (OSError, TimeoutError, ValueError) as exc:
                raise ConfigError(f"--scheduler {where}: cannot connect to the Dask scheduler "
                                  f"({' '.join(str(exc).split()) or type(exc).__name__}); no job was run") from None
            if not self.client.nthreads():
                if message is not None:
                    message(f"batch: waiting for a worker to join the Dask scheduler at {where}")
                self.client.wait_for_workers(1)
        self.check_versions()
        self.start_s = time.perf_counter() - t
        log.info("batch: %s Dask cluster with %d workers ready in %.1f s", self.kind, len(self.client.nthreads()),
                 self.start_s)

    def check_versions(self) -> None:
        """Refuse (:class:`ConfigError`) when a worker's mocorecon version is not this one."""
        got = self.client.run(_version_probe(), on_error="return")
        bad = {addr: v for addr, v in sorted(got.items()) if v != __version__}
        if not bad:
            return
        addr, v = next(iter(bad.items()))
        what = ("has no mocorecon installed" if v is None else
                f"cannot run mocorecon ({type(v).__name__}: {v})" if isinstance(v, BaseException) else
                f"runs mocorecon {v}")
        more = f" (and {len(bad) - 1} more)" if len(bad) > 1 else ""
        raise ConfigError(f"Dask worker {addr} {what}{more}, this is mocorecon {__version__}: every worker needs the "
                          "same version; no job was run")

    # ---------------------------------------------------------------- jobs
    def submit(self, jobs: Sequence[tuple[str, Any]]) -> None:
        """Submit every job (name, config), in order: the first ones run first."""
        from ..io.outputs import input_files

        n = len(jobs)
        by_host: dict[str, int] = {}
        for addr, slots in self.client.nthreads().items():
            by_host[_host(addr)] = by_host.get(_host(addr), 0) + int(slots)
        jobs_by_host = tuple(sorted(by_host.items()))
        for i, (name, cfg) in enumerate(jobs):
            key = f"mocorecon-{self.batch_id}-{i}"
            inputs = tuple(str(p) for k, p in input_files(cfg).items() if k != "config" and os.path.exists(p))
            task = _Task(self.batch_id, key, name, __version__, self.threads, inputs, self.debug, jobs_by_host)
            self.names[key] = name
            self.configs[key] = cfg
            self.futures[key] = self.client.submit(_worker_job, task, cfg, key=key, pure=False, priority=n - i,
                                                   retries=0)

    def _outcome(self, fut: Any) -> tuple[str, str, float | None, list[str]]:
        import distributed

        if fut.status == "finished":
            try:
                status, detail, seconds, notes = fut.result()
            except Exception as exc:  # noqa: BLE001 - its result could not be fetched
                return "failed", f"its result was lost ({type(exc).__name__}: {exc})", None, []
            if status == "ok" and not Path(detail).exists():
                return ("failed", f"the worker wrote {detail}, which this machine does not see (the workers need "
                                  "the outputs on a filesystem they share)", seconds, notes)
            return status, detail, seconds, notes
        if fut.status == "cancelled":
            return "failed", "cancelled by the Dask scheduler", None, []
        exc = fut.exception()
        if isinstance(exc, distributed.KilledWorker):
            return "failed", "its Dask worker died (out of memory? see the worker's log)", None, []
        return "failed", f"{type(exc).__name__}: {' '.join(str(exc).split())}", None, []

    def wait(self, timeout: float = 0.5) -> list[tuple[str, str, str, float | None, list[str]]]:
        """The jobs finished since the last call (name, status, detail, seconds, warnings),
        waiting up to ``timeout`` seconds for one."""
        deadline = time.monotonic() + timeout
        while True:
            done = [key for key, fut in self.futures.items() if fut.done()]
            if done or not self.futures or time.monotonic() >= deadline:
                break
            time.sleep(0.05)
        out = []
        for key in done:
            fut = self.futures.pop(key)
            out.append((self.names[key], *self._outcome(fut)))
            fut.release()
        return out

    @property
    def busy(self) -> bool:
        return bool(self.futures)

    # ---------------------------------------------------------------- stop
    def stop(self, what: str) -> tuple[dict[str, Outcome], list[str]]:
        """After an interrupt: cancel the queued jobs, stop the running ones, close.

        Returns the outcome of every job not yet collected (``cancelled``, ``interrupted``, or
        how it ended in the meantime) and the warnings of those that finished.
        """
        from ..io.outputs import remove_temporaries

        out: dict[str, Outcome] = {}
        notes: list[str] = []
        if self.client is None:
            return out, notes
        running: dict[str, float] = {}
        got = _call_with_timeout(lambda: self.client.run(_stop_batch, self.batch_id, what, on_error="ignore"), 5.0)
        for per_worker in (got or {}).values():
            running.update(per_worker)
        queued = [key for key, fut in self.futures.items() if key not in running and not fut.done()]
        # (no reason=: Client.cancel of the distributed releases of early 2024 takes none)
        _call_with_timeout(lambda: self.client.cancel([self.futures[k] for k in queued]), 5.0)
        for key in queued:
            out[self.names[key]] = ("cancelled", "not started", None)
            self.futures.pop(key)
        t_stop = time.perf_counter()
        deadline = time.monotonic() + STOP_GRACE_S[self.kind]
        while self.futures and time.monotonic() < deadline:
            for name, status, detail, seconds, job_notes in self.wait(0.2):
                out[name] = (status, detail, seconds)
                notes += [f"{name}: {n}" for n in job_notes]
        left = dict(self.futures)
        self.futures.clear()
        if self.kind == "local":
            if left:  # end the workers still running a job, then close
                _call_with_timeout(lambda: self.client.run(_no_restart, nanny=True, on_error="ignore"), 5.0)
                _call_with_timeout(lambda: self.client.run(_exit_if_running, self.batch_id, on_error="ignore"), 5.0)
            self.close()
        for key in left:
            seconds = running.get(key, 0.0) + time.perf_counter() - t_stop if key in running else None
            if self.kind == "local":
                remove_temporaries(self.configs[key])
                out[self.names[key]] = ("interrupted", f"stopped by {what}", seconds)
            else:
                out[self.names[key]] = ("interrupted", f"stopped by {what}; still running on its Dask worker, where "
                                                       "it stops at its next CG iteration", seconds)
        return out, notes

    def close(self) -> None:
        """Close the client and the local cluster (idempotent)."""
        client, cluster = self.client, self.cluster
        self.client = self.cluster = None
        try:
            if client is not None:
                client.close(timeout=10)
            if cluster is not None:
                cluster.close(timeout=10)
        except Exception as exc:  # noqa: BLE001 - closing is best effort
            log.debug("closing the Dask cluster: %s", exc)
        finally:
            if self._quieted:
                self._quieted = False
                self._quiet.__exit__(None, None, None)

