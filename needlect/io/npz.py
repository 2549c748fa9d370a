"""A documented ``.npz`` layout for synthetic or pre-converted CT volumes.

Layout (``numpy.savez``, no pickled objects; read with ``allow_pickle=False``):

* ``hu``: float32 or int16, shape ``(n_slices, rows, cols)``: HU values, index order
  ``(slice, row, col)``;
* ``patient_from_voxel``: float64 ``(4, 4)``: homogeneous ``(slice, row, col, 1)`` -> LPS mm.
  The row and column columns must be orthogonal; the slice column may be sheared (gantry tilt)
  but must point along ``col x row`` (see :func:`needlect.volume.from_affine`);
* ``series_uid`` (optional): 0-d string, the SeriesInstanceUID to report (default: file stem);
* ``slice_thickness_mm`` (optional): 0-d positive number, nominal slice thickness.

Unknown keys are refused so a typo does not pass silently.  :func:`save_npz` writes atomically
(a temporary file in the target folder, fsync, then :func:`os.replace`).
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import zipfile
from pathlib import Path
from typing import Any

import numpy as np

from needlect.errors import InvalidInputError
from needlect.volume import CTVolume, SeriesIdentity, from_affine

NPZ_KEYS_REQUIRED = ("hu", "patient_from_voxel")
NPZ_KEYS_OPTIONAL = ("series_uid", "slice_thickness_mm")
#: Largest HU array (voxels) :func:`load_npz` accepts (4 GiB as float32).
MAX_NPZ_VOXELS = 1 << 30


def save_npz(volume: CTVolume, path: str | Path) -> Path:
    """Write ``volume`` to ``path`` in the layout above, atomically.

    Per-slice origins are summarised by ``volume.patient_from_voxel`` (exact for evenly spaced
    stacks).  Returns the path written.

    Raises
    ------
    InvalidInputError
        when the folder does not exist or cannot be written.
    """
    target = Path(path)
    folder = target.parent if str(target.parent) else Path()
    if not folder.is_dir():
        raise InvalidInputError(f"{target}: folder {folder} does not exist")
    arrays: dict[str, Any] = {
        "hu": np.ascontiguousarray(volume.hu, dtype=np.float32),
        "patient_from_voxel": np.asarray(volume.patient_from_voxel, dtype=np.float64),
        "series_uid": np.array(volume.identity.series_uid),
    }
    if volume.slice_thickness_mm is not None:
        arrays["slice_thickness_mm"] = np.array(float(volume.slice_thickness_mm))
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=folder)
    try:
        with os.fdopen(fd, "wb") as fh:
            np.savez(fh, **arrays)
            fh.flush()
            os.fsync(fh.fileno())
        Path(tmp).replace(target)
    except OSError as exc:
        with contextlib.suppress(OSError):
            Path(tmp).unlink()
        raise InvalidInputError(f"{target}: cannot write ({exc.strerror or exc})") from exc
    except BaseException:
        with contextlib.suppress(OSError):
            Path(tmp).unlink()
        raise
    return target


def load_npz(path: str | Path) -> CTVolume:
    """Read a volume saved in the layout above.

    Raises
    ------
    InvalidInputError
        naming the file and the key when the file is unreadable, a key is missing or unknown,
        or a shape, dtype or value is wrong.
    """
    p = Path(path)
    try:
        fh = p.open("rb")
    except FileNotFoundError as exc:
        raise InvalidInputError(f"{p}: file does not exist") from exc
    except OSError as exc:
        raise InvalidInputError(f"{p}: cannot be read ({exc.strerror or exc})") from exc
    with fh:
        return _load_open(fh, p)


def _load_open(fh: Any, p: Path) -> CTVolume:
    try:
        npz = np.load(fh, allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise InvalidInputError(f"{p}: not a readable .npz file ({exc})") from exc
    if not isinstance(npz, np.lib.npyio.NpzFile):
        raise InvalidInputError(f"{p}: a single .npy array, not an .npz archive")
    with npz:
        keys = set(npz.files)
        missing = [k for k in NPZ_KEYS_REQUIRED if k not in keys]
        if missing:
            raise InvalidInputError(f"{p}: missing key(s) {', '.join(missing)}")
        unknown = sorted(keys - set(NPZ_KEYS_REQUIRED) - set(NPZ_KEYS_OPTIONAL))
        if unknown:
            raise InvalidInputError(
                f"{p}: unknown key(s) {', '.join(unknown)} (expected "
                f"{', '.join(NPZ_KEYS_REQUIRED + NPZ_KEYS_OPTIONAL)})"
            )
        hu = _array(npz, p, "hu")
        if hu.ndim != 3 or 0 in hu.shape:
            raise InvalidInputError(f"{p}: key 'hu' must be 3-D (slice, row, col), got {hu.shape}")
        if hu.dtype not in (np.float32, np.int16):
            raise InvalidInputError(f"{p}: key 'hu' must be float32 or int16, got {hu.dtype}")
        if hu.size > MAX_NPZ_VOXELS:
            raise InvalidInputError(f"{p}: key 'hu' has {hu.size} voxels, over {MAX_NPZ_VOXELS}")
        if hu.dtype == np.float32 and not np.all(np.isfinite(hu)):
            raise InvalidInputError(f"{p}: key 'hu' holds NaN or infinite values")
        m = _array(npz, p, "patient_from_voxel")
        if m.shape != (4, 4) or m.dtype.kind not in "fiu":
            raise InvalidInputError(
                f"{p}: key 'patient_from_voxel' must be a 4x4 number matrix, got {m.shape} "
                f"{m.dtype}"
            )
        m = m.astype(np.float64)
        if not np.all(np.isfinite(m)) or not np.allclose(m[3], [0, 0, 0, 1]):
            raise InvalidInputError(
                f"{p}: key 'patient_from_voxel' must be finite with last row [0, 0, 0, 1]"
            )
        series_uid = p.stem
        if "series_uid" in keys:
            u = _array(npz, p, "series_uid")
            if u.shape != () or u.dtype.kind != "U":
                raise InvalidInputError(f"{p}: key 'series_uid' must be a string")
            series_uid = str(u)
        thickness: float | None = None
        if "slice_thickness_mm" in keys:
            t = _array(npz, p, "slice_thickness_mm")
            if t.shape != () or t.dtype.kind not in "fiu" or not (np.isfinite(t) and t > 0):
                raise InvalidInputError(
                    f"{p}: key 'slice_thickness_mm' must be one positive number"
                )
            thickness = float(t)
    row_vec, col_vec, slice_vec = m[:3, 1], m[:3, 2], m[:3, 0]
    if min(np.linalg.norm(row_vec), np.linalg.norm(col_vec), np.linalg.norm(slice_vec)) <= 0:
        raise InvalidInputError(f"{p}: key 'patient_from_voxel' has a zero-length axis")
    cos_rc = abs(float(row_vec @ col_vec)) / float(
        np.linalg.norm(row_vec) * np.linalg.norm(col_vec)
    )
    if cos_rc > 1e-3:
        raise InvalidInputError(
            f"{p}: key 'patient_from_voxel': row and column axes are not orthogonal"
        )
    try:
        return from_affine(
            hu,
            m,
            SeriesIdentity(series_uid=series_uid, folder=str(p.parent.absolute())),
            slice_thickness_mm=thickness,
            source_files=tuple(str(p.absolute()) for _ in range(hu.shape[0])),
        )
    except ValueError as exc:
        raise InvalidInputError(f"{p}: key 'patient_from_voxel': {exc}") from exc


def _array(npz: Any, p: Path, key: str) -> np.ndarray[Any, Any]:
    try:
        return np.asarray(npz[key])
    except ValueError as exc:  # object arrays need pickle, which is refused
        raise InvalidInputError(f"{p}: key {key!r} cannot be read without pickle ({exc})") from exc
    except (OSError, zipfile.BadZipFile, EOFError) as exc:
        raise InvalidInputError(f"{p}: key {key!r} is corrupt ({exc})") from exc
