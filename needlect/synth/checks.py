"""Synthetic verification studies: the digital twin's plans as renderable scan plans.

:mod:`needlect.synth.twin` plans *where the needle is* in every scan of a ``position-check`` or
``posture-check`` (kinematics, compensation with the estimated θ_r, true installation rotation
into the CT).  This module turns such a plan into a :class:`~needlect.synth.study.ScanPlan`
that :func:`~needlect.synth.study.write_study` renders: a scan geometry per scan, a phantom
needle per scan, one body for the whole study, the manifest fields and the truth.

Scan geometry
-------------
A real scanner reconstructs wherever it is told, so every scan gets its own field of view: the
image is centred (in x and y) on the needle's midpoint, and the stack covers the needle's z
range plus a margin of ``1.5 * thickness + 2 * spacing`` on both sides (so a needle tilted by a
large φ_A - which an uncompensated robot turns partly along z - or by φ_B is never cut by the
ends of the stack); the number of slices follows, at least ``min_slices``.  The first slice is
shifted by a random (seeded) fraction of the spacing, so the slice phase differs from scan to
scan.  A needle that does not fit in the ``rows x cols`` image with ``edge_margin_mm`` to spare
is an :class:`~needlect.errors.InvalidInputError` that says what to enlarge.

The body
--------
One supine torso (:func:`~needlect.synth.phantom.body_clutter`) for the whole study, fixed in
the patient: centred under the tips' x range and wide enough that every tip lies
``insertion_depth_mm`` below its top surface at the centre (the top curves down away from the
centre, so tips far off-centre sit a little shallower).  ``clutter=False`` leaves the needle in
air.

Manifest fields
---------------
``position-check`` scans carry ``commanded_d_mm``, ``phi_a_deg``, ``phi_b_deg`` and
``ideal_direction_ct`` (the twin's :meth:`~needlect.synth.twin.TwinScan.manifest_fields`).
``posture-check`` scans carry ``phi_a_deg``, ``phi_b_deg`` and ``ideal_direction_ct`` but *no*
``commanded_d_mm``: the paper's posture check (Figs. 16-17) verifies angles only (the tip stays
put while the needle turns about it), so only angle errors are verified.  Pass
``posture_positions=True`` to keep ``commanded_d_mm`` (then tip displacements are verified too).

Truth
-----
``truth.json`` gets the setup (true and estimated θ_r, compensated or not, home position, the
doctor frame's origin in the CT, the robot description's source) and per scan the twin's truth
(real tip, root and direction in CT, joint values), the command and the exact verification
errors of the *planned* poses (what a perfect detector would report).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np

from needlect import frames
from needlect import verify as vf
from needlect.errors import InvalidInputError
from needlect.synth.phantom import Clutter, Needle, body_clutter, gauge_diameter_mm
from needlect.synth.scan_geometry import ScanGeometry
from needlect.synth.study import ManifestValue, PlannedScan, ScanPlan, seed_int
from needlect.synth.twin import (
    TwinScan,
    TwinSetup,
    offset_sweep_plan,
    position_check_plan,
    posture_check_plan,
)

CheckKind = Literal["position-check", "posture-check"]
#: The axes/angles each kind can move (``needlect synth --axis``).
CHECK_AXES: dict[str, tuple[str, ...]] = {
    "position-check": ("y_d", "x_d"),
    "posture-check": ("phi_a", "phi_b"),
}


class _Posed(Protocol):
    """A planned scan with a needle pose in CT (a twin scan or a sweep scan)."""

    @property
    def label(self) -> str: ...
    @property
    def tip_ct_mm(self) -> tuple[float, float, float]: ...
    @property
    def root_ct_mm(self) -> tuple[float, float, float]: ...


@dataclass(frozen=True)
class CheckGeometry:
    """How the scans of a verification study are imaged.

    Attributes
    ----------
    rows, cols, pixel_mm:
        image matrix and (square) pixel spacing; the field of view is ``rows * pixel_mm``.
    thickness_mm, spacing_mm:
        slice thickness (SSP FWHM) and table step (default: the thickness).
    min_slices:
        the fewest slices a scan gets (more when the needle spans more z).
    edge_margin_mm:
        the needle must stay this far inside the image on every side.
    gauge:
        needle gauge (diameter).
    insertion_depth_mm:
        how deep the tips sit below the body's top surface (at the body's centre).
    clutter:
        render a body, spine, ribs and bed (False: the needle in air).
    """

    rows: int = 160
    cols: int = 160
    pixel_mm: float = 0.8
    thickness_mm: float = 2.5
    spacing_mm: float | None = None
    min_slices: int = 8
    edge_margin_mm: float = 8.0
    gauge: int = 18
    insertion_depth_mm: float = 30.0
    clutter: bool = True

    @property
    def spacing(self) -> float:
        """The table step actually used."""
        return float(self.spacing_mm if self.spacing_mm is not None else self.thickness_mm)


def _check_geometry(g: CheckGeometry) -> None:
    checks = [
        (g.rows >= 16 and g.cols >= 16, f"rows/cols must be >= 16, got {g.rows}x{g.cols}"),
        (math.isfinite(g.pixel_mm) and g.pixel_mm > 0, f"pixel_mm must be > 0, got {g.pixel_mm}"),
        (
            math.isfinite(g.thickness_mm) and g.thickness_mm > 0,
            f"thickness_mm must be > 0, got {g.thickness_mm}",
        ),
        (
            math.isfinite(g.spacing) and g.spacing > 0,
            f"spacing_mm must be > 0, got {g.spacing_mm}",
        ),
        (g.min_slices >= 1, f"min_slices must be >= 1, got {g.min_slices}"),
        (g.edge_margin_mm >= 0, f"edge_margin_mm must be >= 0, got {g.edge_margin_mm}"),
        (g.insertion_depth_mm >= 0, f"insertion_depth_mm must be >= 0, got {g.insertion_depth_mm}"),
    ]
    for ok, what in checks:
        if not ok:
            raise InvalidInputError(f"needlect synth: {what}")


def _body(scans: Sequence[_Posed], geometry: CheckGeometry) -> Clutter:
    tips = np.array([s.tip_ct_mm for s in scans])
    x_lo, x_hi = float(tips[:, 0].min()), float(tips[:, 0].max())
    half_height = 105.0
    half_width = max(150.0, 0.5 * (x_hi - x_lo) + 120.0)
    top = float(tips[:, 1].min()) - geometry.insertion_depth_mm
    return body_clutter((0.5 * (x_lo + x_hi), top + half_height), half_width, half_height)


def _scan_geometry(scan: _Posed, geometry: CheckGeometry, rng: np.random.Generator) -> ScanGeometry:
    tip = np.asarray(scan.tip_ct_mm)
    root = np.asarray(scan.root_ct_mm)
    lo, hi = np.minimum(tip, root), np.maximum(tip, root)
    centre = 0.5 * (lo + hi)
    fov_h, fov_w = geometry.rows * geometry.pixel_mm, geometry.cols * geometry.pixel_mm
    need_w = float(hi[0] - lo[0]) + 2.0 * geometry.edge_margin_mm
    need_h = float(hi[1] - lo[1]) + 2.0 * geometry.edge_margin_mm
    if need_w > fov_w or need_h > fov_h:
        raise InvalidInputError(
            f"needlect synth: scan {scan.label}: the needle spans {hi[0] - lo[0]:.1f} x "
            f"{hi[1] - lo[1]:.1f} mm (x, y) but the field of view is {fov_w:.1f} x {fov_h:.1f} mm "
            f"with a {geometry.edge_margin_mm:g} mm margin; use more rows/cols, larger pixels "
            "or a shorter needle"
        )
    spacing = geometry.spacing
    margin = 1.5 * geometry.thickness_mm + 2.0 * spacing
    span = float(hi[2] - lo[2]) + 2.0 * margin
    n = max(int(geometry.min_slices), math.ceil(span / spacing) + 1)
    z_start = float(centre[2]) - 0.5 * (n - 1) * spacing + float(rng.uniform(-0.5, 0.5)) * spacing
    # the in-plane phase differs from scan to scan too: jitter the centre by up to half a pixel
    jitter = rng.uniform(-0.5, 0.5, size=2) * geometry.pixel_mm
    return ScanGeometry(
        rows=geometry.rows,
        cols=geometry.cols,
        pixel_mm=(geometry.pixel_mm, geometry.pixel_mm),
        slice_thickness_mm=geometry.thickness_mm,
        slice_spacing_mm=spacing,
        n_slices=n,
        z_start_mm=z_start,
        center_xy_mm=(float(centre[0] + jitter[0]), float(centre[1] + jitter[1])),
    )


def exact_errors(kind: str, scans: Sequence[TwinScan], posture_positions: bool) -> vf.Verification:
    obs = [
        vf.ScanObservation(
            s.label,
            s.tip_ct_mm,
            s.direction_ct,
            s.commanded_d_mm if kind == "position-check" or posture_positions else None,
            s.ideal_direction_ct,
        )
        for s in scans
    ]
    return vf.verify(kind, obs)


def twin_scans(
    setup: TwinSetup,
    kind: str,
    axis: str,
    *,
    stop: float | None = None,
    step: float | None = None,
) -> list[TwinScan]:
    """The twin's plan for ``kind`` moving ``axis`` (see :data:`CHECK_AXES`).

    ``stop``/``step`` override the paper's ranges: for a position check the distance and step
    in mm, for a posture check the limit (±) and step in degrees.
    """
    if kind not in CHECK_AXES:
        raise InvalidInputError(f"kind: expected one of {list(CHECK_AXES)}, got {kind!r}")
    if axis not in CHECK_AXES[kind]:
        raise InvalidInputError(
            f"--axis: a {kind} moves one of {', '.join(CHECK_AXES[kind])}, got {axis!r}"
        )
    if kind == "position-check":
        return position_check_plan(setup, axis, stop_mm=stop, step_mm=step)  # type: ignore[arg-type]
    return posture_check_plan(setup, axis, limit_deg=stop, step_deg=step)  # type: ignore[arg-type]


def check_scan_fields(
    s: TwinScan, e: vf.ScanVerification, *, keep_positions: bool
) -> tuple[dict[str, ManifestValue], dict[str, object]]:
    """A verification scan's manifest entry (without ``commanded_d_mm`` unless
    ``keep_positions``) and its truth, with the errors the exact needle gives (``e``); shared
    by the phantom's checks and the checks on a real background
    (:mod:`needlect.synth.background_checks`)."""
    manifest: dict[str, ManifestValue] = dict(s.manifest_fields())
    if not keep_positions:
        del manifest["commanded_d_mm"]
    truth: dict[str, object] = {
        **s.truth(),
        "commanded_d_mm": list(s.commanded_d_mm),
        "phi_a_deg": s.phi_a_deg,
        "phi_b_deg": s.phi_b_deg,
        "ideal_direction_ct": list(s.ideal_direction_ct),
        "exact_position_error_mm": e.position_error_mm,
        "exact_angle_error_deg": e.angle_error_deg,
    }
    return manifest, truth


def _planned_scan(
    i: int,
    s: TwinScan,
    e: vf.ScanVerification,
    g: CheckGeometry,
    rng: np.random.Generator,
    diameter_mm: float,
    *,
    keep_positions: bool,
) -> PlannedScan:
    """Scan ``i`` of a verification plan: the twin's needle in a stack drawn around it, the
    manifest entry and its truth (:func:`check_scan_fields`)."""
    manifest, truth = check_scan_fields(s, e, keep_positions=keep_positions)
    needle = Needle(s.tip_ct_mm, s.root_ct_mm, diameter_mm)
    return PlannedScan(f"scan_{i:02d}", _scan_geometry(s, g, rng), (needle,), manifest, truth)


def setup_truth(setup: TwinSetup, axis: str, exact: vf.Verification) -> dict[str, object]:
    """The top-level truth of a verification plan but its ``plan``: the twin and the exact
    needles' verdict."""
    return {
        "theta_r_deg": setup.theta_r_true_deg,
        "theta_r_est_deg": setup.theta_r_est_deg,
        "compensated": setup.compensated,
        "axis": axis,
        "home_d_mm": list(setup.home_d_mm),
        "doctor_origin_ct_mm": [float(v) for v in setup.doctor_origin_ct_mm],
        "ct_from_doctor": frames.ct_from_doctor().tolist(),
        "robot": setup.robot.source,
        "render_length_mm": setup.render_length_mm,
        "exact_max_position_error_mm": exact.max_position_error_mm,
        "exact_max_angle_error_deg": exact.max_angle_error_deg,
        "exact_within_tolerance": exact.within_tolerance,
    }


