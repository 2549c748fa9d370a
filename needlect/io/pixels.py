"""Decode the pixels of one series into a float32 HU :class:`~needlect.volume.CTVolume`
(:func:`load_series`), or load a volume from a ``.npz`` file or a folder (:func:`load_volume`).

Padding (PixelPaddingValue, PixelPaddingRangeLimit) is masked to air before the per-slice
RescaleSlope/RescaleIntercept is applied.  Uncompressed pixel data is read straight from the
file at the offset found while indexing; compressed transfer syntaxes (JPEG lossless, JPEG-LS,
JPEG 2000, RLE, deflate) go through pydicom's decoders.  A slice whose file is truncated,
corrupt or whose pixel data is shorter than its header says is dropped with a warning naming
the file, and the gap it leaves is reported.  A series of more than
:data:`~needlect.limits.MAX_VOLUME_VOXELS` voxels is refused before anything is allocated.
"""

from __future__ import annotations

import contextlib
import functools
import os
import warnings
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from needlect.errors import DicomError, InvalidInputError
from needlect.io.deflated import InflateLimitError, read_deflated
from needlect.io.deflated import limit_bytes as deflated_limit_bytes
from needlect.io.folder import index_folder
from needlect.io.headers import (
    DEFLATED_EXPLICIT_VR_LITTLE_ENDIAN,
    NATIVE_SYNTAXES,
    PIXEL_TAG_BE,
    PIXEL_TAG_LE,
)
from needlect.io.series import SeriesInfo, assemble
from needlect.io.slices import SliceHeader, slice_name
from needlect.limits import MAX_DICOM_TRAILING_BYTES, MAX_VOLUME_VOXELS
from needlect.volume import CTVolume, SeriesIdentity, volume_from_geometry

_AIR_HU = -1024.0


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
    if h.pixel_offset is None or h.transfer_syntax not in NATIVE_SYNTAXES:
        return None
    explicit, order = NATIVE_SYNTAXES[h.transfer_syntax]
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
        if len(head) < 8 or head[:4] != (PIXEL_TAG_BE if order == ">" else PIXEL_TAG_LE):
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
#: (:mod:`needlect.io.jpeg_decoder`), not GDCM: GDCM refuses 12-bit JPEG Extended, and on corrupt
#: JPEG Lossless data it can abort the whole process (an uncaught C++ exception), which no
#: ``except`` can turn into a dropped slice; it stays a last resort.  RLE goes through pydicom's
#: own decoder: pylibjpeg-rle panics (Rust) on corrupt segments, printing a Rust backtrace (the
#: panic itself is caught in :func:`load_series`).
_SAFE_DECODERS = ("pydicom", "pyjpegls", "pylibjpeg", "needlect-imagecodecs", "pillow")


@functools.cache
def _add_jpeg_plugin() -> None:
    """Register :mod:`needlect.io.jpeg_decoder` with pydicom's decoders for its syntaxes (once)."""
    from pydicom.pixels import get_decoder

    from needlect.io import jpeg_decoder

    for ts in jpeg_decoder.DECODER_DEPENDENCIES:
        with contextlib.suppress(ValueError):  # already there (added by another importer)
            get_decoder(ts).add_plugin(
                jpeg_decoder.PLUGIN, ("needlect.io.jpeg_decoder", "_decode_frame")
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
    before a decoder allocates what the codestream claims (:mod:`needlect.io.codestream`)."""
    if not getattr(getattr(ds, "file_meta", None), "TransferSyntaxUID", None):
        return
    if not ds.file_meta.TransferSyntaxUID.is_encapsulated:
        return
    from pydicom.encaps import generate_frames

    from needlect.io.codestream import codestream_size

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
    value otherwise, as numpy's (tests/io/test_dicom.py)."""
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


def stored_pixels(h: SliceHeader) -> NDArray[Any]:
    """A slice's stored integers as :func:`load_series` reads them, before the rescale: the
    BitsStored low bits (sign-extended for signed data) in the header's allocated type.

    Raises
    ------
    OSError
        when the file cannot be read.
    DicomError
        when its pixels cannot be decoded.
    """
    try:
        raw = _read_native(h)
        if raw is None:
            raw = _read_pydicom(h, {})
    except _BadSlice as exc:
        raise DicomError(f"{h.file}: {exc}") from None
    return _mask_bits(np.asarray(raw), h)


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
            problems.append(f"dropped slice {slice_name(h)}: {exc}")
            continue
        except BaseException as exc:  # decoder failures on untrusted data
            # Rust decoders (pylibjpeg-rle) panic with pyo3's PanicException, a BaseException
            if not isinstance(exc, Exception) and type(exc).__name__ != "PanicException":
                raise
            problems.append(
                f"dropped slice {slice_name(h)}: cannot decode pixel data "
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
    geometry = info.geometry
    source = info.files
    if len(good) < len(headers):
        kept = [headers[i] for i in good]
        hu = hu[good]
        assembly = assemble(kept)
        # keep the index-time warnings that do not concern geometry, recompute the rest
        warn = [w for w in warn if w.startswith("skipped ")] + problems + assembly.warnings
        # the series' directions, spacing and thickness at the remaining slices' origins
        geometry = replace(geometry, slice_origins_mm=assembly.geometry.slice_origins_mm)
        source = tuple(s.file for s in assembly.slices)
    return volume_from_geometry(
        hu,
        geometry,
        SeriesIdentity(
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
        from needlect.io.npz import load_npz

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
