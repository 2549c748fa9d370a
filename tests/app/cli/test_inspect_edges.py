"""``needlect inspect`` as a newcomer meets it: one file, a study's own files, readable DICOM
objects that are not CT images, and a series table whose columns say what they hold."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.uid import ExplicitVRLittleEndian, generate_uid

from needlect.app.cli import main
from needlect.synth.dicom_writer import DicomWriteOptions, write_ct_series
from tests.helpers.dicom_factory import truth_volume

BASIC_TEXT_SR = "1.2.840.10008.5.1.4.1.1.88.11"


def _report(path: Path) -> Path:
    """A structured report of the console's, without a SeriesInstanceUID (as some write)."""
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = BASIC_TEXT_SR
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = Dataset()
    ds.file_meta = meta
    ds.SOPClassUID = BASIC_TEXT_SR
    ds.SOPInstanceUID = meta.MediaStorageSOPInstanceUID
    ds.Modality = "SR"
    ds.save_as(path, enforce_file_format=True)
    return path


def test_inspect_one_file_shows_its_series(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    files = write_ct_series(truth_volume(n=3), tmp_path / "s", DicomWriteOptions(series_number=4))
    assert main(["inspect", str(files[0])]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"{files[0]}: 1 CT series, 0 file(s) skipped (this file only")
    assert main(["inspect", str(files[0]), "--json", "-"]) == 0
    (s,) = json.loads(capsys.readouterr().out)["series"]
    assert s["series_number"] == 4 and s["n_slices"] == 1
    # a file that is not a slice says why, by its name, and is no error
    note = tmp_path / "notes.txt"
    note.write_text("exported by the console\n", encoding="utf-8")
    assert main(["inspect", str(note)]) == 0
    out = capsys.readouterr().out
    assert "0 CT series, 1 file(s) skipped" in out and "  notes.txt: not a DICOM file" in out


def test_inspect_lists_a_studys_own_files_apart(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    write_ct_series(truth_volume(n=3), tmp_path / "scan_00")
    (tmp_path / "notes.txt").write_text("a user's notes\n", encoding="utf-8")
    # a study's own files, here in a study below the folder inspected (a batch archive)
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "study.toml").write_text("# the manifest\n", encoding="utf-8")
    (tmp_path / "sub" / "truth.json").write_text("{}\n", encoding="utf-8")
    assert main(["inspect", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "1 CT series, 1 file(s) skipped" in out
    skipped = out.split("skipped files:\n")[1]
    assert "notes.txt" in skipped and "study.toml" not in skipped and "truth.json" not in skipped
    assert "study files: sub/study.toml (the study's manifest), sub/truth.json" in out
    assert main(["inspect", str(tmp_path), "--json", "-"]) == 0
    listing = json.loads(capsys.readouterr().out)
    assert [Path(k["file"]).name for k in listing["skipped"]] == ["notes.txt"]
    assert [(Path(c["file"]).name, c["what"]) for c in listing["companions"]] == [
        ("study.toml", "the study's manifest"),
        ("truth.json", "the synthetic phantom's ground truth, from needlect synth"),
    ]


def test_inspect_names_a_readable_non_ct_object_for_what_it_is(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    write_ct_series(truth_volume(n=3), tmp_path)
    _report(tmp_path / "report.dcm")
    assert main(["inspect", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "unreadable" not in out and "beside this series" not in out
    assert "  report.dcm: not a CT image: SOP class Basic Text SR Storage" in out
    assert "(Modality SR)" in out


def test_inspect_table_labels_its_columns_and_aligns_them(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    long = "a very long series description, as long as a console writes it"
    write_ct_series(
        truth_volume(n=3),
        tmp_path / "a",
        DicomWriteOptions(series_number=3, series_description="short"),
    )
    write_ct_series(
        truth_volume(n=4, tilt_deg=20.0),
        tmp_path / "b" / "a deeper folder",
        DicomWriteOptions(series_number=123456, series_description=long),
    )
    assert main(["inspect", str(tmp_path)]) == 0
    lines = capsys.readouterr().out.splitlines()
    header = lines[2]
    rows = lines[3:5]
    labels = ["series", "description", "folder", "slices", "rows x cols", "spacing mm"]
    labels += ["thickness mm", "tilt °", "warnings"]
    for label in labels:
        assert label in header, header
    assert "a deeper folder" in rows[1] and long in rows[1]
    for label, cells in (("slices", ("3", "4")), ("tilt °", ("0.0", "20.0"))):
        end = header.index(label) + len(label)  # right-aligned under their label
        for row, cell in zip(rows, cells, strict=True):
            assert row[:end].endswith(" " + cell) and row[end] == " ", (label, row)
    for label, cells in (("folder", ("a", "b/a deeper folder")),):
        start = header.index(label)  # left-aligned under theirs
        for row, cell in zip(rows, cells, strict=True):
            assert row[start:].startswith(cell + " ") and row[start - 1] == " ", (label, row)


def test_inspect_names_paths_as_they_were_given(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    """A relative file or folder stays relative: the listing's first line names it as typed,
    and the one file's folder is the folder of the path typed."""
    files = write_ct_series(truth_volume(n=3), tmp_path / "study" / "scan_00")
    monkeypatch.chdir(tmp_path)
    typed = f"study/scan_00/{files[0].name}"
    for given, folder in ((typed, "study/scan_00"), (f"./{files[0].name}", ".")):
        if given.startswith("./"):
            monkeypatch.chdir(tmp_path / "study" / "scan_00")
        assert main(["inspect", given]) == 0
        lines = capsys.readouterr().out.splitlines()
        assert lines[0].startswith(f"{given}: 1 CT series, 0 file(s) skipped"), lines[0]
        start = lines[2].index("folder")
        assert lines[3][start:].split("  ")[0] == folder, lines[3]
        assert str(tmp_path) not in "\n".join(lines[:4])
    monkeypatch.chdir(tmp_path)
    assert main(["inspect", "study"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0] == "study: 1 CT series, 0 file(s) skipped"
    assert lines[3][lines[2].index("folder") :].startswith("scan_00 ")


def test_inspect_counts_warnings_only_and_lists_the_notes_apart(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A gantry-tilted stack is an informational note (needlect.notes.is_informational): its
    row counts no warning, and the note is listed under its series as a note."""
    write_ct_series(truth_volume(n=4, tilt_deg=20.0), tmp_path / "tilted")
    assert main(["inspect", str(tmp_path)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[2].endswith("warnings") and lines[3].endswith(" 0"), lines[3]
    notes = [line for line in lines if line.startswith("  note: gantry tilt of 20.00 deg")]
    assert len(notes) == 1 and not any(line.startswith("  warning:") for line in lines)


def test_inspect_names_a_series_skipped_files_from_the_listed_folder(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A scout in the series: its note names the file as the rest of the listing does, from the
    folder listed, not by its whole path."""
    from needlect.synth.dicom_writer import write_scout

    folder = tmp_path / "export" / "ct"
    files = write_ct_series(truth_volume(n=6), folder, DicomWriteOptions())
    write_scout(folder, files[0], name="scout.dcm")
    assert main(["inspect", str(tmp_path / "export")]) == 0
    notes = [line for line in capsys.readouterr().out.splitlines() if "note:" in line]
    assert any("localizer/scout image (ct/scout.dcm)" in line for line in notes), notes
    assert not any(str(tmp_path) in line for line in notes), notes


def test_inspect_gives_a_two_part_stacks_steps_and_thickness_as_ranges(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Four 2.5 mm slices every 2.5 mm, then four 5 mm ones every 5 mm: the table shows both
    (not the median of each), the note beside it says how the parts lie."""
    from pydicom import dcmread

    folder = tmp_path / "ct"
    files = write_ct_series(truth_volume(n=8, step_mm=2.5), folder, DicomWriteOptions())
    z = [0.0, 2.5, 5.0, 7.5, 11.25, 16.25, 21.25, 26.25]
    for f, zz, t in zip(files, z, [2.5] * 4 + [5.0] * 4, strict=True):
        ds = dcmread(f)
        x, y, _ = (float(v) for v in ds.ImagePositionPatient)
        ds.ImagePositionPatient = [x, y, zz]
        ds.SliceThickness = t
        ds.save_as(f)
    assert main(["inspect", str(folder)]) == 0
    out = capsys.readouterr().out
    lines = out.splitlines()
    row = lines[next(i for i, line in enumerate(lines) if line.startswith("series  ")) + 1]
    # the steps along the normal (2.5 and 3.75 where the parts meet, then 5) and the thickness
    assert "x 2.5–5 " in row, row
    assert " 2.5–5 " in row.split("x 2.5–5 ", 1)[1], row
    assert "2.50 mm (4 slices, every 2.50 mm), 5.00 mm (4 slices, every 5.00 mm)" in out
