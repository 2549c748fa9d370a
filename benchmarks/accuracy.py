"""Accuracy of the detector and the calibrator on synthetic sweeps (prints a table).

Each row is one offset sweep (11 scans, y_W = 0..200 mm) rendered by needlect's phantom with
known truth, measured by ``needlect.detect.measure_needle`` and fitted by
``needlect.calibrate.calibrate_sweep`` (as ``needlect calibrate`` does) and, over the same
scans, ``needlect.calibrate.fit_sweep`` with the other methods:

* ``θ sub`` / ``θ harm`` / ``θ plain`` / ``θ paper``: |θ_r error| in degrees of the sub-slice
  method (the default: with the sweep's slice-phase correction, through the slice-profile fit on
  gapped thick stacks), of the sub-slice z with the harmonic correction only, of the sub-slice z
  without any correction, and of the paper's slice rule;
* ``CI``: whether the sub-slice 95 % interval covers the true θ_r;
* ``z rms``: RMS of the per-scan ``z_ct_mm`` − truth (mm); ``z fit``: the same for the z the sweep
  fit used (after the slice-phase correction);
* ``dir max``: worst axis direction error (degrees); ``tip max``: worst tip error (mm) of the
  scans' own measurements; ``tip fit``: the same for the tips after the sweep fit
  (``tip_fit_mm`` of calibration.json: each axis moved along z by the slice-phase correction of
  its depth, where the fit applied one); ``tip swp``: the same for the tips the sweep's parallel
  tip and root lines place (``tip_sweep_mm``, ``needlect.calibrate.sweep_ends``);
* ``eq24 max``: worst |eq. 24 angle error − true angle error| (degrees);
* ``rule``: scans where the paper's rule picked the slice nearest the true z, of those where
  that is unambiguous (the two nearest slices differ by more than 20 % of the spacing);
* ``len max``: the needle's length error (measured root-to-tip length minus the true length, mm)
  of the scan where it is largest in size; ``silent``: scans whose measured length is more than
  1 mm short of the truth and whose measurement carries no warning about the needle's extent
  (:func:`warned_of_extent`): a piece of the needle reported as the whole.

Then 100 random phantoms with clutter (random geometry, needle pose, specks, noise, clipping,
streaks) count detector failures, and give the needle's length error where both its ends are in
view (``needlect.synth.random_draws.end_in_view``).

``--interfaces`` runs instead sweeps whose needle crosses what a real one does
(``needlect.synth.sweep_interfaces.SweepInterfaces``): entering from the air through oblique skin,
crossing a rib, ending in a vertebral body, crossed by the streaks of two implants, with wires
(ECG leads, cerclage loops), a stent's mesh or clips beside it, at 1, 2.5 and 5 mm slices
(``--quick``: 2.5 mm only, 6 scans a sweep).

``--random-interfaces [N]`` runs instead N (100) random phantoms whose needle crosses interfaces
(``needlect.synth.random_interfaces``: from the air through oblique skin, across a rib at random,
its tip in a vertebral body at random, wires, a cerclage loop, a stent, clips or an implant
beside it at random, some roots beyond the field of view or the stack) and prints, overall and
per kind of phantom: how many were measured and not found; the length error where both ends are
in view (``edge said``: scans among those whose measurement says an end is at the edge, counted
apart and left out of the length figures); the tip error; the direction error; and ``silent``
pieces (as above); then how many meet the targets (measured, length within 1 mm where both ends
are in view, tip within 0.5 mm, no silent piece) and every failure: not found, a length off by
more than 1 mm, a tip off by more than 0.5 mm, a direction off by more than 1°, an edge said of
an end in view or not said of one out of view, a silent piece.

``--gapped`` runs instead 12 sweeps on gapped thick stacks (4-5 mm slices 1.2-1.5 thicknesses
apart, Gaussian and triangular profiles, σ = 10-40 HU): the validation of the slice-profile fit.

Rendering happens in memory (no DICOM round trip, which only adds HU quantisation of 1 HU).

    .venv/bin/python benchmarks/accuracy.py            # the full matrix (a few minutes)
    .venv/bin/python benchmarks/accuracy.py --quick    # a handful of rows
    .venv/bin/python benchmarks/accuracy.py --gapped   # the gapped thick stacks (45-70 s)
    .venv/bin/python benchmarks/accuracy.py --interfaces [--quick]   # interface sweeps
    .venv/bin/python benchmarks/accuracy.py --random-interfaces [N]  # random (about 2-3 min)
"""

from __future__ import annotations

from needlect.workers import one_blas_thread

# as the needlect command does (cli.run), before anything loads numpy: a BLAS thread per
# core would spin on the other core for nothing (needlect's linear algebra is tiny)
one_blas_thread()

import argparse
import math
import re
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from needlect.app.pipeline import SWEEP_IDEAL_WITHIN_DEG
from needlect.calibrate import (
    angle_error_deg,
    axis_after_sweep,
    calibrate_sweep,
    fit_sweep,
    sweep_direction,
)
from needlect.detect import NeedleMeasurement, measure_needle
from needlect.errors import NeedleNotFoundError
from needlect.synth.phantom import Clutter, Needle, Sphere, body_clutter
from needlect.synth.random_draws import end_in_view
from needlect.synth.random_interfaces import RandomInterfacePhantom, random_interface_phantom
from needlect.synth.render import RenderOptions, render_volume
from needlect.synth.scan_geometry import ScanGeometry
from needlect.synth.study import PlannedScan, ScanPlan
from needlect.synth.sweep import offset_sweep_plan
from needlect.synth.sweep_interfaces import BONE_NAMES, NO_INTERFACES, SweepInterfaces
from needlect.volume import CTVolume

