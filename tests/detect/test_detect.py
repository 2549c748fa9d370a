"""The needle detector against the synthetic phantom's ground truth.

These pin looser versions of the accuracy targets (benchmarks/accuracy.py measures the real
figures), so a change that breaks accuracy fails CI.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from needlect.calibrate import SweepDirection, angle_error_deg, sweep_direction
from needlect.detect import DetectorSettings, NeedleMeasurement, measure_needle
from needlect.errors import NeedleNotFoundError
from needlect.synth.phantom import Clutter, Needle, Sphere, body_clutter
from needlect.synth.render import RenderOptions, render_volume
from needlect.synth.scan_geometry import ScanGeometry
from needlect.synth.study import ScanPlan
from needlect.synth.sweep import offset_sweep_plan
from needlect.volume import CTVolume

CLUTTER = body_clutter(half_width_mm=70.0, half_height_mm=55.0, fat_mm=8.0)
DOWN = np.array([0.0, 1.0, 0.0])  # root -> tip of the sweep's vertical needle (LPS +y)


def vertical_needle(x: float, z: float) -> Needle:
    # root in the air above the body (body top at y = -55), tip 20 mm inside
    return Needle.from_gauge((x, -15.0, z), (x, -75.0, z), 18)


def geometry(
    thickness: float,
    z_start: float,
    *,
    spacing: float | None = None,
    n: int | None = None,
    tilt: float = 0.0,
) -> ScanGeometry:
    spacing = spacing or thickness
    return ScanGeometry(
        rows=160,
        cols=160,
        pixel_mm=(1.0, 1.0),
        slice_thickness_mm=thickness,
        slice_spacing_mm=spacing,
        n_slices=n or math.ceil(26.0 / spacing),
        z_start_mm=z_start,
        gantry_tilt_deg=tilt,
    )


@pytest.mark.parametrize(
    ("thickness", "ssp", "z_tol", "dir_tol"),
    [
        (1.0, "gaussian", 0.05, 0.1),
        (2.5, "gaussian", 0.2, 0.1),
        (2.5, "triangle", 0.12, 0.1),  # 0.17 before the depth came from unclipped columns
        (5.0, "gaussian", 0.4, 0.2),
    ],
)
def test_vertical_needle_z_tip_and_direction(
    thickness: float, ssp: str, z_tol: float, dir_tol: float
) -> None:
    rng = np.random.default_rng(int(thickness * 10))
    errors = []
    for k in range(4):
        z_true = rng.uniform(-2.0, 2.0)
        needle = vertical_needle(rng.uniform(-20, 20), z_true)
        vol = render_volume(
            geometry(thickness, -13.0 + rng.uniform(0, thickness)),
            needle,
            CLUTTER,
            RenderOptions(ssp=ssp, noise_hu=20.0, seed=k),  # type: ignore[arg-type]
        )
        m = measure_needle(vol, ideal_direction=DOWN)
        errors.append(m.z_ct_mm - z_true)
        assert np.linalg.norm(m.tip_mm - needle.tip) < 0.6
        assert np.linalg.norm(m.root_mm - needle.root) < 0.6
        assert angle_error_deg(m.direction, needle.direction) < dir_tol
        assert m.length_mm == pytest.approx(needle.length_mm, abs=1.0)
    assert float(np.sqrt(np.mean(np.square(errors)))) < z_tol


def test_overlapping_slices_are_subslice_exact() -> None:
    # 5 mm slices every 2.5 mm: the sampled profile's centroid is essentially exact
    errors = []
    for k, z_true in enumerate(np.linspace(-1.2, 1.2, 5)):
        vol = render_volume(
            geometry(5.0, -14.0, spacing=2.5, n=12),
            vertical_needle(5.0, float(z_true)),
            CLUTTER,
            RenderOptions(noise_hu=10.0, seed=k),
        )
        errors.append(measure_needle(vol, ideal_direction=DOWN).z_ct_mm - z_true)
    assert max(abs(e) for e in errors) < 0.06


def test_paper_slice_rule_picks_nearest_slice() -> None:
    rng = np.random.default_rng(7)
    for k in range(6):
        thickness = (1.0, 2.5, 5.0)[k % 3]
        geo = geometry(thickness, -13.0 + rng.uniform(0, thickness))
        centres = geo.slice_origins_mm[:, 2]
        z_true = rng.uniform(-2.0, 2.0)
        dist = np.abs(centres - z_true)
        order = np.sort(dist)
        if order[1] - order[0] < 0.2 * thickness:  # nearly midway: ambiguous, skip
            continue
        vol = render_volume(geo, vertical_needle(0.0, z_true), CLUTTER, RenderOptions(seed=k))
        m = measure_needle(vol, ideal_direction=DOWN)
        assert m.slice_index == int(np.argmin(dist))
        assert m.z_ct_slice_mm == pytest.approx(centres[m.slice_index], abs=1e-6)
        assert m.n_needle_slices >= 1


@pytest.mark.parametrize(
    ("phi_a", "phi_b", "tol_deg"),
    # clipped thin slices with an almost in-plane needle are the hardest case (see README)
    [(60.0, 0.0, 0.15), (-80.0, 5.0, 0.3), (20.0, 10.0, 0.1)],
)
def test_oblique_needle_crossing_slices(phi_a: float, phi_b: float, tol_deg: float) -> None:
    a, b = math.radians(phi_a), math.radians(phi_b)
    direction = np.array([math.sin(a), math.cos(a) * math.cos(b), math.cos(a) * math.sin(b)])
    tip = np.array([0.0, -10.0, 0.0])
    needle = Needle.from_tip_direction(tip, direction, 60.0)
    vol = render_volume(
        geometry(1.25, -30.0, n=48), needle, CLUTTER, RenderOptions(noise_hu=15.0, seed=3)
    )
    m = measure_needle(vol, ideal_direction=direction)
    assert angle_error_deg(m.direction, direction) < tol_deg
    assert np.linalg.norm(m.tip_mm - tip) < 0.6


@pytest.mark.parametrize("tilt", [-20.0, 20.0])
def test_gantry_tilted_stack(tilt: float) -> None:
    needle = vertical_needle(0.0, 0.7)
    vol = render_volume(
        geometry(2.5, -40.0, n=32, tilt=tilt), needle, CLUTTER, RenderOptions(noise_hu=15.0, seed=1)
    )
    assert vol.gantry_tilt_deg == pytest.approx(abs(tilt), abs=0.01)
    m = measure_needle(vol, ideal_direction=DOWN)
    assert m.n_needle_slices > 5  # the vertical needle crosses many tilted slices
    assert angle_error_deg(m.direction, DOWN) < 0.1
    assert m.z_ct_mm == pytest.approx(0.7, abs=0.1)
    assert np.linalg.norm(m.tip_mm - needle.tip) < 0.6


def test_tip_is_the_end_inside_the_body_without_ideal_direction() -> None:
    needle = vertical_needle(10.0, 0.0)
    vol = render_volume(geometry(2.5, -12.0), needle, CLUTTER, RenderOptions(noise_hu=20, seed=2))
    m = measure_needle(vol)
    assert m.tip_decided_by == "deeper in the body"
    assert np.linalg.norm(m.tip_mm - needle.tip) < 0.6
    assert float(m.direction @ DOWN) > 0.999


def test_unclipped_extended_hu_needle() -> None:
    needle = Needle.from_gauge((0.0, -15.0, 0.3), (0.0, -75.0, 0.3), 18)
    vol = render_volume(
        geometry(1.0, -12.0), needle, CLUTTER, RenderOptions(clip="extended", noise_hu=20, seed=4)
    )
    assert float(vol.hu.max()) > 3071.0
    m = measure_needle(vol, ideal_direction=DOWN)
    assert m.z_ct_mm == pytest.approx(0.3, abs=0.05)


def test_no_needle_is_a_clear_error() -> None:
    vol = render_volume(geometry(2.5, -12.0), (), CLUTTER, RenderOptions(noise_hu=20, seed=5))
    with pytest.raises(NeedleNotFoundError, match="no needle"):
        measure_needle(vol)


def test_metal_speck_and_bone_are_not_the_needle() -> None:
    speck = Sphere(center_mm=(30.0, 10.0, 0.0), radius_mm=1.5, hu=16000.0)
    clutter = body_clutter(half_width_mm=70.0, half_height_mm=55.0, fat_mm=8.0, specks=(speck,))
    needle = vertical_needle(-20.0, 0.5)
    vol = render_volume(geometry(2.5, -12.0), needle, clutter, RenderOptions(noise_hu=20, seed=6))
    m = measure_needle(vol, ideal_direction=DOWN)
    assert np.linalg.norm(m.tip_mm - needle.tip) < 0.6
    only_speck = render_volume(geometry(2.5, -12.0), (), clutter, RenderOptions(seed=6))
    with pytest.raises(NeedleNotFoundError, match="no needle"):
        measure_needle(only_speck)


def test_two_needles_are_ambiguous() -> None:
    needles = [vertical_needle(-30.0, 0.0), vertical_needle(30.0, 1.0)]
    vol = render_volume(geometry(2.5, -12.0), needles, CLUTTER, RenderOptions(seed=8))
    with pytest.raises(NeedleNotFoundError, match="two needle-like objects"):
        measure_needle(vol)


@pytest.mark.parametrize("rod_mm", [4.5, 5.0])
def test_a_long_line_that_is_not_metal_does_not_compete_with_the_needle(rod_mm: float) -> None:
    """A plastic rod of 100 HU in the air beside the body (a table's edge), nearly as long
    as the stack: over the air its thin-structure excess is about the needle's, and being longer it
    scores about as high (4.5 mm: two needle-like objects) or higher (5 mm: it was measured as
    the needle, and its excess over the air passes as metal).  It stands about 60 HU above soft
    tissue, metal a thousand: the needle is chosen."""
    geo = ScanGeometry(
        rows=80,
        cols=80,
        pixel_mm=(2.0, 2.0),
        slice_thickness_mm=5.0,
        slice_spacing_mm=5.0,
        n_slices=36,
        z_start_mm=-90.0,
    )
    needle = Needle.from_gauge((20.0, -15.0, 0.0), (20.0, -75.0, 0.0), 18)
    rod = Needle((-40.0, -68.0, -80.0), (-40.0, -68.0, 80.0), diameter_mm=rod_mm, hu=100.0)
    vol = render_volume(geo, [needle, rod], CLUTTER, RenderOptions(noise_hu=20.0, seed=3))
    m = measure_needle(vol, ideal_direction=DOWN)
    assert np.linalg.norm(m.tip_mm - needle.tip) < 1.5
    assert np.linalg.norm(m.root_mm - needle.root) < 1.5


def test_needle_leaving_the_field_of_view_is_warned() -> None:
    needle = Needle.from_gauge((0.0, -15.0, 0.0), (0.0, -140.0, 0.0), 18)  # root beyond the FOV
    vol = render_volume(geometry(2.5, -12.0), needle, CLUTTER, RenderOptions(seed=9))
    m = measure_needle(vol, ideal_direction=DOWN)
    assert any("field of view" in w for w in m.warnings)


# Regression phantoms from benchmarks/accuracy.py's random phantoms with clutter (rounded):
# 192^2 stacks of a torso with spine, ribs and bed, as in ``random_phantoms``.
RANDOM_CLUTTER = body_clutter(half_width_mm=85.0, half_height_mm=65.0, fat_mm=10.0)


def random_geometry(thickness: float, spacing: float) -> ScanGeometry:
    return ScanGeometry(
        rows=192,
        cols=192,
        pixel_mm=(1.0, 1.0),
        slice_thickness_mm=thickness,
        slice_spacing_mm=spacing,
        n_slices=math.ceil(40.0 / spacing),
        z_start_mm=-20.0,
    )


@pytest.mark.parametrize(
    ("thickness", "spacing", "tip", "root", "ssp", "streaks", "noise", "seed"),
    [
        # 0.9 mm needle, extended HU, thin gapped slices: at the level that singles it out it
        # falls apart into collinear pieces, which used to look like two needles
        (1.0, 1.2, (-19.5, -8.85, 1.47), (-22.7, -66.7, -6.56), "gaussian", False, 29.3, 90),
        # such a needle crossing three 2.5 mm slices (in the benchmark, with metal specks that
        # raise the peak, only a 12 mm piece passed and the tip was 24 mm off)
        (2.5, 2.5, (12.76, -18.11, 1.4), (28.96, -71.18, -6.35), "triangle", True, 34.47, 20),
    ],
)
def test_thin_extended_hu_needle_is_found_whole(
    thickness: float,
    spacing: float,
    tip: tuple[float, float, float],
    root: tuple[float, float, float],
    ssp: str,
    streaks: bool,
    noise: float,
    seed: int,
) -> None:
    needle = Needle(tip, root, diameter_mm=0.9)
    opts = RenderOptions(
        ssp=ssp,  # type: ignore[arg-type]
        noise_hu=noise,
        clip="extended",
        streaks=streaks,
        seed=seed,
    )
    vol = render_volume(random_geometry(thickness, spacing), needle, RANDOM_CLUTTER, opts)
    m = measure_needle(vol, ideal_direction=needle.direction)
    assert angle_error_deg(m.direction, needle.direction) < 0.5
    assert np.linalg.norm(m.tip_mm - needle.tip) < 1.0
    assert np.linalg.norm(m.root_mm - needle.root) < 1.0


def test_bed_lit_by_streaks_does_not_compete_with_a_clipped_needle() -> None:
    # streaks from the needle cross the bed's carbon skin: a thin straight line only just above
    # the level, 60 mm long, that used to score like the needle
    needle = Needle((-17.74, -19.71, -0.95), (-1.33, -58.82, 3.2), diameter_mm=1.65)
    opts = RenderOptions(ssp="triangle", noise_hu=19.0, clip="12bit", streaks=True, seed=79)
    vol = render_volume(random_geometry(1.25, 0.625), needle, RANDOM_CLUTTER, opts)
    m = measure_needle(vol, ideal_direction=needle.direction)
    assert angle_error_deg(m.direction, needle.direction) < 0.5
    assert np.linalg.norm(m.tip_mm - needle.tip) < 1.0


def test_streak_along_the_needle_line_does_not_lengthen_it() -> None:
    # a clipped needle whose metal streaks continue along its line beyond both ends, fainter
    # than the needle but brighter than the lowest candidate level
    needle = Needle((-10.85, 5.29, 2.37), (-13.51, -56.31, 0.17), diameter_mm=1.27)
    opts = RenderOptions(noise_hu=11.0, clip="12bit", streaks=True, seed=7)
    vol = render_volume(random_geometry(1.0, 0.5), needle, RANDOM_CLUTTER, opts)
    m = measure_needle(vol, ideal_direction=needle.direction)
    assert angle_error_deg(m.direction, needle.direction) < 0.5
    assert np.linalg.norm(m.tip_mm - needle.tip) < 1.0
    assert np.linalg.norm(m.root_mm - needle.root) < 1.0


def test_robust_peak_is_the_exact_kth_largest() -> None:
    from needlect.detect.excess import _robust_peak

    rng = np.random.default_rng(11)
    for shape in [(6, 64, 64), (2, 3, 5), (1, 1, 4)]:
        a = rng.standard_normal(shape).astype(np.float32)
        a.reshape(-1)[rng.integers(0, a.size, 4)] = 9.0  # ties among the largest
        flat = a.reshape(-1)
        k = min(10, flat.size)
        assert _robust_peak(a) == float(np.sort(flat)[flat.size - k])


def test_bright_voxels_and_noise_sigma_are_the_plain_numpy_ones() -> None:
    """The shortcuts of the candidate search (rows whose maximum reaches the floor, whole-number
    comparisons and medians for an int16 excess) select and estimate exactly what the plain
    numpy expressions do."""
    from needlect.detect import Bright
    from needlect.detect.excess import _noise_sigma

    rng = np.random.default_rng(13)
    for dtype in (np.int16, np.float32):
        a = rng.normal(0.0, 40.0, (5, 37, 41)).round().astype(dtype)
        a[2, 10:30, 20] = 3000  # a needle
        a[0, 0, :] = -32768 if dtype == np.int16 else -1e4  # extremes do not overflow
        a[4, 36, :] = 32767 if dtype == np.int16 else 1e4
        for floor in (100.0, 100.5, 2999.9, 40000.0):
            row_max = a.reshape(-1, a.shape[-1]).max(axis=1)
            for b in (Bright.of(a, floor), Bright.of(a, floor, row_max)):
                want = np.flatnonzero(a.reshape(-1).astype(np.float64) >= floor)
                np.testing.assert_array_equal(b.flat, want)
                np.testing.assert_array_equal(b.excess, a.reshape(-1)[want])
                got = b.voxels_at_least(floor + 7.3)
                keep = a.reshape(-1)[want].astype(np.float64) >= floor + 7.3
                np.testing.assert_array_equal(
                    got, np.stack(np.unravel_index(want[keep], a.shape), axis=1)
                )
        d = np.diff(a[::1, ::2, :].astype(np.float64), axis=2).reshape(-1)
        mad = float(np.median(np.abs(d - np.median(d))))
        assert _noise_sigma(a) == pytest.approx(1.4826 * mad / np.sqrt(2.0), rel=1e-12)


def test_planar_background_matches_per_section_least_squares() -> None:
    from needlect.detect.tube import planar_background

    rng = np.random.default_rng(12)
    n, n_bins = 4000, 12
    u, v = rng.uniform(-6, 6, n), rng.uniform(-6, 6, n)
    bins = rng.integers(0, n_bins, n).astype(np.intp)
    bins[bins == 5] = 4  # an empty section takes its neighbours' plane
    truth = rng.normal(0, 50, (n_bins, 3))
    hu = truth[bins, 0] + truth[bins, 1] * u + truth[bins, 2] * v + rng.normal(0, 5, n)
    shell = rng.random(n) < 0.6
    got = planar_background(hu, bins, n_bins, shell, u, v)
    for b in (0, 3, 11):
        sel = shell & (bins == b)
        design = np.stack([np.ones(sel.sum()), u[sel], v[sel]], axis=1)
        coef, *_ = np.linalg.lstsq(design, hu[sel], rcond=None)
        at = bins == b
        want = coef[0] + coef[1] * u[at] + coef[2] * v[at]
        assert np.allclose(got[at], want, atol=1e-6)
    assert np.all(np.isfinite(got))


def test_whole_number_volumes_take_the_int16_path_with_the_same_result() -> None:
    """The int16 top-hat of a whole-number volume equals the float32 one exactly, and so does the
    whole measurement; a float volume keeps a float32 excess (no rounding)."""
    from dataclasses import replace

    from needlect.detect import thin_structure_excess

    needle = vertical_needle(7.0, 0.4)
    vol = render_volume(geometry(2.5, -12.0), needle, CLUTTER, RenderOptions(noise_hu=20.0, seed=3))
    assert not vol.integer_hu and thin_structure_excess(vol).dtype == np.float32
    whole = replace(vol, hu=np.rint(vol.hu))
    as_float = thin_structure_excess(whole)
    as_int = thin_structure_excess(replace(whole, integer_hu=True))
    assert as_int.dtype == np.int16 and as_float.dtype == np.float32
    assert np.array_equal(as_int.astype(np.float32), as_float)
    a = measure_needle(whole, ideal_direction=DOWN)
    b = measure_needle(replace(whole, integer_hu=True), ideal_direction=DOWN)
    assert a.z_ct_mm == b.z_ct_mm and np.array_equal(a.tip_mm, b.tip_mm)
    assert a.slice_index == b.slice_index and a.warnings == b.warnings


def test_hu_beyond_int16_fall_back_to_float32() -> None:
    """Extended-HU data past 32767 (impossible in int16) is not saturated: float32 excess."""
    from dataclasses import replace

    from needlect.detect import thin_structure_excess

    vol = render_volume(
        geometry(1.0, -12.0), vertical_needle(0.0, 0.0), CLUTTER, RenderOptions(seed=1)
    )
    hot = np.rint(vol.hu).copy()
    hot[5, 80, 80] = 40000.0
    ex = thin_structure_excess(replace(vol, hu=hot, integer_hu=True))
    assert ex.dtype == np.float32 and float(ex[5, 80, 80]) > 32767.0


def test_streaks_beside_the_needle_do_not_turn_its_axis_in_the_image_plane() -> None:
    """Two scans of a 5 mm sweep with metal streaks beside the needle, which spoil a few
    sections' in-plane centroids: the robust in-plane fit keeps the direction within 0.08° (a
    plain least-squares fit gave 0.12° and 0.2° here)."""
    from needlect.synth.sweep import offset_sweep_plan

    plan = offset_sweep_plan(
        -15.0,
        rows=256,
        cols=256,
        pixel_mm=1.0,
        thickness_mm=5.0,
        spacing_mm=5.0,
        n_slices=8,
        seed=4,
    )
    for k in (8, 9):
        scan = plan.scans[k]
        needle = scan.needles[0]
        opts = RenderOptions(noise_hu=20.0, streaks=True, seed=400 + k)
        vol = render_volume(scan.geometry, needle, plan.clutter, opts)
        m = measure_needle(vol, ideal_direction=DOWN)
        assert angle_error_deg(m.direction, needle.direction) < 0.08, k


def test_a_streak_ridge_beyond_a_tip_on_the_skin_does_not_lengthen_the_needle() -> None:
    """The 5 mm streak sweep of benchmarks/accuracy.py, its scan at y_W = 20 mm: the tip ends on
    an oblique skin edge, and a metal streak along the needle's line leaves a dark ray on the
    axis beyond it with a ridge of fat beside it that the top-hat keeps whole (as much signal
    as the needle's, centred 1.7 pixels off the axis).  The tip is within 0.5 mm of the truth
    (3.8 mm beyond it when sections off the axis counted as needle)."""
    vol, needle = _accuracy_sweep_scan(-15.0, 5.0, "gaussian", 20.0, 78, 1, streaks=True)
    m = measure_needle(vol, ideal_direction=DOWN)
    assert np.linalg.norm(m.tip_mm - needle.tip) < 0.5
    assert abs(float((m.root_mm - needle.root) @ needle.direction)) < 0.5


@pytest.mark.parametrize("ssp", ["rect", "gaussian", "triangle"])
def test_a_needle_inside_one_flat_topped_slice_says_its_depth_is_unknown(ssp: str) -> None:
    """A needle 1.3 mm from the centre of a 5 mm slice: with a rectangular slice profile all of
    its signal is in that slice, z_ct_mm is the slice's centre (1.3 mm off) whatever the
    needle's depth, and the scan says so; with a Gaussian or a triangular profile the next
    slice holds enough to place it, and it does not warn."""
    geo = geometry(5.0, -20.0, n=9)
    z_needle = 1.3  # slice centres at -20, -15, ..., 0, 5: 1.3 mm from the one at 0
    needle = Needle.from_gauge((0.0, -15.0, z_needle), (0.0, -75.0, z_needle), 18)
    vol = render_volume(geo, needle, CLUTTER, RenderOptions(ssp=ssp, noise_hu=20.0, seed=4))
    m = measure_needle(vol, ideal_direction=DOWN)
    flat = [w for w in m.warnings if "signal is all in slice" in w]
    if ssp == "rect":
        assert abs(m.z_ct_mm - 0.0) < 0.1  # the slice's centre, not the needle's depth
        (warning,) = flat
        assert "may be off by up to 2.5 mm" in warning
    else:  # placed by the next slice (to within its slice-phase bias, which the sweep fits)
        assert abs(m.z_ct_mm - z_needle) < 0.4
        assert not flat


def test_off_axis_nodes_follow_the_needles_path() -> None:
    """Hand-made profiles (1 mm pixels): a node whose centroid jumps 1.7 mm off the path of the
    nodes before it is off, wherever the path is; a path that drifts by 0.3 mm a node (a bent
    needle, 6 mm off the axis at its ends) is not; weak nodes never move the path."""
    from needlect.detect.ends import off_axis_nodes

    n = 21
    profile = np.full(n, 100.0)
    offset = np.zeros(n)
    offset[18:] = -1.7  # a ridge beside the axis beyond one end
    off = off_axis_nodes(profile, profile * offset, 1.0)
    assert off.tolist() == [False] * 18 + [True] * 3
    drift = 0.3 * (np.arange(n) - 10.0)  # bent: up to 3 mm each side of the straight axis
    assert not off_axis_nodes(profile, profile * drift, 1.0).any()
    drift[18:] += 1.7  # the same ridge on the bent needle
    assert off_axis_nodes(profile, profile * drift, 1.0).tolist() == [False] * 18 + [True] * 3
    weak = profile.copy()
    weak[5] = 10.0  # a weak node 3 mm off: flagged itself, but the path goes on from the others
    offset = np.zeros(n)
    offset[5] = 3.0
    assert np.flatnonzero(off_axis_nodes(weak, weak * offset, 1.0)).tolist() == [5]
    # a coarser pixel widens the limit to a pixel
    offset = np.zeros(n)
    offset[20] = 1.5
    assert not off_axis_nodes(profile, profile * offset, 2.0).any()
    assert off_axis_nodes(profile, profile * offset, 1.0)[20]


def test_median_of_few_is_numpys_median() -> None:
    """The off-path rule's median of the last nodes, in plain Python, equals ``np.median`` (for
    two numbers, their mean) on random values of every scale, ties included."""
    from needlect.detect.common import median_of_few

    rng = np.random.default_rng(5)
    for _ in range(3000):
        values = (rng.normal(size=int(rng.integers(1, 4))) * 10 ** rng.uniform(-3, 3)).tolist()
        assert median_of_few(values) == float(np.median(values))
    assert median_of_few([2.0, 2.0, -1.0]) == 2.0
    assert median_of_few([3.0, 1.0]) == 2.0


def test_median_is_numpys_median() -> None:
    """The detector's median (a sort for small arrays) equals ``np.median`` exactly, float64 and
    float32, odd and even sizes, small and large arrays, ties included."""
    from needlect.detect.common import median

    rng = np.random.default_rng(6)
    for n in [1, 2, 3, 4, 5, 10, 11, 99, 100, 999, 1000, 1001, 1002, 5000]:
        for dtype in (np.float64, np.float32):
            values = (rng.normal(size=n) * 10 ** rng.uniform(-3, 4)).astype(dtype)
            assert median(values) == float(np.median(values)), (n, dtype)
            ties = np.round(values[: max(1, n // 2)])  # many equal values
            assert median(ties) == float(np.median(ties)), (n, dtype)
        large = rng.integers(20000, 32767, size=n).astype(np.int16)  # a sum would overflow
        assert median(large) == float(np.median(large)), n


def test_small_array_helpers_are_numpys_numbers() -> None:
    """The detector's 3-vector cross product and column extremes give numpy's numbers exactly."""
    from needlect.detect.common import column_max, column_min, cross3

    rng = np.random.default_rng(7)
    for _ in range(2000):
        a, b = rng.normal(size=3) * 10 ** rng.uniform(-6, 3), rng.normal(size=3)
        assert np.array_equal(cross3(a, b), np.cross(a, b))
    assert np.array_equal(cross3([0.0, 1.0, 0.0], [1.0, 0.0, 0.0]), [0.0, 0.0, -1.0])
    voxels = rng.integers(-50, 500, size=(5000, 3))
    points = rng.normal(size=(300, 3))
    for arr in (voxels, points):
        assert np.array_equal(column_min(arr), arr.min(axis=0))
        assert np.array_equal(column_max(arr), arr.max(axis=0))
        assert column_min(arr).dtype == arr.dtype
    from needlect.detect.candidates import _unique_voxels

    shape = (40, 64, 64)
    repeated = np.concatenate([voxels % np.array(shape), voxels[:1000] % np.array(shape)])
    assert np.array_equal(_unique_voxels(repeated, shape), np.unique(repeated, axis=0))


def test_a_bent_needle_keeps_its_ends_and_says_it_is_bent() -> None:
    """A needle bowed by 2 mm in the image plane (ten straight pieces on a parabola through its
    root and tip; needles bend in tissue): the straight axis lies off its ends by about a
    millimetre, and the ends are still placed along it within 0.3 mm of the truth (judging the
    sections beyond the tip by their distance from the straight axis cut them 5-10 mm short).
    Its bow is measured and warned of."""
    plan = _accuracy_sweep_plan(-10.08, 2.5, seed=3)
    scan = plan.scans[5]
    straight = scan.needles[0]
    root, tip = np.array(straight.root), np.array(straight.tip)
    along = (tip - root) / np.linalg.norm(tip - root)
    s = np.linspace(0.0, 1.0, 11)
    path = [root + f * (tip - root) + 2.0 * 4.0 * f * (1.0 - f) * np.array([1.0, 0, 0]) for f in s]
    pieces = [
        Needle(tip_mm=path[i + 1], root_mm=path[i], diameter_mm=straight.diameter_mm)
        for i in range(10)
    ]
    vol = render_volume(scan.geometry, pieces, plan.clutter, RenderOptions(noise_hu=20.0, seed=5))
    m = measure_needle(vol, ideal_direction=DOWN)
    assert abs(float((m.tip_mm - tip) @ along)) < 0.3
    assert abs(float((m.root_mm - root) @ along)) < 0.3
    # and it says it is bent, by how much (the parabola's sagitta: 2 mm)
    assert m.bow_mm is not None and m.bow_se_mm is not None
    assert abs(m.bow_mm - 2.0) < 0.3 and m.bow_se_mm < 0.1
    (bent,) = [w for w in m.warnings if "the needle is bent" in w]
    assert f"bows {m.bow_mm:.1f} mm" in bent
    # the straight needle of the same scan is not
    m = measure_needle(
        render_volume(scan.geometry, straight, plan.clutter, RenderOptions(noise_hu=20.0, seed=5)),
        ideal_direction=DOWN,
    )
    assert m.bow_mm is not None and m.bow_mm < 0.2
    assert not any("bent" in w for w in m.warnings)


def _benchmark_like_clutter(*specks: Sphere) -> Clutter:
    return body_clutter(half_width_mm=85.0, half_height_mm=65.0, fat_mm=10.0, specks=specks)


def test_metal_speck_beside_the_needle_in_gapped_thick_slices_does_not_tilt_it() -> None:
    """A metal speck 9 mm beside the needle (in the next slice of a 5 mm / 6 mm stack) falls in
    the needle's tube; its section carries five times the needle's signal and pulled the line
    fit 4.7° off (random phantom 23 of benchmarks/accuracy.py, which this copies)."""
    geo = ScanGeometry(
        rows=192,
        cols=192,
        pixel_mm=(1.0, 1.0),
        slice_thickness_mm=5.0,
        slice_spacing_mm=6.0,
        n_slices=7,
        z_start_mm=-20.0,
        gantry_tilt_deg=2.503,
    )
    direction = np.array([-0.73107999, 0.67334308, -0.11014145])
    tip = np.array([-20.156388, 6.26227674, 1.34815644])
    needle = Needle.from_tip_direction(tip, direction, 62.716, diameter_mm=1.27)
    clutter = _benchmark_like_clutter(
        Sphere((-11.5246, -2.2625, -7.0609), 1.4086), Sphere((17.7656, -22.5186, 5.2189), 1.5306)
    )
    vol = render_volume(
        geo, needle, clutter, RenderOptions(noise_hu=38.67, clip="extended", seed=23)
    )
    m = measure_needle(vol, ideal_direction=direction)
    assert angle_error_deg(m.direction, direction) < 1.0
    assert np.linalg.norm(m.tip_mm - tip) < 1.0


def test_oscillating_signal_near_the_tip_on_a_tilted_stack_does_not_cut_the_needle() -> None:
    """On a gantry-tilted, gapped stack (3 mm / 3.6 mm) with extended HU the needle's signal per
    section oscillates between 0.8 and 3.3 times its median near the tip (a metal speck 8 mm
    away adds to it); the steepest of those falls was taken for the tip, 4.1 mm short (random
    phantom 89 of benchmarks/accuracy.py, which this copies)."""
    geo = ScanGeometry(
        rows=192,
        cols=192,
        pixel_mm=(1.0, 1.0),
        slice_thickness_mm=3.0,
        slice_spacing_mm=3.6,
        n_slices=12,
        z_start_mm=-20.0,
        gantry_tilt_deg=-12.8103,
    )
    direction = np.array([-0.88988238, 0.45565272, 0.02213482])
    tip = np.array([-24.94654874, -19.97293538, -0.09976727])
    needle = Needle.from_tip_direction(tip, direction, 60.6286, diameter_mm=1.65)
    clutter = _benchmark_like_clutter(
        Sphere((46.7268, 10.1676, 1.1666), 1.7149),
        Sphere((-18.2062, -18.8520, 3.9297), 1.8617),
        Sphere((-6.4090, 34.3692, -4.3797), 1.0342),
    )
    opts = RenderOptions(ssp="triangle", noise_hu=38.08, clip="extended", seed=89)
    m = measure_needle(render_volume(geo, needle, clutter, opts), ideal_direction=direction)
    assert np.linalg.norm(m.tip_mm - tip) < 1.0
    assert angle_error_deg(m.direction, direction) < 1.0


def test_end_where_the_clipped_needle_signal_is_lower_is_found() -> None:
    """A 12-bit-clipped needle carries less excess in air than in tissue (~0.8 of it), so next
    to one end its signal stays below the median of the whole needle: that end must still be
    found (scan 3 of the 1 mm sweep of benchmarks/accuracy.py; an end rule that asked for 0.8
    of the median inside the end put it 1.2 mm short)."""
    plan = offset_sweep_plan(
        -10.08,
        rows=256,
        cols=256,
        pixel_mm=1.0,
        thickness_mm=1.0,
        spacing_mm=1.0,
        n_slices=24,
        seed=1,
    )
    for k in (1, 2):
        scan = plan.scans[k]
        needle = scan.needles[0]
        opts = RenderOptions(noise_hu=20.0, clip="12bit", seed=100 + k)
        m = measure_needle(render_volume(scan.geometry, needle, plan.clutter, opts), DOWN)
        assert np.linalg.norm(m.tip_mm - needle.tip) < 0.5
        assert np.linalg.norm(m.root_mm - needle.root) < 0.5


@pytest.mark.parametrize(
    ("theta_deg", "thickness", "tilt", "seed", "ssp", "scan"),
    [
        (-10.08, 2.5, -20.0, 71, "triangle", 1),
        (-10.08, 1.0, 20.0, 111, "triangle", 5),
        (-10.08, 5.0, 20.0, 110, "gaussian", 7),
        (-10.08, 5.0, 20.0, 110, "gaussian", 9),
    ],
)
def test_tip_on_a_gantry_tilted_sweep_is_within_a_third_of_a_millimetre(
    theta_deg: float, thickness: float, tilt: float, seed: int, ssp: str, scan: int
) -> None:
    """Scans of tilted offset sweeps (as benchmarks/accuracy.py renders them) whose tip came out
    0.86-0.90 mm long or 2.9 mm short: binned by section, the sheared voxels left a section
    nearly empty next to the tip (a dip the end search stopped at, or a bump beyond the tip).
    A profile shared between nodes (:func:`detect.ends.end_profile`) mends those; on the 5 mm stack
    the last case also needs where each voxel sees the needle (:func:`detect.ends.seen_along`): the
    shared profile alone puts its tip 0.93 mm long.  Both together: within 0.15 mm."""
    vol, needle = _accuracy_sweep_scan(theta_deg, thickness, ssp, 20.0, seed, scan, tilt=tilt)
    m = measure_needle(vol, ideal_direction=DOWN)
    assert np.linalg.norm(m.tip_mm - needle.tip) < 0.3
    # 0.039-0.045° worst on the accuracy benchmark's tilted 5 mm sweeps (README); these 5 mm
    # scans were 0.127° and 0.042° before the end shear was left out of the line fit
    assert angle_error_deg(m.direction, needle.direction) < 0.1


@pytest.mark.parametrize("phase", [0.2, 0.37, 0.63])
def test_depth_of_a_clipped_needle_comes_from_its_unclipped_columns(phase: float) -> None:
    """A 12-bit scanner clips the needle's nearest slice at 3071 HU and not the next one: the
    centroid across the slices then leans to the far slice, by 0.2-0.3 mm on contiguous 2.5 mm
    triangular slices, and by an amount that changes with where the needle sits on the pixel
    grid, so the sweep's slice-phase correction cannot remove it.  Taken from the columns that
    hold no clipped voxel, the depth of a triangular profile (exact when sampled at its FWHM)
    is right to a few hundredths, and a Gaussian's sampling bias is the same wherever the needle
    sits in-plane (a function of the slice phase alone, which the correction removes)."""
    z_true = -12.0 + 5 * 2.5 + phase * 2.5  # slice planes at -12 + 2.5 k
    errors = {}
    for ssp in ("triangle", "gaussian"):
        for x in (0.3, 0.5):  # off the pixel boundary at x = 0
            vol = render_volume(
                geometry(2.5, -12.0),
                vertical_needle(x, z_true),
                CLUTTER,
                RenderOptions(ssp=ssp, noise_hu=0.0, seed=1),  # type: ignore[arg-type]
            )
            m = measure_needle(vol, ideal_direction=DOWN)
            assert any("saturated at 3071" in w for w in m.warnings)
            errors[ssp, x] = m.z_ct_mm - z_true
    assert abs(errors["triangle", 0.3]) < 0.03 and abs(errors["triangle", 0.5]) < 0.03
    assert errors["gaussian", 0.3] == pytest.approx(errors["gaussian", 0.5], abs=0.02)


def test_a_voxel_sees_an_oblique_needle_where_its_slice_normal_meets_the_axis() -> None:
    """For a voxel long along the slice normal and narrow in the image plane (a thick slice of
    fine pixels), the needle point it sees is where the line through it along the normal
    crosses the axis: computed here by intersecting the two lines."""
    from needlect.detect.ends import seen_along

    normal = np.array([0.0, 0.0, 1.0])
    for elevation in (5.0, 20.0, 45.0, 70.0):
        e = math.radians(elevation)
        axis = np.array([math.cos(e), 0.0, math.sin(e)])  # rises through the slices
        voxels = np.array([[0.0, 0.0, dz] for dz in (-3.0, -1.0, 2.0)])  # straight above/below
        m = seen_along(voxels, np.ones(3), axis, normal, pixel_mm=0.01, thickness_mm=40.0)
        # the vertical line through (0, 0, dz) meets the axis x = s cos e, z = s sin e where
        # x = 0, i.e. s = 0: every voxel sees the needle at t = 0, not at its own t = dz sin e
        assert voxels @ m == pytest.approx([0.0, 0.0, 0.0], abs=0.02 * 3.0)
        # a voxel offset along the axis by t sees it at t (the response is only shifted across)
        assert float((2.5 * axis) @ m) == pytest.approx(2.5, abs=1e-9)


def test_a_voxel_sees_a_needle_in_the_slice_plane_at_its_own_place_along_it() -> None:
    from needlect.detect.ends import seen_along

    normal = np.array([0.0, 0.0, 1.0])
    axis = np.array([0.6, 0.8, 0.0])
    rel = np.random.default_rng(0).normal(size=(50, 3))
    m = seen_along(rel, np.ones(50), axis, normal, pixel_mm=1.0, thickness_mm=5.0)
    np.testing.assert_allclose(rel @ m, rel @ axis, atol=1e-12)


def test_end_profile_shares_each_voxel_between_its_two_nearest_nodes() -> None:
    from needlect.detect.ends import end_profile

    # nodes 1 mm apart from the first voxel's place on; the second voxel a quarter of the way
    # from the node at 1 to the one at 2: 3/4 and 1/4 of its weight
    nodes, profile = end_profile(np.array([0.0, 1.25]), np.array([1.0, 2.0]), 1.0)
    at = {round(float(n), 9): float(p) for n, p in zip(nodes, profile, strict=True)}
    assert at[0.0] == pytest.approx(1.0)
    assert at[1.0] == pytest.approx(1.5) and at[2.0] == pytest.approx(0.5)
    assert profile.sum() == pytest.approx(3.0)
    # a row of equal voxels 1.05 steps apart: binned by whole sections one section in twenty
    # gets none (a dip to zero); shared, every node inside the row gets 0.95-1 of one voxel
    t = 0.3 + 1.05 * np.arange(60)
    nodes, profile = end_profile(t, np.ones_like(t), 1.0)
    inside = (nodes > t[0] + 1.0) & (nodes < t[-1] - 1.0)
    assert profile[inside].min() >= 0.95 - 1e-9 and profile[inside].max() <= 1.0 + 1e-9
    binned = np.bincount(np.floor(t - t[0]).astype(int))
    assert binned.min() == 0  # what the shared profile avoids


def test_taper_is_flat_then_a_raised_cosine_to_zero() -> None:
    from needlect.detect.sampling import _taper

    d = np.array([0.0, -1.0, 1.0, 1.5, -1.5, 1.25, 2.0, 3.0])
    expected = [1.0, 1.0, 1.0, 0.5, 0.5, 0.5 * (1 + math.cos(math.pi / 4)), 0.0, 0.0]
    np.testing.assert_allclose(_taper(d, 1.0, 2.0), expected, atol=1e-12)


def test_the_tilt_of_a_needle_along_the_slices_ignores_voxels_far_from_its_axis() -> None:
    """Sections of a level needle (u = 0 across 5 mm slices at u = 0, +-5, +-10; in-plane
    v = -3..3): a symmetric profile, plus signal that grows along the needle in voxels no
    needle profile reaches (two slices away, or 3 pixels aside).  The centroids of the whole
    tube tilt with it; the near-axis window leaves the slope exactly 0."""
    from needlect.detect.axis import _section_slope
    from needlect.detect.sampling import near_axis_window

    n_sec = 40
    t, u, v = (
        g.ravel()
        for g in np.meshgrid(
            np.arange(n_sec, dtype=float),
            [-10.0, -5.0, 0.0, 5.0, 10.0],
            np.arange(-3.0, 4.0),
            indexing="ij",
        )
    )
    profile = np.exp(-(u**2) / 8.0) * np.exp(-(v**2) / 0.5)
    stray = np.where((u == 10.0) | ((np.abs(v) == 3.0) & (u == 5.0)), 0.02 * t, 0.0)
    w = 100.0 * profile + stray
    bins = t.astype(np.intp)
    ok = np.ones(n_sec, dtype=bool)
    design = np.stack([np.ones(n_sec), np.arange(n_sec, dtype=float)], axis=1)
    signal = np.bincount(bins, weights=w)
    plain = _section_slope(bins, n_sec, ok, design, w, u, signal)
    g = near_axis_window(u, v, 1.0, 3.5, 11.0, thickness=5.0, spacing=5.0, pix=1.0)
    near = _section_slope(bins, n_sec, ok, design, w * g, u, signal)
    assert plain is not None and abs(plain) > 1e-3  # the premise: the stray signal tilts it
    assert near == pytest.approx(0.0, abs=1e-12)


def test_the_end_shear_of_a_needle_crossing_the_slices_is_left_out_of_its_line() -> None:
    """A needle 20° out of the slice plane on 5 mm slices: an off-axis voxel sees it up to
    5 mm x cot(70°) = 1.82 mm further along or back, so the sections whose centres lie within
    1.82 - 0.5 mm of the first and last are left out; one along the slices keeps them all, and
    none are left out when fewer than half would remain."""
    from needlect.detect.tube import _without_end_shear

    normal = np.array([0.0, 0.0, 1.0])
    e = math.radians(20.0)
    crossing = np.array([math.cos(e), 0.0, math.sin(e)])
    mid = np.arange(21, dtype=float)
    ok = np.ones(21, dtype=bool)
    kept = _without_end_shear(ok, mid, crossing, normal, 5.0, 1.0)
    assert np.flatnonzero(~kept).tolist() == [0, 1, 19, 20]
    along = np.array([0.6, 0.8, 0.0])
    assert _without_end_shear(ok, mid, along, normal, 5.0, 1.0).all()
    short = np.zeros(21, dtype=bool)
    short[8:13] = True  # 5 sections: the shear would leave one
    assert np.array_equal(_without_end_shear(short, mid, crossing, normal, 5.0, 1.0), short)


def test_the_axis_of_a_needle_crossing_tilted_5mm_slices_is_not_bent_by_its_ends() -> None:
    """Scans 5 and 6 of the -20° tilted 5 mm sweep of benchmarks/accuracy.py: their end
    sections, seen past the needle's ends on one side, had the direction 0.13° and 0.12° off;
    without them, within 0.05°."""
    for scan in (5, 6):
        vol, needle = _accuracy_sweep_scan(-10.08, 5.0, "gaussian", 20.0, 270, scan, tilt=-20.0)
        m = measure_needle(vol, ideal_direction=DOWN)
        assert angle_error_deg(m.direction, needle.direction) < 0.06


def _biased_sections(
    slope: float, bias_mm: float, noise_mm: float, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Sections of a needle 60 mm long along t whose depth across 2.5 mm slices is
    ``u = 0.2 + slope t`` (the normal along u: ζ = u), with centroids off by
    ``bias_mm · sin(2π φ)`` at the needle's phase φ between the planes at ζ = 0, 2.5, ...: the
    true line, the noisy centroids, their weights and the true depth."""
    rng = np.random.default_rng(seed)
    t = np.arange(-30.0, 30.0, 1.0)
    depth = 0.2 + slope * t
    phase = np.mod(depth / 2.5, 1.0)
    u = depth + bias_mm * np.sin(2 * np.pi * phase) + rng.normal(0.0, noise_mm, t.size)
    return t, u, np.full(t.size, 1000.0), depth


