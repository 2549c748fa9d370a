"""θ_r over time: the calibrations of a batch summary or an archive by acquisition date, with
control limits.

Pure computation (no files, no drawing): :func:`parse_summary` reads the text of a batch
``summary.csv``, :func:`summary_calibrations` the rows of its Parquet twin,
:func:`result_calibration` one ``calibration.json``; :func:`trend` judges the calibrations.
:mod:`needlect.trend_input` finds them on disk, and the ``needlect trend`` command
(:mod:`needlect.app.cli.trend`) writes the table, the CSV and the chart
(:mod:`needlect.outputs.trend_plot`).

The rules (docs/trend.md):

* **Calibrations** are the summary's ``offset-sweep`` rows with a θ_r; they are ordered by
  ``acquisition_date`` (then by path).  A calibration without a date cannot be placed and is
  left out, with a note.
* **Control limits** are mean ± 3 SD of θ_r over a *reference*: with ``reference_until``
  every calibration acquired on or before that date (the same limits for every point, the
  reference points judged against them too); without it the calibrations *before* each one
  (each point against its history, the limits following it).  A reference of fewer than
  :data:`MIN_REFERENCE` calibrations gives no limits: the point is not judged by them.
* **The SD's floor.** The SD the limits use is the largest of the reference's sample standard
  deviation, the root mean square of its calibrations' own standard uncertainties (each one's
  95 % interval's half-width / 1.96), and :data:`MIN_SD_DEG`.  The spread of calibrations
  cannot truly be smaller than the uncertainty each one reports: a few calibrations that agree
  more closely than that by chance would otherwise give limits so narrow that every later
  calibration leaves them.
* **Step**: a calibration whose θ_r differs from the previous one's by more than
  ``step_tolerance_deg`` is flagged too.  The default, asin(2.5 / 100) = 1.43°, is the turn
  that moves a needle's tip 2.5 mm (the position tolerance) at 100 mm from its pivot.
"""

from __future__ import annotations

import csv
import datetime
import io
import math
import statistics
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from needlect.errors import InvalidInputError

#: the turn that moves a needle tip 2.5 mm at 100 mm: the default step tolerance
DEFAULT_STEP_TOLERANCE_DEG = math.degrees(math.asin(2.5 / 100.0))
#: control limits are this many reference standard deviations either side of its mean
SIGMAS = 3.0
#: the fewest calibrations a reference needs to give limits (a standard deviation of two is
#: one difference)
MIN_REFERENCE = 3
#: a 95 % interval's half-width over this is the calibration's standard uncertainty (the normal
#: quantile: the sweep's Student-t interval is wider than ±1.96 SE, so this errs large, towards
#: wider limits and fewer flags)
Z95 = 1.959963984540054
#: the least SD the limits use: 3 of it, 0.143°, move a needle tip 0.25 mm (a tenth of the
#: 2.5 mm position tolerance) at 100 mm from its pivot
MIN_SD_DEG = math.degrees(math.asin(0.25 / 100.0)) / SIGMAS
#: the summary columns ``needlect trend`` reads
REQUIRED_COLUMNS = (
    "path",
    "kind",
    "acquisition_date",
    "theta_r_deg",
    "theta_r_ci95_lo_deg",
    "theta_r_ci95_hi_deg",
)
#: the columns of the trend's CSV, in order
TREND_COLUMNS = (
    "acquisition_date",
    "path",
    "theta_r_deg",
    "theta_r_ci95_lo_deg",
    "theta_r_ci95_hi_deg",
    "n_reference",
    "reference_mean_deg",
    "reference_sd_deg",
    "reference_u_deg",
    "limit_sd_deg",
    "lower_limit_deg",
    "upper_limit_deg",
    "step_deg",
    "flagged",
    "reasons",
)


@dataclass(frozen=True)
class Calibration:
    """One calibration of the summary: its θ_r and 95 % interval, by acquisition date."""

    path: str
    date: datetime.date
    theta_r_deg: float
    ci95_lo_deg: float | None = None
    ci95_hi_deg: float | None = None

    @property
    def u_deg(self) -> float | None:
        """The calibration's own standard uncertainty: its 95 % interval's half-width / 1.96
        (None without an interval)."""
        if self.ci95_lo_deg is None or self.ci95_hi_deg is None:
            return None
        return (self.ci95_hi_deg - self.ci95_lo_deg) / (2.0 * Z95)


