"""Reference frames and the frame chain (paper Eqs. 2-5, Fig. 2)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from mocorecon import Transform, slice_matrix
from mocorecon.errors import InputError
from mocorecon.geometry import (
    device_motion,
    logical_cross_calibration,
    logical_motion,
    patient_motion,
    prospective_updates,
)


def _rand_T(n: int | None, seed: int, scale: float = 20.0) -> Transform:
    rng = np.random.default_rng(seed)
    shape = () if n is None else (n,)
    R = Rotation.random(n, random_state=seed).as_matrix()
    t = rng.normal(scale=scale, size=(*shape, 3))
    return Transform.from_rotation_translation(torch.from_numpy(R), torch.from_numpy(t))


def test_slice_matrix_maps_position_and_axes() -> None:
    M = Rotation.from_euler("xyz", [10, -20, 35], degrees=True).as_matrix()
    p = np.array([19.3, 21.0, 10.0])
    S0 = slice_matrix(M[:, 0], M[:, 1], M[:, 2], p)
    assert S0.dtype == torch.float64 and S0.shape == (4, 4)
    h = lambda v: np.append(v, 1.0)  # noqa: E731
    np.testing.assert_allclose(S0.numpy() @ h(p), [0, 0, 0, 1], atol=1e-12)
    for i in range(3):
        e = np.zeros(3)
        e[i] = 1
        np.testing.assert_allclose((S0.numpy() @ h(p + 2.5 * M[:, i]))[:3], 2.5 * e, atol=1e-12)
    np.testing.assert_allclose(np.linalg.inv(S0.numpy())[:3, :3], M, atol=1e-12)


def test_slice_matrix_batched_and_errors() -> None:
    M = Rotation.random(4, random_state=1).as_matrix()
    p = np.random.default_rng(0).normal(size=(4, 3))
    S0 = slice_matrix(M[..., 0], M[..., 1], M[..., 2], p)
    assert S0.shape == (4, 4, 4)
    with pytest.raises(InputError, match="read_dir is not a unit vector"):
        slice_matrix([2, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 0])
    with pytest.raises(InputError, match="read_dir and phase_dir are not orthogonal"):
        slice_matrix([1, 0, 0], [0.6, 0.8, 0], [0, 0, 1], [0, 0, 0])
    with pytest.raises(InputError, match="non-finite"):
        slice_matrix([1, 0, 0], [0, 1, 0], [0, 0, 1], [0, float("nan"), 0])


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 100_000))
def test_eq5_logical_motion_equals_motion_of_logical_poses(seed: int) -> None:
    """B = Y A Y^-1 equals P_prs(t) P_prs(t0)^-1 with P_prs = Y P (paper Eq. 5)."""
    S0 = _rand_T(3, seed)  # three slices
    X = _rand_T(None, seed + 1, 100.0)
    P = _rand_T(7, seed + 2)  # poses over time
    P_ref = P[0]
    Y = logical_cross_calibration(S0, X)
    A_dev = device_motion(P, P_ref)
    B = logical_motion(Y[:, None], A_dev)  # (S, T)
    P_prs = Y[:, None] @ P  # (S, T)
    B_ref = P_prs @ P_prs[:, :1].inverse()
    np.testing.assert_allclose(B.matrix.numpy(), B_ref.matrix.numpy(), atol=1e-8)
    # and via the patient frame: B = S0 A S0^-1
    A = patient_motion(X, A_dev)
    B_pat = S0[:, None] @ A @ S0[:, None].inverse()
    np.testing.assert_allclose(B.matrix.numpy(), B_pat.matrix.numpy(), atol=1e-8)
    np.testing.assert_allclose(B.matrix.numpy()[:, 0], np.broadcast_to(np.eye(4), (3, 4, 4)),
                               atol=1e-9)


def test_motion_semantics_point_follows_object() -> None:
    """A point at r at t_ref is at A(t) r at time t, in every frame."""
    X = _rand_T(None, 5, 300.0)
    P_ref = _rand_T(None, 6)
    move = _rand_T(None, 7, 5.0)  # marker motion expressed in the device frame
    P_t = move @ P_ref
    marker_pt = torch.tensor([3.0, -4.0, 12.0], dtype=torch.float64)
    r_dev_ref, r_dev_t = P_ref.apply(marker_pt), P_t.apply(marker_pt)
    A = patient_motion(X, device_motion(P_t, P_ref))
    np.testing.assert_allclose(A.apply(X.apply(r_dev_ref)).numpy(), X.apply(r_dev_t).numpy(),
                               atol=1e-9)


def test_tensor_inputs_give_tensors() -> None:
    S0 = _rand_T(None, 1).matrix
    X = _rand_T(None, 2).matrix
    Y = logical_cross_calibration(S0, X)
    assert isinstance(Y, torch.Tensor)
    np.testing.assert_allclose(Y.numpy(), S0.numpy() @ X.numpy(), atol=1e-12)


def test_prospective_updates_lock_slices_to_marker() -> None:
    S0 = _rand_T(4, 10)
    X = _rand_T(None, 11, 200.0)
    P = _rand_T(6, 12)
    upd = prospective_updates(S0, X, P, P[0])
    assert upd.logical_from_patient.shape == (6, 4, 4, 4)
    marker_pt = torch.tensor([10.0, 20.0, -5.0], dtype=torch.float64)
    r_pat = X.apply(P.apply(marker_pt))  # (T, 3) patient coordinates over time
    S_t = Transform.from_matrix(upd.logical_from_patient)
    u = S_t.apply(r_pat[:, None])  # (T, S, 3)
    np.testing.assert_allclose(u.numpy(), np.broadcast_to(u[:1].numpy(), u.shape), atol=1e-8)
    # the directions and position describe S(t): rebuilding it gives the same matrix
    rebuilt = slice_matrix(upd.read_dir, upd.phase_dir, upd.slice_dir, upd.position)
    np.testing.assert_allclose(rebuilt.numpy(), upd.logical_from_patient.numpy(), atol=1e-9)
    Y = logical_cross_calibration(S0, X)
    B_ref = logical_motion(Y[None], device_motion(P, P[0])[:, None])
    np.testing.assert_allclose(upd.logical_motion.numpy(), B_ref.matrix.numpy(), atol=1e-8)
