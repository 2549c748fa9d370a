"""Regenerate a synthetic phantom archive and reprocess it with ``needlect batch``.

The archive mimics what a lab keeps: offset sweeps taken on different days with different true
installation offsets θ_r, slice thicknesses and noise, and verification studies (position and
posture checks, compensated and not).  Every study comes with ``truth.json`` from the digital
twin, so after the batch this script prints measured against true θ_r.

Usage (from the repository root)::

    .venv/bin/python pipelines/synthetic_archive.py /tmp/needlect-archive          # make + run
    .venv/bin/python pipelines/synthetic_archive.py /tmp/needlect-archive --jobs 2
    .venv/bin/python pipelines/synthetic_archive.py /tmp/needlect-archive --no-generate  # rerun

Running it again without ``--regenerate`` keeps the studies, so ``needlect batch`` skips every
unchanged study (resume); ``--force`` is passed through to rerun them all.
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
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


def generate(root: Path, seed: int) -> None:
    """Write every study of :data:`STUDIES` under ``root`` (replacing what is there)."""
    for i, (name, extra) in enumerate(STUDIES.items()):
        cmd = [*NEEDLECT, "synth", str(root / name), *GEOMETRY, *extra]
        cmd += ["--seed", str(seed + i), "--force"]
        print("$", " ".join(cmd[2:]), flush=True)
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)


def compare(root: Path, out: Path) -> None:
    """Print measured vs true θ_r (sweeps) and the verdicts (checks) from the summary."""
    with (out / "summary.csv").open(encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    print(f"\n{'study':34} {'kind':15} {'status':8} {'θ_r true':>9} {'θ_r meas':>9} verdict")
    for r in rows:
        truth_path = root / r["path"] / "truth.json"
        truth = json.loads(truth_path.read_text()) if truth_path.is_file() else {}
        true_theta = truth.get("theta_r_deg", truth.get("theta_r_true_deg"))
        meas = r["theta_r_deg"]
        print(
            f"{r['path']:34} {r['kind']:15} {r['status']:8} "
            f"{'' if true_theta is None else f'{float(true_theta):9.3f}':>9} "
            f"{'' if not meas else f'{float(meas):9.3f}':>9} {r['verdict']}"
        )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("root", type=Path, help="archive folder (created)")
    ap.add_argument("--out", type=Path, help="batch output (default ROOT/needlect-batch)")
    ap.add_argument("--jobs", type=int, help="worker processes (default: cores)")
    ap.add_argument("--seed", type=int, default=100)
    ap.add_argument("--no-generate", action="store_true", help="reprocess only")
    ap.add_argument("--regenerate", action="store_true", help="rewrite existing studies")
    ap.add_argument("--force", action="store_true", help="rerun unchanged studies too")
    ap.add_argument("--rrd", action="store_true", help="also save Rerun recordings")
    args = ap.parse_args()
    root: Path = args.root
    if not args.no_generate and (args.regenerate or not root.exists()):
        generate(root, args.seed)
    out = args.out or root / "needlect-batch"
    cmd = [*NEEDLECT, "batch", str(root), "--out", str(out)]
    cmd += ["--jobs", str(args.jobs)] if args.jobs else []
    cmd += ["--force"] if args.force else []
    cmd += ["--rrd"] if args.rrd else []
    print("$", " ".join(cmd[2:]), flush=True)
    code = subprocess.run(cmd).returncode
    compare(root, out)
    print(f"\nneedlect batch exit code: {code} (0 ok, 1 internal error, 2 invalid, 3 failed)")
    return code


if __name__ == "__main__":
    raise SystemExit(main())
