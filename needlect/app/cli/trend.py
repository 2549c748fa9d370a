"""``needlect trend``: θ_r of the calibrations of a batch summary or an archive over time,
against control limits (:mod:`needlect.trend`, :mod:`needlect.trend_input`)."""

from __future__ import annotations

import argparse

from needlect.app.cli.common import TAIL_CODES, iso_date, new_command, positive_int

EPILOG = (
    """\
SOURCE:
  summary.csv, summary.parquet   a `needlect batch` summary (its folder's files)
  a folder                       an archive of results: every calibration.json under it (a
                                 batch's output folder, or studies calibrated into STUDY/needlect/)

rules (docs/trend.md):
  calibrations   the offset sweeps with a θ_r, by acquisition_date (those without a date are
                 left out, with a note)
  limits         mean ± 3 SD of θ_r over the reference: the calibrations on or before
                 --reference-until, else the ones before each calibration; a reference of
                 fewer than 3 gives no limits.  The SD is at least the RMS of the reference's
                 own standard uncertainties (95 % half-width / 1.96) and at least 0.0477°
                 (3 SD: 0.25 mm at 100 mm)
  flag           θ_r outside the limits, or moved from the previous calibration by more than
                 --step-tolerance-deg (default asin(2.5/100) = 1.43°: 2.5 mm at 100 mm)

exit codes:
  0    the trend is printed (and written); flagged calibrations do not change the exit code
  2    invalid input: SOURCE missing, not a batch summary (the missing column is named) or a
       folder without calibration.json, a result that is not JSON, a bad value (file and
       line, row or key named), no calibration, too short a reference,
       an output that cannot be written, or --png without matplotlib
       (pip install 'needlect[plot]')
"""
    + TAIL_CODES
)


def add(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = new_command(
        sub,
        "trend",
        "θ_r of every calibration in a batch summary or an archive by acquisition date, with "
        "control limits "
        "and each calibration's own interval; flags a calibration that leaves the limits or "
        "moves by more than the tolerance.",
        run,
        EPILOG,
    )
    p.add_argument(
        "summary",
        metavar="SOURCE",
        help="a `needlect batch` summary.csv or summary.parquet, or a folder of calibration.json "
        "results",
    )
    p.add_argument(
        "--reference-until",
        type=iso_date,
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
    p.add_argument("--width", type=positive_int, default=1200, help="PNG width (pixels)")
    p.add_argument("--height", type=positive_int, default=600, help="PNG height (pixels)")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from needlect.errors import InvalidInputError
    from needlect.outputs import check_distinct, check_output_file
    from needlect.outputs.write import write_text_atomic
    from needlect.trend import format_trend, trend, trend_csv
    from needlect.trend_input import input_files, read_calibrations

    src = Path(args.summary)
    outputs = [(opt, Path(v)) for opt, v in (("--csv", args.csv), ("--png", args.png)) if v]
    inputs = input_files(src)
    for option, path in outputs:
        check_output_file(path, option, inputs=inputs)
    check_distinct(outputs)
    if args.png:
        from needlect.outputs.trend_plot import require_matplotlib

        require_matplotlib()
    if args.png and (args.width < 200 or args.height < 150):
        raise InvalidInputError(
            f"--width {args.width} --height {args.height}: the chart needs at least 200×150 pixels"
        )
    calibrations, notes = read_calibrations(src)
    if not calibrations:
        raise InvalidInputError(
            f"{src}: no calibration (an offset sweep with theta_r_deg and acquisition_date)"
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
        from needlect.outputs.trend_plot import draw_trend

        print(f"wrote {draw_trend(t, args.png, args.width, args.height)}")
    return 0
