"""The warnings of one measured scan (:func:`needlect.detect.measure.measure_needle` gives
them): an end at the volume's edge or in clutter, an end whose signal falls in two steps, the
slices' and the pixels' sampling of the needle (a tilt they may hide, a depth within one slice,
a place within one pixel column), a bent needle, a clipped needle's pull towards a pixel
boundary.  Each function returns the warnings' texts; what they measure lives in the modules
of the detector's steps.
"""

from __future__ import annotations

import math

import numpy as np

from needlect.detect.axis import AxisFit
from needlect.detect.box import MeasuringBox
from needlect.detect.candidates import Candidate
from needlect.detect.common import FloatArray, contiguous
from needlect.detect.ends import CLUTTER_WARN
from needlect.detect.extent import SHOULDER_HIGH, Extent, end_fall_mm, end_shoulder_mm
from needlect.detect.sampling import (
    COARSE_END_MAX_ELEVATION_DEG,
    COARSE_END_MIN_RATIO,
    COARSE_END_PIXELS,
    FLAT_PROFILE_MAX_SECOND_SLICE,
    GAP_FADE_SHARE,
    TILT_MAX_RISE,
    UNRESOLVED_MAX_NEIGHBOURS,
    UNRESOLVED_MIN_ROOM_MM,
    PlaneGrid,
    fade_width_mm,
    gap_after_end,
    gap_before_slice,
    neighbour_column_share,
    one_slice_depth_bound_mm,
    phase_tilt_bound_deg,
    second_slice_fraction,
    seen_in_one_slice,
    slice_plane_grid,
)
from needlect.volume import CTVolume

#: a needle whose section centroids bow at least this far (mm) from a straight line in the image
#: plane, by at least BOW_WARN_SIGMAS of their own standard error, is warned of as bent
BOW_WARN_MM = 0.5
BOW_WARN_SIGMAS = 4.0


#: a needle along the slices within this angle (deg) of a pixel axis in the image plane has its
#: place on the pixel grid reported (NeedleMeasurement.grid_phase_px): there a clipped needle's
#: in-plane centroid is pulled towards the boundary between its two clipped pixel columns, a
#: pull that depends on that place (see needlect.calibrate.sweep_direction)
GRID_PHASE_MAX_DEG = 5.0
#: a clipped needle measured this far (deg) off a pixel axis in the image plane is warned of:
#: the clipped core's pull towards the boundary between its pixel columns tilts a needle that
#: runs slightly off a pixel axis by up to tenths of a degree, the less the further off it runs
#: (``benchmarks/accuracy.py --inplane`` measures it); one exactly along the axis is moved, not
#: tilted
GRID_PULL_MIN_DEG = 0.02
GRID_PULL_MAX_DEG = 2.0


#: a two-step end is told of only where the needle's own signal does not fall to its shoulder's
#: level elsewhere along it: on more than this share of its sections away from both ends
SHOULDER_DIPS_SHARE = 0.1


