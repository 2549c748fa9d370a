"""Render a needle into a real CT series: ``needlect synth --background SERIES_DIR``.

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

Where the needle goes (:class:`BackgroundSweep`)
------------------------------------------------
The paper's offset sweep (:mod:`needlect.synth.study`): the robot, rotated by θ_r about the
vertical, holds the needle vertical (root above, tip below: ``+y_CT``) and moves it along y_W in
``n_scans`` equal steps over ``travel_mm``, which moves it by ``Δx_CT = -cos θ_r Δy_W`` and
``Δz_CT = -sin θ_r Δy_W``.  The sweep's middle lies at ``center_x_mm, center_z_mm`` (default:
the centre of the body - the largest connected region above -400 HU - on the middle slice; where
the needles do not fit the stack there, the middle moves along z, nearest first).
Along each scan's vertical line the background is sampled: the skin is the first point above
:data:`SKIN_HU` below at least 5 mm of air.  One needle, translated: the tip lies at the same
height in every scan, ``tip_depth_mm`` below the deepest of the scans' skin points (so every tip
is at least that deep inside), or with ``tip_in_bone`` at the height where the most tips lie in
bone (:data:`BONE_HU`); the root lies ``needle_length_mm`` above the tip, lowered where the
field of view ends, and must be in the air above every scan's skin: the needle enters from the
air.  ``travel_mm`` None picks the longest of 200, 190, ... 20 mm that moves the needle in x over at
most 70 % of the body's width (it crosses the body's top, not its flanks) and for which every
scan's needle finds the body's skin and lies whole inside the field of view and the stack.

Truth
-----
``truth.json`` has the phantom's keys (``theta_r_deg``, and per scan ``z_ct_mm``, ``tip_mm``,
``root_mm``, ``direction``, ``y_w_mm``, ``geometry`` as the loader reads the series) in the frame
needlect reads the series in (the patient's LPS mm for a head-first-supine series; see
docs/frames.md), plus the background (the source series and its geometry) and per scan where the
needle enters the skin (``entry_mm``), the background HU at its tip (``tip_background_hu``),
whether its tip lies in bone (``tip_in_bone``) and whether it crosses bone (``crosses_bone``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from needlect import __version__
from needlect.errors import DicomError, InvalidInputError
from needlect.synth.phantom import METAL_HU, Needle, gauge_diameter_mm
from needlect.synth.render import metal_streaks_hu, needle_occupancy
from needlect.synth.ssp import SSP_SHAPES, SspShape
from needlect.volume import CTVolume

FloatArray = NDArray[np.float64]

#: The first HU above this along a needle's line, below air, is the skin.
SKIN_HU = -300.0
#: Air: below this HU.
AIR_HU = -500.0
#: Bone: at or above this HU (cancellous bone and cortex; a head's brain and soft tissue lie
#: below 100 HU).
BONE_HU = 300.0
#: The body on a slice: connected regions above this HU (the largest is taken).
BODY_HU = -400.0
#: The longest automatic sweep moves the needle in x over this fraction of the body's width.
MAX_TRAVEL_OF_WIDTH = 0.7
#: Air above the skin for the needle to enter from the air (mm).
MIN_AIR_ABOVE_SKIN_MM = 5.0
#: Distance kept between a needle's end and the edge of the image (mm).
EDGE_MARGIN_MM = 3.0
#: The phantom's reconstruction-kernel blur (mm); see :func:`default_kernel_sigma_mm`.
PHANTOM_KERNEL_SIGMA_MM = 0.35
#: The smallest kernel blur in pixels (a coarse matrix resolves no finer than this).
MIN_KERNEL_SIGMA_PX = 0.4

KIND = "offset-sweep"


def default_kernel_sigma_mm(pixel_mm: tuple[float, float]) -> float:
    """The in-plane blur of a needle rendered into a series with pixels of ``pixel_mm``: the
    phantom's 0.35 mm, or :data:`MIN_KERNEL_SIGMA_PX` of the larger pixel where that is more
    (so at the phantom's 0.8 mm pixels the needle is blurred exactly as the phantom's)."""
    return max(PHANTOM_KERNEL_SIGMA_MM, MIN_KERNEL_SIGMA_PX * max(pixel_mm))


# --------------------------------------------------------------------------- the background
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


# --------------------------------------------------------------------------- slice planes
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


# --------------------------------------------------------------------------- rendering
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


# --------------------------------------------------------------------------- placement
@dataclass(frozen=True)
class BackgroundSweep:
    """Where the needle goes in a background offset sweep (see the module docstring)."""

    theta_r_deg: float = -10.08
    #: y_W travel of the sweep (mm); None: the longest of 200, 190, ... 20 mm that fits
    travel_mm: float | None = None
    n_scans: int = 11
    #: x_CT and z_CT of the sweep's middle needle (mm); None: the body's centre
    center_x_mm: float | None = None
    center_z_mm: float | None = None
    tip_depth_mm: float = 30.0
    tip_in_bone: bool = False
    needle_length_mm: float = 120.0
    gauge: int = 18
    bevel_deg: float = 90.0

    def __post_init__(self) -> None:
        checks = [
            (-45.0 < self.theta_r_deg < 45.0, f"theta_r_deg {self.theta_r_deg} (-45..45)"),
            (
                self.travel_mm is None or (math.isfinite(self.travel_mm) and self.travel_mm > 0),
                f"travel_mm {self.travel_mm} (> 0)",
            ),
            (int(self.n_scans) >= 2, f"n_scans {self.n_scans} (>= 2)"),
            (
                math.isfinite(self.tip_depth_mm) and self.tip_depth_mm >= 0,
                f"tip_depth_mm {self.tip_depth_mm} (>= 0)",
            ),
            (
                math.isfinite(self.needle_length_mm) and self.needle_length_mm > 10,
                f"needle_length_mm {self.needle_length_mm} (> 10)",
            ),
            (5.0 <= self.bevel_deg <= 90.0, f"bevel_deg {self.bevel_deg} (5..90)"),
        ]
        for value in (self.center_x_mm, self.center_z_mm):
            checks.append((value is None or math.isfinite(value), f"centre {value} (finite)"))
        for ok, what in checks:
            if not ok:
                raise ValueError(f"invalid background sweep: {what}")
        gauge_diameter_mm(self.gauge)  # raises ValueError for an unknown gauge


@dataclass(frozen=True)
class BackgroundScan:
    """One scan of a background sweep: its needle, manifest entry and truth."""

    name: str
    needle: Needle
    manifest: dict[str, Any]
    truth: dict[str, Any]


@dataclass(frozen=True)
class BackgroundPlan:
    """A background offset sweep: the scans and the top-level truth."""

    scans: tuple[BackgroundScan, ...]
    truth: dict[str, Any] = field(default_factory=dict)
    manifest_top: dict[str, Any] = field(default_factory=dict)
    description: str = ""


def _sample_line(volume: CTVolume, points: FloatArray) -> FloatArray:
    """Background HU at LPS ``points`` (trilinear); NaN outside the stack or the image."""
    from scipy.ndimage import map_coordinates

    ijk = volume.patient_to_voxel(points)
    n, rows, cols = volume.shape
    inside = (
        (ijk[:, 0] >= 0)
        & (ijk[:, 0] <= n - 1)
        & (ijk[:, 1] >= 0)
        & (ijk[:, 1] <= rows - 1)
        & (ijk[:, 2] >= 0)
        & (ijk[:, 2] <= cols - 1)
    )
    hu = map_coordinates(np.asarray(volume.hu), ijk.T, order=1, mode="nearest")
    return np.where(inside, hu, np.nan)


def _inside_mm(volume: CTVolume, point: FloatArray, margin_mm: float) -> bool:
    """Whether ``point`` lies inside the image with ``margin_mm`` to spare and inside the stack
    with 1.5 slice thicknesses to spare."""
    s, r, c = volume.patient_to_voxel(point[None, :])[0]
    n, rows, cols = volume.shape
    sr, sc = volume.pixel_spacing_mm
    pos = volume.slice_positions_mm
    d = float(point @ volume.slice_normal)
    along = 1.5 * float(volume.slice_thickness_mm or abs(volume.slice_spacing_mm) or 1.0)
    return bool(
        margin_mm / sr <= r <= rows - 1 - margin_mm / sr
        and margin_mm / sc <= c <= cols - 1 - margin_mm / sc
        and pos[0] + along <= d <= pos[-1] - along
        and 0 <= s <= n - 1
    )


def _stack_z_range(volume: CTVolume) -> tuple[float, float]:
    """The z range (LPS mm) of the stack's slice centres."""
    n, rows, cols = volume.shape
    ends = volume.voxel_to_patient(
        np.array([[0, (rows - 1) / 2, (cols - 1) / 2], [n - 1, (rows - 1) / 2, (cols - 1) / 2]])
    )
    return float(ends[:, 2].min()), float(ends[:, 2].max())


