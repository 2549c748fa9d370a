"""The documented .npz volume layout."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from needlect.errors import InvalidInputError
from needlect.io.npz import load_npz, save_npz
from needlect.io.pixels import load_volume
from tests.helpers.dicom_factory import truth_volume


def _write(path: Path, **arrays: object) -> Path:
    np.savez(path, **arrays)  # type: ignore[arg-type]
    return path


def test_round_trip_keeps_hu_and_geometry(tmp_path: Path) -> None:
    truth = truth_volume(n=5, tilt_deg=20.0)
    p = save_npz(truth, tmp_path / "vol.npz")
    assert p.is_file() and not [f for f in tmp_path.iterdir() if f.name.endswith(".tmp")]
    vol = load_npz(p)
    np.testing.assert_array_equal(vol.hu, truth.hu)
    np.testing.assert_allclose(vol.slice_origins_mm, truth.slice_origins_mm, atol=1e-9)
    assert vol.gantry_tilt_deg == pytest.approx(20.0)
    assert vol.identity.series_uid == "truth"
    assert vol.slice_thickness_mm == 2.5
    np.testing.assert_array_equal(load_volume(p).hu, truth.hu)


def test_hand_written_layout(tmp_path: Path) -> None:
    hu = np.arange(2 * 3 * 4, dtype=np.int16).reshape(2, 3, 4)
    m = np.array([[0, 0, 0.5, 10], [0, 0.25, 0, 20], [3.0, 0, 0, 30], [0, 0, 0, 1]])
    vol = load_npz(_write(tmp_path / "hand.npz", hu=hu, patient_from_voxel=m))
    assert vol.hu.dtype == np.float32 and vol.shape == (2, 3, 4)
    # voxel (1, 2, 3): x = 10 + 3*0.5, y = 20 + 2*0.25, z = 30 + 1*3
    np.testing.assert_allclose(vol.voxel_to_patient([1, 2, 3]), [11.5, 20.5, 33.0])
    assert vol.pixel_spacing_mm == (0.25, 0.5)
    assert vol.identity.series_uid == "hand"


@pytest.mark.parametrize(
    ("arrays", "match"),
    [
        ({"patient_from_voxel": np.eye(4)}, "missing key.*hu"),
        ({"hu": np.zeros((2, 2, 2), np.float32)}, "missing key.*patient_from_voxel"),
        ({"hu": np.zeros((2, 2), np.float32), "patient_from_voxel": np.eye(4)}, "'hu' must be 3-D"),
        ({"hu": np.zeros((2, 2, 2)), "patient_from_voxel": np.eye(4)}, "float32 or int16"),
        ({"hu": np.zeros((1, 2, 2), np.float32), "patient_from_voxel": np.eye(3)}, "4x4"),
        (
            {"hu": np.zeros((1, 2, 2), np.float32), "patient_from_voxel": np.eye(4), "hu2": 1},
            "unknown key.*hu2",
        ),
        (
            {"hu": np.full((1, 2, 2), np.nan, np.float32), "patient_from_voxel": np.eye(4)},
            "NaN",
        ),
        (
            {
                "hu": np.zeros((1, 2, 2), np.float32),
                "patient_from_voxel": np.eye(4),  # slice axis against col x row
            },
            "patient_from_voxel",
        ),
    ],
)
def test_bad_files_name_file_and_key(tmp_path: Path, arrays: dict[str, object], match: str) -> None:
    p = _write(tmp_path / "bad.npz", **arrays)
    with pytest.raises(InvalidInputError, match=match) as exc:
        load_npz(p)
    assert "bad.npz" in str(exc.value)


def test_pickled_objects_refused(tmp_path: Path) -> None:
    p = _write(
        tmp_path / "obj.npz",
        hu=np.zeros((1, 2, 2), np.float32),
        patient_from_voxel=np.eye(4),
        series_uid=np.array([{"a": 1}], dtype=object),
    )
    with pytest.raises(InvalidInputError, match="series_uid"):
        load_npz(p)


def test_not_an_npz(tmp_path: Path) -> None:
    p = tmp_path / "junk.npz"
    p.write_bytes(b"PK\x03\x04 broken")
    with pytest.raises(InvalidInputError, match=r"junk\.npz"):
        load_npz(p)
    with pytest.raises(InvalidInputError, match="does not exist"):
        load_npz(tmp_path / "missing.npz")


def test_save_into_missing_folder(tmp_path: Path) -> None:
    with pytest.raises(InvalidInputError, match="does not exist"):
        save_npz(truth_volume(n=2), tmp_path / "nope" / "v.npz")
