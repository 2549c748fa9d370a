"""Bone beside a needle, across the slices from it but outside its slice profile, on a
gantry-tilted 4 mm stack (as the skull base beside a needle in the GE head of
``../shared/realct``): a block of 1000 HU, 6.5-9.5 mm from the needle's axis along z, over the
12 mm before its tip.  No slice that holds the block sees the needle; the tube the axis is
fitted in must not sum it into the needle's sections.  The needle is rendered into a synthetic
series (``needlect.synth.background``), so its truth is known."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pydicom
import pytest

from needlect.detect import measure_needle
from needlect.io.pixels import load_volume
from needlect.synth.background import read_background
from needlect.synth.background_study import write_background_study
from needlect.synth.background_sweep import BackgroundPlan, BackgroundScan
from needlect.synth.phantom import Needle
from tests.helpers.backgrounds import restack_tilted, write_background_series

TILT = math.radians(18.5)
BONE_HU = 1000.0


def _tilted_with_bone(folder: Path, tip: np.ndarray, dz_mm: tuple[float, float]) -> Path:
    """The background series re-stacked as 4 mm slices every 4 mm tilted by ``TILT`` about x,
    with bone wherever a pixel lies ``dz_mm`` (from, to) along z from ``tip``, within 4 mm of it
    in x and from 12 mm before it to 2 mm past it along the needle (y)."""
    s, c = math.sin(TILT), math.cos(TILT)

    def add_bone(ds: pydicom.Dataset) -> None:
        x0, y0, z0 = (float(v) for v in ds.ImagePositionPatient)
        stored = ds.pixel_array.astype(np.int32)
        dr, dc = (float(v) for v in ds.PixelSpacing)
        col, row = np.meshgrid(np.arange(stored.shape[1]), np.arange(stored.shape[0]))
        x, y, z = x0 + col * dc, y0 + row * dr * c, z0 - row * dr * s
        bone = (
            (np.abs(x - tip[0]) < 4.0)
            & (z - tip[2] > dz_mm[0])
            & (z - tip[2] < dz_mm[1])
            & (y > tip[1] - 12.0)
            & (y < tip[1] + 2.0)
        )
        stored[bone] = int(BONE_HU - float(ds.RescaleIntercept))
        ds.PixelData = stored.astype(np.uint16).tobytes()

    along = [4.0 * k - 20.0 for k in range(16)]
    return restack_tilted(write_background_series(folder), along, [4.0] * 16, TILT, add_bone)


@pytest.mark.parametrize("dz_mm", [(-9.5, -6.5), (6.5, 9.5)])
def test_bone_across_the_slices_does_not_pull_the_axis(
    tmp_path: Path, dz_mm: tuple[float, float]
) -> None:
    """A tube reaching 1.5 slice thicknesses across the slices summed the block below the needle
    into its sections: the depth came out 0.77 mm off and the axis 3.4° turned, without a
    word.  The tube reaches as far as the needle's slice profile (see ``TUBE_SLICE_WIDTHS``)."""
    needle = Needle((0.0, 25.0, 2.0), (0.0, -40.0, 2.0))
    series = _tilted_with_bone(tmp_path / "series", np.asarray(needle.tip_mm), dz_mm)
    plan = BackgroundPlan(
        scans=(BackgroundScan("scan_00", needle, {"y_w_mm": 0.0}, {"y_w_mm": 0.0}),),
        truth={"theta_r_deg": 0.0},
    )
    write_background_study(read_background(series), plan, tmp_path / "study")
    m = measure_needle(load_volume(tmp_path / "study" / "scan_00"), needle.direction)
    mid_z = 0.5 * (needle.tip_mm[2] + needle.root_mm[2])
    turned = math.degrees(math.acos(min(1.0, float(m.direction @ needle.direction))))
    assert abs(m.z_ct_mm - mid_z) < 0.15, m.warnings
    assert turned < 0.6, m.warnings
