"""Tracking-log and cross-calibration I/O (mocorecon.io.tracking), DESIGN section 5."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mocorecon.errors import InputError
from mocorecon.io.tracking import (
    TrackingLog,
    TrackingWarning,
    detect_format,
    read_cross_calibration,
    read_tracking,
    write_cross_calibration,
    write_tracking_csv,
    write_tracking_xpace,
)

XPACE_DIR = Path(__file__).resolve().parents[2] / "shared" / "data" / "xpace"

CSV_HEADER = "time,tx,ty,tz,qw,qx,qy,qz"


def _xpace(name: str) -> Path:
    path = XPACE_DIR / name
    if not path.is_file():
        pytest.skip(f"real XPACE data not available ({path})")
    return path


def _random_series(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    times = 1234.5 + np.cumsum(rng.uniform(0.005, 0.05, n))
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    t = rng.uniform(-50, 50, size=(n, 3))
    return times, q, t


def _truth(q_wxyz: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Independent reference poses from scipy (scalar-first quaternions)."""
    m = np.tile(np.eye(4), (len(q_wxyz), 1, 1))
    m[:, :3, :3] = Rotation.from_quat(q_wxyz, scalar_first=True).as_matrix()
    m[:, :3, 3] = t
    return m


def _assert_rigid(poses: np.ndarray, tol: float = 1e-9) -> None:
    R = poses[:, :3, :3]
    dev = np.abs(np.swapaxes(R, 1, 2) @ R - np.eye(3)).max()
    assert dev < tol
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=tol)
    np.testing.assert_array_equal(poses[:, 3], np.tile([0.0, 0.0, 0.0, 1.0], (len(poses), 1)))


def _write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


# ------------------------------------------------------------------------------ round trips


def test_csv_round_trip(tmp_path):
    times, q, t = _random_series(50)
    q[::3] *= -1  # sign flips are the same rotation
    path = tmp_path / "log.csv"
    write_tracking_csv(path, times, q, t)
    assert detect_format(path) == "csv"
    log = read_tracking(path, "csv")
    assert isinstance(log, TrackingLog)
    assert log.format == "csv" and log.source == str(path) and log.n_missing == 0
    assert log.times_s.dtype == np.float64 and log.poses.dtype == np.float64
    np.testing.assert_array_equal(log.times_s, times)  # exact: float64 text round trip
    np.testing.assert_allclose(log.poses, _truth(q, t), atol=1e-12)
    assert log.frame_ids is None and log.initial_pose is None
    # auto detection gives the same
    np.testing.assert_array_equal(read_tracking(path, "auto").poses, log.poses)
    assert not list(tmp_path.glob(".*tmp"))  # atomic writer left no temp file


def test_csv_whitespace_header_and_comments(tmp_path):
    text = (
        "  time, tx, ty, tz, qw, qx, qy, qz  \n"
        "# a comment\n"
        "\n"
        "0.0, 1, 2, 3, 1, 0, 0, 0\r\n"
        "0.5, 0, 0, 0, 0, 0, 0, 1\n"
    )
    log = read_tracking(_write(tmp_path, "ws.csv", text), "auto")
    assert log.format == "csv"
    np.testing.assert_array_equal(log.times_s, [0.0, 0.5])
    np.testing.assert_allclose(log.poses[0, :3, 3], [1, 2, 3])
    np.testing.assert_allclose(log.poses[1, :3, :3], np.diag([-1.0, -1.0, 1.0]), atol=1e-15)


def test_csv_non_unit_quaternion_is_normalised(tmp_path):
    ok = _write(tmp_path, "near.csv", f"{CSV_HEADER}\n0,0,0,0,1.0004,0,0,0\n")
    log = read_tracking(ok, "csv")  # within 1e-3: silently normalised
    np.testing.assert_allclose(log.poses[0], np.eye(4), atol=1e-15)

    far = _write(tmp_path, "far.csv", f"{CSV_HEADER}\n0,0,0,0,1,0,0,0\n1,0,0,0,0,0,0,2\n")
    with pytest.warns(TrackingWarning, match=r"far\.csv: 1 quaternion.*line 3.*normalised"):
        log = read_tracking(far, "csv")
    np.testing.assert_allclose(log.poses[1, :3, :3], np.diag([-1.0, -1.0, 1.0]), atol=1e-15)


