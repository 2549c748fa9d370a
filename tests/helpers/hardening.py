"""Helpers for the hardening tests: run the CLI in a subprocess, check a clean failure."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from pydicom import dcmread


@dataclass(frozen=True)
class Run:
    """A finished CLI subprocess."""

    args: tuple[str, ...]
    returncode: int
    stdout: str
    stderr: str


def run_cli(*args: str | Path, cwd: Path | None = None, timeout: float = 120.0) -> Run:
    """Run ``python -m needlect ARGS`` and capture everything."""
    argv = [str(a) for a in args]
    env = {**os.environ, "PYTHONWARNINGS": "default"}
    proc = subprocess.run(
        [sys.executable, "-m", "needlect", *argv],
        capture_output=True,
        text=True,
        check=False,
        cwd=cwd,
        env=env,
        timeout=timeout,
    )
    return Run(tuple(argv), proc.returncode, proc.stdout, proc.stderr)


def assert_fails(run: Run, code: int, *culprits: str) -> None:
    """The run ended with ``code``, no traceback, and stderr names every culprit."""
    info = f"\n--- args {run.args}\n--- stdout\n{run.stdout}\n--- stderr\n{run.stderr}"
    assert run.returncode == code, f"exit {run.returncode}, expected {code}{info}"
    assert "Traceback" not in run.stderr, info
    assert "Traceback" not in run.stdout, info
    for c in culprits:
        assert c in run.stderr, f"{c!r} not named in stderr{info}"


def assert_ok(run: Run) -> None:
    info = f"\n--- args {run.args}\n--- stdout\n{run.stdout}\n--- stderr\n{run.stderr}"
    assert run.returncode == 0, f"exit {run.returncode}{info}"
    assert "Traceback" not in run.stderr, info


def tree_digest(root: Path) -> dict[str, tuple[str, int]]:
    """SHA-256 and mtime (ns) of every file under ``root``."""
    out: dict[str, tuple[str, int]] = {}
    for p in sorted(root.rglob("*")):
        if p.is_file() and not p.is_symlink():
            out[p.relative_to(root).as_posix()] = (
                hashlib.sha256(p.read_bytes()).hexdigest(),
                p.stat().st_mtime_ns,
            )
    return out


def scan_files(root: Path, folder: str) -> list[Path]:
    """The DICOM files of one scan folder, sorted by slice position (z)."""
    files = [p for p in (root / folder).iterdir() if p.is_file()]
    return sorted(
        files, key=lambda p: float(dcmread(p, stop_before_pixels=True).ImagePositionPatient[2])
    )
