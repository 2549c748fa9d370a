"""Hardening: outputs never replace inputs or special files.

Every output path (``--out``'s result, ``--json``, ``--rrd``, a batch's summary, ``inspect`` and
``compensate --json``) that names an input (the manifest, a DICOM slice, the robot file), a
symbolic link, a device, a FIFO or a folder is refused with exit 2 before anything is measured,
and the path is left as it was.
"""

from __future__ import annotations

import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from needlect.errors import EXIT_INVALID_INPUT
from needlect.synth.study import WrittenStudy
from tests.helpers.hardening import assert_fails, run_cli, scan_files
from tests.helpers.studies import copy_study


def _study(small_sweep: WrittenStudy, tmp_path: Path) -> Path:
    return copy_study(small_sweep, tmp_path / "study")


def _nothing_measured(study: Path) -> None:
    assert not (study / "needlect").exists(), "the study was measured before the refusal"


def test_json_onto_the_manifest(small_sweep: WrittenStudy, tmp_path: Path) -> None:
    s = _study(small_sweep, tmp_path)
    before = (s / "study.toml").read_bytes()
    run = run_cli("calibrate", s, "--json", s / "study.toml")
    assert_fails(run, EXIT_INVALID_INPUT, "--json", str(s / "study.toml"), "manifest")
    assert (s / "study.toml").read_bytes() == before
    _nothing_measured(s)


def test_rrd_onto_a_slice(small_sweep: WrittenStudy, tmp_path: Path) -> None:
    s = _study(small_sweep, tmp_path)
    victim = scan_files(s, "scan_00")[3]
    before = victim.read_bytes()
    run = run_cli("calibrate", s, "--rrd", victim)
    assert_fails(run, EXIT_INVALID_INPUT, "--rrd", str(victim), "DICOM file")
    assert victim.read_bytes() == before
    _nothing_measured(s)


def test_out_folder_holding_a_slice_named_like_the_result(
    small_sweep: WrittenStudy, tmp_path: Path
) -> None:
    s = _study(small_sweep, tmp_path)
    victim = scan_files(s, "scan_01")[0]
    shutil.copy(victim, s / "scan_01" / "verification.json")
    run = run_cli("calibrate", s, "--out", s / "scan_01")  # calibration.json is a new name
    assert run.returncode == 0, run.stderr
    run = run_cli("verify", s, "--out", s / "scan_01")
    assert_fails(run, EXIT_INVALID_INPUT, "verification.json", "DICOM file")


@pytest.mark.parametrize("kind", ["fifo", "link_to_stdout", "link_to_input", "folder", "device"])
def test_json_onto_special_files(small_sweep: WrittenStudy, tmp_path: Path, kind: str) -> None:
    s = _study(small_sweep, tmp_path)
    target = tmp_path / "target"
    if kind == "fifo":
        os.mkfifo(target)
    elif kind == "link_to_stdout":
        target.symlink_to("/dev/stdout")
    elif kind == "link_to_input":
        target.symlink_to(s / "study.toml")
    elif kind == "folder":
        target.mkdir()
    else:  # a node of its own, like /dev/full (c 1 7): the machine's own is never at risk
        try:
            os.mknod(target, 0o666 | stat.S_IFCHR, os.makedev(1, 7))
        except (PermissionError, AttributeError):
            pytest.skip("creating a device node needs root")
    mode = target.lstat().st_mode
    run = run_cli("calibrate", s, "--out", tmp_path / "out", "--json", target, timeout=60)
    assert_fails(run, EXIT_INVALID_INPUT, "--json", str(target))
    assert target.lstat().st_mode == mode  # still a FIFO, a link, a folder, a device
    assert not (tmp_path / "out").exists()
    if kind == "link_to_input":
        assert (s / "study.toml").read_bytes() == (small_sweep.root / "study.toml").read_bytes()


def test_out_is_a_fifo(small_sweep: WrittenStudy, tmp_path: Path) -> None:
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    run = run_cli("calibrate", small_sweep.root, "--out", fifo, timeout=60)
    assert_fails(run, EXIT_INVALID_INPUT, str(fifo), "cannot write results", "FIFO")
    assert stat.S_ISFIFO(fifo.lstat().st_mode)