def edge_warnings(
    volume: CTVolume,
    cand: Candidate,
    extent: Extent,
    ends: tuple[FloatArray, FloatArray],
    fit_direction: FloatArray,
    moved: list[tuple[int, float]],
    end_clutter: tuple[float, float],
) -> tuple[bool, bool, list[str]]:
    """Whether the root and the tip lie at the volume's edge, and the warnings: an end at the
    edge of the stack or the field of view, the needle's voxels touching either, an end moved to
    where the needle's signal on its axis ends, an end whose surroundings carry thin structures
    (``end_clutter``: their share of the needle's signal at the low and high end of the fitted
    axis, :func:`needlect.detect.ends.end_clutter_share`) the background does not follow."""
    root, tip = ends
    warnings: list[str] = []
    # the extent runs along the fitted axis (fit.direction, before any turn to the ideal)
    lo_is_root = bool(float((tip - root) @ fit_direction) > 0.0)
    root_at_edge = extent.lo_at_edge if lo_is_root else extent.hi_at_edge
    tip_at_edge = extent.hi_at_edge if lo_is_root else extent.lo_at_edge
    shape = np.array(volume.shape)
    vx = cand.voxels
    in_fov_edge = bool(
        np.any(vx[:, 1:] == 0)
        or np.any(vx[:, 1] == shape[1] - 1)
        or np.any(vx[:, 2] == shape[2] - 1)
    )
    in_stack_edge = bool(np.any(vx[:, 0] == 0) or np.any(vx[:, 0] == shape[0] - 1))
    for name, at_edge, end_point in (("root", root_at_edge, root), ("tip", tip_at_edge, tip)):
        if at_edge:
            where = edge_name(volume, end_point)
            warnings.append(
                f"needle touches the edge of the {where} at its {name}: {name}_mm is where it "
                f"leaves the {where}, not the needle's {name}, and the length is not the needle's"
            )
    if in_fov_edge and not (root_at_edge or tip_at_edge):
        warnings.append("needle touches the edge of the field of view: its end there is the edge")
    if in_stack_edge:
        warnings.append(
            "needle signal reaches the first or last slice: the scan may not cover it fully, "
            "and z and the direction across the slices may be biased (no slice beyond it sees "
            "the needle's far side)"
        )
    for side, by_mm in moved:
        name = "tip" if (side > 0) == lo_is_root else "root"
        if by_mm < 0:  # moved back inside the fitted end
            warnings.append(
                f"the needle's longitudinal profile ends {-by_mm:.1f} mm beyond where its signal "
                f"on the axis ends at its {name} (bone or an edge beyond it bends the "
                f"profile's background): {name}_mm is where the signal ends"
            )
            continue
        warnings.append(
            f"the needle's longitudinal profile ends {by_mm:.1f} mm short of where its signal on "
            f"the axis ends at its {name} (the background beside it changes there: bone or an "
            f"edge touching the needle): {name}_mm is where the signal ends"
        )
    clutter = end_clutter if lo_is_root else end_clutter[::-1]
    for name, share, at_edge in (
        ("root", clutter[0], root_at_edge),
        ("tip", clutter[1], tip_at_edge),
    ):
        if share >= CLUTTER_WARN and not at_edge:
            warnings.append(
                f"the needle's {name} is not found for sure: thin structures beside it (bone, "
                f"an edge) carry {100.0 * share:.0f} % of the needle's own signal per section "
                f"there, which the background under the needle does not follow, so {name}_mm "
                "may be off along the needle by millimetres"
            )
    return bool(root_at_edge), bool(tip_at_edge), warnings


def dips_like(extent: Extent, inside_mm: float) -> bool:
    """Whether the needle's signal along ``extent`` (its sections more than ``inside_mm`` and
    3 mm from both ends) falls to a shoulder's level (``SHOULDER_HIGH`` of its plateau) on more
    than ``SHOULDER_DIPS_SHARE`` of them: a needle across thick slices, which the slices
    modulate along it, or one whose signal bone under it lowers, dips like a shoulder anyway."""
    margin = inside_mm + 3.0
    interior = (extent.t_mm > extent.t_lo_mm + margin) & (extent.t_mm < extent.t_hi_mm - margin)
    if not interior.any() or extent.plateau_hu <= 0:
        return False
    low = extent.excess_hu[interior] <= SHOULDER_HIGH * extent.plateau_hu
    return float(np.mean(low)) > SHOULDER_DIPS_SHARE


