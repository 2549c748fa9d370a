"""Readable terminal summaries of results (plain text, no colours, fits in 110 columns)."""

from __future__ import annotations

import re
from collections.abc import Sequence

from needlect.calibrate import OUTLIER_EXCLUDE_MIN_SCANS
from needlect.io.study import Study
from needlect.notes import group_gaps, split_notes, without_file_names
from needlect.results import (
    CalibrationResult,
    MountCalibrationResult,
    ScanResult,
    VerificationResult,
    scan_list,
    scan_warnings,
)


def _f(x: float | None, fmt: str = "{:+.3f}", missing: str = "-") -> str:
    return missing if x is None else fmt.format(x)


#: a number in a warning's text (a count, an angle, a slice index, a part of a UID)
_NUMBER = re.compile(r"\d+(?:\.\d+)?")
#: warnings of the same kind (the same text but its numbers) in at least this many scans are
#: listed once, with the scans and each number's range
GROUP_MIN_SCANS = 3


def shown_notes(s: ScanResult) -> tuple[list[str], list[str]]:
    """A scan's warnings as a reader is shown them: (its warnings, its informational notes),
    a gapped stack's gaps told in one line (:mod:`needlect.notes`)."""
    warns, notes = split_notes(group_gaps(scan_warnings(s)))
    return warns, [without_file_names(n) for n in notes]


def _flag(warnings: Sequence[str]) -> list[str]:
    """The flags column's count of a scan's warnings (its informational notes are not)."""
    return [f"{len(warnings)} warning{'s' if len(warnings) > 1 else ''}"] if warnings else []


def scan_notes(notes: Sequence[tuple[int, str]], prefix: str = "  ") -> list[str]:
    """The summary's lines for ``(scan number, warning)`` pairs: ``scan N: text`` each (after
    ``prefix``), but the same text in two or more scans once, as ``scans 2, 5: text``, and a
    warning of one kind (its text with the numbers taken out) that GROUP_MIN_SCANS or more scans
    carry once, as ``scans 1–5, 7: text`` with every number that differs between them given as
    its range (``22–113 needle voxels saturated``), in the order the kinds first appear."""
    kinds: dict[str, list[tuple[int, str]]] = {}
    for scan, text in notes:
        kinds.setdefault(_NUMBER.sub("\x00", text), []).append((scan, text))
    lines: list[str] = []
    for kind, members in kinds.items():
        scans = sorted({scan for scan, _ in members})
        if len(scans) < GROUP_MIN_SCANS:
            texts: dict[str, list[int]] = {}
            for scan, text in members:
                texts.setdefault(text, []).append(scan)
            for text, where in texts.items():
                if len(where) == 1:
                    lines.append(f"{prefix}scan {where[0]}: {text}")
                else:
                    lines.append(f"{prefix}scans {scan_list(sorted(set(where)))}: {text}")
            continue
        parts = kind.split("\x00")
        columns = list(zip(*(_NUMBER.findall(text) for _, text in members), strict=True))
        slots = []
        for k, values in enumerate(columns):
            if k and parts[k] == "–":  # a range's upper end: its range began in the last slot
                continue
            if k + 1 < len(columns) and parts[k + 1] == "–":  # ranges in a range: lo of lo,
                values = (*values, *columns[k + 1])  # hi of hi
            lo, hi = min(values, key=float), max(values, key=float)
            slots.append(lo if float(lo) == float(hi) else f"{lo}–{hi}")
        parts = [p for k, p in enumerate(parts) if not (k and parts[k] == "–")]
        text = parts[0] + "".join(v + rest for v, rest in zip(slots, parts[1:], strict=True))
        lines.append(f"{prefix}scans {scan_list(scans)}: {text}")
    return lines


_NUMERIC_CELL = re.compile(r"\[?[+-]?\.?\d")


