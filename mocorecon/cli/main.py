"""The ``mocorecon`` command line (nibabel style: ``main(argv=None)`` returns the exit code).

Commands: ``recon``, ``batch``, ``simulate``, ``demo``, ``info``, ``validate``. Errors print one
line naming the file, key or line and the cause; exit 2 for usage/config problems, 1 for data
problems; ``--debug`` shows the traceback. Warnings about the input print as one line,
``mocorecon: warning: ...`` (and go into the sidecar's ``warnings``); ``-q`` hides them.

SIGINT and SIGTERM stop a command cleanly (:mod:`mocorecon.signals`): temporary files are
removed, no output is replaced, and the exit status is 130 or 143. ``batch --jobs N`` runs its
jobs on a local Dask cluster of N worker processes, ``batch --scheduler ADDRESS`` on an existing
one (:mod:`mocorecon.pipeline.batch`); an interrupt cancels the queued jobs and stops the running
ones (local workers also stop when the batch disappears), then the table of what finished prints.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import sys
import time
import traceback
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from .._version import __version__
from ..errors import ConfigError, InputError, MocoreconError
from ..memory import tune_allocator
from ..options import (
    BACKENDS,
    COIL_MAP_METHODS,
    COIL_MAPS_FRAMES,
    COIL_MODES,
    DENSITY_COMPENSATIONS,
    DEVICES,
    KSPACE_SIGNS,
    PRECONDITIONERS,
    TRACKING_FORMATS,
    TRAJECTORY_UNITS,
)
from ..signals import Interrupted, exit_code_for, ignored_signals, signals_as_exceptions

log = logging.getLogger("mocorecon")

_PACKAGE_DIR = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class _Parser(argparse.ArgumentParser):
    """argparse that raises ConfigError (exit 2, one line) instead of exiting."""

    def error(self, message: str) -> None:  # type: ignore[override]
        # the error line already starts "mocorecon: error:"; a subcommand's name stays
        command = self.prog.removeprefix("mocorecon").strip()
        raise ConfigError(f"{command}: {message}" if command else message)


class _HelpFormatter(argparse.HelpFormatter):
    """Descriptions wrapped, example epilogs (``examples:``) kept as written, and
    ``(default: X)`` after every option that has a meaningful default (not None, False, a
    count or an empty list). Options whose default comes from the config (``recon``'s) write it
    in their help text instead."""

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        if text.startswith("examples:"):
            return "".join(indent + line for line in text.splitlines(keepends=True))
        return super()._fill_text(text, width, indent)

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        default = action.default
        if ("%(default)" in text or "default:" in text or not action.option_strings
                or default is None or default is False or default is argparse.SUPPRESS or default == []
                or isinstance(action, argparse._CountAction)):
            return text
        return text + " (default: %(default)s)"


def _plural(n: int, noun: str) -> str:
    """``1 iteration``, ``2 iterations``."""
    return f"{n} {noun}{'' if n == 1 else 's'}"


class Progress:
    """One-line progress on stderr: in place on a terminal, every few steps otherwise."""

    def __init__(self, stream: Any = None, quiet: bool = False) -> None:
        self.stream = stream or sys.stderr
        self.quiet = quiet
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self._last = 0.0
        self._open = False  # a terminal line is being updated in place

    def line(self, text: str, final: bool = False) -> None:
        if self.quiet:
            return
        if self.tty:
            self.stream.write("\r\033[K" + text + ("\n" if final else ""))
            self._open = not final
        elif final or time.monotonic() - self._last > 2.0:
            self.stream.write(text + "\n")
            self._last = time.monotonic()
        self.stream.flush()

    def message(self, text: str) -> None:
        """A line of its own (a warning), also in the middle of an in-place progress line."""
        if self.quiet:
            return
        if self.tty and self._open:
            self.stream.write("\r\033[K")
            self._open = False
        self.stream.write(text + "\n")
        self.stream.flush()

    def cg(self, label: str, it: int, total: int, rel: float) -> None:
        """A CG bar ``it/total``; ``it >= total`` ends the solve: ``label: N iterations, residual r``."""
        if it >= total:
            self.line(f"{label}: {_plural(it, 'CG iteration')}, residual {rel:.2e}", final=True)
            return
        n = 24
        fill = int(n * it / max(total, 1))
        self.line(f"{label}: CG [{'#' * fill}{'.' * (n - fill)}] {it}/{total} residual {rel:.2e}")


def _is_ours(filename: str) -> bool:
    return os.path.abspath(filename).startswith(_PACKAGE_DIR + os.sep)


def _warning_printer(progress: Progress) -> Callable[..., None]:
    """``warnings.showwarning`` for the CLI: mocorecon's warnings as one line each,
    ``mocorecon: warning: ...``, once per text; other packages' warnings go to the log (-v)."""
    seen: set[str] = set()

    def show(message: Warning | str, category: type[Warning], filename: str, lineno: int,
             file: Any = None, line: str | None = None) -> None:
        text = " ".join(str(message).split())
        if not _is_ours(filename):
            log.info("%s: %s (%s:%d)", category.__name__, text, filename, lineno)
            return
        if not issubclass(category, UserWarning):
            text = f"{category.__name__}: {text}"
        if text not in seen:
            seen.add(text)
            progress.message(f"mocorecon: warning: {text}")

    return show


def _examples(*lines: str) -> str:
    return "examples:\n" + "\n".join(f"  {line}" for line in lines)


# ----------------------------------------------------------------------------------- recon
def _add_common(p: argparse.ArgumentParser) -> None:
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv: debug)")
    p.add_argument("-q", "--quiet", action="store_true", help="only errors (no progress, no warnings)")
    p.add_argument("--debug", action="store_true", help="show tracebacks")


