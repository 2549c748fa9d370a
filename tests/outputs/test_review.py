"""The Rerun recording of a calibration: written headless, read back with RrdReader, verified."""

from __future__ import annotations

import math
import os
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from needlect.app.pipeline import apply_calibration
from needlect.calibrate import calibrate_sweep
from needlect.detect import NeedleMeasurement
from needlect.io.study import Scan, Study
from needlect.outputs.review.calibration import CalibrationRecording, summary_markdown
from needlect.outputs.review.imaging import (
    MAX_VOLUME_VOXELS,
    crop_box,
    downsample_factors,
    max_pool,
    pooled_patient_from_voxel,
    volume3d_transform,
    window_to_uint8,
)
from needlect.outputs.review.timelines import TIMELINE_MM, TIMELINE_UM, sweep_timeline
from needlect.outputs.review.viewer import rerun_cli_binary
from needlect.results import CalibrationResult, ScanResult
from needlect.volume import CTVolume, SeriesIdentity, from_affine
from tests.helpers.rrd import column as _column
from tests.helpers.rrd import read_rrd as _read

THETA_DEG = 3.0
Y_W = (0.0, 20.0, 40.0, 60.0, 80.0)
FAILED = 3  # this scan has no measurement
NEEDLE_SLICE, NEEDLE_COL, NEEDLE_ROWS = 5, 20, (10, 38)
SHAPE = (12, 48, 40)


def _affine(i: int, tilt_deg: float = 0.0) -> np.ndarray:
    m = np.eye(4)
    m[:3, 0] = [0.0, 2.0 * math.tan(math.radians(tilt_deg)), 2.0]  # slice step (sheared if tilted)
    m[:3, 1] = [0.0, 0.8, 0.0]  # rows along +y (posterior)
    m[:3, 2] = [0.7, 0.0, 0.0]  # cols along +x (left)
    m[:3, 3] = [-14.0, -20.0, 100.0 + i]
    return m


def _volume(i: int, tilt_deg: float = 0.0) -> tuple[CTVolume, np.ndarray]:
    hu = np.full(SHAPE, 40.0, np.float32)
    r0, r1 = NEEDLE_ROWS
    hu[NEEDLE_SLICE, r0:r1, NEEDLE_COL] = 3000.0
    vol = from_affine(hu, _affine(i, tilt_deg), SeriesIdentity(series_uid=f"1.2.{i}"))
    vox = np.array([[NEEDLE_SLICE, r, NEEDLE_COL] for r in range(r0, r1)], dtype=np.float64)
    return vol, vol.voxel_to_patient(vox)


def _study(tmp: Path, scans: tuple[Scan, ...]) -> Study:
    return Study(
        root=tmp,
        manifest_path=tmp / "study.toml",
        manifest_sha256="0" * 64,
        kind="offset-sweep",
        scans=scans,
    )


def _sweep(tmp: Path, y_w: tuple[float, ...] = Y_W) -> tuple[CalibrationResult, list[CTVolume]]:
    scans: list[ScanResult] = []
    vols: list[CTVolume] = []
    for i, y in enumerate(y_w):
        scan = Scan(index=i, line=5 + 4 * i, path=f"scan_{i:02d}", y_w_mm=y)
        vol, pts = _volume(i)
        vols.append(vol)
        if i == FAILED:
            scans.append(
                ScanResult(scan, None, None, "[[scan]] #4: no needle found", (0.0, 1.0, 0.0), None)
            )
            continue
        z = -math.sin(math.radians(THETA_DEG)) * y + 100.0 + 0.01 * (-1) ** i
        direction = (pts[-1] - pts[0]) / np.linalg.norm(pts[-1] - pts[0])
        meas = NeedleMeasurement(
            slice_index=NEEDLE_SLICE,
            z_ct_slice_mm=float(pts[0, 2]),
            z_ct_mm=z,
            z_ct_se_mm=0.01,
            tip_mm=pts[-1],
            root_mm=pts[0],
            direction=direction,
            direction_se_deg=0.01,
            length_mm=22.4,
            needle_slices=(NEEDLE_SLICE,),
            slice_signal_hu=(1.0,),
            slice_part_length_mm=(22.4,),
            threshold_hu=1500.0,
            needle_voxels_mm=pts,
            tip_decided_by="ideal direction",
            warnings=("needle touches the field-of-view edge",) if i == 1 else (),
        )
        scans.append(ScanResult(scan, None, meas, None, (0.0, 1.0, 0.0), 0.0))
    cal = calibrate_sweep([s.scan.y_w_mm for s in scans], [s.measurement for s in scans])
    out, fit, err = apply_calibration(scans, cal), cal.fit, cal.fit_error
    study = _study(tmp, tuple(s.scan for s in scans))
    return CalibrationResult(study, "subslice", tuple(out), fit, err, False), vols


