"""Shared by the detector's steps: array types, the needle's assumed size, and exact shortcuts
for the small arrays the axis fit works on (numpy's per-call overhead dominates there: a numpy
median of a hundred numbers costs 20-40 us, ``np.cross`` of two 3-vectors 170 us), plus the
weighted and robust line fits.  Each shortcut gives numpy's numbers
(``tests/detect/test_detect.py``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]
#: thin-structure excess (HU): int16, or float32 for volumes beyond the int16 range
ExcessArray = NDArray[Any]


#: the needle's width assumed where the data cannot tell it (about an 18 G needle's 1.27 mm)
NEEDLE_WIDTH_MM = 1.0
#: a Gaussian's full width at half maximum over its standard deviation (a slice profile of FWHM
#: the slice thickness has the standard deviation thickness / FWHM_PER_SIGMA)
FWHM_PER_SIGMA = 2.0 * math.sqrt(2.0 * math.log(2.0))
#: the in-plane half-width (mm, plus a pixel) of the tube around the axis that holds the needle's
#: signal: where its pieces are completed and where its axis is fitted
IN_PLANE_HALF_WIDTH_MM = 2.5
#: slices whose planes lie at most this fraction of a slice thickness further apart than they are
#: thick are contiguous (:func:`contiguous`): a scanner that writes 4 mm slices every 4.0019 mm
#: leaves no gap between them
CONTIGUOUS_FRACTION = 0.01


def contiguous(apart_mm: float, thickness_mm: float) -> bool:
    """Whether slices ``thickness_mm`` thick whose planes lie ``apart_mm`` apart leave no gap
    between them (``CONTIGUOUS_FRACTION``): they touch or overlap."""
    return apart_mm <= thickness_mm * (1.0 + CONTIGUOUS_FRACTION)


def true_runs(mask: NDArray[np.bool_]) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """The runs of True in the 1-D ``mask``: their first indices and the indices just past
    their last, in order."""
    edges = np.diff(np.concatenate([[0], np.asarray(mask).astype(np.int8), [0]]))
    return np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)


def median(values: NDArray[Any]) -> float:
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


def column_min(a: NDArray[Any]) -> NDArray[Any]:
    """``a.min(axis=0)`` of an ``(N, k)`` array, column by column: the same numbers, but numpy
    reduces over the long axis of a narrow array ten times slower (1.8 ms against 0.13 ms for
    64 000 voxel indices)."""
    return np.array([a[:, j].min() for j in range(a.shape[1])], dtype=a.dtype)


def column_max(a: NDArray[Any]) -> NDArray[Any]:
    """``a.max(axis=0)`` of an ``(N, k)`` array, column by column (see :func:`column_min`)."""
    return np.array([a[:, j].max() for j in range(a.shape[1])], dtype=a.dtype)


Region = tuple[slice, slice, slice]  # a block of a volume: (slices, rows, cols)


def region_between(lo: NDArray[np.int64], hi: NDArray[np.int64]) -> Region:
    """The block of a volume from voxel ``lo`` to voxel ``hi`` (both included; ``(slice, row,
    col)`` indices), as the slices that index ``volume.hu``."""
    return (slice(lo[0], hi[0] + 1), slice(lo[1], hi[1] + 1), slice(lo[2], hi[2] + 1))


def cross3(a: ArrayLike, b: ArrayLike) -> FloatArray:
    """``np.cross`` of two 3-vectors, the same numbers (the same products and differences) without
    its general machinery, which takes 170 us a call."""
    a0, a1, a2 = (float(x) for x in np.asarray(a, dtype=np.float64))
    b0, b1, b2 = (float(x) for x in np.asarray(b, dtype=np.float64))
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def perp_basis(axis: FloatArray, normal: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Two unit vectors across the unit ``axis`` (both in LPS, like ``normal``, the slice
    normal): ``e1``, the normal's part perpendicular to the axis (a fixed LPS axis's where the
    needle runs along the normal), and ``e2 = axis x e1``, which lies in the image plane."""
    e1 = normal - (normal @ axis) * axis
    if float(np.linalg.norm(e1)) < 1e-6:  # axis along the normal
        e1 = cross3(axis, [1.0, 0.0, 0.0])
        if float(np.linalg.norm(e1)) < 1e-6:
            e1 = cross3(axis, [0.0, 1.0, 0.0])
    e1 = e1 / np.linalg.norm(e1)
    e2 = cross3(axis, e1)
    return e1, e2


def median_of_few(values: list[float]) -> float:
    """The median of one to three numbers, as ``np.median`` gives it (two: their mean), without
    numpy's overhead."""
    ordered = sorted(values)
    n = len(ordered)
    return ordered[n // 2] if n % 2 else (ordered[n // 2 - 1] + ordered[n // 2]) / 2.0


def weighted_lstsq(design: FloatArray, y: FloatArray, w: FloatArray) -> FloatArray:
    """The coefficients ``c`` minimising ``Σ w (y - design @ c)²``: ``design`` is ``(N, k)``,
    ``y`` and the non-negative weights ``w`` are ``(N,)``; returns the ``(k,)`` coefficients in
    the units of ``y`` per unit of each design column."""
    sqw = np.sqrt(w)
    coef, *_ = np.linalg.lstsq(design * sqw[:, None], y * sqw, rcond=None)
    return np.asarray(coef, dtype=np.float64)


def biweight_factors(r: FloatArray, c: float) -> FloatArray:
    """Tukey's biweight of residuals ``r`` already divided by their robust scale, at ``c``
    of them: 1 at 0, falling to 0 at ``|r| = c`` and beyond."""
    a = r / c
    return np.asarray(np.where(np.abs(a) < 1.0, (1.0 - a * a) ** 2, 0.0), dtype=np.float64)


def huber_lstsq(
    design: FloatArray, y: FloatArray, w: FloatArray, k: float = 2.0
) -> tuple[FloatArray, FloatArray]:
    """:func:`weighted_lstsq` with Huber weights (a few reweightings, constant ``k`` robust
    standard deviations): the coefficients, and the Huber factors (``(N,)``, 1 for full weight)
    that the last fit multiplied ``w`` by."""
    coef = weighted_lstsq(design, y, w)
    hub = np.ones_like(w)
    for _ in range(4):
        r = (y - design @ coef) * np.sqrt(w / w.mean())
        scale = 1.4826 * median(np.abs(r - median(r)))
        if scale <= 0:
            break
        a = np.abs(r) / (k * scale)
        hub = np.where(a <= 1.0, 1.0, 1.0 / np.maximum(a, 1e-12))
        coef = weighted_lstsq(design, y, w * hub)
    return coef, hub


def robust_line(design: FloatArray, y: FloatArray, w: FloatArray, k: float = 2.0) -> FloatArray:
    """The coefficients of :func:`huber_lstsq`: sections whose centroid a local background error
    pulls off the line (where the needle crosses the skin, say) count less, while normal scatter
    keeps full weight.  Takes and returns what :func:`weighted_lstsq` does."""
    return huber_lstsq(design, y, w, k)[0]
