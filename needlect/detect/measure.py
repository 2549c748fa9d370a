"""One scan measured (:func:`measure_needle`): the steps of :mod:`needlect.detect` in order, their
warnings (worded in :mod:`needlect.detect.scan_warnings`), and the result
(:class:`NeedleMeasurement`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from needlect.detect.axis import (
    SSP_HALF_WIDTHS,
    AxisFit,
    pixels_as_wide_as_needle,
    refine_axis,
    saturation_level,
)
from needlect.detect.box import MeasuringBox, measuring_box
from needlect.detect.candidates import Candidate, core_line, without_spread_ends
from needlect.detect.choice import choose_needle, find_needle_near_binned
from needlect.detect.common import ExcessArray, FloatArray, contiguous, median
from needlect.detect.ends import end_surroundings_hu
from needlect.detect.excess import thin_structure_excess
from needlect.detect.extent import (
    END_INSIDE_MM,
    END_STEP_MM,
    PRESENT_FRACTION,
    RESUME_FRACTION,
    Extent,
    needle_extent,
    section_excess,
    signal_end_mm,
)
from needlect.detect.measurement import NeedleMeasurement
from needlect.detect.sampling import (
    TILT_MAX_RISE,
    PlaneGrid,
    gapped_slice_planes,
    slice_plane_grid,
)
from needlect.detect.scan_warnings import (
    bow_warnings,
    coarse_end_warnings,
    edge_warnings,
    gap_end_warnings,
    grid_pull_warnings,
    pixel_grid_place,
    sampling_warnings,
    shoulder_warnings,
    unresolved_warnings,
)
from needlect.detect.settings import DEFAULT_SETTINGS, DetectorSettings
from needlect.detect.slices import SliceSignal, needle_slice_signals, slice_plane_z, slice_rule
from needlect.errors import NeedleNotFoundError
from needlect.volume import CTVolume

#: the axis and the ends are fitted again over the needle's followed extent where it reaches
#: further than this (mm) beyond an end fitted from the thresholded part
EXTENT_REFIT_MM = 1.5
#: an end fitted from the longitudinal profile more than this (mm) inside where the needle's
#: signal on its axis ends (:func:`needlect.detect.extent.signal_end_mm`) is moved there
END_AGREE_MM = 1.0
#: ... for a needle along the slices: the sine of its angle to them below this; a needle across
#: them is checked on its axis alone, and its end is moved only where the stretch it adds
#: carries at least END_MOVE_FRACTION of the needle's plateau
END_CHECK_MAX_SLOPE = 0.1
END_MOVE_FRACTION = 0.5
#: an end fitted from the longitudinal profile beyond where the needle's signal on its axis
#: falls to half is moved back there where the stretch between carries under
#: END_GONE_FRACTION of the needle's plateau (the needle is gone from it) and END_HELD_MM
#: inside it carry half of it (:func:`_signal_end_inside`)
END_GONE_FRACTION = 0.25
END_HELD_MM = 2.0
#: ... and where the background beside the needle rises over that stretch by this much (HU)
#: above what it is inside: bone (a thick tilted slice's smear of a needle past its end, in
#: soft tissue, stands at a fifth of its plateau there too)
END_BONE_RISE_HU = 300.0
#: an end is moved back to where the needle's brightest value falls (:func:`_end_where_dimmed`)
#: where past there it keeps its excess only because the background beside it fell, at a
#: brightest value under this share of the needle's (metal in the air stays as bright; bone
#: that stands out of the air does not)
FALL_PEAK_FRACTION = 0.5
#: ... over a stretch longer than this (mm): the needle's own end, its partial-volume edge,
#: keeps its brightest value under that share for up to 1.3 mm (a root in the air above a
#: skull on 2.5 mm slices tilted 16.5°, where the brightest value inside is the skull's clip
#: and in the air the needle's own, a third lower); bone past a tip runs on for 3 mm or more
DIMMED_MIN_STRETCH_MM = 2.0
#: the fitted axis has turned off the needle where the needle followed along the thresholded
#: voxels' line reaches this much (mm) further than along the fitted axis
AXIS_WALK_OFF_MM = 5.0
#: ... which is followed only where the two lines part by more than this (mm) over the needle
AXIS_SAME_LINE_MM = 0.5
#: ... and is warned of where it is turned more than this (deg) from that line
AXIS_TURN_WARN_DEG = 1.5
#: Not metal: what a metal needle stands above soft tissue at the least (HU), for an 18 G needle
#: in 5 mm slices midway between two slice planes (a margin below where the phantom's 18 G
#: needle peaks there); :func:`expected_metal_excess_hu` scales it to other gauges and slices.
#: An object that stands less than NOT_METAL_FRACTION of that above its surroundings is refused,
#: one that stands less than WEAK_METAL_FRACTION of it is measured and warned of (a metal
#: artefact reduction lowers a needle's HU; so does a phantom's needle of too little density).
METAL_EXCESS_5MM_HU = 1400.0
#: the width a needle's image adds to its diameter in the image plane (mm): the scanner's blur
METAL_SPREAD_MM = 1.0
SOFT_TISSUE_HU = 40.0
NOT_METAL_FRACTION = 0.15
WEAK_METAL_FRACTION = 0.3


@dataclass(frozen=True)
class _Found:
    """The needle found in a scan: the thin-structure excess searched, the needle-like candidate,
    the excess level it was found at, the whole needle it belongs to (on its core's line, without
    what it touches at its ends: :func:`_needle_line`), that whole with what it touches
    (``thresholded``: all of its thresholded voxels, whose line the fitted axis is checked
    against), and what the choice says (another needle-like object set aside by the ideal
    direction)."""

    excess: ExcessArray
    cand: Candidate
    level: float
    whole: Candidate
    thresholded: Candidate
    notes: tuple[str, ...] = ()


@dataclass(frozen=True)
class _FittedAxis:
    """The needle's axis fitted in its measuring box, and the needle followed along it.

    ``clip_top_hu`` is the scanner's clip read in the box (None: unclipped); ``planes`` the
    gapped stack's slice planes where the slice-profile model applies, else None, and
    ``plane_grid`` the slice planes' grid where the slice-phase bias is fitted instead;
    ``extent`` is the needle followed along the fitted axis, ``coarse`` along the thresholded
    voxels' own line (``extent`` itself where the two lines stay within the needle's core of
    each other)."""

    box: MeasuringBox
    clip_top_hu: float | None
    planes: FloatArray | None
    plane_grid: PlaneGrid | None
    fit: AxisFit
    extent: Extent
    coarse: Extent


@dataclass(frozen=True)
class _Ends:
    """The needle's ends, its direction root->tip and how the tip was told from the root."""

    root: FloatArray
    tip: FloatArray
    direction: FloatArray
    decided: str


