"""Digital twin of the paper's verification experiments (§V.B, Figs. 13-17): scan plans, pure.

A plan is the list of scans of a ``position-check`` or ``posture-check`` study: for each scan the
doctor-frame command (manifest fields ``commanded_d_mm``, ``phi_a_deg``, ``phi_b_deg``,
``ideal_direction_ct``) and where the needle really is in the CT (tip, root, direction in LPS mm).
The real pose comes from the kinematics, as on the real robot:

1. the doctor-frame target is compensated with the *estimated* installation angle (or not at all:
   θ = 0) and turned into joint values by the inverse kinematics (:mod:`needlect.compensation`);
2. the forward kinematics of those joints gives the tip and direction in the robot world frame;
3. the *true* installation rotation ``doctor_from_world(θ_true)`` and ``ct_from_doctor`` place
   them in the CT, with the doctor frame's origin at ``doctor_origin_ct_mm``.

So an uncompensated plan (or a wrong estimate) leaves tolerance exactly as in the paper, and a
compensated plan with the right θ_r stays inside.  :func:`offset_sweep_plan` plans the §IV.B sweep
the same way (q2 = y_W moved alone), so the whole loop sweep -> θ_r -> compensation -> verification
runs on one kinematic model.  Rendering the poses into DICOM is the job of
the phantom renderer; this module only plans.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from needlect import compensation as cp
from needlect import frames
from needlect import robot as rb
from needlect.errors import InvalidInputError

FloatArray = NDArray[np.float64]
Vec3 = tuple[float, float, float]

#: Fig. 13: along Y_D 0 -> 200 mm per 20 mm; Fig. 14: along X_D 0 -> 100 mm per 10 mm.
POSITION_DEFAULTS: dict[str, tuple[float, float]] = {"y_d": (200.0, 20.0), "x_d": (100.0, 10.0)}
#: Fig. 16: φ_A -80 -> 80 deg per 10 deg; Fig. 17: φ_B -10 -> 10 deg per 2 deg.
POSTURE_DEFAULTS: dict[str, tuple[float, float]] = {"phi_a": (80.0, 10.0), "phi_b": (10.0, 2.0)}


def _v3(v: ArrayLike) -> Vec3:
    a = np.asarray(v, dtype=np.float64).reshape(3)
    return (float(a[0]), float(a[1]), float(a[2]))


@dataclass(frozen=True)
class TwinSetup:
    """The twin's robot, installation and placement in the CT.

    Attributes
    ----------
    theta_r_true_deg:
        the robot's real installation angle (the paper: about -10°).
    theta_r_est_deg:
        the estimate used for compensation, or ``None`` for uncompensated motion.
    robot:
        the robot description (default: the packaged placeholder Zerobot).
    home_d_mm:
        the doctor-frame tip target of the first scan (the start of every motion).
    start_tip_ct_mm:
        where ``home_d_mm`` lies in the CT (LPS mm); fixes the doctor origin in the CT.
    q6_mm:
        the puncture axis, fixed.
    render_length_mm:
        root-to-tip length of the needle to render.
    tilt_x_true_deg, tilt_y_true_deg:
        the robot's real tilts about its x_W and y_W axes (a mount that does not stand level;
        :func:`needlect.calibrate.mount.doctor_from_world_mount`).
    mount_est:
        the estimated whole mount rotation ``doctor_from_world`` (a mount sweep's) used for
        compensation instead of ``theta_r_est_deg`` alone, or ``None``.
    """

    theta_r_true_deg: float
    theta_r_est_deg: float | None
    robot: rb.RobotDescription
    home_d_mm: Vec3 = (200.0, -100.0, -200.0)
    start_tip_ct_mm: Vec3 = (0.0, 0.0, 0.0)
    q6_mm: float = 0.0
    render_length_mm: float = 100.0
    tilt_x_true_deg: float = 0.0
    tilt_y_true_deg: float = 0.0
    mount_est: tuple[Vec3, ...] | None = None

    def __post_init__(self) -> None:
        for name in ("theta_r_true_deg", "q6_mm", "render_length_mm"):
            if not math.isfinite(getattr(self, name)):
                raise InvalidInputError(f"twin setup: {name} must be finite")
        if self.theta_r_est_deg is not None and not math.isfinite(self.theta_r_est_deg):
            raise InvalidInputError("twin setup: theta_r_est_deg must be finite or None")
        if self.render_length_mm <= 0:
            raise InvalidInputError(
                f"twin setup: render_length_mm must be > 0, got {self.render_length_mm}"
            )
        object.__setattr__(self, "home_d_mm", _v3(self.home_d_mm))
        object.__setattr__(self, "start_tip_ct_mm", _v3(self.start_tip_ct_mm))
        if self.mount_est is not None:
            rows = np.asarray(self.mount_est, dtype=np.float64)
            if rows.shape != (3, 3) or not frames.is_rotation(rows, atol=1e-6):
                raise InvalidInputError("twin setup: mount_est must be a 3x3 rotation")
            object.__setattr__(self, "mount_est", tuple(_v3(r) for r in rows))

    @property
    def doctor_from_world_true(self) -> FloatArray:
        """The robot's real mount: ``Rz(θ_r) · Ry(tilt_y) · Rx(tilt_x)``."""
        from needlect.calibrate.rotations import doctor_from_world_mount

        return doctor_from_world_mount(
            math.radians(self.theta_r_true_deg),
            math.radians(self.tilt_x_true_deg),
            math.radians(self.tilt_y_true_deg),
        )

    @property
    def compensated(self) -> bool:
        """True when motions are compensated with an estimated θ_r or mount."""
        return self.theta_r_est_deg is not None or self.mount_est is not None

    @property
    def doctor_origin_ct_mm(self) -> FloatArray:
        """Where Σ_D's (and Σ_W's) origin lies in the CT, LPS mm."""
        return np.asarray(self.start_tip_ct_mm) - frames.ct_from_doctor() @ np.asarray(
            self.home_d_mm
        )


@dataclass(frozen=True)
class TwinScan:
    """One planned scan: the command (manifest fields) and the real needle pose in CT."""

    label: str
    commanded_d_mm: Vec3
    phi_a_deg: float
    phi_b_deg: float
    ideal_direction_ct: Vec3
    joints: rb.Joints
    tip_ct_mm: Vec3
    root_ct_mm: Vec3
    direction_ct: Vec3

    def manifest_fields(self) -> dict[str, Any]:
        """The ``[[scan]]`` fields of ``study.toml`` for this scan (without the series selector)."""
        return {
            "label": self.label,
            "commanded_d_mm": list(self.commanded_d_mm),
            "phi_a_deg": self.phi_a_deg,
            "phi_b_deg": self.phi_b_deg,
            "ideal_direction_ct": list(self.ideal_direction_ct),
        }

    def truth(self) -> dict[str, Any]:
        """Ground truth for ``truth.json``: the real pose in CT and the joint values."""
        return {
            "label": self.label,
            "tip_ct_mm": list(self.tip_ct_mm),
            "root_ct_mm": list(self.root_ct_mm),
            "direction_ct": list(self.direction_ct),
            "joints": self.joints.to_dict(),
        }


def plan_scan(
    setup: TwinSetup,
    commanded_d_mm: ArrayLike,
    phi_a_deg: float,
    phi_b_deg: float,
    label: str,
) -> TwinScan:
    """Plan one scan: compensate (or not), IK, FK, true installation rotation into the CT.

    Raises
    ------
    InvalidInputError
        when the command needs a joint outside the robot's limits (the joint is named).
    """
    target_d = cp.NeedleTarget.from_degrees(commanded_d_mm, phi_a_deg, phi_b_deg, "doctor")
    theta_cmd = math.radians(setup.theta_r_est_deg) if setup.theta_r_est_deg is not None else 0.0
    motion = cp.compensate(
        setup.robot, target_d, theta_cmd, setup.q6_mm, doctor_from_world=setup.mount_est
    )
    tip_d, dir_d = cp.doctor_pose_from_joints(
        setup.robot,
        motion.joints,
        math.radians(setup.theta_r_true_deg),
        doctor_from_world=setup.doctor_from_world_true,
    )
    ct_from_d = frames.ct_from_doctor()
    tip_ct = setup.doctor_origin_ct_mm + ct_from_d @ tip_d
    dir_ct = ct_from_d @ dir_d
    root_ct = tip_ct - setup.render_length_mm * dir_ct
    return TwinScan(
        label=label,
        commanded_d_mm=_v3(target_d.position_mm),
        phi_a_deg=float(phi_a_deg),
        phi_b_deg=float(phi_b_deg),
        ideal_direction_ct=_v3(
            frames.direction_from_angles(target_d.phi_a_rad, target_d.phi_b_rad, "ct")
        ),
        joints=motion.joints,
        tip_ct_mm=_v3(tip_ct),
        root_ct_mm=_v3(root_ct),
        direction_ct=_v3(dir_ct),
    )


def _steps(start: float, stop: float, step: float, what: str) -> list[float]:
    if not (math.isfinite(start) and math.isfinite(stop) and math.isfinite(step)) or step <= 0:
        raise InvalidInputError(f"{what}: need finite values and step > 0, got step {step}")
    n = math.floor((stop - start) / step + 1e-9)
    if n < 0:
        raise InvalidInputError(f"{what}: stop {stop} is before start {start}")
    return [start + i * step for i in range(n + 1)]


def position_check_plan(
    setup: TwinSetup,
    axis: Literal["y_d", "x_d"] = "y_d",
    *,
    stop_mm: float | None = None,
    step_mm: float | None = None,
    phi_a_deg: float = 0.0,
    phi_b_deg: float = 0.0,
) -> list[TwinScan]:
    """The position check of Figs. 13-14: move the tip along Y_D (or X_D) from ``home_d_mm``.

    Defaults: Y_D 0 -> 200 mm per 20 mm, X_D 0 -> 100 mm per 10 mm, vertical needle.
    """
    if axis not in POSITION_DEFAULTS:
        raise InvalidInputError(f"axis: expected 'y_d' or 'x_d', got {axis!r}")
    d_stop, d_step = POSITION_DEFAULTS[axis]
    offsets = _steps(
        0.0, d_stop if stop_mm is None else stop_mm, d_step if step_mm is None else step_mm, axis
    )
    unit = np.array([0.0, 1.0, 0.0]) if axis == "y_d" else np.array([1.0, 0.0, 0.0])
    home = np.asarray(setup.home_d_mm)
    return [
        plan_scan(setup, home + off * unit, phi_a_deg, phi_b_deg, f"{axis}_{off:+07.1f}mm")
        for off in offsets
    ]


def posture_check_plan(
    setup: TwinSetup,
    angle: Literal["phi_a", "phi_b"] = "phi_a",
    *,
    limit_deg: float | None = None,
    step_deg: float | None = None,
) -> list[TwinScan]:
    """The posture check of Figs. 16-17: rotate φ_A (or φ_B) about the tip at ``home_d_mm``.

    Defaults: φ_A -80 -> 80° per 10° (φ_B = 0), φ_B -10 -> 10° per 2° (φ_A = 0).
    """
    if angle not in POSTURE_DEFAULTS:
        raise InvalidInputError(f"angle: expected 'phi_a' or 'phi_b', got {angle!r}")
    d_lim, d_step = POSTURE_DEFAULTS[angle]
    lim = d_lim if limit_deg is None else limit_deg
    values = _steps(-lim, lim, d_step if step_deg is None else step_deg, angle)
    scans = []
    for v in values:
        pa, pb = (v, 0.0) if angle == "phi_a" else (0.0, v)
        scans.append(plan_scan(setup, setup.home_d_mm, pa, pb, f"{angle}_{v:+06.1f}deg"))
    return scans


@dataclass(frozen=True)
class SweepScan:
    """One planned scan of the offset sweep (§IV.B): the robot's own y_W axis moved by y_w_mm."""

    label: str
    y_w_mm: float
    joints: rb.Joints
    tip_ct_mm: Vec3
    root_ct_mm: Vec3
    direction_ct: Vec3

    def manifest_fields(self) -> dict[str, Any]:
        """The ``[[scan]]`` fields of ``study.toml`` (without the series selector)."""
        return {"label": self.label, "y_w_mm": self.y_w_mm}

    def truth(self) -> dict[str, Any]:
        """Ground truth for ``truth.json``."""
        return {
            "label": self.label,
            "tip_ct_mm": list(self.tip_ct_mm),
            "root_ct_mm": list(self.root_ct_mm),
            "direction_ct": list(self.direction_ct),
            "joints": self.joints.to_dict(),
        }


def offset_sweep_plan(
    setup: TwinSetup,
    *,
    stop_mm: float = 200.0,
    step_mm: float = 20.0,
    phi_a_deg: float = 0.0,
    phi_b_deg: float = 0.0,
) -> list[SweepScan]:
    """The installation-offset sweep of §IV.B / Fig. 12: q2 (the robot's y_W) 0 -> 200 per 20 mm.

    The start pose is ``home_d_mm`` (compensated with the estimate if the setup has one); every
    scan adds ``y_w_mm`` to q2 alone, so the CT sees ``Δz_CT = -sin θ_true · y_w_mm`` (eq. 18).
    """
    start = plan_scan(setup, setup.home_d_mm, phi_a_deg, phi_b_deg, "start")
    ct_from_w = frames.ct_from_world(math.radians(setup.theta_r_true_deg))
    origin = setup.doctor_origin_ct_mm
    scans = []
    for y in _steps(0.0, stop_mm, step_mm, "y_w"):
        q = replace(start.joints, q2_mm=start.joints.q2_mm + y)
        rb.check_joint_limits(setup.robot, q)
        pose = rb.forward(setup.robot, q)
        tip_ct = origin + ct_from_w @ pose.tip_mm
        dir_ct = ct_from_w @ pose.direction
        scans.append(
            SweepScan(
                label=f"y_w_{y:+07.1f}mm",
                y_w_mm=float(y),
                joints=q,
                tip_ct_mm=_v3(tip_ct),
                root_ct_mm=_v3(tip_ct - setup.render_length_mm * dir_ct),
                direction_ct=_v3(dir_ct),
            )
        )
    return scans


def needles_ct(plan: Sequence[TwinScan] | Sequence[SweepScan]) -> list[tuple[Vec3, Vec3]]:
    """``(tip_ct_mm, root_ct_mm)`` of every planned scan, for the renderer."""
    return [(s.tip_ct_mm, s.root_ct_mm) for s in plan]