def test_xpace_round_trip(tmp_path):
    times, q, t = _random_series(40, seed=1)
    times = np.round(times * 1e6) / 1e6  # XPACE stores integer microseconds
    q0 = np.array([-0.358471995, -0.217027535, -0.608270536, -0.674094825])
    q0 /= np.linalg.norm(q0)
    t0 = np.array([-72.69, -46.783, -137.53])
    path = tmp_path / "xpace_001.log"
    write_tracking_xpace(path, times, q, t, initial_pose_q=q0, initial_pose_t=t0,
                         missing_every=7)
    assert detect_format(path) == "xpace"
    log = read_tracking(path, "xpace")
    assert log.format == "xpace"
    assert len(log) == 40
    assert log.n_missing == 40 // 7
    np.testing.assert_allclose(log.times_s, times, rtol=0, atol=1e-9)
    np.testing.assert_allclose(log.poses, _truth(q, t), atol=1e-12)
    np.testing.assert_array_equal(log.frame_ids, np.arange(1, 41))
    np.testing.assert_allclose(log.initial_pose, _truth(q0[None], t0[None])[0], atol=1e-12)
    np.testing.assert_allclose(log.absolute_poses(), log.poses @ log.initial_pose)


def test_xpace_default_initial_pose_is_identity(tmp_path):
    times, q, t = _random_series(3, seed=2)
    path = tmp_path / "x.log"
    write_tracking_xpace(path, times, q, t)
    log = read_tracking(path, "auto")
    np.testing.assert_allclose(log.initial_pose, np.eye(4), atol=0)
    assert log.n_missing == 0


def test_matrices_round_trip(tmp_path):
    times, q, t = _random_series(30, seed=3)
    poses = _truth(q, t)
    lines = ["# time then 16 row-major entries", ""]
    lines += [" ".join(repr(float(v)) for v in (ti, *p.ravel())) for ti, p in zip(times, poses)]
    path = _write(tmp_path, "poses.txt", "\n".join(lines) + "\n")
    assert detect_format(path) == "matrices"
    log = read_tracking(path, "matrices")
    assert log.format == "matrices" and log.n_missing == 0
    np.testing.assert_array_equal(log.times_s, times)
    np.testing.assert_array_equal(log.poses, poses)


def test_matrices_accept_affine(tmp_path):
    shear = np.eye(4)
    shear[0, 1] = 0.1
    text = "0 " + " ".join(map(str, shear.ravel())) + "\n"
    log = read_tracking(_write(tmp_path, "aff.txt", text), "matrices")
    np.testing.assert_array_equal(log.poses[0], shear)


def test_xpace_composition_matches_xpacetools():
    """Absolute pose = relative @ initial, checked against the XPaceTools unit-test numbers."""
    q_rel = np.array([0.99999994, -0.000302374596, -0.000111433073, -7.44677818e-05])
    t_rel = np.array([-0.023077, 0.115193, -0.134609])
    q_init = np.array([-0.757247959, 0.648970242, 0.0581997974, -0.0450109512])
    t_init = np.array([11.556, 142.285, 190.512])
    log = TrackingLog(times_s=np.array([0.0]), poses=_truth(q_rel[None], t_rel[None]),
                      format="xpace", source="<test>", initial_pose=_truth(q_init[None],
                                                                           t_init[None])[0])
    absolute = log.absolute_poses()[0]
    np.testing.assert_allclose(absolute[:3, 3], [11.5116732530409, 142.5136587068272,
                                                 190.2938810000333], rtol=1e-6)
    q_abs = Rotation.from_matrix(absolute[:3, :3]).as_quat(scalar_first=True)
    expected = np.array([-0.757048547933802, 0.649208525325884, 0.058222238832546,
                         -0.044899839315438])
    expected /= np.linalg.norm(expected)  # the logged inputs are unit only to ~1e-8
    assert abs(abs(q_abs @ expected) - 1) < 1e-9


# ------------------------------------------------------------------------- real XPACE logs


