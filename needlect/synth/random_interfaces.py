"""Random phantoms whose needle crosses interfaces (pure): one scan each, drawn per seed.

:func:`random_interface_phantom` draws scan ``index`` of the series for ``seed`` (the same
``(index, seed)`` gives the same phantom, whatever else is drawn):

Geometry
    192 x 192 pixels of 1 mm, slices 1-5 mm thick, spaced 0.5-1.5 thicknesses (overlapping,
    contiguous, gapped), a quarter of them tilted up to 20° about x.  The stack covers the
    needle with a margin of a slice thickness and more (at least 24 mm along its normal).

Body
    :func:`~needlect.synth.phantom.body_clutter` of a random size and place, its top 30-50 mm
    above the image centre, so that 45-65 mm of air lie above it in the field of view.

Needle
    Enters the body from the air through the skin on its upper half, 15-60° off the skin's
    normal (and up to 15° out of the axial plane); its root lies 8-45 mm out in the air
    (further where it lies beyond the field of view), its tip 15-60 mm inside.  With ``rib``
    (40 %) it crosses a rib (a bone rod of 3.5-6 mm radius across it, pierced off its centre)
    on the way; with ``tip_in_bone`` (40 %) it ends 2.5-8 mm inside the cancellous core of a
    vertebral body (a bone rod of 9-14 mm radius across it).  The body's own ribs and spine
    may lie in its way too.  In 15 % its root lies beyond the field of view's edge, in 10 %
    beyond the stack's last slice (the needle then leaves the stack on the way to its root):
    ``root_in_view`` is False.
    Gauge 20, 18 or 16.

Thin metal beside it
    Each at random: an ECG lead (0.8 mm) on the skin, across the body or along z; a sternal
    cerclage loop (1 mm wire) in an axial plane; a stent's mesh along a line across the needle
    beside its tissue part; 1-4 clips; an implant (a 6 mm rod along z, whose streaks cross the
    needle).  Every one stays at least :data:`METAL_GAP_MM` from the needle's surface.

Rendering
    Gaussian or triangular slice profile, noise 10-40 HU, clipped as a 12-bit scanner (2/3) or
    in extended HU, metal streaks in 30 % (and always with an implant) at
    :data:`STREAK_VIEWS` projection angles, 0-3 metal specks.

Truth (:attr:`RandomInterfacePhantom.truth`): what the needle's axis passes through
(:func:`~needlect.synth.sweep.interface_truth`) and which ends lie in view: an end in view lies
at least :data:`IN_VIEW_PLANE_MM` inside the field of view and a slice thickness (or spacing,
the larger) and :data:`IN_VIEW_NORMAL_MM` inside the stack's first and last slice planes; an
end out of view lies at least :data:`OUT_OF_VIEW_MM` beyond the field of view's edge or as far
beyond the stack's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from needlect.synth.phantom import (
    Clutter,
    Ellipse2D,
    FloatArray,
    Needle,
    Sphere,
    body_clutter,
    gauge_diameter_mm,
)
from needlect.synth.render import RenderOptions
from needlect.synth.scan_geometry import ScanGeometry
from needlect.synth.solids import Rod, bone_rod, clip_rod, loop_points, stent_rods, wire_rods
from needlect.synth.sweep import BONE_NAMES, interface_truth

#: image size (pixels of 1 mm)
SIZE_PX = 192
#: the least gap (mm) between the needle's surface and any other metal's
METAL_GAP_MM = 2.0
#: an end in view lies this far (mm) inside the field of view's edge ...
IN_VIEW_PLANE_MM = 6.0
#: ... and this far plus a slice thickness (or spacing, the larger) inside the stack's outer
#: slice planes
IN_VIEW_NORMAL_MM = 1.5
#: an end out of view lies this far (mm) beyond the field of view's edge (or as far plus a
#: slice thickness beyond the stack's outer planes)
OUT_OF_VIEW_MM = 8.0
#: projection angles of the streak model (fewer than the default Nyquist number, for speed)
STREAK_VIEWS = 96
#: the least depth of a stack (mm along its normal)
MIN_STACK_MM = 24.0

_Z = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class RandomInterfacePhantom:
    """One random interface phantom: the scan, its needle and scene, how it is rendered, what
    was drawn (``params``) and the truth (module docstring)."""

    index: int
    seed: int
    geometry: ScanGeometry
    needle: Needle
    clutter: Clutter
    options: RenderOptions
    params: dict[str, object] = field(default_factory=dict)
    truth: dict[str, object] = field(default_factory=dict)

    @property
    def root_in_view(self) -> bool:
        return bool(self.truth["root_in_view"])

    @property
    def tip_in_view(self) -> bool:
        return bool(self.truth["tip_in_view"])

    @property
    def label(self) -> str:
        """What the phantom holds, in short (interfaces, metal, geometry)."""
        p = self.params
        parts = [f"T={p['thickness_mm']:.2f} Δ={p['spacing_mm']:.2f}"]
        if p["tilt_deg"]:
            parts.append(f"tilt {p['tilt_deg']:+.0f}°")
        parts.append(f"{p['diameter_mm']:.2f}mm")
        if p["rib"]:
            parts.append("rib")
        if p["tip_in_bone"]:
            parts.append("tip-in-bone")
        parts += [str(m) for m in p["metal"]]  # type: ignore[attr-defined]
        if p["streaks"]:
            parts.append("streaks")
        if p["root_out"] != "none":
            parts.append(f"root out of {p['root_out']}")
        return " ".join(parts)


def in_plane_margin_mm(geometry: ScanGeometry, point_mm: FloatArray) -> float:
    """How far ``point_mm`` lies inside the field of view's edge in its image plane (mm,
    negative outside): across the columns by x, down the rows by y over cos(tilt)."""
    fov_h, fov_w = geometry.fov_mm
    cx, cy = geometry.center_xy_mm
    u = abs(float(point_mm[0]) - cx)
    v = abs(float(point_mm[1]) - cy) / math.cos(math.radians(geometry.gantry_tilt_deg))
    return min(0.5 * fov_w - u, 0.5 * fov_h - v)


def normal_margin_mm(geometry: ScanGeometry, point_mm: FloatArray) -> float:
    """How far ``point_mm`` lies inside the stack's first and last slice planes along their
    normal (mm, negative outside)."""
    w = float((np.asarray(point_mm) - geometry.slice_centers_mm[0]) @ geometry.normal)
    return min(w, (geometry.n_slices - 1) * geometry.normal_spacing_mm - w)


def end_in_view(geometry: ScanGeometry, point_mm: FloatArray) -> bool:
    """Whether a needle's end at ``point_mm`` lies in view (module docstring)."""
    slab = max(geometry.slice_thickness_mm, geometry.spacing_mm)
    return (
        in_plane_margin_mm(geometry, point_mm) >= IN_VIEW_PLANE_MM
        and normal_margin_mm(geometry, point_mm) >= slab + IN_VIEW_NORMAL_MM
    )


