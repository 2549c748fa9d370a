"""``needlect batch``: discovery, per-study results, summary table, failures, resume, executors."""

from __future__ import annotations

import csv
import json
import os
import re
import shutil
from pathlib import Path

import pytest

from needlect.app.batch import plan, pool
from needlect.app.batch.plan import find_studies, plan_jobs
from needlect.app.batch.pool import run_batch
from needlect.app.batch.study import STATE_NAME
from needlect.app.batch.summary import SUMMARY_COLUMNS, BatchResult, StudyOutcome, write_summary
from needlect.app.cli import main
from needlect.synth.study import StudyWriteOptions, write_study
from needlect.synth.sweep import offset_sweep_plan

THETA_R_DEG = (-6.0, -12.0)


def _tiny_sweep(root: Path, theta_r_deg: float, seed: int) -> Path:
    """A 3-scan offset sweep, 128x128 px of 1.8 mm, 8 slices (fast to write and to calibrate)."""
    plan = offset_sweep_plan(
        theta_r_deg,
        rows=128,
        cols=128,
        pixel_mm=1.8,
        n_slices=8,
        y_w_mm=(0.0, 60.0, 120.0),
        seed=seed,
    )
    return write_study(plan, root, StudyWriteOptions(seed=seed)).root


@pytest.fixture(scope="module")
def archive_src(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An archive: two good sweeps (nested), one invalid manifest, one unfittable sweep."""
    root = tmp_path_factory.mktemp("archive") / "archive"
    _tiny_sweep(root / "site_a" / "sweep_1", THETA_R_DEG[0], 1)
    _tiny_sweep(root / "site_b" / "sweep_2", THETA_R_DEG[1], 2)
    bad = root / "site_b" / "broken"
    bad.mkdir(parents=True)
    (bad / "study.toml").write_text('kind = "offset-sweep"\n', encoding="utf-8")
    # every scan at the same y_W: a manifest no sweep can be fitted from, refused (exit 2)
    flat = shutil.copytree(root / "site_a" / "sweep_1", root / "site_c" / "flat_sweep")
    text = (flat / "study.toml").read_text(encoding="utf-8")
    lines = ["y_w_mm = 0.0" if line.startswith("y_w_mm") else line for line in text.splitlines()]
    (flat / "study.toml").write_text("\n".join(lines) + "\n", encoding="utf-8")
    # a compensated position check (verified, not calibrated)
    check = root / "site_c" / "position_check"
    args = ["synth", str(check), "--kind", "position-check", "--compensated"]
    args += ["--rows", "128", "--cols", "128", "--pixel-mm", "1.8", "--slices", "10"]
    assert main([*args, "--stop", "20", "--step", "20"]) == 0
    return root


@pytest.fixture(scope="module")
def ran(archive_src: Path, tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int]:
    """The archive copied and batched once in-process (``--jobs 1``); returns (root, exit)."""
    root = tmp_path_factory.mktemp("ran") / "archive"
    shutil.copytree(archive_src, root)
    code = main(["batch", str(root), "--jobs", "1"])
    return root, code


def _rows(out: Path) -> dict[str, dict[str, str]]:
    with (out / "summary.csv").open(encoding="utf-8") as fh:
        return {r["path"]: r for r in csv.DictReader(fh)}


def test_find_studies_prunes_studies_hidden_and_excluded(tmp_path: Path) -> None:
    for d in ("a", "a/inner", "b/c", ".hidden/d", "out/e"):
        (tmp_path / d).mkdir(parents=True)
        (tmp_path / d / "study.toml").write_text("", encoding="utf-8")
    found = find_studies(tmp_path, exclude=[tmp_path / "out"])
    assert [p.relative_to(tmp_path).as_posix() for p in found] == ["a", "b/c"]


def test_find_studies_root_itself_and_missing(tmp_path: Path) -> None:
    (tmp_path / "study.toml").write_text("", encoding="utf-8")
    assert find_studies(tmp_path) == [tmp_path]
    assert plan.study_key(tmp_path, tmp_path) == tmp_path.name
    assert main(["batch", str(tmp_path / "nope")]) == 2


def test_batch_rows_and_exit_code(ran: tuple[Path, int]) -> None:
    root, code = ran
    out = root / "needlect-batch"
    assert code == 2  # two invalid studies
    rows = _rows(out)
    assert sorted(rows) == [
        "site_a/sweep_1",
        "site_b/broken",
        "site_b/sweep_2",
        "site_c/flat_sweep",
        "site_c/position_check",
    ]
    for key, truth in zip(("site_a/sweep_1", "site_b/sweep_2"), THETA_R_DEG, strict=True):
        r = rows[key]
        assert r["status"] == "ok" and r["exit_code"] == "0" and r["error"] == ""
        theta = float(r["theta_r_deg"])
        lo, hi = float(r["theta_r_ci95_lo_deg"]), float(r["theta_r_ci95_hi_deg"])
        assert lo <= theta <= hi
        assert abs(theta - truth) < 0.5
        assert r["verdict"] in ("pass", "fail") and r["kind"] == "offset-sweep"
        assert r["n_scans"] == "3" and r["n_failed_scans"] == "0"
        assert r["result"] == f"{key}/calibration.json"
        doc = json.loads((out / r["result"]).read_text())
        assert float(r["step_scale"]) == doc["motion_check"]["step_scale"]
        assert abs(float(r["step_scale"]) - 1.0) < 0.02  # the synthetic robot's steps are exact
        sweep = float(r["sweep_angle_error_deg"])
        assert sweep == doc["sweep_direction"]["angle_error_deg"] and 0.0 <= sweep < 0.5
    assert rows["site_b/broken"]["status"] == "invalid"
    assert "no [[scan]]" in rows["site_b/broken"]["error"]
    flat = rows["site_c/flat_sweep"]
    assert flat["status"] == "invalid" and flat["exit_code"] == "2"
    assert flat["theta_r_deg"] == "" and "y_W" in flat["error"]
    check = rows["site_c/position_check"]
    assert check["kind"] == "position-check" and check["status"] == "ok"
    assert check["theta_r_deg"] == "" and check["step_scale"] == ""
    assert check["sweep_angle_error_deg"] == ""
    assert check["verdict"] == "pass"
    assert 0.0 <= float(check["max_position_error_mm"]) < 2.5
    assert check["result"] == "site_c/position_check/verification.json"
    doc = json.loads((root / "needlect-batch" / check["result"]).read_text())
    assert doc["kind"] == "position-check" and doc["within_tolerance"] is True


def test_batch_result_is_the_calibrate_json(ran: tuple[Path, int]) -> None:
    from needlect.app.pipeline import calibrate_study
    from needlect.outputs.report import result_record

    root, _ = ran
    doc = json.loads((root / "needlect-batch/site_a/sweep_1/calibration.json").read_text())
    direct = result_record(calibrate_study(root / "site_a" / "sweep_1"))
    assert doc["theta_r_deg"] == pytest.approx(direct["theta_r_deg"], abs=1e-12)
    assert set(doc) == set(direct)
    assert [s["z_ct_mm"] for s in doc["scans"]] == pytest.approx(
        [s["z_ct_mm"] for s in direct["scans"]]
    )
    assert doc["provenance"]["input_xxh3_128"]  # every DICOM input hashed
    assert len(doc["provenance"]["input_xxh3_128"]) == 3 * 8


def test_parquet_matches_csv(ran: tuple[Path, int]) -> None:
    import pyarrow.parquet as pq

    root, _ = ran
    out = root / "needlect-batch"
    table = pq.read_table(out / "summary.parquet").to_pylist()
    assert [r["path"] for r in table] == sorted(_rows(out))
    by = {r["path"]: r for r in table}
    assert by["site_b/broken"]["theta_r_deg"] is None
    assert by["site_a/sweep_1"]["theta_r_deg"] == pytest.approx(
        float(_rows(out)["site_a/sweep_1"]["theta_r_deg"])
    )
    assert by["site_c/flat_sweep"]["exit_code"] == 2


def test_resume_skips_unchanged_and_reruns_changed(
    archive_src: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    root = tmp_path / "archive"
    shutil.copytree(archive_src / "site_a", root / "site_a")
    shutil.copytree(archive_src / "site_b" / "sweep_2", root / "site_b" / "sweep_2")
    out = tmp_path / "results"
    _, jobs = plan_jobs(root, out)
    first = run_batch(jobs, n_jobs=1)
    assert first.exit_code == 0 and not any(o.skipped for o in first.outcomes)
    result_json = out / "site_a/sweep_1/calibration.json"
    mtime = result_json.stat().st_mtime_ns

    again = run_batch(plan_jobs(root, out)[1], n_jobs=1)
    assert [o.skipped for o in again.outcomes] == [True, True]
    assert again.outcomes[0].theta_r_deg == first.outcomes[0].theta_r_deg
    assert result_json.stat().st_mtime_ns == mtime  # not rewritten

    # touching one DICOM file of sweep_2 (new mtime) reruns that study only
    dcm = next(p for p in (root / "site_b/sweep_2").rglob("*") if p.is_file() and not p.suffix)
    st = dcm.stat()
    os.utime(dcm, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
    third = run_batch(plan_jobs(root, out)[1], n_jobs=1)
    assert [o.skipped for o in third.outcomes] == [True, False]

    # a killed batch leaves no state for the study it was on: it is redone
    (out / "site_a/sweep_1" / STATE_NAME).unlink()
    fourth = run_batch(plan_jobs(root, out)[1], n_jobs=1)
    assert [o.skipped for o in fourth.outcomes] == [False, True]

    # another needlect version or other options rerun; --force reruns everything
    monkeypatch.setattr(plan, "__version__", "999.0")
    assert not any(o.skipped for o in run_batch(plan_jobs(root, out)[1], n_jobs=1).outcomes)
    forced = run_batch(plan_jobs(root, out, force=True)[1], n_jobs=1)
    assert not any(o.skipped for o in forced.outcomes)
    by_method = run_batch(plan_jobs(root, out, method="paper")[1], n_jobs=1)
    assert not any(o.skipped for o in by_method.outcomes)


def test_unchanged_studies_are_skipped_before_any_worker_starts(
    archive_src: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # a worker pool takes longer to start than an unchanged archive takes to check: the checks
    # happen in the batch's own process, and only the studies that changed go to workers
    root = tmp_path / "archive"
    shutil.copytree(archive_src / "site_a", root / "site_a")
    shutil.copytree(archive_src / "site_b" / "sweep_2", root / "site_b" / "sweep_2")
    out = tmp_path / "results"
    run_batch(plan_jobs(root, out)[1], n_jobs=1)
    sent: list[list[str]] = []
    real = pool._iter_local

    def spy(jobs: list[plan.StudyJob], n_jobs: int) -> object:
        sent.append([j.key for j in jobs])
        return real(jobs, n_jobs)

    monkeypatch.setattr(pool, "_iter_local", spy)
    done: list[str] = []
    again = run_batch(plan_jobs(root, out)[1], n_jobs=2, on_done=lambda o: done.append(o.path))
    assert [o.skipped for o in again.outcomes] == [True, True]
    assert sent == [] and sorted(done) == ["site_a/sweep_1", "site_b/sweep_2"]
    # one changed study goes to the workers alone, and its row keeps its place
    dcm = next(p for p in (root / "site_b/sweep_2").rglob("*") if p.is_file() and not p.suffix)
    st = dcm.stat()
    os.utime(dcm, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
    third = run_batch(plan_jobs(root, out)[1], n_jobs=2)
    assert sent == [["site_b/sweep_2"]]
    assert [o.path for o in third.outcomes] == ["site_a/sweep_1", "site_b/sweep_2"]
    assert [o.skipped for o in third.outcomes] == [True, False]


def test_unexpected_error_is_a_row_and_is_retried(
    archive_src: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import needlect.app.runs

    root = tmp_path / "archive"
    shutil.copytree(archive_src / "site_a", root / "site_a")

    def boom(*args: object, **kwargs: object) -> None:
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(needlect.app.runs, "calibrate_study", boom)
    res = run_batch(plan_jobs(root)[1], n_jobs=1)
    (row,) = res.outcomes
    assert row.status == "error" and res.exit_code == 1 and "disk on fire" in (row.error or "")
    assert not (root / "needlect-batch/site_a/sweep_1" / STATE_NAME).exists()


def test_process_pool_matches_in_process(ran: tuple[Path, int], tmp_path: Path) -> None:
    root, _ = ran
    out = tmp_path / "pool"
    code = main(["batch", str(root / "site_b"), "--out", str(out), "--jobs", "2"])
    assert code == 2
    pooled, inline = _rows(out), _rows(root / "needlect-batch")
    assert sorted(pooled) == ["broken", "sweep_2"]
    for key in pooled:
        assert pooled[key]["theta_r_deg"] == inline[f"site_b/{key}"]["theta_r_deg"]
        assert pooled[key]["status"] == inline[f"site_b/{key}"]["status"]
        assert pooled[key]["skipped"] == "False"


def test_dask_local_cluster(ran: tuple[Path, int], tmp_path: Path) -> None:
    distributed = pytest.importorskip("distributed")
    import dask

    root, _ = ran
    out = tmp_path / "dask"
    _, jobs = plan_jobs(root, out)
    # Dask's scratch space (its lock files) goes to the test's folder, not /tmp/dask-scratch-space
    scratch = dask.config.set({"temporary-directory": str(tmp_path / "dask-scratch")})
    with (
        scratch,
        distributed.LocalCluster(
            n_workers=1,
            threads_per_worker=1,
            processes=False,
            dashboard_address=None,
            host="127.0.0.1",
            protocol="tcp",  # a real tcp:// address, as --scheduler takes (not inproc://)
        ) as cluster,
    ):
        assert cluster.scheduler_address.startswith("tcp://127.0.0.1:")
        seen: list[str] = []
        res = run_batch(
            jobs, scheduler=cluster.scheduler_address, on_done=lambda o: seen.append(o.path)
        )
    assert sorted(seen) == sorted(j.key for j in jobs)
    assert res.exit_code == 2
    inline = _rows(root / "needlect-batch")
    for o in res.outcomes:
        assert o.status == inline[o.path]["status"]
        assert ("" if o.theta_r_deg is None else repr(o.theta_r_deg)) == inline[o.path][
            "theta_r_deg"
        ] or float(inline[o.path]["theta_r_deg"]) == o.theta_r_deg


def test_bad_scheduler_is_invalid_input(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(pool, "DASK_CONNECT_TIMEOUT_S", 0.5)
    (tmp_path / "s").mkdir()
    (tmp_path / "s" / "study.toml").write_text("", encoding="utf-8")
    assert main(["batch", str(tmp_path), "--scheduler", "tcp://127.0.0.1:9"]) == 2


def test_summary_roundtrip_and_exit_precedence(tmp_path: Path) -> None:
    rows = [
        StudyOutcome("a", "offset-sweep", "ok", 0, theta_r_deg=-1.5),
        StudyOutcome("b", None, "failed", 3, error="no needle"),
    ]
    csv_path, pq_path = write_summary(tmp_path, rows)
    assert csv_path.read_text().splitlines()[0].split(",") == list(SUMMARY_COLUMNS)
    assert pq_path.is_file()
    assert StudyOutcome.from_row(rows[1].to_row()) == rows[1]
    assert BatchResult(rows).exit_code == 3
    assert BatchResult([*rows, StudyOutcome("c", None, "invalid", 2)]).exit_code == 2
    assert BatchResult(rows[:1]).exit_code == 0
    assert not list(tmp_path.glob(".*.tmp"))


def test_rrd_per_study(archive_src: Path, tmp_path: Path) -> None:
    pytest.importorskip("rerun")
    root = tmp_path / "archive"
    shutil.copytree(archive_src / "site_a", root / "site_a")
    (row,) = run_batch(plan_jobs(root, rrd=True)[1], n_jobs=1).outcomes
    rrd = root / "needlect-batch/site_a/sweep_1/calibration.rrd"
    assert row.status == "ok" and rrd.is_file() and rrd.stat().st_size > 1000
    state = json.loads((rrd.parent / STATE_NAME).read_text())
    assert state["written"] == ["calibration.json", "calibration.mrk.json", "calibration.rrd"]
    # the recording is part of what was asked for: deleting it reruns the study
    rrd.unlink()
    (again,) = run_batch(plan_jobs(root, rrd=True)[1], n_jobs=1).outcomes
    assert not again.skipped and rrd.is_file()


def _run_on_a_terminal(args: list[str], *, interrupt_after: str | None = None) -> tuple[int, str]:
    """Run the CLI with stderr on a pseudo-terminal (as a user at a console sees it); returns
    the exit code and everything written to the terminal.  ``interrupt_after``: send SIGINT (a
    Ctrl-C) once text matching this regular expression has appeared."""
    import fcntl
    import pty
    import signal
    import struct
    import subprocess
    import sys
    import termios
    import time

    master, slave = pty.openpty()
    # a terminal of 30 x 160 characters (a new pty has none, and tqdm would draw nothing)
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 30, 160, 0, 0))
    proc = subprocess.Popen(
        [sys.executable, "-m", "needlect", *args],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=slave,
        start_new_session=True,  # its own process group, as a shell job has
    )
    os.close(slave)
    chunks: list[bytes] = []
    interrupted = False
    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        try:
            data = os.read(master, 4096)
        except OSError:  # the child closed the terminal
            break
        if not data:
            break
        chunks.append(data)
        text = b"".join(chunks).decode(errors="replace")
        if (
            interrupt_after is not None
            and not interrupted
            and re.search(interrupt_after, text) is not None
        ):
            os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C reaches the whole job, workers too
            interrupted = True
    code = proc.wait(timeout=120)
    os.close(master)
    return code, b"".join(chunks).decode(errors="replace")


def test_batch_shows_a_progress_bar_with_eta_on_a_terminal(
    archive_src: Path, tmp_path: Path
) -> None:
    root = tmp_path / "archive"
    shutil.copytree(archive_src / "site_a", root / "site_a")
    shutil.copytree(archive_src / "site_b" / "sweep_2", root / "site_b" / "sweep_2")
    code, text = _run_on_a_terminal(["batch", str(root), "--jobs", "1"])
    assert code == 0, text
    assert "studies:" in text and "2/2" in text and "100%" in text
    assert "<" in text  # [elapsed<remaining]
    assert "study/s" in text or "s/study" in text  # the rate


def test_calibrate_shows_a_progress_bar_on_a_terminal(archive_src: Path, tmp_path: Path) -> None:
    study = archive_src / "site_a" / "sweep_1"
    code, text = _run_on_a_terminal(["calibrate", str(study), "--out", str(tmp_path / "o")])
    assert code == 0, text
    assert "scans:" in text and "3/3" in text


def test_ctrl_c_stops_the_batch_without_half_written_results(
    archive_src: Path, tmp_path: Path
) -> None:
    """Ctrl-C after the first study: exit 130, the studies done are whole, the rest have no
    result, and the next run picks up where it stopped."""
    root = tmp_path / "archive"
    for i in range(8):
        shutil.copytree(archive_src / "site_a" / "sweep_1", root / f"s{i}")
    out = tmp_path / "out"
    # the first count of studies done that the bar shows: a bar redrawn at most every tenth of
    # a second may go from 0/8 straight to 2/8
    shown = r"\b([1-8])/8\b"
    code, text = _run_on_a_terminal(
        ["batch", str(root), "--out", str(out), "--jobs", "2"], interrupt_after=shown
    )
    assert code == 130, text
    assert "interrupted" in text and "Traceback" not in text
    first = re.search(shown, text)
    assert first is not None
    n_shown = int(first.group(1))
    results = sorted(out.glob("s*/calibration.json"))
    # the studies shown done, and the two being measured when Ctrl-C came (one more if another
    # finished while the signal was on its way); none of the studies still waiting
    assert 1 <= len(results) <= n_shown + 3, (len(results), n_shown)
    for r in results:
        json.loads(r.read_text())  # whole
    assert not [p for p in out.rglob("*.tmp")]
    # a study's state is written last, so one whose result was written as Ctrl-C came may have
    # none: it is redone, the ones with a state are skipped (the one shown done has its state)
    states = sorted(out.glob(f"s*/{STATE_NAME}"))
    assert 1 <= len(states) <= len(results)
    again = run_batch(plan_jobs(root, out)[1], n_jobs=1)
    assert sum(o.skipped for o in again.outcomes) == len(states)
    assert again.exit_code == 0
    assert len(sorted(out.glob("s*/calibration.json"))) == 8


def test_long_errors_are_cut_at_a_word_and_shown_whole_below() -> None:
    from needlect.app.batch.summary import ERROR_COLUMN_CHARS, format_outcomes

    error = (
        "study.toml: scan 3: series_number = 99 matches no series; the series found are 1, 2 "
        "and 4 (see needlect inspect)"
    )
    text = format_outcomes(
        [
            StudyOutcome("site_a/sweep_9", "offset-sweep", "invalid", 2, error=error),
            StudyOutcome("site_b/sweep_1", "offset-sweep", "invalid", 2, error="too short"),
        ]
    )
    row = next(line for line in text.splitlines() if line.startswith("site_a/sweep_9"))
    shown = row.split("  ")[-1].strip()
    assert shown.endswith(" …") and len(shown) <= ERROR_COLUMN_CHARS
    assert error.startswith(shown[:-2]) and error[len(shown) - 2] in " ;,"  # cut at a word's end
    assert f"  site_a/sweep_9: {error}" in text.splitlines()
    assert "site_b/sweep_1: too short" not in text  # an error the table shows whole is not repeated


def test_n_warnings_counts_problems_not_the_informational_notes(ran: tuple[Path, int]) -> None:
    """A needle clipped at 3071 HU (every scan of these sweeps) is a note, not a warning: the
    summary's ``n_warnings`` is the count of each result's warnings that are not its notes."""
    root, _ = ran
    rows = _rows(root / "needlect-batch")
    clipped = 0
    for key in ("site_a/sweep_1", "site_b/sweep_2", "site_c/position_check"):
        doc = json.loads((root / "needlect-batch" / rows[key]["result"]).read_text())
        notes = sum(len(s["notes"]) for s in doc["scans"])
        problems = sum(len(s["warnings"]) for s in doc["scans"]) - notes
        assert int(rows[key]["n_warnings"]) == problems + len(doc.get("warnings") or [])
        clipped += notes
    assert clipped > 0, "the archive's needles are clipped, so the count leaves notes out"


def test_the_table_keeps_its_columns_and_says_each_error_once(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A missing value sits where its column's values do (a text column's at the left); the
    error column drops the study's own folder (its row names it); an error of several lines is
    shown whole once, below the table, its lines indented under its study, not again after
    the totals."""
    root = tmp_path / "archive"
    bad = root / "site_a" / "two_problems"
    bad.mkdir(parents=True)
    (bad / "study.toml").write_text(
        'kind = "offset-sweep"\n[[scan]]\npath = "a"\ny_w_mm = 0.0\n'
        '[[scan]]\npath = "b"\ny_w_mm = 10.0\n[[scan]]\npath = "c"\ny_w_mm = 20.0\n',
        encoding="utf-8",
    )
    empty = root / "site_b" / "empty"
    empty.mkdir(parents=True)
    (empty / "study.toml").write_text('kind = "offset-sweep"\n', encoding="utf-8")
    _tiny_sweep(root / "site_c" / "sweep", THETA_R_DEG[0], 1)
    assert main(["batch", str(root), "--jobs", "1"]) == 2
    out = capsys.readouterr().out
    lines = out.splitlines()
    header, rule = lines[0], lines[1]
    starts = [0] + [k + 2 for k in range(len(rule) - 1) if rule[k : k + 2] == "  "]
    kind_at = starts[1]
    by_study = {line.split()[0]: line for line in lines[2:5]}
    assert by_study["site_c/sweep"][kind_at:].startswith("offset-sweep")
    assert by_study["site_b/empty"][kind_at:].startswith("- ")  # no kind: at the column's left
    error_at = header.index("error")
    assert by_study["site_b/empty"][error_at:] == "study.toml: no [[scan]] entries"
    assert by_study["site_a/two_problems"][error_at:].startswith("study.toml: 3 problems:")
    # the three problems, whole and once, each on its own indented line
    for scan in ("#1", "#2", "#3"):
        found = [line for line in lines if f"[[scan]] {scan}" in line and "does not exist" in line]
        assert len(found) == 1 and found[0].startswith("      "), found
    assert out.count("no [[scan]] entries") == 1
    assert "  site_a/two_problems: invalid" in lines and "  site_b/empty: invalid" in lines
