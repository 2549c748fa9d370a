"""An end in the gap between gapped slices: where the needle fades out of the last slice that
sees it, its signal falls to half whether it ends there or goes on unseen into the gap, so the
end's place along it is not measured, and the scan says how far it may lie."""

from __future__ import annotations

import re

import numpy as np
import pytest

from needlect.detect import measure_needle
from needlect.detect.sampling import (
    GAP_END_FRACTION,
    fade_width_mm,
    gap_after_end,
    gap_before_slice,
)
from needlect.synth.random_interfaces import random_interface_phantom
from needlect.synth.render import render_volume

PLANES = np.array([0.0, 4.5, 9.0])  # 3 mm slices 4.5 mm apart


def test_an_end_leaving_its_slice_may_go_on_to_the_next_slice_s_reach() -> None:
    """1.2 mm from plane 0, moving 0.214 mm across the slices per mm along the needle, towards
    plane 4.5: the next slice sees it at half from 4.5 - 1.5 = 3.0, so it may go on unseen for
    (3.0 - 1.2) / 0.214 = 8.41 mm."""
    gap = gap_after_end(PLANES, 3.0, 1.2, 0.214)
    assert gap is not None
    assert gap.from_plane_mm == pytest.approx(1.2)
    assert gap.planes_apart_mm == pytest.approx(4.5)
    assert gap.unseen_along_mm == pytest.approx(1.8 / 0.214)
    # the same below plane 9, moving down towards plane 4.5
    below = gap_after_end(PLANES, 3.0, 9.0 - 1.2, -0.214)
    assert below is not None and below.unseen_along_mm == pytest.approx(1.8 / 0.214)


@pytest.mark.parametrize(
    ("end_mm", "outward"),
    [
        (0.5 * 3.0 * GAP_END_FRACTION - 0.05, 0.214),  # deep inside its slice
        (1.2, -0.214),  # moving back towards its slice's plane
        (1.2, 0.01),  # along the slices: no end fades out of a slice
        (10.2, 0.214),  # beyond the stack's last slice: no next slice
        (4.5 - 2.0, 0.214),  # moving towards plane 4.5, nearer to it
    ],
)
def test_no_gap_after_an_end_that_a_slice_sees(end_mm: float, outward: float) -> None:
    assert gap_after_end(PLANES, 3.0, end_mm, outward) is None


def test_an_end_short_of_the_slice_it_runs_into_may_go_on_to_that_plane() -> None:
    """2.0 mm short of plane 4.5, moving 0.214 mm across the slices per mm along the needle
    towards it, 4.5 mm from plane 0 behind: it may run on (4.5 - 2.5) / 0.214 = 9.35 mm into
    that slice before its plane sees it whole."""
    before = gap_before_slice(PLANES, 3.0, 2.5, 0.214)
    assert before is not None
    assert before.to_plane_mm == pytest.approx(2.0)
    assert before.planes_apart_mm == pytest.approx(4.5)
    assert before.unseen_along_mm == pytest.approx(2.0 / 0.214)
    # the same moving down towards plane 4.5 from above
    below = gap_before_slice(PLANES, 3.0, 6.5, -0.214)
    assert below is not None and below.unseen_along_mm == pytest.approx(2.0 / 0.214)


@pytest.mark.parametrize(
    ("planes", "end_mm", "outward"),
    [
        (PLANES, 4.5 - 0.5 * 3.0 * GAP_END_FRACTION + 0.05, 0.214),  # deep inside the slice
        (PLANES, 2.5, -0.214),  # moving away from the nearest plane: gap_after_end's case
        (PLANES, 2.5, 0.01),  # along the slices
        (PLANES, -2.0, 0.214),  # no slice before the first plane
        (np.array([0.0, 3.0, 6.0]), 2.0, 0.214),  # contiguous: the slice before sees it
        (PLANES, 3.5, 1.2),  # under GAP_END_MIN_MM to the plane (1.0 / 1.2 = 0.83 mm)
    ],
)
def test_no_gap_before_a_slice_that_sees_the_end(
    planes: np.ndarray, end_mm: float, outward: float
) -> None:
    assert gap_before_slice(planes, 3.0, end_mm, outward) is None


