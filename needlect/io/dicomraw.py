"""A DICOM header reader for the plain case, without pydicom: the elements the index needs as
raw bytes, and where the Pixel Data element starts.

Reading a folder's headers through pydicom (``dcmread(stop_before_pixels=True)``) builds a
Python object per element and cost about a third of a whole calibration; importing pydicom
(which probes every pixel decoder plugin) a tenth more.  The index reads some twenty plain
elements from the top level of each file, so :func:`read_raw_header` walks the element stream
itself and keeps just those.

It handles only the case it can read with certainty, and returns ``None`` for anything else,
so that the caller reads the file through pydicom instead (and the result is the same either
way; the tests compare both on every test file and on fuzzed ones):

* a 128-byte preamble and ``DICM``, a file meta group in explicit VR little endian of
  defined lengths, with Transfer Syntax UID implicit or explicit VR little endian (not big
  endian, deflated, or any compressed syntax: those need pydicom's decoders anyway);
* top-level elements of defined length, and sequences (of defined or undefined length, nested
  up to :data:`MAX_DEPTH`) that it skips without looking inside; but not a sequence the index
  reads (Enhanced CT functional groups, a DICOMDIR's records);
* ending at a top-level Pixel Data element (7FE0,0010).

A value is kept only as bytes; decoding it (:func:`decode_value`) may also find it unusual
(a VR other than expected, text that is not ASCII, a number that does not parse), which the
caller treats as "read it through pydicom" too.
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import Any

#: The plain elements the index reads, by keyword: (tag, VR).
ELEMENTS: dict[str, tuple[int, str]] = {
    "ImageType": (0x00080008, "CS"),
    "SOPClassUID": (0x00080016, "UI"),
    "StudyDate": (0x00080020, "DA"),
    "SeriesDate": (0x00080021, "DA"),
    "AcquisitionDate": (0x00080022, "DA"),
    "Modality": (0x00080060, "CS"),
    "SeriesDescription": (0x0008103E, "LO"),
    "SliceThickness": (0x00180050, "DS"),
    "PatientPosition": (0x00185100, "CS"),
    "SeriesInstanceUID": (0x0020000E, "UI"),
    "SeriesNumber": (0x00200011, "IS"),
    "InstanceNumber": (0x00200013, "IS"),
    "ImagePositionPatient": (0x00200032, "DS"),
    "ImageOrientationPatient": (0x00200037, "DS"),
    "FrameOfReferenceUID": (0x00200052, "UI"),
    "SamplesPerPixel": (0x00280002, "US"),
    "NumberOfFrames": (0x00280008, "IS"),
    "Rows": (0x00280010, "US"),
    "Columns": (0x00280011, "US"),
    "PixelSpacing": (0x00280030, "DS"),
    "BitsAllocated": (0x00280100, "US"),
    "BitsStored": (0x00280101, "US"),
    "PixelRepresentation": (0x00280103, "US"),
    "RescaleIntercept": (0x00281052, "DS"),
    "RescaleSlope": (0x00281053, "DS"),
    "LossyImageCompression": (0x00282110, "CS"),
}

#: Elements whose VR is US or SS, by the PixelRepresentation (one value each).
AMBIGUOUS_US_SS: dict[str, int] = {
    "PixelPaddingValue": 0x00280120,
    "PixelPaddingRangeLimit": 0x00280121,
}

#: Sequences the index reads: a file that has one is read through pydicom.
READ_SEQUENCES = frozenset(
    {
        0x00041220,  # DirectoryRecordSequence (a DICOMDIR)
        0x52009229,  # SharedFunctionalGroupsSequence (Enhanced CT)
        0x52009230,  # PerFrameFunctionalGroupsSequence
    }
)

IMPLICIT_VR_LITTLE_ENDIAN = "1.2.840.10008.1.2"
EXPLICIT_VR_LITTLE_ENDIAN = "1.2.840.10008.1.2.1"

PIXEL_DATA = 0x7FE00010
#: VRs whose explicit encoding has 2 reserved bytes and a 4-byte length (PS3.5 7.1.2).
_LONG_VRS = frozenset(
    {b"OB", b"OD", b"OF", b"OL", b"OV", b"OW", b"SQ", b"SV", b"UC", b"UN", b"UR", b"UT", b"UV"}
)
#: Every VR of PS3.5 6.2; an element with another is left to pydicom.
_VRS = _LONG_VRS | frozenset(
    {
        b"AE", b"AS", b"AT", b"CS", b"DA", b"DS", b"DT", b"FL", b"FD", b"IS", b"LO", b"LT",
        b"PN", b"SH", b"SL", b"SS", b"ST", b"TM", b"UI", b"UL", b"US",
    }
)  # fmt: skip
_UNDEFINED = 0xFFFFFFFF
_ITEM = 0xFFFEE000
_ITEM_END = 0xFFFEE00D
_SEQUENCE_END = 0xFFFEE0DD
_WANTED = frozenset(tag for tag, _ in ELEMENTS.values()) | frozenset(AMBIGUOUS_US_SS.values())

#: Deepest nesting of sequences skipped; deeper is left to pydicom.
MAX_DEPTH = 8
#: First read; a header that runs past it is read on in chunks of the same size.
_CHUNK = 16384


class NotPlain(Exception):
    """The file is not the plain case this module reads; read it through pydicom."""


class NotDicom(Exception):
    """The file has no ``DICM`` after its 128-byte preamble: not a DICOM file (pydicom, which
    needlect calls without ``force``, refuses it too)."""


@dataclass(frozen=True)
class RawHeader:
    """The top level of a DICOM file up to its Pixel Data element.

    ``elements`` maps a tag to ``(VR, value bytes)`` for the tags in :data:`ELEMENTS` and
    :data:`AMBIGUOUS_US_SS` that are present (the VR is None in implicit VR);
    ``pixel_offset`` is the byte offset of the Pixel Data element's tag.
    """

    transfer_syntax: str
    media_storage_sop_class: str
    elements: dict[int, tuple[str | None, bytes]]
    pixel_offset: int


class _Reader:
    """The file's bytes, read on demand (a header is a few KiB of a 0.5 MiB file)."""

    def __init__(self, fp: Any) -> None:
        self.fp = fp
        self.size = os.fstat(fp.fileno()).st_size
        self.buf = fp.read(_CHUNK)

    def need(self, end: int) -> None:
        """Make sure bytes up to ``end`` are read; NotPlain if the file is shorter (checked
        first: a hostile length must not make a read allocate gigabytes)."""
        if end > self.size:
            raise NotPlain("file ends inside the header")
        while len(self.buf) < end:
            more = self.fp.read(min(max(_CHUNK, end - len(self.buf)), self.size - len(self.buf)))
            if not more:
                raise NotPlain("file ends inside the header")
            self.buf += more

    def u16(self, pos: int) -> int:
        self.need(pos + 2)
        return self.buf[pos] | (self.buf[pos + 1] << 8)

    def u32(self, pos: int) -> int:
        self.need(pos + 4)
        return int.from_bytes(self.buf[pos : pos + 4], "little")

    def tag(self, pos: int) -> int:
        self.need(pos + 4)
        b = self.buf
        return (b[pos] | (b[pos + 1] << 8)) << 16 | b[pos + 2] | (b[pos + 3] << 8)