def test_result_named_by_out_is_a_symlink(small_sweep: WrittenStudy, tmp_path: Path) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "calibration.json").symlink_to(small_sweep.root / "study.toml")
    run = run_cli("calibrate", small_sweep.root, "--out", out)
    assert_fails(run, EXIT_INVALID_INPUT, str(out / "calibration.json"), "symbolic link")
    assert (out / "calibration.json").is_symlink()


def test_json_and_rrd_on_one_file(small_sweep: WrittenStudy, tmp_path: Path) -> None:
    both = tmp_path / "result"
    run = run_cli("calibrate", small_sweep.root, "--out", tmp_path, "--json", both, "--rrd", both)
    assert_fails(run, EXIT_INVALID_INPUT, "--json", "--rrd", str(both))
    assert not both.exists()


def test_json_to_a_closed_stdout(small_sweep: WrittenStudy, tmp_path: Path) -> None:
    """``--json -`` with standard output closed (``>&-``): exit 2 before measuring."""
    cmd = [sys.executable, "-m", "needlect", "calibrate", str(small_sweep.root)]
    cmd += ["--out", str(tmp_path / "out"), "--json", "-"]
    proc = subprocess.run(
        ["sh", "-c", 'exec "$@" >&-', "sh", *cmd],
        stderr=subprocess.PIPE,
        text=True,
        check=False,
        timeout=120,
    )
    assert proc.returncode == EXIT_INVALID_INPUT, proc.stderr
    assert "Traceback" not in proc.stderr
    assert "standard output is closed" in proc.stderr
    assert not (tmp_path / "out").exists()


def test_compensate_json_onto_its_robot_file(tmp_path: Path) -> None:
    from importlib import resources

    robot = tmp_path / "robot.toml"
    robot.write_text(
        resources.files("needlect").joinpath("data/zerobot.toml").read_text(encoding="utf-8")
    )
    before = robot.read_bytes()
    run = run_cli(
        "compensate", "--theta-r", "-10", "--target-d", "0", "0", "0", "0", "0",
        "--robot", robot, "--json", robot,
    )  # fmt: skip
    assert_fails(run, EXIT_INVALID_INPUT, "--json", "input of this command")
    assert robot.read_bytes() == before


def test_inspect_json_onto_a_slice(small_sweep: WrittenStudy, tmp_path: Path) -> None:
    s = _study(small_sweep, tmp_path)
    victim = scan_files(s, "scan_02")[0]
    before = victim.read_bytes()
    run = run_cli("inspect", s, "--json", victim)
    assert_fails(run, EXIT_INVALID_INPUT, str(victim), "DICOM file")
    assert victim.read_bytes() == before


def test_batch_study_named_like_the_summary(small_sweep: WrittenStudy, tmp_path: Path) -> None:
    root = tmp_path / "archive"
    copy_study(small_sweep, root / "summary.csv")
    copy_study(small_sweep, root / "fine")
    out = tmp_path / "out"
    run = run_cli("batch", root, "--out", out, "--jobs", "1")
    assert_fails(run, EXIT_INVALID_INPUT, str(root / "summary.csv"), "summary")
    assert not out.exists()  # refused before any study ran


def test_batch_study_output_onto_a_link(small_sweep: WrittenStudy, tmp_path: Path) -> None:
    """One study whose result name is taken by a link: that study is invalid input and its
    link is left alone; the other study runs and the summary is written."""
    root = tmp_path / "archive"
    copy_study(small_sweep, root / "a")
    copy_study(small_sweep, root / "b")
    out = tmp_path / "out"
    (out / "a").mkdir(parents=True)
    (out / "a" / "calibration.json").symlink_to(root / "a" / "study.toml")
    run = run_cli("batch", root, "--out", out, "--jobs", "1")
    assert run.returncode == EXIT_INVALID_INPUT, run.stderr
    assert "Traceback" not in run.stderr + run.stdout
    assert "symbolic link" in run.stdout
    assert (out / "a" / "calibration.json").is_symlink()
    assert (out / "b" / "calibration.json").is_file()
    assert (out / "summary.csv").is_file()
