"""Installation angle offset compensation (paper §IV.C, eqs. 19-23), pure functions.

A doctor-frame target (tip position and physical posture φ_A, φ_B in Σ_D) is turned into the
robot world frame Σ_W by rotating the position (eq. 20) and the needle direction (eq. 21) with
``world_from_doctor(θ_r) = Rz(θ_r)^-1`` (eq. 19), then the world-frame angles φ_A*, φ_B* are
recovered from the rotated direction in the *same* physical convention (eqs. 22-23 are that
recovery in the paper's eq. 3 convention).  The joint targets follow from the inverse
kinematics of :mod:`needlect.robot` (eqs. 12-16), which is fed the direction vector (through the
robot's eq. 3 angles), so the angle-convention conflict of the paper never enters the result.

"Uncompensated" motion is the same computation with θ_r = 0: the doctor-frame target is handed
to the robot as if Σ_W were Σ_D.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from needlect import frames
from needlect import robot as rb
from needlect.errors import InvalidInputError

FloatArray = NDArray[np.float64]
TargetFrame = Literal["doctor", "world"]


@dataclass(frozen=True)
class NeedleTarget:
    """A needle tip position and physical posture in the doctor or the robot world frame.

    Attributes
    ----------
    position_mm:
        tip position ``(x, y, z)`` in ``frame``, mm (read-only array).
    phi_a_rad, phi_b_rad:
        physical posture angles (:func:`needlect.frames.direction_from_angles`), radians.
    frame:
        ``"doctor"`` (Σ_D) or ``"world"`` (Σ_W).
    """

    position_mm: FloatArray
    phi_a_rad: float
    phi_b_rad: float
    frame: TargetFrame = "doctor"

    def __post_init__(self) -> None:
        p = np.array(self.position_mm, dtype=np.float64).reshape(-1)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise InvalidInputError(
                f"{self.frame} target position: expected 3 finite values (mm), got {p.tolist()}"
            )
        for name, val in (("phi_a", self.phi_a_rad), ("phi_b", self.phi_b_rad)):
            if not (math.isfinite(val) and abs(val) < math.pi / 2):
                raise InvalidInputError(
                    f"{self.frame} target {name} = {math.degrees(val):.6g} deg: must lie strictly "
                    "inside (-90, 90) deg"
                )
        if self.frame not in ("doctor", "world"):
            raise InvalidInputError(f"target frame: expected 'doctor' or 'world', got {self.frame}")
        p.flags.writeable = False
        object.__setattr__(self, "position_mm", p)

    @classmethod
    def from_degrees(
        cls,
        position_mm: ArrayLike,
        phi_a_deg: float,
        phi_b_deg: float,
        frame: TargetFrame = "doctor",
    ) -> NeedleTarget:
        """Build a target from angles in degrees (the CLI/manifest unit)."""
        return cls(
            np.asarray(position_mm, dtype=np.float64),
            math.radians(phi_a_deg),
            math.radians(phi_b_deg),
            frame,
        )

    @property
    def direction(self) -> FloatArray:
        """Unit needle direction (root -> tip) in ``frame``."""
        return frames.direction_from_angles(self.phi_a_rad, self.phi_b_rad, self.frame)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict, units and frame in the names."""
        f = "d" if self.frame == "doctor" else "w"
        x, y, z = (float(v) for v in self.position_mm)
        return {
            f"x_{f}_mm": x,
            f"y_{f}_mm": y,
            f"z_{f}_mm": z,
            "phi_a_deg": math.degrees(self.phi_a_rad),
            "phi_b_deg": math.degrees(self.phi_b_rad),
            f"direction_{f}": [float(v) for v in self.direction],
        }


def _checked_rotation(matrix: ArrayLike) -> FloatArray:
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape != (3, 3) or not frames.is_rotation(m, atol=1e-6):
        raise InvalidInputError("doctor_from_world: expected a 3x3 rotation (orthonormal, det +1)")
    return m


def world_target_from_doctor(
    target_d: NeedleTarget, theta_r_rad: float, *, doctor_from_world: ArrayLike | None = None
) -> NeedleTarget:
    """Eqs. 20-23: a doctor-frame target seen from the robot world frame.

    Position and direction are rotated by ``world_from_doctor(θ_r)`` (or, for a whole mount
    calibrated by a mount sweep, by the transpose of its ``doctor_from_world``,
    :mod:`needlect.calibrate.mount`); φ_A*, φ_B* are recovered from the rotated direction in
    the same physical convention.
    """
    if target_d.frame != "doctor":
        raise InvalidInputError(f"expected a doctor-frame target, got a {target_d.frame} target")
    if not math.isfinite(theta_r_rad):
        raise InvalidInputError(f"theta_r: expected a finite angle, got {theta_r_rad}")
    w_from_d = (
        frames.world_from_doctor(theta_r_rad)
        if doctor_from_world is None
        else _checked_rotation(doctor_from_world).T
    )
    position_w = w_from_d @ target_d.position_mm  # eq. 20
    direction_w = w_from_d @ target_d.direction  # eq. 21
    phi_a, phi_b = frames.angles_from_direction(direction_w, "world")  # eqs. 22-23
    return NeedleTarget(position_w, phi_a, phi_b, "world")


