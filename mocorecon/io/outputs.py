"""The outputs of one reconstruction run: planned and checked before any work, written together.

Guarantees (README, "Errors and guarantees")
--------------------------------------------
- **Inputs are never written.** :func:`plan_outputs` resolves every output path (the NIfTI, its
  JSON sidecar, the motion plot, and the ``_groupN`` files a split 2D stack may add) before
  anything is read, and refuses (exit 2) any that is, resolves to, or is a hard link of an input:
  the k-space, the tracking log, the cross-calibration file, the coil maps or the config file.
- **Every destination is checked up front**: the extension (``.nii``/``.nii.gz``, ``.png``),
  not an existing folder, a folder that exists or can be created, and is writable.
- **All outputs are replaced, or none.** :func:`write_outputs` stages every file as a hidden
  temporary in its destination folder, then renames them all, the sidecars last
  (:class:`~mocorecon.io.atomic.AtomicGroup`). A failure (a full disk included), SIGINT or
  SIGTERM removes the temporaries and replaces nothing.
- Against SIGKILL or power loss each file is still replaced atomically, and a new sidecar
  implies a complete new image: the sidecar records the image's SHA-256.
- An output path that is a **symbolic link** is refused when it points at an input; otherwise
  the link's target is replaced and the link is kept.

Provenance (``--resume``)
-------------------------
:func:`fingerprint` hashes the resolved config, the inputs' contents (size and SHA-256) and the
mocorecon version; the sidecar stores it under ``provenance``, and :func:`up_to_date` skips a
job only when the stored fingerprint, the current one and the image's hash all agree.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .._version import __version__
from ..errors import ConfigError, InputError
from .atomic import AtomicGroup, json_dumps, temporary_name_pattern, to_jsonable, write_target
from .nifti import nifti_image, save_nifti, sidecar_path

__all__ = ["CODE_URL", "OutputPlan", "check_batch_outputs", "check_destination", "fingerprint", "generated_by",
           "group_path", "input_files", "plan_outputs", "remove_temporaries", "software_versions", "sources",
           "up_to_date", "write_outputs"]

_HASH_CHUNK = 1 << 20


def _nifti_ext(name: str) -> str:
    return ".nii.gz" if name.endswith(".nii.gz") else ".nii"


def group_path(out: str | os.PathLike[str], gi: int) -> Path:
    """File of slice group ``gi`` (0-based) of a split 2D stack: ``out_group{gi+1}.nii[.gz]``;
    group 0 is ``out`` itself."""
    out = Path(out)
    if gi == 0:
        return out
    ext = _nifti_ext(out.name)
    return out.with_name(out.name[: -len(ext)] + f"_group{gi + 1}{ext}")


def input_files(cfg: Any) -> dict[str, Path]:
    """The input files of a config, by key: everything an output must never overwrite."""
    out: dict[str, Path] = {}
    for key in ("kspace", "tracking", "coil_maps"):
        p = getattr(cfg, key, None)
        if p is not None:
            out[key] = Path(p)
    xcal = getattr(cfg, "cross_calibration", None)
    if isinstance(xcal, Path):
        out["cross_calibration"] = xcal
    conf = getattr(cfg, "config_file", None)
    if conf is not None:
        out["config"] = Path(conf)
    return out


def _same_file(a: Path, b: Path) -> str | None:
    """Why writing ``a`` would write ``b`` ("the same file", "a symbolic link to it", "a hard
    link to it"), or None."""
    try:
        ra, rb = os.path.realpath(a), os.path.realpath(b)
    except (OSError, ValueError):
        return None
    if ra == rb:
        return "a symbolic link to it" if a.is_symlink() else "the same file"
    try:
        if a.exists() and b.exists() and os.path.samefile(a, b):
            return "a hard link to it"
    except OSError:
        return None
    return None


def _check_not_input(path: Path, role: str, inputs: dict[str, Path]) -> None:
    for key, inp in inputs.items():
        why = _same_file(path, inp)
        if why is not None:
            raise ConfigError(f"{path}: the {role} output would overwrite the {key} input {inp} ({why}); "
                              "choose another output path")


def check_destination(path: str | os.PathLike[str], role: str, inputs: dict[str, Path]) -> Path:
    """Check one output path before any work; returns the file it will write.

    Raises :class:`ConfigError` (exit 2) when it would overwrite an input or is an existing
    folder, :class:`InputError` (exit 1) when its folder cannot be created or written.
    """
    p = Path(os.fspath(path))
    _check_not_input(p, role, inputs)
    target = write_target(p)
    if target.is_dir():
        raise ConfigError(f"{p}: the {role} output is an existing folder; give a file name")
    folder = target.parent
    ancestor = folder
    while not ancestor.exists() and ancestor != ancestor.parent:
        if ancestor.is_symlink():  # a dangling link in the folder path
            raise InputError(f"{folder}: cannot create the output folder ({ancestor} is a broken symbolic link)")
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise InputError(f"{folder}: cannot create the output folder ({ancestor} is a file)")
    if not os.access(ancestor, os.W_OK | os.X_OK):
        raise InputError(f"{ancestor}: output folder is not writable")
    return target


def _check_group_names(image: Path, inputs: dict[str, Path]) -> None:
    """No input may sit where a ``_groupN`` file of a split stack (or its sidecar) would go."""
    pattern = _group_pattern(image)
    try:
        folder = Path(os.path.realpath(image.parent))
    except (OSError, ValueError):
        return
    for key, inp in inputs.items():
        for cand in {inp, Path(os.path.realpath(inp))}:
            try:
                same_folder = Path(os.path.realpath(cand.parent)) == folder
            except (OSError, ValueError):
                continue
            if same_folder and pattern.match(cand.name):
                raise ConfigError(f"{image}: a split 2D stack would write {image.parent / cand.name}, which is the "
                                  f"{key} input {inp}; choose another output path")
    if folder.is_dir():  # existing group files that are links to an input, or folders
        for existing in folder.iterdir():
            if pattern.match(existing.name):
                _check_not_input(existing, "slice-group", inputs)
                if existing.is_dir():
                    raise ConfigError(f"{existing}: a split 2D stack would write this slice-group output, which "
                                      "is an existing folder; choose another output path")


@dataclass
class OutputPlan:
    """Where a run writes, checked before any work (:func:`plan_outputs`).

    Attributes
    ----------
    image : Path
        The NIfTI as configured (group 0 of a split 2D stack).
    motion_plot : Path or None
        The motion plot PNG, if configured.
    inputs : dict of str to Path
        The run's input files, by config key (``config`` for the config file).
    refined_calibration : Path or None
        Where the refined cross-calibration goes (``refined_calibration_out``), if configured.
    fingerprint : dict or None
        :func:`fingerprint` of the config, stored in the sidecars as ``provenance``.
    """

    image: Path
    motion_plot: Path | None
    inputs: dict[str, Path] = field(default_factory=dict)
    fingerprint: dict[str, Any] | None = None
    refined_calibration: Path | None = None

    def image_path(self, gi: int) -> Path:
        """NIfTI of slice group ``gi`` (0: :attr:`image`)."""
        return group_path(self.image, gi)

    def paths(self, n_groups: int = 1) -> list[tuple[str, Path]]:
        """(role, path) of every output of a run with ``n_groups`` image files."""
        out: list[tuple[str, Path]] = []
        for gi in range(n_groups):
            img = self.image_path(gi)
            out += [("image" if gi == 0 else "slice-group image", img),
                    ("sidecar" if gi == 0 else "slice-group sidecar", sidecar_path(img))]
        if self.motion_plot is not None:
            out.append(("motion plot", self.motion_plot))
        if self.refined_calibration is not None:
            out.append(("refined cross-calibration", self.refined_calibration))
        return out

    def check(self, n_groups: int = 1) -> None:
        """Check every destination (see :func:`check_destination`) and that no two coincide."""
        seen: dict[str, tuple[str, Path]] = {}
        for role, p in self.paths(n_groups):
            target = check_destination(p, role, self.inputs)
            key = os.path.realpath(target)
            if key in seen:
                other_role, other = seen[key]
                raise ConfigError(f"{p}: the {role} output and the {other_role} output {other} are the same file")
            seen[key] = (role, p)


def plan_outputs(cfg: Any, *, with_fingerprint: bool = True) -> OutputPlan:
    """Resolve and check every output of ``cfg`` before any work (see the module notes).

    Raises
    ------
    ConfigError
        An output that would overwrite an input, is an existing folder, has a wrong extension,
        or coincides with another output (exit 2).
    InputError
        An output folder that cannot be created or written (exit 1).
    """
    image = Path(cfg.output)
    name = image.name
    if not (name.endswith(".nii") or name.endswith(".nii.gz")) or name in (".nii", ".nii.gz"):
        raise ConfigError(f"{cfg.source}: key 'output': must be a file name ending in .nii or .nii.gz, "
                          f"got {str(image)!r}")
    plot = Path(cfg.motion_plot) if getattr(cfg, "motion_plot", None) is not None else None
    if plot is not None and (not plot.name.lower().endswith(".png") or plot.name.lower() == ".png"):
        raise ConfigError(f"{cfg.source}: key 'motion_plot': must be a file name ending in .png, got {str(plot)!r}")
    if getattr(cfg, "refined_calibration_out", None) is not None and not getattr(cfg, "refine", None):
        raise ConfigError(f"{cfg.source}: key 'refined_calibration_out': needs 'refine' (clock_offset and/or "
                          "cross_calibration); without it there is nothing refined to write")
    plan = _plan_of(cfg)
    plan.check(1)
    _check_group_names(image, plan.inputs)
    if with_fingerprint:
        plan.fingerprint = fingerprint(cfg)
    return plan


def _plan_of(cfg: Any) -> OutputPlan:
    plot = Path(cfg.motion_plot) if getattr(cfg, "motion_plot", None) is not None else None
    xref = getattr(cfg, "refined_calibration_out", None)
    return OutputPlan(image=Path(cfg.output), motion_plot=plot, inputs=input_files(cfg),
                      refined_calibration=Path(xref) if xref is not None else None)


def _group_pattern(image: Path) -> re.Pattern[str]:
    ext = _nifti_ext(image.name)
    return re.compile(rf"^{re.escape(image.name[: -len(ext)])}_group\d+({re.escape(ext)}|\.json)$")


def check_batch_outputs(jobs: Sequence[tuple[str, Any]]) -> None:
    """Refuse, before the first job, two jobs that write the same file (after resolving
    symbolic links and relative paths, sidecars, plots and slice-group files included) and a job
    that writes another job's input. Raises :class:`ConfigError` (exit 2)."""
    owners: dict[str, tuple[str, str, Path]] = {}
    for name, cfg in jobs:
        for role, p in _plan_of(cfg).paths(1):
            key = os.path.realpath(write_target(p))
            if key in owners and owners[key][0] != name:
                other, other_role, other_path = owners[key]
                raise ConfigError(f"jobs '{other}' and '{name}' both write {key} (the {other_role} output {other_path} "
                                  f"and the {role} output {p}); give each job its own output")
            owners[key] = (name, role, p)
    for name, cfg in jobs:
        image = Path(cfg.output)
        folder = os.path.realpath(image.parent)
        pattern = _group_pattern(image)
        for key, (other, role, p) in owners.items():
            if other != name and os.path.dirname(key) == folder and pattern.match(os.path.basename(key)):
                raise ConfigError(f"job '{other}' writes {p} (its {role} output), where a split 2D stack of job "
                                  f"'{name}' ({image}) would write a slice group; give the jobs other names")
        for key_in, inp in input_files(cfg).items():
            rk = os.path.realpath(inp)
            if key_in != "config" and rk in owners and owners[rk][0] != name:
                other, role, p = owners[rk]
                raise ConfigError(f"job '{other}' writes {p} (its {role} output), which is the {key_in} input of "
                                  f"job '{name}'")


def remove_temporaries(cfg: Any) -> list[Path]:
    """Remove the temporary files a run of ``cfg`` may have left (after its process was
    killed): the hidden ``.<name>.<random>.tmp<ext>`` and ``.bak`` files next to each output."""
    removed: list[Path] = []
    plan = _plan_of(cfg)
    patterns: list[tuple[Path, str]] = []
    for _, p in plan.paths(1):
        target = write_target(p)
        patterns += [(target.parent, temporary_name_pattern(target)), (target.parent, f".{target.name}.*.bak")]
    ext = _nifti_ext(plan.image.name)
    base = plan.image.name[: -len(ext)]
    patterns += [(plan.image.parent, f".{base}_group*.*.tmp{ext}"), (plan.image.parent, f".{base}_group*.*.tmp.json")]
    for folder, pattern in patterns:
        if not folder.is_dir():
            continue
        for f in folder.glob(pattern):
            try:
                f.unlink()
                removed.append(f)
            except OSError:
                pass
    return removed


# --------------------------------------------------------------------------- provenance
#: Where mocorecon's code lives (the sidecar's ``GeneratedBy[0].CodeURL``).
CODE_URL = "https://github.com/mocorecon/mocorecon"


def generated_by() -> list[dict[str, str]]:
    """The BIDS ``GeneratedBy`` entry of a sidecar: name, version and code URL of mocorecon."""
    return [{"Name": "mocorecon", "Version": __version__, "CodeURL": CODE_URL}]


def sources(cfg: Any) -> list[str]:
    """The BIDS ``Sources`` of a sidecar: the data files a run read (k-space, tracking log,
    cross-calibration file, coil maps; not the config, whose content is in ``parameters``), as
    the config resolved them (absolute paths)."""
    return [str(p) for key, p in input_files(cfg).items() if key != "config"]


def software_versions() -> dict[str, str | None]:
    """Versions of Python and of the packages that compute an image (None: not installed)."""
    import platform
    from importlib import metadata

    out: dict[str, str | None] = {"python": platform.python_version()}
    for name in ("numpy", "torch", "finufft", "torchkbnufft", "cufinufft"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            if name != "cufinufft":  # a CUDA extra: listed only where installed
                out[name] = None
    return out


def _sha256(path: str | os.PathLike[str]) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        while chunk := fh.read(_HASH_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def fingerprint(cfg: Any) -> dict[str, Any]:
    """What makes an output up to date: the resolved config, the inputs and the version.

    Returns
    -------
    dict
        ``{"mocorecon_version", "config_sha256", "inputs": {key: {"path", "size", "sha256"}}}``;
        the config hash is over the canonical JSON of every resolved parameter.
    """
    params = json.dumps(to_jsonable(cfg.to_dict()), sort_keys=True, separators=(",", ":"))
    inputs: dict[str, Any] = {}
    for key, p in input_files(cfg).items():
        if key == "config":  # its content is in the resolved parameters
            continue
        try:
            inputs[key] = {"path": str(p), "size": os.stat(p).st_size, "sha256": _sha256(p)}
        except OSError as exc:
            inputs[key] = {"path": str(p), "error": exc.strerror or str(exc)}
    return {"mocorecon_version": __version__,
            "config_sha256": hashlib.sha256(params.encode("utf-8")).hexdigest(),
            "inputs": inputs}


def _differs(stored: Any, current: dict[str, Any]) -> str | None:
    if not isinstance(stored, dict):
        return "its sidecar has no provenance"
    if stored.get("mocorecon_version") != current["mocorecon_version"]:
        return f"made by mocorecon {stored.get('mocorecon_version')}, this is {current['mocorecon_version']}"
    if stored.get("config_sha256") != current["config_sha256"]:
        return "the parameters changed"
    old = stored.get("inputs") or {}
    for key in sorted(set(old) | set(current["inputs"])):
        if old.get(key) != current["inputs"].get(key):
            return f"the {key} input changed"
    return None


def up_to_date(cfg: Any) -> tuple[bool, str]:
    """Whether the outputs of ``cfg`` exist and were made from the same config, inputs and
    version (``--resume``); returns ``(ok, reason)``."""
    paths = [Path(cfg.output)]
    try:
        side = json.loads(sidecar_path(paths[0]).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False, "no complete earlier output"
    if not isinstance(side, dict):
        return False, "its sidecar is not a JSON object"
    why = _differs(side.get("provenance"), fingerprint(cfg))
    if why is not None:
        return False, why
    files = side.get("output_files") or [str(paths[0])]
    for f in files:
        try:
            s = side if Path(f) == paths[0] else json.loads(sidecar_path(f).read_text(encoding="utf-8"))
            if not isinstance(s, dict) or s.get("output_sha256") != _sha256(f):
                return False, f"{f} does not match its sidecar"
        except (OSError, ValueError):
            return False, f"{f} or its sidecar is missing"
    xref = getattr(cfg, "refined_calibration_out", None)
    if xref is not None and "refinement" in side and not Path(xref).is_file():
        return False, f"{xref} (the refined cross-calibration) is missing"
    return True, f"{cfg.output} is up to date"


# --------------------------------------------------------------------------- writing
def _write_error(exc: OSError, path: Path) -> InputError:
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        return InputError(f"{path}: no space left on device ({exc.strerror or exc}); nothing was replaced, "
                          "the existing outputs are kept")
    return InputError(f"{path}: cannot write the output ({exc.strerror or exc}); nothing was replaced")


def write_outputs(plan: OutputPlan, groups: Sequence[tuple[Any, Any]], stats: dict[str, Any], *,
                  complex_output: bool = False, motion_plot: Any = None,
                  refined_calibration: Any = None) -> list[Path]:
    """Write a run's outputs together: all replaced, or none (see the module notes).

    Parameters
    ----------
    plan : OutputPlan
        From :func:`plan_outputs` (checked before the work).
    groups : sequence of (image, affine_lps)
        One NIfTI per slice group (one for 3D data and uniform stacks).
    stats : dict
        The sidecar content; ``provenance`` is added to it (in place).
    complex_output : bool
        complex64 instead of magnitude float32.
    motion_plot : matplotlib.figure.Figure, optional
        Written to ``plan.motion_plot`` when both are given.
    refined_calibration : array_like (4, 4), optional
        Written to ``plan.refined_calibration`` (4x4 text) when both are given.

    Returns
    -------
    list of Path
        The NIfTI files, then the plot.
    """
    n = len(groups)
    plan.check(n)
    paths = [plan.image_path(gi) for gi in range(n)]
    if plan.fingerprint is not None:
        stats["provenance"] = plan.fingerprint
    with AtomicGroup() as group:
        current = paths[0]
        try:
            digests = []
            for (img, aff), path in zip(groups, paths):
                current = path
                nimg = nifti_image(img, affine_lps=aff, complex_output=complex_output, name=str(path))
                tmp = group.stage(path)
                save_nifti(nimg, tmp)
                digests.append(_sha256(tmp))
            written = list(paths)
            if motion_plot is not None and plan.motion_plot is not None:
                from .plots import save_png

                current = plan.motion_plot
                save_png(motion_plot, group.stage(plan.motion_plot), atomic=False)
                written.append(plan.motion_plot)
            if refined_calibration is not None and plan.refined_calibration is not None:
                from .tracking import cross_calibration_text

                current = plan.refined_calibration
                with open(group.stage(plan.refined_calibration), "w", encoding="utf-8") as fh:
                    fh.write(cross_calibration_text(refined_calibration, plan.refined_calibration))
                written.append(plan.refined_calibration)
            for gi, path in enumerate(paths):  # sidecars last: a new sidecar implies a new image
                current = sidecar_path(path)
                text = json_dumps({**stats, "output": str(path), "slice_group": gi, "output_sha256": digests[gi],
                                   "output_files": [str(p) for p in paths]})
                with open(group.stage(current), "w", encoding="utf-8") as fh:
                    fh.write(text)
        except OSError as exc:
            raise _write_error(exc, current) from exc
        group.commit()
    return written
