"""Typed, validated reconstruction configs (YAML) and batch files.

A config is flat YAML; every key below can also be set with ``mocorecon recon --set
key=value``. Unknown keys and wrong types are errors that name the key and the file.
Relative paths resolve against the YAML file's folder.

A batch file holds shared ``defaults`` and a list of ``jobs``; each job is a mapping of the
same keys (plus an optional ``name``) merged over the defaults.

YAML is read with a safe loader that also takes YAML 1.2 numbers (``1e-3``, not only
``1.0e-3``) and refuses aliases (``*name``: a few hundred bytes of nested aliases expand to
gigabytes). Config files are capped at :data:`MAX_CONFIG_BYTES`, ``--set`` values at
:data:`MAX_OVERRIDE_BYTES`.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from ..errors import ConfigError
from ..options import CHOICES, REFINABLE

__all__ = ["ReconConfig", "load_config", "load_batch", "config_from_dict", "BatchJob", "CONFIG_KEYS",
           "parse_override", "read_yaml", "MAX_CONFIG_BYTES", "MAX_OVERRIDE_BYTES"]

#: Largest config or batch file read (bytes); a config is a few hundred bytes.
MAX_CONFIG_BYTES = 1 << 20
#: Largest ``--set key=value`` text (bytes).
MAX_OVERRIDE_BYTES = 1 << 16

_CHOICES = CHOICES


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
    cross_calibration : Path, list, "identity" or None
        ``patient_from_device`` 4x4 (file or inline list), or the word ``identity``. None is
        allowed for xpace logs only (derived from the header's patient position); csv and
        matrices logs need it (a silent identity gives a wrong correction).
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
        CG cap, relative-residual stop, relative Tikhonov weight (YAML key ``lambda``; ``auto``:
        by trajectory, see :mod:`mocorecon.reconstruction`).
    backend, device :
        NUFFT backend and torch device (``auto`` picks CUDA if present).
    coil_mode, max_states :
        Coil model for moving objects (see :class:`mocorecon.reconstruction.ReconOptions`).
    coil_maps, coil_maps_frame :
        Optional maps (``.npy`` (C, *N) or NIfTI with coils on the 4th axis) and their frame.
    density_compensation : str
        Weights of non-Cartesian samples (see :class:`mocorecon.reconstruction.ReconOptions`).
    coil_maps_method : str
        Estimation of maps from the data: ``auto`` (ESPIRiT where a fully sampled
        calibration region exists, else Walsh), ``espirit`` or ``walsh``.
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
    cross_calibration: Path | list | str | None = None
    clock_offset: float = 0.0
    tick: float = 2.5e-3
    reference_time: float | None = None
    out_of_range: str = "error"
    motion_correction: bool = True
    iterations: int = 100
    tolerance: float = 1e-6
    image_tolerance: float = 0.01
    preconditioner: str = "none"
    density_compensation: str = "auto"
    lambda_: float | str = "auto"
    backend: str = "auto"
    device: str = "cpu"
    coil_mode: str = "auto"
    max_states: int = 4
    coil_maps: Path | None = None
    coil_maps_method: str = "auto"
    coil_maps_frame: str = "scanner"
    kspace_sign: str = "auto"
    trajectory_units: str = "auto"
    virtual_coils: int = 0
    coil_compression: float = 0.0
    refine: list[str] = field(default_factory=list)
    max_memory: str = "auto"
    refined_calibration_out: Path | None = None
    prewhiten: bool = True
    complex: bool = False
    motion_plot: Path | None = None
    calibration_size: int = 24
    source: str = field(default="<dict>", compare=False)
    config_file: Path | None = field(default=None, compare=False)

    def to_dict(self) -> dict[str, Any]:
        """Plain, JSON-ready parameters (YAML key names)."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            if f.name in _NOT_KEYS:
                continue
            v = getattr(self, f.name)
            out[_yaml_key(f.name)] = str(v) if isinstance(v, Path) else v
        return out


def _yaml_key(name: str) -> str:
    return "lambda" if name == "lambda_" else name


def _field_name(key: str) -> str:
    return "lambda_" if key == "lambda" else key


_NOT_KEYS = ("source", "config_file")
_FIELDS = {f.name: f for f in dataclasses.fields(ReconConfig) if f.name not in _NOT_KEYS}
CONFIG_KEYS = tuple(_yaml_key(n) for n in _FIELDS)
_PATH_KEYS = {"kspace", "output", "tracking", "coil_maps", "motion_plot", "refined_calibration_out"}
_BOOL_KEYS = {"motion_correction", "prewhiten", "complex"}
_INT_KEYS = {"iterations", "max_states", "calibration_size", "virtual_coils"}
#: Smallest allowed value of each integer key.
_INT_MIN = {"iterations": 1, "max_states": 1, "calibration_size": 0, "virtual_coils": 0}
_FLOAT_KEYS = {"clock_offset", "tick", "tolerance", "lambda", "coil_compression", "image_tolerance"}
#: The word that states an identity cross-calibration explicitly.
IDENTITY = "identity"


