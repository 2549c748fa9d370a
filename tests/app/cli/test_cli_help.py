"""``--help`` as a first-time user reads it: every option explained with its default, each
command's own exit codes, and the top-level list complete."""

from __future__ import annotations

import argparse
import re

import pytest

from needlect.app.cli import _build_parser, main

COMMANDS = (
    "calibrate",
    "verify",
    "compensate",
    "plan",
    "inspect",
    "synth",
    "batch",
    "trend",
    "snapshot",
)


def _subparsers() -> dict[str, argparse.ArgumentParser]:
    parser = _build_parser()
    (sub,) = (a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(sub.choices)


def _codes(text: str) -> set[int]:
    block = text[text.index("exit codes:") :]
    return {int(m) for m in re.findall(r"^  (\d+) ", block, flags=re.MULTILINE)}


@pytest.mark.parametrize("command", COMMANDS)
def test_every_option_is_explained_with_its_default(
    command: str, capsys: pytest.CaptureFixture[str]
) -> None:
    parser = _subparsers()[command]
    for action in parser._actions:
        if not action.option_strings or action.help == argparse.SUPPRESS:
            continue
        assert action.help, (command, action.option_strings)
        valued = action.nargs != 0 and action.default is not None
        if valued and action.default is not argparse.SUPPRESS:  # its help says its default
            shown = parser._get_formatter()._get_help_string(action)  # as --help prints it
            assert shown is not None and "default" in shown, (command, action.option_strings)
    assert main([command, "--help"]) == 0
    assert "exit codes:" in capsys.readouterr().out


def test_synth_shows_its_defaults(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["synth", "--help"]) == 0
    text = " ".join(capsys.readouterr().out.split())
    for shown in (
        "image rows (default: 512)",
        "pixel spacing (mm) (default: 0.8)",
        "slice thickness: SSP FWHM (default: 2.5)",
        "noise sigma (HU; default 20",
        "true θ_r (deg) (default: -10.08)",
        "gantry tilt (deg) (default: 0.0)",
    ):
        assert shown in text, shown
    assert "(default: True)" not in text and "(default: False)" not in text  # not for flags


@pytest.mark.parametrize(
    ("command", "codes"),
    [
        ("calibrate", {0, 1, 2, 3, 4, 7, 130, 141}),
        ("verify", {0, 1, 2, 3, 7, 130, 141}),
        ("compensate", {0, 2, 130, 141}),
        ("inspect", {0, 2, 130, 141}),
        ("synth", {0, 2, 130, 141}),
        ("batch", {0, 1, 2, 3, 130, 141}),
        ("snapshot", {0, 2, 5, 6, 130, 141}),
    ],
)
def test_each_command_lists_its_own_exit_codes(
    command: str, codes: set[int], capsys: pytest.CaptureFixture[str]
) -> None:
    assert main([command, "--help"]) == 0
    text = capsys.readouterr().out
    assert _codes(text) == codes
    if 4 not in codes:
        assert "--check" not in text[text.index("exit codes:") :]
    if 7 not in codes:
        assert "--spawn" not in text


def test_the_top_level_help_lists_every_exit_code(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--help"]) == 0
    text = capsys.readouterr().out
    assert _codes(text) == {0, 1, 2, 3, 4, 5, 6, 7, 130, 141}
    assert "needlect COMMAND --help" in text