#: ``recon`` option (argparse dest) -> config key; ``store_true`` flags are in :data:`_SWITCHES`.
_FLAG_KEYS = {
    "kspace": "kspace", "tracking": "tracking", "tracking_format": "tracking_format",
    "cross_calibration": "cross_calibration", "clock_offset": "clock_offset", "out": "output",
    "iterations": "iterations", "tolerance": "tolerance", "lambda_": "lambda", "device": "device",
    "backend": "backend", "coil_mode": "coil_mode", "max_states": "max_states", "reference_time": "reference_time",
    "tick": "tick", "kspace_sign": "kspace_sign", "trajectory_units": "trajectory_units",
    "motion_plot": "motion_plot", "coil_maps": "coil_maps", "coil_maps_method": "coil_maps_method",
    "coil_maps_frame": "coil_maps_frame", "calibration_size": "calibration_size",
    "image_tolerance": "image_tolerance", "virtual_coils": "virtual_coils", "coil_compression": "coil_compression",
    "refine": "refine", "refined_calibration_out": "refined_calibration_out", "max_memory": "max_memory",
    "preconditioner": "preconditioner", "density_compensation": "density_compensation",
}
#: ``recon`` switch (argparse dest) -> (config key, value it sets).
_SWITCHES = {
    "no_motion_correction": ("motion_correction", False), "no_prewhiten": ("prewhiten", False),
    "complex": ("complex", True), "clamp": ("out_of_range", "clamp"),
}


def _number_or_auto(text: str) -> float | str:
    """``--lambda`` values: a number or ``auto``."""
    if text.strip().lower() == "auto":
        return "auto"
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or auto, got {text!r}") from None


def _config_default(key: str) -> str:
    """``(default: X)`` for a config key, from :class:`~mocorecon.pipeline.config.ReconConfig`."""
    from ..pipeline.config import ReconConfig

    name = "lambda_" if key == "lambda" else key
    value = next(f.default for f in dataclasses.fields(ReconConfig) if f.name == name)
    return f"(default: {value})"


_RECON_EXAMPLES = _examples(
    "mocorecon recon sim/recon.yaml",
    "mocorecon recon sim/recon.yaml --out moco.nii.gz --motion-plot motion.png",
    "mocorecon recon --kspace scan.h5 --tracking cam.csv --cross-calibration xcal.txt \\",
    "    --clock-offset 12.5 --out moco.nii.gz",
    "mocorecon recon --kspace scan.h5 --tracking moire.log --out moco.nii.gz   # XPACE: default calibration",
    "mocorecon recon sim/recon.yaml --no-motion-correction --out uncorrected.nii.gz",
    "mocorecon recon sim/recon.yaml --set coil_mode=dominant --iterations 50")


