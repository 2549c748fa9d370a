"""The ``needlect`` command line: argparse subcommands mapped onto exit codes.

Exit codes (also in ``needlect --help`` and the README):

* 0 success;
* 2 the input is invalid (the message names the file, manifest entry or field);
* 3 the input is valid but the measurement failed (no needle in a scan, fit impossible);
* 130 interrupted.

Each subcommand is a pair of functions: ``_add_<name>(subparsers)`` declares its options and
``_run_<name>(args) -> int`` runs it.  Heavy modules are imported inside the ``_run_`` functions so
``needlect --help`` stays fast.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence

from needlect import __version__
from needlect.errors import EXIT_INVALID_INPUT, NeedlectError

EPILOG = """\
exit codes:
  0    success
  2    invalid input (the message names the file, manifest entry or field)
  3    valid input but the measurement failed (no needle found, sweep cannot be fitted)
  130  interrupted
"""

Runner = Callable[[argparse.Namespace], int]


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="needlect",
        description=(
            "Measure a puncture needle in CT scans and calibrate a CT-guided puncture robot's "
            "installation angle offset from them."
        ),
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"needlect {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for add in _SUBCOMMANDS:
        add(sub)
    return parser


def _new_command(
    sub: argparse._SubParsersAction[argparse.ArgumentParser],
    name: str,
    help_text: str,
    runner: Runner,
) -> argparse.ArgumentParser:
    p = sub.add_parser(
        name,
        help=help_text,
        description=help_text,
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.set_defaults(_runner=runner)
    return p


# --------------------------------------------------------------------------- subcommands
# (each subcommand adds itself to _SUBCOMMANDS at the bottom of this file)


_SUBCOMMANDS: list[Callable[[argparse._SubParsersAction[argparse.ArgumentParser]], None]] = []


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI with ``argv`` (default ``sys.argv[1:]``) and return the exit code."""
    parser = _build_parser()
    try:
        args = parser.parse_args(list(argv) if argv is not None else None)
    except SystemExit as exc:  # argparse exits 2 on bad usage and 0 for --help/--version
        return int(exc.code or 0)
    runner: Runner | None = getattr(args, "_runner", None)
    if runner is None:
        parser.print_help(sys.stderr)
        return EXIT_INVALID_INPUT
    try:
        return runner(args)
    except NeedlectError as exc:
        print(f"needlect {args.command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print(f"needlect {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