def body_centre_mm(volume: CTVolume) -> tuple[FloatArray, float]:
    """The centre (LPS mm) of the largest region above :data:`BODY_HU` on the middle slice, and
    its width along x (mm)."""
    from scipy.ndimage import label

    k = volume.n_slices // 2
    mask = np.asarray(volume.hu[k]) > BODY_HU
    labels, count = label(mask)
    if count == 0:
        raise InvalidInputError(
            f"--background {volume.identity.folder}: no body (nothing above {BODY_HU:g} HU) on "
            "the middle slice; give --center-x-mm and --center-z-mm"
        )
    sizes = np.bincount(labels.ravel())[1:]
    rr, cc = np.nonzero(labels == 1 + int(np.argmax(sizes)))
    pts = volume.voxel_to_patient(np.stack([np.full(rr.size, k), rr, cc], axis=1).astype(float))
    return pts.mean(axis=0), float(pts[:, 0].max() - pts[:, 0].min())


def _try_sweep(
    volume: CTVolume, sweep: BackgroundSweep, travel: float, centre: FloatArray
) -> tuple[list[dict[str, Any]], str | None]:
    """The needles of a sweep over ``travel`` mm, or why they do not fit."""
    from needlect.frames import ct_from_world

    theta = math.radians(sweep.theta_r_deg)
    ct_w = ct_from_world(theta)
    y_w = np.linspace(0.0, travel, int(sweep.n_scans))
    y_mid = 0.5 * travel
    step = 0.25 * min(volume.pixel_spacing_mm)
    corners = volume.voxel_to_patient(
        np.array(
            [
                [s, r, c]
                for s in (0, volume.n_slices - 1)
                for r in (0, volume.shape[1] - 1)
                for c in (0, volume.shape[2] - 1)
            ],
            dtype=np.float64,
        )
    )
    y_grid = np.arange(corners[:, 1].min(), corners[:, 1].max() + step, step)
    scans: list[dict[str, Any]] = []
    for yw in y_w:
        offset = ct_w @ np.array([0.0, float(yw) - y_mid, 0.0])
        x, z = float(centre[0] + offset[0]), float(centre[2] + offset[2])
        line = np.stack([np.full_like(y_grid, x), y_grid, np.full_like(y_grid, z)], axis=1)
        hu = _sample_line(volume, line)
        valid = np.flatnonzero(np.isfinite(hu))
        if valid.size == 0:
            return (
                [],
                f"at y_W = {yw:g} mm the needle (x = {x:.1f}, z = {z:.1f} mm) is outside the "
                "series",
            )
        air_run = math.ceil(MIN_AIR_ABOVE_SKIN_MM / step)
        entry = None
        for j in valid:
            if hu[j] > SKIN_HU:
                above = hu[max(0, j - air_run) : j]
                # (the last millimetre above the skin is partial volume: the median is air)
                if above.size == air_run and float(np.median(above)) < AIR_HU:
                    entry = int(j)
                break
        if entry is None:
            return [], (
                f"at y_W = {yw:g} mm the vertical line x = {x:.1f}, z = {z:.1f} mm does not enter "
                f"the body from at least {MIN_AIR_ABOVE_SKIN_MM:g} mm of air in view"
            )
        scans.append(
            {
                "y_w_mm": float(yw),
                "x": x,
                "z": z,
                "y_grid": y_grid,
                "hu": hu,
                "entry": entry,
                "first_valid": int(valid[0]),
                "last_valid": int(valid[-1]),
            }
        )
    deepest_skin = max(float(y_grid[s["entry"]]) for s in scans)
    if sweep.tip_in_bone:
        best, tip_y = 0, math.nan
        for row, y in enumerate(y_grid):
            n_bone = sum(
                1
                for s in scans
                if row > s["entry"] and np.isfinite(s["hu"][row]) and s["hu"][row] >= BONE_HU
            )
            if n_bone > best:
                best, tip_y = n_bone, float(y)
        if best == 0:
            return [], f"no scan's needle line crosses bone (>= {BONE_HU:g} HU)"
    else:
        tip_y = deepest_skin + sweep.tip_depth_mm
    top = max(float(y_grid[s["first_valid"]]) for s in scans) + EDGE_MARGIN_MM
    root_y = max(tip_y - sweep.needle_length_mm, top)
    highest_skin = min(float(y_grid[s["entry"]]) for s in scans)
    if root_y >= highest_skin - 1.0:
        return [], (
            f"the root (y = {root_y:.1f} mm) would not be in the air above every scan's skin "
            f"(the highest at y = {highest_skin:.1f} mm): too little air in view above the body"
        )
    for s in scans:
        tip = np.array([s["x"], tip_y, s["z"]])
        root = np.array([s["x"], root_y, s["z"]])
        for name, p in (("tip", tip), ("root", root)):
            if not _inside_mm(volume, p, EDGE_MARGIN_MM):
                return [], (
                    f"at y_W = {s['y_w_mm']:g} mm the needle's {name} ({p[0]:.1f}, {p[1]:.1f}, "
                    f"{p[2]:.1f}) mm is not {EDGE_MARGIN_MM:g} mm inside the image and 1.5 slice "
                    "thicknesses inside the stack"
                )
        s["tip"], s["root"] = tip, root
    return scans, None