class _Loader(yaml.SafeLoader):
    """PyYAML's safe loader, with YAML 1.2 floats (``1e-3``) and without aliases."""

    def compose_node(self, parent: Any, index: Any) -> Any:  # type: ignore[override]
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()
            raise yaml.composer.ComposerError(
                None, None, "YAML aliases (*name) are not allowed in mocorecon configs", event.start_mark)
        return super().compose_node(parent, index)


# YAML 1.1 (PyYAML) wants a dot in a float; 1.2 and every user also write 1e-3 and 5E+2.
_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."),
)


def _yaml_load(text: str) -> Any:
    return yaml.load(text, Loader=_Loader)  # a SafeLoader subclass: no arbitrary objects


def _is_number(value: Any) -> bool:
    return not isinstance(value, bool) and isinstance(value, int | float)


def _path(value: Any, base: Path | None) -> Path:
    p = Path(os.path.expanduser(str(value)))
    return p if p.is_absolute() or base is None else (base / p)


def _check_inline_matrix(key: str, value: list, where: str) -> list:
    """An inline 4x4 matrix: 4 lists of 4 numbers (no booleans); a usage error otherwise."""
    def bad(why: str) -> ConfigError:
        return ConfigError(f"{where}: key '{key}': expected an inline 4x4 list (4 rows of 4 numbers), {why}")

    if len(value) != 4:
        raise bad(f"got {len(value)} rows")
    for i, row in enumerate(value):
        if not isinstance(row, list):
            raise bad(f"row {i + 1} is {type(row).__name__}, not a list")
        if len(row) != 4:
            raise bad(f"row {i + 1} has {len(row)} entries")
        for j, v in enumerate(row):
            if not _is_number(v):
                raise bad(f"entry [{i + 1}][{j + 1}] is {v!r}, not a number")
            if not math.isfinite(v):
                raise bad(f"entry [{i + 1}][{j + 1}] is not finite")
    return [[float(v) for v in row] for row in value]


def _check(key: str, value: Any, where: str, base: Path | None) -> Any:
    """Validate and convert one value; errors name the key and the file."""
    def bad(expected: str) -> ConfigError:
        shown = repr(value)
        if len(shown) > 80:
            shown = shown[:77] + "..."
        return ConfigError(f"{where}: key '{key}': expected {expected}, got {shown}")

    if key in _PATH_KEYS:
        if value is None and key not in ("kspace", "output"):
            return None
        if not isinstance(value, str | os.PathLike) or str(value) == "":
            raise bad("a path")
        return _path(value, base)
    if key in _BOOL_KEYS:
        if not isinstance(value, bool):
            raise bad("true or false")
        return value
    if key in _INT_KEYS:
        lo = _INT_MIN[key]
        if isinstance(value, float) and value.is_integer():  # 1e3 in YAML 1.2 is a float
            value = int(value)
        if isinstance(value, bool) or not isinstance(value, int) or value < lo:
            raise bad("a non-negative integer" if lo == 0 else f"an integer >= {lo}")
        return value
    if key == "lambda" and isinstance(value, str) and value.lower() == "auto":
        return "auto"
    if key in _FLOAT_KEYS:
        if not _is_number(value) or not math.isfinite(value):
            raise bad("a number >= 0 or auto" if key == "lambda" else "a number")
        if key in ("tick", "tolerance") and value <= 0:
            raise bad("a number > 0")
        if key == "lambda" and value < 0:
            raise bad("a number >= 0 or auto")
        if key == "image_tolerance" and value < 0:
            raise bad("a number >= 0 (0: off)")
        if key == "coil_compression" and not 0 <= value <= 1:
            raise bad("a fraction of the energy in [0, 1] (0: off)")
        return float(value)
    if key == "max_memory":
        from ..memory import parse_size

        if value in (None, "auto"):
            return "auto"
        try:
            parse_size(value)
        except ValueError as exc:
            raise bad(str(exc)) from None
        return str(value)
    if key == "refine":
        return check_refine(value, where)
    if key == "reference_time":
        if value is None or value == "first_readout":
            return None
        if not _is_number(value) or not math.isfinite(value):
            raise bad("'first_readout' or a scanner time in seconds")
        return float(value)
    if key == "cross_calibration":
        if value is None:
            return None
        if isinstance(value, list):
            return _check_inline_matrix(key, value, where)
        if isinstance(value, str) and value.strip().lower() == IDENTITY:
            return IDENTITY
        if isinstance(value, str | os.PathLike) and str(value) != "":
            return _path(value, base)
        raise bad("a path to a 4x4 text matrix, an inline 4x4 list or 'identity'")
    if key in _CHOICES:
        if not isinstance(value, str) or value.lower() not in _CHOICES[key]:
            raise bad("one of " + ", ".join(_CHOICES[key]))
        return value.lower()
    raise ConfigError(f"{where}: unknown key '{key}'")  # pragma: no cover - filtered earlier