DOWN = np.array([0.0, 1.0, 0.0])


@dataclass(frozen=True)
class Case:
    theta_r_deg: float
    thickness_mm: float
    spacing_mm: float
    noise_hu: float = 20.0
    clip: str = "12bit"
    ssp: str = "gaussian"
    streaks: bool = False
    tilt_deg: float = 0.0
    rows: int = 256
    pixel_mm: float = 1.0
    seed: int = 0
    interfaces: SweepInterfaces = NO_INTERFACES
    #: scans in the sweep, y_W evenly from 0 to 200 mm (11: every 20 mm)
    n_scans: int = 11

    @property
    def label(self) -> str:
        extra = [self.interfaces.label] if self.interfaces.any else []
        if self.n_scans != 11:
            extra.append(f"{self.n_scans} scans")
        if self.clip != "12bit":
            extra.append("unclipped")
        if self.streaks:
            extra.append("streaks")
        if self.tilt_deg:
            extra.append(f"tilt {self.tilt_deg:+.0f}°")
        if self.rows != 256 or self.pixel_mm != 1.0:
            extra.append(f"{self.rows}px@{self.pixel_mm}")
        return (
            f"θ={self.theta_r_deg:+6.2f} T={self.thickness_mm:.1f} Δ={self.spacing_mm:.2f} "
            f"{self.ssp[:5]:5s} σ={self.noise_hu:2.0f} {' '.join(extra)}"
        )


def render_options(case: Case, k: int, clip: str | None = None) -> RenderOptions:
    """How scan ``k`` of the sweep of ``case`` is rendered (its noise seed ``100 seed + k``;
    ``clip`` instead of the case's when given)."""
    return RenderOptions(
        ssp=case.ssp,  # type: ignore[arg-type]
        noise_hu=case.noise_hu,
        clip=(case.clip if clip is None else clip),  # type: ignore[arg-type]
        streaks=case.streaks,
        seed=case.seed * 100 + k,
    )


def sweep_plan(case: Case) -> ScanPlan:
    """The offset sweep of ``case`` (a tilted stack is made 60 mm deep, for the vertical needle
    crosses its slices)."""
    n_slices = max(8, math.ceil(24.0 / case.spacing_mm))
    if case.tilt_deg:
        n_slices = max(n_slices, math.ceil(60.0 / case.spacing_mm))
    # the paper's 11 scans to 200 mm are the plan's own; other counts over the same travel
    steps: dict[str, Any] = (
        {"y_w_mm": tuple(np.linspace(0.0, 200.0, case.n_scans))} if case.n_scans != 11 else {}
    )
    return offset_sweep_plan(
        case.theta_r_deg,
        rows=case.rows,
        cols=case.rows,
        pixel_mm=case.pixel_mm,
        thickness_mm=case.thickness_mm,
        spacing_mm=case.spacing_mm,
        n_slices=n_slices,
        tilt_deg=case.tilt_deg,
        seed=case.seed,
        interfaces=case.interfaces,
        **steps,
    )


def measured_sweep(
    case: Case, bevel_deg: float = 90.0, bevel_known: bool = False
) -> Iterator[tuple[PlannedScan, Needle, CTVolume, NeedleMeasurement | None]]:
    """Every scan of the sweep of ``case``, rendered in memory (scan ``k`` with noise seed
    ``100 seed + k``; the needle's tip cut square, or bevelled at ``bevel_deg``) and measured as
    ``needlect calibrate`` measures it (ideal direction: down; told the bevel, as the manifest's
    ``needle_bevel_deg`` tells it, when ``bevel_known``): the scan, its true needle, the volume
    and the measurement (None where an interface sweep's needle is not found)."""
    plan = sweep_plan(case)
    for k, scan in enumerate(plan.scans):
        needle = replace(scan.needles[0], bevel_deg=bevel_deg)
        vol = render_volume(scan.geometry, needle, plan.clutter, render_options(case, k))
        face = needle.bevel_length_mm if bevel_known else 0.0
        try:
            # as `needlect calibrate` measures an offset sweep's scan (sent straight down)
            m = measure_needle(
                vol,
                ideal_direction=DOWN,
                bevel_face_mm=face,
                ideal_within_deg=SWEEP_IDEAL_WITHIN_DEG,
            )
        except NeedleNotFoundError:
            if not case.interfaces.any:
                raise
            yield scan, needle, vol, None
            continue
        yield scan, needle, vol, m


#: Warnings of ``measure_needle`` that say nothing about where the needle begins or ends (its
#: HU clipped, its direction's bounds, its depth in one slice, its bend, the pixel grid's pull).
#: Any other warning counts as one about its extent (the field of view's edge, the stack's
#: ends, and whatever the detector says of a piece or a length).
NOT_ABOUT_EXTENT = (
    "voxels saturated",
    "the direction across the slices may be off",
    "signal is all in slice",
    "the needle is bent",
    "off the pixel",
)

