"""Where ``needlect trend`` finds its calibrations (:func:`read_calibrations`), by what SOURCE is:

* a batch summary, ``summary.csv`` or ``summary.parquet`` (by its suffix; any other file is
  read as CSV): its rows (:func:`needlect.trend.summary_calibrations`);
* a folder: an archive of results, every ``calibration.json`` under it
  (:func:`needlect.trend.result_calibration`), found without following links into other
  folders and skipping hidden folders.  That is a batch's output folder (one per study) as much
  as an archive of studies each calibrated into its default ``STUDY/needlect/``.  A result is
  shown by the folder holding it relative to SOURCE, without that last ``needlect``.  A result
  of scans read already (the same input files by their recorded digests, else the same
  ``study``: a batch's copy beside the study's own run) is left out, with a note.

Nothing is written, and no file read is changed.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from needlect.errors import InvalidInputError
from needlect.trend import Calibration, parse_summary, result_calibrations, summary_calibrations

#: the name of a calibration's result, in a batch's output folder and in ``calibrate --out``
RESULT_NAME = "calibration.json"
#: ``needlect calibrate``'s default output folder inside a study
STUDY_OUTPUT_NAME = "needlect"


def _read_text(path: Path, what: str) -> str:
    try:
        return path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise InvalidInputError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InvalidInputError(f"{path}: cannot be read as {what} ({exc})") from None


def _read_parquet(path: Path) -> tuple[list[Calibration], list[str]]:
    try:
        import pyarrow.parquet as pq
    except ImportError:  # pragma: no cover - pyarrow comes with rerun-sdk
        raise InvalidInputError(
            f"{path}: reading Parquet needs pyarrow; pass the summary.csv beside it"
        ) from None
    try:
        table = pq.read_table(path)
    except FileNotFoundError:
        raise InvalidInputError(f"{path}: no such file") from None
    except (OSError, ValueError) as exc:  # pyarrow's ArrowInvalid is a ValueError
        raise InvalidInputError(f"{path}: cannot be read as a Parquet summary ({exc})") from None
    rows = table.to_pylist()
    return summary_calibrations(
        ((f"{path}: row {i}", row) for i, row in enumerate(rows, start=1)),
        list(table.column_names),
        str(path),
    )


def result_files(root: Path) -> list[Path]:
    """Every ``calibration.json`` under ``root`` (sorted by path; hidden folders and links to
    folders not entered)."""
    found: list[Path] = []
    for here, dirs, files in os.walk(root, followlinks=False):
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        if RESULT_NAME in files:
            found.append(Path(here) / RESULT_NAME)
    return sorted(found, key=lambda p: p.relative_to(root).as_posix())


def shown_path(root: Path, result: Path) -> str:
    """How the trend names the calibration at ``result``: its folder relative to ``root``,
    without a last ``needlect`` (``calibrate``'s default output folder); ``root``'s own name
    when that leaves nothing."""
    parts = list(result.parent.relative_to(root).parts)
    if parts and parts[-1] == STUDY_OUTPUT_NAME:
        parts.pop()
    return "/".join(parts) if parts else (root.resolve().name or str(root))


def _same_scans_key(doc: object) -> str | None:
    """What identifies the scans a result was measured from: its provenance's input digests
    and manifest hash, else its ``study`` (None when it has neither)."""
    if not isinstance(doc, dict):
        return None
    provenance = doc.get("provenance")
    if isinstance(provenance, dict) and isinstance(provenance.get("input_xxh3_128"), dict):
        digests = sorted(str(v) for v in provenance["input_xxh3_128"].values())
        if digests:
            return f"{provenance.get('manifest_sha256')}:{','.join(digests)}"
    study = doc.get("study")
    return f"study {study}" if isinstance(study, str) and study else None


def _read_archive(root: Path) -> tuple[list[Calibration], list[str]]:
    files = result_files(root)
    if not files:
        raise InvalidInputError(
            f"{root}: no {RESULT_NAME} under it; pass a batch summary (summary.csv) or a folder "
            "of calibration results"
        )
    docs: list[tuple[str, str, object]] = []
    seen: dict[str, str] = {}
    repeated: list[str] = []
    for f in files:
        try:
            doc = json.loads(_read_text(f, "a result JSON"))
        except json.JSONDecodeError as exc:
            raise InvalidInputError(f"{f}: not JSON ({exc})") from None
        key = _same_scans_key(doc)
        if key is not None:
            if key in seen:
                repeated.append(f"{f} (the scans of {seen[key]})")
                continue
            seen[key] = str(f)
        docs.append((shown_path(root, f), str(f), doc))
    calibrations, notes = result_calibrations(docs)
    if repeated:
        notes.append(
            f"{len(repeated)} result(s) of scans read already left out: " + "; ".join(repeated)
        )
    return calibrations, notes


def read_calibrations(source: str | Path) -> tuple[list[Calibration], list[str]]:
    """The calibrations of ``source`` (a summary or an archive folder, see the module
    docstring) and notes on those left out.

    Raises InvalidInputError naming the file (and line, row or key) when it cannot be read or
    holds something that is not what it should."""
    src = Path(source)
    if src.is_dir():
        return _read_archive(src)
    if src.suffix.lower() == ".parquet":
        return _read_parquet(src)
    return parse_summary(_read_text(src, "a CSV summary"), str(src))


def input_files(source: str | Path) -> list[Path]:
    """The files :func:`read_calibrations` reads for ``source`` (never an output's path)."""
    src = Path(source)
    return result_files(src) if src.is_dir() else [src]
