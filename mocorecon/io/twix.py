"""Read Siemens twix raw data (``.dat``, VB and VD/VE) through ``twixtools`` (DESIGN section 5).

The file is mapped to the same :class:`~mocorecon.io.rawdata.RawData` the ISMRMRD reader
produces, so everything downstream is shared:

- imaging scans (``is_image_scan``), in file order, with their counters ``cLin`` (e1),
  ``cPar`` (e2), ``cSlc`` (slice), ``cAve``, ``cEco`` (contrast), ``cRep``, ``cSet``,
  ``cPhs``, ``cSeg``; ``PATREFANDIMASCAN`` lines stay imaging lines (and feed the maps);
- ``PATREFSCAN`` lines: calibration only (ACS, for the coil maps);
- ``NOISEADJSCAN`` lines, from any measurement of a multi-RAID file: noise for prewhitening,
  with the noise measurement's dwell time (``sRXSPEC.alDwellTime``) for the bandwidth
  correction;
- readout: ``SamplesInScan`` with the oversampling (``flReadoutOSFactor``, or the ratio of the
  samples to ``lBaseResolution``), the k-space centre sample ``CenterCol``
  (``ushKSpaceCentreColumn``: asymmetric echoes), ``CutOff`` pre/post samples removed;
- centre line and partition from ``CenterLin`` / ``CenterPar``; partial Fourier lines are
  simply absent (unsampled);
- time: ``ulTimeStamp`` in 2.5 ms ticks, unwrapped at midnight;
- geometry from ``sSliceArray`` (``sNormal``, ``sPosition``, ``dInPlaneRot``) by the Siemens
  GSL rules (:mod:`mocorecon.geometry.siemens`), each readout's slice matched to the protocol
  slice nearest its ``SliceData`` position;
- the patient position (``tPatientPosition``) for the XPACE default, vendor ``SIEMENS`` (so
  ``kspace_sign: auto`` conjugates, DESIGN section 5), ``lMeasUID`` in the messages.

Multi-RAID files reconstruct their last measurement. Refused, each with a one-line error that
names the feature: EPI (phase-correction scans, reflected lines or an EPI factor > 1) and ramp
sampling (``alRegridMode`` other than none), which need their own processing steps.
"""

from __future__ import annotations

import contextlib
import io
import os
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from ..geometry.siemens import siemens_prs_directions
from .ismrmrd.flags import _bit
from .ismrmrd.reader import _times
from .rawdata import RawData

__all__ = ["read_twix", "summarize_twix"]

_VENDOR = "SIEMENS"
#: ``alRegridMode`` value meaning "no regridding".
_REGRID_NONE = 1


def _load(src: str) -> list[dict[str, Any]]:
    try:
        import twixtools
    except ImportError:  # pragma: no cover - installed by scripts/install.sh
        raise InputError(f"{src}: a Siemens twix file; reading it needs the twixtools package "
                         "(pip install twixtools), or convert it with siemens_to_ismrmrd") from None
    printed = io.StringIO()
    try:
        with contextlib.redirect_stdout(printed):  # twixtools prints its warnings
            meas = twixtools.read_twix(src, verbose=False, parse_pmu=False, parse_geometry=False)
    except Exception as exc:  # twixtools raises many kinds on broken files
        raise InputError(f"{src}: not a readable Siemens twix file ({type(exc).__name__}: {exc})") from None
    meas = [m for m in meas if isinstance(m, dict) and m.get("mdb") is not None]
    if not meas:
        raise InputError(f"{src}: the twix file holds no measurement")
    said = " ".join(printed.getvalue().split())
    if not meas[-1].get("hdr", {}).get("MeasYaps"):
        raise InputError(f"{src}: the twix header has no MeasYaps (the file is truncated or its header unreadable"
                         + (f"; twixtools: {said[:120]}" if said else "") + ")")
    return meas


def _get(d: Any, *path: Any, default: Any = None) -> Any:
    for key in path:
        try:
            d = d[key]
        except (KeyError, IndexError, TypeError):
            return default
    return d


