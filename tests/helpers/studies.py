"""The small synthetic studies the tests build and copy (the session fixture is in conftest.py)."""

from __future__ import annotations

import shutil
from collections.abc import Callable, Mapping
from dataclasses import replace
from pathlib import Path

from needlect.synth.study import PlannedScan, StudyWriteOptions, WrittenStudy, write_study
from needlect.synth.sweep import offset_sweep_plan

#: y_W of the small hardening sweep (5 scans: fast, and still a fit with 2 degrees of freedom).
SMALL_SWEEP_Y_W_MM = (0.0, 50.0, 100.0, 150.0, 200.0)


def small_sweep_study(
    root: Path,
    *,
    seed: int = 0,
    edits: Mapping[int, Callable[[PlannedScan], PlannedScan]] | None = None,
) -> WrittenStudy:
    plan = offset_sweep_plan(
        -10.08,
        rows=128,
        cols=128,
        pixel_mm=1.8,
        n_slices=10,
        y_w_mm=SMALL_SWEEP_Y_W_MM,
        seed=seed,
    )
    if edits:
        scans = tuple(edits[i](sc) if i in edits else sc for i, sc in enumerate(plan.scans))
        plan = replace(plan, scans=scans)
    return write_study(plan, root, StudyWriteOptions(seed=seed))


def small_sweep_with(
    root: Path, edits: Mapping[int, Callable[[PlannedScan], PlannedScan]]
) -> WrittenStudy:
    """The small sweep with some planned scans changed (e.g. their needles) before rendering."""
    return small_sweep_study(root, edits=edits)


def copy_study(study: WrittenStudy | Path, dest: Path) -> Path:
    """Copy a study folder to ``dest`` (which must not exist) and return ``dest``."""
    src = study.root if isinstance(study, WrittenStudy) else Path(study)
    shutil.copytree(src, dest, symlinks=True)
    return dest
