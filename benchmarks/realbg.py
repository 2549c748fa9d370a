"""Accuracy on real CT backgrounds: offset sweeps rendered into real series (prints a table).

Each row is one offset sweep written by ``needlect synth --background`` (the needle of the
phantom's model rendered into copies of a real series, with known truth) and calibrated by
``needlect calibrate`` (``needlect.app.pipeline.calibrate_study``, DICOM round trip included).  The
series are the four of ``../shared/realct/`` (see its README; extracted into a temporary folder),
each at its own slice thickness, geometry and storage:

* ``philips 1mm``: Philips head phantom, 1 mm bone kernel, skull vertex (skull, air inside);
* ``philips 2.5mm tilt``: Philips head phantom, 2.5 mm, +16.5° gantry tilt;
* ``ge 4/7mm tilt``: GE human head, +18.5° tilt, 4 mm slices every 4 mm then 7 mm ones every
  7 mm (16-bit signed storage: metal is not clipped at 3071 HU there); ``ge 7mm part`` puts
  the sweep in the 7 mm slices of the head's top;
* ``pelvis 3mm``: human abdomen and pelvis, 3 mm pixels and slices, a metal hip implant
  beside the sweep.

Every needle is vertical and enters from the air above the body through the skin (and the
skull or the abdomen's wall); ``tips in bone`` rows put the tip at the height where the most
scans' tips lie in bone (shorter sweeps over flatter bone).  The needle is rendered through a
Gaussian slice profile (``needlect synth --ssp``); the ``triangle SSP`` and ``rect SSP`` rows
render the Philips 1 mm skull's two sweeps through a triangular and a flat profile of the same
FWHM, since the scanner's is not known and the slice-phase bias depends on it.  Columns:

* ``θ err°``: |θ_r − truth|; ``alias°``: how far a slice-phase bias could move θ_r where the
  sweep's phases follow its line (``slice_phase_correction.alias_bound_deg``; ``nan`` where it
  is not computed: tilted or uneven stacks, or a correction applied);
* ``z rms`` / ``z max``: the z the sweep fit used − the true z (mm);
* ``tip max`` / ``root max``: worst distance of the tip / root calibration.json reports (after
  the sweep's slice-phase correction where it applied one) from the truth (mm);
* ``len max``: worst |measured − true| length root to tip (mm);
* ``tip swp``: worst distance of the tip the sweep's parallel tip and root lines place at each
  scan (``tip_sweep_mm``) from the truth (mm); ``len swp``: |the lines' distance
  (``sweep_ends.length_mm``) − the true length| (mm);
* ``silent``: scans measured more than 1 mm short with no warning about their extent (a scan
  warning that names its tip or root, an edge, a piece or a cut, or a length shorter or longer
  than the sweep's other needles);
* ``warned``: scans with a warning about their extent (as for ``silent``), whatever their
  length;
* ``bone``: scans whose tip lies in bone (≥ 300 HU of the background) / scans; ``meas``: scans
  measured / scans.

Targets: θ_r ≤ 0.02° at 1 mm, ≤ 0.03° at 2.5 mm, ≤ 0.05° at 4–5 mm; z ≤ 0.05 / 0.10 / 0.15 mm
at 1 / 2.5 / 5 mm; tip ≤ 0.5 mm; length ≤ 1 mm; silent pieces 0.

``--random N`` draws instead N sweeps a series (``--seed``): θ_r from −20° to 20°, an 18, 16 or
20 G needle, half of them with the middle needle at an x_CT from −30 to 30 mm (the rest over
the body's centre), three in ten with tips in bone and the rest 10–60 mm deep; the travel is
the longest that fits, as for the rows (a draw the series cannot hold is drawn again: the
planner refuses one whose needle would show less than 30 mm).  Per series: the sweeps and those
fitted; θ_r's error (median, 90th percentile, worst), how many are beyond the series' target
(3 mm: 0.035°, between the 2.5 and 4 mm ones), and how many intervals hold the truth; the
sweeps' worst tips (``tip``: the scans' own, after the sweep's depth correction; ``swp``:
``tip_sweep_mm``), median and worst; the worst length; the silent pieces, the scans not
measured, and the scans left out as contradicting their sweep.
Then each sweep beyond a target, or with scans not measured or left out, by its draw.

``--verification`` prints instead, per series, a position check (y_d) and a posture check
(φ_A) written by ``needlect synth --background --kind ...`` (compensated with the true θ_r;
the paper's range, shrunk where the body is small) and verified by ``needlect verify``
(``needlect.app.pipeline.verify_study``).  Columns:

* ``range``: the motion's range (mm, or ± deg), ``*`` where the paper's was shrunk to fit;
  ``L``: the needle's length root to tip (mm);
* ``meas``: scans measured / scans;
* ``pos err``: worst |measured − true| doctor-frame position (mm): the reference command plus
  the true tip motion is what a perfect measurement reads; ``ang err``: worst eq. 24 angle
  between the measured and the true needle direction (deg);
* ``verdict``: ``needlect verify``'s (``in``/``OUT`` of tolerance) and whether it is the
  exact needles' (the phantom check's: ``=``) or not (``≠``);
* ``tip max``: worst distance of the measured tip from the truth (mm); ``silent``: as above.

    .venv/bin/python benchmarks/realbg.py                   # every row (about 3 minutes)
    .venv/bin/python benchmarks/realbg.py --quick           # one row per series
    .venv/bin/python benchmarks/realbg.py --series philips-1mm --keep out/realbg
    .venv/bin/python benchmarks/realbg.py --realct DIR      # the series from elsewhere
    .venv/bin/python benchmarks/realbg.py --verification    # the verification rows
    .venv/bin/python benchmarks/realbg.py --random 10       # random sweeps (about 5 minutes)
"""