def test_the_slice_phase_bias_along_a_needle_crossing_the_planes_is_fitted_out() -> None:
    """A needle rising one spacing over its 60 mm with a 0.12 mm slice-phase bias (a Gaussian
    profile at 2.5 mm, see the docstring) and 0.01 mm of noise: the plain line tilts by 0.19°;
    the line fitted with the harmonic is the true one (the slope's noise is 0.004°)."""
    from needlect.detect.common import weighted_lstsq
    from needlect.detect.sampling import phase_corrected_line

    slope = 2.5 / 60.0
    t, u, w, _ = _biased_sections(slope, -0.12, 0.01)
    plain = weighted_lstsq(np.stack([np.ones_like(t), t], axis=1), u, w)
    assert abs(math.degrees(math.atan(plain[1]) - math.atan(slope))) > 0.1
    fitted = phase_corrected_line(t, u, w, 0.0, 0.0, 1.0, 0.0, 2.5)
    assert fitted is not None
    assert abs(math.degrees(math.atan(fitted[1]) - math.atan(slope))) < 0.01
    assert abs(fitted[0] - 0.2) < 0.01


def test_the_slice_phase_line_is_left_alone_where_the_data_cannot_tell_it() -> None:
    """No correction for a needle at one depth (one phase: its bias is an offset, the sweep's
    business), for centroids without a bias (nothing significant), and for a needle rising
    through part of a spacing with a CT's noise (the harmonic would trade for the slope)."""
    from needlect.detect.sampling import phase_corrected_line

    t, u, w, _ = _biased_sections(0.0, -0.12, 0.01)
    assert phase_corrected_line(t, u, w, 0.0, 0.0, 1.0, 0.0, 2.5) is None
    t, u, w, _ = _biased_sections(7.5 / 60.0, 0.0, 0.01, seed=3)
    assert phase_corrected_line(t, u, w, 0.0, 0.0, 1.0, 0.0, 2.5) is None
    t, u, w, _ = _biased_sections(1.8 / 60.0, -0.12, 0.07, seed=4)
    assert phase_corrected_line(t, u, w, 0.0, 0.0, 1.0, 0.0, 2.5) is None


