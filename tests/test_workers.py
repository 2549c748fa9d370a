"""Worker processes for one study (needlect.workers): same results, any number of workers."""

from __future__ import annotations

import json
import multiprocessing
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import xxhash
from conftest import WrittenStudy

from needlect import workers
from needlect.pipeline import calibrate_study, input_files


@pytest.mark.parametrize(("n", "k"), [(0, 3), (1, 3), (5, 2), (7, 3), (10, 4), (3, 8)])
def test_chunked_keeps_every_item_once_in_order_in_near_equal_pieces(n: int, k: int) -> None:
    items = list(range(n))
    chunks = workers.chunked(items, k)
    assert [x for c in chunks for x in c] == items
    assert len(chunks) <= k and all(chunks)
    if chunks:
        sizes = [len(c) for c in chunks]
        assert max(sizes) - min(sizes) <= 1


def _calibration_json(study_dir: Path, out: Path, jobs: int) -> dict[str, object]:
    """``needlect calibrate --jobs N`` in a fresh interpreter (no other threads there, so the
    workers can fork whatever ran before in this test session); its JSON without provenance."""
    args = ["calibrate", str(study_dir), "--out", str(out), "--jobs", str(jobs), "--json", "-"]
    proc = subprocess.run(
        [sys.executable, "-m", "needlect", *args],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    data: dict[str, object] = json.loads(proc.stdout)
    data.pop("provenance")
    return data


def test_two_workers_give_exactly_the_one_process_result(
    small_sweep: WrittenStudy, tmp_path: Path
) -> None:
    if "fork" not in multiprocessing.get_all_start_methods() or sys.platform == "darwin":
        pytest.skip("no forked workers on this platform: calibrate runs in one process")
    two = _calibration_json(small_sweep.root, tmp_path / "two", 2)
    one = _calibration_json(small_sweep.root, tmp_path / "one", 1)
    assert two == one
    assert len(two["scans"]) == 5  # type: ignore[arg-type]


def test_input_hashes_taken_while_reading_are_the_files_digests(small_sweep: WrittenStudy) -> None:
    result = calibrate_study(small_sweep.root, workers=2)
    digests = {f: d for s in result.scans for f, d in s.input_digests}
    assert sorted(digests) == input_files(result)
    for f in list(digests)[:5]:
        assert digests[f] == xxhash.xxh3_128_hexdigest(Path(f).read_bytes())


def test_with_another_thread_running_the_study_is_measured_in_this_process(
    small_sweep: WrittenStudy,
) -> None:
    """Forking while another thread runs could copy a held lock into the child: no pool then,
    and the result is still whole."""
    stop = threading.Event()
    t = threading.Thread(target=stop.wait, daemon=True)
    t.start()
    try:
        assert not workers.can_fork()
        with workers.study_pool(2) as pool:
            assert pool is None
        result = calibrate_study(small_sweep.root, workers=2)
    finally:
        stop.set()
        t.join()
    assert result.fit is not None and all(s.ok for s in result.scans)


def test_macos_measures_in_one_process(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(sys, "platform", "darwin")
    assert not workers.can_fork()
    with workers.study_pool(4) as pool:
        assert pool is None


_REALLOCATE = """
import resource, sys, numpy as np
from needlect.workers import reuse_freed_memory
if sys.argv[1] == "reuse":
    assert reuse_freed_memory()
def faults():
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt
a = np.ones(48 << 20, np.uint8)  # a volume's worth, freed
del a
before = faults()
b = np.ones(48 << 20, np.uint8)  # the next one
del b
print(faults() - before)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc only")
def test_a_freed_volume_is_reused_without_faulting_in_new_pages() -> None:
    """After reuse_freed_memory the next volume-sized array lands on the freed one's pages (no
    page faults), where by default it starts on fresh pages from the kernel (the control)."""

    def faults(mode: str) -> int:
        proc = subprocess.run(
            [sys.executable, "-c", _REALLOCATE, mode], capture_output=True, text=True, check=True
        )
        return int(proc.stdout)

    default, reused = faults("default"), faults("reuse")
    assert default >= 20, f"the control faulted only {default} times: nothing to compare"
    assert reused <= default // 10, (default, reused)


_OPENCV_THEN_WORKERS = """
import sys, numpy as np, cv2
from needlect.pipeline import calibrate_study
cv2.setNumThreads(2)
img = np.zeros((2048, 2048), np.float32)
for _ in range(5):  # parallel OpenCV work in this process: its thread pool is running
    cv2.GaussianBlur(img, (31, 31), 5.0)
result = calibrate_study(sys.argv[1], workers=2)
assert cv2.getNumThreads() == 2  # given back afterwards
print(len(result.scans))
"""


def test_workers_fork_safely_after_opencv_ran_threads_here(small_sweep: WrittenStudy) -> None:
    """OpenCV's own thread pool, started by work in this process, is stopped while the workers
    fork: a worker that inherited it would hang on its first OpenCV call."""
    if "fork" not in multiprocessing.get_all_start_methods() or sys.platform == "darwin":
        pytest.skip("no forked workers on this platform")
    proc = subprocess.run(
        [sys.executable, "-c", _OPENCV_THEN_WORKERS, str(small_sweep.root)],
        capture_output=True,
        text=True,
        timeout=240,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == ["5"]
