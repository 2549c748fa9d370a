"""A real CT series read as the background of ``needlect synth --background SERIES_DIR``, and a
needle rendered into its stored pixels.

The real series is the background: its pixels, geometry (gantry tilt, uneven spacing, per-slice
thickness), storage (BitsStored, PixelRepresentation, RescaleSlope/Intercept, padding) and
headers (patient, study, equipment, kernel) are kept; only the needle is added, with the truth of
where it is.  The series is read by needlect's own loader (:mod:`needlect.io`) and never
modified: every file is written to the new study with new Study, Series and SOP Instance UIDs.

The needle model is the phantom's (:mod:`needlect.synth.render`)
-----------------------------------------------------------------
Slice ``k``'s fractional occupancy ``W`` of the needle (a cylinder of
:data:`~needlect.synth.phantom.METAL_HU`) is integrated exactly along the real slice normal,
at the real slice positions, through a slice profile (Gaussian, rect or triangle) whose FWHM is
that slice's own SliceThickness, and over each pixel in-plane (sub-sampled).  The needle
displaces the tissue's local mean (the background smoothed over a pixel, so the series' own
noise stays on top of the needle as a scanner's would): ``delta = W * (metal - local mean)``.
Optionally (``streaks``) the phantom's metal streak model is added from that excess.  The excess
is blurred in-plane by the reconstruction kernel's Gaussian, ``kernel_sigma_mm`` (default
:func:`default_kernel_sigma_mm`: the phantom's 0.35 mm, or 0.4 of a pixel where pixels are
larger than 0.875 mm, as a coarse matrix resolves no finer), added to the real HU, and clipped
at what the slice can store (BitsStored and PixelRepresentation through its rescale: 12-bit
unsigned at intercept -1024 clips at 3071 HU).  Pixels the needle leaves unchanged keep their
stored value bit for bit (padding included).

Where the needle goes is planned by :mod:`needlect.synth.background_sweep`, and the study is
written by :mod:`needlect.synth.background_study`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from needlect.errors import DicomError, InvalidInputError
from needlect.synth.phantom import Needle
from needlect.synth.render import metal_streaks_hu, needle_occupancy
from needlect.synth.ssp import SSP_SHAPES, SspShape
from needlect.volume import CTVolume

FloatArray = NDArray[np.float64]
#: The phantom's reconstruction-kernel blur (mm); see :func:`default_kernel_sigma_mm`.
PHANTOM_KERNEL_SIGMA_MM = 0.35
#: The smallest kernel blur in pixels (a coarse matrix resolves no finer than this).
MIN_KERNEL_SIGMA_PX = 0.4


def default_kernel_sigma_mm(pixel_mm: tuple[float, float]) -> float:
    """The in-plane blur of a needle rendered into a series with pixels of ``pixel_mm``: the
    phantom's 0.35 mm, or :data:`MIN_KERNEL_SIGMA_PX` of the larger pixel where that is more
    (so at the phantom's 0.8 mm pixels the needle is blurred exactly as the phantom's)."""
    return max(PHANTOM_KERNEL_SIGMA_MM, MIN_KERNEL_SIGMA_PX * max(pixel_mm))


@dataclass(frozen=True, eq=False)
class Background:
    """A real CT series as the loader reads it: its index entry (headers, files) and volume."""

    path: Path
    info: Any  # needlect.io.series.SeriesInfo
    volume: CTVolume

    @property
    def thickness_per_slice_mm(self) -> FloatArray:
        """Each slice's SliceThickness (the series' median, or its spacing, where absent)."""
        vol = self.volume
        fallback = vol.slice_thickness_mm or abs(vol.slice_spacing_mm) or 1.0
        return np.array(
            [
                h.slice_thickness_mm if h.slice_thickness_mm else fallback
                for h in self.info.slice_headers
            ],
            dtype=np.float64,
        )

    @property
    def stored_range_hu(self) -> FloatArray:
        """``(n_slices, 2)``: the lowest and highest HU each slice can store."""
        out = np.empty((self.volume.n_slices, 2), dtype=np.float64)
        for k, h in enumerate(self.info.slice_headers):
            lo, hi = stored_range(h.bits_stored, h.pixel_representation)
            a = lo * h.rescale_slope + h.rescale_intercept
            b = hi * h.rescale_slope + h.rescale_intercept
            out[k] = (min(a, b), max(a, b))
        return out


def stored_range(bits_stored: int, pixel_representation: int) -> tuple[int, int]:
    """The stored integers ``bits_stored`` bits hold, unsigned (0) or two's complement (1)."""
    if pixel_representation == 1:
        return -(1 << (bits_stored - 1)), (1 << (bits_stored - 1)) - 1
    return 0, (1 << bits_stored) - 1


