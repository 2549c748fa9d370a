"""Reprocess a whole archive of studies: find them, run each one, write a summary table.

:func:`~needlect.app.batch.plan.find_studies` finds every study (a folder holding
``study.toml``) under a root; a study's sub-folders belong to it and are not searched further,
and :func:`~needlect.app.batch.plan.plan_jobs` makes one job per study.
:func:`~needlect.app.batch.pool.run_batch` runs every job on an executor (in this process, a
pool of worker processes, or a Dask distributed cluster) and calls back as each one finishes;
each study is run by :func:`~needlect.app.batch.study.run_study`.
:func:`~needlect.app.batch.summary.write_summary` writes the table (CSV and Parquet).

The modules: :mod:`~needlect.app.batch.plan` (discovery, fingerprints, the jobs and the checks
before any study runs), :mod:`~needlect.app.batch.study` (one study run, resumed or skipped),
:mod:`~needlect.app.batch.pool` (the executors) and :mod:`~needlect.app.batch.summary` (the
rows, the table and its files).

Layout of the output folder ``OUT`` (default ``ROOT/needlect-batch``)::

    OUT/summary.csv, OUT/summary.parquet     one row per study (see SUMMARY_COLUMNS)
    OUT/<study path under ROOT>/calibration.json   (offset-sweep: as `needlect calibrate`)
    OUT/<study path under ROOT>/verification.json  (position-/posture-check: as `needlect verify`)
    OUT/<study path under ROOT>/calibration.mrk.json  (or verification.mrk.json: 3D Slicer markups)
    OUT/<study path under ROOT>/calibration.rrd    (or verification.rrd, with --rrd)
    OUT/<study path under ROOT>/batch-state.json   fingerprint of the inputs and the summary row

A study that fails (invalid input, a needle that cannot be measured, even an unexpected error)
does not stop the batch: its row carries the error.  Every file is written atomically
(:mod:`needlect.outputs.write`) and ``batch-state.json`` last, so a batch killed half way leaves no
half-written file and the next run redoes only the studies without a complete state.

**Resuming.**  A study is skipped when ``batch-state.json`` holds the same *fingerprint* as
now: the needlect version and a hash of its source code, the options that change the result,
the manifest's SHA-256, and the size and modification time (ns) of every file under the study
folder (except the study's own ``needlect/`` output folder of ``needlect calibrate`` and the
batch output folder).  A study that crashed with an unexpected error gets no state and is
rerun.  ``force=True`` reruns all.
"""
