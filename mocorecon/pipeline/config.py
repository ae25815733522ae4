"""Typed, validated reconstruction configs (YAML) and batch files.

A config is flat YAML; every key below can also be set with ``mocorecon recon --set
key=value``. Unknown keys and wrong types are errors that name the key and the file.
Relative paths resolve against the YAML file's folder.

A batch file holds shared ``defaults`` and a list of ``jobs``; each job is a mapping of the
same keys (plus an optional ``name``) merged over the defaults.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from ..errors import ConfigError

__all__ = ["ReconConfig", "load_config", "load_batch", "config_from_dict", "BatchJob", "CONFIG_KEYS",
           "parse_override"]

_CHOICES: dict[str, tuple[str, ...]] = {
    "tracking_format": ("auto", "csv", "xpace", "matrices"),
    "out_of_range": ("error", "clamp"),
    "backend": ("auto", "finufft", "cufinufft", "torchkbnufft"),
    "device": ("auto", "cpu", "cuda"),
    "coil_mode": ("auto", "static", "dominant", "states"),
    "coil_maps_frame": ("scanner", "reference"),
    "kspace_sign": ("auto", "ismrmrd", "conjugate"),
}


@dataclass
class ReconConfig:
    """One reconstruction job. Units: seconds, mm, radians unless stated.

    Attributes
    ----------
    kspace : Path
        ISMRMRD HDF5 input (opened read-only).
    output : Path
        NIfTI output (``.nii`` or ``.nii.gz``); the JSON sidecar goes next to it.
    tracking : Path or None
        Motion log. Without one (or with ``motion_correction: false``) no correction is made.
    tracking_format : str
        ``auto``, ``csv``, ``xpace`` or ``matrices`` (DESIGN section 5).
    cross_calibration : Path, list or None
        ``patient_from_device`` 4x4 (file or inline list). None: identity for csv/matrices;
        for xpace derived from the header's patient position.
    clock_offset : float
        Log time + clock_offset = scanner time (s).
    tick : float
        Scanner time-stamp tick (s); scanner time = acquisition_time_stamp * tick.
    reference_time : float or None
        Scanner time (s) of the reference pose; None = first imaging readout.
    out_of_range : str
        ``error`` (default) or ``clamp`` for readouts outside the log's span.
    motion_correction : bool
    iterations, tolerance, lambda_ :
        CG cap, relative-residual stop, relative Tikhonov weight (YAML key ``lambda``).
    backend, device :
        NUFFT backend and torch device (``auto`` picks CUDA if present).
    coil_mode, max_states :
        Coil model for moving objects (see :class:`mocorecon.reconstruction.ReconOptions`).
    coil_maps, coil_maps_frame :
        Optional maps (``.npy`` (C, *N) or NIfTI with coils on the 4th axis) and their frame.
    kspace_sign : str
        ``auto`` (conjugate Siemens data), ``ismrmrd`` or ``conjugate``.
    prewhiten : bool
        Pre-whiten coils with the noise readouts when present.
    complex : bool
        Write complex64 instead of magnitude float32.
    motion_plot : Path or None
        PNG of the six motion parameters over time.
    calibration_size : int
        Central k-space lines used for coil-map estimation.
    """

    kspace: Path
    output: Path = Path("recon.nii.gz")
    tracking: Path | None = None
    tracking_format: str = "auto"
    cross_calibration: Path | list | None = None
    clock_offset: float = 0.0
    tick: float = 2.5e-3
    reference_time: float | None = None
    out_of_range: str = "error"
    motion_correction: bool = True
    iterations: int = 30
    tolerance: float = 1e-6
    lambda_: float = 1e-3
    backend: str = "auto"
    device: str = "cpu"
    coil_mode: str = "auto"
    max_states: int = 4
    coil_maps: Path | None = None
    coil_maps_frame: str = "scanner"
    kspace_sign: str = "auto"
    prewhiten: bool = True
    complex: bool = False
    motion_plot: Path | None = None
    calibration_size: int = 24
    source: str = field(default="<dict>", compare=False)

    def to_dict(self) -> dict[str, Any]:
        """Plain, JSON-ready parameters (YAML key names)."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            if f.name == "source":
                continue
            v = getattr(self, f.name)
            out[_yaml_key(f.name)] = str(v) if isinstance(v, Path) else v
        return out


