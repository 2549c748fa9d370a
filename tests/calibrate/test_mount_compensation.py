"""Compensating a tilted mount: θ_r alone against the whole mount, on the digital twin."""

from __future__ import annotations

import math

import numpy as np
import pytest

from needlect import frames
from needlect import robot as rb
from needlect.calibrate.rotations import doctor_from_world_mount
from needlect.synth import twin

ROBOT = rb.default_robot()
THETA, TILT_X, TILT_Y = -10.08, 0.4, -0.3


def _setup(**kw: object) -> twin.TwinSetup:
    return twin.TwinSetup(  # type: ignore[arg-type]
        theta_r_true_deg=THETA, robot=ROBOT, tilt_x_true_deg=TILT_X, tilt_y_true_deg=TILT_Y, **kw
    )


def _errors(setup: twin.TwinSetup, target_d: tuple[float, float, float]) -> tuple[float, float]:
    """Position (mm) and angle (deg) error of the needle commanded to ``target_d``, vertical."""
    scan = twin.plan_scan(setup, target_d, 0.0, 0.0, "t")
    real_d = frames.doctor_from_ct() @ (np.asarray(scan.tip_ct_mm) - setup.doctor_origin_ct_mm)
    ideal = np.asarray(scan.ideal_direction_ct)
    angle = math.degrees(math.acos(min(1.0, float(np.dot(scan.direction_ct, ideal)))))
    return float(np.linalg.norm(real_d - np.asarray(target_d))), angle


def test_the_whole_mount_compensates_what_theta_r_alone_leaves() -> None:
    mount = doctor_from_world_mount(*map(math.radians, (THETA, TILT_X, TILT_Y)))
    full = _setup(theta_r_est_deg=None, mount_est=tuple(map(tuple, mount)))
    theta_only = _setup(theta_r_est_deg=THETA)
    target = (200.0, -100.0, -200.0)
    pos_full, ang_full = _errors(full, target)
    pos_theta, ang_theta = _errors(theta_only, target)
    assert pos_full < 1e-6 and ang_full < 1e-6
    # the tilts' share: 0.5° of tilt over a lever arm of about 300 mm is about 2.6 mm
    tilt = math.hypot(TILT_X, TILT_Y)
    lever = float(np.linalg.norm(target))
    assert pos_theta == pytest.approx(math.radians(tilt) * lever, rel=0.5)
    assert ang_theta == pytest.approx(tilt, rel=0.05)


def test_theta_r_alone_errs_more_the_further_the_target() -> None:
    theta_only = _setup(theta_r_est_deg=THETA)
    near = _errors(theta_only, (50.0, -20.0, -50.0))[0]
    far = _errors(theta_only, (200.0, -100.0, -200.0))[0]
    assert far > 3.0 * near


def test_a_level_mount_is_the_papers_case() -> None:
    level = twin.TwinSetup(theta_r_true_deg=THETA, theta_r_est_deg=THETA, robot=ROBOT)
    pos, ang = _errors(level, (200.0, -100.0, -200.0))
    assert pos < 1e-6 and ang < 1e-6
