"""A needle on thin slices of a 12-bit scan: its core stops at 3071 HU along its whole length and
past each end for as far as its unclipped signal would still exceed that, so the ends of its
clipped longitudinal profile lie beyond the needle's.  The phantom's truth says where the ends
are; the same needle rendered without the clip says what the detector finds where nothing is
clipped."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.special import ndtr

from needlect.detect import measure_needle
from needlect.detect.clipped_ends import blurred_disk, clip_shifts_mm
from needlect.detect.ends import end_profile, profile_end_at
from needlect.detect.settings import DetectorSettings
from needlect.synth.phantom import Needle, body_clutter
from needlect.synth.render import RenderOptions, render_volume
from needlect.synth.scan_geometry import ScanGeometry

BODY = body_clutter((0.0, 35.0), 60.0, 45.0, fat_mm=8.0, bed=False)
GEOMETRY = ScanGeometry(
    rows=150,
    cols=150,
    pixel_mm=(1.0, 1.0),
    slice_thickness_mm=1.0,
    slice_spacing_mm=1.0,
    n_slices=24,
    z_start_mm=-11.5,
    center_xy_mm=(0.0, 0.0),
)


def _needle(diameter_mm: float) -> Needle:
    """A 40 mm needle in soft tissue, 35° from the y axis in the image plane and rising 6°
    across the 1 mm slices."""
    a, e = math.radians(35.0), math.radians(6.0)
    u = np.array([math.sin(a) * math.cos(e), -math.cos(a) * math.cos(e), math.sin(e)])
    tip = np.array([3.0, 30.0, 0.3])
    return Needle(tuple(tip), tuple(tip - 40.0 * u), diameter_mm=diameter_mm)


def _errors(needle: Needle, clip: str, settings: DetectorSettings | None = None) -> tuple:
    """The tip's error along the needle (+: beyond it), the length's error (mm) and how many
    needle voxels are saturated."""
    vol = render_volume(GEOMETRY, needle, BODY, RenderOptions(noise_hu=20.0, seed=3, clip=clip))
    m = measure_needle(
        vol, needle.direction, needle_diameter_mm=needle.diameter_mm, settings=settings
    )
    along = float((m.tip_mm - needle.tip_mm) @ needle.direction)
    return along, m.length_mm - needle.length_mm, m.saturated_voxels


@pytest.mark.parametrize("diameter_mm", [1.27, 1.65])
def test_a_clipped_needle_is_as_long_as_it_is(diameter_mm: float) -> None:
    """18 G and 16 G needles, 110-160 voxels saturated: the ends of the clipped profile lie
    0.2-0.3 mm beyond the tip and the needle comes out 0.3-0.5 mm long; with the clip's shift
    taken off, the tip is within 0.12 mm and the length within 0.2 mm of the truth, as the same
    needle unclipped gives them."""
    needle = _needle(diameter_mm)
    along, length, saturated = _errors(needle, "12bit")
    plain_along, plain_length, _ = _errors(needle, "12bit", DetectorSettings(clip_ends=False))
    free_along, free_length, free_saturated = _errors(needle, "extended")
    assert saturated > 100 and free_saturated == 0
    assert plain_along > 0.2 and plain_length > 0.25  # what the shift is for
    assert abs(along) < 0.12 and abs(length) < 0.2
    assert abs(free_along) < 0.05 and abs(free_length) < 0.1


def test_the_blurred_disk_holds_the_needle_s_whole_signal() -> None:
    """Summed over the plane the blurred disk is 1, whatever its blur; with little blur it is
    flat over the disk, at one over its area, and next to nothing beyond it."""
    g = np.arange(-4.0, 4.0, 0.02) + 0.01
    uu, ww = (a.ravel() for a in np.meshgrid(g, g, indexing="ij"))
    for su, sw in ((0.3, 0.3), (0.4, 0.9)):
        total = float(blurred_disk(uu, ww, 0.635, su, sw).sum()) * 0.02**2
        assert total == pytest.approx(1.0, abs=0.01)
    sharp = blurred_disk(np.array([0.0, 0.3, 1.2]), np.zeros(3), 0.635, 0.02, 0.02)
    assert sharp[0] == pytest.approx(1.0 / (math.pi * 0.635**2), rel=0.05)
    assert sharp[1] == pytest.approx(sharp[0], rel=0.05)
    assert sharp[2] < 1e-3 * sharp[0]


#: the model needle's slice profile: a Gaussian of sigma 0.4 mm, as its blur in the image plane
SLICE_FWHM_MM = 0.4 * 2.0 * math.sqrt(2.0 * math.log(2.0))


def _model_needle(cap: float, stop_mm: float = 6.0) -> tuple:
    """The voxels of a model needle along x on a 0.5 mm grid, ending at x = 0 (its signal
    1e4 HU mm^2, its peak 5600 HU, blurred by 0.4 mm everywhere), capped at ``cap``; the grid
    stops at ``stop_mm``."""
    step = 0.5
    x, y, z = np.meshgrid(
        np.arange(-20.0, stop_mm, step) + 0.13,
        np.arange(-3.0, 3.01, step),
        np.arange(-3.0, 3.01, step),
        indexing="ij",
    )
    rel = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=1)
    section = 1e4 * blurred_disk(rel[:, 1], rel[:, 2], 0.635, 0.4, 0.4)
    signal = section * ndtr(-rel[:, 0] / 0.4)
    caps = np.full(len(signal), cap)
    return rel, np.minimum(signal, caps), caps


def _measured_end_and_shifts(rel: np.ndarray, w: np.ndarray, caps: np.ndarray) -> tuple:
    """A model needle along x (its voxels' offsets ``rel``, signal ``w`` and caps): its
    profile's end near x = 0, as the detector finds it, and the shifts the clip gives its ends
    (:class:`~needlect.detect.clipped_ends.ClipShifts`)."""
    axis, normal = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
    t = rel @ axis
    nodes, profile = end_profile(t, w, 0.5)
    plateau = float(np.median(profile[(nodes > -15.0) & (nodes < -5.0)]))
    end = profile_end_at(nodes, profile, plateau, 0.0, 1)
    shifts = clip_shifts_mm(
        rel,
        t,
        w,
        caps,
        (axis, normal),
        (0.5, SLICE_FWHM_MM, 1.27),
        (-20.0, end),
        profile_end_at,
        lambda tt, v: end_profile(tt, v, 0.5),
    )
    return end, shifts


@pytest.mark.parametrize("cap", [1500.0, 1e9])
def test_the_shift_is_what_the_clip_adds_to_the_profile_s_end(cap: float) -> None:
    """A model needle ending at x = 0, on a grid fine enough to show its profile: capped at
    1500 HU (a quarter of its unclipped peak) its profile's end lies beyond 0, and the shift found
    is that excess, to 0.05 mm; the signal on its axis falls to half of the cap further out,
    and the shift found for it is that, to 0.02 mm.  Uncapped, there is nothing to take off."""
    end, shifts = _measured_end_and_shifts(*_model_needle(cap))
    shift, on_axis = shifts.profile_mm[1], shifts.on_axis_mm[1]
    # where the model's value on its axis, capped, falls to half of the cap (finely sampled)
    x = np.arange(-3.0, 3.0, 0.001)
    peak = 1e4 * float(blurred_disk(np.zeros(1), np.zeros(1), 0.635, 0.4, 0.4)[0])
    on_axis_value = np.minimum(cap, peak * ndtr(-x / 0.4))
    half_of_cap = float(x[np.argmax(on_axis_value < 0.5 * min(cap, peak))])
    if cap < 1e8:
        assert end > 0.15  # the clip lengthens the profile
        assert end - shift == pytest.approx(0.0, abs=0.05)
        assert half_of_cap > 0.3  # and the signal on the axis more
        assert on_axis == pytest.approx(half_of_cap, abs=0.02)
    else:
        assert abs(end) < 0.05
        assert shift == 0.0 and on_axis == 0.0


def test_an_end_where_the_image_stops_keeps_its_place() -> None:
    """The same clipped model needle, its voxels stopping 0.13 mm past its end (the field of
    view's edge): there is nothing beyond to tell an end from an edge, and nothing is taken
    off."""
    _, shifts = _measured_end_and_shifts(*_model_needle(1500.0, stop_mm=0.3))
    assert shifts.profile_mm[1] == 0.0 and shifts.on_axis_mm[1] == 0.0
