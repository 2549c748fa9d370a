"""The command line where a user's way of running it could surprise: options that take the wrong
argument, errors said twice, a viewer without a display, a closed pipe, Ctrl-C, labels."""

from __future__ import annotations

from pathlib import Path

import pytest

from needlect.cli import _error_line, main
from needlect.errors import EXIT_INVALID_INPUT, InvalidInputError
from needlect.synth.study import WrittenStudy


@pytest.mark.parametrize(
    ("command", "result"), [("calibrate", "calibration"), ("verify", "verification")]
)
def test_rrd_takes_a_path_and_leaves_the_study_alone(
    small_sweep: WrittenStudy, command: str, result: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--rrd`` always takes the recording's path: before the study it takes the study's
    folder, and the error says so and how to write it (nothing is measured or written)."""
    study = str(small_sweep.root)
    assert main([command, "--rrd", study]) == EXIT_INVALID_INPUT
    err = capsys.readouterr().err
    assert err.startswith(f"needlect {command}: error: give STUDY_DIR")
    assert f"--rrd takes the recording's file and took {study}, a folder" in err
    assert f"needlect {command} {study} --rrd {result}.rrd" in err
    assert err.count("error:") == 1 and err.count(f"needlect {command}") == 2  # said, suggested
    assert main([command, study, "--rrd"]) == EXIT_INVALID_INPUT  # no optional path to guess
    assert "argument --rrd: expected one argument" in capsys.readouterr().err


def test_calibrate_without_a_study_says_so_once(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["calibrate"]) == EXIT_INVALID_INPUT
    err = capsys.readouterr().err
    assert err == "needlect calibrate: error: give STUDY_DIR (or --check RESULT.json)\n"


@pytest.mark.parametrize(
    "options",
    [
        ["--no-clutter", "--skin-entry"],  # raised in needlect.synth, which names the command
        ["--background", ".", "--rows", "64"],  # raised in the CLI
    ],
)
def test_an_error_names_its_command_once(
    tmp_path: Path, options: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["synth", str(tmp_path / "out"), *options]) == EXIT_INVALID_INPUT
    err = capsys.readouterr().err
    assert err.startswith("needlect synth: error: ") and err.count("needlect synth") == 1, err
    assert not (tmp_path / "out").exists()


def test_error_line_drops_a_repeated_prefix() -> None:
    line = _error_line("synth", InvalidInputError("needlect synth: --clips: must be >= 0"))
    assert line == "needlect synth: error: --clips: must be >= 0"
    line = _error_line("synth", InvalidInputError("needlect synth --background: no series"))
    assert line == "needlect synth: error: --background: no series"
    line = _error_line("verify", InvalidInputError("needlect synthetic study: bad"))
    assert line == "needlect verify: error: needlect synthetic study: bad"
