"""A needle on pixels much wider than itself, along a pixel column (as on the 3 mm pelvis of
``../shared/realct``): a pixel integrates what lies in it, so a 1.27 mm needle anywhere within
the middle of a 3 mm column gives the same image, and its place across the axis is not in the
image.  The phantom's truth says where it is; the measurement must say that it cannot tell."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from needlect.detect import NeedleMeasurement, measure_needle
from needlect.synth.phantom import Needle, Sphere, body_clutter
from needlect.synth.render import RenderOptions, render_volume
from needlect.synth.scan_geometry import ScanGeometry
from needlect.volume import CTVolume

BODY = body_clutter((0.0, 35.0), 60.0, 45.0, fat_mm=8.0, bed=False)
OPTIONS = RenderOptions(noise_hu=15.0, seed=1)


def _column_centre_x_mm(volume: CTVolume) -> float:
    """The x of the pixel column centre nearest x = 0."""
    col = float(volume.patient_to_voxel(np.array([[0.0, 0.0, 0.7]]))[0][2])
    x = volume.voxel_to_patient(np.array([[0.0, 0.0, float(round(col))]]))[0][0]
    return float(x)


def _geometry(pixel_mm: float) -> ScanGeometry:
    """150 mm across on ``pixel_mm`` pixels, twelve 3 mm slices."""
    n = round(150.0 / pixel_mm)
    return ScanGeometry(
        rows=n,
        cols=n,
        pixel_mm=(pixel_mm, pixel_mm),
        slice_thickness_mm=3.0,
        slice_spacing_mm=3.0,
        n_slices=12,
        z_start_mm=-16.5,
        center_xy_mm=(0.0, 0.0),
    )


def _measured(pixel_mm: float, phase_px: float) -> tuple[float, tuple[str, ...]]:
    """A vertical 1.27 mm needle ``phase_px`` pixels off a column centre, on ``pixel_mm``
    pixels: the tip's error across the needle (mm) and the warnings."""
    geometry = _geometry(pixel_mm)
    x = _column_centre_x_mm(render_volume(geometry, (), BODY, OPTIONS)) + phase_px * pixel_mm
    needle = Needle((x, 30.0, 0.7), (x, -50.0, 0.7))
    m = measure_needle(render_volume(geometry, needle, BODY, OPTIONS), needle.direction)
    return float(m.tip_mm[0] - needle.tip_mm[0]), m.warnings


def _unresolved(warnings: tuple[str, ...]) -> list[str]:
    return [w for w in warnings if "gives much the same image anywhere within it" in w]


def test_a_needle_within_one_wide_pixel_column_is_warned_of_with_its_bound() -> None:
    """0.9 mm off the centre of a 3 mm column, the needle is measured at the centre (0.9 mm
    off, with nothing in the standard errors to say so): the warning says that it may be off by
    up to half of what the column leaves beside it, and that bound holds."""
    across, warnings = _measured(3.0, 0.3)
    assert abs(across) > 0.5  # the image does not hold its place: the fault is there
    said = _unresolved(warnings)
    assert len(said) == 1, warnings
    assert "off by up to 0.9 mm across the needle" in said[0]
    assert abs(across) <= 0.5 * (3.0 - 1.27) + 0.05


@pytest.mark.parametrize("phase_px", [0.0, 0.3])
def test_pixels_that_resolve_the_needle_give_no_such_warning(phase_px: float) -> None:
    """On the phantom's 0.8 mm pixels the needle spreads over several columns: its place is
    measured, to well within the tip's 0.5 mm target, and nothing is said."""
    across, warnings = _measured(0.8, phase_px)
    assert abs(across) < 0.15
    assert not _unresolved(warnings), warnings


def test_pixels_that_leave_less_room_than_the_tip_target_give_no_such_warning() -> None:
    """On 2 mm pixels the needle has 0.37 mm of room either side in a column: it is measured
    within the tip's 0.5 mm target wherever it lies there, and nothing is said."""
    across, warnings = _measured(2.0, 0.15)
    assert 0.2 < abs(across) < 0.5
    assert not _unresolved(warnings), warnings


