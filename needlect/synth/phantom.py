"""Phantom geometry (pure): the needle, the clutter around it, and the scan that images them.

All coordinates are DICOM patient coordinates (LPS mm: +x patient left, +y posterior, +z
superior).  A supine patient's "up" is ``-y``.

Needle
    A finite straight cylinder from ``root_mm`` to ``tip_mm`` with flat caps, diameter from the
    gauge (:data:`GAUGE_DIAMETER_MM`), filled with :data:`METAL_HU`.  The default metal value is
    chosen so that, with the default render options (Gaussian SSP, 0.8 mm pixels, 0.35 mm kernel
    blur), a 1.27 mm (18 G) needle in soft tissue (40 HU), lying in the axial plane midway between
    two 5 mm slices, peaks near 2000 HU in each of them when its axis is centred on a pixel
    column (~1450 HU when it straddles two columns), while a 1 mm slice through its axis
    reaches ~14000 HU and is clipped at 3071 (in air the same needle peaks near 1000 HU); see
    ``tests/synth/test_synth_render.py::test_metal_hu_calibration``.  Real
    stainless steel is far denser than that; the value stands for what a scanner reconstructs.

Clutter
    Bright things that are not a needle: a body outline (fat shell around soft tissue), a spine
    (cortical ring, cancellous core, spinous process), ribs, the patient bed (a carbon-fibre
    sandwich below the body) - all prisms along z described by 2-D shapes in the (x, y) plane -
    plus optional small metal specks (spheres) that are compact, not long.

Interfaces
    Optional 3-D solids (:class:`~needlect.synth.solids.Rod`, in :mod:`needlect.synth.solids`:
    finite cylinders, a bone's with a cortex around its
    cancellous core) that a real needle meets: bone it crosses or ends in (:func:`bone_rod`), and
    thin metal beside it: wires (:func:`wire_rods`, a polyline of thin rods; :func:`loop_points`
    for a cerclage loop), a stent's mesh (:func:`stent_rods`) and clips (:func:`clip_rod`).
    They are rendered with the needle's exact partial-volume integration;
    :func:`axis_segments` lists what the needle's axis passes through, from root to tip (its
    part in air, in tissue, in bone), and :func:`entry_angle_deg` how steeply it meets the skin.

The scan that images them is a :class:`~needlect.synth.scan_geometry.ScanGeometry`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from needlect.io.study import bevel_face_mm

if TYPE_CHECKING:
    from needlect.synth.solids import Rod


FloatArray = NDArray[np.float64]
Vec3 = tuple[float, float, float]

#: Nominal outer diameter (mm) of hypodermic/biopsy needles by Birmingham gauge.
GAUGE_DIAMETER_MM: dict[int, float] = {
    14: 2.108,
    15: 1.829,
    16: 1.651,
    17: 1.473,
    18: 1.270,
    19: 1.067,
    20: 0.908,
    21: 0.819,
    22: 0.718,
    23: 0.642,
    25: 0.515,
}

#: Default needle HU (see the module docstring for how it was chosen).
METAL_HU = 20000.0

#: HU of air (outside the body).
AIR_HU = -1000.0


def vec3(v: object, name: str) -> Vec3:
    arr = np.asarray(v, dtype=np.float64).reshape(-1)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be three finite numbers (LPS mm), got {v!r}")
    return (float(arr[0]), float(arr[1]), float(arr[2]))


def gauge_diameter_mm(gauge: int) -> float:
    """Outer diameter of a needle of the given gauge (e.g. 18 -> 1.27 mm)."""
    try:
        return GAUGE_DIAMETER_MM[int(gauge)]
    except KeyError:
        known = ", ".join(str(g) for g in sorted(GAUGE_DIAMETER_MM))
        raise ValueError(f"unknown needle gauge {gauge!r}; known gauges: {known}") from None


@dataclass(frozen=True)
class Needle:
    """A straight metal needle: a finite cylinder from ``root_mm`` to ``tip_mm`` (LPS mm).

    Its tip end is cut square (``bevel_deg`` 90) or bevelled: a plane face at ``bevel_deg`` to
    the axis through the needle's point, which lies on its surface at ``tip_mm``'s place along
    the axis, on the side ``bevel_side`` (a direction across the axis; None: the one of
    :func:`bevel_side_default`).  The face runs back ``diameter / tan(bevel_deg)`` along the
    axis to the opposite side (2.7 mm for an 18 G needle at 25°).  ``tip_mm`` is the point's
    place on the axis: the needle's deepest reach.
    """

    tip_mm: Vec3
    root_mm: Vec3
    diameter_mm: float = GAUGE_DIAMETER_MM[18]
    hu: float = METAL_HU
    bevel_deg: float = 90.0
    bevel_side: Vec3 | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "tip_mm", vec3(self.tip_mm, "tip_mm"))
        object.__setattr__(self, "root_mm", vec3(self.root_mm, "root_mm"))
        if not (np.isfinite(self.diameter_mm) and self.diameter_mm > 0):
            raise ValueError(f"needle diameter_mm must be positive, got {self.diameter_mm!r}")
        if self.length_mm <= 0:
            raise ValueError("needle tip_mm and root_mm coincide")
        if not (np.isfinite(self.bevel_deg) and 5.0 <= self.bevel_deg <= 90.0):
            raise ValueError(f"needle bevel_deg must be within 5..90, got {self.bevel_deg!r}")
        if self.bevel_side is not None:
            side = np.asarray(vec3(self.bevel_side, "bevel_side"))
            across = side - float(side @ self.direction) * self.direction
            if float(np.linalg.norm(across)) < 1e-6:
                raise ValueError("needle bevel_side must not be along the needle")

    @property
    def bevel_length_mm(self) -> float:
        """How far back along the axis the bevel's face reaches (0 for a square end)."""
        return bevel_face_mm(self.diameter_mm, self.bevel_deg)

    @property
    def point_side(self) -> FloatArray:
        """The unit direction across the axis from the axis to the bevel's point."""
        e = self.direction
        side = (
            np.asarray(self.bevel_side, dtype=np.float64)
            if self.bevel_side is not None
            else bevel_side_default(e)
        )
        across = side - float(side @ e) * e
        return across / float(np.linalg.norm(across))

    @classmethod
    def from_gauge(
        cls, tip_mm: object, root_mm: object, gauge: int = 18, hu: float = METAL_HU
    ) -> Needle:
        """A needle whose diameter comes from its gauge."""
        return cls(
            tip_mm=vec3(tip_mm, "tip_mm"),
            root_mm=vec3(root_mm, "root_mm"),
            diameter_mm=gauge_diameter_mm(gauge),
            hu=hu,
        )

    @classmethod
    def from_tip_direction(
        cls,
        tip_mm: object,
        direction: object,
        length_mm: float,
        diameter_mm: float = GAUGE_DIAMETER_MM[18],
        hu: float = METAL_HU,
    ) -> Needle:
        """A needle with its tip at ``tip_mm`` pointing along ``direction`` (root -> tip)."""
        d = np.asarray(vec3(direction, "direction"))
        d = d / np.linalg.norm(d)
        tip = np.asarray(vec3(tip_mm, "tip_mm"))
        root = tip - float(length_mm) * d
        return cls(vec3(tip, "tip_mm"), vec3(root, "root_mm"), diameter_mm, hu)

    @property
    def tip(self) -> FloatArray:
        return np.asarray(self.tip_mm, dtype=np.float64)

    @property
    def root(self) -> FloatArray:
        return np.asarray(self.root_mm, dtype=np.float64)

    @property
    def length_mm(self) -> float:
        return float(np.linalg.norm(self.tip - self.root))

    @property
    def radius_mm(self) -> float:
        return 0.5 * float(self.diameter_mm)

    @property
    def direction(self) -> FloatArray:
        """Unit vector root -> tip."""
        return (self.tip - self.root) / self.length_mm

    @property
    def midpoint_mm(self) -> FloatArray:
        """The point of the axis midway between root and tip."""
        return 0.5 * (self.tip + self.root)

    @property
    def volume_mm3(self) -> float:
        """The cylinder's, less the half of its last ``bevel_length_mm`` that the face cuts off."""
        return float(np.pi * self.radius_mm**2 * (self.length_mm - 0.5 * self.bevel_length_mm))


