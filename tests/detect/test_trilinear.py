"""The extent's trilinear sampling against SciPy's linear interpolation (an independent
implementation), inside the volume and at its faces; NaN outside."""

from __future__ import annotations

from typing import Literal

import numpy as np
import pytest
from scipy.ndimage import map_coordinates

from needlect.detect.extent import _trilinear


@pytest.mark.parametrize(
    ("shape", "dtype", "order"),
    [
        ((9, 17, 13), np.float32, "C"),
        ((9, 17, 13), np.int16, "C"),
        ((9, 17, 13), np.float32, "F"),  # not C-contiguous
        ((1, 12, 10), np.float32, "C"),  # a single slice
        ((5, 2, 7), np.float32, "C"),
    ],
)
def test_trilinear_matches_scipy_inside_and_is_nan_outside(
    shape: tuple[int, int, int], dtype: type, order: Literal["C", "F"]
) -> None:
    rng = np.random.default_rng(3)
    hu: np.ndarray = np.asarray(rng.integers(-1000, 3000, size=shape), dtype=dtype, order=order)
    hi = np.array(shape, dtype=np.float64) - 1.0
    inside = rng.uniform(0.0, 1.0, size=(3000, 3)) * hi
    inside[:3] = [hi, np.zeros(3), hi * np.array([1.0, 0.5, 0.0])]  # corners, a face
    # each outside point is an inside one pushed beyond one face by up to a voxel
    outside = rng.uniform(0.0, 1.0, size=(1000, 3)) * hi
    axis = rng.integers(0, 3, size=len(outside))
    beyond = rng.uniform(1e-6, 1.0, size=len(outside))
    far = rng.random(len(outside)) < 0.5
    rows = np.arange(len(outside))
    outside[rows, axis] = np.where(far, hi[axis] + beyond, -beyond)
    got = _trilinear(hu, np.concatenate([inside, outside]))
    assert np.isnan(got[len(inside) :]).all()
    want = map_coordinates(hu.astype(np.float64), inside.T, order=1, mode="nearest")
    np.testing.assert_allclose(got[: len(inside)], want, rtol=0, atol=1e-9)
