"""Session-wide fixtures: small synthetic studies generated once per test session.

Tests that change a study copy it first (:func:`tests.helpers.studies.copy_study`); the session
copies are never modified.
"""

from __future__ import annotations

from needlect.workers import one_blas_thread

# as the needlect command does (cli.run), before anything imports numpy: its OpenBLAS would
# keep a thread per core spinning beside the tests' own worker processes
one_blas_thread()

from collections.abc import Iterator
from pathlib import Path

import pytest

from needlect.synth.study import WrittenStudy
from tests.helpers.studies import small_sweep_study


def _tree(root: Path) -> list[tuple[str, int, int]]:
    return sorted(
        (p.relative_to(root).as_posix(), p.stat().st_size, p.stat().st_mtime_ns)
        for p in root.rglob("*")
    )


@pytest.fixture(scope="session")
def small_sweep(tmp_path_factory: pytest.TempPathFactory) -> Iterator[WrittenStudy]:
    """A 5-scan offset sweep, 128x128 px of 1.8 mm, 10 slices per scan (read-only: copy it;
    a test that writes into it, e.g. a calibration's default output folder, fails the run)."""
    study = small_sweep_study(tmp_path_factory.mktemp("small_sweep") / "study")
    before = _tree(study.root)
    yield study
    assert _tree(study.root) == before, "a test wrote into the shared small_sweep study"
