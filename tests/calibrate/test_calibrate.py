"""The sweep fit (eqs. 17-18), its interval and outlier check, and eq. 24."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from needlect.calibrate import (
    GRID_PHASE_MAX_RESULTANT,
    angle_error_deg,
    fit_sweep,
    motion_check,
    sweep_direction,
)
from needlect.errors import FitError

Y_W = np.arange(0.0, 201.0, 20.0)  # the paper's protocol: 0..200 mm in 20 mm steps


def test_paper_slope_gives_paper_angle() -> None:
    # §V.A: z_CT = 0.175 y_W  ->  θ_r = -10.08°
    fit = fit_sweep(Y_W, 0.175 * Y_W)
    assert fit.theta_r_deg == pytest.approx(-10.08, abs=0.005)
    assert fit.slope == pytest.approx(0.175)
    assert fit.r2 == pytest.approx(1.0)
    assert fit.residual_rms_mm == pytest.approx(0.0, abs=1e-9)


@given(theta=st.floats(-30.0, 30.0), b=st.floats(-500.0, 500.0))
def test_exact_line_recovers_theta(theta: float, b: float) -> None:
    z = -math.sin(math.radians(theta)) * Y_W + b
    fit = fit_sweep(Y_W, z)
    assert fit.theta_r_deg == pytest.approx(theta, abs=1e-7)
    assert fit.intercept_mm == pytest.approx(b, abs=1e-6)


def test_hand_computed_three_points() -> None:
    # y = 0, 10, 20 ; z = 0, 1, 3 -> slope = 0.15, intercept = -1/6 (hand computed)
    fit = fit_sweep([0, 10, 20], [0, 1, 3])
    assert fit.slope == pytest.approx(0.15)
    assert fit.intercept_mm == pytest.approx(-1.0 / 6.0)
    assert fit.residuals_mm == pytest.approx((1 / 6, -1 / 3, 1 / 6))
    # se(a) = sqrt(SSR/(n-2)/Sxx) = sqrt((1/6)/1/200)
    assert fit.slope_se == pytest.approx(math.sqrt((1 / 6) / 200))


def test_ci95_covers_truth_about_95_percent() -> None:
    rng = np.random.default_rng(1)
    theta = -10.08
    a = -math.sin(math.radians(theta))
    hits = 0
    trials = 400
    for _ in range(trials):
        z = a * Y_W + 12.0 + rng.normal(0.0, 0.3, Y_W.size)
        lo, hi = fit_sweep(Y_W, z).theta_r_ci95_deg
        assert lo <= hi
        hits += lo <= theta <= hi
    assert 0.91 <= hits / trials <= 0.985


def test_outlier_is_flagged_and_only_removed_when_asked() -> None:
    rng = np.random.default_rng(2)
    z = 0.1 * Y_W + rng.normal(0, 0.05, Y_W.size)
    z[4] += 3.0
    fit = fit_sweep(Y_W, z)
    assert fit.outliers == (4,)
    assert all(fit.used)
    refit = fit_sweep(Y_W, z, exclude_outliers=True)
    assert refit.used[4] is False and refit.n_used == 10
    assert abs(refit.slope - 0.1) < abs(fit.slope - 0.1)
    assert refit.residuals_mm[4] == pytest.approx(3.0, abs=0.3)


def test_small_scatter_is_not_an_outlier() -> None:
    rng = np.random.default_rng(3)
    z = 0.1 * Y_W + rng.normal(0, 0.01, Y_W.size)
    z[5] += 0.08  # statistically odd but far below min_outlier_mm
    assert fit_sweep(Y_W, z).outliers == ()


@pytest.mark.parametrize(
    ("y", "z", "match"),
    [
        ([0, 20], [0, 1], "at least 3"),
        ([20, 20, 20], [0, 1, 2], "same y_W"),
        ([0, 1, 2], [0, 2, 4], r"\|a\| >= 1"),
        ([0, 1, float("nan")], [0, 1, 2], "non-finite"),
    ],
)
def test_unfittable_sweeps_are_refused(y: list[float], z: list[float], match: str) -> None:
    with pytest.raises(FitError, match=match):
        fit_sweep(y, z)


def test_angle_error_eq24() -> None:
    ideal = [0.0, 1.0, 0.0]
    one_deg = [math.sin(math.radians(1.0)), math.cos(math.radians(1.0)), 0.0]
    assert angle_error_deg(one_deg, ideal) == pytest.approx(1.0, abs=1e-12)
    assert angle_error_deg(ideal, ideal) == pytest.approx(0.0, abs=1e-12)
    assert angle_error_deg([0, -1, 0], ideal) == pytest.approx(180.0)
    assert angle_error_deg([0, 0, 2], ideal) == pytest.approx(90.0)


@settings(max_examples=200)
@given(
    a=st.lists(st.floats(-1, 1), min_size=3, max_size=3),
    b=st.lists(st.floats(-1, 1), min_size=3, max_size=3),
)
def test_angle_error_matches_acos_of_dot(a: list[float], b: list[float]) -> None:
    va, vb = np.array(a), np.array(b)
    if np.linalg.norm(va) < 1e-3 or np.linalg.norm(vb) < 1e-3:
        return
    ua, ub = va / np.linalg.norm(va), vb / np.linalg.norm(vb)
    expected = math.degrees(math.acos(float(np.clip(ua @ ub, -1, 1))))
    assert angle_error_deg(va, vb) == pytest.approx(expected, abs=1e-5)


def _biased_sweep(theta_deg: float, spacing: float, coef: tuple[float, ...], seed: int):
    """A sweep whose z carries an odd periodic slice-phase bias, with random table starts."""
    rng = np.random.default_rng(seed)
    z_true = -math.sin(math.radians(theta_deg)) * Y_W + 5.0
    z0 = rng.uniform(-50.0, 50.0, Y_W.size)  # first slice plane of every scan
    phase = np.mod((z_true - z0) / spacing, 1.0)
    bias = sum(c * np.sin(2 * np.pi * (m + 1) * phase) for m, c in enumerate(coef))
    grids = [(float(a), spacing) for a in z0]
    return z_true, z_true + bias, grids


def test_slice_phase_bias_is_removed() -> None:
    # a sampling bias of 0.25 mm amplitude (what a Gaussian SSP at spacing = FWHM = 5 mm gives)
    z_true, z_meas, grids = _biased_sweep(-10.08, 5.0, (0.25, -0.04), seed=4)
    plain = fit_sweep(Y_W, z_meas)
    corrected = fit_sweep(Y_W, z_meas, slice_grids=grids)
    assert corrected.phase_harmonics_mm == pytest.approx((0.25, -0.04), abs=1e-6)
    assert corrected.theta_r_deg == pytest.approx(-10.08, abs=1e-6)
    assert abs(plain.theta_r_deg + 10.08) > 1e-3  # the bias does move the plain fit
    assert np.allclose(corrected.z_fit_mm, z_true, atol=1e-6)
    assert corrected.phase_correction.startswith("applied")


def test_slice_phase_correction_leaves_unbiased_data_alone() -> None:
    z_true, _, grids = _biased_sweep(4.0, 2.5, (), seed=5)
    fit = fit_sweep(Y_W, z_true, slice_grids=grids)
    assert fit.theta_r_deg == pytest.approx(4.0, abs=1e-9)
    assert all(abs(c) < 1e-9 for c in fit.phase_harmonics_mm)


def test_slice_phase_correction_is_not_applied_to_pure_noise() -> None:
    # noise only, no bias: the F test keeps the plain line (in most draws: p < 0.05 happens 5 %)
    rng = np.random.default_rng(11)
    applied = 0
    for _ in range(40):
        z_true, _, grids = _biased_sweep(-10.08, 2.5, (), seed=int(rng.integers(1 << 30)))
        fit = fit_sweep(Y_W, z_true + rng.normal(0, 0.05, Y_W.size), slice_grids=grids)
        applied += bool(fit.phase_harmonics_mm)
    assert applied <= 8


def test_slice_phase_correction_refuses_when_it_cannot_tell() -> None:
    z_true, z_meas, grids = _biased_sweep(-10.08, 5.0, (0.2,), seed=6)
    tilted = [*grids[:-1], None]
    assert fit_sweep(Y_W, z_meas, slice_grids=tilted).phase_correction.startswith("not applied")
    mixed = [*grids[:-1], (grids[-1][0], 2.5)]
    assert "spacings differ" in fit_sweep(Y_W, z_meas, slice_grids=mixed).phase_correction
    # every scan at the same phase: the sine term is a constant, indistinguishable from b
    same = [(float(z - 1.0), 5.0) for z in z_true]
    fit = fit_sweep(Y_W, z_meas, slice_grids=same)
    assert "too alike" in fit.phase_correction
    assert fit.phase_harmonics_mm == ()


# ----------------------------------------------------------------- the slice-profile sweep fit


def _profile_sweep(theta_deg: float, profile, spacing: float = 6.25, seed: int = 0, noise=0.0):
    """A gapped sweep's slice signals: the needle (at ``z = a y + 5``) sampled by each scan's
    slices through ``profile`` (random table starts), amplitude 5000 HU mm, and the signals'
    centroids as each scan's z (what a detector's centroid gives)."""
    rng = np.random.default_rng(seed)
    z_true = -math.sin(math.radians(theta_deg)) * Y_W + 5.0
    signals, z_centroid = [], []
    for z in z_true:
        first = z + rng.uniform(-30.0, -20.0)
        planes = first + spacing * np.arange(12)
        near = planes[np.abs(planes - z) < 2.2 * spacing]
        values = 5000.0 * profile(z - near) + rng.normal(0.0, noise, near.size)
        signals.append(
            tuple((p, v, False) for p, v in zip(near.tolist(), values.tolist(), strict=True))
        )
        z_centroid.append(float(np.sum(values * near) / np.sum(values)))
    return z_true, np.array(z_centroid), signals


def _gaussian(fwhm: float):
    return lambda x: np.exp(-4.0 * math.log(2.0) * (x / fwhm) ** 2)


def _triangle(fwhm: float):
    return lambda x: np.clip(1.0 - np.abs(x) / fwhm, 0.0, None)


def test_per_scan_lists_of_the_wrong_length_are_refused_whichever_correction_runs() -> None:
    """A slice grid or signal list per scan: a list of another length is a caller's error,
    also when the profile fit, which needs no grids, would have run."""
    _, z_c, signals = _profile_sweep(-10.08, _gaussian(5.3), seed=1)
    grids = [(0.0, 6.25)] * len(Y_W)
    assert fit_sweep(Y_W, z_c, slice_grids=grids, slice_signals=signals).slice_profile_fwhm_mm
    with pytest.raises(FitError, match=r"10 slice grids for 11 scans"):
        fit_sweep(Y_W, z_c, slice_grids=grids[:-1], slice_signals=signals)
    with pytest.raises(FitError, match=r"10 signal lists for 11 scans"):
        fit_sweep(Y_W, z_c, slice_grids=grids, slice_signals=signals[:-1])


def test_slice_profile_fit_recovers_the_line_of_a_gaussian_profile() -> None:
    z_true, z_c, signals = _profile_sweep(-10.08, _gaussian(5.3), seed=1)
    fit = fit_sweep(Y_W, z_c, slice_signals=signals)
    assert fit.slice_profile_fwhm_mm == pytest.approx(5.3, abs=1e-4)
    assert fit.theta_r_deg == pytest.approx(-10.08, abs=1e-5)
    assert np.allclose(fit.z_fit_mm, z_true, atol=1e-4)
    assert fit.phase_corrected and "slice-profile model" in fit.phase_correction
    # the centroids alone are far off: one slice sees the needle over part of every spacing
    assert np.max(np.abs(z_c - z_true)) > 0.5


def test_slice_profile_fit_on_a_triangular_profile() -> None:
    # the model's Gaussian shape is wrong here (a pure triangle, sharper at its apex than any
    # slice signal, which the needle's width rounds): over eight table-start draws the line is
    # within 0.035 degrees every time and covered by its interval, and on average three times
    # closer than the centroids' harmonics
    err_profile, err_harmonics = [], []
    for seed in range(8):
        _, z_c, signals = _profile_sweep(4.0, _triangle(5.2), seed=seed, noise=20.0)
        grids = [(sig[0][0], 6.25) for sig in signals]
        prof = fit_sweep(Y_W, z_c, slice_grids=grids, slice_signals=signals)
        harm = fit_sweep(Y_W, z_c, slice_grids=grids)
        assert prof.slice_profile_fwhm_mm is not None
        err_profile.append(prof.theta_r_deg - 4.0)
        err_harmonics.append(harm.theta_r_deg - 4.0)
        lo, hi = prof.theta_r_ci95_deg
        assert lo <= 4.0 <= hi
    assert max(np.abs(err_profile)) < 0.035
    rms_profile, rms_harmonics = (
        float(np.sqrt(np.mean(np.square(e)))) for e in (err_profile, err_harmonics)
    )
    assert rms_profile < 0.5 * rms_harmonics


def test_slice_profile_fit_takes_the_slices_in_any_order() -> None:
    # a stack whose normal points to -z (feet first, say) lists its slices downwards
    _, z_c, signals = _profile_sweep(-10.08, _gaussian(5.3), seed=1, noise=10.0)
    upwards = fit_sweep(Y_W, z_c, slice_signals=signals)
    downwards = fit_sweep(Y_W, z_c, slice_signals=[tuple(reversed(sig)) for sig in signals])
    assert downwards.slice_profile_fwhm_mm is not None
    assert downwards.theta_r_deg == pytest.approx(upwards.theta_r_deg, abs=1e-9)


def test_slice_profile_fit_needs_every_scan_and_six_of_them() -> None:
    _, z_c, signals = _profile_sweep(-10.08, _gaussian(5.3), seed=2)
    one_missing = [*signals[:-1], ()]
    fit = fit_sweep(Y_W, z_c, slice_signals=one_missing)
    assert fit.slice_profile_fwhm_mm is None and not fit.phase_corrected
    few = fit_sweep(Y_W[:5], z_c[:5], slice_signals=signals[:5])
    assert few.slice_profile_fwhm_mm is None
    with pytest.raises(FitError, match="signal lists"):
        fit_sweep(Y_W, z_c, slice_signals=signals[:-1])
    # a signal that is not a number: the harmonics' path, no exception
    broken = [*signals[:-1], ((signals[-1][0][0], float("nan"), False), *signals[-1][1:])]
    assert fit_sweep(Y_W, z_c, slice_signals=broken).slice_profile_fwhm_mm is None


def test_slice_profile_fit_flags_and_drops_a_bad_scan() -> None:
    _, z_c, signals = _profile_sweep(-10.08, _gaussian(5.3), seed=3, noise=5.0)
    # scan 4's signals say the needle is a slice's third deeper than it is
    shifted = tuple((p - 2.0, v, c) for p, v, c in signals[4])
    bad = [*signals[:4], shifted, *signals[5:]]
    flagged = fit_sweep(Y_W, z_c, slice_signals=bad)
    assert flagged.outliers == (4,)
    dropped = fit_sweep(Y_W, z_c, slice_signals=bad, exclude_outliers=True)
    assert dropped.used[4] is False and dropped.slice_profile_fwhm_mm is not None
    assert abs(dropped.theta_r_deg + 10.08) < abs(flagged.theta_r_deg + 10.08)
    assert abs(dropped.theta_r_deg + 10.08) < 0.005


def test_slice_profile_fit_takes_a_clipped_signal_as_a_lower_bound() -> None:
    # a scanner that clips: a slice close to the needle reads at most 3500 HU mm here
    z_true, z_c, signals = _profile_sweep(-10.08, _gaussian(5.3), seed=5)
    capped = [tuple((p, min(v, 3500.0), v > 3500.0) for p, v, _ in sig) for sig in signals]
    assert sum(c for sig in capped for _, _, c in sig) >= 4
    fit = fit_sweep(Y_W, z_c, slice_signals=capped)
    assert fit.theta_r_deg == pytest.approx(-10.08, abs=1e-4)
    assert np.allclose(fit.z_fit_mm, z_true, atol=0.01)
    # taken at their word, the capped signals pull the fit off
    as_exact = [tuple((p, v, False) for p, v, _ in sig) for sig in capped]
    naive = fit_sweep(Y_W, z_c, slice_signals=as_exact)
    assert np.max(np.abs(np.array(naive.z_fit_mm) - z_true)) > 0.1


def test_a_loosely_placed_scan_is_not_flagged_as_an_outlier() -> None:
    # a sharp triangular profile (the model's Gaussian tails are wrong) on 5 mm slices that clip
    # at 3000 HU mm: a scan seen in one clipped slice is placed only loosely (its standard error
    # twice the sweep's typical one), and its depth is 0.37 mm off the truth, beyond the sweep's
    # scatter but within three of its own errors
    from needlect.calibrate import slice_profile_fit, studentized_outliers

    z_true, z_c, signals = _profile_sweep(-5.0, _triangle(4.6), seed=18, noise=40.0, spacing=5.0)
    capped = [tuple((p, min(v, 3000.0), v > 3000.0) for p, v, _ in sig) for sig in signals]
    profile = slice_profile_fit(Y_W, z_c, capped, np.ones(Y_W.size, dtype=bool))
    assert profile is not None
    loose = studentized_outliers(Y_W, np.array(profile.z_mm), 0.2)
    assert loose == [1]
    assert abs(profile.z_mm[1] - z_true[1]) < 3.0 * profile.z_se_mm[1]
    assert profile.z_se_mm[1] > 2.0 * float(np.median(profile.z_se_mm))
    fit = fit_sweep(Y_W, z_c, slice_signals=capped)
    assert fit.outliers == ()
    assert abs(fit.theta_r_deg + 5.0) < 0.02


def _sweep_motion(theta_deg: float, scale: float, x_sign: float = -1.0, noise_mm: float = 0.02):
    """A sweep whose needle moves ``scale`` mm per mm of y_W, turned by θ_r (docs/frames.md:
    Δz_CT = −sin θ_r Δy_W, Δx_CT = −cos θ_r Δy_W), with seeded noise on z and x."""
    rng = np.random.default_rng(11)
    t = math.radians(theta_deg)
    z = -scale * math.sin(t) * Y_W + 4.0 + rng.normal(0.0, noise_mm, Y_W.size)
    x = x_sign * scale * math.cos(t) * Y_W - 30.0 + rng.normal(0.0, noise_mm, Y_W.size)
    fit = fit_sweep(Y_W, z)
    return fit, motion_check(Y_W, x, fit)


def test_motion_check_of_exact_steps() -> None:
    """Steps as commanded: the needle moves 1 mm per mm of y_W, both slopes give θ_r, and
    nothing is flagged."""
    fit, mc = _sweep_motion(12.0, 1.0)
    assert mc is not None and mc.warnings == ()
    assert mc.step_scale == pytest.approx(1.0, abs=3 * mc.step_scale_se + 1e-4)
    assert mc.theta_r_deg == pytest.approx(12.0, abs=0.01)
    assert mc.x_slope == pytest.approx(-math.cos(math.radians(12.0)), abs=1e-3)
    assert fit.theta_r_deg == pytest.approx(12.0, abs=0.01)


def test_motion_check_flags_short_steps_and_gives_theta_without_them() -> None:
    """Steps 2 % short of the manifest's y_W: eq. 18 sees a slope of 0.98 sin θ_r and is off by
    asin(0.98 sin 12°) - 12° = -0.24°; the needle's motion in the horizontal plane shows the
    2 %, and atan2 of the two slopes, which a scale cannot change, gives 12°."""
    fit, mc = _sweep_motion(12.0, 0.98)
    eq18 = math.degrees(math.asin(0.98 * math.sin(math.radians(12.0))))
    assert fit.theta_r_deg == pytest.approx(eq18, abs=0.01)
    assert fit.theta_r_deg - 12.0 < -0.2
    assert mc is not None
    assert mc.step_scale == pytest.approx(0.98, abs=5e-4)
    assert mc.theta_r_deg == pytest.approx(12.0, abs=0.01)
    (warning,) = mc.warnings
    off = re.search(r"([+-]\d+\.\d+) % off nominal", warning)
    assert off is not None and float(off.group(1)) == pytest.approx(-2.0, abs=0.05)
    assert "θ_r = +12.00" in warning


def test_motion_check_flags_a_needle_moving_the_wrong_way_in_x() -> None:
    """A step along +y_W moves the needle towards −x_CT (docs/frames.md); towards +x_CT it
    warns (a mirrored y_W, or a robot turned by about 180°, which eq. 18 cannot tell)."""
    _, mc = _sweep_motion(-10.0, 1.0, x_sign=+1.0)
    assert mc is not None and mc.x_slope > 0.9
    assert any("towards +x_CT" in w for w in mc.warnings)


def test_motion_check_does_not_flag_what_noise_can_explain() -> None:
    """1 % short steps on a sweep measured to ±2 mm (the paper's slice rule on 5 mm slices,
    say): the step scale's standard error covers it, and nothing is flagged."""
    _, mc = _sweep_motion(10.0, 0.99, noise_mm=2.0)
    assert mc is not None and mc.step_scale_se > 0.005
    assert not any("off nominal" in w for w in mc.warnings)


