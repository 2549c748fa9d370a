"""``needlect synth``: a synthetic phantom study (:mod:`needlect.synth`), or an offset sweep's or
a verification study's needles rendered into copies of a real series (``--background``)."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from needlect.app.cli.common import (
    TAIL_CODES,
    iso_date,
    new_command,
    progress_printer,
    read_calibration,
)

EPILOG = (
    """\
exit codes:
  0    the study is written
  2    invalid input: an option out of range or in conflict with another, OUT_DIR not
       empty (without --force), an unreadable --background series or --robot file, a
       --background motion that does not fit the series
"""
    + TAIL_CODES
)


#: Transfer syntax short names accepted by ``needlect synth --transfer-syntax`` (or a UID).
TRANSFER_SYNTAXES = {
    "explicit": "1.2.840.10008.1.2.1",
    "deflate": "1.2.840.10008.1.2.1.99",
    "rle": "1.2.840.10008.1.2.5",
    "jpeg-ls": "1.2.840.10008.1.2.4.80",
    "jpeg2000": "1.2.840.10008.1.2.4.90",
    "jpeg-lossless": "1.2.840.10008.1.2.4.70",
    "jpeg-12bit": "1.2.840.10008.1.2.4.51",  # lossy, 12-bit unsigned samples
    "htj2k": "1.2.840.10008.1.2.4.201",  # High-Throughput JPEG 2000, lossless
    "htj2k-lossy": "1.2.840.10008.1.2.4.203",  # High-Throughput JPEG 2000, written lossy
}
#: Study kinds ``needlect synth`` can plan; each maps to a ``needlect.synth`` plan builder.
KINDS = ["offset-sweep", "mount-sweep", "position-check", "posture-check"]


def add(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = new_command(
        sub,
        "synth",
        "Write a synthetic phantom study (DICOM CT series, study.toml, truth.json) with a "
        "partial-volume needle in clutter, e.g. the paper's installation-offset sweep.",
        run,
        EPILOG,
    )
    p.add_argument("out_dir", metavar="OUT_DIR", help="study folder to create")
    p.add_argument("--kind", choices=KINDS, default="offset-sweep", help="experiment")
    p.add_argument("--theta-r-deg", type=float, default=-10.08, help="true θ_r (deg)")
    _add_check_options(p)
    _add_mount_options(p)
    _add_scan_options(p)
    _add_interface_options(p)
    _add_storage_options(p)
    _add_background_options(p)


def _add_mount_options(p: argparse.ArgumentParser) -> None:
    """The robot's mount besides θ_r (the mount sweep, :mod:`needlect.synth.mount`; the
    verification twins stand on it too)."""
    p.add_argument(
        "--mount-tilt-x-deg",
        type=float,
        default=0.0,
        help="mount-sweep and verification kinds: the robot's true tilt about its x_W axis "
        "(deg; docs/mount.md)",
    )
    p.add_argument(
        "--mount-tilt-y-deg",
        type=float,
        default=0.0,
        help="mount-sweep and verification kinds: the robot's true tilt about its y_W axis (deg)",
    )
    p.add_argument(
        "--squareness-deg",
        type=float,
        default=0.0,
        help="mount-sweep: how far the x_W-y_W angle is from 90° (deg)",
    )
    p.add_argument(
        "--needle-tilt-deg",
        type=float,
        default=30.0,
        help="mount-sweep: the needle's tilt from the vertical in the axial plane (deg)",
    )


def _add_check_options(p: argparse.ArgumentParser) -> None:
    """The verification kinds' options (position-check, posture-check): the digital twin
    (:mod:`needlect.synth.checks`)."""
    p.add_argument(
        "--axis",
        choices=["y_d", "x_d", "phi_a", "phi_b"],
        default=None,
        help="position-check: move along y_d (default) or x_d; posture-check: rotate phi_a "
        "(default) or phi_b",
    )
    p.add_argument(
        "--theta-r-est-deg",
        type=float,
        default=None,
        help="estimated θ_r used to compensate the motion (default: the true θ_r)",
    )
    p.add_argument(
        "--calibration",
        metavar="CALIBRATION.json",
        default=None,
        help="verification kinds: compensate the motion with this calibration's θ_r (a mount "
        "sweep's: its whole mount) instead of --theta-r-est-deg",
    )
    comp = p.add_mutually_exclusive_group()
    comp.add_argument(
        "--compensated",
        dest="compensated",
        action="store_true",
        default=True,
        help="compensate the motion with --theta-r-est-deg (default)",
    )
    comp.add_argument(
        "--uncompensated",
        dest="compensated",
        action="store_false",
        help="command the doctor-frame motion as if the robot were not rotated",
    )
    p.add_argument(
        "--stop",
        type=float,
        default=None,
        help="verification kinds: distance in mm (position) or ± limit in deg (posture) "
        "instead of the paper's; mount-sweep: the travel of x_W and y_W each (default 100 "
        "and 200 mm)",
    )
    p.add_argument(
        "--step",
        type=float,
        default=None,
        help="verification kinds: step in mm or deg; mount-sweep: step in mm (default 20)",
    )
    p.add_argument(
        "--needle-length-mm",
        type=float,
        default=None,
        help="verification kinds: rendered needle length (the field of view must hold it; "
        "default 80; mount-sweep 100); --background: root to tip (default 120, shortened "
        "where the field of view ends; one length for a check's scans)",
    )
    p.add_argument("--robot", metavar="FILE", help="robot description TOML (default: placeholder)")


def _add_scan_options(p: argparse.ArgumentParser) -> None:
    """The phantom scan's geometry, slice profile, noise, clipping and clutter."""
    p.add_argument("--rows", type=int, default=512, help="image rows")
    p.add_argument("--cols", type=int, default=512, help="image columns")
    p.add_argument("--pixel-mm", type=float, default=0.8, help="pixel spacing (mm)")
    p.add_argument("--thickness-mm", type=float, default=2.5, help="slice thickness: SSP FWHM")
    p.add_argument(
        "--spacing-mm",
        type=float,
        default=None,
        help="table step between slices (default: "
        "the thickness; smaller overlaps, larger leaves gaps)",
    )
    p.add_argument("--slices", type=int, default=16, help="slices per scan")
    p.add_argument(
        "--ssp",
        choices=["gaussian", "rect", "triangle"],
        default="gaussian",
        help="slice sensitivity profile: the shape of a slice's response along its normal, "
        "its FWHM --thickness-mm",
    )
    p.add_argument(
        "--noise-hu",
        type=float,
        default=None,
        help="noise sigma (HU; default 20; not with --background: the series has its own)",
    )
    clip = p.add_mutually_exclusive_group()
    clip.add_argument("--no-clip", action="store_true", help="do not clip HU at 3071")
    clip.add_argument("--extended-hu", action="store_true", help="clip at 32767 (extended HU)")
    p.add_argument("--streaks", action="store_true", help="add metal streak artefacts")
    p.add_argument(
        "--bevel-deg",
        type=float,
        default=None,
        help="bevel the needle's tip at this angle of its face to the axis (90: cut square, "
        "the default) and say so in study.toml",
    )
    p.add_argument(
        "--gauge",
        type=int,
        default=18,
        metavar="G",
        help="the needle's gauge: its outer diameter by the Birmingham gauge, 14 to 25 (16: "
        "1.651 mm, 20: 0.908 mm); study.toml says the diameter where it is not 18 G's 1.27 mm",
    )
    p.add_argument("--tilt-deg", type=float, default=0.0, help="gantry tilt (deg)")
    p.add_argument("--specks", type=int, default=0, help="small metal specks in the clutter")
    p.add_argument("--no-clutter", action="store_true", help="needle in air, no body or bed")