def _recon_parser(sub: Any) -> argparse.ArgumentParser:
    d = _config_default
    p = sub.add_parser("recon", help="reconstruct one dataset (YAML config and/or flags)",
                       description="Reconstruct one dataset: a YAML config, flags, or both (flags override the "
                                   "config's keys). Writes the NIfTI and its JSON sidecar (out.nii.gz -> out.json).",
                       epilog=_RECON_EXAMPLES, formatter_class=_HelpFormatter)
    p.add_argument("config", nargs="?", type=Path, help="YAML config (optional; relative paths in it resolve "
                   "against its folder)")
    g = p.add_argument_group("inputs")
    g.add_argument("--kspace", metavar="FILE", help="raw k-space: ISMRMRD (.h5) or Siemens twix (.dat)")
    g.add_argument("--tracking", metavar="LOG", help="motion log; without it nothing is corrected")
    g.add_argument("--tracking-format", choices=TRACKING_FORMATS,
                   help=f"format of the log {d('tracking_format')}: detected from its first lines")
    g.add_argument("--cross-calibration", metavar="X",
                   help="patient_from_device: a 4x4 text matrix, or 'identity' if the log is in patient "
                        "coordinates; required for csv and matrices logs (XPACE logs default to the header's "
                        "patient-position matrix)")
    g.add_argument("--clock-offset", type=float, metavar="S",
                   help=f"log time + S = scanner time, seconds {d('clock_offset')}")
    g.add_argument("--reference-time", type=float, metavar="S",
                   help="scanner time (s) of the reference pose (default: the first imaging readout)")
    g.add_argument("--tick", type=float, metavar="S", help=f"seconds per acquisition_time_stamp tick {d('tick')}")
    g.add_argument("--clamp", action="store_true", help="readouts outside the log take its end poses "
                   "(default: an error naming both time spans)")
    g.add_argument("--kspace-sign", choices=KSPACE_SIGNS,
                   help=f"Fourier sign of the file {d('kspace_sign')}: auto conjugates Siemens data")
    g.add_argument("--trajectory-units", choices=TRAJECTORY_UNITS,
                   help=f"units of a stored non-Cartesian trajectory {d('trajectory_units')}")
    g.add_argument("--no-prewhiten", action="store_true",
                   help="do not whiten the coils with the noise readouts (default: whiten when there are some)")
    g = p.add_argument_group("solver")
    g.add_argument("--no-motion-correction", action="store_true", help="ignore the motion log")
    g.add_argument("--iterations", type=int, metavar="N", help=f"CG iteration cap {d('iterations')}")
    g.add_argument("--tolerance", type=float, metavar="T", help=f"CG relative-residual stop {d('tolerance')}")
    g.add_argument("--image-tolerance", type=float, metavar="F",
                   help=f"stop CG when the image is estimated within this fraction of where more iterations "
                        f"would take it; 0: off {d('image_tolerance')}")
    g.add_argument("--lambda", dest="lambda_", type=_number_or_auto, metavar="LAMBDA",
                   help="Tikhonov weight, relative to the diagonal of E^H E; auto: 0.001 for motion-free Cartesian "
                        "samples, 0.01 for motion-corrected ones, 0.2 for density-compensated non-Cartesian ones "
                        f"{d('lambda')}")
    g.add_argument("--device", choices=DEVICES, help=f"torch device {d('device')}")
    g.add_argument("--backend", choices=BACKENDS, help=f"NUFFT backend {d('backend')}")
    g.add_argument("--preconditioner", choices=PRECONDITIONERS,
                   help=f"CG preconditioner: circulant (T. Chan's, from the Toeplitz kernel) {d('preconditioner')}")
    g.add_argument("--density-compensation", choices=DENSITY_COMPENSATIONS,
                   help="weights of non-Cartesian samples: the analytic ramp times each spoke's share of "
                        f"directions for radial trajectories, Pipe-Menon for others (auto) {d('density_compensation')}")
    g.add_argument("--max-memory", metavar="SIZE",
                   help="memory the run may use, e.g. 8G or 500M: coils are processed in chunks to stay under "
                        "it, and a run that would need more is refused before it starts (default: auto, 75%% of "
                        "the available memory divided by $MOCORECON_JOBS)")
    g = p.add_argument_group("coil maps")
    g.add_argument("--coil-mode", choices=COIL_MODES, help=f"coil model for a moving object {d('coil_mode')}")
    g.add_argument("--max-states", type=int, metavar="N",
                   help=f"most motion states of coil_mode auto and states {d('max_states')}")
    g.add_argument("--coil-maps", metavar="FILE", help="coil maps: .npy (C, *N) or NIfTI with coils on the 4th "
                   "axis (default: estimated from the data)")
    g.add_argument("--coil-maps-frame", choices=COIL_MAPS_FRAMES, help=f"frame of --coil-maps {d('coil_maps_frame')}")
    g.add_argument("--coil-maps-method", choices=COIL_MAP_METHODS,
                   help=f"estimation from the data {d('coil_maps_method')}: ESPIRiT where the calibration region "
                        "is fully sampled, else Walsh")
    g.add_argument("--calibration-size", type=int, metavar="N",
                   help=f"central k-space lines for the coil maps {d('calibration_size')}")
    g.add_argument("--virtual-coils", type=int, metavar="N",
                   help=f"SVD coil compression to N virtual coils; 0: off {d('virtual_coils')}")
    g.add_argument("--coil-compression", type=float, metavar="F",
                   help=f"SVD coil compression to the fewest virtual coils that keep this fraction of the "
                        f"energy; 0: off {d('coil_compression')}")
    g = p.add_argument_group("experimental")
    g.add_argument("--refine", metavar="WHAT",
                   help="estimate from the data, comma-separated: clock_offset, cross_calibration, and "
                        "optionally coil_maps (the model's maps jointly, slow; experimental; needs motion in the log)")
    g.add_argument("--refined-calibration-out", metavar="FILE",
                   help="write the refined cross-calibration (4x4 text) here")
    g = p.add_argument_group("outputs")
    g.add_argument("--out", metavar="FILE", help="output NIfTI, .nii or .nii.gz (default: recon.nii.gz next to "
                   "the config, or in the current folder)")
    g.add_argument("--complex", action="store_true", help="write complex64 (default: magnitude float32)")
    g.add_argument("--motion-plot", metavar="PNG", help="write a PNG of the six motion parameters over time")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override any config key (YAML value: --set lambda=1e-3)")
    _add_common(p)
    return p


def _overrides(args: argparse.Namespace) -> dict[str, Any]:
    from ..pipeline.config import parse_override

    ov: dict[str, Any] = {}
    for attr, key in _FLAG_KEYS.items():
        v = getattr(args, attr, None)
        if v is not None:
            ov[key] = v
    for attr, (key, value) in _SWITCHES.items():
        if getattr(args, attr, False):
            ov[key] = value
    for item in getattr(args, "set", []) or []:
        k, v = parse_override(item)
        ov[k] = v
    return ov