def _find_needle(
    volume: CTVolume,
    margin_mm: float,
    settings: DetectorSettings,
    ideal_direction: FloatArray | None = None,
    ideal_within_deg: float | None = None,
    needle_diameter_mm: float = 1.27,
) -> _Found:
    """Finds the needle: on the copy binned 2x2 first where the settings allow it, else (or
    where that finds none) in the whole volume at full resolution; ``ideal_direction`` (with
    ``ideal_within_deg``) tells two needle-like objects apart where it can, and what is not
    metal for a needle of ``needle_diameter_mm`` does not compete
    (:func:`needlect.detect.choice.choose_needle`)."""
    notes: list[str] = []
    found = (
        find_needle_near_binned(
            volume,
            margin_mm,
            needle_diameter_mm=needle_diameter_mm,
            ideal_direction=ideal_direction,
            ideal_within_deg=ideal_within_deg,
            notes=notes,
        )
        if settings.binned_search
        else None
    )
    if found is None:
        notes.clear()
        excess = thin_structure_excess(volume)
        cand, level, whole = choose_needle(
            volume,
            excess,
            needle_diameter_mm=needle_diameter_mm,
            ideal_direction=ideal_direction,
            ideal_within_deg=ideal_within_deg,
            notes=notes,
        )
    else:
        excess, cand, level, whole = found
    thresholded = core_line(volume, whole)
    needle = without_spread_ends(volume, excess, thresholded)
    return _Found(excess, cand, level, needle, thresholded, tuple(notes))


