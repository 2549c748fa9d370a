"""Needle detection on a :class:`~needlect.volume.CTVolume` (pure functions, no I/O).

The pipeline, for one scan:

1. **Candidates.**  A needle is thin: every slice it crosses shows it as a line or a dot
   narrower than 6 mm, so each voxel's *excess* over its in-plane surroundings (a per-slice white
   top-hat, :func:`thin_structure_excess`) keeps the needle whole and removes bone, organs, the
   bed and the body outline.  How bright the needle is depends on the slice thickness (partial
   volume), the scanner's HU range (clipped at 3071 or extended) and the gauge, so the thresholds
   come from the data: ``peak`` is the 10th-largest excess, the *floor* eight noise sigmas of the
   excess (at least 100 HU), and candidates are tried at ``0.5, 0.35, 0.25, 0.15 x peak`` (never
   below the floor).  Voxels above the level are grouped into 3-D connected components
   (26-connectivity), and components that continue each other along one line (a needle in a
   gantry-tilted stack crosses many sheared slices) are merged in patient millimetres.
   Where the slices are large and fine (at least 128 pixels each way, pixels of at most 1 mm)
   this search runs first on a copy binned 2x2 in the image plane (:func:`binned_2x2`), then at
   full resolution only in the block around the needle found there
   (:func:`find_needle_near_binned`); when that does not give one needle whose measuring box lies
   inside the block, the whole volume is searched at full resolution.
2. **Choice by shape.**  Each component's voxels, in LPS mm and weighted by HU, give a principal
   axis: a needle is long (``>= min_length_mm``), thin (length / RMS width >= 8) and thin in both
   directions across its axis (a plate such as the bed's skin is not).  Bone, the bed, streaks and
   small metal specks fail one of these.  Candidates are ranked by their total excess above the
   level times their aspect ratio (capped at 20), so an edge that only just passes the level (the
   bed's skin lit by a streak) does not rival a needle.  The chosen component may be only the
   brightest piece of a thin needle (its peak voxel changes with the axis' position on the pixel
   and slice grid), so it is completed along its axis by hysteresis (:func:`complete_needle`:
   voxels above half its median excess that continue it in its tube); needle-like pieces inside
   that whole needle are the same needle.  No needle-shaped component at any
   level raises :class:`~needlect.errors.NeedleNotFoundError`; two needle-shaped components whose
   scores are within 30 % of each other are ambiguous and raise it too.
3. **Axis, sub-voxel.**  Around the coarse axis, a tube (in-plane half-width a few mm, through-plane
   half-width widened by 1.5 slice thicknesses) holds the needle's partial-volume signal.  It is cut
   into sections along the axis; in each section the background is a plane fitted to a shell around
   the tube and the weights are ``HU - background``.  The weighted centroid of every section gives a
   point of the axis and a weighted line fit through them gives the direction (in the image
   plane a robust one, with Huber weights, so that sections spoilt by a skin edge or a streak
   beside the needle count less; a section with more than ``OUTLIER_SECTION`` times the needle's
   median signal holds something else, a metal speck beside the needle, and is left out, and so
   are the sections more than ``END_SEARCH_MM`` beyond the thresholded needle's ends and, on a
   needle that crosses the slices, those within the shear of its ends, where one side of a
   section sees the needle and the other sees past its end (:func:`_without_end_shear`)).  For a
   needle that lies along the slices (rising by less than ``TILT_MAX_RISE`` spacings) the tilt
   across them comes from the voxels near the axis only (:func:`_near_axis_window`): its
   sampling bias is the same in every section there, and the far voxels only add noise.  On
   gapped 5 mm stacks a needle that rises through part of a spacing has its depth along the line
   fitted through a Gaussian model of the slice profile instead (:func:`_profile_line`: there
   the centroid exaggerates the rise up to twice).  Along the slice
   normal this centroid is the first moment of the needle's sampled slice-sensitivity profile:
   exact for any symmetric profile up to the sampling error, an odd periodic function of the
   needle's phase between two slice planes (it vanishes for triangular profiles at contiguous
   spacing and for overlapping slices; for a Gaussian at contiguous spacing it reaches 0.005 mm
   on 1 mm slices, 0.13 mm on 2.5 mm ones and 0.3 mm on 5 mm ones), whatever its shape.  On a
   needle that crosses slice planes that bias changes along it and would tilt the line, so on
   evenly spaced stacks the line across the slices is fitted together with the bias's first
   harmonic where the data can tell the two apart (:func:`_phase_corrected_line`).  Clipping
   breaks the symmetry argument: where the nearest slice saturates at
   3071 HU and the next one does not, the centroid leans to the far slice, by up to 0.3 mm on
   2.5 mm slices and by an amount that changes with where the needle sits on the pixel grid.
   So on untilted stacks sampled at least as finely as they are thick, the depth of the axis
   (not its tilt, which all the voxels give with less noise) is taken from the columns, one
   in-plane position across the slices, that hold no clipped voxel (:func:`_unclipped_columns`),
   where they carry at least ``FLANK_MIN_SIGNAL`` of a section's signal: their centroid keeps
   the symmetry argument, and its remaining sampling bias depends on the slice phase alone,
   which the sweep's slice-phase correction removes.  On gapped stacks that sampling bias
   dominates and the whole-column centroid is kept (with the clipped columns left out there,
   the bias changed from scan to scan and the correction failed: 0.012° -> 0.041° on a
   2.5/3.125 mm triangular sweep).
4. **Ends.**  The longitudinal profile falls to half its plateau at each end of the needle.  It
   is the tube's weights spread along the axis onto nodes one section apart, each voxel shared
   between its two nearest nodes (:func:`_end_profile`), at the place along the axis where the
   voxel sees the needle (:func:`_seen_along`): a voxel is narrow in the image plane and long
   along the slice normal, so off the axis it sees a needle that crosses the slices obliquely
   further along than it lies.  Each end is refined to the steepest fall near that crossing (a
   streak continuing the needle moves the half-maximum, not the fall) that leads from the
   needle (the three nodes inside averaging ``END_LEVEL_INSIDE`` of the plateau or more) to
   what lies beyond (the three outside below ``END_LEVEL``): the needle's own signal
   oscillates along it on sheared or coarsely sampled stacks, and those falls are not ends.
   Only nodes centred on the needle's own path in the image plane count
   (:func:`_off_axis_nodes`): a bright ridge beside the needle's line beyond its tip is not
   the needle.
5. **Which end is the tip.**  If an ideal direction is given (the manifest's
   ``ideal_direction_ct``) the axis is oriented to agree with it.  Otherwise the tip is the end
   deeper inside the body: the end whose surroundings (a shell 3-8 mm around it, excluding the
   needle) have the higher median HU; if both ends are equally surrounded, the more posterior end
   (larger LPS y: downwards for a supine patient) is the tip.
6. **The paper's slice rule** (§V.A, Fig. 11).  The needle slices are the slices in which the
   chosen component shows.  The brightest needle slice is chosen; when the number of needle slices
   is even, of the two brightest the one with the longer needle part is chosen.  Its index is
   ``slice_index`` and the z of the needle axis in that slice's plane is ``z_ct_slice_mm``.

``z_ct_mm`` is the LPS z of the fitted axis midway between root and tip.  On gapped thick axial
stacks a needle that lies along the slices also has its signal in every slice its tube reaches
reported (``slice_signals``, :func:`needle_slice_signals`): a scan alone cannot place such a
needle when one slice sees it, the sweep can (:func:`needlect.calibrate.slice_profile_fit`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from needlect.errors import NeedleNotFoundError
from needlect.tdist import f_sf
from needlect.volume import CTVolume

FloatArray = NDArray[np.float64]
#: thin-structure excess (HU): int16, or float32 for volumes beyond the int16 range
ExcessArray = NDArray[Any]

LEVEL_FRACTIONS = (0.5, 0.35, 0.25, 0.15)
THIN_MAX_MM = 6.0
IN_PLANE_RMS_MM = 2.5
MAX_DIP_MM = 6.0
#: a section's depth across the slices is taken from its unclipped columns (see _refine_axis)
#: when they hold at least this fraction of its signal
FLANK_MIN_SIGNAL = 0.1
#: the needle's width assumed where the data cannot tell it (about an 18 G needle's 1.27 mm)
NEEDLE_WIDTH_MM = 1.0
MIN_LENGTH_MM = 10.0
MIN_ASPECT = 8.0
AMBIGUITY_RATIO = 0.7
IN_PLANE_HALF_WIDTH_MM = 2.5
SSP_HALF_WIDTHS = 1.5
#: the window of the across-slice tilt of a needle along the slices (:func:`_near_axis_window`):
#: flat to TILT_FLAT and zero from TILT_ZERO slice widths off the axis, for a needle that rises
#: across the slices by less than TILT_MAX_RISE spacings over its length
TILT_FLAT = 0.75
TILT_ZERO = 1.5
TILT_MAX_RISE = 0.25
#: the slice-phase bias of the across-slice centroids along a needle that crosses slice planes
#: (:func:`_phase_corrected_line`): one harmonic, fitted with the line where the needle's phases
#: spread enough (the harmonic's standard deviation over the sections), the fit is conditioned,
#: the harmonic is significant (F test) and plausible, and the slope stays precise with it
PHASE_HARMONICS = 1
PHASE_MIN_GAUSSIAN_BIAS = 0.02  # of the spacing (see _plane_grid)
PHASE_MIN_SPREAD = 0.3
PHASE_MAX_COND = 1e3
PHASE_MAX_P = 0.01
PHASE_MAX_BIAS = 0.25  # of the spacing
PHASE_MAX_SLOPE_SE_DEG = 0.05
#: a needle rising through part of a slice spacing (TILT_MAX_RISE to PHASE_WARN_MAX_RISE
#: spacings) whose bias was not fitted is warned about when that bias could tilt it this much
PHASE_WARN_MAX_RISE = 2.0
PHASE_WARN_MIN_DEG = 0.05
#: a section with more than this times the needle's median signal is left out of the line fits
OUTLIER_SECTION = 2.5
#: the ends are looked for, and the sections of the line fits taken, within this of the
#: thresholded needle's extent along the axis
END_SEARCH_MM = 3.0
#: an end is a fall from at least END_LEVEL_INSIDE of the plateau (the mean of 3 sections; a
#: clipped needle in air has ~0.8 of its signal in tissue) to below END_LEVEL (3 sections' mean)
END_LEVEL_INSIDE = 0.6
END_LEVEL = 0.8
#: a node of the longitudinal profile centred further than this many pixels off the needle's
#: path in the image plane is not the needle's (:func:`_off_axis_nodes`)
ON_AXIS_MAX = 1.0
#: The background under a needle's end where a straight tissue edge crosses it obliquely (a tip
#: on the skin): the edge is fitted in the end's surroundings, within EDGE_WINDOW_MM of the end
#: (along and across the needle, in its slices), where their HU span at least EDGE_MIN_CONTRAST
#: and a blurred straight step explains them to within EDGE_MAX_MISFIT of its contrast
#: (see :func:`_edge_corrected_end_weights`).
EDGE_WINDOW_MM = 6.0
EDGE_MIN_CONTRAST = 400.0
EDGE_MAX_MISFIT = 0.08
EDGE_ENDS = True  # the rule is applied (off: the top-hat's background, for comparisons)
#: a needle whose section centroids bow at least this far (mm) from a straight line in the image
#: plane, by at least BOW_WARN_SIGMAS of their own standard error, is warned of as bent
BOW_WARN_MM = 0.5
BOW_WARN_SIGMAS = 4.0
#: a needle along the slices of a stack that is not gapped, whose next strongest slice holds
#: less than this fraction of its strongest slice's signal, is in that slice alone: its depth
#: within the slice is not measured (a flat-topped slice profile; a Gaussian or triangular one
#: leaves at least 2-3 % in the next slice for an 18 G needle at a 5 mm slice's centre)
FLAT_PROFILE_MAX_SECOND_SLICE = 0.01
#: the slice-profile model of a needle's depth in gapped thick stacks (_gapped_slice_planes,
#: _profile_line): when it applies, and what it assumes
SSP_MODEL = True
SSP_MODEL_MIN_BIAS = 0.1  # of the slice spacing, for a Gaussian profile
SSP_MODEL_MAX_ELEVATION_DEG = 20.0
SSP_MODEL_MIN_THICKNESS_MM = 4.0
SSP_MODEL_MIN_SECOND_SLICE = 0.25
SSP_MODEL_MIN_RISE = 0.25  # of the spacing, over the needle's length
SSP_MODEL_SHAPE = 2.0  # the assumed slice profile: Gaussian (see _profile_line)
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


class SliceSignal(NamedTuple):
    """The needle's signal in one slice (:func:`needle_slice_signals`)."""

    z_mm: float  # the slice plane's z
    signal_hu_mm: float  # per mm of the needle's length: summed excess times the pixel area
    clipped: bool  # a voxel of it is clipped: the signal is only a lower bound


