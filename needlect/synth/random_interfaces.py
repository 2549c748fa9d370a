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
    needle).  Every one stays at least :data:`~needlect.synth.random_draws.METAL_GAP_MM` from
    the needle's surface.

Rendering
    Gaussian or triangular slice profile, noise 10-40 HU, clipped as a 12-bit scanner (2/3) or
    in extended HU, metal streaks in 30 % (and always with an implant) at
    :data:`STREAK_VIEWS` projection angles, 0-3 metal specks.

Truth (:attr:`RandomInterfacePhantom.truth`): what the needle's axis passes through
(:func:`~needlect.synth.sweep_interfaces.interface_truth`) and which ends lie in view: an end in
view lies at least :data:`~needlect.synth.random_draws.IN_VIEW_PLANE_MM` inside the field of
view and a slice thickness (or spacing, the larger) and
:data:`~needlect.synth.random_draws.IN_VIEW_NORMAL_MM` inside the stack's first and last slice
planes; an end out of view lies at least :data:`~needlect.synth.random_draws.OUT_OF_VIEW_MM`
beyond the field of view's edge or as far beyond the stack's.

The draws themselves (the needle's pose and the bone it meets, the stack, the thin metal) and
the tests of where an end lies are in :mod:`needlect.synth.random_draws`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from needlect.synth.phantom import Clutter, Ellipse2D, Needle, Sphere, body_clutter
from needlect.synth.random_draws import (
    METAL_GAP_MM,
    METAL_KINDS,
    Retry,
    draw_metal,
    draw_pose,
    draw_stack,
    end_in_view,
    end_out_of_view,
    metal_gap_mm,
)
from needlect.synth.render import RenderOptions
from needlect.synth.scan_geometry import ScanGeometry
from needlect.synth.solids import Rod
from needlect.synth.sweep_interfaces import BONE_NAMES, interface_truth

#: image size (pixels of 1 mm)
SIZE_PX = 192
#: projection angles of the streak model (fewer than the default Nyquist number, for speed)
STREAK_VIEWS = 96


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


@dataclass(frozen=True)
class _Recipe:
    """What a phantom is drawn with before its body and pose: its slices, the interfaces its
    needle meets, where its root lies and the kinds of thin metal beside it."""

    thickness_mm: float
    spacing_mm: float
    tilt_deg: float
    base: ScanGeometry  # the slices, before the stack is fitted to the needle
    rib: bool
    tip_in_bone: bool
    root_out: str  # "none", "fov" or "stack"
    metal_kinds: tuple[str, ...]


@dataclass(frozen=True)
class _Fit:
    """A drawn body, needle and stack that fit the recipe, with the metal placed beside it."""

    body: Clutter
    needle: Needle
    bones: tuple[Rod, ...]
    drawn: dict[str, object]
    geometry: ScanGeometry
    segments: list[dict[str, object]]  # what the needle's axis passes through, bone only
    metal: tuple[Rod, ...]
    placed: tuple[str, ...]
    root_in: bool
    tip_in: bool


def _draw_recipe(rng: np.random.Generator) -> _Recipe:
    """Draws the slices (thickness, spacing, tilt), the interfaces, where the root lies and the
    kinds of thin metal."""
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
    metal_kinds = tuple(k for k, p in METAL_KINDS if rng.random() < p)
    return _Recipe(thickness, spacing, tilt, base, rib, tip_in_bone, root_out, metal_kinds)


def _draw_body(rng: np.random.Generator, tilt_deg: float) -> Clutter:
    """Draws the body (its size, place and fat layer, its top 30-50 mm above the image centre)
    and up to three metal specks."""
    half_w = float(rng.uniform(60.0, 85.0))
    half_h = float(rng.uniform(50.0, 65.0))
    fat = float(rng.uniform(6.0, 14.0))
    top = float(rng.uniform(-50.0, -30.0)) * math.cos(math.radians(tilt_deg))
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
    return body_clutter(centre, half_w, half_h, fat_mm=fat, specks=specks)


def _place_metal(
    rng: np.random.Generator,
    kinds: tuple[str, ...],
    needle: Needle,
    skin: Ellipse2D,
    tissue: Ellipse2D,
    geometry: ScanGeometry,
    entry_t: float,
) -> tuple[list[Rod], list[str]]:
    """Places each kind of thin metal beside ``needle`` (up to 30 draws each, kept where it
    stays :data:`METAL_GAP_MM` from it; more clips beside a first one), and names what was
    placed."""
    metal: list[Rod] = []
    placed: list[str] = []
    for kind in kinds:
        for _ in range(30):
            rods = draw_metal(kind, rng, needle, skin, tissue, geometry, entry_t)
            if rods and min(metal_gap_mm(r, needle) for r in rods) >= METAL_GAP_MM:
                metal += rods
                placed.append(kind)
                break
        if kind == "clip" and "clip" in placed:  # more clips beside the first
            for _ in range(int(rng.integers(0, 4))):
                rods = draw_metal(kind, rng, needle, skin, tissue, geometry, entry_t)
                if min(metal_gap_mm(r, needle) for r in rods) >= METAL_GAP_MM:
                    metal += rods
                    placed.append(kind)
    return metal, placed


def _try_fit(rng: np.random.Generator, recipe: _Recipe) -> _Fit | None:
    """Draws a body, a needle with its bone and a stack, and the metal beside the needle; None
    when they do not fit the recipe (the needle not entering from the air, missing its rib or
    vertebral body, or its ends not in view or out of it as asked)."""
    body = _draw_body(rng, recipe.tilt_deg)
    skin, tissue = body.shapes[0], body.shapes[1]
    assert isinstance(skin, Ellipse2D) and isinstance(tissue, Ellipse2D)
    try:
        needle, bones, drawn = draw_pose(
            rng,
            skin,
            tissue,
            recipe.base,
            rib=recipe.rib,
            tip_in_bone=recipe.tip_in_bone,
            root_out=recipe.root_out,
        )
        geometry = draw_stack(rng, recipe.base, needle, recipe.root_out)
    except Retry:
        return None
    scene = replace(body, solids=tuple(bones))
    segments = interface_truth(needle, scene)["axis_segments"]
    assert isinstance(segments, list)
    names = [g["name"] for g in segments]
    if names[0] != "air" or names[-1] == "air":
        return None
    if recipe.tip_in_bone and names[-1] != "vertebral body core":
        return None
    if recipe.rib and "rib" not in names[1:-1]:
        return None
    entry_t = float(segments[0]["to_mm"])
    metal, placed = _place_metal(rng, recipe.metal_kinds, needle, skin, tissue, geometry, entry_t)
    root_in = end_in_view(geometry, needle.root)
    tip_in = end_in_view(geometry, needle.tip)
    if not tip_in or root_in != (recipe.root_out == "none"):
        return None
    if recipe.root_out != "none" and not end_out_of_view(geometry, needle.root):
        return None
    return _Fit(
        body,
        needle,
        tuple(bones),
        drawn,
        geometry,
        segments,
        tuple(metal),
        tuple(placed),
        root_in,
        tip_in,
    )


def _draw_render_options(rng: np.random.Generator, streaks: bool) -> RenderOptions:
    """Draws how the phantom is rendered: slice profile, noise, clipping and the render seed."""
    return RenderOptions(
        ssp=str(rng.choice(["gaussian", "triangle"])),  # type: ignore[arg-type]
        noise_hu=float(rng.uniform(10.0, 40.0)),
        clip=str(rng.choice(["12bit", "12bit", "extended"])),  # type: ignore[arg-type]
        streaks=streaks,
        streak_views=STREAK_VIEWS,
        seed=int(rng.integers(0, 2**31)),
    )


def random_interface_phantom(index: int, seed: int = 2024) -> RandomInterfacePhantom:
    """Draws random interface phantom ``index`` of the series for ``seed`` (module
    docstring)."""
    rng = np.random.default_rng([int(seed), int(index)])
    recipe = _draw_recipe(rng)
    for _attempt in range(500):
        fit = _try_fit(rng, recipe)
        if fit is not None:
            break
    else:  # pragma: no cover - the draws above always fit within a few attempts
        raise RuntimeError(f"random interface phantom {index}: no pose fits")
    needle = fit.needle
    scene = replace(fit.body, solids=fit.bones + fit.metal)
    # no speck on the needle: a speck is metal beside it, as the rest
    clear = tuple(
        sp
        for sp in fit.body.specks
        if metal_gap_mm(Rod(sp.center_mm, tuple(sp.center + 1e-3), sp.radius_mm), needle)
        >= METAL_GAP_MM
    )
    scene = replace(scene, specks=clear)
    streaks = bool(rng.random() < 0.3) or "implant" in fit.placed
    options = _draw_render_options(rng, streaks)
    params: dict[str, object] = {
        "thickness_mm": recipe.thickness_mm,
        "spacing_mm": recipe.spacing_mm,
        "tilt_deg": recipe.tilt_deg,
        "n_slices": fit.geometry.n_slices,
        "diameter_mm": needle.diameter_mm,
        "length_mm": needle.length_mm,
        "rib": recipe.rib,
        "tip_in_bone": recipe.tip_in_bone,
        "root_out": recipe.root_out,
        "metal": list(fit.placed),
        "streaks": streaks,
        "ssp": options.ssp,
        "noise_hu": options.noise_hu,
        "clip": options.clip,
        "specks": len(clear),
        **fit.drawn,
    }
    crossed = {str(g["name"]) for g in fit.segments}
    truth = {
        **interface_truth(needle, scene),
        "root_in_view": fit.root_in,
        "tip_in_view": fit.tip_in,
        "metal_gap_mm": min((metal_gap_mm(r, needle) for r in fit.metal), default=math.inf),
        "bones_crossed": sorted(BONE_NAMES & crossed),
    }
    return RandomInterfacePhantom(index, seed, fit.geometry, needle, scene, options, params, truth)


def random_interface_phantoms(n: int, seed: int = 2024) -> list[RandomInterfacePhantom]:
    """Phantoms ``0 .. n-1`` of the series for ``seed``."""
    return [random_interface_phantom(i, seed) for i in range(int(n))]
