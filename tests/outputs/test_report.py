"""Atomic result writing and provenance."""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path

import numpy as np
import pytest

from needlect.errors import InvalidInputError
from needlect.outputs.provenance import provenance
from needlect.outputs.write import atomic_path, dumps, write_json_atomic


def test_json_encoding_of_numpy_and_nan() -> None:
    text = dumps({"a": np.float32(1.5), "b": np.arange(3), "c": float("nan"), "d": (1, 2)})
    assert json.loads(text) == {"a": 1.5, "b": [0, 1, 2], "c": None, "d": [1, 2]}


def test_atomic_write_replaces_whole_file(tmp_path: Path) -> None:
    dest = tmp_path / "out" / "calibration.json"
    write_json_atomic(dest, {"x": 1})
    write_json_atomic(dest, {"x": 2})
    assert json.loads(dest.read_text()) == {"x": 2}
    assert [p.name for p in dest.parent.iterdir()] == ["calibration.json"]


def test_failure_midway_leaves_old_file_and_no_temp(tmp_path: Path) -> None:
    dest = tmp_path / "calibration.json"
    dest.write_text('{"old": true}\n')
    with pytest.raises(RuntimeError), atomic_path(dest) as tmp:
        tmp.write_text('{"half": ')
        raise RuntimeError("interrupted")
    assert dest.read_text() == '{"old": true}\n'
    assert sorted(p.name for p in tmp_path.iterdir()) == ["calibration.json"]


def test_disk_full_is_a_clear_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    dest = tmp_path / "calibration.json"

    def full(*_args: object, **_kw: object) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(InvalidInputError, match=r"calibration\.json.*No space left"):
        write_json_atomic(dest, {"x": 1})
    assert list(tmp_path.iterdir()) == []


@pytest.mark.skipif(
    os.geteuid() == 0 if hasattr(os, "geteuid") else True, reason="root ignores folder permissions"
)
def test_unwritable_folder(tmp_path: Path) -> None:
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        with pytest.raises(InvalidInputError, match="cannot write"):
            write_json_atomic(ro / "x.json", {})
    finally:
        ro.chmod(0o700)


def test_unwritable_destination_is_a_clear_error(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(InvalidInputError, match="cannot write"):
        write_json_atomic(blocker / "x.json", {})


def test_provenance_hashes_inputs(tmp_path: Path) -> None:
    f = tmp_path / "scan" / "a"
    f.parent.mkdir()
    f.write_bytes(b"abc")
    prov = provenance(
        argv=["calibrate", str(tmp_path)],
        options={"method": "subslice"},
        manifest_path=tmp_path / "study.toml",
        manifest_sha256="0" * 64,
        input_files=[f],
        root=tmp_path,
    )
    # XXH3-128 of b"abc" (the xxHash reference implementation, xxhsum -H2)
    assert prov["input_xxh3_128"] == {"scan/a": "06b05ab6733a618578af5f94892f3950"}
    assert prov["command"][:2] == ["needlect", "calibrate"]


def test_result_files_get_ordinary_permissions(tmp_path: Path) -> None:
    umask = os.umask(0o022)
    try:
        dest = write_json_atomic(tmp_path / "r.json", {})
    finally:
        os.umask(umask)
    assert dest.stat().st_mode & 0o777 == 0o644


def test_a_write_clears_only_the_temporaries_of_dead_writers(tmp_path: Path) -> None:
    """A killed writer's hidden temporary file goes on the next write of the same result; one
    of a live process, of another host or of another result stays."""
    import os
    import socket
    import subprocess
    import sys

    from needlect.outputs.write import write_text_atomic

    host = socket.gethostname()
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        capture_output=True,
        text=True,
        check=True,
    )
    dead_pid = int(dead.stdout)
    stale = tmp_path / f".r.json.{dead_pid}@{host}.abcd1234.tmp"
    live = tmp_path / f".r.json.{os.getppid()}@{host}.abcd1234.tmp"
    other_host = tmp_path / f".r.json.{dead_pid}@elsewhere.example.abcd1234.tmp"
    other_result = tmp_path / f".s.json.{dead_pid}@{host}.abcd1234.tmp"
    for p in (stale, live, other_host, other_result):
        p.write_text("partial")
    write_text_atomic(tmp_path / "r.json", "{}")
    assert (tmp_path / "r.json").read_text() == "{}"
    assert not stale.exists()
    assert live.exists() and other_host.exists() and other_result.exists()
