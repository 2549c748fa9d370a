"""Reading small untrusted text inputs (``study.toml``, a robot description, a result file):
regular files only, bounded in size, parsed as data with bounded nesting and number sizes.

Every failure is an :class:`~needlect.errors.InvalidInputError` (or the subclass given) naming
the file and what is wrong with it; nothing here raises anything else on hostile bytes.
"""

from __future__ import annotations

import json
import os
import stat
import tomllib
from pathlib import Path
from typing import Any

from needlect.errors import InvalidInputError
from needlect.limits import MAX_NESTING_DEPTH, MAX_NUMBER_CHARS

_KINDS = (
    (stat.S_ISDIR, "a folder"),
    (stat.S_ISCHR, "a character device"),
    (stat.S_ISBLK, "a block device"),
    (stat.S_ISFIFO, "a FIFO (named pipe)"),
    (stat.S_ISSOCK, "a socket"),
)


def file_kind(mode: int) -> str:
    """What a ``stat`` mode is, for messages ("a folder", "a FIFO (named pipe)", ...)."""
    if stat.S_ISREG(mode):
        return "a regular file"
    for test, name in _KINDS:
        if test(mode):
            return name
    return "not a regular file"


def read_regular_file(
    path: str | Path,
    *,
    limit_bytes: int,
    what: str,
    error: type[InvalidInputError] = InvalidInputError,
) -> bytes:
    """The bytes of the regular file ``path``, at most ``limit_bytes`` of them (else ``error``:
    not a regular file, too large, unreadable).  A FIFO or device is never opened for reading
    without ``O_NONBLOCK`` and is refused from its ``fstat``."""
    p = Path(path)
    try:
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    except FileNotFoundError:
        raise error(f"{p}: {what} not found") from None
    except IsADirectoryError:
        raise error(f"{p}: is a folder, not a {what}") from None
    except OSError as exc:
        raise error(f"{p}: cannot be read: {exc.strerror or exc}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise error(f"{p}: is {file_kind(st.st_mode)}, not a regular file ({what})")
        if st.st_size > limit_bytes:
            raise error(
                f"{p}: is {st.st_size} bytes, over the limit of {limit_bytes} bytes for a {what}"
            )
        os.set_blocking(fd, True)
        with os.fdopen(fd, "rb", closefd=False) as fh:
            data = fh.read(limit_bytes + 1)
    except OSError as exc:
        raise error(f"{p}: cannot be read: {exc.strerror or exc}") from None
    finally:
        os.close(fd)
    if len(data) > limit_bytes:  # grew while being read
        raise error(f"{p}: is over the limit of {limit_bytes} bytes for a {what}")
    return data


def check_data(doc: Any, where: str, error: type[InvalidInputError] = InvalidInputError) -> Any:
    """``doc`` (parsed TOML or JSON) when its nesting is at most :data:`MAX_NESTING_DEPTH` and
    every integer has at most :data:`MAX_NUMBER_CHARS` digits; else ``error``."""
    limit = 10**MAX_NUMBER_CHARS
    stack: list[tuple[Any, int]] = [(doc, 0)]
    while stack:
        value, depth = stack.pop()
        if isinstance(value, dict | list):
            if depth >= MAX_NESTING_DEPTH:
                raise error(f"{where}: nested deeper than the limit of {MAX_NESTING_DEPTH} levels")
            items = value.values() if isinstance(value, dict) else value
            stack.extend((v, depth + 1) for v in items)
        elif isinstance(value, int) and not isinstance(value, bool) and abs(value) >= limit:
            raise error(f"{where}: an integer longer than the limit of {MAX_NUMBER_CHARS} digits")
    return doc


def loads_toml(
    text: str,
    where: str,
    error: type[InvalidInputError] = InvalidInputError,
    malformed: str = "malformed TOML",
) -> dict[str, Any]:
    """Parse TOML ``text`` as data (see :func:`check_data`); ``where`` names it in messages,
    ``malformed`` says what a parse error is."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{where}: {malformed}: {exc}") from None
    except RecursionError:
        depth = f"nested deeper than the limit of {MAX_NESTING_DEPTH} levels"
        raise error(f"{where}: {malformed}: {depth}") from None
    except ValueError as exc:  # e.g. an integer of thousands of digits
        raise error(f"{where}: {malformed}: {exc}") from None
    return check_data(doc, where, error)


def loads_json(text: str, where: str, error: type[InvalidInputError] = InvalidInputError) -> Any:
    """Parse JSON ``text`` as data (see :func:`check_data`); ``where`` names it in messages."""
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise error(
            f"{where}: not JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})"
        ) from None
    except RecursionError:
        raise error(
            f"{where}: nested deeper than the limit of {MAX_NESTING_DEPTH} levels"
        ) from None
    except ValueError as exc:  # an integer of thousands of digits
        raise error(f"{where}: not usable JSON: {exc}") from None
    return check_data(doc, where, error)
