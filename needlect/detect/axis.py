"""Step 3 of :mod:`needlect.detect`: the sub-voxel axis fitted in the measuring box through the
sections' weighted centroids (:mod:`needlect.detect.tube`): the robust line in the image plane
and the line across the slices, iterated, with the slices' sampling
(:mod:`needlect.detect.sampling`), and then the ends (:mod:`needlect.detect.ends`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from needlect.detect.box import MeasuringBox
from needlect.detect.clipped_ends import CLIP_MAX_MISFIT, ClipShifts, clipped_depth_mm
from needlect.detect.common import (
    IN_PLANE_HALF_WIDTH_MM,
    FloatArray,
    biweight_factors,
    contiguous,
    huber_lstsq,
    median,
    perp_basis,
    robust_line,
    weighted_lstsq,
)
from needlect.detect.ends import end_clutter_share, fit_ends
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
from needlect.detect.tube import TubeSections, clipped_columns, tube_sections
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
#: the depth of a clipped needle along the slices comes from its cross-section
#: (:func:`_clipped_depth`) where the pixel is at least CLIP_DEPTH_MIN_PIXEL of the needle's
#: diameter (finer pixels leave it strong flanks, or weak ones whose depth the clipped columns'
#: is checked against) and the slice thickness at most CLIP_DEPTH_MAX_THICKNESS of it (the
#: needle's own width then shapes its profile across the slices more than the slice profile
#: does, whose shape the model assumes: Gaussian)
CLIP_DEPTH_MIN_PIXEL = 0.9
CLIP_DEPTH_MAX_THICKNESS = 1.2
#: ... and where the needle is at least this many pixels wide: its clipped core then spans three
#: columns or more and its flanks are the kernel's blur of its edge, whose depth the bone or
#: air around the needle moves (see :func:`_clipped_depth`)
CLIP_DEPTH_FINE_PIXELS = 2.5
#: ... where the cross-section is taken if it explains the unclipped voxels to within this share
#: of their signal (elsewhere CLIP_MAX_MISFIT): the bone or the air around the needle leaves
#: more of their signal unexplained than the slices' sampling does
CLIP_DEPTH_FINE_MISFIT = 0.5


def pixels_as_wide_as_needle(pixel_mm: float, needle_diameter_mm: float) -> bool:
    """Whether pixels of ``pixel_mm`` (the wider side) are at least ``CLIP_DEPTH_MIN_PIXEL`` of
    the needle's diameter: it fills one or two columns, where its clipped core's model does not
    always fit (the depth from its cross-section; the ends that keep the clip's shift)."""
    return pixel_mm >= CLIP_DEPTH_MIN_PIXEL * needle_diameter_mm


#: the measuring box's margin across the slices, in slice thicknesses (or spacings, if larger)
SSP_HALF_WIDTHS = 1.5
#: The tube's half-width across the slices: TUBE_SLICE_WIDTHS slice thicknesses (or spacings,
#: if larger) beyond half a spacing and a millimetre (the needle's width and the axis's
#: uncertainty).  The slices beyond see under 1-3 % of the needle through a Gaussian profile
#: (none through a rectangular or triangular one), but a tube reaching them sums what lies there
#: into the sections: at 1.5 widths, bone 6-10 mm across the slices from a needle (a skull base
#: beside it on a tilted 4 mm stack) pulls the depth by 0.8 mm and turns the axis by 3°
#: (``tests/detect/test_bone_beside_needle.py``); at 0.7, 5 mm sweeps begin to lose their
#: intervals.
TUBE_SLICE_WIDTHS = 0.8
#: On a stack in parts of different thickness, a needle whose tube holds slices of both is
#: fitted across the slices through the slice-profile model with each slice's own profile
#: (:func:`_parts_model`) up to this elevation from the slice plane: the centroid of sections
#: that 4 mm and 7 mm slices sample together (the GE head's junction, two planes 1.1 mm apart)
#: swings by a millimetre along the needle and turned a vertical needle across an 18.5° tilted
#: stack by 2-3° (``tests/detect/test_two_part_stack.py``).  Beyond the gapped stacks' 20°: the
#: centroid line that starts the fit is turned by as much, and may start it at 21°.
PARTS_MODEL_MAX_ELEVATION_DEG = 30.0
#: the ends are looked for, and the sections of the line fits taken, within this of the
#: thresholded needle's extent along the axis
END_SEARCH_MM = 3.0
#: the ceilings scanners clip at (HU): the top of a 12-bit range at intercept -1024 or 0, of a
#: signed 16-bit one at -1024 or 0 (:func:`saturation_level`)
CLIP_CEILINGS_HU = (3071.0, 4095.0, 31743.0, 32767.0)
#: ... and a flat top at any other maximum: its voxels in a slice spread across their line by at
#: least this (RMS, pixels), three columns or more; one line of voxels is a noise-free needle
#: along the pixel grid, two are one centred between two columns
PLATEAU_MIN_WIDTH_PX = 0.6
#: the Huber constant of a needle's depth along the slices (:func:`_robust_offset_at`), in
#: robust standard deviations of its sections' depths
ROBUST_DEPTH_K = 1.5
#: ... and of the depth line of a needle that crosses the slices (wide: the sections' periodic
#: slice-phase bias, a sine, has a robust spread of 0.7 of its amplitude)
ROBUST_CROSSING_K = 2.5
#: ... and the biweight constant that then leaves out the sections far off it
#: (:func:`_biweight_refit`)
ROBUST_CROSSING_C = 6.0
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
    #: per end (at ``t_lo``, at ``t_hi``): the share of the needle's signal per section that the
    #: thin structures beside it may hide or add (:func:`needlect.detect.ends.end_clutter_share`)
    end_clutter: tuple[float, float] = (0.0, 0.0)
    #: per end (at ``t_lo``, at ``t_hi``): how far the scanner's clip moves the end of the
    #: needle's signal on its axis outwards (:mod:`needlect.detect.clipped_ends`; the ends above
    #: are already without the shift of their own)
    end_clip_shift_mm: tuple[float, float] = (0.0, 0.0)
    #: per end: clipped voxels reach it, and the clip's shift was not taken off it (its model
    #: does not fit: :class:`~needlect.detect.clipped_ends.ClipShifts`)
    end_clip_unmodelled: tuple[bool, bool] = (False, False)
    #: the thinner and the thicker slices of a stack in parts whose junction the across-slice
    #: line was fitted across with each slice's own profile (:func:`_parts_model`), else None
    parts_mm: tuple[float, float] | None = None


def saturation_level(
    hu: NDArray[np.floating],
    voxels: NDArray[np.int64] | None = None,
    pixel_mm: tuple[float, float] | None = None,
    min_voxels: int = 5,
) -> float | None:
    """The HU at which the scanner clipped ``hu`` (the needle's surroundings), if it did.

    A reconstructed image with noise almost never attains its maximum in several voxels; a
    clipped one (12-bit 3071, or any other ceiling) does.  Only the region around the needle is
    looked at: clipping elsewhere (another metal object) does not change the needle's profile.

    A noise-free image attains its maximum along a needle that lies along the pixel grid (or at
    any angle whose sampling repeats along it), on one line of voxels, or on two where it is
    centred between two columns.  So where ``voxels``
    (their ``(slice, row, col)`` indices) and ``pixel_mm`` are given, a maximum that is not one
    of the usual ceilings (:data:`CLIP_CEILINGS_HU`) is a clip only where it is a flat top
    across the needle: in some slice, the voxels at it do not lie on one line
    (:data:`PLATEAU_MIN_WIDTH_PX`).
    """
    top = float(hu.max())
    at_top = hu >= top - 0.5
    if int(np.count_nonzero(at_top)) < min_voxels:
        return None
    if voxels is None or pixel_mm is None or any(abs(top - c) <= 0.5 for c in CLIP_CEILINGS_HU):
        return top
    return top if _flat_across(voxels[at_top], pixel_mm) else None


def _flat_across(voxels: NDArray[np.int64], pixel_mm: tuple[float, float]) -> bool:
    """Whether the voxels (``(slice, row, col)`` indices) of some slice spread across the line
    through them by at least :data:`PLATEAU_MIN_WIDTH_PX` (RMS, in the finer pixel)."""
    scale = np.array(pixel_mm, dtype=np.float64)
    least = PLATEAU_MIN_WIDTH_PX * float(scale.min())
    for k in np.unique(voxels[:, 0]):
        pts = voxels[voxels[:, 0] == k, 1:] * scale
        if len(pts) < 3:
            continue
        pts = pts - pts.mean(axis=0)
        if float(np.linalg.svd(pts, compute_uv=False)[-1]) / np.sqrt(len(pts)) >= least:
            return True
    return False


def _needle_span(
    cand_points_mm: FloatArray, point: FloatArray, axis: FloatArray
) -> tuple[float, float]:
    """The thresholded needle's extent along the axis (from ``point``), widened by
    ``END_SEARCH_MM`` at each end: where its ends are looked for and its sections taken."""
    t = (cand_points_mm - point) @ axis
    return float(t.min()) - END_SEARCH_MM, float(t.max()) + END_SEARCH_MM


def _robust_offset_at(slope: float, t: FloatArray, u: FloatArray, w: FloatArray) -> float:
    """:func:`_offset_at`, robustly, for a needle along the slices (:func:`_robust_offset_se`)."""
    return _robust_offset_se(slope, t, u, w)[0]


def _robust_offset_se(
    slope: float,
    t: FloatArray,
    u: FloatArray,
    w: FloatArray,
    k: float = ROBUST_DEPTH_K,
    redescend: bool = True,
) -> tuple[float, float]:
    """The offset of the line ``u = offset + slope t`` through the sections' depths ``u``
    (weights ``w``), robustly, and its standard error.

    For a needle along the slices (``redescend``): there every section samples
    the slice profile at the same phase, so the sections' depths agree but where the background
    across the slices under one of them differs from the shell's (a skull's surface running
    along the slices beside the needle, whose edges add several times the needle's own flank
    signal to a section and pull its depth a millimetre off).  Huber weights give a robust
    start, and Tukey's biweight (``ROBUST_DEPTH_C`` robust standard deviations) then leaves
    those sections out (Huber's bounded influence alone still lets a dozen of them move the
    depth by hundredths of a millimetre).  Without ``redescend``, Huber weights (constant
    ``k``) only: bounded influence, which keeps a sine of the slices' sampling bias along the
    needle at full weight.  The standard error is the sections' residual scatter under their
    final weights."""
    off = _offset_at(slope, t, u, w)
    wh = w
    for step in range(10 if redescend else 5):
        r = (u - slope * t - off) * np.sqrt(w / w.mean())
        scale = 1.4826 * median(np.abs(r - median(r)))
        if scale <= 0:
            break
        if redescend and step >= 5:
            bw = biweight_factors(r / scale, ROBUST_DEPTH_C)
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


#: a section's centroid across the slices from the unclipped columns: the sections used, their
#: centroids and their weights
_Flank = tuple[NDArray[np.bool_], FloatArray, FloatArray]


def _flank_centroids(s: TubeSections) -> tuple[_Flank | None, _Flank | None]:
    """The sections' centroids across the slices from their unclipped columns: where those hold
    at least ``FLANK_MIN_SIGNAL`` of the signal in half the sections (the flanks), else where
    they hold at least ``FLANK_WEAK_SIGNAL`` (the weak flanks, second), else neither."""
    flank = weak_flank = None
    if s.unclipped is not None:
        ww = s.ww
        w_flank = np.where(s.unclipped, s.w_t, 0.0)
        sw_f = np.asarray(
            np.bincount(s.bins_t, weights=w_flank, minlength=s.n_bins)[s.ok], dtype=np.float64
        )
        swu_f = np.bincount(s.bins_t, weights=w_flank * s.u_t, minlength=s.n_bins)[s.ok]
        usable = sw_f > FLANK_MIN_SIGNAL * ww
        if usable.sum() >= max(2, len(ww) // 2):
            flank = (usable, swu_f[usable] / sw_f[usable], sw_f[usable])
        else:
            weak = sw_f > FLANK_WEAK_SIGNAL * ww
            if weak.sum() >= max(2, len(ww) // 2):
                weak_flank = (weak, swu_f[weak] / sw_f[weak], sw_f[weak])
    return flank, weak_flank


def _biweight_refit(
    design: FloatArray, y: FloatArray, w: FloatArray, coef: FloatArray, hub: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """The line through the sections' depths ``y`` (weights ``w``) refitted from the Huber fit
    ``coef`` with Tukey's biweight at ``ROBUST_CROSSING_C`` robust standard deviations: the
    coefficients and the factors the weights were multiplied by.

    Where a tilted stack's needle crosses a skull, the bone's edges pull a run of sections'
    depths far off the line with several times the needle's flank signal, and Huber's bounded
    influence still lets them tilt it; the biweight gives them no weight.  Its constant is wide
    enough that the slices' periodic sampling bias, a sine along the needle, keeps its weight."""
    for _ in range(5):
        r = (y - design @ coef) * np.sqrt(w / w.mean())
        scale = 1.4826 * median(np.abs(r - median(r)))
        if scale <= 0:
            break
        factors = biweight_factors(r / scale, ROBUST_CROSSING_C)
        if np.count_nonzero(factors) <= design.shape[1]:
            break
        hub = factors
        coef = weighted_lstsq(design, y, w * hub)
    return coef, hub


def _across_slice_line(
    s: TubeSections,
    design: FloatArray,
    fit_point: FloatArray,
    fit_dir: FloatArray,
    e1_n: float,
    normal: FloatArray,
    sampling: tuple[float, float, float, float],
    grid: PlaneGrid | None,
    redescend: bool = False,
) -> tuple[FloatArray, bool | None]:
    """The line ``u = u0 + su t`` across the slices through the sections' centroids: the
    coefficients (mm, mm per mm), and whether the slice-phase bias was fitted with it (None
    where that was not tried).  ``sampling``: the slice thickness and spacing, the tube's
    in-plane half-width and the pixel (mm); ``grid``: :func:`slice_plane_grid`; ``redescend``:
    a needle that crosses the slices has the sections its background pulls far off the line
    left out (:func:`_biweight_refit`), where the slices are evenly sampled enough that the
    sections' depths scatter about the line (not on gapped stacks, whose sections seen in one
    slice sit at its plane: the slice-profile model carries those).

    Plain least squares, since the centroids carry the slice-phase bias, which a reweighting by
    residual would turn into a tilt on a needle that crosses the slices; for a needle that lies
    along them the tilt comes from the voxels near the axis (:func:`near_axis_window`) and the
    depth robustly; on a clipped scan the depth from the unclipped columns
    (:func:`_flank_centroids`)."""
    thickness, spacing, a_in, pix = sampling
    tc, uc, ww = s.tc, s.uc, s.ww
    # the tilt across the slices of a needle that lies along them, from the voxels near the
    # axis (see :func:`near_axis_window`)
    slope_u = None
    if abs(float(fit_dir @ normal)) * float(tc.max() - tc.min()) < TILT_MAX_RISE * spacing:
        window = near_axis_window(s.u_t, s.v_t, s.sin_n, a_in, s.half_u, thickness, spacing, pix)
        slope_u = _section_slope(s.bins_t, s.n_bins, s.ok, design, s.w_t * window, s.u_t, ww)
    if slope_u is not None:
        coef_u = np.array([_robust_offset_at(slope_u, tc, uc, ww), slope_u])
        hub = np.ones_like(ww)
    else:
        # a needle that crosses the slices: sections whose depth a background across the
        # slices pulls off the line (bone under part of the needle) count less; the Huber
        # constant is wide enough that the slices' periodic sampling bias keeps full weight
        coef_u, hub = huber_lstsq(design, uc, ww, ROBUST_CROSSING_K)
        if redescend:
            coef_u, hub = _biweight_refit(design, uc, ww, coef_u, hub)
    phase_fitted = None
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
    flank, weak_flank = _flank_centroids(s)
    if flank is not None:
        # the depth from the unclipped columns, the tilt from all (see the docstring)
        usable, uc_f, w_f = flank
        along = slope_u is not None
        coef_u[0] = (_robust_offset_at if along else _offset_at)(
            float(coef_u[1]), tc[usable], uc_f, w_f
        )
    elif weak_flank is not None:
        # weak flanks: their depth only where the clipped columns' is significantly off it,
        # and, for a needle along the slices, where their sections agree: a skull's surface
        # along the slices beside the needle adds its edges to the unclipped columns, 1-2 mm
        # off, with several times their weight in the air, and pulls their mean off their
        # robust depth (a robust depth in its place, Huber's or the biweight's, passes the
        # test in other scans than the mean and switches more of a sweep's scans between the
        # two depths, whose slice-phase biases differ)
        weak, uc_f, w_f = weak_flank
        slope = float(coef_u[1])
        off_f = _offset_at(slope, tc[weak], uc_f, w_f)
        r_f = uc_f - (off_f + slope * tc[weak])
        se_f = float(np.sqrt(np.sum(w_f * w_f * r_f * r_f)) / np.sum(w_f))
        if abs(off_f - float(coef_u[0])) > FLANK_WEAK_SIGMAS * se_f:
            agree = True
            if slope_u is not None:
                robust = _robust_offset_at(slope, tc[weak], uc_f, w_f)
                agree = abs(robust - off_f) <= FLANK_WEAK_SIGMAS * se_f
            if agree:
                coef_u[0] = off_f
    return coef_u, phase_fitted


def _clipped_depth(
    box: MeasuringBox,
    s: TubeSections,
    point: FloatArray,
    direction: FloatArray,
    normal: FloatArray,
    clip_top_hu: float,
    weight_cap: float | None,
    sizes: tuple[float, float, float],
    spacing: float,
) -> FloatArray | None:
    """How far across the slices (the offset, mm) a clipped needle that lies along the slices
    lies off the line through its sections' centroids, where its unclipped columns are no strong
    flanks (:func:`_flank_centroids`) on pixels as wide as the needle or at most
    1 / ``CLIP_DEPTH_FINE_PIXELS`` of it, from its cross-section fitted to the tube's voxels away
    from its ends (:func:`needlect.detect.clipped_ends.clipped_depth_mm`); None elsewhere.  On
    pixels in between, a needle between two clipped columns keeps its weak flanks, whose
    depth :func:`_across_slice_line` checks against the clipped columns' (on the phantom's
    0.8 mm pixels the cross-section in their place left its 1 mm sweeps up to 0.018° off)."""
    pix, thickness, diameter = sizes
    fine = diameter >= CLIP_DEPTH_FINE_PIXELS * pix
    if not (fine or pixels_as_wide_as_needle(pix, diameter)):
        return None
    if thickness > CLIP_DEPTH_MAX_THICKNESS * diameter:
        return None
    if not contiguous(spacing, thickness):  # gaps: the model's slice profile is not the stack's
        return None
    span = float(s.tc.max() - s.tc.min())
    if abs(float(direction @ normal)) * span >= TILT_MAX_RISE * spacing:
        return None
    if _flank_centroids(s)[0] is not None:
        return None
    e1, e2 = perp_basis(direction, normal)
    rel = box.points_mm[s.in_tube] - point
    t = rel @ direction
    lo, hi = float(s.tc.min()) + 0.2 * span, float(s.tc.max()) - 0.2 * span
    body = np.flatnonzero((t >= lo) & (t <= hi))
    censored = box.hu[s.in_tube[body]] >= clip_top_hu - 0.5
    if weight_cap is not None:
        censored |= s.w_t[body] >= weight_cap - 1e-6
    depth = clipped_depth_mm(
        rel[body] @ e2,
        rel[body] @ e1,
        s.w_t[body],
        censored,
        sizes,
        spacing,
        CLIP_DEPTH_FINE_MISFIT if fine else CLIP_MAX_MISFIT,
    )
    return None if depth is None else depth * e1


def _voxel_caps(
    box: MeasuringBox,
    sections: TubeSections,
    clip_top_hu: float | None,
    weight_cap: float | None,
) -> FloatArray | None:
    """On a clipped scan, the most weight each of the tube's voxels can show (its weight at
    the clip, at most the weights' cap), for the ends' clip shift; None where the scan is not
    clipped."""
    if clip_top_hu is None or weight_cap is None:
        return None
    hu = box.hu[sections.in_tube]
    return np.asarray(np.minimum(weight_cap, sections.w_t + (clip_top_hu - hu)), np.float64)


def _stack_length_factor(volume: CTVolume, slices: NDArray[np.int64]) -> FloatArray | float:
    """Per voxel of ``slices`` (slice indices), the length of the stack its slice stands for
    over the median one: 1 on an evenly spaced stack.  On a stack in parts of different
    spacing (4 mm slices, then 7 mm ones) a voxel of a 7 mm slice holds the needle's signal
    of 7/4 the length, and the longitudinal profile, a sum over voxels, falls by that much
    where the needle passes into the wider slices: its ends are found on the profile counted
    by length instead."""
    if volume.uniform_spacing or volume.n_slices < 2:
        return 1.0
    length = volume.slice_length_mm
    return np.asarray(length[slices] / float(np.median(length)), dtype=np.float64)


def _modelled_line(
    box: MeasuringBox,
    s: TubeSections,
    planes: FloatArray,
    coef_u: FloatArray,
    fit_point: FloatArray,
    fit_dir: FloatArray,
    e1_n: float,
    normal: FloatArray,
    thickness_diameter_mm: tuple[float | FloatArray, float],
) -> FloatArray | None:
    """The across-slice line (as :func:`_across_slice_line` gives it, which ``coef_u`` is and
    which starts the fit) from the slice-profile model on a gapped thick stack
    (:func:`profile_line`, ``planes``: the slice planes along the normal; the profile's FWHM
    from the slice thickness and the needle's diameter, :func:`effective_fwhm`), or None where
    the model does not give it."""
    zeta_fp, dzeta_dt = float(fit_point @ normal), float(fit_dir @ normal)
    # per section and slice, the needle's summed signal
    k_t = box.voxels[s.in_tube, 0]
    k0 = int(k_t.min())
    n_k = int(k_t.max()) - k0 + 1
    key = s.bins_t * n_k + np.clip(k_t - k0, 0, n_k - 1)
    cells = np.asarray(
        np.bincount(key, weights=s.w_t, minlength=s.n_bins * n_k), dtype=np.float64
    ).reshape(s.n_bins, n_k)[s.ok]
    start = (zeta_fp + e1_n * coef_u[0], dzeta_dt + e1_n * coef_u[1])
    thickness, diameter = thickness_diameter_mm
    own = np.asarray(thickness, dtype=np.float64)
    fwhm = (
        effective_fwhm(float(own), diameter)
        if own.ndim == 0
        else np.hypot(own[k0 : k0 + n_k], effective_fwhm(0.0, diameter))
    )
    modelled = profile_line(s.tc, cells, planes[k0 : k0 + n_k], fwhm, start, SSP_MODEL_SHAPE)
    if modelled is None:
        return None
    alpha, beta = modelled
    return np.array([(alpha - zeta_fp) / e1_n, (beta - dzeta_dt) / e1_n])


def _parts_model(
    volume: CTVolume, box: MeasuringBox, s: TubeSections
) -> tuple[float, float] | None:
    """On a stack reconstructed in parts of different thickness (4 mm slices, then 7 mm ones),
    where the needle's tube holds slices of both: the thinner and the thicker of them, for the
    slice-profile model with a profile per slice; else None."""
    own = volume.slice_thicknesses_mm
    if own is None:
        return None
    k_t = box.voxels[s.in_tube, 0]
    seen = own[int(k_t.min()) : int(k_t.max()) + 1]
    if float(seen.max()) <= float(seen.min()) + 1e-6:
        return None
    return float(seen.min()), float(seen.max())


def _axis_uncertainty(
    design: FloatArray,
    ww: FloatArray,
    residuals: tuple[FloatArray, FloatArray],
    e1: FloatArray,
    e2: FloatArray,
) -> tuple[FloatArray, float]:
    """The covariance (mm², 3x3, LPS) of the axis point and the standard error (rad) of its
    direction, from the residual scatter of the section centroids about the two lines
    (``residuals``: across the slices, along ``e1``, and in the image plane, along ``e2``)."""
    res_u, res_v = residuals
    dof = max(1, len(ww) - 2)
    wn = ww / ww.mean()
    xtwx_inv = np.linalg.inv((design * wn[:, None]).T @ design)
    var_u = float(np.sum(wn * res_u**2) / dof)
    var_v = float(np.sum(wn * res_v**2) / dof)
    cov = var_u * xtwx_inv[0, 0] * np.outer(e1, e1) + var_v * xtwx_inv[0, 0] * np.outer(e2, e2)
    dir_se = float(np.sqrt((var_u + var_v) * xtwx_inv[1, 1] / 2.0))
    return cov, dir_se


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
    needle_diameter_mm: float = 1.27,
) -> AxisFit:
    """The needle's sub-voxel axis in ``box`` from the coarse ``point`` and ``direction``, with
    its ends (see docs/method.md, steps 3 and 4).  ``cand_points_mm``: the thresholded
    needle's points, whose span along the axis bounds the ends' search and the sections of the
    line fits; ``extent_mm``: the ends of the needle as followed on its own signal
    (:func:`needlect.detect.extent.needle_extent`), between which the longitudinal profile's dips
    are bridged and which widen that span; ``settings``: which optional rules apply
    (``edge_ends``, ``clip_ends``); ``needle_diameter_mm``: the needle's diameter, the width of the
    cross-section the clip shift of the ends is modelled with
    (:mod:`needlect.detect.clipped_ends`).

    Each iteration cuts the tube around the current axis into sections
    (:func:`tube_sections`) and fits two weighted lines through their centroids: in the image
    plane robustly (:func:`robust_line`: a section whose background a skin edge or a metal
    streak beside the needle spoils is pulled off the line there, and no sampling bias is at
    stake), across the slices by :func:`_across_slice_line`, or on gapped thick stacks
    (``planes`` given) for a needle close to the slice plane through the slice-profile model
    (:func:`_modelled_line`).  The ends come from the last iteration's tube
    (:func:`needlect.detect.ends.fit_ends`)."""
    if extent_mm is not None:
        cand_points_mm = np.concatenate([cand_points_mm, np.stack(extent_mm)])
    normal = volume.slice_normal
    thickness = float(volume.slice_thickness_mm or volume.slice_spacing_mm or 1.0)
    spacing = max(volume.slice_spacing_mm, 1e-3)
    pix = float(max(volume.pixel_spacing_mm))
    a_in = IN_PLANE_HALF_WIDTH_MM + pix
    metal_sizes = (pix, 0.5 * needle_diameter_mm)  # other metal is told from the needle's by them
    through = TUBE_SLICE_WIDTHS * max(thickness, spacing) + 0.5 * spacing + 1.0
    section = max(pix, 1.0)
    end_shear = (max(thickness, spacing), section) if planes is None else None
    clipped = clipped_columns(volume, box, clip_top_hu)
    fit_point, fit_dir = point.copy(), direction.copy()
    cov = np.eye(3)
    dir_se = 0.0
    # the last completed iteration's sections: the ends and the weights are taken from them
    # once, after the loop (each iteration's would be overwritten by the next)
    last: TubeSections | None = None
    phase_fitted = False
    profile_modelled = False
    parts_mm: tuple[float, float] | None = None
    weight_cap: float | None = None
    for _ in range(iterations):
        e1, e2 = perp_basis(fit_dir, normal)
        # the voxels' coordinates along the axis (t) and across it (u, v), in one product
        basis = np.stack([fit_dir, e1, e2], axis=1)
        span = _needle_span(cand_points_mm, fit_point, fit_dir)
        s, weight_cap = tube_sections(
            box,
            fit_point,
            fit_dir,
            basis,
            normal,
            (a_in, through, section),
            clip_top_hu,
            clipped,
            span,
            end_shear,
            metal_sizes,
        )
        if s is None:
            break
        design = np.stack([np.ones_like(s.tc), s.tc], axis=1)
        e1_n = float(e1 @ normal)
        sampling = (thickness, spacing, a_in, pix)
        coef_u, phase = _across_slice_line(
            s, design, fit_point, fit_dir, e1_n, normal, sampling, grid, grid is not None
        )
        if phase is not None:
            phase_fitted = phase
        res_u = s.uc - design @ coef_u
        profile_modelled = False
        # the slice-profile model: on a gapped thick stack with the nominal thickness, across a
        # stack's parts with each slice's own
        parts = None if planes is not None else _parts_model(volume, box, s)
        model: tuple[FloatArray, float | FloatArray, float] | None = None
        if planes is not None:
            model = (planes, thickness, SSP_MODEL_MAX_ELEVATION_DEG)
        elif parts is not None:
            own = np.asarray(volume.slice_thicknesses_mm, dtype=np.float64)
            model = (volume.slice_positions_mm, own, PARTS_MODEL_MAX_ELEVATION_DEG)
        if model is not None and abs(e1_n) > np.cos(np.radians(model[2])):
            modelled = _modelled_line(
                box,
                s,
                model[0],
                coef_u,
                fit_point,
                fit_dir,
                e1_n,
                normal,
                (model[1], needle_diameter_mm),
            )
            if modelled is not None:
                profile_modelled = True
                coef_u = modelled
        parts_mm = parts if profile_modelled else None
        coef_v = robust_line(design, s.vc, s.ww)
        new_dir = fit_dir + coef_u[1] * e1 + coef_v[1] * e2
        new_dir /= np.linalg.norm(new_dir)
        new_point = fit_point + coef_u[0] * e1 + coef_v[0] * e2
        # uncertainty from the residual scatter of the section centroids
        res_v = s.vc - design @ coef_v
        cov, dir_se = _axis_uncertainty(design, s.ww, (res_u, res_v), e1, e2)
        last = s
        shift = float(np.linalg.norm(new_point - fit_point)) + float(
            np.linalg.norm(new_dir - fit_dir)
        )
        fit_point, fit_dir = new_point, new_dir
        if shift < 1e-4:
            break
    if last is not None and clip_top_hu is not None and planes is None:
        # a clipped needle along the slices without strong flanks: its depth from its
        # cross-section (see :func:`needlect.detect.clipped_ends.clipped_depth_mm`)
        depth = _clipped_depth(
            box,
            last,
            fit_point,
            fit_dir,
            normal,
            clip_top_hu,
            weight_cap,
            (pix, thickness, needle_diameter_mm),
            spacing,
        )
        if depth is not None:
            fit_point = fit_point + depth
    weights = np.zeros_like(box.hu)
    t_lo = t_hi = 0.0
    clutter = (0.0, 0.0)
    clip_shifts = ClipShifts()
    if last is not None:
        weights[last.in_tube] = last.w_t
        by_length = _stack_length_factor(volume, box.voxels[last.in_tube, 0])
        caps = _voxel_caps(box, last, clip_top_hu, weight_cap) if settings.clip_ends else None
        t_lo, t_hi, clip_shifts = fit_ends(
            box,
            last.in_tube,
            last.w_t * by_length,
            fit_point,
            fit_dir,
            normal,
            (pix, thickness, section, a_in),
            _needle_span(cand_points_mm, fit_point, fit_dir),
            extent_mm,
            weight_cap,
            settings.edge_ends,
            None if caps is None else (caps * by_length, needle_diameter_mm),
        )
        widths = (a_in, last.half_u, section)
        plateau = median(last.ww)
        clutter = (
            end_clutter_share(box, fit_point, fit_dir, normal, t_lo, widths, plateau, metal_sizes),
            end_clutter_share(box, fit_point, fit_dir, normal, t_hi, widths, plateau, metal_sizes),
        )
    bow = _in_plane_bow(last.tc, last.vc, last.ww) if last is not None else None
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
        clutter,
        clip_shifts.on_axis_mm,
        clip_shifts.unmodelled,
        parts_mm,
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
