"""A tip just short of a skull's bone on tilted 4 mm slices: real pixels (a crop of the GE human
head series of ``../shared/realct``, 4 mm slices every 4 mm at +18.5° tilt, 16-bit storage:
``tests/data/realct``) with the needle of the last scan of ``benchmarks/realbg.py``'s *ge 4/7mm
tilt, tips in bone* row rendered in by the background writer, so its truth is known.

The needle comes straight down (+y) and ends where the skull's bone begins beyond it (323 HU at
the tip, about 1100 HU over the next 3 mm of its line).  The needle's own signal on its axis
ends at the tip, but the longitudinal profile, summed over a background that the bone bends,
ended 3.0 mm beyond it, in the bone (3.05 mm in the whole series): the end is moved back to
where the signal on the axis ends, and said so."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from needlect.detect import measure_needle
from needlect.io.pixels import load_volume
from needlect.synth.phantom import Needle
from tests.helpers.backgrounds import needle_in_crop

CROP = Path(__file__).parents[1] / "data" / "realct" / "ge-head-tilt18.5-bone-crop"
#: scan 11 of the tips-in-bone row: straight down (+y), 33.5 mm long
NEEDLE = Needle(
    (-22.318383244784535, -87.04143719999871, 34.598012883308506),
    (-22.318383244784535, -120.5404569, 34.598012883308506),
)


@pytest.fixture(scope="module")
def measured(tmp_path_factory: pytest.TempPathFactory) -> tuple[np.ndarray, list[str]]:
    vol = needle_in_crop(CROP, NEEDLE, tmp_path_factory.mktemp("skull") / "study")
    assert vol.gantry_tilt_deg == pytest.approx(18.5, abs=0.01)
    # an offset sweep's scan: the needle hangs within 5° of the vertical
    m = measure_needle(vol, NEEDLE.direction, ideal_within_deg=5.0)
    return m.tip_mm, list(m.warnings)


def test_the_tip_short_of_the_bone_is_not_put_in_it(
    measured: tuple[np.ndarray, list[str]],
) -> None:
    tip, warnings = measured
    along = float((tip - NEEDLE.tip) @ NEEDLE.direction)
    assert abs(along) < 0.5, (along, warnings)
    assert float(np.linalg.norm(tip - NEEDLE.tip)) < 0.5


def test_the_move_back_is_said(measured: tuple[np.ndarray, list[str]]) -> None:
    _, warnings = measured
    said = [w for w in warnings if "beyond where its signal on the axis ends at its tip" in w]
    assert len(said) == 1, warnings


def test_the_crop_holds_bone_beyond_the_tip() -> None:
    """Beyond the tip, on its line, the background reads as bone; before it, soft tissue: the
    case is the one the move is about."""
    vol = load_volume(CROP)

    def hu_at(p: np.ndarray) -> float:
        k, r, c = (round(float(x)) for x in vol.patient_to_voxel(p[None, :])[0])
        return float(vol.hu[k, r, c])

    beyond = [hu_at(NEEDLE.tip + s * NEEDLE.direction) for s in (1.0, 2.0, 3.0)]
    before = hu_at(NEEDLE.tip - 10.0 * NEEDLE.direction)
    assert min(beyond) > 600.0, beyond
    assert before < 200.0, before