def _record(tmp: Path, result: CalibrationResult, vols: list[CTVolume | None]) -> Path:
    path = tmp / "out" / "calibration.rrd"
    rec = CalibrationRecording(rrd_path=path, recording_name="test sweep")
    for i, (s, v) in enumerate(zip(result.scans, vols, strict=True)):
        rec.observe(i, s, v)
    rec.finish(result)
    return path


def _one(batches: list[Any], name: str) -> Any:
    """The single instance of a component logged once (one row, one instance)."""
    (row,) = _column(batches, name)
    (value,) = row
    return value


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, CalibrationResult, Any]:
    tmp = tmp_path_factory.mktemp("review")
    result, vols = _sweep(tmp)
    path = _record(tmp, result, list(vols))
    return path, result, _read(path)


# --------------------------------------------------------------------------- the recording


def test_entity_paths_present(recorded: tuple[Path, CalibrationResult, Any]) -> None:
    _, _, ents = recorded
    expected = {"/ct", "/summary", "/sweep/z_ct_mm", "/sweep/z_ct_slice_mm", "/sweep/fit"}
    expected |= {"/residuals/residual_mm"}
    for i in range(len(Y_W)):
        expected |= {f"/ct/scan_{i:02d}/volume", f"/slices/scan_{i:02d}", f"/ct/scan_{i:02d}/slice"}
        if i != FAILED:
            for part in ("voxels", "axis", "tip", "root"):
                expected.add(f"/ct/scan_{i:02d}/needle/{part}")
    assert expected <= set(ents)
    # the failed scan has its volume and a slice, but nothing of a needle
    assert not any(e.startswith(f"/ct/scan_{FAILED:02d}/needle") for e in ents)
    assert not any(e.startswith(f"/slices/scan_{FAILED:02d}/needle") for e in ents)


def test_view_coordinates_are_lps(recorded: tuple[Path, CalibrationResult, Any]) -> None:
    import rerun as rr

    _, _, ents = recorded
    (xyz,) = _column(ents["/ct"], "ViewCoordinates:xyz")
    lbu = rr.components.ViewCoordinatesBatch(rr.ViewCoordinates.LBU).as_arrow_array().to_pylist()
    assert xyz == lbu


def test_needle_points_and_axis(recorded: tuple[Path, CalibrationResult, Any]) -> None:
    _, result, ents = recorded
    n_needle = NEEDLE_ROWS[1] - NEEDLE_ROWS[0]
    for i, s in enumerate(result.scans):
        if s.measurement is None:
            continue
        (pts,) = _column(ents[f"/ct/scan_{i:02d}/needle/voxels"], "Points3D:positions")
        assert len(pts) == n_needle
        np.testing.assert_allclose(pts, s.measurement.needle_voxels_mm, atol=1e-4)
        (strips,) = _column(ents[f"/ct/scan_{i:02d}/needle/axis"], "LineStrips3D:strips")
        np.testing.assert_allclose(
            strips[0], [s.measurement.root_mm, s.measurement.tip_mm], atol=1e-4
        )
        (tip,) = _column(ents[f"/ct/scan_{i:02d}/needle/tip"], "Points3D:positions")
        np.testing.assert_allclose(tip[0], s.measurement.tip_mm, atol=1e-4)
        assert _column(ents[f"/ct/scan_{i:02d}/needle/tip"], "Points3D:labels") == [["tip"]]
        assert _column(ents[f"/ct/scan_{i:02d}/needle/root"], "Points3D:labels") == [["root"]]