def shoulder_warnings(
    volume: CTVolume,
    extent: Extent,
    ends: tuple[FloatArray, FloatArray],
    at_edge: tuple[bool, bool],
) -> list[str]:
    """A warning for each end (not at the volume's edge) whose signal falls in two steps
    (:func:`needlect.detect.extent.end_shoulder_mm`): the end may be at the first."""
    root, tip = ends
    length = float(np.linalg.norm(tip - root))
    if length <= 0:
        return []
    direction = (tip - root) / length
    warnings = []
    for name, end, side, edge in (("root", root, -1, at_edge[0]), ("tip", tip, 1, at_edge[1])):
        if edge:
            continue
        inside = end_shoulder_mm(volume, end, direction, 0.0, side, extent.plateau_hu)
        if inside is not None and not dips_like(extent, inside):
            warnings.append(
                f"the needle's {name} is not found for sure: its signal falls in two steps "
                f"there, to about half for {inside:.1f} mm and then to nothing (bone that goes "
                f"on past the {name}, or the needle in it), so the {name} may lie anywhere from "
                f"{name}_mm to about {inside:.1f} mm further in (the first step)"
            )
    return warnings


def sampling_warnings(
    volume: CTVolume,
    fit: AxisFit,
    box: MeasuringBox,
    grids: tuple[FloatArray | None, PlaneGrid | None],
    rise_length_diameter_mm: tuple[float, float, float],
    slice_index: int,
) -> tuple[float | None, list[str]]:
    """The bound on the direction's tilt by the slices' sampling where it is at stake and was
    not fitted (None elsewhere), and the warnings of it and of a needle whose signal lies all
    in one slice of a flat-topped profile.  ``fit`` in ``box``: the fitted axis; ``grids``: the
    gapped stack's slice planes where the slice-profile model applies and the slice planes'
    grid where the slice-phase bias is fitted (each None elsewhere);
    ``rise_length_diameter_mm``: how far the needle rises across the slices over its length,
    that length and the needle's diameter."""
    planes, plane_grid = grids
    rise_mm, length_mm, diameter_mm = rise_length_diameter_mm
    thickness = float(volume.slice_thickness_mm or volume.slice_spacing_mm or 1.0)
    warnings: list[str] = []
    # on gapped stacks the centroid of a needle near a slice plane sticks to it, so its
    # measured rise is flattened and a needle measured level may not be; at the extreme that
    # slice alone sees it.  There the bias is bounded whatever the measured rise: on the stacks
    # the slice-profile model is for (``planes``) where it did not give the line and the needle
    # shows in one slice (one the next slice sees as well is placed by the ratio between the
    # two), on other gapped stacks always (random interface phantoms on 2.5-3 mm slices 1.5
    # spacings apart: measured rises of 0.18-0.24 spacings, directions 0.6-1.0° off)
    gapped = volume.uniform_spacing and not contiguous(volume.slice_spacing_mm, thickness)
    in_one_slice = gapped and not fit.profile_modelled and seen_in_one_slice(box, fit.weights)
    flattened = in_one_slice if planes is not None else gapped
    bound = phase_tilt_bound_deg(
        slice_plane_grid(volume, diameter_mm) if flattened else plane_grid,
        rise_mm,
        length_mm,
        fit.phase_fitted,
        min_rise_spacings=0.0 if flattened else TILT_MAX_RISE,
    )
    # a tilt turns the needle about its middle, where the depth is measured
    ends_mm = None if bound is None else 0.5 * length_mm * math.tan(math.radians(bound))
    if ends_mm is not None and in_one_slice:
        depth = one_slice_depth_bound_mm(thickness, volume.slice_spacing_mm)
        warnings.append(
            f"the direction across the slices may be off by up to {bound:.2f}°: on these gapped "
            f"slices ({volume.slice_spacing_mm:.2f} mm apart) a needle near a slice plane is seen "
            "by that slice alone, whose centroid does not follow the needle's depth, so a rise "
            f"of up to {2.0 * ends_mm:.1f} mm over its length can go unseen "
            "(not included in direction_se_deg); nor is its depth measured: it may lie up to "
            f"{depth:.1f} mm from that slice's plane, and z_ct_mm as far off across the slices, "
            f"so the tip and the root may each lie up to {depth + ends_mm:.1f} mm off across "
            "them (not included in z_ct_se_mm)"
        )
    elif ends_mm is not None:
        warnings.append(
            f"the direction across the slices may be off by up to {bound:.2f}°: the needle rises "
            f"{rise_mm:.1f} mm across {volume.slice_spacing_mm:.2f} mm slices, too little to tell "
            "the slices' sampling bias from its tilt (not included in direction_se_deg), so the "
            f"tip and the root may each lie up to {ends_mm:.1f} mm off across the slices, in "
            "opposite senses"
        )
    if (
        planes is None
        and rise_mm < TILT_MAX_RISE * volume.slice_spacing_mm
        and contiguous(volume.slice_spacing_mm, thickness)
        and (second := second_slice_fraction(box, fit.weights)) < FLAT_PROFILE_MAX_SECOND_SLICE
    ):
        warnings.append(
            f"the needle's signal is all in slice {slice_index} (the next holds "
            f"{100.0 * second:.1f} % of it): its depth within that {thickness:.1f} mm slice is "
            f"not measured, so z_ct_mm may be off by up to {0.5 * thickness:.1f} mm (a "
            "flat-topped slice profile, as of an axial step-and-shoot scan, has no tails to "
            "place it by; reconstruct with overlapping slices)"
        )
    return bound, warnings


