"""Synthetic studies: the sweep plan's geometry, the written study (manifest, truth, DICOM) and
`needlect synth`, checked against the loader, tomllib and hand-computed geometry."""

from __future__ import annotations

import hashlib
import json
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest
from pydicom import dcmread

from needlect.app.cli import main
from needlect.io.folder import index_folder
from needlect.io.manifest import load_study
from needlect.io.pixels import load_volume
from needlect.synth.render import RenderOptions
from needlect.synth.study import StudyWriteOptions, write_study
from needlect.synth.sweep import offset_sweep_plan

SMALL = {"rows": 160, "cols": 160, "pixel_mm": 1.6, "n_slices": 8, "y_w_mm": (0.0, 100.0, 200.0)}


def _digest(folder: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(folder)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def test_sweep_plan_moves_the_needle_as_eq_18_says() -> None:
    theta = -10.08
    plan = offset_sweep_plan(theta, **SMALL)  # type: ignore[arg-type]
    mids = np.array([s.needles[0].midpoint_mm for s in plan.scans])
    y_w = np.array([s.manifest["y_w_mm"] for s in plan.scans], dtype=float)
    # hand-computed: Δz = -sin θ Δy_W, Δx = -cos θ Δy_W, y unchanged
    t = math.radians(theta)
    np.testing.assert_allclose(mids[:, 2] - mids[0, 2], -math.sin(t) * y_w, atol=1e-9)
    np.testing.assert_allclose(mids[:, 0] - mids[0, 0], -math.cos(t) * y_w, atol=1e-9)
    np.testing.assert_allclose(mids[:, 1], mids[0, 1])
    # eq. 18 recovers θ_r from the truth
    slope = np.polyfit(y_w, mids[:, 2], 1)[0]
    assert math.degrees(-math.asin(slope)) == pytest.approx(theta, abs=1e-9)
    for s in plan.scans:
        np.testing.assert_allclose(s.needles[0].direction, [0.0, 1.0, 0.0], atol=1e-12)
        lo, hi = s.geometry.z_range_mm
        assert lo < s.needles[0].midpoint_mm[2] < hi  # each scan covers the needle
    starts = {round(s.geometry.z_start_mm - s.needles[0].midpoint_mm[2], 6) for s in plan.scans}
    assert len(starts) == len(plan.scans)  # different slice phase in every scan


def test_sweep_that_leaves_the_fov_is_refused() -> None:
    from needlect.errors import InvalidInputError

    with pytest.raises(InvalidInputError, match="field of view"):
        offset_sweep_plan(rows=128, cols=128, pixel_mm=0.8)


@pytest.fixture(scope="module")
def written(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("sweep") / "study"
    plan = offset_sweep_plan(-7.5, **SMALL)  # type: ignore[arg-type]
    write_study(plan, root, StudyWriteOptions(render=RenderOptions(noise_hu=10.0), seed=3))
    return root


def test_manifest_parses_and_has_the_contract_fields(written: Path) -> None:
    doc = tomllib.loads((written / "study.toml").read_text(encoding="utf-8"))
    assert doc["kind"] == "offset-sweep"
    assert [s["path"] for s in doc["scan"]] == ["scan_00", "scan_01", "scan_02"]
    assert [s["y_w_mm"] for s in doc["scan"]] == [0.0, 100.0, 200.0]
    for s in doc["scan"]:
        assert s["ideal_direction_ct"] == pytest.approx([0.0, 1.0, 0.0], abs=1e-12)
    # the project's manifest reader accepts it and needs nothing else (truth.json moved away)
    moved = written.parent / "truth_elsewhere.json"
    (written / "truth.json").rename(moved)
    try:
        study = load_study(written)
        assert [s.y_w_mm for s in study.scans] == [0.0, 100.0, 200.0]
    finally:
        moved.rename(written / "truth.json")


def test_written_series_load_back_with_the_planned_geometry_and_truth(written: Path) -> None:
    truth = json.loads((written / "truth.json").read_text(encoding="utf-8"))
    assert truth["theta_r_deg"] == -7.5
    uids = set()
    for rec in truth["scans"]:
        vol = load_volume(written / rec["path"])
        uids.add(vol.identity.series_uid)
        assert vol.identity.series_uid == rec["series_uid"]
        assert vol.shape == (8, 160, 160)
        assert vol.pixel_spacing_mm == pytest.approx((1.6, 1.6))
        np.testing.assert_allclose(
            vol.slice_positions_mm, rec["geometry"]["slice_positions_mm"], atol=1e-4
        )
        # the needle's in-plane position: along the row through its midpoint (in air above the
        # body, so nothing else is bright there) the brightest column is the needle's
        tip, root = np.array(rec["tip_mm"]), np.array(rec["root_mm"])
        mid = 0.5 * (tip + root)
        _, r, c = vol.patient_to_voxel(np.array([[mid[0], mid[1], mid[2]]]))[0]
        rows = vol.hu[:, round(float(r))]
        k = int(np.argmax(rows.max(axis=1)))
        assert abs(int(np.argmax(rows[k])) - c) <= 1.0
        assert rows[k].max() > -500  # metal partial volume, far above the air around it
        # z truth: the two brightest slices bracket the needle's z
        assert rec["z_ct_mm"] == pytest.approx(mid[2])
        peaks = rows.max(axis=1)
        best = np.argsort(peaks)[-2:]
        assert vol.slice_positions_mm[best].min() - 1e-6 <= rec["z_ct_mm"]
        assert rec["z_ct_mm"] <= vol.slice_positions_mm[best].max() + 1e-6
    assert len(uids) == 3  # each scan is its own series


def test_study_is_deterministic_and_refuses_to_overwrite(written: Path, tmp_path: Path) -> None:
    from needlect.errors import InvalidInputError

    plan = offset_sweep_plan(-7.5, **SMALL)  # type: ignore[arg-type]
    opts = StudyWriteOptions(render=RenderOptions(noise_hu=10.0), seed=3)
    again = tmp_path / "again"
    write_study(plan, again, opts)
    assert _digest(again) == _digest(written)
    with pytest.raises(InvalidInputError, match="not empty"):
        write_study(plan, again, opts)
    other = tmp_path / "other"
    write_study(plan, other, StudyWriteOptions(render=RenderOptions(noise_hu=10.0), seed=4))
    assert _digest(other) != _digest(written)


def test_flat_layout_with_scouts_resolves_by_series_number(tmp_path: Path) -> None:
    plan = offset_sweep_plan(5.0, **SMALL)  # type: ignore[arg-type]
    root = tmp_path / "flat"
    opts = StudyWriteOptions(layout="flat", flat_key="series_number", scouts=True, seed=1)
    write_study(plan, root, opts)
    doc = tomllib.loads((root / "study.toml").read_text(encoding="utf-8"))
    assert [s["series_number"] for s in doc["scan"]] == [1, 2, 3]
    assert all("path" not in s for s in doc["scan"])
    files = [p for p in (root / "dicom").iterdir()]
    assert len(files) == 3 * 8 + 3  # every series' slices plus one scout each, one folder
    index = index_folder(root)
    assert sorted(s.series_number for s in index.series) == [1, 2, 3]
    assert all(s.n_slices == 8 for s in index.series)  # the scouts are skipped


def test_cli_synth_writes_a_loadable_study_and_exit_codes(tmp_path: Path) -> None:
    out = tmp_path / "cli"
    args = [
        "synth", str(out), "--rows", "160", "--cols", "160", "--pixel-mm", "1.6",
        "--slices", "6", "--thickness-mm", "5", "--spacing-mm", "4", "--ssp", "triangle",
        "--tilt-deg", "10", "--transfer-syntax", "rle", "--seed", "2",
    ]  # fmt: skip
    assert main(args) == 0
    truth = json.loads((out / "truth.json").read_text(encoding="utf-8"))
    assert len(truth["scans"]) == 11
    assert truth["write"]["render"]["ssp"] == "triangle"
    vol = load_volume(out / "scan_05")
    assert vol.gantry_tilt_deg == pytest.approx(10.0, abs=1e-3)
    assert vol.slice_thickness_mm == pytest.approx(5.0)
    assert main(args) == 2  # non-empty OUT_DIR without --force
    assert main([*args, "--force"]) == 0
    assert main(["synth", str(tmp_path / "bad"), "--thickness-mm", "-1"]) == 2


@pytest.mark.parametrize("syntax", ["jpeg-lossless", "jpeg-12bit", "htj2k", "htj2k-lossy"])
def test_cli_synth_jpeg_study_calibrates(tmp_path: Path, syntax: str) -> None:
    """A sweep written as JPEG Lossless or as 12-bit JPEG Extended (12-bit unsigned samples,
    lossy), read through imagecodecs, or as HTJ2K, lossless or lossy, read through
    pylibjpeg-openjpeg, is calibrated: θ_r within 0.03° of the truth; lossless, the scans' z
    are those of the same study written uncompressed; lossy, every scan is warned of it."""
    common = [
        "--rows", "160", "--cols", "160", "--pixel-mm", "1.6", "--slices", "8",
        "--thickness-mm", "2.5", "--seed", "5",
    ]  # fmt: skip
    out = tmp_path / syntax
    assert main(["synth", str(out), *common, "--transfer-syntax", syntax]) == 0
    assert main(["calibrate", str(out), "--out", str(tmp_path / "r"), "--jobs", "1"]) == 0
    result = json.loads((tmp_path / "r" / "calibration.json").read_text(encoding="utf-8"))
    truth = json.loads((out / "truth.json").read_text(encoding="utf-8"))
    assert abs(result["theta_r_deg"] - truth["theta_r_deg"]) < 0.03
    ds = dcmread(next((out / "scan_00").iterdir()), stop_before_pixels=True)
    if syntax == "jpeg-12bit":
        assert (ds.BitsStored, ds.PixelRepresentation, ds.LossyImageCompression) == (12, 0, "01")
    if syntax in ("jpeg-12bit", "htj2k-lossy"):  # lossy: every scan says so
        assert ds.LossyImageCompression == "01"
        assert all(any("lossy-compressed" in w for w in s["warnings"]) for s in result["scans"])
        return
    plain = tmp_path / "explicit"
    assert main(["synth", str(plain), *common]) == 0
    assert main(["calibrate", str(plain), "--out", str(tmp_path / "p"), "--jobs", "1"]) == 0
    same = json.loads((tmp_path / "p" / "calibration.json").read_text(encoding="utf-8"))
    assert [s["z_ct_mm"] for s in result["scans"]] == [s["z_ct_mm"] for s in same["scans"]]


def test_cli_synth_bevelled_needle_and_calibrate_places_its_point(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """`needlect synth --bevel-deg 25` bevels the needle and writes the bevel into study.toml;
    `needlect calibrate` reads it and moves every tip forward by half the 2.7 mm face, to
    within 0.5 mm of the truth's (the point), and says so (tip_bevel_offset_mm)."""
    out = tmp_path / "bevel"
    args = [
        "synth", str(out), "--rows", "256", "--cols", "256", "--pixel-mm", "1.0",
        "--slices", "10", "--thickness-mm", "2.5", "--bevel-deg", "25", "--seed", "6",
    ]  # fmt: skip
    assert main(args) == 0
    text = (out / "study.toml").read_text(encoding="utf-8")
    assert "needle_bevel_deg = 25.0" in text and "needle_diameter_mm = 1.27" in text
    capsys.readouterr()
    assert main(["calibrate", str(out), "--out", str(tmp_path / "r"), "--jobs", "1"]) == 0
    assert "tips at the bevel's point, 1.36 mm beyond" in capsys.readouterr().out
    result = json.loads((tmp_path / "r" / "calibration.json").read_text(encoding="utf-8"))
    truth = json.loads((out / "truth.json").read_text(encoding="utf-8"))
    face = 1.27 / math.tan(math.radians(25.0))
    for s, t in zip(result["scans"], truth["scans"], strict=True):
        assert t["bevel_deg"] == 25.0
        assert s["tip_bevel_offset_mm"] == pytest.approx(face / 2)
        assert np.linalg.norm(np.subtract(s["tip_mm"], t["tip_mm"])) < 0.5
    assert main(["synth", str(tmp_path / "bad"), "--bevel-deg", "2"]) == 2


def test_write_study_reports_its_progress_scan_by_scan(tmp_path: Path) -> None:
    plan = offset_sweep_plan(-10.08, **SMALL)  # type: ignore[arg-type]
    seen: list[tuple[int, int, str]] = []
    written = write_study(
        plan,
        tmp_path / "study",
        StudyWriteOptions(render=RenderOptions(noise_hu=0.0)),
        progress=lambda done, total, what: seen.append((done, total, what)),
    )
    n = len(plan.scans)
    # told before every scan (with its name) and once at the end, in order
    assert seen == [(i, n, s.name) for i, s in enumerate(plan.scans)] + [(n, n, "")]
    # and every scan it announced was written
    assert len(written.series_files) == n


def _needle_section_hu_mm2(study: Path) -> float:
    """The needle's excess over air integrated across it (HU mm²), the median over the image
    rows it crosses in the middle scan: metal's excess times the needle's cross-section."""
    vol = load_volume(study / "scan_05")
    excess = np.asarray(vol.hu, dtype=float) + 1000.0  # (slice, row, col): air is 0
    per_row = excess.sum(axis=(0, 2)) * vol.geometry.pixel_spacing_mm[1] * vol.slice_spacing_mm
    lit = per_row > 0.5 * per_row.max()
    return float(np.median(per_row[lit]))


def test_cli_synth_gauge_renders_that_needle_and_says_its_diameter(tmp_path: Path) -> None:
    """`needlect synth --gauge G` renders a needle of G's outer diameter (its cross-section, in
    metal's excess integrated across it, scales as the diameter squared: 16 G against 20 G is
    (1.651 / 0.908)² = 3.31) and study.toml says the diameter where it is not 18 G's default,
    so that `needlect calibrate` measures the needle the study holds; an unknown gauge exits 2."""
    common = [
        "--rows", "256", "--cols", "256", "--pixel-mm", "1.0", "--thickness-mm", "1.0",
        "--slices", "12", "--no-clutter", "--no-clip", "--noise-hu", "0",
    ]  # fmt: skip
    sections = {}
    for gauge in (16, 18, 20):
        out = tmp_path / f"g{gauge}"
        assert main(["synth", str(out), "--gauge", str(gauge), *common]) == 0
        sections[gauge] = _needle_section_hu_mm2(out)
        top = tomllib.loads((out / "study.toml").read_text(encoding="utf-8"))
        truth = json.loads((out / "truth.json").read_text(encoding="utf-8"))
        diameter = {16: 1.651, 18: 1.27, 20: 0.908}[gauge]
        assert [s["diameter_mm"] for s in truth["scans"]] == [pytest.approx(diameter)] * 11
        if gauge == 18:
            assert "needle_diameter_mm" not in top
        else:
            assert top["needle_diameter_mm"] == pytest.approx(diameter)
            assert load_study(out).needle_diameter_mm == pytest.approx(diameter)
    assert sections[16] / sections[20] == pytest.approx((1.651 / 0.908) ** 2, rel=0.03)
    area_18 = math.pi * (1.27 / 2) ** 2
    assert sections[18] == pytest.approx((20000.0 + 1000.0) * area_18, rel=0.05)
    assert main(["synth", str(tmp_path / "bad"), "--gauge", "24", *common]) == 2
    assert not (tmp_path / "bad").exists()
