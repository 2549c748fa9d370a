"""The study manifest: ``study.toml`` read and validated into a :class:`~needlect.io.study.Study`.

A study is a folder holding ``study.toml`` and DICOM files in any layout under it::

    kind = "offset-sweep"            # or "mount-sweep", "position-check", "posture-check"
    description = "optional free text"
    tolerance_mm = 2.5               # optional (verification kinds), default 2.5
    tolerance_deg = 1.43             # optional (verification kinds), default asin(2.5/100)
    needle_bevel_deg = 25.0          # optional: the needle's bevel (angle of its face to the
    needle_diameter_mm = 1.27        #   axis; 90: cut square) and outer diameter (default 1.27,
                                     #   18 G): tip_mm is then the bevel's point

    [[scan]]
    path = "scan_00"                 # exactly one of: path (a folder relative to the study),
    # series_uid = "1.2.…"           #   series_uid,
    # series_number = 3              #   series_number
    y_w_mm = 0.0                     # robot y_W position (offset-sweep: required)
    x_w_mm = 0.0                     # mount-sweep: the commanded robot-world position
    z_w_mm = 0.0                     #   (x_w_mm, y_w_mm, z_w_mm all required)
    ideal_direction_ct = [0.0, 1.0, 0.0]  # optional ideal needle direction, root->tip, LPS
    commanded_d_mm = [0.0, 20.0, 0.0]     # position-check: doctor-frame commanded position
    phi_a_deg = 0.0                  # posture-check: commanded angles (doctor frame)
    phi_b_deg = 0.0
    label = "optional name"

Every field is validated (type, unit, range), and every problem is told at once, in one
:class:`ManifestError`: each bad field of every scan (a bad one is left unset and the checks go
on), each placed as ``study.toml: [[scan]] #K, line N: FIELD: PROBLEM`` (K 1-based, as a person
counts them in the file; N the line of the field, or of the ``[[scan]]`` for what concerns the
scan as a whole; ``study.toml: line N: FIELD: PROBLEM`` at the top level).  A ``path`` must stay
inside the study folder (no ``..`` escape, no absolute path, no symlink that leaves it); that every
scan matches exactly one series is checked against the study's index
(:mod:`~needlect.io.resolve`): by :func:`load_study` for the scans whose series is named without a
problem, whenever the manifest has others, so that they are told in the same run.
``truth.json`` (written by ``needlect synth``) is never read.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from needlect.errors import InvalidInputError, ManifestError
from needlect.io.study import (
    DEFAULT_NEEDLE_DIAMETER_MM,
    DEFAULT_TOLERANCE_DEG,
    DEFAULT_TOLERANCE_MM,
    KINDS,
    Scan,
    Study,
)

MANIFEST_NAME = "study.toml"

_TOP_KEYS = {
    "kind",
    "description",
    "tolerance_mm",
    "tolerance_deg",
    "needle_bevel_deg",
    "needle_diameter_mm",
    "scan",
}


_SCAN_KEYS = {
    "path",
    "series_uid",
    "series_number",
    "x_w_mm",
    "y_w_mm",
    "z_w_mm",
    "ideal_direction_ct",
    "commanded_d_mm",
    "phi_a_deg",
    "phi_b_deg",
    "label",
}
_SELECTORS = ("path", "series_uid", "series_number")
# Plausibility limits for numbers (mm and degrees).  Wider than any real robot travel.
_MAX_ABS_MM = 5000.0
_MAX_ABS_ANGLE_DEG = 90.0


def _scan_lines(text: str) -> list[tuple[int, dict[str, int]]]:
    """For each ``[[scan]]`` table: its header line and the line of each key in it (1-based)."""
    tables: list[tuple[int, dict[str, int]]] = []
    current: dict[str, int] | None = None
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if line.startswith("[[") and line.split("#", 1)[0].strip().replace(" ", "") == "[[scan]]":
            current = {}
            tables.append((lineno, current))
        elif line.startswith("["):
            current = None
        elif current is not None and "=" in line and not line.startswith("#"):
            key = line.split("=", 1)[0].strip().strip('"').strip("'")
            current.setdefault(key, lineno)
    return tables


def _top_lines(text: str) -> dict[str, int]:
    out: dict[str, int] = {}
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if line.startswith("["):
            break
        if "=" in line and not line.startswith("#"):
            out.setdefault(line.split("=", 1)[0].strip().strip('"').strip("'"), lineno)
    return out


class _Ctx:
    """Collects problems that point at a manifest entry (``where``: empty for the top level)
    and the line of the key in it, every one of them: a bad field is noted and left unset,
    and the checks go on."""

    def __init__(self, manifest: Path, where: str, lines: dict[str, int]) -> None:
        self.manifest = manifest
        self.where = where
        self.lines = lines
        self._told: list[tuple[int, str]] = []
        #: the keys with a problem of their own
        self.bad: set[str] = set()

    def at(self, line: int | None) -> str:
        """``FILE: [[scan]] #K, line N: `` (the entry, its line, either left out where
        there is none): the one form of every manifest problem's place."""
        place = ", ".join(p for p in (self.where, "" if line is None else f"line {line}") if p)
        return f"{self.manifest}: {place}: " if place else f"{self.manifest}: "

    def fail(self, key: str, problem: str) -> None:
        self.bad.add(key)
        line = self.lines.get(key)
        self.add(line, f"{self.at(line)}{key}: {problem}")

    def add(self, line: int | None, message: str) -> None:
        """Note ``message``, a problem at ``line`` (None: where no line is known)."""
        self._told.append((0 if line is None else line, message))

    @property
    def problems(self) -> list[str]:
        """The problems noted, in the order of their lines."""
        return [message for _, message in sorted(self._told, key=lambda t: t[0])]

    def number(
        self, table: dict[str, Any], key: str, *, limit: float, required: bool = False
    ) -> float | None:
        if key not in table:
            if required:
                self.fail(key, "is required here")
            return None
        value = table[key]
        if isinstance(value, bool) or not isinstance(value, int | float):
            self.fail(key, f"must be a number, got {type(value).__name__} {value!r}")
            return None
        x = float(value)
        if not math.isfinite(x):
            self.fail(key, f"must be finite, got {value!r}")
            return None
        if abs(x) > limit:
            self.fail(key, f"{x:g} is outside the plausible range [-{limit:g}, {limit:g}]")
            return None
        return x

    def vector(
        self, table: dict[str, Any], key: str, *, unit: bool
    ) -> tuple[float, float, float] | None:
        if key not in table:
            return None
        value = table[key]
        if not isinstance(value, list) or len(value) != 3:
            self.fail(key, f"must be a list of 3 numbers, got {value!r}")
            return None
        out: list[float] = []
        for v in value:
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                self.fail(key, f"must hold 3 finite numbers, got {value!r}")
                return None
            if abs(float(v)) > _MAX_ABS_MM:
                self.fail(key, f"component {v!r} is outside ±{_MAX_ABS_MM:g}")
                return None
            out.append(float(v))
        if unit:
            norm = math.sqrt(sum(v * v for v in out))
            if norm < 1e-9:
                self.fail(key, "must not be the zero vector")
                return None
            if abs(norm - 1.0) > 1e-3:
                self.fail(key, f"must be a unit vector (its length is {norm:.6g})")
                return None
            out = [v / norm for v in out]
        return (out[0], out[1], out[2])