def _element_header(r: _Reader, pos: int, explicit: bool) -> tuple[int, bytes | None, int, int]:
    """``(tag, VR, value length, header length)`` of the element at ``pos``."""
    tag = r.tag(pos)
    if tag >> 16 == 0xFFFE:  # item and delimiter tags have no VR in any syntax
        return tag, None, r.u32(pos + 4), 8
    if not explicit:
        return tag, None, r.u32(pos + 4), 8
    r.need(pos + 8)
    vr = r.buf[pos + 4 : pos + 6]
    if vr not in _VRS:
        raise NotPlain(f"not a VR: {vr!r}")
    if vr in _LONG_VRS:
        return tag, vr, r.u32(pos + 8), 12
    return tag, vr, r.u16(pos + 6), 8


def _skip_items(r: _Reader, pos: int, explicit: bool, depth: int) -> int:
    """Skip the items of a sequence of undefined length starting at ``pos`` (its first item);
    the position after its Sequence Delimitation Item."""
    if depth > MAX_DEPTH:
        raise NotPlain("sequences nested too deep")
    while True:
        tag = r.tag(pos)
        length = r.u32(pos + 4)
        pos += 8
        if tag == _SEQUENCE_END:
            return pos
        if tag != _ITEM:
            raise NotPlain(f"({tag >> 16:04X},{tag & 0xFFFF:04X}) where an item should be")
        if length != _UNDEFINED:
            pos += length
            continue
        # an item of undefined length: its elements, up to the Item Delimitation Item
        while True:
            tag, vr, length, head = _element_header(r, pos, explicit)
            pos += head
            if tag == _ITEM_END:
                break
            if length == _UNDEFINED:
                if vr not in (None, b"SQ"):
                    raise NotPlain("an element of undefined length that is not a sequence")
                pos = _skip_items(r, pos, explicit, depth + 1)
            else:
                pos += length


