"""``needlect calibrate`` and ``needlect verify``: one study run on its kind's path
(:func:`needlect.app.runs.run_study`), its outputs checked before anything is read, its JSON,
markups, SR and recording written, and its summary printed."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from typing import Any

from needlect.app.cli.common import (
    TAIL_CODES,
    HelpFormatter,
    add_outlier_options,
    capped_jobs,
    new_command,
    positive_int,
    progress_printer,
)
from needlect.errors import EXIT_NO_VIEWER, EXIT_NOT_REPRODUCED

CALIBRATE_EPILOG = (
    """\
exit codes:
  0    θ_r (a mount sweep: the mount) determined from every scan (with --check: the
       result reproduces)
  1    a worker process died (killed, e.g. out of memory); rerun with --jobs 1
  2    invalid input (the message names the file, manifest entry or field), including a
       sweep of fewer than 3 scans or with every scan at one y_W, and a mount sweep of
       fewer than 4 scans or along fewer than two axes
  3    valid input but a measurement failed (no needle in a scan, a scan left out, a sweep
       that cannot be fitted); the results are written
  4    --check: the recorded result does not reproduce
  7    --spawn: the viewer could not be opened (no display, or it did not start); the
       results and the recording are written, and the message says how to open it
"""
    + TAIL_CODES
)


def add_calibrate(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = new_command(
        sub,
        "calibrate",
        "Measure the needle in every scan of an offset-sweep study and derive the robot's "
        "installation offset θ_r (paper eqs. 17-18), with needle angle errors (eq. 24); of a "
        "mount-sweep study, the robot's whole mount rotation (θ_r and two tilts).",
        run_calibrate,
        CALIBRATE_EPILOG,
    )
    p.add_argument(
        "study",
        metavar="STUDY_DIR",
        nargs="?",
        help="folder with study.toml and the DICOM files (with --check: default, the recorded one)",
    )
    p.add_argument(
        "--check",
        metavar="RESULT.json",
        help="re-run the calibration recorded in RESULT.json (same study, same options) and say "
        "whether it reproduces: input hashes unchanged, θ_r and every scan's z equal; exit 0 if "
        f"it does, {EXIT_NOT_REPRODUCED} if not; nothing is written",
    )
    _add_output_options(p, "calibration")
    p.add_argument(
        "--method",
        choices=("subslice", "paper"),
        default="subslice",
        help="fit the sub-slice z (default) or the paper's chosen-slice z",
    )
    add_outlier_options(p, "")


def _add_output_options(p: argparse.ArgumentParser, result: str) -> None:
    """``--out``, ``--json``, ``--rrd``, ``--spawn``, ``--sr`` and ``--jobs``, shared by calibrate
    and verify."""
    p.add_argument(
        "--jobs",
        type=positive_int,
        default=None,
        metavar="N",
        help="worker processes reading headers and measuring scans (default: the cores; 1: all "
        "in this process; with --rrd/--spawn the scans are measured here, one at a time)",
    )
    p.add_argument(
        "--out",
        metavar="DIR",
        help=f"where {result}.json, its 3D Slicer markups {result}.mrk.json (docs/slicer.md), "
        f"with --sr its DICOM SR {result}.sr.dcm (docs/pacs.md) and, with --spawn alone, the "
        ".rrd go (default: STUDY_DIR/needlect/)",
    )
    p.add_argument(
        "--json",
        metavar="PATH|-",
        help="also write the JSON to PATH; '-' prints it to stdout and nothing else there",
    )
    p.add_argument(
        "--rrd",
        metavar="PATH",
        help=f"save a Rerun recording to PATH (e.g. OUT/{result}.rrd); no viewer needed",
    )
    p.add_argument(
        "--spawn",
        action="store_true",
        help=f"open the Rerun viewer on the recording, which is saved too (to --rrd PATH, else "
        f"OUT/{result}.rrd); where the viewer cannot be opened (no display) the results and the "
        f"recording are written and the exit code is {EXIT_NO_VIEWER}",
    )
    p.add_argument(
        "--sr",
        action="store_true",
        help=f"also write OUT/{result}.sr.dcm, a DICOM Comprehensive 3D SR (TID 1500) for PACS: "
        "per scan the needle's axis and tip in the series' frame of reference with its length, "
        "angle error and z, referencing the source images; the patient and study copied from "
        "the series (docs/pacs.md; needs highdicom: pip install 'needlect[sr]')",
    )


def _rrd_path(args: argparse.Namespace, out_dir: Any, default_name: str) -> Any:
    """The recording's path: ``--rrd PATH``; with ``--spawn`` alone OUT/default_name (the
    recording is kept whether or not the viewer opens); else None."""
    from pathlib import Path

    if args.rrd is not None:
        return Path(args.rrd)
    return Path(out_dir) / default_name if args.spawn else None


def _viewer_failed(args: argparse.Namespace, problems: list[str], rrd_path: Any) -> bool:
    """Say, after the results, why ``--spawn``'s viewer could not be opened and how to open
    the recording; whether it could not."""
    import shlex

    if not problems:
        return False
    rrd = shlex.quote(str(rrd_path))
    print(
        f"needlect {args.command}: error: --spawn: cannot show the recording: "
        f"{problems[0]}\n"
        f"needlect {args.command}: the recording is written: open it where there is a display "
        f"with `rerun {rrd}`, or render it here with `needlect snapshot {rrd} OUT.png`",
        file=sys.stderr,
    )
    return True


def _study_dir(args: argparse.Namespace, result: str, alternative: str = "") -> Any:
    """``STUDY_DIR`` as a path; without it :class:`InvalidInputError`, which says so when
    ``--rrd`` took a folder (``needlect calibrate --rrd sweep1``: sweep1 is the recording's
    path there, not the study)."""
    from pathlib import Path

    from needlect.errors import InvalidInputError

    if args.study is not None:
        return Path(args.study)
    message = f"give STUDY_DIR{alternative}"
    if args.rrd is not None and Path(args.rrd).is_dir():
        message += (
            f": --rrd takes the recording's file and took {args.rrd}, a folder, for it; to "
            f"record the study {args.rrd}: needlect {args.command} {args.rrd} --rrd {result}.rrd"
        )
    raise InvalidInputError(message)


def _stdout_open() -> bool:
    """Whether standard output can be written to (a shell's ``>&-`` closes it)."""
    import io
    import os

    if sys.stdout is None or getattr(sys.stdout, "closed", False):
        return False
    try:
        fd = sys.stdout.fileno()
    except (io.UnsupportedOperation, AttributeError):  # not a file (captured): writable
        return True
    except (OSError, ValueError):
        return False
    try:
        os.fstat(fd)
    except OSError:
        return False
    return True


def _check_outputs(
    args: argparse.Namespace,
    out_dir: Any,
    rrd_path: Any,
    result: str,
    markups: str,
    sr: str | None = None,
) -> None:
    """Refuse, before anything is read or measured, outputs that would replace an input or
    anything but a regular file (:mod:`needlect.outputs`), ``--json -`` without stdout, and
    ``--sr`` without highdicom.  ``result``, ``markups`` and ``sr`` are the names of the JSON,
    the Slicer markups and (with ``--sr``) the DICOM SR in OUT."""
    from pathlib import Path

    from needlect.errors import InvalidInputError
    from needlect.outputs import check_distinct, check_output_file, check_output_folder

    study = Path(args.study)
    if not study.exists():  # the study's problem first, as reading it would say
        raise InvalidInputError(f"{study}: no such folder")
    if not study.is_dir():
        raise InvalidInputError(f"{study}: is not a folder")
    out_option = "--out" if args.out else "output folder"
    check_output_folder(out_dir, out_option)
    named = [
        (out_option, check_output_file(Path(out_dir) / name, out_option))
        for name in (result, markups)
    ]
    if sr is not None:
        from needlect.outputs.sr import require_highdicom

        require_highdicom()
        named.append((out_option, check_output_file(Path(out_dir) / sr, out_option, sr=True)))
    if rrd_path is not None:
        named.append(("--rrd", check_output_file(rrd_path, "--rrd")))
    check_distinct(named)
    if args.json == "-":
        if not _stdout_open():
            raise InvalidInputError("--json -: standard output is closed; give --json PATH")
    elif args.json:
        json_path = check_output_file(Path(args.json), "--json")
        # --json PATH may copy the result over OUT's own JSON, but not over its markups or SR
        check_distinct([*named[1:], ("--json", json_path)])


def _emit(
    args: argparse.Namespace,
    text: str,
    summary: str,
    out_json: Any,
    rrd_path: Any,
    out_markups: Any = None,
    out_sr: Any = None,
) -> None:
    """Copy the JSON to ``--json PATH``, or print it alone on stdout for ``--json -`` (the
    summary then goes to stderr); otherwise print the summary."""
    from pathlib import Path

    from needlect.errors import InvalidInputError
    from needlect.outputs.write import write_text_atomic

    if args.json and args.json != "-":
        write_text_atomic(Path(args.json), text)
    summary += f"\n\nwrote {out_json}"
    if out_markups is not None:
        summary += f"\nwrote {out_markups} (3D Slicer markups)"
    if out_sr is not None:
        if out_sr.is_file():
            summary += f"\nwrote {out_sr} (DICOM SR)"
        else:
            summary += f"\nno DICOM SR: no scan has a series to report on ({out_sr})"
    if rrd_path is not None:
        summary += f"\nwrote {rrd_path}"
    if args.json == "-":
        try:
            sys.stdout.write(text)
            sys.stdout.flush()
        except BrokenPipeError:  # the reader went away (`| head`): exit 141, said by main
            raise
        except (OSError, ValueError, AttributeError) as exc:  # closed, or not writable
            raise InvalidInputError(
                f"--json -: cannot write to standard output ({exc}); the result is in {out_json}"
            ) from None
        print(summary, file=sys.stderr)
    else:
        print(summary)


def _run_kind(
    args: argparse.Namespace,
    kind: Any,
    study_dir: Any,
    summary: Callable[[Any], str],
    errors: Callable[[Any], list[str]],
) -> int:
    """The one path of ``calibrate`` and ``verify``: check the outputs, run the study as ``kind``
    (:func:`needlect.app.runs.run_study`), write and print its result, say its ``errors`` on
    stderr; the exit code."""
    from pathlib import Path

    from needlect.app.runs import run_study
    from needlect.errors import EXIT_MEASUREMENT_FAILED, EXIT_OK

    out_dir = Path(args.out) if args.out else study_dir / "needlect"
    rrd_path = _rrd_path(args, out_dir, f"{kind.name}.rrd")
    sr_name = kind.sr_name if args.sr else None
    _check_outputs(args, out_dir, rrd_path, kind.json_name, kind.markups_name, sr_name)
    viewer_problems: list[str] = []
    result, text = run_study(
        kind,
        study_dir,
        out_dir,
        argv=args._argv,
        rrd_path=rrd_path,
        spawn=args.spawn,
        progress=progress_printer(sys.stderr.isatty()),
        workers=capped_jobs(args),
        on_viewer_error=viewer_problems.append,
        sr=args.sr,
    )
    out_json, out_markups = out_dir / kind.json_name, out_dir / kind.markups_name
    out_sr = out_dir / sr_name if sr_name is not None else None
    _emit(args, text, summary(result), out_json, rrd_path, out_markups, out_sr)
    # a failed measurement is also said on stderr, whatever went to stdout
    for line in errors(result):
        print(f"needlect {args.command}: error: {line}", file=sys.stderr)
    no_viewer = _viewer_failed(args, viewer_problems, rrd_path)
    if result.failed:
        return EXIT_MEASUREMENT_FAILED
    return EXIT_NO_VIEWER if no_viewer else EXIT_OK


def _calibration_errors(result: Any) -> list[str]:
    """A calibration's failures for stderr: scans not measured, contradicting ones, no θ_r."""
    lines: list[str] = []
    for s in result.scans:
        if s.error is not None:
            lines.append(s.error)
        if s.rejected is not None:
            lines.append(s.rejected)
    if result.fit_error is not None:
        lines.append(f"θ_r not determined: {result.fit_error}")
    return lines


def run_calibrate(args: argparse.Namespace) -> int:
    from needlect.app.runs import calibration_kind
    from needlect.outputs.summary import format_calibration

    if args.check:
        return _check_calibration(args)
    study_dir = _study_dir(args, "calibration", " (or --check RESULT.json)")
    if _manifest_kind(study_dir) == "mount-sweep":
        return _run_mount(args, study_dir)
    kind = calibration_kind(args.method, args.exclude_outliers is not False)
    return _run_kind(args, kind, study_dir, format_calibration, _calibration_errors)


def _manifest_kind(study_dir: Any) -> str | None:
    """The study's kind, or None when its manifest does not read (the run then says why)."""
    from needlect.errors import NeedlectError
    from needlect.io.manifest import load_study

    try:
        return load_study(study_dir, match=False).kind
    except NeedlectError:
        return None


def _run_mount(args: argparse.Namespace, study_dir: Any) -> int:
    """``needlect calibrate`` on a mount sweep: the whole mount rotation."""
    from needlect.app.runs import mount_kind
    from needlect.errors import InvalidInputError
    from needlect.outputs.summary import format_mount

    if args.method != "subslice" or args.exclude_outliers is not None:
        raise InvalidInputError(
            f"{study_dir}: is a mount-sweep; --method and --exclude-outliers / --keep-outliers "
            "apply to an offset-sweep's line fit (eq. 17), not to the mount's rotation fit"
        )
    return _run_kind(args, mount_kind(), study_dir, format_mount, _calibration_errors)


def _check_calibration(args: argparse.Namespace) -> int:
    """``needlect calibrate --check RESULT.json [STUDY_DIR]``: 0 reproduces, 4 does not."""
    from needlect.app.reproduce import check_calibration

    check = check_calibration(args.check, args.study)
    print(check.format())
    if not check.reproduces:
        for problem in check.problems:
            print(f"needlect calibrate --check: {problem}", file=sys.stderr)
        return EXIT_NOT_REPRODUCED
    return 0


VERIFY_EPILOG = """\
exit codes:
  0    every scan was measured; the verdict (within_tolerance) is in the output, so a
       motion outside tolerance is a successful measurement and still exits 0
  1    a worker process died (killed, e.g. out of memory); rerun with --jobs 1
  2    invalid input (the message names the file, manifest entry or field)
  3    a scan's needle could not be measured (the others are still verified and reported)
  7    --spawn: the viewer could not be opened (no display, or it did not start); the
       results and the recording are written, and the message says how to open it
  130  interrupted
  141  the output's reader went away (a closed pipe, e.g. `| head`); nothing more is printed
"""


def add_verify(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "verify",
        help="Verify commanded robot motions from CT: tip displacement against the command "
        "(position-check) and needle angle errors (eq. 24) against tolerances (eq. 25).",
        description="Measure the needle in every scan of a position-check or posture-check "
        "study; per scan compare the measured tip displacement in the doctor frame (relative to "
        "the first scan) with the commanded one, and the measured needle direction with the "
        "ideal one (eq. 24); overall verdict against the tolerances.",
        epilog=VERIFY_EPILOG,
        formatter_class=HelpFormatter,
    )
    p.set_defaults(_runner=run_verify)
    p.add_argument(
        "study", metavar="STUDY_DIR", nargs="?", help="folder with study.toml and the DICOM files"
    )
    _add_output_options(p, "verification")
    p.add_argument(
        "--tolerance-mm",
        type=float,
        default=None,
        metavar="X",
        help="position tolerance (default: the manifest's tolerance_mm, else 2.5 mm)",
    )
    p.add_argument(
        "--tolerance-deg",
        type=float,
        default=None,
        metavar="Y",
        help="angle tolerance (default: the manifest's tolerance_deg, else 1.43°, eq. 25)",
    )
    p.add_argument(
        "--calibration",
        metavar="CALIBRATION.json",
        default=None,
        help="also judge every scan's errors against what this calibration's uncertainty "
        "(θ_r's interval, or a mount sweep's rotation) and the measurement's leave "
        "(docs/prediction.md)",
    )
    p.add_argument(
        "--tip-se-mm",
        type=float,
        default=0.2,
        metavar="MM",
        help="with --calibration: each measured tip's standard error per axis (mm)",
    )


def run_verify(args: argparse.Namespace) -> int:
    import math

    from needlect.app.runs import verification_kind
    from needlect.errors import InvalidInputError
    from needlect.outputs.summary import format_verification

    for name in ("tolerance_mm", "tolerance_deg"):
        value = getattr(args, name)
        if value is not None and not (math.isfinite(value) and value > 0):
            raise InvalidInputError(
                f"--{name.replace('_', '-')}: must be a positive number, got {value}"
            )
    if not (math.isfinite(args.tip_se_mm) and args.tip_se_mm >= 0):
        raise InvalidInputError(f"--tip-se-mm: must be a number >= 0, got {args.tip_se_mm}")
    calibration = None
    if args.calibration is not None:
        from needlect.app.cli.common import read_calibration
        from needlect.verify import CalibrationUncertainty

        read = read_calibration(args.calibration, "verify")
        if read.rotation_cov_rad2 is None:
            raise InvalidInputError(
                f"--calibration {args.calibration}: gives no uncertainty to judge against "
                "(no fitted θ_r with its standard error)"
            )
        calibration = CalibrationUncertainty(read.rotation_cov_rad2, read.dof, args.calibration)
    study_dir = _study_dir(args, "verification")
    kind = verification_kind(args.tolerance_mm, args.tolerance_deg, calibration, args.tip_se_mm)
    return _run_kind(args, kind, study_dir, format_verification, lambda result: [])
