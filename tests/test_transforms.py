"""Transform and rotation conversions against scipy (independent truth) and paper identities."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.spatial.transform import Rotation

from mocorecon import Transform
from mocorecon.errors import InputError
from mocorecon.geometry import matrix_to_quaternion, quaternion_to_matrix, rotation_angle

finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
quats = arrays(np.float64, (5, 4), elements=finite).filter(
    lambda q: np.all(np.linalg.norm(q, axis=-1) > 1e-2))
trans = arrays(np.float64, (5, 3), elements=st.floats(-100, 100, allow_nan=False))


def _rigid(q: np.ndarray, t: np.ndarray) -> Transform:
    return Transform.from_quaternion(torch.from_numpy(q), torch.from_numpy(t))


@settings(max_examples=40, deadline=None)
@given(quats)
def test_quaternion_to_matrix_matches_scipy(q: np.ndarray) -> None:
    R = quaternion_to_matrix(torch.from_numpy(q)).numpy()
    R_ref = Rotation.from_quat(q, scalar_first=True).as_matrix()
    np.testing.assert_allclose(R, R_ref, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(quats)
def test_quaternion_round_trip_canonical(q: np.ndarray) -> None:
    q_unit = q / np.linalg.norm(q, axis=-1, keepdims=True)
    q_back = matrix_to_quaternion(quaternion_to_matrix(torch.from_numpy(q))).numpy()
    assert np.all(q_back[:, 0] >= -1e-12)
    # same rotation up to sign, and canonical sign agrees with flipping to w >= 0
    dots = np.abs(np.sum(q_back * q_unit, axis=-1))
    np.testing.assert_allclose(dots, 1.0, atol=1e-9)
    ref = Rotation.from_quat(q, scalar_first=True).as_quat(canonical=True, scalar_first=True)
    ok = np.abs(ref[:, 0]) > 1e-9
    np.testing.assert_allclose(q_back[ok], ref[ok], atol=1e-9)


def test_matrix_to_quaternion_near_pi() -> None:
    rotvec = np.array([[np.pi, 0, 0], [0, np.pi - 1e-9, 0], [1.0, 1.0, 1.0]])
    rotvec[2] *= np.pi / np.linalg.norm(rotvec[2])
    R = Rotation.from_rotvec(rotvec).as_matrix()
    q = matrix_to_quaternion(torch.from_numpy(R))
    np.testing.assert_allclose(quaternion_to_matrix(q).numpy(), R, atol=1e-9)


@pytest.mark.parametrize("seq", ["xyz", "XYZ", "zyx", "ZXZ", "xy", "Y"])
def test_from_euler_matches_scipy(seq: str, rng: np.random.Generator) -> None:
    angles = rng.uniform(-np.pi, np.pi, size=(7, len(seq)))
    A = Transform.from_euler(seq, torch.from_numpy(angles))
    np.testing.assert_allclose(A.rotation.numpy(),
                               Rotation.from_euler(seq, angles).as_matrix(), atol=1e-12)
    A_deg = Transform.from_euler(seq, torch.from_numpy(np.rad2deg(angles)), degrees=True)
    np.testing.assert_allclose(A_deg.matrix.numpy(), A.matrix.numpy(), atol=1e-12)


def test_from_axis_angle_matches_scipy(rng: np.random.Generator) -> None:
    rotvec = rng.normal(size=(6, 3))
    rotvec[0] = 0.0
    rotvec[1] = 1e-9
    A = Transform.from_axis_angle(torch.from_numpy(rotvec))
    np.testing.assert_allclose(A.rotation.numpy(), Rotation.from_rotvec(rotvec).as_matrix(),
                               atol=1e-12)
    axis, angle = rotvec[2:], np.linalg.norm(rotvec[2:], axis=-1)
    B = Transform.from_axis_angle(torch.from_numpy(axis * 3.0), torch.from_numpy(angle))
    np.testing.assert_allclose(B.matrix.numpy(), A.matrix[2:].numpy(), atol=1e-12)
    np.testing.assert_allclose(rotation_angle(A.rotation[2:]).numpy(), angle, atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(quats, trans)
def test_inverse_closed_form(q: np.ndarray, t: np.ndarray) -> None:
    A = _rigid(q, t)
    np.testing.assert_allclose(A.inverse().matrix.numpy(), np.linalg.inv(A.matrix.numpy()),
                               atol=1e-9)
    np.testing.assert_allclose((A @ A.inverse()).matrix.numpy(), np.broadcast_to(np.eye(4), (5, 4, 4)),
                               atol=1e-9)


def test_affine_inverse_and_rigidity(rng: np.random.Generator) -> None:
    F = np.eye(3) + 0.3 * rng.normal(size=(4, 3, 3))
    A = Transform.from_rotation_translation(torch.from_numpy(F), torch.from_numpy(rng.normal(size=(4, 3))))
    assert not A.is_rigid().any()
    np.testing.assert_allclose(A.inverse().matrix.numpy(), np.linalg.inv(A.matrix.numpy()), atol=1e-9)
    assert _rigid(np.array([[1.0, 0, 0, 0]]), np.zeros((1, 3))).is_rigid().all()
    mirror = Transform.from_rotation_translation(torch.diag(torch.tensor([1.0, 1.0, -1.0])))
    assert not mirror.is_rigid()


@settings(max_examples=30, deadline=None)
@given(quats, trans, quats, trans, quats, trans)
def test_composition_associative_and_order(q1, t1, q2, t2, q3, t3) -> None:
    A, B, C = _rigid(q1, t1), _rigid(q2, t2), _rigid(q3, t3)
    np.testing.assert_allclose(((A @ B) @ C).matrix.numpy(), (A @ (B @ C)).matrix.numpy(), atol=1e-8)
    p = torch.from_numpy(np.asarray(t3))
    # A @ B means "B first, then A"
    np.testing.assert_allclose((A @ B).apply(p).numpy(), A.apply(B.apply(p)).numpy(), atol=1e-8)
    ref = Rotation.from_quat(q1, scalar_first=True) * Rotation.from_quat(q2, scalar_first=True)
    np.testing.assert_allclose((A @ B).rotation.numpy(), ref.as_matrix(), atol=1e-10)


@settings(max_examples=30, deadline=None)
@given(quats, trans, arrays(np.float64, (5, 3), elements=st.floats(-50, 50)),
       arrays(np.float64, (5, 3), elements=st.floats(-2, 2)),
       arrays(np.float64, (5,), elements=st.floats(-3, 3)))
def test_eq13_augmented_kspace_identity(q, t, r0, k, phi0) -> None:
    """Paper Eq. 13: r0_aug . (A^T k4) = (A r0) . k + phi0."""
    A = _rigid(q, t)
    k4 = torch.from_numpy(np.concatenate([k, phi0[:, None]], axis=-1))
    kt = A.transform_kspace(k4).numpy()
    r0_aug = np.concatenate([r0, np.ones((5, 1))], axis=-1)
    lhs = np.sum(r0_aug * kt, axis=-1)
    rhs = np.sum(A.apply(torch.from_numpy(r0)).numpy() * k, axis=-1) + phi0
    np.testing.assert_allclose(lhs, rhs, rtol=1e-9, atol=1e-7)
    # components: (R^T k, d.k + phi0)
    R = Rotation.from_quat(q, scalar_first=True).as_matrix()
    np.testing.assert_allclose(kt[:, :3], np.einsum("nji,nj->ni", R, k), atol=1e-10)
    np.testing.assert_allclose(kt[:, 3], np.sum(t * k, -1) + phi0, rtol=1e-9, atol=1e-7)


def test_apply_broadcasting_and_direction() -> None:
    A = Transform.from_euler("z", torch.tensor([[np.pi / 2], [np.pi]], dtype=torch.float64),
                             t=torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64))
    pts = torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    out = A.apply(pts)
    np.testing.assert_allclose(out.numpy(), [[1, 3, 3], [0, 2, 3]], atol=1e-12)
    np.testing.assert_allclose(A.apply_direction(pts).numpy(), [[0, 1, 0], [-1, 0, 0]], atol=1e-12)
    many = torch.zeros(2, 10, 3, dtype=torch.float64)
    assert A[:, None].apply(many).shape == (2, 10, 3)


def test_gradcheck_quaternion_translation_through_kspace() -> None:
    q = torch.tensor([0.9, 0.1, -0.3, 0.2], dtype=torch.float64, requires_grad=True)
    t = torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64, requires_grad=True)
    k4 = torch.randn(6, 4, dtype=torch.float64)

    def f(q_: torch.Tensor, t_: torch.Tensor) -> torch.Tensor:
        return Transform.from_quaternion(q_, t_).transform_kspace(k4)

    assert torch.autograd.gradcheck(f, (q, t))

    def g(q_: torch.Tensor) -> torch.Tensor:
        return matrix_to_quaternion(quaternion_to_matrix(q_))

    assert torch.autograd.gradcheck(g, (q,))


def test_identity_dtype_device_and_immutability() -> None:
    eye = Transform.identity((2, 3), dtype=torch.float32)
    assert eye.matrix.shape == (2, 3, 4, 4) and eye.dtype == torch.float32
    with pytest.raises(AttributeError):
        eye.foo = 1  # type: ignore[attr-defined]
    assert np.asarray(Transform.identity()).shape == (4, 4)


@pytest.mark.parametrize(
    "bad, match",
    [
        (torch.zeros(3, 3), "shape"),
        (torch.full((4, 4), float("nan")), "non-finite"),
        (torch.ones(4, 4), "last row"),
    ],
)
def test_validation_errors(bad: torch.Tensor, match: str) -> None:
    with pytest.raises(InputError, match=match):
        Transform.from_matrix(bad)


def test_quaternion_validation() -> None:
    with pytest.raises(InputError, match="zero norm"):
        Transform.from_quaternion(torch.zeros(4))
    with pytest.raises(InputError, match="non-finite"):
        Transform.from_quaternion(torch.tensor([1.0, float("inf"), 0, 0]))
    with pytest.raises(InputError, match="not rigid"):
        Transform.from_rotation_translation(2 * torch.eye(3)).to_quaternion()
    with pytest.raises(InputError, match="euler"):
        Transform.from_euler("xYz", torch.zeros(3))
