"""Deflated Explicit VR Little Endian files (``1.2.840.10008.1.2.1.99``), inflated with a bound.

pydicom inflates a deflated file's dataset in one ``zlib.decompress``: a file of a few megabytes
can inflate to gigabytes (a decompression bomb) before anything can look at its header.  Here
the dataset is inflated as a stream (``zlib.decompressobj`` with ``max_length``), a megabyte at
a time, and given up as soon as more comes out than is allowed; only what is kept is held.

:func:`read_deflated` reads a header from the first :data:`HEADER_BYTES` inflated bytes and
then, without keeping them, counts the rest against a bound the caller derives from that
header (its pixels and a header's allowance, :data:`needlect.limits.MAX_DICOM_HEADER_BYTES`);
or reads the whole dataset when it inflates to at most a given size.  Either way more than the
bound raises :class:`InflateLimitError` and nothing beyond the bound (and a chunk) is inflated.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable
from typing import Any, BinaryIO, cast

from needlect.limits import MAX_DICOM_HEADER_BYTES

DEFLATED = "1.2.840.10008.1.2.1.99"
#: Compressed bytes read, and inflated bytes produced, per step.
CHUNK_BYTES = 1 << 20
#: Inflated bytes a header (everything before Pixel Data) may take.
HEADER_BYTES = MAX_DICOM_HEADER_BYTES


class InflateLimitError(Exception):
    """A deflated dataset inflates to more than it may (the message says how much)."""


class BoundedInflater:
    """The inflated bytes of the raw deflate stream that starts at ``fp``'s position."""

    def __init__(self, fp: BinaryIO) -> None:
        self._fp = fp
        self._d = zlib.decompressobj(-zlib.MAX_WBITS)
        self._tail = b""
        #: inflated bytes produced so far
        self.total = 0

    def _step(self, max_length: int) -> bytes:
        if not self._tail:
            self._tail = self._fp.read(CHUNK_BYTES)
            if not self._tail:  # as zlib.decompress says of a stream cut short
                raise zlib.error("incomplete or truncated stream")
        piece = self._d.decompress(self._tail, max_length)
        self._tail = self._d.unconsumed_tail
        self.total += len(piece)
        return piece

    def read(self, n: int) -> bytes:
        """Up to ``n`` more inflated bytes (fewer at the stream's end)."""
        parts: list[bytes] = []
        got = 0
        while got < n and not self._d.eof:
            piece = self._step(min(n - got, CHUNK_BYTES))
            parts.append(piece)
            got += len(piece)
        return b"".join(parts)

    def count_to_end(self, limit: int) -> int:
        """Inflate the rest without keeping it; the total, or :class:`InflateLimitError` as
        soon as it passes ``limit`` (from :func:`limit_bytes`)."""
        while not self._d.eof:
            self._step(CHUNK_BYTES)
            if self.total > limit:
                raise InflateLimitError(limit_message(limit))
        return self.total


def _dataset(
    data: bytes, preamble: Any, file_meta: Any, name: str, *, stop_before_pixels: bool
) -> Any:
    """The FileDataset pydicom's ``dcmread`` makes of a deflated file whose dataset inflated to
    ``data`` (as in ``pydicom.filereader.read_partial``)."""
    from pydicom.dataset import FileDataset
    from pydicom.filebase import DicomBytesIO
    from pydicom.filereader import _at_pixel_data, read_dataset

    buffer = DicomBytesIO(data)
    buffer.name = name
    dataset = read_dataset(
        cast(BinaryIO, buffer),
        False,
        True,
        stop_when=_at_pixel_data if stop_before_pixels else None,
    )
    ds = FileDataset(name, dataset, preamble, file_meta, False, True)
    ds.set_original_encoding(False, True, dataset._character_set)
    return ds


def read_deflated(
    fp: BinaryIO,
    name: str,
    *,
    header_limit: Callable[[Any], int | None] | None = None,
    limit: int | None = None,
) -> tuple[Any, int] | None:
    """Read the deflated DICOM file open as ``fp`` (at its start) like ``dcmread``, bounded.

    With ``header_limit`` only the header is read (``stop_before_pixels``), from the first
    :data:`HEADER_BYTES` inflated bytes; ``header_limit(ds)`` then gives the most the whole
    dataset may inflate to (None: do not look further), and the rest is counted against it.
    With ``limit`` the whole dataset is read when it inflates to at most ``limit`` bytes.

    Returns ``(dataset, inflated bytes counted)``, or None when the file is not deflated (read
    it with ``dcmread``; ``fp`` is back at its start).  Raises :class:`InflateLimitError` past
    the bound, and what ``dcmread`` raises on a malformed file.
    """
    from pydicom.filereader import _read_file_meta_info, read_preamble

    preamble = read_preamble(fp, False)
    file_meta = _read_file_meta_info(fp)
    if str(file_meta.get("TransferSyntaxUID", "")) != DEFLATED:
        fp.seek(0)
        return None
    inflater = BoundedInflater(fp)
    if header_limit is not None:
        head = inflater.read(HEADER_BYTES)
        ds = _dataset(head, preamble, file_meta, name, stop_before_pixels=True)
        bound = header_limit(ds)
        if bound is not None:
            inflater.count_to_end(bound)
        return ds, inflater.total
    assert limit is not None
    data = inflater.read(limit + 1)
    if len(data) > limit:
        raise InflateLimitError(limit_message(limit))
    return _dataset(data, preamble, file_meta, name, stop_before_pixels=False), inflater.total


def limit_bytes(pixel_bytes: int) -> int:
    """The most a deflated dataset with ``pixel_bytes`` of pixels may inflate to."""
    return pixel_bytes + MAX_DICOM_HEADER_BYTES


def limit_message(bound: int) -> str:
    """What a dataset inflating past ``bound`` (from :func:`limit_bytes`) is told."""
    pixels = bound - MAX_DICOM_HEADER_BYTES
    return (
        f"its deflated dataset inflates to more than {bound / 2**20:.1f} MiB, the "
        f"{pixels / 2**20:.3g} MiB of pixels its header claims and the limit of "
        f"{MAX_DICOM_HEADER_BYTES / 2**20:.0f} MiB of header"
    )
