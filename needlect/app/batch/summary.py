"""The batch's summary: one row per study (:class:`StudyOutcome`), made from a study's result
JSON, the batch's exit code from its rows, and the table written as CSV and Parquet and printed
for the terminal."""

from __future__ import annotations

import csv
import io
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Literal

from needlect.errors import (
    EXIT_INVALID_INPUT,
    EXIT_MEASUREMENT_FAILED,
    EXIT_OK,
)
from needlect.notes import is_informational

#: Exit code of a study that raised an unexpected (non-needlect) error: a bug, please report it.
EXIT_INTERNAL_ERROR = 1

Status = Literal["ok", "failed", "invalid", "error"]
STATUS_OF_EXIT = {
    EXIT_OK: "ok",
    EXIT_MEASUREMENT_FAILED: "failed",
    EXIT_INVALID_INPUT: "invalid",
}


#: Columns of the summary table, in order.
SUMMARY_COLUMNS = (
    "path",
    "kind",
    "acquisition_date",
    "status",
    "exit_code",
    "theta_r_deg",
    "theta_r_ci95_lo_deg",
    "theta_r_ci95_hi_deg",
    "step_scale",
    "sweep_angle_error_deg",
    "max_angle_error_deg",
    "max_position_error_mm",
    "verdict",
    "n_scans",
    "n_failed_scans",
    "n_warnings",
    "error",
    "skipped",
    "seconds",
    "result",
)


@dataclass(frozen=True)
class StudyOutcome:
    """One row of the batch summary (see :data:`SUMMARY_COLUMNS`).

    ``status`` is ``ok``, ``failed`` (valid input, a measurement or the fit failed: exit 3),
    ``invalid`` (the input cannot be used: exit 2) or ``error`` (an unexpected error: exit 1).
    ``verdict`` is ``pass``/``fail`` against the study's tolerances (eq. 24/25), or empty when
    nothing could be judged.  ``result`` is the result JSON relative to the batch output folder.
    """

    path: str
    kind: str | None
    status: Status
    exit_code: int
    #: the result's ``acquisition_date`` (ISO ``YYYY-MM-DD``), None when it has none
    acquisition_date: str | None = None
    theta_r_deg: float | None = None
    theta_r_ci95_lo_deg: float | None = None
    theta_r_ci95_hi_deg: float | None = None
    #: the calibration's motion check: how far the needle moved per mm of y_W (1: exact steps)
    step_scale: float | None = None
    #: eq. 24 of the calibration's sweep direction (the mean of its scans' directions)
    sweep_angle_error_deg: float | None = None
    max_angle_error_deg: float | None = None
    max_position_error_mm: float | None = None
    verdict: str | None = None
    n_scans: int | None = None
    n_failed_scans: int | None = None
    n_warnings: int = 0
    error: str | None = None
    skipped: bool = False
    seconds: float = 0.0
    result: str | None = None

    def to_row(self) -> dict[str, Any]:
        """The summary row (plain Python values)."""
        return {name: getattr(self, name) for name in SUMMARY_COLUMNS}

    @classmethod
    def from_row(cls, row: dict[str, Any]) -> StudyOutcome:
        """Inverse of :meth:`to_row` (unknown keys ignored)."""
        names = {f.name for f in fields(cls)}
        return cls(**{k: v for k, v in row.items() if k in names})


def _max(values: Sequence[Any]) -> float | None:
    vals = [float(v) for v in values if v is not None]
    return max(vals) if vals else None


def outcome_from_result(
    key: str, doc: dict[str, Any], exit_code: int, seconds: float, result: str | None
) -> StudyOutcome:
    """The summary row of a finished study from its result JSON (calibration or verification)."""
    scans = doc.get("scans") or []
    n_failed = sum(1 for s in scans if s.get("error"))
    # the informational notes (a clipped needle, a scout left out) are no problem: not counted
    n_warn = sum(
        sum(not is_informational(w) for w in s.get("warnings") or []) for s in scans
    ) + len(doc.get("warnings") or [])
    ci = doc.get("theta_r_ci95_deg") or [None, None]
    errors = [s.get("error") for s in scans if s.get("error")]
    if doc.get("fit_error"):
        errors.append(doc["fit_error"])
    for name in ("verify_error", "error"):
        if doc.get(name):
            errors.append(doc[name])
    max_angle = doc.get("max_angle_error_deg")
    if max_angle is None:
        max_angle = _max([s.get("angle_error_deg") for s in scans])
    verdict: str | None = None
    if "within_tolerance" in doc:  # a verification
        judged_any = max_angle is not None or doc.get("max_position_error_mm") is not None
        if doc["within_tolerance"] is not None and judged_any:
            verdict = "pass" if doc["within_tolerance"] else "fail"
    else:
        judged = [s.get("within_angle_tolerance") for s in scans]
        judged = [j for j in judged if j is not None]
        if judged and exit_code == EXIT_OK:
            verdict = "pass" if all(judged) else "fail"
        elif judged and not all(judged):
            verdict = "fail"
    return StudyOutcome(
        path=key,
        kind=doc.get("kind"),
        acquisition_date=doc.get("acquisition_date"),
        status=STATUS_OF_EXIT.get(exit_code, "error"),  # type: ignore[arg-type]
        exit_code=exit_code,
        theta_r_deg=doc.get("theta_r_deg"),
        theta_r_ci95_lo_deg=ci[0],
        theta_r_ci95_hi_deg=ci[1],
        step_scale=(doc.get("motion_check") or {}).get("step_scale"),
        sweep_angle_error_deg=(doc.get("sweep_direction") or {}).get("angle_error_deg"),
        max_angle_error_deg=max_angle,
        max_position_error_mm=doc.get("max_position_error_mm"),
        verdict=verdict,
        n_scans=len(scans) if scans else doc.get("n_scans"),
        n_failed_scans=n_failed,
        n_warnings=n_warn,
        error="; ".join(errors) if errors else None,
        seconds=round(seconds, 3),
        result=result,
    )


