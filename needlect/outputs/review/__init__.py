"""The Rerun recording of a study: what a person opens to review its result.

One base and one module per kind of study:

* :mod:`~needlect.outputs.review.recording`: :class:`StudyRecording`, the stream, its sinks (an
  atomically written ``.rrd``, a viewer) and its life (``observe`` each scan, ``finish`` once);
* :mod:`~needlect.outputs.review.scans`: what every kind logs of each scan while its volume is
  in memory (volume, chosen slice, needle), and the :class:`ScanInfo` kept of it;
* :mod:`~needlect.outputs.review.imaging`: the volume cropped, pooled and placed, the display
  window (numpy only);
* :mod:`~needlect.outputs.review.timelines`: the timelines the plots lie on;
* :mod:`~needlect.outputs.review.viewer`: the viewer, bound to ``127.0.0.1`` only;
* :mod:`~needlect.outputs.review.calibration` (:class:`CalibrationRecording`: the sweep, its fit,
  the summary, the layout) and :mod:`~needlect.outputs.review.verification`
  (:class:`VerificationRecording`: ideal axes, errors against tolerance, the summary, the
  layout) and :mod:`~needlect.outputs.review.mount` (:class:`MountRecording`: a mount sweep's
  fitted tips, residuals and robot axes, the summary, the layout).

A kind of study's recording subclasses :class:`StudyRecording` and gives its
``log_result(result)`` and ``blueprint(result)``, working through the base's ``rec``,
``timeline`` and ``scan_infos()``.
"""
