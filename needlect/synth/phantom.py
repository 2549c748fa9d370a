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
    ``tests/test_synth_render.py::test_metal_hu_calibration``.  Real
    stainless steel is far denser than that; the value stands for what a scanner reconstructs.

Clutter
    Bright things that are not a needle: a body outline (fat shell around soft tissue), a spine
    (cortical ring, cancellous core, spinous process), ribs, the patient bed (a carbon-fibre
    sandwich below the body) - all prisms along z described by 2-D shapes in the (x, y) plane -
    plus optional small metal specks (spheres) that are compact, not long.

Interfaces
    Optional 3-D solids (:class:`Rod`: finite cylinders, a bone's with a cortex around its
    cancellous core) that a real needle meets: bone it crosses or ends in (:func:`bone_rod`), and
    thin metal beside it: wires (:func:`wire_rods`, a polyline of thin rods; :func:`loop_points`
    for a cerclage loop), a stent's mesh (:func:`stent_rods`) and clips (:func:`clip_rod`).
    They are rendered with the needle's exact partial-volume integration;
    :func:`axis_segments` lists what the needle's axis passes through, from root to tip (its
    part in air, in tissue, in bone), and :func:`entry_angle_deg` how steeply it meets the skin.

Scan geometry
    :class:`ScanGeometry` builds the slice planes of an axial or gantry-tilted stack.  The table
    moves along +z by ``slice_spacing_mm`` per slice; with a gantry tilt ``tau`` the image plane
    is rotated about the x axis: ``row_axis = (0, cos tau, sin tau)``, ``col_axis = (1, 0, 0)``,
    so the stack is sheared (positions step along z, the plane normal is
    ``(0, -sin tau, cos tau)``), and the distance between planes along their normal is
    ``slice_spacing_mm * cos tau``.  A positive tilt makes the slice step lean along +row_axis,
    which is also the sign the DICOM writer puts in GantryDetectorTilt.  Slice thickness (the
    SSP's FWHM along the normal) is independent of the spacing, so overlapping (spacing <
    thickness) and gapped (spacing > thickness) stacks exist.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from needlect.io.study import bevel_face_mm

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


def _vec3(v: object, name: str) -> Vec3:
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
        object.__setattr__(self, "tip_mm", _vec3(self.tip_mm, "tip_mm"))
        object.__setattr__(self, "root_mm", _vec3(self.root_mm, "root_mm"))
        if not (np.isfinite(self.diameter_mm) and self.diameter_mm > 0):
            raise ValueError(f"needle diameter_mm must be positive, got {self.diameter_mm!r}")
        if self.length_mm <= 0:
            raise ValueError("needle tip_mm and root_mm coincide")
        if not (np.isfinite(self.bevel_deg) and 5.0 <= self.bevel_deg <= 90.0):
            raise ValueError(f"needle bevel_deg must be within 5..90, got {self.bevel_deg!r}")
        if self.bevel_side is not None:
            side = np.asarray(_vec3(self.bevel_side, "bevel_side"))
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
            tip_mm=_vec3(tip_mm, "tip_mm"),
            root_mm=_vec3(root_mm, "root_mm"),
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
        d = np.asarray(_vec3(direction, "direction"))
        d = d / np.linalg.norm(d)
        tip = np.asarray(_vec3(tip_mm, "tip_mm"))
        root = tip - float(length_mm) * d
        return cls(_vec3(tip, "tip_mm"), _vec3(root, "root_mm"), diameter_mm, hu)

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
        object.__setattr__(self, "center_mm", _vec3(self.center_mm, "center_mm"))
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

#: HU of cortical bone (the shell of the bone rods) and of cancellous bone (their core).
CORTICAL_HU = 1500.0
CANCELLOUS_HU = 300.0


