"""``needlect trend``: the rules on hand-made numbers (needlect.trend), the command's outputs and
its refusals, the acquisition date it orders by (read from the DICOM headers), and the drift of
the synthetic archive (pipelines/trend_archive.py) found."""

from __future__ import annotations

import csv
import datetime
import importlib.util
import json
import re
import struct
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

from needlect import trend as tr
from needlect import trend_input
from needlect.app.cli import main
from needlect.errors import InvalidInputError

ROOT = Path(__file__).resolve().parents[1]
ARCHIVE_SCRIPT = ROOT / "pipelines" / "trend_archive.py"
D = datetime.date

HEADER = "path,kind,acquisition_date,status,theta_r_deg,theta_r_ci95_lo_deg,theta_r_ci95_hi_deg\n"


def _cal(path: str, month: int, theta: float) -> tr.Calibration:
    return tr.Calibration(path, D(2025, month, 10), theta, theta - 0.04, theta + 0.04)


STABLE = [
    _cal("jan", 1, -10.08),
    _cal("feb", 2, -10.06),
    _cal("mar", 3, -10.10),
    _cal("apr", 4, -10.07),
]


# --------------------------------------------------------------------------- the rules
def test_a_point_outside_the_limits_is_flagged_one_inside_is_not() -> None:
    # the four before May: mean -10.0775, sample SD 0.0171, own uncertainty 0.04 / 1.96 =
    # 0.0204; both under the floor 0.0477 (3 of it: 0.25 mm at 100 mm), which sets the limits
    # [-10.2207, -9.9343]
    t = tr.trend([*STABLE, _cal("may", 5, -9.90), _cal("jun", 6, -10.09)])
    by = {p.calibration.path: p for p in t.points}
    may = by["may"]
    assert may.n_reference == 4
    assert may.mean_deg == pytest.approx(-10.0775)
    assert may.sd_deg == pytest.approx(0.0170783, abs=1e-6)
    assert may.u_deg == pytest.approx(0.0204086, abs=1e-6)
    assert may.limit_sd_deg == pytest.approx(0.0477465, abs=1e-6)
    assert may.upper_deg == pytest.approx(-9.934260, abs=1e-6)
    assert may.flagged and "above the control limits" in may.reasons[0]
    # June against the five before it: mean -10.042, SD 0.080747 (May's jump widens them)
    jun = by["jun"]
    assert jun.n_reference == 5 and not jun.flagged
    assert jun.limit_sd_deg == pytest.approx(0.080747, abs=1e-6)
    assert jun.lower_deg == pytest.approx(-10.042 - 3 * 0.080747, abs=1e-5)
    assert [p.calibration.path for p in t.flagged] == ["may"]


def test_a_reference_that_agrees_too_well_is_floored_at_the_minimum() -> None:
    """Three identical calibrations without intervals: a sample SD of 0 would flag any later
    change; the floor, asin(0.25 / 100) / 3 = 0.0477°, keeps the limits at ±0.1432°."""
    same = [tr.Calibration(p, D(2025, m, 1), -10.0) for p, m in (("a", 1), ("b", 2), ("c", 3))]
    assert abs(tr.MIN_SD_DEG - 0.0477465) < 1e-6
    t = tr.trend([*same, tr.Calibration("d", D(2025, 4, 1), -10.1)])
    d = t.points[3]
    assert d.sd_deg == 0.0 and d.u_deg is None
    assert (d.lower_deg, d.upper_deg) == pytest.approx((-10.143240, -9.856760), abs=1e-6)
    assert not t.flagged
    t = tr.trend([*same, tr.Calibration("d", D(2025, 4, 1), -10.15)])
    assert [p.calibration.path for p in t.flagged] == ["d"]