def plan_background_sweep(volume: CTVolume, sweep: BackgroundSweep) -> BackgroundPlan:
    """The needles of an offset sweep in ``volume`` (see the module docstring).

    Raises
    ------
    InvalidInputError
        when the sweep does not fit the series (the message says why and what to change).
    """
    centre_body, width = body_centre_mm(volume)
    centre = centre_body.copy()
    if sweep.center_x_mm is not None:
        centre[0] = sweep.center_x_mm
    if sweep.center_z_mm is not None:
        centre[2] = sweep.center_z_mm
    # the needles cross the body's top, not its flanks: x over at most 70 % of its width
    widest = max(20.0, MAX_TRAVEL_OF_WIDTH * width / abs(math.cos(math.radians(sweep.theta_r_deg))))
    travels = (
        [float(sweep.travel_mm)]
        if sweep.travel_mm is not None
        else [float(t) for t in range(200, 19, -10) if t <= widest or t == 20]
    )
    # without a given z, the sweep's middle may move along z from the body's centre (nearest
    # first) until the needles fit the stack (a tilted stack holds a vertical line only over
    # part of its height)
    z_shifts = [0.0]
    if sweep.center_z_mm is None:
        step = 2.0 * float(volume.slice_thickness_mm or abs(volume.slice_spacing_mm) or 1.0)
        z_lo, z_hi = _stack_z_range(volume)
        z_shifts += [
            sign * k * step
            for k in range(1, 1 + math.ceil((z_hi - z_lo) / step))
            for sign in (1.0, -1.0)
            if z_lo <= centre[2] + sign * k * step <= z_hi
        ]
    why = ""
    scans: list[dict[str, Any]] = []
    for travel in travels:
        for dz in z_shifts:
            scans, problem = _try_sweep(volume, sweep, travel, centre + np.array([0.0, 0.0, dz]))
            if problem is None:
                centre = centre + np.array([0.0, 0.0, dz])
                break
            if dz == 0.0:
                why = problem or why
        if scans:
            break
    if not scans:
        raise InvalidInputError(
            f"--background {volume.identity.folder}: the sweep does not fit the series: {why}; "
            "change --travel-mm, --center-x-mm/--center-z-mm, --tip-depth-mm or "
            "--needle-length-mm"
        )
    travel = float(scans[-1]["y_w_mm"])
    diameter = gauge_diameter_mm(sweep.gauge)
    down_ct = [0.0, 1.0, 0.0]
    planned: list[BackgroundScan] = []
    for i, s in enumerate(scans):
        needle = Needle(
            tuple(float(v) for v in s["tip"]),  # type: ignore[arg-type]
            tuple(float(v) for v in s["root"]),  # type: ignore[arg-type]
            diameter,
            METAL_HU,
            bevel_deg=sweep.bevel_deg,
        )
        ys = np.asarray(s["y_grid"])
        hu = np.asarray(s["hu"])
        inside = (ys >= float(ys[s["entry"]])) & (ys <= needle.tip[1])
        tip_hu = float(_sample_line(volume, needle.tip[None, :])[0])
        planned.append(
            BackgroundScan(
                name=f"scan_{i:02d}",
                needle=needle,
                manifest={"y_w_mm": s["y_w_mm"], "ideal_direction_ct": down_ct},
                truth={
                    "y_w_mm": s["y_w_mm"],
                    "entry_mm": [s["x"], float(ys[s["entry"]]), s["z"]],
                    "tip_background_hu": tip_hu,
                    "tip_in_bone": bool(tip_hu >= BONE_HU),
                    "crosses_bone": bool(np.nanmax(hu[inside], initial=-np.inf) >= BONE_HU),
                },
            )
        )
    params = {
        **asdict(sweep),
        "travel_mm": travel,
        "center_mm": [float(v) for v in centre],
        "diameter_mm": diameter,
        "needle_length_mm": planned[0].needle.length_mm,
    }
    top: dict[str, Any] = {}
    if sweep.bevel_deg < 90.0:
        top = {"needle_bevel_deg": float(sweep.bevel_deg), "needle_diameter_mm": diameter}
    return BackgroundPlan(
        scans=tuple(planned),
        truth={"theta_r_deg": float(sweep.theta_r_deg), "plan": params},
        manifest_top=top,
        description=(
            f"needlect offset sweep on a real background, theta_r = {sweep.theta_r_deg:g} deg"
        ),
    )


