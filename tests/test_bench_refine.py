"""scripts/bench_refine.py runs the suite's refinement case at a given size and reports it."""

from __future__ import annotations

import json
import runpy
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "bench_refine.py"


def test_bench_refine_reports_time_ratio_errors_and_stages(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "r.json"
    monkeypatch.setattr(sys, "argv", ["bench_refine.py", "--size", "16", "--json", str(out),
                                      "--workdir", str(tmp_path / "w")])
    with pytest.raises(SystemExit) as exc:
        runpy.run_path(str(SCRIPT), run_name="__main__")
    assert exc.value.code == 0
    table = capsys.readouterr().out
    assert "ratio" in table and "16^3" in table
    m = json.loads(out.read_text())["16^3"]
    assert m["time_ratio"] == pytest.approx(m["refined_s"] / m["plain_s"])
    # the plain reference brackets the refined recon: the mean of the runs before and after it
    assert m["plain_s"] == pytest.approx(0.5 * (m["plain_before_s"] + m["plain_after_s"]))
    assert m["plain_before_s"] > 0 and m["plain_after_s"] > 0
    assert {"refined_over_target", "clock_error_ms", "rotation_error_deg", "rejected"} <= set(m)
    assert m["stages_s"]["total_s"] > 0
    assert (tmp_path / "w" / "refinement_16" / "refined.json").is_file()  # the data and images kept
