"""pipelines/README.md shows what pipelines/synthetic_archive.py and ``needlect batch`` do today.

The README's table is written by ``synthetic_archive.py --readme``; here two of its studies (a
sweep and the check that fails its verdict) are regenerated and reprocessed, and their rows must
match the README's (θ_r within 0.05°, the rest exactly). The README's summary columns and its
``needlect batch`` usage are compared with the code.
"""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest

from needlect.app.batch.summary import SUMMARY_COLUMNS
from needlect.app.cli import main

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "pipelines" / "synthetic_archive.py"
README = ROOT / "pipelines" / "README.md"
#: the studies the test reruns: a sweep (θ_r and its interval) and a check that fails its verdict
RERUN = ("2024-03-sweep", "2024-09-position-uncompensated")


def _script() -> ModuleType:
    spec = importlib.util.spec_from_file_location("synthetic_archive", SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _cells(line: str, columns: tuple[tuple[str, int], ...]) -> list[str]:
    """A table line cut at the script's column widths (each followed by one space)."""
    cells, start = [], 0
    for _, width in columns:
        end = start + width if width else len(line)
        cells.append(line[start:end].strip())
        start = end + 1
    return cells


def _readme_table(sa: ModuleType) -> list[str]:
    text = README.read_text(encoding="utf-8")
    block = text.split(sa.README_BEGIN + "\n", 1)[1].split(sa.README_END, 1)[0]
    lines = block.strip().splitlines()
    assert lines[0] == "```" and lines[-1] == "```", "the table is one fenced block"
    return lines[1:-1]


def _table(stdout: str, sa: ModuleType) -> list[str]:
    header = sa.format_row([h for h, _ in sa.COLUMNS])
    lines = stdout.splitlines()
    start = lines.index(header)
    end = lines.index("", start)
    return lines[start:end]


def test_readme_table_is_the_scripts_format() -> None:
    sa = _script()
    table = _readme_table(sa)
    assert table[0] == sa.format_row([h for h, _ in sa.COLUMNS])
    rows = [_cells(line, sa.COLUMNS) for line in table[1:]]
    # every row is exactly what the script's formatter makes of its cells
    assert [sa.format_row(r) for r in rows] == table[1:]
    assert sorted(r[0] for r in rows) == sorted(sa.STUDIES)
    # the README's list of studies is the script's
    listed = re.findall(r"^\| `([^`]+)` \|", README.read_text(encoding="utf-8"), re.M)
    assert sorted(listed) == sorted(sa.STUDIES)


@pytest.mark.slow
def test_readme_rows_match_a_run(tmp_path: Path) -> None:
    sa = _script()
    archive = tmp_path / "archive"
    cmd = [sys.executable, str(SCRIPT), str(archive), "--jobs", "1"]
    for name in RERUN:
        cmd += ["--only", name]
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert run.returncode == 0, run.stdout + run.stderr
    ran = {c[0]: c for c in (_cells(line, sa.COLUMNS) for line in _table(run.stdout, sa)[1:])}
    assert sorted(ran) == sorted(RERUN)
    readme = {c[0]: c for c in (_cells(line, sa.COLUMNS) for line in _readme_table(sa)[1:])}
    for name, got in ran.items():
        want = readme[name]
        # study, kind, status, θ_r true and verdict exactly; θ_r and its interval within 0.05°
        assert [got[i] for i in (0, 1, 2, 3, 6)] == [want[i] for i in (0, 1, 2, 3, 6)], name
        got_nums = [float(x) for x in re.findall(r"-?\d+\.\d+", got[4] + " " + got[5])]
        want_nums = [float(x) for x in re.findall(r"-?\d+\.\d+", want[4] + " " + want[5])]
        assert len(got_nums) == len(want_nums), name
        assert got_nums == pytest.approx(want_nums, abs=0.05), name
    assert "\nneedlect batch exit code: 0 " in run.stdout


def test_readme_summary_columns_and_batch_usage(capsys: pytest.CaptureFixture[str]) -> None:
    text = README.read_text(encoding="utf-8")
    # the summary's columns, listed in the README in the code's order
    listed = re.search(r"one row per study:\s*(`[^`]+`)", text)
    assert listed is not None
    names = [n.strip() for n in listed.group(1).strip("`").split(",")]
    assert names == list(SUMMARY_COLUMNS)
    # the usage block is `needlect batch --help`'s usage (line breaks aside)
    assert main(["batch", "--help"]) == 0
    usage = capsys.readouterr().out.split("\n\n", 1)[0].removeprefix("usage: ")
    block = text.split("## `needlect batch` in short", 1)[1].split("```", 2)[1]
    assert " ".join(block.split()) == " ".join(usage.split())
