"""Slice sensitivity profiles (SSP): how much of an object at distance ``t`` from a slice plane
counts in that slice.

Every profile here has unit area and a full width at half maximum (FWHM) equal to the nominal
slice thickness ``T``:

* ``"gaussian"``: normal density with ``sigma = T / (2 sqrt(2 ln 2))`` (the usual model of a
  helical scanner's reconstructed SSP);
* ``"rect"``: uniform on ``[-T/2, T/2]`` (an ideal step-and-shoot slice);
* ``"triangle"``: hat on ``[-T, T]`` with its peak ``1/T`` at 0 (a 180° linear-interpolation
  helical SSP).

The renderer integrates the profile exactly along a ray through an object: the weight of the
chord ``[t0, t1]`` is ``cdf(t1) - cdf(t0)``, with the closed-form CDFs below.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import erf

SspShape = Literal["gaussian", "rect", "triangle"]
SSP_SHAPES: tuple[SspShape, ...] = ("gaussian", "rect", "triangle")

#: FWHM / sigma of a normal density.
FWHM_PER_SIGMA = 2.0 * np.sqrt(2.0 * np.log(2.0))

#: Gaussian tails beyond this many sigma are treated as zero when bounding work (weight < 1e-15).
GAUSSIAN_SUPPORT_SIGMAS = 8.0


def _check(shape: str, thickness_mm: float) -> None:
    if shape not in SSP_SHAPES:
        raise ValueError(f"unknown SSP shape {shape!r}; expected one of {', '.join(SSP_SHAPES)}")
    if not (np.isfinite(thickness_mm) and thickness_mm > 0):
        raise ValueError(f"slice thickness must be a positive number of mm, got {thickness_mm!r}")


def ssp_half_support_mm(shape: SspShape, thickness_mm: float) -> float:
    """Distance from the slice plane beyond which the profile is (numerically) zero."""
    _check(shape, thickness_mm)
    if shape == "gaussian":
        return GAUSSIAN_SUPPORT_SIGMAS * thickness_mm / FWHM_PER_SIGMA
    if shape == "rect":
        return thickness_mm / 2.0
    return float(thickness_mm)


def ssp_pdf(t_mm: ArrayLike, shape: SspShape, thickness_mm: float) -> NDArray[np.float64]:
    """Profile density (1/mm) at signed distance ``t_mm`` from the slice plane."""
    _check(shape, thickness_mm)
    t = np.asarray(t_mm, dtype=np.float64)
    big_t = float(thickness_mm)
    if shape == "gaussian":
        sigma = big_t / FWHM_PER_SIGMA
        return np.asarray(np.exp(-0.5 * (t / sigma) ** 2) / (sigma * np.sqrt(2.0 * np.pi)))
    if shape == "rect":
        return np.where(np.abs(t) <= big_t / 2.0, 1.0 / big_t, 0.0)
    return np.clip((big_t - np.abs(t)) / big_t**2, 0.0, None)


def ssp_cdf(t_mm: ArrayLike, shape: SspShape, thickness_mm: float) -> NDArray[np.float64]:
    """Integral of the profile from ``-inf`` to ``t_mm`` (0 .. 1), in closed form.

    ``+-inf`` are accepted (a chord that never ends, e.g. a ray along a needle's side).
    """
    _check(shape, thickness_mm)
    t = np.asarray(t_mm, dtype=np.float64)
    big_t = float(thickness_mm)
    if shape == "gaussian":
        sigma = big_t / FWHM_PER_SIGMA
        return np.asarray(0.5 * (1.0 + erf(t / (sigma * np.sqrt(2.0)))))
    if shape == "rect":
        return np.clip((t + big_t / 2.0) / big_t, 0.0, 1.0)
    tc = np.clip(t, -big_t, big_t)
    left = (tc + big_t) ** 2 / (2.0 * big_t**2)
    right = 1.0 - (big_t - tc) ** 2 / (2.0 * big_t**2)
    return np.where(tc <= 0.0, left, right)


def chord_weight(
    t0_mm: ArrayLike, t1_mm: ArrayLike, shape: SspShape, thickness_mm: float
) -> NDArray[np.float64]:
    """Weight of the chord ``[t0, t1]`` (``t0 <= t1``; empty chords give 0)."""
    t0 = np.asarray(t0_mm, dtype=np.float64)
    t1 = np.asarray(t1_mm, dtype=np.float64)
    w = ssp_cdf(t1, shape, thickness_mm) - ssp_cdf(t0, shape, thickness_mm)
    return np.where(t1 > t0, np.clip(w, 0.0, 1.0), 0.0)
