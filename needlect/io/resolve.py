"""Manifest scans matched to series: every scan of a :class:`~needlect.io.study.Study` to exactly
one series of the study's index (:func:`resolve_scans`, :func:`resolution_problems`), a study's
files split by scan folder, and the cached path resolution that the matching and the provenance
share (:func:`resolved_path`, :func:`path_within`).
"""

from __future__ import annotations

import functools
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from needlect.errors import ManifestError
from needlect.io.manifest import joined_problems
from needlect.io.study import ResolvedScan, Scan, SeriesLike, Study


def resolved_path(file: str) -> str:
    """``str(Path(file).resolve())``, once per (absolute) file and process: every scan of a
    study tests every series' files, and the provenance keys them relative to the study again.

    A file that is not itself a symbolic link resolves to its resolved folder plus its name, so
    the folder is resolved once for all its files (one ``lstat`` per file instead of one per
    component of its path).  A relative path depends on the working directory: not cached."""
    if not os.path.isabs(file):  # noqa: PTH117
        return str(Path(file).resolve())
    return _resolved_absolute(file)


@functools.lru_cache(maxsize=1 << 16)
def _resolved_absolute(file: str) -> str:
    # strings and one lstat on purpose: pathlib's objects cost more than the resolving
    head, name = os.path.split(file)
    if head and name not in ("", ".", "..") and not os.path.islink(file):  # noqa: PTH114
        return os.path.join(_resolved_folder(head), name)  # noqa: PTH118
    return str(Path(file).resolve())


@functools.lru_cache(maxsize=1 << 12)
def _resolved_folder(folder: str) -> str:
    return str(Path(folder).resolve())


def path_within(file: str, folder: str | Path) -> str | None:
    """``file`` (resolved) relative to the resolved ``folder``, '/'-separated ("" for the folder
    itself), or None when it lies outside: ``relative_to`` on cached strings (pathlib's costs a
    tenth of a second on a study of 440 files; resolved paths need none of its parsing)."""
    top = resolved_path(str(folder))
    path = resolved_path(file)
    if path == top:
        return ""
    prefix = top if top.endswith(os.sep) else top + os.sep
    return path[len(prefix) :].replace(os.sep, "/") if path.startswith(prefix) else None


def _under(folder: Path, file: str) -> bool:
    return path_within(file, folder) is not None


def _scan_folder(study: Study, path: str) -> Path:
    """The folder a scan's ``path`` names, resolved (links followed)."""
    return (study.root / path).resolve()


def resolve_scan(
    study: Study, scan: Scan, series: Sequence[SeriesLike], skipped: Sequence[Any] = ()
) -> SeriesLike:
    """The one series ``scan`` names (else :class:`ManifestError` naming the scan).

    ``path`` matches the series with at least one file under that folder; ``series_uid`` and
    ``series_number`` match the series' tags.  ``skipped`` (the index's skipped files, with
    ``file`` and ``reason``) explains a scan that matches nothing: the files skipped under its
    ``path`` (or in the whole study) are named with their reasons.
    """
    if scan.path is not None:
        folder = _scan_folder(study, scan.path)
        matches = [x for x in series if any(_under(folder, f) for f in x.files)]
    elif scan.series_uid is not None:
        matches = [x for x in series if x.series_uid == scan.series_uid]
    else:
        matches = [x for x in series if x.series_number == scan.series_number]
    if not matches:
        raise ManifestError(
            f"{study.manifest_path}: {scan.where}: {scan.key} matches no CT series in the study"
            + ("" if scan.path is not None else _series_note(series, scan.series_uid is not None))
            + _skipped_note(study, scan, skipped)
        )
    if len(matches) > 1:
        names = ", ".join(f"#{m.series_number} {m.series_uid}" for m in matches)
        raise ManifestError(
            f"{study.manifest_path}: {scan.where}: {scan.key} matches {len(matches)} series "
            f"({names}); name one by series_uid"
        )
    return matches[0]


