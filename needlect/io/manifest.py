"""The study manifest: ``study.toml`` -> :class:`Study`, validation, and scan -> series resolution.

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

Every field is validated (type, unit, range); a bad one is reported with its ``[[scan]]`` index
(1-based, as a person counts them in the file) and its line in ``study.toml``.  A ``path`` must stay
inside the study folder (no ``..`` escape, no absolute path, no symlink that leaves it), and every
scan must match exactly one series.  ``truth.json`` (written by ``needlect synth``) is never read.
"""

from __future__ import annotations

import functools
import hashlib
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from needlect.errors import InvalidInputError, ManifestError

MANIFEST_NAME = "study.toml"
KINDS = ("offset-sweep", "mount-sweep", "position-check", "posture-check")
DEFAULT_TOLERANCE_MM = 2.5
DEFAULT_TOLERANCE_DEG = math.degrees(math.asin(2.5 / 100.0))  # eq. 25: 1.4325...

_TOP_KEYS = {
    "kind",
    "description",
    "tolerance_mm",
    "tolerance_deg",
    "needle_bevel_deg",
    "needle_diameter_mm",
    "scan",
}
#: the needle's outer diameter where the manifest gives a bevel but no diameter (18 G)
DEFAULT_NEEDLE_DIAMETER_MM = 1.27


def bevel_face_mm(diameter_mm: float, bevel_deg: float | None) -> float:
    """How far back along the axis a needle's bevelled face reaches from its point:
    ``diameter / tan(bevel)`` (2.7 mm for an 18 G needle at 25°); 0 when cut square (90°) or
    not given."""
    if bevel_deg is None or bevel_deg >= 90.0:
        return 0.0
    return float(diameter_mm / math.tan(math.radians(bevel_deg)))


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


@dataclass(frozen=True)
class Scan:
    """One ``[[scan]]`` entry.  ``index`` is 0-based; messages show ``index + 1``."""

    index: int
    line: int | None
    path: str | None = None
    series_uid: str | None = None
    series_number: int | None = None
    y_w_mm: float | None = None
    ideal_direction_ct: tuple[float, float, float] | None = None
    #: a mount sweep's commanded robot-world position besides y_w_mm (mm)
    x_w_mm: float | None = None
    z_w_mm: float | None = None
    commanded_d_mm: tuple[float, float, float] | None = None
    phi_a_deg: float | None = None
    phi_b_deg: float | None = None
    label: str | None = None

    @property
    def key(self) -> str:
        """How the manifest names this scan's series, for messages."""
        if self.path is not None:
            return f"path = {self.path!r}"
        if self.series_uid is not None:
            return f"series_uid = {self.series_uid!r}"
        return f"series_number = {self.series_number}"

    @property
    def where(self) -> str:
        line = f", line {self.line}" if self.line is not None else ""
        return f"[[scan]] #{self.index + 1}{line}"


@dataclass(frozen=True)
class Study:
    """A validated study manifest."""

    root: Path
    manifest_path: Path
    manifest_sha256: str
    kind: str
    scans: tuple[Scan, ...]
    description: str = ""
    tolerance_mm: float = DEFAULT_TOLERANCE_MM
    tolerance_deg: float = DEFAULT_TOLERANCE_DEG
    #: the needle's bevel: the angle of its face to the axis (90: cut square; None: not given)
    needle_bevel_deg: float | None = None
    needle_diameter_mm: float = DEFAULT_NEEDLE_DIAMETER_MM

    @property
    def bevel_face_mm(self) -> float:
        """How far back along the axis the needle's bevelled face reaches from its point
        (:func:`bevel_face_mm`; 0 when cut square or not given)."""
        return bevel_face_mm(self.needle_diameter_mm, self.needle_bevel_deg)


class SeriesLike(Protocol):
    """What resolution needs to know of a series (``needlect.io.series.SeriesInfo`` fits)."""

    @property
    def series_uid(self) -> str: ...
    @property
    def series_number(self) -> int | None: ...
    @property
    def files(self) -> tuple[str, ...]: ...