def end_out_of_view(geometry: ScanGeometry, point_mm: FloatArray) -> bool:
    """Whether a needle's end at ``point_mm`` lies clearly out of view (module docstring)."""
    slab = max(geometry.slice_thickness_mm, geometry.spacing_mm)
    return in_plane_margin_mm(geometry, point_mm) <= -OUT_OF_VIEW_MM or normal_margin_mm(
        geometry, point_mm
    ) <= -(slab + OUT_OF_VIEW_MM)


def metal_gap_mm(rod: Rod, needle: Needle) -> float:
    """Closest approach of the rod's axis (sampled every 0.2 mm) to the needle's segment, less
    both radii."""
    s = np.linspace(0.0, 1.0, max(3, math.ceil(rod.length_mm / 0.2) + 1))
    a = rod.p0 + s[:, None] * (rod.p1 - rod.p0) - needle.root
    t = np.clip(a @ needle.direction, 0.0, needle.length_mm)
    d = float(np.linalg.norm(a - t[:, None] * needle.direction, axis=1).min())
    return d - rod.radius_mm - needle.radius_mm


def _unit(v: FloatArray) -> FloatArray:
    return np.asarray(v / float(np.linalg.norm(v)), dtype=np.float64)


def _across(e: FloatArray, rng: np.random.Generator, max_from_z_deg: float = 90.0) -> FloatArray:
    """A unit direction across ``e``: the one nearest z turned about ``e`` by up to
    ``max_from_z_deg``."""
    ref = _Z - float(_Z @ e) * e
    if float(np.linalg.norm(ref)) < 1e-6:
        ref = np.array([1.0, 0.0, 0.0]) - float(e[0]) * e
    ref = _unit(ref)
    turn = math.radians(float(rng.uniform(-max_from_z_deg, max_from_z_deg)))
    return _unit(math.cos(turn) * ref + math.sin(turn) * np.cross(e, ref))


