"""The chart of ``needlect trend`` (a PNG for a QA log), drawn with matplotlib (the ``plot``
extra): dates on x, each calibration's θ_r with its 95 % interval as an error bar, the control
limits and the reference mean as lines, flagged calibrations marked.  The rules are
:mod:`needlect.trend`'s; this module only draws them."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from needlect.errors import InvalidInputError
from needlect.outputs.write import atomic_path
from needlect.trend import SIGMAS, Trend

INSTALL_HINT = "pip install 'needlect[plot]'"


def require_matplotlib() -> None:
    """InvalidInputError with the install hint when matplotlib is not installed."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise InvalidInputError(
            f"--png needs matplotlib, which is not installed: {INSTALL_HINT} (or leave out --png)"
        ) from None


def draw_trend(t: Trend, destination: str | Path, width_px: int, height_px: int) -> Path:
    """Draw ``t`` into a ``width_px`` × ``height_px`` PNG at ``destination`` (atomically)."""
    require_matplotlib()
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    dpi = 100
    fig = Figure(figsize=(width_px / dpi, height_px / dpi), dpi=dpi, layout="constrained")
    FigureCanvasAgg(fig)
    ax: Any = fig.add_subplot()
    pts = t.points
    dates = [p.calibration.date for p in pts]
    theta = [p.calibration.theta_r_deg for p in pts]
    lo = [
        p.calibration.theta_r_deg - p.calibration.ci95_lo_deg
        if p.calibration.ci95_lo_deg is not None
        else 0.0
        for p in pts
    ]
    hi = [
        p.calibration.ci95_hi_deg - p.calibration.theta_r_deg
        if p.calibration.ci95_hi_deg is not None
        else 0.0
        for p in pts
    ]
    ref = "reference" if t.reference_until is not None else "calibrations before"

    def line(values: list[float | None], **kw: Any) -> None:
        # each point's own limits, held halfway to its neighbours
        ax.plot(
            dates, [float("nan") if v is None else v for v in values], drawstyle="steps-mid", **kw
        )

    line([p.mean_deg for p in pts], color="0.4", lw=1, ls="-", label=f"mean of {ref}")
    line([p.upper_deg for p in pts], color="tab:red", lw=1, ls="--", label=f"mean ± {SIGMAS:g} SD")
    line([p.lower_deg for p in pts], color="tab:red", lw=1, ls="--")
    if t.reference_until is not None:
        ax.axvline(t.reference_until, color="0.6", lw=0.8, ls=":", label="end of reference")
    ax.errorbar(
        dates,
        theta,
        yerr=[lo, hi],
        fmt="o",
        color="tab:blue",
        ms=4,
        capsize=3,
        label="θ_r (95 % interval)",
    )
    flagged = [p for p in pts if p.flagged]
    if flagged:
        ax.plot(
            [p.calibration.date for p in flagged],
            [p.calibration.theta_r_deg for p in flagged],
            "X",
            color="tab:red",
            ms=10,
            label="flagged",
        )
        for p in flagged:
            ax.annotate(
                p.calibration.path,
                (p.calibration.date, p.calibration.theta_r_deg),
                xytext=(6, 6),
                textcoords="offset points",
                fontsize="small",
                color="tab:red",
            )
    ax.margins(x=0.08)  # room for the last flagged point's label
    ax.set_xlabel("acquisition date")
    ax.set_ylabel("θ_r (deg)")
    ax.set_title(f"θ_r over time: {len(pts)} calibrations, {len(flagged)} flagged")
    ax.grid(True, color="0.9")
    ax.legend(loc="best", fontsize="small")
    ax.tick_params(axis="x", labelrotation=30)
    dest = Path(destination)
    with atomic_path(dest) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    return dest