def test_the_calibrations_own_uncertainty_floors_the_sd() -> None:
    """Three calibrations 0.01° apart whose own 95 % intervals are ±0.392° (a standard
    uncertainty of 0.392 / 1.96 = 0.2°): the limits are ±0.6°, not ±0.03°."""

    def cal(path: str, month: int, theta: float) -> tr.Calibration:
        return tr.Calibration(path, D(2025, month, 1), theta, theta - 0.392, theta + 0.392)

    ref = [cal("a", 1, -10.0), cal("b", 2, -10.01), cal("c", 3, -9.99)]
    t = tr.trend([*ref, cal("d", 4, -9.5)])
    d = t.points[3]
    assert d.sd_deg == pytest.approx(0.01)
    assert d.u_deg == pytest.approx(0.2, abs=1e-5)
    assert d.limit_sd_deg == d.u_deg
    assert d.upper_deg == pytest.approx(-10.0 + 0.6, abs=1e-4)
    assert not t.flagged  # 0.5° from the mean: within what each calibration says of itself
    assert [p.calibration.path for p in tr.trend([*ref, cal("d", 4, -9.3)]).flagged] == ["d"]


def test_too_short_a_history_gives_no_limits() -> None:
    t = tr.trend(STABLE)
    assert [p.n_reference for p in t.points] == [0, 1, 2, 3]
    assert [p.lower_deg is None for p in t.points] == [True, True, True, False]
    assert not t.flagged
    assert t.points[0].step_deg is None
    assert t.points[1].step_deg == pytest.approx(0.02)


def test_points_are_ordered_by_date_then_path() -> None:
    t = tr.trend(list(reversed(STABLE)))
    assert [p.calibration.path for p in t.points] == ["jan", "feb", "mar", "apr"]


def test_a_fixed_reference_judges_every_point_against_the_same_limits() -> None:
    t = tr.trend(
        [*STABLE, _cal("may", 5, -9.90), _cal("jun", 6, -9.91)],
        reference_until=D(2025, 4, 30),
    )
    assert {p.n_reference for p in t.points} == {4}
    assert {p.lower_deg for p in t.points} == {t.points[0].lower_deg}
    # after the move every point is outside (the rolling reference would take June in)
    assert [p.calibration.path for p in t.flagged] == ["may", "jun"]
    with pytest.raises(InvalidInputError, match="at least 3"):
        tr.trend(STABLE, reference_until=D(2025, 2, 28))


def test_a_step_larger_than_the_tolerance_is_flagged() -> None:
    assert abs(tr.DEFAULT_STEP_TOLERANCE_DEG - 1.4325) < 1e-4
    two = [_cal("a", 1, -10.0), _cal("b", 2, -10.3)]
    assert not tr.trend(two).flagged
    t = tr.trend(two, step_tolerance_deg=0.25)
    assert [p.calibration.path for p in t.flagged] == ["b"]
    assert "moved -0.300°" in t.points[1].reasons[0]
    with pytest.raises(InvalidInputError):
        tr.trend([], step_tolerance_deg=1.0)


def test_the_summary_is_read_and_its_problems_named() -> None:
    text = (
        HEADER
        + "a,offset-sweep,2025-01-10,ok,-10.08,-10.12,-10.04\n"
        + "b,position-check,2025-01-11,ok,,,\n"  # not a calibration
        + "c,offset-sweep,2025-01-12,failed,,,\n"  # no fit: no θ_r
        + "d,offset-sweep,,ok,-10.0,,\n"  # no date: left out, with a note
    )
    cals, notes = tr.parse_summary(text, "s.csv")
    assert cals == [tr.Calibration("a", D(2025, 1, 10), -10.08, -10.12, -10.04)]
    assert notes and "without an acquisition date" in notes[0] and "d" in notes[0]
    with pytest.raises(InvalidInputError, match=r"s\.csv: not a batch summary: no column "):
        tr.parse_summary("path,kind\na,offset-sweep\n", "s.csv")
    with pytest.raises(InvalidInputError, match=r"s\.csv:2: theta_r_deg: expected a number"):
        tr.parse_summary(HEADER + "a,offset-sweep,2025-01-10,ok,abc,,\n", "s.csv")
    with pytest.raises(InvalidInputError, match=r"s\.csv:2: acquisition_date: expected a date"):
        tr.parse_summary(HEADER + "a,offset-sweep,10.01.2025,ok,-10,,\n", "s.csv")


