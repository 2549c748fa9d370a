"""Worker processes for one study (needlect.workers): same results, any number of workers."""

from __future__ import annotations

import json
import multiprocessing
import subprocess
import sys
import threading
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
import xxhash

from needlect import workers
from needlect.app.pipeline import calibrate_study
from needlect.io.manifest import load_study
from needlect.io.resolve import files_by_scan_folder
from needlect.results import input_files
from needlect.synth.study import WrittenStudy
from tests.helpers.studies import copy_study


@pytest.mark.parametrize(("n", "k"), [(0, 3), (1, 3), (5, 2), (7, 3), (10, 4), (3, 8)])
def test_chunked_keeps_every_item_once_in_order_in_near_equal_pieces(n: int, k: int) -> None:
    items = list(range(n))
    chunks = workers.chunked(items, k)
    assert [x for c in chunks for x in c] == items
    assert len(chunks) <= k and all(chunks)
    if chunks:
        sizes = [len(c) for c in chunks]
        assert max(sizes) - min(sizes) <= 1


def _fresh_python(*args: str, timeout: float | None = 300) -> str:
    """The stdout of ``python ARGS`` in a fresh interpreter, which must succeed (no other
    thread there to keep the workers from forking, whatever ran before in this test session:
    an earlier test's Dask cluster leaves threads in this one)."""
    proc = subprocess.run(
        [sys.executable, *args], capture_output=True, text=True, timeout=timeout, check=False
    )
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


def _calibration_json(study_dir: Path, out: Path, jobs: int) -> dict[str, object]:
    """``needlect calibrate --jobs N`` in a fresh interpreter (no other threads there, so the
    workers can fork whatever ran before in this test session); its JSON without provenance."""
    args = ["calibrate", str(study_dir), "--out", str(out), "--jobs", str(jobs), "--json", "-"]
    data: dict[str, object] = json.loads(_fresh_python("-m", "needlect", *args, timeout=None))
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


_DIGESTS = """
import json, sys
from needlect import workers
from needlect.app.pipeline import calibrate_study
assert workers.can_fork()
result = calibrate_study(sys.argv[1], workers=2)
print(json.dumps({f: d for s in result.scans for f, d in s.input_digests}))
"""


def test_input_hashes_taken_while_reading_are_the_files_digests(small_sweep: WrittenStudy) -> None:
    """The digests the workers take of the files they read whole (see :func:`_fresh_python`)."""
    digests: dict[str, str] = json.loads(_fresh_python("-c", _DIGESTS, str(small_sweep.root)))
    result = calibrate_study(small_sweep.root, workers=1)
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


_UNPICKLABLE_JOB = """
import pickle
from needlect import workers
with workers.study_pool(2) as pool:
    assert pool is not None
    futures = [pool.submit(lambda: 1) for _ in range(11)]  # a lambda does not pickle
    try:
        futures[0].result()
    except pickle.PicklingError:
        print("raised")
        raise
"""


def test_a_job_that_does_not_pickle_fails_instead_of_hanging() -> None:
    """A job that cannot be sent to a worker ends the pool with its error.  Python 3.11's
    ``shutdown(cancel_futures=True)``, which the pool used, hung there for ever in 8 runs of 12
    (a race), so three runs in a row catch it nearly always."""
    for _ in range(3):
        proc = subprocess.run(
            [sys.executable, "-c", _UNPICKLABLE_JOB], capture_output=True, text=True, timeout=30
        )
        assert proc.stdout.strip() == "raised"
        assert proc.returncode == 1 and "PicklingError" in proc.stderr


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
from needlect.app.pipeline import calibrate_study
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
    out = _fresh_python("-c", _OPENCV_THEN_WORKERS, str(small_sweep.root), timeout=240)
    assert out.split() == ["5"]


# --------------------------------------------------------------------- scan folders read apart
# With workers, a study whose scans each name a folder is not indexed whole before measuring:
# each worker reads a scan folder's headers and measures the series it finds there
# (pipeline._measure_by_scan_folder).  Whatever the folders hold, the outcome must be that of
# indexing the whole study first, which one process does.

