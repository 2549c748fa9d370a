"""The JSON contract of a study's result (``calibration.json``, ``verification.json``): every
key is documented in docs/json.md, which a test holds to what these functions write."""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

from needlect import __version__
from needlect.calibrate import SweepConsistency
from needlect.results import (
    AnyResult,
    CalibrationResult,
    MountCalibrationResult,
    ScanResult,
    VerificationResult,
    acquisition_date,
    scan_info_notes,
    scan_warnings,
)


def result_record(result: AnyResult) -> dict[str, Any]:
    """The JSON of a calibration, a mount calibration or a verification."""
    if isinstance(result, CalibrationResult):
        return calibration_record(result)
    if isinstance(result, MountCalibrationResult):
        return mount_record(result)
    return verification_record(result)


def consistency_record(c: SweepConsistency | None) -> dict[str, Any] | None:
    """The JSON of a study's consistency check (the per-scan findings are in the scans)."""
    if c is None:
        return None
    return {"length_mm": c.length_mm, "length_spread_mm": c.length_spread_mm, "n_whole": c.n_whole}


def ends_record(result: CalibrationResult | MountCalibrationResult) -> dict[str, Any] | None:
    """The JSON of the sweep's tip and root lines (the per-scan points are in the scans)."""
    e = result.ends
    if e is None:
        return None
    return {
        "length_mm": e.length_mm,
        "axes": list(e.axes),
        "steps_per_mm": [list(v) for v in e.steps_per_mm],
        "tip_scatter_mm": e.tip_scatter_mm,
        "root_scatter_mm": e.root_scatter_mm,
        "tip_se_mm": e.tip_se_mm,
        "root_se_mm": e.root_se_mm,
        "n_tips": e.n_tips,
        "n_roots": e.n_roots,
        "tips_left_out": [result.scans[i].scan.index for i in e.tips_left_out],
        "roots_left_out": [result.scans[i].scan.index for i in e.roots_left_out],
    }


def scan_record(s: ScanResult, angle_tolerance_deg: float) -> dict[str, Any]:
    """The per-scan measurement fields shared by the calibration and verification JSON."""
    m = s.measurement
    series = s.series
    return {
        "series_uid": getattr(series, "series_uid", None),
        "series_number": getattr(series, "series_number", None),
        "patient_position": getattr(series, "patient_position", None),
        "path": s.scan.path,
        "label": s.scan.label,
        "y_w_mm": s.scan.y_w_mm,
        "slice_index": m.slice_index if m else None,
        "z_ct_slice_mm": m.z_ct_slice_mm if m else None,
        "z_ct_mm": m.z_ct_mm if m else None,
        "z_ct_se_mm": m.z_ct_se_mm if m else None,
        "n_needle_slices": m.n_needle_slices if m else None,
        "needle_slices": list(m.needle_slices) if m else None,
        "length_mm": m.length_mm if m else None,
        "tip_mm": m.tip_mm if m else None,
        "root_mm": m.root_mm if m else None,
        "direction": m.direction if m else None,
        "direction_se_deg": m.direction_se_deg if m else None,
        "direction_bias_bound_deg": m.direction_bias_bound_deg if m else None,
        "rise_spacings": m.rise_spacings if m else None,
        "tip_bevel_offset_mm": m.tip_bevel_offset_mm if m else None,
        "bow_mm": m.bow_mm if m else None,
        "bow_se_mm": m.bow_se_mm if m else None,
        "saturated_voxels": m.saturated_voxels if m else None,
        "grid_angle_deg": m.grid_angle_deg if m else None,
        "grid_phase_px": m.grid_phase_px if m else None,
        "tip_decided_by": m.tip_decided_by if m else None,
        "root_at_edge": m.root_at_edge if m else None,
        "tip_at_edge": m.tip_at_edge if m else None,
        "metal_excess_hu": m.metal_excess_hu if m else None,
        "threshold_hu": m.threshold_hu if m else None,
        "ideal_direction": s.ideal_direction,
        "angle_error_deg": s.angle_error_deg,
        "within_angle_tolerance": (
            None if s.angle_error_deg is None else bool(s.angle_error_deg <= angle_tolerance_deg)
        ),
    }


def _study_record(result: AnyResult, scans: list[dict[str, Any]]) -> dict[str, Any]:
    """The keys every study kind's JSON ends with: its warnings, verdict, version, date, study,
    scans and provenance."""
    return {
        "warnings": list(result.warnings),
        "ok": not result.failed,
        "needlect_version": __version__,
        "acquisition_date": acquisition_date(result),
        "study": str(result.study.root),
        "scans": scans,
        "provenance": result.provenance,
    }


