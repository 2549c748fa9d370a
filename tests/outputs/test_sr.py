"""The DICOM Comprehensive 3D SR ``--sr`` writes beside a calibration or a verification
(needlect.outputs.sr, docs/pacs.md): read back with highdicom and pydicom, every value true to
the JSON result, every coordinate in the series' own frame, every image reference one of the
series' files, and the patient and study those of the source."""

from __future__ import annotations

import csv
import json
import shutil
import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pydicom
import pytest
from pydicom.sr.codedict import codes
from pydicom.sr.coding import Code

from needlect.app.cli import main
from needlect.app.pipeline import calibrate_study
from needlect.frames import scanner_from_patient
from needlect.outputs.sr import COPIED_KEYWORDS, PATIENT_STUDY_KEYWORDS, sr_document
from needlect.synth.study import WrittenStudy

hd = pytest.importorskip("highdicom")
from highdicom.sr import MeasurementReport  # noqa: E402

SMALL = ["--rows", "128", "--cols", "128", "--pixel-mm", "0.8", "--noise-hu", "20"]
COMPREHENSIVE_3D_SR = "1.2.840.10008.5.1.4.1.1.88.34"
#: what a coordinate within 1 m of the origin keeps as a 32-bit float (FL), in mm
F32_MM = 1e-4


def _read(path: Path) -> Any:
    return json.loads(path.read_text(encoding="utf-8"))


def _report(path: Path) -> tuple[Any, MeasurementReport]:
    sr = hd.sr.srread(path)
    return sr, MeasurementReport.from_sequence(sr.content)


def _series_files(root: Path) -> dict[str, pydicom.Dataset]:
    """Every DICOM file under ``root`` (the study) by SOP Instance UID, header only."""
    out: dict[str, pydicom.Dataset] = {}
    for p in sorted(root.rglob("*")):
        if p.is_file() and "needlect" not in p.relative_to(root).parts:
            try:
                ds = pydicom.dcmread(p, stop_before_pixels=True)
            except pydicom.errors.InvalidDicomError:
                continue
            out[str(ds.SOPInstanceUID)] = ds
    return out


def _is_dicom(path: Path) -> bool:
    with path.open("rb") as fh:
        return fh.read(132)[128:] == b"DICM"


#: what each measurement must be coded as: its name (a standard concept from pydicom's own
#: dictionary where there is one), its Measurement Method (needlect's scheme) and UCUM unit
EXPECTED_CODES = {
    "length": (codes.SCT.Length, None, "mm"),
    "angle_error": (codes.SCT.Angle, "ANGLE-TO-IDEAL", "deg"),
    "z_ct": (Code("Z-CT", "99NEEDLECT", "Needle z in the CT scanner frame"), None, "mm"),
    "position_error": (codes.DCM.Distance, "TIP-TO-COMMANDED", "mm"),
    "theta_r": (codes.SCT.Angle, "THETA-R", "deg"),
}


def _key(m: Any) -> str:
    """needlect's key of a measurement read back, by its name and method codes."""
    method = m.method.value if m.method is not None else None
    for key, (name, want_method, _) in EXPECTED_CODES.items():
        if (m.name.value, m.name.scheme_designator) == (name.value, name.scheme_designator) and (
            method == want_method
        ):
            return key
    raise AssertionError(f"unexpected measurement {m.name} method {m.method}")


def _measurements(group: Any) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for m in group.get_measurements():
        key = _key(m)
        assert key not in out, key
        name, method, unit = EXPECTED_CODES[key]
        assert m.name.meaning == name.meaning
        if method is not None:
            assert m.method.scheme_designator == "99NEEDLECT"
        assert (m.unit.value, m.unit.scheme_designator) == (unit, "UCUM")
        out[key] = m
    return out


def _designators(ds: pydicom.Dataset) -> set[str]:
    """Every CodingSchemeDesignator anywhere in ``ds``."""
    found: set[str] = set()
    for elem in ds.iterall():
        if elem.keyword == "CodingSchemeDesignator":
            found.add(str(elem.value))
    return found


