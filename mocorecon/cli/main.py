"""The ``mocorecon`` command line (nibabel style: ``main(argv=None)`` returns the exit code).

Commands: ``recon``, ``batch``, ``simulate``, ``demo``, ``info``. Errors print one line
naming the file, key or line and the cause; exit 2 for usage/config problems, 1 for data
problems; ``--debug`` shows the traceback.

SIGINT and SIGTERM stop a command cleanly (:mod:`mocorecon.signals`): temporary files are
removed, no output is replaced, and the exit status is 130 or 143. ``batch --jobs N`` runs its
jobs in worker processes that it stops on an interrupt (and that stop themselves when the
parent disappears), then prints the table of what finished.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
import time
import traceback
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from .._version import __version__
from ..errors import ConfigError, MocoreconError
from ..options import BACKENDS, COIL_MODES, DEVICES, KSPACE_SIGNS, TRACKING_FORMATS
from ..signals import Interrupted, exit_code_for, ignored_signals, signals_as_exceptions

log = logging.getLogger("mocorecon")


class _Parser(argparse.ArgumentParser):
    """argparse that raises ConfigError (exit 2, one line) instead of exiting."""

    def error(self, message: str) -> None:  # type: ignore[override]
        raise ConfigError(f"{self.prog}: {message}")


class Progress:
    """One-line progress on stderr: in place on a terminal, every few steps otherwise."""

    def __init__(self, stream: Any = None, quiet: bool = False) -> None:
        self.stream = stream or sys.stderr
        self.quiet = quiet
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self._last = 0.0

    def line(self, text: str, final: bool = False) -> None:
        if self.quiet:
            return
        if self.tty:
            self.stream.write("\r\033[K" + text + ("\n" if final else ""))
        elif final or time.monotonic() - self._last > 2.0:
            self.stream.write(text + "\n")
            self._last = time.monotonic()
        self.stream.flush()

    def cg(self, label: str, it: int, total: int, rel: float) -> None:
        n = 24
        fill = int(n * it / max(total, 1))
        self.line(f"{label}: CG [{'#' * fill}{'.' * (n - fill)}] {it}/{total} residual {rel:.2e}",
                  final=it >= total)


# ----------------------------------------------------------------------------------- recon
def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output")
    p.add_argument("-q", "--quiet", action="store_true", help="only errors")
    p.add_argument("--debug", action="store_true", help="show tracebacks")


_FLAG_KEYS = {
    "kspace": "kspace", "tracking": "tracking", "tracking_format": "tracking_format",
    "cross_calibration": "cross_calibration", "clock_offset": "clock_offset", "out": "output",
    "iterations": "iterations", "lambda_": "lambda", "device": "device", "backend": "backend",
    "coil_mode": "coil_mode", "reference_time": "reference_time", "tick": "tick",
    "kspace_sign": "kspace_sign", "motion_plot": "motion_plot", "coil_maps": "coil_maps",
}


def _recon_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("recon", help="reconstruct one dataset (YAML config and/or flags)",
                       description="Reconstruct one dataset. Flags override the config's keys.")
    p.add_argument("config", nargs="?", type=Path, help="YAML config (optional)")
    p.add_argument("--kspace", help="ISMRMRD HDF5 file")
    p.add_argument("--tracking", help="motion log")
    p.add_argument("--tracking-format", choices=TRACKING_FORMATS)
    p.add_argument("--cross-calibration", help="4x4 patient_from_device text matrix, or 'identity' (required "
                   "for csv and matrices logs)")
    p.add_argument("--clock-offset", type=float, help="log time + offset = scanner time (s)")
    p.add_argument("--reference-time", type=float, help="scanner time (s) of the reference pose")
    p.add_argument("--tick", type=float, help="time-stamp tick (s), default 0.0025")
    p.add_argument("--out", help="output NIfTI (.nii or .nii.gz)")
    p.add_argument("--no-motion-correction", action="store_true", help="ignore the motion log")
    p.add_argument("--iterations", type=int, help="CG iterations")
    p.add_argument("--lambda", dest="lambda_", type=float, help="relative Tikhonov weight")
    p.add_argument("--device", choices=DEVICES)
    p.add_argument("--backend", choices=BACKENDS)
    p.add_argument("--coil-mode", choices=COIL_MODES)
    p.add_argument("--coil-maps", help="coil maps (.npy or NIfTI)")
    p.add_argument("--kspace-sign", choices=KSPACE_SIGNS)
    p.add_argument("--complex", action="store_true", help="write complex64 instead of magnitude")
    p.add_argument("--clamp", action="store_true", help="clamp readouts outside the log to its end poses")
    p.add_argument("--motion-plot", help="write a PNG of the motion parameters")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override any config key")
    _add_common(p)
    return p


def _overrides(args: argparse.Namespace) -> dict[str, Any]:
    from ..pipeline.config import parse_override

    ov: dict[str, Any] = {}
    for attr, key in _FLAG_KEYS.items():
        v = getattr(args, attr, None)
        if v is not None:
            ov[key] = v
    if getattr(args, "no_motion_correction", False):
        ov["motion_correction"] = False
    if getattr(args, "complex", False):
        ov["complex"] = True
    if getattr(args, "clamp", False):
        ov["out_of_range"] = "clamp"
    for item in getattr(args, "set", []) or []:
        k, v = parse_override(item)
        ov[k] = v
    return ov


def _cmd_recon(args: argparse.Namespace, progress: Progress) -> int:
    from ..pipeline.config import config_from_dict, load_config
    from ..pipeline.run import reconstruct

    ov = _overrides(args)
    if args.config is not None:
        cfg = load_config(args.config, overrides=ov)
    else:
        if "kspace" not in ov:
            raise ConfigError("recon: give a CONFIG.yaml or --kspace")
        cfg = config_from_dict(ov, source="command line", base=Path.cwd())
    t = time.perf_counter()
    res = reconstruct(cfg, write=True, progress=progress.cg)
    s = res.stats
    msg = (f"wrote {res.outputs[0]} ({'x'.join(map(str, res.image.shape))}, {s['backend']}, "
           f"{s['solver'][0]['iterations']} iterations, {time.perf_counter() - t:.1f} s)")
    if "motion" in s:
        m = s["motion"]
        msg += f"; motion up to {m['max_rotation_deg']:.2f} deg / {m['max_translation_mm']:.2f} mm corrected"
    if not args.quiet:
        print(msg)
    return 0


# ----------------------------------------------------------------------------------- batch
def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a whole number >= 1, got {value}")
    return value


def _batch_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("batch", help="run many jobs from a batch YAML",
                       description="Run the jobs of a batch file (shared 'defaults', a list of 'jobs'). Every job "
                                   "is validated, and duplicate outputs refused, before the first one runs.")
    p.add_argument("jobs_file", type=Path, metavar="JOBS.yaml")
    p.add_argument("--jobs", type=_positive_int, default=1, help="jobs run in parallel (processes, >= 1)")
    p.add_argument("--resume", action="store_true",
                   help="skip jobs whose outputs were made from the same parameters, inputs and version")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a key in every job")
    _add_common(p)
    return p


def _run_job(cfg: Any, progress: Callable[..., None] | None = None, debug: bool = False) -> tuple[str, str]:
    """Run one job; returns (status, detail). Never raises an error (a batch reports every
    failure); an interrupt (:class:`KeyboardInterrupt`) propagates."""
    from ..pipeline.run import reconstruct

    try:
        res = reconstruct(cfg, write=True, progress=progress)
        return "ok", str(res.outputs[0])
    except MocoreconError as exc:
        return "failed", str(exc)
    except Exception as exc:  # noqa: BLE001 - a batch reports every failure and goes on
        if debug:
            traceback.print_exc()
        return "failed", f"{type(exc).__name__}: {exc}"


def _watch_parent(parent_pid: int) -> None:
    """Stop this worker (SIGTERM to itself, so it cleans up) when its parent is gone."""
    try:  # Linux: the kernel sends SIGTERM when the parent dies
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGTERM))  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass

    def watch() -> None:
        while True:
            if os.getppid() != parent_pid:
                os.kill(os.getpid(), signal.SIGTERM)
                return
            time.sleep(0.5)

    threading.Thread(target=watch, name="mocorecon-parent-watch", daemon=True).start()
    if os.getppid() != parent_pid:  # died before the watch started
        os.kill(os.getpid(), signal.SIGTERM)


def _worker(conn: Any, parent_pid: int) -> None:
    """A batch worker process: runs the jobs its parent sends, one at a time, until ``None``.

    SIGINT is ignored (a terminal's Ctrl-C reaches the whole process group; the parent decides);
    SIGTERM from the parent raises :class:`Interrupted`, which removes the job's temporaries.
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    with signals_as_exceptions():
        _watch_parent(parent_pid)
        try:
            while True:
                msg = conn.recv()
                if msg is None:
                    return
                name, cfg = msg
                conn.send((name, *_run_job(cfg)))
        except (KeyboardInterrupt, EOFError, BrokenPipeError):
            return
        finally:
            conn.close()


class _Pool:
    """At most ``n`` spawned worker processes that take jobs one at a time (see :func:`_worker`)."""

    def __init__(self, n: int) -> None:
        import multiprocessing

        self.n = n
        # spawn, not fork: a forked child of a process with OpenMP/torch threads can hang
        self.ctx = multiprocessing.get_context("spawn")
        self.idle: list[tuple[Any, Any]] = []
        self.busy: dict[Any, tuple[Any, str]] = {}  # conn -> (process, job name)

    def _start(self) -> tuple[Any, Any]:
        parent_end, child_end = self.ctx.Pipe()
        proc = self.ctx.Process(target=_worker, args=(child_end, os.getpid()), daemon=True,
                                name="mocorecon-batch-worker")
        proc.start()
        child_end.close()
        return proc, parent_end

    def submit(self, name: str, cfg: Any) -> None:
        proc, conn = self.idle.pop() if self.idle else self._start()
        conn.send((name, cfg))
        self.busy[conn] = (proc, name)

    def can_take(self) -> bool:
        return len(self.busy) < self.n

    def wait(self, timeout: float = 0.5) -> list[tuple[str, str, str]]:
        """Finished jobs as (name, status, detail); a dead worker fails its job."""
        from multiprocessing.connection import wait

        done: list[tuple[str, str, str]] = []
        sentinels = {proc.sentinel: conn for conn, (proc, _) in self.busy.items()}
        for ready in wait([*self.busy, *sentinels], timeout=timeout):
            conn = sentinels.get(ready, ready)
            if conn not in self.busy:
                continue
            proc, name = self.busy[conn]
            try:
                got = conn.recv() if conn.poll() else None
            except (EOFError, OSError):
                got = None
            del self.busy[conn]
            if got is not None:
                done.append(got)
                self.idle.append((proc, conn))
            else:
                proc.join(timeout=5)
                done.append((name, "failed", f"worker died (exit code {proc.exitcode}; out of memory?)"))
                conn.close()
        return done

    def running(self) -> list[str]:
        return [name for _, name in self.busy.values()]

    def stop(self) -> None:
        """Stop every worker: idle ones are told to exit, busy ones get SIGTERM (they remove
        their temporaries), then SIGKILL after 10 s."""
        for _proc, conn in self.idle:
            try:
                conn.send(None)
            except OSError:
                pass
        procs = [proc for proc, _ in self.idle] + [proc for proc, _ in self.busy.values()]
        for proc, _ in self.busy.values():
            proc.terminate()
        deadline = time.monotonic() + 10.0
        for proc in procs:
            proc.join(timeout=max(0.1, deadline - time.monotonic()))
            if proc.is_alive():
                proc.kill()
                proc.join(timeout=5)
        for conn in [c for _, c in self.idle] + list(self.busy):
            conn.close()
        self.idle.clear()
        self.busy.clear()


def _validate_batch(jobs: list[Any]) -> dict[str, tuple[str, str]]:
    """Every job valid, no two writing the same file, outputs checked: a :class:`ConfigError`
    (exit 2) before the first job; an output folder that cannot be written fails its job only."""
    from ..errors import InputError
    from ..io.outputs import check_batch_outputs, plan_outputs

    bad = [job for job in jobs if job.config is None]
    if bad:
        more = f" (and {len(bad) - 1} more invalid job{'s' if len(bad) > 2 else ''})" if len(bad) > 1 else ""
        raise ConfigError(f"{bad[0].error}{more}; no job was run")
    check_batch_outputs([(job.name, job.config) for job in jobs])
    failed: dict[str, tuple[str, str]] = {}
    for job in jobs:
        try:
            plan_outputs(job.config, with_fingerprint=False)
        except ConfigError as exc:
            raise ConfigError(f"job '{job.name}': {exc}; no job was run") from None
        except InputError as exc:
            failed[job.name] = ("failed", str(exc))
    return failed


def _cmd_batch(args: argparse.Namespace, progress: Progress) -> int:
    from ..io.outputs import remove_temporaries, up_to_date
    from ..pipeline.config import load_batch, parse_override

    ov = dict(parse_override(s) for s in args.set)
    jobs = load_batch(args.jobs_file, ov)
    results = _validate_batch(jobs)
    by_name = {job.name: job for job in jobs}
    todo = []
    for job in jobs:
        if job.name in results:
            continue
        if args.resume:
            ok, why = up_to_date(job.config)
            if ok:
                results[job.name] = ("skipped", why)
                continue
            log.info("%s: running (%s)", job.name, why)
        todo.append(job)
    n = len(jobs)

    def bar() -> None:
        done = len(results)
        fill = int(20 * done / max(n, 1))
        progress.line(f"batch [{'#' * fill}{'.' * (20 - fill)}] {done}/{n} jobs", final=done == n)

    bar()
    interrupted: BaseException | None = None
    queue = list(todo)
    running: list[str] = []
    pool = _Pool(args.jobs) if args.jobs > 1 and len(todo) > 1 else None
    try:
        if pool is not None:
            while queue or pool.busy:
                while queue and pool.can_take():
                    job = queue.pop(0)
                    pool.submit(job.name, job.config)
                for name, status, detail in pool.wait():
                    results[name] = (status, detail)
                    bar()
        else:
            while queue:
                job = queue.pop(0)
                running = [job.name]
                label = f"[{job.name}]"
                results[job.name] = _run_job(
                    job.config, lambda s, it, tot, rel, label=label: progress.cg(f"{label} {s}", it, tot, rel),
                    args.debug)
                running = []
                bar()
    except KeyboardInterrupt as exc:  # SIGINT or SIGTERM (Interrupted): stop, clean up, report
        interrupted = exc
    except BaseException:
        if pool is not None:
            pool.stop()
        raise
    with ignored_signals():  # a second Ctrl-C must not cut the cleanup or the report short
        if interrupted is not None:
            if pool is not None:
                running = pool.running()
                pool.stop()
            what = interrupted.args[0] if isinstance(interrupted, Interrupted) else "SIGINT"
            for name in running:
                remove_temporaries(by_name[name].config)
                results[name] = ("interrupted", f"stopped by {what}")
            for job in queue:
                results[job.name] = ("cancelled", "not started")
        elif pool is not None:
            pool.stop()
        return _batch_report(jobs, results, progress, interrupted)


def _batch_report(jobs: list[Any], results: dict[str, tuple[str, str]], progress: Progress,
                  interrupted: BaseException | None) -> int:
    """Print the table of every job's outcome; returns the exit status."""
    if progress.tty:
        progress.stream.write("\n")
    n = len(jobs)
    width = max(len(job.name) for job in jobs)
    print(f"{'job':<{width}}  {'status':<11}  detail")
    for job in jobs:
        status, detail = results.get(job.name, ("cancelled", "not started"))
        print(f"{job.name:<{width}}  {status:<11}  {detail}")
    failed = [job.name for job in jobs if results.get(job.name, ("",))[0] == "failed"]
    ok = sum(1 for job in jobs if results.get(job.name, ("",))[0] in ("ok", "skipped"))
    summary = f"{ok} of {n} jobs ok" + (f", {len(failed)} failed: " + ", ".join(failed) if failed else "")
    if interrupted is not None:
        stopped = sum(1 for job in jobs if results.get(job.name, ("cancelled",))[0] in ("interrupted", "cancelled"))
        print(summary + f"; interrupted, {stopped} not finished")
        sys.stdout.flush()
        return exit_code_for(interrupted)
    print(summary)
    return 1 if failed else 0


# ------------------------------------------------------------------------ simulate / demo / info
def _simulate_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("simulate", help="write a realistic simulated dataset",
                       description="Write an ISMRMRD file with analytic k-space, a tracking log, the "
                                   "cross-calibration, the ground truth and a ready config.")
    p.add_argument("outdir", type=Path)
    p.add_argument("--scenario", choices=["default", "paper"], default="default")
    p.add_argument("--matrix", type=int, nargs=3, metavar=("NR", "NP", "NS"))
    p.add_argument("--coils", type=int, default=8)
    p.add_argument("--motion", choices=["nod", "drift", "step", "random", "two_positions", "none"], default=None,
                   help="motion profile (default: the scenario's)")
    p.add_argument("--max-rotation", type=float, default=None, help="largest rotation (deg)")
    p.add_argument("--max-translation", type=float, default=None, help="largest translation (mm)")
    p.add_argument("--tracking-format", choices=["csv", "xpace"], default="csv")
    p.add_argument("--seed", type=int, default=0)
    _add_common(p)
    return p


def _cmd_simulate(args: argparse.Namespace, progress: Progress) -> int:
    from ..sim.simulate import simulate

    kw: dict[str, Any] = dict(scenario=args.scenario, n_coils=args.coils, motion=args.motion,
                              max_rotation_deg=args.max_rotation, max_translation_mm=args.max_translation,
                              tracking_format=args.tracking_format, seed=args.seed,
                              progress=(None if args.quiet else (lambda s: progress.line(s, final=True))))
    if args.matrix:
        kw["matrix"] = tuple(args.matrix)
    res = simulate(args.outdir, **kw)
    if not args.quiet:
        print(f"wrote simulated dataset to {args.outdir}: run  mocorecon recon {res.config}")
    return 0


def _demo_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("demo", help="simulate, reconstruct with and without correction, compare",
                       description="Simulate a moving phantom, reconstruct it motion-free, uncorrected and "
                                   "corrected, print NRMSE/SSIM against the truth and write a comparison PNG.")
    p.add_argument("outdir", nargs="?", type=Path, default=Path("mocorecon_demo"))
    p.add_argument("--iterations", type=int, default=15)
    p.add_argument("--device", choices=DEVICES, default="cpu")
    p.add_argument("--scenario", choices=["default", "paper"], default="default")
    _add_common(p)
    return p


def _cmd_demo(args: argparse.Namespace, progress: Progress) -> int:
    from ..pipeline.demo import run_demo

    run_demo(args.outdir, iterations=args.iterations, device=args.device, scenario=args.scenario,
             progress=progress, quiet=args.quiet)
    return 0


def _info_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("info", help="summarise an ISMRMRD file or a tracking log")
    p.add_argument("file", type=Path)
    p.add_argument("--tick", type=float, default=2.5e-3)
    _add_common(p)
    return p


def _cmd_info(args: argparse.Namespace, progress: Progress) -> int:
    from ..errors import InputError

    path = args.file
    if not path.exists():
        raise InputError(f"{path}: file not found")
    if path.is_dir():
        raise InputError(f"{path}: is a folder; info takes an ISMRMRD file or a tracking log")
    with open(path, "rb") as f:
        magic = f.read(8)
    if magic == b"\x89HDF\r\n\x1a\n":
        from ..io.ismrmrd import summarize_ismrmrd

        print(summarize_ismrmrd(str(path), tick_s=args.tick))
        return 0
    from ..io.tracking import read_tracking

    tl = read_tracking(str(path), "auto")
    import numpy as np
    import torch

    from ..motion.readout_motion import motion_summary

    P = torch.from_numpy(tl.poses)
    rel = P @ torch.linalg.inv(P[:1])
    m = motion_summary(rel)
    dt = np.diff(tl.times_s)
    print(f"{path}: tracking log, format {tl.format}\n"
          f"  samples: {len(tl)} (missing {tl.n_missing})\n"
          f"  time span: {tl.times_s[0]:.3f} .. {tl.times_s[-1]:.3f} s (log clock), "
          f"{tl.times_s[-1] - tl.times_s[0]:.2f} s, median rate {1 / np.median(dt) if dt.size else 0:.1f} Hz\n"
          f"  motion relative to the first pose (device frame): up to {m['max_rotation_deg']:.3f} deg, "
          f"{m['max_translation_mm']:.3f} mm")
    return 0


def _validate_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("validate", help="run the shipped validation suite",
                       description="Simulate a fixed matrix of analytic scenarios with the independent simulator, "
                                   "reconstruct each through the recon path, print a table and exit non-zero "
                                   "when a scenario misses its threshold.",
                       epilog="examples:\n  mocorecon validate --quick\n  mocorecon validate --only moderate paper "
                              "--keep validation/",
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="smaller grids and fewer scenarios (under 3 minutes)")
    p.add_argument("--only", nargs="+", metavar="NAME", help="run only these scenarios")
    p.add_argument("--keep", type=Path, metavar="DIR", help="keep the data sets and images in DIR")
    _add_common(p)
    return p


def _cmd_validate(args: argparse.Namespace, progress: Progress) -> int:
    from ..pipeline.validate import FULL, QUICK, format_table, run_validation

    names = {s.name for s in (QUICK if args.quick else FULL)}
    unknown = sorted(set(args.only or []) - names)
    if unknown:
        raise ConfigError(f"validate --only: unknown scenario {', '.join(unknown)} "
                          f"(choose from {', '.join(sorted(names))})")
    rows = run_validation(quick=args.quick, workdir=args.keep, only=args.only,
                          progress=None if args.quiet else (lambda s: progress.line(s, final=True)))
    print(format_table(rows))
    return 0 if all(r.passed for r in rows) else 1


# ------------------------------------------------------------------------------------ main
_COMMANDS: dict[str, tuple[Callable[[Any], argparse.ArgumentParser], Callable[..., int]]] = {
    "recon": (_recon_parser, _cmd_recon),
    "batch": (_batch_parser, _cmd_batch),
    "simulate": (_simulate_parser, _cmd_simulate),
    "demo": (_demo_parser, _cmd_demo),
    "info": (_info_parser, _cmd_info),
    "validate": (_validate_parser, _cmd_validate),
}


def _get_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="mocorecon", description="Retrospective motion-corrected MRI reconstruction.")
    p.add_argument("--version", action="version", version=f"mocorecon {__version__}")
    sub = p.add_subparsers(dest="command", parser_class=_Parser, metavar="COMMAND")
    for make, _ in _COMMANDS.values():
        make(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the exit status (0 ok, 1 data problem, 2 usage/config problem)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    try:
        args = _get_parser().parse_args(argv)
    except ConfigError as exc:
        print(f"mocorecon: error: {exc}", file=sys.stderr)
        return 2
    except SystemExit as exc:  # --help / --version
        return int(exc.code or 0)
    except KeyboardInterrupt as exc:
        return exit_code_for(exc)
    if args.command is None:
        _get_parser().print_help(sys.stderr)
        return 2
    level = logging.ERROR if args.quiet else (logging.DEBUG if args.verbose > 1 else
                                             logging.INFO if args.verbose == 1 else logging.WARNING)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s", force=True)
    logging.captureWarnings(True)
    progress = Progress(quiet=args.quiet)
    try:
        with signals_as_exceptions():
            return _COMMANDS[args.command][1](args, progress)
    except MocoreconError as exc:
        if debug:
            traceback.print_exc()
        print(f"mocorecon: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt as exc:
        what = f" by {exc.args[0]}" if isinstance(exc, Interrupted) else ""
        print(f"mocorecon: interrupted{what}", file=sys.stderr)
        return exit_code_for(exc)
    except Exception as exc:  # noqa: BLE001 - one line unless --debug
        if debug:
            traceback.print_exc()
        print(f"mocorecon: error: {type(exc).__name__}: {exc} (run with --debug for the traceback)",
              file=sys.stderr)
        return 1
    finally:
        logging.captureWarnings(False)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
