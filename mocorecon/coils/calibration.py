"""Coil-map estimation from k-space samples: the calibration region and the method.

:func:`estimate_coil_maps` takes samples and their nominal positions (scanner-fixed logical
frame, rad/voxel of the solve grid) and returns unit-norm maps with their support:

- ``espirit`` (the default wherever it applies): the samples that sit on the Cartesian grid
  are gathered into the central calibration region; the largest centred box in it that is
  fully sampled (ACS lines flagged as calibration or calibration-and-imaging, the centre of
  fully sampled data, or lines gathered across repetitions) feeds
  :func:`~mocorecon.coils.espirit.espirit_maps`.
- ``walsh``: Walsh's method on a Hann-windowed low-resolution image of the k-space centre
  (any trajectory), computed on a coarse grid and interpolated.
- ``auto``: ``espirit`` when a fully sampled box of at least ``kernel + 2`` samples per axis
  exists, otherwise ``walsh``.
- Non-Cartesian samples (radial, spiral): ``auto`` is Walsh on a density-compensated
  (Pipe-Menon) low-resolution image; ``espirit`` calibrates on the gridded centre
  (:func:`gridded_calibration`), which is less accurate (see :func:`estimate_coil_maps`).

Scale-safe: every float32 step works on data divided by their largest magnitude.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from ..operators.nufft import NUFFT
from ..options import COIL_MAP_METHODS
from .espirit import consistent_windows, espirit_maps
from .resample import box_average, dilate, normalize_maps, upsample_centered
from .walsh import object_mask, walsh_maps

__all__ = ["CoilMapEstimate", "COIL_MAP_METHODS", "estimate_coil_maps", "calibration_region",
           "fully_sampled_box", "gridded_calibration", "lowres_coil_images", "pipe_menon_dcf", "region_features"]



@dataclass
class CoilMapEstimate:
    """Maps estimated from data.

    Attributes
    ----------
    maps : Tensor (C, *N), complex
        ``sum_c |C_c|^2 = 1`` on ``mask``, zero elsewhere; scanner-fixed logical frame.
    mask : Tensor of bool (*N)
        Object support during calibration (ESPIRiT eigenvalue above the crop, or the
        thresholded low-resolution image).
    method : str
        ``espirit`` or ``walsh``.
    info : dict
        Calibration region, kernels, samples used and notes (for the sidecar).
    """

    maps: Tensor
    mask: Tensor
    method: str
    info: dict[str, Any] = field(default_factory=dict)


def _region_sizes(im_size: tuple[int, ...], lines: tuple[int, ...], calibration_size: int) -> tuple[int, ...]:
    """Calibration region per axis on the solve grid: ``calibration_size`` samples (as BART's
    ``ecalib -r``; along an oversampled readout this covers a smaller k-extent, which costs no
    accuracy for smooth maps and halves the calibration matrix)."""
    return tuple(max(1, min(n, calibration_size)) for n in im_size)


def _region_positions(omega: Tensor, im_size: tuple[int, ...], size: tuple[int, ...]) -> tuple[Tensor, Tensor]:
    """The samples (nd, K; rad/voxel of ``im_size``) on the Cartesian grid and inside the central
    region ``size``: a mask (K,) and, for those, the region's linear index (C order, DC at
    ``size // 2``)."""
    n = torch.tensor(im_size, dtype=omega.dtype, device=omega.device)[:, None]
    m = omega * n / (2 * math.pi)
    mr = torch.round(m)
    half = torch.tensor([s // 2 for s in size], device=omega.device)[:, None]
    idx = mr.long() + half
    sz = torch.tensor(size, device=omega.device)[:, None]
    inside = ((m - mr).abs() < 1e-3).all(0) & ((idx >= 0) & (idx < sz)).all(0)
    lin = torch.zeros(int(inside.sum()), dtype=torch.long, device=omega.device)
    for d in range(len(im_size)):
        lin = lin * size[d] + idx[d, inside]
    return inside, lin


def calibration_region(y: Tensor, omega: Tensor, im_size: tuple[int, ...], size: tuple[int, ...]
                       ) -> tuple[Tensor, Tensor] | None:
    """Gather on-grid samples into the central Cartesian region.

    Parameters
    ----------
    y : Tensor (C, K)
    omega : Tensor (nd, K), rad/voxel of the grid ``im_size``
    size : tuple of int
        Region size per axis.

    Returns
    -------
    region : Tensor (C, *size)
        Mean of the samples at each position (repeats averaged), DC at ``size // 2``.
    counts : Tensor (*size)
        Samples per position; None is returned when no sample is on the grid.
    """
    inside, lin = _region_positions(omega, im_size, size)
    if not bool(inside.any()):
        return None
    total = math.prod(size)
    counts = torch.zeros(total, dtype=torch.float64, device=y.device).index_add_(
        0, lin, torch.ones(lin.numel(), dtype=torch.float64, device=y.device))
    acc = torch.zeros(y.shape[0], total, dtype=torch.complex128, device=y.device)
    acc.index_add_(1, lin, y[:, inside].to(torch.complex128))
    region = acc / counts.clamp_min(1)
    return region.reshape(y.shape[0], *size), counts.reshape(size)


def region_features(features: Tensor, omega: Tensor, im_size: tuple[int, ...], size: tuple[int, ...],
                    tolerance: float) -> Tensor:
    """Pose features of the samples gathered by :func:`calibration_region`, per position.

    Parameters
    ----------
    features : Tensor (K, F)
        Pose features (mm) of every sample's readout.
    omega, im_size, size
        As for :func:`calibration_region`.
    tolerance : float
        Positions whose samples' features spread farther than this (mm) from their mean get NaN.

    Returns
    -------
    Tensor (*size, F), float64
        Mean features per position (NaN where none was sampled, or too spread).
    """
    inside, lin = _region_positions(omega, im_size, size)
    total = math.prod(size)
    f = features[inside].to(torch.float64)
    F = f.shape[1]
    counts = torch.zeros(total, dtype=torch.float64, device=f.device).index_add_(0, lin, torch.ones_like(f[:, 0]))
    mean = torch.zeros(total, F, dtype=torch.float64, device=f.device).index_add_(0, lin, f)
    mean = mean / counts.clamp_min(1)[:, None]
    dev = torch.linalg.vector_norm(f - mean[lin], dim=1)
    spread = torch.zeros(total, dtype=torch.float64, device=f.device).scatter_reduce_(0, lin, dev, "amax")
    mean[(counts == 0) | (spread > tolerance)] = math.nan
    return mean.reshape(*size, F)


def fully_sampled_box(counts: Tensor, minimum: int = 1) -> tuple[int, ...] | None:
    """Largest centred box (sizes per axis, index range ``[c - s//2, c - s//2 + s)`` with
    ``c = n // 2``) in which every position was sampled. Ties prefer balanced boxes.
    Returns None when no box of at least ``minimum`` per axis exists."""
    full = (counts.cpu().numpy() > 0).astype(np.int64)
    shape = full.shape
    nd = len(shape)
    sat = full.copy()  # summed-area table with a zero border
    for ax in range(nd):
        sat = np.cumsum(sat, axis=ax)
    sat = np.pad(sat, [(1, 0)] * nd)
    # every candidate box at once: sizes s_d in [minimum, n_d], lo = n//2 - s//2, hi = lo + s
    grids = np.meshgrid(*[np.arange(min(minimum, n), n + 1) for n in shape], indexing="ij")
    s = np.stack([g.reshape(-1) for g in grids])  # (nd, B)
    lo = np.array([n // 2 for n in shape])[:, None] - s // 2
    hi = lo + s
    ok = (lo >= 0).all(0) & (hi <= np.array(shape)[:, None]).all(0) & (s >= minimum).all(0)
    s, lo, hi = s[:, ok], lo[:, ok], hi[:, ok]
    total = np.zeros(s.shape[1], dtype=np.int64)
    for corner in range(1 << nd):
        idx = tuple(np.where((corner >> d) & 1, hi[d], lo[d]) for d in range(nd))
        total += (-1) ** (nd - bin(corner).count("1")) * sat[idx]
    vol = s.prod(0)
    full_ok = total == vol
    if not full_ok.any():
        return None
    key = np.where(full_ok, vol * (max(shape) + 1) + s.min(0), -1)
    return tuple(int(v) for v in s[:, int(key.argmax())])


def _calibration_window(omega: Tensor, lines: tuple[int, ...], size: int) -> Tensor:
    """Hann window over the central ``size`` k-space lines -> weights (K,). ``lines[d]`` is
    the number of recon lines spanning ``[-pi, pi)`` along axis ``d``."""
    w = torch.ones(omega.shape[1], dtype=omega.dtype, device=omega.device)
    for d, n in enumerate(lines):
        half = math.pi * min(size, n) / n  # rad/voxel
        r = (omega[d].abs() / half).clamp(max=1.0)
        w = w * torch.cos(0.5 * math.pi * r) ** 2
    return w


def lowres_coil_images(y: Tensor, omega: Tensor, im_size: tuple[int, ...], *, lines: tuple[int, ...],
                       calibration_size: int, backend: str, dtype: torch.dtype) -> tuple[Tensor, tuple[int, ...]]:
    """Hann-windowed low-resolution coil images on a coarse grid over the same FOV (twice the
    Nyquist rate of the window). Returns the images (C, *coarse), scaled to a peak of 1, and
    the coarse grid."""
    w = _calibration_window(omega, lines, calibration_size)
    keep = w > 1e-6
    coarse = tuple(min(g, 2 * math.ceil(g * min(calibration_size, n) / n)) for g, n in zip(im_size, lines))
    scale = torch.tensor([g / c for g, c in zip(im_size, coarse)], dtype=omega.dtype, device=omega.device)
    yk = y[:, keep]
    peak = yk.abs().max() if yk.numel() else torch.tensor(0.0)
    yk = yk / torch.where(peak > 0, peak, torch.ones_like(peak))
    om = omega[:, keep] * scale[:, None]
    if _on_grid_fraction(omega, im_size) < 0.9:  # non-Cartesian: compensate the sampling density
        w = w.clone()
        w[keep] = w[keep] * pipe_menon_dcf(om, coarse)
    nufft = NUFFT(coarse, om, backend=backend, dtype=dtype)
    low = nufft.adjoint(yk * w[keep].to(dtype))
    lp = low.abs().max()
    return low / torch.where(lp > 0, lp, torch.ones_like(lp)), coarse


def _walsh(y: Tensor, omega: Tensor, im_size: tuple[int, ...], lines: tuple[int, ...], calibration_size: int,
           backend: str, dtype: torch.dtype) -> CoilMapEstimate:
    low, coarse = lowres_coil_images(y, omega, im_size, lines=lines, calibration_size=calibration_size,
                                     backend=backend, dtype=dtype)
    factor = max(g / c for g, c in zip(im_size, coarse))
    mask_c = object_mask(low, dilate_voxels=0)
    maps_c = walsh_maps(low, mask=torch.ones(coarse, dtype=torch.bool, device=low.device))
    sos = upsample_centered(mask_c[None].float(), im_size)[0]
    mask = dilate(sos > 0.25, int(math.ceil(factor)))
    maps = upsample_centered(maps_c, im_size)
    return CoilMapEstimate(normalize_maps(maps, mask), mask, "walsh",
                           {"coarse_grid": list(coarse), "calibration_size": calibration_size})


def _on_grid_fraction(omega: Tensor, im_size: tuple[int, ...]) -> float:
    n = torch.tensor(im_size, dtype=omega.dtype, device=omega.device)[:, None]
    m = omega * n / (2 * math.pi)
    return float(((m - torch.round(m)).abs() < 1e-3).all(0).double().mean()) if omega.numel() else 1.0


def pipe_menon_dcf(omega: Tensor, grid: tuple[int, ...], *, iterations: int = 10, **_: Any) -> Tensor:
    """Density compensation of non-Cartesian samples (Pipe & Menon 1999), (K,) real.

    Pipe-Menon's fixed point ``w <- w / (w * K)``, with the convolution ``* K`` done on a
    twice-oversampled Cartesian grid: each sample's weight goes to its nearest cell, a
    three-cell box smooths it (a kernel about 1.5 cells of ``grid`` wide), and every sample
    reads the density back at its cell. ``omega`` (nd, K) in rad/voxel of ``grid``. Any
    overall scale (the consumers do not care). For 3D radial data this gives the familiar
    ``|k|^2`` ramp."""
    nd = omega.shape[0]
    G = tuple(3 * n for n in grid)
    Gt = torch.tensor(G, device=omega.device)[:, None]
    cell = torch.floor((omega / (2 * math.pi) + 0.5) * Gt).long().clamp(min=0)
    cell = torch.minimum(cell, Gt - 1)
    lin = torch.zeros(omega.shape[1], dtype=torch.long, device=omega.device)
    for d in range(nd):
        lin = lin * G[d] + cell[d]
    w = torch.ones(omega.shape[1], dtype=torch.float64, device=omega.device)
    for _ in range(iterations):
        g = torch.zeros(math.prod(G), dtype=torch.float64, device=omega.device).index_add_(0, lin, w)
        g = box_average(g.reshape(1, *G).float(), 3)[0].reshape(-1).to(torch.float64)
        w = w / g[lin].clamp_min(1e-12)
        w = w / w.max()
    return w.to(omega.dtype)


def gridded_calibration(y: Tensor, omega: Tensor, im_size: tuple[int, ...], size: tuple[int, ...], *,
                        backend: str = "auto", dtype: torch.dtype = torch.complex64, minimum: int = 8) -> Tensor:
    """Cartesian calibration k-space (C, *box) from non-Cartesian samples of its region.

    The samples inside the central ``size`` box of the grid's k-space are
    density-compensated (:func:`pipe_menon_dcf`), taken to a coarse image over the same FOV
    (``size`` voxels) with the adjoint NUFFT, and Fourier transformed back: gridding onto the
    region's Cartesian points. Only the largest centred box whose every point has a sample
    within its cell is returned (radial and spiral data cover a ball or a disc, not the
    corners of the box), which ESPIRiT then calibrates from."""
    n = torch.tensor(im_size, dtype=omega.dtype, device=omega.device)[:, None]
    sz = torch.tensor(size, dtype=omega.dtype, device=omega.device)[:, None]
    half = math.pi * sz / n
    inside = (omega.abs() < half).all(0)
    om = omega[:, inside] * n / sz  # rad/voxel of the coarse grid
    yk = y[:, inside]
    peak = yk.abs().max() if yk.numel() else torch.tensor(1.0)
    yk = yk / torch.where(peak > 0, peak, torch.ones_like(peak))
    # which Cartesian points of the region have a sample nearby (nearest-point histogram)
    cell = torch.round(om / (2 * math.pi) * sz + sz // 2).long()
    ok = ((cell >= 0) & (cell < sz.long())).all(0)
    lin = torch.zeros(int(ok.sum()), dtype=torch.long, device=omega.device)
    for d in range(len(size)):
        lin = lin * size[d] + cell[d, ok]
    counts = torch.zeros(math.prod(size), dtype=torch.float64, device=omega.device).index_add_(
        0, lin, torch.ones(lin.numel(), dtype=torch.float64, device=omega.device)).reshape(size)
    box = fully_sampled_box(counts, minimum=min(minimum, *size))
    if box is None:
        raise ValueError("gridded calibration: the samples cover no centred region of the calibration box")
    w = pipe_menon_dcf(om, size)
    low = NUFFT(size, om, backend=backend, dtype=dtype).adjoint(yk * w.to(dtype))
    dims = tuple(range(1, len(size) + 1))
    ks = torch.fft.fftshift(torch.fft.fftn(torch.fft.ifftshift(low, dim=dims), dim=dims), dim=dims)
    lo = [s_ // 2 - b // 2 for s_, b in zip(size, box)]
    return ks[(slice(None), *[slice(a, a + b) for a, b in zip(lo, box)])]


def _energy_outside(calib: Tensor, im_size: tuple[int, ...], mask: Tensor) -> float:
    """Fraction of the calibration region's low-resolution root-sum-of-squares energy that
    falls outside ``mask`` (Hann-windowed, zero-filled to ``im_size``)."""
    C, *cal = calib.shape
    win = torch.ones(cal, dtype=torch.float64, device=calib.device)
    for ax, n in enumerate(cal):
        h = torch.hann_window(n + 2, periodic=False, dtype=torch.float64, device=calib.device)[1:-1]
        shape = [1] * len(cal)
        shape[ax] = n
        win = win * h.reshape(shape)
    # complex64 (the data divided by their peak first): a fraction needs no more, and the grid is
    # the whole solve grid (at 128^3 with 8 coils, complex128 took 2 s)
    big = torch.zeros(C, *im_size, dtype=torch.complex64, device=calib.device)
    lo = [g // 2 - n // 2 for g, n in zip(im_size, cal)]
    peak = calib.abs().max().clamp_min(1e-300)
    region = (slice(None), *[slice(a, a + n) for a, n in zip(lo, cal)])
    big[region] = (calib.to(torch.complex128) / peak * win).to(big.dtype)
    dims = tuple(range(1, len(cal) + 1))
    img = torch.fft.fftshift(torch.fft.ifftn(torch.fft.ifftshift(big, dim=dims), dim=dims), dim=dims)
    energy = (img.abs() ** 2).sum(0).to(torch.float64)
    total = float(energy.sum())
    return float(energy[~mask].sum()) / total if total > 0 else 1.0


def estimate_coil_maps(y: Tensor, omega: Tensor, im_size: tuple[int, ...], *, method: str = "auto",
                       calibration_size: int = 24, lines: tuple[int, ...] | None = None, backend: str = "auto",
                       dtype: torch.dtype = torch.complex64, kernel: int = 6, threshold: float = 1e-3,
                       crop: float = 0.8, fallback: tuple[Tensor, Tensor] | None = None,
                       max_chunk_voxels: int = 1 << 17, pose_features: Tensor | None = None,
                       pose_tolerance_mm: float = 0.5) -> CoilMapEstimate:
    """Coil maps from samples, in the frame of their nominal positions.

    Parameters
    ----------
    y : Tensor (C, K)
        Samples (any scale).
    omega : Tensor (nd, K)
        Nominal positions, rad/voxel of the grid ``im_size`` (scanner-fixed logical frame).
    im_size : tuple of int
        Solve grid.
    method : {"auto", "espirit", "walsh"}
    calibration_size : int
        Calibration width in recon lines (the k-extent; more samples along an oversampled
        readout).
    lines : tuple of int, optional
        Recon lines per axis (default ``im_size``).
    kernel, threshold, crop
        ESPIRiT parameters (BART ``ecalib`` defaults).
    fallback : (Tensor (C, K2), Tensor (nd, K2)), optional
        More samples (for example the other repetitions of an interleaved acquisition), used
        for ESPIRiT only when they enlarge the fully sampled box.
    max_chunk_voxels : int
        Voxels whose ESPIRiT matrices are held at once (bounds memory).
    pose_features : Tensor (K, F), optional
        Pose features (mm, :func:`mocorecon.motion.states.pose_features`) of the readout of
        every sample of ``y``: ESPIRiT then uses only the calibration windows whose samples lie
        within ``pose_tolerance_mm`` of one pose (:func:`~mocorecon.coils.espirit.consistent_windows`):
        calibration data acquired across sudden moves, every window inside one hold. Needs
        windows enough for the calibration matrix (at least its columns), else ValueError
        (``espirit``) or Walsh (``auto``).

    Returns
    -------
    CoilMapEstimate
    """
    if method not in COIL_MAP_METHODS:
        raise ValueError(f"coil_maps_method {method!r}: choose one of {', '.join(COIL_MAP_METHODS)}")
    lines = tuple(lines or im_size)
    if method == "walsh":
        return _walsh(y, omega, im_size, lines, calibration_size, backend, dtype)
    size = _region_sizes(im_size, lines, calibration_size)
    minimum = kernel + 2
    if _on_grid_fraction(omega, im_size) < 0.9:
        # Non-Cartesian: ``auto`` uses Walsh on the density-compensated low-resolution image.
        # ESPIRiT on the gridded centre is available (``espirit``) but needs gridding accurate
        # enough for ESPIRiT's k-space consistency: measured on a 24^3 golden-angle kooshball,
        # its maps agree with the true ones to 0.878 (Walsh: 0.992).
        if method == "auto":
            est = _walsh(y, omega, im_size, lines, calibration_size, backend, dtype)
            est.info["note"] = "non-Cartesian samples: Walsh maps from a density-compensated low-resolution image"
            return est
        calib = gridded_calibration(y, omega, im_size, size, backend=backend, dtype=dtype, minimum=minimum)
        size = tuple(calib.shape[1:])
        k_eff = max(3, min(kernel, min(size) - 2))
        res = espirit_maps(calib, im_size, kernel=k_eff, threshold=threshold, crop=crop, dtype=dtype)
        mask = res.eigenvalue > crop
        missed = _energy_outside(calib, im_size, mask)
        if missed > 0.05:
            raise ValueError(f"coil_maps_method espirit: the eigenvalue crop leaves {100 * missed:.0f}% of the gridded "
                             "centre's energy outside the maps (gridding not consistent enough for ESPIRiT)")
        return CoilMapEstimate(normalize_maps(res.uncropped, mask), mask, "espirit",
                               {"calibration_region": list(size), "kernels": res.n_kernels, "kernel": k_eff,
                                "threshold": threshold, "crop": crop, "calibration_source": "gridded"})
    best = None
    for source, (ys, om) in (("data", (y, omega)), ("gathered", fallback)) if fallback is not None \
            else (("data", (y, omega)),):
        if source == "gathered":
            ys, om = torch.cat([y, ys], dim=1), torch.cat([omega, om], dim=1)
        got = calibration_region(ys, om, im_size, size)
        if got is None:
            continue
        region, counts = got
        box = fully_sampled_box(counts, minimum=min(minimum, *size))
        if box is None or min(box) < min(minimum, *size):
            continue
        if best is None or math.prod(box) > math.prod(best[1]):
            best = (region, box, source)
    if best is None:
        if method == "espirit":
            raise ValueError("coil_maps_method espirit: no fully sampled Cartesian calibration region of at "
                             f"least {minimum} samples per axis")
        est = _walsh(y, omega, im_size, lines, calibration_size, backend, dtype)
        est.info["note"] = "no fully sampled Cartesian calibration region: Walsh maps"
        return est
    region, box, source = best
    lo = [s // 2 - b // 2 for s, b in zip(region.shape[1:], box)]
    crop_box = tuple(slice(a, a + b) for a, b in zip(lo, box))
    calib = region[(slice(None), *crop_box)]
    # A small region gets a smaller kernel (at least 3): ESPIRiT needs more windows than
    # kernel entries for a well-determined signal subspace.
    k_eff = max(3, min(kernel, min(box) - 2))
    n_windows = math.prod(b - k_eff + 1 for b in box)
    n_coils = y.shape[0]
    windows = None
    if pose_features is not None and source == "data":
        feats = region_features(pose_features, omega, im_size, size, pose_tolerance_mm)[crop_box]
        windows = consistent_windows(feats.to(torch.float32), k_eff, pose_tolerance_mm)
        n_windows = int(windows.sum())
    if n_windows < n_coils * k_eff ** len(box):
        if method == "espirit":
            raise ValueError(f"coil_maps_method espirit: calibration region {list(box)} too small for "
                             f"{n_coils} coils")
        est = _walsh(y, omega, im_size, lines, calibration_size, backend, dtype)
        est.info["note"] = f"calibration region {list(box)} too small for ESPIRiT: Walsh maps"
        return est
    res = espirit_maps(calib, im_size, kernel=k_eff, threshold=threshold, crop=crop, dtype=dtype,
                       max_chunk_voxels=max_chunk_voxels, windows=windows)
    mask = res.eigenvalue > crop
    missed = _energy_outside(calib, im_size, mask)
    if missed > 0.05:  # the crop cuts into the object: inconsistent calibration data
        if method == "espirit":
            raise ValueError(f"coil_maps_method espirit: the eigenvalue crop leaves {100 * missed:.0f}% of the "
                             "calibration image's energy outside the maps (inconsistent calibration data?)")
        est = _walsh(y, omega, im_size, lines, calibration_size, backend, dtype)
        est.info["note"] = f"ESPIRiT's crop left {100 * missed:.0f}% of the signal outside its maps: Walsh maps"
        return est
    info = {"calibration_region": list(box), "kernels": res.n_kernels, "kernel": k_eff,
            "threshold": threshold, "crop": crop, "calibration_source": source}
    if windows is not None:
        info["calibration_windows"] = f"{n_windows} of {windows.numel()} (each within one pose)"
    return CoilMapEstimate(normalize_maps(res.uncropped, mask), mask, "espirit", info)


def calibration_pose(omega: Tensor, readout: Tensor, motion: Tensor, im_size: tuple[int, ...], *,
                     lines: tuple[int, ...], calibration_size: int, tolerance_mm: float = 2.0,
                     radius_mm: float = 60.0) -> tuple[Tensor, Tensor]:
    """The pose to calibrate coil maps at, and the samples acquired near it.

    Under motion, calibration data from readouts at different poses are blurred. This picks
    the pose the calibration-region readouts share most (their medoid readout:
    :func:`mocorecon.motion.states.dominant_state`) and keeps the samples of the readouts
    within ``tolerance_mm`` of it.

    Parameters
    ----------
    omega : Tensor (nd, K)
        Nominal positions, rad/voxel of ``im_size``.
    readout : Tensor of int (K,)
        Readout of every sample (indexes ``motion``).
    motion : Tensor (R, nd+1, nd+1)
        Logical-frame motion of every readout.

    Returns
    -------
    keep : Tensor of bool (K,)
        Samples of the readouts near the calibration pose.
    pose : Tensor (nd+1, nd+1)
        The calibration pose.
    """
    from ..motion.states import dominant_state, pose_features

    half = torch.tensor([math.pi * min(calibration_size, m) / m for m in lines], dtype=omega.dtype,
                        device=omega.device)[:, None]
    in_region = (omega.abs() <= half).all(0)
    if not bool(in_region.any()):
        in_region = torch.ones_like(in_region)
    region_readouts = torch.unique(readout[in_region])
    _, pose = dominant_state(motion[region_readouts], radius_mm=radius_mm)
    f = pose_features(motion.to(torch.float64), radius_mm)
    g = pose_features(pose[None].to(torch.float64), radius_mm)
    near = torch.linalg.vector_norm(f - g, dim=1) <= tolerance_mm
    return near[readout], pose
