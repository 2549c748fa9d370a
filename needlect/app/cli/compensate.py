"""``needlect compensate``: a doctor-frame target turned into the compensated world target and
joint values (:mod:`needlect.compensation`), θ_r given or read from a calibration."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from needlect.app.cli.common import new_command, read_calibration

#: |θ_r| at and beyond which compensation is refused (the robot would face sideways or back)
THETA_R_LIMIT_DEG = 90.0
#: |θ_r| beyond which a robot wheeled in by hand is implausible (a sign or unit mix-up?)
THETA_R_PLAUSIBLE_DEG = 45.0

EPILOG = """\
exit codes:
  0    the target was compensated (a θ_r beyond ±45° is warned of on stderr)
  2    invalid input: |θ_r| >= 90°, a calibration.json without θ_r, a bad robot file, a
       target the robot cannot reach or outside its joint limits
  130  interrupted
  141  the output's reader went away (a closed pipe, e.g. `| head`)
"""


def add(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = new_command(
        sub,
        "compensate",
        "Turn a doctor-frame needle target into a compensated robot world target and joint "
        "values q1..q6 (paper eqs. 19-23 and 12-16).",
        run,
        EPILOG,
    )
    theta = p.add_mutually_exclusive_group(required=True)
    theta.add_argument(
        "--theta-r",
        type=float,
        metavar="DEG",
        help=f"installation angle θ_r in degrees (refused from ±{THETA_R_LIMIT_DEG:g}°, warned "
        f"of beyond ±{THETA_R_PLAUSIBLE_DEG:g}°)",
    )
    theta.add_argument(
        "--calibration",
        metavar="FILE",
        help="take θ_r from a calibration.json written by `needlect calibrate`",
    )
    p.add_argument(
        "--target-d",
        type=float,
        nargs=5,
        required=True,
        metavar=("X", "Y", "Z", "PHI_A", "PHI_B"),
        help="doctor-frame tip target in mm and physical posture angles in deg",
    )
    p.add_argument(
        "--robot",
        metavar="FILE",
        help="robot description TOML (default: the packaged Zerobot file, whose link lengths "
        "are placeholders until measured on the real robot)",
    )
    p.add_argument(
        "--q6", type=float, default=0.0, metavar="MM", help="puncture axis q6 (mm; default: 0)"
    )
    p.add_argument(
        "--json",
        metavar="PATH|-",
        help="also write the result as JSON to PATH; '-' prints it to stdout and nothing else "
        "there",
    )


def _rounded(value: Any, places: int = 9) -> Any:
    """``value`` with every float rounded to ``places`` decimals (no 29.999999999999996 from a
    degree-radian round trip; far finer than any length or angle here means)."""
    if isinstance(value, float):
        return round(value, places) + 0.0  # (no -0.0)
    if isinstance(value, dict):
        return {k: _rounded(v, places) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_rounded(v, places) for v in value]
    return value


def _prediction(calibration: Any, target: Any, phi_a: float, phi_b: float) -> Any:
    """The error to expect at ``target`` from the calibration's uncertainty
    (:func:`needlect.calibrate.predict_target_error`), or None without one."""
    if calibration is None or calibration.rotation_cov_rad2 is None:
        return None
    from needlect.calibrate import predict_target_error

    return predict_target_error(
        target.position_mm,
        rotation_cov_rad2=calibration.rotation_cov_rad2,
        dof=calibration.dof,
        phi_a_deg=phi_a,
        phi_b_deg=phi_b,
    )


def run(args: argparse.Namespace) -> int:
    import math

    from needlect.compensation import NeedleTarget, compensate
    from needlect.errors import InvalidInputError
    from needlect.outputs.write import dumps, write_json_atomic
    from needlect.robot import load_robot

    calibration = read_calibration(args.calibration) if args.calibration is not None else None
    if calibration is not None:
        theta_r, theta_from = calibration.theta_r_deg, calibration.note
    else:
        theta_r, theta_from = args.theta_r, "--theta-r"
    mount = None if calibration is None else calibration.doctor_from_world
    values = [theta_r, *args.target_d, args.q6]
    if not all(math.isfinite(v) for v in values):
        raise InvalidInputError("--theta-r, --target-d and --q6 must be finite numbers")
    if abs(theta_r) >= THETA_R_LIMIT_DEG:
        raise InvalidInputError(
            f"θ_r = {theta_r:g}° ({theta_from}): its magnitude must be below "
            f"{THETA_R_LIMIT_DEG:g}° (a robot turned that far faces sideways or backwards; is "
            "it another angle, or in another unit?)"
        )
    if abs(theta_r) > THETA_R_PLAUSIBLE_DEG:
        print(
            f"needlect compensate: warning: θ_r = {theta_r:g}° is beyond ±"
            f"{THETA_R_PLAUSIBLE_DEG:g}°, more than a robot wheeled in by hand stands turned; "
            "check its sign, unit and source",
            file=sys.stderr,
        )
    if args.json and args.json != "-":
        from pathlib import Path

        from needlect.outputs import check_output_file

        inputs = [Path(f) for f in (args.robot, args.calibration) if f]
        check_output_file(Path(args.json), "--json", inputs=inputs)
    robot = load_robot(args.robot)
    placeholder = args.robot is None
    x, y, z, phi_a, phi_b = args.target_d
    target = NeedleTarget.from_degrees([x, y, z], phi_a, phi_b, "doctor")
    motion = compensate(robot, target, math.radians(theta_r), args.q6, doctor_from_world=mount)
    prediction = _prediction(calibration, target, phi_a, phi_b)
    result = _rounded(
        {
            "robot": robot.source,
            "robot_placeholder": placeholder,
            **motion.to_dict(),
            "theta_r_deg": theta_r,
            "predicted_error": None if prediction is None else prediction.to_dict(),
        }
    )
    if args.json == "-":
        sys.stdout.write(dumps(result))
        return 0
    if args.json:
        write_json_atomic(args.json, result)
    d, w = motion.target_d.to_dict(), motion.target_w.to_dict()
    source = "" if args.calibration is None else f"   (from {theta_from})"
    # as given, or as the calibration's interval is printed (to a thousandth of a degree)
    shown = f"{theta_r:+g}" if args.calibration is None else f"{theta_r:+.3f}"
    print(f"θ_r = {shown}°{source}")
    print(f"robot: {robot.source}")
    if placeholder:
        print(
            "  its link lengths are placeholders until measured on the real robot: the world "
            "target is right, the joint values q1..q6 are not the real robot's (pass --robot "
            "FILE with the measured geometry)"
        )
    print()
    print(f"{'':8}{'x mm':>10}{'y mm':>10}{'z mm':>10}{'φ_A°':>9}{'φ_B°':>9}")
    for label, t, f in (("doctor", d, "d"), ("world", w, "w")):
        mm = [t[f"x_{f}_mm"], t[f"y_{f}_mm"], t[f"z_{f}_mm"]]
        deg = [t["phi_a_deg"], t["phi_b_deg"]]
        print(
            f"{label:8}"
            + "".join(f"{_hundredths(c):>10}" for c in mm)
            + "".join(f"{_hundredths(c):>9}" for c in deg)
        )
    print()
    for name, val in motion.joints.to_dict().items():
        joint, unit = name.split("_")
        print(f"{joint} = {_hundredths(val):>8} {unit}")
    print()
    if prediction is None:
        print(
            "error to expect at this target: not known (θ_r given without its uncertainty; "
            "--calibration CALIBRATION.json gives it)"
        )
    else:
        print(
            f"error to expect at this target (95 %, from the calibration's uncertainty): "
            f"position {prediction.position_95_calibration_mm:.3f} mm, angle "
            f"{prediction.angle_95_calibration_deg:.4f}° (the lever arm from the robot base's "
            f"vertical: {prediction.horizontal_lever_arm_mm:.0f} mm)"
        )
    if args.json:
        print(f"\nwrote {args.json}")
    return 0


def _hundredths(x: float) -> str:
    """``x`` to two decimals, a value that rounds to zero as ``0.00`` (not ``-0.00``)."""
    return f"{round(x, 2) + 0.0:.2f}"