def test_a_tip_in_the_gap_before_a_slice_is_warned_of_with_a_bound_that_holds() -> None:
    """A 18 G needle crossing 1 mm slices 1.5 mm apart at 24° (seed 7's random interface
    phantom 81, beside a cerclage wire and clips): its tip lies 0.29 mm short of a slice's
    plane, which sees only its last half millimetre, and the profile falls to half in the gap
    before it, 0.57 mm short of the truth.  The warning's bound holds."""
    p = random_interface_phantom(81, 7)
    vol = render_volume(p.geometry, p.needle, p.clutter, p.options)
    m = measure_needle(
        vol, ideal_direction=p.needle.direction, needle_diameter_mm=p.needle.diameter_mm
    )
    said = [
        float(found.group(1))
        for w in m.warnings
        if (found := re.match(r"the tip lies in the gap .* may lie up to ([0-9.]+) mm further", w))
    ]
    assert len(said) == 1, m.warnings
    tip_short = float((p.needle.tip - m.tip_mm) @ p.needle.direction)
    assert 0.4 < tip_short <= said[0]


def test_contiguous_slices_leave_no_gap() -> None:
    assert gap_after_end(np.array([0.0, 3.0, 6.0]), 3.0, 1.2, 0.05) is None
    # uneven: a gap after one slice only
    uneven = np.array([0.0, 4.0, 11.0])
    assert gap_after_end(uneven, 4.0, 1.6, 0.2) is None
    assert gap_after_end(uneven, 4.0, 5.6, 0.2) is not None


def test_a_tip_that_fades_into_a_gap_is_warned_of_with_a_bound_that_holds() -> None:
    """A 20 G needle crossing 3 mm slices 4.5 mm apart at 14° (a random interface phantom): its
    tip 2 mm past the last slice's plane, in the gap, fades out 1.1 mm short of the truth, and
    its root, in another gap, 0.6 mm short; neither end is measured, and the warnings say how
    far each may lie."""
    p = random_interface_phantom(15, 11)
    vol = render_volume(p.geometry, p.needle, p.clutter, p.options)
    m = measure_needle(
        vol, ideal_direction=p.needle.direction, needle_diameter_mm=p.needle.diameter_mm
    )
    said = {}
    for w in m.warnings:
        found = re.match(r"the (tip|root) lies .* may lie up to ([0-9.]+) mm further along", w)
        if found:
            said[found.group(1)] = float(found.group(2))
    assert set(said) == {"tip", "root"}, m.warnings
    tip_short = float((p.needle.tip - m.tip_mm) @ p.needle.direction)
    root_short = float((m.root_mm - p.needle.root) @ p.needle.direction)
    assert 0.5 < tip_short <= said["tip"]
    assert 0.2 < root_short <= said["root"]


def test_the_fade_out_of_a_gaussian_slice_takes_its_width_over_the_slope() -> None:
    """FWHM 2.355 mm: s = 1 mm, three quarters at sqrt(2 ln 4/3) = 0.7585 mm from the plane, a
    quarter at sqrt(2 ln 4) = 1.6651 mm; crossing the slices at 0.5 mm per mm, twice 0.9066."""
    assert fade_width_mm(2.355, 0.5) == pytest.approx(2.0 * 0.9066, rel=1e-3)
    assert fade_width_mm(2.355, -0.25) == pytest.approx(4.0 * 0.9066, rel=1e-3)


def test_an_end_its_slice_sees_is_not_warned_of_where_a_gap_follows() -> None:
    """5 mm slices 7.5 mm apart, the root 2.5 mm from its slice's plane and moving away from it,
    towards a gap: the geometry alone would allow 15 mm unseen, but the signal falls within a
    third of the slice profile's fade, as a needle's own end does, and the root is within
    0.3 mm."""
    p = random_interface_phantom(83, 7)
    vol = render_volume(p.geometry, p.needle, p.clutter, p.options)
    m = measure_needle(
        vol, ideal_direction=p.needle.direction, needle_diameter_mm=p.needle.diameter_mm
    )
    assert not [w for w in m.warnings if "further along the needle" in w], m.warnings
    assert abs(float((m.root_mm - p.needle.root) @ p.needle.direction)) < 0.3