def test_sweep_ends_lines_and_points(recorded: tuple[Path, CalibrationResult, Any]) -> None:
    """The sweep's tip and root lines run from the first scan's points to the last's, and
    every scan's points on them are logged (the failed scan has none)."""
    _, result, ents = recorded
    for name, attr in (("tips", "tip_sweep_mm"), ("roots", "root_sweep_mm")):
        want = [getattr(s, attr) for s in result.scans if getattr(s, attr) is not None]
        assert len(want) == len(Y_W) - 1
        (pts,) = _column(ents[f"/ct/sweep_ends/{name}"], "Points3D:positions")
        np.testing.assert_allclose(pts, want, atol=1e-4)
    (strips,) = _column(ents["/ct/sweep_ends"], "LineStrips3D:strips")
    tips = [s.tip_sweep_mm for s in result.scans if s.tip_sweep_mm is not None]
    np.testing.assert_allclose(strips[0], [tips[0], tips[-1]], atol=1e-4)
    assert _column(ents["/ct/sweep_ends"], "LineStrips3D:labels") == [
        ["the tips' line", "the roots' line"]
    ]


def test_slice_image_is_windowed_uint8_and_overlay_hits_needle(
    recorded: tuple[Path, CalibrationResult, Any],
) -> None:
    _, _, ents = recorded
    buf = _one(ents["/slices/scan_00"], "Image:buffer")
    fmt = _one(ents["/slices/scan_00"], "Image:format")
    width, height = fmt["width"], fmt["height"]
    assert (height, width) == SHAPE[1:]
    img = np.asarray(buf, dtype=np.uint8).reshape(height, width)
    # background 40 HU in window L400/W2000: (40 + 600) / 2000 * 255 = 81.6 -> 82; metal -> 255
    assert img[0, 0] == 82
    assert img[NEEDLE_ROWS[0], NEEDLE_COL] == 255
    (ends,) = _column(ents["/slices/scan_00/needle/ends"], "Points2D:positions")
    # root, tip at the pixel centres (col + 0.5, row + 0.5) of the needle's first/last voxel
    np.testing.assert_allclose(
        ends,
        [[NEEDLE_COL + 0.5, NEEDLE_ROWS[0] + 0.5], [NEEDLE_COL + 0.5, NEEDLE_ROWS[1] - 0.5]],
        atol=1e-4,
    )


def test_volume_sits_in_patient_mm(recorded: tuple[Path, CalibrationResult, Any]) -> None:
    _, _, ents = recorded
    batches = ents["/ct/scan_02/volume"]
    mat = _one(batches, "Transform3D:mat3x3")
    t = np.asarray(_one(batches, "Transform3D:translation"), dtype=np.float64)
    values = _one(batches, "Volume3D:values")
    m = np.asarray(mat, dtype=np.float64).reshape(3, 3).T  # stored column-major
    shape = values["shape"]
    assert int(np.prod(shape)) <= MAX_VOLUME_VOXELS
    assert shape == list(SHAPE)  # small enough: neither cropped nor pooled
    data = np.asarray(values["buffer"], dtype=np.float64).reshape(shape)
    vol, _ = _volume(2)
    k, j, i = NEEDLE_SLICE, NEEDLE_ROWS[0], NEEDLE_COL
    assert data[k, j, i] == 3000.0
    local = np.array([i + 0.5, j + 0.5, k + 0.5])  # Volume3D voxel centre, unit voxels
    np.testing.assert_allclose(m @ local + t, vol.voxel_to_patient([k, j, i]), atol=1e-4)