def test_a_slice_phase_bias_beyond_the_plausible_is_not_fitted(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A 0.3 mm bias (0.12 spacings) is fitted; with the plausible bias capped at 0.1 spacings
    it is not (no slice profile samples that badly: something else bends the centroids)."""
    from needlect.detect import sampling

    t, u, w, _ = _biased_sections(2.5 / 60.0, -0.3, 0.01)
    assert sampling.phase_corrected_line(t, u, w, 0.0, 0.0, 1.0, 0.0, 2.5) is not None
    monkeypatch.setattr(sampling, "PHASE_MAX_BIAS", 0.1)
    assert sampling.phase_corrected_line(t, u, w, 0.0, 0.0, 1.0, 0.0, 2.5) is None


def _phantom_71_on_a_flat_background(tip_z: float, noise: float) -> tuple[CTVolume, Needle]:
    """Random phantom 71 of benchmarks/accuracy.py (2.5 mm contiguous Gaussian slices, a 48 mm
    needle rising 1.8 mm across them; its tip at ``tip_z``) on a plain 40 HU background."""
    geo = random_geometry(2.5, 2.5)  # 192 x 192 px of 1 mm, 16 slices from z = -20 mm
    direction = np.array([-0.02597684, 0.99899807, 0.03644266])
    needle = Needle.from_tip_direction(
        np.array([0.69771542, 3.89626946, tip_z]), direction, 48.4, diameter_mm=1.27
    )
    opts = RenderOptions(ssp="gaussian", noise_hu=noise, clip="extended", seed=71)
    return render_volume(geo, needle, Clutter(background_hu=40.0), opts), needle


def test_a_needle_rising_through_contiguous_gaussian_slices_is_not_tilted_by_their_phase() -> None:
    """Random phantom 71 of benchmarks/accuracy.py on a plain 40 HU background, nearly
    noise-free and 1 mm deeper: a 48 mm needle rising 1.8 mm through 2.5 mm Gaussian slices.
    The centroids' slice-phase bias (±0.12 mm) bends along it, and the plain line had it
    0.35° off across the slices; fitted with the bias, within 0.05°."""
    vol, needle = _phantom_71_on_a_flat_background(tip_z=-1.81156997, noise=2.0)
    m = measure_needle(vol, ideal_direction=needle.direction)
    assert angle_error_deg(m.direction, needle.direction) < 0.05


def test_the_slice_phase_bias_along_a_needle_crossing_tilted_5mm_slices_is_fitted_out() -> None:
    """Scan 6 of the +20° tilted 5 mm sweep of benchmarks/accuracy.py: its vertical needle
    crosses the sheared slices, and the centroids' slice-phase bias (up to 0.3 mm on 5 mm
    Gaussian slices) bent the plain line 0.045° off; fitted with the bias, 0.023°."""
    vol, needle = _accuracy_sweep_scan(-10.08, 5.0, "gaussian", 20.0, 310, 6, tilt=20.0)
    m = measure_needle(vol, ideal_direction=DOWN)
    assert angle_error_deg(m.direction, needle.direction) < 0.035


@pytest.mark.parametrize(
    ("thickness_mm", "diameter_mm"),
    [(1.0, 1.0), (1.25, 1.0), (1.5, 1.0), (2.5, 1.0), (1.0, 0.908), (1.25, 0.908), (2.5, 1.65)],
)
def test_the_slice_grid_expects_the_centroid_bias_of_a_needle_through_gaussian_slices(
    thickness_mm: float, diameter_mm: float
) -> None:
    """The slice-phase bias :func:`needlect.detect.sampling.slice_plane_grid` expects on
    contiguous slices is the one a needle of that diameter gives: the across-slice centroid of a
    disk, each slice weighing its chords by a Gaussian slice profile (the renderer's
    :func:`needlect.synth.ssp.chord_weight`), worst over the phases.  For a 20 G needle on 1 mm
    slices that is 0.026 mm; with a 1 mm needle width taken as a FWHM it came out 0.004."""
    from needlect.detect.sampling import slice_plane_grid
    from needlect.synth.ssp import chord_weight
    from tests.helpers.dicom_factory import truth_volume

    grid = slice_plane_grid(truth_volume(n=12, step_mm=thickness_mm), diameter_mm)
    assert grid is not None
    radius = 0.5 * diameter_mm
    u = np.linspace(-radius, radius, 4001)[1:-1]  # across the needle in the image plane
    half_chord = np.sqrt(radius**2 - u**2)  # along the slice normal, at each u
    planes = thickness_mm * np.arange(-8, 9)
    worst = 0.0
    for depth in np.linspace(0.0, thickness_mm, 41):
        lo, hi = depth - planes[:, None] - half_chord, depth - planes[:, None] + half_chord
        signal = chord_weight(lo, hi, "gaussian", thickness_mm).sum(axis=1)
        worst = max(worst, abs(float(signal @ planes / signal.sum()) - depth))
    assert worst > 0.015 * thickness_mm  # the bias is there to be expected
    assert grid.gaussian_bias_mm == pytest.approx(worst, rel=0.3)


def test_a_bias_within_plus_minus_b_tilts_a_line_by_at_most_three_b_over_its_length() -> None:
    """The bound the warning of :func:`needlect.detect.sampling.phase_tilt_bound_deg` states:
    whatever part of a spacing, and whichever phases, a needle 59 mm long rises through, a
    slice-phase bias of ±0.12 mm moves its plain line's slope by at most 3 B / L (0.35°), and by
    more than half of that somewhere (the bound is not loose)."""
    from needlect.detect.common import weighted_lstsq

    t = np.arange(-30.0, 30.0, 1.0)
    design = np.stack([np.ones_like(t), t], axis=1)
    worst = 0.0
    for rise in np.linspace(0.3, 5.0, 48):
        for depth in np.linspace(0.0, 2.5, 6, endpoint=False):
            true = depth + rise / 60.0 * t
            u = true - 0.12 * np.sin(2 * np.pi * np.mod(true / 2.5, 1.0))
            slope = weighted_lstsq(design, u, np.ones_like(t))[1]
            worst = max(worst, abs(math.atan(slope) - math.atan(rise / 60.0)))
    assert 0.5 * 3 * 0.12 / 59.0 < worst <= 3 * 0.12 / 59.0


def test_a_needle_rising_through_part_of_a_spacing_says_its_tilt_may_be_off() -> None:
    """The same needle as above with a CT's noise (σ = 35 HU): the bias is not fitted (it would
    trade for the slope), and the scan says how far its tilt may be off: a bound that covers
    the actual error (0.35°).  A sweep's needle at one depth says nothing of the kind."""
    vol, needle = _phantom_71_on_a_flat_background(tip_z=-2.81156997, noise=34.5)
    m = measure_needle(vol, ideal_direction=needle.direction)
    said = [w for w in m.warnings if "may be off by up to" in w]
    assert len(said) == 1
    bound = float(said[0].split("up to ")[1].split("°")[0])
    error = angle_error_deg(m.direction, needle.direction)
    assert error > 3 * m.direction_se_deg  # what direction_se_deg alone would not cover
    assert error <= bound
    level, _ = _accuracy_sweep_scan(-10.08, 2.5, "gaussian", 20.0, 1, 3)
    assert not any("may be off" in w for w in measure_needle(level, ideal_direction=DOWN).warnings)


