"""The ``needlect`` command line: argparse subcommands mapped onto exit codes.

Exit codes (also in ``needlect --help`` and the README):

* 0 success;
* 2 the input is invalid (the message names the file, manifest entry or field);
* 3 the input is valid but the measurement failed (no needle in a scan, fit impossible);
* 130 interrupted.

Each subcommand is a pair of functions: ``_add_<name>(subparsers)`` declares its options and
``_run_<name>(args) -> int`` runs it.  Heavy modules are imported inside the ``_run_`` functions so
``needlect --help`` stays fast.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

from needlect import __version__
from needlect.errors import EXIT_INVALID_INPUT, NeedlectError

EPILOG = """\
exit codes:
  0    success
  2    invalid input (the message names the file, manifest entry or field)
  3    valid input but the measurement failed (no needle found, sweep cannot be fitted)
  130  interrupted
"""

Runner = Callable[[argparse.Namespace], int]


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="needlect",
        description=(
            "Measure a puncture needle in CT scans and calibrate a CT-guided puncture robot's "
            "installation angle offset from them."
        ),
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"needlect {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for add in _SUBCOMMANDS:
        add(sub)
    return parser


def _new_command(
    sub: argparse._SubParsersAction[argparse.ArgumentParser],
    name: str,
    help_text: str,
    runner: Runner,
) -> argparse.ArgumentParser:
    p = sub.add_parser(
        name,
        help=help_text,
        description=help_text,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.set_defaults(_runner=runner)
    return p


# --------------------------------------------------------------------------- subcommands
# (each subcommand adds itself to _SUBCOMMANDS at the bottom of this file)


_SUBCOMMANDS: list[Callable[[argparse._SubParsersAction[argparse.ArgumentParser]], None]] = []


# --- compensate (needlect.compensation) ---
def _add_compensate(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = _new_command(
        sub,
        "compensate",
        "Turn a doctor-frame needle target into a compensated robot world target and joint "
        "values q1..q6 (paper eqs. 19-23 and 12-16).",
        _run_compensate,
    )
    p.add_argument(
        "--theta-r", type=float, required=True, metavar="DEG", help="installation angle (deg)"
    )
    p.add_argument(
        "--target-d",
        type=float,
        nargs=5,
        required=True,
        metavar=("X", "Y", "Z", "PHI_A", "PHI_B"),
        help="doctor-frame tip target in mm and physical posture angles in deg",
    )
    p.add_argument("--robot", metavar="FILE", help="robot description TOML (default: placeholder)")
    p.add_argument("--q6", type=float, default=0.0, metavar="MM", help="puncture axis q6 (mm)")
    p.add_argument("--json", metavar="PATH", help="write the result as JSON ('-' for stdout)")


def _run_compensate(args: argparse.Namespace) -> int:
    import math

    from needlect.compensation import NeedleTarget, compensate
    from needlect.errors import InvalidInputError
    from needlect.report import dumps, write_json_atomic
    from needlect.robot import load_robot

    values = [args.theta_r, *args.target_d, args.q6]
    if not all(math.isfinite(v) for v in values):
        raise InvalidInputError("--theta-r, --target-d and --q6 must be finite numbers")
    robot = load_robot(args.robot)
    x, y, z, phi_a, phi_b = args.target_d
    target = NeedleTarget.from_degrees([x, y, z], phi_a, phi_b, "doctor")
    motion = compensate(robot, target, math.radians(args.theta_r), args.q6)
    result = {"robot": robot.source, **motion.to_dict()}
    if args.json == "-":
        sys.stdout.write(dumps(result))
        return 0
    if args.json:
        write_json_atomic(args.json, result)
    d, w = motion.target_d.to_dict(), motion.target_w.to_dict()
    print(f"theta_r = {args.theta_r:.4f} deg   robot: {robot.source}")
    print(f"{'':8}{'x_mm':>11}{'y_mm':>11}{'z_mm':>11}{'phi_a_deg':>11}{'phi_b_deg':>11}")
    for label, t, f in (("doctor", d, "d"), ("world", w, "w")):
        cells = [t[f"x_{f}_mm"], t[f"y_{f}_mm"], t[f"z_{f}_mm"], t["phi_a_deg"], t["phi_b_deg"]]
        print(f"{label:8}" + "".join(f"{c:11.4f}" for c in cells))
    for name, val in motion.joints.to_dict().items():
        joint, unit = name.split("_")
        print(f"{joint} = {val:10.4f} {unit}")
    return 0


_SUBCOMMANDS.append(_add_compensate)
# --- end compensate ---


# --- inspect (needlect.dicom) ---
def _add_inspect(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = _new_command(
        sub,
        "inspect",
        "List the CT series found under a folder (headers only), the files skipped and why, "
        "and for a study how its scans map onto the series.",
        _run_inspect,
    )
    p.add_argument("folder", metavar="DIR", help="folder to scan recursively")
    p.add_argument(
        "--json",
        metavar="PATH",
        help="write the listing as JSON ('-': to stdout, and nothing else is printed)",
    )


def _inspect_scans(folder: str, index: object) -> list[dict[str, object]]:
    """The ``scans`` part of ``needlect inspect``: how a study's manifest maps onto series.

    LEAD: plug the study mapping in here (``needlect.manifest.load_study`` +
    ``resolve_scans(study, index.series)``) when ``folder/study.toml`` exists.  Until then the
    contract's ``scans`` list is empty.
    """
    return []


def _run_inspect(args: argparse.Namespace) -> int:
    from needlect.dicom import format_index, index_folder
    from needlect.report import dumps, write_json_atomic

    index = index_folder(args.folder)
    result = {**index.to_json(), "scans": _inspect_scans(args.folder, index)}
    if args.json == "-":
        sys.stdout.write(dumps(result))
        return 0
    if args.json:
        write_json_atomic(args.json, result)
    print(format_index(index))
    return 0


_SUBCOMMANDS.append(_add_inspect)
# --- end inspect ---


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI with ``argv`` (default ``sys.argv[1:]``) and return the exit code."""
    parser = _build_parser()
    try:
        args = parser.parse_args(list(argv) if argv is not None else None)
    except SystemExit as exc:  # argparse exits 2 on bad usage and 0 for --help/--version
        return int(exc.code or 0)
    runner: Runner | None = getattr(args, "_runner", None)
    if runner is None:
        parser.print_help(sys.stderr)
        return EXIT_INVALID_INPUT
    try:
        return runner(args)
    except NeedlectError as exc:
        print(f"needlect {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"needlect {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
