"""The predicted error at a commanded target, against independent truths: the digital twin, a
lever arm by hand, closed-form quantiles, and exact rotations."""

from __future__ import annotations

import math

import numpy as np
import pytest

from needlect import frames
from needlect import robot as rb
from needlect.calibrate import fit_sweep
from needlect.calibrate.predict import (
    ThetaRUncertainty,
    explain_observed_error,
    predict_target_error,
    theta_r_uncertainty_from_fit,
    theta_r_uncertainty_from_json,
)
from needlect.errors import InvalidInputError
from needlect.synth import twin
from needlect.tdist import t_quantile

Z95 = 1.959963984540054
ROBOT = rb.default_robot()
THETA = -10.08


def _twin_error(target_d: np.ndarray, delta_deg: float, phi_a: float = 0.0, phi_b: float = 0.0):  # type: ignore[no-untyped-def]
    """The twin's tip error (Σ_D, mm) and angle error (deg) when θ_r's estimate is off by delta."""
    setup = twin.TwinSetup(THETA, THETA + delta_deg, ROBOT)
    scan = twin.plan_scan(setup, target_d, phi_a, phi_b, "t")
    tip_d = frames.doctor_from_ct() @ (np.asarray(scan.tip_ct_mm) - setup.doctor_origin_ct_mm)
    cos = float(np.clip(np.dot(scan.direction_ct, scan.ideal_direction_ct), -1.0, 1.0))
    return tip_d - target_d, math.degrees(math.acos(cos))


def test_lever_arm_by_hand() -> None:
    # a tip 300 mm along X_D and 400 mm along Y_D is 500 mm from the vertical through Σ_D's
    # origin; θ_r's 95 % bound of 1.96 · 0.01° moves it by 0.0196° · π/180 · 500 mm
    p = predict_target_error([300.0, 400.0, -123.0], theta_r_se_deg=0.01)
    assert p.horizontal_lever_arm_mm == pytest.approx(500.0)
    assert p.position_95_mm == pytest.approx(Z95 * 0.01 * math.pi / 180 * 500.0, rel=0.01)
    # with 5 degrees of freedom the t quantile takes 1.96's place
    p5 = predict_target_error([300.0, 400.0, -123.0], theta_r_se_deg=0.01, dof=5)
    assert p5.position_95_mm == pytest.approx(2.5706 * 0.01 * math.pi / 180 * 500.0, rel=0.01)


@pytest.mark.parametrize(
    "target",
    [(200.0, -100.0, -200.0), (50.0, 20.0, -150.0), (-120.0, 300.0, -250.0), (10.0, 0.0, -200.0)],
)
def test_twin_position_error_is_the_predicted_bound(target: tuple[float, float, float]) -> None:
    # the twin compensates with θ_true + δ: its tip lands |δ| · lever arm away; the prediction
    # with se = δ / 1.96 (normal) gives that as its 95 % bound
    t = np.array(target)
    delta = 0.05
    err, _ = _twin_error(t, delta)
    p = predict_target_error(t, theta_r_se_deg=delta / Z95)
    assert float(np.linalg.norm(err)) == pytest.approx(p.position_95_calibration_mm, rel=0.01)
    # the rotation turns about the vertical through Σ_D's origin: the error is horizontal and
    # across the tip's horizontal offset from it (to second order in δ)
    assert abs(err[2]) < 1e-9
    t_h = np.array([t[0], t[1], 0.0])
    assert float(np.dot(err, t_h)) == pytest.approx(0.0, abs=float(t_h @ t_h) * 1e-6)


def test_twin_angle_error_is_the_predicted_bound() -> None:
    t = np.array([200.0, -100.0, -200.0])
    delta = 0.2
    _, ang = _twin_error(t, delta, phi_a=30.0, phi_b=10.0)
    p = predict_target_error(t, theta_r_se_deg=delta / Z95, phi_a_deg=30.0, phi_b_deg=10.0)
    assert ang == pytest.approx(p.angle_95_calibration_deg, rel=0.01)
    # a vertical needle does not turn when the robot turns about the vertical
    _, ang0 = _twin_error(t, delta)
    assert ang0 < 1e-9
    assert predict_target_error(t, theta_r_se_deg=0.1).angle_95_deg < 1e-12