# --------------------------------------------------------------------------- the sources
def _result(
    theta: float | None, date: str | None, *, kind: str = "offset-sweep", seed: str = ""
) -> dict[str, object]:
    return {
        "kind": kind,
        "theta_r_deg": theta,
        "theta_r_ci95_deg": None
        if theta is None
        else [round(theta - 0.05, 9), round(theta + 0.05, 9)],
        "acquisition_date": date,
        "study": f"/studies/{seed}",
        "provenance": {"manifest_sha256": seed, "input_xxh3_128": {"a": f"digest-{seed}"}},
    }


def _write(path: Path, doc: object) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc), encoding="utf-8")
    return path


def test_an_archive_folder_is_read_from_its_calibration_results(tmp_path: Path) -> None:
    from needlect.trend_input import read_calibrations

    root = tmp_path / "archive"
    _write(root / "jan" / "needlect" / "calibration.json", _result(-10.08, "2025-01-10", seed="j"))
    _write(root / "out" / "feb" / "calibration.json", _result(-10.06, "2025-02-10", seed="f"))
    # the same scans again (a batch's copy of January): left out, with a note
    _write(root / "out" / "jan" / "calibration.json", _result(-10.08, "2025-01-10", seed="j"))
    _write(root / "chk" / "verification.json", _result(None, "2025-02-11", seed="c"))
    _write(root / "mount" / "calibration.json", _result(-9.0, "2025-03-01", kind="mount-sweep"))
    _write(root / "nofit" / "calibration.json", _result(None, "2025-03-02", seed="n"))
    _write(root / "undated" / "calibration.json", _result(-10.0, None, seed="u"))
    _write(root / ".hidden" / "calibration.json", {"not": "read"})
    before = {p: p.read_bytes() for p in root.rglob("*.json")}
    cals, notes = read_calibrations(root)
    assert cals == [
        tr.Calibration("jan", D(2025, 1, 10), -10.08, -10.13, -10.03),
        tr.Calibration("out/feb", D(2025, 2, 10), -10.06, -10.11, -10.01),
    ]
    assert len(notes) == 2
    assert "without an acquisition date" in notes[0] and "undated" in notes[0]
    assert "scans read already" in notes[1] and str(root / "out" / "jan") in notes[1]
    assert {p: p.read_bytes() for p in root.rglob("*.json")} == before  # nothing changed


def test_an_archive_with_a_broken_result_names_the_file_and_key(tmp_path: Path) -> None:
    from needlect.trend_input import read_calibrations

    bad = _write(tmp_path / "a" / "s" / "calibration.json", {"kind": "offset-sweep"})
    bad.write_text("{", encoding="utf-8")
    with pytest.raises(InvalidInputError, match=re.escape(f"{bad}: not JSON")):
        read_calibrations(tmp_path / "a")
    _write(bad, [1, 2])
    with pytest.raises(InvalidInputError, match=re.escape(f"{bad}: not a needlect result")):
        read_calibrations(tmp_path / "a")
    _write(bad, {**_result(-10.0, "2025-01-01"), "theta_r_deg": "ten"})
    with pytest.raises(
        InvalidInputError, match=re.escape(f"{bad}: theta_r_deg: expected a number")
    ):
        read_calibrations(tmp_path / "a")
    _write(bad, _result(-10.0, "01.01.2025"))
    with pytest.raises(
        InvalidInputError, match=re.escape(f"{bad}: acquisition_date: expected a date")
    ):
        read_calibrations(tmp_path / "a")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InvalidInputError, match=r"no calibration\.json under it"):
        read_calibrations(tmp_path / "empty")


def test_the_parquet_summary_reads_as_the_csv_does(tmp_path: Path) -> None:
    from needlect.app.batch.summary import StudyOutcome, write_summary
    from needlect.trend_input import read_calibrations

    rows = [
        StudyOutcome("jan", "offset-sweep", "ok", 0, "2025-01-10", -10.08, -10.12, -10.04),
        StudyOutcome("chk", "position-check", "ok", 0, "2025-01-11"),
        StudyOutcome("feb", "offset-sweep", "ok", 0, None, -10.0),
    ]
    csv_path, pq_path = write_summary(tmp_path, rows)
    expected = [tr.Calibration("jan", D(2025, 1, 10), -10.08, -10.12, -10.04)]
    for path in (csv_path, pq_path):
        cals, notes = read_calibrations(path)
        assert cals == expected, path
        assert len(notes) == 1 and "feb" in notes[0]
    junk = tmp_path / "junk.parquet"
    junk.write_bytes(b"not parquet")
    with pytest.raises(InvalidInputError, match="cannot be read as a Parquet summary"):
        read_calibrations(junk)