def test_real_xpace_021():
    path = _xpace("xpace_021.log")  # CRLF line endings, 6,391 lines
    log = read_tracking(path, "auto")
    assert log.format == "xpace"
    lines = path.read_text().splitlines()
    n_data = sum(1 for ln in lines if ln[:1].isdigit())
    n_gaps = sum(1 for ln in lines if ln.startswith("["))
    assert (n_data, n_gaps) == (4213, 2170)
    assert len(lines) == n_data + n_gaps + 8  # 7 header comments and the @ line
    assert len(log) == n_data and log.n_missing == n_gaps
    assert np.all(np.diff(log.times_s) > 0)
    assert log.times_s[0] == pytest.approx(2687.970876, abs=1e-9)
    assert 1.0 / np.median(np.diff(log.times_s)) == pytest.approx(60.0, rel=0.01)
    assert log.frame_ids[0] == 200341 and np.all(np.diff(log.frame_ids) > 0)
    _assert_rigid(log.poses)
    _assert_rigid(log.initial_pose[None])
    np.testing.assert_allclose(log.initial_pose[:3, 3], [-72.69, -46.783, -137.53])
    # First sample: 0.02327 0.045986 0.067551 ( 3.86e-05 -2.07e-05 -1.26e-05 ) -1
    np.testing.assert_allclose(log.poses[0, :3, 3], [0.02327, 0.045986, 0.067551])
    # Small head motion: well under a millimetre-scale drift and a fraction of a degree.
    assert np.abs(log.poses[:, :3, 3]).max() < 2.0
    angles = Rotation.from_matrix(log.poses[:, :3, :3]).magnitude()
    assert np.degrees(angles).max() < 1.0


def test_real_xpace_small2_counts_missing():
    log = read_tracking(_xpace("xpace_small2.log"), "xpace")  # LF copy of the 021 start
    assert (len(log), log.n_missing) == (7, 4)


def test_real_xpace_zero_movement():
    log = read_tracking(_xpace("xpace_zero_movement.log"), "xpace")
    assert len(log) == 1001 and log.n_missing == 0
    assert np.abs(log.poses[:, :3, 3]).max() < 1e-12
    assert Rotation.from_matrix(log.poses[:, :3, :3]).magnitude().max() < 1e-12
    assert np.median(np.diff(log.times_s)) == pytest.approx(0.02, abs=1e-9)


def test_real_xpace_x_movement():
    log = read_tracking(_xpace("xpace_x_movement.log"), "xpace")
    assert len(log) == 1001
    trans = log.poses[:, :3, 3]
    span = trans.max(axis=0) - trans.min(axis=0)
    assert int(np.argmax(span)) == 0
    assert span[0] == pytest.approx(1.0) and span[1:].max() < 1e-12
    assert np.all(np.diff(trans[:, 0]) > 0)  # monotone 1 um steps along x
    assert Rotation.from_matrix(log.poses[:, :3, :3]).magnitude().max() < 1e-12


def test_real_xpace_too_small():
    """The truncated XPaceTools test file still holds two complete samples: read them."""
    log = read_tracking(_xpace("xpace_too_small.log"), "auto")
    assert len(log) == 2 and log.n_missing == 0
    np.testing.assert_allclose(log.times_s, [318.526901, 318.550525])
    np.testing.assert_array_equal(log.frame_ids, [210520, 210522])
    np.testing.assert_allclose(log.initial_pose[:3, 3], [11.556, 142.285, 190.512])


def test_xpace_header_only_is_an_error(tmp_path):
    text = "\n".join(_xpace("xpace_too_small.log").read_text().splitlines()[:8]) + "\n"
    path = _write(tmp_path, "cut.log", text)
    with pytest.raises(InputError, match=r"^\S*cut\.log: no valid data lines"):
        read_tracking(path, "xpace")


XPACE_HEAD = (
    "# libXPACE log file\n"
    "@1 2 3 ( 0 0 0 ) 1\n"
)


def test_xpace_status_and_decision(tmp_path):
    text = XPACE_HEAD + (
        "1 1000000 0 0 0 ( 0 0 0 ) 1 + 0 0 *\n"
        "2 1016667 0 0 0 ( 0 0 0 ) 1 ~ 0 0 +\n"  # suspect: kept
        "3 1033333 -.-- 0 0 ( 0 0 0 ) 1 ! 0 0 *\n"  # error: missing
        "4 1050000 0 0 0 ( 0 0 0 ) 1 + 0 0 -\n"  # rejected: missing
        "[2] - -.-- -.-- -.-- ( -.-- -.-- -.-- ) -.-- - -.-- -.-- -\n"
        "5 1066667 0 0 0 ( 0 0 0 ) -1 + 0 0 *\n"
    )
    log = read_tracking(_write(tmp_path, "st.log", text), "xpace")
    np.testing.assert_array_equal(log.frame_ids, [1, 2, 5])
    assert log.n_missing == 3
    np.testing.assert_allclose(log.poses, np.tile(np.eye(4), (3, 1, 1)), atol=0)