def check_refine(value: Any, where: str) -> list[str]:
    """The ``refine`` key's value (a list or a comma-separated string of :data:`REFINABLE`),
    lower case, each once; ``where`` names the source in the error."""
    def bad(expected: str) -> ConfigError:
        return ConfigError(f"{where}: key 'refine': expected {expected}, got {value!r}")

    items = value.split(",") if isinstance(value, str) else list(value) if isinstance(value, tuple) else value
    if not isinstance(items, list) or not all(isinstance(v, str) for v in items):
        raise bad(f"a list (or comma-separated string) of {', '.join(REFINABLE)}")
    items = [v.strip().lower() for v in items if v.strip()]
    unknown = [v for v in items if v not in REFINABLE]
    if unknown:
        raise bad(f"clock_offset and/or cross_calibration (and coil_maps), not {', '.join(unknown)}")
    if "coil_maps" in items and not {"clock_offset", "cross_calibration"} & set(items):
        raise bad("coil_maps is estimated with clock_offset or cross_calibration, not alone")
    return list(dict.fromkeys(items))


def _check_names(kwargs: dict[str, Any], source: str) -> None:
    """Extensions of the outputs, and names that are more than an extension."""
    out = Path(kwargs.get("output", "recon.nii.gz"))
    name = out.name
    ext = ".nii.gz" if name.endswith(".nii.gz") else ".nii" if name.endswith(".nii") else None
    if ext is None:
        raise ConfigError(f"{source}: key 'output': must end in .nii or .nii.gz, got {str(out)!r}")
    if name == ext:
        raise ConfigError(f"{source}: key 'output': {str(out)!r} has no file name before {ext}")
    plot = kwargs.get("motion_plot")
    if plot is not None:
        pname = Path(plot).name
        if not pname.lower().endswith(".png"):
            raise ConfigError(f"{source}: key 'motion_plot': must end in .png (it is a PNG image), "
                              f"got {str(plot)!r}")
        if pname.lower() == ".png":
            raise ConfigError(f"{source}: key 'motion_plot': {str(plot)!r} has no file name before .png")


def config_from_dict(data: dict[str, Any], *, source: str = "<dict>", base: Path | None = None,
                     require_output: bool = False, config_file: Path | None = None) -> ReconConfig:
    """Build a validated :class:`ReconConfig` from a mapping of YAML keys.

    ``config_file`` is the YAML file the keys came from (an input the outputs must not
    overwrite); ``source`` is what error messages call it. Relative paths resolve against
    ``base``, by default the current directory, so every path in the config (and in the
    sidecar that records it) is absolute.
    """
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping of keys, got {type(data).__name__}")
    if base is None:
        base = Path.cwd()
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
    if "output" not in kwargs:
        kwargs["output"] = base / "recon.nii.gz"
    _check_names(kwargs, source)
    return ReconConfig(**kwargs, source=source, config_file=config_file)


def read_yaml(path: str | os.PathLike[str]) -> Any:
    """Parse a YAML config file; every problem is a :class:`ConfigError` naming the file.

    Refuses files over :data:`MAX_CONFIG_BYTES`, text that is not UTF-8, folders and YAML
    aliases; accepts YAML 1.2 numbers such as ``1e-3``.
    """
    path = Path(path)
    try:
        with open(path, "rb") as fh:
            data = fh.read(MAX_CONFIG_BYTES + 1)
    except FileNotFoundError:
        raise ConfigError(f"{path}: config file not found") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a folder, not a config file") from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read config ({exc.strerror})") from None
    if len(data) > MAX_CONFIG_BYTES:
        raise ConfigError(f"{path}: config file is larger than {MAX_CONFIG_BYTES // 1024} KiB; "
                          "a mocorecon config is a few hundred bytes")
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data[: exc.start].count(b"\n") + 1
        raise ConfigError(f"{path}: line {line}: not UTF-8 text (byte 0x{data[exc.start]:02x})") from None
    try:
        return _yaml_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = f" line {mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or "invalid YAML"
        raise ConfigError(f"{path}:{line}: {problem}".replace(":: ", ": ")) from None


_read_yaml = read_yaml


