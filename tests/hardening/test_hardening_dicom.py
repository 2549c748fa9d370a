"""Hardening (issue 6): broken DICOM in a study, through ``needlect calibrate`` in a subprocess.

A slice that cannot be used is dropped with a warning naming its file, and the gap it leaves
is reported; a series that cannot be trusted is refused with a message naming it.  With
``--json -`` the human summary goes to stderr, so the warnings are checked there too.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from pydicom import dcmread
from pydicom.dataset import Dataset

from needlect.errors import EXIT_INVALID_INPUT
from needlect.synth.study import WrittenStudy
from tests.helpers.hardening import Run, assert_fails, run_cli, scan_files
from tests.helpers.studies import copy_study

MR_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.4"


def _calibrate_json(root: Path, tmp_path: Path) -> tuple[Run, dict]:  # type: ignore[type-arg]
    run = run_cli("calibrate", root, "--out", tmp_path / "out", "--json", "-")
    assert "Traceback" not in run.stderr, run.stderr
    assert run.returncode == 0, run.stderr
    return run, json.loads(run.stdout)


def _middle_slice(root: Path) -> Path:
    return scan_files(root, "scan_01")[5]


def _edit_header(path: Path, edit: Callable[[Dataset], None]) -> None:
    ds = dcmread(path)
    edit(ds)
    ds.save_as(path)


def _assert_dropped_and_gap(run: Run, doc: dict, victim: Path) -> None:  # type: ignore[type-arg]
    warnings = doc["scans"][1]["warnings"]
    assert any(str(victim) in w for w in warnings), warnings
    assert any(w.startswith("gap of 5.00 mm") for w in warnings), warnings
    assert str(victim) in run.stderr
    assert "gap of 5.00 mm" in run.stderr
    # the other scans are untouched and the sweep is still fitted
    assert all(
        not any("gap" in w for w in s["warnings"]) for i, s in enumerate(doc["scans"]) if i != 1
    )
    assert doc["theta_r_deg"] is not None
    assert doc["scans"][1]["z_ct_mm"] is not None


def _truncate(p: Path) -> None:
    b = p.read_bytes()
    p.write_bytes(b[: len(b) - 5000])


def _truncate_in_header(p: Path) -> None:
    b = p.read_bytes()
    p.write_bytes(b[:600])


def _corrupt_header(p: Path) -> None:
    b = bytearray(p.read_bytes())
    b[132:400] = np.random.default_rng(0).bytes(268)
    p.write_bytes(bytes(b))


def _absurd_dimensions(p: Path) -> None:
    def edit(ds: Dataset) -> None:
        ds.Rows = 60000
        ds.Columns = 60000

    _edit_header(p, edit)


def _short_pixel_data(p: Path) -> None:
    def edit(ds: Dataset) -> None:
        ds.PixelData = ds.PixelData[: len(ds.PixelData) // 2]

    _edit_header(p, edit)


@pytest.mark.parametrize(
    "damage",
    [_truncate, _truncate_in_header, _corrupt_header, _absurd_dimensions, _short_pixel_data],
)
def test_damaged_slice_is_dropped_named_and_gap_reported(
    small_sweep: WrittenStudy, tmp_path: Path, damage: Callable[[Path], None]
) -> None:
    root = copy_study(small_sweep, tmp_path / "study")
    victim = _middle_slice(root)
    damage(victim)
    run, doc = _calibrate_json(root, tmp_path)
    _assert_dropped_and_gap(run, doc, victim)


def test_absurd_dimensions_refused_before_allocation(
    small_sweep: WrittenStudy, tmp_path: Path
) -> None:
    """Every slice claims 60000x60000: nothing is allocated, the scan matches no series and
    the message says why, naming the files."""
    root = copy_study(small_sweep, tmp_path / "study")
    files = scan_files(root, "scan_01")
    for f in files:
        _absurd_dimensions(f)
    run = run_cli("calibrate", root, "--out", tmp_path / "out")
    assert_fails(run, EXIT_INVALID_INPUT, "[[scan]] #2", "matches no CT series", "60000x60000")
    assert any(f.name in run.stderr for f in files)
    assert not (tmp_path / "out" / "calibration.json").exists()


def test_non_ct_modality(small_sweep: WrittenStudy, tmp_path: Path) -> None:
    root = copy_study(small_sweep, tmp_path / "study")
    for f in scan_files(root, "scan_01"):

        def edit(ds: Dataset) -> None:
            ds.SOPClassUID = MR_IMAGE_STORAGE
            ds.file_meta.MediaStorageSOPClassUID = MR_IMAGE_STORAGE
            ds.Modality = "MR"

        _edit_header(f, edit)
    run = run_cli("calibrate", root)
    assert_fails(run, EXIT_INVALID_INPUT, "[[scan]] #2", "scan_01", "not a CT image", "Modality MR")


def test_single_slice_series_is_refused(small_sweep: WrittenStudy, tmp_path: Path) -> None:
    root = copy_study(small_sweep, tmp_path / "study")
    files = scan_files(root, "scan_01")
    for f in files[:5] + files[6:]:
        f.unlink()
    run = run_cli("calibrate", root)
    assert_fails(run, EXIT_INVALID_INPUT, "[[scan]] #2", "single slice", str(files[5]))


def test_mixed_orientations_without_majority_refuse_the_series(
    small_sweep: WrittenStudy, tmp_path: Path
) -> None:
    root = copy_study(small_sweep, tmp_path / "study")
    for f in scan_files(root, "scan_01")[::2]:

        def edit(ds: Dataset) -> None:
            ds.ImageOrientationPatient = [0, 1, 0, 0, 0, -1]

        _edit_header(f, edit)
    run = run_cli("calibrate", root)
    assert_fails(run, EXIT_INVALID_INPUT, "mixed orientations", str(root / "scan_01"))


def test_minority_orientation_is_dropped_and_named(
    small_sweep: WrittenStudy, tmp_path: Path
) -> None:
    root = copy_study(small_sweep, tmp_path / "study")
    victim = scan_files(root, "scan_01")[0]

    def edit(ds: Dataset) -> None:
        ds.ImageOrientationPatient = [0, 1, 0, 0, 0, -1]

    _edit_header(victim, edit)
    run, doc = _calibrate_json(root, tmp_path)
    warnings = doc["scans"][1]["warnings"]
    assert any("orientation" in w and str(victim) in w for w in warnings), warnings
    assert str(victim) in run.stderr


def test_every_slice_unreadable_refuses_the_series(
    small_sweep: WrittenStudy, tmp_path: Path
) -> None:
    """Headers fine but no pixel data anywhere: the series is refused, files named."""
    root = copy_study(small_sweep, tmp_path / "study")
    files = scan_files(root, "scan_01")
    for f in files:
        _truncate(f)
    run = run_cli("calibrate", root, "--out", tmp_path / "out")
    assert_fails(run, EXIT_INVALID_INPUT, "no slice could be decoded", "truncated")
    assert any(str(f) in run.stderr for f in files)
    assert not (tmp_path / "out" / "calibration.json").exists()