def doctor_target_from_world(target_w: NeedleTarget, theta_r_rad: float) -> NeedleTarget:
    """The inverse of :func:`world_target_from_doctor`."""
    if target_w.frame != "world":
        raise InvalidInputError(f"expected a world-frame target, got a {target_w.frame} target")
    d_from_w = frames.doctor_from_world(theta_r_rad)
    phi_a, phi_b = frames.angles_from_direction(d_from_w @ target_w.direction, "doctor")
    return NeedleTarget(d_from_w @ target_w.position_mm, phi_a, phi_b, "doctor")


@dataclass(frozen=True)
class CompensatedMotion:
    """Everything the compensation computes for one doctor-frame target.

    Attributes
    ----------
    theta_r_rad:
        the installation angle used (0 for an uncompensated motion).
    target_d, target_w:
        the target in Σ_D and in Σ_W.
    phi_a_eq3_rad, phi_b_eq3_rad:
        the world target's posture in the robot's eq. 3 convention (what eqs. 12-13 take).
    joints:
        the joint targets q1...q6.
    doctor_from_world:
        the whole mount rotation used instead of ``Rz(θ_r)`` (a mount sweep's), else None.
    """

    theta_r_rad: float
    target_d: NeedleTarget
    target_w: NeedleTarget
    phi_a_eq3_rad: float
    phi_b_eq3_rad: float
    joints: rb.Joints
    doctor_from_world: FloatArray | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (degrees, units and frames in the names)."""
        return {
            "theta_r_deg": math.degrees(self.theta_r_rad),
            "target_d": self.target_d.to_dict(),
            "target_w": self.target_w.to_dict(),
            "robot_eq3_angles": {
                "phi_a_eq3_deg": math.degrees(self.phi_a_eq3_rad),
                "phi_b_eq3_deg": math.degrees(self.phi_b_eq3_rad),
            },
            "joints": self.joints.to_dict(),
            "doctor_from_world": (
                None
                if self.doctor_from_world is None
                else [[float(v) for v in row] for row in self.doctor_from_world]
            ),
        }


def compensate(
    robot: rb.RobotDescription,
    target_d: NeedleTarget,
    theta_r_rad: float,
    q6_mm: float = 0.0,
    *,
    check_limits: bool = True,
    doctor_from_world: ArrayLike | None = None,
) -> CompensatedMotion:
    """Doctor-frame target -> world-frame target (eqs. 20-23) -> joint targets (eqs. 12-16).

    Parameters
    ----------
    robot:
        the robot description.
    target_d:
        tip position and physical posture in Σ_D.
    theta_r_rad:
        installation angle offset θ_r (radians); 0 gives the uncompensated motion.
    q6_mm:
        the puncture axis (fixed, known).
    check_limits:
        raise :class:`InvalidInputError` naming the joint when a joint leaves its limits.
    doctor_from_world:
        the whole mount rotation (a mount sweep's ``doctor_from_world``), used instead of
        ``Rz(θ_r)``; ``theta_r_rad`` is then only reported.
    """
    mount = None if doctor_from_world is None else _checked_rotation(doctor_from_world)
    target_w = world_target_from_doctor(target_d, theta_r_rad, doctor_from_world=mount)
    phi_a_eq3, phi_b_eq3 = rb.eq3_angles_from_direction(robot.alpha3_sign, target_w.direction)
    joints = rb.inverse(
        robot, target_w.position_mm, phi_a_eq3, phi_b_eq3, q6_mm, check_limits=check_limits
    )
    return CompensatedMotion(
        theta_r_rad, target_d, target_w, phi_a_eq3, phi_b_eq3, joints, doctor_from_world=mount
    )


def doctor_pose_from_joints(
    robot: rb.RobotDescription,
    q: rb.Joints,
    theta_r_rad: float,
    *,
    doctor_from_world: ArrayLike | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Where the needle really is in Σ_D for joints ``q`` when the robot sits at ``θ_r`` (or on
    a mount rotated by ``doctor_from_world``).

    Returns
    -------
    tip_d_mm, direction_d:
        FK tip and unit direction (root -> tip), rotated by ``doctor_from_world(θ_r)``.
    """
    pose = rb.forward(robot, q)
    d_from_w = (
        frames.doctor_from_world(theta_r_rad)
        if doctor_from_world is None
        else _checked_rotation(doctor_from_world)
    )
    return d_from_w @ pose.tip_mm, d_from_w @ pose.direction
