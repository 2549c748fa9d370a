import math
import subprocess
import sys

import numpy as np
import pytest

from needlect import __version__
from needlect.app.cli import main
from needlect.calibrate import angle_error_deg
from tests.helpers.studies import copy_study


def test_version(capsys):
    assert main(["--version"]) == 0
    assert __version__ in capsys.readouterr().out


def test_help_lists_exit_codes(capsys):
    assert main(["--help"]) == 0
    out = capsys.readouterr().out
    assert "exit codes" in out and "3" in out


def test_no_command_is_usage_error(capsys):
    assert main([]) == 2


def test_a_mistyped_command_names_the_one_meant(capsys):
    commands = "'calibrate', 'verify', 'compensate', 'plan', 'inspect', 'synth', 'batch', "
    commands += "'trend', 'snapshot'"
    assert main(["calibrat", "sweep"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err == [
        "usage: needlect [-h] [--version] COMMAND ...",
        "needlect: error: argument COMMAND: invalid choice: 'calibrat' (did you mean calibrate? "
        f"choose from {commands})",
    ]
    assert main(["inspekt", "sweep"]) == 2
    assert "(did you mean inspect? choose from " in capsys.readouterr().err
    # nothing close: the choices alone
    assert main(["frobnicate"]) == 2
    assert f"invalid choice: 'frobnicate' (choose from {commands})\n" in capsys.readouterr().err


def test_module_entry_point_runs():
    proc = subprocess.run(
        [sys.executable, "-m", "needlect", "--version"], capture_output=True, text=True, check=False
    )
    assert proc.returncode == 0
    assert proc.stdout.strip() == f"needlect {__version__}"


def test_calibrating_a_plain_study_imports_neither_pydicom_nor_scipy(small_sweep, tmp_path):
    """The start-up budget (issue 5): a study of plain uncompressed files is read by
    needlect.io.dicomraw and fitted with needlect.tdist, so `calibrate` does not pay for importing
    pydicom (its decoder plugins) or scipy.special (a fifth of the run each, here).  (The bundled
    demo study is JPEG-LS compressed, so it does import pydicom.)"""
    study = small_sweep.root
    code = (
        "import sys; from needlect.app.cli import main; "
        f"rc = main(['calibrate', {str(study)!r}, '--out', {str(tmp_path)!r}, '--jobs', '1']); "
        "print(rc, sorted(m for m in ('pydicom', 'scipy', 'skimage', 'rerun') if m in sys.modules))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == "0 []", out.stdout + out.stderr


def _needlect(*args, **kw):
    return subprocess.run(
        [sys.executable, "-m", "needlect", *args], capture_output=True, text=True, check=False, **kw
    )


def test_the_fast_exit_loses_no_output_and_keeps_the_exit_code(small_sweep, tmp_path):
    """The command leaves without the interpreter's teardown (cli.run): all of stdout, all of
    stderr and the result files are there, and the exit code is the command's."""
    import json

    proc = _needlect("calibrate", str(small_sweep.root), "--out", str(tmp_path), "--json", "-")
    assert proc.returncode == 0, proc.stderr
    printed = json.loads(proc.stdout)  # the whole document, flushed
    written = json.loads((tmp_path / "calibration.json").read_text())
    assert printed["theta_r_deg"] == written["theta_r_deg"]
    assert len(printed["scans"]) == len(small_sweep.series_files)
    bad = _needlect("calibrate", str(tmp_path / "missing"))
    assert bad.returncode == 2
    assert "missing" in bad.stderr and "Traceback" not in bad.stderr


def test_a_recording_is_complete_after_the_orderly_exit(small_sweep, tmp_path):
    """With --rrd Rerun is imported, so the command takes Python's orderly exit (Rerun's exit
    hooks run); the recording is whole and holds the logged θ_r."""
    from rerun.chunk import RrdReader

    rrd = tmp_path / "cal.rrd"
    proc = _needlect("calibrate", str(small_sweep.root), "--out", str(tmp_path), "--rrd", str(rrd))
    assert proc.returncode == 0, proc.stderr
    paths = {chunk.entity_path for chunk in RrdReader(rrd).stream()}
    assert "/summary" in paths, sorted(paths)


def test_a_profiled_command_still_writes_its_profile(tmp_path):
    """A profiler watching the command needs the orderly exit to write its output."""
    out = tmp_path / "cli.prof"
    proc = subprocess.run(
        [sys.executable, "-m", "cProfile", "-o", str(out), "-m", "needlect", "--version"],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert out.is_file() and out.stat().st_size > 0


def test_a_gapped_thick_study_is_fitted_through_the_slice_profile(tmp_path, capsys):
    """End to end, with the workers: a gapped 5 mm study's calibration.json says the line came
    from the slice-profile fit (its FWHM, each scan's z under it) and θ_r is within the 5 mm
    target of the study's truth."""
    import json

    study = tmp_path / "gapped"
    args = [
        "synth", str(study), "--theta-r-deg", "-7.0", "--thickness-mm", "5", "--spacing-mm",
        "6.25", "--slices", "8", "--ssp", "triangle", "--noise-hu", "10", "--seed", "3",
    ]  # fmt: skip
    assert main(args) == 0
    out = tmp_path / "out"
    capsys.readouterr()
    assert main(["calibrate", str(study), "--out", str(out), "--jobs", "2"]) == 0
    printed = capsys.readouterr().out
    result = json.loads((out / "calibration.json").read_text(encoding="utf-8"))
    # the summary shows each scan's depth under the profile with its own standard error
    lines = printed.splitlines()
    header = next(i for i, line in enumerate(lines) if line.startswith("#   y_W mm"))
    assert "z_sub mm  ±se    z_fit mm  ±se    resid mm" in lines[header]
    for line, s in zip(lines[header + 2 :], result["scans"], strict=False):
        # cells: #, y_W, series, slice, n_sl, z_slice, z_sub, ±se, z_fit, ±se, resid, ...
        row = line.split()
        assert float(row[8]) == pytest.approx(s["z_ct_fit_mm"], abs=5e-4)
        assert float(row[9]) == pytest.approx(s["z_ct_fit_se_mm"], abs=5e-4)
    correction = result["slice_phase_correction"]
    assert correction["applied"] and correction["harmonics_mm"] == []
    assert 4.0 < correction["profile_fwhm_mm"] < 8.0
    assert "slice-profile model" in correction["detail"]
    assert abs(result["theta_r_deg"] + 7.0) < 0.05
    lo, hi = result["theta_r_ci95_deg"]
    assert lo <= -7.0 <= hi
    assert all(s["z_ct_fit_mm"] is not None for s in result["scans"])
    se = [s["z_ct_fit_se_mm"] for s in result["scans"]]
    assert all(v is None or v > 0 for v in se) and sum(v is not None for v in se) >= 9
    # each scan's axis after the sweep: moved along z by the correction of its depth, it is
    # closer to the true needle than the scan's own (whose depth is off across the gap); a scan
    # the signals place only loosely (seen in one clipped slice) says so by its z SE
    truth = json.loads((study / "truth.json").read_text(encoding="utf-8"))["scans"]
    own, fitted = [], []
    for s, t in zip(result["scans"], truth, strict=True):
        assert s["tip_fit_mm"][:2] == s["tip_mm"][:2] and s["root_fit_mm"][:2] == s["root_mm"][:2]
        assert s["tip_fit_mm"][2] - s["tip_mm"][2] == pytest.approx(
            s["root_fit_mm"][2] - s["root_mm"][2], abs=1e-9
        )
        own.append(math.dist(s["tip_mm"], t["tip_mm"]))
        fitted.append(math.dist(s["tip_fit_mm"], t["tip_mm"]))
        z_off = abs(s["tip_fit_mm"][2] - t["tip_mm"][2])
        if s["z_ct_fit_se_mm"] < 0.2:
            assert fitted[-1] < 0.3, (s["y_w_mm"], fitted[-1])
        else:
            assert z_off < 3.0 * s["z_ct_fit_se_mm"], (s["y_w_mm"], z_off, s["z_ct_fit_se_mm"])
    rms = [math.sqrt(sum(e * e for e in errs) / len(errs)) for errs in (own, fitted)]
    assert rms[0] > 0.5 and rms[1] < 0.5 * rms[0], rms
    assert sum(s["z_ct_fit_se_mm"] < 0.2 for s in result["scans"]) >= 8
    # a needle in one slice (near a plane) may rise unseen there, and its scan says by how much
    # at most; one the next slice sees as well is placed by the ratio and is not warned of
    unseen = ["seen by that slice alone" in " ".join(s["warnings"]) for s in result["scans"]]
    assert 3 <= sum(unseen) <= len(unseen) - 3
    bounds = [s["direction_bias_bound_deg"] for s in result["scans"]]
    assert [b is not None for b in bounds] == unseen
    assert f"  {sum(unseen)} of 11 scans' directions across the slices are known only" in printed

    # in one process with a recording: the same result, and the sweep plot shows the corrected
    # z the line was fitted to beside the scans' own (and the residuals are of the corrected z)
    out1 = tmp_path / "out1"
    rrd = out1 / "r.rrd"
    args = ["calibrate", str(study), "--out", str(out1), "--jobs", "1", "--rrd", str(rrd)]
    assert main(args) == 0
    again = json.loads((out1 / "calibration.json").read_text(encoding="utf-8"))
    assert again["theta_r_deg"] == result["theta_r_deg"] and again["scans"] == result["scans"]
    from needlect.outputs.review.timelines import TIMELINE_MM
    from tests.helpers.rrd import column, read_rrd

    ents = read_rrd(rrd)
    y = [int(s["y_w_mm"]) for s in result["scans"]]
    for entity, key in (("/sweep/z_ct_fit_mm", "z_ct_fit_mm"), ("/sweep/z_ct_mm", "z_ct_mm")):
        assert column(ents[entity], TIMELINE_MM) == y
        logged = [v[0] for v in column(ents[entity], "Scalars:scalars")]
        assert logged == pytest.approx([s[key] for s in result["scans"]], abs=1e-9)
    # the 3-D view shows each scan's axis after the sweep beside its own
    for k, s in enumerate(result["scans"]):
        strips = column(ents[f"/ct/scan_{k:02d}/needle/axis_fit"], "LineStrips3D:strips")
        assert np.array(strips).reshape(2, 3) == pytest.approx(
            np.array([s["root_fit_mm"], s["tip_fit_mm"]]), abs=1e-5
        )
    res = [v[0] for v in column(ents["/residuals/residual_mm"], "Scalars:scalars")]
    line = [result["slope"] * s["y_w_mm"] + result["intercept_mm"] for s in result["scans"]]
    fitted_z = [s["z_ct_fit_mm"] for s in result["scans"]]
    assert res == pytest.approx([z - zl for z, zl in zip(fitted_z, line, strict=True)])


def test_the_paper_rule_on_a_tilted_stack_says_it_does_not_apply(small_sweep, tmp_path, capsys):
    """The paper's slice rule gives the z of one slice: on a gantry-tilted stack the sweep's
    vertical needle crosses many slices (each scan's ``rise_spacings``), the rule's z jumps
    between them, and `--method paper` says its θ_r is not meaningful there (the JSON's
    top-level ``warnings``, the summary and the review's Markdown); the default method gives
    θ_r and no warning, and on an untilted stack the paper's method gives no warning either."""
    import json

    study = tmp_path / "tilted"
    args = [
        "synth", str(study), "--rows", "160", "--cols", "160", "--pixel-mm", "1.6",
        "--slices", "8", "--thickness-mm", "5", "--spacing-mm", "4", "--tilt-deg", "12",
        "--seed", "4",
    ]  # fmt: skip
    assert main(args) == 0
    capsys.readouterr()
    assert main(["calibrate", str(study), "--method", "paper", "--json", "-", "--jobs", "1"]) == 0
    paper = json.loads(capsys.readouterr().out)
    truth = json.loads((study / "truth.json").read_text(encoding="utf-8"))
    # the vertical needle rises L sin 12° across the slices' 4 mm spacings in every scan
    rise = truth["plan"]["needle_length_mm"] * math.sin(math.radians(12.0)) / 4.0
    assert all(abs(s["rise_spacings"] - rise) < 0.05 * rise for s in paper["scans"])
    (warning,) = paper["warnings"]
    assert "in 11 of 11 scans" in warning and "--method subslice" in warning
    assert main(["calibrate", str(study), "--method", "paper", "--out", str(tmp_path / "p")]) == 0
    assert "warning: the paper's slice rule assumes a needle along the slices" in (
        capsys.readouterr().out
    )
    # and the review's summary (the recording's Markdown) says it too
    from needlect.app.pipeline import calibrate_study
    from needlect.outputs.review.calibration import summary_markdown

    assert f"**Warning:** {warning}." in summary_markdown(calibrate_study(study, method="paper"))
    assert main(["calibrate", str(study), "--json", "-", "--jobs", "1"]) == 0
    subslice = json.loads(capsys.readouterr().out)
    assert subslice["warnings"] == []
    assert abs(subslice["theta_r_deg"] - truth["theta_r_deg"]) < 0.05
    src = copy_study(small_sweep, tmp_path / "untilted")
    assert main(["calibrate", str(src), "--method", "paper", "--json", "-", "--jobs", "1"]) == 0
    untilted = json.loads(capsys.readouterr().out)
    assert untilted["warnings"] == []
    assert all(s["rise_spacings"] < 0.1 for s in untilted["scans"])


def test_the_sweeps_needle_direction_is_in_the_json(small_sweep, tmp_path, capsys):
    """``sweep_direction``: the mean of the used scans' directions, within 0.1° of the truth's
    (the synthetic robot translates its needle without turning it), with its standard error,
    eq. 24 against the commanded vertical and the scans' spread on the pixel grid."""
    import json

    truth = json.loads((small_sweep.root / "truth.json").read_text(encoding="utf-8"))
    true_dir = np.array(truth["scans"][0]["direction"])
    assert all(np.allclose(s["direction"], true_dir) for s in truth["scans"])
    study = copy_study(small_sweep, tmp_path / "s")
    assert main(["calibrate", str(study), "--json", "-", "--jobs", "1"]) == 0
    doc = json.loads(capsys.readouterr().out)
    sd = doc["sweep_direction"]
    assert set(sd) == {
        "direction",
        "direction_se_deg",
        "n_scans",
        "angle_error_deg",
        "grid_phase_resultant",
        "warnings",
    }
    assert sd["n_scans"] == doc["n_used"] == len(doc["scans"])
    assert angle_error_deg(sd["direction"], true_dir) < 0.1
    ideal = doc["scans"][0]["ideal_direction"]
    assert sd["angle_error_deg"] == pytest.approx(angle_error_deg(sd["direction"], ideal))
    assert 0.0 <= sd["direction_se_deg"] < 0.1
    # each scan says where on the pixel grid its needle sits (the sweep's needle is vertical)
    assert all(-0.5 <= s["grid_phase_px"] < 0.5 for s in doc["scans"])


def test_the_motion_check_finds_steps_that_are_not_the_manifests(small_sweep, tmp_path, capsys):
    """A sweep whose manifest says 2 % more y_W than the robot moved: eq. 18's θ_r is off by
    asin(sin θ_r / 1.02) - θ_r, the needle's motion in the CT's horizontal plane shows the
    2 % (``motion_check`` in the JSON, a warning), and θ_r from its x and z slopes is the
    truth's; the same sweep with the right y_W is not flagged."""
    import json
    import re

    truth = json.loads((small_sweep.root / "truth.json").read_text(encoding="utf-8"))
    theta = truth["theta_r_deg"]
    right_study = copy_study(small_sweep, tmp_path / "right")  # the fixture is read-only
    assert main(["calibrate", str(right_study), "--json", "-", "--jobs", "1"]) == 0
    right = json.loads(capsys.readouterr().out)
    assert right["warnings"] == []
    assert abs(right["motion_check"]["step_scale"] - 1.0) < 0.005
    assert abs(right["motion_check"]["theta_r_deg"] - theta) < 0.1
    assert abs(right["motion_check"]["pitch_deg"]) < 0.2  # the synthetic robot moves level

    study = copy_study(small_sweep, tmp_path / "long")
    manifest = study / "study.toml"
    text = manifest.read_text(encoding="utf-8")
    text = re.sub(
        r"^y_w_mm = (\S+)$", lambda m: f"y_w_mm = {1.02 * float(m[1])!r}", text, flags=re.M
    )
    manifest.write_text(text, encoding="utf-8")
    assert main(["calibrate", str(study), "--json", "-", "--jobs", "1"]) == 0
    long = json.loads(capsys.readouterr().out)
    eq18 = math.degrees(math.asin(math.sin(math.radians(theta)) / 1.02))
    assert abs(long["theta_r_deg"] - eq18) < 0.1 < abs(eq18 - theta)
    motion = long["motion_check"]
    assert abs(motion["step_scale"] - 1.0 / 1.02) < 0.003
    assert abs(motion["theta_r_deg"] - theta) < 0.1
    (warning,) = long["warnings"]
    assert "% off nominal" in warning


def test_the_summary_lists_a_warning_that_many_scans_share_once() -> None:
    """Warnings of one kind (their text but the numbers) in three or more scans are one line
    with the scans and each differing number's range; fewer stay a line per scan, and the
    kinds keep the order they first appear in."""
    from needlect.outputs.summary import scan_notes

    notes = [
        (1, "91 needle voxels saturated at 3071 HU (clipped)"),
        (2, "the needle touches the edge of the field of view"),
        (2, "22 needle voxels saturated at 3071 HU (clipped)"),
        (3, "113 needle voxels saturated at 3071 HU (clipped)"),
        (5, "96 needle voxels saturated at 3071 HU (clipped)"),
        (7, "the needle bows 0.6 mm"),
        (9, "the needle bows 1.2 mm"),
    ]
    assert scan_notes(notes) == [
        "  scans 1–3, 5: 22–113 needle voxels saturated at 3071 HU (clipped)",
        "  scan 2: the needle touches the edge of the field of view",
        "  scan 7: the needle bows 0.6 mm",
        "  scan 9: the needle bows 1.2 mm",
    ]
    assert scan_notes([(k, "lies 0.10° off") for k in (1, 2, 4, 5, 6)]) == [
        "  scans 1, 2, 4–6: lies 0.10° off"
    ]


# The patient's LPS from the scanner's frame (an HFS patient's LPS), by hand from the codes'
# words: feet first supine is turned 180° about the vertical, head first prone about the table
# axis, feet first prone about the horizontal across the table; head first decubitus left has
# the patient's left (+x_LPS) down (+y) and posterior (z × y = -x) towards -x.
_PATIENT_FROM_SCANNER = {
    "FFS": lambda v: (-v[0], v[1], -v[2]),
    "HFP": lambda v: (-v[0], -v[1], v[2]),
    "FFP": lambda v: (v[0], -v[1], -v[2]),
    "HFDL": lambda v: (v[1], -v[0], v[2]),
}


@pytest.mark.parametrize("code", sorted(_PATIENT_FROM_SCANNER))
def test_a_sweep_scanned_in_another_position_calibrates_the_same(
    small_sweep, tmp_path, capsys, code
):
    """The small sweep's files rewritten as a scanner writes the same scene with the patient in
    another position: PatientPosition and the patient's LPS (turned by hand).  Read back into
    the scanner's frame, it calibrates as the head first supine original: the same θ_r (eq. 18
    in the patient's LPS would flip its sign feet first), tips and directions, no motion-check
    warning; every scan names its position and says its coordinates were turned."""
    import json

    from pydicom import dcmread

    from tests.helpers.dicom_factory import rewrite

    hfs = copy_study(small_sweep, tmp_path / "hfs")
    assert main(["calibrate", str(hfs), "--json", "-", "--jobs", "1"]) == 0
    want = json.loads(capsys.readouterr().out)
    study = copy_study(small_sweep, tmp_path / code)
    turn = _PATIENT_FROM_SCANNER[code]
    files = [p for p in study.rglob("*") if p.is_file() and p.suffix not in {".toml", ".json"}]
    for path in sorted(files):
        ds = dcmread(path, stop_before_pixels=True)
        ipp = turn([float(v) for v in ds.ImagePositionPatient])
        iop = [float(v) for v in ds.ImageOrientationPatient]
        rewrite(
            path,
            PatientPosition=code,
            ImagePositionPatient=[f"{v:.6f}" for v in ipp],
            ImageOrientationPatient=[f"{v:.6f}" for v in (*turn(iop[:3]), *turn(iop[3:]))],
        )
    assert len(files) >= 5
    assert main(["calibrate", str(study), "--json", "-", "--jobs", "1"]) == 0
    got = json.loads(capsys.readouterr().out)
    assert got["theta_r_deg"] == pytest.approx(want["theta_r_deg"], abs=1e-4)
    assert got["warnings"] == want["warnings"] == []
    for g, w in zip(got["scans"], want["scans"], strict=True):
        assert (g["patient_position"], w["patient_position"]) == (code, "HFS")
        np.testing.assert_allclose(g["tip_mm"], w["tip_mm"], atol=1e-3)
        np.testing.assert_allclose(g["direction"], w["direction"], atol=1e-6)
        assert any(f"(PatientPosition {code})" in m and "turned" in m for m in g["warnings"])


def test_scans_in_two_frames_of_reference_are_warned_of(small_sweep, tmp_path, capsys):
    """The small sweep with its last two scans given another FrameOfReferenceUID (as a second
    exam would): the calibration says which scans lie in which frame, once, at the top."""
    import json

    from pydicom import dcmread

    from tests.helpers.dicom_factory import rewrite

    study = copy_study(small_sweep, tmp_path / "s")
    assert main(["calibrate", str(study), "--json", "-", "--jobs", "1"]) == 0
    doc = json.loads(capsys.readouterr().out)
    last_two = {s["series_uid"] for s in doc["scans"][-2:]}
    files = [p for p in study.rglob("*") if p.is_file() and p.suffix not in {".toml", ".json"}]
    n = 0
    for path in files:
        if dcmread(path, stop_before_pixels=True).SeriesInstanceUID in last_two:
            rewrite(path, FrameOfReferenceUID="1.2.826.0.1.3680043.8.498.1")
            n += 1
    assert n >= 2
    assert main(["calibrate", str(study), "--json", "-", "--jobs", "1"]) == 0
    doc = json.loads(capsys.readouterr().out)
    (warning,) = [w for w in doc["warnings"] if "frames of reference" in w]
    assert "2 frames of reference" in warning
    assert "scans 1–3; scans 4, 5" in warning
