"""The needle's whole extent along its axis, from the needle's own signal on that line.

Thresholding finds the needle where it stands out most; where it crosses an interface (from
the air through the skin, through a skull or a rib) or ends in bone, its excess over the
surroundings there changes, and the thresholded component, and the longitudinal profile of
:mod:`needlect.detect.axis`, can stop at the interface.  Once the axis is known, the needle is
followed along the whole line instead, section by section across the axis:

* in each section the needle's signal is the brightest value within the needle's core (its
  radius and the blur, over the slices the needle's slab reaches), and the background beside it
  the larger of the two medians of the volume 3-7 mm to either side of the axis in the image
  plane (over the same slices).  The larger side keeps the background from being taken from the
  dark side of an edge that crosses the needle obliquely (the skin, a bone surface): there the
  needle's *excess* is underestimated, never overestimated, so an edge does not make a needle
  where there is none;
* a section holds the needle when its excess reaches ``PRESENT_FRACTION`` of the needle's
  plateau (the median excess over the thresholded part) and the noise floor;
* from the thresholded part the needle is followed outwards, across absences of up to
  ``BRIDGE_MM`` (bone or a streak under the needle lowers its excess for a few millimetres) as
  long as the signal comes back, at ``RESUME_FRACTION`` of the plateau, for at least
  ``RESUME_MM`` (a shorter or fainter return within the absence is part of it); it ends where
  the signal is gone for good, or where the line leaves the volume (an *edge*, not an end).

Everything is sampled by trilinear interpolation in voxel coordinates (the exact per-slice
origins of :meth:`~needlect.volume.CTVolume.patient_to_voxel`, so tilted and unevenly spaced
stacks are followed in millimetres).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from needlect.detect.common import FloatArray, median, true_runs
from needlect.volume import CTVolume

#: a section holds the needle when its excess over the background beside it reaches this share
#: of the needle's plateau (a clipped needle in cortical bone keeps about a third of it)
PRESENT_FRACTION = 0.25
#: the longest absence (mm) along the axis bridged as still the needle (a skull's table, a rib),
#: and how long (mm) the signal must be back beyond it for the absence to be bridged
BRIDGE_MM = 15.0
RESUME_MM = 4.0
#: ... at a median excess of at least this share of the plateau (what lies beyond the needle's
#: end, a bone edge, a streak, is fainter than the needle)
RESUME_FRACTION = 0.5
#: an absence is bridged only where it is explained: the needle still stands out of the fainter
#: side of its background, or the background has risen (over its median along the known part)
#: by this share of what hides the needle (its plateau less the presence level); the signal may
#: be gone, unexplained, for at most ``UNEXPLAINED_MM`` of it (more across gaps between slices)
HIDDEN_RISE_FRACTION = 0.5
UNEXPLAINED_MM = 1.5
#: the background beside the needle: 3-7 mm from the axis in the image plane
SHELL_INNER_MM = 3.0
SHELL_OUTER_MM = 7.0
#: sections along the axis this far apart (mm)
SECTION_STEP_MM = 0.5
#: ... and this far apart inside the part already known to be the needle
KNOWN_STEP_MM = 2.0
#: an end's place on the needle's own signal (:func:`signal_end_mm`): sampled this finely (mm),
#: from this far inside the end to this far beyond it
END_STEP_MM = 0.1
END_INSIDE_MM = 8.0
END_BEYOND_MM = 4.0


@dataclass(frozen=True)
class Extent:
    """The needle's extent along the line ``point + t * axis`` (``t`` in mm)."""

    t_lo_mm: float
    t_hi_mm: float
    #: whether the needle's signal is still there where the line leaves the volume at that end
    #: (the field of view or the stack): that end is the edge, not the needle's end
    lo_at_edge: bool
    hi_at_edge: bool
    #: the needle's median excess over the background beside it (HU) over its extent, and the
    #: median of its brightest value per section (HU)
    plateau_hu: float
    peak_hu: float
    #: the sections: position along the axis (mm) and excess (HU), and which hold the needle
    t_mm: FloatArray
    excess_hu: FloatArray
    present: NDArray[np.bool_]

    @property
    def length_mm(self) -> float:
        return self.t_hi_mm - self.t_lo_mm