def bevel_side_default(direction: FloatArray) -> FloatArray:
    """The side of a bevel's point where none is given: across the needle, towards +x_CT (or
    +z_CT for a needle along x)."""
    e = np.asarray(direction, dtype=np.float64)
    ref = np.array([1.0, 0.0, 0.0]) if abs(float(e[0])) < 0.9 else np.array([0.0, 0.0, 1.0])
    across = ref - float(ref @ e) * e
    return across / float(np.linalg.norm(across))


@dataclass(frozen=True)
class Sphere:
    """A small sphere (e.g. a metal speck, a surgical clip) of uniform HU."""

    center_mm: Vec3
    radius_mm: float
    hu: float = METAL_HU

    def __post_init__(self) -> None:
        object.__setattr__(self, "center_mm", vec3(self.center_mm, "center_mm"))
        if not (np.isfinite(self.radius_mm) and self.radius_mm > 0):
            raise ValueError(f"sphere radius_mm must be positive, got {self.radius_mm!r}")

    @property
    def center(self) -> FloatArray:
        return np.asarray(self.center_mm, dtype=np.float64)


@dataclass(frozen=True)
class Ellipse2D:
    """A filled ellipse in the (x, y) plane, extruded along z (a prism)."""

    center_xy_mm: tuple[float, float]
    semi_axes_mm: tuple[float, float]
    hu: float
    angle_deg: float = 0.0
    name: str = ""

    def inside(self, x: FloatArray, y: FloatArray) -> NDArray[np.bool_]:
        a, b = self.semi_axes_mm
        ang = np.radians(self.angle_deg)
        dx, dy = x - self.center_xy_mm[0], y - self.center_xy_mm[1]
        u = dx * np.cos(ang) + dy * np.sin(ang)
        v = -dx * np.sin(ang) + dy * np.cos(ang)
        return np.asarray((u / a) ** 2 + (v / b) ** 2 <= 1.0)


