"""Student's t and Fisher's F (1 or 2 numerator degrees of freedom) for whole-number degrees of
freedom, in closed form: what the sweep fit needs for its interval, its outlier test and its
slice-phase F test.

Why not scipy: ``scipy.special`` costs 0.3-0.6 s to import here (it pulls in its array-API
layer, numpy.testing and f2py), a fifth of a whole calibration of 11 scans, and it was imported
while the worker processes measured, taking a core from them.  For integer degrees of freedom the
t distribution has a finite closed form (Abramowitz & Stegun 26.7.3 and 26.7.4), F(1, n) is t²
and F(2, n) has an elementary tail, so nothing numerical is approximated here but the inversion of
the t CDF, done by bisection to double precision.  The tests compare every function with
``scipy.special`` (``stdtr``, ``stdtrit``, ``fdtrc``) over the degrees of freedom and
probabilities the fit uses.
"""

from __future__ import annotations

import math


def _check_dof(dof: int) -> None:
    if dof < 1 or int(dof) != dof:
        raise ValueError(f"degrees of freedom must be a whole number >= 1, got {dof}")


def t_central(t: float, dof: int) -> float:
    """P(|T| <= t) for Student's t with ``dof`` degrees of freedom (A&S 26.7.3-4)."""
    _check_dof(dof)
    if math.isnan(t):
        return math.nan
    t = abs(t)
    if math.isinf(t):
        return 1.0
    theta = math.atan(t / math.sqrt(dof))
    s, c = math.sin(theta), math.cos(theta)
    c2 = c * c
    if dof % 2 == 1:
        # A = (2/pi) [theta + s c (1 + 2/3 c^2 + 2*4/(3*5) c^4 + ... up to c^(dof-3))]
        total, term = 0.0, 1.0
        if dof > 1:
            total = 1.0
            for k in range(1, (dof - 3) // 2 + 1):
                term *= c2 * (2 * k) / (2 * k + 1)
                total += term
        return min(1.0, (2.0 / math.pi) * (theta + s * c * total))
    # A = s [1 + 1/2 c^2 + 1*3/(2*4) c^4 + ... up to c^(dof-2)]
    total, term = 1.0, 1.0
    for k in range(1, (dof - 2) // 2 + 1):
        term *= c2 * (2 * k - 1) / (2 * k)
        total += term
    return min(1.0, s * total)


def t_cdf(t: float, dof: int) -> float:
    """P(T <= t) for Student's t with ``dof`` degrees of freedom."""
    a = t_central(t, dof)
    return 0.5 * (1.0 + a) if t >= 0 else 0.5 * (1.0 - a)


def t_quantile(p: float, dof: int) -> float:
    """The ``p`` quantile of Student's t with ``dof`` degrees of freedom (scipy's
    ``stdtrit(dof, p)``, ``stats.t.ppf(p, dof)``), for 0 < p < 1."""
    _check_dof(dof)
    if not 0.0 < p < 1.0:
        raise ValueError(f"probability must be in (0, 1), got {p}")
    if p < 0.5:
        return -t_quantile(1.0 - p, dof)
    if p == 0.5:
        return 0.0
    target = 2.0 * p - 1.0  # P(|T| <= t)
    lo, hi = 0.0, 1.0
    while t_central(hi, dof) < target:
        lo, hi = hi, 2.0 * hi
        if hi > 1e300:
            return math.inf
    for _ in range(200):  # bisection: the CDF is monotone; stop at double precision
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            break
        if t_central(mid, dof) < target:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def f_sf(f: float, dfn: int, dfd: int) -> float:
    """P(F > f) for Fisher's F with ``dfn`` (1 or 2) and ``dfd`` degrees of freedom (scipy's
    ``fdtrc(dfn, dfd, f)``)."""
    _check_dof(dfd)
    if f <= 0.0:
        return 1.0
    if dfn == 1:  # F(1, n) is T^2 with n degrees of freedom
        return max(0.0, 1.0 - t_central(math.sqrt(f), dfd))
    if dfn == 2:
        return (1.0 + 2.0 * f / dfd) ** (-0.5 * dfd)
    raise ValueError(f"only 1 or 2 numerator degrees of freedom, got {dfn}")
