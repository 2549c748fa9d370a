"""Step 4 and the end's surroundings of step 5 of :mod:`needlect.detect`: the needle's ends from
its longitudinal profile (where each voxel sees the needle, the steepest fall from the needle
to what lies beyond, only on the needle's own path), the background under an end that a
straight tissue edge crosses obliquely, and the HU around an end (which end is deeper inside
the body).
"""

from __future__ import annotations

import itertools
import math

import numpy as np
from numpy.typing import NDArray

from needlect.detect.box import MeasuringBox
from needlect.detect.clipped_ends import ClipShifts, clip_shifts_mm
from needlect.detect.common import (
    FWHM_PER_SIGMA,
    NEEDLE_WIDTH_MM,
    FloatArray,
    cross3,
    median,
    median_of_few,
    perp_basis,
    region_between,
)
from needlect.detect.tube import other_metal, planar_background, section_of
from needlect.volume import CTVolume

#: the longest dip (mm) in the needle's longitudinal profile bridged as still the needle
#: (:func:`half_max_ends`), and how far inwards of the half-maximum the steepest fall is looked
#: for (:func:`_steepest_edge`)
MAX_DIP_MM = 6.0
#: an end is a fall from at least END_LEVEL_INSIDE of the plateau (the mean of 3 sections; a
#: clipped needle in air has ~0.8 of its signal in tissue) to below END_LEVEL (3 sections' mean)
END_LEVEL_INSIDE = 0.6
END_LEVEL = 0.8
#: a node of the longitudinal profile centred further than this many pixels off the needle's
#: path in the image plane is not the needle's (:func:`off_axis_nodes`)
ON_AXIS_MAX = 1.0
#: The background under a needle's end where a straight tissue edge crosses it obliquely (a tip
#: on the skin): the edge is fitted in the end's surroundings, within EDGE_WINDOW_MM of the end
#: (along and across the needle, in its slices), where their HU span at least EDGE_MIN_CONTRAST
#: and a blurred straight step explains them to within EDGE_MAX_MISFIT of its contrast
#: (see :func:`edge_corrected_end_weights`).
EDGE_WINDOW_MM = 6.0
EDGE_MIN_CONTRAST = 400.0
EDGE_MAX_MISFIT = 0.08
#: On a clipped scan an edge whose bright side reads above EDGE_MAX_BRIGHT_HU (bone: a skull's
#: table, a vertebra's cortex) is not continued under the needle: there the clip has already
#: taken from the end's core what the bone's level would take again (see
#: :func:`edge_corrected_end_weights`).
EDGE_MAX_BRIGHT_HU = 300.0
#: An end is not found for sure where thin structures beside it (bone's cortex, a skull's
#: table, crossing the needle near its end) leave a background the tube's planar one does not
#: follow: per section within CLUTTER_REACH_MM of the end, the shell's residuals about its plane,
#: averaged over CLUTTER_SECTORS sectors around the axis (so that noise averages out and a
#: structure does not), and scaled to the tube's voxels, reach CLUTTER_WARN of the needle's own
#: signal per section (median over those sections; see :func:`end_clutter_share`).  On the
#: random interface phantoms (seeds 2024, 7 and 11, 520 ends in view) 16 of the 66 ends from a
#: quarter on are over 0.5 mm off, and 5 of the 11 from a fifth to a quarter.
CLUTTER_REACH_MM = 4.0
CLUTTER_SECTORS = 8
CLUTTER_WARN = 0.2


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
    misfit = 1.4826 * median(np.abs(r - median(r)))
    if (
        not np.all(np.isfinite(coef))
        or contrast < EDGE_MIN_CONTRAST
        or misfit > EDGE_MAX_MISFIT * contrast
        or not 0.05 * pix <= coef[4] <= 3.0 * pix
    ):
        return None
    return coef