def test_sweep_series_and_fit(recorded: tuple[Path, CalibrationResult, Any]) -> None:
    _, result, ents = recorded
    ok = [i for i in range(len(Y_W)) if i != FAILED]
    times = _column(ents["/sweep/z_ct_mm"], TIMELINE_MM)
    z = [v[0] for v in _column(ents["/sweep/z_ct_mm"], "Scalars:scalars")]
    assert times == [int(Y_W[i]) for i in ok]
    expected = [result.scans[i].measurement.z_ct_mm for i in ok]  # type: ignore[union-attr]
    np.testing.assert_allclose(z, expected)
    # the fitted line at every y_W (also the failed scan's), from an independent polyfit
    slope, intercept = np.polyfit([Y_W[i] for i in ok], expected, 1)
    fit_t = _column(ents["/sweep/fit"], TIMELINE_MM)
    fit_z = [v[0] for v in _column(ents["/sweep/fit"], "Scalars:scalars")]
    assert fit_t == [int(y) for y in Y_W]
    np.testing.assert_allclose(fit_z, [slope * y + intercept for y in Y_W], atol=1e-9)
    res = [v[0] for v in _column(ents["/residuals/residual_mm"], "Scalars:scalars")]
    np.testing.assert_allclose(
        res, [expected[k] - (slope * Y_W[i] + intercept) for k, i in enumerate(ok)], atol=1e-9
    )
    # nothing but the sweep plot lives on the y_W timeline (set_time was reset)
    for entity, batches in ents.items():
        if not entity.startswith(("/sweep", "/residuals")):
            assert all(TIMELINE_MM not in rb.schema.names for rb in batches), entity


def test_theta_r_logged(recorded: tuple[Path, CalibrationResult, Any]) -> None:
    _, result, ents = recorded
    assert result.fit is not None
    ok = [i for i in range(len(Y_W)) if i != FAILED]
    z = [result.scans[i].measurement.z_ct_mm for i in ok]  # type: ignore[union-attr]
    truth = -math.degrees(math.asin(np.polyfit([Y_W[i] for i in ok], z, 1)[0]))
    assert truth == pytest.approx(THETA_DEG, abs=0.05)
    theta = _one(ents["/summary"], "theta_r_deg")
    assert theta == pytest.approx(truth, abs=1e-9)
    lo = _one(ents["/summary"], "theta_r_ci95_lo_deg")
    hi = _one(ents["/summary"], "theta_r_ci95_hi_deg")
    assert lo < theta < hi
    text = _one(ents["/summary"], "TextDocument:text")
    assert f"θ_r = {truth:.4f}°" in text
    assert f"[{lo:.4f}°, {hi:.4f}°]" in text
    assert "no needle found" in text  # the failed scan's error
    assert "field-of-view edge" in text  # a warning
    assert f"slice-phase correction {result.fit.phase_correction}" in text  # type: ignore[union-attr]
    assert _one(ents["/summary"], "TextDocument:media_type") == "text/markdown"
    # the key figures come first (a glance, or a snapshot, shows them), scans numbered from 1
    # as in the terminal
    assert text.index("θ_r =") < text.index("## Scans") < text.index("## Fit")
    rows = [line for line in text.splitlines() if line.startswith("| ") and "scan_" in line]
    assert [row.split(" | ")[0] for row in rows] == [f"| {k}" for k in range(1, len(Y_W) + 1)]


