"""The mount fit (needlect.calibrate.mount) against the twin's known mounts and hand-made cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from needlect import frames
from needlect.calibrate.mount import fit_mount
from needlect.calibrate.rotations import (
    ct_from_world_mount,
    doctor_from_world_mount,
    mount_angles,
    rotation_error_deg,
)
from needlect.errors import InvalidInputError
from needlect.synth.mount import mount_axes_matrix, mount_positions, mount_sweep_plan


def _plan_arrays(plan):  # type: ignore[no-untyped-def]
    pos = np.array([[s.manifest[k] for k in ("x_w_mm", "y_w_mm", "z_w_mm")] for s in plan.scans])
    tips = np.array([s.needles[0].tip_mm for s in plan.scans])
    dirs = np.array([s.needles[0].direction for s in plan.scans])
    return pos, tips, dirs


def test_zero_tilts_are_the_papers_installation_rotation() -> None:
    theta = math.radians(-10.08)
    assert np.allclose(ct_from_world_mount(theta, 0.0, 0.0), frames.ct_from_world(theta))
    # eq. 17-18: moving y_W by 1 mm moves the needle by -sin θ_r in z_CT
    assert ct_from_world_mount(theta, 0.0, 0.0)[2, 1] == pytest.approx(-math.sin(theta))


def test_tilt_signs_follow_the_documented_convention() -> None:
    """tilt_y > 0 dips the +x_W axis (down is +y_CT for a supine patient); tilt_x > 0 raises
    +y_W (up is -y_CT)."""
    dip = ct_from_world_mount(0.0, 0.0, math.radians(0.5)) @ np.array([100.0, 0.0, 0.0])
    assert dip[1] == pytest.approx(100.0 * math.sin(math.radians(0.5)))
    rise = ct_from_world_mount(0.0, math.radians(0.5), 0.0) @ np.array([0.0, 100.0, 0.0])
    assert rise[1] == pytest.approx(-100.0 * math.sin(math.radians(0.5)))


def test_angles_round_trip() -> None:
    for theta, tx, ty in [(-10.08, 0.3, -0.2), (25.0, -2.0, 4.0), (0.0, 0.0, 0.0)]:
        m = doctor_from_world_mount(*map(math.radians, (theta, tx, ty)))
        assert np.degrees(mount_angles(m)) == pytest.approx([theta, tx, ty], abs=1e-9)


def test_noise_free_twin_sweep_gives_the_true_mount() -> None:
    plan = mount_sweep_plan(-10.08, tilt_x_deg=0.3, tilt_y_deg=-0.2, clutter=False)
    pos, tips, dirs = _plan_arrays(plan)
    fit = fit_mount(pos, tips, dirs)
    truth = np.asarray(plan.truth["ct_from_world"])
    assert rotation_error_deg(fit.ct_from_world, truth) < 1e-6
    assert fit.theta_r_deg == pytest.approx(-10.08, abs=1e-6)
    assert fit.tilt_x_deg == pytest.approx(0.3, abs=1e-6)
    assert fit.tilt_y_deg == pytest.approx(-0.2, abs=1e-6)
    assert fit.squareness[0].deviation_deg == pytest.approx(0.0, abs=1e-6)
    assert [a.name for a in fit.axes] == ["x_w", "y_w"]
    assert all(a.scale == pytest.approx(1.0, abs=1e-9) for a in fit.axes)
    # the origin: where the commanded origin puts the tip
    assert fit.origin_ct_mm == pytest.approx(tips[0], abs=1e-6)


def test_free_axes_see_a_robot_that_is_not_square() -> None:
    plan = mount_sweep_plan(5.0, squareness_deg=0.5, clutter=False)
    pos, tips, dirs = _plan_arrays(plan)
    fit = fit_mount(pos, tips, dirs)
    assert fit.squareness_deg == pytest.approx(0.5, abs=1e-6)
    # the axes are found not square, and the mount is the rotation nearest to them
    assert fit.squareness_fitted
    truth = np.asarray(plan.truth["ct_from_world"])
    assert rotation_error_deg(fit.ct_from_world, truth) < 1e-5
    forced = fit_mount(pos, tips, dirs, square_axes=True)
    assert not forced.squareness_fitted
    assert rotation_error_deg(forced.ct_from_world, truth) > 0.05  # square axes bend it
    a = mount_axes_matrix(0.5)
    assert math.degrees(math.acos(a[:, 0] @ a[:, 1])) == pytest.approx(90.5)


def test_the_95_percent_bounds_cover_the_truth() -> None:
    """Anisotropic noise as the detector has it (across the needle 0.02 mm, along it 0.3 mm):
    the rotation's 95 % bound and θ_r's interval hold the truth in about 95 % of sweeps."""
    rng = np.random.default_rng(7)
    rot = ct_from_world_mount(*map(math.radians, (-10.08, 0.3, -0.2)))
    pos = np.array(mount_positions({"x_w": (100.0, 20.0), "y_w": (200.0, 20.0)}), dtype=float)
    u = np.array([math.sin(math.radians(30)), math.cos(math.radians(30)), 0.0])
    across = np.cross(u, [0.0, 0.0, 1.0])
    across /= np.linalg.norm(across)
    basis = np.vstack([across, np.cross(u, across), u])
    hits_rot = hits_theta = 0
    trials = 60
    for _ in range(trials):
        noise = rng.standard_normal((len(pos), 3)) * np.array([0.02, 0.02, 0.3])
        tips = 5.0 + pos @ rot.T + noise @ basis
        fit = fit_mount(pos, tips, np.tile(u, (len(pos), 1)))
        hits_rot += rotation_error_deg(fit.ct_from_world, rot) <= fit.rotation_ci95_deg
        lo, hi = fit.theta_r_ci95_deg
        hits_theta += lo <= -10.08 <= hi
        assert fit.sigma_across_mm == pytest.approx(0.02, rel=0.6)
    assert 0.88 <= hits_rot / trials <= 1.0
    assert 0.88 <= hits_theta / trials <= 1.0


def test_a_sweep_along_one_axis_is_refused_by_name() -> None:
    pos = [(0.0, y, 0.0) for y in range(0, 101, 20)]
    tips = np.array(pos) + 1.0
    with pytest.raises(InvalidInputError, match=r"at least two robot axes.*moved here: y_w"):
        fit_mount(pos, tips, [(0.0, 1.0, 0.0)] * len(pos))


def test_axes_moved_together_are_refused() -> None:
    pos = [(d, d, 0.0) for d in range(0, 101, 20)]
    with pytest.raises(InvalidInputError, match="always move together"):
        fit_mount(pos, np.array(pos) + 1.0, [(0.0, 1.0, 0.0)] * len(pos))


def test_too_few_scans_are_refused() -> None:
    pos = [(0.0, 0.0, 0.0), (10.0, 0.0, 0.0), (0.0, 10.0, 0.0)]
    with pytest.raises(InvalidInputError, match="at least 4 scans"):
        fit_mount(pos, np.array(pos), [(0.0, 1.0, 0.0)] * 3)