def _accuracy_sweep_plan(theta: float, thickness: float, seed: int, tilt: float = 0.0) -> ScanPlan:
    """An offset sweep as benchmarks/accuracy.py (and tips.py) plan it: 256 x 256 at 1 mm,
    contiguous slices, a tilted stack 60 mm deep."""
    n_slices = max(8, math.ceil(24.0 / thickness))
    if tilt:
        n_slices = max(n_slices, math.ceil(60.0 / thickness))
    return offset_sweep_plan(
        theta,
        rows=256,
        cols=256,
        pixel_mm=1.0,
        thickness_mm=thickness,
        spacing_mm=thickness,
        n_slices=n_slices,
        tilt_deg=tilt,
        seed=seed,
    )


def _accuracy_sweep_scan(
    theta: float,
    thickness: float,
    ssp: str,
    noise: float,
    seed: int,
    scan: int,
    tilt: float = 0.0,
    streaks: bool = False,
    clip: str = "12bit",
    bevel_deg: float = 90.0,
) -> tuple[CTVolume, Needle]:
    """One scan of :func:`_accuracy_sweep_plan` rendered as benchmarks/accuracy.py does."""
    plan = _accuracy_sweep_plan(theta, thickness, seed, tilt)
    needle = replace(plan.scans[scan].needles[0], bevel_deg=bevel_deg)
    opts = RenderOptions(
        ssp=ssp,  # type: ignore[arg-type]
        noise_hu=noise,
        streaks=streaks,
        clip=clip,  # type: ignore[arg-type]
        seed=seed * 100 + scan,
    )
    return render_volume(plan.scans[scan].geometry, needle, plan.clutter, opts), needle


