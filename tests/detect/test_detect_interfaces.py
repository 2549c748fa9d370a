"""The needle measured whole where it crosses an interface, its edges named, metal told from a
ghost, and a sweep that checks itself: against the synthetic phantom's ground truth and
hand-made sweeps."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from needlect.calibrate import sweep_consistency
from needlect.detect import measure_needle
from needlect.errors import EXIT_MEASUREMENT_FAILED, NeedleNotFoundError
from needlect.synth.phantom import Clutter, Ellipse2D, Needle, body_clutter
from needlect.synth.random_interfaces import random_interface_phantom
from needlect.synth.render import RenderOptions, render_volume
from needlect.synth.scan_geometry import ScanGeometry
from needlect.synth.solids import Rod
from needlect.synth.study import PlannedScan
from tests.helpers.hardening import run_cli
from tests.helpers.studies import small_sweep_with

DOWN = np.array([0.0, 1.0, 0.0])
# an elliptical body under a 6 mm dense (800 HU) shell whose surface is steeply inclined where
# the vertical needle enters it from the air: the needle runs 10-20 mm inside the shell before
# it reaches the soft tissue
SHELL_BODY = Clutter(
    shapes=(
        Ellipse2D((0.0, 0.0), (90.0, 60.0), 800.0, name="shell"),
        Ellipse2D((0.0, 0.0), (84.0, 54.0), 40.0, name="tissue"),
    )
)


def _geometry(seed: int, rows: int = 256) -> ScanGeometry:
    return ScanGeometry(
        rows=rows,
        cols=256,
        pixel_mm=(0.8, 0.8),
        slice_thickness_mm=1.0,
        slice_spacing_mm=1.0,
        n_slices=14,
        z_start_mm=-7.0 + 0.37 * seed,
    )


@pytest.mark.parametrize(("seed", "x_mm"), [(0, 76.0), (1, 80.0), (2, -81.0), (3, 82.0)])
def test_needle_entering_from_the_air_through_an_inclined_shell_is_whole(
    seed: int, x_mm: float
) -> None:
    # root 100 mm up in the air, tip in the soft tissue under the shell: the thresholded part and
    # the longitudinal profile used to stop where the needle passes from the shell into the
    # tissue, 25-37 mm short of the tip, without a word
    needle = Needle.from_gauge((x_mm, 5.0, 0.3 * seed), (x_mm, -100.0, 0.3 * seed), 18)
    vol = render_volume(
        _geometry(seed), needle, SHELL_BODY, RenderOptions(noise_hu=15.0, seed=seed)
    )
    m = measure_needle(vol, ideal_direction=DOWN)
    assert abs(m.length_mm - needle.length_mm) < 1.0
    assert np.linalg.norm(m.root_mm - needle.root) < 0.5
    assert np.linalg.norm(m.tip_mm - needle.tip) < 0.8
    assert not m.root_at_edge and not m.tip_at_edge


def test_the_end_at_the_edge_of_the_field_of_view_is_named() -> None:
    # the root lies 40 mm above the top of the image: the needle leaves the field of view there
    needle = Needle.from_gauge((76.0, 5.0, 0.0), (76.0, -140.0, 0.0), 18)
    geo = replace(_geometry(0), rows=240)  # rows from y = -102.4 mm to +89.6 mm
    vol = render_volume(geo, needle, SHELL_BODY, RenderOptions(noise_hu=15.0, seed=5))
    m = measure_needle(vol, ideal_direction=DOWN)
    assert m.root_at_edge and not m.tip_at_edge
    assert any("edge of the field of view at its root" in w for w in m.warnings)
    assert np.linalg.norm(m.tip_mm - needle.tip) < 0.8
    assert m.root_mm[1] == pytest.approx(
        vol.voxel_to_patient(np.array([0.0, 0.0, 0.0]))[1], abs=1.5
    )


def test_a_faint_ghost_of_a_needle_is_not_metal() -> None:
    # the needle erased but for a faint rim: a needle-shaped object ~150 HU above its
    # surroundings, where a metal needle at 1 mm slices stands thousands above them
    ghost = replace(Needle.from_gauge((76.0, 5.0, 0.0), (76.0, -100.0, 0.0), 18), hu=260.0)
    vol = render_volume(_geometry(0), ghost, SHELL_BODY, RenderOptions(noise_hu=10.0, seed=6))
    with pytest.raises(NeedleNotFoundError, match="no metal needle"):
        measure_needle(vol, ideal_direction=DOWN)


@pytest.mark.parametrize("thickness_mm", [2.5, 5.0])
def test_a_needle_fainter_than_metal_is_measured_and_warned_of(thickness_mm: float) -> None:
    # a needle of 3000 HU (a phantom's plastic-and-steel stand-in, or a metal-artefact
    # reduction's output) stands 0.2-0.3 of what steel stands above its surroundings there
    needle = replace(Needle.from_gauge((76.0, 5.0, 0.3), (76.0, -100.0, 0.3), 18), hu=3000.0)
    geo = replace(
        _geometry(0), slice_thickness_mm=thickness_mm, slice_spacing_mm=thickness_mm, n_slices=8
    )
    geo = replace(geo, z_start_mm=-3.5 * thickness_mm)
    vol = render_volume(geo, needle, SHELL_BODY, RenderOptions(noise_hu=10.0, seed=7))
    m = measure_needle(vol, ideal_direction=DOWN)
    assert any(w.startswith("faint for a metal needle") for w in m.warnings)
    assert np.linalg.norm(m.tip_mm - needle.tip) < 1.0
    assert abs(m.z_ct_mm - 0.3) < 0.25 * thickness_mm


def _sweep(n: int = 11) -> dict[str, list]:  # type: ignore[type-arg]
    """A hand-made sweep: one 120 mm vertical needle translated along y_W (x, z move with it)."""
    y = [20.0 * k for k in range(n)]
    root = [np.array([50.0 - 0.98 * yw, -80.0, 10.0 + 0.17 * yw]) for yw in y]
    return {
        "y_w_mm": y,
        "directions": [DOWN.copy() for _ in y],
        "lengths_mm": [120.0 for _ in y],
        "tips_mm": [r + 120.0 * DOWN for r in root],
        "roots_mm": root,
        "tip_in_view": [True for _ in y],
        "root_in_view": [True for _ in y],
    }


def test_a_consistent_sweep_has_nothing_to_say() -> None:
    rng = np.random.default_rng(3)
    s = _sweep()
    s["lengths_mm"] = [v + rng.normal(0, 0.1) for v in s["lengths_mm"]]
    s["tips_mm"] = [p + rng.normal(0, 0.1, 3) for p in s["tips_mm"]]
    c = sweep_consistency(**s)
    assert c.contradictions == (None,) * 11 and c.warnings == ((),) * 11
    assert c.length_mm == pytest.approx(120.0, abs=0.1) and c.n_whole == 11


def test_the_sweep_names_a_short_needle_an_end_off_its_line_and_a_contradiction() -> None:
    s = _sweep()
    # scan 3: a piece, 4 mm short at its tip; scan 6: its root 2.5 mm off the roots' line
    s["lengths_mm"][2] = 116.0
    s["tips_mm"][2] = s["tips_mm"][2] - 4.0 * DOWN
    s["roots_mm"][5] = s["roots_mm"][5] + np.array([0.0, 0.0, 2.5])
    # scan 9: something 30 mm long along the slice normal, 90° off the needle
    s["directions"][8] = np.array([0.0, 0.0, 1.0])
    s["lengths_mm"][8] = 30.0
    c = sweep_consistency(**s)
    assert c.contradictions[8] is not None and "90.0° away" in c.contradictions[8]
    assert [i for i, r in enumerate(c.contradictions) if r] == [8]
    assert any("116.0 mm long, 4.0 mm shorter" in w for w in c.warnings[2])
    assert any("tip lies 4.0 mm off" in w for w in c.warnings[2])
    assert any("root lies 2.5 mm off" in w for w in c.warnings[5])
    assert not any(c.warnings[i] for i in (0, 1, 3, 4, 6, 7, 9, 10))


def test_a_wrong_y_w_is_named_with_the_y_w_that_fits() -> None:
    # scan 6's y_W mistyped (10 mm for 100 mm): its needle lies on the sweep's line, where
    # y_W = 100 mm puts it; a needle 30 mm beside the line (across it) is something else
    s = _sweep()
    y = list(s["y_w_mm"])
    y[5] = 10.0
    c = sweep_consistency(**{**s, "y_w_mm": y})
    assert [i for i, r in enumerate(c.contradictions) if r] == [5]
    reason = str(c.contradictions[5])
    assert "where y_W = 100.0 mm puts them, not at 10 mm" in reason and "y_w_mm" in reason
    assert reason.count("y_W = 100.0 mm") == 1  # the root says the same: said once
    s["roots_mm"][3] = s["roots_mm"][3] + np.array([0.0, 30.0, 0.0])
    s["tips_mm"][3] = s["tips_mm"][3] + np.array([0.0, 30.0, 0.0])
    c = sweep_consistency(**s)
    assert "measured something else" in str(c.contradictions[3])
    assert "y_w_mm" not in str(c.contradictions[3])


def test_four_scans_of_eleven_that_measured_something_else_leave_the_seven_standing() -> None:
    """Four scans whose tips and roots lie 40-130 mm off (a skull edge taken, as on a 2.5 mm
    tilted head series where only a 9 mm stub of a 20 G needle is in view): a least-squares line
    through all eleven ends lies far from every one, and trimmed from it, each scan lay more
    than 10 mm off and the whole sweep was left out. From the line the median of the ends
    gives, the four are the ones left out."""
    s = _sweep()
    rng = np.random.default_rng(5)
    for i, off in zip((1, 2, 6, 7), (120.0, 125.0, 65.0, 45.0), strict=True):
        shift = off * np.array([0.6, 0.6, 0.0]) + rng.normal(0.0, 5.0, 3)
        s["tips_mm"][i] = s["tips_mm"][i] + shift
        s["roots_mm"][i] = s["roots_mm"][i] + 0.9 * shift
    c = sweep_consistency(**s)
    assert [i for i, r in enumerate(c.contradictions) if r] == [1, 2, 6, 7]
    assert all("measured something else" in str(c.contradictions[i]) for i in (1, 2, 6, 7))
    assert not any(c.warnings[i] for i in (0, 3, 4, 5, 8, 9, 10))


def _about_x(direction: np.ndarray, deg: float) -> np.ndarray:
    """``direction`` turned by ``deg`` about the CT's x axis."""
    a = math.radians(deg)
    rot = np.array(
        [[1.0, 0.0, 0.0], [0.0, math.cos(a), -math.sin(a)], [0.0, math.sin(a), math.cos(a)]]
    )
    return rot @ direction


