"""Refine the calibration from the data: clock offset and cross-calibration by autograd.

Everything rests on the cross-calibration ``X`` (paper Eqs. 3-5) and on matching the
tracker's clock to the readouts. Because the model is differentiable end to end (pose
interpolation -> frame chain -> augmented k-space -> NUFFT -> residual), both can be
estimated from the k-space itself: :func:`refine_calibration` minimises the data-consistency
residual ``||E(theta) x - y||^2`` over the image ``x`` and

    theta = (clock-offset correction dt [s], rotation vector of dX [rad], translation of dX [mm]),
    X <- dX X,

alternating CG steps on ``x`` (Toeplitz normal operator) with quasi-Newton steps on
``theta`` (Gauss-Newton, BFGS-corrected; gradients through the rotated trajectory and the
phase; the NUFFT's derivative in its sample positions is
:func:`mocorecon.operators.nufft.nufft_forward`).

- **Coil model**: one set of maps, or one per motion state (``coil_poses``): then every
  readout takes the maps of the state nearest to its motion at the current theta (the
  assignment follows the clock and X; the maps themselves are held).
- **Coarse to fine**: a grid of twice the voxel size (the central k-space) first, then the
  full grid. The residual is not convex in the clock offset (a move lasting 0.1 s makes
  bumps of that width), so the clock is first scanned over its bounds on the coarse grid (in
  80 ms steps, then 40 ms and 20 ms ones beside the three best local minima so far: measured,
  the same candidates as 20 ms steps throughout, in half the time) and its three best local minima,
  plus up to 5 points of a plateau the coarse grid cannot resolve (:func:`clock_candidates`; and
  where the basin around the scan's lowest point, within 1% of its range, spans more than a step,
  :func:`basin_span`, every step across it and one beside it, which compete when the full grid
  resolves the basin; the coarse steps then hold the clock),
  judged on the full grid (each at the scan's parabolic minimum beside it, with the dominant
  state's maps for every readout: ``x`` fitted once to the readouts that no candidate moves, then
  each candidate's residual of the others at that ``x``, :func:`_anchored_scan`; under continuous
  motion, 5 CG iterations from zero per candidate); the local (variable projection:
  ``x`` re-solved at every ``theta``, warm-started, 4 CG iterations per trial) refinement of
  all parameters follows: 3 steps on the coarse grid in the clock and X's rotation only (its
  minimum in X's translation is biased: measured, with it X ends 4-5x farther from the truth
  at 48^3 and 64^3), then 4 on the full grid in all the identifiable directions. The steps
  are Gauss-Newton with the curvature at fixed ``x`` (``2 Re J^H J``, ``J`` the prediction's
  Jacobian, :meth:`_Problem.jacobian`), corrected by BFGS updates from the projected gradients
  (the fixed-``x`` curvature overstates the projected problem's, so plain steps fall short).
- **A clock the coarse grid cannot see**: a small change of the clock moves only the readouts
  acquired during the moves; where those all lie outside the coarse grid's central k-space, the
  clock's curvature there is 0 at the start (measured at 96^3 on the validation case: the clock
  was left 100 ms off). If a clock within the bounds moves training readouts by a tenth of a
  voxel all the same, the scan runs on the full grid instead, without a fit per clock
  (:func:`_anchored_scan`: ``x`` fitted once to the readouts that no clock of the scan moves,
  then the others' residual at that ``x``); its candidates are judged as above and the clock's
  identifiability is checked on the full grid at the choice (:func:`_clock_on_full_grid`; the
  sidecar's ``clock_search.full_grid_std_units`` and an ``identifiable`` entry with ``grid:
  full``), or the clock is left at its start. The coarse steps leave that clock alone. Under
  continuous motion every readout moves with the clock and none is left to fit ``x`` to: with
  fewer than half of the training readouts unmoved, the coarse grid's scan runs as usual
  (``clock_search.scan_grid``; measured on the outside data's slow drift: the clock 289 ms off
  before, 3 ms after).
- **Samples inside the grid**: each stage fits the samples whose positions at its start lie
  inside the grid's k-space box, with 2% slack (:meth:`_Problem.in_band`; the recon keeps those
  inside the box); the clock candidates, those inside at every candidate; the held-out check,
  those inside both before and after. The grid cannot represent the others; clamped onto the
  box's edge instead, they pulled X's rotation 1.18 deg off on the validation case at 32^3
  (now 0.36 deg, 4% of the samples left out; docs/refinement.md, "The samples outside the grid").
- **Solve box**: ``x`` lives on the bounding box of the maps' support (where the image can be
  non-zero; :mod:`mocorecon.operators.support`), as in the plain recon.
- **Coil compression**: the data and the maps take one SVD coil transform keeping
  ``coil_energy`` (95%) of the data's energy (6 -> 4 coils on the validation case: 1.4x faster,
  the same image; 90%, 3 coils, measured to lose the clock).
- **Identifiability**: the curvature (Gauss-Newton, from the prediction's Jacobian) is
  computed at the start; only its directions that the data determine to better than
  ``identifiable_std`` (0.35 deg / 0.35 mm / 3.5 ms) are refined, the others stay at their start.
  That curvature is at fixed ``x``; the projected residual's (``x`` re-solved at every theta,
  :meth:`_Problem.reduced_curvature`) is lower, so each direction's uncertainty with ``x``
  free is larger (2.1-7.6x on the validation cases at 32^3 and 48^3): the sidecar reports both
  (``std_units``, ``std_projected_units``). Both come from the residual's scatter alone, not
  the model's error: measured, X ends several of them off (README, "Calibration
  refinement"). Selecting by the projected one was measured to drop the clock of a nod
  (clock alone, 60 ms off, recovered within 10 ms with the fixed-x selection) and, at 48^3,
  to send the first coarse step from the scan's best clock into the next basin (-120 to -208
  ms for a true -100 ms).
  (A translation of ``X`` enters the motion only through ``(I - R) t``; without motion nothing
  is identifiable.) A direction is also left at its start when no change along it within the
  bounds moves at least 2 held-out readouts by a tenth of a voxel (:func:`_held_out_reach`):
  no held-out readout would show it directly (measured on the outside data: a direction without
  them ran X to its bounds). The sidecar reports the directions and their
  uncertainty (``identifiable``), and the ones left (``not_identifiable``).
- **Safeguards**: every 10th readout is held out; the refined theta is accepted only if it
  lowers the held-out residual significantly: a paired test on the log of the ratio of each
  held-out readout's residuals (mean over its standard error, ``z > held_out_z = 3``), over
  the held-out readouts whose motion the change moves by a tenth of a voxel (a clock fix moves
  only those near the moves) or over every one (the image fitted at a better theta predicts
  the unmoved ones better too): either set may pass (the first needs 2 readouts), each with
  ``x`` fitted by CG to a relative
  residual of :data:`_HELD_OUT_TOLERANCE` (at most :data:`_HELD_OUT_ITERATIONS`). When neither
  passes but z exceeds :data:`_MORE_FOLDS_Z` (2), four folds (other offsets of every 10th
  readout) are pooled and tested once more, at z > 3.5 (:func:`_held_out_test`; small scans). Bounds:
  +-5 deg and +-5 mm on ``dX``, +-0.5 s on the clock. A refined X with any parameter within
  95% of its bound goes back to its start (likewise the clock), and the rest is tested alone (``residual.at_bound``,
  ``reset_to_start``, ``path_result``): the box stopped a path, the data found no minimum there
  (measured on the outside data, from X 3 deg off: X ran to 5 deg on one axis, 6.1 deg from the
  truth, and the test, carried by the clock's genuine fix, accepted it; the image got worse).
  Widen the bounds if the calibration may be that far off.
- **Stop**: when theta changes by less than 0.01 deg / 0.01 mm / 0.1 ms, or after
  ``outer_iterations``.
- **Maps estimated jointly** (opt-in, ``coil_maps`` in ``refine``; slow): after the steps
  above, the model's maps become scanner-fixed polynomials (:class:`_PolynomialMaps`, order 4,
  35 terms a coil) fitted by least squares jointly with ``x`` and posed at each motion state's
  pose at theta (the states follow theta), alternated with exact variable-projection
  Gauss-Newton steps (:func:`_joint_steps`; each trial's ``x`` from its linear response to the
  step) on the samples inside 90% of the grid's box. Its result replaces the steps' only if it
  predicts the held-out readouts significantly better, each with the maps fitted at it
  (:func:`_paired_z`), and lies on no bound; the held-out check against the start follows as
  above. Measured (docs/refinement.md, "Maps estimated jointly"): X within 0.5 deg at 32^3, 48^3 and 64^3
  (0.22 / 0.14 / 0.45; the 64^3 image then meets its target) and on 5 of 7 simulator seeds at
  32^3 (the steps alone: 2 of 7), at 13-23x the time of a plain recon.
"""

from __future__ import annotations

import copy
import math
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from torch import Tensor

from .coils.compression import svd_compression
from .coils.resample import upsample_centered
from .geometry.rotations import axis_angle_to_matrix
from .kspace.augmented import AugmentedKspace, augment_kspace, grid_box_mask
from .motion.interpolation import PoseLog
from .motion.states import pose_features
from .operators.encoding import EncodingOperator
from .operators.nufft import nufft_forward, position_derivative_images, resolve_backend
from .operators.preconditioner import circulant_preconditioner
from .operators.support import box_of_maps
from .options import REFINABLE
from .solvers.cg import cg

__all__ = ["RefinementResult", "clock_candidates", "basin_span", "refine_calibration", "REFINABLE"]

#: theta's scaling: one unit is 10 ms, 1 deg or 1 mm.
_SCALE = np.array([0.01] + [math.radians(1.0)] * 3 + [1.0] * 3)
#: The held-out test's set of moved readouts: those a change of theta moves by at least this
#: fraction of a voxel (at 60 mm from the centre); also a direction's reach (:func:`_held_out_reach`).
_HELD_OUT_MOVED_VOXELS = 0.1
#: The spacing (s) of the clocks over the bounds judged on the full grid beside the coarse scan's
#: minima when the coarse grid cannot see the clock and no anchored scan is possible.
_SPREAD_CANDIDATES_S = 0.1
#: Coarse-scan residuals within this fraction of the lowest form a plateau of clock candidates.
_PLATEAU = 1e-4
#: The coarse scan's basin around its lowest point: the residuals within this fraction of the
#: scan's range (highest minus lowest) above the lowest (:func:`basin_span`). Measured
#: (docs/refinement.md, "The clock's plateau on the coarse grid"): at 32^3 the coarse scan is
#: flat to 0.04% of its range from -200 to -80 ms for a true -100 ms (the next point 1.2%
#: above); on a 40x32x24 scan to 0.06% from -200 to -100 ms; on a sagittal 32x32x28 slab the
#: truth lay 0.7% above a coarse minimum 112 ms away.
_BASIN = 0.01
#: The full grid resolves the basin when its judge's residuals across it differ by at least this
#: fraction (measured: 3-22% on the sudden moves above, 0.1% on a continuous nod, whose judge
#: cannot tell the clocks apart).
_BASIN_CONTRAST = 0.01
#: CG iterations of x at each clock of the coarse grid's scan (warm-started from the same x).
_SCAN_ITERATIONS = 6
#: CG iterations of x at a trial theta of the line search (warm-started from the last x).
_TRIAL_ITERATIONS = 4
#: CG iterations of the anchored clock judge's fit of x (from zero, :func:`_anchored_scan`).
_ANCHOR_ITERATIONS = 12
#: The held-out check's two fits of x (from zero) stop when CG's relative residual
#: ``||b - A x|| / ||b||`` is below this, or after :data:`_HELD_OUT_ITERATIONS`: each fit
#: converged as far as the other, whatever the sampling. A fixed count either cost the test power
#: on undersampled data or time on fully sampled data. Measured on the validation cases' final
#: tests (session 20, the same theta; z, and the two fits' iterations): the R=2 case 3.95 at 12
#: iterations, 2.80 at 8 (the held-out residual after refinement 0.128 and 0.280: the fit far
#: from converged), 4.19 at this tolerance (15 / 15); 32^3 4.30 at 12, 4.32 here (10 / 8); 48^3
#: 4.96 at 12, 4.87 here (8 / 7); 64^3 6.41 at 12, 6.65 here (6 / 7: the residual 0.0057 / 0.0061 after 6).
_HELD_OUT_TOLERANCE = 0.006
_HELD_OUT_ITERATIONS = 24
#: The held-out fits by preconditioned CG (:func:`_preconditioner`): nearer the converged fits
#: where CG converges slowly. Measured (distance of each fit's x to its converged one, 60
#: preconditioned iterations; the test's z): R=2 case 26% / 19% -> 23% / 17%, z 3.56 -> 3.95
#: (converged 4.73; 16 plain iterations 4.00, 24: 4.49); 32^3 14% / 10% -> 11% / 7%, z 4.32 ->
#: 4.30 (4.21); 64^3 1.4% / 1.2% -> 1.8% / 1.9%, z 6.36 -> 6.41 (6.40); the check 2-7% longer.
_HELD_OUT_PRECONDITION = True
#: The held-out test runs :data:`_HELD_OUT_FOLDS` folds in all, pooled, when neither set of the
#: first passes but the larger z exceeds this; the pooled test then needs ``held_out_z`` plus
#: :data:`_POOLED_Z_MARGIN`: theta was fitted to the other folds' readouts, which makes them look
#: better than they are (docs/refinement.md, "The held-out test's further folds": measured in a
#: null simulation, the false acceptance rate 0.055% with one fold, 0.13% pooled at 1.5 / 3,
#: 0.065% at 2 / 3.5).
_MORE_FOLDS_Z = 2.0
_POOLED_Z_MARGIN = 0.5
_HELD_OUT_FOLDS = 4
#: finufft tolerance of the model's predictions (the residual, its gradient and curvature):
#: measured on the validation case, 1e-4 instead of 1e-6 (complex64's floor, about 3e-6 here)
#: makes the refinement 11% faster (three paired runs: 9.2 against 10.4 s) and moves X by
#: 0.004 deg; the residual (about 1e-2 relative) is far above that error. The x fits'
#: operators take it too (:meth:`_Problem.fit`: their right-hand side and their residual, from
#: the same plans; with the motion cached, the refined recon at 32^3 27.2 and 28.4 -> 23.9 and
#: 24.6 s in two paired runs, X moves by 0.0004 deg).
_PREDICT_EPS = 1e-4
#: The refinement's samples are those inside the grid's k-space box enlarged by this fraction
#: (:meth:`_Problem.in_band`). The Cartesian grid's Nyquist edge (-pi) leaves the box at any
#: rotation by a hair, where the periodic NUFFT still models it; measured, without this slack
#: the nod test's clock (clock only, 60 ms off) lost those samples and ended 33 ms off instead
#: of 9.3, and with 0.05 X's rotation at 32^3 ended 0.78 deg off instead of 0.36.
_BAND_SLACK = 0.02
_NAMES = ("clock_offset_s", "rotation_x_rad", "rotation_y_rad", "rotation_z_rad",
          "translation_x_mm", "translation_y_mm", "translation_z_mm")