from __future__ import annotations

from needlect.workers import one_blas_thread

# as the needlect command does (cli.run), before anything loads numpy
one_blas_thread()

import argparse
import json
import math
import re
import sys
import tarfile
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from needlect import frames
from needlect.app.pipeline import calibrate_study, verify_study
from needlect.errors import InvalidInputError
from needlect.results import scan_id, scan_warnings
from needlect.robot import default_robot
from needlect.synth.background import BackgroundRender, read_background
from needlect.synth.background_checks import BackgroundCheck, plan_background_check
from needlect.synth.background_study import BackgroundWriteOptions, write_background_study
from needlect.synth.background_sweep import BackgroundSweep, plan_background_sweep
from needlect.synth.twin import TwinSetup

REALCT = Path(__file__).resolve().parents[1].parent / "shared" / "realct"

#: words (and phrases) of a scan warning that speaks of the needle's extent: its ends, an edge
#: of the field of view or the stack ("may not cover it fully"), a piece or a cut, a length
#: that departs from the sweep's ("X mm shorter than the sweep's other needles").  Not "length"
#: alone: the direction's warning on gapped slices speaks of a rise over the needle's length.
EXTENT_WORDS = (
    "short",
    "mm shorter",
    "mm longer",
    "cut",
    "edge",
    "tip",
    "root",
    "piece",
    "whole",
    "field of view",
    "cover",
)


@dataclass(frozen=True)
class Row:
    key: str
    archive: str
    label: str
    sweep: BackgroundSweep = field(default_factory=BackgroundSweep)
    quick: bool = True
    #: how the needle is rendered: the slice profile's shape (Gaussian unless said)
    render: BackgroundRender = field(default_factory=BackgroundRender)


