"""Zerobot kinematics: DH table vs closed form, eqs. 2-5, IK round trip, erratum, robot file."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from needlect import robot as rb
from needlect.errors import InvalidInputError

BASE = rb.default_robot()
ROBOTS = {1: BASE, -1: replace(BASE, alpha3_sign=-1)}

lin = st.floats(min_value=-300.0, max_value=300.0)
rot = st.floats(min_value=-84.0, max_value=84.0).map(math.radians)
q6s = st.floats(min_value=0.0, max_value=150.0)
signs = st.sampled_from([1, -1])


@st.composite
def joints(draw: st.DrawFn) -> rb.Joints:
    return rb.Joints(draw(lin), draw(lin), draw(lin), draw(rot), draw(rot), draw(q6s))


def _rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def test_default_description_is_placeholder_and_valid():
    r = rb.default_robot()
    assert r.alpha3_sign == 1
    assert r.l7_mm == 0.0 and r.l9_mm == 0.0
    assert "placeholder" in r.name.lower()
    assert r.q_min[3] == pytest.approx(math.radians(-85.0))


def test_dh_transform_is_craig_modified():
    # Independent construction: Rx(α) · Dx(a) · Rz(θ) · Dz(d) built from elementary matrices.
    alpha, a, theta, d = 0.3, 12.0, -1.1, 7.5
    rx = np.eye(4)
    rx[:3, :3] = _rx(alpha)
    dx = np.eye(4)
    dx[0, 3] = a
    rz = np.eye(4)
    rz[:3, :3] = _rz(theta)
    dz = np.eye(4)
    dz[2, 3] = d
    assert np.allclose(rb.dh_transform(alpha, a, theta, d), rx @ dx @ rz @ dz)


@settings(deadline=None)
@given(joints(), signs)
def test_dh_product_equals_closed_form_eq1_eq6(q, sign):
    robot = ROBOTS[sign]
    assert np.allclose(rb.world_from_needle_dh(robot, q), rb.world_from_needle(robot, q), atol=1e-9)


@settings(deadline=None)
@given(joints(), signs, st.floats(-30, 30), st.floats(-30, 30))
def test_dh_product_equals_closed_form_with_offsets(q, sign, l7, l9):
    robot = replace(ROBOTS[sign], l7_mm=l7, l9_mm=l9)
    assert np.allclose(rb.world_from_needle_dh(robot, q), rb.world_from_needle(robot, q), atol=1e-9)


def test_eq6_hand_computed_vertical_needle():
    # q4 = q5 = 0: needle straight down, tip = (l3 - q3, q2 - l1 S, q1 - l2 - (q6 + lE)).
    q = rb.Joints(10.0, 20.0, 30.0, 0.0, 0.0, 40.0)
    pose = rb.forward(BASE, q)
    assert np.allclose(pose.direction, [0.0, 0.0, -1.0])
    assert np.allclose(pose.tip_mm, [200.0 - 30.0, 20.0 - 100.0, 10.0 - 50.0 - 190.0])
    assert pose.phi_a_eq3_rad == 0.0 and pose.phi_b_eq3_rad == 0.0


@settings(deadline=None)
@given(rot, rot, signs)
def test_eq2_and_eq3_directions_agree(q4, q5, sign):
    n2 = rb.needle_direction_eq2(ROBOTS[sign], q4, q5)
    phi_a, phi_b = rb.eq3_angles_from_joints(q4, q5)  # eqs. 4-5
    n3 = rb.direction_from_eq3_angles(sign, phi_a, phi_b)
    assert np.allclose(n2, n3, atol=1e-12)
    # and eq. 2 is the third column of the DH rotation
    q = rb.Joints(0.0, 0.0, 0.0, q4, q5, 0.0)
    assert np.allclose(rb.world_from_needle_dh(ROBOTS[sign], q)[:3, 2], n2)


@settings(deadline=None)
@given(st.floats(-80, 80).map(math.radians), st.floats(-80, 80).map(math.radians), signs)
def test_eq3_right_hand_side_as_printed(phi_a, phi_b, sign):
    # eq. 3's printed right-hand side, evaluated independently.
    s = float(sign)
    expect = [
        s * math.sin(phi_a),
        s * math.cos(phi_a) * math.sin(phi_b),
        -math.cos(phi_a) * math.cos(phi_b),
    ]
    assert np.allclose(rb.direction_from_eq3_angles(sign, phi_a, phi_b), expect)
    back = rb.eq3_angles_from_direction(sign, expect)
    assert back == pytest.approx((phi_a, phi_b), abs=1e-9)


@settings(deadline=None)
@given(joints(), signs)
def test_ik_of_fk_is_identity(q, sign):
    robot = ROBOTS[sign]
    pose = rb.forward(robot, q)
    back = rb.inverse(robot, pose.tip_mm, pose.phi_a_eq3_rad, pose.phi_b_eq3_rad, q.q6_mm)
    assert np.allclose(back.as_array(), q.as_array(), atol=1e-7)
    back2 = rb.inverse_from_direction(robot, pose.tip_mm, pose.direction, q.q6_mm)
    assert np.allclose(back2.as_array(), q.as_array(), atol=1e-7)


@settings(deadline=None)
@given(joints(), signs, st.floats(-30, 30), st.floats(-30, 30))
def test_ik_of_fk_with_offsets(q, sign, l7, l9):
    robot = replace(ROBOTS[sign], l7_mm=l7, l9_mm=l9)
    pose = rb.forward(robot, q)
    back = rb.inverse(robot, pose.tip_mm, pose.phi_a_eq3_rad, pose.phi_b_eq3_rad, q.q6_mm)
    assert np.allclose(back.as_array(), q.as_array(), atol=1e-7)


def test_erratum_example():
    q4, q5 = math.radians(25.0), math.radians(-12.0)
    phi_a, phi_b = rb.eq3_angles_from_joints(q4, q5)
    # hand-computed: φ_B = atan(tan(-12°)/cos 25°), φ_A = atan(cos φ_B tan 25°)
    assert math.degrees(phi_b) == pytest.approx(-13.20, abs=0.01)
    assert math.degrees(phi_a) == pytest.approx(24.42, abs=0.01)
    printed = rb.wrist_from_eq3_angles_as_printed(phi_a, phi_b)
    assert math.degrees(printed[0]) == pytest.approx(-14.4, abs=0.05)
    assert math.degrees(printed[1]) == pytest.approx(23.7, abs=0.05)
    fixed = rb.wrist_from_eq3_angles(phi_a, phi_b)
    assert math.degrees(fixed[0]) == pytest.approx(25.0, abs=1e-9)
    assert math.degrees(fixed[1]) == pytest.approx(-12.0, abs=1e-9)


def test_joint_limit_violation_names_the_joint():
    pose = rb.forward(BASE, rb.Joints(0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
    with pytest.raises(InvalidInputError, match=r"q3 = .* mm is outside"):
        rb.inverse(BASE, pose.tip_mm - [1000.0, 0.0, 0.0], 0.0, 0.0, 0.0)
    far = rb.forward(BASE, rb.Joints(0.0, 0.0, 0.0, 0.0, 0.0, 200.0))
    with pytest.raises(InvalidInputError, match=r"q6 = 200 mm is outside"):
        rb.inverse(BASE, far.tip_mm, 0.0, 0.0, 200.0)
    # φ_A = 86° needs q4 = 86° > 85° limit
    with pytest.raises(InvalidInputError, match=r"q4 = 86 deg is outside"):
        rb.inverse(BASE, pose.tip_mm, math.radians(86.0), 0.0, 0.0)
    # without the check the joints are returned
    q = rb.inverse(BASE, pose.tip_mm, math.radians(86.0), 0.0, 0.0, check_limits=False)
    assert math.degrees(q.q4_rad) == pytest.approx(86.0)


def test_unreachable_postures():
    with pytest.raises(InvalidInputError, match="phi_a"):
        rb.inverse(BASE, [0.0, 0.0, 0.0], math.radians(90.0), 0.0)
    with pytest.raises(InvalidInputError, match="does not point downwards"):
        rb.inverse_from_direction(BASE, [0.0, 0.0, 0.0], [0.0, 0.0, 1.0])
    with pytest.raises(InvalidInputError, match="q5"):
        rb.forward(BASE, rb.Joints(0.0, 0.0, 0.0, 0.0, math.pi / 2, 0.0))


def _write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "robot.toml"
    p.write_text(text, encoding="utf-8")
    return p


GOOD = """
name = "test"
alpha3_deg = -90
[links]
l1_mm = 10
l2_mm = 20
l3_mm = 30
needle_length_mm = 100
[joint_limits]
q1_mm = [-1, 1]
q2_mm = [-1, 1]
q3_mm = [-1, 1]
q4_deg = [-45, 45]
q5_deg = [-45, 45]
q6_mm = [0, 10]
"""


def test_load_robot_file(tmp_path):
    r = rb.load_robot(_write(tmp_path, GOOD))
    assert r.alpha3_sign == -1 and r.l7_mm == 0.0 and r.l9_mm == 0.0
    assert r.q_max[4] == pytest.approx(math.pi / 4)
    assert r.source.endswith("robot.toml")


@pytest.mark.parametrize(
    ("old", "new", "message"),
    [
        ("alpha3_deg = -90", "alpha3_deg = 45", "alpha3_deg"),
        ("alpha3_deg = -90", "", "alpha3_deg is missing"),
        ("l2_mm = 20", "l2_mm = -20", "links.l2_mm"),
        ("l2_mm = 20", 'l2_mm = "20"', "links.l2_mm"),
        ("l2_mm = 20", "l2_mm = true", "links.l2_mm"),
        ("l2_mm = 20", "", "links.l2_mm is missing"),
        ("l2_mm = 20", "l2_mm = 20\nl8_mm = 1", "unknown"),
        ("needle_length_mm = 100", "needle_length_mm = 0", "needle_length_mm"),
        ("q4_deg = [-45, 45]", "q4_deg = [-95, 45]", "joint_limits.q4_deg"),
        ("q1_mm = [-1, 1]", "q1_mm = [1, -1]", "joint_limits.q1_mm"),
        ("q1_mm = [-1, 1]", "q1_mm = [1]", "joint_limits.q1_mm"),
        ("q1_mm = [-1, 1]", "q1_mm = [-1, inf]", "joint_limits.q1_mm"),
        ("q6_mm = [0, 10]", "", "joint_limits.q6_mm is missing"),
        ('name = "test"', 'name = "test"\ncolour = 3', "unknown"),
        ("[links]", "[lnks]", "unknown"),
    ],
)
def test_load_robot_bad_field_names_file_and_key(tmp_path, old, new, message):
    assert old in GOOD
    path = _write(tmp_path, GOOD.replace(old, new))
    with pytest.raises(InvalidInputError, match=message) as info:
        rb.load_robot(path)
    assert str(path) in str(info.value)


def test_load_robot_missing_and_malformed(tmp_path):
    with pytest.raises(InvalidInputError, match="not found"):
        rb.load_robot(tmp_path / "nope.toml")
    with pytest.raises(InvalidInputError, match="not valid TOML"):
        rb.load_robot(_write(tmp_path, "alpha3_deg = = 3"))


def test_joints_dict_has_units():
    q = rb.Joints(1.0, 2.0, 3.0, math.radians(10.0), math.radians(-5.0), 4.0)
    d = q.to_dict()
    assert d["q4_deg"] == pytest.approx(10.0) and d["q5_deg"] == pytest.approx(-5.0)
    assert rb.Joints.from_array(q.as_array()) == q
    with pytest.raises(InvalidInputError, match="joints"):
        rb.Joints.from_array([1.0, 2.0])