@dataclass(frozen=True)
class NeedleMeasurement:
    """Everything measured of the needle in one scan (LPS mm, unit root->tip direction)."""

    slice_index: int
    z_ct_slice_mm: float
    z_ct_mm: float
    z_ct_se_mm: float
    tip_mm: FloatArray
    root_mm: FloatArray
    direction: FloatArray
    direction_se_deg: float
    length_mm: float
    needle_slices: tuple[int, ...]
    slice_signal_hu: tuple[float, ...]  # per needle slice: summed HU above background
    slice_part_length_mm: tuple[float, ...]
    threshold_hu: float
    needle_voxels_mm: FloatArray
    tip_decided_by: str
    warnings: tuple[str, ...] = field(default_factory=tuple)
    #: ``(z of the first slice plane, slice spacing)`` in mm for a regular axial stack (no gantry
    #: tilt, even spacing), else None: what the sweep fit needs to model the slice-phase bias
    slice_grid_z_mm: tuple[float, float] | None = None
    #: the needle's signal in every slice its tube reaches, on the gapped thick axial stacks
    #: where the sweep fits the slice profile (:func:`needle_slice_signals`), else empty
    slice_signals: tuple[SliceSignal, ...] = ()
    #: the most the slices' sampling bias may tilt the direction across the slices where that
    #: is at stake and was not fitted (the "may be off by up to" warning; not in
    #: direction_se_deg), in degrees, else None
    direction_bias_bound_deg: float | None = None
    #: how far the needle bows from a straight line in the image plane over its length (mm, the
    #: sagitta of a parabola through its section centroids; :func:`_in_plane_bow`), and that
    #: value's standard error
    bow_mm: float | None = None
    bow_se_mm: float | None = None

    @property
    def n_needle_slices(self) -> int:
        return len(self.needle_slices)

    @property
    def centre_mm(self) -> FloatArray:
        return np.asarray(0.5 * (self.tip_mm + self.root_mm), dtype=np.float64)


# --------------------------------------------------------------------------- thresholds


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


def _median(values: NDArray[Any]) -> float:
    """``np.median`` of an array without NaNs: the same number, but for the few hundred
    values the detector takes medians of (sections, nodes, residuals) by a sort, without
    ``np.median``'s 20-40 us of overhead a call (larger arrays: ``np.median`` itself).  Whole
    numbers are averaged in float64, as numpy does (int16 would overflow)."""
    flat = np.ravel(values)
    if flat.dtype.kind in "iub":
        flat = flat.astype(np.float64)
    n = flat.size
    if n == 0 or n > 1000:
        return float(np.median(flat))
    ordered = np.sort(flat)
    half = n // 2
    return float(ordered[half]) if n % 2 else float((ordered[half - 1] + ordered[half]) / 2.0)


def _column_min(a: NDArray[Any]) -> NDArray[Any]:
    """``a.min(axis=0)`` of an ``(N, k)`` array, column by column: the same numbers, but numpy
    reduces over the long axis of a narrow array ten times slower (1.8 ms against 0.13 ms for
    64 000 voxel indices)."""
    return np.array([a[:, j].min() for j in range(a.shape[1])], dtype=a.dtype)


def _column_max(a: NDArray[Any]) -> NDArray[Any]:
    """``a.max(axis=0)`` of an ``(N, k)`` array, column by column (see :func:`_column_min`)."""
    return np.array([a[:, j].max() for j in range(a.shape[1])], dtype=a.dtype)


Region = tuple[slice, slice, slice]  # a block of a volume: (slices, rows, cols)


def _region(lo: NDArray[np.int64], hi: NDArray[np.int64]) -> Region:
    """The block from voxel ``lo`` to voxel ``hi`` (both included)."""
    return (slice(lo[0], hi[0] + 1), slice(lo[1], hi[1] + 1), slice(lo[2], hi[2] + 1))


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


# --------------------------------------------------------------------------- candidates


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
    e1, e2 = _perp_basis(axis, volume.slice_normal)
    rms1 = float(np.sqrt(np.mean((perp @ e1) ** 2)))
    rms2 = float(np.sqrt(np.mean((perp @ e2) ** 2)))
    thickness = float(volume.slice_thickness_mm or volume.slice_spacing_mm or 1.0)
    through = 0.5 * thickness + 0.85 * volume.slice_spacing_mm + 1.0
    sin_n = float(np.linalg.norm(_cross(axis, volume.slice_normal)))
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
    return _median(off) <= off_limit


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
    sin_n = float(np.linalg.norm(_cross(axis, volume.slice_normal)))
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
    typical = _median(cand.excess)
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
        e1, e2 = _perp_basis(current.axis, volume.slice_normal)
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
    volume: CTVolume, level: float, excess: ExcessArray, bright: Bright | None = None
) -> list[Candidate]:
    """Connected components of voxels whose thin-structure excess is at least ``level`` HU,
    merged along lines (``bright``, when given, must hold every voxel at or above ``level``)."""
    if bright is None or level < bright.floor:
        bright = Bright.of(excess, level)
    sel = bright.voxels_at_least(level)
    if sel.size == 0:
        return []
    # label only the bounding box of the selected voxels (same components, a fraction of the work)
    start = _column_min(sel)
    size = _column_max(sel) - start + 1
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
    return _merge_collinear(cands, volume, excess)


