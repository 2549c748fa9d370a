"""The DICOM loader on series written by our writer, checked against the truth volume."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from pydicom import dcmread

from needlect.app.cli import main
from needlect.errors import DicomError, InvalidInputError
from needlect.io.folder import index_folder
from needlect.io.pixels import _to_hu, load_series, load_volume
from needlect.io.series import SeriesInfo
from needlect.io.slices import SliceHeader
from needlect.limits import MAX_PIXEL_BYTES_PER_FILE
from needlect.notes import is_informational
from needlect.synth.dicom_encode import (
    DEFLATED_EXPLICIT_VR_LITTLE_ENDIAN,
    HTJ2K,
    HTJ2K_LOSSLESS,
    JPEG_2000_LOSSLESS,
    JPEG_EXTENDED_12BIT,
    JPEG_LOSSLESS,
    JPEG_LOSSLESS_SV1,
    JPEG_LS_LOSSLESS,
    RLE_LOSSLESS,
)
from needlect.synth.dicom_writer import DicomWriteOptions, write_ct_series, write_scout
from needlect.volume import CTVolume
from tests.helpers.dicom_factory import (
    copy_dicomdir,
    rewrite,
    truth_volume,
    write_dose_screenshot,
    write_junk,
)


def _only(folder: Path) -> SeriesInfo:
    index = index_folder(folder)
    assert len(index.series) == 1, [s.series_uid for s in index.series]
    return index.series[0]


def _assert_matches(vol: CTVolume, truth: CTVolume, tol_hu: float = 0.5) -> None:
    assert vol.shape == truth.shape
    np.testing.assert_allclose(vol.slice_origins_mm, truth.slice_origins_mm, atol=1e-4)
    np.testing.assert_allclose(vol.row_axis, truth.row_axis, atol=1e-5)
    np.testing.assert_allclose(vol.col_axis, truth.col_axis, atol=1e-5)
    np.testing.assert_allclose(vol.pixel_spacing_mm, truth.pixel_spacing_mm)
    assert float(np.max(np.abs(vol.hu - truth.hu))) <= tol_hu + 1e-4


# ----------------------------------------------------------------------------- ordering
def test_shuffled_names_and_instance_numbers_sorted_by_position(tmp_path: Path) -> None:
    truth = truth_volume(n=10)
    files = write_ct_series(truth, tmp_path, DicomWriteOptions(seed=4))
    inst = [int(dcmread(f, stop_before_pixels=True).InstanceNumber) for f in files]
    assert inst != sorted(inst)  # InstanceNumber does not follow z
    assert [f.name for f in files] != sorted(f.name for f in files)  # nor do the names
    info = _only(tmp_path)
    assert info.files == tuple(str(f) for f in files)
    np.testing.assert_allclose(info.slice_positions_mm, truth.slice_positions_mm, atol=1e-4)
    assert info.uniform_spacing and info.warnings == ()
    assert info.patient_from_voxel is not None
    np.testing.assert_allclose(info.patient_from_voxel, truth.patient_from_voxel, atol=1e-4)
    vol = load_series(info)
    _assert_matches(vol, truth)
    assert vol.identity.series_uid == info.series_uid
    assert vol.source_files == info.files
    # the bright marker of slice i sits where the truth put it
    for i in range(truth.n_slices):
        assert vol.hu[i, i % 32, (2 * i) % 40] == pytest.approx(2500.0, abs=0.5)


def test_descending_axis_sorted_along_normal(tmp_path: Path) -> None:
    # feet-first-like orientation: the normal points to -z, so ascending position = falling z
    base = truth_volume(n=5)
    truth = CTVolume(
        hu=base.hu,
        slice_origins_mm=base.slice_origins_mm[::-1] * np.array([1, 1, 1]),
        row_axis=[0.0, 1.0, 0.0],
        col_axis=[-1.0, 0.0, 0.0],
        pixel_spacing_mm=base.pixel_spacing_mm,
        slice_thickness_mm=2.5,
        identity=base.identity,
    )
    assert np.all(np.diff(truth.slice_origins_mm[:, 2]) < 0)
    write_ct_series(truth, tmp_path)
    info = _only(tmp_path)
    assert np.all(np.diff(info.slice_positions_mm) > 0)
    _assert_matches(load_series(info), truth)


# ----------------------------------------------------------------------------- messy folders
def test_vendor_index_files_of_a_console_export_are_skipped_by_name(tmp_path: Path) -> None:
    """A Philips-style export: DIRFILE, LOCKFILE and VERSION beside the image folders.  They are
    skipped by name (a DIRFILE is a vendor index, whatever its bytes look like: here a copy of a
    CT slice) and the series is indexed whole."""
    truth = truth_volume(n=5, seed=4)
    files = write_ct_series(truth, tmp_path / "DICOM" / "S0001", DicomWriteOptions(seed=4))
    (tmp_path / "DIRFILE").write_bytes(files[0].read_bytes())
    (tmp_path / "DICOM" / "dirfile").write_bytes(b"\x00" * 300)
    (tmp_path / "LOCKFILE").write_bytes(b"")
    (tmp_path / "VERSION").write_text("1.0\n")
    index = index_folder(tmp_path)
    assert [s.n_slices for s in index.series] == [5]
    reasons = {os.path.relpath(s.file, tmp_path): s.reason for s in index.skipped}
    assert set(reasons) == {"DIRFILE", "DICOM/dirfile", "LOCKFILE", "VERSION"}
    assert all("vendor index file" in r for r in reasons.values())
    _assert_matches(load_series(index.series[0]), truth)


def test_flat_mixed_folder_with_junk_scout_dicomdir_and_dose_screenshot(tmp_path: Path) -> None:
    t1 = truth_volume(n=6, seed=1)
    t2 = truth_volume(n=4, seed=2, origin_mm=(-14.0, -11.0, 100.0), step_mm=5.0)
    t3 = truth_volume(n=5, seed=3, tilt_deg=-20.0)
    f1 = write_ct_series(t1, tmp_path, DicomWriteOptions(series_number=3, seed=9))
    write_ct_series(t2, tmp_path, DicomWriteOptions(series_number=1, seed=9))
    write_ct_series(t3, tmp_path, DicomWriteOptions(series_number=2, seed=9, storage="uint16"))
    junk = write_junk(tmp_path)
    dicomdir = copy_dicomdir(tmp_path)
    scout = write_scout(tmp_path, f1[0])
    dose = write_dose_screenshot(tmp_path, f1[0])

    index = index_folder(tmp_path)
    assert [s.series_number for s in index.series] == [1, 2, 3]
    assert [s.n_slices for s in index.series] == [4, 5, 6]
    reasons = {Path(s.file).name: s.reason for s in index.skipped}
    for j in junk:
        assert "not a DICOM file" in reasons[j.name]
    assert "DICOMDIR" in reasons[dicomdir.name]
    assert "localizer" in reasons[scout.name]
    assert "Secondary Capture" in reasons[dose.name] and "Modality CT" in reasons[dose.name]
    s3 = index.series[2]
    assert any("skipped 2 file(s) of this series" in w for w in s3.warnings), s3.warnings
    for info, truth in zip(index.series, (t2, t3, t1), strict=True):
        _assert_matches(load_series(info), truth)
    assert index.series[1].gantry_tilt_deg == pytest.approx(20.0, abs=1e-3)
    with pytest.raises(InvalidInputError, match="holds 3 CT series"):
        load_volume(tmp_path)


def test_scout_with_series_orientation_minority_is_skipped(tmp_path: Path) -> None:
    truth = truth_volume(n=6)
    files = write_ct_series(truth, tmp_path)
    # an image that claims ORIGINAL\PRIMARY\AXIAL but is coronal: a scout by its orientation
    odd = tmp_path / "odd"
    shutil.copyfile(files[0], odd)
    rewrite(odd, ImageOrientationPatient=[1, 0, 0, 0, 0, -1], SOPInstanceUID="1.2.3.4.5")
    info = _only(tmp_path)
    assert info.n_slices == 6 and str(odd) not in info.files
    skipped = {s.file: s.reason for s in index_folder(tmp_path).skipped}
    assert "differs from the series' majority" in skipped[str(odd)]
    _assert_matches(load_series(info), truth)


def test_mixed_orientations_without_majority_are_refused(tmp_path: Path) -> None:
    truth = truth_volume(n=4)
    files = write_ct_series(truth, tmp_path)
    for f in files[:2]:
        rewrite(f, ImageOrientationPatient=[1, 0, 0, 0, 0, -1])
    info = _only(tmp_path)
    assert info.error is not None and "mixed orientation" in info.error
    with pytest.raises(DicomError, match="mixed orientation"):
        load_series(info)


# ----------------------------------------------------------------------------- pixel storage
@pytest.mark.parametrize(
    ("storage", "bits", "slope"),
    [("int16", 16, 1.0), ("uint16", 16, 1.0), ("uint16", 12, 1.0), ("int16", 12, 0.5)],
)
def test_signed_unsigned_bits_stored_and_slope(
    tmp_path: Path, storage: str, bits: int, slope: float
) -> None:
    truth = truth_volume(n=4)
    opts = DicomWriteOptions(storage=storage, bits_stored=bits, rescale_slope=slope)  # type: ignore[arg-type]
    write_ct_series(truth, tmp_path, opts)
    vol = load_volume(tmp_path)
    assert vol.hu.dtype == np.float32
    # the truth spans -940..2500 HU: storable everywhere in these settings except the 12-bit
    # signed case with slope 0.5 (-1024..1023.5 HU), where the writer clips
    lo, hi = (-1024.0, 1023.5) if (bits, slope) == (12, 0.5) else (-3000.0, 3071.0)
    expected = np.clip(truth.hu, lo, hi)
    assert float(np.max(np.abs(vol.hu - expected))) <= 0.5 * slope + 1e-4
    # whole-number HU exactly when the slope (and intercept) are whole numbers
    assert vol.integer_hu == (slope == 1.0)
    if vol.integer_hu:
        assert np.array_equal(vol.hu, np.rint(vol.hu))


def test_unsigned_high_bits_are_masked(tmp_path: Path) -> None:
    truth = truth_volume(n=3)
    files = write_ct_series(truth, tmp_path, DicomWriteOptions(storage="uint16", bits_stored=12))
    ds = dcmread(files[1])
    raw = ds.pixel_array.copy()
    ds.PixelData = (raw | 0xF000).astype("<u2").tobytes()  # garbage above BitsStored
    ds.save_as(files[1], enforce_file_format=True)
    vol = load_volume(tmp_path)
    np.testing.assert_allclose(vol.hu[1], raw.astype(np.float64) - 1024.0)


def test_padding_value_becomes_air(tmp_path: Path) -> None:
    truth = truth_volume(n=3, rows=32, cols=32)
    write_ct_series(truth, tmp_path, DicomWriteOptions(pixel_padding_value=-2000))
    vol = load_volume(tmp_path)
    r = (np.arange(32) - 15.5)[:, None]
    c = (np.arange(32) - 15.5)[None, :]
    outside = r * r + c * c > 16.0**2
    assert np.all(vol.hu[:, outside] == -1024.0)
    assert float(np.max(np.abs(vol.hu[:, ~outside] - truth.hu[:, ~outside]))) <= 0.5 + 1e-4


def test_padding_range_limit(tmp_path: Path) -> None:
    truth = truth_volume(n=3)
    files = write_ct_series(truth, tmp_path, DicomWriteOptions(file_names="sequential"))
    ds = dcmread(files[0])
    raw = ds.pixel_array.copy()
    raw[:4, :] = -3000  # padding written as a range -3000..-2500
    raw[4, :] = -2600
    ds.PixelData = raw.astype("<i2").tobytes()
    ds.add_new(0x00280120, "SS", -3000)  # PixelPaddingValue
    ds.add_new(0x00280121, "SS", -2500)  # PixelPaddingRangeLimit
    ds.save_as(files[0], enforce_file_format=True)
    vol = load_volume(tmp_path)
    assert np.all(vol.hu[0, :5] == -1024.0)
    np.testing.assert_allclose(vol.hu[0, 5:], truth.hu[0, 5:], atol=0.5)


@pytest.mark.parametrize(
    "ts",
    [
        RLE_LOSSLESS,
        DEFLATED_EXPLICIT_VR_LITTLE_ENDIAN,
        JPEG_LS_LOSSLESS,
        JPEG_2000_LOSSLESS,
        JPEG_LOSSLESS_SV1,
        JPEG_LOSSLESS,  # process 14 with predictor 6
        HTJ2K_LOSSLESS,  # written by OpenJPH (imagecodecs), read by pylibjpeg-openjpeg
    ],
)
def test_compressed_transfer_syntaxes(tmp_path: Path, ts: str) -> None:
    # the writer refuses (InvalidInputError) when an encoder is missing; all are installed here
    truth = truth_volume(n=4, tilt_deg=7.0)
    write_ct_series(truth, tmp_path, DicomWriteOptions(transfer_syntax=ts, storage="uint16"))
    info = _only(tmp_path)
    assert dcmread(info.files[0], stop_before_pixels=True).file_meta.TransferSyntaxUID == ts
    _assert_matches(load_series(info), truth)


@pytest.mark.parametrize(
    ("ts", "bits"), [(JPEG_LOSSLESS_SV1, 16), (JPEG_LOSSLESS_SV1, 12), (HTJ2K_LOSSLESS, 16)]
)
def test_lossless_jpeg_of_signed_samples(tmp_path: Path, ts: str, bits: int) -> None:
    """JPEG Lossless (process 14, selection value 1) of signed samples, coded as their two's
    complement in 16 bits or, as a 12-bit scanner writes them, in 12 (-940 HU is 0xC54 there:
    the sign comes from Pixel Representation and Bits Stored), and HTJ2K of signed samples:
    the loader reads back the HU exactly (negative HU included)."""
    from pydicom.encaps import generate_frames

    truth = truth_volume(n=3)
    opts = DicomWriteOptions(transfer_syntax=ts, storage="int16", bits_stored=bits)
    files = write_ct_series(truth, tmp_path, opts)
    if ts == JPEG_LOSSLESS_SV1:  # the codestream's sample precision (SOF3's P) is Bits Stored
        (frame,) = generate_frames(dcmread(files[0]).PixelData, number_of_frames=1)
        assert frame[frame.find(b"\xff\xc3") + 4] == bits
    vol = load_series(_only(tmp_path))
    assert float(vol.hu.min()) < -900.0
    lo, hi = -(2 ** (bits - 1)), 2 ** (bits - 1) - 1  # the stored range (its marker voxel clips)
    _assert_matches(vol, dataclasses.replace(truth, hu=np.clip(truth.hu, lo, hi)))


def test_jpeg_extended_12_bit(tmp_path: Path) -> None:
    """12-bit JPEG Extended (lossy, quality 95): the HU within the coding error of the truth
    (which GDCM refuses and pillow cannot read)."""
    truth = truth_volume(n=4, tilt_deg=7.0)
    opts = DicomWriteOptions(transfer_syntax=JPEG_EXTENDED_12BIT, storage="uint16", bits_stored=12)
    write_ct_series(truth, tmp_path, opts)
    info = _only(tmp_path)
    assert dcmread(info.files[0], stop_before_pixels=True).BitsStored == 12
    vol = load_series(info)
    err = np.abs(vol.hu - truth.hu)
    assert float(np.median(err)) < 3.0 and float(err.max()) < 30.0
    _assert_matches(vol, truth, tol_hu=float(err.max()))
    (lossy,) = [w for w in info.warnings if "lossy-compressed" in w]
    assert lossy.startswith("4 of 4 slices") and JPEG_EXTENDED_12BIT in lossy
    assert lossy in vol.warnings


def test_lossy_htj2k(tmp_path: Path) -> None:
    """HTJ2K "lossless or lossy" (1.2.840.10008.1.2.4.203) written lossy by OpenJPH (signed
    samples) and read by pylibjpeg-openjpeg: within a few HU of the truth, and warned of as
    lossy through its LossyImageCompression (the syntax alone does not say)."""
    truth = truth_volume(n=4, tilt_deg=7.0)
    write_ct_series(truth, tmp_path, DicomWriteOptions(transfer_syntax=HTJ2K))
    info = _only(tmp_path)
    ds = dcmread(info.files[0], stop_before_pixels=True)
    assert (ds.file_meta.TransferSyntaxUID, ds.LossyImageCompression) == (HTJ2K, "01")
    vol = load_series(info)
    err = np.abs(vol.hu - truth.hu)
    assert 0.0 < float(err.max()) < 10.0  # lossy, but finely quantised
    _assert_matches(vol, truth, tol_hu=float(err.max()))
    (lossy,) = [w for w in info.warnings if "lossy-compressed" in w]
    assert lossy.startswith("4 of 4 slices") and HTJ2K in lossy


def test_a_series_once_lossy_compressed_is_warned_of(tmp_path: Path) -> None:
    """Pixels stored uncompressed after a lossy compression keep LossyImageCompression "01"
    (PS3.3 C.7.6.1.1.5): the one slice of four that says so is counted, read by the plain
    header reader as by pydicom; a series without it gets no such warning."""
    write_ct_series(truth_volume(n=4), tmp_path / "s")
    info = _only(tmp_path / "s")
    assert not any("lossy" in w for w in info.warnings)
    rewrite(Path(info.files[2]), LossyImageCompression="01")
    info = _only(tmp_path / "s")
    (lossy,) = [w for w in info.warnings if "lossy-compressed" in w]
    assert lossy.startswith("1 of 4 slices")
    assert lossy in load_series(info).warnings


@pytest.mark.parametrize("syntax", [None, RLE_LOSSLESS])
def test_a_patient_not_head_first_supine_is_turned_into_the_scanners_frame(
    tmp_path: Path, syntax: str | None
) -> None:
    """PatientPosition is read by the plain header reader and through pydicom (RLE): HFS and no
    PatientPosition leave the geometry as the files give it, without a note; FFP turns it into
    the scanner's frame and says so; slices that disagree are warned of too."""
    options = DicomWriteOptions(transfer_syntax=syntax) if syntax else DicomWriteOptions()
    write_ct_series(truth_volume(n=4), tmp_path / "s", options)
    info = _only(tmp_path / "s")
    assert dcmread(info.files[0], stop_before_pixels=True).PatientPosition == "HFS"
    assert not any("PatientPosition" in w for w in info.warnings)
    for f in info.files:
        rewrite(Path(f), PatientPosition=None)
    assert not any("PatientPosition" in w for w in _only(tmp_path / "s").warnings)
    file_origins = np.array(info.slice_origins_mm)
    for f in info.files:
        rewrite(Path(f), PatientPosition="FFP")
    info = _only(tmp_path / "s")
    (note,) = [w for w in info.warnings if "PatientPosition" in w]
    assert "feet first, prone (PatientPosition FFP)" in note and "turned" in note
    assert info.patient_position == "FFP"
    # feet first prone is the scanner's frame turned 180° about x: y and z reversed
    np.testing.assert_allclose(info.slice_origins_mm, file_origins * [1, -1, -1], atol=1e-9)
    vol = load_series(info)
    assert note in vol.warnings
    np.testing.assert_allclose(vol.slice_origins_mm, file_origins * [1, -1, -1], atol=1e-9)
    rewrite(Path(info.files[1]), PatientPosition="HFS")
    info = _only(tmp_path / "s")
    assert any("different PatientPosition values (FFP, HFS)" in w for w in info.warnings)


