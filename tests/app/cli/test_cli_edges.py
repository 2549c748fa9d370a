"""The command line where a user's way of running it could surprise: options that take the wrong
argument, errors said twice, a viewer without a display, a closed pipe, Ctrl-C, labels."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from needlect.app.cli import _error_line, main
from needlect.errors import (
    EXIT_CLOSED_PIPE,
    EXIT_INTERRUPTED,
    EXIT_INVALID_INPUT,
    EXIT_NO_VIEWER,
    InvalidInputError,
)
from needlect.synth.study import WrittenStudy


@pytest.mark.parametrize(
    ("command", "result"), [("calibrate", "calibration"), ("verify", "verification")]
)
def test_rrd_takes_a_path_and_leaves_the_study_alone(
    small_sweep: WrittenStudy, command: str, result: str, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--rrd`` always takes the recording's path: before the study it takes the study's
    folder, and the error says so and how to write it (nothing is measured or written)."""
    study = str(small_sweep.root)
    assert main([command, "--rrd", study]) == EXIT_INVALID_INPUT
    err = capsys.readouterr().err
    assert err.startswith(f"needlect {command}: error: give STUDY_DIR")
    assert f"--rrd takes the recording's file and took {study}, a folder" in err
    assert f"needlect {command} {study} --rrd {result}.rrd" in err
    assert err.count("error:") == 1 and err.count(f"needlect {command}") == 2  # said, suggested
    assert main([command, study, "--rrd"]) == EXIT_INVALID_INPUT  # no optional path to guess
    assert "argument --rrd: expected one argument" in capsys.readouterr().err


def test_calibrate_without_a_study_says_so_once(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["calibrate"]) == EXIT_INVALID_INPUT
    err = capsys.readouterr().err
    assert err == "needlect calibrate: error: give STUDY_DIR (or --check RESULT.json)\n"


@pytest.mark.parametrize(
    "options",
    [
        ["--no-clutter", "--skin-entry"],  # raised in needlect.synth, which names the command
        ["--background", ".", "--rows", "64"],  # raised in the CLI
    ],
)
def test_an_error_names_its_command_once(
    tmp_path: Path, options: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["synth", str(tmp_path / "out"), *options]) == EXIT_INVALID_INPUT
    err = capsys.readouterr().err
    assert err.startswith("needlect synth: error: ") and err.count("needlect synth") == 1, err
    assert not (tmp_path / "out").exists()


def test_error_line_drops_a_repeated_prefix() -> None:
    line = _error_line("synth", InvalidInputError("needlect synth: --clips: must be >= 0"))
    assert line == "needlect synth: error: --clips: must be >= 0"
    line = _error_line("synth", InvalidInputError("needlect synth --background: no series"))
    assert line == "needlect synth: error: --background: no series"
    line = _error_line("verify", InvalidInputError("needlect synthetic study: bad"))
    assert line == "needlect verify: error: needlect synthetic study: bad"


# --------------------------------------------------------------------------- --spawn, headless
def _headless(monkeypatch: pytest.MonkeyPatch) -> dict[str, str]:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    return {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}