@pytest.mark.parametrize("angle", [0.25, 0.5, 2.0])
def test_an_unclipped_needle_just_off_the_pixel_columns_keeps_its_direction(angle: float) -> None:
    """The sweep's needle turned in the image plane by a small angle off the pixel columns,
    unclipped: measured to 0.05° (accuracy.py --inplane: at most 0.033°).  Clipped, the same
    needles are off by up to 0.26° (docs/accuracy.md: *Needles nearly along the pixel grid*),
    which this does not pin."""
    plan = _accuracy_sweep_plan(-10.08, 1.0, 1)
    needle = plan.scans[4].needles[0]
    a = math.radians(angle)
    d = np.array([math.sin(a), math.cos(a), 0.0])
    turned = replace(needle, root_mm=tuple(needle.tip - needle.length_mm * d))
    opts = RenderOptions(ssp="gaussian", noise_hu=20.0, clip="none", seed=104)
    vol = render_volume(plan.scans[4].geometry, turned, plan.clutter, opts)
    m = measure_needle(vol, ideal_direction=d)
    assert angle_error_deg(m.direction, turned.direction) < 0.05


def test_a_needle_between_two_clipped_pixel_columns_keeps_its_depth() -> None:
    """Scan 8 of the 1 mm clipped Gaussian sweep of benchmarks/accuracy.py: the needle sits
    0.04 px from the boundary between two pixel columns that both clip, so its flanks hold only
    ~2 % of its signal and its depth came from the clipped columns, whose centroid is pushed
    across the slices (0.123 mm off).  The weak flanks' depth is taken there, for the clipped
    columns' is 3.4 of its standard errors off it: within 0.03 mm of the truth, with a standard
    error that says it is noisier (over 0.005 mm, against 0.0016 from the clipped columns).
    Scan 5 of the same sweep, whose two depths differ by 1.3 standard errors, keeps the clipped
    columns' (0.040 mm off)."""
    vol, needle = _accuracy_sweep_scan(-10.08, 1.0, "gaussian", 20.0, 1, 8)
    m = measure_needle(vol, ideal_direction=DOWN)
    assert m.saturated_voxels > 200
    assert abs(m.z_ct_mm - float(needle.midpoint_mm[2])) < 0.03
    assert m.z_ct_se_mm > 0.005
    vol, needle = _accuracy_sweep_scan(-10.08, 1.0, "gaussian", 20.0, 1, 5)
    m = measure_needle(vol, ideal_direction=DOWN)
    assert abs(m.z_ct_mm - float(needle.midpoint_mm[2])) < 0.05 and m.z_ct_se_mm < 0.003