def _trilinear(hu: NDArray[np.generic], vox: FloatArray) -> FloatArray:
    """``hu`` at fractional voxel coordinates ``vox`` (N, 3) by trilinear interpolation; NaN
    outside the volume.

    The eight corners are gathered from the flat array at one base index plus fixed offsets
    (none along an axis of one voxel, whose two corners are the same), two and a half times
    faster than indexing by three index arrays, with the same weights, products and sums in the
    same order (so the same numbers)."""
    shape = np.array(hu.shape)
    inside = np.all((vox >= 0.0) & (vox <= shape - 1), axis=1)
    out = np.full(len(vox), np.nan)
    if not inside.any():
        return out
    v = vox[inside]
    i0 = np.minimum(np.floor(v).astype(np.int64), np.maximum(shape - 2, 0))
    f = v - i0
    g = 1.0 - f
    acc = np.zeros(len(v))
    flat = np.ascontiguousarray(hu).reshape(-1)  # a view where hu is C-contiguous, as volumes are
    row, plane = int(shape[2]), int(shape[1] * shape[2])
    base = i0[:, 0] * plane + i0[:, 1] * row + i0[:, 2]
    step = np.where(shape > 1, [plane, row, 1], 0)  # an axis of one voxel: one corner
    for wk, ok in ((g[:, 0], 0), (f[:, 0], step[0])):
        for wr, o_r in ((g[:, 1], 0), (f[:, 1], step[1])):
            wkr = wk * wr
            for wc, oc in ((g[:, 2], 0), (f[:, 2], step[2])):
                acc += wkr * wc * flat.take(base + (ok + o_r + oc)).astype(np.float64)
    out[inside] = acc
    return out


