"""The image grid, written once (DESIGN section 4): voxel indices, logical and patient mm, affines.

- Voxel ``(i, j, k)`` of a matrix ``N`` with voxel size ``dv`` (mm) sits at logical coordinates
  ``((i - N0//2) dv0, (j - N1//2) dv1, (k - N2//2) dv2)``: index ``N//2`` is the FOV centre
  (fftshift convention).
- ``M = [read_dir | phase_dir | slice_dir]`` (3x3, columns, patient LPS) and ``p`` (mm, LPS) is
  the FOV centre. Patient position of a voxel: ``p + M @ ((ijk - N//2) * dv)``.
- ``affine_lps[:3, :3] = M @ diag(dv)``, ``affine_lps[:3, 3] = p - M @ (dv * (N//2))``;
  ``affine_ras = diag(-1, -1, 1, 1) @ affine_lps`` (NIfTI world space is RAS+).
- A 2D multi-slice stack is one volume with slices sorted by position along ``slice_dir``; the
  third affine column is the vector between consecutive slice centres (:func:`stack_affine`).
- A larger grid over the same centre (the solve grid, which spans an oversampled FOV) holds a
  smaller one at index offsets ``G//2 - N//2`` (:func:`centre_crop`, :func:`centre_pad`).
"""

from __future__ import annotations

import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from numpy.typing import ArrayLike
from torch import Tensor

from ..errors import InputError

__all__ = [
    "LPS_TO_RAS",
    "SliceGroup",
    "affine_lps",
    "affine_ras",
    "centre_crop",
    "centre_pad",
    "stack_affine",
    "to_numpy",
    "voxel_coordinates",
    "voxel_index",
]


def to_numpy(x: Any) -> np.ndarray:
    """Return ``x`` (numpy array, torch tensor on any device, or array-like) as a numpy array.

    Torch tensors are detached and moved to the CPU; lazy conjugate/negative views are resolved
    and half-precision floats are promoted to float32.
    """
    if isinstance(x, Tensor):
        t = x.detach().cpu()
        if t.is_complex():
            t = t.resolve_conj()
        t = t.resolve_neg()
        if t.dtype in (torch.bfloat16, torch.float16):
            t = t.float()
        if t.dtype == torch.complex32:
            t = t.to(torch.complex64)
        return t.numpy()
    return np.asarray(x)