def test_an_axis_turned_beyond_the_papers_tolerance_is_left_out() -> None:
    """Of needles that agree exactly, one measured 3° turned (beyond eq. 25's 1.43°, short of
    5°) is left out of the fit, one 1° turned is only warned of."""
    s = _sweep()
    s["directions"][7] = _about_x(DOWN, 3.0)
    s["directions"][2] = _about_x(DOWN, 1.0)
    c = sweep_consistency(**s)
    assert [i for i, r in enumerate(c.contradictions) if r] == [7]
    assert "3.00° away" in str(c.contradictions[7]) and "measured turned" in str(
        c.contradictions[7]
    )
    assert any("1.00° away" in w for w in c.warnings[2])


def test_a_piece_at_the_edge_is_not_held_against_the_sweep() -> None:
    s = _sweep()
    s["lengths_mm"][4] = 90.0  # the root leaves the field of view: the length is not the needle's
    s["roots_mm"][4] = s["roots_mm"][4] + 30.0 * DOWN
    s["root_in_view"][4] = False
    c = sweep_consistency(**s)
    assert c.contradictions == (None,) * 11 and c.warnings == ((),) * 11
    assert c.n_whole == 10


def _turned(s: PlannedScan) -> PlannedScan:
    """The needle turned by 30° in the image plane about its middle: not the sweep's."""
    n = s.needles[0]
    mid = 0.5 * (np.asarray(n.tip_mm) + np.asarray(n.root_mm))
    half = 0.5 * float(np.linalg.norm(np.subtract(n.tip_mm, n.root_mm)))
    d = np.array([np.sin(np.radians(30.0)), np.cos(np.radians(30.0)), 0.0])
    return replace(
        s, needles=(replace(n, tip_mm=tuple(mid + half * d), root_mm=tuple(mid - half * d)),)
    )


