"""The README's commands cannot go stale: every option its commands table names exists in that
command's parser, and every concrete command it shows parses."""

from __future__ import annotations

import argparse
import re
import shlex
from pathlib import Path

import pytest

from needlect.app.cli import _build_parser

README = Path(__file__).resolve().parents[2] / "README.md"


def _subparsers() -> dict[str, argparse.ArgumentParser]:
    parser = _build_parser()
    (action,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(action.choices)


def _table_rows() -> list[tuple[str, str]]:
    """(command, its usage cell) of every row of the README's commands table."""
    rows = []
    for line in README.read_text(encoding="utf-8").splitlines():
        m = re.match(r"\| `needlect (\w+)(.*?)` \|", line)
        if m:
            rows.append((m.group(1), m.group(2).replace("\\|", "|")))
    return rows


def test_the_commands_table_lists_every_command() -> None:
    listed = {command for command, _ in _table_rows()}
    assert listed == set(_subparsers())


@pytest.mark.parametrize(("command", "usage"), _table_rows())
def test_every_option_in_the_commands_table_exists(command: str, usage: str) -> None:
    options = {o for a in _subparsers()[command]._actions for o in a.option_strings}
    named = set(re.findall(r"--[a-z][a-z0-9-]*", usage))
    assert named, usage
    assert named <= options, f"needlect {command}: {sorted(named - options)} not in its --help"


def _shown_commands() -> list[str]:
    """The concrete commands the README shows: in code blocks (but ``text`` ones, which show
    what a command prints), and inline in backquotes those with a path (``needlect batch
    --force`` inline names an option, not a command)."""
    text = README.read_text(encoding="utf-8")
    found: list[str] = []
    for language, block in re.findall(r"```([a-z]*)\n(.*?)```", text, re.S):
        if language == "text":
            continue
        for line in block.splitlines():
            line = line.split("#", 1)[0].strip().removeprefix("$ ")
            if line.startswith(("needlect ", ".venv/bin/needlect ")):
                found.append(line)
    for inline in re.findall(r"`((?:\.venv/bin/)?needlect [^`]+)`", text):
        if "/" in inline and "|" not in inline and "[" not in inline and "..." not in inline:
            found.append(" ".join(inline.split()))
    return found


def test_the_readme_shows_commands() -> None:
    assert len(_shown_commands()) >= 3


@pytest.mark.parametrize("line", _shown_commands())
def test_every_command_the_readme_shows_parses(line: str) -> None:
    argv = shlex.split(line)[1:]
    parser = _build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse's way of refusing
        pytest.fail(f"{line!r} does not parse (exit {exc.code})")
    assert args.command == argv[0]
