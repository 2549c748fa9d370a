"""Regenerate a synthetic phantom archive and reprocess it with ``needlect batch``.

The archive mimics what a lab keeps: offset sweeps taken on different days with different true
installation offsets θ_r, slice thicknesses and noise, and verification studies (position and
posture checks, compensated and not).  Every study comes with ``truth.json`` from the digital
twin, so after the batch this script prints measured against true θ_r.

Usage (from the repository root)::

    .venv/bin/python pipelines/synthetic_archive.py /tmp/needlect-archive          # make + run
    .venv/bin/python pipelines/synthetic_archive.py /tmp/needlect-archive --jobs 2
    .venv/bin/python pipelines/synthetic_archive.py /tmp/needlect-archive --no-generate  # rerun
    .venv/bin/python pipelines/synthetic_archive.py /tmp/needlect-archive --regenerate --readme

Running it again without ``--regenerate`` keeps the studies, so ``needlect batch`` skips every
unchanged study (resume); ``--force`` is passed through to rerun them all.  ``--readme`` writes
the table it prints into ``pipelines/README.md`` (between its ``synthetic_archive`` markers), so
the README shows what the script prints today; ``--only NAME`` writes just some of the studies
(each with the seed it has in the whole archive), which ``tests/docs/test_pipelines.py`` uses to
check that README table against a run.
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

NEEDLECT = [sys.executable, "-m", "needlect"]
#: Image size of the archive's scans (small, so the example runs in about a minute).
GEOMETRY = ["--rows", "256", "--cols", "256", "--pixel-mm", "1.6"]

#: name -> extra `needlect synth` options.  Offset sweeps vary θ_r, thickness and noise.
STUDIES: dict[str, list[str]] = {
    "2024-03-sweep-thin": ["--theta-r-deg", "-10.08", "--thickness-mm", "1.25", "--slices", "32"],
    "2024-03-sweep": ["--theta-r-deg", "-10.08", "--thickness-mm", "2.5", "--slices", "16"],
    "2024-06-sweep-noisy": ["--theta-r-deg", "-4.5", "--noise-hu", "45", "--slices", "16"],
    "2024-09-sweep-thick": ["--theta-r-deg", "6.0", "--thickness-mm", "5.0", "--slices", "10"],
    "2024-09-position-compensated": [
        "--kind",
        "position-check",
        "--theta-r-deg",
        "6.0",
        "--compensated",
        "--slices",
        "16",
    ],
    "2024-09-position-uncompensated": [
        "--kind",
        "position-check",
        "--theta-r-deg",
        "6.0",
        "--uncompensated",
        "--slices",
        "16",
    ],
    "2024-09-posture-compensated": [
        "--kind",
        "posture-check",
        "--theta-r-deg",
        "6.0",
        "--compensated",
        "--slices",
        "16",
    ],
}


#: The README's table of :func:`compare`'s output lies between these two lines.
README = Path(__file__).with_name("README.md")
README_BEGIN = "<!-- synthetic_archive.py --readme: begin (generated, do not edit) -->"
README_END = "<!-- synthetic_archive.py --readme: end -->"

#: :func:`compare`'s columns: (heading, width); the last one is not padded.
COLUMNS = (
    ("study", 34),
    ("kind", 15),
    ("status", 8),
    ("θ_r true", 9),
    ("θ_r meas", 9),
    ("θ_r 95% CI", 18),
    ("verdict", 0),
)


def format_row(cells: Sequence[str]) -> str:
    """One line of :func:`compare`'s table: text cells left-aligned, numbers right-aligned."""
    parts = []
    for (heading, width), cell in zip(COLUMNS, cells, strict=True):
        right = heading.startswith("θ_r")
        parts.append(cell.rjust(width) if right else cell.ljust(width))
    return " ".join(parts).rstrip()


def generate(root: Path, seed: int, only: Sequence[str] = ()) -> None:
    """Write the studies of :data:`STUDIES` (or just ``only``) under ``root``, replacing them.

    Each study's seed is ``seed`` plus its place in :data:`STUDIES`, with or without ``only``.
    """
    for i, (name, extra) in enumerate(STUDIES.items()):
        if only and name not in only:
            continue
        cmd = [*NEEDLECT, "synth", str(root / name), *GEOMETRY, *extra]
        cmd += ["--seed", str(seed + i), "--force"]
        print("$", " ".join(cmd[2:]), flush=True)
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)