# --------------------------------------------------------------------------- the date
def test_the_acquisition_date_is_the_first_usable_dicom_date() -> None:
    from pydicom.dataset import Dataset

    from needlect.io.headers import acquisition_date, dicom_date

    assert dicom_date("20250304") == "2025-03-04"
    assert dicom_date("2025.03.04 ") == "2025-03-04"  # ACR-NEMA's form
    assert dicom_date("20251304") is None and dicom_date("") is None and dicom_date(None) is None
    ds = Dataset()
    ds.StudyDate = "20240101"
    assert acquisition_date(ds) == "2024-01-01"
    ds.SeriesDate = "20240202"
    assert acquisition_date(ds) == "2024-02-02"
    with warnings.catch_warnings():  # pydicom warns of the value (the index silences it)
        warnings.simplefilter("ignore")
        ds.AcquisitionDate = "bad"  # not a date: the next one counts
    assert acquisition_date(ds) == "2024-02-02"
    ds.AcquisitionDate = "20240303"
    assert acquisition_date(ds) == "2024-03-03"
    assert acquisition_date(Dataset()) is None


def test_synth_writes_the_date_and_the_index_reads_it_raw_and_through_pydicom(
    tmp_path: Path,
) -> None:
    from needlect.io.headers import _read_header

    study = tmp_path / "s"
    args = ["synth", str(study), "--rows", "160", "--cols", "160", "--pixel-mm", "1.6"]
    assert main([*args, "--slices", "4", "--acquisition-date", "2025-03-04"]) == 0
    f = next(p for p in sorted(study.rglob("*")) if p.is_file() and p.parent != study)
    for raw in (True, False):
        assert _read_header(str(f), raw=raw).meta["acquisition_date"] == "2025-03-04", raw
    assert main([*args, "--slices", "4", "--force", "--acquisition-date", "2025-02-30"]) == 2


# --------------------------------------------------------------------------- the command
def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR"
    width, height = struct.unpack(">II", data[16:24])
    return width, height


def _summary(tmp_path: Path) -> Path:
    rows = [
        "jan,offset-sweep,2025-01-10,ok,-10.08,-10.12,-10.04",
        "feb,offset-sweep,2025-02-10,ok,-10.06,-10.10,-10.02",
        "chk,position-check,2025-02-11,ok,,,",
        "mar,offset-sweep,2025-03-10,ok,-10.10,-10.14,-10.06",
        "apr,offset-sweep,2025-04-10,ok,-10.07,-10.11,-10.03",
        "may,offset-sweep,2025-05-10,ok,-9.70,-9.74,-9.66",
    ]
    path = tmp_path / "summary.csv"
    path.write_text(HEADER + "\n".join(rows) + "\n", encoding="utf-8")
    return path


