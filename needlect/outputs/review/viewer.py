"""The Rerun viewer a recording streams to: started bound to ``127.0.0.1`` only.

:func:`spawn_local_viewer` starts the ``rerun`` binary of the ``rerun_cli`` package
(:func:`rerun_cli_binary`) with ``--bind 127.0.0.1`` (:func:`viewer_command`), or reuses one
already listening on the port; :func:`display_problem` says why no window can open here.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

#: Default port of a spawned viewer (rerun's own default).
DEFAULT_VIEWER_PORT = 9876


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


def port_open(port: int) -> bool:
    """Whether something listens on ``port`` of 127.0.0.1 (a viewer, once it is up)."""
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
    if port_open(port):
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
        if port_open(port):
            return url
        code = viewer.poll()
        if code is not None:
            raise RuntimeError(
                f"the rerun viewer exited (code {code}) before it listened on 127.0.0.1:{port}"
            )
        time.sleep(0.1)
    raise RuntimeError(f"the rerun viewer did not start listening on 127.0.0.1:{port}")
