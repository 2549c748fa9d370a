"""``needlect calibrate --check RESULT.json``: does a recorded calibration still reproduce?

A calibration result records its provenance (:func:`needlect.outputs.provenance.provenance`):
the needlect version, the command and options, the manifest's SHA-256 and the XXH3-128 content
digest of every input file (``input_xxh3_128``; a result that records ``input_sha256`` is
checked with SHA-256).
:func:`check_calibration` reads such a result, compares the recorded hashes with the files as they
are now, re-runs the calibration with the recorded options on the same study, and compares
θ_r and every scan's z (sub-slice and chosen-slice) within a tight tolerance.

It reproduces when the manifest and every input file are unchanged (none missing, none added to
the scans' series) and the re-run gives the same scans, the same success or failure, and θ_r and
every z within :data:`THETA_TOL_DEG` / :data:`Z_TOL_MM`.  A different needlect version is noted,
not a failure.  Nothing is written: the result file and the study are only read.
"""

from __future__ import annotations

import math
import os
import stat
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from needlect import __version__
from needlect.errors import InvalidInputError
from needlect.limits import MAX_DICOM_HEADER_BYTES, MAX_PIXEL_BYTES_PER_FILE, MAX_RESULT_BYTES
from needlect.outputs.provenance import (
    INPUT_DIGEST,
    INPUT_DIGEST_KEY,
    LEGACY_INPUT_DIGEST_KEY,
    digest_file,
)
from needlect.safeio import file_kind, loads_json, read_regular_file

#: Largest input file ``--check`` hashes: what the loader accepts as one DICOM file.
MAX_CHECKED_FILE_BYTES = MAX_PIXEL_BYTES_PER_FILE + MAX_DICOM_HEADER_BYTES

#: How far θ_r may move (degrees) and a scan's z (mm) for a result to count as reproduced.  The
#: computation is deterministic, so these only absorb floating-point differences between
#: platforms and library versions.
THETA_TOL_DEG = 1e-6
Z_TOL_MM = 1e-6

_Z_FIELDS = ("z_ct_mm", "z_ct_slice_mm")
#: the study kinds ``calibrate`` writes a calibration.json of, and re-runs
CALIBRATION_KINDS = ("offset-sweep", "mount-sweep")
#: a mount sweep's angles besides θ_r, checked with θ_r's tolerance
_MOUNT_ANGLES = ("tilt_x_deg", "tilt_y_deg")


@dataclass(frozen=True)
class ReproductionCheck:
    """What :func:`check_calibration` found."""

    result_path: Path
    study: Path
    reproduces: bool
    problems: tuple[str, ...]
    notes: tuple[str, ...] = ()
    theta_r_deg_recorded: float | None = None
    theta_r_deg_now: float | None = None
    n_files_checked: int = 0
    rerun: Any = field(default=None, repr=False)  # the new CalibrationResult, if re-run
    #: the digest the input files were checked with
    #: (:func:`needlect.outputs.provenance.digest_file`)
    digest_algorithm: str = INPUT_DIGEST

    def format(self) -> str:
        """A readable report: verdict first, then every problem and note."""
        verdict = "REPRODUCES" if self.reproduces else "DOES NOT REPRODUCE"
        lines = [f"needlect calibrate --check {self.result_path}: {verdict}"]
        lines.append(f"  study: {self.study}")
        digest = _DIGEST_NAMES.get(self.digest_algorithm, self.digest_algorithm)
        lines.append(f"  input files checked: {self.n_files_checked} ({digest})")
        lines.append(
            f"  θ_r recorded {_fmt(self.theta_r_deg_recorded)}°, now {_fmt(self.theta_r_deg_now)}°"
        )
        lines.extend(f"  problem: {p}" for p in self.problems)
        lines.extend(f"  note: {n}" for n in self.notes)
        return "\n".join(lines)


#: How :meth:`ReproductionCheck.format` names the digests.
_DIGEST_NAMES = {"xxh3_128": "XXH3-128", "sha256": "SHA-256"}


def _fmt(x: object) -> str:
    if isinstance(x, int | float) and not isinstance(x, bool):
        return f"{x:.6f}"
    return "-" if x is None else repr(x)[:40]


