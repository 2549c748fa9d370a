"""The Rerun recording of a calibration: what a person opens to review θ_r.

:class:`CalibrationRecording` is a :class:`~needlect.outputs.review.recording.StudyRecording`:
each scan is logged as every study's are (:mod:`~needlect.outputs.review.scans`), then
:meth:`~CalibrationRecording.finish` takes the whole
:class:`~needlect.results.CalibrationResult` and logs the sweep, its fit and the summary.

Entity paths added (``NN`` is the scan's 0-based position in the manifest)::

    ct/scan_NN/needle/axis_fit      LineStrips3D: the axis after the sweep (``tip_fit_mm``,
                                    ``root_fit_mm``: moved along z by the sweep's correction of
                                    the scan's depth), where the fit corrected it; left out of
                                    the opening 3-D view (switch it on in the viewer)
    ct/sweep_ends/**                the needle's ends on the sweep's lines
                                    (:func:`~needlect.outputs.review.scans.log_sweep_ends`);
                                    also left out of the opening view
    sweep/z_ct_mm                   Scalars on the y_W timeline: sub-slice z_CT per scan
    sweep/z_ct_slice_mm             Scalars: the paper's slice z_CT per scan
    sweep/z_ct_fit_mm               Scalars: the z the line was fitted to, where the fit
                                    corrected the scans' z (slice-phase correction) only
    sweep/fit                       Scalars: slope·y_W + intercept at every scan's y_W
    sweep/outliers                  Scalars: the fitted z of scans flagged as outliers
    residuals/residual_mm           Scalars: z_CT - fit (the fitted method's z)
    summary                         TextDocument (Markdown) + AnyValues: θ_r, CI, slope, R², ...

The y_W timeline is ``y_W_mm`` or ``y_W_um``
(:func:`~needlect.outputs.review.timelines.sweep_timeline`);
:attr:`CalibrationRecording.timeline` names the one used.  Everything but the sweep plot is
static, so every view shows its data wherever the time cursor is.

The blueprint (:mod:`~needlect.outputs.review.layout`) opens on: the 3-D CT view (all scans'
needles; the volume and slice quad of one reference scan, the measured one with the median y_W;
the others' volumes can be switched on in the viewer) over the sweep plot and the residual plot
over y_W, a grid of the chosen slices (each zoomed to its needle), and the summary.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from needlect.outputs.review.layout import ct_eye, review_blueprint, slice_views
from needlect.outputs.review.recording import StudyRecording
from needlect.outputs.review.scans import ScanInfo, log_sweep_ends, scan_title
from needlect.outputs.review.timelines import TIMELINE_MM, sweep_timeline

if TYPE_CHECKING:
    import rerun.blueprint as rrb

    from needlect.calibrate import SweepFit
    from needlect.results import CalibrationResult, VerificationResult

#: the axis after the sweep: thinner than the scan's own (yellow), so both show where they meet
_FIT_AXIS_COLOUR = (255, 0, 200)


def _fmt(value: float | None, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "—"
    return f"{value:.{digits}f}"


def _md_cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def summary_markdown(result: CalibrationResult, titles: Sequence[str] | None = None) -> str:
    """The review's Markdown summary: θ_r with its interval and the verdict first (what a
    glance at the view, or its snapshot, must show), then the scans (numbered from 1, as in the
    terminal), the fit's figures, and the errors, warnings and notes.

    Compact, so that the whole of it fits the view at the default snapshot size: one table row
    per scan, the fit's figures a line each, no title above θ_r (the view is the summary)."""
    from needlect.outputs.summary import shown_notes  # one grouping of the scans' notes

    shown = [shown_notes(s) for s in result.scans]
    lines = _md_headline(result)
    lines += _md_scans(result, titles, shown)
    if result.fit is not None:
        lines += _md_fit(result, result.fit)
    lines += _md_problems(result, shown)
    lines.append("")
    return "\n".join(lines)


