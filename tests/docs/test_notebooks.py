"""Every notebook in notebooks/ runs top to bottom (its own asserts check the story it tells).

Notebooks are committed without outputs.  With ``NEEDLECT_WRITE_FIGURES=1`` a notebook that saves
figures (to ``$NEEDLECT_FIGURES_DIR``) refreshes ``docs/figures/``; otherwise they go to a
temporary folder and are only checked to be PNG files.
"""

from __future__ import annotations

import os
from pathlib import Path

import nbformat
import pytest

ROOT = Path(__file__).resolve().parents[2]
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
FIGURES = ROOT / "docs" / "figures"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs(path: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from nbclient import NotebookClient

    nb = nbformat.read(path, as_version=4)
    assert all(
        not c.get("outputs") and c.get("execution_count") is None
        for c in nb.cells
        if c.cell_type == "code"
    ), f"{path.name}: commit notebooks without outputs"
    write = os.environ.get("NEEDLECT_WRITE_FIGURES") == "1"
    figures = FIGURES if write else tmp_path / "figures"
    monkeypatch.setenv("NEEDLECT_FIGURES_DIR", str(figures))
    monkeypatch.setenv("MPLBACKEND", "Agg")
    scratch = tmp_path / "tmp"  # the kernel's temporary folder: a notebook must leave it empty
    scratch.mkdir()
    monkeypatch.setenv("TMPDIR", str(scratch))
    client = NotebookClient(
        nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(path.parent)}}
    )
    client.execute()
    errors = [
        o for c in nb.cells if c.cell_type == "code" for o in c.outputs if o.output_type == "error"
    ]
    assert not errors
    assert not [p.name for p in scratch.iterdir() if p.name.startswith("needlect")]
    for png in figures.glob("*.png") if figures.is_dir() else ():
        assert png.read_bytes()[:8] == PNG_MAGIC