def load_result(path: str | Path) -> dict[str, Any]:
    """Read a calibration result JSON (else :class:`InvalidInputError` naming the file)."""
    p = Path(path)
    raw = read_regular_file(p, limit_bytes=MAX_RESULT_BYTES, what="result file")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InvalidInputError(f"{p}: cannot be read: {exc}") from None
    doc = loads_json(text, str(p))
    if not isinstance(doc, dict) or doc.get("kind") not in CALIBRATION_KINDS:
        raise InvalidInputError(
            f"{p}: not a needlect calibration result (no kind offset-sweep or mount-sweep)"
        )
    prov = doc.get("provenance")
    if not isinstance(prov, dict) or _recorded_digests(prov) is None:
        raise InvalidInputError(
            f"{p}: has no provenance ({INPUT_DIGEST_KEY} or {LEGACY_INPUT_DIGEST_KEY}); "
            "cannot be checked"
        )
    if not isinstance(doc.get("scans"), list):
        raise InvalidInputError(f"{p}: has no scans list")
    _check_options(doc, p)
    return doc


#: The recorded options ``--check`` re-runs with, and the type each must have (``rrd`` and
#: ``out`` are recorded but not used).
_OPTION_TYPES: dict[str, tuple[type, ...]] = {
    "method": (str,),
    "exclude_outliers": (bool,),
    "study_root": (str,),
}


def _check_options(doc: dict[str, Any], path: Path) -> None:
    """``provenance.options`` is an object (or absent, in results that predate it) whose
    options have their types; a document's own ``method`` and ``exclude_outliers`` too.  Else
    :class:`InvalidInputError`: a malformed result is refused, never re-run with defaults that
    may happen to reproduce it."""
    options = doc["provenance"].get("options")
    if options is not None and not isinstance(options, dict):
        raise InvalidInputError(
            f"{path}: provenance.options is {type(options).__name__}, not an object; "
            "a malformed result"
        )
    for where, holder in (("provenance.options", options or {}), ("the result", doc)):
        for key, types in _OPTION_TYPES.items():
            value = holder.get(key)
            if key == "study_root" and where == "the result":
                continue
            if value is not None and (
                not isinstance(value, types) or (isinstance(value, str) and not value)
            ):
                raise InvalidInputError(
                    f"{path}: {key} in {where} is {_fmt(value)} ({type(value).__name__}), "
                    f"not {' or '.join(t.__name__ for t in types)}; a malformed result"
                )


def _options(prov: dict[str, Any]) -> dict[str, Any]:
    options = prov.get("options")
    return options if isinstance(options, dict) else {}


def _recorded_study(doc: dict[str, Any], result_path: Path) -> Path:
    options = _options(doc["provenance"])
    for candidate in (options.get("study_root"), doc.get("study")):
        if isinstance(candidate, str) and candidate:
            return Path(candidate)
    raise InvalidInputError(f"{result_path}: does not record its study folder; give STUDY_DIR")


def _close(a: Any, b: Any, tol: float) -> bool:
    if a is None or b is None:
        return a is None and b is None
    try:
        x, y = float(a), float(b)
    except (TypeError, ValueError):
        return False
    return math.isfinite(x) and math.isfinite(y) and abs(x - y) <= tol


def confined_input_paths(result_path: Path, root: Path, recorded: dict[str, Any]) -> None:
    """Every file a result's provenance names lies in the study: a path relative to it, without
    ``..`` or control characters, that stays inside it through symbolic links; its digest is a
    string.  Else :class:`InvalidInputError` (the result file is not trusted: nothing it names
    outside the study is opened, not even to say whether it exists)."""
    base = os.path.realpath(root)
    for rel, digest in recorded.items():
        shown = repr(rel)[:120]
        problem = None
        if not isinstance(digest, str):
            problem = f"has a digest that is not a string ({type(digest).__name__})"
        elif not rel or rel.startswith(("/", "\\")) or Path(rel).is_absolute():
            problem = "is not a path relative to the study"
        elif ".." in Path(rel).parts or any(ord(c) < 0x20 or ord(c) == 0x7F for c in rel):
            problem = "leaves the study ('..') or holds a control character"
        else:
            real = os.path.realpath(os.path.join(base, rel))  # noqa: PTH118
            if os.path.commonpath([base, real]) != base:
                problem = "resolves outside the study (a symbolic link?)"
        if problem is not None:
            raise InvalidInputError(
                f"{result_path}: provenance names the input file {shown}, which {problem}; "
                f"a result may only name files inside its study {root}"
            )