@dataclass(frozen=True)
class Rod:
    """A finite straight cylinder from ``p0_mm`` to ``p1_mm`` (LPS mm, flat caps) of ``hu``.

    With ``core_hu`` it is a bone: a shell ``wall_mm`` thick (the cortex, ``hu``) around a core
    (``core_hu``) whose ends are closed by the shell too.  ``metal`` rods are the ones the
    streak model projects beside the needle (wires, stents, clips, implants).
    """

    p0_mm: Vec3
    p1_mm: Vec3
    radius_mm: float
    hu: float = METAL_HU
    core_hu: float | None = None
    wall_mm: float = 0.0
    name: str = ""
    metal: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "p0_mm", _vec3(self.p0_mm, "p0_mm"))
        object.__setattr__(self, "p1_mm", _vec3(self.p1_mm, "p1_mm"))
        if not (np.isfinite(self.radius_mm) and self.radius_mm > 0):
            raise ValueError(f"rod radius_mm must be positive, got {self.radius_mm!r}")
        if self.length_mm <= 0:
            raise ValueError("rod p0_mm and p1_mm coincide")
        if self.core_hu is not None and not (
            0 < self.wall_mm < self.radius_mm and 2 * self.wall_mm < self.length_mm
        ):
            raise ValueError(
                f"rod wall_mm {self.wall_mm!r} must be positive and leave a core inside "
                f"radius {self.radius_mm!r} and length {self.length_mm!r}"
            )

    @property
    def p0(self) -> FloatArray:
        return np.asarray(self.p0_mm, dtype=np.float64)

    @property
    def p1(self) -> FloatArray:
        return np.asarray(self.p1_mm, dtype=np.float64)

    @property
    def length_mm(self) -> float:
        return float(np.linalg.norm(self.p1 - self.p0))

    @property
    def direction(self) -> FloatArray:
        return (self.p1 - self.p0) / self.length_mm

    def core(self) -> Rod | None:
        """The core as a rod of its own (None for a uniform rod)."""
        if self.core_hu is None:
            return None
        e = self.direction
        return Rod(
            tuple(self.p0 + self.wall_mm * e),
            tuple(self.p1 - self.wall_mm * e),
            self.radius_mm - self.wall_mm,
            self.core_hu,
            name=f"{self.name} core" if self.name else "core",
            metal=False,
        )

    def contains(self, points_mm: FloatArray) -> NDArray[np.bool_]:
        """Whether each of ``points_mm`` (``(N, 3)``) lies inside the cylinder."""
        w = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3) - self.p0
        t = w @ self.direction
        perp = w - t[:, None] * self.direction[None, :]
        r2 = np.einsum("ij,ij->i", perp, perp)
        return np.asarray((t >= 0.0) & (t <= self.length_mm) & (r2 <= self.radius_mm**2))


def bone_rod(
    p0_mm: object,
    p1_mm: object,
    radius_mm: float,
    *,
    cortex_mm: float = 1.2,
    cortex_hu: float = CORTICAL_HU,
    core_hu: float = CANCELLOUS_HU,
    name: str = "bone",
) -> Rod:
    """A bone (a rib, a vertebral body) as a rod: cortex around cancellous bone."""
    return Rod(
        _vec3(p0_mm, "p0_mm"),
        _vec3(p1_mm, "p1_mm"),
        float(radius_mm),
        float(cortex_hu),
        core_hu=float(core_hu),
        wall_mm=float(cortex_mm),
        name=name,
        metal=False,
    )


def wire_rods(
    points_mm: object, diameter_mm: float, *, hu: float = METAL_HU, name: str = "wire"
) -> tuple[Rod, ...]:
    """A thin wire through ``points_mm`` (``(N, 3)``, N >= 2) as a polyline of rods."""
    pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    if pts.shape[0] < 2:
        raise ValueError("a wire needs at least two points")
    r = 0.5 * float(diameter_mm)
    return tuple(
        Rod(_vec3(a, "p0_mm"), _vec3(b, "p1_mm"), r, hu, name=name)
        for a, b in itertools.pairwise(pts)
        if float(np.linalg.norm(b - a)) > 1e-9
    )


def loop_points(center_mm: object, semi_axes_mm: tuple[float, float], n: int = 48) -> FloatArray:
    """``(n + 1, 3)`` points of a closed elliptical loop in the axial plane (a cerclage wire)."""
    c = np.asarray(_vec3(center_mm, "center_mm"))
    phi = np.linspace(0.0, 2.0 * np.pi, int(n) + 1)
    a, b = semi_axes_mm
    return np.stack(
        [c[0] + a * np.cos(phi), c[1] + b * np.sin(phi), np.full_like(phi, c[2])], axis=1
    )


