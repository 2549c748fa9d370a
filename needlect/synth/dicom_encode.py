"""The transfer syntaxes the synthetic DICOM writer produces
(:data:`SUPPORTED_TRANSFER_SYNTAXES`), whether an installed encoder produces one
(:func:`check_encoder`), and a slice's stored integers encoded as its pixel data in one
(:func:`set_pixels`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from pydicom.dataset import Dataset
from pydicom.uid import UID

from needlect.errors import InvalidInputError

EXPLICIT_VR_LITTLE_ENDIAN = "1.2.840.10008.1.2.1"
DEFLATED_EXPLICIT_VR_LITTLE_ENDIAN = "1.2.840.10008.1.2.1.99"
RLE_LOSSLESS = "1.2.840.10008.1.2.5"
JPEG_LS_LOSSLESS = "1.2.840.10008.1.2.4.80"
JPEG_2000_LOSSLESS = "1.2.840.10008.1.2.4.90"
JPEG_LOSSLESS_SV1 = "1.2.840.10008.1.2.4.70"
JPEG_LOSSLESS = "1.2.840.10008.1.2.4.57"
JPEG_EXTENDED_12BIT = "1.2.840.10008.1.2.4.51"
HTJ2K_LOSSLESS = "1.2.840.10008.1.2.4.201"
#: High-Throughput JPEG 2000 "lossless or lossy", written lossy (irreversible wavelet at
#: OpenJPH's default quantisation: within a few HU of the truth on the phantom)
HTJ2K = "1.2.840.10008.1.2.4.203"
#: written through imagecodecs' libjpeg-turbo (pydicom has no encoder for them): JPEG Lossless
#: with selection value 1, JPEG Lossless with this predictor (any of 1-7 is allowed; 6 uses
#: all three neighbours), and JPEG Extended, lossy, 12-bit samples at this quality
JPEG_LOSSLESS_PREDICTOR = 6
JPEG_EXTENDED_QUALITY = 95
#: High-Throughput JPEG 2000 (lossless only) is written through imagecodecs' OpenJPH; pydicom
#: reads it through pylibjpeg-openjpeg, another codec library
_IMAGECODECS_SYNTAXES = (
    JPEG_LOSSLESS_SV1,
    JPEG_LOSSLESS,
    JPEG_EXTENDED_12BIT,
    HTJ2K_LOSSLESS,
    HTJ2K,
)

#: Transfer syntaxes :func:`~needlect.synth.dicom_writer.write_ct_series` can produce
#: (uncompressed, deflated, and the lossless encoders pydicom ships or finds through its
#: plugins).
SUPPORTED_TRANSFER_SYNTAXES: tuple[str, ...] = (
    EXPLICIT_VR_LITTLE_ENDIAN,
    DEFLATED_EXPLICIT_VR_LITTLE_ENDIAN,
    RLE_LOSSLESS,
    JPEG_LS_LOSSLESS,
    JPEG_2000_LOSSLESS,
    JPEG_LOSSLESS_SV1,
    JPEG_LOSSLESS,
    JPEG_EXTENDED_12BIT,
    HTJ2K_LOSSLESS,
    HTJ2K,
)


def check_encoder(ts: UID) -> None:
    from pydicom.pixels import get_encoder

    if ts in (HTJ2K_LOSSLESS, HTJ2K):
        import imagecodecs

        if not imagecodecs.HTJ2K.available:
            raise InvalidInputError(f"writing transfer syntax {ts} needs imagecodecs with OpenJPH")
        return
    if ts in _IMAGECODECS_SYNTAXES:
        from needlect.io.jpeg_decoder import is_available

        # the library that reads them writes them
        if not is_available(ts):
            raise InvalidInputError(
                f"writing transfer syntax {ts} needs imagecodecs with a libjpeg-turbo for "
                "12- and 16-bit samples (3.x)"
            )
        return
    try:
        encoder = get_encoder(ts)
    except (NotImplementedError, ValueError) as exc:
        raise InvalidInputError(f"no pydicom encoder for transfer syntax {ts}: {exc}") from exc
    if not encoder.is_available:
        missing = "; ".join(encoder.missing_dependencies)
        raise InvalidInputError(
            f"the encoder for transfer syntax {ts} is not available ({missing})"
        )


def set_pixels(ds: Dataset, stored: NDArray[np.int16] | NDArray[np.uint16], ts: UID) -> None:
    d = ds
    if ts in _IMAGECODECS_SYNTAXES:
        import imagecodecs
        from pydicom.encaps import encapsulate

        if ts in (HTJ2K_LOSSLESS, HTJ2K):
            # signed samples are coded as signed (the codestream's sign matches the header's
            # PixelRepresentation); reversibly (lossless) for .201, irreversibly for .203
            lossless = ts == HTJ2K_LOSSLESS
            frame = imagecodecs.htj2k_encode(np.ascontiguousarray(stored), reversible=lossless)
            if not lossless:
                d.LossyImageCompression = "01"
        else:
            # JPEG codes the samples' bit patterns in BitsStored bits (a signed image's two's
            # complement in 12 bits, as a 12-bit scanner writes it, or in 16)
            bits = int(ds.BitsStored)
            samples = np.ascontiguousarray(stored).view(np.uint16) & np.uint16((1 << bits) - 1)
            if ts in (JPEG_LOSSLESS_SV1, JPEG_LOSSLESS):
                predictor = 1 if ts == JPEG_LOSSLESS_SV1 else JPEG_LOSSLESS_PREDICTOR
                frame = imagecodecs.jpeg8_encode(
                    samples, lossless=True, predictor=predictor, bitspersample=bits
                )
            else:
                frame = imagecodecs.jpeg8_encode(
                    samples, level=JPEG_EXTENDED_QUALITY, bitspersample=12
                )
                d.LossyImageCompression = "01"
        d.PixelData = encapsulate([bytes(frame)])
        d["PixelData"].VR = "OB"
        d["PixelData"].is_undefined_length = True
        d.file_meta.TransferSyntaxUID = ts
        return
    if ts.is_compressed:
        d.PixelData = stored.tobytes()
        d.compress(ts, stored, generate_instance_uid=False)
    else:
        d.PixelData = np.ascontiguousarray(stored).astype(stored.dtype.newbyteorder("<")).tobytes()
