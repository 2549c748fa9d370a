"""docs/own-robot.md, "Calibrating your own robot", run as written.

The guide marks what it means to be run with an HTML comment before a fenced block:

* ``<!-- guide: run -->`` before a ```console block: every ``$ `` command in it is run (a line
  ending in ``\\`` continues on the next) and must exit 0;
* ``<!-- guide: run, exit N -->``: the same, but the block's last command must exit N (a
  warning case, e.g. 3);
* ``<!-- guide: file PATH -->`` before a ```toml block: the block is written to PATH (a
  study.toml), checked to parse with the real manifest parser and to agree with the synthetic
  export it stands beside.

Synthetic exports made with ``needlect synth`` (small images, as the session's ``small_sweep``:
128 x 128 px of 1.8 mm, 10 slices) stand in for the user's ``sweep/``, ``position/`` and
``posture/`` with their ``study.toml`` and ``truth.json`` taken away, and the packaged placeholder
geometry for ``robot.toml``.  Every block is run in order in one working folder, through
``/bin/sh`` with ``needlect`` on PATH (this checkout's, by ``python -m needlect``), so a command,
an option or a file name the guide gets wrong fails here.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from needlect.app.cli import main
from needlect.io.manifest import load_study, parse_study

REPO = Path(__file__).resolve().parents[2]
GUIDE = REPO / "docs" / "own-robot.md"
README = REPO / "README.md"

_MARKED = re.compile(
    r"<!-- guide: (?P<mark>[^>]*?) -->\s*\n```(?P<lang>\w+)\n(?P<body>.*?)\n```", re.S
)
_FENCE = re.compile(r"^```(\w+)\n(.*?)\n^```", re.S | re.M)

# the synthetic exports: the small images of the session's small_sweep, the guide's sweep and
# checks (each scan its own series number, as a scanner's export numbers them)
_SMALL = ["--rows", "128", "--cols", "128", "--pixel-mm", "1.8", "--slices", "10"]
_FLAT = ["--layout", "flat", "--flat-key", "series_number"]
EXPORTS = {
    "sweep": ["--kind", "offset-sweep", "--scouts"],
    "position": ["--kind", "position-check", "--axis", "y_d", "--stop", "200", "--step", "50"],
    "posture": ["--kind", "posture-check", "--axis", "phi_a", "--stop", "60", "--step", "30"],
}
THETA_R_DEG = -10.08  # synth's default, the paper's

#: the files the guide says its commands write
WRITTEN = (
    "sweep-cal/calibration.json",
    "sweep-cal/calibration.rrd",
    "typo-cal/calibration.json",
    "position-ver/verification.json",
    "posture-ver/verification.json",
    "target.json",
)


@dataclass
class Block:
    mark: str
    lang: str
    body: str


@dataclass
class Ran:
    command: str
    expected: int
    proc: subprocess.CompletedProcess[str]


@dataclass
class GuideRun:
    work: Path
    truths: dict[str, dict]
    synth_manifests: dict[str, str]
    ran: list[Ran] = field(default_factory=list)

    def output_of(self, prefix: str) -> str:
        """stdout and stderr of the first command starting with ``prefix``."""
        for r in self.ran:
            if r.command.startswith(prefix):
                return r.proc.stdout + r.proc.stderr
        raise AssertionError(f"the guide runs no command starting with {prefix!r}")


def _blocks(text: str) -> list[Block]:
    return [Block(m["mark"].strip(), m["lang"], m["body"]) for m in _MARKED.finditer(text)]


def _commands(body: str) -> list[str]:
    """The ``$ `` commands of a console block (output lines are ignored)."""
    commands: list[str] = []
    lines = iter(body.splitlines())
    for line in lines:
        if not line.startswith("$ "):
            continue
        command = line[2:]
        while command.endswith("\\"):
            command = command[:-1] + " " + next(lines).strip()
        commands.append(command.strip())
    return commands


def _expected_exit(mark: str) -> int:
    m = re.fullmatch(r"run(?:, exit (\d+))?", mark)
    assert m, f"unknown guide mark {mark!r}"
    return int(m[1] or 0)


def _shim(bin_dir: Path) -> None:
    bin_dir.mkdir()
    shim = bin_dir / "needlect"
    shim.write_text(f'#!/bin/sh\nexec "{sys.executable}" -m needlect "$@"\n')
    shim.chmod(0o755)


@pytest.fixture(scope="module")
def guide_run(tmp_path_factory: pytest.TempPathFactory) -> GuideRun:
    root = tmp_path_factory.mktemp("own_robot_guide")
    work = root / "work"
    work.mkdir()
    truths: dict[str, dict] = {}
    manifests: dict[str, str] = {}
    for name, options in EXPORTS.items():
        out = work / name
        assert main(["synth", str(out), *options, *_SMALL, *_FLAT]) == 0
        # an export off the scanner has neither
        manifests[name] = (out / "study.toml").read_text(encoding="utf-8")
        truths[name] = json.loads((out / "truth.json").read_text(encoding="utf-8"))
        (out / "study.toml").unlink()
        (out / "truth.json").unlink()
    shutil.copyfile(REPO / "needlect" / "data" / "zerobot.toml", work / "robot.toml")
    _shim(root / "bin")
    env = dict(os.environ)
    env["PATH"] = f"{root / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(REPO), env.get("PYTHONPATH")) if p)
    env.pop("DISPLAY", None)
    env.pop("WAYLAND_DISPLAY", None)

    run = GuideRun(work, truths, manifests)
    for block in _blocks(GUIDE.read_text(encoding="utf-8")):
        if block.mark.startswith("file "):
            target = work / block.mark.removeprefix("file ").strip()
            target.write_text(block.body + "\n", encoding="utf-8")
            continue
        commands = _commands(block.body)
        assert commands, f"a run block without a $ command: {block.body!r}"
        last = _expected_exit(block.mark)
        for i, command in enumerate(commands):
            proc = subprocess.run(
                ["/bin/sh", "-c", command],
                cwd=work,
                env=env,
                capture_output=True,
                text=True,
                timeout=120,
                check=False,
            )
            run.ran.append(Ran(command, last if i == len(commands) - 1 else 0, proc))
    return run


def test_every_command_block_is_run_and_every_manifest_written():
    """No ```console/```sh block escapes the test, and every ```toml block is a file it writes."""
    text = GUIDE.read_text(encoding="utf-8")
    marked = {(b.lang, b.body) for b in _blocks(text)}
    assert text.count("<!-- guide:") == len(_blocks(text)), "a guide mark without its block"
    for lang, body in _FENCE.findall(text):
        if lang in ("console", "sh", "toml"):
            assert (lang, body) in marked, f"an unmarked ```{lang} block in the guide:\n{body}"
    for b in _blocks(text):
        if b.mark.startswith("file "):
            assert b.lang == "toml", b.mark
        else:
            assert b.lang in ("console", "sh"), b.mark
            _expected_exit(b.mark)
    # the commands the guide runs are needlect's (or plain shell around them)
    commands = [c for b in _blocks(text) if b.lang != "toml" for c in _commands(b.body)]
    for sub in ("inspect", "calibrate", "calibrate --check", "compensate", "verify"):
        assert any(f"needlect {sub} " in c for c in commands), sub


