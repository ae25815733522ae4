"""NIfTI geometry, atomic output and sidecars, checked against nibabel as the independent truth."""

from __future__ import annotations

import json
import os
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
import torch
from nibabel.affines import apply_affine
from scipy.spatial.transform import Rotation

from mocorecon.errors import InputError
from mocorecon.io import atomic as atomic_mod
from mocorecon.io.atomic import atomic_output, write_json_atomic, write_text_atomic
from mocorecon.io.nifti import (
    SliceGroup,
    affine_lps,
    affine_ras,
    read_nifti,
    sidecar_path,
    stack_affine,
    write_nifti,
)

FLIP = np.diag([-1.0, -1.0, 1.0])


def oblique_m(handed: int = 1) -> np.ndarray:
    """Orthonormal (read, phase, slice) columns; ``handed=-1`` flips slice (left-handed)."""
    m = Rotation.from_euler("zyx", [32.0, -17.0, 61.0], degrees=True).as_matrix()
    return m @ np.diag([1.0, 1.0, float(handed)])


GEOM = {
    "p": np.array([12.5, -31.0, 47.25]),
    "dv": np.array([1.25, 2.0, 3.5]),
    "n": np.array([9, 8, 5]),
}


def voxel_lps(m: np.ndarray, p: np.ndarray, dv: np.ndarray, n: np.ndarray, ijk) -> np.ndarray:
    """DESIGN section 4 directly: ``p + M @ ((ijk - N//2) * dv)``."""
    return p + m @ ((np.asarray(ijk, dtype=float) - n // 2) * dv)


def no_hidden_files(folder: Path) -> bool:
    return not [f for f in os.listdir(folder) if f.startswith(".")]


# --------------------------------------------------------------------------- affine maths


def test_affine_lps_formula():
    m = oblique_m()
    a = affine_lps(m[:, 0], m[:, 1], m[:, 2], GEOM["p"], GEOM["dv"], GEOM["n"])
    assert a.shape == (4, 4) and a.dtype == np.float64
    np.testing.assert_allclose(a[:3, :3], m @ np.diag(GEOM["dv"]), atol=1e-12)
    np.testing.assert_allclose(a[:3, 3], GEOM["p"] - m @ (GEOM["dv"] * (GEOM["n"] // 2)))
    np.testing.assert_array_equal(a[3], [0, 0, 0, 1])
    np.testing.assert_allclose(a @ np.r_[GEOM["n"] // 2, 1.0], np.r_[GEOM["p"], 1.0])
    np.testing.assert_allclose(affine_ras(a), np.diag([-1.0, -1.0, 1.0, 1.0]) @ a)


def test_affine_lps_accepts_torch_and_rejects_bad_input():
    m = oblique_m()
    a = affine_lps(*(torch.tensor(m[:, c]) for c in range(3)), torch.tensor(GEOM["p"]),
                   torch.tensor(GEOM["dv"]), torch.tensor(GEOM["n"]))
    b = affine_lps(m[:, 0], m[:, 1], m[:, 2], GEOM["p"], GEOM["dv"], GEOM["n"])
    np.testing.assert_allclose(a, b)
    with pytest.raises(InputError, match="orthonormal"):
        affine_lps([1, 0, 0], [1, 0, 0], [0, 0, 1], GEOM["p"], GEOM["dv"], GEOM["n"])
    with pytest.raises(InputError, match="voxel_size_mm"):
        affine_lps(m[:, 0], m[:, 1], m[:, 2], GEOM["p"], [1, 0, 1], GEOM["n"])
    with pytest.raises(InputError, match="matrix"):
        affine_lps(m[:, 0], m[:, 1], m[:, 2], GEOM["p"], GEOM["dv"], [8, 8.5, 8])


@pytest.mark.parametrize("handed", [1, -1])
@pytest.mark.parametrize("ext", [".nii", ".nii.gz"])
def test_oblique_geometry_roundtrip_with_nibabel(tmp_path, ext, handed):
    m, p, dv, n = oblique_m(handed), GEOM["p"], GEOM["dv"], GEOM["n"]
    a = affine_lps(m[:, 0], m[:, 1], m[:, 2], p, dv, n)
    rng = np.random.default_rng(0)
    data = rng.random(tuple(n)).astype(np.float32)
    out = write_nifti(tmp_path / f"img{ext}", data, affine_lps=a)
    assert out == tmp_path / f"img{ext}"

    img = nib.load(out)
    assert isinstance(img, nib.Nifti1Image)
    sform, scode = img.header.get_sform(coded=True)
    qform, qcode = img.header.get_qform(coded=True)
    assert int(scode) == 1 and int(qcode) == 1
    np.testing.assert_allclose(sform, qform, atol=1e-5)
    np.testing.assert_allclose(img.affine, affine_ras(a), atol=1e-4)
    assert img.header.get_xyzt_units() == ("mm", "sec")
    assert img.get_data_dtype() == np.float32
    np.testing.assert_allclose(img.dataobj[...], data)

    centre = apply_affine(img.affine, n // 2)
    np.testing.assert_allclose(centre, FLIP @ p, atol=1e-4)
    for ijk in ([0, 0, 0], [8, 7, 4], [3, 1, 2], [0, 5, 4]):
        np.testing.assert_allclose(
            apply_affine(img.affine, ijk), FLIP @ voxel_lps(m, p, dv, n, ijk), atol=1e-4
        )
    # the qform alone (rotation + pixdim + qfac) gives the same geometry
    for ijk in ([0, 0, 0], [8, 7, 4]):
        np.testing.assert_allclose(
            apply_affine(qform, ijk), FLIP @ voxel_lps(m, p, dv, n, ijk), atol=1e-4
        )

    back, a_back = read_nifti(out)
    np.testing.assert_allclose(a_back, a, atol=1e-4)
    np.testing.assert_allclose(back, data)


def test_axis_aligned_axcodes(tmp_path):
    # read = +x LPS (towards L), phase = +y (towards P), slice = +z (towards S)
    a = affine_lps([1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 0], [1, 1, 1], [4, 4, 4])
    out = write_nifti(tmp_path / "ax.nii.gz", np.ones((4, 4, 4)), affine_lps=a)
    img = nib.load(out)
    assert nib.aff2axcodes(img.affine) == ("L", "P", "S")
    # the reverse directions give R, A, S
    a2 = affine_lps([-1, 0, 0], [0, -1, 0], [0, 0, 1], [0, 0, 0], [1, 1, 1], [4, 4, 4])
    out2 = write_nifti(tmp_path / "ax2.nii", np.ones((4, 4, 4)), affine_lps=a2)
    assert nib.aff2axcodes(nib.load(out2).affine) == ("R", "A", "S")


# --------------------------------------------------------------------------- data types


def test_magnitude_float32_by_default_and_complex64_on_request(tmp_path):
    a = affine_lps([1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 0], [1, 1, 1], [3, 4, 2])
    rng = np.random.default_rng(1)
    z = (rng.standard_normal((3, 4, 2)) + 1j * rng.standard_normal((3, 4, 2))).astype(
        np.complex128
    )
    mag = write_nifti(tmp_path / "mag.nii.gz", z, affine_lps=a)
    img = nib.load(mag)
    assert img.get_data_dtype() == np.float32
    np.testing.assert_allclose(img.dataobj[...], np.abs(z), rtol=1e-6)

    cpx = write_nifti(tmp_path / "cpx.nii.gz", torch.from_numpy(z), affine_lps=a, complex_output=True)
    img = nib.load(cpx)
    assert img.get_data_dtype() == np.complex64
    np.testing.assert_allclose(img.dataobj[...], z.astype(np.complex64))
    data, _ = read_nifti(cpx)
    assert data.dtype == np.complex64

    # real input with complex_output gets a zero imaginary part
    real = write_nifti(tmp_path / "r.nii", np.abs(z), affine_lps=a, complex_output=True)
    d, _ = read_nifti(real)
    assert d.dtype == np.complex64 and np.all(d.imag == 0)


def test_torch_conj_view_is_resolved(tmp_path):
    a = affine_lps([1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 0], [1, 1, 1], [2, 2, 2])
    t = torch.complex(torch.ones(2, 2, 2), torch.full((2, 2, 2), 2.0)).conj()
    out = write_nifti(tmp_path / "c.nii.gz", t, affine_lps=a, complex_output=True)
    d, _ = read_nifti(out)
    np.testing.assert_allclose(d, np.full((2, 2, 2), 1 - 2j, dtype=np.complex64))


def test_4d_volume(tmp_path):
    m = oblique_m()
    a = affine_lps(m[:, 0], m[:, 1], m[:, 2], GEOM["p"], GEOM["dv"], GEOM["n"])
    data = np.arange(9 * 8 * 5 * 3, dtype=np.float32).reshape(9, 8, 5, 3)
    out = write_nifti(tmp_path / "v4.nii.gz", torch.from_numpy(data), affine_lps=a)
    img = nib.load(out)
    assert img.shape == (9, 8, 5, 3)
    np.testing.assert_allclose(img.header.get_zooms()[:3], GEOM["dv"], rtol=1e-6)
    assert int(img.header.get_sform(coded=True)[1]) == 1
    np.testing.assert_allclose(img.dataobj[...], data)


def test_bad_extension_shape_and_affine(tmp_path):
    a = np.eye(4)
    with pytest.raises(InputError, match="out.img"):
        write_nifti(tmp_path / "out.img", np.ones((2, 2, 2)), affine_lps=a)
    with pytest.raises(InputError, match="read, phase, slice"):
        write_nifti(tmp_path / "o.nii", np.ones((2, 2, 2, 2, 2)), affine_lps=a)
    with pytest.raises(InputError, match="4x4"):
        write_nifti(tmp_path / "o.nii", np.ones((2, 2, 2)), affine_lps=np.eye(3))
    assert not list(tmp_path.iterdir())


def test_read_nifti_errors(tmp_path):
    with pytest.raises(InputError, match="missing.nii"):
        read_nifti(tmp_path / "missing.nii")
    bad = tmp_path / "bad.nii.gz"
    bad.write_bytes(b"not a nifti file")
    with pytest.raises(InputError, match="bad.nii.gz"):
        read_nifti(bad)


# --------------------------------------------------------------------------- sidecar


def test_sidecar_path_naming():
    assert sidecar_path("/x/out.nii.gz") == Path("/x/out.json")
    assert sidecar_path("/x/out.nii") == Path("/x/out.json")
    assert sidecar_path("sub-01_T1w.nii.gz") == Path("sub-01_T1w.json")
    with pytest.raises(InputError):
        sidecar_path("out.mgz")


@pytest.mark.parametrize("ext", [".nii", ".nii.gz"])
def test_sidecar_written_with_numpy_and_torch_values(tmp_path, ext):
    a = np.eye(4)
    side = {
        "inputs": [tmp_path / "raw.h5"],
        "max_rotation_deg": np.float32(1.5),
        "iterations": np.int64(12),
        "residuals": np.array([1.0, 0.5, 0.25]),
        "matrix": torch.tensor([[1.0, 2.0], [3.0, 4.0]]),
        "converged": np.bool_(True),
        "bad": float("nan"),
    }
    out = write_nifti(tmp_path / f"out{ext}", np.ones((2, 2, 2)), affine_lps=a, sidecar=side)
    js = tmp_path / "out.json"
    assert js == sidecar_path(out) and js.exists()
    text = js.read_text()
    assert text.startswith('{\n  "inputs"')  # indent 2
    obj = json.loads(text)
    assert obj == {
        "inputs": [str(tmp_path / "raw.h5")],
        "max_rotation_deg": 1.5,
        "iterations": 12,
        "residuals": [1.0, 0.5, 0.25],
        "matrix": [[1.0, 2.0], [3.0, 4.0]],
        "converged": True,
        "bad": None,
    }
    assert no_hidden_files(tmp_path)


def test_unserialisable_sidecar_leaves_outputs_untouched(tmp_path):
    target = tmp_path / "o.nii.gz"
    write_nifti(target, np.ones((2, 2, 2)), affine_lps=np.eye(4), sidecar={"a": 1})
    before = target.read_bytes(), sidecar_path(target).read_bytes()
    with pytest.raises(TypeError):
        write_nifti(target, np.zeros((2, 2, 2)), affine_lps=np.eye(4), sidecar={"a": object()})
    assert (target.read_bytes(), sidecar_path(target).read_bytes()) == before
    assert no_hidden_files(tmp_path)


# --------------------------------------------------------------------------- atomic output


def test_failed_save_keeps_old_file_and_leaves_no_temp(tmp_path, monkeypatch):
    target = tmp_path / "out.nii.gz"
    write_nifti(target, np.ones((3, 3, 3)), affine_lps=np.eye(4))
    before = target.read_bytes()
    seen: list[Path] = []

    def broken_save(img, filename, *args, **kwargs):
        seen.append(Path(filename))
        Path(filename).write_bytes(b"\x1f\x8b partial garbage")  # fail mid-way
        raise OSError("disk full")

    monkeypatch.setattr(nib, "save", broken_save)
    with pytest.raises(OSError, match="disk full"):
        write_nifti(target, np.zeros((3, 3, 3)), affine_lps=np.eye(4))
    assert target.read_bytes() == before
    assert seen and seen[0].parent == tmp_path and seen[0].name.startswith(".")
    assert seen[0].name.endswith(".nii.gz")  # nibabel picks gzip from the name
    assert not seen[0].exists()
    assert sorted(os.listdir(tmp_path)) == ["out.nii.gz"]


def test_atomic_output_success_and_exception(tmp_path):
    target = tmp_path / "a.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError):
        with atomic_output(target) as tmp:
            assert tmp.exists() and tmp.parent == tmp_path and tmp.suffix == ".txt"
            tmp.write_text("new, half")
            raise RuntimeError("boom")
    assert target.read_text() == "old"
    assert no_hidden_files(tmp_path)
    with atomic_output(target) as tmp:
        tmp.write_text("new")
    assert target.read_text() == "new"
    assert no_hidden_files(tmp_path)


def test_missing_folders_are_created(tmp_path):
    deep = tmp_path / "a" / "b" / "c" / "out.nii.gz"
    write_nifti(deep, np.ones((2, 2, 2)), affine_lps=np.eye(4), sidecar={"k": 1})
    assert deep.exists() and (deep.parent / "out.json").exists()
    write_text_atomic(tmp_path / "x" / "y.txt", "hi")
    assert (tmp_path / "x" / "y.txt").read_text() == "hi"
    write_json_atomic(tmp_path / "j" / "z.json", {"v": np.arange(3)})
    assert json.loads((tmp_path / "j" / "z.json").read_text()) == {"v": [0, 1, 2]}


def _can_write(folder: Path) -> bool:
    probe = folder / "probe"
    try:
        probe.write_text("x")
    except OSError:
        return False
    probe.unlink()
    return True


def test_unwritable_folder_raises_input_error(tmp_path):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o500)
    try:
        if _can_write(locked):
            pytest.skip("running with privileges that ignore folder permissions (root)")
        with pytest.raises(InputError, match="locked"):
            write_nifti(locked / "out.nii.gz", np.ones((2, 2, 2)), affine_lps=np.eye(4))
    finally:
        locked.chmod(0o700)


def test_folder_that_is_a_file_raises_input_error(tmp_path):
    blocker = tmp_path / "blocker"
    blocker.write_text("I am a file")
    with pytest.raises(InputError, match="blocker"):
        write_nifti(blocker / "out.nii.gz", np.ones((2, 2, 2)), affine_lps=np.eye(4))


def test_temp_creation_failure_names_folder(tmp_path, monkeypatch):
    real_open = os.open

    def deny(path, flags, *args):
        if flags & os.O_CREAT:
            raise PermissionError(13, "Permission denied")
        return real_open(path, flags, *args)

    monkeypatch.setattr(atomic_mod.os, "open", deny)
    with pytest.raises(InputError, match=str(tmp_path)):
        write_text_atomic(tmp_path / "t.txt", "x")
    monkeypatch.undo()
    assert not list(tmp_path.iterdir())


# --------------------------------------------------------------------------- 2D stacks


def _stack_geometry():
    m = oblique_m()
    dv = np.array([1.5, 1.25])
    n = np.array([10, 7])
    centre = np.array([4.0, -9.0, 22.0])
    return m, dv, n, centre


def test_stack_shuffled_slices_sorted_single_group(tmp_path):
    m, dv, n, centre = _stack_geometry()
    spacing = 4.5
    z = np.array([2, 0, 4, 1, 3])  # acquisition order (interleaved)
    pos = centre + np.outer(z * spacing, m[:, 2])
    groups = stack_affine(m[:, 0], m[:, 1], np.tile(m[:, 2], (5, 1)), pos, dv, n)
    assert len(groups) == 1 and isinstance(groups[0], SliceGroup)
    idx, aff = groups[0]
    np.testing.assert_array_equal(idx, [1, 3, 0, 4, 2])
    assert groups[0].step_mm == pytest.approx(spacing)
    np.testing.assert_allclose(aff[:3, 2], m[:, 2] * spacing, atol=1e-12)
    np.testing.assert_allclose(aff[:3, :2], m[:, :2] * dv, atol=1e-12)
    np.testing.assert_allclose(aff[:3, 3], pos[1] - m[:, :2] @ (dv * (n // 2)), atol=1e-12)
    # every slice centre lands on (N0//2, N1//2, k) of the stacked volume
    for k, i in enumerate(idx):
        np.testing.assert_allclose(aff @ np.r_[n // 2, k, 1.0], np.r_[pos[i], 1.0], atol=1e-9)
    # and the stacked file overlays correctly in nibabel
    vol = np.zeros((n[0], n[1], 5), dtype=np.float32)
    out = write_nifti(tmp_path / "stack.nii.gz", vol, affine_lps=aff)
    img = nib.load(out)
    np.testing.assert_allclose(
        apply_affine(img.affine, [n[0] // 2, n[1] // 2, 4]), FLIP @ pos[2], atol=1e-4
    )
    np.testing.assert_allclose(*[img.header.get_sform(), img.header.get_qform()], atol=1e-5)


def test_stack_reverse_slice_dir_orders_by_slice_dir():
    m, dv, n, centre = _stack_geometry()
    pos = centre + np.outer([0.0, -3.0, -6.0], m[:, 2])  # acquired descending
    (group,) = stack_affine(m[:, 0], m[:, 1], m[:, 2], pos, dv, n)
    np.testing.assert_array_equal(group.indices, [2, 1, 0])
    assert np.dot(group.affine_lps[:3, 2], m[:, 2]) == pytest.approx(3.0)


def test_stack_non_uniform_spacing_splits_with_warning():
    m, dv, n, centre = _stack_geometry()
    z = np.array([0.0, 5.0, 10.0, 22.0, 27.0, 32.0])
    pos = centre + np.outer(z[[3, 0, 4, 1, 5, 2]], m[:, 2])
    with pytest.warns(UserWarning, match="non-uniform slice spacing"):
        groups = stack_affine(m[:, 0], m[:, 1], m[:, 2], pos, dv, n)
    assert len(groups) == 2
    np.testing.assert_array_equal(groups[0].indices, [1, 3, 5])
    np.testing.assert_array_equal(groups[1].indices, [0, 2, 4])
    for g in groups:
        np.testing.assert_allclose(g.affine_lps[:3, 2], m[:, 2] * 5.0, atol=1e-12)


def test_stack_mixed_orientations_split_with_warning():
    m, dv, n, centre = _stack_geometry()
    m2 = np.column_stack([m[:, 1], m[:, 2], m[:, 0]])
    rd = np.stack([m[:, 0], m[:, 0], m2[:, 0], m2[:, 0]])
    pd = np.stack([m[:, 1], m[:, 1], m2[:, 1], m2[:, 1]])
    sd = np.stack([m[:, 2], m[:, 2], m2[:, 2], m2[:, 2]])
    pos = np.stack([centre, centre + 3 * m[:, 2], centre, centre + 2 * m2[:, 2]])
    with pytest.warns(UserWarning, match="orientations"):
        groups = stack_affine(rd, pd, sd, pos, dv, n)
    assert [g.indices.tolist() for g in groups] == [[0, 1], [2, 3]]
    np.testing.assert_allclose(groups[1].affine_lps[:3, 0], m2[:, 0] * dv[0], atol=1e-12)


def test_single_slice_uses_thickness():
    m, dv, n, centre = _stack_geometry()
    (g,) = stack_affine(m[:, 0], m[:, 1], m[:, 2], centre[None], dv, n, slice_thickness_mm=3.0)
    np.testing.assert_allclose(g.affine_lps[:3, 2], 3.0 * m[:, 2])
    np.testing.assert_allclose(g.affine_lps @ np.r_[n // 2, 0, 1.0], np.r_[centre, 1.0])
    with pytest.raises(InputError, match="slice_thickness_mm"):
        stack_affine(m[:, 0], m[:, 1], m[:, 2], centre[None], dv, n)


def test_duplicate_slice_positions_rejected():
    m, dv, n, centre = _stack_geometry()
    with pytest.raises(InputError, match="same position"):
        stack_affine(m[:, 0], m[:, 1], m[:, 2], np.stack([centre, centre]), dv, n)


def test_stack_in_plane_offset_change_splits_with_warning():
    m, dv, n, centre = _stack_geometry()
    pos = centre + np.outer([0.0, 4.0, 8.0, 12.0], m[:, 2])
    pos[2:] += 2.0 * m[:, 0]  # last two slices shifted along read
    with pytest.warns(UserWarning, match="in-plane offsets"):
        groups = stack_affine(m[:, 0], m[:, 1], m[:, 2], pos, dv, n)
    assert [g.indices.tolist() for g in groups] == [[0, 1], [2, 3]]
    for g in groups:
        i0 = g.indices[0]
        np.testing.assert_allclose(g.affine_lps @ np.r_[n // 2, 0, 1.0], np.r_[pos[i0], 1.0])