# --------------------------------------------------------------------------- writing
@dataclass(frozen=True)
class BackgroundWriteOptions:
    """How :func:`write_background_study` renders and writes."""

    render: BackgroundRender = field(default_factory=BackgroundRender)
    seed: int = 0
    force: bool = False


@dataclass(frozen=True)
class WrittenBackgroundStudy:
    root: Path
    manifest: Path
    truth: Path
    series_files: tuple[tuple[Path, ...], ...]
    transfer_syntaxes: tuple[str, ...]


def check_destination(series_dir: str | Path, out_dir: str | Path) -> None:
    """Refuse to write a study inside the background's folder or around it.

    Raises
    ------
    InvalidInputError
        when ``out_dir`` lies inside ``series_dir`` or holds it.
    """
    src_root, dest = Path(series_dir).resolve(), Path(out_dir).resolve()
    if _inside(dest, src_root) or _inside(src_root, dest):
        where = "inside" if _inside(dest, src_root) else "around"
        raise InvalidInputError(
            f"{out_dir}: the study would be written {where} the background series "
            f"{series_dir}, which is never modified; choose another folder"
        )


def _inside(child: Path, parent: Path) -> bool:
    try:
        child.relative_to(parent)
    except ValueError:
        return False
    return True


def _output_syntax(source: str) -> str:
    """The transfer syntax a slice with a needle is written in: the source's where it is
    uncompressed or a lossless syntax the writer encodes, else Explicit VR Little Endian (a
    lossy source is not compressed again)."""
    from needlect.synth import dicom_writer as dw

    lossless = {
        dw.DEFLATED_EXPLICIT_VR_LITTLE_ENDIAN,
        dw.RLE_LOSSLESS,
        dw.JPEG_LS_LOSSLESS,
        dw.JPEG_2000_LOSSLESS,
        dw.JPEG_LOSSLESS_SV1,
        dw.JPEG_LOSSLESS,
        dw.HTJ2K_LOSSLESS,
    }
    if source in ("1.2.840.10008.1.2", dw.EXPLICIT_VR_LITTLE_ENDIAN):
        return source
    if source in lossless:
        from pydicom.uid import UID

        try:
            dw._check_encoder(UID(source))
        except InvalidInputError:
            return dw.EXPLICIT_VR_LITTLE_ENDIAN
        return source
    return dw.EXPLICIT_VR_LITTLE_ENDIAN