def test_readme_links_the_guide_near_the_quick_start():
    readme = README.read_text(encoding="utf-8")
    link = readme.find("(docs/own-robot.md)")
    assert link != -1, "README.md does not link docs/own-robot.md"
    assert link < readme.index("## Commands"), "the guide's link is not near the top"


def test_the_manifests_parse_and_name_the_exports_as_synth_does(guide_run):
    """Each study.toml of the guide parses with the real parser and says what the synthetic
    export's own manifest says (kind, series, y_W, commanded pose), so the substitution is
    faithful."""
    for name in EXPORTS:
        study = load_study(guide_run.work / name)
        synth = parse_study(guide_run.work / name, guide_run.synth_manifests[name])
        assert study.kind == synth.kind
        assert len(study.scans) == len(synth.scans)
        for ours, theirs in zip(study.scans, synth.scans, strict=True):
            assert ours.series_number == theirs.series_number
            assert ours.y_w_mm == theirs.y_w_mm
            assert ours.commanded_d_mm == theirs.commanded_d_mm
            assert ours.phi_a_deg == theirs.phi_a_deg
            assert ours.phi_b_deg == theirs.phi_b_deg
    sweep = load_study(guide_run.work / "sweep")
    # the paper's sweep, as the guide says: 0 to 200 mm in 20 mm steps
    assert [s.y_w_mm for s in sweep.scans] == [20.0 * i for i in range(11)]