def _fit_axis(
    volume: CTVolume,
    found: _Found,
    margin_mm: float,
    settings: DetectorSettings,
    needle_diameter_mm: float = 1.27,
) -> _FittedAxis:
    """Fits the needle's axis in its measuring box and follows the needle along it; where the
    fitted ends stop short of the needle's whole extent (an interface the thresholded part or
    the profile stopped at), or the fitted axis has turned off the needle, fits the axis and the
    ends again over the whole needle."""
    whole = found.whole
    box = measuring_box(volume, found.excess, whole, margin_mm)
    clip_top = saturation_level(box.hu, box.voxels, volume.pixel_spacing_mm)
    planes = gapped_slice_planes(volume, settings)
    # the slice-phase bias along the needle is fitted (and, where it cannot be, bounded) where
    # the profile model does not give the line
    plane_grid = slice_plane_grid(volume, needle_diameter_mm) if planes is None else None

    def refit(box: MeasuringBox, extent_mm: tuple[FloatArray, FloatArray] | None) -> AxisFit:
        return refine_axis(
            volume,
            box,
            whole.centre_mm,
            whole.axis,
            whole.points_mm,
            clip_top_hu=clip_top,
            planes=planes,
            grid=plane_grid,
            extent_mm=extent_mm,
            settings=settings,
            needle_diameter_mm=needle_diameter_mm,
        )

    fit = refit(box, None)
    extent = needle_extent(volume, fit.point, fit.direction, (fit.t_lo, fit.t_hi))
    # ... and along the thresholded voxels' own line: a fitted axis turned off the needle (the
    # slice-profile model of a gapped stack can turn it by degrees) follows it less far
    # (not where the two lines stay within the needle's core of each other along it: they then
    # follow the same needle, as far)
    t_whole = (whole.points_mm - whole.centre_mm) @ whole.axis
    turned_mm = float(np.linalg.norm(np.cross(fit.direction, whole.axis))) * (
        float(np.max(np.abs(t_whole))) + extent.length_mm
    )
    coarse = extent
    if turned_mm > AXIS_SAME_LINE_MM:
        coarse = needle_extent(
            volume, whole.centre_mm, whole.axis, (float(t_whole.min()), float(t_whole.max()))
        )
    ends_mm: tuple[FloatArray, FloatArray] | None = None
    if coarse.length_mm > extent.length_mm + AXIS_WALK_OFF_MM:
        ends_mm = (
            whole.centre_mm + coarse.t_lo_mm * whole.axis,
            whole.centre_mm + coarse.t_hi_mm * whole.axis,
        )
    elif extent.t_lo_mm < fit.t_lo - EXTENT_REFIT_MM or extent.t_hi_mm > fit.t_hi + EXTENT_REFIT_MM:
        ends_mm = (
            fit.point + extent.t_lo_mm * fit.direction,
            fit.point + extent.t_hi_mm * fit.direction,
        )
    if ends_mm is not None:
        box = measuring_box(volume, found.excess, whole, margin_mm, np.stack(ends_mm))
        fit = refit(box, ends_mm)
        extent = needle_extent(volume, fit.point, fit.direction, (fit.t_lo, fit.t_hi))
    return _FittedAxis(box, clip_top, planes, plane_grid, fit, extent, coarse)


def _axis_turn_warnings(axis: _FittedAxis, thresholded: Candidate) -> list[str]:
    """Warns where the fitted axis follows the needle less far than the thresholded voxels'
    line does, or is turned from that line (``thresholded``'s axis: with what the needle touches
    at its ends) by more than ``AXIS_TURN_WARN_DEG``.  Across the junction of a stack in parts
    (the axis from each slice's profile, :func:`needlect.detect.axis.refine_axis`) the
    thresholded line is turned by the two parts' sampling as well, and the warning says so."""
    fit, extent, coarse = axis.fit, axis.extent, axis.coarse
    turn = math.degrees(math.acos(min(1.0, abs(float(fit.direction @ thresholded.axis)))))
    if coarse.length_mm > extent.length_mm + AXIS_WALK_OFF_MM:
        return [
            f"the fitted axis follows the needle over {extent.length_mm:.0f} mm of the "
            f"{coarse.length_mm:.0f} mm that its thresholded voxels' line shows, turned "
            f"{turn:.1f}° from that line: its direction, root and tip are not trustworthy"
        ]
    if turn <= AXIS_TURN_WARN_DEG:
        return []
    parts = axis.fit.parts_mm
    if parts is not None:
        return [
            f"the fitted axis is turned {turn:.1f}° from the line of the needle's thresholded "
            f"voxels, which the stack's {parts[0]:g} mm and {parts[1]:g} mm slices, sampling "
            "the needle together where it passes from one part into the other, turn by "
            "degrees: the axis is fitted there with each slice's own profile (a Gaussian of "
            "its thickness), and its direction and the ends' place across it may be off by as "
            "much where the slices' profile is not Gaussian"
        ]
    return [
        f"the fitted axis is turned {turn:.1f}° from the line of the needle's thresholded "
        "voxels (which is good to a few tenths of a degree): its direction and the ends' "
        "place across it may be off by as much"
    ]


