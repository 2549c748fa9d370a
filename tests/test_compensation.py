"""Offset compensation: eqs. 19-23 and the round trip through IK/FK and the installation angle."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, reject, settings
from hypothesis import strategies as st

from needlect import compensation as cp
from needlect import frames
from needlect import robot as rb
from needlect.app.cli import main
from needlect.errors import InvalidInputError

BASE = rb.default_robot()
ROBOTS = {1: BASE, -1: replace(BASE, alpha3_sign=-1)}

pos = st.floats(min_value=-100.0, max_value=100.0)
phi_a = st.floats(min_value=-60.0, max_value=60.0).map(math.radians)
phi_b = st.floats(min_value=-30.0, max_value=30.0).map(math.radians)
theta = st.floats(min_value=-20.0, max_value=20.0).map(math.radians)


@st.composite
def doctor_targets(draw: st.DrawFn) -> cp.NeedleTarget:
    # around the placeholder robot's home tip (most such targets are within its joints' limits;
    # one that is not is refused as unreachable, as tests/test_robot.py checks)
    home = rb.forward(BASE, rb.Joints(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)).tip_mm
    offset = np.array([draw(pos), draw(pos), draw(pos)])
    return cp.NeedleTarget(home + offset, draw(phi_a), draw(phi_b), "doctor")


@settings(deadline=None)
@given(doctor_targets(), theta, st.sampled_from([1, -1]), st.floats(0.0, 100.0))
def test_round_trip_lands_on_doctor_target(target, th, sign, q6):
    robot = ROBOTS[sign]
    try:
        motion = cp.compensate(robot, target, th, q6)
    except InvalidInputError as exc:
        if "outside its joint limits" in str(exc):
            reject()  # e.g. 100 mm off home at φ_A = 60° and θ_r = 20°: q2 = -500.14 mm
        raise
    tip_d, dir_d = cp.doctor_pose_from_joints(robot, motion.joints, th)
    assert np.allclose(tip_d, target.position_mm, atol=1e-7)
    assert np.allclose(dir_d, target.direction, atol=1e-9)
    # the physical angles read back in Σ_D are the commanded ones
    got = frames.angles_from_direction(dir_d, "doctor")
    assert got == pytest.approx((target.phi_a_rad, target.phi_b_rad), abs=1e-9)


@settings(deadline=None)
@given(doctor_targets())
def test_theta_zero_is_identity(target):
    w = cp.world_target_from_doctor(target, 0.0)
    assert np.allclose(w.position_mm, target.position_mm)
    assert w.phi_a_rad == pytest.approx(target.phi_a_rad, abs=1e-12)
    assert w.phi_b_rad == pytest.approx(target.phi_b_rad, abs=1e-12)


@settings(deadline=None)
@given(doctor_targets(), theta)
def test_world_and_doctor_targets_invert(target, th):
    back = cp.doctor_target_from_world(cp.world_target_from_doctor(target, th), th)
    assert np.allclose(back.position_mm, target.position_mm)
    assert back.phi_a_rad == pytest.approx(target.phi_a_rad, abs=1e-9)
    assert back.phi_b_rad == pytest.approx(target.phi_b_rad, abs=1e-9)


def test_eq20_hand_computed():
    th = math.radians(-10.08)
    c, s = math.cos(th), math.sin(th)
    t = cp.NeedleTarget(np.array([10.0, 20.0, -5.0]), 0.0, 0.0)
    w = cp.world_target_from_doctor(t, th)
    assert np.allclose(w.position_mm, [10 * c + 20 * s, -10 * s + 20 * c, -5.0])
    # a vertical needle stays vertical: rotation about the vertical
    assert w.phi_a_rad == pytest.approx(0.0, abs=1e-12)
    assert w.phi_b_rad == pytest.approx(0.0, abs=1e-12)


def test_rotation_mixes_the_angles_as_eq21():
    # A pure φ_A tilt (towards -Y_D) seen from a robot turned by 90° is a pure φ_B tilt.
    t = cp.NeedleTarget(np.zeros(3), math.radians(30.0), 0.0)
    w = cp.world_target_from_doctor(t, math.radians(90.0))
    # world_from_doctor(90°) maps -Y_D to -X_W, i.e. φ_B* = -30°
    assert math.degrees(w.phi_a_rad) == pytest.approx(0.0, abs=1e-9)
    assert math.degrees(w.phi_b_rad) == pytest.approx(-30.0, abs=1e-9)


def test_uncompensated_motion_misses_by_the_rotation():
    th = math.radians(-10.08)
    home = rb.forward(BASE, rb.Joints(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)).tip_mm
    start = cp.NeedleTarget(home, 0.0, 0.0)
    end = cp.NeedleTarget(home + np.array([0.0, 200.0, 0.0]), 0.0, 0.0)
    tips = [
        cp.doctor_pose_from_joints(BASE, cp.compensate(BASE, t, 0.0).joints, th)[0]
        for t in (start, end)
    ]
    moved = tips[1] - tips[0]
    # the 200 mm Y_D move comes out rotated by θ_r: error 2·200·sin(|θ_r|/2)
    err = float(np.linalg.norm(moved - [0.0, 200.0, 0.0]))
    assert err == pytest.approx(400.0 * math.sin(abs(th) / 2), rel=1e-9)
    assert err > 2.5


def test_bad_targets_are_domain_errors():
    with pytest.raises(InvalidInputError, match="phi_a"):
        cp.NeedleTarget.from_degrees([0, 0, 0], 90.0, 0.0)
    with pytest.raises(InvalidInputError, match="position"):
        cp.NeedleTarget.from_degrees([0, 0], 0.0, 0.0)
    w = cp.NeedleTarget(np.zeros(3), 0.0, 0.0, "world")
    with pytest.raises(InvalidInputError, match="doctor-frame"):
        cp.world_target_from_doctor(w, 0.1)
    far = cp.NeedleTarget(np.array([5000.0, 0.0, 0.0]), 0.0, 0.0)
    with pytest.raises(InvalidInputError, match="q3"):
        cp.compensate(BASE, far, 0.0)


def test_target_input_not_modified():
    p = np.array([1.0, 2.0, 3.0])
    t = cp.NeedleTarget(p, 0.1, 0.2)
    cp.compensate(BASE, t, 0.3, check_limits=False)
    assert np.array_equal(p, [1.0, 2.0, 3.0])
    assert not t.position_mm.flags.writeable


def test_cli_compensate_json(capsys):
    home = rb.forward(BASE, rb.Joints(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)).tip_mm
    args = ["compensate", "--theta-r", "-10.08", "--target-d"]
    args += [f"{v:.6f}" for v in home + np.array([0.0, 100.0, 0.0])] + ["20", "5", "--q6", "10"]
    assert main([*args, "--json", "-"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["theta_r_deg"] == pytest.approx(-10.08)
    assert set(out["joints"]) == {"q1_mm", "q2_mm", "q3_mm", "q4_deg", "q5_deg", "q6_mm"}
    assert out["joints"]["q6_mm"] == pytest.approx(10.0)
    # independent check: the printed joints, moved by FK and seen through Rz(θ_r), hit the target
    j = out["joints"]
    q = rb.Joints(
        j["q1_mm"],
        j["q2_mm"],
        j["q3_mm"],
        math.radians(j["q4_deg"]),
        math.radians(j["q5_deg"]),
        j["q6_mm"],
    )
    tip_d, dir_d = cp.doctor_pose_from_joints(BASE, q, math.radians(-10.08))
    assert np.allclose(tip_d, home + np.array([0.0, 100.0, 0.0]), atol=1e-4)
    expect = frames.direction_from_angles(math.radians(20.0), math.radians(5.0), "doctor")
    assert np.allclose(dir_d, expect, atol=1e-6)
    w = out["target_w"]
    assert {"x_w_mm", "y_w_mm", "z_w_mm", "phi_a_deg", "phi_b_deg"} <= set(w)


def test_cli_compensate_text_and_errors(capsys, tmp_path):
    assert main(["compensate", "--theta-r", "0", "--target-d", "170", "-80", "-390", "0", "0"]) == 0
    out = capsys.readouterr().out
    assert "q1" in out and "q5" in out and "deg" in out
    rc = main(["compensate", "--theta-r", "0", "--target-d", "5000", "0", "0", "0", "0"])
    assert rc == 2
    assert "q3" in capsys.readouterr().err
    zero = ["compensate", "--theta-r", "0", "--target-d", "0", "0", "0", "0", "0"]
    rc = main([*zero, "--robot", str(tmp_path / "none.toml")])
    assert rc == 2
    assert "none.toml" in capsys.readouterr().err
    rc = main(["compensate", "--theta-r", "nan", "--target-d", "0", "0", "0", "0", "0"])
    assert rc == 2
    dest = tmp_path / "out.json"
    args = ["compensate", "--theta-r", "1", "--target-d", "170", "-80", "-390", "0", "0"]
    rc = main([*args, "--json", str(dest)])
    assert rc == 0
    assert json.loads(dest.read_text())["joints"]["q6_mm"] == 0.0


@pytest.mark.parametrize("sign", [1, -1])
def test_physical_phi_a_is_made_by_q5(sign):
    # docs/frames.md: with Σ_W = Σ_0 and X_D along the table, a physical CT-plane tilt φ_A
    # (φ_B = 0, θ_r = 0) is produced by q5 = -S_α3·φ_A with q4 = 0, and a gantry tilt by q4.
    robot = ROBOTS[sign]
    home = rb.forward(robot, rb.Joints(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)).tip_mm
    m = cp.compensate(robot, cp.NeedleTarget(home, math.radians(30.0), 0.0), 0.0)
    assert m.joints.q4_rad == pytest.approx(0.0, abs=1e-12)
    assert m.joints.q5_rad == pytest.approx(-sign * math.radians(30.0))
    m = cp.compensate(robot, cp.NeedleTarget(home, 0.0, math.radians(10.0)), 0.0)
    assert m.joints.q5_rad == pytest.approx(0.0, abs=1e-12)
    assert m.joints.q4_rad == pytest.approx(sign * math.radians(10.0))
