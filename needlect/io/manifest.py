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

Every field is validated (type, unit, range); a bad one is reported with its ``[[scan]]`` index
(1-based, as a person counts them in the file) and its line in ``study.toml``.  A ``path`` must stay
inside the study folder (no ``..`` escape, no absolute path, no symlink that leaves it); that every
scan matches exactly one series is checked against the study's index
(:mod:`~needlect.io.resolve`).  ``truth.json`` (written by ``needlect synth``) is never read.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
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