@dataclass
class BatchResult:
    """Every study's row (in the order of the studies) and the batch's exit code."""

    outcomes: list[StudyOutcome] = field(default_factory=list)

    @property
    def exit_code(self) -> int:
        """1 if any study hit an unexpected error, else 2 if any was invalid input, else 3 if
        any measurement failed, else 0."""
        codes = {o.exit_code for o in self.outcomes}
        for code in (EXIT_INTERNAL_ERROR, EXIT_INVALID_INPUT, EXIT_MEASUREMENT_FAILED):
            if code in codes:
                return code
        return EXIT_OK

    @property
    def failed(self) -> list[StudyOutcome]:
        """The rows of the studies that did not succeed."""
        return [o for o in self.outcomes if o.exit_code != EXIT_OK]


def summary_csv(outcomes: Sequence[StudyOutcome]) -> str:
    """The summary table as CSV text (header row, then one row per study; empty = missing)."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(SUMMARY_COLUMNS), lineterminator="\n")
    writer.writeheader()
    for o in outcomes:
        writer.writerow({k: "" if v is None else v for k, v in o.to_row().items()})
    return buf.getvalue()


def _arrow_table(outcomes: Sequence[StudyOutcome]) -> Any:
    import pyarrow as pa

    types = {
        "path": pa.string(),
        "kind": pa.string(),
        "acquisition_date": pa.string(),
        "status": pa.string(),
        "exit_code": pa.int32(),
        "verdict": pa.string(),
        "n_scans": pa.int32(),
        "n_failed_scans": pa.int32(),
        "n_warnings": pa.int32(),
        "error": pa.string(),
        "skipped": pa.bool_(),
        "result": pa.string(),
    }
    schema = pa.schema([(c, types.get(c, pa.float64())) for c in SUMMARY_COLUMNS])
    rows = [o.to_row() for o in outcomes]
    return pa.Table.from_pylist(rows, schema=schema)


#: The batch summary's files in the output folder.
SUMMARY_NAMES = ("summary.csv", "summary.parquet")


def write_summary(out_dir: str | Path, outcomes: Sequence[StudyOutcome]) -> tuple[Path, Path]:
    """Write ``summary.csv`` and ``summary.parquet`` into ``out_dir`` (atomically)."""
    import pyarrow.parquet as pq

    from needlect.outputs.write import atomic_path, write_text_atomic

    out = Path(out_dir)
    csv_path = write_text_atomic(out / SUMMARY_NAMES[0], summary_csv(outcomes))
    pq_path = out / SUMMARY_NAMES[1]
    with atomic_path(pq_path) as tmp:
        pq.write_table(_arrow_table(outcomes), tmp)
    return csv_path, pq_path


def format_outcomes(outcomes: Sequence[StudyOutcome]) -> str:
    """A terminal table of the batch (one line per study)."""
    from needlect.outputs.summary import table

    def num(x: float | None, digits: int = 3) -> str:
        return "-" if x is None else f"{x:.{digits}f}"

    body = []
    for o in outcomes:
        ci = (
            f"[{num(o.theta_r_ci95_lo_deg)}, {num(o.theta_r_ci95_hi_deg)}]"
            if o.theta_r_ci95_lo_deg is not None
            else "-"
        )
        body.append(
            [
                o.path,
                o.kind or "-",
                o.status + (" (skipped)" if o.skipped else ""),
                num(o.theta_r_deg),
                ci,
                num(o.max_angle_error_deg),
                num(o.max_position_error_mm),
                o.verdict or "-",
                str(o.n_warnings),
                _short(_in_row(o)),
            ]
        )
    text = table(
        [
            "study",
            "kind",
            "status",
            "θ_r °",
            "95% CI °",
            "max ang °",
            "max pos mm",
            "verdict",
            "warn",
            "error",
        ],
        body,
    )
    # the errors cut in the table, whole (a message of several lines indented under its study)
    cut = [o for o in outcomes if o.error and _short(_in_row(o)) != _in_row(o)]
    if cut:
        text += "\n\nerrors:\n" + "\n".join(
            f"  {o.path}: " + (o.error or "").replace("\n", "\n    ") for o in cut
        )
    return text


def _in_row(o: StudyOutcome) -> str:
    """The study's error as its row shows it: on one line, and without the study's own folder
    where the message starts with it (the row names the study)."""
    text = " ".join((o.error or "").split())
    folder = o.path.rstrip("/") + "/"
    at = text.find(folder)
    # the message's first word is a path in the study (its folder whole, not a name's end)
    if at >= 0 and " " not in text[:at] and (at == 0 or text[at - 1] == "/"):
        text = text[at + len(folder) :]
    return text


#: the error column's width in the batch's table; longer errors follow the table whole
ERROR_COLUMN_CHARS = 60


def _short(text: str, n: int = ERROR_COLUMN_CHARS) -> str:
    """``text`` cut to at most ``n`` characters at a word's end, with " …" where it was cut."""
    if len(text) <= n:
        return text
    head = text[: n - 2]
    cut = head.rsplit(" ", 1)[0] if " " in head else head
    return cut.rstrip(" ,;:") + " …"
