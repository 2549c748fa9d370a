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


def _refused(
    root: Path, out: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> str:
    """``needlect calibrate root --out out``, which must refuse the study as invalid input
    before anything is measured; what it said on stderr."""
    _nothing_measured(monkeypatch)
    assert main(["calibrate", str(root), "--out", str(out)]) == EXIT_INVALID_INPUT
    return capsys.readouterr().err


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
    err = _refused(root, tmp_path / "out", monkeypatch, capsys)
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
    err = _refused(root, tmp_path / "out", monkeypatch, capsys)
    assert f"{root / 'study.toml'}: 2 problems:\n" in err, err
    assert "\n  every [[scan]] has y_w_mm = 10" in err
    assert re.search(r"\n  \[\[scan\]\] #3, line \d+: series_number = 99 matches no CT", err)
    names = ", ".join(f"#{k + 1} 'needlect offset-sweep scan_{k:02d}'" for k in range(5))
    assert f"the study's series: {names}\n" in err, err


def test_equal_y_w_is_said_beside_a_scan_whose_y_w_is_bad(
    small_sweep: WrittenStudy,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Every other scan at one y_W and one scan's y_W not a number: one run says both."""
    root = copy_study(small_sweep, tmp_path / "study")
    text = re.sub(r"y_w_mm = [0-9.]+", "y_w_mm = 10.0", (root / "study.toml").read_text())
    text = text.replace("y_w_mm = 10.0", 'y_w_mm = "ten"', 1)
    (root / "study.toml").write_text(text)
    err = _refused(root, tmp_path / "out", monkeypatch, capsys)
    assert f"{root / 'study.toml'}: 2 problems:\n" in err, err
    assert "every [[scan]] that gives it (4 of 5) has y_w_mm = 10" in err
    assert re.search(r"\[\[scan\]\] #1, line \d+: y_w_mm: must be a number", err), err


def test_a_series_number_that_matches_none_lists_the_series_not_the_scouts(
    small_sweep: WrittenStudy, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A scout in every scan's folder is no series a number could have meant: the message
    lists the series that exist, and no scout."""
    from needlect.synth.dicom_writer import write_scout

    root = copy_study(small_sweep, tmp_path / "study")
    for folder in sorted(p for p in root.iterdir() if p.is_dir()):
        write_scout(folder, next(f for f in sorted(folder.iterdir()) if f.is_file()))
    text = (root / "study.toml").read_text().replace('path = "scan_02"', "series_number = 99", 1)
    (root / "study.toml").write_text(text)
    assert main(["calibrate", str(root), "--out", str(tmp_path / "out")]) == EXIT_INVALID_INPUT
    err = capsys.readouterr().err
    assert "series_number = 99 matches no CT series in the study; the study's series: #1" in err
    assert "localizer" not in err, err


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
    assert "\n  [[scan]] #1, line 7: y_wmm: unknown key y_wmm (did you mean y_w_mm? " in err, err
    assert "\n  [[scan]] #4, line 22: y_w_mm: must be a number, got str '150'\n" in err, err


#: a manifest of the small sweep's five scans with a problem in each, on known lines
BROKEN = """\
kind = "offset-sweep"

[[scan]]
path = "scan_00"
y_w_mm = "zero"
colour = "red"

[[scan]]
series_number = 99
y_w_mm = 50.0

[[scan]]
path = "scan_99"
y_w_mm = 100.0

[[scan]]
path = "empty"
y_w_mm = 150.0

[[scan]]
path = "scan_04"
y_w_mm = 200.0
ideal_direction_ct = [0.0, 2.0, 0.0]
"""


def test_every_field_and_every_match_is_said_in_one_run(
    small_sweep: WrittenStudy,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A scan's every bad field, and the scans that name a series there is not, in one run:
    each problem on a line of its own, placed as ``[[scan]] #K, line N:``; exit 2 and
    nothing measured or written."""
    root = copy_study(small_sweep, tmp_path / "study")
    (root / "study.toml").write_text(BROKEN, encoding="utf-8")
    (root / "empty").mkdir()
    err = _refused(root, tmp_path / "out", monkeypatch, capsys)
    series = ", ".join(f"#{k + 1} 'needlect offset-sweep scan_{k:02d}'" for k in range(5))
    keys = "commanded_d_mm, ideal_direction_ct, label, path, phi_a_deg, phi_b_deg, "
    keys += "series_number, series_uid, x_w_mm, y_w_mm, z_w_mm"
    assert err == (
        f"needlect calibrate: error: {root / 'study.toml'}: 6 problems:\n"
        "  [[scan]] #1, line 5: y_w_mm: must be a number, got str 'zero'\n"
        f"  [[scan]] #1, line 6: colour: unknown key colour (allowed: {keys})\n"
        "  [[scan]] #2, line 8: series_number = 99 matches no CT series in the study; "
        f"the study's series: {series}\n"
        f"  [[scan]] #3, line 13: path: 'scan_99' does not exist under {root}\n"
        "  [[scan]] #4, line 16: path = 'empty' matches no CT series in the study\n"
        "  [[scan]] #5, line 23: ideal_direction_ct: must be a unit vector (its length is 2)\n"
    )
    assert not (tmp_path / "out").exists()
    # inspect says the same (and lists nothing)
    assert main(["inspect", str(root)]) == EXIT_INVALID_INPUT
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.startswith(f"needlect inspect: error: {root / 'study.toml'}: 6 problems:")
    assert "  [[scan]] #2, line 8: series_number = 99 matches no CT series" in captured.err


def test_a_misspelt_key_is_told_once_with_the_key_meant(
    small_sweep: WrittenStudy, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``y_wmm`` for ``y_w_mm``: the unknown key names the one meant, and the missing y_w_mm
    is not told again; a sweep of too few scans is told with it."""
    root = copy_study(small_sweep, tmp_path / "study")
    head, scans = _scans(root)
    scans[0] = scans[0].replace("y_w_mm", "y_wmm")
    (root / "study.toml").write_text(head + "[[scan]]" + "[[scan]]".join(scans[:2]))
    assert main(["calibrate", str(root), "--out", str(tmp_path / "out")]) == EXIT_INVALID_INPUT
    err = capsys.readouterr().err
    assert err.startswith(f"needlect calibrate: error: {root / 'study.toml'}: 2 problems:\n")
    assert "\n  an offset-sweep needs at least 3 [[scan]] entries" in err
    assert (
        "\n  [[scan]] #1, line 7: y_wmm: unknown key y_wmm (did you mean y_w_mm? allowed: " in err
    )
    assert "is required" not in err


def test_the_readmes_manifest_problems_are_what_calibrate_says(
    small_sweep: WrittenStudy,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The README's example of a manifest's problems, from the small sweep with scan 1's y_W
    mistyped and scan 3 naming series 99 (a line ending in '...' is the start of the line)."""
    readme = (Path(__file__).parents[3] / "README.md").read_text(encoding="utf-8")
    start = readme.index("```text\nneedlect calibrate: error: sweep/study.toml: ")
    shown = readme[start:].split("\n```", 1)[0].splitlines()[1:]
    root = copy_study(small_sweep, tmp_path / "sweep")
    text = (root / "study.toml").read_text(encoding="utf-8")
    text = text.replace("y_w_mm = 0.0", 'y_w_mm = "forty"', 1)
    (root / "study.toml").write_text(text.replace('path = "scan_02"', "series_number = 99", 1))
    monkeypatch.chdir(tmp_path)
    _nothing_measured(monkeypatch)
    assert main(["calibrate", "sweep"]) == EXIT_INVALID_INPUT
    said = capsys.readouterr().err.splitlines()
    assert len(said) == len(shown), said
    for line, example in zip(said, shown, strict=True):
        if example.endswith(", ..."):
            assert line.startswith(example.removesuffix(" ...")), (line, example)
        else:
            assert line == example