def _flags(mdb: Any) -> set[str]:
    return set(mdb.get_active_flags())


def _check_supported(src: str, hdr: dict[str, Any], mdbs: list[Any]) -> None:
    yaps = hdr.get("MeasYaps", {})
    epi_factor = _get(yaps, "sFastImaging", "lEPIFactor", default=1) or 1
    phascor = any({"PHASCOR", "REFLECT"} & _flags(m) for m in mdbs)
    if phascor or int(epi_factor) > 1:
        raise InputError(f"{src}: EPI (phase-correction scans, reflected lines, EPI factor {int(epi_factor)}) is not "
                         "supported: it needs its own phase-correction step; reconstruct it with the vendor or "
                         "Gadgetron and use mocorecon on Cartesian or non-EPI data")
    regrid = _get(hdr, "Meas", "alRegridMode", default=None)
    modes = regrid if isinstance(regrid, list) else ([regrid] if regrid is not None else [])
    if any(isinstance(v, int | float) and int(v) > _REGRID_NONE for v in modes):
        raise InputError(f"{src}: ramp sampling (alRegridMode {modes}) is not supported: it needs regridding of "
                         "the readout first")


def _slice_geometry(src: str, yaps: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                                              np.ndarray]:
    """Protocol slices -> (read, phase, slice, position (S, 3) LPS mm, thickness (S,) mm)."""
    slices = _get(yaps, "sSliceArray", "asSlice", default=None)
    if not slices:
        raise InputError(f"{src}: MeasYaps has no sSliceArray.asSlice (no geometry)")
    normals, positions, rots, thick = [], [], [], []
    for i, s in enumerate(slices):
        if not isinstance(s, dict):
            continue
        n = [float(_get(s, "sNormal", k, default=0.0)) for k in ("dSag", "dCor", "dTra")]
        if not any(n):
            raise InputError(f"{src}: sSliceArray.asSlice[{i}].sNormal is missing or zero")
        normals.append(n)
        positions.append([float(_get(s, "sPosition", k, default=0.0)) for k in ("dSag", "dCor", "dTra")])
        rots.append(float(s.get("dInPlaneRot", 0.0)))
        thick.append(float(s.get("dThickness", 0.0)))
    read, phase, slc = siemens_prs_directions(np.array(normals), np.array(rots))
    return read, phase, slc, np.array(positions), np.array(thick)


def _fov(src: str, yaps: dict[str, Any]) -> tuple[float, float]:
    s0 = _get(yaps, "sSliceArray", "asSlice", 0, default={})
    ro, pe = float(s0.get("dReadoutFOV", 0.0)), float(s0.get("dPhaseFOV", 0.0))
    if ro <= 0 or pe <= 0:
        raise InputError(f"{src}: sSliceArray.asSlice[0].dReadoutFOV/dPhaseFOV missing")
    return ro, pe


