"""One image plane from the values of a CT header: :class:`SliceHeader`, and the checks that
make a file unusable (:class:`Unusable`, whose message is the reason the index gives).

A header is a pydicom Dataset or a :class:`~needlect.io.dicomraw.RawDataset`; plain elements of
a pydicom Dataset are decoded from their raw bytes (:mod:`needlect.io.dicomraw`), not through
pydicom's element conversion: a fifth of the time of reading a header through pydicom.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from needlect.frames import PATIENT_POSITIONS, scanner_from_patient
from needlect.io.dicomraw import ELEMENTS as RAW_ELEMENTS
from needlect.io.dicomraw import NOT_DECODED, RawDataset, decode_value
from needlect.limits import (
    MAX_ABS_POSITION_MM,
    MAX_ABS_RESCALE_INTERCEPT,
    MAX_ABS_RESCALE_SLOPE,
    MAX_PIXEL_BYTES_PER_FILE,
    MAX_PIXEL_SPACING_MM,
    MAX_SLICE_THICKNESS_MM,
    MIN_ABS_RESCALE_SLOPE,
    MIN_PIXEL_SPACING_MM,
)


@dataclass(frozen=True)
class SliceHeader:
    """One image plane as its header describes it (internal to the loader, but inspectable)."""

    file: str
    frame: int | None
    position_mm: tuple[float, float, float]
    orientation: tuple[float, float, float, float, float, float]
    rows: int
    columns: int
    pixel_spacing_mm: tuple[float, float]
    slice_thickness_mm: float | None
    rescale_slope: float
    rescale_intercept: float
    bits_allocated: int
    bits_stored: int
    pixel_representation: int
    n_frames: int
    padding_value: int | None
    padding_limit: int | None
    transfer_syntax: str
    pixel_offset: int | None  # byte offset of the native Pixel Data element, else None
    instance_number: int | None
    #: the pixels went through a lossy compression (LossyImageCompression "01", which stays
    #: set when such pixels are stored again uncompressed, or a transfer syntax that is always
    #: lossy: JPEG Baseline and Extended); see LOSSY_TRANSFER_SYNTAXES
    lossy: bool = False
    #: PatientPosition (HFS, FFP, ...) as the file gives it, stripped and upper-cased; None
    #: when absent (needlect then assumes HFS, as the synthetic studies write).  For a standard
    #: code other than HFS, position_mm and orientation are already in the scanner's frame
    #: (needlect.frames.scanner_from_patient), not the file's patient LPS
    patient_position: str | None = None


#: Transfer syntaxes whose pixels are always lossy (JPEG Baseline 8-bit and Extended 12-bit);
#: others that may be lossy (JPEG-LS near-lossless, JPEG 2000, HTJ2K) say so in
#: LossyImageCompression, which is read too.
LOSSY_TRANSFER_SYNTAXES = frozenset({"1.2.840.10008.1.2.4.50", "1.2.840.10008.1.2.4.51"})


def slice_name(s: SliceHeader) -> str:
    """A slice as messages name it: its file, and its frame in a multi-frame file."""
    return s.file if s.frame is None else f"{s.file} [frame {s.frame}]"


class Unusable(Exception):
    """A file is not usable; the message is the reason."""


def _raw_value(ds: Any, keyword: str) -> Any:
    """The value of a plain element of a pydicom dataset from its raw bytes, or
    ``NOT_DECODED`` when pydicom must convert it (already converted, big endian, a VR other than
    expected, or what :func:`~needlect.io.dicomraw.decode_value` does not decode).  The result
    equals pydicom's value as :func:`header_value` uses it (tested)."""
    from pydicom.dataelem import RawDataElement

    tag, vr = RAW_ELEMENTS[keyword]
    try:
        el = ds.get_item(tag)
    except Exception:
        return NOT_DECODED
    if el is None:
        return None
    if not isinstance(el, RawDataElement) or not el.is_little_endian or el.VR not in (None, vr):
        return NOT_DECODED
    raw = el.value
    if not isinstance(raw, bytes):
        return NOT_DECODED
    return decode_value(raw, vr)


def header_value(ds: Any, keyword: str, default: Any = None) -> Any:
    """The value of ``keyword`` in the header ``ds`` (``default`` when absent); raises
    :class:`Unusable` when pydicom cannot convert it."""
    if isinstance(ds, RawDataset):  # NotPlain when the value is unusual: read through pydicom
        value = ds.get(keyword)
        return default if value is None else value
    if keyword in RAW_ELEMENTS:
        value = _raw_value(ds, keyword)
        if value is not NOT_DECODED:
            return default if value is None else value
    try:
        value = ds.get(keyword, default)
    except Exception as exc:  # pydicom raises on malformed values only when accessed
        raise Unusable(f"unreadable {keyword} ({exc})") from exc
    return default if value is None or value == "" else value


