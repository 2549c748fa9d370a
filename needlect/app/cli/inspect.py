"""``needlect inspect``: the CT series under a folder or of one file (:mod:`needlect.io`), and
how a study's scans map onto them."""

from __future__ import annotations

import argparse
import sys
from typing import Any

from needlect.app.cli.common import TAIL_CODES, new_command

EPILOG = (
    """\
exit codes:
  0    listed (series that cannot be used and scans that match no series are listed too;
       for one file, its series, or why it is skipped)
  2    invalid input: DIR|FILE is missing or DIR empty, its study.toml is malformed,
       or --json cannot be written
"""
    + TAIL_CODES
)


def add(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = new_command(
        sub,
        "inspect",
        "List the CT series found under a folder (headers only), the files skipped and why, "
        "and for a study how its scans map onto the series; or what one file is.",
        run,
        EPILOG,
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
    from needlect.io.manifest import MANIFEST_NAME, load_study
    from needlect.io.resolve import resolve_scan
    from needlect.io.study import Scan

    if not (Path(folder) / MANIFEST_NAME).is_file():
        return []
    study = load_study(folder, index=index)
    rows: list[dict[str, object]] = []
    seen: dict[str, Scan] = {}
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
                row["error"] = f"names the same series as {seen[series.series_uid].where}"
            seen.setdefault(series.series_uid, scan)
        rows.append(row)
    return rows


def _format_scans(rows: list[dict[str, object]]) -> str:
    from needlect.outputs.summary import table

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


def run(args: argparse.Namespace) -> int:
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
    print(format_index(index, given=args.folder))
    if result["scans"]:
        print()
        print(f"study.toml scans -> series ({len(result['scans'])} scans):")
        print(_format_scans(result["scans"]))
    return 0
