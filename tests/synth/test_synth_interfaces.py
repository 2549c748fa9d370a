"""The phantom's interfaces (skin entry, bone, other metal) against independent truths: the
ellipse's geometry by hand, HU sampled where truth.json says each material is, conservation of
partial volume, determinism per seed; and the detector on them (the whole needle,
chosen beside an ECG lead)."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from needlect.app.cli import main
from needlect.calibrate import angle_error_deg
from needlect.detect import NeedleMeasurement, measure_needle
from needlect.synth.phantom import (
    Clutter,
    Ellipse2D,
    Needle,
    Rect2D,
    axis_segments,
    body_clutter,
    entry_angle_deg,
)
from needlect.synth.render import RenderOptions, render_volume, rod_occupancy
from needlect.synth.scan_geometry import ScanGeometry
from needlect.synth.solids import (
    CANCELLOUS_HU,
    CORTICAL_HU,
    Rod,
    bone_rod,
    clip_rod,
    loop_points,
    stent_rods,
    wire_rods,
)
from needlect.synth.study import PlannedScan, ScanPlan
from needlect.synth.sweep import offset_sweep_plan
from needlect.synth.sweep_interfaces import BONE_NAMES, SweepInterfaces
from needlect.volume import CTVolume

#: a sweep small enough to render in a second per scan: 160 px of 1.6 mm (256 mm across)
SMALL = {"rows": 160, "cols": 160, "pixel_mm": 1.6, "thickness_mm": 2.5, "n_slices": 12}
SKIN = SweepInterfaces(skin_entry=True)
QUIET = RenderOptions(noise_hu=0.0)


def _hu_at(vol: CTVolume, point_mm: np.ndarray) -> float:
    """HU of the voxel nearest ``point_mm`` (LPS mm)."""
    k, r, c = (round(float(v)) for v in vol.patient_to_voxel(point_mm[None, :])[0])
    return float(vol.hu[k, r, c])


def _max_near(vol: CTVolume, point_mm: np.ndarray, px: int = 1) -> float:
    """The largest HU within ``px`` pixels in-plane of the voxel nearest ``point_mm``."""
    k, r, c = (round(float(v)) for v in vol.patient_to_voxel(point_mm[None, :])[0])
    return float(vol.hu[k, r - px : r + px + 1, c - px : c + px + 1].max())


def _at(needle: Needle, from_root_mm: float) -> np.ndarray:
    return needle.root + from_root_mm * needle.direction


def _scan(plan: ScanPlan, i: int) -> tuple[PlannedScan, Needle, CTVolume]:
    scan = plan.scans[i]
    vol = render_volume(scan.geometry, scan.needles, plan.clutter, QUIET)
    return scan, scan.needles[0], vol


# --------------------------------------------------------------------------- geometry
def test_no_interfaces_is_the_default_plan() -> None:
    base = offset_sweep_plan(-10.08, **SMALL)  # type: ignore[arg-type]
    same = offset_sweep_plan(-10.08, **SMALL, interfaces=SweepInterfaces())  # type: ignore[arg-type]
    assert same == base
    assert base.clutter.solids == ()
    assert "axis_segments" not in base.scans[0].truth


def test_entry_angle_of_a_vertical_needle_into_an_ellipse_by_hand() -> None:
    """A vertical needle at x into the ellipse (x/a)² + (y/b)² = 1 meets its top where the
    outline's slope is dy/dx = b x / (a² sqrt(1 - x²/a²)): the angle to the normal is atan of
    that slope."""
    a, b = 100.0, 60.0
    skin = Ellipse2D((0.0, 0.0), (a, b), -100.0)
    for x in (0.0, 30.0, 70.0, -85.0):
        needle = Needle((x, 0.0, 5.0), (x, -200.0, 5.0))
        entry = entry_angle_deg(needle, skin)
        assert entry is not None
        point, angle = entry
        y = -b * math.sqrt(1.0 - (x / a) ** 2)
        np.testing.assert_allclose(point, [x, y, 5.0], atol=1e-9)
        slope = b * abs(x) / (a * a * math.sqrt(1.0 - (x / a) ** 2))
        assert angle == pytest.approx(math.degrees(math.atan(slope)), abs=1e-9)
    assert entry_angle_deg(Needle((150.0, 0.0, 0.0), (150.0, -200.0, 0.0)), skin) is None


def test_axis_segments_of_a_needle_through_a_slab_and_a_bone_by_hand() -> None:
    slab = Rect2D((-50.0, 50.0), (0.0, 30.0), 40.0, "tissue")
    bone = bone_rod((-40.0, 20.0, 0.0), (40.0, 20.0, 0.0), 4.0, cortex_mm=1.0, name="rib")
    scene = Clutter((slab,), solids=(bone,))
    needle = Needle((0.0, 28.0, 0.0), (0.0, -10.0, 0.0))  # root 10 mm above the slab
    got = [(g.name, round(g.from_mm, 2), round(g.to_mm, 2)) for g in axis_segments(needle, scene)]
    # air 0-10, tissue to the rib's top (y 16), cortex 1 mm, core 6 mm, cortex 1 mm, tissue
    assert got == [
        ("air", 0.0, 10.0),
        ("tissue", 10.0, 26.0),
        ("rib", 26.0, 27.0),
        ("rib core", 27.0, 33.0),
        ("rib", 33.0, 34.0),
        ("tissue", 34.0, 38.0),
    ]


def test_skin_entry_sweep_starts_in_air_and_enters_inclined_skin() -> None:
    plan = offset_sweep_plan(-10.08, **SMALL, interfaces=SKIN)  # type: ignore[arg-type]
    skin = plan.clutter.shapes[0]
    assert isinstance(skin, Ellipse2D)
    a, b = skin.semi_axes_mm
    angles = []
    for scan in plan.scans:
        nd, truth = scan.needles[0], scan.truth
        segments = truth["axis_segments"]
        assert isinstance(segments, list)
        assert segments[0]["name"] == "air" and segments[-1]["name"] != "air"
        assert truth["tip_in"] in ("fat", "soft tissue", "liver")
        # the skin's inclination by hand, as in the test above
        u = (nd.tip[0] - skin.center_xy_mm[0]) / a
        slope = b * abs(u) / (a * math.sqrt(1.0 - u * u))
        assert truth["entry_angle_deg"] == pytest.approx(math.degrees(math.atan(slope)), abs=1e-6)
        assert truth["length_in_air_mm"] == pytest.approx(segments[0]["to_mm"])
        angles.append(float(truth["entry_angle_deg"]))  # type: ignore[arg-type]
    assert min(angles) < 2.0 and max(angles) > 45.0  # square on at the centre, steep at the ends
    # one needle, translated: the same length in every scan
    assert len({round(s.needles[0].length_mm, 9) for s in plan.scans}) == 1


def test_thin_metal_lies_beside_the_needles_never_on_them() -> None:
    itf = SweepInterfaces(True, True, False, True, True, True, 12)
    plan = offset_sweep_plan(-10.08, **SMALL, interfaces=itf, seed=3)  # type: ignore[arg-type]
    metal = [r for r in plan.clutter.solids if r.metal]
    assert {r.name for r in metal} == {"implant", "ECG lead", "cerclage wire", "stent", "clip"}
    clips = [r for r in metal if r.name == "clip"]
    assert len(clips) == 12
    assert all(5.0 <= c.length_mm <= 10.0 for c in clips)

    def gap_mm(rod: Rod, needle: Needle) -> float:
        """Closest approach of the rod's axis (sampled every 0.25 mm) to the needle's segment,
        less both radii."""
        s = np.linspace(0.0, 1.0, max(3, math.ceil(rod.length_mm / 0.25)))
        a = rod.p0 + s[:, None] * (rod.p1 - rod.p0) - needle.root
        t = np.clip(a @ needle.direction, 0.0, needle.length_mm)
        d = np.linalg.norm(a - t[:, None] * needle.direction, axis=1).min()
        return float(d) - rod.radius_mm - needle.radius_mm

    needles = [s.needles[0] for s in plan.scans]
    gaps = [min(gap_mm(r, nd) for nd in needles) for r in metal]
    assert min(gaps) > 1.0  # nothing touches a needle
    clip_gaps = [min(gap_mm(c, nd) for nd in needles) for c in clips]
    assert min(clip_gaps) < 8.0  # and the clips are close beside them


def test_interfaces_are_deterministic_per_seed() -> None:
    itf = SweepInterfaces(skin_entry=True, wires=True, clips=5)
    one = offset_sweep_plan(-10.08, **SMALL, interfaces=itf, seed=1)  # type: ignore[arg-type]
    again = offset_sweep_plan(-10.08, **SMALL, interfaces=itf, seed=1)  # type: ignore[arg-type]
    other = offset_sweep_plan(-10.08, **SMALL, interfaces=itf, seed=2)  # type: ignore[arg-type]
    assert one == again
    clips = [r for r in one.clutter.solids if r.name == "clip"]
    assert clips != [r for r in other.clutter.solids if r.name == "clip"]
    scan = one.scans[4]
    a = render_volume(scan.geometry, scan.needles, one.clutter, RenderOptions(seed=7))
    b = render_volume(scan.geometry, scan.needles, again.clutter, RenderOptions(seed=7))
    assert np.array_equal(a.hu, b.hu)


# --------------------------------------------------------------------------- rendering
def test_rod_occupancy_conserves_its_volume() -> None:
    """Sum of the occupancy x voxel volume = pi r² L for an oblique rod inside the stack."""
    g = ScanGeometry(
        rows=48, cols=48, pixel_mm=0.5, slice_thickness_mm=1.0, n_slices=24, z_start_mm=-6.0
    )
    rod = Rod((-6.0, -4.0, -2.0), (5.0, 6.0, 3.0), 0.4)
    occ = rod_occupancy(g, rod, supersample=12).dense()
    assert occ.sum() * 0.5 * 0.5 * g.normal_spacing_mm == pytest.approx(
        math.pi * 0.4**2 * rod.length_mm, rel=5e-3
    )


def test_bone_core_replaces_its_cortex() -> None:
    """A large bone rod along x in water: its centre is the core's HU, its shell the cortex's,
    outside it water; with no blur and the core well inside the pixels these are exact."""
    water = Clutter((Rect2D((-1e3, 1e3), (-1e3, 1e3), 0.0),))
    bone = bone_rod((-30.0, 0.0, 0.0), (30.0, 0.0, 0.0), 8.0, cortex_mm=3.0, name="bone")
    scene = replace(water, solids=(bone,))
    g = ScanGeometry(
        rows=64, cols=64, pixel_mm=0.5, slice_thickness_mm=1.0, n_slices=1, z_start_mm=0.0
    )
    opts = RenderOptions(kernel_sigma_mm=0.0, clip="none", ssp="rect")
    vol = render_volume(g, (), scene, opts)
    assert _hu_at(vol, np.array([0.0, 0.0, 0.0])) == pytest.approx(CANCELLOUS_HU, abs=1e-3)
    assert _hu_at(vol, np.array([0.0, 6.6, 0.0])) == pytest.approx(CORTICAL_HU, abs=1e-3)
    assert _hu_at(vol, np.array([0.0, 12.0, 0.0])) == pytest.approx(0.0, abs=1e-3)


def test_needle_in_air_and_in_tissue_render_where_the_truth_says() -> None:
    plan = offset_sweep_plan(-10.08, **SMALL, interfaces=SKIN)  # type: ignore[arg-type]
    _, nd, vol = _scan(plan, 0)  # the outermost needle: steep skin, long part in air
    segments = axis_segments(nd, plan.clutter)
    air, inside = segments[0], segments[1]
    assert air.name == "air" and inside.name == "fat"
    beside = np.array([6.0, 0.0, 0.0])  # 6 mm across, in the image plane
    mid_air = _at(nd, 0.5 * (air.from_mm + air.to_mm))
    mid_fat = _at(nd, 0.5 * (inside.from_mm + inside.to_mm))
    assert _hu_at(vol, mid_air - beside) < -950.0 and _hu_at(vol, mid_air + beside) < -950.0
    assert -150.0 < _hu_at(vol, mid_fat - beside) < -50.0  # fat, -100 HU
    # the metal shows on the axis in both; where it fills a fraction W of the voxel, the voxel
    # is (1 - W) x 900 HU lower in the air than in the fat
    unclipped = render_volume(
        plan.scans[0].geometry, nd, plan.clutter, RenderOptions(noise_hu=0.0, clip="none")
    )
    peak_air, peak_fat = _max_near(unclipped, mid_air), _max_near(unclipped, mid_fat)
    assert peak_air > 1000.0
    assert 0.0 < peak_fat - peak_air < 900.0


def test_tip_in_bone_renders_in_cancellous_bone_under_its_cortex() -> None:
    itf = SweepInterfaces(skin_entry=True, tip_in_bone=True)
    plan = offset_sweep_plan(-10.08, **SMALL, interfaces=itf)  # type: ignore[arg-type]
    scan, nd, vol = _scan(plan, 5)
    assert scan.truth["tip_in"] == "vertebral body core"
    segments = axis_segments(nd, plan.clutter)
    cortex = next(g for g in segments if g.name == "vertebral body")
    assert cortex.length_mm == pytest.approx(1.2, abs=0.05)
    assert nd.length_mm - cortex.to_mm == pytest.approx(6.0, abs=0.05)  # tip 6 mm in the core
    assert scan.truth["length_in_bone_mm"] == pytest.approx(7.2, abs=0.05)
    beside = np.array([8.0, 0.0, 0.0])
    tip_side = nd.tip - 3.0 * nd.direction
    assert 200.0 < _hu_at(vol, tip_side + beside) < 300.0  # cancellous core, 250 HU
    top = _at(nd, 0.5 * (cortex.from_mm + cortex.to_mm))
    assert _max_near(vol, top + beside) > 700.0  # the cortex, in 1.6 mm pixels
    above = _at(nd, cortex.from_mm - 5.0)
    assert _hu_at(vol, above + beside) < 100.0  # soft tissue above the bone


def test_rib_crossing_renders_bone_across_every_needle() -> None:
    itf = SweepInterfaces(skin_entry=True, bone_crossing=True)
    plan = offset_sweep_plan(0.3, **SMALL, interfaces=itf)  # type: ignore[arg-type]
    for scan in plan.scans:
        names = [g["name"] for g in scan.truth["axis_segments"]]  # type: ignore[union-attr]
        assert "rib core" in names
        assert set(names) & BONE_NAMES == {"rib", "rib core"}
    _, nd, vol = _scan(plan, 3)
    core = next(g for g in axis_segments(nd, plan.clutter) if g.name == "rib core")
    mid = _at(nd, 0.5 * (core.from_mm + core.to_mm))
    assert 250.0 < _hu_at(vol, mid + np.array([4.0, 0.0, 0.0])) < 350.0  # cancellous, 300 HU


def test_wires_stent_and_clips_render_at_their_place() -> None:
    """Thin metal alone in water on a fine grid: bright at its axis, water 3 mm away."""
    water = Clutter((Rect2D((-1e3, 1e3), (-1e3, 1e3), 0.0),))
    loop = wire_rods(loop_points((0.0, 0.0, 0.0), (12.0, 7.0)), 0.8, name="cerclage wire")
    stent = stent_rods((-20.0, 15.0, -6.0), (-20.0, 15.0, 6.0), 6.0, strut_mm=0.4)
    clip = clip_rod((20.0, -15.0, 0.0), (1.0, 0.5, 0.0), 8.0, 0.8)
    scene = replace(water, solids=(*loop, *stent, clip))
    g = ScanGeometry(rows=200, cols=200, pixel_mm=0.4, slice_thickness_mm=1.0, n_slices=3)
    vol = render_volume(g, (), scene, QUIET)
    for phi in np.linspace(0.0, 2.0 * np.pi, 9)[:-1]:
        on = np.array([12.0 * np.cos(phi), 7.0 * np.sin(phi), 0.0])
        assert _max_near(vol, on) > 2000.0
    assert abs(_hu_at(vol, np.zeros(3))) < 5.0  # the loop's inside: water
    assert _max_near(vol, np.array([20.0, -15.0, 0.0])) > 2000.0
    assert abs(_hu_at(vol, np.array([20.0, -11.0, 0.0]))) < 5.0
    # the stent's struts lie on its 6 mm circle: every slice shows metal on the ring only
    k = 1
    yy, xx = np.mgrid[0:200, 0:200]
    p = vol.voxel_to_patient(np.stack([np.full(xx.size, k), yy.ravel(), xx.ravel()], axis=1))
    r = np.hypot(p[:, 0] + 20.0, p[:, 1] - 15.0).reshape(200, 200)
    ring, hu = (np.abs(r - 6.0) < 0.8), vol.hu[k]
    assert hu[ring].max() > 1000.0
    assert np.abs(hu[(r < 4.0) | ((r > 8.5) & (r < 10.0))]).max() < 5.0


def test_other_metal_streaks_reach_the_needle() -> None:
    """With streaks, two implants beside a needle change the image around the needle (their
    streaks cross it); without streaks they change nothing away from themselves."""
    tissue = Clutter((Rect2D((-1e3, 1e3), (-1e3, 1e3), 40.0),))
    implants = tuple(Rod((x, 20.0, -30.0), (x, 20.0, 30.0), 3.0, name="implant") for x in (-30, 30))
    g = ScanGeometry(rows=128, cols=128, pixel_mm=1.0, slice_thickness_mm=1.0, n_slices=3)
    needle = Needle((0.0, 10.0, 0.0), (0.0, -40.0, 0.0))
    ring = [np.array([5.0 * math.cos(a), -15.0 + 5.0 * math.sin(a), 0.0]) for a in range(6)]
    for streaks, changed in ((True, True), (False, False)):
        opts = RenderOptions(streaks=streaks, noise_hu=0.0)
        alone = render_volume(g, needle, tissue, opts)
        with_metal = render_volume(g, needle, replace(tissue, solids=implants), opts)
        diff = max(abs(_hu_at(with_metal, p) - _hu_at(alone, p)) for p in ring)
        assert (diff > 5.0) is changed


def test_cli_synth_interface_options_write_their_truth(tmp_path: Path) -> None:
    out = tmp_path / "itf"
    args = [
        "synth", str(out), "--rows", "160", "--cols", "160", "--pixel-mm", "1.6",
        "--slices", "6", "--thickness-mm", "5", "--skin-entry", "--tip-in-bone", "--wires",
        "--clips", "2", "--seed", "1",
    ]  # fmt: skip
    assert main(args) == 0
    truth = json.loads((out / "truth.json").read_text(encoding="utf-8"))
    assert truth["plan"]["interfaces"]["tip_in_bone"] is True
    names = {s["name"] for s in truth["clutter"]["solids"]}
    assert {"vertebral body", "ECG lead", "cerclage wire", "clip"} <= names
    assert all(s["tip_in"] == "vertebral body core" for s in truth["scans"])
    assert all(s["axis_segments"][0]["name"] == "air" for s in truth["scans"])
    assert main(["synth", str(tmp_path / "x"), "--kind", "position-check", "--wires"]) == 2


# --------------------------------------------------------------------------- the detector
def _measured(plan: ScanPlan, i: int, seed: int) -> tuple[Needle, NeedleMeasurement]:
    """Scan ``i`` of ``plan`` rendered as the accuracy benchmark renders it (σ = 20 HU, noise
    seed ``100 seed + i``) and measured as ``needlect calibrate`` measures it (ideal: down)."""
    scan = plan.scans[i]
    opts = RenderOptions(noise_hu=20.0, seed=100 * seed + i)
    vol = render_volume(scan.geometry, scan.needles, plan.clutter, opts)
    return scan.needles[0], measure_needle(vol, ideal_direction=np.array([0.0, 1.0, 0.0]))


def test_detector_measures_a_needle_from_the_air_through_oblique_skin_whole() -> None:
    """The interfaces themselves do not break the measurement."""
    plan = offset_sweep_plan(-10.08, **SMALL, interfaces=SKIN, seed=5)  # type: ignore[arg-type]
    for i in (0, 5):  # the steepest skin (51°) and square on
        needle, m = _measured(plan, i, 5)
        assert abs(m.length_mm - needle.length_mm) <= 1.0
        assert float(np.linalg.norm(m.tip_mm - needle.tip)) <= 1.0


def test_detector_measures_a_needle_whose_tip_is_in_bone_whole() -> None:
    itf = SweepInterfaces(skin_entry=True, tip_in_bone=True)
    plan = offset_sweep_plan(0.3, **SMALL, interfaces=itf, seed=5)  # type: ignore[arg-type]
    needle, m = _measured(plan, 3, 5)
    assert plan.scans[3].truth["tip_in"] == "vertebral body core"
    assert abs(m.length_mm - needle.length_mm) <= 1.0
    assert float(np.linalg.norm(m.tip_mm - needle.tip)) <= 1.0


@pytest.mark.parametrize("scan", [0, 5])
def test_detector_chooses_the_needle_beside_an_ecg_lead(scan: int) -> None:
    itf = SweepInterfaces(skin_entry=True, wires=True)
    plan = offset_sweep_plan(
        0.3, rows=256, cols=256, pixel_mm=1.0, thickness_mm=2.5, n_slices=10, seed=745,
        interfaces=itf,
    )  # fmt: skip
    needle, m = _measured(plan, scan, 745)
    assert angle_error_deg(m.direction, needle.direction) < 1.0
    assert abs(m.length_mm - needle.length_mm) <= 1.0
    assert float(np.linalg.norm(m.tip_mm - needle.tip)) <= 1.0


@pytest.mark.parametrize("noise_seed", [9, 10])
def test_detector_measures_a_thin_needle_from_the_air_through_the_skin_whole(
    noise_seed: int,
) -> None:
    """A 20 G needle 70° off vertical, 13 mm of it in the air, entering the skin at 10° to its
    normal, on gapped 3 mm slices (3.6 mm apart), is measured whole."""
    geo = ScanGeometry(
        rows=192, cols=192, pixel_mm=1.0, slice_thickness_mm=3.0, slice_spacing_mm=3.6,
        n_slices=13, z_start_mm=-22.0,
    )  # fmt: skip
    needle = Needle(
        (21.442561742579834, -6.341711815783807, -1.392197464637119),
        (91.0, -28.482577115208777, -2.8150218524451844),
        diameter_mm=0.9,
    )
    body = body_clutter(half_width_mm=85.0, half_height_mm=65.0, fat_mm=10.0)
    segments = axis_segments(needle, body)
    assert segments[0].name == "air" and segments[0].length_mm > 12.0
    opts = RenderOptions(noise_hu=17.097156899212056, seed=noise_seed)
    m = measure_needle(render_volume(geo, needle, body, opts), needle.direction)
    assert abs(m.length_mm - needle.length_mm) <= 1.0
    assert float(np.linalg.norm(m.root_mm - needle.root)) <= 1.0


def test_detector_finds_a_needle_midway_between_thick_slices_beside_streak_bands() -> None:
    """5 mm slices, the needle midway between two of them (each holds half of it), and two
    implants whose streaks lay bright bands beside it: at the levels where the bands' pieces
    are two needle-like objects the needle does not show yet; it shows whole, and far ahead of
    them, at a lower one."""
    itf = SweepInterfaces(skin_entry=True, crossing_metal=True)
    plan = offset_sweep_plan(
        -10.08, rows=256, cols=256, pixel_mm=1.0, thickness_mm=5.0, spacing_mm=5.0,
        n_slices=8, seed=740, interfaces=itf,
    )  # fmt: skip
    scan = plan.scans[5]
    opts = RenderOptions(noise_hu=20.0, streaks=True, seed=740 * 100 + 5)
    vol = render_volume(scan.geometry, scan.needles, plan.clutter, opts)
    needle = scan.needles[0]
    m = measure_needle(vol, ideal_direction=np.array([0.0, 1.0, 0.0]))
    assert angle_error_deg(m.direction, needle.direction) < 1.0
    assert abs(m.length_mm - needle.length_mm) <= 1.0
    assert float(np.linalg.norm(m.tip_mm - needle.tip)) <= 1.0


def test_clips_beside_a_needle_that_enters_the_body_at_its_tip_are_placed() -> None:
    """A tilted stack and the bone crossing put a needle's skin entry within 3 % of its tip;
    its clip goes beside the tip (the plan used to fail with numpy's "high - low < 0")."""
    itf = SweepInterfaces(bone_crossing=True, stent=True, clips=2)
    plan = offset_sweep_plan(-10.08, n_specks=2, seed=11, tilt_deg=-5.0, interfaces=itf)
    clips = [s for s in plan.clutter.solids if "clip" in getattr(s, "name", "")]
    assert len(clips) == 2
