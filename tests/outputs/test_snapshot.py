"""``needlect snapshot``: the demo calibration's recording rendered by rerun's own viewer, headless.

The picture must look right to a person: the 3-D view shows the bright needles, the slice views
the yellow needle axis, the sweep plot its three series in their colours, and no view reports an
error.  Rendering needs a Vulkan driver (Mesa's lavapipe on a machine without a GPU); ``make
test`` installs it when it runs as root.  Without one these tests skip and say why.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray

from needlect.outputs import snapshot
from needlect.outputs.review.layout import COLUMN_SHARES, SLICE_GRID_COLUMNS
from needlect.outputs.snapshot import Snapshot, render_snapshot

ROOT = Path(__file__).resolve().parents[2]
DEMO_STUDY = ROOT / "data" / "phantom_synth" / "study"
WIDTH, HEIGHT = 1600, 1000
_CLI = (sys.executable, "-m", "needlect")

# colours the recording uses (needlect.outputs.review): the needle axis, the sweep plot's series
AXIS_YELLOW = (255, 220, 0)
TIP_RED = (255, 60, 60)
ROOT_BLUE = (60, 200, 255)
SUBSLICE_BLUE = (31, 119, 180)
PAPER_ORANGE = (255, 127, 14)
FIT_GREEN = (44, 160, 44)
RESIDUAL_PURPLE = (148, 103, 189)


def _renderer_skip_reason() -> str | None:
    try:
        snapshot.viewer_binary()
    except snapshot.RendererUnavailableError as exc:
        return f"rerun's viewer binary is unavailable: {exc}"
    if sys.platform.startswith("linux") and not snapshot.vulkan_icd_files():
        how = (
            "run `make test` as root to install it"
            if os.geteuid() != 0
            else "`apt-get install -y mesa-vulkan-drivers` failed or apt is unavailable"
        )
        return (
            "no Vulkan driver (no ICD .json in /usr/share/vulkan/icd.d): the headless viewer "
            f"cannot render; install mesa-vulkan-drivers ({how})"
        )
    return None


_SKIP = _renderer_skip_reason()
needs_renderer = pytest.mark.skipif(_SKIP is not None, reason=_SKIP or "")


def _read_png(path: Path) -> NDArray[np.uint8]:
    import cv2

    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    assert bgr is not None, f"{path}: not a readable image"
    return np.ascontiguousarray(bgr[:, :, ::-1])


def _near(img: NDArray[np.uint8], colour: tuple[int, int, int], tol: int = 12) -> NDArray[Any]:
    diff = np.abs(img.astype(np.int16) - np.asarray(colour, dtype=np.int16))
    return np.all(diff <= tol, axis=2)


@pytest.fixture(scope="module")
def demo_rrd(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The demo's recording: ``needlect calibrate`` of the bundled study with ``--rrd``."""
    from needlect.app.pipeline import calibrate_study
    from needlect.outputs.review.calibration import CalibrationRecording

    path = tmp_path_factory.mktemp("demo") / "calibration.rrd"
    rec = CalibrationRecording(rrd_path=path)
    result = calibrate_study(DEMO_STUDY, observer=rec.observe)
    rec.finish(result)
    assert result.fit is not None
    return path


@pytest.fixture(scope="module")
def demo_snapshot(demo_rrd: Path, tmp_path_factory: pytest.TempPathFactory) -> Snapshot:
    if _SKIP is not None:
        pytest.skip(_SKIP)
    out = tmp_path_factory.mktemp("snap") / "demo.png"
    snap = render_snapshot(demo_rrd, out, width=WIDTH, height=HEIGHT)
    if os.environ.get("NEEDLECT_WRITE_FIGURES") == "1":
        figure = ROOT / "docs" / "figures" / "demo_calibration.png"
        figure.write_bytes(out.read_bytes())
    return snap


#: the viewer's top bar and its collapsed time panel (points)
_TOP_BAR, _TIME_PANEL = 36, 30


def _columns(w: int) -> tuple[int, int]:
    """Where the layout's three columns meet (x of the slices' and the summary's left edge)."""
    total = sum(COLUMN_SHARES)
    return int(COLUMN_SHARES[0] / total * w), int(sum(COLUMN_SHARES[:2]) / total * w)


def _view_boxes(img: NDArray[np.uint8]) -> dict[str, tuple[slice, slice]]:
    """Where the blueprint puts the views in a WIDTHxHEIGHT picture (rows, cols)."""
    h, w = img.shape[:2]
    # needlect.outputs.review.layout: 3-D over the plots (3:2), the slices, the summary
    left, right = _columns(w)
    top = int(0.6 * (h - _TOP_BAR - _TIME_PANEL)) + _TOP_BAR
    return {
        "3d": (slice(60, top - 10), slice(10, left - 10)),
        "slices": (slice(60, h - 50), slice(left + 10, right - 10)),
        "sweep": (slice(top + 40, h - 50), slice(10, int(0.58 * left))),
        "residuals": (slice(top + 40, h - 50), slice(int(0.62 * left), left - 10)),
        "summary": (slice(60, h - 50), slice(right + 10, w - 10)),
    }