@dataclass(frozen=True)
class ResolvedScan:
    """A manifest scan and the one series it names."""

    scan: Scan
    series: Any  # needlect.io.series.SeriesInfo (kept loose to avoid an import cycle)


# --------------------------------------------------------------------------- parsing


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
    """Formats messages that point at a manifest entry and line."""

    def __init__(self, manifest: Path, where: str, lines: dict[str, int]) -> None:
        self.manifest = manifest
        self.where = where
        self.lines = lines

    def fail(self, key: str, problem: str) -> ManifestError:
        line = self.lines.get(key)
        at = f", line {line}" if line is not None else ""
        prefix = f"{self.where}: " if self.where else ""
        return ManifestError(f"{self.manifest}{at}: {prefix}{key}: {problem}")

    def number(
        self, table: dict[str, Any], key: str, *, limit: float, required: bool = False
    ) -> float | None:
        if key not in table:
            if required:
                raise self.fail(key, "is required here")
            return None
        value = table[key]
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.fail(key, f"must be a number, got {type(value).__name__} {value!r}")
        x = float(value)
        if not math.isfinite(x):
            raise self.fail(key, f"must be finite, got {value!r}")
        if abs(x) > limit:
            raise self.fail(key, f"{x:g} is outside the plausible range [-{limit:g}, {limit:g}]")
        return x

    def vector(
        self, table: dict[str, Any], key: str, *, unit: bool
    ) -> tuple[float, float, float] | None:
        if key not in table:
            return None
        value = table[key]
        if not isinstance(value, list) or len(value) != 3:
            raise self.fail(key, f"must be a list of 3 numbers, got {value!r}")
        out: list[float] = []
        for v in value:
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise self.fail(key, f"must hold 3 finite numbers, got {value!r}")
            if abs(float(v)) > _MAX_ABS_MM:
                raise self.fail(key, f"component {v!r} is outside ±{_MAX_ABS_MM:g}")
            out.append(float(v))
        if unit:
            norm = math.sqrt(sum(v * v for v in out))
            if norm < 1e-9:
                raise self.fail(key, "must not be the zero vector")
            if abs(norm - 1.0) > 1e-3:
                raise self.fail(key, f"must be a unit vector (its length is {norm:.6g})")
            out = [v / norm for v in out]
        return (out[0], out[1], out[2])


def _confined_path(root: Path, rel: str, ctx: _Ctx) -> str:
    p = Path(rel)
    if rel.strip() == "":
        raise ctx.fail("path", "must not be empty")
    if p.is_absolute() or rel.startswith(("/", "\\")) or (len(rel) > 1 and rel[1] == ":"):
        raise ctx.fail("path", f"{rel!r} is absolute; give a folder relative to the study")
    if ".." in p.parts:
        raise ctx.fail("path", f"{rel!r} leaves the study folder (it contains '..')")
    if any(ord(ch) < 0x20 or ord(ch) == 0x7F for ch in rel):
        raise ctx.fail("path", f"{rel!r} contains a control character")
    try:
        resolved_root = root.resolve()
        target = (root / p).resolve()
        if target != resolved_root and resolved_root not in target.parents:
            raise ctx.fail("path", f"{rel!r} resolves to {target}, outside the study (a symlink?)")
        if not target.exists():
            raise ctx.fail("path", f"{rel!r} does not exist under {root}")
        if not target.is_dir():
            raise ctx.fail("path", f"{rel!r} is not a folder")
    except (OSError, RuntimeError, ValueError) as exc:  # symlink loops, names too long, ...
        raise ctx.fail("path", f"{rel!r} cannot be resolved ({exc})") from None
    return p.as_posix()