@dataclass(frozen=True)
class TrendPoint:
    """A calibration judged: its reference's mean, sample SD, the RMS of its calibrations' own
    uncertainties, the SD the limits use and the limits (None without enough reference), the
    step from the previous calibration (None for the first), and why it is flagged (empty:
    not)."""

    calibration: Calibration
    n_reference: int
    mean_deg: float | None
    sd_deg: float | None
    u_deg: float | None
    limit_sd_deg: float | None
    lower_deg: float | None
    upper_deg: float | None
    step_deg: float | None
    reasons: tuple[str, ...]

    @property
    def flagged(self) -> bool:
        return bool(self.reasons)

    def row(self) -> dict[str, object]:
        """The point's row of the trend CSV (:data:`TREND_COLUMNS`; None: empty)."""
        c = self.calibration
        return {
            "acquisition_date": c.date.isoformat(),
            "path": c.path,
            "theta_r_deg": c.theta_r_deg,
            "theta_r_ci95_lo_deg": c.ci95_lo_deg,
            "theta_r_ci95_hi_deg": c.ci95_hi_deg,
            "n_reference": self.n_reference,
            "reference_mean_deg": self.mean_deg,
            "reference_sd_deg": self.sd_deg,
            "reference_u_deg": self.u_deg,
            "limit_sd_deg": self.limit_sd_deg,
            "lower_limit_deg": self.lower_deg,
            "upper_limit_deg": self.upper_deg,
            "step_deg": self.step_deg,
            "flagged": self.flagged,
            "reasons": "; ".join(self.reasons),
        }


@dataclass(frozen=True)
class Trend:
    """Every calibration judged, in date order, and what was left out of them."""

    points: tuple[TrendPoint, ...]
    reference_until: datetime.date | None
    step_tolerance_deg: float
    notes: tuple[str, ...] = ()

    @property
    def flagged(self) -> tuple[TrendPoint, ...]:
        return tuple(p for p in self.points if p.flagged)


def iso_date(text: str) -> datetime.date | None:
    """The ISO date ``YYYY-MM-DD`` that ``text`` is, exactly (None when it is not one)."""
    try:
        return datetime.date.fromisoformat(text) if len(text) == 10 else None
    except ValueError:
        return None


def parse_date(text: str, what: str) -> datetime.date:
    """An ISO date ``YYYY-MM-DD`` (else InvalidInputError naming ``what``)."""
    date = iso_date(text)
    if date is None:
        raise InvalidInputError(f"{what}: expected a date YYYY-MM-DD, got {text!r}")
    return date


def _number(value: object, what: str) -> float | None:
    """A finite number from a CSV cell (text), a Parquet or JSON value (a number), or None for
    an empty cell / a missing value; else InvalidInputError naming ``what``."""
    if value is None or (isinstance(value, str) and value.strip() == ""):
        return None
    if isinstance(value, bool):
        raise InvalidInputError(f"{what}: expected a number, got {value!r}")
    try:
        number = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise InvalidInputError(f"{what}: expected a number, got {value!r}") from None
    if not math.isfinite(number):
        raise InvalidInputError(f"{what}: expected a finite number, got {value!r}")
    return number


def _date(value: object, what: str) -> datetime.date | None:
    """A date from a cell or a JSON value (None when empty or missing)."""
    if value is None or (isinstance(value, str) and value.strip() == ""):
        return None
    if not isinstance(value, str):
        raise InvalidInputError(f"{what}: expected a date YYYY-MM-DD, got {value!r}")
    return parse_date(value.strip(), what)


def _undated_note(undated: Sequence[str]) -> list[str]:
    if not undated:
        return []
    listed = ", ".join(undated[:5]) + (f" and {len(undated) - 5} more" if len(undated) > 5 else "")
    return [f"{len(undated)} calibration(s) without an acquisition date left out: {listed}"]


def summary_calibrations(
    rows: Iterable[tuple[str, dict[str, object]]], columns: Sequence[str], name: str
) -> tuple[list[Calibration], list[str]]:
    """The calibrations of a batch summary's rows, each ``(where, row)`` (``where`` names the
    row in messages, e.g. ``summary.csv:3``; a row's values are text or numbers, None or ""
    when empty), and notes on the calibrations left out (no acquisition date).  ``columns``
    are the summary's columns, ``name`` its file.

    Raises InvalidInputError when a column of :data:`REQUIRED_COLUMNS` is missing or a value
    is not what its column holds (naming the file, line and column)."""
    missing = [c for c in REQUIRED_COLUMNS if c not in columns]
    if missing:
        found = (
            ", ".join(columns[:6]) + (", ..." if len(columns) > 6 else "") if columns else "none"
        )
        raise InvalidInputError(
            f"{name}: not a batch summary: no column {', '.join(missing)} (columns: {found}); "
            "pass the summary.csv or summary.parquet `needlect batch` writes"
        )
    calibrations: list[Calibration] = []
    undated: list[str] = []
    for where, row in rows:
        if (row.get("kind") or "") != "offset-sweep":
            continue
        theta = _number(row.get("theta_r_deg"), f"{where}: theta_r_deg")
        if theta is None:
            continue  # a sweep that could not be fitted
        path = str(row.get("path") or where)
        date = _date(row.get("acquisition_date"), f"{where}: acquisition_date")
        if date is None:
            undated.append(path)
            continue
        calibrations.append(
            Calibration(
                path=path,
                date=date,
                theta_r_deg=theta,
                ci95_lo_deg=_number(
                    row.get("theta_r_ci95_lo_deg"), f"{where}: theta_r_ci95_lo_deg"
                ),
                ci95_hi_deg=_number(
                    row.get("theta_r_ci95_hi_deg"), f"{where}: theta_r_ci95_hi_deg"
                ),
            )
        )
    return calibrations, _undated_note(undated)


