"""Render a synthetic CT volume (pure numpy): clutter, needles with exact partial volume, blur,
metal streaks, noise and HU clipping.

How a voxel's value is made
---------------------------
A voxel of slice ``k`` sees the object through its pixel (a square in the slice plane) times the
slice sensitivity profile along the plane normal ``n`` (:mod:`needlect.synth.ssp`).  For a solid
(needle cylinder, speck sphere) the renderer takes ``s x s`` sub-samples ``q`` on a regular grid
inside the pixel (midpoint rule, :attr:`RenderOptions.supersample`), and for each sub-sample
intersects the ray ``q + t n`` with the solid *analytically*: for the cylinder the side gives a
quadratic in ``t`` and the two caps give a slab ``0 <= (p - root) . e <= L``; for a sphere one
quadratic.  The chord ``[t0, t1]`` then weighs ``cdf(t1) - cdf(t0)`` of the SSP.  The mean over
the sub-samples is the solid's fractional occupancy ``W`` of the voxel (0..1), and the voxel
becomes ``(1 - W) * background + W * solid_hu`` (the solid displaces what was there).  Nothing is
sampled along the normal, so a 1.27 mm needle in a 5 mm slice is never aliased.  Work is done
only inside each solid's bounding box per slice.

The clutter's 3-D solids (:class:`~needlect.synth.solids.Rod`: bone, wires, stents, clips) are
rendered the same way after the specks and before the needles, metal ones with ``supersample``,
bone with ``clutter_supersample`` sub-samples; a bone's core replaces its cortex (``W_core *
(core_hu - cortex_hu)``, exact for a core inside its shell).

The clutter (:class:`~needlect.synth.phantom.Clutter` shapes) is invariant along z and the
gantry tilts about x, so it is the same image on every slice: it is point-sampled once on a
``clutter_supersample``-fold finer grid and averaged (no SSP integration: it is background,
not ground truth).

Then, per slice: metal streaks (optional), an in-plane Gaussian blur standing for the
reconstruction kernel, white Gaussian noise of ``noise_hu`` (seeded) and clipping to the HU range
(:data:`HU_MAX_12BIT` as a 12-bit scanner does, :data:`HU_MAX_EXTENDED` for extended-HU mode,
or none).

Metal streaks
-------------
For every slice the needle touches, the metal's excess attenuation is forward projected
(``skimage.transform.radon``, at most 256 pixels wide, at the angular Nyquist number of
views: :attr:`RenderOptions.streak_views`), each line integral ``p`` passes a
beam-hardening / photon-starvation saturation ``p_meas = P (1 - exp(-p / P))``, and the
filtered back projection of ``p_meas - p`` is added: dark bands along the needle's long axis
and around it, bright/dark streaks fanning out, as on a real scanner.  Scaled by
:attr:`RenderOptions.streak_strength`.  The clutter's metal rods (``Rod.metal``: implants,
wires, stents, clips) are projected together with the needle in the slices it touches, so the
streaks of other metal cross it (and the dark band between two metal objects shows).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np
from numpy.typing import NDArray

from needlect.synth.phantom import EMPTY_CLUTTER, Clutter, Needle, Sphere
from needlect.synth.scan_geometry import ScanGeometry
from needlect.synth.solids import Rod
from needlect.synth.ssp import SSP_SHAPES, SspShape, chord_weight, ssp_half_support_mm
from needlect.volume import CTVolume, SeriesIdentity

FloatArray = NDArray[np.float64]

#: Lowest HU a scanner writes (air and below are clipped here).
HU_FLOOR = -1024.0
#: Highest HU of a 12-bit scanner (stored 4095 at intercept -1024).
HU_MAX_12BIT = 3071.0
#: Highest HU of "extended HU" mode (signed 16-bit storage at intercept 0).
HU_MAX_EXTENDED = 32767.0

#: Linear attenuation of water (1/mm) at an effective ~70 keV, for the streak model.
MU_WATER_PER_MM = 0.0195
#: Saturation of measured line integrals in the streak model (beam hardening / starvation).
STREAK_P_SAT = 4.0

#: Rays (sub-sample points ``(N, 3)``) -> chord ``[t0, t1]`` along the slice normal.
ChordFn = Callable[[FloatArray], tuple[FloatArray, FloatArray]]

ClipMode = Literal["12bit", "extended", "none"]
CLIP_MODES: tuple[ClipMode, ...] = ("12bit", "extended", "none")

_MAX_POINTS = 1_000_000  # sub-samples per chunk when intersecting rays with a solid


class SliceStack(Protocol):
    """The slice planes a solid is integrated over: a phantom's
    :class:`~needlect.synth.scan_geometry.ScanGeometry`, or a real series' planes
    (:mod:`needlect.synth.background`).  Slice ``k``'s pixel ``(r, c)`` is centred at
    ``slice_origins_mm[k] + r * pixel_mm[0] * row_axis + c * pixel_mm[1] * col_axis``; the
    profile runs along ``normal``."""

    @property
    def rows(self) -> int: ...
    @property
    def cols(self) -> int: ...
    @property
    def n_slices(self) -> int: ...
    @property
    def pixel_mm(self) -> tuple[float, float]: ...
    @property
    def slice_thickness_mm(self) -> float: ...
    @property
    def slice_origins_mm(self) -> FloatArray: ...
    @property
    def row_axis(self) -> FloatArray: ...
    @property
    def col_axis(self) -> FloatArray: ...
    @property
    def normal(self) -> FloatArray: ...


@dataclass(frozen=True)
class RenderOptions:
    """How a scene is turned into HU.

    Attributes
    ----------
    ssp:
        slice sensitivity profile shape (FWHM = slice thickness): gaussian, rect or triangle.
    supersample:
        in-plane sub-samples per pixel side for needles and specks.
    clutter_supersample:
        in-plane sub-samples per pixel side for the clutter.
    kernel_sigma_mm:
        sigma (mm) of the in-plane Gaussian blur of the reconstruction kernel (0: none).
    noise_hu:
        standard deviation of the added white noise (HU).
    clip:
        ``"12bit"`` clips to [-1024, 3071], ``"extended"`` to [-1024, 32767], ``"none"``
        leaves values untouched.
    streaks:
        add metal streak artefacts on slices the needle touches.
    streak_strength:
        scale of the streak image (1 = the model's nominal strength).
    streak_views:
        projection angles over 180° for the streak model; None: the angular Nyquist number
        ``ceil(pi/2 * width)`` of its (at most 256 pixels wide) projection, 403, as a scanner's
        500-1200 parallel-beam views resolve.  Fewer views make streaks follow the nearest
        projection angle instead of the needle (a bright ridge along a needle 0.25° off one).
    seed:
        seeds the noise.
    """

    ssp: SspShape = "gaussian"
    supersample: int = 10
    clutter_supersample: int = 3
    kernel_sigma_mm: float = 0.35
    noise_hu: float = 0.0
    clip: ClipMode = "12bit"
    streaks: bool = False
    streak_strength: float = 1.0
    streak_views: int | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        if self.ssp not in SSP_SHAPES:
            raise ValueError(f"RenderOptions.ssp must be one of {SSP_SHAPES}, got {self.ssp!r}")
        if self.clip not in CLIP_MODES:
            raise ValueError(f"RenderOptions.clip must be one of {CLIP_MODES}, got {self.clip!r}")
        if int(self.supersample) < 1 or int(self.clutter_supersample) < 1:
            raise ValueError("RenderOptions.supersample and clutter_supersample must be >= 1")
        if self.streak_views is not None and int(self.streak_views) < 2:
            raise ValueError("RenderOptions.streak_views must be >= 2 (or None)")
        if not (self.kernel_sigma_mm >= 0 and self.noise_hu >= 0 and self.streak_strength >= 0):
            raise ValueError(
                "RenderOptions.kernel_sigma_mm, noise_hu and streak_strength must be >= 0"
            )


@dataclass(frozen=True)
class Occupancy:
    """Sparse fractional occupancy ``W`` (0..1) of one solid in a volume.

    ``blocks`` holds ``(slice, row0, col0, fractions)`` with ``fractions`` a 2-D array covering
    rows ``row0 ..`` and cols ``col0 ..`` of that slice.
    """

    shape: tuple[int, int, int]
    blocks: tuple[tuple[int, int, int, FloatArray], ...]

    def dense(self) -> FloatArray:
        """The occupancy as a full ``(slice, row, col)`` array."""
        out = np.zeros(self.shape, dtype=np.float64)
        for k, r0, c0, w in self.blocks:
            out[k, r0 : r0 + w.shape[0], c0 : c0 + w.shape[1]] += w
        return out

    def slices(self) -> list[int]:
        """Indices of the slices the solid touches."""
        return sorted({k for k, *_ in self.blocks})


# --------------------------------------------------------------------------- ray chords
def _cylinder_chords(
    q: FloatArray, n: FloatArray, root: FloatArray, e: FloatArray, length: float, radius: float
) -> tuple[FloatArray, FloatArray]:
    """``[t0, t1]`` where rays ``q + t n`` are inside the finite cylinder (empty: t0 >= t1)."""
    w = q - root
    we = w @ e
    ne = float(n @ e)
    w_perp = w - we[:, None] * e[None, :]
    n_perp = n - ne * e
    a = float(n_perp @ n_perp)
    b = w_perp @ n_perp
    c = np.einsum("ij,ij->i", w_perp, w_perp) - radius * radius
    inf = np.inf
    if a < 1e-14:  # ray parallel to the axis
        t0 = np.where(c <= 0.0, -inf, inf)
        t1 = np.where(c <= 0.0, inf, -inf)
    else:
        disc = b * b - a * c
        root_disc = np.sqrt(np.clip(disc, 0.0, None))
        hit = disc > 0.0
        t0 = np.where(hit, (-b - root_disc) / a, inf)
        t1 = np.where(hit, (-b + root_disc) / a, -inf)
    if abs(ne) < 1e-14:  # ray parallel to the caps
        inside = (we >= 0.0) & (we <= length)
        c0 = np.where(inside, -inf, inf)
        c1 = np.where(inside, inf, -inf)
    else:
        ta = (0.0 - we) / ne
        tb = (length - we) / ne
        c0, c1 = np.minimum(ta, tb), np.maximum(ta, tb)
    return np.maximum(t0, c0), np.minimum(t1, c1)


def _halfspace_chords(
    q: FloatArray, n: FloatArray, point: FloatArray, normal: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """``[t0, t1]`` where rays ``q + t n`` are in the half-space ``(p - point) . normal <= 0``."""
    g = (q - point) @ normal
    nm = float(n @ normal)
    inf = np.inf
    if abs(nm) < 1e-14:  # ray parallel to the plane
        inside = g <= 0.0
        return np.where(inside, -inf, inf), np.where(inside, inf, -inf)
    t = -g / nm
    if nm > 0.0:
        return np.full_like(g, -inf), t
    return t, np.full_like(g, inf)


def _sphere_chords(
    q: FloatArray, n: FloatArray, center: FloatArray, radius: float
) -> tuple[FloatArray, FloatArray]:
    w = q - center
    b = w @ n
    c = np.einsum("ij,ij->i", w, w) - radius * radius
    disc = b * b - c
    root_disc = np.sqrt(np.clip(disc, 0.0, None))
    hit = disc > 0.0
    return np.where(hit, -b - root_disc, np.inf), np.where(hit, -b + root_disc, -np.inf)


# --------------------------------------------------------------------------- occupancy
def _occupancy(
    geometry: SliceStack,
    p0: FloatArray,
    p1: FloatArray,
    radius: float,
    chord_fn: ChordFn,
    ssp: SspShape,
    supersample: int,
) -> Occupancy:
    """Occupancy of a solid enclosed by the capsule (segment p0-p1, ``radius``)."""
    n = geometry.normal
    row_axis, col_axis = geometry.row_axis, geometry.col_axis
    sr, sc = geometry.pixel_mm
    thickness = float(geometry.slice_thickness_mm)
    reach = ssp_half_support_mm(ssp, thickness) + radius
    origins = geometry.slice_origins_mm
    s = int(supersample)
    sub = (np.arange(s) + 0.5) / s - 0.5
    du, dv = (a.ravel() for a in np.meshgrid(sub, sub, indexing="ij"))
    d0, d1 = float(n @ p0), float(n @ p1)
    blocks: list[tuple[int, int, int, FloatArray]] = []
    for k in range(geometry.n_slices):
        dk = float(n @ origins[k])
        # clip the segment to the slab where the solid can contribute to slice k
        if abs(d1 - d0) < 1e-12:
            if abs(d0 - dk) > reach:
                continue
            s_lo, s_hi = 0.0, 1.0
        else:
            sa = (dk - reach - d0) / (d1 - d0)
            sb = (dk + reach - d0) / (d1 - d0)
            s_lo, s_hi = max(0.0, min(sa, sb)), min(1.0, max(sa, sb))
            if s_lo > s_hi:
                continue
        ends = np.stack([p0 + s_lo * (p1 - p0), p0 + s_hi * (p1 - p0)]) - origins[k]
        r_idx, c_idx = ends @ row_axis / sr, ends @ col_axis / sc
        r0 = max(0, int(np.floor(r_idx.min() - radius / sr - 1)))
        r1 = min(geometry.rows - 1, int(np.ceil(r_idx.max() + radius / sr + 1)))
        c0 = max(0, int(np.floor(c_idx.min() - radius / sc - 1)))
        c1 = min(geometry.cols - 1, int(np.ceil(c_idx.max() + radius / sc + 1)))
        if r0 > r1 or c0 > c1:
            continue
        nr, nc = r1 - r0 + 1, c1 - c0 + 1
        # keep only pixels whose centre lies within radius + half a pixel diagonal of the
        # projected segment (an oblique needle's bounding box is mostly empty)
        ri, ci = np.meshgrid(
            np.arange(r0, r1 + 1, dtype=np.float64),
            np.arange(c0, c1 + 1, dtype=np.float64),
            indexing="ij",
        )
        pa = np.array([r_idx[0] * sr, c_idx[0] * sc])
        seg = np.array([(r_idx[1] - r_idx[0]) * sr, (c_idx[1] - c_idx[0]) * sc])
        rel = np.stack([ri.ravel() * sr, ci.ravel() * sc], axis=1) - pa
        seg2 = float(seg @ seg)
        lam = np.clip(rel @ seg / seg2, 0.0, 1.0) if seg2 > 0 else np.zeros(rel.shape[0])
        dist = np.linalg.norm(rel - lam[:, None] * seg[None, :], axis=1)
        keep = np.flatnonzero(dist <= radius + 0.5 * float(np.hypot(sr, sc)) + 1e-9)
        frac = np.zeros((nr, nc), dtype=np.float64)
        if keep.size == 0:
            continue
        kr, kc = ri.ravel()[keep], ci.ravel()[keep]
        per_chunk = max(1, _MAX_POINTS // (s * s))
        for i0 in range(0, keep.size, per_chunk):
            pr = (kr[i0 : i0 + per_chunk, None] + du[None, :]) * sr
            pc = (kc[i0 : i0 + per_chunk, None] + dv[None, :]) * sc
            q = (
                origins[k][None, None, :]
                + pr[:, :, None] * row_axis[None, None, :]
                + pc[:, :, None] * col_axis[None, None, :]
            ).reshape(-1, 3)
            t0, t1 = chord_fn(q)
            w = chord_weight(t0, t1, ssp, thickness).reshape(pr.shape[0], s * s).mean(axis=1)
            sel = keep[i0 : i0 + per_chunk]
            frac.reshape(-1)[sel] = w
        if np.any(frac > 0.0):
            blocks.append((k, r0, c0, frac))
    shape = (geometry.n_slices, geometry.rows, geometry.cols)
    return Occupancy(shape, tuple(blocks))


def needle_occupancy(
    geometry: SliceStack, needle: Needle, ssp: SspShape = "gaussian", supersample: int = 10
) -> Occupancy:
    """Fractional occupancy of ``needle`` in every voxel of ``geometry`` (exact along the normal,
    ``supersample`` x ``supersample`` midpoint rule in-plane)."""
    root, e, length, radius = needle.root, needle.direction, needle.length_mm, needle.radius_mm
    n = geometry.normal
    bevelled = needle.bevel_deg < 90.0
    if bevelled:  # the face through the point, at bevel_deg to the axis (see Needle)
        side = needle.point_side
        a = math.radians(needle.bevel_deg)
        point = needle.tip + radius * side
        face_normal = math.sin(a) * e - math.cos(a) * side

    def chords(q: FloatArray) -> tuple[FloatArray, FloatArray]:
        t0, t1 = _cylinder_chords(q, n, root, e, length, radius)
        if bevelled:
            b0, b1 = _halfspace_chords(q, n, point, face_normal)
            t0, t1 = np.maximum(t0, b0), np.minimum(t1, b1)
        return t0, t1

    return _occupancy(geometry, needle.root, needle.tip, radius, chords, ssp, supersample)


def sphere_occupancy(
    geometry: ScanGeometry, sphere: Sphere, ssp: SspShape = "gaussian", supersample: int = 10
) -> Occupancy:
    """Fractional occupancy of ``sphere`` (same integration as :func:`needle_occupancy`)."""
    c, radius = sphere.center, float(sphere.radius_mm)
    n = geometry.normal

    def chords(q: FloatArray) -> tuple[FloatArray, FloatArray]:
        return _sphere_chords(q, n, c, radius)

    return _occupancy(geometry, c, c, radius, chords, ssp, supersample)


def rod_occupancy(
    geometry: ScanGeometry, rod: Rod, ssp: SspShape = "gaussian", supersample: int = 10
) -> Occupancy:
    """Fractional occupancy of the (whole, uniform) cylinder of ``rod``."""
    p0, e, length, radius = rod.p0, rod.direction, rod.length_mm, float(rod.radius_mm)
    n = geometry.normal

    def chords(q: FloatArray) -> tuple[FloatArray, FloatArray]:
        return _cylinder_chords(q, n, p0, e, length, radius)

    return _occupancy(geometry, p0, rod.p1, radius, chords, ssp, supersample)


# --------------------------------------------------------------------------- clutter
def render_clutter(geometry: ScanGeometry, clutter: Clutter, supersample: int = 3) -> FloatArray:
    """The z-invariant clutter as one ``(rows, cols)`` HU image (the same on every slice)."""
    s = int(supersample)
    x, y, _ = geometry.pixel_xy_mm(s)
    hu = clutter.hu_at(x, y)
    return np.asarray(hu.reshape(geometry.rows, s, geometry.cols, s).mean(axis=(1, 3)))


# --------------------------------------------------------------------------- streaks
def metal_streaks_hu(
    excess_hu: FloatArray,
    pixel_mm: tuple[float, float],
    strength: float = 1.0,
    views: int | None = None,
) -> FloatArray:
    """Streak image (HU, same shape) caused by the metal excess image ``excess_hu`` of a slice.

    See the module docstring for the model.  The projection runs at most 256 pixels wide, at
    ``views`` angles over 180° (None: the angular Nyquist number, see
    :attr:`RenderOptions.streak_views`).
    """
    from scipy.ndimage import map_coordinates
    from skimage.transform import iradon, radon

    rows, cols = excess_hu.shape
    f = max(1, int(np.ceil(max(rows, cols) / 256)))
    size = int(np.ceil(max(rows, cols) / f))
    padded = np.zeros((size * f, size * f), dtype=np.float64)
    padded[:rows, :cols] = excess_hu
    small = padded.reshape(size, f, size, f).mean(axis=(1, 3))
    pix = float(np.sqrt(pixel_mm[0] * pixel_mm[1])) * f
    mu = small / 1000.0 * MU_WATER_PER_MM  # excess attenuation, 1/mm
    n_views = int(views) if views is not None else math.ceil(0.5 * math.pi * size)
    theta = np.linspace(0.0, 180.0, n_views, endpoint=False)
    p = radon(mu, theta=theta, circle=False) * pix
    p_meas = STREAK_P_SAT * (1.0 - np.exp(-p / STREAK_P_SAT))
    dmu = iradon((p_meas - p) / pix, theta=theta, circle=False, output_size=size)
    dhu = dmu / MU_WATER_PER_MM * 1000.0 * float(strength)
    if f == 1:
        return np.asarray(dhu[:rows, :cols], dtype=np.float64)
    # block i of the small grid is centred on full-resolution pixel f*i + (f-1)/2
    rr = (np.arange(rows) - (f - 1) / 2.0) / f
    cc = (np.arange(cols) - (f - 1) / 2.0) / f
    coords = np.meshgrid(rr, cc, indexing="ij")
    return np.asarray(map_coordinates(dhu, coords, order=1, mode="nearest"), dtype=np.float64)


# --------------------------------------------------------------------------- volume
def clip_range_hu(mode: ClipMode) -> tuple[float, float] | None:
    """The HU range a clip mode keeps (``None`` for no clipping)."""
    if mode == "12bit":
        return HU_FLOOR, HU_MAX_12BIT
    if mode == "extended":
        return HU_FLOOR, HU_MAX_EXTENDED
    return None


def volume_from_geometry(
    geometry: ScanGeometry, hu: NDArray[np.floating], identity: SeriesIdentity | None = None
) -> CTVolume:
    """Wrap an HU array of ``geometry``'s shape as a :class:`CTVolume` with its geometry."""
    return CTVolume(
        hu=np.asarray(hu, dtype=np.float32),
        slice_origins_mm=geometry.slice_origins_mm,
        row_axis=geometry.row_axis,
        col_axis=geometry.col_axis,
        pixel_spacing_mm=geometry.pixel_mm,
        slice_thickness_mm=float(geometry.slice_thickness_mm),
        identity=identity or SeriesIdentity(series_uid="synthetic", description="needlect phantom"),
    )


def render_volume(
    geometry: ScanGeometry,
    needles: Needle | Sequence[Needle] = (),
    clutter: Clutter = EMPTY_CLUTTER,
    options: RenderOptions | None = None,
    identity: SeriesIdentity | None = None,
) -> CTVolume:
    """Render a CT volume of ``geometry`` showing ``needles`` (none, one or several) in
    ``clutter``.

    Deterministic: the only randomness is the noise, seeded by ``options.seed``.
    """
    opts = options or RenderOptions()
    needle_list: list[Needle] = [needles] if isinstance(needles, Needle) else list(needles)
    shape = (geometry.n_slices, geometry.rows, geometry.cols)
    base = render_clutter(geometry, clutter, opts.clutter_supersample)
    hu = np.empty(shape, dtype=np.float64)
    hu[:] = base[None, :, :]

    specks: Iterable[tuple[Occupancy, float, bool]] = [
        (sphere_occupancy(geometry, sp, opts.ssp, opts.supersample), sp.hu, False)
        for sp in clutter.specks
    ]
    needles_occ: Iterable[tuple[Occupancy, float, bool]] = [
        (needle_occupancy(geometry, nd, opts.ssp, opts.supersample), nd.hu, True)
        for nd in needle_list
    ]
    excess: dict[int, FloatArray] = {}
    other_metal: dict[int, FloatArray] = {}

    def paint(solids: Iterable[tuple[Occupancy, float, bool]]) -> None:
        for occ, solid_hu, is_needle in solids:
            for k, r0, c0, w in occ.blocks:
                view = hu[k, r0 : r0 + w.shape[0], c0 : c0 + w.shape[1]]
                delta = w * (solid_hu - view)
                view += delta
                if opts.streaks and is_needle:
                    img = excess.setdefault(k, np.zeros(shape[1:], dtype=np.float64))
                    img[r0 : r0 + w.shape[0], c0 : c0 + w.shape[1]] += delta

    paint(specks)
    for rod in clutter.solids:
        sub = opts.supersample if rod.metal else opts.clutter_supersample
        for k, r0, c0, w in rod_occupancy(geometry, rod, opts.ssp, sub).blocks:
            view = hu[k, r0 : r0 + w.shape[0], c0 : c0 + w.shape[1]]
            delta = w * (rod.hu - view)
            view += delta
            if opts.streaks and rod.metal:
                img = other_metal.setdefault(k, np.zeros(shape[1:], dtype=np.float64))
                img[r0 : r0 + w.shape[0], c0 : c0 + w.shape[1]] += delta
        core = rod.core()
        if core is not None:  # the core replaces the cortex it lies in
            for k, r0, c0, w in rod_occupancy(geometry, core, opts.ssp, sub).blocks:
                hu[k, r0 : r0 + w.shape[0], c0 : c0 + w.shape[1]] += w * (core.hu - rod.hu)
    paint(needles_occ)
    for k, img in excess.items():  # other metal in the needle's slices streaks with it
        if k in other_metal:
            img += other_metal[k]

    for k, img in sorted(excess.items()):
        hu[k] += metal_streaks_hu(img, geometry.pixel_mm, opts.streak_strength, opts.streak_views)

    if opts.kernel_sigma_mm > 0:
        from scipy.ndimage import gaussian_filter

        sr, sc = geometry.pixel_mm
        sigma = (0.0, opts.kernel_sigma_mm / sr, opts.kernel_sigma_mm / sc)
        hu = gaussian_filter(hu, sigma=sigma, mode="nearest", truncate=4.0)

    out = hu.astype(np.float32)
    if opts.noise_hu > 0:
        rng = np.random.default_rng(opts.seed)
        out += (rng.standard_normal(shape, dtype=np.float32) * np.float32(opts.noise_hu)).astype(
            np.float32
        )
    limits = clip_range_hu(opts.clip)
    if limits is not None:
        np.clip(out, limits[0], limits[1], out=out)
    return volume_from_geometry(geometry, out, identity)
