"""Simulated motion-corrupted acquisitions with analytic k-space (``mocorecon simulate``).

:func:`simulate` writes a complete data set into one folder: an ISMRMRD file of a moving
Shepp-Logan phantom (3D Cartesian GRE, or a 2D multi-slice stack), the same acquisition
without motion, a tracking log in a rotated and shifted device frame, the cross-calibration,
the ground-truth image as NIfTI, the ground-truth motion and ready-to-run YAML configs.

Independent of the engine
-------------------------
The physics here (rotations, quaternions, pose interpolation, the frame chain, Cartesian
k-space, the affine) is this package's own numpy code (:mod:`mocorecon.sim.numerics`) and the
closed-form phantom (:mod:`mocorecon.sim.phantom`); nothing is imported from ``geometry``,
``motion``, ``kspace``, ``operators`` or ``coils``. Only the file *writers* are shared.
Nothing is an inverse crime: the samples are the closed-form Fourier transform of the
ellipsoids multiplied by band-limited coils that stay fixed to the scanner while the object
moves.

Frames and conventions (DESIGN sections 1-4)
--------------------------------------------
- The motion is defined in the patient frame (LPS, mm): ``A(t)`` maps a point's position at
  the reference time ``t_ref`` to its position at ``t``; ``A(t_ref) = I``.
- Device (tracking) frame: ``X = patient_from_device``. Marker poses are
  ``P(t) = X^-1 A(t) X P0``, so ``A_dev = P(t) P(t_ref)^-1 = X^-1 A X``.
- Logical frame: ``B(t) = S0 A(t) S0^-1`` with ``S0 = [[M^T, -M^T p], [0, 1]]``. The phantom
  is defined in the reference-pose logical frame (of the slab, or of the stack's central
  slice), so the truth image is the rasterised phantom on the nominal recon grid.
- Clocks: scanner time = ``acquisition_time_stamp * tick``; log time + ``clock_offset`` =
  scanner time.
- The k-space is simulated with the motion obtained from the log as written (interpolated
  here with SLERP), so that it is exactly what a correct engine infers from the log.

2D stacks
---------
With ``dims=2`` each slice ``i`` is the plane ``z_i = (i - S//2) * spacing`` of the slab
frame; its object is the cross-section of the 3D phantom (ellipses, in closed form) and its
coils the 3D coils restricted to the plane. The motion is in-plane (a rotation about the
slice axis through an in-plane pivot, and an in-plane translation), readouts are interleaved
(line outer, slice inner).

Files written into ``outdir``
-----------------------------
``kspace.h5``, ``kspace_static.h5``
    ISMRMRD: moving and motion-free acquisitions (same noise realisation).
``motion.csv`` or ``motion.log``
    Tracking log (csv, or libXPACE with poses relative to the initial pose).
``xcal.txt``
    Cross-calibration ``X = patient_from_device`` (4x4 text matrix).
``truth.nii.gz`` (+ ``truth.json``)
    The phantom in its reference pose on the recon grid (DESIGN section 4 affine),
    band-limited to the grid's k-space (:func:`bandlimited_truth`): what an ideal coil-free
    reconstruction gives, so Gibbs ringing does not count as error.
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
from ..io.atomic import atomic_output, write_text_atomic
from ..io.ismrmrd import write_ismrmrd
from ..io.nifti import write_nifti
from ..io.rawdata import RawData
from ..io.tracking import write_cross_calibration, write_tracking_csv, write_tracking_xpace
from . import numerics as nm
from .phantom import CoilBasis, Ellipse, Ellipsoid, kspace_with_coils, shepp_logan_3d

__all__ = [
    "MOTION_PROFILES",
    "SCENARIOS",
    "SimulationResult",
    "patient_motion_profile",
    "simulate",
    "cross_section",
    "bandlimited_truth",
]

#: Geometry presets accepted by :func:`simulate`.
SCENARIOS = ("default", "paper")
#: Motion profiles accepted by :func:`simulate` and :func:`patient_motion_profile`.
MOTION_PROFILES = ("nod", "drift", "step", "random", "none", "two_positions", "moderate", "sudden", "inplane")

#: Tracking sample rate, Hz.
_LOG_RATE_HZ = 80.0
#: Log margin before the first and after the last readout, s.
_LOG_MARGIN_S = 1.0
#: Offset of the first log sample from a whole-margin start (log samples and readouts do
#: not coincide), s.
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
#: "moderate": pivot offset (60 mm posterior-inferior of the FOV centre), oblique axis.
_MODERATE_PIVOT_OFFSET_MM = 60.0 * np.array([0.0, 0.6, -0.8])
#: "sudden": duration of each move, s.
_SUDDEN_RAMP_S = 0.1
#: Samples of the k-space evaluated per chunk (bounds memory to ~100 MB).
_CHUNK_SAMPLES = 1 << 14
#: Noise readouts written before the imaging readouts.
_N_NOISE_READOUTS = 8
#: Imaging dwell time written to the file, us.
_DWELL_US = 5.0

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
#: ``device_from_patient`` of the magnet frame for head-first supine (DESIGN section 2).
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
        ``A`` per readout, patient frame (LPS, mm): the motion the k-space was simulated with.
    motion_logical : numpy.ndarray, shape (R, 4, 4), float64
        ``B = S0 A S0^-1`` per readout, logical frame of the slab (3D) or of each readout's
        slice (2D), mm.
    motion_device : numpy.ndarray, shape (R, 4, 4), float64
        ``A_dev = P P_ref^-1 = X^-1 A X`` per readout, device frame (mm).
    motion_patient_analytic : numpy.ndarray, shape (R, 4, 4), float64
        The analytic profile at the readout times.
    patient_from_device : numpy.ndarray, shape (4, 4), float64
        The cross-calibration ``X``.
    logical_from_patient : numpy.ndarray, shape (4, 4), float64
        The slice matrix ``S0`` of the slab (or of the central slice).
    read_dir, phase_dir, slice_dir : numpy.ndarray, shape (3,), float64
        Direction cosines, patient frame (LPS).
    position : numpy.ndarray, shape (3,), float64
        FOV centre, patient frame (LPS), mm.
    recon_matrix, encoded_matrix : numpy.ndarray, shape (3,), int64
        reconSpace and encodedSpace matrix sizes (read includes oversampling in the latter).
    recon_fov_mm, encoded_fov_mm, voxel_size_mm : numpy.ndarray, shape (3,), float64
        FOVs and recon voxel size, mm (2D: the third voxel size is the slice spacing).
    affine_lps : numpy.ndarray, shape (4, 4), float64
        Voxel index -> patient LPS (mm) of the recon grid (DESIGN section 4).
    log_times_s : numpy.ndarray, shape (N,), float64
        Log sample times on the log clock, s.
    log_poses : numpy.ndarray, shape (N, 4, 4), float64
        The poses as the log stores them (absolute for csv, relative to
        :attr:`initial_marker_pose` for xpace), device frame, mm.
    initial_marker_pose : numpy.ndarray, shape (4, 4), float64
        ``P0``: marker pose at the reference time, device frame, mm.
    clock_offset_s, tick_s : float
        Log time + clock offset = scanner time; time-stamp tick, s.
    noise_sigma : float
        Standard deviation of the complex k-space noise per sample (before the coil
        correlation gains), units of the stored k-space.
    phantom : list of Ellipsoid
        The object in its reference pose, logical frame, mm.
    phantom_scale : float
        Scale applied to ``shepp_logan_3d(fov)`` so that the moved object stays in the FOV.
    coils : CoilBasis
        Coil sensitivities, fixed to the scanner, logical frame (3D).
    truth_image : numpy.ndarray
        The truth as written to ``truth.nii.gz`` (read, phase, slice).
    dims : int
        3 (slab) or 2 (multi-slice stack).
    noise_covariance : numpy.ndarray, shape (C, C)
        Covariance of the k-space noise (units of the stored k-space squared).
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
    truth_image: np.ndarray | None = None
    dims: int = 3
    noise_covariance: np.ndarray | None = None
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
        if not len(self.motion_patient):
            return 0.0, 0.0
        ang = float(nm.rotation_angle_deg(self.motion_patient[:, :3, :3]).max())
        trans = float(np.linalg.norm(self.motion_patient[:, :3, 3], axis=-1).max())
        return ang, trans

    def summary(self) -> str:
        """Multi-line human-readable summary (for the CLI)."""
        rot, trans = self.max_motion()
        t = self.readout_times_s
        kind = "2D stack" if self.dims == 2 else "3D slab"
        lines = [
            f"simulated {self.scenario} scenario ({kind}), motion {self.motion_profile!r} in {self.outdir}",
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


def _smooth_ramp(x: np.ndarray) -> np.ndarray:
    """Raised-cosine ramp: 0 for x <= 0, 1 for x >= 1, C1-smooth in between."""
    return 0.5 * (1.0 - np.cos(np.pi * np.clip(x, 0.0, 1.0)))


# =========================================================================== motion profiles


def _sudden(t: np.ndarray, p: np.ndarray, scan_start_s: float, span: float, theta: float, tmax: float) -> np.ndarray:
    """Three sudden moves at 25, 50 and 75% of the scan, each ramping within 0.1 s to a new
    pose (rotations of 0.5, 0.75 and 1 times ``theta`` about oblique axes through the FOV
    centre; translations of 0.62, 0.81 and 1 times ``tmax``), then holding."""
    axes = [nm.unit(a) for a in ((0.6, 0.3, 0.74), (-0.4, 0.8, 0.45), (0.2, -0.5, 0.84))]
    dirs = [nm.unit(d) for d in ((0.3, -0.9, 0.3), (-0.7, 0.2, 0.68), (0.5, 0.5, -0.7))]
    rots = [np.eye(3)] + [nm.rotation_about(a, f * theta) for a, f in zip(axes, (0.5, 0.75, 1.0))]
    trans = [np.zeros(3)] + [f * tmax * d for d, f in zip(dirs, (0.62, 0.81, 1.0))]
    out = np.broadcast_to(np.eye(4), (t.size, 4, 4)).copy()
    for j, frac in enumerate((0.25, 0.5, 0.75)):
        t0 = scan_start_s + frac * span
        f = np.clip((t - t0) / _SUDDEN_RAMP_S, 0.0, 1.0)
        f = _smooth_ramp(f)
        sel = t >= t0
        if not sel.any():
            continue
        # geodesic from pose j to pose j + 1
        Rrel = rots[j].T @ rots[j + 1]
        q = nm.matrix_to_quat(Rrel)
        ang = 2 * math.atan2(np.linalg.norm(q[1:]), q[0])
        axis = q[1:] / max(np.linalg.norm(q[1:]), 1e-12)
        R = rots[j] @ nm.rotation_about(axis, f[sel] * ang)
        tr = (1 - f[sel])[:, None] * trans[j] + f[sel][:, None] * trans[j + 1]
        out[sel] = nm.about(R, p, tr)
    return out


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
    slice_dir: Any = (0.0, 0.0, 1.0),
) -> np.ndarray:
    """Analytic rigid motion ``A(t)`` in the patient frame.

    A point at ``r`` at the reference time is at ``A(t) r`` at time ``t``. Except for
    ``"two_positions"``, ``A = I`` up to the first readout (the reference time) and the scan
    fraction ``s = (t - scan_start) / (scan_end - scan_start)`` drives the motion.

    Parameters
    ----------
    profile : str
        ``"nod"``: rotation about the patient LR axis through a pivot 80 mm
        posterior-inferior of the FOV centre, rising smoothly (scan fraction 0.2 to 0.55) to
        ``max_rotation_deg``, plus ``max_translation_mm`` mostly along S.
        ``"moderate"``: a smooth rotation (scan fraction 0.1 to 0.7) to ``max_rotation_deg``
        about an oblique axis through a pivot 60 mm posterior-inferior of the FOV centre,
        with an oblique translation, to ``max_rotation_deg - 1`` degrees and
        ``max_translation_mm - 1`` mm, then at 0.85 a small step of 1 degree and 1 mm
        (at most a fifth of the maxima) to the maxima.
        ``"drift"``: all six parameters drift linearly to the maxima over the scan.
        ``"step"``: the end pose of ``"drift"``, reached in one jump at mid-scan.
        ``"random"``: a smooth random walk scaled to the maxima (deterministic per ``seed``).
        ``"sudden"``: three sudden moves (25, 50, 75% of the scan), each within 0.1 s.
        ``"inplane"``: rotation about ``slice_dir`` through a pivot 30 mm off-centre and an
        in-plane translation, rising smoothly (scan fraction 0.15 to 0.75) to the maxima
        (for 2D stacks: no through-plane motion).
        ``"none"``: identity.
        ``"two_positions"``: inter-scan motion: ``max_rotation_deg`` about
        ``(1, 1, 0)/sqrt(2)`` through the isocentre plus ``max_translation_mm`` on every
        axis, during the 1 s window ending 1 s before the first readout.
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
    slice_dir : array-like, shape (3,)
        Slice normal (``"inplane"`` only).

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
        R = nm.rotation_about((1.0, 0.0, 0.0), f * theta)
        shift = f[:, None] * tmax * nm.unit((0.1, -0.3, 0.95))
        return nm.about(R, p + _NOD_PIVOT_OFFSET_MM, shift)
    if profile == "moderate":
        step_deg = min(1.0, 0.2 * float(max_rotation_deg))
        step_mm = min(1.0, 0.2 * tmax)
        f = _smooth_ramp((s - 0.1) / 0.6)
        g = (s >= 0.85).astype(np.float64)
        axis, direction = nm.unit((0.35, -0.45, 0.82)), nm.unit((0.5, 0.6, -0.62))
        R = nm.rotation_about(axis, f * (theta - math.radians(step_deg)) + g * math.radians(step_deg))
        shift = (f * (tmax - step_mm) + g * step_mm)[:, None] * direction
        return nm.about(R, p + _MODERATE_PIVOT_OFFSET_MM, shift)
    if profile == "inplane":
        n = nm.unit(slice_dir)
        helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
        e1 = nm.unit(np.cross(n, helper))
        e2 = np.cross(n, e1)
        f = _smooth_ramp((s - 0.15) / 0.6)
        R = nm.rotation_about(n, f * theta)
        shift = f[:, None] * tmax * (0.8 * e1 + 0.6 * e2)
        return nm.about(R, p + 30.0 * e2, shift)
    drift_axis, drift_dir = nm.unit((0.5, -0.3, 0.8)), nm.unit((-0.4, 0.7, 0.6))
    if profile in ("drift", "step"):
        f = s if profile == "drift" else (t >= scan_start_s + 0.5 * span).astype(np.float64)
        return nm.about(nm.rotation_about(drift_axis, f * theta), p, f[:, None] * tmax * drift_dir)
    if profile == "sudden":
        return _sudden(t, p, float(scan_start_s), span, theta, tmax)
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
        return nm.about(nm.rotation_from_rotvec(vals[:, :3]), p, vals[:, 3:])
    if profile == "two_positions":
        move_end = float(scan_start_s) - _MOVE_END_BEFORE_SCAN_S
        f = _smooth_ramp((t - (move_end - _MOVE_S)) / _MOVE_S)
        R = nm.rotation_about(nm.unit((1.0, 1.0, 0.0)), f * theta)
        return nm.about(R, np.zeros(3), f[:, None] * tmax * np.ones(3))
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
    ``paper``: the seed paper's sagittal slab rotated by 15 degrees about the slice axis,
    centred at (19.3, 21.0, 10.0) mm: slice = L, phase = R_x(-15 deg) P (the sign of
    Siemens' dInPlaneRot = +15 deg), and read = slice x
    phase (~ H), so ``read x phase = -slice`` (left-handed, as in Siemens-converted ISMRMRD).
    """
    if scenario == "paper":
        slc = np.array([1.0, 0.0, 0.0])
        phase = nm.rotation_about((1.0, 0.0, 0.0), math.radians(-15.0)) @ np.array([0.0, 1.0, 0.0])
        read = np.cross(slc, phase)
        return _Geometry(read, phase, slc, np.array([19.3, 21.0, 10.0]))
    M = nm.rotation_about((1.0, 0.0, 0.0), math.radians(12.0)) @ nm.rotation_about((0.0, 0.0, 1.0),
                                                                                   math.radians(-17.0))
    return _Geometry(M[:, 0].copy(), M[:, 1].copy(), M[:, 2].copy(), np.array([14.0, -22.0, 31.0]))


def _device_frame(tracking_format: str) -> np.ndarray:
    """``X = patient_from_device`` of the simulated tracking system (4, 4)."""
    if tracking_format == "xpace":
        return nm.inv_rigid(_HFS_DEVICE_FROM_PATIENT)
    R = np.eye(3)
    for ax, deg in _X_ROTATION:
        axis = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}[ax]
        R = nm.rotation_about(axis, math.radians(deg)) @ R
    return nm.rigid(R, np.asarray(_X_TRANSLATION_MM))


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


def cross_section(objs: Sequence[Ellipsoid], z_mm: float) -> list[Ellipse]:
    """The 2D object in the plane ``u_slice = z_mm`` of the 3D logical frame: each ellipsoid's
    cross-section (an ellipse, in closed form), in that plane's (read, phase) coordinates."""
    out = []
    for o in objs:
        L = o.axes_matrix
        Q = np.linalg.inv(L @ L.T)  # (u - c)^T Q (u - c) <= 1
        c = np.asarray(o.center_mm)
        b = z_mm - c[2]
        Qww, Qwz, Qzz = Q[:2, :2], Q[:2, 2], Q[2, 2]
        shift = np.linalg.solve(Qww, Qwz)
        rho = 1.0 - b * b * (Qzz - Qwz @ shift)
        if rho <= 1e-9:
            continue
        centre = c[:2] - b * shift
        lam, V = np.linalg.eigh(Qww / rho)
        axes = 1.0 / np.sqrt(lam)
        out.append(Ellipse(centre, axes, math.atan2(V[1, 0], V[0, 0]), o.intensity))
    return out


def bandlimited_truth(objs: Sequence[Ellipse] | Sequence[Ellipsoid], matrix: Sequence[int],
                      voxel_mm: Sequence[float]) -> np.ndarray:
    """The object as an ideal coil-free reconstruction sees it: its closed-form k-space on the
    grid's Cartesian k-points (``k = 2 pi (i - N//2) / FOV``), inverse-DFT'd with the
    fftshift convention. Magnitude, intensity units, shape ``matrix``."""
    N = [int(n) for n in matrix]
    if not objs:
        return np.zeros(N)
    axes = [nm.cartesian_k(np.arange(n), n // 2, n * float(d)) for n, d in zip(N, voxel_mm)]
    kk = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(N))
    from .phantom import analytic_kspace

    y = analytic_kspace(torch.from_numpy(kk), list(objs)).numpy().reshape(N) / float(np.prod(voxel_mm))
    img = np.fft.fftshift(np.fft.ifftn(np.fft.ifftshift(y)))
    return np.abs(img)


def _plane_coils(coils: CoilBasis, z_mm: float) -> CoilBasis:
    """3D coils restricted to the plane ``u_slice = z_mm``: a 2D band-limited basis."""
    q = coils.frequencies
    a = coils.coefficients * torch.exp(1j * q[:, 2] * z_mm)[None]
    return CoilBasis(a, q[:, :2].clone())


# =========================================================================== writers


def _header_xml(scenario: str, tr_s: float, n_coils: int, seed: int, vendor: str, acceleration: int) -> str:
    import ismrmrd.xsd as x

    hdr = x.ismrmrdHeader(
        version=2,
        measurementInformation=x.measurementInformationType(
            protocolName=f"mocorecon-sim GRE ({scenario})",
            patientPosition=x.patientPositionType("HFS"),
        ),
        acquisitionSystemInformation=x.acquisitionSystemInformationType(
            systemVendor=vendor, systemModel="analytic phantom", systemFieldStrength_T=3.0,
            receiverChannels=n_coils,
        ),
        experimentalConditions=x.experimentalConditionsType(H1resonanceFrequency_Hz=127_740_000),
        sequenceParameters=x.sequenceParametersType(
            TR=[float(tr_s) * 1e3], TE=[min(5.0, 0.5 * float(tr_s) * 1e3)], flipAngle_deg=[15.0],
            sequence_type="Flash",
        ),
        userParameters=x.userParametersType(
            userParameterLong=[x.userParameterLongType(name="mocorecon_seed", value=int(seed)),
                               x.userParameterLongType(name="mocorecon_acceleration", value=int(acceleration))],
            userParameterString=[x.userParameterStringType(name="mocorecon_scenario", value=scenario)],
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
    q = nm.matrix_to_quat(poses[:, :3, :3])
    flip = rng.random(q.shape[0]) < _FLIP_FRACTION
    if q.shape[0] > 1 and not flip.any():
        flip[q.shape[0] // 2] = True
    q = np.where(flip[:, None], -q, q)
    return q, poses[:, :3, 3].copy()


def _resolve(value: Any, key: str, scenario: str) -> Any:
    return _SCENARIO_DEFAULTS[scenario][key] if value is None else value


def _noise_covariance(nc: int, correlation: float, gain_spread: float, rng: np.random.Generator) -> np.ndarray:
    """Coil noise covariance (unit mean variance): neighbour correlation ``correlation^|i-j|``
    and per-coil gains ``1 + gain_spread * U(-1, 1)`` (unequal variances)."""
    idx = np.arange(nc)
    corr = float(correlation) ** np.abs(idx[:, None] - idx[None, :])
    gains = 1.0 + float(gain_spread) * rng.uniform(-1.0, 1.0, nc)
    return corr * np.outer(gains, gains)


# =========================================================================== main entry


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
    dims: int = 3,
    slice_gap_mm: float = 0.0,
    noise_correlation: float = 0.2,
    noise_gain_spread: float = 0.15,
    noise_dwell_ratio: float = 1.0,
    scale: float = 1.0,
    acceleration: int = 1,
    acs_lines: int = 24,
    coil_order: int = 1,
    noise_readouts: bool = True,
    trajectory: str = "cartesian",
    progress: Callable[[str], None] | None = None,
) -> SimulationResult:
    """Write a simulated motion-corrupted GRE data set with its ground truth.

    Parameters
    ----------
    outdir : str or os.PathLike
        Output folder (created if missing). Every file is written atomically.
    scenario : {"default", "paper"}
        ``"default"``: transverse-oblique slab (12 and -17 degrees about LR and SI), centre
        (14, -22, 31) mm, FOV 240 x 240 x 160 mm, 48 x 48 x 32 (5 mm), a "nod".
        ``"paper"``: the seed paper's phantom experiment: sagittal slab rotated 15 degrees
        about the slice axis at (19.3, 21.0, 10.0) mm (left-handed read/phase/slice), FOV
        240 x 240 x 200 mm, 48 x 48 x 40 (5 mm instead of the paper's 2 mm; pass
        ``matrix=(120, 120, 100)`` for 2 mm), inter-scan motion of 60 degrees about
        (1, 1, 0)/sqrt(2) plus 10 mm on every axis; the configs set ``reference_time``.
    matrix : sequence of 3 int, optional
        Recon matrix (read, phase, slice); for ``dims=2`` the third entry is the number of
        slices. Default from the scenario.
    fov_mm : sequence of 3 float, optional
        Recon FOV (read, phase, slice), mm; for ``dims=2`` the third entry is the slice
        thickness. Default from the scenario.
    n_coils : int
        Receive channels (scanner-fixed ``CoilBasis.birdcage_like``).
    oversampling : int
        Readout oversampling factor (encoded matrix and FOV along read).
    tr_s : float
        Time between readouts, s (3D: partition loop outside, line loop inside; 2D: line
        loop outside, slice loop inside).
    motion : str, optional
        One of :data:`MOTION_PROFILES`; default ``"nod"`` (default scenario) or
        ``"two_positions"`` (paper).
    max_rotation_deg, max_translation_mm : float, optional
        Motion amplitudes; default 4 deg / 4 mm (default scenario) or 60 deg / 10 mm (paper).
    tracking_format : {"csv", "xpace"}
        ``"csv"``: absolute marker poses in a camera frame rotated by 20-40 degrees and
        shifted by about 110 mm. ``"xpace"``: libXPACE poses relative to the initial pose, in
        scanner (magnet) coordinates (``X`` = the HFS transform ``diag(1, -1, -1)``).
        Either way ``xcal.txt`` holds ``X`` and the configs name it.
    clock_offset_s : float
        Log time + clock offset = scanner time, s.
    tick_s : float
        Time-stamp tick, s.
    scan_start_s : float
        Scanner time of the first readout, s.
    noise_level : float
        Standard deviation of the complex Gaussian k-space noise relative to the largest
        coil's k-space-centre magnitude (0: no noise and no noise readouts).
    seed : int
        Seed of the coil phases, the noise, the quaternion sign flips and ``"random"``.
    vendor : str
        ``systemVendor``. A name containing ``SIEMENS`` stores the conjugated samples (the
        Siemens Fourier sign, DESIGN section 5).
    dims : {2, 3}
        3D slab, or a 2D multi-slice stack (see the module notes).
    slice_gap_mm : float
        2D: gap between slices (the spacing is thickness + gap).
    noise_correlation, noise_gain_spread : float
        Coil noise: neighbour correlation ``rho^|i-j|`` and per-coil standard-deviation
        gains ``1 + spread * U(-1, 1)``.
    noise_dwell_ratio : float
        Noise readouts' dwell time over the imaging dwell time (their per-sample variance
        is divided by it, as for a narrower bandwidth).
    scale : float
        Factor on every stored sample (k-space and noise readouts): files at another scale.
    acceleration : int
        Undersampling factor along phase (e1); the central ``acs_lines`` lines are fully
        sampled: those on the undersampling grid are flagged calibration-and-imaging, the
        others calibration-only (as ISMRMRD's generator does).
    acs_lines : int
        Width of the fully sampled calibration region (with ``acceleration > 1``).
    coil_order : int
        Highest harmonic of the coil maps.
    noise_readouts : bool
        Write noise readouts (``ACQ_IS_NOISE_MEASUREMENT``) before the imaging readouts.
    trajectory : {"cartesian", "radial"}
        ``radial`` (3D only): a golden-angle kooshball of ``round(pi/2 N^2)`` full spokes
        (the 3D golden means of Chan et al. 2009), ``2 N`` samples per spoke (twice
        oversampled along the spoke), one spoke per TR, stored with its ``traj`` in cycles per
        FOV (``|traj| <= N/2``); encoded and recon FOV equal (``oversampling`` is ignored).
    progress : callable, optional
        Called with one status line per stage.

    Returns
    -------
    SimulationResult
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
        raise ConfigError(f"simulate: unknown motion profile {profile!r} (valid: {', '.join(MOTION_PROFILES)})")
    if dims not in (2, 3):
        raise ConfigError(f"simulate: dims must be 2 or 3, got {dims}")
    N = np.asarray(_resolve(matrix, "matrix", scenario), dtype=np.int64).reshape(-1)
    fov = np.asarray(_resolve(fov_mm, "fov_mm", scenario), dtype=np.float64).reshape(-1)
    if N.shape != (3,) or np.any(N[:2] < 2) or N[2] < (1 if dims == 2 else 2):
        raise ConfigError(f"simulate: matrix must be 3 sizes >= 2, got {N.tolist()}")
    if fov.shape != (3,) or np.any(fov <= 0):
        raise ConfigError(f"simulate: fov_mm must be 3 positive lengths, got {fov.tolist()}")
    if int(oversampling) != oversampling or oversampling < 1:
        raise ConfigError(f"simulate: oversampling must be a positive integer, got {oversampling}")
    if n_coils < 1:
        raise ConfigError(f"simulate: n_coils must be >= 1, got {n_coils}")
    if not (tr_s > 0 and tick_s > 0 and noise_level >= 0 and scale > 0 and noise_dwell_ratio > 0):
        raise ConfigError("simulate: tr_s, tick_s, scale and noise_dwell_ratio must be positive and noise_level >= 0")
    if int(acceleration) < 1:
        raise ConfigError(f"simulate: acceleration must be >= 1, got {acceleration}")
    if trajectory not in ("cartesian", "radial"):
        raise ConfigError(f"simulate: trajectory must be 'cartesian' or 'radial', got {trajectory!r}")
    radial = trajectory == "radial"
    if radial and (dims != 3 or int(acceleration) != 1):
        raise ConfigError("simulate: trajectory 'radial' is a 3D kooshball (dims 3, no acceleration)")
    if radial:
        oversampling = 1
    rot_deg = float(_resolve(max_rotation_deg, "max_rotation_deg", scenario))
    trans_mm = float(_resolve(max_translation_mm, "max_translation_mm", scenario))
    oversampling = int(oversampling)
    R_acc = int(acceleration)
    out = Path(os.fspath(outdir))
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 2024]))

    # ---------------------------------------------------------------- geometry and timing
    geo = _geometry(scenario)
    S0 = nm.slice_matrix(geo.read, geo.phase, geo.slice, geo.position)
    n_slices = int(N[2]) if dims == 2 else 1
    spacing = float(fov[2] + slice_gap_mm) if dims == 2 else 0.0
    dv = fov / N if dims == 3 else np.array([fov[0] / N[0], fov[1] / N[1], spacing])
    enc_matrix = (N * np.array([oversampling, 1, 1])) if dims == 3 else np.array([N[0] * oversampling, N[1], 1])
    enc_fov = fov * np.array([oversampling, 1, 1])
    recon_matrix_hdr = N if dims == 3 else np.array([N[0], N[1], 1])
    n_samples = int(enc_matrix[0]) * (2 if radial else 1)
    center_sample = n_samples // 2
    center_e1, center_e2 = int(N[1] // 2), int(N[2] // 2) if dims == 3 else 0
    lines = np.arange(N[1])
    acs = np.abs(lines - center_e1) < (acs_lines / 2.0) if R_acc > 1 else np.ones(N[1], bool)
    on_grid = ((lines - center_e1) % R_acc) == 0
    keep_lines = lines[on_grid | acs]
    if dims == 3:
        e2_grid, e1_grid = np.meshgrid(np.arange(N[2]), keep_lines, indexing="ij")  # e2 outer, e1 inner
        e1, e2 = e1_grid.reshape(-1), e2_grid.reshape(-1)
        slc = np.zeros_like(e1)
    else:
        e1_grid, s_grid = np.meshgrid(keep_lines, np.arange(n_slices), indexing="ij")  # line outer, slice inner
        e1, slc = e1_grid.reshape(-1), s_grid.reshape(-1)
        e2 = np.zeros_like(e1)
    if radial:  # golden-angle kooshball: one full spoke per readout
        n_spokes = int(round(math.pi / 2 * int(N[0]) ** 2))
        e1, e2, slc = np.arange(n_spokes), np.zeros(n_spokes, np.int64), np.zeros(n_spokes, np.int64)
        center_e1 = center_e2 = 0
    cal_only = ~(((e1 - center_e1) % R_acc) == 0)  # ACS lines off the undersampling grid
    n_read = e1.size
    stamps = np.round((scan_start_s + np.arange(n_read) * tr_s) / tick_s)
    t_read = stamps * tick_s
    t_first, t_last = float(t_read[0]), float(t_read[-1])
    if profile == "two_positions":
        t_ref = t_first - _MOVE_END_BEFORE_SCAN_S - _MOVE_S - _REF_BEFORE_MOVE_S
        log_start = t_ref - _LOG_MARGIN_S
    else:
        t_ref = t_first
        log_start = t_first - _LOG_MARGIN_S
    log_end = t_last + _LOG_MARGIN_S
    say(f"simulate: {scenario} scenario ({dims}D), {_fmt3(N, 'd')} at {_fmt3(dv)} mm, {n_read} readouts "
        f"(TR {tr_s * 1e3:g} ms, {t_last - t_first + tr_s:.2f} s), motion {profile!r}")

    # ---------------------------------------------------------------- tracking log
    t0 = time.perf_counter()
    X = _device_frame(tracking_format)
    X_inv = nm.inv_rigid(X)
    P0 = nm.rigid(nm.rotation_about(_P0_AXIS, math.radians(_P0_ANGLE_DEG)), np.asarray(_P0_TRANSLATION_MM))
    step_us = int(round(1e6 / _LOG_RATE_HZ))
    first_us = int(round((log_start - clock_offset_s + _LOG_PHASE_S) * 1e6))
    n_log = int(math.ceil((log_end - log_start) * 1e6 / step_us)) + 1
    log_us = first_us + step_us * np.arange(n_log, dtype=np.int64)
    log_times = log_us / 1e6
    profile_kw = dict(scan_start_s=t_first, scan_end_s=t_last, fov_centre_mm=geo.position,
                      max_rotation_deg=rot_deg, max_translation_mm=trans_mm, seed=seed, slice_dir=geo.slice)
    A_log = patient_motion_profile(profile, log_times + clock_offset_s, **profile_kw)
    A_dev_log = X_inv @ A_log @ X
    if tracking_format == "xpace":
        track_path = out / "motion.log"
        written = A_dev_log  # relative to the initial pose P0: P P0^-1
        q, tr = _log_quaternions(written, rng)
        qi = nm.matrix_to_quat(P0[:3, :3])
        write_tracking_xpace(track_path, log_times, q, tr, initial_pose_q=qi, initial_pose_t=P0[:3, 3])
    else:
        track_path = out / "motion.csv"
        written = A_dev_log @ P0  # absolute marker poses P = X^-1 A X P0
        q, tr = _log_quaternions(written, rng)
        write_tracking_csv(track_path, log_times, q, tr)
    xcal_path = out / "xcal.txt"
    write_cross_calibration(xcal_path, X)

    # ground truth from the log samples as written (SLERP here, the simulator's own)
    query = np.concatenate([[t_ref], t_read]) - clock_offset_s
    P_q = nm.slerp_poses(log_times, q, tr, query)
    A_dev = P_q[1:] @ nm.inv_rigid(P_q[0])
    A = X @ A_dev @ X_inv
    S0_inv = nm.inv_rigid(S0)
    B_slab = S0 @ A @ S0_inv  # slab frame (3D) / central-slice frame (2D, in-plane motion)
    A_analytic = patient_motion_profile(profile, t_read, **profile_kw)
    t0 = lap("tracking", t0)

    # ---------------------------------------------------------------- phantom and coils
    extent = fov if dims == 3 else np.array([fov[0], fov[1], max(spacing * n_slices, fov[0] * 0.6)])
    enc_extent = extent * np.array([oversampling, 1, 1])
    ph_scale = _phantom_fit_scale(shepp_logan_3d(extent), B_slab, extent / 2, enc_extent / 2, dv)
    objs = shepp_logan_3d(ph_scale * extent)
    coils = CoilBasis.birdcage_like(int(n_coils), extent, 3, int(seed), order=int(coil_order))
    dV = float(np.prod(dv[:3])) if dims == 3 else float(dv[0] * dv[1])
    nc = int(n_coils)

    # k-space positions (rad/mm), own formula
    traj = None
    if radial:
        n = np.arange(n_read)
        phi1, phi2 = 0.4656, 0.6823  # 3D golden means
        cz = np.modf(n * phi1)[0]
        az = 2 * math.pi * np.modf(n * phi2)[0]
        sz = np.sqrt(1 - cz**2)
        direction = np.stack([sz * np.cos(az), sz * np.sin(az), cz], axis=1)  # (R, 3)
        radius = (np.arange(n_samples) - center_sample) / 2.0  # cycles per FOV, |r| <= N/2
        traj = direction[:, None, :] * radius[None, :, None] * (np.asarray(N) / N[0])[None, None, :]
        k = 2 * math.pi * traj / enc_fov[None, None, :]
    ro = nm.cartesian_k(np.arange(n_samples), center_sample, enc_fov[0])
    k1 = nm.cartesian_k(e1, center_e1, enc_fov[1])
    if radial:
        pass
    elif dims == 3:
        k2 = nm.cartesian_k(e2, center_e2, enc_fov[2])
        k = np.stack(np.broadcast_arrays(ro[None, :], k1[:, None], k2[:, None]), axis=-1)  # (R, S, 3)
    else:
        k = np.stack(np.broadcast_arrays(ro[None, :], k1[:, None]), axis=-1)  # (R, S, 2)

    z_slices = (np.arange(n_slices) - n_slices // 2) * spacing
    objs_2d = [cross_section(objs, float(z)) for z in z_slices] if dims == 2 else []
    coils_2d = [_plane_coils(coils, float(z)) for z in z_slices] if dims == 2 else []
    moving = not np.allclose(B_slab, np.eye(4), rtol=0.0, atol=1e-12)

    def signal(sl: slice, with_motion: bool) -> np.ndarray:
        """(r, C, S) closed-form samples of readouts ``sl``."""
        kt = torch.from_numpy(np.ascontiguousarray(k[sl]))
        if dims == 3:
            mot = torch.from_numpy(np.ascontiguousarray(B_slab[sl]))[:, None] if with_motion else None
            s = kspace_with_coils(kt, objs, coils, motion=mot, coils_fixed_to="scanner")
            return s.permute(1, 0, 2).numpy() / dV
        outc = np.zeros((kt.shape[0], nc, n_samples), dtype=np.complex128)
        rows = np.arange(n_read)[sl]
        for i in np.unique(slc[rows]):
            sel = slc[rows] == i
            if not objs_2d[i]:
                continue
            B2 = B_slab[rows[sel]][:, [0, 1, 3]][:, :, [0, 1, 3]]  # in-plane part (exact: in-plane motion)
            mot = torch.from_numpy(np.ascontiguousarray(B2))[:, None] if with_motion else None
            s = kspace_with_coils(kt[torch.from_numpy(sel)], objs_2d[i], coils_2d[i], motion=mot,
                                  coils_fixed_to="scanner")
            outc[sel] = s.permute(1, 0, 2).numpy() / dV
        return outc

    # noise: complex Gaussian with the given coil covariance
    centre = np.zeros((1, 3 if dims == 3 else 2))
    if dims == 3:
        s0 = kspace_with_coils(torch.from_numpy(centre), objs, coils).abs().numpy() / dV
    else:
        mid = n_slices // 2
        s0 = kspace_with_coils(torch.from_numpy(centre), objs_2d[mid], coils_2d[mid]).abs().numpy() / dV
    sigma = float(noise_level) * float(s0.max())
    psi = _noise_covariance(nc, noise_correlation, noise_gain_spread, rng)
    chol = np.linalg.cholesky(psi)

    def noise(shape: tuple[int, ...], var_scale: float = 1.0) -> np.ndarray:
        z = rng.standard_normal((*shape, nc)) + 1j * rng.standard_normal((*shape, nc))
        return sigma * math.sqrt(var_scale) / math.sqrt(2.0) * (z @ chol.T)

    say("simulate: analytic k-space" + (" with and without motion" if moving else ""))
    k_static = np.empty((n_read, nc, n_samples), dtype=np.complex64)
    k_moving = np.empty_like(k_static) if moving else k_static
    step = max(1, _CHUNK_SAMPLES // n_samples)
    t_static = 0.0
    for r0 in range(0, n_read, step):
        sl = slice(r0, r0 + step)
        tc = time.perf_counter()
        s_static = signal(sl, False)
        t_static += time.perf_counter() - tc
        n_img = np.moveaxis(noise((s_static.shape[0], n_samples)), -1, 1) if sigma > 0 else 0.0
        k_static[sl] = scale * (s_static + n_img)
        if moving:
            k_moving[sl] = scale * (signal(sl, True) + n_img)
    noise_data = (scale * noise((_N_NOISE_READOUTS * n_samples,), 1.0 / noise_dwell_ratio)).astype(
        np.complex64) if (sigma > 0 and noise_readouts) else None
    timings["kspace_static"] = t_static
    t0 = lap("kspace_moving", t0)
    timings["kspace_moving"] -= t_static

    # ---------------------------------------------------------------- ISMRMRD
    siemens = "siemens" in vendor.lower()
    header = _header_xml(scenario, tr_s, nc, int(seed), vendor, R_acc)
    img = ~cal_only
    flag_bits = np.zeros(n_read, dtype=np.uint64)
    if R_acc > 1:
        acs_rows = acs[e1] & img
        flag_bits[acs_rows] = np.uint64(1 << 20)  # ACQ_IS_PARALLEL_CALIBRATION_AND_IMAGING (bit 21)
    pos = geo.position[None] + z_slices[slc][:, None] * geo.slice[None]

    def raw(data: np.ndarray) -> RawData:
        calib = data[cal_only] if cal_only.any() else None
        return RawData(
            kspace=data[img], e1=e1[img], e2=e2[img], slice=slc[img], time_s=t_read[img],
            center_sample=np.full(int(img.sum()), center_sample), read_dir=geo.read,
            phase_dir=geo.phase, slice_dir=geo.slice, position=pos[img],
            encoded_matrix=enc_matrix, encoded_fov_mm=enc_fov, recon_matrix=recon_matrix_hdr, recon_fov_mm=fov,
            center_e1=center_e1, center_e2=center_e2, noise=noise_data,
            flags=flag_bits[img] if R_acc > 1 else None,
            calib_kspace=calib, calib_e1=e1[cal_only] if calib is not None else None,
            calib_e2=e2[cal_only] if calib is not None else None,
            calib_slice=slc[cal_only] if calib is not None else None,
            calib_time_s=t_read[cal_only] if calib is not None else None,
            e1_limits=(0, int(n_read - 1 if radial else N[1] - 1)),
            e2_limits=(0, 0 if (radial or dims == 2) else int(N[2]) - 1),
            slice_limits=(0, n_slices - 1), traj=traj[img].astype(np.float32) if radial else None,
            vendor=vendor, patient_position="HFS", trajectory=trajectory,
            kspace_sign="conjugate" if siemens else "ismrmrd", tick_s=tick_s, header_xml=header,
            sample_time_us=_DWELL_US, noise_sample_time_us=_DWELL_US * noise_dwell_ratio,
        )

    kspace_path = write_ismrmrd(out / "kspace.h5", raw(k_moving))
    static_path = write_ismrmrd(out / "kspace_static.h5", raw(k_static))
    t0 = lap("ismrmrd", t0)

    # ---------------------------------------------------------------- truth, motion, configs
    if dims == 3:
        aff = nm.affine_lps(geo.read, geo.phase, geo.slice, geo.position, dv, N)
        truth = bandlimited_truth(objs, N, dv)
    else:
        aff = nm.affine_lps(geo.read, geo.phase, geo.slice, geo.position, dv, np.array([N[0], N[1], n_slices]))
        planes = [bandlimited_truth(o, (int(N[0]), int(N[1])), (float(dv[0]), float(dv[1]))) for o in objs_2d]
        truth = np.stack(planes, axis=2)
    truth_path = write_nifti(out / "truth.nii.gz", truth, affine_lps=aff, sidecar={
        "description": "analytic Shepp-Logan phantom in its reference pose, band-limited to the recon grid's "
                       "k-space (mocorecon simulate)",
        "scenario": scenario, "motion_profile": profile, "phantom_scale": ph_scale,
        "reference_time_s": t_ref, "dims": dims,
    })
    motion_path = out / "motion_truth.npz"
    B_out = B_slab if dims == 3 else np.stack([nm.slice_matrix(geo.read, geo.phase, geo.slice, pos[r]) @ A[r]
                                               @ nm.inv_rigid(nm.slice_matrix(geo.read, geo.phase, geo.slice,
                                                                              pos[r])) for r in range(n_read)])
    _write_npz(motion_path, readout_times_s=t_read, reference_time_s=np.float64(t_ref),
               motion_patient=A, motion_logical=B_out, motion_device=A_dev,
               motion_patient_analytic=A_analytic, patient_from_device=X,
               logical_from_patient=S0, affine_lps=aff, e1=e1, e2=e2, slice=slc, calibration_only=cal_only)

    # lambda: the default (auto: by trajectory)
    common: dict[str, Any] = {"tick": float(tick_s), "iterations": 15}
    recon_cfg: dict[str, Any] = {
        "kspace": kspace_path.name, "tracking": track_path.name,
        "tracking_format": tracking_format, "cross_calibration": xcal_path.name,
        "clock_offset": float(clock_offset_s), "tick": float(tick_s), "output": "recon.nii.gz",
        "iterations": 15,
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
        readout_times_s=t_read[img], reference_time_s=float(t_ref), motion_patient=A[img],
        motion_logical=B_out[img], motion_device=A_dev[img], motion_patient_analytic=A_analytic[img],
        patient_from_device=X, logical_from_patient=S0, read_dir=geo.read,
        phase_dir=geo.phase, slice_dir=geo.slice, position=geo.position, recon_matrix=N,
        encoded_matrix=enc_matrix, recon_fov_mm=fov, encoded_fov_mm=enc_fov, voxel_size_mm=dv,
        affine_lps=aff, log_times_s=log_times, log_poses=written, initial_marker_pose=P0,
        clock_offset_s=float(clock_offset_s), tick_s=float(tick_s), noise_sigma=sigma * scale,
        phantom=objs, phantom_scale=ph_scale, coils=coils, truth_image=truth, dims=dims,
        noise_covariance=(sigma * scale) ** 2 * psi, timings_s=timings,
    )
    say(f"simulate: done in {timings['total']:.1f} s")
    return result