def _inside(ellipse: Ellipse2D, point_mm: FloatArray, margin_mm: float = 0.0) -> bool:
    """Whether (x, y) of ``point_mm`` lies inside ``ellipse`` shrunk by ``margin_mm``."""
    a, b = ellipse.semi_axes_mm
    if min(a, b) <= margin_mm:
        return False
    shrunk = replace(ellipse, semi_axes_mm=(a - margin_mm, b - margin_mm))
    return bool(shrunk.inside(np.array([point_mm[0]]), np.array([point_mm[1]]))[0])


def _skin_y(skin: Ellipse2D, x_mm: float) -> float:
    """y of the body's top surface above ``x_mm``."""
    a, b = skin.semi_axes_mm
    u = min(abs(x_mm - skin.center_xy_mm[0]) / a, 1.0)
    return float(skin.center_xy_mm[1] - b * math.sqrt(1.0 - u * u))


def _bone_inside_body(
    tissue: Ellipse2D,
    centre: FloatArray,
    axis: FloatArray,
    radius: float,
    half_mm: float,
) -> float | None:
    """The longest half length (mm, up to ``half_mm``, at least 6) of a bone rod about
    ``centre`` along ``axis`` whose ends lie inside ``tissue`` by its radius; None if none."""
    h = half_mm
    while h >= 6.0:
        if all(_inside(tissue, centre + s * h * axis, radius) for s in (-1.0, 1.0)):
            return h
        h *= 0.8
    return None


class _Retry(Exception):
    """The draw does not fit: draw the pose again."""