#: How much shorter than the truth a measured needle may be before it is a piece (mm).
PIECE_MM = 1.0


def warned_of_extent(warnings: tuple[str, ...] | list[str]) -> bool:
    """Whether any of a measurement's warnings may be about the needle's extent."""
    return any(not any(u in w for u in NOT_ABOUT_EXTENT) for w in warnings)


def length_error_mm(m: NeedleMeasurement, needle: Needle) -> float:
    """Measured root-to-tip length minus the true one (mm)."""
    return float(m.length_mm - needle.length_mm)


def silent_piece(m: NeedleMeasurement, needle: Needle) -> bool:
    """A measured needle more than :data:`PIECE_MM` short of the truth, with no warning that
    may be about its extent."""
    return length_error_mm(m, needle) < -PIECE_MM and not warned_of_extent(m.warnings)


def worst(values: list[float]) -> float:
    """The value largest in size (signed)."""
    return max(values, key=abs) if values else math.nan


def run_case(case: Case) -> dict[str, float]:
    y, z_sub, z_paper, z_err, dir_err, tip_err, eq24_err = [], [], [], [], [], [], []
    len_err: list[float] = []
    silent = 0
    grids, measured, tips = [], [], []
    rule_ok = rule_n = 0
    for scan, needle, vol, m in measured_sweep(case):
        if m is None:  # not found: counted, left out of the fit
            len_err.append(math.nan)
            continue
        z_true = float(needle.midpoint_mm[2])
        y.append(float(scan.manifest["y_w_mm"]))  # type: ignore[arg-type]
        z_sub.append(m.z_ct_mm)
        measured.append(m)
        tips.append(needle.tip)
        grids.append(m.slice_grid_z_mm)
        z_paper.append(m.z_ct_slice_mm)
        z_err.append(m.z_ct_mm - z_true)
        dir_err.append(angle_error_deg(m.direction, needle.direction))
        tip_err.append(float(np.linalg.norm(m.tip_mm - needle.tip)))
        len_err.append(length_error_mm(m, needle))
        silent += silent_piece(m, needle)
        eq24_err.append(
            abs(angle_error_deg(m.direction, DOWN) - angle_error_deg(needle.direction, DOWN))
        )
        # the paper's rule: nearest slice plane (along z at the needle) where unambiguous
        if not case.tilt_deg:
            centres = vol.slice_origins_mm[:, 2]
            dist = np.sort(np.abs(centres - z_true))
            if dist[1] - dist[0] > 0.2 * case.spacing_mm:
                rule_n += 1
                rule_ok += int(m.slice_index == int(np.argmin(np.abs(centres - z_true))))
    truth = case.theta_r_deg
    # the sweep as `needlect calibrate` calibrates it (scans contradicting it left out), and the
    # other methods over the same scans
    cal = calibrate_sweep(y, measured)
    sub, motion = cal.fit, cal.motion
    assert sub is not None and motion is not None, cal.fit_error
    keep = list(cal.fitted)

    def fitted(values: list[Any]) -> list[Any]:
        return [values[i] for i in keep]

    harm = fit_sweep(fitted(y), fitted(z_sub), slice_grids=fitted(grids))
    plain = fit_sweep(fitted(y), fitted(z_sub))
    paper = fit_sweep(fitted(y), fitted(z_paper))
    z_true_all = (np.array(z_sub) - np.array(z_err))[keep]
    # the tip calibration.json gives after the sweep (tip_fit_mm where the fit corrected z)
    tip_fit_err = [
        float(np.linalg.norm(np.array(axis_after_sweep(m, zf)[0]) - tip))
        if sub.phase_corrected
        else float(np.linalg.norm(m.tip_mm - tip))
        for m, zf, tip in zip(fitted(measured), sub.z_fit_mm, fitted(tips), strict=True)
    ]
    # the tip the sweep's lines place (tip_sweep_mm)
    ends = cal.ends
    tip_sweep_err = [
        float(np.linalg.norm(np.array(p) - tip))
        for p, tip in zip(ends.tips_mm if ends else (), fitted(tips), strict=False)
        if p is not None
    ]
    return {
        "theta_sub": abs(sub.theta_r_deg - truth),
        "theta_harm": abs(harm.theta_r_deg - truth),
        "theta_plain": abs(plain.theta_r_deg - truth),
        "ci_covers": float(sub.theta_r_ci95_deg[0] <= truth <= sub.theta_r_ci95_deg[1]),
        "z_fit_rms": float(np.sqrt(np.mean(np.square(np.array(sub.z_fit_mm) - z_true_all)))),
        "theta_paper": abs(paper.theta_r_deg - truth),
        "z_rms": float(np.sqrt(np.mean(np.square(z_err)))),
        "dir_max": max(dir_err),
        "tip_max": max(tip_err),
        "tip_fit_max": max(tip_fit_err),
        "tip_sweep_max": max(tip_sweep_err, default=math.nan),
        "eq24_max": max(eq24_err),
        "rule_ok": rule_ok,
        "rule_n": rule_n,
        "len_max": worst([v for v in len_err if math.isfinite(v)]),
        "silent": silent,
        "scans": len(len_err),
        "not_found": sum(not math.isfinite(v) for v in len_err),
        # the motion check of calibration.json (the sweeps' steps are exact)
        "scale_off": motion.step_scale - 1.0,
        "scale_sigmas": abs(motion.step_scale - 1.0) / motion.step_scale_se,
        "motion_flagged": float(bool(motion.warnings)),
        "theta_xz": abs(motion.theta_r_deg - truth),
        "pitch": abs(motion.pitch_deg or 0.0),
        "pitch_sigmas": abs(motion.pitch_deg or 0.0) / (motion.pitch_se_deg or math.inf),
    }


