"""An outlier scan in a calibrated sweep: left out of the fit by default, kept when asked, and
kept where the sweep has too few scans to test it, checked against the bundled study's truth."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import pytest

from needlect.app.cli import main
from needlect.app.pipeline import calibrate_study
from needlect.calibrate import OUTLIER_EXCLUDE_MIN_SCANS, calibrate_sweep

STUDY = Path(__file__).resolve().parents[2] / "data" / "phantom_synth" / "study"


@pytest.fixture(scope="module")
def measured() -> tuple[list[float], list, float]:
    result = calibrate_study(STUDY, workers=1)
    truth = json.loads((STUDY / "truth.json").read_text(encoding="utf-8"))
    y = [float(s.scan.y_w_mm) for s in result.scans]
    return y, [s.measurement for s in result.scans], float(truth["theta_r_deg"])


def test_a_scan_half_a_millimetre_off_is_left_out_unless_kept(measured) -> None:
    """A depth 0.5 mm off (bone beside the needle in one scan) at y_W = 180 mm moves θ_r by
    0.05°; left out, θ_r is the other ten's."""
    y, ms, truth = measured
    off = list(ms)
    off[9] = replace(off[9], z_ct_mm=off[9].z_ct_mm + 0.5)
    clean = calibrate_sweep(y, ms).fit
    out = calibrate_sweep(y, off)
    kept = calibrate_sweep(y, off, exclude_outliers=False)
    assert out.fit is not None and kept.fit is not None and clean is not None
    assert out.fit.outliers == kept.fit.outliers == (9,)
    assert out.outliers_excluded and not kept.outliers_excluded
    assert out.fit.used[9] is False and all(kept.fit.used)
    assert abs(clean.theta_r_deg - truth) < 0.01
    assert abs(out.fit.theta_r_deg - truth) < 0.01
    assert abs(kept.fit.theta_r_deg - truth) > 0.03


def test_too_few_scans_keep_their_outlier(measured) -> None:
    """Five scans: the line through four can fit them by chance, and a flagged scan is kept."""
    y, ms, _ = measured
    few = [0, 2, 4, 6, 8]
    assert len(few) < OUTLIER_EXCLUDE_MIN_SCANS
    off = [ms[i] for i in few]
    off[2] = replace(off[2], z_ct_mm=off[2].z_ct_mm + 1.0)
    cal = calibrate_sweep([y[i] for i in few], off)
    assert cal.fit is not None and not cal.outliers_excluded and all(cal.fit.used)


def test_the_cli_says_what_it_did_with_the_outlier(tmp_path: Path, capsys) -> None:
    assert main(["calibrate", str(STUDY), "--out", str(tmp_path / "a"), "--keep-outliers"]) == 0
    doc = json.loads((tmp_path / "a" / "calibration.json").read_text(encoding="utf-8"))
    assert doc["exclude_outliers"] is False
    assert doc["provenance"]["options"]["exclude_outliers"] is False
    assert main(["calibrate", str(STUDY), "--out", str(tmp_path / "b")]) == 0
    doc = json.loads((tmp_path / "b" / "calibration.json").read_text(encoding="utf-8"))
    assert doc["exclude_outliers"] is True
    assert doc["provenance"]["options"]["exclude_outliers"] is True
    capsys.readouterr()
    both = ["calibrate", str(STUDY), "--exclude-outliers", "--keep-outliers"]
    assert main(both) == 2
    assert "not allowed with argument --exclude-outliers" in capsys.readouterr().err


def test_on_thick_slices_a_scan_within_their_scatter_is_no_outlier(measured) -> None:
    """Thick slices scatter the scans' depths by a tenth of a slice and more: a scan 0.35 mm
    off is an outlier among 1 mm slices (the sweep's other scans lie within 0.05 mm of their
    line), not among 5 mm ones, where 0.5 mm is; 1 mm off is one on both."""
    y, ms, _ = measured

    def flagged(thickness_mm: float, off_mm: float) -> tuple[int, ...]:
        scans = [replace(m, slice_thickness_mm=thickness_mm) for m in ms]
        scans[9] = replace(scans[9], z_ct_mm=scans[9].z_ct_mm + off_mm)
        fit = calibrate_sweep(y, scans).fit
        assert fit is not None
        return fit.outliers

    assert flagged(1.0, 0.35) == (9,)
    assert flagged(5.0, 0.35) == ()
    assert flagged(5.0, 1.0) == (9,)