def _ends_on_signal(
    volume: CTVolume, fit: AxisFit, extent: Extent, needle_diameter_mm: float
) -> tuple[list[float], list[tuple[int, float]]]:
    """The ends along the fitted axis (``t`` from ``fit.point``, low end first), each moved to
    where the needle's own signal on the axis ends where that lies more than
    ``END_AGREE_MM`` beyond it, or inside it with none of the needle's signal between
    (:func:`_signal_end_inside`), and then back to where the needle's brightest value falls
    where only a fall of the background beside it keeps its excess past there
    (:func:`_end_where_dimmed`); and the ends moved (side -1 or +1, by how much: outwards
    positive, back inside negative)."""
    # the longitudinal profile sums the needle's section over a planar background, which a bone
    # surface or an edge that touches the needle near its end bends, and the profile then falls
    # short of the end
    t_ends = [fit.t_lo, fit.t_hi]
    fitted = (fit.t_lo, fit.t_hi)
    followed = (extent.t_lo_mm, extent.t_hi_mm)
    moved: list[tuple[int, float]] = []
    # for a needle across the slices on its axis alone (the sections reach no further across it
    # towards the slice normal than its core): the slab of the slices a section reaches sees a
    # needle that crosses them obliquely beyond its end, and the signal's end would lie beyond
    # the needle's
    along_slices = abs(float(fit.direction @ volume.slice_normal)) < END_CHECK_MAX_SLOPE
    through = None if along_slices else 1.0 + float(max(volume.pixel_spacing_mm))
    for i, (side, at_edge) in enumerate(((-1, extent.lo_at_edge), (1, extent.hi_at_edge))):
        if at_edge:
            continue
        # near the followed end where that reaches further than the fitted one, else near this
        start = followed[i] if side * (followed[i] - t_ends[i]) > END_AGREE_MM else t_ends[i]
        on_signal = signal_end_mm(volume, fit.point, fit.direction, start, side, through_mm=through)
        if on_signal is not None:
            on_signal -= side * fit.end_clip_shift_mm[i]  # a clipped core ends past the needle
        if on_signal is not None and through is not None:
            # across the slices, the added stretch must carry the needle's signal: a thick
            # slice's smear of the needle beyond its end stands at a third of its plateau
            added = np.linspace(t_ends[i], on_signal, 9)[1:-1]
            _, added_hu, _ = section_excess(
                volume, fit.point, fit.direction, added, through_mm=through
            )
            if float(np.median(added_hu)) < END_MOVE_FRACTION * extent.plateau_hu:
                on_signal = None
        if on_signal is not None and side * (on_signal - t_ends[i]) > END_AGREE_MM:
            moved.append((side, side * (on_signal - t_ends[i])))
            t_ends[i] = on_signal
        else:
            back = _signal_end_inside(volume, fit, t_ends[i], side, extent.plateau_hu, through)
            if back is not None:
                back -= side * fit.end_clip_shift_mm[i]
                if side * (t_ends[i] - back) > END_AGREE_MM:
                    moved.append((side, -side * (t_ends[i] - back)))
                    t_ends[i] = back
        dimmed = _end_where_dimmed(
            volume, fit, t_ends[i], side, (extent.plateau_hu, needle_diameter_mm)
        )
        if dimmed is not None:  # one move, from the fitted end
            moved = [(s, by) for s, by in moved if s != side]
            moved.append((side, side * (dimmed - fitted[i])))
            t_ends[i] = dimmed
    return t_ends, moved


