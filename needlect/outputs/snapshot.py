"""A picture of a review: render a Rerun recording with rerun's own viewer, headless, to a PNG.

:func:`render_snapshot` starts the real viewer binary inside the ``rerun_cli`` package (not the
``rerun`` Python wrapper script, which leaves the viewer running when it is killed) as::

    rerun --headless --bind 127.0.0.1 --port PORT --hide-welcome-screen --window-size WxH REC.rrd

with ``RERUN_APP_ONLY=true`` in its own process group (for a single view, ``--window-size`` is
larger than the picture by the viewer's chrome, so that the view itself has the size asked for),
then drives it with :class:`rerun.experimental.ViewerClient`: it waits until the recording is
loaded, puts the time cursor on the requested y_W, waits until two consecutive frames are
identical (the software renderer has finished), reads every view's error reports and takes the
screenshot.  The viewer's own ``--screenshot-to`` is not used: it shoots the first frame, before
the recording is loaded, so the picture would be empty.  The process group is killed (SIGTERM,
then SIGKILL) whatever happens, and the PNG is written atomically.

No X server is needed, but Vulkan is: on a machine without a GPU, Mesa's software driver
(lavapipe, ``apt-get install mesa-vulkan-drivers``).

Exit codes of ``needlect snapshot``:

* 0 the PNG is written and no view reported an error;
* 2 the recording is missing or not an ``.rrd`` file, or an option is invalid;
* 5 the renderer is unavailable (no viewer binary, no Vulkan driver, the viewer crashed or did
  not answer in time); the message names what is missing;
* 6 the PNG is written but some view reported an error (listed in the message).
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from needlect.errors import InvalidInputError, NeedlectError
from needlect.outputs.review.viewer import port_open

EXIT_RENDERER_UNAVAILABLE = 5
EXIT_VIEW_ERRORS = 6

#: Default picture size in logical points (the PNG has this many pixels).
DEFAULT_WIDTH = 1600
DEFAULT_HEIGHT = 1000
#: What the viewer's chrome (its top bar, the view's title, the time panel) takes of the window
#: around a view shown alone (``--view``), in points: the first guess of how much larger than
#: the picture the window must be
VIEW_CHROME_PX = (7, 100)
#: Default budget for the whole snapshot (start, load, settle, shoot), seconds.
DEFAULT_TIMEOUT_S = 120.0
#: Where the Vulkan loader looks for drivers (ICD manifests) on Linux.
VULKAN_ICD_DIRS = (
    "/usr/share/vulkan/icd.d",
    "/usr/local/share/vulkan/icd.d",
    "/etc/vulkan/icd.d",
)
#: What to install when there is no Vulkan driver (Debian/Ubuntu package of Mesa's lavapipe).
VULKAN_HINT = (
    "install a Vulkan driver, e.g. Mesa's software one: apt-get install mesa-vulkan-drivers"
)

_RRD_MAGIC = b"RRF"
_BACKTRACE_LINE = re.compile(r"^\s+(\d+: |at )")
_POLL_S = 0.1
_SETTLE_MAX_SIZE = 480


class RendererUnavailableError(NeedlectError):
    """The headless viewer cannot render here (binary, Vulkan driver, crash or time-out)."""

    exit_code = EXIT_RENDERER_UNAVAILABLE


class ViewErrorsError(NeedlectError):
    """The picture was taken, but some view of the recording reported an error."""

    exit_code = EXIT_VIEW_ERRORS


@dataclass(frozen=True)
class ViewReport:
    """One warning or error a view reported."""

    severity: str
    summary: str
    details: str | None


@dataclass(frozen=True)
class ViewStatus:
    """One view of the recording's blueprint, as the viewer showed it."""

    view_id: str
    name: str
    view_class: str
    origin: str
    visible: bool
    reports: tuple[ViewReport, ...]

    @property
    def errors(self) -> tuple[ViewReport, ...]:
        """The reports of severity ``error``."""
        return tuple(r for r in self.reports if r.severity.lower() == "error")