# ----------------------------------------------------------------------------- geometry
@pytest.mark.parametrize("tilt", [20.0, -20.0])
def test_gantry_tilt(tmp_path: Path, tilt: float) -> None:
    truth = truth_volume(n=6, tilt_deg=tilt)
    write_ct_series(truth, tmp_path)
    info = _only(tmp_path)
    assert info.gantry_tilt_deg == pytest.approx(20.0, abs=1e-3)
    assert any("gantry tilt of 20.00 deg" in w for w in info.warnings)
    assert info.patient_from_voxel is not None
    # slice step in mm is straight along +z (the table), not along the tilted normal
    np.testing.assert_allclose(info.patient_from_voxel[:3, 0], [0.0, 0.0, 2.5], atol=1e-5)
    vol = load_series(info)
    _assert_matches(vol, truth)
    # a voxel maps to the same patient point as in the truth
    ijk = np.array([[3.0, 10.0, 17.0], [5.0, 31.0, 0.0]])
    np.testing.assert_allclose(vol.voxel_to_patient(ijk), truth.voxel_to_patient(ijk), atol=1e-4)
    # a block of voxels (the detector's box around the needle) maps as voxel by voxel does,
    # the last slice included
    lo, hi = np.array([2, 5, 7]), np.array([5, 9, 12])
    grid = np.stack(np.meshgrid(*map(np.arange, lo, hi + 1), indexing="ij"), -1).reshape(-1, 3)
    np.testing.assert_allclose(
        vol.voxel_grid_to_patient(lo, hi), vol.voxel_to_patient(grid.astype(float)), atol=1e-9
    )


