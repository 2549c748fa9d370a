"""Hardening (issue 6): results are written whole or not at all; inputs are never written.

* an output folder that cannot be created (under a regular file; the tests run as root, so a
  read-only folder would not stop them);
* a full disk (ENOSPC from ``os.fsync``/``write`` in-process; RLIMIT_FSIZE in a subprocess);
* SIGINT half way through the scans and during the write, SIGKILL during the write;
* the study is never opened for writing (an ``open`` spy in-process; hashes and mtimes of a
  read-only study before and after a subprocess run).
"""

from __future__ import annotations

import builtins
import errno
import io
import json
import os
import resource
import signal
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import pytest

from needlect.app.cli import main
from needlect.errors import EXIT_INVALID_INPUT
from needlect.outputs import write as report
from needlect.synth.study import WrittenStudy
from tests.helpers.hardening import assert_fails, assert_ok, run_cli, tree_digest
from tests.helpers.studies import copy_study

OLD_RESULT = '{"old": "result, must survive"}\n'


def _leftovers(folder: Path) -> list[str]:
    """What is in ``folder`` beside the results (the JSON and its Slicer markups)."""
    results = ("calibration.json", "calibration.mrk.json")
    return sorted(p.name for p in folder.iterdir() if p.name not in results)


def test_output_folder_cannot_be_created(small_sweep: WrittenStudy, tmp_path: Path) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    out = blocker / "results"
    run = run_cli("calibrate", small_sweep.root, "--out", out)
    assert_fails(run, EXIT_INVALID_INPUT, str(blocker), "cannot write results")
    assert blocker.read_text() == "not a folder"


def test_json_path_cannot_be_written(small_sweep: WrittenStudy, tmp_path: Path) -> None:
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    run = run_cli(
        "calibrate", small_sweep.root, "--out", tmp_path / "out", "--json", blocker / "r.json"
    )
    assert_fails(run, EXIT_INVALID_INPUT, str(blocker))


def test_result_file_is_readable_like_any_other_file(
    small_sweep: WrittenStudy, tmp_path: Path
) -> None:
    """mkstemp makes 0600 files; the result must get the usual umask-based mode."""
    run = run_cli("calibrate", small_sweep.root, "--out", tmp_path / "out")
    assert_ok(run)
    mask = os.umask(0)
    os.umask(mask)
    mode = (tmp_path / "out" / "calibration.json").stat().st_mode & 0o777
    assert mode == 0o666 & ~mask