def read_background(path: str | Path) -> Background:
    """Read the one CT series in the folder ``path`` with needlect's loader.

    Raises
    ------
    InvalidInputError
        when ``path`` is not a folder, holds no CT series or more than one, a series of
        multi-frame files, or a slice that cannot be decoded.
    """
    from needlect.io.folder import index_folder
    from needlect.io.pixels import load_series

    p = Path(path)
    what = f"--background {path}"
    if not p.exists():
        raise InvalidInputError(f"{what}: no such folder")
    if not p.is_dir():
        raise InvalidInputError(f"{what}: not a folder (give the folder of a CT series)")
    try:
        index = index_folder(p)
    except OSError as exc:
        raise InvalidInputError(f"{what}: cannot read the folder ({exc.strerror or exc})") from None
    if not index.series:
        reasons = "; ".join(f"{Path(s.file).name}: {s.reason}" for s in index.skipped[:3])
        raise InvalidInputError(
            f"{what}: no CT series found ({len(index.skipped)} file(s) skipped"
            + (f": {reasons}" if reasons else "")
            + ")"
        )
    if len(index.series) > 1:
        listing = "; ".join(
            f"series {s.series_number} {s.series_uid} ({s.n_slices} slices) in {s.folder}"
            for s in index.series
        )
        raise InvalidInputError(
            f"{what}: holds {len(index.series)} CT series, expected one (give the folder of one "
            f"of them): {listing}"
        )
    info = index.series[0]
    if any(h.n_frames > 1 for h in info.slice_headers):
        raise InvalidInputError(
            f"{what}: a multi-frame (Enhanced CT) series; --background needs one image per file"
        )
    if any(h.bits_allocated != 16 for h in info.slice_headers):
        raise InvalidInputError(f"{what}: --background needs 16 bits allocated per pixel")
    try:
        volume = load_series(info)
    except DicomError as exc:
        raise InvalidInputError(f"{what}: {exc}") from None
    if volume.n_slices != info.n_slices:
        dropped = [w for w in volume.warnings if w.startswith("dropped slice")]
        raise InvalidInputError(
            f"{what}: {info.n_slices - volume.n_slices} slice(s) cannot be decoded; "
            + "; ".join(dropped[:2])
        )
    return Background(p, info, volume)


@dataclass(frozen=True)
class SlicePlanes:
    """Some slices of a real series as the renderer's
    :class:`~needlect.synth.render.SliceStack`: its planes, pixels and one thickness."""

    rows: int
    cols: int
    pixel_mm: tuple[float, float]
    slice_thickness_mm: float
    slice_origins_mm: FloatArray
    row_axis: FloatArray
    col_axis: FloatArray

    @property
    def n_slices(self) -> int:
        return int(self.slice_origins_mm.shape[0])

    @property
    def normal(self) -> FloatArray:
        n = np.cross(self.col_axis, self.row_axis)
        return np.asarray(n / np.linalg.norm(n), dtype=np.float64)


def slice_groups(
    volume: CTVolume, thickness_mm: Sequence[float] | FloatArray
) -> list[tuple[NDArray[np.intp], SlicePlanes]]:
    """The volume's slices grouped by thickness: each group's slice indices and planes."""
    thick = np.round(np.asarray(thickness_mm, dtype=np.float64), 4)
    _, rows, cols = volume.shape
    out = []
    for t in np.unique(thick):
        idx = np.flatnonzero(thick == t)
        out.append(
            (
                idx,
                SlicePlanes(
                    rows=rows,
                    cols=cols,
                    pixel_mm=volume.pixel_spacing_mm,
                    slice_thickness_mm=float(t),
                    slice_origins_mm=np.asarray(volume.slice_origins_mm[idx]),
                    row_axis=np.asarray(volume.row_axis),
                    col_axis=np.asarray(volume.col_axis),
                ),
            )
        )
    return out


