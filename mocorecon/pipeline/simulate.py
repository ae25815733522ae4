"""Simulated motion-corrupted acquisitions with analytic k-space (``mocorecon simulate``).

:func:`simulate` writes a complete, self-consistent data set into one folder: a realistic 3D
Cartesian GRE ISMRMRD file of a moving Shepp-Logan phantom, the same acquisition without
motion, a tracking log in a rotated and shifted device frame, the cross-calibration, the
ground-truth image as NIfTI, the ground-truth motion and ready-to-run YAML configs.

Nothing here is an inverse crime: the k-space samples are the closed-form Fourier transform
of the ellipsoids (:func:`mocorecon.phantom.kspace_with_coils`), multiplied by band-limited
coils that stay fixed to the scanner while the object moves.

Frames and conventions (DESIGN sections 1-4)
--------------------------------------------
- The motion is defined in the patient frame (LPS, mm): ``A(t)`` maps a point's position at
  the reference time ``t_ref`` to its position at ``t``; ``A(t_ref) = I``.
- Device (tracking) frame: ``X = patient_from_device``. Marker poses (marker -> device) are
  ``P(t) = X^-1 A(t) X P0``, so that ``A_dev = P(t) P(t_ref)^-1 = X^-1 A X`` and the engine's
  chain ``A = X A_dev X^-1`` recovers ``A``.
- Logical frame: ``B(t) = S0 A(t) S0^-1`` with ``S0 = slice_matrix(read, phase, slice,
  position)``. The phantom is defined in the reference-pose logical frame, so the truth
  image is the rasterised phantom on the nominal recon grid.
- Clocks: scanner time = ``acquisition_time_stamp * tick``; log time + ``clock_offset`` =
  scanner time.

Ground-truth motion
-------------------
The motion profile is an analytic function of time, sampled at 80 Hz into the log. Between
log samples the engine interpolates (SLERP of the marker rotation, linear marker
translation), which differs from the analytic profile by about 1e-5 mm / 1e-7 rad for the
smooth profiles. So that the data are *exactly* consistent with what a correct engine
infers, the k-space is simulated with the motion obtained from the log as written and read
back (``read_tracking``), interpolated at the readout times and pushed through the frame
chain. :attr:`SimulationResult.motion_patient` is that motion; the analytic profile at the
readout times is kept as :attr:`SimulationResult.motion_patient_analytic`.

Files written into ``outdir``
-----------------------------
``kspace.h5``, ``kspace_static.h5``
    ISMRMRD: moving and motion-free acquisitions (same noise realisation).
``motion.csv`` or ``motion.log``
    Tracking log (csv, or libXPACE with poses relative to the initial pose).
``xcal.txt``
    Cross-calibration ``X = patient_from_device`` (4x4 text matrix).
``truth.nii.gz`` (+ ``truth.json``)
    The phantom in its reference pose on the recon grid (DESIGN section 4 affine).
``motion_truth.npz``
    Ground-truth motion per readout (see :func:`simulate`).
``recon.yaml``, ``uncorrected.yaml``, ``static.yaml``
    Configs for the motion-corrected recon of ``kspace.h5``, the recon of ``kspace.h5``
    without correction, and the recon of ``kspace_static.h5``.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from ..errors import ConfigError
from ..geometry.frames import slice_matrix
from ..geometry.rotations import matrix_to_quaternion, rotation_angle
from ..geometry.siemens import siemens_prs_directions
from ..geometry.transforms import Transform
from ..io.atomic import atomic_output, write_text_atomic
from ..io.ismrmrd import write_ismrmrd
from ..io.nifti import affine_lps, write_nifti
from ..io.rawdata import RawData
from ..io.tracking import (
    read_tracking,
    write_cross_calibration,
    write_tracking_csv,
    write_tracking_xpace,
)
from ..kspace.cartesian import cartesian_kspace
from ..motion.interpolation import interpolate_poses
from ..phantom import CoilBasis, Ellipsoid, kspace_with_coils, rasterize, shepp_logan_3d

__all__ = [
    "MOTION_PROFILES",
    "SCENARIOS",
    "SimulationResult",
    "patient_motion_profile",
    "simulate",
]

#: Scenario names accepted by :func:`simulate`.
SCENARIOS = ("default", "paper")
#: Motion profiles accepted by :func:`simulate` and :func:`patient_motion_profile`.
MOTION_PROFILES = ("nod", "drift", "step", "random", "none", "two_positions")

_F64 = torch.float64

#: Tracking sample rate, Hz.
_LOG_RATE_HZ = 80.0
#: Log margin before the first and after the last readout, s.
_LOG_MARGIN_S = 1.0
#: Offset of the first log sample from a whole-margin start (so that log samples and
#: readouts do not coincide), s.
_LOG_PHASE_S = 0.003
#: Fraction of log rows whose quaternion is negated (same rotation).
_FLIP_FRACTION = 0.3
#: "two_positions": the move ends this long before the first readout, lasts _MOVE_S, and the
#: reference time lies _REF_BEFORE_MOVE_S before the move starts.
_MOVE_END_BEFORE_SCAN_S = 1.0
_MOVE_S = 1.0
_REF_BEFORE_MOVE_S = 1.0
#: "nod": pivot offset from the FOV centre, patient LPS, mm (80 mm posterior-inferior).
_NOD_PIVOT_OFFSET_MM = 80.0 * np.array([0.0, math.sqrt(0.5), -math.sqrt(0.5)])
#: Samples of the k-space evaluated per chunk (bounds memory to ~100 MB).
_CHUNK_SAMPLES = 1 << 14
#: Noise readouts written before the imaging readouts.
_N_NOISE_READOUTS = 8
#: Neighbouring-coil noise correlation coefficient.
_NOISE_CORRELATION = 0.2

#: Scenario defaults: recon matrix, recon FOV (mm), motion profile, max rotation (deg),
#: max translation (mm).
_SCENARIO_DEFAULTS: dict[str, dict[str, Any]] = {
    "default": {"matrix": (48, 48, 32), "fov_mm": (240.0, 240.0, 160.0), "motion": "nod",
                "max_rotation_deg": 4.0, "max_translation_mm": 4.0},
    "paper": {"matrix": (48, 48, 40), "fov_mm": (240.0, 240.0, 200.0), "motion": "two_positions",
              "max_rotation_deg": 60.0, "max_translation_mm": 10.0},
}

#: Device frame of the csv logs: ``X = patient_from_device``, a camera rotated by about
#: 20-40 degrees about three axes and shifted by about 110 mm.
_X_ROTATION = (("x", 25.0), ("y", -30.0), ("z", 20.0))
_X_TRANSLATION_MM = (40.0, -85.0, 60.0)
#: Initial marker pose in the device frame (rotation axis, angle in degrees, position in mm).
_P0_AXIS = (0.3, 0.8, -0.5)
_P0_ANGLE_DEG = 35.0
_P0_TRANSLATION_MM = (-20.0, 140.0, -35.0)
#: twixtools ``device_from_patient`` for head-first supine (DESIGN section 2); its own inverse.
_HFS_DEVICE_FROM_PATIENT = np.diag([1.0, -1.0, -1.0, 1.0])


# =========================================================================== result


@dataclass
class SimulationResult:
    """What :func:`simulate` wrote, and the ground truth behind it.

    Attributes
    ----------
    outdir : pathlib.Path
        The output folder.
    kspace, kspace_static : pathlib.Path
        ISMRMRD files with and without motion.
    tracking : pathlib.Path
        Tracking log (``motion.csv`` or ``motion.log``).
    tracking_format : str
        ``"csv"`` or ``"xpace"``.
    cross_calibration : pathlib.Path
        ``xcal.txt``: ``X = patient_from_device``.
    truth : pathlib.Path
        ``truth.nii.gz``: the phantom in its reference pose on the recon grid.
    motion_file : pathlib.Path
        ``motion_truth.npz`` with the ground-truth motion arrays below.
    config, uncorrected_config, static_config : pathlib.Path
        ``recon.yaml`` (motion-corrected), ``uncorrected.yaml`` and ``static.yaml``.
    scenario, motion_profile : str
        Scenario and motion profile used.
    readout_times_s : numpy.ndarray, shape (R,), float64
        Scanner time of every imaging readout, s, as stored (quantised to the tick).
    reference_time_s : float
        Scanner time of the reference pose, s (first readout, or before the move for
        ``"two_positions"``).
    motion_patient : numpy.ndarray, shape (R, 4, 4), float64
        ``A`` per readout, patient frame (LPS, mm): the motion the k-space was simulated with
        (the log as written, interpolated and pushed through the frame chain).
    motion_logical : numpy.ndarray, shape (R, 4, 4), float64
        ``B = S0 A S0^-1`` per readout, logical frame (mm).
    motion_device : numpy.ndarray, shape (R, 4, 4), float64
        ``A_dev = P P_ref^-1 = X^-1 A X`` per readout, device frame (mm).
    motion_patient_analytic : numpy.ndarray, shape (R, 4, 4), float64
        The analytic profile at the readout times (differs from :attr:`motion_patient` only
        by the 80 Hz sampling of the log).
    patient_from_device : numpy.ndarray, shape (4, 4), float64
        The cross-calibration ``X``.
    logical_from_patient : numpy.ndarray, shape (4, 4), float64
        The slice matrix ``S0``.
    read_dir, phase_dir, slice_dir : numpy.ndarray, shape (3,), float64
        Direction cosines, patient frame (LPS).
    position : numpy.ndarray, shape (3,), float64
        FOV centre, patient frame (LPS), mm.
    recon_matrix, encoded_matrix : numpy.ndarray, shape (3,), int64
        reconSpace and encodedSpace matrix sizes (read includes oversampling in the latter).
    recon_fov_mm, encoded_fov_mm, voxel_size_mm : numpy.ndarray, shape (3,), float64
        FOVs and recon voxel size, mm.
    affine_lps : numpy.ndarray, shape (4, 4), float64
        Voxel index -> patient LPS (mm) of the recon grid (DESIGN section 4).
    log_times_s : numpy.ndarray, shape (N,), float64
        Log sample times on the log clock, s.
    log_poses : numpy.ndarray, shape (N, 4, 4), float64
        The poses as the log stores them: absolute marker poses (csv) or poses relative to
        :attr:`initial_marker_pose` (xpace), device frame, mm.
    initial_marker_pose : numpy.ndarray, shape (4, 4), float64
        ``P0``: marker pose at the reference time, device frame, mm.
    clock_offset_s, tick_s : float
        Log time + clock offset = scanner time; time-stamp tick, s.
    noise_sigma : float
        Standard deviation of the complex k-space noise per sample and coil (before coil
        correlation gains), same units as the stored k-space.
    phantom : list of Ellipsoid
        The object in its reference pose, logical frame, mm.
    phantom_scale : float
        Scale applied to ``shepp_logan_3d(recon_fov)`` so that the moved object stays inside
        the FOV (1 when it fits).
    coils : CoilBasis
        Coil sensitivities, fixed to the scanner, logical frame.
    timings_s : dict of str to float
        Wall time of each stage, s.
    """

    outdir: Path
    kspace: Path
    kspace_static: Path
    tracking: Path
    tracking_format: str
    cross_calibration: Path
    truth: Path
    motion_file: Path
    config: Path
    uncorrected_config: Path
    static_config: Path
    scenario: str
    motion_profile: str
    readout_times_s: np.ndarray
    reference_time_s: float
    motion_patient: np.ndarray
    motion_logical: np.ndarray
    motion_device: np.ndarray
    motion_patient_analytic: np.ndarray
    patient_from_device: np.ndarray
    logical_from_patient: np.ndarray
    read_dir: np.ndarray
    phase_dir: np.ndarray
    slice_dir: np.ndarray
    position: np.ndarray
    recon_matrix: np.ndarray
    encoded_matrix: np.ndarray
    recon_fov_mm: np.ndarray
    encoded_fov_mm: np.ndarray
    voxel_size_mm: np.ndarray
    affine_lps: np.ndarray
    log_times_s: np.ndarray
    log_poses: np.ndarray
    initial_marker_pose: np.ndarray
    clock_offset_s: float
    tick_s: float
    noise_sigma: float
    phantom: list[Ellipsoid]
    phantom_scale: float
    coils: CoilBasis
    timings_s: dict[str, float] = field(default_factory=dict)

    @property
    def paths(self) -> dict[str, Path]:
        """Every file written, by role."""
        return {
            "kspace": self.kspace, "kspace_static": self.kspace_static, "tracking": self.tracking,
            "cross_calibration": self.cross_calibration, "truth": self.truth,
            "motion_truth": self.motion_file, "config": self.config,
            "uncorrected_config": self.uncorrected_config, "static_config": self.static_config,
        }

    def max_motion(self) -> tuple[float, float]:
        """Largest rotation (deg) and translation (mm) of :attr:`motion_patient`."""
        A = torch.from_numpy(self.motion_patient)
        ang = float(torch.rad2deg(rotation_angle(A[:, :3, :3])).max()) if len(A) else 0.0
        trans = float(np.linalg.norm(self.motion_patient[:, :3, 3], axis=-1).max()) if len(A) else 0.0
        return ang, trans

    def summary(self) -> str:
        """Multi-line human-readable summary (for the CLI)."""
        rot, trans = self.max_motion()
        t = self.readout_times_s
        lines = [
            f"simulated {self.scenario} scenario, motion {self.motion_profile!r} in {self.outdir}",
            f"  recon matrix {_fmt3(self.recon_matrix, 'd')} at {_fmt3(self.voxel_size_mm)} mm "
            f"(FOV {_fmt3(self.recon_fov_mm)} mm), encoded {_fmt3(self.encoded_matrix, 'd')} "
            f"(FOV {_fmt3(self.encoded_fov_mm)} mm), {self.coils.n_coils} coils",
            f"  {t.size} readouts from {t[0]:.3f} s to {t[-1]:.3f} s scanner time; "
            f"reference time {self.reference_time_s:.3f} s",
            f"  motion (patient frame): up to {rot:.2f} deg and {trans:.2f} mm",
            f"  tracking: {self.tracking.name} ({self.tracking_format}, {self.log_times_s.size} "
            f"samples at {_LOG_RATE_HZ:g} Hz), clock offset {self.clock_offset_s:g} s",
            "  files: " + ", ".join(p.name for p in self.paths.values()),
            "  timings: " + ", ".join(f"{k} {v:.2f} s" for k, v in self.timings_s.items()),
        ]
        return "\n".join(lines)


def _fmt3(v: Any, fmt: str = "g") -> str:
    return " x ".join(format(int(a) if fmt == "d" else float(a), fmt) for a in np.asarray(v))


# =========================================================================== rigid helpers


def _rotation(axis: Sequence[float] | np.ndarray, angle_rad: Any) -> np.ndarray:
    """Right-handed rotations about a fixed axis (Rodrigues), shape ``angle.shape + (3, 3)``."""
    n = np.asarray(axis, dtype=np.float64)
    n = n / np.linalg.norm(n)
    a = np.asarray(angle_rad, dtype=np.float64)[..., None, None]
    K = np.array([[0.0, -n[2], n[1]], [n[2], 0.0, -n[0]], [-n[1], n[0], 0.0]])
    return np.eye(3) + np.sin(a) * K + (1.0 - np.cos(a)) * (K @ K)


def _rotation_from_rotvec(rotvec: np.ndarray) -> np.ndarray:
    """Rotations (..., 3, 3) from rotation vectors (..., 3) (axis times angle, rad)."""
    theta = np.linalg.norm(rotvec, axis=-1)[..., None, None]
    safe = np.where(theta > 0, theta, 1.0)
    k = rotvec / safe[..., 0]
    zero = np.zeros(rotvec.shape[:-1])
    K = np.stack([np.stack([zero, -k[..., 2], k[..., 1]], -1),
                  np.stack([k[..., 2], zero, -k[..., 0]], -1),
                  np.stack([-k[..., 1], k[..., 0], zero], -1)], -2)
    return np.eye(3) + np.sin(theta) * K + (1.0 - np.cos(theta)) * (K @ K)


def _rigid(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Homogeneous matrices (..., 4, 4) from rotations (..., 3, 3) and translations (..., 3)."""
    R, t = np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64)
    batch = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    out = np.zeros((*batch, 4, 4))
    out[..., :3, :3] = R
    out[..., :3, 3] = t
    out[..., 3, 3] = 1.0
    return out


