"""The draws of a random interface phantom (:mod:`needlect.synth.random_interfaces`), pure: the
needle's pose and the bone it meets (:func:`draw_pose`), the stack that covers it
(:func:`draw_stack`), a piece of thin metal beside it (:func:`draw_metal`), and where a point
lies relative to the view (:func:`end_in_view`, :func:`end_out_of_view`).  A draw that does not
fit raises :class:`Retry`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from needlect.synth.phantom import Ellipse2D, FloatArray, Needle, gauge_diameter_mm
from needlect.synth.scan_geometry import ScanGeometry
from needlect.synth.solids import Rod, bone_rod, clip_rod, loop_points, stent_rods, wire_rods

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
#: the least depth of a stack (mm along its normal)
MIN_STACK_MM = 24.0

_Z = np.array([0.0, 0.0, 1.0])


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


class Retry(Exception):
    """The draw does not fit: draw the pose again."""


@dataclass(frozen=True)
class _Approach:
    """Where and how a drawn needle enters the skin: the entry point, the unit direction
    root->tip, the skin's outward normal there (in the axial plane) and the angles drawn."""

    entry: FloatArray
    e: FloatArray
    normal_out: FloatArray
    alpha_rad: float  # off the skin's normal, in the axial plane
    beta_rad: float  # out of the axial plane


def _draw_approach(rng: np.random.Generator, skin: Ellipse2D, root_out: str) -> _Approach:
    """Draws where on the skin's upper half the needle enters, 15-60° off its normal, and how
    far out of the axial plane it leans (further where its root is to leave the stack)."""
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
        raise Retry  # it would not go down into the body
    entry = np.array([entry_xy[0], entry_xy[1], float(rng.uniform(-5.0, 5.0))])
    return _Approach(entry, e, normal_out, alpha, beta)


@dataclass(frozen=True)
class _Vertebra:
    """A vertebral body's drawn size, and where in it the tip ends."""

    radius_mm: float
    cortex_mm: float
    off_mm: float  # the needle's line off the rod's axis
    half_chord_mm: float  # half the chord the line cuts through the rod
    inside_mm: float  # the tip's depth inside the cancellous core


def _draw_vertebra(rng: np.random.Generator) -> _Vertebra:
    """Draws a vertebral body of 9-14 mm radius and the tip's depth, 2.5-8 mm, inside its
    core."""
    radius = float(rng.uniform(9.0, 14.0))
    cortex = float(rng.uniform(1.0, 1.6))
    off = float(rng.uniform(-0.3, 0.3)) * radius
    h = math.sqrt(radius**2 - off**2)
    inside = float(rng.uniform(2.5, min(8.0, 2 * h - 2 * cortex - 3.0)))
    return _Vertebra(radius, cortex, off, h, inside)


def _vertebral_body_rod(
    rng: np.random.Generator,
    vertebra: _Vertebra,
    tissue: Ellipse2D,
    tip: FloatArray,
    e: FloatArray,
) -> Rod:
    """Places the vertebral body across the needle so that its tip ends ``inside_mm`` in the
    core, its ends inside ``tissue``, and draws its cortex's and core's HU."""
    bone_s = vertebra.cortex_mm + vertebra.inside_mm
    axis = _across(e, rng)
    w = np.cross(e, axis)
    foot = tip + (vertebra.half_chord_mm - bone_s) * e
    centre = foot + vertebra.off_mm * w
    half = _bone_inside_body(
        tissue, centre, axis, vertebra.radius_mm, float(rng.uniform(18.0, 30.0))
    )
    if half is None:
        raise Retry
    return bone_rod(
        tuple(centre - half * axis),
        tuple(centre + half * axis),
        vertebra.radius_mm,
        cortex_mm=vertebra.cortex_mm,
        cortex_hu=float(rng.uniform(1200.0, 1700.0)),
        core_hu=float(rng.uniform(200.0, 350.0)),
        name="vertebral body",
    )


def _rib_rod(
    rng: np.random.Generator,
    skin: Ellipse2D,
    entry: FloatArray,
    e: FloatArray,
    lo_mm: float,
    hi_mm: float,
    radius_mm: float,
    off_mm: float,
) -> tuple[Rod, float]:
    """Places a rib of ``radius_mm`` across the needle, ``lo_mm``-``hi_mm`` along it from the
    entry and ``off_mm`` off its centre, its ends inside ``skin``; the rib and its depth."""
    t_r = float(rng.uniform(lo_mm, hi_mm))
    axis = _across(e, rng)
    centre = entry + t_r * e + off_mm * np.cross(e, axis)
    half = _bone_inside_body(skin, centre, axis, 0.0, float(rng.uniform(20.0, 40.0)))
    if half is None:
        raise Retry
    rod = bone_rod(
        tuple(centre - half * axis),
        tuple(centre + half * axis),
        radius_mm,
        cortex_mm=float(rng.uniform(0.8, min(1.5, 0.5 * radius_mm))),
        cortex_hu=float(rng.uniform(1100.0, 1700.0)),
        core_hu=float(rng.uniform(200.0, 400.0)),
        name="rib",
    )
    return rod, t_r


