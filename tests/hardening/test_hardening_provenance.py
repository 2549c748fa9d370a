"""Provenance (issue 6): every calibration result can be audited and re-checked.

The recorded hashes are checked against hashes computed here (hashlib on the bytes), and
``needlect calibrate --check`` is run in a subprocess on untouched, tampered and moved studies.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path
from typing import Any

import pytest
import xxhash

from needlect import __version__
from needlect.errors import EXIT_INVALID_INPUT, EXIT_NOT_REPRODUCED
from needlect.synth.study import WrittenStudy
from tests.helpers.hardening import assert_fails, assert_ok, run_cli
from tests.helpers.studies import copy_study


@pytest.fixture(scope="module")
def calibrated(small_sweep: WrittenStudy, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A copy of the small sweep, calibrated once with --method paper --exclude-outliers."""
    base = tmp_path_factory.mktemp("calibrated")
    root = copy_study(small_sweep, base / "study")
    out = base / "out"
    assert_ok(run_cli("calibrate", root, "--out", out, "--method", "paper", "--exclude-outliers"))
    return base


def _fresh(calibrated: Path, tmp_path: Path) -> tuple[Path, Path]:
    root = copy_study(calibrated / "study", tmp_path / "study")
    result = tmp_path / "calibration.json"
    doc = json.loads((calibrated / "out" / "calibration.json").read_text())
    doc["provenance"]["options"]["study_root"] = str(root.resolve())
    result.write_text(json.dumps(doc))
    return root, result


def _doc(path: Path) -> dict[str, Any]:
    d = json.loads(path.read_text())
    assert isinstance(d, dict)
    return d


def test_the_paper_method_leaves_every_axis_where_the_scan_put_it(calibrated: Path) -> None:
    """The paper's slice rule is fitted without the slice-phase correction, so no scan's axis
    is moved after the sweep: ``tip_fit_mm`` and ``root_fit_mm`` are null."""
    doc = _doc(calibrated / "out" / "calibration.json")
    assert doc["slice_phase_correction"]["applied"] is False
    assert doc["scans"] and all(s["tip_mm"] is not None for s in doc["scans"])
    assert all(s["tip_fit_mm"] is None and s["root_fit_mm"] is None for s in doc["scans"])


def test_result_records_version_command_options_and_hashes(calibrated: Path) -> None:
    root, out = calibrated / "study", calibrated / "out"
    prov = _doc(out / "calibration.json")["provenance"]
    assert prov["needlect_version"] == __version__
    assert prov["command"] == [
        "needlect", "calibrate", str(root), "--out", str(out), "--method", "paper",
        "--exclude-outliers",
    ]  # fmt: skip
    assert prov["options"]["method"] == "paper"
    assert prov["options"]["exclude_outliers"] is True
    assert prov["options"]["study_root"] == str(root.resolve())
    manifest = root / "study.toml"
    assert prov["manifest_sha256"] == hashlib.sha256(manifest.read_bytes()).hexdigest()
    dicom = {
        p.relative_to(root).as_posix(): xxhash.xxh3_128_hexdigest(p.read_bytes())
        for p in root.rglob("*")
        if p.is_file() and p.parent != root
    }
    assert len(dicom) == 50
    assert prov["input_xxh3_128"] == dicom


def test_check_reproduces_an_untouched_study(calibrated: Path) -> None:
    run = run_cli("calibrate", "--check", calibrated / "out" / "calibration.json")
    assert_ok(run)
    assert "REPRODUCES" in run.stdout and "input files checked: 50" in run.stdout


def test_check_a_moved_study_given_as_study_dir(calibrated: Path, tmp_path: Path) -> None:
    moved = shutil.copytree(calibrated / "study", tmp_path / "elsewhere")
    run = run_cli("calibrate", moved, "--check", calibrated / "out" / "calibration.json")
    assert_ok(run)
    assert str(moved) in run.stdout


