"""The base of every study's Rerun recording: its stream, its sinks, its life.

A :class:`StudyRecording` is an :data:`~needlect.app.pipeline.Observer`: the pipeline calls
:meth:`~StudyRecording.observe` for every scan while that scan's volume is in memory (which logs
it: :func:`~needlect.outputs.review.scans.log_scan`), and :meth:`~StudyRecording.finish` once
with the study's result, which the kind of study logs (:meth:`~StudyRecording.log_result`) and
lays out (:meth:`~StudyRecording.blueprint`).  Nothing of a volume is kept after ``observe``
returns except a few numbers per scan (:class:`~needlect.outputs.review.scans.ScanInfo`).

It logs to its *own* :class:`rerun.RecordingStream` (never the global one), into an ``.rrd`` file
(headless; written to a temporary file next to the destination and renamed over it when
:meth:`~StudyRecording.finish` completes, so an interrupted run leaves no half-written recording)
and/or a viewer it spawns bound to ``127.0.0.1`` only (:mod:`~needlect.outputs.review.viewer`).
A viewer that cannot be opened (no display, or it does not start) does not stop a recording that
also goes to a file: :attr:`~StudyRecording.viewer_error` says why, and the file is written all
the same.

The one entity it logs itself is ``ct``: ViewCoordinates LBU (DICOM patient LPS, millimetres).
"""

from __future__ import annotations

import contextlib
import sys
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any

from needlect.outputs.review import viewer
from needlect.outputs.review.scans import ScanInfo, log_scan
from needlect.outputs.review.timelines import TIMELINE_MM
from needlect.volume import CTVolume

if TYPE_CHECKING:
    import rerun as rr
    import rerun.blueprint as rrb

    from needlect.results import CalibrationResult, ScanResult, VerificationResult


