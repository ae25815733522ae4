"""Siemens twix read directly (issue "Real inputs", part 1).

Truths: an FFT recon built here from twixtools' own arrays (the real gre.dat, skipped when
../shared/data is absent), the header's sPosition/sNormal for the affine, and a twix file this
test writes itself with twixtools from closed-form k-space of a known phantom (so a sign or axis
slip shows up).
"""

from __future__ import annotations

import struct
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
import torch
from conftest import SHARED_DATA

from mocorecon.cli.main import main
from mocorecon.errors import InputError
from mocorecon.io.detect import detect_format, read_raw
from mocorecon.pipeline.run import reconstruct
from mocorecon.pipeline.validate import nrmse

twixtools = pytest.importorskip("twixtools")
TWIX = SHARED_DATA / "twix"
pytestmark = pytest.mark.filterwarnings("ignore::UserWarning")


def _ifftc(x: np.ndarray, axes: tuple[int, ...]) -> np.ndarray:
    return np.fft.fftshift(np.fft.ifftn(np.fft.ifftshift(x, axes=axes), axes=axes), axes=axes)


@pytest.mark.skipif(not (TWIX / "gre.dat").exists(), reason="../shared/data/twix is absent")
def test_gre_matches_an_fft_recon_from_twixtools(tmp_path: Path) -> None:
    scan = twixtools.read_twix(str(TWIX / "gre.dat"), verbose=False)[-1]
    mdbs = [m for m in scan["mdb"] if m.is_image_scan()]
    C, ns = mdbs[0].data.shape
    lines = int(scan["hdr"]["MeasYaps"]["sKSpace"]["lPhaseEncodingLines"])
    ks = np.zeros((C, ns, lines), np.complex64)
    for m in mdbs:
        ks[:, :, m.cLin] = m.data
    img = _ifftc(np.conj(ks), axes=(1, 2))  # DESIGN: Siemens data conjugated, then the inverse FFT
    ro = ns // 2
    img = img[:, ns // 2 - ro // 2: ns // 2 - ro // 2 + ro, :]  # readout oversampling cropped
    rss = np.sqrt((np.abs(img) ** 2).sum(0))

    out = tmp_path / "gre.nii.gz"
    assert main(["recon", "--kspace", str(TWIX / "gre.dat"), "--out", str(out), "-q"]) == 0
    nii = nib.load(str(out))
    ours = np.abs(np.asarray(nii.dataobj))[:, :, 0]
    assert ours.shape == rss.shape
    assert nrmse(ours, rss) <= 0.1

    # the affine puts voxel N//2 at sPosition (LPS -> RAS) and its third column along sNormal
    sl = scan["hdr"]["MeasYaps"]["sSliceArray"]["asSlice"][0]
    pos = np.array([sl["sPosition"][k] for k in ("dSag", "dCor", "dTra")])
    normal = np.array([sl["sNormal"].get(k, 0.0) for k in ("dSag", "dCor", "dTra")])
    normal /= np.linalg.norm(normal)
    centre = nii.affine @ np.array([ours.shape[0] // 2, ours.shape[1] // 2, 0, 1.0])
    np.testing.assert_allclose(centre[:3], np.diag([-1, -1, 1]) @ pos, atol=1e-3)
    col3 = nii.affine[:3, 2] / np.linalg.norm(nii.affine[:3, 2])
    np.testing.assert_allclose(col3, np.diag([-1, -1, 1]) @ normal, atol=1e-5)
    assert np.linalg.norm(nii.affine[:3, 2]) == pytest.approx(sl["dThickness"])


@pytest.mark.skipif(not (TWIX / "epi.dat").exists(), reason="../shared/data/twix is absent")
def test_epi_is_refused_with_a_clear_error(capsys) -> None:
    assert detect_format(TWIX / "epi.dat") == "twix"
    with pytest.raises(InputError, match="EPI"):
        read_raw(TWIX / "epi.dat")
    assert main(["recon", "--kspace", str(TWIX / "epi.dat"), "--out", "x.nii.gz", "-q"]) == 1
    err = capsys.readouterr().err
    assert "EPI" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


@pytest.mark.skipif(not (TWIX / "gre.dat").exists(), reason="../shared/data/twix is absent")
@pytest.mark.parametrize(("size", "says"), [(400_000, "no MeasYaps"), (1_300_000, "have no samples")])
def test_a_truncated_twix_file_is_named_truncated(size: int, says: str, tmp_path: Path, capsys) -> None:
    """Cut inside the header or inside the data: one line saying the file is truncated (not a
    cut-off or a samples mismatch), nothing of twixtools' own printing on stdout."""
    cut = tmp_path / "cut.dat"
    cut.write_bytes((TWIX / "gre.dat").read_bytes()[:size])
    assert main(["recon", "--kspace", str(cut), "--out", str(tmp_path / "o.nii.gz"), "-q"]) == 1
    out, err = capsys.readouterr()
    assert out == "" and len(err.strip().splitlines()) == 1
    assert "cut.dat" in err and says in err and "truncated" in err and "Traceback" not in err


# ------------------------------------------------------------------------------ synthetic twix


def _buffer(name: str, text: str) -> bytes:
    body = text.encode("latin1")
    return name.encode() + b"\x00" + struct.pack("<I", len(body)) + body


def _hdr_str(yaps: dict[str, object], dicom: dict[str, object], uid: int) -> np.ndarray:
    asc = "### ASCCONV BEGIN ###\n" + "".join(f"{k}\t = \t{v}\n" for k, v in yaps.items()) + "### ASCCONV END ###"

    def xprot(items: dict[str, object]) -> str:
        out = []
        for k, v in items.items():
            kind = "String" if isinstance(v, str) else "Double" if isinstance(v, float) else "Long"
            val = f'"{v}"' if isinstance(v, str) else (f"<Precision> 6  {v}" if isinstance(v, float) else str(v))
            out.append(f'<Param{kind}."{k}">  {{ {val}  }}')
        return "\n".join(out)

    bufs = [_buffer("Config", xprot({"MeasUID": uid})), _buffer("Dicom", xprot(dicom)),
            _buffer("Meas", xprot({"alRegridMode": 1})), _buffer("MeasYaps", asc), _buffer("Phoenix", asc)]
    body = b"".join(bufs)
    total = 8 + len(body)
    total += (-total) % 32
    raw = struct.pack("<II", total, len(bufs)) + body
    raw += b"\x00" * (total - len(raw))
    return np.frombuffer(raw, dtype="<S1").copy()


def _write_twix(path: Path, ks_ours: np.ndarray, centre_col: int, geometry: dict[str, float], *, base: int,
                noise: np.ndarray | None = None) -> None:
    """A VE twix file of k-space (lines, C, ns) given in DESIGN's convention: stored conjugated,
    as Siemens data are (DESIGN section 5)."""
    from twixtools.mdb import Mdb_local

    L, C, ns = ks_ours.shape
    sag, cor, tra = geometry["normal"]
    yaps = {"sKSpace.lBaseResolution": base, "sKSpace.lPhaseEncodingLines": L, "sKSpace.ucDimension": 2,
            "sKSpace.lPartitions": 1, "sSliceArray.lSize": 1,
            "sSliceArray.asSlice[0].dThickness": geometry["thickness"],
            "sSliceArray.asSlice[0].dPhaseFOV": geometry["fov"], "sSliceArray.asSlice[0].dReadoutFOV": geometry["fov"],
            "sSliceArray.asSlice[0].sPosition.dSag": geometry["pos"][0],
            "sSliceArray.asSlice[0].sPosition.dCor": geometry["pos"][1],
            "sSliceArray.asSlice[0].sPosition.dTra": geometry["pos"][2],
            "sSliceArray.asSlice[0].sNormal.dSag": sag, "sSliceArray.asSlice[0].sNormal.dCor": cor,
            "sSliceArray.asSlice[0].sNormal.dTra": tra, "sSliceArray.asSlice[0].dInPlaneRot": geometry["rot"],
            "sRXSPEC.alDwellTime[0]": 5000, "tSequenceFileName": '"synthetic_gre"'}
    mdbs = []
    if noise is not None:
        m = Mdb_local(noise.T.astype(np.complex64))
        m.add_flag("NOISEADJSCAN")
        mdbs.append(m)
    for line in range(L):
        m = Mdb_local(np.conj(ks_ours[line]).astype(np.complex64))
        m.mdh.Counter.Lin = line
        m.mdh.CenterCol = centre_col
        m.mdh.CenterLin = L // 2
        m.mdh.TimeStamp = 1000 + 4 * line
        m.mdh.MeasUID = 7
        m.mdh.SliceData.SlicePos.Sag, m.mdh.SliceData.SlicePos.Cor, m.mdh.SliceData.SlicePos.Tra = geometry["pos"]
        m.add_flag("ONLINE")
        mdbs.append(m)
    scan = {"hdr_str": _hdr_str(yaps, {"tPatientPosition": "HFS", "flReadoutOSFactor": 2.0,
                                       "Manufacturer": "Siemens", "SoftwareVersions": "syngo MR E11"}, 7),
            "mdb": mdbs, "hdr": {"Config": {"MeasUID": 7}}}
    twixtools.write_twix([scan], str(path), version_is_ve=True)


def test_synthetic_twix_with_known_kspace(tmp_path: Path) -> None:
    """Closed-form k-space of a phantom, stored with the Siemens sign and an asymmetric echo,
    in an oblique slice: the recon is the phantom (no mirror, no transpose), the noise readout
    whitens it, and the affine follows the GSL rules (centre at sPosition, normal along
    sNormal)."""
    from mocorecon.sim import phantom as ph

    N, fov, C = 32, 200.0, 3
    dv = fov / N
    objs = ph.shepp_logan_2d((fov, fov))
    # an asymmetric object, so a mirror or a transpose shows
    objs.append(ph.Ellipse((45.0, -20.0), (12.0, 6.0), 0.3, 0.5))
    coils = ph.CoilBasis.birdcage_like(C, (fov, fov), 2, seed=3)
    ns, drop = 2 * N, 6  # readout oversampling 2, the first 6 samples not acquired
    ro = 2 * np.pi * (np.arange(drop, ns) - ns // 2) / (2 * fov)
    pe = 2 * np.pi * (np.arange(N) - N // 2) / fov
    k = np.stack(np.broadcast_arrays(ro[None, :], pe[:, None]), -1)  # (lines, samples, 2)
    ks = (ph.kspace_with_coils(torch.from_numpy(k), objs, coils) / dv**2).permute(1, 0, 2).numpy()  # (L, C, S)
    rng = np.random.default_rng(1)
    noise = (rng.standard_normal((512, C)) + 1j * rng.standard_normal((512, C))) * 1e-3
    geom = {"normal": (0.1, 0.3, 0.95), "pos": (12.0, -30.0, 25.0), "rot": 0.2, "thickness": 5.0, "fov": fov}
    path = tmp_path / "meas_synthetic.dat"
    _write_twix(path, ks.astype(np.complex64), ns // 2 - drop, geom, base=N, noise=noise)

    raw = read_raw(path)
    assert raw.vendor == "SIEMENS" and raw.kspace_sign == "conjugate" and raw.noise is not None
    assert raw.center_sample[0] == ns // 2 - drop and raw.n_samples == ns - drop
    np.testing.assert_allclose(raw.kspace, ks, rtol=1e-5, atol=1e-6 * np.abs(ks).max())  # conjugated back

    out = tmp_path / "syn.nii.gz"
    res = reconstruct({"kspace": str(path), "output": str(out)}, write=True)
    assert res.stats["prewhitened"]
    img = np.abs(np.asarray(nib.load(str(out)).dataobj))[:, :, 0]
    from mocorecon.sim.simulate import bandlimited_truth

    rss = np.sqrt((np.abs(coils.evaluate((N, N), (dv, dv)).numpy()) ** 2).sum(0))  # maps with sum |C|^2 = 1
    truth = bandlimited_truth(objs, (N, N), (dv, dv)) * rss
    assert nrmse(img, truth) < 0.15
    assert nrmse(img, truth) < 0.5 * min(nrmse(img[::-1], truth), nrmse(img.T, truth), nrmse(img[:, ::-1], truth))

    aff = nib.load(str(out)).affine
    n = np.array(geom["normal"]) / np.linalg.norm(geom["normal"])
    np.testing.assert_allclose((aff @ [N // 2, N // 2, 0, 1])[:3], np.diag([-1, -1, 1]) @ np.array(geom["pos"]),
                               atol=1e-3)
    np.testing.assert_allclose(aff[:3, 2] / np.linalg.norm(aff[:3, 2]), np.diag([-1, -1, 1]) @ n, atol=1e-5)


def test_info_on_twix(tmp_path: Path, capsys) -> None:
    if not (TWIX / "gre.dat").exists():
        pytest.skip("../shared/data/twix is absent")
    from mocorecon.io.twix import summarize_twix

    text = summarize_twix(TWIX / "gre.dat")
    assert "Siemens twix" in text and "160 readouts" in text and "HFS" in text
