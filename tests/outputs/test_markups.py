"""The 3D Slicer markups needlect writes beside a calibration or a verification
(needlect.outputs.markups, docs/slicer.md): valid by Slicer's own schema (vendored in
tests/data/slicer/), and true to the result they are drawn from."""

from __future__ import annotations

import copy
import json
import shutil
from dataclasses import replace
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest

from needlect.app.cli import main
from needlect.app.pipeline import calibrate_study
from needlect.frames import scanner_from_patient
from needlect.outputs.markups import markups_document
from needlect.synth.study import WrittenStudy
from tests.helpers.markups import SCHEMA_PATH, problems

SMALL = ["--rows", "128", "--cols", "128", "--pixel-mm", "0.8", "--noise-hu", "20"]


def _read(path: Path) -> Any:
    return json.loads(path.read_text(encoding="utf-8"))


@pytest.fixture(scope="module")
def validator() -> jsonschema.Draft7Validator:
    schema = _read(SCHEMA_PATH)
    jsonschema.Draft7Validator.check_schema(schema)
    return jsonschema.Draft7Validator(schema)


def _lines(doc: dict[str, Any], prefix: str) -> dict[str, dict[str, Any]]:
    return {m["name"]: m for m in doc["markups"] if m["name"].startswith(prefix)}


def _points(line: dict[str, Any]) -> dict[str, np.ndarray]:
    return {p["label"]: np.asarray(p["position"]) for p in line["controlPoints"]}


def _measurements(line: dict[str, Any]) -> dict[str, float]:
    return {m["name"]: m["value"] for m in line["measurements"]}


def _check_against_result(doc: dict[str, Any], result: dict[str, Any]) -> None:
    """Every measured scan of ``result`` (a calibration.json / verification.json) has its
    needle's line and, with an ideal direction, the ideal line; nothing else is drawn."""
    needles, ideals = _lines(doc, "needle "), _lines(doc, "ideal ")
    assert len(needles) + len(ideals) == len(doc["markups"])
    measured = [(i, s) for i, s in enumerate(result["scans"], start=1) if s["tip_mm"] is not None]
    assert len(needles) == len(measured)
    for i, s in measured:
        name = s["label"] or s["path"]
        (line,) = [m for n, m in needles.items() if n.startswith(f"needle #{i} ")]
        assert name in line["name"]
        assert line["type"] == "Line"
        assert [p["label"] for p in line["controlPoints"]] == ["root", "tip"]
        pts = _points(line)
        root, tip = np.asarray(s["root_mm"]), np.asarray(s["tip_mm"])
        assert pts["root"] == pytest.approx(root, abs=1e-9)
        assert pts["tip"] == pytest.approx(tip, abs=1e-9)
        got = _measurements(line)
        assert got["length"] == pytest.approx(float(np.linalg.norm(tip - root)), rel=1e-12)
        assert got["length"] == pytest.approx(s["length_mm"], rel=1e-12)
        assert got["z_ct"] == pytest.approx(s["z_ct_mm"], rel=1e-12)
        assert got.get("angle error") == s["angle_error_deg"]
        assert got.get("position error") == s.get("position_error_mm")
        ideal = [m for n, m in ideals.items() if n.startswith(f"ideal #{i} ")]
        assert len(ideal) == (s["ideal_direction"] is not None)
        if ideal:
            ip = _points(ideal[0])
            assert ip["tip"] == pytest.approx(tip, abs=1e-9)
            along = ip["tip"] - ip["ideal"]
            assert float(np.linalg.norm(along)) == pytest.approx(s["length_mm"], rel=1e-9)
            unit = along / np.linalg.norm(along)
            assert unit == pytest.approx(np.asarray(s["ideal_direction"]), abs=1e-9)