def test_a_needle_in_the_air_between_two_wide_columns_is_metal() -> None:
    """An 18 G needle mostly in the air, straddling two 3 mm pixel columns on 3 mm slices: its
    pixels are mostly air, and it stands little above soft tissue, far less than a needle on
    fine pixels does; it is measured whole, as metal.  (On the pelvis of ``../shared/realct`` one
    scan's needle so placed was refused as not metal, measured against the fine pixels' figure,
    where a bony edge competed with it; this scene has no such rival, and passes either way: it
    guards the measurement, the real sweep of ``benchmarks/realbg.py --random`` shows the
    fault.)"""
    pixel_mm = 3.0
    geometry = _geometry(pixel_mm)
    x = _column_centre_x_mm(render_volume(geometry, (), BODY, OPTIONS)) + 0.5 * pixel_mm
    needle = Needle((x, 0.0, 0.7), (x, -70.0, 0.7))  # the body's top is at y = -10 mm
    # a coarse matrix's kernel blurs by a fraction of its pixel (synth --background: 0.4 pixel)
    blurred = RenderOptions(noise_hu=15.0, seed=1, kernel_sigma_mm=0.4 * pixel_mm)
    volume = render_volume(geometry, needle, BODY, blurred)
    m = measure_needle(volume, needle.direction)
    assert abs(m.length_mm - needle.length_mm) < 3.0
    assert not any(w.startswith("faint for a metal needle") for w in m.warnings)


def _needle_by_gas(pixel_mm: float, diameter_mm: float) -> tuple[Needle, NeedleMeasurement]:
    """A vertical needle from the air 20 mm into the body, its tip in a gas pocket (a 2.5 mm
    sphere of -700 HU centred 1 mm beside the tip) on ``pixel_mm`` pixels and 3 mm slices, the
    kernel's blur a coarse matrix's (0.4 pixel), and its measurement (told its diameter)."""
    geometry = _geometry(pixel_mm)
    x = _column_centre_x_mm(render_volume(geometry, (), BODY, OPTIONS))
    needle = Needle((x, 10.0, 0.7), (x, -70.0, 0.7), diameter_mm=diameter_mm)
    gas = Sphere((x + 1.0, 10.0, 0.7), 2.5, hu=-700.0)
    blurred = RenderOptions(noise_hu=15.0, seed=1, kernel_sigma_mm=0.4 * pixel_mm)
    volume = render_volume(geometry, needle, replace(BODY, specks=(gas,)), blurred)
    return needle, measure_needle(volume, needle.direction, needle_diameter_mm=diameter_mm)


def _about_the_ends(warnings: tuple[str, ...]) -> list[str]:
    return [w for w in warnings if "off along the needle, and its length twice that" in w]


def test_a_tip_in_a_gas_pocket_on_wide_pixels_is_warned_of_along_the_needle() -> None:
    """On 3 mm pixels an 18 G needle's tip in a gas pocket: the tip's pixel is mostly gas, the
    needle's signal falls to half a millimetre early and the needle is measured more than 1 mm
    short (a piece, as on the pelvis of ``../shared/realct``).  The scan says that its ends are
    placed only to about 0.45 of a pixel along the needle, and that bound holds."""
    needle, m = _needle_by_gas(3.0, 1.27)
    along = float((m.tip_mm - needle.tip) @ needle.direction)
    assert along < -0.5 and m.length_mm < needle.length_mm - 1.0  # the fault is there
    said = _about_the_ends(m.warnings)
    assert len(said) == 1, m.warnings
    assert "up to about 1.4 mm off along the needle" in said[0]
    assert abs(along) <= 1.35 and abs(m.length_mm - needle.length_mm) <= 2.7


@pytest.mark.parametrize(("pixel_mm", "diameter_mm"), [(3.0, 1.65), (0.8, 1.27)])
def test_pixels_under_twice_the_needle_say_nothing_of_its_ends(
    pixel_mm: float, diameter_mm: float
) -> None:
    """A 16 G needle on 3 mm pixels (1.8 times narrower: on the pelvis its ends lie within
    0.44 mm) and an 18 G needle on the phantom's 0.8 mm pixels, each tip in the same gas pocket:
    the tip is within the 0.5 mm target along the needle, and nothing is said of the ends."""
    needle, m = _needle_by_gas(pixel_mm, diameter_mm)
    assert abs(float((m.tip_mm - needle.tip) @ needle.direction)) < 0.5
    assert not _about_the_ends(m.warnings), m.warnings