@pytest.fixture(scope="module")
def check_study(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 3-scan uncompensated position check, 128x128 px, 8 slices."""
    out = tmp_path_factory.mktemp("check") / "study"
    args = ["synth", str(out), "--kind", "position-check", "--uncompensated"]
    args += ["--rows", "128", "--cols", "128", "--needle-length-mm", "60"]
    args += ["--stop", "40", "--step", "20", "--slices", "8"]
    assert main(args) == 0
    return out


@pytest.mark.skipif(sys.platform in ("darwin", "win32"), reason="a display is always there")
def test_spawn_without_a_display_writes_the_recording_and_says_how_to_open_it(
    small_sweep: WrittenStudy,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """``--spawn`` alone saves the recording in OUT; with no display the results and the
    recording are written, then the command fails with its own exit code and says how to open
    the file."""
    from tests.helpers.rrd import read_rrd

    _headless(monkeypatch)
    out = tmp_path / "out"
    code = main(["calibrate", str(small_sweep.root), "--out", str(out), "--spawn", "--jobs", "1"])
    captured = capsys.readouterr()
    assert code == EXIT_NO_VIEWER, captured.err
    rrd = out / "calibration.rrd"
    assert "/ct/scan_00/volume" in read_rrd(rrd) and (out / "calibration.json").is_file()
    assert f"wrote {rrd}" in captured.out
    assert captured.err.splitlines()[-2:] == [
        "needlect calibrate: error: --spawn: cannot show the recording: no display "
        "(DISPLAY and WAYLAND_DISPLAY are unset)",
        f"needlect calibrate: the recording is written: open it where there is a display with "
        f"`rerun {rrd}`, or render it here with `needlect snapshot {rrd} OUT.png`",
    ]


@pytest.mark.skipif(sys.platform in ("darwin", "win32"), reason="a display is always there")
def test_verify_spawn_without_a_display_exits_with_its_code(
    check_study: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The same as a command, through the process's own exit (``--rrd PATH`` names the file)."""
    env = _headless(monkeypatch)
    rrd = tmp_path / "check.rrd"
    cmd = [sys.executable, "-m", "needlect", "verify", str(check_study), "--out", str(tmp_path)]
    cmd += ["--spawn", "--rrd", str(rrd)]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=120, check=False)
    assert proc.returncode == EXIT_NO_VIEWER, proc.stderr
    assert "Traceback" not in proc.stderr
    assert "--spawn: cannot show the recording: no display" in proc.stderr
    assert f"`rerun {rrd}`" in proc.stderr
    assert rrd.stat().st_size > 0 and (tmp_path / "verification.json").is_file()


def test_every_exit_code_is_documented(capsys: pytest.CaptureFixture[str]) -> None:
    """Each exit code a command can end with is in the README's list and in the --help of the
    commands that end with it."""
    readme = (Path(__file__).parents[3] / "README.md").read_text()
    listed = readme[readme.index("Exit codes:") :].split("\n\n")[0]
    for code in (0, 1, 2, 3, 4, 5, 6, EXIT_NO_VIEWER, 130):
        assert f"**{code}**" in listed, code
    for command in ("calibrate", "verify"):
        assert main([command, "--help"]) == 0
        assert f"\n  {EXIT_NO_VIEWER}    --spawn: the viewer could not be opened" in (
            capsys.readouterr().out
        )


