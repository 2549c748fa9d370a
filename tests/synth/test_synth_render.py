"""The phantom renderer against independent truths: numerical integration, hand-computed
sampling theory, conservation of partial volume and the generator's needle pose."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.special import j1

from needlect.synth.phantom import Clutter, Needle, Rect2D, Sphere, body_clutter, gauge_diameter_mm
from needlect.synth.render import (
    HU_MAX_12BIT,
    RenderOptions,
    needle_occupancy,
    render_volume,
    sphere_occupancy,
    volume_from_geometry,
)
from needlect.synth.scan_geometry import ScanGeometry
from needlect.synth.ssp import FWHM_PER_SIGMA, SSP_SHAPES, ssp_cdf, ssp_half_support_mm, ssp_pdf

# --------------------------------------------------------------------------- SSP


@pytest.mark.parametrize("shape", SSP_SHAPES)
@pytest.mark.parametrize("thickness", [1.0, 2.5, 5.0])
def test_ssp_cdf_matches_numerical_integral_of_pdf(shape: str, thickness: float) -> None:
    support = ssp_half_support_mm(shape, thickness)  # type: ignore[arg-type]
    for t in np.linspace(-1.2 * support, 1.2 * support, 23):
        lo = -1.5 * support
        num, _ = quad(
            lambda u: float(ssp_pdf(u, shape, thickness)),  # type: ignore[arg-type]
            lo,
            t,
            points=[p for p in (-thickness, -thickness / 2, 0.0, thickness / 2) if lo < p < t],
            limit=200,
        )
        assert float(ssp_cdf(t, shape, thickness)) == pytest.approx(num, abs=1e-9)  # type: ignore[arg-type]


@pytest.mark.parametrize("shape", SSP_SHAPES)
def test_ssp_has_unit_area_and_fwhm_equal_to_thickness(shape: str) -> None:
    thickness = 3.0
    peak = float(ssp_pdf(0.0, shape, thickness))  # type: ignore[arg-type]
    # just inside / outside the half width the profile is above / below half its peak
    inside = float(ssp_pdf(thickness / 2 - 1e-6, shape, thickness))  # type: ignore[arg-type]
    outside = float(ssp_pdf(thickness / 2 + 1e-6, shape, thickness))  # type: ignore[arg-type]
    assert inside >= 0.5 * peak - 1e-6
    assert outside <= 0.5 * peak + 1e-6
    assert float(ssp_cdf(np.inf, shape, thickness)) == 1.0  # type: ignore[arg-type]
    assert float(ssp_cdf(-np.inf, shape, thickness)) == 0.0  # type: ignore[arg-type]


# --------------------------------------------------------------------------- occupancy


def _brute_force_occupancy(
    geometry: ScanGeometry, needle: Needle, shape: str, s: int, k: int, rows: range, cols: range
) -> np.ndarray:
    """Point-in-cylinder test on a fine grid along the normal, weighted by the SSP density."""
    thickness = geometry.slice_thickness_mm
    support = ssp_half_support_mm(shape, thickness) + needle.radius_mm  # type: ignore[arg-type]
    n_t = 4000
    dt = 2 * support / n_t
    t = -support + (np.arange(n_t) + 0.5) * dt
    pdf = ssp_pdf(t, shape, thickness)  # type: ignore[arg-type]
    sub = (np.arange(s) + 0.5) / s - 0.5
    o = geometry.slice_origins_mm[k]
    sr, sc = geometry.pixel_mm
    e, root, length = needle.direction, needle.root, needle.length_mm
    side = needle.point_side
    out = np.zeros((len(rows), len(cols)))
    for a, r in enumerate(rows):
        for b, c in enumerate(cols):
            acc = 0.0
            for du in sub:
                for dv in sub:
                    q = o + (r + du) * sr * geometry.row_axis + (c + dv) * sc * geometry.col_axis
                    p = q[None, :] + t[:, None] * geometry.normal[None, :]
                    w = p - root
                    along = w @ e
                    perp = np.linalg.norm(w - along[:, None] * e[None, :], axis=1)
                    inside = (along >= 0) & (along <= length) & (perp <= needle.radius_mm)
                    if needle.bevel_deg < 90.0:
                        # the face: at lateral place u towards the point (-r..r) the needle
                        # reaches (r - u) / tan(bevel) less far than at its point
                        u = w @ side
                        back = (needle.radius_mm - u) / np.tan(np.radians(needle.bevel_deg))
                        inside &= along <= length - back
                    acc += float(np.sum(pdf[inside]) * dt)
            out[a, b] = acc / (s * s)
    return out


@pytest.mark.parametrize(
    ("shape", "tilt", "direction", "bevel"),
    [
        ("gaussian", 0.0, (0.0, 1.0, 0.0), 90.0),
        ("rect", 0.0, (0.3, 0.2, 0.93), 90.0),
        ("triangle", 15.0, (0.6, 0.7, 0.4), 90.0),
        ("gaussian", -20.0, (0.0, 0.05, 1.0), 90.0),
        ("gaussian", 0.0, (0.0, 1.0, 0.0), 25.0),  # a bevelled tip
        ("triangle", 15.0, (0.6, 0.7, 0.4), 15.0),
    ],
)
def test_analytic_chords_match_brute_force_integration(
    shape: str, tilt: float, direction: tuple[float, float, float], bevel: float
) -> None:
    g = ScanGeometry(
        rows=24,
        cols=24,
        pixel_mm=0.8,
        slice_thickness_mm=2.5,
        n_slices=3,
        z_start_mm=-2.5,
        gantry_tilt_deg=tilt,
    )
    needle = Needle.from_tip_direction((0.31, 0.17, 0.4), direction, 6.0, diameter_mm=1.27)
    needle = replace(needle, bevel_deg=bevel)
    s = 3
    occ = needle_occupancy(g, needle, shape, supersample=s).dense()  # type: ignore[arg-type]
    k = 1
    # the patch around the tip for a bevelled needle (where the face is), else the middle
    at = needle.tip - 1.0 * needle.direction if bevel < 90.0 else needle.midpoint_mm
    centre = g.slice_origins_mm[k] - at
    r_c = round(float(-centre @ g.row_axis) / 0.8)
    c_c = round(float(-centre @ g.col_axis) / 0.8)
    rows, cols = range(r_c - 2, r_c + 3), range(c_c - 2, c_c + 3)
    brute = _brute_force_occupancy(g, needle, shape, s, k, rows, cols)
    mine = occ[k][np.ix_(list(rows), list(cols))]
    assert brute.max() > 0.05  # the patch really contains needle
    np.testing.assert_allclose(mine, brute, atol=2e-3)


@pytest.mark.parametrize(
    ("shape", "thickness", "spacing", "tilt"),
    [
        ("rect", 2.5, 2.5, 0.0),
        ("rect", 5.0, 2.5, 0.0),
        ("triangle", 5.0, 5.0, 0.0),
        ("triangle", 2.5, 1.25, 10.0),
        ("gaussian", 5.0, 2.5, 0.0),
        ("gaussian", 2.0, 1.0, -20.0),
    ],
)
def test_partial_volume_is_conserved(
    shape: str, thickness: float, spacing: float, tilt: float
) -> None:
    """Sum of occupancy x voxel volume = needle volume whenever the SSPs tile the normal evenly
    (rect/triangle with thickness a multiple of the spacing; Gaussian with spacing <= FWHM/2).
    """
    rng = np.random.default_rng(7)
    for _ in range(3):
        d = rng.normal(size=3)
        needle = Needle.from_tip_direction(rng.uniform(-2, 2, 3), d, 12.0, diameter_mm=1.27)
        needle = replace(needle, bevel_deg=float(rng.choice([90.0, 20.0])))
        normal_spacing = spacing
        g = ScanGeometry(
            rows=48,
            cols=48,
            pixel_mm=0.8,
            slice_thickness_mm=thickness,
            slice_spacing_mm=normal_spacing / np.cos(np.radians(tilt)),
            n_slices=int(50 / spacing),
            z_start_mm=-25.0,
            gantry_tilt_deg=tilt,
        )
        occ = needle_occupancy(g, needle, shape, supersample=16).dense()  # type: ignore[arg-type]
        voxel_mm3 = 0.8 * 0.8 * g.normal_spacing_mm
        assert occ.sum() * voxel_mm3 == pytest.approx(needle.volume_mm3, rel=5e-3)


def test_hu_excess_integral_equals_metal_times_volume_inside_fov() -> None:
    """Integral of (HU - background) = (metal - background) x needle volume inside the FOV, for a
    needle in tissue that leaves the image at the top edge (the part outside is not counted)."""
    tissue = Clutter((Rect2D((-1e3, 1e3), (-1e3, 1e3), 40.0),))
    g = ScanGeometry(
        rows=40,
        cols=32,
        pixel_mm=0.8,
        slice_thickness_mm=2.0,
        slice_spacing_mm=1.0,
        n_slices=16,
        z_start_mm=-8.0,
    )
    top_edge_y = -(g.rows / 2) * 0.8  # outer edge of the first row
    needle = Needle((0.13, 5.0, 0.37), (0.13, top_edge_y - 10.0, 0.37))
    opts = RenderOptions(clip="none", supersample=16)
    v = render_volume(g, needle, tissue, opts)
    excess = (v.hu.astype(np.float64) - 40.0).sum() * 0.8 * 0.8 * 1.0
    inside_length = 5.0 - top_edge_y
    expected = (needle.hu - 40.0) * np.pi * needle.radius_mm**2 * inside_length
    # the kernel blur ("nearest" edges) pushes a little of the cut end back in
    assert excess == pytest.approx(expected, rel=0.01)


def test_sphere_occupancy_conserves_volume() -> None:
    g = ScanGeometry(
        rows=16,
        cols=16,
        pixel_mm=0.5,
        slice_thickness_mm=1.0,
        slice_spacing_mm=0.5,
        n_slices=16,
        z_start_mm=-4.0,
    )
    sp = Sphere((0.1, -0.2, 0.3), 1.0)
    occ = sphere_occupancy(g, sp, "gaussian", supersample=16).dense()
    assert occ.sum() * 0.5 * 0.5 * 0.5 == pytest.approx(4 / 3 * np.pi, rel=5e-3)


# --------------------------------------------------------------------------- centroid vs truth


def _pixel_bias_bound_mm(pixel_mm: float, diameter_mm: float) -> float:
    """First-harmonic bias of a pixel-integrated centroid of a disk (sampling theory)."""
    x = np.pi * diameter_mm / pixel_mm
    return pixel_mm / np.pi * abs(2 * j1(x) / x)


def _gauss_bias_bound_mm(fwhm_mm: float, spacing_mm: float) -> float:
    """First-harmonic bias of the centroid of Gaussian-SSP samples (Poisson summation)."""
    sigma = fwhm_mm / FWHM_PER_SIGMA
    return 4 * np.pi * sigma**2 / spacing_mm * np.exp(-2 * np.pi**2 * sigma**2 / spacing_mm**2)


def _centroid(needle: Needle, g: ScanGeometry, opts: RenderOptions) -> np.ndarray:
    v = render_volume(g, needle, body_clutter((0, 40), 60, 45), opts)
    b = render_volume(g, (), body_clutter((0, 40), 60, 45), opts)
    # background subtracted, divided by the local contrast (needle in air vs tissue)
    w = (v.hu.astype(np.float64) - b.hu) / (needle.hu - b.hu.astype(np.float64))
    idx = np.argwhere(w != 0)
    p = v.voxel_to_patient(idx.astype(np.float64))
    ww = w[tuple(idx.T)]
    return np.asarray((p * ww[:, None]).sum(axis=0) / ww.sum())


@pytest.mark.parametrize(
    ("ssp", "thickness", "spacing", "tilt", "z_tol"),
    [
        ("gaussian", 5.0, 2.5, 0.0, 1e-3),  # overlapping: sampling bias ~1e-5 mm
        ("triangle", 5.0, 5.0, 0.0, 1e-3),  # hat functions reproduce linear z exactly
        ("gaussian", 2.5, 2.5, 0.0, _gauss_bias_bound_mm(2.5, 2.5)),
        ("gaussian", 2.5, 2.5, 20.0, 0.02),  # tilted: the needle crosses many slices
        ("rect", 1.0, 1.0, -15.0, 0.03),
    ],
)
def test_needle_centroid_lies_where_truth_says(
    ssp: str, thickness: float, spacing: float, tilt: float, z_tol: float
) -> None:
    rng = np.random.default_rng(3)
    opts = RenderOptions(ssp=ssp, clip="none")  # type: ignore[arg-type]
    xy_tol = _pixel_bias_bound_mm(0.8, 1.27) + 0.01
    for _ in range(3):
        x, z = rng.uniform(-5, 5), rng.uniform(-3, 3)
        needle = Needle((x, 10.0, z), (x, -25.0, z))  # vertical, root above (sweep pose)
        g = ScanGeometry(
            rows=72,
            cols=64,
            pixel_mm=0.8,
            slice_thickness_mm=thickness,
            slice_spacing_mm=spacing,
            n_slices=int(36 / spacing) + 1,
            z_start_mm=-18.0,
            gantry_tilt_deg=tilt,
        )
        c = _centroid(needle, g, opts)
        assert abs(c[0] - needle.midpoint_mm[0]) < xy_tol
        assert abs(c[1] - needle.midpoint_mm[1]) < 0.05
        assert abs(c[2] - needle.midpoint_mm[2]) < z_tol


def test_centroid_of_coarse_gaussian_stack_is_biased_as_theory_predicts() -> None:
    """With spacing = FWHM the centroid is visibly biased (so the bound above is not vacuous)."""
    g = ScanGeometry(
        rows=40, cols=32, pixel_mm=0.8, slice_thickness_mm=5.0, n_slices=9, z_start_mm=-20.0
    )
    needle = Needle((0.0, 8.0, 1.25), (0.0, -8.0, 1.25))  # a quarter spacing off a slice
    c = _centroid(needle, g, RenderOptions(clip="none"))
    bias = abs(c[2] - 1.25)
    assert 0.3 * _gauss_bias_bound_mm(5.0, 5.0) < bias < _gauss_bias_bound_mm(5.0, 5.0)


# --------------------------------------------------------------------------- HU and options


def test_metal_hu_calibration() -> None:
    """An 18 G needle in tissue midway between two 5 mm slices peaks near 2000 HU; a 1 mm slice
    through its axis saturates and is clipped at 3071."""
    tissue = Clutter((Rect2D((-1e3, 1e3), (-1e3, 1e3), 40.0),))
    # 48 columns of 0.8 mm: x = 0.4 is a column centre, x = 0 a column boundary
    needle = Needle.from_gauge((0.4, 15.0, 2.5), (0.4, -15.0, 2.5), gauge=18)
    assert needle.diameter_mm == gauge_diameter_mm(18) == 1.27
    g5 = ScanGeometry(rows=48, cols=48, slice_thickness_mm=5.0, n_slices=2, z_start_mm=0.0)
    peaks = render_volume(g5, needle, tissue).hu.max(axis=(1, 2))
    assert np.all((peaks > 1800) & (peaks < 2200)), peaks
    straddling = Needle.from_gauge((0.0, 15.0, 2.5), (0.0, -15.0, 2.5), gauge=18)
    peaks = render_volume(g5, straddling, tissue).hu.max(axis=(1, 2))
    assert np.all((peaks > 1300) & (peaks < 1600)), peaks
    g1 = ScanGeometry(rows=48, cols=48, slice_thickness_mm=1.0, n_slices=3, z_start_mm=1.5)
    v1 = render_volume(g1, needle, tissue)
    assert v1.hu.max() == HU_MAX_12BIT
    v1x = render_volume(g1, needle, tissue, RenderOptions(clip="extended"))
    assert v1x.hu.max() > 10000


def test_rendering_is_deterministic_for_a_seed_and_noise_has_sigma() -> None:
    g = ScanGeometry(rows=64, cols=64, n_slices=4)
    needle = Needle((0, 10, 2.0), (0, -20, 2.0))
    clutter = body_clutter((0, 5), 24, 20, fat_mm=5.0)
    a = render_volume(g, needle, clutter, RenderOptions(noise_hu=20, seed=5, streaks=True))
    b = render_volume(g, needle, clutter, RenderOptions(noise_hu=20, seed=5, streaks=True))
    c = render_volume(g, needle, clutter, RenderOptions(noise_hu=20, seed=6, streaks=True))
    np.testing.assert_array_equal(a.hu, b.hu)
    assert not np.array_equal(a.hu, c.hu)
    clean = render_volume(g, needle, clutter, RenderOptions(seed=5, streaks=True))
    d = (a.hu - clean.hu)[clean.hu > -1000]  # away from the clipped air
    assert np.std(d) == pytest.approx(20.0, rel=0.05)


def test_streaks_darken_along_the_needle_axis_beyond_the_tip() -> None:
    g = ScanGeometry(rows=128, cols=128, n_slices=1, z_start_mm=0.0)
    tissue = Clutter((Rect2D((-1e3, 1e3), (-1e3, 1e3), 40.0),))
    needle = Needle((0.0, 0.0, 0.0), (0.0, -40.0, 0.0))
    plain = render_volume(g, needle, tissue)
    streaky = render_volume(g, needle, tissue, RenderOptions(streaks=True))
    v = volume_from_geometry(g, np.zeros((1, 128, 128)))
    r, c = np.rint(v.patient_to_voxel([[0.0, 20.0, 0.0]])[0, 1:]).astype(int)
    assert plain.hu[0, r, c] == pytest.approx(40.0, abs=1.0)
    assert streaky.hu[0, r, c] < plain.hu[0, r, c] - 50  # dark band along the axis
    assert float(np.abs(streaky.hu - plain.hu).max()) > 100


def test_streak_views_are_at_least_two() -> None:
    with pytest.raises(ValueError, match="streak_views"):
        RenderOptions(streak_views=1)


def test_geometry_places_slices_where_asked() -> None:
    g = ScanGeometry(
        rows=10,
        cols=12,
        pixel_mm=(0.7, 0.9),
        slice_thickness_mm=3.0,
        slice_spacing_mm=2.0,
        n_slices=5,
        z_start_mm=-7.0,
        gantry_tilt_deg=12.0,
        center_xy_mm=(5.0, -3.0),
    )
    v = volume_from_geometry(g, np.zeros((5, 10, 12)))
    assert v.gantry_tilt_deg == pytest.approx(12.0)
    np.testing.assert_allclose(np.diff(v.slice_origins_mm[:, 2]), 2.0)
    centre = v.voxel_to_patient([[2.0, 4.5, 5.5]])[0]
    np.testing.assert_allclose(centre, [5.0, -3.0, -7.0 + 4.0], atol=1e-9)
    assert v.pixel_spacing_mm == (0.7, 0.9)
    with pytest.raises(ValueError, match="slice_thickness_mm"):
        ScanGeometry(slice_thickness_mm=0.0)
    with pytest.raises(ValueError, match="gauge"):
        gauge_diameter_mm(99)