def test_every_command_exits_as_the_guide_says(guide_run):
    assert len(guide_run.ran) >= 10
    for r in guide_run.ran:
        assert r.proc.returncode == r.expected, (
            f"{r.command!r} exited {r.proc.returncode}, the guide says {r.expected}\n"
            f"stdout:\n{r.proc.stdout[-3000:]}\nstderr:\n{r.proc.stderr[-3000:]}"
        )
        assert "Traceback" not in r.proc.stderr, r.command


def test_the_files_the_guide_names_appear(guide_run):
    text = GUIDE.read_text(encoding="utf-8")
    for rel in WRITTEN:
        assert f"`{rel}`" in text or f" {rel}" in text, f"the guide does not name {rel}"
        assert (guide_run.work / rel).is_file(), f"{rel} was not written"


def test_the_results_are_what_the_guide_reads_from_them(guide_run):
    work = guide_run.work
    cal = json.loads((work / "sweep-cal/calibration.json").read_text())
    assert cal["ok"] is True
    assert cal["theta_r_deg"] == pytest.approx(THETA_R_DEG, abs=0.1)
    lo, hi = cal["theta_r_ci95_deg"]
    assert lo <= cal["theta_r_deg"] <= hi
    assert cal["n_used"] == 11

    # the typo: scan 6 (y_W 100 written as 10) is left out, the rest fit, exit 3
    typo = json.loads((work / "typo-cal/calibration.json").read_text())
    assert typo["ok"] is False
    assert typo["scans"][5]["y_w_mm"] == 10.0
    assert typo["scans"][5]["rejected"]
    assert typo["n_used"] == 10
    assert typo["theta_r_deg"] == pytest.approx(cal["theta_r_deg"], abs=0.05)

    for name in ("position-ver", "posture-ver"):
        ver = json.loads((work / name / "verification.json").read_text())
        assert ver["ok"] is True
        assert ver["within_tolerance"] is True, name

    target = json.loads((work / "target.json").read_text())
    assert target["theta_r_deg"] == pytest.approx(cal["theta_r_deg"], abs=1e-6)
    assert set(target["joints"]) == {"q1_mm", "q2_mm", "q3_mm", "q4_deg", "q5_deg", "q6_mm"}


def test_the_summary_has_the_lines_the_guide_explains(guide_run):
    """Step 5 reads the terminal summary by its lines' first words; they must be there."""
    text = GUIDE.read_text(encoding="utf-8")
    summary = guide_run.output_of("needlect calibrate sweep ")
    for phrase in (
        "slice-phase correction",
        "θ_r = ",
        "needle angle error",
        "motion check",
        "needle direction over the sweep",
        "notes (no problem in themselves)",
    ):
        assert f"**`{phrase.strip()}" in text, phrase
        assert phrase in summary, phrase
    assert "scout image" in summary.split("notes (no problem in themselves)")[1]
    assert "**`warnings and errors`**" in text and "warnings and errors" not in summary
    typo = guide_run.output_of("needlect calibrate typo ")
    assert "LEFT OUT" in text and "LEFT OUT" in typo and "warnings and errors" in typo
    assert "REPRODUCES" in guide_run.output_of("needlect calibrate --check ")
    for study in ("position", "posture"):
        assert "verdict: WITHIN TOLERANCE" in guide_run.output_of(f"needlect verify {study} ")
    assert "verdict: WITHIN TOLERANCE" in text
    # the inspect run after the manifest is written maps every scan onto its series
    inspects = [r for r in guide_run.ran if r.command == "needlect inspect sweep"]
    assert len(inspects) == 2
    assert "scans -> series (11 scans)" in inspects[1].proc.stdout
    assert "ERROR" not in inspects[1].proc.stdout


def _slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def test_the_guides_links_lead_somewhere():
    text = GUIDE.read_text(encoding="utf-8")
    links = re.findall(r"\]\(([^)\s]+)\)", text)
    assert links
    for link in links:
        if "://" in link:
            continue
        path, _, anchor = link.partition("#")
        target = (GUIDE.parent / path).resolve() if path else GUIDE
        assert target.exists(), f"{link}: no such file"
        if anchor:
            headings = re.findall(r"^#+ (.+)$", target.read_text(encoding="utf-8"), re.M)
            assert anchor in {_slug(h) for h in headings}, f"{link}: no such heading"