def table(headers: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    """A left/right aligned text table (numbers right-aligned)."""
    widths = [
        max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(headers)
    ]

    def numeric(cell: str) -> bool:  # a number, or an interval of numbers
        return _NUMERIC_CELL.match(cell) is not None

    # a missing value ("-") is aligned as its column's values are (a text column's to the left)
    text_column = [
        any(not numeric(r[i]) and r[i] != "-" for r in rows) for i in range(len(headers))
    ]

    def fmt_row(cells: Sequence[str]) -> str:
        out = []
        for i, (cell, w) in enumerate(zip(cells, widths, strict=True)):
            right = numeric(cell) or (cell == "-" and not text_column[i])
            out.append(cell.rjust(w) if right else cell.ljust(w))
        return "  ".join(out).rstrip()

    lines = [fmt_row(headers), "  ".join("-" * w for w in widths)]
    lines += [fmt_row(r) for r in rows]
    return "\n".join(lines)


def _scan_flags(
    s: ScanResult,
    warned: list[tuple[int, str]],
    noted: list[tuple[int, str]],
    errors: list[str],
) -> list[str]:
    """The flags every kind of study shows for a scan (its warnings, no measurement), with its
    warnings, notes and error added to the study's lists (by scan number)."""
    warns, infos = shown_notes(s)
    warned += [(s.scan.index + 1, w) for w in warns]
    noted += [(s.scan.index + 1, n) for n in infos]
    flags = _flag(warns)
    if s.error:
        flags.append("NO MEASUREMENT")
        errors.append(f"  scan {s.scan.index + 1}: {s.error}")
    return flags


def format_calibration(result: CalibrationResult) -> str:
    """The per-scan table and θ_r with its interval."""
    warned: list[tuple[int, str]] = []
    noted: list[tuple[int, str]] = []
    errors: list[str] = []
    table_text = _calibration_table(result, warned, noted, errors)
    lines = [
        f"needlect calibrate: {result.study.root}  (method: {result.method}, "
        f"{len(result.scans)} scans)",
        *_bevel_lines(result.study),
        "",
        table_text,
        "",
        *_phase_lines(result),
        *_fit_lines(result),
    ]
    lines += [f"warning: {w}" for w in result.warnings]
    lines += _notes_lines(warned, noted, errors)
    return "\n".join(lines)


def _calibration_table(
    result: CalibrationResult,
    warned: list[tuple[int, str]],
    noted: list[tuple[int, str]],
    errors: list[str],
) -> str:
    """The per-scan table of a calibration, with each scan's warnings, notes and errors added
    to the study's lists (by scan number)."""
    tol = result.angle_tolerance_deg
    rows = []
    # the slice-profile fit gives each scan's depth a standard error of its own (a scan seen in
    # one clipped slice is placed only loosely); shown beside z_fit when there is one
    fit_se = any(s.z_fit_se_mm is not None for s in result.scans)
    for s in result.scans:
        m = s.measurement
        flags = []
        if s.outlier:
            flags.append("OUTLIER" + ("" if s.used_in_fit else " (excluded)"))
        if s.angle_error_deg is not None and s.angle_error_deg > tol:
            flags.append("ANGLE>TOL")
        flags += _scan_flags(s, warned, noted, errors)
        if s.rejected:
            flags.append("LEFT OUT")
            errors.append(f"  scan {s.scan.index + 1}: {s.rejected}")
        rows.append(
            [
                str(s.scan.index + 1),
                _f(s.scan.y_w_mm, "{:.1f}"),
                str(getattr(s.series, "series_number", "") or "-"),
                str(m.slice_index) if m else "-",
                str(m.n_needle_slices) if m else "-",
                _f(m.z_ct_slice_mm if m else None, "{:+.2f}"),
                _f(m.z_ct_mm if m else None, "{:+.3f}"),
                _f(m.z_ct_se_mm if m else None, "{:.3f}"),
                _f(s.z_fit_mm, "{:+.3f}"),
                *([_f(s.z_fit_se_mm, "{:.3f}")] if fit_se else []),
                _f(s.residual_mm, "{:+.3f}"),
                _f(s.angle_error_deg, "{:.3f}"),
                ", ".join(flags),
            ]
        )
    headers = [
        "#",
        "y_W mm",
        "series",
        "slice",
        "n_sl",
        "z_slice mm",
        "z_sub mm",
        "±se",
        "z_fit mm",
        *(["±se"] if fit_se else []),
        "resid mm",
        "angle°",
        "flags",
    ]
    return table(headers, rows)


def _phase_lines(result: CalibrationResult) -> list[str]:
    """What the slice-phase correction did, under the table."""
    lines: list[str] = []
    fit = result.fit
    if fit is not None and fit.phase_harmonics_mm:
        amps = ", ".join(f"{c:+.3f}" for c in fit.phase_harmonics_mm)
        lines.append(
            f"slice-phase correction {fit.phase_correction}: harmonics {amps} mm; z_fit is "
            "the corrected z the line was fitted to"
        )
    elif fit is not None and fit.slice_profile_fwhm_mm is not None:
        lines.append(
            f"slice-phase correction {fit.phase_correction}; z_fit is each scan's depth under "
            "that profile, with its standard error (z_sub's is its noise alone, not the bias of "
            "a centroid across the gaps)"
        )
    elif fit is not None and result.method == "subslice":
        lines.append(f"slice-phase correction {fit.phase_correction}")
    return lines


def _fit_lines(result: CalibrationResult) -> list[str]:
    """θ_r with its interval (or why there is none), the outliers, the eq. 24 verdict, the
    motion check and the sweep's direction."""
    tol = result.angle_tolerance_deg
    fit = result.fit
    if fit is None:
        return [f"θ_r: not determined: {result.fit_error}"]
    lo, hi = fit.theta_r_ci95_deg
    lines = [
        f"θ_r = {fit.theta_r_deg:+.3f}°   95% CI [{lo:+.3f}°, {hi:+.3f}°]   "
        f"(eq. 18 from z_CT = {fit.slope:+.5f}·y_W {fit.intercept_mm:+.3f} mm, "
        f"R² = {fit.r2:.6f}, residual RMS {fit.residual_rms_mm:.3f} mm, "
        f"{fit.n_used} scans)"
    ]
    if fit.outliers:
        which = ", ".join(str(result.scans[i].scan.index + 1) for i in fit.outliers)
        if result.exclude_outliers:
            action = "excluded from the fit; --keep-outliers fits them too"
        elif fit.n_used < OUTLIER_EXCLUDE_MIN_SCANS:
            action = (
                f"kept in the fit: with fewer than {OUTLIER_EXCLUDE_MIN_SCANS} scans the others "
                "can lie on a line by chance, and the check is too weak to leave one out"
            )
        else:
            action = "kept in the fit (--keep-outliers); without it they are excluded"
        lines.append(f"outlier scan(s): {which} ({action})")
    angles = [s.angle_error_deg for s in result.scans if s.angle_error_deg is not None]
    if angles:
        worst = max(angles)
        verdict = "within" if worst <= tol else "OUTSIDE"
        lines.append(
            f"needle angle error (eq. 24): max {worst:.3f}° — {verdict} the {tol:.2f}° "
            "tolerance (eq. 25)"
        )
        checked = [(s, a) for s in result.scans if (a := s.angle_error_deg) is not None]
        lines += _bias_bound_lines(checked, tol)
    if (mc := result.motion) is not None:
        lines.append(
            f"motion check: the needle moved {mc.step_scale:.4f} ± {mc.step_scale_se:.4f} mm "
            "in the CT's horizontal plane per mm of y_W (1 for exact steps); θ_r from the x "
            f"and z slopes {mc.theta_r_deg:+.3f}° ± {mc.theta_r_se_deg:.3f}°"
            + (
                ""
                if mc.pitch_deg is None or mc.pitch_se_deg is None
                else f"; pitch {mc.pitch_deg:+.2f}° ± {mc.pitch_se_deg:.2f}°"
            )
        )
    if (sd := result.direction) is not None:
        x, y, z = sd.direction
        error = (
            ""
            if sd.angle_error_deg is None
            else f"; its angle error (eq. 24) {sd.angle_error_deg:.3f}°"
        )
        lines.append(
            f"needle direction over the sweep ({sd.n_scans} scans, mean): ({x:+.4f}, "
            f"{y:+.4f}, {z:+.4f}) ± {sd.direction_se_deg:.3f}°{error}"
        )
    lines += _ends_lines(result)
    return lines


def _ends_lines(result: CalibrationResult | MountCalibrationResult) -> list[str]:
    """The sweep's tip and root lines: how far the scans' own ends lie from them, which were
    left out, how well the lines place each end, and the length between them."""
    e = result.ends
    if e is None or (e.tip_scatter_mm is None and e.root_scatter_mm is None):
        return []
    # an offset sweep's ends move on lines, a mount sweep's on planes (or through space)
    shape = {1: "line", 2: "plane"}.get(len(e.axes), "fit")
    parts = []
    for name, scatter, se, n, left in (
        ("tips", e.tip_scatter_mm, e.tip_se_mm, e.n_tips, e.tips_left_out),
        ("roots", e.root_scatter_mm, e.root_se_mm, e.n_roots, e.roots_left_out),
    ):
        if scatter is None or se is None:
            continue
        which = ", ".join(str(result.scans[i].scan.index + 1) for i in left)
        out = f"; scan(s) {which} left out" if left else ""
        parts.append(
            f"{name} {scatter:.2f} mm RMS off their {shape} ({n} scans{out}), which places each "
            f"to ± {se:.2f} mm"
        )
    apart = (
        "" if e.length_mm is None else f"; the {shape}s are parallel, {e.length_mm:.1f} mm apart"
    )
    return [f"needle ends over the sweep: {'; '.join(parts)}{apart} (tip_sweep_mm, root_sweep_mm)"]


def _notes_lines(
    warned: Sequence[tuple[int, str]], noted: Sequence[tuple[int, str]], errors: Sequence[str]
) -> list[str]:
    """The scans' informational notes, then their warnings and errors, each grouped."""
    lines = []
    if noted:
        lines += ["", "notes (no problem in themselves):", *scan_notes(noted)]
    if problems := [*scan_notes(warned), *errors]:
        lines += ["", "warnings and errors:", *problems]
    return lines


def _bevel_lines(study: Study) -> list[str]:
    """Where the tips are, when the manifest gives the needle's bevel."""
    if study.needle_bevel_deg is None:
        return []
    if study.bevel_face_mm == 0.0:
        return ["needle cut square (needle_bevel_deg = 90): tips where its signal falls to half"]
    return [
        f"needle bevelled at {study.needle_bevel_deg:g}° ({study.needle_diameter_mm:g} mm): "
        f"tips at the bevel's point, {study.bevel_face_mm / 2:.2f} mm beyond where the "
        "needle's signal falls to half"
    ]


def _bias_bound(s: ScanResult) -> float | None:
    """The bound on a scan's direction's bias across the slices, where it carries one."""
    return None if s.measurement is None else s.measurement.direction_bias_bound_deg


def _bias_bound_lines(checked: Sequence[tuple[ScanResult, float]], tol_deg: float) -> list[str]:
    """The note under an eq. 24 verdict when some of the scans it rests on (``checked``: each
    with its angle error) carry a bound on their direction's bias across the slices
    (``direction_bias_bound_deg``, with a warning), and what that bound does to the verdict:
    nothing where every such scan's angle error is farther than its bound from the tolerance;
    else those scans are on the edge, and so is the verdict unless another scan is outside the
    tolerance whatever its bias."""
    bounds = [(s, err, b) for s, err in checked if (b := _bias_bound(s)) is not None]
    if not bounds:
        return []
    if len(bounds) == 1:
        ((s, _, b),) = bounds
        lines = [
            f"  scan {s.scan.index + 1}'s direction across the slices is known only to within "
            f"{b:.2f}° (see its warnings);"
        ]
        far = f"  its angle error is farther than that from the {tol_deg:.2f}° tolerance"
    else:
        lines = [
            f"  {len(bounds)} of {len(checked)} scans' directions across the slices are known "
            f"only to within {max(b for _, _, b in bounds):.2f}° (see their warnings);"
        ]
        far = (
            f"  their angle errors are each farther than their bound from the {tol_deg:.2f}° "
            "tolerance"
        )
    near = [str(s.scan.index + 1) for s, err, b in bounds if abs(err - tol_deg) <= b]
    if not near:
        lines.append(far + ", so the bound does not change the verdict")
        return lines
    if len(near) == 1:
        edge = (
            f"  scan {near[0]}'s angle error is within its bound of the {tol_deg:.2f}° tolerance, "
            "so whether that scan is within the tolerance cannot be told"
        )
    else:
        edge = (
            f"  scans {', '.join(near)}' angle errors are within their bounds of the "
            f"{tol_deg:.2f}° tolerance, so whether those scans are within it cannot be told"
        )
    outside_anyway = any(err - (_bias_bound(s) or 0.0) > tol_deg for s, err in checked)
    tail = "; the verdict stands on the other scans" if outside_anyway else ", nor can the verdict"
    lines.append(edge + tail)
    return lines


def _vec(v: Sequence[float] | None, fmt: str = "{:+.2f}") -> str:
    return "-" if v is None else " ".join(fmt.format(x) for x in v)


def format_verification(result: VerificationResult) -> str:
    """The per-scan table of a verification (commanded vs measured, errors) and the verdict."""
    tol_mm, tol_deg = result.tolerance_mm, result.tolerance_deg
    rows = []
    warned: list[tuple[int, str]] = []
    noted: list[tuple[int, str]] = []
    errors: list[str] = []
    for s, sv in zip(result.scans, result.scan_verifications(), strict=True):
        flags = []
        pos = sv.position_error_mm if sv is not None else None
        ang = sv.angle_error_deg if sv is not None else None
        if pos is not None and pos > tol_mm:
            flags.append("POS>TOL")
        if ang is not None and ang > tol_deg:
            flags.append("ANGLE>TOL")
        flags += _scan_flags(s, warned, noted, errors)
        sc = s.scan
        rows.append(
            [
                str(sc.index + 1),
                sc.label or sc.path or sc.key,
                _f(sc.phi_a_deg, "{:+.1f}"),
                _f(sc.phi_b_deg, "{:+.1f}"),
                _vec(sc.commanded_d_mm, "{:+.1f}"),
                _vec(sv.measured_d_mm if sv is not None else None),
                _f(pos, "{:.3f}"),
                _f(ang, "{:.3f}"),
                ", ".join(flags),
            ]
        )
    headers = [
        "#",
        "scan",
        "φ_A°",
        "φ_B°",
        "commanded X Y Z_D mm",
        "measured X Y Z_D mm",
        "pos err mm",
        "angle°",
        "flags",
    ]
    lines = [
        f"needlect verify: {result.study.root}  ({result.study.kind}, {len(result.scans)} scans)",
        *_bevel_lines(result.study),
        "",
        table(headers, rows),
        "",
    ]
    v = result.verification
    if v is None:
        lines.append(f"not verified: {result.verify_error}")
    else:
        if v.reference_scan is not None:
            lines.append(f"positions relative to scan {v.reference_scan}")
        if v.max_position_error_mm is not None:
            ok = v.max_position_error_mm <= tol_mm
            lines.append(
                f"position error: max {v.max_position_error_mm:.3f} mm — "
                f"{'within' if ok else 'OUTSIDE'} the {tol_mm:.2f} mm tolerance"
            )
        if v.max_angle_error_deg is not None:
            ok = v.max_angle_error_deg <= tol_deg
            lines.append(
                f"angle error (eq. 24): max {v.max_angle_error_deg:.3f}° — "
                f"{'within' if ok else 'OUTSIDE'} the {tol_deg:.2f}° tolerance (eq. 25)"
            )
            lines += _bias_bound_lines(
                [
                    (s, sv.angle_error_deg)
                    for s, sv in zip(result.scans, result.scan_verifications(), strict=True)
                    if sv is not None and sv.angle_error_deg is not None
                ],
                tol_deg,
            )
        lines += [f"note: {n}" for n in v.notes]
        lines += [f"warning: {w}" for w in result.warnings]
        failed = sum(not s.ok for s in result.scans)
        verdict = "WITHIN TOLERANCE" if result.within_tolerance else "OUTSIDE TOLERANCE"
        if failed:
            verdict = f"INCOMPLETE ({failed} scan(s) not measured)"
        lines.append(f"verdict: {verdict}")
        lines += _expected_lines(result)
    lines += _notes_lines(warned, noted, errors)
    return "\n".join(lines)


def _expected_lines(result: VerificationResult) -> list[str]:
    """With ``verify --calibration``: whether the calibration's uncertainty (and the
    measurement's) explains every scan's errors, and the scans it does not."""
    if result.calibration_source is None:
        return []
    rows = [
        (s, e) for s, e in zip(result.scans, result.scan_expected(), strict=True) if e is not None
    ]
    if not rows:
        return [f"against {result.calibration_source}: no scan to judge"]
    unexplained = [(s, e) for s, e in rows if not e.explained]
    if not unexplained:
        worst = max(
            max(x for x in (e.position_sigmas, e.angle_sigmas) if x is not None) for _, e in rows
        )
        return [
            f"against {result.calibration_source}: every scan's errors are within what its "
            f"uncertainty and the measurement's leave (95 %; the worst at {worst:.1f} σ)"
        ]
    lines = [
        f"against {result.calibration_source}: {len(unexplained)} of {len(rows)} scans err more "
        "than its uncertainty and the measurement's explain (95 %): the robot is not where the "
        "calibration puts it (moved since, commanded without this calibration, or a calibration "
        "that misses a tilt)"
    ]
    for s, e in unexplained:
        parts = []
        if e.position_explained is False:
            parts.append(
                f"position {e.position_error_mm:.3f} mm where {e.position_95_mm:.3f} mm is expected"
            )
        if e.angle_explained is False:
            parts.append(f"angle {e.angle_error_deg:.3f}° where {e.angle_95_deg:.3f}° is expected")
        lines.append(f"  scan {s.scan.index + 1}: " + "; ".join(parts))
    return lines


def format_mount(result: MountCalibrationResult) -> str:
    """The per-scan table of a mount sweep and the whole mount rotation with its intervals."""
    fit = result.mount
    where = {i: k for k, i in enumerate(result.fitted)} if fit is not None else {}
    rows = []
    warned: list[tuple[int, str]] = []
    noted: list[tuple[int, str]] = []
    errors: list[str] = []
    for i, s in enumerate(result.scans):
        m = s.measurement
        flags = _scan_flags(s, warned, noted, errors)
        if s.rejected:
            flags.append("REJECTED")
        k = where.get(i)
        rows.append(
            [
                str(s.scan.index + 1),
                _f(s.scan.x_w_mm, "{:.1f}"),
                _f(s.scan.y_w_mm, "{:.1f}"),
                _f(s.scan.z_w_mm, "{:.1f}"),
                "-" if m is None else "({:+.1f}, {:+.1f}, {:+.1f})".format(*m.tip_mm),
                _f(None if m is None else m.length_mm, "{:.1f}"),
                _f(None if k is None or fit is None else float(fit.residual_across_mm[k])),
                _f(None if k is None or fit is None else float(fit.residual_along_mm[k])),
                " ".join(flags),
            ]
        )
    lines = [
        f"needlect calibrate: {result.study.root}  (mount sweep, {len(result.scans)} scans)",
        "",
        table(
            [
                "#",
                "x_W mm",
                "y_W mm",
                "z_W mm",
                "tip (LPS mm)",
                "len mm",
                "across mm",
                "along mm",
                "flags",
            ],
            rows,
        ),
        "",
    ]
    if fit is None:
        lines.append(f"mount: not fitted: {result.fit_error}")
    else:
        lo, hi = fit.theta_r_ci95_deg
        lines.append(
            f"θ_r = {fit.theta_r_deg:+.4f}°  (95 % CI {lo:+.4f} .. {hi:+.4f}°, "
            f"se {fit.theta_r_se_deg:.4f}°)"
        )
        for name, value, se in (
            ("tilt_x", fit.tilt_x_deg, fit.tilt_x_se_deg),
            ("tilt_y", fit.tilt_y_deg, fit.tilt_y_se_deg),
        ):
            lines.append(f"{name} = {value:+.4f}° ± {se:.4f}° (se)")
        lines.append(
            f"rotation CT ← world within {fit.rotation_ci95_deg:.4f}° (95 %); scatter "
            f"{fit.sigma_across_mm:.3f} mm across the needle, {fit.sigma_along_mm:.3f} mm along "
            f"it; {fit.dof} degrees of freedom"
        )
        for pair in fit.squareness:
            lines.append(
                f"squareness {pair.axes[0]}–{pair.axes[1]}: {90.0 + pair.deviation_deg:.3f}° "
                f"± {pair.se_deg:.3f}° (a check; the rotation assumes 90°)"
            )
        lines.append(
            "ct_from_world = ["
            + ", ".join(
                "[" + ", ".join(f"{v:+.6f}" for v in row) + "]" for row in fit.ct_from_world
            )
            + "]"
        )
    lines += _ends_lines(result)
    lines += [f"warning: {w}" for w in result.warnings]
    lines += _notes_lines(warned, noted, errors)
    return "\n".join(lines)