@dataclass(frozen=True)
class BackgroundRender:
    """How the needle is rendered into the background (see the module docstring)."""

    ssp: SspShape = "gaussian"
    supersample: int = 10
    #: in-plane Gaussian blur of the needle (mm); None: :func:`default_kernel_sigma_mm`
    kernel_sigma_mm: float | None = None
    streaks: bool = False
    streak_strength: float = 1.0

    def __post_init__(self) -> None:
        if self.ssp not in SSP_SHAPES:
            raise ValueError(f"ssp must be one of {SSP_SHAPES}, got {self.ssp!r}")
        if int(self.supersample) < 1:
            raise ValueError("supersample must be >= 1")
        if self.kernel_sigma_mm is not None and not (
            math.isfinite(self.kernel_sigma_mm) and self.kernel_sigma_mm >= 0
        ):
            raise ValueError(f"kernel_sigma_mm must be >= 0, got {self.kernel_sigma_mm}")
        if not (math.isfinite(self.streak_strength) and self.streak_strength >= 0):
            raise ValueError(f"streak_strength must be >= 0, got {self.streak_strength}")


def needle_excess_hu(
    volume: CTVolume,
    needles: Sequence[Needle],
    thickness_mm: Sequence[float] | FloatArray,
    options: BackgroundRender,
) -> dict[int, FloatArray]:
    """What the needles add to each slice they touch (HU, full slice images, before clipping)."""
    from scipy.ndimage import gaussian_filter

    _, rows, cols = volume.shape
    sr, sc = volume.pixel_spacing_mm
    excess: dict[int, FloatArray] = {}
    local_mean: dict[int, FloatArray] = {}
    for idx, planes in slice_groups(volume, thickness_mm):
        for needle in needles:
            occ = needle_occupancy(planes, needle, options.ssp, options.supersample)
            for j, r0, c0, w in occ.blocks:
                k = int(idx[j])
                if k not in local_mean:
                    # the tissue the needle displaces: its mean over about a pixel (not its noise)
                    local_mean[k] = gaussian_filter(
                        np.asarray(volume.hu[k], dtype=np.float64), sigma=1.0, mode="nearest"
                    )
                img = excess.setdefault(k, np.zeros((rows, cols), dtype=np.float64))
                window = (slice(r0, r0 + w.shape[0]), slice(c0, c0 + w.shape[1]))
                img[window] += w * (needle.hu - local_mean[k][window])
    sigma_mm = (
        options.kernel_sigma_mm
        if options.kernel_sigma_mm is not None
        else default_kernel_sigma_mm(volume.pixel_spacing_mm)
    )
    for k, img in excess.items():
        if options.streaks:
            img += metal_streaks_hu(img, (sr, sc), options.streak_strength)
        if sigma_mm > 0:
            excess[k] = gaussian_filter(img, sigma=(sigma_mm / sr, sigma_mm / sc), mode="nearest")
    return excess


def add_to_stored(
    stored: NDArray[Any],
    hu: NDArray[np.floating[Any]],
    excess_hu: FloatArray,
    *,
    slope: float,
    intercept: float,
    bits_stored: int,
    pixel_representation: int,
    padding: tuple[int, int] | None = None,
) -> NDArray[Any]:
    """A slice's stored integers with ``excess_hu`` added to its HU ``hu`` (as the loader read
    it: padding already air), clipped at what ``bits_stored`` bits hold; pixels whose stored
    value the excess does not change keep ``stored`` exactly, and a changed pixel never takes a
    padding value (``padding``: the padding range, inclusive)."""
    lo, hi = stored_range(bits_stored, pixel_representation)
    base = np.rint((np.asarray(hu, dtype=np.float64) - intercept) / slope)
    new = np.clip(np.rint((hu + excess_hu - intercept) / slope), lo, hi)
    changed = new != base
    if padding is not None:
        p0, p1 = padding
        on_pad = changed & (new >= p0) & (new <= p1)
        # nudge off the padding range (to the side towards the value wanted)
        new[on_pad] = np.where(new[on_pad] - p0 <= p1 - new[on_pad], p0 - 1, p1 + 1)
        new = np.clip(new, lo, hi)
    out = np.array(stored, copy=True)
    out[changed] = new[changed].astype(out.dtype)
    return out