def choose_needle(
    volume: CTVolume, excess: ExcessArray | None = None, region: Region | None = None
) -> tuple[Candidate, float, Candidate]:
    """The needle-shaped candidate, the level it was found at, and the whole needle it belongs
    to (:func:`complete_needle` at half that level), or NeedleNotFoundError.  With ``region``
    the search is in that block (``excess`` is computed there only).

    Needle-like pieces that the whole needle contains are pieces of the same needle (split by a
    dip of its signal between pixel or slice positions), not a second needle.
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
    name = _name(volume)
    if not levels:
        raise NeedleNotFoundError(
            f"{name}: no needle: no thin structure stands out of its surroundings by more than "
            f"the noise floor ({floor:.0f} HU)"
        )
    best_rejected: Candidate | None = None
    for level in levels:
        cands = find_candidates(volume, level, excess, bright)
        needles = sorted((c for c in cands if c.is_needle_like), key=lambda c: -c.score)
        if needles:
            whole = complete_needle(volume, excess, bright, needles[0], floor)
            if len(needles) > 1:
                inside = {tuple(v) for v in whole.voxels.tolist()}
                needles = needles[:1] + [
                    c
                    for c in needles[1:]
                    if sum(tuple(v) in inside for v in c.voxels.tolist()) < 0.5 * len(c.voxels)
                ]
            if len(needles) > 1 and needles[1].score >= AMBIGUITY_RATIO * needles[0].score:
                a, b = needles[0], needles[1]
                raise NeedleNotFoundError(
                    f"{name}: two needle-like objects, {a.length_mm:.0f} mm at "
                    f"{_fmt(a.centre_mm)} and {b.length_mm:.0f} mm at {_fmt(b.centre_mm)}; "
                    "cannot tell which is the needle"
                )
            return needles[0], level, whole
        if cands:
            top = max(cands, key=lambda c: c.score)
            if best_rejected is None or top.score > best_rejected.score:
                best_rejected = top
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
    volume: CTVolume, margin_mm: float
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
    """
    coarse = binned_2x2(volume)
    if coarse is None:
        return None
    try:
        _, _, rough = choose_needle(coarse)
    except NeedleNotFoundError:
        return None
    lo, hi = _block_around(volume, rough.points_mm, margin_mm + REGION_EXTRA_MM)
    region = _region(lo, hi)
    excess = thin_structure_excess(volume, region=region)
    try:
        cand, level, whole = choose_needle(volume, excess, region)
    except NeedleNotFoundError:
        return None
    box_lo, box_hi = _block_around(volume, whole.points_mm, margin_mm)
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


# --------------------------------------------------------------------------- axis refinement


