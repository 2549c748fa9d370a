"""The in-plane line of a clipped needle that lies close to a pixel row or column, from a model
of its cross profile (part of step 3 of :mod:`needlect.detect`).

Where a scanner clips at 3071 HU the needle's core saturates: the one or two pixel columns it
lies in read the same whatever its place between them.  The weighted centroid across the needle
is then pulled towards the boundary between the two columns that clip (by about 60 % of the
needle's offset from it, on the benchmark's 1 mm slices) and pushed away from a column's centre.
Along a needle that is turned a fraction of a degree off the pixel columns, its place on the
pixel grid drifts by less than a pixel over its length, that pull changes along it, and the
line through the centroids is turned (by up to 0.26° at 0.25-0.5° off the columns).  Further
off, the needle crosses whole pixels and the pull averages out; exactly along a column it is
the same all along and only shifts the line.

Symmetry alone cannot undo the pull: what is left of the needle's place is in the unclipped
values beside the saturated ones, and turning those into a position needs the shape of the
profile's flanks.  So here the needle's signal in every slice is modelled as the same profile
all along it, shifted by the line ``v = a + b t``: a box of half-width ``h`` blurred by a
Gaussian of ``s`` and averaged over the pixel, with an amplitude ``M_k`` per slice ``k`` (each
slice sees as much of the needle as its depth gives), clipped where the scanner clipped (a
saturated voxel only says the model reaches its value).  ``h`` and ``s`` are fitted with the
line, from the many places on the pixel grid a drifting needle is seen at; the line is the
result.  ``h`` is one for all slices: with a width per slice the fit found, on one scan in
eleven, a sharp wide box in the needle's own slice that fitted better and turned the line by
0.21°.  The model's shape is an assumption (a Gaussian kernel, a box-shaped chord); it is used
only on clipped needles within ``MAX_GRID_ANGLE_DEG`` of a pixel row or column that drift
across it, where the centroid is known to fail (README: *Needles nearly along the pixel
grid*).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from needlect.detect.common import FloatArray

#: the model is used on needles within this angle of a pixel row or column (further off, the
#: needle crosses whole pixels, the pull averages out, and the pixel is no box across it)
MAX_GRID_ANGLE_DEG = 3.0
#: and that drift across the pixel grid over their length, in pixels, at least (exactly along a
#: column the pull is the same all along: it shifts the line and does not turn it)
MIN_DRIFT_PIXELS = 0.05
#: a slice takes part when its strongest voxel has at least this fraction of the cap
MIN_SLICE_SIGNAL = 0.05
#: corrections beyond these are not believed (the centroid's line is kept): the pull moves the
#: line by less than half a pixel and turns it by a fraction of a degree
MAX_OFFSET_PIXELS = 0.5
MAX_TURN_DEG = 1.0
#: the fit's budget of model evaluations
MAX_NFEV = 100

_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)


@dataclass(frozen=True)
class ClippedLine:
    """The model's in-plane line, relative to the line it started from (``v = a + b t``)."""

    offset_mm: float
    slope: float
    blur_mm: float  # the fitted Gaussian sigma
    half_width_mm: float  # the fitted box's half-width
    n_slices: int


def grid_angle_deg(direction: FloatArray, row_axis: FloatArray, col_axis: FloatArray) -> float:
    """The angle (degrees) between ``direction``'s projection on the image plane and the nearest
    pixel row or column direction."""
    x = abs(float(direction @ col_axis))
    y = abs(float(direction @ row_axis))
    if x + y == 0.0:
        return 90.0
    return math.degrees(math.atan2(min(x, y), max(x, y)))


def across_pixel_mm(
    direction: FloatArray,
    row_axis: FloatArray,
    col_axis: FloatArray,
    pixel_spacing_mm: tuple[float, float],
) -> float:
    """The pixel's width across a needle near the pixel grid: the column spacing for a needle
    along the rows' direction (``row_axis``), the row spacing for one along ``col_axis``."""
    along_rows = abs(float(direction @ row_axis)) >= abs(float(direction @ col_axis))
    return float(pixel_spacing_mm[1] if along_rows else pixel_spacing_mm[0])


def near_grid(
    direction: FloatArray,
    length_mm: float,
    row_axis: FloatArray,
    col_axis: FloatArray,
    pixel_mm: float,
) -> bool:
    """Whether the model is used: the needle within ``MAX_GRID_ANGLE_DEG`` of a pixel row or
    column and drifting across it by at least ``MIN_DRIFT_PIXELS`` over ``length_mm``."""
    angle = grid_angle_deg(direction, row_axis, col_axis)
    drift = length_mm * math.tan(math.radians(angle)) / pixel_mm
    return angle <= MAX_GRID_ANGLE_DEG and drift >= MIN_DRIFT_PIXELS


