"""``needlect synth --background``: a needle rendered into a real CT series.

The backgrounds are small crops of real Philips head-phantom series (tests/data/realct/, BSD
2-Clause, see its LICENSE): 1 mm slices through the skull's vertex, and 2.5 mm slices with a
+16.5° gantry tilt.  The truth the tests hold the output to is independent of the renderer:
the files' own headers read with pydicom, the geometry the loader reads, the stored range of
12 bits, and the source files' bytes.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pydicom
import pytest

from needlect.app.cli import main
from needlect.io.pixels import load_volume
from needlect.synth.background import add_to_stored, read_background
from needlect.synth.background_study import write_background_study
from needlect.synth.background_sweep import BackgroundPlan, BackgroundScan
from needlect.synth.phantom import Needle
from tests.helpers.hardening import tree_digest

DATA = Path(__file__).parents[1] / "data" / "realct"
HEAD_1MM = DATA / "philips-head-bone-1mm-crop"
HEAD_TILT = DATA / "philips-head-tilt16.5-crop"
THETA_R_DEG = -10.08

#: what the study may change in a file's header (all else is the source's)
CHANGED = {
    "StudyInstanceUID",
    "SeriesInstanceUID",
    "SOPInstanceUID",
    "FrameOfReferenceUID",
    "SeriesNumber",
    "SeriesDescription",
    "DerivationDescription",
    "PixelData",
}


@pytest.fixture(scope="module")
def head_study(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, tuple[str, int]]]:
    """A 6-scan sweep over 30 mm on the 1 mm crop, and the crop's file digests from before."""
    before = tree_digest(HEAD_1MM)
    out = tmp_path_factory.mktemp("bg") / "study"
    argv = [
        "synth",
        str(out),
        "--background",
        str(HEAD_1MM),
        "--theta-r-deg",
        str(THETA_R_DEG),
        "--travel-mm",
        "30",
        "--scans",
        "6",
        "--tip-depth-mm",
        "12",
        "--center-x-mm",
        "0",
        "--center-z-mm",
        "813.7",
    ]
    assert main(argv) == 0
    return out, before


def test_background_leaves_the_series_untouched(
    head_study: tuple[Path, dict[str, tuple[str, int]]],
) -> None:
    _, before = head_study
    assert tree_digest(HEAD_1MM) == before


def test_background_truth_geometry_is_what_the_loader_reads(
    head_study: tuple[Path, dict[str, tuple[str, int]]],
) -> None:
    out, _ = head_study
    truth = json.loads((out / "truth.json").read_text())
    source = load_volume(HEAD_1MM)
    assert truth["kind"] == "offset-sweep" and truth["theta_r_deg"] == THETA_R_DEG
    assert len(truth["scans"]) == 6
    for scan in truth["scans"]:
        vol = load_volume(out / scan["path"])
        g = scan["geometry"]
        np.testing.assert_allclose(g["slice_origins_mm"], vol.slice_origins_mm, atol=1e-9)
        np.testing.assert_allclose(vol.slice_origins_mm, source.slice_origins_mm, atol=1e-9)
        np.testing.assert_allclose(g["row_axis"], vol.row_axis, atol=1e-12)
        np.testing.assert_allclose(g["col_axis"], vol.col_axis, atol=1e-12)
        assert g["pixel_mm"] == list(vol.pixel_spacing_mm)
        assert g["slice_thickness_mm"] == vol.slice_thickness_mm == 1.0
        # the truth's needle is one straight vertical needle, root above the tip, and
        # z_ct_mm is its midpoint's z
        tip, root = np.array(scan["tip_mm"]), np.array(scan["root_mm"])
        np.testing.assert_allclose(scan["direction"], [0.0, 1.0, 0.0], atol=1e-12)
        assert scan["z_ct_mm"] == pytest.approx(0.5 * (tip[2] + root[2]))
        assert scan["length_mm"] == pytest.approx(float(np.linalg.norm(tip - root)))
        # it enters from the air: root in air, skin below it, tip below the skin
        assert root[1] < scan["entry_mm"][1] < tip[1]
        assert scan["crosses_bone"]
    # one needle, translated along the sweep: x and z follow eq. 18 with θ_r
    y_w = np.array([s["y_w_mm"] for s in truth["scans"]])
    z = np.array([s["z_ct_mm"] for s in truth["scans"]])
    slope = np.polyfit(y_w, z, 1)[0]
    assert -np.degrees(np.arcsin(slope)) == pytest.approx(THETA_R_DEG, abs=1e-9)
    assert len({round(s["length_mm"], 9) for s in truth["scans"]}) == 1


