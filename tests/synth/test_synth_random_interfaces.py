"""The random interface phantoms' truth against independent checks: the root in the air
outside the skin, the skin entered obliquely, a rib crossed and the tip in a vertebral body's
core where drawn, other metal clear of the needle, the ends in view (or not) by the volume's own
voxel grid, and determinism per seed."""

from __future__ import annotations

import math

import numpy as np
import pytest

from needlect.synth.phantom import Ellipse2D, Needle
from needlect.synth.random_draws import METAL_GAP_MM
from needlect.synth.random_interfaces import (
    RandomInterfacePhantom,
    random_interface_phantom,
    random_interface_phantoms,
)
from needlect.synth.render import volume_from_geometry
from needlect.synth.solids import Rod

N = 20


@pytest.fixture(scope="module")
def phantoms() -> list[RandomInterfacePhantom]:
    return random_interface_phantoms(N)


def _outside(ellipse: Ellipse2D, p: np.ndarray) -> bool:
    a, b = ellipse.semi_axes_mm
    cx, cy = ellipse.center_xy_mm
    assert ellipse.angle_deg == 0.0
    return bool(((p[0] - cx) / a) ** 2 + ((p[1] - cy) / b) ** 2 > 1.0)


def _gap_mm(rod: Rod, needle: Needle) -> float:
    """Closest approach of the rod's surface to the needle's, by sampling both axes."""
    s = np.linspace(0.0, 1.0, max(3, math.ceil(rod.length_mm / 0.1)))
    t = np.linspace(0.0, 1.0, max(3, math.ceil(needle.length_mm / 0.1)))
    a = rod.p0 + s[:, None] * (rod.p1 - rod.p0)
    b = needle.root + t[:, None] * (needle.tip - needle.root)
    d = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=2)).min()
    return float(d) - rod.radius_mm - needle.radius_mm


def test_the_needle_enters_from_the_air_through_oblique_skin(
    phantoms: list[RandomInterfacePhantom],
) -> None:
    for p in phantoms:
        skin = p.clutter.shapes[0]
        assert isinstance(skin, Ellipse2D) and skin.name == "fat"
        segments = p.truth["axis_segments"]
        assert isinstance(segments, list)
        assert segments[0]["name"] == "air" and segments[0]["to_mm"] >= 8.0 - 1e-6
        assert _outside(skin, p.needle.root) and not _outside(skin, p.needle.tip)
        assert p.truth["tip_in"] != "air"
        assert float(p.truth["entry_angle_deg"]) >= 10.0  # type: ignore[arg-type]


def test_rib_and_tip_in_bone_where_drawn(phantoms: list[RandomInterfacePhantom]) -> None:
    ribs = bones = 0
    for p in phantoms:
        segments = p.truth["axis_segments"]
        assert isinstance(segments, list)
        names = [g["name"] for g in segments]
        if p.params["tip_in_bone"]:
            bones += 1
            assert names[-1] == "vertebral body core" and names[-2] == "vertebral body"
            # the tip lies in the core, whose rod is the vertebral body's core
            body = next(r for r in p.clutter.solids if r.name == "vertebral body")
            core = body.core()
            assert core is not None and core.contains(p.needle.tip[None, :])[0]
        if p.params["rib"]:
            ribs += 1
            rib = next(r for r in p.clutter.solids if r.name == "rib")
            t = np.linspace(0.0, p.needle.length_mm, 2000)
            inside = rib.contains(p.needle.root + t[:, None] * p.needle.direction)
            assert inside.any() and not inside[0] and not inside[-1]  # crossed, not ended in
            assert "rib core" in names[1:-1]
    assert ribs >= 5 and bones >= 5


def test_other_metal_stays_clear_of_the_needle(phantoms: list[RandomInterfacePhantom]) -> None:
    kinds: set[str] = set()
    for p in phantoms:
        metal = [r for r in p.clutter.solids if r.metal]
        kinds |= {r.name for r in metal}
        for r in metal:
            assert _gap_mm(r, p.needle) >= METAL_GAP_MM - 0.1
        for sp in p.clutter.specks:
            w = sp.center - p.needle.root
            t = float(np.clip(w @ p.needle.direction, 0.0, p.needle.length_mm))
            gap = float(np.linalg.norm(w - t * p.needle.direction))
            assert gap - sp.radius_mm - p.needle.radius_mm >= METAL_GAP_MM - 1e-6
    assert kinds == {"ECG lead", "cerclage wire", "stent", "clip", "implant"}


def test_ends_in_view_by_the_volumes_voxel_grid(phantoms: list[RandomInterfacePhantom]) -> None:
    outs = set()
    for p in phantoms:
        g = p.geometry
        vol = volume_from_geometry(g, np.zeros((g.n_slices, g.rows, g.cols), np.float32))
        k, r, c = vol.patient_to_voxel(np.stack([p.needle.tip, p.needle.root]))[:, :3].T
        slab = max(g.slice_thickness_mm, g.spacing_mm) / g.normal_spacing_mm
        inside_px = (r >= 5) & (r <= g.rows - 6) & (c >= 5) & (c <= g.cols - 6)
        inside_k = (k >= slab) & (k <= g.n_slices - 1 - slab)
        assert inside_px[0] and inside_k[0] and p.tip_in_view
        outs.add(p.params["root_out"])
        if p.params["root_out"] == "none":
            assert p.root_in_view and inside_px[1] and inside_k[1]
        elif p.params["root_out"] == "fov":
            assert not p.root_in_view and not inside_px[1]
        else:
            assert not p.root_in_view and inside_px[1] and not (0 <= k[1] <= g.n_slices - 1)
    assert outs == {"none", "fov", "stack"}


def test_phantoms_are_deterministic_per_seed() -> None:
    one, again = random_interface_phantom(7), random_interface_phantom(7)
    assert one == again
    assert random_interface_phantoms(9)[7] == one  # whatever else is drawn
    other = random_interface_phantom(7, seed=1)
    assert other.needle != one.needle
    assert random_interface_phantom(8).needle != one.needle