@dataclass
class RefinementResult:
    """Outcome of :func:`refine_calibration`.

    Attributes
    ----------
    cross_calibration : ndarray (4, 4)
        ``X = patient_from_device`` to use (refined if accepted, else the initial one).
    clock_offset_s : float
        Clock offset to use, s.
    accepted : bool
        The refined values lowered the held-out residual.
    initial, refined : dict
        ``cross_calibration`` and ``clock_offset_s`` before and after.
    delta : dict
        The correction: ``clock_s``, ``rotation_deg`` (rotation vector of dX, patient frame),
        ``translation_mm``.
    identifiable : list of dict
        Each refined direction (a unit vector over the 7 parameters, in units of 10 ms, deg,
        mm), its curvature and its standard deviation in those units: ``std_units`` at fixed
        ``x``, ``std_projected_units`` with ``x`` free (the larger, honest one), and
        ``held_out_readouts_reached``: how many held-out readouts a change along it within the
        bounds moves by a tenth of a voxel (at least 2, or the held-out test could not judge it).
    not_identifiable : list of dict
        The directions left at their start, with ``std_units`` (0.35, ``identifiable_std``, or more) or
        ``held_out_readouts_reached`` (fewer than 2) saying why.
    joint_maps : dict
        With ``coil_maps`` in ``refine``: the jointly estimated maps' model, their states, the
        alternations, the relative residual after each fit, the steps' and the joint result
        (``clock_s``, ``rotation_deg``, ``translation_mm``), their held-out residuals and test,
        the parameters of the joint result on their bounds (``at_bound``: then it is not used), and
        whether the joint result was ``used`` (empty otherwise).
    clock_search : dict
        The clock scan (empty when the clock is not refined): ``best_correction_s`` (where
        the local steps start), ``candidates_s`` (judged on the full grid), ``step_s``, and
        the scan itself: ``scan_corrections_s`` (increasing clock corrections, s) and
        ``scan_residuals`` (the coarse grid's relative training residual at each).
    residual : dict
        Held-out relative residual before and after; training residual history.
    timings_s : dict
    model_maps : dict
        Through the pipeline: how the maps of the model were estimated.
    warnings : list of str
        Through :func:`mocorecon.refine_calibration` on a config: the warnings about the input
        (the sidecar's ``warnings``).

    Unpacks as ``X, clock_offset_s = result`` (the values to use).
    """

    cross_calibration: np.ndarray
    clock_offset_s: float
    accepted: bool
    initial: dict[str, Any]
    refined: dict[str, Any]
    delta: dict[str, Any]
    identifiable: list[dict[str, Any]] = field(default_factory=list)
    not_identifiable: list[dict[str, Any]] = field(default_factory=list)
    clock_search: dict[str, Any] = field(default_factory=dict)
    joint_maps: dict[str, Any] = field(default_factory=dict)
    residual: dict[str, Any] = field(default_factory=dict)
    timings_s: dict[str, float] = field(default_factory=dict)
    model_maps: dict[str, Any] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    def __iter__(self) -> Iterator[Any]:
        """``X, clock_offset_s = result``: the values to use."""
        return iter((self.cross_calibration, self.clock_offset_s))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (for the sidecar)."""
        return {"accepted": self.accepted, "initial": self.initial, "refined": self.refined, "delta": self.delta,
                "identifiable": self.identifiable, "not_identifiable": self.not_identifiable,
                "clock_search": self.clock_search,
                **({"joint_maps": self.joint_maps} if self.joint_maps else {}), "residual": self.residual,
                "timings_s": self.timings_s,
                "cross_calibration_used": self.cross_calibration.tolist(),
                "clock_offset_used_s": self.clock_offset_s,
                **({"model_maps": self.model_maps} if self.model_maps else {})}


def _rigid(theta: Tensor) -> Tensor:
    """dX (4, 4) from theta's rotation vector (rad) and translation (mm)."""
    out = torch.eye(4, dtype=torch.float64)
    R = axis_angle_to_matrix(theta[1:4])
    top = torch.cat([R, theta[4:7, None]], dim=1)
    return torch.cat([top, out[3:]], dim=0)


def _at_clock(theta: Tensor, clock: float) -> Tensor:
    """``theta`` (7,) with its clock correction (scaled units: 10 ms) set to ``clock``."""
    return torch.cat([theta.new_tensor([float(clock)]), theta[1:]])