ROWS = (
    Row("philips-1mm", "philips-head-bone-1mm", "philips 1mm skull"),
    # the step the first row's warning names: z steps of 1.5 slice spacings (the phases alternate)
    Row(
        "philips-1mm-8.6",
        "philips-head-bone-1mm",
        "philips 1mm skull, 8.6 mm steps",
        BackgroundSweep(travel_mm=86.0),
        quick=False,
    ),
    # the first two rows with the needle seen through a triangular and a flat (rect) slice
    # profile of the same FWHM: the scanner's profile is not known, and the slice-phase bias
    # that the first row's steps cannot tell from the slope depends on its shape
    *(
        Row(
            f"philips-1mm{key}-{ssp}",
            "philips-head-bone-1mm",
            f"{label}, {ssp} SSP",
            sweep,
            render=BackgroundRender(ssp=ssp),
            quick=False,
        )
        for key, label, sweep in (
            ("", "philips 1mm skull", BackgroundSweep()),
            ("-8.6", "philips 1mm 8.6 mm", BackgroundSweep(travel_mm=86.0)),
        )
        for ssp in ("triangle", "rect")
    ),
    Row(
        "philips-1mm-bone",
        "philips-head-bone-1mm",
        "philips 1mm tips in bone",
        BackgroundSweep(travel_mm=30.0, tip_in_bone=True),
        quick=False,
    ),
    Row("philips-2.5mm-tilt", "philips-head-tilt16.5", "philips 2.5mm tilt +16.5°"),
    Row("ge-tilt", "ge-head-tilt18.5-uneven", "ge 4/7mm tilt +18.5° uneven"),
    # the needle wholly in the 7 mm slices (the head's top): it crosses them at 18.5° and shows
    # as a piece in each, below the skull's edges
    Row(
        "ge-tilt-7mm",
        "ge-head-tilt18.5-uneven",
        "ge 7mm part, tilt +18.5°",
        BackgroundSweep(travel_mm=40.0, center_x_mm=0.0, center_z_mm=75.0),
        quick=False,
    ),
    Row(
        "ge-tilt-bone",
        "ge-head-tilt18.5-uneven",
        "ge 4/7mm tilt, tips in bone",
        BackgroundSweep(travel_mm=40.0, tip_in_bone=True),
        quick=False,
    ),
    Row("pelvis", "totalseg-pelvis-implant-3mm", "pelvis 3mm beside implant"),
    Row(
        "pelvis-bone",
        "totalseg-pelvis-implant-3mm",
        "pelvis 3mm tips in bone",
        BackgroundSweep(travel_mm=30.0, tip_in_bone=True),
        quick=False,
    ),
)


@dataclass(frozen=True)
class VerificationRow:
    key: str
    archive: str
    label: str
    check: BackgroundCheck


#: per series a position check along Y_D and a posture check of φ_A, compensated
VERIFICATION_ROWS = tuple(
    VerificationRow(f"{key}-{what}", archive, f"{label} {what}", BackgroundCheck(kind, axis))
    for key, archive, label in (
        ("philips-1mm", "philips-head-bone-1mm", "philips 1mm"),
        ("philips-2.5mm-tilt", "philips-head-tilt16.5", "philips 2.5mm tilt"),
        ("ge-tilt", "ge-head-tilt18.5-uneven", "ge 4/7mm tilt"),
        ("pelvis", "totalseg-pelvis-implant-3mm", "pelvis 3mm"),
    )
    for what, kind, axis in (
        ("position", "position-check", "y_d"),
        ("posture", "posture-check", "phi_a"),
    )
)
THETA_R_DEG = -10.08


def extract(realct: Path, archive: str, into: Path) -> Path:
    """The series folder of ``archive`` (extracted into ``into`` once)."""
    folder = into / archive
    if not folder.is_dir():
        with tarfile.open(realct / f"{archive}.tar.xz") as tar:
            tar.extractall(into, filter="data")
    return folder


_EXTENT = re.compile(r"\b(" + "|".join(re.escape(w) for w in EXTENT_WORDS) + r")s?\b")


def extent_warned(warnings: list[str]) -> bool:
    """Whether one of a scan's warnings speaks of the needle's extent (whole words)."""
    return any(_EXTENT.search(text.lower()) for text in warnings)


def calibrated_row(
    row: Row, series: Path, out: Path, planned: tuple[Any, Any] | None = None
) -> tuple[Any, dict[str, Any], Any]:
    """The offset sweep of ``row`` written into ``series`` at ``out`` and calibrated: the
    background read, the study's truth and the calibration (``calibrate_study``'s result).
    ``planned``: the background already read and the sweep already planned on it."""
    bg, plan = planned if planned is not None else (read_background(series), None)
    if plan is None:
        plan = plan_background_sweep(bg.volume, row.sweep)
    write_background_study(bg, plan, out, BackgroundWriteOptions(render=row.render, force=True))
    truth = json.loads((out / "truth.json").read_text())
    return bg, truth, calibrate_study(out)


