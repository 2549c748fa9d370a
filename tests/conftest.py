"""Session-wide fixtures: small synthetic studies generated once per test session.

Tests that change a study copy it first (:func:`copy_study`); the session copies are never
modified.
"""

from __future__ import annotations

from needlect.workers import one_blas_thread

# as the needlect command does (cli.run), before anything imports numpy: its OpenBLAS would
# keep a thread per core spinning beside the tests' own worker processes
one_blas_thread()

import shutil
from collections.abc import Callable, Iterator, Mapping
from dataclasses import replace
from pathlib import Path

import pytest

from needlect.synth.study import PlannedScan, StudyWriteOptions, WrittenStudy, write_study
from needlect.synth.sweep import offset_sweep_plan

#: y_W of the small hardening sweep (5 scans: fast, and still a fit with 2 degrees of freedom).
SMALL_SWEEP_Y_W_MM = (0.0, 50.0, 100.0, 150.0, 200.0)


def _small_sweep(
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
    return _small_sweep(root, edits=edits)


def _tree(root: Path) -> list[tuple[str, int, int]]:
    return sorted(
        (p.relative_to(root).as_posix(), p.stat().st_size, p.stat().st_mtime_ns)
        for p in root.rglob("*")
    )


@pytest.fixture(scope="session")
def small_sweep(tmp_path_factory: pytest.TempPathFactory) -> Iterator[WrittenStudy]:
    """A 5-scan offset sweep, 128x128 px of 1.8 mm, 10 slices per scan (read-only: copy it;
    a test that writes into it, e.g. a calibration's default output folder, fails the run)."""
    study = _small_sweep(tmp_path_factory.mktemp("small_sweep") / "study")
    before = _tree(study.root)
    yield study
    assert _tree(study.root) == before, "a test wrote into the shared small_sweep study"


def copy_study(study: WrittenStudy | Path, dest: Path) -> Path:
    """Copy a study folder to ``dest`` (which must not exist) and return ``dest``."""
    src = study.root if isinstance(study, WrittenStudy) else Path(study)
    shutil.copytree(src, dest, symlinks=True)
    return dest