def matrix(quick: bool) -> list[Case]:
    if quick:
        return [
            Case(-10.08, 1.0, 1.0),
            Case(-10.08, 2.5, 2.5),
            Case(-10.08, 5.0, 5.0),
            Case(0.3, 2.5, 2.5, seed=1),
        ]
    cases: list[Case] = []
    thetas = [-15.0, -10.08, -3.0, -0.2, 0.05, 4.0, 15.0]
    seed = 0
    for t in (1.0, 2.5, 5.0):
        for spacing in (t, 0.5 * t, 1.25 * t):  # contiguous, overlapping, gapped
            for ssp in ("gaussian", "triangle"):
                seed += 1
                theta = thetas[seed % len(thetas)]
                noise = (10.0, 20.0, 40.0)[seed % 3]
                cases.append(Case(theta, t, spacing, noise_hu=noise, ssp=ssp, seed=seed))
        cases.append(Case(thetas[seed % 7], t, t, clip="none", seed=seed + 50))
        cases.append(Case(thetas[(seed + 3) % 7], t, t, streaks=True, seed=seed + 60))
        cases.append(Case(-10.08, t, t, ssp="rect", seed=seed + 70))
    for tilt in (-20.0, 20.0):
        cases.append(Case(-10.08, 2.5, 2.5, tilt_deg=tilt, seed=90 + int(tilt)))
    for t, base in ((1.0, 190), (5.0, 290)):
        for tilt in (-20.0, 20.0):
            cases.append(Case(-10.08, t, t, tilt_deg=tilt, seed=base + int(tilt)))
    cases.append(Case(-10.08, 2.5, 2.5, rows=512, pixel_mm=0.8, seed=99))
    # pixels as wide as the needle (a 256 matrix over 307 mm): both columns clip where it lies
    # between them
    for ssp in ("gaussian", "triangle"):
        cases.append(Case(-10.08, 1.0, 1.0, ssp=ssp, pixel_mm=1.2, seed=97))
    return cases


def interface_cases(quick: bool) -> list[Case]:
    """Sweeps whose needle crosses interfaces (module docstring), each on the skin-entry body:
    from the air through oblique skin alone, then with one more interface each, then all."""
    skin = SweepInterfaces(skin_entry=True)
    kinds = [
        skin,
        replace(skin, bone_crossing=True),
        replace(skin, tip_in_bone=True),
        replace(skin, crossing_metal=True),
        replace(skin, wires=True),
        replace(skin, stent=True, clips=12),
        SweepInterfaces(True, True, False, True, True, True, 12),
    ]
    cases = []
    for t in (2.5,) if quick else (1.0, 2.5, 5.0):
        for j, itf in enumerate(kinds):
            cases.append(
                Case(
                    (-10.08, 0.3, 4.0)[j % 3],
                    t,
                    t,
                    streaks=itf.crossing_metal,
                    seed=700 + 10 * j + int(2 * t),
                    interfaces=itf,
                    n_scans=6 if quick else 11,
                )
            )
    return cases


def gapped_cases() -> list[Case]:
    """Sweeps on gapped thick stacks, drawn at random (deterministically)."""
    cases = []
    for i in range(12):
        rng = np.random.default_rng(1000 + i)
        theta = float(rng.choice([-12.0, -5.0, 0.3, 8.0]))
        thickness = float(rng.choice([4.0, 5.0, 5.0]))
        noise = float(rng.choice([10.0, 20.0, 40.0]))
        ssp = str(rng.choice(["gaussian", "triangle"]))
        gap = float(rng.choice([1.2, 1.25, 1.5]))
        cases.append(Case(theta, thickness, thickness * gap, noise, ssp=ssp, seed=500 + i))
    return cases