def test_background_needle_is_where_the_truth_says_and_clipped(
    head_study: tuple[Path, dict[str, tuple[str, int]]],
) -> None:
    out, _ = head_study
    truth = json.loads((out / "truth.json").read_text())
    source = load_volume(HEAD_1MM)
    for scan in truth["scans"]:
        vol = load_volume(out / scan["path"])
        diff = vol.hu.astype(np.float64) - source.hu
        assert float(diff.min()) >= 0.0  # a needle only adds
        changed = np.argwhere(diff != 0)
        pts = vol.voxel_indices_to_patient(changed)
        tip, root = np.array(scan["tip_mm"]), np.array(scan["root_mm"])
        e = (tip - root) / np.linalg.norm(tip - root)
        along = (pts - root) @ e
        across = np.linalg.norm((pts - root) - np.outer(along, e), axis=1)
        # everything the needle changed lies near its axis (radius, blur and a 1 mm slice's
        # profile) and between its ends
        assert float(across.max()) < 8.0
        assert float(along.min()) > -3.0 and float(along.max()) < scan["length_mm"] + 3.0
        # the strong part (metal) is centred on the true axis in x: within a tenth of a pixel
        strong = diff > 1000
        sk, sr, sc = np.nonzero(strong)
        x = vol.voxel_indices_to_patient(np.stack([sk, sr, sc], axis=1))[:, 0]
        w = diff[strong]
        assert float(np.average(x, weights=w)) == pytest.approx(tip[0], abs=0.05)
        # 12-bit storage at intercept -1024: the 1 mm slice through the needle clips at 3071
        assert float(vol.hu.max()) == 3071.0
        assert scan["needle_peak_hu"] == 3071.0
    for f in (out / "scan_00").iterdir():
        ds = pydicom.dcmread(f)
        assert int(ds.pixel_array.max()) <= 4095 and ds.BitsStored == 12


def test_background_copies_the_headers_with_new_uids(
    head_study: tuple[Path, dict[str, tuple[str, int]]],
) -> None:
    out, _ = head_study
    sops: set[str] = set()
    series: set[str] = set()
    studies: set[str] = set()
    for folder in sorted(p for p in out.iterdir() if p.is_dir()):
        for f in sorted(folder.iterdir()):
            src = pydicom.dcmread(HEAD_1MM / f.name)
            ds = pydicom.dcmread(f)
            for elem in src:
                if elem.keyword in CHANGED:
                    continue
                assert elem.tag in ds, f"{f}: {elem.keyword} dropped"
                assert ds[elem.tag].value == elem.value, f"{f}: {elem.keyword} changed"
            for kw in ("StudyInstanceUID", "SeriesInstanceUID", "SOPInstanceUID"):
                assert ds.data_element(kw).value != src.data_element(kw).value
            assert ds.file_meta.MediaStorageSOPInstanceUID == ds.SOPInstanceUID
            assert ds.file_meta.TransferSyntaxUID == src.file_meta.TransferSyntaxUID
            sops.add(ds.SOPInstanceUID)
            series.add(ds.SeriesInstanceUID)
            studies.add(ds.StudyInstanceUID)
    assert len(sops) == 6 * 10 and len(series) == 6 and len(studies) == 1


def test_background_study_calibrates(head_study: tuple[Path, dict[str, tuple[str, int]]]) -> None:
    from needlect.app.pipeline import calibrate_study

    out, _ = head_study
    truth = json.loads((out / "truth.json").read_text())
    result = calibrate_study(out)
    assert result.fit is not None and not result.failed
    lo, hi = result.fit.theta_r_ci95_deg
    assert lo <= THETA_R_DEG <= hi
    assert abs(result.fit.theta_r_deg - THETA_R_DEG) < 1.0  # a 30 mm sweep of 6 scans
    for s, t in zip(result.scans, truth["scans"], strict=True):
        assert s.measurement is not None
        assert s.measurement.z_ct_mm == pytest.approx(t["z_ct_mm"], abs=0.4)
        assert np.linalg.norm(s.measurement.tip_mm - np.array(t["tip_mm"])) < 1.5