def _end_where_dimmed(
    volume: CTVolume,
    fit: AxisFit,
    t_end_mm: float,
    side: int,
    plateau_diameter: tuple[float, float],
) -> float | None:
    """Where the needle's brightest value on the fitted axis falls, inside the end at
    ``t_end_mm`` (``side`` as for :func:`~needlect.detect.extent.signal_end_mm`), where the
    stretch from there to the end (more than ``DIMMED_MIN_STRETCH_MM``) keeps the needle's
    excess only because the background beside it fell (by ``RESUME_FRACTION`` of the needle's
    plateau, the first of ``plateau_diameter``: into the air), while its brightest value stays
    under ``FALL_PEAK_FRACTION`` of the needle's (its median 10-14 mm inside the end); else
    None.

    A thin bone plate past a tip in a skull phantom's bone (air inside the skull) stands out of
    the air as much as the needle out of the bone, and the thresholded needle and the
    longitudinal profile run on along it; metal in the air stays as bright as in the bone.
    Only on stacks without gaps (across a gap the needle's brightest value falls between the
    slices, not beyond its end), and where the pixels are finer than the needle (of
    ``plateau_diameter``'s diameter; on pixels as wide its brightest value changes with its
    place in its pixel column)."""
    plateau_hu, diameter_mm = plateau_diameter
    pixel_mm = float(max(volume.pixel_spacing_mm))
    if (
        plateau_hu <= 0
        or not _without_gaps(volume)
        or pixels_as_wide_as_needle(pixel_mm, diameter_mm)
    ):
        return None
    offsets = np.arange(0.0, END_INSIDE_MM + 6.0 + 1e-9, END_STEP_MM)
    t = t_end_mm - side * offsets
    ref = offsets >= END_INSIDE_MM + 2.0
    # at most ends the brightest value is back within the shortest stretch: sampled first with
    # the reference alone (each section is sampled on its own, so the same numbers), the
    # other sections only where it is not
    near = offsets <= DIMMED_MIN_STRETCH_MM
    first = near | ref
    peak, excess = np.empty(len(t)), np.empty(len(t))
    for sampled in (first, ~first):
        peak[sampled], excess[sampled], whole = section_excess(
            volume, fit.point, fit.direction, t[sampled]
        )
        if not whole.all():
            return None
        if sampled is first:
            bright = median(peak[ref])
            if np.any(peak[near] >= FALL_PEAK_FRACTION * bright):
                return None
    held = np.flatnonzero(peak >= FALL_PEAK_FRACTION * bright)
    if held.size == 0:
        return None
    k = int(held[0])
    stretch = slice(0, k)
    fell = median((peak - excess)[ref]) - median((peak - excess)[stretch])
    if (
        fell < RESUME_FRACTION * plateau_hu
        or median(excess[stretch]) < PRESENT_FRACTION * plateau_hu
    ):
        return None
    # the needle's end: where its brightest value falls midway to the stretch's
    mid = 0.5 * (bright + median(peak[stretch]))
    above = np.flatnonzero(peak[k:] >= mid)
    if above.size == 0:
        return None
    for a in range(k + int(above[0]), 0, -1):
        if peak[a] >= mid > peak[a - 1]:
            f = (peak[a] - mid) / (peak[a] - peak[a - 1])
            return float(t[a] + f * (t[a - 1] - t[a]))
    return None


def _without_gaps(volume: CTVolume) -> bool:
    """Whether the stack's slices are contiguous or overlap (no gaps between them): across a
    gap the needle's signal on its axis falls between the slices, not beyond its end."""
    thickness = float(volume.slice_thickness_mm or volume.slice_spacing_mm or 1.0)
    return contiguous(float(volume.slice_spacing_mm or thickness), thickness)


def _signal_end_inside(
    volume: CTVolume,
    fit: AxisFit,
    t_end_mm: float,
    side: int,
    plateau_hu: float,
    through_mm: float | None,
) -> float | None:
    """Where the needle's own signal on the fitted axis falls to half of its plateau
    (``plateau_hu``) inside the end at ``t_end_mm`` (``side`` as for
    :func:`~needlect.detect.extent.signal_end_mm`), where the stretch from there to the end
    carries none of it (its median excess under ``END_GONE_FRACTION`` of the plateau), at
    least ``END_HELD_MM`` inside it do (their median at half of it or more) and the background
    beside the needle has risen over the stretch by ``END_BONE_RISE_HU``; else None.

    Bone beyond the tip (a skull's diploe under the needle's end) bends the longitudinal
    profile's background, and its fitted end can lie millimetres beyond the needle's signal.
    Only on stacks without gaps: across a gap the needle's signal on its axis is gone between
    the slices, not beyond its end."""
    if plateau_hu <= 0 or not _without_gaps(volume):
        return None
    offsets = np.arange(0.0, END_INSIDE_MM + 1e-9, END_STEP_MM)
    t = t_end_mm - side * offsets
    peak, excess, whole = section_excess(volume, fit.point, fit.direction, t, through_mm=through_mm)
    half = 0.5 * plateau_hu
    held = np.flatnonzero(whole & (excess >= half))
    if held.size == 0 or held[0] == 0:
        return None
    k = int(held[0])  # the first section inside the end that holds half the plateau
    if offsets[k] + END_HELD_MM > END_INSIDE_MM:
        return None
    inside = slice(k, k + round(END_HELD_MM / END_STEP_MM))
    if median(excess[inside]) < half:
        return None
    if median(excess[:k]) >= END_GONE_FRACTION * plateau_hu:
        return None
    background = peak - excess  # the background beside the needle (HU)
    if median(background[:k]) - median(background[inside]) < END_BONE_RISE_HU:
        return None  # no bone beyond: a thick slice's smear of the needle past its end
    f = (excess[k] - half) / max(excess[k] - excess[k - 1], 1e-9)
    return float(t[k] + side * f * END_STEP_MM)