class StudyRecording:
    """A Rerun recording of one study: each scan's volume and needle while the pipeline has it
    (:meth:`observe`), then the result and the layout (:meth:`finish`), which each kind of study
    gives (:class:`~needlect.outputs.review.calibration.CalibrationRecording`,
    :class:`~needlect.outputs.review.verification.VerificationRecording`): a subclass implements
    :meth:`log_result` and :meth:`blueprint`, through :attr:`rec`, :attr:`timeline` and
    :meth:`scan_infos` alone.

    Parameters
    ----------
    rrd_path:
        save the recording there (headless; no viewer needed).  Written atomically when
        :meth:`finish` completes.
    spawn:
        also start a viewer (bound to 127.0.0.1) and stream to it.  With an ``rrd_path``, a
        viewer that cannot be started leaves the recording to the file alone and
        :attr:`viewer_error` says why; without one, the error is raised.
    application_id:
        rerun application id.
    recording_name:
        a human-readable name for the recording (shown in the viewer).
    viewer_port:
        port of the spawned viewer.
    """

    def __init__(
        self,
        *,
        rrd_path: Path | None,
        spawn: bool = False,
        application_id: str = "needlect",
        recording_name: str | None = None,
        viewer_port: int = viewer.DEFAULT_VIEWER_PORT,
    ) -> None:
        import rerun as rr

        if rrd_path is None and not spawn:
            raise ValueError(f"{type(self).__name__} needs an rrd_path, spawn=True, or both")
        self.rrd_path = Path(rrd_path) if rrd_path is not None else None
        self._scans: dict[int, ScanInfo] = {}
        self._finished = False
        self._stack = contextlib.ExitStack()
        #: the timeline its plots lie on (:mod:`~needlect.outputs.review.timelines`), which the
        #: kind of study sets when it logs its result
        self.timeline = TIMELINE_MM
        rec = rr.RecordingStream(application_id, make_default=False, make_thread_default=False)
        rec.set_log_tick_enabled(False)
        rec.set_log_time_enabled(False)
        if recording_name:
            rec.send_recording_name(recording_name)
        rec.log("ct", rr.ViewCoordinates.LBU, static=True)
        self._stream: rr.RecordingStream = rec
        self._spawn = spawn
        self._viewer_port = viewer_port
        self._sinks_open = False
        #: why the viewer asked for (``spawn``) could not be opened, or None
        self.viewer_error: str | None = None

    @property
    def rec(self) -> rr.RecordingStream:
        """The stream, its sinks opened on first use.

        The file (and the viewer) are opened only when there is something to record, so a study
        that fails before its first scan (e.g. an invalid manifest) leaves no file behind and
        starts no viewer; what was logged before is buffered by rerun and forwarded.
        """
        if not self._sinks_open and not self._finished:
            self._open_sinks()
        return self._stream

    def _open_sinks(self) -> None:
        import rerun as rr

        self._sinks_open = True
        sinks: list[Any] = []
        try:
            if self.rrd_path is not None:
                from needlect.outputs.write import atomic_path

                tmp = self._stack.enter_context(atomic_path(self.rrd_path))
                sinks.append(rr.FileSink(str(tmp)))
            if self._spawn:
                try:
                    url = viewer.spawn_local_viewer(self._viewer_port)
                except (RuntimeError, OSError) as exc:
                    if self.rrd_path is None:  # nowhere else to record to
                        raise
                    self.viewer_error = str(exc)
                else:
                    sinks.append(rr.GrpcSink(url))
            self._stream.set_sinks(*sinks)
        except BaseException:
            self._finished = True
            # the atomic write's failure path: the temporary file goes, the destination stays
            self._stack.__exit__(*sys.exc_info())
            raise

    # ------------------------------------------------------------------ context manager
    def __enter__(self) -> StudyRecording:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if not self._finished:
            self.abort()

    def abort(self) -> None:
        """Close the recording without finishing it; a half-written ``.rrd`` is removed."""
        if self._finished:
            return
        self._finished = True
        with contextlib.suppress(Exception):
            self._stream.disconnect()
        # leave the destination untouched: the atomic write's cleanup path removes the temp file
        self._stack.__exit__(RuntimeError, RuntimeError("recording aborted"), None)

    # ------------------------------------------------------------------ per scan
    def observe(self, index: int, result: ScanResult, volume: CTVolume | None) -> None:
        """Log one scan while its volume is in memory (an :data:`~needlect.app.pipeline.Observer`).

        Parameters
        ----------
        index:
            the scan's 0-based position in the manifest.
        result:
            its measurement (or error).
        volume:
            its volume, or ``None`` when it could not be loaded.  Not kept.
        """
        if self._finished:
            raise RuntimeError("observe() after finish()")
        self._scans[index] = log_scan(self.rec, index, result, volume)

    # ------------------------------------------------------------------ the end
    def finish(self, result: CalibrationResult | VerificationResult) -> None:
        """Log the result (:meth:`log_result`), send the blueprint, and close the recording;
        on any failure the recording is aborted (nothing half-written is left).

        Scans the pipeline never passed to :meth:`observe` (e.g. because loading failed) still
        get their row in the summary and their point in the sweep plot when measured.
        """
        if self._finished:
            raise RuntimeError("finish() called twice")
        try:
            self.log_result(result)
            rec = self.rec
            rec.send_blueprint(self.blueprint(result), make_active=True, make_default=True)
            rec.flush()
            rec.disconnect()
        except BaseException:
            self.abort()
            raise
        self._finished = True
        self._stack.close()  # renames the temporary file over rrd_path

    def scan_infos(self) -> list[ScanInfo]:
        """What :meth:`observe` recorded of each scan, in scan order."""
        return [self._scans[i] for i in sorted(self._scans)]

    def log_result(self, result: Any) -> None:
        """Log the study's result (each kind of study its own)."""
        raise NotImplementedError

    def blueprint(self, result: Any) -> rrb.Blueprint:
        """The recording's layout for the study's result (each kind of study its own)."""
        raise NotImplementedError
