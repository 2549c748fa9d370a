"""How a scan's volume and slice are made small and placed for display (numpy only, no Rerun).

A volume is cropped to the needle's bounding box plus :data:`CROP_MARGIN_MM` (:func:`crop_box`),
max-pooled by integer factors (:func:`downsample_factors`, :func:`max_pool`: a thin needle
survives) until it holds at most :data:`MAX_VOLUME_VOXELS` voxels, and placed in patient space by
the pooled grid's matrix (:func:`pooled_patient_from_voxel`, :func:`volume3d_transform`).  Slices
are shown through one fixed display window (:func:`window_to_uint8`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from needlect.volume import CTVolume

if TYPE_CHECKING:
    from needlect.detect import NeedleMeasurement

FloatArray = NDArray[np.float64]

#: Display window for the 2-D slices and the 3-D quad: bone and metal both show.
WINDOW_LEVEL_HU = 400.0
WINDOW_WIDTH_HU = 2000.0
#: Crop margin around the needle's voxels for the 3-D volume (mm, every direction).
CROP_MARGIN_MM = 40.0
#: At most this many voxels per scan volume (float16: 512 KiB).
MAX_VOLUME_VOXELS = 1 << 18


def window_to_uint8(
    hu: NDArray[Any], level: float = WINDOW_LEVEL_HU, width: float = WINDOW_WIDTH_HU
) -> NDArray[np.uint8]:
    """Map HU to 0..255 through a fixed display window (``level ± width/2``), clipping outside.

    Parameters
    ----------
    hu:
        any array of HU values.
    level, width:
        window centre and width in HU (``width > 0``).

    Returns
    -------
    numpy.ndarray
        uint8 array of the same shape: ``level - width/2`` and below -> 0, ``level + width/2``
        and above -> 255.
    """
    if not width > 0:
        raise ValueError(f"window width must be positive, got {width}")
    lo = level - 0.5 * width
    scaled = (np.asarray(hu, dtype=np.float64) - lo) * (255.0 / width)
    return np.asarray(np.clip(np.rint(scaled), 0, 255), dtype=np.uint8)


def crop_box(
    volume: CTVolume, points_mm: FloatArray | None, margin_mm: float = CROP_MARGIN_MM
) -> tuple[tuple[int, int], tuple[int, int], tuple[int, int]]:
    """Voxel index ranges ``[(s0, s1), (r0, r1), (c0, c1)]`` (half-open) around some points.

    The box holds every point plus ``margin_mm`` in every direction of patient space, clipped to
    the volume.  Without points (or with an empty set) it is the whole volume.
    """
    shape = volume.shape
    if points_mm is None or len(points_mm) == 0:
        return (0, shape[0]), (0, shape[1]), (0, shape[2])
    pts = np.asarray(points_mm, dtype=np.float64).reshape(-1, 3)
    lo_mm, hi_mm = pts.min(axis=0) - margin_mm, pts.max(axis=0) + margin_mm
    # the 8 corners of the padded patient box, in voxel coordinates
    corners = np.array(
        [
            [x, y, z]
            for x in (lo_mm[0], hi_mm[0])
            for y in (lo_mm[1], hi_mm[1])
            for z in (lo_mm[2], hi_mm[2])
        ]
    )
    vox = volume.patient_to_voxel(np.vstack([corners, pts]))
    lo = np.floor(vox.min(axis=0)).astype(np.int64)
    hi = np.ceil(vox.max(axis=0)).astype(np.int64) + 1
    out = []
    for axis in range(3):
        a = int(np.clip(lo[axis], 0, shape[axis] - 1))
        b = int(np.clip(hi[axis], a + 1, shape[axis]))
        out.append((a, b))
    return out[0], out[1], out[2]


def downsample_factors(
    shape: Sequence[int], spacing_mm: Sequence[float], max_voxels: int = MAX_VOLUME_VOXELS
) -> tuple[int, int, int]:
    """Integer pooling factors per axis so that the pooled grid holds at most ``max_voxels``.

    The axis whose pooled voxel is finest (in mm) is coarsened first, so voxels tend to cubes.
    """
    if max_voxels < 1:
        raise ValueError("max_voxels must be at least 1")
    factors = [1, 1, 1]
    spacing = [max(float(s), 1e-6) for s in spacing_mm]

    def count() -> int:
        return int(np.prod([math.ceil(n / f) for n, f in zip(shape, factors, strict=True)]))

    while count() > max_voxels:
        candidates = [a for a in range(3) if math.ceil(shape[a] / factors[a]) > 1]
        finest = min(spacing[a] * factors[a] for a in candidates)
        # coarsen every axis that ties for the finest together (keeps square pixels square)
        for a in candidates:
            if spacing[a] * factors[a] <= finest * 1.001:
                factors[a] += 1
    return factors[0], factors[1], factors[2]


def max_pool(arr: NDArray[Any], factors: Sequence[int]) -> NDArray[Any]:
    """Block maximum over ``factors`` (partial blocks at the far edges included)."""
    out = np.asarray(arr)
    for axis, f in enumerate(factors):
        if f <= 1:
            continue
        n = out.shape[axis]
        pad = (-n) % f
        if pad:
            widths = [(0, 0)] * out.ndim
            widths[axis] = (0, pad)
            out = np.pad(out, widths, mode="edge")
        new_shape = (*out.shape[:axis], out.shape[axis] // f, f, *out.shape[axis + 1 :])
        out = out.reshape(new_shape).max(axis=axis + 1)
    return out


def pooled_patient_from_voxel(
    patient_from_voxel: FloatArray, start: Sequence[int], factors: Sequence[int]
) -> FloatArray:
    """The 4x4 voxel->patient matrix of a cropped, pooled grid.

    A pooled voxel ``k`` along an axis covers original indices ``start + f·k ... start + f·k +
    f - 1``; its centre is at original index ``start + f·k + (f - 1)/2``.
    """
    sub = np.eye(4)
    for axis in range(3):
        f = float(factors[axis])
        sub[axis, axis] = f
        sub[axis, 3] = float(start[axis]) + 0.5 * (f - 1.0)
    return np.asarray(patient_from_voxel @ sub, dtype=np.float64)


def volume3d_transform(patient_from_grid: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``(mat3x3, translation)`` that place a ``Volume3D`` of a ``(slice, row, col)`` grid.

    ``Volume3D`` values are ordered ``[z, y, x]`` and the voxel at tensor index ``[k, j, i]`` has
    its centre at local ``(i + 0.5, j + 0.5, k + 0.5)`` (unit voxel size).  With the grid's
    ``(slice, row, col)`` as ``(z, y, x)`` the local->patient map is ``x·col + y·row + z·step +
    translation`` with ``translation = origin - (col + row + step)/2``.
    """
    m = np.asarray(patient_from_grid, dtype=np.float64)
    step, row, col, origin = m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3]
    mat = np.stack([col, row, step], axis=1)
    return mat, origin - 0.5 * (col + row + step)


def brightest_slice(volume: CTVolume) -> int:
    """The slice holding the volume's brightest voxel (what to show when there is no needle)."""
    return int(np.argmax(volume.hu.reshape(volume.n_slices, -1).max(axis=1)))


def needle_extent(m: NeedleMeasurement) -> FloatArray:
    """The needle's voxels and its two ends (patient mm): what the crop box holds."""
    pts = np.asarray(m.needle_voxels_mm, dtype=np.float64).reshape(-1, 3)
    return np.vstack([pts, m.tip_mm[None, :], m.root_mm[None, :]])