def _floats(value: Any, keyword: str, n: int) -> tuple[float, ...]:
    try:
        seq = list(value) if not isinstance(value, str | bytes) else [value]
        out = tuple(float(v) for v in seq)
    except (TypeError, ValueError) as exc:
        raise Unusable(f"{keyword} is not numeric ({value!r})") from exc
    if len(out) != n:
        raise Unusable(f"{keyword} has {len(out)} values, expected {n}")
    if not all(np.isfinite(out)):
        raise Unusable(f"{keyword} has a non-finite value ({value!r})")
    return out


def _opt_float(value: Any, keyword: str) -> float | None:
    if value is None:
        return None
    try:
        f = float(value)
    except (TypeError, ValueError) as exc:
        raise Unusable(f"{keyword} is not numeric ({value!r})") from exc
    if not np.isfinite(f):
        raise Unusable(f"{keyword} is not finite ({value!r})")
    return f


def _int(value: Any, keyword: str) -> int:
    try:
        return int(value)
    except (TypeError, ValueError) as exc:
        raise Unusable(f"{keyword} is not an integer ({value!r})") from exc


def _first_item(ds: Any, keyword: str) -> Any:
    seq = header_value(ds, keyword)
    if seq is None or len(seq) == 0:
        return None
    return seq[0]


def _group_value(groups: Sequence[Any], seq_kw: str, kw: str) -> Any:
    """A value from the first functional group (per-frame first, then shared) that has it."""
    for g in groups:
        if g is None:
            continue
        item = _first_item(g, seq_kw)
        if item is not None:
            v = header_value(item, kw)
            if v is not None:
                return v
    return None


def image_type_problem(image_type: Any) -> str | None:
    if image_type is None:
        return None
    values = [
        str(v).strip().upper()
        for v in (image_type if not isinstance(image_type, str) else image_type.split("\\"))
    ]
    if "LOCALIZER" in values:
        return "localizer/scout image (ImageType " + "\\".join(values) + ")"
    if len(values) >= 2 and values[0] == "DERIVED" and values[1] == "SECONDARY":
        return (
            "derived secondary image, e.g. a reformat or screenshot (ImageType "
            + "\\".join(values)
            + ")"
        )
    return None


