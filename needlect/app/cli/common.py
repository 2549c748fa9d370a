"""What the commands share: the help's layout and exit codes, the parser of a command, and the
option types and helpers more than one command uses (``--jobs``, a progress bar, dates)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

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

TAIL_CODES = """\
  130  interrupted
  141  the output's reader went away (a closed pipe, e.g. `| head`); nothing more is printed
"""


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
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


def new_command(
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
        formatter_class=HelpFormatter,
    )
    p.set_defaults(_runner=runner)
    return p


def capped_jobs(args: argparse.Namespace) -> int:
    """``--jobs``, capped at the machine's cores and memory (said on stderr when it is)."""
    from needlect.workers import capped_workers

    n, note = capped_workers(int(args.jobs) if args.jobs is not None else None)
    if note is not None:
        print(f"needlect {args.command}: note: {note}", file=sys.stderr)
    return n


def progress_printer(enabled: bool) -> Callable[[int, int, str], None] | None:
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


def iso_date(text: str) -> Any:
    """An argparse type: an ISO date ``YYYY-MM-DD`` as a :class:`datetime.date`."""
    from needlect.trend import iso_date as parsed

    date = parsed(text)
    if date is None:
        raise argparse.ArgumentTypeError(f"expected a date YYYY-MM-DD, got {text!r}")
    return date


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be at least 1, got {value}")
    return value


@dataclass(frozen=True)
class CalibrationRead:
    """What ``--calibration FILE`` gives: θ_r, where it came from (for messages), a mount
    sweep's whole rotation, and the calibration's uncertainty (a rotation-vector covariance in
    Σ_D, rad², with its degrees of freedom; None where the file gives none)."""

    theta_r_deg: float
    note: str
    doctor_from_world: Any  # 3x3 ndarray or None
    rotation_cov_rad2: Any  # 3x3 ndarray or None
    dof: int | None


def load_calibration_json(path: str, option: str) -> dict[str, Any]:
    """The JSON object of a calibration result named by ``option`` (read within the size limit,
    UTF-8); InvalidInputError naming the option and file otherwise."""
    from pathlib import Path

    from needlect.errors import InvalidInputError
    from needlect.limits import MAX_RESULT_BYTES
    from needlect.safeio import loads_json, read_regular_file

    raw = read_regular_file(Path(path), limit_bytes=MAX_RESULT_BYTES, what="calibration result")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InvalidInputError(f"{option} {path}: is not UTF-8 text ({exc.reason})") from None
    doc = loads_json(text, f"{option} {path}")
    if not isinstance(doc, dict):
        raise InvalidInputError(f"{option} {path}: not a calibration.json of `needlect calibrate`")
    return doc


def read_calibration(path: str, command: str = "compensate") -> CalibrationRead:
    """Read a ``calibration.json`` of an offset sweep (θ_r) or a mount sweep (the whole mount)
    for ``--calibration``; a file that is neither, or gives no θ_r, is refused by name."""
    import math

    import numpy as np

    from needlect.calibrate import theta_r_uncertainty_from_json
    from needlect.errors import InvalidInputError
    from needlect.frames import is_rotation

    doc = load_calibration_json(path, "--calibration")
    if doc.get("kind") not in ("offset-sweep", "mount-sweep"):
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
    mount = cov = None
    dof: int | None = None
    if doc["kind"] == "mount-sweep":
        mount = _matrix(doc.get("doctor_from_world"))
        if mount is None or not is_rotation(mount, atol=1e-6):
            raise InvalidInputError(
                f"--calibration {path}: doctor_from_world is not a 3x3 rotation"
            )
        cov = _matrix(doc.get("rotation_cov_doctor_rad2"))
        n = doc.get("dof")
        dof = n if isinstance(n, int) and not isinstance(n, bool) and n >= 1 else None
        if cov is None or not np.all(np.isfinite(cov)) or dof is None:
            cov, dof = None, None
    else:
        try:
            unc = theta_r_uncertainty_from_json(doc)
            cov, dof = unc.rotation_cov_rad2, unc.dof
        except InvalidInputError:
            cov, dof = None, None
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
            f"needlect {command}: warning: {path}: the calibration did not succeed in every "
            "scan (its ok is false); check it before trusting its θ_r",
            file=sys.stderr,
        )
    return CalibrationRead(float(theta), note, mount, cov, dof)


def _matrix(value: Any) -> Any:
    """A 3x3 float array from nested lists, or None."""
    import numpy as np

    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    return m if m.shape == (3, 3) else None


def add_outlier_options(p: argparse.ArgumentParser, prefix: str) -> None:
    """``--exclude-outliers`` (the default) and ``--keep-outliers``, shared by calibrate and
    batch; ``exclude_outliers`` is None where neither is given."""
    group = p.add_mutually_exclusive_group()
    group.add_argument(
        "--exclude-outliers",
        dest="exclude_outliers",
        action="store_const",
        const=True,
        default=None,
        help=f"{prefix}fit the line without the scans the outlier check flags (the default; "
        "they are always reported)",
    )
    group.add_argument(
        "--keep-outliers",
        dest="exclude_outliers",
        action="store_const",
        const=False,
        help=f"{prefix}fit every measured scan that agrees with the sweep, the outliers too "
        "(the paper's plain eq. 17)",
    )
