"""What one scan's needle measures as (:class:`NeedleMeasurement`), the record
:func:`~needlect.detect.measure.measure_needle` returns.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from needlect.detect.common import FloatArray
from needlect.detect.slices import SliceSignal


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
    #: where the sweep fits the slice profile
    #: (:func:`~needlect.detect.slices.needle_slice_signals`), else empty
    slice_signals: tuple[SliceSignal, ...] = ()
    #: the most the slices' sampling bias may tilt the direction across the slices where that
    #: is at stake and was not fitted (the "may be off by up to" warning; not in
    #: direction_se_deg), in degrees, else None
    direction_bias_bound_deg: float | None = None
    #: how far the needle bows from a straight line in the image plane over its length (mm, the
    #: sagitta of a parabola through its section centroids, fitted with the axis), and that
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
    #: for a needle along the slices within ``scan_warnings.GRID_PHASE_MAX_DEG`` of a pixel axis in
    #: the image plane (else None): that angle (deg), and where the needle's centre sits across
    #: it on the pixel grid, as the fractional part of its pixel index across the needle (-0.5
    #: to 0.5, 0 on a pixel's centre, +-0.5 on the boundary between two)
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
    #: the slices' thickness (mm; their median where it changes along the stack), None where
    #: the volume gives none
    slice_thickness_mm: float | None = None

    @property
    def n_needle_slices(self) -> int:
        return len(self.needle_slices)

    @property
    def centre_mm(self) -> FloatArray:
        return np.asarray(0.5 * (self.tip_mm + self.root_mm), dtype=np.float64)
