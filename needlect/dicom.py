"""Find CT series in a folder from their headers and assemble them into :class:`CTVolume`.

Two steps, so that listing a folder stays cheap and only the series asked for is decoded:

1. :func:`index_folder` walks a folder recursively and reads every file's header only
   (``stop_before_pixels``).  Files may have any name, any order, any InstanceNumber; several
   series may be mixed with non-DICOM files.  It groups images by SeriesInstanceUID, keeps CT
   images by SOP Class UID (CT Image Storage, Enhanced CT, Legacy Converted Enhanced CT; not by
   Modality, since consoles export dose screenshots with Modality CT), and skips DICOMDIR and
   vendor directory files, localizers/scouts (ImageType LOCALIZER, DERIVED\\SECONDARY, or an
   orientation, size or pixel spacing that differs from the series' majority), with a reason.
   Slices are sorted by ImagePositionPatient projected on the slice normal (row cosine x column
   cosine), never by InstanceNumber or file name; duplicates are dropped, gaps, uneven spacing
   and gantry tilt are reported in the series' warnings.
2. :func:`load_series` decodes the pixels of one series into a float32 HU volume: padding
   (PixelPaddingValue, PixelPaddingRangeLimit) is masked to air before the per-slice
   RescaleSlope/RescaleIntercept is applied.  Uncompressed pixel data is read straight from the
   file at the offset found while indexing; compressed transfer syntaxes (JPEG lossless, JPEG-LS,
   JPEG 2000, RLE, deflate) go through pydicom's decoders.  A slice whose file is truncated,
   corrupt or whose pixel data is shorter than its header says is dropped with a warning naming
   the file, and the gap it leaves is reported.

Limits: a file whose header claims more than :data:`MAX_PIXEL_BYTES_PER_FILE` bytes of pixel
data, or a series of more than :data:`MAX_VOLUME_VOXELS` voxels, is refused before anything is
allocated.
"""

from __future__ import annotations

import contextlib
import functools
import os
import warnings
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from needlect.deflated import InflateLimitError, read_deflated
from needlect.deflated import limit_bytes as deflated_limit_bytes
from needlect.dicomraw import ELEMENTS as RAW_ELEMENTS
from needlect.dicomraw import (
    NOT_DECODED,
    NotDicom,
    NotPlain,
    RawDataset,
    decode_value,
    read_raw_header,
)
from needlect.errors import DicomError, InvalidInputError
from needlect.frames import PATIENT_POSITIONS, patient_position_note, scanner_from_patient
from needlect.limits import (  # the loader's limits, re-exported
    MAX_ABS_POSITION_MM,
    MAX_ABS_RESCALE_INTERCEPT,
    MAX_ABS_RESCALE_SLOPE,
    MAX_DICOM_HEADER_BYTES,
    MAX_DICOM_TRAILING_BYTES,
    MAX_PIXEL_BYTES_PER_FILE,
    MAX_PIXEL_SPACING_MM,
    MAX_SLICE_THICKNESS_MM,
    MAX_VOLUME_VOXELS,
    MIN_ABS_RESCALE_SLOPE,
    MIN_PIXEL_SPACING_MM,
)
from needlect.manifest import MANIFEST_NAME
from needlect.notes import group_gaps, split_notes
from needlect.volume import CTVolume, SeriesIdentity

if TYPE_CHECKING:
    from concurrent.futures import Executor

CT_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.2"
ENHANCED_CT_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.2.1"
LEGACY_CONVERTED_ENHANCED_CT_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.2.2"
MEDIA_STORAGE_DIRECTORY_STORAGE = "1.2.840.10008.1.3.10"

CT_SOP_CLASSES: dict[str, str] = {
    CT_IMAGE_STORAGE: "CT Image Storage",
    ENHANCED_CT_IMAGE_STORAGE: "Enhanced CT Image Storage",
    LEGACY_CONVERTED_ENHANCED_CT_IMAGE_STORAGE: "Legacy Converted Enhanced CT Image Storage",
}

_NATIVE_SYNTAXES: dict[str, tuple[bool, str]] = {
    # transfer syntax -> (explicit VR, byte order)
    "1.2.840.10008.1.2": (False, "<"),
    "1.2.840.10008.1.2.1": (True, "<"),
    "1.2.840.10008.1.2.2": (True, ">"),
}

DEFLATED_EXPLICIT_VR_LITTLE_ENDIAN = "1.2.840.10008.1.2.1.99"
_PIXEL_TAG_LE = b"\xe0\x7f\x10\x00"
_PIXEL_TAG_BE = b"\x7f\xe0\x00\x10"

_NOT_DICOM_PREFIX = "not a DICOM file"
_NOT_DICOM = f"{_NOT_DICOM_PREFIX} (no DICM preamble)"
_VENDOR_DIRECTORY_NAMES = {"DICOMDIR", "DIRFILE", "LOCKFILE", "VERSION"}
_AIR_HU = -1024.0
_ORIENTATION_TOL = 1e-3
_POSITION_TOL_MM = 0.01


# ----------------------------------------------------------------------------- result types
@dataclass(frozen=True)
class SkippedFile:
    """A file :func:`index_folder` did not use, and why."""

    file: str
    reason: str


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


@dataclass(frozen=True, eq=False)
class SeriesInfo:
    """One CT series as found from its headers (no pixels decoded).

    Geometry attributes follow :class:`~needlect.volume.CTVolume`: ``row_axis`` is the LPS
    direction along which the row index grows (ImageOrientationPatient[3:6]), ``col_axis`` the
    one along which the column index grows (ImageOrientationPatient[0:3]).  ``files`` and
    ``frames`` have one entry per slice in ascending position along the slice normal.

    ``error`` is set when the series cannot be trusted (e.g. mixed orientations);
    :func:`load_series` then raises :class:`~needlect.errors.DicomError` with it.
    """

    series_uid: str
    series_number: int | None
    frame_of_reference_uid: str | None
    folder: str
    description: str
    modality: str
    files: tuple[str, ...]
    frames: tuple[int | None, ...]
    rows: int
    columns: int
    pixel_spacing_mm: tuple[float, float]
    slice_origins_mm: NDArray[np.float64]
    row_axis: NDArray[np.float64]
    col_axis: NDArray[np.float64]
    slice_positions_mm: tuple[float, ...]
    slice_thickness_mm: float | None
    gantry_tilt_deg: float
    uniform_spacing: bool
    patient_from_voxel: NDArray[np.float64] | None
    warnings: tuple[str, ...]
    error: str | None = None
    slice_headers: tuple[SliceHeader, ...] = field(default=(), repr=False)
    #: PatientPosition (HFS, FFS, ...) when the slices give one and agree on it, else None
    #: (absent: needlect assumes HFS).  The geometry above is in the scanner's frame: the
    #: patient's LPS for HFS, turned for the other standard codes (needlect.frames)
    patient_position: str | None = None

    @property
    def n_slices(self) -> int:
        return len(self.files)

    def to_json(self) -> dict[str, Any]:
        """The series entry of the ``needlect inspect --json`` contract (issue 2)."""
        pfv = self.patient_from_voxel
        return {
            "series_uid": self.series_uid,
            "series_number": self.series_number,
            "frame_of_reference_uid": self.frame_of_reference_uid,
            "folder": self.folder,
            "description": self.description,
            "modality": self.modality,
            "n_slices": self.n_slices,
            "rows": self.rows,
            "columns": self.columns,
            "pixel_spacing_mm": [float(v) for v in self.pixel_spacing_mm],
            "slice_positions_mm": [float(v) for v in self.slice_positions_mm],
            "slice_thickness_mm": self.slice_thickness_mm,
            "gantry_tilt_deg": float(self.gantry_tilt_deg),
            "uniform_spacing": self.uniform_spacing,
            "patient_position": self.patient_position,
            "patient_from_voxel": None if pfv is None else [[float(v) for v in r] for r in pfv],
            "warnings": list(self.warnings),
            "error": self.error,
        }


@dataclass(frozen=True)
class SeriesIndex:
    """Every CT series found under ``root`` (sorted by SeriesNumber, then UID) and the files
    that were not used."""

    root: str
    series: tuple[SeriesInfo, ...]
    skipped: tuple[SkippedFile, ...]
    #: the known non-DICOM files of a study (its study.toml, a phantom's truth.json), apart
    #: from ``skipped``: ``reason`` says what each is
    companions: tuple[SkippedFile, ...] = ()

    def to_json(self) -> dict[str, Any]:
        return {
            "series": [s.to_json() for s in self.series],
            "skipped": [{"file": s.file, "reason": s.reason} for s in self.skipped],
            "companions": [{"file": c.file, "what": c.reason} for c in self.companions],
        }