def _yaml_key(name: str) -> str:
    return "lambda" if name == "lambda_" else name


def _field_name(key: str) -> str:
    return "lambda_" if key == "lambda" else key


_FIELDS = {f.name: f for f in dataclasses.fields(ReconConfig) if f.name != "source"}
CONFIG_KEYS = tuple(_yaml_key(n) for n in _FIELDS)
_PATH_KEYS = {"kspace", "output", "tracking", "coil_maps", "motion_plot"}
_BOOL_KEYS = {"motion_correction", "prewhiten", "complex"}
_INT_KEYS = {"iterations", "max_states", "calibration_size"}
_FLOAT_KEYS = {"clock_offset", "tick", "tolerance", "lambda"}


def _check(key: str, value: Any, where: str, base: Path | None) -> Any:
    """Validate and convert one value; errors name the key and the file."""
    def bad(expected: str) -> ConfigError:
        return ConfigError(f"{where}: key '{key}': expected {expected}, got {value!r}")

    if key in _PATH_KEYS:
        if value is None and key not in ("kspace", "output"):
            return None
        if not isinstance(value, str | os.PathLike) or str(value) == "":
            raise bad("a path")
        p = Path(os.path.expanduser(str(value)))
        return p if p.is_absolute() or base is None else (base / p)
    if key in _BOOL_KEYS:
        if not isinstance(value, bool):
            raise bad("true or false")
        return value
    if key in _INT_KEYS:
        if isinstance(value, bool) or not isinstance(value, int) or value < 0:
            raise bad("a non-negative integer")
        return value
    if key in _FLOAT_KEYS:
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise bad("a number")
        if key in ("tick",) and value <= 0:
            raise bad("a positive number")
        if key in ("lambda", "tolerance") and value < 0:
            raise bad("a number >= 0")
        return float(value)
    if key == "reference_time":
        if value is None or value == "first_readout":
            return None
        if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
            raise bad("'first_readout' or a scanner time in seconds")
        return float(value)
    if key == "cross_calibration":
        if value is None:
            return None
        if isinstance(value, list):
            return value
        if isinstance(value, str | os.PathLike):
            p = Path(os.path.expanduser(str(value)))
            return p if p.is_absolute() or base is None else (base / p)
        raise bad("a path to a 4x4 text matrix or an inline 4x4 list")
    if key in _CHOICES:
        if not isinstance(value, str) or value.lower() not in _CHOICES[key]:
            raise bad("one of " + ", ".join(_CHOICES[key]))
        return value.lower()
    raise ConfigError(f"{where}: unknown key '{key}'")  # pragma: no cover - filtered earlier


def config_from_dict(data: dict[str, Any], *, source: str = "<dict>", base: Path | None = None,
                     require_output: bool = False) -> ReconConfig:
    """Build a validated :class:`ReconConfig` from a mapping of YAML keys."""
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping of keys, got {type(data).__name__}")
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        if not isinstance(key, str) or _field_name(key) not in _FIELDS:
            known = ", ".join(CONFIG_KEYS)
            raise ConfigError(f"{source}: unknown key '{key}' (known keys: {known})")
        kwargs[_field_name(key)] = _check(key, value, source, base)
    if "kspace" not in kwargs:
        raise ConfigError(f"{source}: missing required key 'kspace'")
    if require_output and "output" not in kwargs:
        raise ConfigError(f"{source}: missing required key 'output'")
    if "output" not in kwargs and base is not None:
        kwargs["output"] = base / "recon.nii.gz"
    out = str(kwargs.get("output", "recon.nii.gz"))
    if not (out.endswith(".nii") or out.endswith(".nii.gz")):
        raise ConfigError(f"{source}: key 'output': must end in .nii or .nii.gz, got {out!r}")
    return ReconConfig(**kwargs, source=source)


def _read_yaml(path: Path) -> Any:
    try:
        text = Path(path).read_text()
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read config ({exc.strerror})") from None
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = f" line {mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or "invalid YAML"
        raise ConfigError(f"{path}:{line}: {problem}".replace(":: ", ": ")) from None


