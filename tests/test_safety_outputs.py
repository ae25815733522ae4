"""Issue 8, items 1, 2 and 9: outputs never overwrite inputs, are checked before any work, and are
replaced all together or not at all (failure, full disk, SIGINT, SIGTERM)."""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
from pathlib import Path

import nibabel
import pytest
from matplotlib.figure import Figure
from safety_helpers import (
    hidden_files,
    make_dataset,
    one_line_error,
    run_cli,
    start,
    subprocess_env,
    wait_for_marks,
    write_wrapper,
)

from mocorecon.errors import InputError


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_dataset(tmp_path_factory)


@pytest.fixture
def data(dataset: Path, tmp_path: Path) -> Path:
    """A private copy: these tests try to overwrite the inputs."""
    dst = tmp_path / "data"
    shutil.copytree(dataset, dst)
    return dst


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {p.name: p.read_bytes() for p in folder.iterdir() if p.is_file()}


def _recon(data: Path, *extra: object) -> list[object]:
    return ["recon", data / "recon.yaml", "--iterations", "2", "-q", *extra]


# ------------------------------------------------------------------ 1. outputs vs inputs
def test_motion_plot_onto_an_input_is_refused(data: Path, capsys: pytest.CaptureFixture[str]) -> None:
    before = _snapshot(data)
    # the case: the raw data as the plot
    rc, err = one_line_error(_recon(data, "--out", data / "o.nii.gz", "--motion-plot", data / "kspace.h5"), capsys)
    assert rc == 2 and "motion_plot" in err
    # an input that is named like a plot is refused as an input
    trk = data / "trk.png"
    shutil.copy(data / "motion.csv", trk)
    before = _snapshot(data)
    rc, err = one_line_error(_recon(data, "--out", data / "o.nii.gz", "--tracking", trk, "--motion-plot", trk),
                             capsys)
    assert rc == 2 and "tracking input" in err
    assert _snapshot(data) == before and not (data / "o.nii.gz").exists()


