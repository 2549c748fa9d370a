"""A tip in a skull's table on a clipped 1 mm series: real pixels (a crop of the Philips head
phantom's 1 mm bone-kernel series of ``../shared/realct``, ``tests/data/realct``) with the needle
of scan 5 of ``benchmarks/realbg.py``'s *tips in bone* row rendered in by the background
writer, so its truth is known.

The needle runs from the air through the skull's posterior table, which crosses it obliquely,
and ends 4 mm inside it (722 HU around the tip).  Its core reads the 12-bit clip, which stands
only about 2300 HU above the bone against 3000 over soft tissue.  The straight edge between the
air and the bone passed the end-edge fit, and with the bone's level taken as the background
under the end's core the tip came out 0.46 mm short here (0.57 mm in the whole series); with the
tube's planar background it is within 0.1 mm."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from needlect.detect import measure_needle
from needlect.detect.ends import EDGE_MAX_BRIGHT_HU
from needlect.io.pixels import load_volume
from needlect.synth.phantom import Needle
from tests.helpers.backgrounds import needle_in_crop

TABLE = Path(__file__).parents[1] / "data" / "realct" / "philips-head-bone-1mm-table-crop"
#: scan 5 of the tips-in-bone row: straight down (+y), its tip 4 mm into the table
NEEDLE = Needle((-3.18906, 146.24717, 814.21), (-3.18906, 26.24717, 814.21))


@pytest.fixture(scope="module")
def measured(tmp_path_factory: pytest.TempPathFactory) -> tuple[np.ndarray, float, list[str]]:
    vol = needle_in_crop(TABLE, NEEDLE, tmp_path_factory.mktemp("table") / "study")
    assert vol.hu.max() >= 3071.0  # the core is clipped
    m = measure_needle(vol, NEEDLE.direction)
    return m.tip_mm, m.length_mm, list(m.warnings)


def test_the_tip_in_the_table_is_not_short(measured: tuple[np.ndarray, float, list[str]]) -> None:
    tip, _, warnings = measured
    along = float((tip - NEEDLE.tip) @ NEEDLE.direction)
    assert abs(along) < 0.25, (along, warnings)


def test_the_crop_holds_the_bone_the_rule_is_about() -> None:
    """The tip's surroundings read as bone by the rule's level, and the root side as air: the
    case is the one the rule speaks of, not soft tissue."""
    vol = load_volume(TABLE)
    inv = np.linalg.inv(vol.patient_from_voxel)

    def hu_at(p: np.ndarray) -> float:
        k, r, c = (round(float(x)) for x in (inv @ np.append(p, 1.0))[:3])
        return float(vol.hu[k, r, c])

    beyond = NEEDLE.tip + 1.5 * NEEDLE.direction
    before = NEEDLE.tip - 8.0 * NEEDLE.direction
    assert hu_at(beyond) > EDGE_MAX_BRIGHT_HU
    assert hu_at(before) < -500.0
