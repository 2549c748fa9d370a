"""Run many hostile CLI commands cheaply, each in its own forked process, and measure each one.

:func:`run_hostile` starts one fresh interpreter (this file as a script) that imports needlect
once and then forks a child per command: the child caps its address space (``RLIMIT_AS``: a
runaway allocation fails instead of taking the machine), runs ``needlect.app.cli.main(argv)`` with
stdout and stderr in files, and leaves with its exit code; an exception escaping ``main`` is
printed as a traceback and exits 1, as the command would.  The parent collects each child's exit
code, its peak RSS (``wait4``'s ``ru_maxrss``, the child's own) and kills a child that runs past
the timeout.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

#: Address space a child may add to what the runner already holds (bytes).
CHILD_AS_HEADROOM_BYTES = 3 << 30


@dataclass(frozen=True)
class Outcome:
    """One hostile command's answer."""

    argv: tuple[str, ...]
    returncode: int
    stdout: str
    stderr: str
    peak_rss_bytes: int
    timed_out: bool

    def describe(self) -> str:
        return (
            f"\n--- argv {self.argv}\n--- exit {self.returncode}, peak RSS "
            f"{self.peak_rss_bytes / 2**20:.0f} MiB, timed out {self.timed_out}"
            f"\n--- stdout\n{self.stdout[-2000:]}\n--- stderr\n{self.stderr[-3000:]}"
        )


def run_hostile(
    commands: list[list[str]], workdir: Path, *, timeout_s: float = 120.0
) -> list[Outcome]:
    """Run every ``needlect`` command (argv after ``needlect``) and return their outcomes."""
    workdir.mkdir(parents=True, exist_ok=True)
    spec = {"commands": commands, "workdir": str(workdir), "timeout_s": timeout_s}
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    proc = subprocess.run(
        [sys.executable, __file__],
        input=json.dumps(spec),
        capture_output=True,
        text=True,
        check=False,
        env=env,
        timeout=timeout_s * len(commands) + 120,
    )
    if proc.returncode != 0:
        raise AssertionError(f"the hostile runner failed:\n{proc.stderr}")
    return [Outcome(**{**o, "argv": tuple(o["argv"])}) for o in json.loads(proc.stdout)]


def _vm_size_bytes() -> int:
    with Path("/proc/self/status").open(encoding="ascii") as fh:
        for line in fh:
            if line.startswith("VmSize:"):
                return int(line.split()[1]) * 1024
    return 0


def _child(argv: list[str], out: Path, err: Path) -> None:  # pragma: no cover (forked)
    import resource
    import traceback

    code = 1
    try:
        limit = _vm_size_bytes() + CHILD_AS_HEADROOM_BYTES
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))
        sys.stdout = out.open("w", encoding="utf-8")
        sys.stderr = err.open("w", encoding="utf-8")
        from needlect.app.cli import main

        code = main(argv)
    except BaseException:
        traceback.print_exc()
        code = 1
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(code)


def _serve() -> None:  # pragma: no cover (a separate process)
    import signal
    import time

    spec = json.load(sys.stdin)
    # imported once, before the forks

    workdir = Path(spec["workdir"])
    results = []
    for k, argv in enumerate(spec["commands"]):
        out, err = workdir / f"{k}.out", workdir / f"{k}.err"
        pid = os.fork()
        if pid == 0:
            _child(argv, out, err)
        deadline = time.monotonic() + spec["timeout_s"]
        timed_out = False
        while True:
            wpid, status, usage = os.wait4(pid, os.WNOHANG)
            if wpid:
                break
            if time.monotonic() > deadline:
                timed_out = True
                os.kill(pid, signal.SIGKILL)
                _, status, usage = os.wait4(pid, 0)
                break
            time.sleep(0.02)
        code = os.waitstatus_to_exitcode(status)
        results.append(
            {
                "argv": argv,
                "returncode": code,
                "stdout": out.read_text(encoding="utf-8", errors="replace"),
                "stderr": err.read_text(encoding="utf-8", errors="replace"),
                "peak_rss_bytes": usage.ru_maxrss * 1024,
                "timed_out": timed_out,
            }
        )
    json.dump(results, sys.stdout)


if __name__ == "__main__":
    _serve()
