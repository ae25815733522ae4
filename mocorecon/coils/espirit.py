"""ESPIRiT coil sensitivities (Uecker et al., MRM 71:990, 2014), batched torch, any device.

Steps, for a fully sampled Cartesian calibration region ``y`` (C, *cal) of k-space:

1. The calibration matrix ``A`` has one row per position of a ``kernel^d`` window inside the
   region and ``C kernel^d`` columns (all coils' samples in the window).
2. Its right singular vectors with ``s_i^2 / s_0^2 > threshold`` span the signal subspace
   (BART's ``ecalib -t``, which compares ``s_i / s_0`` with ``sqrt(threshold)``). They come from
   the eigen-decomposition of the Gram matrix ``A^H A`` in float64.
3. Averaging the projection onto that subspace over every window containing a k-space point
   is a k-space convolution ``y_c = sum_d h_cd * y_d``; in the image domain it is a C x C
   Hermitian matrix per voxel, ``H(n) = sum_D h[D] exp(+i 2 pi D.(n - N//2) / N)`` (the section-3
   sign convention, with ``|D| < kernel`` per axis). Its coefficients ``h`` are computed
   exactly on a small ``(2 kernel - 1)^d`` grid and then evaluated on the image grid as a
   separable trigonometric sum, in chunks, so memory stays ``O(C^2 * slab)``.
4. The maps are the eigenvectors of ``H(n)`` with eigenvalue near 1 (power iteration,
   batched over voxels); voxels whose top eigenvalue is below ``crop`` are outside the
   object (BART's ``-c``).
5. Phase: each map is rotated so that the first principal component of the calibration data
   (a virtual body coil, as BART's default ``rotphase``) has zero phase, which makes complex
   output smooth.

Defaults are BART's ``ecalib``: kernel 6, threshold 0.001, crop 0.8, one map.

Numerics are scale-safe: the calibration data are divided by their largest magnitude before
any float32 step, and the Gram matrix is formed and decomposed in float64.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["EspiritResult", "espirit_maps", "calibration_matrix", "consistent_windows", "signal_subspace"]


@dataclass
class EspiritResult:
    """Maps and diagnostics of :func:`espirit_maps`.

    Attributes
    ----------
    maps : Tensor (C, *N), complex
        Sensitivities with ``sum_c |C_c|^2 = 1`` where ``eigenvalue > crop``; zero elsewhere
        unless ``crop`` is 0.
    eigenvalue : Tensor (*N), real
        Largest eigenvalue of the per-voxel ESPIRiT operator (about 1 inside the object).
    uncropped : Tensor (C, *N), complex
        Unit-norm eigenvectors at every voxel (for extending maps beyond the object).
    n_kernels : int
        Dimension of the signal subspace kept.
    """

    maps: Tensor
    eigenvalue: Tensor
    uncropped: Tensor
    n_kernels: int


def calibration_matrix(calib: Tensor, kernel: int) -> Tensor:
    """Sliding-window (Hankel) matrix of a calibration region.

    Parameters
    ----------
    calib : Tensor (C, *cal), complex
        Fully sampled Cartesian k-space region, 2D or 3D.
    kernel : int
        Window width per axis (clipped to the region).

    Returns
    -------
    Tensor (n_windows, C * prod(kernel sizes))
        Row ``r`` holds ``calib[c, r + p]`` for every coil ``c`` and window offset ``p``
        (coil-major, then offset in C order).
    """
    C, *cal = calib.shape
    ks = [min(kernel, n) for n in cal]
    v = calib
    for ax, k in enumerate(ks):
        v = v.unfold(ax + 1, k, 1)  # (C, *windows, *ks) as a view
    nd = len(cal)
    windows = v.shape[1 : 1 + nd]
    v = v.permute(*range(1, 1 + nd), 0, *range(1 + nd, 1 + 2 * nd))  # (*windows, C, *ks)
    return v.reshape(math.prod(windows), C * math.prod(ks))


def signal_subspace(calib: Tensor, kernel: int, threshold: float,
                    windows: Tensor | None = None) -> tuple[Tensor, list[int]]:
    """Signal-subspace kernels of a calibration region.

    ``windows`` (bool, one per window position: ``cal - ks + 1`` per axis), if given, keeps
    only those rows of the calibration matrix (for example the windows whose samples share
    one pose, :func:`consistent_windows`).

    Returns
    -------
    kernels : Tensor (n, C, *ks), complex128
        ``VH`` rows (right singular vectors, conjugated) reshaped as k-space kernels.
    ks : list of int
        Kernel size per axis.
    """
    C, *cal = calib.shape
    ks = [min(kernel, n) for n in cal]
    # The data are O(1) (divided by their peak), so the Gram matrix is safe in complex64; its
    # eigenvalues are needed to ~1e-4 of the largest (the threshold is 1e-3).
    # Accumulated over slabs of windows so the calibration matrix is never held whole.
    y = calib.to(torch.complex64)
    n_cols = C * math.prod(ks)
    n_win0 = cal[0] - ks[0] + 1
    per_row = max(1, math.prod(n - k + 1 for n, k in zip(cal[1:], ks[1:])) * n_cols)
    step = max(1, (1 << 22) // per_row)
    gram = torch.zeros(n_cols, n_cols, dtype=torch.complex64, device=calib.device)
    for w0 in range(0, n_win0, step):
        w1 = min(n_win0, w0 + step)
        A = calibration_matrix(y[:, w0 : w1 + ks[0] - 1], kernel)
        if windows is not None:
            A = A[windows[w0:w1].reshape(-1)]
        gram += A.conj().T @ A  # (C k^d, C k^d) = V S^2 V^H
    evals, evecs = torch.linalg.eigh(gram)
    evals, evecs = evals.to(torch.float64), evecs.to(torch.complex128)
    evals = evals.flip(0).clamp_min(0)
    evecs = evecs.flip(1)
    top = float(evals[0]) if evals.numel() else 0.0
    if top <= 0:
        raise ValueError("ESPIRiT: the calibration region holds no signal")
    keep = int((evals / top > threshold).sum())
    VH = evecs[:, :keep].conj().T  # rows of VH
    return VH.reshape(keep, C, *ks), ks


def consistent_windows(features: Tensor, kernel: int, tolerance: float) -> Tensor:
    """The calibration windows whose samples share one pose.

    ESPIRiT's signal subspace is the object's: every window of ``FT(C m)`` lies in it for any
    object ``m`` while the (scanner-fixed) maps ``C`` stay the same, so windows of different
    motion states agree; a window whose samples come from different poses mixes two objects
    and agrees with none.

    Parameters
    ----------
    features : Tensor (*cal, F)
        Pose features (:func:`mocorecon.motion.states.pose_features`, mm) of the readout of each
        calibration position (NaN where the position holds samples of poses farther apart than
        ``tolerance``).
    kernel : int
        Window width per axis (clipped to the region).
    tolerance : float
        Largest feature distance (mm) of a window's samples from its first one.

    Returns
    -------
    Tensor of bool (*windows)
    """
    cal = features.shape[:-1]
    ks = [min(kernel, n) for n in cal]
    v = features
    for ax, k in enumerate(ks):
        v = v.unfold(ax, k, 1)  # (*windows, F, *ks)
    nd = len(cal)
    v = v.reshape(*v.shape[: nd + 1], -1)  # (*windows, F, prod ks)
    d = torch.linalg.vector_norm(v - v[..., :1], dim=nd)  # (*windows, prod ks)
    return (d <= tolerance).all(-1)  # NaN compares False


def _axis_phasors(n: int, L: int, offset: int, dtype: torch.dtype, device: torch.device) -> Tensor:
    """``exp(+i 2 pi D (j - offset) / n)`` for grid indices ``j`` (n,) and ``D`` in
    ``fftfreq`` order of an ``L``-point grid (-> (n, L))."""
    D = torch.fft.fftfreq(L, 1.0 / L, dtype=torch.float64, device=device).round()
    j = torch.arange(n, dtype=torch.float64, device=device) - offset
    return torch.polar(torch.ones(n, L, dtype=torch.float64, device=device),
                       2 * math.pi * j[:, None] * D[None] / n).to(dtype)


def _top_eigenpairs(H: Tensor, iterations: int, floor: float = 0.0) -> tuple[Tensor, Tensor]:
    """Dominant eigenvector and eigenvalue of Hermitian PSD matrices (V, C, C) by power
    iteration from the largest diagonal column (overflow-safe: H is O(1)).

    Voxels whose trace is below ``floor`` cannot have an eigenvalue above it: they are
    skipped (zero vector, eigenvalue = trace). The iteration stops early once no vector
    changes by more than 1e-5 (converged voxels are retired every few steps)."""
    V, C, _ = H.shape
    diag = torch.diagonal(H, dim1=-2, dim2=-1).real
    trace = diag.sum(-1)
    vec = torch.zeros(V, C, dtype=H.dtype, device=H.device)
    lam = trace.clone()
    todo = torch.nonzero(trace >= floor)[:, 0] if floor > 0 else None
    Hs = H if todo is None else H[todo]
    if Hs.shape[0] == 0:
        return vec, lam
    start = torch.diagonal(Hs, dim1=-2, dim2=-1).real.argmax(dim=-1)
    v = torch.gather(Hs, 2, start[:, None, None].expand(Hs.shape[0], C, 1))[..., 0]
    v = v / torch.view_as_real(v).square().sum((-1, -2)).sqrt()[:, None].clamp_min(1e-30)
    active = torch.arange(Hs.shape[0], device=H.device)  # voxels still iterating
    Ha, va = Hs, v
    for it in range(iterations):
        w = (Ha * va[:, None, :]).sum(-1)  # batched matvec without tiny-matrix bmm
        w = w / torch.view_as_real(w).square().sum((-1, -2)).sqrt()[:, None].clamp_min(1e-30)
        if it % 4 == 3:  # retire converged voxels (most converge in a few steps: eigenvalue gap)
            moving = (w - va).abs().amax(-1) > 1e-5
            v[active] = w
            if not bool(moving.any()):
                break
            active, Ha, va = active[moving], Ha[moving], w[moving]
        else:
            va = w
    else:
        v[active] = va
    ls = (v.conj() * (Hs * v[:, None, :]).sum(-1)).sum(-1).real
    if todo is None:
        return v, ls
    vec[todo] = v
    lam[todo] = ls
    return vec, lam


def espirit_maps(calib: Tensor, im_size: Sequence[int], *, kernel: int = 6, threshold: float = 1e-3,
                 crop: float = 0.8, iterations: int = 30, dtype: torch.dtype = torch.complex64,
                 max_chunk_voxels: int = 1 << 17, windows: Tensor | None = None) -> EspiritResult:
    """ESPIRiT maps on an image grid.

    Parameters
    ----------
    calib : Tensor (C, *cal), complex
        Fully sampled calibration k-space, Cartesian, DC at index ``cal // 2`` on each axis,
        sample spacing that of the image grid's k-space (``2 pi / FOV``). Any scale.
    im_size : sequence of int
        Image grid ``N`` (same number of axes), fftshift convention.
    kernel, threshold, crop : int, float, float
        Window width, signal-subspace threshold on ``s_i^2 / s_0^2``, eigenvalue crop.
    iterations : int
        Power iterations per voxel.
    dtype : torch.dtype
        Complex dtype of the returned maps.
    max_chunk_voxels : int
        Voxels processed together (bounds memory to about ``C^2 * chunk * 16`` bytes).
    windows : Tensor of bool (*windows), optional
        The calibration windows to use (see :func:`signal_subspace`).

    Returns
    -------
    EspiritResult
    """
    im_size = tuple(int(n) for n in im_size)
    C, *cal = calib.shape
    nd = len(cal)
    if nd != len(im_size):
        raise ValueError(f"ESPIRiT: calibration region {tuple(cal)} and grid {im_size} differ in dimension")
    dev = calib.device
    peak = calib.abs().max()
    if not torch.isfinite(peak) or peak == 0:
        raise ValueError("ESPIRiT: the calibration region is empty or not finite")
    y = (calib.to(torch.complex128) / peak.to(torch.float64))
    kernels, ks = signal_subspace(y, kernel, threshold, windows)
    n_k = kernels.shape[0]

    # H's coefficients, exactly, from its values on an L^d grid (L = 2k - 1 avoids aliasing).
    Ls = [2 * k - 1 for k in ks]
    dims = tuple(range(2, 2 + nd))
    Hs = torch.zeros(*Ls, C, C, dtype=torch.complex128, device=dev)
    k_step = max(1, (1 << 21) // (C * math.prod(Ls)))  # kernels per slab (~32 MB of pad)
    for n0 in range(0, n_k, k_step):
        part = kernels[n0 : n0 + k_step]
        pad = torch.zeros(part.shape[0], C, *Ls, dtype=torch.complex128, device=dev)
        pad[(slice(None), slice(None), *[slice(0, k) for k in ks])] = part
        F = torch.fft.ifftn(pad, dim=dims, norm="forward")  # F_nc[j] = sum_p VH[n,c,p] e^{+i 2 pi p j / L}
        Hs += torch.einsum("nc...,nd...->...cd", F, F.conj())
    Hs /= math.prod(ks)  # (*L, C, C)
    h = torch.fft.fftn(Hs, dim=tuple(range(nd)), norm="forward")  # h[D] at fftfreq index D
    h = h.to(torch.complex64 if dtype == torch.complex64 else torch.complex128)

    # Evaluate H(n) = sum_D h[D] e^{+i 2 pi D (n - N//2) / N}, separable, chunked on axis 0
    # (memory per chunk: n0 * N1 [* N2] * C^2).
    E = [_axis_phasors(n, L, n // 2, h.dtype, dev) for n, L in zip(im_size, Ls)]
    plane = math.prod(im_size[1:])
    step = max(1, max_chunk_voxels // max(plane, 1))
    maps = torch.empty(C, *im_size, dtype=dtype, device=dev)
    lam = torch.empty(im_size, dtype=torch.float32 if dtype == torch.complex64 else torch.float64, device=dev)
    for i0 in range(0, im_size[0], step):
        Hc = torch.tensordot(E[0][i0 : i0 + step], h, dims=([1], [0]))  # (n0, L1[, L2], C, C)
        for ax in range(1, nd):
            Hc = torch.movedim(torch.tensordot(Hc, E[ax], dims=([ax], [1])), -1, ax)
        n0 = Hc.shape[0]
        v, ev = _top_eigenpairs(Hc.reshape(-1, C, C), iterations, floor=min(crop, 0.5))
        maps[:, i0 : i0 + n0] = v.T.reshape(C, n0, *im_size[1:]).to(dtype)
        lam[i0 : i0 + n0] = ev.reshape(n0, *im_size[1:]).to(lam.dtype)

    # Phase relative to a virtual body coil: the first principal component of the data.
    flat = y.reshape(C, -1)
    cov = flat @ flat.conj().T
    _, U = torch.linalg.eigh(cov)
    u = U[:, -1].to(dtype)  # (C,)
    ref = torch.einsum("c,c...->...", u.conj(), maps)
    maps = maps * torch.where(ref.abs() > 0, ref.conj() / ref.abs().clamp_min(1e-30), torch.ones_like(ref))
    uncropped = maps
    inside = lam > crop
    return EspiritResult(maps=maps * inside.to(maps.real.dtype), eigenvalue=lam, uncropped=uncropped,
                         n_kernels=n_k)