def _with_samples(rows: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
    """``rows`` (r,) and ``mask`` (r, S) less the readouts without a sample in ``mask`` (the
    coarse grid keeps about a quarter of them)."""
    active = mask.any(1)
    return (rows, mask) if bool(active.all()) else (rows[active], mask[active])


def _nearest_states(B: Tensor, state_features: Tensor) -> Tensor:
    """The motion state (index into ``state_features``, (n_states, 6): pose features at 60 mm)
    nearest to each readout's logical-frame motion ``B`` (r, 4, 4), mm: (r,)."""
    with torch.no_grad():
        return torch.cdist(pose_features(B, 60.0), state_features).argmin(1)


class _Problem:
    """The data-consistency residual of one volume as a function of theta and x."""

    def __init__(self, y: Tensor, k_nom: Tensor, times: Tensor, log: PoseLog, X0: Tensor,
                 clock0: float, t_ref: float, S0: Tensor, maps: Tensor, dv: Tensor, backend: str,
                 dtype: torch.dtype, state_poses: Tensor | None = None,
                 motion_cache: dict[str, Any] | None = None) -> None:
        self.y, self.k_nom, self.times = y, k_nom, times  # (C, R, S), (R, S, 3), (R,)
        self.log, self.X0 = log, X0
        self._motion_cache = {} if motion_cache is None else motion_cache  # {"key": theta's bytes, "value": motion}
        self.clock0, self.t_ref = clock0, t_ref
        self.S0, self.S0_inv = S0, torch.linalg.inv(S0)
        if maps.ndim == k_nom.shape[-1] + 1:
            maps = maps[None]
        # the image is zero outside the maps' support: x lives on its bounding box (exact; the
        # box's offset is one more phase per sample)
        self.box = box_of_maps(maps, maps.shape[2:])
        if self.box is not None:
            maps = self.box.crop(maps)
        self.maps, self.dv = maps, dv  # (n_states, C, *box)
        # the logical-frame pose of each motion state's maps (n_states, 4, 4): every readout takes
        # the maps of the state nearest to its motion at the current theta
        self.state_features = None if state_poses is None else pose_features(state_poses.to(torch.float64), 60.0)
        self.backend, self.dtype = backend, dtype
        self.im_size = tuple(maps.shape[2:])

    def one_state(self, theta: Tensor, rows: Tensor, mask: Tensor) -> _Problem:
        """The same problem with one set of maps for every readout (those of the state most of the
        samples ``mask`` of ``rows`` take at theta), on the same box: 1/n_states of the FFTs."""
        if self.maps.shape[0] == 1:
            return self
        dominant = int(torch.bincount(self.states(theta, rows, mask), minlength=self.maps.shape[0]).argmax())
        out = copy.copy(self)
        out.maps, out.state_features = self.maps[dominant:dominant + 1], None
        return out

    def states(self, theta: Tensor, rows: Tensor, mask: Tensor) -> Tensor:
        """Motion state (index into ``maps``) of every sample ``mask`` of ``rows`` at theta."""
        if self.state_features is None or self.maps.shape[0] == 1:
            return torch.zeros(int(mask.sum()), dtype=torch.long)
        return _nearest_states(self.motion(theta.detach())[rows], self.state_features)[:, None].expand(
            -1, mask.shape[1])[mask]

    def predict(self, x: Tensor, om: Tensor, phi: Tensor, st: Tensor) -> Tensor:
        """``E(theta) x`` (..., C, K) of images ``x`` (..., *box) at the positions and phases of
        :meth:`positions`, each readout with its motion state's maps (one NUFFT per state)."""
        x = x.unsqueeze(-len(self.im_size) - 1)  # (..., 1, *box): the coils' axis
        if self.maps.shape[0] == 1:
            pred = nufft_forward(self.maps[0] * x, om, backend=self.backend, eps=_PREDICT_EPS)
        else:
            order = torch.argsort(st, stable=True)
            counts = torch.bincount(st, minlength=self.maps.shape[0]).tolist()
            parts, start = [], 0
            for s, c in enumerate(counts):
                if c:
                    parts.append(nufft_forward(self.maps[s] * x, om[:, order[start:start + c]].contiguous(),
                                               backend=self.backend, eps=_PREDICT_EPS))
                start += c
            pred = torch.cat(parts, dim=-1)[..., torch.argsort(order)]
        return pred * torch.polar(torch.ones_like(phi), -phi).to(pred.dtype)

    def motion(self, theta: Tensor) -> Tensor:
        """Logical-frame motion (R, 4, 4) of every readout for theta (scaled units). Without
        gradient, the last theta's is reused (shared by the problems of one refinement: the
        motion does not depend on the grid)."""
        if theta.requires_grad and torch.is_grad_enabled():
            return self._motion(theta)
        key = theta.detach().numpy().tobytes()
        if self._motion_cache.get("key") != key:
            with torch.no_grad():
                self._motion_cache.update(key=key, value=self._motion(theta.detach()))
        return self._motion_cache["value"]

    def _motion(self, theta: Tensor) -> Tensor:
        th = theta * torch.as_tensor(_SCALE)
        shift = self.clock0 + th[0]
        query = torch.cat([(self.t_ref - shift).reshape(1), self.times - shift])
        P = self.log.at(query)
        A_dev = P[1:] @ torch.linalg.inv(P[0])[None]
        X = _rigid(th) @ self.X0
        A = X[None] @ A_dev @ torch.linalg.inv(X)[None]
        return self.S0[None] @ A @ self.S0_inv[None]

    def augmented(self, theta: Tensor, rows: Tensor) -> AugmentedKspace:
        """The augmented k-space of ``rows`` at theta: ``k_rotated`` (r, S, 3) rad/mm and ``phi``
        (r, S) rad, logical frame (:func:`~mocorecon.kspace.augmented.augment_kspace`)."""
        return augment_kspace(self.k_nom[rows], self.motion(theta)[rows])

    def positions(self, theta: Tensor, rows: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        """Rotated positions (3, K) rad/voxel and phases (K,) rad of the samples ``mask`` of ``rows``."""
        rows, mask = _with_samples(rows, mask)
        aug = self.augmented(theta, rows)
        om = (aug.k_rotated * self.dv)[mask].T.clamp(-math.pi, math.pi)
        phi = aug.phi[mask] if self.box is None else aug.phi[mask] + self.box.phase(om)
        return om.contiguous(), phi

    def in_band(self, thetas: list[Tensor], rows: Tensor, mask: Tensor) -> Tensor:
        """The samples ``mask`` (r, S) of ``rows`` whose positions (logical frame, rad/mm) at every
        theta of ``thetas`` lie inside the grid's k-space box ``|k dv| <= pi`` (``dv`` in mm; the
        recon's rule, :func:`~mocorecon.kspace.augmented.grid_box_mask`) enlarged by
        :data:`_BAND_SLACK`: the grid cannot represent the others. Fixed per stage (the
        residuals at different theta compare the same samples); :meth:`positions` clamps the
        few that leave the box later."""
        with torch.no_grad():
            for theta in thetas:
                k = self.augmented(theta.detach(), rows).k_rotated
                mask = mask & grid_box_mask(k / (1 + _BAND_SLACK), self.dv)
        return mask

    @staticmethod
    def relative(pred: Tensor, y: Tensor) -> Tensor:
        """``||pred - y||^2 / ||y||^2`` (dimensionless) of predictions and data (C, K)."""
        return ((pred - y).abs() ** 2).sum() / (y.abs() ** 2).sum()

    def residual(self, theta: Tensor, x: Tensor, rows: Tensor, mask: Tensor) -> Tensor:
        """``||E(theta) x - y||^2 / ||y||^2`` over the samples ``mask`` (r, S) of ``rows``."""
        om, phi = self.positions(theta, rows, mask)
        pred = self.predict(x, om, phi, self.states(theta, rows, mask))
        return self.relative(pred, self.y[:, rows][:, mask])

    def noise_variance(self, theta: Tensor, x: Tensor, rows: Tensor, mask: Tensor) -> float:
        """The relative residual per sample and coil (:meth:`residual` over their count): the
        noise variance, in units of ``||y||^2``, that the uncertainties scale with."""
        return float(self.residual(theta, x, rows, mask)) / max(int(mask.sum()) * self.y.shape[0], 1)

    def residual_per_readout(self, theta: Tensor, x: Tensor, rows: Tensor, mask: Tensor) -> Tensor:
        """``sum |E(theta) x - y|^2`` of each readout of ``rows`` (r,), over its samples ``mask``,
        in the units of ``y``."""
        om, phi = self.positions(theta, rows, mask)
        pred = self.predict(x, om, phi, self.states(theta, rows, mask))
        err = ((pred - self.y[:, rows][:, mask]).abs() ** 2).sum(0).to(torch.float64)  # (K,)
        row = torch.arange(len(rows))[:, None].expand(-1, mask.shape[1])[mask]
        return torch.zeros(len(rows), dtype=torch.float64).index_add_(0, row, err)

    def operator(self, theta: Tensor, rows: Tensor, mask: Tensor) -> EncodingOperator:
        """``E(theta)`` over the samples ``mask`` of ``rows`` (no gradient; its NUFFTs at the
        predictions' tolerance, :data:`_PREDICT_EPS`)."""
        with torch.no_grad():
            om, phi = self.positions(theta.detach(), rows, mask)
            return EncodingOperator(self.maps, om, phi, state=self.states(theta, rows, mask), backend=self.backend,
                                    dtype=self.dtype, eps=_PREDICT_EPS)

    def solve_x(self, theta: Tensor, rows: Tensor, mask: Tensor, x0: Tensor | None, lam_rel: float,
                iterations: int, precondition: bool = False, tolerance: float = 1e-6) -> Tensor:
        """x (*box) fitted to the samples ``mask`` of ``rows`` at theta: ``iterations`` CG steps on
        ``(E^H E + lam) x = E^H y`` from ``x0`` (zero if None), ``lam = lam_rel`` per sample, or
        fewer once CG's relative residual is below ``tolerance`` (``precondition``: as in :meth:`fit`)."""
        return self.fit(theta, rows, mask, x0, lam_rel, iterations, residual=False, precondition=precondition,
                        tolerance=tolerance)[0]

    def fit(self, theta: Tensor, rows: Tensor, mask: Tensor, x0: Tensor | None, lam_rel: float,
            iterations: int, residual: bool = True, precondition: bool = False,
            tolerance: float = 1e-6) -> tuple[Tensor, float]:
        """:meth:`solve_x` and the relative residual :meth:`residual` of its x (NaN without
        ``residual``), from the same operator: its positions, states and NUFFT plans serve both.
        ``precondition``: CG with the circulant preconditioner of the operator's Toeplitz kernels
        (:func:`_preconditioner`)."""
        with torch.no_grad():
            op = self.operator(theta, rows, mask)
            y = self.y[:, rows][:, mask]
            rhs = op.adjoint(y)
            lam = lam_rel * int(mask.sum())
            x = cg(lambda v: op.normal(v) + lam * v, rhs, x0=x0, max_iterations=iterations, tolerance=tolerance,
                   preconditioner=_preconditioner(op, lam) if precondition else None).x
            if not residual:
                return x, math.nan
            return x, float(self.relative(op.forward(x), y))

    def jacobian(self, theta: Tensor, x: Tensor, rows: Tensor, mask: Tensor, free: list[int],
                 h: float = 0.05) -> Tensor:
        """``d E(theta) x / d theta`` (f, C, K) in the ``free`` parameters at fixed ``x`` (units of
        ``y`` per scaled unit of theta: 10 ms, deg, mm); the samples keep their motion states.
        Analytic in the NUFFT: ``E x`` at sample ``j`` is ``exp(-i phi_j) P_j`` with
        ``P = F(omega) (C x)``, so
        ``dE x / d theta_i = exp(-i phi) (sum_d D_d d omega_d / d theta_i - i P d phi / d theta_i)``
        with ``D_d = F(omega) (C x (-i u_d))`` (the positions' derivative,
        :func:`~mocorecon.operators.nufft.position_derivative_images`): one batch of four NUFFTs for
        any number of parameters. The geometry's derivative (``d omega``, ``d phi``; no NUFFT)
        by central differences of the readouts' motion, step ``h`` scaled units: positions and
        phases are linear in the motion (``k4' = B^T k4``)."""
        with torch.no_grad():
            st = self.states(theta, rows, mask)
            rows_a, mask_a = _with_samples(rows, mask)  # as :meth:`positions`
            om, phi = self.positions(theta, rows, mask)
            clamped = om.abs() >= math.pi  # held on the box's edge: the positions do not move there
            dom, dphi = [], []
            for i in free:
                e = torch.zeros_like(theta)
                e[i] = h
                dB = (self._motion(theta + e) - self._motion(theta - e))[rows_a] / (2 * h)  # (r, 4, 4)
                d_aug = augment_kspace(self.k_nom[rows_a], dB)  # d(B^T k4): linear in the motion
                d_om = (d_aug.k_rotated * self.dv)[mask_a].T.masked_fill(clamped, 0.0)  # (3, K) rad/voxel
                d_phi = d_aug.phi[mask_a] if self.box is None else d_aug.phi[mask_a] + self.box.phase(d_om)
                dom.append(d_om)
                dphi.append(d_phi)
            images = torch.stack([x, *position_derivative_images(x, self.im_size)])
            P = self.predict(images, om, torch.zeros_like(phi), st)  # (1 + nd, C, K)
            rot = torch.polar(torch.ones_like(phi), -phi).to(P.dtype)
            D = torch.stack(dom).to(P.dtype)  # (f, nd, K) rad/voxel per scaled unit
            J = torch.einsum("dck,fdk->fck", P[1:], D)
            J = J - 1j * P[0][None] * torch.stack(dphi).to(P.dtype)[:, None]  # dphi (f, K) rad per scaled unit
            return J * rot

    def data_energy(self, rows: Tensor, mask: Tensor) -> float:
        """``||y||^2`` over the samples ``mask`` (r, S) of ``rows`` (units of ``y`` squared)."""
        return float((self.y[:, rows][:, mask].abs().to(torch.float64) ** 2).sum())

    def gauss_newton(self, J: Tensor, rows: Tensor, mask: Tensor) -> np.ndarray:
        """Gauss-Newton curvature (f, f) of the residual ``||E(theta) x - y||^2 / ||y||^2`` at fixed
        ``x``: ``2 Re J^H J / ||y||^2``, ``J`` from :meth:`jacobian`."""
        Jf = J.reshape(J.shape[0], -1).to(torch.complex128)
        H = 2 * (Jf.conj() @ Jf.T).real.numpy() / self.data_energy(rows, mask)
        return 0.5 * (H + H.T)

    def reduced_curvature(self, theta: Tensor, x: Tensor, rows: Tensor, mask: Tensor, free: list[int],
                          lam_rel: float, iterations: int = 10, h: float = 0.05,
                          J: Tensor | None = None) -> np.ndarray:
        """Gauss-Newton curvature (f, f) of the variable-projection residual: the first output of
        :meth:`reduced_curvature_and_response`."""
        return self.reduced_curvature_and_response(theta, x, rows, mask, free, lam_rel, iterations, h, J)[0]

    def reduced_curvature_and_response(self, theta: Tensor, x: Tensor, rows: Tensor, mask: Tensor, free: list[int],
                                       lam_rel: float, iterations: int = 10, h: float = 0.05,
                                       J: Tensor | None = None,
                                       precondition: bool = False) -> tuple[np.ndarray, Tensor]:
        """Gauss-Newton curvature (f, f) of the variable-projection residual ``min_x ||E(theta) x
        - y||^2 / ||y||^2`` in the ``free`` parameters, at ``x`` (its minimiser at theta):
        ``2 Re (J^H J - (E^H J)^H (E^H E + lam)^-1 E^H J) / ||y||^2``, with ``J`` the Jacobian of
        ``E(theta) x`` (:meth:`jacobian`, unless given). The second term is
        what re-solving ``x`` at every theta absorbs: the curvature at fixed ``x`` (the first
        term alone, :meth:`gauss_newton`) overstates the projected problem's several times over
        in the directions an image shift can mimic, and Newton steps with it fall that much
        short. Also returns the solution's response ``W = (E^H E + lam)^-1 E^H J`` (f, *box): to
        first order, ``x(theta + d) = x - sum_i d_i W_i`` (``d`` in scaled units)."""
        with torch.no_grad():
            J = self.jacobian(theta, x, rows, mask, free, h) if J is None else J  # (f, C, K)
            op = self.operator(theta, rows, mask)
            b = op.adjoint(J)  # (f, *box)
            lam = lam_rel * int(mask.sum())
            w = cg(lambda v: op.normal(v) + lam * v, b, max_iterations=iterations, tolerance=1e-4, batch_ndim=1,
                   preconditioner=_preconditioner(op, lam) if precondition else None).x
            bf, wf = (t.reshape(len(free), -1).to(torch.complex128) for t in (b, w))
            absorbed = 2 * (bf.conj() @ wf.T).real.numpy() / self.data_energy(rows, mask)
            H = self.gauss_newton(J, rows, mask) - absorbed
        return 0.5 * (H + H.T), w


#: The floor of the circulant preconditioner's eigenvalues, a fraction of the largest
#: (measured at 32^3: 0.1 converges a little faster than the recon's 0.01).
_PRECONDITIONER_FLOOR = 0.1


def _preconditioner(op: EncodingOperator, lam: float) -> Any:
    """T. Chan's circulant preconditioner of ``op``'s normal operator plus ``lam`` (absolute)
    (:func:`~mocorecon.operators.preconditioner.circulant_preconditioner`, from the Toeplitz
    kernels the normal operator uses anyway; two FFTs on the image grid an iteration, against
    two per coil and state on the 2x grid). Measured on the 64^3 validation case's fits from a
    nearby theta's x: 6 preconditioned iterations leave half the residual's excess over the
    converged one that 12 plain iterations do."""
    return circulant_preconditioner(op.toeplitz_normal().kernels, op.im_size, lam, floor=_PRECONDITIONER_FLOOR)


def _lowest_minima(v: np.ndarray, count: int) -> list[int]:
    """Indices of the ``count`` lowest local minima of ``v`` (ends included), lowest first."""
    n = len(v)
    minima = [i for i in range(n) if v[i] <= v[max(i - 1, 0)] and v[i] <= v[min(i + 1, n - 1)]]
    return sorted(minima, key=lambda i: v[i])[:count]


def _scan_around(found: dict[float, float], evaluate: Callable[[float], float], offsets: tuple[float, ...],
                 bound: float, count: int, snap: Callable[[float], float] = float) -> None:
    """Refine a 1-D scan in place: for each offset of ``offsets`` in turn, ``evaluate`` the clocks
    that offset either side of each of the ``count`` lowest local minima of ``found`` (clock ->
    residual; scaled units), snapped by ``snap``, within ``+-bound`` and not yet scanned."""
    for h in offsets:
        cs = np.array(sorted(found))
        v = np.array([found[float(c)] for c in cs])
        for i in _lowest_minima(v, count):
            for c in (cs[i] - h, cs[i] + h):
                c = snap(float(c))
                if abs(c) <= bound + 1e-9 and c not in found:
                    found[c] = evaluate(c)


def scan_vertex(c: np.ndarray, v: np.ndarray, i: int) -> float:
    """The minimum of the scan between its points: the vertex of the parabola through point
    ``i`` (a local minimum of the residuals ``v`` at clocks ``c``, increasing) and its two
    neighbours, kept between them; ``c[i]`` at an end of the scan or where the three do not
    curve up."""
    if i <= 0 or i >= len(v) - 1:
        return float(c[i])
    (x0, x1, x2), (f0, f1, f2) = c[i - 1:i + 2], v[i - 1:i + 2]
    den = (x1 - x0) * (f1 - f2) - (x1 - x2) * (f1 - f0)
    if not (f0 >= f1 <= f2) or den >= 0:  # den < 0 exactly when the parabola curves up
        return float(c[i])
    num = (x1 - x0) ** 2 * (f1 - f2) - (x1 - x2) ** 2 * (f1 - f0)
    return float(np.clip(x1 - 0.5 * num / den, x0, x2))


def clock_candidates(values: np.ndarray, best: int = 3, plateau: int = 5) -> list[int]:
    """Indices of the clock-scan values (residuals at increasing clocks) to judge on the full
    grid: the ``best`` lowest local minima, then up to ``plateau`` evenly spaced points of the
    values within :data:`_PLATEAU` of the lowest. Such a plateau holds clocks the coarse grid
    cannot tell apart: the readouts acquired during the moves lie outside its central k-space
    (measured at 48^3: one value from -240 to -60 ms for a true -100 ms)."""
    v = np.asarray(values, dtype=np.float64)
    out = _lowest_minima(v, best)
    flat = np.nonzero(v <= v.min() * (1 + _PLATEAU))[0]
    picks = flat[np.unique(np.linspace(0, len(flat) - 1, min(len(flat), plateau)).round().astype(int))]
    return out + [int(i) for i in picks if int(i) not in out]


def basin_span(values: np.ndarray, fraction: float = _BASIN) -> tuple[int, int]:
    """First and last index (inclusive) of the run of clock-scan values (residuals at increasing
    clocks) around the lowest within ``fraction`` of the scan's range (highest minus lowest) above
    the lowest: the basin of clocks the coarse grid cannot reliably tell from its minimum."""
    v = np.asarray(values, dtype=np.float64)
    level = float(v.min() + fraction * (v.max() - v.min()))
    lo = hi = int(np.argmin(v))
    while lo > 0 and v[lo - 1] <= level:
        lo -= 1
    while hi < len(v) - 1 and v[hi + 1] <= level:
        hi += 1
    return lo, hi


def _displacement_mm(B: Tensor, B_ref: Tensor) -> Tensor:
    """How far (mm, at 60 mm from the centre) the logical-frame motions ``B`` (r, 4, 4) move
    each readout from ``B_ref`` (r, 4, 4): the pose features of ``B B_ref^-1``."""
    return torch.linalg.vector_norm(pose_features(B @ torch.linalg.inv(B_ref), 60.0), dim=1)


def _held_out_reach(prob: _Problem, theta: Tensor, hold: Tensor, free: list[int], v: np.ndarray, bounds: np.ndarray,
                    dv: Tensor) -> int:
    """How many held-out readouts ``hold`` the largest change of theta along ``v`` (over the
    ``free`` parameters, scaled units) within ``bounds`` (7,) moves by at least
    :data:`_HELD_OUT_MOVED_VOXELS` of the smallest voxel side ``dv`` (mm), either way: the
    readouts the held-out test could judge a change along ``v`` on."""
    d = np.zeros(7)
    d[free] = v
    big = np.abs(d) > 1e-9
    if not big.any():
        return 0
    step = float(np.min(bounds[big] / np.abs(d[big])))
    with torch.no_grad():
        ref = prob.motion(theta)[hold].clone()
        counts = [int((_displacement_mm(prob.motion(theta + sign * step * torch.as_tensor(d))[hold], ref)
                       >= _HELD_OUT_MOVED_VOXELS * float(dv.min())).sum()) for sign in (1.0, -1.0)]
    return max(counts)


def _clock_displacement_mm(prob: _Problem, theta: Tensor, rows: Tensor, clocks: np.ndarray) -> Tensor:
    """The largest displacement (mm, at 60 mm from the centre) of each of ``rows`` (r,) from its
    motion at theta, over the clocks ``clocks`` (scaled units) with the rest of theta held."""
    with torch.no_grad():
        ref = prob.motion(theta)[rows].clone()
        out = torch.zeros(len(rows), dtype=torch.float64)
        for c in clocks:
            out = torch.maximum(out, _displacement_mm(prob.motion(_at_clock(theta, c))[rows], ref))
    return out


#: The anchored scan needs this fraction of the training readouts unmoved by every clock of the
#: scan (its ``x`` is fitted to them alone); with fewer, the coarse grid's scan runs instead.
_ANCHOR_MIN_FRACTION = 0.5


def _anchored_scan(prob: _Problem, theta: Tensor, rows: Tensor, mask: Tensor, clocks: np.ndarray, lam: float,
                   dv: Tensor) -> tuple[Callable[[float], float], Tensor] | None:
    """The clock scan on the full grid when the coarse grid cannot see the clock, and the judge
    of the clock candidates (``clocks`` then the candidates): ``x`` fitted
    once (:data:`_ANCHOR_ITERATIONS` CG iterations from zero, samples ``mask`` (r, S) of ``rows``) to
    the readouts whose motion no clock of ``clocks`` (every clock the scan may take, scaled
    units) moves by a hundredth of a voxel, then, at each clock, the relative residual of the others
    at that fixed ``x`` (one prediction, no fit); ``dv`` (3,) mm. Returns ``scan(clock) ->
    residual`` (clock in scaled units) and that ``x`` (*box), or None when fewer than
    :data:`_ANCHOR_MIN_FRACTION` of ``rows`` are unmoved: under continuous motion every readout
    moves with the clock (measured on the outside data's slow drift: all of them, so ``x`` was
    fitted to nothing, the scan ran to its bound and X followed, 5.5 deg off; docs/refinement.md,
    "Data we did not shape").

    Variable projection (re-fitting ``x`` at every clock, as on the coarse grid) would cost a
    full-grid fit per clock. Held out of the fit, the clock-sensitive readouts cannot bias it
    towards the clock it was fitted at (fitted to every readout, ``x`` makes the fixed-``x``
    residual lowest at that clock: measured on the validation case)."""
    moved = _clock_displacement_mm(prob, theta, rows, clocks) >= 0.01 * float(dv.min())
    if float((~moved).double().mean()) < _ANCHOR_MIN_FRACTION:
        return None
    thetas = [_at_clock(theta, c) for c in clocks]
    m_fit = prob.in_band([theta], rows, mask & ~moved[:, None])
    x = prob.solve_x(theta, rows, m_fit, None, lam, _ANCHOR_ITERATIONS)
    sens = rows[moved]
    m_s = prob.in_band(thetas, sens, mask[moved])

    def scan(c: float) -> float:
        with torch.no_grad():
            return float(prob.residual(_at_clock(theta, c), x, sens, m_s))

    return scan, x


def _noise_std(sigma2: float, curvature: Any) -> Any:
    """The noise-only standard deviation (scaled units) along a direction of theta whose
    Gauss-Newton curvature of the relative residual ``||E x - y||^2 / ||y||^2`` is ``curvature``
    (``2 Re J^H J / ||y||^2``; scalar or array), with ``sigma2`` the noise variance per complex
    sample in units of ``||y||^2`` (:meth:`_Problem.noise_variance`): the Fisher information
    of complex Gaussian noise is ``2 Re J^H J / E|n|^2``, so the variance is ``sigma2 /
    curvature``. (Up to session 24 it was ``2 sigma2 / curvature``, a sqrt(2) too large, with
    ``identifiable_std`` 0.5 where it is now 0.35: the same selection.)"""
    return np.sqrt(sigma2 / np.clip(curvature, 1e-300, None))


def _clock_on_full_grid(prob: _Problem, theta: Tensor, x: Tensor, rows: Tensor, mask: Tensor, lam: float,
                        identifiable_std: float) -> dict[str, Any]:
    """The clock's identifiability (the sidecar's ``identifiable`` entry) on the full grid at
    theta, with ``x`` fitted there: its fixed-``x`` and projected uncertainty (scaled units) along
    the clock alone (``direction``; the caller records the direction it refines)."""
    J = prob.jacobian(theta, x, rows, mask, [0])
    H = float(prob.gauss_newton(J, rows, mask)[0, 0])
    sigma2 = prob.noise_variance(theta, x, rows, mask)
    std = float(_noise_std(sigma2, H))
    Hp = float(prob.reduced_curvature(theta, x, rows, mask, [0], lam, J=J)[0, 0]) if std < identifiable_std else 0.0
    return {"direction": dict(zip(_NAMES, [1.0] + [0.0] * 6)), "curvature": H, "std_units": std,
            "std_projected_units": float(_noise_std(sigma2, Hp)), "grid": "full"}


#: The jointly estimated maps (``refine`` with ``coil_maps``): monomials of the logical
#: coordinates (scaled by :data:`_MAP_SCALE_MM`) up to this order, 35 a coil at order 4.
_MAP_ORDER = 4
_MAP_SCALE_MM = 110.0
#: The joint stage's settings: alternations of (maps fitted with x, exact steps), the rounds of
#: the first fit and of each later one (the maps change little between alternations), CG
#: iterations of x per fit round and per trial (each trial warm-started at the linear response
#: of x to the step, :func:`_joint_steps`), steps per alternation. Measured (docs/refinement.md, "Maps
#: estimated jointly"): 12 iterations a trial from the response instead of 20 from the last x,
#: forward differences for the Jacobian, the curvature and response once, and one round for the
#: later fits took the joint stage 33 / 126 / 461 s -> 19 / 64 / 281 s at 32^3 / 48^3 / 64^3, X's
#: rotation error 0.20 / 0.13 / 0.69 -> 0.32 / 0.14 / 0.62 deg; 8 iterations from the response:
#: 0.21 / 0.14 / 0.79 deg, 8 from the last x: 0.53 deg at 32^3. Every CG solve of the stage is
#: preconditioned (:data:`_MAP_PRECONDITION`, :func:`_preconditioner`; session 18, on the
#: captured inputs): X 0.32 / 0.14 / 0.62 -> 0.22 / 0.14 / 0.45 deg, the joint stage 20 -> 18 s at
#: 32^3 and 281 -> 238 s at 64^3; with 6 iterations a trial and 10 a round instead it took 16 /
#: 43 / 177 s, but X at 64^3 ended 0.89 deg off (the valley is flat there).
_MAP_ALTERNATIONS = 2
_MAP_FIT_ROUNDS = 2
_MAP_REFIT_ROUNDS = 1
_MAP_X_ITERATIONS = 20
_MAP_TRIAL_ITERATIONS = 12
_MAP_STEPS = 3
_MAP_PRECONDITION = True
#: The 90% box: the joint stage's samples lie within this fraction of the grid's k-space box on
#: every axis (measured: the grid models a rotated sample near its edge poorly; docs/refinement.md,
#: "The grid's edge, the flat valley, and where the path stops").
_MAP_BOX = 0.9


class _PolynomialMaps:
    """Scanner-fixed coil maps estimated jointly with the image: ``C_c(u) = sum_p a_cp
    b_p(u / L)``, ``b_p`` the monomials of the logical coordinates ``u`` (mm, ``L`` =
    :data:`_MAP_SCALE_MM`) up to :data:`_MAP_ORDER`. Each motion state sees them at its pose,
    ``C_c(B_s r)`` (``r`` the solve box's voxel centres, reference frame), and the poses follow
    theta: ``B_s`` is the motion at theta of a representative readout of the state (the one
    nearest the mean of its pose features when the stage starts), and every readout takes the
    state whose pose at theta is nearest to its own. So the maps are re-posed, not held, as theta
    moves (measured: the simulator's exact maps held at the poses of a calibration 3 deg off put
    the residual's minimum 1.6 deg from the truth, posed at the truth 0.18 deg)."""

    def __init__(self, prob: _Problem, theta: Tensor, rows: Tensor) -> None:
        from .geometry.grid import voxel_coordinates

        self.prob = prob
        grid = prob.im_size if prob.box is None else prob.box.grid
        u = voxel_coordinates(grid, prob.dv)
        u = u if prob.box is None else u[prob.box.slices]
        self.u = u.reshape(-1, 3)  # (V, 3) mm, the box's voxels
        self.powers = [(i, j, k) for i in range(_MAP_ORDER + 1) for j in range(_MAP_ORDER + 1)
                       for k in range(_MAP_ORDER + 1) if i + j + k <= _MAP_ORDER]
        with torch.no_grad():
            motion = prob.motion(theta)[rows]
            f = pose_features(motion, 60.0)
            st = _nearest_states(motion, prob.state_features) if prob.state_features is not None \
                else torch.zeros(len(rows), dtype=torch.long)
            reps = []
            for s in torch.unique(st).tolist():
                idx = torch.nonzero(st == s).flatten()
                reps.append(int(rows[idx[torch.cdist(f[idx], f[idx].mean(0, keepdim=True)).argmin()]]))
        self.reps = torch.as_tensor(reps)
        self.coef: Tensor | None = None  # (C, P)
        self._posed: dict[bytes, _Problem] = {}  # the last thetas' problems (a step's trial is the next step's start)

    def basis(self, B: Tensor) -> Tensor:
        """The monomials (P, *box), float32, at one state's pose: ``B`` (4, 4) its logical-frame
        motion (mm), the box's voxel centres ``r`` (reference frame, mm) moved to ``B r``."""
        r = ((self.u @ B[:3, :3].T + B[:3, 3]) / _MAP_SCALE_MM).to(torch.float32)
        b = torch.stack([r[:, 0] ** i * r[:, 1] ** j * r[:, 2] ** k for i, j, k in self.powers])
        return b.reshape(len(self.powers), *self.prob.im_size)

    def problem(self, theta: Tensor) -> _Problem:
        """The problem with the maps posed at theta's state poses (its states follow them); the
        last two thetas' are kept until the next :meth:`fit`."""
        assert self.coef is not None
        key = theta.detach().numpy().tobytes()
        if key in self._posed:
            return self._posed[key]
        out = copy.copy(self.prob)
        poses = self.prob.motion(theta)[self.reps].detach()
        re, im = self.coef.real.to(torch.float32), self.coef.imag.to(torch.float32)
        maps = []
        for B in poses:  # one state at a time: (P, *box) at most
            b = self.basis(B).reshape(len(self.powers), -1)
            maps.append(torch.complex(re @ b, im @ b).reshape(-1, *self.prob.im_size))
        out.maps = torch.stack(maps).to(self.prob.maps.dtype)
        out.state_features = pose_features(poses, 60.0)
        self._posed = {**dict(list(self._posed.items())[-1:]), key: out}
        return out

    def fit(self, theta: Tensor, x: Tensor, rows: Tensor, mask: Tensor) -> None:
        """The coefficients (C, P) by linear least squares at theta and x (*box): each state's
        monomials times x through its NUFFT (one transform per monomial) give the design."""
        with torch.no_grad():
            motion = self.prob.motion(theta)
            poses = motion[self.reps]
            st = _nearest_states(motion[rows], pose_features(poses, 60.0))  # as :meth:`problem`'s
            states = st[:, None].expand(-1, mask.shape[1])[mask]
            om, phi = self.prob.positions(theta, rows, mask)
            A = torch.zeros(len(self.powers), om.shape[1], dtype=self.prob.y.dtype)
            for s, B in enumerate(poses):
                sel = torch.nonzero(states == s).flatten()
                if len(sel):
                    A[:, sel] = nufft_forward(self.basis(B) * x.to(A.dtype), om[:, sel].contiguous(),
                                              backend=self.prob.backend, eps=_PREDICT_EPS) * \
                        torch.polar(torch.ones_like(phi[sel]), -phi[sel]).to(A.dtype)
            A = A.to(torch.complex128)
            G = A.conj() @ A.T
            rhs = A.conj() @ self.prob.y[:, rows][:, mask].to(torch.complex128).T  # (P, C)
            ridge = 1e-9 * float(torch.diagonal(G).real.mean()) * torch.eye(len(self.powers), dtype=G.dtype)
            self.coef = torch.linalg.solve(G + ridge, rhs).T.contiguous()
            self._posed = {}


def _linear_response(x: Tensor, W: Tensor | None, d: Tensor) -> Tensor:
    """``x - sum_i d_i W_i``: the image (*box) at a step ``d`` (f,) of theta's free parameters
    (scaled units: 10 ms, deg, mm), to first order,
    from the response ``W`` (f, *box) of :meth:`_Problem.reduced_curvature_and_response` (``x`` itself
    without one)."""
    if W is None:
        return x
    return x - torch.einsum("f,f...->...", d.to(torch.float32).to(W.dtype), W)


def _joint_trial(poly: _PolynomialMaps, theta: Tensor, x: Tensor, W: Tensor | None, free: list[int], cand: Tensor,
                 rows: Tensor, mask: Tensor, lam: float) -> tuple[Tensor, Tensor, float]:
    """A trial of :func:`_joint_steps`: ``x`` fitted at ``cand`` with the maps posed there
    (:data:`_MAP_TRIAL_ITERATIONS` CG iterations from ``x``'s linear response to the step from
    theta). Returns (cand, its x, its relative residual)."""
    x0 = _linear_response(x, W, (cand - theta)[free])
    x_c, fc = poly.problem(cand).fit(cand, rows, mask, x0, lam, _MAP_TRIAL_ITERATIONS, precondition=_MAP_PRECONDITION)
    return cand, x_c, fc


def _joint_steps(poly: _PolynomialMaps, theta: Tensor, x: Tensor, f: float, rows: Tensor, mask: Tensor,
                 sub: np.ndarray, bounds: np.ndarray, lam: float, steps: int, history: list[float],
                 progress: Any | None, reuse: dict[str, Any]) -> tuple[Tensor, Tensor, float]:
    """Exact variable-projection Gauss-Newton steps in theta (scaled units: 10 ms, deg, mm;
    ``bounds`` (7,) in the same) in the subspace ``sub`` (7, k) with the maps re-posed at every
    theta, from ``x`` fitted at theta (relative residual ``f``): the curvature the projected
    problem's (:meth:`_Problem.reduced_curvature_and_response`, the Jacobian by forward differences
    with the maps re-posed) and ``x``'s response to theta, computed at the first alternation's
    first step and kept in ``reuse`` for every later step (measured: X the same within 0.06 deg
    on three seeds at 32^3, with one of the two curvature solves); ``x`` re-fitted at every trial
    (:data:`_MAP_TRIAL_ITERATIONS` CG iterations) from its linear response to the step
    (:func:`_linear_response`: ``x`` follows theta, so a few iterations converge it); the step
    doubled while the residual falls (up to 4x) or halved until it does. Measured (docs/refinement.md): the
    shipped steps' 4 iterations a trial from the last ``x`` stop them short; these reach the
    minimum."""
    free = [i for i in range(7) if np.abs(sub[i]).max() > 0]
    Bs = sub[free]
    h = 0.05
    W: Tensor | None = None
    Hp = np.zeros((len(free), len(free)))
    for it in range(steps):
        q = poly.problem(theta)
        with torch.no_grad():
            st = q.states(theta, rows, mask)
            p0 = q.predict(x, *q.positions(theta, rows, mask), st)
            cols = []
            for i in free:
                e = torch.zeros_like(theta)
                e[i] = h
                cols.append((poly.problem(theta + e).predict(x, *q.positions(theta + e, rows, mask), st) - p0) / h)
            J = torch.stack(cols)
            if it == 0 and "Hp" in reuse:  # from an earlier alternation
                Hp, W = reuse["Hp"], reuse["W"]
            elif it == 0:  # the projected curvature and x's response once (7 CG solves); the later steps reuse them
                Hp, W = q.reduced_curvature_and_response(theta, x, rows, mask, free, lam, iterations=6, J=J,
                                                         precondition=_MAP_PRECONDITION)
                reuse.update(Hp=Hp, W=W)
            r = p0 - q.y[:, rows][:, mask]
            g = 2 * (J.reshape(len(free), -1).conj().to(torch.complex128) @ r.reshape(-1).to(torch.complex128)).real
            g = g.numpy() / q.data_energy(rows, mask)
        Hz = Bs.T @ Hp @ Bs
        Hz = 0.5 * (Hz + Hz.T) + 1e-9 * max(float(np.abs(np.diag(Hz)).max()), 1e-300) * np.eye(Bs.shape[1])
        step = torch.as_tensor(sub @ -np.linalg.solve(Hz, Bs.T @ g))
        lo, hi = -torch.as_tensor(bounds), torch.as_tensor(bounds)
        best: tuple[Tensor, Tensor, float] | None = None
        for t in (1.0, 2.0, 4.0):
            out = _joint_trial(poly, theta, x, W, free, torch.clamp(theta + t * step, lo, hi), rows, mask, lam)
            if out[2] >= (best[2] if best is not None else f):
                break
            best = out
        if best is None:
            for t in (0.5, 0.25, 0.125):
                out = _joint_trial(poly, theta, x, W, free, torch.clamp(theta + t * step, lo, hi), rows, mask, lam)
                if out[2] < f:
                    best = out
                    break
        if best is None:
            break
        moved = (best[0] - theta).abs().numpy()
        theta, x, f = best
        history.append(f)
        if progress is not None:
            phys = (theta * torch.as_tensor(_SCALE)).numpy()
            progress(f"refine: joint maps step {it + 1}/{steps} residual {f:.4g}, clock {phys[0] * 1e3:+.1f} ms, "
                     f"rotation ({', '.join(f'{v:+.2f}' for v in np.degrees(phys[1:4]))}) deg")
        if moved[0] * _SCALE[0] < 1e-4 and (moved[1:4] < 0.01).all() and (moved[4:] < 0.01).all():
            break
    return theta, x, f


#: A refined parameter within this fraction of its bound counts as on it.
_NEAR_BOUND = 0.95


def _near_bound(theta: Tensor, bounds: np.ndarray) -> list[str]:
    """The names of theta's parameters (scaled units) within :data:`_NEAR_BOUND` of their
    ``bounds`` (7,)."""
    return [n for n, v, b in zip(_NAMES, theta.numpy(), bounds) if abs(v) >= _NEAR_BOUND * b]


def _paired_z(prob_a: _Problem, theta_a: Tensor, prob_b: _Problem, theta_b: Tensor, train: Tensor, m_tr: Tensor,
              hold: Tensor, m_ho: Tensor, lam: float,
              tested: np.ndarray | None = None) -> tuple[float, float, float, int]:
    """The held-out test of theta_b against theta_a, each with its own problem (the same one, or
    each with its own maps): x fitted on the training samples ``m_tr`` of ``train`` from zero
    (CG to :data:`_HELD_OUT_TOLERANCE`, at most :data:`_HELD_OUT_ITERATIONS` iterations,
    preconditioned: :data:`_HELD_OUT_PRECONDITION`) for each, the residual of each held-out
    readout (samples ``m_ho`` of ``hold``), and the paired statistic over the readouts ``tested``
    (bool over ``hold``; default: every one with samples): the mean of the log of the residual ratios
    over its standard error. Per readout, the log of the ratio is scale-free, so the few readouts
    at the k-space centre (most of the energy) do not set the scatter alone. Returns (relative
    held-out residual at a, at b, z, readouts tested)."""
    before, after, ((z, n),) = _paired_zs(prob_a, theta_a, prob_b, theta_b, train, m_tr, hold, m_ho, lam, [tested])
    return before, after, z, n


def _paired_zs(prob_a: _Problem, theta_a: Tensor, prob_b: _Problem, theta_b: Tensor, train: Tensor, m_tr: Tensor,
               hold: Tensor, m_ho: Tensor, lam: float,
               tested: list[np.ndarray | None]) -> tuple[float, float, list[tuple[float, int]]]:
    """:func:`_paired_z` over several sets of readouts ``tested`` from the same two fits: returns
    (relative held-out residual at a, at b, [(z, readouts tested) for each set])."""
    fold = _held_out_fold(prob_a, theta_a, prob_b, theta_b, train, m_tr, hold, m_ho, lam)
    return _pooled_test([fold], [[keep] for keep in tested])


def _held_out_fold(prob_a: _Problem, theta_a: Tensor, prob_b: _Problem, theta_b: Tensor, train: Tensor,
                   m_tr: Tensor, hold: Tensor, m_ho: Tensor, lam: float) -> dict[str, Any]:
    """One fold of the held-out test (:func:`_paired_z`): x fitted on the training samples at a
    and at b, and each held-out readout's residual (units of ``y`` squared): ``ra``, ``rb`` (h,),
    ``norm`` (the held-out data's energy) and ``has`` (h,) bool, the readouts with samples."""
    with torch.no_grad():
        xa = prob_a.solve_x(theta_a, train, m_tr, None, lam, _HELD_OUT_ITERATIONS,
                            precondition=_HELD_OUT_PRECONDITION, tolerance=_HELD_OUT_TOLERANCE)
        ra = prob_a.residual_per_readout(theta_a, xa, hold, m_ho)
        xb = prob_b.solve_x(theta_b, train, m_tr, None, lam, _HELD_OUT_ITERATIONS,
                            precondition=_HELD_OUT_PRECONDITION, tolerance=_HELD_OUT_TOLERANCE)
        rb = prob_b.residual_per_readout(theta_b, xb, hold, m_ho)
    return {"ra": ra.numpy(), "rb": rb.numpy(), "norm": prob_a.data_energy(hold, m_ho), "has": m_ho.any(1).numpy()}


def _pooled_test(folds: list[dict[str, Any]], tested: list[list[np.ndarray | None]]
                 ) -> tuple[float, float, list[tuple[float, int]]]:
    """The paired statistic over the held-out readouts of every fold (:func:`_held_out_fold`)
    pooled: ``tested[j][f]`` (bool over fold ``f``'s held-out readouts, or None: every one with
    samples) is set ``j``. Returns (relative held-out residual at a, at b, over all the folds;
    [(z, readouts tested) for each set])."""
    norm = sum(f["norm"] for f in folds)
    log_ratio = [np.log(np.clip(f["ra"], 1e-300, None)) - np.log(np.clip(f["rb"], 1e-300, None)) for f in folds]
    out = []
    for sets in tested:
        d = np.concatenate([lr[f["has"] if keep is None else keep & f["has"]]
                            for lr, f, keep in zip(log_ratio, folds, sets)])
        out.append((float(d.mean() / max(d.std(ddof=1) / math.sqrt(len(d)), 1e-300)) if len(d) > 1 else 0.0,
                    int(len(d))))
    return (float(sum(f["ra"].sum() for f in folds)) / norm, float(sum(f["rb"].sum() for f in folds)) / norm, out)


def _fold(rows: Tensor, every: int, offset: int) -> tuple[Tensor, Tensor]:
    """The held-out readouts ``rows % every == offset`` of ``rows`` (r,) and the others (the
    training readouts of that fold)."""
    held = rows % every == offset
    return rows[held], rows[~held]


def _held_out_test(prob: _Problem, theta0: Tensor, theta: Tensor, every: int, inside: Tensor, moved: np.ndarray,
                   lam: float, z_pass: float) -> dict[str, Any]:
    """The acceptance test of theta against theta0 on the full grid's problem ``prob``: the
    held-out readouts are every ``every``-th (5, 15, 25, ... for 10), x fitted on the others'
    samples ``inside`` (R, S) that stay in the grid's box at both (:meth:`_Problem.in_band`),
    and the paired statistic (:func:`_paired_z`) over two sets: the held-out readouts the change
    moves (``moved`` (R,) bool; needs 2) and every one. It passes when either set's z exceeds
    ``z_pass`` and the held-out residual falls. When neither passes but the larger z exceeds
    :data:`_MORE_FOLDS_Z`, :data:`_HELD_OUT_FOLDS` folds in all (other offsets of the same
    spacing, each with x fitted on the rest) are pooled and tested once more, against ``z_pass
    +`` :data:`_POOLED_Z_MARGIN`.

    Returns a dict: ``before``, ``after`` (relative held-out residuals), ``z`` (the larger),
    ``z_moved``, ``n_moved``, ``z_all``, ``n_all`` (each set's z and readouts tested), ``passed``,
    ``z_needed`` (the threshold it was judged at), ``folds``, ``n_held`` (held-out readouts over
    the folds) and, with more folds, ``first_fold`` (the first's statistics, as the sidecar names
    them)."""
    rows = torch.arange(inside.shape[0])
    k = max(1, min(_HELD_OUT_FOLDS, every))
    offsets = [(every // 2 + round(j * every / k)) % every for j in range(k)]  # 10: 5, then 7, 0, 3
    folds: list[dict[str, Any]] = []
    sets_moved: list[np.ndarray] = []
    out: dict[str, Any] = {}

    def run(fold_offsets: list[int], z_needed: float) -> None:
        for offset in fold_offsets:
            hold, train = _fold(rows, every, offset)
            m_tr = prob.in_band([theta0, theta], train, inside[train])
            m_ho = prob.in_band([theta0, theta], hold, inside[hold])
            folds.append(_held_out_fold(prob, theta0, prob, theta, train, m_tr, hold, m_ho, lam))
            sets_moved.append(moved[hold.numpy()])
            out["n_held"] = out.get("n_held", 0) + int(len(hold))
        before, after, ((z_moved, n_moved), (z_all, n_all)) = _pooled_test(folds, [sets_moved, [None] * len(folds)])
        z = max(z_moved, z_all)
        out.update(before=before, after=after, z=z, z_moved=z_moved, n_moved=n_moved, z_all=z_all, n_all=n_all,
                   passed=after < before * (1 - 1e-3) and z > z_needed, z_needed=z_needed, folds=len(folds))

    run(offsets[:1], z_pass)
    if not out["passed"] and out["z"] > _MORE_FOLDS_Z and k > 1:
        # Inconclusive on one fold. The other folds' readouts trained theta (not their x), which
        # makes them look better than they are: hence the margin (docs/refinement.md, "The
        # held-out test's further folds").
        out["first_fold"] = {"held_out_z_moved": out["z_moved"], "held_out_readouts_moved": out["n_moved"],
                             "held_out_z_all": out["z_all"], "held_out_readouts_tested": out["n_all"]}
        run(offsets[1:], z_pass + _POOLED_Z_MARGIN)
    return out


def refine_calibration(kspace: Any, k_logical: Any, readout_times_s: Any, log_times_s: Any, log_poses: Any,
                       cross_calibration: Any, clock_offset_s: float, reference_time_s: float,
                       logical_from_patient: Any, coil_maps: Any, voxel_size_mm: Any, *,
                       refine: tuple[str, ...] = ("clock_offset", "cross_calibration"), sample_mask: Any | None = None,
                       coil_poses: Any | None = None,
                       rotation_bound_deg: float = 5.0, translation_bound_mm: float = 5.0,
                       clock_bound_s: float = 0.5, outer_iterations: int = 4, coarse: int = 2,
                       coarse_iterations: int = 3,
                       holdout_every: int = 10, identifiable_std: float = 0.35, lam: float = 1e-3,
                       clock_search_step_s: float = 0.02, held_out_z: float = 3.0, coil_energy: float = 0.95,
                       backend: str = "auto", progress: Any | None = None) -> RefinementResult:
    """Refine the clock offset and/or the cross-calibration of one 3D volume from its k-space.

    Parameters
    ----------
    kspace : (R, C, S) complex
        Samples (whitened or not; any scale), section-3 convention.
    k_logical : (R, S, 3)
        Nominal positions, rad/mm, logical frame.
    readout_times_s : (R,)
        Scanner time of every readout, s.
    log_times_s, log_poses : (N,), (N, 4, 4)
        The tracking log (log clock, marker -> device).
    cross_calibration : (4, 4)
        Initial ``X = patient_from_device``.
    clock_offset_s : float
        Initial offset (log time + offset = scanner time).
    reference_time_s : float
        Scanner time of the reference pose.
    logical_from_patient : (4, 4)
        The slab's ``S0``.
    coil_maps : (C, *N) or (n_states, C, *N)
        Maps in the reference frame on the solve grid ``N`` (one set per motion state).
    coil_poses : (n_states, 4, 4), optional
        Logical-frame motion each set of maps was resampled with: every readout uses the maps
        of the state nearest to its motion at the current theta (needed with several sets).
    voxel_size_mm : (3,)
    refine : tuple of str
        Any of :data:`REFINABLE`: ``clock_offset`` and ``cross_calibration`` are the
        parameters; ``coil_maps`` (with either) also estimates the maps of the model jointly
        with the image after the steps above and refines again with them (slow: see the
        docs/refinement.md, "Maps estimated jointly").
    coil_energy : float
        Fraction of the data's energy kept by the SVD coil compression of the refinement (1:
        none).

    Returns
    -------
    RefinementResult
    """
    t0 = time.perf_counter()
    f64 = torch.float64
    y = torch.as_tensor(kspace).to(torch.complex64).permute(1, 0, 2)  # (C, R, S)
    scale = float(y.abs().to(f64).pow(2).mean().sqrt())
    y = y / max(scale, 1e-300)
    k_nom = torch.as_tensor(k_logical, dtype=f64)
    R, S = k_nom.shape[:2]
    valid = torch.ones(R, S, dtype=torch.bool) if sample_mask is None else torch.as_tensor(sample_mask)
    X0 = torch.as_tensor(np.asarray(cross_calibration, dtype=np.float64))
    S0 = torch.as_tensor(np.asarray(logical_from_patient, dtype=np.float64))
    maps_full = torch.as_tensor(coil_maps).to(torch.complex64)
    if maps_full.ndim == k_nom.shape[-1] + 1:
        maps_full = maps_full[None]  # (n_states, C, *N)
    if coil_energy < 1.0 and y.shape[0] > 1:
        # SVD coil compression (exact under motion: one coil transform for data and maps): every
        # NUFFT, FFT and CG iteration scales with the coils
        Uh, _, _ = svd_compression(y, coil_dim=0, energy=coil_energy)  # (V, C)
        y = torch.einsum("vc,c...->v...", Uh, y)
        maps_full = torch.einsum("vc,sc...->sv...", Uh, maps_full)
    poses_t = None if coil_poses is None else torch.as_tensor(np.asarray(coil_poses), dtype=f64)
    dv_full = torch.as_tensor(voxel_size_mm, dtype=f64)
    backend = resolve_backend(backend, "cpu")
    free_all = ([0] if "clock_offset" in refine else []) + ([1, 2, 3, 4, 5, 6] if "cross_calibration" in refine else [])
    bounds = np.array([clock_bound_s / _SCALE[0]] + [rotation_bound_deg] * 3 + [translation_bound_mm] * 3)
    rows_all = torch.arange(R)
    hold, train = _fold(rows_all, holdout_every, holdout_every // 2)  # the held-out test's first fold
    theta0 = torch.zeros(7, dtype=f64)
    theta = theta0.clone()
    history: list[float] = []
    timings: dict[str, float] = {}
    t_mark = [time.perf_counter()]

    def lap(name: str) -> None:
        now = time.perf_counter()
        timings[name] = timings.get(name, 0.0) + now - t_mark[0]
        t_mark[0] = now

    identifiable: list[dict[str, Any]] = []
    not_identifiable: list[dict[str, Any]] = []
    clock_search: dict[str, Any] = {}
    basis = None
    x_full: Tensor | None = None  # x of the full grid's steps
    times_t = torch.as_tensor(readout_times_s, dtype=f64)
    # the log prepared once: the clock's interpolation runs hundreds of times
    log = PoseLog(torch.as_tensor(log_times_s, dtype=f64), torch.as_tensor(np.asarray(log_poses), dtype=f64))

    motion_cache: dict[str, Any] = {}

    def problem(maps: Tensor, dv: Tensor) -> _Problem:
        return _Problem(y, k_nom, times_t, log, X0, float(clock_offset_s), float(reference_time_s), S0,
                        maps, dv, backend, torch.complex64, poses_t, motion_cache)

    full = problem(maps_full, dv_full)  # the full grid: clock candidates and the held-out check
    x_full_start: Tensor | None = None  # the full grid's x at the chosen clock candidate
    inside_f = ((k_nom * dv_full).abs() <= math.pi).all(-1) & valid
    stages = [coarse, 1] if coarse > 1 else [1]
    for stage, factor in enumerate(stages):
        N = tuple(max(8, int(n) // factor) for n in maps_full.shape[2:])
        dv = dv_full * torch.tensor([a / b for a, b in zip(maps_full.shape[2:], N)], dtype=f64)
        prob = full if factor == 1 else problem(upsample_centered(
            maps_full.reshape(-1, *maps_full.shape[2:]), N).reshape(*maps_full.shape[:2], *N), dv)
        margin = 0.9 if factor > 1 else 1.0  # room for the rotated positions of the coarse grid
        inside = ((k_nom * dv).abs() <= math.pi * margin).all(-1) & valid
        # the samples inside the grid's box at the stage's start (measured on the validation
        # case at 32^3: clamping the others instead, X ended 1.18 deg off, and 0.36 deg off
        # with them left out; docs/refinement.md, "The samples outside the grid")
        m_tr = prob.in_band([theta], train, inside[train])
        x_tr = prob.solve_x(theta, train, m_tr, x_full_start if factor == 1 else None, lam,
                            8 if factor == 1 and x_full_start is not None else 15)
        if stage == 0:  # identifiable directions, from the curvature at the start
            free = free_all
            J0 = prob.jacobian(theta, x_tr, train, m_tr, free) if free else None
            H = prob.gauss_newton(J0, train, m_tr) if J0 is not None else np.zeros((0, 0))
            sigma2 = prob.noise_variance(theta, x_tr, train, m_tr)
            evals, evecs = np.linalg.eigh(H) if free else (np.zeros(0), np.zeros((0, 0)))
            std = _noise_std(sigma2, evals)
            # and only those along which a change within the bounds can be judged by the held-out
            # test (it moves at least 2 held-out readouts by a tenth of a voxel): the curvature is
            # the noise's verdict alone (measured on the outside data's moderate motion, up to 6.5
            # deg: a direction with std 0.35 that no change within the bounds moves a held-out
            # readout along was refined, and X ran to its bounds)
            reach = np.array([_held_out_reach(full, theta, hold, free, evecs[:, i], bounds, dv_full)
                              for i in range(len(evals))], dtype=int)
            keep = (std < identifiable_std) & (reach >= 2)
            not_identifiable = [{"direction": dict(zip(_NAMES, np.round(np.eye(7)[:, free] @ evecs[:, i], 4).tolist())),
                                 "std_units": float(std[i]), "held_out_readouts_reached": int(reach[i])}
                                for i in np.nonzero(~keep)[0]]
            # the uncertainty along each refined direction with x free (the projected problem's
            # curvature, below the fixed-x one that selects the directions and sets the steps)
            Hp = prob.reduced_curvature(theta, x_tr, train, m_tr, free, lam, J=J0) if keep.any() else np.zeros((0, 0))
            basis = np.zeros((7, int(keep.sum())))
            for j, i in enumerate(np.nonzero(keep)[0]):
                basis[free, j] = evecs[:, i]
                c_proj = float(evecs[:, i] @ Hp @ evecs[:, i])
                identifiable.append({"direction": dict(zip(_NAMES, np.round(basis[:, j], 4).tolist())),
                                     "curvature": float(evals[i]), "std_units": float(std[i]),
                                     "std_projected_units": float(_noise_std(sigma2, c_proj)),
                                     "held_out_readouts_reached": int(reach[i])})
            if progress is not None:
                progress(f"refine: {int(keep.sum())} of {len(free)} directions identifiable")
        assert basis is not None
        # The clock can be flat at the start on the coarse grid and still matter: a small change
        # of it moves only the readouts acquired during the moves, and where those all lie
        # outside the coarse grid's central k-space it sees none of them (measured at 96^3: the
        # clock's curvature there was exactly 0, the clock was left 100 ms off and the image
        # missed its target). The scan is then run all the same, if a clock within the bounds
        # moves some training readouts by a tenth of a voxel, and the clock is judged on the
        # full grid at the scan's choice (:func:`_clock_on_full_grid`).
        clock_in_basis = basis.shape[1] > 0 and bool(abs(basis[0]).max() > 0.5)
        # (at least 2 training readouts moved by a tenth of a voxel: the held-out test's rule)
        clock_flat = False
        clock_held_coarse = False  # the clock held in the coarse steps (the coarse grid cannot resolve it)
        if stage == 0 and "clock_offset" in refine and not clock_in_basis:
            scan_clocks = np.arange(-bounds[0], bounds[0] + 1e-9, 2 * clock_search_step_s / _SCALE[0])
            reach_mm = _clock_displacement_mm(full, theta, train, scan_clocks)
            clock_flat = int((reach_mm >= _HELD_OUT_MOVED_VOXELS * float(dv_full.min())).sum()) >= 2
        if basis.shape[1] == 0 and not clock_flat:
            break
        lap(f"stage{stage + 1}_setup_s")
        if stage == 0 and "clock_offset" in refine and (clock_in_basis or clock_flat):
            # The residual is not convex in the clock (a move lasting 0.1 s makes bumps of that
            # width): scan it on the coarse grid, then judge its best local minima on the full
            # grid (the coarse grid keeps only the central k-space, where moves show less).
            def scan(c: float, p: _Problem = prob, th0: Tensor = theta, m: Tensor = m_tr, xs: Tensor = x_tr) -> float:
                return p.fit(_at_clock(th0, c), train, m, xs, lam, _SCAN_ITERATIONS)[1]  # each from the same start

            step_u = clock_search_step_s / _SCALE[0]

            def on_grid(c: float, step: float = step_u) -> float:
                # the scan's clocks (scaled units, 10 ms): -bound + k step
                return float(-bounds[0] + np.round((c + bounds[0]) / step) * step)

            def curve(pts: dict[float, float]) -> tuple[np.ndarray, np.ndarray]:  # the clocks so far, sorted
                cs_ = np.array(sorted(pts))
                return cs_, np.array([pts[float(c)] for c in cs_])

            c4 = [on_grid(c) for c in np.arange(-bounds[0], bounds[0] + 1e-9, 4 * step_u)]
            scan_grid = "coarse"
            if clock_flat:
                every = np.arange(-bounds[0], bounds[0] + 1e-9, step_u)  # every clock the scan may take
                anchored = _anchored_scan(full, theta, train, inside_f[train], every, lam, dv_full)
                scan_grid = "coarse" if anchored is None else "full, anchored"
                scan = scan if anchored is None else anchored[0]
            # every fourth step first, then the steps two and then one away from the three best
            # local minima so far. Measured (session 20, the captured validation cases at 32^3,
            # seeds 0, 2, 3, 5, the R=2 case, 48^3, 64^3): the same candidates and results as
            # every other step and then its neighbours, with 25 fits instead of 32 (the clock
            # search 13.5 -> 11.5 s at 64^3); the coarse grid's valley around the true clock is
            # about 200 ms wide
            found: dict[float, float] = {c: scan(c) for c in c4}
            _scan_around(found, scan, (2 * step_u, step_u), float(bounds[0]), 3, on_grid)
            cs, v = curve(found)
            minima = clock_candidates(v)
            # (a fit per candidate: 5 CG iterations from zero; measured, the same ranking as after 12;
            # the candidates differ by several times what more iterations change)
            best: tuple[float, float, Tensor | None] = (math.inf, 0.0, None)
            # judged with one set of maps (1/n_states of the FFTs). Measured: the same choice at
            # 32^3 and 48^3, and the clock search 35 -> 18 s at 64^3 (6 candidates). The scan itself
            # needs the per-state maps: with one set, the 48^3 scan's deepest minimum is at -400 ms
            # (true: -100) and the refinement is rejected.
            # at the scan's minimum between its points (measured: the clock 1.6 -> 0.02 ms off on
            # the validation case at 32^3, 12.7 -> 9.3 ms on the nod test's, whose steps barely move it)
            at = [scan_vertex(cs, v, i) for i in minima]
            h_s = _SPREAD_CANDIDATES_S / _SCALE[0]
            if clock_flat and scan_grid == "coarse":
                # The coarse grid cannot see the clock and every readout moves with it (no
                # anchored scan on the full grid): the coarse scan's minima can all lie in the
                # wrong basin, so clocks spread over the bounds are judged on the full grid too.
                # Measured (docs/refinement.md, "A clock under continuous motion"): a smooth move and a 1 deg
                # step, the clock 100 ms off, the coarse scan's minima at -100 to -180 ms, the full
                # grid's minimum at +100 ms; the clock ended 200 ms off (now 1 ms).
                n_s = math.floor(bounds[0] / h_s + 1e-9)
                spread = [float(c) for c in h_s * np.arange(-n_s, n_s + 1)]
            else:
                spread = []
            at_minima = list(at)
            at = at + [c for c in spread if c not in at]
            # The basin around the coarse scan's lowest point (within 1% of the scan's range):
            # clocks the coarse grid cannot reliably tell apart, judged on the full grid at every
            # step of the scan across it and one step beside it when the judge is anchored (one
            # prediction each; the coarse scan skips some of them). Measured (docs/refinement.md,
            # "The clock's plateau on the coarse grid"): on a 40x32x24 scan the coarse values from
            # -200 to -100 ms lay within 0.06% of the scan's range, the candidates within 1e-4 of
            # the lowest value were -195 and -150 ms, and the clock ended 23 ms off (true -100); on
            # a sagittal slab the coarse minimum lay at -212 ms, the truth (-100) 0.7% above it,
            # and the clock was left 100 ms off (rejected).
            p_lo, p_hi = basin_span(v)
            wide = bool(cs[p_hi] - cs[p_lo] >= 2 * step_u - 1e-9)  # more than one step
            span = [on_grid(float(c)) for c in np.arange(cs[p_lo] - step_u, cs[p_hi] + step_u + 1e-9, step_u)
                    if abs(c) <= bounds[0] + 1e-9] if wide else []
            at_span = at + [c for c in span if c not in at]

            def judged(cands: list[float], th0: Tensor = theta) -> tuple[Tensor, _Problem, Any]:
                # inside the box at every candidate
                m = full.in_band([_at_clock(th0, c) for c in cands], train, inside_f[train])
                p = full.one_state(th0, train, m)
                # anchored: x fitted once to the readouts no candidate moves, then each candidate's
                # residual of the others at that x (measured: the same choice as a fit per candidate
                # at 32^3 (4 seeds), 48^3 and 64^3; the clock search 17.7 -> 12.4 s at 64^3, 6
                # candidates); under continuous motion (too few readouts unmoved) a fit per candidate
                return m, p, _anchored_scan(p, th0, train, m, np.array(cands), lam, dv_full)

            m_j, judge, anchored_j = judged(at_span)
            if anchored_j is None and len(at_span) > len(at):  # a fit per candidate: the candidates as before
                m_j, judge, anchored_j = judged(at)
            use_span = anchored_j is not None and len(at_span) > len(at)
            vals: dict[float, tuple[float, Tensor]] = {}
            for c in (at_span if use_span else at):
                x_f, val = (anchored_j[1], anchored_j[0](c)) if anchored_j is not None else \
                    judge.fit(_at_clock(theta, c), train, m_j, None, lam, 5)
                vals[c] = (val, x_f)
            # the full grid resolves the basin when its residuals across it differ by 1% (a
            # continuous nod's differ by 0.1%: then its points do not compete, measured to pick
            # the basin's edge, 20 ms from the truth)
            span_v = np.array([vals[c][0] for c in span]) if use_span else np.zeros(0)
            resolved = bool(use_span and span_v.max() >= span_v.min() * (1 + _BASIN_CONTRAST))
            for c in (at_span if resolved else at):
                if vals[c][0] < best[0]:
                    best = (vals[c][0], c, vals[c][1])
            at = at_span if use_span else at
            if best[1] in spread and best[1] not in at_minima:
                # a spread clock won: a local scan around it on the full grid, every fit from
                # that clock's x (the same start, so that they compare), steps of half and then a
                # quarter of the spread's spacing, then the parabola's vertex
                x_at: dict[float, Tensor] = {}

                def local(c: float, p: _Problem = judge, th0: Tensor = theta, m: Tensor = m_j,
                          xs: Tensor | None = best[2], store: dict[float, Tensor] = x_at) -> float:
                    store[c], val = p.fit(_at_clock(th0, c), train, m, xs, lam, _SCAN_ITERATIONS)
                    return val

                pts = {best[1]: local(best[1])}
                _scan_around(pts, local, (0.5 * h_s, 0.25 * h_s), float(bounds[0]), 1)
                cs_l, v_l = curve(pts)
                i = int(np.argmin(v_l))
                c = scan_vertex(cs_l, v_l, i)
                v_c = pts[c] if c in pts else local(c)
                at += [q for q in (*pts, c) if q not in at]
                c_i = float(cs_l[i])
                best = (v_c, c, x_at[c]) if v_c <= float(v_l[i]) else (float(v_l[i]), c_i, x_at[c_i])
            clock_search_judge = "anchored" if anchored_j is not None else "fit per candidate"
            x_full_start = best[2]
            theta = _at_clock(theta, best[1])
            # The full grid's choice in a basin wider than the scan's step: the coarse grid cannot
            # resolve the clock there, so its steps hold it (the full grid's steps refine it).
            # Measured (docs/refinement.md, "The clock's plateau on the coarse grid"): on the
            # 40x32x24 scan, the full grid chose -100 ms (true -100) and the coarse steps took it
            # to -210 ms.
            clock_held_coarse = resolved and bool(cs[p_lo] - step_u - 1e-9 <= best[1] <= cs[p_hi] + step_u + 1e-9)
            clock_search = {"best_correction_s": best[1] * _SCALE[0], "scan_grid": scan_grid,
                            "candidates_judged": clock_search_judge,
                            "basin_s": [float(cs[p_lo]) * _SCALE[0], float(cs[p_hi]) * _SCALE[0]],
                            "basin_resolved": resolved, "coarse_steps_hold_clock": clock_held_coarse,
                            "spread_candidates_s": [c * _SCALE[0] for c in spread],
                            "candidates_s": [c * _SCALE[0] for c in at],
                            "step_s": clock_search_step_s,
                            "scan_corrections_s": [float(c) * _SCALE[0] for c in cs],
                            "scan_residuals": [float(r) for r in v]}
            if clock_flat:  # identifiable on the full grid at the scan's choice, or left at its start
                entry = _clock_on_full_grid(judge, theta, x_full_start, train, m_j, lam, identifiable_std)
                clock_search["full_grid_std_units"] = entry["std_units"]
                e0 = np.eye(7)[:, 0] - basis @ basis[0]  # the clock, orthogonal to the directions kept
                if entry["std_units"] < identifiable_std and np.linalg.norm(e0) > 0.5:
                    e0 = e0 / np.linalg.norm(e0)
                    # the entry records the direction refined: the orthogonalised clock
                    identifiable.append({**entry, "direction": dict(zip(_NAMES, np.round(e0, 4).tolist()))})
                    basis = np.concatenate([basis, e0[:, None]], axis=1)
                else:
                    theta = _at_clock(theta, float(theta0[0]))
                    x_full_start = None
                    clock_search["best_correction_s"] = 0.0
            x_tr = prob.solve_x(theta, train, m_tr, x_tr, lam, 10)
            if progress is not None:
                progress(f"refine: clock search: best correction {clock_search['best_correction_s'] * 1e3:+.1f} ms "
                         f"(candidates {', '.join(f'{c * _SCALE[0] * 1e3:+.0f}' for c in at)} ms)")
            lap("clock_search_s")
        # Gauss-Newton in the identifiable subspace (variable projection: x re-solved at every
        # theta; by the envelope theorem the gradient with x held there is the projected
        # problem's), with a backtracking line search.
        outer = coarse_iterations if factor > 1 else outer_iterations
        # The coarse grid's steps move the clock and the rotation of X only: X's translation
        # enters the motion only through (I - R) t and the coarse grid's minimum in it is
        # biased. Measured on the validation case (X error after the full grid, before -> now):
        # 48^3 1.29 deg / 2.9 mm -> 0.26 deg / 2.0 mm, 64^3 1.77 deg / 3.2 mm -> 0.44 deg /
        # 2.3 mm (the image 1.026 -> 0.977 of its target), but 32^3 1.09 deg / 1.0 mm -> 1.18
        # deg / 1.8 mm (two other seeds there: 0.68 -> 1.19 and 0.92 -> 1.67 deg; the images
        # the same or better); with translation, the coarse steps took X's translation from
        # 3.0 to 4.4 mm at 48^3 and the full grid's steps traded the rotation against it.
        sub = basis
        if factor > 1:
            no_t = basis.copy()
            no_t[4:] = 0.0
            if clock_flat or clock_held_coarse:  # the coarse grid cannot see (or resolve) the clock
                no_t[0] = 0.0
            u, sv, _ = np.linalg.svd(no_t, full_matrices=False)
            sub = u[:, sv > 1e-6]  # orthonormal, in the identifiable subspace's clock and rotation
        if sub.shape[1] == 0:  # the clock and X's rotation not identifiable: the full grid only
            lap(f"stage{stage + 1}_steps_s")
            continue
        free_idx = [i for i in range(7) if np.abs(sub[i]).max() > 0]
        # The steps' curvature is the one at fixed x, not the projected problem's
        # (_Problem.reduced_curvature): measured on the validation case, exact variable-projection
        # Gauss-Newton steps reach the residual's minimum in 4 steps, and on the 32^3 and 48^3
        # grids that minimum is 3.5-4.6 deg from the true X (model error: on data made by this
        # model they end 0.18 deg off); these shorter steps stop about 1 deg off (docs/refinement.md,
        # "Where the bias comes from"). Gauss-Newton from the prediction's Jacobian (BFGS corrects
        # it anyway): measured, with forward differences of the prediction, 3.5x faster than the
        # Hessian from differences of the gradient, and X 0.01-0.1 deg nearer the truth; the
        # analytic Jacobian (session 21) is 1.4-1.8x faster again (0.47-0.51 -> 0.28-0.34 s on
        # the full grid at 32^3), with the same X on the 7 captured validation cases (within
        # 0.03 deg).
        Hs = prob.gauss_newton(prob.jacobian(theta, x_tr, train, m_tr, free_idx), train, m_tr)
        Bs = sub[free_idx]  # (f, k)
        Hz = Bs.T @ Hs @ Bs + 1e-9 * np.eye(Bs.shape[1])
        lap(f"stage{stage + 1}_curvature_s")
        g_prev: np.ndarray | None = None
        s_prev: np.ndarray | None = None
        for it in range(outer):
            th = theta.clone().requires_grad_(True)
            loss = prob.residual(th, x_tr, train, m_tr)
            g, = torch.autograd.grad(loss, th)
            gz = sub.T @ g.detach().numpy()
            if g_prev is not None and s_prev is not None:
                # BFGS update: the curvature at fixed x overstates the projected problem's (x
                # re-solved at every theta absorbs part of each change), so plain Gauss-Newton
                # steps with it fall short; the secant pairs of the projected gradient correct it.
                yv = gz - g_prev
                sy = float(s_prev @ yv)
                if sy > 1e-12 * float(np.linalg.norm(s_prev) * np.linalg.norm(yv)):
                    Hsv = Hz @ s_prev
                    Hz = Hz + np.outer(yv, yv) / sy - np.outer(Hsv, Hsv) / float(s_prev @ Hsv)
            dz = -np.linalg.solve(Hz, gz)
            step_full = torch.as_tensor(sub @ dz)
            f0, accepted_step = float(loss.detach()), None

            for t in (1.0, 0.5, 0.25, 0.125):
                cand = torch.clamp(theta + t * step_full, -torch.as_tensor(bounds), torch.as_tensor(bounds))
                x_c, fc = prob.fit(cand, train, m_tr, x_tr, lam, _TRIAL_ITERATIONS)
                if fc < f0:
                    accepted_step = (cand, x_c, fc)
                    break
            if accepted_step is None:
                break
            before = theta
            theta, x_tr, fc = accepted_step
            g_prev, s_prev = gz, sub.T @ (theta - before).numpy()
            history.append(fc)
            step = (theta - before).abs().numpy()
            if progress is not None:
                phys = (theta * torch.as_tensor(_SCALE)).numpy()
                progress(f"refine: stage {stage + 1}/{len(stages)} step {it + 1}/{outer} residual {fc:.4g}, clock "
                         f"{phys[0] * 1e3:+.1f} ms, rotation ({', '.join(f'{v:+.2f}' for v in np.degrees(phys[1:4]))})"
                         f" deg, translation ({', '.join(f'{v:+.2f}' for v in phys[4:])}) mm")
            if step[0] * _SCALE[0] < 1e-4 and (step[1:4] < 0.01).all() and (step[4:] < 0.01).all():
                break

        lap(f"stage{stage + 1}_steps_s")
        if factor == 1:
            x_full = x_tr
    joint: dict[str, Any] = {}
    if "coil_maps" in refine and x_full is not None and basis is not None and basis.shape[1] > 0:
        # The maps estimated jointly with x and re-posed as theta moves, alternating with exact
        # steps, on the samples inside 90% of the grid's box (docs/refinement.md, "Maps estimated jointly").
        inside_j = ((k_nom * dv_full).abs() <= math.pi * _MAP_BOX).all(-1) & valid
        m_j = full.in_band([theta], train, inside_j[train])
        poly = _PolynomialMaps(full, theta, train)
        theta_s, x_j, fit_res = theta, x_full, []
        shipped: _Problem | None = None
        reuse: dict[str, Any] = {}  # the projected curvature and x's response, from the first alternation
        for a in range(_MAP_ALTERNATIONS + 1):
            for _ in range(_MAP_FIT_ROUNDS if a == 0 else _MAP_REFIT_ROUNDS):
                poly.fit(theta, x_j, train, m_j)
                x_j, r_fit = poly.problem(theta).fit(theta, train, m_j, x_j, lam, _MAP_X_ITERATIONS,
                                                     precondition=_MAP_PRECONDITION)
                fit_res.append(r_fit)
            if a == 0:
                shipped = poly.problem(theta_s)  # the maps fitted at the steps' result
            if a == _MAP_ALTERNATIONS:
                break  # the last fit: the maps at the final theta, for the test below
            theta, x_j, _ = _joint_steps(poly, theta, x_j, r_fit, train, m_j, basis, bounds, lam, _MAP_STEPS,
                                         history, progress, reuse)
        # The joint result replaces the steps' result only if it predicts the held-out readouts
        # significantly better, each with the maps fitted at it (a paired test over all of them).
        # Measured on the validation case's captured inputs: z = 5.3 / 4.7 / 10.0 at 32^3 / 48^3 /
        # 64^3 (used)
        assert shipped is not None
        m_tr_j = full.in_band([theta_s, theta], train, inside_f[train])
        m_ho_j = full.in_band([theta_s, theta], hold, inside_f[hold])
        hs, hj, zj, nj = _paired_z(shipped, theta_s, poly.problem(theta), theta, train, m_tr_j, hold, m_ho_j, lam)
        # A result on a bound is not a minimum the data found but where the box stopped the steps
        # (measured at 16^3: X's rotation and translation run to their 5 deg / 5 mm bounds and the
        # clock 200 ms away, held-out z 2.7): it is not used, whatever the test says.
        at_bound_j = _near_bound(theta, bounds)
        use_joint = bool((theta != theta_s).any()) and hj < hs * (1 - 1e-3) and zj > held_out_z and not at_bound_j
        th_s, th_j = (theta_s * torch.as_tensor(_SCALE)).numpy(), (theta * torch.as_tensor(_SCALE)).numpy()
        joint = {"model": f"polynomial of order {_MAP_ORDER} in the logical coordinates ({len(poly.powers)} terms "
                          "a coil), scanner-fixed, posed at each motion state's pose at theta",
                 "states": int(len(poly.reps)), "alternations": _MAP_ALTERNATIONS, "fit_residuals": fit_res,
                 "box_fraction": _MAP_BOX, "used": use_joint,
                 "steps_result": {"clock_s": float(th_s[0]), "rotation_deg": np.degrees(th_s[1:4]).tolist(),
                                  "translation_mm": th_s[4:].tolist()},
                 "joint_result": {"clock_s": float(th_j[0]), "rotation_deg": np.degrees(th_j[1:4]).tolist(),
                                  "translation_mm": th_j[4:].tolist()},
                 "held_out_steps_result": hs, "held_out_joint_result": hj, "held_out_z": zj,
                 "held_out_readouts_tested": nj, "at_bound": at_bound_j}
        if not use_joint:
            theta = theta_s
        if progress is not None:
            progress(f"refine: joint maps {'used' if use_joint else 'not used'} (held-out z = {zj:.1f})")
        lap("joint_maps_s")
    # A refined X (or clock) on or near its bound is where the box stopped a path the model's
    # error drove, not a minimum the data found (measured on the outside data's slow drift, from
    # X 3 deg off: X ran to 5 deg on one axis, 6.1 deg from the truth, and the held-out test,
    # carried by the clock's genuine fix, accepted it: the image 0.082 against 0.072 without the
    # refinement): that part goes back to its start, and the rest is tested alone.
    # the parameters not refined exactly at their start (the subspace's steps leave round-off there)
    refined_mask = torch.zeros(7, dtype=torch.bool)
    refined_mask[free_all] = True
    theta = torch.where(refined_mask, theta, theta0)
    at_bound = _near_bound(theta, bounds)
    th_path = (theta * torch.as_tensor(_SCALE)).numpy()
    reset = (["cross_calibration"] if any(n != "clock_offset_s" for n in at_bound) else []) + \
        (["clock_offset"] if "clock_offset_s" in at_bound else [])
    if "cross_calibration" in reset:
        theta = torch.cat([theta[:1], theta0[1:]])
    if "clock_offset" in reset:
        theta = torch.cat([theta0[:1], theta[1:]])
    # held-out check on the full grid: x fitted on the training readouts for each theta, on the
    # samples inside the grid's box both before and after.
    # Paired tests over the held-out readouts: the decrease must stand out of the readout-to-
    # readout scatter of the differences (z > held_out_z), not only be positive; noise fitted on
    # the training readouts lowers the held-out residual by chance about as often as it raises it.
    # Two sets of readouts, either may pass: those whose motion the change moves (by a tenth of a
    # voxel: a clock fix moves only those near the moves), and every one (the image fitted at a
    # better theta predicts the unmoved ones better too). Measured (docs/refinement.md, "The held-out test
    # over every held-out readout"): a clock fix on the outside data moves 11 of 1280 readouts,
    # one of them held out, so the first set could not judge it (the calibration was kept, the
    # image 0.0609 against 0.0568 with it); over all 128, z = 4.2. On the 24x24x16 case whose
    # clock the coarse grid cannot see, the other way round: z 2.2 over all, accepted over the
    # moved ones. On the seven captured validation cases both pass.
    with torch.no_grad():
        moved = _displacement_mm(full.motion(theta), full.motion(theta0)).numpy()  # (R,) every readout
    moved_rows = moved >= _HELD_OUT_MOVED_VOXELS * float(dv_full.min())
    n_moved = int(moved_rows.sum())
    # (the set of moved readouts needs 2 of them to have a scatter, else its z is 0; the set of
    # all of them can judge a change that moves none by a tenth of a voxel: measured, X 3 deg /
    # 3 mm off alone on the validation motion, seed 3, whose fix moves no readout that far)
    test = _held_out_test(full, theta0, theta, holdout_every, inside_f, moved_rows, lam, held_out_z)
    before, after, z = test["before"], test["after"], test["z"]
    z_moved, n_tested_moved, z_all, n_tested = (test[k] for k in ("z_moved", "n_moved", "z_all", "n_all"))
    changed = bool((theta != theta0).any())
    accepted = changed and test["passed"]
    pooled = f", {test['folds']} folds pooled" if test["folds"] > 1 else ""
    lap("held_out_s")
    th = (theta * torch.as_tensor(_SCALE)).numpy()
    X_ref = (_rigid(torch.as_tensor(th)) @ X0).numpy()
    clock_ref = float(clock_offset_s + th[0])
    result = RefinementResult(
        cross_calibration=X_ref if accepted else X0.numpy(),
        clock_offset_s=clock_ref if accepted else float(clock_offset_s),
        accepted=accepted,
        initial={"cross_calibration": X0.numpy().tolist(), "clock_offset_s": float(clock_offset_s)},
        refined={"cross_calibration": X_ref.tolist(), "clock_offset_s": clock_ref},
        delta={"clock_s": float(th[0]), "rotation_deg": np.degrees(th[1:4]).tolist(),
               "translation_mm": th[4:].tolist()},
        identifiable=identifiable,
        not_identifiable=not_identifiable,
        clock_search=clock_search,
        joint_maps=joint,
        residual={"held_out_before": before, "held_out_after": after, "held_out_z": z,
                  "held_out_readouts": test["n_held"], "held_out_readouts_tested": n_tested,
                  "held_out_folds": test["folds"], **{k: test[k] for k in ("first_fold",) if k in test},
                  "held_out_z_moved": z_moved, "held_out_readouts_moved": n_tested_moved, "held_out_z_all": z_all,
                  "readouts_moved": n_moved,
                  "training_history": history,
                  **({"at_bound": at_bound, "reset_to_start": reset,
                      "path_result": {"clock_s": float(th_path[0]), "rotation_deg": np.degrees(th_path[1:4]).tolist(),
                                      "translation_mm": th_path[4:].tolist()}} if at_bound else {}),
                  "reason": (f"{' and '.join(reset)} left at the start ({', '.join(at_bound)} within "
                             f"{_NEAR_BOUND:.0%} of the bounds); " if at_bound else "") +
                            (f"accepted: lower held-out residual (z = {z_moved:.1f} over the {n_tested_moved} "
                             f"held-out readouts the change moves, {z_all:.1f} over all {n_tested}{pooled})"
                             if accepted else
                             "no change left to test" if not changed and at_bound else
                             "no identifiable direction" if not changed else
                             "rejected: held-out residual not significantly lower "
                             f"(z = {z_moved:.1f} over the {n_tested_moved} held-out readouts the change moves, "
                             f"{z_all:.1f} over all {n_tested}{pooled}; "
                             f"neither > {test['z_needed']:g})")},
        timings_s={**timings, "total_s": time.perf_counter() - t0},
    )
    return result
