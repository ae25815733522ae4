"""Config loading and validation: errors name the key and the file."""

from __future__ import annotations

from pathlib import Path

import pytest

from mocorecon import load_config
from mocorecon.errors import ConfigError
from mocorecon.pipeline.config import load_batch, parse_override

REPO = Path(__file__).resolve().parents[1]


def _write(tmp_path: Path, text: str, name: str = "c.yaml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_relative_paths_resolve_against_yaml_folder(tmp_path: Path) -> None:
    sub = tmp_path / "cfgs"
    sub.mkdir()
    p = _write(sub, "kspace: ../data/a.h5\ntracking: m.csv\ncross_calibration: x.txt\noutput: o.nii.gz\n"
                    "lambda: 0.01\niterations: 5\nreference_time: 12.5\n")
    cfg = load_config(p)
    assert cfg.kspace == (sub / "../data/a.h5").resolve() or cfg.kspace.resolve() == (tmp_path / "data/a.h5")
    assert cfg.tracking.resolve() == sub / "m.csv"
    assert Path(cfg.cross_calibration).resolve() == sub / "x.txt"
    assert cfg.lambda_ == 0.01 and cfg.iterations == 5 and cfg.reference_time == 12.5
    assert cfg.to_dict()["lambda"] == 0.01


def test_inline_cross_calibration_list(tmp_path: Path) -> None:
    p = _write(tmp_path, "kspace: a.h5\ncross_calibration: [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]\n")
    assert load_config(p).cross_calibration == [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]


@pytest.mark.parametrize(
    "text, match",
    [
        ("kspace: a.h5\niteratons: 3\n", r"c\.yaml: unknown key 'iteratons'"),
        ("kspace: a.h5\niterations: many\n", r"c\.yaml: key 'iterations': expected an integer >= 1"),
        ("kspace: a.h5\nlambda: -1\n", r"key 'lambda': expected a number >= 0 or auto"),
        ("kspace: a.h5\nlambda: strong\n", r"key 'lambda': expected a number >= 0 or auto"),
        ("kspace: a.h5\ndensity_compensation: voronoi\n", r"key 'density_compensation': expected one of auto, none"),
        ("kspace: a.h5\ntracking_format: fbx\n", r"key 'tracking_format': expected one of auto, csv"),
        ("kspace: a.h5\nmotion_correction: 1\n", r"key 'motion_correction': expected true or false"),
        ("tracking: m.csv\n", r"missing required key 'kspace'"),
        ("kspace: a.h5\noutput: out.png\n", r"key 'output': must end in .nii or .nii.gz"),
        ("- a\n- b\n", r"expected a mapping"),
        ("kspace: [unclosed\n", r"c\.yaml: line"),
    ],
)
def test_errors_name_key_and_file(tmp_path: Path, text: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        load_config(_write(tmp_path, text))


def test_missing_config_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(tmp_path / "nope.yaml")


def test_overrides_and_set_parsing(tmp_path: Path) -> None:
    p = _write(tmp_path, "kspace: a.h5\niterations: 30\n")
    cfg = load_config(p, overrides=dict([parse_override("iterations=7"), parse_override("device=auto")]))
    assert cfg.iterations == 7 and cfg.device == "auto"
    with pytest.raises(ConfigError, match="unknown key 'iters'"):
        parse_override("iters=3")
    with pytest.raises(ConfigError, match="expected key=value"):
        parse_override("iterations")


def test_batch_defaults_jobs_and_bad_job(tmp_path: Path) -> None:
    p = _write(tmp_path, "defaults:\n  iterations: 4\njobs:\n"
                         "  - {name: a, kspace: a.h5, output: a.nii.gz}\n"
                         "  - {name: b, kspace: b.h5, output: b.nii.gz, iterations: 9}\n"
                         "  - {name: c, kspace: c.h5, output: c.nii.gz, bogus: 1}\n", "jobs.yaml")
    jobs = load_batch(p)
    assert [j.name for j in jobs] == ["a", "b", "c"]
    assert jobs[0].config.iterations == 4 and jobs[1].config.iterations == 9
    assert jobs[2].config is None and "unknown key 'bogus'" in jobs[2].error
    assert "jobs.yaml: jobs[2]" in jobs[2].error
    assert jobs[0].config.output == tmp_path / "a.nii.gz"
    with pytest.raises(ConfigError, match="needs a 'jobs' list"):
        load_batch(_write(tmp_path, "kspace: a.h5\n", "notbatch.yaml"))


def test_shipped_example_configs_validate() -> None:
    for name in ("recon.yaml", "demo.yaml"):
        load_config(REPO / "configs" / name)
    jobs = load_batch(REPO / "configs" / "batch.yaml")
    assert all(j.config is not None for j in jobs)
