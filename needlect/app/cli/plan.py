"""``needlect plan``: θ_r's interval (and the tip error it implies) for a sweep not yet scanned,
or the smallest sweep that reaches a requested precision (:mod:`needlect.calibrate.plan`)."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from needlect.app.cli.common import TAIL_CODES, new_command, positive_int

EPILOG = (
    """\
the model (docs/prediction.md):
  per-scan z SD  from the slice protocol (--thickness-mm, --spacing-mm, --pixel-mm,
                 --noise-hu; the detector's z precision measured on its phantoms), or an
                 earlier calibration's own residuals (--from CALIBRATION.json)
  interval       the sweep's least-squares slope over n scans step mm apart, with the
                 slice-phase harmonics the fit will apply, through eq. 18
  tip error      the interval's half-width times the lever arm (--lever-arm-mm: the
                 target's horizontal distance from the robot base's vertical)

exit codes:
  0    the plan is printed (and written)
  2    invalid input: a protocol outside the model (gapped or overlapping slices, slices
       thinner than 1 mm or thicker than 5 mm: give --from or --z-sd-mm instead), too few
       scans, a precision no sweep of up to --max-scans reaches
"""
    + TAIL_CODES
)


def add(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = new_command(
        sub,
        "plan",
        "Plan an offset sweep before it is scanned: θ_r's confidence interval and the tip error "
        "it implies, from the slice protocol or an earlier calibration; or the smallest sweep "
        "that reaches a precision.",
        run,
        EPILOG,
    )
    p.add_argument("--scans", type=positive_int, default=None, help="scans (default 11)")
    p.add_argument("--step-mm", type=float, default=20.0, help="y_W step (mm; default 20)")
    p.add_argument(
        "--thickness-mm",
        type=float,
        default=None,
        help="slice thickness (mm); the protocol's, unless --from or --z-sd-mm gives the z SD",
    )
    p.add_argument(
        "--spacing-mm", type=float, default=None, help="slice spacing (mm) (default: the thickness)"
    )
    p.add_argument("--pixel-mm", type=float, default=0.8, help="pixel spacing (mm)")
    p.add_argument("--noise-hu", type=float, default=20.0, help="image noise SD (HU)")
    p.add_argument(
        "--from",
        dest="calibration",
        metavar="CALIBRATION.json",
        default=None,
        help="take the per-scan z SD from an earlier calibration's residuals (same protocol)",
    )
    p.add_argument(
        "--z-sd-mm",
        type=float,
        default=None,
        help="the per-scan z SD (mm), instead of the protocol's or --from's",
    )
    p.add_argument(
        "--lever-arm-mm",
        type=float,
        default=None,
        help="the target's horizontal distance from the robot base's vertical (mm); without it "
        "no tip error is given",
    )
    want = p.add_mutually_exclusive_group()
    want.add_argument(
        "--half-width-deg",
        type=float,
        default=None,
        help="find the smallest sweep whose 95 %% interval is this narrow (deg)",
    )
    want.add_argument(
        "--tip-error-mm",
        type=float,
        default=None,
        help="find the smallest sweep whose tip error at --lever-arm-mm is this small (mm)",
    )
    p.add_argument("--max-scans", type=positive_int, default=101, help="the most scans to try")
    p.add_argument(
        "--json",
        metavar="PATH|-",
        default=None,
        help="also write the plan as JSON to PATH; '-' prints it to stdout and nothing else there",
    )


def _z_sd_from(path: str) -> float:
    """An earlier calibration's per-scan residual SD (mm), from its ``residual_rms_mm`` over
    the fit's degrees of freedom."""
    import math

    from needlect.app.cli.common import load_calibration_json
    from needlect.calibrate.predict import fit_dof
    from needlect.errors import InvalidInputError

    doc = load_calibration_json(path, "--from")
    if doc.get("kind") != "offset-sweep":
        raise InvalidInputError(f"--from {path}: not an offset sweep's calibration.json")
    rms, n = doc.get("residual_rms_mm"), doc.get("n_used")
    spc = doc.get("slice_phase_correction") or {}
    if not isinstance(rms, int | float) or not isinstance(n, int) or not math.isfinite(rms):
        raise InvalidInputError(f"--from {path}: no fitted residuals (residual_rms_mm, n_used)")
    dof = fit_dof(n, len(spc.get("harmonics_mm") or ()), spc.get("profile_fwhm_mm") is not None)
    if dof < 1:
        raise InvalidInputError(f"--from {path}: its fit has no degree of freedom")
    return float(rms) * math.sqrt(n / dof)


def run(args: argparse.Namespace) -> int:
    from needlect.calibrate import plan_sweep, smallest_sweep
    from needlect.errors import InvalidInputError
    from needlect.outputs.write import dumps, write_json_atomic

    protocol: dict[str, Any] = {"pixel_mm": args.pixel_mm, "noise_hu": args.noise_hu}
    source = "the slice protocol"
    if args.calibration is not None or args.z_sd_mm is not None:
        if args.calibration is not None and args.z_sd_mm is not None:
            raise InvalidInputError("give --from or --z-sd-mm, not both")
        z_sd = _z_sd_from(args.calibration) if args.calibration else args.z_sd_mm
        protocol["z_sd_mm"] = z_sd
        source = f"{args.calibration}'s residuals" if args.calibration else "--z-sd-mm"
    elif args.thickness_mm is None:
        raise InvalidInputError(
            "give the slice protocol (--thickness-mm, and --spacing-mm if it differs), or an "
            "earlier calibration (--from CALIBRATION.json) or --z-sd-mm"
        )
    if args.thickness_mm is not None:
        protocol |= {"thickness_mm": args.thickness_mm, "spacing_mm": args.spacing_mm}
    if args.half_width_deg is not None or args.tip_error_mm is not None:
        plan = smallest_sweep(
            half_width_95_deg=args.half_width_deg,
            tip_error_95_mm=args.tip_error_mm,
            lever_arm_mm=args.lever_arm_mm,
            n_scans=args.scans,
            step_mm=args.step_mm,
            max_scans=args.max_scans,
            **protocol,
        )
    else:
        plan = plan_sweep(
            n_scans=11 if args.scans is None else args.scans,
            step_mm=args.step_mm,
            lever_arm_mm=args.lever_arm_mm,
            **protocol,
        )
    record = {"z_sd_from": source, **plan.to_dict()}
    if args.json == "-":
        sys.stdout.write(dumps(record))
        return 0
    if args.json:
        write_json_atomic(args.json, record)
    print(
        f"sweep: {plan.n_scans} scans {plan.step_mm:g} mm apart along y_W "
        f"(0 .. {plan.range_mm:g} mm)"
    )
    print(
        f"per-scan z SD: {plan.z_sd_mm:.4f} mm (from {source}); {plan.harmonics} slice-phase "
        f"harmonic(s), {plan.dof} degrees of freedom"
    )
    print(f"θ_r: 95 % interval ± {plan.half_width_95_deg:.4f}° (se {plan.theta_r_se_deg:.4f}°)")
    if plan.tip_error_95_mm is not None:
        print(
            f"tip error it allows at {plan.lever_arm_mm:g} mm from the base's vertical: "
            f"{plan.tip_error_95_mm:.3f} mm"
        )
    if args.json:
        print(f"\nwrote {args.json}")
    return 0