def parse_summary(text: str, name: str) -> tuple[list[Calibration], list[str]]:
    """The calibrations of a batch summary's CSV ``text`` (``name`` is its file, for messages)
    and notes on the calibrations left out (:func:`summary_calibrations`)."""
    reader = csv.DictReader(io.StringIO(text))
    columns = list(reader.fieldnames or [])
    if not all(c in columns for c in REQUIRED_COLUMNS):
        return summary_calibrations([], columns, name)  # raises, naming the missing columns
    rows = ((f"{name}:{reader.line_num}", dict(row)) for row in reader)
    return summary_calibrations(rows, columns, name)


def result_calibration(doc: object, path: str, name: str) -> Calibration | str | None:
    """The calibration of one result JSON ``doc`` (a ``calibration.json``; ``name`` is its file,
    ``path`` the study it is shown as): a :class:`Calibration`; ``path`` itself when it has
    no acquisition date (left out, with a note); None when it is no calibration with a θ_r (a
    verification, a mount sweep, a sweep that could not be fitted).

    Raises InvalidInputError when ``doc`` is not a needlect result or a value is not what its
    key holds (naming the file and the key)."""
    if not isinstance(doc, dict) or not isinstance(doc.get("kind"), str):
        raise InvalidInputError(f'{name}: not a needlect result (no "kind")')
    if doc["kind"] != "offset-sweep":
        return None
    theta = _number(doc.get("theta_r_deg"), f"{name}: theta_r_deg")
    if theta is None:
        return None
    ci = doc.get("theta_r_ci95_deg")
    if ci is not None and not (isinstance(ci, list) and len(ci) == 2):
        raise InvalidInputError(f"{name}: theta_r_ci95_deg: expected [lo, hi], got {ci!r}")
    lo, hi = (None, None) if ci is None else ci
    date = _date(doc.get("acquisition_date"), f"{name}: acquisition_date")
    if date is None:
        return path
    return Calibration(
        path=path,
        date=date,
        theta_r_deg=theta,
        ci95_lo_deg=_number(lo, f"{name}: theta_r_ci95_deg[0]"),
        ci95_hi_deg=_number(hi, f"{name}: theta_r_ci95_deg[1]"),
    )


def result_calibrations(
    docs: Iterable[tuple[str, str, object]],
) -> tuple[list[Calibration], list[str]]:
    """The calibrations of result JSONs, each ``(path, name, doc)`` as
    :func:`result_calibration` takes them, and notes on those left out (no acquisition date)."""
    calibrations: list[Calibration] = []
    undated: list[str] = []
    for path, name, doc in docs:
        c = result_calibration(doc, path, name)
        if isinstance(c, Calibration):
            calibrations.append(c)
        elif c is not None:
            undated.append(c)
    return calibrations, _undated_note(undated)


def _limits(ref: Sequence[Calibration]) -> tuple[float, float, float | None, float]:
    """The reference's mean, sample SD, RMS own uncertainty (None: no calibration of it has an
    interval) and the SD the limits use (the largest of those and :data:`MIN_SD_DEG`)."""
    values = [c.theta_r_deg for c in ref]
    mean, sd = statistics.fmean(values), statistics.stdev(values)
    own = [u for c in ref if (u := c.u_deg) is not None]
    u = math.sqrt(statistics.fmean([x * x for x in own])) if own else None
    return mean, sd, u, max(sd, u or 0.0, MIN_SD_DEG)


