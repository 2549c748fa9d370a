"""θ_r over time: the calibrations of a batch summary by acquisition date, with control limits.

Pure computation (no files, no drawing): :func:`parse_summary` reads the text of a batch
``summary.csv``, :func:`trend` judges its calibrations; the ``needlect trend`` command
(:mod:`needlect.app.cli.trend`) writes the table, the CSV and the chart
(:mod:`needlect.outputs.trend_plot`).

The rules (docs/trend.md):

* **Calibrations** are the summary's ``offset-sweep`` rows with a θ_r; they are ordered by
  ``acquisition_date`` (then by path).  A calibration without a date cannot be placed and is
  left out, with a note.
* **Control limits** are mean ± 3 SD (sample standard deviation) of θ_r over a *reference*:
  with ``reference_until`` every calibration acquired on or before that date (the same limits
  for every point, the reference points judged against them too); without it the calibrations
  *before* each one (each point against its history, the limits following it).  A reference of
  fewer than :data:`MIN_REFERENCE` calibrations gives no limits: the point is not judged by them.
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
from collections.abc import Sequence
from dataclasses import dataclass

from needlect.errors import InvalidInputError

#: the turn that moves a needle tip 2.5 mm at 100 mm: the default step tolerance
DEFAULT_STEP_TOLERANCE_DEG = math.degrees(math.asin(2.5 / 100.0))
#: control limits are this many reference standard deviations either side of its mean
SIGMAS = 3.0
#: the fewest calibrations a reference needs to give limits (a standard deviation of two is
#: one difference)
MIN_REFERENCE = 3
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


@dataclass(frozen=True)
class TrendPoint:
    """A calibration judged: its reference's limits (None without enough reference), the step
    from the previous calibration (None for the first), and why it is flagged (empty: not)."""

    calibration: Calibration
    n_reference: int
    mean_deg: float | None
    sd_deg: float | None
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


def parse_date(text: str, what: str) -> datetime.date:
    """An ISO date ``YYYY-MM-DD`` (else InvalidInputError naming ``what``)."""
    try:
        if len(text) != 10:
            raise ValueError
        return datetime.date.fromisoformat(text)
    except ValueError:
        raise InvalidInputError(f"{what}: expected a date YYYY-MM-DD, got {text!r}") from None


def _number(text: str, what: str) -> float | None:
    if text.strip() == "":
        return None
    try:
        value = float(text)
    except ValueError:
        raise InvalidInputError(f"{what}: expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise InvalidInputError(f"{what}: expected a finite number, got {text!r}")
    return value


def parse_summary(text: str, name: str) -> tuple[list[Calibration], list[str]]:
    """The calibrations of a batch summary's CSV ``text`` (``name`` is its file, for messages)
    and notes on the calibrations left out (no acquisition date).

    Raises InvalidInputError when a column of :data:`REQUIRED_COLUMNS` is missing or a value
    is not what its column holds (naming the file, line and column)."""
    reader = csv.DictReader(io.StringIO(text))
    header = reader.fieldnames or []
    missing = [c for c in REQUIRED_COLUMNS if c not in header]
    if missing:
        found = ", ".join(header[:6]) + (", ..." if len(header) > 6 else "") if header else "none"
        raise InvalidInputError(
            f"{name}: not a batch summary: no column {', '.join(missing)} (columns: {found}); "
            "pass the summary.csv `needlect batch` writes"
        )
    calibrations: list[Calibration] = []
    undated: list[str] = []
    for row in reader:
        line = reader.line_num
        if (row.get("kind") or "") != "offset-sweep":
            continue
        theta = _number(row.get("theta_r_deg") or "", f"{name}:{line}: theta_r_deg")
        if theta is None:
            continue  # a sweep that could not be fitted
        path = row.get("path") or f"line {line}"
        date_text = (row.get("acquisition_date") or "").strip()
        if not date_text:
            undated.append(path)
            continue
        calibrations.append(
            Calibration(
                path=path,
                date=parse_date(date_text, f"{name}:{line}: acquisition_date"),
                theta_r_deg=theta,
                ci95_lo_deg=_number(
                    row.get("theta_r_ci95_lo_deg") or "", f"{name}:{line}: theta_r_ci95_lo_deg"
                ),
                ci95_hi_deg=_number(
                    row.get("theta_r_ci95_hi_deg") or "", f"{name}:{line}: theta_r_ci95_hi_deg"
                ),
            )
        )
    notes = []
    if undated:
        listed = ", ".join(undated[:5]) + (
            f" and {len(undated) - 5} more" if len(undated) > 5 else ""
        )
        notes.append(
            f"{len(undated)} calibration(s) without an acquisition date left out: {listed}"
        )
    return calibrations, notes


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
    fixed: list[float] | None = None
    if reference_until is not None:
        fixed = [c.theta_r_deg for c in ordered if c.date <= reference_until]
        if len(fixed) < MIN_REFERENCE:
            raise InvalidInputError(
                f"--reference-until {reference_until.isoformat()}: {len(fixed)} calibration(s) "
                f"on or before it; the reference needs at least {MIN_REFERENCE}"
            )
    points: list[TrendPoint] = []
    for i, c in enumerate(ordered):
        ref = fixed if fixed is not None else [p.theta_r_deg for p in ordered[:i]]
        mean = sd = lower = upper = None
        reasons: list[str] = []
        if len(ref) >= MIN_REFERENCE:
            mean = statistics.fmean(ref)
            sd = statistics.stdev(ref)
            lower, upper = mean - SIGMAS * sd, mean + SIGMAS * sd
            if not lower <= c.theta_r_deg <= upper:
                side = "below" if c.theta_r_deg < lower else "above"
                reasons.append(
                    f"θ_r {c.theta_r_deg:.3f}° {side} the control limits "
                    f"[{lower:.3f}°, {upper:.3f}°] (mean ± {SIGMAS:g} SD of {len(ref)})"
                )
        step = None if i == 0 else c.theta_r_deg - ordered[i - 1].theta_r_deg
        if step is not None and abs(step) > step_tolerance_deg:
            reasons.append(
                f"θ_r moved {step:+.3f}° from the previous calibration (tolerance "
                f"{step_tolerance_deg:.2f}°)"
            )
        points.append(TrendPoint(c, len(ref), mean, sd, lower, upper, step, tuple(reasons)))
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
        f"{'lower':>8} {'upper':>8} {'step':>7}  flag"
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
            f"{p.n_reference:>5} {_fmt(p.lower_deg, 8)} {_fmt(p.upper_deg, 8)} "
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
        f"step tolerance {t.step_tolerance_deg:.2f}° from the previous calibration",
    ]
    flagged = t.flagged
    lines.append(f"{len(t.points)} calibrations, {len(flagged)} flagged")
    for p in flagged:
        c = p.calibration
        lines.append(f"  {c.date.isoformat()} {c.path}: {'; '.join(p.reasons)}")
    lines += [f"note: {n}" for n in t.notes]
    return "\n".join(lines)
