"""Step 1 of :mod:`needlect.detect`, the candidates: connected components of the voxels above a
level and their shape (:class:`Candidate`), merged where they continue each other along a line,
the metal line that a wider component holds, and a needle completed along its axis.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from needlect.detect.common import (
    IN_PLANE_HALF_WIDTH_MM,
    ExcessArray,
    FloatArray,
    column_max,
    column_min,
    cross3,
    median,
    perp_basis,
    true_runs,
)
from needlect.detect.excess import Bright
from needlect.volume import CTVolume

IN_PLANE_RMS_MM = 2.5


MIN_LENGTH_MM = 10.0
MIN_ASPECT = 8.0


#: A component that is not needle-like as a whole but holds a straight line carrying at least
#: this share of its signal is that line (:func:`_line_within`): a needle joined to what it
#: touches (an ECG lead on the skin where the needle crosses it, a wire, a clip, a bone's shell
#: at its tip: across 7-10 mm slices a shell of cortical bone holds more signal than the needle,
#: whose line holds 30-41 % of it).  A plate or an extruded edge holds lines too, but fills the
#: needle tube evenly across it: its RMS distance from the line is near the tube's half-width
#: over sqrt(3) (0.58 of it), a needle's well inside it.  A line is taken only below
#: ``LINE_FILL``.
LINE_SHARE = 0.3
LINE_FILL = 0.45
#: ... and what the line leaves of the component is another object: it reaches at least
#: ``LINE_APART`` tube half-widths from the line, each direction across it in its own
#: half-width (:func:`_tube_radius`: a wire leaving the needle, the cortex of a vertebral body
#: that a needle's tip lies in; the fringe of a thick edge cut down to a line stays within 1.6 of
#: them), and lies beside at most
#: ``LINE_BESIDE`` of the line's length (2 mm bins along it: a wire touches the needle at one
#: place, while the rest of a plate runs beside its line all along)
LINE_APART = 2.5
LINE_BESIDE = 0.35
#: Line hypotheses tried per component, scored on at most this many of its voxels.
LINE_TRIALS = 16
LINE_SAMPLE = 800


@dataclass(frozen=True)
class Candidate:
    """A connected group of bright voxels and its shape."""

    voxels: NDArray[np.int64]  # (N, 3) voxel indices (slice, row, col)
    points_mm: FloatArray  # (N, 3) LPS mm
    excess: FloatArray  # (N,) thin-structure excess (HU above the in-plane surroundings)
    centre_mm: FloatArray
    axis: FloatArray  # unit principal direction (sign arbitrary)
    length_mm: float
    width_mm: float  # RMS distance from the principal axis
    width_limit_ok: bool = True  # thin enough across the axis in both directions (see below)
    level: float = 0.0  # the excess level the component was thresholded at

    @property
    def aspect(self) -> float:
        return self.length_mm / max(self.width_mm, 1e-6)

    @property
    def is_needle_like(self) -> bool:
        return self.length_mm >= MIN_LENGTH_MM and self.aspect >= MIN_ASPECT and self.width_limit_ok

    @property
    def score(self) -> float:
        """How needle-like: the total excess above the component's level (metal signal) times the
        capped aspect ratio, so a strong long line beats faint edges of anatomy (or of the bed lit
        by a streak) that happen to be straight and only just pass the level."""
        return float(np.sum(np.clip(self.excess - self.level, 0.0, None))) * min(self.aspect, 20.0)


def _principal(
    points: FloatArray, weights: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    w = np.clip(weights, 1e-6, None)
    centre = (points * w[:, None]).sum(axis=0) / w.sum()
    d = points - centre
    cov = (d * w[:, None]).T @ d / w.sum()
    evals, evecs = np.linalg.eigh(cov)
    return centre, evecs[:, -1], evals[::-1]


#: The thresholded needle's line where something touching it joined its component
#: (:func:`core_line`): a voxel lies on a line within CORE_IN_PLANE_MM and a pixel of it in the
#: image plane and within half a slice width and CORE_ACROSS_MM across the slices; the lines
#: tried pass through two of the CORE_TRIED brightest voxels, at least half the component's
#: length apart.
CORE_IN_PLANE_MM = 0.5
CORE_ACROSS_MM = 0.25
CORE_TRIED = 48
#: ... looked for only where the voxels on the principal line carry less than
#: CORE_MAX_ON_SHARE of the component's excess, and taken only where it carries more and is
#: turned more than CORE_MIN_TURN_DEG from the principal line: the axis fit finds the needle
#: from a start that close (bone or a skull around the needle leaves voxels off the line without
#: turning it)
CORE_MAX_ON_SHARE = 0.8
CORE_MIN_TURN_DEG = 1.0


def _tube_radius(
    volume: CTVolume,
    points: FloatArray,
    centre: FloatArray,
    axis: FloatArray,
    half: tuple[float, float],
) -> FloatArray:
    """How far ``points`` (LPS mm) lie from the line ``centre + t axis`` in units of the
    ellipse of half-widths ``half`` (across the axis towards the slice normal, and in the image
    plane; mm): 1 on the ellipse."""
    e1, e2 = perp_basis(axis, volume.slice_normal)
    rel = points - centre
    return np.asarray(np.sqrt(((rel @ e1) / half[0]) ** 2 + ((rel @ e2) / half[1]) ** 2))


def _within(
    volume: CTVolume,
    points: FloatArray,
    centre: FloatArray,
    axis: FloatArray,
    half: tuple[float, float],
) -> NDArray[np.bool_]:
    """Which of ``points`` (LPS mm) lie within the ellipse of half-widths ``half`` around the
    line ``centre + t axis`` (:func:`_tube_radius`)."""
    return np.asarray(_tube_radius(volume, points, centre, axis, half) <= 1.0)


def core_line(volume: CTVolume, cand: Candidate) -> Candidate:
    """``cand`` with its centre and axis those of its core, where much of its signal lies off its
    principal line: of the lines through two of its brightest voxels, the one whose voxels on it
    carry the most excess, fitted again (principal line, by excess) to the voxels on it.

    A thin wire or a clip that touches the needle at the threshold joins its component and turns
    the component's principal line towards itself (by 7° where a wire as bright as the needle
    crosses over it 4 mm across 3 mm slices); the axis fit starts from that line and may not find
    its way back onto the needle.  The needle is the most of the component's signal along one
    line.  Where the principal line holds ``CORE_MAX_ON_SHARE`` of the signal, or the core's
    holds no more or is within ``CORE_MIN_TURN_DEG`` of it, this is ``cand`` itself."""
    points, weights = cand.points_mm, np.asarray(cand.excess, dtype=np.float64)
    thickness = float(volume.slice_thickness_mm or volume.slice_spacing_mm or 1.0)
    half = (
        0.5 * max(thickness, volume.slice_spacing_mm) + CORE_ACROSS_MM,
        CORE_IN_PLANE_MM + float(max(volume.pixel_spacing_mm)),
    )
    off = ~_within(volume, points, cand.centre_mm, cand.axis, half)
    total = float(weights.sum())
    if total <= 0 or float(weights[~off].sum()) >= CORE_MAX_ON_SHARE * total:
        return cand
    t = (points - cand.centre_mm) @ cand.axis
    tried = np.argsort(weights)[::-1][:CORE_TRIED]
    best, best_score = None, -1.0
    for k, i in enumerate(tried):
        for j in tried[k + 1 :]:
            if abs(t[i] - t[j]) < 0.5 * cand.length_mm:
                continue
            axis = points[j] - points[i]
            axis = axis / float(np.linalg.norm(axis))
            on = _within(volume, points, points[i], axis, half)
            score = float(weights[on].sum())
            if score > best_score:
                best, best_score = on, score
    if best is None or best.sum() < 3:
        return cand
    centre, axis, _ = _principal(points[best], weights[best])
    for _ in range(3):
        on = _within(volume, points, centre, axis, half)
        if on.sum() < 3 or np.array_equal(on, best):
            break
        best = on
        centre, axis, _ = _principal(points[best], weights[best])
    turn_deg = math.degrees(math.acos(min(1.0, abs(float(axis @ cand.axis)))))
    gained = float(weights[best].sum()) > float(weights[~off].sum())
    if turn_deg <= CORE_MIN_TURN_DEG or not gained:
        return cand
    return replace(cand, centre_mm=centre, axis=axis)


def make_candidate(
    volume: CTVolume, excess: ExcessArray, voxels: NDArray[np.int64], level: float = 0.0
) -> Candidate:
    points = volume.voxel_indices_to_patient(voxels)
    ex = excess[voxels[:, 0], voxels[:, 1], voxels[:, 2]].astype(np.float64)
    centre, axis, _ = _principal(points, ex)
    t = (points - centre) @ axis
    perp = points - centre - np.outer(t, axis)
    width = float(np.sqrt(np.mean(np.sum(perp**2, axis=1))))
    voxel_len = float(min(volume.pixel_spacing_mm))
    length = float(t.max() - t.min()) + voxel_len
    # Thin in both directions across the axis: in the image plane a needle is blurred by the
    # kernel only (RMS <= 2.5 mm), across the slices by the slice profile and its sampling.  A
    # plate (the bed's carbon skin, a table edge) is long and thin in one direction only.
    e1, e2 = perp_basis(axis, volume.slice_normal)
    rms1 = float(np.sqrt(np.mean((perp @ e1) ** 2)))
    rms2 = float(np.sqrt(np.mean((perp @ e2) ** 2)))
    thickness = float(volume.slice_thickness_mm or volume.slice_spacing_mm or 1.0)
    through = 0.5 * thickness + 0.85 * volume.slice_spacing_mm + 1.0
    sin_n = float(np.linalg.norm(cross3(axis, volume.slice_normal)))
    limit1 = IN_PLANE_RMS_MM + max(0.0, through - IN_PLANE_RMS_MM) * sin_n
    thin = rms1 <= limit1 and rms2 <= IN_PLANE_RMS_MM
    # A straight bright line running through the whole stack close to the slice normal, from the
    # first slice to the last, has no end inside the scan: it is an edge of something extruded
    # along the table (a bone or table edge), and a needle there would have no tip to measure.
    n = volume.n_slices
    through_stack = (
        n >= 3
        and int(voxels[:, 0].min()) == 0
        and int(voxels[:, 0].max()) == n - 1
        and abs(float(axis @ volume.slice_normal)) > np.cos(np.radians(45.0))
    )
    return Candidate(
        voxels, points, ex, centre, axis, length, width, thin and not through_stack, level
    )


def _merge_collinear(
    cands: list[Candidate], volume: CTVolume, excess: ExcessArray
) -> list[Candidate]:
    """Merge components that continue each other along one line (gap < 2 slice spacings).

    Over and over, in order of decreasing length, the first candidate of at least 3 mm that has
    a continuation (the first later candidate whose points lie close to its axis and continue it
    along the axis, :func:`_continues`) is merged with it, until none has one.

    Without testing every pair again after each merge: a thin-sliced stack can give several
    hundred noise specks, and the pairs of those took minutes.  A candidate whose later
    candidates were all found not to continue it is only tested again against the merged
    candidates made since (the others are unchanged, and still after it: the sort is stable),
    and a candidate's first test against all later ones is done at once, with bounds that set
    aside exactly the ones that cannot pass (:func:`_first_continuation`).  The merges are those
    of testing every pair in order after every merge.

    The limits grow with the slice spacing where ``a`` lies (:func:`_local_spacing_mm`): a
    needle that crosses the slices obliquely continues in the next slice by up to a spacing off
    the axis of its piece in one slice.
    """
    pixel_mm = max(volume.pixel_spacing_mm)
    made = 0  # merges so far
    serial: dict[int, int] = {}  # id of a merged candidate in ``cands`` -> merges when made
    scanned: dict[int, int] = {}  # id -> merges when no later candidate continued it
    gone: list[Candidate] = []  # merged away: held so that their ids are not reused
    while len(cands) > 1:
        cands.sort(key=lambda c: -c.length_mm)
        # the merged candidates by position, newest first within the test below
        newer = sorted(
            ((serial[id(c)], k) for k, c in enumerate(cands) if id(c) in serial), reverse=True
        )
        hit: tuple[int, int] | None = None
        for i, a in enumerate(cands):
            if a.length_mm < 3.0:
                continue
            off_limit, gap_limit = _merge_limits(volume, a, pixel_mm)
            if id(a) in scanned:
                since = scanned[id(a)]
                later_new = []
                for ser, k in newer:
                    if ser <= since:
                        break
                    if k > i:
                        later_new.append(k)
                later_new.sort()
                j = next(
                    (k for k in later_new if _continues(a, cands[k], off_limit, gap_limit)), None
                )
            else:
                first = _first_continuation(a, cands[i + 1 :], off_limit, gap_limit)
                j = None if first is None else i + 1 + first
            if j is not None:
                hit = (i, j)
                break
            scanned[id(a)] = made
        if hit is None:
            break
        i, j = hit
        a, b = cands[i], cands[j]
        merged = make_candidate(volume, excess, np.concatenate([a.voxels, b.voxels]), a.level)
        made += 1
        for c in (a, b):
            serial.pop(id(c), None)
            scanned.pop(id(c), None)
        gone.extend((a, b))
        serial[id(merged)] = made
        cands[i] = merged
        del cands[j]
    return cands


def _local_spacing_mm(volume: CTVolume, cand: Candidate) -> float:
    """The slice spacing where ``cand`` lies: the median on an evenly spaced stack, else the
    largest length along the normal that a slice stands for (``slice_length_mm``) over its slices
    and their neighbours (a head reconstructed as 4 mm slices every 4 mm and 7 mm ones every
    7 mm: a needle in the 7 mm part steps 7 mm from slice to slice)."""
    if volume.uniform_spacing:
        return volume.slice_spacing_mm
    k = cand.voxels[:, 0]
    lo, hi = max(int(k.min()) - 1, 0), min(int(k.max()) + 1, volume.n_slices - 1)
    return float(np.max(volume.slice_length_mm[lo : hi + 1]))


def _merge_limits(volume: CTVolume, a: Candidate, pixel_mm: float) -> tuple[float, float]:
    """:func:`_merge_collinear`'s limits for a continuation of ``a`` (mm): how far off its axis
    (``2 + spacing``) and how far beyond it along the axis (``2 * max(spacing, pixel) + 1``)."""
    spacing = _local_spacing_mm(volume, a)
    return 2.0 + spacing, 2.0 * max(spacing, pixel_mm) + 1.0


def _continues(a: Candidate, b: Candidate, off_limit: float, gap_limit: float) -> bool:
    """Whether ``b`` continues ``a``: its points lie close to ``a``'s axis (median distance at
    most ``off_limit``) and the gap between them along it is at most ``gap_limit``."""
    rel = b.points_mm - a.centre_mm
    t = rel @ a.axis
    ta = (a.points_mm - a.centre_mm) @ a.axis
    if max(float(t.min() - ta.max()), float(ta.min() - t.max()), 0.0) > gap_limit:
        return False
    off = np.linalg.norm(rel - np.outer(t, a.axis), axis=1)
    if 2 * int(np.count_nonzero(off <= off_limit)) < off.size:
        return False  # fewer than half within the limit: the median is beyond it
    return median(off) <= off_limit


#: How far the bounds of :func:`_first_continuation`, computed for many candidates at once, are
#: kept from the limits (mm): far beyond the rounding by which they can differ from
#: :func:`_continues`'s own numbers, so a candidate they set aside would fail it too.
_BOUND_MARGIN_MM = 1e-6


def _first_continuation(
    a: Candidate, later: list[Candidate], off_limit: float, gap_limit: float
) -> int | None:
    """The index of the first of ``later`` that continues ``a`` (:func:`_continues`), or None.

    Every later candidate's distances from the axis and its extent along it are computed at
    once; one with fewer than half of its points within ``off_limit`` (so its median distance
    is beyond it) or whose extent leaves a gap over ``gap_limit`` cannot pass, and only the
    others are tested."""
    if not later:
        return None
    sizes = np.array([len(c.points_mm) for c in later])
    starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
    rel = np.concatenate([c.points_mm for c in later]) - a.centre_mm
    t = rel @ a.axis
    off = np.linalg.norm(rel - np.outer(t, a.axis), axis=1)
    # a median within the limit needs at least half of the points within it
    close = np.add.reduceat((off <= off_limit + _BOUND_MARGIN_MM).astype(np.int64), starts)
    t_lo, t_hi = np.minimum.reduceat(t, starts), np.maximum.reduceat(t, starts)
    ta = (a.points_mm - a.centre_mm) @ a.axis
    gap = np.maximum(np.maximum(t_lo - ta.max(), ta.min() - t_hi), 0.0)
    maybe = (2 * close >= sizes) & (gap <= gap_limit + _BOUND_MARGIN_MM)
    for k in np.flatnonzero(maybe):
        if _continues(a, later[int(k)], off_limit, gap_limit):
            return int(k)
    return None


def _tube_half_widths(volume: CTVolume, axis: FloatArray) -> tuple[float, float]:
    """Half-widths (across the axis towards the slice normal, and in the image plane) of the tube
    that holds a needle's thresholded voxels: the in-plane blur plus a pixel, widened towards the
    slice normal by the slice profile and its sampling as the axis leaves the slice plane."""
    pix = float(max(volume.pixel_spacing_mm))
    thickness = float(volume.slice_thickness_mm or volume.slice_spacing_mm or 1.0)
    through = 0.5 * thickness + 0.85 * volume.slice_spacing_mm + 1.0
    a_in = IN_PLANE_HALF_WIDTH_MM + pix
    sin_n = float(np.linalg.norm(cross3(axis, volume.slice_normal)))
    return a_in + max(0.0, through - a_in) * sin_n, a_in


def _follow_chain(start: float, ts: FloatArray, gap: float) -> float:
    """Walk outwards from ``start`` through the increasing positions ``ts`` while consecutive
    positions are at most ``gap`` apart; the last position reached."""
    steps = np.diff(np.concatenate([[start], ts]))
    cut = np.flatnonzero(steps > gap)
    n = int(cut[0]) if cut.size else int(ts.size)
    return float(ts[n - 1]) if n > 0 else start


def complete_needle(
    volume: CTVolume, excess: ExcessArray, bright: Bright, cand: Candidate, low: float
) -> Candidate:
    """The whole needle of which ``cand`` is the brightest part: hysteresis along its axis.

    A thin needle's brightest voxel changes along its length with the position of its axis
    relative to the pixel and slice grid (a 0.9 mm needle centred on a pixel column in an
    extended-HU scan peaks at twice the value of one straddling two columns), so at the level
    that singles it out only pieces of it may pass.  Starting from ``cand``, voxels inside the
    needle's tube whose excess is at least half of the candidate's median excess (and ``low``,
    the noise floor) are added as long as they continue the needle along its axis with gaps of
    at most two pixels, plus one slice spacing as far as the axis crosses the slices.  The axis
    is refitted after every step, so a piece's coarse axis only has to hold over one gap.

    Half of the needle's own typical signal, not of the level, keeps out what continues a
    saturated needle more faintly: a metal streak along its line, the edge of a rib or of the
    bed lit by a streak.  ``low`` must not be below ``bright``'s floor.
    """
    typical = median(cand.excess)
    low = max(low, 0.5 * typical)
    idx = bright.voxels_at_least(low)
    if len(idx) <= len(cand.voxels):
        return cand
    pts = volume.voxel_indices_to_patient(idx)
    pix = float(max(volume.pixel_spacing_mm))
    current = cand
    member = np.zeros(len(idx), dtype=bool)
    for _ in range(50):
        half_u, half_v = _tube_half_widths(volume, current.axis)
        # consecutive voxels of a line are a pixel or two apart in a slice, and one slice plane
        # apart (along the axis) where it crosses the slices
        cos_n = abs(float(current.axis @ volume.slice_normal))
        gap = 2.0 * pix + 1.0 + volume.slice_spacing_mm * cos_n
        e1, e2 = perp_basis(current.axis, volume.slice_normal)
        rel = pts - current.centre_mm
        t = rel @ current.axis
        inside = ((rel @ e1) / half_u) ** 2 + ((rel @ e2) / half_v) ** 2 <= 1.0
        tc = (current.points_mm - current.centre_mm) @ current.axis
        lo, hi = float(tc.min()), float(tc.max())
        ts = np.sort(t[inside])
        hi = _follow_chain(hi, ts[ts > hi], gap)
        lo = -_follow_chain(-lo, -ts[ts < lo][::-1], gap)
        new_member = inside & (t >= lo - 1e-9) & (t <= hi + 1e-9)
        if np.array_equal(new_member, member):
            break
        member = new_member
        vox = _unique_voxels(
            np.concatenate([cand.voxels, idx[member].astype(np.int64)]), excess.shape
        )
        current = make_candidate(volume, excess, vox, cand.level)
    return current


#: The whole needle's ends are where its voxels lie on its line: a stretch at an end whose
#: voxels spread across the line in the image plane (their signal-weighted standard deviation
#: across it, in ``END_BIN_MM`` bins along it, over ``SPREAD_MM`` plus ``SPREAD_PIXELS``
#: pixels) is what the needle touches there, a bone's wall or a shell that crosses its line,
#: not the needle (:func:`without_spread_ends`).  A needle's voxels lie within a pixel of its
#: line (a standard deviation of 0.2-0.5 mm on 0.8 mm pixels), a wall across it fills the
#: needle tube (1.6-1.8 mm).
END_BIN_MM = 2.0
SPREAD_MM = 0.6
SPREAD_PIXELS = 0.6
#: ... and a stretch at an end that spreads ends where at least this many narrow bins follow
#: (a few voxels of a shell's far side may lie narrow beyond it)
END_RUN_BINS = 3


def without_spread_ends(volume: CTVolume, excess: ExcessArray, cand: Candidate) -> Candidate:
    """``cand`` without the stretches at its ends whose voxels spread across its line in the
    image plane (``SPREAD_MM``, ``SPREAD_PIXELS``): completed along its axis at half its level
    (:func:`complete_needle`), a needle whose tip touches a bone's shell goes on through the
    shell's walls, which cross its line, as far as they reach.  Where its signal goes on, the
    needle's extent (:func:`needlect.detect.extent.needle_extent`) follows it from here.

    ``cand`` itself where no end spreads, or where what would be left is shorter than half of it
    or than ``MIN_LENGTH_MM``."""
    pts = cand.points_mm
    _, e2 = perp_basis(cand.axis, volume.slice_normal)
    rel = pts - cand.centre_mm
    t = rel @ cand.axis
    u = rel @ e2
    w = np.clip(cand.excess - cand.level, 0.0, None) + 1.0
    lo = float(t.min())
    n_bins = max(1, math.ceil((float(t.max()) - lo) / END_BIN_MM))
    bins = np.minimum(((t - lo) / END_BIN_MM).astype(np.int64), n_bins - 1)
    sw = np.bincount(bins, w, n_bins)
    filled = sw > 0
    mean = np.bincount(bins, w * u, n_bins) / np.where(filled, sw, 1.0)
    var = np.bincount(bins, w * (u - mean[bins]) ** 2, n_bins) / np.where(filled, sw, 1.0)
    limit = SPREAD_MM + SPREAD_PIXELS * float(max(volume.pixel_spacing_mm))
    # runs of narrow bins among the filled ones (a needle across thick slices leaves bins
    # empty between its pieces); the needle is from the first run of END_RUN_BINS to the last
    order = np.flatnonzero(filled)
    narrow = np.sqrt(var[order]) <= limit
    starts, stops = true_runs(narrow)
    long_runs = (stops - starts) >= END_RUN_BINS
    if not long_runs.any():
        return cand
    first, last = int(order[starts[long_runs][0]]), int(order[stops[long_runs][-1] - 1])
    if first == int(order[0]) and last == int(order[-1]):
        return cand
    keep = (bins >= first) & (bins <= last)
    kept = t[keep]
    span = float(kept.max() - kept.min())
    if span < max(MIN_LENGTH_MM, 0.5 * cand.length_mm) or np.count_nonzero(keep) < 3:
        return cand
    return make_candidate(volume, excess, cand.voxels[keep], cand.level)


def _unique_voxels(voxels: NDArray[np.int64], shape: tuple[int, ...]) -> NDArray[np.int64]:
    """``np.unique(voxels, axis=0)`` of ``(M, 3)`` voxel indices inside a volume of ``shape``:
    the same rows in the same (raster) order, through their flat indices (numpy's row-wise
    unique sorts structured records, several times slower)."""
    flat = np.ravel_multi_index((voxels[:, 0], voxels[:, 1], voxels[:, 2]), shape)
    return np.stack(np.unravel_index(np.unique(flat), shape), axis=1).astype(np.int64)


def find_candidates(
    volume: CTVolume,
    level: float,
    excess: ExcessArray,
    bright: Bright | None = None,
    *,
    line_metal_hu: float | None = None,
    ideal_direction: FloatArray | None = None,
) -> list[Candidate]:
    """Connected components of voxels whose thin-structure excess is at least ``level`` HU,
    merged along lines (``bright``, when given, must hold every voxel at or above ``level``).
    With ``line_metal_hu``, a component that is not needle-like is replaced by the metal line
    it holds, if it holds one whose metal signal reaches that (:func:`_line_within`)."""
    if bright is None or level < bright.floor:
        bright = Bright.of(excess, level)
    sel = bright.voxels_at_least(level)
    if sel.size == 0:
        return []
    # label only the bounding box of the selected voxels (same components, a fraction of the work)
    start = column_min(sel)
    size = column_max(sel) - start + 1
    mask = np.zeros(tuple(int(n) for n in size), dtype=bool)
    local = sel - start
    mask[local[:, 0], local[:, 1], local[:, 2]] = True
    import cc3d  # imported here: needlect's start-up does not pay for it

    labels, n = cc3d.connected_components(mask, connectivity=26, return_N=True)
    if n == 0:
        return []
    lab = labels[local[:, 0], local[:, 1], local[:, 2]]
    idx = sel
    order = np.argsort(lab, kind="stable")
    idx, lab = idx[order], lab[order]
    splits = np.flatnonzero(np.diff(lab)) + 1
    groups = np.split(idx, splits)
    cands = [
        make_candidate(volume, excess, g.astype(np.int64), level) for g in groups if len(g) >= 2
    ]
    if line_metal_hu is not None:
        cands = [
            _line_within(volume, excess, c, line_metal_hu, ideal_direction) or c for c in cands
        ]
    return _merge_collinear(cands, volume, excess)


def in_tube(volume: CTVolume, points: FloatArray, centre: FloatArray, axis: FloatArray) -> Any:
    """Which of ``points`` lie inside the needle tube (:func:`_tube_half_widths`) of the line
    through ``centre`` along ``axis``."""
    return _within(volume, points, centre, axis, _tube_half_widths(volume, axis))


def _line_within(
    volume: CTVolume,
    excess: ExcessArray,
    cand: Candidate,
    least_metal_hu: float,
    ideal_direction: FloatArray | None = None,
) -> Candidate | None:
    """The needle-like metal line that ``cand``, not needle-like itself, holds, or None.

    A needle that touches another bright object (an ECG lead lying on the skin where the needle
    crosses it, a wire or a clip beside it, a bone's shell at its tip) is one connected component
    with it, too wide to be a needle.  The line through two of its brighter voxels whose needle
    tube holds the most signal (``LINE_TRIALS`` deterministic tries), refined three times by the
    principal axis of what the tube holds, is the needle when it is needle-like, metal (its
    :func:`metal_signal_hu` at least ``least_metal_hu``), concentrated on its axis
    (``LINE_FILL``), carries at least ``LINE_SHARE`` of the component's signal above its level,
    and what it leaves of the component is another object (``LINE_APART``, ``LINE_BESIDE``).
    Where that line is not, and ``ideal_direction`` (a unit vector) is known, the line along it
    through one of the brighter voxels whose tube holds the most signal is tried the same way:
    a bone's shell that holds more signal than the needle holds lines of its own.
    """
    if cand.is_needle_like or cand.length_mm < MIN_LENGTH_MM or len(cand.voxels) < 10:
        return None
    pts = cand.points_mm
    weight = np.clip(cand.excess - cand.level, 0.0, None) + 1.0
    rng = np.random.default_rng(0)
    n = len(pts)
    sample = rng.choice(n, LINE_SAMPLE, replace=False) if n > LINE_SAMPLE else np.arange(n)
    brighter = sample[np.argsort(-weight[sample], kind="stable")[: max(10, sample.size // 2)]]
    best_signal, best_pair = -1.0, None
    for _ in range(LINE_TRIALS):
        i, j = rng.choice(brighter, 2, replace=False)
        d = pts[j] - pts[i]
        span = float(np.linalg.norm(d))
        if span < 0.5 * MIN_LENGTH_MM:
            continue
        signal = float(weight[sample][in_tube(volume, pts[sample], pts[i], d / span)].sum())
        if signal > best_signal:
            best_signal, best_pair = signal, (int(i), d / span)
    starts = [best_pair] if best_pair is not None else []
    if ideal_direction is not None:
        seeds = brighter[:: max(1, brighter.size // LINE_TRIALS)][:LINE_TRIALS]
        signals = [
            float(weight[sample][in_tube(volume, pts[sample], pts[i], ideal_direction)].sum())
            for i in seeds
        ]
        starts.append((int(seeds[int(np.argmax(signals))]), ideal_direction))
    for i, direction in starts:
        found = _line_from(volume, excess, cand, pts[i], direction)
        if found is not None and _is_line_within(volume, cand, *found, weight, least_metal_hu):
            return found[0]
    return None


def _line_from(
    volume: CTVolume, excess: ExcessArray, cand: Candidate, point: FloatArray, axis: FloatArray
) -> tuple[Candidate, NDArray[np.bool_]] | None:
    """What the needle tube of the line ``point + t axis`` holds of ``cand``, refined three
    times by its principal axis, and which of ``cand``'s voxels that is; None where it holds
    less than two voxels."""
    pts = cand.points_mm
    inside = in_tube(volume, pts, point, axis)
    for _ in range(3):
        if np.count_nonzero(inside) < 2:
            return None
        line = make_candidate(volume, excess, cand.voxels[inside], cand.level)
        inside = in_tube(volume, pts, line.centre_mm, line.axis)
    if np.count_nonzero(inside) < 2:
        return None
    return make_candidate(volume, excess, cand.voxels[inside], cand.level), inside


def _is_line_within(
    volume: CTVolume,
    cand: Candidate,
    line: Candidate,
    inside: NDArray[np.bool_],
    weight: FloatArray,
    least_metal_hu: float,
) -> bool:
    """Whether ``line``, cut from ``cand`` (its voxels ``inside``; ``cand``'s weigh
    ``weight``), is the needle it holds: the tests of :func:`_line_within`."""
    pts = cand.points_mm
    if not line.is_needle_like or weight[inside].sum() < LINE_SHARE * weight.sum():
        return False
    if _tube_fill(volume, line) > LINE_FILL:
        return False
    rest = pts[~inside]
    half = _tube_half_widths(volume, line.axis)
    apart = _tube_radius(volume, rest, line.centre_mm, line.axis, half)
    if (float(apart.max()) if apart.size else 0.0) < LINE_APART:
        return False
    if _beside(line, rest) > LINE_BESIDE:
        return False
    return metal_signal_hu(volume, line) >= least_metal_hu


def _beside(line: Candidate, rest_mm: FloatArray, bin_mm: float = 2.0) -> float:
    """The share of ``line``'s length (in ``bin_mm`` bins along its axis) beside which lie some
    of the points ``rest_mm``."""
    t = (line.points_mm - line.centre_mm) @ line.axis
    lo, hi = float(t.min()), float(t.max())
    n_bins = max(1, math.ceil((hi - lo) / bin_mm))
    t_rest = (rest_mm - line.centre_mm) @ line.axis
    t_rest = t_rest[(t_rest >= lo) & (t_rest <= hi)]
    if t_rest.size == 0:
        return 0.0
    bins = np.minimum(((t_rest - lo) / bin_mm).astype(np.int64), n_bins - 1)
    return float(np.unique(bins).size) / n_bins


def _tube_fill(volume: CTVolume, line: Candidate) -> float:
    """How evenly ``line``'s signal fills its needle tube: the larger, over the two directions
    across its axis, of its signal-weighted RMS distance from the axis over the tube's half-width
    that way (0.58 for a tube filled evenly, as a plate fills it)."""
    half_u, half_v = _tube_half_widths(volume, line.axis)
    e1, e2 = perp_basis(line.axis, volume.slice_normal)
    rel = line.points_mm - line.centre_mm
    w = np.clip(line.excess - line.level, 0.0, None) + 1.0
    rms_u = math.sqrt(float(np.sum(w * (rel @ e1) ** 2) / w.sum()))
    rms_v = math.sqrt(float(np.sum(w * (rel @ e2) ** 2) / w.sum()))
    return max(rms_u / half_u, rms_v / half_v)


def metal_signal_hu(volume: CTVolume, cand: Candidate) -> float:
    """What ``cand`` stands above soft tissue as metal would (HU): the median over its voxels
    of its thin-structure excess, but at most its HU above soft tissue.  The excess alone
    overstates it in air: anything denser than air, a 100 HU table edge or plastic line, stands
    about 1100 HU above it, while metal stands far above soft tissue as well."""
    from needlect.detect.measure import SOFT_TISSUE_HU  # measure.py imports this module

    vx = cand.voxels
    hu = volume.hu[vx[:, 0], vx[:, 1], vx[:, 2]].astype(np.float64)
    return median(np.minimum(cand.excess, hu - SOFT_TISSUE_HU))