def _confined_path(root: Path, rel: str, ctx: _Ctx) -> str | None:
    """``rel`` as the manifest's ``path`` of a folder inside the study, else None (the
    problem noted in ``ctx``)."""
    p = Path(rel)
    if rel.strip() == "":
        ctx.fail("path", "must not be empty")
        return None
    if p.is_absolute() or rel.startswith(("/", "\\")) or (len(rel) > 1 and rel[1] == ":"):
        ctx.fail("path", f"{rel!r} is absolute; give a folder relative to the study")
        return None
    if ".." in p.parts:
        ctx.fail("path", f"{rel!r} leaves the study folder (it contains '..')")
        return None
    if any(ord(ch) < 0x20 or ord(ch) == 0x7F for ch in rel):
        ctx.fail("path", f"{rel!r} contains a control character")
        return None
    try:
        resolved_root = root.resolve()
        target = (root / p).resolve()
        inside = target == resolved_root or resolved_root in target.parents
        exists, is_dir = target.exists(), target.is_dir()
    except (OSError, RuntimeError, ValueError) as exc:  # symlink loops, names too long, ...
        ctx.fail("path", f"{rel!r} cannot be resolved ({exc})")
        return None
    if not inside:
        ctx.fail("path", f"{rel!r} resolves to {target}, outside the study (a symlink?)")
    elif not exists:
        ctx.fail("path", f"{rel!r} does not exist under {root}")
    elif not is_dir:
        ctx.fail("path", f"{rel!r} is not a folder")
    else:
        return p.as_posix()
    return None


