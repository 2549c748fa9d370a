"""The needle's ends as the whole sweep places them (pure): :func:`sweep_ends`.

An offset sweep translates one needle along y_W without turning it (the paper's premise, which
the motion check and the sweep's consistency check test).  Its root and its tip therefore each
move on a straight line in y_W, and the two lines are parallel: ``root(y) = a_root + b·y`` and
``tip(y) = a_tip + b·y``, ``b`` the CT's motion per mm of y_W and ``a_tip - a_root`` the needle
itself (its length and direction).  A mount sweep translates it along two or three of the
robot's axes: each end is then affine in the commanded position, ``a + p·B``, with one ``B``
for both ends.  A scan's own tip carries what lies around it in that scan (bone, a skin edge, a
streak; on thick slices the needle's place within a pixel column), which changes from scan to
scan as the needle moves through the body; the lines fitted through every scan's ends average
those errors out.

The fit, per end (tips, roots) in view:

1. each end's own line in the positions, trimming the end furthest off while it lies beyond
   :data:`~needlect.calibrate.checks.CONSISTENCY_SIGMAS` of the rest's scatter and at least
   :data:`~needlect.calibrate.checks.CONSISTENCY_MIN_MM` (the consistency check's rule:
   :func:`~needlect.calibrate.checks.trimmed_line`);
2. the kept ends of both lines by weighted least squares with one common slope, each end's
   weight the inverse square of its scatter about its own line (the roots in the air usually
   scatter a tenth of the tips in bone, and then give the slope);
3. each scan's end is the line's point at its position.

An end needs :data:`MIN_ENDS` scans with it in view (and three more than the positions' axes),
at three or more places along every axis; an end at the edge of the field of view or the stack
(not the needle's end) neither places a line nor gets a point.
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

    #: per scan given: the line's tip and root at its position (mm, CT), None where that end is
    #: out of view, the scan is not used, or too few scans place the line
    tips_mm: tuple[Vector | None, ...]
    roots_mm: tuple[Vector | None, ...]
    #: the position axes, by name (``y_w_mm`` alone for an offset sweep)
    axes: tuple[str, ...]
    #: the lines' common motion in the CT per mm of each axis (a vector an axis), () without a
    #: line
    steps_per_mm: tuple[Vector, ...]
    #: the distance between the lines (mm): the needle's visible length, None without both
    length_mm: float | None
    #: RMS distance of the kept ends from the fitted lines (mm), None without the line
    tip_scatter_mm: float | None
    root_scatter_mm: float | None
    #: the largest standard error of a line's point over the scans (mm; the scatter, spread
    #: over the kept ends and the positions' lever), None without the line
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


def _spans(positions: FloatArray) -> bool:
    """Whether the positions tell every axis apart: three or more places along each, and no
    axis a combination of the others."""
    if any(np.unique(np.round(col, 3)).size < 3 for col in positions.T):
        return False
    centred = positions - positions.mean(axis=0)
    return bool(np.linalg.matrix_rank(centred) == positions.shape[1])


def sweep_ends(
    positions_mm: ArrayLike,
    tips_mm: Sequence[ArrayLike],
    roots_mm: Sequence[ArrayLike],
    tip_in_view: Sequence[bool],
    root_in_view: Sequence[bool],
    use: Sequence[bool] | None = None,
    axes: Sequence[str] = ("y_w_mm",),
) -> SweepEnds:
    """Fit the sweep's tip and root lines (module docstring) to the scans' ends:
    ``positions_mm`` the commanded positions (y_W per scan, or a row of axes per scan),
    ``tips_mm``/``roots_mm`` the measured ends (CT mm), ``*_in_view`` False where that end lies
    at the edge of the field of view or the stack, ``use`` False for a scan left out (one that
    contradicts the sweep), ``axes`` the positions' axes by name."""
    n = len(tips_mm)
    pos = np.asarray(positions_mm, dtype=np.float64).reshape(n, -1)
    k = pos.shape[1]
    if len(axes) != k:
        raise ValueError(f"{k} position axes, named {tuple(axes)}")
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
        finite = np.all(np.isfinite(points[idx]), axis=1) & np.all(np.isfinite(pos[idx]), axis=1)
        idx = idx[finite]
        if idx.size < max(MIN_ENDS, k + 3) or not _spans(pos[idx]):
            continue
        keep = trimmed_line(pos[idx] if k > 1 else pos[idx, 0], points[idx])
        if not _spans(pos[idx][keep]):
            continue
        design = np.column_stack([np.ones(int(keep.sum())), pos[idx][keep]])
        coef, *_ = np.linalg.lstsq(design, points[idx][keep], rcond=None)
        own = np.linalg.norm(points[idx][keep] - design @ coef, axis=1)
        scatter = math.sqrt(float(np.sum(own**2)) / max(int(keep.sum()) - 1 - k, 1))
        seen[name], kept[name] = idx, keep
        weight[name] = 1.0 / max(scatter, MIN_SCATTER_MM) ** 2
    if not seen:
        none: tuple[Vector | None, ...] = (None,) * n
        return SweepEnds(none, none, tuple(axes), (), None, None, None, None, None, (), (), 0, 0)
    # the common slope: each end's points centred on their own means, weighted
    normal = np.zeros((k, k))
    moment = np.zeros((k, 3))
    for name, idx in seen.items():
        pk, ek = pos[idx][kept[name]], ends[name][0][idx][kept[name]]
        pc = pk - pk.mean(axis=0)
        normal += weight[name] * (pc.T @ pc)
        moment += weight[name] * (pc.T @ (ek - ek.mean(axis=0)))
    slope = np.linalg.solve(normal, moment)  # (k, 3): the CT's motion per mm of each axis
    normal_inv = np.linalg.inv(normal)
    points_out: dict[str, list[Vector | None]] = {"tip": [None] * n, "root": [None] * n}
    scatter_out: dict[str, float | None] = {"tip": None, "root": None}
    se_out: dict[str, float | None] = {"tip": None, "root": None}
    offset: dict[str, FloatArray] = {}
    for name, idx in seen.items():
        pk, ek = pos[idx][kept[name]], ends[name][0][idx][kept[name]]
        a = ek.mean(axis=0) - pk.mean(axis=0) @ slope
        offset[name] = a
        residual = np.linalg.norm(ek - (a + pk @ slope), axis=1)
        # the slope is shared between both lines: alone, a line pays for it by itself
        dof = max(pk.shape[0] - 1 - (k if len(seen) == 1 else 0), 1)
        scatter_out[name] = scatter = math.sqrt(float(np.sum(residual**2)) / dof)
        centred = pos[idx] - pk.mean(axis=0)
        lever = 1.0 / pk.shape[0] + weight[name] * np.einsum(
            "ij,jk,ik->i", centred, normal_inv, centred
        )
        se_out[name] = scatter * math.sqrt(float(lever.max()))
        for i in idx.tolist():
            points_out[name][i] = _vec(a + pos[i] @ slope)
    length = float(np.linalg.norm(offset["tip"] - offset["root"])) if len(offset) == 2 else None
    left = {
        name: tuple(int(i) for i in seen[name][~kept[name]]) if name in seen else ()
        for name in ("tip", "root")
    }
    return SweepEnds(
        tuple(points_out["tip"]),
        tuple(points_out["root"]),
        tuple(axes),
        tuple(_vec(row) for row in slope),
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
