"""The timelines a recording's plots lie on, by study kind.

A sweep's scans lie on its y_W: the sequence timeline :data:`TIMELINE_MM` (whole millimetres)
when every scan's y_W is a whole number of millimetres, otherwise :data:`TIMELINE_UM` (whole
micrometres), so that no two y_W positions collapse (:func:`sweep_timeline`).  A verification's
scans lie on :data:`TIMELINE_SCAN`, their 0-based manifest positions (the commanded motions
differ per kind of check, so the scan order is the one axis every check shares).
"""

from __future__ import annotations

from collections.abc import Sequence

TIMELINE_MM = "y_W_mm"
TIMELINE_UM = "y_W_um"
TIMELINE_SCAN = "scan"


def sweep_timeline(y_w_mm: Sequence[float]) -> tuple[str, float]:
    """The y_W timeline's name and its units per millimetre (see the module docstring)."""
    ys = [float(y) for y in y_w_mm]
    if all(abs(y - round(y)) < 1e-9 for y in ys):
        return TIMELINE_MM, 1.0
    return TIMELINE_UM, 1000.0
