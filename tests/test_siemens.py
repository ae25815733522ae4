"""Tests of the Siemens GSL slice geometry (mocorecon.geometry.siemens).

Expected vectors are worked out by hand from the GSL rules: initial phase ``p0`` per main
orientation, ``read0 = n x p0``, ``phase = cos(phi) p0 - sin(phi) read0``, ``read = n x phase``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from mocorecon.errors import InputError
from mocorecon.geometry.siemens import (
    GSL_EQUAL_TOLERANCE,
    classify_orientation,
    siemens_prs_directions,
    slice_matrix_from_siemens,
)

H = 1.0 / np.sqrt(2.0)
C15, S15 = np.cos(np.deg2rad(15.0)), np.sin(np.deg2rad(15.0))

# (normal, phi, orientation, read, phase); the slice is the normal itself.
HAND_CASES = [
    # transverse: p0 = (0, n_tra, -n_cor) = +P (A>>P), read0 = z x y = -x (toward R)
    ((0, 0, 1), 0.0, "transverse", (-1, 0, 0), (0, 1, 0)),
    ((0, 0, 1), np.pi / 2, "transverse", (0, 1, 0), (1, 0, 0)),
    # coronal: p0 = (n_cor, -n_sag, 0) = +L (R>>L), read0 = y x x = -z (toward F)
    ((0, 1, 0), 0.0, "coronal", (0, 0, -1), (1, 0, 0)),
    ((0, 1, 0), np.pi / 2, "coronal", (1, 0, 0), (0, 0, 1)),
    # sagittal: p0 = (-n_cor, n_sag, 0) = +P (A>>P), read0 = x x y = +z (toward H)
    ((1, 0, 0), 0.0, "sagittal", (0, 0, 1), (0, 1, 0)),
    ((1, 0, 0), np.pi / 2, "sagittal", (0, 1, 0), (0, 0, -1)),
    # flipped normals flip p0 with them: transverse (0, 0, -1) gives p0 = (0, -1, 0)
    ((0, 0, -1), 0.0, "transverse", (-1, 0, 0), (0, -1, 0)),
    ((-1, 0, 0), 0.0, "sagittal", (0, 0, 1), (0, -1, 0)),
    # a normal of any length is normalised first
    ((0, 0, 7.5), 0.0, "transverse", (-1, 0, 0), (0, 1, 0)),
]

# Ties of |components| (fGSLClassOri): transverse beats coronal and sagittal, coronal beats
# sagittal.
TIE_CASES = [
    # |sag| = |tra| > |cor|: transverse, p0 = (0, a, 0)/a, read0 = (a, 0, a) x (0, 1, 0)
    ((H, 0, H), 0.0, "transverse", (-H, 0, H), (0, 1, 0)),
    # |sag| = |cor| > |tra|: coronal, p0 = (a, -a, 0), read0 = (a, a, 0) x (a, -a, 0)
    ((H, H, 0), 0.0, "coronal", (0, 0, -1), (H, -H, 0)),
    # |cor| = |tra| > |sag|: transverse, p0 = (0, a, -a), read0 = (0, a, a) x (0, a, -a)
    ((0, H, H), 0.0, "transverse", (-1, 0, 0), (0, H, -H)),
]


def _check(normal, phi, orientation, read, phase):
    r, p, s = siemens_prs_directions(normal, phi)
    n = np.asarray(normal, dtype=float)
    assert classify_orientation(normal) == orientation
    np.testing.assert_allclose(r, read, atol=1e-12)
    np.testing.assert_allclose(p, phase, atol=1e-12)
    np.testing.assert_allclose(s, n / np.linalg.norm(n), atol=1e-12)
    for v in (r, p, s):
        assert v.dtype == np.float64 and v.shape == (3,)


@pytest.mark.parametrize("normal, phi, orientation, read, phase", HAND_CASES)
def test_hand_worked_pure_orientations(normal, phi, orientation, read, phase):
    _check(normal, phi, orientation, read, phase)


@pytest.mark.parametrize("normal, phi, orientation, read, phase", TIE_CASES)
def test_ties_follow_gsl_order(normal, phi, orientation, read, phase):
    _check(normal, phi, orientation, read, phase)


def test_all_components_equal_is_transverse():
    assert classify_orientation([1, -1, 1]) == "transverse"


def test_tie_tolerance_is_gsl_almost_equal():
    a = 0.6
    # |sag| above |tra| by less than the GSL tolerance: still a tie, so transverse wins
    assert classify_orientation([a + 0.5 * GSL_EQUAL_TOLERANCE, 0.1, a]) == "transverse"
    # by clearly more: sagittal
    assert classify_orientation([a + 20 * GSL_EQUAL_TOLERANCE, 0.1, a]) == "sagittal"
    # |sag| above |cor| within tolerance, both above |tra|: coronal wins over sagittal
    assert classify_orientation([a + 0.5 * GSL_EQUAL_TOLERANCE, -a, 0.1]) == "coronal"


def test_classify_batch_returns_array():
    out = classify_orientation([[1, 0, 0], [0, 1, 0], [0, 0, 1], [0.2, 0.5, 0.4]])
    assert isinstance(out, np.ndarray)
    assert out.tolist() == ["sagittal", "coronal", "transverse", "coronal"]


def test_oblique_frame_is_orthonormal_and_left_handed():
    normal = np.array([0.3, -0.5, 0.81])
    r, p, s = siemens_prs_directions(normal, 0.4)
    assert classify_orientation(normal) == "transverse"
    M = np.stack([r, p, s], axis=-1)
    np.testing.assert_allclose(M.T @ M, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(s, normal / np.linalg.norm(normal), atol=1e-12)
    # GSL: read = slice x phase, hence read x phase = -slice and det [read|phase|slice] = -1
    np.testing.assert_allclose(np.cross(r, p), -s, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(M), -1.0, atol=1e-12)


def test_slice_matrix_maps_position_and_axes():
    normal, phi, pos = np.array([0.3, -0.5, 0.81]), 0.4, np.array([12.5, -30.0, 41.0])
    S0 = slice_matrix_from_siemens(normal, phi, pos)
    assert S0.shape == (4, 4) and S0.dtype == torch.float64
    r, p, s = siemens_prs_directions(normal, phi)

    def logical(x):
        return (S0 @ torch.tensor([*x, 1.0], dtype=torch.float64))[:3].numpy()

    np.testing.assert_allclose(logical(pos), 0.0, atol=1e-12)
    np.testing.assert_allclose(logical(pos + r), [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(logical(pos + p), [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(logical(pos + 3 * s), [0, 0, 3], atol=1e-12)
    np.testing.assert_allclose(S0[3].numpy(), [0, 0, 0, 1])


def test_paper_sagittal_fov_rotated_15_degrees():
    # Zahneisen & Ernst: sagittal FOV rotated by 15 deg about the slice axis, off-centre
    # (19.3, 21.0, 10) mm.
    normal, phi, pos = [1.0, 0.0, 0.0], np.deg2rad(15.0), np.array([19.3, 21.0, 10.0])
    assert classify_orientation(normal) == "sagittal"
    r, p, s = siemens_prs_directions(normal, phi)
    p0 = np.array([0.0, 1.0, 0.0])  # initial sagittal phase (A>>P)
    np.testing.assert_allclose(np.degrees(np.arccos(p @ p0)), 15.0, atol=1e-9)
    # phase turns by -15 deg about the normal (right-hand rule): towards -H
    np.testing.assert_allclose(p, [0, C15, -S15], atol=1e-12)
    np.testing.assert_allclose(r, [0, S15, C15], atol=1e-12)
    np.testing.assert_allclose(np.cross(p0, p) @ s, -S15, atol=1e-12)
    S0 = slice_matrix_from_siemens(normal, phi, pos).numpy()
    np.testing.assert_allclose(S0[:3, :3], np.stack([r, p, s]), atol=1e-12)
    np.testing.assert_allclose(S0[:3, :3] @ pos + S0[:3, 3], 0.0, atol=1e-12)


def test_batched_matches_single_and_broadcasts():
    normals = np.array([[0, 0, 1], [0.2, 0.9, 0.1], [-0.8, 0.3, 0.3], [1, 0, 1]])
    phis = np.array([0.0, 0.3, -1.2, 2.0])
    pos = np.array([[1.0, 2.0, 3.0], [-4.0, 5.0, 6.0], [0.0, 0.0, 0.0], [7.0, -8.0, 9.0]])
    r, p, s = siemens_prs_directions(normals, phis)
    assert r.shape == p.shape == s.shape == (4, 3)
    S0 = slice_matrix_from_siemens(normals, phis, pos)
    assert S0.shape == (4, 4, 4)
    for i in range(4):
        ri, pi, si = siemens_prs_directions(normals[i], phis[i])
        np.testing.assert_allclose(r[i], ri, atol=1e-14)
        np.testing.assert_allclose(p[i], pi, atol=1e-14)
        np.testing.assert_allclose(s[i], si, atol=1e-14)
        torch.testing.assert_close(S0[i], slice_matrix_from_siemens(normals[i], phis[i], pos[i]))
    # one orientation, a stack of slice positions (2D multi-slice)
    stack = slice_matrix_from_siemens([0, 0, 1], 0.1, np.outer(np.arange(5.0), [0, 0, 4]))
    assert stack.shape == (5, 4, 4)
    torch.testing.assert_close(stack[:, :3, :3], stack[:1, :3, :3].expand(5, 3, 3))


@pytest.mark.parametrize(
    "normal, phi, pos",
    [
        ([0, 0, 0], 0.0, [0, 0, 0]),
        ([0, np.nan, 1], 0.0, [0, 0, 0]),
        ([0, np.inf, 1], 0.0, [0, 0, 0]),
        ([0, 1], 0.0, [0, 0, 0]),
        ([0, 0, 1], np.nan, [0, 0, 0]),
        ([0, 0, 1], 0.0, [0, np.inf, 0]),
        ([0, 0, 1], 0.0, [0, 0]),
        ([[0, 0, 1], [1, 0, 0]], [0.0, 0.1, 0.2], [0, 0, 0]),
        (["a", "b", "c"], 0.0, [0, 0, 0]),
    ],
)
def test_invalid_inputs_raise_one_line_input_error(normal, phi, pos):
    with pytest.raises(InputError) as info:
        slice_matrix_from_siemens(normal, phi, pos)
    assert "\n" not in str(info.value) and str(info.value)


finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)


@settings(max_examples=300, deadline=None)
@given(st.tuples(finite, finite, finite).filter(lambda v: np.linalg.norm(v) > 1e-3),
       st.floats(-2 * np.pi, 2 * np.pi))
def test_property_orthonormal_frame_and_rotation_sense(normal, phi):
    n = np.asarray(normal) / np.linalg.norm(normal)
    r, p, s = siemens_prs_directions(normal, phi)
    M = np.stack([r, p, s], axis=-1)
    np.testing.assert_allclose(M.T @ M, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(s, n, atol=1e-12)
    np.testing.assert_allclose(np.cross(r, p), -s, atol=1e-12)
    # the in-plane rotation turns the phi = 0 frame by -phi about the normal (scipy truth)
    r0, p0, _ = siemens_prs_directions(normal, 0.0)
    rot = Rotation.from_rotvec(-phi * n)
    np.testing.assert_allclose(rot.apply(p0), p, atol=1e-12)
    np.testing.assert_allclose(rot.apply(r0), r, atol=1e-12)
    # the main orientation is an axis of largest |component| (up to the GSL tolerance)
    axis = ["sagittal", "coronal", "transverse"].index(classify_orientation(normal))
    assert abs(n[axis]) >= np.abs(n).max() - GSL_EQUAL_TOLERANCE
    # p0 has no sagittal component for transverse slices and no transverse component for
    # sagittal and coronal ones
    zero_axis = {0: 2, 1: 2, 2: 0}[axis]
    assert p0[zero_axis] == 0.0


TWIX = Path(__file__).resolve().parents[2] / "shared" / "data" / "twix" / "gre.dat"


@pytest.mark.skipif(not TWIX.exists(), reason="real twix data (../shared/data) not available")
def test_matches_mdh_quaternion_of_real_twix():
    """Protocol geometry reproduces the MDH slice quaternion (columns phase, read, slice)."""
    twixtools = pytest.importorskip("twixtools")
    meas = twixtools.read_twix(str(TWIX), verbose=False)[-1]
    sl = meas["hdr"]["MeasYaps"]["sSliceArray"]["asSlice"][0]
    keys = ("dSag", "dCor", "dTra")
    normal = [sl["sNormal"].get(k, 0.0) for k in keys]
    position = [sl.get("sPosition", {}).get(k, 0.0) for k in keys]
    phi = sl.get("dInPlaneRot", 0.0)
    mdh = next(m for m in meas["mdb"] if m.is_image_scan()).mdh.SliceData
    quat = np.asarray(mdh.Quaternion, dtype=float)  # (W, X, Y, Z)
    prs = Rotation.from_quat(quat, scalar_first=True).as_matrix()
    r, p, s = siemens_prs_directions(normal, phi)
    np.testing.assert_allclose(p, prs[:, 0], atol=1e-6)
    np.testing.assert_allclose(r, prs[:, 1], atol=1e-6)
    np.testing.assert_allclose(s, prs[:, 2], atol=1e-6)
    np.testing.assert_allclose(
        position, [mdh.SlicePos.Sag, mdh.SlicePos.Cor, mdh.SlicePos.Tra], atol=1e-4)
    S0 = slice_matrix_from_siemens(normal, phi, position).numpy()
    np.testing.assert_allclose(S0[:3, :3] @ np.asarray(position) + S0[:3, 3], 0.0, atol=1e-9)
