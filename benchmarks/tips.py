"""Tip accuracy on gantry-tilted sweeps and random phantoms (prints a table).

The accuracy benchmark (``accuracy.py``) reports the worst tip of one sweep per row; this one
looks at many scans where the tip is hardest to place: offset sweeps on stacks tilted by ±20°
at 1, 2.5 and 5 mm (two or three sweeps each, 154 scans), and the 100 random phantoms of
``accuracy.py`` (oblique needles, clutter, streaks, tilted stacks among them).  Per group: the
tip's error along the needle (mean and RMS: a bias shows in the mean), and the distance from
the true tip (median, 90th percentile, worst).

``--bevel`` measures bevelled tips instead: untilted offset sweeps at 1, 2.5 and 5 mm and at
the paper's 512 px / 0.8 mm, with the needle's tip cut square, at 25° (a 2.7 mm face on the
18 G needle) and at 15° (4.7 mm).  The true tip is the bevel's point (the needle's deepest
reach); the measured one is where the needle's signal falls to half, which a bevel moves back
by about half its face, unless the detector is told the bevel (``told``: the manifest's
``needle_bevel_deg``), which moves the tip forward by half the face.

    .venv/bin/python benchmarks/tips.py [--bevel]    # 2-4 minutes on one core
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
from needlect.synth.phantom import Needle
from needlect.synth.render import render_volume


def sweep_tip_errors(
    case: Case, bevel_deg: float = 90.0, bevel_known: bool = False
) -> list[tuple[float, float]]:
    """Every scan's tip error of the sweep of ``case``: along the needle, and the distance."""
    out = []
    # tilted: 60 mm deep (sweep_plan)
    for _, needle, _, m in measured_sweep(case, bevel_deg, bevel_known):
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
                rows.extend(sweep_tip_errors(case))
    rows = result.setdefault("random phantoms", [])
    for geo, needle, clutter, opts in random_phantom_cases(100):
        m = measure_needle(render_volume(geo, needle, clutter, opts), needle.direction)
        err = m.tip_mm - needle.tip
        rows.append((float(err @ needle.direction), float(np.linalg.norm(err))))
    return result


def bevel_groups() -> dict[str, list[tuple[float, float]]]:
    result: dict[str, list[tuple[float, float]]] = {}
    for bevel in (90.0, 25.0, 15.0):
        face = Needle((0.0, 0.0, 1.0), (0.0, 0.0, 0.0), bevel_deg=bevel).bevel_length_mm
        for thickness, ssp, rows in (
            (1.0, "gaussian", 256),
            (2.5, "triangle", 256),
            (5.0, "gaussian", 256),
            (2.5, "gaussian", 512),
        ):
            case = Case(
                -10.08,
                thickness,
                thickness,
                ssp=ssp,
                seed=70 + int(2 * thickness),
                rows=rows,
                pixel_mm=0.8 if rows == 512 else 1.0,
            )
            name = f"T={thickness:.1f}{' 512px' if rows == 512 else ''} bevel {bevel:.0f}°"
            result[f"{name} (face {face:.1f})"] = sweep_tip_errors(case, bevel)
            if bevel < 90.0:
                result[f"{name}, told"] = sweep_tip_errors(case, bevel, bevel_known=True)
    return result


def main() -> int:
    bevel = "--bevel" in sys.argv[1:]
    width = 32 if bevel else 22
    t0 = time.time()
    header = (
        f"{'group':{width}s} {'scans':>5s} {'along mean':>10s} {'along rms':>9s} "
        f"{'median':>6s} {'p90':>6s} {'max':>6s}"
    )
    print(header)
    print("-" * len(header))
    for name, rows in (bevel_groups() if bevel else groups()).items():
        a = np.array(rows)
        print(
            f"{name:{width}s} {len(a):5d} {a[:, 0].mean():+10.3f} "
            f"{np.sqrt(np.mean(a[:, 0] ** 2)):9.3f} "
            f"{np.median(a[:, 1]):6.3f} {np.percentile(a[:, 1], 90):6.3f} {a[:, 1].max():6.3f}",
            flush=True,
        )
    print(f"\n(tip errors in mm; {time.time() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
