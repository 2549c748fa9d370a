"""The one volume type: a CT slice stack with its voxel-to-patient geometry in millimetres.

Index order is ``(slice, row, col)`` everywhere in needlect:

* ``slice`` runs along the slice normal ``n = r x c`` in ascending position (never by
  InstanceNumber or file name);
* ``row`` increases down the image, along the DICOM *column* direction cosine
  (ImageOrientationPatient[3:6]);
* ``col`` increases across the image, along the DICOM *row* direction cosine
  (ImageOrientationPatient[0:3]).

Patient coordinates are DICOM LPS millimetres.  ``patient_from_voxel`` maps homogeneous
``(slice, row, col, 1)`` to LPS mm.  Its slice column is built from the slice positions (first to
last ImagePositionPatient), not from SliceThickness, so a gantry-tilted stack (positions sheared
relative to the orientation) keeps correct millimetre coordinates.  When the spacing is uneven the
matrix is only a least-squares summary; :meth:`CTVolume.voxel_to_patient` and
:meth:`CTVolume.patient_to_voxel` use the per-slice origins and stay exact either way.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class SeriesIdentity:
    """Who a volume is: the DICOM series it was assembled from and where it was found."""

    series_uid: str
    series_number: int | None = None
    frame_of_reference_uid: str | None = None
    folder: str = ""
    description: str = ""


def _read_only(a: FloatArray) -> FloatArray:
    """``a``, made read-only: a cached geometry property hands out the same array every time."""
    a.flags.writeable = False
    return a


def _thicknesses(values: ArrayLike | None, n_slices: int) -> FloatArray | None:
    """``values`` as a read-only array of ``n_slices`` positive thicknesses (mm), or None."""
    if values is None:
        return None
    a = np.array(values, dtype=np.float64).reshape(-1)
    if a.size != n_slices:
        raise ValueError(f"slice_thicknesses_mm has {a.size} entries for {n_slices} slices")
    if not bool(np.all(np.isfinite(a) & (a > 0))):
        raise ValueError("slice_thicknesses_mm must be positive numbers")
    return _read_only(a)


def _same_thicknesses(a: FloatArray | None, b: FloatArray | None) -> bool:
    return (a is None and b is None) or (a is not None and b is not None and np.array_equal(a, b))


def _unit(v: FloatArray) -> FloatArray:
    norm = float(np.linalg.norm(v))
    if norm == 0.0:
        raise ValueError("zero-length direction vector")
    return v / norm


@dataclass(frozen=True, eq=False)
class SliceGeometry:
    """Where a stack of slices lies: what a series' index finds from its headers and what its
    volume is built from (:func:`volume_from_geometry`), with the geometry derived from it.

    ``slice_origins_mm`` is ``(n_slices, 3)`` ImagePositionPatient in slice order, ``row_axis``
    and ``col_axis`` unit vectors (see :class:`CTVolume`), ``pixel_spacing_mm`` ``(row, col)``
    and ``slice_thickness_mm`` the nominal SliceThickness (None when not recorded);
    ``slice_thicknesses_mm`` each slice's own where the slices record it and it changes along
    the stack (else None).  The arrays are made read-only; use :meth:`normalized` to build one
    from raw directions.
    """

    slice_origins_mm: FloatArray
    row_axis: FloatArray
    col_axis: FloatArray
    pixel_spacing_mm: tuple[float, float]
    slice_thickness_mm: float | None
    slice_thicknesses_mm: FloatArray | None = None

    def __post_init__(self) -> None:
        for name in ("slice_origins_mm", "row_axis", "col_axis"):
            a = np.asarray(getattr(self, name), dtype=np.float64)
            a.flags.writeable = False
            object.__setattr__(self, name, a)
        object.__setattr__(
            self,
            "slice_thicknesses_mm",
            _thicknesses(self.slice_thicknesses_mm, self.slice_origins_mm.reshape(-1, 3).shape[0]),
        )

    @classmethod
    def normalized(
        cls,
        slice_origins_mm: ArrayLike,
        row_axis: ArrayLike,
        col_axis: ArrayLike,
        pixel_spacing_mm: tuple[float, float],
        slice_thickness_mm: float | None,
        slice_thicknesses_mm: ArrayLike | None = None,
    ) -> SliceGeometry:
        """The geometry with ``row_axis`` and ``col_axis`` made unit vectors, as
        :class:`CTVolume` takes them; raises ValueError where :class:`CTVolume` does."""
        origins = np.asarray(slice_origins_mm, dtype=np.float64).reshape(-1, 3)
        row = _unit(np.asarray(row_axis, dtype=np.float64).reshape(3))
        col = _unit(np.asarray(col_axis, dtype=np.float64).reshape(3))
        if abs(float(row @ col)) > 1e-3:
            raise ValueError("row_axis and col_axis are not orthogonal")
        sr, sc = (float(s) for s in pixel_spacing_mm)
        if not (sr > 0 and sc > 0):
            raise ValueError(f"pixel spacing must be positive, got {pixel_spacing_mm}")
        thicknesses = None if slice_thicknesses_mm is None else np.asarray(slice_thicknesses_mm)
        return cls(origins, row, col, (sr, sc), slice_thickness_mm, thicknesses)

    # (the geometry is immutable, so what is derived from it is computed once, on first use)
    @property
    def n_slices(self) -> int:
        return int(self.slice_origins_mm.shape[0])

    @cached_property
    def slice_normal(self) -> FloatArray:
        """Unit normal of the slice planes: DICOM row cosine x column cosine (``col x row``)."""
        return _read_only(_unit(np.cross(self.col_axis, self.row_axis)))

    @cached_property
    def slice_positions_mm(self) -> FloatArray:
        """ImagePositionPatient of each slice projected on the slice normal (ascending)."""
        return _read_only(np.asarray(self.slice_origins_mm @ self.slice_normal, dtype=np.float64))

    @cached_property
    def slice_spacing_mm(self) -> float:
        """Median distance between neighbouring slices along the normal (0 for one slice)."""
        pos = self.slice_positions_mm
        if pos.size < 2:
            return 0.0
        return float(np.median(np.diff(pos)))

    @cached_property
    def slice_length_mm(self) -> FloatArray:
        """Per slice, the length of the stack along the normal it stands for: half the distance
        between its neighbours (to its one neighbour at either end; the nominal thickness, else
        1 mm, for a single slice).  The spacing on an evenly spaced stack."""
        pos = self.slice_positions_mm
        if pos.size < 2:
            return _read_only(np.full(pos.size, float(self.slice_thickness_mm or 1.0)))
        length = np.empty_like(pos)
        length[1:-1] = 0.5 * (pos[2:] - pos[:-2])
        length[0], length[-1] = pos[1] - pos[0], pos[-1] - pos[-2]
        return _read_only(np.asarray(length, dtype=np.float64))

    @cached_property
    def uniform_spacing(self) -> bool:
        """True when every slice step matches the median within 1 % (and 0.01 mm)."""
        pos = self.slice_positions_mm
        if pos.size < 3:
            return True
        steps = np.diff(pos)
        tol = max(0.01, 0.01 * abs(self.slice_spacing_mm))
        return bool(np.all(np.abs(steps - self.slice_spacing_mm) <= tol))

    @cached_property
    def slice_step_mm(self) -> FloatArray:
        """Mean step in LPS mm from one slice origin to the next (includes any gantry shear)."""
        o = self.slice_origins_mm
        if o.shape[0] < 2:
            return _read_only(self.slice_normal * float(self.slice_thickness_mm or 1.0))
        return _read_only(np.asarray((o[-1] - o[0]) / (o.shape[0] - 1), dtype=np.float64))

    @cached_property
    def gantry_tilt_deg(self) -> float:
        """Angle between the slice step and the slice normal (0 for an ordinary axial stack)."""
        if self.n_slices < 2:
            return 0.0
        step = _unit(self.slice_step_mm)
        cosang = float(np.clip(abs(step @ self.slice_normal), -1.0, 1.0))
        return float(np.degrees(np.arccos(cosang)))

    @cached_property
    def patient_from_voxel(self) -> FloatArray:
        """4x4 matrix taking homogeneous ``(slice, row, col, 1)`` to LPS mm.

        Exact for evenly spaced stacks (including gantry tilt); for uneven spacing it is the
        least-squares affine through the slice origins and :attr:`uniform_spacing` is False.
        """
        sr, sc = self.pixel_spacing_mm
        m = np.eye(4)
        o = self.slice_origins_mm
        if o.shape[0] >= 2:
            idx = np.arange(o.shape[0], dtype=np.float64)
            design = np.stack([idx, np.ones_like(idx)], axis=1)
            coef, *_ = np.linalg.lstsq(design, o, rcond=None)
            step, origin = coef[0], coef[1]
        else:
            step, origin = self.slice_step_mm, o[0]
        m[:3, 0] = step
        m[:3, 1] = self.row_axis * sr
        m[:3, 2] = self.col_axis * sc
        m[:3, 3] = origin
        return _read_only(m)

    def same_as(self, other: SliceGeometry) -> bool:
        """Whether ``other`` holds the same numbers (every origin, axis, spacing, thickness)."""
        return (
            self.pixel_spacing_mm == other.pixel_spacing_mm
            and self.slice_thickness_mm == other.slice_thickness_mm
            and _same_thicknesses(self.slice_thicknesses_mm, other.slice_thicknesses_mm)
            and np.array_equal(self.slice_origins_mm, other.slice_origins_mm)
            and np.array_equal(self.row_axis, other.row_axis)
            and np.array_equal(self.col_axis, other.col_axis)
        )


@dataclass(frozen=True, eq=False)
class CTVolume:
    """A CT volume in Hounsfield units with its geometry.

    Attributes
    ----------
    hu:
        float32 array ``(slice, row, col)`` in HU; read-only.  Padding voxels
        (PixelPaddingValue) are already replaced by air (-1024 HU or the rescaled minimum).
    slice_origins_mm:
        ``(n_slices, 3)`` ImagePositionPatient of every slice (LPS mm), in slice order.
    row_axis:
        unit vector (LPS) along which the *row index* increases (IOP[3:6]).
    col_axis:
        unit vector (LPS) along which the *column index* increases (IOP[0:3]).
    pixel_spacing_mm:
        ``(row_spacing, col_spacing)``: DICOM PixelSpacing, the distance between rows and
        between columns.
    slice_thickness_mm:
        nominal reconstructed thickness (SliceThickness), or ``None`` when not recorded.  Not
        used for geometry.  On a stack reconstructed in parts of different thickness, the
        median of the slices'.
    slice_thicknesses_mm:
        each slice's own SliceThickness where it changes along the stack, else ``None``.
    identity:
        the series this volume came from.
    source_files:
        the file each slice came from (one entry per slice; repeated for multi-frame files).
    warnings:
        human-readable warnings raised while loading (gaps, skipped scouts, tilt, ...).
    integer_hu:
        every value is a whole number of HU, as a scanner stores them (the DICOM loader sets it
        when every slice's stored integers are rescaled by an integer slope and intercept); the
        detector then computes in int16, which is exact for such data.
    """

    hu: NDArray[np.float32]
    slice_origins_mm: FloatArray
    row_axis: FloatArray
    col_axis: FloatArray
    pixel_spacing_mm: tuple[float, float]
    slice_thickness_mm: float | None
    identity: SeriesIdentity
    source_files: tuple[str, ...] = ()
    warnings: tuple[str, ...] = field(default_factory=tuple)
    integer_hu: bool = False
    slice_thicknesses_mm: FloatArray | None = None

    def __post_init__(self) -> None:
        hu = np.asarray(self.hu)
        if hu.ndim != 3:
            raise ValueError(f"hu must be 3-D (slice, row, col), got shape {hu.shape}")
        if hu.dtype != np.float32:
            hu = hu.astype(np.float32)
        if hu.flags.writeable:
            hu = hu.view()
            hu.flags.writeable = False
        origins = np.asarray(self.slice_origins_mm, dtype=np.float64).reshape(-1, 3)
        if origins.shape[0] != hu.shape[0]:
            raise ValueError(
                f"slice_origins_mm has {origins.shape[0]} rows for {hu.shape[0]} slices"
            )
        row_axis = _unit(np.asarray(self.row_axis, dtype=np.float64).reshape(3))
        col_axis = _unit(np.asarray(self.col_axis, dtype=np.float64).reshape(3))
        if abs(float(row_axis @ col_axis)) > 1e-3:
            raise ValueError("row_axis and col_axis are not orthogonal")
        if self.source_files and len(self.source_files) != hu.shape[0]:
            raise ValueError(
                f"source_files has {len(self.source_files)} entries for {hu.shape[0]} slices"
            )
        sr, sc = (float(s) for s in self.pixel_spacing_mm)
        if not (sr > 0 and sc > 0):
            raise ValueError(f"pixel spacing must be positive, got {self.pixel_spacing_mm}")
        origins.flags.writeable = False
        row_axis.flags.writeable = False
        col_axis.flags.writeable = False
        object.__setattr__(self, "hu", hu)
        object.__setattr__(self, "slice_origins_mm", origins)
        object.__setattr__(self, "row_axis", row_axis)
        object.__setattr__(self, "col_axis", col_axis)
        object.__setattr__(self, "pixel_spacing_mm", (sr, sc))
        object.__setattr__(self, "warnings", tuple(self.warnings))
        object.__setattr__(self, "source_files", tuple(self.source_files))
        object.__setattr__(
            self, "slice_thicknesses_mm", _thicknesses(self.slice_thicknesses_mm, hu.shape[0])
        )

    # ------------------------------------------------------------------ geometry
    @property
    def shape(self) -> tuple[int, int, int]:
        s, r, c = self.hu.shape
        return int(s), int(r), int(c)

    @property
    def n_slices(self) -> int:
        return self.shape[0]

    @cached_property
    def geometry(self) -> SliceGeometry:
        """Where the slices lie (the same arrays as the volume's own attributes)."""
        return SliceGeometry(
            self.slice_origins_mm,
            self.row_axis,
            self.col_axis,
            self.pixel_spacing_mm,
            self.slice_thickness_mm,
            self.slice_thicknesses_mm,
        )

    @property
    def slice_normal(self) -> FloatArray:
        """Unit normal of the slice planes (:attr:`SliceGeometry.slice_normal`)."""
        return self.geometry.slice_normal

    @property
    def slice_positions_mm(self) -> FloatArray:
        """Slice positions along the normal (:attr:`SliceGeometry.slice_positions_mm`)."""
        return self.geometry.slice_positions_mm

    @property
    def slice_spacing_mm(self) -> float:
        """Median slice step along the normal (:attr:`SliceGeometry.slice_spacing_mm`)."""
        return self.geometry.slice_spacing_mm

    @property
    def slice_length_mm(self) -> FloatArray:
        """Per slice, the stack length it stands for (:attr:`SliceGeometry.slice_length_mm`)."""
        return self.geometry.slice_length_mm

    @property
    def uniform_spacing(self) -> bool:
        """Evenly spaced slices (:attr:`SliceGeometry.uniform_spacing`)."""
        return self.geometry.uniform_spacing

    @property
    def slice_step_mm(self) -> FloatArray:
        """Mean step between slice origins (:attr:`SliceGeometry.slice_step_mm`)."""
        return self.geometry.slice_step_mm

    @property
    def gantry_tilt_deg(self) -> float:
        """Gantry tilt (:attr:`SliceGeometry.gantry_tilt_deg`)."""
        return self.geometry.gantry_tilt_deg

    @property
    def patient_from_voxel(self) -> FloatArray:
        """4x4 voxel-to-LPS matrix (:attr:`SliceGeometry.patient_from_voxel`)."""
        return self.geometry.patient_from_voxel

    def _origin_at(self, s: FloatArray) -> FloatArray:
        """Slice origin (LPS mm) at fractional slice indices ``s``, linear between slices."""
        o = self.slice_origins_mm
        n = o.shape[0]
        if n == 1:
            return o[0] + np.outer(s, self.slice_step_mm)
        s = np.asarray(s, dtype=np.float64)
        i0 = np.clip(np.floor(s).astype(np.int64), 0, n - 2)
        frac = (s - i0)[:, None]
        return np.asarray(o[i0] + frac * (o[i0 + 1] - o[i0]), dtype=np.float64)

    def voxel_to_patient(self, ijk: ArrayLike) -> FloatArray:
        """Map ``(..., 3)`` voxel coordinates ``(slice, row, col)`` (fractional) to LPS mm."""
        v = np.asarray(ijk, dtype=np.float64)
        flat = v.reshape(-1, 3)
        sr, sc = self.pixel_spacing_mm
        out = (
            self._origin_at(flat[:, 0])
            + np.outer(flat[:, 1] * sr, self.row_axis)
            + np.outer(flat[:, 2] * sc, self.col_axis)
        )
        return out.reshape(v.shape)

    def voxel_indices_to_patient(self, ijk: NDArray[np.integer[Any]]) -> FloatArray:
        """:meth:`voxel_to_patient` of whole voxel indices ``(M, 3)`` (the same numbers, bit for
        bit), with each slice's origin looked up instead of interpolated per voxel."""
        idx = np.asarray(ijk).reshape(-1, 3)
        sr, sc = self.pixel_spacing_mm
        return np.asarray(
            self._slice_origin_table[idx[:, 0]]
            + np.outer(idx[:, 1].astype(np.float64) * sr, self.row_axis)
            + np.outer(idx[:, 2].astype(np.float64) * sc, self.col_axis),
            dtype=np.float64,
        )

    @cached_property
    def _slice_origin_table(self) -> FloatArray:
        # _origin_at of every whole slice index, as voxel_to_patient computes it (the last
        # slice's origin is interpolated from the one before it, exactly as there)
        return _read_only(self._origin_at(np.arange(self.n_slices, dtype=np.float64)))

    def voxel_grid_to_patient(self, lo: ArrayLike, hi: ArrayLike) -> FloatArray:
        """LPS mm of every voxel of the block ``lo..hi`` (inclusive ``(slice, row, col)``
        indices), ``(M, 3)`` in raster order: :meth:`voxel_to_patient` of that grid, built by
        broadcasting (a block around a needle has a million voxels)."""
        k0, r0, c0 = (int(v) for v in np.asarray(lo).reshape(3))
        k1, r1, c1 = (int(v) for v in np.asarray(hi).reshape(3))
        sr, sc = self.pixel_spacing_mm
        rows = np.arange(r0, r1 + 1, dtype=np.float64) * sr
        cols = np.arange(c0, c1 + 1, dtype=np.float64) * sc
        origins = self._origin_at(np.arange(k0, k1 + 1, dtype=np.float64))
        out = (
            origins[:, None, None, :]
            + rows[None, :, None, None] * self.row_axis
            + cols[None, None, :, None] * self.col_axis
        )
        return out.reshape(-1, 3)

    def patient_to_voxel(self, xyz: ArrayLike) -> FloatArray:
        """Map ``(..., 3)`` LPS mm points to fractional voxel coordinates ``(slice, row, col)``."""
        p = np.asarray(xyz, dtype=np.float64)
        flat = p.reshape(-1, 3)
        pos = self.slice_positions_mm
        d = flat @ self.slice_normal
        n = pos.size
        if n == 1:
            step = float(self.slice_step_mm @ self.slice_normal)
            s = (d - pos[0]) / step
        else:
            i0 = np.clip(np.searchsorted(pos, d) - 1, 0, n - 2)
            s = i0 + (d - pos[i0]) / (pos[i0 + 1] - pos[i0])
        rel = flat - self._origin_at(s)
        sr, sc = self.pixel_spacing_mm
        r = rel @ self.row_axis / sr
        c = rel @ self.col_axis / sc
        return np.stack([s, r, c], axis=-1).reshape(p.shape)

    def with_warnings(self, *extra: str) -> CTVolume:
        """A copy with more loading warnings appended."""
        from dataclasses import replace

        return replace(self, warnings=(*self.warnings, *extra))


def volume_from_geometry(
    hu: NDArray[np.float32],
    geometry: SliceGeometry,
    identity: SeriesIdentity,
    *,
    source_files: tuple[str, ...] = (),
    warnings: tuple[str, ...] = (),
    integer_hu: bool = False,
) -> CTVolume:
    """The :class:`CTVolume` of ``hu`` (one image per slice of ``geometry``) where
    ``geometry`` says its slices lie."""
    return CTVolume(
        hu=hu,
        slice_origins_mm=geometry.slice_origins_mm,
        row_axis=geometry.row_axis,
        col_axis=geometry.col_axis,
        pixel_spacing_mm=geometry.pixel_spacing_mm,
        slice_thickness_mm=geometry.slice_thickness_mm,
        identity=identity,
        source_files=source_files,
        warnings=warnings,
        integer_hu=integer_hu,
        slice_thicknesses_mm=geometry.slice_thicknesses_mm,
    )


def from_affine(
    hu: ArrayLike,
    patient_from_voxel: ArrayLike,
    identity: SeriesIdentity,
    *,
    slice_thickness_mm: float | None = None,
    source_files: tuple[str, ...] = (),
    warnings: tuple[str, ...] = (),
) -> CTVolume:
    """Build a :class:`CTVolume` from an HU array and a 4x4 voxel->patient matrix.

    The matrix's row and column columns must be orthogonal; the slice column may be sheared
    (gantry tilt) and sets the slice spacing.  An integer ``hu`` array makes an
    ``integer_hu`` volume.
    """
    m = np.asarray(patient_from_voxel, dtype=np.float64)
    if m.shape != (4, 4):
        raise ValueError(f"patient_from_voxel must be 4x4, got {m.shape}")
    arr = np.asarray(hu)
    n = arr.shape[0]
    row_vec, col_vec = m[:3, 1], m[:3, 2]
    sr, sc = float(np.linalg.norm(row_vec)), float(np.linalg.norm(col_vec))
    origins = m[:3, 3][None, :] + np.arange(n, dtype=np.float64)[:, None] * m[:3, 0][None, :]
    row_axis, col_axis = row_vec / sr, col_vec / sc
    normal = np.cross(col_axis, row_axis)
    if float(m[:3, 0] @ normal) < 0:
        raise ValueError("the slice column of patient_from_voxel points against col x row")
    return CTVolume(
        hu=np.asarray(arr, dtype=np.float32),
        slice_origins_mm=origins,
        row_axis=row_axis,
        col_axis=col_axis,
        pixel_spacing_mm=(sr, sc),
        slice_thickness_mm=slice_thickness_mm,
        identity=identity,
        source_files=source_files,
        warnings=warnings,
        integer_hu=arr.dtype.kind in "iu",
    )
