"""How far the scanner's clip moves a needle's end outwards, and the end without that shift.

A 12-bit image stops at 3071 HU.  On thin slices a metal needle exceeds that over its core,
along its whole length and past each end for as far as its unclipped signal there would still
exceed the clip; the needle's longitudinal profile (:func:`needlect.detect.ends.fit_ends`)
then falls to half of its plateau beyond the end, by 0.2-1 mm for an 18-16 G needle on
1-1.25 mm slices.  The unclipped signal is not in the image, but its shape is: the needle's
cross-section is a disk of its diameter blurred by the scanner (in the image plane by the
kernel and the pixel, across the slices by the slice profile), and the voxels around the
clipped core carry its flanks.

Near each end that a clipped voxel reaches, that cross-section is fitted to the needle's voxels
``CLIP_BODY_MM`` inside the end, the clipped ones as censored: the model may exceed their
value, not fall short of it.  The model needle, ended at the measured end and blurred there
along its axis as across it, is sampled at the voxels near the end; its longitudinal profile is
found by the same estimator once as it is and once clipped at each voxel's cap, and the
difference of the two ends is the clip's shift, which is taken off the measured end.  The
model's value on its axis gives the same for where the needle's signal on its axis ends.  The fit
is trusted only where it explains the unclipped voxels to within ``CLIP_MAX_MISFIT`` of their
signal and the shift lies within ``0 .. CLIP_MAX_SHIFT_MM`` (a clip only lengthens a needle).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from statistics import NormalDist

import numpy as np
from numpy.typing import NDArray

from needlect.detect.common import FWHM_PER_SIGMA, FloatArray, median, perp_basis

#: an end is corrected where a clipped voxel lies within this far of it along the axis (mm)
CLIP_END_REACH_MM = 2.0
#: the cross-section is fitted to the voxels this far inside the end (mm along the axis)
CLIP_BODY_MM = (2.5, 12.0)
#: the model end is sampled at the voxels this far inside to this far beyond the end (mm)
CLIP_NEAR_MM = (8.0, 5.0)
#: the fit explains the unclipped body voxels to within this share of their signal (root sums of
#: squares)
CLIP_MAX_MISFIT = 0.35
#: an end with fewer voxels within CLIP_EDGE_MM beyond it than CLIP_EDGE_SHARE of those within
#: as far inside is at the image's edge, and keeps its place
CLIP_EDGE_MM = 3.0
CLIP_EDGE_SHARE = 0.5
#: the largest shift taken off an end (mm)
CLIP_MAX_SHIFT_MM = 2.0
#: the depth of a clipped needle without strong flanks (:func:`clipped_depth_mm`): the
#: cross-section is fitted to at most this many of its voxels (every n-th), and its depth taken
#: where it lies within this share of a slice spacing of the centroids' line
CLIP_DEPTH_MAX_VOXELS = 1500
CLIP_DEPTH_MAX_SHIFT = 0.5
#: the fit of the blur in the image plane starts from a common kernel's (mm) and the pixel's
KERNEL_SIGMA_START_MM = 0.35
#: points across the needle's disk of the blurred-disk model, per side of its square grid
_DISK_GRID = 9


@dataclass(frozen=True)
class ClipShifts:
    """How far the clip moves each end outwards (mm; the low end first): the longitudinal
    profile's, and the needle's signal on its axis."""

    profile_mm: tuple[float, float] = (0.0, 0.0)
    on_axis_mm: tuple[float, float] = (0.0, 0.0)
    #: per end: clipped voxels reach it, but the model did not give its shift (it does not
    #: explain the voxels, or the shift lies outside its range), so the end keeps it
    unmodelled: tuple[bool, bool] = (False, False)


#: an end estimator: ``(nodes, profile, plateau, end_guess, side) -> end``
EndEstimator = Callable[[FloatArray, FloatArray, float, float, int], float]


_ERFC = np.frompyfunc(math.erfc, 1, 1)


def _normal_cdf(x: FloatArray) -> FloatArray:
    """The standard normal distribution function at ``x``."""
    return np.asarray(0.5 * _ERFC(-np.asarray(x, dtype=np.float64) / math.sqrt(2.0)), np.float64)


@functools.lru_cache(maxsize=8)
def _disk_points(radius_mm: float) -> FloatArray:
    """Points spread evenly over a disk of ``radius_mm`` (a square grid cut to the disk, drawn
    together so that the points' cells cover the disk's area), as ``(n, 2)`` offsets (read-only:
    one array per radius, for every evaluation of the fit)."""
    g = (np.arange(_DISK_GRID) + 0.5) / _DISK_GRID * 2.0 - 1.0
    uu, ww = np.meshgrid(g, g, indexing="ij")
    keep = uu**2 + ww**2 <= 1.0
    cells = float(keep.sum()) * (2.0 / _DISK_GRID) ** 2
    pts = np.stack([uu[keep], ww[keep]], axis=1) * radius_mm * math.sqrt(math.pi / cells)
    pts.flags.writeable = False
    return pts


def blurred_disk(
    u_mm: FloatArray, w_mm: FloatArray, radius_mm: float, sigma_u_mm: float, sigma_w_mm: float
) -> FloatArray:
    """A disk of ``radius_mm`` (its area 1) blurred by a Gaussian of ``sigma_u_mm`` along ``u``
    and ``sigma_w_mm`` along ``w``, at the offsets ``(u_mm, w_mm)``: the needle's
    cross-section in a voxel per unit of its signal.  The disk is a grid of points, so a blur
    finer than their spacing is taken as that spacing."""
    return _blurred_disk_terms(u_mm, w_mm, radius_mm, sigma_u_mm, sigma_w_mm)[0]


def _blurred_disk_terms(
    u_mm: FloatArray, w_mm: FloatArray, radius_mm: float, sigma_u_mm: float, sigma_w_mm: float
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """:func:`blurred_disk` and its derivatives with respect to a shift of the disk along ``u``
    and along ``w`` and to the log of ``sigma_u_mm`` (0 where that is below the points'
    spacing)."""
    radius = max(radius_mm, 1e-3)
    pts = _disk_points(radius)
    finest = 2.0 * radius / _DISK_GRID
    su, sw = max(sigma_u_mm, finest), max(sigma_w_mm, finest)
    du = (u_mm[:, None] - pts[None, :, 0]) / su
    dw = (w_mm[:, None] - pts[None, :, 1]) / sw
    g = np.exp(-0.5 * (du**2 + dw**2)) / (2.0 * math.pi * su * sw)
    value = g.mean(axis=1)
    by_u = (g * du).mean(axis=1) / su
    by_w = (g * dw).mean(axis=1) / sw
    by_log_su = (g * (du**2 - 1.0)).mean(axis=1) if sigma_u_mm > finest else np.zeros_like(value)
    return value, by_u, by_w, by_log_su


def _section_sigmas(pixel_mm: float, thickness_mm: float) -> tuple[float, float]:
    """The blurs :func:`_fit_section` starts from (mm): in the image plane a common kernel's
    and the pixel's, across the slices the slice profile's (a Gaussian of the thickness)."""
    return (
        math.hypot(KERNEL_SIGMA_START_MM, pixel_mm / math.sqrt(12.0)),
        thickness_mm / FWHM_PER_SIGMA,
    )


def _fit_section(
    u: FloatArray,
    w: FloatArray,
    value_hu: FloatArray,
    censored: NDArray[np.bool_],
    radius_mm: float,
    sigmas: tuple[float, float],
    pixel_mm: float,
) -> tuple[FloatArray, float] | None:
    """The blurred disk ``(log signal, u0, w0, log sigma_u)`` that fits the voxels' ``value_hu``
    at offsets ``(u, w)`` (mm), ``censored`` ones as lower bounds, with the blur across the
    slices the slice profile's (``sigmas``: the start of the blur in the image plane and the
    slice profile's) and the blur in the image plane at least a pixel's own (a pixel holds the
    mean over its square, ``pixel / sqrt(12)``) and at most three pixels, and its misfit (see
    ``CLIP_MAX_MISFIT``); None where it does not converge."""
    sigma_w = sigmas[1]
    finest = pixel_mm / math.sqrt(12.0)

    def residual(p: FloatArray) -> tuple[FloatArray, FloatArray]:
        """The residuals at ``p`` and their Jacobian."""
        signal = math.exp(p[0])
        value, by_u, by_w, by_log_su = _blurred_disk_terms(
            u - p[1], w - p[2], radius_mm, math.exp(p[3]), sigma_w
        )
        r = signal * value - value_hu
        jac = signal * np.stack([value, by_u, by_w, by_log_su], axis=1)
        # a clipped voxel's model may exceed its value: no residual, no gradient there
        free = ~(censored & (r > 0.0))
        return np.where(free, r, 0.0), jac * free[:, None]

    area = math.pi * radius_mm**2
    peak = float(np.max(value_hu))
    start = min(max(sigmas[0], 1.01 * finest), 2.9 * pixel_mm)
    p0 = np.array([math.log(max(peak, 1.0) * area * 2.0), 0.0, 0.0, math.log(start)])
    lower = [-np.inf, -np.inf, -np.inf, math.log(finest)]
    upper = [np.inf, np.inf, np.inf, math.log(3.0 * pixel_mm)]
    fitted = _levenberg_marquardt(residual, p0, np.array(lower), np.array(upper))
    if fitted is None:
        return None
    p, fun = fitted
    free = ~censored
    if free.sum() < 10:
        return None
    signal = float(np.sqrt(np.sum(value_hu[free] ** 2)))
    misfit = float(np.sqrt(np.sum(fun[free] ** 2))) / max(signal, 1e-9)
    return p, misfit


def _levenberg_marquardt(
    residual: Callable[[FloatArray], tuple[FloatArray, FloatArray]],
    p0: FloatArray,
    lower: FloatArray,
    upper: FloatArray,
    iterations: int = 60,
) -> tuple[FloatArray, FloatArray] | None:
    """The parameters within ``lower .. upper`` that minimise ``|r(p)|^2`` from ``p0``, and the
    residuals there, where ``residual(p)`` gives ``r(p)`` and its Jacobian: Levenberg-Marquardt
    with Marquardt's scaling, each step clamped to the bounds (a few parameters and a thousand
    residuals; the detector does without SciPy, whose import would cost a plain ``calibrate`` a
    fifth of its run).  None where the residuals are not finite."""
    p = np.clip(np.asarray(p0, dtype=np.float64), lower, upper)
    r, jac = residual(p)
    if not np.all(np.isfinite(r)):
        return None
    cost = float(r @ r)
    damping = 1e-3
    for _ in range(iterations):
        normal = jac.T @ jac
        gradient = jac.T @ r
        scale = np.diag(normal) + 1e-12
        for _ in range(12):
            try:
                step = np.linalg.solve(normal + damping * np.diag(scale), -gradient)
            except np.linalg.LinAlgError:
                return None
            trial = np.clip(p + step, lower, upper)
            r_trial, jac_trial = residual(trial)
            c_trial = float(r_trial @ r_trial) if np.all(np.isfinite(r_trial)) else math.inf
            if c_trial < cost:
                break
            damping *= 10.0
        else:
            return p, r  # no step lowers the cost: a minimum
        gain = cost - c_trial
        p, r, jac, cost = trial, r_trial, jac_trial, c_trial
        damping = max(damping * 0.3, 1e-9)
        if gain <= 1e-10 * max(cost, 1e-30):
            break
    return p, r


def clipped_depth_mm(
    u_mm: FloatArray,
    w_mm: FloatArray,
    weights: FloatArray,
    censored: NDArray[np.bool_],
    sizes: tuple[float, float, float],
    spacing_mm: float,
    max_misfit: float = CLIP_MAX_MISFIT,
) -> float | None:
    """How far the centre of a clipped needle that lies along the slices is from its axis across
    the slices (mm, along ``w``), from its cross-section: the blurred disk fitted to the voxels
    at offsets ``(u_mm, w_mm)`` from the axis (in the image plane and across the slices) with
    their ``weights``, the ``censored`` ones (at the clip, or at the weights' cap) as lower
    bounds (:func:`_fit_section`).  ``sizes``: the pixel, the slice thickness and the needle's
    diameter (mm).  None where the fit does not converge, does not explain the unclipped voxels
    (to within ``max_misfit`` of their signal) or moves the axis by more than
    ``CLIP_DEPTH_MAX_SHIFT`` spacings.

    Where the unclipped columns hold under a tenth of the needle's signal (pixels as wide as
    the needle: it fills one or two columns, and both clip where it lies between them), the
    centroid of the clipped columns across the slices leans towards the slice beside the clipped
    one by up to 0.13 mm on 1 mm slices, by an amount that depends on where the needle lies on
    the pixel grid as well as between the slices; the clipped voxels' flanks across the slices
    and the neighbouring columns carry its depth, which the model reads through the slice
    profile (a Gaussian of the nominal thickness)."""
    if len(weights) < 30 or not censored.any() or censored.all():
        return None
    pix, thickness, diameter = sizes
    stride = max(1, math.ceil(len(weights) / CLIP_DEPTH_MAX_VOXELS))
    fitted = _fit_section(
        u_mm[::stride],
        w_mm[::stride],
        weights[::stride],
        censored[::stride],
        0.5 * diameter,
        _section_sigmas(pix, thickness),
        pix,
    )
    if fitted is None or fitted[1] > max_misfit:
        return None
    depth = float(fitted[0][2])
    return depth if abs(depth) <= CLIP_DEPTH_MAX_SHIFT * spacing_mm else None


@dataclass(frozen=True)
class _Voxels:
    """The needle's tube voxels as :func:`clip_shifts_mm` takes them: their offsets across the
    axis (mm: ``u`` in the image plane, ``w`` towards the slice normal), where along the axis
    each sees the needle, their signal, the most signal each can show, and which are clipped."""

    u: FloatArray
    w: FloatArray
    t_seen: FloatArray
    weights: FloatArray
    caps: FloatArray
    clipped: NDArray[np.bool_]


def clip_shifts_mm(
    rel_mm: FloatArray,
    t_seen: FloatArray,
    weights: FloatArray,
    caps: FloatArray,
    frame: tuple[FloatArray, FloatArray],
    sizes: tuple[float, float, float],
    ends: tuple[float, float],
    estimate_end: EndEstimator,
    profile_of: Callable[[FloatArray, FloatArray], tuple[FloatArray, FloatArray]],
) -> ClipShifts:
    """How far the clip has moved each of the ``ends`` (along the axis, the low end first)
    outwards, in mm (0 where no clipped voxel reaches the end or the model is not trusted; see
    the module docstring): the ends of the longitudinal profile, and where the needle's signal
    on its axis falls to half (:func:`needlect.detect.extent.signal_end_mm`), which the model's
    value on its axis gives: capped at ``c`` from ``c0``, it falls to half of the cap
    ``sigma Phi^-1(1 - c / (2 c0))`` beyond the end (``sigma``: the blur along the axis).

    ``rel_mm``, ``t_seen``, ``weights``: the needle's tube voxels' offsets from the axis point,
    where along the axis each sees the needle, and their signal; ``caps``: the most signal each
    voxel can show (the clip less its background; a voxel at its cap is clipped); ``frame``: the
    axis and the slice normal; ``sizes``: the pixel, the slice thickness and the needle's
    diameter (mm); ``estimate_end``: the end estimator of the profile; ``profile_of``: the
    longitudinal profile of weights at places along the axis."""
    axis, normal = frame
    e1, e2 = perp_basis(axis, normal)
    voxels = _Voxels(rel_mm @ e2, rel_mm @ e1, t_seen, weights, caps, weights >= caps - 1e-6)
    rise = abs(float(axis @ normal))
    shifts = [
        _end_shifts(voxels, ends[i], side, rise, sizes, estimate_end, profile_of)
        for i, side in enumerate((-1, 1))
    ]
    return ClipShifts(
        (shifts[0][0], shifts[1][0]), (shifts[0][1], shifts[1][1]), (shifts[0][2], shifts[1][2])
    )


def _end_shifts(
    v: _Voxels,
    end: float,
    side: int,
    rise: float,
    sizes: tuple[float, float, float],
    estimate_end: EndEstimator,
    profile_of: Callable[[FloatArray, FloatArray], tuple[FloatArray, FloatArray]],
) -> tuple[float, float, bool]:
    """:func:`clip_shifts_mm` at one end (``side`` -1: the low one, +1: the high one; ``rise``:
    the axis's part along the slice normal): the profile's shift, the signal's on the axis, and
    whether clipped voxels reach the end without the model giving its shift."""
    pix, thickness, diameter = sizes
    inward = side * (end - v.t_seen)  # mm inside this end
    if not np.any(v.clipped & (np.abs(inward) <= CLIP_END_REACH_MM)):
        return 0.0, 0.0, False
    # an end at the edge of the field of view or the stack has no voxels beyond it: it is where
    # the image stops, not where the needle does
    beyond = int(np.count_nonzero((inward < 0.0) & (inward >= -CLIP_EDGE_MM)))
    within = int(np.count_nonzero((inward >= 0.0) & (inward <= CLIP_EDGE_MM)))
    if beyond < CLIP_EDGE_SHARE * within:
        return 0.0, 0.0, False
    body = (inward >= CLIP_BODY_MM[0]) & (inward <= CLIP_BODY_MM[1])
    if body.sum() < 30 or not np.any(v.clipped & body):
        return 0.0, 0.0, False
    if np.all(v.clipped[body]):
        return 0.0, 0.0, True
    radius = 0.5 * diameter
    sigma_start, sigma_slice = _section_sigmas(pix, thickness)
    fitted = _fit_section(
        v.u[body],
        v.w[body],
        v.weights[body],
        v.clipped[body],
        radius,
        (sigma_start, sigma_slice),
        pix,
    )
    if fitted is None or fitted[1] > CLIP_MAX_MISFIT:
        return 0.0, 0.0, True
    log_signal, u0, w0, log_sigma_u = fitted[0]
    sigma_u = math.exp(log_sigma_u)
    # the blur along the axis: the image plane's, turned towards the slice profile's as the
    # needle rises across the slices
    sigma_along = math.hypot(sigma_u * math.sqrt(max(0.0, 1.0 - rise**2)), sigma_slice * rise)
    near = (inward >= -CLIP_NEAR_MM[1]) & (inward <= CLIP_NEAR_MM[0])
    # the signal on the axis: the model's value there against the cap of the clipped voxels
    on_axis = math.exp(log_signal) * float(
        blurred_disk(np.zeros(1), np.zeros(1), radius, sigma_u, sigma_slice)[0]
    )
    cap = median(v.caps[near & v.clipped]) if np.any(near & v.clipped) else math.inf
    on_axis_shift = 0.0
    if on_axis > cap:
        falls = sigma_along * NormalDist().inv_cdf(1.0 - cap / (2.0 * on_axis))
        on_axis_shift = float(min(max(falls, 0.0), CLIP_MAX_SHIFT_MM))
    # the profile: the model needle's end found as it is and clipped at the voxels' caps
    section = np.exp(log_signal) * blurred_disk(
        v.u[near] - u0, v.w[near] - w0, radius, sigma_u, sigma_slice
    )
    model = section * _normal_cdf(inward[near] / max(sigma_along, 1e-3))
    found = []
    for values in (model, np.minimum(model, v.caps[near])):
        nodes, profile = profile_of(v.t_seen[near], values)
        depth = side * (end - nodes)
        inside = (depth >= 3.0) & (depth <= CLIP_NEAR_MM[0] - 1.0)
        if not inside.any():
            return 0.0, on_axis_shift, True
        found.append(estimate_end(nodes, profile, median(profile[inside]), end, side))
    shift = side * (found[1] - found[0])
    if not 0.0 <= shift <= CLIP_MAX_SHIFT_MM:
        return 0.0, on_axis_shift, True
    return float(shift), on_axis_shift, False
