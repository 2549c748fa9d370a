"""The ``needlect`` command line: argparse subcommands mapped onto exit codes.

Exit codes (also in ``needlect --help`` and the README):

* 0 success;
* 1 a worker process died (killed, e.g. out of memory);
* 2 the input is invalid (the message names the file, manifest entry or field);
* 3 the input is valid but the measurement failed (no needle in a scan, fit impossible);
* 4 ``calibrate --check``: the recorded result does not reproduce;
* 5, 6 ``snapshot``: the renderer is unavailable; a view reported an error;
* 7 ``--spawn``: the viewer could not be opened (the results and the recording are written);
* 130 interrupted (Ctrl-C);
* 141 the output's reader went away (a closed pipe).

Each subcommand is a pair of functions: ``_add_<name>(subparsers)`` declares its options and
``_run_<name>(args) -> int`` runs it.  Heavy modules are imported inside the ``_run_`` functions so
``needlect --help`` stays fast.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import sys
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from needlect import __version__
from needlect.errors import (
    EXIT_CLOSED_PIPE,
    EXIT_INTERRUPTED,
    EXIT_INVALID_INPUT,
    EXIT_NO_VIEWER,
    EXIT_NOT_REPRODUCED,
    NeedlectError,
)

EPILOG = """\
exit codes:
  0    success
  1    a worker process died (killed, e.g. out of memory); rerun with --jobs 1
  2    invalid input (the message names the file, manifest entry or field)
  3    valid input but the measurement failed (no needle found, sweep cannot be fitted)
  4    calibrate --check: the recorded result does not reproduce
  5    snapshot: the renderer is unavailable (the message names what is missing)
  6    snapshot: the picture is written but a view reported an error
  7    calibrate/verify --spawn: the viewer could not be opened (no display, or it did not
       start); the results and the recording are written, and the message says how to open it
  130  interrupted
  141  the output's reader went away (a closed pipe, e.g. `| head`); nothing more is printed

each command's own codes: needlect COMMAND --help
"""

_TAIL_CODES = """\
  130  interrupted
  141  the output's reader went away (a closed pipe, e.g. `| head`); nothing more is printed
"""

_CALIBRATE_EPILOG = (
    """\
exit codes:
  0    θ_r determined from every scan (with --check: the result reproduces)
  1    a worker process died (killed, e.g. out of memory); rerun with --jobs 1
  2    invalid input (the message names the file, manifest entry or field), including a
       sweep of fewer than 3 scans or with every scan at one y_W
  3    valid input but a measurement failed (no needle in a scan, a scan left out, a sweep
       that cannot be fitted); the results are written
  4    --check: the recorded result does not reproduce
  7    --spawn: the viewer could not be opened (no display, or it did not start); the
       results and the recording are written, and the message says how to open it
"""
    + _TAIL_CODES
)

_INSPECT_EPILOG = (
    """\
exit codes:
  0    listed (series that cannot be used and scans that match no series are listed too;
       for one file, its series, or why it is skipped)
  2    invalid input: DIR|FILE is missing or DIR empty, its study.toml is malformed,
       or --json cannot be written
"""
    + _TAIL_CODES
)

_SYNTH_EPILOG = (
    """\
exit codes:
  0    the study is written
  2    invalid input: an option out of range or in conflict with another, OUT_DIR not
       empty (without --force), an unreadable --background series or --robot file
"""
    + _TAIL_CODES
)


class _HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """The description and epilog as written, and every option's default after its help
    where it has one and the help does not already say it."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        default = action.default
        shown = (
            action.option_strings
            and action.nargs != 0  # a flag: its default is its absence
            and default is not None
            and default is not argparse.SUPPRESS
            and "default" not in text
            and "%(default)" not in text
        )
        return f"{text} (default: %(default)s)" if shown else text


Runner = Callable[[argparse.Namespace], int]


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="needlect",
        description=(
            "Measure a puncture needle in CT scans and calibrate a CT-guided puncture robot's "
            "installation angle offset from them."
        ),
        epilog=EPILOG,
        formatter_class=_HelpFormatter,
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
    epilog: str = EPILOG,
) -> argparse.ArgumentParser:
    p = sub.add_parser(
        name,
        help=help_text,
        description=help_text,
        epilog=epilog,
        formatter_class=_HelpFormatter,
    )
    p.set_defaults(_runner=runner)
    return p


# --------------------------------------------------------------------------- subcommands
# (each subcommand adds itself to _SUBCOMMANDS at the bottom of this file)


_SUBCOMMANDS: list[Callable[[argparse._SubParsersAction[argparse.ArgumentParser]], None]] = []


# --------------------------------------------------------------------------- calibrate


