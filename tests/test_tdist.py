"""needlect.tdist (closed-form t and F for whole-number degrees of freedom) against scipy."""

from __future__ import annotations

import math

import pytest
from scipy.special import fdtrc, stdtr, stdtrit

from needlect.tdist import f_sf, t_cdf, t_quantile

DOFS = [*range(1, 41), 57, 100, 101, 500]


@pytest.mark.parametrize("dof", DOFS)
def test_t_cdf_equals_scipy(dof: int) -> None:
    for t in (0.0, 0.05, 0.5, 1.0, 1.96, 2.5, 4.0, 10.0, 50.0):
        for sign in (1.0, -1.0):
            assert t_cdf(sign * t, dof) == pytest.approx(stdtr(dof, sign * t), abs=1e-13)


@pytest.mark.parametrize("dof", DOFS)
def test_t_quantile_equals_scipy(dof: int) -> None:
    # what the fit asks for: the 95 % interval and the Bonferroni outlier bound for 4-100 scans
    for p in (0.5, 0.6, 0.9, 0.975, 0.995, 0.025, *(1 - 0.025 / n for n in (4, 11, 30, 100))):
        assert t_quantile(p, dof) == pytest.approx(stdtrit(dof, p), rel=1e-11, abs=1e-12)


@pytest.mark.parametrize("dfn", [1, 2])
@pytest.mark.parametrize("dfd", [1, 2, 3, 7, 8, 9, 20, 101])
def test_f_tail_equals_scipy(dfn: int, dfd: int) -> None:
    for f in (0.0, 0.01, 0.3, 1.0, 3.0, 4.46, 10.0, 200.0):
        assert f_sf(f, dfn, dfd) == pytest.approx(fdtrc(dfn, dfd, f), abs=1e-13)


def test_known_values_and_refusals() -> None:
    # by hand: with 1 dof t is Cauchy, t(p) = tan(pi (p - 1/2)); with 2, P(|T| <= t) = a where
    # t = a sqrt(2 / (1 - a^2)) (the tables' 12.706 and 4.303)
    assert t_quantile(0.975, 1) == pytest.approx(math.tan(0.475 * math.pi), rel=1e-12)
    assert t_quantile(0.975, 2) == pytest.approx(0.95 * math.sqrt(2 / (1 - 0.95**2)), rel=1e-12)
    assert t_quantile(0.5, 5) == 0.0
    for bad in (0, -1, 2.5):
        with pytest.raises(ValueError, match="degrees of freedom"):
            t_cdf(1.0, bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="probability"):
        t_quantile(1.0, 3)
    with pytest.raises(ValueError, match="numerator"):
        f_sf(1.0, 3, 10)
