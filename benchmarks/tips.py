"""Tip accuracy on gantry-tilted sweeps and random phantoms (prints a table).

The accuracy benchmark (``accuracy.py``) reports the worst tip of one sweep per row; this one
looks at many scans where the tip is hardest to place: offset sweeps on stacks tilted by ±20°
at 1, 2.5 and 5 mm (two or three sweeps each, 154 scans), and the 100 random phantoms of
``accuracy.py`` (oblique needles, clutter, streaks, tilted stacks among them).  Per group: the
tip's error along the needle (mean and RMS: a bias shows in the mean), and the distance from
the true tip (median, 90th percentile, worst).

    .venv/bin/python benchmarks/tips.py     # 2-4 minutes on one core
"""

from __future__ import annotations

from needlect.workers import one_blas_thread

# as the needlect command does (cli.run), before anything loads numpy: a BLAS thread per
# core would spin on the other core for nothing (needlect's linear algebra is tiny)
one_blas_thread()

import sys
import time

import numpy as np
from accuracy import Case, measured_sweep, random_phantom_cases

from needlect.detect import measure_needle
from needlect.synth.render import render_volume


def tilted_sweep(case: Case) -> list[tuple[float, float]]:
    out = []
    for _, needle, _, m in measured_sweep(case):  # tilted: 60 mm deep (sweep_plan)
        err = m.tip_mm - needle.tip
        out.append((float(err @ needle.direction), float(np.linalg.norm(err))))
    return out


def groups() -> dict[str, list[tuple[float, float]]]:
    result: dict[str, list[tuple[float, float]]] = {}
    for thickness in (2.5, 1.0, 5.0):
        for tilt in (-20.0, 20.0):
            rows = result.setdefault(f"T={thickness:.1f} tilt {tilt:+.0f}°", [])
            for s in (0, 1, 2) if thickness == 2.5 else (0, 1):
                ssp = ("gaussian", "triangle")[s % 2]
                case = Case(
                    -10.08,
                    thickness,
                    thickness,
                    ssp=ssp,
                    tilt_deg=tilt,
                    seed=90 + int(tilt) + s,
                )
                rows.extend(tilted_sweep(case))
    rows = result.setdefault("random phantoms", [])
    for geo, needle, clutter, opts in random_phantom_cases(100):
        m = measure_needle(render_volume(geo, needle, clutter, opts), needle.direction)
        err = m.tip_mm - needle.tip
        rows.append((float(err @ needle.direction), float(np.linalg.norm(err))))
    return result


def main() -> int:
    t0 = time.time()
    header = (
        f"{'group':22s} {'scans':>5s} {'along mean':>10s} {'along rms':>9s} "
        f"{'median':>6s} {'p90':>6s} {'max':>6s}"
    )
    print(header)
    print("-" * len(header))
    for name, rows in groups().items():
        a = np.array(rows)
        print(
            f"{name:22s} {len(a):5d} {a[:, 0].mean():+10.3f} {np.sqrt(np.mean(a[:, 0] ** 2)):9.3f} "
            f"{np.median(a[:, 1]):6.3f} {np.percentile(a[:, 1], 90):6.3f} {a[:, 1].max():6.3f}",
            flush=True,
        )
    print(f"\n(tip errors in mm; {time.time() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