def _two_part_stack(
    folder: Path, *, drop: int | None = None, shift_mm: tuple[int, float] | None = None
) -> None:
    """A stack reconstructed in two parts, as a head is at its base and above: five 2.5 mm
    slices every 2.5 mm, then, 1 mm on (they overlap there), four 5 mm slices every 5 mm;
    without the slice ``drop`` where given; with slice ``shift_mm[0]`` moved by ``shift_mm[1]``."""
    truth = truth_volume(n=9, step_mm=2.5)
    files = write_ct_series(truth, folder)
    z0 = float(truth.slice_origins_mm[0, 2])
    z = [z0 + 2.5 * i for i in range(5)] + [z0 + 11.0 + 5.0 * i for i in range(4)]
    thick = [2.5] * 5 + [5.0] * 4
    if shift_mm is not None:
        z[shift_mm[0]] += shift_mm[1]
    for i, f in enumerate(files):
        ds = dcmread(f)
        x, y, _ = (float(v) for v in ds.ImagePositionPatient)
        ds.ImagePositionPatient = [x, y, z[i]]
        ds.SliceThickness = thick[i]
        ds.SliceLocation = z[i]
        ds.save_as(f)
    if drop is not None:
        files[drop].unlink()


def test_stack_in_two_thicknesses_has_no_gaps(tmp_path: Path) -> None:
    """Steps that change with the slices' thickness are no gaps (measured against the
    smallest step, 1 mm at the junction, every other step looked like one), and, even within
    each part, not uneven either: the parts are told once, as a note."""
    _two_part_stack(tmp_path)
    info = _only(tmp_path)
    assert info.n_slices == 9
    assert not [w for w in info.warnings if w.startswith(("gap of", "uneven"))], info.warnings
    note = [w for w in info.warnings if w.startswith("slice thickness changes")]
    assert len(note) == 1, info.warnings
    assert "2.50 mm (5 slices, every 2.50 mm), 5.00 mm (4 slices, every 5.00 mm)" in note[0]
    assert "median thickness, 2.50 mm" in note[0]
    assert is_informational(note[0])