def _unknown_keys(ctx: _Ctx, table: dict[str, Any], allowed: set[str], what: str) -> None:
    """The keys of ``table`` not ``allowed``, told in one problem at the first one's line, with
    the key each one is close to (a misspelling: that key, missing, is then not told again)
    and the keys allowed."""
    import difflib

    unknown = sorted(set(table) - allowed)
    if not unknown:
        return
    hints = []
    for key in unknown:
        close = difflib.get_close_matches(key, sorted(allowed - set(table)), 1, 0.75)
        if close:
            hints.append(f"{key + ': ' if len(unknown) > 1 else ''}did you mean {close[0]}?")
            ctx.bad.add(close[0])
    ctx.fail(
        unknown[0],
        f"unknown {what}{'s' if len(unknown) > 1 else ''} {', '.join(unknown)} "
        f"({'; '.join(hints) + ' ' if hints else ''}allowed: {', '.join(sorted(allowed))})",
    )


def _parse_scan(
    root: Path, manifest: Path, index: int, table: Any, lines: tuple[int, dict[str, int]] | None
) -> tuple[Scan | None, _Ctx]:
    """One ``[[scan]]`` table as a :class:`Scan` and its problems (every one, in ``ctx``): a
    field with a problem is left unset, and so is the series it names when that is not
    exactly one valid ``path``, ``series_uid`` or ``series_number``.  None for a value that is
    not a table."""
    header_line, key_lines = lines if lines is not None else (None, {})
    ctx = _Ctx(manifest, f"[[scan]] #{index + 1}", key_lines)
    if not isinstance(table, dict):
        ctx.add(header_line, f"{ctx.at(header_line)}must be a table, got {table!r}")
        return None, ctx
    _unknown_keys(ctx, table, _SCAN_KEYS, "key")
    given = [k for k in _SELECTORS if k in table]
    path = series_uid = None
    series_number = None
    if len(given) != 1:
        got = ", ".join(given) if given else "none"
        ctx.bad.update(_SELECTORS)
        ctx.add(
            header_line,
            f"{ctx.at(header_line)}give exactly one of path, series_uid, series_number (got {got})",
        )
    elif "path" in table:
        if not isinstance(table["path"], str):
            ctx.fail("path", f"must be a string, got {table['path']!r}")
        else:
            path = _confined_path(root, table["path"], ctx)
    elif "series_uid" in table:
        uid = table["series_uid"]
        if not isinstance(uid, str) or not uid.strip():
            ctx.fail("series_uid", f"must be a non-empty string, got {uid!r}")
        else:
            series_uid = uid.strip()
    else:
        num = table["series_number"]
        if isinstance(num, bool) or not isinstance(num, int):
            ctx.fail("series_number", f"must be an integer, got {num!r}")
        else:
            series_number = num
    label = table.get("label")
    if label is not None and not isinstance(label, str):
        ctx.fail("label", f"must be a string, got {label!r}")
        label = None
    scan = Scan(
        index=index,
        line=header_line,
        path=path,
        series_uid=series_uid,
        series_number=series_number,
        y_w_mm=ctx.number(table, "y_w_mm", limit=_MAX_ABS_MM),
        x_w_mm=ctx.number(table, "x_w_mm", limit=_MAX_ABS_MM),
        z_w_mm=ctx.number(table, "z_w_mm", limit=_MAX_ABS_MM),
        ideal_direction_ct=ctx.vector(table, "ideal_direction_ct", unit=True),
        commanded_d_mm=ctx.vector(table, "commanded_d_mm", unit=False),
        phi_a_deg=ctx.number(table, "phi_a_deg", limit=_MAX_ABS_ANGLE_DEG),
        phi_b_deg=ctx.number(table, "phi_b_deg", limit=_MAX_ABS_ANGLE_DEG),
        label=label,
    )
    return scan, ctx


