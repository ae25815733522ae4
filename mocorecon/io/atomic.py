"""Atomic file output: write to a hidden temporary file next to the target, then rename.

A reader never sees a half-written output, and a failed write leaves an existing output
byte-identical. The temporary file lives in the target's folder (so ``os.replace`` is an atomic
rename on the same file system) and keeps the target's extension(s), so that libraries that pick
the format from the name (nibabel: ``.nii.gz`` means gzip, matplotlib: ``.png``) do the right thing.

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

from mocorecon.errors import InputError

__all__ = ["atomic_output", "json_dumps", "to_jsonable", "write_json_atomic", "write_text_atomic"]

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
    onto ``path`` atomically.
    """
    target = Path(os.fspath(path))
    folder = target.parent
    if target.name in ("", ".", ".."):
        raise InputError(f"output path {target} does not name a file")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"cannot create output folder {folder}: {exc.strerror or exc}") from exc
    if not folder.is_dir():
        raise InputError(f"output folder {folder} is not a folder")

    base, ext = _split_extension(target.name)
    tmp: Path | None = None
    for _ in range(16):
        candidate = folder / f".{base}.{secrets.token_hex(6)}.tmp{ext}"
        try:
            fd = os.open(candidate, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError:
            continue
        except OSError as exc:
            raise InputError(
                f"cannot write to output folder {folder}: {exc.strerror or exc}"
            ) from exc
        os.close(fd)
        tmp = candidate
        break
    if tmp is None:  # pragma: no cover - 16 collisions of 48 random bits
        raise InputError(f"cannot create a temporary file in output folder {folder}")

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
