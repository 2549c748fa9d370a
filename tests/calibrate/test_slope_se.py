"""The slope's standard error of a sweep fitted with slice-phase harmonics: that of the whole
design (line and sines), checked against an independent OLS and by coverage."""

from __future__ import annotations

import math

import numpy as np
import pytest

from needlect.calibrate import fit_sweep

Y_W = np.arange(0.0, 201.0, 20.0)  # the paper's protocol: 0..200 mm in 20 mm steps
THETA_R_DEG = -10.08


def _correlated_sweep(seed: int):
    """A sweep whose slice phases climb with y_W (from -0.2 to 0.2 of a 5 mm spacing), so that
    the first harmonic's column follows y_W closely, with a 0.3 mm first-harmonic bias."""
    rng = np.random.default_rng(seed)
    spacing = 5.0
    z_true = -math.sin(math.radians(THETA_R_DEG)) * Y_W + 3.0
    phase = np.linspace(-0.2, 0.2, Y_W.size) + rng.uniform(-0.02, 0.02, Y_W.size)
    z = z_true + 0.3 * np.sin(2 * np.pi * phase) + rng.normal(0.0, 0.02, Y_W.size)
    grids = [(float(zt - ph * spacing), spacing) for zt, ph in zip(z_true, phase, strict=True)]
    return z, grids, spacing


def test_slope_se_is_that_of_the_whole_design() -> None:
    z, grids, spacing = _correlated_sweep(seed=3)
    fit = fit_sweep(Y_W, z, slice_grids=grids)
    assert len(fit.phase_harmonics_mm) == 2
    # the fit's design, rebuilt from the phases of the z it fitted: 1, y, sin 2πφ, sin 4πφ
    z0 = np.array([g[0] for g in grids])
    phase = np.mod((np.array(fit.z_fit_mm) - z0) / spacing, 1.0)
    sines = np.column_stack([np.sin(2 * np.pi * m * phase) for m in (1, 2)])
    design = np.column_stack([np.ones_like(Y_W), Y_W, sines])
    coef, rss, rank, _ = np.linalg.lstsq(design, z, rcond=None)
    assert rank == 4
    assert fit.slope == pytest.approx(coef[1], rel=1e-9)
    s2 = float(rss[0]) / (Y_W.size - 4)
    # Frisch-Waugh: se(a) = s / |the part of y the other columns do not explain|
    others = np.column_stack([np.ones_like(Y_W), sines])
    y_part = Y_W - others @ np.linalg.lstsq(others, Y_W, rcond=None)[0]
    expected = math.sqrt(s2 / float(y_part @ y_part))
    assert fit.slope_se == pytest.approx(expected, rel=1e-6)
    # the sines follow y here: the line's own sqrt(s² / Σ (y − ȳ)²) is far too small
    line_only = math.sqrt(s2 / float(np.sum((Y_W - Y_W.mean()) ** 2)))
    assert expected > 3.0 * line_only
    # θ_r's interval: t(0.975, n − 4 = 7) = 2.3646 of those, through eq. 18's derivative
    lo, hi = fit.theta_r_ci95_deg
    half = math.degrees(2.364624252 * expected / math.sqrt(1.0 - fit.slope**2))
    assert 0.5 * (hi - lo) == pytest.approx(half, rel=1e-3)


def test_interval_covers_theta_r_with_detector_like_slice_phase_bias() -> None:
    # benchmarks/prediction.py's sweeps: random slice phases, the slice-phase harmonics (mm) a
    # calibration with the detector fitted at 2.5 and 5 mm slices, the detector's z noise there
    settings = {2.5: ((-0.124, -0.011), 0.0255), 5.0: ((-0.299, 0.014), 0.0223)}
    a = -math.sin(math.radians(THETA_R_DEG))
    trials = hits = 0
    for thickness, ((b1, b2), sd) in settings.items():
        rng = np.random.default_rng([7, int(10 * thickness)])
        for _ in range(300):
            phase = rng.uniform(0.0, 1.0, Y_W.size)
            z_true = a * Y_W
            bias = b1 * np.sin(2 * np.pi * phase) + b2 * np.sin(4 * np.pi * phase)
            z = z_true + bias + rng.normal(0.0, sd, Y_W.size)
            grids = [
                (float(zt - ph * thickness), thickness)
                for zt, ph in zip(z_true, phase, strict=True)
            ]
            lo, hi = fit_sweep(Y_W, z, slice_grids=grids).theta_r_ci95_deg
            trials += 1
            hits += lo <= THETA_R_DEG <= hi
    # 95 % within two binomial standard errors (1.8 points at 600 sweeps); the line's own
    # standard error, which leaves out that the sines correlate with y_W, covered 92.7 % here
    band = 2.0 * math.sqrt(0.05 * 0.95 / trials)
    assert abs(hits / trials - 0.95) <= band, f"covered {hits}/{trials}"
