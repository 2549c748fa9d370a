"""The needle's ends as the whole sweep places them (pure): :func:`sweep_ends`.

An offset sweep translates one needle along y_W without turning it (the paper's premise, which
the motion check and the sweep's consistency check test).  Its root and its tip therefore each
move on a straight line in y_W, and the two lines are parallel: ``root(y) = a_root + b·y`` and
``tip(y) = a_tip + b·y``, ``b`` the CT's motion per mm of y_W and ``a_tip - a_root`` the needle
itself (its length and direction).  A scan's own tip carries what lies around it in that scan
(bone, a skin edge, a streak; on thick slices the needle's place within a pixel column), which
changes from scan to scan as the needle moves through the body; the lines fitted through every
scan's ends average those errors out.

The fit, per end (tips, roots) in view:

1. each end's own straight line in y_W, trimming the end furthest off while it lies beyond
   :data:`~needlect.calibrate.checks.CONSISTENCY_SIGMAS` of the rest's scatter and at least
   :data:`~needlect.calibrate.checks.CONSISTENCY_MIN_MM` (the consistency check's rule: at least
   three ends stay);
2. the kept ends of both lines by weighted least squares with one common ``b``, each end's
   weight the inverse square of its scatter about its own line (the roots in the air usually
   scatter a tenth of the tips in bone, and then give ``b``);
3. each scan's end is the line's point at its y_W.

An end needs :data:`MIN_ENDS` scans with it in view, at three or more y_W; an end at the edge of
the field of view or the stack (not the needle's end) neither places a line nor gets a point.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from needlect.calibrate.checks import trimmed_line

FloatArray = NDArray[np.float64]
Vector = tuple[float, float, float]

#: the fewest scans with an end in view that place its line
MIN_ENDS = 4
#: the least scatter an end's weight assumes (mm): exact ends would otherwise take all the weight
MIN_SCATTER_MM = 0.02


@dataclass(frozen=True)
class SweepEnds:
    """The needle's ends as the sweep's parallel lines place them (:func:`sweep_ends`)."""

    #: per scan given: the line's tip and root at its y_W (mm, CT), None where that end is out
    #: of view, the scan is not used, or too few scans place the line
    tips_mm: tuple[Vector | None, ...]
    roots_mm: tuple[Vector | None, ...]
    #: the lines' common motion per mm of y_W (CT), None without a line
    step_per_mm: Vector | None
    #: the distance between the lines (mm): the needle's visible length, None without both
    length_mm: float | None
    #: RMS distance of the kept ends from the fitted lines (mm), None without the line
    tip_scatter_mm: float | None
    root_scatter_mm: float | None
    #: the largest standard error of a line's point over the scans (mm; the scatter, spread
    #: over the kept ends and the y_W lever), None without the line
    tip_se_mm: float | None
    root_se_mm: float | None
    #: the scans whose own tip or root lay too far off to place the line (indices given)
    tips_left_out: tuple[int, ...]
    roots_left_out: tuple[int, ...]
    #: how many scans' ends placed each line
    n_tips: int
    n_roots: int


def _vec(p: FloatArray) -> Vector:
    return (float(p[0]), float(p[1]), float(p[2]))


def sweep_ends(
    y_w_mm: Sequence[float],
    tips_mm: Sequence[ArrayLike],
    roots_mm: Sequence[ArrayLike],
    tip_in_view: Sequence[bool],
    root_in_view: Sequence[bool],
    use: Sequence[bool] | None = None,
) -> SweepEnds:
    """Fit the sweep's tip and root lines (module docstring) to the scans' ends: ``y_w_mm`` the
    commanded positions, ``tips_mm``/``roots_mm`` the measured ends (CT mm), ``*_in_view`` False
    where that end lies at the edge of the field of view or the stack, ``use`` False for a scan
    left out (one that contradicts the sweep)."""
    n = len(y_w_mm)
    y = np.asarray(y_w_mm, dtype=np.float64).reshape(n)
    use_ = np.ones(n, dtype=bool) if use is None else np.asarray(use, dtype=bool).reshape(n)
    ends = {
        "tip": (np.asarray(tips_mm, dtype=np.float64).reshape(n, 3), tip_in_view),
        "root": (np.asarray(roots_mm, dtype=np.float64).reshape(n, 3), root_in_view),
    }
    seen: dict[str, NDArray[np.intp]] = {}
    kept: dict[str, NDArray[np.bool_]] = {}
    weight: dict[str, float] = {}
    for name, (points, in_view) in ends.items():
        idx = np.flatnonzero(use_ & np.asarray(in_view, dtype=bool).reshape(n))
        idx = idx[np.all(np.isfinite(points[idx]), axis=1) & np.isfinite(y[idx])]
        if idx.size < MIN_ENDS or np.unique(np.round(y[idx], 3)).size < 3:
            continue
        keep = trimmed_line(y[idx], points[idx])
        design = np.stack([np.ones(int(keep.sum())), y[idx][keep]], axis=1)
        coef, *_ = np.linalg.lstsq(design, points[idx][keep], rcond=None)
        own = np.linalg.norm(points[idx][keep] - design @ coef, axis=1)
        dof = max(int(keep.sum()) - 2, 1)
        scatter = math.sqrt(float(np.sum(own**2)) / dof)
        seen[name], kept[name] = idx, keep
        weight[name] = 1.0 / max(scatter, MIN_SCATTER_MM) ** 2
    if not seen:
        none: tuple[Vector | None, ...] = (None,) * n
        return SweepEnds(none, none, None, None, None, None, None, None, (), (), 0, 0)
    # the common slope: each end's points centred on their own means, weighted
    sxy = np.zeros(3)
    sxx = 0.0
    for name, idx in seen.items():
        yk, pk = y[idx][kept[name]], ends[name][0][idx][kept[name]]
        yc = yk - yk.mean()
        sxy += weight[name] * (yc @ (pk - pk.mean(axis=0)))
        sxx += weight[name] * float(yc @ yc)
    b = sxy / sxx
    points_out: dict[str, list[Vector | None]] = {}
    scatter_out: dict[str, float | None] = {"tip": None, "root": None}
    se_out: dict[str, float | None] = {"tip": None, "root": None}
    offset: dict[str, FloatArray] = {}
    for name in ("tip", "root"):
        points_out[name] = [None] * n
        if name not in seen:
            continue
        idx, keep = seen[name], kept[name]
        yk, pk = y[idx][keep], ends[name][0][idx][keep]
        a = pk.mean(axis=0) - b * yk.mean()
        offset[name] = a
        residual = np.linalg.norm(pk - (a + np.outer(yk, b)), axis=1)
        # the common slope costs one parameter per coordinate shared between both lines
        dof = max(yk.size - (1 if len(seen) == 2 else 2), 1)
        scatter = math.sqrt(float(np.sum(residual**2)) / dof)
        scatter_out[name] = scatter
        lever = [1.0 / yk.size + float((v - yk.mean()) ** 2) / sxx * weight[name] for v in y[idx]]
        se_out[name] = scatter * math.sqrt(max(lever))
        for i in idx.tolist():
            points_out[name][i] = _vec(a + b * y[i])
    length = float(np.linalg.norm(offset["tip"] - offset["root"])) if len(offset) == 2 else None
    left = {
        name: tuple(int(i) for i in seen[name][~kept[name]]) if name in seen else ()
        for name in ("tip", "root")
    }
    return SweepEnds(
        tuple(points_out["tip"]),
        tuple(points_out["root"]),
        _vec(b),
        length,
        scatter_out["tip"],
        scatter_out["root"],
        se_out["tip"],
        se_out["root"],
        left["tip"],
        left["root"],
        int(kept["tip"].sum()) if "tip" in kept else 0,
        int(kept["root"].sum()) if "root" in kept else 0,
    )