@dataclass(frozen=True)
class Snapshot:
    """What :func:`render_snapshot` rendered.

    Attributes
    ----------
    path:
        the PNG written.
    width_px, height_px:
        its size in pixels.
    timeline, time:
        the timeline and the sequence value the time cursor was on.
    views:
        every view of the blueprint with its reports.
    view:
        the name of the single view shot, or ``None`` for the whole viewer.
    settled:
        whether two consecutive frames were identical before the shot.
    requested_px:
        the size asked for, ``(width, height)``; the picture has it unless the viewer could not
        be given a window that makes the view that size.
    """

    path: Path
    width_px: int
    height_px: int
    timeline: str | None
    time: int | None
    views: tuple[ViewStatus, ...]
    view: str | None
    settled: bool
    requested_px: tuple[int, int] | None = None

    @property
    def errors(self) -> list[tuple[str, ViewReport]]:
        """``(view name, report)`` for every error any view reported."""
        return [(v.name, r) for v in self.views for r in v.errors]


# --------------------------------------------------------------------------- environment


def vulkan_icd_files() -> list[Path]:
    """The Vulkan driver manifests (ICD ``.json`` files) the Vulkan loader would find.

    ``VK_DRIVER_FILES`` / ``VK_ICD_FILENAMES`` (colon-separated files or folders) replace the
    standard folders when set, as they do for the loader.
    """
    override = os.environ.get("VK_DRIVER_FILES") or os.environ.get("VK_ICD_FILENAMES")
    entries = override.split(os.pathsep) if override else list(VULKAN_ICD_DIRS)
    xdg = os.environ.get("XDG_DATA_DIRS")
    if not override and xdg:
        entries += [str(Path(d) / "vulkan" / "icd.d") for d in xdg.split(os.pathsep) if d]
    found: list[Path] = []
    for entry in entries:
        p = Path(entry)
        if p.is_file():
            found.append(p)
        elif p.is_dir():
            found += sorted(p.glob("*.json"))
    return list(dict.fromkeys(found))


def _icd_search_description() -> str:
    for var in ("VK_DRIVER_FILES", "VK_ICD_FILENAMES"):
        if os.environ.get(var):
            return f"{var}={os.environ[var]}"
    return ", ".join(VULKAN_ICD_DIRS)


def viewer_binary() -> Path:
    """The real viewer binary inside the ``rerun_cli`` package.

    Raises
    ------
    RendererUnavailableError
        when the package or its binary is missing.
    """
    from needlect.outputs.review.viewer import rerun_cli_binary

    try:
        return rerun_cli_binary()
    except FileNotFoundError as exc:
        raise RendererUnavailableError(
            f"{exc} (it comes with rerun-sdk: pip install 'rerun-sdk>=0.41,<0.42')"
        ) from None


def snapshot_command(
    rrd: Path, port: int, width: int = DEFAULT_WIDTH, height: int = DEFAULT_HEIGHT
) -> list[str]:
    """The viewer's command line: headless, loopback only, no welcome screen, ``rrd`` loaded."""
    return [
        str(viewer_binary()),
        "--headless",
        "--bind",
        "127.0.0.1",
        "--port",
        str(port),
        "--hide-welcome-screen",
        "--window-size",
        f"{width}x{height}",
        str(rrd),
    ]


def check_rrd(path: str | Path) -> Path:
    """``path`` as a :class:`~pathlib.Path` if it looks like a Rerun recording.

    Raises
    ------
    InvalidInputError
        when it is missing, not a file, empty, or does not start with the ``.rrd`` magic.
    """
    p = Path(path)
    if not p.exists():
        raise InvalidInputError(f"{p}: no such recording")
    if not p.is_file():
        raise InvalidInputError(f"{p}: not a file (expected a Rerun .rrd recording)")
    try:
        with p.open("rb") as fh:
            head = fh.read(4)
    except OSError as exc:
        raise InvalidInputError(f"{p}: cannot read: {exc.strerror or exc}") from None
    if not head:
        raise InvalidInputError(f"{p}: empty file, not a Rerun recording")
    if not head.startswith(_RRD_MAGIC):
        raise InvalidInputError(f"{p}: not a Rerun .rrd recording (no RRF header)")
    return p


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def _kill_group(proc: subprocess.Popen[bytes], grace_s: float = 3.0) -> None:
    """Terminate the viewer's whole process group: SIGTERM, then SIGKILL after ``grace_s``."""
    if os.name != "posix":  # pragma: no cover - no process groups
        with contextlib.suppress(OSError):
            proc.kill()
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(grace_s)
        return
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGTERM)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(grace_s)
    # the leader may be gone while others of its group live on: always finish them off
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(proc.pid, signal.SIGKILL)
    with contextlib.suppress(subprocess.TimeoutExpired):
        proc.wait(grace_s)


