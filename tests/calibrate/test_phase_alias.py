"""A sweep whose slice phases follow its line: the bound on θ_r and its warning."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from needlect.calibrate import (
    PHASE_ALIAS_WARN_DEG,
    fit_sweep,
    phase_alias_bound_deg,
    phase_bias_amplitude_mm,
)

THETA_DEG = -10.08
SPACING = 1.0
Z0 = 0.21  # the first slice plane


def sampled_gaussian_centroid(z_true: float, fwhm: float, spacing: float = SPACING) -> float:
    """The centroid of a Gaussian slice profile sampled at the slice planes: computed directly,
    an independent truth for the bias the formula gives."""
    sigma = fwhm / (2.0 * math.sqrt(2.0 * math.log(2.0)))
    k = np.arange(math.floor((z_true - Z0) / spacing) - 8, math.floor((z_true - Z0) / spacing) + 9)
    planes = Z0 + k * spacing
    w = np.exp(-0.5 * ((planes - z_true) / sigma) ** 2)
    return float(np.sum(w * planes) / np.sum(w))


def sweep(step_mm: float, n: int = 11) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A sweep's y_W, true z and measured z: the sampled centroid plus 2 µm of noise (without
    any, a harmonic fits the bias exactly however alike the phases are)."""
    y = np.arange(n) * step_mm
    z_true = 800.0 - math.sin(math.radians(THETA_DEG)) * y
    z_meas = np.array([sampled_gaussian_centroid(z, SPACING) for z in z_true])
    return y, z_true, z_meas + np.random.default_rng(0).normal(0.0, 0.002, n)


def test_amplitude_is_the_sampled_gaussians_bias() -> None:
    # at a quarter of a spacing the first harmonic is at its peak
    for fwhm in (1.0, 1.3):
        bias = sampled_gaussian_centroid(Z0 + 0.25, fwhm) - (Z0 + 0.25)
        assert abs(bias) == pytest.approx(phase_bias_amplitude_mm(SPACING, fwhm), rel=0.05)


def test_phases_that_follow_the_line_are_bounded_and_warned_of() -> None:
    # 6 mm steps at θ_r = -10.08°: z steps of 1.05 mm on 1 mm slices, the phases creep
    y, _, z = sweep(6.0)
    grids = [(Z0, SPACING)] * len(y)
    fit = fit_sweep(y, z, slice_grids=grids)
    error = abs(fit.theta_r_deg - THETA_DEG)
    assert not fit.phase_corrected
    assert fit.phase_alias_bound_deg is not None
    # the bias a sampled Gaussian gives moves θ_r well beyond its interval, and within the bound
    assert error > 0.05
    assert not fit.theta_r_ci95_deg[0] <= THETA_DEG <= fit.theta_r_ci95_deg[1]
    assert error <= 1.05 * fit.phase_alias_bound_deg <= 1.5 * error
    (text,) = fit.warnings
    assert "slice phases follow its line" in text
    # the step it suggests makes the z step 1.5 spacings
    found = re.search(r"y_W steps of ([0-9.]+) mm", text)
    assert found is not None
    step = float(found.group(1))
    assert abs(math.sin(math.radians(THETA_DEG))) * step == pytest.approx(1.5 * SPACING, abs=0.05)
    y2, _, z2 = sweep(step)
    fit2 = fit_sweep(y2, z2, slice_grids=[(Z0, SPACING)] * len(y2))
    # there the fit corrects the bias, or it stays out of the slope
    assert fit2.phase_corrected or (fit2.phase_alias_bound_deg or 0.0) < PHASE_ALIAS_WARN_DEG
    assert abs(fit2.theta_r_deg - THETA_DEG) < 0.1 * error
    assert fit2.warnings == ()


def test_the_papers_plan_is_not_warned_of() -> None:
    # 20 mm steps: z steps of 3.5 spacings, the phases alternate and the bias leaves the slope
    y, _, z = sweep(20.0)
    fit = fit_sweep(y, z, slice_grids=[(Z0, SPACING)] * len(y))
    assert fit.warnings == ()
    assert abs(fit.theta_r_deg - THETA_DEG) < PHASE_ALIAS_WARN_DEG


def test_no_bound_without_one_regular_grid() -> None:
    y, _, z = sweep(6.0)
    grids: list[tuple[float, float] | None] = [(Z0, SPACING)] * len(y)
    grids[3] = None
    used = np.ones(len(y), dtype=bool)
    assert phase_alias_bound_deg(y, grids, used, 0.175, 800.0) is None
    uneven = [(Z0, SPACING)] * (len(y) - 1) + [(Z0, 1.25)]
    assert phase_alias_bound_deg(y, uneven, used, 0.175, 800.0) is None
    assert fit_sweep(y, z).phase_alias_bound_deg is None
