"""A needle completed along its axis ends where its voxels stop lying on its line
(:func:`needlect.detect.candidates.without_spread_ends`): hand-made voxel sets on one slice of
0.8 mm pixels, a needle's line of voxels along the rows and a bone's wall across it."""

from __future__ import annotations

import numpy as np
import pytest

from needlect.detect.candidates import Candidate, make_candidate, without_spread_ends
from needlect.volume import CTVolume, SeriesIdentity


def _volume() -> CTVolume:
    return CTVolume(
        hu=np.zeros((3, 160, 64), dtype=np.float32),
        slice_origins_mm=np.array([[0.0, 0.0, z] for z in (0.0, 2.0, 4.0)]),
        row_axis=[1.0, 0.0, 0.0],
        col_axis=[0.0, 1.0, 0.0],
        pixel_spacing_mm=(0.8, 0.8),
        slice_thickness_mm=2.0,
        identity=SeriesIdentity("hand-made"),
    )


def _needle_rows(first: int, last: int) -> list[tuple[int, int, int]]:
    """The needle: one voxel a row in column 32 of the middle slice, rows ``first..last``."""
    return [(1, r, 32) for r in range(first, last + 1)]


def _wall(row: int) -> list[tuple[int, int, int]]:
    """A wall two rows thick across the needle's line, 4 columns either side of it."""
    return [(1, r, c) for r in (row, row + 1) for c in range(28, 37)]


def _rows_of(cand_voxels: np.ndarray) -> tuple[int, int]:
    return int(cand_voxels[:, 1].min()), int(cand_voxels[:, 1].max())


def _candidate(
    voxels: list[tuple[int, int, int]],
) -> tuple[CTVolume, np.ndarray, Candidate]:
    volume = _volume()
    excess = np.zeros(volume.shape, dtype=np.float32)
    vx = np.array(voxels, dtype=np.int64)
    excess[vx[:, 0], vx[:, 1], vx[:, 2]] = 1000.0
    return volume, excess, make_candidate(volume, excess, vx, 100.0)


def test_a_needle_on_its_line_is_kept_whole() -> None:
    volume, excess, cand = _candidate(_needle_rows(20, 100))
    assert without_spread_ends(volume, excess, cand) is cand


@pytest.mark.parametrize("beyond", [0, 5])
def test_a_wall_across_the_needles_end_is_taken_off(beyond: int) -> None:
    """The wall touches the needle's end (``beyond`` 0) or lies 5 rows (4 mm) beyond it, past
    a gap that completing the needle bridges; two voxels of the wall's far side on the line
    beyond it are not the needle either.  What is left ends within a bin (2 mm, 2.5 rows) of the
    needle's end."""
    wall_row = 101 + beyond
    far_side = [(1, wall_row + 2, 32), (1, wall_row + 3, 32)]
    volume, excess, cand = _candidate(_needle_rows(20, 100) + _wall(wall_row) + far_side)
    kept = without_spread_ends(volume, excess, cand)
    lo, hi = _rows_of(kept.voxels)
    assert lo == 20
    assert 98 <= hi <= 100
    # on the needle's line again
    assert abs(float(kept.axis @ np.array([1.0, 0.0, 0.0]))) > 0.9999


def test_a_wall_across_the_middle_is_kept() -> None:
    """A rib the needle crosses: its wall lies across the line between two stretches of needle,
    which go on beyond it, and stays."""
    volume, excess, cand = _candidate(_needle_rows(20, 100) + _wall(60))
    assert without_spread_ends(volume, excess, cand) is cand


def test_what_would_be_left_too_short_is_not_cut() -> None:
    """A stretch of needle shorter than half the whole beside a wall longer than it: no end is
    taken off (the line may be the wall's)."""
    volume, excess, cand = _candidate(_needle_rows(20, 30) + _wall(31) + _wall(33) + _wall(35))
    assert without_spread_ends(volume, excess, cand) is cand
