"""Verification (eqs. 24-25) on hand-made cases."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from needlect import verify as vf
from needlect.errors import InvalidInputError


def test_default_tolerances_are_the_papers():
    assert vf.DEFAULT_TOLERANCE_MM == 2.5
    assert pytest.approx(1.43, abs=0.005) == vf.DEFAULT_TOLERANCE_DEG  # eq. 25


def test_angle_error_hand_computed():
    assert vf.angle_error_deg([0, 1, 0], [0, 1, 0]) == pytest.approx(0.0, abs=1e-6)
    assert vf.angle_error_deg([0, 1, 0], [1, 0, 0]) == pytest.approx(90.0)
    assert vf.angle_error_deg([0, 2, 0], [0, -1, 0]) == pytest.approx(180.0)
    a = [math.sin(math.radians(31)), math.cos(math.radians(31)), 0.0]
    b = [0.5, math.sqrt(3) / 2, 0.0]
    assert vf.angle_error_deg(a, b) == pytest.approx(1.0, abs=1e-9)
    with pytest.raises(InvalidInputError, match="zero-length"):
        vf.angle_error_deg([0, 0, 0], [0, 1, 0])


def test_ideal_direction_ct_convention():
    assert np.allclose(vf.ideal_direction_ct(0.0, 0.0), [0.0, 1.0, 0.0])  # straight down, +y_CT
    assert np.allclose(vf.ideal_direction_ct(30.0, 0.0), [0.5, math.sqrt(3) / 2, 0.0])
    assert vf.ideal_direction_ct(0.0, 10.0)[2] == pytest.approx(math.sin(math.radians(10.0)))


def _pos_obs() -> list[vf.ScanObservation]:
    # Y_D = -x_CT, X_D = +z_CT: commanded +20 mm steps along Y_D are -20 mm steps in x_CT.
    return [
        vf.ScanObservation("s0", (10.0, 20.0, 30.0), (0, 1, 0), (5.0, 0.0, 0.0)),
        vf.ScanObservation("s1", (-10.0, 20.0, 30.0), (0, 1, 0), (5.0, 20.0, 0.0)),
        # 3 mm too far towards the head (+z_CT = +X_D)
        vf.ScanObservation("s2", (-30.0, 20.0, 33.0), (0, 1, 0), (5.0, 40.0, 0.0)),
    ]


def test_position_check_hand_made():
    res = vf.verify("position-check", _pos_obs())
    s0, s1, s2 = res.scans
    assert s0.position_error_mm == 0.0
    assert s0.measured_d_mm == (5.0, 0.0, 0.0)
    assert s1.measured_d_mm == pytest.approx((5.0, 20.0, 0.0))
    assert s1.position_error_mm == pytest.approx(0.0, abs=1e-12)
    assert s2.measured_d_mm == pytest.approx((8.0, 40.0, 0.0))
    assert s2.position_error_d_mm == pytest.approx((3.0, 0.0, 0.0))
    assert s2.position_error_mm == pytest.approx(3.0)
    assert s1.within_tolerance and not s2.within_tolerance
    assert res.max_position_error_mm == pytest.approx(3.0)
    assert res.max_angle_error_deg is None
    assert not res.within_tolerance
    assert res.reference_scan == "s0"
    # configurable tolerance
    assert vf.verify("position-check", _pos_obs(), tolerance_mm=3.5).within_tolerance


def test_vertical_offset_is_z_d():
    # the tip 2 mm higher (anterior, -y_CT) is +2 mm in Z_D
    obs = [
        vf.ScanObservation("a", (0.0, 0.0, 0.0), None, (0.0, 0.0, 0.0)),
        vf.ScanObservation("b", (0.0, -2.0, 0.0), None, (0.0, 0.0, 0.0)),
    ]
    res = vf.verify("position-check", obs)
    assert res.scans[1].position_error_d_mm == pytest.approx((0.0, 0.0, 2.0))
    assert res.within_tolerance


def test_rotated_motion_error_is_chord_length():
    # An uncompensated 200 mm move along Y_D with the robot turned by 10°: the needle moves
    # along Rz(10°)·Y_D; the error is the chord 2·200·sin(5°) = 34.86 mm (cf. Fig. 13).
    th = math.radians(10.0)
    moved_d = 200.0 * np.array([-math.sin(th), math.cos(th), 0.0])
    moved_ct = np.array([-moved_d[1], -moved_d[2], moved_d[0]])
    obs = [
        vf.ScanObservation("a", (1.0, 2.0, 3.0), None, (0.0, 0.0, 0.0)),
        vf.ScanObservation("b", tuple(np.array([1.0, 2.0, 3.0]) + moved_ct), None, (0, 200.0, 0)),
    ]
    res = vf.verify("position-check", obs)
    assert res.max_position_error_mm == pytest.approx(400.0 * math.sin(th / 2))


def test_posture_check_hand_made():
    def d(deg: float) -> tuple[float, float, float]:
        r = math.radians(deg)
        return (math.sin(r), math.cos(r), 0.0)

    obs = [
        vf.ScanObservation("p0", None, d(31.0), None, d(30.0)),
        vf.ScanObservation("p1", None, d(-42.0), None, d(-40.0)),
        vf.ScanObservation("p2", None, tuple(3.0 * np.array(d(0.0))), None, d(0.0)),
    ]
    res = vf.verify("posture-check", obs)
    errs = [s.angle_error_deg for s in res.scans]
    assert errs == pytest.approx([1.0, 2.0, 0.0], abs=1e-6)
    assert [s.within_tolerance for s in res.scans] == [True, False, True]
    assert res.max_angle_error_deg == pytest.approx(2.0)
    assert res.max_position_error_mm is None
    assert not res.within_tolerance
    assert vf.verify("posture-check", obs, tolerance_deg=2.5).within_tolerance


def test_position_check_also_checks_angles_when_given():
    obs = _pos_obs()[:2]
    obs[1] = vf.ScanObservation(
        "s1", (-10.0, 20.0, 30.0), (0.0, 1.0, 0.0), (5.0, 20.0, 0.0), (1, 0, 0)
    )
    res = vf.verify("position-check", obs)
    assert res.scans[1].angle_error_deg == pytest.approx(90.0)
    assert res.scans[0].angle_error_deg is None
    assert not res.within_tolerance


def test_to_dict_field_names_and_json():
    res = vf.verify("position-check", _pos_obs())
    d = res.to_dict()
    for key in (
        "kind",
        "max_position_error_mm",
        "max_angle_error_deg",
        "tolerance_mm",
        "tolerance_deg",
        "within_tolerance",
        "scans",
    ):
        assert key in d
    scan = d["scans"][2]
    for key in ("commanded_d_mm", "measured_d_mm", "position_error_mm", "angle_error_deg"):
        assert key in scan
    json.dumps(d, allow_nan=False)  # plain JSON values only


@pytest.mark.parametrize(
    ("kind", "obs", "message"),
    [
        ("offset-sweep", [vf.ScanObservation("a", (0, 0, 0))], "kind"),
        ("position-check", [], "no scans"),
        ("position-check", [vf.ScanObservation("a", (0, 0, 0))], "scan a: .*commanded_d_mm"),
        ("posture-check", [vf.ScanObservation("a", None, (0, 1, 0))], "scan a: .*ideal_direction"),
        ("position-check", [vf.ScanObservation("a", None, None, (0, 0, 0))], "no measured tip"),
        (
            "posture-check",
            [vf.ScanObservation("a", None, None, None, (0, 1, 0))],
            "no measured needle direction",
        ),
    ],
)
def test_missing_inputs_are_domain_errors(kind, obs, message):
    with pytest.raises(InvalidInputError, match=message):
        vf.verify(kind, obs)


def test_bad_values_are_domain_errors():
    with pytest.raises(InvalidInputError, match="scan x: tip_ct_mm"):
        vf.ScanObservation("x", (0.0, float("nan"), 0.0))
    with pytest.raises(InvalidInputError, match="scan x: ideal_direction_ct"):
        vf.ScanObservation("x", None, None, None, (0.0, 0.0, 0.0))
    with pytest.raises(InvalidInputError, match="tolerance_mm"):
        vf.verify("position-check", _pos_obs(), tolerance_mm=-1.0)
    with pytest.raises(InvalidInputError, match="tolerance_deg"):
        vf.verify("position-check", _pos_obs(), tolerance_deg=float("inf"))


def test_observation_builder_accepts_arrays_and_normalises():
    o = vf.observation("a", np.array([1.0, 2.0, 3.0]), np.array([0.0, 3.0, 4.0]))
    assert o.tip_ct_mm == (1.0, 2.0, 3.0)
    assert o.direction_ct == pytest.approx((0.0, 0.6, 0.8))
    assert o.commanded_d_mm is None
    with pytest.raises(InvalidInputError, match="scan a: commanded_d_mm"):
        vf.observation("a", commanded_d_mm=[1.0, 2.0])
