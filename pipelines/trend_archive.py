"""A synthetic archive of monthly calibrations with one drift, and ``needlect trend`` finding it.

Eight offset sweeps a month apart (small scans, so the whole example runs in well under a
minute): θ_r stays at −10.08° (± a few hundredths, as a robot wheeled back into place would)
for five months, then the installation moves by +0.4° and stays there.  The script writes them
with ``needlect synth --acquisition-date``, reprocesses them with ``needlect batch``, and runs
``needlect trend`` on the batch summary, which flags the first calibration after the move.

Usage (from the repository root)::

    .venv/bin/python pipelines/trend_archive.py /tmp/needlect-trend            # make + run
    .venv/bin/python pipelines/trend_archive.py /tmp/needlect-trend --jobs 2
    .venv/bin/python pipelines/trend_archive.py /tmp/needlect-trend --reference-until 2025-05-31

It writes ``OUT/trend.csv`` and ``OUT/trend.png`` (OUT: ``ROOT/needlect-batch``) beside the
summary; ``tests/test_trend.py`` runs it and checks that the move, and nothing else, is flagged.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

NEEDLECT = [sys.executable, "-m", "needlect"]
#: small scans: 160 × 160 pixels of 1.6 mm, 12 slices of 2.5 mm (about 2 s a study)
GEOMETRY = ["--rows", "160", "--cols", "160", "--pixel-mm", "1.6", "--slices", "12"]
#: study -> (acquisition date, true θ_r in deg): stable, then a move of +0.4° from June
STUDIES: dict[str, tuple[str, float]] = {
    "2025-01-sweep": ("2025-01-14", -10.08),
    "2025-02-sweep": ("2025-02-11", -10.06),
    "2025-03-sweep": ("2025-03-11", -10.10),
    "2025-04-sweep": ("2025-04-15", -10.07),
    "2025-05-sweep": ("2025-05-13", -10.09),
    "2025-06-sweep": ("2025-06-10", -9.68),
    "2025-07-sweep": ("2025-07-15", -9.69),
    "2025-08-sweep": ("2025-08-12", -9.67),
}
#: the first calibration after the move: the one ``needlect trend`` must flag
DRIFT_STUDY = "2025-06-sweep"


def generate(root: Path, seed: int) -> None:
    """Write the studies of :data:`STUDIES` under ``root``, replacing them."""
    for i, (name, (date, theta)) in enumerate(STUDIES.items()):
        cmd = [*NEEDLECT, "synth", str(root / name), *GEOMETRY, "--theta-r-deg", str(theta)]
        cmd += ["--acquisition-date", date, "--seed", str(seed + i), "--force"]
        print("$", " ".join(cmd[2:]), flush=True)
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", type=Path, help="archive folder (created)")
    ap.add_argument("--jobs", type=int, help="batch worker processes (default: cores)")
    ap.add_argument("--seed", type=int, default=300)
    ap.add_argument("--no-generate", action="store_true", help="reprocess only")
    ap.add_argument(
        "--reference-until",
        metavar="YYYY-MM-DD",
        help="passed to needlect trend (default: each calibration against the ones before)",
    )
    args = ap.parse_args(argv)
    root: Path = args.root
    if not args.no_generate:
        generate(root, args.seed)
    out = root / "needlect-batch"
    cmd = [*NEEDLECT, "batch", str(root), "--out", str(out)]
    cmd += ["--jobs", str(args.jobs)] if args.jobs else []
    print("$", " ".join(cmd[2:]), flush=True)
    code = subprocess.run(cmd, stdout=subprocess.DEVNULL).returncode
    if code != 0:
        print(f"needlect batch exit code: {code}", file=sys.stderr)
        return code
    cmd = [*NEEDLECT, "trend", str(out / "summary.csv")]
    cmd += ["--csv", str(out / "trend.csv"), "--png", str(out / "trend.png")]
    cmd += ["--reference-until", args.reference_until] if args.reference_until else []
    print("$", " ".join(cmd[2:]), flush=True)
    return subprocess.run(cmd).returncode


if __name__ == "__main__":
    raise SystemExit(main())
