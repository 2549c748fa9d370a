"""What a recording logs of each scan while the pipeline holds its volume (:func:`log_scan`).

Every kind of study's recording logs its scans the same way; what is kept of a scan once its
volume is gone is a :class:`ScanInfo`, a few numbers its blueprint places the views by.

Entity paths (``NN`` is the scan's 0-based position in the manifest)::

    ct/scan_NN                      AnyValues: y_w_mm, z_ct_mm, z_ct_slice_mm, slice_index,
                                    angle_error_deg, error
    ct/scan_NN/volume               Volume3D (float16 HU, cropped, max-pooled) + Transform3D
                                    whose 3x3 and translation place the grid in patient mm
    ct/scan_NN/slice                the chosen slice as a half-transparent textured quad (Mesh3D)
                                    in its plane (opaque, it would hide the needles behind it)
    ct/scan_NN/needle/voxels        Points3D: the needle's voxels (``needle_voxels_mm``)
    ct/scan_NN/needle/axis          LineStrips3D: the fitted axis, root -> tip
    ct/scan_NN/needle/tip, /root    labelled Points3D
    slices/scan_NN                  Image: the chosen slice windowed to uint8 (L 400 / W 2000)
    slices/scan_NN/needle/axis      LineStrips2D: the axis projected on that slice (pixels)
    slices/scan_NN/needle/ends      labelled Points2D: tip and root projected

and, once a sweep is calibrated (:func:`log_sweep_ends`)::

    ct/sweep_ends/tips, /roots      Points3D: each scan's ``tip_sweep_mm``, ``root_sweep_mm``
    ct/sweep_ends                   LineStrips3D: an offset sweep's tip line and root line

Size budget, per scan: the volume is cropped and pooled to at most
:data:`~needlect.outputs.review.imaging.MAX_VOLUME_VOXELS` voxels (512 KiB as float16;
:mod:`~needlect.outputs.review.imaging`); the 2-D slice is the scan's own matrix as uint8
(256 KiB at 512x512); the 3-D quad's texture at most :data:`MAX_TEXTURE_PX` pixels a side, RGB
(108 KiB); at most :data:`MAX_NEEDLE_POINTS` needle voxels (240 KiB).  At most about 1.1 MiB per
scan before rerun's own compression (an 11-scan 512x512 sweep from ``needlect synth`` makes a
3.7 MB file).  Smaller files also load faster in the viewer, which matters for headless
screenshots.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from needlect.outputs.review.imaging import (
    brightest_slice,
    crop_box,
    downsample_factors,
    max_pool,
    needle_extent,
    pooled_patient_from_voxel,
    volume3d_transform,
    window_to_uint8,
)
from needlect.volume import CTVolume

if TYPE_CHECKING:
    import rerun as rr

    from needlect.detect import NeedleMeasurement
    from needlect.results import ScanResult

#: At most this many pixels along each side of the 3-D quad's texture.
MAX_TEXTURE_PX = 192
#: At most this many needle voxels logged as points per scan (evenly subsampled beyond).
MAX_NEEDLE_POINTS = 20_000
#: HU mapped to the Volume3D's transparent..opaque range: only bone and metal are dense.
VOLUME_RANGE_HU = (300.0, 3000.0)
#: Zoom of each 2-D slice view around its needle: at least this far (mm) from its edges ...
SLICE_VIEW_MARGIN_MM = 25.0
#: ... and the needle from this share of the view's height from its top to this one (the rest
#: below holds the labels drawn under the needle's ends)
SLICE_VIEW_NEEDLE_TOP = 0.1
SLICE_VIEW_NEEDLE_BOTTOM = 0.45

PALETTE = (
    (31, 119, 180),
    (255, 127, 14),
    (44, 160, 44),
    (214, 39, 40),
    (148, 103, 189),
    (140, 86, 75),
    (227, 119, 194),
    (127, 127, 127),
    (188, 189, 34),
    (23, 190, 207),
)
TIP_COLOUR = (255, 60, 60)
ROOT_COLOUR = (60, 200, 255)
AXIS_COLOUR = (255, 220, 0)


@dataclass(frozen=True)
class ScanInfo:
    """What is kept of a scan after its volume is gone (a few numbers)."""

    index: int
    name: str
    title: str
    measured: bool
    has_volume: bool
    has_quad: bool
    has_slice: bool
    slice_index: int | None
    bounds_px: tuple[tuple[float, float], tuple[float, float]] | None
    centre_mm: tuple[float, ...] | None
    ends_mm: tuple[float, ...] | None  # root then tip, LPS mm
    extent_mm: float | None
    y_w_mm: float | None


#: the sweep's tip and root lines and their points (ct/sweep_ends)
SWEEP_ENDS_COLOUR = (0, 200, 255)


def log_sweep_ends(
    rec: rr.RecordingStream, scans: Sequence[ScanResult], *, along_y_w: bool
) -> None:
    """Every scan's tip and root on the sweep's lines (``tip_sweep_mm``, ``root_sweep_mm``) as
    points and, ``along_y_w`` (an offset sweep), the two lines from the first scan's points to
    the last's; a mount sweep's ends lie on planes, shown by their points alone."""
    import rerun as rr

    lines, labels = [], []
    for name, points in (
        ("tips", [s.tip_sweep_mm for s in scans]),
        ("roots", [s.root_sweep_mm for s in scans]),
    ):
        placed = [(s.scan.y_w_mm, p) for s, p in zip(scans, points, strict=True) if p]
        if len(placed) < 2:
            continue
        rec.log(
            f"ct/sweep_ends/{name}",
            rr.Points3D(np.array([p for _, p in placed]), radii=0.4, colors=[SWEEP_ENDS_COLOUR]),
            static=True,
        )
        if along_y_w:
            placed.sort(key=lambda yp: yp[0] if yp[0] is not None else 0.0)
            lines.append(np.array([placed[0][1], placed[-1][1]]))
            labels.append(f"the {name}' line")
    if lines:
        rec.log(
            "ct/sweep_ends",
            rr.LineStrips3D(lines, radii=0.15, colors=[SWEEP_ENDS_COLOUR], labels=labels),
            static=True,
        )


def scan_title(result: ScanResult) -> str:
    """A scan's name for a reader: its label, else its path, else its manifest key."""
    scan = result.scan
    return str(scan.label or scan.path or scan.key)