@needs_renderer
def test_picture_is_written_at_the_requested_size(demo_snapshot: Snapshot) -> None:
    assert demo_snapshot.path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (demo_snapshot.width_px, demo_snapshot.height_px) == (WIDTH, HEIGHT)
    img = _read_png(demo_snapshot.path)
    assert img.shape == (HEIGHT, WIDTH, 3)
    assert demo_snapshot.settled
    assert demo_snapshot.timeline == "y_W_mm"
    assert demo_snapshot.time == 100  # the middle of the sweep, 0..200 mm


@needs_renderer
def test_no_view_reports_an_error(demo_snapshot: Snapshot) -> None:
    names = {v.name for v in demo_snapshot.views}
    assert "CT, patient LPS (mm)" in names
    assert "Summary" in names
    assert any(n.startswith("z_CT (mm) vs y_W") for n in names)
    assert sum(v.view_class == "2D" for v in demo_snapshot.views) == 11  # one per scan
    # the thumbnails are named by the scans' numbers in the summary's table, first (what a
    # small thumbnail's title still shows)
    titles = [v.name for v in demo_snapshot.views if v.view_class == "2D"]
    assert sorted(t.split(":")[0] for t in titles) == sorted(f"#{k}" for k in range(1, 12))
    assert all(v.visible for v in demo_snapshot.views)
    assert demo_snapshot.errors == []


