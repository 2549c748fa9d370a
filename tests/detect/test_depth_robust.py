"""The depth of a needle along the slices when a skull's surface runs beside part of it."""

from __future__ import annotations

import numpy as np
import pytest

from needlect.detect.axis import ROBUST_CROSSING_K, ROBUST_DEPTH_K, _robust_offset_se

TRUE_DEPTH_MM = 0.020


def sections(seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Section positions, depths and signals: 110 sections of the needle alone (their depths
    scattered by 30 µm, as a clipped needle's weak flanks are) and, as where the needle crosses
    a skull whose tables run along the slices beside it (the unclipped flanks' sections of a
    needle on a real 1 mm head series), 10 whose depth the bone's edges pull 0.1-1.1 mm off,
    most of them one way, with up to six times the needle's own signal."""
    rng = np.random.default_rng(seed)
    t = np.arange(120, dtype=np.float64) - 60.0
    u = TRUE_DEPTH_MM + rng.normal(0.0, 0.03, t.size)
    w = np.full(t.size, 7000.0) + rng.normal(0.0, 200.0, t.size)
    skull = np.arange(26, 36)
    u[skull] = [1.140, 0.926, 0.976, 0.782, 0.469, 0.153, -0.108, -0.398, -0.597, -0.463]
    w[skull] = [6571, 13350, 17366, 42075, 42112, 50336, 19869, 14137, 9104, 4964]
    return t, u, w


@pytest.mark.parametrize("seed", range(5))
def test_sections_off_the_needle_are_left_out(seed: int) -> None:
    # the depth with the skull's sections is the depth without them: the biweight gives them
    # no weight at all, where Huber's bounded influence (kept for a needle across the slices,
    # whose sections carry the slice-phase sine) lets each pull
    t, u, w = sections(seed)
    keep = np.ones(t.size, dtype=bool)
    keep[26:36] = False
    off, se = _robust_offset_se(0.0, t, u, w, ROBUST_DEPTH_K)
    clean, clean_se = _robust_offset_se(0.0, t[keep], u[keep], w[keep], ROBUST_DEPTH_K)
    assert off == pytest.approx(clean, abs=0.25 * clean_se)
    assert se == pytest.approx(clean_se, rel=0.05)
    huber, _ = _robust_offset_se(0.0, t, u, w, ROBUST_CROSSING_K, redescend=False)
    huber_clean, _ = _robust_offset_se(
        0.0, t[keep], u[keep], w[keep], ROBUST_CROSSING_K, redescend=False
    )
    assert abs(huber - huber_clean) > 0.5 * clean_se


def test_clean_sections_keep_their_weighted_mean() -> None:
    # without sections off the needle the biweight keeps (almost) all the weight: the depth is
    # the sections' weighted mean within a fraction of its standard error
    t, u, w = sections()
    keep = np.ones(t.size, dtype=bool)
    keep[26:36] = False
    off, se = _robust_offset_se(0.0, t[keep], u[keep], w[keep], ROBUST_DEPTH_K)
    mean = float(np.sum(w[keep] * u[keep]) / np.sum(w[keep]))
    assert off == pytest.approx(mean, abs=0.3 * se)
    assert off == pytest.approx(TRUE_DEPTH_MM, abs=4.0 * se)


def test_a_needle_across_the_slices_leaves_out_a_skulls_sections() -> None:
    # a needle crossing tilted slices: its sections' depths follow a line plus the slices'
    # periodic sampling bias (a sine of 0.05 mm); a run of sections where a skull's edges pull
    # the depth 0.5-1 mm off with several times the signal is left out by the biweight, the
    # sine keeps its weight, and the line is the one without the skull's sections
    from needlect.detect.axis import ROBUST_CROSSING_K, _biweight_refit
    from needlect.detect.common import huber_lstsq, weighted_lstsq

    rng = np.random.default_rng(1)
    t = np.arange(120, dtype=np.float64) - 60.0
    u = 0.3 + 0.002 * t + 0.05 * np.sin(2 * np.pi * t / 9.5) + rng.normal(0.0, 0.01, t.size)
    w = np.full(t.size, 7000.0)
    skull = np.arange(20, 34)
    u[skull] += np.linspace(1.0, 0.5, skull.size)
    w[skull] *= 4.0
    design = np.stack([np.ones_like(t), t], axis=1)
    keep = np.ones(t.size, dtype=bool)
    keep[skull] = False
    clean = weighted_lstsq(design[keep], u[keep], w[keep])
    huber, hub = huber_lstsq(design, u, w, ROBUST_CROSSING_K)
    coef, factors = _biweight_refit(design, u, w, huber, hub)
    assert np.all(factors[skull] == 0.0)
    assert np.all(factors[keep] > 0.5)  # the sine's sections keep (almost all) their weight
    assert abs(coef[0] - clean[0]) < 0.002 and abs(coef[1] - clean[1]) < 2e-5
    assert abs(huber[1] - clean[1]) > 5 * abs(coef[1] - clean[1])  # Huber alone is tilted
