"""Index a folder: walk it (:func:`list_files`), read its files' headers
(:func:`~needlect.io.headers.read_headers`) and assemble its series
(:func:`~needlect.io.series.index_headers`), in one call (:func:`index_folder`) or apart.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from needlect.errors import InvalidInputError
from needlect.io.headers import SkippedFile, read_headers
from needlect.io.series import SeriesIndex, index_headers

if TYPE_CHECKING:
    from concurrent.futures import Executor


def _walk(root: Path) -> tuple[list[str], list[SkippedFile]]:
    """Every regular file under ``root`` (sorted, folder by folder, depth first), and the
    symbolic links that lead out of it.  Linked folders are not entered; folders that cannot be
    listed are passed over, as by ``os.walk``.  The directory entries answer the file-type
    questions (no ``stat`` per file, except to follow a link)."""
    files: list[str] = []
    skipped: list[SkippedFile] = []
    real_root = os.path.realpath(root)
    stack = [str(root)]
    while stack:
        folder = stack.pop()
        try:
            with os.scandir(folder) as it:
                entries = sorted(it, key=lambda e: e.name)
        except OSError as exc:  # said, so that a scan whose folder cannot be read says why
            skipped.append(SkippedFile(folder, f"folder cannot be read ({exc.strerror or exc})"))
            continue
        subfolders: list[str] = []
        for entry in entries:
            try:
                is_dir = entry.is_dir()
            except OSError:
                is_dir = False
            if is_dir:
                if not entry.is_symlink():
                    subfolders.append(entry.path)
                continue
            p = entry.path
            if entry.is_symlink():
                target = os.path.realpath(p)
                if os.path.commonpath([real_root, target]) != real_root:
                    skipped.append(SkippedFile(p, "symbolic link leading out of the folder"))
                    continue
            try:
                if entry.is_file():
                    files.append(p)
            except OSError:
                continue
        stack.extend(reversed(subfolders))
    return files, skipped


@dataclass(frozen=True)
class FolderFiles:
    """The files under a folder, as :func:`index_folder` walks it (see :func:`list_files`)."""

    root: str
    files: tuple[str, ...]
    skipped: tuple[SkippedFile, ...]  # symbolic links leading out of the folder


def list_files(folder: str | Path) -> FolderFiles:
    """Every regular file under ``folder`` (recursively, sorted folder by folder, depth first).

    Raises
    ------
    InvalidInputError
        when ``folder`` does not exist, is not a folder, or holds no files at all.
    """
    root = Path(folder).absolute()
    if not root.exists():
        raise InvalidInputError(f"{folder}: folder does not exist")
    if not root.is_dir():
        raise InvalidInputError(f"{folder}: not a folder")
    files, skipped = _walk(root)
    if not files:
        raise InvalidInputError(f"{folder}: folder is empty (no files found)")
    return FolderFiles(str(root), tuple(files), tuple(skipped))


def index_folder(folder: str | Path, *, pool: Executor | None = None) -> SeriesIndex:
    """List every CT series under ``folder`` (recursively) from the file headers only.

    The three steps, :func:`list_files`, :func:`read_headers` and :func:`index_headers`, may be
    taken apart (the pipeline reads each scan folder's headers in the worker that measures it).

    Parameters
    ----------
    folder:
        a folder; its files may have any name and layout.
    pool:
        worker processes to read the headers in (:mod:`needlect.workers`); the result is the same.

    Returns
    -------
    SeriesIndex
        the series (sorted by SeriesNumber, then UID) and every file not used, with the reason.

    Raises
    ------
    InvalidInputError
        when ``folder`` does not exist, is not a folder, or holds no files at all.
    """
    listing = list_files(folder)
    files = list(listing.files)
    if pool is None:
        headers = read_headers(files)
    else:
        from needlect.workers import chunked, default_workers

        chunks = chunked(files, 4 * default_workers())
        headers = [r for part in pool.map(read_headers, chunks) for r in part]
    return index_headers(listing.root, files, headers, listing.skipped)


def index_file(path: str | Path) -> SeriesIndex:
    """The :class:`SeriesIndex` of one file (its ``root``): the series of which it is a slice,
    or why it is skipped.  ``needlect inspect FILE`` shows it."""
    f = str(Path(path).absolute())
    return index_headers(f, [f], read_headers([f]))