def _turned_clipped_sweep(theta: float, angle: float) -> list[tuple[NeedleMeasurement, Needle]]:
    """The 1 mm clipped sweep of benchmarks/accuracy.py (seed 1, 11 scans) with its needle
    turned in the image plane by ``angle`` degrees off the pixel columns about its tip."""
    plan = _accuracy_sweep_plan(theta, 1.0, 1)
    a = math.radians(angle)
    d = np.array([math.sin(a), math.cos(a), 0.0])
    out = []
    for k, scan in enumerate(plan.scans):
        needle = scan.needles[0]
        turned = replace(needle, root_mm=tuple(needle.tip - needle.length_mm * d))
        opts = RenderOptions(ssp="gaussian", noise_hu=20.0, clip="12bit", seed=100 + k)
        vol = render_volume(scan.geometry, turned, plan.clutter, opts)
        out.append((measure_needle(vol, ideal_direction=d), turned))
    return out


def _sweep_direction_of(measured: list[tuple[NeedleMeasurement, Needle]]) -> SweepDirection:
    sd = sweep_direction(
        [m.direction for m, _ in measured],
        [True] * len(measured),
        ideal_directions=[tuple(n.direction) for _, n in measured],
        grid_phases_px=[m.grid_phase_px for m, _ in measured],
        grid_angles_deg=[m.grid_angle_deg for m, _ in measured],
        clipped=[m.saturated_voxels > 0 for m, _ in measured],
    )
    assert sd is not None
    return sd


def test_the_sweeps_mean_direction_averages_out_the_clipped_in_plane_pull() -> None:
    """The 1 mm clipped sweep (θ_r = -10.08°) with its needle 0.25° off the pixel columns: the
    clipped core's pull towards the boundary between two pixel columns tilts single scans by up
    to 0.26° (accuracy.py --inplane), by an amount that depends on where on the pixel grid the
    needle sits.  The sweep moves it across the grid by 19.7 mm a step (0.69 px modulo a
    pixel), so the pull averages out of the sweep's mean direction: within 0.05° of the truth
    (0.016° measured), with the grid phases spread (resultant under 0.5) and no warning."""
    measured = _turned_clipped_sweep(-10.08, 0.25)
    truth = measured[0][1].direction
    worst = max(angle_error_deg(m.direction, n.direction) for m, n in measured)
    assert worst > 0.15  # the pull that the mean removes
    assert all(m.saturated_voxels > 0 and m.grid_angle_deg is not None for m, _ in measured)
    # each scan says its direction may carry the pull
    assert all(any("off the pixel columns" in w for w in m.warnings) for m, _ in measured)
    sd = _sweep_direction_of(measured)
    assert angle_error_deg(sd.direction, truth) < 0.05
    assert sd.angle_error_deg == pytest.approx(angle_error_deg(sd.direction, truth))
    assert sd.grid_phase_resultant is not None and sd.grid_phase_resultant < 0.5
    assert sd.warnings == ()


def test_a_sweep_whose_clipped_needle_keeps_its_place_on_the_pixel_grid_is_warned_of() -> None:
    """The same at θ_r = 0: every step moves the needle by 20 mm, 20 whole pixels, so it sits at
    one place on the pixel grid in every scan (the phases within 0.04 px of each other) and the
    pull does not average out (the mean is off by 0.12°): the sweep direction says so."""
    measured = _turned_clipped_sweep(0.0, 0.25)
    phases = [m.grid_phase_px for m, _ in measured]
    assert all(p is not None for p in phases)
    sd = _sweep_direction_of(measured)
    assert sd.grid_phase_resultant is not None and sd.grid_phase_resultant > 0.9
    assert len(sd.warnings) == 1 and "one place on the pixel grid" in sd.warnings[0]


def test_the_place_on_the_pixel_grid_is_given_only_near_a_pixel_axis() -> None:
    """grid_phase_px is the fractional pixel index across a needle along the slices within 5°
    of a pixel axis, so it follows the needle's true place (unclipped: to 0.05 px), and is None
    for one turned 8° off the columns; a needle along the columns is not warned of the pull."""
    plan = _accuracy_sweep_plan(-10.08, 1.0, 1)
    scan = plan.scans[4]
    needle = scan.needles[0]
    vol = render_volume(scan.geometry, needle, plan.clutter, RenderOptions(clip="none", seed=104))
    m = measure_needle(vol, ideal_direction=DOWN)
    assert m.grid_angle_deg is not None and m.grid_angle_deg < 0.05
    assert not any("off the pixel" in w for w in m.warnings)  # along them: moved, not tilted
    col = float(vol.patient_to_voxel(needle.midpoint_mm)[2])
    true_phase = col - math.floor(col + 0.5)
    assert m.grid_phase_px is not None
    assert abs((m.grid_phase_px - true_phase + 0.5) % 1.0 - 0.5) < 0.05
    a = math.radians(8.0)
    d = np.array([math.sin(a), math.cos(a), 0.0])
    turned = replace(needle, root_mm=tuple(needle.tip - needle.length_mm * d))
    vol = render_volume(scan.geometry, turned, plan.clutter, RenderOptions(clip="none", seed=104))
    m = measure_needle(vol, ideal_direction=d)
    assert m.grid_angle_deg is None and m.grid_phase_px is None


@pytest.mark.parametrize(("thickness", "ssp"), [(2.5, "triangle"), (5.0, "gaussian")])
def test_a_bevelled_tip_is_placed_at_its_point_when_the_bevel_is_known(
    thickness: float, ssp: str
) -> None:
    """A needle bevelled at 25° (a 2.7 mm face on 18 G): its signal falls to half about
    mid-face, so the end found is short of the point by more than 0.9 mm; told the face,
    measure_needle moves the tip forward by half of it, to within 0.4 mm of the point (along
    the needle; the truth's tip is the point), and the root stays where it was."""
    vol, needle = _accuracy_sweep_scan(-10.08, thickness, ssp, 20.0, 41, 3, bevel_deg=25.0)
    face = needle.bevel_length_mm
    assert face == pytest.approx(1.27 / math.tan(math.radians(25.0)))
    plain = measure_needle(vol, ideal_direction=DOWN)
    known = measure_needle(vol, ideal_direction=DOWN, bevel_face_mm=face)
    along = float((plain.tip_mm - needle.tip) @ needle.direction)
    assert along < -0.9
    assert abs(float((known.tip_mm - needle.tip) @ needle.direction)) < 0.4
    assert known.tip_bevel_offset_mm == pytest.approx(face / 2) and plain.tip_bevel_offset_mm == 0
    np.testing.assert_allclose(known.root_mm, plain.root_mm)
    assert known.length_mm == pytest.approx(plain.length_mm + face / 2)
    with pytest.raises(ValueError, match="bevel_face_mm"):
        measure_needle(vol, ideal_direction=DOWN, bevel_face_mm=-1.0)


def test_what_lies_beyond_the_tip_does_not_tilt_the_needle() -> None:
    """Scan 2 of the 5 mm triangular sweep of benchmarks/accuracy.py, nearly noise-free: a thin
    bright edge crosses the needle's line 7 mm beyond its tip, in every slice.  Its section
    passed as needle and, 0.6 mm off the axis across the slices, tilted the axis by 0.048°;
    left out (it lies beyond the thresholded needle), the direction is right to 0.003°."""
    vol, needle = _accuracy_sweep_scan(-15.0, 5.0, "triangle", 2.0, 14, 2)
    m = measure_needle(vol, ideal_direction=DOWN)
    assert angle_error_deg(m.direction, needle.direction) < 0.01


def test_the_tilt_of_a_needle_in_noisy_5mm_slices_comes_from_near_its_axis() -> None:
    """The scans of the noisy (σ = 40 HU) 5 mm triangular sweep of benchmarks/accuracy.py with
    the worst directions (0.06-0.13° from the whole tube's centroids): from near the axis they
    are within 0.05°."""
    worst = 0.0
    for scan in (2, 3, 5, 8):
        vol, needle = _accuracy_sweep_scan(-15.0, 5.0, "triangle", 40.0, 14, scan)
        m = measure_needle(vol, ideal_direction=DOWN)
        worst = max(worst, angle_error_deg(m.direction, needle.direction))
    assert worst < 0.06


def _rising_in_gapped_slices(
    ssp: str,
    elevation_deg: float,
    centre_z_mm: float,
    settings: DetectorSettings | None = None,
    spacing_mm: float = 6.0,
) -> tuple[Needle, NeedleMeasurement]:
    """A 60 mm needle at 40° in the slice plane and ``elevation_deg`` out of it, centred at
    ``z = centre_z_mm``, in 5 mm slices every ``spacing_mm`` (planes at z = -20 + 6 k for the
    default 6 mm), σ = 20 HU; and its measurement (ideal direction: its own; the detector's
    ``settings``)."""
    geo = ScanGeometry(
        rows=160,
        cols=160,
        pixel_mm=(1.0, 1.0),
        slice_thickness_mm=5.0,
        slice_spacing_mm=spacing_mm,
        n_slices=round(48.0 / spacing_mm),
        z_start_mm=-20.0,
    )
    a, b = math.radians(40.0), math.radians(elevation_deg)
    direction = np.array([math.sin(a), math.cos(a) * math.cos(b), math.cos(a) * math.sin(b)])
    centre = np.array([0.0, -20.0, centre_z_mm])
    needle = Needle.from_tip_direction(centre + 30.0 * direction, direction, 60.0)
    vol = render_volume(geo, needle, CLUTTER, RenderOptions(ssp=ssp, noise_hu=20.0, seed=1))  # type: ignore[arg-type]
    return needle, measure_needle(vol, ideal_direction=direction, settings=settings)


@pytest.mark.parametrize(
    ("ssp", "elevation_deg", "tol_deg"),
    [("gaussian", -3.0, 0.1), ("gaussian", 2.0, 0.15), ("triangle", 5.0, 0.6)],
)
def test_needle_rising_through_gapped_thick_slices(
    ssp: str, elevation_deg: float, tol_deg: float
) -> None:
    """5 mm slices every 6 mm and a needle a few degrees out of the slice plane, rising by less
    than a spacing: the across-slice centroid line makes it up to twice as steep (1.4-2.1°
    wrong here); the fit through the Gaussian slice-profile model gets it right for a Gaussian
    profile and within a fraction of the rise for a triangular one (the shape is assumed)."""
    needle, m = _rising_in_gapped_slices(ssp, elevation_deg, 1.0)  # between planes -2 and 4
    direction = needle.direction
    assert angle_error_deg(m.direction, direction) < tol_deg
    assert np.linalg.norm(m.tip_mm - needle.tip) < 0.5
    assert abs(m.z_ct_mm - needle.midpoint_mm[2]) < 0.05
    # between the planes both slices see it and the model gives the rise: nothing to warn of
    assert not any("may be off by up to" in w for w in m.warnings)
    assert m.direction_bias_bound_deg is None


def test_without_the_slice_profile_model_a_rising_needle_is_too_steep() -> None:
    """The same needle with the slice-profile model switched off (``DetectorSettings``): the
    across-slice centroid line gives its depth, and its rise comes out too steep."""
    needle, m = _rising_in_gapped_slices("gaussian", -3.0, 1.0, DetectorSettings(ssp_model=False))
    assert angle_error_deg(m.direction, needle.direction) > 0.5


@pytest.mark.parametrize(("ssp", "elevation_deg"), [("gaussian", 2.5), ("triangle", 3.0)])
def test_a_needle_rising_on_a_gapped_slice_plane_is_warned_about(
    ssp: str, elevation_deg: float
) -> None:
    """5 mm slices every 6 mm and a needle centred on a slice plane, rising 2.6-3.1 mm over its
    60 mm: that slice alone sees it, and its centroid stays at the plane, so the rise comes out
    0.1-0.8 mm and the direction 1.3-2.0° off while its own standard error is 0.07°.  The scan
    says so: a warning bounds the direction's error across the slices, and the bound holds."""
    needle, m = _rising_in_gapped_slices(ssp, elevation_deg, 4.0)  # on the plane z = 4
    direction = needle.direction
    err = angle_error_deg(m.direction, direction)
    assert err > 10 * m.direction_se_deg  # what the warning is for
    (warning,) = [w for w in m.warnings if "may be off by up to" in w]
    assert "seen by that slice alone" in warning
    bound = float(warning.split("up to ")[1].split("°")[0])
    assert err <= bound
    assert m.direction_bias_bound_deg == pytest.approx(bound, abs=0.005)
    # its depth is not measured either, and the bound the warning gives for it holds
    depth = float(warning.split("it may lie up to ")[1].split(" mm")[0])
    assert max(abs(m.tip_mm[2] - needle.tip_mm[2]), abs(m.root_mm[2] - needle.root_mm[2])) > 0.5
    assert abs(m.tip_mm[2] - needle.tip_mm[2]) <= depth
    assert abs(m.root_mm[2] - needle.root_mm[2]) <= depth


