"""Frames: CT (LPS) / doctor Σ_D / robot world Σ_W, and the physical needle-angle convention."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from needlect import frames
from needlect.errors import InvalidInputError

angles = st.floats(min_value=-89.0, max_value=89.0).map(math.radians)
thetas = st.floats(min_value=-180.0, max_value=180.0).map(math.radians)

X, Y, Z = np.eye(3)


def test_doctor_from_ct_axes_match_figs_8_9():
    d_from_ct = frames.doctor_from_ct()
    # +z_CT (superior, along the table) is X_D; -x_CT is Y_D; -y_CT (anterior = up) is Z_D.
    assert np.allclose(d_from_ct @ Z, X)
    assert np.allclose(d_from_ct @ (-X), Y)
    assert np.allclose(d_from_ct @ (-Y), Z)
    assert frames.is_rotation(d_from_ct)
    assert np.allclose(frames.ct_from_doctor() @ d_from_ct, np.eye(3))


def test_constant_is_not_shared():
    m = frames.doctor_from_ct()
    m[0, 0] = 99.0
    assert frames.doctor_from_ct()[0, 0] == 0.0


@settings(deadline=None)
@given(thetas)
def test_world_doctor_rotations_are_proper_and_inverse(theta):
    d_w = frames.doctor_from_world(theta)
    w_d = frames.world_from_doctor(theta)
    assert frames.is_rotation(d_w) and frames.is_rotation(w_d)
    assert np.allclose(d_w @ w_d, np.eye(3))
    # rotation about the vertical: Z is fixed
    assert np.allclose(d_w @ Z, Z)
    assert frames.is_rotation(frames.ct_from_world(theta))
    assert np.allclose(frames.ct_from_world(theta) @ frames.world_from_ct(theta), np.eye(3))


def test_eq19_hand_computed():
    # eq. 19: W_T_D = [[c, s, 0], [-s, c, 0], [0, 0, 1]]
    th = math.radians(30.0)
    c, s = math.cos(th), math.sin(th)
    assert np.allclose(frames.world_from_doctor(th), [[c, s, 0], [-s, c, 0], [0, 0, 1]])


@settings(deadline=None)
@given(thetas, st.floats(min_value=-300, max_value=300))
def test_y_w_step_moves_needle_in_ct_as_eq18(theta, dy_w):
    # The synth/calibrate contract: a step Δy_W moves the needle by
    # Δz_CT = -sin θ_r Δy_W and Δx_CT = -cos θ_r Δy_W, so eq. 18 recovers θ_r.
    step_ct = frames.ct_from_world(theta) @ np.array([0.0, dy_w, 0.0])
    assert step_ct[2] == pytest.approx(-math.sin(theta) * dy_w, abs=1e-9)
    assert step_ct[0] == pytest.approx(-math.cos(theta) * dy_w, abs=1e-9)
    assert step_ct[1] == pytest.approx(0.0, abs=1e-9)
    if abs(dy_w) > 1.0 and abs(theta) < math.pi / 2:
        assert -math.asin(step_ct[2] / dy_w) == pytest.approx(theta, abs=1e-9)


def test_vertical_needle_points_down():
    assert np.allclose(frames.direction_from_angles(0.0, 0.0, "ct"), Y)  # +y_CT
    assert np.allclose(frames.direction_from_angles(0.0, 0.0, "doctor"), -Z)


def test_phi_a_tilts_within_ct_plane_towards_plus_x_ct():
    n = frames.direction_from_angles(math.radians(30.0), 0.0, "ct")
    assert n[2] == pytest.approx(0.0)  # stays in the axial (CT) plane
    assert n[0] == pytest.approx(0.5)  # towards +x_CT
    assert n[1] == pytest.approx(math.cos(math.radians(30.0)))


def test_phi_b_is_gantry_tilt_towards_plus_z_ct():
    n = frames.direction_from_angles(0.0, math.radians(10.0), "ct")
    assert n[0] == pytest.approx(0.0)
    assert n[2] == pytest.approx(math.sin(math.radians(10.0)))
    # with both: the needle lies in the CT plane tilted by φ_B about x_CT
    pa, pb = math.radians(40.0), math.radians(-15.0)
    n = frames.direction_from_angles(pa, pb, "ct")
    tilted_plane_normal = np.array([0.0, -math.sin(pb), math.cos(pb)])
    assert float(n @ tilted_plane_normal) == pytest.approx(0.0, abs=1e-12)
    assert math.degrees(math.asin(n[0])) == pytest.approx(40.0)


@settings(deadline=None)
@given(angles, angles)
def test_ct_and_doctor_formulas_are_the_same_vector(pa, pb):
    n_ct = frames.direction_from_angles(pa, pb, "ct")
    n_d = frames.direction_from_angles(pa, pb, "doctor")
    assert np.allclose(frames.doctor_from_ct() @ n_ct, n_d)
    assert np.linalg.norm(n_d) == pytest.approx(1.0)


@settings(deadline=None)
@given(angles, angles, st.sampled_from(["ct", "doctor", "world"]), st.floats(0.1, 50.0))
def test_angles_round_trip(pa, pb, frame, scale):
    n = frames.direction_from_angles(pa, pb, frame) * scale
    got_a, got_b = frames.angles_from_direction(n, frame)
    assert got_a == pytest.approx(pa, abs=1e-9)
    assert got_b == pytest.approx(pb, abs=1e-9)


@pytest.mark.parametrize("bad", [[0, 0, 0], [0, 0, 1], [1, 0, 0], [np.nan, 0, -1]])
def test_angles_from_bad_direction_is_domain_error(bad):
    with pytest.raises(InvalidInputError, match="direction"):
        frames.angles_from_direction(bad, "doctor")


def test_points_round_trip_and_inputs_untouched():
    pts = np.array([[1.0, 2.0, 3.0], [-4.0, 5.0, 6.0]])
    before = pts.copy()
    origin = np.array([10.0, -20.0, 30.0])
    ct = frames.points_to_frame(frames.ct_from_doctor(), pts, source_origin_in_target_mm=origin)
    assert np.allclose(
        ct[0], origin + np.array([-2.0, -3.0, 1.0])
    )  # x_CT=-Y_D, y_CT=-Z_D, z_CT=X_D
    back = frames.points_from_frame(frames.ct_from_doctor(), ct, source_origin_in_target_mm=origin)
    assert np.allclose(back, pts)
    assert np.array_equal(pts, before)


def test_rotate_vectors_rejects_bad_shapes():
    with pytest.raises(InvalidInputError, match="rotation"):
        frames.rotate_vectors(np.eye(2), [1.0, 0.0, 0.0])
    with pytest.raises(InvalidInputError, match="vectors"):
        frames.rotate_vectors(np.eye(3), [1.0, 0.0])
    with pytest.raises(InvalidInputError, match="frame"):
        frames.direction_from_angles(0.0, 0.0, "robot")  # type: ignore[arg-type]


def test_non_finite_angles_are_domain_errors():
    with pytest.raises(InvalidInputError, match="finite"):
        frames.direction_from_angles(float("nan"), 0.0)


# ----------------------------------------------------------------------------- patient position
# The scanner's axes are an HFS patient's LPS: +x across the table, +y down, +z into the gantry.
DOWN, INTO_GANTRY = Y, Z


@pytest.mark.parametrize("code", sorted(frames.PATIENT_POSITIONS))
def test_scanner_from_patient_follows_the_codes_words(code):
    """Each code's words (PS3.3 C.7.3.1.1.2), checked on the patient's axes in scanner axes:
    head first = head into the gantry; supine = face up, so the back (posterior) is down; prone
    = face down; decubitus right = the right side (-left) down; and a proper rotation."""
    m = frames.scanner_from_patient(code)
    left, posterior, head = m[:, 0], m[:, 1], m[:, 2]
    assert frames.is_rotation(m)
    assert head @ INTO_GANTRY == (1.0 if code.startswith("HF") else -1.0)
    lying = code[2:]
    if lying == "S":
        assert posterior @ DOWN == 1.0
    elif lying == "P":
        assert posterior @ DOWN == -1.0
    elif lying == "DR":
        assert -left @ DOWN == 1.0
    else:
        assert left @ DOWN == 1.0
    assert frames.scanner_from_patient(code.lower() + " ") is not None


def test_patient_position_note_hand_derived_cases():
    """HFS is the scanner's frame.  FFS (the patient turned 180° about the vertical): the
    scanner's x and z are the patient's -x and -z.  HFP (turned about the table axis): -x, -y.
    HFDL (left side down): the patient's left (+x_LPS) points down (+y), so y = x_LPS, and the
    posterior (H × L = z × y = -x) points to -x, so x = -y_LPS.  A code outside the standard
    eight is warned of as not turned."""
    assert frames.patient_position_note("HFS") is None
    ffs = frames.patient_position_note("FFS")
    assert ffs is not None and "(x = -x_LPS, y = y_LPS, z = -z_LPS)" in ffs
    hfp = frames.patient_position_note("HFP")
    assert hfp is not None and "(x = -x_LPS, y = -y_LPS, z = z_LPS)" in hfp
    hfdl = frames.patient_position_note("HFDL")
    assert hfdl is not None and "(x = -y_LPS, y = x_LPS, z = z_LPS)" in hfdl
    odd = frames.patient_position_note("SITTING")
    assert odd is not None and "'SITTING'" in odd and "as they are" in odd
    with pytest.raises(ValueError, match="unknown PatientPosition"):
        frames.scanner_from_patient("SITTING")