def _iterations_text(solver: list[dict[str, Any]]) -> str:
    its = [int(r["iterations"]) for r in solver]
    if len(its) == 1:
        return _plural(its[0], "iteration")
    if min(its) == max(its):
        return f"{_plural(its[0], 'iteration')} in each of {len(its)} solves"
    return f"{min(its)}-{max(its)} iterations over {len(its)} solves"


def _cmd_recon(args: argparse.Namespace, progress: Progress) -> int:
    from ..pipeline.config import config_from_dict, load_config
    from ..pipeline.run import reconstruct

    ov = _overrides(args)
    if args.config is not None:
        cfg = load_config(args.config, overrides=ov, overrides_source="command line")
    else:
        if "kspace" not in ov:
            raise ConfigError("recon: give a CONFIG.yaml or --kspace")
        cfg = config_from_dict(ov, source="command line", base=Path.cwd())
    t = time.perf_counter()
    res = reconstruct(cfg, write=True, progress=progress.cg)
    s = res.stats
    msg = (f"wrote {res.outputs[0]} ({'x'.join(map(str, res.image.shape))}, {s['backend']}, "
           f"{_iterations_text(s['solver'])}, {time.perf_counter() - t:.1f} s)")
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
                                   "is validated, and duplicate outputs refused, before the first one runs; a job "
                                   "whose data fail at run time fails alone. Prints a table of every job's outcome "
                                   "and time. --jobs N runs N jobs at once on a local Dask cluster; --scheduler "
                                   "submits them to an existing one, whose workers need the inputs and outputs on a "
                                   "shared filesystem and the same mocorecon version.",
                       epilog=_examples("mocorecon batch configs/batch.yaml",
                                        "mocorecon batch jobs.yaml --jobs 4 --resume",
                                        "mocorecon batch jobs.yaml --scheduler tcp://node07:8786",
                                        "mocorecon batch jobs.yaml --scheduler ~/scheduler.json   # a scheduler file",
                                        "mocorecon batch jobs.yaml --set iterations=10 --set device=cuda"),
                       formatter_class=_HelpFormatter)
    p.add_argument("jobs_file", type=Path, metavar="JOBS.yaml")
    p.add_argument("--jobs", type=_positive_int, default=None, metavar="N",
                   help="jobs run at once (default: 1), in this process; N > 1 starts a local Dask cluster of N "
                        "single-threaded worker processes, each job with cores/N torch and finufft threads")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="submit the jobs to an existing Dask cluster: its scheduler's address (tcp://host:8786) "
                        "or a scheduler file")
    p.add_argument("--resume", action="store_true",
                   help="skip jobs whose outputs were made from the same parameters, inputs and version")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a key in every job")
    _add_common(p)
    return p


#: One job's outcome: (status, detail, seconds it ran or None).
_Outcome = tuple[str, str, float | None]


def _validate_batch(jobs: list[Any]) -> dict[str, _Outcome]:
    """Every job valid, no two writing the same file, outputs checked: a :class:`ConfigError`
    (exit 2) before the first job; an output folder that cannot be written fails its job only.
    (A problem in the batch file's ``defaults`` is reported once, by :func:`load_batch`.)"""
    from ..io.outputs import check_batch_outputs, plan_outputs

    bad = [job for job in jobs if job.config is None]
    if bad:
        more = f" (and {len(bad) - 1} more invalid job{'s' if len(bad) > 2 else ''})" if len(bad) > 1 else ""
        raise ConfigError(f"{bad[0].error}{more}; no job was run")
    check_batch_outputs([(job.name, job.config) for job in jobs])
    failed: dict[str, _Outcome] = {}
    for job in jobs:
        try:
            plan_outputs(job.config, with_fingerprint=False)
        except ConfigError as exc:
            raise ConfigError(f"job '{job.name}': {exc}; no job was run") from None
        except InputError as exc:
            failed[job.name] = ("failed", str(exc), None)
    return failed