def random_phantom_cases(
    n: int, seed: int = 1234
) -> Iterator[tuple[ScanGeometry, Needle, Clutter, RenderOptions]]:
    """The random phantoms, in order (deterministic for ``seed``)."""
    rng = np.random.default_rng(seed)
    for i in range(n):
        thickness = float(rng.choice([1.0, 1.25, 2.5, 3.0, 5.0]))
        spacing = thickness * float(rng.choice([0.5, 1.0, 1.0, 1.2]))
        tilt = float(rng.choice([0.0, 0.0, 0.0, rng.uniform(-20, 20)]))
        geo = ScanGeometry(
            rows=192,
            cols=192,
            pixel_mm=(1.0, 1.0),
            slice_thickness_mm=thickness,
            slice_spacing_mm=spacing,
            n_slices=math.ceil(40.0 / spacing),
            z_start_mm=-20.0,
            gantry_tilt_deg=tilt,
        )
        phi_a = math.radians(rng.uniform(-80, 80))
        phi_b = math.radians(rng.uniform(-10, 10))
        direction = np.array(
            [math.sin(phi_a), math.cos(phi_a) * math.cos(phi_b), math.cos(phi_a) * math.sin(phi_b)]
        )
        tip = np.array([rng.uniform(-25, 25), rng.uniform(-20, 10), rng.uniform(-3, 3)])
        length = float(rng.uniform(40, 70))
        needle = Needle.from_tip_direction(
            tip, direction, length, diameter_mm=float(rng.choice([0.9, 1.27, 1.65]))
        )
        specks = tuple(
            Sphere(
                (
                    float(rng.uniform(-50, 50)),
                    float(rng.uniform(-30, 40)),
                    float(rng.uniform(-8, 8)),
                ),
                float(rng.uniform(0.5, 2.0)),
            )
            for _ in range(int(rng.integers(0, 4)))
        )
        clutter = body_clutter(half_width_mm=85.0, half_height_mm=65.0, fat_mm=10.0, specks=specks)
        opts = RenderOptions(
            ssp=str(rng.choice(["gaussian", "triangle"])),  # type: ignore[arg-type]
            noise_hu=float(rng.uniform(10, 40)),
            clip=str(rng.choice(["12bit", "12bit", "extended"])),  # type: ignore[arg-type]
            streaks=bool(rng.random() < 0.3),
            seed=i,
        )
        yield geo, needle, clutter, opts


#: in-plane angles (deg) of the --inplane rows: the needle turned off the pixel columns
INPLANE_DEG = (0.0, 0.25, 0.5, 1.0, 2.0, 5.0)


def inplane_rows() -> None:
    """``--inplane``: the sweeps' vertical needle turned in the image plane by a small angle off
    the pixel columns (about its tip), every scan of a sweep (11), clipped and unclipped: per
    angle, the worst scan's direction error (eq. 24 of the measured against the true needle)
    and the error of the sweep's direction (calibration.json's ``sweep_direction``: the mean
    of the scans' directions), with the largest grid phase resultant over the angles and
    whether any angle's sweep direction was warned of."""
    cases = [
        (Case(-10.08, 1.0, 1.0, seed=1), "12bit"),
        (Case(-10.08, 1.0, 1.0, seed=1), "none"),
        (Case(-15.0, 2.5, 2.5, seed=4), "12bit"),
        (Case(-10.08, 2.5, 2.5, rows=512, pixel_mm=0.8, seed=9), "12bit"),
        (Case(-3.0, 1.0, 1.0, streaks=True, seed=66), "12bit"),
        (Case(-15.0, 2.5, 2.5, streaks=True, seed=4), "12bit"),
        (Case(0.0, 1.0, 1.0, seed=1), "12bit"),
    ]
    head = (
        f"{'case':36s} {'clip':>5s} "
        + " ".join(f"{f'{a:.2f}° scan/sweep':>17s}" for a in INPLANE_DEG)
        + "  phase R  warned"
    )
    print(head + "\n" + "-" * len(head))
    for case, clip in cases:
        plan = sweep_plan(case)
        cells, resultants, warned = [], [], 0
        for angle in INPLANE_DEG:
            a = math.radians(angle)
            d = np.array([math.sin(a), math.cos(a), 0.0])
            errs, measured = [], []
            for k, scan in enumerate(plan.scans):
                needle = scan.needles[0]
                turned = replace(needle, root_mm=tuple(needle.tip - needle.length_mm * d))
                opts = render_options(case, k, clip)
                vol = render_volume(scan.geometry, turned, plan.clutter, opts)
                m = measure_needle(vol, ideal_direction=d)
                errs.append(angle_error_deg(m.direction, turned.direction))
                measured.append(m)
            sd = sweep_direction(
                [m.direction for m in measured],
                [True] * len(measured),
                grid_phases_px=[m.grid_phase_px for m in measured],
                grid_angles_deg=[m.grid_angle_deg for m in measured],
                clipped=[m.saturated_voxels > 0 for m in measured],
            )
            assert sd is not None
            cells.append(f"{max(errs):.3f}/{angle_error_deg(sd.direction, d):.3f}")
            if sd.grid_phase_resultant is not None:
                resultants.append(sd.grid_phase_resultant)
            warned += bool(sd.warnings)
        label = case.label.replace(" gauss σ=20", "")
        r = f"{max(resultants):.2f}" if resultants else "-"
        print(
            f"{label:36s} {clip:>5s} "
            + " ".join(f"{c:>17s}" for c in cells)
            + f"  {r:>7s}  {warned}/{len(INPLANE_DEG)}",
            flush=True,
        )
    print(
        "\n(scan: the worst scan's direction error in degrees over the sweep's 11 scans; sweep: "
        "the error of the mean of their directions; phase R: the largest grid phase resultant; "
        "warned: angles whose sweep direction was warned of)"
    )


@dataclass
class PhantomLengths:
    """Length errors of the random phantoms: where both ends are in view and no end is said to
    be at the edge (mm), how many of those have an end said to be at the edge, and the silent
    pieces."""

    errors: list[float]
    edge_said: int = 0
    silent: int = 0
    #: the phantoms whose length is off by more than PIECE_MM, or that are silent pieces
    off: list[str] = field(default_factory=list)