def test_a_level_needle_off_a_gapped_slice_plane_is_warned_of_its_depth() -> None:
    """5 mm slices 7.5 mm apart and a level needle 2.2 mm off a slice plane (z = 2.5 - 20 + 15):
    that slice alone sees it, its centroid stays near the plane, and the needle's depth comes
    out 1.7 mm off, with a z_ct_se_mm of hundredths.  The warning says that the depth is
    not measured and bounds it (2.9 mm: where the next slice would see a quarter of the
    signal), and the bound holds."""
    needle, m = _rising_in_gapped_slices("gaussian", 0.0, -20.0 + 15.0 + 2.2, spacing_mm=7.5)
    z_err = abs(m.z_ct_mm - needle.midpoint_mm[2])
    assert z_err > 1.5 and z_err > 10 * m.z_ct_se_mm  # what the warning is for
    (warning,) = [w for w in m.warnings if "seen by that slice alone" in w]
    depth = float(warning.split("it may lie up to ")[1].split(" mm")[0])
    assert depth == pytest.approx(2.9, abs=0.05)
    assert z_err <= depth


@pytest.mark.parametrize("integer", [False, True])
def test_excess_in_a_region_is_the_whole_volume_excess_there(integer: bool) -> None:
    """The top-hat of a block (inside the slice, and reaching its edges) is exactly the whole
    volume's top-hat there, in float32 and in int16; outside the block it is 0."""
    from dataclasses import replace

    from needlect.detect import thin_structure_excess

    vol = render_volume(
        geometry(2.5, -12.0), vertical_needle(7.0, 0.4), CLUTTER, RenderOptions(seed=4)
    )
    if integer:
        vol = replace(vol, hu=np.rint(vol.hu), integer_hu=True)
    full = thin_structure_excess(vol)
    for region in [
        (slice(2, 7), slice(40, 90), slice(60, 75)),  # inside
        (slice(0, 3), slice(0, 30), slice(140, 160)),  # at the corner of the slice
    ]:
        part = thin_structure_excess(vol, region=region)
        assert part.dtype == full.dtype
        assert np.array_equal(part[region], full[region])
        rest = np.ones(vol.shape, dtype=bool)
        rest[region] = False
        assert not np.any(part[rest])


def test_binned_volume_averages_each_2x2_block_at_its_centre() -> None:
    from needlect.detect import binned_2x2

    vol = render_volume(
        replace_geometry(geometry(2.5, -12.0), rows=161, pixel_mm=(0.8, 0.7)),
        vertical_needle(7.0, 0.4),
        CLUTTER,
        RenderOptions(seed=5),
    )
    binned = binned_2x2(vol)
    assert binned is not None and binned.integer_hu
    assert binned.shape == (vol.n_slices, 80, 80)  # the odd last row is left out
    assert binned.pixel_spacing_mm == (1.6, 1.4)
    block = vol.hu[3, 20:22, 34:36].astype(np.float64)
    assert abs(float(binned.hu[3, 10, 17]) - block.mean()) <= 0.5
    # every block of every slice (the slices are binned in one call: no block mixes two)
    n, rows, cols = binned.shape
    blocks = vol.hu[:, : 2 * rows, : 2 * cols].astype(np.float64)
    means = blocks.reshape(n, rows, 2, cols, 2).mean(axis=(2, 4))
    assert float(np.abs(binned.hu - means).max()) <= 0.5
    centre = vol.voxel_to_patient([[3, 20.5, 34.5]])[0]
    np.testing.assert_allclose(binned.voxel_to_patient([[3, 10, 17]])[0], centre, atol=1e-9)
    assert binned_2x2(render_volume(geometry(2.5, -12.0, n=2), [], CLUTTER)) is not None
    small = replace_geometry(geometry(2.5, -12.0, n=2), rows=100)
    assert binned_2x2(render_volume(small, [], CLUTTER)) is None  # too few pixels
    coarse = replace_geometry(geometry(2.5, -12.0, n=2), pixel_mm=(1.2, 1.2))
    assert binned_2x2(render_volume(coarse, [], CLUTTER)) is None  # pixels too large


def replace_geometry(g: ScanGeometry, **changes: object) -> ScanGeometry:
    from dataclasses import replace

    if "rows" in changes and "cols" not in changes:
        changes["cols"] = 160
    return replace(g, **changes)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("thickness", "tilt", "phi_a"), [(1.0, 0.0, 0.0), (5.0, 0.0, 30.0), (2.5, 20.0, 0.0)]
)
def test_searching_near_the_binned_needle_measures_what_the_whole_search_does(
    thickness: float, tilt: float, phi_a: float
) -> None:
    """The needle found on the binned volume and then in the block around it is measured as
    the whole-volume search measures it, on straight, oblique and gantry-tilted stacks, with a
    metal speck and bone in the scan; both are near the truth."""
    import needlect.detect as detect

    a = math.radians(phi_a)
    direction = np.array([math.sin(a), math.cos(a), 0.0])
    needle = Needle.from_tip_direction(np.array([5.0, -35.0, 0.3]), direction, 50.0, 1.27)
    clutter = body_clutter(
        half_width_mm=70.0, half_height_mm=55.0, fat_mm=8.0, specks=(Sphere((-30, 10, 2), 1.5),)
    )
    z_start, n = (-40.0, 32) if tilt else (-20.0, math.ceil(40.0 / thickness))
    g = geometry(thickness, z_start, n=n, tilt=tilt)
    vol = render_volume(g, needle, clutter, RenderOptions(noise_hu=20.0, seed=6))
    margin = 1.5 * thickness + 6.0
    assert detect.find_needle_near_binned(vol, margin) is not None  # the binned way is taken
    near = measure_needle(vol, ideal_direction=needle.direction)
    whole = measure_needle(
        vol, ideal_direction=needle.direction, settings=DetectorSettings(binned_search=False)
    )
    np.testing.assert_allclose(near.tip_mm, whole.tip_mm, atol=1e-6)
    np.testing.assert_allclose(near.direction, whole.direction, atol=1e-9)
    assert near.z_ct_mm == pytest.approx(whole.z_ct_mm, abs=1e-6)
    assert near.slice_index == whole.slice_index and near.warnings == whole.warnings
    assert float(np.linalg.norm(near.tip_mm - needle.tip)) < 1.5
    assert angle_error_deg(near.direction, needle.direction) < 0.5


