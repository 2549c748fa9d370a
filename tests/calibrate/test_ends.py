"""The needle's ends on the sweep's parallel tip and root lines (needlect.calibrate.sweep_ends),
against needles translated by hand: a known root line, a known needle, known scatter."""

from __future__ import annotations

import math

import numpy as np
import pytest

from needlect.calibrate import sweep_ends

Y_W = np.arange(0.0, 201.0, 20.0)
STEP = np.array([-math.cos(math.radians(10.0)), 0.0, math.sin(math.radians(10.0))])
ROOT0 = np.array([30.0, -120.0, 5.0])
NEEDLE = np.array([0.0, 100.0, 0.4])  # root to tip, a little off the vertical


def _true_ends() -> tuple[np.ndarray, np.ndarray]:
    roots = ROOT0 + np.outer(Y_W, STEP)
    return roots + NEEDLE, roots


def test_exact_ends_are_kept_exactly() -> None:
    tips, roots = _true_ends()
    n = len(Y_W)
    e = sweep_ends(Y_W, tips, roots, [True] * n, [True] * n)
    assert e.n_tips == e.n_roots == n and not e.tips_left_out and not e.roots_left_out
    for got, want in zip(e.tips_mm, tips, strict=True):
        assert got is not None and np.allclose(got, want, atol=1e-9)
    for got, want in zip(e.roots_mm, roots, strict=True):
        assert got is not None and np.allclose(got, want, atol=1e-9)
    assert e.length_mm == pytest.approx(float(np.linalg.norm(NEEDLE)), abs=1e-9)
    assert e.axes == ("y_w_mm",) and np.allclose(e.steps_per_mm, [STEP], atol=1e-12)


def test_scattered_tips_are_placed_by_the_roots_slope_and_the_sweep() -> None:
    """Tips scattered 0.8 mm (bone around them, changing from scan to scan) and roots 0.05 mm
    (in the air), over 40 draws of the noise: the lines put each tip about where the mean of
    the 11 tips would, sqrt(11) times nearer than a scan's own, and their standard error says
    how near."""
    tips, roots = _true_ends()
    n = len(Y_W)
    own, placed, ratio, slope_err = [], [], [], []
    for seed in range(40):
        rng = np.random.default_rng(seed)
        tips_seen = tips + rng.normal(0.0, 0.8 / math.sqrt(3.0), (n, 3))
        roots_seen = roots + rng.normal(0.0, 0.05 / math.sqrt(3.0), (n, 3))
        e = sweep_ends(Y_W, tips_seen, roots_seen, [True] * n, [True] * n)
        assert e.tip_se_mm is not None and len(e.steps_per_mm) == 1
        got = np.linalg.norm(np.array(e.tips_mm, dtype=float) - tips, axis=1)
        own += np.linalg.norm(tips_seen - tips, axis=1).tolist()
        placed += got.tolist()
        ratio.append(float(np.sqrt(np.mean(got**2))) / e.tip_se_mm)
        slope_err.append(float(np.linalg.norm(np.asarray(e.steps_per_mm[0]) - STEP)))

    def rms(v: list[float]) -> float:
        return math.sqrt(float(np.mean(np.square(v))))

    assert 0.7 < rms(own) < 0.9
    assert rms(placed) < 0.4 * rms(own)  # 1 / sqrt(11) = 0.30
    assert 0.6 < rms(ratio) < 1.4
    # the common slope is the roots': the tips' scatter does not tilt their line (alone, their
    # slope would be off by 0.8 / sqrt(3 * sum((y - mean y)^2)) = 2e-3 per coordinate)
    assert max(slope_err) < 1e-3


def test_a_tip_far_off_is_left_out_and_placed_on_the_line() -> None:
    tips, roots = _true_ends()
    n = len(Y_W)
    rng = np.random.default_rng(3)
    tips_seen = tips + rng.normal(0.0, 0.1, (n, 3))
    tips_seen[4] += np.array([0.0, -6.0, 0.0])  # a tip found 6 mm short (bone beyond a gap)
    e = sweep_ends(Y_W, tips_seen, roots, [True] * n, [True] * n)
    assert e.tips_left_out == (4,) and e.n_tips == n - 1
    assert math.dist(e.tips_mm[4], tips[4]) < 0.2  # type: ignore[arg-type]
    assert e.length_mm == pytest.approx(float(np.linalg.norm(NEEDLE)), abs=0.1)