def _cmd_batch(args: argparse.Namespace, progress: Progress) -> int:
    from ..io.outputs import remove_temporaries, up_to_date
    from ..pipeline.batch import DaskBatch, run_job, scheduler_kwargs
    from ..pipeline.config import load_batch, parse_override

    if args.scheduler is not None and args.jobs is not None:
        raise ConfigError("batch: give --jobs or --scheduler, not both (an existing cluster's workers decide how "
                          "many jobs run at once)")
    if args.scheduler is not None:
        scheduler_kwargs(args.scheduler)  # a malformed address is refused before anything runs
    t_batch = time.perf_counter()
    ov = dict(parse_override(s) for s in args.set)
    jobs = load_batch(args.jobs_file, ov, overrides_source="command line")
    results = _validate_batch(jobs)
    by_name = {job.name: job for job in jobs}
    todo = []
    for job in jobs:
        if job.name in results:
            continue
        if args.resume:
            ok, why = up_to_date(job.config)
            if ok:
                results[job.name] = ("skipped", why, None)
                continue
            log.info("%s: running (%s)", job.name, why)
        todo.append(job)
    n = len(jobs)

    def bar() -> None:
        done = len(results)
        fill = int(20 * done / max(n, 1))
        progress.line(f"batch [{'#' * fill}{'.' * (20 - fill)}] {done}/{n} jobs", final=done == n)

    interrupted: BaseException | None = None
    queue = list(todo)
    running: list[str] = []
    started = time.perf_counter()
    n_jobs = args.jobs or 1
    # --jobs 1 (and a single job to run) stays in this process: no cluster to start
    cluster = None
    if todo and (args.scheduler is not None or (n_jobs > 1 and len(todo) > 1)):
        cluster = DaskBatch(args.scheduler, min(n_jobs, len(todo)), debug=args.debug, verbose=args.verbose > 0)
    try:
        if cluster is not None:  # a scheduler that cannot be reached, or another version: refused here
            cluster.start(progress.message)
        bar()
        if cluster is not None:
            submit, queue = queue, []  # a job not submitted when a signal comes is reported 'cancelled'
            cluster.submit([(job.name, job.config) for job in submit])
            while cluster.busy:
                for name, status, detail, seconds, notes in cluster.wait():
                    results[name] = (status, detail, seconds)
                    for note in notes:
                        progress.message(f"mocorecon: warning: {name}: {' '.join(note.split())}")
                    bar()
        else:
            while queue:
                job = queue.pop(0)
                running = [job.name]
                started = time.perf_counter()
                label = f"[{job.name}]"
                results[job.name] = run_job(
                    job.config, lambda s, it, tot, rel, label=label: progress.cg(f"{label} {s}", it, tot, rel),
                    args.debug)
                running = []
                bar()
    except KeyboardInterrupt as exc:  # SIGINT or SIGTERM (Interrupted): stop, clean up, report
        interrupted = exc
    except BaseException:
        if cluster is not None:
            with ignored_signals():
                cluster.close()
        raise
    with ignored_signals():  # a second Ctrl-C must not cut the cleanup or the report short
        if interrupted is not None:
            what = interrupted.args[0] if isinstance(interrupted, Interrupted) else "SIGINT"
            if cluster is not None:
                stopped, notes = cluster.stop(what)
                results.update({name: o for name, o in stopped.items() if name not in results})
                for note in notes:
                    progress.message(f"mocorecon: warning: {' '.join(note.split())}")
            for name in running:
                remove_temporaries(by_name[name].config)
                results[name] = ("interrupted", f"stopped by {what}", time.perf_counter() - started)
            for job in queue:
                results[job.name] = ("cancelled", "not started", None)
        if cluster is not None:
            cluster.close()
        return _batch_report(jobs, results, progress, interrupted, time.perf_counter() - t_batch)


def _seconds(value: float | None) -> str:
    return "-" if value is None else f"{value:.1f} s"


def _batch_report(jobs: list[Any], results: dict[str, _Outcome], progress: Progress,
                  interrupted: BaseException | None, wall_s: float | None = None) -> int:
    """Print the table of every job's outcome and time, then a summary line that counts each
    outcome (``3 jobs: 1 ok, 1 skipped (up to date), 1 failed (b)``); returns the exit status."""
    if progress.tty and progress._open:
        progress.stream.write("\n")
    n = len(jobs)
    outcome = {job.name: results.get(job.name, ("cancelled", "not started", None)) for job in jobs}
    width = max(3, *(len(job.name) for job in jobs))
    times = {name: _seconds(o[2]) for name, o in outcome.items()}
    tw = max(4, *(len(t) for t in times.values()))
    print(f"{'job':<{width}}  {'status':<11}  {'time':>{tw}}  detail")
    for job in jobs:
        status, detail, _ = outcome[job.name]
        print(f"{job.name:<{width}}  {status:<11}  {times[job.name]:>{tw}}  {detail}")

    def names(status: str) -> list[str]:
        return [job.name for job in jobs if outcome[job.name][0] == status]

    failed = names("failed")
    parts = []
    for status, label in (("ok", "ok"), ("skipped", "skipped (up to date)"), ("failed", "failed"),
                          ("interrupted", "interrupted"), ("cancelled", "cancelled")):
        k = len(names(status))
        if k:
            parts.append(f"{k} {label}" + (f" ({', '.join(failed)})" if status == "failed" else ""))
    summary = f"{_plural(n, 'job')}: " + ", ".join(parts) + (f", in {wall_s:.1f} s" if wall_s is not None else "")
    if interrupted is not None:
        stopped = len(names("interrupted")) + len(names("cancelled"))
        print(summary + f"; interrupted, {stopped} not finished")
        sys.stdout.flush()
        return exit_code_for(interrupted)
    print(summary)
    return 1 if failed else 0