def _opt_list(v: tuple[float, ...] | None) -> list[float] | None:
    return None if v is None else [float(x) for x in v]


def calibration_record(result: CalibrationResult) -> dict[str, Any]:
    """The calibration JSON contract (docs/json.md)."""
    fit = result.fit
    scans = [
        {
            **scan_record(s, result.angle_tolerance_deg),
            "z_ct_fit_mm": s.z_fit_mm,
            "z_ct_fit_se_mm": s.z_fit_se_mm,
            "tip_fit_mm": s.tip_fit_mm,
            "root_fit_mm": s.root_fit_mm,
            "tip_sweep_mm": s.tip_sweep_mm,
            "root_sweep_mm": s.root_sweep_mm,
            "residual_mm": s.residual_mm,
            "outlier": s.outlier,
            "used_in_fit": s.used_in_fit,
            "rejected": s.rejected,
            "warnings": scan_warnings(s),
            "notes": scan_info_notes(s),
            "error": s.error,
        }
        for s in result.scans
    ]
    return {
        "kind": "offset-sweep",
        "method": result.method,
        "theta_r_deg": fit.theta_r_deg if fit else None,
        "theta_r_ci95_deg": list(fit.theta_r_ci95_deg) if fit else None,
        "slope": fit.slope if fit else None,
        "slope_se": fit.slope_se if fit else None,
        "intercept_mm": fit.intercept_mm if fit else None,
        "r2": fit.r2 if fit else None,
        "residual_rms_mm": fit.residual_rms_mm if fit else None,
        "slice_phase_correction": {
            "applied": fit.phase_corrected if fit else False,
            "harmonics_mm": list(fit.phase_harmonics_mm) if fit else [],
            "profile_fwhm_mm": fit.slice_profile_fwhm_mm if fit else None,
            "detail": fit.phase_correction if fit else None,
            "alias_bound_deg": fit.phase_alias_bound_deg if fit else None,
        },
        "motion_check": None if result.motion is None else asdict(result.motion),
        "sweep_direction": None if result.direction is None else asdict(result.direction),
        "sweep_consistency": consistency_record(result.consistency),
        "sweep_ends": ends_record(result),
        "n_scans": len(result.scans),
        "n_used": fit.n_used if fit else 0,
        "outliers": [result.scans[i].scan.index for i in fit.outliers] if fit else [],
        "exclude_outliers": result.exclude_outliers,
        "angle_tolerance_deg": result.angle_tolerance_deg,
        "fit_error": result.fit_error,
        **_study_record(result, scans),
    }


def _rows(matrix: Any) -> list[list[float]]:
    return [[float(v) for v in row] for row in matrix]