def test_stack_in_two_thicknesses_keeps_each_slices_thickness(tmp_path: Path) -> None:
    """The volume keeps each slice's own thickness where it changes along the stack, and the
    median as its nominal thickness; a stack of one thickness keeps the nominal alone."""
    _two_part_stack(tmp_path / "two")
    vol = load_volume(tmp_path / "two")
    assert vol.slice_thickness_mm == pytest.approx(2.5)  # the median
    assert vol.slice_thicknesses_mm is not None
    assert vol.slice_thicknesses_mm.tolist() == [2.5] * 5 + [5.0] * 4
    assert vol.geometry.slice_thicknesses_mm is not None
    write_ct_series(truth_volume(n=4, step_mm=2.5), tmp_path / "one")
    assert load_volume(tmp_path / "one").slice_thicknesses_mm is None


def test_uneven_steps_within_a_part_are_warned_of(tmp_path: Path) -> None:
    _two_part_stack(tmp_path, shift_mm=(7, 1.0))
    warnings = _only(tmp_path).warnings
    assert any(w.startswith("uneven slice spacing") for w in warnings), warnings
    note = [w for w in warnings if w.startswith("slice thickness changes")]
    assert len(note) == 1 and "every" not in note[0]


def test_gap_in_the_thicker_part_is_measured_against_its_own_step(tmp_path: Path) -> None:
    _two_part_stack(tmp_path, drop=7)
    gaps = [w for w in _only(tmp_path).warnings if w.startswith("gap of")]
    assert len(gaps) == 1, gaps
    assert "gap of 10.00 mm" in gaps[0] and "(spacing 5.00 mm, about 1 slice(s) missing)" in gaps[0]