def _about(R: np.ndarray, pivot: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``r -> R (r - pivot) + pivot + t``: rotation about ``pivot``, then a translation ``t``."""
    return _rigid(R, pivot - np.einsum("...ij,j->...i", R, pivot) + t)


def _inv_rigid(T: np.ndarray) -> np.ndarray:
    R = np.swapaxes(T[..., :3, :3], -1, -2)
    return _rigid(R, -np.einsum("...ij,...j->...i", R, T[..., :3, 3])) + 0.0  # no -0.0


def _smooth_ramp(x: np.ndarray) -> np.ndarray:
    """Raised-cosine ramp: 0 for x <= 0, 1 for x >= 1, C1-smooth in between."""
    return 0.5 * (1.0 - np.cos(np.pi * np.clip(x, 0.0, 1.0)))


def _unit(v: Sequence[float]) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64)
    return a / np.linalg.norm(a)


# =========================================================================== motion profiles


def patient_motion_profile(
    profile: str,
    times_s: Any,
    *,
    scan_start_s: float,
    scan_end_s: float,
    fov_centre_mm: Any,
    max_rotation_deg: float,
    max_translation_mm: float,
    seed: int = 0,
) -> np.ndarray:
    """Analytic rigid motion ``A(t)`` in the patient frame.

    A point at ``r`` at the reference time is at ``A(t) r`` at time ``t``. Except for
    ``"two_positions"``, ``A = I`` up to the first readout (the reference time) and the scan
    fraction ``s = (t - scan_start) / (scan_end - scan_start)`` drives the motion (held after
    the scan).

    Parameters
    ----------
    profile : str
        ``"nod"``: rotation about the patient LR axis (+x, right-handed) through a pivot 80 mm
        posterior-inferior of the FOV centre, rising smoothly (raised cosine, scan fraction
        0.2 to 0.55) to ``max_rotation_deg`` and held, plus a translation of
        ``max_translation_mm`` mostly along S with the same time course.
        ``"drift"``: all six parameters drift linearly from 0 to the maxima over the scan
        (rotation about an oblique axis through the FOV centre, oblique translation).
        ``"step"``: the same end pose as ``"drift"``, reached in one jump at mid-scan.
        ``"random"``: a smooth (PCHIP) random walk of the rotation vector (about the FOV
        centre) and the translation, scaled to the maxima; deterministic per ``seed``.
        ``"none"``: identity.
        ``"two_positions"``: inter-scan motion: a rotation by ``max_rotation_deg`` about
        ``(1, 1, 0)/sqrt(2)`` through the isocentre plus ``max_translation_mm`` on *every*
        axis, performed smoothly during the 1 s window ending 1 s before the first readout;
        the object is at rest in position 1 before and in position 2 after.
    times_s : array-like, shape (T,)
        Scanner times, s.
    scan_start_s, scan_end_s : float
        Scanner times of the first and last readouts, s.
    fov_centre_mm : array-like, shape (3,)
        FOV centre, patient frame (LPS), mm.
    max_rotation_deg, max_translation_mm : float
        Amplitudes (degrees, mm).
    seed : int
        Seed of the ``"random"`` profile.

    Returns
    -------
    numpy.ndarray, shape (T, 4, 4), float64
        ``A(t)``, patient frame, mm.
    """
    t = np.asarray(times_s, dtype=np.float64).reshape(-1)
    p = np.asarray(fov_centre_mm, dtype=np.float64)
    theta = math.radians(float(max_rotation_deg))
    tmax = float(max_translation_mm)
    span = max(float(scan_end_s) - float(scan_start_s), 1e-9)
    s = np.clip((t - scan_start_s) / span, 0.0, 1.0)
    if profile == "none":
        return np.broadcast_to(np.eye(4), (t.size, 4, 4)).copy()
    if profile == "nod":
        f = _smooth_ramp((s - 0.2) / 0.35)
        R = _rotation((1.0, 0.0, 0.0), f * theta)
        shift = f[:, None] * tmax * _unit((0.1, -0.3, 0.95))
        return _about(R, p + _NOD_PIVOT_OFFSET_MM, shift)
    drift_axis, drift_dir = _unit((0.5, -0.3, 0.8)), _unit((-0.4, 0.7, 0.6))
    if profile in ("drift", "step"):
        f = s if profile == "drift" else (t >= scan_start_s + 0.5 * span).astype(np.float64)
        return _about(_rotation(drift_axis, f * theta), p, f[:, None] * tmax * drift_dir)
    if profile == "random":
        from scipy.interpolate import PchipInterpolator

        rng = np.random.default_rng(np.random.SeedSequence([int(seed), 1729]))
        knots = np.linspace(0.0, 1.0, 13)
        walk = np.cumsum(rng.standard_normal((knots.size, 6)), axis=0)
        walk -= walk[0]
        dense = PchipInterpolator(knots, walk, axis=0)(np.linspace(0.0, 1.0, 2001))
        rot_peak = np.linalg.norm(dense[:, :3], axis=1).max()
        tr_peak = np.linalg.norm(dense[:, 3:], axis=1).max()
        walk[:, :3] *= theta / max(rot_peak, 1e-12)
        walk[:, 3:] *= tmax / max(tr_peak, 1e-12)
        vals = PchipInterpolator(knots, walk, axis=0)(s)
        return _about(_rotation_from_rotvec(vals[:, :3]), p, vals[:, 3:])
    if profile == "two_positions":
        move_end = float(scan_start_s) - _MOVE_END_BEFORE_SCAN_S
        f = _smooth_ramp((t - (move_end - _MOVE_S)) / _MOVE_S)
        R = _rotation(_unit((1.0, 1.0, 0.0)), f * theta)
        return _about(R, np.zeros(3), f[:, None] * tmax * np.ones(3))
    raise ConfigError(f"simulate: unknown motion profile {profile!r} (valid: {', '.join(MOTION_PROFILES)})")


# =========================================================================== geometry


@dataclass(frozen=True)
class _Geometry:
    read: np.ndarray
    phase: np.ndarray
    slice: np.ndarray
    position: np.ndarray


def _geometry(scenario: str) -> _Geometry:
    """Slab orientation (patient LPS) of a scenario.

    ``default``: a transverse-oblique slab, ``M = R_x(12 deg) R_z(-17 deg)`` (read ~ L,
    phase ~ P, slice ~ H, right-handed), centred at (14, -22, 31) mm.
    ``paper``: the seed paper's sagittal slab rotated by 15 degrees about the slice axis, from
    the Siemens rules (``siemens_prs_directions``): read ~ H, phase ~ P, slice = L, with
    ``read x phase = -slice`` (left-handed, as in Siemens-converted ISMRMRD).
    """
    if scenario == "paper":
        read, phase, slc = siemens_prs_directions((1.0, 0.0, 0.0), math.radians(15.0))
        return _Geometry(read, phase, slc, np.array([19.3, 21.0, 10.0]))
    M = _rotation((1.0, 0.0, 0.0), math.radians(12.0)) @ _rotation((0.0, 0.0, 1.0), math.radians(-17.0))
    return _Geometry(M[:, 0].copy(), M[:, 1].copy(), M[:, 2].copy(), np.array([14.0, -22.0, 31.0]))


def _device_frame(tracking_format: str) -> np.ndarray:
    """``X = patient_from_device`` of the simulated tracking system (4, 4)."""
    if tracking_format == "xpace":
        # XPACE logs are in scanner (magnet) coordinates: X follows from patientPosition.
        return _inv_rigid(_HFS_DEVICE_FROM_PATIENT)
    R = np.eye(3)
    for ax, deg in _X_ROTATION:
        axis = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}[ax]
        R = _rotation(axis, math.radians(deg)) @ R
    return _rigid(R, np.asarray(_X_TRANSLATION_MM))


def _phantom_fit_scale(objs: Sequence[Ellipsoid], B: np.ndarray, recon_half: np.ndarray,
                       encoded_half: np.ndarray, margin: np.ndarray) -> float:
    """Largest scale <= 1 keeping the phantom inside the recon FOV (reference pose) and every
    moved pose inside the encoded FOV (logical frame, bounding boxes of the ellipsoids)."""
    c = np.array([o.center_mm for o in objs])  # (E, 3)
    L = np.array([o.axes_matrix for o in objs])  # (E, 3, 3)
    ext0 = np.sqrt((L**2).sum(-1))  # (E, 3) half extents
    scale = float(np.min((recon_half - margin) / (np.abs(c) + ext0)))
    F, d = B[:, :3, :3], B[:, :3, 3]
    Fc = np.abs(np.einsum("rij,ej->rei", F, c))
    ext = np.sqrt((np.einsum("rij,ejk->reik", F, L) ** 2).sum(-1))  # (R, E, 3)
    room = encoded_half - margin - np.abs(d)[:, None, :]
    if np.any(room <= 0):
        raise ConfigError("simulate: the motion moves the FOV centre out of the FOV; reduce "
                          "max_translation_mm")
    scale = min(scale, float(np.min(room / (Fc + ext))))
    return min(1.0, scale)


# =========================================================================== writers


def _header_xml(scenario: str, tr_s: float, n_coils: int, seed: int) -> str:
    import ismrmrd.xsd as x

    hdr = x.ismrmrdHeader(
        version=2,
        measurementInformation=x.measurementInformationType(
            protocolName=f"mocorecon-sim 3D GRE ({scenario})",
            patientPosition=x.patientPositionType("HFS"),
        ),
        acquisitionSystemInformation=x.acquisitionSystemInformationType(
            systemModel="analytic phantom", systemFieldStrength_T=3.0, receiverChannels=n_coils,
        ),
        experimentalConditions=x.experimentalConditionsType(H1resonanceFrequency_Hz=127_740_000),
        sequenceParameters=x.sequenceParametersType(
            TR=[float(tr_s) * 1e3], TE=[min(5.0, 0.5 * float(tr_s) * 1e3)], flipAngle_deg=[15.0],
            sequence_type="Flash",
        ),
        userParameters=x.userParametersType(
            userParameterLong=[x.userParameterLongType(name="mocorecon_seed", value=int(seed))],
            userParameterString=[x.userParameterStringType(name="mocorecon_scenario",
                                                           value=scenario)],
        ),
    )
    return x.ToXML(hdr)


def _write_yaml(path: Path, entries: dict[str, Any], comment: str) -> None:
    text = "".join(f"# {line}\n" for line in comment.splitlines())
    text += yaml.safe_dump(entries, sort_keys=False, default_flow_style=False)
    write_text_atomic(path, text)


def _write_npz(path: Path, **arrays: np.ndarray) -> None:
    with atomic_output(path) as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)


def _log_quaternions(poses: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Quaternions (wxyz, with ~30% of the signs flipped) and translations of poses (N, 4, 4)."""
    q = matrix_to_quaternion(torch.from_numpy(np.ascontiguousarray(poses[:, :3, :3]))).numpy()
    flip = rng.random(q.shape[0]) < _FLIP_FRACTION
    if q.shape[0] > 1 and not flip.any():
        flip[q.shape[0] // 2] = True
    q = np.where(flip[:, None], -q, q)
    return q, poses[:, :3, 3].copy()


# =========================================================================== main entry


def _resolve(value: Any, key: str, scenario: str) -> Any:
    return _SCENARIO_DEFAULTS[scenario][key] if value is None else value


def simulate(
    outdir: str | os.PathLike[str],
    *,
    scenario: str = "default",
    matrix: Sequence[int] | None = None,
    fov_mm: Sequence[float] | None = None,
    n_coils: int = 8,
    oversampling: int = 2,
    tr_s: float = 0.01,
    motion: str | None = None,
    max_rotation_deg: float | None = None,
    max_translation_mm: float | None = None,
    tracking_format: str = "csv",
    clock_offset_s: float = 12.5,
    tick_s: float = 2.5e-3,
    scan_start_s: float = 36000.0,
    noise_level: float = 1e-3,
    seed: int = 0,
    vendor: str = "mocorecon-sim",
    progress: Callable[[str], None] | None = None,
) -> SimulationResult:
    """Write a simulated motion-corrupted 3D GRE data set with its ground truth.

    Parameters
    ----------
    outdir : str or os.PathLike
        Output folder (created if missing). Every file is written atomically.
    scenario : {"default", "paper"}
        ``"default"``: transverse-oblique slab (rotations of 12 and -17 degrees about LR and
        SI), centre (14, -22, 31) mm, FOV 240 x 240 x 160 mm, 48 x 48 x 32 (5 mm), a "nod".
        ``"paper"``: the seed paper's phantom experiment: sagittal slab rotated 15 degrees
        about the slice axis at (19.3, 21.0, 10.0) mm (Siemens rules, left-handed
        read/phase/slice), FOV 240 x 240 x 200 mm, 48 x 48 x 40 (5 mm instead of the paper's
        2 mm, to stay fast; pass ``matrix=(120, 120, 100)`` for 2 mm), inter-scan motion of
        60 degrees about (1, 1, 0)/sqrt(2) plus 10 mm on every axis. The reference pose is
        position 1 (before the move) and the configs set ``reference_time``.
    matrix : sequence of 3 int, optional
        Recon matrix (read, phase, slice); default from the scenario. The voxel size is
        ``fov_mm / matrix``.
    fov_mm : sequence of 3 float, optional
        Recon FOV (read, phase, slice), mm; default from the scenario.
    n_coils : int
        Receive channels (scanner-fixed ``CoilBasis.birdcage_like``, order 1).
    oversampling : int
        Readout oversampling: encodedSpace x matrix and FOV are ``oversampling`` times the
        reconSpace ones.
    tr_s : float
        Repetition time, s: one readout per TR, partition (e2) loop outside, line (e1) loop
        inside, both linear.
    motion : str, optional
        One of :data:`MOTION_PROFILES` (see :func:`patient_motion_profile`); default
        ``"nod"`` (default scenario) or ``"two_positions"`` (paper).
    max_rotation_deg, max_translation_mm : float, optional
        Motion amplitudes; default 4 deg / 4 mm (default scenario) or 60 deg / 10 mm (paper).
        For ``"two_positions"`` the translation applies on every axis.
    tracking_format : {"csv", "xpace"}
        ``"csv"``: ``motion.csv`` with absolute marker poses in a camera frame rotated by
        20-40 degrees about three axes and shifted by about 110 mm. ``"xpace"``:
        ``motion.log`` (libXPACE) with poses relative to the initial pose, in scanner (magnet)
        coordinates, so that ``X`` is the HFS patient-position transform ``diag(1, -1, -1)``.
        Either way ``xcal.txt`` holds ``X`` and the configs use it.
    clock_offset_s : float
        Log time + clock offset = scanner time, s.
    tick_s : float
        Time-stamp tick, s; readout times are quantised to it.
    scan_start_s : float
        Scanner time of the first readout, s (a multiple of the tick keeps TR exact).
    noise_level : float
        Standard deviation of the complex Gaussian k-space noise relative to the largest
        coil's k-space-centre magnitude (0: no noise, and no noise readouts).
    seed : int
        Seed of the coil phases, the noise, the quaternion sign flips and the random profile.
    vendor : str
        ``systemVendor``. A name containing ``SIEMENS`` stores the conjugated samples (the
        Siemens Fourier sign, DESIGN section 5), which ``kspace_sign: auto`` undoes on reading.
    progress : callable, optional
        Called with one status line per stage.

    Returns
    -------
    SimulationResult
        Paths written and the ground truth (geometry, motion in every frame, phantom, coils).

    Notes
    -----
    k-space: ``s_c(k) = sum_j a_cj S_t(k - q_j) / dV`` (closed form, coils fixed to the
    scanner, ``S_t`` the moved phantom's Fourier transform in the logical frame, ``dV`` the
    recon voxel volume so that a reconstruction's intensity is the phantom's), at the
    Cartesian positions of :func:`~mocorecon.kspace.cartesian.cartesian_kspace` with the
    encoded (oversampled) FOV, ``center_sample = n_samples // 2`` and encoding centres
    ``N // 2``. Plus complex Gaussian noise with a mild neighbouring-coil correlation (0.2)
    and per-coil gains; the same noise is added to both files, and a few noise readouts
    (``ACQ_IS_NOISE_MEASUREMENT``) with the same statistics precede the imaging readouts.
    """
    t_start = time.perf_counter()
    timings: dict[str, float] = {}

    def say(msg: str) -> None:
        if progress is not None:
            progress(msg)

    def lap(name: str, t0: float) -> float:
        now = time.perf_counter()
        timings[name] = now - t0
        return now

    if scenario not in SCENARIOS:
        raise ConfigError(f"simulate: unknown scenario {scenario!r} (valid: {', '.join(SCENARIOS)})")
    tracking_format = str(tracking_format).lower()
    if tracking_format not in ("csv", "xpace"):
        raise ConfigError(f"simulate: tracking_format must be 'csv' or 'xpace', got {tracking_format!r}")
    profile = str(_resolve(motion, "motion", scenario))
    if profile not in MOTION_PROFILES:
        raise ConfigError(f"simulate: unknown motion profile {profile!r} "
                          f"(valid: {', '.join(MOTION_PROFILES)})")
    N = np.asarray(_resolve(matrix, "matrix", scenario), dtype=np.int64).reshape(-1)
    fov = np.asarray(_resolve(fov_mm, "fov_mm", scenario), dtype=np.float64).reshape(-1)
    if N.shape != (3,) or np.any(N < 2):
        raise ConfigError(f"simulate: matrix must be 3 sizes >= 2, got {N.tolist()}")
    if fov.shape != (3,) or np.any(fov <= 0):
        raise ConfigError(f"simulate: fov_mm must be 3 positive lengths, got {fov.tolist()}")
    if int(oversampling) != oversampling or oversampling < 1:
        raise ConfigError(f"simulate: oversampling must be a positive integer, got {oversampling}")
    if n_coils < 1:
        raise ConfigError(f"simulate: n_coils must be >= 1, got {n_coils}")
    if not (tr_s > 0 and tick_s > 0 and noise_level >= 0):
        raise ConfigError("simulate: tr_s and tick_s must be positive and noise_level >= 0")
    rot_deg = float(_resolve(max_rotation_deg, "max_rotation_deg", scenario))
    trans_mm = float(_resolve(max_translation_mm, "max_translation_mm", scenario))
    oversampling = int(oversampling)
    out = Path(os.fspath(outdir))
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 2024]))

    # ---------------------------------------------------------------- geometry and timing
    geo = _geometry(scenario)
    S0 = slice_matrix(geo.read, geo.phase, geo.slice, geo.position).numpy()
    dv = fov / N
    enc_matrix = N * np.array([oversampling, 1, 1])
    enc_fov = fov * np.array([oversampling, 1, 1])
    n_samples = int(enc_matrix[0])
    center_sample = n_samples // 2
    center_e1, center_e2 = int(N[1] // 2), int(N[2] // 2)
    e2_grid, e1_grid = np.meshgrid(np.arange(N[2]), np.arange(N[1]), indexing="ij")
    e1, e2 = e1_grid.reshape(-1), e2_grid.reshape(-1)  # e2 outer loop, e1 inner
    n_read = e1.size
    stamps = np.round((scan_start_s + np.arange(n_read) * tr_s) / tick_s)
    t_read = stamps * tick_s  # what the reader returns: acquisition_time_stamp * tick
    t_first, t_last = float(t_read[0]), float(t_read[-1])
    if profile == "two_positions":
        t_ref = t_first - _MOVE_END_BEFORE_SCAN_S - _MOVE_S - _REF_BEFORE_MOVE_S
        log_start = t_ref - _LOG_MARGIN_S
    else:
        t_ref = t_first
        log_start = t_first - _LOG_MARGIN_S
    log_end = t_last + _LOG_MARGIN_S
    say(f"simulate: {scenario} scenario, {_fmt3(N, 'd')} at {_fmt3(dv)} mm, {n_read} readouts "
        f"(TR {tr_s * 1e3:g} ms, {t_last - t_first + tr_s:.2f} s), motion {profile!r}")

    # ---------------------------------------------------------------- tracking log
    t0 = time.perf_counter()
    X = _device_frame(tracking_format)
    X_inv = _inv_rigid(X)
    P0 = _rigid(_rotation(_P0_AXIS, math.radians(_P0_ANGLE_DEG)), np.asarray(_P0_TRANSLATION_MM))
    step_us = int(round(1e6 / _LOG_RATE_HZ))
    first_us = int(round((log_start - clock_offset_s + _LOG_PHASE_S) * 1e6))
    n_log = int(math.ceil((log_end - log_start) * 1e6 / step_us)) + 1
    log_us = first_us + step_us * np.arange(n_log, dtype=np.int64)
    log_times = log_us / 1e6  # integer microseconds: exact in both formats
    profile_kw = dict(scan_start_s=t_first, scan_end_s=t_last, fov_centre_mm=geo.position,
                      max_rotation_deg=rot_deg, max_translation_mm=trans_mm, seed=seed)
    A_log = patient_motion_profile(profile, log_times + clock_offset_s, **profile_kw)
    A_dev_log = X_inv @ A_log @ X  # device-frame motion at the log samples
    if tracking_format == "xpace":
        track_path = out / "motion.log"
        written = A_dev_log  # relative to the initial pose P0: P P0^-1
        q, tr = _log_quaternions(written, rng)
        qi = matrix_to_quaternion(torch.from_numpy(P0[:3, :3].copy())).numpy()
        write_tracking_xpace(track_path, log_times, q, tr, initial_pose_q=qi,
                             initial_pose_t=P0[:3, 3])
    else:
        track_path = out / "motion.csv"
        written = A_dev_log @ P0  # absolute marker poses P = X^-1 A X P0
        q, tr = _log_quaternions(written, rng)
        write_tracking_csv(track_path, log_times, q, tr)
    xcal_path = out / "xcal.txt"
    write_cross_calibration(xcal_path, X)

    # ground truth from the log as stored (what a correct engine infers)
    log = read_tracking(track_path, tracking_format)
    P_log = Transform.from_matrix(torch.from_numpy(log.poses))
    query = np.concatenate([[t_ref], t_read]) - clock_offset_s
    P_q = interpolate_poses(torch.from_numpy(np.ascontiguousarray(log.times_s)), P_log,
                            torch.from_numpy(query))
    A_dev = (P_q[1:] @ P_q[0].inverse()).matrix.numpy()
    A = X @ A_dev @ X_inv
    B = S0 @ A @ _inv_rigid(S0)
    A_analytic = patient_motion_profile(profile, t_read, **profile_kw)
    t0 = lap("tracking", t0)

    # ---------------------------------------------------------------- phantom and coils
    scale = _phantom_fit_scale(shepp_logan_3d(fov), B, fov / 2, enc_fov / 2, dv)
    objs = shepp_logan_3d(scale * fov)
    coils = CoilBasis.birdcage_like(int(n_coils), fov, 3, int(seed), order=1)
    dV = float(np.prod(dv))
    k = cartesian_kspace(n_samples, center_sample, e1, e2, center_e1, center_e2, enc_fov)
    B_t = torch.from_numpy(np.ascontiguousarray(B))
    moving = not np.allclose(B, np.eye(4), rtol=0.0, atol=1e-12)

    # noise: complex Gaussian, mild neighbouring-coil correlation, per-coil gains
    s0 = kspace_with_coils(torch.zeros(1, 3, dtype=_F64), objs, coils).abs().numpy() / dV
    sigma = float(noise_level) * float(s0.max())
    nc = int(n_coils)
    idx = np.arange(nc)
    corr = _NOISE_CORRELATION ** np.abs(idx[:, None] - idx[None, :])
    gains = 1.0 + 0.15 * rng.uniform(-1.0, 1.0, nc)
    chol = np.linalg.cholesky(corr * np.outer(gains, gains))

    def noise(shape: tuple[int, ...]) -> np.ndarray:
        z = rng.standard_normal((*shape, nc)) + 1j * rng.standard_normal((*shape, nc))
        return sigma / math.sqrt(2.0) * (z @ chol.T)

    # analytic k-space, chunked over readouts; the same noise goes into both files
    say("simulate: analytic k-space" + (" with and without motion" if moving else ""))
    k_static = np.empty((n_read, nc, n_samples), dtype=np.complex64)
    k_moving = np.empty_like(k_static) if moving else k_static
    step = max(1, _CHUNK_SAMPLES // n_samples)
    t_static = 0.0
    for r0 in range(0, n_read, step):
        sl = slice(r0, r0 + step)
        tc = time.perf_counter()
        s_static = kspace_with_coils(k[sl], objs, coils).permute(1, 0, 2).numpy() / dV
        t_static += time.perf_counter() - tc
        n_img = np.moveaxis(noise(s_static.shape[::2]), -1, 1) if sigma > 0 else 0.0
        k_static[sl] = s_static + n_img
        if moving:
            s_mov = kspace_with_coils(k[sl], objs, coils, motion=B_t[sl, None],
                                      coils_fixed_to="scanner")
            k_moving[sl] = s_mov.permute(1, 0, 2).numpy() / dV + n_img
    noise_readouts = noise((_N_NOISE_READOUTS * n_samples,)) if sigma > 0 else None  # (n, C)
    timings["kspace_static"] = t_static
    t0 = lap("kspace_moving", t0)
    timings["kspace_moving"] -= t_static

    # ---------------------------------------------------------------- ISMRMRD
    siemens = "siemens" in vendor.lower()
    header = _header_xml(scenario, tr_s, int(n_coils), int(seed))

    def raw(data: np.ndarray) -> RawData:
        return RawData(
            kspace=data, e1=e1, e2=e2, slice=np.zeros(n_read, dtype=np.int64), time_s=t_read,
            center_sample=np.full(n_read, center_sample), read_dir=geo.read,
            phase_dir=geo.phase, slice_dir=geo.slice, position=geo.position,
            encoded_matrix=enc_matrix, encoded_fov_mm=enc_fov, recon_matrix=N, recon_fov_mm=fov,
            center_e1=center_e1, center_e2=center_e2, noise=noise_readouts,
            e1_limits=(0, int(N[1]) - 1), e2_limits=(0, int(N[2]) - 1), slice_limits=(0, 0),
            vendor=vendor, patient_position="HFS", trajectory="cartesian",
            kspace_sign="conjugate" if siemens else "ismrmrd", tick_s=tick_s, header_xml=header,
            sample_time_us=5.0,
        )

    kspace_path = write_ismrmrd(out / "kspace.h5", raw(k_moving))
    static_path = write_ismrmrd(out / "kspace_static.h5", raw(k_static))
    t0 = lap("ismrmrd", t0)

    # ---------------------------------------------------------------- truth, motion, configs
    aff = affine_lps(geo.read, geo.phase, geo.slice, geo.position, dv, N)
    truth = rasterize(objs, tuple(int(n) for n in N), tuple(float(d) for d in dv), supersample=2)
    truth_path = write_nifti(out / "truth.nii.gz", truth.numpy(), aff, sidecar={
        "description": "analytic Shepp-Logan phantom in its reference pose (mocorecon simulate)",
        "scenario": scenario, "motion_profile": profile, "phantom_scale": scale,
        "reference_time_s": t_ref, "supersample": 2,
    })
    motion_path = out / "motion_truth.npz"
    _write_npz(motion_path, readout_times_s=t_read, reference_time_s=np.float64(t_ref),
               motion_patient=A, motion_logical=B, motion_device=A_dev,
               motion_patient_analytic=A_analytic, patient_from_device=X,
               logical_from_patient=S0, affine_lps=aff, e1=e1, e2=e2)

    common: dict[str, Any] = {"tick": float(tick_s), "iterations": 15, "lambda": 0.001}
    recon_cfg: dict[str, Any] = {
        "kspace": kspace_path.name, "tracking": track_path.name,
        "tracking_format": tracking_format, "cross_calibration": xcal_path.name,
        "clock_offset": float(clock_offset_s), "tick": float(tick_s), "output": "recon.nii.gz",
        "iterations": 15, "lambda": 0.001,
    }
    if profile == "two_positions":
        recon_cfg["reference_time"] = float(t_ref)
    note = (f"written by mocorecon simulate ({scenario} scenario, motion {profile}); "
            "relative paths resolve against this file's folder")
    config_path = out / "recon.yaml"
    _write_yaml(config_path, recon_cfg, "motion-corrected reconstruction of kspace.h5\n" + note)
    uncorrected_path = out / "uncorrected.yaml"
    _write_yaml(uncorrected_path, {"kspace": kspace_path.name, "motion_correction": False,
                                   "output": "uncorrected.nii.gz", **common},
                "reconstruction of kspace.h5 without motion correction\n" + note)
    static_cfg_path = out / "static.yaml"
    _write_yaml(static_cfg_path, {"kspace": static_path.name, "motion_correction": False,
                                  "output": "static.nii.gz", **common},
                "reconstruction of the motion-free kspace_static.h5 (reference)\n" + note)
    lap("truth_and_configs", t0)
    timings["total"] = time.perf_counter() - t_start

    result = SimulationResult(
        outdir=out, kspace=kspace_path, kspace_static=static_path, tracking=track_path,
        tracking_format=tracking_format, cross_calibration=xcal_path, truth=truth_path,
        motion_file=motion_path, config=config_path, uncorrected_config=uncorrected_path,
        static_config=static_cfg_path, scenario=scenario, motion_profile=profile,
        readout_times_s=t_read, reference_time_s=float(t_ref), motion_patient=A,
        motion_logical=B, motion_device=A_dev, motion_patient_analytic=A_analytic,
        patient_from_device=X, logical_from_patient=S0, read_dir=geo.read,
        phase_dir=geo.phase, slice_dir=geo.slice, position=geo.position, recon_matrix=N,
        encoded_matrix=enc_matrix, recon_fov_mm=fov, encoded_fov_mm=enc_fov, voxel_size_mm=dv,
        affine_lps=aff, log_times_s=log.times_s, log_poses=log.poses, initial_marker_pose=P0,
        clock_offset_s=float(clock_offset_s), tick_s=float(tick_s), noise_sigma=sigma,
        phantom=objs, phantom_scale=scale, coils=coils, timings_s=timings,
    )
    say(f"simulate: done in {timings['total']:.1f} s")
    return result
