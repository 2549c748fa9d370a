"""The needle followed along its axis (:func:`needlect.detect.extent.needle_extent`) across an
absence with a blip in it: a hand-made needle along the rows of one slice, and a bone beside
it that hides it for 8 mm, where for one millimetre its excess comes back to a third of its
plateau (the GE head's lateral skull wall, where a needle enters along it)."""

from __future__ import annotations

import numpy as np
import pytest

from needlect.detect.extent import needle_extent
from needlect.volume import CTVolume, SeriesIdentity

#: the needle: columns 19-21 of the middle slice, rows 10-150 (1 mm pixels and slices)
NEEDLE_ROWS = (10, 150)
NEEDLE_HU = 3000.0


def _volume(bone_hu: dict[int, float]) -> CTVolume:
    """The needle, and beside it (3-7 mm off its axis, on one side, in every slice) a bone of
    ``bone_hu[row]`` HU in the rows given."""
    hu = np.zeros((5, 170, 48), dtype=np.float32)
    lo, hi = NEEDLE_ROWS
    hu[2, lo : hi + 1, 19:22] = NEEDLE_HU
    hu[1, lo : hi + 1, 19:22] = hu[3, lo : hi + 1, 19:22] = 0.3 * NEEDLE_HU
    for row, value in bone_hu.items():
        hu[:, row, 23:28] = value
    return CTVolume(
        hu=hu,
        slice_origins_mm=np.array([[0.0, 0.0, z] for z in range(5)], dtype=float),
        row_axis=[0.0, 1.0, 0.0],
        col_axis=[1.0, 0.0, 0.0],
        pixel_spacing_mm=(1.0, 1.0),
        slice_thickness_mm=1.0,
        identity=SeriesIdentity("hand-made"),
    )


@pytest.mark.parametrize("blip_hu", [None, 2100.0])
def test_a_blip_within_an_explained_absence_does_not_end_the_needle(blip_hu: float | None) -> None:
    """Bone beside the needle over rows 60-67 lowers its excess below the presence level (the
    needle still stands out of its other side: the absence is explained) and it is bridged to
    where the needle resumes.  Where the bone is fainter for one row, the needle's excess there
    reaches the presence level but not the resumption's, a run too short and weak to resume
    the needle by: it was taken for the needle's end, 90 mm short.  It is part of the absence,
    which is bridged as without it."""
    bone = {row: 2400.0 for row in range(60, 68)}
    if blip_hu is not None:
        bone[64] = blip_hu
    volume = _volume(bone)
    point = np.array([20.0, 10.0, 2.0])  # (x, y, z) mm: column 20, row 10, the middle slice
    axis = np.array([0.0, 1.0, 0.0])
    extent = needle_extent(volume, point, axis, (0.0, 49.0))
    assert extent.t_hi_mm == pytest.approx(NEEDLE_ROWS[1] - NEEDLE_ROWS[0], abs=1.5)
    assert not extent.hi_at_edge