def random_phantoms(n: int, seed: int = 1234) -> tuple[int, list[str], PhantomLengths]:
    failures: list[str] = []
    lengths = PhantomLengths([])
    for i, (geo, needle, clutter, opts) in enumerate(random_phantom_cases(n, seed)):
        vol = render_volume(geo, needle, clutter, opts)
        try:
            m = measure_needle(
                vol, ideal_direction=needle.direction, needle_diameter_mm=needle.diameter_mm
            )
        except NeedleNotFoundError as exc:
            failures.append(f"phantom {i}: {exc}")
            continue
        err = angle_error_deg(m.direction, needle.direction)
        tip_err = float(np.linalg.norm(m.tip_mm - needle.tip))
        if err > 1.0 or tip_err > 3.0:
            failures.append(
                f"phantom {i}: off the bounds (direction {err:.2f}° of 1°, "
                f"tip {tip_err:.1f} mm of 3 mm)"
            )
        silent = silent_piece(m, needle)
        lengths.silent += silent
        le = length_error_mm(m, needle)
        if end_in_view(geo, needle.root) and end_in_view(geo, needle.tip):
            if m.root_at_edge or m.tip_at_edge:
                lengths.edge_said += 1
            else:
                lengths.errors.append(le)
                if abs(le) > PIECE_MM and not silent:
                    lengths.off.append(f"phantom {i}: length {le:+.2f} mm")
        if silent:
            lengths.off.append(f"phantom {i}: silent piece, length {le:+.2f} mm")
    return n - len(failures), failures, lengths


@dataclass(frozen=True)
class InterfaceResult:
    """One random interface phantom measured (None: not found, with the detector's message)."""

    phantom: RandomInterfacePhantom
    m: NeedleMeasurement | None
    message: str = ""

    @property
    def both_in_view(self) -> bool:
        return self.phantom.root_in_view and self.phantom.tip_in_view

    @property
    def edge_said(self) -> bool:
        return self.m is not None and (self.m.root_at_edge or self.m.tip_at_edge)

    @property
    def length_err(self) -> float | None:
        """Measured minus true length where both ends are in view and neither is said to be at
        the edge."""
        if self.m is None or not self.both_in_view or self.edge_said:
            return None
        return length_error_mm(self.m, self.phantom.needle)

    @property
    def tip_err(self) -> float | None:
        if self.m is None or not self.phantom.tip_in_view:
            return None
        return float(np.linalg.norm(self.m.tip_mm - self.phantom.needle.tip))

    @property
    def dir_err(self) -> float | None:
        return (
            None
            if self.m is None
            else angle_error_deg(self.m.direction, self.phantom.needle.direction)
        )

    @property
    def silent(self) -> bool:
        return self.m is not None and silent_piece(self.m, self.phantom.needle)

    def failures(self) -> list[str]:
        """What is wrong with this measurement (module docstring), in words."""
        if self.m is None:
            return [f"not found: {self.message}"]
        out = []
        if self.silent:
            out.append(
                f"silent piece: {length_error_mm(self.m, self.phantom.needle):+.1f} mm "
                "with no word of its extent"
            )
        # what the detector says of the tip's place (not found for sure, an edge, moved, or
        # the ends' place across a turned or bent axis)
        tip_said = " (warned)" if any(ABOUT_THE_TIP.search(w) for w in self.m.warnings) else ""
        le = self.length_err
        if le is not None and abs(le) > PIECE_MM:
            out.append(f"length {le:+.2f} mm")
        if self.both_in_view and self.edge_said:
            end = "root" if self.m.root_at_edge else "tip"
            out.append(f"{end} said to be at the edge, in view")
        if not self.phantom.root_in_view and not self.m.root_at_edge:
            out.append("root beyond the edge not said to be there")
        te = self.tip_err
        if te is not None and te > TIP_MM:
            out.append(f"tip {te:.2f} mm off ({self.tip_where()}){tip_said}")
        de = self.dir_err
        if de is not None and de > 1.0:
            said = [w for w in self.m.warnings if any(d in w for d in DIRECTION_WARNINGS)]
            out.append(f"direction {de:.2f}° off" + (" (warned)" if said else ""))
        return out

    def tip_where(self) -> str:
        """Where the measured tip lies against the true one: along the axis (+ beyond it) and
        across it, and in what along the true axis (how far into it)."""
        assert self.m is not None
        nd = self.phantom.needle
        d = self.m.tip_mm - nd.tip
        along = float(d @ nd.direction)
        across = float(np.linalg.norm(d - along * nd.direction))
        t = nd.length_mm + along
        segments = self.phantom.truth["axis_segments"]
        assert isinstance(segments, list)
        inside = [g for g in segments if g["from_mm"] <= t <= g["to_mm"]]
        where = (
            f"{t - inside[0]['from_mm']:.1f} mm into {inside[0]['name']}"
            if inside
            else "beyond the needle"
        )
        return f"{along:+.2f} along, {across:.2f} across; ends {where}"


#: what the detector says where it doubts the direction (its bound across the slices, an axis
#: turned off the needle's voxels, a bend, a needle that reaches the stack's first or last slice)
DIRECTION_WARNINGS = (
    "may be off by up to",
    "fitted axis is turned",
    "the needle is bent",
    "direction across the slices may be biased",
)


#: the tip's target on the random interface phantoms (mm)
TIP_MM = 0.5
#: a warning that speaks of the tip's place: by name, or of both ends' (a turned or bent axis)
ABOUT_THE_TIP = re.compile(r"tip|\bthe ends\b")


