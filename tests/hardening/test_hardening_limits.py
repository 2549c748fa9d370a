"""Hardening: the limits of needlect.limits where input is read, and clearer answers.

Absurd geometry on one scan (a PixelSpacing of 10 m, a position of 1e15 mm) is refused with
the field and the limit named; a RescaleSlope of 1e300 on one slice drops that slice only, and
so does an ImageOrientationPatient of 1e300, without a numpy warning on stderr;
``--jobs`` beyond the machine is capped with a note; a scan whose files all lead out of the
study, or whose folder cannot be listed, says so.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path

import pytest
from pydicom import dcmread
from pydicom.dataset import Dataset

from needlect import limits
from needlect.errors import EXIT_INVALID_INPUT
from needlect.io import folder
from needlect.synth.study import WrittenStudy
from tests.helpers.hardening import assert_fails, assert_ok, run_cli, scan_files
from tests.helpers.studies import copy_study


def _edit(files: list[Path], edit: Callable[[Dataset], None]) -> None:
    for f in files:
        ds = dcmread(f)
        edit(ds)
        ds.save_as(f)


def _set(keyword: str, value: object) -> Callable[[Dataset], None]:
    return lambda ds: setattr(ds, keyword, value)


@pytest.mark.parametrize(
    ("keyword", "value", "named"),
    [
        ("PixelSpacing", ["10000", "10000"], "PixelSpacing"),
        ("ImagePositionPatient", ["0", "0", "1e15"], "ImagePositionPatient"),
    ],
)
def test_absurd_geometry_on_one_scan_is_refused(
    small_sweep: WrittenStudy, tmp_path: Path, keyword: str, value: object, named: str
) -> None:
    s = copy_study(small_sweep, tmp_path / "study")
    _edit(scan_files(s, "scan_02"), _set(keyword, value))
    run = run_cli("calibrate", s, "--out", tmp_path / "out")
    assert_fails(run, EXIT_INVALID_INPUT, "scan_02", named, "limit")


def test_huge_rescale_slope_drops_only_that_slice(
    small_sweep: WrittenStudy, tmp_path: Path
) -> None:
    s = copy_study(small_sweep, tmp_path / "study")
    victim = scan_files(s, "scan_01")[4]
    _edit([victim], _set("RescaleSlope", "1e300"))
    run = run_cli("calibrate", s, "--out", tmp_path / "out")
    assert_ok(run)
    assert "RescaleSlope" in run.stdout and victim.name in run.stdout


@pytest.mark.parametrize("value", ["1e300", "-1e308"])
def test_orientation_overflowing_its_norm_is_skipped_without_a_numpy_warning(
    small_sweep: WrittenStudy, tmp_path: Path, value: str
) -> None:
    """An ImageOrientationPatient component whose square overflows a float is refused from its
    size, before any norm is taken: stderr names the field, never a raw numpy RuntimeWarning
    (run_cli shows every warning)."""
    s = copy_study(small_sweep, tmp_path / "study")
    victim = scan_files(s, "scan_01")[4]
    _edit([victim], _set("ImageOrientationPatient", ["1", "0", "0", "0", value, "0"]))
    run = run_cli("calibrate", s, "--out", tmp_path / "out")
    assert_ok(run)
    assert "RuntimeWarning" not in run.stderr, run.stderr
    assert "Warning:" not in run.stderr, run.stderr
    assert "ImageOrientationPatient" in run.stdout and victim.name in run.stdout


def test_jobs_beyond_the_machine_are_capped(small_sweep: WrittenStudy, tmp_path: Path) -> None:
    run = run_cli("calibrate", small_sweep.root, "--out", tmp_path / "out", "--jobs", "100000")
    assert_ok(run)
    assert "--jobs 100000: capped at" in run.stderr


def test_scan_of_links_out_of_the_study_says_so(small_sweep: WrittenStudy, tmp_path: Path) -> None:
    s = copy_study(small_sweep, tmp_path / "study")
    elsewhere = tmp_path / "elsewhere"
    (s / "scan_03").rename(elsewhere)
    (s / "scan_03").mkdir()
    for f in sorted(elsewhere.iterdir()):
        (s / "scan_03" / f.name).symlink_to(f)
    run = run_cli("calibrate", s, "--out", tmp_path / "out")
    assert_fails(run, EXIT_INVALID_INPUT, "scan_03", "symbolic link leading out")


def test_unreadable_scan_folder_is_named(
    small_sweep: WrittenStudy, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """(As root no permission stops a read, so the listing's failure is simulated.)"""
    s = copy_study(small_sweep, tmp_path / "study")
    real_scandir = os.scandir
    blocked = str(s / "scan_04")

    def scandir(path: str) -> object:
        if str(path) == blocked:
            raise PermissionError(13, "Permission denied", path)
        return real_scandir(path)

    monkeypatch.setattr(folder.os, "scandir", scandir)
    index = folder.index_folder(s)
    (skip,) = [k for k in index.skipped if k.file == blocked]
    assert "folder cannot be read" in skip.reason and "Permission denied" in skip.reason


def test_limits_are_where_the_docs_say() -> None:
    doc = (Path(__file__).parents[2] / "docs" / "hardening.md").read_text(encoding="utf-8")
    names = [n for n in dir(limits) if n.isupper()]
    assert len(names) > 10
    missing = [n for n in names if n not in doc]
    assert missing == [], f"limits not listed in docs/hardening.md: {missing}"