def run_row(
    row: Row, series: Path, out: Path, planned: tuple[Any, Any] | None = None
) -> dict[str, Any]:
    bg, truth, result = calibrated_row(row, series, out, planned)
    theta = truth["theta_r_deg"]
    z_err, tip_err, root_err, len_err, sweep_err = [], [], [], [], []
    silent = measured = warned = 0
    for s, t in zip(result.scans, truth["scans"], strict=True):
        m = s.measurement
        if m is None:
            continue
        measured += 1
        tip = np.array(s.tip_fit_mm if s.tip_fit_mm is not None else m.tip_mm)
        root = np.array(s.root_fit_mm if s.root_fit_mm is not None else m.root_mm)
        z = s.z_fit_mm if s.z_fit_mm is not None else m.z_ct_mm
        z_err.append(z - t["z_ct_mm"])
        tip_err.append(float(np.linalg.norm(tip - t["tip_mm"])))
        if s.tip_sweep_mm is not None:
            sweep_err.append(float(np.linalg.norm(np.asarray(s.tip_sweep_mm) - t["tip_mm"])))
        root_err.append(float(np.linalg.norm(root - t["root_mm"])))
        length = float(np.linalg.norm(np.asarray(m.tip_mm) - np.asarray(m.root_mm)))
        len_err.append(length - t["length_mm"])
        if extent_warned(scan_warnings(s)):
            warned += 1
        elif length < t["length_mm"] - 1.0:
            silent += 1
    fit = result.fit
    return {
        "theta": abs(fit.theta_r_deg - theta) if fit is not None else math.nan,
        "covers": fit is not None and fit.theta_r_ci95_deg[0] <= theta <= fit.theta_r_ci95_deg[1],
        "rejected": sum(s.rejected is not None for s in result.scans),
        "alias": (
            fit.phase_alias_bound_deg
            if fit is not None and fit.phase_alias_bound_deg is not None
            else math.nan
        ),
        "z_rms": float(np.sqrt(np.mean(np.square(z_err)))) if z_err else math.nan,
        "z_max": float(np.max(np.abs(z_err))) if z_err else math.nan,
        "tip_max": max(tip_err, default=math.nan),
        "root_max": max(root_err, default=math.nan),
        "len_max": float(np.max(np.abs(len_err))) if len_err else math.nan,
        "tip_sweep": max(sweep_err, default=math.nan),
        "len_sweep": (
            abs(result.ends.length_mm - float(np.median([t["length_mm"] for t in truth["scans"]])))
            if result.ends is not None and result.ends.length_mm is not None
            else math.nan
        ),
        "silent": silent,
        "warned": warned,
        "bone": sum(bool(t["tip_in_bone"]) for t in truth["scans"]),
        "measured": measured,
        "n": len(truth["scans"]),
        "thickness": bg.volume.slice_thickness_mm,
        "travel": truth["plan"]["travel_mm"],
    }


def run_verification_row(row: VerificationRow, series: Path, out: Path) -> dict[str, Any]:
    bg = read_background(series)
    setup = TwinSetup(THETA_R_DEG, THETA_R_DEG, default_robot())
    plan = plan_background_check(bg.volume, setup, row.check)
    write_background_study(bg, plan, out, BackgroundWriteOptions(force=True))
    truth = json.loads((out / "truth.json").read_text())
    result = verify_study(out)
    tscans = truth["scans"]
    d_from_ct = frames.doctor_from_ct()
    pos_err, ang_err, tip_err = [], [], []
    silent = measured = 0
    by_id = {} if result.verification is None else {v.scan_id: v for v in result.verification.scans}
    ref = None if result.verification is None else result.verification.reference_scan
    ids = [scan_id(s.scan) for s in result.scans]
    ref_truth = next((t for i, t in zip(ids, tscans, strict=True) if i == ref), None)
    for s, t, sid in zip(result.scans, tscans, ids, strict=True):
        m = s.measurement
        if m is None:
            continue
        measured += 1
        tip_err.append(float(np.linalg.norm(np.asarray(m.tip_mm) - t["tip_ct_mm"])))
        cos = float(np.clip(np.dot(m.direction, t["direction_ct"]), -1.0, 1.0))
        ang_err.append(math.degrees(math.acos(cos)))
        v = by_id.get(sid)
        if v is not None and v.measured_d_mm is not None and ref_truth is not None:
            expect = np.asarray(ref_truth["commanded_d_mm"]) + d_from_ct @ (
                np.asarray(t["tip_ct_mm"]) - ref_truth["tip_ct_mm"]
            )
            pos_err.append(float(np.linalg.norm(np.asarray(v.measured_d_mm) - expect)))
        length = float(np.linalg.norm(np.asarray(m.tip_mm) - np.asarray(m.root_mm)))
        if not extent_warned(scan_warnings(s)) and length < t["length_mm"] - 1.0:
            silent += 1
    r = truth["range"]
    return {
        "range": f"{'' if r['unit'] == 'mm' else '±'}{r['stop']:g}{'*' if r['shrunk'] else ''}",
        "length": truth["render_length_mm"],
        "pos_err": max(pos_err, default=math.nan),
        "ang_err": max(ang_err, default=math.nan),
        "verdict": ("in" if result.within_tolerance else "OUT")
        + ("=" if result.within_tolerance == truth["exact_within_tolerance"] else "≠"),
        "tip_max": max(tip_err, default=math.nan),
        "silent": silent,
        "measured": measured,
        "n": len(tscans),
        "thickness": bg.volume.slice_thickness_mm,
    }


