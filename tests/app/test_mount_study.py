"""A mount sweep end to end: synth -> calibrate -> calibration.json, markups, recording, batch,
checked against the synthetic robot's known mount (truth.json)."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from needlect.app.cli import main
from tests.helpers.markups import SCHEMA_PATH, problems
from tests.helpers.rrd import column, read_rrd

SMALL = ["--rows", "192", "--cols", "192", "--thickness-mm", "1", "--slices", "12"]


@pytest.fixture(scope="module")
def mount_study(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("mount") / "study"
    args = ["--kind", "mount-sweep", "--stop", "60", "--needle-length-mm", "40"]
    tilts = ["--mount-tilt-x-deg", "0.4", "--mount-tilt-y-deg", "-0.3", "--seed", "5"]
    assert main(["synth", str(root), *args, *tilts, *SMALL]) == 0
    return root


@pytest.fixture(scope="module")
def calibrated(mount_study: Path) -> Path:
    out = mount_study.parent / "out"
    rrd = out / "calibration.rrd"
    assert main(["calibrate", str(mount_study), "--out", str(out), "--rrd", str(rrd)]) == 0
    return out


def _read(path: Path) -> Any:
    return json.loads(path.read_text(encoding="utf-8"))


def test_calibrate_finds_the_true_mount(mount_study: Path, calibrated: Path) -> None:
    truth = _read(mount_study / "truth.json")
    result = _read(calibrated / "calibration.json")
    assert result["kind"] == "mount-sweep" and result["ok"]
    for key in ("theta_r_deg", "tilt_x_deg", "tilt_y_deg"):
        assert result[key] == pytest.approx(truth[key], abs=0.03), key
        lo, hi = result[key.replace("_deg", "_ci95_deg")]
        assert lo < result[key] < hi
    rot = np.asarray(result["ct_from_world"])
    assert rot @ rot.T == pytest.approx(np.eye(3), abs=1e-9)
    assert np.linalg.det(rot) == pytest.approx(1.0)


def test_ct_from_world_maps_commanded_moves_onto_the_measured_tips(calibrated: Path) -> None:
    """The documented contract: a displacement d_w in robot-world mm is ct_from_world @ d_w in
    CT mm, checked on the scans' own commanded positions and measured axes."""
    result = _read(calibrated / "calibration.json")
    rot = np.asarray(result["ct_from_world"])
    scans = result["scans"]
    u = np.asarray(result["needle_direction_ct"])
    first = scans[0]
    for s in scans[1:]:
        d_w = np.array([s["x_w_mm"], s["y_w_mm"], s["z_w_mm"]]) - np.array(
            [first["x_w_mm"], first["y_w_mm"], first["z_w_mm"]]
        )
        moved = np.asarray(s["axis_point_mm"]) - np.asarray(first["axis_point_mm"])
        off = moved - rot @ d_w
        across = off - (off @ u) * u  # the axis point's place along the needle is its own
        assert np.linalg.norm(across) < 0.1


def test_the_ends_lie_on_parallel_planes_in_the_commanded_axes(
    mount_study: Path, calibrated: Path
) -> None:
    """The needle's ends over the sweep: affine in the two axes the sweep moves along, the same
    motion for tips and roots, which is ct_from_world's columns for those axes; the points are
    as near the true ends as the scans' own, or nearer, and the planes lie the needle's length
    apart."""
    truth = _read(mount_study / "truth.json")["scans"]
    result = _read(calibrated / "calibration.json")
    ends = result["sweep_ends"]
    assert ends["axes"] == ["x_w_mm", "y_w_mm"]
    assert ends["n_tips"] == ends["n_roots"] == len(result["scans"])
    rot = np.asarray(result["ct_from_world"])
    for axis, step in zip((0, 1), ends["steps_per_mm"], strict=True):
        assert np.linalg.norm(np.asarray(step) - rot[:, axis]) < 2e-3
    assert abs(ends["length_mm"] - 40.0) < 0.2
    pairs = list(zip(result["scans"], truth, strict=True))
    own = [math.dist(s["tip_mm"], t["tip_mm"]) for s, t in pairs]
    placed = [math.dist(s["tip_sweep_mm"], t["tip_mm"]) for s, t in pairs]
    assert max(placed) < 0.2 and sum(placed) <= sum(own)


def test_the_markups_validate_against_slicers_schema(calibrated: Path) -> None:
    import jsonschema

    doc = _read(calibrated / "calibration.mrk.json")
    assert problems(doc, jsonschema.Draft7Validator(_read(SCHEMA_PATH))) == []
    assert len(doc["markups"]) == len(_read(calibrated / "calibration.json")["scans"])


def test_the_recording_shows_the_fit(calibrated: Path) -> None:
    logged = read_rrd(calibrated / "calibration.rrd")
    for path in ("/ct/mount/fitted_tips", "/ct/mount/residuals", "/ct/mount/axes", "/summary"):
        assert path in logged, sorted(logged)
    # the ends on the sweep's planes: points, no lines (a plane has no first and last point)
    result = _read(calibrated / "calibration.json")
    for name, key in (("tips", "tip_sweep_mm"), ("roots", "root_sweep_mm")):
        (points,) = column(logged[f"/ct/sweep_ends/{name}"], "Points3D:positions")
        assert np.allclose(points, [s[key] for s in result["scans"]], atol=1e-4)
    assert "/ct/sweep_ends" not in logged


def test_the_summary_names_the_angles(mount_study: Path, tmp_path: Path, capsys: Any) -> None:
    assert main(["calibrate", str(mount_study), "--out", str(tmp_path / "o")]) == 0
    text = capsys.readouterr().out
    assert "mount sweep" in text and "θ_r =" in text and "tilt_x =" in text
    assert "squareness x_w–y_w" in text