def test_a_scan_that_contradicts_the_sweep_is_left_out_and_the_run_is_not_ok(
    tmp_path: Path,
) -> None:
    root = small_sweep_with(tmp_path / "study", {2: _turned}).root
    run = run_cli("calibrate", root, "--out", tmp_path / "out", "--json", "-")
    assert run.returncode == EXIT_MEASUREMENT_FAILED and "Traceback" not in run.stderr
    assert "[[scan]] #3" in run.stderr and "away from the sweep's other needles" in run.stderr
    doc = json.loads(run.stdout)
    assert doc["ok"] is False and doc["n_used"] == 4
    assert doc["scans"][2]["rejected"] and not doc["scans"][2]["used_in_fit"]
    assert doc["theta_r_deg"] == pytest.approx(-10.08, abs=0.1)
    assert doc["sweep_consistency"]["n_whole"] == 5


def test_a_verification_needle_measured_short_is_named() -> None:
    from needlect.calibrate import length_consistency

    lengths = [80.0, 80.2, 79.9, 74.5, 80.1, 62.0, 40.0]
    whole = [True, True, True, True, True, False, True]
    length, _, n_whole, reasons, notes = length_consistency(lengths, whole)
    assert length == pytest.approx(80.0, abs=0.1) and n_whole == 6
    assert any("74.5 mm long, 5.5 mm shorter" in w for w in notes[3])
    assert reasons[6] and "40.0 mm long" in reasons[6][0]
    assert not notes[5] and not reasons[5]  # an end at the edge: its length is not the needle's
    assert not any(notes[i] or reasons[i] for i in (0, 1, 2, 4))


