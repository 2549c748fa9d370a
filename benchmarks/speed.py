"""Speed and memory of ``needlect calibrate`` vs a newcomer's pydicom loop; batch throughput.

Run once (the machine is shared; do not loop it)::

    .venv/bin/python benchmarks/speed.py                 # study in /tmp/needlect-bench
    .venv/bin/python benchmarks/speed.py --skip-batch    # only the calibrate table

It generates (once, outside the repo) an offset-sweep study of 11 scans of 512x512x40
(uncompressed explicit VR little endian) with ``needlect synth``, warms the page cache, and prints:

1. **calibrate vs naive read**: the naive loop (``pydicom.dcmread`` + ``pixel_array`` + rescale of
   every file, timed inside its process after its imports) against the whole ``needlect
   calibrate`` process (a subprocess: start-up and imports included, no ``--rrd``); the ratio
   (target <= 1.0, goal 0.7) and each process's peak RSS (``getrusage(RUSAGE_CHILDREN)`` of a
   helper that runs only that process);
2. **where the time goes**: the stages of one calibration in-process (imports measured in a fresh
   interpreter), and the top functions of a cProfile run;
3. **batch throughput**: ``needlect batch --force`` on copies of a 256x256x40 study at
   ``--jobs 1`` and ``--jobs 2`` (studies per minute).
"""

from __future__ import annotations

import argparse
import compileall
import cProfile
import io
import json
import os
import pstats
import shutil
import subprocess
import sys
import time
from pathlib import Path

PY = sys.executable
NEEDLECT = [PY, "-m", "needlect"]

NAIVE = """
import sys, time
from pathlib import Path
import numpy as np, pydicom
t0 = time.perf_counter()
n = 0
for p in sorted(Path(sys.argv[1]).rglob("*")):
    if not p.is_file() or p.suffix in (".toml", ".json"):
        continue
    ds = pydicom.dcmread(p)
    hu = ds.pixel_array.astype(np.float32) * float(ds.RescaleSlope) + float(ds.RescaleIntercept)
    n += 1
print(time.perf_counter() - t0, n)
"""

# Runs one command and reports its wall time, its CPU seconds and the peak RSS of its process
# tree's largest member (getrusage of the waited-for children: ru_maxrss, KiB on Linux); with
# PSS=1 in the environment also the peak of the tree's summed PSS (proportional set size: shared
# pages split between the processes sharing them, so forked workers are not counted twice),
# sampled every 20 ms from /proc.  The sampler walks /proc and the tree's smaps on the cores the
# command runs on (it slowed a two-worker calibration by 0.1-0.15 s, 8-12 %, and the naive
# single-core loop hardly at all), so the timed runs go without it and the PSS comes from runs of
# their own.
RUNNER = """
import json, os, resource, subprocess, sys, threading, time

def tree(root):
    kids = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            kids.setdefault(ppid, []).append(int(d))
    out, todo = [], [root]
    while todo:
        p = todo.pop()
        out.append(p)
        todo.extend(kids.get(p, []))
    return out

def pss_kib(pid):
    try:
        with open(f"/proc/{pid}/smaps_rollup") as f:
            for line in f:
                if line.startswith("Pss:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return 0

peak = [0]
t0 = time.perf_counter()
p = subprocess.Popen(sys.argv[1:], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
def sample():
    while p.poll() is None:
        peak[0] = max(peak[0], sum(pss_kib(q) for q in tree(p.pid)))
        time.sleep(0.02)
th = threading.Thread(target=sample, daemon=True)
if os.environ.get("PSS") == "1":
    th.start()
out, err = p.communicate()
wall = time.perf_counter() - t0
if th.is_alive():
    th.join()
ru = resource.getrusage(resource.RUSAGE_CHILDREN)
print(json.dumps({"wall": wall, "rss_kib": ru.ru_maxrss, "pss_kib": peak[0],
                  "cpu": ru.ru_utime + ru.ru_stime, "rc": p.returncode, "out": out[-400:],
                  "err": err[-2000:]}))
"""


