"""Tip accuracy on gantry-tilted sweeps and random phantoms (prints a table).

The accuracy benchmark (``accuracy.py``) reports the worst tip of one sweep per row; this one
looks at many scans where the tip is hardest to place: offset sweeps on stacks tilted by ±20°
at 1, 2.5 and 5 mm (two or three sweeps each, 154 scans), and the 100 random phantoms of
``accuracy.py`` (oblique needles, clutter, streaks, tilted stacks among them).  Per group: the
tip's error along the needle (mean and RMS: a bias shows in the mean), and the distance from
the true tip (median, 90th percentile, worst).

``--bevel`` measures bevelled tips instead: untilted offset sweeps at 1, 2.5 and 5 mm and at
the paper's 512 px / 0.8 mm, with the needle's tip cut square, at 25° (a 2.7 mm face on the
18 G needle) and at 15° (4.7 mm).  The true tip is the bevel's point (the needle's deepest
reach); the measured one is where the needle's signal falls to half, which a bevel moves back
by about half its face, unless the detector is told the bevel (``told``: the manifest's
``needle_bevel_deg``), which moves the tip forward by half the face.

Every table also gives the needle's length error (``len max``: measured root-to-tip length minus
the true one, the scan where it is largest in size, mm; scans whose true needle reaches beyond
the stack or the field of view left out, which no scan sees whole) and the silent pieces
(``silent``: scans measured more than 1 mm short with no warning about the needle's extent; see
``accuracy.py``).
The default table ends with 100 random phantoms with interfaces
(:func:`random_interface_phantom_cases`: the needle enters from the air through the skin at a
random place and angle, and crosses a rib, ends in a vertebral body, has a wire or clips beside
it, at random; measured told the needle's direction and diameter, as a manifest tells them);
``--interfaces`` measures instead the interface sweeps of ``accuracy.py`` at 1,
2.5 and 5 mm (from the air through oblique skin, across a rib, into a vertebral body) and the
random phantoms with interfaces; ``--quick`` fewer groups and 20 random phantoms.

``--realbg`` measures instead the offset sweeps of ``realbg.py`` on the real CT series of
``../shared/realct/`` (``--realct DIR`` for another folder; skipped where it is absent): per
row, every scan's tip as ``needlect calibrate`` measures it (before the sweep's slice-phase
correction) against the truth, and ``warned``: the scans whose tip is said to be uncertain or
moved (a warning naming the tip: not found for sure, at an edge, moved to its signal).

    .venv/bin/python benchmarks/tips.py [--bevel]    # 2-4 minutes on one core
    .venv/bin/python benchmarks/tips.py --interfaces [--quick]
    .venv/bin/python benchmarks/tips.py --realbg [--realct DIR]   # about a minute
"""

from __future__ import annotations

from needlect.workers import one_blas_thread

# as the needlect command does (cli.run), before anything loads numpy: a BLAS thread per
# core would spin on the other core for nothing (needlect's linear algebra is tiny)
one_blas_thread()

import math
import sys
import time
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
from accuracy import (
    Case,
    length_error_mm,
    measured_sweep,
    random_phantom_cases,
    silent_piece,
    worst,
)

from needlect.detect import NeedleMeasurement, measure_needle
from needlect.errors import NeedleNotFoundError
from needlect.synth.phantom import Clutter, Ellipse2D, Needle, body_clutter, entry_angle_deg
from needlect.synth.random_draws import in_plane_margin_mm, normal_margin_mm
from needlect.synth.render import RenderOptions, render_volume
from needlect.synth.scan_geometry import ScanGeometry
from needlect.synth.solids import CANCELLOUS_HU, Rod, bone_rod, clip_rod, wire_rods
from needlect.synth.sweep_interfaces import SweepInterfaces

#: One scan's errors: the tip's along the needle and its distance (mm), the length error (mm,
#: NaN where the needle was not found or where an end of the true needle lies beyond the stack's
#: outer slice planes or more than :data:`OUT_OF_FOV_MM` outside the field of view: no scan sees
#: that needle whole) and whether it is a silent piece.
TipRow = tuple[float, float, float, bool]