def test_motion_check_measures_the_pitch_of_the_robots_axis() -> None:
    """A robot whose y_W axis dips by 1° below the horizontal: its tips sink by
    sin 1° per mm of y_W while the horizontal motion shrinks to cos 1°; the pitch comes out
    1° and is flagged, while a level robot's (tips at one depth, seeded noise) is near 0 and
    is not.  Without the tips there is no pitch."""
    rng = np.random.default_rng(5)
    b = math.radians(1.0)
    t = math.radians(-10.0)
    noise = rng.normal(0.0, 0.02, (3, Y_W.size))
    z = -math.cos(b) * math.sin(t) * Y_W + noise[0]
    x = -math.cos(b) * math.cos(t) * Y_W + noise[1]
    tips = 80.0 + math.sin(b) * Y_W + noise[2]
    fit = fit_sweep(Y_W, z)
    mc = motion_check(Y_W, x, fit, tip_y_ct_mm=tips)
    assert mc is not None and mc.pitch_deg is not None and mc.pitch_se_deg is not None
    assert mc.pitch_deg == pytest.approx(1.0, abs=0.02)
    assert mc.step_scale == pytest.approx(math.cos(b), abs=5e-4)
    (warning,) = mc.warnings
    assert "dips +1.00°" in warning and "sank 3.5 mm" in warning
    level = motion_check(Y_W, x, fit, tip_y_ct_mm=80.0 + noise[2])
    assert level is not None and level.pitch_deg is not None and abs(level.pitch_deg) < 0.02
    assert level.warnings == ()
    assert motion_check(Y_W, x, fit).pitch_deg is None  # type: ignore[union-attr]


