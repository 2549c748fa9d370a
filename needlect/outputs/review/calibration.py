"""The Rerun recording of a calibration: what a person opens to review θ_r.

:class:`CalibrationRecording` is an :data:`~needlect.pipeline.Observer`: the pipeline calls
:meth:`~CalibrationRecording.observe` for every scan while that scan's volume is in memory,
and :meth:`~CalibrationRecording.finish` once with the whole
:class:`~needlect.results.CalibrationResult`.
Nothing of a volume is kept after ``observe`` returns except a few numbers per scan.

It logs to its *own* :class:`rerun.RecordingStream` (never the global one), into an ``.rrd`` file
(headless; written to a temporary file next to the destination and renamed over it when
:meth:`~CalibrationRecording.finish` completes, so an interrupted run leaves no half-written
recording) and/or a viewer it spawns bound to ``127.0.0.1`` only.  A viewer that cannot be
opened (no display, or it does not start) does not stop a recording that also goes to a file:
:attr:`~CalibrationRecording.viewer_error` says why, and the file is written all the same.

Entity paths (``NN`` is the scan's 0-based position in the manifest)::

    ct                              ViewCoordinates LBU: DICOM patient LPS, millimetres
    ct/scan_NN                      AnyValues: y_w_mm, z_ct_mm, z_ct_slice_mm, slice_index, error
    ct/scan_NN/volume               Volume3D (float16 HU, cropped, max-pooled) + Transform3D
                                    whose 3x3 and translation place the grid in patient mm
    ct/scan_NN/slice                the chosen slice as a half-transparent textured quad (Mesh3D)
                                    in its plane (opaque, it would hide the needles behind it)
    ct/scan_NN/needle/voxels        Points3D: the needle's voxels (``needle_voxels_mm``)
    ct/scan_NN/needle/axis          LineStrips3D: the fitted axis, root -> tip
    ct/scan_NN/needle/tip, /root    labelled Points3D
    ct/scan_NN/needle/axis_fit      LineStrips3D: the axis after the sweep (``tip_fit_mm``,
                                    ``root_fit_mm``: moved along z by the sweep's correction of
                                    the scan's depth), where the fit corrected it; left out of
                                    the opening 3-D view (switch it on in the viewer)
    slices/scan_NN                  Image: the chosen slice windowed to uint8 (L 400 / W 2000)
    slices/scan_NN/needle/axis      LineStrips2D: the axis projected on that slice (pixels)
    slices/scan_NN/needle/ends      labelled Points2D: tip and root projected
    sweep/z_ct_mm                   Scalars on the y_W timeline: sub-slice z_CT per scan
    sweep/z_ct_slice_mm             Scalars: the paper's slice z_CT per scan
    sweep/z_ct_fit_mm               Scalars: the z the line was fitted to, where the fit
                                    corrected the scans' z (slice-phase correction) only
    sweep/fit                       Scalars: slope·y_W + intercept at every scan's y_W
    sweep/outliers                  Scalars: the fitted z of scans flagged as outliers
    residuals/residual_mm           Scalars: z_CT - fit (the fitted method's z)
    summary                         TextDocument (Markdown) + AnyValues: θ_r, CI, slope, R², ...

The y_W timeline is a sequence timeline ``y_W_mm`` (whole millimetres) when every scan's y_W is a
whole number of millimetres, otherwise ``y_W_um`` (whole micrometres), so no two y_W positions
collapse; :attr:`CalibrationRecording.timeline` names the one used.  Everything but the sweep
plot is static, so every view shows its data wherever the time cursor is.

Size budget, per scan: the volume is cropped to the needle's bounding box plus
:data:`CROP_MARGIN_MM` (the whole volume when there is no needle), then max-pooled (so a thin
needle survives) by integer factors until it holds at most :data:`MAX_VOLUME_VOXELS` voxels
(512 KiB as float16); the 2-D slice is the scan's own matrix as uint8 (256 KiB at 512x512); the
3-D quad's texture at most :data:`MAX_TEXTURE_PX` pixels a side, RGB (108 KiB); at most
:data:`MAX_NEEDLE_POINTS` needle voxels (240 KiB).  At most about 1.1 MiB per scan before
rerun's own compression (an 11-scan 512x512 sweep from ``needlect synth`` makes a 3.7 MB file).
Smaller files also load faster in the viewer, which matters for headless screenshots.

The blueprint opens on: the 3-D CT view (all scans' needles; the volume and slice quad of one
reference scan, the measured one with the median y_W; the others' volumes can be switched on in
the viewer), the sweep plot and the residual plot over y_W, a grid of the chosen slices (each
zoomed to its needle), and the summary.
"""

from __future__ import annotations

import contextlib
import math
import os
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from needlect.volume import CTVolume

if TYPE_CHECKING:
    import rerun as rr
    import rerun.blueprint as rrb

    from needlect.detect import NeedleMeasurement
    from needlect.results import CalibrationResult, ScanResult, VerificationResult

FloatArray = NDArray[np.float64]

