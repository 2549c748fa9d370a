"""What needlect writes and shows: where results may go (:mod:`~needlect.outputs.paths`), how
they are written (:mod:`~needlect.outputs.write`: atomically, as JSON), what they record of their
inputs (:mod:`~needlect.outputs.provenance`), the JSON contract of a study's result
(:mod:`~needlect.outputs.report`) and its needles as 3D Slicer markups
(:mod:`~needlect.outputs.markups`) and, with ``--sr``, as a DICOM SR
(:mod:`~needlect.outputs.sr`); the terminal tables (:mod:`~needlect.outputs.summary`), the Rerun
recording (:mod:`~needlect.outputs.review`) and a picture of it rendered headless
(:mod:`~needlect.outputs.snapshot`), and the chart of ``needlect trend``
(:mod:`~needlect.outputs.trend_plot`)."""

from needlect.outputs.paths import check_distinct, check_output_file, check_output_folder

__all__ = ["check_distinct", "check_output_file", "check_output_folder"]