def _orient(
    volume: CTVolume, fit: AxisFit, t_ends: list[float], ideal_direction: FloatArray | None
) -> _Ends:
    """Tells the tip from the root: by the ideal direction where there is one, else the end
    deeper in the body (higher HU around it), else the posterior end."""
    p_lo = fit.point + t_ends[0] * fit.direction
    p_hi = fit.point + t_ends[1] * fit.direction
    direction = fit.direction
    if ideal_direction is not None:
        ideal = np.asarray(ideal_direction, dtype=np.float64)
        if float(direction @ ideal) < 0:
            direction = -direction
            p_lo, p_hi = p_hi, p_lo
        return _Ends(p_lo, p_hi, direction, "ideal direction")
    hu_lo = end_surroundings_hu(volume, p_lo, direction)
    hu_hi = end_surroundings_hu(volume, p_hi, direction)
    if np.isfinite(hu_lo) and np.isfinite(hu_hi) and abs(hu_lo - hu_hi) > 100.0:
        tip_is_hi = hu_hi > hu_lo
        decided = "deeper in the body"
    else:
        tip_is_hi = bool(p_hi[1] >= p_lo[1])
        decided = "posterior end (no body contrast between the ends)"
    root, tip = (p_lo, p_hi) if tip_is_hi else (p_hi, p_lo)
    direction = (tip - root) / max(float(np.linalg.norm(tip - root)), 1e-9)
    return _Ends(root, tip, direction, decided)


def _metal_check(
    volume: CTVolume, extent: Extent, needle_diameter_mm: float, clip_top_hu: float | None
) -> list[str]:
    """Raises NeedleNotFoundError where the needle stands less than ``NOT_METAL_FRACTION`` of
    what metal would above its surroundings (:func:`expected_metal_excess_hu`); returns the
    warning where it stands less than ``WEAK_METAL_FRACTION`` of it (else nothing)."""
    thickness = float(volume.slice_thickness_mm or volume.slice_spacing_mm or 1.0)
    expected = expected_metal_excess_hu(volume, needle_diameter_mm, clip_top_hu)
    what = (
        f"the most needle-like object stands {extent.plateau_hu:.0f} HU above its surroundings "
        f"(median along it), where a {needle_diameter_mm:.2f} mm metal needle at "
        f"{thickness:.1f} mm slices stands about {expected:.0f} HU or more above soft tissue"
    )
    if extent.plateau_hu < NOT_METAL_FRACTION * expected:
        raise NeedleNotFoundError(
            f"no metal needle: {what} (refused below {NOT_METAL_FRACTION * expected:.0f} HU; "
            "needle_diameter_mm in study.toml sets the diameter)"
        )
    if extent.plateau_hu < WEAK_METAL_FRACTION * expected:
        return [
            f"faint for a metal needle: {what}; it may not be metal (a catheter, contrast, an "
            "edge of bone), or a metal-artefact reduction or a thinner needle than "
            "needle_diameter_mm says has lowered it: check that the needle was measured"
        ]
    return []


def _clip_kept_warnings(
    volume: CTVolume,
    fit: AxisFit,
    ends: _Ends,
    at_edge: tuple[bool, bool],
    needle_diameter_mm: float,
) -> list[str]:
    """On pixels as wide as the needle (:func:`~needlect.detect.axis.pixels_as_wide_as_needle`),
    the ends (root, tip) that keep the clip's lengthening: the clipped ends' model does not fit
    a needle that fills one pixel column (its blur in the image plane stands for the pixel's
    square by a Gaussian), and the end lies up to a pixel too far out."""
    pix = float(max(volume.pixel_spacing_mm))
    if not pixels_as_wide_as_needle(pix, needle_diameter_mm):
        return []
    lo, hi = fit.end_clip_unmodelled  # along the fitted axis: root first where it points at the tip
    kept = (lo, hi) if float(ends.direction @ fit.direction) > 0.0 else (hi, lo)
    said = []
    for name, unmodelled, edge in zip(("root", "tip"), kept, at_edge, strict=True):
        if unmodelled and not edge:
            said.append(
                f"the scanner's clip lengthens the needle at its {name} (its clipped core "
                f"ends past the needle), and on pixels as wide as the needle ({pix:.2f} mm) the "
                f"model that takes that off does not fit: {name}_mm may lie up to {pix:.1f} mm "
                "too far out along the needle, and length_mm be as much too long"
            )
    return said


