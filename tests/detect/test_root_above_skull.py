"""A root in the air above a skull on tilted 2.5 mm slices: real pixels (a crop of the Philips
head phantom's 2.5 mm +16.5° tilted series of ``../shared/realct``, ``tests/data/realct``) with
the needle of a ``benchmarks/realbg.py --random 8`` sweep's scan rendered in by the background
writer, so its truth is known.

The needle (20 G) reaches 5.5 mm above the scalp.  Inside, in the skull, its brightest value is
the scanner's clip; in the air it is the needle's own, a third lower, and at its root its
partial-volume edge keeps the brightest value under half of the clip for about a millimetre
while the needle's excess over the air holds.  That is what bone past a tip looks like beside
the air (a stretch that keeps its excess only because the background fell), and the root was
moved 1.5 mm into the needle; bone runs on for millimetres, the needle's own edge does not."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from needlect.detect import measure_needle
from needlect.io.pixels import load_volume
from needlect.synth.phantom import Needle
from tests.helpers.backgrounds import needle_in_crop

CROP = Path(__file__).parents[1] / "data" / "realct" / "philips-head-tilt16.5-root-crop"
#: the sweep's scan: straight down (+y), 20 G, its root in the air, 5.5 mm above the scalp
NEEDLE = Needle((-21.811, 92.121, 755.291), (-21.811, 9.625, 755.291), diameter_mm=0.908)
SCALP_Y_MM = 15.157


def test_the_crop_holds_air_at_the_root_and_the_skull_inside() -> None:
    vol = load_volume(CROP)
    inv = np.linalg.inv(vol.patient_from_voxel)

    def hu_at(y_mm: float) -> float:
        ijk = inv @ np.array([NEEDLE.root[0], y_mm, NEEDLE.root[2], 1.0])
        k, r, c = (int(np.rint(v)) for v in ijk[:3])
        return float(vol.hu[k, r, c])

    assert hu_at(NEEDLE.root[1]) < -900.0 and hu_at(SCALP_Y_MM - 2.0) < -900.0
    assert max(hu_at(y) for y in np.arange(SCALP_Y_MM + 4.0, SCALP_Y_MM + 12.0, 0.5)) > 500.0


def test_a_root_in_the_air_above_a_skull_stays_where_it_is(tmp_path: Path) -> None:
    vol = needle_in_crop(CROP, NEEDLE, tmp_path / "study")
    m = measure_needle(vol, NEEDLE.direction, needle_diameter_mm=NEEDLE.diameter_mm)
    along = float((m.root_mm - NEEDLE.root) @ NEEDLE.direction)
    assert abs(along) < 0.5, (along, m.warnings)
    assert not m.root_at_edge