def same_series(a: SeriesInfo, b: SeriesInfo) -> bool:
    """Whether two indexes found the same series: the same slices (files and frames, in the
    same order) and the same description of it (geometry, warnings, error; everything
    :meth:`SeriesInfo.to_json` gives)."""
    return a.files == b.files and a.frames == b.frames and a.to_json() == b.to_json()


class _Skip(Exception):
    """A file is not usable; the message is the reason."""


# ----------------------------------------------------------------------------- header parsing
# The plain elements the index reads are decoded from their raw bytes (needlect.dicomraw), not
# through pydicom's element conversion: a fifth of the time of reading a header through pydicom.
# A plain file is read without pydicom at all (read_raw_header); anything unusual goes through it.


def _raw_value(ds: Any, keyword: str) -> Any:
    """The value of a plain element of a pydicom dataset from its raw bytes, or
    ``NOT_DECODED`` when pydicom must convert it (already converted, big endian, a VR other than
    expected, or what :func:`~needlect.dicomraw.decode_value` does not decode).  The result
    equals pydicom's value as :func:`_get` uses it (tested)."""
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


def _get(ds: Any, keyword: str, default: Any = None) -> Any:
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
        raise _Skip(f"unreadable {keyword} ({exc})") from exc
    return default if value is None or value == "" else value


def _floats(value: Any, keyword: str, n: int) -> tuple[float, ...]:
    try:
        seq = list(value) if not isinstance(value, str | bytes) else [value]
        out = tuple(float(v) for v in seq)
    except (TypeError, ValueError) as exc:
        raise _Skip(f"{keyword} is not numeric ({value!r})") from exc
    if len(out) != n:
        raise _Skip(f"{keyword} has {len(out)} values, expected {n}")
    if not all(np.isfinite(out)):
        raise _Skip(f"{keyword} has a non-finite value ({value!r})")
    return out


def _opt_float(value: Any, keyword: str) -> float | None:
    if value is None:
        return None
    try:
        f = float(value)
    except (TypeError, ValueError) as exc:
        raise _Skip(f"{keyword} is not numeric ({value!r})") from exc
    if not np.isfinite(f):
        raise _Skip(f"{keyword} is not finite ({value!r})")
    return f


def _int(value: Any, keyword: str) -> int:
    try:
        return int(value)
    except (TypeError, ValueError) as exc:
        raise _Skip(f"{keyword} is not an integer ({value!r})") from exc


def _first_item(ds: Any, keyword: str) -> Any:
    seq = _get(ds, keyword)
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
            v = _get(item, kw)
            if v is not None:
                return v
    return None


def _image_type_problem(image_type: Any) -> str | None:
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