def _thickness_around(volume: CTVolume, across_mm: float) -> float:
    """The slices' thickness about ``across_mm`` along the normal: the nominal thickness, or,
    where the slices record their own, the larger of the two whose planes lie either side of it
    (a stack in parts of 4 mm and 7 mm slices has no gap between two 7 mm slices 7 mm apart)."""
    own = volume.slice_thicknesses_mm
    if own is None:
        return float(volume.slice_thickness_mm or 0.0)
    planes = volume.slice_positions_mm
    k = int(np.clip(np.searchsorted(planes, across_mm), 1, len(planes) - 1))
    return float(max(own[k - 1], own[k]))


def gap_end_warnings(
    volume: CTVolume,
    ends_mm: tuple[FloatArray, FloatArray],
    direction: FloatArray,
    at_edge: tuple[bool, bool],
) -> list[str]:
    """Warns of an end (``ends_mm``: the root and the tip, LPS mm; ``direction`` root to tip)
    that lies where the needle fades out of the last slice that sees it into a gap between the
    slices (:func:`needlect.detect.sampling.gap_after_end`), or in the gap short of the slice it
    runs into (:func:`needlect.detect.sampling.gap_before_slice`), and whose signal falls there as
    gradually as the slice profile lets the needle go (``GAP_FADE_SHARE``): there the signal
    fades whether the needle ends or goes on, unseen, so the end's place along it is not
    measured.  Ends at the volume's edge (``at_edge``) are warned of as such."""
    nominal = volume.slice_thickness_mm
    planes = volume.slice_positions_mm
    if nominal is None or len(planes) < 2:
        return []
    own = volume.slice_thicknesses_mm
    if contiguous(float(np.max(np.diff(planes))), nominal if own is None else float(own.min())):
        return []
    normal = volume.slice_normal
    rise = float(direction @ normal)
    warnings = []
    for name, end, sign, edge in (
        ("root", ends_mm[0], -1.0, at_edge[0]),
        ("tip", ends_mm[1], 1.0, at_edge[1]),
    ):
        outward = sign * rise  # across the slices per mm along the needle beyond the end
        across = float(end @ normal)
        thickness = _thickness_around(volume, across)
        gap = None if edge else gap_after_end(planes, thickness, across, outward)
        before = None if edge or gap else gap_before_slice(planes, thickness, across, outward)
        if gap is None and before is None:
            continue
        # a sharp fall is the needle's own end, seen by its slice; the fade is gradual
        fall = end_fall_mm(volume, end, sign * direction)
        if fall is None or fall < GAP_FADE_SHARE * fade_width_mm(thickness, outward):
            continue
        if gap is not None:
            where = (
                f"the {name} lies {gap.from_plane_mm:.1f} mm from the plane of the last slice "
                f"that sees it, with {gap.planes_apart_mm:.1f} mm to the next slice's plane "
                f"({thickness:.1f} mm slices): the needle fades out of a slice there whether it "
                "ends or goes on unseen into the gap"
            )
            unseen = gap.unseen_along_mm
        else:
            assert before is not None
            where = (
                f"the {name} lies in the gap {before.to_plane_mm:.1f} mm short of the plane of "
                f"the slice the needle runs into, {before.planes_apart_mm:.1f} mm from the one "
                f"before ({thickness:.1f} mm slices): that slice sees only the needle's last "
                "part there, whether it ends in the gap or runs on into the slice"
            )
            unseen = before.unseen_along_mm
        warnings.append(
            f"{where}, so the {name} may lie up to {unseen:.1f} mm further along the needle, "
            f"and {name}_mm and length_mm be as far off (not measured; thinner or overlapping "
            "slices see it)"
        )
    return warnings


