"""Pose interpolation against scipy's Slerp (independent truth)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation, Slerp

from mocorecon import Transform, interpolate_poses
from mocorecon.errors import InputError
from mocorecon.motion.interpolation import PoseLog


def _poses(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, Transform]:
    rng = np.random.default_rng(seed)
    times = np.cumsum(rng.uniform(0.01, 0.05, size=n)) + 1000.0  # large offset: float64 needed
    rot = Rotation.random(n, random_state=seed)
    t = rng.normal(scale=10, size=(n, 3))
    q = rot.as_quat(scalar_first=True)
    q[::2] *= -1  # sign flips as in real logs
    return times, t, Transform.from_quaternion(torch.from_numpy(q), torch.from_numpy(t))


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000))
def test_matches_scipy_slerp(seed: int) -> None:
    times, t, P = _poses(8, seed)
    rng = np.random.default_rng(seed + 1)
    query = np.sort(rng.uniform(times[0], times[-1], size=50))
    query[0], query[-1] = times[0], times[-1]
    out = interpolate_poses(times, P, query)
    ref_rot = Slerp(times, Rotation.from_matrix(P.rotation.numpy()))(query).as_matrix()
    np.testing.assert_allclose(out.rotation.numpy(), ref_rot, atol=1e-9)
    ref_t = np.stack([np.interp(query, times, t[:, i]) for i in range(3)], -1)
    np.testing.assert_allclose(out.translation.numpy(), ref_t, atol=1e-9)
    assert isinstance(out, Transform)


def test_tensor_in_tensor_out_and_sample_hits() -> None:
    times, _, P = _poses(5, 3)
    out = interpolate_poses(torch.from_numpy(times), P.matrix, torch.from_numpy(times))
    assert isinstance(out, torch.Tensor)
    np.testing.assert_allclose(out.numpy(), P.matrix.numpy(), atol=1e-10)


def test_nearly_equal_quaternions_are_stable() -> None:
    q = torch.tensor([[1.0, 0, 0, 0], [1.0, 1e-9, 0, 0]], dtype=torch.float64)
    P = Transform.from_quaternion(q, torch.zeros(2, 3, dtype=torch.float64))
    out = interpolate_poses([0.0, 1.0], P, [0.5])
    assert torch.isfinite(out.matrix).all()
    np.testing.assert_allclose(out.rotation.numpy()[0], np.eye(3), atol=1e-8)


def test_shorter_arc_with_sign_flip() -> None:
    # 170 deg and -170 deg about z: halfway along the shorter arc is 180 deg, not 0.
    r = Rotation.from_euler("z", [[170], [190]], degrees=True)
    q = r.as_quat(scalar_first=True)
    q[1] *= -1
    P = Transform.from_quaternion(torch.from_numpy(q))
    out = interpolate_poses([0.0, 1.0], P, [0.5])
    angle = Rotation.from_matrix(out.rotation.numpy()).as_euler("zyx", degrees=True)[0, 0]
    assert abs(abs(angle) - 180.0) < 1e-6


def test_errors_and_clamp() -> None:
    times, _, P = _poses(4, 1)
    with pytest.raises(InputError, match=r"outside the log span \[1000\.\d+, 1000\.\d+\] s"):
        interpolate_poses(times, P, [times[-1] + 1.0])
    clamped = interpolate_poses(times, P, [times[0] - 5.0, times[-1] + 5.0], out_of_range="clamp")
    np.testing.assert_allclose(clamped.matrix.numpy()[0], P.matrix.numpy()[0], atol=1e-12)
    np.testing.assert_allclose(clamped.matrix.numpy()[1], P.matrix.numpy()[-1], atol=1e-12)
    with pytest.raises(InputError, match="duplicate times at sample 2"):
        interpolate_poses(np.array([0.0, 1.0, 1.0, 2.0]), P, [0.5])
    with pytest.raises(InputError, match="unsorted"):
        interpolate_poses(np.array([0.0, 2.0, 1.0, 3.0]), P, [0.5])
    with pytest.raises(InputError, match="out_of_range"):
        interpolate_poses(times, P, [times[0]], out_of_range="wrap")  # type: ignore[arg-type]


def test_float64_time_precision() -> None:
    """Scanner clocks reach 1e5 s: float32 would round 1 ms steps away."""
    times = 86_400.0 + np.array([0.0, 0.002])
    P = Transform.from_translation(torch.tensor([[0.0, 0, 0], [2.0, 0, 0]], dtype=torch.float64))
    out = interpolate_poses(times, P, [86_400.0005])
    np.testing.assert_allclose(out.translation.numpy(), [[0.5, 0, 0]], atol=1e-9)


def test_pose_log_matches_scipy_clamps_checks_and_is_differentiable_in_time() -> None:
    times, t, P = _poses(8, 11)
    log = PoseLog(torch.from_numpy(times), P.matrix)
    query = np.concatenate([[times[0] - 3.0], np.linspace(times[0], times[-1], 40), [times[-1] + 3.0]])
    out = log.at(torch.from_numpy(query)).numpy()
    inside = np.clip(query, times[0], times[-1])  # clamped to the end poses outside the log
    ref_rot = Slerp(times, Rotation.from_matrix(P.rotation.numpy()))(inside).as_matrix()
    np.testing.assert_allclose(out[:, :3, :3], ref_rot, atol=1e-9)
    ref_t = np.stack([np.interp(inside, times, t[:, i]) for i in range(3)], -1)
    np.testing.assert_allclose(out[:, :3, 3], ref_t, atol=1e-9)
    # d(translation)/d(time) inside a segment is the segment's velocity
    tq = torch.tensor([0.5 * (times[2] + times[3])], dtype=torch.float64, requires_grad=True)
    log.at(tq)[0, 0, 3].backward()
    np.testing.assert_allclose(tq.grad.item(), (t[3, 0] - t[2, 0]) / (times[3] - times[2]), rtol=1e-9)
    with pytest.raises(InputError, match="unsorted"):
        PoseLog(torch.tensor([0.0, 2.0, 1.0, 3.0], dtype=torch.float64), P.matrix[:4])
