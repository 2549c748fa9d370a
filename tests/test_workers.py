"""Worker processes for one study (needlect.workers): same results, any number of workers."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest
from conftest import WrittenStudy

from needlect import workers
from needlect.pipeline import calibrate_study, input_files, scan_warnings
from needlect.report import sha256_file


@pytest.mark.parametrize(("n", "k"), [(0, 3), (1, 3), (5, 2), (7, 3), (10, 4), (3, 8)])
def test_chunked_keeps_every_item_once_in_order_in_near_equal_pieces(n: int, k: int) -> None:
    items = list(range(n))
    chunks = workers.chunked(items, k)
    assert [x for c in chunks for x in c] == items
    assert len(chunks) <= k and all(chunks)
    if chunks:
        sizes = [len(c) for c in chunks]
        assert max(sizes) - min(sizes) <= 1


def _comparable(study_dir: Path, n_workers: int) -> list[tuple[object, ...]]:
    result = calibrate_study(study_dir, workers=n_workers)
    assert result.fit is not None
    rows: list[tuple[object, ...]] = [(result.fit.theta_r_deg, result.fit.slope)]
    for s in result.scans:
        m = s.measurement
        assert m is not None
        warnings = tuple(scan_warnings(s))
        rows.append((s.scan.key, m.z_ct_mm, m.slice_index, tuple(m.tip_mm), warnings))
    return rows


def test_two_workers_give_exactly_the_one_process_result(small_sweep: WrittenStudy) -> None:
    if not workers.can_fork():
        pytest.skip("no forked workers here (not POSIX, or other threads are running)")
    assert _comparable(small_sweep.root, 2) == _comparable(small_sweep.root, 1)


def test_input_hashes_taken_by_the_workers_are_the_files_sha256(small_sweep: WrittenStudy) -> None:
    result = calibrate_study(small_sweep.root, workers=2)
    digests = {f: d for s in result.scans for f, d in s.input_sha256}
    assert sorted(digests) == input_files(result)
    for f in list(digests)[:5]:
        assert digests[f] == sha256_file(f)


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
