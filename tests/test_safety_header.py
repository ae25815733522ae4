"""Issue 8, items 5, 6, 9 and 10: ISMRMRD headers and data that used to give a wrong image with
exit 0 are refused (or repaired with a warning that reaches the sidecar) before the solve."""

from __future__ import annotations

import dataclasses
import json
import warnings
from pathlib import Path

import numpy as np
import pytest
from safety_helpers import make_dataset, one_line_error, run_cli

from mocorecon.io.ismrmrd import read_ismrmrd, write_ismrmrd


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_dataset(tmp_path_factory)


@pytest.fixture(scope="module")
def raw(dataset: Path):
    return read_ismrmrd(str(dataset / "kspace_static.h5"))


def _write(tmp_path: Path, raw, name: str = "bad.h5", **changes) -> Path:
    path = tmp_path / name
    write_ismrmrd(path, dataclasses.replace(raw, **changes))
    return path


def _recon(path: Path, tmp_path: Path) -> list[object]:
    return ["recon", "--kspace", path, "--out", tmp_path / "o.nii.gz", "--iterations", "2", "-q"]


# ------------------------------------------------------------------- 5. encoding centres
@pytest.mark.parametrize("centre", [-4, -1, 9])
def test_centre_outside_the_limits_is_refused(raw, tmp_path: Path, centre: int,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    assert raw.e2_limits == (0, 7)
    path = _write(tmp_path, raw, center_e2=centre)
    rc, err = one_line_error(_recon(path, tmp_path), capsys)
    assert rc == 1 and "kspace_encoding_step_2.center" in err and str(centre) in err
    assert not (tmp_path / "o.nii.gz").exists()


# ------------------------------------------------------------- 6. indices outside limits
def test_a_few_lines_outside_the_limits_are_dropped_with_a_warning(raw, tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    e1 = raw.e1.copy()
    e1[5] = 16  # maximum is 15: used to be an aliased line
    path = _write(tmp_path, raw, e1=e1)
    with warnings.catch_warnings():  # the CLI logs warnings (logging.captureWarnings): not recordable here
        warnings.filterwarnings("ignore", message=".*outside encoding", category=UserWarning)
        rc, _, err = run_cli(_recon(path, tmp_path), capsys)
    assert rc == 0, err
    side = json.loads((tmp_path / "o.json").read_text())
    note = [w for w in side["warnings"] if "outside" in w]
    first = int(raw.acquisition_index[5])  # noise readouts come first in the file
    assert note and f"acquisition {first}:" in note[0] and "kspace_encode_step_1" in note[0] and "1 of" in note[0]
    with pytest.warns(UserWarning, match="kspace_encode_step_1"):
        assert read_ismrmrd(str(path)).n_readouts == raw.n_readouts - 1


def test_many_lines_outside_the_limits_are_refused(raw, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    e1 = raw.e1.copy()
    e1[10:20] = 100  # the e1=100, on 10 of 128 readouts
    path = _write(tmp_path, raw, e1=e1)
    rc, err = one_line_error(_recon(path, tmp_path), capsys)
    first = int(raw.acquisition_index[10])
    assert rc == 1 and "kspace_encode_step_1" in err and f"acquisition {first}:" in err and "10 of" in err


# ------------------------------------------------------------------ 9. sizes up front
def test_recon_space_larger_than_encoded_space(raw, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    fov = raw.recon_fov_mm.copy()
    fov[1] = raw.encoded_fov_mm[1] * 2
    path = _write(tmp_path, raw, recon_fov_mm=fov)
    rc, err = one_line_error(_recon(path, tmp_path), capsys)
    assert rc == 1 and "reconSpace.fieldOfView_mm.y" in err


def test_absurd_matrix_is_refused_from_a_memory_estimate(raw, tmp_path: Path,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    big = np.array([100000, 100000, 100000])
    path = _write(tmp_path, raw, recon_matrix=big, encoded_matrix=big * np.array([2, 1, 1]),
                  recon_fov_mm=np.array([1e5, 1e5, 1e5]), encoded_fov_mm=np.array([2e5, 1e5, 1e5]))
    rc, err = one_line_error(_recon(path, tmp_path), capsys)
    assert rc == 1 and "matrixSize" in err and "memory" in err and ("EiB" in err or "PiB" in err)


def test_memory_estimate_grows_with_the_problem() -> None:
    from mocorecon.memory import estimate_recon_bytes

    small = estimate_recon_bytes((64, 64, 64), 8, 64**3)
    assert 100 * 2**20 < small < 4 * 2**30  # measured peak RSS at 64^3 x 8 coils: 1.2 GB
    assert estimate_recon_bytes((128, 128, 128), 8, 128**3) > 6 * small
    assert estimate_recon_bytes((64, 64, 64), 8, 64**3, n_states=4) > small
    assert estimate_recon_bytes((100000,) * 3, 8, 1) > 2**60  # exact integers: no overflow


# ------------------------------------------------------------------- 10. all-zero data
def test_all_zero_kspace_is_named(raw, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = _write(tmp_path, raw, kspace=np.zeros_like(raw.kspace))
    rc, err = one_line_error(_recon(path, tmp_path), capsys)
    assert rc == 1 and "zero" in err and "k-space box" not in err
