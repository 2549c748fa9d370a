"""The Rerun recording of a verification (``needlect verify --rrd``).

:class:`VerificationRecording` is a :class:`~needlect.outputs.review.recording.StudyRecording`,
as the calibration's recording is (the same sinks, atomic ``.rrd``, spawned viewer, and the same
per-scan logging of volume, chosen slice and measured needle axis while the scan's volume is in
memory: :mod:`~needlect.outputs.review.scans`), whose :meth:`finish` takes a
:class:`~needlect.results.VerificationResult` and logs the verification.

Entity paths added (``NN`` is the scan's 0-based position in the manifest)::

    ct/scan_NN/ideal                LineStrips3D: the ideal needle axis ending at the measured
                                    tip (same length as the measured needle), for comparison
    position/error_mm               Scalars on the ``scan`` timeline: |measured - commanded|
    position/error_{x,y,z}_d_mm     Scalars: the error per doctor-frame axis
    position/tolerance_mm           Scalars: the tolerance, and ``-tolerance`` as
    position/tolerance_lo_mm        the band's lower edge for the per-axis errors
    angle/error_deg                 Scalars: eq. 24 angle error per scan
    angle/tolerance_deg             Scalars: the eq. 25 tolerance
    summary                         TextDocument (Markdown) + AnyValues: maxima, verdict

The ``scan`` timeline is a sequence timeline of the scans' 0-based manifest positions
(:data:`~needlect.outputs.review.timelines.TIMELINE_SCAN`; each scan's command is in its summary
row).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from needlect.outputs.review.layout import ct_eye, review_blueprint, slice_views
from needlect.outputs.review.recording import StudyRecording
from needlect.outputs.review.timelines import TIMELINE_SCAN

if TYPE_CHECKING:
    import rerun.blueprint as rrb

    from needlect.results import VerificationResult

_IDEAL_COLOUR = (44, 160, 44)
_ERROR_COLOURS = {
    "error_mm": (31, 119, 180),
    "error_x_d_mm": (255, 127, 14),
    "error_y_d_mm": (148, 103, 189),
    "error_z_d_mm": (140, 86, 75),
}
_TOLERANCE_COLOUR = (214, 39, 40)


def _fmt(x: float | None, digits: int = 3) -> str:
    return "–" if x is None else f"{x:.{digits}f}"


def verification_markdown(result: VerificationResult) -> str:
    """The recording's summary: verdict, maxima against tolerance, and a per-scan table.

    Compact, so that it fits the view at the default snapshot size: the verdict is the heading,
    and a column whose value is the same for every scan (the angles φ_A, φ_B of a position
    check, say) is said once above the table instead."""
    v = result.verification
    verdict = "within" if result.within_tolerance else "OUTSIDE"
    lines = [
        f"## {result.study.kind}: {verdict} tolerance"
        + ("" if not result.failed else " (some scans could not be measured)"),
        "",
        f"Verification of `{result.study.root}`",
        "",
        f"- max position error: {_fmt(v.max_position_error_mm if v else None)} mm "
        f"(tolerance {result.tolerance_mm:.2f} mm)",
        f"- max angle error (eq. 24): {_fmt(v.max_angle_error_deg if v else None)}° "
        f"(tolerance {result.tolerance_deg:.2f}°, eq. 25)",
    ]
    if v is not None and v.reference_scan is not None:
        lines.append(f"- positions relative to scan {v.reference_scan}")
    if result.verify_error:
        lines.append(f"- not verified: {result.verify_error}")
    columns: list[tuple[str, list[str]]] = [
        ("#", []),
        ("scan", []),
        ("φ_A°", []),
        ("φ_B°", []),
        ("command Σ_D (mm)", []),
        ("measured Σ_D (mm)", []),
        ("pos. err (mm)", []),
        ("angle°", []),
        ("ok", []),
    ]
    for s, sv in zip(result.scans, result.scan_verifications(), strict=True):
        sc = s.scan
        cmd = " ".join(f"{x:+.1f}" for x in sc.commanded_d_mm) if sc.commanded_d_mm else "–"
        meas = (
            " ".join(f"{x:+.2f}" for x in sv.measured_d_mm)
            if sv is not None and sv.measured_d_mm is not None
            else "–"
        )
        ok = "no measurement" if s.error else ("yes" if sv and sv.within_tolerance else "NO")
        cells = (
            str(sc.index + 1),
            str(sc.label or sc.path or sc.key),
            _fmt(sc.phi_a_deg, 1),
            _fmt(sc.phi_b_deg, 1),
            cmd,
            meas,
            _fmt(sv.position_error_mm if sv else None),
            _fmt(sv.angle_error_deg if sv else None),
            ok,
        )
        for (_, values), cell in zip(columns, cells, strict=True):
            values.append(cell.replace("|", "\\|"))
    # the commanded angles and positions, and a verdict every scan shares: said once
    said = {
        "φ_A°": lambda v: f"φ_A {v}°",
        "φ_B°": lambda v: f"φ_B {v}°",
        "command Σ_D (mm)": lambda v: f"command Σ_D {v} mm",
        "ok": lambda v: "within tolerance" if v == "yes" else v,
    }
    constant = {
        name: values[0]
        for name, values in columns
        if name in said and len(values) > 1 and len(set(values)) == 1
    }
    if constant:
        lines.append("- every scan: " + ", ".join(said[n](v) for n, v in constant.items()))
    table = [(name, values) for name, values in columns if name not in constant]
    lines += [
        "",
        "| " + " | ".join(name for name, _ in table) + " |",
        "|" + "---|" * len(table),
    ]
    lines += ["| " + " | ".join(row) + " |" for row in zip(*(v for _, v in table), strict=True)]
    from needlect.outputs.summary import scan_notes, shown_notes  # one grouping of the scans' notes

    shown = [(s.scan.index + 1, *shown_notes(s)) for s in result.scans]
    notes = [f"- {n}" for n in v.notes] if v is not None else []
    notes += scan_notes([(k, n) for k, _, ns in shown for n in ns], prefix="- ")
    warnings = [f"- {w}" for w in result.warnings]
    warnings += scan_notes([(k, w) for k, ws, _ in shown for w in ws], prefix="- ")
    errors = [f"- scan {s.scan.index + 1}: {s.error}" for s in result.scans if s.error]
    for title, items in (("Notes", notes), ("Errors", errors), ("Warnings", warnings)):
        if items:
            lines += ["", f"### {title}", "", *items]
    return "\n".join(lines) + "\n"


def _verification(result: Any) -> None:
    from needlect.results import VerificationResult

    if not isinstance(result, VerificationResult):
        raise TypeError(f"a verification recording cannot record a {type(result).__name__}")


class VerificationRecording(StudyRecording):
    """A Rerun recording of a verification; see the module docstring.

    Use it like :class:`~needlect.outputs.review.calibration.CalibrationRecording`: pass
    :meth:`observe` as the pipeline's observer and call :meth:`finish` once with the result.

    >>> rec = VerificationRecording(rrd_path=Path("out/verification.rrd"))  # doctest: +SKIP
    >>> result = verify_study(study_dir, observer=rec.observe)  # doctest: +SKIP
    >>> rec.finish(result)  # doctest: +SKIP
    """

    def log_result(self, result: VerificationResult) -> None:
        """The ideal axes, the error plots and the summary of a verification."""
        import rerun as rr

        _verification(result)
        self.timeline = TIMELINE_SCAN
        self._log_ideal_axes(result)
        self._log_errors(result)
        v = result.verification
        self.rec.log(
            "summary",
            rr.TextDocument(verification_markdown(result), media_type=rr.MediaType.MARKDOWN),
            rr.AnyValues(
                kind=result.study.kind,
                max_position_error_mm=None if v is None else v.max_position_error_mm,
                max_angle_error_deg=None if v is None else v.max_angle_error_deg,
                tolerance_mm=result.tolerance_mm,
                tolerance_deg=result.tolerance_deg,
                within_tolerance=result.within_tolerance,
                n_scans=len(result.scans),
                n_measured=sum(s.ok for s in result.scans),
            ),
            static=True,
        )

    def _log_ideal_axes(self, result: VerificationResult) -> None:
        import rerun as rr

        for s in result.scans:
            m = s.measurement
            if m is None or s.ideal_direction is None:
                continue
            ideal = np.asarray(s.ideal_direction, dtype=np.float64)
            tip = np.asarray(m.tip_mm, dtype=np.float64)
            root = tip - float(m.length_mm) * ideal
            self.rec.log(
                f"ct/scan_{s.scan.index:02d}/ideal",
                rr.LineStrips3D(
                    [np.stack([root, tip])], radii=0.3, colors=[_IDEAL_COLOUR], labels=["ideal"]
                ),
                static=True,
            )

    def _log_errors(self, result: VerificationResult) -> None:
        import rerun as rr

        rec = self.rec
        svs = result.scan_verifications()
        has_pos = any(sv is not None and sv.position_error_mm is not None for sv in svs)
        has_ang = any(sv is not None and sv.angle_error_deg is not None for sv in svs)
        styles: list[tuple[str, Any]] = []
        if has_pos:
            styles += [
                (
                    f"position/{name}",
                    rr.SeriesPoints(
                        colors=[colour],
                        names=[name.replace("_mm", " (mm)")],
                        markers=[rr.components.MarkerShape.Circle],
                        marker_sizes=[4.0 if name == "error_mm" else 2.5],
                    ),
                )
                for name, colour in _ERROR_COLOURS.items()
            ]
            styles += [
                (
                    "position/tolerance_mm",
                    rr.SeriesLines(
                        colors=[_TOLERANCE_COLOUR], widths=[1.5], names=["+tolerance (mm)"]
                    ),
                ),
                (
                    "position/tolerance_lo_mm",
                    rr.SeriesLines(
                        colors=[_TOLERANCE_COLOUR], widths=[1.0], names=["-tolerance (mm)"]
                    ),
                ),
            ]
        if has_ang:
            styles += [
                (
                    "angle/error_deg",
                    rr.SeriesPoints(
                        colors=[(31, 119, 180)],
                        names=["angle error (deg, eq. 24)"],
                        markers=[rr.components.MarkerShape.Circle],
                        marker_sizes=[4.0],
                    ),
                ),
                (
                    "angle/tolerance_deg",
                    rr.SeriesLines(
                        colors=[_TOLERANCE_COLOUR], widths=[1.5], names=["tolerance (deg)"]
                    ),
                ),
            ]
        for path, style in styles:
            rec.log(path, style, static=True)
        try:
            for s, sv in zip(result.scans, svs, strict=True):
                rec.set_time(TIMELINE_SCAN, sequence=s.scan.index)
                if has_pos:
                    rec.log("position/tolerance_mm", rr.Scalars([result.tolerance_mm]))
                    rec.log("position/tolerance_lo_mm", rr.Scalars([-result.tolerance_mm]))
                if has_ang:
                    rec.log("angle/tolerance_deg", rr.Scalars([result.tolerance_deg]))
                if sv is None:
                    continue
                if sv.position_error_mm is not None and sv.position_error_d_mm is not None:
                    rec.log("position/error_mm", rr.Scalars([sv.position_error_mm]))
                    for axis, value in zip("xyz", sv.position_error_d_mm, strict=True):
                        rec.log(f"position/error_{axis}_d_mm", rr.Scalars([value]))
                if sv.angle_error_deg is not None:
                    rec.log("angle/error_deg", rr.Scalars([sv.angle_error_deg]))
        finally:
            rec.reset_time()

    def blueprint(self, result: VerificationResult) -> rrb.Blueprint:
        """The layout: 3-D CT with measured and ideal axes, error plots, slices, summary."""
        import rerun as rr
        import rerun.blueprint as rrb

        _verification(result)
        infos = self.scan_infos()
        contents = ["+ $origin/**"]
        # every scan's needle and ideal axis; the volume and quad of the first scan only
        for info in infos[1:]:
            contents += [f"- ct/{info.name}/volume/**", f"- ct/{info.name}/slice/**"]
        # the labels ("tip", "root", "ideal") on the first measured scan's needle only: a label
        # per scan stacks into a block over the needles it names (a click shows the others)
        first = next((info.index for info in infos if info.measured), None)
        quiet_points = rr.Points3D.from_fields(show_labels=False)
        quiet_line = rr.LineStrips3D.from_fields(show_labels=False)
        overrides: dict[Any, Any] = {}
        for info in infos:
            if info.measured and info.index != first:
                for end in ("tip", "root"):
                    overrides[f"/ct/{info.name}/needle/{end}"] = quiet_points.visualizer()
                overrides[f"/ct/{info.name}/ideal"] = quiet_line.visualizer()
        view3d = rrb.Spatial3DView(
            origin="ct",
            contents=contents,
            name="CT, patient LPS (mm): measured (yellow) and ideal (green) axes",
            overrides=overrides or None,
            eye_controls=ct_eye(infos),
            line_grid=rrb.LineGrid3D(visible=False),
        )
        n = max(1, len(result.scans))
        x_axis = rrb.TimeAxis(
            view_range=rrb.TimeRange(
                start=rrb.TimeRangeBoundary.absolute(seq=-1),
                end=rrb.TimeRangeBoundary.absolute(seq=n),
            )
        )
        svs = [sv for sv in result.scan_verifications() if sv is not None]
        plots: list[rrb.View] = []
        pos = [sv.position_error_mm for sv in svs if sv.position_error_mm is not None]
        if pos:
            top = 1.15 * max(max(pos), result.tolerance_mm)
            plots.append(
                rrb.TimeSeriesView(
                    origin="position",
                    name="position error vs command (mm) per scan",
                    axis_x=x_axis,
                    axis_y=rrb.ScalarAxis(range=(-top, top)),
                )
            )
        ang = [sv.angle_error_deg for sv in svs if sv.angle_error_deg is not None]
        if ang:
            top = 1.15 * max(max(ang), result.tolerance_deg)
            plots.append(
                rrb.TimeSeriesView(
                    origin="angle",
                    name="angle error (deg) per scan",
                    axis_x=x_axis,
                    axis_y=rrb.ScalarAxis(range=(0.0, top)),
                )
            )
        plot_row = rrb.Horizontal(*plots) if plots else None
        return review_blueprint(view3d, plot_row, slice_views(infos), TIMELINE_SCAN)