def read_twix(path: str | os.PathLike[str], *, tick_s: float = 2.5e-3, kspace_sign: str = "auto") -> RawData:
    """Read a Siemens twix file into :class:`~mocorecon.io.rawdata.RawData`.

    Parameters
    ----------
    path : str or os.PathLike
        The ``.dat`` file (opened read-only).
    tick_s : float
        Length of one ``ulTimeStamp`` tick, s (2.5 ms).
    kspace_sign : {"auto", "ismrmrd", "conjugate"}
        ``auto`` conjugates (the vendor is Siemens).

    Returns
    -------
    RawData
    """
    src = os.fspath(path)
    if kspace_sign not in ("auto", "ismrmrd", "conjugate"):
        raise InputError(f"kspace_sign {kspace_sign!r}: choose auto, ismrmrd or conjugate")
    meas = _load(src)
    scan = meas[-1]
    hdr = scan.get("hdr", {})
    yaps = hdr.get("MeasYaps", {})
    mdbs = [m for m in scan["mdb"] if not ({"ACQEND", "SYNCDATA"} & _flags(m))]
    uid = int(_get(hdr, "Config", "MeasUID", default=0) or 0)
    where = f"{src} (MeasUID {uid})" if uid else src
    _check_supported(where, hdr, mdbs)
    notes: list[str] = []
    if len(meas) > 1:
        notes.append(f"{src}: multi-RAID file with {len(meas)} measurements; reconstructing the last "
                     f"(MeasUID {uid})")

    noise_m = [m for s in meas for m in s["mdb"] if "NOISEADJSCAN" in _flags(m)]
    img = [m for m in mdbs if m.is_image_scan() and "NOISEADJSCAN" not in _flags(m)]
    cal = [m for m in mdbs if "PATREFSCAN" in _flags(m) and "PATREFANDIMASCAN" not in _flags(m)]
    if not img:
        kinds = Counter(f for m in mdbs for f in _flags(m))
        raise InputError(f"{where}: no imaging scans (flags seen: {', '.join(sorted(kinds)) or 'none'})")

    def counters(ms: list[Any]) -> dict[str, np.ndarray]:
        return {k: np.array([getattr(m, a) for m in ms], dtype=np.int64)
                for k, a in (("e1", "cLin"), ("e2", "cPar"), ("slice", "cSlc"), ("average", "cAve"),
                             ("contrast", "cEco"), ("repetition", "cRep"), ("set", "cSet"), ("phase", "cPhs"),
                             ("segment", "cSeg"))}

    ns = {int(m.mdh.SamplesInScan) for m in img}
    nc = {int(m.mdh.UsedChannels) for m in img}
    if 0 in ns or 0 in nc:
        n_empty = sum(1 for m in img if int(m.mdh.SamplesInScan) == 0 or int(m.mdh.UsedChannels) == 0)
        raise InputError(f"{where}: {n_empty} of {len(img)} imaging scans have no samples or channels (the file is "
                         "truncated or corrupt)")
    pre = {int(m.mdh.CutOff.Pre) for m in img}
    post = {int(m.mdh.CutOff.Post) for m in img}
    if len(ns) > 1 or len(nc) > 1 or len(pre) > 1 or len(post) > 1:
        raise InputError(f"{where}: imaging scans differ in samples {sorted(ns)}, channels {sorted(nc)} or cut-off "
                         "(every readout must agree)")
    n_raw, n_coils, cut_pre, cut_post = ns.pop(), nc.pop(), pre.pop(), post.pop()
    keep = slice(cut_pre, n_raw - cut_post)
    n_samples = n_raw - cut_pre - cut_post
    if n_samples <= 0:
        raise InputError(f"{where}: the cut-off pre/post samples ({cut_pre}, {cut_post}) leave no samples")

    def stack(ms: list[Any]) -> np.ndarray:
        out = np.empty((len(ms), n_coils, n_samples), dtype=np.complex64)
        for i, m in enumerate(ms):
            d = np.asarray(m.data)
            if d.shape != (n_coils, n_raw):
                raise InputError(f"{where}: scan {i} has data of shape {d.shape}, expected ({n_coils}, {n_raw})")
            out[i] = d[:, keep]
        return out

    kspace = stack(img)
    if not np.isfinite(kspace).all():
        raise InputError(f"{where}: non-finite k-space samples")
    ci = counters(img)
    center = np.array([int(m.mdh.CenterCol) - cut_pre for m in img], dtype=np.int64)
    if np.any((center < 0) | (center >= n_samples)):
        raise InputError(f"{where}: CenterCol outside the {n_samples} kept samples")
    center_e1 = int(img[0].mdh.CenterLin)
    center_e2 = int(img[0].mdh.CenterPar)
    stamps = np.array([int(m.mdh.TimeStamp) for m in img], dtype=np.uint64)
    time_s = _times(src, stamps, tick_s, notes)

    # --- encoding: matrices and FOVs (mm)
    base = int(_get(yaps, "sKSpace", "lBaseResolution", default=0) or 0)
    os_factor = float(_get(hdr, "Dicom", "flReadoutOSFactor", default=0.0) or 0.0)
    if os_factor <= 0:
        os_factor = n_raw / base if base else 1.0
    lines = int(_get(yaps, "sKSpace", "lPhaseEncodingLines", default=0) or (ci["e1"].max() + 1))
    dim3 = int(_get(yaps, "sKSpace", "ucDimension", default=2) or 2) == 4
    parts = int(_get(yaps, "sKSpace", "lPartitions", default=1) or 1) if dim3 else 1
    phase_os = 1.0 + float(_get(yaps, "sKSpace", "dPhaseOversamplingForDialog", default=0.0) or 0.0)
    slice_os = 1.0 + float(_get(yaps, "sKSpace", "dSliceOversamplingForDialog", default=0.0) or 0.0)
    ro_fov, pe_fov = _fov(where, yaps)
    read, phase, slc, pos, thick = _slice_geometry(where, yaps)
    recon_x = base or int(round(n_samples / os_factor))
    enc_y = max(lines, int(ci["e1"].max()) + 1)
    recon_y = int(round(lines / phase_os)) if phase_os > 1 else lines
    enc_z = max(parts, int(ci["e2"].max()) + 1) if dim3 else 1
    recon_z = int(round(parts / slice_os)) if dim3 and slice_os > 1 else enc_z
    # the k-space spacing along read is that of the full (oversampled) readout, also when the
    # echo is asymmetric and fewer samples were acquired (CenterCol then marks the centre)
    enc_x = max(n_samples, int(round(recon_x * os_factor)))
    encoded_matrix = np.array([enc_x, enc_y, enc_z])
    recon_matrix = np.array([recon_x, recon_y, recon_z])
    slab = float(thick[0]) if thick.size else 0.0
    encoded_fov = np.array([ro_fov * enc_x / recon_x, pe_fov * enc_y / recon_y, slab * (slice_os if dim3 else 1)])
    recon_fov = np.array([ro_fov, pe_fov, slab])

    # --- per-readout geometry: the protocol slice nearest each readout's SliceData position
    mdh_pos = np.array([[m.mdh.SliceData.SlicePos.Sag, m.mdh.SliceData.SlicePos.Cor, m.mdh.SliceData.SlicePos.Tra]
                        for m in img], dtype=np.float64)
    nearest = np.argmin(np.linalg.norm(mdh_pos[:, None, :] - pos[None, :, :], axis=-1), axis=1)
    off = np.linalg.norm(mdh_pos - pos[nearest], axis=1)
    if np.any(off > 1.0):
        notes.append(f"{where}: readout slice positions differ from the protocol's by up to {off.max():.2f} mm; "
                     "using the protocol geometry of the nearest slice")

    # --- calibration and noise
    calib = stack(cal) if cal else None
    cc = counters(cal) if cal else None
    noise = None
    noise_dwell = 0.0
    if noise_m:
        parts_n = []
        for m in noise_m:
            d = np.asarray(m.data)
            if d.ndim == 2 and d.shape[0] == n_coils:
                parts_n.append(d.T)
        if parts_n:
            noise = np.concatenate(parts_n).astype(np.complex64)
        for s in meas:
            if any("NOISEADJSCAN" in _flags(m) for m in s["mdb"]):
                noise_dwell = float(_get(s, "hdr", "MeasYaps", "sRXSPEC", "alDwellTime", 0, default=0.0) or 0.0) / 1e3
                break
    dwell = float(_get(yaps, "sRXSPEC", "alDwellTime", 0, default=0.0) or 0.0) / 1e3  # ns -> us
    if noise is not None and noise_dwell <= 0:
        noise_dwell = dwell

    sign = kspace_sign if kspace_sign != "auto" else "conjugate"
    for arr in (kspace, calib, noise):
        if arr is not None and sign == "conjugate":
            np.conjugate(arr, out=arr)

    flags = np.zeros(len(img), dtype=np.uint64)
    both = np.array(["PATREFANDIMASCAN" in _flags(m) for m in img])
    flags[both] = _bit("ACQ_IS_PARALLEL_CALIBRATION_AND_IMAGING")
    patient_position = str(_get(hdr, "Dicom", "tPatientPosition", default="") or
                           _get(hdr, "Config", "PatientPosition", default="") or "").upper()
    raw = RawData(
        kspace=kspace, e1=ci["e1"], e2=ci["e2"], slice=nearest.astype(np.int64) if len(pos) > 1 else ci["slice"],
        time_s=time_s, center_sample=center, read_dir=read[nearest], phase_dir=phase[nearest],
        slice_dir=slc[nearest], position=pos[nearest], encoded_matrix=encoded_matrix, encoded_fov_mm=encoded_fov,
        recon_matrix=recon_matrix, recon_fov_mm=recon_fov, center_e1=center_e1, center_e2=center_e2,
        average=ci["average"], repetition=ci["repetition"], contrast=ci["contrast"], segment=ci["segment"],
        phase=ci["phase"], set=ci["set"], flags=flags, calib_kspace=calib,
        calib_e1=cc["e1"] if cc else None, calib_e2=cc["e2"] if cc else None, calib_slice=cc["slice"] if cc else None,
        calib_time_s=_times(src, np.array([int(m.mdh.TimeStamp) for m in cal], dtype=np.uint64), tick_s, [])
        if cal else None,
        noise=noise, e1_limits=(0, enc_y - 1), e2_limits=(0, enc_z - 1), slice_limits=(0, max(len(pos) - 1, 0)),
        vendor=_VENDOR, patient_position=patient_position, trajectory="cartesian", kspace_sign=sign, source=src,
        tick_s=tick_s, header_xml="", counts_by_flag={"total": len(scan["mdb"]), "imaging": len(img),
                                                      "calibration": len(cal), "noise": len(noise_m)},
        warnings=notes, has_timestamps=bool(np.any(stamps != 0)), sample_time_us=dwell,
        noise_sample_time_us=noise_dwell,
    )
    import warnings as _w

    for msg in notes:
        _w.warn(msg, UserWarning, stacklevel=2)
    return raw


