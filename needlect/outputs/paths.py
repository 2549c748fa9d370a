"""Where results may go: checked before anything is measured.

A result is written atomically (:mod:`needlect.outputs.write`): a temporary file beside the
destination is renamed over it, so whatever the destination was is replaced.  That is only right
for a regular file holding an earlier result, or a new name.  :func:`check_output_file` refuses
anything else, with the option and the path named (exit code 2):

* a symbolic link (renaming replaces the link, not what it points to: ``/dev/stdout``, an input);
* a folder, a device (``/dev/full``), a FIFO, a socket;
* an input: a study manifest (``study.toml``) or a DICOM file (``DICM`` at byte 128), wherever it
  lies, and the files a command reads (``inputs``); only the DICOM SR a ``--sr`` run wrote
  earlier (``sr=True``: a Comprehensive 3D SR whose Manufacturer is needlect) may be replaced;
* a path under something that is not a folder.
"""

from __future__ import annotations

import os
import stat
from collections.abc import Iterable
from pathlib import Path

from needlect.errors import InvalidInputError
from needlect.io.manifest import MANIFEST_NAME
from needlect.safeio import file_kind


def _is_dicom(path: Path) -> bool:
    try:
        with path.open("rb") as fh:
            fh.seek(128)
            return fh.read(4) == b"DICM"
    except OSError:
        return False


#: Comprehensive 3D SR Storage, what ``--sr`` writes (needlect.outputs.sr)
COMPREHENSIVE_3D_SR = "1.2.840.10008.5.1.4.1.1.88.34"


def _is_needlect_sr(path: Path) -> bool:
    """Whether ``path`` is a DICOM SR needlect wrote (``--sr``), never a source image."""
    import pydicom

    try:
        ds = pydicom.dcmread(
            path, stop_before_pixels=True, specific_tags=["SOPClassUID", "Manufacturer"]
        )
    except Exception:  # any unreadable file is not one
        return False
    return (
        str(ds.get("SOPClassUID", "")) == COMPREHENSIVE_3D_SR
        and str(ds.get("Manufacturer", "")) == "needlect"
    )


def _same_file(a: Path, b: Path) -> bool:
    try:
        return a.samefile(b)
    except OSError:
        return False


def check_output_folder(folder: str | Path, option: str) -> Path:
    """``folder`` may hold results: it is a folder, or can be created (its nearest existing
    ancestor is a folder).  Else :class:`InvalidInputError` naming ``option``."""
    out = Path(folder)
    probe = out
    while True:
        try:
            st = probe.stat()  # links to folders are fine
        except (FileNotFoundError, NotADirectoryError):
            parent = probe.parent
            if parent == probe:
                break
            probe = parent
            continue
        except OSError as exc:
            raise InvalidInputError(
                f"{option} {out}: cannot write results there: {probe}: {exc.strerror or exc}"
            ) from None
        if not stat.S_ISDIR(st.st_mode):
            raise InvalidInputError(
                f"{option} {out}: cannot write results there: {probe} is {file_kind(st.st_mode)}, "
                "not a folder"
            )
        break
    return out


def check_output_file(
    path: str | Path, option: str, *, inputs: Iterable[Path] = (), sr: bool = False
) -> Path:
    """``path`` may be replaced by a result (see the module docstring; ``sr``: it is a DICOM SR's
    destination); else :class:`InvalidInputError` naming ``option`` and what the path is."""
    dest = Path(path)
    check_output_folder(dest.parent if str(dest.parent) else Path(), option)
    try:
        st = dest.lstat()
    except FileNotFoundError:
        return dest
    except OSError as exc:
        problem = exc.strerror or exc
        raise InvalidInputError(f"{option} {dest}: cannot be checked: {problem}") from None
    if stat.S_ISLNK(st.st_mode):
        raise InvalidInputError(
            f"{option} {dest}: is a symbolic link; a result replaces the link, not what it "
            "points to: name a regular file or a new name"
            + (" ('-' prints to standard output)" if option == "--json" else "")
        )
    if not stat.S_ISREG(st.st_mode):
        raise InvalidInputError(
            f"{option} {dest}: is {file_kind(st.st_mode)}; a result only replaces a regular file "
            "or takes a new name"
        )
    if dest.name == MANIFEST_NAME:
        raise InvalidInputError(
            f"{option} {dest}: is a study manifest; needlect never replaces its inputs"
        )
    if _is_dicom(dest) and not (sr and _is_needlect_sr(dest)):
        raise InvalidInputError(
            f"{option} {dest}: is a DICOM file; needlect never replaces its inputs"
        )
    for f in inputs:
        if _same_file(dest, f):
            raise InvalidInputError(
                f"{option} {dest}: is an input of this command ({f}); needlect never replaces "
                "its inputs"
            )
    return dest


def check_distinct(paths: Iterable[tuple[str, Path]]) -> None:
    """No two outputs of one command name the same file (else :class:`InvalidInputError`)."""
    seen: dict[str, str] = {}
    for option, p in paths:
        key = os.path.realpath(p)
        if key in seen and seen[key] != option:
            raise InvalidInputError(f"{option} {p}: is also the {seen[key]} output")
        seen.setdefault(key, option)
