"""A pydicom decoder plugin for the JPEG syntaxes no other permissively licensed decoder reads
safely: JPEG Extended (process 2 and 4, 12-bit samples) and JPEG Lossless (process 14, with
and without selection value 1), through imagecodecs' libjpeg-turbo (3.x reads 12-bit and
lossless JPEG; BSD licences).

GDCM, which pydicom would otherwise use for these, refuses 12-bit JPEG Extended, and on corrupt
JPEG Lossless data it can abort the whole process (an uncaught C++ exception: see
docs/hardening.md); libjpeg-turbo reports corrupt data as an exception.

:mod:`needlect.io.pixels` registers this module with pydicom (label :data:`PLUGIN`) before it
decodes a compressed file; pydicom then turns the returned frame into an array as for its own
plugins (the pixel representation, the unused high bits).  This module is not meant to be used
directly.
"""

from __future__ import annotations

from typing import Any

from pydicom import uid

#: the label the plugin is registered under
PLUGIN = "needlect-imagecodecs"

#: the syntaxes it decodes (pydicom's plugin interface)
DECODER_DEPENDENCIES = {
    uid.JPEGExtended12Bit: ("numpy", "imagecodecs>=2024.1"),
    uid.JPEGLossless: ("numpy", "imagecodecs>=2024.1"),
    uid.JPEGLosslessSV1: ("numpy", "imagecodecs>=2024.1"),
}


def is_available(transfer_syntax: str) -> bool:
    """Whether imagecodecs is installed with a libjpeg-turbo that reads ``transfer_syntax``
    (pydicom's plugin interface)."""
    if transfer_syntax not in DECODER_DEPENDENCIES:
        return False
    try:
        import imagecodecs
    except ImportError:
        return False
    # a libjpeg-turbo built for every sample precision (8, 12 and 16 bits: 3.x)
    return bool(imagecodecs.JPEG8.available and getattr(imagecodecs.JPEG8, "all_precisions", False))


def _decode_frame(src: bytes, runner: Any) -> bytes:
    """One frame's JPEG codestream ``src`` decoded to its samples' bytes, little endian
    (pydicom's plugin interface)."""
    import imagecodecs

    arr = imagecodecs.jpeg8_decode(src)
    runner.set_option("bits_allocated", 8 if arr.dtype.itemsize == 1 else 16)
    if arr.ndim == 3:  # colour: the samples of a pixel are interleaved
        runner.set_option("planar_configuration", 0)
    return arr.astype(arr.dtype.newbyteorder("<"), copy=False).tobytes()