def test_xpace_lines_may_carry_fields_after_the_status(tmp_path):
    """DESIGN: data lines are 'frame time_us x y z ( qx qy qz ) q0 status ...': 12 fields at
    least; the decision is the 15th (without it: off), later fields are ignored."""
    text = XPACE_HEAD + (
        "1 1000000 0 0 0 ( 0 0 0 ) 1 +\n"  # 12: no decision
        "2 1016667 1 0 0 ( 0 0 0 ) 1 + 0.5\n"  # 13
        "3 1033333 2 0 0 ( 0 0 0 ) 1 + 0.5 0.1\n"  # 14
        "4 1050000 3 0 0 ( 0 0 0 ) 1 + 0.5 0.1 - extra 7\n"  # 17: rejected, extras ignored
        "5 1066667 4 0 0 ( 0 0 0 ) 1 + 0.5 0.1 + extra\n"  # 16: accepted
    )
    log = read_tracking(_write(tmp_path, "wide.log", text), "xpace")
    np.testing.assert_array_equal(log.frame_ids, [1, 2, 3, 5])
    assert log.n_missing == 1
    np.testing.assert_allclose(log.poses[:, 0, 3], [0.0, 1.0, 2.0, 4.0], atol=1e-12)  # relative to the initial pose
    # a last line with fewer fields than the lines before it was cut off (its decision lost)
    cut = XPACE_HEAD + "1 1000000 0 0 0 ( 0 0 0 ) 1 + 0 0 *\n2 1016667 1 0 0 ( 0 0 0 ) 1 + 0.5\n"
    with pytest.warns(TrackingWarning, match=r"cut\.log:4: 13 fields where the lines before have 15.*truncated"):
        log = read_tracking(_write(tmp_path, "cut.log", cut), "xpace")
    assert list(log.frame_ids) == [1] and log.n_missing == 1
    with pytest.raises(InputError, match=r"short\.log:3: expected 'frame time_us .* got 11"):
        read_tracking(_write(tmp_path, "short.log", XPACE_HEAD + "1 1000000 0 0 0 ( 0 0 0 ) 1\n"), "xpace")


def test_xpace_truncated_last_line_is_dropped_with_warning(tmp_path):
    text = XPACE_HEAD + "1 1000000 0 0 0 ( 0 0 0 ) 1 + 0 0 *\n2 1016667 0.1 0 0 ( 0"
    with pytest.warns(TrackingWarning, match=r"tr\.log:4: .*truncated last line"):
        log = read_tracking(_write(tmp_path, "tr.log", text), "xpace")
    assert len(log) == 1 and log.n_missing == 1


@pytest.mark.parametrize(
    ("body", "match"),
    [
        ("1 1000000 0 0 0 ( 0 0 0 ) 1 ? 0 0 *\n", r"bad\.log:3: unknown status '\?'"),
        ("1 1000000 0 0 0 ( 0 0 0 ) 1 + 0 0 x\n", r"bad\.log:3: unknown accept decision"),
        ("1 1000000 0 0 0 ( 0 0 0 ) 0 + 0 0 *\n2 2000000 0 0 0 ( 0 0 0 ) 1 + 0 0 *\n",
         r"bad\.log:3: quaternion has zero norm"),
        ("1 1000000 0 nan 0 ( 0 0 0 ) 1 + 0 0 *\n2 2000000 0 0 0 ( 0 0 0 ) 1 + 0 0 *\n",
         r"bad\.log:3: y is not finite"),
        ("1 2000000 0 0 0 ( 0 0 0 ) 1 + 0 0 *\n2 1000000 0 0 0 ( 0 0 0 ) 1 + 0 0 *\n",
         r"bad\.log:4: decreasing time"),
        ("1 1000000 0 0 0 0 0 0 1 + 0 0 *\n2 2000000 0 0 0 ( 0 0 0 ) 1 + 0 0 *\n",
         r"bad\.log:3: expected 'frame time_us"),
    ],
)
def test_xpace_errors(tmp_path, body, match):
    path = _write(tmp_path, "bad.log", XPACE_HEAD + body)
    with pytest.raises(InputError, match=match):
        read_tracking(path, "xpace")