def test_background_on_a_tilted_stack_follows_the_slice_planes(tmp_path: Path) -> None:
    """A vertical needle crossing +16.5° tilted 2.5 mm slices: in each slice its excess is
    centred where the needle's axis pierces that slice's plane, as the file's own
    ImagePositionPatient and ImageOrientationPatient place it."""
    bg = read_background(HEAD_TILT)
    vol = bg.volume
    centre = vol.voxel_to_patient(np.array([[3.5, 31.5, 31.5]]))[0]
    needle = Needle(
        (float(centre[0]), float(centre[1] + 30.0), float(centre[2])),
        (float(centre[0]), float(centre[1] - 30.0), float(centre[2])),
    )
    plan = BackgroundPlan(
        scans=(BackgroundScan("scan_00", needle, {"y_w_mm": 0.0}, {"y_w_mm": 0.0}),),
        truth={"theta_r_deg": 0.0},
    )
    write_background_study(bg, plan, tmp_path / "study")
    hit = 0
    for f in sorted((tmp_path / "study" / "scan_00").iterdir()):
        ds, src = pydicom.dcmread(f), pydicom.dcmread(HEAD_TILT / f.name)
        diff = ds.pixel_array.astype(np.float64) - src.pixel_array
        ipp = np.array([float(v) for v in ds.ImagePositionPatient])
        iop = np.array([float(v) for v in ds.ImageOrientationPatient])
        col_axis, row_axis = iop[:3], iop[3:]
        normal = np.cross(col_axis, row_axis)
        sr, sc = (float(v) for v in ds.PixelSpacing)
        # where the axis root + t (0, 1, 0) meets the plane through ipp
        t = float((ipp - needle.root) @ normal) / float(normal @ needle.direction)
        pierce = needle.root + t * needle.direction
        # the needle lies 16.5° off the plane: a 2.5 mm slice holds 9 mm of it, which the
        # 26 mm image must hold whole (the profile's tails too) for the centroid to be fair
        r_pierce = float((pierce - ipp) @ row_axis) / sr
        if not 8.0 / sr < r_pierce < ds.Rows - 1 - 8.0 / sr:
            continue
        strong = diff > 0.3 * diff.max()
        r, c = np.nonzero(strong)
        pts = ipp + np.outer(r * sr, row_axis) + np.outer(c * sc, col_axis)
        centroid = np.average(pts, axis=0, weights=diff[strong])
        assert np.linalg.norm(centroid - pierce) < 0.6, f.name
        hit += 1
    assert hit >= 2


def test_add_to_stored_clips_keeps_unchanged_pixels_and_avoids_padding() -> None:
    # signed 16-bit at intercept 0 (a GE head): stores -32768..32767 HU; padding -1500
    stored = np.array([[-1500, 40, 30000, 1000]], dtype=np.int16)
    hu = np.array([[-1024.0, 40.0, 30000.0, 1000.0]], dtype=np.float32)  # padding read as air
    excess = np.array([[-476.0, 0.2, 5000.0, 0.0]])
    out = add_to_stored(
        stored,
        hu,
        excess,
        slope=1.0,
        intercept=0.0,
        bits_stored=16,
        pixel_representation=1,
        padding=(-1500, -1500),
    )
    # -1024 - 476 lands on the padding value: nudged off it; 0.2 HU changes nothing; the
    # 35000 HU wanted is clipped at 32767; an untouched padding pixel would stay padding
    assert out.tolist() == [[-1501, 40, 32767, 1000]]
    # 12-bit unsigned at intercept -1024: clips at 4095 stored (3071 HU)
    out12 = add_to_stored(
        np.array([[1064, 4000]], dtype=np.uint16),
        np.array([[40.0, 2976.0]], dtype=np.float32),
        np.array([[9000.0, 50.0]]),
        slope=1.0,
        intercept=-1024.0,
        bits_stored=12,
        pixel_representation=0,
    )
    assert out12.tolist() == [[4095, 4050]]


