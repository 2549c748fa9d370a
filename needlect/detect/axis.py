"""Step 3 of :mod:`needlect.detect`: the sub-voxel axis fitted in the measuring box (sections,
planar backgrounds, weighted centroids, the robust line in the image plane and the line across
the slices), iterated with the ends (:mod:`needlect.detect.ends`) and the slices' sampling
(:mod:`needlect.detect.sampling`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from needlect.detect.box import MeasuringBox
from needlect.detect.common import (
    IN_PLANE_HALF_WIDTH_MM,
    FloatArray,
    median,
    perp_basis,
    robust_line,
    weighted_lstsq,
)
from needlect.detect.ends import (
    edge_corrected_end_weights,
    end_profile,
    half_max_ends,
    off_axis_nodes,
    seen_along,
)
from needlect.detect.sampling import (
    SSP_MODEL_MAX_ELEVATION_DEG,
    SSP_MODEL_SHAPE,
    TILT_MAX_RISE,
    PlaneGrid,
    effective_fwhm,
    near_axis_window,
    phase_corrected_line,
    profile_line,
)
from needlect.detect.settings import DEFAULT_SETTINGS, DetectorSettings
from needlect.volume import CTVolume

#: a section's depth across the slices is taken from its unclipped columns (see refine_axis)
#: when they hold at least this fraction of its signal
FLANK_MIN_SIGNAL = 0.1
#: ... and from weaker ones (at least this fraction: a needle centred between two pixel columns
#: that both clip keeps ~2 % of its signal outside them) only where the whole columns' depth is
#: more than FLANK_WEAK_SIGMAS of the weak flanks' own standard error off theirs: the clipped
#: columns' centroid is biased (up to 0.12 mm on 1 mm slices), the weak flanks' is noisy
FLANK_WEAK_SIGNAL = 0.015
FLANK_WEAK_SIGMAS = 3.0
#: the tube's half-width across the slices, in slice thicknesses (or spacings, if larger)
SSP_HALF_WIDTHS = 1.5
#: a section with more than this times the needle's median signal is left out of the line fits
OUTLIER_SECTION = 2.5
#: the ends are looked for, and the sections of the line fits taken, within this of the
#: thresholded needle's extent along the axis
END_SEARCH_MM = 3.0
#: the Huber constant of a needle's depth along the slices (:func:`_robust_offset_at`), in
#: robust standard deviations of its sections' depths
ROBUST_DEPTH_K = 1.5
#: ... and of the depth line of a needle that crosses the slices (wide: the sections' periodic
#: slice-phase bias, a sine, has a robust spread of 0.7 of its amplitude)
ROBUST_CROSSING_K = 2.5
#: the biweight constant of a needle's depth along the slices (:func:`_robust_offset_se`): 95 %
#: efficiency for normal scatter
ROBUST_DEPTH_C = 4.685


@dataclass(frozen=True)
class AxisFit:
    """The needle's sub-voxel axis as :func:`refine_axis` returns it, in LPS patient
    coordinates (mm): the line ``point + t direction`` (``direction`` a unit vector from the
    root towards the tip), its ends at ``t_lo`` and ``t_hi`` (mm along it), the uncertainty of
    ``point`` and of ``direction``, and the per-voxel weights of the measuring box the fit used;
    the flags say which fits gave the across-slice line."""

    point: FloatArray  # (3,) a point of the axis (mm, LPS)
    direction: FloatArray  # (3,) unit vector along the axis
    t_lo: float  # the ends' positions along the axis from ``point`` (mm)
    t_hi: float
    point_cov: FloatArray  # covariance of the axis point at t=0 (3x3)
    direction_se_rad: float
    weights: FloatArray  # per box voxel, HU - background (0 outside the tube)
    #: the across-slice line was fitted with the slice-phase bias (:func:`phase_corrected_line`)
    phase_fitted: bool = False
    #: the cap on the weights of a clipped scan (see the loop), None when none was applied
    weight_cap: float | None = None
    #: the across-slice line came from the slice-profile model (:func:`profile_line`)
    profile_modelled: bool = False
    #: the in-plane bow of the section centroids and its standard error (:func:`_in_plane_bow`)
    bow_mm: float | None = None
    bow_se_mm: float | None = None


def _planar_background(
    hu: FloatArray,
    bins: NDArray[np.intp],
    n_bins: int,
    shell: NDArray[np.bool_],
    u: FloatArray,
    v: FloatArray,
    at: NDArray[np.intp] | None = None,
) -> FloatArray:
    """Per-voxel background: in every section a plane ``c0 + c1 u + c2 v`` fitted to the shell
    (of the voxels ``at`` only, when given).

    A plane rather than a median, so that a tissue/air boundary crossing the needle obliquely
    does not push the section's centroid sideways.  Sections with too few shell voxels take
    their neighbours' coefficients.
    """
    # the 3x3 normal equations of every section at once, from per-section sums
    sb = bins[shell]
    sh, su, sv = hu[shell], u[shell], v[shell]
    terms = (np.ones_like(su), su, sv)
    ata = np.empty((n_bins, 3, 3))
    atb = np.empty((n_bins, 3))
    for r in range(3):
        atb[:, r] = np.bincount(sb, weights=terms[r] * sh, minlength=n_bins)
        for col in range(r, 3):
            ata[:, r, col] = ata[:, col, r] = np.bincount(
                sb, weights=terms[r] * terms[col], minlength=n_bins
            )
    coef = np.full((n_bins, 3), np.nan)
    # a section needs enough shell voxels and a well-conditioned plane (its shell voxels not on
    # one line); what fails takes its neighbours' coefficients
    ok = ata[:, 0, 0] >= 8
    if ok.any():
        cond = np.linalg.cond(ata[ok])
        sub = np.flatnonzero(ok)[cond < 1e10]
        if sub.size:
            coef[sub] = np.linalg.solve(ata[sub], atb[sub][:, :, None])[:, :, 0]
    good = np.isfinite(coef[:, 0])
    if at is not None:
        hu, bins, u, v = hu[at], bins[at], u[at], v[at]
    if not good.any():
        return np.zeros_like(hu)
    if not good.all():
        idx = np.arange(n_bins)
        for k in range(3):
            coef[:, k] = np.interp(idx, idx[good], coef[good, k])
    c0, c1, c2 = (np.ascontiguousarray(coef[:, k]) for k in range(3))
    return np.asarray(c0[bins] + c1[bins] * u + c2[bins] * v, dtype=np.float64)


def saturation_level(hu: NDArray[np.floating], min_voxels: int = 5) -> float | None:
    """The HU at which the scanner clipped ``hu`` (the needle's surroundings), if it did.

    A reconstructed float image almost never attains its maximum in several voxels; a clipped one
    (12-bit 3071, or any other ceiling) does.  Only the region around the needle is looked at:
    clipping elsewhere (another metal object) does not change the needle's profile.
    """
    top = float(hu.max())
    n_top = int(np.count_nonzero(hu >= top - 0.5))
    return top if n_top >= min_voxels else None


def _section_of(t: FloatArray, edges: FloatArray, step: float) -> NDArray[np.intp]:
    """``np.clip(np.digitize(t, edges) - 1, 0, len(edges) - 2)`` for the edges
    ``np.arange(edges[0], ..., step)``, without digitize's search: the section from the step,
    then moved by one where rounding put a value on the wrong side of an edge, so that the
    edges decide exactly as the search would (tested)."""
    n = len(edges) - 1
    k = np.floor((t - edges[0]) / step).astype(np.intp)
    np.clip(k, 0, n - 1, out=k)
    k -= t < edges[k]  # below its section's lower edge
    np.clip(k, 0, n - 1, out=k)
    k += (t >= edges[np.minimum(k + 1, n)]) & (k < n - 1)  # at or above the next edge
    return k


def _unclipped_columns(
    columns: NDArray[np.int64], saturated: NDArray[np.bool_]
) -> NDArray[np.bool_] | None:
    """Which voxels lie in a column (``columns``: a key per voxel for its row and column of the
    slice grid, across the slices) that holds none of the ``saturated`` ones; None when none is
    saturated."""
    if not saturated.any():
        return None
    clipped = np.zeros(int(columns.max()) + 1, dtype=bool)
    clipped[columns[saturated]] = True
    return np.asarray(~clipped[columns])


def _needle_span(
    cand_points_mm: FloatArray, point: FloatArray, axis: FloatArray
) -> tuple[float, float]:
    """The thresholded needle's extent along the axis (from ``point``), widened by
    ``END_SEARCH_MM`` at each end: where its ends are looked for and its sections taken."""
    t = (cand_points_mm - point) @ axis
    return float(t.min()) - END_SEARCH_MM, float(t.max()) + END_SEARCH_MM


def _robust_offset_at(
    slope: float, t: FloatArray, u: FloatArray, w: FloatArray, k: float = ROBUST_DEPTH_K
) -> float:
    """:func:`_offset_at`, robustly (:func:`_robust_offset_se`)."""
    return _robust_offset_se(slope, t, u, w, k)[0]


def _robust_offset_se(
    slope: float, t: FloatArray, u: FloatArray, w: FloatArray, k: float = ROBUST_DEPTH_K
) -> tuple[float, float]:
    """The offset of the line ``u = offset + slope t`` through the sections' depths ``u``
    (weights ``w``), robustly, and its standard error.

    For a needle along the slices (``k`` is ``ROBUST_DEPTH_K``): there every section samples
    the slice profile at the same phase, so the sections' depths agree but where the background
    across the slices under one of them differs from the shell's (a skull's surface running
    along the slices beside the needle, whose edges add several times the needle's own flank
    signal to a section and pull its depth a millimetre off).  Huber weights give a robust
    start, and Tukey's biweight (``ROBUST_DEPTH_C`` robust standard deviations) then leaves
    those sections out: with Huber's bounded influence alone, a dozen of them moved a depth by
    0.07 mm.  For a needle that crosses the slices (any other ``k``), Huber weights only: there
    the sections' depths carry the slice-phase bias, a sine along the needle, which a
    redescending weight would cut.  The standard error is the sections' residual scatter
    under their final weights."""
    off = _offset_at(slope, t, u, w)
    wh = w
    redescend = k == ROBUST_DEPTH_K
    for step in range(10 if redescend else 5):
        r = (u - slope * t - off) * np.sqrt(w / w.mean())
        scale = 1.4826 * median(np.abs(r - median(r)))
        if scale <= 0:
            break
        if redescend and step >= 5:
            a = r / (ROBUST_DEPTH_C * scale)
            bw = np.where(np.abs(a) < 1.0, (1.0 - a * a) ** 2, 0.0)
        else:
            a = np.abs(r) / (k * scale)
            bw = np.where(a <= 1.0, 1.0, 1.0 / np.maximum(a, 1e-12))
        if not np.any(bw > 0):
            break
        wh = w * bw
        off = _offset_at(slope, t, u, wh)
    res = u - slope * t - off
    se = float(np.sqrt(np.sum(wh * wh * res * res)) / np.sum(wh))
    return off, se


def _offset_at(slope: float, t: FloatArray, u: FloatArray, w: FloatArray) -> float:
    """The weighted least-squares offset of the line ``u = offset + slope t`` for a given slope."""
    return float(np.sum(w * (u - slope * t)) / np.sum(w))


def _section_slope(
    bins: NDArray[np.intp],
    n_bins: int,
    ok: NDArray[np.bool_],
    design: FloatArray,
    w: FloatArray,
    u: FloatArray,
    section_signal: FloatArray,
) -> float | None:
    """The slope of the weighted line through the sections' centroids of ``u`` under weights
    ``w`` (the sections ``ok``; ``design`` their ``[1, t]`` rows), from the sections that keep at
    least a quarter of ``section_signal``; None when fewer than two do."""
    sw = np.asarray(np.bincount(bins, weights=w, minlength=n_bins)[ok], dtype=np.float64)
    swu = np.bincount(bins, weights=w * u, minlength=n_bins)[ok]
    has = sw > 0.25 * section_signal
    if has.sum() < 2:
        return None
    return float(weighted_lstsq(design[has], swu[has] / sw[has], sw[has])[1])


def _without_end_shear(
    ok: NDArray[np.bool_],
    mid: FloatArray,
    axis: FloatArray,
    normal: FloatArray,
    slice_width: float,
    section: float,
) -> NDArray[np.bool_]:
    """``ok`` without the sections near the ends of a needle that crosses the slices.

    A voxel is long along the slice normal, so one off the axis of a needle that crosses the
    slices at an angle sees it further along or back, by up to ``slice_width · cot`` of the
    angle between the needle and the normal over the needle's profile across the slices
    (:func:`seen_along`).  Within that distance of an end, one side of a section sees the
    needle and the other side sees past its end, and the section's centroid leans to the
    first: on ±20° gantry-tilted 5 mm stacks the two end sections, 1.7 and 3.1 mm off the
    axis, tilted it by 0.08-0.13°.  Those sections are left out (while at least half of the
    sections remain); a needle along the slices loses none.
    """
    cos_n = abs(float(axis @ normal))
    sin_n = math.sqrt(max(0.0, 1.0 - cos_n * cos_n))
    shear = slice_width * cos_n / max(sin_n, 0.1)
    idx = np.flatnonzero(ok)
    if shear < 0.5 * section or idx.size < 4:
        return ok
    reach = shear - 0.5 * section
    keep = ok & (mid >= mid[idx[0]] + reach) & (mid <= mid[idx[-1]] - reach)
    return keep if keep.sum() >= max(2, idx.size // 2) else ok


def refine_axis(
    volume: CTVolume,
    box: MeasuringBox,
    point: FloatArray,
    direction: FloatArray,
    cand_points_mm: FloatArray,
    iterations: int = 4,
    clip_top_hu: float | None = None,
    planes: FloatArray | None = None,
    grid: PlaneGrid | None = None,
    extent_mm: tuple[FloatArray, FloatArray] | None = None,
    settings: DetectorSettings = DEFAULT_SETTINGS,
) -> AxisFit:
    """The needle's sub-voxel axis in ``box`` from the coarse ``point`` and ``direction``, with
    its ends (see :mod:`needlect.detect`, steps 3 and 4).  ``cand_points_mm``: the thresholded
    needle's points, whose span along the axis bounds the ends' search and the sections of the
    line fits; ``extent_mm``: the ends of the needle as followed on its own signal
    (:func:`needlect.detect.extent.needle_extent`), between which the longitudinal profile's dips
    are bridged and which widen that span; ``settings``: which optional rules apply
    (``edge_ends``)."""
    if extent_mm is not None:
        cand_points_mm = np.concatenate([cand_points_mm, np.stack(extent_mm)])
    normal = volume.slice_normal
    thickness = float(volume.slice_thickness_mm or volume.slice_spacing_mm or 1.0)
    spacing = max(volume.slice_spacing_mm, 1e-3)
    pix = float(max(volume.pixel_spacing_mm))
    a_in = IN_PLANE_HALF_WIDTH_MM + pix
    through = SSP_HALF_WIDTHS * max(thickness, spacing) + 0.5 * spacing + 1.0
    section = max(pix, 1.0)
    # clipped columns are left out of the depth on untilted stacks sampled at least as finely as
    # the slices are thick (see the docstring)
    flank_depth = (
        clip_top_hu is not None
        and spacing <= thickness * (1.0 + 1e-6)
        and volume.gantry_tilt_deg < 0.5
    )
    columns = saturated = None
    if flank_depth and clip_top_hu is not None:
        # each box voxel's column (one row and column of the slice grid, across the slices) and
        # whether it is clipped: the same for every iteration
        n_cols = int(box.hi[2] - box.lo[2]) + 1
        columns = (box.voxels[:, 1] - box.lo[1]) * n_cols + (box.voxels[:, 2] - box.lo[2])
        saturated = box.hu >= clip_top_hu - 0.5
    fit_point, fit_dir = point.copy(), direction.copy()
    cov = np.eye(3)
    dir_se = 0.0
    # the last completed iteration's tube voxels and weights: the ends and the weights are taken
    # from them once, after the loop (each iteration's would be overwritten by the next)
    last: tuple[NDArray[np.intp], FloatArray] | None = None
    sections: tuple[FloatArray, FloatArray, FloatArray] | None = None
    phase_fitted = False
    profile_modelled = False
    weight_cap: float | None = None
    for _ in range(iterations):
        e1, e2 = perp_basis(fit_dir, normal)
        # the voxels' coordinates along the axis (t) and across it (u, v), in one product
        basis = np.stack([fit_dir, e1, e2], axis=1)
        tuv = box.points_mm @ basis
        origin = fit_point @ basis
        t, u, v = (tuv[:, k] - origin[k] for k in range(3))
        sin_n = float(np.sqrt(max(0.0, 1.0 - float(normal @ fit_dir) ** 2)))
        half_u = a_in + (through - a_in) * sin_n if through > a_in else a_in
        half_v = a_in
        r2 = (u / half_u) ** 2 + (v / half_v) ** 2
        # only the tube and its shell are used from here on: the voxels within r2 <= 4, in
        # box order (so every sum adds the same terms in the same order as over the box)
        reach = np.flatnonzero(r2 <= 4.0)
        r2_n, t_n, u_n, v_n = r2[reach], t[reach], u[reach], v[reach]
        tube_n = r2_n <= 1.0
        shell_n = r2_n > 1.5
        # sections along the axis
        t_min, t_max = float(t_n[tube_n].min()), float(t_n[tube_n].max())
        edges = np.arange(t_min, t_max + section, section)
        bins_n = _section_of(t_n, edges, section)
        n_bins = len(edges) - 1
        # the weights live in the tube (0 outside it): everything below is computed on the
        # tube's voxels only (``in_tube``: their box indices)
        at = np.flatnonzero(tube_n)
        in_tube = reach[at]
        bins_t, t_t, u_t, v_t = bins_n[at], t_n[at], u_n[at], v_n[at]
        # the weights: the excess above a background, for the top-hat leaves a small smooth
        # residual (noise floor, edges), removed per section
        w_t = box.excess[in_tube] - _planar_background(
            box.excess[reach], bins_n, n_bins, shell_n, u_n, v_n, at=at
        )
        if clip_top_hu is not None:
            # A clipped scanner caps the needle's excess at (clip - background), which differs
            # between the air and the tissue the needle crosses; cap it everywhere at the lowest
            # of those so every section's profile has the same shape (and the same small
            # sampling bias): otherwise the bias changes along the needle and tilts the axis.
            under = box.hu[in_tube] - box.excess[in_tube]
            weight_cap = clip_top_hu - float(np.percentile(under, 75.0))
            w_t = np.minimum(w_t, weight_cap)
        # the columns (one in-plane position, across the slices) the depth is taken from
        unclipped = None
        if columns is not None and saturated is not None:
            unclipped = _unclipped_columns(columns[in_tube], saturated[in_tube])
        sw = np.asarray(np.bincount(bins_t, weights=w_t, minlength=n_bins), dtype=np.float64)
        swu = np.bincount(bins_t, weights=w_t * u_t, minlength=n_bins)
        swv = np.bincount(bins_t, weights=w_t * v_t, minlength=n_bins)
        swt = np.bincount(bins_t, weights=w_t * t_t, minlength=n_bins)
        plateau = median(sw[sw > 0]) if np.any(sw > 0) else 0.0
        ok = (sw > 0.25 * plateau) & (sw < OUTLIER_SECTION * plateau)
        # and the sections beyond the thresholded needle's ends: what passes there is not the
        # needle (a thin bright edge crossing the needle's line beyond its tip carries a
        # section's worth of signal off the axis, which tilts the line; noise on a faint needle)
        span_lo, span_hi = _needle_span(cand_points_mm, fit_point, fit_dir)
        mid = 0.5 * (edges[:-1] + edges[1:])
        ok &= (mid >= span_lo) & (mid <= span_hi)
        # and, on a needle that crosses the slices, the sections within the end shear of its ends
        # (not where the slice-profile model may give the depth line: it needs the needle's
        # whole extent, and its fitted rise depends on the end sections)
        if planes is None:
            ok = _without_end_shear(ok, mid, fit_dir, normal, max(thickness, spacing), section)
        if ok.sum() < 2:
            break
        tc = swt[ok] / sw[ok]
        uc = swu[ok] / sw[ok]
        vc = swv[ok] / sw[ok]
        ww = sw[ok]
        flank = weak_flank = None
        if unclipped is not None:
            w_flank = np.where(unclipped, w_t, 0.0)
            sw_f = np.asarray(
                np.bincount(bins_t, weights=w_flank, minlength=n_bins)[ok], dtype=np.float64
            )
            swu_f = np.bincount(bins_t, weights=w_flank * u_t, minlength=n_bins)[ok]
            usable = sw_f > FLANK_MIN_SIGNAL * ww
            if usable.sum() >= max(2, len(ww) // 2):
                flank = (usable, swu_f[usable] / sw_f[usable], sw_f[usable])
            else:
                weak = sw_f > FLANK_WEAK_SIGNAL * ww
                if weak.sum() >= max(2, len(ww) // 2):
                    weak_flank = (weak, swu_f[weak] / sw_f[weak], sw_f[weak])
        # weighted line fits u = u0 + su t, v = v0 + sv t; in the image plane (v) robustly: a
        # section whose background a skin edge or a metal streak beside the needle spoils is
        # pulled off the line there, and no sampling bias is at stake.  Across the slices (u)
        # plain: there the centroids carry the slice-phase bias, which a reweighting by residual
        # would turn into a tilt on a needle that crosses the slices.  On gapped thick stacks
        # (``planes`` given) a needle close to the slice plane has its across-slice line fitted
        # through a model of the slice profile instead (:func:`profile_line`).
        design = np.stack([np.ones_like(tc), tc], axis=1)
        # the tilt across the slices of a needle that lies along them, from the voxels near the
        # axis (see :func:`near_axis_window`)
        slope_u = None
        if abs(float(fit_dir @ normal)) * float(tc.max() - tc.min()) < TILT_MAX_RISE * spacing:
            near = w_t * near_axis_window(u_t, v_t, sin_n, a_in, half_u, thickness, spacing, pix)
            slope_u = _section_slope(bins_t, n_bins, ok, design, near, u_t, ww)
        if slope_u is not None:
            coef_u = np.array([_robust_offset_at(slope_u, tc, uc, ww), slope_u])
        else:
            coef_u = weighted_lstsq(design, uc, ww)
        e1_n = float(e1 @ normal)
        hub = np.ones_like(ww)
        if slope_u is None:
            # a needle that crosses the slices: sections whose depth a background across the
            # slices pulls off the line (bone under part of the needle) count less; the Huber
            # constant is wide enough that the slices' periodic sampling bias keeps full weight
            for _ in range(4):
                r = (uc - design @ coef_u) * np.sqrt(ww / ww.mean())
                scale = 1.4826 * median(np.abs(r - median(r)))
                if scale <= 0:
                    break
                a = np.abs(r) / (ROBUST_CROSSING_K * scale)
                hub = np.where(a <= 1.0, 1.0, 1.0 / np.maximum(a, 1e-12))
                coef_u = weighted_lstsq(design, uc, ww * hub)
        if grid is not None and slope_u is None:
            # a needle that crosses slice planes: the centroids' slice-phase bias changes along
            # it; fitted with the line where the data tell them apart
            corrected = phase_corrected_line(
                tc,
                uc,
                ww * hub,
                float(fit_point @ normal),
                float(fit_dir @ normal),
                e1_n,
                grid.plane_0,
                grid.step,
            )
            phase_fitted = corrected is not None
            if corrected is not None:
                coef_u = corrected
        if flank is not None:
            # the depth from the unclipped columns, the tilt from all (see the docstring)
            usable, uc_f, w_f = flank
            along = slope_u is not None
            coef_u[0] = (_robust_offset_at if along else _offset_at)(
                float(coef_u[1]), tc[usable], uc_f, w_f
            )
        elif weak_flank is not None:
            # weak flanks: their depth only where the clipped columns' is significantly off it
            weak, uc_f, w_f = weak_flank
            off_f = _offset_at(float(coef_u[1]), tc[weak], uc_f, w_f)
            r_f = uc_f - (off_f + float(coef_u[1]) * tc[weak])
            se_f = float(np.sqrt(np.sum(w_f * w_f * r_f * r_f)) / np.sum(w_f))
            if abs(off_f - float(coef_u[0])) > FLANK_WEAK_SIGMAS * se_f:
                coef_u[0] = off_f
        res_u = uc - design @ coef_u
        profile_modelled = False
        if planes is not None and abs(e1_n) > np.cos(np.radians(SSP_MODEL_MAX_ELEVATION_DEG)):
            zeta_fp, dzeta_dt = float(fit_point @ normal), float(fit_dir @ normal)
            # per section and slice, the needle's summed signal
            k_t = box.voxels[in_tube, 0]
            k0 = int(k_t.min())
            n_k = int(k_t.max()) - k0 + 1
            key = bins_t * n_k + np.clip(k_t - k0, 0, n_k - 1)
            cells = np.asarray(
                np.bincount(key, weights=w_t, minlength=n_bins * n_k), dtype=np.float64
            ).reshape(n_bins, n_k)[ok]
            start = (zeta_fp + e1_n * coef_u[0], dzeta_dt + e1_n * coef_u[1])
            modelled = profile_line(
                tc, cells, planes[k0 : k0 + n_k], effective_fwhm(thickness), start, SSP_MODEL_SHAPE
            )
            if modelled is not None:
                profile_modelled = True
                alpha, beta = modelled
                coef_u = np.array([(alpha - zeta_fp) / e1_n, (beta - dzeta_dt) / e1_n])
        coef_v = robust_line(design, vc, ww)
        new_dir = fit_dir + coef_u[1] * e1 + coef_v[1] * e2
        new_dir /= np.linalg.norm(new_dir)
        new_point = fit_point + coef_u[0] * e1 + coef_v[0] * e2
        # uncertainty from the residual scatter of the section centroids
        res_v = vc - design @ coef_v
        dof = max(1, len(tc) - 2)
        wn = ww / ww.mean()
        xtwx_inv = np.linalg.inv((design * wn[:, None]).T @ design)
        var_u = float(np.sum(wn * res_u**2) / dof)
        var_v = float(np.sum(wn * res_v**2) / dof)
        cov = var_u * xtwx_inv[0, 0] * np.outer(e1, e1) + var_v * xtwx_inv[0, 0] * np.outer(e2, e2)
        dir_se = float(np.sqrt((var_u + var_v) * xtwx_inv[1, 1] / 2.0))
        last = (in_tube, w_t)
        sections = (tc, vc, ww)
        shift = float(np.linalg.norm(new_point - fit_point)) + float(
            np.linalg.norm(new_dir - fit_dir)
        )
        fit_point, fit_dir = new_point, new_dir
        if shift < 1e-4:
            break
    weights = np.zeros_like(box.hu)
    t_lo = t_hi = 0.0
    if last is not None:
        in_tube, w_t = last
        weights[in_tube] = w_t
        # longitudinal ends at half of the plateau, within the thresholded needle's extent
        rel = box.points_mm[in_tube] - fit_point
        seen = seen_along(rel, w_t, fit_dir, normal, pix, thickness)
        t_seen = rel @ seen
        centres, profile = end_profile(t_seen, w_t, section)
        # what lies off the needle's path is not the needle (see :func:`off_axis_nodes`)
        _, e2_end = perp_basis(fit_dir, normal)
        _, moment = end_profile(t_seen, w_t * (rel @ e2_end), section)
        off_axis = off_axis_nodes(profile, moment, pix)
        t_range = _needle_span(cand_points_mm, fit_point, fit_dir)
        bridge = None
        if extent_mm is not None:
            e_lo, e_hi = sorted(float((p - fit_point) @ fit_dir) for p in extent_mm)
            bridge = (e_lo + 1.0, e_hi - 1.0)
        plateau = median(profile[profile > 0]) if np.any(profile > 0) else 0.0
        t_lo, t_hi = half_max_ends(centres, profile, plateau, t_range, off_axis, bridge)
        if settings.edge_ends and abs(float(fit_dir @ normal)) < 0.1:
            # where a tissue edge crosses an end obliquely, its background from the edge's line
            w_end = edge_corrected_end_weights(
                box, in_tube, w_t, fit_point, fit_dir, e2_end, (t_lo, t_hi), a_in, pix, weight_cap
            )
            if not np.array_equal(w_end, w_t):
                _, profile_end = end_profile(t_seen, w_end, section)
                t_lo, t_hi = half_max_ends(centres, profile_end, plateau, t_range, off_axis, bridge)
    bow = _in_plane_bow(*sections) if sections is not None else None
    # the ends are along the final axis, from its point (t = 0 there)
    return AxisFit(
        fit_point,
        fit_dir,
        t_lo,
        t_hi,
        cov,
        dir_se,
        weights,
        phase_fitted,
        weight_cap,
        profile_modelled,
        None if bow is None else bow[0],
        None if bow is None else bow[1],
    )


def _in_plane_bow(t: FloatArray, v: FloatArray, w: FloatArray) -> tuple[float, float] | None:
    """How far a needle bows from a straight line in the image plane: the sagitta
    ``|c| (L/2)^2`` of the parabola ``v = a + b t + c t^2`` fitted (robustly, weights ``w``) to
    its sections' in-plane centroids ``v`` at ``t`` along the axis over their extent ``L``, and
    its standard error from their scatter about it; None with fewer than 6 sections.

    The fitted axis is a straight line: a bent needle's ends lie off it across the needle (by
    about two thirds of the bow), and its direction is the chord's, so eq. 24 checks that.
    Across the slices the centroids carry the slice-phase bias, so only the image plane is
    looked at.
    """
    if len(t) < 6:
        return None
    span = float(t.max() - t.min())
    if span <= 0:
        return None
    x = (t - 0.5 * (t.max() + t.min())) / (0.5 * span)  # -1..1 over the sections
    design = np.stack([np.ones_like(x), x, x * x], axis=1)
    coef = robust_line(design, v, w)
    res = v - design @ coef
    wn = w / w.mean()
    dof = max(1, len(t) - 3)
    var = float(np.sum(wn * res**2) / dof)
    try:
        cov = var * np.linalg.inv((design * wn[:, None]).T @ design)
    except np.linalg.LinAlgError:
        return None
    # with x in -1..1 the parabola's sagitta over the span is |c|
    return abs(float(coef[2])), float(np.sqrt(max(cov[2, 2], 0.0)))
