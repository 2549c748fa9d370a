"""A stack reconstructed in two parts of different thickness and spacing, gantry-tilted (as the
GE head of ``../shared/realct``: 4 mm slices every 4 mm, then 7 mm ones every 7 mm, +18.5°):
a vertical needle crosses the slices obliquely from the thin part into the thick one.  The
needle is rendered into a synthetic series (``needlect.synth.background``, each slice with its
own thickness's profile), so its truth is known."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from needlect.detect import NeedleMeasurement, measure_needle
from needlect.io.pixels import load_volume
from needlect.synth.background import read_background
from needlect.synth.background_study import write_background_study
from needlect.synth.background_sweep import BackgroundPlan, BackgroundScan
from needlect.synth.phantom import Needle
from tests.helpers.backgrounds import restack_tilted, write_background_series

TILT = math.radians(18.5)


def _two_part_series(folder: Path, thick_mm: float) -> Path:
    """The background series re-stacked: eight 2 mm slices every 2 mm along the normal, then,
    2 mm past the thin part's last slice plus half the thick one, eight ``thick_mm`` slices every
    ``thick_mm``, tilted by ``TILT`` about x."""
    start = 14.0 + 1.0 + 0.5 * thick_mm
    along = [2.0 * k for k in range(8)] + [start + thick_mm * k for k in range(8)]
    thickness = [2.0] * 8 + [thick_mm] * 8
    return restack_tilted(write_background_series(folder), along, thickness, TILT)


def _measured(
    series: Path, out: Path, root_along_mm: float, length_mm: float = 60.0
) -> tuple[Needle, NeedleMeasurement]:
    """A vertical needle ``length_mm`` long whose root lies ``root_along_mm`` along the normal
    (in the thin part, which starts at 0), rendered and measured."""
    s, c = math.sin(TILT), math.cos(TILT)
    z = (root_along_mm + 40.0 * s) / c
    needle = Needle((0.0, length_mm - 40.0, z), (0.0, -40.0, z))
    plan = BackgroundPlan(
        scans=(BackgroundScan("scan_00", needle, {"y_w_mm": 0.0}, {"y_w_mm": 0.0}),),
        truth={"theta_r_deg": 0.0},
    )
    write_background_study(read_background(series), plan, out)
    return needle, measure_needle(load_volume(out / "scan_00"), ideal_direction=needle.direction)


@pytest.mark.parametrize("root_along_mm", [1.0, 2.0, 3.0])
def test_a_tip_in_the_thicker_part_is_where_the_needle_ends(
    tmp_path: Path, root_along_mm: float
) -> None:
    """The longitudinal profile sums the needle's signal over voxels, and a voxel of a 6 mm slice
    stands for three times the needle a 2 mm one does: counted by voxels, the profile fell to a
    third where the needle passed into the thick slices, and the tip came out up to 1.6 mm short
    (once without a word).  Counted by the stack's length each voxel stands for, the tip is
    where the needle ends."""
    series = _two_part_series(tmp_path / "series", 6.0)
    needle, m = _measured(series, tmp_path / "study", root_along_mm)
    tip_along = float((m.tip_mm - needle.tip) @ needle.direction)
    root_along = float((m.root_mm - needle.root) @ needle.direction)
    assert abs(tip_along) < 0.35, m.warnings
    assert abs(root_along) < 0.35


@pytest.mark.parametrize("root_along_mm", [6.0, 7.0])
def test_slices_that_modulate_the_needle_make_no_two_step_end(
    tmp_path: Path, root_along_mm: float
) -> None:
    """Across 5 mm tilted slices the needle's signal rises and falls with the slices along it; its
    tip, measured right, is not warned of as an end in two steps: the needle dips as low
    elsewhere along it."""
    series = _two_part_series(tmp_path / "series", 5.0)
    needle, m = _measured(series, tmp_path / "study", root_along_mm)
    assert np.linalg.norm(m.tip_mm - needle.tip) < 0.5
    assert not [w for w in m.warnings if "two steps" in w]


def _ge_like_series(folder: Path) -> tuple[Path, float]:
    """The background series re-stacked as the GE head is: eight 4 mm slices every 4 mm, then,
    1 mm past the thin part's last slice plus half a thick one, eight 7 mm slices every 7 mm,
    tilted by ``TILT``; and where along the normal the thick part's first slice lies."""
    start = 7 * 4.0 + 1.0 + 3.5
    along = [4.0 * k for k in range(8)] + [start + 7.0 * k for k in range(8)]
    series = restack_tilted(write_background_series(folder), along, [4.0] * 8 + [7.0] * 8, TILT)
    return series, start