def _plan_truth(
    setup: TwinSetup,
    axis: str,
    g: CheckGeometry,
    exact: vf.Verification,
    diameter: float,
    *,
    stop: float | None,
    step: float | None,
    posture_positions: bool,
    seed: int,
) -> dict[str, object]:
    """The top-level truth of a verification plan: the twin, the exact needles' verdict and
    the plan's parameters."""
    return {
        **setup_truth(setup, axis, exact),
        "plan": {
            "rows": g.rows,
            "cols": g.cols,
            "pixel_mm": g.pixel_mm,
            "thickness_mm": g.thickness_mm,
            "spacing_mm": g.spacing,
            "min_slices": g.min_slices,
            "gauge": g.gauge,
            "diameter_mm": diameter,
            "insertion_depth_mm": g.insertion_depth_mm,
            "clutter": g.clutter,
            "stop": stop,
            "step": step,
            "posture_positions": posture_positions,
            "seed": int(seed),
        },
    }


def verification_plan(
    setup: TwinSetup,
    kind: str,
    axis: str,
    geometry: CheckGeometry | None = None,
    *,
    stop: float | None = None,
    step: float | None = None,
    posture_positions: bool = False,
    seed: int = 0,
) -> ScanPlan:
    """A renderable plan of the twin's ``kind`` experiment moving ``axis``.

    Parameters
    ----------
    setup:
        the twin (true θ_r, estimated θ_r or ``None`` for uncompensated motion, robot).
    kind:
        ``"position-check"`` or ``"posture-check"``.
    axis:
        ``"y_d"``/``"x_d"`` (position) or ``"phi_a"``/``"phi_b"`` (posture).
    geometry:
        image matrix, slices, body (default :class:`CheckGeometry`).
    stop, step:
        override the paper's range (see :func:`twin_scans`).
    posture_positions:
        keep ``commanded_d_mm`` in posture-check scans (see the module docstring).
    seed:
        seeds the slice phase of every scan.

    Raises
    ------
    InvalidInputError
        for an unknown kind or axis, a command outside the robot's joint limits, or a needle
        that does not fit in the image.
    """
    g = geometry or CheckGeometry()
    _check_geometry(g)
    scans = twin_scans(setup, kind, axis, stop=stop, step=step)
    rng = np.random.default_rng(seed_int(seed, 4))
    try:
        diameter = gauge_diameter_mm(g.gauge)
    except ValueError as exc:
        raise InvalidInputError(f"needlect synth: {exc}") from exc
    scene = _body(scans, g) if g.clutter else Clutter()
    exact = exact_errors(kind, scans, posture_positions)
    keep_positions = not (kind == "posture-check" and not posture_positions)
    planned = [
        _planned_scan(i, s, e, g, rng, diameter, keep_positions=keep_positions)
        for i, (s, e) in enumerate(zip(scans, exact.scans, strict=True))
    ]
    est = setup.theta_r_est_deg
    how = f"compensated with theta_r = {est:g} deg" if est is not None else "uncompensated"
    top_truth = _plan_truth(
        setup,
        axis,
        g,
        exact,
        diameter,
        stop=stop,
        step=step,
        posture_positions=posture_positions,
        seed=seed,
    )
    return ScanPlan(
        kind=kind,
        scans=tuple(planned),
        clutter=scene,
        truth=top_truth,
        description=(
            f"needlect synthetic {kind} along {axis}, true theta_r = "
            f"{setup.theta_r_true_deg:g} deg, {how}"
        ),
    )


