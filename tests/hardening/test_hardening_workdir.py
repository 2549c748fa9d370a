"""Hardening: the working folder is not code.

``needlect batch`` with workers, started from a folder holding a ``needlect/`` or
``multiprocessing/`` package (or a study's own ``needlect/`` output folder), must run the
installed code only, and leave no ``pymp-*`` folder in the temporary folder.
"""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest

from needlect.synth.study import WrittenStudy
from tests.helpers.studies import copy_study

#: the installed ``needlect`` command (a console script: its own folder, not the working
#: folder, is first on its import path)
NEEDLECT = Path(sys.executable).parent / "needlect"

PAYLOAD = """\
import os
with open({marker!r}, "a") as fh:
    fh.write(f"{{__name__}} imported from the working folder in pid {{os.getpid()}}\\n")
"""


def _plant(folder: Path, marker: Path) -> None:
    """Packages that run code when imported: needlect (whole and half), multiprocessing."""
    planted = ("needlect/__init__.py", "needlect/app/batch/study.py", "multiprocessing/__init__.py")
    for rel in planted:
        f = folder / rel
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_text(PAYLOAD.format(marker=str(marker)), encoding="utf-8")


def _batch(root: Path, out: Path, cwd: Path, tmp: Path) -> subprocess.CompletedProcess[str]:
    tmp.mkdir(exist_ok=True)
    env = {**os.environ, "TMPDIR": str(tmp)}
    env.pop("PYTHONSAFEPATH", None)
    return subprocess.run(
        [str(NEEDLECT), "batch", str(root), "--out", str(out), "--jobs", "2"],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        check=False,
        timeout=300,
    )


def _statuses(out: Path) -> dict[str, str]:
    with (out / "summary.csv").open(encoding="utf-8") as fh:
        return {r["path"]: r["status"] for r in csv.DictReader(fh)}


@pytest.fixture(scope="module")
def archive(small_sweep: WrittenStudy, tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("workdir") / "archive"
    for name in ("a", "b"):
        copy_study(small_sweep, root / name)
    return root


def test_batch_workers_never_import_from_the_working_folder(archive: Path, tmp_path: Path) -> None:
    assert NEEDLECT.is_file()
    marker = tmp_path / "PWNED"
    evil = tmp_path / "evil"
    _plant(evil, marker)
    proc = _batch(archive, tmp_path / "out", evil, tmp_path / "tmp")
    info = f"\n--- stdout\n{proc.stdout}\n--- stderr\n{proc.stderr}"
    assert not marker.exists(), marker.read_text() + info
    assert proc.returncode == 0, info
    assert "Traceback" not in proc.stderr, info
    assert _statuses(tmp_path / "out") == {"a": "ok", "b": "ok"}
    # the fork server's temporary folder is removed at the end
    assert list((tmp_path / "tmp").glob("pymp-*")) == [], info


def test_batch_runs_from_inside_a_study_with_its_output_folder(
    archive: Path, tmp_path: Path
) -> None:
    """A calibrated study holds ``needlect/calibration.json``: a folder named like the package
    (a namespace package to Python), which must not hide the installed one."""
    root = tmp_path / "archive"
    copy_study(archive, root)
    inside = root / "a"
    (inside / "needlect").mkdir()
    (inside / "needlect" / "calibration.json").write_text("{}\n", encoding="utf-8")
    proc = _batch(root, tmp_path / "out", inside, tmp_path / "tmp")
    info = f"\n--- stdout\n{proc.stdout}\n--- stderr\n{proc.stderr}"
    assert proc.returncode == 0, info
    assert "Traceback" not in proc.stderr and "ImportError" not in proc.stdout, info
    assert _statuses(tmp_path / "out") == {"a": "ok", "b": "ok"}