@dataclass(frozen=True)
class Rect2D:
    """An axis-aligned filled rectangle in the (x, y) plane, extruded along z."""

    x_range_mm: tuple[float, float]
    y_range_mm: tuple[float, float]
    hu: float
    name: str = ""

    def inside(self, x: FloatArray, y: FloatArray) -> NDArray[np.bool_]:
        (x0, x1), (y0, y1) = self.x_range_mm, self.y_range_mm
        return np.asarray((x >= x0) & (x <= x1) & (y >= y0) & (y <= y1))


Shape2D = Ellipse2D | Rect2D


@dataclass(frozen=True)
class Clutter:
    """Everything in the scan that is not a needle.

    ``shapes`` are painted in order over ``background_hu`` (later shapes cover earlier ones);
    ``specks`` are small 3-D spheres rendered with the same exact partial-volume integration as
    the needle.
    """

    shapes: tuple[Shape2D, ...] = ()
    specks: tuple[Sphere, ...] = ()
    background_hu: float = AIR_HU
    body_top_y_mm: float | None = None
    #: 3-D solids painted over the shapes and specks, in order (bone, wires, stents, clips)
    solids: tuple[Rod, ...] = ()

    def hu_at(self, x: FloatArray, y: FloatArray) -> FloatArray:
        """HU of the z-invariant clutter at LPS ``(x, y)`` (point samples)."""
        out = np.full(np.broadcast(x, y).shape, self.background_hu, dtype=np.float64)
        for shape in self.shapes:
            out[shape.inside(x, y)] = shape.hu
        return out

    def material_at(self, points_mm: FloatArray) -> tuple[FloatArray, list[str]]:
        """HU and the name of what lies at each of ``points_mm`` (``(N, 3)``, LPS mm): shapes,
        then specks, then solids (and their cores), later ones covering earlier ones, as
        rendered; ``"air"`` (or ``"background"``) where nothing is."""
        pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
        hu = np.full(pts.shape[0], self.background_hu, dtype=np.float64)
        idx = np.full(pts.shape[0], -1, dtype=np.int64)
        names: list[str] = ["air" if self.background_hu <= AIR_HU else "background"]
        for shape in self.shapes:
            inside = shape.inside(pts[:, 0], pts[:, 1])
            names.append(shape.name or type(shape).__name__)
            hu[inside], idx[inside] = shape.hu, len(names) - 2
        for sp in self.specks:
            inside = np.sum((pts - sp.center) ** 2, axis=1) <= sp.radius_mm**2
            names.append("speck")
            hu[inside], idx[inside] = sp.hu, len(names) - 2
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        for rod in self.solids:
            r_lo = np.minimum(rod.p0, rod.p1) - rod.radius_mm
            r_hi = np.maximum(rod.p0, rod.p1) + rod.radius_mm
            if np.any(r_lo > hi) or np.any(r_hi < lo):
                continue  # nowhere near the points
            for part in (rod, rod.core()):
                if part is None:
                    continue
                inside = part.contains(pts)
                names.append(part.name or "rod")
                hu[inside], idx[inside] = part.hu, len(names) - 2
        return hu, [names[i + 1] for i in idx]