@pytest.mark.parametrize("into_thick_mm", [3.5, 6.0, 13.5])
def test_a_needle_in_the_thick_part_is_one_needle_without_gaps(
    tmp_path: Path, into_thick_mm: float
) -> None:
    """A needle wholly in the 7 mm part of a stack reconstructed as 4 mm and 7 mm slices,
    crossing the tilted slices at 18.5°, shows in each slice as a piece along the slice's plane.
    Its pieces in neighbouring slices lie 7 mm apart across their own axes: joined only as far
    as the stack's median spacing (4 mm), they stayed apart, and the needle's brightest piece
    was said to be another object that stood out more than the needle.  Its ends lie in no gap:
    the gaps between the stack's median thickness (5.5 mm) slices every 7 mm were warned of,
    which two 7 mm slices 7 mm apart do not leave."""
    series, start = _ge_like_series(tmp_path / "series")
    needle, m = _measured(series, tmp_path / "study", start + into_thick_mm)
    assert not [w for w in m.warnings if "stands out more than the needle" in w], m.warnings
    assert not [w for w in m.warnings if "gap" in w], m.warnings
    assert np.linalg.norm(m.tip_mm - needle.tip) < 0.5
    assert np.linalg.norm(m.root_mm - needle.root) < 0.5


@pytest.mark.parametrize("root_along_mm", [16.5, 24.0, 26.5])
def test_a_needle_from_the_thin_part_into_the_thick_one_is_one_needle_without_gaps(
    tmp_path: Path, root_along_mm: float
) -> None:
    """A needle that runs from the 4 mm part into the 7 mm one, the same: its pieces in the
    7 mm slices are one needle, and neither end lies in a gap."""
    series, _ = _ge_like_series(tmp_path / "series")
    needle, m = _measured(series, tmp_path / "study", root_along_mm)
    assert not [w for w in m.warnings if "stands out more than the needle" in w], m.warnings
    assert not [w for w in m.warnings if "gap" in w], m.warnings
    assert np.linalg.norm(m.tip_mm - needle.tip) < 0.5
    assert np.linalg.norm(m.root_mm - needle.root) < 0.5


@pytest.mark.parametrize("root_along_mm", [15.0, 20.0, 29.0, 30.0])
def test_a_needle_across_the_junction_is_not_turned_by_it(
    tmp_path: Path, root_along_mm: float
) -> None:
    """Where the GE head's 4 mm part meets its 7 mm one, the planes of the last thin slice and
    the first thick one lie 1.1 mm apart, and the two parts' slices sample the needle together:
    the sections' centroid across the slices swings by a millimetre along it, and a 40 mm needle
    running from one part into the other came out turned by 1.3-2.4°, without a word (on the
    real head, 2-3°: left out of their sweeps as contradicting them).  With a profile for each
    slice's own thickness (the slice-profile model), the line across the slices is the
    needle's.  The thresholded voxels' line is turned by the junction too: where the axis is
    warned of as turned from it, the warning says that the junction turns that line."""
    start = 7 * 4.0 + 1.08
    along = [4.0 * k for k in range(8)] + [start + 7.0 * k for k in range(8)]
    thickness = [4.0] * 8 + [7.0] * 8
    series = restack_tilted(write_background_series(tmp_path / "series"), along, thickness, TILT)
    needle, m = _measured(series, tmp_path / "study", root_along_mm, length_mm=40.0)
    turned = math.degrees(math.acos(min(1.0, abs(float(m.direction @ needle.direction)))))
    assert turned < 0.6, m.warnings
    for w in (w for w in m.warnings if "thresholded voxels" in w):
        assert "4 mm and 7 mm slices" in w and "good to a few tenths" not in w
    assert np.linalg.norm(m.tip_mm - needle.tip) < 0.5
    assert np.linalg.norm(m.root_mm - needle.root) < 0.5
