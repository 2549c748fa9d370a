"""How the slices sample a needle across them (step 3 of :mod:`needlect.detect`): the near-axis
window of the tilt of a needle along the slices, the slice-phase bias of the across-slice
centroids and its harmonic fitted with the line, and the Gaussian slice-profile model of the
depth on gapped thick stacks (with the tests of when each applies); and whether pixels much
wider than the needle resolve its place across them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from needlect.detect.box import MeasuringBox
from needlect.detect.common import (
    FWHM_PER_SIGMA,
    NEEDLE_WIDTH_MM,
    FloatArray,
    contiguous,
    weighted_lstsq,
)
from needlect.detect.settings import DEFAULT_SETTINGS, DetectorSettings
from needlect.tdist import f_sf
from needlect.volume import CTVolume

#: the window of the across-slice tilt of a needle along the slices (:func:`near_axis_window`):
#: flat to TILT_FLAT and zero from TILT_ZERO slice widths off the axis, for a needle that rises
#: across the slices by less than TILT_MAX_RISE spacings over its length
TILT_FLAT = 0.75
TILT_ZERO = 1.5
TILT_MAX_RISE = 0.25
#: the slice-phase bias of the across-slice centroids along a needle that crosses slice planes
#: (:func:`phase_corrected_line`): one harmonic, fitted with the line where the needle's phases
#: spread enough (the harmonic's standard deviation over the sections), the fit is conditioned,
#: the harmonic is significant (F test) and plausible, and the slope stays precise with it
PHASE_HARMONICS = 1
PHASE_MIN_GAUSSIAN_BIAS = 0.02  # of the spacing (see slice_plane_grid)
PHASE_MIN_SPREAD = 0.3
PHASE_MAX_COND = 1e3
PHASE_MAX_P = 0.01
PHASE_MAX_BIAS = 0.25  # of the spacing
PHASE_MAX_SLOPE_SE_DEG = 0.05
#: a needle rising through part of a slice spacing (TILT_MAX_RISE to PHASE_WARN_MAX_RISE
#: spacings) whose bias was not fitted is warned about when that bias could tilt it this much
PHASE_WARN_MAX_RISE = 2.0
PHASE_WARN_MIN_DEG = 0.05


#: a needle along the slices of a stack that is not gapped, whose next strongest slice holds
#: less than this fraction of its strongest slice's signal, is in that slice alone: its depth
#: within the slice is not measured (a flat-topped slice profile; a Gaussian or triangular one
#: leaves at least 2-3 % in the next slice for an 18 G needle at a 5 mm slice's centre)
FLAT_PROFILE_MAX_SECOND_SLICE = 0.01
#: the slice-profile model of a needle's depth in gapped thick stacks (gapped_slice_planes,
#: profile_line; DetectorSettings.ssp_model): when it applies, and what it assumes
SSP_MODEL_MIN_BIAS = 0.1  # of the slice spacing, for a Gaussian profile
SSP_MODEL_MAX_ELEVATION_DEG = 20.0
SSP_MODEL_MIN_THICKNESS_MM = 4.0
SSP_MODEL_MIN_SECOND_SLICE = 0.25
SSP_MODEL_MIN_RISE = 0.25  # of the spacing, over the needle's length
SSP_MODEL_SHAPE = 2.0  # the assumed slice profile: Gaussian (see profile_line)


def _taper(distance: FloatArray, flat: float, zero: float) -> FloatArray:
    """1 up to ``flat``, a raised-cosine fall to 0 at ``zero``, 0 beyond."""
    x = np.clip((np.abs(distance) - flat) / max(zero - flat, 1e-9), 0.0, 1.0)
    return np.asarray(0.5 * (1.0 + np.cos(np.pi * x)), dtype=np.float64)


def near_axis_window(
    u: FloatArray,
    v: FloatArray,
    sin_n: float,
    a_in: float,
    half_u: float,
    thickness: float,
    spacing: float,
    pix: float,
) -> FloatArray:
    """Weights near the axis for the across-slice tilt of a needle that lies along the slices.

    The tube reaches across the slices as far as the needle's slice profile (0.8 slice widths
    beyond half a spacing and a millimetre) and several pixels in the image plane, so that a
    section's centroid holds all of the needle's sampled slice profile, which its depth needs.
    The tilt does not: where the needle rises across the slices by less than a
    quarter spacing (``TILT_MAX_RISE``), every section samples the profile at nearly the same
    phase, so its sampling bias is the same along the needle and leaves the slope alone, while
    the far voxels add noise with a long lever arm and no signal.  This window is flat near the
    axis and falls smoothly to zero (:func:`_taper`; smoothly, so that a slice entering it along
    the needle does not step the centroid): across the slices from ``TILT_FLAT`` to
    ``TILT_ZERO`` slice widths (plus half the needle's width), in the image plane from half a
    pixel to one and a half pixels beyond the needle's half-width.  It is centred on the
    current axis and so follows the fit.  Where the tube ends before ``TILT_ZERO`` (on slices
    thicker than about 2 mm, see :data:`needlect.detect.axis.TUBE_SLICE_WIDTHS`) its edge is
    the window across the slices, and only the image plane's taper applies.
    """
    half_needle = 0.5 * NEEDLE_WIDTH_MM
    width = max(thickness, spacing)
    g = _taper(v, half_needle + 0.5 * pix, half_needle + 1.5 * pix)
    zero_u = a_in + (TILT_ZERO * width + half_needle - a_in) * sin_n
    if zero_u < half_u:
        g = g * _taper(u, a_in + (TILT_FLAT * width + half_needle - a_in) * sin_n, zero_u)
    return g


def _in_one_slice(per_slice: FloatArray) -> bool:
    """Whether a needle's signal, summed per slice (``per_slice``, negative parts left out), is
    in one slice: the next strongest holds less than ``SSP_MODEL_MIN_SECOND_SLICE`` of the
    strongest, too little to tell the needle's depth from the ratio between slices."""
    ranked = np.sort(per_slice)[::-1]
    return ranked.size < 2 or bool(ranked[1] < SSP_MODEL_MIN_SECOND_SLICE * ranked[0])


def one_slice_depth_bound_mm(thickness_mm: float, spacing_mm: float) -> float:
    """How far from its slice's plane a needle that slice alone sees (:func:`_in_one_slice`)
    can lie, in mm: with a Gaussian slice profile of FWHM ``thickness_mm`` (its standard
    deviation ``s``), the next plane, ``spacing_mm`` away, sees a needle ``d`` from this one with
    ``exp(-((spacing - d)^2 - d^2) / (2 s^2))`` of this one's signal, under
    ``SSP_MODEL_MIN_SECOND_SLICE`` for ``d < spacing / 2 - s^2 ln(1 / fraction) / spacing``.  A
    triangular profile of the same FWHM gives as much within 0.1 mm on 5 mm slices 6-7.5 mm
    apart."""
    sigma = thickness_mm / FWHM_PER_SIGMA
    spacing = max(spacing_mm, 1e-6)
    bound = 0.5 * spacing - sigma**2 * math.log(1.0 / SSP_MODEL_MIN_SECOND_SLICE) / spacing
    return float(min(max(bound, 0.0), 0.5 * spacing))


#: An end on a gapped stack lies in the gap after the last slice that sees it (see
#: :func:`gap_after_end`) where it is at least GAP_END_FRACTION of a half slice thickness from
#: that slice's plane, moving away from it, on a needle that crosses the slices at a slope of at
#: least GAP_END_MIN_RISE (along the slices no end fades out of a slice), and the needle can go
#: on unseen for at least GAP_END_MIN_MM along its axis.
GAP_END_FRACTION = 0.6
GAP_END_MIN_RISE = 0.05
GAP_END_MIN_MM = 1.0
#: ... and the end is taken to be the needle fading out of its slice where its signal falls
#: from three quarters to a quarter (:func:`needlect.detect.extent.end_fall_mm`) over at least
#: GAP_FADE_SHARE of the width a Gaussian slice profile gives that fall along a needle of its
#: slope (:func:`fade_width_mm`); a sharper fall is the needle's own end, which a slice sees.
#: On the random interface phantoms the ends a slice sees fall within 0.3 of that width and
#: the fades over 0.42-0.8 of it (the next slice's tail shortens the fall).
GAP_FADE_SHARE = 0.4


def fade_width_mm(thickness_mm: float, rise: float) -> float:
    """How far along a needle crossing the slices at ``rise`` (mm across per mm along) a
    Gaussian slice profile of FWHM ``thickness_mm`` (standard deviation s) takes to fall from
    three quarters to a quarter of its peak: from ``s sqrt(2 ln(4/3))`` to ``s sqrt(2 ln 4)``
    across the slices, 0.91 s, divided by the slope."""
    sigma = thickness_mm / FWHM_PER_SIGMA
    across = sigma * (math.sqrt(2.0 * math.log(4.0)) - math.sqrt(2.0 * math.log(4.0 / 3.0)))
    return float(across / max(abs(rise), 1e-6))


@dataclass(frozen=True)
class GapAfterEnd:
    """An end in the gap after the last slice that sees it: how far it lies from that slice's
    plane and how far apart that plane and the next are (mm across the slices), and how far
    along its axis the needle may go on unseen beyond the end (mm)."""

    from_plane_mm: float
    planes_apart_mm: float
    unseen_along_mm: float


def gap_after_end(
    planes_mm: FloatArray, thickness_mm: float, end_mm: float, outward_rise: float
) -> GapAfterEnd | None:
    """Whether a needle's end at ``end_mm`` across the slices (along the slice normal, as the
    slice planes ``planes_mm``) lies where the needle fades out of the last slice that sees it
    into a gap before the next, and if so by how much (:class:`GapAfterEnd`).

    ``outward_rise`` is how far the needle moves across the slices per mm along its axis
    beyond the end.  Leaving a slice's profile, the needle's signal falls to half where it is
    half a slice thickness from the plane, whether it ends there or goes on into the gap, where
    no slice sees it until it comes within half a slice thickness of the next plane: its end
    may lie anywhere in that stretch, ``(next plane - end - thickness / 2) / |outward_rise|``
    along its axis.  None where the end lies deeper in its slice (within
    :data:`GAP_END_FRACTION` of a half thickness), moves towards its slice's plane, crosses
    the slices at a slope under :data:`GAP_END_MIN_RISE`, has no next slice beyond (the stack's
    end) or none a gap away, or could go on unseen for less than :data:`GAP_END_MIN_MM`."""
    found = _gap_beside_plane(planes_mm, thickness_mm, end_mm, outward_rise, leaving=True)
    if found is None:
        return None
    from_plane, apart = found
    unseen = (apart - from_plane - 0.5 * thickness_mm) / abs(outward_rise)
    if unseen < GAP_END_MIN_MM:
        return None
    return GapAfterEnd(from_plane, apart, float(unseen))


def _gap_beside_plane(
    planes_mm: FloatArray, thickness_mm: float, end_mm: float, outward_rise: float, leaving: bool
) -> tuple[float, float] | None:
    """For :func:`gap_after_end` (``leaving``) and :func:`gap_before_slice`: how far the end
    lies from its nearest plane and how far apart that plane and its neighbour on the gap's
    side are (mm across the slices), where the needle crosses the slices at a slope of at least
    :data:`GAP_END_MIN_RISE`, moves away from that plane beyond the end (``leaving``; else
    towards it), lies at least :data:`GAP_END_FRACTION` of a half thickness from it, and a gap
    (the planes further apart than a slice thickness) lies ahead of it (``leaving``) or behind
    it; else None."""
    if abs(outward_rise) < GAP_END_MIN_RISE or len(planes_mm) < 2:
        return None
    planes = np.sort(np.asarray(planes_mm, dtype=np.float64))
    k = int(np.argmin(np.abs(planes - end_mm)))
    offset = float(end_mm - planes[k])
    if (offset * outward_rise >= 0.0) != leaving:
        return None  # leaving a plane it should run into, or the other way round
    if abs(offset) < GAP_END_FRACTION * 0.5 * thickness_mm:
        return None  # deep inside its slice
    ahead = 1 if outward_rise > 0 else -1
    other = k + ahead if leaving else k - ahead
    if not 0 <= other < len(planes):
        return None
    apart = abs(float(planes[other] - planes[k]))
    if contiguous(apart, thickness_mm):
        return None  # no gap: the neighbouring slice sees the needle where this one does not
    return abs(offset), apart


@dataclass(frozen=True)
class GapBeforeSlice:
    """An end in the gap before the slice the needle runs into: how far it lies short of that
    slice's plane and how far apart that plane and the last one before it are (mm across the
    slices), and how far along its axis the needle may go on into that slice (mm)."""

    to_plane_mm: float
    planes_apart_mm: float
    unseen_along_mm: float


def gap_before_slice(
    planes_mm: FloatArray, thickness_mm: float, end_mm: float, outward_rise: float
) -> GapBeforeSlice | None:
    """Whether a needle's end at ``end_mm`` across the slices lies in a gap, at least
    :data:`GAP_END_FRACTION` of a half slice thickness short of the nearest plane, which the
    needle moves towards beyond the end (``outward_rise``, as for :func:`gap_after_end`), with
    a gap behind it (the planes before it further apart than a slice thickness), and if so by
    how much (:class:`GapBeforeSlice`).

    There the needle's signal is low whether it ends or runs on into that slice: the slice sees
    only its last part, at a fraction of what its plane sees, and the longitudinal profile
    falls to half in the gap (seed 7's random interface phantom 81, 1 mm slices 1.5 mm apart:
    the tip 0.57 mm short, 0.29 mm from the next plane).  Beyond that plane the slice would
    see the needle whole, so it may go on ``(plane - end) / |outward_rise|`` along its axis.
    None where that is under :data:`GAP_END_MIN_MM`, or under the conditions of
    :func:`gap_after_end`'s slope."""
    found = _gap_beside_plane(planes_mm, thickness_mm, end_mm, outward_rise, leaving=False)
    if found is None:
        return None
    to_plane, apart = found
    unseen = to_plane / abs(outward_rise)
    if unseen < GAP_END_MIN_MM:
        return None
    return GapBeforeSlice(to_plane, apart, float(unseen))


def seen_in_one_slice(box: MeasuringBox, weights: FloatArray) -> bool:
    """Whether the needle shows in one slice only (:func:`_in_one_slice`), from its
    ``weights`` (HU above background) over the voxels of the measuring ``box``."""
    k = box.voxels[:, 0] - int(box.lo[0])
    per_slice = np.bincount(k, weights=np.clip(weights, 0.0, None))
    return _in_one_slice(np.asarray(per_slice, dtype=np.float64))


def second_slice_fraction(box: MeasuringBox, weights: FloatArray) -> float:
    """The needle's signal in its next strongest slice as a fraction of its strongest slice's
    (0 when it shows in one slice only).  The sums are signed, so the tube's noise averages out
    instead of adding up."""
    k = box.voxels[:, 0] - int(box.lo[0])
    ranked = np.sort(np.bincount(k, weights=weights))[::-1]
    if ranked.size < 2 or ranked[0] <= 0:
        return 0.0
    return float(max(float(ranked[1]), 0.0) / float(ranked[0]))


#: a needle along a pixel axis of pixels at least UNRESOLVED_MIN_ROOM_MM wider than the needle
#: on each side (the tip's 0.5 mm target: less room moves it less), that stays within one
#: pixel's drift across them over its length, is not resolved across the pixels where its two
#: neighbouring pixel columns together hold less than UNRESOLVED_MAX_NEIGHBOURS of its central
#: column's signal (see :func:`neighbour_column_share`)
UNRESOLVED_MIN_ROOM_MM = 0.5
UNRESOLVED_MAX_NEIGHBOURS = 0.5
#: pixels at least COARSE_END_MIN_RATIO times as wide as the needle place its ends along it only
#: to about COARSE_END_PIXELS of a pixel: a pixel holding an end is mostly what lies around the
#: needle, and where the needle's signal falls to half there moves with what that is (fat, gas,
#: bone).  On the 3 mm pelvis of ``../shared/realct`` (``benchmarks/realbg.py --random``, 172 ends
#: of 88 scans): 20 G needles (3.3 times narrower than the pixels) 90 % within 0.73 mm, the
#: worst 1.15 mm; 18 G (2.4 times) the worst 1.23 mm, an end in a gas pocket; 16 G (1.8 times)
#: all within 0.44 mm.  For a needle within COARSE_END_MAX_ELEVATION_DEG of the image plane,
#: whose ends the pixels, not the slices, resolve.
COARSE_END_MIN_RATIO = 2.0
COARSE_END_PIXELS = 0.45
COARSE_END_MAX_ELEVATION_DEG = 30.0


def neighbour_column_share(
    volume: CTVolume,
    box: MeasuringBox,
    weights: FloatArray,
    axis_mm: tuple[FloatArray, FloatArray],
    along_columns: bool,
) -> float:
    """The needle's signal in the two pixel columns beside the one its axis runs in, as a
    fraction of that column's (rows for a needle along the rows); NaN where that column holds
    none.  ``axis_mm``: a point of the axis and its unit direction (LPS mm); ``weights``: the
    needle's HU above background over the voxels of ``box``.  The sums are signed, so the
    noise averages out.

    A pixel integrates what lies in it: a needle narrower than the pixel that lies wholly within
    one column gives the same image wherever it lies in it, and one that just crosses into the
    next gives a centroid pulled towards the column's centre (by up to 0.6 mm on 3 mm pixels).
    Its neighbours then hold little of its signal: only a blur's tail, or the part that crosses
    over.  A needle that the pixels resolve (a point spread at least about half a pixel wide)
    has half or more of the central column's signal beside it.
    """
    across = 2 if along_columns else 1
    point, direction = axis_mm
    t = (box.points_mm - point) @ direction
    axis_index = volume.patient_to_voxel(point + np.outer(t, direction))[:, across]
    offset = box.voxels[:, across] - np.floor(axis_index + 0.5).astype(np.int64)
    central = float(weights[offset == 0].sum())
    if central <= 0:
        return float("nan")
    return float(weights[np.abs(offset) == 1].sum()) / central


def gapped_slice_planes(
    volume: CTVolume, settings: DetectorSettings = DEFAULT_SETTINGS
) -> FloatArray | None:
    """The slice planes' positions along the normal when the needle's depth across the slices
    is to be fitted through a model of the slice profile (:func:`profile_line`), else None.

    That is for an axial stack (no gantry tilt) of slices at least ``SSP_MODEL_MIN_THICKNESS_MM``
    thick that sample a needle so coarsely that the across-slice centroid is off by a tenth of
    the spacing or more for a Gaussian profile of the nominal thickness (the needle's own width
    added, :func:`effective_fwhm`): in practice 5 mm slices with gaps between them (spacing
    >= ~1.2 x thickness).  Everywhere else the centroid line (model-free) is kept: contiguous
    and overlapping slices bias the centroid by a few hundredths of the spacing only, and on
    gapped 2.5-3 mm slices and gantry-tilted stacks the model makes the depth no better (there
    the needle's own width and a clipped top weigh more on the profile's shape than the model
    assumes).  Always None when ``settings.ssp_model`` is off.
    """
    if not settings.ssp_model or volume.n_slices < 3 or not volume.uniform_spacing:
        return None
    if (volume.slice_thickness_mm or 0.0) < SSP_MODEL_MIN_THICKNESS_MM:
        return None
    if abs(float(volume.slice_normal[2])) < np.cos(np.radians(0.5)):
        return None
    planes = np.asarray(volume.slice_origins_mm @ volume.slice_normal, dtype=np.float64)
    if _gaussian_centroid_bias(planes, volume.slice_thickness_mm) < SSP_MODEL_MIN_BIAS:
        return None
    return planes


def _gaussian_centroid_bias(
    planes: FloatArray, thickness_mm: float | None, needle_diameter_mm: float = NEEDLE_WIDTH_MM
) -> float:
    """The largest slice-phase bias, in spacings, of the across-slice centroid of a needle
    sampled by slice planes at ``planes`` (evenly spaced, along the normal) with a Gaussian
    profile of the nominal thickness, the needle's width added (:func:`effective_fwhm`)."""
    spacing = abs(float(planes[-1] - planes[0])) / (len(planes) - 1)
    fwhm = effective_fwhm(float(thickness_mm or spacing), needle_diameter_mm)
    # the centroid of a needle at depths over one spacing in the middle of the stack
    zeta = planes[len(planes) // 2] + np.linspace(0.0, spacing, 64) * np.sign(
        planes[-1] - planes[0]
    )
    prof = _profile(zeta[:, None] - planes[None, :], fwhm, SSP_MODEL_SHAPE)
    centroid = (prof @ planes) / np.maximum(prof.sum(axis=1), 1e-300)
    return float(np.max(np.abs(centroid - zeta))) / spacing


class PlaneGrid(NamedTuple):
    """The slice planes along the normal: ``ζ = plane_0 + k step``, and the largest slice-phase
    bias of a Gaussian profile of the nominal thickness sampled by them (mm)."""

    plane_0: float
    step: float
    gaussian_bias_mm: float


def slice_plane_grid(
    volume: CTVolume, needle_diameter_mm: float = NEEDLE_WIDTH_MM
) -> PlaneGrid | None:
    """The slice planes of a stack of at least 3 evenly spaced slices (gantry-tilted or not)
    whose sampling could bias the centroid of a needle of ``needle_diameter_mm`` by
    ``PHASE_MIN_GAUSSIAN_BIAS`` spacings or more (for a Gaussian profile of the nominal
    thickness, :func:`_gaussian_centroid_bias`), else None: on overlapping slices and on
    contiguous ones under 1 mm the bias is a few thousandths of a millimetre (for a 1 mm needle
    0.002 mm on 1 mm slices every 0.8 mm, 0.003 mm on 0.625 mm contiguous ones), and a harmonic
    would only fit noise there.  On contiguous slices of 1, 1.25 and 2.5 mm it is 0.025, 0.045
    and 0.14 mm for a 1 mm needle, less for a wider one."""
    if volume.n_slices < 3 or not volume.uniform_spacing:
        return None
    zeta = np.asarray(volume.slice_origins_mm @ volume.slice_normal, dtype=np.float64)
    step = float(zeta[-1] - zeta[0]) / (volume.n_slices - 1)
    if abs(step) < 1e-6:
        return None
    bias = _gaussian_centroid_bias(zeta, volume.slice_thickness_mm, needle_diameter_mm)
    if bias < PHASE_MIN_GAUSSIAN_BIAS:
        return None
    return PlaneGrid(float(zeta[0]), step, bias * abs(step))


def phase_tilt_bound_deg(
    grid: PlaneGrid | None,
    rise_mm: float,
    length_mm: float,
    fitted: bool,
    min_rise_spacings: float = TILT_MAX_RISE,
) -> float | None:
    """How far the slice-phase bias could tilt a needle across the slices when its line was
    fitted without it, or None where that is not at stake.

    At stake on evenly spaced stacks whose sampling can bias the centroid (``grid``, from
    :func:`slice_plane_grid`; None where it cannot, or where the profile model gives the line) for a
    needle that rises (``rise_mm`` across the slices) through part of a spacing,
    ``TILT_MAX_RISE`` to ``PHASE_WARN_MAX_RISE`` spacings over its length (along the slices the
    bias is the same in every section and cannot tilt it; across many spacings it averages
    out), when the bias was not fitted (``fitted``).  A bias
    within ``±B`` along a needle of length ``L`` moves a least-squares line's slope by at most
    ``3B / L`` (the bias ``+B`` on one half, ``-B`` on the other); ``B`` is taken for a
    Gaussian profile of the nominal thickness (:func:`_gaussian_centroid_bias`), the worst of the
    usual profiles (a triangular one at contiguous spacing has none).  Reported only from
    ``PHASE_WARN_MIN_DEG`` up.

    ``min_rise_spacings`` is 0 on gapped thick stacks where the slice-profile model did not
    give the line: there a needle near a slice plane is seen by that slice alone, whose
    centroid stays at the plane whatever the needle's depth within about ``B`` of it, so a rise
    of up to ``2B`` can hide entirely and a needle measured level may not be.
    """
    if grid is None or fitted or length_mm <= 0:
        return None
    spacing = abs(grid.step)
    if not min_rise_spacings * spacing <= rise_mm <= PHASE_WARN_MAX_RISE * spacing:
        return None
    bound = math.degrees(3.0 * grid.gaussian_bias_mm / length_mm)
    return bound if bound >= PHASE_WARN_MIN_DEG else None


def phase_corrected_line(
    t: FloatArray,
    u: FloatArray,
    w: FloatArray,
    zeta_at_0: float,
    dzeta_dt: float,
    e1_n: float,
    plane_0: float,
    step: float,
    harmonics: int = PHASE_HARMONICS,
) -> FloatArray | None:
    """The across-slice line ``u = α + β t`` through the sections' centroids ``u`` (at ``t``,
    weights ``w``) with their slice-phase bias fitted alongside, or None to keep the plain line.

    The centroid of a symmetric slice profile sampled by the slices is off by an odd periodic
    function of where the needle sits between two slice planes, its phase ``φ``
    (:func:`needlect.calibrate.slice_phase_correction` fits the same bias across a sweep).  On
    Gaussian profiles at contiguous spacing it is 0.13 mm at most on 2.5 mm slices and 0.3 mm
    on 5 mm ones; on triangular ones it vanishes.  Along a needle that crosses slice planes the
    phase changes, so the bias bends the centroids and the plain line fit turns it into tilt:
    0.38° on a 48 mm needle rising 1.8 mm through 2.5 mm Gaussian slices.  Here the line is
    fitted with ``Σ_m b_m sin(2π m φ(t))``, the phase taken from the corrected line itself (the
    needle's depth ``ζ = zeta_at_0 + dzeta_dt t + e1_n u`` against the planes ``plane_0 + k
    step``; a fixed-point iteration, as in the sweep).

    Over part of a period the harmonic looks much like a slope, and with a CT's noise the fit
    can trade one for the other.  So it is used only when the phases spread (the harmonic's
    standard deviation over the sections at least ``PHASE_MIN_SPREAD``), the design is
    conditioned (``PHASE_MAX_COND``), the harmonic is significant (F test, p <
    ``PHASE_MAX_P``: the sections' residuals are not independent, hence the strict level) and
    plausible (at most ``PHASE_MAX_BIAS`` spacings), and the slope's standard error with it
    stays below ``PHASE_MAX_SLOPE_SE_DEG``.  A needle at one depth (constant phase) never
    qualifies: its bias is a constant offset, which the sweep fit removes.
    """
    design = np.stack([np.ones_like(t), t], axis=1)
    line = weighted_lstsq(design, u, w)
    sol = line.copy()
    full = design
    for _ in range(30):
        zeta = zeta_at_0 + dzeta_dt * t + e1_n * (sol[0] + sol[1] * t)
        phase = np.mod((zeta - plane_0) / step, 1.0)
        sines = np.stack([np.sin(2.0 * np.pi * (m + 1) * phase) for m in range(harmonics)], 1)
        full = np.column_stack([design, sines])
        new = weighted_lstsq(full, u, w)
        moved = float(np.max(np.abs(new[:2] - sol[:2])))
        sol = new
        if moved < 1e-9:
            break
    sines = full[:, 2:]
    dof = len(t) - 2 - harmonics
    if sines.shape[1] == 0 or dof < 3 or float(np.std(sines[:, 0])) < PHASE_MIN_SPREAD:
        return None
    if np.linalg.cond(full / np.maximum(np.abs(full).max(axis=0), 1e-12)) > PHASE_MAX_COND:
        return None
    if float(np.max(np.abs(sol[2:]))) > PHASE_MAX_BIAS * abs(step):
        return None
    wn = w / w.mean()
    ss_line = float(np.sum(wn * (u - design @ line) ** 2))
    ss_full = float(np.sum(wn * (u - full @ sol) ** 2))
    if ss_full <= 0.0:
        return None
    f_stat = ((ss_line - ss_full) / harmonics) / (ss_full / dof)
    if f_sf(max(f_stat, 0.0), harmonics, dof) >= PHASE_MAX_P:
        return None
    cov = (ss_full / dof) * np.linalg.inv((full * wn[:, None]).T @ full)
    if math.degrees(math.sqrt(max(float(cov[1, 1]), 0.0))) > PHASE_MAX_SLOPE_SE_DEG:
        return None
    return np.asarray(sol[:2], dtype=np.float64)


def effective_fwhm(thickness_mm: float, needle_diameter_mm: float = NEEDLE_WIDTH_MM) -> float:
    """The FWHM of a needle's profile across the slices: the nominal slice thickness (DICOM's
    SliceThickness is the FWHM of the slice sensitivity profile) widened in quadrature by the
    needle's own width across.  A disk of diameter ``D`` spreads its chords with the variance
    ``D² / 16`` along any line, as a Gaussian of FWHM ``FWHM_PER_SIGMA · D / 4`` (0.59 D) does.
    A Gaussian of that variance stands for the disk well at the slices' lowest frequencies, and
    overstates the bias where the spacing nears the disk's first spectral zero (``D`` about 1.2
    spacings: an 18 G needle on 1 mm slices, whose bias is 0.005 mm, not 0.014)."""
    return float(np.hypot(thickness_mm, FWHM_PER_SIGMA * needle_diameter_mm / 4.0))


def _profile(x: FloatArray, fwhm: float | FloatArray, shape: float) -> FloatArray:
    """A symmetric slice profile, 1 at 0 and 1/2 at ``+-fwhm / 2``: the generalised Gaussian
    ``exp(-ln2 |2x / fwhm|^shape)`` (``shape`` 2: a Gaussian)."""
    return np.asarray(np.exp(-np.log(2.0) * np.abs(2.0 * x / fwhm) ** shape), dtype=np.float64)


def profile_line(
    t: FloatArray,
    cells: FloatArray,
    planes: FloatArray,
    fwhm: float | FloatArray,
    start: tuple[float, float],
    shape: float = 2.0,
) -> tuple[float, float] | None:
    """The needle's line ``ζ = α + β t`` (ζ along the slice normal, t along the needle) from
    its signal in each section and slice, ``cells[j, k]`` (section ``j`` at ``t[j]``, the slice
    at ``planes[k]``), or None when it cannot be fitted.

    Across gapped slices the centroid of a section is a biased measure of the needle's depth:
    it moves up to twice as fast as the needle near the midpoint between two planes and hardly
    at all near a plane, so a needle that rises through part of a spacing looks up to twice as
    steep (3 degrees out of the plane measured as 4.5), and it collects the noise of the empty
    slices around the needle with a long lever.  Symmetry alone cannot tell the slope from that
    bias when the needle rises by less than a spacing.  Here the signal is modelled instead:
    the needle's signal in section ``j`` and slice ``k`` is ``A(t_j) P(α + β t_j - ζ_k)``, with
    ``A`` linear along the needle and ``P`` the slice profile, of FWHM ``fwhm`` and the given
    ``shape`` (:func:`_profile`).  ``(α, β)`` are fitted by Gauss-Newton from ``start`` (the
    centroid line), ``A`` by linear least squares at every step.

    The profile's shape cannot be told from the data (the fits of a triangle, a Gaussian and a
    flat-topped profile differ by a thousandth in their residuals), but it sets the slope, so it
    is an assumption: a Gaussian.  Where the true profile is a triangle of the same FWHM, the
    out-of-plane rise comes out about 20 % too small; the centroid line has it 50-100 % too big.
    """
    if t.size < 8 or cells.shape[1] < 2:
        return None
    # the depth is in the ratio of the needle's signal between slices: it must show in two
    if _in_one_slice(np.clip(cells, 0.0, None).sum(axis=0)):
        return None
    scale = float(np.max(np.abs(cells)))
    if scale <= 0:
        return None
    y = cells / scale
    tn = (t - t.mean()) / max(float(np.ptp(t)), 1e-6)

    # one FWHM: the profile's scale is A's; a FWHM per slice (a stack in parts of different
    # thickness): each slice's profile has unit area, as a slice's response does
    widths = np.asarray(fwhm, dtype=np.float64)
    area = 1.0 if widths.ndim == 0 else float(widths.mean()) / widths[None, :]

    def residual(coef: FloatArray) -> FloatArray:
        x = (coef[0] + coef[1] * t)[:, None] - planes[None, :]
        prof = _profile(x, widths if widths.ndim == 0 else widths[None, :], shape) * area
        basis = np.stack([prof, prof * tn[:, None]], axis=2).reshape(-1, 2)
        a, *_ = np.linalg.lstsq(basis, y.ravel(), rcond=None)
        return np.asarray((y - (a[0] + a[1] * tn)[:, None] * prof).ravel(), dtype=np.float64)

    coef = np.array(start, dtype=np.float64)
    r = residual(coef)
    h = (1e-3, 1e-5)
    for _ in range(20):
        jac = np.stack([(residual(coef + np.eye(2)[i] * h[i]) - r) / h[i] for i in range(2)], 1)
        step, *_ = np.linalg.lstsq(jac, -r, rcond=None)
        step = np.clip(step, [-1.0, -0.02], [1.0, 0.02])  # mm, and about a degree
        for _halving in range(2):
            r_trial = residual(coef + step)
            if float(r_trial @ r_trial) <= float(r @ r):
                break
            step = 0.5 * step
        else:
            break
        coef, r = coef + step, r_trial
        if abs(float(step[0])) + 50.0 * abs(float(step[1])) < 1e-6:
            break
    if not np.all(np.isfinite(coef)):
        return None
    # a needle at one depth (the offset sweep's) keeps the centroid line: its depth is the
    # model-free first moment, whose slice-phase bias the sweep fit removes
    spacing = float(np.median(np.abs(np.diff(planes))))
    if abs(float(coef[1])) * float(np.ptp(t)) < SSP_MODEL_MIN_RISE * spacing:
        return None
    return float(coef[0]), float(coef[1])