def test_blueprint_present(recorded: tuple[Path, CalibrationResult, Any]) -> None:
    from rerun.chunk import RrdReader

    path, _, _ = recorded
    reader = RrdReader(path)
    (bp,) = reader.blueprints()
    views: list[tuple[str, str]] = []
    timeline: list[Any] = []
    queries: list[Any] = []
    for chunk in reader.stream(store=bp):
        rb = chunk.to_record_batch()
        if "ViewBlueprint:class_identifier" in rb.schema.names:
            kinds = rb.column("ViewBlueprint:class_identifier").to_pylist()
            origins = rb.column("ViewBlueprint:space_origin").to_pylist()
            views += [(k[0], o[0]) for k, o in zip(kinds, origins, strict=True)]
        if "TimePanelBlueprint:timeline" in rb.schema.names:
            timeline += rb.column("TimePanelBlueprint:timeline").to_pylist()
        if "ViewContents:query" in rb.schema.names:
            queries += rb.column("ViewContents:query").to_pylist()
    assert ("3D", "ct") in views
    assert ("TimeSeries", "sweep") in views
    assert ("TimeSeries", "residuals") in views
    assert ("TextDocument", "summary") in views
    assert sum(k == "2D" for k, _ in views) == len(Y_W)
    assert timeline == [[TIMELINE_MM]]
    # the 3-D view shows one reference volume (scan_01: the measured scan with the median y_W)
    (q3d,) = [q for q in queries if any(r.startswith("- ") for r in q)]
    assert "- ct/scan_00/volume/**" in q3d and "- ct/scan_04/volume/**" in q3d
    assert not any("scan_01/volume" in r or "scan_01/slice" in r for r in q3d)
    # the axes after the sweep are in the recording, not in the opening view
    assert all(f"- ct/scan_{k:02d}/needle/axis_fit" in q3d for k in range(len(Y_W)))
    assert "- ct/sweep_ends/**" in q3d


