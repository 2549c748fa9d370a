"""Step 2 of :mod:`needlect.detect`: the needle chosen among the candidates by its shape and its
metal signal, level by level, and completed along its axis; and the search on a copy of the
volume binned 2x2 first, then at full resolution in the block around what it finds.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from needlect.detect.axis import saturation_level
from needlect.detect.box import block_around
from needlect.detect.candidates import (
    MIN_ASPECT,
    MIN_LENGTH_MM,
    Candidate,
    complete_needle,
    find_candidates,
    in_tube,
    make_candidate,
    metal_signal_hu,
)
from needlect.detect.common import ExcessArray, FloatArray, Region, region_between
from needlect.detect.excess import Bright, thin_structure_excess, threshold_levels
from needlect.errors import NeedleNotFoundError
from needlect.volume import CTVolume

AMBIGUITY_RATIO = 0.7
#: Metal first: a needle-like candidate whose metal signal (:func:`metal_signal_hu`) is below
#: this share of what a metal needle stands above soft tissue at the least in the volume's
#: slices (:func:`needlect.detect.measure.expected_metal_excess_hu`) is not metal (a table's
#: or a bone's edge, a plastic line, a streak), and neither competes with nor makes ambiguous
#: a candidate that is.  Half the share below which a measured needle is warned of as faint
#: (``WEAK_METAL_FRACTION``): the choice only sets aside what is clearly not metal, also on the
#: binned copy, whose 2x2 averaging lowers a thin needle's peak.
METAL_CHOICE_FRACTION = 0.15
#: A needle's piece kept below objects far off the ideal direction (:func:`_near_below`) peaks
#: at least this share of what a metal needle stands above soft tissue at the least: a GE
#: head's 7 mm pieces peak 1.9-2.1 of it (0.99 on the binned copy), the skin's edge over the
#: air that ran along the ideal direction there 0.27
NEAR_BELOW_PEAK_SHARE = 0.5
#: Two needle-like candidates whose axes agree within this (deg) and whose points lie in each
#: other's needle tube are pieces of one needle
#: (:func:`_same_line`).
SAME_LINE_DEG = 3.0
#: Where two needle-like candidates are ambiguous and the needle's ideal direction is known (the
#: manifest's, or the posture a verification scan commands), the one within IDEAL_NEAR_DEG of it
#: is the needle when every other is at least IDEAL_MARGIN_DEG further from it: a robot's needle
#: points within a few degrees of where it is sent (an uncompensated installation's error is of
#: the order of θ_r, about 10°), a wire or a bone's edge anywhere.  A caller that knows the
#: needle points closer to its ideal direction says how close (``ideal_within_deg`` of
#: :func:`choose_needle`), which is then both: an offset sweep's needle hangs straight down the
#: robot's vertical, which θ_r turns about (see ``needlect.app.pipeline``).
IDEAL_NEAR_DEG = 15.0
IDEAL_MARGIN_DEG = 15.0


#: The needle is first looked for on a copy of the volume binned 2x2 in the image plane (a
#: quarter of the pixels to filter and search), when its slices have at least this many pixels
#: each way and pixels of at most this size (binned pixels of at most 2 mm: a 0.9 mm needle still
#: stands out, and the shortest needle, MIN_LENGTH_MM, is five of them).
COARSE_MIN_PIXELS = 128
COARSE_MAX_PIXEL_MM = 1.0
#: How far beyond the measuring box (the needle's extent plus the box margin) the full-resolution
#: search around the needle found on the binned copy reaches.
REGION_EXTRA_MM = 10.0


#: Below the levels set by the brightest thin structures (:func:`threshold_levels`), the
#: search goes on in steps of LOWER_LEVEL_STEP down to LOWEST_METAL_SHARE of what a metal
#: needle stands above soft tissue (``expected_metal_excess_hu``): an implant or a stent ten
#: times brighter than a 0.9 mm needle on 5 mm slices sets levels that all lie above it.
LOWER_LEVEL_STEP = 0.7
LOWEST_METAL_SHARE = 0.5


def _down_to_metal(levels: list[float], floor: float, metal_hu: float) -> list[float]:
    """``levels`` (descending) and more below them, each ``LOWER_LEVEL_STEP`` of the last,
    down to ``LOWEST_METAL_SHARE`` of ``metal_hu`` (what a metal needle stands above soft
    tissue) and never below ``floor``."""
    out = list(levels)
    lowest = max(floor, LOWEST_METAL_SHARE * metal_hu)
    while out and out[-1] * LOWER_LEVEL_STEP >= lowest:
        out.append(out[-1] * LOWER_LEVEL_STEP)
    return out


def _metal_first(
    volume: CTVolume, needles: list[Candidate], needle_diameter_mm: float
) -> list[Candidate]:
    """``needles`` without the ones that are not metal (``METAL_CHOICE_FRACTION``), when at
    least one is; all of them when none is (the measurement then says why).  The scanner's clip
    (which caps what metal can stand above soft tissue) is read off the candidates' own
    voxels."""
    vx = np.concatenate([c.voxels for c in needles])
    least = _least_metal_hu(volume, volume.hu[vx[:, 0], vx[:, 1], vx[:, 2]], needle_diameter_mm)
    metal = [c for c in needles if metal_signal_hu(volume, c) >= least]
    return metal or needles


def _least_metal_hu(
    volume: CTVolume, hu: NDArray[np.floating[Any]], needle_diameter_mm: float
) -> float:
    """The metal signal below which a candidate is not metal (``METAL_CHOICE_FRACTION``), with
    the scanner's clip read off ``hu``, the bright voxels' HU."""
    from needlect.detect.measure import expected_metal_excess_hu  # (imports this module)

    clip_top = saturation_level(hu) if hu.size else None
    return METAL_CHOICE_FRACTION * expected_metal_excess_hu(volume, needle_diameter_mm, clip_top)


def _same_line(volume: CTVolume, a: Candidate, b: Candidate) -> bool:
    """Whether ``a`` and ``b`` lie on one line: their axes within ``SAME_LINE_DEG`` of each
    other, and each's points inside the needle tube (:func:`~needlect.detect.candidates.in_tube`)
    of the other's axis.  Two needles in one scan are not collinear to that: pieces of one needle
    are."""
    if abs(float(a.axis @ b.axis)) < math.cos(math.radians(SAME_LINE_DEG)):
        return False
    return bool(
        np.all(in_tube(volume, b.points_mm, a.centre_mm, a.axis))
        and np.all(in_tube(volume, a.points_mm, b.centre_mm, b.axis))
    )


def _angle_deg(axis: FloatArray, direction: FloatArray) -> float:
    return math.degrees(math.acos(min(1.0, abs(float(np.asarray(axis) @ direction)))))


def _ideal_limits(within_deg: float | None) -> tuple[float, float]:
    """How near the ideal direction the needle lies and how much further off anything else must
    lie to be told from it (deg): ``IDEAL_NEAR_DEG`` and ``IDEAL_MARGIN_DEG``, or ``within_deg``
    for both where the caller knows the needle points that close."""
    return (IDEAL_NEAR_DEG, IDEAL_MARGIN_DEG) if within_deg is None else (within_deg, within_deg)


def _along_ideal(
    rivals: list[Candidate], ideal: FloatArray | None, within_deg: float | None = None
) -> Candidate | None:
    """Of candidates that stand out alike, the one along ``ideal`` (a unit vector; within the
    near limit of :func:`_ideal_limits`, every other at least its margin further from it), or
    None."""
    if ideal is None:
        return None
    near, margin = _ideal_limits(within_deg)
    ranked = sorted(rivals, key=lambda c: _angle_deg(c.axis, ideal))
    best = _angle_deg(ranked[0].axis, ideal)
    if best > near or _angle_deg(ranked[1].axis, ideal) < best + margin:
        return None
    return ranked[0]


def _far_off(chosen: Candidate, ideal: FloatArray | None, within_deg: float | None = None) -> bool:
    """Whether ``chosen`` lies further off the ``ideal`` direction than the near limit of
    :func:`_ideal_limits` (``IDEAL_NEAR_DEG``, or ``within_deg``): passed
    over for now (an ECG lead along z, where the robot's needle is thinner in the slices than it
    and shows needle-like only at a lower level), and taken, the first of what is passed over,
    if nothing that sets it aside (:func:`_sets_aside`) follows."""
    return ideal is not None and _angle_deg(chosen.axis, ideal) > _ideal_limits(within_deg)[0]


def _sets_aside(
    deferred: list[tuple[Candidate, float, Candidate]],
    chosen: Candidate,
    ideal: FloatArray | None,
    least_metal_hu: float,
    volume: CTVolume,
    within_deg: float | None = None,
) -> bool:
    """Whether ``chosen``, near the ``ideal`` direction, found below what was passed over
    (``deferred``, none: it does), is taken instead: it is metal and at least the margin of
    :func:`_ideal_limits` (``IDEAL_MARGIN_DEG``, or ``within_deg``) nearer the ideal direction
    than anything passed over (as two that stand
    out alike are told apart, :func:`_along_ideal`; the brightest piece of a needle that crosses
    thick slices obliquely has an axis of its own, 16° off the ideal direction on a GE head's
    7 mm slices, and a skull's edge below it lay at 11°)."""
    if not deferred or ideal is None:
        return True
    nearest = min(_angle_deg(c.axis, ideal) for c, _, _ in deferred)
    return (
        _angle_deg(chosen.axis, ideal) <= nearest - _ideal_limits(within_deg)[1]
        and metal_signal_hu(volume, chosen) >= least_metal_hu
    )


def _near_below(
    volume: CTVolume,
    needles: list[Candidate],
    deferred: list[tuple[Candidate, float, Candidate]],
    ideal: FloatArray | None,
    least_metal_hu: float,
    within_deg: float | None,
) -> Candidate | None:
    """Where the needle-like candidates that stand out most at a level (``needles``, by score)
    all lie far off the ``ideal`` direction (:func:`_far_off`), the first one after them that
    lies near it, is metal and lies the margin of :func:`_ideal_limits` nearer it than each of
    them and than what was passed over above (``deferred``; :func:`_sets_aside`), else None.

    A needle that crosses thick slices obliquely shows as pieces, one per slice, each standing
    out less than a skull's edges do (a GE head's 7 mm slices at 18.5° tilt): its piece at this
    level is the needle where nothing along the ideal direction follows further down, where it
    joins the bone (:func:`choose_needle` takes it then).  Not where a piece that may be the
    needle's lies above it (:func:`_in_slice_along_ideal`)."""
    if ideal is None or not needles or not _far_off(needles[0], ideal, within_deg):
        return None
    for k, c in enumerate(needles[1:], start=1):
        if _far_off(c, ideal, within_deg):
            continue
        above = [*deferred, *((a, 0.0, a) for a in needles[:k])]
        if any(_in_slice_along_ideal(volume, a, ideal, within_deg) for a, _, _ in above):
            return None
        if _sets_aside(above, c, ideal, least_metal_hu, volume, within_deg) and _peaks_as_metal(
            volume, c, least_metal_hu
        ):
            return c
        return None
    return None


def _in_slice_along_ideal(
    volume: CTVolume, cand: Candidate, ideal: FloatArray, within_deg: float | None
) -> bool:
    """Whether ``cand`` lies in one slice along the ``ideal`` direction's projection onto the
    slice plane (within the near limit of :func:`_ideal_limits`): the piece a needle along the
    ideal direction shows in one thick slice it crosses obliquely, far off the ideal direction
    itself by as much as the ideal direction is off the slice plane (a GE head's 7 mm slices at
    18.5° tilt: 18.5°).  What stands out less than such a piece below it is not taken for the
    needle (:func:`_near_below`): a skull's edge 4° off the ideal direction, 40 times fainter
    than the needle's piece, was."""
    if len(np.unique(cand.voxels[:, 0])) != 1:
        return False
    normal = volume.slice_normal
    in_plane = ideal - float(ideal @ normal) * normal
    size = float(np.linalg.norm(in_plane))
    if size < 1e-6:
        return False
    return _angle_deg(cand.axis, in_plane / size) <= _ideal_limits(within_deg)[0]


def _peaks_as_metal(volume: CTVolume, cand: Candidate, least_metal_hu: float) -> bool:
    """Whether ``cand``'s brightest voxel stands ``NEAR_BELOW_PEAK_SHARE`` of what a metal
    needle stands above soft tissue at the least (``least_metal_hu`` is
    ``METAL_CHOICE_FRACTION`` of it) above soft tissue: a needle's piece does, even on the binned
    copy, where a skin's edge over the air, whose excess is as high, peaks a few hundred HU."""
    from needlect.detect.measure import SOFT_TISSUE_HU  # measure.py imports this module

    vx = cand.voxels
    peak = float(volume.hu[vx[:, 0], vx[:, 1], vx[:, 2]].max()) - SOFT_TISSUE_HU
    return peak >= NEAR_BELOW_PEAK_SHARE * least_metal_hu / METAL_CHOICE_FRACTION


def _deferred_notes(
    deferred: list[tuple[Candidate, float, Candidate]],
    chosen: Candidate,
    ideal: FloatArray | None,
    *,
    lower: bool = True,
) -> list[str]:
    """The note of what was passed over (:func:`_far_off`) for ``chosen``, along ``ideal``
    (``lower``: ``chosen`` was found at a lower level than the first of them)."""
    if not deferred or ideal is None:
        return []
    first = deferred[0][0]
    found = "which shows at a lower threshold, " if lower else ""
    return [
        f"a needle-like object stands out more than the needle ({first.length_mm:.0f} mm at "
        f"{_fmt(first.centre_mm)}, {_angle_deg(first.axis, ideal):.0f}° off the ideal "
        f"direction): the one along it ({_angle_deg(chosen.axis, ideal):.0f}° off it), {found}"
        "is taken; if the robot's needle may point that far off, check which it is"
    ]


def _set_aside_note(chosen: Candidate, rivals: list[Candidate], ideal: FloatArray | None) -> str:
    assert ideal is not None
    others = "; ".join(
        f"{c.length_mm:.0f} mm at {_fmt(c.centre_mm)}, {_angle_deg(c.axis, ideal):.0f}° off it"
        for c in rivals
        if c is not chosen
    )
    return (
        f"another needle-like object stands out as much as the needle ({others}): the one "
        f"along the ideal direction ({_angle_deg(chosen.axis, ideal):.0f}° off it) is taken; "
        "if the robot's needle may point that far off, check which it is"
    )


def choose_needle(
    volume: CTVolume,
    excess: ExcessArray | None = None,
    region: Region | None = None,
    *,
    needle_diameter_mm: float = 1.27,
    ideal_direction: FloatArray | None = None,
    ideal_within_deg: float | None = None,
    notes: list[str] | None = None,
    keep_refusal: bool = False,
) -> tuple[Candidate, float, Candidate]:
    """The needle-shaped candidate, the level it was found at, and the whole needle it belongs
    to (:func:`complete_needle` at half that level), or NeedleNotFoundError.  With ``region``
    the search is in that block (``excess`` is computed there only).  ``keep_refusal``: where
    nothing else than a needle's piece near the ideal direction, kept below objects far off it
    (:func:`_near_below`), or than an object far off it would be taken, the search is refused
    instead: the searches on the binned copy and in its block, where a refusal sends the search
    to the whole volume at full resolution, which decides (a binned thin needle's pieces across
    thick slices may not be needle-like where the full resolution's are).

    Two candidates that stand out alike are ambiguous, unless ``ideal_direction`` (of any
    length) tells them apart (:func:`_along_ideal`; ``ideal_within_deg``: how close to it the
    needle is known to point, None: ``IDEAL_NEAR_DEG``); then what was set aside is said in
    ``notes``.

    Needle-like pieces that the whole needle contains are pieces of the same needle (split by a
    dip of its signal between pixel or slice positions), not a second needle, and candidates
    that are not metal do not compete with one that is (:func:`_metal_first`, for a needle of
    ``needle_diameter_mm``).
    """
    if ideal_direction is not None:  # a unit vector from here on
        ideal_direction = np.asarray(ideal_direction, dtype=np.float64)
        ideal_direction = ideal_direction / float(np.linalg.norm(ideal_direction))
    if excess is None:
        excess = thin_structure_excess(volume, region=region)
    if region is None:
        row_max = excess.reshape(-1, excess.shape[-1]).max(axis=1)
    else:  # outside the block the excess is 0 (and a top-hat is never negative)
        maxima = np.zeros(excess.shape[:2], dtype=excess.dtype)
        maxima[region[:2]] = excess[region].max(axis=2)
        row_max = maxima.reshape(-1)
    levels, floor = threshold_levels(excess, row_max, region)
    bright = Bright.of(excess, floor, row_max)
    line_metal_hu = _least_metal_hu(volume, volume.hu.reshape(-1)[bright.flat], needle_diameter_mm)
    levels = _down_to_metal(levels, floor, line_metal_hu / METAL_CHOICE_FRACTION)
    name = _name(volume)
    if not levels:
        raise NeedleNotFoundError(
            f"{name}: no needle: no thin structure stands out of its surroundings by more than "
            f"the noise floor ({floor:.0f} HU)"
        )
    best_rejected: Candidate | None = None
    ambiguous: NeedleNotFoundError | None = None
    deferred: list[tuple[Candidate, float, Candidate]] = []
    # a needle's piece near the ideal direction below far-off objects at one level
    # (_near_below): taken where nothing along the ideal direction follows further down
    fallback: tuple[Candidate, float, Candidate] | None = None
    fallback_notes: list[str] = []
    for level in levels:
        cands = find_candidates(
            volume,
            level,
            excess,
            bright,
            line_metal_hu=line_metal_hu,
            ideal_direction=ideal_direction,
        )
        needles = sorted((c for c in cands if c.is_needle_like), key=lambda c: -c.score)
        if len(needles) > 1:
            needles = _metal_first(volume, needles, needle_diameter_mm)
        if needles:
            whole = complete_needle(volume, excess, bright, needles[0], floor)
            if len(needles) > 1:
                inside = {tuple(v) for v in whole.voxels.tolist()}
                needles = needles[:1] + [
                    c
                    for c in needles[1:]
                    if sum(tuple(v) in inside for v in c.voxels.tolist()) < 0.5 * len(c.voxels)
                ]
            while len(needles) > 1 and _same_line(volume, needles[0], needles[1]):
                # two pieces of one needle that its completion did not join (a streak or an
                # interface cut it for longer than a gap it bridges): one needle
                joined = np.concatenate([needles[0].voxels, needles[1].voxels])
                first = make_candidate(volume, excess, joined, needles[0].level)
                whole = complete_needle(volume, excess, bright, first, floor)
                needles = [first, *needles[2:]]
            rivals = [c for c in needles if c.score >= AMBIGUITY_RATIO * needles[0].score]
            along = (
                _along_ideal(rivals, ideal_direction, ideal_within_deg) if len(rivals) > 1 else None
            )
            if along is not None:  # near the ideal direction (_ideal_limits)
                if not _sets_aside(
                    deferred, along, ideal_direction, line_metal_hu, volume, ideal_within_deg
                ):
                    continue
                if along is not needles[0]:
                    whole = complete_needle(volume, excess, bright, along, floor)
                if notes is not None:
                    notes.append(_set_aside_note(along, rivals, ideal_direction))
                    notes += _deferred_notes(deferred, along, ideal_direction)
                return along, level, whole
            below = (
                _near_below(
                    volume, needles, deferred, ideal_direction, line_metal_hu, ideal_within_deg
                )
                if fallback is None
                else None
            )
            if below is not None:  # kept in case nothing along the ideal direction follows
                outstood = deferred or [(needles[0], level, needles[0])]
                said = _deferred_notes(outstood, below, ideal_direction, lower=bool(deferred))
                fallback = (below, level, complete_needle(volume, excess, bright, below, floor))
                fallback_notes = said
            if len(needles) > 1 and needles[1].score >= AMBIGUITY_RATIO * needles[0].score:
                # ambiguous at this level: a needle that stands out less than the two (one
                # midway between two thick slices, beside a metal streak's bright band) may
                # show whole, and far ahead of them, at a lower one
                a, b = needles[0], needles[1]
                ambiguous = ambiguous or NeedleNotFoundError(
                    f"{name}: two needle-like objects, {a.length_mm:.0f} mm at "
                    f"{_fmt(a.centre_mm)} and {b.length_mm:.0f} mm at {_fmt(b.centre_mm)}; "
                    "cannot tell which is the needle"
                )
                continue
            if _far_off(needles[0], ideal_direction, ideal_within_deg):
                deferred.append((needles[0], level, whole))
                continue
            if not _sets_aside(
                deferred, needles[0], ideal_direction, line_metal_hu, volume, ideal_within_deg
            ):
                continue
            if notes is not None:
                notes += _deferred_notes(deferred, needles[0], ideal_direction)
            return needles[0], level, whole
        if cands:
            top = max(cands, key=lambda c: c.score)
            if best_rejected is None or top.score > best_rejected.score:
                best_rejected = top
    if fallback is not None:
        if keep_refusal:  # a search before the whole volume's, which decides
            raise NeedleNotFoundError(
                f"{name}: only a piece near the ideal direction, below objects far off it"
            )
        if notes is not None:
            notes += fallback_notes
        return fallback
    if deferred:  # nothing along the ideal direction further down: the first one found
        if keep_refusal:  # ... here; the whole volume at full resolution may show the needle
            raise NeedleNotFoundError(
                f"{name}: only needle-like objects far off the ideal direction"
            )
        first = deferred[0][0]
        if notes is not None and ideal_direction is not None:
            notes.append(
                f"no needle-like metal object lies within "
                f"{_ideal_limits(ideal_within_deg)[0]:.0f}° of the ideal "
                f"direction: the one taken points {_angle_deg(first.axis, ideal_direction):.0f}° "
                "off it; check that it is the needle"
            )
        return deferred[0]
    if ambiguous is not None:
        raise ambiguous
    detail = ""
    if best_rejected is not None:
        detail = (
            f"; the most needle-like bright object is {best_rejected.length_mm:.1f} mm long and "
            f"{best_rejected.width_mm:.1f} mm wide at {_fmt(best_rejected.centre_mm)}"
        )
    raise NeedleNotFoundError(
        f"{name}: no needle: no long thin bright object (>= {MIN_LENGTH_MM:.0f} mm, "
        f"length/width >= {MIN_ASPECT:.0f}) at thresholds "
        f"{', '.join(f'{lv:.0f}' for lv in levels)} HU{detail}"
    )


def binned_2x2(volume: CTVolume) -> CTVolume | None:
    """The volume with every 2x2 block of pixels averaged into one and rounded to whole HU
    (slices unchanged; an odd last row or column is left out), or None when it is too small or
    too coarse for that (``COARSE_MIN_PIXELS``, ``COARSE_MAX_PIXEL_MM``).  A binned pixel sits
    at the centre of its four: half a pixel along the rows and the columns from the first.

    It is only searched, never measured, and whole HU let the search run in integers
    (``CTVolume.integer_hu``); the rounding's noise (1/12 HU^2) is nothing beside a CT's."""
    import cv2

    n, n_rows, n_cols = volume.shape
    sr, sc = volume.pixel_spacing_mm
    if min(n_rows, n_cols) < COARSE_MIN_PIXELS or max(sr, sc) > COARSE_MAX_PIXEL_MM:
        return None
    half_rows, half_cols = n_rows // 2, n_cols // 2
    # an area resize by exactly one half is the mean of each 2x2 block; the slices stacked
    # into one image of n * 2 * half_rows rows (pairs of rows never straddle two slices) are
    # resized in one call instead of n
    src = volume.hu[:, : 2 * half_rows, : 2 * half_cols].reshape(n * 2 * half_rows, -1)
    resized = cv2.resize(src, (half_cols, n * half_rows), interpolation=cv2.INTER_AREA)
    hu = np.asarray(resized, dtype=np.float32).reshape(n, half_rows, half_cols)
    np.rint(hu, out=hu)
    shift = 0.5 * sr * volume.row_axis + 0.5 * sc * volume.col_axis
    return CTVolume(
        hu=hu,
        slice_origins_mm=volume.slice_origins_mm + shift,
        row_axis=volume.row_axis,
        col_axis=volume.col_axis,
        pixel_spacing_mm=(2.0 * sr, 2.0 * sc),
        slice_thickness_mm=volume.slice_thickness_mm,
        identity=volume.identity,
        integer_hu=True,
    )


def find_needle_near_binned(
    volume: CTVolume,
    margin_mm: float,
    *,
    needle_diameter_mm: float = 1.27,
    ideal_direction: FloatArray | None = None,
    ideal_within_deg: float | None = None,
    notes: list[str] | None = None,
) -> tuple[ExcessArray, Candidate, float, Candidate] | None:
    """Find the needle on the binned volume (:func:`binned_2x2`), then at full resolution in the
    block around it: the excess (computed in that block only), and what :func:`choose_needle`
    gives there.  A quarter of the pixels to filter and search, then a small block.

    None, and the caller searches the whole volume at full resolution, when the volume is not
    binned, when the binned search finds no needle or two, when the full-resolution search in
    the block finds none, or when the needle found there with ``margin_mm`` around it (the
    measuring box) does not lie inside the block: it may go on outside it.  The block is the
    binned needle's extent widened by ``margin_mm + REGION_EXTRA_MM``, so a needle whose
    faint ends the binned search missed by up to ``REGION_EXTRA_MM`` is still whole there.
    ``needle_diameter_mm``, ``ideal_direction``, ``ideal_within_deg`` and ``notes``: as for
    :func:`choose_needle`
    (the notes of both searches).
    """
    coarse = binned_2x2(volume)
    if coarse is None:
        return None
    # what the choice sets aside on the binned copy is set aside: its notes are the search's
    found_notes: list[str] = []
    try:
        _, _, rough = choose_needle(
            coarse,
            needle_diameter_mm=needle_diameter_mm,
            ideal_direction=ideal_direction,
            ideal_within_deg=ideal_within_deg,
            notes=found_notes,
            keep_refusal=True,
        )
    except NeedleNotFoundError:
        return None
    lo, hi = block_around(volume, rough.points_mm, margin_mm + REGION_EXTRA_MM)
    region = region_between(lo, hi)
    excess = thin_structure_excess(volume, region=region)
    try:
        cand, level, whole = choose_needle(
            volume,
            excess,
            region,
            needle_diameter_mm=needle_diameter_mm,
            ideal_direction=ideal_direction,
            ideal_within_deg=ideal_within_deg,
            notes=found_notes,
            keep_refusal=True,
        )
    except NeedleNotFoundError:
        return None
    box_lo, box_hi = block_around(volume, whole.points_mm, margin_mm)
    shape = np.array(volume.shape)
    # inside: the box may reach the block's side only where that is the volume's own edge
    inside_lo = (box_lo > lo) | (lo == 0)
    inside_hi = (box_hi < hi) | (hi == shape - 1)
    if not (np.all(inside_lo) and np.all(inside_hi)):
        return None
    if notes is not None:  # what both searches say alike is said once
        notes.extend(n for n in dict.fromkeys(found_notes) if n not in notes)
    return excess, cand, level, whole


def _name(volume: CTVolume) -> str:
    ident = volume.identity
    num = f"series {ident.series_number} " if ident.series_number is not None else ""
    where = ident.folder or ident.series_uid
    return f"{num}({where})" if num else where


def _fmt(p: FloatArray) -> str:
    return "(" + ", ".join(f"{v:.1f}" for v in p) + ") mm"