def _names_a_series(scan: Scan) -> bool:
    return scan.path is not None or scan.series_uid is not None or scan.series_number is not None


#: a problem and where it is told among a manifest's: 0 the top level and the study as a
#: whole, k the k-th [[scan]]
_Problem = tuple[int, str]


@dataclass(frozen=True)
class _Checked:
    """A manifest read, with every problem its fields have: ``study`` holds every scan that
    is a table, its fields with problems left unset; ``matchable`` the indices of the scans
    that name one series without a problem of their own (they can be matched)."""

    study: Study
    problems: list[_Problem]
    matchable: frozenset[int]


def _checked(root: Path, text: str, manifest: Path) -> _Checked:
    """Every field of manifest ``text`` checked (see the module docstring); a manifest that
    is no TOML, or holds no ``[[scan]]`` array, raises :class:`ManifestError` straight away."""
    from needlect.safeio import loads_toml

    data = loads_toml(text, str(manifest), ManifestError)
    top = _Ctx(manifest, "", _top_lines(text))
    _unknown_keys(top, data, _TOP_KEYS, "top-level key")
    kind = data.get("kind")
    if kind is None:
        top.add(None, f"{manifest}: kind: is required (one of {', '.join(KINDS)})")
    elif kind not in KINDS:
        top.fail("kind", f"must be one of {', '.join(KINDS)}, got {kind!r}")
    description = data.get("description", "")
    if not isinstance(description, str):
        top.fail("description", f"must be a string, got {description!r}")
        description = ""
    tol_mm = top.number(data, "tolerance_mm", limit=1000.0)
    tol_deg = top.number(data, "tolerance_deg", limit=90.0)
    for key, tol in (("tolerance_mm", tol_mm), ("tolerance_deg", tol_deg)):
        if tol is not None and tol <= 0:
            top.fail(key, f"must be positive, got {tol:g}")
    bevel = top.number(data, "needle_bevel_deg", limit=90.0)
    if bevel is not None and bevel < 5.0:
        top.fail("needle_bevel_deg", f"must be within 5..90 (90: cut square), got {bevel:g}")
    diameter = top.number(data, "needle_diameter_mm", limit=10.0)
    if diameter is not None and not 0.1 <= diameter <= 10.0:
        top.fail("needle_diameter_mm", f"must be within 0.1..10 mm, got {diameter:g}")
    raw_scans = data.get("scan")
    if raw_scans is None:
        top.add(None, f"{manifest}: no [[scan]] entries")
    elif not isinstance(raw_scans, list):
        top.fail("scan", "must be an array of tables written as [[scan]]")
    elif not raw_scans:
        top.fail("scan", "is empty: a study needs [[scan]] entries")
    if not isinstance(raw_scans, list) or not raw_scans:
        raise ManifestError(joined_problems(manifest, top.problems))
    problems: list[_Problem] = [(0, p) for p in top.problems]
    line_info = _scan_lines(text)
    parsed: list[Scan] = []
    bad: dict[int, set[str]] = {}
    for i, t in enumerate(raw_scans):
        scan, ctx = _parse_scan(root, manifest, i, t, line_info[i] if i < len(line_info) else None)
        problems += [(i + 1, p) for p in ctx.problems]
        if scan is not None:
            parsed.append(scan)
            bad[i] = ctx.bad
    scans = tuple(parsed)
    if isinstance(kind, str) and kind in KINDS:
        problems += _kind_field_problems(manifest, kind, scans, bad)
    duplicates = _duplicate_problems(manifest, scans)
    problems += duplicates
    study = Study(
        root=root,
        manifest_path=manifest,
        manifest_sha256=hashlib.sha256(text.encode("utf-8")).hexdigest(),
        kind=kind if isinstance(kind, str) else "",
        scans=scans,
        description=description,
        tolerance_mm=tol_mm if tol_mm is not None and tol_mm > 0 else DEFAULT_TOLERANCE_MM,
        tolerance_deg=tol_deg if tol_deg is not None and tol_deg > 0 else DEFAULT_TOLERANCE_DEG,
        needle_bevel_deg=bevel,
        needle_diameter_mm=diameter if diameter is not None else DEFAULT_NEEDLE_DIAMETER_MM,
    )
    unmatched = {rank - 1 for rank, _ in duplicates}
    matchable = frozenset(s.index for s in scans if _names_a_series(s) and s.index not in unmatched)
    return _Checked(study, sorted(problems, key=lambda p: p[0]), matchable)