_FORKS = "fork" in multiprocessing.get_all_start_methods() and sys.platform != "darwin"


_READ_APART = """
import json, sys
from needlect.app import pipeline
from needlect.errors import NeedlectError
from needlect.app.pipeline import calibrate_study
from needlect.results import input_files
from needlect.outputs.report import result_record
from needlect.outputs.write import to_jsonable

def outcome(root, n_workers):
    # the calibration (JSON without provenance, each scan's slice files, the files read) or
    # the error's type and message
    try:
        result = calibrate_study(root, workers=n_workers)
    except NeedlectError as exc:
        return [type(exc).__name__, str(exc)]
    data = to_jsonable(result_record(result))
    data.pop("provenance")
    return [data, [list(s.series.files) for s in result.scans], input_files(result)]

taken = []  # per call: whether it measured, or that it raised
by_folder = pipeline._measure_by_scan_folder

def spy(*args):
    try:
        out = by_folder(*args)
    except NeedlectError:
        taken.append("raised")
        raise
    taken.append(out is not None)
    return out

one = outcome(sys.argv[1], 1)
pipeline._measure_by_scan_folder = spy
two = outcome(sys.argv[1], 2)
print(json.dumps({"one": one, "two": two, "taken": taken}))
"""


def _both_ways(root: Path) -> tuple[Any, Any, list[object]]:
    """The outcome in one process and with two workers, and what the folder-by-folder
    measurement did (see :func:`_fresh_python`)."""
    out = json.loads(_fresh_python("-c", _READ_APART, str(root)))
    return out["one"], out["two"], out["taken"]


def _slices(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file())


def _move_a_slice_out(root: Path) -> None:
    """A slice of scan 2's series lies outside every scan folder: the folder alone misses it."""
    (root / "extra").mkdir()
    f = _slices(root / "scan_02")[4]
    f.rename(root / "extra" / f.name)


def _truncated_copy_out(root: Path) -> None:
    """A truncated file of scan 2's series outside its folder: a warning the folder alone
    would not give."""
    (root / "extra").mkdir()
    f = _slices(root / "scan_02")[4]
    (root / "extra" / "cut.dcm").write_bytes(f.read_bytes()[:2000])


def _slice_into_next_folder(root: Path) -> None:
    """scan 3's folder holds a file of scan 2's series too: two series match scan 3."""
    f = _slices(root / "scan_02")[4]
    f.rename(root / "scan_03" / f"from2_{f.name}")


def _two_scans_one_series(root: Path) -> None:
    """Half of scan 2's series moved into a folder that scan 1 now names: both name it."""
    for f in _slices(root / "scan_01"):
        f.unlink()
    for f in _slices(root / "scan_02")[5:]:
        f.rename(root / "scan_01" / f.name)


def _empty_folder(root: Path) -> None:
    for f in _slices(root / "scan_01"):
        f.unlink()


def _no_dicom_in_folder(root: Path) -> None:
    for f in _slices(root / "scan_01"):
        f.unlink()
    (root / "scan_01" / "notes.txt").write_text("the scanner was busy")


def _single_slice(root: Path) -> None:
    for f in _slices(root / "scan_03")[1:]:
        f.unlink()


