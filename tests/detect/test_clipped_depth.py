"""The depth across the slices of a clipped needle on pixels as wide as the needle
(:func:`needlect.detect.clipped_ends.clipped_depth_mm`): against rendered needles whose depth is
known."""

from __future__ import annotations

import numpy as np
import pytest

from needlect.detect import measure_needle
from needlect.synth.phantom import Needle, body_clutter
from needlect.synth.render import RenderOptions, render_volume
from needlect.synth.scan_geometry import ScanGeometry

CLUTTER = body_clutter(half_width_mm=60.0, half_height_mm=45.0, fat_mm=8.0)
DOWN = np.array([0.0, 1.0, 0.0])
PIXEL_MM = 1.2
# 1 mm slices of 1.2 mm pixels (a 256 matrix over 307 mm), clipped at 3071 HU
GEOMETRY = ScanGeometry(
    rows=133,
    cols=133,
    pixel_mm=(PIXEL_MM, PIXEL_MM),
    slice_thickness_mm=1.0,
    slice_spacing_mm=1.0,
    n_slices=12,
    z_start_mm=-6.0,
)


def _z_error_mm(column_phase: float, slice_phase: float, ssp: str) -> float:
    """The measured depth less the true one of a vertical 18 G needle ``column_phase`` of a
    pixel off a pixel column's centre and ``slice_phase`` of a spacing past a slice's plane."""
    x, z = column_phase * PIXEL_MM, slice_phase
    needle = Needle.from_gauge((x, -60.0, z), (x, 20.0, z), 18)
    options = RenderOptions(ssp=ssp, noise_hu=10.0, seed=round(100 * slice_phase))
    vol = render_volume(GEOMETRY, needle, CLUTTER, options)
    m = measure_needle(vol, ideal_direction=DOWN)
    assert m.saturated_voxels > 0
    return m.z_ct_mm - z


@pytest.mark.parametrize("ssp", ["gaussian", "triangle"])
def test_a_clipped_needle_between_two_pixel_columns_keeps_its_depth(ssp: str) -> None:
    # off a column's centre both columns clip and hold almost all the needle's signal; their
    # centroid across the slices leaned 0.06-0.14 mm to the slice beside the clipped one
    errors = [
        _z_error_mm(column, slice_phase, ssp)
        for column in (0.3, 0.5)
        for slice_phase in (0.2, 0.3, 0.7, 0.8)
    ]
    assert max(abs(e) for e in errors) < 0.04


def test_a_clipped_end_the_model_does_not_fit_on_coarse_pixels_is_warned_of() -> None:
    # centred on a pixel column, the needle fills it alone: the clipped ends' model spreads it
    # into the next columns and does not fit, so both ends keep the clip's lengthening
    needle = Needle.from_gauge((0.0, -60.0, 0.3), (0.0, 20.0, 0.3), 18)
    vol = render_volume(GEOMETRY, needle, CLUTTER, RenderOptions(noise_hu=10.0, seed=3))
    m = measure_needle(vol, ideal_direction=DOWN)
    kept = [w for w in m.warnings if "clip lengthens the needle" in w]
    assert len(kept) == 2 and any("tip_mm" in w for w in kept) and any("root_mm" in w for w in kept)
    too_long = m.length_mm - needle.length_mm
    assert 0.8 < too_long <= 2 * PIXEL_MM  # within the warnings' bounds, one pixel an end
    # under a softer kernel the model fits: the shift is taken off, nothing to say
    soft = render_volume(
        GEOMETRY, needle, CLUTTER, RenderOptions(noise_hu=10.0, seed=3, kernel_sigma_mm=0.6)
    )
    m = measure_needle(soft, ideal_direction=DOWN)
    assert not any("clip lengthens the needle" in w for w in m.warnings)
    assert abs(m.length_mm - needle.length_mm) < 1.0