def _parse_scan(
    root: Path, manifest: Path, index: int, table: Any, lines: tuple[int, dict[str, int]] | None
) -> Scan:
    header_line, key_lines = lines if lines is not None else (None, {})
    where = f"[[scan]] #{index + 1}"
    ctx = _Ctx(manifest, where, key_lines)
    if not isinstance(table, dict):
        raise ManifestError(f"{manifest}: {where}: must be a table, got {table!r}")
    unknown = sorted(set(table) - _SCAN_KEYS)
    if unknown:
        raise ctx.fail(
            unknown[0],
            f"unknown key{'s' if len(unknown) > 1 else ''} {', '.join(unknown)} "
            f"(allowed: {', '.join(sorted(_SCAN_KEYS))})",
        )
    given = [k for k in _SELECTORS if k in table]
    if len(given) != 1:
        at = f", line {header_line}" if header_line else ""
        got = ", ".join(given) if given else "none"
        raise ManifestError(
            f"{manifest}{at}: {where}: give exactly one of path, series_uid, series_number "
            f"(got {got})"
        )
    path = series_uid = None
    series_number = None
    if "path" in table:
        if not isinstance(table["path"], str):
            raise ctx.fail("path", f"must be a string, got {table['path']!r}")
        path = _confined_path(root, table["path"], ctx)
    if "series_uid" in table:
        uid = table["series_uid"]
        if not isinstance(uid, str) or not uid.strip():
            raise ctx.fail("series_uid", f"must be a non-empty string, got {uid!r}")
        series_uid = uid.strip()
    if "series_number" in table:
        num = table["series_number"]
        if isinstance(num, bool) or not isinstance(num, int):
            raise ctx.fail("series_number", f"must be an integer, got {num!r}")
        series_number = num
    label = table.get("label")
    if label is not None and not isinstance(label, str):
        raise ctx.fail("label", f"must be a string, got {label!r}")
    return Scan(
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


def parse_study(root: Path, text: str, manifest: Path | None = None) -> Study:
    """Validate manifest ``text`` for the study folder ``root`` (see the module docstring)."""
    manifest = manifest if manifest is not None else root / MANIFEST_NAME
    from needlect.safeio import loads_toml

    data = loads_toml(text, str(manifest), ManifestError)
    top = _Ctx(manifest, "", _top_lines(text))
    unknown = sorted(set(data) - _TOP_KEYS)
    if unknown:
        raise top.fail(
            unknown[0],
            f"unknown top-level key{'s' if len(unknown) > 1 else ''} {', '.join(unknown)} "
            f"(allowed: {', '.join(sorted(_TOP_KEYS))})",
        )
    kind = data.get("kind")
    if kind is None:
        raise ManifestError(f"{manifest}: kind: is required (one of {', '.join(KINDS)})")
    if kind not in KINDS:
        raise top.fail("kind", f"must be one of {', '.join(KINDS)}, got {kind!r}")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise top.fail("description", f"must be a string, got {description!r}")
    tol_mm = top.number(data, "tolerance_mm", limit=1000.0)
    tol_deg = top.number(data, "tolerance_deg", limit=90.0)
    for key, tol in (("tolerance_mm", tol_mm), ("tolerance_deg", tol_deg)):
        if tol is not None and tol <= 0:
            raise top.fail(key, f"must be positive, got {tol:g}")
    bevel = top.number(data, "needle_bevel_deg", limit=90.0)
    if bevel is not None and bevel < 5.0:
        raise top.fail("needle_bevel_deg", f"must be within 5..90 (90: cut square), got {bevel:g}")
    diameter = top.number(data, "needle_diameter_mm", limit=10.0)
    if diameter is not None and not 0.1 <= diameter <= 10.0:
        raise top.fail("needle_diameter_mm", f"must be within 0.1..10 mm, got {diameter:g}")
    raw_scans = data.get("scan")
    if raw_scans is None:
        raise ManifestError(f"{manifest}: no [[scan]] entries")
    if not isinstance(raw_scans, list):
        raise top.fail("scan", "must be an array of tables written as [[scan]]")
    if not raw_scans:
        raise top.fail("scan", "is empty: a study needs [[scan]] entries")
    line_info = _scan_lines(text)
    problems: list[str] = []  # every scan's, at once
    parsed: list[Scan] = []
    for i, t in enumerate(raw_scans):
        try:
            parsed.append(
                _parse_scan(root, manifest, i, t, line_info[i] if i < len(line_info) else None)
            )
        except ManifestError as exc:
            problems.append(str(exc))
    scans = tuple(parsed)
    problems += _kind_field_problems(manifest, kind, scans)
    problems += _duplicate_problems(manifest, scans)
    if problems:
        raise ManifestError(joined_problems(manifest, problems))
    return Study(
        root=root,
        manifest_path=manifest,
        manifest_sha256=hashlib.sha256(text.encode("utf-8")).hexdigest(),
        kind=kind,
        scans=scans,
        description=description,
        tolerance_mm=tol_mm if tol_mm is not None else DEFAULT_TOLERANCE_MM,
        tolerance_deg=tol_deg if tol_deg is not None else DEFAULT_TOLERANCE_DEG,
        needle_bevel_deg=bevel,
        needle_diameter_mm=diameter if diameter is not None else DEFAULT_NEEDLE_DIAMETER_MM,
    )


def joined_problems(manifest: Path, problems: Sequence[str]) -> str:
    """One message for a manifest's problems: the problem itself when there is one, else
    their count and each on a line of its own (without the manifest's path again)."""
    if len(problems) == 1:
        return problems[0]
    name = str(manifest)
    lines = [p[len(name) :].lstrip(",: ") if p.startswith(name) else p for p in problems]
    return f"{manifest}: {len(problems)} problems:\n" + "\n".join(f"  {line}" for line in lines)


def _kind_field_problems(manifest: Path, kind: str, scans: Sequence[Scan]) -> list[str]:
    problems = []
    for s in scans:
        if kind == "offset-sweep" and s.y_w_mm is None:
            problems.append(f"{manifest}: {s.where}: y_w_mm: is required for an offset-sweep")
        if kind == "mount-sweep":
            for key in ("x_w_mm", "y_w_mm", "z_w_mm"):
                if getattr(s, key) is None:
                    problems.append(f"{manifest}: {s.where}: {key}: is required for a mount-sweep")
        if kind == "position-check" and s.commanded_d_mm is None:
            problems.append(
                f"{manifest}: {s.where}: commanded_d_mm: is required for a position-check"
            )
        if kind == "posture-check":
            has_angles = s.phi_a_deg is not None and s.phi_b_deg is not None
            if not has_angles and s.ideal_direction_ct is None:
                problems.append(
                    f"{manifest}: {s.where}: a posture-check scan needs phi_a_deg and phi_b_deg "
                    "or ideal_direction_ct"
                )
            if (s.phi_a_deg is None) != (s.phi_b_deg is None):
                problems.append(
                    f"{manifest}: {s.where}: give both phi_a_deg and phi_b_deg, or neither"
                )
    return problems


def _duplicate_problems(manifest: Path, scans: Sequence[Scan]) -> list[str]:
    problems = []
    seen: dict[tuple[str, str], Scan] = {}
    for s in scans:
        sel = (
            ("path", str(Path(s.path)))
            if s.path is not None
            else ("series_uid", s.series_uid or "")
            if s.series_uid is not None
            else ("series_number", str(s.series_number))
        )
        if sel in seen:
            first = seen[sel]
            problems.append(f"{manifest}: {s.where}: duplicate scan: {s.key} is also {first.where}")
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
    ys = {s.y_w_mm for s in study.scans}
    if n > 1 and len(ys) == 1:
        (y,) = ys
        problems.append(
            f"{where}: every [[scan]] has y_w_mm = {y:g}: an offset-sweep moves the needle along "
            "y_W between its scans; give each scan the y_W it was taken at"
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


def load_study(folder: str | Path) -> Study:
    """Read and validate ``folder/study.toml``."""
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
    return parse_study(root, text, manifest)


# --------------------------------------------------------------------------- resolution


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
            + _skipped_note(study, scan, skipped)
            + ("" if scan.path is not None else _series_note(series, scan.series_uid is not None))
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
        files = [
            k for k in skipped if not str(k.reason).startswith(("not a DICOM file", "DICOMDIR"))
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
    out: list[ResolvedScan] = []
    problems: list[str] = []
    used: dict[str, Scan] = {}
    for s in study.scans:
        try:
            match = resolve_scan(study, s, series, skipped)
        except ManifestError as exc:
            problems.append(str(exc))
            continue
        if match.series_uid in used:
            problems.append(
                f"{study.manifest_path}: {s.where}: {s.key} names the same series "
                f"({match.series_uid}) as {used[match.series_uid].where}"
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
