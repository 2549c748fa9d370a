"""The installation-offset calibrator (pure): the sweep fit of eqs. 17-18, its checks, and eq. 24.

The robot moves its needle along its own y_W axis; the CT sees the needle's z change by
``Δz_CT = a · Δy_W`` (eq. 17, least squares ``z_CT = a·y_W + b``), and the installation offset is
``θ_r = −asin(a)`` (eq. 18).

Uncertainty: the slope's standard error from the residuals, a two-sided 95 % Student-t interval
on ``a`` with ``n − 2`` degrees of freedom, mapped through ``−asin`` (monotone, so the interval's
ends map to the interval's ends).

Slice-phase correction (sub-slice method): the sub-slice z of a scan carries a small sampling bias
that depends only on where the needle sits between two slices and is the same odd periodic
function of that phase for every scan of a sweep; given each scan's slice grid it is fitted
together with the line and removed (:func:`slice_phase_correction`).  On gapped thick stacks,
where a needle seen in one slice only gives that bias kinks no few harmonics follow, the line is
fitted instead to the needle's signal in every slice of every scan through one slice profile
for the whole sweep (:func:`slice_profile_fit`).  The paper's slice rule is fitted as it is.

Outliers: each scan's externally studentised residual (its residual against the line fitted
without it) is compared with the two-sided Bonferroni critical value at α = 0.05
(``t(1 − 0.025/n, n − 3)``).  A scan is flagged only when it is also off the line by more than
``min_outlier_mm`` (default 0.2 mm), so that a sweep measured to a few hundredths of a millimetre
does not flag harmless scatter.  Flagged scans are reported; :func:`fit_sweep` leaves them out
when asked (``exclude_outliers=True``), :func:`calibrate_sweep` (and ``needlect calibrate``)
unless asked to keep them.

The package's modules: :mod:`~needlect.calibrate.line` (the least-squares line, outliers,
eq. 24), :mod:`~needlect.calibrate.phase` (the slices' sampling bias),
:mod:`~needlect.calibrate.fit` (eqs. 17-18), :mod:`~needlect.calibrate.checks` (motion,
direction, consistency), :mod:`~needlect.calibrate.ends` (the needle's ends on the sweep's
lines) and :mod:`~needlect.calibrate.sweep`, which runs them all for one sweep
of measured needles (:func:`calibrate_sweep`); :mod:`~needlect.calibrate.predict` (the error to
expect at a commanded target) and :mod:`~needlect.calibrate.plan` (a sweep planned before it is
scanned) use what the fit gives.
"""

from needlect.calibrate.checks import (
    CONSISTENCY_MIN_DEG,
    CONSISTENCY_MIN_MM,
    CONSISTENCY_SIGMAS,
    CONTRADICT_ANGLE_DEG,
    CONTRADICT_LENGTH_MM,
    CONTRADICT_LENGTH_SHARE,
    CONTRADICT_PLACE_MM,
    GRID_PHASE_MAX_RESULTANT,
    MOTION_SIGMAS,
    PITCH_TOLERANCE_DEG,
    STEP_SCALE_TOLERANCE,
    MotionCheck,
    SweepConsistency,
    SweepDirection,
    length_consistency,
    motion_check,
    sweep_consistency,
    sweep_direction,
)
from needlect.calibrate.ends import SweepEnds, sweep_ends
from needlect.calibrate.fit import SweepFit, fit_sweep
from needlect.calibrate.line import (
    ANGLE_TOLERANCE_DEG,
    MIN_OUTLIER_MM,
    angle_error_deg,
    studentized_outliers,
)
from needlect.calibrate.phase import (
    PHASE_ALIAS_WARN_DEG,
    PROFILE_MIN_SCANS,
    ProfileFit,
    phase_alias_bound_deg,
    phase_alias_warning,
    phase_bias_amplitude_mm,
    slice_phase_correction,
    slice_profile_fit,
)
from needlect.calibrate.plan import SweepPlan, detector_z_sd_mm, plan_sweep, smallest_sweep
from needlect.calibrate.predict import (
    ErrorExplanation,
    TargetErrorPrediction,
    ThetaRUncertainty,
    explain_observed_error,
    predict_target_error,
    theta_r_uncertainty_from_fit,
    theta_r_uncertainty_from_json,
)
from needlect.calibrate.sweep import (
    METHODS,
    OUTLIER_EXCLUDE_MIN_SCANS,
    OUTLIER_THICKNESS_SHARE,
    Calibration,
    Method,
    axis_after_sweep,
    calibrate_sweep,
    check_sweep,
)

__all__ = [
    "ANGLE_TOLERANCE_DEG",
    "CONSISTENCY_MIN_DEG",
    "CONSISTENCY_MIN_MM",
    "CONSISTENCY_SIGMAS",
    "CONTRADICT_ANGLE_DEG",
    "CONTRADICT_LENGTH_MM",
    "CONTRADICT_LENGTH_SHARE",
    "CONTRADICT_PLACE_MM",
    "GRID_PHASE_MAX_RESULTANT",
    "METHODS",
    "MIN_OUTLIER_MM",
    "MOTION_SIGMAS",
    "OUTLIER_EXCLUDE_MIN_SCANS",
    "OUTLIER_THICKNESS_SHARE",
    "PHASE_ALIAS_WARN_DEG",
    "PITCH_TOLERANCE_DEG",
    "PROFILE_MIN_SCANS",
    "STEP_SCALE_TOLERANCE",
    "Calibration",
    "ErrorExplanation",
    "Method",
    "MotionCheck",
    "ProfileFit",
    "SweepConsistency",
    "SweepDirection",
    "SweepEnds",
    "SweepFit",
    "SweepPlan",
    "TargetErrorPrediction",
    "ThetaRUncertainty",
    "angle_error_deg",
    "axis_after_sweep",
    "calibrate_sweep",
    "check_sweep",
    "detector_z_sd_mm",
    "explain_observed_error",
    "fit_sweep",
    "length_consistency",
    "motion_check",
    "phase_alias_bound_deg",
    "phase_alias_warning",
    "phase_bias_amplitude_mm",
    "plan_sweep",
    "predict_target_error",
    "slice_phase_correction",
    "slice_profile_fit",
    "smallest_sweep",
    "studentized_outliers",
    "sweep_consistency",
    "sweep_direction",
    "sweep_ends",
    "theta_r_uncertainty_from_fit",
    "theta_r_uncertainty_from_json",
]