def bow_warnings(fit: AxisFit) -> list[str]:
    """Warns of a needle that bows at least ``BOW_WARN_MM`` from a straight line in the image
    plane, by at least ``BOW_WARN_SIGMAS`` of the bow's standard error."""
    if (
        fit.bow_mm is not None
        and fit.bow_se_mm is not None
        and fit.bow_mm >= BOW_WARN_MM
        and fit.bow_mm > BOW_WARN_SIGMAS * fit.bow_se_mm
    ):
        return [
            f"the needle is bent: it bows {fit.bow_mm:.1f} mm from a straight line in the image "
            "plane; its axis is the straight line through it, with the ends up to about "
            f"{2.0 * fit.bow_mm / 3.0:.1f} mm off it across the needle, and eq. 24 checks that "
            "line's direction"
        ]
    return []


def grid_pull_warnings(place: tuple[float, float, bool] | None, n_saturated: int) -> list[str]:
    """Warns of a clipped needle that lies ``GRID_PULL_MIN_DEG`` to ``GRID_PULL_MAX_DEG`` off a
    pixel axis (``place``: :func:`pixel_grid_place`), whose clipped core's pull tilts it."""
    if place is None or not n_saturated or not GRID_PULL_MIN_DEG <= place[0] <= GRID_PULL_MAX_DEG:
        return []
    lines = "columns" if place[2] else "rows"
    return [
        f"the clipped needle lies {place[0]:.2f}° off the pixel {lines}, where its clipped "
        "core's pull towards a pixel boundary can tilt its direction by a few tenths of a "
        "degree (not in direction_se_deg; the sweep direction averages it out)"
    ]


def unresolved_warnings(
    volume: CTVolume,
    fit: AxisFit,
    box: MeasuringBox,
    place: tuple[float, float, bool] | None,
    length_diameter_mm: tuple[float, float],
) -> list[str]:
    """Warns of a needle that pixels much wider than it do not resolve across its axis: one along
    a pixel axis (``place``: :func:`pixel_grid_place`) of pixels at least
    ``UNRESOLVED_MIN_ROOM_MM`` wider than the needle on each side, that drifts across less than
    a pixel over its length, and whose neighbouring pixel columns hold less than
    ``UNRESOLVED_MAX_NEIGHBOURS`` of its central column's signal
    (:func:`needlect.detect.sampling.neighbour_column_share`).  ``fit`` in ``box``: the fitted
    axis; ``length_diameter_mm``: the needle's length and its diameter (the study's)."""
    if place is None:
        return []
    length_mm, needle_diameter_mm = length_diameter_mm
    angle_deg, _, along_columns = place
    pixel = float(volume.pixel_spacing_mm[1] if along_columns else volume.pixel_spacing_mm[0])
    room = 0.5 * (pixel - needle_diameter_mm)
    drift_px = length_mm * math.tan(math.radians(angle_deg)) / pixel
    if room < UNRESOLVED_MIN_ROOM_MM or drift_px >= 1.0:
        return []
    share = neighbour_column_share(
        volume, box, fit.weights, (fit.point, fit.direction), along_columns
    )
    if not share < UNRESOLVED_MAX_NEIGHBOURS:  # NaN: nothing to say
        return []
    lines = "column" if along_columns else "row"
    return [
        f"the needle lies along one {pixel:.1f} mm pixel {lines} (the two beside it hold "
        f"{100.0 * max(share, 0.0):.0f} % of its signal): a {needle_diameter_mm:.2f} mm needle "
        f"gives much the same image anywhere within it, so the axis, tip_mm and root_mm may be "
        f"off by up to {room:.1f} mm across the needle in the image plane (not in the "
        "standard errors; a finer reconstruction matrix resolves it)"
    ]


