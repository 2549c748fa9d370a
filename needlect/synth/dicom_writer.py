"""Write a :class:`~needlect.volume.CTVolume` as a real DICOM CT Image Storage series.

The files carry every geometry tag a loader needs (ImagePositionPatient per slice,
ImageOrientationPatient, PixelSpacing, SliceThickness, SpacingBetweenSlices, SliceLocation and
GantryDetectorTilt when the stack is sheared), HU quantised with RescaleSlope/RescaleIntercept and
clipped to the storable range, and patient/study/series identity.  Output is deterministic for a
given :attr:`DicomWriteOptions.seed`: UIDs, InstanceNumber shuffling and file names all derive
from it.

Storage conventions
-------------------
* ``storage="int16"``: signed pixels (PixelRepresentation 1), RescaleIntercept 0.
* ``storage="uint16"``: unsigned pixels (PixelRepresentation 0), RescaleIntercept -1024.
* ``bits_stored`` 12 limits the stored range like a 12-bit scanner: unsigned 0..4095
  (-1024..3071 HU at slope 1), signed -2048..2047.
* With ``pixel_padding_value`` set, pixels outside the circular field of view (the disc
  inscribed in the image) hold that value; tissue values never take the padding value.

HU round-trip through the loader within ``0.5 * rescale_slope`` wherever the value was storable.

The transfer syntaxes and the pixel data's encoding are in :mod:`needlect.synth.dicom_encode`.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.uid import PYDICOM_IMPLEMENTATION_UID, UID

from needlect.errors import InvalidInputError
from needlect.synth.dicom_encode import (
    EXPLICIT_VR_LITTLE_ENDIAN,
    JPEG_2000_LOSSLESS,
    JPEG_EXTENDED_12BIT,
    SUPPORTED_TRANSFER_SYNTAXES,
    check_encoder,
    set_pixels,
)
from needlect.volume import CTVolume

CT_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.2"

_UID_PREFIX = "1.2.826.0.1.3680043.8.498."  # pydicom's root, as generate_uid uses by default


@dataclass(frozen=True)
class DicomWriteOptions:
    """How :func:`write_ct_series` encodes a volume.

    Attributes
    ----------
    series_number:
        SeriesNumber.  Also mixed into the generated series UID and file names, so several series
        written with the same seed into one flat folder never collide.
    series_uid, study_uid, frame_of_reference_uid:
        UIDs; generated deterministically from ``seed`` when ``None``.  The generated study UID
        and frame of reference depend on ``seed`` only (series written with the same seed share
        a study); the series UID also depends on ``series_number``.
    series_description:
        SeriesDescription.
    seed:
        drives the UIDs, the InstanceNumber shuffle and the random file names.
    shuffle_instance_numbers:
        when True, InstanceNumber is a random permutation unrelated to slice order.
    file_names:
        ``"random"``: 16 random hex digits, no extension; ``"sequential"``: ``IM00001`` ... in
        slice order.
    storage:
        ``"int16"`` (signed, intercept 0) or ``"uint16"`` (unsigned, intercept -1024).
    bits_stored:
        12 or 16.
    rescale_slope:
        RescaleSlope (> 0); stored = round((HU - intercept) / slope).
    pixel_padding_value:
        when set, PixelPaddingValue written and used outside the circular field of view.
    transfer_syntax:
        one of :data:`SUPPORTED_TRANSFER_SYNTAXES`.
    acquisition_date:
        when set (a DICOM date, ``YYYYMMDD``), written as AcquisitionDate and as the StudyDate,
        SeriesDate and ContentDate; else those three are 20240101 and AcquisitionDate absent.
    """

    series_number: int = 1
    series_uid: str | None = None
    study_uid: str | None = None
    frame_of_reference_uid: str | None = None
    series_description: str = "needlect phantom"
    seed: int = 0
    shuffle_instance_numbers: bool = True
    file_names: Literal["random", "sequential"] = "random"
    storage: Literal["int16", "uint16"] = "int16"
    bits_stored: int = 16
    rescale_slope: float = 1.0
    pixel_padding_value: int | None = None
    transfer_syntax: str = EXPLICIT_VR_LITTLE_ENDIAN
    acquisition_date: str | None = None


def _uid(*parts: object) -> str:
    """A deterministic UID from ``parts`` (same scheme as pydicom's ``generate_uid``)."""
    from pydicom.uid import generate_uid

    return str(generate_uid(prefix=_UID_PREFIX, entropy_srcs=["needlect", *map(str, parts)]))


def _stored_range(storage: str, bits_stored: int) -> tuple[int, int]:
    if storage == "int16":
        return -(2 ** (bits_stored - 1)), 2 ** (bits_stored - 1) - 1
    return 0, 2**bits_stored - 1


def _validate(options: DicomWriteOptions) -> None:
    if options.storage not in ("int16", "uint16"):
        raise InvalidInputError(
            f"DicomWriteOptions.storage must be 'int16' or 'uint16', got {options.storage!r}"
        )
    if options.bits_stored not in (12, 16):
        raise InvalidInputError(
            f"DicomWriteOptions.bits_stored must be 12 or 16, got {options.bits_stored!r}"
        )
    if not (np.isfinite(options.rescale_slope) and options.rescale_slope > 0):
        raise InvalidInputError(
            f"DicomWriteOptions.rescale_slope must be a positive number, "
            f"got {options.rescale_slope!r}"
        )
    if options.file_names not in ("random", "sequential"):
        raise InvalidInputError(
            "DicomWriteOptions.file_names must be 'random' or 'sequential', "
            f"got {options.file_names!r}"
        )
    if options.transfer_syntax not in SUPPORTED_TRANSFER_SYNTAXES:
        raise InvalidInputError(
            f"DicomWriteOptions.transfer_syntax {options.transfer_syntax!r} cannot be written; "
            f"supported: {', '.join(SUPPORTED_TRANSFER_SYNTAXES)}"
        )
    if options.transfer_syntax == JPEG_EXTENDED_12BIT and (
        options.storage != "uint16" or options.bits_stored != 12
    ):
        raise InvalidInputError(
            "JPEG Extended (1.2.840.10008.1.2.4.51) holds 12-bit unsigned samples: "
            "DicomWriteOptions.storage must be 'uint16' and bits_stored 12, got "
            f"{options.storage!r} and {options.bits_stored}"
        )
    if options.acquisition_date is not None and not _is_dicom_date(options.acquisition_date):
        raise InvalidInputError(
            "DicomWriteOptions.acquisition_date must be a DICOM date YYYYMMDD, "
            f"got {options.acquisition_date!r}"
        )
    if options.pixel_padding_value is not None:
        lo, hi = _stored_range(options.storage, options.bits_stored)
        if not lo <= int(options.pixel_padding_value) <= hi:
            raise InvalidInputError(
                f"DicomWriteOptions.pixel_padding_value {options.pixel_padding_value} does not "
                f"fit {options.storage} storage with {options.bits_stored} bits stored "
                f"({lo}..{hi})"
            )


def _is_dicom_date(text: str) -> bool:
    """Whether ``text`` is a DICOM DA value as written today: ``YYYYMMDD``, a calendar date."""
    from needlect.io.headers import dicom_date

    return len(text) == 8 and text.isdigit() and dicom_date(text) is not None


def _quantise(
    hu: NDArray[np.float32], options: DicomWriteOptions, intercept: float
) -> NDArray[np.int16] | NDArray[np.uint16]:
    """HU slice -> stored integers, clipped to the storable range (never the padding value)."""
    lo, hi = _stored_range(options.storage, options.bits_stored)
    pad = options.pixel_padding_value
    if pad is not None:
        # keep tissue off the padding value when it sits at an end of the range
        if pad == lo:
            lo += 1
        elif pad == hi:
            hi -= 1
    stored = np.rint((hu.astype(np.float64) - intercept) / options.rescale_slope)
    stored = np.clip(np.nan_to_num(stored, nan=float(lo)), lo, hi)
    if pad is not None and lo <= pad <= hi:
        # a tissue value equal to the padding value would be masked by readers: nudge it
        stored[stored == pad] = pad + 1 if pad + 1 <= hi else pad - 1
    dtype = np.int16 if options.storage == "int16" else np.uint16
    return stored.astype(dtype)


def _fov_mask(rows: int, cols: int) -> NDArray[np.bool_]:
    """True outside the disc inscribed in the image."""
    r = (np.arange(rows) - (rows - 1) / 2.0)[:, None]
    c = (np.arange(cols) - (cols - 1) / 2.0)[None, :]
    radius = min(rows, cols) / 2.0
    return np.asarray(r * r + c * c > radius * radius)


def _fmt(x: float) -> str:
    """A decimal string (DS) of at most 16 characters."""
    s = f"{x:.6f}".rstrip("0").rstrip(".")
    if s in ("-0", ""):
        s = "0"
    if len(s) > 16:
        s = f"{x:.9g}"
    return s


def _signed_tilt_deg(volume: CTVolume) -> float:
    """Gantry tilt with a sign: positive when the slice step leans along +row_axis."""
    tilt = volume.gantry_tilt_deg
    if tilt < 1e-6:
        return 0.0
    lean = float(volume.slice_step_mm @ volume.row_axis)
    return tilt if lean >= 0 else -tilt


def _file_names(n: int, options: DicomWriteOptions, series_uid: str) -> list[str]:
    if options.file_names == "sequential":
        return [f"IM{i + 1:05d}" for i in range(n)]
    digest = hashlib.sha256(f"{options.seed}|{options.series_number}|{series_uid}".encode())
    rng = np.random.default_rng(int.from_bytes(digest.digest()[:8], "little"))
    names: list[str] = []
    seen: set[str] = set()
    while len(names) < n:
        name = rng.bytes(8).hex()
        if name not in seen:
            seen.add(name)
            names.append(name)
    return names


def _base_dataset(
    *,
    sop_class_uid: str,
    sop_instance_uid: str,
    study_uid: str,
    series_uid: str,
    frame_uid: str,
    series_number: int,
    description: str,
    transfer_syntax: str,
    acquisition_date: str | None = None,
) -> Dataset:
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = UID(sop_class_uid)
    meta.MediaStorageSOPInstanceUID = UID(sop_instance_uid)
    meta.TransferSyntaxUID = UID(transfer_syntax)
    meta.ImplementationClassUID = PYDICOM_IMPLEMENTATION_UID
    meta.ImplementationVersionName = "NEEDLECT"

    ds = Dataset()
    ds.file_meta = meta
    ds.SpecificCharacterSet = "ISO_IR 100"
    ds.SOPClassUID = sop_class_uid
    ds.SOPInstanceUID = sop_instance_uid
    ds.StudyDate = ds.SeriesDate = ds.ContentDate = acquisition_date or "20240101"
    ds.StudyTime = ds.SeriesTime = ds.ContentTime = "120000"
    ds.AccessionNumber = ""
    ds.Modality = "CT"
    ds.Manufacturer = "needlect"
    ds.ManufacturerModelName = "synthetic phantom"
    ds.ReferringPhysicianName = ""
    ds.SeriesDescription = description
    ds.PatientName = "needlect^phantom"
    ds.PatientID = "NEEDLECT-PHANTOM"
    ds.PatientBirthDate = ""
    ds.PatientSex = "O"
    ds.PatientPosition = "HFS"
    ds.StudyInstanceUID = study_uid
    ds.SeriesInstanceUID = series_uid
    ds.StudyID = "1"
    ds.SeriesNumber = series_number
    ds.FrameOfReferenceUID = frame_uid
    ds.PositionReferenceIndicator = ""
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    return ds


@dataclass(frozen=True)
class _SeriesLayout:
    """What every slice of a written series shares or is given in order: the UIDs, the rescale
    intercept, the file names and instance numbers, the slice positions, spacing, thickness and
    gantry tilt as written, the padded pixels outside the field of view (None: no padding) and
    the transfer syntax."""

    study_uid: str
    frame_uid: str
    series_uid: str
    intercept: float
    names: list[str]
    instance_numbers: list[int]
    positions: NDArray[np.float64]
    spacing: float | None
    thickness: float
    tilt_deg: float
    outside: NDArray[np.bool_] | None
    transfer_syntax: UID


def _series_layout(volume: CTVolume, opts: DicomWriteOptions) -> _SeriesLayout:
    """The series' layout (:class:`_SeriesLayout`); InvalidInputError where no installed encoder
    produces the transfer syntax or JPEG 2000 is asked of images under 32x32 pixels."""
    seed = opts.seed
    study_uid = opts.study_uid or _uid("study", seed)
    frame_uid = opts.frame_of_reference_uid or _uid("frame", seed)
    series_uid = opts.series_uid or _uid("series", seed, opts.series_number)
    n, rows, cols = volume.shape
    intercept = 0.0 if opts.storage == "int16" else -1024.0
    names = _file_names(n, opts, series_uid)
    rng = np.random.default_rng([seed, opts.series_number, 7])
    if opts.shuffle_instance_numbers:
        instance_numbers = (rng.permutation(n) + 1).tolist()
    else:
        instance_numbers = list(range(1, n + 1))
    spacing = abs(volume.slice_spacing_mm) if n > 1 else None
    thickness = volume.slice_thickness_mm
    if thickness is None:
        thickness = spacing if spacing else 1.0
    outside = _fov_mask(rows, cols) if opts.pixel_padding_value is not None else None
    ts = UID(opts.transfer_syntax)
    if ts.is_compressed:
        check_encoder(ts)
    if ts == JPEG_2000_LOSSLESS and min(rows, cols) < 32:
        raise InvalidInputError(
            f"JPEG 2000 needs images of at least 32x32 pixels (openjpeg's default 6 "
            f"resolutions), got {rows}x{cols}"
        )
    return _SeriesLayout(
        study_uid,
        frame_uid,
        series_uid,
        intercept,
        names,
        instance_numbers,
        volume.slice_positions_mm,
        spacing,
        thickness,
        _signed_tilt_deg(volume),
        outside,
        ts,
    )


def _slice_dataset(
    volume: CTVolume, i: int, opts: DicomWriteOptions, lay: _SeriesLayout
) -> Dataset:
    """Slice ``i``'s dataset without its pixels: the series' and the slice's headers (its
    place, orientation, sampling, storage and rescale)."""
    _, rows, cols = volume.shape
    compressed = lay.transfer_syntax.is_compressed
    d = _base_dataset(
        sop_class_uid=CT_IMAGE_STORAGE,
        sop_instance_uid=_uid("instance", lay.series_uid, i),
        study_uid=lay.study_uid,
        series_uid=lay.series_uid,
        frame_uid=lay.frame_uid,
        series_number=opts.series_number,
        description=opts.series_description,
        transfer_syntax=EXPLICIT_VR_LITTLE_ENDIAN if compressed else opts.transfer_syntax,
        acquisition_date=opts.acquisition_date,
    )
    d.ImageType = ["ORIGINAL", "PRIMARY", "AXIAL"]
    if opts.acquisition_date is not None:
        d.AcquisitionDate = opts.acquisition_date
    d.AcquisitionNumber = 1
    d.InstanceNumber = lay.instance_numbers[i]
    d.KVP = "120"
    d.ImagePositionPatient = [_fmt(v) for v in volume.slice_origins_mm[i]]
    d.ImageOrientationPatient = [_fmt(v) for v in (*volume.col_axis, *volume.row_axis)]
    d.SliceLocation = _fmt(float(lay.positions[i]))
    d.SliceThickness = _fmt(float(lay.thickness))
    if lay.spacing:
        d.SpacingBetweenSlices = _fmt(lay.spacing)
    if lay.tilt_deg != 0.0:
        d.GantryDetectorTilt = _fmt(lay.tilt_deg)
    d.PixelSpacing = [_fmt(v) for v in volume.pixel_spacing_mm]
    d.Rows = rows
    d.Columns = cols
    d.BitsAllocated = 16
    d.BitsStored = opts.bits_stored
    d.HighBit = opts.bits_stored - 1
    d.PixelRepresentation = 1 if opts.storage == "int16" else 0
    d.RescaleIntercept = _fmt(lay.intercept)
    d.RescaleSlope = _fmt(opts.rescale_slope)
    d.RescaleType = "HU"
    d.WindowCenter = "40"
    d.WindowWidth = "400"
    return d


def write_ct_series(
    volume: CTVolume, folder: str | Path, options: DicomWriteOptions | None = None
) -> list[Path]:
    """Writes ``volume`` as one CT Image Storage file per slice into ``folder``.

    Parameters
    ----------
    volume:
        the volume to write; slice ``i`` goes to ``volume.slice_origins_mm[i]``.
    folder:
        output folder (created if missing).  Files already there are left alone unless a name
        collides (then it is overwritten: the output is deterministic).
    options:
        encoding options; defaults to :class:`DicomWriteOptions()`.

    Returns
    -------
    list of Path
        the written files in slice order.

    Raises
    ------
    InvalidInputError
        for invalid options or a transfer syntax no installed encoder can produce.
    """
    opts = options if options is not None else DicomWriteOptions()
    _validate(opts)
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    lay = _series_layout(volume, opts)
    written: list[Path] = []
    for i in range(volume.shape[0]):
        d = _slice_dataset(volume, i, opts, lay)
        stored = _quantise(volume.hu[i], opts, lay.intercept)
        if lay.outside is not None and opts.pixel_padding_value is not None:
            _set_padding(d, opts)
            stored[lay.outside] = opts.pixel_padding_value
        set_pixels(d, stored, lay.transfer_syntax)
        path = out / lay.names[i]
        d.save_as(path, enforce_file_format=True)
        written.append(path)
    return written


def _set_padding(ds: Dataset, opts: DicomWriteOptions) -> None:
    from pydicom.dataelem import DataElement

    vr = "SS" if opts.storage == "int16" else "US"
    ds[0x00280120] = DataElement(0x00280120, vr, int(opts.pixel_padding_value or 0))


def write_scout(folder: str | Path, like: str | Path, *, name: str | None = None) -> Path:
    """Write a LOCALIZER (scout) image that shares the series of the CT file ``like``.

    The image has ImageType ``ORIGINAL\\PRIMARY\\LOCALIZER``, a coronal orientation (so it
    differs from an axial series' majority) and the series, study and frame of reference UIDs of
    ``like``.  Its file name is ``name`` or a hex name derived from ``like``'s SOPInstanceUID.

    Raises
    ------
    InvalidInputError
        when ``like`` cannot be read as DICOM.
    """
    from pydicom import dcmread
    from pydicom.errors import InvalidDicomError

    src = Path(like)
    try:
        ref = dcmread(src, stop_before_pixels=True)
    except (OSError, InvalidDicomError) as exc:
        raise InvalidInputError(f"{src}: cannot read as DICOM to copy its series ({exc})") from exc
    series_uid = str(ref.SeriesInstanceUID)
    study_uid = str(ref.get("StudyInstanceUID", _uid("study-of", series_uid)))
    frame_uid = str(ref.get("FrameOfReferenceUID", _uid("frame-of", series_uid)))
    sop_uid = _uid("scout", ref.get("SOPInstanceUID", series_uid))
    ds = _base_dataset(
        sop_class_uid=CT_IMAGE_STORAGE,
        sop_instance_uid=sop_uid,
        study_uid=study_uid,
        series_uid=series_uid,
        frame_uid=frame_uid,
        series_number=int(ref.get("SeriesNumber", 1) or 1),
        description=str(ref.get("SeriesDescription", "")),
        transfer_syntax=EXPLICIT_VR_LITTLE_ENDIAN,
    )
    d = ds
    rows, cols = 128, 256
    d.ImageType = ["ORIGINAL", "PRIMARY", "LOCALIZER"]
    d.InstanceNumber = 0
    d.ImagePositionPatient = ["-250", "0", "100"]
    d.ImageOrientationPatient = ["1", "0", "0", "0", "0", "-1"]
    d.PixelSpacing = ["2", "2"]
    d.SliceThickness = "1"
    d.Rows, d.Columns = rows, cols
    d.BitsAllocated = 16
    d.BitsStored = 16
    d.HighBit = 15
    d.PixelRepresentation = 1
    d.RescaleIntercept = "0"
    d.RescaleSlope = "1"
    yy, xx = np.mgrid[0:rows, 0:cols]
    body = ((xx - cols / 2) / (cols * 0.3)) ** 2 + ((yy - rows / 2) / (rows * 0.45)) ** 2 < 1
    img = np.where(body, 40, -1000).astype(np.int16)
    d.PixelData = img.astype("<i2").tobytes()
    fname = name or hashlib.sha256(sop_uid.encode()).hexdigest()[:16]
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    path = out / fname
    d.save_as(path, enforce_file_format=True)
    return path