def test_rerun_rrd_verify_accepts_file(
    recorded: tuple[Path, CalibrationResult, Any], tmp_path: Path
) -> None:
    path, _, _ = recorded
    exe = rerun_cli_binary()
    # a private config dir, analytics off, so the test never phones home nor touches ~/.config
    env = {**os.environ, "HOME": str(tmp_path), "XDG_CONFIG_HOME": str(tmp_path / "config")}
    env["RERUN_APP_ONLY"] = "true"
    subprocess.run([str(exe), "analytics", "disable"], env=env, capture_output=True, timeout=60)
    done = subprocess.run(
        [str(exe), "rrd", "verify", str(path)], env=env, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stdout + done.stderr


def test_recording_is_small_and_atomic(recorded: tuple[Path, CalibrationResult, Any]) -> None:
    path, _, _ = recorded
    assert path.stat().st_size < 3 * 1024 * 1024
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temporary left behind


def test_scan_without_volume_and_fractional_timeline(tmp_path: Path) -> None:
    y_w = (0.0, 12.5, 25.0, 37.5, 50.0)
    result, vols = _sweep(tmp_path, y_w)
    volumes: list[CTVolume | None] = list(vols)
    volumes[0] = None  # e.g. a loader failure: the scan is still in the summary and the sweep
    path = _record(tmp_path, result, volumes)
    ents = _read(path)
    assert "/ct/scan_00/volume" not in ents and "/slices/scan_00" not in ents
    assert "/ct/scan_00/needle/voxels" in ents
    assert _column(ents["/sweep/z_ct_mm"], TIMELINE_UM)[:2] == [0, 12500]


def test_abort_leaves_no_file(tmp_path: Path) -> None:
    result, vols = _sweep(tmp_path)
    path = tmp_path / "x.rrd"
    with pytest.raises(KeyError), CalibrationRecording(rrd_path=path) as rec:
        rec.observe(0, result.scans[0], vols[0])
        raise KeyError("interrupted")
    assert list(tmp_path.iterdir()) == []


def test_failure_before_first_scan_creates_nothing(tmp_path: Path) -> None:
    path = tmp_path / "out" / "x.rrd"
    with pytest.raises(KeyError), CalibrationRecording(rrd_path=path):
        raise KeyError("invalid manifest")  # the pipeline failed before any scan
    assert list(tmp_path.iterdir()) == []  # not even the output folder


def test_needs_a_sink() -> None:
    with pytest.raises(ValueError, match="rrd_path"):
        CalibrationRecording(rrd_path=None)


def test_summary_when_fit_failed(tmp_path: Path) -> None:
    result, _ = _sweep(tmp_path, (0.0, 0.0, 0.0, 0.0, 0.0))
    assert result.fit is None and result.fit_error
    text = summary_markdown(result)
    assert "no fit" in text and result.fit_error in text


# --------------------------------------------------------------------------- helpers


def test_window_to_uint8() -> None:
    hu = np.array([-2000.0, -600.0, 400.0, 1400.0, 5000.0])
    np.testing.assert_array_equal(window_to_uint8(hu), [0, 0, 128, 255, 255])
    with pytest.raises(ValueError):
        window_to_uint8(hu, width=0.0)


def test_crop_box_holds_needle_with_margin() -> None:
    vol, pts = _volume(0, tilt_deg=15.0)
    box = crop_box(vol, pts, margin_mm=3.0)
    (s0, s1), (r0, r1), (c0, c1) = box
    assert s0 <= NEEDLE_SLICE < s1 and c0 <= NEEDLE_COL < c1
    assert r0 <= NEEDLE_ROWS[0] and NEEDLE_ROWS[1] <= r1
    assert (c1 - c0) < SHAPE[2]  # 3 mm around a 1-voxel-wide needle is narrower than the volume
    assert c0 <= NEEDLE_COL - 4 and c1 >= NEEDLE_COL + 5  # 3 mm = 4.3 columns of 0.7 mm
    assert crop_box(vol, None) == ((0, SHAPE[0]), (0, SHAPE[1]), (0, SHAPE[2]))


def test_downsample_factors_respect_budget() -> None:
    shape, spacing = (40, 512, 512), (5.0, 0.7, 0.7)
    f = downsample_factors(shape, spacing, max_voxels=MAX_VOLUME_VOXELS)
    n = np.prod([math.ceil(a / b) for a, b in zip(shape, f, strict=True)])
    assert n <= MAX_VOLUME_VOXELS
    assert f[0] == 1 and f[1] == f[2] > 1  # thick slices are kept, the fine in-plane pooled
    assert downsample_factors((4, 4, 4), (1, 1, 1), max_voxels=64) == (1, 1, 1)


def test_max_pool_keeps_thin_bright_line() -> None:
    a = np.zeros((3, 7, 7))
    a[1, :, 3] = 10.0
    p = max_pool(a, (1, 3, 3))
    assert p.shape == (3, 3, 3)
    assert p[1, :, 1].tolist() == [10.0, 10.0, 10.0] and p.sum() == 30.0


def test_pooled_grid_transform_matches_block_centres() -> None:
    vol, _ = _volume(0, tilt_deg=12.0)
    start, factors = (2, 4, 6), (2, 3, 3)
    m4 = pooled_patient_from_voxel(vol.patient_from_voxel, start, factors)
    mat, t = volume3d_transform(m4)
    for k, j, i in [(0, 0, 0), (1, 2, 3), (3, 4, 2)]:
        members = [
            (
                start[0] + factors[0] * k + a,
                start[1] + factors[1] * j + b,
                start[2] + factors[2] * i + c,
            )
            for a in range(factors[0])
            for b in range(factors[1])
            for c in range(factors[2])
        ]
        centre = vol.voxel_to_patient(np.array(members, dtype=np.float64)).mean(axis=0)
        np.testing.assert_allclose(mat @ [i + 0.5, j + 0.5, k + 0.5] + t, centre, atol=1e-9)


def test_sweep_timeline_choice() -> None:
    assert sweep_timeline([0.0, 20.0, -40.0]) == (TIMELINE_MM, 1.0)
    assert sweep_timeline([0.0, 2.5]) == (TIMELINE_UM, 1000.0)


# --------------------------------------------------------------------------- end to end


def test_real_small_sweep_end_to_end(small_sweep: Any, tmp_path: Path) -> None:
    """The pipeline drives the recording as its observer on a synthetic DICOM study."""
    from needlect.app.pipeline import calibrate_study

    path = tmp_path / "cal.rrd"
    with CalibrationRecording(rrd_path=path) as rec:
        result = calibrate_study(small_sweep.root, observer=rec.observe)
        rec.finish(result)
    assert result.fit is not None
    ents = _read(path)
    assert _one(ents["/summary"], "theta_r_deg") == pytest.approx(result.fit.theta_r_deg)
    assert result.fit.theta_r_deg == pytest.approx(-10.08, abs=0.2)  # the study's truth
    n = len(result.scans)
    assert len(_column(ents["/sweep/z_ct_mm"], "Scalars:scalars")) == n
    for i, s in enumerate(result.scans):
        assert s.measurement is not None
        (pts,) = _column(ents[f"/ct/scan_{i:02d}/needle/voxels"], "Points3D:positions")
        assert len(pts) == min(len(s.measurement.needle_voxels_mm), 20_000)
        values = _one(ents[f"/ct/scan_{i:02d}/volume"], "Volume3D:values")
        assert int(np.prod(values["shape"])) <= MAX_VOLUME_VOXELS
        assert max(values["buffer"]) > 1000.0  # the needle survived cropping and pooling
    assert path.stat().st_size < n * 2 * 1024 * 1024


def test_viewer_binds_loopback_only() -> None:
    import socket

    from needlect.outputs.review.viewer import spawn_local_viewer, viewer_command

    cmd = viewer_command(9999)
    assert cmd[cmd.index("--bind") + 1] == "127.0.0.1"
    assert cmd[cmd.index("--port") + 1] == "9999"
    assert Path(cmd[0]).is_file() and Path(cmd[0]).name.startswith("rerun")
    # something already listening on the port: reuse it, start nothing
    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen(1)
        port = srv.getsockname()[1]
        assert spawn_local_viewer(port) == f"rerun+http://127.0.0.1:{port}/proxy"


def test_a_viewer_that_fails_leaves_the_recording_to_its_file(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The viewer not starting (``spawn``) does not lose a recording that goes to a file too:
    the file is written whole and ``viewer_error`` says why; with no file the error is raised
    and nothing is left behind."""
    from needlect.outputs.review import viewer

    def no_viewer(port: int) -> str:
        raise RuntimeError("the rerun viewer did not start")

    monkeypatch.setattr(viewer, "spawn_local_viewer", no_viewer)
    result, vols = _sweep(tmp_path)
    rec = CalibrationRecording(rrd_path=tmp_path / "x.rrd", spawn=True)
    for i, (s, v) in enumerate(zip(result.scans, vols, strict=True)):
        rec.observe(i, s, v)
    rec.finish(result)
    assert rec.viewer_error == "the rerun viewer did not start"
    assert _read(tmp_path / "x.rrd")  # a whole recording
    rec = CalibrationRecording(rrd_path=None, spawn=True)
    with pytest.raises(RuntimeError, match="did not start"):
        rec.observe(0, result.scans[0], vols[0])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.rrd"]


def test_no_display_fails_at_once(monkeypatch: pytest.MonkeyPatch) -> None:
    """Without a display the viewer is not started and waited for: the error is immediate."""
    import socket
    import sys
    import time

    from needlect.outputs.review.viewer import display_problem, spawn_local_viewer

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    if sys.platform in ("darwin", "win32"):
        assert display_problem() is None
        return
    assert display_problem() == "no display (DISPLAY and WAYLAND_DISPLAY are unset)"
    with socket.socket() as free:  # a port nothing listens on
        free.bind(("127.0.0.1", 0))
        port = free.getsockname()[1]
    start = time.monotonic()
    with pytest.raises(RuntimeError, match="no display"):
        spawn_local_viewer(port)
    assert time.monotonic() - start < 2.0