# --------------------------------------------------------------------------- closed pipe, Ctrl-C
def _closed_stdout(*args: str) -> subprocess.CompletedProcess[str]:
    """Run ``needlect ARGS`` with its stdout a pipe whose reader is gone before it writes (as
    ``needlect ... | head -1`` once head has its line)."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "needlect", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.close()
    with proc.stderr:
        err = proc.stderr.read()
    return subprocess.CompletedProcess(proc.args, proc.wait(timeout=120), "", err)


def test_a_closed_pipe_ends_a_command_quietly(small_sweep: WrittenStudy, tmp_path: Path) -> None:
    """``needlect inspect DIR | head``: no traceback, exit 141, on the quick exit (inspect) and
    on the orderly one (with --rrd, Rerun's exit hooks run); the results are written."""
    run = _closed_stdout("inspect", str(small_sweep.root))
    assert (run.returncode, run.stderr) == (EXIT_CLOSED_PIPE, "")
    rrd = tmp_path / "cal.rrd"
    out = ["--out", str(tmp_path), "--rrd", str(rrd)]
    run = _closed_stdout("calibrate", str(small_sweep.root), *out)
    assert (run.returncode, run.stderr) == (EXIT_CLOSED_PIPE, "")
    assert rrd.is_file() and (tmp_path / "calibration.json").is_file()


def test_a_closed_pipe_in_process_is_exit_141(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from needlect.app.cli import inspect as inspect_command

    def writes_to_a_closed_pipe(args: object) -> int:
        raise BrokenPipeError(32, "Broken pipe")

    monkeypatch.setattr(inspect_command, "run", writes_to_a_closed_pipe)
    assert main(["inspect", "."]) == EXIT_CLOSED_PIPE
    assert capsys.readouterr().err == ""


def test_ctrl_c_is_one_line_and_exit_130(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """Ctrl-C: one line and exit 130, also when a library turned the interrupt into another
    error on its way up (numpy's import does: an ImportError)."""
    import signal

    from needlect.app.cli import inspect as inspect_command

    def interrupted(args: object) -> int:
        signal.raise_signal(signal.SIGINT)
        return 0

    def interrupted_in_an_import(args: object) -> int:
        try:
            signal.raise_signal(signal.SIGINT)
        except KeyboardInterrupt as exc:
            raise ImportError("Importing the numpy C-extensions failed.") from exc
        return 0

    # a shell's background job starts with SIGINT ignored, and Python keeps that: give the
    # test Python's usual handler, as an interactive shell does
    inherited = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        for runner in (interrupted, interrupted_in_an_import):
            monkeypatch.setattr(inspect_command, "run", runner)
            assert main(["inspect", "."]) == EXIT_INTERRUPTED
            assert capsys.readouterr().err == "needlect inspect: interrupted\n"
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # put back
    finally:
        signal.signal(signal.SIGINT, inherited)


def test_workers_leave_ctrl_c_to_the_parent() -> None:
    """A forked worker ignores SIGINT (a worker interrupted while it holds the pool's queue
    blocks the others and the parent for ever); the parent's handler is unchanged."""
    import signal

    from needlect.workers import can_fork, study_pool

    if not can_fork():
        pytest.skip("no forked workers here")
    before = signal.getsignal(signal.SIGINT)  # SIG_IGN in a shell's background job
    with study_pool(2) as pool:
        assert pool is not None
        handlers = [pool.submit(signal.getsignal, signal.SIGINT) for _ in range(4)]
        assert {f.result() for f in handlers} == {signal.SIG_IGN}
    assert signal.getsignal(signal.SIGINT) is before


# --------------------------------------------------------------------------- labels
def test_check_names_the_digest_it_checked_with(
    small_sweep: WrittenStudy, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``calibrate --check`` says which digest the input files were checked with: XXH3-128, as
    the result records them (``input_xxh3_128``), or SHA-256 for a result with
    ``input_sha256``."""
    import hashlib
    import json

    out = tmp_path / "out"
    assert main(["calibrate", str(small_sweep.root), "--out", str(out), "--jobs", "1"]) == 0
    result = out / "calibration.json"
    capsys.readouterr()
    assert main(["calibrate", "--check", str(result)]) == 0
    n = len(json.loads(result.read_text())["provenance"]["input_xxh3_128"])
    assert f"  input files checked: {n} (XXH3-128)\n" in capsys.readouterr().out
    doc = json.loads(result.read_text())
    recorded = doc["provenance"].pop("input_xxh3_128")
    doc["provenance"]["input_sha256"] = {
        rel: hashlib.sha256((small_sweep.root / rel).read_bytes()).hexdigest() for rel in recorded
    }
    legacy = tmp_path / "legacy.json"
    legacy.write_text(json.dumps(doc))
    assert main(["calibrate", "--check", str(legacy)]) == 0
    assert f"  input files checked: {n} (SHA-256)\n" in capsys.readouterr().out


@pytest.fixture(scope="module")
def posture_study(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An uncompensated 3-scan φ_A posture check (-20°, 0°, 20°), 160x160 px of 1.5 mm: its
    tilted needles rise too little across the 2.5 mm slices to tell their direction's bias
    there, so two scans carry a bound on it (0.27°), and their angle errors are 2° outside
    tolerance.  (At ±10° the errors, 0.26-0.34° outside it, lie within their bound of it.)"""
    out = tmp_path_factory.mktemp("posture") / "study"
    args = ["synth", str(out), "--kind", "posture-check", "--uncompensated"]
    args += ["--rows", "160", "--cols", "160", "--pixel-mm", "1.5", "--stop", "20", "--step", "20"]
    assert main(args) == 0
    return out


def test_verify_says_what_a_direction_bound_does_to_the_verdict(
    posture_study: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Under an uncompensated check's verdict, degrees outside tolerance, the note on the scans
    whose direction is known only to a bound says, in whole sentences, that the bound does not
    change the verdict."""
    import json

    capsys.readouterr()
    assert main(["verify", str(posture_study), "--out", str(tmp_path), "--jobs", "1"]) == 0
    lines = capsys.readouterr().out.splitlines()
    doc = json.loads((tmp_path / "verification.json").read_text())
    bounds = [s["direction_bias_bound_deg"] for s in doc["scans"]]
    bounded = [b for b in bounds if b is not None]
    assert bounded and doc["max_angle_error_deg"] > doc["tolerance_deg"] + 1.0
    at = next(i for i, line in enumerate(lines) if line.startswith("angle error (eq. 24)"))
    assert lines[at + 1 : at + 4] == [
        f"  {len(bounded)} of {len(bounds)} scans' directions across the slices are known only to "
        f"within {max(bounded):.2f}° (see their warnings);",
        f"  their angle errors are each farther than their bound from the "
        f"{doc['tolerance_deg']:.2f}° tolerance, so the bound does not change the verdict",
        "verdict: OUTSIDE TOLERANCE",
    ]


def test_a_direction_bound_at_the_tolerance_leaves_the_verdict_open(posture_study: Path) -> None:
    """Angle errors within their bound of the tolerance: those scans, and the verdict unless
    another scan is outside the tolerance whatever its bias, cannot be told."""
    from needlect.app.pipeline import verify_study
    from needlect.outputs.summary import _bias_bound_lines

    scans = verify_study(posture_study).scans
    bound = [s.measurement.direction_bias_bound_deg if s.measurement else None for s in scans]
    b = [i for i, x in enumerate(bound) if x is not None]
    free = next(i for i, x in enumerate(bound) if x is None)
    assert len(b) >= 2
    tol = 1.43
    head = (
        f"  {len(b)} of {len(b)} scans' directions across the slices are known only to within "
        f"{max(bound[i] for i in b):.2f}° (see their warnings);"
    )
    on_edge = [(scans[i], tol) for i in b]  # every bounded scan exactly at the tolerance
    assert _bias_bound_lines(on_edge, tol) == [
        head,
        f"  scans {', '.join(str(i + 1) for i in b)}' angle errors are within their bounds of "
        "the 1.43° tolerance, so whether those scans are within it cannot be told, nor can the "
        "verdict",
    ]
    one = [(scans[b[0]], tol), *[(scans[i], 0.0) for i in b[1:]]]
    assert _bias_bound_lines(one, tol)[1] == (
        f"  scan {b[0] + 1}'s angle error is within its bound of the 1.43° tolerance, so "
        "whether that scan is within the tolerance cannot be told, nor can the verdict"
    )
    outside = [*one, (scans[free], 5.0)]
    lines = _bias_bound_lines(outside, tol)
    assert lines[0].startswith(f"  {len(b)} of {len(b) + 1} scans'")
    assert lines[1].endswith("cannot be told; the verdict stands on the other scans")


@pytest.mark.parametrize("command", ["calibrate", "inspect"])
def test_json_to_a_closed_pipe_is_exit_141_and_the_result_written(
    small_sweep: WrittenStudy, tmp_path: Path, command: str
) -> None:
    """``needlect calibrate STUDY --json - | head -1``: the reader's going away is the closed
    pipe of every command (141, nothing said), not invalid input; the result file is whole."""
    out = ["--out", str(tmp_path)] if command == "calibrate" else []
    run = _closed_stdout(command, str(small_sweep.root), "--json", "-", *out)
    assert (run.returncode, run.stderr) == (EXIT_CLOSED_PIPE, "")
    if command == "calibrate":
        import json

        json.loads((tmp_path / "calibration.json").read_text())


def test_an_option_the_command_lacks_is_its_error_with_the_option_meant(
    small_sweep: WrittenStudy, capsys: pytest.CaptureFixture[str]
) -> None:
    """A typo of an option (``--jbos 2``) is the command's usage error, with that command's
    usage and name, and names the option meant; one close to none is named alone."""
    study = str(small_sweep.root)
    assert main(["calibrate", study, "--jbos", "2"]) == EXIT_INVALID_INPUT
    err = capsys.readouterr().err
    assert err.startswith("usage: needlect calibrate ")
    assert "needlect calibrate: error: unrecognized arguments: --jbos 2" in err
    assert "did you mean --jobs?" in err and "needlect: error" not in err
    assert main(["verify", study, "--tolerence-mm", "3"]) == EXIT_INVALID_INPUT
    assert "did you mean --tolerance-mm?" in capsys.readouterr().err
    assert main(["calibrate", study, "--bogus"]) == EXIT_INVALID_INPUT
    err = capsys.readouterr().err
    assert err.rstrip().endswith("needlect calibrate: error: unrecognized arguments: --bogus")


def test_synth_with_a_field_of_view_too_small_for_the_phantom_is_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "small"
    assert main(["synth", str(out), "--rows", "64", "--cols", "64"]) == EXIT_INVALID_INPUT
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert "--rows 64 --cols 64 --pixel-mm 0.8 (a field of view of 51 x 51 mm)" in err
    assert "the phantom does not fit" in err
    assert not out.exists()