@pytest.fixture(scope="module")
def calibrated(small_sweep: WrittenStudy, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("markups") / "cal"
    assert main(["calibrate", str(small_sweep.root), "--out", str(out), "--jobs", "1"]) == 0
    return out


def test_calibrate_writes_markups_slicer_reads_true_to_the_result(
    calibrated: Path, small_sweep: WrittenStudy, validator: jsonschema.Draft7Validator
) -> None:
    doc = _read(calibrated / "calibration.mrk.json")
    assert problems(doc, validator) == []
    result = _read(calibrated / "calibration.json")
    _check_against_result(doc, result)
    assert len(doc["markups"]) == 2 * len(result["scans"])  # an offset sweep: all vertical
    # and the truth the synthetic study was rendered from: each line lies on its needle
    truth = {s["path"]: s for s in _read(small_sweep.root / "truth.json")["scans"]}
    for i, s in enumerate(result["scans"], start=1):
        (line,) = [m for m in doc["markups"] if m["name"].startswith(f"needle #{i} ")]
        pts, true = _points(line), truth[s["path"]]
        assert float(np.linalg.norm(pts["tip"] - true["tip_mm"])) < 1.5
        true_dir = np.asarray(true["direction"]) / np.linalg.norm(true["direction"])
        along = (pts["tip"] - pts["root"]) / np.linalg.norm(pts["tip"] - pts["root"])
        assert float(along @ true_dir) > np.cos(np.radians(0.5))


def test_the_checks_fail_on_a_broken_copy(
    calibrated: Path, validator: jsonschema.Draft7Validator
) -> None:
    """Each way of breaking a copy of a written file is caught: by Slicer's schema where it
    requires it, by needlect's own check where the schema leaves it optional."""
    doc = _read(calibrated / "calibration.mrk.json")

    def broken(edit: Any) -> list[str]:
        d = copy.deepcopy(doc)
        edit(d)
        return problems(d, validator)

    assert broken(lambda d: d["markups"][0].pop("coordinateSystem"))  # optional in the schema
    assert not list(validator.iter_errors(_without(doc, "coordinateSystem")))
    assert broken(lambda d: d["markups"][0].update(coordinateSystem="XYZ"))  # the schema's enum
    assert broken(lambda d: d["markups"][0].pop("coordinateUnits"))
    assert broken(lambda d: d.pop("@schema"))  # the schema requires it
    assert broken(lambda d: d.update({"@schema": "markups-v1.0.3-schema.json#"}))  # Slicer: no
    assert broken(lambda d: d["markups"][0].pop("type"))
    assert broken(lambda d: d["markups"][0].update(type="Needle"))
    assert broken(lambda d: d["markups"][0]["controlPoints"][0]["position"].pop())
    assert broken(lambda d: d["markups"][0]["measurements"][0].update(value="87 mm"))
    assert broken(lambda d: d["markups"][0]["display"].update(opacity=2.0))


def _without(doc: dict[str, Any], key: str) -> dict[str, Any]:
    d = copy.deepcopy(doc)
    for m in d["markups"]:
        m.pop(key)
    return d


def test_a_scan_without_a_measurement_has_no_line(small_sweep: WrittenStudy) -> None:
    result = calibrate_study(small_sweep.root, workers=1)
    scans = list(result.scans)
    scans[1] = replace(scans[1], measurement=None, error="no needle")
    doc = markups_document(replace(result, scans=tuple(scans)))
    names = [m["name"] for m in doc["markups"]]
    assert not [n for n in names if " #2 " in n]
    assert len(names) == 2 * (len(scans) - 1)


def test_a_series_in_another_position_is_drawn_in_its_own_lps(small_sweep: WrittenStudy) -> None:
    """A series read in feet first supine was turned into the scanner's frame: its lines are
    turned back into the series' own patient LPS, where Slicer shows it."""
    result = calibrate_study(small_sweep.root, workers=1)
    s = result.scans[0]
    assert s.series is not None and s.measurement is not None
    ffs = replace(s, series=replace(s.series, patient_position="FFS"))
    doc = markups_document(replace(result, scans=(ffs, *result.scans[1:])))
    pts = _points(doc["markups"][0])
    back = scanner_from_patient("FFS").T
    assert pts["tip"] == pytest.approx(back @ s.measurement.tip_mm, abs=1e-9)
    assert pts["tip"] == pytest.approx(s.measurement.tip_mm * [-1, 1, -1], abs=1e-9)
    hfs, next_scan = _points(doc["markups"][2]), result.scans[1].measurement
    assert next_scan is not None  # the next scan, HFS, as it is
    assert hfs["tip"] == pytest.approx(next_scan.tip_mm, abs=1e-9)


@pytest.fixture(scope="module")
def position_check(tmp_path_factory: pytest.TempPathFactory) -> Path:
    study = tmp_path_factory.mktemp("markups-verify") / "position"
    kind = ["--kind", "position-check", "--stop", "40", "--step", "20"]
    assert main(["synth", str(study), *kind, *SMALL]) == 0
    return study


def test_verify_writes_markups_with_the_position_errors(
    position_check: Path, tmp_path: Path, validator: jsonschema.Draft7Validator
) -> None:
    out = tmp_path / "ver"
    assert main(["verify", str(position_check), "--out", str(out), "--jobs", "1"]) == 0
    doc = _read(out / "verification.mrk.json")
    assert problems(doc, validator) == []
    result = _read(out / "verification.json")
    _check_against_result(doc, result)
    errors = [_measurements(m).get("position error") for m in _lines(doc, "needle ").values()]
    assert any(e is not None for e in errors)


def test_a_posture_check_draws_every_scan_s_ideal_direction(
    tmp_path: Path, validator: jsonschema.Draft7Validator
) -> None:
    """Each measured scan of a posture check has its ideal line: from the tip back along the
    commanded direction the synthetic study was rendered for, and parting from the needle's
    line by the angle error its measurements give."""
    study = tmp_path / "posture"
    assert main(["synth", str(study), "--kind", "posture-check", *SMALL]) == 0
    out = tmp_path / "ver"
    assert main(["verify", str(study), "--out", str(out), "--jobs", "1"]) == 0
    doc = _read(out / "verification.mrk.json")
    assert problems(doc, validator) == []
    result = _read(out / "verification.json")
    _check_against_result(doc, result)
    truth = {s["path"]: s for s in _read(study / "truth.json")["scans"]}
    measured = [(i, s) for i, s in enumerate(result["scans"], start=1) if s["tip_mm"] is not None]
    assert len(measured) >= 3
    for i, s in measured:
        (needle,) = [m for m in doc["markups"] if m["name"].startswith(f"needle #{i} ")]
        (ideal,) = [m for m in doc["markups"] if m["name"].startswith(f"ideal #{i} ")]
        n, d = _points(needle), _points(ideal)
        true = truth[s["path"]]
        along = (d["tip"] - d["ideal"]) / np.linalg.norm(d["tip"] - d["ideal"])
        assert along == pytest.approx(np.asarray(true["ideal_direction_ct"]), abs=1e-9)
        assert float(np.linalg.norm(d["tip"] - true["tip_mm"])) < 1.5
        needle_dir = (n["tip"] - n["root"]) / np.linalg.norm(n["tip"] - n["root"])
        parting = float(np.degrees(np.arccos(np.clip(needle_dir @ along, -1.0, 1.0))))
        assert parting == pytest.approx(_measurements(needle)["angle error"], abs=1e-6)


def test_batch_writes_markups_per_study_and_reruns_a_study_that_lost_them(
    position_check: Path, tmp_path: Path, validator: jsonschema.Draft7Validator
) -> None:
    archive = tmp_path / "archive"
    shutil.copytree(position_check, archive / "position")
    out = tmp_path / "batch"
    assert main(["batch", str(archive), "--out", str(out), "--jobs", "1"]) == 0
    markups = out / "position" / "verification.mrk.json"
    assert problems(_read(markups), validator) == []
    state = _read(out / "position" / "batch-state.json")
    assert "verification.mrk.json" in state["written"]
    markups.unlink()
    assert main(["batch", str(archive), "--out", str(out), "--jobs", "1"]) == 0
    assert markups.is_file()  # not skipped: the study was run again


def test_the_markups_file_is_checked_before_anything_is_measured(
    small_sweep: WrittenStudy, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "calibration.mrk.json").symlink_to(tmp_path / "elsewhere")
    assert main(["calibrate", str(small_sweep.root), "--out", str(out)]) == 2
    assert "calibration.mrk.json: is a symbolic link" in capsys.readouterr().err
    assert not (out / "calibration.json").exists()
    clash = ["--out", str(tmp_path / "o2"), "--json", str(tmp_path / "o2" / "calibration.mrk.json")]
    assert main(["calibrate", str(small_sweep.root), *clash]) == 2
    assert "is also the --out output" in capsys.readouterr().err


def test_json_to_stdout_is_the_json_alone(
    calibrated: Path, small_sweep: WrittenStudy, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "cal"
    assert main(["calibrate", str(small_sweep.root), "--out", str(out), "--json", "-"]) == 0
    captured = capsys.readouterr()
    assert captured.out == (out / "calibration.json").read_text(encoding="utf-8")
    assert json.loads(captured.out)["kind"] == "offset-sweep"
    assert f"wrote {out / 'calibration.mrk.json'}" in captured.err
