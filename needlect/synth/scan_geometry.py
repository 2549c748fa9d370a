"""The slice stack that images a phantom (pure): :class:`ScanGeometry`.

:class:`ScanGeometry` builds the slice planes of an axial or gantry-tilted stack.  The table
moves along +z by ``slice_spacing_mm`` per slice; with a gantry tilt ``tau`` the image plane
is rotated about the x axis: ``row_axis = (0, cos tau, sin tau)``, ``col_axis = (1, 0, 0)``,
so the stack is sheared (positions step along z, the plane normal is
``(0, -sin tau, cos tau)``), and the distance between planes along their normal is
``slice_spacing_mm * cos tau``.  A positive tilt makes the slice step lean along +row_axis,
which is also the sign the DICOM writer puts in GantryDetectorTilt.  Slice thickness (the
SSP's FWHM along the normal) is independent of the spacing, so overlapping (spacing <
thickness) and gapped (spacing > thickness) stacks exist.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from needlect.synth.phantom import FloatArray


@dataclass(frozen=True)
class ScanGeometry:
    """An axial or gantry-tilted slice stack (see the module docstring for the frame).

    Attributes
    ----------
    rows, cols:
        image size in pixels.
    pixel_mm:
        ``(row_spacing, col_spacing)`` in mm (DICOM PixelSpacing order).
    slice_thickness_mm:
        nominal thickness: the FWHM of the slice sensitivity profile along the plane normal.
    slice_spacing_mm:
        table increment along +z between consecutive slices (defaults to the thickness).
    n_slices:
        number of slices.
    z_start_mm:
        z of the first slice's image centre.
    gantry_tilt_deg:
        rotation of the image plane about the x axis (0 for an axial stack).
    center_xy_mm:
        LPS (x, y) of the image centre (the isocentre).
    """

    rows: int = 512
    cols: int = 512
    pixel_mm: tuple[float, float] = (0.8, 0.8)
    slice_thickness_mm: float = 2.5
    slice_spacing_mm: float | None = None
    n_slices: int = 16
    z_start_mm: float = 0.0
    gantry_tilt_deg: float = 0.0
    center_xy_mm: tuple[float, float] = (0.0, 0.0)

    def __post_init__(self) -> None:
        px = np.broadcast_to(np.asarray(self.pixel_mm, dtype=np.float64), (2,))
        object.__setattr__(self, "pixel_mm", (float(px[0]), float(px[1])))
        if self.slice_spacing_mm is None:
            object.__setattr__(self, "slice_spacing_mm", float(self.slice_thickness_mm))
        checks: list[tuple[bool, str]] = [
            (int(self.rows) >= 1 and int(self.cols) >= 1, f"rows/cols {self.rows}x{self.cols}"),
            (bool(np.all(px > 0)) and bool(np.all(np.isfinite(px))), f"pixel_mm {self.pixel_mm}"),
            (self.slice_thickness_mm > 0, f"slice_thickness_mm {self.slice_thickness_mm}"),
            (self.spacing_mm > 0, f"slice_spacing_mm {self.slice_spacing_mm}"),
            (int(self.n_slices) >= 1, f"n_slices {self.n_slices}"),
            (abs(self.gantry_tilt_deg) < 45.0, f"gantry_tilt_deg {self.gantry_tilt_deg}"),
        ]
        for ok, what in checks:
            if not ok:
                raise ValueError(f"invalid scan geometry: {what}")

    @property
    def spacing_mm(self) -> float:
        """Table increment along z between slices (never None after construction)."""
        return float(self.slice_spacing_mm or self.slice_thickness_mm)

    @property
    def normal_spacing_mm(self) -> float:
        """Distance between neighbouring slice planes along their normal."""
        return self.spacing_mm * float(np.cos(np.radians(self.gantry_tilt_deg)))

    @property
    def col_axis(self) -> FloatArray:
        return np.array([1.0, 0.0, 0.0])

    @property
    def row_axis(self) -> FloatArray:
        t = np.radians(self.gantry_tilt_deg)
        return np.array([0.0, np.cos(t), np.sin(t)])

    @property
    def normal(self) -> FloatArray:
        """Unit slice normal ``col_axis x row_axis`` (points towards +z)."""
        return np.cross(self.col_axis, self.row_axis)

    @property
    def fov_mm(self) -> tuple[float, float]:
        """Field of view (height along rows, width along cols) in mm."""
        return self.rows * self.pixel_mm[0], self.cols * self.pixel_mm[1]

    @property
    def slice_centers_mm(self) -> FloatArray:
        """``(n, 3)`` image centre of every slice (LPS mm)."""
        z = self.z_start_mm + self.spacing_mm * np.arange(self.n_slices, dtype=np.float64)
        cx, cy = self.center_xy_mm
        return np.stack([np.full_like(z, cx), np.full_like(z, cy), z], axis=1)

    @property
    def slice_origins_mm(self) -> FloatArray:
        """``(n, 3)`` ImagePositionPatient (centre of the first pixel) of every slice."""
        sr, sc = self.pixel_mm
        half = ((self.cols - 1) / 2.0) * sc * self.col_axis + (
            (self.rows - 1) / 2.0
        ) * sr * self.row_axis
        return self.slice_centers_mm - half[None, :]

    @property
    def z_range_mm(self) -> tuple[float, float]:
        """z of the first and last slice centres."""
        return self.z_start_mm, self.z_start_mm + self.spacing_mm * (self.n_slices - 1)

    def pixel_xy_mm(self, supersample: int = 1) -> tuple[FloatArray, FloatArray, FloatArray]:
        """LPS (x, y, z - z_centre) of sub-pixel sample points of one slice.

        Returns three arrays of shape ``(rows * s, cols * s)`` (``s = supersample``): sample
        centres on a regular ``s x s`` grid inside each pixel.  Because the tilt is about x,
        (x, y) are the same for every slice; only z shifts by the slice's table position.
        """
        s = int(supersample)
        sr, sc = self.pixel_mm
        sub = (np.arange(s) + 0.5) / s - 0.5
        r = (np.arange(self.rows)[:, None] + sub[None, :]).reshape(-1) - (self.rows - 1) / 2.0
        c = (np.arange(self.cols)[:, None] + sub[None, :]).reshape(-1) - (self.cols - 1) / 2.0
        rr, cc = np.meshgrid(r * sr, c * sc, indexing="ij")
        cx, cy = self.center_xy_mm
        x = cx + cc * self.col_axis[0]
        y = cy + rr * self.row_axis[1]
        dz = rr * self.row_axis[2]
        return x, y, dz
