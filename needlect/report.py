"""Result files: atomic writes, JSON encoding and provenance.

Every result is written to a temporary file in the destination folder, flushed and fsynced, then
renamed over the destination (``os.replace``), so an interrupted run or a full disk never leaves a
half-written result: either the old file or the complete new one is there.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import re
import socket
import sys
import tempfile
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from needlect import __version__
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


def _hexdigest_of(h: Any, path: str | Path, chunk: int) -> str:
    """Feed the file at ``path`` to the hash object ``h`` in chunks; its hex digest."""
    with Path(path).open("rb") as fh:
        while block := fh.read(chunk):
            h.update(block)
    return str(h.hexdigest())


def sha256_file(path: str | Path, chunk: int = 1 << 20) -> str:
    """SHA-256 hex digest of a file (read-only)."""
    return _hexdigest_of(hashlib.sha256(), path, chunk)


#: the content digest of input files in a result's provenance, and its JSON key
INPUT_DIGEST = "xxh3_128"
INPUT_DIGEST_KEY = "input_xxh3_128"
#: what results written before needlect recorded xxh3-128 digests hold (still checked)
LEGACY_INPUT_DIGEST_KEY = "input_sha256"


def digest_bytes(data: bytes) -> str:
    """The input digest (:data:`INPUT_DIGEST`) of a file's whole content already in memory:
    equal to :func:`digest_file` of that file (tested)."""
    import xxhash

    return str(xxhash.xxh3_128(data).hexdigest())


def digest_file(path: str | Path, algorithm: str = INPUT_DIGEST, chunk: int = 1 << 20) -> str:
    """Hex content digest of a file (read-only): ``xxh3_128`` (the input files' provenance) or
    ``sha256``.

    The input files are hashed with XXH3-128, not SHA-256: a calibration reads a few hundred
    megabytes of DICOM, and without SHA instructions in the CPU SHA-256 costs about as much as
    reading and decoding them (~250 MB/s against ~7 GB/s).  XXH3-128 detects any accidental
    change of a file (its collisions are not a practical concern for that); it is not a
    cryptographic signature, which a record of inputs kept beside them cannot be either.  The
    ``xxhsum -H2`` tool of the xxHash project prints the same digests.
    """
    if algorithm == "sha256":
        return sha256_file(path, chunk)
    if algorithm != "xxh3_128":
        raise ValueError(f"unknown digest {algorithm!r}")
    import xxhash

    return _hexdigest_of(xxhash.xxh3_128(), path, chunk)


def provenance(
    *,
    argv: Iterable[str],
    options: Mapping[str, Any],
    manifest_path: str | Path | None,
    manifest_sha256: str | None,
    input_files: Iterable[str | Path],
    root: str | Path | None = None,
    known_digests: Mapping[str, str] | None = None,
) -> dict[str, Any]:
    """What a result needs to be audited and reproduced later.

    Records the needlect version, the exact command and options, the manifest's hash and the
    SHA-256, and the content digest (:func:`digest_file`, XXH3-128) of every input file (paths
    relative to ``root`` when given; ``known_digests`` holds digests already taken, by path,
    when the files were read).
    """
    from needlect.io.manifest import path_within  # cached: the scans' files were resolved

    files: dict[str, str] = {}
    for f in sorted({str(Path(p)) for p in input_files}):
        key = (path_within(f, root) if root is not None else None) or f
        known = known_digests.get(f) if known_digests is not None else None
        files[key] = known if known is not None else digest_file(f)
    return {
        "needlect_version": __version__,
        "command": ["needlect", *argv],
        "options": dict(options),
        "python": sys.version.split()[0],
        "manifest": str(manifest_path) if manifest_path is not None else None,
        "manifest_sha256": manifest_sha256,
        INPUT_DIGEST_KEY: files,
    }