# ------------------------------------------------------------------------ simulate / demo / info
def _simulate_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("simulate", help="write a realistic simulated dataset",
                       description="Write an ISMRMRD file with analytic k-space, a tracking log, the "
                                   "cross-calibration, the ground truth and a ready config.",
                       epilog=_examples("mocorecon simulate sim/",
                                        "mocorecon simulate sim/ --motion drift --max-rotation 5 "
                                        "--tracking-format xpace",
                                        "mocorecon simulate paper/ --scenario paper"),
                       formatter_class=_HelpFormatter)
    p.add_argument("outdir", type=Path, help="folder to write (created)")
    p.add_argument("--scenario", choices=["default", "paper"], default="default",
                   help="'default': an oblique 3D slab; 'paper': the seed paper's sagittal phantom experiment")
    p.add_argument("--matrix", type=int, nargs=3, metavar=("NR", "NP", "NS"),
                   help="recon matrix (read, phase, slice) (default: the scenario's)")
    p.add_argument("--coils", type=int, default=8, metavar="N", help="receive coils")
    p.add_argument("--motion", choices=["nod", "drift", "step", "random", "two_positions", "none"], default=None,
                   help="motion profile (default: the scenario's)")
    p.add_argument("--max-rotation", type=float, default=None, metavar="DEG",
                   help="largest rotation, deg (default: the scenario's)")
    p.add_argument("--max-translation", type=float, default=None, metavar="MM",
                   help="largest translation, mm (default: the scenario's)")
    p.add_argument("--tracking-format", choices=["csv", "xpace"], default="csv", help="format of the log written")
    p.add_argument("--seed", type=int, default=0, metavar="N", help="random seed (coils, noise, random motion)")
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
                                   "corrected, print NRMSE/SSIM against the truth and write a comparison PNG.",
                       epilog=_examples("mocorecon demo", "mocorecon demo out/ --scenario paper",
                                        "mocorecon demo out/ --iterations 30 --device auto"),
                       formatter_class=_HelpFormatter)
    p.add_argument("outdir", nargs="?", type=Path, default=Path("mocorecon_demo"),
                   help="folder for the data, the NIfTIs and the PNG (default: mocorecon_demo)")
    p.add_argument("--iterations", type=int, default=15, metavar="N", help="CG iteration cap of each recon")
    p.add_argument("--device", choices=DEVICES, default="cpu", help="torch device")
    p.add_argument("--scenario", choices=["default", "paper"], default="default",
                   help="'default': nodding during an oblique 3D scan; 'paper': the seed paper's two positions")
    _add_common(p)
    return p


def _cmd_demo(args: argparse.Namespace, progress: Progress) -> int:
    from ..pipeline.demo import run_demo

    run_demo(args.outdir, iterations=args.iterations, device=args.device, scenario=args.scenario,
             progress=progress, quiet=args.quiet)
    return 0


def _info_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("info", help="summarise a raw-data file or a tracking log; check a log covers a scan",
                       description="Summarise a raw-data file (ISMRMRD, Siemens twix) or a tracking log, by "
                                   "content. With --cross-calibration (or, for an XPACE log with --kspace, the "
                                   "patient-position default) the log's motion is given in the patient frame, "
                                   "the figure recon reports. Given both a log and a k-space file, check that the "
                                   "log covers every imaging readout in scanner time (exit 1 when it does not), "
                                   "without running a reconstruction.",
                       epilog=_examples("mocorecon info scan.h5",
                                        "mocorecon info cam.csv --cross-calibration xcal.txt",
                                        "mocorecon info --tracking cam.csv --kspace scan.h5 --clock-offset 12.5 "
                                        "--cross-calibration xcal.txt",
                                        "mocorecon info --tracking moire.log --kspace scan.dat"),
                       formatter_class=_HelpFormatter)
    p.add_argument("file", nargs="?", type=Path,
                   help="a raw-data file or a tracking log (told apart by content)")
    p.add_argument("--kspace", type=Path, metavar="FILE", help="raw k-space file (ISMRMRD .h5, twix .dat)")
    p.add_argument("--tracking", type=Path, metavar="LOG", help="motion log")
    p.add_argument("--tracking-format", choices=TRACKING_FORMATS, default="auto", help="format of the log")
    p.add_argument("--cross-calibration", metavar="X",
                   help="patient_from_device (4x4 text matrix or 'identity'): motion in the patient frame")
    p.add_argument("--clock-offset", type=float, default=0.0, metavar="S", help="log time + S = scanner time")
    p.add_argument("--reference-time", type=float, metavar="S",
                   help="scanner time (s) of the reference pose (default: the first imaging readout)")
    p.add_argument("--tick", type=float, default=2.5e-3, metavar="S", help="seconds per time-stamp tick")
    _add_common(p)
    return p