def stent_rods(
    p0_mm: object,
    p1_mm: object,
    radius_mm: float,
    *,
    cells_around: int = 8,
    cell_length_mm: float = 8.0,
    strut_mm: float = 0.4,
    hu: float = METAL_HU,
    name: str = "stent",
) -> tuple[Rod, ...]:
    """A stent's mesh: diamond cells of straight struts (``strut_mm`` thick) on the cylinder
    of ``radius_mm`` from ``p0_mm`` to ``p1_mm``, ``cells_around`` of them around."""
    p0 = np.asarray(_vec3(p0_mm, "p0_mm"))
    p1 = np.asarray(_vec3(p1_mm, "p1_mm"))
    e = (p1 - p0) / float(np.linalg.norm(p1 - p0))
    u = bevel_side_default(e)
    v = np.cross(e, u)
    n_rings = max(1, round(float(np.linalg.norm(p1 - p0)) / cell_length_mm))
    m = int(cells_around)

    def node(i: float, j: float) -> FloatArray:
        phi = 2.0 * np.pi * i / m
        along = j / (2.0 * n_rings) * float(np.linalg.norm(p1 - p0))
        return p0 + along * e + radius_mm * (np.cos(phi) * u + np.sin(phi) * v)

    rods: list[Rod] = []
    for j in range(2 * n_rings):
        shift = 0.5 * (j % 2)
        for i in range(m):
            a = node(i + shift, j)
            for di in (-0.5, 0.5):  # the zig and the zag of the diamond
                b = node(i + shift + di, j + 1)
                rods.append(Rod(_vec3(a, "p0"), _vec3(b, "p1"), 0.5 * strut_mm, hu, name=name))
    return tuple(rods)