def test_gap_is_reported_with_its_size(tmp_path: Path) -> None:
    truth = truth_volume(n=8, step_mm=2.5)
    files = write_ct_series(truth, tmp_path)
    files[3].unlink()
    files[4].unlink()
    info = _only(tmp_path)
    assert info.n_slices == 6
    gap = [w for w in info.warnings if w.startswith("gap of")]
    assert len(gap) == 1 and "gap of 7.50 mm" in gap[0] and "about 2 slice(s) missing" in gap[0]
    assert not info.uniform_spacing and info.patient_from_voxel is None
    assert info.to_json()["patient_from_voxel"] is None
    vol = load_series(info)
    keep = [0, 1, 2, 5, 6, 7]
    np.testing.assert_allclose(vol.slice_origins_mm, truth.slice_origins_mm[keep], atol=1e-4)
    np.testing.assert_allclose(vol.hu, truth.hu[keep], atol=0.5)


def test_uneven_spacing_is_reported(tmp_path: Path) -> None:
    base = truth_volume(n=5)
    z = np.array([0.0, 2.5, 5.2, 7.5, 10.0])
    origins = np.array([[-14.0, -11.0, -30.0 + v] for v in z])
    truth = CTVolume(
        hu=base.hu,
        slice_origins_mm=origins,
        row_axis=base.row_axis,
        col_axis=base.col_axis,
        pixel_spacing_mm=base.pixel_spacing_mm,
        slice_thickness_mm=2.5,
        identity=base.identity,
    )
    write_ct_series(truth, tmp_path)
    info = _only(tmp_path)
    assert any(w.startswith("uneven slice spacing") for w in info.warnings), info.warnings
    assert info.patient_from_voxel is None
    _assert_matches(load_series(info), truth)


def test_duplicates_are_dropped(tmp_path: Path) -> None:
    truth = truth_volume(n=5)
    files = write_ct_series(truth, tmp_path)
    dup = tmp_path / "copy_of_slice"
    shutil.copyfile(files[2], dup)
    rewrite(dup, SOPInstanceUID="1.2.3.4.5.6", InstanceNumber=77)
    info = _only(tmp_path)
    assert info.n_slices == 5
    assert any("duplicate" in w for w in info.warnings)
    assert info.uniform_spacing
    _assert_matches(load_series(info), truth)


# ----------------------------------------------------------------------------- bad files
def test_truncated_pixel_data_drops_the_slice_and_reports_the_gap(tmp_path: Path) -> None:
    truth = truth_volume(n=6)
    files = write_ct_series(truth, tmp_path)
    data = files[2].read_bytes()
    files[2].write_bytes(data[: len(data) - 1000])  # cut inside the pixel data
    before = files[2].read_bytes()
    info = _only(tmp_path)
    assert info.n_slices == 6  # the header is intact
    vol = load_series(info)
    assert files[2].read_bytes() == before  # inputs are never modified
    assert vol.n_slices == 5
    assert any(str(files[2]) in w and "dropped slice" in w for w in vol.warnings), vol.warnings
    assert any(w.startswith("gap of 5.00 mm") for w in vol.warnings), vol.warnings
    keep = [0, 1, 3, 4, 5]
    np.testing.assert_allclose(vol.hu, truth.hu[keep], atol=0.5)
    np.testing.assert_allclose(vol.slice_origins_mm, truth.slice_origins_mm[keep], atol=1e-4)


def test_truncated_header_is_skipped_with_its_name(tmp_path: Path) -> None:
    truth = truth_volume(n=5)
    files = write_ct_series(truth, tmp_path)
    files[4].write_bytes(files[4].read_bytes()[:400])
    index = index_folder(tmp_path)
    assert index.series[0].n_slices == 4
    assert str(files[4]) in {s.file for s in index.skipped}