def _slices_from_header(ds: Any, path: str, pixel_offset: int | None) -> list[SliceHeader]:
    """Every image plane a CT file describes; raises :class:`_Skip` when it is unusable."""
    samples = _int(_get(ds, "SamplesPerPixel", 1), "SamplesPerPixel")
    if samples != 1:
        raise _Skip(f"not a greyscale image (SamplesPerPixel {samples})")
    rows = _int(_get(ds, "Rows"), "Rows")
    cols = _int(_get(ds, "Columns"), "Columns")
    n_frames = _int(_get(ds, "NumberOfFrames", 1), "NumberOfFrames")
    bits_alloc = _int(_get(ds, "BitsAllocated", 16), "BitsAllocated")
    bits_stored = _int(_get(ds, "BitsStored", bits_alloc), "BitsStored")
    pixel_rep = _int(_get(ds, "PixelRepresentation", 0), "PixelRepresentation")
    if rows <= 0 or cols <= 0 or n_frames <= 0:
        raise _Skip(f"empty image (Rows {rows}, Columns {cols}, NumberOfFrames {n_frames})")
    if bits_alloc not in (8, 16, 32):
        raise _Skip(f"unsupported BitsAllocated {bits_alloc}")
    if not 1 <= bits_stored <= bits_alloc:
        raise _Skip(f"BitsStored {bits_stored} does not fit BitsAllocated {bits_alloc}")
    n_bytes = rows * cols * n_frames * (bits_alloc // 8)
    if n_bytes > MAX_PIXEL_BYTES_PER_FILE:
        raise _Skip(
            f"header claims {rows}x{cols}x{n_frames} pixels of {bits_alloc} bits "
            f"({n_bytes / 2**20:.0f} MiB), over the limit of "
            f"{MAX_PIXEL_BYTES_PER_FILE / 2**20:.0f} MiB per file"
        )
    ts = str(getattr(getattr(ds, "file_meta", None), "TransferSyntaxUID", "") or "")
    lossy = (
        ts in LOSSY_TRANSFER_SYNTAXES or str(_get(ds, "LossyImageCompression", "")).strip() == "01"
    )
    position_code = str(_get(ds, "PatientPosition", "") or "").strip().upper() or None
    padding = _get(ds, "PixelPaddingValue")
    padding_limit = _get(ds, "PixelPaddingRangeLimit")
    instance = _get(ds, "InstanceNumber")
    try:
        instance_number: int | None = int(instance) if instance is not None else None
    except (TypeError, ValueError):
        instance_number = None

    shared = _first_item(ds, "SharedFunctionalGroupsSequence")
    per_frame = _get(ds, "PerFrameFunctionalGroupsSequence")
    out: list[SliceHeader] = []
    if per_frame is not None or shared is not None:
        if per_frame is None or len(per_frame) != n_frames:
            n_fg = 0 if per_frame is None else len(per_frame)
            raise _Skip(f"PerFrameFunctionalGroupsSequence has {n_fg} items for {n_frames} frames")
        frame_type = _group_value([shared], "CTImageFrameTypeSequence", "FrameType")
        problem = _image_type_problem(frame_type)
        if problem:
            raise _Skip(problem)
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
                    raise _Skip(f"frame {i}: no {kw} in the functional groups")
            out.append(
                _make_slice(
                    path,
                    i,
                    ipp,
                    iop,
                    ps,
                    th,
                    slope,
                    icpt,
                    rows,
                    cols,
                    bits_alloc,
                    bits_stored,
                    pixel_rep,
                    n_frames,
                    padding,
                    padding_limit,
                    ts,
                    pixel_offset,
                    instance_number,
                    lossy=lossy,
                    patient_position=position_code,
                )
            )
        return out

    ipp = _get(ds, "ImagePositionPatient")
    iop = _get(ds, "ImageOrientationPatient")
    ps = _get(ds, "PixelSpacing")
    for kw, v in (
        ("ImagePositionPatient", ipp),
        ("ImageOrientationPatient", iop),
        ("PixelSpacing", ps),
    ):
        if v is None:
            raise _Skip(f"no {kw} (not a positioned CT slice, or a truncated header)")
    if n_frames != 1:
        raise _Skip(f"a {n_frames}-frame CT Image without per-frame positions")
    th = _get(ds, "SliceThickness")
    slope = _get(ds, "RescaleSlope")
    icpt = _get(ds, "RescaleIntercept")
    out.append(
        _make_slice(
            path,
            None,
            ipp,
            iop,
            ps,
            th,
            slope,
            icpt,
            rows,
            cols,
            bits_alloc,
            bits_stored,
            pixel_rep,
            n_frames,
            padding,
            padding_limit,
            ts,
            pixel_offset,
            instance_number,
            lossy=lossy,
            patient_position=position_code,
        )
    )
    return out


def _make_slice(
    path: str,
    frame: int | None,
    ipp: Any,
    iop: Any,
    ps: Any,
    th: Any,
    slope: Any,
    icpt: Any,
    rows: int,
    cols: int,
    bits_alloc: int,
    bits_stored: int,
    pixel_rep: int,
    n_frames: int,
    padding: Any,
    padding_limit: Any,
    ts: str,
    pixel_offset: int | None,
    instance_number: int | None,
    *,
    lossy: bool = False,
    patient_position: str | None = None,
) -> SliceHeader:
    pos = _floats(ipp, "ImagePositionPatient", 3)
    if max(abs(v) for v in pos) > MAX_ABS_POSITION_MM:
        raise _Skip(
            f"ImagePositionPatient {[float(f'{v:.6g}') for v in pos]} mm is beyond the limit "
            f"of ±{MAX_ABS_POSITION_MM:g} mm"
        )
    ori = _floats(iop, "ImageOrientationPatient", 6)
    if max(abs(v) for v in ori) > 1.1:  # no unit vector has it; and 1e300 squared overflows
        raise _Skip(f"ImageOrientationPatient {list(ori)} is not two orthogonal unit vectors")
    r, c = np.asarray(ori[:3]), np.asarray(ori[3:])
    nr, nc = float(np.linalg.norm(r)), float(np.linalg.norm(c))
    if not (0.9 < nr < 1.1 and 0.9 < nc < 1.1) or abs(float(r @ c)) > 0.01:
        raise _Skip(f"ImageOrientationPatient {list(ori)} is not two orthogonal unit vectors")
    unit = (*(r / nr), *(c / nc))
    if patient_position in PATIENT_POSITIONS and patient_position != "HFS":
        # into the scanner's frame (the LPS of a head first supine patient): needlect.frames
        turn = scanner_from_patient(patient_position)
        pos = tuple(float(v) for v in turn @ np.asarray(pos))
        unit = (*(turn @ np.asarray(unit[:3])), *(turn @ np.asarray(unit[3:])))
    spacing = _floats(ps, "PixelSpacing", 2)
    if not (spacing[0] > 0 and spacing[1] > 0):
        raise _Skip(f"PixelSpacing {list(spacing)} is not positive")
    if not all(MIN_PIXEL_SPACING_MM <= v <= MAX_PIXEL_SPACING_MM for v in spacing):
        raise _Skip(
            f"PixelSpacing {[float(f'{v:.6g}') for v in spacing]} mm is outside the limits "
            f"{MIN_PIXEL_SPACING_MM:g}..{MAX_PIXEL_SPACING_MM:g} mm"
        )
    thickness = _opt_float(th, "SliceThickness")
    if thickness is not None and thickness <= 0:
        thickness = None
    if thickness is not None and thickness > MAX_SLICE_THICKNESS_MM:
        raise _Skip(
            f"SliceThickness {thickness:.6g} mm is over the limit of {MAX_SLICE_THICKNESS_MM:g} mm"
        )
    slope_f = _opt_float(slope, "RescaleSlope")
    icpt_f = _opt_float(icpt, "RescaleIntercept")
    if slope_f == 0.0:
        raise _Skip("RescaleSlope is 0")
    if slope_f is not None and not MIN_ABS_RESCALE_SLOPE <= abs(slope_f) <= MAX_ABS_RESCALE_SLOPE:
        raise _Skip(
            f"RescaleSlope {slope_f:.6g} is outside the limits ±{MIN_ABS_RESCALE_SLOPE:g}.."
            f"{MAX_ABS_RESCALE_SLOPE:g}"
        )
    if icpt_f is not None and abs(icpt_f) > MAX_ABS_RESCALE_INTERCEPT:
        raise _Skip(
            f"RescaleIntercept {icpt_f:.6g} is beyond the limit of ±{MAX_ABS_RESCALE_INTERCEPT:g}"
        )
    try:
        pad = int(padding) if padding is not None else None
        pad_limit = int(padding_limit) if padding_limit is not None else None
    except (TypeError, ValueError) as exc:
        raise _Skip(f"PixelPaddingValue is not an integer ({padding!r})") from exc
    return SliceHeader(
        file=path,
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
        rows=rows,
        columns=cols,
        pixel_spacing_mm=(spacing[0], spacing[1]),
        slice_thickness_mm=thickness,
        rescale_slope=1.0 if slope_f is None else slope_f,
        rescale_intercept=0.0 if icpt_f is None else icpt_f,
        bits_allocated=bits_alloc,
        bits_stored=bits_stored,
        pixel_representation=pixel_rep,
        n_frames=n_frames,
        padding_value=pad,
        padding_limit=pad_limit,
        transfer_syntax=ts,
        pixel_offset=pixel_offset,
        instance_number=instance_number,
        lossy=lossy,
        patient_position=patient_position,
    )


@dataclass
class FileHeader:
    """What the index learnt from one file's header (:func:`read_headers`): its image planes
    (several for a multi-frame file), its series, or why it is not used (``skip``)."""

    slices: list[SliceHeader]
    series_uid: str | None
    skip: str | None
    meta: dict[str, Any]


def _read_header(path: str, *, raw: bool = True) -> FileHeader:
    """Read one file's header; never raises for a bad file.

    A plain file (:mod:`needlect.dicomraw`) is read without pydicom, anything else (and, with
    ``raw=False``, every file) through pydicom; the result is the same (tested).  pydicom's
    warnings about non-conforming values (common in real exports) are silenced: a value that
    matters and cannot be used makes the file skipped with a reason instead.
    """
    name = Path(path).name
    if name.upper() in _VENDOR_DIRECTORY_NAMES:
        return FileHeader([], None, f"directory/vendor index file ({name}), not an image", {})
    try:
        size = Path(path).stat().st_size
    except OSError as exc:
        return FileHeader([], None, f"cannot read ({exc.strerror or exc})", {})
    if size < 132:
        return FileHeader([], None, f"not a DICOM file ({size} bytes)", {})
    return _within_size(_read_header_of(path, raw=raw), size)


def _within_size(header: FileHeader, size: int) -> FileHeader:
    """``header``, or a skip when its file is far larger than its pixels and a header: a hostile
    tail (e.g. gigabytes of sparse zeros) is never read, decoded or hashed."""
    if not header.slices:
        return header
    h = header.slices[0]
    pixel_bytes = h.rows * h.columns * h.n_frames * (h.bits_allocated // 8)
    if size > pixel_bytes + MAX_DICOM_HEADER_BYTES:
        return FileHeader(
            [],
            header.series_uid,
            f"file is {size / 2**20:.0f} MiB, more than its {pixel_bytes / 2**20:.1f} MiB of "
            f"pixels and the limit of {MAX_DICOM_HEADER_BYTES / 2**20:.0f} MiB of header",
            {},
        )
    return header


def _read_header_of(path: str, *, raw: bool) -> FileHeader:
    if raw:
        try:
            header = read_raw_header(path)
            if header is not None:
                return _classify(RawDataset(header), path, header.pixel_offset)
        except NotDicom:  # as pydicom says (the folder's study.toml, notes, ...)
            return FileHeader([], None, _NOT_DICOM, {})
        except Exception:  # NotPlain, or an unreadable file: pydicom says what is wrong
            pass
    from pydicom import config

    # pydicom's value validation only warns (and the warnings are discarded here), so skipping
    # it changes nothing but the time: about a third of reading a header through pydicom
    mode = config.settings.reading_validation_mode
    config.settings.reading_validation_mode = config.IGNORE
    try:
        with warnings.catch_warnings(record=True):
            warnings.simplefilter("always")
            return _read_header_pydicom(path)
    finally:
        config.settings.reading_validation_mode = mode


def _read_header_pydicom(path: str) -> FileHeader:
    from pydicom import dcmread
    from pydicom.errors import InvalidDicomError

    try:
        with Path(path).open("rb") as fp:
            # a deflated dataset is inflated with a bound (pydicom's own inflates it whole)
            deflated = read_deflated(fp, path, header_limit=_deflated_limit)
            if deflated is None:
                ds = dcmread(fp, stop_before_pixels=True)
                end = fp.tell()
                fp.seek(end)
                head = fp.read(4)
            else:
                ds = deflated[0]
    except InvalidDicomError:
        return FileHeader([], None, _NOT_DICOM, {})
    except InflateLimitError as exc:
        return FileHeader([], None, f"{exc}: not read", {})
    except Exception as exc:  # any parser failure on an untrusted file
        return FileHeader([], None, f"unreadable DICOM header ({type(exc).__name__}: {exc})", {})
    ts = str(getattr(getattr(ds, "file_meta", None), "TransferSyntaxUID", "") or "")
    # Offset of the Pixel Data element, for reading native pixels straight into the volume (not
    # meaningful in a deflated stream, where the offset is compressed)
    pixel_offset: int | None = None
    if ts != DEFLATED_EXPLICIT_VR_LITTLE_ENDIAN:
        pixel_offset = end if head in (_PIXEL_TAG_LE, _PIXEL_TAG_BE) else -1
    return _classify(ds, path, pixel_offset)


def _deflated_limit(ds: Any) -> int | None:
    """How far the deflated dataset whose header is ``ds`` may inflate: its pixels and a
    header's allowance (None when the header describes no usable image: it is skipped)."""
    try:
        n_bytes = (
            int(_get(ds, "Rows"))
            * int(_get(ds, "Columns"))
            * int(_get(ds, "NumberOfFrames", 1))
            * (int(_get(ds, "BitsAllocated", 16)) // 8)
        )
    except Exception:
        return None
    if not 0 < n_bytes <= MAX_PIXEL_BYTES_PER_FILE:
        return None
    return deflated_limit_bytes(n_bytes)


def _classify(ds: Any, path: str, pixel_offset: int | None) -> FileHeader:
    """What the header ``ds`` (a pydicom Dataset or a :class:`~needlect.dicomraw.RawDataset`)
    describes; ``pixel_offset`` is -1 when the file has no Pixel Data element after it.

    Raises :class:`~needlect.dicomraw.NotPlain` for a RawDataset whose values pydicom must read.
    """
    series_uid: str | None = None
    try:
        series_uid = str(_get(ds, "SeriesInstanceUID", "") or "") or None
        meta = getattr(ds, "file_meta", None)
        media_class = str(getattr(meta, "MediaStorageSOPClassUID", "") or "")
        sop_class = str(_get(ds, "SOPClassUID", "") or media_class)
        if media_class == MEDIA_STORAGE_DIRECTORY_STORAGE or "DirectoryRecordSequence" in ds:
            return FileHeader([], None, "DICOMDIR (media directory), not an image", {})
        modality = str(_get(ds, "Modality", "") or "")
        if not sop_class:  # a damaged header as often as an object of another kind
            return FileHeader(
                [], series_uid, f"no SOP Class UID (Modality {modality or '?'}): not usable", {}
            )
        if sop_class not in CT_SOP_CLASSES:
            cls = _sop_class_name(sop_class)
            return FileHeader(
                [], series_uid, f"not a CT image: SOP class {cls} (Modality {modality or '?'})", {}
            )
        if series_uid is None:
            return FileHeader([], None, "no SeriesInstanceUID", {})
        problem = _image_type_problem(_get(ds, "ImageType"))
        if problem:
            return FileHeader([], series_uid, problem, {})
        if pixel_offset == -1:
            return FileHeader([], series_uid, "no Pixel Data element (truncated file?)", {})
        slices = _slices_from_header(ds, path, pixel_offset)
        info = {
            "series_number": _get(ds, "SeriesNumber"),
            "frame_of_reference_uid": _get(ds, "FrameOfReferenceUID"),
            "description": str(_get(ds, "SeriesDescription", "") or ""),
            "modality": modality,
        }
        return FileHeader(slices, series_uid, None, info)
    except _Skip as exc:
        return FileHeader([], series_uid, str(exc), {})
    except NotPlain:
        raise
    except Exception as exc:  # any parser failure on an untrusted file
        if isinstance(ds, RawDataset):
            raise NotPlain(f"{type(exc).__name__}: {exc}") from exc  # let pydicom say
        return FileHeader(
            [], series_uid, f"unreadable DICOM header ({type(exc).__name__}: {exc})", {}
        )


def _sop_class_name(uid: str) -> str:
    from pydicom.uid import UID

    if not uid:
        return "(none)"
    name = UID(uid).name
    return f"{name} ({uid})" if name != uid else uid


# ----------------------------------------------------------------------------- assembly
@dataclass
class _Geometry:
    slices: list[SliceHeader]
    volume: CTVolume  # pixel-less (broadcast zeros) carrier of the geometry
    warnings: list[str]
    dropped: list[SkippedFile]
    error: str | None


def _orientation_key(o: Sequence[float]) -> tuple[float, ...]:
    return tuple(round(float(v) / _ORIENTATION_TOL) * _ORIENTATION_TOL for v in o)


def _majority(
    slices: list[SliceHeader], key: Any, what: str, describe: Any
) -> tuple[list[SliceHeader], list[SkippedFile], str | None]:
    counts = Counter(key(s) for s in slices)
    if len(counts) <= 1:
        return slices, [], None
    (best, n_best), (_, n_second) = counts.most_common(2)
    if n_best == n_second:
        listing = ", ".join(f"{describe(k)} ({n} slices)" for k, n in counts.most_common())
        return slices, [], f"mixed {what}s with no majority: {listing}"
    keep = [s for s in slices if key(s) == best]
    dropped = [
        SkippedFile(
            s.file,
            f"{what} {describe(key(s))} differs from the series' majority {describe(best)} "
            "(scout or localizer?)",
        )
        for s in slices
        if key(s) != best
    ]
    return keep, dropped, None


def _fmt_mm(x: float) -> str:
    return f"{x:.2f}"


def _assemble(slices: list[SliceHeader]) -> _Geometry:
    """Sort, de-duplicate and check slices of one series; build its geometry."""
    warn: list[str] = []
    dropped: list[SkippedFile] = []
    error: str | None = None
    keep, d, err = _majority(
        slices,
        lambda s: _orientation_key(s.orientation),
        "orientation",
        lambda k: "[" + ", ".join(f"{v:g}" for v in k) + "]",
    )
    dropped += d
    error = error or err
    keep, d, err = _majority(
        keep, lambda s: (s.rows, s.columns), "image size", lambda k: f"{k[0]}x{k[1]}"
    )
    dropped += d
    error = error or err
    keep, d, err = _majority(
        keep,
        lambda s: tuple(round(v, 4) for v in s.pixel_spacing_mm),
        "pixel spacing",
        lambda k: f"{k[0]:g}x{k[1]:g} mm",
    )
    dropped += d
    error = error or err

    o = np.asarray(keep[0].orientation, dtype=np.float64)
    col_axis, row_axis = o[:3], o[3:]
    normal = np.cross(col_axis, row_axis)
    normal /= np.linalg.norm(normal)
    keep.sort(key=lambda s: (float(np.asarray(s.position_mm) @ normal), s.file, s.frame or 0))
    pos = np.array([float(np.asarray(s.position_mm) @ normal) for s in keep])

    # duplicates: the same position along the normal
    unique: list[SliceHeader] = [keep[0]]
    upos = [pos[0]]
    dup_files: list[str] = []
    for s, p in zip(keep[1:], pos[1:], strict=True):
        if abs(p - upos[-1]) <= _POSITION_TOL_MM:
            dup_files.append(_slice_name(s))
            dropped.append(
                SkippedFile(
                    s.file,
                    f"duplicate slice at {_fmt_mm(p)} mm along the "
                    f"normal (kept {_slice_name(unique[-1])})",
                )
            )
            continue
        unique.append(s)
        upos.append(p)
    if dup_files:
        warn.append(
            f"dropped {len(dup_files)} duplicate slice(s) at an already present "
            f"position: {', '.join(dup_files[:5])}" + (" ..." if len(dup_files) > 5 else "")
        )
    keep = unique
    positions = np.asarray(upos)

    first = keep[0]
    origins = np.array([s.position_mm for s in keep], dtype=np.float64)
    thicknesses = [s.slice_thickness_mm for s in keep if s.slice_thickness_mm is not None]
    thickness = float(np.median(thicknesses)) if thicknesses else None
    carrier = CTVolume(
        hu=np.broadcast_to(np.zeros((), np.float32), (len(keep), first.rows, first.columns)),
        slice_origins_mm=origins,
        row_axis=row_axis,
        col_axis=col_axis,
        pixel_spacing_mm=first.pixel_spacing_mm,
        slice_thickness_mm=thickness,
        identity=SeriesIdentity(series_uid=""),
        source_files=tuple(s.file for s in keep),
    )
    if len(keep) == 1:
        warn.append("single slice: no slice spacing can be measured")
    else:
        steps = np.diff(positions)
        ref = float(np.min(steps))
        regular = steps[steps <= 1.5 * ref]
        ref = float(np.median(regular))
        tol = max(_POSITION_TOL_MM, 0.01 * ref)
        for i in np.nonzero(steps > 1.5 * ref)[0]:
            missing = round(float(steps[i]) / ref) - 1
            warn.append(
                f"gap of {steps[i]:.2f} mm between slices at {_fmt_mm(positions[i])} and "
                f"{_fmt_mm(positions[i + 1])} mm along the normal (spacing {ref:.2f} mm, "
                f"about {missing} slice(s) missing)"
            )
        uneven = np.abs(regular - ref) > tol
        if uneven.any():
            warn.append(
                f"uneven slice spacing: steps from {float(regular.min()):.3f} to "
                f"{float(regular.max()):.3f} mm"
            )
        tilt = carrier.gantry_tilt_deg
        if tilt > 0.01:
            warn.append(
                f"gantry tilt of {tilt:.2f} deg (slice origins sheared against the "
                "image normal; coordinates in mm stay exact)"
            )
        # origins should lie on one line (a tilt is a linear shear)
        idx = np.arange(len(keep), dtype=np.float64)
        design = np.stack([idx, np.ones_like(idx)], axis=1)
        ortho = origins - np.outer(positions, normal)
        coef, *_ = np.linalg.lstsq(design, ortho, rcond=None)
        resid = ortho - design @ coef
        # rough check, only meaningful when positions are evenly spaced
        if carrier.uniform_spacing and float(np.max(np.linalg.norm(resid, axis=1))) > 0.5 * min(
            first.pixel_spacing_mm
        ):
            warn.append(
                "slice origins do not lie on a line (in-plane offsets vary between "
                "slices); per-slice origins are used"
            )
    slopes = {(s.rescale_slope, s.rescale_intercept) for s in keep}
    if len(slopes) > 1:
        warn.append(
            f"rescale varies between slices ({len(slopes)} slope/intercept pairs); "
            "applied per slice"
        )
    return _Geometry(keep, carrier, warn, dropped, error)


def _slice_name(s: SliceHeader) -> str:
    return s.file if s.frame is None else f"{s.file} [frame {s.frame}]"


def _folder_of(path: str) -> str:
    """The folder of a file path from the walk (a string operation: building a Path for each of
    them cost a third of indexing's own time)."""
    return os.path.dirname(path)  # noqa: PTH120


def _common_folder(files: Iterable[str]) -> str:
    dirs = sorted({_folder_of(f) for f in files})
    if not dirs:
        return ""
    return os.path.commonpath(dirs)


def _series_info(
    uid: str,
    slices: list[SliceHeader],
    meta: dict[str, Any],
    notes: list[SkippedFile],
    beside: Sequence[SkippedFile] = (),
) -> tuple[SeriesInfo, list[SkippedFile]]:
    geom = _assemble(slices)
    vol = geom.volume
    warn: list[str] = []
    dropped_all = [*notes, *geom.dropped]
    if dropped_all:
        reasons = Counter(_short_reason(d.reason) for d in dropped_all)
        listing = "; ".join(f"{n} {r}" for r, n in reasons.most_common())
        names = _name_files(d.file for d in dropped_all)
        warn.append(f"skipped {len(dropped_all)} file(s) of this series: {listing} ({names})")
    if beside:
        listing = "; ".join(f"{d.file}: {d.reason}" for d in beside[:3])
        more = f"; and {len(beside) - 3} more" if len(beside) > 3 else ""
        warn.append(
            f"{len(beside)} unusable file(s) beside this series' slices (its own slices?): "
            f"{listing}{more}"
        )
    warn += geom.warnings
    n_lossy = sum(1 for h in geom.slices if h.lossy)
    if n_lossy:
        syntaxes = sorted({h.transfer_syntax for h in geom.slices if h.lossy})
        warn.append(
            f"{n_lossy} of {len(geom.slices)} slices were lossy-compressed (LossyImageCompression "
            f"01 or transfer syntax {', '.join(syntaxes)}): their HU are approximate, and the "
            "compression's artefacts around the needle can bias its sub-voxel position and "
            "clipping; measure from the scanner's lossless images where they exist"
        )
    # over every slice of the series, dropped ones too (a slice turned by another position
    # than the rest no longer lines up with them, and is dropped for its orientation)
    positions = sorted({h.patient_position for h in slices if h.patient_position})
    notes_pp = [n for n in map(patient_position_note, positions) if n is not None]
    if len(positions) > 1:
        warn.append(
            f"the slices of this series give different PatientPosition values "
            f"({', '.join(positions)}); each slice is turned into the scanner's frame by its own"
        )
    warn += notes_pp
    sn = meta.get("series_number")
    try:
        series_number = int(sn) if sn is not None else None
    except (TypeError, ValueError):
        series_number = None
    uniform = vol.uniform_spacing
    info = SeriesInfo(
        series_uid=uid,
        series_number=series_number,
        frame_of_reference_uid=(
            str(meta["frame_of_reference_uid"]) if meta.get("frame_of_reference_uid") else None
        ),
        folder=_common_folder(s.file for s in geom.slices),
        description=str(meta.get("description", "")),
        modality=str(meta.get("modality", "")),
        files=tuple(s.file for s in geom.slices),
        frames=tuple(s.frame for s in geom.slices),
        rows=geom.slices[0].rows,
        columns=geom.slices[0].columns,
        pixel_spacing_mm=vol.pixel_spacing_mm,
        slice_origins_mm=np.array(vol.slice_origins_mm),
        row_axis=np.array(vol.row_axis),
        col_axis=np.array(vol.col_axis),
        slice_positions_mm=tuple(float(p) for p in vol.slice_positions_mm),
        slice_thickness_mm=vol.slice_thickness_mm,
        gantry_tilt_deg=vol.gantry_tilt_deg,
        uniform_spacing=uniform,
        patient_from_voxel=vol.patient_from_voxel if uniform else None,
        warnings=tuple(warn),
        error=geom.error,
        slice_headers=tuple(geom.slices),
        patient_position=positions[0] if len(positions) == 1 else None,
    )
    for a in (info.slice_origins_mm, info.row_axis, info.col_axis):
        a.flags.writeable = False
    if info.patient_from_voxel is not None:
        info.patient_from_voxel.flags.writeable = False
    return info, geom.dropped


def _short_reason(reason: str) -> str:
    return reason.split(" (")[0]


#: Skip reasons of files that are not (attributable) DICOM images and need no warning.
_BENIGN_SKIP_REASONS = (
    "not a DICOM file",
    "directory/vendor index file",
    "DICOMDIR",
    "symbolic link",
    "localizer/scout",
    "derived secondary",
    "not a CT image",  # a readable DICOM object of another kind (a report, a structure set)
)

#: The non-DICOM files a study holds by name (:func:`index_headers` lists them apart).
STUDY_COMPANIONS: dict[str, str] = {
    MANIFEST_NAME: "the study's manifest",
    "truth.json": "the synthetic phantom's ground truth, from needlect synth",
}


def _name_files(files: Iterable[str], n: int = 5) -> str:
    names = sorted(set(files))
    more = f" and {len(names) - n} more" if len(names) > n else ""
    return ", ".join(names[:n]) + more


def _walk(root: Path) -> tuple[list[str], list[SkippedFile]]:
    """Every regular file under ``root`` (sorted, folder by folder, depth first), and the
    symbolic links that lead out of it.  Linked folders are not entered; folders that cannot be
    listed are passed over, as by ``os.walk``.  The directory entries answer the file-type
    questions (no ``stat`` per file, except to follow a link)."""
    files: list[str] = []
    skipped: list[SkippedFile] = []
    real_root = os.path.realpath(root)
    stack = [str(root)]
    while stack:
        folder = stack.pop()
        try:
            with os.scandir(folder) as it:
                entries = sorted(it, key=lambda e: e.name)
        except OSError as exc:  # said, so that a scan whose folder cannot be read says why
            skipped.append(SkippedFile(folder, f"folder cannot be read ({exc.strerror or exc})"))
            continue
        subfolders: list[str] = []
        for entry in entries:
            try:
                is_dir = entry.is_dir()
            except OSError:
                is_dir = False
            if is_dir:
                if not entry.is_symlink():
                    subfolders.append(entry.path)
                continue
            p = entry.path
            if entry.is_symlink():
                target = os.path.realpath(p)
                if os.path.commonpath([real_root, target]) != real_root:
                    skipped.append(SkippedFile(p, "symbolic link leading out of the folder"))
                    continue
            try:
                if entry.is_file():
                    files.append(p)
            except OSError:
                continue
        stack.extend(reversed(subfolders))
    return files, skipped


def read_headers(files: Sequence[str]) -> list[FileHeader]:
    """Each file's header, in order (never raises for a bad file: it is skipped with a reason).
    A pure function of the files: any process may read any of them."""
    return [_read_header(f) for f in files]


@dataclass(frozen=True)
class FolderFiles:
    """The files under a folder, as :func:`index_folder` walks it (see :func:`list_files`)."""

    root: str
    files: tuple[str, ...]
    skipped: tuple[SkippedFile, ...]  # symbolic links leading out of the folder


def list_files(folder: str | Path) -> FolderFiles:
    """Every regular file under ``folder`` (recursively, sorted folder by folder, depth first).

    Raises
    ------
    InvalidInputError
        when ``folder`` does not exist, is not a folder, or holds no files at all.
    """
    root = Path(folder).absolute()
    if not root.exists():
        raise InvalidInputError(f"{folder}: folder does not exist")
    if not root.is_dir():
        raise InvalidInputError(f"{folder}: not a folder")
    files, skipped = _walk(root)
    if not files:
        raise InvalidInputError(f"{folder}: folder is empty (no files found)")
    return FolderFiles(str(root), tuple(files), tuple(skipped))


def index_folder(folder: str | Path, *, pool: Executor | None = None) -> SeriesIndex:
    """List every CT series under ``folder`` (recursively) from the file headers only.

    The three steps, :func:`list_files`, :func:`read_headers` and :func:`index_headers`, may be
    taken apart (the pipeline reads each scan folder's headers in the worker that measures it).

    Parameters
    ----------
    folder:
        a folder; its files may have any name and layout.
    pool:
        worker processes to read the headers in (:mod:`needlect.workers`); the result is the same.

    Returns
    -------
    SeriesIndex
        the series (sorted by SeriesNumber, then UID) and every file not used, with the reason.

    Raises
    ------
    InvalidInputError
        when ``folder`` does not exist, is not a folder, or holds no files at all.
    """
    listing = list_files(folder)
    files = list(listing.files)
    if pool is None:
        headers = read_headers(files)
    else:
        from needlect.workers import chunked, default_workers

        chunks = chunked(files, 4 * default_workers())
        headers = [r for part in pool.map(read_headers, chunks) for r in part]
    return index_headers(listing.root, files, headers, listing.skipped)


def index_file(path: str | Path) -> SeriesIndex:
    """The :class:`SeriesIndex` of one file (its ``root``): the series of which it is a slice,
    or why it is skipped.  ``needlect inspect FILE`` shows it."""
    f = str(Path(path).absolute())
    return index_headers(f, [f], read_headers([f]))


def index_headers(
    root: str,
    files: Sequence[str],
    headers: Sequence[FileHeader],
    skipped: Sequence[SkippedFile] = (),
) -> SeriesIndex:
    """The :class:`SeriesIndex` of ``files`` (in walk order) from their ``headers``
    (:func:`read_headers`, one per file); ``skipped`` are files the walk already set aside."""
    skipped = list(skipped)
    companions: list[SkippedFile] = []
    by_series: dict[str, list[SliceHeader]] = {}
    meta: dict[str, dict[str, Any]] = {}
    notes: dict[str, list[SkippedFile]] = {}
    # DICOM files that cannot be attributed to a series (e.g. a corrupt header) are reported in
    # the warnings of every series with slices in the same folder: they may be its slices
    orphans: dict[str, list[SkippedFile]] = {}
    for f, res in zip(files, headers, strict=True):
        if res.skip is not None:
            what = STUDY_COMPANIONS.get(Path(f).name)
            if what is not None and res.skip.startswith(_NOT_DICOM_PREFIX):
                companions.append(SkippedFile(f, what))
                continue
            sk = SkippedFile(f, res.skip)
            skipped.append(sk)
            if res.series_uid is not None:
                notes.setdefault(res.series_uid, []).append(sk)
            elif not res.skip.startswith(_BENIGN_SKIP_REASONS):
                orphans.setdefault(_folder_of(f), []).append(sk)
            continue
        assert res.series_uid is not None
        by_series.setdefault(res.series_uid, []).extend(res.slices)
        meta.setdefault(res.series_uid, res.meta)

    series: list[SeriesInfo] = []
    for uid, slices in by_series.items():
        dirs = sorted({_folder_of(s.file) for s in slices})
        beside = [sk for d in dirs for sk in orphans.get(d, [])]
        info, dropped = _series_info(uid, slices, meta[uid], notes.get(uid, []), beside)
        series.append(info)
        skipped.extend(dropped)
    series.sort(key=lambda s: (s.series_number is None, s.series_number or 0, s.series_uid))
    skipped.sort(key=lambda s: s.file)
    return SeriesIndex(
        root=root, series=tuple(series), skipped=tuple(skipped), companions=tuple(companions)
    )


# ----------------------------------------------------------------------------- pixel decoding
class _BadSlice(Exception):
    """A slice's pixels cannot be read; the message says why."""


def _native_dtype(h: SliceHeader, order: str) -> np.dtype[Any]:
    kind = "i" if h.pixel_representation == 1 else "u"
    return np.dtype(f"{order}{kind}{h.bits_allocated // 8}")


def _read_native(
    h: SliceHeader, on_whole_file: Callable[[str, bytes], None] | None = None
) -> NDArray[Any] | None:
    """Read uncompressed pixels straight from the file; None when not applicable.

    With ``on_whole_file``, a single-frame file is read whole and handed to it with its path
    (e.g. to hash it: the provenance then describes exactly the bytes measured, read once).
    """
    if h.pixel_offset is None or h.transfer_syntax not in _NATIVE_SYNTAXES:
        return None
    explicit, order = _NATIVE_SYNTAXES[h.transfer_syntax]
    dtype = _native_dtype(h, order)
    frame_bytes = h.rows * h.columns * dtype.itemsize
    # unbuffered: one read of the frame straight from the file (a buffered reader filled its
    # buffer for the 12 header bytes and then copied; 40 % of reading a slice)
    with Path(h.file).open("rb", buffering=0) as raw_fp:
        whole: bytes | None = None
        size = os.fstat(raw_fp.fileno()).st_size
        pixel_end = h.pixel_offset + 12 + frame_bytes
        if (
            on_whole_file is not None
            and h.n_frames == 1
            and size <= pixel_end + (MAX_DICOM_TRAILING_BYTES)
        ):
            # (a file with more after its pixels is hashed apart, streamed: see load_series)
            whole = _read_exact(raw_fp, size)
            on_whole_file(h.file, whole)

        def read_at(pos: int, n: int) -> bytes | memoryview:
            # from the whole file's bytes without a copy when they were read, else the file
            if whole is not None:
                return memoryview(whole)[pos : pos + n]
            raw_fp.seek(pos)
            return _read_exact(raw_fp, n)

        head = bytes(read_at(h.pixel_offset, 12))
        if len(head) < 8 or head[:4] != (_PIXEL_TAG_BE if order == ">" else _PIXEL_TAG_LE):
            raise _BadSlice("Pixel Data element not where the header was (file changed?)")
        if explicit and head[4:6] in (b"OB", b"OW"):
            if len(head) < 12:
                raise _BadSlice("file ends inside the Pixel Data element header")
            length = int.from_bytes(head[8:12], "big" if order == ">" else "little")
            start = h.pixel_offset + 12
        elif not explicit:
            length = int.from_bytes(head[4:8], "little")
            start = h.pixel_offset + 8
        else:
            return None
        if length == 0xFFFFFFFF:
            return None  # encapsulated although the syntax says native: let pydicom try
        expected = frame_bytes * h.n_frames
        if length < expected:
            raise _BadSlice(
                f"Pixel Data is {length} bytes, the header needs {expected} "
                f"({h.rows}x{h.columns}x{h.n_frames} x {dtype.itemsize} bytes)"
            )
        frame = h.frame or 0
        buf = read_at(start + frame * frame_bytes, frame_bytes)
    if len(buf) < frame_bytes:
        raise _BadSlice(
            f"file is truncated: {len(buf)} of {frame_bytes} pixel bytes of "
            f"{'frame ' + str(frame) if h.frame is not None else 'the slice'} present"
        )
    raw = np.frombuffer(buf, dtype=dtype).reshape(h.rows, h.columns)
    return _mask_bits(raw.astype(dtype.newbyteorder("="), copy=False), h)


def _read_exact(fp: Any, n: int) -> bytes:
    """``n`` bytes from an unbuffered file, fewer only at its end (a raw read may be short)."""
    data = fp.read(n)
    if len(data) == n or not data:
        return bytes(data)
    parts = [data]
    got = len(data)
    while got < n:
        more = fp.read(n - got)
        if not more:
            break
        parts.append(more)
        got += len(more)
    return b"".join(parts)


def _mask_bits(raw: NDArray[Any], h: SliceHeader) -> NDArray[Any]:
    """Keep the BitsStored low bits (sign-extended for signed data), as a reader must."""
    if h.bits_stored >= h.bits_allocated:
        return raw
    shift = h.bits_allocated - h.bits_stored
    if h.pixel_representation == 1:
        return np.asarray((raw << shift) >> shift, dtype=raw.dtype)
    return np.asarray(raw & ((1 << h.bits_stored) - 1), dtype=raw.dtype)


#: Decoder plugins in order of preference (found by fuzzing, docs/hardening.md).  JPEG Extended
#: (12-bit) and JPEG Lossless go through needlect's own plugin on imagecodecs' libjpeg-turbo
#: (:mod:`needlect.jpeg_decoder`), not GDCM: GDCM refuses 12-bit JPEG Extended, and on corrupt
#: JPEG Lossless data it can abort the whole process (an uncaught C++ exception), which no
#: ``except`` can turn into a dropped slice; it stays a last resort.  RLE goes through pydicom's
#: own decoder: pylibjpeg-rle panics (Rust) on corrupt segments, printing a Rust backtrace (the
#: panic itself is caught in :func:`load_series`).
_SAFE_DECODERS = ("pydicom", "pyjpegls", "pylibjpeg", "needlect-imagecodecs", "pillow")


@functools.cache
def _add_jpeg_plugin() -> None:
    """Register :mod:`needlect.jpeg_decoder` with pydicom's decoders for its syntaxes (once)."""
    from pydicom.pixels import get_decoder

    from needlect import jpeg_decoder

    for ts in jpeg_decoder.DECODER_DEPENDENCIES:
        with contextlib.suppress(ValueError):  # already there (added by another importer)
            get_decoder(ts).add_plugin(
                jpeg_decoder.PLUGIN, ("needlect.jpeg_decoder", "_decode_frame")
            )


def _decoding_plugin(transfer_syntax: str) -> str:
    """The decoder plugin to use for ``transfer_syntax`` ("" lets pydicom choose)."""
    from pydicom.pixels import get_decoder

    _add_jpeg_plugin()
    try:
        available = get_decoder(transfer_syntax).available_plugins
    except Exception:  # not a compressed syntax pydicom knows: let it say so
        return ""
    for name in _SAFE_DECODERS:
        if name in available:
            return name
    return ""


def _read_pydicom(h: SliceHeader, cache: dict[str, NDArray[Any]]) -> NDArray[Any]:
    """Decode through pydicom (compressed/deflated syntaxes); caches multi-frame files."""
    arr = cache.get(h.file)
    if arr is None:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            ds = _dcmread_bounded(h)
            _check_codestream(ds, h)
            plugin = _decoding_plugin(h.transfer_syntax)
            if plugin:
                ds.pixel_array_options(decoding_plugin=plugin)
            arr = np.asarray(ds.pixel_array)
        problems = [str(w.message) for w in caught if "pixel" in str(w.message).lower()]
        if problems and "short" in " ".join(problems).lower():
            raise _BadSlice(f"pixel data shorter than the header says ({problems[0]})")
        if h.n_frames > 1:
            cache.clear()
            cache[h.file] = arr
    if h.n_frames > 1:
        if arr.ndim != 3 or arr.shape[0] != h.n_frames:
            raise _BadSlice(
                f"decoded pixel array has shape {arr.shape}, expected "
                f"({h.n_frames}, {h.rows}, {h.columns})"
            )
        arr = arr[h.frame or 0]
    if arr.shape != (h.rows, h.columns):
        raise _BadSlice(
            f"decoded pixel array has shape {arr.shape}, header says {h.rows}x{h.columns}"
        )
    return arr


def _dcmread_bounded(h: SliceHeader) -> Any:
    """``dcmread(h.file)``; a deflated dataset inflating past what the header allows (its
    pixels and a header's allowance) is dropped before more is inflated."""
    from pydicom import dcmread

    if h.transfer_syntax != DEFLATED_EXPLICIT_VR_LITTLE_ENDIAN:
        return dcmread(h.file)
    pixel_bytes = h.rows * h.columns * h.n_frames * (h.bits_allocated // 8)
    with Path(h.file).open("rb") as fp:
        try:
            deflated = read_deflated(fp, h.file, limit=deflated_limit_bytes(pixel_bytes))
        except InflateLimitError as exc:
            raise _BadSlice(f"{exc}: not decoded") from None
        return dcmread(fp) if deflated is None else deflated[0]


def _check_codestream(ds: Any, h: SliceHeader) -> None:
    """Refuse (drop) a compressed frame whose codestream gives other dimensions than the header,
    before a decoder allocates what the codestream claims (:mod:`needlect.codestream`)."""
    if not getattr(getattr(ds, "file_meta", None), "TransferSyntaxUID", None):
        return
    if not ds.file_meta.TransferSyntaxUID.is_encapsulated:
        return
    from pydicom.encaps import generate_frames

    from needlect.codestream import codestream_size

    try:
        first = next(generate_frames(ds.PixelData, number_of_frames=h.n_frames))
    except Exception as exc:  # not an encapsulated pixel data after all: the decoder says
        raise _BadSlice(f"cannot read the encapsulated pixel data ({exc})") from None
    size = codestream_size(bytes(first[:65536]), h.transfer_syntax)
    if size is not None and size != (h.rows, h.columns):
        raise _BadSlice(
            f"the codestream is {size[0]}x{size[1]} pixels, the header says "
            f"{h.rows}x{h.columns}: not decoded"
        )


# stored pixel types OpenCV computes on (in the machine's byte order)
_CV2_DTYPES = frozenset(np.dtype(t) for t in (np.uint8, np.int8, np.uint16, np.int16, np.int32))


def _to_hu(raw: NDArray[Any], h: SliceHeader, out: NDArray[np.float32]) -> None:
    """Mask padding to air and apply the rescale into ``out`` (float32).

    Common pixel types go through OpenCV, in one pass, three times faster than numpy's multiply
    and add: the same HU for whole-number rescales, and within float32 rounding of the exact
    value otherwise, as numpy's (tests/test_dicom.py)."""
    fast = raw.dtype in _CV2_DTYPES and raw.ndim == 2 and raw.flags.c_contiguous
    slope, intercept = float(h.rescale_slope), float(h.rescale_intercept)
    if fast:
        import cv2

        cv2.addWeighted(raw, slope, raw, 0.0, intercept, dst=out, dtype=cv2.CV_32F)
    else:
        np.multiply(raw, np.float32(slope), out=out, dtype=np.float32, casting="unsafe")
        out += np.float32(intercept)
    if h.padding_value is not None:
        # compare in the stored type: PixelPaddingValue's VR (US/SS) may disagree with the
        # PixelRepresentation, so reinterpret its bit pattern in the pixel dtype
        bits = raw.dtype.itemsize * 8
        pad = _as_stored(h.padding_value, raw.dtype, bits)
        if h.padding_limit is None:
            if fast:
                import cv2

                # (OpenCV takes a number for a scalar; its stubs only know arrays)
                is_pad = cv2.compare(raw, pad, cv2.CMP_EQ)  # type: ignore[call-overload]
                cv2.copyTo(_air_image(out.shape), is_pad, out)
                return
            mask = raw == pad
        else:
            lim = _as_stored(h.padding_limit, raw.dtype, bits)
            lo, hi = min(pad, lim), max(pad, lim)
            mask = (raw >= lo) & (raw <= hi)
        out[mask] = np.float32(_AIR_HU)


@functools.lru_cache(maxsize=4)
def _air_image(shape: tuple[int, ...]) -> NDArray[np.float32]:
    """A slice of air, the source padding voxels are copied from."""
    air = np.full(shape, _AIR_HU, dtype=np.float32)
    air.flags.writeable = False
    return air


def _as_stored(value: int, dtype: np.dtype[Any], bits: int) -> int:
    if dtype.kind not in "iu":
        return value
    pattern = np.array(value & ((1 << bits) - 1), dtype=np.dtype(f"u{bits // 8}"))
    return int(pattern.view(np.dtype(f"{dtype.kind}{bits // 8}")))


def load_series(
    info: SeriesInfo, *, on_whole_file: Callable[[str, bytes], None] | None = None
) -> CTVolume:
    """Decode the pixels of one series into a float32 HU :class:`CTVolume`.

    Slices whose pixels cannot be read (truncated, corrupt, pixel data shorter than the header
    says) are dropped with a warning naming the file; the gap they leave is reported.

    With ``on_whole_file`` the uncompressed single-frame files are read whole, once, and each
    is handed to it as ``(path, content)`` before its pixels are taken from that content (the
    pipeline hashes them for the provenance; other files are not handed over: hash them apart).

    Raises
    ------
    DicomError
        when the series cannot be trusted (``info.error``), is too large, or no slice is
        readable.
    """
    if info.error is not None:
        raise DicomError(f"series {info.series_uid} in {info.folder}: {info.error}")
    headers = list(info.slice_headers)
    if not headers:
        raise DicomError(f"series {info.series_uid} in {info.folder}: no slices")
    n_vox = len(headers) * info.rows * info.columns
    if n_vox > MAX_VOLUME_VOXELS:
        raise DicomError(
            f"series {info.series_uid} in {info.folder}: {len(headers)}x{info.rows}x"
            f"{info.columns} voxels is over the limit of {MAX_VOLUME_VOXELS} voxels"
        )
    hu = np.empty((len(headers), info.rows, info.columns), dtype=np.float32)
    good: list[int] = []
    problems: list[str] = []
    cache: dict[str, NDArray[Any]] = {}
    for i, h in enumerate(headers):
        try:
            try:
                raw = _read_native(h, on_whole_file)
            except OSError as exc:
                raise _BadSlice(f"cannot read ({exc.strerror or exc})") from exc
            if raw is None:
                raw = _read_pydicom(h, cache)
            _to_hu(raw, h, hu[i])
        except _BadSlice as exc:
            problems.append(f"dropped slice {_slice_name(h)}: {exc}")
            continue
        except BaseException as exc:  # decoder failures on untrusted data
            # Rust decoders (pylibjpeg-rle) panic with pyo3's PanicException, a BaseException
            if not isinstance(exc, Exception) and type(exc).__name__ != "PanicException":
                raise
            problems.append(
                f"dropped slice {_slice_name(h)}: cannot decode pixel data "
                f"({type(exc).__name__}: {exc})"
            )
            continue
        good.append(i)
    cache.clear()
    if not good:
        raise DicomError(
            f"series {info.series_uid} in {info.folder}: no slice could be decoded; "
            + "; ".join(problems[:3])
        )
    warn = list(info.warnings)
    if len(good) < len(headers):
        kept = [headers[i] for i in good]
        hu = hu[good]
        geom = _assemble(kept)
        # keep the index-time warnings that do not concern geometry, recompute the rest
        warn = [w for w in warn if w.startswith("skipped ")] + problems + geom.warnings
        origins = geom.volume.slice_origins_mm
        source = tuple(s.file for s in geom.slices)
    else:
        origins = info.slice_origins_mm
        source = info.files
    return CTVolume(
        hu=hu,
        slice_origins_mm=origins,
        row_axis=info.row_axis,
        col_axis=info.col_axis,
        pixel_spacing_mm=info.pixel_spacing_mm,
        slice_thickness_mm=info.slice_thickness_mm,
        identity=SeriesIdentity(
            series_uid=info.series_uid,
            series_number=info.series_number,
            frame_of_reference_uid=info.frame_of_reference_uid,
            folder=info.folder,
            description=info.description,
        ),
        source_files=source,
        warnings=tuple(warn),
        integer_hu=all(
            float(h.rescale_slope).is_integer() and float(h.rescale_intercept).is_integer()
            for h in headers
        ),
    )


def load_volume(path: str | Path) -> CTVolume:
    """Load a ``.npz`` volume file, or the one CT series in a folder.

    Raises
    ------
    InvalidInputError
        when ``path`` does not exist, is neither a ``.npz`` file nor a folder, or the folder
        holds no CT series or more than one (they are listed).
    """
    p = Path(path)
    if p.is_file() and p.suffix.lower() == ".npz":
        from needlect.npz import load_npz

        return load_npz(p)
    if p.exists() and not p.is_dir():
        raise InvalidInputError(f"{path}: not a folder of DICOM files nor a .npz volume")
    index = index_folder(p)
    if not index.series:
        shown = index.skipped[:3]
        listing = "; ".join(f"{os.path.relpath(s.file, index.root)}: {s.reason}" for s in shown)
        more = f"; and {len(index.skipped) - 3} more" if len(index.skipped) > 3 else ""
        raise InvalidInputError(
            f"{path}: no CT series found ({len(index.skipped)} file(s) skipped: {listing}{more})"
        )
    if len(index.series) > 1:
        listing = "; ".join(
            f"series {s.series_number} {s.series_uid} ({s.n_slices} slices)" for s in index.series
        )
        raise InvalidInputError(
            f"{path}: holds {len(index.series)} CT series, expected one: {listing}"
        )
    return load_series(index.series[0])


# ----------------------------------------------------------------------------- terminal table
def _uid_tail(uid: str, n: int = 14) -> str:
    return uid if len(uid) <= n else "…" + uid[-(n - 1) :]


def _rel(path: str, root: str) -> str:
    """``path`` relative to ``root`` when it lies under it (``.`` for ``root``), else as is."""
    if path == root or path.startswith(root.rstrip(os.sep) + os.sep):
        return os.path.relpath(path, root)
    return path


def _aligned(headers: Sequence[str], rows: Sequence[Sequence[str]], right: str) -> list[str]:
    """``headers`` and ``rows`` in columns as wide as their widest cell; a column whose letter
    in ``right`` is ``r`` is right-aligned, the others left-aligned."""
    widths = [max([len(h), *(len(r[i]) for r in rows)]) for i, h in enumerate(headers)]

    def line(cells: Sequence[str]) -> str:
        out = [
            c.rjust(w) if a == "r" else c.ljust(w)
            for c, w, a in zip(cells, widths, right, strict=True)
        ]
        return "  ".join(out).rstrip()

    return [line(headers), *(line(r) for r in rows)]


def format_index(index: SeriesIndex, *, max_skipped: int = 20) -> str:
    """A readable table of the series in ``index``, their warnings and the skipped files."""
    lines = [f"{index.root}: {len(index.series)} CT series, {len(index.skipped)} file(s) skipped"]
    if index.series and Path(index.root).is_file():
        lines[0] += " (this file only: inspect its folder for the whole series)"

    def name(file: str) -> str:  # a file as the listing names it (the one file by its name)
        return Path(file).name if file == index.root else _rel(file, index.root)

    if index.companions:
        lines.append(
            "study files: " + ", ".join(f"{name(c.file)} ({c.reason})" for c in index.companions)
        )
    if index.series:
        lines.append("")
        # a gapped stack's gaps in one line; informational notes apart, and not counted
        shown = {s.series_uid: split_notes(group_gaps(s.warnings)) for s in index.series}
        rows = []
        for s in index.series:
            pos = s.slice_positions_mm
            steps = np.diff(pos) if len(pos) > 1 else np.array([])
            step = f"{float(np.median(steps)):.3g}" if steps.size else "-"
            thick = s.slice_thickness_mm
            rows.append(
                [
                    "-" if s.series_number is None else str(s.series_number),
                    _uid_tail(s.series_uid),
                    s.description or "-",
                    _rel(s.folder, index.root),
                    str(s.n_slices),
                    f"{s.rows}x{s.columns}",
                    f"{s.pixel_spacing_mm[0]:.3g} x {s.pixel_spacing_mm[1]:.3g} x {step}",
                    "-" if thick is None else f"{thick:.3g}",
                    f"{pos[0]:.2f} .. {pos[-1]:.2f}",
                    f"{s.gantry_tilt_deg:.1f}",
                    str(len(shown[s.series_uid][0]) + (s.error is not None)),
                ]
            )
        headers = [
            "series",
            "series UID",
            "description",
            "folder",
            "slices",
            "rows x cols",
            "spacing mm (r x c x s)",
            "thickness mm",
            "positions mm",
            "tilt °",
            "warnings",
        ]
        lines += _aligned(headers, rows, "rlllrrlrrrr")
        for s in index.series:
            warns, infos = shown[s.series_uid]
            if not warns and not infos and s.error is None:
                continue
            number = "-" if s.series_number is None else str(s.series_number)
            lines.append("")
            lines.append(f"series {number} ({s.series_uid}):")
            if s.error is not None:
                lines.append(f"  ERROR: {s.error}")
            lines.extend(f"  warning: {w}" for w in warns)
            lines.extend(f"  note: {n}" for n in infos)
    if index.skipped:
        lines.append("")
        lines.append("skipped files:")
        for sk in index.skipped[:max_skipped]:
            lines.append(f"  {name(sk.file)}: {sk.reason}")
        if len(index.skipped) > max_skipped:
            lines.append(
                f"  ... and {len(index.skipped) - max_skipped} more (see --json - for all)"
            )
    return "\n".join(lines)
