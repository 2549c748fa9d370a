"""The tube around a needle's current axis, cut into sections: for each iteration of
:func:`needlect.detect.axis.refine_axis`, the tube's voxels in the measuring box, their weights
(HU above each section's planar background) and the sections' weighted centroids that the line
fits go through.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from needlect.detect.box import MeasuringBox
from needlect.detect.common import FloatArray, contiguous, median
from needlect.volume import CTVolume

#: Metal beside the needle: a voxel that reads metal (:data:`~needlect.detect.box.METAL_HU`)
#: further across the axis in the image plane than the needle's own metal can reach (its radius,
#: half a pixel and OTHER_METAL_MARGIN_MM for the blur and a bend) is another object's, and so is
#: its blurred rim (its in-plane neighbours) outside the needle's own footprint (its radius and
#: half a pixel): see :func:`other_metal`.
OTHER_METAL_MARGIN_MM = 1.0
#: a section with more than this times the needle's median signal is left out of the line fits
OUTLIER_SECTION = 2.5


def planar_background(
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


def other_metal(
    box: MeasuringBox,
    at: NDArray[np.intp],
    v_mm: FloatArray,
    pix_mm: float,
    needle_radius_mm: float,
) -> NDArray[np.bool_]:
    """Which of the voxels ``at`` (box indices, at ``v_mm`` across the axis in the image plane)
    belong to metal other than the needle: a wire or a clip beside it, whose signal in the tube
    would pull the needle's centroid and carry its end along, and in the shell would raise its
    background (see :data:`OTHER_METAL_MARGIN_MM`)."""
    footprint = needle_radius_mm + 0.5 * pix_mm
    far = np.abs(v_mm) > footprint + OTHER_METAL_MARGIN_MM
    seed = box.metal[at] & far
    if not seed.any():
        return np.zeros(len(at), dtype=bool)
    return box.grown_in_plane(at, seed) & (np.abs(v_mm) > footprint)


def section_of(t: FloatArray, edges: FloatArray, step: float) -> NDArray[np.intp]:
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
    (:func:`seen_along`).  Within that distance of an end, one side of a section sees the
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


@dataclass(frozen=True)
class TubeSections:
    """One iteration's tube around the current axis, cut into sections along it.

    Per tube voxel: its index in the box (``in_tube``), its weight (HU above the section's
    planar background, capped on a clipped scan), its section and its coordinates along (``t``)
    and across (``u`` towards the slice normal, ``v`` in the image plane) the axis, in mm from
    the axis point.  Per used section (``ok``, of ``n_bins``): its weighted centroid (``tc``,
    ``uc``, ``vc``) and summed weight (``ww``).  ``sin_n`` is the sine of the angle between axis
    and slice normal, ``half_u`` the tube's half-width across the slices (mm), ``unclipped`` the
    tube voxels in columns without a clipped voxel (None where the depth is not taken from them).
    """

    in_tube: NDArray[np.intp]
    w_t: FloatArray
    bins_t: NDArray[np.intp]
    t_t: FloatArray
    u_t: FloatArray
    v_t: FloatArray
    n_bins: int
    ok: NDArray[np.bool_]
    tc: FloatArray
    uc: FloatArray
    vc: FloatArray
    ww: FloatArray
    sin_n: float
    half_u: float
    unclipped: NDArray[np.bool_] | None


def clipped_columns(
    volume: CTVolume, box: MeasuringBox, clip_top_hu: float | None
) -> tuple[NDArray[np.int64] | None, NDArray[np.bool_] | None]:
    """Each box voxel's column (one row and column of the slice grid, across the slices) and
    whether it is clipped, where the depth is taken from the unclipped columns: on a clipped
    scan of an untilted stack sampled at least as finely as its slices are thick (see
    :func:`needlect.detect.axis.refine_axis`); else ``(None, None)``.  The same for every
    iteration."""
    thickness = float(volume.slice_thickness_mm or volume.slice_spacing_mm or 1.0)
    spacing = max(volume.slice_spacing_mm, 1e-3)
    flank_depth = (
        clip_top_hu is not None and contiguous(spacing, thickness) and volume.gantry_tilt_deg < 0.5
    )
    if not (flank_depth and clip_top_hu is not None):
        return None, None
    n_cols = int(box.hi[2] - box.lo[2]) + 1
    columns = (box.voxels[:, 1] - box.lo[1]) * n_cols + (box.voxels[:, 2] - box.lo[2])
    return columns, box.hu >= clip_top_hu - 0.5


def tube_sections(
    box: MeasuringBox,
    fit_point: FloatArray,
    fit_dir: FloatArray,
    basis: FloatArray,
    normal: FloatArray,
    widths: tuple[float, float, float],
    clip_top_hu: float | None,
    clipped: tuple[NDArray[np.int64] | None, NDArray[np.bool_] | None],
    span: tuple[float, float],
    end_shear: tuple[float, float] | None,
    metal_sizes_mm: tuple[float, float],
) -> tuple[TubeSections | None, float | None]:
    """The tube around the axis ``fit_point + t fit_dir`` (``basis``: the axis, e1 and e2 as
    columns) cut into sections, with the weights and the sections the line fits use; None when
    fewer than two sections are usable.  ``widths``: the tube's in-plane half-width, its reach
    across the slices and the section length (mm); ``clipped``: :func:`clipped_columns`;
    ``span``: the thresholded needle's span along the axis (widened at each end);
    ``end_shear``: the slice width and the section length for :func:`_without_end_shear`, None
    where the end sections are kept; ``metal_sizes_mm``: the pixel and the needle's radius, by
    which other metal beside the needle is told from its own (:func:`other_metal`), and left out
    of the tube and the shell.  Also returns the cap on the weights of a clipped scan."""
    a_in, through, section = widths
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
    # other metal beside the needle (a wire, a clip) is neither the needle nor its background
    other = other_metal(box, reach, v_n, *metal_sizes_mm)
    tube_n = (r2_n <= 1.0) & ~other
    shell_n = (r2_n > 1.5) & ~other
    # sections along the axis
    t_min, t_max = float(t_n[tube_n].min()), float(t_n[tube_n].max())
    edges = np.arange(t_min, t_max + section, section)
    bins_n = section_of(t_n, edges, section)
    n_bins = len(edges) - 1
    # the weights live in the tube (0 outside it): everything below is computed on the
    # tube's voxels only (``in_tube``: their box indices)
    at = np.flatnonzero(tube_n)
    in_tube = reach[at]
    bins_t, t_t, u_t, v_t = bins_n[at], t_n[at], u_n[at], v_n[at]
    # the weights: the excess above a background, for the top-hat leaves a small smooth
    # residual (noise floor, edges), removed per section
    w_t = box.excess[in_tube] - planar_background(
        box.excess[reach], bins_n, n_bins, shell_n, u_n, v_n, at=at
    )
    weight_cap = None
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
    columns, saturated = clipped
    if columns is not None and saturated is not None:
        unclipped = _unclipped_columns(columns[in_tube], saturated[in_tube])
    sw = np.asarray(np.bincount(bins_t, weights=w_t, minlength=n_bins), dtype=np.float64)
    swu = np.bincount(bins_t, weights=w_t * u_t, minlength=n_bins)
    swv = np.bincount(bins_t, weights=w_t * v_t, minlength=n_bins)
    swt = np.bincount(bins_t, weights=w_t * t_t, minlength=n_bins)
    plateau = median(sw[sw > 0]) if np.any(sw > 0) else 0.0
    ok = (sw > 0.25 * plateau) & (sw < OUTLIER_SECTION * plateau)
    # and the sections beyond the thresholded needle's ends: what passes there is not the
    # needle (a thin bright edge crossing the needle's line beyond its tip carries a
    # section's worth of signal off the axis, which tilts the line; noise on a faint needle)
    span_lo, span_hi = span
    mid = 0.5 * (edges[:-1] + edges[1:])
    ok &= (mid >= span_lo) & (mid <= span_hi)
    # and, on a needle that crosses the slices, the sections within the end shear of its ends
    # (not where the slice-profile model may give the depth line: it needs the needle's
    # whole extent, and its fitted rise depends on the end sections)
    if end_shear is not None:
        ok = _without_end_shear(ok, mid, fit_dir, normal, end_shear[0], end_shear[1])
    if ok.sum() < 2:
        return None, weight_cap
    sections = TubeSections(
        in_tube,
        w_t,
        bins_t,
        t_t,
        u_t,
        v_t,
        n_bins,
        ok,
        swt[ok] / sw[ok],
        swu[ok] / sw[ok],
        swv[ok] / sw[ok],
        sw[ok],
        sin_n,
        half_u,
        unclipped,
    )
    return sections, weight_cap
