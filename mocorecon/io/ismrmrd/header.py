"""The ISMRMRD XML header: one model (ElementTree) for reading and writing."""

from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ...errors import InputError
from ..rawdata import RawData
from .flags import _DEFAULT_H1_HZ, _ISMRMRD_NS, _one_line

# ============================================================================ header


@dataclass
class _Header:
    """Encoding information of ``encoding[0]`` of the XML header."""

    encoded_matrix: np.ndarray
    encoded_fov_mm: np.ndarray
    recon_matrix: np.ndarray
    recon_fov_mm: np.ndarray
    limits: dict[str, tuple[int | None, int | None, int | None]]
    trajectory: str
    vendor: str
    patient_position: str
    receiver_channels: int | None
    n_encodings: int
    notes: list[str] = field(default_factory=list)


def _local(tag: str) -> str:
    return tag.rsplit("}", 1)[-1]


def _child(elem: ET.Element | None, name: str) -> ET.Element | None:
    if elem is None:
        return None
    for c in elem:
        if _local(c.tag) == name:
            return c
    return None


def _find(elem: ET.Element | None, path: str) -> ET.Element | None:
    for name in path.split("."):
        elem = _child(elem, name)
    return elem


def _text(elem: ET.Element | None, path: str) -> str | None:
    node = _find(elem, path)
    if node is None or node.text is None:
        return None
    text = node.text.strip()
    return text or None


def _number(src: str, elem: ET.Element, path: str, label: str, kind: type) -> Any:
    """Parse the number at ``path`` below ``elem``; InputError naming ``label`` if absent/bad."""
    text = _text(elem, path)
    if text is None:
        raise InputError(f"{src}: header: {label} missing")
    try:
        value = float(text)
    except ValueError:
        raise InputError(f"{src}: header: {label} {text!r} is not a number") from None
    if not math.isfinite(value):
        raise InputError(f"{src}: header: {label} {text!r} is not finite")
    if kind is int:
        if value != round(value):
            raise InputError(f"{src}: header: {label} {text!r} is not an integer")
        return int(round(value))
    return value


def _space(src: str, enc: ET.Element, name: str) -> tuple[np.ndarray, np.ndarray]:
    space = _child(enc, name)
    if space is None:
        raise InputError(f"{src}: header: encoding[0].{name} missing")
    matrix = []
    fov = []
    for ax in "xyz":
        m = _number(src, space, f"matrixSize.{ax}", f"encoding[0].{name}.matrixSize.{ax}", int)
        if m < 1:
            raise InputError(f"{src}: header: encoding[0].{name}.matrixSize.{ax} {m} < 1")
        matrix.append(m)
        f = _number(
            src, space, f"fieldOfView_mm.{ax}", f"encoding[0].{name}.fieldOfView_mm.{ax}", float
        )
        if f <= 0:
            raise InputError(f"{src}: header: encoding[0].{name}.fieldOfView_mm.{ax} {f} <= 0")
        fov.append(f)
    return np.array(matrix, dtype=np.int64), np.array(fov, dtype=np.float64)