def test_an_end_out_of_view_gets_no_point_and_places_no_line() -> None:
    tips, roots = _true_ends()
    n = len(Y_W)
    roots_seen = roots.copy()
    out = [0, 1, 2]  # the root beyond the field of view: its edge is where the needle leaves it
    roots_seen[out] += np.array([0.0, 15.0, 0.0])
    in_view = [i not in out for i in range(n)]
    e = sweep_ends(Y_W, tips, roots_seen, [True] * n, in_view)
    assert [p is None for p in e.roots_mm] == [not v for v in in_view]
    assert e.n_roots == n - len(out) and not e.roots_left_out
    for i in range(n):
        assert math.dist(e.tips_mm[i], tips[i]) < 1e-9  # type: ignore[arg-type]
    for i in range(len(out), n):
        assert math.dist(e.roots_mm[i], roots[i]) < 1e-9  # type: ignore[arg-type]


def test_scans_left_out_of_the_sweep_and_too_few_ends() -> None:
    tips, roots = _true_ends()
    n = len(Y_W)
    wrong = tips.copy()
    wrong[5] += 40.0  # a scan that measured something else: not used
    use = [i != 5 for i in range(n)]
    e = sweep_ends(Y_W, wrong, roots, [True] * n, [True] * n, use=use)
    assert e.tips_mm[5] is None and e.roots_mm[5] is None
    assert e.n_tips == n - 1 and not e.tips_left_out
    assert math.dist(e.tips_mm[6], tips[6]) < 1e-9  # type: ignore[arg-type]
    # three scans place no line
    few = sweep_ends(Y_W[:3], tips[:3], roots[:3], [True] * 3, [True] * 3)
    assert few.tips_mm == (None,) * 3 and few.length_mm is None and few.n_tips == 0
    # nor do four scans at two places along y_W
    same = sweep_ends([0.0, 0.0, 20.0, 20.0], tips[:4], roots[:4], [True] * 4, [True] * 4)
    assert same.steps_per_mm == () and same.roots_mm == (None,) * 4


def test_tips_alone_place_their_own_line() -> None:
    """Every root out of view: the tips' line is fitted alone and has no length."""
    tips, roots = _true_ends()
    n = len(Y_W)
    e = sweep_ends(Y_W, tips, roots, [True] * n, [False] * n)
    assert e.length_mm is None and e.n_roots == 0 and e.roots_mm == (None,) * n
    assert all(math.dist(p, t) < 1e-9 for p, t in zip(e.tips_mm, tips, strict=True))  # type: ignore[arg-type]


def test_a_needle_moved_along_two_axes_has_its_ends_on_parallel_planes() -> None:
    """A mount sweep: the needle moved along x_W and y_W; each end is affine in both, with one
    motion per axis for tips and roots alike."""
    step_x = np.array([0.17, 0.0, 0.985])
    grid = [(x, 0.0) for x in range(0, 101, 20)] + [(0.0, y) for y in range(20, 201, 20)]
    pos = np.array(grid, dtype=float)
    roots = ROOT0 + np.outer(pos[:, 0], step_x) + np.outer(pos[:, 1], STEP)
    tips = roots + NEEDLE
    rng = np.random.default_rng(1)
    n = len(pos)
    tips_seen = tips + rng.normal(0.0, 0.2, (n, 3))
    e = sweep_ends(pos, tips_seen, roots, [True] * n, [True] * n, axes=("x_w_mm", "y_w_mm"))
    assert e.axes == ("x_w_mm", "y_w_mm") and e.n_tips == e.n_roots == n
    # the exact roots set the motion (weighted as if they scattered 0.02 mm, the tips 0.35 mm)
    np.testing.assert_allclose(e.steps_per_mm, [step_x, STEP], atol=2e-4)
    placed = np.linalg.norm(np.array(e.tips_mm, dtype=float) - tips, axis=1)
    own = np.linalg.norm(tips_seen - tips, axis=1)
    assert math.sqrt(np.mean(placed**2)) < 0.5 * math.sqrt(np.mean(own**2))
    assert e.length_mm == pytest.approx(float(np.linalg.norm(NEEDLE)), abs=0.2)
    # two axes that move together cannot be told apart: no plane
    together = np.column_stack([pos[:, 1], 2.0 * pos[:, 1]])
    none = sweep_ends(together, tips, roots, [True] * n, [True] * n, axes=("x_w_mm", "y_w_mm"))
    assert none.tips_mm == (None,) * n and none.steps_per_mm == ()
    with pytest.raises(ValueError, match="2 position axes"):
        sweep_ends(pos, tips, roots, [True] * n, [True] * n)
