"""What the command line shows of the scans' warnings: informational notes apart from the
warnings (and not counted as one), a gapped stack's gaps told in one line, and the same note
of several scans told once."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from needlect.app.cli import main
from needlect.io.folder import index_folder
from needlect.notes import group_gaps, is_informational, split_notes
from needlect.outputs.summary import scan_notes
from needlect.synth.study import WrittenStudy
from tests.helpers.studies import copy_study


@pytest.fixture(scope="module")
def gapped_sweep(small_sweep: WrittenStudy, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The small sweep with slices 1, 7 and 8 (of 0-9, by position) of every scan removed: two
    gaps per scan (5.00 and 7.50 mm), the needle's slices kept."""
    root = copy_study(small_sweep, tmp_path_factory.mktemp("gapped") / "study")
    for series in index_folder(str(root)).series:
        for k in (1, 7, 8):
            Path(series.files[k]).unlink()
    return root


def test_a_clipped_needle_is_a_note_not_a_warning(
    small_sweep: WrittenStudy, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A needle clipped at 3071 HU (12-bit storage) is the normal case: the flags column does
    not count it as a warning, and it is listed once under the notes; the JSON keeps it in the
    scan's ``warnings`` and names it in its ``notes``."""
    out = tmp_path / "out"
    assert main(["calibrate", str(small_sweep.root), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    result = json.loads((out / "calibration.json").read_text(encoding="utf-8"))
    clipped = [s for s in result["scans"] if s["saturated_voxels"]]
    assert clipped, "the small sweep's needles are clipped"
    for s in result["scans"]:
        sat = [w for w in s["warnings"] if "needle voxels saturated" in w]
        assert s["notes"] == sat and len(sat) == (1 if s["saturated_voxels"] else 0)
    table = printed.split("\n\n")[1].splitlines()[2:]
    for row, s in zip(table, result["scans"], strict=True):
        n = len(s["warnings"]) - len(s["notes"])
        assert row.endswith({0: "  0.000", 1: "1 warning"}.get(n, f"{n} warnings")) or (
            n == 0 and "warning" not in row
        ), (row, s["warnings"])
    # (the clipped scan's note is left out of its row's count above; on the sweep's 1.8 mm
    # pixels that scan is also warned of its clipped ends, which the count keeps)
    assert any("clip lengthens the needle" in w for s in clipped for w in s["warnings"])
    lines = printed.splitlines()
    start = lines.index("notes (no problem in themselves):")
    assert "needle voxels saturated at " in lines[start + 1]
    assert sum("saturated" in line for line in lines) == 1
    assert lines[start + 1].startswith("  scan")


def test_a_gapped_stacks_gaps_are_one_line_per_series(
    gapped_sweep: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Every gap of a series is a warning of its own in the JSON; the summary tells a scan's
    gaps in one line, the same one for every scan of the sweep once, and counts it as one
    warning; so does ``inspect`` per series."""
    out = tmp_path / "out"
    assert main(["calibrate", str(gapped_sweep), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    result = json.loads((out / "calibration.json").read_text(encoding="utf-8"))
    for s in result["scans"]:
        assert sum(w.startswith("gap of ") for w in s["warnings"]) == 2
    gap_lines = [line for line in printed.splitlines() if "between" in line and "gap" in line]
    assert len(gap_lines) == 1, printed
    assert gap_lines[0].startswith("  scans 1–5: gaps of 5.00–7.50 mm between 2 pairs of slices ")
    assert "(spacing 2.50 mm, about 1–2 slice(s) missing at each; " in gap_lines[0]
    table = printed.split("\n\n")[1].splitlines()[2:]
    for row, s in zip(table, result["scans"], strict=True):  # the two gaps count as one
        n = len(s["warnings"]) - len(s["notes"]) - 1
        assert row.endswith("1 warning" if n == 1 else f"{n} warnings"), (row, s["warnings"])

    assert main(["inspect", str(gapped_sweep)]) == 0
    listing = capsys.readouterr().out
    assert listing.count("warning: gaps of 5.00–7.50 mm between 2 pairs") == 5
    assert "warning: gap of" not in listing


def test_gaps_group_by_spacing_and_keep_their_place() -> None:
    def gap(size: float, a: float, spacing: float = 1.25) -> str:
        missing = round(size / spacing) - 1
        return (
            f"gap of {size:.2f} mm between slices at {a:.2f} and {a + size:.2f} mm along the "
            f"normal (spacing {spacing:.2f} mm, about {missing} slice(s) missing)"
        )

    texts = ["first", gap(4.0, -120.0), "middle", gap(7.0, 10.0), gap(5.0, 30.0, 2.5), "last"]
    assert group_gaps(texts) == [
        "first",
        "gaps of 4.00–7.00 mm between 2 pairs of slices (spacing 1.25 mm, about 2–5 slice(s) "
        "missing at each; the JSON's warnings place each gap)",
        "middle",
        gap(5.0, 30.0, 2.5),  # alone at its spacing
        "last",
    ]
    assert group_gaps([gap(4.0, 0.0)]) == [gap(4.0, 0.0)]


def test_which_notes_are_informational() -> None:
    info = [
        "91 needle voxels saturated at 3071 HU (clipped)",
        "gantry tilt of 12.00 deg (slice origins sheared against the image normal; coordinates "
        "in mm stay exact)",
        "the series was acquired feet first supine (PatientPosition FFS): its coordinates are "
        "turned from the patient's LPS into the scanner's frame",
    ]
    problems = ["the needle bows 0.6 mm", "uneven slice spacing: steps from 1.0 to 1.2 mm"]
    assert all(map(is_informational, info)) and not any(map(is_informational, problems))
    assert split_notes([problems[0], info[0], problems[1]]) == ([*problems], [info[0]])


def test_the_same_note_of_two_scans_is_one_line() -> None:
    """Fewer than three scans of a kind: identical texts are still one line naming the scans."""
    notes = [(1, "a note"), (2, "other 1.0"), (4, "a note"), (5, "other 2.0")]
    assert scan_notes(notes) == [
        "  scans 1, 4: a note",
        "  scan 2: other 1.0",
        "  scan 5: other 2.0",
    ]
    # three or more: a range in the text and ranges across the scans make one range
    ranges = [(1, "gaps of 4.00–7.00 mm"), (2, "gaps of 3.00–5.00 mm"), (3, "gaps of 4.00 mm")]
    assert scan_notes([*ranges[:2], (3, "gaps of 4.50–9.00 mm")]) == [
        "  scans 1–3: gaps of 3.00–9.00 mm"
    ]
    assert scan_notes(ranges) == [f"  scan {k}: {t}" for k, t in ranges]


def test_a_scout_in_every_series_is_one_note_not_a_warning_per_scan(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A console that puts a scout into each series: the scout is rightly left out of the
    volume, which is no problem; the table flags no scan, and the notes say it once for all
    the scans (without the files' names, which differ in each); the JSON keeps every name."""
    from needlect.synth.study import StudyWriteOptions, write_study
    from needlect.synth.sweep import offset_sweep_plan
    from tests.helpers.studies import SMALL_SWEEP_Y_W_MM

    plan = offset_sweep_plan(
        -10.08, rows=128, cols=128, pixel_mm=1.8, n_slices=10, y_w_mm=SMALL_SWEEP_Y_W_MM
    )
    root = write_study(plan, tmp_path / "study", StudyWriteOptions(scouts=True)).root
    out = tmp_path / "out"
    assert main(["calibrate", str(root), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    n = len(SMALL_SWEEP_Y_W_MM)
    result = json.loads((out / "calibration.json").read_text(encoding="utf-8"))
    table = printed.split("\n\n")[1].splitlines()[2:]
    for row, s in zip(table, result["scans"], strict=True):  # the flags count no scout
        k = len([w for w in s["warnings"] if "scout" not in w and w not in s["notes"]])
        assert ("1 warning" in row) == (k == 1) and ("warning" in row) == (k > 0), row
    scout_lines = [line for line in printed.splitlines() if "scout image" in line]
    assert scout_lines == [
        f"  scans 1–{n}: skipped 1 file(s) of this series: 1 localizer/scout image"
    ]
    names = set()
    for s in result["scans"]:
        (scout,) = [w for w in s["warnings"] if "scout" in w]
        assert s["notes"].count(scout) == 1
        names.add(scout.rsplit("(", 1)[1])
    assert len(names) == n  # each scan's own scout file is named in its JSON


def test_a_skipped_slice_of_another_kind_stays_a_warning() -> None:
    scouts = "skipped 2 file(s) of this series: 2 localizer/scout image (a, b)"
    screenshot = (
        "skipped 1 file(s) of this series: 1 derived secondary image, e.g. a reformat or "
        "screenshot (c)"
    )
    mixed = (
        "skipped 2 file(s) of this series: 1 localizer/scout image; 1 slice with another "
        "orientation (a, d)"
    )
    assert is_informational(scouts) and is_informational(screenshot)
    assert not is_informational(mixed)
    assert not is_informational("skipped 1 file(s) of this series: 1 unreadable pixel data (e)")
