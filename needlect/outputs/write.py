"""Result files: atomic writes and JSON encoding.

Every result is written to a temporary file in the destination folder, flushed and fsynced, then
renamed over the destination (``os.replace``), so an interrupted run or a full disk never leaves a
half-written result: either the old file or the complete new one is there.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import re
import socket
import sys
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from needlect.errors import InvalidInputError


def to_jsonable(obj: Any) -> Any:
    """Convert numpy scalars/arrays, tuples and paths into plain JSON values (NaN -> null)."""
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return [to_jsonable(v) for v in obj.tolist()]
    if isinstance(obj, np.bool_ | bool):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating | float):
        x = float(obj)
        return x if math.isfinite(x) else None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def dumps(obj: Any) -> str:
    """Stable, human-readable JSON text of ``obj`` (ends with a newline)."""
    return json.dumps(to_jsonable(obj), indent=2, allow_nan=False) + "\n"


@contextlib.contextmanager
def atomic_path(destination: str | Path) -> Iterator[Path]:
    """Yield a temporary path next to ``destination``; on success it replaces ``destination``.

    The caller writes the whole file to the yielded path.  If the block raises, the temporary
    file is removed and ``destination`` is left as it was.
    """
    dest = Path(destination)
    folder = dest.parent if str(dest.parent) else Path()
    try:
        folder.mkdir(parents=True, exist_ok=True)
        _remove_stale_temporaries(folder, dest.name)
        fd, tmp_name = tempfile.mkstemp(prefix=_temp_prefix(dest.name), suffix=".tmp", dir=folder)
    except OSError as exc:
        raise InvalidInputError(
            f"{folder}: cannot write results there: {exc.strerror or exc}"
        ) from None
    os.close(fd)
    tmp = Path(tmp_name)
    # mkstemp creates the file 0600; a result file gets the ordinary permissions (umask applies)
    umask = os.umask(0)
    os.umask(umask)
    with contextlib.suppress(OSError):
        tmp.chmod(0o666 & ~umask)
    try:
        yield tmp
        with tmp.open("rb+") as fh:
            os.fsync(fh.fileno())
        tmp.replace(dest)
        _fsync_dir(folder)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise InvalidInputError(f"{dest}: cannot write result: {exc.strerror or exc}") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _temp_prefix(name: str) -> str:
    """``.NAME.PID@HOST.``: whose temporary file it is, so a later write can tell a stale one."""
    return f".{name}.{os.getpid()}@{socket.gethostname()}."


def _remove_stale_temporaries(folder: Path, name: str) -> None:
    """Remove the temporary files of earlier writes of ``name`` in ``folder`` that a process on
    this host left behind when it was killed mid-write (SIGKILL cannot be handled); a
    temporary file whose writer still runs, or that another host wrote, is left alone."""
    pattern = re.compile(
        rf"^\.{re.escape(name)}\.(\d+)@{re.escape(socket.gethostname())}\.[A-Za-z0-9_]+\.tmp$"
    )
    try:
        entries = list(os.scandir(folder))
    except OSError:
        return
    for entry in entries:
        m = pattern.match(entry.name)
        if m is None or _process_alive(int(m.group(1))):
            continue
        with contextlib.suppress(OSError):
            Path(entry.path).unlink()


def _process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)  # signal 0: only asks whether the process exists
    except ProcessLookupError:
        return False
    except (PermissionError, OverflowError):  # another user's process, or not a pid at all
        pass
    return True


def _fsync_dir(folder: Path) -> None:
    if sys.platform.startswith("win"):  # pragma: no cover
        return
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def write_text_atomic(destination: str | Path, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``destination`` atomically and return the path."""
    dest = Path(destination)
    with atomic_path(dest) as tmp, tmp.open("w", encoding="utf-8") as fh:
        fh.write(text)
        fh.flush()
    return dest


def write_json_atomic(destination: str | Path, obj: Any) -> Path:
    """Write ``obj`` as JSON to ``destination`` atomically and return the path."""
    return write_text_atomic(destination, dumps(obj))
