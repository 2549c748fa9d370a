"""A tip in bone on a thick gantry-tilted stack: placed within the tips target, or warned of as
not found for sure (against the phantom's ground truth)."""

from __future__ import annotations

import numpy as np
import pytest

from needlect.detect import measure_needle
from needlect.synth.phantom import Clutter, Ellipse2D, Needle
from needlect.synth.render import RenderOptions, render_volume
from needlect.synth.scan_geometry import ScanGeometry

DOWN = np.array([0.0, 1.0, 0.0])
#: the tips target (docs/accuracy.md)
TIP_TARGET_MM = 0.5


def _tip_in_a_bone_plate(plate: bool, plate_deg: float, plate_shift_mm: float) -> tuple:
    """A vertical 18 G needle whose tip ends in (or, ``plate`` False, without) a 3 mm plate of
    1400 HU crossing it at ``plate_deg`` in the image plane, its middle ``plate_shift_mm`` beyond
    the tip, on 4 mm slices with an 18.5° gantry tilt (as the GE head of benchmarks/realbg.py)."""
    geo = ScanGeometry(
        rows=160,
        cols=128,
        pixel_mm=(0.5, 0.5),
        slice_thickness_mm=4.0,
        n_slices=16,
        z_start_mm=-32.0,
        gantry_tilt_deg=18.5,
    )
    shapes = [Ellipse2D((0.0, 40.0), (60.0, 55.0), 40.0, name="tissue")]
    if plate:
        shapes.append(
            Ellipse2D((0.0, 10.0 + plate_shift_mm), (25.0, 1.5), 1400.0, plate_deg, name="bone")
        )
    needle = Needle.from_gauge((0.0, 10.0, 0.0), (0.0, -30.0, 0.0), 18)
    vol = render_volume(
        geo,
        needle,
        Clutter(shapes=tuple(shapes)),
        RenderOptions(noise_hu=10.0, seed=1, clip="extended"),
    )
    return needle, measure_needle(vol, ideal_direction=DOWN)


def _tip_uncertain(warnings: tuple[str, ...]) -> bool:
    return any("tip is not found for sure" in w for w in warnings)


@pytest.mark.parametrize(("plate_deg", "shift_mm"), [(35.0, 1.0), (50.0, 0.0), (-35.0, 2.0)])
def test_a_tip_in_a_bone_plate_on_a_tilted_stack_is_placed_or_warned_of(
    plate_deg: float, shift_mm: float
) -> None:
    # the plate's cortex crosses the needle at its tip: the top-hat keeps it, the tube's planar
    # background does not follow it, and the profile's end was placed 1.3-3.6 mm beyond the tip
    # without a word
    needle, m = _tip_in_a_bone_plate(True, plate_deg, shift_mm)
    off_mm = float(np.linalg.norm(m.tip_mm - needle.tip))
    assert off_mm <= TIP_TARGET_MM or _tip_uncertain(m.warnings), (off_mm, m.warnings)


def test_a_tip_in_soft_tissue_on_the_same_stack_is_not_warned_of() -> None:
    needle, m = _tip_in_a_bone_plate(False, 0.0, 0.0)
    assert float(np.linalg.norm(m.tip_mm - needle.tip)) <= TIP_TARGET_MM
    assert not any("not found for sure" in w for w in m.warnings)
