"""The in-plane line of a clipped needle near the pixel grid (needlect.detect.clipped)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

import needlect.detect.axis as axis
from needlect.calibrate import angle_error_deg
from needlect.detect import measure_needle
from needlect.detect.clipped import _profile, across_pixel_mm, grid_angle_deg, near_grid
from needlect.synth.render import RenderOptions, render_volume
from tests.test_detect import _accuracy_sweep_plan

ROW = np.array([0.0, 1.0, 0.0])  # the row index grows along +y (LPS), as the phantom's
COL = np.array([1.0, 0.0, 0.0])


def _brute_profile(x: float, h: float, s: float, pixel: float) -> float:
    """The box of unit area and half-width h, blurred by N(0, s²), averaged over the pixel
    [x - p/2, x + p/2]: by quadrature on a fine grid."""
    z = np.linspace(-h, h, 2001)  # the box
    y = np.linspace(x - pixel / 2, x + pixel / 2, 2001)  # the pixel
    gauss = np.exp(-0.5 * ((y[:, None] - z[None, :]) / s) ** 2) / (s * math.sqrt(2 * math.pi))
    inner = np.trapezoid(gauss, z, axis=1) / (2 * h)
    return float(np.trapezoid(inner, y) / pixel)


@pytest.mark.parametrize(("x", "h", "s"), [(0.0, 0.5, 0.35), (0.7, 0.3, 0.2), (1.6, 0.6, 0.5)])
def test_the_profile_is_a_blurred_box_averaged_over_the_pixel(x: float, h: float, s: float) -> None:
    value, d_x, d_h, d_s = _profile(np.array([x]), np.array([h]), s, 1.0)
    assert value[0] == pytest.approx(_brute_profile(x, h, s, 1.0), rel=1e-4, abs=1e-7)
    # its derivatives against central differences
    eps = 1e-6
    for got, shifted in (
        (d_x[0], lambda e: _profile(np.array([x + e]), np.array([h]), s, 1.0)),
        (d_h[0], lambda e: _profile(np.array([x]), np.array([h + e]), s, 1.0)),
        (d_s[0], lambda e: _profile(np.array([x]), np.array([h]), s + e, 1.0)),
    ):
        numeric = (shifted(eps)[0][0] - shifted(-eps)[0][0]) / (2 * eps)
        assert got == pytest.approx(numeric, rel=1e-5, abs=1e-7)


def test_the_angle_to_the_pixel_grid() -> None:
    a = math.radians(0.5)
    along_rows = np.array([math.sin(a), math.cos(a), 0.0])
    assert grid_angle_deg(along_rows, ROW, COL) == pytest.approx(0.5)
    assert grid_angle_deg(np.array([math.cos(a), -math.sin(a), 0.0]), ROW, COL) == pytest.approx(
        0.5
    )
    assert grid_angle_deg(np.array([1.0, 1.0, 0.0]) / math.sqrt(2), ROW, COL) == pytest.approx(45)
    # across a needle along the rows' direction lie the columns, and the reverse
    assert across_pixel_mm(along_rows, ROW, COL, (0.7, 0.9)) == 0.9
    assert across_pixel_mm(np.array([1.0, 0.0, 0.0]), ROW, COL, (0.7, 0.9)) == 0.7
    # 100 mm at 0.5° drift 0.87 px of 1 mm; exactly along the column, or 5° off: not used
    assert near_grid(along_rows, 100.0, ROW, COL, 1.0)
    assert not near_grid(ROW, 100.0, ROW, COL, 1.0)
    b = math.radians(5.0)
    assert not near_grid(np.array([math.sin(b), math.cos(b), 0.0]), 100.0, ROW, COL, 1.0)


@pytest.mark.parametrize(("angle", "scan"), [(0.25, 6), (0.5, 3)])
def test_a_clipped_needle_just_off_the_pixel_columns_keeps_its_direction(
    angle: float, scan: int, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The sweep's needle on 1 mm slices clipped at 3071 HU, turned 0.25° or 0.5° off the pixel
    columns in the image plane: with the centroids' line it is off by more than 0.15°, with the
    model's by less than 0.08° (accuracy.py --inplane)."""
    plan = _accuracy_sweep_plan(-10.08, 1.0, 1)
    needle = plan.scans[scan].needles[0]
    a = math.radians(angle)
    d = np.array([math.sin(a), math.cos(a), 0.0])
    turned = replace(needle, root_mm=tuple(needle.tip - needle.length_mm * d))
    opts = RenderOptions(ssp="gaussian", noise_hu=20.0, clip="12bit", seed=100 + scan)
    vol = render_volume(plan.scans[scan].geometry, turned, plan.clutter, opts)
    modelled = measure_needle(vol, ideal_direction=d)
    monkeypatch.setattr(axis, "CLIPPED_MODEL", False)
    centroids = measure_needle(vol, ideal_direction=d)
    assert angle_error_deg(centroids.direction, turned.direction) > 0.15
    assert angle_error_deg(modelled.direction, turned.direction) < 0.08
    # and its place across the needle, at its middle, to within 0.05 mm
    middle = 0.5 * (turned.tip + turned.root)
    across = np.array([d[1], -d[0], 0.0])
    at = (
        modelled.root_mm
        + float((middle - modelled.root_mm) @ modelled.direction) * modelled.direction
    )
    assert abs(float((at - middle) @ across)) < 0.05