def parse_study(root: Path, text: str, manifest: Path | None = None) -> Study:
    """Validate manifest ``text`` for the study folder ``root`` (see the module docstring):
    :class:`ManifestError` names every problem of its fields at once."""
    manifest = manifest if manifest is not None else root / MANIFEST_NAME
    checked = _checked(root, text, manifest)
    if checked.problems:
        raise ManifestError(joined_problems(manifest, [p for _, p in checked.problems]))
    return checked.study


def joined_problems(manifest: Path, problems: Sequence[str]) -> str:
    """One message for a manifest's problems: the problem itself when there is one, else
    their count and each on a line of its own (without the manifest's path again)."""
    if len(problems) == 1:
        return problems[0]
    name = str(manifest)
    lines = [p[len(name) :].lstrip(",: ") if p.startswith(name) else p for p in problems]
    return f"{manifest}: {len(problems)} problems:\n" + "\n".join(f"  {line}" for line in lines)


def _kind_field_problems(
    manifest: Path, kind: str, scans: Sequence[Scan], bad: dict[int, set[str]]
) -> list[_Problem]:
    """The fields each scan of ``kind`` needs and lacks (those given with a problem of their
    own, in ``bad``, are told as that)."""
    problems: list[_Problem] = []
    for s in scans:
        told = bad.get(s.index, set())

        def lacks(key: str, scan: Scan = s, told: set[str] = told) -> bool:
            return getattr(scan, key) is None and key not in told

        def add(problem: str, scan: Scan = s) -> None:
            problems.append((scan.index + 1, f"{manifest}: {scan.where}: {problem}"))

        if kind == "offset-sweep" and lacks("y_w_mm"):
            add("y_w_mm: is required for an offset-sweep")
        if kind == "mount-sweep":
            for key in ("x_w_mm", "y_w_mm", "z_w_mm"):
                if lacks(key):
                    add(f"{key}: is required for a mount-sweep")
        if kind == "position-check" and lacks("commanded_d_mm"):
            add("commanded_d_mm: is required for a position-check")
        if kind == "posture-check" and not told & {"phi_a_deg", "phi_b_deg", "ideal_direction_ct"}:
            has_angles = s.phi_a_deg is not None and s.phi_b_deg is not None
            if not has_angles and s.ideal_direction_ct is None:
                add("a posture-check scan needs phi_a_deg and phi_b_deg or ideal_direction_ct")
            if (s.phi_a_deg is None) != (s.phi_b_deg is None):
                add("give both phi_a_deg and phi_b_deg, or neither")
    return problems


def _duplicate_problems(manifest: Path, scans: Sequence[Scan]) -> list[_Problem]:
    problems: list[_Problem] = []
    seen: dict[tuple[str, str], Scan] = {}
    for s in scans:
        if not _names_a_series(s):
            continue
        sel = (
            ("path", str(Path(s.path)))
            if s.path is not None
            else ("series_uid", s.series_uid or "")
            if s.series_uid is not None
            else ("series_number", str(s.series_number))
        )
        if sel in seen:
            first = seen[sel]
            problems.append(
                (
                    s.index + 1,
                    f"{manifest}: {s.where}: duplicate scan: {s.key} is also {first.where}",
                )
            )
        else:
            seen[sel] = s
    return problems


#: an offset sweep's fewest scans: eq. 17's line and its uncertainty need three
MIN_SWEEP_SCANS = 3


def sweep_problems(study: Study) -> list[str]:
    """What makes an offset sweep unfit for calibration whatever its scans show: fewer than
    MIN_SWEEP_SCANS scans, or every scan at the same y_W (eq. 17 has no slope to fit).  A
    study with fewer scans still parses (``inspect`` lists it); ``calibrate`` refuses it
    before anything is read."""
    if study.kind != "offset-sweep":
        return []
    where = study.manifest_path
    problems = []
    n = len(study.scans)
    if n < MIN_SWEEP_SCANS:
        problems.append(
            f"{where}: an offset-sweep needs at least {MIN_SWEEP_SCANS} [[scan]] entries (eq. 17's "
            f"line and its uncertainty), got {n}"
        )
    # a scan without a valid y_W is told by its own field's problem; the others are checked
    given = [s.y_w_mm for s in study.scans if s.y_w_mm is not None]
    if len(given) > 1 and len(set(given)) == 1:
        which = (
            "every [[scan]]"
            if len(given) == n
            else f"every [[scan]] that gives it ({len(given)} of {n})"
        )
        problems.append(
            f"{where}: {which} has y_w_mm = {given[0]:g}: an offset-sweep moves the needle "
            "along y_W between its scans; give each scan the y_W it was taken at"
        )
    return problems


