"""The CLI and API as a new user meets them (issue 9), without a reconstruction: help, flags,
progress lines, warning lines, the batch table, ``write_nifti``'s affine keywords, BIDS fields
from the header, plane names, and the names the README documents."""

from __future__ import annotations

import doctest
import io
import logging
import re
import struct
import warnings
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest

import mocorecon.io.nifti as nifti_mod
import mocorecon.io.plots as plots_mod
from mocorecon.cli import main as cli
from mocorecon.cli.main import main
from mocorecon.io.ismrmrd.header import sequence_info
from mocorecon.io.nifti import LPS_TO_RAS, affine_lps, nifti_image, write_nifti
from mocorecon.io.plots import comparison_figure, plane_names
from mocorecon.options import COIL_MAP_METHODS
from mocorecon.pipeline.config import CONFIG_KEYS, BatchJob, ReconConfig
from mocorecon.pipeline.run import _volume_label

README = Path(__file__).resolve().parents[1] / "README.md"


def _run(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    rc = main(argv)
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


# ------------------------------------------------------------------------------- --help
@pytest.mark.parametrize("command", ["recon", "batch", "simulate", "demo", "info", "validate"])
def test_every_command_has_help_with_examples(command: str, capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, _ = _run([command, "--help"], capsys)
    assert rc == 0
    assert "examples:" in out and f"mocorecon {command}" in out.split("examples:")[1]
    assert "(default: None)" not in out and "_\n" not in out


def test_recon_help_shows_defaults_metavars_and_the_new_flags(capsys: pytest.CaptureFixture[str]) -> None:
    rc, out, _ = _run(["recon", "--help"], capsys)
    assert rc == 0
    assert "--lambda LAMBDA " in out and "LAMBDA_" not in out
    text = " ".join(out.split("positional arguments:", 1)[1].split())  # the option list; argparse wraps lines
    defaults = ReconConfig(kspace=Path("k.h5"))  # the help's defaults are the config's
    for flag, key in (("--iterations N", "iterations"), ("--tolerance T", "tolerance"),
                      ("--max-states N", "max_states"), ("--calibration-size N", "calibration_size"),
                      ("--tick S", "tick"), ("--image-tolerance F", "image_tolerance")):
        assert flag in text and f"(default: {getattr(defaults, key)})" in text.split(flag, 1)[1][:300], flag
    assert "--no-prewhiten" in text
    assert "--coil-maps-method {" + ",".join(COIL_MAP_METHODS) + "}" in text
    rc, out, _ = _run(["info", "--help"], capsys)
    assert "covers" in out and "patient frame" in " ".join(out.split())  # a description
    rc, out, _ = _run(["batch", "--help"], capsys)
    assert "--jobs N" in out and "(default: 1)" in out


def test_every_config_key_has_a_recon_flag() -> None:
    values = {"--kspace": "k.h5", "--tracking": "m.csv", "--tracking-format": "csv", "--cross-calibration": "x.txt",
              "--clock-offset": "1", "--reference-time": "2", "--tick": "0.001", "--kspace-sign": "ismrmrd",
              "--trajectory-units": "normalized", "--iterations": "3", "--tolerance": "1e-4", "--lambda": "0.1",
              "--device": "cpu", "--backend": "finufft", "--coil-mode": "static", "--max-states": "2",
              "--coil-maps": "c.npy", "--coil-maps-frame": "reference", "--coil-maps-method": "walsh",
              "--calibration-size": "16", "--out": "o.nii", "--motion-plot": "m.png", "--image-tolerance": "0.02",
              "--virtual-coils": "4", "--coil-compression": "0.95", "--refine": "clock_offset",
              "--refined-calibration-out": "x_refined.txt", "--max-memory": "8G", "--preconditioner": "circulant",
              "--density-compensation": "ramp"}
    argv = ["recon"] + [x for kv in values.items() for x in kv]
    argv += ["--no-prewhiten", "--no-motion-correction", "--complex", "--clamp"]
    args = cli._get_parser().parse_args(argv)
    ov = cli._overrides(args)
    assert set(ov) == set(CONFIG_KEYS), set(CONFIG_KEYS) ^ set(ov)
    assert ov["prewhiten"] is False and ov["out_of_range"] == "clamp" and ov["max_states"] == 2
    assert ov["tolerance"] == 1e-4 and ov["calibration_size"] == 16 and ov["coil_maps_method"] == "walsh"
    assert ov["refine"] == "clock_offset" and ov["max_memory"] == "8G"


def test_bad_coil_maps_method_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    rc, _, err = _run(["recon", "--kspace", "k.h5", "--coil-maps-method", "sense"], capsys)
    assert rc == 2 and "coil-maps-method" in err and len(err.strip().splitlines()) == 1


# ------------------------------------------------------------------------------ progress
def test_progress_lines_name_the_count_in_the_singular() -> None:
    buf = io.StringIO()
    p = cli.Progress(stream=buf)
    p.cg("volume", 3, 30, 1e-2)  # a bar against the cap, shown while it runs
    p.cg("repetition 2/4", 1, 1, 1e-7)  # the end of a solve: its count, no bar
    p.cg("slice 3/10", 12, 12, 2e-4)
    lines = buf.getvalue().splitlines()
    assert "3/30" in lines[0] and "[" in lines[0]
    assert lines[1] == "repetition 2/4: 1 CG iteration, residual 1.00e-07"
    assert lines[2] == "slice 3/10: 12 CG iterations, residual 2.00e-04"


def test_progress_message_ends_an_in_place_line() -> None:
    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    buf = Tty()
    p = cli.Progress(stream=buf)
    p.cg("volume", 2, 30, 0.1)
    p.message("mocorecon: warning: x")
    p.cg("volume", 3, 30, 0.1)
    assert "\r\033[Kmocorecon: warning: x\n" in buf.getvalue()


def test_volume_labels_name_what_varies() -> None:
    keys = [(r, 0, 0, 0) for r in range(4)]
    assert _volume_label((1, 0, 0, 0), keys, None, [None]) == "repetition 2/4"
    assert _volume_label((0, 0, 0, 0), [(0, 0, 0, 0)], None, [None]) == "volume"
    assert _volume_label((0, 0, 0, 0), [(0, 0, 0, 0)], 7, [3, 5, 7]) == "slice 3/3"
    assert _volume_label((0, 0, 0, 0), [(0, 0, 0, 0)], 0, [0]) == "slice"
    keys = [(0, c, 0, s) for c in range(2) for s in range(3)]
    assert _volume_label((0, 1, 0, 2), keys, 5, list(range(10))) == "slice 6/10, contrast 2/2, set 3/3"


# ------------------------------------------------------------------------------ warnings
def test_warning_printer_one_clean_line_once(caplog: pytest.LogCaptureFixture) -> None:
    buf = io.StringIO()
    show = cli._warning_printer(cli.Progress(stream=buf))
    ours = str(Path(cli.__file__).parent.parent / "io" / "reader.py")
    show(UserWarning("scan.h5: acquisition 3: center_sample is 0\n  (assumed)"), UserWarning, ours, 17)
    show(UserWarning("scan.h5: acquisition 3: center_sample is 0\n  (assumed)"), UserWarning, ours, 17)
    with caplog.at_level(logging.INFO, logger="mocorecon"):
        show(UserWarning("TypedStorage is deprecated"), UserWarning, "/usr/lib/torch/storage.py", 3)
    assert buf.getvalue() == "mocorecon: warning: scan.h5: acquisition 3: center_sample is 0 (assumed)\n"
    assert "TypedStorage" in caplog.text and "storage.py" in caplog.text


def test_quiet_progress_prints_no_warning() -> None:
    buf = io.StringIO()
    show = cli._warning_printer(cli.Progress(stream=buf, quiet=True))
    show(UserWarning("x"), UserWarning, cli.__file__, 1)
    assert buf.getvalue() == ""


# ------------------------------------------------------------------------------- batch table
def test_batch_report_counts_skipped_apart_and_gives_times(capsys: pytest.CaptureFixture[str]) -> None:
    jobs = [BatchJob(n, None) for n in ("a", "bb", "c", "d")]
    results = {"a": ("ok", "a.nii.gz", 12.34), "bb": ("skipped", "bb.nii.gz is up to date", None),
               "c": ("failed", "c.h5: file not found", 0.2)}
    rc = cli._batch_report(jobs, results, cli.Progress(stream=io.StringIO()), None, 13.0)
    out = capsys.readouterr().out.splitlines()
    assert rc == 1
    assert out[0].split() == ["job", "status", "time", "detail"]
    assert re.match(r"a\s+ok\s+12\.3 s\s+a\.nii\.gz", out[1])
    assert re.match(r"bb\s+skipped\s+-\s+bb\.nii\.gz is up to date", out[2])
    assert re.match(r"d\s+cancelled\s+-\s+not started", out[4])
    assert out[-1] == "4 jobs: 1 ok, 1 skipped (up to date), 1 failed (c), 1 cancelled, in 13.0 s"


# ------------------------------------------------------------------------ write_nifti keywords
def test_write_nifti_positional_affine_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(TypeError, match=r"affine_ras= .* or affine_lps="):
        write_nifti(tmp_path / "a.nii", np.ones((2, 2, 2)), np.eye(4))
    with pytest.raises(TypeError, match="exactly one"):
        write_nifti(tmp_path / "a.nii", np.ones((2, 2, 2)))
    with pytest.raises(TypeError, match="both"):
        write_nifti(tmp_path / "a.nii", np.ones((2, 2, 2)), affine_ras=np.eye(4), affine_lps=np.eye(4))
    with pytest.raises(TypeError, match="keyword"):
        nifti_image(np.ones((2, 2, 2)), np.eye(4))
    assert not list(tmp_path.iterdir())


def test_write_nifti_ras_and_lps_keywords_agree(tmp_path: Path) -> None:
    lps = affine_lps([0, 0, 1], [0, 1, 0], [1, 0, 0], [10.0, -20.0, 30.0], [1.0, 2.0, 3.0], [4, 4, 4])
    data = np.arange(64, dtype=np.float32).reshape(4, 4, 4)
    a = write_nifti(tmp_path / "lps.nii", data, affine_lps=lps)
    b = write_nifti(tmp_path / "ras.nii", data, affine_ras=LPS_TO_RAS @ lps)  # e.g. Reconstruction.affine
    np.testing.assert_allclose(nib.load(a).affine, nib.load(b).affine)
    np.testing.assert_allclose(nib.load(b).affine, LPS_TO_RAS @ lps, atol=1e-6)


def test_doctests_of_the_touched_modules() -> None:
    import mocorecon.io.ismrmrd.header as header_mod

    for mod in (nifti_mod, plots_mod, header_mod):
        res = doctest.testmod(mod, optionflags=doctest.ELLIPSIS)
        assert res.failed == 0 and res.attempted >= 1, mod.__name__


# --------------------------------------------------------------------------- BIDS from header
_HEADER = """<?xml version="1.0"?>
<ismrmrdHeader xmlns="http://www.ismrm.org/ISMRMRD">
 <studyInformation><studyDate>2021-03-04</studyDate><studyTime>08:00:00</studyTime></studyInformation>
 <measurementInformation><seriesDate>2021-03-04</seriesDate><seriesTime>09:15:30.250</seriesTime>
  <patientPosition>HFS</patientPosition><protocolName>gre_moco</protocolName></measurementInformation>
 <acquisitionSystemInformation><systemVendor>SIEMENS</systemVendor><systemModel>Prisma</systemModel>
  <systemFieldStrength_T>2.89362</systemFieldStrength_T></acquisitionSystemInformation>
 <encoding/>
 <sequenceParameters><TR>7.5</TR><TE>2.46</TE><TE>4.92</TE><TI>900</TI><flipAngle_deg>9</flipAngle_deg>
 </sequenceParameters>
</ismrmrdHeader>"""


def test_sequence_info_in_bids_units() -> None:
    info = sequence_info(_HEADER)
    assert info == {"Manufacturer": "SIEMENS", "ManufacturersModelName": "Prisma", "MagneticFieldStrength": 2.89362,
                    "RepetitionTime": 0.0075, "EchoTime": [0.00246, 0.00492], "InversionTime": 0.9,
                    "FlipAngle": 9.0, "ProtocolName": "gre_moco", "AcquisitionDateTime": "2021-03-04T09:15:30.250"}


def test_sequence_info_falls_back_and_skips_what_is_missing() -> None:
    xml = ("<ismrmrdHeader><studyInformation><studyDate>20210304</studyDate></studyInformation>"
           "<sequenceParameters><TR>oops</TR></sequenceParameters></ismrmrdHeader>")
    assert sequence_info(xml) == {"AcquisitionDateTime": "2021-03-04T00:00:00"}
    assert sequence_info("not xml <") == {} and sequence_info("") == {}


# ------------------------------------------------------------------------------ plane names
def test_plane_names_follow_the_slab_orientation() -> None:
    assert plane_names(None) == ("sagittal", "coronal", "axial")
    assert plane_names(np.eye(4)) == ("sagittal", "coronal", "axial")
    # the paper's sagittal slab: read along z, phase along y, slices along x, 15 deg about the slice axis
    c, s = np.cos(np.radians(15)), np.sin(np.radians(15))
    sag = np.eye(4)
    sag[:3, :3] = np.array([[0, 0, 1], [s, c, 0], [c, -s, 0]]) @ np.diag([1.2, 1.0, 2.0])
    assert plane_names(sag) == ("axial", "coronal", "sagittal")
    coronal = np.eye(4)
    coronal[:3, :3] = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]])  # slices along y
    assert plane_names(coronal)[2] == "coronal"
    with pytest.raises(Exception, match="singular"):
        plane_names(np.zeros((4, 4)))