def voxel_coordinates(matrix: Sequence[int], voxel_size_mm: Any, *, dtype: torch.dtype = torch.float64,
                      device: torch.device | str | None = None) -> Tensor:
    """Logical coordinates (mm) of every voxel centre, shape ``(*matrix, nd)``:
    ``u[i, ...] = ((i - N0//2) dv0, ...)``."""
    dv = torch.as_tensor(voxel_size_mm, dtype=dtype, device=device)
    axes = [(torch.arange(int(n), dtype=dtype, device=device) - int(n) // 2) * dv[d] for d, n in enumerate(matrix)]
    return torch.stack(torch.meshgrid(*axes, indexing="ij"), dim=-1)


def voxel_index(points_mm: Tensor, matrix: Sequence[int], voxel_size_mm: Any) -> Tensor:
    """Fractional voxel indices (..., nd) of logical points (..., nd) in mm (inverse of
    :func:`voxel_coordinates`)."""
    dv = torch.as_tensor(voxel_size_mm, dtype=points_mm.dtype, device=points_mm.device)
    half = torch.tensor([int(n) // 2 for n in matrix], dtype=points_mm.dtype, device=points_mm.device)
    return points_mm / dv + half


def centre_crop(img: Tensor, matrix: Sequence[int]) -> Tensor:
    """The central ``matrix`` of a larger grid over the same centre (leading axes kept):
    index ``N//2`` of the result is index ``G//2`` of the input."""
    nd = len(matrix)
    G = img.shape[img.ndim - nd:]
    idx = tuple(slice(g // 2 - n // 2, g // 2 - n // 2 + n) for g, n in zip(G, matrix))
    return img[(Ellipsis, *idx)]


def centre_pad(x: Tensor, grid: Sequence[int]) -> Tensor:
    """Edge-replicate ``x`` (C, *N) onto a larger grid (C, *G) over the same centre (the
    inverse placement of :func:`centre_crop`); complex input is padded per part."""
    shape = x.shape[1:]
    if tuple(shape) == tuple(grid):
        return x
    pads: list[int] = []
    for g, n in reversed(list(zip(grid, shape))):
        before = g // 2 - n // 2
        pads += [before, g - n - before]
    if torch.is_complex(x):
        re = torch.nn.functional.pad(x.real[None], pads, mode="replicate")[0]
        im = torch.nn.functional.pad(x.imag[None], pads, mode="replicate")[0]
        return torch.complex(re, im)
    return torch.nn.functional.pad(x[None], pads, mode="replicate")[0]


#: Homogeneous LPS <-> RAS flip (its own inverse), shape (4, 4).
LPS_TO_RAS = np.diag([-1.0, -1.0, 1.0, 1.0])

#: Tolerance on the orthonormality of ``M`` (direction cosines are stored as float32).
_ORTHO_TOL = 1e-3


def _vec3(x: Any, name: str) -> np.ndarray:
    v = np.asarray(to_numpy(x), dtype=np.float64).reshape(-1)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise InputError(f"{name} must be 3 finite numbers, got {np.asarray(to_numpy(x)).tolist()}")
    return v


def _direction_matrix(read_dir: Any, phase_dir: Any, slice_dir: Any) -> np.ndarray:
    """``M = [read | phase | slice]`` (3, 3), columns checked to be orthonormal."""
    m = np.column_stack(
        [_vec3(read_dir, "read_dir"), _vec3(phase_dir, "phase_dir"), _vec3(slice_dir, "slice_dir")]
    )
    err = np.abs(m.T @ m - np.eye(3)).max()
    if err > _ORTHO_TOL:
        raise InputError(
            "read_dir, phase_dir and slice_dir must be orthonormal (patient LPS unit vectors), "
            f"got M^T M - I up to {err:.3g}: M columns {m.T.tolist()}"
        )
    return m


def _voxel_size(x: Any, n: int, name: str) -> np.ndarray:
    v = np.asarray(to_numpy(x), dtype=np.float64).reshape(-1)
    if v.shape != (n,) or not np.all(np.isfinite(v)) or np.any(v <= 0):
        raise InputError(f"{name} must be {n} positive sizes in mm, got {v.tolist()}")
    return v


def _matrix_size(x: Any, n: int, name: str) -> np.ndarray:
    raw = np.asarray(to_numpy(x)).reshape(-1)
    if raw.shape != (n,):
        raise InputError(f"{name} must be {n} integers, got {raw.tolist()}")
    v = raw.astype(np.int64)
    if np.any(v != raw) or np.any(v < 1):
        raise InputError(f"{name} must be {n} positive integers, got {raw.tolist()}")
    return v


def affine_lps(
    read_dir: ArrayLike,
    phase_dir: ArrayLike,
    slice_dir: ArrayLike,
    position: ArrayLike,
    voxel_size_mm: ArrayLike,
    matrix: ArrayLike,
) -> np.ndarray:
    """Voxel-index -> patient-LPS affine of a reconstruction grid.

    Parameters
    ----------
    read_dir, phase_dir, slice_dir : array_like, shape (3,)
        Unit direction vectors of the logical axes in patient LPS (columns of ``M``), orthonormal
        within 1e-3 (either handedness).
    position : array_like, shape (3,)
        FOV centre ``p`` in patient LPS, mm.
    voxel_size_mm : array_like, shape (3,)
        Voxel size ``dv`` along (read, phase, slice), mm.
    matrix : array_like of int, shape (3,)
        Reconstruction matrix ``N``.

    Returns
    -------
    numpy.ndarray, shape (4, 4), float64
        ``A`` with ``A[:3, :3] = M @ diag(dv)``, ``A[:3, 3] = p - M @ (dv * (N // 2))``, so that
        voxel ``N // 2`` maps to ``p``.

    Raises
    ------
    InputError
        On non-finite or wrongly shaped input, non-orthonormal directions, non-positive sizes.
    """
    m = _direction_matrix(read_dir, phase_dir, slice_dir)
    p = _vec3(position, "position")
    dv = _voxel_size(voxel_size_mm, 3, "voxel_size_mm")
    n = _matrix_size(matrix, 3, "matrix")
    out = np.eye(4)
    out[:3, :3] = m @ np.diag(dv)
    out[:3, 3] = p - m @ (dv * (n // 2))
    return out


def _affine4(a: Any, name: str = "affine_lps") -> np.ndarray:
    arr = np.asarray(to_numpy(a), dtype=np.float64)
    if arr.shape != (4, 4) or not np.all(np.isfinite(arr)):
        raise InputError(f"{name} must be a finite 4x4 matrix, got shape {arr.shape}")
    if not np.allclose(arr[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise InputError(f"{name} last row must be [0, 0, 0, 1], got {arr[3].tolist()}")
    if abs(np.linalg.det(arr[:3, :3])) < 1e-12:
        raise InputError(f"{name} is singular: {arr.tolist()}")
    return arr


def affine_ras(affine_lps: ArrayLike) -> np.ndarray:
    """Convert a voxel -> patient-LPS affine into the voxel -> RAS+ affine NIfTI stores.

    Parameters
    ----------
    affine_lps : array_like, shape (4, 4)
        Voxel index -> patient LPS (mm).

    Returns
    -------
    numpy.ndarray, shape (4, 4), float64
        ``diag(-1, -1, 1, 1) @ affine_lps``.
    """
    arr = np.asarray(to_numpy(affine_lps), dtype=np.float64)
    if arr.shape != (4, 4):
        raise InputError(f"affine_lps must be 4x4, got shape {arr.shape}")
    return LPS_TO_RAS @ arr


@dataclass(frozen=True)
class SliceGroup:
    """One consistent group of a 2D multi-slice stack, written as one NIfTI volume.

    Attributes
    ----------
    indices : numpy.ndarray of int, shape (n,)
        Input slice indices in output order (ascending position along ``slice_dir``):
        output slice ``k`` is input slice ``indices[k]``.
    affine_lps : numpy.ndarray, shape (4, 4), float64
        Voxel ``(i, j, k)`` -> patient LPS (mm) for the stacked volume of shape (N0, N1, n).
    step_mm : float
        Length of the third affine column: slice spacing (centre to centre) for ``n >= 2``,
        the slice thickness for a single slice.

    Notes
    -----
    Unpacks as ``indices, affine_lps = group``.
    """

    indices: np.ndarray
    affine_lps: np.ndarray
    step_mm: float

    def __iter__(self) -> Iterator[np.ndarray]:
        return iter((self.indices, self.affine_lps))

    def __len__(self) -> int:
        return 2


def _per_slice(x: Any, s: int, name: str) -> np.ndarray:
    arr = np.asarray(to_numpy(x), dtype=np.float64)
    if arr.shape == (3,):
        arr = np.broadcast_to(arr, (s, 3))
    if arr.shape != (s, 3) or not np.all(np.isfinite(arr)):
        raise InputError(f"{name} must have shape (3,) or ({s}, 3) with finite values, "
                         f"got shape {arr.shape}")
    return np.array(arr)


def stack_affine(
    read_dir: ArrayLike,
    phase_dir: ArrayLike,
    slice_dirs: ArrayLike,
    positions: ArrayLike,
    voxel_size_inplane: ArrayLike,
    matrix_inplane: ArrayLike,
    *,
    slice_thickness_mm: float | None = None,
    tol_mm: float = 1e-3,
    tol_dir: float = 1e-4,
) -> list[SliceGroup]:
    """Affine(s) of a 2D multi-slice stack, one per consistent group of slices.

    Parameters
    ----------
    read_dir, phase_dir, slice_dirs : array_like, shape (3,) or (S, 3)
        Direction vectors (patient LPS) shared by all slices or given per slice.
    positions : array_like, shape (S, 3)
        Slice centres in patient LPS, mm, in acquisition (input) order.
    voxel_size_inplane : array_like, shape (2,)
        In-plane voxel size (read, phase), mm.
    matrix_inplane : array_like of int, shape (2,)
        In-plane matrix (N0, N1).
    slice_thickness_mm : float, optional
        Slice thickness, mm, used as the third column's length for single-slice groups. When
        omitted, a single slice taken out of a larger stack uses the distance to its nearest
        neighbour of the same orientation; a lone slice without it is an error.
    tol_mm : float, optional
        Position tolerance (mm) for equal in-plane offsets and uniform spacing.
    tol_dir : float, optional
        Tolerance on direction-vector components for "same orientation".

    Returns
    -------
    list of SliceGroup
        One group if all slices share orientation and in-plane offset and are uniformly spaced
        along ``slice_dir``; otherwise groups of consistent orientation, in-plane offset and
        uniform spacing (orientation groups in order of first appearance, then by position),
        with a ``UserWarning`` saying why the stack was split. Each group's affine has
        ``A[:3, 0] = read * dv0``, ``A[:3, 1] = phase * dv1``, ``A[:3, 2]`` = vector between
        consecutive slice centres (mean over the group), and origin
        ``p_0 - M[:, :2] @ (dv[:2] * (N[:2] // 2))`` with ``p_0`` the first slice's centre.

    Raises
    ------
    InputError
        On malformed input, two slices at the same position, or a lone slice without a
        thickness.

    Notes
    -----
    Slices whose in-plane offsets differ are split too: keeping them in one volume would need a
    sheared affine, which the qform (a rotation) cannot represent.
    """
    pos = np.asarray(to_numpy(positions), dtype=np.float64)
    if pos.ndim == 1 and pos.shape == (3,):
        pos = pos[None, :]
    if pos.ndim != 2 or pos.shape[1] != 3 or pos.shape[0] < 1 or not np.all(np.isfinite(pos)):
        raise InputError(f"positions must have shape (S, 3) with finite values, got {pos.shape}")
    s = pos.shape[0]
    rd = _per_slice(read_dir, s, "read_dir")
    pd = _per_slice(phase_dir, s, "phase_dir")
    sd = _per_slice(slice_dirs, s, "slice_dirs")
    dv = _voxel_size(voxel_size_inplane, 2, "voxel_size_inplane")
    n = _matrix_size(matrix_inplane, 2, "matrix_inplane")
    if slice_thickness_mm is not None and not (
        np.isfinite(slice_thickness_mm) and slice_thickness_mm > 0
    ):
        raise InputError(f"slice_thickness_mm must be positive, got {slice_thickness_mm}")
    ms = np.stack([_direction_matrix(rd[i], pd[i], sd[i]) for i in range(s)])

    # 1. orientation groups (first appearance order)
    orient_groups: list[list[int]] = []
    for i in range(s):
        for g in orient_groups:
            if np.abs(ms[i] - ms[g[0]]).max() <= tol_dir:
                g.append(i)
                break
        else:
            orient_groups.append([i])

    reasons: list[str] = []
    if len(orient_groups) > 1:
        reasons.append(f"{len(orient_groups)} different slice orientations")

    groups: list[SliceGroup] = []
    n_offset_splits = 0
    spacing_notes: list[str] = []
    for og in orient_groups:
        m = ms[og[0]]
        # 2. split by in-plane offset (projection of the centre on read/phase)
        offset_groups: list[list[int]] = []
        for i in og:
            uv = m[:, :2].T @ pos[i]
            for g in offset_groups:
                if np.abs(uv - m[:, :2].T @ pos[g[0]]).max() <= tol_mm:
                    g.append(i)
                    break
            else:
                offset_groups.append([i])
        n_offset_splits += len(offset_groups) - 1

        z_all = np.sort(pos[og] @ m[:, 2])
        for g in offset_groups:
            idx = np.array(g, dtype=np.int64)
            z = pos[idx] @ m[:, 2]
            order = np.argsort(z, kind="stable")
            idx, z = idx[order], z[order]
            d = np.diff(z)
            dup = np.flatnonzero(d <= tol_mm)
            if dup.size:
                a, b = int(idx[dup[0]]), int(idx[dup[0] + 1])
                raise InputError(
                    f"slices {a} and {b} are at the same position {pos[a].tolist()} mm (LPS); "
                    "a 2D stack needs distinct slice positions"
                )
            # 3. split into the fewest runs of uniform spacing (contiguous in sorted order)
            segments = _uniform_runs(z, tol_mm)
            if len(segments) > 1:
                spacing_notes.append(
                    "non-uniform slice spacing ("
                    + ", ".join(f"{x:.4g}" for x in d)
                    + " mm)"
                )
            for a, b in segments:
                sel = idx[a:b]
                p0 = pos[sel[0]]
                if b - a >= 2:
                    step = (pos[sel[-1]] - p0) / (b - a - 1)
                else:
                    thick = slice_thickness_mm
                    if thick is None:
                        gaps = np.abs(z_all - z[a])
                        gaps = gaps[gaps > tol_mm]
                        if gaps.size == 0:
                            raise InputError(
                                f"slice {int(sel[0])} is a single slice: slice_thickness_mm is "
                                "needed for its affine"
                            )
                        thick = float(gaps.min())
                    step = m[:, 2] * float(thick)
                aff = np.eye(4)
                aff[:3, 0] = m[:, 0] * dv[0]
                aff[:3, 1] = m[:, 1] * dv[1]
                aff[:3, 2] = step
                aff[:3, 3] = p0 - m[:, :2] @ (dv * (n // 2))
                groups.append(
                    SliceGroup(indices=sel.copy(), affine_lps=aff,
                               step_mm=float(np.linalg.norm(step)))
                )
    if n_offset_splits:
        reasons.append("slices with different in-plane offsets")
    reasons.extend(spacing_notes)
    if len(groups) > 1:
        warnings.warn(
            f"2D stack of {s} slices is written as {len(groups)} separate volumes: "
            + "; ".join(reasons),
            UserWarning,
            stacklevel=2,
        )
    return groups


def _uniform_runs(z: np.ndarray, tol_mm: float) -> list[tuple[int, int]]:
    """Partition sorted positions ``z`` (n,) into the fewest contiguous uniformly spaced runs.

    Returns half-open ``(start, stop)`` index pairs in order. Dynamic programming over the
    longest uniform run starting at each index (a prefix of a uniform run is uniform).
    """
    n = z.size
    d = np.diff(z)
    end = np.empty(n, dtype=np.int64)  # end[j]: largest stop with z[j:stop] uniform
    for j in range(n):
        stop = min(j + 2, n)
        while stop < n and abs(d[stop - 1] - d[j]) <= tol_mm:
            stop += 1
        end[j] = stop
    best = np.full(n + 1, np.iinfo(np.int64).max, dtype=np.int64)
    prev = np.zeros(n + 1, dtype=np.int64)
    best[0] = 0
    for j in range(n):
        if best[j] == np.iinfo(np.int64).max:
            continue
        for stop in range(j + 1, end[j] + 1):
            if best[j] + 1 < best[stop]:
                best[stop] = best[j] + 1
                prev[stop] = j
    runs: list[tuple[int, int]] = []
    stop = n
    while stop > 0:
        runs.append((int(prev[stop]), stop))
        stop = int(prev[stop])
    return runs[::-1]