def log_scan(
    rec: rr.RecordingStream, index: int, result: ScanResult, volume: CTVolume | None
) -> ScanInfo:
    """Log one scan (see the module docstring) and return what is kept of it.

    Parameters
    ----------
    rec:
        the recording's stream.
    index:
        the scan's 0-based position in the manifest.
    result:
        its measurement (or error).
    volume:
        its volume, or ``None`` when it could not be loaded.  Not kept.
    """
    import rerun as rr

    name = f"scan_{index:02d}"
    base = f"ct/{name}"
    m = result.measurement
    colour = PALETTE[index % len(PALETTE)]
    has_volume = has_quad = has_slice = False
    extent: float | None = None
    slice_index: int | None = None
    bounds: tuple[tuple[float, float], tuple[float, float]] | None = None
    if volume is not None:
        extent = _log_volume(rec, f"{base}/volume", volume, m)
        has_volume = True
        slice_index = m.slice_index if m is not None else brightest_slice(volume)
        image = window_to_uint8(volume.hu[slice_index])
        rec.log(f"slices/{name}", rr.Image(image), static=True)
        has_slice = True
        _log_quad(rec, f"{base}/slice", volume, slice_index, image)
        has_quad = True
        if m is not None:
            bounds = _log_slice_needle(rec, f"slices/{name}/needle", volume, slice_index, m)
    if m is not None:
        _log_needle(rec, f"{base}/needle", m, colour)
    rec.log(
        base,
        rr.AnyValues(
            y_w_mm=result.scan.y_w_mm,
            slice_index=None if m is None else m.slice_index,
            z_ct_mm=None if m is None else m.z_ct_mm,
            z_ct_slice_mm=None if m is None else m.z_ct_slice_mm,
            angle_error_deg=result.angle_error_deg,
            error=result.error,
        ),
        static=True,
    )
    return ScanInfo(
        index=index,
        name=name,
        title=scan_title(result),
        measured=m is not None,
        has_volume=has_volume,
        has_quad=has_quad,
        has_slice=has_slice,
        slice_index=slice_index,
        bounds_px=bounds,
        centre_mm=None if m is None else tuple(float(v) for v in m.centre_mm),
        ends_mm=None if m is None else (*map(float, m.root_mm), *map(float, m.tip_mm)),
        extent_mm=extent,
        y_w_mm=result.scan.y_w_mm,
    )


def _log_volume(
    rec: rr.RecordingStream, path: str, volume: CTVolume, m: NeedleMeasurement | None
) -> float:
    """Log the cropped, pooled volume; returns the diagonal of its box in mm."""
    import rerun as rr

    box = crop_box(volume, None if m is None else needle_extent(m))
    crop = volume.hu[box[0][0] : box[0][1], box[1][0] : box[1][1], box[2][0] : box[2][1]]
    spacing = (
        abs(volume.slice_spacing_mm) or float(volume.slice_thickness_mm or 1.0),
        *volume.pixel_spacing_mm,
    )
    factors = downsample_factors(crop.shape, spacing)
    pooled = max_pool(crop, factors).astype(np.float16)
    m4 = pooled_patient_from_voxel(volume.patient_from_voxel, [b[0] for b in box], factors)
    mat, translation = volume3d_transform(m4)
    rec.log(
        path,
        rr.Transform3D(mat3x3=mat, translation=translation),
        rr.Volume3D(
            pooled,
            value_range=VOLUME_RANGE_HU,
            colormap=rr.components.Colormap.Grayscale,
        ),
        static=True,
    )
    return float(np.linalg.norm(mat @ np.asarray(pooled.shape[::-1], dtype=np.float64)))


