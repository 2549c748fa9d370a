"""``needlect synth --background SERIES --kind position-check|posture-check``: the digital twin's
verification motions rendered into a real series (here a synthetic one standing in:
tests/helpers/backgrounds.py), and ``needlect verify`` on the study.

The truth the tests hold the output to is independent of the detector: the twin's poses and
exact errors in truth.json, the series' own geometry read back from the written files, the
source series' HU at the needles' ends, and the source files' bytes.  Tolerances derive from
the truth: half a pixel for a tip, the angle half a pixel subtends over the needle's length.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pydicom
import pytest

from needlect import frames
from needlect.app.cli import main
from needlect.io.pixels import load_volume
from needlect.synth.background_sweep import AIR_HU, SKIN_HU
from needlect.synth.twin import POSITION_DEFAULTS, POSTURE_DEFAULTS
from tests.helpers.backgrounds import BODY_HALF_WIDTH_MM, write_background_series
from tests.helpers.hardening import tree_digest

THETA = -10.08


@pytest.fixture(scope="module")
def background(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, tuple[str, int]]]:
    folder = write_background_series(tmp_path_factory.mktemp("bgsrc") / "series")
    return folder, tree_digest(folder)


SPECS = {
    "pos_comp": ["--kind", "position-check"],
    "pos_unc": ["--kind", "position-check", "--uncompensated"],
    "posx_comp": ["--kind", "position-check", "--axis", "x_d"],
    "phia_comp": ["--kind", "posture-check"],
    "phia_unc": ["--kind", "posture-check", "--uncompensated"],
}


@pytest.fixture(scope="module")
def studies(
    background: tuple[Path, dict[str, tuple[str, int]]], tmp_path_factory: pytest.TempPathFactory
) -> dict[str, tuple[Path, str]]:
    """Each study written and verified by the CLI in-process (exit 0 both), with synth's
    output."""
    series, _ = background
    root = tmp_path_factory.mktemp("bgchecks")
    out: dict[str, tuple[Path, str]] = {}
    for name, extra in SPECS.items():
        study = root / name
        argv = ["synth", str(study), "--background", str(series), "--theta-r-deg", str(THETA)]
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            assert main([*argv, *extra, "--seed", "2"]) == 0
            assert main(["verify", str(study)]) == 0
        out[name] = (study, buf.getvalue())
    return out


def _truth(study: Path) -> dict[str, Any]:
    return json.loads((study / "truth.json").read_text())


def _verification(study: Path) -> dict[str, Any]:
    return json.loads((study / "needlect" / "verification.json").read_text())


def _tolerances(truth: dict[str, Any]) -> tuple[float, float]:
    """Half the largest pixel (mm), and the angle half a pixel subtends over the needle."""
    pixel = max(truth["scans"][0]["geometry"]["pixel_mm"])
    length = truth["render_length_mm"]
    return 0.5 * pixel, math.degrees(math.atan2(0.5 * pixel, length))


def test_the_source_series_is_never_modified(
    background: tuple[Path, dict[str, tuple[str, int]]], studies: dict[str, tuple[Path, str]]
) -> None:
    series, before = background
    assert studies and tree_digest(series) == before


@pytest.mark.parametrize("name", ["pos_comp", "posx_comp", "pos_unc"])
def test_position_errors_match_truth(name: str, studies: dict[str, tuple[Path, str]]) -> None:
    study, _ = studies[name]
    truth, doc = _truth(study), _verification(study)
    tol_mm, _ = _tolerances(truth)
    tscans = truth["scans"]
    assert len(doc["scans"]) == len(tscans) >= 5
    # the measured doctor-frame position is the reference command plus the true tip motion
    d_from_ct = frames.doctor_from_ct()
    tip0 = np.array(tscans[0]["tip_ct_mm"])
    for s, t in zip(doc["scans"], tscans, strict=True):
        assert s["error"] is None
        assert np.linalg.norm(np.array(s["tip_mm"]) - t["tip_ct_mm"]) < tol_mm
        expect = np.array(tscans[0]["commanded_d_mm"]) + d_from_ct @ (
            np.array(t["tip_ct_mm"]) - tip0
        )
        assert np.linalg.norm(np.array(s["measured_d_mm"]) - expect) < tol_mm
        assert s["position_error_mm"] == pytest.approx(t["exact_position_error_mm"], abs=tol_mm)
        assert s["commanded_d_mm"] == pytest.approx(t["commanded_d_mm"])
    assert doc["max_position_error_mm"] == pytest.approx(
        truth["exact_max_position_error_mm"], abs=tol_mm
    )
    assert doc["within_tolerance"] is truth["exact_within_tolerance"]


def test_uncompensated_position_check_misses_by_the_rotation_chord(
    studies: dict[str, tuple[Path, str]],
) -> None:
    study, _ = studies["pos_unc"]
    truth, doc = _truth(study), _verification(study)
    tol_mm, _ = _tolerances(truth)
    # a straight move of d mm executed rotated by θ_r misses by 2 d sin(|θ_r| / 2)
    d = truth["range"]["stop"]
    chord = 2.0 * d * math.sin(math.radians(abs(THETA)) / 2.0)
    assert truth["exact_max_position_error_mm"] == pytest.approx(chord, rel=1e-6)
    assert doc["max_position_error_mm"] == pytest.approx(chord, abs=tol_mm)
    assert doc["within_tolerance"] is False and chord > doc["tolerance_mm"]


@pytest.mark.parametrize("name", ["pos_comp", "phia_comp", "phia_unc"])
def test_angle_errors_match_truth(name: str, studies: dict[str, tuple[Path, str]]) -> None:
    study, _ = studies[name]
    truth, doc = _truth(study), _verification(study)
    _, tol_deg = _tolerances(truth)
    for s, t in zip(doc["scans"], truth["scans"], strict=True):
        assert s["angle_error_deg"] == pytest.approx(t["exact_angle_error_deg"], abs=tol_deg)
        cos = float(np.dot(s["direction"], t["direction_ct"]))
        assert math.degrees(math.acos(min(1.0, cos))) < tol_deg
    assert doc["max_angle_error_deg"] == pytest.approx(
        truth["exact_max_angle_error_deg"], abs=tol_deg
    )
    assert doc["within_tolerance"] is truth["exact_within_tolerance"]
    if name == "phia_unc":
        # φ_A = 80° turned by θ_r: 2 asin(sin 80° sin(|θ_r| / 2))
        half = 0.5 * math.radians(abs(THETA))
        turn = 2 * math.degrees(math.asin(math.sin(math.radians(80)) * math.sin(half)))
        assert truth["exact_max_angle_error_deg"] == pytest.approx(turn, abs=0.01)


@pytest.mark.parametrize("name", list(SPECS))
def test_needles_enter_from_the_air_and_stay_in_the_field_of_view(
    name: str,
    studies: dict[str, tuple[Path, str]],
    background: tuple[Path, dict[str, tuple[str, int]]],
) -> None:
    study, _ = studies[name]
    truth = _truth(study)
    source = load_volume(background[0])
    _, rows, cols = source.shape
    thickness = source.slice_thickness_mm
    for t in truth["scans"]:
        vol = load_volume(study / t["path"])
        np.testing.assert_allclose(vol.slice_origins_mm, source.slice_origins_mm, atol=1e-9)
        tip, root = np.array(t["tip_ct_mm"]), np.array(t["root_ct_mm"])
        assert t["tip_mm"] == pytest.approx(t["tip_ct_mm"])
        assert np.linalg.norm(tip - root) == pytest.approx(truth["render_length_mm"])
        for p in (tip, root):
            s, r, c = vol.patient_to_voxel(p[None, :])[0]
            assert 0 <= r <= rows - 1 and 0 <= c <= cols - 1
            d = float(p @ vol.slice_normal)
            pos = vol.slice_positions_mm
            assert pos[0] + thickness <= d <= pos[-1] - thickness
        # the root in the air of the source series, the tip inside its body, the skin between
        hu = source.hu
        s, r, c = np.rint(source.patient_to_voxel(np.stack([root, tip]))).astype(int).T
        assert hu[s[0], r[0], c[0]] < AIR_HU
        assert hu[s[1], r[1], c[1]] > SKIN_HU
        entry = np.array(t["entry_mm"])
        along = float((entry - root) @ (tip - root)) / float(np.dot(tip - root, tip - root))
        assert 0.0 < along < 1.0
        off_axis = np.cross(entry - root, (tip - root) / np.linalg.norm(tip - root))
        assert np.linalg.norm(off_axis) < 1e-6


@pytest.mark.parametrize("name", ["pos_comp", "posx_comp", "phia_comp"])
def test_a_range_shrunk_to_fit_is_said_in_truth_and_output(
    name: str, studies: dict[str, tuple[Path, str]]
) -> None:
    study, stdout = studies[name]
    truth = _truth(study)
    r = truth["range"]
    axis = truth["axis"]
    paper_stop, paper_step = (POSITION_DEFAULTS | POSTURE_DEFAULTS)[axis]
    assert r["paper_stop"] == paper_stop
    # the paper's number of scans, the step shrunk with the range
    steps = round(paper_stop / paper_step)
    n_scans = steps + 1 if truth["kind"] == "position-check" else 2 * steps + 1
    assert len(truth["scans"]) == n_scans
    assert r["step"] == pytest.approx(r["stop"] / steps)
    if axis == "y_d":
        # 200 mm across a body 120 mm wide: shrunk to at most 70 % of its width
        assert r["shrunk"] and r["stop"] <= 0.7 * 2 * BODY_HALF_WIDTH_MM
        assert "shrunk to fit" in stdout and r["why_shrunk"] in stdout
        moved = np.ptp([s["tip_ct_mm"][0] for s in truth["scans"]])
        assert moved == pytest.approx(r["stop"], abs=1e-6)
    elif axis == "x_d":
        # 100 mm along z in a stack 48 mm high: shrunk
        assert r["shrunk"] and r["stop"] < 48.0
        moved = np.ptp([s["tip_ct_mm"][2] for s in truth["scans"]])
        assert moved == pytest.approx(r["stop"], abs=1e-6)
    else:
        assert not r["shrunk"] and r["why_shrunk"] is None and "shrunk" not in stdout
        phis = [s["phi_a_deg"] for s in truth["scans"]]
        assert (min(phis), max(phis)) == (-paper_stop, paper_stop)


def test_study_toml_and_truth_are_the_phantoms_checks(
    studies: dict[str, tuple[Path, str]], tmp_path: Path
) -> None:
    """The manifest's scans carry the phantom check's fields (posture checks without
    commanded_d_mm) and truth.json the phantom check's keys, besides the background's."""
    for name, kind in (("pos_comp", "position-check"), ("phia_comp", "posture-check")):
        study, _ = studies[name]
        phantom = tmp_path / name
        argv = ["synth", str(phantom), "--kind", kind, "--rows", "160", "--cols", "160"]
        with contextlib.redirect_stdout(io.StringIO()):
            assert main([*argv, "--stop", "40", "--step", "40", "--needle-length-mm", "60"]) == 0
        ours = tomllib.loads((study / "study.toml").read_text())
        theirs = tomllib.loads((phantom / "study.toml").read_text())
        assert ours["kind"] == theirs["kind"] == kind
        assert {k for s in ours["scan"] for k in s} == {k for s in theirs["scan"] for k in s}
        t_ours, t_theirs = _truth(study), _truth(phantom)
        assert set(t_theirs) - {"clutter"} <= set(t_ours)
        assert set(t_theirs["scans"][0]) - {"geometry"} <= set(t_ours["scans"][0])
        for s, t in zip(ours["scan"], t_ours["scans"], strict=True):
            assert s["ideal_direction_ct"] == pytest.approx(t["ideal_direction_ct"])


def test_files_keep_the_series_headers_with_new_uids(
    studies: dict[str, tuple[Path, str]], background: tuple[Path, dict[str, tuple[str, int]]]
) -> None:
    study, _ = studies["phia_comp"]
    series, _ = background
    uids: set[str] = set()
    for f in sorted((study / "scan_03").iterdir()):
        src, ds = pydicom.dcmread(series / f.name), pydicom.dcmread(f)
        for kw in ("StudyInstanceUID", "SeriesInstanceUID", "SOPInstanceUID"):
            assert ds.data_element(kw).value != src.data_element(kw).value
        for kw in ("BitsStored", "RescaleIntercept", "PixelSpacing", "ImagePositionPatient"):
            assert ds.data_element(kw).value == src.data_element(kw).value
        assert ds.SeriesDescription.startswith("needlect posture-check scan_03")
        uids.add(ds.SOPInstanceUID)
    assert len(uids) == len(list(series.iterdir()))


@pytest.mark.parametrize(
    ("extra", "expect"),
    [
        (["--kind", "mount-sweep"], "--kind mount-sweep is not written on a real background"),
        (["--kind", "position-check", "--travel-mm", "40"], "--travel-mm do not apply"),
        (["--kind", "posture-check", "--scans", "5"], "--scans do not apply"),
        (["--kind", "position-check", "--tip-in-bone"], "--tip-in-bone do not apply"),
        (["--kind", "position-check", "--axis", "phi_a"], "a position-check moves y_d or x_d"),
        (["--stop", "40"], "--stop do not apply"),
        (["--uncompensated"], "--uncompensated do not apply"),
        (["--kind", "position-check", "--rows", "64"], "--rows do not apply"),
        (["--kind", "position-check", "--stop", "200"], "does not fit the series"),
        (["--kind", "posture-check", "--step", "-2"], "step -2.0 (> 0)"),
    ],
)
def test_bad_combinations_exit_2_with_a_clear_message(
    extra: list[str],
    expect: str,
    background: tuple[Path, dict[str, tuple[str, int]]],
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
) -> None:
    series, before = background
    out = tmp_path / "out"
    assert main(["synth", str(out), "--background", str(series), *extra]) == 2
    err = capsys.readouterr().err
    assert expect in err and "Traceback" not in err
    assert not (out / "study.toml").exists()
    assert tree_digest(series) == before