def _log_tail(log: Path, n: int = 12) -> str:
    try:
        lines = log.read_text(errors="replace").splitlines()
    except OSError:
        return ""
    # the viewer's own panic message, without its stack backtrace and blank lines
    lines = [
        ln
        for ln in lines
        if ln.strip()
        and "XDG_RUNTIME_DIR" not in ln
        and not _BACKTRACE_LINE.match(ln)
        and ln.strip() != "stack backtrace:"
    ]
    return "\n".join(lines[-n:])


def _renderer_problem(what: str, log: Path) -> RendererUnavailableError:
    """An error naming what went wrong, with the Vulkan driver when it is the likely cause."""
    tail = _log_tail(log)
    message = what
    lowered = tail.lower()
    if sys.platform.startswith("linux") and not vulkan_icd_files():
        where = _icd_search_description()
        message += f"; no Vulkan driver found (no ICD .json in {where}): {VULKAN_HINT}"
    elif "adapter" in lowered or "vulkan" in lowered:
        message += f"; the viewer found no usable graphics adapter: {VULKAN_HINT}"
    if tail:
        message += "\nviewer log:\n" + tail
    return RendererUnavailableError(message)


# --------------------------------------------------------------------------- rendering


def _views(state: Any) -> tuple[ViewStatus, ...]:
    return tuple(
        ViewStatus(
            view_id=str(v.view_id),
            name=str(v.name),
            view_class=str(v.view_class),
            origin=str(v.origin),
            visible=bool(v.visible),
            reports=tuple(
                ViewReport(str(r.severity), str(r.summary), r.details) for r in v.reports
            ),
        )
        for v in state.views
    )


def _time_value(recording: Any, time_y_w_mm: float | None) -> tuple[str | None, int | None]:
    """The timeline and sequence value to put the time cursor on."""
    from needlect.outputs.review.timelines import TIMELINE_MM, TIMELINE_UM

    timelines = {t.name: t for t in recording.timelines}
    if time_y_w_mm is not None:
        if not math.isfinite(time_y_w_mm):
            raise InvalidInputError(f"--time-y-w-mm: must be finite, got {time_y_w_mm}")
        if TIMELINE_MM in timelines:
            return TIMELINE_MM, round(time_y_w_mm)
        if TIMELINE_UM in timelines:
            return TIMELINE_UM, round(time_y_w_mm * 1000.0)
        names = ", ".join(timelines) or "none"
        raise InvalidInputError(
            f"--time-y-w-mm: the recording has no y_W timeline ({TIMELINE_MM} or {TIMELINE_UM}); "
            f"its timelines: {names}"
        )
    name = recording.current_timeline or (next(iter(timelines)) if timelines else None)
    t = timelines.get(name) if name else None
    if t is None or t.start is None or t.end is None or t.time_type != "sequence":
        return None, None
    # the middle of the timeline: for a sweep, the reference scan the 3-D view shows
    return str(name), (int(t.start) + int(t.end)) // 2


def _find_view(views: tuple[ViewStatus, ...], wanted: str) -> ViewStatus:
    for v in views:
        if wanted in (v.name, v.origin, v.origin.lstrip("/"), v.view_id):
            return v
    names = ", ".join(repr(v.name) for v in views)
    raise InvalidInputError(f"--view: no view named {wanted!r}; the views: {names}")


def _png_size(png: bytes) -> tuple[int, int]:
    """``(width, height)`` from a PNG's IHDR chunk."""
    if png[:8] != b"\x89PNG\r\n\x1a\n" or png[12:16] != b"IHDR":
        raise RendererUnavailableError("the viewer returned something that is not a PNG")
    return int.from_bytes(png[16:20], "big"), int.from_bytes(png[20:24], "big")


