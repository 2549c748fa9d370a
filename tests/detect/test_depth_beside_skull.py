"""The depth of a clipped needle along 1 mm slices whose skull runs beside it: real pixels (a
crop of the Philips head phantom's 1 mm series of ``../shared/realct``, ``tests/data/realct``)
with the needle of a ``benchmarks/realbg.py --random 8`` sweep's scan rendered in by the
background writer, so its truth is known.

The needle comes down through 70 mm of air into the skull's vertex, whose tables run along the
slices beside it, and ends in the skull's air.  Its core is clipped at 3071 HU, and its
unclipped columns (the weak flanks, under a tenth of its signal) are what its depth may come
from.  Where the skull runs beside it, the bone's edges in those columns weigh several times
what the needle's flanks weigh in the air, 1-2 mm off its depth; the weighted mean of the
flanks' depths put the needle 0.52 mm deep of the truth (0.55 mm in the whole series), where
their robust depth and the whole columns' were within 0.05 mm.  Flanks that disagree so are
not used."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from needlect.detect import measure_needle
from needlect.io.pixels import load_volume
from needlect.synth.phantom import Needle
from tests.helpers.backgrounds import needle_in_crop

SKULL = Path(__file__).parents[1] / "data" / "realct" / "philips-head-bone-1mm-skull-crop"
#: the sweep's scan: straight down (+y), 18 G, from above the crop's top to its tip in the
#: skull's air
NEEDLE = Needle((-25.960, 105.562, 817.792), (-25.960, 1.15, 817.792))


def test_the_crop_holds_the_skull_beside_the_needle_along_the_slices() -> None:
    """The case: bone within a few millimetres of the needle's line, in the slices next to the
    needle's, over a stretch of it, and air above the head."""
    vol = load_volume(SKULL)
    inv = np.linalg.inv(vol.patient_from_voxel)
    hu = np.asarray(vol.hu, dtype=float)
    near = []
    for y in np.arange(5.0, 105.0, 1.0):
        ijk = inv @ np.array([NEEDLE.tip[0], y, NEEDLE.tip[2], 1.0])
        k, r, c = (int(np.rint(v)) for v in ijk[:3])
        block = hu[max(k - 2, 0) : k + 3, r, max(c - 8, 0) : c + 9]
        near.append(float(block.max()))
    near_hu = np.array(near)
    assert np.all(near_hu[:60] < -500.0)  # the air above the head
    assert np.count_nonzero(near_hu > 500.0) >= 10  # the skull beside the needle


def test_a_clipped_needle_beside_the_skull_keeps_its_depth(tmp_path: Path) -> None:
    vol = needle_in_crop(SKULL, NEEDLE, tmp_path / "study")
    m = measure_needle(vol, NEEDLE.direction)
    assert m.saturated_voxels > 100  # clipped, as in the sweep
    assert abs(m.z_ct_mm - NEEDLE.tip[2]) < 0.1, (m.z_ct_mm - NEEDLE.tip[2], m.warnings)