def _cross(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """``np.cross`` of two 3-vectors, the same numbers (the same products and differences) without
    its general machinery, which takes 170 us a call."""
    a0, a1, a2 = (float(x) for x in np.asarray(a, dtype=np.float64))
    b0, b1, b2 = (float(x) for x in np.asarray(b, dtype=np.float64))
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def _perp_basis(axis: FloatArray, normal: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Unit e1 (the slice normal's part perpendicular to the axis) and e2 = axis x e1."""
    e1 = normal - (normal @ axis) * axis
    if float(np.linalg.norm(e1)) < 1e-6:  # axis along the normal
        e1 = _cross(axis, [1.0, 0.0, 0.0])
        if float(np.linalg.norm(e1)) < 1e-6:
            e1 = _cross(axis, [0.0, 1.0, 0.0])
    e1 = e1 / np.linalg.norm(e1)
    e2 = _cross(axis, e1)
    return e1, e2


@dataclass(frozen=True)
class _Box:
    """The block of voxels around the needle that the axis is fitted in, in raster order."""

    points_mm: FloatArray  # (M, 3)
    hu: FloatArray  # (M,)
    excess: FloatArray  # (M,) thin-structure excess
    voxels: NDArray[np.int64]  # (M, 3) (slice, row, col), from lo to hi
    lo: NDArray[np.int64]  # (3,) the block's first voxel
    hi: NDArray[np.int64]  # (3,) and its last (inclusive)


def _block_around(
    volume: CTVolume, points_mm: FloatArray, margin_mm: float
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """The first and last (inclusive) voxel indices of the block holding the LPS box around
    ``points_mm`` widened by ``margin_mm`` (and a voxel more), clipped to the volume."""
    lo_mm = _column_min(points_mm) - margin_mm
    hi_mm = _column_max(points_mm) + margin_mm
    corners = np.array(
        [
            [x, y, z]
            for x in (lo_mm[0], hi_mm[0])
            for y in (lo_mm[1], hi_mm[1])
            for z in (lo_mm[2], hi_mm[2])
        ]
    )
    vox = volume.patient_to_voxel(corners)
    shape = np.array(volume.shape)
    lo = np.clip(np.floor(vox.min(axis=0)).astype(np.int64) - 1, 0, shape - 1)
    hi = np.clip(np.ceil(vox.max(axis=0)).astype(np.int64) + 1, 0, shape - 1)
    return lo, hi


def _box(volume: CTVolume, excess: ExcessArray, cand: Candidate, margin_mm: float) -> _Box:
    lo, hi = _block_around(volume, cand.points_mm, margin_mm)
    # always include every candidate voxel
    lo = np.minimum(lo, _column_min(cand.voxels))
    hi = np.maximum(hi, _column_max(cand.voxels))
    grid = np.stack(
        np.meshgrid(
            np.arange(lo[0], hi[0] + 1),
            np.arange(lo[1], hi[1] + 1),
            np.arange(lo[2], hi[2] + 1),
            indexing="ij",
        ),
        axis=-1,
    ).reshape(-1, 3)
    pts = volume.voxel_grid_to_patient(lo, hi)
    region = _region(lo, hi)
    hu = volume.hu[region].reshape(-1).astype(np.float64)
    ex = excess[region].reshape(-1).astype(np.float64)
    return _Box(
        pts, hu, ex, grid.astype(np.int64, copy=False), lo.astype(np.int64), hi.astype(np.int64)
    )


@dataclass(frozen=True)
class _AxisFit:
    point: FloatArray
    direction: FloatArray
    t_lo: float
    t_hi: float
    point_cov: FloatArray  # covariance of the axis point at t=0 (3x3)
    direction_se_rad: float
    weights: FloatArray  # per box voxel, HU - background (0 outside the tube)
    #: the across-slice line was fitted with the slice-phase bias (:func:`_phase_corrected_line`)
    phase_fitted: bool = False
    #: the cap on the weights of a clipped scan (see the loop), None when none was applied
    weight_cap: float | None = None
    #: the across-slice line came from the slice-profile model (:func:`_profile_line`)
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


def _offset_at(slope: float, t: FloatArray, u: FloatArray, w: FloatArray) -> float:
    """The weighted least-squares offset of the line ``u = offset + slope t`` for a given slope."""
    return float(np.sum(w * (u - slope * t)) / np.sum(w))


def _taper(distance: FloatArray, flat: float, zero: float) -> FloatArray:
    """1 up to ``flat``, a raised-cosine fall to 0 at ``zero``, 0 beyond."""
    x = np.clip((np.abs(distance) - flat) / max(zero - flat, 1e-9), 0.0, 1.0)
    return np.asarray(0.5 * (1.0 + np.cos(np.pi * x)), dtype=np.float64)


def _near_axis_window(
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

    The tube reaches 1.5 slice widths across the slices and several pixels in the image plane,
    so that a section's centroid holds all of the needle's sampled slice profile, which its
    depth needs.  The tilt does not: where the needle rises across the slices by less than a
    quarter spacing (``TILT_MAX_RISE``), every section samples the profile at nearly the same
    phase, so its sampling bias is the same along the needle and leaves the slope alone, while
    the far voxels add noise with a long lever arm and no signal.  This window is flat near the
    axis and falls smoothly to zero (:func:`_taper`; smoothly, so that a slice entering it along
    the needle does not step the centroid): across the slices from ``TILT_FLAT`` to
    ``TILT_ZERO`` slice widths (plus half the needle's width), in the image plane from half a
    pixel to one and a half pixels beyond the needle's half-width.  It is centred on the
    current axis and so follows the fit.  On 5 mm slices the slope then carries a third to a
    half of the noise (worst direction of a σ = 40 HU triangular sweep 0.126° -> 0.049°).
    """
    half_needle = 0.5 * NEEDLE_WIDTH_MM
    width = max(thickness, spacing)
    g = _taper(v, half_needle + 0.5 * pix, half_needle + 1.5 * pix)
    zero_u = a_in + (TILT_ZERO * width + half_needle - a_in) * sin_n
    if zero_u < half_u:
        g = g * _taper(u, a_in + (TILT_FLAT * width + half_needle - a_in) * sin_n, zero_u)
    return g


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
    return float(_wls(design[has], swu[has] / sw[has], sw[has])[1])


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
    (:func:`_seen_along`).  Within that distance of an end, one side of a section sees the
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


def _refine_axis(
    volume: CTVolume,
    box: _Box,
    point: FloatArray,
    direction: FloatArray,
    cand_points_mm: FloatArray,
    iterations: int = 4,
    clip_top_hu: float | None = None,
    planes: FloatArray | None = None,
    grid: _PlaneGrid | None = None,
) -> _AxisFit:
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
        e1, e2 = _perp_basis(fit_dir, normal)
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
        plateau = _median(sw[sw > 0]) if np.any(sw > 0) else 0.0
        ok = (sw > 0.25 * plateau) & (sw < OUTLIER_SECTION * plateau)
        # and the sections beyond the thresholded needle's ends: what passes there is not the
        # needle (a thin bright edge 7 mm beyond a sweep's tip, with the signal of a section and
        # its centroid 0.6 mm off the axis, tilted it by 0.05°; noise on a faint needle)
        span_lo, span_hi = _needle_span(cand_points_mm, fit_point, fit_dir)
        mid = 0.5 * (edges[:-1] + edges[1:])
        ok &= (mid >= span_lo) & (mid <= span_hi)
        # and, on a needle that crosses the slices, the sections within the end shear of its ends
        # (not where the slice-profile model may give the depth line: it needs the needle's
        # whole extent; two end sections fewer moved a gapped phantom's rise by 6 %, 0.4°)
        if planes is None:
            ok = _without_end_shear(ok, mid, fit_dir, normal, max(thickness, spacing), section)
        if ok.sum() < 2:
            break
        tc = swt[ok] / sw[ok]
        uc = swu[ok] / sw[ok]
        vc = swv[ok] / sw[ok]
        ww = sw[ok]
        flank = None
        if unclipped is not None:
            w_flank = np.where(unclipped, w_t, 0.0)
            sw_f = np.asarray(
                np.bincount(bins_t, weights=w_flank, minlength=n_bins)[ok], dtype=np.float64
            )
            swu_f = np.bincount(bins_t, weights=w_flank * u_t, minlength=n_bins)[ok]
            usable = sw_f > FLANK_MIN_SIGNAL * ww
            if usable.sum() >= max(2, len(ww) // 2):
                flank = (usable, swu_f[usable] / sw_f[usable], sw_f[usable])
        # weighted line fits u = u0 + su t, v = v0 + sv t; in the image plane (v) robustly: a
        # section whose background a skin edge or a metal streak beside the needle spoils is
        # pulled off the line there, and no sampling bias is at stake.  Across the slices (u)
        # plain: there the centroids carry the slice-phase bias, which a reweighting by residual
        # would turn into a tilt on a needle that crosses the slices.  On gapped thick stacks
        # (``planes`` given) a needle close to the slice plane has its across-slice line fitted
        # through a model of the slice profile instead (:func:`_profile_line`).
        design = np.stack([np.ones_like(tc), tc], axis=1)
        # the tilt across the slices of a needle that lies along them, from the voxels near the
        # axis (see :func:`_near_axis_window`)
        slope_u = None
        if abs(float(fit_dir @ normal)) * float(tc.max() - tc.min()) < TILT_MAX_RISE * spacing:
            near = w_t * _near_axis_window(u_t, v_t, sin_n, a_in, half_u, thickness, spacing, pix)
            slope_u = _section_slope(bins_t, n_bins, ok, design, near, u_t, ww)
        if slope_u is not None:
            coef_u = np.array([_offset_at(slope_u, tc, uc, ww), slope_u])
        else:
            coef_u = _wls(design, uc, ww)
        e1_n = float(e1 @ normal)
        if grid is not None and slope_u is None:
            # a needle that crosses slice planes: the centroids' slice-phase bias changes along
            # it; fitted with the line where the data tell them apart
            corrected = _phase_corrected_line(
                tc,
                uc,
                ww,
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
            coef_u[0] = _offset_at(float(coef_u[1]), tc[usable], uc_f, w_f)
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
            modelled = _profile_line(
                tc, cells, planes[k0 : k0 + n_k], _effective_fwhm(thickness), start, SSP_MODEL_SHAPE
            )
            if modelled is not None:
                profile_modelled = True
                alpha, beta = modelled
                coef_u = np.array([(alpha - zeta_fp) / e1_n, (beta - dzeta_dt) / e1_n])
        coef_v = _robust_line(design, vc, ww)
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
        seen = _seen_along(rel, w_t, fit_dir, normal, pix, thickness)
        t_seen = rel @ seen
        centres, profile = _end_profile(t_seen, w_t, section)
        # what lies off the needle's path is not the needle (see :func:`_off_axis_nodes`)
        _, e2_end = _perp_basis(fit_dir, normal)
        _, moment = _end_profile(t_seen, w_t * (rel @ e2_end), section)
        off_axis = _off_axis_nodes(profile, moment, pix)
        t_range = _needle_span(cand_points_mm, fit_point, fit_dir)
        plateau = _median(profile[profile > 0]) if np.any(profile > 0) else 0.0
        t_lo, t_hi = _half_max_ends(centres, profile, plateau, t_range, off_axis)
        if EDGE_ENDS and abs(float(fit_dir @ normal)) < 0.1:
            # where a tissue edge crosses an end obliquely, its background from the edge's line
            w_end = _edge_corrected_end_weights(
                box, in_tube, w_t, fit_point, fit_dir, e2_end, (t_lo, t_hi), a_in, pix, weight_cap
            )
            if not np.array_equal(w_end, w_t):
                _, profile_end = _end_profile(t_seen, w_end, section)
                t_lo, t_hi = _half_max_ends(centres, profile_end, plateau, t_range, off_axis)
    bow = _in_plane_bow(*sections) if sections is not None else None
    # the ends are along the final axis, from its point (t = 0 there)
    return _AxisFit(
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


def _straight_edge(t: FloatArray, v: FloatArray, hu: FloatArray, pix: float) -> FloatArray | None:
    """A blurred straight step ``a + b / (1 + exp(-(t cos phi + v sin phi - c) / s))`` fitted
    (Gauss-Newton) to the HU ``hu`` at in-plane positions ``(t, v)`` (mm), as ``(a, b, phi, c,
    s)``, or None when the values are not such a step: a contrast under EDGE_MIN_CONTRAST, a
    misfit over EDGE_MAX_MISFIT of it, or a blur outside a twentieth of a pixel to 3 pixels."""
    if hu.size < 30:
        return None
    ordered = np.sort(hu)  # the 10th and 90th percentiles (order statistics)
    lo_v, hi_v = float(ordered[hu.size // 10]), float(ordered[hu.size - 1 - hu.size // 10])
    if hi_v - lo_v < EDGE_MIN_CONTRAST:
        return None
    # the start: the step's normal from the dark side's centroid to the bright side's, and its
    # line through their midpoint
    high = hu > 0.5 * (lo_v + hi_v)
    t_lo, v_lo, t_hi, v_hi = t[~high].mean(), v[~high].mean(), t[high].mean(), v[high].mean()
    phi = math.atan2(v_hi - v_lo, t_hi - t_lo)
    c0 = 0.5 * ((t_lo + t_hi) * math.cos(phi) + (v_lo + v_hi) * math.sin(phi))
    coef = np.array([lo_v, hi_v - lo_v, phi, c0, pix], dtype=float)

    def residual(c: FloatArray) -> FloatArray:
        x = (t * math.cos(c[2]) + v * math.sin(c[2]) - c[3]) / max(c[4], 1e-3)
        return np.asarray(c[0] + c[1] / (1.0 + np.exp(-np.clip(x, -50, 50))) - hu, dtype=float)

    r = residual(coef)
    steps = np.array([1.0, 1.0, 1e-3, 1e-3, 1e-3])
    for _ in range(30):
        jac = np.stack(
            [(residual(coef + np.eye(5)[i] * steps[i]) - r) / steps[i] for i in range(5)], 1
        )
        step, *_ = np.linalg.lstsq(jac, -r, rcond=None)
        for _halving in range(4):
            trial = coef + step
            r_trial = residual(trial)
            if float(r_trial @ r_trial) <= float(r @ r):
                break
            step = 0.5 * step
        else:
            break
        coef, r = trial, r_trial
        if np.max(np.abs(step[2:])) < 1e-6 and np.max(np.abs(step[:2])) < 1e-3:
            break
    contrast = abs(float(coef[1]))
    misfit = 1.4826 * _median(np.abs(r - _median(r)))
    if (
        not np.all(np.isfinite(coef))
        or contrast < EDGE_MIN_CONTRAST
        or misfit > EDGE_MAX_MISFIT * contrast
        or not 0.05 * pix <= coef[4] <= 3.0 * pix
    ):
        return None
    return coef


def _edge_corrected_end_weights(
    box: _Box,
    in_tube: NDArray[np.intp],
    w_t: FloatArray,
    point: FloatArray,
    axis: FloatArray,
    across: FloatArray,
    ends: tuple[float, float],
    exclude_mm: float,
    pix: float,
    weight_cap: float | None,
) -> FloatArray:
    """The tube weights ``w_t`` with the background under each end's voxels taken from a straight
    tissue edge fitted in that end's surroundings, slice by slice, where one crosses the end.

    A tip that ends on an oblique skin edge has air under the needle on one side of the edge and
    fat on the other, within a millimetre or two.  The top-hat's opening there reaches under the
    needle from the fat beside it and takes fat for the background of pixels that lie over air:
    the last 2-3 mm lose up to a third of their excess and the end comes out about 0.5 mm short.
    The edge's own line, fitted beside the needle and continued under it, tells which side each
    voxel is on.  Only for a needle along the slices (``across``: the in-plane normal to it),
    and only in the slices that carry the end's signal (elsewhere the line would be continued
    across the whole tube for no signal, and its small misfit summed over it); voxels within
    ``exclude_mm`` of the axis are the needle's and left out of the fit, except beyond the end.
    """
    out = w_t.copy()
    t_all = box.points_mm @ axis - float(point @ axis)
    tube_index = np.full(len(box.hu), -1, dtype=np.intp)
    tube_index[in_tube] = np.arange(len(in_tube))
    for t_end, side in ((ends[0], -1.0), (ends[1], 1.0)):
        # the end's window: within EDGE_WINDOW_MM along and across the needle
        idx = np.flatnonzero(np.abs(t_all - t_end) <= EDGE_WINDOW_MM)
        v = (box.points_mm[idx] - point) @ across
        keep = np.abs(v) <= EDGE_WINDOW_MM
        idx, v = idx[keep], v[keep]
        t, k, tube = t_all[idx], box.voxels[idx, 0], tube_index[idx]
        if not np.any(tube >= 0):
            continue
        per_slice = np.bincount(k[tube >= 0] - k.min(), weights=w_t[tube[tube >= 0]])
        if per_slice.max() <= 0:
            continue
        beyond = side * (t - t_end) > 1.5
        for kk in np.flatnonzero(per_slice >= 0.25 * per_slice.max()) + k.min():
            in_slice = k == kk
            fit_at = in_slice & ((np.abs(v) > exclude_mm) | beyond)
            edge = _straight_edge(t[fit_at], v[fit_at], box.hu[idx[fit_at]], pix)
            if edge is None:
                continue
            a, b, phi, c, s = (float(x) for x in edge)
            # the edge must cross the needle near its end, not lie beside it
            if abs(t_end * math.cos(phi) - c) > 0.5 * EDGE_WINDOW_MM * max(abs(math.cos(phi)), 0.2):
                continue
            mine = in_slice & (tube >= 0)
            x = (t[mine] * math.cos(phi) + v[mine] * math.sin(phi) - c) / s
            w_new = box.hu[idx[mine]] - (a + b / (1.0 + np.exp(-np.clip(x, -50, 50))))
            if weight_cap is not None:
                w_new = np.minimum(w_new, weight_cap)
            out[tube[mine]] = w_new
    return out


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
    coef = _robust_line(design, v, w)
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


def _seen_along(
    rel_mm: FloatArray,
    w: FloatArray,
    axis: FloatArray,
    normal: FloatArray,
    pixel_mm: float,
    thickness_mm: float,
) -> FloatArray:
    """The vector ``m`` such that ``rel_mm @ m`` is where along the axis each voxel sees the
    needle (``rel_mm``: the voxels' offsets from a point of the axis; the axis a unit vector).

    A voxel's response is narrow in the image plane (a pixel and the reconstruction kernel)
    and wide along the slice normal (the slice profile).  A needle that crosses the slices
    obliquely passes through that elongated response away from the voxel's own position along
    the axis: on a 20° gantry-tilted 2.5 mm stack a voxel 3 mm off the axis sees the needle
    about 1 mm further along it than its centre lies.  Binned by their centres, the voxels
    beyond the tip of such a needle carry its signal past the tip, and the ends come out too
    long by up to a millimetre.

    With the response and the needle's cross-section taken as Gaussian (covariance ``S``),
    the response along the axis line peaks at ``t* = (axis' S^-1 rel) / (axis' S^-1 axis)``:
    the generalised least-squares point of the line.  ``S`` holds, in the image plane, the
    needle's own measured spread across the axis (the weighted variance of the voxels'
    in-plane distance from it: pixel, kernel and needle width together, at least a box
    pixel's ``pixel^2 / 12``), along the normal the slice profile (a Gaussian of FWHM the slice
    thickness), and across the axis the needle's width (taken as 1 mm, as in
    :func:`_effective_fwhm`).  For a needle in the slice plane or along the normal, and for
    isotropic voxels, ``m`` is the axis itself.
    """
    in_plane = _cross(axis, normal)
    if float(np.linalg.norm(in_plane)) < 1e-6:  # along the normal: the slice profile places it
        return np.asarray(axis, dtype=np.float64)
    in_plane = in_plane / np.linalg.norm(in_plane)
    positive = np.maximum(w, 0.0)
    total = float(positive.sum())
    needle_var = NEEDLE_WIDTH_MM**2 / 16.0  # a disk of diameter D: D^2 / 16 along each line
    spread = float(positive @ (rel_mm @ in_plane) ** 2) / total if total > 0 else 0.0
    pixel_var = max(spread - needle_var, pixel_mm**2 / 12.0)
    slice_var = (thickness_mm / (2.0 * math.sqrt(2.0 * math.log(2.0)))) ** 2
    eye = np.eye(3)
    cov = (
        pixel_var * eye
        + (slice_var - pixel_var) * np.outer(normal, normal)
        + needle_var * (eye - np.outer(axis, axis))
    )
    m = np.linalg.solve(cov, axis)
    return np.asarray(m / float(axis @ m), dtype=np.float64)


def _end_profile(t_seen: FloatArray, w: FloatArray, step: float) -> tuple[FloatArray, FloatArray]:
    """The needle's longitudinal profile: the weights ``w`` spread onto nodes ``step`` apart
    along the axis, each shared between its two nearest nodes in proportion to nearness
    (cloud-in-cell).

    Summed by section instead, a voxel counts wholly in one section or the next: where the
    voxels' positions cluster along the axis, as on a sheared (gantry-tilted) stack, some
    sections catch a cluster fewer and the profile dips by half, enough to stop a needle
    several millimetres short of its tip.  Shared between nodes, a regular row of voxels ``step``
    apart gives every node the same share.
    Returns the nodes' positions and the profile there (both ascending along the axis).
    """
    origin = float(t_seen.min()) - step
    position = (t_seen - origin) / step
    below = np.floor(position).astype(np.intp)
    frac = position - below
    n_nodes = int(below.max()) + 2
    profile = np.bincount(below, weights=w * (1.0 - frac), minlength=n_nodes) + np.bincount(
        below + 1, weights=w * frac, minlength=n_nodes
    )
    return origin + step * np.arange(n_nodes, dtype=np.float64), np.asarray(profile)


def _off_axis_nodes(profile: FloatArray, moment: FloatArray, pixel_mm: float) -> NDArray[np.bool_]:
    """The nodes of a longitudinal profile whose signal is centred off the needle's own path in
    the image plane: ``moment`` is the profile of the weights times their in-plane distance
    across the axis, so ``moment / profile`` is each node's centroid offset.  Walking out from
    the needle's middle node to each end, a node is off the path when its offset differs by
    more than ``ON_AXIS_MAX`` pixels (at least ``NEEDLE_WIDTH_MM``) from the median of the last
    three nodes that carried the needle (at least half the profile's median) on the way.

    Beyond a tip that ends on an oblique skin edge, a metal streak along the needle's line can
    leave a dark ray on the axis and a bright ridge of fat beside it, which the top-hat keeps
    whole: as much signal as the needle's, for 4 mm past the tip, but centred 1.7 pixels off
    the axis.  Along the needle the centroid moves by a tenth of a pixel from node to node, on
    a straight needle as on a bent one (compared with the straight axis instead, the ends of a
    needle bowed by 2 mm were cut 5-10 mm short).
    """
    limit = max(ON_AXIS_MAX * pixel_mm, NEEDLE_WIDTH_MM)
    offset = np.where(profile > 0, moment / np.where(profile > 0, profile, 1.0), 0.0)
    positive = profile[profile > 0]
    off = np.zeros(len(profile), dtype=bool)
    if positive.size == 0:
        return off
    strong = profile >= 0.5 * _median(positive)
    carrying = np.flatnonzero(strong)
    middle = int(carrying[len(carrying) // 2])
    # plain Python floats: a node at a time, numpy's per-call cost would be most of the time
    offsets, signal, is_strong = offset.tolist(), profile.tolist(), strong.tolist()
    for step in (1, -1):
        recent = [offsets[middle]]
        k = middle + step
        while 0 <= k < len(signal):
            if signal[k] > 0 and abs(offsets[k] - _median_of_few(recent[-3:])) > limit:
                off[k] = True
            elif is_strong[k]:
                recent.append(offsets[k])
            k += step
    return off


def _median_of_few(values: list[float]) -> float:
    """The median of one to three numbers, as ``np.median`` gives it (two: their mean)."""
    ordered = sorted(values)
    n = len(ordered)
    return ordered[n // 2] if n % 2 else (ordered[n // 2 - 1] + ordered[n // 2]) / 2.0


def _in_one_slice(per_slice: FloatArray) -> bool:
    """Whether a needle's signal, summed per slice (``per_slice``, negative parts left out), is
    in one slice: the next strongest holds less than ``SSP_MODEL_MIN_SECOND_SLICE`` of the
    strongest, too little to tell the needle's depth from the ratio between slices."""
    ranked = np.sort(per_slice)[::-1]
    return ranked.size < 2 or bool(ranked[1] < SSP_MODEL_MIN_SECOND_SLICE * ranked[0])


def _seen_in_one_slice(box: _Box, weights: FloatArray) -> bool:
    """:func:`_in_one_slice` for the needle's weights over the box voxels."""
    k = box.voxels[:, 0] - int(box.lo[0])
    per_slice = np.bincount(k, weights=np.clip(weights, 0.0, None))
    return _in_one_slice(np.asarray(per_slice, dtype=np.float64))


def _second_slice_fraction(box: _Box, weights: FloatArray) -> float:
    """The needle's signal in its next strongest slice as a fraction of its strongest slice's
    (0 when it shows in one slice only).  The sums are signed, so the tube's noise averages out
    instead of adding up."""
    k = box.voxels[:, 0] - int(box.lo[0])
    ranked = np.sort(np.bincount(k, weights=weights))[::-1]
    if ranked.size < 2 or ranked[0] <= 0:
        return 0.0
    return float(max(float(ranked[1]), 0.0) / float(ranked[0]))


def _gapped_slice_planes(volume: CTVolume) -> FloatArray | None:
    """The slice planes' positions along the normal when the needle's depth across the slices
    is to be fitted through a model of the slice profile (:func:`_profile_line`), else None.

    That is for an axial stack (no gantry tilt) of slices at least ``SSP_MODEL_MIN_THICKNESS_MM``
    thick that sample a needle so coarsely that the across-slice centroid is off by a tenth of
    the spacing or more for a Gaussian profile of the nominal thickness (the needle's own width
    added, :func:`_effective_fwhm`): in practice 5 mm slices with gaps between them (spacing
    >= ~1.2 x thickness).  Everywhere else the centroid line (model-free) is kept: contiguous
    and overlapping slices bias the centroid by a few hundredths of the spacing only, and on the
    benchmark's random phantoms the model did not help gapped 2.5-3 mm slices (better and worse
    about equally often: there the needle's own width and a clipped top weigh more on the
    profile's shape) nor gantry-tilted stacks.
    """
    if not SSP_MODEL or volume.n_slices < 3 or not volume.uniform_spacing:
        return None
    if (volume.slice_thickness_mm or 0.0) < SSP_MODEL_MIN_THICKNESS_MM:
        return None
    if abs(float(volume.slice_normal[2])) < np.cos(np.radians(0.5)):
        return None
    planes = np.asarray(volume.slice_origins_mm @ volume.slice_normal, dtype=np.float64)
    if _gaussian_centroid_bias(planes, volume.slice_thickness_mm) < SSP_MODEL_MIN_BIAS:
        return None
    return planes


def _gaussian_centroid_bias(planes: FloatArray, thickness_mm: float | None) -> float:
    """The largest slice-phase bias, in spacings, of the across-slice centroid of a needle
    sampled by slice planes at ``planes`` (evenly spaced, along the normal) with a Gaussian
    profile of the nominal thickness, the needle's width added (:func:`_effective_fwhm`)."""
    spacing = abs(float(planes[-1] - planes[0])) / (len(planes) - 1)
    fwhm = _effective_fwhm(float(thickness_mm or spacing))
    # the centroid of a needle at depths over one spacing in the middle of the stack
    zeta = planes[len(planes) // 2] + np.linspace(0.0, spacing, 64) * np.sign(
        planes[-1] - planes[0]
    )
    prof = _profile(zeta[:, None] - planes[None, :], fwhm, SSP_MODEL_SHAPE)
    centroid = (prof @ planes) / np.maximum(prof.sum(axis=1), 1e-300)
    return float(np.max(np.abs(centroid - zeta))) / spacing


class _PlaneGrid(NamedTuple):
    """The slice planes along the normal: ``ζ = plane_0 + k step``, and the largest slice-phase
    bias of a Gaussian profile of the nominal thickness sampled by them (mm)."""

    plane_0: float
    step: float
    gaussian_bias_mm: float


def _plane_grid(volume: CTVolume) -> _PlaneGrid | None:
    """The slice planes of a stack of at least 3 evenly spaced slices (gantry-tilted or not)
    whose sampling could bias the centroid by ``PHASE_MIN_GAUSSIAN_BIAS`` spacings or more (for
    a Gaussian profile of the nominal thickness, :func:`_gaussian_centroid_bias`), else None: on
    1 mm and on overlapping slices the bias is a few thousandths of a millimetre, and a
    harmonic would only fit noise there."""
    if volume.n_slices < 3 or not volume.uniform_spacing:
        return None
    zeta = np.asarray(volume.slice_origins_mm @ volume.slice_normal, dtype=np.float64)
    step = float(zeta[-1] - zeta[0]) / (volume.n_slices - 1)
    if abs(step) < 1e-6:
        return None
    bias = _gaussian_centroid_bias(zeta, volume.slice_thickness_mm)
    if bias < PHASE_MIN_GAUSSIAN_BIAS:
        return None
    return _PlaneGrid(float(zeta[0]), step, bias * abs(step))


def _phase_tilt_bound_deg(
    grid: _PlaneGrid | None,
    rise_mm: float,
    length_mm: float,
    fitted: bool,
    min_rise_spacings: float = TILT_MAX_RISE,
) -> float | None:
    """How far the slice-phase bias could tilt a needle across the slices when its line was
    fitted without it, or None where that is not at stake.

    At stake on evenly spaced stacks whose sampling can bias the centroid (``grid``, from
    :func:`_plane_grid`; None where it cannot, or where the profile model gives the line) for a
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


def _phase_corrected_line(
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
    line = _wls(design, u, w)
    sol = line.copy()
    full = design
    for _ in range(30):
        zeta = zeta_at_0 + dzeta_dt * t + e1_n * (sol[0] + sol[1] * t)
        phase = np.mod((zeta - plane_0) / step, 1.0)
        sines = np.stack([np.sin(2.0 * np.pi * (m + 1) * phase) for m in range(harmonics)], 1)
        full = np.column_stack([design, sines])
        new = _wls(full, u, w)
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


def _effective_fwhm(thickness_mm: float) -> float:
    """The FWHM of a needle's profile across the slices: the nominal slice thickness (DICOM's
    SliceThickness is the FWHM of the slice sensitivity profile) widened by the needle's own
    width across, ``NEEDLE_WIDTH_MM``, in quadrature."""
    return float(np.hypot(thickness_mm, NEEDLE_WIDTH_MM))


def _profile(x: FloatArray, fwhm: float, shape: float) -> FloatArray:
    """A symmetric slice profile, 1 at 0 and 1/2 at ``+-fwhm / 2``: the generalised Gaussian
    ``exp(-ln2 |2x / fwhm|^shape)`` (``shape`` 2: a Gaussian)."""
    return np.asarray(np.exp(-np.log(2.0) * np.abs(2.0 * x / fwhm) ** shape), dtype=np.float64)


def _profile_line(
    t: FloatArray,
    cells: FloatArray,
    planes: FloatArray,
    fwhm: float,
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

    def residual(coef: FloatArray) -> FloatArray:
        prof = _profile((coef[0] + coef[1] * t)[:, None] - planes[None, :], fwhm, shape)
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


def _wls(design: FloatArray, y: FloatArray, w: FloatArray) -> FloatArray:
    sqw = np.sqrt(w)
    coef, *_ = np.linalg.lstsq(design * sqw[:, None], y * sqw, rcond=None)
    return np.asarray(coef, dtype=np.float64)


def _robust_line(design: FloatArray, y: FloatArray, w: FloatArray, k: float = 2.0) -> FloatArray:
    """Weighted least squares with Huber weights (a few reweightings): sections whose centroid a
    local background error pulls off the line (where the needle crosses the skin, say) count
    less, while normal scatter keeps full weight."""
    coef = _wls(design, y, w)
    for _ in range(4):
        r = (y - design @ coef) * np.sqrt(w / w.mean())
        scale = 1.4826 * _median(np.abs(r - _median(r)))
        if scale <= 0:
            break
        a = np.abs(r) / (k * scale)
        hub = np.where(a <= 1.0, 1.0, 1.0 / np.maximum(a, 1e-12))
        coef = _wls(design, y, w * hub)
    return coef


def _half_max_ends(
    centres: FloatArray,
    sw: FloatArray,
    plateau: float,
    t_range: tuple[float, float],
    off_axis: NDArray[np.bool_] | None = None,
) -> tuple[float, float]:
    """Where the longitudinal profile ``sw`` (at section positions ``centres``) crosses half of
    its plateau at each end, by linear interpolation.

    Only the longest run of sections above half within ``t_range`` (the thresholded needle's own
    extent plus a margin) counts, so anatomy touching the tip (a rib edge) does not lengthen it;
    and only sections centred on the needle's path (not ``off_axis``, see
    :func:`_off_axis_nodes`), so a bright ridge beside the needle's line beyond its tip does not
    either.
    """
    half = 0.5 * plateau
    inside = (centres >= t_range[0]) & (centres <= t_range[1])
    on_axis = np.ones_like(inside) if off_axis is None else ~off_axis
    above = (sw >= half) & inside & on_axis
    if not above.any():
        return float(centres[0]), float(centres[-1])
    # longest run of sections above half, bridging short dips (where the needle crosses the
    # skin or another edge, the local background is uncertain for a few sections)
    idx = np.flatnonzero(above)
    step = _median(np.diff(centres)) if centres.size > 1 else 1.0
    bridge = max(2, int(np.ceil(MAX_DIP_MM / max(step, 1e-6))))
    breaks = np.flatnonzero(np.diff(idx) > bridge)
    starts = np.concatenate([[0], breaks + 1])
    stops = np.concatenate([breaks, [idx.size - 1]])
    longest = int(np.argmax(stops - starts))
    i, j = int(idx[starts[longest]]), int(idx[stops[longest]])
    # the run may stop at the range limit while the profile is still above half: follow it out
    # to where it drops (a few mm at most), so the crossing is interpolated, never extrapolated
    limit_lo, limit_hi = t_range[0] - 1.5, t_range[1] + 1.5
    while i > 0 and sw[i - 1] >= half and on_axis[i - 1] and centres[i - 1] >= limit_lo:
        i -= 1
    while j < len(sw) - 1 and sw[j + 1] >= half and on_axis[j + 1] and centres[j + 1] <= limit_hi:
        j += 1

    def cross(k_out: int, k_in: int) -> float:
        if k_out < 0 or k_out >= len(sw):
            return float(centres[k_in])
        y0, y1 = sw[k_out], sw[k_in]
        if y0 >= half or y1 == y0:
            return float(centres[k_in])
        f = (half - y0) / (y1 - y0)
        return float(centres[k_out] + f * (centres[k_in] - centres[k_out]))

    lo, hi = cross(i - 1, i), cross(j + 1, j)
    return (
        _steepest_edge(centres, sw, lo, -1, plateau),
        _steepest_edge(centres, sw, hi, +1, plateau),
    )


def _steepest_edge(
    centres: FloatArray, sw: FloatArray, guess: float, side: int, plateau: float | None = None
) -> float:
    """Refine an end of the needle to where its longitudinal profile falls fastest.

    For a blurred end the steepest fall and the half-maximum coincide; when something bright
    continues beyond the tip (a metal streak along the needle's line, a rib edge) the half-maximum
    drifts outwards but the steepest fall stays at the end.  The search covers ``MAX_DIP_MM``
    inwards of ``guess`` and 1.5 mm beyond it; the peak of the smoothed slope is located to a
    fraction of a section by a parabola.

    With the ``plateau`` given, only a fall from the needle to what lies beyond it counts: the
    three sections inwards of it average at least ``END_LEVEL_INSIDE`` of the plateau and the
    three outwards less than ``END_LEVEL``.  A fall within the needle's own signal, which
    oscillates along a needle that crosses sheared (gantry-tilted) slices or the pixel grid of
    an extended-HU scan, is not an end.
    """
    if centres.size < 5 or np.any(np.diff(centres) <= 0):
        return guess
    outward_fall = -np.gradient(sw, centres) * side  # > 0 where the profile falls outwards
    smooth = np.convolve(outward_fall, [0.25, 0.5, 0.25], mode="same")
    if side > 0:
        window = (centres >= guess - MAX_DIP_MM) & (centres <= guess + 1.5)
    else:
        window = (centres >= guess - 1.5) & (centres <= guess + MAX_DIP_MM)
    if plateau is not None and plateau > 0:
        keep = []
        for i in np.flatnonzero(window):
            inner = sw[max(0, i - 3) : i] if side > 0 else sw[i + 1 : i + 4]
            outer = sw[i + 1 : i + 4] if side > 0 else sw[max(0, i - 3) : i]
            if (
                inner.size
                and outer.size
                and np.mean(inner) >= END_LEVEL_INSIDE * plateau
                and np.mean(outer) < END_LEVEL * plateau
            ):
                keep.append(i)
        window = np.zeros_like(window)
        window[np.asarray(keep, dtype=np.int64)] = True
    idx = np.flatnonzero(window)
    if idx.size < 3 and plateau is None:
        return guess
    if idx.size == 0:
        return guess
    k = int(idx[np.argmax(smooth[idx])])
    if k == 0 or k == len(sw) - 1 or smooth[k] <= 0:
        return guess
    y0, y1, y2 = smooth[k - 1], smooth[k], smooth[k + 1]
    denom = y0 - 2 * y1 + y2
    offset = 0.5 * (y0 - y2) / denom if denom < 0 else 0.0
    offset = float(np.clip(offset, -0.5, 0.5))
    step = 0.5 * (centres[k + 1] - centres[k - 1])
    return float(centres[k] + offset * step)


# --------------------------------------------------------------------------- tip, slice rule


def _end_surroundings_hu(volume: CTVolume, end: FloatArray, axis: FloatArray) -> float:
    """Median HU in a shell 3-8 mm around ``end``, outside the needle's tube."""
    radius = 8.0
    vox = volume.patient_to_voxel(end[None, :])[0]
    sr, sc = volume.pixel_spacing_mm
    ds = radius / max(volume.slice_spacing_mm, 1e-3)
    reach = np.array([ds, radius / sr, radius / sc])
    lo = np.floor(vox - reach).astype(int)
    hi = np.ceil(vox + reach).astype(int)
    shape = np.array(volume.shape)
    lo = np.clip(lo, 0, shape - 1)
    hi = np.clip(hi, 0, shape - 1)
    rel = volume.voxel_grid_to_patient(lo, hi) - end  # the block's voxels, in raster order
    dist = np.linalg.norm(rel, axis=1)
    t = rel @ axis
    off = np.linalg.norm(rel - np.outer(t, axis), axis=1)
    sel = (dist >= 3.0) & (dist <= radius) & (off >= 3.0)
    if not sel.any():
        return float("nan")
    return _median(volume.hu[_region(lo, hi)].reshape(-1)[sel])


def _slice_rule(
    volume: CTVolume, cand: Candidate, direction: FloatArray, box: _Box, weights: FloatArray
) -> tuple[int, tuple[int, ...], tuple[float, ...], tuple[float, ...]]:
    """The paper's slice rule (§V.A, Fig. 11); returns the chosen slice, the needle slices, and
    per needle slice its brightness (summed HU above background) and needle-part length (mm).

    Brightness is the needle's integrated signal in the slice, not its maximum: a clipped scanner
    saturates the needle's core at 3071 HU in several slices, and the maximum can no longer tell
    them apart.
    """
    slices = np.unique(cand.voxels[:, 0])
    signal = np.bincount(
        box.voxels[:, 0], weights=np.clip(weights, 0.0, None), minlength=volume.n_slices
    )
    pix = float(min(volume.pixel_spacing_mm))
    brightness: list[float] = []
    lengths: list[float] = []
    for s in slices:
        sel = cand.voxels[:, 0] == s
        brightness.append(float(signal[s]))
        t = cand.points_mm[sel] @ direction
        lengths.append(float(t.max() - t.min()) + pix)
    order = np.argsort(brightness)[::-1]
    if len(slices) % 2 == 1:
        chosen = int(order[0])
    else:
        a, b = int(order[0]), int(order[1])
        chosen = b if lengths[b] > lengths[a] + pix else a
    return int(slices[chosen]), tuple(int(s) for s in slices), tuple(brightness), tuple(lengths)


#: the part of the needle's length (its middle) whose signal :func:`needle_slice_signals` sums
SIGNAL_MIDDLE = 0.8


def needle_slice_signals(
    volume: CTVolume, box: _Box, fit: _AxisFit, clip_top_hu: float | None = None
) -> tuple[SliceSignal, ...]:
    """The needle's signal in every slice its tube reaches: the weights (excess above the
    section's background) of the tube's voxels in that slice over the middle ``SIGNAL_MIDDLE`` of
    its length, times the pixel area, per mm of that length (HU mm), with the slice plane's z.
    A slice where one of those voxels is clipped (at ``clip_top_hu``), or has its weight capped
    by the axis fit (``fit.weight_cap``), is marked ``clipped``: its signal is only a lower
    bound (a 1.65 mm needle at a 5 mm slice's centre peaks above 3071 HU).

    For a needle that lies along the slices of an axial stack these are samples of the slice
    profile at the needle's depth, ``A P(z_needle - z_slice)``: what the sweep fit models on
    gapped thick stacks (:func:`needlect.calibrate.slice_profile_fit`), where one scan's
    centroid cannot place a needle seen in one slice only.  The ends are left out: there the
    signal falls along the needle, not across the slices.
    """
    length = fit.t_hi - fit.t_lo
    margin = 0.5 * (1.0 - SIGNAL_MIDDLE) * length
    t = (box.points_mm - fit.point) @ fit.direction
    middle = (t >= fit.t_lo + margin) & (t <= fit.t_hi - margin) & (fit.weights != 0.0)
    if not middle.any() or length <= 0:
        return ()
    k = box.voxels[middle, 0]
    k0 = int(k.min())
    sums = np.bincount(k - k0, weights=fit.weights[middle])
    sr, sc = volume.pixel_spacing_mm
    per_mm = sums * (sr * sc) / (SIGNAL_MIDDLE * length)
    clipped = np.zeros(len(sums), dtype=bool)
    if clip_top_hu is not None:
        at_top = box.hu[middle] >= clip_top_hu - 0.5
        if fit.weight_cap is not None:
            at_top |= fit.weights[middle] >= fit.weight_cap - 1.0
        clipped[np.unique(k[at_top] - k0)] = True
    z_planes = volume.slice_origins_mm[k0 : k0 + len(sums), 2]
    return tuple(
        SliceSignal(float(z), float(s), bool(c))
        for z, s, c in zip(z_planes, per_mm, clipped, strict=True)
    )


def _slice_plane_z(volume: CTVolume, index: int, point: FloatArray) -> float:
    """LPS z of ``point`` moved along the slice normal onto the centre plane of slice ``index``.

    For an axial stack this is the slice's z position; for a tilted stack it is the z of the
    chosen slice plane at the needle.
    """
    normal = volume.slice_normal
    offset = float((volume.slice_origins_mm[index] - point) @ normal)
    return float((point + offset * normal)[2])


def measure_needle(
    volume: CTVolume, ideal_direction: FloatArray | None = None
) -> NeedleMeasurement:
    """Find the needle in ``volume`` and measure it (see the module docstring).

    Parameters
    ----------
    volume:
        the CT volume.
    ideal_direction:
        optional ideal root->tip unit vector (LPS); the measured axis is oriented to agree.

    Raises
    ------
    NeedleNotFoundError
        no needle-shaped object, or two equally needle-like objects.
    """
    warnings: list[str] = []
    thickness = float(volume.slice_thickness_mm or volume.slice_spacing_mm or 1.0)
    margin = SSP_HALF_WIDTHS * max(thickness, volume.slice_spacing_mm) + 6.0
    found = find_needle_near_binned(volume, margin)
    if found is None:
        excess = thin_structure_excess(volume)
        cand, level, whole = choose_needle(volume, excess)
    else:
        excess, cand, level, whole = found
    box = _box(volume, excess, whole, margin)
    clip_top = saturation_level(box.hu)
    planes = _gapped_slice_planes(volume)
    # the slice-phase bias along the needle is fitted (and, where it cannot be, bounded) where
    # the profile model does not give the line
    plane_grid = _plane_grid(volume) if planes is None else None
    fit = _refine_axis(
        volume,
        box,
        whole.centre_mm,
        whole.axis,
        whole.points_mm,
        clip_top_hu=clip_top,
        planes=planes,
        grid=plane_grid,
    )
    p_lo = fit.point + fit.t_lo * fit.direction
    p_hi = fit.point + fit.t_hi * fit.direction
    direction = fit.direction
    # orientation
    if ideal_direction is not None:
        ideal = np.asarray(ideal_direction, dtype=np.float64)
        if float(direction @ ideal) < 0:
            direction = -direction
            p_lo, p_hi = p_hi, p_lo
        decided = "ideal direction"
        root, tip = p_lo, p_hi
    else:
        hu_lo = _end_surroundings_hu(volume, p_lo, direction)
        hu_hi = _end_surroundings_hu(volume, p_hi, direction)
        if np.isfinite(hu_lo) and np.isfinite(hu_hi) and abs(hu_lo - hu_hi) > 100.0:
            tip_is_hi = hu_hi > hu_lo
            decided = "deeper in the body"
        else:
            tip_is_hi = bool(p_hi[1] >= p_lo[1])
            decided = "posterior end (no body contrast between the ends)"
        root, tip = (p_lo, p_hi) if tip_is_hi else (p_hi, p_lo)
        direction = (tip - root) / max(float(np.linalg.norm(tip - root)), 1e-9)
    mid = 0.5 * (root + tip)
    z_se = float(np.sqrt(max(fit.point_cov[2, 2], 0.0)))
    slice_index, needle_slices, peaks, parts = _slice_rule(
        volume, cand, direction, box, fit.weights
    )
    z_slice = _slice_plane_z(volume, slice_index, mid)
    # warnings
    shape = np.array(volume.shape)
    vx = cand.voxels
    if (
        np.any(vx[:, 1:] == 0)
        or np.any(vx[:, 1] == shape[1] - 1)
        or np.any(vx[:, 2] == shape[2] - 1)
    ):
        warnings.append("needle touches the edge of the field of view: its end there is the edge")
    if np.any(vx[:, 0] == 0) or np.any(vx[:, 0] == shape[0] - 1):
        warnings.append(
            "needle signal reaches the first or last slice: the scan may not cover it fully "
            "and z may be biased"
        )
    if clip_top is not None:
        vx = cand.voxels
        n_sat = int(np.sum(volume.hu[vx[:, 0], vx[:, 1], vx[:, 2]] >= clip_top - 0.5))
        if n_sat:
            warnings.append(f"{n_sat} needle voxels saturated at {clip_top:.0f} HU (clipped)")
    length = float(np.linalg.norm(tip - root))
    rise = abs(float(direction @ volume.slice_normal)) * length
    # on gapped thick stacks the bias is bounded too where the slice-profile model did not give
    # the line and the needle shows in one slice, whatever the measured rise: a needle near a
    # slice plane is seen by that slice alone, whose centroid does not follow its depth, so it
    # may rise unseen
    gapped_unmodelled = (
        planes is not None and not fit.profile_modelled and _seen_in_one_slice(box, fit.weights)
    )
    bound = _phase_tilt_bound_deg(
        _plane_grid(volume) if gapped_unmodelled else plane_grid,
        rise,
        length,
        fit.phase_fitted,
        min_rise_spacings=0.0 if gapped_unmodelled else TILT_MAX_RISE,
    )
    if bound is not None and gapped_unmodelled:
        warnings.append(
            f"the direction across the slices may be off by up to {bound:.2f}°: on these gapped "
            f"slices ({volume.slice_spacing_mm:.2f} mm apart) a needle near a slice plane is seen "
            "by that slice alone, whose centroid does not follow the needle's depth, so a rise "
            f"of up to {length * math.tan(math.radians(bound)):.1f} mm over its length can go "
            "unseen "
            "(not included in direction_se_deg)"
        )
    elif bound is not None:
        warnings.append(
            f"the direction across the slices may be off by up to {bound:.2f}°: the needle rises "
            f"{rise:.1f} mm across {volume.slice_spacing_mm:.2f} mm slices, too little to tell "
            "the slices' sampling bias from its tilt (not included in direction_se_deg)"
        )
    if (
        planes is None
        and rise < TILT_MAX_RISE * volume.slice_spacing_mm
        and volume.slice_spacing_mm <= thickness * (1.0 + 1e-6)
        and (second := _second_slice_fraction(box, fit.weights)) < FLAT_PROFILE_MAX_SECOND_SLICE
    ):
        warnings.append(
            f"the needle's signal is all in slice {slice_index} (the next holds "
            f"{100.0 * second:.1f} % of it): its depth within that {thickness:.1f} mm slice is "
            f"not measured, so z_ct_mm may be off by up to {0.5 * thickness:.1f} mm (a "
            "flat-topped slice profile, as of an axial step-and-shoot scan, has no tails to "
            "place it by; reconstruct with overlapping slices)"
        )
    if (
        fit.bow_mm is not None
        and fit.bow_se_mm is not None
        and fit.bow_mm >= BOW_WARN_MM
        and fit.bow_mm > BOW_WARN_SIGMAS * fit.bow_se_mm
    ):
        warnings.append(
            f"the needle is bent: it bows {fit.bow_mm:.1f} mm from a straight line in the image "
            "plane; its axis is the straight line through it, with the ends up to about "
            f"{2.0 * fit.bow_mm / 3.0:.1f} mm off it across the needle, and eq. 24 checks that "
            "line's direction"
        )
    signals: tuple[SliceSignal, ...] = ()
    if planes is not None and rise < TILT_MAX_RISE * volume.slice_spacing_mm:
        signals = needle_slice_signals(volume, box, fit, clip_top)
    grid = None
    normal_z = float(volume.slice_normal[2])
    if volume.n_slices >= 2 and volume.uniform_spacing and abs(normal_z) > np.cos(np.radians(0.5)):
        z_planes = volume.slice_origins_mm[:, 2]
        grid = (float(z_planes.min()), float(abs(volume.slice_spacing_mm * normal_z)))
    return NeedleMeasurement(
        slice_index=slice_index,
        z_ct_slice_mm=z_slice,
        z_ct_mm=float(mid[2]),
        z_ct_se_mm=z_se,
        tip_mm=np.asarray(tip, dtype=np.float64),
        root_mm=np.asarray(root, dtype=np.float64),
        direction=np.asarray(direction, dtype=np.float64),
        direction_se_deg=float(np.degrees(fit.direction_se_rad)),
        length_mm=length,
        needle_slices=needle_slices,
        slice_signal_hu=peaks,
        slice_part_length_mm=parts,
        threshold_hu=float(level),
        needle_voxels_mm=cand.points_mm,
        tip_decided_by=decided,
        warnings=tuple(warnings),
        slice_grid_z_mm=grid,
        slice_signals=signals,
        direction_bias_bound_deg=bound,
        bow_mm=fit.bow_mm,
        bow_se_mm=fit.bow_se_mm,
    )