def _pose(
    rng: np.random.Generator,
    skin: Ellipse2D,
    tissue: Ellipse2D,
    geometry: ScanGeometry,
    *,
    rib: bool,
    tip_in_bone: bool,
    root_out: str,
) -> tuple[Needle, list[Rod], dict[str, object]]:
    """A needle entering ``skin`` from the air and the bone it meets (module docstring)."""
    a, b = skin.semi_axes_mm
    cx, cy = skin.center_xy_mm
    phi = math.radians(float(rng.uniform(30.0, 150.0)))
    entry_xy = np.array([cx + a * math.cos(phi), cy - b * math.sin(phi)])
    normal_out = _unit(np.array([(entry_xy[0] - cx) / a**2, (entry_xy[1] - cy) / b**2]))
    alpha = math.radians(float(rng.uniform(15.0, 60.0)) * float(rng.choice([-1.0, 1.0])))
    ca, sa = math.cos(alpha), math.sin(alpha)
    d_xy = -np.array(
        [ca * normal_out[0] - sa * normal_out[1], sa * normal_out[0] + ca * normal_out[1]]
    )
    out_of_plane = float(rng.uniform(10.0, 25.0) if root_out == "stack" else rng.uniform(0, 15))
    beta = math.radians(out_of_plane * float(rng.choice([-1.0, 1.0])))
    e = np.array([math.cos(beta) * d_xy[0], math.cos(beta) * d_xy[1], math.sin(beta)])
    if e[1] < 0.25:
        raise _Retry  # it would not go down into the body
    entry = np.array([entry_xy[0], entry_xy[1], float(rng.uniform(-5.0, 5.0))])
    cos_in = abs(float(normal_out @ e[:2]))
    fat_along = (skin.semi_axes_mm[0] - tissue.semi_axes_mm[0]) / max(cos_in, 0.2)
    solids: list[Rod] = []
    drawn: dict[str, object] = {}
    # the tip in a vertebral body: entered `bone_s` before the tip
    bone_s = 0.0
    if tip_in_bone:
        radius = float(rng.uniform(9.0, 14.0))
        cortex = float(rng.uniform(1.0, 1.6))
        off = float(rng.uniform(-0.3, 0.3)) * radius
        h = math.sqrt(radius**2 - off**2)
        inside = float(rng.uniform(2.5, min(8.0, 2 * h - 2 * cortex - 3.0)))
        bone_s = cortex + inside
    rib_r = float(rng.uniform(3.5, 6.0)) if rib else 0.0
    rib_off = float(rng.uniform(-0.4, 0.4)) * rib_r
    rib_h = math.sqrt(rib_r**2 - rib_off**2)
    depth = fat_along + (2 * rib_h + 4.0 if rib else 0.0) + bone_s + float(rng.uniform(5.0, 30.0))
    depth = max(depth, 15.0)
    if depth > 60.0:
        raise _Retry
    tip = entry + depth * e
    if not _inside(tissue, tip, 3.0) or in_plane_margin_mm(geometry, tip) < 10.0:
        raise _Retry
    if tip_in_bone:
        axis = _across(e, rng)
        w = np.cross(e, axis)
        foot = tip + (h - bone_s) * e
        centre = foot + off * w
        half = _bone_inside_body(tissue, centre, axis, radius, float(rng.uniform(18.0, 30.0)))
        if half is None:
            raise _Retry
        solids.append(
            bone_rod(
                tuple(centre - half * axis),
                tuple(centre + half * axis),
                radius,
                cortex_mm=cortex,
                cortex_hu=float(rng.uniform(1200.0, 1700.0)),
                core_hu=float(rng.uniform(200.0, 350.0)),
                name="vertebral body",
            )
        )
        drawn.update(bone_radius_mm=radius, bone_cortex_mm=cortex, tip_inside_core_mm=inside)
    if rib:
        lo, hi = 0.5 * fat_along + rib_h, depth - bone_s - rib_h - 3.0
        if hi < lo:
            raise _Retry
        t_r = float(rng.uniform(lo, hi))
        axis = _across(e, rng)
        centre = entry + t_r * e + rib_off * np.cross(e, axis)
        half = _bone_inside_body(skin, centre, axis, 0.0, float(rng.uniform(20.0, 40.0)))
        if half is None:
            raise _Retry
        solids.append(
            bone_rod(
                tuple(centre - half * axis),
                tuple(centre + half * axis),
                rib_r,
                cortex_mm=float(rng.uniform(0.8, min(1.5, 0.5 * rib_r))),
                cortex_hu=float(rng.uniform(1100.0, 1700.0)),
                core_hu=float(rng.uniform(200.0, 400.0)),
                name="rib",
            )
        )
        drawn.update(rib_radius_mm=rib_r, rib_depth_mm=t_r)
    # the root: out in the air, in the field of view or beyond its edge
    if root_out == "fov":
        out = float(rng.uniform(2.0, 30.0))
        while in_plane_margin_mm(geometry, entry - out * e) > -OUT_OF_VIEW_MM:
            out += 2.0
    else:
        out = float(rng.uniform(8.0, 45.0))
        while out >= 8.0 and in_plane_margin_mm(geometry, entry - out * e) < IN_VIEW_PLANE_MM + 1:
            out -= 2.0
        if out < 8.0:
            raise _Retry
    gauge = int(rng.choice([20, 18, 18, 16]))
    needle = Needle(tuple(tip), tuple(entry - out * e), gauge_diameter_mm(gauge))
    drawn.update(
        {
            "depth_in_body_mm": depth,
            "out_in_air_mm": out,
            "skin_angle_deg": abs(math.degrees(alpha)),
            "out_of_plane_deg": math.degrees(beta),
        }
    )
    return needle, solids, drawn


