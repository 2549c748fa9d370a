"""``needlect batch``: every study under a folder run in worker processes, resumably, with one
summary table (:mod:`needlect.app.batch`)."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from needlect.app.cli.common import HelpFormatter, add_outlier_options, capped_jobs

EPILOG = """\
output (default ROOT/needlect-batch/):
  summary.csv, summary.parquet      one row per study: path, kind, status, θ_r and its 95% CI,
                                    max errors, verdict, warnings, error
  <study>/calibration.json          the same JSON as `needlect calibrate` (.rrd with --rrd)
  <study>/calibration.mrk.json      its 3D Slicer markups (verification.* for a check)
  <study>/calibration.sr.dcm        with --sr, its DICOM SR (docs/pacs.md)
  <study>/batch-state.json          input fingerprint: an unchanged study is skipped next time

exit codes:
  0    every study succeeded (or was unchanged and skipped)
  1    some study hit an unexpected error (a bug: please report it)
  2    some study is invalid input (and none hit an unexpected error)
  3    some study's measurement failed (and every other study succeeded)
  130  interrupted (studies being measured finish and keep their results; rerun to continue)
  141  the output's reader went away (a closed pipe, e.g. `| head`); nothing more is printed
"""


def add(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser(
        "batch",
        help="Reprocess every study (folder with study.toml) under a folder, in parallel, "
        "resumably, with one summary table.",
        description="Run calibrate (offset-sweep) or verify (other kinds) on every study under "
        "ROOT in parallel worker processes; a failing study does not stop the batch.",
        epilog=EPILOG,
        formatter_class=HelpFormatter,
    )
    p.set_defaults(_runner=run)
    p.add_argument("root", metavar="ROOT", help="folder to search for studies")
    p.add_argument("--out", metavar="DIR", help="output folder (default: ROOT/needlect-batch)")
    p.add_argument(
        "--jobs", type=int, default=None, metavar="N", help="worker processes (default: cores)"
    )
    p.add_argument("--rrd", action="store_true", help="also save each study's Rerun recording")
    p.add_argument("--force", action="store_true", help="rerun studies even if unchanged")
    p.add_argument(
        "--sr",
        action="store_true",
        help="also write each study's DICOM Comprehensive 3D SR (calibration.sr.dcm or "
        "verification.sr.dcm; docs/pacs.md; needs highdicom: pip install 'needlect[sr]')",
    )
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
    add_outlier_options(p, "as calibrate's: ")


def run(args: argparse.Namespace) -> int:
    from needlect.app.batch.plan import check_outputs, plan_jobs
    from needlect.app.batch.pool import run_batch
    from needlect.app.batch.summary import format_outcomes, write_summary
    from needlect.errors import InvalidInputError

    if args.jobs is not None and args.jobs < 1:
        raise InvalidInputError(f"--jobs: expected a positive number, got {args.jobs}")
    if args.sr:
        from needlect.outputs.sr import require_highdicom

        require_highdicom()  # before any study runs
    out_dir, jobs = plan_jobs(
        args.root,
        args.out,
        method=args.method,
        exclude_outliers=args.exclude_outliers is not False,
        rrd=args.rrd,
        sr=args.sr,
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
        n_jobs = capped_jobs(args) if args.scheduler is None else None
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
    for o in result.failed:  # their errors are in the table, or whole below it
        print(f"  {o.path}: {o.status}")
    print(f"wrote {csv_path}\nwrote {pq_path}")
    return result.exit_code