def _num(value: float, width: int, decimals: int) -> str:
    """``value`` in ``width`` characters, or ``-`` where there is none (NaN)."""
    return f"{'-':>{width}s}" if math.isnan(value) else f"{value:{width}.{decimals}f}"


def _run_rows(
    args: argparse.Namespace,
    title: str,
    header: str,
    width: int,
    rows: Sequence[Any],
    run: Callable[[Any, Path, Path], dict[str, Any]],
    line: Callable[[dict[str, Any]], str],
    footer: Callable[[float], str],
) -> None:
    """The table: ``title``, ``header`` (its first column ``width`` wide, as the labels), then
    each of ``rows`` written into its series (extracted once into a temporary folder) and
    measured by ``run``, printed as its label, ``line`` of the result and the seconds it took (a
    row whose archive is absent or whose study does not fit its series says so), and ``footer``
    of the seconds it all took."""
    print(f"{title}\n")
    print(header)
    print("-" * len(header))
    t_all = time.time()
    with tempfile.TemporaryDirectory(prefix="needlect-realbg-") as tmp:
        work = Path(tmp)
        for row in rows:
            archive = args.realct / f"{row.archive}.tar.xz"
            if not archive.is_file():
                print(f"{row.label:{width}s} (skipped: {archive} is absent)")
                continue
            t0 = time.time()
            series = extract(args.realct, row.archive, work / "series")
            out = (args.keep or work / "studies") / row.key
            try:
                r = run(row, series, out)
            except InvalidInputError as exc:
                print(f"{row.label:{width}s} (does not fit: {exc})")
                continue
            print(f"{row.label:{width}s} {line(r)} {time.time() - t0:4.0f}", flush=True)
    print(footer(time.time() - t_all))


def verification_table(args: argparse.Namespace) -> None:
    rows = [r for r in VERIFICATION_ROWS if not args.series or r.key in args.series]
    header = (
        f"{'row':28s} {'T mm':>5s} {'range':>6s} {'L':>5s} {'meas':>5s} {'pos err':>7s} "
        f"{'ang err':>7s} {'verdict':>7s} {'tip max':>7s} {'silent':>6s} {'s':>4s}"
    )
    _run_rows(
        args,
        f"verification on real backgrounds from {args.realct}",
        header,
        28,
        rows,
        run_verification_row,
        lambda r: (
            f"{r['thickness']:5.1f} {r['range']:>6s} {r['length']:5.1f} "
            f"{r['measured']:2d}/{r['n']:<2d} {_num(r['pos_err'], 7, 2)} {r['ang_err']:7.3f} "
            f"{r['verdict']:>7s} {r['tip_max']:7.2f} {r['silent']:6d}"
        ),
        lambda seconds: (
            f"\n(compensated with the true θ_r = {THETA_R_DEG:g}°; range: y_d mm or φ_A ± deg, "
            f"* shrunk from the paper's to fit the body; errors against the truth, pos err - "
            f"where a posture check commands no position; {seconds:.0f} s)"
        ),
    )


