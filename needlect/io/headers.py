"""Read one file's header and say what it is: the CT image planes it holds
(:class:`FileHeader`), or why it is not used.

A plain file (:mod:`needlect.io.dicomraw`) is read without pydicom, anything else through it;
the result is the same (tested).  Images are kept by SOP Class UID (CT Image Storage, Enhanced
CT, Legacy Converted Enhanced CT; not by Modality, since consoles export dose screenshots with
Modality CT); DICOMDIR and vendor directory files, localizers and derived secondary images are
skipped with a reason.
"""

from __future__ import annotations

import datetime
import re
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from needlect.io.deflated import InflateLimitError, read_deflated
from needlect.io.deflated import limit_bytes as deflated_limit_bytes
from needlect.io.dicomraw import NotDicom, NotPlain, RawDataset, read_raw_header
from needlect.io.slices import (
    SliceHeader,
    Unusable,
    header_value,
    image_type_problem,
    slices_from_header,
)
from needlect.limits import MAX_DICOM_HEADER_BYTES, MAX_PIXEL_BYTES_PER_FILE

CT_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.2"
ENHANCED_CT_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.2.1"
LEGACY_CONVERTED_ENHANCED_CT_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.2.2"
MEDIA_STORAGE_DIRECTORY_STORAGE = "1.2.840.10008.1.3.10"

CT_SOP_CLASSES: dict[str, str] = {
    CT_IMAGE_STORAGE: "CT Image Storage",
    ENHANCED_CT_IMAGE_STORAGE: "Enhanced CT Image Storage",
    LEGACY_CONVERTED_ENHANCED_CT_IMAGE_STORAGE: "Legacy Converted Enhanced CT Image Storage",
}


NATIVE_SYNTAXES: dict[str, tuple[bool, str]] = {
    # transfer syntax -> (explicit VR, byte order)
    "1.2.840.10008.1.2": (False, "<"),
    "1.2.840.10008.1.2.1": (True, "<"),
    "1.2.840.10008.1.2.2": (True, ">"),
}

DEFLATED_EXPLICIT_VR_LITTLE_ENDIAN = "1.2.840.10008.1.2.1.99"
PIXEL_TAG_LE = b"\xe0\x7f\x10\x00"
PIXEL_TAG_BE = b"\x7f\xe0\x00\x10"

NOT_DICOM_PREFIX = "not a DICOM file"
_NOT_DICOM = f"{NOT_DICOM_PREFIX} (no DICM preamble)"
_VENDOR_DIRECTORY_NAMES = {"DICOMDIR", "DIRFILE", "LOCKFILE", "VERSION"}


@dataclass(frozen=True)
class SkippedFile:
    """A file :func:`index_folder` did not use, and why."""

    file: str
    reason: str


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

    A plain file (:mod:`needlect.io.dicomraw`) is read without pydicom, anything else (and, with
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
        pixel_offset = end if head in (PIXEL_TAG_LE, PIXEL_TAG_BE) else -1
    return _classify(ds, path, pixel_offset)


def _deflated_limit(ds: Any) -> int | None:
    """How far the deflated dataset whose header is ``ds`` may inflate: its pixels and a
    header's allowance (None when the header describes no usable image: it is skipped)."""
    try:
        n_bytes = (
            int(header_value(ds, "Rows"))
            * int(header_value(ds, "Columns"))
            * int(header_value(ds, "NumberOfFrames", 1))
            * (int(header_value(ds, "BitsAllocated", 16)) // 8)
        )
    except Exception:
        return None
    if not 0 < n_bytes <= MAX_PIXEL_BYTES_PER_FILE:
        return None
    return deflated_limit_bytes(n_bytes)


def _classify(ds: Any, path: str, pixel_offset: int | None) -> FileHeader:
    """What the header ``ds`` (a pydicom Dataset or a :class:`~needlect.io.dicomraw.RawDataset`)
    describes; ``pixel_offset`` is -1 when the file has no Pixel Data element after it.

    Raises :class:`~needlect.io.dicomraw.NotPlain` for a RawDataset whose values pydicom must read.
    """
    series_uid: str | None = None
    try:
        series_uid = str(header_value(ds, "SeriesInstanceUID", "") or "") or None
        meta = getattr(ds, "file_meta", None)
        media_class = str(getattr(meta, "MediaStorageSOPClassUID", "") or "")
        sop_class = str(header_value(ds, "SOPClassUID", "") or media_class)
        if media_class == MEDIA_STORAGE_DIRECTORY_STORAGE or "DirectoryRecordSequence" in ds:
            return FileHeader([], None, "DICOMDIR (media directory), not an image", {})
        modality = str(header_value(ds, "Modality", "") or "")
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
        problem = image_type_problem(header_value(ds, "ImageType"))
        if problem:
            return FileHeader([], series_uid, problem, {})
        if pixel_offset == -1:
            return FileHeader([], series_uid, "no Pixel Data element (truncated file?)", {})
        slices = slices_from_header(ds, path, pixel_offset)
        info = {
            "series_number": header_value(ds, "SeriesNumber"),
            "frame_of_reference_uid": header_value(ds, "FrameOfReferenceUID"),
            "description": str(header_value(ds, "SeriesDescription", "") or ""),
            "modality": modality,
            "acquisition_date": acquisition_date(ds),
        }
        return FileHeader(slices, series_uid, None, info)
    except Unusable as exc:
        return FileHeader([], series_uid, str(exc), {})
    except NotPlain:
        raise
    except Exception as exc:  # any parser failure on an untrusted file
        if isinstance(ds, RawDataset):
            raise NotPlain(f"{type(exc).__name__}: {exc}") from exc  # let pydicom say
        return FileHeader(
            [], series_uid, f"unreadable DICOM header ({type(exc).__name__}: {exc})", {}
        )


#: The header's dates, in the order :func:`acquisition_date` takes the first usable one.
DATE_KEYWORDS = ("AcquisitionDate", "SeriesDate", "StudyDate")
_DA = re.compile(r"(\d{4})\.?(\d{2})\.?(\d{2})")


def dicom_date(value: Any) -> str | None:
    """A DICOM DA value (``YYYYMMDD``, or the old ``YYYY.MM.DD``) as an ISO date
    ``YYYY-MM-DD``; None when it is empty or not a calendar date."""
    if value is None:
        return None
    m = _DA.fullmatch(str(value).strip(" \x00"))
    if m is None:
        return None
    try:
        return datetime.date(int(m[1]), int(m[2]), int(m[3])).isoformat()
    except ValueError:
        return None


def acquisition_date(ds: Any) -> str | None:
    """The date the header's image was acquired, as an ISO date: its AcquisitionDate, else its
    SeriesDate, else its StudyDate (the first that is a date); None when none is.  A date is
    never a reason to skip a file: an unreadable one counts as absent."""
    for keyword in DATE_KEYWORDS:
        try:
            date = dicom_date(header_value(ds, keyword))
        except Unusable:
            continue
        if date is not None:
            return date
    return None


def _sop_class_name(uid: str) -> str:
    from pydicom.uid import UID

    if not uid:
        return "(none)"
    name = UID(uid).name
    return f"{name} ({uid})" if name != uid else uid


def read_headers(files: Sequence[str]) -> list[FileHeader]:
    """Each file's header, in order (never raises for a bad file: it is skipped with a reason).
    A pure function of the files: any process may read any of them."""
    return [_read_header(f) for f in files]