def test_a_needle_going_on_past_the_searched_block_is_searched_for_in_the_whole_volume(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """When the needle's measuring box does not fit in the block searched at full resolution
    (here: a block made too small), the whole volume is searched instead: same result."""
    from needlect.detect import choice

    vol = render_volume(
        geometry(2.5, -12.0), vertical_needle(7.0, 0.4), CLUTTER, RenderOptions(seed=7)
    )
    expected = measure_needle(vol, ideal_direction=DOWN)
    monkeypatch.setattr(choice, "REGION_EXTRA_MM", -8.0)
    assert choice.find_needle_near_binned(vol, 1.5 * 2.5 + 6.0) is None
    got = measure_needle(vol, ideal_direction=DOWN)
    assert got.z_ct_mm == expected.z_ct_mm and np.array_equal(got.tip_mm, expected.tip_mm)


def _merge_testing_every_pair_again(cands: list, volume: CTVolume) -> list:  # type: ignore[type-arg]
    """The definition of needlect.detect.candidates._merge_collinear: after every merge, sort by
    length and test every pair again in order, the first candidate (of at least 3 mm) with a
    continuation merging with the first one that continues it."""
    from needlect.detect.candidates import make_candidate

    excess = volume.hu
    gap_limit = 2.0 * max(volume.slice_spacing_mm, *volume.pixel_spacing_mm) + 1.0
    merged = True
    while merged and len(cands) > 1:
        merged = False
        cands.sort(key=lambda c: -c.length_mm)
        for i in range(len(cands)):
            a = cands[i]
            if a.length_mm < 3.0:
                continue
            for j in range(i + 1, len(cands)):
                b = cands[j]
                rel = b.points_mm - a.centre_mm
                t = rel @ a.axis
                off = np.linalg.norm(rel - np.outer(t, a.axis), axis=1)
                if float(np.median(off)) > 2.0 + volume.slice_spacing_mm:
                    continue
                ta = (a.points_mm - a.centre_mm) @ a.axis
                gap = max(float(t.min() - ta.max()), float(ta.min() - t.max()), 0.0)
                if gap > gap_limit:
                    continue
                vox = np.concatenate([a.voxels, b.voxels])
                cands[i] = make_candidate(volume, excess, vox, a.level)
                del cands[j]
                merged = True
                break
            if merged:
                break
    return cands


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_merging_collinear_pieces_is_what_testing_every_pair_again_gives(
    seed: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Dashed lines among a few hundred specks: the merges (which pieces, in which order, so
    the same candidates out) are those of testing every pair again after every merge, which
    took minutes on a thin-sliced tilted stack's noise."""
    from needlect.detect import candidates

    rng = np.random.default_rng(seed)
    vol = render_volume(geometry(1.0, -12.0, n=24, tilt=20.0 * (seed == 2)))
    excess = np.zeros(vol.shape, dtype=np.float32)
    for _ in range(3):  # dashed lines in random directions, pieces 3-8 voxels with 1-3 gaps
        p = rng.uniform([4, 30, 30], [20, 130, 130])
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        s = 0.0
        while s < 90.0:
            piece = rng.uniform(3, 8)
            for u in np.arange(s, s + piece, 0.5):
                k, r, c = np.rint(p + u * d * [0.2, 1.0, 1.0]).astype(int)
                if 0 <= k < vol.shape[0] and 0 <= r < vol.shape[1] and 0 <= c < vol.shape[2]:
                    excess[k, r, c] = 1000.0
            s += piece + rng.uniform(1, 3)
    for _ in range(300):  # specks of two voxels
        k, r, c = rng.integers([0, 0, 0], np.array(vol.shape) - [1, 0, 0])
        excess[k : k + 2, r, c] = 800.0
    vol = replace(vol, hu=excess)
    pieces: list[list] = []  # type: ignore[type-arg]
    monkeypatch.setattr(candidates, "_merge_collinear", lambda c, v, e: pieces.append(list(c)) or c)
    candidates.find_candidates(vol, 500.0, excess)
    monkeypatch.undo()
    (before,) = pieces
    assert len(before) > 300
    tests: list[int] = []
    continues = candidates._continues
    monkeypatch.setattr(
        candidates,
        "_continues",
        lambda *a: tests.append(1) or continues(*a),  # type: ignore[func-returns-value]
    )
    got = candidates._merge_collinear(list(before), vol, excess)
    want = _merge_testing_every_pair_again(list(before), vol)
    assert len(want) < len(before) - 10  # pieces were merged
    # the work: pairs tested exactly, a few per piece (every pair once would be ~n^2 / 2)
    assert len(tests) < 3 * len(before), (len(tests), len(before))
    assert [c.voxels.tolist() for c in got] == [c.voxels.tolist() for c in want]


def test_a_piece_that_continues_a_candidate_only_once_merged_is_merged_with_it(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A long piece A with nothing continuing it at first; B, further along and tilted, is too
    far from A's end, and C, between them on B's line, is too far from A's axis; once B and C
    are one, most of their points lie close to A's axis and C's end near A's: A takes them too
    (a candidate already tested must be tested again against the merged ones)."""
    from needlect.detect import candidates

    vol = render_volume(geometry(1.0, -12.0, n=6))
    excess = np.zeros(vol.shape, dtype=np.float32)
    excess[3, 80, 40:82] = 1000.0  # A: x = -30..11 mm along the row
    for x in [*range(13, 19), *range(20, 33)]:  # C: x = 13..18, B: x = 20..32, on y = (x-26)/2
        excess[3, 80 + round(0.5 * (x - 26)), 70 + x] = 1000.0
    (whole,) = candidates.find_candidates(vol, 500.0, excess)
    assert len(whole.voxels) == 42 + 6 + 13
    pieces: list = []  # type: ignore[type-arg]
    monkeypatch.setattr(candidates, "_merge_collinear", lambda c, v, e: pieces.append(list(c)) or c)
    candidates.find_candidates(vol, 500.0, excess)
    (before,) = pieces
    assert len(before) == 3
    want = _merge_testing_every_pair_again(list(before), vol)
    assert [c.voxels.tolist() for c in want] == [whole.voxels.tolist()]


def test_sections_along_the_axis_are_what_digitize_gives() -> None:
    """The axis fit's sections from the step are digitize's, at the edges and a rounding error
    either side of them too."""
    from needlect.detect.tube import section_of

    rng = np.random.default_rng(3)
    for _ in range(300):
        step = float(rng.choice([0.3, 1 / 3, 0.7, 0.8, 0.97, 1.0, 1.2]))
        t_min, length = rng.uniform(-300, 300), rng.uniform(0, 400)
        edges = np.arange(t_min, t_min + length + step, step)
        on = edges[rng.integers(0, len(edges), 100)]
        t = np.concatenate(
            [
                rng.uniform(t_min - 5, t_min + length + 5, 500),
                on,
                np.nextafter(on, -np.inf),
                np.nextafter(on, np.inf),
            ]
        )
        want = np.clip(np.digitize(t, edges) - 1, 0, len(edges) - 2)
        np.testing.assert_array_equal(section_of(t, edges, step), want)


@pytest.mark.parametrize("tilt", [0.0, 20.0])
def test_whole_voxel_indices_map_to_mm_exactly_as_fractional_ones(tilt: float) -> None:
    vol = render_volume(geometry(2.5, -12.0, tilt=tilt))
    rng = np.random.default_rng(5)
    idx = rng.integers([0, 0, 0], vol.shape, size=(500, 3))
    idx[:3, 0] = [0, vol.shape[0] - 1, vol.shape[0] - 2]  # the first and last slices too
    np.testing.assert_array_equal(
        vol.voxel_indices_to_patient(idx), vol.voxel_to_patient(idx.astype(np.float64))
    )


# ------------------------------------------------- the needle's signal per slice (gapped stacks)


def _gapped(z_start: float = -20.0) -> ScanGeometry:
    return geometry(5.0, z_start, spacing=6.25, n=8)  # planes at -20 + 6.25 k


@pytest.mark.parametrize(("z_needle", "pair"), [(-1.25 - 3.125, (2, 3)), (-7.5, (1, 3))])
def test_slice_signals_of_a_level_needle_are_symmetric_about_it(
    z_needle: float, pair: tuple[int, int]
) -> None:
    """Midway between two planes the two slices see the needle equally and most; on a plane
    its own slice sees it most and its two neighbours equally (unclipped: the signals are
    samples of a symmetric profile; the noise of one slice's signal is ~4 HU mm here).  Every
    slice within 1.5 thicknesses of the needle (which sees over 0.2 % of its peak) is there."""
    opts = RenderOptions(clip="none", noise_hu=10.0, seed=3)
    vol = render_volume(_gapped(), vertical_needle(5.0, z_needle), CLUTTER, opts)
    m = measure_needle(vol, ideal_direction=np.array([0.0, 1.0, 0.0]))
    planes = vol.slice_origins_mm[:, 2]
    got = {z: v for z, v, _ in m.slice_signals}
    assert not any(c for _, _, c in m.slice_signals)
    seeing = {float(z) for z in planes if abs(z - z_needle) <= 1.5 * 5.0}
    assert seeing <= set(got) <= set(planes.tolist())
    a, b = got[planes[pair[0]]], got[planes[pair[1]]]
    peak = max(got.values())
    assert abs(a - b) <= 0.01 * peak + 12.0
    assert a > 0.005 * peak
    ranked = sorted(got, key=got.__getitem__, reverse=True)
    if pair[1] == pair[0] + 1:  # midway: the pair sees it most
        assert set(ranked[:2]) == {planes[pair[0]], planes[pair[1]]}
    else:  # on the plane between the pair
        assert ranked[0] == z_needle


def test_slice_signals_mark_a_clipped_slice() -> None:
    # on a plane a 1.65 mm (16 G) needle peaks above 3071 HU in its slice: that signal is capped
    needle = Needle.from_gauge((5.0, -15.0, -7.5), (5.0, -75.0, -7.5), 16)
    vol = render_volume(_gapped(), needle, CLUTTER, RenderOptions(noise_hu=10.0, seed=4))
    m = measure_needle(vol, ideal_direction=np.array([0.0, 1.0, 0.0]))
    assert any("saturated" in w for w in m.warnings)
    clipped = {z: c for z, _, c in m.slice_signals}
    assert clipped[-7.5] and not clipped[-13.75] and not clipped[-1.25]
    unclipped = render_volume(_gapped(), needle, CLUTTER, RenderOptions(noise_hu=10.0, clip="none"))
    m = measure_needle(unclipped, ideal_direction=np.array([0.0, 1.0, 0.0]))
    assert not any(c for _, _, c in m.slice_signals)


def test_slice_signals_only_where_the_sweep_models_the_profile() -> None:
    down = np.array([0.0, 1.0, 0.0])
    # contiguous 2.5 mm slices: the centroid's harmonics serve
    opts = RenderOptions(clip="none", noise_hu=10.0, seed=5)
    vol = render_volume(geometry(2.5, -12.0), vertical_needle(5.0, 0.4), CLUTTER, opts)
    assert measure_needle(vol, ideal_direction=down).slice_signals == ()
    # the same gapped stack as above, where a level needle has them, but gantry-tilted
    level = render_volume(_gapped(), vertical_needle(5.0, -4.0), CLUTTER, opts)
    assert measure_needle(level, ideal_direction=down).slice_signals != ()
    tilted = replace(_gapped(), gantry_tilt_deg=15.0)
    vol = render_volume(tilted, vertical_needle(5.0, -4.0), CLUTTER, opts)
    assert measure_needle(vol, ideal_direction=down).slice_signals == ()
    # a needle rising through a spacing: its slice signals mix depths
    rising = Needle.from_gauge((5.0, -15.0, -8.0), (5.0, -75.0, 0.0), 18)
    vol = render_volume(_gapped(), rising, CLUTTER, opts)
    assert measure_needle(vol, ideal_direction=rising.direction).slice_signals == ()


def test_gapped_triangular_sweep_through_the_slice_profile_fit() -> None:
    """A gapped 5 mm sweep with a triangular slice profile (the model assumes a Gaussian): the
    line through the slice-profile fit is within the 5 mm target, and closer than the
    centroids' harmonics (0.065° on the benchmark's sweep of this kind)."""
    from needlect.calibrate import fit_sweep

    plan = offset_sweep_plan(
        4.0,
        rows=256,
        cols=256,
        pixel_mm=1.0,
        thickness_mm=5.0,
        spacing_mm=6.25,
        n_slices=8,
        seed=7,
    )
    y, z, grids, signals = [], [], [], []
    for k, scan in enumerate(plan.scans):
        opts = RenderOptions(ssp="triangle", noise_hu=10.0, seed=k)
        vol = render_volume(scan.geometry, scan.needles[0], plan.clutter, opts)
        m = measure_needle(vol, ideal_direction=np.array([0.0, 1.0, 0.0]))
        y.append(float(scan.manifest["y_w_mm"]))  # type: ignore[arg-type]
        z.append(m.z_ct_mm)
        grids.append(m.slice_grid_z_mm)
        signals.append(m.slice_signals)
    profile = fit_sweep(y, z, slice_grids=grids, slice_signals=signals)
    harmonics = fit_sweep(y, z, slice_grids=grids)
    assert profile.slice_profile_fwhm_mm is not None
    assert abs(profile.theta_r_deg - 4.0) < 0.03
    lo, hi = profile.theta_r_ci95_deg
    assert lo <= 4.0 <= hi
    assert abs(profile.theta_r_deg - 4.0) < abs(harmonics.theta_r_deg - 4.0)


def test_straight_edge_is_fitted_or_refused() -> None:
    """A blurred straight step of 900 HU at 40 degrees, with 20 HU of noise, is found where it
    is; a patch of noise, and a round bright spot (not a straight edge), are refused."""
    from needlect.detect.ends import _straight_edge

    rng = np.random.default_rng(3)
    t, v = (a.ravel() for a in np.meshgrid(np.arange(-6.0, 6.5), np.arange(-6.0, 6.5)))
    phi, c = math.radians(40.0), 1.3
    dist = t * math.cos(phi) + v * math.sin(phi) - c
    hu = -1000.0 + 900.0 / (1.0 + np.exp(-dist / 0.4)) + rng.normal(0.0, 20.0, t.size)
    edge = _straight_edge(t, v, hu, 1.0)
    assert edge is not None
    a, b, phi_fit, c_fit, _ = edge
    assert abs(a + 1000.0) < 15 and abs(b - 900.0) < 20
    assert abs(math.degrees(phi_fit) - 40.0) < 1.0 and abs(c_fit - c) < 0.1
    assert _straight_edge(t, v, rng.normal(-100.0, 20.0, t.size), 1.0) is None
    spot = -100.0 + 900.0 * np.exp(-(t**2 + v**2) / 4.0) + rng.normal(0.0, 20.0, t.size)
    assert _straight_edge(t, v, spot, 1.0) is None


def test_a_tip_on_an_oblique_skin_edge_keeps_its_length() -> None:
    """Scan 1 of the unclipped 5 mm sweep of benchmarks/accuracy.py: its tip ends where the skin
    crosses the needle at 45 degrees, air on one side of the needle and fat on the other.  The
    top-hat's opening reached under the needle from the fat and took fat for the background of
    pixels over air, and the tip came out 0.53 mm short; with the skin edge's own line continued
    under the needle it is within 0.25 mm."""
    vol, needle = _accuracy_sweep_scan(0.05, 5.0, "gaussian", 20.0, 68, 1, clip="none")
    m = measure_needle(vol, ideal_direction=DOWN)
    assert abs(float((m.tip_mm - needle.tip) @ needle.direction)) < 0.25
    plain = measure_needle(vol, ideal_direction=DOWN, settings=DetectorSettings(edge_ends=False))
    assert float((plain.tip_mm - needle.tip) @ needle.direction) < -0.4


def test_a_streaked_needle_just_off_the_pixel_columns_is_measured_whole() -> None:
    """The 1 mm sweep's needle with metal streaks, turned 0.25° off the pixel columns in the
    image plane.  With the phantom's streaks projected at 128 views (1.4° apart) a streak ran
    as a bright ridge along the needle's line to the edge of the field of view and the needle
    came out 248 mm long; at a scanner's number of views (RenderOptions.streak_views) it is
    measured whole: its length within 1 mm, its tip within 0.5 mm, its direction within 0.1°."""
    plan = _accuracy_sweep_plan(-3.0, 1.0, 66)
    needle = plan.scans[2].needles[0]
    a = math.radians(0.25)
    d = np.array([math.sin(a), math.cos(a), 0.0])
    turned = replace(needle, root_mm=tuple(needle.tip - needle.length_mm * d))
    opts = RenderOptions(ssp="gaussian", noise_hu=20.0, clip="12bit", streaks=True, seed=6602)
    vol = render_volume(plan.scans[2].geometry, turned, plan.clutter, opts)
    m = measure_needle(vol, ideal_direction=d)
    assert abs(m.length_mm - turned.length_mm) < 1.0
    assert float(np.linalg.norm(m.tip_mm - turned.tip)) < 0.5
    assert angle_error_deg(m.direction, turned.direction) < 0.1
