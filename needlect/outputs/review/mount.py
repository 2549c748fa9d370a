"""The Rerun recording of a mount sweep (``needlect calibrate --rrd`` on a ``mount-sweep``).

:class:`MountRecording` is a :class:`~needlect.outputs.review.recording.StudyRecording` (the
same sinks, atomic ``.rrd``, spawned viewer, and per-scan logging of volume, chosen slice and
measured needle while the scan's volume is in memory), whose :meth:`finish` takes a
:class:`~needlect.results.MountCalibrationResult` and logs the fitted mount.

Entity paths added (``NN`` is the scan's 0-based position in the manifest)::

    ct/mount/fitted_tips        Points3D: where the fitted rotation puts every fitted scan's tip
    ct/mount/residuals          LineStrips3D: measured tip (across the needle: its axis) to fitted
    ct/mount/axes               Arrows3D: each moved robot axis, fitted freely, 100 mm long from
                                the commanded origin's tip
    ct/sweep_ends/tips, /roots  Points3D: each scan's ends on the sweep's planes
                                (:func:`~needlect.outputs.review.scans.log_sweep_ends`), left
                                out of the opening 3-D view (switch them on in the viewer)
    residuals/across_mm         Scalars on the ``scan`` timeline: the residual across the needle
    residuals/along_mm          Scalars: its signed part along the needle
    summary                     TextDocument (Markdown) + AnyValues: θ_r, the tilts, the bound
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from needlect.outputs.review.recording import StudyRecording
from needlect.outputs.review.scans import log_sweep_ends
from needlect.outputs.review.timelines import TIMELINE_SCAN

if TYPE_CHECKING:
    import rerun.blueprint as rrb

    from needlect.results import MountCalibrationResult

_FITTED_COLOUR = (44, 160, 44)
_RESIDUAL_COLOUR = (214, 39, 40)
_AXIS_COLOURS = {"x_w": (255, 127, 14), "y_w": (31, 119, 180), "z_w": (148, 103, 189)}
AXIS_ARROW_MM = 100.0


def _mount(result: Any) -> MountCalibrationResult:
    from needlect.results import MountCalibrationResult

    if not isinstance(result, MountCalibrationResult):
        raise TypeError(f"a mount recording cannot record a {type(result).__name__}")
    return result


def _fmt(x: float | None, digits: int = 4) -> str:
    return "–" if x is None else f"{x:+.{digits}f}"


def mount_markdown(result: MountCalibrationResult) -> str:
    """The recording's summary: the mount's angles with their intervals, then a row per scan."""
    fit = result.mount
    lines = [f"# Mount sweep: {result.study.root.name}", ""]
    if fit is None:
        lines += [f"**Not fitted:** {result.fit_error}", ""]
    else:
        lines += [
            "| angle | value (deg) | 95 % interval |",
            "|---|---|---|",
            f"| θ_r | {fit.theta_r_deg:+.4f} | {fit.theta_r_ci95_deg[0]:+.4f} .. "
            f"{fit.theta_r_ci95_deg[1]:+.4f} |",
            f"| tilt_x | {fit.tilt_x_deg:+.4f} | {fit.tilt_x_ci95_deg[0]:+.4f} .. "
            f"{fit.tilt_x_ci95_deg[1]:+.4f} |",
            f"| tilt_y | {fit.tilt_y_deg:+.4f} | {fit.tilt_y_ci95_deg[0]:+.4f} .. "
            f"{fit.tilt_y_ci95_deg[1]:+.4f} |",
            "",
            f"Rotation CT ← world within **{fit.rotation_ci95_deg:.4f}°** (95 %); scatter "
            f"{fit.sigma_across_mm:.3f} mm across the needle, {fit.sigma_along_mm:.3f} mm along.",
            "",
        ]
        lines += [
            f"Squareness {p.axes[0]}–{p.axes[1]}: {90 + p.deviation_deg:.3f}° ± {p.se_deg:.3f}°"
            for p in fit.squareness
        ]
        lines.append("")
    where = {i: k for k, i in enumerate(result.fitted)} if fit is not None else {}
    lines += ["| # | x_W | y_W | z_W | across mm | along mm | |", "|---|---|---|---|---|---|---|"]
    for i, s in enumerate(result.scans):
        k = where.get(i)
        across = None if k is None or fit is None else float(fit.residual_across_mm[k])
        along = None if k is None or fit is None else float(fit.residual_along_mm[k])
        flag = "no needle" if s.measurement is None else "rejected" if s.rejected else ""
        lines.append(
            f"| {s.scan.index + 1} | {s.scan.x_w_mm} | {s.scan.y_w_mm} | {s.scan.z_w_mm} | "
            f"{_fmt(across, 3)} | {_fmt(along, 3)} | {flag} |"
        )
    for w in result.warnings:
        lines += ["", f"**Warning:** {w}"]
    return "\n".join(lines)


class MountRecording(StudyRecording):
    """A Rerun recording of a mount sweep; see the module docstring."""

    def log_result(self, result: MountCalibrationResult) -> None:
        """The fitted tips, the residuals, the measured axes and the summary."""
        import rerun as rr

        result = _mount(result)
        self.timeline = TIMELINE_SCAN
        fit = result.mount
        if fit is not None:
            self._log_fit(result)
        log_sweep_ends(self.rec, result.scans, along_y_w=False)
        self.rec.log(
            "summary",
            rr.TextDocument(mount_markdown(result), media_type=rr.MediaType.MARKDOWN),
            rr.AnyValues(
                theta_r_deg=None if fit is None else fit.theta_r_deg,
                tilt_x_deg=None if fit is None else fit.tilt_x_deg,
                tilt_y_deg=None if fit is None else fit.tilt_y_deg,
                rotation_ci95_deg=None if fit is None else fit.rotation_ci95_deg,
                squareness_deg=None if fit is None else fit.squareness_deg,
                fit_error=result.fit_error,
                n_scans=len(result.scans),
                n_measured=sum(s.ok for s in result.scans),
            ),
            static=True,
        )

    def _log_fit(self, result: MountCalibrationResult) -> None:
        import rerun as rr

        fit = result.mount
        assert fit is not None
        rec = self.rec
        positions = np.array(
            [
                [
                    result.scans[i].scan.x_w_mm or 0.0,
                    result.scans[i].scan.y_w_mm or 0.0,
                    result.scans[i].scan.z_w_mm or 0.0,
                ]
                for i in result.fitted
            ]
        )
        fitted = fit.origin_ct_mm + positions @ fit.ct_from_world.T
        observed = fitted + fit.residuals_ct_mm
        rec.log(
            "ct/mount/fitted_tips",
            rr.Points3D(fitted, radii=0.6, colors=[_FITTED_COLOUR]),
            static=True,
        )
        rec.log(
            "ct/mount/residuals",
            rr.LineStrips3D(
                [np.array([o, f]) for o, f in zip(observed, fitted, strict=True)],
                radii=0.3,
                colors=[_RESIDUAL_COLOUR],
            ),
            static=True,
        )
        if fit.axes:
            rec.log(
                "ct/mount/axes",
                rr.Arrows3D(
                    origins=[fit.origin_ct_mm] * len(fit.axes),
                    vectors=[AXIS_ARROW_MM * a.direction_ct for a in fit.axes],
                    labels=[a.name for a in fit.axes],
                    colors=[_AXIS_COLOURS.get(a.name, (128, 128, 128)) for a in fit.axes],
                    radii=0.5,
                ),
                static=True,
            )
        for path, name, colour in (
            ("residuals/across_mm", "across the needle (mm)", (31, 119, 180)),
            ("residuals/along_mm", "along the needle (mm)", (255, 127, 14)),
        ):
            rec.log(
                path,
                rr.SeriesPoints(
                    colors=[colour],
                    names=[name],
                    markers=[rr.components.MarkerShape.Circle],
                    marker_sizes=[4.0],
                ),
                static=True,
            )
        try:
            for k, i in enumerate(result.fitted):
                rec.set_time(TIMELINE_SCAN, sequence=result.scans[i].scan.index)
                rec.log("residuals/across_mm", rr.Scalars([float(fit.residual_across_mm[k])]))
                rec.log("residuals/along_mm", rr.Scalars([float(fit.residual_along_mm[k])]))
        finally:
            rec.reset_time()

    def blueprint(self, result: MountCalibrationResult) -> rrb.Blueprint:
        """The layout: 3-D CT with every scan's needle and the fit, residuals, summary."""
        import rerun.blueprint as rrb

        result = _mount(result)
        infos = self.scan_infos()
        contents = ["+ $origin/**", "- ct/sweep_ends/**"]
        for info in infos[1:]:
            contents += [f"- ct/{info.name}/volume/**", f"- ct/{info.name}/slice/**"]
        view3d = rrb.Spatial3DView(
            origin="ct",
            contents=contents,
            name="CT, patient LPS (mm): measured needles, fitted tips (green), robot axes",
            line_grid=rrb.LineGrid3D(visible=False),
        )
        n = max(1, len(result.scans))
        plots = rrb.TimeSeriesView(
            origin="residuals",
            name="residual per scan (mm)",
            axis_x=rrb.TimeAxis(
                view_range=rrb.TimeRange(
                    start=rrb.TimeRangeBoundary.absolute(seq=-1),
                    end=rrb.TimeRangeBoundary.absolute(seq=n),
                )
            ),
        )
        left = rrb.Vertical(view3d, plots, row_shares=[3, 1])
        text = rrb.TextDocumentView(origin="summary", name="Summary")
        return rrb.Blueprint(
            rrb.Horizontal(left, text, column_shares=[3, 2]),
            rrb.TimePanel(timeline=TIMELINE_SCAN, state="collapsed", play_state="paused"),
            rrb.SelectionPanel(state="collapsed"),
            rrb.BlueprintPanel(state="collapsed"),
            auto_layout=False,
            auto_views=False,
        )