@pytest.mark.parametrize("where", ["fsync", "write"])
def test_disk_full_leaves_the_old_result_and_no_temp_file(
    small_sweep: WrittenStudy,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    where: str,
) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "calibration.json").write_text(OLD_RESULT)

    def full(*_a: Any, **_k: Any) -> Any:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    if where == "fsync":
        monkeypatch.setattr(report.os, "fsync", full)
    else:
        real_open = Path.open

        class HalfThenFull:
            """A file that takes half of the text, then reports a full disk."""

            def __init__(self, fh: Any) -> None:
                self.fh = fh

            def __enter__(self) -> HalfThenFull:
                return self

            def __exit__(self, *exc: object) -> None:
                self.fh.close()

            def write(self, text: str) -> int:
                self.fh.write(text[: len(text) // 2])
                self.fh.flush()
                full()
                return 0

            def flush(self) -> None:
                self.fh.flush()

        def open_(self: Path, mode: str = "r", *a: Any, **k: Any) -> Any:
            fh = real_open(self, mode, *a, **k)
            if self.name.startswith(".calibration.json.") and "w" in mode:
                return HalfThenFull(fh)
            return fh

        monkeypatch.setattr(Path, "open", open_)
    code = main(["calibrate", str(small_sweep.root), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == EXIT_INVALID_INPUT
    assert "calibration.json" in err and "No space left on device" in err
    assert (out / "calibration.json").read_text() == OLD_RESULT
    assert _leftovers(out) == []


def _limit_file_size() -> None:  # runs in the child before exec
    resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))


def test_file_size_limit_in_a_subprocess(small_sweep: WrittenStudy, tmp_path: Path) -> None:
    """A real EFBIG from the kernel: the result (~12 kB) does not fit in 4 kB."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "calibration.json").write_text(OLD_RESULT)
    proc = subprocess.run(
        [sys.executable, "-m", "needlect", "calibrate", str(small_sweep.root), "--out", str(out)],
        capture_output=True,
        text=True,
        check=False,
        preexec_fn=_limit_file_size,
        env={**os.environ, "PYTHONDONTWRITEBYTECODE": "1"},
    )
    assert proc.returncode == EXIT_INVALID_INPUT, proc.stderr
    assert "Traceback" not in proc.stderr
    assert "calibration.json" in proc.stderr and "File too large" in proc.stderr
    assert (out / "calibration.json").read_text() == OLD_RESULT
    assert _leftovers(out) == []


#: Runs the CLI with a hook that signals the process itself at a chosen point (deterministic,
#: unlike a timer): after N scans have been loaded, or just before the result is fsynced.
_SIGNAL_SELF = textwrap.dedent(
    """
    import os, signal, sys
    import needlect.io.pixels as pixels
    import needlect.outputs.write as report
    from needlect.app.cli import main

    # a Ctrl-C at a terminal: SIGINT is not ignored even when the test run itself was started
    # in the background of a non-interactive shell (which ignores SIGINT for its children)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    sig = getattr(signal, sys.argv[1])
    when = sys.argv[2]
    main_pid = os.getpid()  # the CLI's process (scans may be loaded in forked workers)
    if when.startswith("scan"):
        n = int(when[4:])
        real = pixels.load_series

        def load_series(info, **kw):
            if info.series_number == n:
                os.kill(main_pid, sig)
            return real(info, **kw)

        pixels.load_series = load_series
    elif when == "worker":
        real = pixels.load_series

        def load_series(info, **kw):
            if os.getpid() != main_pid and info.series_number == 2:
                os.kill(os.getpid(), sig)
            return real(info, **kw)

        pixels.load_series = load_series
    else:
        real_fsync = report.os.fsync

        def fsync(fd):
            if os.readlink(f"/proc/self/fd/{fd}").endswith(".tmp"):
                os.kill(os.getpid(), sig)
            return real_fsync(fd)

        report.os.fsync = fsync
    sys.exit(main(sys.argv[3:]))
    """
)


def _signal_run(
    tmp_path: Path, sig: str, when: str, *args: str | Path
) -> subprocess.CompletedProcess[str]:
    script = tmp_path / "signal_self.py"
    script.write_text(_SIGNAL_SELF)
    return subprocess.run(
        [sys.executable, str(script), sig, when, *map(str, args)],
        capture_output=True,
        text=True,
        check=False,
    )


@pytest.mark.parametrize("when", ["scan3", "write"])
def test_sigint_half_way_leaves_no_result_and_no_temp_file(
    small_sweep: WrittenStudy, tmp_path: Path, when: str
) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "calibration.json").write_text(OLD_RESULT)
    before = tree_digest(small_sweep.root)
    proc = _signal_run(
        tmp_path,
        "SIGINT",
        when,
        "calibrate",
        small_sweep.root,
        "--out",
        out,
        "--json",
        out / "x.json",
    )
    assert proc.returncode == 130, proc.stderr
    assert "interrupted" in proc.stderr and "Traceback" not in proc.stderr
    assert (out / "calibration.json").read_text() == OLD_RESULT
    assert _leftovers(out) == []
    assert tree_digest(small_sweep.root) == before


def test_sigkill_during_the_write_never_leaves_a_half_written_result(
    small_sweep: WrittenStudy, tmp_path: Path
) -> None:
    """SIGKILL cannot be handled: the destination still holds the old result, whole; the only
    trace is a hidden temporary file (named after the destination, ending in .tmp)."""
    out = tmp_path / "out"
    out.mkdir()
    (out / "calibration.json").write_text(OLD_RESULT)
    proc = _signal_run(tmp_path, "SIGKILL", "write", "calibrate", small_sweep.root, "--out", out)
    assert proc.returncode == -signal.SIGKILL
    assert (out / "calibration.json").read_text() == OLD_RESULT
    left = _leftovers(out)
    assert all(n.startswith(".calibration.json.") and n.endswith(".tmp") for n in left), left
    # the next run writes the result whole, and clears the killed writer's temporary file
    assert_ok(run_cli("calibrate", small_sweep.root, "--out", out))
    json.loads((out / "calibration.json").read_text())
    assert _leftovers(out) == []


def test_a_worker_killed_mid_run_is_a_clear_error_and_leaves_nothing(
    small_sweep: WrittenStudy, tmp_path: Path
) -> None:
    """The out-of-memory killer takes a worker process: exit 1 with a message that says so and
    how to avoid it, no traceback, no result."""
    out = tmp_path / "out"
    proc = _signal_run(
        tmp_path, "SIGKILL", "worker", "calibrate", small_sweep.root, "--out", out, "--jobs", "2"
    )
    assert proc.returncode == 1, proc.stderr
    assert "worker process died" in proc.stderr and "--jobs 1" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert not out.exists() or list(out.iterdir()) == []


def test_sigkill_mid_run_leaves_nothing(small_sweep: WrittenStudy, tmp_path: Path) -> None:
    out = tmp_path / "out"
    proc = _signal_run(tmp_path, "SIGKILL", "scan3", "calibrate", small_sweep.root, "--out", out)
    assert proc.returncode == -signal.SIGKILL
    assert not out.exists() or list(out.iterdir()) == []


# --------------------------------------------------------------------------- inputs read-only
_WRITE_FLAGS = os.O_WRONLY | os.O_RDWR | os.O_APPEND | os.O_CREAT | os.O_TRUNC


def test_inputs_are_never_opened_for_writing(
    small_sweep: WrittenStudy, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Every open() of the calibration, in-process: nothing under the study is opened with a
    writing mode, and every input file is actually read (the spy sees them)."""
    study = copy_study(small_sweep, tmp_path / "study")
    root = study.resolve()
    opened: list[tuple[str, str]] = []
    real_open, real_os_open = builtins.open, os.open

    def spy_open(file: Any, mode: str = "r", *a: Any, **k: Any) -> Any:
        if isinstance(file, str | os.PathLike):
            opened.append((os.path.realpath(file), mode))
        return real_open(file, mode, *a, **k)

    def spy_os_open(path: Any, flags: int, *a: Any, **k: Any) -> int:
        opened.append((os.path.realpath(path), "flags:w" if flags & _WRITE_FLAGS else "flags:r"))
        return real_os_open(path, flags, *a, **k)

    monkeypatch.setattr(builtins, "open", spy_open)
    monkeypatch.setattr(io, "open", spy_open)
    monkeypatch.setattr(os, "open", spy_os_open)
    out = tmp_path / "out"
    # --jobs 1: the spy sees this process only (workers run the same reading functions)
    argv = ["calibrate", str(study), "--out", str(out), "--json", str(tmp_path / "c.json")]
    code = main([*argv, "--jobs", "1"])
    assert code == 0
    in_study = [(p, m) for p, m in opened if Path(p).is_relative_to(root)]
    # an os.open mode is "flags:r" or "flags:w" (whose letters must not count as a mode's)
    writes = [
        (p, m)
        for p, m in in_study
        if m == "flags:w" or (not m.startswith("flags:") and any(c in m for c in "wax+"))
    ]
    assert writes == []
    dicom_files = {str(p.resolve()) for p in study.rglob("*") if p.parent != study and p.is_file()}
    assert dicom_files <= {p for p, _ in in_study}
    assert any(Path(p).is_relative_to(out.resolve()) for p, m in opened if "w" in m)


def test_read_only_study_is_unchanged_by_a_run(small_sweep: WrittenStudy, tmp_path: Path) -> None:
    study = copy_study(small_sweep, tmp_path / "study")
    paths = sorted(study.rglob("*"), key=lambda p: -len(p.parts))
    for p in paths:
        p.chmod(0o555 if p.is_dir() else 0o444)
    study.chmod(0o555)
    before = tree_digest(study)
    try:
        assert_ok(run_cli("calibrate", study, "--out", tmp_path / "out"))
        assert_ok(run_cli("inspect", study, "--json", tmp_path / "inspect.json"))
        assert tree_digest(study) == before
        assert sorted(p.name for p in study.iterdir()) == sorted(
            p.name for p in small_sweep.root.iterdir()
        )
    finally:
        for p in [study, *paths]:
            p.chmod(0o755 if p.is_dir() else 0o644)
