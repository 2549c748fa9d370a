"""The ``needlect`` command line: argparse subcommands mapped onto exit codes.

Exit codes (also in ``needlect --help`` and the README):

* 0 success;
* 1 a worker process died (killed, e.g. out of memory);
* 2 the input is invalid (the message names the file, manifest entry or field);
* 3 the input is valid but the measurement failed (no needle in a scan, fit impossible);
* 4 ``calibrate --check``: the recorded result does not reproduce;
* 5, 6 ``snapshot``: the renderer is unavailable; a view reported an error;
* 7 ``--spawn``: the viewer could not be opened (the results and the recording are written);
* 130 interrupted (Ctrl-C);
* 141 the output's reader went away (a closed pipe).

This module holds :func:`main` (the parser wired from the commands, errors turned into exit
codes) and :func:`run` (the console script).  Each command is a module of this package with a
pair of functions: ``add(subparsers)`` declares its options and ``run(args) -> int`` runs it
(:mod:`~needlect.app.cli.study` has the pair of ``calibrate`` and of ``verify``, which share
their run path); :mod:`~needlect.app.cli.common` holds what they share.  Heavy modules are
imported inside the ``run`` functions so ``needlect --help`` stays fast.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import sys
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from needlect import __version__
from needlect.app.cli import batch, compensate, inspect, plan, snapshot, study, synth, trend
from needlect.app.cli.common import EPILOG, HelpFormatter, Runner
from needlect.errors import (
    EXIT_CLOSED_PIPE,
    EXIT_INTERRUPTED,
    EXIT_INVALID_INPUT,
    NeedlectError,
)

#: Every command, in the order ``needlect --help`` lists them.
_SUBCOMMANDS: tuple[Callable[[argparse._SubParsersAction[argparse.ArgumentParser]], None], ...] = (
    study.add_calibrate,
    study.add_verify,
    compensate.add,
    plan.add,
    inspect.add,
    synth.add,
    batch.add,
    trend.add,
    snapshot.add,
)


def _build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="needlect",
        description=(
            "Measure a puncture needle in CT scans and calibrate a CT-guided puncture robot's "
            "installation angle offset from them."
        ),
        epilog=EPILOG,
        formatter_class=HelpFormatter,
    )
    parser.add_argument("--version", action="version", version=f"needlect {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for add in _SUBCOMMANDS:
        add(sub)
    return parser


def _parsed(parser: argparse.ArgumentParser, argv: list[str]) -> argparse.Namespace:
    """``argv`` parsed; a command there is not names the one meant where one is close
    (``calibrat``: calibrate); an option the command does not know is its command's error
    (with its usage, and the option meant where one is close), not the top-level parser's."""
    import difflib

    (sub,) = (a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    if argv and not argv[0].startswith("-") and argv[0] not in sub.choices:
        close = difflib.get_close_matches(argv[0], list(sub.choices), 1, 0.6)
        hint = f"did you mean {close[0]}? " if close else ""
        choices = ", ".join(repr(c) for c in sub.choices)
        parser.error(f"argument COMMAND: invalid choice: {argv[0]!r} ({hint}choose from {choices})")
    args, extras = parser.parse_known_args(argv)
    if not extras:
        return args
    command = sub.choices.get(getattr(args, "command", None) or "", parser)
    known = [o for a in command._actions for o in a.option_strings]
    hints = []
    for extra in extras:
        option = extra.split("=", 1)[0]
        close = difflib.get_close_matches(option, known, 1, 0.75) if option[:1] == "-" else []
        if close:
            hints.append(f"{option}: did you mean {close[0]}?")
    command.error(
        f"unrecognized arguments: {' '.join(extras)}" + (f" ({'; '.join(hints)})" if hints else "")
    )
    raise AssertionError("unreachable")  # error() exits


def _error_line(command: str, exc: BaseException) -> str:
    """``needlect COMMAND: error: MESSAGE``, said once: a message that already starts with the
    command's name (``needlect synth: ...``) loses it."""
    message = str(exc)
    prefix = f"needlect {command}"
    if message.startswith(prefix + ":") or message.startswith(prefix + " "):
        message = message[len(prefix) :].removeprefix(":").lstrip()
    return f"{prefix}: error: {message}"


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI with ``argv`` (default ``sys.argv[1:]``) and return the exit code.

    Whatever the command, Ctrl-C ends it with one line and exit 130, and a reader of its output
    that went away (``needlect inspect DIR | head``) ends it quietly with exit 141: neither
    traces back.  An error raised while an interrupt unwinds (a library that turns it into
    another exception) counts as the interrupt.
    """
    with _interrupts_noted() as interrupted:
        command = "needlect"
        try:
            parser = _build_parser()
            try:
                args = _parsed(parser, list(argv) if argv is not None else sys.argv[1:])
            except SystemExit as exc:  # argparse exits 2 on bad usage and 0 for --help/--version
                return int(exc.code or 0)
            args._argv = list(argv) if argv is not None else sys.argv[1:]
            runner: Runner | None = getattr(args, "_runner", None)
            if runner is None:
                parser.print_help(sys.stderr)
                return EXIT_INVALID_INPUT
            command = f"needlect {args.command}"
            from needlect.workers import reuse_freed_memory

            reuse_freed_memory()  # one volume after another: reuse their pages (see the function)
            return runner(args)
        except KeyboardInterrupt:
            return _interrupted(command)
        except BrokenPipeError:
            return _closed_pipe()
        except NeedlectError as exc:
            if interrupted:
                return _interrupted(command)
            print(_error_line(command.removeprefix("needlect "), exc), file=sys.stderr)
            return exc.exit_code
        except BaseException:
            if interrupted:
                return _interrupted(command)
            raise


def _interrupted(command: str) -> int:
    with contextlib.suppress(OSError, ValueError, AttributeError):
        print(f"{command}: interrupted", file=sys.stderr)
    return EXIT_INTERRUPTED


def _closed_pipe() -> int:
    """The output's reader is gone: send what is still buffered for it, and all that follows,
    to /dev/null, so that neither this nor the exit's flush of stdout reports the closed pipe."""
    import os

    with contextlib.suppress(OSError, ValueError, AttributeError, io.UnsupportedOperation):
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    return EXIT_CLOSED_PIPE


@contextlib.contextmanager
def _interrupts_noted() -> Iterator[list[int]]:
    """While a command runs, Ctrl-C raises KeyboardInterrupt as usual and is noted in the
    list yielded (in the main thread, where Python's own handler is installed; elsewhere the
    list stays empty)."""
    import signal
    import threading

    hits: list[int] = []
    if (
        threading.current_thread() is not threading.main_thread()
        or signal.getsignal(signal.SIGINT) is not signal.default_int_handler
    ):
        yield hits
        return

    def note(signum: int, frame: Any) -> None:
        hits.append(signum)
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGINT, note)
    try:
        yield hits
    finally:
        signal.signal(signal.SIGINT, previous)