def _md_headline(result: CalibrationResult) -> list[str]:
    """θ_r with its interval and the verdict (or why there is no fit), the study and method,
    and the sweep's warnings."""
    fit = result.fit
    tol = result.angle_tolerance_deg
    fitted = "z_ct_mm" if result.method == "subslice" else "z_ct_slice_mm"
    lines: list[str] = []
    angles = [s.angle_error_deg for s in result.scans if s.angle_error_deg is not None]
    if fit is not None:
        lo, hi = fit.theta_r_ci95_deg
        lines += [f"## θ_r = {fit.theta_r_deg:.4f}°", "", f"95 % interval [{lo:.4f}°, {hi:.4f}°]  "]
        line = (
            f"{fit.n_used} of {len(result.scans)} scans fitted, residual RMS "
            f"{fit.residual_rms_mm:.3f} mm"
        )
        if angles:
            verdict = "within" if max(angles) <= tol else "**outside**"
            line += f"; needle angle error (eq. 24) max {max(angles):.3f}°, {verdict} {tol:.2f}°"
        lines += [line, ""]
    else:
        lines += [
            "## θ_r: no fit",
            "",
            f"**Fit failed:** {result.fit_error or 'unknown reason'}",
            "",
        ]
    lines += [
        f"Calibration of `{result.study.root}`; method **{result.method}** (fits `{fitted}`)"
        + (f"; slice-phase correction {fit.phase_correction}" if fit is not None else ""),
        "",
    ]
    if fit is not None:
        lines += [line for w in result.warnings for line in (f"**Warning:** {w}.", "")]
    return lines


