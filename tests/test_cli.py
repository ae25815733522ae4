"""The CLI in-process (``main(argv)``): every command, and bad input with clear errors."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest

from mocorecon.cli.main import main
from mocorecon.io.nifti import read_nifti
from mocorecon.metrics import nrmse
from mocorecon.sim.simulate import simulate


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sim")
    simulate(out, matrix=(20, 20, 12), n_coils=4, seed=3)
    return out


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    rc = main(argv)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_recon_config_corrects_motion(dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "moco" / "corr.nii.gz"  # folder does not exist yet: created
    rc, stdout, _ = _run(["recon", str(dataset / "recon.yaml"), "--out", str(out), "--iterations", "12",
                          "--motion-plot", str(tmp_path / "motion.png")], capsys)
    assert rc == 0, stdout
    assert "wrote" in stdout and out.exists() and (tmp_path / "moco" / "corr.json").exists()
    assert (tmp_path / "motion.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rc, _, _ = _run(["recon", str(dataset / "recon.yaml"), "--out", str(tmp_path / "unc.nii.gz"),
                     "--iterations", "12", "--no-motion-correction"], capsys)
    assert rc == 0
    rc, _, _ = _run(["recon", str(dataset / "static.yaml"), "--out", str(tmp_path / "static.nii.gz"),
                     "--iterations", "12"], capsys)
    assert rc == 0
    truth, aff_t = read_nifti(dataset / "truth.nii.gz")
    corr, aff_c = read_nifti(out)
    unc, _ = read_nifti(tmp_path / "unc.nii.gz")
    static, _ = read_nifti(tmp_path / "static.nii.gz")
    np.testing.assert_allclose(aff_c, aff_t, atol=1e-4)
    e_static, e_corr, e_unc = nrmse(static, truth), nrmse(corr, truth), nrmse(unc, truth)
    assert e_corr < e_static + 0.02, (e_corr, e_static)
    assert e_unc > e_corr + 0.03, (e_unc, e_corr)
    img = nib.load(out)
    assert img.get_data_dtype() == np.float32
    assert int(img.header["sform_code"]) == 1 and int(img.header["qform_code"]) == 1
    side = json.loads((tmp_path / "moco" / "corr.json").read_text())
    for key in ("GeneratedBy", "Sources", "parameters", "motion", "dropped_samples", "solver", "wall_time_s"):
        assert key in side
    assert side["GeneratedBy"][0]["Name"] == "mocorecon" and side["GeneratedBy"][0]["Version"]
    assert side["motion"]["max_rotation_deg"] > 1.0
    assert len(side["solver"][0]["residual_history"]) == side["solver"][0]["iterations"] + 1


def test_recon_flags_only_and_complex(dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "flags.nii"
    rc, stdout, stderr = _run(["recon", "--kspace", str(dataset / "kspace.h5"),
                               "--tracking", str(dataset / "motion.csv"), "--tracking-format", "csv",
                               "--cross-calibration", str(dataset / "xcal.txt"),
                               "--clock-offset", "12.5", "--out", str(out), "--iterations", "3", "--lambda", "0.01",
                               "--device", "cpu", "--complex", "--set", "coil_mode=dominant"], capsys)
    assert rc == 0, stderr
    img = nib.load(out)
    assert np.iscomplexobj(np.asarray(img.dataobj))
    side = json.loads((tmp_path / "flags.json").read_text())
    assert side["parameters"]["lambda"] == 0.01 and side["coil_mode"] == "dominant"


def test_info_on_ismrmrd_and_log(dataset: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, stdout, _ = _run(["info", str(dataset / "kspace.h5")], capsys)
    assert rc == 0 and "coils" in stdout.lower()
    rc, stdout, _ = _run(["info", str(dataset / "motion.csv")], capsys)
    assert rc == 0 and "tracking log" in stdout and "csv" in stdout


def test_batch_three_jobs_one_broken(dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    jobs = tmp_path / "jobs.yaml"
    jobs.write_text(
        "defaults:\n  iterations: 3\n  tracking_format: csv\n"
        f"  cross_calibration: {dataset / 'xcal.txt'}\n  clock_offset: 12.5\n"
        "jobs:\n"
        f"  - {{name: good1, kspace: {dataset / 'kspace.h5'}, tracking: {dataset / 'motion.csv'}, output: o1.nii.gz}}\n"
        f"  - {{name: broken, kspace: {tmp_path / 'missing.h5'}, output: o2.nii.gz}}\n"
        f"  - {{name: good2, kspace: {dataset / 'kspace_static.h5'}, motion_correction: false, output: o3.nii.gz}}\n")
    rc, stdout, _ = _run(["batch", str(jobs)], capsys)
    assert rc == 1
    assert (tmp_path / "o1.nii.gz").exists() and (tmp_path / "o3.nii.gz").exists()
    assert not (tmp_path / "o2.nii.gz").exists()
    assert "broken" in stdout and "failed" in stdout and "missing.h5" in stdout
    assert "3 jobs: 2 ok, 1 failed (broken)" in stdout
    # --resume skips the finished jobs, and counts them as skipped, not ok
    rc, stdout, _ = _run(["batch", str(jobs), "--resume"], capsys)
    assert rc == 1 and stdout.count("skipped") == 3 and "3 jobs: 2 skipped (up to date), 1 failed" in stdout
    # parallel workers give the same outcome
    for name in ("o1.nii.gz", "o3.nii.gz"):
        (tmp_path / name).unlink()
    rc, stdout, _ = _run(["batch", str(jobs), "--jobs", "2"], capsys)
    assert rc == 1 and "3 jobs: 2 ok, 1 failed (broken)" in stdout
    assert (tmp_path / "o1.nii.gz").exists() and (tmp_path / "o3.nii.gz").exists()


def test_simulate_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, stdout, _ = _run(["simulate", str(tmp_path / "s"), "--matrix", "12", "12", "8", "--coils", "2", "-q"], capsys)
    assert rc == 0
    for name in ("kspace.h5", "truth.nii.gz", "xcal.txt", "recon.yaml"):
        assert (tmp_path / "s" / name).exists()


# ----------------------------------------------------------------------------- bad input
def _err(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    rc, _, err = _run(argv, capsys)
    assert "Traceback" not in err
    assert len(err.strip().splitlines()) == 1, err
    return rc, err


def test_missing_kspace(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, err = _err(["recon", "--kspace", str(tmp_path / "nope.h5"), "--out", str(tmp_path / "o.nii.gz")], capsys)
    assert rc == 1 and "nope.h5" in err and "not found" in err


def test_not_hdf5(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "text.h5"
    bad.write_text("hello")
    rc, err = _err(["recon", "--kspace", str(bad), "--out", str(tmp_path / "o.nii.gz")], capsys)
    assert rc == 1 and "text.h5" in err


def test_log_not_covering_scan_names_both_spans(dataset: Path, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    rc, err = _err(["recon", str(dataset / "recon.yaml"), "--clock-offset", "100", "--out",
                    str(tmp_path / "o.nii.gz")], capsys)
    assert rc == 1 and "covers scanner time" in err and "readouts span" in err


def test_malformed_log_row_names_file_and_line(dataset: Path, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    lines = (dataset / "motion.csv").read_text().splitlines()
    lines[5] = "1.0,2.0,oops"
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(lines) + "\n")
    rc, err = _err(["recon", str(dataset / "recon.yaml"), "--tracking", str(bad), "--out",
                    str(tmp_path / "o.nii.gz")], capsys)
    assert rc == 1 and "bad.csv:6" in err


def test_zero_quaternion(dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    lines = (dataset / "motion.csv").read_text().splitlines()
    f = lines[3].split(",")
    f[4:8] = ["0", "0", "0", "0"]
    lines[3] = ",".join(f)
    bad = tmp_path / "zero.csv"
    bad.write_text("\n".join(lines) + "\n")
    rc, err = _err(["recon", str(dataset / "recon.yaml"), "--tracking", str(bad), "--out",
                    str(tmp_path / "o.nii.gz")], capsys)
    assert rc == 1 and "zero.csv:4" in err and "zero norm" in err


def test_non_rigid_cross_calibration(dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    X = np.loadtxt(dataset / "xcal.txt")
    X[0, 1] += 0.2  # shear
    bad = tmp_path / "shear.txt"
    np.savetxt(bad, X)
    rc, err = _err(["recon", str(dataset / "recon.yaml"), "--cross-calibration", str(bad), "--out",
                    str(tmp_path / "o.nii.gz")], capsys)
    assert rc == 1 and "shear.txt" in err and "not rigid" in err


def test_unknown_format_and_bad_flag(dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # a bad value given on the command line is named as the command line's, not the YAML file's
    rc, err = _err(["recon", str(dataset / "recon.yaml"), "--set", "tracking_format=fbx"], capsys)
    assert rc == 2 and "command line: key 'tracking_format'" in err and "recon.yaml" not in err
    rc, err = _err(["recon", str(dataset / "recon.yaml"), "--iterations", "0"], capsys)
    assert rc == 2 and "command line: key 'iterations'" in err
    rc, err = _err(["recon", "--bogus"], capsys)
    assert rc == 2 and "unrecognized arguments: --bogus" in err and "mocorecon: mocorecon" not in err
    rc, err = _err(["recon", str(dataset / "recon.yaml"), "--set", "nosuchkey=1"], capsys)
    assert rc == 2 and "nosuchkey" in err


def test_existing_output_kept_when_run_fails(dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "keep.nii.gz"
    out.write_bytes(b"precious")
    rc, _ = _err(["recon", str(dataset / "recon.yaml"), "--clock-offset", "100", "--out", str(out)], capsys)
    assert rc == 1 and out.read_bytes() == b"precious"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.nii.gz"]  # no temp files left


def test_unwritable_output_folder(dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    rc, err = _err(["recon", str(dataset / "recon.yaml"), "--out", str(blocker / "sub" / "o.nii.gz")], capsys)
    assert rc == 1 and "output folder" in err


def test_debug_shows_traceback(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, _, err = _run(["recon", "--kspace", str(tmp_path / "nope.h5"), "--debug"], capsys)
    assert rc == 1 and "Traceback" in err


def test_inputs_are_never_modified(dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = tmp_path / "ro"
    shutil.copytree(dataset, src)
    before = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in src.iterdir() if p.is_file()}
    rc, _, _ = _run(["recon", str(src / "recon.yaml"), "--iterations", "2", "--out", str(tmp_path / "o.nii.gz")],
                    capsys)
    assert rc == 0
    after = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in src.iterdir() if p.is_file()}
    assert after == before


@pytest.mark.slow
def test_demo_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, stdout, _ = _run(["demo", str(tmp_path / "demo"), "--iterations", "4"], capsys)
    assert rc == 0
    png = tmp_path / "demo" / "demo_comparison.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    for name in ("motion_free", "uncorrected", "corrected"):
        assert (tmp_path / "demo" / f"{name}.nii.gz").exists()
    rows = {line.split()[0]: float(line.split()[1]) for line in stdout.splitlines()
            if line.split() and line.split()[0] in ("motion-free", "uncorrected", "corrected")}
    assert rows["corrected"] < rows["uncorrected"] - 0.1  # NRMSE: the correction shows
    assert "NRMSE" in stdout and "SSIM" in stdout


def test_affine_log_is_refused_with_its_name(dataset: Path, tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    """The pipeline interpolates rigid poses only: an affine 'matrices' log is a clear error."""
    from mocorecon.io.tracking import read_tracking

    log = read_tracking(str(dataset / "motion.csv"), "csv")
    rows = []
    for t, P in zip(log.times_s, log.poses):
        P = P.copy()
        P[0, 0] *= 1.05  # a scaling: affine, not rigid
        rows.append(" ".join(f"{v:.17g}" for v in [t, *P.reshape(-1)]))
    bad = tmp_path / "affine.txt"
    bad.write_text("\n".join(rows) + "\n")
    rc, err = _err(["recon", str(dataset / "recon.yaml"), "--tracking", str(bad), "--tracking-format", "matrices",
                    "--out", str(tmp_path / "o.nii.gz")], capsys)
    assert rc == 1 and "affine.txt" in err and "rigid" in err