def test_twin_verification_displacement_has_the_reference_as_pivot() -> None:
    # a verification measures from its reference scan: the displacement's error is |δ| times
    # the horizontal offset from the reference, not from Σ_D's origin
    home = np.array([200.0, -100.0, -200.0])
    target = home + np.array([0.0, 200.0, 0.0])
    delta = 0.05
    e_t, _ = _twin_error(target, delta)
    e_h, _ = _twin_error(home, delta)
    observed = float(np.linalg.norm(e_t - e_h))
    p = predict_target_error(target, theta_r_se_deg=delta / Z95, reference_d_mm=home)
    assert p.horizontal_lever_arm_mm == pytest.approx(200.0)
    assert observed == pytest.approx(p.position_95_calibration_mm, rel=0.01)


def test_bound_grows_with_distance_from_the_axis_not_with_height() -> None:
    bounds = [
        predict_target_error([r, 0.0, -200.0], theta_r_se_deg=0.02, dof=7).position_95_mm
        for r in (10.0, 100.0, 200.0, 400.0)
    ]
    assert bounds == sorted(bounds)
    assert bounds[3] == pytest.approx(2 * bounds[2], rel=0.01)
    low = predict_target_error([100.0, 50.0, -400.0], theta_r_se_deg=0.02).position_95_mm
    high = predict_target_error([100.0, 50.0, 0.0], theta_r_se_deg=0.02).position_95_mm
    assert low == pytest.approx(high, rel=1e-9)


def test_measurement_alone_gives_chi_quantiles() -> None:
    # no calibration error: |N(0, σ² I3)| has the 95 % quantile σ sqrt(χ²₃(0.95)) = 2.7955 σ,
    # two components across the needle the Rayleigh σ sqrt(-2 ln 0.05) = 2.4477 σ
    p = predict_target_error(
        [100.0, 0.0, -100.0],
        theta_r_se_deg=0.0,
        measurement_tip_se_mm=0.3,
        measurement_direction_se_deg=0.1,
    )
    assert p.position_95_mm == pytest.approx(2.7955 * 0.3, rel=0.01)
    assert p.angle_95_deg == pytest.approx(2.4477 * 0.1, rel=0.01)
    # a verification measures two tips: sqrt(2) wider
    pr = predict_target_error(
        [100.0, 0.0, -100.0],
        theta_r_se_deg=0.0,
        reference_d_mm=[0.0, 0.0, -100.0],
        measurement_tip_se_mm=0.3,
    )
    assert pr.position_95_mm == pytest.approx(math.sqrt(2) * 2.7955 * 0.3, rel=0.01)


def test_theta_r_only_covariance_is_the_theta_r_case() -> None:
    se = 0.03
    cov = np.diag([0.0, 0.0, math.radians(se) ** 2])
    a = predict_target_error([150.0, -80.0, -200.0], rotation_cov_rad2=cov, dof=6, phi_a_deg=20)
    b = predict_target_error([150.0, -80.0, -200.0], theta_r_se_deg=se, dof=6, phi_a_deg=20)
    assert a.position_95_mm == pytest.approx(b.position_95_mm, rel=1e-9)
    assert a.angle_95_deg == pytest.approx(b.angle_95_deg, rel=1e-9)