def _summarize_raw(path: Path, kind: str, tick: float) -> str:
    """The summary of a raw-data file, by format; unsupported files say what they are."""
    from ..io.detect import FORMAT_NAMES

    if kind == "ismrmrd":
        from ..io.ismrmrd import summarize_ismrmrd

        return summarize_ismrmrd(str(path), tick_s=tick)
    if kind == "twix":
        summarize = None
        try:
            from ..io import twix
        except ImportError:
            twix = None  # type: ignore[assignment]
        summarize = getattr(twix, "summarize_twix", None)
        if summarize is None:
            raise InputError(f"{path}: {FORMAT_NAMES['twix']}; this mocorecon cannot read it yet: convert it with "
                             "siemens_to_ismrmrd (ismrmrd-tools) and pass the .h5")
        return str(summarize(str(path)))
    if kind == "nifti":
        from ..io.nifti import read_nifti

        data, aff = read_nifti(path)
        import numpy as np

        dv = " x ".join(f"{v:.4g}" for v in np.linalg.norm(aff[:3, :3], axis=0))
        return (f"{path}: {FORMAT_NAMES['nifti']}\n"
                f"  shape {' x '.join(map(str, data.shape))}, dtype {data.dtype}, voxel {dv} mm\n"
                "  recon and batch take raw k-space (ISMRMRD .h5 or Siemens twix .dat) as kspace, not a NIfTI")
    raise InputError(f"{path}: {FORMAT_NAMES[kind]}; info takes a raw-data file (ISMRMRD .h5, Siemens twix .dat) "
                     "or a tracking log")


def _cross_calibration(args: argparse.Namespace, log_format: str, patient_position: str | None
                       ) -> tuple[Any, str]:
    """``X`` for info and how it was chosen; (None, why) when there is none."""
    import numpy as np

    if args.cross_calibration is not None:
        if args.cross_calibration.strip().lower() == "identity":
            return np.eye(4), "identity"
        from ..io.tracking import read_cross_calibration

        return read_cross_calibration(args.cross_calibration), f"cross-calibration {args.cross_calibration}"
    if log_format == "xpace" and patient_position:
        from ..geometry.frames import PATIENT_POSITION_DEVICE, magnet_cross_calibration

        pos = patient_position.upper()
        if pos in PATIENT_POSITION_DEVICE:
            return magnet_cross_calibration(pos), f"XPACE default for patient position {pos}"
    if log_format == "xpace":
        return None, "give --kspace for the XPACE default (the header's patient position) or --cross-calibration"
    return None, "give --cross-calibration for the patient-frame figure recon reports"


def _info_log(args: argparse.Namespace, path: Path) -> int:
    import numpy as np
    import torch

    from ..geometry.frames import device_motion, patient_motion
    from ..io.tracking import read_tracking
    from ..motion.readout_motion import motion_summary

    tl = read_tracking(str(path), args.tracking_format)
    X, how = _cross_calibration(args, tl.format, None)
    P = torch.from_numpy(tl.poses)
    rel = device_motion(P, P[:1])
    frame = "device frame"
    if X is not None:
        rel = patient_motion(torch.from_numpy(np.asarray(X, dtype=np.float64)), rel)
        frame = f"patient frame, {how}"
    m = motion_summary(rel)
    dt = np.diff(tl.times_s)
    text = (f"{path}: tracking log, format {tl.format}\n"
            f"  samples: {len(tl)} (missing {tl.n_missing})\n"
            f"  time span: {tl.times_s[0]:.3f} .. {tl.times_s[-1]:.3f} s (log clock), "
            f"{tl.times_s[-1] - tl.times_s[0]:.2f} s, median rate {1 / np.median(dt) if dt.size else 0:.1f} Hz\n"
            f"  motion relative to the first pose ({frame}): up to {m['max_rotation_deg']:.3f} deg, "
            f"{m['max_translation_mm']:.3f} mm")
    if X is None:
        text += f"\n  ({how})"
    print(text)
    return 0


def _readout_times(path: Path, kind: str, tick: float) -> tuple[Any, str, bool]:
    """Scanner times (s) of the imaging readouts, the patient position and whether the file
    has time stamps; ISMRMRD files are read header-only."""
    import numpy as np

    if kind == "ismrmrd":
        from ..io.ismrmrd.reader import _open_h5, _scan

        with _open_h5(str(path)) as f:
            scan, _ = _scan(str(path), f, "dataset", tick)
        return (np.asarray(scan.time_all_s[scan.img], dtype=np.float64), scan.header.patient_position,
                bool(scan.has_timestamps))
    from ..io.detect import read_raw

    raw = read_raw(str(path), tick_s=tick)
    return raw.time_s, raw.patient_position, bool(raw.has_timestamps)


