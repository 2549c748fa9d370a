"""Hardening (issue 6): valid input whose measurement fails, through the CLI in a subprocess.

No needle, two needle-like objects, a needle leaving the field of view, and sweeps that cannot
be fitted: the exit code is 3 (or 0 with a warning for a needle cut by the field of view), the
scan or the reason is named on stderr, and the result file is complete and says what failed.
"""

from __future__ import annotations

import json
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from needlect.errors import EXIT_INVALID_INPUT, EXIT_MEASUREMENT_FAILED
from needlect.synth.phantom import Needle
from needlect.synth.study import PlannedScan, WrittenStudy
from tests.helpers.hardening import assert_fails, run_cli
from tests.helpers.studies import copy_study, small_sweep_with


def _shifted(n: Needle, dx_mm: tuple[float, float, float]) -> Needle:
    return replace(
        n, tip_mm=tuple(np.add(n.tip_mm, dx_mm)), root_mm=tuple(np.add(n.root_mm, dx_mm))
    )


def _no_needle(s: PlannedScan) -> PlannedScan:
    return replace(s, needles=())


def _two_needles(s: PlannedScan) -> PlannedScan:
    n = s.needles[0]
    return replace(s, needles=(n, _shifted(n, (40.0, 0.0, 0.0))))


def _needle_out_of_fov(s: PlannedScan) -> PlannedScan:
    """The needle's root is pulled 200 mm further out, well beyond the top of the image."""
    n = s.needles[0]
    d = np.subtract(n.root_mm, n.tip_mm)
    d /= np.linalg.norm(d)
    return replace(s, needles=(replace(n, root_mm=tuple(np.add(n.root_mm, 200.0 * d))),))


def _result(tmp_path: Path) -> dict:  # type: ignore[type-arg]
    doc = json.loads((tmp_path / "out" / "calibration.json").read_text())
    assert isinstance(doc, dict)
    return doc


def test_scan_without_needle(tmp_path: Path) -> None:
    root = small_sweep_with(tmp_path / "study", {1: _no_needle}).root
    run = run_cli("calibrate", root, "--out", tmp_path / "out")
    assert_fails(run, EXIT_MEASUREMENT_FAILED, "[[scan]] #2", "no needle")
    doc = _result(tmp_path)
    assert doc["ok"] is False
    assert doc["scans"][1]["error"] is not None and "no needle" in doc["scans"][1]["error"]
    assert doc["scans"][1]["z_ct_mm"] is None and not doc["scans"][1]["used_in_fit"]
    # the sweep is still fitted from the other four scans
    assert doc["n_used"] == 4 and doc["theta_r_deg"] == pytest.approx(-10.08, abs=0.5)


def test_scan_with_two_needles(tmp_path: Path) -> None:
    root = small_sweep_with(tmp_path / "study", {1: _two_needles}).root
    run = run_cli("calibrate", root, "--out", tmp_path / "out")
    assert_fails(run, EXIT_MEASUREMENT_FAILED, "[[scan]] #2", "two needle-like objects")
    doc = _result(tmp_path)
    assert doc["ok"] is False and "two needle-like" in doc["scans"][1]["error"]


def test_needle_leaving_the_field_of_view_is_flagged(tmp_path: Path) -> None:
    root = small_sweep_with(tmp_path / "study", {1: _needle_out_of_fov}).root
    run = run_cli("calibrate", root, "--out", tmp_path / "out", "--json", "-")
    assert run.returncode == 0 and "Traceback" not in run.stderr, run.stderr
    assert re.search(r"scan 2: needle touches the edge of the field of view", run.stderr)
    doc = json.loads(run.stdout)
    assert any("edge of the field of view" in w for w in doc["scans"][1]["warnings"])
    assert not any("edge of the field" in w for s in doc["scans"][2:] for w in s["warnings"])


def _manifest_scans(root: Path) -> tuple[str, list[str]]:
    text = (root / "study.toml").read_text()
    head, *scans = text.split("[[scan]]")
    return head, scans


def test_fewer_than_three_scans(small_sweep: WrittenStudy, tmp_path: Path) -> None:
    root = copy_study(small_sweep, tmp_path / "study")
    head, scans = _manifest_scans(root)
    (root / "study.toml").write_text(head + "[[scan]]" + "[[scan]]".join(scans[:2]))
    run = run_cli("calibrate", root, "--out", tmp_path / "out")
    # a manifest no sweep can be fitted from: refused before anything is measured
    assert_fails(run, EXIT_INVALID_INPUT, "needs at least 3 [[scan]] entries", "got 2")
    assert not (tmp_path / "out").exists()


def test_fewer_than_three_measured_scans(tmp_path: Path) -> None:
    edits = {i: _no_needle for i in (1, 2, 3)}
    root = small_sweep_with(tmp_path / "study", edits).root
    run = run_cli("calibrate", root, "--out", tmp_path / "out")
    assert_fails(
        run,
        EXIT_MEASUREMENT_FAILED,
        "[[scan]] #2",
        "[[scan]] #3",
        "[[scan]] #4",
        "got 2",
        "3 of 5 scans had no measurement",
    )


def test_all_y_w_equal(small_sweep: WrittenStudy, tmp_path: Path) -> None:
    root = copy_study(small_sweep, tmp_path / "study")
    text = (root / "study.toml").read_text()
    (root / "study.toml").write_text(re.sub(r"y_w_mm = [0-9.]+", "y_w_mm = 10.0", text))
    run = run_cli("calibrate", root, "--out", tmp_path / "out")
    assert_fails(run, EXIT_INVALID_INPUT, "every [[scan]] has y_w_mm = 10", "moves the needle")
    assert not (tmp_path / "out").exists()


def test_slope_of_one_or_more(small_sweep: WrittenStudy, tmp_path: Path) -> None:
    """y_W written in cm instead of mm: the slope is ~1.75 and asin has no answer."""
    root = copy_study(small_sweep, tmp_path / "study")
    text = (root / "study.toml").read_text()
    (root / "study.toml").write_text(
        re.sub(r"y_w_mm = ([0-9.]+)", lambda m: f"y_w_mm = {float(m.group(1)) / 10}", text)
    )
    run = run_cli("calibrate", root, "--out", tmp_path / "out")
    assert_fails(run, EXIT_MEASUREMENT_FAILED, "θ_r not determined", "|a| >= 1")
    doc = _result(tmp_path)
    assert doc["theta_r_deg"] is None and doc["slope"] is None and doc["ok"] is False