def _saturated_voxels(volume: CTVolume, cand: Candidate, clip_top_hu: float | None) -> int:
    """How many of the candidate's voxels lie at the scanner's clip (0 when unclipped)."""
    if clip_top_hu is None:
        return 0
    vx = cand.voxels
    return int(np.sum(volume.hu[vx[:, 0], vx[:, 1], vx[:, 2]] >= clip_top_hu - 0.5))


def _slice_grid_z_mm(volume: CTVolume) -> tuple[float, float] | None:
    """``(z of the first slice plane, slice spacing)`` in mm of a regular axial stack (even
    spacing, slices within 0.5° of axial), else None."""
    normal_z = float(volume.slice_normal[2])
    if volume.n_slices >= 2 and volume.uniform_spacing and abs(normal_z) > np.cos(np.radians(0.5)):
        z_planes = volume.slice_origins_mm[:, 2]
        return (float(z_planes.min()), float(abs(volume.slice_spacing_mm * normal_z)))
    return None


def measure_needle(
    volume: CTVolume,
    ideal_direction: FloatArray | None = None,
    *,
    bevel_face_mm: float = 0.0,
    needle_diameter_mm: float = 1.27,
    settings: DetectorSettings | None = None,
    ideal_within_deg: float | None = None,
) -> NeedleMeasurement:
    """Finds the needle in ``volume`` and measures it (see the module docstring).

    Parameters
    ----------
    volume:
        the CT volume.
    ideal_direction:
        optional ideal root->tip unit vector (LPS); the measured axis is oriented to agree,
        and of two needle-like objects that stand out alike the one along it is the needle
        (within 15°, the other at least 15° further: :func:`needlect.detect.choice.choose_needle`).
    bevel_face_mm:
        how far back along the axis the needle's bevelled face reaches from its point (0: cut
        square).  The end found is where the needle's signal falls to half, about mid-face on
        a bevelled needle, so the tip is moved forward by half the face, to the point.
    needle_diameter_mm:
        the needle's outer diameter: what it stands above its surroundings at the least, as
        metal (:func:`expected_metal_excess_hu`), for the refusal of what is not metal and for
        the choice, where what is not metal does not compete.
    settings:
        which of the detector's optional rules apply (:class:`DetectorSettings`; None: the
        defaults, the detector's method).
    ideal_within_deg:
        how close to ``ideal_direction`` the needle is known to point (deg; None: 15°): of two
        needle-like objects that stand out alike, the one within it is the needle where the
        other lies at least as much further off.

    Raises
    ------
    NeedleNotFoundError
        no needle-shaped object, or two equally needle-like objects.
    """
    settings = DEFAULT_SETTINGS if settings is None else settings
    thickness = float(volume.slice_thickness_mm or volume.slice_spacing_mm or 1.0)
    margin = SSP_HALF_WIDTHS * max(thickness, volume.slice_spacing_mm) + 6.0
    ideal = None if ideal_direction is None else np.asarray(ideal_direction, dtype=np.float64)
    found = _find_needle(volume, margin, settings, ideal, ideal_within_deg, needle_diameter_mm)
    axis = _fit_axis(volume, found, margin, settings, needle_diameter_mm)
    fit, extent, cand = axis.fit, axis.extent, found.cand
    warnings = [*found.notes, *_axis_turn_warnings(axis, found.thresholded)]
    t_ends, moved = _ends_on_signal(volume, fit, extent, needle_diameter_mm)
    ends = _orient(volume, fit, t_ends, ideal_direction)
    if not (math.isfinite(bevel_face_mm) and bevel_face_mm >= 0.0):
        raise ValueError(f"bevel_face_mm must be finite and >= 0, got {bevel_face_mm!r}")
    tip_offset = 0.5 * bevel_face_mm
    root, direction = ends.root, ends.direction
    tip = ends.tip + tip_offset * direction  # a bevel's point, past its half-signal mid-face
    mid = 0.5 * (root + tip)
    slice_index, needle_slices, peaks, parts = slice_rule(
        volume, cand, direction, axis.box, fit.weights
    )
    z_slice = slice_plane_z(volume, slice_index, mid)
    root_at_edge, tip_at_edge, edge_said = edge_warnings(
        volume, cand, extent, (root, tip), fit.direction, moved, fit.end_clutter
    )
    warnings += edge_said
    warnings += shoulder_warnings(volume, extent, (root, tip), (root_at_edge, tip_at_edge))
    warnings += gap_end_warnings(volume, (root, tip), direction, (root_at_edge, tip_at_edge))
    warnings += _metal_check(volume, extent, needle_diameter_mm, axis.clip_top_hu)
    warnings += _clip_kept_warnings(
        volume, fit, ends, (root_at_edge, tip_at_edge), needle_diameter_mm
    )
    n_sat = _saturated_voxels(volume, cand, axis.clip_top_hu)
    if n_sat:
        warnings.append(f"{n_sat} needle voxels saturated at {axis.clip_top_hu:.0f} HU (clipped)")
    length = float(np.linalg.norm(tip - root))
    rise = abs(float(direction @ volume.slice_normal)) * length
    grids = (axis.planes, axis.plane_grid)
    bound, sampling_said = sampling_warnings(
        volume, fit, axis.box, grids, (rise, length, needle_diameter_mm), slice_index
    )
    warnings += sampling_said + bow_warnings(fit)
    signals: tuple[SliceSignal, ...] = ()
    if axis.planes is not None and rise < TILT_MAX_RISE * volume.slice_spacing_mm:
        signals = needle_slice_signals(volume, axis.box, fit, axis.clip_top_hu)
    place = pixel_grid_place(volume, mid, direction)
    warnings += grid_pull_warnings(place, n_sat)
    warnings += unresolved_warnings(volume, fit, axis.box, place, (length, needle_diameter_mm))
    warnings += coarse_end_warnings(volume, direction, needle_diameter_mm)
    return NeedleMeasurement(
        slice_index=slice_index,
        z_ct_slice_mm=z_slice,
        z_ct_mm=float(mid[2]),
        z_ct_se_mm=float(np.sqrt(max(fit.point_cov[2, 2], 0.0))),
        tip_mm=np.asarray(tip, dtype=np.float64),
        root_mm=np.asarray(root, dtype=np.float64),
        direction=np.asarray(direction, dtype=np.float64),
        direction_se_deg=float(np.degrees(fit.direction_se_rad)),
        length_mm=length,
        needle_slices=needle_slices,
        slice_signal_hu=peaks,
        slice_part_length_mm=parts,
        threshold_hu=float(found.level),
        needle_voxels_mm=cand.points_mm,
        tip_decided_by=ends.decided,
        warnings=tuple(warnings),
        slice_grid_z_mm=_slice_grid_z_mm(volume),
        slice_signals=signals,
        direction_bias_bound_deg=bound,
        rise_spacings=rise / volume.slice_spacing_mm if volume.slice_spacing_mm > 0 else 0.0,
        tip_bevel_offset_mm=tip_offset,
        bow_mm=fit.bow_mm,
        bow_se_mm=fit.bow_se_mm,
        saturated_voxels=n_sat,
        grid_angle_deg=None if place is None else place[0],
        grid_phase_px=None if place is None else place[1],
        root_at_edge=root_at_edge,
        tip_at_edge=tip_at_edge,
        metal_excess_hu=float(extent.plateau_hu),
        axis_point_mm=np.asarray(fit.point, dtype=np.float64),
        slice_thickness_mm=volume.slice_thickness_mm,
    )


