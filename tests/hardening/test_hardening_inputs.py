"""Hardening (issue 6): bad folders and bad manifests, through the CLI in a subprocess.

Every case checks the exit code, that stderr names the culprit (file, line, key, value) and
that no traceback escapes.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from needlect.errors import EXIT_INVALID_INPUT
from needlect.synth.study import WrittenStudy
from tests.helpers.hardening import assert_fails, run_cli
from tests.helpers.studies import copy_study


def _study_with(small_sweep: WrittenStudy, tmp_path: Path, edit: object) -> Path:
    root = copy_study(small_sweep, tmp_path / "study")
    manifest = root / "study.toml"
    manifest.write_text(edit(manifest.read_text()), encoding="utf-8")  # type: ignore[operator]
    return root


def test_missing_folder(tmp_path: Path) -> None:
    missing = tmp_path / "no_such_study"
    run = run_cli("calibrate", missing)
    assert_fails(run, EXIT_INVALID_INPUT, str(missing), "no such folder")


def test_not_a_folder(tmp_path: Path) -> None:
    f = tmp_path / "file.txt"
    f.write_text("x")
    assert_fails(run_cli("calibrate", f), EXIT_INVALID_INPUT, str(f), "not a folder")


def test_empty_folder(tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    assert_fails(run_cli("calibrate", empty), EXIT_INVALID_INPUT, str(empty), "study.toml")
    assert_fails(run_cli("inspect", empty), EXIT_INVALID_INPUT, str(empty), "empty")


def test_no_manifest(small_sweep: WrittenStudy, tmp_path: Path) -> None:
    root = copy_study(small_sweep, tmp_path / "study")
    (root / "study.toml").unlink()
    assert_fails(run_cli("calibrate", root), EXIT_INVALID_INPUT, str(root), "no study.toml")


def test_manifest_not_utf8(small_sweep: WrittenStudy, tmp_path: Path) -> None:
    root = copy_study(small_sweep, tmp_path / "study")
    (root / "study.toml").write_bytes(b'kind = "offset-sweep"\ndescription = "\xff\xfe"\n')
    assert_fails(run_cli("calibrate", root), EXIT_INVALID_INPUT, "study.toml", "UTF-8")


def test_malformed_toml_names_line_and_column(small_sweep: WrittenStudy, tmp_path: Path) -> None:
    root = _study_with(small_sweep, tmp_path, lambda t: t.replace("y_w_mm = 50.0", "y_w_mm 50.0"))
    line = 1 + next(
        i for i, s in enumerate((root / "study.toml").read_text().splitlines()) if "y_w_mm 50" in s
    )
    run = run_cli("calibrate", root)
    assert_fails(run, EXIT_INVALID_INPUT, "study.toml", "malformed TOML", f"line {line}", "column")


def test_unknown_key_is_named(small_sweep: WrittenStudy, tmp_path: Path) -> None:
    root = _study_with(small_sweep, tmp_path, lambda t: t.replace("y_w_mm = 50.0", "y_wmm = 50.0"))
    run = run_cli("calibrate", root)
    assert_fails(run, EXIT_INVALID_INPUT, "study.toml", "[[scan]] #2", "unknown key y_wmm")


def test_unknown_top_level_key_is_named(small_sweep: WrittenStudy, tmp_path: Path) -> None:
    root = _study_with(small_sweep, tmp_path, lambda t: "thetar = 3\n" + t)
    run = run_cli("calibrate", root)
    assert_fails(run, EXIT_INVALID_INPUT, "study.toml", "line 1", "thetar")


def test_wrong_type_names_key_and_value(small_sweep: WrittenStudy, tmp_path: Path) -> None:
    root = _study_with(
        small_sweep, tmp_path, lambda t: t.replace("y_w_mm = 50.0", 'y_w_mm = "forty"')
    )
    run = run_cli("calibrate", root)
    assert_fails(run, EXIT_INVALID_INPUT, "[[scan]] #2", "y_w_mm", "must be a number", "forty")


@pytest.mark.parametrize("value", ["nan", "inf", "-inf", "+nan"])
def test_non_finite_number(small_sweep: WrittenStudy, tmp_path: Path, value: str) -> None:
    root = _study_with(
        small_sweep, tmp_path, lambda t: t.replace("y_w_mm = 50.0", f"y_w_mm = {value}")
    )
    run = run_cli("calibrate", root)
    assert_fails(run, EXIT_INVALID_INPUT, "[[scan]] #2", "y_w_mm", "finite")


def test_non_finite_vector_component(small_sweep: WrittenStudy, tmp_path: Path) -> None:
    root = _study_with(
        small_sweep,
        tmp_path,
        lambda t: t.replace(
            "ideal_direction_ct = [0.0, 1.0, 0.0]", "ideal_direction_ct = [nan, 1, 0]", 1
        ),
    )
    assert_fails(
        run_cli("calibrate", root), EXIT_INVALID_INPUT, "[[scan]] #1", "ideal_direction_ct"
    )


def test_duplicate_scans(small_sweep: WrittenStudy, tmp_path: Path) -> None:
    root = _study_with(
        small_sweep, tmp_path, lambda t: t.replace('path = "scan_01"', 'path = "scan_00"')
    )
    run = run_cli("calibrate", root)
    assert_fails(run, EXIT_INVALID_INPUT, "[[scan]] #2", "duplicate scan", "[[scan]] #1")


def test_two_scans_naming_one_series_differently(small_sweep: WrittenStudy, tmp_path: Path) -> None:
    """Not a textual duplicate: a path and a series_number that resolve to the same series."""
    root = _study_with(
        small_sweep, tmp_path, lambda t: t.replace('path = "scan_01"', "series_number = 1")
    )
    run = run_cli("calibrate", root)
    assert_fails(run, EXIT_INVALID_INPUT, "[[scan]] #2", "same series", "[[scan]] #1")


def test_scan_matching_no_series(small_sweep: WrittenStudy, tmp_path: Path) -> None:
    root = _study_with(
        small_sweep, tmp_path, lambda t: t.replace('path = "scan_01"', 'series_uid = "1.2.3.4"')
    )
    run = run_cli("calibrate", root)
    assert_fails(run, EXIT_INVALID_INPUT, "[[scan]] #2", "1.2.3.4", "matches no CT series")


def test_scan_matching_several_series(small_sweep: WrittenStudy, tmp_path: Path) -> None:
    root = _study_with(small_sweep, tmp_path, lambda t: t.replace('path = "scan_01"', 'path = "."'))
    run = run_cli("calibrate", root)
    assert_fails(run, EXIT_INVALID_INPUT, "[[scan]] #2", "matches 5 series", "series_uid")


def test_path_missing(small_sweep: WrittenStudy, tmp_path: Path) -> None:
    root = _study_with(
        small_sweep, tmp_path, lambda t: t.replace('path = "scan_01"', 'path = "scan_99"')
    )
    run = run_cli("calibrate", root)
    assert_fails(run, EXIT_INVALID_INPUT, "[[scan]] #2", "scan_99", "does not exist")


@pytest.mark.parametrize(
    ("path", "why"),
    [("../other", "leaves the study"), ("/etc", "absolute"), ("scan_01/../../x", "leaves")],
)
def test_path_outside_the_study(
    small_sweep: WrittenStudy, tmp_path: Path, path: str, why: str
) -> None:
    root = _study_with(
        small_sweep, tmp_path, lambda t: t.replace('path = "scan_01"', f'path = "{path}"')
    )
    run = run_cli("calibrate", root)
    assert_fails(run, EXIT_INVALID_INPUT, "[[scan]] #2", "path", path, why)


def test_path_through_a_symlink_leaving_the_study(
    small_sweep: WrittenStudy, tmp_path: Path
) -> None:
    root = copy_study(small_sweep, tmp_path / "study")
    outside = tmp_path / "outside"
    (root / "scan_01").rename(outside)
    (root / "scan_01").symlink_to(outside, target_is_directory=True)
    run = run_cli("calibrate", root)
    assert_fails(run, EXIT_INVALID_INPUT, "[[scan]] #2", "scan_01", "outside the study")


def test_symlinked_file_leaving_the_study_is_not_read(
    small_sweep: WrittenStudy, tmp_path: Path
) -> None:
    """A slice file that is a symlink out of the study is skipped (and named), never read."""
    root = copy_study(small_sweep, tmp_path / "study")
    victim = sorted((root / "scan_01").iterdir())[0]
    outside = tmp_path / "outside.dcm"
    victim.rename(outside)
    victim.symlink_to(outside)
    run = run_cli("inspect", root, "--json", "-")
    assert run.returncode == 0, run.stderr
    assert re.search(
        rf'"{re.escape(str(victim))}",\s*"reason": "symbolic link leading out', run.stdout
    )


def test_symlink_inside_the_study_is_fine(small_sweep: WrittenStudy, tmp_path: Path) -> None:
    root = copy_study(small_sweep, tmp_path / "study")
    (root / "inner").mkdir()
    (root / "scan_01").rename(root / "inner" / "scan_01")
    (root / "scan_01").symlink_to(Path("inner") / "scan_01", target_is_directory=True)
    run = run_cli("inspect", root)
    assert run.returncode == 0, run.stderr
    assert "ERROR" not in run.stdout


def test_manifest_kind_missing(small_sweep: WrittenStudy, tmp_path: Path) -> None:
    root = _study_with(small_sweep, tmp_path, lambda t: t.replace('kind = "offset-sweep"', ""))
    assert_fails(run_cli("calibrate", root), EXIT_INVALID_INPUT, "study.toml", "kind")


def test_manifest_scan_not_a_table(small_sweep: WrittenStudy, tmp_path: Path) -> None:
    root = copy_study(small_sweep, tmp_path / "study")
    (root / "study.toml").write_text('kind = "offset-sweep"\nscan = [1, 2, 3]\n')
    assert_fails(run_cli("calibrate", root), EXIT_INVALID_INPUT, "study.toml", "[[scan]] #1")
