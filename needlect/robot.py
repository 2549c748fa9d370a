"""Zerobot kinematics (paper §III): DH table, forward kinematics, inverse kinematics.

Everything here is a pure function of a :class:`RobotDescription` and joint values; the only
file access is :func:`load_robot`, which reads a robot description TOML.

Frames and conventions
----------------------
* Σ_0 is the robot base frame of Table I; needlect calls it the robot *world* frame Σ_W
  (:mod:`needlect.frames`).  Its z axis is vertical, up: the needle at ``q4 = q5 = 0`` points
  along -z_0.
* Table I is in Craig's *modified* DH convention: row ``i`` is
  ``Rx(α_{i-1}) · Dx(a_{i-1}) · Rz(θ_i) · Dz(d_i)``.  With ``6_T_E = Dx(l7) · Dz(l9 + l_E)``
  the product reproduces eq. 1's rotation and eq. 6's position exactly, for both α3 = ±90°.
* l7 and l9 (eq. 1) come from no row of Table I; needlect keeps them as optional end-effector
  offsets, default 0 (then eq. 1 is eq. 6).  l9 lies along the needle axis (as in eq. 1); l7 is
  taken along the needle frame's first axis x_E (eq. 1's printed l7 terms are not the image of
  any single offset; see docs/kinematics.md).
* Joint values: q1, q2, q3, q6 in mm, q4, q5 in radians (degrees only at the edges).
* The robot's own posture angles φ_A, φ_B (eqs. 3-5, here ``phi_a_eq3_rad``/``phi_b_eq3_rad``)
  parametrise the needle direction in Σ_0 as
  ``n_0 = [S_α3 sin φ_A, S_α3 cos φ_A sin φ_B, -cos φ_A cos φ_B]``.  They are *not* the physical
  CT-plane/gantry angles of :mod:`needlect.frames` (the paper's conflict between eq. 3 and
  Figs. 8-9); :mod:`needlect.compensation` goes through the direction vector, never through
  the angle names.
* Inverse kinematics uses eqs. 14-16 and eqs. 12-13 *corrected*: as printed they swap φ_A and
  φ_B; the inverse of eqs. 4-5 is ``tan q4 = tan φ_A / cos φ_B`` and
  ``tan q5 = cos q4 · tan φ_B``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from needlect.errors import InvalidInputError
from needlect.limits import MAX_ABS_ROBOT_VALUE

FloatArray = NDArray[np.float64]

JOINT_NAMES = ("q1", "q2", "q3", "q4", "q5", "q6")
#: which joints are rotations (stored in radians, written in degrees)
ROTARY_JOINTS = frozenset({"q4", "q5"})
_LINK_KEYS = ("l1_mm", "l2_mm", "l3_mm", "l7_mm", "l9_mm", "needle_length_mm")
_LIMIT_KEYS = ("q1_mm", "q2_mm", "q3_mm", "q4_deg", "q5_deg", "q6_mm")
_TOP_KEYS = frozenset({"name", "alpha3_deg", "links", "joint_limits"})
_LIMIT_TOL = 1e-9


@dataclass(frozen=True)
class RobotDescription:
    """Geometry and joint limits of a Zerobot-like robot (Table I and Fig. 7).

    Attributes
    ----------
    name:
        free text.
    alpha3_sign:
        ``+1`` or ``-1``: the semifixed axis α3 = ±90° (so ``S_α3 = alpha3_sign``, ``C_α3 = 0``).
    l1_mm, l2_mm, l3_mm:
        link lengths of Table I (``d4 = l1``, ``a4 = l2``, ``d3 = q3 - l3``).
    l7_mm, l9_mm:
        optional end-effector offsets of eq. 1 (default 0; see module docstring).
    needle_length_mm:
        l_E, the translation along the needle from frame 6 to the tip.
    q_min, q_max:
        joint limits in internal units (mm for q1, q2, q3, q6; radians for q4, q5).
    source:
        where the description came from (a file path, or ``"<defaults>"``).
    """

    name: str
    alpha3_sign: int
    l1_mm: float
    l2_mm: float
    l3_mm: float
    needle_length_mm: float
    q_min: tuple[float, float, float, float, float, float]
    q_max: tuple[float, float, float, float, float, float]
    l7_mm: float = 0.0
    l9_mm: float = 0.0
    source: str = "<defaults>"

    def __post_init__(self) -> None:
        if self.alpha3_sign not in (1, -1):
            raise InvalidInputError(
                f"{self.source}: alpha3 must be +90 or -90 deg, got sign {self.alpha3_sign!r}"
            )
        if len(self.q_min) != 6 or len(self.q_max) != 6:
            raise InvalidInputError(f"{self.source}: joint limits need 6 entries (q1..q6)")
        for name, lo, hi in zip(JOINT_NAMES, self.q_min, self.q_max, strict=True):
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise InvalidInputError(
                    f"{self.source}: joint_limits.{name}: need finite min < max, got [{lo}, {hi}]"
                )

    @property
    def alpha3_rad(self) -> float:
        """The semifixed axis angle α3 in radians (±π/2)."""
        return self.alpha3_sign * math.pi / 2.0


@dataclass(frozen=True)
class Joints:
    """Joint values q1...q6 (mm for the linear axes, radians for q4 and q5)."""

    q1_mm: float
    q2_mm: float
    q3_mm: float
    q4_rad: float
    q5_rad: float
    q6_mm: float

    def as_array(self) -> FloatArray:
        """``[q1, q2, q3, q4, q5, q6]`` in internal units."""
        return np.array(
            [self.q1_mm, self.q2_mm, self.q3_mm, self.q4_rad, self.q5_rad, self.q6_mm],
            dtype=np.float64,
        )

    @classmethod
    def from_array(cls, q: ArrayLike) -> Joints:
        """From ``[q1, q2, q3, q4, q5, q6]`` in internal units."""
        a = np.asarray(q, dtype=np.float64).reshape(-1)
        if a.shape != (6,) or not np.all(np.isfinite(a)):
            raise InvalidInputError(f"joints: expected 6 finite values q1..q6, got {a.tolist()}")
        return cls(*(float(v) for v in a))

    def to_dict(self) -> dict[str, float]:
        """JSON-ready dict with the units in the names (degrees for q4, q5)."""
        return {
            "q1_mm": self.q1_mm,
            "q2_mm": self.q2_mm,
            "q3_mm": self.q3_mm,
            "q4_deg": math.degrees(self.q4_rad),
            "q5_deg": math.degrees(self.q5_rad),
            "q6_mm": self.q6_mm,
        }


@dataclass(frozen=True)
class RobotPose:
    """Needle tip position and posture in Σ_0 (the robot world frame), eq. 6.

    ``phi_a_eq3_rad``/``phi_b_eq3_rad`` are the robot's own eq. 3-5 angles, not the physical
    angles of :mod:`needlect.frames`; ``direction`` is the unit needle vector (root -> tip).
    """

    tip_mm: FloatArray
    direction: FloatArray
    phi_a_eq3_rad: float
    phi_b_eq3_rad: float


# --------------------------------------------------------------------------- description file


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise InvalidInputError(f"{where}: expected a number, got {type(value).__name__} {value!r}")
    f = float(value)
    if not math.isfinite(f):
        raise InvalidInputError(f"{where}: expected a finite number, got {value!r}")
    if abs(f) > MAX_ABS_ROBOT_VALUE:
        raise InvalidInputError(
            f"{where}: {f:g} is beyond the limit of ±{MAX_ABS_ROBOT_VALUE:g} (mm or degrees)"
        )
    return f


def robot_from_mapping(data: Mapping[str, Any], source: str = "<mapping>") -> RobotDescription:
    """Build and validate a :class:`RobotDescription` from parsed TOML (see zerobot.toml).

    Every key is checked; unknown keys are rejected (they are usually typos).  Missing
    ``l7_mm``/``l9_mm`` default to 0; everything else is required.
    """
    unknown = sorted(set(data) - _TOP_KEYS)
    if unknown:
        raise InvalidInputError(f"{source}: unknown key(s) {unknown}; expected {sorted(_TOP_KEYS)}")
    name = data.get("name", "unnamed robot")
    if not isinstance(name, str):
        raise InvalidInputError(f"{source}: name: expected a string, got {name!r}")
    if "alpha3_deg" not in data:
        raise InvalidInputError(f"{source}: alpha3_deg is missing (the semifixed axis, +90 or -90)")
    alpha3 = _number(data["alpha3_deg"], f"{source}: alpha3_deg")
    if alpha3 not in (90.0, -90.0):
        raise InvalidInputError(
            f"{source}: alpha3_deg: the semifixed axis must be exactly 90 or -90, got {alpha3}"
        )
    links = data.get("links")
    if not isinstance(links, Mapping):
        raise InvalidInputError(f"{source}: [links] table is missing or not a table")
    unknown = sorted(set(links) - set(_LINK_KEYS))
    if unknown:
        raise InvalidInputError(
            f"{source}: links: unknown key(s) {unknown}; expected {list(_LINK_KEYS)}"
        )
    vals: dict[str, float] = {}
    for key in _LINK_KEYS:
        if key not in links:
            if key in ("l7_mm", "l9_mm"):
                vals[key] = 0.0
                continue
            raise InvalidInputError(f"{source}: links.{key} is missing")
        vals[key] = _number(links[key], f"{source}: links.{key}")
    for key in ("l1_mm", "l2_mm", "l3_mm"):
        if vals[key] < 0:
            raise InvalidInputError(f"{source}: links.{key} must be >= 0 mm, got {vals[key]}")
    if vals["needle_length_mm"] <= 0:
        raise InvalidInputError(
            f"{source}: links.needle_length_mm must be > 0 mm, got {vals['needle_length_mm']}"
        )
    limits = data.get("joint_limits")
    if not isinstance(limits, Mapping):
        raise InvalidInputError(f"{source}: [joint_limits] table is missing or not a table")
    unknown = sorted(set(limits) - set(_LIMIT_KEYS))
    if unknown:
        raise InvalidInputError(
            f"{source}: joint_limits: unknown key(s) {unknown}; expected {list(_LIMIT_KEYS)}"
        )
    q_min: list[float] = []
    q_max: list[float] = []
    for key in _LIMIT_KEYS:
        where = f"{source}: joint_limits.{key}"
        if key not in limits:
            raise InvalidInputError(f"{where} is missing")
        pair = limits[key]
        if not isinstance(pair, Sequence) or isinstance(pair, str) or len(pair) != 2:
            raise InvalidInputError(f"{where}: expected [min, max], got {pair!r}")
        lo, hi = _number(pair[0], where), _number(pair[1], where)
        if not lo < hi:
            raise InvalidInputError(f"{where}: min must be < max, got [{lo}, {hi}]")
        if key.endswith("_deg"):
            if lo <= -90.0 or hi >= 90.0:
                raise InvalidInputError(
                    f"{where}: rotation limits must lie strictly inside (-90, 90) deg "
                    f"(the range of eqs. 12-13), got [{lo}, {hi}]"
                )
            lo, hi = math.radians(lo), math.radians(hi)
        q_min.append(lo)
        q_max.append(hi)
    return RobotDescription(
        name=name,
        alpha3_sign=1 if alpha3 > 0 else -1,
        l1_mm=vals["l1_mm"],
        l2_mm=vals["l2_mm"],
        l3_mm=vals["l3_mm"],
        l7_mm=vals["l7_mm"],
        l9_mm=vals["l9_mm"],
        needle_length_mm=vals["needle_length_mm"],
        q_min=(q_min[0], q_min[1], q_min[2], q_min[3], q_min[4], q_min[5]),
        q_max=(q_max[0], q_max[1], q_max[2], q_max[3], q_max[4], q_max[5]),
        source=source,
    )


def load_robot(path: str | Path | None = None) -> RobotDescription:
    """Read a robot description TOML; ``None`` loads the packaged placeholder ``zerobot.toml``.

    Raises
    ------
    InvalidInputError
        when the file is missing, is not TOML, or a field is invalid (the message names the
        file and the key).
    """
    if path is None:
        ref = resources.files("needlect").joinpath("data/zerobot.toml")
        text = ref.read_text(encoding="utf-8")
        source = "needlect/data/zerobot.toml"
    else:
        from needlect.limits import MAX_ROBOT_BYTES
        from needlect.safeio import read_regular_file

        p = Path(path)
        source = str(p)
        raw = read_regular_file(p, limit_bytes=MAX_ROBOT_BYTES, what="robot description file")
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise InvalidInputError(f"{source}: cannot read robot description: {exc}") from None
    from needlect.safeio import loads_toml

    data = loads_toml(text, source, malformed="not valid TOML")
    return robot_from_mapping(data, source)


def default_robot() -> RobotDescription:
    """The packaged placeholder Zerobot (``needlect/data/zerobot.toml``)."""
    return load_robot(None)


# --------------------------------------------------------------------------- DH forward kinematics


def dh_transform(
    alpha_prev_rad: float, a_prev_mm: float, theta_rad: float, d_mm: float
) -> FloatArray:
    """Craig's modified DH link transform ``Rx(α_{i-1}) · Dx(a_{i-1}) · Rz(θ_i) · Dz(d_i)``."""
    ca, sa = math.cos(alpha_prev_rad), math.sin(alpha_prev_rad)
    ct, st = math.cos(theta_rad), math.sin(theta_rad)
    return np.array(
        [
            [ct, -st, 0.0, a_prev_mm],
            [st * ca, ct * ca, -sa, -sa * d_mm],
            [st * sa, ct * sa, ca, ca * d_mm],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def dh_table(robot: RobotDescription, q: Joints) -> FloatArray:
    """Table I evaluated at ``q``: rows ``(α_{i-1} [rad], a_{i-1} [mm], θ_i [rad], d_i [mm])``."""
    d90 = math.pi / 2.0
    return np.array(
        [
            [0.0, 0.0, 0.0, q.q1_mm],
            [-d90, 0.0, -d90, q.q2_mm],
            [d90, 0.0, 0.0, q.q3_mm - robot.l3_mm],
            [robot.alpha3_rad, 0.0, math.pi + q.q4_rad, robot.l1_mm],
            [-d90, robot.l2_mm, d90 + q.q5_rad, 0.0],
            [d90, 0.0, 0.0, q.q6_mm],
        ]
    )


def world_from_needle_dh(robot: RobotDescription, q: Joints) -> FloatArray:
    """``0_T_E`` as the product of the Table I link transforms and ``6_T_E`` (eq. 1), 4x4."""
    m = np.eye(4)
    for alpha, a, theta, d in dh_table(robot, q):
        m = m @ dh_transform(float(alpha), float(a), float(theta), float(d))
    tool = np.eye(4)
    tool[0, 3] = robot.l7_mm
    tool[2, 3] = robot.l9_mm + robot.needle_length_mm
    return np.asarray(m @ tool, dtype=np.float64)


def world_from_needle(robot: RobotDescription, q: Joints) -> FloatArray:
    """``0_T_E`` in closed form: eq. 1's rotation and eq. 6's position (plus l7, l9), 4x4."""
    s = float(robot.alpha3_sign)
    s4, c4 = math.sin(q.q4_rad), math.cos(q.q4_rad)
    s5, c5 = math.sin(q.q5_rad), math.cos(q.q5_rad)
    rot = np.array(
        [
            [-s4 * s5 * s, c4 * s, s4 * c5 * s],
            [c5 * s, 0.0, s5 * s],
            [c4 * s5, s4, -c4 * c5],
        ]
    )
    reach = q.q6_mm + robot.l9_mm + robot.needle_length_mm
    tip = np.array(
        [
            robot.l3_mm - q.q3_mm + robot.l2_mm * s4 * s + reach * s4 * c5 * s,
            reach * s5 * s + q.q2_mm - robot.l1_mm * s,
            q.q1_mm - robot.l2_mm * c4 - reach * c4 * c5,
        ]
    )
    tip = tip + robot.l7_mm * rot[:, 0]
    m = np.eye(4)
    m[:3, :3] = rot
    m[:3, 3] = tip
    return m


def needle_direction_eq2(robot: RobotDescription, q4_rad: float, q5_rad: float) -> FloatArray:
    """Needle direction in Σ_0 from the joints, eq. 2 (third column of eq. 1's rotation)."""
    s = float(robot.alpha3_sign)
    return np.array(
        [
            math.sin(q4_rad) * math.cos(q5_rad) * s,
            math.sin(q5_rad) * s,
            -math.cos(q4_rad) * math.cos(q5_rad),
        ]
    )


def direction_from_eq3_angles(alpha3_sign: int, phi_a_rad: float, phi_b_rad: float) -> FloatArray:
    """Needle direction in Σ_0 from the robot's eq. 3 angles:
    ``[S_α3 sin φ_A, S_α3 cos φ_A sin φ_B, -cos φ_A cos φ_B]``."""
    s = float(alpha3_sign)
    sa, ca = math.sin(phi_a_rad), math.cos(phi_a_rad)
    return np.array([s * sa, s * ca * math.sin(phi_b_rad), -ca * math.cos(phi_b_rad)])


def eq3_angles_from_direction(alpha3_sign: int, direction: ArrayLike) -> tuple[float, float]:
    """Invert eq. 3: the robot's ``(φ_A, φ_B)`` of a needle direction in Σ_0 (radians).

    Raises
    ------
    InvalidInputError
        if the direction is zero, non-finite or does not point downwards (-z_0 component <= 0),
        which no joint setting of eqs. 12-13 can reach.
    """
    v = np.asarray(direction, dtype=np.float64).reshape(-1)
    if v.shape != (3,) or not np.all(np.isfinite(v)) or float(np.linalg.norm(v)) == 0.0:
        raise InvalidInputError(f"needle direction: expected a finite non-zero 3-vector, got {v}")
    v = v / float(np.linalg.norm(v))
    s = float(alpha3_sign)
    down = -float(v[2])
    if down <= 1e-12:
        raise InvalidInputError(
            f"needle direction {v.round(6).tolist()} (robot world frame) does not point "
            "downwards; it is unreachable (q4, q5 are limited to (-90, 90) deg)"
        )
    phi_a = math.asin(float(np.clip(s * v[0], -1.0, 1.0)))
    phi_b = math.atan2(s * float(v[1]), down)
    return phi_a, phi_b


def eq3_angles_from_joints(q4_rad: float, q5_rad: float) -> tuple[float, float]:
    """The robot's posture angles from q4, q5 by eqs. 4-5: ``(φ_A, φ_B)`` in radians."""
    phi_b = math.atan(math.tan(q5_rad) / math.cos(q4_rad))
    phi_a = math.atan(math.cos(phi_b) * math.tan(q4_rad))
    return phi_a, phi_b


def forward(robot: RobotDescription, q: Joints) -> RobotPose:
    """Forward kinematics, eq. 6: tip position and posture in Σ_0.

    Raises
    ------
    InvalidInputError
        if ``|q4|`` or ``|q5|`` reaches 90° (eqs. 4-5 are undefined there).
    """
    for name, val in (("q4", q.q4_rad), ("q5", q.q5_rad)):
        if not abs(val) < math.pi / 2:
            raise InvalidInputError(
                f"{name} = {math.degrees(val):.6g} deg: eqs. 4-5 need |{name}| < 90 deg"
            )
    m = world_from_needle(robot, q)
    phi_a, phi_b = eq3_angles_from_joints(q.q4_rad, q.q5_rad)
    return RobotPose(
        tip_mm=m[:3, 3].copy(),
        direction=m[:3, 2].copy(),
        phi_a_eq3_rad=phi_a,
        phi_b_eq3_rad=phi_b,
    )


# --------------------------------------------------------------------------- inverse kinematics


def check_joint_limits(robot: RobotDescription, q: Joints) -> None:
    """Raise :class:`InvalidInputError` naming the first joint outside its limits."""
    for name, val, lo, hi in zip(JOINT_NAMES, q.as_array(), robot.q_min, robot.q_max, strict=True):
        if lo - _LIMIT_TOL <= float(val) <= hi + _LIMIT_TOL:
            continue
        if name in ROTARY_JOINTS:
            msg = (
                f"{name} = {math.degrees(float(val)):.6g} deg is outside its joint limits "
                f"[{math.degrees(lo):.6g}, {math.degrees(hi):.6g}] deg"
            )
        else:
            msg = (
                f"{name} = {float(val):.6g} mm is outside its joint limits [{lo:.6g}, {hi:.6g}] mm"
            )
        raise InvalidInputError(f"{msg} (robot description {robot.source}); target unreachable")


def wrist_from_eq3_angles(phi_a_rad: float, phi_b_rad: float) -> tuple[float, float]:
    """q4, q5 from the robot's posture angles: eqs. 12-13 corrected (radians).

    ``tan q4 = tan φ_A / cos φ_B`` and ``tan q5 = cos q4 · tan φ_B`` (the exact inverse of
    eqs. 4-5; the printed eqs. 12-13 swap φ_A and φ_B).
    """
    for name, val in (("phi_a", phi_a_rad), ("phi_b", phi_b_rad)):
        if not (math.isfinite(val) and abs(val) < math.pi / 2):
            raise InvalidInputError(
                f"target {name} = {math.degrees(val):.6g} deg (robot eq. 3 angle) is unreachable: "
                "it must lie strictly inside (-90, 90) deg"
            )
    q4 = math.atan(math.tan(phi_a_rad) / math.cos(phi_b_rad))
    q5 = math.atan(math.cos(q4) * math.tan(phi_b_rad))
    return q4, q5


def wrist_from_eq3_angles_as_printed(phi_a_rad: float, phi_b_rad: float) -> tuple[float, float]:
    """Eqs. 12-13 exactly as printed (with φ_A and φ_B swapped).  Kept only to document the
    erratum: it does not invert eqs. 4-5 (see docs/kinematics.md)."""
    q4 = math.atan(math.tan(phi_b_rad) / math.cos(phi_a_rad))
    q5 = math.atan(math.cos(q4) * math.tan(phi_a_rad))
    return q4, q5


def inverse(
    robot: RobotDescription,
    tip_mm: ArrayLike,
    phi_a_eq3_rad: float,
    phi_b_eq3_rad: float,
    q6_mm: float = 0.0,
    *,
    check_limits: bool = True,
) -> Joints:
    """Inverse kinematics, eqs. 12-16 (12-13 corrected), with the puncture axis q6 given.

    Parameters
    ----------
    robot:
        the robot description.
    tip_mm:
        target tip position ``(x*, y*, z*)`` in Σ_0, mm.
    phi_a_eq3_rad, phi_b_eq3_rad:
        target posture in the robot's eq. 3 convention (radians).
    q6_mm:
        the puncture axis, fixed and known (the redundant DOF).
    check_limits:
        raise when a joint leaves its limits (default).

    Raises
    ------
    InvalidInputError
        for an unreachable posture or a joint outside its limits (the message names the joint).
    """
    p = np.asarray(tip_mm, dtype=np.float64).reshape(-1)
    if p.shape != (3,) or not np.all(np.isfinite(p)):
        raise InvalidInputError(f"target tip: expected 3 finite coordinates (mm), got {p.tolist()}")
    if not math.isfinite(q6_mm):
        raise InvalidInputError(f"q6: expected a finite value in mm, got {q6_mm}")
    q4, q5 = wrist_from_eq3_angles(phi_a_eq3_rad, phi_b_eq3_rad)
    s = float(robot.alpha3_sign)
    s4, c4 = math.sin(q4), math.cos(q4)
    s5, c5 = math.sin(q5), math.cos(q5)
    reach = robot.needle_length_mm + q6_mm + robot.l9_mm
    # l7 offset along x_E (zero by default): subtract it from the target before eqs. 14-16.
    x_e = np.array([-s4 * s5 * s, c5 * s, c4 * s5])
    x, y, z = (p - robot.l7_mm * x_e).tolist()
    q1 = z + robot.l2_mm * c4 + reach * c4 * c5  # eq. 14
    q2 = robot.l1_mm * s - reach * s5 * s + y  # eq. 15
    q3 = robot.l2_mm * s4 * s + reach * s4 * c5 * s + robot.l3_mm - x  # eq. 16
    joints = Joints(q1, q2, q3, q4, q5, float(q6_mm))
    if check_limits:
        check_joint_limits(robot, joints)
    return joints


def inverse_from_direction(
    robot: RobotDescription,
    tip_mm: ArrayLike,
    direction: ArrayLike,
    q6_mm: float = 0.0,
    *,
    check_limits: bool = True,
) -> Joints:
    """Inverse kinematics for a target tip and needle direction (root -> tip) in Σ_0."""
    phi_a, phi_b = eq3_angles_from_direction(robot.alpha3_sign, direction)
    return inverse(robot, tip_mm, phi_a, phi_b, q6_mm, check_limits=check_limits)