_EXPLICIT = struct.Struct("<HH2sH")
_IMPLICIT = struct.Struct("<HHI")
_U32 = struct.Struct("<I")


def _parse(r: _Reader) -> RawHeader:
    try:
        r.need(132)
    except NotPlain:
        raise NotDicom("shorter than a DICOM preamble") from None
    if r.buf[128:132] != b"DICM":
        raise NotDicom("no DICM preamble")
    pos = 132
    meta: dict[int, bytes] = {}
    while r.tag(pos) >> 16 == 0x0002:
        tag, _vr, length, head = _element_header(r, pos, explicit=True)
        if length == _UNDEFINED:
            raise NotPlain("file meta element of undefined length")
        r.need(pos + head + length)
        meta[tag] = r.buf[pos + head : pos + head + length]
        pos += head + length
    ts = _text(meta.get(0x00020010, b""))
    if ts == EXPLICIT_VR_LITTLE_ENDIAN:
        explicit = True
    elif ts == IMPLICIT_VR_LITTLE_ENDIAN:
        explicit = False
    else:
        raise NotPlain(f"transfer syntax {ts!r}")
    elements: dict[int, tuple[str | None, bytes]] = {}
    last = -1
    buf = r.buf
    while True:
        # the top-level element at pos (the hot loop: inlined _element_header)
        if pos + 12 > len(buf):
            try:
                r.need(pos + 12)
            except NotPlain:
                r.need(pos + 8)  # an 8-byte element header may end the file
            buf = r.buf
        vr: bytes | None
        if explicit:
            group, elem, vr, length = _EXPLICIT.unpack_from(buf, pos)
            tag = group << 16 | elem
            if vr in _LONG_VRS:
                r.need(pos + 12)
                buf = r.buf
                length = _U32.unpack_from(buf, pos + 8)[0]
                head = 12
            elif group == 0xFFFE or vr not in _VRS:
                raise NotPlain(f"not an element: {buf[pos : pos + 8]!r}")
            else:
                head = 8
        else:
            group, elem, length = _IMPLICIT.unpack_from(buf, pos)
            tag = group << 16 | elem
            vr = None
            head = 8
        if tag == PIXEL_DATA:
            break
        if tag <= last or tag > PIXEL_DATA or group == 0xFFFE or tag in READ_SEQUENCES:
            raise NotPlain(f"element ({group:04X},{elem:04X}) at the top level")
        last = tag
        pos += head
        if length == _UNDEFINED:
            if vr not in (None, b"SQ"):
                raise NotPlain("an element of undefined length that is not a sequence")
            pos = _skip_items(r, pos, explicit, 1)
            buf = r.buf
            continue
        if tag in _WANTED:
            r.need(pos + length)
            buf = r.buf
            elements[tag] = (None if vr is None else vr.decode("ascii"), buf[pos : pos + length])
        pos += length
    return RawHeader(ts, _text(meta.get(0x00020002, b"")), elements, pos)


