"""The coil model of a moving object: scanner-fixed maps seen from the reference pose.

Maps estimated from data are fixed to the scanner. Seen from the reference pose of an object
in motion state ``s`` they are ``C(B_s u0)`` (DESIGN section 3). :func:`reference_maps`
builds the maps each motion state uses:

- ``static``: the estimated maps as they are (the coils are taken to move with the object);
- ``dominant``: one set, resampled with the pose most readouts share (the representative
  readout of the largest cluster: a pose the readouts actually have); exact for inter-scan
  motion;
- ``states``: the readouts are binned into motion states, each with its own resampled maps
  (and, in the encoding operator, its own Toeplitz kernel).

Every state shares one support, the object in the reference pose: the calibration support
(the object where it was while the calibration data were acquired) moved back by the
calibration pose, slightly dilated. So that every state's maps are defined wherever the
object is in that state, the estimated maps are first extended smoothly beyond their support
by the largest displacement between a state and the calibration pose. Each state's maps are
normalised the same way (``sum_c |C_sc|^2 = 1`` on the shared support), so the image carries
the same scanner-fixed factor in every state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from ..motion.states import dominant_state, motion_states, pose_features
from ..options import COIL_MODES
from .resample import dilate, extend_maps, normalize_maps, resample_maps, resample_mask, resample_unit_maps

__all__ = ["COIL_MODES", "CoilModel", "central_coefficients", "fewest_states", "map_mismatch", "reference_maps"]



@dataclass
class CoilModel:
    """Maps per motion state in the reference frame.

    Attributes
    ----------
    maps : Tensor (S, C, *N)
    state : Tensor of int (R,) or None
        Motion state of every readout (None: one state).
    mode : str
        The model used (``static``, ``dominant``, ``states``).
    info : dict
        State counts and spread (for the sidecar).
    poses : Tensor (S, nd+1, nd+1) or None
        Logical-frame motion ``B`` each state's maps were resampled with (None: the maps as
        estimated, static).
    """

    maps: Tensor
    state: Tensor | None
    mode: str
    info: dict[str, Any] = field(default_factory=dict)
    poses: Tensor | None = None


def _displacement_mm(B: Tensor, ref: Tensor, radius_mm: float) -> Tensor:
    """Feature distance (mm) between each motion (R, nd+1, nd+1) and one pose."""
    f = pose_features(B.to(torch.float64), radius_mm)
    g = pose_features(ref[None].to(torch.float64), radius_mm)
    return torch.linalg.vector_norm(f - g, dim=1)


def reference_maps(maps: Tensor, mask: Tensor, *, mode: str, motion: Tensor | None,
                   calibration_pose: Tensor | None, voxel_size_mm: Any, max_states: int = 4,
                   tolerance_mm: float = 2.0, radius_mm: float = 60.0, support_dilation: int = 2,
                   physical: bool = False) -> CoilModel:
    """Maps of every motion state, in the reference frame.

    Parameters
    ----------
    maps : Tensor (C, *N)
        Unit-norm scanner-fixed maps on ``mask``.
    mask : Tensor of bool (*N)
        Their support: the object while the calibration data were acquired (scanner frame).
    mode : {"static", "dominant", "states"}
    motion : Tensor (R, nd+1, nd+1) or None
        Logical-frame motion of every readout (None: no motion, one state).
    calibration_pose : Tensor (nd+1, nd+1) or None
        Motion of the object during calibration (None: the reference pose).
    voxel_size_mm : array-like (nd,)
    max_states, tolerance_mm, radius_mm
        Motion-state binning (see :func:`mocorecon.motion.states.motion_states`).
    physical : bool
        The maps are physical sensitivities at their own scale (user maps): they are
        resampled linearly and kept as they are (no extension, support or normalisation).

    Returns
    -------
    CoilModel
    """
    nd = maps.ndim - 1
    dv = torch.as_tensor(voxel_size_mm, dtype=torch.float64)
    if physical:
        return _physical_maps(maps, mode=mode, motion=motion, dv=dv, max_states=max_states,
                              tolerance_mm=tolerance_mm, radius_mm=radius_mm)
    eye = torch.eye(nd + 1, dtype=torch.float64, device=maps.device)
    cal = eye if calibration_pose is None else calibration_pose.to(maps.device, torch.float64)
    support = mask if calibration_pose is None else resample_mask(mask, cal, dv)
    support = dilate(support, support_dilation)
    if motion is None or mode == "static":
        ext = extend_maps(maps, mask, _extension_voxels(cal[None], cal, dv, radius_mm) + support_dilation)
        return CoilModel(normalize_maps(ext, support)[None], None, "static" if motion is not None else "no-motion")
    B = motion.to(maps.device, torch.float64)
    if mode == "dominant":
        r, Bd = dominant_state(B, radius_mm=radius_mm)
        poses = Bd[None]
        state = None
        info: dict[str, Any] = {"dominant_readout": r}
    elif mode == "states":
        st = motion_states(B, max_states=max_states, tolerance_mm=tolerance_mm, radius_mm=radius_mm)
        poses, state = st.motion, st.index
        info = {"state_counts": st.counts.tolist(), "state_spread_mm": st.spread_mm}
    else:
        raise ValueError(f"coil_mode {mode!r}: choose one of static, dominant, states")
    ext = extend_maps(maps, mask, _extension_voxels(poses, cal, dv, radius_mm) + support_dilation)
    out = normalize_maps(resample_unit_maps(ext, poses, dv, where=support), support)
    return CoilModel(out, state, mode, info, poses)


def _physical_maps(maps: Tensor, *, mode: str, motion: Tensor | None, dv: Tensor, max_states: int,
                   tolerance_mm: float, radius_mm: float) -> CoilModel:
    """User maps (smooth, at their own scale): linear resampling, nothing else."""
    if motion is None or mode == "static":
        return CoilModel(maps[None], None, "static" if motion is not None else "no-motion")
    B = motion.to(maps.device, torch.float64)
    if mode == "dominant":
        r, Bd = dominant_state(B, radius_mm=radius_mm)
        return CoilModel(resample_maps(maps, Bd[None], dv), None, "dominant", {"dominant_readout": r}, Bd[None])
    st = motion_states(B, max_states=max_states, tolerance_mm=tolerance_mm, radius_mm=radius_mm)
    return CoilModel(resample_maps(maps, st.motion, dv), st.index, "states",
                     {"state_counts": st.counts.tolist(), "state_spread_mm": st.spread_mm}, st.motion)


def _extension_voxels(poses: Tensor, cal: Tensor, dv: Tensor, radius_mm: float) -> int:
    """Voxels the maps must be extended by to cover the object in every pose."""
    d = float(_displacement_mm(poses, cal, radius_mm).max()) if poses.numel() else 0.0
    return int(math.ceil(d / float(dv.min()))) + 1


def _largest_state(model: CoilModel) -> int:
    """The state with most readouts (``model.state`` must be set)."""
    assert model.state is not None
    return int(torch.bincount(model.state, minlength=model.maps.shape[0]).argmax())


def central_coefficients(maps: Tensor, sizes: tuple[int, ...]) -> Tensor:
    """The central Fourier coefficients of maps (..., *N): ``sizes[a]`` frequencies per axis
    (``k = -m//2 .. m - m//2 - 1`` cycles over the grid's extent, i.e. ``2 pi k / N_a``
    rad/voxel; all of them where ``N_a <= m``), by one small DFT matrix per axis
    (memory-light: the first contraction already shrinks the largest axis). Convention
    ``sum_n x[n] exp(-2 pi i k n / N)`` with ``n`` from 0 (numpy's FFT): against DESIGN
    section 3's ``n - N//2`` it differs by one phase per frequency, the same for every map,
    so norms of differences are unchanged. Returns (..., *sizes)."""
    nd = len(sizes)
    out = maps
    for a, (n, m) in enumerate(zip(maps.shape[maps.ndim - nd:], sizes)):
        m = min(int(m), n)
        k = torch.arange(-(m // 2), m - m // 2, dtype=torch.float64, device=maps.device)
        idx = torch.arange(n, dtype=torch.float64, device=maps.device)
        dft = torch.exp(-2j * math.pi * k[:, None] * idx[None, :] / n).to(maps.dtype)  # (m, n)
        axis = maps.ndim - nd + a
        out = torch.movedim(torch.tensordot(out, dft, dims=([axis], [1])), -1, axis)
    return out


def map_mismatch(model: CoilModel, calibration_size: int = 24) -> float:
    """Relative RMS difference between every state's maps and the largest state's, weighted by
    the readouts of each state, at the maps' own resolution:
    ``sqrt(sum_s n_s ||P (C_s - C_L)||^2 / (N ||P C_L||^2))``, ``L`` the state with most
    readouts, ``N`` all readouts, ``P`` the central ``calibration_size`` Fourier coefficients
    per axis (the region the maps were estimated from). 0 for one state.

    The low-pass makes the measure independent of the grid. On the full grid the same scan
    gave 0.068 at 24^3 and 0.088 at 80^3 (and above 0.09 at 128^3), growing with the sharp
    detail of the support's edge and of the maps' extension; through ``P`` it gives
    0.061-0.066 at every size from 24^3 to 128^3 (README, "Coil model")."""
    if model.maps.shape[0] < 2 or model.state is None:
        return 0.0
    nd = model.maps.ndim - 2
    n = torch.bincount(model.state, minlength=model.maps.shape[0]).to(torch.float64)
    low = central_coefficients(model.maps, (calibration_size,) * nd)
    ref = low[_largest_state(model)]
    dims = tuple(range(1, low.ndim))
    diff = ((low - ref).abs() ** 2).sum(dim=dims).to(torch.float64)
    return float(torch.sqrt((n * diff).sum() / (n.sum() * (ref.abs() ** 2).sum().to(torch.float64))))


def fewest_states(model: CoilModel, tolerance: float, calibration_size: int = 24) -> CoilModel:
    """One state (the largest one's maps and pose) when :func:`map_mismatch` is at most
    ``tolerance``, else ``model``: one Toeplitz kernel and one FFT pair per coil per CG
    iteration instead of one per state. The sidecar gets the mismatch either way."""
    eps = map_mismatch(model, calibration_size)
    info = {**model.info, "map_mismatch": round(eps, 4)}
    if model.maps.shape[0] < 2 or model.state is None or eps > tolerance:
        return CoilModel(model.maps, model.state, model.mode, info, model.poses)
    big = _largest_state(model)
    info["one_state"] = f"maps of all {model.maps.shape[0]} states within {tolerance:g} of the largest state's"
    poses = None if model.poses is None else model.poses[big : big + 1]
    return CoilModel(model.maps[big : big + 1], None, "dominant", info, poses)
