"""The application layer: what runs a study, a batch of studies and the ``needlect`` command.

* :mod:`~needlect.app.pipeline`: a study measured scan by scan (manifest, series index, one
  volume at a time, the detector) and evaluated as its kind (:func:`calibrate_study`,
  :func:`verify_study`);
* :mod:`~needlect.app.runs`: the one run path for both study kinds (:class:`StudyKind`,
  :func:`run_study`): measure, provenance, recording, the JSON and its companions written;
* :mod:`~needlect.app.reproduce`: ``needlect calibrate --check``, a recorded calibration run
  again and compared;
* :mod:`needlect.app.batch`: every study under a folder, in worker processes, resumably, with
  one summary table;
* :mod:`needlect.app.cli`: the ``needlect`` command, one module per command or group.

The layers below (io, detect, calibrate, verify, outputs) never import this package.
"""