EMPTY_CLUTTER = Clutter()


def body_clutter(
    center_xy_mm: tuple[float, float] = (0.0, 0.0),
    half_width_mm: float = 150.0,
    half_height_mm: float = 105.0,
    *,
    fat_mm: float = 15.0,
    bone: bool = True,
    bed: bool = True,
    specks: tuple[Sphere, ...] = (),
) -> Clutter:
    """A supine torso: fat shell (-100 HU) around soft tissue (40 HU), a liver-like organ
    (60 HU), spine (cortical ring 1300 HU around a 300 HU core, spinous process 1000 HU), four
    ribs (1100 HU) and the bed (a 3 mm carbon skin of 500 HU around -900 HU foam) below.

    The body's top surface (smallest y) is recorded in ``body_top_y_mm``.
    """
    cx, cy = center_xy_mm
    a, b = float(half_width_mm), float(half_height_mm)
    if not (fat_mm >= 0 and min(a, b) > fat_mm + 12.0):
        raise ValueError(
            f"the body's half width and height ({a:.1f}, {b:.1f} mm) must exceed its fat "
            f"layer ({fat_mm:.1f} mm) by more than 12 mm"
        )
    shapes: list[Shape2D] = [
        Ellipse2D((cx, cy), (a, b), -100.0, name="fat"),
        Ellipse2D((cx, cy), (a - fat_mm, b - fat_mm), 40.0, name="soft tissue"),
        Ellipse2D((cx - 0.3 * a, cy - 0.05 * b), (0.35 * a, 0.45 * b), 60.0, 20.0, "liver"),
    ]
    if bone:
        sx, sy = cx, cy + 0.55 * b
        rv = 0.12 * b + 6.0
        shapes += [
            Ellipse2D((sx, sy), (rv, 0.85 * rv), 1300.0, name="vertebral cortex"),
            Ellipse2D((sx, sy), (rv - 2.5, 0.85 * rv - 2.5), 300.0, name="vertebral core"),
            Ellipse2D((sx, sy + 0.85 * rv + 8.0), (4.0, 9.0), 1000.0, name="spinous process"),
        ]
        ra, rb = a - fat_mm - 9.0, b - fat_mm - 9.0
        for phi_deg in (25.0, 155.0, -35.0, -145.0):
            # ribs just inside the fat: two posterior-lateral, two anterior-lateral
            phi = np.radians(phi_deg)
            rx, ry = cx + ra * np.cos(phi), cy + rb * np.sin(phi)
            shapes.append(
                Ellipse2D((float(rx), float(ry)), (8.0, 4.5), 1100.0, phi_deg + 90.0, "rib")
            )
    if bed:
        top = cy + b + 1.0
        shapes += [
            Rect2D((cx - 1.4 * a, cx + 1.4 * a), (top, top + 20.0), 500.0, "bed skin"),
            Rect2D((cx - 1.4 * a + 3, cx + 1.4 * a - 3), (top + 3.0, top + 17.0), -900.0, "bed"),
        ]
    return Clutter(tuple(shapes), tuple(specks), AIR_HU, body_top_y_mm=cy - b)


