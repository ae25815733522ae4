"""Atomic file output: write to a hidden temporary file next to the target, then rename.

A reader never sees a half-written output, and a failed write leaves an existing output
byte-identical. The temporary file lives in the target's folder (so ``os.replace`` is an atomic
rename on the same file system) and keeps the target's extension(s), so that libraries that pick
the format from the name (nibabel: ``.nii.gz`` means gzip, matplotlib: ``.png``) do the right thing.

:class:`AtomicGroup` does the same for several files that belong together (an image, its plot,
its sidecar): every file is staged first, then all are renamed in staging order (the sidecar
last), with ``SIGINT``/``SIGTERM`` held back during the renames; if a rename fails, the files
already replaced are put back. So either every output is replaced or none is.

An output path that is a symbolic link is written *through* the link: the link's target is
replaced and the link stays (callers that must not write to some files check the resolved
path first, as :mod:`mocorecon.io.outputs` does).

JSON helpers convert numpy scalars and arrays, torch tensors, paths and dataclasses into plain
JSON. Non-finite floats (NaN, +-inf) become ``null`` so the files are strict JSON; complex numbers
become ``[real, imag]``.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import enum
import json
import math
import os
import secrets
import sys
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from ..errors import InputError
from ..signals import held_signals

__all__ = ["AtomicGroup", "atomic_output", "json_dumps", "to_jsonable", "write_json_atomic", "write_text_atomic",
           "temporary_name_pattern", "write_target"]

#: Suffixes that are a compression layer on top of the real extension (``.nii.gz``).
_COMPRESSION_SUFFIXES = frozenset({".gz", ".bz2", ".xz", ".zst", ".lzma"})


def _split_extension(name: str) -> tuple[str, str]:
    """Split a file name into base and extension, keeping a compression suffix with its format.

    ``"out.nii.gz"`` -> ``("out", ".nii.gz")``, ``"plot.png"`` -> ``("plot", ".png")``,
    ``"README"`` -> ``("README", "")``.
    """
    suffixes = Path(name).suffixes
    if not suffixes:
        return name, ""
    n = 2 if (suffixes[-1].lower() in _COMPRESSION_SUFFIXES and len(suffixes) >= 2) else 1
    ext = "".join(suffixes[-n:])
    base = name[: -len(ext)]
    if not base:  # a name such as ".gz" or ".nii": no base left
        return name, ""
    return base, ext


def _fsync_path(path: Path, *, directory: bool = False) -> None:
    """Best-effort ``fsync`` of a file or folder (ignored where the platform refuses)."""
    flags = os.O_RDONLY | (getattr(os, "O_DIRECTORY", 0) if directory else 0)
    try:
        fd = os.open(path, flags)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def write_target(path: str | os.PathLike[str]) -> Path:
    """The file an output path really writes: a symbolic link's (final) target, else the path."""
    p = Path(os.fspath(path))
    return Path(os.path.realpath(p)) if p.is_symlink() else p


def temporary_name_pattern(target: str | os.PathLike[str]) -> str:
    """Glob pattern (in the target's folder) of the temporary files staged for ``target``."""
    base, ext = _split_extension(Path(os.fspath(target)).name)
    return f".{base}.*.tmp{ext}"


def _prepare_folder(target: Path) -> Path:
    folder = target.parent
    if target.name in ("", ".", ".."):
        raise InputError(f"output path {target} does not name a file")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create output folder {folder}: {exc.strerror or exc}") from exc
    if not folder.is_dir():
        raise InputError(f"output folder {folder} is not a folder")
    return folder


