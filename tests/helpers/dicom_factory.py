"""Builders for loader tests: truth volumes, and the messy files consoles put beside CT series."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
from pydicom import dcmread
from pydicom.data import get_testdata_file
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.uid import UID, ExplicitVRLittleEndian, generate_uid

from needlect.volume import CTVolume, SeriesIdentity

SECONDARY_CAPTURE = "1.2.840.10008.5.1.4.1.1.7"


def truth_volume(
    n: int = 8,
    rows: int = 32,
    cols: int = 40,
    *,
    step_mm: float = 2.5,
    tilt_deg: float = 0.0,
    spacing_mm: tuple[float, float] = (0.7, 0.8),
    origin_mm: tuple[float, float, float] = (-14.0, -11.0, -30.0),
    seed: int = 0,
) -> CTVolume:
    """A volume whose every slice is recognisable: slice ``i`` is ``100 * i - 900`` HU plus a
    random texture in [-40, 40] HU and one bright voxel at ``(i % rows, 2 * i % cols)``.

    With ``tilt_deg`` the image planes are tilted about the patient x axis while the slice
    origins advance straight along z, as a tilted gantry writes them.
    """
    rng = np.random.default_rng(seed)
    hu = rng.uniform(-40.0, 40.0, (n, rows, cols)) + (100.0 * np.arange(n) - 900.0)[:, None, None]
    for i in range(n):
        hu[i, i % rows, (2 * i) % cols] = 2500.0
    t = np.radians(tilt_deg)
    origins = np.array(origin_mm)[None, :] + np.outer(np.arange(n) * step_mm, [0.0, 0.0, 1.0])
    return CTVolume(
        hu=hu.astype(np.float32),
        slice_origins_mm=origins,
        row_axis=np.array([0.0, np.cos(t), -np.sin(t)]),
        col_axis=np.array([1.0, 0.0, 0.0]),
        pixel_spacing_mm=spacing_mm,
        slice_thickness_mm=step_mm,
        identity=SeriesIdentity("truth"),
    )


def write_junk(folder: Path) -> list[Path]:
    """Non-DICOM files a console export or a user leaves in a folder."""
    folder.mkdir(parents=True, exist_ok=True)
    files = {
        "README.txt": b"exported by the console\n",
        "empty": b"",
        ".DS_Store": b"\x00\x00\x00\x01Bud1" + b"\x00" * 200,
        "noise.bin": np.random.default_rng(1).bytes(4096),
    }
    out = []
    for name, data in files.items():
        p = folder / name
        p.write_bytes(data)
        out.append(p)
    return out


def copy_dicomdir(folder: Path) -> Path:
    """A real DICOMDIR (from pydicom's test data) dropped into ``folder``."""
    src = get_testdata_file("DICOMDIR", download=False)
    assert src is not None
    folder.mkdir(parents=True, exist_ok=True)
    dst = folder / "DICOMDIR"
    shutil.copyfile(src, dst)
    return dst


def write_dose_screenshot(folder: Path, like: Path, name: str = "dose_report") -> Path:
    """A dose-report screenshot: Secondary Capture SOP class with Modality CT, sharing the
    series of ``like`` (as some consoles export it)."""
    ref = dcmread(like, stop_before_pixels=True)
    meta = FileMetaDataset()
    sop_uid = generate_uid(entropy_srcs=["dose", str(ref.SOPInstanceUID)])
    meta.MediaStorageSOPClassUID = UID(SECONDARY_CAPTURE)
    meta.MediaStorageSOPInstanceUID = sop_uid
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = Dataset()
    ds.file_meta = meta
    ds.SOPClassUID = UID(SECONDARY_CAPTURE)
    ds.SOPInstanceUID = sop_uid
    ds.Modality = "CT"
    ds.ImageType = ["DERIVED", "SECONDARY", "OTHER"]
    ds.StudyInstanceUID = ref.StudyInstanceUID
    ds.SeriesInstanceUID = ref.SeriesInstanceUID
    ds.SeriesNumber = ref.SeriesNumber
    ds.InstanceNumber = 999
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.Rows, ds.Columns = 64, 96
    ds.BitsAllocated, ds.BitsStored, ds.HighBit, ds.PixelRepresentation = 8, 8, 7, 0
    ds.PixelData = (np.arange(64 * 96) % 251).astype(np.uint8).tobytes()
    path = folder / name
    ds.save_as(path, enforce_file_format=True)
    return path


def rewrite(path: Path, **changes: object) -> None:
    """Rewrite a DICOM file with some elements changed (``None`` deletes one)."""
    ds = dcmread(path)
    for keyword, value in changes.items():
        if value is None:
            if keyword in ds:
                delattr(ds, keyword)
        else:
            setattr(ds, keyword, value)
    ds.save_as(path, enforce_file_format=True)
