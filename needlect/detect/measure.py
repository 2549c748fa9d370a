"""One scan measured (:func:`measure_needle`): the steps of :mod:`needlect.detect` in order, their
warnings, and the result (:class:`NeedleMeasurement`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from needlect.detect.axis import SSP_HALF_WIDTHS, refine_axis, saturation_level
from needlect.detect.box import measuring_box
from needlect.detect.candidates import choose_needle, find_needle_near_binned, thin_structure_excess
from needlect.detect.common import FloatArray
from needlect.detect.ends import CLUTTER_WARN, end_surroundings_hu
from needlect.detect.extent import needle_extent, section_excess, signal_end_mm
from needlect.detect.sampling import (
    FLAT_PROFILE_MAX_SECOND_SLICE,
    TILT_MAX_RISE,
    gapped_slice_planes,
    phase_tilt_bound_deg,
    second_slice_fraction,
    seen_in_one_slice,
    slice_plane_grid,
)
from needlect.detect.settings import DEFAULT_SETTINGS, DetectorSettings
from needlect.detect.slices import SliceSignal, needle_slice_signals, slice_plane_z, slice_rule
from needlect.errors import NeedleNotFoundError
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
#: the axis and the ends are fitted again over the needle's followed extent where it reaches
#: further than this (mm) beyond an end fitted from the thresholded part
EXTENT_REFIT_MM = 1.5
#: an end fitted from the longitudinal profile more than this (mm) inside where the needle's
#: signal on its axis ends (:func:`needlect.detect.extent.signal_end_mm`) is moved there
END_AGREE_MM = 1.0
#: ... for a needle along the slices: the sine of its angle to them below this; a needle across
#: them is checked on its axis alone, and its end is moved only where the stretch it adds
#: carries at least END_MOVE_FRACTION of the needle's plateau
END_CHECK_MAX_SLOPE = 0.1
END_MOVE_FRACTION = 0.5
#: the fitted axis has turned off the needle where the needle followed along the thresholded
#: voxels' line reaches this much (mm) further than along the fitted axis
AXIS_WALK_OFF_MM = 5.0
#: ... which is followed only where the two lines part by more than this (mm) over the needle
AXIS_SAME_LINE_MM = 0.5
#: ... and is warned of where it is turned more than this (deg) from that line
AXIS_TURN_WARN_DEG = 1.5
#: Not metal: what a metal needle stands above soft tissue at the least (HU), for an 18 G needle
#: in 5 mm slices midway between two slice planes (a margin below where the phantom's 18 G
#: needle peaks there); :func:`expected_metal_excess_hu` scales it to other gauges and slices.
#: An object that stands less than NOT_METAL_FRACTION of that above its surroundings is refused.
METAL_EXCESS_5MM_HU = 1400.0
SOFT_TISSUE_HU = 40.0
NOT_METAL_FRACTION = 0.3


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
    #: how many slice spacings the axis rises across the slices between root and tip (0 for a
    #: needle along the slices; the paper's slice rule assumes one that rises less than one)
    rise_spacings: float = 0.0
    #: how far the tip was moved forward along the axis, from where the needle's signal falls
    #: to half to the point of its bevel (half the bevel's face; 0 for a needle cut square)
    tip_bevel_offset_mm: float = 0.0
    #: needle voxels at the scanner's clip (the "saturated" warning), 0 on an unclipped needle
    saturated_voxels: int = 0
    #: for a needle along the slices within GRID_PHASE_MAX_DEG of a pixel axis in the image
    #: plane (else None): that angle (deg), and where the needle's centre sits across it on the
    #: pixel grid, as the fractional part of its pixel index across the needle (-0.5 to 0.5, 0
    #: on a pixel's centre, +-0.5 on the boundary between two)
    grid_angle_deg: float | None = None
    grid_phase_px: float | None = None
    #: the needle's signal reaches the edge of the volume (the field of view or the stack) at
    #: that end: ``root_mm`` / ``tip_mm`` there is the edge, not the needle's end
    root_at_edge: bool = False
    tip_at_edge: bool = False
    #: the needle's median excess over its surroundings along its followed extent (HU,
    #: :func:`needlect.detect.extent.needle_extent`)
    metal_excess_hu: float | None = None
    #: the fitted axis' own point (LPS mm): the signal-weighted centre of its sections, where the
    #: axis is placed best (``z_ct_se_mm`` is its z's standard error); ``centre_mm`` lies on the
    #: axis through it, halfway between root and tip
    axis_point_mm: FloatArray | None = None

    @property
    def n_needle_slices(self) -> int:
        return len(self.needle_slices)

    @property
    def centre_mm(self) -> FloatArray:
        return np.asarray(0.5 * (self.tip_mm + self.root_mm), dtype=np.float64)


def measure_needle(
    volume: CTVolume,
    ideal_direction: FloatArray | None = None,
    *,
    bevel_face_mm: float = 0.0,
    needle_diameter_mm: float = 1.27,
    settings: DetectorSettings | None = None,
) -> NeedleMeasurement:
    """Find the needle in ``volume`` and measure it (see the module docstring).

    Parameters
    ----------
    volume:
        the CT volume.
    ideal_direction:
        optional ideal root->tip unit vector (LPS); the measured axis is oriented to agree.
    bevel_face_mm:
        how far back along the axis the needle's bevelled face reaches from its point (0: cut
        square).  The end found is where the needle's signal falls to half, about mid-face on
        a bevelled needle, so the tip is moved forward by half the face, to the point.
    needle_diameter_mm:
        the needle's outer diameter: what it stands above its surroundings at the least, as
        metal (:func:`expected_metal_excess_hu`).
    settings:
        which of the detector's optional rules apply (:class:`DetectorSettings`; None: the
        defaults, the detector's method).

    Raises
    ------
    NeedleNotFoundError
        no needle-shaped object, or two equally needle-like objects.
    """
    settings = DEFAULT_SETTINGS if settings is None else settings
    warnings: list[str] = []
    thickness = float(volume.slice_thickness_mm or volume.slice_spacing_mm or 1.0)
    margin = SSP_HALF_WIDTHS * max(thickness, volume.slice_spacing_mm) + 6.0
    found = find_needle_near_binned(volume, margin) if settings.binned_search else None
    if found is None:
        excess = thin_structure_excess(volume)
        cand, level, whole = choose_needle(volume, excess)
    else:
        excess, cand, level, whole = found
    box = measuring_box(volume, excess, whole, margin)
    clip_top = saturation_level(box.hu)
    planes = gapped_slice_planes(volume, settings)
    # the slice-phase bias along the needle is fitted (and, where it cannot be, bounded) where
    # the profile model does not give the line
    plane_grid = slice_plane_grid(volume) if planes is None else None
    fit = refine_axis(
        volume,
        box,
        whole.centre_mm,
        whole.axis,
        whole.points_mm,
        clip_top_hu=clip_top,
        planes=planes,
        grid=plane_grid,
        settings=settings,
    )
    # the needle's whole extent, followed along the axis on its own signal: where the fitted
    # ends stop short of it (an interface the thresholded part or the profile stopped at), the
    # axis and the ends are fitted again over the whole needle
    extent = needle_extent(volume, fit.point, fit.direction, (fit.t_lo, fit.t_hi))
    # ... and along the thresholded voxels' own line: a fitted axis turned off the needle (the
    # slice-profile model of a gapped stack can turn it by degrees) follows it less far
    # (not where the two lines stay within the needle's core of each other along it: they then
    # follow the same needle, as far)
    t_whole = (whole.points_mm - whole.centre_mm) @ whole.axis
    turned_mm = float(np.linalg.norm(np.cross(fit.direction, whole.axis))) * (
        float(np.max(np.abs(t_whole))) + extent.length_mm
    )
    coarse = extent
    if turned_mm > AXIS_SAME_LINE_MM:
        coarse = needle_extent(
            volume, whole.centre_mm, whole.axis, (float(t_whole.min()), float(t_whole.max()))
        )
    ends_mm: tuple[FloatArray, FloatArray] | None = None
    if coarse.length_mm > extent.length_mm + AXIS_WALK_OFF_MM:
        ends_mm = (
            whole.centre_mm + coarse.t_lo_mm * whole.axis,
            whole.centre_mm + coarse.t_hi_mm * whole.axis,
        )
    elif extent.t_lo_mm < fit.t_lo - EXTENT_REFIT_MM or extent.t_hi_mm > fit.t_hi + EXTENT_REFIT_MM:
        ends_mm = (
            fit.point + extent.t_lo_mm * fit.direction,
            fit.point + extent.t_hi_mm * fit.direction,
        )
    if ends_mm is not None:
        box = measuring_box(volume, excess, whole, margin, np.stack(ends_mm))
        fit = refine_axis(
            volume,
            box,
            whole.centre_mm,
            whole.axis,
            whole.points_mm,
            clip_top_hu=clip_top,
            planes=planes,
            grid=plane_grid,
            extent_mm=ends_mm,
            settings=settings,
        )
        extent = needle_extent(volume, fit.point, fit.direction, (fit.t_lo, fit.t_hi))
    turn = math.degrees(math.acos(min(1.0, abs(float(fit.direction @ whole.axis)))))
    if coarse.length_mm > extent.length_mm + AXIS_WALK_OFF_MM:
        warnings.append(
            f"the fitted axis follows the needle over {extent.length_mm:.0f} mm of the "
            f"{coarse.length_mm:.0f} mm that its thresholded voxels' line shows, turned "
            f"{turn:.1f}° from that line: its direction, root and tip are not trustworthy"
        )
    elif turn > AXIS_TURN_WARN_DEG:
        warnings.append(
            f"the fitted axis is turned {turn:.1f}° from the line of the needle's thresholded "
            "voxels (which is good to a few tenths of a degree): its direction and the ends' "
            "place across it may be off by as much"
        )
    # each end against where the needle's own signal on its axis ends: the longitudinal profile
    # sums the needle's section over a planar background, which a bone surface or an edge that
    # touches the needle near its end bends, and the profile then falls short of the end
    t_ends = [fit.t_lo, fit.t_hi]
    followed = (extent.t_lo_mm, extent.t_hi_mm)
    moved: list[tuple[int, float]] = []
    # for a needle across the slices on its axis alone (the sections reach no further across it
    # towards the slice normal than its core): the slab of the slices a section reaches sees a
    # needle that crosses them obliquely beyond its end, and the signal's end would lie beyond
    # the needle's
    along_slices = abs(float(fit.direction @ volume.slice_normal)) < END_CHECK_MAX_SLOPE
    through = None if along_slices else 1.0 + float(max(volume.pixel_spacing_mm))
    for i, (side, at_edge) in enumerate(((-1, extent.lo_at_edge), (1, extent.hi_at_edge))):
        if at_edge:
            continue
        # near the followed end where that reaches further than the fitted one, else near this
        start = followed[i] if side * (followed[i] - t_ends[i]) > END_AGREE_MM else t_ends[i]
        on_signal = signal_end_mm(volume, fit.point, fit.direction, start, side, through_mm=through)
        if on_signal is not None and through is not None:
            # across the slices, the added stretch must carry the needle's signal: a thick
            # slice's smear of the needle beyond its end stands at a third of its plateau
            added = np.linspace(t_ends[i], on_signal, 9)[1:-1]
            _, added_hu, _ = section_excess(
                volume, fit.point, fit.direction, added, through_mm=through
            )
            if float(np.median(added_hu)) < END_MOVE_FRACTION * extent.plateau_hu:
                on_signal = None
        if on_signal is not None and side * (on_signal - t_ends[i]) > END_AGREE_MM:
            moved.append((side, side * (on_signal - t_ends[i])))
            t_ends[i] = on_signal
    p_lo = fit.point + t_ends[0] * fit.direction
    p_hi = fit.point + t_ends[1] * fit.direction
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
        hu_lo = end_surroundings_hu(volume, p_lo, direction)
        hu_hi = end_surroundings_hu(volume, p_hi, direction)
        if np.isfinite(hu_lo) and np.isfinite(hu_hi) and abs(hu_lo - hu_hi) > 100.0:
            tip_is_hi = hu_hi > hu_lo
            decided = "deeper in the body"
        else:
            tip_is_hi = bool(p_hi[1] >= p_lo[1])
            decided = "posterior end (no body contrast between the ends)"
        root, tip = (p_lo, p_hi) if tip_is_hi else (p_hi, p_lo)
        direction = (tip - root) / max(float(np.linalg.norm(tip - root)), 1e-9)
    if not (math.isfinite(bevel_face_mm) and bevel_face_mm >= 0.0):
        raise ValueError(f"bevel_face_mm must be finite and >= 0, got {bevel_face_mm!r}")
    tip_offset = 0.5 * bevel_face_mm
    tip = tip + tip_offset * direction  # a bevel's point, past its half-signal mid-face
    mid = 0.5 * (root + tip)
    z_se = float(np.sqrt(max(fit.point_cov[2, 2], 0.0)))
    slice_index, needle_slices, peaks, parts = slice_rule(volume, cand, direction, box, fit.weights)
    z_slice = slice_plane_z(volume, slice_index, mid)
    # warnings
    # the extent runs along the fitted axis (fit.direction, before any turn to the ideal)
    lo_is_root = bool(float((tip - root) @ fit.direction) > 0.0)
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
            where = _edge_name(volume, end_point)
            warnings.append(
                f"needle touches the edge of the {where} at its {name}: {name}_mm is where it "
                f"leaves the {where}, not the needle's {name}, and the length is not the needle's"
            )
    if in_fov_edge and not (root_at_edge or tip_at_edge):
        warnings.append("needle touches the edge of the field of view: its end there is the edge")
    if in_stack_edge:
        warnings.append(
            "needle signal reaches the first or last slice: the scan may not cover it fully "
            "and z may be biased"
        )
    for side, by_mm in moved:
        name = "tip" if (side > 0) == lo_is_root else "root"
        warnings.append(
            f"the needle's longitudinal profile ends {by_mm:.1f} mm short of where its signal on "
            f"the axis ends at its {name} (the background beside it changes there: bone or an "
            f"edge touching the needle): {name}_mm is where the signal ends"
        )
    clutter = fit.end_clutter if lo_is_root else fit.end_clutter[::-1]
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
    expected = expected_metal_excess_hu(volume, needle_diameter_mm, clip_top)
    if extent.plateau_hu < NOT_METAL_FRACTION * expected:
        raise NeedleNotFoundError(
            f"no metal needle: the most needle-like object stands {extent.plateau_hu:.0f} HU "
            f"above its surroundings (median along it), where a {needle_diameter_mm:.2f} mm "
            f"metal needle at {thickness:.1f} mm slices stands about {expected:.0f} HU or more "
            f"above soft tissue (refused below {NOT_METAL_FRACTION * expected:.0f} HU; "
            "needle_diameter_mm in study.toml sets the diameter)"
        )
    n_sat = 0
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
        planes is not None and not fit.profile_modelled and seen_in_one_slice(box, fit.weights)
    )
    bound = phase_tilt_bound_deg(
        slice_plane_grid(volume) if gapped_unmodelled else plane_grid,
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
        and (second := second_slice_fraction(box, fit.weights)) < FLAT_PROFILE_MAX_SECOND_SLICE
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
    place = _pixel_grid_place(volume, mid, direction)
    if place is not None and n_sat and GRID_PULL_MIN_DEG <= place[0] <= GRID_PULL_MAX_DEG:
        lines = "columns" if place[2] else "rows"
        warnings.append(
            f"the clipped needle lies {place[0]:.2f}° off the pixel {lines}, where its clipped "
            "core's pull towards a pixel boundary can tilt its direction by a few tenths of a "
            "degree (not in direction_se_deg; the sweep direction averages it out)"
        )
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
        rise_spacings=rise / volume.slice_spacing_mm if volume.slice_spacing_mm > 0 else 0.0,
        tip_bevel_offset_mm=tip_offset,
        bow_mm=fit.bow_mm,
        bow_se_mm=fit.bow_se_mm,
        saturated_voxels=n_sat,
        grid_angle_deg=None if place is None else place[0],
        grid_phase_px=None if place is None else place[1],
        root_at_edge=bool(root_at_edge),
        tip_at_edge=bool(tip_at_edge),
        metal_excess_hu=float(extent.plateau_hu),
        axis_point_mm=np.asarray(fit.point, dtype=np.float64),
    )


def expected_metal_excess_hu(
    volume: CTVolume, needle_diameter_mm: float, clip_top_hu: float | None
) -> float:
    """What a metal needle of ``needle_diameter_mm`` stands above soft tissue at the least in
    ``volume``'s slices (HU): ``METAL_EXCESS_5MM_HU`` for an 18 G (1.27 mm) needle in 5 mm
    slices, scaled with the needle's cross-section and inversely with the slice thickness (the
    share of a slice the needle fills; at most 4x, thin slices), capped at the scanner's clip
    above soft tissue."""
    thickness = float(volume.slice_thickness_mm or volume.slice_spacing_mm or 1.0)
    d = max(float(needle_diameter_mm), 0.1)
    value = METAL_EXCESS_5MM_HU * (d / 1.27) ** 2 * min(4.0, 5.0 / max(thickness, 0.1))
    if clip_top_hu is not None:
        value = min(value, clip_top_hu - SOFT_TISSUE_HU)
    return float(value)


def _edge_name(volume: CTVolume, point_mm: FloatArray) -> str:
    """Which edge of the volume ``point_mm`` lies at: the stack (its first or last slice) or
    the field of view."""
    k, r, c = (float(v) for v in volume.patient_to_voxel(point_mm))
    n_k, n_r, n_c = volume.shape
    to_stack = min(k, n_k - 1 - k)
    to_fov = min(r, n_r - 1 - r, c, n_c - 1 - c)
    return "stack" if to_stack < to_fov else "field of view"


def _pixel_grid_place(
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