def test_trend_prints_the_table_and_writes_the_csv_and_the_png(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pytest.importorskip("matplotlib")
    src = _summary(tmp_path)
    out_csv, out_png = tmp_path / "out" / "trend.csv", tmp_path / "out" / "trend.png"
    out_csv.parent.mkdir()
    sizes = ["--width", "640", "--height", "360"]
    code = main(["trend", str(src), "--csv", str(out_csv), "--png", str(out_png), *sizes])
    out = capsys.readouterr().out
    assert code == 0, out
    lines = out.splitlines()
    assert lines[0].split()[:3] == ["date", "study", "θ_r"]
    may = next(line for line in lines if line.startswith("2025-05-10 may"))
    assert may.rstrip().endswith("FLAG")
    assert not next(line for line in lines if line.startswith("2025-04-10")).endswith("FLAG")
    assert "5 calibrations, 1 flagged" in out
    with out_csv.open(encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        assert reader.fieldnames == list(tr.TREND_COLUMNS)
        rows = list(reader)
    assert [r["path"] for r in rows] == ["jan", "feb", "mar", "apr", "may"]
    assert [r["flagged"] for r in rows] == ["False"] * 4 + ["True"]
    assert rows[0]["lower_limit_deg"] == ""
    # the four before May: mean -10.0775, SD floored at 0.0477 (their own u is 0.0204)
    assert float(rows[4]["upper_limit_deg"]) == pytest.approx(-9.934260, abs=1e-6)
    assert float(rows[4]["limit_sd_deg"]) == pytest.approx(0.047747, abs=1e-6)
    assert _png_size(out_png) == (640, 360)


def test_trend_refuses_bad_input_with_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    no_col = tmp_path / "cols.csv"
    no_col.write_text("path,kind,theta_r_deg\na,offset-sweep,-10\n", encoding="utf-8")
    assert main(["trend", str(no_col)]) == 2
    err = capsys.readouterr().err
    assert f"needlect trend: error: {no_col}: not a batch summary: no column acquisition_date" in (
        err
    )
    none = tmp_path / "none.csv"
    none.write_text(HEADER + "c,position-check,2025-01-01,ok,,,\n", encoding="utf-8")
    assert main(["trend", str(none)]) == 2
    assert f"{none}: no calibration" in capsys.readouterr().err
    assert main(["trend", str(tmp_path / "missing.csv")]) == 2
    assert "missing.csv: no such file" in capsys.readouterr().err
    (tmp_path / "no-results").mkdir()
    assert main(["trend", str(tmp_path / "no-results")]) == 2
    assert "no-results: no calibration.json under it" in capsys.readouterr().err
    src = _summary(tmp_path)
    # the summary itself is never replaced by an output
    assert main(["trend", str(src), "--csv", str(src)]) == 2
    assert "is an input of this command" in capsys.readouterr().err
    # without matplotlib: --png says how to install it, and nothing is written
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    png = tmp_path / "t.png"
    assert main(["trend", str(src), "--png", str(png)]) == 2
    assert "pip install 'needlect[plot]'" in capsys.readouterr().err
    assert not png.exists()


def test_the_csv_columns_and_the_extra_are_documented() -> None:
    doc = (ROOT / "docs" / "trend.md").read_text(encoding="utf-8")
    csv_part = doc.split("## The CSV", 1)[1]
    assert [c for c in tr.TREND_COLUMNS if f"`{c}`" not in csv_part] == []
    assert "needlect trend SUMMARY.csv" in (ROOT / "README.md").read_text(encoding="utf-8")
    assert 'plot = ["matplotlib>=3.8"]' in (ROOT / "pyproject.toml").read_text(encoding="utf-8")


# --------------------------------------------------------------------------- the archive
@pytest.mark.slow
def test_the_synthetic_archive_drift_is_found(tmp_path: Path) -> None:
    spec = importlib.util.spec_from_file_location("trend_archive", ARCHIVE_SCRIPT)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    archive = tmp_path / "archive"
    run = subprocess.run(
        [sys.executable, str(ARCHIVE_SCRIPT), str(archive), "--jobs", "2"],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )
    assert run.returncode == 0, run.stdout + run.stderr
    out = archive / "needlect-batch"
    with (out / "trend.csv").open(encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    assert [r["path"] for r in rows] == list(module.STUDIES)
    assert [r["acquisition_date"] for r in rows] == [d for d, _ in module.STUDIES.values()]
    assert [r["path"] for r in rows if r["flagged"] == "True"] == [module.DRIFT_STUDY]
    assert _png_size(out / "trend.png") == (1200, 600)
    assert "8 calibrations, 1 flagged" in run.stdout
    # the archive itself, read from its calibration.json results: the same drift
    by_folder = trend_input.read_calibrations(archive)
    t = tr.trend(by_folder[0])
    assert [p.calibration.path.split("/")[-1] for p in t.flagged] == [module.DRIFT_STUDY]