def mount_problems(study: Study) -> list[str]:
    """What makes a mount sweep unfit for calibration whatever its scans show: too few scans,
    fewer than two robot axes moved, or axes that always move together
    (:func:`needlect.calibrate.mount.design_problems`)."""
    if study.kind != "mount-sweep":
        return []
    from needlect.calibrate.mount import design_problems

    positions = [(s.x_w_mm, s.y_w_mm, s.z_w_mm) for s in study.scans]
    if any(v is None for p in positions for v in p):
        return []  # reported per scan by the field checks
    return [f"{study.manifest_path}: {p}" for p in design_problems(positions)]  # type: ignore[arg-type]


def load_study(
    folder: str | Path,
    *,
    design: Callable[[Study], list[str]] | None = None,
    index: Any = None,
    match: bool = True,
) -> Study:
    """Read and validate ``folder/study.toml``; :class:`ManifestError` names every problem at
    once.

    Those are its fields' problems (:func:`parse_study`) and what ``design`` finds in the
    study as a whole (:func:`sweep_problems`, :func:`mount_problems`: a command's own needs).
    Where there are any, the scans that name a series without a problem of their own are
    matched to the study's series too (``index``, a
    :class:`~needlect.io.series.SeriesIndex`, else the study's headers are read; ``match``
    False: not), so that a scan naming a series there is not
    (:func:`~needlect.io.resolve.resolution_problems`) is told in the same run as another
    scan's bad field.
    """
    root = Path(folder)
    if not root.exists():
        raise InvalidInputError(f"{root}: no such folder")
    if not root.is_dir():
        raise InvalidInputError(f"{root}: is not a folder")
    manifest = root / MANIFEST_NAME
    if not manifest.exists() and not manifest.is_symlink():
        raise ManifestError(f"{root}: no {MANIFEST_NAME} (a study folder needs one)")
    if manifest.is_symlink():
        try:
            target = manifest.resolve(strict=True)
            inside = root.resolve() in target.parents
        except (OSError, RuntimeError):
            raise ManifestError(f"{manifest}: is a symbolic link that cannot be resolved") from None
        if not inside:
            raise ManifestError(
                f"{manifest}: is a symbolic link to {target}, outside the study; a study's "
                "manifest must lie in it"
            )
    from needlect.limits import MAX_MANIFEST_BYTES
    from needlect.safeio import read_regular_file

    raw = read_regular_file(
        manifest, limit_bytes=MAX_MANIFEST_BYTES, what="study manifest", error=ManifestError
    )
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ManifestError(
            f"{manifest}: is not UTF-8 text ({exc.reason} at byte {exc.start})"
        ) from None
    checked = _checked(root, text, manifest)
    problems = list(checked.problems)
    if design is not None:
        problems += [(0, p) for p in design(checked.study)]
    if not problems:
        return checked.study
    if match:
        problems += _matching_problems(checked, index)
    raise ManifestError(
        joined_problems(manifest, [p for _, p in sorted(problems, key=lambda p: p[0])])
    )


def _matching_problems(checked: _Checked, index: Any) -> list[_Problem]:
    """The problems of the matchable scans' matching to the study's series (none when the
    study's headers cannot be read: its manifest's problems come first)."""
    from needlect.errors import NeedlectError
    from needlect.io.resolve import scan_resolution

    study = checked.study
    scans = tuple(s for s in study.scans if s.index in checked.matchable)
    if not scans:
        return []
    if index is None:
        from needlect.io.folder import index_folder

        try:
            index = index_folder(study.root)
        except NeedlectError:
            return []
    _, problems = scan_resolution(replace(study, scans=scans), index.series, index.skipped)
    return [(scan.index + 1, problem) for scan, problem in problems]