def check_sr(path: Path, result: dict[str, Any], study: Path) -> None:
    """The SR at ``path`` against its result's JSON and the study's files (HFS series)."""
    _, report = _report(path)
    ds = pydicom.dcmread(path)
    assert ds.SOPClassUID == COMPREHENSIVE_3D_SR
    assert ds.Modality == "SR"
    sources = _series_files(study)
    # the patient and study are the source's (the first measured scan's series), not invented
    first_uid = next(s["series_uid"] for s in result["scans"] if s["tip_mm"] is not None)
    source = next(d for d in sources.values() if d.SeriesInstanceUID == first_uid)
    for keyword in COPIED_KEYWORDS:
        if keyword in source:
            assert ds[keyword].value == source[keyword].value, keyword
        elif keyword in ds:  # nothing invented: only the SR's type 2 attributes, and empty
            assert keyword in PATIENT_STUDY_KEYWORDS and not ds[keyword].value, keyword
    # every code is standard or declared: the private scheme in CodingSchemeIdentification
    declared = {str(i.CodingSchemeDesignator) for i in ds.CodingSchemeIdentificationSequence}
    assert "99NEEDLECT" in declared
    (item,) = [
        i for i in ds.CodingSchemeIdentificationSequence if i.CodingSchemeDesignator == "99NEEDLECT"
    ]
    assert item.CodingSchemeName and item.CodingSchemeResponsibleOrganization
    used = _designators(ds)
    assert {d for d in used if d.startswith("99")} <= declared
    assert used - declared <= {"DCM", "SCT", "UCUM", "LN", "RFC5646"}  # PS3.16 8.1
    assert ds.SeriesInstanceUID not in {str(d.SeriesInstanceUID) for d in sources.values()}
    assert ds.SOPInstanceUID not in sources

    groups = report.get_planar_roi_measurement_groups()
    by_name = {g.tracking_identifier: g for g in groups}
    assert len(by_name) == len(groups)
    measured = [(i, s) for i, s in enumerate(result["scans"], start=1) if s["tip_mm"] is not None]
    assert len(groups) == 2 * len(measured)  # the axis and the tip of each measured scan
    for i, s in measured:
        (axis_name,) = [n for n in by_name if n.startswith(f"needle #{i} ")]
        (tip_name,) = [n for n in by_name if n.startswith(f"needle tip #{i} ")]
        axis, tip = by_name[axis_name], by_name[tip_name]
        series = [d for d in sources.values() if d.SeriesInstanceUID == s["series_uid"]]
        frame_uid = str(series[0].FrameOfReferenceUID)
        root_mm, tip_mm = np.asarray(s["root_mm"]), np.asarray(s["tip_mm"])
        assert axis.roi is not None and tip.roi is not None
        assert axis.roi.graphic_type == hd.sr.GraphicTypeValues3D.POLYLINE
        assert axis.roi.frame_of_reference_uid == frame_uid
        # SCOORD3D's GraphicData is 32-bit float (FL): a few µm at 100 mm from the origin
        assert axis.roi.value == pytest.approx(np.stack([root_mm, tip_mm]), abs=F32_MM)
        assert tip.roi.graphic_type == hd.sr.GraphicTypeValues3D.POINT
        assert tip.roi.frame_of_reference_uid == frame_uid
        assert tip.roi.value == pytest.approx(tip_mm.reshape(1, 3), abs=F32_MM)
        assert tip.get_measurements() == []
        got = _measurements(axis)
        assert got["length"].value == pytest.approx(s["length_mm"], rel=1e-12)
        assert got["z_ct"].value == pytest.approx(s["z_ct_mm"], rel=1e-12)
        angle = got.get("angle_error")
        if s["angle_error_deg"] is None:
            assert angle is None
        else:
            assert angle.value == pytest.approx(s["angle_error_deg"], rel=1e-9, abs=1e-15)
        position = got.get("position_error")
        if s.get("position_error_mm") is None:
            assert position is None
        else:
            assert position.value == pytest.approx(s["position_error_mm"], rel=1e-12)
        # the images it was measured in: the series' slices in needle_slices, and nothing else
        ordered = sorted(series, key=lambda d: float(d.ImagePositionPatient[2]))
        slice_uids = {str(d.SOPInstanceUID) for d in ordered}
        expected = {str(ordered[k].SOPInstanceUID) for k in s["needle_slices"]}
        for m in got.values():
            refs = {r.referenced_sop_instance_uid for r in m.referenced_images}
            assert refs == expected
            assert refs <= slice_uids
            for r in m.referenced_images:
                src = sources[r.referenced_sop_instance_uid]
                assert r.referenced_sop_class_uid == src.SOPClassUID
    # every image the content references is in the evidence, and is one of the study's files
    evidence = {
        str(ref.ReferencedSOPInstanceUID): str(ref.ReferencedSOPClassUID)
        for item in ds.CurrentRequestedProcedureEvidenceSequence
        for series_item in item.ReferencedSeriesSequence
        for ref in series_item.ReferencedSOPSequence
    }
    for uid, cls in evidence.items():
        assert uid in sources and cls == sources[uid].SOPClassUID


