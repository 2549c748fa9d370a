"""Provenance: the content digests of a result's inputs, and what reproduces it."""

from __future__ import annotations

import hashlib
import sys
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from needlect import __version__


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
    from needlect.io.resolve import path_within  # cached: the scans' files were resolved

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