def _stored_pixels(header: Any) -> NDArray[Any]:
    """A slice's stored integers, read as the loader reads them."""
    from needlect.io import pixels

    raw = pixels._read_native(header)
    if raw is None:
        raw = pixels._read_pydicom(header, {})
    kind = "i" if header.pixel_representation == 1 else "u"
    return np.asarray(pixels._mask_bits(np.asarray(raw), header)).astype(f"{kind}2")


def _truth_geometry(volume: CTVolume, thickness: FloatArray) -> dict[str, Any]:
    return {
        "rows": volume.shape[1],
        "cols": volume.shape[2],
        "n_slices": volume.n_slices,
        "pixel_mm": [float(v) for v in volume.pixel_spacing_mm],
        "slice_thickness_mm": float(volume.slice_thickness_mm or 0.0),
        "slice_thickness_per_slice_mm": [float(v) for v in thickness],
        "gantry_tilt_deg": float(volume.gantry_tilt_deg),
        "uniform_spacing": bool(volume.uniform_spacing),
        "row_axis": [float(v) for v in volume.row_axis],
        "col_axis": [float(v) for v in volume.col_axis],
        "slice_normal": [float(v) for v in volume.slice_normal],
        "slice_origins_mm": [[float(v) for v in o] for o in volume.slice_origins_mm],
        "slice_positions_mm": [float(v) for v in volume.slice_positions_mm],
    }