def clip_rod(
    center_mm: object,
    direction: object,
    length_mm: float = 7.0,
    diameter_mm: float = 0.8,
    *,
    hu: float = METAL_HU,
    name: str = "clip",
) -> Rod:
    """A surgical clip: a small elongated piece of metal centred on ``center_mm``."""
    c = np.asarray(_vec3(center_mm, "center_mm"))
    d = np.asarray(_vec3(direction, "direction"))
    d = d / float(np.linalg.norm(d))
    half = 0.5 * float(length_mm) * d
    return Rod(_vec3(c - half, "p0"), _vec3(c + half, "p1"), 0.5 * diameter_mm, hu, name=name)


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
            f"body half width/height ({a}, {b}) mm must exceed the fat layer ({fat_mm} mm) "
            "by more than 12 mm"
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
class ScanGeometry:
    """An axial or gantry-tilted slice stack (see the module docstring for the frame).

    Attributes
    ----------
    rows, cols:
        image size in pixels.
    pixel_mm:
        ``(row_spacing, col_spacing)`` in mm (DICOM PixelSpacing order).
    slice_thickness_mm:
        nominal thickness: the FWHM of the slice sensitivity profile along the plane normal.
    slice_spacing_mm:
        table increment along +z between consecutive slices (defaults to the thickness).
    n_slices:
        number of slices.
    z_start_mm:
        z of the first slice's image centre.
    gantry_tilt_deg:
        rotation of the image plane about the x axis (0 for an axial stack).
    center_xy_mm:
        LPS (x, y) of the image centre (the isocentre).
    """

    rows: int = 512
    cols: int = 512
    pixel_mm: tuple[float, float] = (0.8, 0.8)
    slice_thickness_mm: float = 2.5
    slice_spacing_mm: float | None = None
    n_slices: int = 16
    z_start_mm: float = 0.0
    gantry_tilt_deg: float = 0.0
    center_xy_mm: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        px = np.broadcast_to(np.asarray(self.pixel_mm, dtype=np.float64), (2,))
        object.__setattr__(self, "pixel_mm", (float(px[0]), float(px[1])))
        if self.slice_spacing_mm is None:
            object.__setattr__(self, "slice_spacing_mm", float(self.slice_thickness_mm))
        checks: list[tuple[bool, str]] = [
            (int(self.rows) >= 1 and int(self.cols) >= 1, f"rows/cols {self.rows}x{self.cols}"),
            (bool(np.all(px > 0)) and bool(np.all(np.isfinite(px))), f"pixel_mm {self.pixel_mm}"),
            (self.slice_thickness_mm > 0, f"slice_thickness_mm {self.slice_thickness_mm}"),
            (self.spacing_mm > 0, f"slice_spacing_mm {self.slice_spacing_mm}"),
            (int(self.n_slices) >= 1, f"n_slices {self.n_slices}"),
            (abs(self.gantry_tilt_deg) < 45.0, f"gantry_tilt_deg {self.gantry_tilt_deg}"),
        ]
        for ok, what in checks:
            if not ok:
                raise ValueError(f"invalid scan geometry: {what}")

    @property
    def spacing_mm(self) -> float:
        """Table increment along z between slices (never None after construction)."""
        return float(self.slice_spacing_mm or self.slice_thickness_mm)

    @property
    def normal_spacing_mm(self) -> float:
        """Distance between neighbouring slice planes along their normal."""
        return self.spacing_mm * float(np.cos(np.radians(self.gantry_tilt_deg)))

    @property
    def col_axis(self) -> FloatArray:
        return np.array([1.0, 0.0, 0.0])

    @property
    def row_axis(self) -> FloatArray:
        t = np.radians(self.gantry_tilt_deg)
        return np.array([0.0, np.cos(t), np.sin(t)])

    @property
    def normal(self) -> FloatArray:
        """Unit slice normal ``col_axis x row_axis`` (points towards +z)."""
        return np.cross(self.col_axis, self.row_axis)

    @property
    def fov_mm(self) -> tuple[float, float]:
        """Field of view (height along rows, width along cols) in mm."""
        return self.rows * self.pixel_mm[0], self.cols * self.pixel_mm[1]

    @property
    def slice_centers_mm(self) -> FloatArray:
        """``(n, 3)`` image centre of every slice (LPS mm)."""
        z = self.z_start_mm + self.spacing_mm * np.arange(self.n_slices, dtype=np.float64)
        cx, cy = self.center_xy_mm
        return np.stack([np.full_like(z, cx), np.full_like(z, cy), z], axis=1)

    @property
    def slice_origins_mm(self) -> FloatArray:
        """``(n, 3)`` ImagePositionPatient (centre of the first pixel) of every slice."""
        sr, sc = self.pixel_mm
        half = ((self.cols - 1) / 2.0) * sc * self.col_axis + (
            (self.rows - 1) / 2.0
        ) * sr * self.row_axis
        return self.slice_centers_mm - half[None, :]

    @property
    def z_range_mm(self) -> tuple[float, float]:
        """z of the first and last slice centres."""
        return self.z_start_mm, self.z_start_mm + self.spacing_mm * (self.n_slices - 1)

    def pixel_xy_mm(self, supersample: int = 1) -> tuple[FloatArray, FloatArray, FloatArray]:
        """LPS (x, y, z - z_centre) of sub-pixel sample points of one slice.

        Returns three arrays of shape ``(rows * s, cols * s)`` (``s = supersample``): sample
        centres on a regular ``s x s`` grid inside each pixel.  Because the tilt is about x,
        (x, y) are the same for every slice; only z shifts by the slice's table position.
        """
        s = int(supersample)
        sr, sc = self.pixel_mm
        sub = (np.arange(s) + 0.5) / s - 0.5
        r = (np.arange(self.rows)[:, None] + sub[None, :]).reshape(-1) - (self.rows - 1) / 2.0
        c = (np.arange(self.cols)[:, None] + sub[None, :]).reshape(-1) - (self.cols - 1) / 2.0
        rr, cc = np.meshgrid(r * sr, c * sc, indexing="ij")
        cx, cy = self.center_xy_mm
        x = cx + cc * self.col_axis[0]
        y = cy + rr * self.row_axis[1]
        dz = rr * self.row_axis[2]
        return x, y, dz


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