def _draw_out_in_air_mm(
    rng: np.random.Generator,
    geometry: ScanGeometry,
    entry: FloatArray,
    e: FloatArray,
    root_out: str,
) -> float:
    """Draws how far the root lies out in the air from the entry: beyond the field of view's
    edge for ``root_out == "fov"``, else 8-45 mm and inside the field of view."""
    if root_out == "fov":
        out = float(rng.uniform(2.0, 30.0))
        while in_plane_margin_mm(geometry, entry - out * e) > -OUT_OF_VIEW_MM:
            out += 2.0
        return out
    out = float(rng.uniform(8.0, 45.0))
    while out >= 8.0 and in_plane_margin_mm(geometry, entry - out * e) < IN_VIEW_PLANE_MM + 1:
        out -= 2.0
    if out < 8.0:
        raise Retry
    return out


def draw_pose(
    rng: np.random.Generator,
    skin: Ellipse2D,
    tissue: Ellipse2D,
    geometry: ScanGeometry,
    *,
    rib: bool,
    tip_in_bone: bool,
    root_out: str,
) -> tuple[Needle, list[Rod], dict[str, object]]:
    """Draws a needle entering ``skin`` from the air and the bone it meets (see
    :mod:`needlect.synth.random_interfaces`), with what was drawn; raises :class:`Retry` when
    the draw does not fit."""
    approach = _draw_approach(rng, skin, root_out)
    entry, e = approach.entry, approach.e
    cos_in = abs(float(approach.normal_out @ e[:2]))
    fat_along = (skin.semi_axes_mm[0] - tissue.semi_axes_mm[0]) / max(cos_in, 0.2)
    solids: list[Rod] = []
    drawn: dict[str, object] = {}
    # the tip in a vertebral body: entered `bone_s` before the tip
    vertebra = _draw_vertebra(rng) if tip_in_bone else None
    bone_s = 0.0 if vertebra is None else vertebra.cortex_mm + vertebra.inside_mm
    rib_r = float(rng.uniform(3.5, 6.0)) if rib else 0.0
    rib_off = float(rng.uniform(-0.4, 0.4)) * rib_r
    rib_h = math.sqrt(rib_r**2 - rib_off**2)
    depth = fat_along + (2 * rib_h + 4.0 if rib else 0.0) + bone_s + float(rng.uniform(5.0, 30.0))
    depth = max(depth, 15.0)
    if depth > 60.0:
        raise Retry
    tip = entry + depth * e
    if not _inside(tissue, tip, 3.0) or in_plane_margin_mm(geometry, tip) < 10.0:
        raise Retry
    if vertebra is not None:
        solids.append(_vertebral_body_rod(rng, vertebra, tissue, tip, e))
        drawn.update(
            bone_radius_mm=vertebra.radius_mm,
            bone_cortex_mm=vertebra.cortex_mm,
            tip_inside_core_mm=vertebra.inside_mm,
        )
    if rib:
        lo, hi = 0.5 * fat_along + rib_h, depth - bone_s - rib_h - 3.0
        if hi < lo:
            raise Retry
        rib_rod, t_r = _rib_rod(rng, skin, entry, e, lo, hi, rib_r, rib_off)
        solids.append(rib_rod)
        drawn.update(rib_radius_mm=rib_r, rib_depth_mm=t_r)
    # the root: out in the air, in the field of view or beyond its edge
    out = _draw_out_in_air_mm(rng, geometry, entry, e, root_out)
    gauge = int(rng.choice([20, 18, 18, 16]))
    needle = Needle(tuple(tip), tuple(entry - out * e), gauge_diameter_mm(gauge))
    drawn.update(
        {
            "depth_in_body_mm": depth,
            "out_in_air_mm": out,
            "skin_angle_deg": abs(math.degrees(approach.alpha_rad)),
            "out_of_plane_deg": math.degrees(approach.beta_rad),
        }
    )
    return needle, solids, drawn


def draw_stack(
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
            raise Retry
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


def draw_metal(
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
