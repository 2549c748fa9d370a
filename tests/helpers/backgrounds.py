"""A small synthetic "real" CT series for the ``--background`` tests: a body in air, written as a
scanner writes one (12-bit unsigned storage at intercept -1024, one file per slice), with no
needle in it; and a needle rendered into one of the real crops of ``tests/data/realct``."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path

import pydicom
from pydicom.dataset import Dataset

from needlect.io.pixels import load_volume
from needlect.synth.background import read_background
from needlect.synth.background_study import write_background_study
from needlect.synth.background_sweep import BackgroundPlan, BackgroundScan
from needlect.synth.dicom_writer import DicomWriteOptions, write_ct_series
from needlect.synth.phantom import Needle, body_clutter
from needlect.synth.render import RenderOptions, render_volume
from needlect.synth.scan_geometry import ScanGeometry
from needlect.volume import CTVolume, SeriesIdentity

#: 96 x 96 pixels of 1.6 mm (a 154 mm field of view), 16 slices of 3 mm every 3 mm
BACKGROUND_GEOMETRY = ScanGeometry(
    rows=96,
    cols=96,
    pixel_mm=(1.6, 1.6),
    slice_thickness_mm=3.0,
    slice_spacing_mm=3.0,
    n_slices=16,
    z_start_mm=-22.5,
    center_xy_mm=(0.0, 0.0),
)
#: the body's top lies at y = -10 mm at its centre (x = 0), 66 mm of air above it in view
BODY_TOP_Y_MM = -10.0
BODY_HALF_WIDTH_MM = 60.0


def write_background_series(folder: Path, *, seed: int = 5) -> Path:
    """Writes the series (a torso 120 mm wide under 66 mm of air, spine and ribs, 15 HU noise)
    into ``folder`` and returns it."""
    half_height = 45.0
    body = body_clutter(
        (0.0, BODY_TOP_Y_MM + half_height),
        BODY_HALF_WIDTH_MM,
        half_height,
        fat_mm=8.0,
        bed=False,
    )
    identity = SeriesIdentity(
        series_uid="1.2.826.0.1.3680043.8.498.1001",
        series_number=3,
        frame_of_reference_uid="1.2.826.0.1.3680043.8.498.1002",
        folder=str(folder),
        description="synthetic background",
    )
    volume = render_volume(
        BACKGROUND_GEOMETRY, (), body, RenderOptions(noise_hu=15.0, seed=seed), identity
    )
    options = DicomWriteOptions(
        series_number=3,
        series_uid=identity.series_uid,
        study_uid="1.2.826.0.1.3680043.8.498.1003",
        frame_of_reference_uid=identity.frame_of_reference_uid,
        series_description="synthetic background",
        seed=seed,
        storage="uint16",
        bits_stored=12,
    )
    write_ct_series(volume, folder, options)
    return folder


def restack_tilted(
    series: Path,
    along_mm: Sequence[float],
    thickness_mm: Sequence[float],
    tilt_rad: float,
    edit: Callable[[Dataset], None] | None = None,
) -> Path:
    """The series' slices (in order of z) moved to ``along_mm`` along the normal of a stack
    tilted by ``tilt_rad`` about x, each with its ``thickness_mm``; ``edit`` may change each
    slice's dataset (its pixels) after it is moved, before it is saved."""
    files = sorted(
        series.iterdir(),
        key=lambda f: float(pydicom.dcmread(f, stop_before_pixels=True).ImagePositionPatient[2]),
    )
    s, c = math.sin(tilt_rad), math.cos(tilt_rad)
    x0, y0, _ = (float(v) for v in pydicom.dcmread(files[0]).ImagePositionPatient)
    for f, p, t in zip(files, along_mm, thickness_mm, strict=True):
        ds = pydicom.dcmread(f)
        z = (p - s * y0) / c
        ds.ImagePositionPatient = [x0, y0, z]
        ds.ImageOrientationPatient = [1.0, 0.0, 0.0, 0.0, c, -s]
        ds.SliceThickness = t
        ds.SliceLocation = z
        if edit is not None:
            edit(ds)
        ds.save_as(f)
    return series


def needle_in_crop(crop: Path, needle: Needle, out: Path) -> CTVolume:
    """``needle`` rendered into the real series ``crop`` (a folder of ``tests/data/realct``) by
    the background writer, as one scan written to ``out``, read back: its truth is the needle."""
    plan = BackgroundPlan(
        scans=(BackgroundScan("scan_00", needle, {"y_w_mm": 0.0}, {"y_w_mm": 0.0}),),
        truth={"theta_r_deg": 0.0},
    )
    write_background_study(read_background(crop), plan, out)
    return load_volume(out / "scan_00")