def test_motion_check_needs_three_used_scans() -> None:
    fit = fit_sweep([0.0, 20.0, 40.0], [0.0, 3.5, 7.0])
    assert motion_check([0.0, 20.0, 40.0], [0.0, -19.7, -39.4], fit) is not None
    assert motion_check([0.0, 20.0], [0.0, -19.7], fit) is None  # not the fit's scans
    assert motion_check([0.0, 20.0, 40.0], [0.0, float("nan"), -39.4], fit) is None


# --------------------------------------------------------------------------- sweep direction
def _tilted(ideal: np.ndarray, across: np.ndarray, angle_deg: float) -> np.ndarray:
    """``ideal`` turned by ``angle_deg`` towards the unit vector ``across`` (perpendicular)."""
    a = math.radians(angle_deg)
    return math.cos(a) * ideal + math.sin(a) * across


def test_sweep_direction_is_the_mean_with_the_standard_error_of_its_scatter() -> None:
    """Four scans 0.2° either side of the vertical in x and in z: the mean is the vertical
    itself and each deviates by sin 0.2° across it, so the standard error of the mean is
    sqrt(4 sin² 0.2° / (4 · 3)) = sin 0.2° / √3 rad; eq. 24 of the mean against the vertical
    is 0."""
    down, x, z = np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
    dirs = [
        _tilted(down, x, 0.2),
        _tilted(down, x, -0.2),
        _tilted(down, z, 0.2),
        _tilted(down, z, -0.2),
    ]
    sd = sweep_direction(dirs, [True] * 4, ideal_directions=[tuple(down)] * 4)
    assert sd is not None
    np.testing.assert_allclose(sd.direction, down, atol=1e-12)
    se = math.degrees(math.sin(math.radians(0.2))) / math.sqrt(3.0)
    assert sd.direction_se_deg == pytest.approx(se, rel=1e-9)
    assert sd.angle_error_deg == pytest.approx(0.0, abs=1e-9)
    assert sd.n_scans == 4 and sd.grid_phase_resultant is None and sd.warnings == ()


