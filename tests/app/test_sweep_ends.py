"""The needle's ends after the sweep in calibration.json (``tip_sweep_mm``, ``root_sweep_mm``,
``sweep_ends``) and the summary, against the phantom's truth."""

from __future__ import annotations

import json
import math

from needlect.app.cli import main


def test_tips_in_bone_on_thick_slices_are_placed_by_the_sweep(tmp_path, capsys):
    """Tips in a vertebral body on 5 mm slices, needles entering through the skin: each scan's
    own tip is up to about 0.2 mm off; the sweep's lines put every tip within 0.1 mm of the
    truth, and the distance between them is the needle's length."""
    study = tmp_path / "bone"
    args = [
        "synth", str(study), "--tip-in-bone", "--skin-entry", "--thickness-mm", "5",
        "--spacing-mm", "5", "--slices", "12", "--seed", "4",
    ]  # fmt: skip
    assert main(args) == 0
    out = tmp_path / "out"
    capsys.readouterr()
    assert main(["calibrate", str(study), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    doc = json.loads((out / "calibration.json").read_text(encoding="utf-8"))
    truth = json.loads((study / "truth.json").read_text(encoding="utf-8"))["scans"]
    own, placed, roots = [], [], []
    for s, t in zip(doc["scans"], truth, strict=True):
        own.append(math.dist(s["tip_mm"], t["tip_mm"]))
        placed.append(math.dist(s["tip_sweep_mm"], t["tip_mm"]))
        roots.append(math.dist(s["root_sweep_mm"], t["root_mm"]))
    assert max(own) > 0.1
    assert max(placed) < 0.1 and max(roots) < 0.1
    assert sum(placed) < 0.5 * sum(own)
    ends = doc["sweep_ends"]
    assert ends["n_tips"] == ends["n_roots"] == 11
    assert ends["tips_left_out"] == [] and ends["roots_left_out"] == []
    length = math.dist(truth[0]["tip_mm"], truth[0]["root_mm"])
    assert abs(ends["length_mm"] - length) < 0.1
    assert max(placed) < 3.0 * ends["tip_se_mm"]
    # the summary says how far the scans' own ends lie from the lines
    line = next(x for x in printed.splitlines() if x.startswith("needle ends over the sweep"))
    assert f"tips {ends['tip_scatter_mm']:.2f} mm RMS off their line (11 scans)" in line
    assert f"{ends['length_mm']:.1f} mm apart" in line