def _parse_header(src: str, xml_text: str) -> _Header:
    """Parse the parts of the ISMRMRD XML header that mocorecon uses (namespace-agnostic)."""
    try:
        root = ET.fromstring(xml_text)
    except ET.ParseError as exc:
        raise InputError(f"{src}: header: not valid XML ({_one_line(exc)})") from None
    encodings = [c for c in root if _local(c.tag) == "encoding"]
    if not encodings:
        raise InputError(f"{src}: header: encoding missing")
    enc = encodings[0]
    enc_matrix, enc_fov = _space(src, enc, "encodedSpace")
    rec_matrix, rec_fov = _space(src, enc, "reconSpace")
    for i, ax in enumerate("xyz"):  # the image cannot extend beyond what the encoding resolves
        if rec_fov[i] > enc_fov[i] * (1 + 1e-3):
            raise InputError(
                f"{src}: header: encoding[0].reconSpace.fieldOfView_mm.{ax} {rec_fov[i]:g} is larger than "
                f"encodedSpace.fieldOfView_mm.{ax} {enc_fov[i]:g} (the reconstructed FOV must lie within the "
                "encoded one)"
            )

    limits: dict[str, tuple[int | None, int | None, int | None]] = {}
    lim_root = _child(enc, "encodingLimits")
    for name in ("kspace_encoding_step_0", "kspace_encoding_step_1", "kspace_encoding_step_2",
                 "slice", "average", "contrast", "phase", "repetition", "set", "segment"):
        node = _child(lim_root, name)
        if node is None:
            continue
        vals: list[int | None] = []
        for part in ("minimum", "maximum", "center"):
            text = _text(node, part)
            if text is None:
                vals.append(None)
                continue
            try:
                vals.append(int(text))
            except ValueError:
                raise InputError(
                    f"{src}: header: encoding[0].encodingLimits.{name}.{part} {text!r} "
                    "is not an integer"
                ) from None
        lo, hi, centre = vals
        field_ = f"encoding[0].encodingLimits.{name}"
        if lo is not None and hi is not None and hi < lo:
            raise InputError(f"{src}: header: {field_}.maximum {hi} is below its minimum {lo}")
        if centre is not None and name.startswith("kspace_encoding_step") and (
                (lo is not None and centre < lo) or (hi is not None and centre > hi)):
            raise InputError(
                f"{src}: header: {field_}.center {centre} is outside [minimum {lo}, maximum {hi}] "
                "(the k-space centre must be one of the encoded lines)"
            )
        limits[name] = (lo, hi, centre)

    notes: list[str] = []
    trajectory = _text(enc, "trajectory")
    if trajectory is None:
        notes.append(f"{src}: header: encoding[0].trajectory missing; assuming cartesian")
        trajectory = "cartesian"
    channels_text = _text(root, "acquisitionSystemInformation.receiverChannels")
    try:
        channels = int(channels_text) if channels_text is not None else None
    except ValueError:
        channels = None
    return _Header(
        encoded_matrix=enc_matrix,
        encoded_fov_mm=enc_fov,
        recon_matrix=rec_matrix,
        recon_fov_mm=rec_fov,
        limits=limits,
        trajectory=trajectory.lower(),
        vendor=_text(root, "acquisitionSystemInformation.systemVendor") or "",
        patient_position=_text(root, "measurementInformation.patientPosition") or "",
        receiver_channels=channels,
        n_encodings=len(encodings),
        notes=notes,
    )



#: Element order of the ISMRMRD schema (``ismrmrd.xsd``) for the parents the writer edits:
#: a missing child is inserted after its last present predecessor, so the header stays valid.
_SCHEMA_ORDER: dict[str, tuple[str, ...]] = {
    "ismrmrdHeader": ("version", "subjectInformation", "studyInformation", "measurementInformation",
                      "acquisitionSystemInformation", "experimentalConditions", "encoding", "sequenceParameters",
                      "userParameters", "waveformInformation"),
    "measurementInformation": ("measurementID", "seriesDate", "seriesTime", "patientPosition",
                               "relativeTablePosition", "initialSeriesNumber", "protocolName", "sequenceName",
                               "seriesDescription", "measurementDependency", "seriesInstanceUIDRoot",
                               "frameOfReferenceUID", "referencedImageSequence"),
    "acquisitionSystemInformation": ("systemVendor", "systemModel", "systemFieldStrength_T",
                                     "relativeReceiverNoiseBandwidth", "receiverChannels", "coilLabel",
                                     "institutionName", "stationName", "deviceID", "deviceSerialNumber"),
    "experimentalConditions": ("H1resonanceFrequency_Hz",),
    "encoding": ("encodedSpace", "reconSpace", "encodingLimits", "trajectory", "trajectoryDescription",
                 "parallelImaging", "echoTrainLength"),
    "encodedSpace": ("matrixSize", "fieldOfView_mm"),
    "reconSpace": ("matrixSize", "fieldOfView_mm"),
    "matrixSize": ("x", "y", "z"),
    "fieldOfView_mm": ("x", "y", "z"),
    "encodingLimits": ("kspace_encoding_step_0", "kspace_encoding_step_1", "kspace_encoding_step_2", "average",
                       "slice", "contrast", "phase", "repetition", "set", "segment"),
    "limit": ("minimum", "maximum", "center"),
}
#: ISMRMRD's patient positions.
PATIENT_POSITIONS = ("HFP", "HFS", "HFDR", "HFDL", "FFP", "FFS", "FFDR", "FFDL")
#: ISMRMRD's trajectory names (anything else is written as ``other``).
TRAJECTORIES = ("cartesian", "epi", "radial", "goldenangle", "spiral", "other")