def test_full_covariance_against_exact_rotations() -> None:
    # an independent Monte Carlo: exact rotation matrices from rotation vectors drawn from the
    # covariance (a multivariate t with 5 dof), applied to the target and the direction
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(7)
    m = rng.normal(size=(3, 3))
    cov = m @ m.T * math.radians(0.05) ** 2
    target = np.array([180.0, -60.0, -220.0])
    n = frames.direction_from_angles(math.radians(25.0), math.radians(-15.0), "doctor")
    dof = 5
    k = 200_000
    w = rng.multivariate_normal(np.zeros(3), cov, size=k)
    w *= np.sqrt(dof / rng.chisquare(dof, k))[:, None]
    rot = Rotation.from_rotvec(w)
    pos = np.linalg.norm(rot.apply(target) - target + rng.normal(0, 0.1, (k, 3)), axis=1)
    turned = rot.apply(n)
    ang = np.degrees(np.arccos(np.clip(turned @ n, -1, 1)))
    p = predict_target_error(
        target,
        rotation_cov_rad2=cov,
        dof=dof,
        phi_a_deg=25.0,
        phi_b_deg=-15.0,
        measurement_tip_se_mm=0.1,
    )
    assert p.position_95_mm == pytest.approx(float(np.quantile(pos, 0.95)), rel=0.02)
    assert p.angle_95_calibration_deg == pytest.approx(float(np.quantile(ang, 0.95)), rel=0.02)
    # tilts move the tip vertically too, so the bound exceeds θ_r's part alone
    only_z = predict_target_error(target, theta_r_se_deg=math.degrees(math.sqrt(cov[2, 2])), dof=5)
    assert p.position_95_calibration_mm > only_z.position_95_mm


def test_explain_observed_error() -> None:
    p = predict_target_error([200.0, -100.0, -200.0], theta_r_se_deg=0.02, dof=8)
    at = explain_observed_error(p, position_error_mm=p.position_95_mm)
    assert at.position_explained and at.explained
    assert at.position_sigmas == pytest.approx(Z95, abs=0.02)
    far = explain_observed_error(p, position_error_mm=3 * p.position_95_mm, angle_error_deg=0.0)
    assert far.position_explained is False and not far.explained
    assert far.position_sigmas is not None and far.position_sigmas > 3.0
    assert far.angle_explained is True
    assert explain_observed_error(p).explained


def test_uncertainty_from_fit_and_json_agree_with_the_fit_interval() -> None:
    rng = np.random.default_rng(3)
    y = 20.0 * np.arange(11)
    z = 0.175 * y + rng.normal(0, 0.05, 11)
    fit = fit_sweep(y, z)
    u = theta_r_uncertainty_from_fit(fit)
    assert u.dof == 9
    lo, hi = fit.theta_r_ci95_deg
    assert u.half_width_95_deg == pytest.approx(0.5 * (hi - lo), rel=1e-3)
    j = theta_r_uncertainty_from_json(
        {
            "slope": fit.slope,
            "slope_se": fit.slope_se,
            "n_used": fit.n_used,
            "slice_phase_correction": {"harmonics_mm": [], "profile_fwhm_mm": None},
        }
    )
    assert j == u
    # with two harmonics and with the slice-profile fit, fewer degrees of freedom
    two = {"slope": 0.1, "slope_se": 1e-4, "n_used": 11}
    assert (
        theta_r_uncertainty_from_json(
            {**two, "slice_phase_correction": {"harmonics_mm": [0.1, 0.01]}}
        ).dof
        == 7
    )
    assert (
        theta_r_uncertainty_from_json(
            {**two, "slice_phase_correction": {"harmonics_mm": [], "profile_fwhm_mm": 5.2}}
        ).dof
        == 7
    )
    assert ThetaRUncertainty(0.01, 4).half_width_95_deg == pytest.approx(
        t_quantile(0.975, 4) * 0.01
    )


def test_refuses_bad_inputs() -> None:
    with pytest.raises(InvalidInputError):
        predict_target_error([1.0, 2.0, 3.0])
    with pytest.raises(InvalidInputError):
        predict_target_error([1.0, 2.0, 3.0], theta_r_se_deg=0.1, rotation_cov_rad2=np.eye(3))
    with pytest.raises(InvalidInputError):
        predict_target_error([1.0, 2.0, 3.0], rotation_cov_rad2=-np.eye(3))
    with pytest.raises(InvalidInputError):
        predict_target_error([1.0, 2.0, 3.0], theta_r_se_deg=0.1, dof=0)
    with pytest.raises(InvalidInputError):
        predict_target_error([1.0, 2.0], theta_r_se_deg=0.1)
    with pytest.raises(InvalidInputError):
        theta_r_uncertainty_from_json({"theta_r_deg": None})
