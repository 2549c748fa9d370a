"""End to end: digital-twin verification studies rendered to DICOM, measured and verified.

Truth comes from truth.json (the twin's planned poses and the exact errors a perfect detector
would report), never from the pipeline under test.
"""

from __future__ import annotations

import json
import math
import shutil
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from needlect import frames
from needlect import robot as rb
from needlect.app.cli import main
from needlect.app.pipeline import verify_study
from needlect.errors import InvalidInputError, ManifestError
from needlect.outputs.report import result_record
from needlect.synth.checks import CheckGeometry, verification_plan
from needlect.synth.render import RenderOptions
from needlect.synth.study import StudyWriteOptions, write_study
from needlect.synth.twin import TwinSetup

THETA = -10.08
ROBOT = rb.default_robot()
GEOMETRY = CheckGeometry(rows=128, cols=128, pixel_mm=0.8)
WRITE = StudyWriteOptions(render=RenderOptions(noise_hu=20.0), seed=3)
VERDICT_KEYS = {
    "kind",
    "max_position_error_mm",
    "max_angle_error_deg",
    "tolerance_mm",
    "tolerance_deg",
    "within_tolerance",
    "scans",
}
SCAN_KEYS = {
    # calibrate's per-scan measurement fields
    "series_uid",
    "series_number",
    "path",
    "label",
    "z_ct_mm",
    "tip_mm",
    "root_mm",
    "direction",
    "ideal_direction",
    "angle_error_deg",
    "warnings",
    "error",
    # verification
    "commanded_d_mm",
    "measured_d_mm",
    "position_error_mm",
    "position_error_d_mm",
    "within_tolerance",
}


def _setup(est: float | None) -> TwinSetup:
    return TwinSetup(THETA, est, ROBOT, render_length_mm=60.0)


def _write(root: Path, kind: str, axis: str, est: float | None, stop: float, step: float) -> Path:
    plan = verification_plan(_setup(est), kind, axis, GEOMETRY, stop=stop, step=step, seed=1)
    write_study(plan, root, WRITE)
    return root