def _ensure(parent: ET.Element, name: str, order_key: str | None = None) -> ET.Element:
    """The child ``name`` of ``parent``, created at its schema position when missing."""
    found = _child(parent, name)
    if found is not None:
        return found
    ns = parent.tag[: parent.tag.index("}") + 1] if parent.tag.startswith("{") else ""
    node = ET.Element(ns + name)
    order = _SCHEMA_ORDER.get(order_key or _local(parent.tag), ())
    pos = len(parent)
    if name in order:
        before = set(order[: order.index(name)])
        pos = 0
        for i, c in enumerate(parent):
            if _local(c.tag) in before:
                pos = i + 1
    parent.insert(pos, node)
    return node


def _set(parent: ET.Element, path: str, value: Any) -> None:
    """Set the text of ``parent/a/b/...`` (created as needed, in schema order)."""
    node = parent
    for name in path.split("/"):
        node = _ensure(node, name)
    node.text = str(value)


def _remove(parent: ET.Element, name: str) -> None:
    node = _child(parent, name)
    if node is not None:
        parent.remove(node)


def _header_xml(raw: RawData) -> str:
    """XML header for ``raw``: its stored header (when it parses) with the encoding, vendor,
    channel count and patient position set from ``raw``. The same ElementTree model the
    reader parses; unknown parts of the stored header are kept as they are."""
    root = None
    if raw.header_xml:
        try:
            root = ET.fromstring(raw.header_xml)
        except ET.ParseError:
            root = None
        if root is not None and _local(root.tag) != "ismrmrdHeader":
            root = None
    if root is None:
        root = ET.Element(f"{{{_ISMRMRD_NS}}}ismrmrdHeader")
        _set(root, "version", 2)
    ns = root.tag[1: root.tag.index("}")] if root.tag.startswith("{") else ""
    ET.register_namespace("", ns)
    exp = _ensure(root, "experimentalConditions")
    if _child(exp, "H1resonanceFrequency_Hz") is None:
        _set(exp, "H1resonanceFrequency_Hz", _DEFAULT_H1_HZ)
    enc = _ensure(root, "encoding")
    for space, matrix, fov in (("encodedSpace", raw.encoded_matrix, raw.encoded_fov_mm),
                               ("reconSpace", raw.recon_matrix, raw.recon_fov_mm)):
        for ax, m, f in zip("xyz", matrix, fov):
            _set(enc, f"{space}/matrixSize/{ax}", int(m))
            _set(enc, f"{space}/fieldOfView_mm/{ax}", repr(float(f)))

    def span(a: np.ndarray) -> tuple[int, int]:
        return (int(a.min()), int(a.max())) if a.size else (0, 0)

    centre_sample = int(np.median(raw.center_sample)) if raw.n_readouts else 0
    limits = {
        "kspace_encoding_step_0": (0, raw.n_samples - 1, centre_sample),
        "kspace_encoding_step_1": (*raw.e1_limits, raw.center_e1),
        "kspace_encoding_step_2": (*raw.e2_limits, raw.center_e2),
        "slice": (*raw.slice_limits, 0),
        "average": (*span(raw.average), 0),
        "contrast": (*span(raw.contrast), 0),
        "phase": (*span(raw.phase), 0),
        "repetition": (*span(raw.repetition), 0),
        "set": (*span(raw.set), 0),
        "segment": (*span(raw.segment), 0),
    }
    el = _ensure(enc, "encodingLimits")
    for name, (lo, hi, c) in limits.items():
        lim = _ensure(el, name)
        for tag, v in (("minimum", lo), ("maximum", hi), ("center", c)):
            node = _ensure(lim, tag, "limit")
            node.text = str(int(v))
    traj = raw.trajectory.lower() if raw.trajectory.lower() in TRAJECTORIES else "other"
    _set(enc, "trajectory", traj)
    asi = _ensure(root, "acquisitionSystemInformation")
    if raw.vendor:
        _set(asi, "systemVendor", raw.vendor)
    else:
        _remove(asi, "systemVendor")
    _set(asi, "receiverChannels", raw.n_coils)
    if raw.patient_position:
        if raw.patient_position not in PATIENT_POSITIONS:
            raise ValueError(f"RawData.patient_position: {raw.patient_position!r} is not an ISMRMRD patient "
                             f"position ({', '.join(PATIENT_POSITIONS)})")
        _set(_ensure(root, "measurementInformation"), "patientPosition", raw.patient_position)
    return '<?xml version="1.0"?>\n' + ET.tostring(root, encoding="unicode")