def coarse_end_warnings(
    volume: CTVolume, direction: FloatArray, needle_diameter_mm: float
) -> list[str]:
    """Warns that pixels at least ``COARSE_END_MIN_RATIO`` times as wide as the needle place its
    ends along it to about ``COARSE_END_PIXELS`` of a pixel only (for a needle within
    ``COARSE_END_MAX_ELEVATION_DEG`` of the image plane, whose ends the pixels, not the slices,
    resolve)."""
    pixel = float(max(volume.pixel_spacing_mm))
    ratio = pixel / needle_diameter_mm
    elevation = abs(float(direction @ volume.slice_normal))
    if ratio < COARSE_END_MIN_RATIO or elevation > math.sin(
        math.radians(COARSE_END_MAX_ELEVATION_DEG)
    ):
        return []
    off_mm = COARSE_END_PIXELS * pixel
    return [
        f"the pixels are {pixel:.1f} mm wide, {ratio:.1f} times the {needle_diameter_mm:.2f} mm "
        "needle: a pixel that holds an end is mostly what lies around it (fat, gas, bone), and "
        "where the needle's signal falls to half there moves with it, so its tip and root "
        f"(tip_mm, root_mm) may each lie up to about {off_mm:.1f} mm off along the needle, and "
        "its length twice that (not in the standard errors; a finer reconstruction matrix "
        "resolves it)"
    ]


def edge_name(volume: CTVolume, point_mm: FloatArray) -> str:
    """Which edge of the volume ``point_mm`` lies at: the stack (its first or last slice) or
    the field of view."""
    k, r, c = (float(v) for v in volume.patient_to_voxel(point_mm))
    n_k, n_r, n_c = volume.shape
    to_stack = min(k, n_k - 1 - k)
    to_fov = min(r, n_r - 1 - r, c, n_c - 1 - c)
    return "stack" if to_stack < to_fov else "field of view"


def pixel_grid_place(
    volume: CTVolume, point_mm: FloatArray, direction: FloatArray
) -> tuple[float, float, bool] | None:
    """For a needle through ``point_mm`` along ``direction`` that lies along the slices (its
    slope across them under 5°) within GRID_PHASE_MAX_DEG of a pixel axis in the image plane:
    that angle in degrees and the fractional part of the point's pixel index across the needle
    (the column index for a needle along the pixel columns, the row index for one along the
    rows), in [-0.5, 0.5), and whether it runs along the columns; else None."""
    d = np.asarray(direction, dtype=np.float64)
    along_rows = abs(float(d @ volume.row_axis))  # along a pixel column: the row index changes
    along_cols = abs(float(d @ volume.col_axis))
    in_plane = math.hypot(along_rows, along_cols)
    if in_plane < math.cos(math.radians(5.0)):
        return None
    angle = math.degrees(math.atan2(min(along_rows, along_cols), max(along_rows, along_cols)))
    if angle > GRID_PHASE_MAX_DEG:
        return None
    along_columns = along_rows >= along_cols
    _, r, c = (float(v) for v in volume.patient_to_voxel(point_mm))
    across = c if along_columns else r
    return angle, across - math.floor(across + 0.5), along_columns