def test_sidecar_onto_the_config_file(data: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = data / "job.json"  # a YAML config with an unlucky name
    shutil.copy(data / "recon.yaml", cfg)
    before = cfg.read_bytes()
    rc, err = one_line_error(["recon", cfg, "--out", data / "job.nii.gz", "-q"], capsys)
    assert rc == 2 and "config input" in err and cfg.read_bytes() == before


def test_plot_with_a_wrong_extension_is_refused(data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, err = one_line_error(_recon(data, "--out", tmp_path / "o.nii.gz", "--set",
                                    f"motion_plot={tmp_path / 'out' / 'mp.txt'}"), capsys)
    assert rc == 2 and "motion_plot" in err and ".png" in err
    assert not (tmp_path / "out").exists() and not (tmp_path / "o.nii.gz").exists()


def test_image_onto_an_hdf5_named_like_nifti(data: Path, capsys: pytest.CaptureFixture[str]) -> None:
    scan = data / "scan.nii"
    shutil.copy(data / "kspace.h5", scan)
    before = scan.read_bytes()
    rc, err = one_line_error(["recon", "--kspace", scan, "--out", scan, "-q"], capsys)
    assert rc == 2 and "kspace" in err and scan.read_bytes() == before


def test_sidecar_onto_the_tracking_log(data: Path, capsys: pytest.CaptureFixture[str]) -> None:
    trk = data / "trk.json"
    shutil.copy(data / "motion.csv", trk)
    before = trk.read_bytes()
    rc, err = one_line_error(["recon", "--kspace", data / "kspace.h5", "--tracking", trk, "--tracking-format", "csv",
                              "--cross-calibration", data / "xcal.txt", "--clock-offset", "12.5",
                              "--out", data / "trk.nii.gz", "-q"], capsys)
    assert rc == 2 and "tracking" in err and "sidecar" in err
    assert trk.read_bytes() == before and not (data / "trk.nii.gz").exists()


def test_hard_link_to_an_input_is_refused(data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "o.nii.gz"
    os.link(data / "kspace.h5", out)
    before = (data / "kspace.h5").read_bytes()
    rc, err = one_line_error(_recon(data, "--out", out), capsys)
    assert rc == 2 and "hard link" in err and (data / "kspace.h5").read_bytes() == before


def test_symlink_output(data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # a link to an input: refused
    link = tmp_path / "link.nii.gz"
    link.symlink_to(data / "kspace.h5")
    rc, err = one_line_error(_recon(data, "--out", link), capsys)
    assert rc == 2 and "symbolic link" in err
    # a link to another file: written through, the link stays a link
    real = tmp_path / "real" / "image.nii.gz"
    real.parent.mkdir()
    real.write_bytes(b"old")
    other = tmp_path / "other.nii.gz"
    other.symlink_to(real)
    rc, _, err = run_cli(_recon(data, "--out", other), capsys)
    assert rc == 0, err
    assert other.is_symlink() and nibabel.load(real).shape == (16, 16, 8)
    assert (tmp_path / "other.json").exists()


def test_split_stack_group_file_onto_an_input(data: Path, capsys: pytest.CaptureFixture[str]) -> None:
    trk = data / "o_group2.json"  # where group 2 of a split 2D stack writing o.nii.gz puts its sidecar
    shutil.copy(data / "motion.csv", trk)
    rc, err = one_line_error(_recon(data, "--out", data / "o.nii.gz", "--tracking", trk), capsys)
    assert rc == 2 and "o_group2.json" in err


# ------------------------------------------------------------- 9. destinations up front
def test_destination_checks_before_the_solve(data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    import mocorecon.pipeline.run as run

    def no_read(*args: object, **kwargs: object) -> None:
        raise AssertionError("the k-space was read before the outputs were checked")

    monkeypatch.setattr(run, "read_raw", no_read)
    (tmp_path / "dir.nii.gz").mkdir()
    rc, err = one_line_error(_recon(data, "--out", tmp_path / "dir.nii.gz"), capsys)
    assert rc == 2 and "existing folder" in err
    rc, err = one_line_error(_recon(data, "--out", tmp_path / "out" / ".nii.gz"), capsys)
    assert rc == 2 and "output" in err and not (tmp_path / "out").exists()
    keep = tmp_path / "keep.nii.gz"
    keep.write_bytes(b"precious")
    (tmp_path / "keep.json").mkdir()  # the sidecar cannot be written
    rc, err = one_line_error(_recon(data, "--out", keep), capsys)
    assert rc == 2 and "keep.json" in err and keep.read_bytes() == b"precious"
    blocker = tmp_path / "file"
    blocker.write_text("x")
    rc, err = one_line_error(_recon(data, "--out", blocker / "sub" / "o.nii.gz"), capsys)
    assert rc == 1 and "output folder" in err


# ------------------------------------------------------------------ 2. all or none
def _old_outputs(tmp_path: Path) -> tuple[Path, dict[str, bytes]]:
    out = tmp_path / "out" / "o.nii.gz"
    out.parent.mkdir()
    for name, content in (("o.nii.gz", b"old image"), ("o.json", b"{}"), ("m.png", b"old plot")):
        (out.parent / name).write_bytes(content)
    return out, _snapshot(out.parent)


def test_full_disk_keeps_the_old_outputs(data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                         monkeypatch: pytest.MonkeyPatch) -> None:
    out, before = _old_outputs(tmp_path)

    def full(img: object, filename: object, *args: object, **kwargs: object) -> None:
        Path(filename).write_bytes(b"\x1f\x8b half")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(nibabel, "save", full)
    rc, err = one_line_error(_recon(data, "--out", out, "--motion-plot", out.parent / "m.png"), capsys)
    assert rc == 1 and "no space left on device" in err.lower() and "kept" in err
    assert _snapshot(out.parent) == before and hidden_files(out.parent) == []


def test_a_late_failure_replaces_nothing(data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                         monkeypatch: pytest.MonkeyPatch) -> None:
    """The plot fails after the image is written: neither image nor sidecar is replaced."""
    out, before = _old_outputs(tmp_path)

    def broken(self: Figure, *args: object, **kwargs: object) -> None:
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(Figure, "savefig", broken)
    rc, err = one_line_error(_recon(data, "--out", out, "--motion-plot", out.parent / "m.png"), capsys)
    assert rc == 1 and "m.png" in err
    assert _snapshot(out.parent) == before and hidden_files(out.parent) == []


def test_success_replaces_all_and_the_sidecar_names_the_image(data: Path, tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    out, before = _old_outputs(tmp_path)
    rc, _, err = run_cli(_recon(data, "--out", out, "--motion-plot", out.parent / "m.png"), capsys)
    assert rc == 0, err
    after = _snapshot(out.parent)
    assert all(after[k] != before[k] for k in before) and hidden_files(out.parent) == []
    import hashlib

    side = json.loads(after["o.json"])
    assert side["output_sha256"] == hashlib.sha256(after["o.nii.gz"]).hexdigest()


def test_atomic_group_rolls_back_a_failed_rename(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from mocorecon.io.atomic import AtomicGroup

    a, b = tmp_path / "a.nii", tmp_path / "a.json"
    a.write_text("old a")
    b.write_text("old b")
    real = os.replace

    def fail_on_json(src: object, dst: object) -> None:
        if str(dst).endswith("a.json"):
            raise OSError(errno.EIO, "Input/output error")
        real(src, dst)

    monkeypatch.setattr(os, "replace", fail_on_json)
    with pytest.raises(InputError, match="a.json"), AtomicGroup() as group:
        group.stage(a).write_text("new a")
        group.stage(b).write_text("new b")
        group.commit()
    assert a.read_text() == "old a" and b.read_text() == "old b"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.json", "a.nii"]


@pytest.mark.parametrize("signum, code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_signal_during_the_write_replaces_nothing(data: Path, tmp_path: Path, signum: int, code: int) -> None:
    out, before = _old_outputs(tmp_path)
    mark = tmp_path / "mark"
    mark.mkdir()
    proc = start(["recon", data / "recon.yaml", "--iterations", "2", "-q", "--out", out,
                  "--motion-plot", out.parent / "m.png"], write_wrapper(tmp_path), subprocess_env(mark, pause="plot"))
    wait_for_marks(mark, 1, proc)  # the new image and plot are written; the sidecar is not
    proc.send_signal(signum)
    try:
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == code, err
    assert "interrupted" in err and "Traceback" not in err
    assert _snapshot(out.parent) == before and hidden_files(out.parent) == []


# ------------------------------------------------------- split 2D stacks: all files together
def _split_stack(dataset: Path, tmp_path: Path) -> Path:
    """A 2D stack of 3 slices at non-uniform spacing (0, 5, 15 mm): written as two groups."""
    import dataclasses

    import numpy as np

    from mocorecon.io.ismrmrd import read_ismrmrd, write_ismrmrd

    raw = read_ismrmrd(str(dataset / "kspace_static.h5"))
    keep = np.isin(raw.e2, [0, 1, 3])
    sl = np.searchsorted([0, 1, 3], raw.e2[keep])
    offset = np.array([0.0, 5.0, 15.0])[sl]
    two_d = dataclasses.replace(
        raw, kspace=raw.kspace[keep], e1=raw.e1[keep], e2=np.zeros(int(keep.sum()), np.int64), slice=sl,
        time_s=raw.time_s[keep], center_sample=raw.center_sample[keep], read_dir=raw.read_dir[keep],
        phase_dir=raw.phase_dir[keep], slice_dir=raw.slice_dir[keep],
        position=raw.position[keep] + offset[:, None] * raw.slice_dir[keep],
        encoded_matrix=np.array([*raw.encoded_matrix[:2], 1]), recon_matrix=np.array([*raw.recon_matrix[:2], 1]),
        encoded_fov_mm=np.array([*raw.encoded_fov_mm[:2], 5.0]), recon_fov_mm=np.array([*raw.recon_fov_mm[:2], 5.0]),
        center_e2=0, e2_limits=(0, 0), slice_limits=(0, 2), average=None, repetition=None, contrast=None,
        segment=None, phase=None, set=None, flags=None, acquisition_index=None, calib_kspace=None,
        calib_e1=None, calib_e2=None, calib_slice=None)
    path = tmp_path / "stack.h5"
    write_ismrmrd(path, two_d)
    return path


def test_split_stack_writes_every_group_or_none(dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    import warnings

    stack = _split_stack(dataset, tmp_path)
    out = tmp_path / "out" / "o.nii.gz"
    argv = ["recon", "--kspace", stack, "--out", out, "--iterations", "2", "-q"]
    with warnings.catch_warnings():  # "non-uniform slice spacing": logged by the CLI
        warnings.simplefilter("ignore", UserWarning)
        rc, _, err = run_cli(argv, capsys)
        assert rc == 0, err
        names = sorted(p.name for p in out.parent.iterdir())
        assert names == ["o.json", "o.nii.gz", "o_group2.json", "o_group2.nii.gz"]
        side = json.loads((out.parent / "o_group2.json").read_text())
        assert side["slice_group"] == 1 and len(side["output_files"]) == 2
        before = _snapshot(out.parent)
        calls: list[str] = []
        real = nibabel.save

        def fail_second(img: object, filename: object, *args: object, **kwargs: object) -> None:
            calls.append(str(filename))
            if len(calls) == 2:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            real(img, filename, *args, **kwargs)

        monkeypatch.setattr(nibabel, "save", fail_second)
        rc, _, err = run_cli([*argv[:-3], "--iterations", "3", "-q"], capsys)
    assert rc == 1 and "no space left" in err.lower() and len(calls) == 2
    assert _snapshot(out.parent) == before and hidden_files(out.parent) == []
