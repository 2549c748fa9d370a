"""The digital twin's scan plans, checked with needlect.verify (no rendering: the planned poses)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from needlect import robot as rb
from needlect import verify as vf
from needlect.errors import InvalidInputError
from needlect.synth import twin

ROBOT = rb.default_robot()
THETA = -10.08  # the paper's installation angle


def _setup(est: float | None, **kw: object) -> twin.TwinSetup:
    return twin.TwinSetup(theta_r_true_deg=THETA, theta_r_est_deg=est, robot=ROBOT, **kw)  # type: ignore[arg-type]


def _verify(kind: str, plan: list[twin.TwinScan]) -> vf.Verification:
    obs = [
        vf.ScanObservation(
            s.label, s.tip_ct_mm, s.direction_ct, s.commanded_d_mm, s.ideal_direction_ct
        )
        for s in plan
    ]
    return vf.verify(kind, obs)


def test_default_plans_have_the_papers_scans():
    s = _setup(THETA)
    assert len(twin.position_check_plan(s, "y_d")) == 11
    assert len(twin.position_check_plan(s, "x_d")) == 11
    pa = twin.posture_check_plan(s, "phi_a")
    assert [p.phi_a_deg for p in pa] == pytest.approx(list(range(-80, 81, 10)))
    pb = twin.posture_check_plan(s, "phi_b")
    assert [p.phi_b_deg for p in pb] == pytest.approx(list(range(-10, 11, 2)))


def test_uncompensated_y_move_follows_eq18_in_ct():
    # Uncompensated, a Y_D command is a y_W move: Δz_CT = -sin θ Δy, Δx_CT = -cos θ Δy (eq. 18).
    plan = twin.position_check_plan(_setup(None), "y_d")
    d = np.subtract(plan[-1].tip_ct_mm, plan[0].tip_ct_mm)
    th = math.radians(THETA)
    assert d == pytest.approx([-200.0 * math.cos(th), 0.0, -200.0 * math.sin(th)], abs=1e-9)
    assert -math.degrees(math.asin(d[2] / 200.0)) == pytest.approx(THETA)


@pytest.mark.parametrize(("axis", "dist"), [("y_d", 200.0), ("x_d", 100.0)])
def test_position_check_uncompensated_leaves_compensated_stays(axis, dist):
    unc = _verify("position-check", twin.position_check_plan(_setup(None), axis))
    # the chord of a rotation by θ over the full move (cf. Figs. 13-14)
    expect = 2.0 * dist * math.sin(math.radians(abs(THETA)) / 2.0)
    assert unc.max_position_error_mm == pytest.approx(expect, rel=1e-9)
    assert not unc.within_tolerance
    exact = _verify("position-check", twin.position_check_plan(_setup(THETA), axis))
    assert exact.max_position_error_mm == pytest.approx(0.0, abs=1e-7)
    assert exact.within_tolerance
    # an estimate 0.3° off still stays within 2.5 mm over 200 mm
    near = _verify("position-check", twin.position_check_plan(_setup(THETA + 0.3), axis))
    assert 0.0 < near.max_position_error_mm < 2.5
    assert near.within_tolerance


def test_posture_check_phi_a_uncompensated_leaves_compensated_stays():
    unc = _verify("posture-check", twin.posture_check_plan(_setup(None), "phi_a"))
    # the needle at φ_A = 80° turned about the vertical by θ: angle between n and Rz(θ) n
    horiz = math.sin(math.radians(80.0))
    expect = math.degrees(2.0 * math.asin(horiz * math.sin(math.radians(abs(THETA)) / 2.0)))
    assert unc.max_angle_error_deg == pytest.approx(expect, rel=1e-9)
    assert not unc.within_tolerance
    comp = _verify("posture-check", twin.posture_check_plan(_setup(THETA), "phi_a"))
    assert comp.max_angle_error_deg == pytest.approx(0.0, abs=1e-5)
    assert comp.within_tolerance


def test_posture_check_phi_b_small_without_compensation():
    # Fig. 17: the φ_B sweep's uncompensated error is small (sin 10° · |θ| ≈ 1.75°).
    unc = _verify("posture-check", twin.posture_check_plan(_setup(None), "phi_b"))
    horiz = math.sin(math.radians(10.0))
    expect = math.degrees(2.0 * math.asin(horiz * math.sin(math.radians(abs(THETA)) / 2.0)))
    assert unc.max_angle_error_deg == pytest.approx(expect, rel=1e-9)
    assert unc.max_angle_error_deg < 2.0
    comp = _verify("posture-check", twin.posture_check_plan(_setup(THETA), "phi_b"))
    assert comp.within_tolerance


def test_plan_geometry_and_manifest_fields():
    s = _setup(THETA, start_tip_ct_mm=(5.0, 10.0, -20.0), render_length_mm=80.0)
    plan = twin.posture_check_plan(s, "phi_a")
    mid = plan[len(plan) // 2]  # φ_A = 0, compensated exactly: the tip is where it was put
    assert mid.tip_ct_mm == pytest.approx((5.0, 10.0, -20.0), abs=1e-7)
    for p in plan:
        dist = np.linalg.norm(np.subtract(p.tip_ct_mm, p.root_ct_mm))
        assert dist == pytest.approx(80.0)
        assert p.direction_ct[1] > 0  # pointing down into the patient (+y_CT)
        f = p.manifest_fields()
        assert set(f) == {"label", "commanded_d_mm", "phi_a_deg", "phi_b_deg", "ideal_direction_ct"}
        assert np.allclose(f["ideal_direction_ct"], vf.ideal_direction_ct(p.phi_a_deg, 0.0))
        assert set(p.truth()) >= {"tip_ct_mm", "root_ct_mm", "direction_ct", "joints"}
    assert len(twin.needles_ct(plan)) == len(plan)


def test_bad_plans_are_domain_errors():
    with pytest.raises(InvalidInputError, match="axis"):
        twin.position_check_plan(_setup(None), "z_d")  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError, match="phi_b"):
        twin.posture_check_plan(_setup(None), "phi_b", step_deg=0.0)
    with pytest.raises(InvalidInputError, match="render_length_mm"):
        _setup(None, render_length_mm=0.0)
    with pytest.raises(InvalidInputError, match="q"):
        twin.position_check_plan(_setup(None), "y_d", stop_mm=2000.0)


@pytest.mark.parametrize("est", [None, THETA])
def test_offset_sweep_recovers_theta_by_eq18(est):
    plan = twin.offset_sweep_plan(_setup(est))
    assert [s.y_w_mm for s in plan] == pytest.approx(list(range(0, 201, 20)))
    y = np.array([s.y_w_mm for s in plan])
    z = np.array([s.tip_ct_mm[2] for s in plan])
    slope = np.polyfit(y, z, 1)[0]
    assert -math.degrees(math.asin(slope)) == pytest.approx(THETA, abs=1e-9)  # eq. 18
    x = np.array([s.tip_ct_mm[0] for s in plan])
    assert np.polyfit(y, x, 1)[0] == pytest.approx(-math.cos(math.radians(THETA)))
    # only q2 moves; the needle stays parallel to itself
    assert all(np.allclose(s.direction_ct, plan[0].direction_ct) for s in plan)
    assert {k for s in plan for k in s.manifest_fields()} == {"label", "y_w_mm"}
