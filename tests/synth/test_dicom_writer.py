"""The synthetic DICOM writer, checked with plain pydicom (not with needlect's loader)."""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
from pydicom import dcmread

from needlect.errors import InvalidInputError
from needlect.synth.dicom_encode import (
    DEFLATED_EXPLICIT_VR_LITTLE_ENDIAN,
    EXPLICIT_VR_LITTLE_ENDIAN,
    HTJ2K_LOSSLESS,
    JPEG_2000_LOSSLESS,
    JPEG_EXTENDED_12BIT,
    JPEG_LOSSLESS_SV1,
    JPEG_LS_LOSSLESS,
    RLE_LOSSLESS,
)
from needlect.synth.dicom_writer import (
    CT_IMAGE_STORAGE,
    DicomWriteOptions,
    write_ct_series,
    write_scout,
)
from needlect.volume import CTVolume, SeriesIdentity


def _volume(tilt_deg: float = 0.0, n: int = 4) -> CTVolume:
    rng = np.random.default_rng(3)
    hu = rng.uniform(-1100.0, 3200.0, (n, 32, 40)).astype(np.float32)
    t = np.radians(tilt_deg)
    # tilted image planes, slice origins straight along the table (z): a GE-style tilted stack
    origins = np.array([[-12.0, -8.0, -40.0 + 2.5 * i] for i in range(n)])
    return CTVolume(
        hu=hu,
        slice_origins_mm=origins,
        row_axis=np.array([0.0, np.cos(t), -np.sin(t)]),
        col_axis=np.array([1.0, 0.0, 0.0]),
        pixel_spacing_mm=(0.7, 0.8),
        slice_thickness_mm=3.0,
        identity=SeriesIdentity("1.2.3"),
    )


def _raw_hu(path: Path) -> np.ndarray:
    ds = dcmread(path)
    raw = ds.pixel_array.astype(np.float64)
    return raw * float(ds.RescaleSlope) + float(ds.RescaleIntercept)


def _outside_fov(rows: int, cols: int) -> np.ndarray:
    r = (np.arange(rows) - (rows - 1) / 2.0)[:, None]
    c = (np.arange(cols) - (cols - 1) / 2.0)[None, :]
    return np.asarray(r * r + c * c > (min(rows, cols) / 2.0) ** 2)


@pytest.mark.parametrize(
    ("storage", "bits", "slope", "lo_hu", "hi_hu"),
    [
        ("int16", 16, 1.0, -32768.0, 32767.0),
        ("uint16", 16, 0.5, -1024.0, 65535 * 0.5 - 1024.0),
        ("uint16", 12, 1.0, -1024.0, 3071.0),  # a 12-bit scanner clips at 3071 HU
        ("int16", 12, 1.0, -2048.0, 2047.0),
    ],
)
def test_hu_quantised_and_clipped(
    tmp_path: Path, storage: str, bits: int, slope: float, lo_hu: float, hi_hu: float
) -> None:
    vol = _volume()
    opts = DicomWriteOptions(storage=storage, bits_stored=bits, rescale_slope=slope)  # type: ignore[arg-type]
    files = write_ct_series(vol, tmp_path, opts)
    assert len(files) == vol.n_slices
    for i, f in enumerate(files):
        expected = np.clip(vol.hu[i].astype(np.float64), lo_hu, hi_hu)
        assert np.max(np.abs(_raw_hu(f) - expected)) <= 0.5 * slope + 1e-6
        ds = dcmread(f, stop_before_pixels=True)
        assert ds.BitsStored == bits and ds.HighBit == bits - 1
        assert ds.PixelRepresentation == (1 if storage == "int16" else 0)


def test_geometry_tags(tmp_path: Path) -> None:
    vol = _volume(tilt_deg=20.0)
    files = write_ct_series(vol, tmp_path, DicomWriteOptions(file_names="sequential"))
    assert [f.name for f in files] == ["IM00001", "IM00002", "IM00003", "IM00004"]
    c, s = np.cos(np.radians(20.0)), np.sin(np.radians(20.0))
    for i, f in enumerate(files):
        ds = dcmread(f, stop_before_pixels=True)
        assert ds.SOPClassUID == CT_IMAGE_STORAGE
        assert ds.Modality == "CT"
        np.testing.assert_allclose(
            [float(v) for v in ds.ImagePositionPatient], [-12.0, -8.0, -40.0 + 2.5 * i], atol=1e-6
        )
        # IOP: first the direction along a row (column index grows), then down a column
        np.testing.assert_allclose(
            [float(v) for v in ds.ImageOrientationPatient], [1, 0, 0, 0, c, -s], atol=1e-6
        )
        assert [float(v) for v in ds.PixelSpacing] == [0.7, 0.8]
        assert float(ds.SliceThickness) == 3.0
        # the slice normal is (0, s, c): positions along it step 2.5*c
        assert float(ds.SpacingBetweenSlices) == pytest.approx(2.5 * c, abs=1e-5)
        assert float(ds.SliceLocation) == pytest.approx(
            (-8.0) * s + (-40.0 + 2.5 * i) * c, abs=1e-5
        )
        assert abs(float(ds.GantryDetectorTilt)) == pytest.approx(20.0, abs=1e-4)
        assert (ds.Rows, ds.Columns) == (32, 40)