def trend(
    calibrations: Sequence[Calibration],
    *,
    reference_until: datetime.date | None = None,
    step_tolerance_deg: float = DEFAULT_STEP_TOLERANCE_DEG,
    notes: Sequence[str] = (),
) -> Trend:
    """Judge ``calibrations`` by the rules of the module docstring (in date order, then path).

    Raises InvalidInputError when there is no calibration, or ``reference_until`` leaves fewer
    than :data:`MIN_REFERENCE` calibrations in the reference."""
    if not calibrations:
        raise InvalidInputError("no calibration (offset-sweep with θ_r and acquisition date)")
    if not (math.isfinite(step_tolerance_deg) and step_tolerance_deg > 0):
        raise InvalidInputError(
            f"--step-tolerance-deg: expected a positive number, got {step_tolerance_deg}"
        )
    ordered = sorted(calibrations, key=lambda c: (c.date, c.path))
    fixed: list[Calibration] | None = None
    if reference_until is not None:
        fixed = [c for c in ordered if c.date <= reference_until]
        if len(fixed) < MIN_REFERENCE:
            raise InvalidInputError(
                f"--reference-until {reference_until.isoformat()}: {len(fixed)} calibration(s) "
                f"on or before it; the reference needs at least {MIN_REFERENCE}"
            )
    points: list[TrendPoint] = []
    for i, c in enumerate(ordered):
        ref = fixed if fixed is not None else ordered[:i]
        mean = sd = u = limit_sd = lower = upper = None
        reasons: list[str] = []
        if len(ref) >= MIN_REFERENCE:
            mean, sd, u, limit_sd = _limits(ref)
            lower, upper = mean - SIGMAS * limit_sd, mean + SIGMAS * limit_sd
            if not lower <= c.theta_r_deg <= upper:
                side = "below" if c.theta_r_deg < lower else "above"
                reasons.append(
                    f"θ_r {c.theta_r_deg:.3f}° {side} the control limits "
                    f"[{lower:.3f}°, {upper:.3f}°] (mean ± {SIGMAS:g} × {limit_sd:.3f}° of "
                    f"{len(ref)})"
                )
        step = None if i == 0 else c.theta_r_deg - ordered[i - 1].theta_r_deg
        if step is not None and abs(step) > step_tolerance_deg:
            reasons.append(
                f"θ_r moved {step:+.3f}° from the previous calibration (tolerance "
                f"{step_tolerance_deg:.2f}°)"
            )
        points.append(
            TrendPoint(c, len(ref), mean, sd, u, limit_sd, lower, upper, step, tuple(reasons))
        )
    return Trend(tuple(points), reference_until, step_tolerance_deg, tuple(notes))


def _cell(v: object) -> object:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.6f}"
    return v


def trend_csv(t: Trend) -> str:
    """The trend as CSV text (:data:`TREND_COLUMNS`; empty cells for no value)."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(TREND_COLUMNS), lineterminator="\n")
    writer.writeheader()
    for p in t.points:
        writer.writerow({k: _cell(v) for k, v in p.row().items()})
    return buf.getvalue()


def _fmt(v: float | None, width: int, places: int = 3) -> str:
    return f"{'' if v is None else f'{v:.{places}f}':>{width}}"


def format_trend(t: Trend) -> str:
    """The trend as a text table, one line per calibration, then the rules and the flags."""
    width = max([len("study"), *(len(p.calibration.path) for p in t.points)])
    head = (
        f"{'date':<10} {'study':<{width}} {'θ_r':>8} {'95% CI':>19} {'n_ref':>5} "
        f"{'SD':>6} {'lower':>8} {'upper':>8} {'step':>7}  flag"
    )
    lines = [head]
    for p in t.points:
        c = p.calibration
        ci = (
            f"[{c.ci95_lo_deg:.3f}, {c.ci95_hi_deg:.3f}]"
            if c.ci95_lo_deg is not None and c.ci95_hi_deg is not None
            else ""
        )
        lines.append(
            f"{c.date.isoformat():<10} {c.path:<{width}} {_fmt(c.theta_r_deg, 8)} {ci:>19} "
            f"{p.n_reference:>5} {_fmt(p.limit_sd_deg, 6)} {_fmt(p.lower_deg, 8)} "
            f"{_fmt(p.upper_deg, 8)} "
            f"{_fmt(p.step_deg, 7)}  {'FLAG' if p.flagged else ''}"
        )
    ref = (
        f"the calibrations on or before {t.reference_until.isoformat()}"
        if t.reference_until is not None
        else "the calibrations before each one"
    )
    lines += [
        "",
        f"limits: mean ± {SIGMAS:g} SD of {ref} (none with fewer than {MIN_REFERENCE}); "
        "SD: the largest of the reference's sample SD, the RMS of its calibrations' own "
        f"uncertainties (95 % half-width / 1.96) and {MIN_SD_DEG:.4f}°; "
        f"step tolerance {t.step_tolerance_deg:.2f}° from the previous calibration",
    ]
    flagged = t.flagged
    lines.append(f"{len(t.points)} calibrations, {len(flagged)} flagged")
    for p in flagged:
        c = p.calibration
        lines.append(f"  {c.date.isoformat()} {c.path}: {'; '.join(p.reasons)}")
    lines += [f"note: {n}" for n in t.notes]
    return "\n".join(lines)
