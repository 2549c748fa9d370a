"""The phantom's 3-D solids (pure): finite cylinders (:class:`Rod`, a bone's with a cortex around
its cancellous core) that a real needle meets, and the makers of bone, wires, a stent's mesh and
clips.  They are painted over a :class:`~needlect.synth.phantom.Clutter`'s shapes and rendered
with the needle's exact partial-volume integration.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from needlect.synth.phantom import METAL_HU, FloatArray, Vec3, bevel_side_default, vec3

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
        object.__setattr__(self, "p0_mm", vec3(self.p0_mm, "p0_mm"))
        object.__setattr__(self, "p1_mm", vec3(self.p1_mm, "p1_mm"))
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
        vec3(p0_mm, "p0_mm"),
        vec3(p1_mm, "p1_mm"),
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
        Rod(vec3(a, "p0_mm"), vec3(b, "p1_mm"), r, hu, name=name)
        for a, b in itertools.pairwise(pts)
        if float(np.linalg.norm(b - a)) > 1e-9
    )


def loop_points(center_mm: object, semi_axes_mm: tuple[float, float], n: int = 48) -> FloatArray:
    """``(n + 1, 3)`` points of a closed elliptical loop in the axial plane (a cerclage wire)."""
    c = np.asarray(vec3(center_mm, "center_mm"))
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
    p0 = np.asarray(vec3(p0_mm, "p0_mm"))
    p1 = np.asarray(vec3(p1_mm, "p1_mm"))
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
                rods.append(Rod(vec3(a, "p0"), vec3(b, "p1"), 0.5 * strut_mm, hu, name=name))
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
    c = np.asarray(vec3(center_mm, "center_mm"))
    d = np.asarray(vec3(direction, "direction"))
    d = d / float(np.linalg.norm(d))
    half = 0.5 * float(length_mm) * d
    return Rod(vec3(c - half, "p0"), vec3(c + half, "p1"), 0.5 * diameter_mm, hu, name=name)