def run_measured(cmd: list[str], *, pss: bool = False) -> dict[str, object]:
    """Run ``cmd`` under the helper; returns wall s, CPU s, peak RSS (KiB), with ``pss`` the
    tree's peak PSS (KiB; else 0), the exit code and the output tails."""
    env = {**os.environ, "PSS": "1" if pss else "0"}
    out = subprocess.run(
        [PY, "-c", RUNNER, *cmd], capture_output=True, text=True, check=True, env=env
    )
    result: dict[str, object] = json.loads(out.stdout)
    return result


def ensure_study(path: Path, rows: int, slices: int, pixel_mm: float = 0.8) -> Path:
    """Generate the benchmark study once (kept between runs)."""
    if (path / "study.toml").is_file():
        return path
    cmd = [*NEEDLECT, "synth", str(path), "--rows", str(rows), "--cols", str(rows)]
    cmd += ["--pixel-mm", str(pixel_mm)]
    cmd += ["--slices", str(slices), "--transfer-syntax", "explicit", "--seed", "7", "--force"]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return path


def warm(path: Path) -> None:
    """Read every file once so both contenders see a warm page cache."""
    for p in path.rglob("*"):
        if p.is_file():
            p.read_bytes()


def table(headers: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(headers)]
    line = "  ".join(h.ljust(w) for h, w in zip(headers, widths, strict=True))
    sep = "  ".join("-" * w for w in widths)
    body = ["  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    return "\n".join([line, sep, *body])


def _mb(kib: object) -> str:
    return f"{int(kib) / 1024:.0f}"  # type: ignore[call-overload]


def bench_calibrate(study: Path, out: Path, repeats: int) -> None:
    """The naive loop and ``needlect calibrate`` (all cores, and ``--jobs 1``), each run
    ``repeats`` times alternately; the fastest run of each is shown (the machine is shared)."""
    warm(study)
    commands = {
        "naive": [PY, "-c", NAIVE, str(study)],
        "cal": [*NEEDLECT, "calibrate", str(study), "--out", str(out / "cal")],
        "cal1": [*NEEDLECT, "calibrate", str(study), "--out", str(out / "cal1"), "--jobs", "1"],
    }
    runs: dict[str, list[dict[str, object]]] = {key: [] for key in commands}
    for _ in range(repeats):
        for key, cmd in commands.items():
            r = run_measured(cmd)
            if key != "naive" and r["rc"] not in (0, 3):
                raise SystemExit(f"needlect calibrate failed: {r['err']}")
            runs[key].append(r)
    # the memory: one more run of each with the PSS sampler (not timed)
    pss = {key: run_measured(cmd, pss=True)["pss_kib"] for key, cmd in commands.items()}
    naive = min(runs["naive"], key=lambda r: float(str(r["out"]).split()[0]))
    naive_loop_s, n_files = (float(x) for x in str(naive["out"]).split())
    cal = min(runs["cal"], key=lambda r: float(r["wall"]))  # type: ignore[arg-type]
    cal1 = min(runs["cal1"], key=lambda r: float(r["wall"]))  # type: ignore[arg-type]
    cores = len(os.sched_getaffinity(0))
    print(f"\n## needlect calibrate vs naive pydicom read ({int(n_files)} files, {study})\n")
    rows = [
        ["naive read loop (imports excluded)", f"{naive_loop_s:.2f}", "1.00", "", "", ""],
        [
            "naive read process (imports included)",
            f"{float(naive['wall']):.2f}",  # type: ignore[arg-type]
            f"{float(naive['wall']) / naive_loop_s:.2f}",  # type: ignore[arg-type]
            f"{float(naive['cpu']):.2f}",  # type: ignore[arg-type]
            _mb(naive["rss_kib"]),
            _mb(pss["naive"]),
        ],
    ]
    for label, key, r in (
        (f"needlect calibrate ({cores} workers)", "cal", cal),
        ("  ... --jobs 1", "cal1", cal1),
    ):
        wall = float(r["wall"])  # type: ignore[arg-type]
        rows.append(
            [
                label,
                f"{wall:.2f}",
                f"{wall / naive_loop_s:.2f}",
                f"{float(r['cpu']):.2f}",  # type: ignore[arg-type]
                _mb(r["rss_kib"]),
                _mb(pss[key]),
            ]
        )
    print(table(["what", "seconds", "ratio", "CPU s", "peak RSS MB", "peak PSS MB"], rows))
    # the machine's speed drifts within minutes: the ratio within each round (a naive run and the
    # calibrations right after it) is the steadier figure
    for label, key in (("calibrate", "cal"), ("--jobs 1", "cal1")):
        paired = sorted(
            float(c["wall"]) / float(str(n["out"]).split()[0])  # type: ignore[arg-type]
            for n, c in zip(runs["naive"], runs[key], strict=True)
        )
        median = (
            paired[len(paired) // 2]
            if len(paired) % 2
            else 0.5 * sum(paired[len(paired) // 2 - 1 : len(paired) // 2 + 1])
        )
        print(
            f"ratio within each round, {label}: median {median:.2f} "
            f"(range {paired[0]:.2f}-{paired[-1]:.2f} over {len(paired)} rounds)"
        )
    print(
        f"\nfastest of {repeats} runs each; ratio = seconds / naive read loop, target <= 1.0 "
        "(goal 0.7); memory target <= 300 MB.\npeak RSS: the largest single process; peak PSS: "
        "the whole process tree (workers included, shared pages split between them), from one "
        "more run of each (its sampler would slow the timed runs)"
    )


def bench_stages(study: Path) -> None:
    imp = subprocess.run(
        [
            PY,
            "-c",
            "import time; t=time.perf_counter(); import needlect.app.cli, needlect.app.pipeline, "
            "needlect.detect, needlect.io.pixels, needlect.outputs.write, "
            "needlect.outputs.summary, needlect.workers, cv2, cc3d, xxhash; "
            "print(time.perf_counter()-t)",
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    import numpy as np

    from needlect import detect
    from needlect.calibrate import fit_sweep
    from needlect.io import folder, manifest, pixels
    from needlect.io.resolve import resolve_scans
    from needlect.outputs.provenance import digest_file

    stages: dict[str, float] = {
        "imports (fresh interpreter: needlect, numpy, cv2, cc3d, xxhash)": float(imp.stdout)
    }
    t = time.perf_counter()
    st = manifest.load_study(study)
    index = folder.index_folder(st.root)
    stages["index headers (needlect.io.dicomraw)"] = time.perf_counter() - t
    t = time.perf_counter()
    resolved = resolve_scans(st, index.series, index.skipped)
    stages["resolve manifest scans"] = time.perf_counter() - t
    load = det = digest = 0.0
    ys, zs = [], []
    for r in resolved:
        t = time.perf_counter()
        vol = pixels.load_series(r.series)
        load += time.perf_counter() - t
        t = time.perf_counter()
        for f in r.series.files:
            digest_file(f)
        digest += time.perf_counter() - t
        t = time.perf_counter()
        m = detect.measure_needle(vol, ideal_direction=np.array([0.0, 1.0, 0.0]))
        det += time.perf_counter() - t
        ys.append(r.scan.y_w_mm)
        zs.append(m.z_ct_mm)
        del vol
    stages["load volumes (pixel data -> HU)"] = load
    stages["detect + measure needle"] = det
    stages["XXH3-128 digests of the inputs (provenance)"] = digest
    t = time.perf_counter()
    fit_sweep(np.array(ys, dtype=float), np.array(zs, dtype=float))
    stages["fit (eqs. 17-18)"] = time.perf_counter() - t
    total = sum(stages.values())
    print(
        f"\n## where the time goes (one calibration, {len(resolved)} scans, in one process: "
        "CPU seconds; the workers share the per-scan rows)\n"
    )
    print(
        table(
            ["stage", "seconds", "share"],
            [[k, f"{v:.2f}", f"{100 * v / total:.0f} %"] for k, v in stages.items()],
        )
    )
    # the same again under cProfile: the top functions by own time
    prof = cProfile.Profile()
    prof.enable()
    for r in resolved[:3]:
        vol = pixels.load_series(r.series)
        detect.measure_needle(vol, ideal_direction=np.array([0.0, 1.0, 0.0]))
        del vol
    prof.disable()
    buf = io.StringIO()
    pstats.Stats(prof, stream=buf).sort_stats("tottime").print_stats(10)
    lines = [ln for ln in buf.getvalue().splitlines() if ln.strip()]
    start = next(i for i, ln in enumerate(lines) if ln.lstrip().startswith("ncalls"))
    print("\ncProfile of load + detect for 3 scans (top 10 by own time):\n")
    print("\n".join(lines[start : start + 11]))


def bench_batch(base: Path, n_studies: int) -> None:
    src = ensure_study(base / "batch_src", rows=256, slices=40, pixel_mm=1.6)
    root = base / "batch_root"
    if root.exists():
        shutil.rmtree(root)
    for i in range(n_studies):
        shutil.copytree(src, root / f"study_{i:02d}")
    warm(root)
    rows = []
    for jobs in (1, 2):
        out = base / f"batch_out_{jobs}"
        r = run_measured(
            [*NEEDLECT, "batch", str(root), "--out", str(out), "--jobs", str(jobs), "--force"]
        )
        wall = float(r["wall"])  # type: ignore[arg-type]
        rows.append(
            [
                str(jobs),
                str(n_studies),
                f"{wall:.1f}",
                f"{60.0 * n_studies / wall:.1f}",
                # worker processes are reaped by the fork server, not by us: CPU only for 1 job
                f"{float(r['cpu']):.1f}" if jobs == 1 else "-",  # type: ignore[arg-type]
                str(r["rc"]),
            ]
        )
    # the same archive again, unchanged (no --force): every study re-checked and skipped
    computed = min(float(r[2]) for r in rows)
    r = run_measured([*NEEDLECT, "batch", str(root), "--out", str(base / "batch_out_2")])
    wall = float(r["wall"])  # type: ignore[arg-type]
    rows.append(
        [
            "2, unchanged",
            str(n_studies),
            f"{wall:.1f}",
            f"{60.0 * n_studies / wall:.1f}",
            "-",
            str(r["rc"]),
        ]
    )
    print(f"\n## batch throughput ({n_studies} studies of 11 scans 256x256x40, --force)\n")
    print(table(["--jobs", "studies", "seconds", "studies/min", "CPU s", "exit"], rows))
    print(
        f"(CPU s: user+sys at --jobs 1 only; wall time depends on the machine's load; an "
        f"unchanged archive is skipped {computed / wall:.0f}x faster than it is computed)"
    )


def main() -> int:
    from needlect.workers import one_blas_thread

    # the stage table measures in this process what the needlect command does, so with its
    # BLAS setting (before numpy loads); OPENBLAS_NUM_THREADS=2 in the environment measures
    # everything, the command included, with numpy's default of a thread per core instead
    one_blas_thread()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", type=Path, default=Path("/tmp/needlect-bench"))
    ap.add_argument("--batch-studies", type=int, default=6)
    ap.add_argument("--skip-batch", action="store_true")
    ap.add_argument("--skip-profile", action="store_true")
    ap.add_argument("--repeats", type=int, default=3, help="runs of each contender (fastest kept)")
    args = ap.parse_args()
    study = ensure_study(args.base / "sweep_512x512x40", rows=512, slices=40)
    # needlect's bytecode as an installed package has it (an editable install compiles on import,
    # and again in every process where PYTHONDONTWRITEBYTECODE is set); pydicom's is compiled
    import needlect

    compileall.compile_dir(Path(needlect.__file__).parent, quiet=1)
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    blas = os.environ.get("OPENBLAS_NUM_THREADS")
    print(
        f"python {sys.version.split()[0]}; cores: {len(os.sched_getaffinity(0))}; load: {load}; "
        f"OPENBLAS_NUM_THREADS={blas}"
    )
    bench_calibrate(study, args.base, args.repeats)
    if not args.skip_profile:
        bench_stages(study)
    if not args.skip_batch:
        bench_batch(args.base, args.batch_studies)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