NOT_FOUND: TipRow = (math.nan, math.nan, math.nan, False)

#: the real series of ``realbg.py`` (``--realbg``)
REALCT = Path(__file__).resolve().parents[1].parent / "shared" / "realct"


#: an end this far outside the field of view (mm) is out of it (the sweeps' needles run to its
#: edge, 0.04 mm beyond it, and their truth is the part in view)
OUT_OF_FOV_MM = 0.5


def tip_row(m: NeedleMeasurement, needle: Needle, geometry: ScanGeometry) -> TipRow:
    err = m.tip_mm - needle.tip
    seen_whole = all(
        in_plane_margin_mm(geometry, end) >= -OUT_OF_FOV_MM and normal_margin_mm(geometry, end) >= 0
        for end in (needle.root, needle.tip)
    )
    return (
        float(err @ needle.direction),
        float(np.linalg.norm(err)),
        length_error_mm(m, needle) if seen_whole else math.nan,
        silent_piece(m, needle),
    )


def sweep_tip_errors(
    case: Case, bevel_deg: float = 90.0, bevel_known: bool = False
) -> list[TipRow]:
    """Every scan's errors (:data:`TipRow`) of the sweep of ``case``."""
    # tilted: 60 mm deep (sweep_plan)
    return [
        NOT_FOUND if m is None else tip_row(m, needle, scan.geometry)
        for scan, needle, _, m in measured_sweep(case, bevel_deg, bevel_known)
    ]