def _section_basis(volume: CTVolume, axis: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Two unit vectors across ``axis``: ``across`` in the image plane and ``through`` the
    remaining one (along the slice normal for a needle that lies along the slices)."""
    normal = volume.slice_normal
    across = np.cross(axis, normal)
    if float(np.linalg.norm(across)) < 1e-6:  # along the normal: both across in the image plane
        across = np.asarray(volume.row_axis, dtype=np.float64)
    across = across / np.linalg.norm(across)
    through = np.cross(axis, across)
    return across, through / np.linalg.norm(through)


def _line_in_volume(
    volume: CTVolume, point: FloatArray, axis: FloatArray, step: float
) -> tuple[float, float]:
    """The range of ``t`` over which ``point + t * axis`` lies inside the volume (mm): the run
    of inside samples that holds ``t = 0`` (or the nearest)."""
    sr, sc = volume.pixel_spacing_mm
    extent = np.array(volume.shape, dtype=np.float64) * np.array(
        [max(volume.slice_spacing_mm, 1.0), sr, sc]
    )
    reach = float(np.linalg.norm(extent)) + 10.0
    t = np.arange(-reach, reach + step, step)
    vox = volume.patient_to_voxel(point[None, :] + t[:, None] * axis[None, :])
    shape = np.array(volume.shape, dtype=np.float64)
    inside = np.all((vox >= -0.5) & (vox <= shape - 0.5), axis=1)
    if not inside.any():
        return 0.0, 0.0
    k0 = int(np.argmin(np.abs(t)))
    if not inside[k0]:
        k0 = int(np.flatnonzero(inside)[np.argmin(np.abs(t[inside]))])
    lo = hi = k0
    while lo > 0 and inside[lo - 1]:
        lo -= 1
    while hi < len(t) - 1 and inside[hi + 1]:
        hi += 1
    return float(t[lo]), float(t[hi])


def section_excess(
    volume: CTVolume,
    point: FloatArray,
    axis: FloatArray,
    t_mm: FloatArray,
    *,
    core_mm: float | None = None,
    through_mm: float | None = None,
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """For each position ``t_mm`` along ``point + t * axis``: the needle's brightest value in
    its core (HU), its excess over the background beside it (HU), and whether the section's
    point on the axis lies inside the volume (see the module docstring).  ``through_mm`` caps
    how far the section reaches across the axis towards the slice normal (default: the slices
    the needle's slab reaches)."""
    sections = _sections(volume, point, axis, t_mm, core_mm=core_mm, through_mm=through_mm)
    return sections.peak_hu, sections.excess_hu, sections.whole


@dataclass(frozen=True)
class _Sections:
    """:func:`section_excess`'s values, with the background's two sides."""

    peak_hu: FloatArray
    excess_hu: FloatArray
    whole: NDArray[np.bool_]
    #: the background beside the needle (HU): the brighter side's, and the fainter side's
    background_hu: FloatArray
    low_background_hu: FloatArray


def _sections(
    volume: CTVolume,
    point: FloatArray,
    axis: FloatArray,
    t_mm: FloatArray,
    *,
    core_mm: float | None = None,
    through_mm: float | None = None,
) -> _Sections:
    """:func:`section_excess`, with the background's sides."""
    pix = float(max(volume.pixel_spacing_mm))
    fine = float(min(volume.pixel_spacing_mm))
    thickness = float(volume.slice_thickness_mm or volume.slice_spacing_mm or 1.0)
    slab = 0.5 * max(thickness, volume.slice_spacing_mm or thickness)
    across, through = _section_basis(volume, axis)
    core = core_mm if core_mm is not None else 1.0 + pix
    # across the axis in the image plane: the core and the two sides' shells
    h = 0.5 * fine
    u_core = np.arange(-core, core + 1e-9, h)
    u_shell = np.arange(SHELL_INNER_MM, SHELL_OUTER_MM + 1e-9, 1.0)
    u_all = np.concatenate([u_core, -u_shell, u_shell])
    kind = np.concatenate(
        [np.zeros(len(u_core), np.int8), np.ones(len(u_shell), np.int8), np.full(len(u_shell), 2)]
    )
    # through: the slices the needle's slab reaches, where the needle lies along them, else the
    # core's reach in the image plane
    tilt_through = abs(float(through @ volume.slice_normal))
    w_reach = max(core, tilt_through * slab + (1.0 - tilt_through) * core)
    if through_mm is not None:
        w_reach = min(w_reach, max(float(through_mm), 0.5 * fine))
    w_step = min(max(h, 0.5 * min(thickness, volume.slice_spacing_mm or thickness)), w_reach)
    w_all = np.arange(-w_reach, w_reach + 1e-9, w_step)
    offsets = (
        u_all[:, None, None] * across[None, None, :] + w_all[None, :, None] * through[None, None, :]
    ).reshape(-1, 3)
    kinds = np.repeat(kind, len(w_all))
    n_off = len(offsets)
    centres = point[None, :] + t_mm[:, None] * axis[None, :]
    if volume.uniform_spacing:
        # an affine map: the offsets' voxel steps once, added to each section's centre
        centre_vox = volume.patient_to_voxel(centres)
        linear = np.linalg.inv(volume.patient_from_voxel[:3, :3])
        vox = centre_vox[:, None, :] + (offsets @ linear.T)[None, :, :]
    else:
        pts = centres[:, None, :] + offsets[None, :, :]
        vox = volume.patient_to_voxel(pts.reshape(-1, 3)).reshape(len(t_mm), n_off, 3)
        centre_vox = volume.patient_to_voxel(centres)
    values = _trilinear(volume.hu, vox.reshape(-1, 3)).reshape(len(t_mm), n_off)
    # a section is inside the volume when its point on the axis is (the slab and the shells
    # are used as far as they reach)
    shape = np.array(volume.shape, dtype=np.float64)
    whole = np.all((centre_vox >= 0.0) & (centre_vox <= shape - 1), axis=1)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN sides beyond the volume
        core_v = np.where(np.isfinite(values[:, kinds == 0]), values[:, kinds == 0], -np.inf)
        peak = core_v.max(axis=1)
        sides = []
        for k in (1, 2):
            side = values[:, kinds == k]
            med = np.median(side, axis=1)  # NaN where a sample lies outside the volume
            partial = ~np.isfinite(med)
            if partial.any():
                med[partial] = np.nanmedian(side[partial], axis=1)
            sides.append(med)
        background = np.fmax(sides[0], sides[1])
        low = np.fmin(sides[0], sides[1])
    background = np.where(np.isfinite(background), background, peak)
    low = np.where(np.isfinite(low), low, background)
    with np.errstate(invalid="ignore"):
        excess = np.where(whole & np.isfinite(peak), peak - background, 0.0)
    return _Sections(np.where(np.isfinite(peak), peak, np.nan), excess, whole, background, low)


def needle_extent(
    volume: CTVolume,
    point: FloatArray,
    axis: FloatArray,
    known_t_mm: tuple[float, float],
    *,
    floor_hu: float = 0.0,
) -> Extent:
    """The needle's extent along ``point + t * axis`` (``axis`` a unit vector), followed out
    from ``known_t_mm`` (the part already known to be the needle) in both directions (see the
    module docstring).  ``floor_hu``: the least excess that counts as the needle's (the noise
    floor of the search)."""
    point = np.asarray(point, dtype=np.float64)
    axis = np.asarray(axis, dtype=np.float64) / float(np.linalg.norm(axis))
    step = SECTION_STEP_MM
    t_min, t_max = _line_in_volume(volume, point, axis, step)
    k_lo, k_hi = sorted(known_t_mm)
    # every SECTION_STEP_MM outside the known part, every KNOWN_STEP_MM inside it (where only
    # its plateau is needed), keeping one grid
    t = np.arange(math.floor(t_min / step) * step, t_max + 1e-9, step)
    inner = (t > k_lo + KNOWN_STEP_MM) & (t < k_hi - KNOWN_STEP_MM)
    every = max(1, round(KNOWN_STEP_MM / step))
    inner &= (np.arange(len(t)) % every) != 0
    t = t[~inner]
    sections = _sections(volume, point, axis, t)
    peak, excess, whole = sections.peak_hu, sections.excess_hu, sections.whole
    known = (t >= k_lo) & (t <= k_hi) & whole
    if not known.any():
        known = whole & (np.abs(t - 0.5 * (k_lo + k_hi)) <= 2.0)
    plateau = median(excess[known]) if known.any() else 0.0
    level = max(PRESENT_FRACTION * plateau, floor_hu)
    present = whole & (excess >= level)
    idx_known = np.flatnonzero(known)
    if idx_known.size == 0 or plateau <= 0:
        return Extent(k_lo, k_hi, False, False, plateau, 0.0, t, excess, present)
    # where the needle is absent, is its absence explained: does it still stand out of the
    # fainter side (an edge along one side raised the background), or has the background risen
    # around it (bone, a streak)?  Where neither, its signal is gone.
    with np.errstate(invalid="ignore"):
        stands_out = present | (peak - sections.low_background_hu >= level)
    hiding_rise = HIDDEN_RISE_FRACTION * (plateau - level)
    unexplained_mm = _unexplained_allowance_mm(volume, axis)
    background = sections.background_hu

    def signal_gone(last: int, near: int) -> bool:
        """Whether the needle's signal is gone, unexplained, for more than ``unexplained_mm``
        between its last section ``last`` and ``near``, where it comes back: the background's
        rise is over its median on the needle's last 2 mm before the absence."""
        lo_gap, hi_gap = sorted((last, near))
        gap = slice(lo_gap + 1, hi_gap)
        before = (
            present
            & (np.abs(t - t[last]) <= 2.0)
            & (np.sign(t - t[last]) != np.sign(t[near] - t[last]))
        )
        ref = median(background[before]) if before.any() else float(background[last])
        with np.errstate(invalid="ignore"):
            explained = stands_out[gap] | (background[gap] - ref >= hiding_rise)
        return _longest_run_mm(~explained, step) > unexplained_mm + 1e-9

    # runs of sections holding the needle: (first, last) indices
    run_starts, run_stops = true_runs(present)
    runs = list(zip(run_starts.tolist(), (run_stops - 1).tolist(), strict=True))
    first_whole, last_whole = int(np.flatnonzero(whole)[0]), int(np.flatnonzero(whole)[-1])

    def follow(start: int, direction: int) -> tuple[int, bool]:
        """The last section holding the needle from ``start`` outwards, and whether the needle
        still holds where the line leaves the volume."""
        last = start
        ordered = runs if direction > 0 else [(b, a) for a, b in reversed(runs)]
        for near, far in ordered:
            if direction * (far - last) <= 0:
                continue  # behind or inside what is already the needle
            if direction * (near - last) <= 1:
                last = far  # continues it
                continue
            gap_mm = abs(float(t[near] - t[last])) - step
            if signal_gone(last, near):
                break  # what comes back is something else
            reaches_edge = far in (first_whole, last_whole)
            lo_run, hi_run = min(near, far), max(near, far)
            run_mm = float(t[hi_run] - t[lo_run]) + step
            strong = median(excess[lo_run : hi_run + 1]) >= RESUME_FRACTION * plateau
            short = run_mm < RESUME_MM - 1e-9 and not reaches_edge
            if gap_mm > BRIDGE_MM + 1e-9:
                break
            if not strong or short:
                # a blip of the needle's level within an absence is part of the absence: the
                # needle resumes beyond it, or nowhere (without it, the absence would be
                # bridged to the same run)
                continue
            last = far
        return last, abs(last - (last_whole if direction > 0 else first_whole)) <= 1

    lo_idx, lo_edge = follow(int(idx_known[0]), -1)
    hi_idx, hi_edge = follow(int(idx_known[-1]), +1)
    span = slice(lo_idx, hi_idx + 1)
    return Extent(
        float(t[lo_idx]),
        float(t[hi_idx]),
        bool(lo_edge),
        bool(hi_edge),
        float(median(excess[span][present[span]])) if present[span].any() else plateau,
        float(median(peak[span][present[span]])) if present[span].any() else 0.0,
        t,
        excess,
        present,
    )


def _longest_run_mm(mask: NDArray[np.bool_], step: float) -> float:
    """The longest run of True in ``mask`` (sections ``step`` mm apart), in mm."""
    if not mask.any():
        return 0.0
    starts, ends = true_runs(mask)
    return float((ends - starts).max()) * step


def _unexplained_allowance_mm(volume: CTVolume, axis: FloatArray) -> float:
    """How long (mm along the axis) the needle's signal may be gone, unexplained by its
    background, within a bridged absence: ``UNEXPLAINED_MM``, plus, for a needle that crosses
    the slices of a stack with gaps between them, the length of its axis in one gap."""
    thickness = float(volume.slice_thickness_mm or volume.slice_spacing_mm or 1.0)
    between = max(0.0, float(volume.slice_spacing_mm or 0.0) - thickness)
    cos_n = abs(float(np.asarray(axis, dtype=np.float64) @ volume.slice_normal))
    return UNEXPLAINED_MM + (between / cos_n if cos_n > 0.1 else 0.0)


def signal_end_mm(
    volume: CTVolume,
    point: FloatArray,
    axis: FloatArray,
    t_end_mm: float,
    side: int,
    *,
    through_mm: float | None = None,
) -> float | None:
    """Where the needle's own signal on its axis falls to half near the end at ``t_end_mm``
    (``side`` +1: the end at larger ``t``, -1: at smaller), in mm along ``point + t * axis``:
    the excess of :func:`section_excess` (``through_mm`` as there), sampled every
    ``END_STEP_MM`` from ``END_INSIDE_MM`` inside the end to ``END_BEYOND_MM`` beyond it,
    crosses half of its median over the needle's last millimetres (2-7 mm inside); None where
    it does not."""
    point = np.asarray(point, dtype=np.float64)
    axis = np.asarray(axis, dtype=np.float64)
    offsets = np.arange(-END_INSIDE_MM, END_BEYOND_MM + 1e-9, END_STEP_MM)
    t = t_end_mm + side * offsets
    _, excess, whole = section_excess(volume, point, axis, t, through_mm=through_mm)
    inside = (offsets >= -7.0) & (offsets <= -2.0) & whole
    if inside.sum() < 5:
        return None
    half = 0.5 * median(excess[inside])
    if half <= 0:
        return None
    start = int(np.flatnonzero(inside)[-1])
    for a in range(start, len(t) - 1):
        if not whole[a + 1]:
            return None
        if excess[a] >= half > excess[a + 1]:
            f = (excess[a] - half) / (excess[a] - excess[a + 1])
            return float(t[a] + f * (t[a + 1] - t[a]))
    return None


def end_fall_mm(volume: CTVolume, end_mm: FloatArray, outward: FloatArray) -> float | None:
    """How far along the needle (mm) its signal on the axis takes to fall from three quarters
    to a quarter of its level 3-8 mm inside the end at ``end_mm`` (LPS), walking out along the
    unit ``outward`` from 3 mm inside (the excess of :func:`section_excess`, every
    ``END_STEP_MM``, to ``END_BEYOND_MM`` beyond the end); None where it does not fall so far.
    An end the image plane sees falls within a millimetre or so; a needle fading out of a
    slice as it crosses it falls over the slice profile's width divided by its slope."""
    offsets = np.arange(-END_INSIDE_MM, END_BEYOND_MM + 1e-9, END_STEP_MM)
    end = np.asarray(end_mm, dtype=np.float64)
    _, excess, whole = section_excess(volume, end, np.asarray(outward, dtype=np.float64), offsets)
    inside = (offsets <= -3.0) & whole
    if inside.sum() < 5:
        return None
    level = median(excess[inside])
    if level <= 0:
        return None
    walk = offsets >= -3.0
    below_3q = np.flatnonzero(walk & (excess < 0.75 * level))
    below_1q = np.flatnonzero(walk & (excess < 0.25 * level))
    if below_3q.size == 0 or below_1q.size == 0:
        return None
    return float(offsets[below_1q[0]] - offsets[below_3q[0]])


#: An end whose signal falls in two steps (:func:`end_shoulder_mm`): sampled this finely (mm)
#: from SHOULDER_INSIDE_MM inside the end; the step between holds at SHOULDER_LOW to
#: SHOULDER_HIGH of the needle's plateau for at least SHOULDER_MIN_MM, after the signal stood at
#: SHOULDER_FULL of it or more within SHOULDER_RISE_MM further in
SHOULDER_STEP_MM = 0.25
SHOULDER_INSIDE_MM = 12.0
SHOULDER_LOW = 0.25
SHOULDER_HIGH = 0.7
SHOULDER_FULL = 0.85
SHOULDER_MIN_MM = 2.0
SHOULDER_RISE_MM = 1.5
SHOULDER_NEAR_END_MM = 1.0
#: ... where the needle's brightest value falls at the first step by at least this share of its
#: excess's fall (the background beside it stays)
SHOULDER_PEAK_SHARE = 0.5
#: ... and the background beside it changes there by at most this share of the excess's fall
#: (at the skin a needle across thick tilted slices, whose signal the slices modulate along it,
#: can show both steps at once)
SHOULDER_BACKGROUND_SHARE = 0.3


def _slice_step_at(volume: CTVolume, points_mm: FloatArray) -> FloatArray:
    """The slice step (mm along the normal) at each of ``points_mm``: the stack length its
    nearest slice stands for (:attr:`~needlect.volume.CTVolume.slice_length_mm`)."""
    length = volume.slice_length_mm
    k = np.clip(np.rint(volume.patient_to_voxel(points_mm)[:, 0]), 0, length.size - 1)
    return np.asarray(length[k.astype(np.int64)], dtype=np.float64)


def end_shoulder_mm(
    volume: CTVolume,
    point: FloatArray,
    axis: FloatArray,
    t_end_mm: float,
    side: int,
    plateau_hu: float,
) -> float | None:
    """How far inside the end at ``t_end_mm`` (``side`` +1: the end at larger ``t``) the
    needle's signal on its axis first falls, where it falls in two steps: from the needle's
    plateau ``plateau_hu`` to a shoulder at about half of it, held for millimetres, and from
    there to nothing at the end; None where it falls once.

    A needle's own signal ends in one step, as sharp as the image plane's blur.  A shoulder is
    something thin that goes on along the axis past one of the steps (a bony ridge along the
    needle, or the needle's own partial volume in bone), whose excess over the soft tissue beside
    it is about half the needle's.  The end is then at either step, and which one the
    signal alone cannot say."""
    point = np.asarray(point, dtype=np.float64)
    axis = np.asarray(axis, dtype=np.float64)
    if plateau_hu <= 0:
        return None
    inside = np.arange(0.0, SHOULDER_INSIDE_MM + 1e-9, SHOULDER_STEP_MM)
    t = t_end_mm - side * inside
    sections = _sections(volume, point, axis, t)
    excess, whole = sections.excess_hu, sections.whole
    level = np.where(whole, excess / plateau_hu, np.nan)
    # the shoulder's outer edge: within SHOULDER_NEAR_END_MM of the end, the first section at
    # the shoulder's level (what lies beyond the end has fallen below it)
    near = np.flatnonzero(inside <= SHOULDER_NEAR_END_MM)
    start = next((int(i) for i in near if SHOULDER_LOW <= level[i] <= SHOULDER_HIGH), None)
    if start is None:
        return None
    stop = start
    while stop + 1 < len(t) and SHOULDER_LOW <= level[stop + 1] <= SHOULDER_HIGH:
        stop += 1
    run_mm = float(inside[stop] - inside[start])
    if run_mm < SHOULDER_MIN_MM:
        return None
    rise = (inside > inside[stop]) & (inside <= inside[stop] + SHOULDER_RISE_MM)
    with np.errstate(invalid="ignore"):
        if not np.any(level[rise] >= SHOULDER_FULL):
            return None
        # the first step: where the signal crosses midway between the shoulder and the
        # needle's level just inside it (over the millimetres past the rise)
        full_at = int(np.flatnonzero(rise & (level >= SHOULDER_FULL))[0])
        beyond = (inside >= inside[full_at]) & (inside <= inside[full_at] + 2.0)
        full = float(np.nanmedian(level[beyond]))
        shoulder = slice(start, stop + 1)
        mid = 0.5 * (float(np.median(level[shoulder])) + full)
        # the needle's own signal falls at the first step (its brightest value), not only its
        # excess, and the background beside it stays: where the needle passes from the air into
        # the body a clipped needle's excess halves as the background rises under it, and its
        # peak stays
        peak_drop = float(np.nanmedian(sections.peak_hu[beyond])) - float(
            np.nanmedian(sections.peak_hu[shoulder])
        )
        excess_drop = (full - float(np.median(level[shoulder]))) * plateau_hu
        background_change = abs(
            float(np.nanmedian(sections.background_hu[beyond]))
            - float(np.nanmedian(sections.background_hu[shoulder]))
        )
        if not peak_drop >= SHOULDER_PEAK_SHARE * excess_drop:
            return None
        if not background_change <= SHOULDER_BACKGROUND_SHARE * excess_drop:
            return None
        # nor where the slices change there (thicker slices past the first step show the
        # needle fainter): the step of the slices at the shoulder and past the rise the same
        steps = _slice_step_at(volume, point[None, :] + t[:, None] * axis[None, :])
        if not np.isclose(
            float(np.median(steps[shoulder])), float(np.median(steps[beyond])), rtol=0.1
        ):
            return None
    for a in range(stop, full_at):
        if level[a] < mid <= level[a + 1]:
            f = (mid - level[a]) / (level[a + 1] - level[a])
            return float(inside[a] + f * (inside[a + 1] - inside[a]))
    return float(inside[full_at])