def test_no_tilt_tag_when_axial(tmp_path: Path) -> None:
    files = write_ct_series(_volume(), tmp_path)
    assert "GantryDetectorTilt" not in dcmread(files[0], stop_before_pixels=True)


def test_deterministic_and_shuffled(tmp_path: Path) -> None:
    vol = _volume(n=12)
    a = write_ct_series(vol, tmp_path / "a", DicomWriteOptions(seed=5))
    b = write_ct_series(vol, tmp_path / "b", DicomWriteOptions(seed=5))
    c = write_ct_series(vol, tmp_path / "c", DicomWriteOptions(seed=6))
    assert [f.name for f in a] == [f.name for f in b]
    assert [hashlib.sha256(f.read_bytes()).hexdigest() for f in a] == [
        hashlib.sha256(f.read_bytes()).hexdigest() for f in b
    ]
    assert {f.name for f in a}.isdisjoint({f.name for f in c})
    assert all(len(f.name) == 16 and "." not in f.name for f in a)
    inst = [int(dcmread(f, stop_before_pixels=True).InstanceNumber) for f in a]
    assert sorted(inst) == list(range(1, 13)) and inst != list(range(1, 13))
    uids = {dcmread(f, stop_before_pixels=True).SeriesInstanceUID for f in a}
    uids_c = {dcmread(f, stop_before_pixels=True).SeriesInstanceUID for f in c}
    assert len(uids) == 1 and uids != uids_c


def test_series_numbers_do_not_collide_in_one_folder(tmp_path: Path) -> None:
    vol = _volume()
    a = write_ct_series(vol, tmp_path, DicomWriteOptions(series_number=1))
    b = write_ct_series(vol, tmp_path, DicomWriteOptions(series_number=2))
    assert len({*a, *b}) == 8 and len(list(tmp_path.iterdir())) == 8
    ua = dcmread(a[0], stop_before_pixels=True)
    ub = dcmread(b[0], stop_before_pixels=True)
    assert ua.SeriesInstanceUID != ub.SeriesInstanceUID
    assert ua.StudyInstanceUID == ub.StudyInstanceUID


def test_explicit_uids(tmp_path: Path) -> None:
    opts = DicomWriteOptions(series_uid="1.2.3.4", study_uid="1.2.3", frame_of_reference_uid="1.9")
    ds = dcmread(write_ct_series(_volume(), tmp_path, opts)[0], stop_before_pixels=True)
    assert (ds.SeriesInstanceUID, ds.StudyInstanceUID, ds.FrameOfReferenceUID) == (
        "1.2.3.4",
        "1.2.3",
        "1.9",
    )


def test_padding_outside_fov(tmp_path: Path) -> None:
    vol = _volume()
    files = write_ct_series(vol, tmp_path, DicomWriteOptions(pixel_padding_value=-2000))
    outside = _outside_fov(32, 40)
    assert outside.any() and (~outside).any()
    for i, f in enumerate(files):
        ds = dcmread(f)
        assert ds.PixelPaddingValue == -2000
        raw = ds.pixel_array
        assert np.all(raw[outside] == -2000)
        assert not np.any(raw[~outside] == -2000)
        np.testing.assert_allclose(raw[~outside], np.rint(vol.hu[i][~outside]), atol=0.5)


@pytest.mark.parametrize(
    "ts",
    [
        DEFLATED_EXPLICIT_VR_LITTLE_ENDIAN,
        RLE_LOSSLESS,
        JPEG_LS_LOSSLESS,
        JPEG_2000_LOSSLESS,
        JPEG_LOSSLESS_SV1,  # plain pydicom decodes it with GDCM here: another codec
        HTJ2K_LOSSLESS,  # OpenJPH writes it, pylibjpeg-openjpeg reads it
    ],
)
def test_transfer_syntaxes_lossless(tmp_path: Path, ts: str) -> None:
    vol = _volume()
    opts = DicomWriteOptions(transfer_syntax=ts, storage="uint16", bits_stored=12)
    files = write_ct_series(vol, tmp_path, opts)
    for i, f in enumerate(files):
        ds = dcmread(f)
        assert ds.file_meta.TransferSyntaxUID == ts
        expected = np.clip(vol.hu[i].astype(np.float64), -1024.0, 3071.0)
        assert np.max(np.abs(_raw_hu(f) - expected)) <= 0.5