def _profile(
    x: FloatArray, h: FloatArray, s: float, pixel: float
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """A box of unit area and half-width ``h`` blurred by N(0, s²) and averaged over a pixel
    of width ``pixel`` centred at ``x``; with its derivatives by ``x``, ``h`` and ``s``.

    With ``F(q) = s Ψ(q/s)``, ``Ψ(y) = y Φ(y) + φ(y)`` (so ``F' = Φ(q/s)`` and
    ``∂F/∂s = φ(q/s)``), the value is
    ``(F(x+p/2+h) - F(x-p/2+h) - F(x+p/2-h) + F(x-p/2-h)) / (2 h p)``.
    """
    from scipy.special import ndtr  # scipy only where the model is used (start-up time)

    half = 0.5 * pixel
    q = np.stack([x + half + h, x - half + h, x + half - h, x - half - h]) / s
    cdf = ndtr(q)
    pdf = np.exp(-0.5 * q * q) * _INV_SQRT_2PI
    psi = q * cdf + pdf
    sign = np.array([1.0, -1.0, -1.0, 1.0])[:, None]
    norm = 1.0 / (2.0 * h * pixel)
    box = s * np.sum(sign * psi, axis=0)
    value = box * norm
    d_x = np.sum(sign * cdf, axis=0) * norm
    d_h = (cdf[0] - cdf[1] + cdf[2] - cdf[3]) * norm - value / h
    d_s = np.sum(sign * pdf, axis=0) * norm
    return value, d_x, d_h, d_s


def clipped_line(
    t: FloatArray,
    v: FloatArray,
    slice_index: NDArray[np.integer],
    weights: FloatArray,
    censored: NDArray[np.bool_],
    pixel_mm: float,
) -> ClippedLine | None:
    """The in-plane line ``v = a + b t`` of a clipped needle's voxels (``t`` along the current
    axis, ``v`` across it in the image plane, both mm; ``weights`` their signal above the
    background, ``censored`` those at the clipping level, whose true signal is at least their
    weight); None when the fit fails, does not converge within ``MAX_NFEV`` evaluations, or
    its correction is beyond belief.

    Least squares (scipy's trust-region reflective, analytic Jacobian) of the model in the
    module's docstring; a censored voxel costs only where the model falls below it.
    """
    if t.size < 20 or not censored.any():
        return None
    from scipy.optimize import least_squares  # only where the model is used (start-up time)

    cap = float(np.max(weights))
    if cap <= 0:
        return None
    peak = np.zeros(int(slice_index.max()) + 1)
    np.maximum.at(peak, slice_index, weights)
    strong = peak >= MIN_SLICE_SIGNAL * cap
    use = strong[slice_index]
    kept = np.flatnonzero(strong)
    n = kept.size
    if n == 0:
        return None
    t, v, w, cens = t[use], v[use], weights[use] / cap, censored[use]
    k = np.searchsorted(kept, slice_index[use])
    t_c = t - float(np.mean(t))  # the slope's lever arm about the middle (a at t = 0 below)
    t_mean = float(np.mean(t))

    def model(
        p: FloatArray,
    ) -> tuple[FloatArray, tuple[FloatArray, FloatArray, FloatArray, FloatArray]]:
        a, b, s, h = p[0], p[1], p[2], p[3]
        value, d_x, d_h, d_s = _profile(v - a - b * t_c, np.full(v.size, h), s, pixel_mm)
        return p[4:][k] * value, (value, d_x, d_h, d_s)

    def residuals(p: FloatArray) -> FloatArray:
        m, _ = model(p)
        r = w - m
        return np.where(cens & (r < 0.0), 0.0, r)

    rows = np.arange(w.size)

    def jacobian(p: FloatArray) -> FloatArray:
        m, (value, d_x, d_h, d_s) = model(p)
        mass = p[4:][k]
        jac = np.zeros((w.size, 4 + n))
        jac[:, 0] = mass * d_x
        jac[:, 1] = mass * d_x * t_c
        jac[:, 2] = -mass * d_s
        jac[:, 3] = -mass * d_h
        jac[rows, 4 + k] = -value
        jac[cens & (w - m < 0.0)] = 0.0
        return jac

    # the start: each slice's signal summed across the needle, per mm along it
    length = max(float(np.ptp(t)), pixel_mm)
    mass0 = np.bincount(k, weights=w, minlength=n) * pixel_mm * pixel_mm / length
    mass0 = np.maximum(mass0 * 1.5, 1e-3)
    p0 = np.concatenate([[0.0, 0.0, 0.35 * pixel_mm, 0.3 * pixel_mm], mass0])
    lower = np.concatenate([[-pixel_mm, -0.05, 0.05 * pixel_mm, 0.02], np.zeros(n)])
    upper = np.concatenate([[pixel_mm, 0.05, 2.0 * pixel_mm, 4.0], np.full(n, 1e4)])
    try:
        fit = least_squares(
            residuals, p0, jac=jacobian, bounds=(lower, upper), x_scale="jac", max_nfev=MAX_NFEV
        )
    except (ValueError, np.linalg.LinAlgError):
        return None
    if fit.status <= 0:  # no convergence within the budget (0), or a failure (< 0)
        return None
    a_mid, b = float(fit.x[0]), float(fit.x[1])
    offset = a_mid - b * t_mean  # the line at t = 0
    if abs(a_mid) > MAX_OFFSET_PIXELS * pixel_mm or abs(b) > math.tan(math.radians(MAX_TURN_DEG)):
        return None
    return ClippedLine(offset, b, float(fit.x[2]), float(fit.x[3]), n)
