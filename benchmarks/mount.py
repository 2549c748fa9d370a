"""Mount sweeps on the synthetic twin: the whole mount rotation against its truth.

Every row renders a mount sweep (x_W 0 -> 100 mm and y_W 0 -> 200 mm per 20 mm, the needle
tilted 30° in the axial plane; a robot with a known θ_r, two tilts and an x_W–y_W squareness
error), measures every scan with ``measure_needle`` as ``needlect calibrate`` does, fits the
mount (:func:`needlect.calibrate.mount.fit_mount`) and compares with the truth: the error of θ_r
and of each tilt, whether the 95 % intervals and the rotation's 95 % bound cover the truth, the
squareness found, and θ_r from the y_W scans alone (eqs. 17-18, the offset sweep's fit) for
comparison.

    python benchmarks/mount.py            # 1 mm and 2.5 mm slices, 10 seeds each
    python benchmarks/mount.py --seeds 3  # quicker
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass

import numpy as np

from needlect.calibrate import calibrate_sweep
from needlect.calibrate.mount import fit_mount
from needlect.calibrate.rotations import rotation_error_deg
from needlect.detect import measure_needle
from needlect.synth.mount import mount_sweep_plan
from needlect.synth.render import RenderOptions, render_volume
from needlect.workers import one_blas_thread


@dataclass(frozen=True)
class Row:
    thickness_mm: float
    theta_r_deg: float = -10.08
    tilt_x_deg: float = 0.3
    tilt_y_deg: float = -0.2
    squareness_deg: float = 0.0
    noise_hu: float = 20.0


def _covers(interval: tuple[float, float], truth: float) -> float:
    return float(interval[0] <= truth <= interval[1])


def run(row: Row, seed: int) -> dict[str, float]:
    plan = mount_sweep_plan(
        row.theta_r_deg,
        tilt_x_deg=row.tilt_x_deg,
        tilt_y_deg=row.tilt_y_deg,
        squareness_deg=row.squareness_deg,
        thickness_mm=row.thickness_mm,
        n_slices=max(12, math.ceil(16 / row.thickness_mm)),
        seed=seed,
    )
    pos, tips, dirs, points, meas, y_only = [], [], [], [], [], []
    for k, scan in enumerate(plan.scans):
        opts = RenderOptions(noise_hu=row.noise_hu, seed=seed * 1000 + k)
        vol = render_volume(scan.geometry, scan.needles[0], plan.clutter, opts)
        truth_dir = np.asarray(plan.truth["needle_direction_ct"])
        m = measure_needle(vol, ideal_direction=truth_dir)
        p = [float(scan.manifest[a]) for a in ("x_w_mm", "y_w_mm", "z_w_mm")]  # type: ignore[arg-type]
        pos.append(p)
        tips.append(m.tip_mm)
        dirs.append(m.direction)
        points.append(m.axis_point_mm if m.axis_point_mm is not None else m.tip_mm)
        meas.append(m)
        if p[0] == 0.0 and p[2] == 0.0:
            y_only.append((p[1], m))
    fit = fit_mount(
        pos, tips, dirs, axis_points_ct_mm=points, slice_grids=[m.slice_grid_z_mm for m in meas]
    )
    truth_rot = np.asarray(plan.truth["ct_from_world"])
    sweep = calibrate_sweep([y for y, _ in y_only], [m for _, m in y_only])
    out = {
        "theta": fit.theta_r_deg - row.theta_r_deg,
        "tilt_x": fit.tilt_x_deg - row.tilt_x_deg,
        "tilt_y": fit.tilt_y_deg - row.tilt_y_deg,
        "rot_err": rotation_error_deg(fit.ct_from_world, truth_rot),
        "rot_bound": fit.rotation_ci95_deg,
        "theta_cover": _covers(fit.theta_r_ci95_deg, row.theta_r_deg),
        "tilt_x_cover": _covers(fit.tilt_x_ci95_deg, row.tilt_x_deg),
        "tilt_y_cover": _covers(fit.tilt_y_ci95_deg, row.tilt_y_deg),
        "square": fit.squareness[0].deviation_deg - row.squareness_deg,
        "sigma_across": fit.sigma_across_mm,
        "sigma_along": fit.sigma_along_mm,
        "phase": float(bool(fit.phase_harmonics_mm)),
        "sheared": float(fit.squareness_fitted),
        "theta_y_only": (sweep.fit.theta_r_deg - row.theta_r_deg) if sweep.fit else math.nan,
    }
    return out


def summary_line(row: Row, rs: list[dict[str, float]]) -> str:
    """One table row: the worst errors over the seeds, the share of seeds covered."""

    def worst(key: str) -> float:
        return max(abs(r[key]) for r in rs)

    def share(key: str) -> float:
        return float(np.mean([r[key] for r in rs]))

    cover_rot = float(np.mean([r["rot_err"] <= r["rot_bound"] for r in rs]))
    covers = "/".join(
        f"{v:.2f}" for v in (share("theta_cover"), share("tilt_x_cover"), share("tilt_y_cover"))
    )
    return (
        f"{row.thickness_mm:6.1f}  {row.squareness_deg:7.2f}  {len(rs):5d}  "
        f"{worst('theta'):9.4f}  {worst('tilt_x'):8.4f}  {worst('tilt_y'):8.4f}  "
        f"{worst('rot_err'):8.4f}  {np.median([r['rot_bound'] for r in rs]):7.4f}  "
        f"{covers}/{cover_rot:.2f}  {worst('square'):8.4f}  "
        f"{np.median([r['sigma_across'] for r in rs]):6.3f}  "
        f"{np.median([r['sigma_along'] for r in rs]):6.3f}  {worst('theta_y_only'):13.4f}"
    )


HEADER = (
    f"{'slices':>6}  {'square°':>7}  {'seeds':>5}  {'θ_r err°':>9}  {'tilt_x°':>8}  "
    f"{'tilt_y°':>8}  {'rot err°':>8}  {'bound°':>7}  {'cover θ/x/y/rot':>15}  {'sq err°':>8}  "
    f"{'σ⊥ mm':>6}  {'σ∥ mm':>6}  {'θ_r y_W only°':>13}"
)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--quick", action="store_true", help="the 1 mm square row only")
    args = parser.parse_args(argv)
    one_blas_thread()
    print(HEADER)
    rows = [Row(1.0)] if args.quick else [Row(1.0), Row(2.5), Row(1.0, squareness_deg=0.1)]
    for row in rows:
        print(summary_line(row, [run(row, s) for s in range(args.seeds)]))
        sys.stdout.flush()
    print("errors: the worst over the seeds; cover: the share of seeds whose 95 % interval")
    print("holds the truth (θ_r, tilt_x, tilt_y, and the rotation's error bound)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