def _add_calibrate(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = _new_command(
        sub,
        "calibrate",
        "Measure the needle in every scan of an offset-sweep study and derive the robot's "
        "installation offset θ_r (paper eqs. 17-18), with needle angle errors (eq. 24).",
        _run_calibrate,
        _CALIBRATE_EPILOG,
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
    p.add_argument(
        "--exclude-outliers",
        action="store_true",
        help="refit without the scans the outlier check flags (they are always reported)",
    )


def _jobs(args: argparse.Namespace) -> int:
    """``--jobs``, capped at the machine's cores and memory (said on stderr when it is)."""
    from needlect.workers import capped_workers

    n, note = capped_workers(int(args.jobs) if args.jobs is not None else None)
    if note is not None:
        print(f"needlect {args.command}: note: {note}", file=sys.stderr)
    return n


def _progress_printer(enabled: bool) -> Callable[[int, int, str], None] | None:
    if not enabled:
        return None
    from tqdm import tqdm

    bar: list[Any] = []

    def update(done: int, total: int, what: str) -> None:
        if not bar:
            bar.append(tqdm(total=total, desc="scans", unit="scan", file=sys.stderr, leave=False))
        b = bar[0]
        b.set_postfix_str(what[:40])
        b.n = done
        b.refresh()
        if done >= total:
            b.close()

    return update


def _iso_date(text: str) -> Any:
    """An argparse type: an ISO date ``YYYY-MM-DD`` as a :class:`datetime.date`."""
    import datetime

    try:
        if len(text) != 10:
            raise ValueError
        return datetime.date.fromisoformat(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a date YYYY-MM-DD, got {text!r}") from None


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


def _add_output_options(p: argparse.ArgumentParser, result: str) -> None:
    """``--out``, ``--json``, ``--rrd``, ``--spawn``, ``--sr`` and ``--jobs``, shared by calibrate
    and verify."""
    p.add_argument(
        "--jobs",
        type=_positive_int,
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
        except (OSError, ValueError, AttributeError) as exc:  # closed, or a reader gone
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
    (:func:`needlect.runs.run_study`), write and print its result, say its ``errors`` on
    stderr; the exit code."""
    from pathlib import Path

    from needlect.errors import EXIT_MEASUREMENT_FAILED, EXIT_OK
    from needlect.runs import run_study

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
        progress=_progress_printer(sys.stderr.isatty()),
        workers=_jobs(args),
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


def _run_calibrate(args: argparse.Namespace) -> int:
    from needlect.runs import calibration_kind
    from needlect.summary import format_calibration

    if args.check:
        return _check_calibration(args)
    study_dir = _study_dir(args, "calibration", " (or --check RESULT.json)")
    if _manifest_kind(study_dir) == "mount-sweep":
        return _run_mount(args, study_dir)
    kind = calibration_kind(args.method, args.exclude_outliers)
    return _run_kind(args, kind, study_dir, format_calibration, _calibration_errors)


def _manifest_kind(study_dir: Any) -> str | None:
    """The study's kind, or None when its manifest does not read (the run then says why)."""
    from needlect.errors import NeedlectError
    from needlect.io.manifest import load_study

    try:
        return load_study(study_dir).kind
    except NeedlectError:
        return None


def _run_mount(args: argparse.Namespace, study_dir: Any) -> int:
    """``needlect calibrate`` on a mount sweep: the whole mount rotation."""
    from needlect.errors import InvalidInputError
    from needlect.runs import mount_kind
    from needlect.summary import format_mount

    if args.method != "subslice" or args.exclude_outliers:
        raise InvalidInputError(
            f"{study_dir}: is a mount-sweep; --method and --exclude-outliers apply to an "
            "offset-sweep's line fit (eq. 17), not to the mount's rotation fit"
        )
    return _run_kind(args, mount_kind(), study_dir, format_mount, _calibration_errors)


def _check_calibration(args: argparse.Namespace) -> int:
    """``needlect calibrate --check RESULT.json [STUDY_DIR]``: 0 reproduces, 4 does not."""
    from needlect.reproduce import check_calibration

    check = check_calibration(args.check, args.study)
    print(check.format())
    if not check.reproduces:
        for problem in check.problems:
            print(f"needlect calibrate --check: {problem}", file=sys.stderr)
        return EXIT_NOT_REPRODUCED
    return 0


_SUBCOMMANDS.append(_add_calibrate)


# --- verify (needlect.pipeline.verify_study) ---
_VERIFY_EPILOG = """\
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


def _add_verify(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "verify",
        help="Verify commanded robot motions from CT: tip displacement against the command "
        "(position-check) and needle angle errors (eq. 24) against tolerances (eq. 25).",
        description="Measure the needle in every scan of a position-check or posture-check "
        "study; per scan compare the measured tip displacement in the doctor frame (relative to "
        "the first scan) with the commanded one, and the measured needle direction with the "
        "ideal one (eq. 24); overall verdict against the tolerances.",
        epilog=_VERIFY_EPILOG,
        formatter_class=_HelpFormatter,
    )
    p.set_defaults(_runner=_run_verify)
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


def _run_verify(args: argparse.Namespace) -> int:
    import math

    from needlect.errors import InvalidInputError
    from needlect.runs import verification_kind
    from needlect.summary import format_verification

    for name in ("tolerance_mm", "tolerance_deg"):
        value = getattr(args, name)
        if value is not None and not (math.isfinite(value) and value > 0):
            raise InvalidInputError(
                f"--{name.replace('_', '-')}: must be a positive number, got {value}"
            )
    study_dir = _study_dir(args, "verification")
    kind = verification_kind(args.tolerance_mm, args.tolerance_deg)
    return _run_kind(args, kind, study_dir, format_verification, lambda result: [])


_SUBCOMMANDS.append(_add_verify)
# --- end verify ---


# --- compensate (needlect.compensation) ---
#: |θ_r| at and beyond which compensation is refused (the robot would face sideways or back)
THETA_R_LIMIT_DEG = 90.0
#: |θ_r| beyond which a robot wheeled in by hand is implausible (a sign or unit mix-up?)
THETA_R_PLAUSIBLE_DEG = 45.0

_COMPENSATE_EPILOG = """\
exit codes:
  0    the target was compensated (a θ_r beyond ±45° is warned of on stderr)
  2    invalid input: |θ_r| >= 90°, a calibration.json without θ_r, a bad robot file, a
       target the robot cannot reach or outside its joint limits
  130  interrupted
  141  the output's reader went away (a closed pipe, e.g. `| head`)
"""


def _add_compensate(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = _new_command(
        sub,
        "compensate",
        "Turn a doctor-frame needle target into a compensated robot world target and joint "
        "values q1..q6 (paper eqs. 19-23 and 12-16).",
        _run_compensate,
        _COMPENSATE_EPILOG,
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


def _theta_from_calibration(path: str) -> tuple[float, str, Any]:
    """θ_r (deg) from a calibration.json, how to name where it came from, and a mount sweep's
    whole rotation ``doctor_from_world`` (None for an offset sweep's θ_r alone)."""
    import math
    from pathlib import Path

    import numpy as np

    from needlect.errors import InvalidInputError
    from needlect.frames import is_rotation
    from needlect.limits import MAX_RESULT_BYTES
    from needlect.safeio import loads_json, read_regular_file

    raw = read_regular_file(Path(path), limit_bytes=MAX_RESULT_BYTES, what="calibration result")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InvalidInputError(f"--calibration {path}: is not UTF-8 text ({exc.reason})") from None
    doc = loads_json(text, f"--calibration {path}")
    if not isinstance(doc, dict) or doc.get("kind") not in ("offset-sweep", "mount-sweep"):
        raise InvalidInputError(
            f"--calibration {path}: not a calibration.json of `needlect calibrate` (no "
            '"kind": "offset-sweep" or "mount-sweep")'
        )
    theta = doc.get("theta_r_deg")
    if theta is None:
        why = doc.get("fit_error") or "no theta_r_deg"
        raise InvalidInputError(f"--calibration {path}: the calibration gives no θ_r: {why}")
    if isinstance(theta, bool) or not isinstance(theta, int | float) or not math.isfinite(theta):
        raise InvalidInputError(f"--calibration {path}: theta_r_deg is not a number: {theta!r}")
    mount = None
    if doc["kind"] == "mount-sweep":
        try:
            mount = np.asarray(doc.get("doctor_from_world"), dtype=np.float64)
        except (TypeError, ValueError):
            mount = None
        if mount is None or mount.shape != (3, 3) or not is_rotation(mount, atol=1e-6):
            raise InvalidInputError(
                f"--calibration {path}: doctor_from_world is not a 3x3 rotation"
            )
    note = path
    ci = doc.get("theta_r_ci95_deg")
    if isinstance(ci, list) and len(ci) == 2 and all(isinstance(v, int | float) for v in ci):
        note += f", 95% CI [{ci[0]:+.3f}°, {ci[1]:+.3f}°]"
    if mount is not None:
        note += (
            f"; the whole mount: tilts {doc.get('tilt_x_deg', 0.0):+.3f}° about x_W, "
            f"{doc.get('tilt_y_deg', 0.0):+.3f}° about y_W"
        )
    if doc.get("ok") is False:
        print(
            f"needlect compensate: warning: {path}: the calibration did not succeed in every "
            "scan (its ok is false); check it before trusting its θ_r",
            file=sys.stderr,
        )
    return float(theta), note, mount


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


def _run_compensate(args: argparse.Namespace) -> int:
    import math

    from needlect.compensation import NeedleTarget, compensate
    from needlect.errors import InvalidInputError
    from needlect.outputs.write import dumps, write_json_atomic
    from needlect.robot import load_robot

    mount = None
    if args.calibration is not None:
        theta_r, theta_from, mount = _theta_from_calibration(args.calibration)
    else:
        theta_r, theta_from = args.theta_r, "--theta-r"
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
    result = _rounded(
        {
            "robot": robot.source,
            "robot_placeholder": placeholder,
            **motion.to_dict(),
            "theta_r_deg": theta_r,
        }
    )
    if args.json == "-":
        sys.stdout.write(dumps(result))
        return 0
    if args.json:
        write_json_atomic(args.json, result)
    d, w = motion.target_d.to_dict(), motion.target_w.to_dict()
    source = "" if args.calibration is None else f"   (from {theta_from})"
    print(f"θ_r = {theta_r:+.4g}°{source}")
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
        print(f"{label:8}" + "".join(f"{c:10.2f}" for c in mm) + "".join(f"{c:9.2f}" for c in deg))
    print()
    for name, val in motion.joints.to_dict().items():
        joint, unit = name.split("_")
        print(f"{joint} = {val:8.2f} {unit}")
    if args.json:
        print(f"\nwrote {args.json}")
    return 0


_SUBCOMMANDS.append(_add_compensate)
# --- end compensate ---


# --- inspect (needlect.io) ---
def _add_inspect(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = _new_command(
        sub,
        "inspect",
        "List the CT series found under a folder (headers only), the files skipped and why, "
        "and for a study how its scans map onto the series; or what one file is.",
        _run_inspect,
        _INSPECT_EPILOG,
    )
    p.add_argument(
        "folder",
        metavar="DIR|FILE",
        help="folder to scan recursively, or one file (its series, or why it is not used)",
    )
    p.add_argument(
        "--json",
        metavar="PATH",
        help="write the listing as JSON ('-': to stdout, and nothing else is printed)",
    )


def _inspect_scans(folder: str, index: Any) -> list[dict[str, object]]:
    """The ``scans`` part of ``needlect inspect``: how a study's manifest maps onto series.

    Empty when ``folder`` has no ``study.toml``.  A scan that matches no series or several
    carries the reason in ``error`` (the listing still works); a malformed manifest is an error.
    """
    from pathlib import Path

    from needlect.errors import ManifestError
    from needlect.io.manifest import MANIFEST_NAME, load_study, resolve_scan

    if not (Path(folder) / MANIFEST_NAME).is_file():
        return []
    study = load_study(folder)
    rows: list[dict[str, object]] = []
    seen: dict[str, int] = {}
    for scan in study.scans:
        row: dict[str, object] = {
            "index": scan.index,
            "line": scan.line,
            "key": scan.key,
            "path": scan.path,
            "y_w_mm": scan.y_w_mm,
            "ideal_direction_ct": scan.ideal_direction_ct,
            "commanded_d_mm": scan.commanded_d_mm,
            "phi_a_deg": scan.phi_a_deg,
            "phi_b_deg": scan.phi_b_deg,
            "series_uid": None,
            "series_number": None,
            "error": None,
        }
        try:
            series = resolve_scan(study, scan, index.series, index.skipped)
        except ManifestError as exc:
            row["error"] = str(exc)
        else:
            row["series_uid"] = series.series_uid
            row["series_number"] = series.series_number
            if series.series_uid in seen:
                row["error"] = f"names the same series as [[scan]] #{seen[series.series_uid] + 1}"
            seen.setdefault(series.series_uid, scan.index)
        rows.append(row)
    return rows


def _format_scans(rows: list[dict[str, object]]) -> str:
    from needlect.summary import table

    body = [
        [
            str(int(str(r["index"])) + 1),
            str(r["key"]),
            "-" if r["y_w_mm"] is None else f"{r['y_w_mm']:.1f}",
            "-" if r["series_number"] is None else str(r["series_number"]),
            str(r["series_uid"] or "-"),
            "" if r["error"] is None else f"ERROR: {r['error']}",
        ]
        for r in rows
    ]
    return table(["scan", "manifest key", "y_W mm", "series", "series UID", ""], body)


def _run_inspect(args: argparse.Namespace) -> int:
    from pathlib import Path

    from needlect.io.folder import index_file, index_folder
    from needlect.io.inspect import format_index
    from needlect.outputs.write import dumps, write_json_atomic

    if args.json and args.json != "-":
        from needlect.outputs import check_output_file

        check_output_file(Path(args.json), "--json")
    index = index_file(args.folder) if Path(args.folder).is_file() else index_folder(args.folder)
    result = {**index.to_json(), "scans": _inspect_scans(args.folder, index)}
    if args.json == "-":
        sys.stdout.write(dumps(result))
        return 0
    if args.json:
        write_json_atomic(args.json, result)
    print(format_index(index))
    if result["scans"]:
        print()
        print(f"study.toml scans -> series ({len(result['scans'])} scans):")
        print(_format_scans(result["scans"]))
    return 0


_SUBCOMMANDS.append(_add_inspect)


# --------------------------------------------------------------------------- synth
#: Transfer syntax short names accepted by ``needlect synth --transfer-syntax`` (or a UID).
_SYNTH_TRANSFER_SYNTAXES = {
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
_SYNTH_KINDS = ["offset-sweep", "mount-sweep", "position-check", "posture-check"]


def _add_synth(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = _new_command(
        sub,
        "synth",
        "Write a synthetic phantom study (DICOM CT series, study.toml, truth.json) with a "
        "partial-volume needle in clutter, e.g. the paper's installation-offset sweep.",
        _run_synth,
        _SYNTH_EPILOG,
    )
    p.add_argument("out_dir", metavar="OUT_DIR", help="study folder to create")
    p.add_argument("--kind", choices=_SYNTH_KINDS, default="offset-sweep", help="experiment")
    p.add_argument("--theta-r-deg", type=float, default=-10.08, help="true θ_r (deg)")
    # verification kinds (position-check, posture-check): the digital twin (needlect.synth.checks)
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
        "where the field of view ends)",
    )
    p.add_argument("--robot", metavar="FILE", help="robot description TOML (default: placeholder)")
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
    p.add_argument("--tilt-deg", type=float, default=0.0, help="gantry tilt (deg)")
    # the mount sweep (needlect.synth.mount): the robot's mount besides θ_r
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
    p.add_argument("--specks", type=int, default=0, help="small metal specks in the clutter")
    p.add_argument("--no-clutter", action="store_true", help="needle in air, no body or bed")
    # what a real needle crosses (offset-sweep only; needlect.synth.study.SweepInterfaces)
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
        help=f"{', '.join(_SYNTH_TRANSFER_SYNTAXES)} or a transfer syntax UID",
    )
    p.add_argument(
        "--acquisition-date",
        type=_iso_date,
        default=None,
        metavar="YYYY-MM-DD",
        help="the scans' AcquisitionDate (also their StudyDate and SeriesDate; default: "
        "StudyDate and SeriesDate 2024-01-01, no AcquisitionDate)",
    )
    p.add_argument("--seed", type=int, default=0, help="random seed (output is deterministic)")
    p.add_argument("--force", action="store_true", help="overwrite a non-empty OUT_DIR")
    bg = p.add_argument_group(
        "real background (--background)",
        "render the offset sweep's needle into copies of a real CT series: its geometry, "
        "storage and headers are kept, with new UIDs (the series is only read); --ssp, "
        "--streaks, --theta-r-deg, --needle-length-mm, --bevel-deg, --seed and --force apply",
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
        help="x_CT of the sweep's middle needle (default: the body's centre on the middle slice)",
    )
    bg.add_argument(
        "--center-z-mm",
        type=float,
        default=None,
        help="z_CT of the sweep's middle needle (default: the middle slice's)",
    )
    bg.add_argument(
        "--tip-depth-mm",
        type=float,
        default=None,
        help="tip depth below the deepest scan's skin (default 30; not with --tip-in-bone)",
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


def _run_synth_background(args: argparse.Namespace) -> int:
    """``needlect synth OUT_DIR --background SERIES_DIR``."""
    from needlect.errors import InvalidInputError
    from needlect.synth.background import (
        BackgroundRender,
        BackgroundSweep,
        BackgroundWriteOptions,
        check_destination,
        plan_background_sweep,
        read_background,
        write_background_study,
    )

    given = [k for k, v in _PHANTOM_ONLY.items() if getattr(args, k) != v]
    if args.kind != "offset-sweep":
        given.insert(0, "kind")
    if given:
        names = ", ".join("--" + k.replace("_", "-") for k in given)
        raise InvalidInputError(
            f"--background: {names} do not apply (the series gives the geometry, "
            "storage and noise; the study is an offset sweep in one folder per scan)"
        )
    if args.tip_in_bone and args.tip_depth_mm is not None:
        raise InvalidInputError(
            "--background: --tip-depth-mm and --tip-in-bone place the tip two ways; give one"
        )
    try:
        sweep = BackgroundSweep(
            theta_r_deg=args.theta_r_deg,
            travel_mm=args.travel_mm,
            n_scans=args.scans,
            center_x_mm=args.center_x_mm,
            center_z_mm=args.center_z_mm,
            tip_depth_mm=args.tip_depth_mm if args.tip_depth_mm is not None else 30.0,
            tip_in_bone=args.tip_in_bone,
            needle_length_mm=args.needle_length_mm if args.needle_length_mm is not None else 120.0,
            bevel_deg=args.bevel_deg if args.bevel_deg is not None else 90.0,
        )
        render = BackgroundRender(
            ssp=args.ssp, kernel_sigma_mm=args.kernel_sigma_mm, streaks=args.streaks
        )
    except ValueError as exc:
        raise InvalidInputError(f"--background: {exc}") from exc
    check_destination(args.background, args.out_dir)
    background = read_background(args.background)
    plan = plan_background_sweep(background.volume, sweep)
    options = BackgroundWriteOptions(render=render, seed=args.seed, force=args.force)
    written = write_background_study(
        background, plan, args.out_dir, options, progress=_progress_printer(sys.stderr.isatty())
    )
    n_files = sum(len(f) for f in written.series_files)
    travel = plan.truth["plan"]["travel_mm"]
    print(
        f"wrote offset-sweep study with {len(plan.scans)} scans ({n_files} files) on the "
        f"background {args.background} to {written.root}\n"
        f"  sweep:    y_W 0..{travel:g} mm, needle {plan.scans[0].needle.length_mm:.1f} mm\n"
        f"  manifest: {written.manifest}\n  truth:    {written.truth}"
    )
    return 0


def _run_synth(args: argparse.Namespace) -> int:
    from needlect.errors import InvalidInputError
    from needlect.synth.render import RenderOptions
    from needlect.synth.study import StudyWriteOptions, with_bevel, write_study

    if args.background is not None:
        return _run_synth_background(args)
    given = [k for k, v in _BACKGROUND_ONLY.items() if getattr(args, k) != v]
    if given:
        names = ", ".join("--" + k.replace("_", "-") for k in given)
        raise InvalidInputError(f"{names} apply only with --background SERIES_DIR")
    ts = _SYNTH_TRANSFER_SYNTAXES.get(args.transfer_syntax, args.transfer_syntax)
    try:
        render = RenderOptions(
            ssp=args.ssp,
            noise_hu=args.noise_hu if args.noise_hu is not None else 20.0,
            clip="none" if args.no_clip else ("extended" if args.extended_hu else "12bit"),
            streaks=args.streaks,
        )
    except ValueError as exc:
        raise InvalidInputError(str(exc)) from exc
    plan = (
        _synth_sweep_plan(args)
        if args.kind == "offset-sweep"
        else _synth_mount_plan(args)
        if args.kind == "mount-sweep"
        else _synth_check_plan(args)
    )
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
        plan, args.out_dir, options, progress=_progress_printer(sys.stderr.isatty())
    )
    n_files = sum(len(f) for f in written.series_files)
    print(
        f"wrote {plan.kind} study with {len(plan.scans)} scans ({n_files} files) to "
        f"{written.root}\n  manifest: {written.manifest}\n  truth:    {written.truth}"
    )
    return 0


def _synth_check_plan(args: argparse.Namespace) -> Any:
    """The digital twin's position-check / posture-check plan for ``needlect synth``."""
    import math

    from needlect.errors import InvalidInputError
    from needlect.robot import load_robot
    from needlect.synth.checks import CHECK_AXES, CheckGeometry, verification_plan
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
        est, _, mount = _theta_from_calibration(args.calibration)
    setup = TwinSetup(
        theta_r_true_deg=args.theta_r_deg,
        theta_r_est_deg=est if args.compensated and mount is None else None,
        robot=load_robot(args.robot),
        render_length_mm=args.needle_length_mm if args.needle_length_mm is not None else 80.0,
        tilt_x_true_deg=args.mount_tilt_x_deg,
        tilt_y_true_deg=args.mount_tilt_y_deg,
        mount_est=None if mount is None else tuple(map(tuple, mount)),
    )
    geometry = CheckGeometry(
        rows=args.rows,
        cols=args.cols,
        pixel_mm=args.pixel_mm,
        thickness_mm=args.thickness_mm,
        spacing_mm=args.spacing_mm,
        min_slices=args.slices,
        clutter=not args.no_clutter,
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
    from needlect.synth.study import SweepInterfaces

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
    from needlect.synth.study import offset_sweep_plan

    return offset_sweep_plan(
        args.theta_r_deg,
        rows=args.rows,
        cols=args.cols,
        pixel_mm=args.pixel_mm,
        thickness_mm=args.thickness_mm,
        spacing_mm=args.spacing_mm,
        n_slices=args.slices,
        tilt_deg=args.tilt_deg,
        n_specks=args.specks,
        clutter=not args.no_clutter,
        seed=args.seed,
        interfaces=_synth_interfaces(args),
    )


def _synth_mount_plan(args: argparse.Namespace) -> Any:
    """The mount-sweep plan for ``needlect synth`` (x_W 0..100 and y_W 0..200 mm per 20 mm)."""
    from needlect.errors import InvalidInputError
    from needlect.synth.mount import mount_sweep_plan

    if args.tilt_deg or args.specks or _synth_interfaces(args).any:
        raise InvalidInputError(
            "--tilt-deg, --specks and the interface options are not supported for mount-sweep"
        )
    from needlect.synth.mount import DEFAULT_TRAVEL_MM, mount_positions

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
        rows=args.rows,
        cols=args.cols,
        pixel_mm=args.pixel_mm,
        thickness_mm=args.thickness_mm,
        spacing_mm=args.spacing_mm,
        n_slices=args.slices,
        clutter=not args.no_clutter,
        seed=args.seed,
    )


_SUBCOMMANDS.append(_add_synth)
# --- end inspect ---


# --- batch (needlect.batch) ---
_BATCH_EPILOG = """\
output (default ROOT/needlect-batch/):
  summary.csv, summary.parquet      one row per study: path, kind, status, θ_r and its 95% CI,
                                    max errors, verdict, warnings, error
  <study>/calibration.json          the same JSON as `needlect calibrate` (.rrd with --rrd)
  <study>/calibration.mrk.json      its 3D Slicer markups (verification.* for a check)
  <study>/batch-state.json          input fingerprint: an unchanged study is skipped next time

exit codes:
  0    every study succeeded (or was unchanged and skipped)
  1    some study hit an unexpected error (a bug: please report it)
  2    some study is invalid input (and none hit an unexpected error)
  3    some study's measurement failed (and every other study succeeded)
  130  interrupted (studies being measured finish and keep their results; rerun to continue)
  141  the output's reader went away (a closed pipe, e.g. `| head`); nothing more is printed
"""


def _add_batch(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "batch",
        help="Reprocess every study (folder with study.toml) under a folder, in parallel, "
        "resumably, with one summary table.",
        description="Run calibrate (offset-sweep) or verify (other kinds) on every study under "
        "ROOT in parallel worker processes; a failing study does not stop the batch.",
        epilog=_BATCH_EPILOG,
        formatter_class=_HelpFormatter,
    )
    p.set_defaults(_runner=_run_batch)
    p.add_argument("root", metavar="ROOT", help="folder to search for studies")
    p.add_argument("--out", metavar="DIR", help="output folder (default: ROOT/needlect-batch)")
    p.add_argument(
        "--jobs", type=int, default=None, metavar="N", help="worker processes (default: cores)"
    )
    p.add_argument("--rrd", action="store_true", help="also save each study's Rerun recording")
    p.add_argument("--force", action="store_true", help="rerun studies even if unchanged")
    p.add_argument(
        "--scheduler",
        metavar="tcp://HOST:PORT",
        help="run the studies on this Dask distributed scheduler instead of local processes",
    )
    p.add_argument(
        "--method",
        choices=("subslice", "paper"),
        default="subslice",
        help="as calibrate's: fit the sub-slice z or the paper's chosen-slice z",
    )
    p.add_argument(
        "--exclude-outliers",
        action="store_true",
        help="as calibrate's: refit each sweep without the scans the outlier check flags",
    )


def _run_batch(args: argparse.Namespace) -> int:
    from needlect.batch import check_outputs, format_outcomes, plan_jobs, run_batch, write_summary
    from needlect.errors import InvalidInputError

    if args.jobs is not None and args.jobs < 1:
        raise InvalidInputError(f"--jobs: expected a positive number, got {args.jobs}")
    out_dir, jobs = plan_jobs(
        args.root,
        args.out,
        method=args.method,
        exclude_outliers=args.exclude_outliers,
        rrd=args.rrd,
        force=args.force,
        argv=args._argv,
    )
    if not jobs:
        raise InvalidInputError(f"{args.root}: no study (folder with study.toml) found")
    check_outputs(out_dir, jobs)
    bar: Any = None
    if sys.stderr.isatty():
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), desc="studies", unit="study", file=sys.stderr)

    def done(outcome: Any) -> None:
        if bar is not None:
            bar.set_postfix_str(f"{outcome.path[:30]} {outcome.status}")
            bar.update(1)

    try:
        n_jobs = _jobs(args) if args.scheduler is None else None
        result = run_batch(jobs, n_jobs=n_jobs, scheduler=args.scheduler, on_done=done)
    finally:
        if bar is not None:
            bar.close()
    csv_path, pq_path = write_summary(out_dir, result.outcomes)
    print(format_outcomes(result.outcomes))
    n_skip = sum(o.skipped for o in result.outcomes)
    print(
        f"\n{len(result.outcomes)} studies: {len(result.outcomes) - len(result.failed)} ok, "
        f"{len(result.failed)} not ok, {n_skip} unchanged (skipped)"
    )
    for o in result.failed:
        print(f"  {o.path}: {o.status}: {o.error}")
    print(f"wrote {csv_path}\nwrote {pq_path}")
    return result.exit_code


_SUBCOMMANDS.append(_add_batch)
# --- end batch ---


# --- trend (needlect.trend) ---
_TREND_EPILOG = (
    """\
rules (docs/trend.md):
  calibrations   the summary's offset-sweep rows with a θ_r, by acquisition_date (rows
                 without a date are left out, with a note)
  limits         mean ± 3 SD of θ_r over the reference: the calibrations on or before
                 --reference-until, else the ones before each calibration; a reference of
                 fewer than 3 gives no limits
  flag           θ_r outside the limits, or moved from the previous calibration by more than
                 --step-tolerance-deg (default asin(2.5/100) = 1.43°: 2.5 mm at 100 mm)

exit codes:
  0    the trend is printed (and written); flagged calibrations do not change the exit code
  2    invalid input: SUMMARY missing or not a batch summary (the missing column is named),
       a bad value (file, line and column named), no calibration, too short a reference,
       an output that cannot be written, or --png without matplotlib
       (pip install 'needlect[plot]')
"""
    + _TAIL_CODES
)


def _add_trend(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = _new_command(
        sub,
        "trend",
        "θ_r of every calibration in a batch summary by acquisition date, with control limits "
        "and each calibration's own interval; flags a calibration that leaves the limits or "
        "moves by more than the tolerance.",
        _run_trend,
        _TREND_EPILOG,
    )
    p.add_argument("summary", metavar="SUMMARY.csv", help="a `needlect batch` summary.csv")
    p.add_argument(
        "--reference-until",
        type=_iso_date,
        default=None,
        metavar="YYYY-MM-DD",
        help="limits from the calibrations acquired on or before this date (default: each "
        "calibration against the ones before it)",
    )
    from needlect.trend import DEFAULT_STEP_TOLERANCE_DEG

    p.add_argument(
        "--step-tolerance-deg",
        type=float,
        default=DEFAULT_STEP_TOLERANCE_DEG,
        help="flag a change of θ_r from the previous calibration larger than this (deg; "
        f"default {DEFAULT_STEP_TOLERANCE_DEG:.4f} = asin(2.5/100): 2.5 mm at 100 mm)",
    )
    p.add_argument("--csv", metavar="PATH", help="write the trend table as CSV")
    p.add_argument("--png", metavar="PATH", help="draw the chart as PNG (needs matplotlib)")
    p.add_argument("--width", type=_positive_int, default=1200, help="PNG width (pixels)")
    p.add_argument("--height", type=_positive_int, default=600, help="PNG height (pixels)")


def _run_trend(args: argparse.Namespace) -> int:
    from pathlib import Path

    from needlect.errors import InvalidInputError
    from needlect.outputs import check_distinct, check_output_file
    from needlect.outputs.write import write_text_atomic
    from needlect.trend import format_trend, parse_summary, trend, trend_csv

    src = Path(args.summary)
    outputs = [(opt, Path(v)) for opt, v in (("--csv", args.csv), ("--png", args.png)) if v]
    for option, path in outputs:
        check_output_file(path, option, inputs=[src])
    check_distinct(outputs)
    if args.png:
        from needlect.trend_plot import require_matplotlib

        require_matplotlib()
    if args.png and (args.width < 200 or args.height < 150):
        raise InvalidInputError(
            f"--width {args.width} --height {args.height}: the chart needs at least 200×150 pixels"
        )
    try:
        text = src.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise InvalidInputError(f"{src}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InvalidInputError(f"{src}: cannot be read as a CSV summary ({exc})") from None
    calibrations, notes = parse_summary(text, str(src))
    if not calibrations:
        raise InvalidInputError(
            f"{src}: no calibration (an offset-sweep row with theta_r_deg and acquisition_date)"
            + "".join(f"; {n}" for n in notes)
        )
    t = trend(
        calibrations,
        reference_until=args.reference_until,
        step_tolerance_deg=args.step_tolerance_deg,
        notes=notes,
    )
    print(format_trend(t))
    if args.csv:
        print(f"wrote {write_text_atomic(args.csv, trend_csv(t))}")
    if args.png:
        from needlect.trend_plot import draw_trend

        print(f"wrote {draw_trend(t, args.png, args.width, args.height)}")
    return 0


_SUBCOMMANDS.append(_add_trend)
# --- end trend ---


# --- snapshot (needlect.snapshot) ---
_SNAPSHOT_EPILOG = """\
needs Vulkan (no X server): on a machine without a GPU, Mesa's software driver
(apt-get install mesa-vulkan-drivers).

exit codes:
  0    the PNG is written and no view reported an error
  2    the recording is missing or not an .rrd file, or an option is invalid
  5    the renderer is unavailable (no viewer binary, no Vulkan driver, the viewer crashed or
       timed out); the message names what is missing
  6    the PNG is written but some view reported an error (listed)
  130  interrupted
  141  the output's reader went away (a closed pipe, e.g. `| head`); nothing more is printed
"""


def _add_snapshot(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "snapshot",
        help="Render a Rerun recording (e.g. from calibrate --rrd) to a PNG with rerun's own "
        "viewer, headless.",
        description="Render REC.rrd to OUT.png with rerun's own viewer running headless "
        "(loopback only) and report every view's errors.",
        epilog=_SNAPSHOT_EPILOG,
        formatter_class=_HelpFormatter,
    )
    p.set_defaults(_runner=_run_snapshot)
    p.add_argument("rrd", metavar="REC.rrd", help="the recording")
    p.add_argument("out_png", metavar="OUT.png", help="the picture to write (atomically)")
    p.add_argument("--width", type=int, default=1600, help="picture width in px (default 1600)")
    p.add_argument("--height", type=int, default=1000, help="picture height in px (default 1000)")
    p.add_argument(
        "--time-y-w-mm",
        type=float,
        default=None,
        metavar="Y",
        help="put the time cursor on this y_W (mm); default: the middle of the timeline",
    )
    p.add_argument(
        "--view",
        metavar="NAME",
        help="shoot only this view (its name or origin), shown alone in the --width x --height "
        "window",
    )
    p.add_argument(
        "--timeout", type=float, default=120.0, metavar="S", help="give up after S seconds"
    )


def _run_snapshot(args: argparse.Namespace) -> int:
    from pathlib import Path

    from needlect.outputs import check_output_file
    from needlect.snapshot import ViewErrorsError, format_snapshot, render_snapshot

    check_output_file(Path(args.out_png), "OUT.png", inputs=[Path(args.rrd)])
    snap = render_snapshot(
        args.rrd,
        args.out_png,
        width=args.width,
        height=args.height,
        time_y_w_mm=args.time_y_w_mm,
        view=args.view,
        timeout_s=args.timeout,
    )
    print(format_snapshot(snap))
    if snap.errors:
        listed = "; ".join(f"view {name!r}: {r.summary}" for name, r in snap.errors)
        raise ViewErrorsError(f"{len(snap.errors)} view error(s) in {args.rrd}: {listed}")
    return 0


_SUBCOMMANDS.append(_add_snapshot)
# --- end snapshot ---


def _error_line(command: str, exc: BaseException) -> str:
    """``needlect COMMAND: error: MESSAGE``, said once: a message that already starts with the
    command's name (``needlect synth: ...``) loses it."""
    message = str(exc)
    prefix = f"needlect {command}"
    if message.startswith(prefix + ":") or message.startswith(prefix + " "):
        message = message[len(prefix) :].removeprefix(":").lstrip()
    return f"{prefix}: error: {message}"


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI with ``argv`` (default ``sys.argv[1:]``) and return the exit code.

    Whatever the command, Ctrl-C ends it with one line and exit 130, and a reader of its output
    that went away (``needlect inspect DIR | head``) ends it quietly with exit 141: neither
    traces back.  An error raised while an interrupt unwinds (a library that turns it into
    another exception) counts as the interrupt.
    """
    with _interrupts_noted() as interrupted:
        command = "needlect"
        try:
            parser = _build_parser()
            try:
                args = parser.parse_args(list(argv) if argv is not None else None)
            except SystemExit as exc:  # argparse exits 2 on bad usage and 0 for --help/--version
                return int(exc.code or 0)
            args._argv = list(argv) if argv is not None else sys.argv[1:]
            runner: Runner | None = getattr(args, "_runner", None)
            if runner is None:
                parser.print_help(sys.stderr)
                return EXIT_INVALID_INPUT
            command = f"needlect {args.command}"
            from needlect.workers import reuse_freed_memory

            reuse_freed_memory()  # one volume after another: reuse their pages (see the function)
            return runner(args)
        except KeyboardInterrupt:
            return _interrupted(command)
        except BrokenPipeError:
            return _closed_pipe()
        except NeedlectError as exc:
            if interrupted:
                return _interrupted(command)
            print(_error_line(command.removeprefix("needlect "), exc), file=sys.stderr)
            return exc.exit_code
        except BaseException:
            if interrupted:
                return _interrupted(command)
            raise


def _interrupted(command: str) -> int:
    with contextlib.suppress(OSError, ValueError, AttributeError):
        print(f"{command}: interrupted", file=sys.stderr)
    return EXIT_INTERRUPTED


def _closed_pipe() -> int:
    """The output's reader is gone: send what is still buffered for it, and all that follows,
    to /dev/null, so that neither this nor the exit's flush of stdout reports the closed pipe."""
    import os

    with contextlib.suppress(OSError, ValueError, AttributeError, io.UnsupportedOperation):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    return EXIT_CLOSED_PIPE


@contextlib.contextmanager
def _interrupts_noted() -> Iterator[list[int]]:
    """While a command runs, Ctrl-C raises KeyboardInterrupt as usual and is noted in the
    list yielded (in the main thread, where Python's own handler is installed; elsewhere the
    list stays empty)."""
    import signal
    import threading

    hits: list[int] = []
    if (
        threading.current_thread() is not threading.main_thread()
        or signal.getsignal(signal.SIGINT) is not signal.default_int_handler
    ):
        yield hits
        return

    def note(signum: int, frame: Any) -> None:
        hits.append(signum)
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGINT, note)
    try:
        yield hits
    finally:
        signal.signal(signal.SIGINT, previous)


#: Modules whose exit hooks must run: Rerun flushes and closes its sinks and connections, Dask
#: closes its client's connections, coverage writes its data.
_NEEDS_ORDERLY_EXIT = ("rerun", "distributed", "dask", "coverage")


def _multiprocessing_exit() -> None:
    """What multiprocessing does at an orderly exit, before the quick one: its finalizers
    remove the temporary folder (``/tmp/pymp-*``) that the batch's fork server listens in,
    which ``os._exit`` would leave behind."""
    util = sys.modules.get("multiprocessing.util")
    exit_function = getattr(util, "_exit_function", None)
    if callable(exit_function):
        exit_function()


def run() -> None:
    """The ``needlect`` command (and ``python -m needlect``): :func:`main`, then the exit.

    A finished command has written and closed everything it writes (results are written
    atomically, in ``with`` blocks).  Tearing the interpreter down after it, finalising numpy,
    OpenCV and every object, only frees what the system frees anyway and takes 50-100 ms, a
    twentieth of a calibration.  So once stdout and stderr are flushed the process leaves
    straight away (``os._exit``), unless something may still need the orderly exit: a module
    of ``_NEEDS_ORDERLY_EXIT`` was imported, another thread is running, or a profiler or tracer
    watches the process (``python -m cProfile -o OUT -m needlect ...`` writes OUT at exit).  A
    flush that fails (stdout closed by the reader) takes the orderly exit, which reports it as
    Python does, except a closed pipe, which ends it quietly with exit 141.

    BLAS runs in one thread (:func:`needlect.workers.one_blas_thread`): numpy's OpenBLAS would
    otherwise keep a thread per core spinning, which halved the calibration's throughput here.
    """
    try:
        import os
        import threading

        from needlect.workers import one_blas_thread

        one_blas_thread()  # before numpy is imported (main imports it where a command needs it)
    except KeyboardInterrupt:  # before main's own handling is in place
        raise SystemExit(_interrupted("needlect")) from None
    code = main()
    watched = sys.gettrace() is not None or sys.getprofile() is not None
    if (
        threading.active_count() == 1
        and not watched
        and not any(m in sys.modules for m in _NEEDS_ORDERLY_EXIT)
    ):
        _multiprocessing_exit()
        try:
            code = _stdout_flushed(code)
            sys.stderr.flush()
        except (OSError, ValueError, AttributeError):  # AttributeError: stdout closed (None)
            raise SystemExit(code) from None
        os._exit(code)
    with contextlib.suppress(OSError, ValueError, AttributeError):  # the exit's flush says it
        code = _stdout_flushed(code)
    raise SystemExit(code)


def _stdout_flushed(code: int) -> int:
    """Flush stdout; the exit code then: ``code``, or 141 when the output's reader is gone."""
    try:
        sys.stdout.flush()
    except BrokenPipeError:
        return _closed_pipe()
    return code


if __name__ == "__main__":  # pragma: no cover
    run()
