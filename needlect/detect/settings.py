"""The detector's switches: the choices of method that :func:`needlect.detect.measure_needle`
can be asked to make otherwise, to compare a rule with its absence.  Numeric tuning constants
stay beside the code that uses them.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class DetectorSettings:
    """Which of the detector's optional rules apply; the defaults are the detector's method.

    ``edge_ends``: the background under a needle's end is taken from the straight tissue edge
    that crosses it, where one does (:func:`needlect.detect.ends.edge_corrected_end_weights`;
    off: the top-hat's background).  ``ssp_model``: on gapped thick stacks the needle's depth
    across the slices comes from a model of the slice profile
    (:func:`needlect.detect.sampling.gapped_slice_planes`; off: the sections' centroids
    everywhere).  ``binned_search``: the needle is first looked for on the 2x2-binned volume
    and then in the block around it (:func:`needlect.detect.find_needle_near_binned`; off: the
    whole volume is searched at full resolution, the reference the binned search matches).
    ``clip_ends``: on a clipped scan each end is moved back by the shift the clip gives it
    (:mod:`needlect.detect.clipped_ends`; off: the ends of the clipped profile).
    """

    edge_ends: bool = True
    ssp_model: bool = True
    binned_search: bool = True
    clip_ends: bool = True


#: the detector's method
DEFAULT_SETTINGS = DetectorSettings()
