"""Issue 8, items 9, 10 and 11 for tracking logs: implausible values, format detection, line
numbers, and a vectorised csv reader that keeps its per-line messages."""

from __future__ import annotations

import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from safety_helpers import make_dataset, one_line_error

from mocorecon.errors import InputError
from mocorecon.io.tracking import CSV_HEADER, detect_format, read_tracking

HEADER = ",".join(CSV_HEADER)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_dataset(tmp_path_factory)


def _csv(tmp_path: Path, rows: list[str], name: str = "log.csv", header: str = HEADER) -> Path:
    path = tmp_path / name
    path.write_text(header + "\n" + "\n".join(rows) + "\n")
    return path


ROWS = ["0.0,0,0,0,1,0,0,0", "0.5,1,2,3,1,0,0,0", "1.0,0,0,0,0,0,0,1"]


# ------------------------------------------------------------ 9./10. implausible values
@pytest.mark.parametrize("row, match", [
    ("1.5,0,0,0,1e308,0,0,0", r"log\.csv:5: quaternion norm 1e\+308 is not close to 1"),
    ("1.5,1e300,0,0,1,0,0,0", r"log\.csv:5: tx 1e\+300 mm is not plausible"),
    ("1e300,0,0,0,1,0,0,0", r"log\.csv:5: time 1e\+300 s is not plausible"),
])
def test_huge_values_name_the_line(tmp_path: Path, row: str, match: str) -> None:
    with pytest.raises(InputError, match=match):
        read_tracking(_csv(tmp_path, [*ROWS, row]), "csv")


def test_huge_translation_through_the_cli(dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    lines = (dataset / "motion.csv").read_text().splitlines()
    fields = lines[5].split(",")
    fields[1] = "1e300"
    lines[5] = ",".join(fields)
    bad = tmp_path / "huge.csv"
    bad.write_text("\n".join(lines) + "\n")
    rc, err = one_line_error(["recon", dataset / "recon.yaml", "--tracking", bad, "--out", tmp_path / "o.nii.gz"],
                             capsys)
    assert rc == 1 and "huge.csv:6" in err and "OverflowError" not in err


# ------------------------------------------------------------------ 10. detection
def test_csv_starting_with_a_comment_is_csv(tmp_path: Path) -> None:
    path = _csv(tmp_path, ROWS, header="# exported by the tracker\n\n" + HEADER)
    assert detect_format(path) == "csv"
    log = read_tracking(path, "auto")
    assert log.format == "csv" and len(log) == 3


@pytest.mark.parametrize("sep", ["\t", ";", " "])
def test_other_separators(tmp_path: Path, sep: str) -> None:
    path = _csv(tmp_path, [r.replace(",", sep) for r in ROWS], header=HEADER.replace(",", sep))
    log = read_tracking(path, "auto")
    assert log.format == "csv"
    np.testing.assert_allclose(log.poses[1, :3, 3], [1, 2, 3])
    bad = _csv(tmp_path, [r.replace(",", sep) for r in ROWS] + ["2.0;1"], name="bad.csv",
               header=HEADER.replace(",", sep))
    name = {"\t": "tab", ";": "semicolon", " ": "space"}[sep]
    with pytest.raises(InputError, match=rf"bad\.csv:5: expected 8 {name}-separated fields"):
        read_tracking(bad, "auto")


def test_failed_detection_lists_the_formats(tmp_path: Path) -> None:
    path = tmp_path / "log.txt"
    path.write_text("# comment\nt;x;y;z\n1;2;3;4\n")
    with pytest.raises(InputError, match=r"log\.txt:2: cannot tell the tracking-log format .*tried xpace.*csv"
                                         r".*matrices"):
        read_tracking(path, "auto")


# --------------------------------------------------------------- 10. line numbers
def test_non_rigid_matrices_pose_names_its_line(dataset: Path, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    log = read_tracking(dataset / "motion.csv", "csv")
    rows = ["# time and 16 row-major entries"]
    for i, (t, P) in enumerate(zip(log.times_s, log.poses)):
        P = P.copy()
        if i == 7:
            P[0, 1] += 0.05  # a shear on one line
        rows.append(" ".join(f"{v:.17g}" for v in [t, *P.ravel()]))
    bad = tmp_path / "shear.txt"
    bad.write_text("\n".join(rows) + "\n")
    rc, err = one_line_error(["recon", dataset / "recon.yaml", "--tracking", bad, "--tracking-format", "matrices",
                              "--out", tmp_path / "o.nii.gz"], capsys)
    assert rc == 1 and "shear.txt:9:" in err and "not rigid" in err


# -------------------------------------------------------- 11. a 10^6-row log, vectorised
def _big_log(path: Path, n: int, last: str | None = None) -> None:
    rows = (f"{i * 0.01:.2f},{i % 7}.25,-1.5,{i % 3}.125,0.9998,0.0175,0,0\n" for i in range(n - (last is not None)))
    with open(path, "w") as fh:
        fh.write(HEADER + "\n")
        fh.writelines(rows)
        if last is not None:
            fh.write(last + "\n")


def test_a_million_rows_in_one_pass(tmp_path: Path) -> None:
    n = 1_000_000
    path = tmp_path / "big.csv"
    _big_log(path, n)
    tracemalloc.start()
    try:
        cpu = time.process_time()
        log = read_tracking(path, "csv")
        cpu = time.process_time() - cpu
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert len(log) == n and log.poses.shape == (n, 4, 4)
    np.testing.assert_allclose(log.poses[-1, :3, 3], [(n - 1) % 7 + 0.25, -1.5, (n - 1) % 3 + 0.125])
    # measured 2.06 s (under tracemalloc) on the slowest 2-core machine this suite has run on;
    # the limit is there to catch a loop over the rows, not a slower machine
    assert cpu < 6.0, f"{cpu:.2f} s"
    assert peak < 300e6, f"{peak / 1e6:.0f} MB"
    # an error on the last line is still named by its line
    bad = tmp_path / "bad.csv"
    _big_log(bad, 200_000, last="2000.5,0,0,zero,1,0,0,0")
    with pytest.raises(InputError, match=r"bad\.csv:200001: tz is not a number: 'zero'"):
        read_tracking(bad, "csv")