def test_xpace_structure_errors(tmp_path):
    with pytest.raises(InputError, match=r"a\.log:1: not a libXPACE log"):
        read_tracking(_write(tmp_path, "a.log", "# some log\n@0 0 0 ( 0 0 0 ) 1\n"), "xpace")
    no_init = "# libXPACE log file\n1 1000000 0 0 0 ( 0 0 0 ) 1 + 0 0 *\n"
    with pytest.raises(InputError, match=r"b\.log:2: data line before the initial pose"):
        read_tracking(_write(tmp_path, "b.log", no_init), "xpace")
    with pytest.raises(InputError, match=r"c\.log:3: second initial pose \(first at line 2\)"):
        read_tracking(_write(tmp_path, "c.log", XPACE_HEAD + "@0 0 0 ( 0 0 0 ) 1\n"), "xpace")


# ---------------------------------------------------------------------------------- errors


@pytest.mark.parametrize(
    ("row", "match"),
    [
        ("1.0,0,0,0,1,0,0", r"expected 8 comma-separated fields .* got 7"),
        ("1.0,0,0,abc,1,0,0,0", r"tz is not a number: 'abc'"),
        ("1.0,0,0,0,nan,0,0,0", r"qw is not finite: 'nan'"),
        ("1.0,inf,0,0,1,0,0,0", r"tx is not finite"),
        ("2.0,0,0,0,0,0,0,0", r"quaternion has zero norm"),
        ("0.5,0,0,0,1,0,0,0", r"decreasing time 0\.5 s \(previous sample, line 3"),
        ("1.0,0,0,0,1,0,0,0", r"duplicate time"),
    ],
)
def test_csv_row_errors_name_file_and_line(tmp_path, row, match):
    text = f"{CSV_HEADER}\n0.0,0,0,0,1,0,0,0\n1.0,0,0,0,1,0,0,0\n{row}\n"
    path = _write(tmp_path, "log.csv", text)
    with pytest.raises(InputError, match=r"^\S*log\.csv:4: " + match) as info:
        read_tracking(path, "csv")
    assert "\n" not in str(info.value)


def test_csv_header_errors(tmp_path):
    path = _write(tmp_path, "h.csv", "time,x,y,z,qw,qx,qy,qz\n0,0,0,0,1,0,0,0\n")
    with pytest.raises(InputError, match=r"h\.csv:1: expected the header time,tx,ty,tz,qw,qx"):
        read_tracking(path, "csv")
    with pytest.raises(InputError, match=r"e\.csv: empty file"):
        read_tracking(_write(tmp_path, "e.csv", "\n"), "csv")
    with pytest.raises(InputError, match=r"n\.csv: no data rows"):
        read_tracking(_write(tmp_path, "n.csv", CSV_HEADER + "\n"), "csv")


def test_matrices_errors(tmp_path):
    ident = " ".join(map(str, np.eye(4).ravel()))
    short = _write(tmp_path, "m.txt", f"0 {ident}\n# c\n1 {ident} 5\n")
    with pytest.raises(InputError, match=r"m\.txt:3: expected 17 values .* got 18"):
        read_tracking(short, "matrices")
    bad = np.eye(4)
    bad[3, 0] = 0.5
    last = _write(tmp_path, "l.txt", f"0 {ident}\n1 " + " ".join(map(str, bad.ravel())) + "\n")
    with pytest.raises(InputError, match=r"l\.txt:2: last row of the pose must be \[0 0 0 1\]"):
        read_tracking(last, "matrices")
    back = _write(tmp_path, "t.txt", f"1 {ident}\n1 {ident}\n")
    with pytest.raises(InputError, match=r"t\.txt:2: duplicate time"):
        read_tracking(back, "matrices")
    nan = _write(tmp_path, "nan.txt", f"0 {ident.replace('1.0', 'nan', 1)}\n")
    with pytest.raises(InputError, match=r"nan\.txt:1: pose\[0,0\] is not finite"):
        read_tracking(nan, "matrices")


