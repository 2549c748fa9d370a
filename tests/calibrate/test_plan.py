"""The sweep planner, against the real sweep fit on simulated sweeps and its invariants."""

from __future__ import annotations

import math

import numpy as np
import pytest

from needlect.calibrate import fit_sweep
from needlect.calibrate.plan import (
    detector_z_sd_mm,
    plan_sweep,
    smallest_sweep,
)
from needlect.errors import InvalidInputError

THETA = -10.08


def _simulated(n: int, step: float, sd: float, trials: int, seed: int) -> tuple[float, float]:
    """The real fit on sweeps with normal z noise: θ_r's error SD and the mean half-width."""
    rng = np.random.default_rng(seed)
    y = step * np.arange(n)
    z = -math.sin(math.radians(THETA)) * y
    errs, halves = [], []
    for _ in range(trials):
        f = fit_sweep(y, z + rng.normal(0.0, sd, n))
        errs.append(f.theta_r_deg - THETA)
        halves.append(0.5 * (f.theta_r_ci95_deg[1] - f.theta_r_ci95_deg[0]))
    return float(np.std(errs)), float(np.mean(halves))


@pytest.mark.parametrize(("n", "step"), [(11, 20.0), (6, 20.0), (21, 10.0)])
def test_plan_matches_the_real_fit(n: int, step: float) -> None:
    sd = 0.03
    err_sd, mean_half = _simulated(n, step, sd, 800, seed=n)
    p = plan_sweep(n_scans=n, step_mm=step, z_sd_mm=sd, harmonics=0)
    # 800 sweeps: the error's SD to 2.5 %, the mean half-width to 1.5 %
    assert p.theta_r_se_deg == pytest.approx(err_sd, rel=0.08)
    assert p.half_width_95_deg == pytest.approx(mean_half, rel=0.05)
    assert p.error_95_deg == pytest.approx(1.96 * err_sd, rel=0.08)


def test_interval_shrinks_as_one_over_sqrt_n_over_a_fixed_range() -> None:
    # over the same 200 mm, four times the scans give half the standard error (for large n,
    # Σ (y − ȳ)² = range² n (n + 1) / (12 (n − 1)) → n range² / 12)
    a = plan_sweep(n_scans=101, step_mm=2.0, z_sd_mm=0.02, harmonics=0)
    b = plan_sweep(n_scans=401, step_mm=0.5, z_sd_mm=0.02, harmonics=0)
    assert a.theta_r_se_deg / b.theta_r_se_deg == pytest.approx(2.0, rel=0.015)
    # and the same scans at twice the step halve it
    c = plan_sweep(n_scans=11, step_mm=20.0, z_sd_mm=0.02)
    d = plan_sweep(n_scans=11, step_mm=40.0, z_sd_mm=0.02)
    assert c.theta_r_se_deg / d.theta_r_se_deg == pytest.approx(2.0, rel=1e-9)


def test_tip_error_is_the_half_width_times_the_lever_arm() -> None:
    p = plan_sweep(n_scans=11, thickness_mm=2.5, noise_hu=20.0, lever_arm_mm=224.0)
    assert p.tip_error_95_mm == pytest.approx(math.radians(p.half_width_95_deg) * 224.0)
    far = plan_sweep(n_scans=11, thickness_mm=2.5, noise_hu=20.0, lever_arm_mm=448.0)
    assert far.tip_error_95_mm == pytest.approx(2 * p.tip_error_95_mm)


def test_smallest_sweep_is_the_smallest() -> None:
    want = 0.02
    p = smallest_sweep(half_width_95_deg=want, z_sd_mm=0.03)
    assert p.half_width_95_deg <= want
    fewer = plan_sweep(n_scans=p.n_scans - 1, z_sd_mm=0.03)
    assert fewer.half_width_95_deg > want
    # the range for a given number of scans
    r = smallest_sweep(half_width_95_deg=want, z_sd_mm=0.03, n_scans=8)
    assert r.half_width_95_deg <= want
    assert plan_sweep(n_scans=8, step_mm=r.step_mm - 0.1, z_sd_mm=0.03).half_width_95_deg > want
    # a tip error at a lever arm is a half-width
    t = smallest_sweep(tip_error_95_mm=0.1, lever_arm_mm=300.0, thickness_mm=5.0)
    assert t.tip_error_95_mm is not None and t.tip_error_95_mm <= 0.1
    with pytest.raises(InvalidInputError):
        smallest_sweep(half_width_95_deg=1e-6, z_sd_mm=0.03, max_scans=20)


def test_detector_model_is_bounded_to_what_was_measured() -> None:
    assert detector_z_sd_mm(2.5, 2.5, 0.8, 40.0) > detector_z_sd_mm(2.5, 2.5, 0.8, 10.0)
    assert 0.005 < detector_z_sd_mm(1.0, 1.0, 0.8, 20.0) < 0.05
    for bad in ((2.5, 5.0, 0.8, 20.0), (0.5, 0.5, 0.8, 20.0), (8.0, 8.0, 0.8, 20.0)):
        with pytest.raises(InvalidInputError):
            detector_z_sd_mm(*bad)
    with pytest.raises(InvalidInputError):
        plan_sweep(n_scans=3, z_sd_mm=0.02, harmonics=1)
    with pytest.raises(InvalidInputError):
        plan_sweep(n_scans=11)
