"""PNG figures: motion traces and orthogonal-slice comparisons.

Figures are built on :class:`matplotlib.figure.Figure` with an explicit Agg canvas, so no pyplot
global state is touched and no display is needed. Every PNG is written atomically.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from ..errors import InputError
from ..geometry.grid import to_numpy
from .atomic import atomic_output

__all__ = ["PATIENT_PLANES", "comparison_figure", "motion_plot_figure", "plane_names", "save_png",
           "write_comparison_png", "write_motion_plot"]

_AXIS_COLOURS = ("tab:red", "tab:green", "tab:blue")


def save_png(fig: Figure, path: str | os.PathLike[str], dpi: int = 120, *, atomic: bool = True) -> Path:
    """Render ``fig`` as PNG to ``path``: atomically, or straight into ``path`` (a staged
    temporary file) with ``atomic=False``."""
    target = Path(os.fspath(path))
    FigureCanvasAgg(fig)
    if not atomic:
        fig.savefig(target, format="png", dpi=dpi)
        return target
    with atomic_output(target) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    return target


_save_png = save_png


def write_motion_plot(
    path: str | os.PathLike[str],
    times_s: Any,
    rotations_deg: Any,
    translations_mm: Any,
    *,
    t_ref_s: float,
    title: str | None = None,
    before: tuple[Any, Any] | None = None,
    before_label: str = "initial calibration",
    dpi: int = 120,
) -> Path:
    """Plot rotations and translations over time as a two-panel PNG (written atomically).

    See :func:`motion_plot_figure` for the parameters; ``path`` is the PNG (missing folders are
    created) and ``dpi`` its resolution.
    """
    fig = motion_plot_figure(times_s, rotations_deg, translations_mm, t_ref_s=t_ref_s, title=title, before=before,
                             before_label=before_label)
    return save_png(fig, path, dpi)


def motion_plot_figure(
    times_s: Any,
    rotations_deg: Any,
    translations_mm: Any,
    *,
    t_ref_s: float,
    title: str | None = None,
    before: tuple[Any, Any] | None = None,
    before_label: str = "initial calibration",
) -> Figure:
    """The two-panel figure of :func:`write_motion_plot`, in memory (nothing is written).

    Parameters
    ----------
    times_s : array_like, shape (T,)
        Sample times, s (float64; any clock, e.g. scanner time).
    rotations_deg : array_like, shape (T, 3)
        Rotation about x, y, z, degrees, relative to the reference pose (frame as the caller
        defines it, e.g. patient LPS).
    translations_mm : array_like, shape (T, 3)
        Translation along x, y, z, mm, relative to the reference pose.
    t_ref_s : float
        Reference time, s (same clock as ``times_s``), marked by a vertical line.
    title : str, optional
        Figure title (default "Motion relative to reference").
    before : (rotations_deg, translations_mm), optional
        The same motion under another calibration (for example the initial one, before a
        calibration refinement), each (T, 3): drawn dashed in the same colours, named
        ``before_label`` in the legend.

    Returns
    -------
    matplotlib.figure.Figure

    Raises
    ------
    InputError
        On mismatched shapes or non-finite values.
    """
    t = np.asarray(to_numpy(times_s), dtype=np.float64).reshape(-1)
    rot = np.asarray(to_numpy(rotations_deg), dtype=np.float64)
    tra = np.asarray(to_numpy(translations_mm), dtype=np.float64)
    n = t.size
    if n < 1:
        raise InputError("motion plot needs at least one sample")
    if rot.shape != (n, 3) or tra.shape != (n, 3):
        raise InputError(
            f"motion plot needs rotations and translations of shape ({n}, 3), got "
            f"{rot.shape} and {tra.shape}"
        )
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(rot)) and np.all(np.isfinite(tra))):
        raise InputError("motion plot values must be finite")
    rot_b = tra_b = None
    if before is not None:
        rot_b, tra_b = (np.asarray(to_numpy(v), dtype=np.float64) for v in before)
        if rot_b.shape != (n, 3) or tra_b.shape != (n, 3):
            raise InputError(f"motion plot's 'before' needs two arrays of shape ({n}, 3), got "
                             f"{rot_b.shape} and {tra_b.shape}")
        if not (np.all(np.isfinite(rot_b)) and np.all(np.isfinite(tra_b))):
            raise InputError("motion plot values must be finite")
    t_ref = float(t_ref_s)
    if not np.isfinite(t_ref):
        raise InputError(f"t_ref_s must be finite, got {t_ref_s}")

    fig = Figure(figsize=(8.0, 5.5), layout="constrained")
    ax_r, ax_t = fig.subplots(2, 1, sharex=True)
    marker = "o" if n < 50 else None
    for panel, values, values_b, unit, what in (
        (ax_r, rot, rot_b, "deg", "rotation"),
        (ax_t, tra, tra_b, "mm", "translation"),
    ):
        for c, (axis_name, colour) in enumerate(zip("xyz", _AXIS_COLOURS)):
            label = f"{what} {'about' if what == 'rotation' else 'along'} {axis_name}"
            panel.plot(t, values[:, c], color=colour, marker=marker, markersize=3, label=label)
            if values_b is not None:
                panel.plot(t, values_b[:, c], color=colour, linestyle="--", linewidth=0.9)
        if values_b is not None:  # one neutral legend entry for the three dashed lines
            panel.plot([], [], color="0.4", linestyle="--", linewidth=0.9, label=f"{before_label} (dashed)")
        panel.axvline(t_ref, color="k", linestyle="--", linewidth=1.0, label="reference time")
        panel.axhline(0.0, color="0.7", linewidth=0.6)
        panel.set_ylabel(f"{what.capitalize()} ({unit})")
        panel.grid(True, alpha=0.3)
        panel.legend(loc="best", fontsize="small")
    ax_t.set_xlabel("Time (s)")
    fig.suptitle(title if title is not None else "Motion relative to reference")
    return fig


def _as_volume(name: str, v: Any) -> np.ndarray:
    arr = to_numpy(v)
    if arr.ndim == 2:
        arr = arr[:, :, None]
    if arr.ndim != 3 or arr.size == 0:
        raise InputError(f"volume {name!r} must be 3D (N0, N1, N2), got shape {arr.shape}")
    arr = np.abs(arr).astype(np.float64) if np.iscomplexobj(arr) else arr.astype(np.float64)
    return np.nan_to_num(arr, nan=0.0, posinf=0.0, neginf=0.0)


#: Plane names by the patient (LPS) axis of their normal: x (left-right), y (posterior-anterior),
#: z (inferior-superior).
PATIENT_PLANES = ("sagittal", "coronal", "axial")


def plane_names(affine_lps: Any = None) -> tuple[str, str, str]:
    """Names of the planes normal to array axes 0, 1 and 2 of a volume, by patient anatomy.

    Parameters
    ----------
    affine_lps : array_like (4, 4) or (3, 3), optional
        Voxel -> patient LPS affine of the volume (its first three columns are the read, phase
        and slice directions times the voxel sizes). Without it the axes are taken as close to
        x, y, z: ``("sagittal", "coronal", "axial")``.

    Returns
    -------
    tuple of 3 str
        For each array axis, the plane spanned by the two other axes is named by the patient
        axis its normal lies closest to: x ``sagittal``, y ``coronal``, z ``axial``. An oblique
        plane gets the name of the nearest one.

    Examples
    --------
    A sagittal slab (read along z, phase along y, slices along x):

    >>> plane_names([[0, 0, 1, 0], [0, 1, 0, 0], [1, 0, 0, 0], [0, 0, 0, 1]])
    ('axial', 'coronal', 'sagittal')
    """
    if affine_lps is None:
        return PATIENT_PLANES
    cols = np.asarray(to_numpy(affine_lps), dtype=np.float64)[:3, :3]
    if cols.shape != (3, 3) or not np.all(np.isfinite(cols)):
        raise InputError(f"affine_lps must be a finite 4x4 (or 3x3) matrix, got shape {np.shape(affine_lps)}")
    names = []
    for axis in range(3):
        u, v = (cols[:, a] for a in range(3) if a != axis)
        normal = np.cross(u, v)
        if not np.linalg.norm(normal) > 0:
            raise InputError(f"affine_lps is singular: {cols.tolist()}")
        names.append(PATIENT_PLANES[int(np.argmax(np.abs(normal)))])
    return names[0], names[1], names[2]


def write_comparison_png(
    path: str | os.PathLike[str],
    volumes: Mapping[str, Any],
    *,
    metrics: Mapping[str, str] | None = None,
    reference: str | None = None,
    voxel_size_mm: Sequence[float] | None = None,
    affine_lps: Any = None,
    title: str | None = None,
    dpi: int = 110,
) -> Path:
    """Orthogonal central slices of several volumes, one row per volume, as a PNG.

    See :func:`comparison_figure` for the parameters; ``path`` is the PNG (missing folders are
    created, written atomically) and ``dpi`` its resolution.

    Returns
    -------
    pathlib.Path
        The PNG path.
    """
    fig = comparison_figure(volumes, metrics=metrics, reference=reference, voxel_size_mm=voxel_size_mm,
                            affine_lps=affine_lps, title=title)
    return _save_png(fig, path, dpi)


def comparison_figure(
    volumes: Mapping[str, Any],
    *,
    metrics: Mapping[str, str] | None = None,
    reference: str | None = None,
    voxel_size_mm: Sequence[float] | None = None,
    affine_lps: Any = None,
    title: str | None = None,
) -> Figure:
    """The figure of :func:`write_comparison_png`, in memory (nothing is written).

    Parameters
    ----------
    volumes : mapping of str to array_like, each shape (N0, N1, N2)
        Row label -> volume with axes (read, phase, slice) (e.g. "truth", "motion-free",
        "uncorrected", "corrected"), in row order, all on the same grid. Complex volumes are
        shown as magnitude; non-finite values as 0. A 2D volume (N0, N1) or (N0, N1, 1) shows
        its single slice.
    metrics : mapping of str to str, optional
        Row label -> text shown under that row (e.g. "NRMSE 0.041, SSIM 0.97").
    reference : str, optional
        Row whose 99.5th magnitude percentile sets the common grey scale ``[0, p99.5]`` for all
        panels. Default: "truth" if present, else the first volume.
    voxel_size_mm : sequence of 3 float, optional
        Voxel size (read, phase, slice), mm, for the panels' aspect ratio. Default: from
        ``affine_lps`` when given, else isotropic.
    affine_lps : array_like (4, 4), optional
        Voxel -> patient LPS affine of the volumes: each column is named by the patient plane
        it shows (:func:`plane_names`). Without it the names assume read, phase, slice close
        to x, y, z.
    title : str, optional
        Figure title.

    Returns
    -------
    matplotlib.figure.Figure

    Notes
    -----
    Columns are the planes through the centre index ``N // 2`` (the FOV centre) normal to
    array axis 0 (``v[N0//2, :, :]``), 1 (``v[:, N1//2, :]``) and 2 (``v[:, :, N2//2]``),
    titled by their patient plane (sagittal, coronal or axial) and the index fixed. Each panel
    shows its first remaining axis horizontally and the second vertically, origin lower left.
    """
    if not volumes:
        raise InputError("comparison figure needs at least one volume")
    vols = {str(k): _as_volume(str(k), v) for k, v in volumes.items()}
    metrics = dict(metrics or {})
    unknown = sorted(set(metrics) - set(vols))
    if unknown:
        raise InputError(f"metrics given for unknown volumes {unknown}; volumes: {list(vols)}")
    if reference is None:
        reference = "truth" if "truth" in vols else next(iter(vols))
    if reference not in vols:
        raise InputError(f"reference volume {reference!r} is not one of {list(vols)}")
    names = plane_names(affine_lps)
    if voxel_size_mm is None and affine_lps is not None:
        voxel_size_mm = np.linalg.norm(np.asarray(to_numpy(affine_lps), dtype=np.float64)[:3, :3], axis=0)
    dv = np.ones(3) if voxel_size_mm is None else np.asarray(voxel_size_mm, dtype=np.float64)
    if dv.shape != (3,) or np.any(~np.isfinite(dv)) or np.any(dv <= 0):
        raise InputError(f"voxel_size_mm must be 3 positive sizes, got {voxel_size_mm}")

    ref = vols[reference]
    vmax = float(np.percentile(ref, 99.5))
    if not vmax > 0:
        vmax = float(ref.max()) if ref.max() > 0 else 1.0

    all_2d = all(v.shape[2] == 1 for v in vols.values())
    planes = ((names[2], 2),) if all_2d else tuple((names[a], a) for a in range(3))
    ncols, nrows = len(planes), len(vols)
    fig = Figure(figsize=(3.2 * ncols + 0.6, 3.2 * nrows + 0.4), layout="constrained")
    axes = np.asarray(fig.subplots(nrows, ncols, squeeze=False))
    for r, (name, vol) in enumerate(vols.items()):
        is_2d = vol.shape[2] == 1
        for c, (plane, axis) in enumerate(planes):
            ax = axes[r, c]
            ax.set_xticks([])
            ax.set_yticks([])
            if is_2d and axis != 2:
                for spine in ax.spines.values():
                    spine.set_visible(False)
                ax.set_title(f"{plane}: n/a (2D)", fontsize="small")
            else:
                centre = vol.shape[axis] // 2
                img = np.take(vol, centre, axis=axis)
                h_ax, v_ax = [a for a in range(3) if a != axis]
                ax.imshow(
                    img.T,
                    cmap="gray",
                    vmin=0.0,
                    vmax=vmax,
                    origin="lower",
                    interpolation="nearest",
                    aspect=float(dv[v_ax] / dv[h_ax]),
                )
                idx_name = "ijk"[axis]
                ax.set_title(f"{plane} ({idx_name}={centre})", fontsize="small")
            if c == 0:
                ax.set_ylabel(name, fontsize="large", fontweight="bold")
        if name in metrics:
            axes[r, ncols // 2].set_xlabel(str(metrics[name]), fontsize="medium")
    if title is not None:
        fig.suptitle(title)
    return fig