def test_comparison_figure_titles_name_patient_planes() -> None:
    sag = np.eye(4)
    sag[:3, :3] = np.array([[0, 0, 1], [0, 1, 0], [1, 0, 0]])
    vol = np.random.default_rng(0).random((6, 5, 4))
    fig = comparison_figure({"truth": vol, "corrected": vol}, affine_lps=sag)
    titles = [ax.get_title() for ax in fig.axes]
    assert titles[:3] == ["axial (i=3)", "coronal (j=2)", "sagittal (k=2)"]
    fig2d = comparison_figure({"a": vol[:, :, :1]}, affine_lps=sag)
    assert [ax.get_title() for ax in fig2d.axes] == ["sagittal (k=0)"]


# --------------------------------------------------------------------------- info on other files
def _fake_twix(path: Path) -> Path:
    path.write_bytes(struct.pack("<II", 0, 1) + bytes(4088))  # a VD/VE multi-RAID header
    return path


def test_info_on_twix_uses_the_reader_or_suggests_a_converter(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    import mocorecon.io as io_pkg

    dat = _fake_twix(tmp_path / "meas.dat")
    try:
        import mocorecon.io.twix as twix_mod
    except ImportError:  # pragma: no cover - the reader is being written
        twix_mod = None
    if twix_mod is not None:
        monkeypatch.setattr(twix_mod, "summarize_twix", lambda p: f"{p}: Siemens twix, 1 measurement", raising=False)
        rc, out, _ = _run(["info", str(dat)], capsys)
        assert rc == 0 and "Siemens twix, 1 measurement" in out
        monkeypatch.delattr(twix_mod, "summarize_twix")
    rc, _, err = _run(["info", str(dat)], capsys)
    assert rc == 1 and "Siemens twix" in err and "siemens_to_ismrmrd" in err
    monkeypatch.delattr(io_pkg, "twix", raising=False)
    monkeypatch.setitem(__import__("sys").modules, "mocorecon.io.twix", None)  # no reader at all
    rc, _, err = _run(["info", str(dat)], capsys)
    assert rc == 1 and "siemens_to_ismrmrd" in err and len(err.strip().splitlines()) == 1


def test_info_on_a_nifti_says_what_it_is(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out_path = write_nifti(tmp_path / "img.nii.gz", np.ones((3, 4, 5)), affine_lps=np.diag([2.0, 2.0, 3.0, 1.0]))
    rc, out, _ = _run(["info", str(out_path)], capsys)
    assert rc == 0 and "NIfTI image" in out and "3 x 4 x 5" in out and "2 x 2 x 3 mm" in out


def test_info_usage_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, _, err = _run(["info"], capsys)
    assert rc == 2 and "--tracking" in err
    rc, _, err = _run(["info", str(tmp_path / "missing.h5")], capsys)
    assert rc == 1 and "not found" in err
    junk = tmp_path / "junk.bin"
    junk.write_bytes(bytes(range(256)) * 4)
    rc, _, err = _run(["info", str(junk)], capsys)
    assert rc == 1 and "not a recognised raw-data file" in err


# ---------------------------------------------------------------------------- public names
def test_names_the_readme_documents_are_importable() -> None:
    import importlib

    text = README.read_text(encoding="utf-8")
    api = text.split("## Python API", 1)[1].split("\n## ", 1)[0]
    modules = set(re.findall(r"`(mocorecon(?:\.\w+)+)", api))
    assert {"mocorecon.coils", "mocorecon.phantom", "mocorecon.kspace"} <= modules
    for name in sorted(modules):
        parts = name.split(".")
        for cut in range(len(parts), 0, -1):  # a module, or a name inside one
            try:
                obj = importlib.import_module(".".join(parts[:cut]))
            except ImportError:
                continue
            for attr in parts[cut:]:
                obj = getattr(obj, attr)
            break
        else:  # pragma: no cover
            pytest.fail(f"README names {name}, which does not import")
    # the names listed after a module ("`mocorecon.coils`: `walsh_maps`, ...") exist in it
    for mod, names in re.findall(r"- `(mocorecon[\w.]*)`: ([^\n]+(?:\n  [^\n-][^\n]*)*)", api):
        module = importlib.import_module(mod)
        for item in re.findall(r"`(\w+)(?:\(|`)", names):
            if "." in item or item in ("mocorecon",):
                continue
            assert hasattr(module, item) or importlib.util.find_spec(f"{mod}.{item}") is not None, f"{mod}.{item}"


def test_warnings_module_state_is_restored(capsys: pytest.CaptureFixture[str]) -> None:
    before = warnings.showwarning
    _run(["info", "--help"], capsys)
    assert warnings.showwarning is before


def test_reconstruct_samples_takes_numpy_arrays() -> None:
    import torch

    from mocorecon.kspace import cartesian_kspace
    from mocorecon.reconstruction import ReconOptions, reconstruct_samples

    rng = np.random.default_rng(3)
    n = 8
    k = cartesian_kspace(n, n // 2, np.arange(n), None, n // 2, 0, [80.0, 80.0, 5.0])[..., :2].numpy()
    maps = (rng.standard_normal((2, n, n)) + 1j * rng.standard_normal((2, n, n))).astype(np.complex64)
    y = (rng.standard_normal((n, 2, n)) + 1j * rng.standard_normal((n, 2, n))).astype(np.complex64)
    opt = ReconOptions(max_iterations=3)
    a = reconstruct_samples(y, k, matrix=(n, n), voxel_size_mm=np.array([10.0, 10.0]), coil_maps=maps, options=opt)
    b = reconstruct_samples(torch.from_numpy(y), torch.from_numpy(k), matrix=(n, n), voxel_size_mm=(10.0, 10.0),
                            coil_maps=torch.from_numpy(maps), options=opt)
    torch.testing.assert_close(a.image, b.image)


def test_lambda_auto_or_a_number(capsys: pytest.CaptureFixture[str]) -> None:
    parse = cli._get_parser().parse_args
    assert cli._overrides(parse(["recon", "--lambda", "auto"]))["lambda"] == "auto"
    assert cli._overrides(parse(["recon", "--lambda", "0.05"]))["lambda"] == 0.05
    rc, _, err = _run(["recon", "--lambda", "strong"], capsys)
    assert rc == 2 and "--lambda: expected a number or auto, got 'strong'" in err and "Traceback" not in err