#: the series ``--random`` draws its sweeps on, and the θ_r target at their slice thickness
RANDOM_SERIES = (
    ("philips-head-bone-1mm", "philips 1mm", 0.02),
    ("philips-head-tilt16.5", "philips 2.5mm tilt", 0.03),
    ("ge-head-tilt18.5-uneven", "ge 4/7mm tilt", 0.05),
    ("totalseg-pelvis-implant-3mm", "pelvis 3mm", 0.035),
)


def random_sweep(rng: np.random.Generator) -> BackgroundSweep:
    """A random placement of the offset sweep's needle (see ``--random`` in the module
    docstring): θ_r, gauge, place across the body, and the tip's depth or a tip in bone."""
    draw: dict[str, Any] = {
        "theta_r_deg": float(rng.uniform(-20.0, 20.0)),
        "gauge": int(rng.choice([16, 18, 20])),
    }
    if rng.random() < 0.5:
        draw["center_x_mm"] = float(rng.uniform(-30.0, 30.0))
    if rng.random() < 0.3:
        draw["tip_in_bone"] = True
    else:
        draw["tip_depth_mm"] = float(rng.uniform(10.0, 60.0))
    return BackgroundSweep(**draw)


def _sweep_label(sweep: BackgroundSweep) -> str:
    where = "" if sweep.center_x_mm is None else f" x {sweep.center_x_mm:+.0f} mm"
    tip = "tips in bone" if sweep.tip_in_bone else f"tip {sweep.tip_depth_mm:.0f} mm deep"
    return f"θ_r {sweep.theta_r_deg:+.1f}° {sweep.gauge} G{where} {tip}"


