"""Security (issue 6): inputs are untrusted.

Static checks over the package source (AST, not grep, so comments and docstrings do not count):
no pickle/marshal/shelve, no eval/exec/compile, ``numpy.load`` only with ``allow_pickle=False``,
no ``shell=True``, and the Rerun viewer bound to 127.0.0.1.  Behavioural checks: a ``.npz``
holding a pickled object array is refused, and the loader's per-file limit is checked from the
header before pixel data is read.
"""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

import needlect
from needlect import limits
from needlect.errors import InvalidInputError
from needlect.io.folder import index_folder
from needlect.io.npz import load_npz

PACKAGE = Path(needlect.__file__).parent
SOURCES = sorted(PACKAGE.rglob("*.py"))
FORBIDDEN_MODULES = {"pickle", "cPickle", "marshal", "shelve", "dill", "cloudpickle", "joblib"}
FORBIDDEN_CALLS = {"eval", "exec", "compile", "__import__"}


def _trees() -> list[tuple[Path, ast.AST]]:
    return [(p, ast.parse(p.read_text(encoding="utf-8"), str(p))) for p in SOURCES]


def test_sources_found() -> None:
    assert len(SOURCES) > 20 and PACKAGE / "io" / "headers.py" in SOURCES


def test_no_pickle_like_modules() -> None:
    bad = []
    for path, tree in _trees():
        for node in ast.walk(tree):
            names: list[str] = []
            if isinstance(node, ast.Import):
                names = [a.name.split(".")[0] for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.module:
                names = [node.module.split(".")[0]]
            bad += [f"{path.name}:{node.lineno} {n}" for n in names if n in FORBIDDEN_MODULES]
    assert bad == []


def test_no_eval_exec_or_shell() -> None:
    bad = []
    for path, tree in _trees():
        for node in ast.walk(tree):
            if not isinstance(node, ast.Call):
                continue
            f = node.func
            name = (
                f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else ""
            )
            if name in FORBIDDEN_CALLS and not isinstance(f, ast.Attribute):
                bad.append(f"{path.name}:{node.lineno} {name}()")
            for kw in node.keywords:
                if kw.arg == "shell" and not (
                    isinstance(kw.value, ast.Constant) and kw.value.value is False
                ):
                    bad.append(f"{path.name}:{node.lineno} shell=")
    assert bad == []


def test_numpy_load_never_allows_pickle() -> None:
    calls = []
    for path, tree in _trees():
        for node in ast.walk(tree):
            if (
                isinstance(node, ast.Call)
                and isinstance(node.func, ast.Attribute)
                and node.func.attr == "load"
                and isinstance(node.func.value, ast.Name)
                and node.func.value.id in {"np", "numpy"}
            ):
                kws = {kw.arg: kw.value for kw in node.keywords}
                ok = isinstance(kws.get("allow_pickle"), ast.Constant) and (
                    kws["allow_pickle"].value is False  # type: ignore[attr-defined]
                )
                calls.append((f"{path.name}:{node.lineno}", ok))
    assert calls, "expected the .npz loader to call np.load"
    assert all(ok for _, ok in calls), calls


def test_rerun_viewer_binds_to_localhost() -> None:
    from needlect.outputs.review.viewer import viewer_command

    argv = viewer_command(9876)
    assert argv[argv.index("--bind") + 1] == "127.0.0.1"
    sources = sorted((PACKAGE / "outputs" / "review").glob("*.py"))
    assert sources
    for path in sources:
        source = path.read_text()
        assert "0.0.0.0" not in source, path
        assert "rr.spawn(" not in source and "rerun.spawn(" not in source, path  # all interfaces


def test_pickled_npz_is_refused(tmp_path: Path) -> None:
    f = tmp_path / "evil.npz"
    np.savez(f, hu=np.array([{"a": 1}], dtype=object))
    with pytest.raises(InvalidInputError) as exc:
        load_npz(f)
    assert str(f) in str(exc.value)


def test_header_limit_is_checked_before_pixels_are_read(tmp_path: Path) -> None:
    """A header claiming 60000x60000 is skipped while indexing (headers only); the file holds
    no more than a normal slice, so nothing big is ever read or allocated."""
    from pydicom import dcmread

    from needlect.synth.dicom_writer import write_ct_series
    from tests.helpers.dicom_factory import truth_volume

    files = write_ct_series(truth_volume(n=2), tmp_path / "s")
    ds = dcmread(files[0])
    ds.Rows = ds.Columns = 60000
    ds.save_as(files[0])
    index = index_folder(tmp_path / "s")
    [skip] = [s for s in index.skipped if s.file == str(files[0])]
    assert "60000x60000" in skip.reason and "limit" in skip.reason
    assert limits.MAX_PIXEL_BYTES_PER_FILE < 60000 * 60000 * 2