def measure_interface_phantom(p: RandomInterfacePhantom) -> InterfaceResult:
    """Render ``p`` and measure it (told the needle's direction and diameter, as a manifest
    tells them)."""
    vol = render_volume(p.geometry, p.needle, p.clutter, p.options)
    try:
        m = measure_needle(
            vol, ideal_direction=p.needle.direction, needle_diameter_mm=p.needle.diameter_mm
        )
    except NeedleNotFoundError as exc:
        return InterfaceResult(p, None, str(exc))
    return InterfaceResult(p, m)


#: the rows of the --random-interfaces summary, in order
GROUPS = (
    "all",
    "crosses bone",
    "tip in bone",
    "ECG lead",
    "cerclage wire",
    "stent",
    "clip",
    "implant",
    "no other metal",
    "streaks",
    "1-1.25 mm slices",
    "2.5-3 mm slices",
    "5 mm slices",
    "gapped",
    "tilted",
    "root out of fov",
    "root out of stack",
)


def interface_groups(r: InterfaceResult) -> list[str]:
    """The rows of the summary that a phantom counts in."""
    p, truth = r.phantom.params, r.phantom.truth
    segments = truth["axis_segments"]
    assert isinstance(segments, list)
    groups = ["all"]
    groups += ["crosses bone"] if any(g["name"] in BONE_NAMES for g in segments[:-1]) else []
    groups += ["tip in bone"] if truth["tip_in"] in BONE_NAMES else []
    groups += [f"{k}" for k in dict.fromkeys(p["metal"])]  # type: ignore[call-overload]
    groups += ["no other metal"] if not p["metal"] else []
    groups += ["streaks"] if p["streaks"] else []
    groups += ["tilted"] if p["tilt_deg"] else []
    t = float(p["thickness_mm"])  # type: ignore[arg-type]
    groups.append(
        "1-1.25 mm slices" if t < 2.0 else "2.5-3 mm slices" if t < 4.0 else "5 mm slices"
    )
    if float(p["spacing_mm"]) > t:  # type: ignore[arg-type]
        groups.append("gapped")
    groups += [f"root out of {p['root_out']}"] if p["root_out"] != "none" else []
    return groups


def random_interface_rows(n: int, seed: int = 2024) -> list[InterfaceResult]:
    """``--random-interfaces``: measure phantoms ``0 .. n-1`` of the series for ``seed`` and print
    the summary and the failures (module docstring)."""
    results = []
    t0 = time.time()
    for i in range(n):
        results.append(measure_interface_phantom(random_interface_phantom(i, seed)))
    elapsed = time.time() - t0
    order: dict[str, list[InterfaceResult]] = {g: [] for g in GROUPS}
    for r in results:
        for g in interface_groups(r):
            order[g].append(r)

    def med(v: list[float]) -> str:
        return f"{float(np.median(v)):.2f}" if v else "-"

    def top(v: list[float], signed: bool = False) -> str:
        if not v:
            return "-"
        return f"{worst(v):+.2f}" if signed else f"{max(v):.2f}"

    head = (
        f"{'phantoms':18s} {'n':>3s} {'found':>5s} {'lost':>4s} {'len n':>5s} {'|len| med':>9s} "
        f"{'len worst':>9s} {'>1mm':>4s} {'edge said':>9s} {'tip med':>7s} {'tip max':>7s} "
        f"{'>0.5':>4s} {'dir med°':>8s} {'dir max°':>8s} {'>1°':>3s} {'silent':>6s}"
    )
    print(
        f"random phantoms with interfaces: {n} (seed {seed}), 192 px of 1 mm\n\n{head}\n"
        + "-" * len(head)
    )
    for name, rs in order.items():
        if not rs:
            continue
        found = [r for r in rs if r.m is not None]
        le = [v for r in rs if (v := r.length_err) is not None]
        te = [v for r in rs if (v := r.tip_err) is not None]
        de = [v for r in rs if (v := r.dir_err) is not None]
        edge = sum(r.both_in_view and r.edge_said for r in rs)
        print(
            f"{name:18s} {len(rs):3d} {len(found):5d} {len(rs) - len(found):4d} {len(le):5d} "
            f"{med([abs(v) for v in le]):>9s} {top(le, True):>9s} "
            f"{sum(abs(v) > PIECE_MM for v in le):4d} {edge:9d} {med(te):>7s} {top(te):>7s} "
            f"{sum(v > TIP_MM for v in te):4d} {med(de):>8s} {top(de):>8s} "
            f"{sum(v > 1.0 for v in de):3d} {sum(r.silent for r in rs):6d}"
        )
    out_of_view = [r for r in results if not r.phantom.root_in_view and r.m is not None]
    named = sum(bool(r.m is not None and r.m.root_at_edge) for r in out_of_view)
    print(
        f"\nroots out of view: {named} of {len(out_of_view)} measured said to be at the edge; "
        f"length error: measured minus true, both ends in view and neither said to be at the "
        f"edge; tip and direction of every phantom measured"
    )
    failed = [(r, f) for r in results if (f := r.failures())]
    within = sum(
        r.m is not None
        and not r.silent
        and ((length_e := r.length_err) is None or abs(length_e) <= PIECE_MM)
        and ((tip_e := r.tip_err) is None or tip_e <= TIP_MM)
        for r in results
    )
    print(
        f"target (measured, length within {PIECE_MM:g} mm where both ends are in view, tip within "
        f"{TIP_MM:g} mm, no silent piece): {within} of {n}"
    )
    print(f"\nfailures: {len(failed)} of {n} phantoms")
    for r, fs in failed:
        print(f"  phantom {r.phantom.index:3d} [{r.phantom.label}]: {'; '.join(fs)}")
    print(f"\n({elapsed:.0f} s, {elapsed / max(n, 1):.1f} s a phantom)")
    return results


