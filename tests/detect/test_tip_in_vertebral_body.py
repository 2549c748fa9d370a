"""A 0.9 mm needle on 5 mm slices 6 mm apart whose tip lies 4 mm inside a vertebral body (one of
``benchmarks/tips.py``'s random phantoms with interfaces, its solids rounded and copied out).  At
every threshold the needle joins the body's cortex in one component, too wide to be a needle;
the needle is the line within it, and the cortex it leaves reaches far from it in the image
plane, if not across the thick slices."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from needlect.detect import measure_needle
from needlect.synth.phantom import Needle, body_clutter
from needlect.synth.render import RenderOptions, render_volume
from needlect.synth.scan_geometry import ScanGeometry
from needlect.synth.solids import bone_rod


def test_a_needle_joined_to_a_vertebral_body_is_the_line_within_it() -> None:
    """What the line leaves of the component (the cortex) was measured against the tube's
    widest half-width, 8.6 mm across these slices: it reaches 14 mm from the needle, in the
    image plane, short of 2.5 of those, and the line was not taken.  The scan was refused as
    holding no metal needle (26 HU), the needle being there.  Measured in each direction's own
    half-width, the cortex is another object, and the needle is found."""
    needle = Needle((-4.18, -5.71, 1.76), (82.11, -70.09, -1.88), diameter_mm=0.9)
    body = body_clutter(half_width_mm=85.0, half_height_mm=65.0, fat_mm=10.0)
    vertebra = bone_rod(
        (-12.39, 0.42, -14.0), (-12.39, 0.42, 14.0), 15.98, core_hu=300.0, name="vertebral body"
    )
    clutter = replace(body, solids=(*body.solids, vertebra))
    geometry = ScanGeometry(
        rows=192,
        cols=192,
        pixel_mm=(1.0, 1.0),
        slice_thickness_mm=5.0,
        slice_spacing_mm=6.0,
        n_slices=8,
        z_start_mm=-22.0,
    )
    options = RenderOptions(ssp="gaussian", noise_hu=26.5, clip="12bit", streaks=True, seed=99)
    m = measure_needle(
        render_volume(geometry, needle, clutter, options),
        needle.direction,
        needle_diameter_mm=0.9,
    )
    turned = math.degrees(math.acos(min(1.0, float(m.direction @ needle.direction))))
    assert turned < 0.5, m.warnings
    assert float(np.linalg.norm(m.tip_mm - np.asarray(needle.tip_mm))) < 1.0