def mount_record(result: MountCalibrationResult) -> dict[str, Any]:
    """The mount-sweep calibration JSON contract (docs/json.md)."""
    fit = result.mount
    where = {i: k for k, i in enumerate(result.fitted)} if fit is not None else {}
    scans = []
    for i, s in enumerate(result.scans):
        k = where.get(i)
        m = s.measurement
        scans.append(
            {
                **scan_record(s, result.angle_tolerance_deg),
                "x_w_mm": s.scan.x_w_mm,
                "z_w_mm": s.scan.z_w_mm,
                "tip_sweep_mm": s.tip_sweep_mm,
                "root_sweep_mm": s.root_sweep_mm,
                "axis_point_mm": (
                    None if m is None or m.axis_point_mm is None else list(m.axis_point_mm)
                ),
                "residual_ct_mm": (
                    None if k is None or fit is None else list(fit.residuals_ct_mm[k])
                ),
                "residual_across_mm": (
                    None if k is None or fit is None else float(fit.residual_across_mm[k])
                ),
                "residual_along_mm": (
                    None if k is None or fit is None else float(fit.residual_along_mm[k])
                ),
                "used_in_fit": k is not None,
                "rejected": s.rejected,
                "warnings": scan_warnings(s),
                "notes": scan_info_notes(s),
                "error": s.error,
            }
        )
    return {
        "kind": "mount-sweep",
        "ct_from_world": _rows(fit.ct_from_world) if fit else None,
        "doctor_from_world": _rows(fit.doctor_from_world) if fit else None,
        "rotation_ci95_deg": fit.rotation_ci95_deg if fit else None,
        "rotation_cov_doctor_rad2": _rows(fit.rotation_cov_doctor_rad2) if fit else None,
        "theta_r_deg": fit.theta_r_deg if fit else None,
        "theta_r_se_deg": fit.theta_r_se_deg if fit else None,
        "theta_r_ci95_deg": list(fit.theta_r_ci95_deg) if fit else None,
        "tilt_x_deg": fit.tilt_x_deg if fit else None,
        "tilt_x_se_deg": fit.tilt_x_se_deg if fit else None,
        "tilt_x_ci95_deg": list(fit.tilt_x_ci95_deg) if fit else None,
        "tilt_y_deg": fit.tilt_y_deg if fit else None,
        "tilt_y_se_deg": fit.tilt_y_se_deg if fit else None,
        "tilt_y_ci95_deg": list(fit.tilt_y_ci95_deg) if fit else None,
        "squareness_deg": fit.squareness_deg if fit else None,
        "squareness_fitted": fit.squareness_fitted if fit else None,
        "phase_harmonics_mm": list(fit.phase_harmonics_mm) if fit else [],
        "axis_pairs": (
            [
                {"axes": list(p.axes), "deviation_deg": p.deviation_deg, "se_deg": p.se_deg}
                for p in fit.squareness
            ]
            if fit
            else []
        ),
        "axes": (
            [
                {
                    "name": a.name,
                    "direction_ct": [float(v) for v in a.direction_ct],
                    "off_rotation_deg": a.off_rotation_deg,
                    "scale": a.scale,
                    "scale_se": a.scale_se,
                    "travel_mm": a.travel_mm,
                }
                for a in fit.axes
            ]
            if fit
            else []
        ),
        "origin_ct_mm": [float(v) for v in fit.origin_ct_mm] if fit else None,
        "needle_direction_ct": [float(v) for v in fit.needle_direction_ct] if fit else None,
        "sigma_across_mm": fit.sigma_across_mm if fit else None,
        "sigma_along_mm": fit.sigma_along_mm if fit else None,
        "dof": fit.dof if fit else None,
        "sweep_consistency": consistency_record(result.consistency),
        "sweep_ends": ends_record(result),
        "n_scans": len(result.scans),
        "n_used": len(result.fitted) if fit else 0,
        "angle_tolerance_deg": result.angle_tolerance_deg,
        "fit_error": result.fit_error,
        **_study_record(result, scans),
    }


def verification_record(result: VerificationResult) -> dict[str, Any]:
    """The verification JSON contract (docs/json.md)."""
    v = result.verification
    scans = []
    judged = result.calibration_source is not None
    pairs = zip(result.scans, result.scan_verifications(), result.scan_expected(), strict=True)
    for s, sv, expected in pairs:
        rec = {
            **scan_record(s, result.tolerance_deg),
            "phi_a_deg": s.scan.phi_a_deg,
            "phi_b_deg": s.scan.phi_b_deg,
            "commanded_d_mm": list(s.scan.commanded_d_mm) if s.scan.commanded_d_mm else None,
            "measured_d_mm": None,
            "position_error_d_mm": None,
            "position_error_mm": None,
            "within_position_tolerance": None,
            "within_tolerance": None,
        }
        if sv is not None:
            rec["measured_d_mm"] = _opt_list(sv.measured_d_mm)
            rec["position_error_d_mm"] = _opt_list(sv.position_error_d_mm)
            rec["position_error_mm"] = sv.position_error_mm
            rec["within_position_tolerance"] = (
                None
                if sv.position_error_mm is None
                else bool(sv.position_error_mm <= result.tolerance_mm)
            )
            rec["within_tolerance"] = sv.within_tolerance
        if judged:
            rec["expected_error"] = None if expected is None else expected.to_dict()
        rec["warnings"] = scan_warnings(s)
        rec["notes"] = scan_info_notes(s)
        rec["error"] = s.error
        scans.append(rec)
    against = (
        {
            "calibration": result.calibration_source,
            "calibration_explains": result.calibration_explains,
        }
        if judged
        else {}
    )
    return {
        "kind": result.study.kind,
        "max_position_error_mm": v.max_position_error_mm if v is not None else None,
        "max_angle_error_deg": v.max_angle_error_deg if v is not None else None,
        "tolerance_mm": result.tolerance_mm,
        "tolerance_deg": result.tolerance_deg,
        "within_tolerance": result.within_tolerance,
        "reference_scan": v.reference_scan if v is not None else None,
        "n_scans": len(result.scans),
        "n_measured": sum(s.ok for s in result.scans),
        "verify_error": result.verify_error,
        **against,
        "notes": list(v.notes) if v is not None else [],
        **_study_record(result, scans),
    }