def random_interface_phantom_cases(
    n: int, seed: int = 4321
) -> Iterator[tuple[ScanGeometry, Needle, Clutter, RenderOptions, str]]:
    """Random phantoms with interfaces, in order (deterministic for ``seed``): the geometry,
    the needle, the clutter, the render options and what the needle crosses.

    Each needle (0.9, 1.27 or 1.65 mm thick, up to 80° off vertical in the image plane and
    6° across it) enters the body (85 x 65 mm, 10 mm fat) from the air through the skin where
    its line meets it (at any inclination), its root 10-35 mm out in the air and inside the
    field of view and the stack; at random it crosses a rib (5 mm bone rod across it, 40 %),
    ends 4-8 mm inside a vertebral body (a 15-20 mm bone cylinder along z, 30 %), has a wire
    (0.3-1 mm, straight or bowed, 3-10 mm beside it, 50 %) or one to three clips (30 %) beside
    it; slices 1-5 mm thick, noise 10-40 HU, streaks on 30 %.
    """
    rng = np.random.default_rng(seed)
    half_fov = 96.0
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
            n_slices=math.ceil(44.0 / spacing),
            z_start_mm=-22.0,
            gantry_tilt_deg=tilt,
        )
        base = body_clutter(half_width_mm=85.0, half_height_mm=65.0, fat_mm=10.0)
        skin = base.shapes[0]
        assert isinstance(skin, Ellipse2D)
        phi_a = math.radians(rng.uniform(-80, 80))
        phi_b = math.radians(rng.uniform(-6, 6))
        direction = np.array(
            [math.sin(phi_a), math.cos(phi_a) * math.cos(phi_b), math.cos(phi_a) * math.sin(phi_b)]
        )
        tip = np.array([rng.uniform(-30, 30), rng.uniform(-25, 15), rng.uniform(-3, 3)])
        diameter = float(rng.choice([0.9, 1.27, 1.65]))
        probe = Needle.from_tip_direction(tip, direction, 400.0, diameter_mm=diameter)
        entry = entry_angle_deg(probe, skin)
        assert entry is not None  # the tip is inside the body, the probe's root far outside
        depth = float(np.linalg.norm(tip - entry[0]))
        air = float(rng.uniform(10.0, 35.0))
        # keep the root inside the field of view and the stack (5 mm and 2 mm margins)
        for axis, limit in ((0, half_fov - 5.0), (1, half_fov - 5.0), (2, 18.0)):
            if abs(direction[axis]) > 1e-9:
                room = (limit + math.copysign(1.0, direction[axis]) * tip[axis]) / abs(
                    direction[axis]
                )
                air = min(air, room - depth)
        needle = Needle.from_tip_direction(tip, direction, depth + max(air, 2.0), diameter)
        crossed: list[str] = [f"skin {entry[1]:.0f}°"]
        solids: list[Rod] = []
        e = needle.direction
        ref = np.array([0.0, 0.0, 1.0])
        side = np.cross(e, ref)
        side /= float(np.linalg.norm(side))
        if rng.random() < 0.3:  # the tip 4-8 mm inside a vertebral body along z
            radius = float(rng.uniform(15.0, 20.0))
            inside = float(rng.uniform(4.0, 8.0))
            in_plane = np.array([e[0], e[1], 0.0]) / float(np.hypot(e[0], e[1]))
            c = tip + (radius - inside) * in_plane
            solids.append(
                bone_rod(
                    (c[0], c[1], -14.0),
                    (c[0], c[1], 14.0),
                    radius,
                    core_hu=CANCELLOUS_HU,
                    name="vertebral body",
                )
            )
            crossed.append("tip in bone")
        if rng.random() < 0.4 and depth > 18.0:  # a rib across the needle, under the skin
            at = tip - float(rng.uniform(10.0, depth - 8.0)) * e
            d = side + float(rng.uniform(-0.3, 0.3)) * ref
            d /= float(np.linalg.norm(d))
            solids.insert(0, bone_rod(at - 45.0 * d, at + 45.0 * d, 5.0, name="rib"))
            crossed.append("rib")
        if rng.random() < 0.5:  # a wire beside the needle, straight or bowed
            gap = float(rng.uniform(3.0, 10.0))
            off = side if rng.random() < 0.5 else np.cross(side, e)
            other = np.cross(off, e)  # tilted and bowed across the offset: never nearer
            s = np.linspace(-0.5, 0.5, 25)[:, None]
            w = e + float(rng.uniform(-0.3, 0.3)) * other
            w /= float(np.linalg.norm(w))
            bow = float(rng.choice([0.0, rng.uniform(-8.0, 8.0)]))
            start = needle.midpoint_mm + gap * off
            pts = start + s * 60.0 * w + bow * (1.0 - 4.0 * s**2) * other
            wd = float(rng.uniform(0.3, 1.0))
            solids += wire_rods(pts, wd, name="wire")
            crossed.append(f"wire {wd:.1f} mm at {gap:.0f} mm")
        if rng.random() < 0.3:  # clips beside the needle's part in the body
            for _ in range(int(rng.integers(1, 4))):
                at = tip - float(rng.uniform(2.0, depth)) * e
                off = rng.standard_normal(3)
                off -= float(off @ e) * e
                off /= float(np.linalg.norm(off))
                d = rng.standard_normal(3)
                d -= float(d @ off) * off
                solids.append(
                    clip_rod(
                        at + float(rng.uniform(3.0, 8.0)) * off,
                        d,
                        float(rng.uniform(5.0, 10.0)),
                    )
                )
            crossed.append("clips")
        clutter = replace(base, solids=tuple(solids))
        opts = RenderOptions(
            ssp=str(rng.choice(["gaussian", "triangle"])),  # type: ignore[arg-type]
            noise_hu=float(rng.uniform(10, 40)),
            clip=str(rng.choice(["12bit", "12bit", "extended"])),  # type: ignore[arg-type]
            streaks=bool(rng.random() < 0.3),
            seed=i,
        )
        yield geo, needle, clutter, opts, ", ".join(crossed)


