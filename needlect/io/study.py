"""A study's records: :class:`Study` (a validated ``study.toml``, see
:mod:`~needlect.io.manifest`), its :class:`Scan` entries, what a series must tell of itself to be
matched to one (:class:`SeriesLike`), a :class:`ResolvedScan` (a scan and the one series it
names), and the defaults the records carry.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

KINDS = ("offset-sweep", "mount-sweep", "position-check", "posture-check")
DEFAULT_TOLERANCE_MM = 2.5
DEFAULT_TOLERANCE_DEG = math.degrees(math.asin(2.5 / 100.0))  # eq. 25: 1.4325...
#: the needle's outer diameter where the manifest gives a bevel but no diameter (18 G)
DEFAULT_NEEDLE_DIAMETER_MM = 1.27


def bevel_face_mm(diameter_mm: float, bevel_deg: float | None) -> float:
    """How far back along the axis a needle's bevelled face reaches from its point:
    ``diameter / tan(bevel)`` (2.7 mm for an 18 G needle at 25°); 0 when cut square (90°) or
    not given."""
    if bevel_deg is None or bevel_deg >= 90.0:
        return 0.0
    return float(diameter_mm / math.tan(math.radians(bevel_deg)))


@dataclass(frozen=True)
class Scan:
    """One ``[[scan]]`` entry.  ``index`` is 0-based; messages show ``index + 1``."""

    index: int
    line: int | None
    path: str | None = None
    series_uid: str | None = None
    series_number: int | None = None
    y_w_mm: float | None = None
    ideal_direction_ct: tuple[float, float, float] | None = None
    #: a mount sweep's commanded robot-world position besides y_w_mm (mm)
    x_w_mm: float | None = None
    z_w_mm: float | None = None
    commanded_d_mm: tuple[float, float, float] | None = None
    phi_a_deg: float | None = None
    phi_b_deg: float | None = None
    label: str | None = None

    @property
    def key(self) -> str:
        """How the manifest names this scan's series, for messages."""
        if self.path is not None:
            return f"path = {self.path!r}"
        if self.series_uid is not None:
            return f"series_uid = {self.series_uid!r}"
        return f"series_number = {self.series_number}"

    @property
    def where(self) -> str:
        line = f", line {self.line}" if self.line is not None else ""
        return f"[[scan]] #{self.index + 1}{line}"


@dataclass(frozen=True)
class Study:
    """A validated study manifest."""

    root: Path
    manifest_path: Path
    manifest_sha256: str
    kind: str
    scans: tuple[Scan, ...]
    description: str = ""
    tolerance_mm: float = DEFAULT_TOLERANCE_MM
    tolerance_deg: float = DEFAULT_TOLERANCE_DEG
    #: the needle's bevel: the angle of its face to the axis (90: cut square; None: not given)
    needle_bevel_deg: float | None = None
    needle_diameter_mm: float = DEFAULT_NEEDLE_DIAMETER_MM

    @property
    def bevel_face_mm(self) -> float:
        """How far back along the axis the needle's bevelled face reaches from its point
        (:func:`bevel_face_mm`; 0 when cut square or not given)."""
        return bevel_face_mm(self.needle_diameter_mm, self.needle_bevel_deg)


class SeriesLike(Protocol):
    """What resolution needs to know of a series (``needlect.io.series.SeriesInfo`` fits)."""

    @property
    def series_uid(self) -> str: ...
    @property
    def series_number(self) -> int | None: ...
    @property
    def files(self) -> tuple[str, ...]: ...


@dataclass(frozen=True)
class ResolvedScan:
    """A manifest scan and the one series it names."""

    scan: Scan
    series: Any  # needlect.io.series.SeriesInfo (kept loose to avoid an import cycle)
