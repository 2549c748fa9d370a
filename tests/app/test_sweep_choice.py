"""An offset sweep's needle hangs straight down the robot's vertical (θ_r turns about it), so
of two needle-like objects the one within ``SWEEP_IDEAL_WITHIN_DEG`` of it is the needle: a
wire 9° off that stands out more than the needle in one scan is passed over there.  Measured
alone, with the 15° a verification posture needs, the same scan takes the wire."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from needlect.app.pipeline import SWEEP_IDEAL_WITHIN_DEG, calibrate_study
from needlect.detect import measure_needle
from needlect.io.pixels import load_volume
from needlect.synth.solids import wire_rods
from needlect.synth.study import StudyWriteOptions, write_study
from needlect.synth.sweep import offset_sweep_plan

WIRE_DEG = 9.0
WIRE_BESIDE_MM = 25.0


@pytest.fixture(scope="module")
def wired_sweep(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, np.ndarray]:
    """The small sweep with a wire of the needle's own diameter and metal, 9° off vertical in
    the image plane, 19-31 mm beside the middle scan's needle in its slices (the wire stays
    where it is while the robot moves the needle)."""
    plan = offset_sweep_plan(
        -10.08, rows=128, cols=128, pixel_mm=1.8, n_slices=10, y_w_mm=(0, 50, 100, 150, 200)
    )
    needle = plan.scans[2].needles[0]
    a = math.radians(WIRE_DEG)
    along = np.array([math.sin(a), math.cos(a), 0.0])
    mid = needle.midpoint_mm + np.array([WIRE_BESIDE_MM, 0.0, 0.0])
    half = 0.42 * needle.length_mm
    wire = wire_rods(np.stack([mid - half * along, mid + half * along]), needle.diameter_mm)
    plan = replace(plan, clutter=replace(plan.clutter, solids=plan.clutter.solids + wire))
    root = tmp_path_factory.mktemp("wired") / "study"
    write_study(plan, root, StudyWriteOptions(seed=0))
    return root, np.asarray(needle.tip)


def test_alone_with_the_wide_limit_the_scan_takes_the_wire(
    wired_sweep: tuple[Path, np.ndarray],
) -> None:
    """The case: the wire lies in the slices and stands out more than the needle."""
    root, tip = wired_sweep
    m = measure_needle(load_volume(root / "scan_02"), np.array([0.0, 1.0, 0.0]))
    assert float(np.linalg.norm(m.tip_mm - tip)) > 10.0


def test_the_sweep_takes_the_needle_and_says_what_it_passed_over(
    wired_sweep: tuple[Path, np.ndarray],
) -> None:
    root, tip = wired_sweep
    assert WIRE_DEG > SWEEP_IDEAL_WITHIN_DEG  # the wire lies beyond where the needle points
    result = calibrate_study(root)
    m = result.scans[2].measurement
    assert m is not None
    assert float(np.linalg.norm(m.tip_mm - tip)) < 1.0
    assert any("9° off" in w for w in m.warnings), m.warnings
    assert result.fit is not None and abs(result.fit.theta_r_deg + 10.08) < 0.1
