"""The sweep planner against real synthetic calibrations (prints a table).

For 1, 2.5 and 5 mm contiguous slices at 20 HU (0.8 mm pixels), six sweeps each are written by
``needlect synth`` and calibrated by ``needlect calibrate --json -``, whole (11 scans) and as their
first and their last six scans (``plan_runs.py``; seeds 0-5, not those the model was fitted to).
Per setting the table gives :func:`needlect.calibrate.plan.plan_sweep`'s predicted 95 %
half-width against the mean of the measured ones (and their range), and how many of the
calibrations' intervals held the true θ_r.

``--fit-model`` instead measures the sweeps the detector's z model is fitted to (seeds 100-102,
at 20 and 40 HU, and at 1.0 mm pixels) and prints the model's constants
(``needlect.calibrate.plan.Z_MODEL``) with the pooled residual SDs.

    PYTHONPATH=. .venv/bin/python benchmarks/plan.py [--cache /tmp/plan.json]   # 6 min, 1 core
    PYTHONPATH=. .venv/bin/python benchmarks/plan.py --fit-model [--cache /tmp/model.json]
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any

from plan_runs import THETA_R_DEG, Setting, measure

from needlect.calibrate.plan import detector_z_sd_mm, plan_sweep


def _pooled_sd(rows: list[dict[str, Any]]) -> tuple[float, int]:
    rows = [r for r in rows if r["subset"] == "all"]
    dof = sum(r["dof"] for r in rows)
    return math.sqrt(sum(r["dof"] * r["residual_sd_mm"] ** 2 for r in rows) / dof), dof


def fit_model(cache: Path | None) -> int:
    thick = (1.0, 2.5, 5.0)
    settings = [Setting(t, n) for t in thick for n in (20.0, 40.0)] + [Setting(2.5, 20.0, 1.0)]
    res = measure(settings, [100, 101, 102], cache)
    print("per-scan z SD (pooled over 3 sweeps of 11 scans), mm")
    print(f"{'slices':>6} {'noise':>6} {'pixel':>6} {'SD mm':>7} {'dof':>4} {'model':>7}")
    for st in settings:
        sd, dof = _pooled_sd(res[st.key])
        model = detector_z_sd_mm(st.thickness_mm, st.thickness_mm, st.pixel_mm, st.noise_hu)
        m = f"{model:.4f}"
        print(
            f"{st.thickness_mm:>4g}mm {st.noise_hu:>4g}HU {st.pixel_mm:>4g}mm {sd:>7.4f} "
            f"{dof:>4} {m:>7}"
        )
    print()
    print("Z_MODEL: thickness -> (a mm, k mm/HU), sd^2 = a^2 + (k noise)^2 at 0.8 mm pixels")
    for t in thick:
        v20 = _pooled_sd(res[Setting(t, 20.0).key])[0] ** 2
        v40 = _pooled_sd(res[Setting(t, 40.0).key])[0] ** 2
        k2 = max((v40 - v20) / (1600.0 - 400.0), 0.0)
        a2 = max((v20 + v40) / 2.0 - k2 * 1000.0, 0.0)
        print(f"    {t}: ({math.sqrt(a2):.4f}, {math.sqrt(k2):.6f}),")
    return 0


def validate(cache: Path | None) -> int:
    settings = [Setting(t, 20.0) for t in (1.0, 2.5, 5.0)]
    res = measure(settings, list(range(6)), cache)
    print(
        "θ_r's 95 % half-width: the planner's prediction against real synthetic calibrations "
        f"(θ_r = {THETA_R_DEG}°, 20 mm steps, 20 HU, 0.8 mm pixels)"
    )
    print()
    header = (
        f"{'slices':>6} {'scans':>5} {'n':>3} {'z SD mm':>7} {'dof':>3} {'predicted °':>11} "
        f"{'measured mean °':>15} {'range °':>15} {'ratio':>5} {'held':>5}"
    )
    print(header)
    print("-" * len(header))
    worst = 0.0
    for st in settings:
        for scans, subsets in ((11, ("all",)), (6, ("first6", "last6"))):
            rows = [r for r in res[st.key] if r["subset"] in subsets]
            plan = plan_sweep(n_scans=scans, thickness_mm=st.thickness_mm, noise_hu=st.noise_hu)
            hw = [r["half_width_deg"] for r in rows]
            mean = sum(hw) / len(hw)
            held = sum(abs(r["theta_r_deg"] - THETA_R_DEG) <= r["half_width_deg"] for r in rows)
            ratio = plan.half_width_95_deg / mean
            worst = max(worst, abs(ratio - 1.0))
            print(
                f"{st.thickness_mm:>4g}mm {scans:>5} {len(rows):>3} {plan.z_sd_mm:>7.4f} "
                f"{plan.dof:>3} {plan.half_width_95_deg:>11.4f} {mean:>15.4f} "
                f"{min(hw):>7.4f}-{max(hw):<7.4f} {ratio:>5.2f} {held:>2}/{len(rows)}"
            )
    print()
    print(f"largest departure of predicted from measured mean: {100 * worst:.0f} %")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--fit-model", action="store_true")
    parser.add_argument("--cache", type=Path, default=None, help="JSON file of measured runs")
    args = parser.parse_args(argv)
    return fit_model(args.cache) if args.fit_model else validate(args.cache)


if __name__ == "__main__":
    sys.exit(main())