def test_check_detects_a_changed_input_file(calibrated: Path, tmp_path: Path) -> None:
    root, result = _fresh(calibrated, tmp_path)
    victim = sorted((root / "scan_02").iterdir())[3]
    data = bytearray(victim.read_bytes())
    data[-1000] ^= 0x01  # one pixel, one bit
    victim.write_bytes(bytes(data))
    run = run_cli("calibrate", "--check", result)
    assert_fails(run, EXIT_NOT_REPRODUCED, "1 input file(s) changed", f"scan_02/{victim.name}")
    assert "DOES NOT REPRODUCE" in run.stdout


def test_check_of_a_result_that_recorded_sha256_digests(calibrated: Path, tmp_path: Path) -> None:
    """Results written before the inputs were hashed with XXH3-128 hold SHA-256 digests
    (``input_sha256``): they are still checked, with SHA-256."""
    root, result = _fresh(calibrated, tmp_path)
    doc = _doc(result)
    recorded = doc["provenance"].pop("input_xxh3_128")
    doc["provenance"]["input_sha256"] = {
        rel: hashlib.sha256((root / rel).read_bytes()).hexdigest() for rel in recorded
    }
    result.write_text(json.dumps(doc))
    assert_ok(run_cli("calibrate", "--check", result))
    victim = root / sorted(recorded)[7]
    victim.write_bytes(victim.read_bytes()[:-2] + b"\x00\x01")
    run = run_cli("calibrate", "--check", result)
    assert_fails(run, EXIT_NOT_REPRODUCED, "1 input file(s) changed", victim.name)


def test_check_detects_a_missing_input_file(calibrated: Path, tmp_path: Path) -> None:
    root, result = _fresh(calibrated, tmp_path)
    victim = sorted((root / "scan_03").iterdir())[0]
    victim.unlink()
    run = run_cli("calibrate", "--check", result)
    assert_fails(run, EXIT_NOT_REPRODUCED, "missing", f"scan_03/{victim.name}")


def test_check_detects_a_changed_manifest(calibrated: Path, tmp_path: Path) -> None:
    root, result = _fresh(calibrated, tmp_path)
    manifest = root / "study.toml"
    manifest.write_text(manifest.read_text() + "\n# edited later\n")
    run = run_cli("calibrate", "--check", result)
    assert_fails(run, EXIT_NOT_REPRODUCED, "study.toml", "manifest changed")


@pytest.mark.parametrize(
    ("edit", "named"),
    [
        (lambda d: d.__setitem__("theta_r_deg", d["theta_r_deg"] + 1e-4), "θ_r"),
        (
            lambda d: d["scans"][1].__setitem__(
                "z_ct_slice_mm", d["scans"][1]["z_ct_slice_mm"] + 1e-4
            ),
            "scan 2: z_ct_slice_mm",
        ),
        (
            lambda d: d["provenance"]["options"].__setitem__("method", "subslice"),
            "θ_r",
        ),
        (lambda d: d["scans"].pop(), "scans: recorded 4"),
    ],
)
def test_check_detects_a_different_result(
    calibrated: Path, tmp_path: Path, edit: Any, named: str
) -> None:
    """A recorded number that the re-run does not give back (or other recorded options)."""
    _, result = _fresh(calibrated, tmp_path)
    doc = _doc(result)
    edit(doc)
    result.write_text(json.dumps(doc))
    assert_fails(run_cli("calibrate", "--check", result), EXIT_NOT_REPRODUCED, named)


def test_check_of_a_bad_result_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text('{"kind": "offset-sweep",\n "scans": [}\n')
    assert_fails(
        run_cli("calibrate", "--check", bad), EXIT_INVALID_INPUT, str(bad), "line 2", "column"
    )
    missing = tmp_path / "missing.json"
    assert_fails(run_cli("calibrate", "--check", missing), EXIT_INVALID_INPUT, str(missing))
    other = tmp_path / "other.json"
    other.write_text('{"kind": "position-check"}')
    assert_fails(
        run_cli("calibrate", "--check", other), EXIT_INVALID_INPUT, "not a needlect calibration"
    )


def test_calibrate_without_study_or_check(tmp_path: Path) -> None:
    assert_fails(run_cli("calibrate"), EXIT_INVALID_INPUT, "STUDY_DIR")
