"""The CLI and API as a new user meets them (issue 9), end to end on one small simulated
dataset (an XPACE log): warning lines and the sidecar's warnings, progress, the BIDS sidecar,
``Reconstruction.save`` and its repr, dict configs, ``batch`` outcomes, ``--motion-plot``
without motion, and ``info`` on a log and a scan."""

from __future__ import annotations

import dataclasses
import json
import os
import re
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest

import mocorecon
from mocorecon.cli.main import main
from mocorecon.errors import ConfigError
from mocorecon.io.ismrmrd import read_ismrmrd, write_ismrmrd
from mocorecon.sim.simulate import SimulationResult, simulate

pytestmark = pytest.mark.filterwarnings("default::UserWarning")  # the CLI prints them: that is under test
FAST = ["--coil-maps-method", "walsh"]  # coil maps are not under test here; Walsh is the quick estimate


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> SimulationResult:
    return simulate(tmp_path_factory.mktemp("sim"), matrix=(16, 16, 8), n_coils=2, seed=5, tracking_format="xpace")


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    rc = main(argv)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def _side(nii: Path) -> dict:
    return json.loads(nii.with_name(nii.name.split(".nii")[0] + ".json").read_text())


# ----------------------------------------------------------------- warnings, progress, sidecar
def test_xpace_default_warns_once_in_one_line_and_the_sidecar_is_bids(sim: SimulationResult, tmp_path: Path,
                                                                       capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "moco.nii.gz"
    rc, stdout, err = _run(["recon", "--kspace", str(sim.kspace), "--tracking", str(sim.tracking),
                            "--clock-offset", "12.5", "--iterations", "2", "--out", str(out), *FAST], capsys)
    assert rc == 0, err
    warned = [line for line in err.splitlines() if "warning" in line.lower()]
    assert len(warned) == 1 and warned[0].startswith("mocorecon: warning: ") and "XPACE default" in warned[0]
    assert "UserWarning" not in err and "warnings.warn" not in err
    assert re.search(r"^volume: 2 CG iterations, residual ", err, re.M)
    assert "2 iterations" in stdout
    side = _side(out)
    assert [w for w in side["warnings"] if "XPACE default" in w] == [warned[0].removeprefix("mocorecon: warning: ")]
    assert side["GeneratedBy"] == [{"Name": "mocorecon", "Version": mocorecon.__version__,
                                    "CodeURL": "https://github.com/mocorecon/mocorecon"}]
    assert side["Sources"] == [str(sim.kspace), str(sim.tracking)]
    assert side["RepetitionTime"] == pytest.approx(0.01) and side["Manufacturer"] == "mocorecon-sim"
    for key in ("EchoTime", "FlipAngle", "MagneticFieldStrength"):
        assert isinstance(side[key], float), key
    assert side["software_versions"]["torch"] and side["software_versions"]["finufft"]
    assert side["motion"]["reference_time_s"] == pytest.approx(float(sim.readout_times_s.min()))
    # each fact once: no second copy of the inputs, the version or the clock offset
    assert "inputs" not in side and "mocorecon_version" not in side and "clock_offset_s" not in side["motion"]
    assert side["parameters"]["clock_offset"] == 12.5


def test_reader_warnings_print_clean_and_enter_the_sidecar_once(sim: SimulationResult, tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    raw = read_ismrmrd(str(sim.kspace_static))
    nots = tmp_path / "nots.h5"
    write_ismrmrd(nots, dataclasses.replace(raw, time_s=np.zeros_like(raw.time_s)))
    out = tmp_path / "o.nii"
    rc, _, err = _run(["recon", "--kspace", str(nots), "--iterations", "2", "--out", str(out), *FAST], capsys)
    assert rc == 0, err
    warned = [line for line in err.splitlines() if "acquisition_time_stamp" in line]
    assert len(warned) == 1 and warned[0].startswith("mocorecon: warning: "), err
    assert "UserWarning" not in err
    side = _side(out)
    assert len([w for w in side["warnings"] if "acquisition_time_stamp" in w]) == 1
    assert len(side["warnings"]) == len(set(side["warnings"]))
    # motion-free Cartesian data: the FFT path reports its end, no bar against the cap
    assert "CG [" not in err and re.search(r"^volume: \d+ CG iterations?, residual", err, re.M)


def test_motion_plot_without_motion_says_why(sim: SimulationResult, tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    out, png = tmp_path / "u.nii.gz", tmp_path / "motion.png"
    rc, _, err = _run(["recon", str(sim.config), "--no-motion-correction", "--iterations", "1", "--out", str(out),
                       "--motion-plot", str(png), *FAST], capsys)
    assert rc == 0, err
    assert not png.exists()
    line = [x for x in err.splitlines() if "motion plot" in x]
    assert len(line) == 1 and line[0].startswith("mocorecon: warning: ") and "motion_correction is false" in line[0]
    assert any("motion plot not written" in w for w in _side(out)["warnings"])
    res = mocorecon.reconstruct({"kspace": str(sim.kspace_static), "iterations": 1, "motion_plot": str(png),
                                 "coil_maps_method": "walsh"})
    with pytest.warns(UserWarning, match="no tracking log is given"):
        res.save(tmp_path / "api.nii")
    assert not png.exists() and any("motion plot not written" in w for w in _side(tmp_path / "api.nii")["warnings"])


# ------------------------------------------------------------------------------ Python API
def test_save_writes_what_the_cli_writes_and_dict_paths_are_absolute(sim: SimulationResult, tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch,
                                                                     capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(sim.outdir)
    res = mocorecon.reconstruct({"kspace": "kspace.h5", "tracking": "motion.log", "cross_calibration": "xcal.txt",
                                 "clock_offset": 12.5, "iterations": 2, "motion_plot": str(tmp_path / "api.png"),
                                 "coil_maps_method": "walsh"})
    assert res.outputs == [] and res.stats["Sources"][0] == str(sim.outdir / "kspace.h5")
    assert res.stats["parameters"]["tracking"] == str(sim.outdir / "motion.log")
    text = repr(res)
    assert text.startswith("Reconstruction(image 16x16x8 complex64, affine_ras [") and "iterations 2)" in text
    assert len(text) < 200
    monkeypatch.chdir(tmp_path)
    written = res.save("api.nii.gz")  # relative: the current folder
    assert written == [tmp_path / "api.nii.gz", tmp_path / "api.png"] and res.outputs == written
    side = _side(tmp_path / "api.nii.gz")
    assert side["parameters"]["output"] == str(tmp_path / "api.nii.gz") and "provenance" in side
    img = nib.load(tmp_path / "api.nii.gz")
    np.testing.assert_allclose(img.affine, res.affine, atol=1e-5)
    np.testing.assert_allclose(np.asarray(img.dataobj), res.image.abs().numpy(), rtol=1e-6)
    # the CLI on the same parameters writes the same sidecar keys and the same image
    rc, _, err = _run(["recon", "--kspace", str(sim.kspace), "--tracking", str(sim.tracking), "--cross-calibration",
                       str(sim.cross_calibration), "--clock-offset", "12.5", "--iterations", "2",
                       "--out", str(tmp_path / "cli.nii.gz"), "--motion-plot", str(tmp_path / "cli.png"), *FAST],
                      capsys)
    assert rc == 0, err
    cli_side = _side(tmp_path / "cli.nii.gz")
    assert set(cli_side) == set(side)
    for key in ("GeneratedBy", "Sources", "RepetitionTime", "motion", "solver", "matrix", "warnings"):
        assert cli_side[key] == side[key], key
    np.testing.assert_allclose(np.asarray(nib.load(tmp_path / "cli.nii.gz").dataobj), np.asarray(img.dataobj),
                               rtol=1e-5, atol=1e-6 * float(np.abs(np.asarray(img.dataobj)).max()))
    res.save(tmp_path / "cpx.nii", complex_output=True)
    assert np.iscomplexobj(np.asarray(nib.load(tmp_path / "cpx.nii").dataobj))
    with pytest.raises(ConfigError, match="nii"):
        res.save(tmp_path / "wrong.png")


# ------------------------------------------------------------------------------------ batch
def test_batch_defaults_typo_is_one_defaults_error(sim: SimulationResult, tmp_path: Path,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    jobs = tmp_path / "jobs.yaml"
    jobs.write_text("defaults:\n  iteratons: 3\njobs:\n"
                    + "".join(f"  - {{kspace: {sim.kspace_static}, output: o{i}.nii}}\n" for i in range(3)))
    rc, stdout, err = _run(["batch", str(jobs)], capsys)
    assert rc == 2 and stdout == ""
    assert err.count("iteratons") == 1 and "defaults" in err and len(err.strip().splitlines()) == 1
    assert not list(tmp_path.glob("*.nii"))


def test_batch_counts_skipped_jobs_apart_with_times(sim: SimulationResult, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    jobs = tmp_path / "jobs.yaml"
    jobs.write_text("defaults:\n  iterations: 1\n  motion_correction: false\n  coil_maps_method: walsh\njobs:\n"
                    f"  - {{name: a, kspace: {sim.kspace_static}, output: a.nii}}\n"
                    f"  - {{name: b, kspace: {tmp_path / 'missing.h5'}, output: b.nii}}\n")
    rc, stdout, _ = _run(["batch", str(jobs), "-q"], capsys)
    assert rc == 1
    rows = stdout.splitlines()
    assert rows[0].split() == ["job", "status", "time", "detail"]
    assert re.match(r"a\s+ok\s+\d+\.\d s\s", rows[1]) and re.match(r"b\s+failed\s+\d+\.\d s\s", rows[2])
    assert re.match(r"2 jobs: 1 ok, 1 failed \(b\), in \d+\.\d s$", rows[-1])
    rc, stdout, _ = _run(["batch", str(jobs), "-q", "--resume"], capsys)
    assert rc == 1
    assert re.match(r"a\s+skipped\s+-\s", stdout.splitlines()[1])
    assert re.match(r"2 jobs: 1 skipped \(up to date\), 1 failed \(b\), in", stdout.splitlines()[-1])
    assert " ok" not in stdout.splitlines()[-1]


# ------------------------------------------------------------------------------------- info
def test_info_checks_the_log_covers_the_scan(sim: SimulationResult, tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    base = ["info", "--tracking", str(sim.tracking), "--kspace", str(sim.kspace)]
    rc, out, err = _run([*base, "--clock-offset", "12.5", "--cross-calibration", str(sim.cross_calibration)], capsys)
    assert rc == 0, err
    assert "coverage:  ok" in out and f"{float(sim.readout_times_s.min()):.3f}" in out
    m = re.search(r"motion: +up to ([\d.]+) deg and ([\d.]+) mm relative to the reference pose \(patient frame", out)
    assert m is not None, out
    # the same figure recon reports (sidecar of the same parameters)
    res = mocorecon.reconstruct({"kspace": str(sim.kspace), "tracking": str(sim.tracking), "iterations": 1,
                                 "cross_calibration": str(sim.cross_calibration), "clock_offset": 12.5,
                                 "coil_maps_method": "walsh"})
    assert float(m[1]) == pytest.approx(res.stats["motion"]["max_rotation_deg"], abs=0.006)
    assert float(m[2]) == pytest.approx(res.stats["motion"]["max_translation_mm"], abs=0.006)
    # the XPACE default (patient position of the header) when no cross-calibration is given
    rc, out, _ = _run([*base, "--clock-offset", "12.5"], capsys)
    assert rc == 0 and "XPACE default for patient position" in out
    # a wrong clock offset: not covered, exit 1, and the offsets that would cover it
    rc, out, err = _run([*base, "--clock-offset", "100"], capsys)
    assert rc == 1 and "NOT covered" in out and "clock offsets from" in out
    lo, hi = (float(v) for v in re.search(r"clock offsets from (-?[\d.]+) to (-?[\d.]+) s", out).groups())
    assert lo <= 12.5 <= hi
    assert err.startswith("mocorecon: error: ") and "does not cover" in err


def test_info_on_a_log_in_the_patient_frame(sim: SimulationResult, capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, _ = _run(["info", str(sim.tracking)], capsys)
    assert rc == 0 and "device frame" in out and "--kspace" in out  # XPACE: the default needs the header
    rc, out, _ = _run(["info", str(sim.tracking), "--cross-calibration", str(sim.cross_calibration)], capsys)
    assert rc == 0 and f"patient frame, cross-calibration {sim.cross_calibration}" in out
    rc, out, _ = _run(["info", str(sim.tracking), "--cross-calibration", "identity"], capsys)
    assert rc == 0 and "patient frame, identity" in out


def test_recon_of_a_nifti_says_what_it_is(sim: SimulationResult, tmp_path: Path,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    rc, _, err = _run(["recon", "--kspace", str(sim.truth), "--out", str(tmp_path / "o.nii")], capsys)
    assert rc == 1 and "NIfTI image" in err and len(err.strip().splitlines()) == 1
    assert not os.listdir(tmp_path)