def _stack(
    rng: np.random.Generator, geometry: ScanGeometry, needle: Needle, root_out: str
) -> ScanGeometry:
    """``geometry`` with a stack that covers ``needle`` (or cuts it before its root)."""
    nu = geometry.normal
    cos_t = math.cos(math.radians(geometry.gantry_tilt_deg))
    step = geometry.normal_spacing_mm
    slab = max(geometry.slice_thickness_mm, geometry.spacing_mm)
    w_tip, w_root = float(needle.tip @ nu), float(needle.root @ nu)
    pad = slab + IN_VIEW_NORMAL_MM
    if root_out == "stack":
        # the stack ends between tip and root: the tip inside, the root beyond by as much
        sign = 1.0 if w_root > w_tip else -1.0
        inner = w_tip + sign * (pad + float(rng.uniform(0.0, 2.0)))
        outer = w_root - sign * (slab + OUT_OF_VIEW_MM + float(rng.uniform(0.0, 2.0)))
        if sign * (outer - inner) < 0.5 * step:
            raise _Retry
        lo_w, hi_w = (
            (w_tip - 2 * pad - 10.0, outer) if sign > 0 else (outer, w_tip + 2 * pad + 10.0)
        )
    else:
        lo_w = min(w_tip, w_root) - pad - float(rng.uniform(0.0, 4.0))
        hi_w = max(w_tip, w_root) + pad + float(rng.uniform(0.0, 4.0))
        short = MIN_STACK_MM - (hi_w - lo_w)
        if short > 0:
            grow = float(rng.uniform(0.0, short))
            lo_w, hi_w = lo_w - grow, hi_w + short - grow
    n = max(2, math.ceil((hi_w - lo_w) / step) + 1)
    if root_out == "stack" and w_root > w_tip:
        z_start = (hi_w - (n - 1) * step) / cos_t  # the last plane where the cut is
    else:
        z_start = lo_w / cos_t
    # the image centre's plane offset: centre (cx, cy, z) lies at w = -cy sin(tilt) + z cos(tilt)
    cy = geometry.center_xy_mm[1]
    z_start += cy * math.sin(math.radians(geometry.gantry_tilt_deg)) / cos_t
    return replace(geometry, n_slices=n, z_start_mm=float(z_start))


def _metal(
    kind: str,
    rng: np.random.Generator,
    needle: Needle,
    skin: Ellipse2D,
    tissue: Ellipse2D,
    geometry: ScanGeometry,
    entry_t: float,
) -> tuple[Rod, ...]:
    """One piece of thin metal of ``kind`` beside ``needle`` (may touch it: checked after)."""
    e = needle.direction
    z_lo, z_hi = geometry.z_range_mm
    reach = 0.5 * geometry.fov_mm[0] * abs(math.tan(math.radians(geometry.gantry_tilt_deg)))
    z_lo, z_hi = z_lo - reach - 10.0, z_hi + reach + 10.0
    entry = needle.root + entry_t * e
    inside_len = needle.length_mm - entry_t
    a = skin.semi_axes_mm[0]
    cx = skin.center_xy_mm[0]
    if kind == "ECG lead":
        if rng.random() < 0.5:  # across the body on the skin, beside the needle in z
            dz = float(rng.uniform(3.0, 12.0)) * float(rng.choice([-1.0, 1.0]))
            xs = np.linspace(cx - 0.95 * a, cx + 0.95 * a, 121)
            pts = [
                [
                    float(x),
                    _skin_y(skin, float(x)) - 0.6,
                    float(entry[2] + dz + 2 * math.sin(x / 15)),
                ]
                for x in xs
            ]
        else:  # along z on the skin, beside the entry in x
            dx = float(rng.uniform(4.0, 25.0)) * float(rng.choice([-1.0, 1.0]))
            zs = np.linspace(z_lo, z_hi, 40)
            xx = [float(entry[0] + dx + 2.0 * math.sin(z / 20.0)) for z in zs]
            pts = [[x, _skin_y(skin, x) - 0.6, float(z)] for x, z in zip(xx, zs, strict=True)]
        return wire_rods(pts, 0.8, name="ECG lead")
    if kind == "cerclage wire":
        at = entry + float(rng.uniform(0.3, 1.0)) * inside_len * e
        side = _unit(np.array([-e[1], e[0], 0.0]))  # across the needle in the axial plane
        centre = at + float(rng.uniform(8.0, 20.0)) * float(rng.choice([-1.0, 1.0])) * side
        centre[2] += float(rng.uniform(-8.0, 8.0))
        semi = (float(rng.uniform(5.0, 12.0)), float(rng.uniform(3.0, 7.0)))
        return wire_rods(loop_points(tuple(centre), semi), 1.0, name="cerclage wire")
    if kind == "stent":
        radius = float(rng.uniform(4.0, 7.0))
        axis = _across(e, rng, 40.0)
        side = np.cross(e, axis)
        at = entry + float(rng.uniform(0.4, 1.0)) * inside_len * e
        gap = METAL_GAP_MM + needle.radius_mm + float(rng.uniform(0.5, 6.0))
        centre = at + (radius + gap) * float(rng.choice([-1.0, 1.0])) * side
        half = _bone_inside_body(tissue, centre, axis, radius, float(rng.uniform(15.0, 25.0)))
        if half is None:
            return ()
        return stent_rods(tuple(centre - half * axis), tuple(centre + half * axis), radius)
    if kind == "clip":
        at = entry + float(rng.uniform(0.05, 0.97)) * inside_len * e
        off = rng.standard_normal(3)
        off -= float(off @ e) * e
        off = _unit(off)
        d = rng.standard_normal(3)
        d -= float(d @ off) * off
        return (
            clip_rod(tuple(at + float(rng.uniform(3.0, 8.0)) * off), d, float(rng.uniform(5, 10))),
        )
    if kind == "implant":
        side = _unit(np.array([-e[1], e[0], 0.0]))
        p = needle.tip + float(rng.uniform(15.0, 35.0)) * float(rng.choice([-1.0, 1.0])) * side
        p[1] += float(rng.uniform(0.0, 15.0))
        return (
            Rod(
                (float(p[0]), float(p[1]), z_lo),
                (float(p[0]), float(p[1]), z_hi),
                3.0,
                name="implant",
            ),
        )
    raise ValueError(f"unknown metal {kind!r}")