#: Display window for the 2-D slices and the 3-D quad: bone and metal both show.
WINDOW_LEVEL_HU = 400.0
WINDOW_WIDTH_HU = 2000.0
#: Crop margin around the needle's voxels for the 3-D volume (mm, every direction).
CROP_MARGIN_MM = 40.0
#: At most this many voxels per scan volume (float16: 512 KiB).
MAX_VOLUME_VOXELS = 1 << 18
#: At most this many pixels along each side of the 3-D quad's texture.
MAX_TEXTURE_PX = 192
#: At most this many needle voxels logged as points per scan (evenly subsampled beyond).
MAX_NEEDLE_POINTS = 20_000
#: HU mapped to the Volume3D's transparent..opaque range: only bone and metal are dense.
VOLUME_RANGE_HU = (300.0, 3000.0)
#: Zoom of each 2-D slice view around its needle (mm beyond the needle's ends).
SLICE_VIEW_MARGIN_MM = 25.0
#: ... and at least this share of the needle's length
SLICE_VIEW_MARGIN_SHARE = 0.7
#: Default port of a spawned viewer (rerun's own default).
DEFAULT_VIEWER_PORT = 9876

TIMELINE_MM = "y_W_mm"
TIMELINE_UM = "y_W_um"

_PALETTE = (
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
_TIP_COLOUR = (255, 60, 60)
_ROOT_COLOUR = (60, 200, 255)
#: the axis after the sweep: thinner than the scan's own (yellow), so both show where they meet
_FIT_AXIS_COLOUR = (255, 0, 200)


# --------------------------------------------------------------------------- pure helpers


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


def sweep_timeline(y_w_mm: Sequence[float]) -> tuple[str, float]:
    """The y_W timeline's name and its units per millimetre (see the module docstring)."""
    ys = [float(y) for y in y_w_mm]
    if all(abs(y - round(y)) < 1e-9 for y in ys):
        return TIMELINE_MM, 1.0
    return TIMELINE_UM, 1000.0


def _fmt(value: float | None, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "—"
    return f"{value:.{digits}f}"


def _md_cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _scan_title(result: ScanResult) -> str:
    scan = result.scan
    return str(scan.label or scan.path or scan.key)


def summary_markdown(result: CalibrationResult, titles: Sequence[str] | None = None) -> str:
    """The review's Markdown summary: θ_r with its interval and the verdict first (what a
    glance at the view, or its snapshot, must show), then the scans (numbered from 1, as in the
    terminal), the fit's figures, and the errors, warnings and notes."""
    from needlect.outputs.summary import scan_notes, shown_notes  # one grouping of the scans' notes

    fit = result.fit
    tol = result.angle_tolerance_deg
    fitted = "z_ct_mm" if result.method == "subslice" else "z_ct_slice_mm"
    lines = ["# needlect calibration", ""]
    angles = [s.angle_error_deg for s in result.scans if s.angle_error_deg is not None]
    if fit is not None:
        lo, hi = fit.theta_r_ci95_deg
        lines += [f"## θ_r = {fit.theta_r_deg:.4f}°", "", f"95 % interval [{lo:.4f}°, {hi:.4f}°]  "]
        line = (
            f"{fit.n_used} of {len(result.scans)} scans fitted, residual RMS "
            f"{fit.residual_rms_mm:.3f} mm"
        )
        if angles:
            verdict = "within" if max(angles) <= tol else "**outside**"
            line += f"; needle angle error (eq. 24) max {max(angles):.3f}°, {verdict} {tol:.2f}°"
        lines += [line, ""]
    else:
        lines += [
            "## θ_r: no fit",
            "",
            f"**Fit failed:** {result.fit_error or 'unknown reason'}",
            "",
        ]
    lines += [
        f"Study: `{result.study.root}`; method **{result.method}** (fits `{fitted}`)"
        + (f"; slice-phase correction {fit.phase_correction}" if fit is not None else ""),
        "",
    ]
    if fit is not None:
        lines += [line for w in result.warnings for line in (f"**Warning:** {w}.", "")]
    paper = result.method == "paper"
    lines += [
        "## Scans",
        "",
        "| # | scan | y_W (mm) | "
        + ("z_CT slice (mm) | " if paper else "")
        + "z_CT (mm) | ± (mm) | residual (mm) | angle° | fit | warnings / error |",
        "|---|---|---|" + ("---|" if paper else "") + "---|---|---|---|---|---|",
    ]
    shown = [shown_notes(s) for s in result.scans]
    for i, s in enumerate(result.scans):
        m = s.measurement
        title = titles[i] if titles is not None and i < len(titles) else _scan_title(s)
        if s.angle_error_deg is None:
            angle = "—"
        else:
            angle = f"{s.angle_error_deg:.3f}" + ("" if s.angle_error_deg <= tol else " **over**")
        if not s.ok:
            used = "no needle"
        elif s.rejected:
            used = "**left out**"
        elif s.outlier:
            used = "**outlier**" + (" (excluded)" if not s.used_in_fit else "")
        else:
            used = "used" if s.used_in_fit else "—"
        # the scan's warnings (its notes, no problem in themselves, are listed below, grouped)
        notes = list(shown[i][0])
        if s.error:
            notes.insert(0, f"**error:** {s.error}")
        cells = [
            str(s.scan.index + 1),
            _md_cell(title),
            _fmt(s.scan.y_w_mm, 1),
            *([_fmt(m.z_ct_slice_mm if m else None)] if paper else []),
            _fmt(m.z_ct_mm if m else None),
            _fmt(m.z_ct_se_mm if m else None),
            _fmt(s.residual_mm),
            angle,
            used,
            _md_cell("; ".join(notes)) if notes else "",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    if fit is not None:
        lines += [
            "",
            "## Fit",
            "",
            "| quantity | value |",
            "|---|---|",
            f"| slope a (z_CT per y_W) | {fit.slope:.6f} ± {fit.slope_se:.6f} |",
            f"| intercept b (mm) | {fit.intercept_mm:.3f} |",
            f"| R² | {fit.r2:.6f} |",
            f"| scans used / measured / total | {fit.n_used} / {sum(s.ok for s in result.scans)}"
            f" / {len(result.scans)} |",
        ]
        if (mc := result.motion) is not None:
            lines += [
                f"| needle's motion per mm of y_W (mm, x and z) | {mc.step_scale:.4f} ± "
                f"{mc.step_scale_se:.4f} |",
                f"| θ_r from the x and z slopes (deg) | {mc.theta_r_deg:.4f} ± "
                f"{mc.theta_r_se_deg:.4f} |",
            ]
            if mc.pitch_deg is not None and mc.pitch_se_deg is not None:
                lines.append(
                    f"| pitch of y_W below horizontal (deg) | {mc.pitch_deg:.3f} ± "
                    f"{mc.pitch_se_deg:.3f} |"
                )
        if (sd := result.direction) is not None:
            x, y, z = sd.direction
            lines.append(
                f"| needle direction over the sweep (mean of {sd.n_scans}) | ({x:+.4f}, "
                f"{y:+.4f}, {z:+.4f}) ± {sd.direction_se_deg:.3f}° |"
            )
            if sd.angle_error_deg is not None:
                lines.append(f"| its angle error, eq. 24 (deg) | {sd.angle_error_deg:.4f} |")
    problems = [
        f"- scan {s.scan.index + 1} ({_scan_title(s)}): {s.error}" for s in result.scans if s.error
    ]
    problems += [
        f"- scan {s.scan.index + 1} ({_scan_title(s)}): {s.rejected}"
        for s in result.scans
        if s.rejected
    ]
    if result.fit_error:
        problems.append(f"- fit: {result.fit_error}")
    warnings = scan_notes(
        [(s.scan.index + 1, w) for s, (ws, _) in zip(result.scans, shown, strict=True) for w in ws],
        prefix="- ",
    )
    infos = scan_notes(
        [(s.scan.index + 1, n) for s, (_, ns) in zip(result.scans, shown, strict=True) for n in ns],
        prefix="- ",
    )
    if problems:
        lines += ["", "## Errors", "", *problems]
    if warnings:
        lines += ["", "## Warnings", "", *warnings]
    if infos:
        lines += ["", "## Notes (no problem in themselves)", "", *infos]
    lines.append("")
    return "\n".join(lines)


# --------------------------------------------------------------------------- viewer


def rerun_cli_binary() -> Path:
    """The real ``rerun`` viewer binary inside the ``rerun_cli`` package (not the wrapper)."""
    import importlib.util

    spec = importlib.util.find_spec("rerun_cli")
    if spec is None or spec.origin is None:
        raise FileNotFoundError("the rerun_cli package (rerun's viewer binary) is not installed")
    exe = Path(spec.origin).parent / ("rerun.exe" if os.name == "nt" else "rerun")
    if not exe.is_file():
        raise FileNotFoundError(f"{exe}: rerun viewer binary not found")
    return exe


def _port_open(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.settimeout(0.2)
        return sock.connect_ex(("127.0.0.1", port)) == 0


def viewer_command(port: int = DEFAULT_VIEWER_PORT) -> list[str]:
    """The command line of a viewer that listens on ``127.0.0.1:port`` only."""
    return [
        str(rerun_cli_binary()),
        "--bind",
        "127.0.0.1",
        "--port",
        str(port),
        "--hide-welcome-screen",
    ]


def display_problem() -> str | None:
    """Why a viewer window cannot open here (no display on an X11/Wayland system), or None.

    macOS and Windows always have their own display; elsewhere a window needs ``DISPLAY`` (X11)
    or ``WAYLAND_DISPLAY``."""
    if sys.platform in ("darwin", "win32"):
        return None
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return None
    return "no display (DISPLAY and WAYLAND_DISPLAY are unset)"


def spawn_local_viewer(port: int = DEFAULT_VIEWER_PORT, timeout_s: float = 15.0) -> str:
    """Start a rerun viewer bound to 127.0.0.1 (unless one already listens there); its gRPC URL.

    ``rerun.spawn`` would start the viewer on rerun's default bind address, all interfaces, so
    the viewer is started here with ``--bind 127.0.0.1``, detached (its own session), and with
    ``RERUN_APP_ONLY=true`` (no analytics opt-in prompt).

    Raises :class:`RuntimeError` at once without a display (:func:`display_problem`) or when
    the viewer exits before it listens, else after ``timeout_s``; :class:`OSError` when its
    binary is missing or cannot be run.
    """
    url = f"rerun+http://127.0.0.1:{port}/proxy"
    if _port_open(port):
        return url
    problem = display_problem()
    if problem is not None:
        raise RuntimeError(problem)
    env = {**os.environ, "RERUN_APP_ONLY": "true"}
    cmd = viewer_command(port)
    viewer = subprocess.Popen(
        cmd,
        env=env,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if _port_open(port):
            return url
        code = viewer.poll()
        if code is not None:
            raise RuntimeError(
                f"the rerun viewer exited (code {code}) before it listened on 127.0.0.1:{port}"
            )
        time.sleep(0.1)
    raise RuntimeError(f"the rerun viewer did not start listening on 127.0.0.1:{port}")


# --------------------------------------------------------------------------- the recording


@dataclass(frozen=True)
class _ScanInfo:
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


def _calibration(result: CalibrationResult | VerificationResult) -> CalibrationResult:
    from needlect.results import CalibrationResult

    if not isinstance(result, CalibrationResult):
        raise TypeError(f"a calibration recording cannot record a {type(result).__name__}")
    return result


class StudyRecording:
    """A Rerun recording of one study: each scan's volume and needle while the pipeline has it
    (:meth:`observe`), then the result and the layout (:meth:`finish`), which each kind of study
    gives: :class:`CalibrationRecording` and
    :class:`~needlect.outputs.review.verification.VerificationRecording` (see the module
    docstring for what is logged).

    Parameters
    ----------
    rrd_path:
        save the recording there (headless; no viewer needed).  Written atomically when
        :meth:`finish` completes.
    spawn:
        also start a viewer (bound to 127.0.0.1) and stream to it.  With an ``rrd_path``, a
        viewer that cannot be started leaves the recording to the file alone and
        :attr:`viewer_error` says why; without one, the error is raised.
    application_id:
        rerun application id.
    recording_name:
        a human-readable name for the recording (shown in the viewer).
    viewer_port:
        port of the spawned viewer.
    """

    def __init__(
        self,
        *,
        rrd_path: Path | None,
        spawn: bool = False,
        application_id: str = "needlect",
        recording_name: str | None = None,
        viewer_port: int = DEFAULT_VIEWER_PORT,
    ) -> None:
        import rerun as rr

        if rrd_path is None and not spawn:
            raise ValueError(f"{type(self).__name__} needs an rrd_path, spawn=True, or both")
        self.rrd_path = Path(rrd_path) if rrd_path is not None else None
        self._scans: dict[int, _ScanInfo] = {}
        self._finished = False
        self._stack = contextlib.ExitStack()
        self.timeline = TIMELINE_MM
        rec = rr.RecordingStream(application_id, make_default=False, make_thread_default=False)
        rec.set_log_tick_enabled(False)
        rec.set_log_time_enabled(False)
        if recording_name:
            rec.send_recording_name(recording_name)
        rec.log("ct", rr.ViewCoordinates.LBU, static=True)
        self._stream: rr.RecordingStream = rec
        self._spawn = spawn
        self._viewer_port = viewer_port
        self._sinks_open = False
        #: why the viewer asked for (``spawn``) could not be opened, or None
        self.viewer_error: str | None = None

    @property
    def rec(self) -> rr.RecordingStream:
        """The stream, its sinks opened on first use.

        The file (and the viewer) are opened only when there is something to record, so a study
        that fails before its first scan (e.g. an invalid manifest) leaves no file behind and
        starts no viewer; what was logged before is buffered by rerun and forwarded.
        """
        if not self._sinks_open and not self._finished:
            self._open_sinks()
        return self._stream

    def _open_sinks(self) -> None:
        import rerun as rr

        self._sinks_open = True
        sinks: list[Any] = []
        try:
            if self.rrd_path is not None:
                from needlect.outputs.write import atomic_path

                tmp = self._stack.enter_context(atomic_path(self.rrd_path))
                sinks.append(rr.FileSink(str(tmp)))
            if self._spawn:
                try:
                    url = spawn_local_viewer(self._viewer_port)
                except (RuntimeError, OSError) as exc:
                    if self.rrd_path is None:  # nowhere else to record to
                        raise
                    self.viewer_error = str(exc)
                else:
                    sinks.append(rr.GrpcSink(url))
            self._stream.set_sinks(*sinks)
        except BaseException:
            self._finished = True
            # the atomic write's failure path: the temporary file goes, the destination stays
            self._stack.__exit__(*sys.exc_info())
            raise

    # ------------------------------------------------------------------ context manager
    def __enter__(self) -> StudyRecording:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if not self._finished:
            self.abort()

    def abort(self) -> None:
        """Close the recording without finishing it; a half-written ``.rrd`` is removed."""
        if self._finished:
            return
        self._finished = True
        with contextlib.suppress(Exception):
            self._stream.disconnect()
        # leave the destination untouched: the atomic write's cleanup path removes the temp file
        self._stack.__exit__(RuntimeError, RuntimeError("recording aborted"), None)

    # ------------------------------------------------------------------ per scan
    def observe(self, index: int, result: ScanResult, volume: CTVolume | None) -> None:
        """Log one scan while its volume is in memory (an :data:`~needlect.pipeline.Observer`).

        Parameters
        ----------
        index:
            the scan's 0-based position in the manifest.
        result:
            its measurement (or error).
        volume:
            its volume, or ``None`` when it could not be loaded.  Not kept.
        """
        import rerun as rr

        if self._finished:
            raise RuntimeError("observe() after finish()")
        rec = self.rec
        name = f"scan_{index:02d}"
        base = f"ct/{name}"
        m = result.measurement
        colour = _PALETTE[index % len(_PALETTE)]
        has_volume = has_quad = has_slice = False
        extent: float | None = None
        slice_index: int | None = None
        bounds: tuple[tuple[float, float], tuple[float, float]] | None = None
        if volume is not None:
            extent = self._log_volume(f"{base}/volume", volume, m)
            has_volume = True
            slice_index = m.slice_index if m is not None else _brightest_slice(volume)
            image = window_to_uint8(volume.hu[slice_index])
            rec.log(f"slices/{name}", rr.Image(image), static=True)
            has_slice = True
            self._log_quad(f"{base}/slice", volume, slice_index, image)
            has_quad = True
            if m is not None:
                bounds = self._log_slice_needle(f"slices/{name}/needle", volume, slice_index, m)
        if m is not None:
            self._log_needle(f"{base}/needle", m, colour)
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
        self._scans[index] = _ScanInfo(
            index=index,
            name=name,
            title=_scan_title(result),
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

    def _log_volume(self, path: str, volume: CTVolume, m: NeedleMeasurement | None) -> float:
        """Log the cropped, pooled volume; returns the diagonal of its box in mm."""
        import rerun as rr

        box = crop_box(volume, None if m is None else _needle_extent(m))
        crop = volume.hu[box[0][0] : box[0][1], box[1][0] : box[1][1], box[2][0] : box[2][1]]
        spacing = (
            abs(volume.slice_spacing_mm) or float(volume.slice_thickness_mm or 1.0),
            *volume.pixel_spacing_mm,
        )
        factors = downsample_factors(crop.shape, spacing)
        pooled = max_pool(crop, factors).astype(np.float16)
        m4 = pooled_patient_from_voxel(volume.patient_from_voxel, [b[0] for b in box], factors)
        mat, translation = volume3d_transform(m4)
        self.rec.log(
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
        self, path: str, volume: CTVolume, slice_index: int, image: NDArray[np.uint8]
    ) -> None:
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
        self.rec.log(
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
        self, path: str, volume: CTVolume, slice_index: int, m: NeedleMeasurement
    ) -> tuple[tuple[float, float], tuple[float, float]]:
        import rerun as rr

        ends = volume.patient_to_voxel(np.stack([m.root_mm, m.tip_mm]))
        # image pixel (col, row) has its centre at (col + 0.5, row + 0.5)
        px = ends[:, [2, 1]] + 0.5
        self.rec.log(
            f"{path}/axis",
            rr.LineStrips2D(
                [px], colors=[(255, 220, 0)], radii=rr.components.Radius.ui_points(1.5)
            ),
            static=True,
        )
        self.rec.log(
            f"{path}/ends",
            rr.Points2D(
                px,
                labels=["root", "tip"],
                colors=[_ROOT_COLOUR, _TIP_COLOUR],
                radii=rr.components.Radius.ui_points(4.0),
                show_labels=True,
            ),
            static=True,
        )
        sr, sc = volume.pixel_spacing_mm
        # the margin grows with the needle, so that its end labels (drawn beside the points, in
        # screen units) stay inside a small thumbnail of a long needle
        margin = max(SLICE_VIEW_MARGIN_MM, SLICE_VIEW_MARGIN_SHARE * float(m.length_mm))
        pad = np.array([margin / sc, margin / sr])
        lo = np.clip(px.min(axis=0) - pad, 0.0, None)
        hi = px.max(axis=0) + pad
        # square-ish bounds so the slice is not stretched
        half = 0.5 * float(max(hi - lo))
        mid = 0.5 * (lo + hi)
        return (
            (float(mid[0] - half), float(mid[0] + half)),
            (float(mid[1] - half), float(mid[1] + half)),
        )

    def _log_needle(self, path: str, m: NeedleMeasurement, colour: tuple[int, int, int]) -> None:
        import rerun as rr

        rec = self.rec
        pts = np.asarray(m.needle_voxels_mm, dtype=np.float64).reshape(-1, 3)
        if len(pts) > MAX_NEEDLE_POINTS:
            pts = pts[np.linspace(0, len(pts) - 1, MAX_NEEDLE_POINTS).astype(np.int64)]
        rec.log(f"{path}/voxels", rr.Points3D(pts, radii=0.25, colors=[colour]), static=True)
        rec.log(
            f"{path}/axis",
            rr.LineStrips3D([np.stack([m.root_mm, m.tip_mm])], radii=0.4, colors=[(255, 220, 0)]),
            static=True,
        )
        rec.log(
            f"{path}/tip",
            rr.Points3D(
                [m.tip_mm], radii=1.0, colors=[_TIP_COLOUR], labels=["tip"], show_labels=True
            ),
            static=True,
        )
        rec.log(
            f"{path}/root",
            rr.Points3D(
                [m.root_mm], radii=1.0, colors=[_ROOT_COLOUR], labels=["root"], show_labels=True
            ),
            static=True,
        )

    # ------------------------------------------------------------------ the end
    def finish(self, result: CalibrationResult | VerificationResult) -> None:
        """Log the result (:meth:`log_result`), send the blueprint, and close the recording;
        on any failure the recording is aborted (nothing half-written is left).

        Scans the pipeline never passed to :meth:`observe` (e.g. because loading failed) still
        get their row in the summary and their point in the sweep plot when measured.
        """
        if self._finished:
            raise RuntimeError("finish() called twice")
        try:
            self.log_result(result)
            rec = self.rec
            rec.send_blueprint(self.blueprint(result), make_active=True, make_default=True)
            rec.flush()
            rec.disconnect()
        except BaseException:
            self.abort()
            raise
        self._finished = True
        self._stack.close()  # renames the temporary file over rrd_path

    def scan_infos(self) -> list[_ScanInfo]:
        """What :meth:`observe` recorded of each scan, in scan order."""
        return [self._scans[i] for i in sorted(self._scans)]

    def log_result(self, result: Any) -> None:
        """Log the study's result (each kind of study its own)."""
        raise NotImplementedError

    def blueprint(self, result: Any) -> rrb.Blueprint:
        """The recording's layout for the study's result (each kind of study its own)."""
        raise NotImplementedError


class CalibrationRecording(StudyRecording):
    """A Rerun recording of one calibration: the scans (:class:`StudyRecording`), then the sweep,
    its fit and the summary.

    Examples
    --------
    >>> rec = CalibrationRecording(rrd_path=Path("out/calibration.rrd"))  # doctest: +SKIP
    >>> result = calibrate_study(study_dir, observer=rec.observe)  # doctest: +SKIP
    >>> rec.finish(result)  # doctest: +SKIP
    """

    def log_result(self, result: CalibrationResult) -> None:
        """The sweep, the fit and the summary."""
        import rerun as rr

        result = _calibration(result)

        self._log_sweep(result)
        for index, s in enumerate(result.scans):
            if s.tip_fit_mm is not None and s.root_fit_mm is not None:
                self.rec.log(
                    f"ct/scan_{index:02d}/needle/axis_fit",
                    rr.LineStrips3D(
                        [np.array([s.root_fit_mm, s.tip_fit_mm])],
                        radii=0.25,
                        colors=[_FIT_AXIS_COLOUR],
                    ),
                    static=True,
                )
        titles = [_scan_title(s) for s in result.scans]
        fit = result.fit
        self.rec.log(
            "summary",
            rr.TextDocument(summary_markdown(result, titles), media_type=rr.MediaType.MARKDOWN),
            rr.AnyValues(
                method=result.method,
                theta_r_deg=None if fit is None else fit.theta_r_deg,
                theta_r_ci95_lo_deg=None if fit is None else fit.theta_r_ci95_deg[0],
                theta_r_ci95_hi_deg=None if fit is None else fit.theta_r_ci95_deg[1],
                slope=None if fit is None else fit.slope,
                intercept_mm=None if fit is None else fit.intercept_mm,
                r2=None if fit is None else fit.r2,
                residual_rms_mm=None if fit is None else fit.residual_rms_mm,
                fit_error=result.fit_error,
                n_scans=len(result.scans),
                n_measured=sum(s.ok for s in result.scans),
            ),
            static=True,
        )

    def _log_sweep(self, result: CalibrationResult) -> None:
        import rerun as rr

        rec = self.rec
        ys = [s.scan.y_w_mm for s in result.scans if s.scan.y_w_mm is not None]
        self.timeline, per_mm = sweep_timeline(ys)
        fit = result.fit
        # the z the line was fitted to: where the fit corrected the scans' own z_CT (on gapped
        # thick stacks these scatter by up to a millimetre about the line), the corrected ones
        corrected = fit is not None and fit.phase_corrected
        fitted_z = "z_ct_mm" if result.method == "subslice" else "z_ct_slice_mm"
        if corrected:
            fitted_z = "z_ct_fit_mm"
        styles: list[tuple[str, Any]] = [
            (
                "sweep/z_ct_mm",
                rr.SeriesPoints(
                    colors=[(31, 119, 180)],
                    names=["z_CT sub-slice (mm)"],
                    markers=[rr.components.MarkerShape.Circle],
                    marker_sizes=[4.0],
                ),
            ),
            (
                "sweep/z_ct_slice_mm",
                rr.SeriesPoints(
                    colors=[(255, 127, 14)],
                    names=["z_CT paper slice (mm)"],
                    markers=[rr.components.MarkerShape.Diamond],
                    marker_sizes=[4.0],
                ),
            ),
            (
                "sweep/z_ct_fit_mm",
                rr.SeriesPoints(
                    colors=[(23, 190, 207)],
                    names=["z_CT corrected (mm)"],
                    markers=[rr.components.MarkerShape.Up],
                    marker_sizes=[4.0],
                ),
            ),
            (
                "sweep/fit",
                rr.SeriesLines(colors=[(44, 160, 44)], widths=[2.0], names=[f"fit of {fitted_z}"]),
            ),
            (
                "sweep/outliers",
                rr.SeriesPoints(
                    colors=[(214, 39, 40)],
                    names=["outlier"],
                    markers=[rr.components.MarkerShape.Cross],
                    marker_sizes=[8.0],
                ),
            ),
            (
                "residuals/residual_mm",
                rr.SeriesPoints(
                    colors=[(148, 103, 189)],
                    names=[f"residual of {fitted_z} (mm)"],
                    markers=[rr.components.MarkerShape.Circle],
                    marker_sizes=[4.0],
                ),
            ),
        ]
        has_outliers = any(s.outlier for s in result.scans)
        for path, style in styles:
            if path == "sweep/outliers" and not has_outliers:
                continue
            if path == "sweep/z_ct_fit_mm" and not corrected:
                continue
            rec.log(path, style, static=True)
        try:
            for s in result.scans:
                y = s.scan.y_w_mm
                if y is None:
                    continue
                rec.set_time(self.timeline, sequence=round(y * per_mm))
                m = s.measurement
                if m is not None:
                    rec.log("sweep/z_ct_mm", rr.Scalars([m.z_ct_mm]))
                    rec.log("sweep/z_ct_slice_mm", rr.Scalars([m.z_ct_slice_mm]))
                if corrected and s.z_fit_mm is not None:
                    rec.log("sweep/z_ct_fit_mm", rr.Scalars([s.z_fit_mm]))
                if fit is not None:
                    rec.log("sweep/fit", rr.Scalars([fit.slope * y + fit.intercept_mm]))
                if s.residual_mm is not None:
                    rec.log("residuals/residual_mm", rr.Scalars([s.residual_mm]))
                if s.outlier and m is not None:
                    z_out = s.z_fit_mm if s.z_fit_mm is not None else s.z_for(result.method)
                    rec.log("sweep/outliers", rr.Scalars([z_out or 0.0]))
        finally:
            rec.reset_time()  # set_time is sticky: nothing after this lands on the y_W timeline

    def blueprint(self, result: CalibrationResult) -> rrb.Blueprint:
        """The layout the recording opens on (3-D CT, slices, sweep plot, residuals, summary)."""
        import rerun as rr
        import rerun.blueprint as rrb

        result = _calibration(result)
        infos = self.scan_infos()
        ref = _reference_scan(infos)
        contents = ["+ $origin/**"]
        # the axes after the sweep lie within a millimetre of the scans' own (on the demo's
        # contiguous slices within 0.1 mm, where the two lines z-fight): in the recording, and
        # switched on in the viewer's blueprint panel, not in the opening view
        contents += [f"- ct/{info.name}/needle/axis_fit" for info in infos]
        for info in infos:
            if ref is not None and info.index == ref.index:
                continue
            contents += [f"- ct/{info.name}/volume/**", f"- ct/{info.name}/slice/**"]
        eye = None
        ends = [np.reshape(i.ends_mm, (2, 3)) for i in infos if i.ends_mm is not None]
        if ends:
            pts = np.vstack(ends)
            lo, hi = pts.min(axis=0), pts.max(axis=0)
            target = 0.5 * (lo + hi)
            # far enough to hold every scan's needle and some of its surroundings
            distance = 1.4 * (float(np.linalg.norm(hi - lo)) + CROP_MARGIN_MM)
            # from the feet, anterior up, patient's left on the right: the radiological view of
            # an axial slice, so a sweep's needles stand side by side; a slight tilt shows depth
            view_dir = np.array([0.15, -0.3, -1.0])
            eye = rrb.EyeControls3D(
                kind=rrb.Eye3DKind.Orbital,
                position=target + distance * view_dir / np.linalg.norm(view_dir),
                look_target=target,
                eye_up=[0.0, -1.0, 0.0],
            )
        # "tip"/"root" labels on the reference scan's needle only: eleven pairs of labels hide
        # the needles they name (the points stay; a click on one shows its label)
        quiet = rr.Points3D.from_fields(show_labels=False)
        overrides: dict[Any, Any] = {
            f"/ct/{info.name}/needle/{end}": quiet.visualizer()
            for info in infos
            if info.measured and (ref is None or info.index != ref.index)
            for end in ("tip", "root")
        }
        view3d = rrb.Spatial3DView(
            origin="ct",
            contents=contents,
            name="CT, patient LPS (mm)",
            overrides=overrides or None,
            eye_controls=eye,
            line_grid=rrb.LineGrid3D(visible=False),
        )
        slice_views: list[rrb.View] = []
        for info in infos:
            if not info.has_slice:
                continue
            title = f"{info.name}: slice {info.slice_index}" + (
                "" if info.measured else " (no needle)"
            )
            bounds = None
            if info.bounds_px is not None:
                bounds = rrb.VisualBounds2D(x_range=info.bounds_px[0], y_range=info.bounds_px[1])
            slice_views.append(
                rrb.Spatial2DView(origin=f"slices/{info.name}", name=title, visual_bounds=bounds)
            )
        axis_unit = "mm" if self.timeline == TIMELINE_MM else "µm"
        z_range, res_range, t_range = _plot_ranges(result, self.timeline)
        x_axis = None
        if t_range is not None:
            x_axis = rrb.TimeAxis(
                view_range=rrb.TimeRange(
                    start=rrb.TimeRangeBoundary.absolute(seq=t_range[0]),
                    end=rrb.TimeRangeBoundary.absolute(seq=t_range[1]),
                )
            )
        # the legend in the corner the fitted line stays away from
        rising = result.fit is None or result.fit.slope >= 0.0
        legend = rrb.Corner2D.RightBottom if rising else rrb.Corner2D.RightTop
        plots = rrb.Horizontal(
            rrb.TimeSeriesView(
                origin="sweep",
                name=f"z_CT (mm) vs y_W ({axis_unit})",
                plot_legend=legend,
                axis_x=x_axis,
                axis_y=None if z_range is None else rrb.ScalarAxis(range=z_range),
            ),
            rrb.TimeSeriesView(
                origin="residuals",
                name="residual (mm)",
                axis_x=x_axis,
                axis_y=None if res_range is None else rrb.ScalarAxis(range=res_range),
            ),
            column_shares=[3, 2],
        )
        left = rrb.Vertical(view3d, plots, row_shares=[3, 2])
        text = rrb.TextDocumentView(origin="summary", name="Summary")
        right_parts: list[rrb.Container | rrb.View] = []
        if slice_views:
            right_parts.append(rrb.Grid(*slice_views, name="chosen slices"))
        right_parts.append(text)
        right = rrb.Vertical(*right_parts, row_shares=[3, 2] if slice_views else None)
        return rrb.Blueprint(
            rrb.Horizontal(left, right, column_shares=[3, 2]),
            rrb.TimePanel(timeline=self.timeline, state="collapsed", play_state="paused"),
            rrb.SelectionPanel(state="collapsed"),
            rrb.BlueprintPanel(state="collapsed"),
            auto_layout=False,
            auto_views=False,
        )


def _plot_ranges(
    result: CalibrationResult, timeline: str
) -> tuple[tuple[float, float] | None, tuple[float, float] | None, tuple[int, int] | None]:
    """Fixed axis ranges for the sweep plot, the residual plot and the y_W axis.

    Fixed rather than left to the viewer, which may open on a default range before it has seen
    the data (so a z of 100 mm would sit off screen).
    """
    fit = result.fit
    per_mm = 1.0 if timeline == TIMELINE_MM else 1000.0
    ys = [float(s.scan.y_w_mm) for s in result.scans if s.scan.y_w_mm is not None]
    zs: list[float] = []
    for s in result.scans:
        m = s.measurement
        if m is not None:
            zs += [m.z_ct_mm, m.z_ct_slice_mm]
        if s.z_fit_mm is not None:
            zs.append(s.z_fit_mm)
    if fit is not None:
        zs += [fit.slope * y + fit.intercept_mm for y in ys]
    zs = [z for z in zs if math.isfinite(z)]
    z_range = None
    if zs:
        pad = max(0.5, 0.08 * (max(zs) - min(zs)))
        z_range = (min(zs) - pad, max(zs) + pad)
    res = [abs(s.residual_mm) for s in result.scans if s.residual_mm is not None]
    res_range = None
    if res:
        half = max(0.05, 1.3 * max(res))
        res_range = (-half, half)
    t_range = None
    if ys:
        pad = max(1.0, 0.05 * (max(ys) - min(ys)))
        t_range = (round((min(ys) - pad) * per_mm), round((max(ys) + pad) * per_mm))
    return z_range, res_range, t_range


def _reference_scan(infos: Sequence[_ScanInfo]) -> _ScanInfo | None:
    """The scan whose volume the 3-D view shows: the measured one with the median y_W."""
    shown = [i for i in infos if i.has_volume]
    if not shown:
        return None
    measured = [i for i in shown if i.measured and i.y_w_mm is not None]
    if not measured:
        return shown[0]
    measured.sort(key=lambda i: float(i.y_w_mm or 0.0))
    return measured[(len(measured) - 1) // 2]


def _brightest_slice(volume: CTVolume) -> int:
    """The slice holding the volume's brightest voxel (what to show when there is no needle)."""
    return int(np.argmax(volume.hu.reshape(volume.n_slices, -1).max(axis=1)))


def _needle_extent(m: NeedleMeasurement) -> FloatArray:
    pts = np.asarray(m.needle_voxels_mm, dtype=np.float64).reshape(-1, 3)
    return np.vstack([pts, m.tip_mm[None, :], m.root_mm[None, :]])
