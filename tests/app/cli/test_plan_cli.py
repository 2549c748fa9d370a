"""``needlect plan``: against a real calibration's own interval, and its reverse search."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from needlect.app.cli import main
from needlect.synth.study import WrittenStudy


@pytest.fixture(scope="module")
def calibration(small_sweep: WrittenStudy, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("plan") / "cal"
    assert main(["calibrate", str(small_sweep.root), "--out", str(out), "--jobs", "1"]) == 0
    return out / "calibration.json"


def _plan(tmp_path: Path, *args: str) -> Any:
    out = tmp_path / "plan.json"
    assert main(["plan", *args, "--json", str(out)]) == 0
    return json.loads(out.read_text(encoding="utf-8"))


def test_a_plan_from_a_calibrations_residuals_predicts_its_interval(
    calibration: Path, tmp_path: Path
) -> None:
    cal = json.loads(calibration.read_text(encoding="utf-8"))
    lo, hi = cal["theta_r_ci95_deg"]
    steps = {s["y_w_mm"] for s in cal["scans"]}
    step = (max(steps) - min(steps)) / (len(steps) - 1)
    plan = _plan(
        tmp_path, "--from", str(calibration), "--scans", str(len(steps)), "--step-mm", str(step)
    )
    assert plan["half_width_95_deg"] == pytest.approx(0.5 * (hi - lo), rel=0.2)


def test_the_smallest_sweep_reaches_the_precision_and_one_scan_fewer_does_not(
    tmp_path: Path,
) -> None:
    protocol = ["--thickness-mm", "2.5", "--lever-arm-mm", "300"]
    plan = _plan(tmp_path, *protocol, "--tip-error-mm", "0.05")
    assert plan["tip_error_95_mm"] <= 0.05
    fewer = _plan(tmp_path, *protocol, "--scans", str(plan["n_scans"] - 1))
    assert fewer["tip_error_95_mm"] > 0.05


def test_a_plan_needs_a_protocol_or_a_calibration(capsys: Any) -> None:
    assert main(["plan"]) == 2
    assert "--thickness-mm" in capsys.readouterr().err
    assert main(["plan", "--thickness-mm", "2.5", "--tip-error-mm", "0.1"]) == 2
    assert "lever_arm" in capsys.readouterr().err