def random_interface_rows(n: int) -> tuple[list[TipRow], list[str]]:
    """The random phantoms with interfaces measured: their rows and, per phantom off the
    targets (not found, length off by more than 1 mm, tip off by more than 0.5 mm), a line."""
    rows: list[TipRow] = []
    misses: list[str] = []
    for i, (geo, needle, clutter, opts, crossed) in enumerate(random_interface_phantom_cases(n)):
        try:
            # told the needle's direction and diameter, as a study's manifest tells them
            m = measure_needle(
                render_volume(geo, needle, clutter, opts),
                needle.direction,
                needle_diameter_mm=needle.diameter_mm,
            )
        except NeedleNotFoundError as exc:
            rows.append(NOT_FOUND)
            misses.append(f"phantom {i} ({crossed}): not found: {exc}")
            continue
        row = tip_row(m, needle, geo)
        rows.append(row)
        if abs(row[2]) > 1.0 or row[1] > 0.5:
            misses.append(
                f"phantom {i} ({crossed}): length {row[2]:+.1f} mm, tip {row[1]:.2f} mm"
                f"{' (silent)' if row[3] else ''}"
            )
    return rows, misses


def interface_groups(quick: bool) -> dict[str, list[TipRow]]:
    """The interface sweeps' tips: from the air through oblique skin, across a rib, into a
    vertebral body."""
    result: dict[str, list[TipRow]] = {}
    skin = SweepInterfaces(skin_entry=True)
    kinds = (
        ("skin", skin),
        ("skin+rib", replace(skin, bone_crossing=True)),
        ("skin+tip in bone", replace(skin, tip_in_bone=True)),
    )
    for thickness in (2.5,) if quick else (1.0, 2.5, 5.0):
        for j, (name, itf) in enumerate(kinds):
            case = Case(-10.08, thickness, thickness, seed=800 + j, interfaces=itf)
            result[f"T={thickness:.1f} {name}"] = sweep_tip_errors(case)
    return result


def groups(quick: bool = False) -> dict[str, list[TipRow]]:
    result: dict[str, list[TipRow]] = {}
    for thickness in (2.5,) if quick else (2.5, 1.0, 5.0):
        for tilt in (-20.0, 20.0):
            rows = result.setdefault(f"T={thickness:.1f} tilt {tilt:+.0f}°", [])
            for s in (0, 1, 2) if thickness == 2.5 else (0, 1):
                ssp = ("gaussian", "triangle")[s % 2]
                case = Case(
                    -10.08,
                    thickness,
                    thickness,
                    ssp=ssp,
                    tilt_deg=tilt,
                    seed=90 + int(tilt) + s,
                )
                rows.extend(sweep_tip_errors(case))
    rows = result.setdefault("random phantoms", [])
    for geo, needle, clutter, opts in random_phantom_cases(20 if quick else 100):
        vol = render_volume(geo, needle, clutter, opts)
        m = measure_needle(vol, needle.direction, needle_diameter_mm=needle.diameter_mm)
        rows.append(tip_row(m, needle, geo))
    return result


def bevel_groups() -> dict[str, list[TipRow]]:
    result: dict[str, list[TipRow]] = {}
    for bevel in (90.0, 25.0, 15.0):
        face = Needle((0.0, 0.0, 1.0), (0.0, 0.0, 0.0), bevel_deg=bevel).bevel_length_mm
        for thickness, ssp, rows in (
            (1.0, "gaussian", 256),
            (2.5, "triangle", 256),
            (5.0, "gaussian", 256),
            (2.5, "gaussian", 512),
        ):
            case = Case(
                -10.08,
                thickness,
                thickness,
                ssp=ssp,
                seed=70 + int(2 * thickness),
                rows=rows,
                pixel_mm=0.8 if rows == 512 else 1.0,
            )
            name = f"T={thickness:.1f}{' 512px' if rows == 512 else ''} bevel {bevel:.0f}°"
            result[f"{name} (face {face:.1f})"] = sweep_tip_errors(case, bevel)
            if bevel < 90.0:
                result[f"{name}, told"] = sweep_tip_errors(case, bevel, bevel_known=True)
    return result


