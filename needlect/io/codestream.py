"""The image size a compressed frame's own codestream gives, read from its first bytes.

A decoder allocates what the codestream says, not what the DICOM header says: a codestream of a
few hundred bytes may claim 40000x40000 pixels inside a 96x96 header.  The loader compares the two
before decoding (``needlect.io.pixels``) and drops the slice when they differ.  Only the frame
header is parsed: JPEG (baseline, extended, lossless: a SOFn marker), JPEG-LS (SOF55) and
JPEG 2000 / HTJ2K (the SIZ marker segment).  Other syntaxes (RLE: its size is the header's)
give None, as does a codestream whose frame header cannot be found (its decoder then fails).
"""

from __future__ import annotations

_JPEG_SYNTAX_PREFIX = "1.2.840.10008.1.2.4."
# JPEG 2000 (.90, .91), JPEG 2000 multi-component (.92, .93), HTJ2K (.201-.203)
_J2K_SYNTAXES = frozenset(
    _JPEG_SYNTAX_PREFIX + n for n in ("90", "91", "92", "93", "201", "202", "203")
)
_SOC_SIZ = b"\xff\x4f\xff\x51"
# start-of-frame markers: C0-CF except DHT (C4), JPG (C8), DAC (CC); and JPEG-LS SOF55 (F7)
_SOF_MARKERS = frozenset({*range(0xC0, 0xD0)} - {0xC4, 0xC8, 0xCC} | {0xF7})
_STANDALONE = frozenset({0x01, *range(0xD0, 0xD8)})  # TEM, RSTn


def codestream_size(data: bytes, transfer_syntax: str) -> tuple[int, int] | None:
    """``(rows, columns)`` of the codestream starting ``data`` (a frame's first bytes), or None
    when the syntax has no such header or it cannot be found."""
    if transfer_syntax in _J2K_SYNTAXES:
        return _j2k_size(data)
    if transfer_syntax.startswith(_JPEG_SYNTAX_PREFIX):
        return _jpeg_size(data)
    return None


def _j2k_size(data: bytes) -> tuple[int, int] | None:
    at = data.find(_SOC_SIZ)  # at 0 in a bare codestream; inside the boxes of a JP2 file
    if at < 0 or len(data) < at + 4 + 2 + 2 + 16:
        return None
    siz = at + 4 + 2 + 2  # past SOC, SIZ, Lsiz, Rsiz
    x, y, x0, y0 = (int.from_bytes(data[siz + 4 * i : siz + 4 * i + 4], "big") for i in range(4))
    return (y - y0, x - x0)


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    if not data.startswith(b"\xff\xd8"):
        return None
    pos = 2
    while pos + 4 <= len(data):
        if data[pos] != 0xFF:
            return None
        marker = data[pos + 1]
        if marker == 0xFF:  # fill byte
            pos += 1
            continue
        if marker in _STANDALONE:
            pos += 2
            continue
        length = int.from_bytes(data[pos + 2 : pos + 4], "big")
        if marker in _SOF_MARKERS:
            if pos + 9 > len(data):
                return None
            rows = int.from_bytes(data[pos + 5 : pos + 7], "big")
            cols = int.from_bytes(data[pos + 7 : pos + 9], "big")
            return (rows, cols)
        if marker == 0xDA or length < 2:  # scan data before any frame header: malformed
            return None
        pos += 2 + length
    return None