def test_sweep_direction_uses_the_fits_scans_and_needs_three() -> None:
    """A scan left out of the fit (an outlier excluded) is left out of the mean too; with two
    used there is none; scans with different ideal directions give no eq. 24 error."""
    down, x = np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0])
    off = _tilted(down, x, 0.3)
    dirs = [off, off, off, _tilted(down, x, 5.0)]
    sd = sweep_direction(dirs, [True, True, True, False], ideal_directions=[tuple(down)] * 4)
    assert sd is not None and sd.n_scans == 3
    assert sd.angle_error_deg == pytest.approx(0.3, abs=1e-9)
    assert sd.direction_se_deg == pytest.approx(0.0, abs=1e-9)
    assert sweep_direction(dirs, [True, True, False, False]) is None
    mixed = sweep_direction(
        dirs[:3], [True] * 3, ideal_directions=[tuple(down), tuple(down), tuple(x)]
    )
    assert mixed is not None and mixed.angle_error_deg is None


def test_sweep_direction_warns_of_a_clipped_needle_at_one_place_on_the_pixel_grid() -> None:
    """Phases spread evenly over five scans have resultant 0 in harmonics 1-3 (no warning); a
    clipped needle 0.1° off the pixel columns at one phase in every scan has resultant 1 and is
    warned of; the same unclipped is not (the pull is the clipped core's), nor one exactly
    along the columns (the pull moves it without tilting it)."""
    down = np.array([0.0, 1.0, 0.0])
    dirs = [down] * 5
    even = sweep_direction(
        dirs,
        [True] * 5,
        grid_phases_px=[-0.4, -0.2, 0.0, 0.2, 0.4],
        grid_angles_deg=[0.1] * 5,
        clipped=[True] * 5,
    )
    assert even is not None and even.grid_phase_resultant == pytest.approx(0.0, abs=1e-12)
    assert even.warnings == ()
    same = sweep_direction(
        dirs, [True] * 5, grid_phases_px=[0.31] * 5, grid_angles_deg=[0.1] * 5, clipped=[True] * 5
    )
    assert same is not None and same.grid_phase_resultant == pytest.approx(1.0)
    assert same.grid_phase_resultant > GRID_PHASE_MAX_RESULTANT
    assert len(same.warnings) == 1 and "pixel grid" in same.warnings[0]
    unclipped = sweep_direction(
        dirs, [True] * 5, grid_phases_px=[0.31] * 5, grid_angles_deg=[0.1] * 5, clipped=[False] * 5
    )
    assert unclipped is not None and unclipped.warnings == ()
    along = sweep_direction(
        dirs, [True] * 5, grid_phases_px=[0.31] * 5, grid_angles_deg=[0.0] * 5, clipped=[True] * 5
    )
    assert along is not None and along.grid_phase_resultant == pytest.approx(1.0)
    assert along.warnings == ()
    # half at pixel centres, half on pixel boundaries: R_1 = R_3 = 0, R_2 = 1, so the mean keeps
    # (1/2) / sqrt(1 + 1/4 + 1/9) = 3/7 of a sawtooth pull
    halves = sweep_direction(
        dirs[:4], [True] * 4, grid_phases_px=[0.0, 0.0, -0.5, -0.5], clipped=[True] * 4
    )
    assert halves is not None and halves.grid_phase_resultant == pytest.approx(3.0 / 7.0)
    # a scan without a grid phase (its needle far from a pixel axis): no resultant, no warning
    partial = sweep_direction(
        dirs,
        [True] * 5,
        grid_phases_px=[0.31] * 4 + [None],
        grid_angles_deg=[0.1] * 5,
        clipped=[True] * 5,
    )
    assert partial is not None and partial.grid_phase_resultant is None and partial.warnings == ()
