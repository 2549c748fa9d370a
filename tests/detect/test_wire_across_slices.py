"""A thin wire as bright as the needle, 4 mm across the slices from it and crossing over it in
the image plane, two clips beside it, on 3 mm triangular slices (one of ``benchmarks/tips.py``'s
random phantoms with interfaces, its solids copied out).  At the threshold the wire and the
clips join the needle's component, whose principal line is turned 7° off the needle; the axis
must still be fitted onto the needle."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from needlect.detect import measure_needle
from needlect.synth.phantom import Needle, body_clutter
from needlect.synth.render import RenderOptions, render_volume
from needlect.synth.scan_geometry import ScanGeometry
from needlect.synth.solids import Rod


def test_a_wire_across_the_slices_does_not_turn_the_axis() -> None:
    """Started from the component's principal line, the axis fit settled 6.8° off the needle (a
    tube reaching 1.5 slice widths across the slices: 0.9°), warned of as bent but unmeasured.
    Started from the component's core (:func:`needlect.detect.candidates.core_line`), it finds
    the needle."""
    needle = Needle((21.73, -1.14, 0.83), (82.64, -39.81, -1.64), diameter_mm=0.9)
    rods = (
        Rod((73.05, -42.19, 2.63), (31.55, 1.09, 4.62), 0.42, name="wire"),
        Rod((67.22, -24.02, -4.72), (71.35, -25.81, 1.58), 0.4, name="clip"),
        Rod((72.55, -39.96, 4.11), (68.21, -33.23, 6.37), 0.4, name="clip"),
    )
    body = body_clutter(half_width_mm=85.0, half_height_mm=65.0, fat_mm=10.0)
    clutter = replace(body, solids=(*body.solids, *rods))
    geometry = ScanGeometry(
        rows=192,
        cols=192,
        pixel_mm=(1.0, 1.0),
        slice_thickness_mm=3.0,
        slice_spacing_mm=3.0,
        n_slices=15,
        z_start_mm=-22.0,
    )
    options = RenderOptions(ssp="triangle", noise_hu=20.0, clip="12bit", streaks=True, seed=3)
    m = measure_needle(render_volume(geometry, needle, clutter, options), needle.direction)
    turned = math.degrees(math.acos(min(1.0, float(m.direction @ needle.direction))))
    assert turned < 0.5, m.warnings
    assert float(np.linalg.norm(m.tip_mm - np.asarray(needle.tip_mm))) < 1.0