def random_phantom_summary(n: int) -> None:
    """Measure the ``n`` random phantoms with clutter and print how many were measured
    correctly, the failures, and the length error where both ends are in view."""
    ok, failures, lengths = random_phantoms(n)
    total = ok + len(failures)
    print(
        f"\nrandom phantoms with clutter: {ok}/{total} measured correctly "
        "(direction within 1°, tip within 3 mm)"
    )
    for f in failures:
        print(f"  {f}")
    le = lengths.errors
    if le:
        print(
            f"  length error (both ends in view, {len(le)} phantoms): median |error| "
            f"{float(np.median(np.abs(le))):.2f} mm, worst {worst(le):+.2f} mm, "
            f"{sum(abs(v) > PIECE_MM for v in le)} over {PIECE_MM:g} mm; an end said to be "
            f"at the edge while in view: {lengths.edge_said}; silent pieces: {lengths.silent}"
        )
    for f in lengths.off:
        print(f"  {f}")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="a handful of rows")
    parser.add_argument("--phantoms", type=int, default=100, help="random phantoms (0: skip)")
    parser.add_argument("--gapped", action="store_true", help="the gapped thick stacks only")
    parser.add_argument(
        "--interfaces", action="store_true", help="the interface sweeps only (skin, bone, metal)"
    )
    parser.add_argument(
        "--inplane", action="store_true", help="needles turned slightly off the pixel columns"
    )
    parser.add_argument(
        "--random-interfaces",
        type=int,
        nargs="?",
        const=100,
        default=None,
        metavar="N",
        help="N (default 100) random phantoms whose needle crosses interfaces",
    )
    parser.add_argument(
        "--seed", type=int, default=2024, help="the series of --random-interfaces (2024)"
    )
    args = parser.parse_args(argv)
    if args.inplane:
        inplane_rows()
        return 0
    if args.random_interfaces is not None:
        random_interface_rows(args.random_interfaces, args.seed)
        return 0
    if args.gapped:
        cases = gapped_cases()
    elif args.interfaces:
        cases = interface_cases(args.quick)
    else:
        cases = matrix(args.quick)
    width = max(58, *(len(c.label) for c in cases))
    header = (
        f"{'case':{width}s} {'θ sub°':>7s} {'θ harm°':>7s} {'θ plain°':>8s} {'θ paper°':>8s} "
        f"{'CI':>3s} "
        f"{'z rms':>6s} {'z fit':>6s} {'dir max°':>8s} {'tip max':>7s} {'tip fit':>7s} "
        f"{'tip swp':>7s} {'eq24 max':>8s} "
        f"{'rule':>6s} {'len max':>7s} {'silent':>6s}"
    )
    print(header)
    print("-" * len(header))
    t0 = time.time()
    rows = []
    for case in cases:
        r = run_case(case)
        rows.append(r)
        print(
            f"{case.label:{width}s} {r['theta_sub']:7.4f} {r['theta_harm']:7.4f} "
            f"{r['theta_plain']:8.4f} "
            f"{r['theta_paper']:8.4f} {'yes' if r['ci_covers'] else 'NO':>3s} "
            f"{r['z_rms']:6.3f} {r['z_fit_rms']:6.3f} {r['dir_max']:8.4f} {r['tip_max']:7.2f} "
            f"{r['tip_fit_max']:7.2f} {r['tip_sweep_max']:7.2f} {r['eq24_max']:8.4f} "
            f"{int(r['rule_ok']):>2d}/{int(r['rule_n']):<2d} {r['len_max']:+7.2f} "
            f"{int(r['silent']):>2d}/{int(r['scans']):<3d}",
            flush=True,
        )
    lost = [(c.label, int(r["not_found"])) for c, r in zip(cases, rows, strict=True)]
    for label, n in lost:
        if n:
            print(f"  {label}: {n} scans with no needle found (left out of the row)")
    off = [100.0 * r["scale_off"] for r in rows]
    print(
        f"\nmotion check (exact steps): step scale - 1 from {min(off):+.3f} to {max(off):+.3f} %, "
        f"at most {max(r['scale_sigmas'] for r in rows):.1f} standard errors; flagged "
        f"{int(sum(r['motion_flagged'] for r in rows))} of {len(rows)} sweeps; θ_r from the x "
        f"and z slopes at most {max(r['theta_xz'] for r in rows):.4f}° off (eq. 18's: "
        f"{max(r['theta_sub'] for r in rows):.4f}°); pitch (level motion) at most "
        f"{max(r['pitch'] for r in rows):.3f}°, {max(r['pitch_sigmas'] for r in rows):.1f} "
        "standard errors"
    )
    if args.phantoms and not args.gapped and not args.interfaces:
        random_phantom_summary(args.phantoms if not args.quick else 10)
    print(f"\n({time.time() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
