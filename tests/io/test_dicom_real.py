"""The DICOM loader on real scanner files no one here wrote (pydicom and pydicom-data).

Expected HU come from plain pydicom: raw stored values times RescaleSlope plus RescaleIntercept,
with padding (PixelPaddingValue) replaced by -1024 HU by hand.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from pydicom import dcmread
from pydicom.data import get_testdata_file

from needlect.io.folder import index_folder
from needlect.io.pixels import load_series, load_volume


def _testfile(name: str) -> Path:
    p = get_testdata_file(name, download=False)  # never touch the (closed) network
    if p is None:
        pytest.skip(f"{name} is not installed (pydicom-data missing)")
    return Path(p)


def _expected_hu(path: Path, frame: int | None = None) -> np.ndarray:
    ds = dcmread(path)
    raw = ds.pixel_array
    if frame is not None:
        raw = raw[frame]
    if "SharedFunctionalGroupsSequence" in ds:
        pvt = ds.SharedFunctionalGroupsSequence[0].PixelValueTransformationSequence[0]
        slope, icpt = float(pvt.RescaleSlope), float(pvt.RescaleIntercept)
    else:
        slope, icpt = float(ds.RescaleSlope), float(ds.RescaleIntercept)
    hu = raw.astype(np.float64) * slope + icpt
    if "PixelPaddingValue" in ds:
        hu[raw == ds.PixelPaddingValue] = -1024.0
    return hu


def _copy(files: list[Path], folder: Path) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for f in files:
        shutil.copyfile(f, folder / f.name)
    return folder


def test_ct_small(tmp_path: Path) -> None:
    src = _testfile("CT_small.dcm")
    vol = load_volume(_copy([src], tmp_path))
    ds = dcmread(src)
    assert vol.shape == (1, 128, 128)
    np.testing.assert_allclose(vol.hu[0], _expected_hu(src))
    # spot values read independently: HU = raw + (-1024) at slope 1
    assert float(ds.RescaleIntercept) == -1024.0 and float(ds.RescaleSlope) == 1.0
    for r, c in [(0, 0), (64, 64), (100, 37)]:
        assert vol.hu[0, r, c] == pytest.approx(float(ds.pixel_array[r, c]) - 1024.0)
    # a feet-first supine file: its origin in the scanner's frame has x and z reversed
    assert ds.PatientPosition == "FFS"
    np.testing.assert_allclose(
        vol.slice_origins_mm[0],
        np.multiply([float(v) for v in ds.ImagePositionPatient], [-1, 1, -1]),
    )
    assert vol.pixel_spacing_mm == pytest.approx(tuple(float(v) for v in ds.PixelSpacing))
    assert vol.identity.series_uid == ds.SeriesInstanceUID
    assert vol.slice_thickness_mm == pytest.approx(float(ds.SliceThickness))


def test_ge_series_instance_numbers_against_z(tmp_path: Path) -> None:
    src = _testfile("CT_small.dcm").parent / "dicomdirtests" / "98892001" / "CT5N"
    files = sorted(src.iterdir())
    by_file = {f.name: dcmread(f, stop_before_pixels=True) for f in files}
    z = {n: float(d.ImagePositionPatient[2]) for n, d in by_file.items()}
    inst = {n: int(d.InstanceNumber) for n, d in by_file.items()}
    folder = _copy(files, tmp_path)
    info = index_folder(folder).series[0]
    order = [Path(f).name for f in info.files]
    assert order == sorted(z, key=z.get)  # ascending z (the normal is +z for this IOP)
    assert [inst[n] for n in order] == sorted(inst.values(), reverse=True)  # InstanceNumber falls
    np.testing.assert_allclose(info.slice_positions_mm, sorted(z.values()), atol=1e-6)
    assert info.slice_positions_mm[0] == pytest.approx(-1.2375)
    assert np.diff(info.slice_positions_mm) == pytest.approx([2.5] * 4)
    # a real feet-first series: turned into the scanner's frame (x and z reversed), which the
    # one note says; positions along the (turned) normal are the same
    assert info.uniform_spacing and len(info.warnings) == 1
    assert "feet first, supine (PatientPosition FFS)" in info.warnings[0]
    ipp = {n: [float(v) for v in d.ImagePositionPatient] for n, d in by_file.items()}
    np.testing.assert_allclose(
        info.slice_origins_mm, [np.multiply(ipp[n], [-1, 1, -1]) for n in order], atol=1e-6
    )
    vol = load_series(info)
    for i, name in enumerate(order):
        np.testing.assert_allclose(vol.hu[i], _expected_hu(folder / name))
    # padding (-2000 raw) never shows as tissue
    assert float(vol.hu.min()) >= -1024.0


def test_series_with_202_mm_gap(tmp_path: Path) -> None:
    src = _testfile("CT_small.dcm").parent / "dicomdirtests" / "77654033" / "CT2"
    folder = _copy(sorted(src.iterdir()), tmp_path)
    info = index_folder(folder).series[0]
    assert info.n_slices == 4
    gaps = [w for w in info.warnings if w.startswith("gap of")]
    assert len(gaps) == 1 and "gap of 202.50 mm" in gaps[0]
    assert info.patient_from_voxel is None and not info.uniform_spacing
    vol = load_series(info)
    for i, f in enumerate(info.files):
        np.testing.assert_allclose(vol.hu[i], _expected_hu(Path(f)))
    # per-slice origins stay exact across the gap
    np.testing.assert_allclose(vol.voxel_to_patient([1.0, 0.0, 0.0])[2], 103.019997, atol=1e-5)


def test_localizers_in_real_export_are_skipped(tmp_path: Path) -> None:
    src = _testfile("CT_small.dcm").parent / "dicomdirtests" / "98892001"
    shutil.copytree(src, tmp_path / "98892001")
    index = index_folder(tmp_path)
    assert [s.n_slices for s in index.series] == [5]
    reasons = [s.reason for s in index.skipped if "CT2N" in s.file]
    assert reasons and all("localizer" in r for r in reasons)


@pytest.mark.parametrize("name", ["693_J2KR.dcm", "explicit_VR-UN.dcm"])
def test_jpeg2000_lossless_ct(tmp_path: Path, name: str) -> None:
    src = _testfile(name)
    vol = load_volume(_copy([src], tmp_path))
    assert vol.shape == (1, 512, 512)
    np.testing.assert_allclose(vol.hu[0], _expected_hu(src))


def test_jpeg2000_lossless_equals_uncompressed(tmp_path: Path) -> None:
    j2k = load_volume(_copy([_testfile("693_J2KR.dcm")], tmp_path / "j2k"))
    unc = load_volume(_copy([_testfile("693_UNCR.dcm")], tmp_path / "unc"))
    np.testing.assert_array_equal(j2k.hu, unc.hu)
    np.testing.assert_array_equal(j2k.slice_origins_mm, unc.slice_origins_mm)
    assert j2k.hu.min() >= -1024.0


def test_jpeg2000_lossy_ct_close_to_uncompressed(tmp_path: Path) -> None:
    lossy = load_volume(_copy([_testfile("693_J2KI.dcm")], tmp_path / "j2k"))
    unc = load_volume(_copy([_testfile("693_UNCI.dcm")], tmp_path / "unc"))
    inside = unc.hu > -1000  # away from padding
    assert float(np.median(np.abs(lossy.hu[inside] - unc.hu[inside]))) < 20.0


def test_jpeg_lossless_ct(tmp_path: Path) -> None:
    src = _testfile("bad_sequence.dcm")  # a real CT, JPEG Lossless SV1, 512x512
    vol = load_volume(_copy([src], tmp_path))
    assert vol.shape == (1, 512, 512)
    np.testing.assert_allclose(vol.hu[0], _expected_hu(src))


def test_enhanced_ct_multiframe_out_of_order(tmp_path: Path) -> None:
    src = _testfile("eCT_Supplemental.dcm")
    folder = _copy([src], tmp_path)
    info = index_folder(folder).series[0]
    # frame 0 is at z = -159, frame 1 at z = -149; the normal (-x cross y) is -z
    assert info.frames == (1, 0)
    assert info.slice_positions_mm == pytest.approx((149.0, 159.0))
    np.testing.assert_allclose(info.col_axis, [-1.0, 0.0, 0.0])
    np.testing.assert_allclose(info.row_axis, [0.0, 1.0, 0.0])
    assert info.pixel_spacing_mm == pytest.approx((0.388672, 0.388672))
    assert info.slice_thickness_mm == pytest.approx(10.0)
    np.testing.assert_allclose(
        info.slice_origins_mm, [[99.5, -301.5, -149.0], [99.5, -301.5, -159.0]]
    )
    vol = load_series(info)
    assert vol.shape == (2, 512, 512)
    np.testing.assert_allclose(vol.hu[0], _expected_hu(src, frame=1))
    np.testing.assert_allclose(vol.hu[1], _expected_hu(src, frame=0))
    assert vol.source_files == (str(folder / src.name),) * 2


def test_raw_header_reader_agrees_with_pydicom_on_pydicoms_test_files() -> None:
    """Every file of pydicom's own test corpus (real exports from many vendors, and files made
    to be awkward: odd sequences, private tags, deflate, big endian, truncations) gives the
    same index entry whether its header is read without pydicom (needlect.io.dicomraw: the plain
    files) or through pydicom."""
    import pydicom

    from needlect.io.dicomraw import read_raw_header
    from needlect.io.headers import _read_header

    corpus = Path(pydicom.__file__).parent / "data" / "test_files"
    files = sorted(p for p in corpus.rglob("*") if p.is_file() and p.suffix not in (".py", ".pyc"))
    assert len(files) > 100
    raw_ct = 0
    for f in files:
        got, want = _read_header(str(f)), _read_header(str(f), raw=False)
        assert got == want, f.name
        if want.skip is None and read_raw_header(f) is not None:
            raw_ct += 1
    assert raw_ct >= 5  # CT_small.dcm and others go the fast way


# pydicom's own reference values for its JPEG test files (pydicom's tests/pixels/
# pixels_reference.py), decoded through needlect's imagecodecs plugin
JPEG_REFERENCES = {
    # JPEG Extended, 12-bit (GDCM refuses it); JPEG-lossy.dcm has an invalid scan stop value
    "JPGExtended.dcm": [(420, 140, 141, (244,)), (230, 120, 121, (95,))],
    "JPEG-lossy.dcm": [(420, 140, 141, (244,)), (230, 120, 121, (95,))],
    # JPEG Lossless, selection value 1: signed 16-bit and unsigned 8-bit
    "JPEG-LL.dcm": [(400, 124, 132, (60, 58, 61, 68, 59, 65, 64, 67)),
                    (600, 124, 132, (3, 1, 2, 0, 2, 1, 2, 0))],
    "JPGLosslessP14SV1_1s_1f_8b.dcm": [(300, 512, 520, (26, 26, 25, 22, 19, 16, 14, 15)),
                                       (600, 512, 520, (45, 43, 41, 38, 33, 30, 26, 21))],
}  # fmt: skip


@pytest.mark.parametrize("name", sorted(JPEG_REFERENCES))
def test_jpeg_extended_and_lossless_through_imagecodecs(name: str) -> None:
    from needlect.io.jpeg_decoder import PLUGIN
    from needlect.io.pixels import _decoding_plugin

    ds = dcmread(_testfile(name))
    assert _decoding_plugin(ds.file_meta.TransferSyntaxUID) == PLUGIN  # not GDCM
    ds.pixel_array_options(decoding_plugin=PLUGIN)
    arr = ds.pixel_array
    assert arr.shape == (ds.Rows, ds.Columns)
    assert arr.dtype.kind == ("i" if ds.PixelRepresentation else "u")
    for row, c0, c1, expected in JPEG_REFERENCES[name]:
        assert tuple(int(v) for v in arr[row, c0:c1]) == expected


@pytest.mark.parametrize("name", ["JPEG-LL.dcm", "JPGLosslessP14SV1_1s_1f_8b.dcm"])
def test_jpeg_lossless_equals_gdcm(name: str) -> None:
    """The whole image, decoded by imagecodecs' libjpeg-turbo and by GDCM, is the same."""
    from needlect.io.jpeg_decoder import PLUGIN
    from needlect.io.pixels import _add_jpeg_plugin

    _add_jpeg_plugin()
    ds = dcmread(_testfile(name))
    ds.pixel_array_options(decoding_plugin=PLUGIN)
    ours = ds.pixel_array.copy()
    ref = dcmread(_testfile(name))
    ref.pixel_array_options(decoding_plugin="gdcm")
    np.testing.assert_array_equal(ours, ref.pixel_array)