@pytest.mark.parametrize(
    ("make", "expect"),
    [
        (lambda tmp: tmp / "missing", "no such folder"),
        (lambda tmp: _text_folder(tmp), "no CT series found"),
        (lambda tmp: HEAD_1MM / "x", "no such folder"),
    ],
)
def test_background_bad_input_exits_2_naming_the_path(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], make: object, expect: str
) -> None:
    path = make(tmp_path)  # type: ignore[operator]
    assert main(["synth", str(tmp_path / "out"), "--background", str(path)]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and expect in err
    assert "Traceback" not in err


def _text_folder(tmp: Path) -> Path:
    folder = tmp / "notct"
    folder.mkdir()
    (folder / "readme.txt").write_text("not a CT series\n")
    return folder


def test_background_refuses_phantom_options_and_writing_into_the_series(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["synth", str(tmp_path / "o"), "--background", str(HEAD_1MM), "--rows", "64"]) == 2
    assert "--rows" in capsys.readouterr().err
    before = tree_digest(HEAD_1MM)
    assert main(["synth", str(HEAD_1MM / "study"), "--background", str(HEAD_1MM)]) == 2
    assert "never modified" in capsys.readouterr().err
    assert tree_digest(HEAD_1MM) == before and not (HEAD_1MM / "study").exists()


def test_a_needle_of_another_gauge_is_named_in_study_toml() -> None:
    """A study says what its needle is, as a lab that knows it writes it: an 18 G needle is the
    manifest's default and needs no word, a 20 G one its diameter (without it the detector
    looks for an 18 G needle's signal and refuses the thinner one as not metal)."""
    from needlect.io.study import DEFAULT_NEEDLE_DIAMETER_MM
    from needlect.synth.background_sweep import BackgroundSweep, plan_background_sweep
    from needlect.synth.phantom import gauge_diameter_mm

    volume = read_background(HEAD_1MM).volume
    where = {"travel_mm": 30.0, "n_scans": 4, "tip_depth_mm": 12.0, "center_x_mm": 0.0}
    plan = plan_background_sweep(volume, BackgroundSweep(gauge=18, center_z_mm=813.7, **where))
    assert gauge_diameter_mm(18) == pytest.approx(DEFAULT_NEEDLE_DIAMETER_MM)
    assert "needle_diameter_mm" not in plan.manifest_top
    plan = plan_background_sweep(volume, BackgroundSweep(gauge=20, center_z_mm=813.7, **where))
    assert plan.manifest_top == {"needle_diameter_mm": pytest.approx(gauge_diameter_mm(20))}
    assert plan.manifest_top["needle_diameter_mm"] < 1.0


def test_cli_background_gauge_renders_that_needle_and_names_it(tmp_path: Path) -> None:
    """`needlect synth --background ... --gauge 16` renders a 16 G needle (1.651 mm, in the
    truth) and study.toml says its diameter, which the study's reader returns."""
    import tomllib

    from needlect.io.manifest import load_study

    out = tmp_path / "g16"
    argv = [
        "synth", str(out), "--background", str(HEAD_1MM), "--gauge", "16",
        "--travel-mm", "30", "--scans", "4", "--tip-depth-mm", "12",
        "--center-x-mm", "0", "--center-z-mm", "813.7",
    ]  # fmt: skip
    assert main(argv) == 0
    truth = json.loads((out / "truth.json").read_text(encoding="utf-8"))
    assert [s["diameter_mm"] for s in truth["scans"]] == [pytest.approx(1.651)] * 4
    top = tomllib.loads((out / "study.toml").read_text(encoding="utf-8"))
    assert top["needle_diameter_mm"] == pytest.approx(1.651)
    assert load_study(out).needle_diameter_mm == pytest.approx(1.651)


def test_a_needle_stub_is_refused_by_its_length() -> None:
    """A tip in the 1 mm crop's skull lies 26 mm under the field of view's top: a stub that is
    mostly its ends and the bone around them, which the planner refuses with the length it
    would show rather than writing a study no scan of which can be measured whole.  Its tip
    12 mm under the skin leaves 37 mm in view, which it plans."""
    from needlect.errors import InvalidInputError
    from needlect.synth.background_sweep import (
        MIN_NEEDLE_MM,
        BackgroundSweep,
        plan_background_sweep,
    )

    volume = read_background(HEAD_1MM).volume
    where = {"travel_mm": 30.0, "n_scans": 4, "center_x_mm": 0.0, "center_z_mm": 813.7}
    with pytest.raises(InvalidInputError, match=r"only 2\d\.\d mm of needle would show"):
        plan_background_sweep(volume, BackgroundSweep(tip_in_bone=True, **where))
    plan = plan_background_sweep(volume, BackgroundSweep(tip_depth_mm=12.0, **where))
    assert all(s.needle.length_mm >= MIN_NEEDLE_MM for s in plan.scans)
