"""The measuring box: the block of voxels around the chosen needle that the axis is fitted in,
copied out of the volume once with its patient coordinates, HU and excess.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from needlect.detect.common import ExcessArray, FloatArray, column_max, column_min, region_between
from needlect.volume import CTVolume

if TYPE_CHECKING:
    from needlect.detect.candidates import Candidate

#: what only metal reads (HU): above the densest bone (cortex reads up to about 2100 HU, on the
#: real series of ``benchmarks/realbg.py`` included) and below a 12-bit scanner's clip
METAL_HU = 2500.0


@dataclass(frozen=True)
class MeasuringBox:
    """The block of voxels around the needle that the axis is fitted in, copied out of the
    volume in raster order: per voxel its LPS centre (mm), HU and thin-structure excess (HU),
    and its ``(slice, row, col)`` index; ``lo`` and ``hi`` are the block's first and last
    voxels.  Built by :func:`measuring_box`."""

    points_mm: FloatArray  # (M, 3)
    hu: FloatArray  # (M,)
    excess: FloatArray  # (M,) thin-structure excess
    voxels: NDArray[np.int64]  # (M, 3) (slice, row, col), from lo to hi
    lo: NDArray[np.int64]  # (3,) the block's first voxel
    hi: NDArray[np.int64]  # (3,) and its last (inclusive)

    @functools.cached_property
    def metal(self) -> NDArray[np.bool_]:
        """(M,) the voxels at or above :data:`METAL_HU`: metal, for no tissue reads that
        bright."""
        return np.asarray(self.hu >= METAL_HU)

    def grown_in_plane(self, at: NDArray[np.intp], seed: NDArray[np.bool_]) -> NDArray[np.bool_]:
        """Which of the voxels ``at`` (box indices) are, or are in-plane neighbours (8-connected)
        of, the voxels ``at[seed]``."""
        from scipy.ndimage import binary_dilation

        shape = tuple(int(n) for n in self.hi - self.lo + 1)
        grid = np.zeros(shape, dtype=bool)
        grid.reshape(-1)[at[seed]] = True
        near = binary_dilation(grid, structure=np.ones((1, 3, 3), dtype=bool))
        return np.asarray(near.reshape(-1)[at])


def block_around(
    volume: CTVolume, points_mm: FloatArray, margin_mm: float
) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """The first and last (inclusive) ``(slice, row, col)`` voxel indices of the block holding
    the LPS box around ``points_mm`` (``(N, 3)``, mm) widened by ``margin_mm`` (and a voxel
    more), clipped to the volume."""
    lo_mm = column_min(points_mm) - margin_mm
    hi_mm = column_max(points_mm) + margin_mm
    corners = np.array(
        [
            [x, y, z]
            for x in (lo_mm[0], hi_mm[0])
            for y in (lo_mm[1], hi_mm[1])
            for z in (lo_mm[2], hi_mm[2])
        ]
    )
    vox = volume.patient_to_voxel(corners)
    shape = np.array(volume.shape)
    lo = np.clip(np.floor(vox.min(axis=0)).astype(np.int64) - 1, 0, shape - 1)
    hi = np.clip(np.ceil(vox.max(axis=0)).astype(np.int64) + 1, 0, shape - 1)
    return lo, hi


def measuring_box(
    volume: CTVolume,
    excess: ExcessArray,
    cand: Candidate,
    margin_mm: float,
    extra_points_mm: FloatArray | None = None,
) -> MeasuringBox:
    """The :class:`MeasuringBox` around the candidate ``cand`` widened by ``margin_mm`` (and
    around ``extra_points_mm``, LPS mm: the ends of the needle followed beyond the candidate),
    always holding every voxel of the candidate; ``excess`` is the volume's thin-structure
    excess (HU), read with its HU."""
    points = (
        cand.points_mm
        if extra_points_mm is None
        else np.concatenate([cand.points_mm, extra_points_mm])
    )
    lo, hi = block_around(volume, points, margin_mm)
    # always include every candidate voxel
    lo = np.minimum(lo, column_min(cand.voxels))
    hi = np.maximum(hi, column_max(cand.voxels))
    grid = np.stack(
        np.meshgrid(
            np.arange(lo[0], hi[0] + 1),
            np.arange(lo[1], hi[1] + 1),
            np.arange(lo[2], hi[2] + 1),
            indexing="ij",
        ),
        axis=-1,
    ).reshape(-1, 3)
    pts = volume.voxel_grid_to_patient(lo, hi)
    region = region_between(lo, hi)
    hu = volume.hu[region].reshape(-1).astype(np.float64)
    ex = excess[region].reshape(-1).astype(np.float64)
    return MeasuringBox(
        pts, hu, ex, grid.astype(np.int64, copy=False), lo.astype(np.int64), hi.astype(np.int64)
    )