def _text(raw: bytes) -> str:
    if not raw.isascii():
        raise NotPlain("file meta text is not ASCII")
    return raw.decode("ascii").rstrip("\x00 ")


def read_raw_header(path: str | Path) -> RawHeader | None:
    """The header of the DICOM file at ``path`` if it is the plain case, else None (read it
    through pydicom).  NotDicom when it is not a DICOM file, OSError when it cannot be read."""
    with Path(path).open("rb") as fp:
        try:
            return _parse(_Reader(fp))
        except NotPlain:
            return None


#: Returned by :func:`decode_value` for a value pydicom must convert.
NOT_DECODED: Any = object()


def decode_value(raw: bytes, vr: str) -> Any:
    """The value of a plain element from its raw little-endian bytes, as pydicom gives it, or
    :data:`NOT_DECODED` when pydicom must convert it (text that is not plain ASCII, a number
    that does not parse, several values where one is expected).  ``None`` for an empty value,
    an ``int`` (US, SS, IS), a ``float`` or a list of them (DS), a ``str`` or a list (CS), a
    ``str`` (UI, LO, DA)."""
    if not raw:
        return None
    if vr in ("US", "SS"):
        if len(raw) != 2:
            return NOT_DECODED
        return int.from_bytes(raw, "little", signed=vr == "SS")
    if not raw.isascii():
        return NOT_DECODED
    text = raw.decode("ascii")
    if vr == "UI":
        return text.rstrip("\x00 ") or None
    parts = text.split("\\")
    try:
        if vr == "DS":
            values: list[Any] = [float(v) for v in parts]
        elif vr == "IS":
            values = [int(v) for v in parts]
        elif vr == "CS":
            values = [v.strip(" \x00") for v in parts]
        elif len(parts) == 1:  # LO, DA
            return text.strip(" \x00") or None
        else:
            return NOT_DECODED
    except ValueError:
        return NOT_DECODED
    if len(values) == 1:
        return values[0] if values[0] != "" else None
    return values


class RawDataset:
    """A :class:`RawHeader` read like the parts of a pydicom ``Dataset`` the index uses:
    ``get(keyword, default)``, ``keyword in ds`` and ``file_meta``.  A value that is unusual
    raises :class:`NotPlain`; the caller then reads the file through pydicom."""

    def __init__(self, header: RawHeader) -> None:
        self.header = header
        self.file_meta = _FileMeta(header.transfer_syntax, header.media_storage_sop_class)

    def __contains__(self, keyword: str) -> bool:
        # READ_SEQUENCES are never in a RawHeader; the index asks only about those and ELEMENTS
        tag = ELEMENTS.get(keyword, (None, ""))[0]
        return tag is not None and tag in self.header.elements

    def get(self, keyword: str, default: Any = None) -> Any:
        if keyword in ELEMENTS:
            tag, vr = ELEMENTS[keyword]
        elif keyword in AMBIGUOUS_US_SS:
            tag = AMBIGUOUS_US_SS[keyword]
            vr = "SS" if self.get("PixelRepresentation") == 1 else "US"
        elif keyword in ("SharedFunctionalGroupsSequence", "PerFrameFunctionalGroupsSequence"):
            return default  # a file with them is not a RawHeader
        else:
            raise NotPlain(f"{keyword} is not read from raw headers")
        el = self.header.elements.get(tag)
        if el is None:
            return default
        el_vr, raw = el
        if el_vr is not None:
            if keyword in AMBIGUOUS_US_SS and el_vr in ("US", "SS"):
                vr = el_vr  # explicit VR says which
            elif el_vr != vr:
                raise NotPlain(f"{keyword} has VR {el_vr}")
        value = decode_value(raw, vr)
        if value is NOT_DECODED:
            raise NotPlain(f"{keyword} is not plain")
        return default if value is None else value


@dataclass(frozen=True)
class _FileMeta:
    TransferSyntaxUID: str
    MediaStorageSOPClassUID: str