def compare(root: Path, out: Path) -> list[str]:
    """Measured vs true θ_r (sweeps) and the verdicts (checks) from the summary, as lines."""
    with (out / "summary.csv").open(encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    lines = [format_row([heading for heading, _ in COLUMNS])]
    for r in rows:
        truth_path = root / r["path"] / "truth.json"
        truth = json.loads(truth_path.read_text()) if truth_path.is_file() else {}
        true_theta = truth.get("theta_r_deg", truth.get("theta_r_true_deg"))
        meas, lo, hi = r["theta_r_deg"], r["theta_r_ci95_lo_deg"], r["theta_r_ci95_hi_deg"]
        cells = [
            r["path"],
            r["kind"],
            r["status"],
            "" if true_theta is None else f"{float(true_theta):.3f}",
            f"{float(meas):.3f}" if meas else "",
            f"[{float(lo):.3f}, {float(hi):.3f}]" if lo and hi else "",
            r["verdict"],
        ]
        lines.append(format_row(cells))
    return lines


def write_readme(lines: Sequence[str], readme: Path = README) -> None:
    """Replace the table between :data:`README_BEGIN` and :data:`README_END` in ``readme``."""
    text = readme.read_text(encoding="utf-8")
    head, sep, rest = text.partition(README_BEGIN + "\n")
    _, sep2, tail = rest.partition(README_END)
    if not sep or not sep2:
        raise SystemExit(f"{readme}: no {README_BEGIN!r} ... {README_END!r} block to rewrite")
    block = "```\n" + "\n".join(lines) + "\n```\n"
    readme.write_text(head + sep + block + sep2 + tail, encoding="utf-8")


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", type=Path, help="archive folder (created)")
    ap.add_argument("--out", type=Path, help="batch output (default ROOT/needlect-batch)")
    ap.add_argument("--jobs", type=int, help="worker processes (default: cores)")
    ap.add_argument("--seed", type=int, default=100)
    ap.add_argument("--no-generate", action="store_true", help="reprocess only")
    ap.add_argument("--regenerate", action="store_true", help="rewrite existing studies")
    ap.add_argument("--force", action="store_true", help="rerun unchanged studies too")
    ap.add_argument("--rrd", action="store_true", help="also save Rerun recordings")
    ap.add_argument(
        "--only",
        action="append",
        default=[],
        choices=list(STUDIES),
        metavar="STUDY",
        help="write only this study (repeatable; the batch still runs every study under ROOT)",
    )
    ap.add_argument(
        "--readme",
        action="store_true",
        help=f"write the table into {README.parent.name}/{README.name} (the whole archive only)",
    )
    args = ap.parse_args(argv)
    if args.readme and args.only:
        ap.error("--readme shows the whole archive: not with --only")
    root: Path = args.root
    if not args.no_generate and (args.regenerate or not root.exists()):
        generate(root, args.seed, args.only)
    out = args.out or root / "needlect-batch"
    cmd = [*NEEDLECT, "batch", str(root), "--out", str(out)]
    cmd += ["--jobs", str(args.jobs)] if args.jobs else []
    cmd += ["--force"] if args.force else []
    cmd += ["--rrd"] if args.rrd else []
    print("$", " ".join(cmd[2:]), flush=True)
    code = subprocess.run(cmd).returncode
    lines = compare(root, out)
    print("", *lines, sep="\n")
    if args.readme:
        studies = {line.split()[0] for line in lines[1:]}
        if studies != set(STUDIES) or args.seed != ap.get_default("seed"):
            raise SystemExit(f"--readme: {root} is not the whole archive at the default seed")
        write_readme(lines)
        print(f"\nwrote the table into {README}")
    print(f"\nneedlect batch exit code: {code} (0 ok, 1 internal error, 2 invalid, 3 failed)")
    return code


if __name__ == "__main__":
    raise SystemExit(main())