def expected_metal_excess_hu(
    volume: CTVolume, needle_diameter_mm: float, clip_top_hu: float | None
) -> float:
    """What a metal needle of ``needle_diameter_mm`` stands above soft tissue at the least in
    ``volume``'s slices (HU): ``METAL_EXCESS_5MM_HU`` for an 18 G (1.27 mm) needle in 5 mm
    slices, scaled with the needle's cross-section and inversely with the slice thickness (the
    share of a slice the needle fills; at most 4x, thin slices), capped at the scanner's clip
    above soft tissue; on pixels wider than the needle's footprint (its diameter and
    METAL_SPREAD_MM of blur) a pixel holds half of it at worst, so the value falls with the
    pixel: to 0.38 of it on 3 mm pixels for an 18 G needle (the pelvis of ``../shared/realct``,
    where an 18 G needle in the air stands 230 HU above soft tissue and was refused)."""
    thickness = float(volume.slice_thickness_mm or volume.slice_spacing_mm or 1.0)
    d = max(float(needle_diameter_mm), 0.1)
    value = METAL_EXCESS_5MM_HU * (d / 1.27) ** 2 * min(4.0, 5.0 / max(thickness, 0.1))
    # pixels wider than the needle's blurred footprint share it between two columns at worst
    pixel = float(max(volume.pixel_spacing_mm))
    value *= min(1.0, (d + METAL_SPREAD_MM) / (2.0 * pixel))
    if clip_top_hu is not None:
        value = min(value, clip_top_hu - SOFT_TISSUE_HU)
    return float(value)
