"""The choice looks on below what first looks like a needle when that lies far off the ideal
direction, and below the levels the brightest metal sets.  Two random interface phantoms of
``needlect.synth.random_interfaces`` (seed 7, not the seed of the benchmark's tables) showed
each fault: their truth says where the needle is."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from needlect.detect import measure_needle
from needlect.detect.candidates import Candidate, make_candidate
from needlect.detect.choice import (
    LOWER_LEVEL_STEP,
    LOWEST_METAL_SHARE,
    _angle_deg,
    _down_to_metal,
    _in_slice_along_ideal,
    _near_below,
)
from needlect.synth.phantom import Needle, body_clutter
from needlect.synth.random_interfaces import random_interface_phantom
from needlect.synth.render import RenderOptions, render_volume
from needlect.synth.scan_geometry import ScanGeometry
from needlect.synth.solids import Rod, loop_points, wire_rods
from needlect.volume import CTVolume, SeriesIdentity


def _measured(index: int) -> tuple[float, float, tuple[str, ...]]:
    """Phantom ``index`` of seed 7 measured as a manifest tells it (ideal direction and
    diameter): the direction's error (deg), the tip's (mm) and the warnings."""
    p = random_interface_phantom(index, 7)
    nd = p.needle
    vol = render_volume(p.geometry, nd, p.clutter, p.options)
    m = measure_needle(vol, nd.direction, needle_diameter_mm=nd.diameter_mm)
    angle = math.degrees(math.acos(min(1.0, abs(float(m.direction @ nd.direction)))))
    return angle, float(np.linalg.norm(m.tip_mm - np.asarray(nd.tip_mm))), m.warnings


def test_an_ecg_lead_off_the_ideal_direction_does_not_stand_in_for_the_needle() -> None:
    """An ECG lead along z on the skin looks like a needle at a level where the needle, crossing
    3 mm slices 1.5 mm apart, is still in pieces: it was measured instead, 87° off the ideal
    direction, its tip 44 mm off.  The needle shows one level lower and is taken, with a note
    of what was passed over."""
    angle, tip_err, warnings = _measured(33)
    assert angle < 0.5
    assert tip_err < 0.5
    assert any("stands out more than the needle" in w and "90° off" in w for w in warnings)


@pytest.mark.parametrize("index", [6, 69])
def test_a_thin_needle_beside_bright_metal_is_found(index: int) -> None:
    """A 0.9 mm needle on 3-5 mm slices beside a stent and an implant: every level the
    brightest structures set lay above the needle, and the scan was refused as holding no
    needle.  The levels go on down to half of what such a needle stands above soft tissue."""
    angle, tip_err, _ = _measured(index)
    assert angle < 1.0
    assert tip_err < 0.5


@pytest.mark.parametrize("index", [8, 33])
def test_an_object_far_off_the_ideal_direction_is_never_taken_without_a_word(index: int) -> None:
    """Phantom 8 (a rib, an ECG lead and a stent beside a needle on 5 mm slices 6 mm apart) and
    33 of seed 7: whatever is taken is within 15° of the ideal direction or said not to be."""
    angle, _, warnings = _measured(index)
    said = any("no needle-like metal object lies within 15°" in w for w in warnings)
    assert angle < 15.0 or said, warnings


def test_what_is_taken_far_off_the_ideal_direction_is_said_once() -> None:
    """An ECG lead along z and no needle: the lead is still taken (as the first found), and the
    scan says, once, how far off the ideal direction it points."""
    geometry = ScanGeometry(
        rows=160,
        cols=160,
        pixel_mm=(1.0, 1.0),
        slice_thickness_mm=3.0,
        slice_spacing_mm=1.5,
        n_slices=18,
        z_start_mm=-12.75,
    )
    lead = wire_rods(np.array([[-20.0, 0.0, -5.0], [-20.0, 0.0, 8.0]]), 0.8, name="ECG lead")
    body = body_clutter((0.0, 35.0), 60.0, 45.0, fat_mm=8.0, bed=False)
    vol = render_volume(
        geometry, (), replace(body, solids=lead), RenderOptions(noise_hu=15.0, seed=3)
    )
    m = measure_needle(vol, np.array([0.0, 1.0, 0.0]), needle_diameter_mm=0.8)
    assert abs(float(m.direction[2])) > 0.99  # the lead, along z
    said = [w for w in m.warnings if "no needle-like metal object lies within 15°" in w]
    assert len(said) == 1 and "points 90° off it" in said[0], m.warnings


def test_the_levels_go_on_down_to_half_of_a_needles_metal() -> None:
    """Hand-computed: from 2000 HU in steps of 0.7 down to half of 1000 HU (500), never below
    the floor."""
    assert LOWER_LEVEL_STEP == 0.7 and LOWEST_METAL_SHARE == 0.5
    assert _down_to_metal([4000.0, 2000.0], 100.0, 1000.0) == pytest.approx(
        [4000.0, 2000.0, 1400.0, 980.0, 686.0]
    )
    assert _down_to_metal([4000.0, 2000.0], 1500.0, 1000.0) == [4000.0, 2000.0]
    assert _down_to_metal([], 100.0, 1000.0) == []


def _bone_sheets_scene(
    thickness_mm: float, tilt_deg: float, gauge: int, z_mm: float = 3.0
) -> tuple[CTVolume, Needle]:
    """Thick slices (7 mm at 18.5° tilt: a GE head's top) through three sheets of cortical bone
    (2500 HU, 2 mm thick, 24 mm across the slices) that lie 88° off a vertical needle, whose
    tip touches a bony shell (an elliptic tube of that bone, 24 by 8 mm, 24 mm long, across the
    needle)."""
    n_slices = round(98.0 / thickness_mm)
    geometry = ScanGeometry(
        rows=256,
        cols=256,
        pixel_mm=(0.8, 0.8),
        slice_thickness_mm=thickness_mm,
        slice_spacing_mm=thickness_mm,
        n_slices=n_slices,
        z_start_mm=-45.0,
        gantry_tilt_deg=tilt_deg,
    )
    body = body_clutter((0.0, 35.0), 80.0, 60.0, fat_mm=8.0, bed=False)
    needle = Needle.from_gauge((5.0, 10.0, z_mm), (5.0, -50.0, z_mm), gauge)
    sheets: list[Rod] = []
    for y0, z0 in [(40.0, -20.0), (50.0, 10.0), (30.0, 25.0)]:  # bone edges along x
        for dz in np.arange(-12.0, 12.1, 1.0):
            line = np.array([[-60.0, y0, z0 + dz], [60.0, y0 + 5.0, z0 + 3.0 + dz]])
            sheets += wire_rods(line, 2.0, hu=2500.0, name="bone edge")
    for dz in np.arange(-12.0, 12.1, 1.0):  # the shell the tip touches
        loop = loop_points((5.0, 14.0, z_mm + dz), (12.0, 4.0), n=16)
        sheets += wire_rods(loop, 2.0, hu=2500.0, name="shell")
    bone = tuple(replace(r, metal=False) for r in sheets)
    vol = render_volume(
        geometry, needle, replace(body, solids=bone), RenderOptions(noise_hu=15.0, seed=4)
    )
    return vol, needle


def test_a_piece_of_the_needle_below_far_off_bone_edges_is_the_needle() -> None:
    """7 mm slices at 18.5° tilt, as a GE head's top: the vertical needle crosses them and
    shows as a piece in each, standing out less than three sheets of cortical bone that lie 88°
    off the ideal direction, and its tip touches a bony shell.  The edges were passed over and
    looked below, where the needle joins the shell and is no needle-like object any more: the
    scan was refused as holding two needle-like objects (the edges), or, on a GE head, a skull's
    edge 50° off was taken.  The needle's piece near the ideal direction, at the level where the
    edges stand out, is taken."""
    vol, needle = _bone_sheets_scene(7.0, 18.5, 18)
    m = measure_needle(vol, ideal_direction=needle.direction, ideal_within_deg=5.0)
    angle = math.degrees(math.acos(min(1.0, abs(float(m.direction @ needle.direction)))))
    assert angle < 0.5
    assert any("stands out more than the needle" in w and "88° off" in w for w in m.warnings)
    # the tip against the shell: found within a few millimetres, and said to be unsure
    assert np.linalg.norm(m.tip_mm - needle.tip) < 3.0
    assert any("tip is not found for sure" in w for w in m.warnings), m.warnings


@pytest.mark.parametrize(
    ("thickness_mm", "tilt_deg", "gauge"),
    [(10.0, 18.5, 18), (7.0, 12.0, 18), (7.0, 0.0, 18), (10.0, 12.0, 18), (7.0, 18.5, 20)],
)
def test_a_needle_whose_tip_touches_a_bony_shell_is_chosen_and_ends_at_the_shell(
    thickness_mm: float, tilt_deg: float, gauge: int
) -> None:
    """The scene above, varied.  Where the needle joins the shell it touches, their component
    holds more of the shell's signal than of the needle's, and the line the component's
    brighter voxels gave lay along the shell: the scan was refused as holding two needle-like
    objects (the bone edges; 7 mm slices at 0° and 12° tilt, 10 mm at 12°), or the binned
    copy, on which the needle never shows needle-like, measured a bone edge 88° off (10 mm at
    18.5°).  Completed along its axis, the needle went on through the shell's walls, its tip
    10-11 mm beyond the true one without a word (a 20 G needle on 7 mm slices).  The needle is
    taken, its tip within 3 mm, and where that is more than the needle's length target, said."""
    vol, needle = _bone_sheets_scene(thickness_mm, tilt_deg, gauge)
    m = measure_needle(
        vol,
        ideal_direction=needle.direction,
        ideal_within_deg=5.0,
        needle_diameter_mm=needle.diameter_mm,
    )
    angle = math.degrees(math.acos(min(1.0, abs(float(m.direction @ needle.direction)))))
    assert angle < 1.0
    tip_err = float(np.linalg.norm(m.tip_mm - needle.tip))
    assert tip_err < 3.0
    if tip_err > 1.0:
        assert any("tip is not found for sure" in w for w in m.warnings), m.warnings


def _tilted_slab(tilt_deg: float) -> CTVolume:
    """Three slices 7 mm apart, gantry-tilted by ``tilt_deg`` about x: the row index runs along
    the slice plane's (0, cos, sin) direction, the column index along x."""
    t = math.radians(tilt_deg)
    rows = np.array([0.0, math.cos(t), math.sin(t)])
    normal = np.cross(np.array([1.0, 0.0, 0.0]), rows)
    return CTVolume(
        hu=np.zeros((3, 120, 60), dtype=np.float32),
        slice_origins_mm=np.array([k * 7.0 * normal for k in range(3)]),
        row_axis=rows,
        col_axis=[1.0, 0.0, 0.0],
        pixel_spacing_mm=(0.8, 0.8),
        slice_thickness_mm=7.0,
        identity=SeriesIdentity("hand-made"),
    )


def _piece(volume: CTVolume, voxels: list[tuple[int, int, int]]) -> Candidate:
    vx = np.array(voxels, dtype=np.int64)
    excess = np.zeros(volume.shape, dtype=np.float32)
    excess[vx[:, 0], vx[:, 1], vx[:, 2]] = 1000.0
    return make_candidate(volume, excess, vx, 100.0)


def test_a_piece_in_one_slice_along_the_ideal_directions_projection_may_be_the_needle() -> None:
    """Hand-made, on 7 mm slices tilted 18.5° about x, the ideal direction straight down y: a
    piece along the rows of one slice lies 18.5° off it (the tilt), along its projection onto
    the slice plane, and may be the needle's piece; the same piece 30° off the rows in the
    slice plane, or a piece along the rows over two slices, is not such a piece."""
    vol = _tilted_slab(18.5)
    ideal = np.array([0.0, 1.0, 0.0])
    along_rows = _piece(vol, [(1, r, 30) for r in range(20, 60)])
    assert _angle_deg(along_rows.axis, ideal) == pytest.approx(18.5, abs=0.01)
    assert _in_slice_along_ideal(vol, along_rows, ideal, 5.0)
    turned = _piece(
        vol, [(1, 20 + r, 30 + round(r * math.tan(math.radians(30.0)))) for r in range(40)]
    )
    assert not _in_slice_along_ideal(vol, turned, ideal, 5.0)
    two_slices = _piece(
        vol, [(1, r, 30) for r in range(20, 40)] + [(2, r, 30) for r in range(40, 60)]
    )
    assert not _in_slice_along_ideal(vol, two_slices, ideal, 5.0)


def test_nothing_fainter_below_a_piece_that_may_be_the_needles_is_kept() -> None:
    """Hand-made: a one-slice piece along the ideal direction's projection (18.5° off it) tops
    a level, a line along the ideal direction across the slices lies below it (as a GE head's
    skull edge 4° off it, 40 times fainter than the needle's piece, which the search took over
    it); nothing is kept below the piece.  Below a bone edge 90° off, the same line is kept."""
    vol = _tilted_slab(18.5)
    vol = replace(vol, hu=np.full(vol.shape, 3000.0, dtype=np.float32))  # metal-bright voxels
    ideal = np.array([0.0, 1.0, 0.0])
    piece = _piece(vol, [(1, r, 30) for r in range(20, 60)])
    # the faint line: straight down y, through the three slices' voxels
    points = np.array([4.0, 5.0, 10.0]) + np.outer(np.arange(-40.0, 40.0, 0.4), [0.0, 1.0, 0.0])
    vox = np.rint(vol.patient_to_voxel(points)).astype(np.int64)
    inside = np.all((vox >= 0) & (vox < np.array(vol.shape)), axis=1)
    line = _piece(vol, sorted({tuple(int(i) for i in v) for v in vox[inside]}))
    edge = _piece(vol, [(1, 90, c) for c in range(5, 55)])
    assert _angle_deg(line.axis, ideal) < 5.0
    assert _angle_deg(edge.axis, ideal) > 85.0
    least = 150.0
    assert _near_below(vol, [piece, line], [], ideal, least, 5.0) is None
    assert _near_below(vol, [edge, line], [], ideal, least, 5.0) is line
