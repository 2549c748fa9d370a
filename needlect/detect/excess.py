"""Step 1 of :mod:`needlect.detect`, the seeds: the thin-structure excess (a per-slice white
top-hat), the threshold levels taken from the data above a noise floor, and the bright voxels
(:class:`Bright`) at or above that floor, on which every threshold of the search works.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from needlect.detect.common import ExcessArray, Region
from needlect.volume import CTVolume

LEVEL_FRACTIONS = (0.5, 0.35, 0.25, 0.15)
THIN_MAX_MM = 6.0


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
