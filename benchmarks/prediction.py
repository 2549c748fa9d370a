"""Coverage of the predicted target error on the digital twin (prints a table).

Each trial is one simulated calibration followed by compensated motions:

1. the offset sweep's z_CT as the sweep fit sees them: ``z = −sin θ_r · y_W + bias + noise`` at
   the paper's y_W (0-200 mm per 20 mm, or its first six), with θ_r = −10.08°, each scan at a
   random slice phase φ, the slices' sampling bias ``b1 sin 2πφ + b2 sin 4πφ`` with the
   harmonics a calibration with the real detector fitted at that slice thickness (``HARMONICS``,
   ``needlect synth`` + ``needlect calibrate`` on a 320 x 256 x 16 phantom at 0.8 mm, seed 7),
   and normal noise of the detector's per-scan z SD at that setting
   (:func:`needlect.calibrate.plan.detector_z_sd_mm`, 20 HU);
2. the real fit (:func:`needlect.calibrate.fit_sweep`, with the scans' slice grids, so the
   slice-phase correction runs as in ``needlect calibrate``) gives θ_r's estimate, its standard
   error and degrees of freedom;
3. the twin (:func:`needlect.synth.twin.plan_scan`) plans the real needle for doctor-frame targets
   compensated with that estimate; the observed error adds a measurement of the needle, its tip
   with ``TIP_SE_MM`` per axis and its direction with ``DIRECTION_SE_DEG`` per component across
   it (the column ``cal only`` leaves the measurement out);
4. :func:`needlect.calibrate.predict.predict_target_error` predicts the 95 % bounds from the
   fit's θ_r uncertainty and the measurement's; a trial is covered when the observed error is
   at most the bound.

Targets: tips at 50, 224 (the twin's home) and 400 mm horizontally from the vertical through
Σ_D's origin, the needle at φ_A = 30°, φ_B = 10°; and ``verify ΔY_D``: the displacement from the
home to 200 mm along Y_D, as ``needlect verify`` measures it against its reference scan (both
tips measured).

    PYTHONPATH=. .venv/bin/python benchmarks/prediction.py [--trials 400]   # about a minute
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np

from needlect import frames
from needlect import robot as rb
from needlect.calibrate import fit_sweep
from needlect.calibrate.plan import detector_z_sd_mm
from needlect.calibrate.predict import predict_target_error, theta_r_uncertainty_from_fit
from needlect.synth import twin
from needlect.verify import angle_error_deg

THETA_R_DEG = -10.08
#: the slice-phase harmonics (mm) a real calibration fitted, by slice thickness (mm)
HARMONICS = {1.0: (-0.015, -0.008), 2.5: (-0.124, -0.011), 5.0: (-0.299, 0.014)}
TIP_SE_MM = 0.2
DIRECTION_SE_DEG = 0.05
PHI_A_DEG, PHI_B_DEG = 30.0, 10.0
HOME_D_MM = np.array([200.0, -100.0, -200.0])
N_SAMPLES = 20_000  # per prediction: the 95 % quantile to about 1 %


def simulate_fit(rng: np.random.Generator, thickness_mm: float, n_scans: int):  # type: ignore[no-untyped-def]
    y = 20.0 * np.arange(n_scans)
    z_true = -math.sin(math.radians(THETA_R_DEG)) * y
    phase = rng.uniform(0.0, 1.0, n_scans)
    b1, b2 = HARMONICS[thickness_mm]
    sd = detector_z_sd_mm(thickness_mm, thickness_mm, 0.8, 20.0)
    z = (
        z_true
        + b1 * np.sin(2 * np.pi * phase)
        + b2 * np.sin(4 * np.pi * phase)
        + rng.normal(0.0, sd, n_scans)
    )
    grids = [
        (float(zt - ph * thickness_mm), thickness_mm) for zt, ph in zip(z_true, phase, strict=True)
    ]
    return fit_sweep(y, z, slice_grids=grids)


def _measured_dir(rng: np.random.Generator, d: np.ndarray) -> np.ndarray:
    e1 = np.cross(d, [1.0, 0.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    a, b = rng.normal(0.0, math.radians(DIRECTION_SE_DEG), 2)
    v = d + a * e1 + b * e2
    return np.asarray(v / np.linalg.norm(v))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--trials", type=int, default=400)
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args(argv)
    robot = rb.default_robot()
    d_from_ct = frames.doctor_from_ct()
    unit = HOME_D_MM[:2] / np.linalg.norm(HOME_D_MM[:2])
    targets: list[tuple[str, np.ndarray, np.ndarray | None]] = [
        (f"{L:.0f} mm", np.array([unit[0] * L, unit[1] * L, -200.0]), None) for L in (50, 224, 400)
    ]
    targets.append(("verify ΔY_D", HOME_D_MM + np.array([0.0, 200.0, 0.0]), HOME_D_MM))
    t0 = time.time()
    print(
        f"coverage of the 95 % predictions, {args.trials} simulated calibrations per row; "
        f"θ_r = {THETA_R_DEG}°, tip SE {TIP_SE_MM} mm/axis, direction SE {DIRECTION_SE_DEG}°"
    )
    print()
    header = (
        f"{'slices':>6} {'scans':>5} {'target':>12} {'lever mm':>8} {'pos95 mm':>8} "
        f"{'pos cov':>7} {'cal only':>8} {'ang95 °':>7} {'ang cov':>7} {'cal only':>8}"
    )
    print(header)
    print("-" * len(header))
    worst = 0.0
    for thickness in (1.0, 2.5, 5.0):
        for n_scans in (11, 6):
            rng = np.random.default_rng([args.seed, int(10 * thickness), n_scans])
            hits = {name: np.zeros(4) for name, _, _ in targets}
            bounds: dict[str, list[tuple[float, float]]] = {name: [] for name, _, _ in targets}
            for _ in range(args.trials):
                fit = simulate_fit(rng, thickness, n_scans)
                unc = theta_r_uncertainty_from_fit(fit)
                setup = twin.TwinSetup(THETA_R_DEG, fit.theta_r_deg, robot)
                origin = setup.doctor_origin_ct_mm
                for name, target, ref in targets:
                    scan = twin.plan_scan(setup, target, PHI_A_DEG, PHI_B_DEG, name)
                    tip_d = d_from_ct @ (np.asarray(scan.tip_ct_mm) - origin)
                    err = tip_d - target
                    if ref is not None:
                        rs = twin.plan_scan(setup, ref, PHI_A_DEG, PHI_B_DEG, "ref")
                        err = err - (d_from_ct @ (np.asarray(rs.tip_ct_mm) - origin) - ref)
                    noise = rng.normal(0.0, TIP_SE_MM, 3)
                    if ref is not None:
                        noise += rng.normal(0.0, TIP_SE_MM, 3)
                    ideal = np.asarray(scan.ideal_direction_ct)
                    true_dir = np.asarray(scan.direction_ct)
                    ang_cal = angle_error_deg(true_dir, ideal)
                    ang_obs = angle_error_deg(_measured_dir(rng, true_dir), ideal)
                    common = dict(
                        theta_r_se_deg=unc.theta_r_se_deg,
                        dof=unc.dof,
                        phi_a_deg=PHI_A_DEG,
                        phi_b_deg=PHI_B_DEG,
                        reference_d_mm=ref,
                        n_samples=N_SAMPLES,
                    )
                    pred = predict_target_error(
                        target,
                        measurement_tip_se_mm=TIP_SE_MM,
                        measurement_direction_se_deg=DIRECTION_SE_DEG,
                        **common,  # type: ignore[arg-type]
                    )
                    hits[name] += [
                        float(np.linalg.norm(err + noise)) <= pred.position_95_mm,
                        float(np.linalg.norm(err)) <= pred.position_95_calibration_mm,
                        ang_obs <= pred.angle_95_deg,
                        ang_cal <= pred.angle_95_calibration_deg,
                    ]
                    bounds[name].append((pred.position_95_mm, pred.angle_95_deg))
            for name, target, ref in targets:
                cov = 100.0 * hits[name] / args.trials
                lever = np.linalg.norm((target - (0 if ref is None else ref))[:2])
                b = np.median(np.array(bounds[name]), axis=0)
                worst = max(worst, float(np.max(np.abs(cov - 95.0))))
                print(
                    f"{thickness:>4g}mm {n_scans:>5} {name:>12} {lever:>8.0f} {b[0]:>8.3f} "
                    f"{cov[0]:>6.1f}% {cov[1]:>7.1f}% {b[1]:>7.3f} {cov[2]:>6.1f}% {cov[3]:>7.1f}%"
                )
    print()
    print(
        f"largest departure from 95 %: {worst:.1f} points (binomial SE at {args.trials} trials: "
        f"{100 * math.sqrt(0.05 * 0.95 / args.trials):.1f}); {time.time() - t0:.0f} s"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
