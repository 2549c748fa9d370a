"""The depth across the slices of a clipped needle that lies along thin slices on pixels much
finer than the needle (at least 2.5 of them across it): its clipped core spans three columns or
more, and the columns beside it hold only the kernel's blur of its edge, a few per cent of its
signal (weak flanks), whose centroid across the slices was 0.04-0.06 mm off on 1 mm slices.
There the depth comes from the needle's cross-section
(:func:`needlect.detect.clipped_ends.clipped_depth_mm`).  Against rendered needles whose depth is
known: on the phantom, and on real pixels (a crop of the Philips head phantom's 1 mm series of
``../shared/realct``, ``tests/data/realct``, with a ``benchmarks/realbg.py --random 8`` sweep's
needle rendered in by the background writer)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from needlect.detect import measure_needle
from needlect.synth.phantom import Needle, body_clutter
from needlect.synth.render import RenderOptions, render_volume
from needlect.synth.scan_geometry import ScanGeometry
from tests.helpers.backgrounds import needle_in_crop

PIXEL_MM = 0.5  # a 512 matrix over 256 mm: an 18 G needle is 2.5 pixels wide
GEOMETRY = ScanGeometry(
    rows=140,
    cols=100,
    pixel_mm=(PIXEL_MM, PIXEL_MM),
    slice_thickness_mm=1.0,
    slice_spacing_mm=1.0,
    n_slices=12,
    z_start_mm=-6.0,
)
BODY = body_clutter(half_width_mm=30.0, half_height_mm=25.0, fat_mm=5.0)
DOWN = np.array([0.0, 1.0, 0.0])


@pytest.mark.parametrize("ssp", ["gaussian", "triangle"])
def test_a_clipped_needle_on_fine_pixels_keeps_its_depth(ssp: str) -> None:
    # centred on a pixel column, the three middle columns clip; the weak flanks' depth was
    # 0.04-0.06 mm off (Gaussian slices) and 0.05 mm (triangular), the cross-section's is
    # within 0.02 mm
    errors = []
    for slice_phase in (0.1, 0.2, 0.3, 0.4):
        needle = Needle.from_gauge((0.0, -40.0, slice_phase), (0.0, 10.0, slice_phase), 18)
        options = RenderOptions(ssp=ssp, noise_hu=10.0, seed=round(10 * slice_phase))
        vol = render_volume(GEOMETRY, needle, BODY, options)
        m = measure_needle(vol, ideal_direction=DOWN, needle_diameter_mm=needle.diameter_mm)
        assert m.saturated_voxels > 100
        errors.append(m.z_ct_mm - slice_phase)
    assert max(abs(e) for e in errors) < 0.025


VERTEX = Path(__file__).parents[1] / "data" / "realct" / "philips-head-bone-1mm-vertex-crop"
#: the sweep's scan: an 18 G needle straight down (+y) through 45 mm of air and the skull's
#: vertex, its tip 56 mm inside, on the series' 0.45 mm pixels
VERTEX_NEEDLE = Needle((14.168, 153.837, 807.440), (14.168, 33.837, 807.440))


def test_a_clipped_needle_through_the_skull_s_vertex_keeps_its_depth(tmp_path: Path) -> None:
    # its weak flanks' depth was 0.056 mm off in this crop (0.071 mm in the whole series)
    vol = needle_in_crop(VERTEX, VERTEX_NEEDLE, tmp_path / "study")
    m = measure_needle(vol, VERTEX_NEEDLE.direction)
    assert m.saturated_voxels > 1000  # the core clipped along its whole length
    assert abs(m.z_ct_mm - VERTEX_NEEDLE.tip[2]) < 0.025
    assert abs(m.length_mm - VERTEX_NEEDLE.length_mm) < 0.5