def summarize_twix(path: str | os.PathLike[str]) -> str:
    """A few lines about a twix file (``mocorecon info``)."""
    src = os.fspath(path)
    meas = _load(src)
    lines = [f"{src}: Siemens twix, {len(meas)} measurement(s)"]
    for i, s in enumerate(meas):
        hdr = s.get("hdr", {})
        flags = Counter(f for m in s["mdb"] for f in m.get_active_flags())
        seq = _get(hdr, "MeasYaps", "tSequenceFileName", default="?")
        uid = _get(hdr, "Config", "MeasUID", default="?")
        lines.append(f"  measurement {i}: MeasUID {uid}, sequence {seq}, {len(s['mdb'])} scans "
                     f"({', '.join(f'{k} {v}' for k, v in flags.most_common(6))})")
    try:
        raw = read_twix(src)
    except InputError as exc:
        lines.append(f"  not reconstructable: {exc}")
        return "\n".join(lines)
    lines.append(f"  imaging: {raw.n_readouts} readouts x {raw.n_coils} coils x {raw.n_samples} samples, encoded "
                 f"{raw.encoded_matrix.tolist()}, recon {raw.recon_matrix.tolist()}, FOV "
                 f"{np.round(raw.recon_fov_mm, 2).tolist()} mm, patient position {raw.patient_position or '?'}")
    lines.append(f"  time span {raw.time_span_s:.3f} s, noise samples {0 if raw.noise is None else raw.noise.shape[0]},"
                 f" calibration readouts {0 if raw.calib_kspace is None else raw.calib_kspace.shape[0]}")
    return "\n".join(lines)


def _is_twix(path: str | os.PathLike[str]) -> bool:
    from .detect import detect_format

    return detect_format(Path(path)) == "twix"