@pytest.fixture(scope="module")
def calibrated(small_sweep: WrittenStudy, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("sr") / "cal"
    args = ["calibrate", str(small_sweep.root), "--out", str(out), "--jobs", "1", "--sr"]
    assert main(args) == 0
    return out


def test_calibrate_sr_round_trips_every_value_and_reference(
    calibrated: Path, small_sweep: WrittenStudy
) -> None:
    result = _read(calibrated / "calibration.json")
    check_sr(calibrated / "calibration.sr.dcm", result, small_sweep.root)
    _, report = _report(calibrated / "calibration.sr.dcm")
    (study_level,) = report.get_image_measurement_groups()
    (theta,) = _measurements(study_level).values()
    assert _key(theta) == "theta_r"
    assert theta.value == pytest.approx(result["theta_r_deg"], rel=1e-12)


def test_the_patient_and_study_modules_are_copied_whole_and_nothing_added(
    small_sweep: WrittenStudy, tmp_path: Path
) -> None:
    """A de-identified source with more of the modules than highdicom sets itself: the SR
    carries each attribute as the source does (its PatientIdentityRemoved too)."""
    study = tmp_path / "study"
    shutil.copytree(small_sweep.root, study, ignore=shutil.ignore_patterns("needlect"))
    for f in sorted(study.rglob("*")):
        if f.is_file() and _is_dicom(f):
            ds = pydicom.dcmread(f)
            ds.PatientIdentityRemoved = "YES"
            ds.DeidentificationMethod = "needlect test"
            ds.StudyDescription = "needle phantom"
            ds.PatientAge = "042Y"
            ds.PatientComments = "copied, not invented"
            ds.save_as(f)
    out = tmp_path / "cal"
    assert main(["calibrate", str(study), "--out", str(out), "--jobs", "1", "--sr"]) == 0
    check_sr(out / "calibration.sr.dcm", _read(out / "calibration.json"), study)
    ds = pydicom.dcmread(out / "calibration.sr.dcm")
    assert ds.PatientIdentityRemoved == "YES" and ds.DeidentificationMethod == "needlect test"
    assert ds.StudyDescription == "needle phantom" and ds.PatientAge == "042Y"
    assert ds.PatientComments == "copied, not invented"
    assert "PatientWeight" not in ds and "EthnicGroup" not in ds  # the source has neither


def test_every_copied_keyword_is_a_dicom_attribute() -> None:
    from pydicom.datadict import tag_for_keyword

    assert [k for k in COPIED_KEYWORDS if tag_for_keyword(k) is None] == []
    assert set(PATIENT_STUDY_KEYWORDS) <= set(COPIED_KEYWORDS)


def test_a_scan_without_a_measurement_contributes_no_group(small_sweep: WrittenStudy) -> None:
    result = calibrate_study(small_sweep.root, workers=1)
    scans = list(result.scans)
    scans[1] = replace(scans[1], measurement=None, error="no needle")
    doc = sr_document(replace(result, scans=tuple(scans)))
    assert doc is not None
    report = MeasurementReport.from_sequence(hd.sr.Comprehensive3DSR.from_dataset(doc).content)
    names = [g.tracking_identifier for g in report.get_planar_roi_measurement_groups()]
    assert len(names) == 2 * (len(scans) - 1)
    assert not [n for n in names if " #2 " in n]


def test_a_series_in_another_position_is_reported_in_its_own_frame(
    small_sweep: WrittenStudy,
) -> None:
    result = calibrate_study(small_sweep.root, workers=1)
    s = result.scans[0]
    assert s.series is not None and s.measurement is not None
    ffs = replace(s, series=replace(s.series, patient_position="FFS"))
    doc = sr_document(replace(result, scans=(ffs, *result.scans[1:])))
    assert doc is not None
    report = MeasurementReport.from_sequence(hd.sr.Comprehensive3DSR.from_dataset(doc).content)
    groups = {g.tracking_identifier: g for g in report.get_planar_roi_measurement_groups()}
    (tip,) = [g for n, g in groups.items() if n.startswith("needle tip #1 ")]
    back = scanner_from_patient("FFS").T
    assert tip.roi.value[0] == pytest.approx(back @ s.measurement.tip_mm, abs=F32_MM)
    assert tip.roi.value[0] == pytest.approx(s.measurement.tip_mm * [-1, 1, -1], abs=F32_MM)


def test_verify_sr_holds_the_position_errors(tmp_path: Path) -> None:
    study = tmp_path / "position"
    kind = ["--kind", "position-check", "--stop", "40", "--step", "20"]
    assert main(["synth", str(study), *kind, *SMALL]) == 0
    out = tmp_path / "ver"
    assert main(["verify", str(study), "--out", str(out), "--jobs", "1", "--sr"]) == 0
    result = _read(out / "verification.json")
    check_sr(out / "verification.sr.dcm", result, study)
    _, report = _report(out / "verification.sr.dcm")
    assert report.get_image_measurement_groups() == []  # no θ_r in a verification
    errors = [
        _measurements(g).get("position_error") for g in report.get_planar_roi_measurement_groups()
    ]
    assert any(e is not None for e in errors)


def test_batch_sr_writes_one_per_study_and_reruns_a_study_that_lost_it(
    small_sweep: WrittenStudy, tmp_path: Path
) -> None:
    archive = tmp_path / "archive"
    shutil.copytree(small_sweep.root, archive / "sweep")
    out = tmp_path / "batch"
    assert main(["batch", str(archive), "--out", str(out), "--jobs", "1", "--sr"]) == 0
    sr = out / "sweep" / "calibration.sr.dcm"
    check_sr(sr, _read(out / "sweep" / "calibration.json"), archive / "sweep")
    state = _read(out / "sweep" / "batch-state.json")
    assert "calibration.sr.dcm" in state["written"]
    sr.unlink()
    assert main(["batch", str(archive), "--out", str(out), "--jobs", "1", "--sr"]) == 0
    assert sr.is_file()  # not skipped: the study was run again
    # a source image in the SR's place is refused before the study is measured
    source = next(p for p in sorted(archive.rglob("*")) if p.is_file() and _is_dicom(p))
    shutil.copyfile(source, sr)
    args = ["batch", str(archive), "--out", str(out), "--jobs", "1", "--sr", "--force"]
    assert main(args) == 2
    with (out / "summary.csv").open(encoding="utf-8") as fh:
        (row,) = list(csv.DictReader(fh))
    assert row["status"] == "invalid" and "calibration.sr.dcm: is a DICOM file" in row["error"]
    assert sr.read_bytes() == source.read_bytes()  # left as it was


def test_json_to_stdout_is_unchanged_and_the_summary_names_the_sr(
    small_sweep: WrittenStudy, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "cal"
    args = ["calibrate", str(small_sweep.root), "--out", str(out), "--json", "-", "--sr"]
    assert main(args) == 0
    captured = capsys.readouterr()
    assert captured.out == (out / "calibration.json").read_text(encoding="utf-8")
    assert f"wrote {out / 'calibration.sr.dcm'} (DICOM SR)" in captured.err
    # a second run replaces its own SR, but never a source image put in its place
    assert main(["calibrate", str(small_sweep.root), "--out", str(out), "--sr"]) == 0
    source = next(p for p in sorted(small_sweep.root.rglob("*")) if p.is_file() and _is_dicom(p))
    shutil.copyfile(source, out / "calibration.sr.dcm")
    assert main(["calibrate", str(small_sweep.root), "--out", str(out), "--sr"]) == 2
    assert "calibration.sr.dcm: is a DICOM file" in capsys.readouterr().err


def test_sr_without_highdicom_fails_before_measuring(
    small_sweep: WrittenStudy,
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setitem(sys.modules, "highdicom", None)  # import highdicom: ImportError
    out = tmp_path / "cal"
    assert main(["calibrate", str(small_sweep.root), "--out", str(out), "--sr"]) == 2
    err = capsys.readouterr().err
    assert "--sr needs highdicom: pip install 'needlect[sr]'" in err
    assert not out.exists()
    batch_out = tmp_path / "batch"
    args = ["batch", str(small_sweep.root), "--out", str(batch_out), "--sr"]
    assert main(args) == 2
    assert "--sr needs highdicom" in capsys.readouterr().err
    assert not batch_out.exists()  # no study was run