def slices_from_header(ds: Any, path: str, pixel_offset: int | None) -> list[SliceHeader]:
    """Every image plane a CT file describes; raises :class:`Unusable` when it is unusable."""
    samples = _int(header_value(ds, "SamplesPerPixel", 1), "SamplesPerPixel")
    if samples != 1:
        raise Unusable(f"not a greyscale image (SamplesPerPixel {samples})")
    rows = _int(header_value(ds, "Rows"), "Rows")
    cols = _int(header_value(ds, "Columns"), "Columns")
    n_frames = _int(header_value(ds, "NumberOfFrames", 1), "NumberOfFrames")
    bits_alloc = _int(header_value(ds, "BitsAllocated", 16), "BitsAllocated")
    bits_stored = _int(header_value(ds, "BitsStored", bits_alloc), "BitsStored")
    pixel_rep = _int(header_value(ds, "PixelRepresentation", 0), "PixelRepresentation")
    if rows <= 0 or cols <= 0 or n_frames <= 0:
        raise Unusable(f"empty image (Rows {rows}, Columns {cols}, NumberOfFrames {n_frames})")
    if bits_alloc not in (8, 16, 32):
        raise Unusable(f"unsupported BitsAllocated {bits_alloc}")
    if not 1 <= bits_stored <= bits_alloc:
        raise Unusable(f"BitsStored {bits_stored} does not fit BitsAllocated {bits_alloc}")
    n_bytes = rows * cols * n_frames * (bits_alloc // 8)
    if n_bytes > MAX_PIXEL_BYTES_PER_FILE:
        raise Unusable(
            f"header claims {rows}x{cols}x{n_frames} pixels of {bits_alloc} bits "
            f"({n_bytes / 2**20:.0f} MiB), over the limit of "
            f"{MAX_PIXEL_BYTES_PER_FILE / 2**20:.0f} MiB per file"
        )
    ts = str(getattr(getattr(ds, "file_meta", None), "TransferSyntaxUID", "") or "")
    lossy = (
        ts in LOSSY_TRANSFER_SYNTAXES
        or str(header_value(ds, "LossyImageCompression", "")).strip() == "01"
    )
    position_code = str(header_value(ds, "PatientPosition", "") or "").strip().upper() or None
    padding = header_value(ds, "PixelPaddingValue")
    padding_limit = header_value(ds, "PixelPaddingRangeLimit")
    instance = header_value(ds, "InstanceNumber")
    try:
        instance_number: int | None = int(instance) if instance is not None else None
    except (TypeError, ValueError):
        instance_number = None
    image = _ImageValues(
        path=path,
        rows=rows,
        columns=cols,
        bits_allocated=bits_alloc,
        bits_stored=bits_stored,
        pixel_representation=pixel_rep,
        n_frames=n_frames,
        padding=padding,
        padding_limit=padding_limit,
        transfer_syntax=ts,
        pixel_offset=pixel_offset,
        instance_number=instance_number,
        lossy=lossy,
        patient_position=position_code,
    )

    shared = _first_item(ds, "SharedFunctionalGroupsSequence")
    per_frame = header_value(ds, "PerFrameFunctionalGroupsSequence")
    if per_frame is not None or shared is not None:
        if per_frame is None or len(per_frame) != n_frames:
            n_fg = 0 if per_frame is None else len(per_frame)
            raise Unusable(
                f"PerFrameFunctionalGroupsSequence has {n_fg} items for {n_frames} frames"
            )
        return _frames_from_groups(image, shared, per_frame)

    ipp = header_value(ds, "ImagePositionPatient")
    iop = header_value(ds, "ImageOrientationPatient")
    ps = header_value(ds, "PixelSpacing")
    for kw, v in (
        ("ImagePositionPatient", ipp),
        ("ImageOrientationPatient", iop),
        ("PixelSpacing", ps),
    ):
        if v is None:
            raise Unusable(f"no {kw} (not a positioned CT slice, or a truncated header)")
    if n_frames != 1:
        raise Unusable(f"a {n_frames}-frame CT Image without per-frame positions")
    th = header_value(ds, "SliceThickness")
    slope = header_value(ds, "RescaleSlope")
    icpt = header_value(ds, "RescaleIntercept")
    return [_make_slice(image, frame=None, ipp=ipp, iop=iop, ps=ps, th=th, slope=slope, icpt=icpt)]


def _frames_from_groups(image: _ImageValues, shared: Any, per_frame: Any) -> list[SliceHeader]:
    """The image planes of an enhanced (multi-frame) CT file from its functional groups: each
    frame's own, else the shared ones."""
    out: list[SliceHeader] = []
    frame_type = _group_value([shared], "CTImageFrameTypeSequence", "FrameType")
    problem = image_type_problem(frame_type)
    if problem:
        raise Unusable(problem)
    for i, fg in enumerate(per_frame):
        groups = [fg, shared]
        ipp = _group_value(groups, "PlanePositionSequence", "ImagePositionPatient")
        iop = _group_value(groups, "PlaneOrientationSequence", "ImageOrientationPatient")
        ps = _group_value(groups, "PixelMeasuresSequence", "PixelSpacing")
        th = _group_value(groups, "PixelMeasuresSequence", "SliceThickness")
        slope = _group_value(groups, "PixelValueTransformationSequence", "RescaleSlope")
        icpt = _group_value(groups, "PixelValueTransformationSequence", "RescaleIntercept")
        for kw, v in (
            ("ImagePositionPatient", ipp),
            ("ImageOrientationPatient", iop),
            ("PixelSpacing", ps),
        ):
            if v is None:
                raise Unusable(f"frame {i}: no {kw} in the functional groups")
        out.append(
            _make_slice(image, frame=i, ipp=ipp, iop=iop, ps=ps, th=th, slope=slope, icpt=icpt)
        )
    return out


@dataclass(frozen=True)
class _ImageValues:
    """What a file's header says of all its image planes alike (:func:`_make_slice` adds each
    plane's own values); the raw header values ``padding`` and ``padding_limit`` are checked
    there."""

    path: str
    rows: int
    columns: int
    bits_allocated: int
    bits_stored: int
    pixel_representation: int
    n_frames: int
    padding: Any
    padding_limit: Any
    transfer_syntax: str
    pixel_offset: int | None
    instance_number: int | None
    lossy: bool
    patient_position: str | None


def _make_slice(
    image: _ImageValues,
    *,
    frame: int | None,
    ipp: Any,
    iop: Any,
    ps: Any,
    th: Any,
    slope: Any,
    icpt: Any,
) -> SliceHeader:
    pos = _floats(ipp, "ImagePositionPatient", 3)
    if max(abs(v) for v in pos) > MAX_ABS_POSITION_MM:
        raise Unusable(
            f"ImagePositionPatient {[float(f'{v:.6g}') for v in pos]} mm is beyond the limit "
            f"of ±{MAX_ABS_POSITION_MM:g} mm"
        )
    ori = _floats(iop, "ImageOrientationPatient", 6)
    if max(abs(v) for v in ori) > 1.1:  # no unit vector has it; and 1e300 squared overflows
        raise Unusable(f"ImageOrientationPatient {list(ori)} is not two orthogonal unit vectors")
    r, c = np.asarray(ori[:3]), np.asarray(ori[3:])
    nr, nc = float(np.linalg.norm(r)), float(np.linalg.norm(c))
    if not (0.9 < nr < 1.1 and 0.9 < nc < 1.1) or abs(float(r @ c)) > 0.01:
        raise Unusable(f"ImageOrientationPatient {list(ori)} is not two orthogonal unit vectors")
    unit = (*(r / nr), *(c / nc))
    patient_position = image.patient_position
    if patient_position in PATIENT_POSITIONS and patient_position != "HFS":
        # into the scanner's frame (the LPS of a head first supine patient): needlect.frames
        turn = scanner_from_patient(patient_position)
        pos = tuple(float(v) for v in turn @ np.asarray(pos))
        unit = (*(turn @ np.asarray(unit[:3])), *(turn @ np.asarray(unit[3:])))
    spacing = _floats(ps, "PixelSpacing", 2)
    if not (spacing[0] > 0 and spacing[1] > 0):
        raise Unusable(f"PixelSpacing {list(spacing)} is not positive")
    if not all(MIN_PIXEL_SPACING_MM <= v <= MAX_PIXEL_SPACING_MM for v in spacing):
        raise Unusable(
            f"PixelSpacing {[float(f'{v:.6g}') for v in spacing]} mm is outside the limits "
            f"{MIN_PIXEL_SPACING_MM:g}..{MAX_PIXEL_SPACING_MM:g} mm"
        )
    thickness = _opt_float(th, "SliceThickness")
    if thickness is not None and thickness <= 0:
        thickness = None
    if thickness is not None and thickness > MAX_SLICE_THICKNESS_MM:
        raise Unusable(
            f"SliceThickness {thickness:.6g} mm is over the limit of {MAX_SLICE_THICKNESS_MM:g} mm"
        )
    slope_f = _opt_float(slope, "RescaleSlope")
    icpt_f = _opt_float(icpt, "RescaleIntercept")
    if slope_f == 0.0:
        raise Unusable("RescaleSlope is 0")
    if slope_f is not None and not MIN_ABS_RESCALE_SLOPE <= abs(slope_f) <= MAX_ABS_RESCALE_SLOPE:
        raise Unusable(
            f"RescaleSlope {slope_f:.6g} is outside the limits ±{MIN_ABS_RESCALE_SLOPE:g}.."
            f"{MAX_ABS_RESCALE_SLOPE:g}"
        )
    if icpt_f is not None and abs(icpt_f) > MAX_ABS_RESCALE_INTERCEPT:
        raise Unusable(
            f"RescaleIntercept {icpt_f:.6g} is beyond the limit of ±{MAX_ABS_RESCALE_INTERCEPT:g}"
        )
    padding, padding_limit = image.padding, image.padding_limit
    try:
        pad = int(padding) if padding is not None else None
        pad_limit = int(padding_limit) if padding_limit is not None else None
    except (TypeError, ValueError) as exc:
        raise Unusable(f"PixelPaddingValue is not an integer ({padding!r})") from exc
    return SliceHeader(
        file=image.path,
        frame=frame,
        position_mm=(pos[0], pos[1], pos[2]),
        orientation=(
            float(unit[0]),
            float(unit[1]),
            float(unit[2]),
            float(unit[3]),
            float(unit[4]),
            float(unit[5]),
        ),
        rows=image.rows,
        columns=image.columns,
        pixel_spacing_mm=(spacing[0], spacing[1]),
        slice_thickness_mm=thickness,
        rescale_slope=1.0 if slope_f is None else slope_f,
        rescale_intercept=0.0 if icpt_f is None else icpt_f,
        bits_allocated=image.bits_allocated,
        bits_stored=image.bits_stored,
        pixel_representation=image.pixel_representation,
        n_frames=image.n_frames,
        padding_value=pad,
        padding_limit=pad_limit,
        transfer_syntax=image.transfer_syntax,
        pixel_offset=image.pixel_offset,
        instance_number=image.instance_number,
        lossy=image.lossy,
        patient_position=patient_position,
    )