def _recorded_digests(prov: dict[str, Any]) -> tuple[str, dict[str, Any]] | None:
    """``(algorithm, digests by file)`` of a result's provenance: XXH3-128, or SHA-256 in the
    results written before needlect recorded XXH3-128."""
    for key, algorithm in ((INPUT_DIGEST_KEY, INPUT_DIGEST), (LEGACY_INPUT_DIGEST_KEY, "sha256")):
        if isinstance(prov.get(key), dict):
            return algorithm, prov[key]
    return None


def _hash_problems(root: Path, recorded: dict[str, Any], algorithm: str) -> tuple[list[str], int]:
    problems: list[str] = []
    changed: list[str] = []
    missing: list[str] = []
    for rel, digest in sorted(recorded.items()):
        f = root / rel
        try:
            st = f.stat()
        except FileNotFoundError:
            missing.append(rel)
            continue
        except OSError as exc:
            problems.append(f"input file {rel}: cannot be read ({exc.strerror or exc})")
            continue
        if not stat.S_ISREG(st.st_mode):
            problems.append(f"input file {rel}: is {file_kind(st.st_mode)}, not read")
            continue
        if st.st_size > MAX_CHECKED_FILE_BYTES:
            problems.append(
                f"input file {rel}: is {st.st_size} bytes, over the limit of "
                f"{MAX_CHECKED_FILE_BYTES} bytes for a DICOM file; not read"
            )
            continue
        try:
            now = digest_file(f, algorithm)
        except OSError as exc:
            problems.append(f"input file {rel}: cannot be read ({exc.strerror or exc})")
            continue
        if now != digest:
            changed.append(rel)
    for what, names in (("changed since the run", changed), ("missing", missing)):
        if names:
            shown = ", ".join(names[:5]) + (f" and {len(names) - 5} more" if len(names) > 5 else "")
            problems.append(f"{len(names)} input file(s) {what}: {shown}")
    return problems, len(recorded)


def check_calibration(
    result_path: str | Path,
    study_dir: str | Path | None = None,
    *,
    theta_tol_deg: float = THETA_TOL_DEG,
    z_tol_mm: float = Z_TOL_MM,
) -> ReproductionCheck:
    """Check whether the calibration recorded in ``result_path`` still reproduces.

    Parameters
    ----------
    result_path:
        a ``calibration.json`` written by ``needlect calibrate`` (an offset sweep's or a mount
        sweep's; a mount sweep's tilts are checked with θ_r's tolerance).
    study_dir:
        the study folder (default: the one the result records).
    theta_tol_deg, z_tol_mm:
        how far θ_r and every scan's z may move.

    Returns
    -------
    ReproductionCheck
        the verdict, with every difference found.

    Raises
    ------
    InvalidInputError
        when the result file is unreadable or not a calibration result, or the study is
        unusable now (its manifest malformed, a scan matching no series, ...).
    """
    from needlect.app.pipeline import calibrate_mount_study, calibrate_study
    from needlect.calibrate import METHODS
    from needlect.errors import NeedlectError
    from needlect.io.manifest import load_study
    from needlect.outputs.report import result_record
    from needlect.results import input_files

    rpath = Path(result_path)
    doc = load_result(rpath)
    prov = doc["provenance"]
    root = Path(study_dir) if study_dir is not None else _recorded_study(doc, rpath)
    options = _options(prov)
    method = options.get("method", doc.get("method", "subslice"))
    if method not in METHODS:
        raise InvalidInputError(f"{rpath}: unknown method {method!r} in provenance.options")
    exclude = bool(options.get("exclude_outliers", doc.get("exclude_outliers", False)))

    problems: list[str] = []
    notes: list[str] = []
    if prov.get("needlect_version") != __version__:
        notes.append(
            f"recorded with needlect {prov.get('needlect_version')}, checked with {__version__}"
        )
    study = load_study(root)
    if study.manifest_sha256 != prov.get("manifest_sha256"):
        problems.append(f"{study.manifest_path}: manifest changed since the run (SHA-256 differs)")
    recorded = _recorded_digests(prov)
    assert recorded is not None  # checked when the result was read
    algorithm, digests = recorded
    confined_input_paths(rpath, study.root, digests)
    hash_problems, n_checked = _hash_problems(study.root, digests, algorithm)
    problems += hash_problems

    try:
        if doc["kind"] == "mount-sweep":
            new: Any = calibrate_mount_study(root)
        else:
            new = calibrate_study(root, method=method, exclude_outliers=exclude)
    except NeedlectError as exc:
        problems.append(f"the re-run fails: {exc}")
        return ReproductionCheck(
            rpath,
            root,
            False,
            tuple(problems),
            tuple(notes),
            doc.get("theta_r_deg"),
            None,
            n_checked,
            digest_algorithm=algorithm,
        )
    problems += _added_files(input_files(new), study.root, set(digests))
    new_doc = result_record(new)
    problems += _compare(doc, new_doc, theta_tol_deg, z_tol_mm)
    return ReproductionCheck(
        result_path=rpath,
        study=root,
        reproduces=not problems,
        problems=tuple(problems),
        notes=tuple(notes),
        theta_r_deg_recorded=doc.get("theta_r_deg"),
        theta_r_deg_now=new_doc.get("theta_r_deg"),
        n_files_checked=n_checked,
        rerun=new,
        digest_algorithm=algorithm,
    )