def _manifest_with(study: Path, dest: Path, edit: Any) -> Path:
    shutil.copytree(study, dest)
    manifest = dest / "study.toml"
    manifest.write_text(edit(manifest.read_text(encoding="utf-8")), encoding="utf-8")
    return dest


def test_a_sweep_along_one_axis_is_refused_before_anything_is_read(
    mount_study: Path, tmp_path: Path, capsys: Any
) -> None:
    def y_only(text: str) -> str:
        return (
            text.replace("x_w_mm = 20.0", "x_w_mm = 0.0")
            .replace("x_w_mm = 40.0", "x_w_mm = 0.0")
            .replace("x_w_mm = 60.0", "x_w_mm = 0.0")
        )

    study = _manifest_with(mount_study, tmp_path / "s", y_only)
    assert main(["calibrate", str(study), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "study.toml" in err and "at least two robot axes" in err and "moved here: y_w" in err
    assert not (tmp_path / "o" / "calibration.json").exists()


def test_a_scan_without_its_position_is_named(
    mount_study: Path, tmp_path: Path, capsys: Any
) -> None:
    study = _manifest_with(
        mount_study, tmp_path / "s", lambda t: t.replace("z_w_mm = 0.0\n", "", 1)
    )
    assert main(["calibrate", str(study), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "[[scan]] #1" in err and "z_w_mm: is required for a mount-sweep" in err


def test_the_line_fit_options_are_refused(mount_study: Path, tmp_path: Path, capsys: Any) -> None:
    code = main(["calibrate", str(mount_study), "--out", str(tmp_path / "o"), "--method", "paper"])
    assert code == 2
    assert "mount-sweep" in capsys.readouterr().err


def test_batch_calibrates_a_mount_sweep(mount_study: Path, tmp_path: Path) -> None:
    archive = tmp_path / "archive"
    shutil.copytree(mount_study, archive / "mount")
    assert main(["batch", str(archive), "--out", str(tmp_path / "b"), "--jobs", "1"]) == 0
    result = _read(tmp_path / "b" / "mount" / "calibration.json")
    assert result["kind"] == "mount-sweep"
    summary = (tmp_path / "b" / "summary.csv").read_text(encoding="utf-8")
    assert "mount-sweep" in summary
    theta = result["theta_r_deg"]
    assert math.isfinite(theta) and f"{theta:.4f}"[:6] in summary


def test_a_check_compensated_by_the_mount_stays_where_theta_r_alone_drifts(
    calibrated: Path, mount_study: Path, tmp_path: Path
) -> None:
    """The twin's position check on the same tilted robot, compensated by the mount sweep's
    calibration, against θ_r alone (the paper's): the tilts' drift is gone."""
    truth = _read(mount_study / "truth.json")
    tilts = [
        "--mount-tilt-x-deg",
        str(truth["tilt_x_deg"]),
        "--mount-tilt-y-deg",
        str(truth["tilt_y_deg"]),
    ]
    small = ["--rows", "256", "--cols", "256", "--stop", "100", "--step", "50"]
    worst = {}
    for name, how in (
        ("theta", ["--theta-r-est-deg", str(truth["theta_r_deg"])]),
        ("mount", ["--calibration", str(calibrated / "calibration.json")]),
    ):
        study = tmp_path / name
        assert main(["synth", str(study), "--kind", "position-check", *tilts, *how, *small]) == 0
        judge = ["--calibration", str(calibrated / "calibration.json")]
        assert main(["verify", str(study), "--out", str(tmp_path / f"{name}-v"), *judge]) == 0
        result = _read(tmp_path / f"{name}-v" / "verification.json")
        worst[name] = result["max_angle_error_deg"]
        # judged against the mount sweep's calibration: its uncertainty explains the motion it
        # compensated, not the tilt θ_r alone leaves
        assert result["calibration_explains"] is (name == "mount"), name
    tilt = math.hypot(truth["tilt_x_deg"], truth["tilt_y_deg"])
    assert worst["theta"] == pytest.approx(tilt, abs=0.1)
    assert worst["mount"] < 0.1


def test_compensate_takes_the_whole_mount_and_says_the_error_to_expect(
    calibrated: Path, tmp_path: Path
) -> None:
    calibration = calibrated / "calibration.json"
    cal = _read(calibration)
    bounds = []
    for x in (50.0, 250.0):
        out = tmp_path / f"c{x:.0f}.json"
        target = ["--target-d", str(x), "-40", "-200", "0", "0"]
        assert (
            main(["compensate", "--calibration", str(calibration), *target, "--json", str(out)])
            == 0
        )
        doc = _read(out)
        assert np.asarray(doc["doctor_from_world"]) == pytest.approx(
            np.asarray(cal["doctor_from_world"]), abs=1e-8
        )
        # the world target is the doctor target turned back by the whole mount
        w = doc["target_w"]
        back = np.asarray(cal["doctor_from_world"]) @ [w["x_w_mm"], w["y_w_mm"], w["z_w_mm"]]
        assert back == pytest.approx([x, -40.0, -200.0], abs=1e-6)
        bounds.append(doc["predicted_error"]["position_95_mm"])
    assert 0.0 < bounds[0] < bounds[1]  # further from the base, more error to expect


def test_check_reproduces_a_mount_calibration_and_catches_a_changed_tilt(
    calibrated: Path, mount_study: Path, tmp_path: Path
) -> None:
    result = calibrated / "calibration.json"
    assert main(["calibrate", "--check", str(result), str(mount_study)]) == 0
    doc = _read(result)
    doc["tilt_y_deg"] += 0.01
    changed = tmp_path / "calibration.json"
    changed.write_text(json.dumps(doc), encoding="utf-8")
    assert main(["calibrate", "--check", str(changed), str(mount_study)]) == 4