def test_unknown_format_and_missing_file(tmp_path):
    path = _write(tmp_path, "log.csv", f"{CSV_HEADER}\n0,0,0,0,1,0,0,0\n")
    with pytest.raises(InputError, match=r"log\.csv: unknown tracking format 'json' "
                                         r"\(valid: auto, csv, matrices, xpace\)"):
        read_tracking(path, "json")
    assert read_tracking(path, " CSV ").format == "csv"
    with pytest.raises(InputError, match=r"nope\.csv: file not found"):
        read_tracking(tmp_path / "nope.csv", "auto")
    binary = tmp_path / "bin.log"
    binary.write_bytes(b"\xff\xfe\x00\x81")
    with pytest.raises(InputError, match=r"bin\.log: not a text file"):
        read_tracking(binary, "matrices")


def test_writers_validate(tmp_path):
    times, q, t = _random_series(3)
    with pytest.raises(InputError, match="strictly increasing"):
        write_tracking_csv(tmp_path / "a.csv", times[::-1], q, t)
    with pytest.raises(InputError, match=r"\(N, 4\)"):
        write_tracking_xpace(tmp_path / "a.log", times, q[:, :3], t)
    assert not list(tmp_path.iterdir())


# ------------------------------------------------------------------------ cross-calibration


def _rigid_matrix(seed: int = 4) -> np.ndarray:
    rng = np.random.default_rng(seed)
    m = np.eye(4)
    m[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    m[:3, 3] = rng.uniform(-100, 100, 3)
    return m


def test_cross_calibration_round_trip(tmp_path):
    m = _rigid_matrix()
    path = tmp_path / "xcal.txt"
    write_cross_calibration(path, m)
    assert path.read_text().startswith("# ")
    np.testing.assert_array_equal(read_cross_calibration(path), m)
    np.testing.assert_array_equal(read_cross_calibration(str(path)), m)
    np.testing.assert_array_equal(np.loadtxt(path), m)
    inline = read_cross_calibration(m.tolist(), origin="job.yaml: cross_calibration")
    assert inline.dtype == np.float64 and inline.shape == (4, 4)
    np.testing.assert_array_equal(inline, m)


def test_cross_calibration_shear_is_not_rigid(tmp_path):
    m = np.eye(4)
    m[0, 1] = 0.032
    path = tmp_path / "xcal.txt"
    np.savetxt(path, m)
    with pytest.raises(InputError, match=r"xcal\.txt: cross-calibration is not rigid "
                                         r"\(R\^T R deviates from I by 3\.2e-02\)"):
        read_cross_calibration(path)
    with pytest.raises(InputError, match=r"^<inline>: cross-calibration is not rigid"):
        read_cross_calibration(m.tolist())
    with pytest.raises(InputError, match=r"xcal\.txt: cross-calibration is not rigid"):
        write_cross_calibration(path, m)


@pytest.mark.parametrize(
    ("value", "match"),
    [
        (np.eye(3).tolist(), r"must be a 4x4 matrix, got shape \(3, 3\)"),
        ([[1, 0, 0, 0], [0, 1, 0], [0, 0, 1, 0], [0, 0, 0, 1]], r"4x4 list of numbers"),
        ([["a"] * 4] * 4, r"4x4 list of numbers"),
        (np.diag([1.0, 1.0, -1.0, 1.0]).tolist(), r"reflection, det -1"),
        ([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]], r"last row must be \[0 0 0 1\]"),
        ([[1, 0, 0, float("nan")], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], r"non-finite"),
    ],
)
def test_cross_calibration_inline_errors(value, match):
    with pytest.raises(InputError, match=r"^cfg\.yaml: cross_calibration: .*" + match):
        read_cross_calibration(value, origin="cfg.yaml: cross_calibration")


def test_cross_calibration_file_errors(tmp_path):
    with pytest.raises(InputError, match=r"missing\.txt: cross-calibration file not found"):
        read_cross_calibration(tmp_path / "missing.txt")
    wide = tmp_path / "wide.txt"
    np.savetxt(wide, np.eye(4, 5))
    with pytest.raises(InputError, match=r"wide\.txt: .*got shape \(4, 5\)"):
        read_cross_calibration(wide)
    ragged = _write(tmp_path, "ragged.txt", "1 0 0 0\n0 1 0\n0 0 1 0\n0 0 0 1\n")
    with pytest.raises(InputError, match=r"ragged\.txt: cannot parse") as info:
        read_cross_calibration(ragged)
    assert "\n" not in str(info.value)