def _log_quad(
    rec: rr.RecordingStream, path: str, volume: CTVolume, slice_index: int, image: NDArray[np.uint8]
) -> None:
    """Log the chosen slice as a textured quad in its plane in patient space."""
    import rerun as rr

    rows, cols = image.shape
    step = max(1, math.ceil(max(rows, cols) / MAX_TEXTURE_PX))
    tex = image[::step, ::step]
    rgb = np.repeat(tex[:, :, None], 3, axis=2)
    s = float(slice_index)
    corners = volume.voxel_to_patient(
        np.array(
            [
                [s, -0.5, -0.5],
                [s, -0.5, cols - 0.5],
                [s, rows - 0.5, cols - 0.5],
                [s, rows - 0.5, -0.5],
            ]
        )
    )
    rec.log(
        path,
        rr.Mesh3D(
            vertex_positions=corners,
            vertex_texcoords=[[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]],
            triangle_indices=[[0, 2, 1], [0, 3, 2]],
            albedo_texture=rgb,
            face_rendering=rr.components.MeshFaceRendering.DoubleSided,
            albedo_factor=[255, 255, 255, 110],
        ),
        static=True,
    )


def _log_slice_needle(
    rec: rr.RecordingStream, path: str, volume: CTVolume, slice_index: int, m: NeedleMeasurement
) -> tuple[tuple[float, float], tuple[float, float]]:
    """Log the needle's axis and ends on the 2-D slice; returns the slice view's bounds (px)."""
    import rerun as rr

    ends = volume.patient_to_voxel(np.stack([m.root_mm, m.tip_mm]))
    # image pixel (col, row) has its centre at (col + 0.5, row + 0.5)
    px = ends[:, [2, 1]] + 0.5
    rec.log(
        f"{path}/axis",
        rr.LineStrips2D([px], colors=[AXIS_COLOUR], radii=rr.components.Radius.ui_points(1.5)),
        static=True,
    )
    rec.log(
        f"{path}/ends",
        rr.Points2D(
            px,
            labels=["root", "tip"],
            colors=[ROOT_COLOUR, TIP_COLOUR],
            radii=rr.components.Radius.ui_points(4.0),
            show_labels=True,
        ),
        static=True,
    )
    return slice_view_bounds(px, volume.pixel_spacing_mm)


def slice_view_bounds(
    ends_px: NDArray[np.float64], pixel_spacing_mm: tuple[float, float]
) -> tuple[tuple[float, float], tuple[float, float]]:
    """A slice view's square bounds (x then y, image pixels) around the needle's ends
    ``ends_px`` (``(col, row)`` each).

    The labels "root" and "tip" are drawn below their points in screen units, so a small
    thumbnail needs room below the needle's lower end: the needle spans
    :data:`SLICE_VIEW_NEEDLE_TOP` .. :data:`SLICE_VIEW_NEEDLE_BOTTOM` of the view's height, at
    least :data:`SLICE_VIEW_MARGIN_MM` from either edge, and stands in the middle across.
    """
    sr, sc = pixel_spacing_mm
    px = np.asarray(ends_px, dtype=np.float64).reshape(-1, 2)
    lo, hi = px.min(axis=0), px.max(axis=0)
    span = float(max(hi - lo))
    share = SLICE_VIEW_NEEDLE_BOTTOM - SLICE_VIEW_NEEDLE_TOP
    margin_px = SLICE_VIEW_MARGIN_MM / min(sr, sc)
    side = max(span / share, span + 2.0 * margin_px, 1.0)
    top = float(lo[1]) - SLICE_VIEW_NEEDLE_TOP * side
    top = min(top, float(lo[1]) - margin_px)
    mid_x = 0.5 * float(lo[0] + hi[0])
    return (mid_x - 0.5 * side, mid_x + 0.5 * side), (top, top + side)


def _log_needle(
    rec: rr.RecordingStream, path: str, m: NeedleMeasurement, colour: tuple[int, int, int]
) -> None:
    """Log the needle's voxels, its axis and its labelled ends in 3-D."""
    import rerun as rr

    pts = np.asarray(m.needle_voxels_mm, dtype=np.float64).reshape(-1, 3)
    if len(pts) > MAX_NEEDLE_POINTS:
        pts = pts[np.linspace(0, len(pts) - 1, MAX_NEEDLE_POINTS).astype(np.int64)]
    rec.log(f"{path}/voxels", rr.Points3D(pts, radii=0.25, colors=[colour]), static=True)
    rec.log(
        f"{path}/axis",
        rr.LineStrips3D([np.stack([m.root_mm, m.tip_mm])], radii=0.4, colors=[AXIS_COLOUR]),
        static=True,
    )
    rec.log(
        f"{path}/tip",
        rr.Points3D([m.tip_mm], radii=1.0, colors=[TIP_COLOUR], labels=["tip"], show_labels=True),
        static=True,
    )
    rec.log(
        f"{path}/root",
        rr.Points3D(
            [m.root_mm], radii=1.0, colors=[ROOT_COLOUR], labels=["root"], show_labels=True
        ),
        static=True,
    )