def _add_interface_options(p: argparse.ArgumentParser) -> None:
    """What a real needle crosses (offset-sweep only;
    :class:`needlect.synth.sweep_interfaces.SweepInterfaces`)."""
    p.add_argument(
        "--skin-entry",
        action="store_true",
        help="a narrower body: the needles enter it from the air where the skin is inclined",
    )
    p.add_argument("--bone-crossing", action="store_true", help="a rib every needle crosses")
    p.add_argument(
        "--tip-in-bone",
        action="store_true",
        help="every tip ends in a vertebral body; with --background: the tips at the height "
        "where the most scans' tips lie in bone (>= 300 HU)",
    )
    p.add_argument(
        "--crossing-metal",
        action="store_true",
        help="two metal implants whose streaks (with --streaks) cross the needles",
    )
    p.add_argument(
        "--wires", action="store_true", help="ECG leads and cerclage wires beside the needles"
    )
    p.add_argument("--stent", action="store_true", help="a stent's mesh beside the tips")
    p.add_argument("--clips", type=int, default=0, help="surgical clips beside the needles")


def _add_storage_options(p: argparse.ArgumentParser) -> None:
    """How the study is stored (layout, scouts, transfer syntax, dates), its seed and --force."""
    p.add_argument(
        "--layout",
        choices=["folders", "flat"],
        default="folders",
        help="one folder per scan, or every series mixed in one folder",
    )
    p.add_argument(
        "--flat-key",
        choices=["series_uid", "series_number"],
        default="series_uid",
        help="how study.toml names a scan in the flat layout",
    )
    p.add_argument("--scouts", action="store_true", help="put a scout image inside each series")
    p.add_argument(
        "--transfer-syntax",
        default="explicit",
        help=f"{', '.join(TRANSFER_SYNTAXES)} or a transfer syntax UID",
    )
    p.add_argument(
        "--acquisition-date",
        type=iso_date,
        default=None,
        metavar="YYYY-MM-DD",
        help="the scans' AcquisitionDate (also their StudyDate and SeriesDate; default: "
        "StudyDate and SeriesDate 2024-01-01, no AcquisitionDate)",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed (output is deterministic)")
    p.add_argument("--force", action="store_true", help="overwrite a non-empty OUT_DIR")


def _add_background_options(p: argparse.ArgumentParser) -> None:
    """``--background SERIES_DIR`` and the options that apply only with it."""
    bg = p.add_argument_group(
        "real background (--background)",
        "render the needles of an offset sweep, a position-check or a posture-check into "
        "copies of a real CT series: its geometry, storage and headers are kept, with new UIDs "
        "(the series is only read); --ssp, --streaks, --theta-r-deg, --needle-length-mm, "
        "--bevel-deg, --gauge, --seed and --force apply, and for the verification kinds their own "
        "options (--axis, --stop, --step, --theta-r-est-deg, --uncompensated, ...); a motion "
        "range not given is the paper's, shrunk where the body is small",
    )
    bg.add_argument(
        "--background",
        metavar="SERIES_DIR",
        help="folder holding one CT series (any geometry and transfer syntax needlect reads)",
    )
    bg.add_argument(
        "--travel-mm",
        type=float,
        default=None,
        help="y_W travel of the sweep (default: the longest of 200, 190, ... 20 mm that fits)",
    )
    bg.add_argument("--scans", type=int, default=11, help="scans in the sweep (default 11)")
    bg.add_argument(
        "--center-x-mm",
        type=float,
        default=None,
        help="x_CT of the sweep's middle needle or the check's tips' middle (default: the "
        "body's centre on the middle slice)",
    )
    bg.add_argument(
        "--center-z-mm",
        type=float,
        default=None,
        help="z_CT of the sweep's middle needle or the check's tips' middle (default: the "
        "middle slice's, moved where the needles do not fit the stack)",
    )
    bg.add_argument(
        "--tip-depth-mm",
        type=float,
        default=None,
        help="tip depth below the skin above it, for the deepest-lying tip (default 30; not "
        "with --tip-in-bone)",
    )
    bg.add_argument(
        "--kernel-sigma-mm",
        type=float,
        default=None,
        help="in-plane blur of the needle (default: 0.35 mm, or 0.4 pixel where more)",
    )


#: ``needlect synth`` options that describe the phantom's scan and do not apply with
#: ``--background`` (the series gives them), with their defaults.
_PHANTOM_ONLY = {
    "rows": 512,
    "cols": 512,
    "pixel_mm": 0.8,
    "thickness_mm": 2.5,
    "spacing_mm": None,
    "slices": 16,
    "tilt_deg": 0.0,
    "specks": 0,
    "no_clutter": False,
    "no_clip": False,
    "extended_hu": False,
    "noise_hu": None,
    "layout": "folders",
    "scouts": False,
    "transfer_syntax": "explicit",
    "skin_entry": False,
    "bone_crossing": False,
    "crossing_metal": False,
    "wires": False,
    "stent": False,
    "clips": 0,
    "acquisition_date": None,
}


#: ``needlect synth`` options that apply only with ``--background``, with their defaults.
_BACKGROUND_ONLY = {
    "travel_mm": None,
    "scans": 11,
    "center_x_mm": None,
    "center_z_mm": None,
    "tip_depth_mm": None,
    "kernel_sigma_mm": None,
}


#: ``needlect synth`` options of the verification kinds (the digital twin), with their
#: defaults: with ``--background`` they do not apply to an offset sweep.
_CHECK_ONLY = {
    "axis": None,
    "theta_r_est_deg": None,
    "calibration": None,
    "compensated": True,
    "stop": None,
    "step": None,
    "robot": None,
    "mount_tilt_x_deg": 0.0,
    "mount_tilt_y_deg": 0.0,
}


def _background_options(args: argparse.Namespace) -> None:
    """Refuses the options that do not apply with ``--background`` for ``args.kind``."""
    from needlect.errors import InvalidInputError

    if args.kind not in ("offset-sweep", "position-check", "posture-check"):
        raise InvalidInputError(
            f"--background: --kind {args.kind} is not written on a real background; give "
            "offset-sweep, position-check or posture-check"
        )
    given = [k for k, v in _PHANTOM_ONLY.items() if getattr(args, k) != v]
    if given:
        names = ", ".join("--" + k.replace("_", "-") for k in given)
        raise InvalidInputError(
            f"--background: {names} do not apply (the series gives the geometry, "
            "storage and noise; the study is written in one folder per scan)"
        )
    if args.kind == "offset-sweep":
        given = [
            "uncompensated" if k == "compensated" else k
            for k, v in _CHECK_ONLY.items()
            if getattr(args, k) != v
        ]
        reason = "they set up the verification kinds (position-check, posture-check)"
    else:
        given = [k for k in ("travel_mm", "scans") if getattr(args, k) != _BACKGROUND_ONLY[k]]
        given += ["tip_in_bone"] if args.tip_in_bone else []
        reason = f"they shape the offset sweep; a {args.kind}'s motion is --axis, --stop and --step"
    if given:
        names = ", ".join("--" + k.replace("_", "-") for k in given)
        raise InvalidInputError(f"--background --kind {args.kind}: {names} do not apply ({reason})")
    if args.tip_in_bone and args.tip_depth_mm is not None:
        raise InvalidInputError(
            "--background: --tip-depth-mm and --tip-in-bone place the tip two ways; give one"
        )


def _background_config(cls: Any, **fields: Any) -> Any:
    """``cls(**fields)`` with the options left unset (None) at the class's defaults, and a value
    the class refuses as invalid input of ``--background``."""
    from needlect.errors import InvalidInputError

    try:
        return cls(**{name: value for name, value in fields.items() if value is not None})
    except ValueError as exc:
        raise InvalidInputError(f"--background: {exc}") from exc


def _background_check_plan(args: argparse.Namespace, volume: Any) -> Any:
    """The verification study's plan on the background ``volume``."""
    from needlect.synth.background_checks import BackgroundCheck, plan_background_check

    setup, axis = _check_setup(args, 120.0)
    check = _background_config(
        BackgroundCheck,
        kind=args.kind,
        axis=axis,
        stop=args.stop,
        step=args.step,
        center_x_mm=args.center_x_mm,
        center_z_mm=args.center_z_mm,
        tip_depth_mm=args.tip_depth_mm,
        needle_length_mm=setup.render_length_mm,
        bevel_deg=args.bevel_deg,
        gauge=args.gauge,
    )
    return plan_background_check(volume, setup, check)


def _background_sweep(args: argparse.Namespace) -> Any:
    """The offset sweep's placement options on a background."""
    from needlect.synth.background_sweep import BackgroundSweep

    return _background_config(
        BackgroundSweep,
        theta_r_deg=args.theta_r_deg,
        travel_mm=args.travel_mm,
        n_scans=args.scans,
        center_x_mm=args.center_x_mm,
        center_z_mm=args.center_z_mm,
        tip_depth_mm=args.tip_depth_mm,
        tip_in_bone=args.tip_in_bone,
        needle_length_mm=args.needle_length_mm,
        bevel_deg=args.bevel_deg,
        gauge=args.gauge,
    )


def _motion_line(plan: Any) -> str:
    """What a verification study on a background moves, and whether its range was shrunk."""
    r = plan.truth["range"]
    axis, unit = plan.truth["axis"], r["unit"]
    span = f"0..{r['stop']:g}" if unit == "mm" else f"±{r['stop']:g}"
    line = f"  motion:   {axis} {span} {unit} per {r['step']:g} {unit}"
    if r["shrunk"]:
        line += (
            f" (the paper's {r['paper_stop']:g} {unit} shrunk to fit the series: {r['why_shrunk']})"
        )
    return line


def _run_synth_background(args: argparse.Namespace) -> int:
    """``needlect synth OUT_DIR --background SERIES_DIR [--kind ...]``."""
    from needlect.errors import InvalidInputError
    from needlect.synth.background import BackgroundRender, read_background
    from needlect.synth.background_study import (
        BackgroundWriteOptions,
        check_destination,
        write_background_study,
    )
    from needlect.synth.background_sweep import plan_background_sweep

    _background_options(args)
    sweep = _background_sweep(args) if args.kind == "offset-sweep" else None
    try:
        render = BackgroundRender(
            ssp=args.ssp, kernel_sigma_mm=args.kernel_sigma_mm, streaks=args.streaks
        )
    except ValueError as exc:
        raise InvalidInputError(f"--background: {exc}") from exc
    check_destination(args.background, args.out_dir)
    background = read_background(args.background)
    plan = (
        plan_background_sweep(background.volume, sweep)
        if sweep is not None
        else _background_check_plan(args, background.volume)
    )
    options = BackgroundWriteOptions(render=render, seed=args.seed, force=args.force)
    written = write_background_study(
        background, plan, args.out_dir, options, progress=progress_printer(sys.stderr.isatty())
    )
    n_files = sum(len(f) for f in written.series_files)
    length = plan.scans[0].needle.length_mm
    if sweep is not None:
        travel = plan.truth["plan"]["travel_mm"]
        what = f"  sweep:    y_W 0..{travel:g} mm, needle {length:.1f} mm"
    else:
        what = f"{_motion_line(plan)}\n  needle:   {length:.1f} mm"
    print(
        f"wrote {plan.kind} study with {len(plan.scans)} scans ({n_files} files) on the "
        f"background {args.background} to {written.root}\n{what}\n"
        f"  manifest: {written.manifest}\n  truth:    {written.truth}"
    )
    return 0


def run(args: argparse.Namespace) -> int:
    from needlect.errors import InvalidInputError
    from needlect.synth.phantom import gauge_diameter_mm
    from needlect.synth.render import RenderOptions
    from needlect.synth.study import StudyWriteOptions, with_bevel, write_study

    try:
        gauge_diameter_mm(args.gauge)
    except ValueError as exc:
        raise InvalidInputError(f"--gauge: {exc}") from None
    if args.background is not None:
        return _run_synth_background(args)
    given = [k for k, v in _BACKGROUND_ONLY.items() if getattr(args, k) != v]
    if given:
        names = ", ".join("--" + k.replace("_", "-") for k in given)
        raise InvalidInputError(f"{names} apply only with --background SERIES_DIR")
    ts = TRANSFER_SYNTAXES.get(args.transfer_syntax, args.transfer_syntax)
    try:
        render = RenderOptions(
            ssp=args.ssp,
            noise_hu=args.noise_hu if args.noise_hu is not None else 20.0,
            clip="none" if args.no_clip else ("extended" if args.extended_hu else "12bit"),
            streaks=args.streaks,
        )
    except ValueError as exc:
        raise InvalidInputError(str(exc)) from exc
    try:
        plan = (
            _synth_sweep_plan(args)
            if args.kind == "offset-sweep"
            else _synth_mount_plan(args)
            if args.kind == "mount-sweep"
            else _synth_check_plan(args)
        )
    except ValueError as exc:  # the phantom's scene does not fit what the options ask for
        fov = f"{args.rows * args.pixel_mm:.0f} x {args.cols * args.pixel_mm:.0f} mm"
        raise InvalidInputError(
            f"--rows {args.rows} --cols {args.cols} --pixel-mm {args.pixel_mm:g} (a field of "
            f"view of {fov}): the phantom does not fit: {exc}"
        ) from None
    if args.bevel_deg is not None:
        plan = with_bevel(plan, args.bevel_deg)
    options = StudyWriteOptions(
        render=render,
        layout=args.layout,
        flat_key=args.flat_key,
        scouts=args.scouts,
        transfer_syntax=ts,
        seed=args.seed,
        force=args.force,
        acquisition_date=(
            None if args.acquisition_date is None else args.acquisition_date.strftime("%Y%m%d")
        ),
    )
    written = write_study(
        plan, args.out_dir, options, progress=progress_printer(sys.stderr.isatty())
    )
    n_files = sum(len(f) for f in written.series_files)
    print(
        f"wrote {plan.kind} study with {len(plan.scans)} scans ({n_files} files) to "
        f"{written.root}\n  manifest: {written.manifest}\n  truth:    {written.truth}"
    )
    return 0


def _check_setup(args: argparse.Namespace, default_length_mm: float) -> tuple[Any, str]:
    """The digital twin (:class:`needlect.synth.twin.TwinSetup`) and the axis of a
    position-check / posture-check for ``needlect synth``, on the phantom or a background."""
    import math

    from needlect.errors import InvalidInputError
    from needlect.robot import load_robot
    from needlect.synth.checks import CHECK_AXES
    from needlect.synth.twin import TwinSetup

    axis = args.axis or CHECK_AXES[args.kind][0]
    if axis not in CHECK_AXES[args.kind]:
        raise InvalidInputError(
            f"--axis: a {args.kind} moves {' or '.join(CHECK_AXES[args.kind])}, got {axis!r}"
        )
    for name in ("theta_r_deg", "theta_r_est_deg", "needle_length_mm", "stop", "step"):
        value = getattr(args, name)
        if value is not None and not math.isfinite(value):
            raise InvalidInputError(f"--{name.replace('_', '-')}: must be finite, got {value}")
    est = args.theta_r_est_deg if args.theta_r_est_deg is not None else args.theta_r_deg
    mount = None
    if args.calibration is not None:
        if args.theta_r_est_deg is not None or not args.compensated:
            raise InvalidInputError(
                "--calibration compensates the motion by the calibration's θ_r (or a mount "
                "sweep's whole mount): give it without --theta-r-est-deg and --uncompensated"
            )
        read = read_calibration(args.calibration, "synth")
        est, mount = read.theta_r_deg, read.doctor_from_world
    setup = TwinSetup(
        theta_r_true_deg=args.theta_r_deg,
        theta_r_est_deg=est if args.compensated and mount is None else None,
        robot=load_robot(args.robot),
        render_length_mm=(
            args.needle_length_mm if args.needle_length_mm is not None else default_length_mm
        ),
        tilt_x_true_deg=args.mount_tilt_x_deg,
        tilt_y_true_deg=args.mount_tilt_y_deg,
        mount_est=None if mount is None else tuple(map(tuple, mount)),
    )
    return setup, axis


def _synth_check_plan(args: argparse.Namespace) -> Any:
    """The digital twin's position-check / posture-check plan for ``needlect synth``."""
    from needlect.errors import InvalidInputError
    from needlect.synth.checks import CheckGeometry, verification_plan

    setup, axis = _check_setup(args, 80.0)
    geometry = CheckGeometry(
        rows=args.rows,
        cols=args.cols,
        pixel_mm=args.pixel_mm,
        thickness_mm=args.thickness_mm,
        spacing_mm=args.spacing_mm,
        min_slices=args.slices,
        clutter=not args.no_clutter,
        gauge=args.gauge,
    )
    if args.tilt_deg or args.specks:
        raise InvalidInputError(
            f"--tilt-deg and --specks are not supported for {args.kind} (offset-sweep only)"
        )
    if _synth_interfaces(args).any:
        raise InvalidInputError(
            "--skin-entry, --bone-crossing, --tip-in-bone, --crossing-metal, --wires, --stent "
            f"and --clips are not supported for {args.kind} (offset-sweep only)"
        )
    return verification_plan(
        setup, args.kind, axis, geometry, stop=args.stop, step=args.step, seed=args.seed
    )


def _synth_interfaces(args: argparse.Namespace) -> Any:
    """The interfaces ``needlect synth``'s options ask for."""
    from needlect.errors import InvalidInputError
    from needlect.synth.sweep_interfaces import SweepInterfaces

    if args.clips < 0:
        raise InvalidInputError(f"--clips: must be >= 0, got {args.clips}")
    return SweepInterfaces(
        skin_entry=args.skin_entry,
        bone_crossing=args.bone_crossing,
        tip_in_bone=args.tip_in_bone,
        crossing_metal=args.crossing_metal,
        wires=args.wires,
        stent=args.stent,
        clips=args.clips,
    )


def _synth_sweep_plan(args: argparse.Namespace) -> Any:
    """The offset-sweep plan for ``needlect synth``."""
    from needlect.synth.sweep import offset_sweep_plan

    return offset_sweep_plan(
        args.theta_r_deg,
        **_stack_options(args),
        tilt_deg=args.tilt_deg,
        n_specks=args.specks,
        interfaces=_synth_interfaces(args),
    )


def _stack_options(args: argparse.Namespace) -> dict[str, Any]:
    """The slice stack, body and seed options the sweep plans share."""
    return {
        "rows": args.rows,
        "cols": args.cols,
        "pixel_mm": args.pixel_mm,
        "thickness_mm": args.thickness_mm,
        "spacing_mm": args.spacing_mm,
        "n_slices": args.slices,
        "clutter": not args.no_clutter,
        "seed": args.seed,
        "gauge": args.gauge,
    }


def _synth_mount_plan(args: argparse.Namespace) -> Any:
    """The mount-sweep plan for ``needlect synth`` (x_W 0..100 and y_W 0..200 mm per 20 mm)."""
    from needlect.errors import InvalidInputError
    from needlect.synth.mount import DEFAULT_TRAVEL_MM, mount_positions, mount_sweep_plan

    if args.tilt_deg or args.specks or _synth_interfaces(args).any:
        raise InvalidInputError(
            "--tilt-deg, --specks and the interface options are not supported for mount-sweep"
        )

    step = 20.0 if args.step is None else args.step
    travel = {
        axis: (stop if args.stop is None else args.stop, step)
        for axis, (stop, _) in DEFAULT_TRAVEL_MM.items()
    }
    return mount_sweep_plan(
        args.theta_r_deg,
        positions_w_mm=mount_positions(travel),
        needle_length_mm=100.0 if args.needle_length_mm is None else args.needle_length_mm,
        tilt_x_deg=args.mount_tilt_x_deg,
        tilt_y_deg=args.mount_tilt_y_deg,
        squareness_deg=args.squareness_deg,
        needle_tilt_deg=args.needle_tilt_deg,
        **_stack_options(args),
    )
