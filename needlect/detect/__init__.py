"""Needle detection on a :class:`~needlect.volume.CTVolume` (pure functions, no I/O).

:func:`measure_needle` finds the needle in one scan and measures it
(:class:`NeedleMeasurement`); :class:`DetectorSettings` switches its optional rules.  The steps,
and the modules that hold them:

1. candidates: a per-slice top-hat keeps thin structures, thresholded at levels taken from the
   data (:mod:`~needlect.detect.excess`) and grouped into components along lines
   (:mod:`~needlect.detect.candidates`);
2. choice by shape: the long, thin, metal component, completed along its axis
   (:mod:`~needlect.detect.choice`);
3. the sub-voxel axis: section centroids over a planar background in the measuring box, fitted
   by weighted lines (:mod:`~needlect.detect.box`, :mod:`~needlect.detect.tube`,
   :mod:`~needlect.detect.axis`, with :mod:`~needlect.detect.sampling` for the slice sampling's
   bias);
4. the ends: where the longitudinal profile falls to half (:mod:`~needlect.detect.ends`), and
   the whole extent followed along the axis (:mod:`~needlect.detect.extent`);
5. which end is the tip: the ideal direction, else the end deeper in the body;
6. the paper's slice rule and the needle's signal per slice (:mod:`~needlect.detect.slices`).

:mod:`~needlect.detect.measure` runs them for one scan, and
:mod:`~needlect.detect.scan_warnings` words what they leave in doubt;
:mod:`~needlect.detect.common` holds what they share.  The method, step by step, is described
in ``docs/method.md``.
"""

from needlect.detect.axis import saturation_level
from needlect.detect.candidates import Candidate, complete_needle, find_candidates
from needlect.detect.choice import binned_2x2, choose_needle, find_needle_near_binned
from needlect.detect.excess import Bright, thin_structure_excess, threshold_levels
from needlect.detect.measure import measure_needle
from needlect.detect.measurement import NeedleMeasurement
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
