"""The benchmark scripts still run against the package as it is (their figures are theirs to
measure, not a test's): each is run on a small input, and what it prints is checked for its
tables, not for its numbers."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import pytest

ROOT = Path(__file__).resolve().parents[2]
STUDY = ROOT / "data" / "phantom_synth" / "study"


def _benchmark(name: str) -> ModuleType:
    spec = importlib.util.spec_from_file_location(
        f"bench_{name}", ROOT / "benchmarks" / f"{name}.py"
    )
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


def test_speed_stage_breakdown_runs(capsys: pytest.CaptureFixture[str]) -> None:
    _benchmark("speed").bench_stages(STUDY)
    out = capsys.readouterr().out
    assert "where the time goes (one calibration, 11 scans" in out
    for stage in ("index headers", "resolve manifest scans", "detect + measure needle", "fit"):
        assert stage in out
    assert "cProfile of load + detect" in out
