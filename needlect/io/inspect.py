"""The terminal table of ``needlect inspect``: the series of an index, their warnings and the
files skipped (:func:`format_index`)."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from needlect.io.series import SeriesIndex
from needlect.notes import group_gaps, split_notes


def _uid_tail(uid: str, n: int = 14) -> str:
    return uid if len(uid) <= n else "…" + uid[-(n - 1) :]


def _rel(path: str, root: str) -> str:
    """``path`` relative to ``root`` when it lies under it (``.`` for ``root``), else as is."""
    if path == root or path.startswith(root.rstrip(os.sep) + os.sep):
        return os.path.relpath(path, root)
    return path


def _aligned(headers: Sequence[str], rows: Sequence[Sequence[str]], right: str) -> list[str]:
    """``headers`` and ``rows`` in columns as wide as their widest cell; a column whose letter
    in ``right`` is ``r`` is right-aligned, the others left-aligned."""
    widths = [max([len(h), *(len(r[i]) for r in rows)]) for i, h in enumerate(headers)]

    def line(cells: Sequence[str]) -> str:
        out = [
            c.rjust(w) if a == "r" else c.ljust(w)
            for c, w, a in zip(cells, widths, right, strict=True)
        ]
        return "  ".join(out).rstrip()

    return [line(headers), *(line(r) for r in rows)]


def format_index(index: SeriesIndex, *, max_skipped: int = 20, given: str | None = None) -> str:
    """A readable table of the series in ``index``, their warnings and the skipped files.

    ``given`` is the folder or file as the user gave it (a relative path stays relative): the
    listing names it so, and the one file's folder as the folder of it; the files and folders
    under a folder are named relative to it."""
    one_file = Path(index.root).is_file()
    root = index.root if given is None else given
    lines = [f"{root}: {len(index.series)} CT series, {len(index.skipped)} file(s) skipped"]
    if index.series and one_file:
        lines[0] += " (this file only: inspect its folder for the whole series)"

    def folder(path: str) -> str:  # a series' folder as the listing names it
        if given is not None and one_file and path == os.path.dirname(index.root):  # noqa: PTH120
            return os.path.dirname(given) or "."  # noqa: PTH120
        return _rel(path, index.root)

    def name(file: str) -> str:  # a file as the listing names it (the one file by its name)
        return Path(file).name if file == index.root else _rel(file, index.root)

    if index.companions:
        lines.append(
            "study files: " + ", ".join(f"{name(c.file)} ({c.reason})" for c in index.companions)
        )
    if index.series:
        lines.append("")
        # a gapped stack's gaps in one line; informational notes apart, and not counted
        shown = {s.series_uid: split_notes(group_gaps(s.warnings)) for s in index.series}
        rows = []
        for s in index.series:
            pos = s.slice_positions_mm
            steps = np.diff(pos) if len(pos) > 1 else np.array([])
            step = _span_cell(steps) if steps.size else "-"
            thicknesses = [h.slice_thickness_mm for h in s.slice_headers]
            known = np.array([t for t in thicknesses if t is not None], dtype=np.float64)
            rows.append(
                [
                    "-" if s.series_number is None else str(s.series_number),
                    _uid_tail(s.series_uid),
                    s.description or "-",
                    folder(s.folder),
                    str(s.n_slices),
                    f"{s.rows}x{s.columns}",
                    f"{s.pixel_spacing_mm[0]:.3g} x {s.pixel_spacing_mm[1]:.3g} x {step}",
                    _span_cell(known) if known.size else _thickness_cell(s.slice_thickness_mm),
                    f"{pos[0]:.2f} .. {pos[-1]:.2f}",
                    f"{s.gantry_tilt_deg:.1f}",
                    str(len(shown[s.series_uid][0]) + (s.error is not None)),
                ]
            )
        headers = [
            "series",
            "series UID",
            "description",
            "folder",
            "slices",
            "rows x cols",
            "spacing mm (r x c x s)",
            "thickness mm",
            "positions mm",
            "tilt °",
            "warnings",
        ]
        lines += _aligned(headers, rows, "rlllrrlrrrr")
        for s in index.series:
            warns, infos = shown[s.series_uid]
            if not warns and not infos and s.error is None:
                continue
            number = "-" if s.series_number is None else str(s.series_number)
            lines.append("")
            lines.append(f"series {number} ({s.series_uid}):")
            if s.error is not None:
                lines.append(f"  ERROR: {s.error}")
            lines.extend(f"  warning: {_under_root(w, index.root)}" for w in warns)
            lines.extend(f"  note: {_under_root(n, index.root)}" for n in infos)
    if index.skipped:
        lines.append("")
        lines.append("skipped files:")
        for sk in index.skipped[:max_skipped]:
            lines.append(f"  {name(sk.file)}: {sk.reason}")
        if len(index.skipped) > max_skipped:
            lines.append(
                f"  ... and {len(index.skipped) - max_skipped} more (see --json - for all)"
            )
    return "\n".join(lines)


def _under_root(text: str, root: str) -> str:
    """``text`` with the files under the listed folder ``root`` named from it, as the listing
    names them (a series' notes name its skipped files by their whole path)."""
    folder = root if os.path.isdir(root) else os.path.dirname(root)  # noqa: PTH112, PTH120
    prefix = os.path.join(os.path.abspath(folder), "")  # noqa: PTH118, PTH100
    return text.replace(prefix, "")


def _thickness_cell(thickness_mm: float | None) -> str:
    return "-" if thickness_mm is None else f"{thickness_mm:.3g}"


def _span_cell(values_mm: NDArray[np.float64]) -> str:
    """A table cell for values that should be one (a stack's steps, its slices' thickness):
    the one, or ``lo–hi`` where they differ by more than 1 %."""
    lo, hi = float(np.min(values_mm)), float(np.max(values_mm))
    if hi - lo <= 0.01 * max(abs(hi), 1e-9):
        return f"{float(np.median(values_mm)):.3g}"
    return f"{lo:.3g}–{hi:.3g}"