def random_table(args: argparse.Namespace) -> None:
    """``--random N``: N random sweeps a series (:func:`random_sweep`), each written and
    calibrated as the rows are; per series the spread of the rows' figures, then the sweeps
    beyond a target."""
    n, seed = int(args.random), int(args.seed)
    header = (
        f"{'series':20s} {'sweeps':>6s} {'fit':>4s} {'θ med°':>7s} {'θ p90°':>7s} {'θ max°':>7s} "
        f"{'>tgt':>4s} {'CI':>5s} {'tip med':>7s} {'tip max':>7s} {'swp med':>7s} {'swp max':>7s} "
        f"{'len max':>7s} {'silent':>6s} {'unmeas':>6s} {'rej':>4s}"
    )
    print(f"random real-background sweeps from {args.realct} (seed {seed}, {n} a series)\n")
    print(header)
    print("-" * len(header))
    misses: list[str] = []
    t_all = time.time()
    with tempfile.TemporaryDirectory(prefix="needlect-realbg-") as tmp:
        work = Path(tmp)
        for j, (archive, label, target) in enumerate(RANDOM_SERIES):
            if not (args.realct / f"{archive}.tar.xz").is_file():
                print(f"{label:20s} (skipped: its archive is absent)")
                continue
            series = extract(args.realct, archive, work / "series")
            bg = read_background(series)
            rng = np.random.default_rng([seed, j])
            rows: list[dict[str, Any]] = []
            for k in range(n):
                for _attempt in range(10):  # a placement the series cannot hold is drawn again
                    sweep = random_sweep(rng)
                    try:
                        plan = plan_background_sweep(bg.volume, sweep)
                    except InvalidInputError:
                        continue
                    row = Row(f"r{k}", archive, f"{label} {_sweep_label(sweep)}", sweep)
                    out = (args.keep or work / "studies") / f"{j}-{k}"
                    try:
                        r = run_row(row, series, out, (bg, plan))
                    except InvalidInputError:
                        continue
                    r["label"] = row.label
                    rows.append(r)
                    break
            fitted = [r for r in rows if not math.isnan(r["theta"])]
            theta = np.array([r["theta"] for r in fitted])
            over = [r for r in fitted if r["theta"] > target]

            def q(v: list[float], p: float) -> float:
                return float(np.percentile(v, p)) if v else math.nan

            tips = [r["tip_max"] for r in rows]
            swp = [r["tip_sweep"] for r in rows if not math.isnan(r["tip_sweep"])]
            print(
                f"{label:20s} {len(rows):6d} {len(fitted):4d} {_num(q(list(theta), 50), 7, 4)} "
                f"{_num(q(list(theta), 90), 7, 4)} {_num(q(list(theta), 100), 7, 4)} "
                f"{len(over):4d} {sum(r['covers'] for r in fitted):2d}/{len(fitted):<2d} "
                f"{_num(q(tips, 50), 7, 2)} {_num(q(tips, 100), 7, 2)} {_num(q(swp, 50), 7, 2)} "
                f"{_num(q(swp, 100), 7, 2)} {_num(q([r['len_max'] for r in rows], 100), 7, 2)} "
                f"{sum(r['silent'] for r in rows):6d} "
                f"{sum(r['n'] - r['measured'] for r in rows):6d} "
                f"{sum(r['rejected'] for r in rows):4d}",
                flush=True,
            )
            for r in rows:
                said = []
                if math.isnan(r["theta"]):
                    said.append("no θ_r")
                elif r["theta"] > target:
                    said.append(f"θ_r {r['theta']:.4f}° off (target {target:g}°)")
                if r["measured"] < r["n"]:
                    said.append(f"{r['n'] - r['measured']} scans not measured")
                if r["rejected"]:
                    said.append(f"{r['rejected']} scans left out")
                if r["silent"]:
                    said.append(f"{r['silent']} silent pieces")
                if said:
                    travel = f"travel {r['travel']:.0f} mm"
                    misses.append(f"  {r['label']} ({travel}): {'; '.join(said)}")
    print(f"\nsweeps beyond a target, or with scans not measured or left out: {len(misses)}")
    print("\n".join(misses))
    print(f"\n(θ in degrees, the rest in mm; {time.time() - t_all:.0f} s)")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="one row per series")
    parser.add_argument(
        "--series",
        action="append",
        choices=[r.key for r in ROWS] + [r.key for r in VERIFICATION_ROWS],
        help="only these rows",
    )
    parser.add_argument(
        "--verification",
        action="store_true",
        help="the verification rows (a position and a posture check per series) instead",
    )
    parser.add_argument(
        "--random", type=int, metavar="N", help="N random sweeps a series instead (see above)"
    )
    parser.add_argument("--seed", type=int, default=1, help="the draws of --random (1)")
    parser.add_argument("--realct", type=Path, default=REALCT, help="folder of the archives")
    parser.add_argument("--keep", type=Path, help="write the studies here (default: temporary)")
    args = parser.parse_args(argv)
    if not args.realct.is_dir():
        print(f"realbg: {args.realct} is absent: no real backgrounds to measure on (skipped)")
        return 0
    if args.verification:
        verification_table(args)
        return 0
    if args.random:
        random_table(args)
        return 0
    rows = [r for r in ROWS if (r.key in args.series if args.series else r.quick or not args.quick)]
    header = (
        f"{'row':32s} {'T mm':>5s} {'travel':>6s} {'θ err°':>7s} {'alias°':>6s} {'z rms':>6s} "
        f"{'z max':>6s} "
        f"{'tip max':>7s} {'root max':>8s} {'len max':>7s} {'tip swp':>7s} {'len swp':>7s} "
        f"{'silent':>6s} {'warned':>6s} {'bone':>5s} "
        f"{'meas':>5s} {'s':>4s}"
    )
    _run_rows(
        args,
        f"real backgrounds from {args.realct}",
        header,
        32,
        rows,
        run_row,
        lambda r: (
            f"{r['thickness']:5.1f} {r['travel']:6.0f} {r['theta']:7.4f} {r['alias']:6.3f} "
            f"{r['z_rms']:6.3f} {r['z_max']:6.3f} {r['tip_max']:7.2f} {r['root_max']:8.2f} "
            f"{r['len_max']:7.2f} {_num(r['tip_sweep'], 7, 2)} {_num(r['len_sweep'], 7, 2)} "
            f"{r['silent']:6d} {r['warned']:6d} "
            f"{r['bone']:2d}/{r['n']:<2d} {r['measured']:2d}/{r['n']:<2d}"
        ),
        lambda seconds: (
            f"\n(θ in degrees, the rest in mm; T: the series' slice thickness (median); travel: "
            f"y_W mm; {seconds:.0f} s)"
        ),
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