def test_pixel_data_shorter_than_header(tmp_path: Path) -> None:
    truth = truth_volume(n=4)
    files = write_ct_series(truth, tmp_path)
    ds = dcmread(files[1])
    ds.PixelData = ds.PixelData[: len(ds.PixelData) // 2]
    ds.save_as(files[1], enforce_file_format=True)
    vol = load_volume(tmp_path)
    assert vol.n_slices == 3
    msg = next(w for w in vol.warnings if str(files[1]) in w)
    assert "Pixel Data is 1280 bytes, the header needs 2560" in msg


def test_absurd_dimensions_refused_before_decoding(tmp_path: Path) -> None:
    truth = truth_volume(n=3)
    files = write_ct_series(truth, tmp_path)
    rewrite(files[0], Rows=60000, Columns=60000)
    assert MAX_PIXEL_BYTES_PER_FILE < 60000 * 60000 * 2
    index = index_folder(tmp_path)
    reason = {s.file: s.reason for s in index.skipped}[str(files[0])]
    assert "60000x60000" in reason and "over the limit" in reason
    assert index.series[0].n_slices == 2
    # alone in a folder, the file makes the folder unusable, and the message names it
    alone = tmp_path / "alone"
    alone.mkdir()
    shutil.copyfile(files[0], alone / "big")
    with pytest.raises(InvalidInputError, match="no CT series") as exc:
        load_volume(alone)
    assert "big" in str(exc.value) and "60000x60000" in str(exc.value)


def test_nothing_usable_left_is_an_error(tmp_path: Path) -> None:
    truth = truth_volume(n=2)
    files = write_ct_series(truth, tmp_path)
    info = _only(tmp_path)
    for f in files:
        f.write_bytes(f.read_bytes()[:-200])
    with pytest.raises(DicomError, match="no slice could be decoded"):
        load_series(info)


def test_missing_and_empty_folders(tmp_path: Path) -> None:
    with pytest.raises(InvalidInputError, match="does not exist"):
        index_folder(tmp_path / "nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InvalidInputError, match="empty"):
        index_folder(tmp_path / "empty")
    write_junk(tmp_path / "junk")
    with pytest.raises(InvalidInputError, match="no CT series found"):
        load_volume(tmp_path / "junk")


# ----------------------------------------------------------------------------- CLI
def test_inspect_json_contract(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    truth = truth_volume(n=4, tilt_deg=20.0)
    write_ct_series(truth, tmp_path / "a", DicomWriteOptions(series_number=7))
    write_junk(tmp_path)
    assert main(["inspect", str(tmp_path), "--json", "-"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"series", "skipped", "companions", "scans"} and out["scans"] == []
    (s,) = out["series"]
    for key in (
        "series_uid",
        "series_number",
        "folder",
        "n_slices",
        "rows",
        "columns",
        "pixel_spacing_mm",
        "slice_positions_mm",
        "slice_thickness_mm",
        "gantry_tilt_deg",
        "patient_from_voxel",
        "warnings",
    ):
        assert key in s
    assert s["series_number"] == 7 and s["n_slices"] == 4
    assert (s["rows"], s["columns"]) == (32, 40)
    assert s["pixel_spacing_mm"] == [0.7, 0.8]
    assert s["folder"] == str(tmp_path / "a")
    np.testing.assert_allclose(s["slice_positions_mm"], truth.slice_positions_mm, atol=1e-4)
    np.testing.assert_allclose(s["patient_from_voxel"], truth.patient_from_voxel, atol=1e-4)
    assert s["gantry_tilt_deg"] == pytest.approx(20.0, abs=1e-3)
    assert {Path(k["file"]).name for k in out["skipped"]} == {
        "README.txt",
        "empty",
        ".DS_Store",
        "noise.bin",
    }


def test_inspect_table_and_errors(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    write_ct_series(truth_volume(n=3), tmp_path, DicomWriteOptions(series_number=12))
    assert main(["inspect", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "1 CT series" in out and "32x40" in out
    assert main(["inspect", str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err
    assert "missing" in err and "does not exist" in err and "Traceback" not in err


def test_inspect_subprocess_bad_input_exit_code(tmp_path: Path) -> None:
    import subprocess
    import sys

    (tmp_path / "empty").mkdir()
    proc = subprocess.run(
        [sys.executable, "-m", "needlect", "inspect", str(tmp_path / "empty")],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 2
    assert "empty" in proc.stderr and "Traceback" not in proc.stderr


@pytest.mark.parametrize("encoding", ["explicit", "implicit", "big"])
def test_raw_header_values_equal_pydicoms(tmp_path: Path, encoding: str) -> None:
    """The header fast path (raw bytes decoded by needlect) gives what pydicom's conversion
    gives, for ordinary, padded, multi-valued, empty, malformed and non-ASCII values."""
    from pydicom import config
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.uid import ExplicitVRBigEndian, ExplicitVRLittleEndian, ImplicitVRLittleEndian

    from needlect.io import dicomraw, slices

    cases: list[dict[str, object]] = [
        {
            "ImageType": "ORIGINAL\\PRIMARY\\AXIAL ",
            "SliceThickness": " 2.5 ",
            "ImagePositionPatient": "-204.4\\-204.4\\18.158863 ",
            "PixelSpacing": "0.8\\0.8",
            "InstanceNumber": " 12",
            "SeriesNumber": "3",
            "Rows": 512,
            "SeriesDescription": "needle sweep ",
            "Modality": "CT",
            "SeriesInstanceUID": "1.2.3.4",
            "RescaleSlope": "1e0",
            "RescaleIntercept": "-1024",
        },
        {
            "ImageType": "DERIVED\\SECONDARY",
            "SliceThickness": "",
            "InstanceNumber": "5.0",  # IS written as a float: left to pydicom
            "RescaleSlope": "777",  # made malformed ("abc") below: left to pydicom
            "SeriesDescription": "Thorax\\Needle",  # multi-valued LO: left to pydicom
            "SpecificCharacterSet": "ISO_IR 100",
            "Modality": "CT ",
        },
        {"SeriesDescription": "Nadel f\xfcr Biopsie", "SpecificCharacterSet": "ISO_IR 100"},
    ]
    ts = {
        "explicit": ExplicitVRLittleEndian,
        "implicit": ImplicitVRLittleEndian,
        "big": ExplicitVRBigEndian,
    }[encoding]

    def normal(v: object) -> object:
        if v is None or v == "":
            return None
        if isinstance(v, str | bytes):
            return str(v)
        if isinstance(v, int | float):
            return float(v)
        return [normal(x) for x in v]  # type: ignore[attr-defined]

    # as in needlect's header reading: pydicom's validation is off (it only warns)
    modes = config.settings.writing_validation_mode, config.settings.reading_validation_mode
    config.settings.writing_validation_mode = config.IGNORE
    config.settings.reading_validation_mode = config.IGNORE
    try:
        for i, case in enumerate(cases):
            ds = Dataset()
            for kw, value in case.items():
                setattr(ds, kw, value)
            ds.file_meta = FileMetaDataset()
            ds.file_meta.TransferSyntaxUID = ts
            path = tmp_path / f"{encoding}_{i}.dcm"
            ds.save_as(path, implicit_vr=encoding == "implicit", little_endian=encoding != "big")
            path.write_bytes(path.read_bytes().replace(b"777", b"abc"))
            for kw in dicomraw.ELEMENTS:
                fast = dcmread(path, stop_before_pixels=True, force=True)
                slow = dcmread(path, stop_before_pixels=True, force=True)
                try:
                    want: object = normal(slow.get(kw))
                except Exception:
                    want = "error"
                try:
                    got: object = normal(slices.header_value(fast, kw))
                except slices.Unusable:
                    got = "error"
                assert got == want, (encoding, i, kw)
    finally:
        config.settings.writing_validation_mode, config.settings.reading_validation_mode = modes
    # the fast path is taken for the ordinary values (not everything left to pydicom)
    ordinary = dcmread(tmp_path / f"{encoding}_0.dcm", stop_before_pixels=True, force=True)
    decoded = slices._raw_value(ordinary, "ImagePositionPatient")
    assert (decoded is dicomraw.NOT_DECODED) == (encoding == "big")


@pytest.mark.parametrize("implicit", [False, True], ids=["explicit", "implicit"])
def test_raw_header_reader_skips_large_private_data_and_nested_sequences(
    tmp_path: Path, implicit: bool
) -> None:
    """A header larger than the reader's first read (a 40 kB private blob, as vendors' CSA
    headers are) and nested sequences of undefined and defined length, before and after the
    elements the index needs: read without pydicom, with the same result as through pydicom,
    and the pixels still load."""
    from pydicom.dataset import Dataset
    from pydicom.sequence import Sequence
    from pydicom.uid import ImplicitVRLittleEndian

    from needlect.io.dicomraw import read_raw_header
    from needlect.io.headers import _read_header

    truth = truth_volume(n=3, rows=16, cols=20)
    files = write_ct_series(truth, tmp_path / "s", DicomWriteOptions())
    for f in files:
        ds = dcmread(f)
        inner = Dataset()
        inner.CodeValue = "123"
        inner.ConceptNameCodeSequence = Sequence([Dataset(), Dataset()])
        outer = Dataset()
        outer.ReferencedSOPInstanceUID = "1.2.3"
        outer.PurposeOfReferenceCodeSequence = Sequence([inner])
        ds.ReferencedImageSequence = Sequence([outer, outer])  # (0008,1140): before Rows
        block = ds.private_block(0x0029, "SIEMENS CSA HEADER", create=True)
        block.add_new(0x10, "OB", bytes(range(256)) * 160)  # 40 kB, after the geometry
        ds.RequestAttributesSequence = Sequence([inner])  # (0040,0275)
        ds["ReferencedImageSequence"].is_undefined_length = True
        outer.is_undefined_length_sequence_item = True
        inner["ConceptNameCodeSequence"].is_undefined_length = True
        if implicit:
            ds.file_meta.TransferSyntaxUID = ImplicitVRLittleEndian
        ds.save_as(f, implicit_vr=implicit, little_endian=True)
        assert f.read_bytes().count(b"\xff\xff\xff\xff") >= 6  # undefined lengths written
        assert read_raw_header(f) is not None, "not read the fast way"
        assert _read_header(str(f)) == _read_header(str(f), raw=False)
    vol = load_series(_only(tmp_path / "s"))
    _assert_matches(vol, truth)


def test_raw_header_reader_never_reads_more_than_the_file(tmp_path: Path) -> None:
    """An element that claims gigabytes (a hostile or corrupt length) is not read into memory:
    the raw reader sees that the file is shorter and leaves the file to pydicom."""
    import tracemalloc

    from needlect.io.dicomraw import read_raw_header

    files = write_ct_series(truth_volume(n=2, rows=8, cols=8), tmp_path / "s", DicomWriteOptions())
    data = bytearray(files[0].read_bytes())
    pos = data.find(b"\x20\x00\x32\x00DS")  # ImagePositionPatient, explicit VR
    assert pos > 0
    data[pos + 6 : pos + 8] = b"\xff\xff"  # claims 65535 bytes
    bad = tmp_path / "long.dcm"
    bad.write_bytes(bytes(data))
    assert read_raw_header(bad) is None
    sq = bytearray(files[0].read_bytes())
    at = sq.find(b"\x28\x00\x30\x00DS")  # PixelSpacing -> an OB of 0xFFFFFFF0 bytes
    sq[at + 4 : at + 12] = b"OB\x00\x00\xf0\xff\xff\xff"
    huge = tmp_path / "huge.dcm"
    huge.write_bytes(bytes(sq))
    tracemalloc.start()
    try:
        assert read_raw_header(huge) is None
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 4 * 2**20, peak


@pytest.mark.parametrize("implicit", [False, True], ids=["explicit", "implicit"])
def test_raw_header_reader_reads_signed_padding_as_pydicom(tmp_path: Path, implicit: bool) -> None:
    """PixelPaddingValue is US or SS by the PixelRepresentation (implicit VR does not say which):
    a negative padding of signed pixels is read the same way without pydicom, and masked."""
    from pydicom.uid import ImplicitVRLittleEndian

    from needlect.io.dicomraw import read_raw_header
    from needlect.io.headers import _read_header

    truth = truth_volume(n=3, rows=32, cols=32)
    files = write_ct_series(truth, tmp_path / "s", DicomWriteOptions(pixel_padding_value=-2000))
    for f in files:
        if implicit:
            ds = dcmread(f)
            ds.file_meta.TransferSyntaxUID = ImplicitVRLittleEndian
            ds.save_as(f, implicit_vr=True, little_endian=True)
        assert read_raw_header(f) is not None
        got, want = _read_header(str(f)), _read_header(str(f), raw=False)
        assert got == want
        assert got.slices[0].pixel_representation == 1
        assert got.slices[0].padding_value == -2000
    vol = load_series(_only(tmp_path / "s"))
    r = (np.arange(32) - 15.5)[:, None]
    c = (np.arange(32) - 15.5)[None, :]
    assert np.all(vol.hu[:, r * r + c * c > 16.0**2] == -1024.0)


def test_load_series_records_the_digest_of_each_file_it_reads_whole(tmp_path: Path) -> None:
    """With ``on_whole_file``, the uncompressed single-frame files are read once, whole, and
    handed over (their digests are those of the files on disk); a compressed file is left to
    be hashed apart; the volume is the same either way."""
    import xxhash

    from needlect.outputs.provenance import digest_bytes

    truth = truth_volume(n=3, rows=16, cols=20)
    plain = write_ct_series(truth, tmp_path / "plain", DicomWriteOptions())
    rle = write_ct_series(
        truth, tmp_path / "rle", DicomWriteOptions(transfer_syntax=RLE_LOSSLESS, series_number=2)
    )
    for files, recorded in ((plain, True), (rle, False)):
        info = _only(files[0].parent)
        got: dict[str, str] = {}

        def record(path: str, content: bytes, got: dict[str, str] = got) -> None:
            got[path] = digest_bytes(content)

        vol = load_series(info, on_whole_file=record)
        if recorded:
            assert got == {str(f): xxhash.xxh3_128_hexdigest(f.read_bytes()) for f in files}
        else:
            assert got == {}
        np.testing.assert_array_equal(vol.hu, load_series(info).hu)


def _header(slope: float, intercept: float, padding: int | None, limit: int | None) -> SliceHeader:
    return SliceHeader(
        file="x.dcm",
        frame=None,
        position_mm=(0.0, 0.0, 0.0),
        orientation=(1.0, 0.0, 0.0, 0.0, 1.0, 0.0),
        rows=24,
        columns=40,
        pixel_spacing_mm=(1.0, 1.0),
        slice_thickness_mm=1.0,
        rescale_slope=slope,
        rescale_intercept=intercept,
        bits_allocated=16,
        bits_stored=16,
        pixel_representation=1,
        n_frames=1,
        padding_value=padding,
        padding_limit=limit,
        transfer_syntax="1.2.840.10008.1.2.1",
        pixel_offset=0,
        instance_number=None,
    )


@pytest.mark.parametrize("dtype", ["u1", "i1", "<u2", "<i2", "<i4", ">u2", ">i2", "<u4"])
@pytest.mark.parametrize(
    ("slope", "intercept"), [(1.0, -1024.0), (2.0, -8192.0), (0.37, -1024.3), (1e-3, 0.5)]
)
@pytest.mark.parametrize("padding", [False, True])
def test_rescale_to_hu_is_exact_or_within_float32_rounding_in_every_pixel_type(
    dtype: str, slope: float, intercept: float, padding: bool
) -> None:
    """The loader's rescale (OpenCV for the common pixel types, numpy for the others, e.g.
    big-endian or 32-bit unsigned) against float64 arithmetic: exact for whole-number rescales,
    within float32 rounding otherwise; padding voxels (a value, and a range) are air."""
    rng = np.random.default_rng(7)
    dt = np.dtype(dtype)
    info = np.iinfo(dt)
    raw = rng.integers(max(info.min, -30000), min(info.max, 60000), (24, 40)).astype(dt)
    pad = lim = None
    if padding:
        pad = int(info.min) if info.min < 0 else int(info.max)
        raw[:3] = pad
        if dt.kind == "i":
            lim = pad + 5
            raw[3, :8] = pad + 5  # in the range
            raw[3, 8:] = pad + 6  # not
    exact = raw.astype(np.float64) * slope + intercept
    for limit in [None, lim] if lim is not None else [None]:
        out = np.empty(raw.shape, dtype=np.float32)
        _to_hu(raw, _header(slope, intercept, pad, limit), out)
        is_pad = np.zeros(raw.shape, dtype=bool)
        if pad is not None:
            is_pad = raw == pad if limit is None else (raw >= pad) & (raw <= limit)
            assert np.all(out[is_pad] == -1024.0)
        err = np.abs(out[~is_pad].astype(np.float64) - exact[~is_pad])
        whole = np.abs(exact[~is_pad]) <= 2**24  # whole numbers float32 holds exactly
        if float(slope).is_integer() and float(intercept).is_integer():
            assert float(err[whole].max()) == 0.0
        # float32 arithmetic: the slope, the product and the sum are each rounded, which costs
        # up to two rounding steps of the largest term
        terms = np.maximum(np.abs(raw.astype(np.float64) * slope), abs(intercept))
        terms = np.maximum(terms, np.abs(exact))
        step = np.spacing(terms[~is_pad].astype(np.float32)).astype(np.float64)
        assert np.all(err <= 2.0 * step)


def test_derived_geometry_is_shared_read_only_and_right() -> None:
    """CTVolume computes its derived geometry once; the arrays it hands out cannot be changed
    by a caller (they are the volume's), and they still describe the slices."""
    vol = truth_volume(n=5, tilt_deg=20.0)
    for name in ("slice_normal", "slice_positions_mm", "slice_step_mm", "patient_from_voxel"):
        value = getattr(vol, name)
        assert getattr(vol, name) is value
        with pytest.raises(ValueError, match="read-only"):
            value[...] = 0.0
    ijk1 = np.stack([np.arange(5), np.zeros(5), np.zeros(5), np.ones(5)], axis=1)
    np.testing.assert_allclose((vol.patient_from_voxel @ ijk1.T).T[:, :3], vol.slice_origins_mm)
    assert vol.gantry_tilt_deg == pytest.approx(20.0)
    assert vol.uniform_spacing