@pytest.mark.parametrize("index", [36, 85])
def test_a_needle_cut_in_two_by_streaks_is_one_needle(index: int) -> None:
    """Random interface phantoms 36 and 85: streaks cut the needle where it crosses the skin
    and a rib (36: 1 mm slices; 85: 5 mm slices 7.5 mm apart, its root beyond the field of
    view) into two collinear pieces, which are one needle, not two needle-like objects."""
    from needlect.synth.random_interfaces import random_interface_phantom

    p = random_interface_phantom(index)
    vol = render_volume(p.geometry, p.needle, p.clutter, p.options)
    m = measure_needle(
        vol, ideal_direction=p.needle.direction, needle_diameter_mm=p.needle.diameter_mm
    )
    assert float(np.linalg.norm(m.tip_mm - p.needle.tip)) < 1.0
    if p.root_in_view:
        assert abs(m.length_mm - p.needle.length_mm) < 1.0
    else:
        assert m.root_at_edge


def test_a_tip_in_a_rib_on_thick_slices_is_where_the_needle_ends() -> None:
    """On 5 mm slices a tip that ends 3.7 mm inside a rib: the rib goes on past the tip at half
    the needle's excess over the tissue beside it.  A tube reaching 1.5 slice thicknesses across
    the slices held the rib whole, its shell beyond it, and the tip came out at the rib's far
    side, 4.2 mm long; reaching as far as the needle's slice profile, the tube's shell holds the
    rib and its planar background takes it away."""
    from needlect.synth.random_interfaces import random_interface_phantom

    p = random_interface_phantom(16)
    assert p.truth["tip_in"] == "rib" and p.params["thickness_mm"] == 5.0
    vol = render_volume(p.geometry, p.needle, p.clutter, p.options)
    m = measure_needle(
        vol, ideal_direction=p.needle.direction, needle_diameter_mm=p.needle.diameter_mm
    )
    assert float(np.linalg.norm(m.tip_mm - p.needle.tip)) < 0.5, m.warnings
    assert not [w for w in m.warnings if "two steps" in w]