def realbg_groups(realct: Path) -> tuple[dict[str, list[TipRow]], dict[str, int]]:
    """Per real-background row of ``realbg.py``: every scan's errors (:data:`TipRow`; the
    silent piece as ``realbg.py`` counts it) and how many scans warn of their tip."""
    import tempfile

    from realbg import ROWS, calibrated_row, extent_warned, extract

    from needlect.results import scan_warnings

    out: dict[str, list[TipRow]] = {}
    warned: dict[str, int] = {}
    with tempfile.TemporaryDirectory(prefix="needlect-tips-") as tmp:
        work = Path(tmp)
        for row in ROWS:
            if not (realct / f"{row.archive}.tar.xz").is_file():
                continue
            series = extract(realct, row.archive, work / "series")
            _, truth, result = calibrated_row(row, series, work / "studies" / row.key)
            rows: list[TipRow] = []
            n_warned = 0
            for s, t in zip(result.scans, truth["scans"], strict=True):
                m = s.measurement
                if m is None:
                    rows.append(NOT_FOUND)
                    continue
                direction = np.asarray(t["direction"], dtype=np.float64)
                err = np.asarray(m.tip_mm) - np.asarray(t["tip_mm"])
                length_err = float(np.linalg.norm(m.tip_mm - m.root_mm)) - t["length_mm"]
                warnings = scan_warnings(s)
                silent = not extent_warned(warnings) and length_err < -1.0
                rows.append(
                    (float(err @ direction), float(np.linalg.norm(err)), length_err, silent)
                )
                n_warned += any("tip" in w for w in warnings)
            out[row.label] = rows
            warned[row.label] = n_warned
    return out, warned


def main() -> int:
    argv = sys.argv[1:]
    bevel, quick, interfaces = "--bevel" in argv, "--quick" in argv, "--interfaces" in argv
    realbg = "--realbg" in argv
    realct = Path(argv[argv.index("--realct") + 1]) if "--realct" in argv else REALCT
    if realbg and not realct.is_dir():
        print(f"tips: {realct} is absent: no real backgrounds to measure on (skipped)")
        return 0
    warned: dict[str, int] = {}
    width = 32 if bevel or realbg else 28
    t0 = time.time()
    header = (
        f"{'group':{width}s} {'scans':>5s} {'along mean':>10s} {'along rms':>9s} "
        f"{'median':>6s} {'p90':>6s} {'max':>6s} {'len max':>7s} {'silent':>6s}"
        + (f" {'warned':>6s}" if realbg else "")
    )
    print(header)
    print("-" * len(header))
    misses: list[str] = []

    def table() -> Iterator[tuple[str, list[TipRow]]]:
        if bevel:
            yield from bevel_groups().items()
            return
        if realbg:
            by_row, said = realbg_groups(realct)
            warned.update(said)
            yield from by_row.items()
            return
        yield from (interface_groups(quick) if interfaces else groups(quick)).items()
        rows, lost = random_interface_rows(20 if quick else 100)
        misses.extend(lost)
        yield "random, interfaces", rows

    for name, rows in table():
        a = np.array(rows, dtype=np.float64)
        found = a[np.isfinite(a[:, 1])]
        n_lost = len(a) - len(found)
        print(
            f"{name:{width}s} {len(a):5d} {found[:, 0].mean():+10.3f} "
            f"{np.sqrt(np.mean(found[:, 0] ** 2)):9.3f} "
            f"{np.median(found[:, 1]):6.3f} {np.percentile(found[:, 1], 90):6.3f} "
            f"{found[:, 1].max():6.3f} {worst([v for v in found[:, 2] if np.isfinite(v)]):+7.2f} "
            f"{int(found[:, 3].sum()):>6d}"
            + (f" {warned[name]:>6d}" if name in warned else "")
            + (f"  ({n_lost} not found)" if n_lost else ""),
            flush=True,
        )
        if name == "random, interfaces":
            # the length where neither end is said to be at the edge
            ok = int(np.sum(~(np.abs(found[:, 2]) > 1.0) & (found[:, 1] <= 0.5)))
            print(
                f"\nrandom phantoms with interfaces: {len(found)}/{len(a)} measured, {ok}/{len(a)} "
                "within the targets (length within 1 mm, tip within 0.5 mm)"
            )
            for line in misses:
                print(f"  {line}")
    print(f"\n(tip and length errors in mm; {time.time() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