def files_by_scan_folder(
    study: Study, files: Sequence[str]
) -> tuple[list[list[str]], list[str]] | None:
    """``files`` split by the scan folder they lie under, as :func:`resolve_scan` decides it:
    one list per manifest scan (in walk order) and the files under none.  None when a scan does
    not name a folder (``path``) or a file lies under two scans' folders (nested or repeated
    paths): then only the whole study's index can say which series a scan is."""
    if not study.scans or any(s.path is None for s in study.scans):
        return None
    folders = [_scan_folder(study, s.path) for s in study.scans if s.path is not None]
    per_scan: list[list[str]] = [[] for _ in folders]
    rest: list[str] = []
    for f in files:
        hits = [k for k, d in enumerate(folders) if _under(d, f)]
        if len(hits) > 1:
            return None
        (per_scan[hits[0]] if hits else rest).append(f)
    return per_scan, rest


def _skipped_note(study: Study, scan: Scan, skipped: Sequence[Any]) -> str:
    """Why no series matched: the skipped files under the scan's folder (or the study)."""
    if scan.path is not None:
        folder = _scan_folder(study, scan.path)
        # a symbolic link leading out lies under the folder by name, not once resolved
        named = os.path.abspath(study.root / scan.path)  # noqa: PTH100
        files = [
            k
            for k in skipped
            if _under(folder, str(k.file))
            or os.path.commonpath([named, os.path.abspath(k.file)]) == named  # noqa: PTH100
        ]
        where = f"under {scan.path!r}"
    else:
        # a scout or a screenshot is no series a scan could have meant by its number or UID
        files = [
            k
            for k in skipped
            if not str(k.reason).startswith(
                ("not a DICOM file", "DICOMDIR", "localizer/scout image", "derived secondary")
            )
        ]
        where = "in the study"
    if not files:
        return ""
    shown = "; ".join(f"{os.path.relpath(k.file, study.root)}: {k.reason}" for k in files[:3])
    more = f"; and {len(files) - 3} more" if len(files) > 3 else ""
    return f" ({len(files)} file(s) {where} were skipped: {shown}{more})"


def _series_note(series: Sequence[SeriesLike], by_uid: bool, most: int = 12) -> str:
    """The series there are, for a scan that named none of them by number (or by UID:
    then with their UIDs)."""
    if not series:
        return ""
    shown = []
    for x in series[:most]:
        number = "-" if x.series_number is None else str(x.series_number)
        description = str(getattr(x, "description", "") or "").strip()
        name = f"#{number}" + (f" {description!r}" if description else "")
        shown.append(f"{name} {x.series_uid}" if by_uid else name)
    more = ""
    if len(series) > most:
        more = f"; and {len(series) - most} more (`needlect inspect` lists them)"
    return f"; the study's series: {', '.join(shown)}{more}"


def resolution_problems(
    study: Study, series: Sequence[SeriesLike], skipped: Sequence[Any] = ()
) -> tuple[list[ResolvedScan], list[str]]:
    """Every scan that matches exactly one series, and every scan's problem (see
    :func:`resolve_scans`)."""
    out, problems = scan_resolution(study, series, skipped)
    return out, [problem for _, problem in problems]


def scan_resolution(
    study: Study, series: Sequence[SeriesLike], skipped: Sequence[Any] = ()
) -> tuple[list[ResolvedScan], list[tuple[Scan, str]]]:
    """:func:`resolution_problems` with each problem's scan."""
    out: list[ResolvedScan] = []
    problems: list[tuple[Scan, str]] = []
    used: dict[str, Scan] = {}
    for s in study.scans:
        try:
            match = resolve_scan(study, s, series, skipped)
        except ManifestError as exc:
            problems.append((s, str(exc)))
            continue
        if match.series_uid in used:
            problems.append(
                (
                    s,
                    f"{study.manifest_path}: {s.where}: {s.key} names the same series "
                    f"({match.series_uid}) as {used[match.series_uid].where}",
                )
            )
            continue
        used[match.series_uid] = s
        out.append(ResolvedScan(scan=s, series=match))
    return out, problems


def resolve_scans(
    study: Study, series: Sequence[SeriesLike], skipped: Sequence[Any] = ()
) -> list[ResolvedScan]:
    """Match every manifest scan to exactly one series (else :class:`ManifestError`, naming
    every scan that does not, at once).

    See :func:`resolve_scan`; in addition two scans may not name the same series.
    """
    out, problems = resolution_problems(study, series, skipped)
    if problems:
        raise ManifestError(joined_problems(study.manifest_path, problems))
    return out