#: Modules whose exit hooks must run: Rerun flushes and closes its sinks and connections, Dask
#: closes its client's connections, coverage writes its data.
_NEEDS_ORDERLY_EXIT = ("rerun", "distributed", "dask", "coverage")


def _multiprocessing_exit() -> None:
    """What multiprocessing does at an orderly exit, before the quick one: its finalizers
    remove the temporary folder (``/tmp/pymp-*``) that the batch's fork server listens in,
    which ``os._exit`` would leave behind."""
    util = sys.modules.get("multiprocessing.util")
    exit_function = getattr(util, "_exit_function", None)
    if callable(exit_function):
        exit_function()


def run() -> None:
    """The ``needlect`` command (and ``python -m needlect``): :func:`main`, then the exit.

    A finished command has written and closed everything it writes (results are written
    atomically, in ``with`` blocks).  Tearing the interpreter down after it, finalising numpy,
    OpenCV and every object, only frees what the system frees anyway and takes 50-100 ms, a
    twentieth of a calibration.  So once stdout and stderr are flushed the process leaves
    straight away (``os._exit``), unless something may still need the orderly exit: a module
    of ``_NEEDS_ORDERLY_EXIT`` was imported, another thread is running, or a profiler or tracer
    watches the process (``python -m cProfile -o OUT -m needlect ...`` writes OUT at exit).  A
    flush that fails (stdout closed by the reader) takes the orderly exit, which reports it as
    Python does, except a closed pipe, which ends it quietly with exit 141.

    BLAS runs in one thread (:func:`needlect.workers.one_blas_thread`): numpy's OpenBLAS would
    otherwise keep a thread per core spinning, which halved the calibration's throughput here.
    """
    try:
        import os
        import threading

        from needlect.workers import one_blas_thread

        one_blas_thread()  # before numpy is imported (main imports it where a command needs it)
    except KeyboardInterrupt:  # before main's own handling is in place
        raise SystemExit(_interrupted("needlect")) from None
    code = main()
    watched = sys.gettrace() is not None or sys.getprofile() is not None
    if (
        threading.active_count() == 1
        and not watched
        and not any(m in sys.modules for m in _NEEDS_ORDERLY_EXIT)
    ):
        _multiprocessing_exit()
        try:
            code = _stdout_flushed(code)
            sys.stderr.flush()
        except (OSError, ValueError, AttributeError):  # AttributeError: stdout closed (None)
            raise SystemExit(code) from None
        os._exit(code)
    with contextlib.suppress(OSError, ValueError, AttributeError):  # the exit's flush says it
        code = _stdout_flushed(code)
    raise SystemExit(code)


def _stdout_flushed(code: int) -> int:
    """Flush stdout; the exit code then: ``code``, or 141 when the output's reader is gone."""
    try:
        sys.stdout.flush()
    except BrokenPipeError:
        return _closed_pipe()
    return code


if __name__ == "__main__":  # pragma: no cover
    run()