def edge_corrected_end_weights(
    box: MeasuringBox,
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

    On a clipped scan (``weight_cap`` given) an edge whose bright side is bone (above
    ``EDGE_MAX_BRIGHT_HU``) is left alone.  The needle's core there reads the clip, which stands
    only the clip less the bone's level above it (2300 HU over a skull's table against 3000 over
    soft tissue): the end's sections already carry less than the plateau, and taking the bone's
    level as their background as well leaves them at half of it millimetres inside the end (the
    Philips head phantom's tips in the skull, `benchmarks/realbg.py`: one 0.57 mm short, 0.15 mm
    with the tube's planar background).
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
            if weight_cap is not None and max(a, a + b) > EDGE_MAX_BRIGHT_HU:
                continue  # bone under a clipped core: see the docstring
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


def seen_along(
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
    :func:`effective_fwhm`).  For a needle in the slice plane or along the normal, and for
    isotropic voxels, ``m`` is the axis itself.
    """
    in_plane = cross3(axis, normal)
    if float(np.linalg.norm(in_plane)) < 1e-6:  # along the normal: the slice profile places it
        return np.asarray(axis, dtype=np.float64)
    in_plane = in_plane / np.linalg.norm(in_plane)
    positive = np.maximum(w, 0.0)
    total = float(positive.sum())
    needle_var = NEEDLE_WIDTH_MM**2 / 16.0  # a disk of diameter D: D^2 / 16 along each line
    spread = float(positive @ (rel_mm @ in_plane) ** 2) / total if total > 0 else 0.0
    pixel_var = max(spread - needle_var, pixel_mm**2 / 12.0)
    slice_var = (thickness_mm / FWHM_PER_SIGMA) ** 2
    eye = np.eye(3)
    cov = (
        pixel_var * eye
        + (slice_var - pixel_var) * np.outer(normal, normal)
        + needle_var * (eye - np.outer(axis, axis))
    )
    m = np.linalg.solve(cov, axis)
    return np.asarray(m / float(axis @ m), dtype=np.float64)


def end_profile(t_seen: FloatArray, w: FloatArray, step: float) -> tuple[FloatArray, FloatArray]:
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


def off_axis_nodes(profile: FloatArray, moment: FloatArray, pixel_mm: float) -> NDArray[np.bool_]:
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
    a straight needle as on a bent one; compared with the straight axis instead, the ends of a
    bent needle would be cut short where it bows away from that axis.
    """
    limit = max(ON_AXIS_MAX * pixel_mm, NEEDLE_WIDTH_MM)
    offset = np.where(profile > 0, moment / np.where(profile > 0, profile, 1.0), 0.0)
    positive = profile[profile > 0]
    off = np.zeros(len(profile), dtype=bool)
    if positive.size == 0:
        return off
    strong = profile >= 0.5 * median(positive)
    carrying = np.flatnonzero(strong)
    middle = int(carrying[len(carrying) // 2])
    # plain Python floats: a node at a time, numpy's per-call cost would be most of the time
    offsets, signal, is_strong = offset.tolist(), profile.tolist(), strong.tolist()
    for step in (1, -1):
        recent = [offsets[middle]]
        k = middle + step
        while 0 <= k < len(signal):
            if signal[k] > 0 and abs(offsets[k] - median_of_few(recent[-3:])) > limit:
                off[k] = True
            elif is_strong[k]:
                recent.append(offsets[k])
            k += step
    return off


def half_max_ends(
    centres: FloatArray,
    sw: FloatArray,
    plateau: float,
    t_range: tuple[float, float],
    off_axis: NDArray[np.bool_] | None = None,
    bridge_range: tuple[float, float] | None = None,
) -> tuple[float, float]:
    """Where the longitudinal profile ``sw`` (at section positions ``centres``) crosses half of
    its plateau at each end, by linear interpolation.

    Only the longest run of sections above half within ``t_range`` (the thresholded needle's own
    extent plus a margin) counts, so anatomy touching the tip (a rib edge) does not lengthen it;
    and only sections centred on the needle's path (not ``off_axis``, see
    :func:`off_axis_nodes`), so a bright ridge beside the needle's line beyond its tip does not
    either.  Dips of any length that lie inside ``bridge_range`` (the needle's extent followed
    on its own signal, :func:`needlect.detect.extent.needle_extent`) are bridged: there the
    background under the needle changes (the skin, a skull's table) and the planar background
    of its sections does not follow it.
    """
    half = 0.5 * plateau
    inside = (centres >= t_range[0]) & (centres <= t_range[1])
    on_axis = np.ones_like(inside) if off_axis is None else ~off_axis
    if bridge_range is not None:
        # the followed extent was taken on the needle's own path: what lies inside it is on it
        on_axis = on_axis | ((centres >= bridge_range[0]) & (centres <= bridge_range[1]))
    above = (sw >= half) & inside & on_axis
    if not above.any():
        return float(centres[0]), float(centres[-1])
    # longest run of sections above half, bridging short dips (where the needle crosses the
    # skin or another edge, the local background is uncertain for a few sections)
    idx = np.flatnonzero(above)
    step = median(np.diff(centres)) if centres.size > 1 else 1.0
    bridge = max(2, int(np.ceil(MAX_DIP_MM / max(step, 1e-6))))
    gaps = np.diff(idx) > bridge
    if bridge_range is not None and gaps.any():
        # a dip that lies wholly inside the followed extent is the needle's too
        gap_lo, gap_hi = centres[idx[:-1]], centres[idx[1:]]
        gaps &= ~((gap_lo >= bridge_range[0]) & (gap_hi <= bridge_range[1]))
    breaks = np.flatnonzero(gaps)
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


def end_clutter_share(
    box: MeasuringBox,
    point: FloatArray,
    axis: FloatArray,
    normal: FloatArray,
    t_end: float,
    widths: tuple[float, float, float],
    plateau: float,
    metal_sizes_mm: tuple[float, float],
) -> float:
    """How much of the needle's own signal per section (``plateau``, the longitudinal profile's)
    the background around the end at ``t_end`` (mm along ``point + t axis``) may hide or add:
    the share :data:`CLUTTER_WARN` warns of.

    The profile's weights are the excess over a plane fitted, section by section, to the shell
    around the tube (:func:`needlect.detect.tube.tube_sections`); a straight edge or a smooth
    background is such a plane, a thin bright structure crossing the needle near its end (bone's
    cortex: the top-hat keeps it) is not, and the tube's share of it is unknown, for the needle
    hides it.  What the shell shows of it is its residual about the plane: per section, its mean
    in each of :data:`CLUTTER_SECTORS` sectors around the axis, their root mean square times the
    tube's voxels in the section.  Returned: that over ``plateau``, the median over the sections
    within :data:`CLUTTER_REACH_MM` of the end (0 where there are none).  ``widths``: the tube's
    half-widths in the image plane and across the slices and the section length (mm);
    ``metal_sizes_mm``: the pixel and the needle's radius, by which other metal is left out of
    the tube and the shell (:func:`needlect.detect.tube.other_metal`)."""
    a_in, half_u, section = widths
    if plateau <= 0:
        return 0.0
    e1, e2 = perp_basis(axis, normal)
    rel = box.points_mm - point
    t = rel @ axis - t_end
    near = np.flatnonzero(np.abs(t) <= CLUTTER_REACH_MM)
    u, v = rel[near] @ e1, rel[near] @ e2
    r2 = (u / half_u) ** 2 + (v / a_in) ** 2
    keep = r2 <= 4.0
    near, t, u, v, r2 = near[keep], t[near][keep], u[keep], v[keep], r2[keep]
    other = other_metal(box, near, v, *metal_sizes_mm)
    shell, tube = (r2 > 1.5) & ~other, (r2 <= 1.0) & ~other
    if not shell.any() or not tube.any():
        return 0.0
    edges = np.arange(-CLUTTER_REACH_MM, CLUTTER_REACH_MM + section, section)
    n_bins = len(edges) - 1
    bins = section_of(t, edges, section)
    residual = box.excess[near] - planar_background(box.excess[near], bins, n_bins, shell, u, v)
    angle = np.arctan2(v / a_in, u / half_u)
    sector = np.floor((angle + np.pi) / (2.0 * np.pi) * CLUTTER_SECTORS).astype(np.intp)
    sector = np.minimum(sector, CLUTTER_SECTORS - 1)
    key = bins * CLUTTER_SECTORS + sector
    n_keys = n_bins * CLUTTER_SECTORS
    count = np.bincount(key[shell], minlength=n_keys).reshape(n_bins, CLUTTER_SECTORS)
    total = np.bincount(key[shell], weights=residual[shell], minlength=n_keys)
    means = np.where(count >= 2, total.reshape(n_bins, CLUTTER_SECTORS) / np.maximum(count, 1), 0)
    used = count >= 2
    n_tube = np.bincount(bins[tube], minlength=n_bins)
    ok = (count.sum(axis=1) > 8) & (n_tube > 0) & used.any(axis=1)
    if not ok.any():
        return 0.0
    rms = np.sqrt((means[ok] ** 2).sum(axis=1) / used[ok].sum(axis=1))
    return float(median(n_tube[ok] * rms) / plateau)


def end_surroundings_hu(volume: CTVolume, end: FloatArray, axis: FloatArray) -> float:
    """The median HU of the voxels 3-8 mm from ``end`` (an LPS point, mm) and outside the
    needle's tube around the unit ``axis``: what the tissue around a needle's end reads."""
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
    return median(volume.hu[region_between(lo, hi)].reshape(-1)[sel])


def fit_ends(
    box: MeasuringBox,
    in_tube: NDArray[np.intp],
    w_t: FloatArray,
    point: FloatArray,
    axis: FloatArray,
    normal: FloatArray,
    sizes: tuple[float, float, float, float],
    t_range: tuple[float, float],
    extent_mm: tuple[FloatArray, FloatArray] | None,
    weight_cap: float | None,
    edge_ends: bool,
    clip: tuple[FloatArray, float] | None = None,
) -> tuple[float, float, ClipShifts]:
    """The needle's ends along the fitted axis ``point + t axis`` (LPS mm, ``axis`` a unit
    vector), as ``t`` (mm from ``point``, ascending): where its longitudinal profile falls to
    half of its plateau (:func:`half_max_ends`) within ``t_range``, the profile built from the
    weights ``w_t`` (HU above background) of the tube voxels ``in_tube`` of ``box``
    (:func:`end_profile`, each voxel where it sees the needle, :func:`seen_along`), only on the
    needle's own path (:func:`off_axis_nodes`), its dips bridged between the ends followed on the
    needle's own signal (``extent_mm``); with ``edge_ends``, an end that a straight tissue edge
    crosses is found again over that edge's background (:func:`edge_corrected_end_weights`).
    ``sizes``: the pixel, the slice thickness, the profile's node spacing and the tube's in-plane
    half-width (mm); ``weight_cap``: the cap on a clipped scan's weights, if any; ``clip``: on a
    clipped scan, the most weight each voxel can show and the needle's diameter (mm), by which
    each end is moved back by the shift the clip gives it
    (:func:`needlect.detect.clipped_ends.clip_shifts_mm`, also returned: no shift elsewhere)."""
    pix, thickness, section, a_in = sizes
    # longitudinal ends at half of the plateau, within the thresholded needle's extent
    rel = box.points_mm[in_tube] - point
    seen = seen_along(rel, w_t, axis, normal, pix, thickness)
    t_seen = rel @ seen
    centres, profile = end_profile(t_seen, w_t, section)
    # what lies off the needle's path is not the needle (see :func:`off_axis_nodes`)
    _, e2_end = perp_basis(axis, normal)
    _, moment = end_profile(t_seen, w_t * (rel @ e2_end), section)
    off_axis = off_axis_nodes(profile, moment, pix)
    bridge = None
    if extent_mm is not None:
        e_lo, e_hi = sorted(float((p - point) @ axis) for p in extent_mm)
        bridge = (e_lo + 1.0, e_hi - 1.0)
    plateau = median(profile[profile > 0]) if np.any(profile > 0) else 0.0
    t_lo, t_hi = half_max_ends(centres, profile, plateau, t_range, off_axis, bridge)
    if edge_ends and abs(float(axis @ normal)) < 0.1:
        # where a tissue edge crosses an end obliquely, its background from the edge's line
        w_end = edge_corrected_end_weights(
            box, in_tube, w_t, point, axis, e2_end, (t_lo, t_hi), a_in, pix, weight_cap
        )
        if not np.array_equal(w_end, w_t):
            _, profile_end = end_profile(t_seen, w_end, section)
            t_lo, t_hi = half_max_ends(centres, profile_end, plateau, t_range, off_axis, bridge)
    shifts = ClipShifts()
    if clip is not None:
        caps, diameter = clip
        shifts = clip_shifts_mm(
            rel,
            t_seen,
            w_t,
            caps,
            (axis, normal),
            (pix, thickness, diameter),
            (t_lo, t_hi),
            profile_end_at,
            lambda t, v: end_profile(t, v, section),
        )
        t_lo, t_hi = t_lo + shifts.profile_mm[0], t_hi - shifts.profile_mm[1]
    return t_lo, t_hi, shifts


def profile_end_at(
    nodes: FloatArray, profile: FloatArray, plateau: float, guess: float, side: int
) -> float:
    """An end of a longitudinal profile without clutter (``side`` +1: the end at larger ``t``,
    near ``guess``): where it falls through half of ``plateau`` walking out from 3 mm inside
    ``guess``, refined to its steepest fall (:func:`_steepest_edge`), as :func:`half_max_ends`
    finds it."""
    half = 0.5 * plateau
    order = np.argsort(side * nodes)  # from the inside outwards
    for a, b in itertools.pairwise(order):
        if side * (guess - nodes[a]) > 3.0:
            continue  # deeper inside than where the walk starts
        if profile[a] >= half > profile[b]:
            f = (profile[a] - half) / (profile[a] - profile[b])
            crossing = float(nodes[a] + f * (nodes[b] - nodes[a]))
            return _steepest_edge(nodes, profile, crossing, side, plateau)
    return guess