def _new_temporary(target: Path, kind: str = "tmp") -> Path:
    """Create (exclusively, empty) a hidden ``.<base>.<random>.<kind><ext>`` next to ``target``."""
    folder = target.parent
    base, ext = _split_extension(target.name)
    for _ in range(16):
        candidate = folder / f".{base}.{secrets.token_hex(6)}.{kind}{ext}"
        try:
            fd = os.open(candidate, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError:
            continue
        except OSError as exc:
            raise InputError(
                f"cannot write to output folder {folder}: {exc.strerror or exc}"
            ) from exc
        os.close(fd)
        return candidate
    raise InputError(f"cannot create a temporary file in output folder {folder}")  # pragma: no cover


def _unlink_quietly(path: Path | None) -> None:
    if path is None:
        return
    try:
        path.unlink()
    except OSError:
        pass


class AtomicGroup:
    """Replace several files together: all of them, or none.

    Use as a context manager::

        with AtomicGroup() as group:
            tmp = group.stage("out.nii.gz")      # write the image to tmp
            side = group.stage("out.json")       # write the sidecar to side
            group.commit()                       # rename both, in staging order

    Leaving the block without :meth:`commit` (an exception, ``KeyboardInterrupt``, a signal
    turned into an exception) removes every temporary file and replaces nothing.

    Notes
    -----
    :meth:`commit` first checks that no target is a folder, then renames the staged files in
    the order they were staged, with SIGINT/SIGTERM held back. Before replacing an existing
    file it keeps a hard link to it, so that a failed rename can put back the files already
    replaced (on file systems without hard links the old file cannot be restored in that rare
    case). Each rename is atomic, so against SIGKILL or power loss every file is either old or
    new; staging the sidecar last makes a new sidecar imply a complete new image.
    """

    def __init__(self) -> None:
        self._items: list[tuple[Path, Path]] = []  # (temporary, target)
        self.committed = False

    def __enter__(self) -> AtomicGroup:
        return self

    def __exit__(self, *exc: object) -> None:
        self.discard()

    @property
    def targets(self) -> list[Path]:
        """The files the group replaces (symbolic links resolved), in staging order."""
        return [t for _, t in self._items]

    def stage(self, path: str | os.PathLike[str]) -> Path:
        """A new empty temporary file in ``path``'s folder (created if missing), for ``path``.

        A symbolic link is written through: the temporary goes next to its target and the
        target is replaced on :meth:`commit`.
        """
        if self.committed:
            raise RuntimeError("AtomicGroup already committed")
        target = write_target(path)
        _prepare_folder(target)
        if any(t == target for _, t in self._items):
            raise InputError(f"output file {target} is staged twice")
        tmp = _new_temporary(target)
        self._items.append((tmp, target))
        return tmp

    def discard(self) -> None:
        """Remove every temporary file not yet renamed (idempotent)."""
        for tmp, _ in self._items:
            if tmp.exists():
                _unlink_quietly(tmp)

    def commit(self) -> list[Path]:
        """Rename every staged file onto its target, in staging order; returns the targets."""
        for _, target in self._items:
            if target.is_dir():
                raise InputError(f"cannot write output file {target}: it is a folder")
        for tmp, _ in self._items:
            _fsync_path(tmp)
        done: list[tuple[Path, Path | None]] = []
        with held_signals():
            try:
                for tmp, target in self._items:
                    backup = None
                    if target.exists():
                        backup = target.parent / f".{target.name}.{secrets.token_hex(6)}.bak"
                        try:
                            os.link(target, backup)
                        except OSError:
                            backup = None
                    try:
                        os.replace(tmp, target)
                    except OSError as exc:
                        _unlink_quietly(backup)
                        raise InputError(f"cannot write output file {target}: {exc.strerror or exc}; "
                                         "no output was replaced") from exc
                    done.append((target, backup))
            except BaseException:
                for target, backup in reversed(done):  # put the old files back
                    try:
                        if backup is not None:
                            os.replace(backup, target)
                        else:
                            target.unlink()
                    except OSError:  # pragma: no cover - nothing better to do while failing
                        pass
                raise
            finally:
                for _, backup in done:
                    if backup is not None and backup.exists():
                        _unlink_quietly(backup)
                self.discard()
            self.committed = True
            for folder in {t.parent for t in self.targets}:
                _fsync_path(folder, directory=True)
        return self.targets


@contextmanager
def atomic_output(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it onto ``path`` if the block succeeds.

    Parameters
    ----------
    path : str or os.PathLike
        Final output file. Missing parent folders are created.

    Yields
    ------
    pathlib.Path
        Hidden temporary file in the same folder, named ``.<base>.<random>.tmp<ext>`` where
        ``<ext>`` is the target's extension (``.nii.gz``, ``.png``, ...). It already exists
        (empty, created exclusively with the usual umask permissions); write or overwrite it.

    Raises
    ------
    InputError
        If the folder cannot be created or written, or if the final rename fails. The message
        names the folder or the path.

    Notes
    -----
    On any exception inside the block (``KeyboardInterrupt`` included) the temporary file is
    removed and the exception propagates; an existing file at ``path`` is left untouched.
    On success the data are flushed to disk (best effort) and ``os.replace`` renames the file
    onto ``path`` atomically. A symbolic link at ``path`` is written through (its target is
    replaced).
    """
    target = write_target(path)
    folder = _prepare_folder(target)
    tmp = _new_temporary(target)

    try:
        yield tmp
        _fsync_path(tmp)
        try:
            os.replace(tmp, target)
        except OSError as exc:
            raise InputError(f"cannot write output file {target}: {exc.strerror or exc}") from exc
    except BaseException:
        try:
            tmp.unlink()
        except FileNotFoundError:
            pass
        except OSError:  # pragma: no cover - nothing better to do while an error propagates
            pass
        raise
    _fsync_path(folder, directory=True)


def write_text_atomic(
    path: str | os.PathLike[str], text: str, *, encoding: str = "utf-8"
) -> Path:
    """Write ``text`` to ``path`` atomically (see :func:`atomic_output`).

    Parameters
    ----------
    path : str or os.PathLike
        Output file; missing parent folders are created.
    text : str
        Content, written with ``encoding`` and no newline translation.
    encoding : str, optional
        Text encoding (default UTF-8).

    Returns
    -------
    pathlib.Path
        The output path.
    """
    target = Path(os.fspath(path))
    with atomic_output(target) as tmp:
        with open(tmp, "w", encoding=encoding, newline="") as fh:
            fh.write(text)
    return target


def _jsonable_float(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _jsonable_key(key: Any) -> str | int | float | bool | None:
    if isinstance(key, str):
        return key
    key = to_jsonable(key)
    if key is None or isinstance(key, (bool, int, float)):
        return key
    return str(key)


def to_jsonable(obj: Any) -> Any:
    """Convert ``obj`` recursively into plain JSON-compatible Python objects.

    Parameters
    ----------
    obj : Any
        Dicts (any mapping), lists, tuples, sets, numbers, strings, ``None``, numpy scalars and
        arrays, torch tensors, ``os.PathLike``, dataclass instances, enums and datetimes.

    Returns
    -------
    Any
        The same structure made of ``dict``, ``list``, ``str``, ``int``, ``float``, ``bool`` and
        ``None``. Arrays and tensors become nested lists; non-finite floats become ``None``;
        complex numbers become ``[real, imag]``; paths become strings; sets become sorted lists
        (when sortable).

    Raises
    ------
    TypeError
        For an object of any other type.
    """
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, int):  # includes IntEnum values, handled as ints
        return int(obj)
    if isinstance(obj, float):
        return _jsonable_float(obj)
    if isinstance(obj, complex):
        return [_jsonable_float(obj.real), _jsonable_float(obj.imag)]
    np = sys.modules.get("numpy")
    if np is not None:
        if isinstance(obj, np.ndarray):
            return to_jsonable(obj.tolist())
        if isinstance(obj, np.generic):
            return to_jsonable(obj.item())
    torch = sys.modules.get("torch")
    if torch is not None and isinstance(obj, torch.Tensor):
        t = obj.detach().cpu()
        if t.dtype in (torch.bfloat16, torch.float16):
            t = t.float()
        return to_jsonable(t.tolist())
    if isinstance(obj, Mapping):
        return {_jsonable_key(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, (set, frozenset)):
        items = [to_jsonable(v) for v in obj]
        try:
            return sorted(items)
        except TypeError:
            return items
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if isinstance(obj, enum.Enum):
        return to_jsonable(obj.value)
    if isinstance(obj, (_dt.datetime, _dt.date, _dt.time)):
        return obj.isoformat()
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    raise TypeError(f"object of type {type(obj).__name__} cannot be written to JSON")


def json_dumps(obj: Any) -> str:
    """Serialise ``obj`` as strict JSON text, indent 2, keys in insertion order, final newline.

    Parameters
    ----------
    obj : Any
        Anything :func:`to_jsonable` accepts.

    Returns
    -------
    str
        The JSON document.
    """
    return json.dumps(to_jsonable(obj), indent=2, allow_nan=False, ensure_ascii=False) + "\n"


def write_json_atomic(path: str | os.PathLike[str], obj: Any) -> Path:
    """Write ``obj`` as JSON (indent 2, see :func:`json_dumps`) to ``path`` atomically.

    Parameters
    ----------
    path : str or os.PathLike
        Output file; missing parent folders are created.
    obj : Any
        Anything :func:`to_jsonable` accepts. It is serialised before the file is touched, so a
        ``TypeError`` leaves an existing file unchanged.

    Returns
    -------
    pathlib.Path
        The output path.
    """
    return write_text_atomic(path, json_dumps(obj))