def test_a_tip_whose_signal_falls_in_two_steps_is_warned_of() -> None:
    """The needle's line goes on past its tip as something thin at 55 % of its excess for 4 mm
    (the needle's own partial volume in bone, or a bony ridge along it): the signal falls in two
    steps, the half-maximum lies at the second, and which step is the tip the signal cannot say.
    It is warned of, with how far in the first step lies."""
    needle = Needle.from_gauge((5.0, -15.0, 0.3), (5.0, -75.0, 0.3), 18)
    beyond = replace(needle, root_mm=needle.tip_mm, tip_mm=(5.0, -11.0, 0.3), hu=0.55 * needle.hu)
    geometry = ScanGeometry(
        rows=160,
        cols=160,
        pixel_mm=(1.0, 1.0),
        slice_thickness_mm=2.5,
        slice_spacing_mm=2.5,
        n_slices=16,
        z_start_mm=-20.0,
        center_xy_mm=(0.0, -20.0),
    )
    body = body_clutter(half_width_mm=70.0, half_height_mm=55.0, fat_mm=8.0)
    options = RenderOptions(noise_hu=10.0, seed=3, clip="none")
    vol = render_volume(geometry, (needle, beyond), body, options)
    m = measure_needle(vol, ideal_direction=needle.direction)
    (warning,) = [w for w in m.warnings if "falls in two steps" in w]
    assert warning.startswith("the needle's tip is not found for sure")
    inside = float(warning.split("to about half for ")[1].split(" mm")[0])
    # the true tip lies at the first step, about as far in as the warning says
    t_true = float((np.asarray(needle.tip_mm) - m.tip_mm) @ m.direction)
    assert t_true < -3.0
    assert abs(-t_true - inside) < 1.0


def test_two_needle_like_objects_told_apart_by_the_ideal_direction() -> None:
    """A straight wire as long and as bright as the needle, 40° off it: alone the two are
    ambiguous; told the needle's ideal direction (the robot's, within a few degrees), the
    detector takes the needle and says what it set aside."""
    geometry = ScanGeometry(
        rows=256,
        cols=256,
        pixel_mm=(0.8, 0.8),
        slice_thickness_mm=2.5,
        slice_spacing_mm=2.5,
        n_slices=12,
        z_start_mm=-15.0,
    )
    needle = Needle.from_gauge((-30.0, 40.0, 0.3), (-30.0, -50.0, 0.3), 18)
    a = math.radians(40.0)
    d = np.array([math.sin(a), math.cos(a), 0.0])
    c = np.array([35.0, 0.0, 0.3])
    wire = Rod(tuple(c - 42.0 * d), tuple(c + 42.0 * d), 0.635, name="wire")
    body = Clutter(
        shapes=(Ellipse2D((0.0, 10.0), (90.0, 60.0), 40.0, name="tissue"),), solids=(wire,)
    )
    vol = render_volume(geometry, needle, body, RenderOptions(noise_hu=15.0, seed=1))
    with pytest.raises(NeedleNotFoundError, match="two needle-like objects"):
        measure_needle(vol)
    m = measure_needle(vol, ideal_direction=DOWN)
    assert np.linalg.norm(m.tip_mm - needle.tip) < 0.5
    assert np.linalg.norm(m.root_mm - needle.root) < 0.5
    (note,) = [w for w in m.warnings if w.startswith("another needle-like object")]
    assert "40° off it" in note and "(0° off it) is taken" in note
    # a wire only 10° off the needle is not told apart by the direction: still ambiguous
    a = math.radians(10.0)
    d = np.array([math.sin(a), math.cos(a), 0.0])
    near = Rod(tuple(c - 42.0 * d), tuple(c + 42.0 * d), 0.635, name="wire")
    body = replace(body, solids=(near,))
    vol = render_volume(geometry, needle, body, RenderOptions(noise_hu=15.0, seed=1))
    with pytest.raises(NeedleNotFoundError, match="two needle-like objects"):
        measure_needle(vol, ideal_direction=DOWN)