def load_config(path: str | os.PathLike[str], overrides: dict[str, Any] | None = None) -> ReconConfig:
    """Load and validate a single-recon YAML config.

    Parameters
    ----------
    path : path-like
        YAML file; relative paths in it resolve against its folder.
    overrides : dict, optional
        Keys that replace the file's values (``--set key=value``); relative paths in them
        resolve against the current directory.
    """
    path = Path(path)
    data = _read_yaml(path)
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of keys, got {type(data).__name__}")
    if "jobs" in data:
        raise ConfigError(f"{path}: this is a batch file (it has 'jobs'); use 'mocorecon batch'")
    base = path.resolve().parent
    merged = dict(data)  # file values resolve against base in config_from_dict
    for k, v in (overrides or {}).items():
        merged[k] = _resolve(k, v, Path.cwd())
    return config_from_dict(merged, source=str(path), base=base)


def _resolve(key: str, value: Any, base: Path) -> Any:
    """Resolve a relative path value against ``base`` (non-path values pass through); used for
    overrides, which are relative to the current directory, not to the YAML file."""
    if key in _PATH_KEYS | {"cross_calibration"} and isinstance(value, str) and value:
        p = Path(os.path.expanduser(value))
        return str(p if p.is_absolute() else base / p)
    return value


@dataclass
class BatchJob:
    """One job of a batch file: its name and validated config (or the error it had)."""

    name: str
    config: ReconConfig | None
    error: str | None = None


def load_batch(path: str | os.PathLike[str], overrides: dict[str, Any] | None = None) -> list[BatchJob]:
    """Load a batch file: ``defaults`` (mapping) and ``jobs`` (list of mappings).

    A job whose keys are invalid is returned with its ``error`` set, so the others still run.
    Structural problems of the file itself (no ``jobs``, wrong types) raise :class:`ConfigError`.
    """
    path = Path(path)
    data = _read_yaml(path)
    if not isinstance(data, dict) or "jobs" not in data:
        raise ConfigError(f"{path}: a batch file needs a 'jobs' list")
    unknown = set(data) - {"defaults", "jobs"}
    if unknown:
        raise ConfigError(f"{path}: unknown key '{sorted(unknown)[0]}' (a batch file has 'defaults' and 'jobs')")
    defaults = data.get("defaults") or {}
    if not isinstance(defaults, dict):
        raise ConfigError(f"{path}: key 'defaults': expected a mapping")
    jobs = data["jobs"]
    if not isinstance(jobs, list) or not jobs:
        raise ConfigError(f"{path}: key 'jobs': expected a non-empty list")
    base = path.resolve().parent
    out: list[BatchJob] = []
    names: set[str] = set()
    for i, job in enumerate(jobs):
        where = f"{path}: jobs[{i}]"
        if not isinstance(job, dict):
            out.append(BatchJob(f"job{i + 1}", None, f"{where}: expected a mapping"))
            continue
        job = dict(job)
        name = str(job.pop("name", f"job{i + 1}"))
        if name in names:
            raise ConfigError(f"{where}: duplicate job name '{name}'")
        names.add(name)
        merged = {**defaults, **job}  # resolved against the batch file's folder below
        for k, v in (overrides or {}).items():
            merged[k] = _resolve(k, v, Path.cwd())
        try:
            out.append(BatchJob(name, config_from_dict(merged, source=where, base=base, require_output=True)))
        except ConfigError as exc:
            out.append(BatchJob(name, None, str(exc)))
    return out


def parse_override(text: str) -> tuple[str, Any]:
    """``key=value`` with the value parsed as YAML (``--set iterations=10``)."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected key=value")
    key, raw = text.split("=", 1)
    key = key.strip().replace("-", "_")
    if _field_name(key) not in _FIELDS:
        raise ConfigError(f"--set: unknown key '{key}' (known keys: {', '.join(CONFIG_KEYS)})")
    try:
        value = yaml.safe_load(raw) if raw.strip() else None
    except yaml.YAMLError:
        value = raw
    return key, value
