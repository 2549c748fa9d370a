"""Steps 1 and 2 of :mod:`needlect.detect`: the thin-structure excess, the thresholds taken from
the data, the connected components merged along a line, the choice of the needle by its shape,
its completion along its axis, and the search on a copy binned 2x2 first.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from needlect.detect.axis import saturation_level
from needlect.detect.box import block_around
from needlect.detect.common import (
    IN_PLANE_HALF_WIDTH_MM,
    ExcessArray,
    FloatArray,
    Region,
    column_max,
    column_min,
    cross3,
    median,
    perp_basis,
    region_between,
)
from needlect.errors import NeedleNotFoundError
from needlect.volume import CTVolume

LEVEL_FRACTIONS = (0.5, 0.35, 0.25, 0.15)
THIN_MAX_MM = 6.0
IN_PLANE_RMS_MM = 2.5


MIN_LENGTH_MM = 10.0
MIN_ASPECT = 8.0
AMBIGUITY_RATIO = 0.7
#: Metal first: a needle-like candidate whose metal signal (:func:`metal_signal_hu`) is below
#: this share of what a metal needle stands above soft tissue at the least in the volume's
#: slices (:func:`needlect.detect.measure.expected_metal_excess_hu`) is not metal (a table's
#: or a bone's edge, a plastic line, a streak), and neither competes with nor makes ambiguous
#: a candidate that is.  Half the share below which a measured needle is refused as not metal
#: (``NOT_METAL_FRACTION``): the choice only sets aside what is clearly not metal, also on the
#: binned copy, whose 2x2 averaging lowers a thin needle's peak.
METAL_CHOICE_FRACTION = 0.15


#: A component that is not needle-like as a whole but holds a straight line carrying at least
#: this share of its signal is that line (:func:`_line_within`): a needle joined to what it
#: touches (an ECG lead on the skin where the needle crosses it, a wire, a clip).  A plate or
#: an extruded edge holds lines too, but each carries half of its signal or less, and fills the
#: needle tube evenly across it: its RMS distance from the line is near the tube's half-width
#: over sqrt(3) (0.58 of it), a needle's well inside it.  A line is taken only below
#: ``LINE_FILL``.
LINE_SHARE = 0.6
LINE_FILL = 0.45
#: ... and what the line leaves of the component is another object: it reaches at least
#: ``LINE_APART`` tube half-widths from the line (a wire leaving the needle; the fringe of a
#: thick edge cut down to a line stays within 1.6 of them), and lies beside at most
#: ``LINE_BESIDE`` of the line's length (2 mm bins along it: a wire touches the needle at one
#: place, while the rest of a plate runs beside its line all along)
LINE_APART = 2.5
LINE_BESIDE = 0.35
#: Two needle-like candidates whose axes agree within this (deg) and whose points lie in each
#: other's needle tube are pieces of one needle
#: (:func:`_same_line`).
SAME_LINE_DEG = 3.0
#: Line hypotheses tried per component, scored on at most this many of its voxels.
LINE_TRIALS = 16
LINE_SAMPLE = 800


#: The needle is first looked for on a copy of the volume binned 2x2 in the image plane (a
#: quarter of the pixels to filter and search), when its slices have at least this many pixels
#: each way and pixels of at most this size (binned pixels of at most 2 mm: a 0.9 mm needle still
#: stands out, and the shortest needle, MIN_LENGTH_MM, is five of them).
COARSE_MIN_PIXELS = 128
COARSE_MAX_PIXEL_MM = 1.0
#: How far beyond the measuring box (the needle's extent plus the box margin) the full-resolution
#: search around the needle found on the binned copy reaches.
REGION_EXTRA_MM = 10.0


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


def _robust_peak(hu: ExcessArray, k: int = 10, row_max: ExcessArray | None = None) -> float:
    """The ``k``-th largest value (exact), without partitioning the whole volume: the ``k``
    largest values lie in the rows whose maxima are among the ``k`` largest row maxima
    (``row_max``: the maximum of every row of ``hu``, when already known)."""
    flat = hu.reshape(-1)
    k = min(k, flat.size)
    if hu.ndim < 2 or k == 0:
        return float(np.partition(flat, flat.size - k)[flat.size - k])
    rows = hu.reshape(-1, hu.shape[-1])
    if row_max is None:
        row_max = rows.max(axis=1)
    kr = min(k, row_max.size)
    kth_row = row_max[np.argpartition(row_max, row_max.size - kr)[row_max.size - kr :]].min()
    pool = rows[row_max >= kth_row].reshape(-1)
    return float(np.partition(pool, pool.size - k)[pool.size - k])


def _noise_sigma(hu: ExcessArray) -> float:
    """Noise sigma from the median absolute difference of horizontal neighbours (on about 8
    slices and at most ~300 000 differences: a robust statistic needs no more)."""
    step = max(1, hu.shape[0] // 8)
    n_slices = len(range(0, hu.shape[0], step))
    row_step = 2
    while n_slices * len(range(0, hu.shape[1], row_step)) * (hu.shape[2] - 1) > 300_000:
        row_step *= 2
    sample = hu[::step, ::row_step, :]
    if sample.dtype.kind in "iu":
        sample = sample.astype(np.int32)  # differences of int16 need 17 bits
    d = np.diff(sample, axis=2).reshape(-1)
    if d.size == 0:
        return 0.0
    if d.dtype.kind in "iu":
        # the same medians as numpy's, counted (whole numbers): |2d - 2 median| is twice the
        # absolute deviation and whole, and its doubled median is four times the MAD
        med2 = _median_twice(d)
        mad = _median_twice(np.abs(2 * d - med2)) / 4.0
    else:
        mad = float(np.median(np.abs(d - np.median(d))))
    return 1.4826 * mad / np.sqrt(2.0)


def _median_twice(values: NDArray[np.integer[Any]]) -> int:
    """Twice ``np.median(values)`` (a whole number) for whole-number ``values``, by counting."""
    lo = int(values.min())
    counts = np.bincount(values - lo)
    cum = np.cumsum(counts)
    n = int(values.size)
    a = int(np.searchsorted(cum, (n - 1) // 2, side="right"))  # the (n-1)//2-th smallest
    b = int(np.searchsorted(cum, n // 2, side="right"))  # the n//2-th smallest
    return a + b + 2 * lo


def thin_structure_excess(
    volume: CTVolume, width_mm: float = THIN_MAX_MM, region: Region | None = None
) -> ExcessArray:
    """How far each voxel stands above its in-plane surroundings, for structures thinner than
    ``width_mm``: the per-slice white top-hat (image minus its morphological opening) with an
    elliptical element ``width_mm`` across.

    A needle is a thin line in every slice it crosses, so its excess is kept whole (on a smooth
    background the opening is the background under it), while bone, organs, the bed and the body
    outline, all wider than the element, are removed.  Partial volume stays linear: the excess of a
    voxel is what the needle adds to it.

    For a volume of whole-number HU (``volume.integer_hu``: what a scanner stores, rescaled by an
    integer slope and intercept) the top-hat runs in int16, twice as fast as in float32 and
    exact, and the excess is int16 too (half the memory to pass over afterwards).  Other volumes,
    and one whose HU leave the int16 range, are done in float32 and give a float32 excess.

    With ``region`` only that block is computed (the rest of the array is 0): exactly what the
    whole volume gives there, since the filter is run on the block widened by its reach (twice
    the element's half-width, the erosion's and then the dilation's) where the slice has it.
    """
    import cv2

    sr, sc = volume.pixel_spacing_mm
    ky = max(3, 2 * round(0.5 * width_mm / sr) + 1)
    kx = max(3, 2 * round(0.5 * width_mm / sc) + 1)
    element = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (kx, ky))
    dtype = np.int16 if volume.integer_hu else np.float32
    n, n_rows, n_cols = volume.shape
    if region is None:
        ks, rows, cols = range(n), slice(0, n_rows), slice(0, n_cols)
        out: ExcessArray = np.empty(volume.shape, dtype=dtype)
    else:
        ks = range(*region[0].indices(n))
        rows, cols = slice(*region[1].indices(n_rows)[:2]), slice(*region[2].indices(n_cols)[:2])
        out = np.zeros(volume.shape, dtype=dtype)
    # the block widened by the filter's reach, and the block's place in it
    r0, r1 = max(0, rows.start - 2 * (ky // 2)), min(n_rows, rows.stop + 2 * (ky // 2))
    c0, c1 = max(0, cols.start - 2 * (kx // 2)), min(n_cols, cols.stop + 2 * (kx // 2))
    inner = (slice(rows.start - r0, rows.stop - r0), slice(cols.start - c0, cols.stop - c0))
    for k in ks:
        hu = volume.hu[k, r0:r1, c0:c1]
        src: NDArray[Any] = hu
        if out.dtype == np.int16:
            src = cv2.multiply(hu, 1.0, dtype=cv2.CV_16S)  # exact for whole numbers; saturates
            lo, hi, _, _ = cv2.minMaxLoc(src)
            if lo <= -32768 or hi >= 32767:
                out = out.astype(np.float32)
                src = hu
        top = cv2.morphologyEx(src, cv2.MORPH_TOPHAT, element, borderType=cv2.BORDER_REPLICATE)
        out[k, rows, cols] = top[inner]
    return out


def threshold_levels(
    excess: ExcessArray, row_max: ExcessArray | None = None, region: Region | None = None
) -> tuple[list[float], float]:
    """Candidate levels (descending) of thin-structure excess chosen from the data, and the floor.

    ``peak`` is the 10th-largest excess; levels are fixed fractions of it, never below a floor of
    eight noise sigmas (and 100 HU), the noise measured in ``region`` when given (the block of
    ``excess`` that was computed, see :func:`thin_structure_excess`).
    """
    floor = max(100.0, 8.0 * _noise_sigma(excess if region is None else excess[region]))
    peak = _robust_peak(excess, row_max=row_max)
    levels = [f * peak for f in LEVEL_FRACTIONS if f * peak >= floor]
    if not levels and peak > floor:
        levels = [0.5 * (peak + floor)]
    return levels, floor


def _principal(
    points: FloatArray, weights: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    w = np.clip(weights, 1e-6, None)
    centre = (points * w[:, None]).sum(axis=0) / w.sum()
    d = points - centre
    cov = (d * w[:, None]).T @ d / w.sum()
    evals, evecs = np.linalg.eigh(cov)
    return centre, evecs[:, -1], evals[::-1]


def _make_candidate(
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
    """
    gap_limit = 2.0 * max(volume.slice_spacing_mm, *volume.pixel_spacing_mm) + 1.0
    off_limit = 2.0 + volume.slice_spacing_mm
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
        merged = _make_candidate(volume, excess, np.concatenate([a.voxels, b.voxels]), a.level)
        made += 1
        for c in (a, b):
            serial.pop(id(c), None)
            scanned.pop(id(c), None)
        gone.extend((a, b))
        serial[id(merged)] = made
        cands[i] = merged
        del cands[j]
    return cands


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
        current = _make_candidate(volume, excess, vox, cand.level)
    return current


def _unique_voxels(voxels: NDArray[np.int64], shape: tuple[int, ...]) -> NDArray[np.int64]:
    """``np.unique(voxels, axis=0)`` of ``(M, 3)`` voxel indices inside a volume of ``shape``:
    the same rows in the same (raster) order, through their flat indices (numpy's row-wise
    unique sorts structured records, several times slower)."""
    flat = np.ravel_multi_index((voxels[:, 0], voxels[:, 1], voxels[:, 2]), shape)
    return np.stack(np.unravel_index(np.unique(flat), shape), axis=1).astype(np.int64)


def _at_least(values: ExcessArray, level: float) -> NDArray[np.bool_]:
    """``values >= level``; for an integer array against the whole number ``ceil(level)``,
    which is the same and four times faster than numpy's float64 comparison."""
    if values.dtype.kind in "iu":
        return np.asarray(values >= math.ceil(level))
    return np.asarray(values >= level)


@dataclass(frozen=True)
class Bright:
    """The voxels whose thin-structure excess reaches the noise floor, and their excess: every
    threshold of the search (the levels, the hysteresis) is at or above the floor, so it works on
    this list instead of passing over the whole volume again."""

    flat: NDArray[np.int64]  # (N,) flat voxel indices into the volume, ascending
    excess: ExcessArray  # (N,)
    shape: tuple[int, int, int]
    floor: float

    @classmethod
    def of(cls, excess: ExcessArray, floor: float, row_max: ExcessArray | None = None) -> Bright:
        """The voxels of ``excess`` at or above ``floor`` (looking only into the rows whose
        maximum ``row_max`` reaches it, when given)."""
        n_cols = excess.shape[-1]
        rows = excess.reshape(-1, n_cols)
        if row_max is None:
            flat = np.flatnonzero(_at_least(rows, floor))
            values = excess.reshape(-1)[flat]
        else:
            row_idx = np.flatnonzero(_at_least(row_max, floor))
            sub = rows[row_idx]  # a copy of the rows that reach the floor (a fifth, typically)
            mask = _at_least(sub, floor)
            in_sub = np.flatnonzero(mask)
            values = sub.reshape(-1)[in_sub]
            # back to volume indices: the i-th copied row is row row_idx[i] (no integer division:
            # numpy's is slow)
            shift = (row_idx.astype(np.int64) - np.arange(row_idx.size)) * n_cols
            flat = in_sub + np.repeat(shift, np.count_nonzero(mask, axis=1))
        shape = (int(excess.shape[0]), int(excess.shape[1]), int(excess.shape[2]))
        return cls(flat, values, shape, floor)

    def voxels_at_least(self, level: float) -> NDArray[np.int64]:
        """``(M, 3)`` (slice, row, col) of the voxels at or above ``level``, in raster order."""
        flat = self.flat[_at_least(self.excess, level)]
        return np.stack(np.unravel_index(flat, self.shape), axis=1).astype(np.int64)


def find_candidates(
    volume: CTVolume,
    level: float,
    excess: ExcessArray,
    bright: Bright | None = None,
    *,
    line_metal_hu: float | None = None,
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
        _make_candidate(volume, excess, g.astype(np.int64), level) for g in groups if len(g) >= 2
    ]
    if line_metal_hu is not None:
        cands = [_line_within(volume, excess, c, line_metal_hu) or c for c in cands]
    return _merge_collinear(cands, volume, excess)


def _in_tube(volume: CTVolume, points: FloatArray, centre: FloatArray, axis: FloatArray) -> Any:
    """Which of ``points`` lie inside the needle tube (:func:`_tube_half_widths`) of the line
    through ``centre`` along ``axis``."""
    half_u, half_v = _tube_half_widths(volume, axis)
    e1, e2 = perp_basis(axis, volume.slice_normal)
    rel = points - centre
    return ((rel @ e1) / half_u) ** 2 + ((rel @ e2) / half_v) ** 2 <= 1.0


def _line_within(
    volume: CTVolume, excess: ExcessArray, cand: Candidate, least_metal_hu: float
) -> Candidate | None:
    """The needle-like metal line that ``cand``, not needle-like itself, holds, or None.

    A needle that touches another bright object (an ECG lead lying on the skin where the needle
    crosses it, a wire or a clip beside it) is one connected component with it, too wide to be
    a needle.  The line through two of its brighter voxels whose needle tube holds the most
    signal (``LINE_TRIALS`` deterministic tries), refined three times by the principal axis of
    what the tube holds, is the needle when it is needle-like, metal (its
    :func:`metal_signal_hu` at least ``least_metal_hu``), concentrated on its axis (``LINE_FILL``),
    carries at least ``LINE_SHARE`` of the component's signal above its level, and what it leaves
    of the component is another object (``LINE_APART``, ``LINE_BESIDE``).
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
        signal = float(weight[sample][_in_tube(volume, pts[sample], pts[i], d / span)].sum())
        if signal > best_signal:
            best_signal, best_pair = signal, (int(i), d / span)
    if best_pair is None:
        return None
    inside = _in_tube(volume, pts, pts[best_pair[0]], best_pair[1])
    for _ in range(3):
        if np.count_nonzero(inside) < 2:
            return None
        line = _make_candidate(volume, excess, cand.voxels[inside], cand.level)
        inside = _in_tube(volume, pts, line.centre_mm, line.axis)
    if np.count_nonzero(inside) < 2:
        return None
    line = _make_candidate(volume, excess, cand.voxels[inside], cand.level)
    if not line.is_needle_like or weight[inside].sum() < LINE_SHARE * weight.sum():
        return None
    if _tube_fill(volume, line) > LINE_FILL:
        return None
    rest = pts[~inside]
    rel = rest - line.centre_mm
    apart = np.sqrt(np.sum((rel - np.outer(rel @ line.axis, line.axis)) ** 2, axis=1))
    reach = float(apart.max()) if apart.size else 0.0
    if reach < LINE_APART * max(_tube_half_widths(volume, line.axis)):
        return None
    if _beside(line, rest) > LINE_BESIDE:
        return None
    return line if metal_signal_hu(volume, line) >= least_metal_hu else None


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
    other, and each's points inside the needle tube (:func:`_tube_half_widths`) of the other's
    axis.  Two needles in one scan are not collinear to that: pieces of one needle are."""
    if abs(float(a.axis @ b.axis)) < math.cos(math.radians(SAME_LINE_DEG)):
        return False
    return bool(
        np.all(_in_tube(volume, b.points_mm, a.centre_mm, a.axis))
        and np.all(_in_tube(volume, a.points_mm, b.centre_mm, b.axis))
    )


def choose_needle(
    volume: CTVolume,
    excess: ExcessArray | None = None,
    region: Region | None = None,
    *,
    needle_diameter_mm: float = 1.27,
) -> tuple[Candidate, float, Candidate]:
    """The needle-shaped candidate, the level it was found at, and the whole needle it belongs
    to (:func:`complete_needle` at half that level), or NeedleNotFoundError.  With ``region``
    the search is in that block (``excess`` is computed there only).

    Needle-like pieces that the whole needle contains are pieces of the same needle (split by a
    dip of its signal between pixel or slice positions), not a second needle, and candidates
    that are not metal do not compete with one that is (:func:`_metal_first`, for a needle of
    ``needle_diameter_mm``).
    """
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
    name = _name(volume)
    if not levels:
        raise NeedleNotFoundError(
            f"{name}: no needle: no thin structure stands out of its surroundings by more than "
            f"the noise floor ({floor:.0f} HU)"
        )
    best_rejected: Candidate | None = None
    ambiguous: NeedleNotFoundError | None = None
    for level in levels:
        cands = find_candidates(volume, level, excess, bright, line_metal_hu=line_metal_hu)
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
                first = _make_candidate(volume, excess, joined, needles[0].level)
                whole = complete_needle(volume, excess, bright, first, floor)
                needles = [first, *needles[2:]]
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
            return needles[0], level, whole
        if cands:
            top = max(cands, key=lambda c: c.score)
            if best_rejected is None or top.score > best_rejected.score:
                best_rejected = top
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
    volume: CTVolume, margin_mm: float, *, needle_diameter_mm: float = 1.27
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
    ``needle_diameter_mm``: the needle's, for :func:`choose_needle`.
    """
    coarse = binned_2x2(volume)
    if coarse is None:
        return None
    try:
        _, _, rough = choose_needle(coarse, needle_diameter_mm=needle_diameter_mm)
    except NeedleNotFoundError:
        return None
    lo, hi = block_around(volume, rough.points_mm, margin_mm + REGION_EXTRA_MM)
    region = region_between(lo, hi)
    excess = thin_structure_excess(volume, region=region)
    try:
        cand, level, whole = choose_needle(
            volume, excess, region, needle_diameter_mm=needle_diameter_mm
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
    return excess, cand, level, whole


def _name(volume: CTVolume) -> str:
    ident = volume.identity
    num = f"series {ident.series_number} " if ident.series_number is not None else ""
    where = ident.folder or ident.series_uid
    return f"{num}({where})" if num else where


def _fmt(p: FloatArray) -> str:
    return "(" + ", ".join(f"{v:.1f}" for v in p) + ") mm"