@pytest.mark.parametrize(("seed", "index"), [(11, 39), (7, 66), (2024, 44)])
def test_a_tip_whose_bony_surroundings_the_background_misses_is_warned_of(
    seed: int, index: int
) -> None:
    """Random interface phantoms whose tip is 0.55-1.35 mm off along the needle, in a rib or a
    vertebral body: the bone beside the tip leaves 20-24 % of the needle's own signal per
    section that the tube's planar background does not follow, and the scan says that the tip
    is not found for sure."""
    p = random_interface_phantom(index, seed)
    vol = render_volume(p.geometry, p.needle, p.clutter, p.options)
    m = measure_needle(
        vol, ideal_direction=p.needle.direction, needle_diameter_mm=p.needle.diameter_mm
    )
    off = float(np.linalg.norm(m.tip_mm - p.needle.tip))
    assert off > 0.5  # the case this guards: a tip the surroundings move
    said = "the needle's tip is not found for sure: thin structures beside it"
    assert any(w.startswith(said) for w in m.warnings), m.warnings


@pytest.mark.parametrize(("seed", "index"), [(7, 85), (7, 15)])
def test_a_tilt_the_slices_cannot_tell_bounds_the_ends_across_them(seed: int, index: int) -> None:
    """Random interface phantoms on 3-5 mm gapped slices whose needle rises too little across
    them for their sampling bias to be told from its tilt: the direction is 0.4-1.1° off across
    the slices and the tip 0.7-1.3 mm off across them.  The direction's warning gives the bound
    its tilt puts on the ends' place across the slices, and the tip lies within it."""
    p = random_interface_phantom(index, seed)
    vol = render_volume(p.geometry, p.needle, p.clutter, p.options)
    m = measure_needle(
        vol, ideal_direction=p.needle.direction, needle_diameter_mm=p.needle.diameter_mm
    )
    said = [w for w in m.warnings if "the tip and the root may each lie up to" in w]
    assert len(said) == 1, m.warnings
    bound_mm = float(said[0].split("may each lie up to ")[1].split(" mm")[0])
    normal = vol.slice_normal
    across = abs(float((m.tip_mm - p.needle.tip) @ normal))
    assert across > 0.5  # the case this guards: a tip off across the slices
    assert across <= bound_mm


@pytest.mark.parametrize(("seed", "index"), [(2024, 60), (2024, 73), (11, 20)])
def test_a_flattened_rise_on_gapped_thin_slices_is_bounded(seed: int, index: int) -> None:
    """Random interface phantoms on 2.5-3 mm slices 1.5 spacings apart, where the slice-profile
    model is not used: the centroid of a needle near a slice plane sticks to it, the rise is
    measured at 0.18-0.24 spacings, under the quarter from which the slices' sampling bias was
    bounded, and the direction came out 0.6-1.0° off at 4-9 of its own standard errors, without
    a word.  On a gapped stack the bound is given whatever the measured rise, and it holds."""
    p = random_interface_phantom(index, seed)
    vol = render_volume(p.geometry, p.needle, p.clutter, p.options)
    m = measure_needle(
        vol, ideal_direction=p.needle.direction, needle_diameter_mm=p.needle.diameter_mm
    )
    err = math.degrees(math.acos(min(1.0, float(m.direction @ p.needle.direction))))
    assert err > 3.0 * m.direction_se_deg and m.rise_spacings < 0.25  # the case
    assert m.direction_bias_bound_deg is not None and err <= m.direction_bias_bound_deg
    assert any(w.startswith("the direction across the slices may be off") for w in m.warnings)
