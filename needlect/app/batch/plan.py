"""A batch planned: the studies under a root found, what each one's result depends on
(its fingerprint), one job per study, and the batch's outputs checked before any study runs."""

from __future__ import annotations

import functools
import os
import stat
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from needlect import __version__
from needlect.app.batch.summary import SUMMARY_NAMES
from needlect.errors import InvalidInputError
from needlect.io.manifest import MANIFEST_NAME

DEFAULT_OUT_NAME = "needlect-batch"
#: The single-study commands' default output folder inside a study; not an input.
STUDY_OUTPUT_NAME = "needlect"


# --------------------------------------------------------------------------- discovery


def find_studies(root: str | Path, *, exclude: Sequence[str | Path] = ()) -> list[Path]:
    """Every folder under ``root`` (``root`` included) holding a ``study.toml``, sorted.

    Parameters
    ----------
    root:
        the archive folder.
    exclude:
        folders not to search (e.g. the batch's own output folder).

    Returns
    -------
    list of Path
        study folders, sorted by their path relative to ``root``.  The folders inside a study
        are its scans, so the search does not descend into a study.

    Raises
    ------
    InvalidInputError
        when ``root`` is not a folder.
    """
    base = Path(root)
    if not base.is_dir():
        raise InvalidInputError(f"{base}: no such folder")
    skip = {Path(e).resolve() for e in exclude}
    found: list[Path] = []
    for here, dirs, files in os.walk(base, followlinks=False):
        path = Path(here)
        if MANIFEST_NAME in files:
            found.append(path)
            dirs[:] = []
            continue
        dirs[:] = sorted(
            d for d in dirs if not d.startswith(".") and (path / d).resolve() not in skip
        )
    return sorted(found, key=lambda p: p.relative_to(base).as_posix())


def study_key(root: Path, study: Path) -> str:
    """The study's path relative to ``root`` (POSIX), or its folder name for ``root`` itself."""
    rel = study.resolve().relative_to(root.resolve()).as_posix()
    return study.resolve().name if rel == "." else rel


# --------------------------------------------------------------------------- fingerprint


@functools.cache
def code_fingerprint() -> str:
    """SHA-256 over needlect's own source files, so that an edited (unreleased) detector also
    invalidates old results, not only a new version number."""
    import hashlib

    h = hashlib.sha256()
    package = Path(__file__).resolve().parents[2]  # needlect/, every module of it
    for f in sorted(package.rglob("*")):
        if f.suffix in (".py", ".toml") and "__pycache__" not in f.parts:
            h.update(f.relative_to(package).as_posix().encode())
            h.update(f.read_bytes())
    return h.hexdigest()


def input_fingerprint(
    study_dir: Path, *, options: dict[str, Any], exclude: Sequence[Path] = ()
) -> dict[str, Any]:
    """What a study's result depends on: version, options, manifest hash, file sizes/mtimes.

    Files are listed relative to ``study_dir``; the study's ``needlect/`` output folder and the
    folders in ``exclude`` are left out.
    """
    from needlect.outputs.provenance import sha256_file

    skip = {p.resolve() for p in exclude} | {(study_dir / STUDY_OUTPUT_NAME).resolve()}
    files: dict[str, list[int]] = {}
    for here, dirs, names in os.walk(study_dir, followlinks=False):
        path = Path(here)
        dirs[:] = sorted(d for d in dirs if (path / d).resolve() not in skip)
        for name in names:
            f = path / name
            try:
                st = f.stat()
            except OSError:
                continue
            files[f.relative_to(study_dir).as_posix()] = [st.st_size, st.st_mtime_ns]
    manifest = study_dir / MANIFEST_NAME
    return {
        "needlect_version": __version__,
        "needlect_code_sha256": code_fingerprint(),
        "options": dict(sorted(options.items())),
        "manifest_sha256": sha256_file(manifest) if _small_regular_file(manifest) else None,
        "files": dict(sorted(files.items())),
    }


def _small_regular_file(path: Path) -> bool:
    """A regular file (not a link out, a FIFO, ...) no larger than a manifest may be."""
    from needlect.limits import MAX_MANIFEST_BYTES

    try:
        st = path.lstat()
    except OSError:
        return False
    return stat.S_ISREG(st.st_mode) and st.st_size <= MAX_MANIFEST_BYTES


# --------------------------------------------------------------------------- jobs


@dataclass(frozen=True)
class StudyJob:
    """One study to run: where it is, where its results go, and how to run it."""

    key: str
    study_dir: str
    out_dir: str
    method: str = "subslice"
    exclude_outliers: bool = True
    rrd: bool = False
    sr: bool = False
    force: bool = False
    exclude: tuple[str, ...] = ()
    argv: tuple[str, ...] = ()

    @property
    def options(self) -> dict[str, Any]:
        """The options that change a study's result (part of its fingerprint)."""
        return {
            "method": self.method,
            "exclude_outliers": self.exclude_outliers,
            "rrd": self.rrd,
            "sr": self.sr,
        }


def plan_jobs(
    root: str | Path,
    out: str | Path | None = None,
    *,
    method: str = "subslice",
    exclude_outliers: bool = True,
    rrd: bool = False,
    sr: bool = False,
    force: bool = False,
    argv: Sequence[str] = (),
) -> tuple[Path, list[StudyJob]]:
    """The output folder (default ``ROOT/needlect-batch``) and one job per study under ``root``."""
    base = Path(root)
    out_dir = Path(out) if out is not None else base / DEFAULT_OUT_NAME
    studies = find_studies(base, exclude=[out_dir])
    jobs: list[StudyJob] = []
    for s in studies:
        key = study_key(base, s)
        jobs.append(
            StudyJob(
                key=key,
                study_dir=str(s),
                out_dir=str(out_dir / key),
                method=method,
                exclude_outliers=exclude_outliers,
                rrd=rrd,
                sr=sr,
                force=force,
                exclude=(str(out_dir),),
                argv=tuple(argv),
            )
        )
    return out_dir, jobs


def check_outputs(out_dir: str | Path, jobs: Sequence[StudyJob]) -> None:
    """Refuse, before any study runs, a batch whose summary cannot be written: the output
    folder is not one (nor creatable), a summary's name is taken by something other than a
    regular file (:mod:`needlect.outputs`), or a study's output folder would take it (a study
    folder named ``summary.csv`` right under ROOT)."""
    from needlect.outputs import check_output_file, check_output_folder

    out = check_output_folder(out_dir, "--out")
    for job in jobs:
        top = Path(job.key).parts[0] if job.key else ""
        if top in SUMMARY_NAMES:
            raise InvalidInputError(
                f"{job.study_dir}: its results would go to {out / top}, the batch summary's "
                f"name; rename the folder or move it one level down"
            )
    for name in SUMMARY_NAMES:
        check_output_file(out / name, "--out")