def render_snapshot(
    rrd: str | Path,
    out_png: str | Path,
    *,
    width: int = DEFAULT_WIDTH,
    height: int = DEFAULT_HEIGHT,
    time_y_w_mm: float | None = None,
    view: str | None = None,
    timeout_s: float = DEFAULT_TIMEOUT_S,
) -> Snapshot:
    """Render a Rerun recording headless with rerun's own viewer and write a PNG.

    Parameters
    ----------
    rrd:
        the recording (e.g. from ``needlect calibrate --rrd``).
    out_png:
        the picture to write (atomically: a failed snapshot leaves it untouched).
    width, height:
        the PNG's size in pixels (logical points of the viewer).  The whole viewer is shot in a
        window of that size; a single ``view`` is shown alone in a window larger by the viewer's
        chrome, so that the view itself has that size.
    time_y_w_mm:
        put the time cursor on this y_W (mm); default: the middle of the active timeline.
    view:
        shoot only the view with this name (or origin) instead of the whole viewer.
    timeout_s:
        budget for the whole snapshot; the viewer is killed when it runs out.

    Returns
    -------
    Snapshot
        the picture's path and size, and every view's reports.  A view that reports an error
        does not raise here (the CLI turns it into exit code 6).

    Raises
    ------
    InvalidInputError
        missing or invalid recording, bad option.
    RendererUnavailableError
        no viewer binary or Vulkan driver, the viewer crashed or did not answer in time.
    """
    from needlect.outputs.write import atomic_path

    rrd_path = check_rrd(rrd).resolve()
    if width < 64 or height < 64 or width > 8192 or height > 8192:
        raise InvalidInputError(f"--width/--height: {width}x{height} is not in 64..8192")
    if not timeout_s > 0:
        raise InvalidInputError(f"timeout must be positive, got {timeout_s}")
    deadline = time.monotonic() + timeout_s
    if view is None:
        png, snap = _shoot(rrd_path, (width, height), deadline, time_y_w_mm, view)
    else:
        # a view shown alone fills the window less the viewer's chrome (top bar, the view's
        # title, the time panel), which is known only once drawn: start the window that much
        # larger, and once more with the difference when the first guess was off
        window = (width + VIEW_CHROME_PX[0], height + VIEW_CHROME_PX[1])
        for _attempt in range(3):
            png, snap = _shoot(rrd_path, window, deadline, time_y_w_mm, view)
            got = _png_size(png)
            if got == (width, height):
                break
            window = (window[0] + width - got[0], window[1] + height - got[1])
            if min(window) < 64 or max(window) > 2 * 8192:
                break
    out = Path(out_png)
    with atomic_path(out) as tmp_png:
        tmp_png.write_bytes(png)
    w, h = _png_size(png)
    return Snapshot(
        path=out,
        width_px=w,
        height_px=h,
        timeline=snap[0],
        time=snap[1],
        views=snap[2],
        view=view,
        settled=snap[3],
        requested_px=(width, height),
    )


def _shoot(
    rrd_path: Path,
    window: tuple[int, int],
    deadline: float,
    time_y_w_mm: float | None,
    view: str | None,
) -> tuple[bytes, tuple[str | None, int | None, tuple[ViewStatus, ...], bool]]:
    """Start the viewer with a ``window``-sized window on ``rrd_path``, shoot, kill it."""
    with tempfile.TemporaryDirectory(prefix="needlect-snapshot-") as tmp_name:
        tmp = Path(tmp_name)
        port = _free_port()
        cmd = snapshot_command(rrd_path, port, *window)
        env = {
            **os.environ,
            "RERUN_APP_ONLY": "true",
            # only errors: no notification toasts over the picture
            "RUST_LOG": "error",
            "RUST_BACKTRACE": "0",
        }
        # the viewer complains (harmlessly) without one, e.g. in a container
        env.setdefault("XDG_RUNTIME_DIR", str(tmp))
        # it makes a scratch folder (rerun-data-PID-*) in the temp dir and leaves it behind
        env["TMPDIR"] = str(tmp)
        log = tmp / "viewer.log"
        with log.open("wb") as log_fh:
            try:
                proc = subprocess.Popen(
                    cmd,
                    env=env,
                    cwd=tmp,
                    stdin=subprocess.DEVNULL,
                    stdout=log_fh,
                    stderr=subprocess.STDOUT,
                    start_new_session=True,
                )
            except OSError as exc:
                raise RendererUnavailableError(
                    f"{cmd[0]}: cannot start the rerun viewer: {exc.strerror or exc}"
                ) from None
        try:
            return _drive(proc, port, log, deadline, time_y_w_mm, view)
        finally:
            _kill_group(proc)


