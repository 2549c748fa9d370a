"""A tip in a skull phantom's bone with the skull's air beyond it: real pixels (a crop of the
Philips head phantom's 2.5 mm +16.5° tilted series of ``../shared/realct``,
``tests/data/realct``) with the needle of a ``benchmarks/realbg.py --random 8`` sweep's first
scan rendered in by the background writer, so its truth is known.

Past the tip, 3 mm of bone (600-770 HU) runs on along the needle's line into the air, and with
the air beside it stands out by about as much as the needle does out of the bone: the
thresholded needle and the longitudinal profile ran on along it, and the tip came out 6.1 mm
long (4.8 mm in the whole series).  The needle's brightest value falls there from the clip to
the bone's; metal in the air would stay as bright."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from needlect.detect import measure_needle
from needlect.io.pixels import load_volume
from needlect.synth.phantom import Needle
from tests.helpers.backgrounds import needle_in_crop

SKULL = Path(__file__).parents[1] / "data" / "realct" / "philips-head-tilt16.5-skull-crop"
#: the sweep's scan: straight down (+y), 18 G, its tip in the skull's bone
NEEDLE = Needle((40.684, 61.368, 741.845), (40.684, 9.727, 741.845))


def _hu_at(path: Path, points_mm: np.ndarray) -> np.ndarray:
    vol = load_volume(path)
    inv = np.linalg.inv(vol.patient_from_voxel)
    ijk = np.rint((inv @ np.c_[points_mm, np.ones(len(points_mm))].T)[:3]).astype(int)
    return np.asarray(vol.hu[ijk[0], ijk[1], ijk[2]], dtype=float)


def test_the_crop_holds_bone_and_then_air_beyond_the_tip() -> None:
    """The case the rule is about: bone past the tip along the needle's line, then air."""
    beyond = NEEDLE.tip + np.outer([1.0, 2.0, 3.0, 8.0], NEEDLE.direction)
    hu = _hu_at(SKULL, beyond)
    assert np.all(hu[:3] > 500.0) and hu[3] < -500.0, hu


def test_a_tip_before_the_skulls_air_ends_where_the_metal_does(tmp_path: Path) -> None:
    vol = needle_in_crop(SKULL, NEEDLE, tmp_path / "study")
    m = measure_needle(vol, NEEDLE.direction)
    along = float((m.tip_mm - NEEDLE.tip) @ NEEDLE.direction)
    assert abs(along) < 0.6, (along, m.warnings)
    assert [w for w in m.warnings if "beyond where its signal on the axis ends at its tip" in w]