def write_background_study(
    background: Background,
    plan: BackgroundPlan,
    out_dir: str | Path,
    options: BackgroundWriteOptions | None = None,
    *,
    progress: Callable[[int, int, str], None] | None = None,
) -> WrittenBackgroundStudy:
    """Render every scan's needle into a copy of ``background`` and write the study: one folder
    per scan with the series' files (same names, the source's headers, new UIDs), then
    ``truth.json`` and ``study.toml`` (each written atomically, ``study.toml`` last).

    Deterministic for ``options.seed``.  The background's files are only read.  ``progress``
    is told ``(scans written, scans, the scan being written)`` before every scan and once at
    the end.

    Raises
    ------
    InvalidInputError
        when ``out_dir`` is a non-empty folder (without ``force``), lies inside the background's
        folder or holds it.
    """
    from pydicom import dcmread
    from pydicom.uid import UID

    from needlect.outputs.write import atomic_path, write_json_atomic, write_text_atomic
    from needlect.synth.dicom_writer import _set_pixels
    from needlect.synth.study import _prepare_out_dir, _uid, manifest_text

    opts = options or BackgroundWriteOptions()
    root = Path(out_dir)
    check_destination(background.path, root)
    _prepare_out_dir(root, opts.force, [s.name for s in plan.scans])
    info, volume = background.info, background.volume
    headers = list(info.slice_headers)
    src_folder = Path(info.folder)
    thickness = background.thickness_per_slice_mm
    seed = int(opts.seed)
    study_uid = _uid("background-study", seed, info.series_uid)
    frame_uid = _uid("background-frame", seed, info.series_uid)
    entries: list[dict[str, Any]] = []
    truth_scans: list[dict[str, Any]] = []
    all_files: list[tuple[Path, ...]] = []
    syntaxes: set[str] = set()
    geometry = _truth_geometry(volume, thickness)
    stored_cache: dict[int, NDArray[Any]] = {}
    for i, scan in enumerate(plan.scans):
        if progress is not None:
            progress(i, len(plan.scans), scan.name)
        series_number = i + 1
        series_uid = _uid("background-series", seed, info.series_uid, i)
        excess = needle_excess_hu(volume, [scan.needle], thickness, opts.render)
        folder = root / scan.name
        files: list[Path] = []
        peak = -math.inf
        for k, h in enumerate(headers):
            ds = dcmread(h.file)
            ds.StudyInstanceUID = study_uid
            ds.SeriesInstanceUID = series_uid
            ds.FrameOfReferenceUID = frame_uid
            sop_uid = _uid("background-instance", seed, series_uid, k)
            ds.SOPInstanceUID = sop_uid
            ds.file_meta.MediaStorageSOPInstanceUID = UID(sop_uid)
            ds.SeriesNumber = series_number
            description = f"needlect {KIND} {scan.name}"
            src_desc = str(ds.get("SeriesDescription", "") or "")
            ds.SeriesDescription = (f"{description} on {src_desc}" if src_desc else description)[
                :64
            ]
            ds.DerivationDescription = "needlect synth --background: a rendered needle added"
            rewrite = k in excess or h.transfer_syntax == "1.2.840.10008.1.2.2"
            if rewrite:
                if k not in stored_cache:
                    stored_cache[k] = _stored_pixels(h)
                padding = None
                if h.padding_value is not None:
                    lim = h.padding_limit if h.padding_limit is not None else h.padding_value
                    padding = (min(h.padding_value, lim), max(h.padding_value, lim))
                stored = add_to_stored(
                    stored_cache[k],
                    volume.hu[k],
                    excess.get(k, np.zeros(volume.shape[1:])),
                    slope=h.rescale_slope,
                    intercept=h.rescale_intercept,
                    bits_stored=h.bits_stored,
                    pixel_representation=h.pixel_representation,
                    padding=padding,
                )
                changed = stored != stored_cache[k]
                if changed.any():
                    top = float(stored[changed].max()) * h.rescale_slope + h.rescale_intercept
                    peak = max(peak, top)
                ts = _output_syntax(h.transfer_syntax)
                if "PixelData" in ds:
                    del ds.PixelData
                _set_pixels(ds, stored, UID(ts))
                if not UID(ts).is_compressed:
                    ds["PixelData"].VR = "OW"
                if ts != h.transfer_syntax:
                    ds.file_meta.TransferSyntaxUID = UID(ts)
                syntaxes.add(ts)
            else:
                syntaxes.add(h.transfer_syntax)
            rel = Path(h.file).resolve().relative_to(src_folder.resolve())
            path = folder / rel
            path.parent.mkdir(parents=True, exist_ok=True)
            with atomic_path(path) as tmp:
                ds.save_as(tmp, enforce_file_format=True)
            files.append(path)
        all_files.append(tuple(files))
        needle = scan.needle
        record: dict[str, Any] = {
            "name": scan.name,
            "path": scan.name,
            "series_uid": series_uid,
            "series_number": series_number,
            **scan.truth,
            **_needle_record(needle),
            "needles": [_needle_record(needle)],
            "needle_peak_hu": peak,
            "slices_with_needle": sorted(excess),
            "geometry": geometry,
        }
        truth_scans.append(record)
        entries.append({"path": scan.name, **scan.manifest})
    src0 = dcmread(headers[0].file, stop_before_pixels=True)
    truth = {
        "kind": KIND,
        **plan.truth,
        "needlect_version": __version__,
        "study_uid": study_uid,
        "frame_of_reference_uid": frame_uid,
        "write": {
            "layout": "folders",
            "seed": seed,
            "render": asdict(opts.render),
            "kernel_sigma_mm": (
                opts.render.kernel_sigma_mm
                if opts.render.kernel_sigma_mm is not None
                else default_kernel_sigma_mm(volume.pixel_spacing_mm)
            ),
            "transfer_syntaxes": sorted(syntaxes),
        },
        "background": {
            "folder": str(background.path),
            "series_uid": info.series_uid,
            "series_description": info.description,
            "manufacturer": str(src0.get("Manufacturer", "") or ""),
            "model": str(src0.get("ManufacturerModelName", "") or ""),
            "convolution_kernel": str(src0.get("ConvolutionKernel", "") or ""),
            "patient_position": info.patient_position,
            "stored_range_hu": [[float(a), float(b)] for a, b in background.stored_range_hu],
            "files": [str(Path(h.file).name) for h in headers],
        },
        "scans": truth_scans,
    }
    truth_path = write_json_atomic(root / "truth.json", truth)
    manifest = write_text_atomic(
        root / "study.toml",
        manifest_text(KIND, entries, plan.description, plan.manifest_top),
    )
    if progress is not None:
        progress(len(plan.scans), len(plan.scans), "")
    return WrittenBackgroundStudy(
        root, manifest, truth_path, tuple(all_files), tuple(sorted(syntaxes))
    )


def _needle_record(needle: Needle) -> dict[str, Any]:
    from needlect.synth.study import _needle_truth

    return _needle_truth(needle)