@pytest.mark.skipif(not _FORKS, reason="no forked workers on this platform")
@pytest.mark.parametrize(
    "change",
    [
        None,
        _move_a_slice_out,
        _truncated_copy_out,
        _slice_into_next_folder,
        _two_scans_one_series,
        _empty_folder,
        _no_dicom_in_folder,
        _single_slice,
    ],
    ids=lambda c: "as written" if c is None else c.__name__.strip("_"),
)
def test_scan_folders_read_apart_give_the_whole_index_outcome(
    small_sweep: WrittenStudy,
    tmp_path: Path,
    change: Callable[[Path], None] | None,
) -> None:
    root = copy_study(small_sweep, tmp_path / "study")
    if change is not None:
        change(root)
    one, two, taken = _both_ways(root)
    assert two == one
    assert len(taken) == 1  # the workers ran (no thread in the way of the fork)
    if change in (None, _move_a_slice_out, _truncated_copy_out):
        assert taken == [True]  # measured folder by folder (scan 2 again, with its whole series)
    if change is _move_a_slice_out:
        assert len(one[1][2]) == 10  # the moved slice is in scan 2's series
    if change is _truncated_copy_out:
        assert any("cut.dcm" in w for w in one[0]["scans"][2]["warnings"])
    if change in (_slice_into_next_folder, _empty_folder, _no_dicom_in_folder):
        assert one[0] == "ManifestError"
        assert taken == [False]  # the whole study indexed first, as in one process
    if change is _two_scans_one_series:  # found once the whole study is indexed, as always
        assert "same series" in one[1]
        assert taken == ["raised"]
    if change is _single_slice:  # measuring that folder fails, in the worker
        assert "single slice" in one[1]
        assert taken == ["raised"]


def test_scans_without_folders_of_their_own_are_not_split(small_sweep: WrittenStudy) -> None:
    study = load_study(small_sweep.root)
    files = [str(p) for p in sorted(small_sweep.root.rglob("*")) if p.is_file()]
    split = files_by_scan_folder(study, files)
    assert split is not None
    per_scan, rest = split
    assert [len(f) for f in per_scan] == [10] * 5
    assert sorted(Path(f).name for f in rest) == ["study.toml", "truth.json"]
    first = study.scans[0]
    nested = replace(study, scans=(first, replace(first, path=".")))  # "." holds scan_00 too
    assert files_by_scan_folder(nested, files) is None
    by_number = replace(study, scans=(replace(first, path=None, series_number=1),))
    assert files_by_scan_folder(by_number, files) is None


_BLAS_THREADS = """
import os, sys
for name in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "OMP_NUM_THREADS"):
    os.environ.pop(name, None)
os.environ.update(dict(v.split("=", 1) for v in sys.argv[2:]))
if sys.argv[1] == "limit":
    from needlect.workers import one_blas_thread
    one_blas_thread()
import numpy as np
np.linalg.svd(np.ones((3, 3)))  # the library is loaded and has run
print(os.environ.get("OPENBLAS_NUM_THREADS"), len(os.listdir("/proc/self/task")))
"""


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="counts threads in /proc")
def test_one_blas_thread_keeps_numpys_blas_from_starting_threads() -> None:
    """numpy's OpenBLAS starts a thread per core when it loads (they spun beside the scan
    workers and halved a calibration's throughput); loaded after one_blas_thread it starts none,
    and a setting already in the environment is kept."""

    def threads(*args: str) -> tuple[str, int]:
        out = subprocess.run(
            [sys.executable, "-c", _BLAS_THREADS, *args], capture_output=True, text=True, check=True
        ).stdout.split()
        return out[0], int(out[1])

    assert threads("limit") == ("1", 1)
    if workers.default_workers() > 1:
        assert threads("free")[1] > 1  # the default this guards against
        assert threads("limit", "OPENBLAS_NUM_THREADS=2") == ("2", 2)


def test_the_needlect_command_limits_blas_before_anything_imports_numpy() -> None:
    """``needlect`` (cli.run) sets the BLAS thread count before the command runs; the command
    here, --version, imports no numpy, so nothing has loaded a BLAS before the setting."""
    code = (
        "import os, sys\n"
        "os.environ.pop('OPENBLAS_NUM_THREADS', None)\n"
        "sys.argv = ['needlect', '--version']\n"
        "def report(*_):\n"
        "    print(os.environ.get('OPENBLAS_NUM_THREADS'), 'numpy' in sys.modules, flush=True)\n"
        "os._exit = report  # run() leaves through it\n"
        "from needlect.app import cli\n"
        "try:\n"
        "    cli.run()\n"
        "except SystemExit:\n"
        "    report()\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.split()[-2:] == ["1", "False"]
