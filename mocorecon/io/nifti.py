"""NIfTI-1 output with the geometry of DESIGN.md section 4.

Conventions
-----------
- Array axes are (read, phase, slice[, volume]).
- Voxel ``(i, j, k)`` of a matrix ``N`` with voxel size ``dv`` (mm) sits at logical coordinates
  ``((i - N0//2) dv0, (j - N1//2) dv1, (k - N2//2) dv2)``: index ``N//2`` is the FOV centre
  (fftshift convention).
- ``M = [read_dir | phase_dir | slice_dir]`` (3x3, columns, patient LPS) and ``p`` (mm, LPS) is
  the FOV centre. Patient position of a voxel: ``p + M @ ((ijk - N//2) * dv)``.
- ``affine_lps[:3, :3] = M @ diag(dv)``, ``affine_lps[:3, 3] = p - M @ (dv * (N//2))``.
- The file stores ``affine_ras = diag(-1, -1, 1, 1) @ affine_lps`` (NIfTI world space is RAS+)
  as both sform and qform with code 1 (scanner), units mm and s.
- A 2D multi-slice stack is one volume with slices sorted by position along ``slice_dir``; the
  third affine column is the vector between consecutive slice centres (:func:`stack_affine`).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import nibabel as nib
import numpy as np
from numpy.typing import ArrayLike

from ..errors import InputError
from ..geometry.grid import LPS_TO_RAS, SliceGroup, _affine4, affine_lps, affine_ras, stack_affine, to_numpy
from .atomic import AtomicGroup, json_dumps

__all__ = [
    "LPS_TO_RAS",
    "SliceGroup",
    "affine_lps",
    "affine_ras",
    "nifti_image",
    "read_nifti",
    "save_nifti",
    "sidecar_path",
    "stack_affine",
    "to_numpy",
    "write_nifti",
]


def _nifti_kind(path: Path) -> str:
    name = path.name.lower()
    if name.endswith(".nii.gz"):
        return ".nii.gz"
    if name.endswith(".nii"):
        return ".nii"
    raise InputError(f"output {path} must end in .nii or .nii.gz")


def sidecar_path(nifti_path: str | os.PathLike[str]) -> Path:
    """BIDS-style JSON sidecar of a NIfTI file: ``out.nii.gz`` and ``out.nii`` -> ``out.json``.

    Parameters
    ----------
    nifti_path : str or os.PathLike
        Path ending in ``.nii`` or ``.nii.gz``.

    Returns
    -------
    pathlib.Path
        Same folder and base name, extension ``.json``.
    """
    p = Path(os.fspath(nifti_path))
    ext = _nifti_kind(p)
    return p.with_name(p.name[: -len(ext)] + ".json")


def _lps_affine(func: str, positional: tuple[Any, ...], affine_ras: ArrayLike | None,
                affine_lps: ArrayLike | None) -> np.ndarray:
    """The voxel -> LPS affine from exactly one of the keywords ``affine_ras`` / ``affine_lps``."""
    if positional:
        raise TypeError(
            f"{func}() takes the affine as a keyword: affine_ras= (voxel -> RAS+ mm, as nibabel and "
            "Reconstruction.affine give it) or affine_lps= (voxel -> patient LPS mm, as "
            "Reconstruction.affine_lps and mocorecon.geometry.grid.affine_lps give it); a positional "
            "affine is ambiguous (the two differ by a flip of x and y)")
    if (affine_ras is None) == (affine_lps is None):
        raise TypeError(f"{func}() needs exactly one of affine_ras= and affine_lps=, "
                        f"got {'both' if affine_ras is not None else 'neither'}")
    if affine_ras is not None:
        return LPS_TO_RAS @ _affine4(affine_ras, "affine_ras")  # diag(-1, -1, 1, 1) is its own inverse
    return _affine4(affine_lps, "affine_lps")


def write_nifti(
    path: str | os.PathLike[str],
    image: Any,
    *args: Any,
    affine_ras: ArrayLike | None = None,
    affine_lps: ArrayLike | None = None,
    complex_output: bool = False,
    sidecar: Mapping[str, Any] | None = None,
) -> Path:
    """Write an image as NIfTI-1 with scanner-coded sform and qform, atomically.

    Parameters
    ----------
    path : str or os.PathLike
        Output ``.nii`` or ``.nii.gz`` file; missing folders are created.
    image : numpy.ndarray or torch.Tensor, shape (N0, N1, N2) or (N0, N1, N2, V)
        Real or complex image, axes (read, phase, slice[, volume]). A 2D (N0, N1) image is
        written as a single slice.
    affine_ras, affine_lps : array_like, shape (4, 4), keyword only
        The geometry, given exactly one way: voxel index -> RAS+ mm (NIfTI world space, what
        nibabel and :attr:`Reconstruction.affine <mocorecon.pipeline.run.Reconstruction.affine>`
        hold), or voxel index -> patient LPS mm (ISMRMRD's frame, e.g. from :func:`affine_lps`,
        :func:`stack_affine` or ``Reconstruction.affine_lps``). A positional affine is a
        ``TypeError``: the two frames differ by a flip of x and y, and guessing wrong writes a
        file mirrored left-right and front-back.
    complex_output : bool, optional
        Write complex64 (real input gets a zero imaginary part). Default: magnitude float32.
    sidecar : mapping, optional
        Content of the JSON sidecar (:func:`sidecar_path`). It is serialised before anything
        is written, so a non-serialisable sidecar leaves existing outputs untouched. Image and
        sidecar are staged together and renamed image first, sidecar last
        (:class:`~mocorecon.io.atomic.AtomicGroup`): a failure replaces neither.

    Returns
    -------
    pathlib.Path
        The NIfTI path.

    Raises
    ------
    TypeError
        A positional affine, or not exactly one of ``affine_ras`` and ``affine_lps``.
    InputError
        On a wrong extension, image shape or affine, or an unwritable folder.

    Notes
    -----
    The file holds ``affine_ras = diag(-1, -1, 1, 1) @ affine_lps`` as sform and qform (code 1,
    scanner), spatial units mm and temporal units s. With a non-orthogonal (sheared) affine
    the qform can only hold its closest rotation; the sform stays exact.

    Examples
    --------
    >>> import numpy as np, tempfile, os
    >>> out = os.path.join(tempfile.mkdtemp(), "img.nii.gz")
    >>> write_nifti(out, np.ones((2, 2, 2)), affine_lps=np.eye(4)).name
    'img.nii.gz'
    >>> write_nifti(out, np.ones((2, 2, 2)), np.eye(4))
    Traceback (most recent call last):
    ...
    TypeError: write_nifti() takes the affine as a keyword: ...
    """
    aff = _lps_affine("write_nifti", args, affine_ras, affine_lps)
    target = Path(os.fspath(path))
    img = nifti_image(image, affine_lps=aff, complex_output=complex_output, name=str(target))
    sidecar_text = json_dumps(dict(sidecar)) if sidecar is not None else None
    with AtomicGroup() as group:
        save_nifti(img, group.stage(target))
        if sidecar_text is not None:
            group.stage(sidecar_path(target)).write_text(sidecar_text, encoding="utf-8")
        group.commit()
    return target


def nifti_image(image: Any, *args: Any, affine_ras: ArrayLike | None = None, affine_lps: ArrayLike | None = None,
                complex_output: bool = False, name: str = "output") -> nib.Nifti1Image:
    """The NIfTI-1 image :func:`write_nifti` writes, built in memory (nothing is written).

    Parameters are those of :func:`write_nifti` (exactly one of the keywords ``affine_ras``
    and ``affine_lps``); ``name`` is the output named in errors.
    """
    aff = _lps_affine("nifti_image", args, affine_ras, affine_lps)
    target = Path(name)
    _nifti_kind(target)
    data = to_numpy(image)
    if data.ndim == 2:
        data = data[:, :, None]
    if data.ndim not in (3, 4) or data.size == 0:
        raise InputError(
            f"image for {target} must have axes (read, phase, slice[, volume]), got shape "
            f"{data.shape}"
        )
    if not (np.issubdtype(data.dtype, np.number) or data.dtype == np.bool_):
        raise InputError(f"image for {target} must be numeric, got dtype {data.dtype}")
    if complex_output:
        data = np.asarray(data, dtype=np.complex64)
    else:
        data = np.abs(data).astype(np.float32) if np.iscomplexobj(data) else data.astype(
            np.float32
        )
    data = np.ascontiguousarray(data)
    ras = LPS_TO_RAS @ aff  # (the keyword affine_ras shadows the function here)
    img = nib.Nifti1Image(data, ras)
    hdr = img.header
    hdr.set_data_dtype(data.dtype)
    img.set_sform(ras, code=1)
    img.set_qform(ras, code=1)
    hdr.set_xyzt_units(xyz="mm", t="sec")
    hdr["descrip"] = b"mocorecon"
    return img


def save_nifti(img: nib.Nifti1Image, path: str | os.PathLike[str]) -> Path:
    """Save ``img`` to ``path`` as it is (no temporary file): for staged temporaries.

    The format follows the name (``.nii.gz`` is gzip-compressed), as nibabel decides it.
    """
    p = Path(os.fspath(path))
    nib.save(img, p)
    return p


def read_nifti(path: str | os.PathLike[str]) -> tuple[np.ndarray, np.ndarray]:
    """Read a NIfTI file into an array and its voxel -> patient-LPS affine.

    Parameters
    ----------
    path : str or os.PathLike
        ``.nii`` or ``.nii.gz`` file (opened read-only).

    Returns
    -------
    data : numpy.ndarray
        Stored array (dtype as stored, scaling applied for integer data), axes as in the file.
    affine_lps : numpy.ndarray, shape (4, 4), float64
        ``diag(-1, -1, 1, 1) @ img.affine``: nibabel's best affine (sform if coded, else qform,
        else the fallback) converted from RAS+ to LPS.

    Raises
    ------
    InputError
        If the file is missing or not a readable NIfTI image.
    """
    p = Path(os.fspath(path))
    if not p.is_file():
        raise InputError(f"NIfTI file {p} does not exist")
    try:
        img = nib.load(p, mmap=False)
        if not isinstance(img, (nib.Nifti1Image, nib.Nifti2Image)):
            raise InputError(f"{p} is not a NIfTI image ({type(img).__name__})")
        data = np.asarray(img.dataobj[...])  # stored dtype; scl_slope/inter applied if set
        aff = np.asarray(img.affine, dtype=np.float64)
    except InputError:
        raise
    except Exception as exc:  # nibabel raises many types for corrupt files
        raise InputError(f"cannot read NIfTI file {p}: {exc}") from exc
    return data, LPS_TO_RAS @ aff