def _md_scans(
    result: CalibrationResult,
    titles: Sequence[str] | None,
    shown: Sequence[tuple[list[str], list[str]]],
) -> list[str]:
    """The table of the scans, a row each: y_W, z_CT, residual, angle, use in the fit and the
    scan's warnings (``shown``: each scan's warnings and notes) or error."""
    tol = result.angle_tolerance_deg
    paper = result.method == "paper"
    lines = [
        "### Scans",
        "",
        "| # | scan | y_W (mm) | "
        + ("z_CT slice (mm) | " if paper else "")
        + "z_CT (mm) | ± (mm) | resid. (mm) | angle° | fit | warnings |",
        "|---|---|---|" + ("---|" if paper else "") + "---|---|---|---|---|---|",
    ]
    for i, s in enumerate(result.scans):
        m = s.measurement
        title = titles[i] if titles is not None and i < len(titles) else scan_title(s)
        if s.angle_error_deg is None:
            angle = "—"
        else:
            angle = f"{s.angle_error_deg:.3f}" + ("" if s.angle_error_deg <= tol else " **over**")
        if not s.ok:
            used = "no needle"
        elif s.rejected:
            used = "**left out**"
        elif s.outlier:
            used = "**outlier**" + (" (excluded)" if not s.used_in_fit else "")
        else:
            used = "used" if s.used_in_fit else "—"
        # the scan's warnings (its notes, no problem in themselves, are listed below, grouped)
        notes = list(shown[i][0])
        if s.error:
            notes.insert(0, f"**error:** {s.error}")
        cells = [
            str(s.scan.index + 1),
            _md_cell(title),
            _fmt(s.scan.y_w_mm, 1),
            *([_fmt(m.z_ct_slice_mm if m else None)] if paper else []),
            _fmt(m.z_ct_mm if m else None),
            _fmt(m.z_ct_se_mm if m else None),
            _fmt(s.residual_mm),
            angle,
            used,
            _md_cell("; ".join(notes)) if notes else "",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return lines


def _md_fit(result: CalibrationResult, fit: SweepFit) -> list[str]:
    """The fit's figures, the motion check's and the sweep direction's: a line each."""
    n_ok = sum(s.ok for s in result.scans)
    figures = [
        f"slope a (z_CT per y_W) {fit.slope:.6f} ± {fit.slope_se:.6f}; intercept b "
        f"{fit.intercept_mm:.3f} mm; R² {fit.r2:.6f}",
        f"scans used / measured / total: {fit.n_used} / {n_ok} / {len(result.scans)}",
    ]
    if (mc := result.motion) is not None:
        figures += [
            f"needle's motion per mm of y_W (x and z): {mc.step_scale:.4f} ± "
            f"{mc.step_scale_se:.4f} mm",
            f"θ_r from the x and z slopes: {mc.theta_r_deg:.4f}° ± {mc.theta_r_se_deg:.4f}°",
        ]
        if mc.pitch_deg is not None and mc.pitch_se_deg is not None:
            figures.append(
                f"pitch of y_W below horizontal: {mc.pitch_deg:.3f}° ± {mc.pitch_se_deg:.3f}°"
            )
    if (sd := result.direction) is not None:
        x, y, z = sd.direction
        line = (
            f"needle direction over the sweep (mean of {sd.n_scans}): ({x:+.4f}, {y:+.4f}, "
            f"{z:+.4f}) ± {sd.direction_se_deg:.3f}°"
        )
        if sd.angle_error_deg is not None:
            line += f"; its angle error (eq. 24) {sd.angle_error_deg:.4f}°"
        figures.append(line)
    return ["", "### Fit", "", *(f"- {f}" for f in figures)]


def _md_problems(
    result: CalibrationResult, shown: Sequence[tuple[list[str], list[str]]]
) -> list[str]:
    """The errors (scans not measured or left out, the fit's), then the scans' warnings and
    their notes, each grouped (``shown``: each scan's warnings and notes)."""
    from needlect.outputs.summary import scan_notes  # one grouping of the scans' notes

    problems = [
        f"- scan {s.scan.index + 1} ({scan_title(s)}): {s.error}" for s in result.scans if s.error
    ]
    problems += [
        f"- scan {s.scan.index + 1} ({scan_title(s)}): {s.rejected}"
        for s in result.scans
        if s.rejected
    ]
    if result.fit_error:
        problems.append(f"- fit: {result.fit_error}")
    warnings = scan_notes(
        [(s.scan.index + 1, w) for s, (ws, _) in zip(result.scans, shown, strict=True) for w in ws],
        prefix="- ",
    )
    infos = scan_notes(
        [(s.scan.index + 1, n) for s, (_, ns) in zip(result.scans, shown, strict=True) for n in ns],
        prefix="- ",
    )
    lines: list[str] = []
    if problems:
        lines += ["", "### Errors", "", *problems]
    if warnings:
        lines += ["", "### Warnings", "", *warnings]
    if infos:
        lines += ["", "### Notes (no problem in themselves)", "", *infos]
    return lines


def _calibration(result: CalibrationResult | VerificationResult) -> CalibrationResult:
    from needlect.results import CalibrationResult

    if not isinstance(result, CalibrationResult):
        raise TypeError(f"a calibration recording cannot record a {type(result).__name__}")
    return result


class CalibrationRecording(StudyRecording):
    """A Rerun recording of one calibration: the scans (:class:`StudyRecording`), then the sweep,
    its fit and the summary.

    Examples
    --------
    >>> rec = CalibrationRecording(rrd_path=Path("out/calibration.rrd"))  # doctest: +SKIP
    >>> result = calibrate_study(study_dir, observer=rec.observe)  # doctest: +SKIP
    >>> rec.finish(result)  # doctest: +SKIP
    """

    def log_result(self, result: CalibrationResult) -> None:
        """The sweep, the fit and the summary."""
        import rerun as rr

        result = _calibration(result)

        self._log_sweep(result)
        for index, s in enumerate(result.scans):
            if s.tip_fit_mm is not None and s.root_fit_mm is not None:
                self.rec.log(
                    f"ct/scan_{index:02d}/needle/axis_fit",
                    rr.LineStrips3D(
                        [np.array([s.root_fit_mm, s.tip_fit_mm])],
                        radii=0.25,
                        colors=[_FIT_AXIS_COLOUR],
                    ),
                    static=True,
                )
        log_sweep_ends(self.rec, result.scans, along_y_w=True)
        titles = [scan_title(s) for s in result.scans]
        fit = result.fit
        self.rec.log(
            "summary",
            rr.TextDocument(summary_markdown(result, titles), media_type=rr.MediaType.MARKDOWN),
            rr.AnyValues(
                method=result.method,
                theta_r_deg=None if fit is None else fit.theta_r_deg,
                theta_r_ci95_lo_deg=None if fit is None else fit.theta_r_ci95_deg[0],
                theta_r_ci95_hi_deg=None if fit is None else fit.theta_r_ci95_deg[1],
                slope=None if fit is None else fit.slope,
                intercept_mm=None if fit is None else fit.intercept_mm,
                r2=None if fit is None else fit.r2,
                residual_rms_mm=None if fit is None else fit.residual_rms_mm,
                fit_error=result.fit_error,
                n_scans=len(result.scans),
                n_measured=sum(s.ok for s in result.scans),
            ),
            static=True,
        )

    def _log_sweep(self, result: CalibrationResult) -> None:
        import rerun as rr

        rec = self.rec
        ys = [s.scan.y_w_mm for s in result.scans if s.scan.y_w_mm is not None]
        self.timeline, per_mm = sweep_timeline(ys)
        fit = result.fit
        # the z the line was fitted to: where the fit corrected the scans' own z_CT (on gapped
        # thick stacks these scatter by up to a millimetre about the line), the corrected ones
        corrected = fit is not None and fit.phase_corrected
        fitted_z = "z_ct_mm" if result.method == "subslice" else "z_ct_slice_mm"
        if corrected:
            fitted_z = "z_ct_fit_mm"
        styles: list[tuple[str, Any]] = [
            (
                "sweep/z_ct_mm",
                rr.SeriesPoints(
                    colors=[(31, 119, 180)],
                    names=["z_CT sub-slice (mm)"],
                    markers=[rr.components.MarkerShape.Circle],
                    marker_sizes=[4.0],
                ),
            ),
            (
                "sweep/z_ct_slice_mm",
                rr.SeriesPoints(
                    colors=[(255, 127, 14)],
                    names=["z_CT paper slice (mm)"],
                    markers=[rr.components.MarkerShape.Diamond],
                    marker_sizes=[4.0],
                ),
            ),
            (
                "sweep/z_ct_fit_mm",
                rr.SeriesPoints(
                    colors=[(23, 190, 207)],
                    names=["z_CT corrected (mm)"],
                    markers=[rr.components.MarkerShape.Up],
                    marker_sizes=[4.0],
                ),
            ),
            (
                "sweep/fit",
                rr.SeriesLines(colors=[(44, 160, 44)], widths=[2.0], names=[f"fit of {fitted_z}"]),
            ),
            (
                "sweep/outliers",
                rr.SeriesPoints(
                    colors=[(214, 39, 40)],
                    names=["outlier"],
                    markers=[rr.components.MarkerShape.Cross],
                    marker_sizes=[8.0],
                ),
            ),
            (
                "residuals/residual_mm",
                rr.SeriesPoints(
                    colors=[(148, 103, 189)],
                    names=[f"residual of {fitted_z} (mm)"],
                    markers=[rr.components.MarkerShape.Circle],
                    marker_sizes=[4.0],
                ),
            ),
        ]
        has_outliers = any(s.outlier for s in result.scans)
        for path, style in styles:
            if path == "sweep/outliers" and not has_outliers:
                continue
            if path == "sweep/z_ct_fit_mm" and not corrected:
                continue
            rec.log(path, style, static=True)
        try:
            for s in result.scans:
                y = s.scan.y_w_mm
                if y is None:
                    continue
                rec.set_time(self.timeline, sequence=round(y * per_mm))
                m = s.measurement
                if m is not None:
                    rec.log("sweep/z_ct_mm", rr.Scalars([m.z_ct_mm]))
                    rec.log("sweep/z_ct_slice_mm", rr.Scalars([m.z_ct_slice_mm]))
                if corrected and s.z_fit_mm is not None:
                    rec.log("sweep/z_ct_fit_mm", rr.Scalars([s.z_fit_mm]))
                if fit is not None:
                    rec.log("sweep/fit", rr.Scalars([fit.slope * y + fit.intercept_mm]))
                if s.residual_mm is not None:
                    rec.log("residuals/residual_mm", rr.Scalars([s.residual_mm]))
                if s.outlier and m is not None:
                    z_out = s.z_fit_mm if s.z_fit_mm is not None else s.z_for(result.method)
                    rec.log("sweep/outliers", rr.Scalars([z_out or 0.0]))
        finally:
            rec.reset_time()  # set_time is sticky: nothing after this lands on the y_W timeline

    def blueprint(self, result: CalibrationResult) -> rrb.Blueprint:
        """The layout the recording opens on (3-D CT, slices, sweep plot, residuals, summary)."""
        result = _calibration(result)
        infos = self.scan_infos()
        plots = _sweep_plots(result, self.timeline)
        return review_blueprint(_ct_view(infos), plots, slice_views(infos), self.timeline)


def _ct_view(infos: Sequence[ScanInfo]) -> rrb.Spatial3DView:
    """The 3-D CT view: every scan's needle, the reference scan's volume and slice quad, seen
    from the feet."""
    import rerun as rr
    import rerun.blueprint as rrb

    ref = _reference_scan(infos)
    contents = ["+ $origin/**"]
    # the axes after the sweep lie within a millimetre of the scans' own (on the demo's
    # contiguous slices within 0.1 mm, where the two lines z-fight): in the recording, and
    # switched on in the viewer's blueprint panel, not in the opening view
    contents += [f"- ct/{info.name}/needle/axis_fit" for info in infos]
    contents += ["- ct/sweep_ends/**"]  # the same for the sweep's tip and root lines
    for info in infos:
        if ref is not None and info.index == ref.index:
            continue
        contents += [f"- ct/{info.name}/volume/**", f"- ct/{info.name}/slice/**"]
    eye = ct_eye(infos)
    # "tip"/"root" labels on the reference scan's needle only: eleven pairs of labels hide
    # the needles they name (the points stay; a click on one shows its label)
    quiet = rr.Points3D.from_fields(show_labels=False)
    overrides: dict[Any, Any] = {
        f"/ct/{info.name}/needle/{end}": quiet.visualizer()
        for info in infos
        if info.measured and (ref is None or info.index != ref.index)
        for end in ("tip", "root")
    }
    return rrb.Spatial3DView(
        origin="ct",
        contents=contents,
        name="CT, patient LPS (mm)",
        overrides=overrides or None,
        eye_controls=eye,
        line_grid=rrb.LineGrid3D(visible=False),
    )


def _sweep_plots(result: CalibrationResult, timeline: str) -> rrb.Horizontal:
    """The sweep plot (z_CT and the fit over y_W) beside the residual plot, on fixed ranges."""
    import rerun.blueprint as rrb

    axis_unit = "mm" if timeline == TIMELINE_MM else "µm"
    z_range, res_range, t_range = _plot_ranges(result, timeline)
    x_axis = None
    if t_range is not None:
        x_axis = rrb.TimeAxis(
            view_range=rrb.TimeRange(
                start=rrb.TimeRangeBoundary.absolute(seq=t_range[0]),
                end=rrb.TimeRangeBoundary.absolute(seq=t_range[1]),
            )
        )
    # the legend in the corner the fitted line stays away from
    rising = result.fit is None or result.fit.slope >= 0.0
    legend = rrb.Corner2D.RightBottom if rising else rrb.Corner2D.RightTop
    return rrb.Horizontal(
        rrb.TimeSeriesView(
            origin="sweep",
            name=f"z_CT (mm) vs y_W ({axis_unit})",
            plot_legend=legend,
            axis_x=x_axis,
            axis_y=None if z_range is None else rrb.ScalarAxis(range=z_range),
        ),
        rrb.TimeSeriesView(
            origin="residuals",
            name="residual (mm)",
            axis_x=x_axis,
            axis_y=None if res_range is None else rrb.ScalarAxis(range=res_range),
        ),
        column_shares=[3, 2],
    )


def _plot_ranges(
    result: CalibrationResult, timeline: str
) -> tuple[tuple[float, float] | None, tuple[float, float] | None, tuple[int, int] | None]:
    """Fixed axis ranges for the sweep plot, the residual plot and the y_W axis.

    Fixed rather than left to the viewer, which may open on a default range before it has seen
    the data (so a z of 100 mm would sit off screen).
    """
    fit = result.fit
    per_mm = 1.0 if timeline == TIMELINE_MM else 1000.0
    ys = [float(s.scan.y_w_mm) for s in result.scans if s.scan.y_w_mm is not None]
    zs: list[float] = []
    for s in result.scans:
        m = s.measurement
        if m is not None:
            zs += [m.z_ct_mm, m.z_ct_slice_mm]
        if s.z_fit_mm is not None:
            zs.append(s.z_fit_mm)
    if fit is not None:
        zs += [fit.slope * y + fit.intercept_mm for y in ys]
    zs = [z for z in zs if math.isfinite(z)]
    z_range = None
    if zs:
        pad = max(0.5, 0.08 * (max(zs) - min(zs)))
        z_range = (min(zs) - pad, max(zs) + pad)
    res = [abs(s.residual_mm) for s in result.scans if s.residual_mm is not None]
    res_range = None
    if res:
        half = max(0.05, 1.3 * max(res))
        res_range = (-half, half)
    t_range = None
    if ys:
        pad = max(1.0, 0.05 * (max(ys) - min(ys)))
        t_range = (round((min(ys) - pad) * per_mm), round((max(ys) + pad) * per_mm))
    return z_range, res_range, t_range


def _reference_scan(infos: Sequence[ScanInfo]) -> ScanInfo | None:
    """The scan whose volume the 3-D view shows: the measured one with the median y_W."""
    shown = [i for i in infos if i.has_volume]
    if not shown:
        return None
    measured = [i for i in shown if i.measured and i.y_w_mm is not None]
    if not measured:
        return shown[0]
    measured.sort(key=lambda i: float(i.y_w_mm or 0.0))
    return measured[(len(measured) - 1) // 2]