@pytest.fixture(scope="module")
def studies(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("verify")
    specs = {
        "pos_comp": ("position-check", "y_d", THETA, 200.0, 100.0),
        "pos_unc": ("position-check", "y_d", None, 200.0, 100.0),
        "posx_unc": ("position-check", "x_d", None, 100.0, 50.0),
        "phia_comp": ("posture-check", "phi_a", THETA, 80.0, 40.0),
        "phia_unc": ("posture-check", "phi_a", None, 80.0, 40.0),
        "phib_unc": ("posture-check", "phi_b", None, 10.0, 10.0),
    }
    return {name: _write(tmp / name, *spec) for name, spec in specs.items()}


@pytest.fixture(scope="module")
def verified(studies: dict[str, Path]) -> dict[str, dict[str, Any]]:
    return {name: result_record(verify_study(path)) for name, path in studies.items()}


def _truth(study: Path) -> dict[str, Any]:
    return json.loads((study / "truth.json").read_text())


# --------------------------------------------------------------------------- the verdicts
@pytest.mark.parametrize("name", ["pos_comp", "phia_comp"])
def test_compensated_runs_stay_within_tolerance(name: str, verified: dict[str, Any]) -> None:
    doc = verified[name]
    assert doc["within_tolerance"] is True
    assert doc["ok"] is True
    if doc["kind"] == "position-check":
        assert doc["max_position_error_mm"] < 1.0  # far inside 2.5 mm
    assert doc["max_angle_error_deg"] < 0.3  # far inside 1.43°
    assert all(s["within_tolerance"] for s in doc["scans"])


@pytest.mark.parametrize("name", ["pos_unc", "posx_unc", "phia_unc", "phib_unc"])
def test_uncompensated_runs_leave_tolerance(name: str, verified: dict[str, Any]) -> None:
    doc = verified[name]
    assert doc["ok"] is True  # the measurement succeeded; only the verdict is negative
    assert doc["within_tolerance"] is False
    assert not all(s["within_tolerance"] for s in doc["scans"])


@pytest.mark.parametrize("name", ["pos_comp", "pos_unc", "posx_unc"])
def test_position_errors_match_truth(name: str, studies: dict[str, Path], verified: Any) -> None:
    doc, truth = verified[name], _truth(studies[name])
    tscans = truth["scans"]
    assert doc["max_position_error_mm"] == pytest.approx(
        truth["exact_max_position_error_mm"], abs=0.5
    )
    d_from_ct = frames.doctor_from_ct()
    tip0 = np.array(tscans[0]["tip_ct_mm"])
    for s, t in zip(doc["scans"], tscans, strict=True):
        assert s["position_error_mm"] == pytest.approx(t["exact_position_error_mm"], abs=0.5)
        # the measured doctor-frame position is the reference command plus the true tip motion
        expect = np.array(tscans[0]["commanded_d_mm"]) + d_from_ct @ (
            np.array(t["tip_ct_mm"]) - tip0
        )
        np.testing.assert_allclose(s["measured_d_mm"], expect, atol=0.5)
        assert s["commanded_d_mm"] == pytest.approx(t["commanded_d_mm"])
        np.testing.assert_allclose(s["tip_mm"], t["tip_ct_mm"], atol=0.6)


def test_uncompensated_y_move_error_is_the_rotation_chord(verified: Any) -> None:
    # moving 200 mm along Y_D with the robot turned by θ: |error| = 2·200·sin(|θ|/2) (Fig. 13)
    chord = 2.0 * 200.0 * math.sin(math.radians(abs(THETA)) / 2.0)
    assert verified["pos_unc"]["max_position_error_mm"] == pytest.approx(chord, abs=0.5)
    last = verified["pos_unc"]["scans"][-1]
    # the move lands at Rz(θ)·(0, 200, 0): error (-200 sin θ, 200 (cos θ - 1), 0) in Σ_D
    th = math.radians(THETA)
    expect = [-200.0 * math.sin(th), 200.0 * (math.cos(th) - 1.0), 0.0]
    np.testing.assert_allclose(last["position_error_d_mm"], expect, atol=0.5)


@pytest.mark.parametrize("name", ["phia_comp", "phia_unc", "phib_unc"])
def test_angle_errors_match_truth(name: str, studies: dict[str, Path], verified: Any) -> None:
    doc, truth = verified[name], _truth(studies[name])
    for s, t in zip(doc["scans"], truth["scans"], strict=True):
        assert s["angle_error_deg"] == pytest.approx(t["exact_angle_error_deg"], abs=0.2)
        np.testing.assert_allclose(s["direction"], t["direction_ct"], atol=4e-3)
    assert doc["max_angle_error_deg"] == pytest.approx(truth["exact_max_angle_error_deg"], abs=0.2)


def test_posture_check_verifies_angles_only(verified: Any) -> None:
    doc = verified["phia_unc"]
    assert doc["max_position_error_mm"] is None
    assert all(s["commanded_d_mm"] is None and s["position_error_mm"] is None for s in doc["scans"])
    # φ_A = ±80° turned by θ about the vertical: 2·asin(sin 80° · sin(|θ|/2)) (Fig. 16)
    expect = math.degrees(
        2.0 * math.asin(math.sin(math.radians(80.0)) * math.sin(math.radians(abs(THETA)) / 2.0))
    )
    assert doc["max_angle_error_deg"] == pytest.approx(expect, abs=0.2)
    assert doc["scans"][2]["phi_a_deg"] == 0.0
    assert doc["scans"][2]["within_tolerance"] is True  # a vertical needle is not turned


def test_summary_says_when_a_direction_is_known_only_to_a_bound(studies: dict[str, Path]) -> None:
    """A scan whose direction across the slices carries a bound (a needle seen by one gapped
    slice: ``direction_bias_bound_deg`` with its warning) qualifies the eq. 24 verdict in the
    verification's summary as in the calibration's."""
    from needlect.outputs.summary import format_verification

    result = verify_study(studies["phia_unc"])
    assert "known only to within" not in format_verification(result)
    s = result.scans[1]
    assert s.measurement is not None
    bounded = replace(s, measurement=replace(s.measurement, direction_bias_bound_deg=1.9))
    result = replace(result, scans=(result.scans[0], bounded, *result.scans[2:]))
    lines = format_verification(result).splitlines()
    at = next(i for i, line in enumerate(lines) if line.startswith("angle error (eq. 24)"))
    assert lines[at + 1 : at + 3] == [
        "  scan 2's direction across the slices is known only to within 1.90° (see its warnings);",
        "  its angle error is farther than that from the 1.43° tolerance, so the bound does not "
        "change the verdict",
    ]


def test_json_has_the_contract_keys(verified: Any) -> None:
    for doc in verified.values():
        assert set(doc) >= VERDICT_KEYS
        assert doc["tolerance_mm"] == 2.5
        assert doc["tolerance_deg"] == pytest.approx(math.degrees(math.asin(0.025)))
        for s in doc["scans"]:
            assert set(s) >= SCAN_KEYS
        assert doc["warnings"] == []  # one frame of reference (the twin's study)


# --------------------------------------------------------------------------- the plans
def test_plan_keeps_every_needle_inside_its_scan() -> None:
    plan = verification_plan(_setup(None), "posture-check", "phi_a", GEOMETRY, stop=80, step=80)
    n_slices = []
    for scan in plan.scans:
        g = scan.geometry
        (needle,) = scan.needles
        for p in (needle.tip, needle.root):
            for k, (c, fov) in enumerate(zip(g.center_xy_mm, g.fov_mm[::-1], strict=True)):
                assert abs(p[k] - c) <= 0.5 * fov - GEOMETRY.edge_margin_mm + 0.5
            z0, z1 = g.z_range_mm
            assert z0 + 1.5 * GEOMETRY.thickness_mm < p[2] < z1 - 1.5 * GEOMETRY.thickness_mm
        n_slices.append(g.n_slices)
    # uncompensated, φ_A = ±80° is turned partly along z: those scans need more slices
    assert n_slices[0] > n_slices[1] and n_slices[2] > n_slices[1]
    assert "commanded_d_mm" not in plan.scans[0].manifest
    assert "ideal_direction_ct" in plan.scans[0].manifest


def test_plan_rejects_a_needle_larger_than_the_image() -> None:
    small = replace(GEOMETRY, rows=64, cols=64)
    with pytest.raises(InvalidInputError, match="field of view"):
        verification_plan(_setup(THETA), "position-check", "y_d", small)


def test_plan_rejects_wrong_axis() -> None:
    with pytest.raises(InvalidInputError, match="--axis"):
        verification_plan(_setup(THETA), "posture-check", "y_d", GEOMETRY)


# --------------------------------------------------------------------------- failures
def test_a_failed_scan_is_reported_and_the_rest_verified(tmp_path: Path) -> None:
    plan = verification_plan(_setup(THETA), "position-check", "x_d", GEOMETRY, stop=40, step=20)
    empty = replace(plan.scans[0], needles=())  # the first scan shows no needle
    plan = replace(plan, scans=(empty, *plan.scans[1:]))
    write_study(plan, tmp_path / "s", WRITE)
    code = main(["verify", str(tmp_path / "s"), "--out", str(tmp_path / "o")])
    assert code == 3
    doc = json.loads((tmp_path / "o" / "verification.json").read_text())
    assert doc["ok"] is False and doc["within_tolerance"] is False
    first, second, third = doc["scans"]
    assert first["error"] and first["position_error_mm"] is None
    # the reference is the first measured scan
    assert doc["reference_scan"].startswith("#2")
    assert second["position_error_mm"] == 0.0
    assert third["position_error_mm"] < 1.0
    np.testing.assert_allclose(
        np.subtract(third["measured_d_mm"], second["measured_d_mm"]), [20.0, 0.0, 0.0], atol=0.5
    )


def test_verify_refuses_an_offset_sweep(tmp_path: Path) -> None:
    text = 'kind = "offset-sweep"\n[[scan]]\npath = "a"\ny_w_mm = 0\n'
    (tmp_path / "study.toml").write_text(text)
    (tmp_path / "a").mkdir()
    with pytest.raises(ManifestError, match="needs a position-check or posture-check"):
        verify_study(tmp_path)
    assert main(["verify", str(tmp_path)]) == 2


# --------------------------------------------------------------------------- the CLI
@pytest.fixture(scope="module")
def cli_study(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("cli") / "study"
    args = ["synth", str(out), "--kind", "position-check", "--uncompensated"]
    args += ["--rows", "128", "--cols", "128", "--needle-length-mm", "60"]
    args += ["--stop", "40", "--step", "20", "--slices", "8"]
    assert main(args) == 0
    return out


def test_synth_writes_the_manifest_fields(cli_study: Path) -> None:
    import tomllib

    manifest = tomllib.loads((cli_study / "study.toml").read_text())
    assert manifest["kind"] == "position-check"
    scans = manifest["scan"]
    assert [s["commanded_d_mm"][1] for s in scans] == pytest.approx([-100.0, -80.0, -60.0])
    assert all(s["phi_a_deg"] == 0.0 and s["phi_b_deg"] == 0.0 for s in scans)
    truth = _truth(cli_study)
    assert truth["compensated"] is False and truth["theta_r_deg"] == THETA


def test_cli_json_to_stdout_and_exit_0_outside_tolerance(
    cli_study: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(["verify", str(cli_study), "--out", str(tmp_path), "--json", "-"])
    out = capsys.readouterr()
    assert code == 0  # measured fine; the verdict is in the JSON
    doc = json.loads(out.out)  # stdout is only JSON
    assert set(doc) >= VERDICT_KEYS
    assert doc["within_tolerance"] is False
    assert doc["max_position_error_mm"] == pytest.approx(
        _truth(cli_study)["exact_max_position_error_mm"], abs=0.5
    )
    assert "verdict: OUTSIDE TOLERANCE" in out.err
    assert doc["provenance"]["options"]["tolerance_mm"] is None
    assert json.loads((tmp_path / "verification.json").read_text()) == doc


def test_cli_tolerance_options_and_manifest_tolerance(
    cli_study: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["verify", str(cli_study), "--out", str(tmp_path), "--tolerance-mm", "50"]) == 0
    doc = json.loads((tmp_path / "verification.json").read_text())
    assert doc["tolerance_mm"] == 50.0 and doc["within_tolerance"] is True
    assert "verdict: WITHIN TOLERANCE" in capsys.readouterr().out
    # a manifest tolerance applies when no option is given, and the option overrides it
    copy = tmp_path / "copy"
    shutil.copytree(cli_study, copy, ignore=shutil.ignore_patterns("needlect"))
    text = (cli_study / "study.toml").read_text()
    (copy / "study.toml").write_text(
        text.replace('kind = "position-check"', 'kind = "position-check"\ntolerance_mm = 40.0')
    )
    assert main(["verify", str(copy), "--json", str(tmp_path / "m.json")]) == 0
    assert json.loads((tmp_path / "m.json").read_text())["tolerance_mm"] == 40.0
    main(["verify", str(copy), "--tolerance-mm", "2.5", "--json", str(tmp_path / "m.json")])
    assert json.loads((tmp_path / "m.json").read_text())["within_tolerance"] is False


@pytest.mark.parametrize(
    "args",
    [
        ["verify", "{study}", "--tolerance-mm", "-1"],
        ["verify", "{study}", "--tolerance-deg", "nan"],
        ["verify", "{missing}"],
        ["synth", "{new}", "--kind", "posture-check", "--axis", "y_d"],
        ["synth", "{new}", "--kind", "position-check", "--rows", "32", "--cols", "32"],
    ],
)
def test_cli_invalid_input_exits_2(
    args: list[str], cli_study: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    fill = {"study": str(cli_study), "missing": str(tmp_path / "nope"), "new": str(tmp_path / "n")}
    code = main([a.format(**fill) for a in args])
    err = capsys.readouterr().err
    assert code == 2
    assert "error:" in err and "Traceback" not in err


def test_rerun_recording_has_errors_and_tolerance(cli_study: Path, tmp_path: Path) -> None:
    from tests.helpers.rrd import column as column_of
    from tests.helpers.rrd import read_rrd

    rrd = tmp_path / "v.rrd"
    assert main(["verify", str(cli_study), "--out", str(tmp_path), "--rrd", str(rrd)]) == 0
    doc = json.loads((tmp_path / "verification.json").read_text())
    batches = read_rrd(rrd)

    def column(entity: str, name: str) -> list[Any]:
        return column_of(batches[entity], name)

    errors = [v[0] for v in column("/position/error_mm", "Scalars:scalars")]
    np.testing.assert_allclose(errors, [s["position_error_mm"] for s in doc["scans"]], atol=1e-9)
    tol = [v[0] for v in column("/position/tolerance_mm", "Scalars:scalars")]
    assert tol == [2.5] * len(doc["scans"])
    assert [v[0] for v in column("/position/tolerance_lo_mm", "Scalars:scalars")] == [-2.5] * 3
    for i, s in enumerate(doc["scans"]):
        (strips,) = column(f"/ct/scan_{i:02d}/needle/axis", "LineStrips3D:strips")
        np.testing.assert_allclose(strips[0], [s["root_mm"], s["tip_mm"]], atol=1e-4)
        (ideal,) = column(f"/ct/scan_{i:02d}/ideal", "LineStrips3D:strips")
        np.testing.assert_allclose(ideal[0][1], s["tip_mm"], atol=1e-4)
    (summary,) = column("/summary", "TextDocument:text")
    text = str(summary[0]) if isinstance(summary, list) else str(summary)
    # the study's notes and the scans' warnings are in the summary, as in the terminal's
    assert all(n in text for n in doc["notes"])
    # (informational notes, such as a clipped needle, under the notes, not the warnings)
    assert ("## Warnings" in text) == any(
        len(s["warnings"]) > len(s["notes"]) for s in doc["scans"]
    )
    assert "## Notes" in text or not any(s["notes"] for s in doc["scans"])


def test_twin_sweep_recovers_theta_r(tmp_path: Path) -> None:
    from needlect.app.pipeline import calibrate_study
    from needlect.synth.checks import twin_sweep_plan

    plan = twin_sweep_plan(_setup(None), GEOMETRY, stop_mm=200.0, step_mm=100.0, seed=2)
    assert [s.manifest["y_w_mm"] for s in plan.scans] == [0.0, 100.0, 200.0]
    write_study(plan, tmp_path / "sweep", WRITE)
    fit = calibrate_study(tmp_path / "sweep").fit
    assert fit is not None
    assert fit.theta_r_deg == pytest.approx(THETA, abs=0.1)


def test_the_3d_view_labels_one_scans_needle(cli_study: Path, tmp_path: Path) -> None:
    # a label per scan ("tip", "root", "ideal") stacks into a block over the needles: only the
    # first measured scan keeps its labels in the opening view
    from needlect.outputs.review.verification import VerificationRecording

    rec = VerificationRecording(rrd_path=tmp_path / "v.rrd")
    result = verify_study(cli_study, observer=rec.observe)
    blueprint = rec.blueprint(result)
    rec.abort()

    def views(container: Any) -> Any:
        for item in getattr(container, "contents", []):
            if hasattr(item, "origin"):
                yield item
            else:
                yield from views(item)

    (view3d,) = [v for v in views(blueprint.root_container) if type(v).__name__ == "Spatial3DView"]
    quiet = set(view3d.visualizer_overrides or {})
    measured = [s.scan.index for s in result.scans if s.measurement is not None]
    assert len(measured) > 2
    first, *rest = measured
    for k in rest:
        assert {f"/ct/scan_{k:02d}/needle/tip", f"/ct/scan_{k:02d}/needle/root"} <= quiet
        assert f"/ct/scan_{k:02d}/ideal" in quiet
    assert not any(path.startswith(f"/ct/scan_{first:02d}/") for path in quiet)