def _info_coverage(args: argparse.Namespace, log_path: Path, kspace: Path, kind: str) -> int:
    """Does the log cover the scan? Spans in scanner time, the reference time, and the motion
    in the patient frame relative to the reference pose (the figure ``recon`` reports)."""
    import numpy as np

    from ..io.tracking import read_tracking
    from ..motion.readout_motion import motion_summary, readout_motion

    tl = read_tracking(str(log_path), args.tracking_format)
    t_read, position, stamped = _readout_times(kspace, kind, args.tick)
    if not stamped:
        raise InputError(f"{kspace}: acquisitions have no time stamps; a log cannot be matched to them")
    off = float(args.clock_offset)
    l0, l1 = float(tl.times_s[0]), float(tl.times_s[-1])
    r0, r1 = float(t_read.min()), float(t_read.max())
    t_ref = r0 if args.reference_time is None else float(args.reference_time)
    outside = int(((t_read < l0 + off) | (t_read > l1 + off)).sum())
    ref_ok = l0 + off <= t_ref <= l1 + off
    lines = [f"{log_path} ({tl.format}, {len(tl)} samples, {tl.n_missing} missing) against {kspace} "
             f"({t_read.size} imaging readouts)",
             f"  readouts:  scanner time {r0:.3f} .. {r1:.3f} s ({r1 - r0:.2f} s)",
             f"  log:       log time {l0:.3f} .. {l1:.3f} s + clock offset {off:g} s = scanner time "
             f"{l0 + off:.3f} .. {l1 + off:.3f} s ({l1 - l0:.2f} s)",
             f"  reference: {t_ref:.3f} s ({'the first imaging readout' if args.reference_time is None else 'given'})"
             + ("" if ref_ok else ", outside the log")]
    covered = outside == 0 and ref_ok
    if covered:
        lines.append(f"  coverage:  ok, the log covers every readout ({r0 - (l0 + off):.3f} s before the first, "
                     f"{l1 + off - r1:.3f} s after the last)")
    else:
        lo, hi = r1 - l1, r0 - l0  # offsets that make [l0, l1] + offset contain [r0, r1]
        if args.reference_time is not None:
            lo, hi = max(lo, t_ref - l1), min(hi, t_ref - l0)
        hint = (f"clock offsets from {lo:.3f} to {hi:.3f} s would cover it" if lo <= hi else
                f"the log ({l1 - l0:.2f} s) is shorter than the scan ({r1 - r0:.2f} s)")
        lines.append(f"  coverage:  NOT covered: {outside} of {t_read.size} readouts lie outside the log; {hint}")
    X, how = _cross_calibration(args, tl.format, position)
    if outside == t_read.size:
        lines.append("  motion:    not computed: no readout lies inside the log")
    else:
        motion = readout_motion(t_read, tl.times_s, tl.poses, X if X is not None else np.eye(4), clock_offset_s=off,
                                reference_time_s=t_ref, out_of_range="clamp", source=str(log_path))
        m = motion_summary(motion.patient if X is not None else motion.device)
        frame = f"patient frame, {how}" if X is not None else f"device frame; {how}"
        figure = f"{m['max_rotation_deg']:.2f} deg and {m['max_translation_mm']:.2f} mm"
        lines.append(f"  motion:    up to {figure} relative to the reference pose ({frame})"
                     + ("" if covered else "; readouts outside the log take its end poses"))
    print("\n".join(lines))
    if not covered:
        raise InputError(f"{log_path}: the log does not cover the scan {kspace} (see above); check --clock-offset")
    return 0


def _cmd_info(args: argparse.Namespace, progress: Progress) -> int:
    from ..io.detect import detect_format

    def kind_of(p: Path) -> str:
        if not p.exists():
            raise InputError(f"{p}: file not found")
        if p.is_dir():
            raise InputError(f"{p}: is a folder; info takes a raw-data file or a tracking log")
        try:
            return detect_format(p)
        except OSError as exc:
            raise InputError(f"{p}: cannot read ({exc.strerror or exc})") from None

    kspace, tracking = args.kspace, args.tracking
    if args.file is not None:
        kind = kind_of(args.file)
        if kind == "text" and tracking is None:
            tracking = args.file
        elif kind != "text" and kspace is None:
            kspace = args.file
        else:
            raise ConfigError(f"info: {args.file} and --{'tracking' if kind == 'text' else 'kspace'} both given")
    if kspace is None and tracking is None:
        raise ConfigError("info: give a FILE, or --tracking LOG and --kspace FILE")
    if tracking is not None:
        kind_of(tracking)
        if kspace is None:
            return _info_log(args, tracking)
        return _info_coverage(args, tracking, kspace, kind_of(kspace))
    assert kspace is not None
    print(_summarize_raw(kspace, kind_of(kspace), args.tick))
    return 0


def _validate_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser("validate", help="run the shipped validation suite",
                       description="Simulate a fixed matrix of analytic scenarios with the independent simulator, "
                                   "reconstruct each through the recon path, print a table and exit non-zero "
                                   "when a scenario misses its threshold.",
                       epilog=_examples("mocorecon validate --quick",
                                        "mocorecon validate --only moderate paper --keep validation/"),
                       formatter_class=_HelpFormatter)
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
    p = _Parser(prog="mocorecon", description="Retrospective motion-corrected MRI reconstruction.",
                epilog=_examples("mocorecon demo", "mocorecon simulate sim/ && mocorecon recon sim/recon.yaml",
                                 "mocorecon info scan.h5", "mocorecon recon --help"),
                formatter_class=_HelpFormatter)
    p.add_argument("--version", action="version", version=f"mocorecon {__version__}")
    sub = p.add_subparsers(dest="command", parser_class=_Parser, metavar="COMMAND")
    for make, _ in _COMMANDS.values():
        make(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the exit status (0 ok, 1 data problem, 2 usage/config problem)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in argv
    tune_allocator()  # freed FFT buffers kept for reuse (MOCORECON_MALLOC=default: off)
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
    progress = Progress(quiet=args.quiet)
    try:
        with signals_as_exceptions(), warnings.catch_warnings():
            warnings.showwarning = _warning_printer(progress)  # one clean line each (the filters decide which)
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


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
