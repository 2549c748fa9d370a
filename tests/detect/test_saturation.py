"""The scanner's clip told from a noise-free needle's maximum
(:func:`needlect.detect.saturation_level`): against rendered needles whose clip is known."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from needlect.detect import measure_needle, saturation_level
from needlect.synth.phantom import Needle, body_clutter
from needlect.synth.render import RenderOptions, render_volume
from needlect.synth.scan_geometry import ScanGeometry

CLUTTER = body_clutter(half_width_mm=70.0, half_height_mm=55.0, fat_mm=8.0)
DOWN = np.array([0.0, 1.0, 0.0])
GEOMETRY = ScanGeometry(
    rows=200,
    cols=200,
    pixel_mm=(0.8, 0.8),
    slice_thickness_mm=1.0,
    slice_spacing_mm=1.0,
    n_slices=14,
    z_start_mm=-7.0,
)


def _needle(x_mm: float, z_mm: float, tilt_deg: float = 0.0) -> Needle:
    """An 18 G needle from the air 60 mm into the body, ``tilt_deg`` off the pixel columns in the
    image plane."""
    tip = np.array([x_mm, 5.0, z_mm])
    d = np.array([np.sin(np.radians(tilt_deg)), np.cos(np.radians(tilt_deg)), 0.0])
    return Needle.from_gauge(tuple(tip - 80.0 * d), tuple(tip), 18)


@pytest.mark.parametrize("tilt_deg", [0.0, 45.0])
@pytest.mark.parametrize("z_mm", [0.0, 0.3])
def test_a_noise_free_needle_along_the_pixel_grid_is_not_clipped(
    tilt_deg: float, z_mm: float
) -> None:
    # along the columns (or the diagonal) a noise-free needle's maximum repeats all along it,
    # in one line of voxels per slice: not a clip, and not warned of as one
    needle = _needle(5.3, z_mm, tilt_deg)
    vol = render_volume(GEOMETRY, needle, CLUTTER, RenderOptions(noise_hu=0.0, clip="extended"))
    top = float(vol.hu.max())
    assert np.count_nonzero(vol.hu >= top - 0.5) >= 20  # the maximum repeats along the needle
    m = measure_needle(vol, ideal_direction=DOWN)
    assert m.saturated_voxels == 0
    assert not any("saturated" in w for w in m.warnings)
    assert abs(m.z_ct_mm - z_mm) < 0.02


@pytest.mark.parametrize("ceiling_hu", [3071.0, 2000.0])
def test_a_noise_free_clipped_needle_is_clipped(ceiling_hu: float) -> None:
    # the usual 12-bit ceiling, and another one that only the flat top across the needle (three
    # columns wide in its slice) shows
    needle = _needle(5.3, 0.3)
    vol = render_volume(GEOMETRY, needle, CLUTTER, RenderOptions(noise_hu=0.0, clip="extended"))
    vol = replace(vol, hu=np.minimum(vol.hu, np.float32(ceiling_hu)))
    m = measure_needle(vol, ideal_direction=DOWN)
    assert m.saturated_voxels > 50
    assert any(f"saturated at {ceiling_hu:.0f} HU" in w for w in m.warnings)


def test_lines_of_equal_maxima_are_not_a_clip_but_a_band_is() -> None:
    # hand-made: five voxels at the maximum along one row of one slice, then along two rows
    # (a noise-free needle centred between them), then along three (a flat top)
    hu = np.zeros((2, 6, 6))
    hu[1, 2, 0:5] = 9000.0
    vox = np.argwhere(np.ones(hu.shape, dtype=bool))
    assert saturation_level(hu.reshape(-1), vox, (0.8, 0.8)) is None
    assert saturation_level(hu.reshape(-1)) == 9000.0  # without the voxels: the count alone
    hu[1, 3, 0:5] = 9000.0
    assert saturation_level(hu.reshape(-1), vox, (0.8, 0.8)) is None
    hu[1, 4, 0:5] = 9000.0
    assert saturation_level(hu.reshape(-1), vox, (0.8, 0.8)) == 9000.0


def test_a_noise_free_needle_between_two_pixel_columns_is_not_clipped() -> None:
    needle = _needle(0.0, 0.3)  # the image's centre lies between two pixel columns
    vol = render_volume(GEOMETRY, needle, CLUTTER, RenderOptions(noise_hu=0.0, clip="extended"))
    top = float(vol.hu.max())
    assert len(np.unique(np.argwhere(vol.hu >= top - 0.5)[:, 2])) == 2
    assert measure_needle(vol, ideal_direction=DOWN).saturated_voxels == 0