def _drive(
    proc: subprocess.Popen[bytes],
    port: int,
    log: Path,
    deadline: float,
    time_y_w_mm: float | None,
    view: str | None,
) -> tuple[bytes, tuple[str | None, int | None, tuple[ViewStatus, ...], bool]]:
    """Wait for the viewer, load, seek, settle, shoot; the PNG and what was shown."""

    def alive() -> None:
        if proc.poll() is not None:
            raise _renderer_problem(f"the rerun viewer exited with code {proc.returncode}", log)
        if time.monotonic() > deadline:
            raise _renderer_problem("the rerun viewer did not finish in time", log)

    while not port_open(port):
        alive()
        time.sleep(_POLL_S)
    from rerun.experimental import ViewerClient

    try:
        client = ViewerClient.connect(f"rerun+http://127.0.0.1:{port}/proxy")
        state = client.get_state()
        while not (state.active_recording and state.recordings and state.views) or state.loading:
            alive()
            time.sleep(_POLL_S)
            state = client.get_state()
        recording = next(
            (r for r in state.recordings if r.store_id == state.active_recording),
            state.recordings[0],
        )
        timeline, value = _time_value(recording, time_y_w_mm)
        if timeline is not None and value is not None:
            client.set_time(timeline, sequence=value, play_state="paused")
        views = _views(state)
        view_id = _find_view(views, view).view_id if view is not None else None
        if view_id is not None:
            _maximize(client, view_id)
        # the software renderer may need a few frames (textures, volumes): wait for two
        # identical frames in a row
        settled = False
        previous = client.take_screenshot(view_id, max_size=_SETTLE_MAX_SIZE)
        while time.monotonic() < deadline:
            alive()
            current = client.take_screenshot(view_id, max_size=_SETTLE_MAX_SIZE)
            if current == previous:
                settled = True
                break
            previous = current
        png = client.take_screenshot(view_id)
        views = _views(client.get_state())  # the reports of the frames just painted
    except NeedlectError:
        raise
    except Exception as exc:
        if proc.poll() is not None:
            raise _renderer_problem(
                f"the rerun viewer exited with code {proc.returncode}", log
            ) from None
        raise _renderer_problem(f"the rerun viewer failed: {exc}", log) from None
    return png, (timeline, value, views, settled)


def _maximize(client: Any, view_id: Any) -> None:
    """Show the view ``view_id`` alone, over the whole viewport (the blueprint's ``maximized``):
    its picture then has the window's size less the viewer's chrome (top bar, the view's title,
    time panel), whatever room the recording's layout gives it."""
    bp = client.get_blueprint()
    layout = dict(bp.blueprint)
    viewport = dict(layout.get("/viewport", {}))
    fields = dict(viewport.get("ViewportBlueprint", {}))
    fields["maximized"] = str(view_id)
    viewport["ViewportBlueprint"] = fields
    layout["/viewport"] = viewport
    client.set_blueprint(layout, store_id=bp.store_id)


def format_snapshot(snap: Snapshot) -> str:
    """A few lines for the terminal: the PNG, the time cursor, each view's reports."""
    lines = [f"wrote {snap.path} ({snap.width_px}x{snap.height_px} px)"]
    if snap.timeline is not None:
        lines.append(f"  time cursor: {snap.timeline} = {snap.time}")
    if snap.requested_px is not None and snap.requested_px != (snap.width_px, snap.height_px):
        w, h = snap.requested_px
        lines.append(
            f"  warning: {w}x{h} px was asked for; the viewer could not make the view that size"
        )
    if not snap.settled:
        lines.append("  warning: the picture did not settle (frames kept changing) before the shot")
    for v in snap.views:
        for r in v.reports:
            detail = f": {r.details}" if r.details else ""
            lines.append(f"  view {v.name!r} ({v.origin}) {r.severity}: {r.summary}{detail}")
    return "\n".join(lines)