@dataclass(frozen=True)
class AxisSegment:
    """A run of one material along a needle's axis: from ``from_mm`` to ``to_mm`` (distance
    from the root)."""

    from_mm: float
    to_mm: float
    name: str
    hu: float

    @property
    def length_mm(self) -> float:
        return self.to_mm - self.from_mm


def axis_segments(needle: Needle, clutter: Clutter, step_mm: float = 0.05) -> list[AxisSegment]:
    """What the needle's axis passes through from root to tip, in runs of one material: point
    samples every ``step_mm`` find the changes, bisection places each to 1e-6 mm (a layer
    thinner than ``step_mm`` may be missed)."""
    n = max(2, math.ceil(needle.length_mm / step_mm) + 1)
    t = np.linspace(0.0, needle.length_mm, n)
    root, e = needle.root, needle.direction
    box_lo, box_hi = np.minimum(root, needle.tip), np.maximum(root, needle.tip)
    near = tuple(
        r
        for r in clutter.solids
        if np.all(np.minimum(r.p0, r.p1) - r.radius_mm <= box_hi)
        and np.all(np.maximum(r.p0, r.p1) + r.radius_mm >= box_lo)
    )
    clutter = replace(clutter, solids=near)  # the solids the axis may meet

    def at(ts: FloatArray) -> tuple[FloatArray, list[str]]:
        return clutter.material_at(root[None, :] + ts[:, None] * e[None, :])

    hu, names = at(t)
    bounds = [0.0]
    kinds = [(names[0], float(hu[0]))]
    for i in range(1, n):
        if names[i] == names[i - 1] and hu[i] == hu[i - 1]:
            continue
        lo, hi = float(t[i - 1]), float(t[i])
        while hi - lo > 1e-6:
            m = 0.5 * (lo + hi)
            h, nm = at(np.array([m]))
            if nm[0] == names[i - 1] and h[0] == hu[i - 1]:
                lo = m
            else:
                hi = m
        bounds.append(0.5 * (lo + hi))
        kinds.append((names[i], float(hu[i])))
    bounds.append(needle.length_mm)
    return [AxisSegment(bounds[j], bounds[j + 1], name, h) for j, (name, h) in enumerate(kinds)]


def entry_angle_deg(needle: Needle, skin: Ellipse2D) -> tuple[FloatArray, float] | None:
    """Where the needle's axis first enters the elliptical outline ``skin`` going from root to
    tip (LPS mm), and the angle (deg) between the axis and the outline's normal there (0: it
    meets the skin square on); None if it never enters."""
    root, e = needle.root, needle.direction
    a, b = skin.semi_axes_mm
    ang = math.radians(skin.angle_deg)
    ca, sa = math.cos(ang), math.sin(ang)
    cx, cy = skin.center_xy_mm

    def local(px: float, py: float) -> tuple[float, float]:
        dx, dy = px - cx, py - cy
        return dx * ca + dy * sa, -dx * sa + dy * ca

    u0, v0 = local(float(root[0]), float(root[1]))
    du, dv = e[0] * ca + e[1] * sa, -e[0] * sa + e[1] * ca
    qa = (du / a) ** 2 + (dv / b) ** 2
    qb = 2.0 * (u0 * du / a**2 + v0 * dv / b**2)
    qc = (u0 / a) ** 2 + (v0 / b) ** 2 - 1.0
    if qc <= 0.0:
        return None  # the root is already inside
    disc = qb * qb - 4.0 * qa * qc
    if qa < 1e-15 or disc < 0.0:
        return None
    t = (-qb - math.sqrt(disc)) / (2.0 * qa)
    if not 0.0 <= t <= needle.length_mm:
        return None
    p = root + t * e
    gu, gv = 2.0 * (u0 + t * du) / a**2, 2.0 * (v0 + t * dv) / b**2
    normal = np.array([gu * ca - gv * sa, gu * sa + gv * ca, 0.0])
    normal /= float(np.linalg.norm(normal))
    cos = min(1.0, abs(float(normal @ e)))
    return p, math.degrees(math.acos(cos))