def _added_files(files: list[str], root: Path, recorded: set[str]) -> list[str]:
    """The problem of input files in the re-run's series (``files``) that the run did not
    record (``recorded``, relative to the study ``root``), if there are any."""
    base = root.resolve()
    now_files = set()
    for f in files:
        try:
            now_files.add(Path(f).resolve().relative_to(base).as_posix())
        except ValueError:
            now_files.add(str(f))
    added = sorted(now_files - recorded)
    if not added:
        return []
    return [
        f"{len(added)} input file(s) now in the scans' series but not in the run: "
        + ", ".join(added[:5])
        + (f" and {len(added) - 5} more" if len(added) > 5 else "")
    ]


def _compare(
    old: dict[str, Any], new: dict[str, Any], theta_tol_deg: float, z_tol_mm: float
) -> list[str]:
    """Differences between a recorded and a re-run calibration document."""
    problems: list[str] = []
    if not _close(old.get("theta_r_deg"), new.get("theta_r_deg"), theta_tol_deg):
        problems.append(
            f"θ_r: recorded {old.get('theta_r_deg')}°, re-run gives {new.get('theta_r_deg')}° "
            f"(tolerance {theta_tol_deg:g}°)"
        )
    for key in _MOUNT_ANGLES:
        if key in old and not _close(old.get(key), new.get(key), theta_tol_deg):
            problems.append(
                f"{key}: recorded {old.get(key)}°, re-run gives {new.get(key)}° "
                f"(tolerance {theta_tol_deg:g}°)"
            )
    if old.get("ok") != new.get("ok"):
        problems.append(f"ok: recorded {old.get('ok')}, re-run gives {new.get('ok')}")
    if old.get("fit_error") != new.get("fit_error"):
        problems.append(
            f"fit_error: recorded {old.get('fit_error')!r}, re-run gives {new.get('fit_error')!r}"
        )
    old_scans, new_scans = old["scans"], new["scans"]
    if len(old_scans) != len(new_scans):
        problems.append(f"scans: recorded {len(old_scans)}, re-run has {len(new_scans)}")
        return problems
    for i, (a, b) in enumerate(zip(old_scans, new_scans, strict=True)):
        if not isinstance(a, dict):
            problems.append(f"scan {i + 1}: recorded entry is not an object")
            continue
        if a.get("series_uid") != b.get("series_uid"):
            problems.append(
                f"scan {i + 1}: series {a.get('series_uid')} recorded, {b.get('series_uid')} now"
            )
        for key in _Z_FIELDS:
            if not _close(a.get(key), b.get(key), z_tol_mm):
                problems.append(
                    f"scan {i + 1}: {key} recorded {a.get(key)}, re-run gives {b.get(key)} "
                    f"(tolerance {z_tol_mm:g} mm)"
                )
        if (a.get("error") is None) != (b.get("error") is None):  # texts hold paths
            problems.append(
                f"scan {i + 1}: error recorded {a.get('error')!r}, now {b.get('error')!r}"
            )
    return problems
