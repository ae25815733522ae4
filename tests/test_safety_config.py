"""Issue 8, items 7 (config part), 9, 10 and 11, and issue 7's safe cross-calibration default:
configs are validated up front with exit 2 and messages that name the key and the file."""

from __future__ import annotations

import json
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
from safety_helpers import make_dataset, one_line_error, run_cli

from mocorecon import load_config
from mocorecon.errors import ConfigError
from mocorecon.pipeline.config import parse_override
from mocorecon.sim.simulate import simulate


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_dataset(tmp_path_factory)


def _config(folder: Path, data: Path, extra: str, name: str = "c.yaml", xcal: bool = True) -> Path:
    text = (f"kspace: {data / 'kspace.h5'}\ntracking: {data / 'motion.csv'}\ntracking_format: csv\n"
            f"clock_offset: 12.5\noutput: {folder / 'o.nii.gz'}\n")
    if xcal:
        text += f"cross_calibration: {data / 'xcal.txt'}\n"
    path = folder / name
    path.write_text(text + extra)
    return path


# ------------------------------------------------------------ 7. solver settings
@pytest.mark.parametrize("extra, key", [("iterations: 0\n", "iterations"), ("tolerance: 0\n", "tolerance")])
def test_iterations_and_tolerance_must_be_positive(dataset: Path, tmp_path: Path, extra: str, key: str,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    rc, err = one_line_error(["recon", _config(tmp_path, dataset, extra)], capsys)
    assert rc == 2 and key in err and "c.yaml" in err


@pytest.mark.parametrize("extra, ok", [("refine: [coil_maps]\n", False), ("refine: [clock_offset, coil_maps]\n", True),
                                       ("refine: cross_calibration,coil_maps\n", True), ("refine: [maps]\n", False)])
def test_refine_takes_coil_maps_only_with_a_parameter(dataset: Path, tmp_path: Path, extra: str, ok: bool,
                                                      capsys: pytest.CaptureFixture[str]) -> None:
    path = _config(tmp_path, dataset, extra)
    if ok:
        assert "coil_maps" in load_config(path).refine
        return
    rc, err = one_line_error(["recon", path], capsys)
    assert rc == 2 and "refine" in err and "c.yaml" in err


def test_iterations_flag_zero(dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, err = one_line_error(["recon", dataset / "recon.yaml", "--iterations", "0", "--out", tmp_path / "o.nii.gz"],
                             capsys)
    assert rc == 2 and "iterations" in err


# ---------------------------------------------------------------- 10. YAML numbers
def test_scientific_notation_is_a_number(dataset: Path, tmp_path: Path) -> None:
    cfg = load_config(_config(tmp_path, dataset, "lambda: 1e-3\ntolerance: 5E-7\ntick: 2.5e-3\n"))
    assert cfg.lambda_ == 1e-3 and cfg.tolerance == 5e-7 and cfg.tick == 2.5e-3
    assert parse_override("lambda=1e-3") == ("lambda", 1e-3)
    assert parse_override("clock_offset=-1.25e+1") == ("clock_offset", -12.5)
    assert parse_override("iterations=1e2") == ("iterations", 100.0)
    assert load_config(_config(tmp_path, dataset, ""), {"iterations": 1e2}).iterations == 100
    inline = load_config(_config(tmp_path, dataset, "cross_calibration: [[1, 0, 0, 1e1], [0, 1, 0, 0], "
                                                    "[0, 0, 1, 0], [0, 0, 0, 1]]\n", xcal=False))
    assert inline.cross_calibration[0][3] == 10.0
    # words that only look like numbers stay strings
    assert parse_override("device=e5")[1] == "e5"


# --------------------------------------------------------------- inline cross-calibration
@pytest.mark.parametrize("value, what", [
    ("[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]", "3 rows"),
    ("[[1, 0, 0, 0], [0, 1, 0], [0, 0, 1, 0], [0, 0, 0, 1]]", "row 2 has 3"),
    ("[[true, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]", "True"),
    ("[1, 0, 0, 0]", "row 1"),
])
def test_inline_cross_calibration_is_a_usage_error(dataset: Path, tmp_path: Path, value: str, what: str,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    path = _config(tmp_path, dataset, f"cross_calibration: {value}\n", xcal=False)
    rc, err = one_line_error(["recon", path], capsys)
    assert rc == 2 and "cross_calibration" in err and what in err and "c.yaml" in err


def test_cross_calibration_file_with_a_bom(dataset: Path, tmp_path: Path) -> None:
    from mocorecon.io.tracking import read_cross_calibration

    bom = tmp_path / "xcal_bom.txt"
    bom.write_bytes(b"\xef\xbb\xbf" + (dataset / "xcal.txt").read_bytes())
    np.testing.assert_array_equal(read_cross_calibration(bom), read_cross_calibration(dataset / "xcal.txt"))


# ------------------------------------------------------------------- 9. files
def test_non_utf8_yaml_names_the_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "latin1.yaml"
    path.write_bytes("kspace: sc\u00e4n.h5\n".encode("latin-1"))
    rc, err = one_line_error(["recon", path], capsys)
    assert rc == 2 and "latin1.yaml" in err and "UTF-8" in err


def test_info_on_a_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, err = one_line_error(["info", tmp_path], capsys)
    assert rc == 1 and str(tmp_path) in err and "folder" in err and "IsADirectoryError" not in err


# --------------------------------------------------------------- 11. resource limits
def test_yaml_aliases_are_refused_quickly(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    lines = ["a: &a [1, 1, 1, 1, 1, 1, 1, 1, 1]"]
    for i, name in enumerate("bcdefghi"):
        prev = "abcdefghi"[i]
        lines.append(f"{name}: &{name} [*{prev}, *{prev}, *{prev}, *{prev}, *{prev}, *{prev}, *{prev}, *{prev}]")
    lines.append("kspace: x.h5\ncross_calibration: *i")
    path = tmp_path / "bomb.yaml"
    path.write_text("\n".join(lines) + "\n")
    assert path.stat().st_size < 1000
    t = time.perf_counter()
    rc, err = one_line_error(["recon", path], capsys)
    assert rc == 2 and "bomb.yaml" in err and "alias" in err and time.perf_counter() - t < 5
    with pytest.raises(ConfigError, match="alias"):
        parse_override("cross_calibration=[&x [1], *x]")


def test_config_size_is_capped(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "huge.yaml"
    path.write_text("kspace: x.h5\n" + "# padding\n" * 200_000)
    rc, err = one_line_error(["recon", path], capsys)
    assert rc == 2 and "huge.yaml" in err and "larger than" in err


# ----------------------------------------------- issue 7: no silent identity cross-calibration
@pytest.mark.parametrize("fmt", ["csv", "matrices"])
def test_log_without_cross_calibration_is_a_usage_error(dataset: Path, tmp_path: Path, fmt: str,
                                                        capsys: pytest.CaptureFixture[str],
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    import mocorecon.pipeline.run as run

    log = dataset / "motion.csv"
    if fmt == "matrices":
        from mocorecon.io.tracking import read_tracking

        tl = read_tracking(log, "csv")
        log = tmp_path / "motion.txt"
        log.write_text("".join(" ".join(f"{v:.17g}" for v in [t, *P.ravel()]) + "\n"
                               for t, P in zip(tl.times_s, tl.poses)))

    def no_read(*args: object, **kwargs: object) -> None:
        raise AssertionError("the k-space was read before the missing cross-calibration was noticed")

    monkeypatch.setattr(run, "read_raw", no_read)
    rc, err = one_line_error(["recon", "--kspace", dataset / "kspace.h5", "--tracking", log,
                              "--out", tmp_path / "o.nii.gz"], capsys)
    assert rc == 2 and "cross_calibration" in err and "identity" in err


def test_identity_is_stated_explicitly(dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, _, err = run_cli(["recon", "--kspace", dataset / "kspace.h5", "--tracking", dataset / "motion.csv",
                          "--cross-calibration", "identity", "--clock-offset", "12.5", "--iterations", "2",
                          "--out", tmp_path / "o.nii.gz", "-q"], capsys)
    assert rc == 0, err
    side = json.loads((tmp_path / "o.json").read_text())
    assert side["motion"]["cross_calibration"] == np.eye(4).tolist()
    assert side["parameters"]["cross_calibration"] == "identity"
    cfg = load_config(_config(tmp_path, dataset, "cross_calibration: Identity\n", xcal=False))
    assert cfg.cross_calibration == "identity"


def test_xpace_default_is_recorded_in_the_sidecar(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    sim = simulate(tmp_path / "x", matrix=(12, 12, 8), n_coils=2, seed=1, tracking_format="xpace")
    text = "".join(line + "\n" for line in Path(sim.config).read_text().splitlines()
                   if not line.startswith("cross_calibration"))
    cfg = tmp_path / "x" / "noxcal.yaml"
    cfg.write_text(text)
    with warnings.catch_warnings():  # the CLI logs warnings (logging.captureWarnings)
        warnings.filterwarnings("ignore", message=".*XPACE default", category=UserWarning)
        rc, _, err = run_cli(["recon", cfg, "--iterations", "2", "--out", tmp_path / "o.nii.gz", "-q"], capsys)
    assert rc == 0, err
    side = json.loads((tmp_path / "o.json").read_text())
    assert any("XPACE default" in w and "patient position" in w for w in side["warnings"])
