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
   across them comes from the voxels near the axis only (:func:`near_axis_window`): its
   sampling bias is the same in every section there, and the far voxels only add noise.  On
   gapped 5 mm stacks a needle that rises through part of a spacing has its depth along the line
   fitted through a Gaussian model of the slice profile instead (:func:`profile_line`: there
   the centroid exaggerates the rise up to twice).  Along the slice
   normal this centroid is the first moment of the needle's sampled slice-sensitivity profile:
   exact for any symmetric profile up to the sampling error, an odd periodic function of the
   needle's phase between two slice planes (it vanishes for triangular profiles at contiguous
   spacing and for overlapping slices; for a Gaussian at contiguous spacing it reaches 0.005 mm
   on 1 mm slices, 0.13 mm on 2.5 mm ones and 0.3 mm on 5 mm ones), whatever its shape.  On a
   needle that crosses slice planes that bias changes along it and would tilt the line, so on
   evenly spaced stacks the line across the slices is fitted together with the bias's first
   harmonic where the data can tell the two apart (:func:`phase_corrected_line`).  Clipping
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
   between its two nearest nodes (:func:`end_profile`), at the place along the axis where the
   voxel sees the needle (:func:`seen_along`): a voxel is narrow in the image plane and long
   along the slice normal, so off the axis it sees a needle that crosses the slices obliquely
   further along than it lies.  Each end is refined to the steepest fall near that crossing (a
   streak continuing the needle moves the half-maximum, not the fall) that leads from the
   needle (the three nodes inside averaging ``END_LEVEL_INSIDE`` of the plateau or more) to
   what lies beyond (the three outside below ``END_LEVEL``): the needle's own signal
   oscillates along it on sheared or coarsely sampled stacks, and those falls are not ends.
   Only nodes centred on the needle's own path in the image plane count
   (:func:`off_axis_nodes`): a bright ridge beside the needle's line beyond its tip is not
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

The steps live in the package's modules: :mod:`~needlect.detect.candidates` (1 and 2),
:mod:`~needlect.detect.box` (the block of voxels the axis is fitted in),
:mod:`~needlect.detect.axis` with :mod:`~needlect.detect.sampling` (3),
:mod:`~needlect.detect.ends` (4, and the surroundings of 5), :mod:`~needlect.detect.slices` (6)
and :mod:`~needlect.detect.measure`, which runs them for one scan; :mod:`~needlect.detect.common`
holds what they share.
"""

from needlect.detect.axis import saturation_level
from needlect.detect.candidates import (
    Bright,
    Candidate,
    binned_2x2,
    choose_needle,
    complete_needle,
    find_candidates,
    find_needle_near_binned,
    thin_structure_excess,
    threshold_levels,
)
from needlect.detect.measure import NeedleMeasurement, measure_needle
from needlect.detect.settings import DetectorSettings
from needlect.detect.slices import SliceSignal, needle_slice_signals

__all__ = [
    "Bright",
    "Candidate",
    "DetectorSettings",
    "NeedleMeasurement",
    "SliceSignal",
    "binned_2x2",
    "choose_needle",
    "complete_needle",
    "find_candidates",
    "find_needle_near_binned",
    "measure_needle",
    "needle_slice_signals",
    "saturation_level",
    "thin_structure_excess",
    "threshold_levels",
]
