"""Step 6 of :mod:`needlect.detect`: the paper's slice rule (§V.A, Fig. 11), and the needle's
signal per slice that the sweep's slice-profile fit uses on gapped thick stacks.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from needlect.detect.axis import AxisFit
from needlect.detect.box import MeasuringBox
from needlect.detect.candidates import Candidate
from needlect.detect.common import FloatArray
from needlect.volume import CTVolume


class SliceSignal(NamedTuple):
    """The needle's signal in one slice (:func:`needle_slice_signals`)."""

    z_mm: float  # the slice plane's z
    signal_hu_mm: float  # per mm of the needle's length: summed excess times the pixel area
    clipped: bool  # a voxel of it is clipped: the signal is only a lower bound


def slice_rule(
    volume: CTVolume, cand: Candidate, direction: FloatArray, box: MeasuringBox, weights: FloatArray
) -> tuple[int, tuple[int, ...], tuple[float, ...], tuple[float, ...]]:
    """The paper's slice rule (§V.A, Fig. 11); returns the chosen slice, the needle slices, and
    per needle slice its brightness (summed HU above background) and needle-part length (mm).

    Brightness is the needle's integrated signal in the slice, not its maximum: a clipped scanner
    saturates the needle's core at 3071 HU in several slices, and the maximum can no longer tell
    them apart.
    """
    slices = np.unique(cand.voxels[:, 0])
    signal = np.bincount(
        box.voxels[:, 0], weights=np.clip(weights, 0.0, None), minlength=volume.n_slices
    )
    pix = float(min(volume.pixel_spacing_mm))
    brightness: list[float] = []
    lengths: list[float] = []
    for s in slices:
        sel = cand.voxels[:, 0] == s
        brightness.append(float(signal[s]))
        t = cand.points_mm[sel] @ direction
        lengths.append(float(t.max() - t.min()) + pix)
    order = np.argsort(brightness)[::-1]
    if len(slices) % 2 == 1:
        chosen = int(order[0])
    else:
        a, b = int(order[0]), int(order[1])
        chosen = b if lengths[b] > lengths[a] + pix else a
    return int(slices[chosen]), tuple(int(s) for s in slices), tuple(brightness), tuple(lengths)


#: the part of the needle's length (its middle) whose signal :func:`needle_slice_signals` sums
SIGNAL_MIDDLE = 0.8


def needle_slice_signals(
    volume: CTVolume, box: MeasuringBox, fit: AxisFit, clip_top_hu: float | None = None
) -> tuple[SliceSignal, ...]:
    """The needle's signal in every slice its tube reaches: the weights (excess above the
    section's background) of the tube's voxels in that slice over the middle ``SIGNAL_MIDDLE`` of
    its length, times the pixel area, per mm of that length (HU mm), with the slice plane's z.
    A slice where one of those voxels is clipped (at ``clip_top_hu``), or has its weight capped
    by the axis fit (``fit.weight_cap``), is marked ``clipped``: its signal is only a lower
    bound (a 1.65 mm needle at a 5 mm slice's centre peaks above 3071 HU).

    For a needle that lies along the slices of an axial stack these are samples of the slice
    profile at the needle's depth, ``A P(z_needle - z_slice)``: what the sweep fit models on
    gapped thick stacks (:func:`needlect.calibrate.slice_profile_fit`), where one scan's
    centroid cannot place a needle seen in one slice only.  The ends are left out: there the
    signal falls along the needle, not across the slices.
    """
    length = fit.t_hi - fit.t_lo
    margin = 0.5 * (1.0 - SIGNAL_MIDDLE) * length
    t = (box.points_mm - fit.point) @ fit.direction
    middle = (t >= fit.t_lo + margin) & (t <= fit.t_hi - margin) & (fit.weights != 0.0)
    if not middle.any() or length <= 0:
        return ()
    k = box.voxels[middle, 0]
    k0 = int(k.min())
    sums = np.bincount(k - k0, weights=fit.weights[middle])
    sr, sc = volume.pixel_spacing_mm
    per_mm = sums * (sr * sc) / (SIGNAL_MIDDLE * length)
    clipped = np.zeros(len(sums), dtype=bool)
    if clip_top_hu is not None:
        at_top = box.hu[middle] >= clip_top_hu - 0.5
        if fit.weight_cap is not None:
            at_top |= fit.weights[middle] >= fit.weight_cap - 1.0
        clipped[np.unique(k[at_top] - k0)] = True
    z_planes = volume.slice_origins_mm[k0 : k0 + len(sums), 2]
    return tuple(
        SliceSignal(float(z), float(s), bool(c))
        for z, s, c in zip(z_planes, per_mm, clipped, strict=True)
    )


def slice_plane_z(volume: CTVolume, index: int, point: FloatArray) -> float:
    """LPS z of ``point`` moved along the slice normal onto the centre plane of slice ``index``.

    For an axial stack this is the slice's z position; for a tilted stack it is the z of the
    chosen slice plane at the needle.
    """
    normal = volume.slice_normal
    offset = float((volume.slice_origins_mm[index] - point) @ normal)
    return float((point + offset * normal)[2])