def load_config(path: str | os.PathLike[str], overrides: dict[str, Any] | None = None, *,
                overrides_source: str = "overrides") -> ReconConfig:
    """Load and validate a single-recon YAML config.

    Parameters
    ----------
    path : path-like
        YAML file; relative paths in it resolve against its folder.
    overrides : dict, optional
        Keys that replace the file's values (``--set key=value``); relative paths in them
        resolve against the current directory.
    overrides_source : str
        What an error about an override names (the CLI: ``command line``).
    """
    path = Path(path)
    data = read_yaml(path)
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of keys, got {type(data).__name__}")
    if "jobs" in data:
        raise ConfigError(f"{path}: this is a batch file (it has 'jobs'); use 'mocorecon batch'")
    base = path.resolve().parent
    merged = dict(data)  # file values resolve against base in config_from_dict
    merged.update(_checked_overrides(overrides, overrides_source))
    return config_from_dict(merged, source=str(path), base=base, config_file=path)


def _checked_overrides(overrides: dict[str, Any] | None, source: str) -> dict[str, Any]:
    """The overrides (``--set`` and the flags), paths resolved against the current directory,
    each checked on its own first: an error names ``source`` (the command line), not the YAML file."""
    out = {}
    for k, v in (overrides or {}).items():
        if not isinstance(k, str) or _field_name(k) not in _FIELDS:
            raise ConfigError(f"{source}: unknown key '{k}' (known keys: {', '.join(CONFIG_KEYS)})")
        out[k] = _resolve(k, v, Path.cwd())
        _check(k, out[k], source, Path.cwd())
    return out


def _resolve(key: str, value: Any, base: Path) -> Any:
    """Resolve a relative path value against ``base`` (non-path values pass through); used for
    overrides, which are relative to the current directory, not to the YAML file."""
    if key == "cross_calibration" and isinstance(value, str) and value.strip().lower() == IDENTITY:
        return value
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


def load_batch(path: str | os.PathLike[str], overrides: dict[str, Any] | None = None, *,
               overrides_source: str = "overrides") -> list[BatchJob]:
    """Load a batch file: ``defaults`` (mapping) and ``jobs`` (list of mappings).

    A job whose keys are invalid is returned with its ``error`` set (``mocorecon batch``
    refuses the whole batch then, before the first job). Structural problems of the file
    itself (no ``jobs``, wrong types, an invalid key in ``defaults``) and an invalid override
    (each checked on its own, named by ``overrides_source``) raise :class:`ConfigError`.
    """
    path = Path(path)
    data = read_yaml(path)
    if not isinstance(data, dict) or "jobs" not in data:
        raise ConfigError(f"{path}: a batch file needs a 'jobs' list")
    unknown = set(data) - {"defaults", "jobs"}
    if unknown:
        raise ConfigError(f"{path}: unknown key '{sorted(unknown)[0]}' (a batch file has 'defaults' and 'jobs')")
    defaults = data.get("defaults") or {}
    if not isinstance(defaults, dict):
        raise ConfigError(f"{path}: key 'defaults': expected a mapping")
    base = path.resolve().parent
    for key, value in defaults.items():  # each default on its own, even where every job overrides it
        if not isinstance(key, str) or _field_name(key) not in _FIELDS:
            raise ConfigError(f"{path}: defaults: unknown key '{key}' (known keys: {', '.join(CONFIG_KEYS)})")
        _check(key, value, f"{path}: defaults", base)
    checked = _checked_overrides(overrides, overrides_source)
    jobs = data["jobs"]
    if not isinstance(jobs, list) or not jobs:
        raise ConfigError(f"{path}: key 'jobs': expected a non-empty list")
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
        merged = {**defaults, **job, **checked}  # the file's values resolved against its folder below
        try:
            out.append(BatchJob(name, config_from_dict(merged, source=where, base=base, require_output=True,
                                                       config_file=path)))
        except ConfigError as exc:
            out.append(BatchJob(name, None, str(exc)))
    return out


def parse_override(text: str) -> tuple[str, Any]:
    """``key=value`` with the value parsed as YAML (``--set iterations=10``, ``--set lambda=1e-3``)."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected key=value")
    if len(text.encode("utf-8", "surrogateescape")) > MAX_OVERRIDE_BYTES:
        raise ConfigError(f"--set: value longer than {MAX_OVERRIDE_BYTES // 1024} KiB")
    key, raw = text.split("=", 1)
    key = key.strip().replace("-", "_")
    if _field_name(key) not in _FIELDS:
        raise ConfigError(f"--set: unknown key '{key}' (known keys: {', '.join(CONFIG_KEYS)})")
    try:
        value = _yaml_load(raw) if raw.strip() else None
    except yaml.composer.ComposerError as exc:
        raise ConfigError(f"--set {key}: {exc.problem}") from None
    except yaml.YAMLError:
        value = raw
    return key, value
