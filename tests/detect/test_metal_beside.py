"""Other metal beside the needle (a surgical clip, a cerclage wire) is neither the needle nor
its background: the tube the axis and the ends are fitted in leaves it out, and so does the
shell that gives each section's background (:func:`needlect.detect.tube.other_metal`)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from needlect.detect import measure_needle
from needlect.detect.box import METAL_HU, MeasuringBox
from needlect.detect.tube import OTHER_METAL_MARGIN_MM, other_metal
from needlect.synth.random_interfaces import random_interface_phantom
from needlect.synth.render import RenderOptions, render_volume
from needlect.synth.sweep import offset_sweep_plan
from needlect.synth.sweep_interfaces import SweepInterfaces

#: the names of the metal solids an interface sweep places beside the needle
METAL_NAMES = ("stent", "clip")


@pytest.mark.parametrize(
    ("seed", "index", "tip_mm"),
    [
        # a clip 3 mm beside the needle, parallel to it and past its tip: in the tube, 1.6 mm
        (7, 31, 0.4),
        # three clips 5-6 mm beside the tip, in the shell: 0.58 mm
        (2024, 72, 0.2),
        # a cerclage wire and clips: in the tube, 1.15 mm, and 1.1 mm long
        (2024, 95, 0.5),
        # a cerclage wire 3.8 mm beside the needle: left out of the shell but not of the tube,
        # it carries the tip 13 mm along it
        (11, 18, 0.3),
    ],
)
def test_random_interface_phantoms_with_metal_beside_the_needle(
    seed: int, index: int, tip_mm: float
) -> None:
    """Phantoms of ``benchmarks/accuracy.py --random-interfaces`` whose needle came out long and
    pulled towards other metal beside it: its signal in the tube pulled the section centroids
    and carried the tip along it; in the shell it raised the background on one side."""
    p = random_interface_phantom(index, seed)
    vol = render_volume(p.geometry, p.needle, p.clutter, p.options)
    m = measure_needle(
        vol, ideal_direction=p.needle.direction, needle_diameter_mm=p.needle.diameter_mm
    )
    assert float(np.linalg.norm(m.tip_mm - p.needle.tip)) < tip_mm, m.warnings
    assert abs(m.length_mm - p.needle.length_mm) < 1.0


def _box(hu: np.ndarray, pixel_mm: float = 1.0) -> MeasuringBox:
    """A box over the whole of ``hu`` (slice, row, col), row ``r`` at ``y = r * pixel_mm``."""
    k, r, c = np.meshgrid(*(np.arange(n) for n in hu.shape), indexing="ij")
    voxels = np.stack([k, r, c], axis=-1).reshape(-1, 3)
    points = np.stack([c * pixel_mm, r * pixel_mm, k * 2.0], axis=-1).reshape(-1, 3)
    return MeasuringBox(
        points.astype(float),
        hu.reshape(-1).astype(float),
        np.zeros(hu.size),
        voxels.astype(np.int64),
        np.zeros(3, dtype=np.int64),
        np.array(hu.shape, dtype=np.int64) - 1,
    )


def test_other_metal_is_what_lies_beyond_the_needle_s_reach_and_its_rim() -> None:
    """A needle along the rows' axis at row 10 and a wire at row 14 (4 mm across): the wire and
    its rim (rows 13-15) are other metal; the needle, the needle's own bright rim (rows 9-11)
    and the tissue between are not."""
    hu = np.full((3, 21, 30), 40.0)
    hu[:, 9:12, :] = 1500.0  # the needle's blurred rim
    hu[:, 10, :] = 3071.0  # its clipped core
    hu[:, 13:16, 5:25] = 1200.0  # the wire's rim
    hu[:, 14, 5:25] = 3071.0  # its core
    box = _box(hu)
    at = np.arange(hu.size)
    v = box.points_mm[:, 1] - 10.0  # mm across the needle in the image plane
    other = other_metal(box, at, v, 1.0, 0.45).reshape(hu.shape)
    rows = np.flatnonzero(other.any(axis=(0, 2)))
    assert rows.tolist() == [13, 14, 15]
    assert not other[:, :, :4].any() and not other[:, :, 26:].any()  # only along the wire
    assert METAL_HU < 3071.0


def test_the_needle_s_own_metal_a_little_off_a_straight_axis_is_its_own() -> None:
    """A bent needle's metal lies up to a millimetre off its straight axis: it is not other
    metal, for the margin (OTHER_METAL_MARGIN_MM) takes it in."""
    hu = np.full((1, 21, 30), 40.0)
    offsets = np.round(np.linspace(-1.0, 1.0, 30) ** 2 * OTHER_METAL_MARGIN_MM).astype(int)
    for col, off in enumerate(offsets):
        hu[0, 10 + off, col] = 3071.0
    box = _box(hu)
    v = box.points_mm[:, 1] - 10.0
    assert not other_metal(box, np.arange(hu.size), v, 1.0, 0.45).any()


@pytest.mark.parametrize("k", [0, 2, 7])
def test_a_stent_and_clips_beside_the_needle_leave_its_depth(k: int) -> None:
    """Scans of the interface sweep with a stent's mesh and 12 clips (1 mm slices, clipped):
    the needle's depth with the metal in the scan is its depth without it, to within the
    noise.  With the stent's struts in the needle's tube, scan 2's came out 0.16 mm off."""
    plan = offset_sweep_plan(
        4.0,
        rows=256,
        cols=256,
        pixel_mm=1.0,
        thickness_mm=1.0,
        spacing_mm=1.0,
        n_slices=24,
        seed=752,
        interfaces=SweepInterfaces(skin_entry=True, stent=True, clips=12),
    )
    scan = plan.scans[k]
    needle = scan.needles[0]
    metal_free = replace(
        plan.clutter, solids=tuple(s for s in plan.clutter.solids if s.name not in METAL_NAMES)
    )
    options = RenderOptions(noise_hu=20.0, clip="12bit", seed=75200 + k)
    down = np.array([0.0, 1.0, 0.0])
    z = [
        measure_needle(render_volume(scan.geometry, needle, clutter, options), down).z_ct_mm
        for clutter in (plan.clutter, metal_free)
    ]
    assert len(metal_free.solids) < len(plan.clutter.solids)
    assert abs(z[0] - z[1]) < 0.05