#: the kinds of thin metal, and how often each is beside the needle
METAL_KINDS: tuple[tuple[str, float], ...] = (
    ("ECG lead", 0.35),
    ("cerclage wire", 0.25),
    ("stent", 0.25),
    ("clip", 0.35),
    ("implant", 0.2),
)


def random_interface_phantom(index: int, seed: int = 2024) -> RandomInterfacePhantom:
    """Random interface phantom ``index`` of the series for ``seed`` (module docstring)."""
    rng = np.random.default_rng([int(seed), int(index)])
    thickness = float(rng.choice([1.0, 1.25, 2.5, 3.0, 5.0]))
    spacing = thickness * float(rng.choice([0.5, 1.0, 1.0, 1.2, 1.5]))
    tilt = float(rng.uniform(-20.0, 20.0)) if rng.random() < 0.25 else 0.0
    base = ScanGeometry(
        rows=SIZE_PX,
        cols=SIZE_PX,
        pixel_mm=(1.0, 1.0),
        slice_thickness_mm=thickness,
        slice_spacing_mm=spacing,
        n_slices=2,
        gantry_tilt_deg=tilt,
    )
    rib = bool(rng.random() < 0.4)
    tip_in_bone = bool(rng.random() < 0.4)
    root_out = str(rng.choice(["none"] * 15 + ["fov"] * 3 + ["stack"] * 2))
    metal_kinds = [k for k, p in METAL_KINDS if rng.random() < p]
    for _attempt in range(500):
        half_w = float(rng.uniform(60.0, 85.0))
        half_h = float(rng.uniform(50.0, 65.0))
        fat = float(rng.uniform(6.0, 14.0))
        top = float(rng.uniform(-50.0, -30.0)) * math.cos(math.radians(tilt))
        centre = (float(rng.uniform(-10.0, 10.0)), top + half_h)
        specks = tuple(
            Sphere(
                (
                    float(rng.uniform(-50, 50)),
                    float(rng.uniform(centre[1] - 20, centre[1] + 40)),
                    float(rng.uniform(-8, 8)),
                ),
                float(rng.uniform(0.5, 2.0)),
            )
            for _ in range(int(rng.integers(0, 4)))
        )
        body = body_clutter(centre, half_w, half_h, fat_mm=fat, specks=specks)
        skin, tissue = body.shapes[0], body.shapes[1]
        assert isinstance(skin, Ellipse2D) and isinstance(tissue, Ellipse2D)
        try:
            needle, bones, drawn = _pose(
                rng, skin, tissue, base, rib=rib, tip_in_bone=tip_in_bone, root_out=root_out
            )
            geometry = _stack(rng, base, needle, root_out)
        except _Retry:
            continue
        scene = replace(body, solids=tuple(bones))
        truth = interface_truth(needle, scene)
        segments = truth["axis_segments"]
        assert isinstance(segments, list)
        names = [g["name"] for g in segments]
        if names[0] != "air" or names[-1] == "air":
            continue
        if tip_in_bone and names[-1] != "vertebral body core":
            continue
        if rib and "rib" not in names[1:-1]:
            continue
        entry_t = float(segments[0]["to_mm"])
        metal: list[Rod] = []
        placed: list[str] = []
        for kind in metal_kinds:
            for _ in range(30):
                rods = _metal(kind, rng, needle, skin, tissue, geometry, entry_t)
                if rods and min(metal_gap_mm(r, needle) for r in rods) >= METAL_GAP_MM:
                    metal += rods
                    placed.append(kind)
                    break
            if kind == "clip" and "clip" in placed:  # more clips beside the first
                for _ in range(int(rng.integers(0, 4))):
                    rods = _metal(kind, rng, needle, skin, tissue, geometry, entry_t)
                    if min(metal_gap_mm(r, needle) for r in rods) >= METAL_GAP_MM:
                        metal += rods
                        placed.append(kind)
        root_in = end_in_view(geometry, needle.root)
        tip_in = end_in_view(geometry, needle.tip)
        if not tip_in or root_in != (root_out == "none"):
            continue
        if root_out != "none" and not end_out_of_view(geometry, needle.root):
            continue
        break
    else:  # pragma: no cover - the draws above always fit within a few attempts
        raise RuntimeError(f"random interface phantom {index}: no pose fits")
    scene = replace(body, solids=tuple(bones) + tuple(metal))
    # no speck on the needle: a speck is metal beside it, as the rest
    clear = tuple(
        sp
        for sp in body.specks
        if metal_gap_mm(Rod(sp.center_mm, tuple(sp.center + 1e-3), sp.radius_mm), needle)
        >= METAL_GAP_MM
    )
    scene = replace(scene, specks=clear)
    streaks = bool(rng.random() < 0.3) or "implant" in placed
    options = RenderOptions(
        ssp=str(rng.choice(["gaussian", "triangle"])),  # type: ignore[arg-type]
        noise_hu=float(rng.uniform(10.0, 40.0)),
        clip=str(rng.choice(["12bit", "12bit", "extended"])),  # type: ignore[arg-type]
        streaks=streaks,
        streak_views=STREAK_VIEWS,
        seed=int(rng.integers(0, 2**31)),
    )
    params: dict[str, object] = {
        "thickness_mm": thickness,
        "spacing_mm": spacing,
        "tilt_deg": tilt,
        "n_slices": geometry.n_slices,
        "diameter_mm": needle.diameter_mm,
        "length_mm": needle.length_mm,
        "rib": rib,
        "tip_in_bone": tip_in_bone,
        "root_out": root_out,
        "metal": placed,
        "streaks": streaks,
        "ssp": options.ssp,
        "noise_hu": options.noise_hu,
        "clip": options.clip,
        "specks": len(clear),
        **drawn,
    }
    crossed = {str(g["name"]) for g in segments}
    truth = {
        **interface_truth(needle, scene),
        "root_in_view": root_in,
        "tip_in_view": tip_in,
        "metal_gap_mm": min((metal_gap_mm(r, needle) for r in metal), default=math.inf),
        "bones_crossed": sorted(BONE_NAMES & crossed),
    }
    return RandomInterfacePhantom(index, seed, geometry, needle, scene, options, params, truth)


def random_interface_phantoms(n: int, seed: int = 2024) -> list[RandomInterfacePhantom]:
    """Phantoms ``0 .. n-1`` of the series for ``seed``."""
    return [random_interface_phantom(i, seed) for i in range(int(n))]