def test_htj2k_is_a_high_throughput_codestream_of_signed_samples(tmp_path: Path) -> None:
    """HTJ2K, not plain JPEG 2000 under its name: the codestream has a CAP marker segment
    whose Pcap says Part 15, codes signed samples as signed (SIZ's Ssiz), and
    decodes to the stored values."""
    import imagecodecs
    from pydicom.encaps import generate_frames

    vol = _volume()
    files = write_ct_series(vol, tmp_path, DicomWriteOptions(transfer_syntax=HTJ2K_LOSSLESS))
    for i, f in enumerate(files):
        ds = dcmread(f)
        assert (ds.file_meta.TransferSyntaxUID, ds.PixelRepresentation) == (HTJ2K_LOSSLESS, 1)
        (frame,) = generate_frames(ds.PixelData, number_of_frames=1)
        assert frame[:4] == b"\xff\x4f\xff\x51"  # SOC, SIZ
        ssiz = frame[4 + 2 + 36]  # after SIZ's length, Rsiz, sizes, offsets and Csiz
        assert ssiz & 0x80 and (ssiz & 0x7F) + 1 == 16  # signed, 16 bits
        cap = frame.find(b"\xff\x50", 0, frame.find(b"\xff\x90"))  # in the main header
        pcap = int.from_bytes(frame[cap + 4 : cap + 8], "big")  # bit i from the top: Part i
        assert cap > 0 and pcap & (1 << (32 - 15))
        stored = imagecodecs.htj2k_decode(frame)
        np.testing.assert_array_equal(stored, np.rint(vol.hu[i]).astype(np.int16))


def test_jpeg_extended_12_bit_is_lossy_and_12_bit_unsigned(tmp_path: Path) -> None:
    import imagecodecs
    from pydicom.encaps import generate_frames

    vol = _volume()
    opts = DicomWriteOptions(transfer_syntax=JPEG_EXTENDED_12BIT, storage="uint16", bits_stored=12)
    files = write_ct_series(vol, tmp_path, opts)
    for i, f in enumerate(files):
        ds = dcmread(f)
        assert ds.file_meta.TransferSyntaxUID == JPEG_EXTENDED_12BIT
        assert (ds.BitsStored, ds.PixelRepresentation, ds.LossyImageCompression) == (12, 0, "01")
        (frame,) = generate_frames(ds.PixelData, number_of_frames=1)
        assert frame[:2] == b"\xff\xd8" and b"\xff\xc1" in frame  # SOI, SOF1 (extended)
        stored = imagecodecs.jpeg8_decode(frame).astype(np.float64)
        hu = stored * float(ds.RescaleSlope) + float(ds.RescaleIntercept)
        expected = np.clip(vol.hu[i].astype(np.float64), -1024.0, 3071.0)
        # uniform noise is JPEG's worst case; the coding error stays a fraction of the range
        assert float(np.median(np.abs(hu - expected))) < 60.0
    # signed or 16-bit samples do not fit 12-bit JPEG Extended
    with pytest.raises(InvalidInputError, match="storage must be 'uint16' and bits_stored 12"):
        write_ct_series(vol, tmp_path / "x", DicomWriteOptions(transfer_syntax=JPEG_EXTENDED_12BIT))


def test_bad_options_are_domain_errors(tmp_path: Path) -> None:
    vol = _volume()
    with pytest.raises(InvalidInputError, match="bits_stored"):
        write_ct_series(vol, tmp_path, DicomWriteOptions(bits_stored=10))
    with pytest.raises(InvalidInputError, match="pixel_padding_value"):
        write_ct_series(vol, tmp_path, DicomWriteOptions(pixel_padding_value=-3000, bits_stored=12))
    with pytest.raises(InvalidInputError, match="transfer_syntax"):
        write_ct_series(vol, tmp_path, DicomWriteOptions(transfer_syntax="1.2.840.10008.1.2.4.50"))
    assert not list(tmp_path.iterdir())


def test_scout_shares_series(tmp_path: Path) -> None:
    files = write_ct_series(_volume(), tmp_path, DicomWriteOptions(seed=2))
    scout = write_scout(tmp_path, files[0])
    a = dcmread(scout)
    b = dcmread(files[0], stop_before_pixels=True)
    assert a.SeriesInstanceUID == b.SeriesInstanceUID
    assert list(a.ImageType) == ["ORIGINAL", "PRIMARY", "LOCALIZER"]
    assert [float(v) for v in a.ImageOrientationPatient] != [
        float(v) for v in b.ImageOrientationPatient
    ]
    assert a.pixel_array.shape == (a.Rows, a.Columns)
    assert write_scout(tmp_path, files[0], name="scout") == tmp_path / "scout"
    with pytest.raises(InvalidInputError, match="junk"):
        (tmp_path / "junk").write_bytes(b"not dicom")
        write_scout(tmp_path, tmp_path / "junk")


def test_default_transfer_syntax_is_explicit_le(tmp_path: Path) -> None:
    ds = dcmread(write_ct_series(_volume(), tmp_path)[0], stop_before_pixels=True)
    assert ds.file_meta.TransferSyntaxUID == EXPLICIT_VR_LITTLE_ENDIAN