# ============================================================================ sequence (BIDS)
_DATE = re.compile(r"^(\d{4})-?(\d{2})-?(\d{2})")
_TIME = re.compile(r"^(\d{2}):?(\d{2}):?(\d{2})(\.\d+)?")


def _numbers(root: ET.Element, parent: str, name: str) -> list[float]:
    """Every finite number stored as ``parent/name`` (ISMRMRD repeats TR, TE, ... per contrast)."""
    node = _find(root, parent)
    out: list[float] = []
    for c in node if node is not None else ():
        if _local(c.tag) != name or c.text is None:
            continue
        try:
            v = float(c.text.strip())
        except ValueError:
            continue
        if math.isfinite(v):
            out.append(v)
    return out


def _one_or_list(values: list[float]) -> float | list[float] | None:
    if not values:
        return None
    return values[0] if all(v == values[0] for v in values) else values


def _datetime(date: str | None, time_: str | None) -> str | None:
    if date is None:
        return None
    d = _DATE.match(date)
    if d is None:
        return None
    text = f"{d[1]}-{d[2]}-{d[3]}"
    t = _TIME.match(time_) if time_ is not None else None
    return text + (f"T{t[1]}:{t[2]}:{t[3]}{t[4] or ''}" if t is not None else "T00:00:00")


def sequence_info(xml_text: str) -> dict[str, Any]:
    """Acquisition parameters of an ISMRMRD XML header under their BIDS names and units.

    Only fields present in the header are returned (an empty dict for a header that does
    not parse):

    - ``Manufacturer``, ``ManufacturersModelName``: ``acquisitionSystemInformation.systemVendor``,
      ``.systemModel``;
    - ``MagneticFieldStrength`` (T): ``acquisitionSystemInformation.systemFieldStrength_T``;
    - ``RepetitionTime``, ``EchoTime``, ``InversionTime`` (s, from ms):
      ``sequenceParameters.TR``, ``.TE``, ``.TI``;
    - ``FlipAngle`` (deg): ``sequenceParameters.flipAngle_deg``;
    - ``ProtocolName``: ``measurementInformation.protocolName``;
    - ``AcquisitionDateTime`` (``YYYY-MM-DDThh:mm:ss[.ffffff]``, no time zone):
      ``measurementInformation.seriesDate`` and ``.seriesTime``, else
      ``studyInformation.studyDate`` and ``.studyTime``.

    A parameter the header repeats (ISMRMRD stores one TR, TE, ... per contrast) is a number
    when every value is the same and a list, in header order, otherwise.

    >>> sequence_info('<ismrmrdHeader><sequenceParameters><TR>10</TR><TE>2.5</TE><TE>5</TE>'
    ...               '</sequenceParameters></ismrmrdHeader>')
    {'RepetitionTime': 0.01, 'EchoTime': [0.0025, 0.005]}
    """
    try:
        root = ET.fromstring(xml_text)
    except (ET.ParseError, TypeError, ValueError):
        return {}
    out: dict[str, Any] = {}
    asi = "acquisitionSystemInformation"
    for key, path in (("Manufacturer", f"{asi}.systemVendor"), ("ManufacturersModelName", f"{asi}.systemModel")):
        text = _text(root, path)
        if text is not None:
            out[key] = text
    field_t = _one_or_list(_numbers(root, asi, "systemFieldStrength_T"))
    if field_t is not None:
        out["MagneticFieldStrength"] = field_t
    for key, name in (("RepetitionTime", "TR"), ("EchoTime", "TE"), ("InversionTime", "TI")):
        v = _one_or_list([round(x * 1e-3, 12) for x in _numbers(root, "sequenceParameters", name)])
        if v is not None:
            out[key] = v
    flip = _one_or_list(_numbers(root, "sequenceParameters", "flipAngle_deg"))
    if flip is not None:
        out["FlipAngle"] = flip
    protocol = _text(root, "measurementInformation.protocolName")
    if protocol is not None:
        out["ProtocolName"] = protocol
    mi, si = "measurementInformation", "studyInformation"
    when = (_datetime(_text(root, f"{mi}.seriesDate"), _text(root, f"{mi}.seriesTime"))
            or _datetime(_text(root, f"{si}.studyDate"), _text(root, f"{si}.studyTime")))
    if when is not None:
        out["AcquisitionDateTime"] = when
    return out