def twin_sweep_plan(
    setup: TwinSetup,
    geometry: CheckGeometry | None = None,
    *,
    stop_mm: float = 200.0,
    step_mm: float = 20.0,
    seed: int = 0,
) -> ScanPlan:
    """The §IV.B offset sweep on the twin's kinematics, as a renderable ``offset-sweep`` plan.

    Unlike :func:`needlect.synth.sweep.offset_sweep_plan` (one fixed field of view, the needle
    placed by eq. 18 directly), the poses come from :func:`needlect.synth.twin.offset_sweep_plan`
    (FK of the start pose with q2 moved, true installation rotation into the CT), imaged like
    the verification scans (see the module docstring), so sweep -> θ_r -> compensation ->
    verification runs on one kinematic model.  Manifest fields: ``y_w_mm`` and the start pose's
    ``ideal_direction_ct``.
    """
    g = geometry or CheckGeometry()
    _check_geometry(g)
    scans = offset_sweep_plan(setup, stop_mm=stop_mm, step_mm=step_mm)
    rng = np.random.default_rng(seed_int(seed, 5))
    try:
        diameter = gauge_diameter_mm(g.gauge)
    except ValueError as exc:
        raise InvalidInputError(f"needlect synth: {exc}") from exc
    scene = _body(scans, g) if g.clutter else Clutter()
    planned: list[PlannedScan] = []
    for i, s in enumerate(scans):
        manifest: dict[str, ManifestValue] = {
            **s.manifest_fields(),
            "ideal_direction_ct": [float(v) for v in scans[0].direction_ct],
        }
        needle = Needle(s.tip_ct_mm, s.root_ct_mm, diameter)
        planned.append(
            PlannedScan(f"scan_{i:02d}", _scan_geometry(s, g, rng), (needle,), manifest, s.truth())
        )
    return ScanPlan(
        kind="offset-sweep",
        scans=tuple(planned),
        clutter=scene,
        truth={
            "theta_r_deg": setup.theta_r_true_deg,
            "theta_r_est_deg": setup.theta_r_est_deg,
            "robot": setup.robot.source,
            "home_d_mm": list(setup.home_d_mm),
            "plan": {"rows": g.rows, "cols": g.cols, "pixel_mm": g.pixel_mm, "seed": int(seed)},
        },
        description=(
            f"needlect synthetic offset sweep on the digital twin, true theta_r = "
            f"{setup.theta_r_true_deg:g} deg"
        ),
    )
