"""Manifest problems as the command line reports them: a sweep no fit can come from is refused
before anything is measured, every problem of a manifest is said in one run, and a scan that
names no series is told the series there are."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

import needlect.app.pipeline
from needlect.app.cli import main
from needlect.errors import EXIT_INVALID_INPUT
from needlect.synth.study import WrittenStudy
from tests.helpers.studies import copy_study


def _nothing_measured(monkeypatch: pytest.MonkeyPatch) -> None:
    def measure(*args: object, **kw: object) -> None:
        raise AssertionError("a scan was measured")

    monkeypatch.setattr(needlect.app.pipeline, "measure_study", measure)


def _scans(root: Path) -> tuple[str, list[str]]:
    head, *scans = (root / "study.toml").read_text(encoding="utf-8").split("[[scan]]")
    return head, scans


def test_two_scans_are_refused_before_anything_is_measured(
    small_sweep: WrittenStudy,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    root = copy_study(small_sweep, tmp_path / "study")
    head, scans = _scans(root)
    (root / "study.toml").write_text(head + "[[scan]]" + "[[scan]]".join(scans[:2]))
    _nothing_measured(monkeypatch)
    assert main(["calibrate", str(root), "--out", str(tmp_path / "out")]) == EXIT_INVALID_INPUT
    err = capsys.readouterr().err
    assert "an offset-sweep needs at least 3 [[scan]] entries" in err and "got 2" in err
    assert err.count("error:") == 1
    assert not (tmp_path / "out" / "calibration.json").exists()


def test_every_manifest_problem_is_said_at_once(
    small_sweep: WrittenStudy,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """All y_W equal and a scan naming series 99: one run says both, and lists the series
    that exist (their numbers and descriptions)."""
    root = copy_study(small_sweep, tmp_path / "study")
    text = re.sub(r"y_w_mm = [0-9.]+", "y_w_mm = 10.0", (root / "study.toml").read_text())
    text = text.replace('path = "scan_02"', "series_number = 99", 1)
    (root / "study.toml").write_text(text)
    _nothing_measured(monkeypatch)
    assert main(["calibrate", str(root), "--out", str(tmp_path / "out")]) == EXIT_INVALID_INPUT
    err = capsys.readouterr().err
    assert f"{root / 'study.toml'}: 2 problems:\n" in err, err
    assert "\n  every [[scan]] has y_w_mm = 10" in err
    assert re.search(r"\n  \[\[scan\]\] #3, line \d+: series_number = 99 matches no CT", err)
    names = ", ".join(f"#{k + 1} 'needlect offset-sweep scan_{k:02d}'" for k in range(5))
    assert f"the study's series: {names}\n" in err, err


def test_every_parse_error_is_said_at_once(
    small_sweep: WrittenStudy, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    root = copy_study(small_sweep, tmp_path / "study")
    head, scans = _scans(root)
    scans[0] = scans[0].replace("y_w_mm", "y_wmm")
    scans[3] = scans[3].replace("y_w_mm = 150.0", 'y_w_mm = "150"')
    (root / "study.toml").write_text(head + "[[scan]]" + "[[scan]]".join(scans))
    assert main(["calibrate", str(root)]) == EXIT_INVALID_INPUT
    err = capsys.readouterr().err
    assert ": 2 problems:\n" in err
    assert "[[scan]] #1: y_wmm: unknown key" in err, err
    assert "[[scan]] #4: y_w_mm: must be a number" in err, err