def _picture_problems(img: NDArray[np.uint8]) -> list[str]:
    """What a person would miss in the demo's picture (empty when it looks right)."""
    problems: list[str] = []
    boxes = _view_boxes(img)
    grey = img.mean(axis=2)
    for name, (rows, cols) in boxes.items():
        region = grey[rows, cols]
        # a blank (or still loading) view is a flat dark panel
        if region.std() <= 8.0:
            problems.append(f"{name} view looks blank (std {region.std():.1f})")
        elif (region > 150).mean() <= 0.0005:
            problems.append(f"{name} view has no bright content")

    def count(box: str, colour: tuple[int, int, int], minimum: int, tol: int = 12) -> None:
        n = int(_near(img[boxes[box]], colour, tol).sum())
        if n <= minimum:
            problems.append(f"{box} view: {n} px of {colour} (expected > {minimum})")

    # 3-D: the fitted axes are yellow lines with red tips and light blue roots, and the
    # reference scan's volume shows the phantom's section in grey, the needle brighter
    count("3d", AXIS_YELLOW, 200, tol=40)
    count("3d", TIP_RED, 10, tol=30)
    count("3d", ROOT_BLUE, 10, tol=30)
    if (img[boxes["3d"]].min(axis=2) > 140).sum() <= 100:
        problems.append("3d view: no bright (needle or bone) voxels")
    # every chosen slice shows its needle's axis in yellow
    count("slices", AXIS_YELLOW, 11 * 25, tol=40)
    # the sweep plot: the fit, the sub-slice and the paper's z; the residual plot's points
    count("sweep", FIT_GREEN, 300)
    count("sweep", SUBSLICE_BLUE, 100)
    count("sweep", PAPER_ORANGE, 30)
    count("residuals", RESIDUAL_PURPLE, 50)
    green = np.argwhere(_near(img[boxes["sweep"]], FIT_GREEN))
    width = boxes["sweep"][1].stop - boxes["sweep"][1].start
    left = green[green[:, 1] < width // 3]
    right = green[green[:, 1] > 2 * width // 3]
    # the fitted line rises from bottom left to top right (θ_r < 0 makes the slope positive)
    if not (len(left) and len(right) and left[:, 0].mean() > right[:, 0].mean() + 50):
        problems.append("sweep view: the fitted line does not rise left to right")
    return problems


@needs_renderer
def test_picture_shows_needle_slices_and_sweep_plot(demo_snapshot: Snapshot) -> None:
    assert _picture_problems(_read_png(demo_snapshot.path)) == []


@needs_renderer
def test_summary_is_not_cut_off(demo_snapshot: Snapshot) -> None:
    """The whole summary of the eleven-scan demo shows at the default size: its text ends
    above the view's bottom (a summary longer than its view runs to the bottom edge), and
    every scan's row is there (the row numbers' column holds 11 text lines below the header)."""
    img = _read_png(demo_snapshot.path)
    h, w = img.shape[:2]
    right = _columns(w)[1]
    grey = img[_TOP_BAR + 30 : h - _TIME_PANEL - 2, right + 4 : w - 4].mean(axis=2)
    text_rows = np.flatnonzero((grey > 120).any(axis=1))
    assert len(text_rows), "the summary shows no text"
    # at least 40 px (two lines) of empty view under the last line of text
    assert text_rows[-1] < grey.shape[0] - 40, (text_rows[-1], grey.shape[0])


def _thumbnail_edges(h: int, n_scans: int = 11) -> list[int]:
    """The y of each thumbnail's bottom edge in the slices' grid."""
    rows = -(-n_scans // SLICE_GRID_COLUMNS)
    top, bottom = _TOP_BAR, h - _TIME_PANEL
    return [round(top + (k + 1) * (bottom - top) / rows) for k in range(rows)]


@needs_renderer
@pytest.mark.parametrize("size", [(800, 500), (1600, 1000)])
def test_thumbnails_keep_their_tip_labels_inside(
    demo_rrd: Path, tmp_path: Path, size: tuple[int, int]
) -> None:
    """The red "tip" labels of the chosen slices' thumbnails do not run into the bottom edge of
    their view (clipped there, the label's red text would touch it), at the small size too."""
    w, h = size
    out = tmp_path / "small.png"
    render_snapshot(demo_rrd, out, width=w, height=h)
    img = _read_png(out)
    left, right = _columns(w)
    slices = img[:, left + 2 : right - 2]
    red = _near(slices, TIP_RED, tol=60)
    assert red.sum() > 11 * 5  # the labels (and tip points) are there
    for edge in _thumbnail_edges(h)[:-1]:
        band = red[edge - 3 : edge - 1]  # the rows just above the edge
        assert not band.any(), f"a tip label touches the thumbnails' edge at y={edge}"


@needs_renderer
def test_picture_checks_catch_blank_views(demo_snapshot: Snapshot) -> None:
    """The checks fail on a picture whose views are empty dark panels (data not loaded yet)."""
    img = _read_png(demo_snapshot.path)
    boxes = _view_boxes(img)
    for name in ("3d", "sweep"):
        doctored = img.copy()
        doctored[boxes[name]] = 13  # the viewer's empty panel
        problems = _picture_problems(doctored)
        assert any(p.startswith(f"{name} view") for p in problems), problems
    doctored = img.copy()
    doctored[boxes["sweep"]] = doctored[boxes["sweep"]][:, ::-1]  # a falling line
    assert any("does not rise" in p for p in _picture_problems(doctored))


@needs_renderer
def test_one_view_and_another_time(demo_rrd: Path, tmp_path: Path) -> None:
    out = tmp_path / "sweep.png"
    snap = render_snapshot(
        demo_rrd, out, width=900, height=600, time_y_w_mm=40.0, view="z_CT (mm) vs y_W (mm)"
    )
    assert snap.time == 40
    img = _read_png(out)
    # shown alone in a window larger by the viewer's chrome: the picture is the view, at the
    # size asked for, not the few hundred pixels the recording's layout gives the view
    assert img.shape[:2] == (600, 900)
    assert (snap.width_px, snap.height_px) == (900, 600) == snap.requested_px
    assert "warning" not in snapshot.format_snapshot(snap)
    assert _near(img, FIT_GREEN).sum() > 200
    assert not _near(img, AXIS_YELLOW, tol=20).any()  # no needle: that is the 3-D view


@needs_renderer
def test_cli_view_is_the_size_asked_for(demo_rrd: Path, tmp_path: Path) -> None:
    """``--view`` with ``--width``/``--height``: the PNG (its own header, read back) has that
    size, for a view the layout gives a small corner and for a tall narrow picture."""
    for view, (w, h) in (("Summary", (700, 900)), ("CT, patient LPS (mm)", (640, 360))):
        out = tmp_path / f"{w}x{h}.png"
        size = ["--width", str(w), "--height", str(h)]
        proc = subprocess.run(
            [*_CLI, "snapshot", str(demo_rrd), str(out), "--view", view, *size],
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert proc.returncode == 0, proc.stderr
        assert _read_png(out).shape[:2] == (h, w), view
        assert f"({w}x{h} px)" in proc.stdout and "warning" not in proc.stdout


@needs_renderer
def test_cli_writes_png_and_exits_0(demo_rrd: Path, tmp_path: Path) -> None:
    out = tmp_path / "sub" / "demo.png"
    scratch = tmp_path / "tmpdir"
    scratch.mkdir()
    proc = subprocess.run(
        [*_CLI, "snapshot", str(demo_rrd), str(out), "--width", "800", "--height", "500"],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "TMPDIR": str(scratch)},
    )
    assert proc.returncode == 0, proc.stderr
    assert f"wrote {out} (800x500 px)" in proc.stdout
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(out.parent.glob(".*.tmp"))  # atomic write left no temporary file
    # the viewer's own scratch folder (rerun-data-PID-*) went with needlect's temporary one
    assert not list(scratch.iterdir())


@needs_renderer
def test_missing_vulkan_driver_is_named(demo_rrd: Path, tmp_path: Path) -> None:
    out = tmp_path / "x.png"
    env = {**os.environ, "VK_DRIVER_FILES": str(tmp_path / "no_such_icd.json")}
    proc = subprocess.run(
        [*_CLI, "snapshot", str(demo_rrd), str(out), "--timeout", "60"],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert proc.returncode == snapshot.EXIT_RENDERER_UNAVAILABLE, proc.stderr
    assert "Vulkan driver" in proc.stderr
    assert "mesa-vulkan-drivers" in proc.stderr
    assert not out.exists()


def test_missing_and_invalid_recordings_exit_2(tmp_path: Path) -> None:
    from needlect.app.cli import main

    bad = tmp_path / "bad.rrd"
    bad.write_text("not a recording")
    empty = tmp_path / "empty.rrd"
    empty.write_bytes(b"")
    for rrd in (tmp_path / "missing.rrd", bad, empty, tmp_path):
        assert main(["snapshot", str(rrd), str(tmp_path / "out.png")]) == 2
    assert not (tmp_path / "out.png").exists()


def test_check_rrd_messages(tmp_path: Path) -> None:
    from needlect.errors import InvalidInputError

    with pytest.raises(InvalidInputError, match="no such recording"):
        snapshot.check_rrd(tmp_path / "nope.rrd")
    (tmp_path / "x.rrd").write_bytes(b"PK\x03\x04zip")
    with pytest.raises(InvalidInputError, match=r"not a Rerun \.rrd"):
        snapshot.check_rrd(tmp_path / "x.rrd")
    (tmp_path / "y.rrd").write_bytes(b"RRF2\x00\x00")
    assert snapshot.check_rrd(tmp_path / "y.rrd") == tmp_path / "y.rrd"


def test_bad_size_is_invalid_input(tmp_path: Path) -> None:
    from needlect.errors import InvalidInputError

    rrd = tmp_path / "y.rrd"
    rrd.write_bytes(b"RRF2\x00\x00")
    with pytest.raises(InvalidInputError, match=r"64\.\.8192"):
        render_snapshot(rrd, tmp_path / "o.png", width=10, height=10)


def test_vulkan_icd_files_honours_the_loader_override(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    icd = tmp_path / "icd.d"
    icd.mkdir()
    (icd / "lvp.json").write_text("{}")
    monkeypatch.setenv("VK_DRIVER_FILES", str(icd))
    assert snapshot.vulkan_icd_files() == [icd / "lvp.json"]
    monkeypatch.setenv("VK_DRIVER_FILES", str(tmp_path / "none.json"))
    assert snapshot.vulkan_icd_files() == []


def test_command_line_is_headless_and_loopback(tmp_path: Path) -> None:
    if _SKIP is not None and "binary" in _SKIP:
        pytest.skip(_SKIP)
    cmd = snapshot.snapshot_command(tmp_path / "r.rrd", 9999, 640, 480)
    assert Path(cmd[0]).name == "rerun" and "rerun_cli" in cmd[0]
    for flag in ("--headless", "--hide-welcome-screen"):
        assert flag in cmd
    assert cmd[cmd.index("--bind") + 1] == "127.0.0.1"
    assert cmd[cmd.index("--window-size") + 1] == "640x480"
    assert cmd[-1] == str(tmp_path / "r.rrd")


@needs_renderer
def test_timeout_kills_the_viewer_process_group(
    demo_rrd: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    started: list[subprocess.Popen[bytes]] = []
    real_popen = subprocess.Popen

    def recording_popen(*args: Any, **kwargs: Any) -> subprocess.Popen[bytes]:
        proc = real_popen(*args, **kwargs)
        started.append(proc)
        return proc

    monkeypatch.setattr(snapshot.subprocess, "Popen", recording_popen)
    # the viewer never becomes reachable, so the deadline must be what ends the wait
    # (deterministic: a real viewer may already answer within a short timeout)
    monkeypatch.setattr(snapshot, "port_open", lambda _port: False)
    out = tmp_path / "late.png"
    with pytest.raises(snapshot.RendererUnavailableError, match="did not finish in time"):
        render_snapshot(demo_rrd, out, timeout_s=0.5)
    assert len(started) == 1
    proc = started[0]
    assert proc.poll() is not None  # the viewer is gone ...
    with pytest.raises(ProcessLookupError):
        os.killpg(proc.pid, 0)  # ... and so is every process of its group
    assert not out.exists()
