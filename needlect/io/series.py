"""Assemble the slices of a folder's headers into series (:class:`SeriesInfo`, one
:class:`~needlect.volume.SliceGeometry` each) and list them (:class:`SeriesIndex`).

Images are grouped by SeriesInstanceUID; slices whose orientation, size or pixel spacing differs
from the series' majority (scouts, localizers) are dropped with a reason.  Slices are sorted by
ImagePositionPatient projected on the slice normal (row cosine x column cosine), never by
InstanceNumber or file name; duplicates are dropped, and gaps, uneven spacing and gantry tilt
are reported in the series' warnings.
"""

from __future__ import annotations

import itertools
import os
from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from needlect.frames import patient_position_note
from needlect.io.headers import NOT_DICOM_PREFIX, FileHeader, SkippedFile
from needlect.io.manifest import MANIFEST_NAME
from needlect.io.slices import SliceHeader, slice_name
from needlect.volume import SliceGeometry

_ORIENTATION_TOL = 1e-3
_POSITION_TOL_MM = 0.01


@dataclass(frozen=True, eq=False)
class SeriesInfo:
    """One CT series as found from its headers (no pixels decoded).

    ``geometry`` follows :class:`~needlect.volume.CTVolume`: ``row_axis`` is the LPS direction
    along which the row index grows (ImageOrientationPatient[3:6]), ``col_axis`` the one along
    which the column index grows (ImageOrientationPatient[0:3]); the geometry's attributes are
    the series' own too (``info.row_axis``).  ``files`` and ``frames`` have one entry per slice
    in ascending position along the slice normal.

    ``error`` is set when the series cannot be trusted (e.g. mixed orientations);
    :func:`~needlect.io.pixels.load_series` then raises :class:`~needlect.errors.DicomError`
    with it.
    """

    series_uid: str
    series_number: int | None
    frame_of_reference_uid: str | None
    folder: str
    description: str
    modality: str
    files: tuple[str, ...]
    frames: tuple[int | None, ...]
    rows: int
    columns: int
    #: where the slices lie: the volume :func:`~needlect.io.pixels.load_series` decodes is
    #: built from it
    geometry: SliceGeometry
    warnings: tuple[str, ...]
    error: str | None = None
    slice_headers: tuple[SliceHeader, ...] = field(default=(), repr=False)
    #: PatientPosition (HFS, FFS, ...) when the slices give one and agree on it, else None
    #: (absent: needlect assumes HFS).  The geometry above is in the scanner's frame: the
    #: patient's LPS for HFS, turned for the other standard codes (needlect.frames)
    patient_position: str | None = None
    #: the acquisition date of the series' first file read (its AcquisitionDate, else
    #: SeriesDate, else StudyDate) as an ISO date ``YYYY-MM-DD``; None when it has none
    acquisition_date: str | None = None

    @property
    def n_slices(self) -> int:
        return len(self.files)

    # the geometry's values, as the series' own
    @property
    def pixel_spacing_mm(self) -> tuple[float, float]:
        return self.geometry.pixel_spacing_mm

    @property
    def slice_origins_mm(self) -> NDArray[np.float64]:
        return self.geometry.slice_origins_mm

    @property
    def row_axis(self) -> NDArray[np.float64]:
        return self.geometry.row_axis

    @property
    def col_axis(self) -> NDArray[np.float64]:
        return self.geometry.col_axis

    @property
    def slice_positions_mm(self) -> tuple[float, ...]:
        return tuple(float(p) for p in self.geometry.slice_positions_mm)

    @property
    def slice_thickness_mm(self) -> float | None:
        return self.geometry.slice_thickness_mm

    @property
    def gantry_tilt_deg(self) -> float:
        return self.geometry.gantry_tilt_deg

    @property
    def uniform_spacing(self) -> bool:
        return self.geometry.uniform_spacing

    @property
    def patient_from_voxel(self) -> NDArray[np.float64] | None:
        """The 4x4 voxel-to-LPS matrix, None when the slices are unevenly spaced."""
        return self.geometry.patient_from_voxel if self.uniform_spacing else None

    def to_json(self) -> dict[str, Any]:
        """The series entry of the ``needlect inspect --json`` contract (docs/json.md)."""
        pfv = self.patient_from_voxel
        return {
            "series_uid": self.series_uid,
            "series_number": self.series_number,
            "frame_of_reference_uid": self.frame_of_reference_uid,
            "folder": self.folder,
            "description": self.description,
            "modality": self.modality,
            "n_slices": self.n_slices,
            "rows": self.rows,
            "columns": self.columns,
            "pixel_spacing_mm": [float(v) for v in self.pixel_spacing_mm],
            "slice_positions_mm": [float(v) for v in self.slice_positions_mm],
            "slice_thickness_mm": self.slice_thickness_mm,
            "gantry_tilt_deg": float(self.gantry_tilt_deg),
            "uniform_spacing": self.uniform_spacing,
            "patient_position": self.patient_position,
            "patient_from_voxel": None if pfv is None else [[float(v) for v in r] for r in pfv],
            "warnings": list(self.warnings),
            "error": self.error,
        }


@dataclass(frozen=True)
class SeriesIndex:
    """Every CT series found under ``root`` (sorted by SeriesNumber, then UID) and the files
    that were not used."""

    root: str
    series: tuple[SeriesInfo, ...]
    skipped: tuple[SkippedFile, ...]
    #: the known non-DICOM files of a study (its study.toml, a phantom's truth.json), apart
    #: from ``skipped``: ``reason`` says what each is
    companions: tuple[SkippedFile, ...] = ()

    def to_json(self) -> dict[str, Any]:
        return {
            "series": [s.to_json() for s in self.series],
            "skipped": [{"file": s.file, "reason": s.reason} for s in self.skipped],
            "companions": [{"file": c.file, "what": c.reason} for c in self.companions],
        }


def same_series(a: SeriesInfo, b: SeriesInfo) -> bool:
    """Whether two indexes found the same series: the same slices (files and frames, in the
    same order), geometry, warnings and error, and the same description of it (everything
    :meth:`SeriesInfo.to_json` gives follows from these)."""
    return (
        a.files == b.files
        and a.frames == b.frames
        and a.geometry.same_as(b.geometry)
        and (a.series_uid, a.series_number, a.frame_of_reference_uid, a.folder)
        == (b.series_uid, b.series_number, b.frame_of_reference_uid, b.folder)
        and (a.description, a.modality, a.rows, a.columns, a.patient_position)
        == (b.description, b.modality, b.rows, b.columns, b.patient_position)
        and a.acquisition_date == b.acquisition_date
        and a.warnings == b.warnings
        and a.error == b.error
    )


# ---------------------------------------------------------------- assembly
@dataclass
class Assembly:
    """One series' slices as :func:`assemble` sorts and checks them: the slices kept (in
    position order), where they lie, the warnings about them, the slices dropped and why, and
    an error when the series cannot be trusted."""

    slices: list[SliceHeader]
    geometry: SliceGeometry
    warnings: list[str]
    dropped: list[SkippedFile]
    error: str | None


def _orientation_key(o: Sequence[float]) -> tuple[float, ...]:
    return tuple(round(float(v) / _ORIENTATION_TOL) * _ORIENTATION_TOL for v in o)


def _majority(
    slices: list[SliceHeader], key: Any, what: str, describe: Any
) -> tuple[list[SliceHeader], list[SkippedFile], str | None]:
    counts = Counter(key(s) for s in slices)
    if len(counts) <= 1:
        return slices, [], None
    (best, n_best), (_, n_second) = counts.most_common(2)
    if n_best == n_second:
        listing = ", ".join(f"{describe(k)} ({n} slices)" for k, n in counts.most_common())
        return slices, [], f"mixed {what}s with no majority: {listing}"
    keep = [s for s in slices if key(s) == best]
    dropped = [
        SkippedFile(
            s.file,
            f"{what} {describe(key(s))} differs from the series' majority {describe(best)} "
            "(scout or localizer?)",
        )
        for s in slices
        if key(s) != best
    ]
    return keep, dropped, None


def _fmt_mm(x: float) -> str:
    return f"{x:.2f}"


def assemble(slices: list[SliceHeader]) -> Assembly:
    """Sort, de-duplicate and check slices of one series; build its geometry."""
    warn: list[str] = []
    dropped: list[SkippedFile] = []
    error: str | None = None
    keep, d, err = _majority(
        slices,
        lambda s: _orientation_key(s.orientation),
        "orientation",
        lambda k: "[" + ", ".join(f"{v:g}" for v in k) + "]",
    )
    dropped += d
    error = error or err
    keep, d, err = _majority(
        keep, lambda s: (s.rows, s.columns), "image size", lambda k: f"{k[0]}x{k[1]}"
    )
    dropped += d
    error = error or err
    keep, d, err = _majority(
        keep,
        lambda s: tuple(round(v, 4) for v in s.pixel_spacing_mm),
        "pixel spacing",
        lambda k: f"{k[0]:g}x{k[1]:g} mm",
    )
    dropped += d
    error = error or err

    o = np.asarray(keep[0].orientation, dtype=np.float64)
    col_axis, row_axis = o[:3], o[3:]
    normal = np.cross(col_axis, row_axis)
    normal /= np.linalg.norm(normal)
    keep.sort(key=lambda s: (float(np.asarray(s.position_mm) @ normal), s.file, s.frame or 0))
    pos = np.array([float(np.asarray(s.position_mm) @ normal) for s in keep])

    # duplicates: the same position along the normal
    unique: list[SliceHeader] = [keep[0]]
    upos = [pos[0]]
    dup_files: list[str] = []
    for s, p in zip(keep[1:], pos[1:], strict=True):
        if abs(p - upos[-1]) <= _POSITION_TOL_MM:
            dup_files.append(slice_name(s))
            dropped.append(
                SkippedFile(
                    s.file,
                    f"duplicate slice at {_fmt_mm(p)} mm along the "
                    f"normal (kept {slice_name(unique[-1])})",
                )
            )
            continue
        unique.append(s)
        upos.append(p)
    if dup_files:
        warn.append(
            f"dropped {len(dup_files)} duplicate slice(s) at an already present "
            f"position: {', '.join(dup_files[:5])}" + (" ..." if len(dup_files) > 5 else "")
        )
    keep = unique
    positions = np.asarray(upos)

    first = keep[0]
    origins = np.array([s.position_mm for s in keep], dtype=np.float64)
    thicknesses = [s.slice_thickness_mm for s in keep if s.slice_thickness_mm is not None]
    thickness = float(np.median(thicknesses)) if thicknesses else None
    # each slice's own, where every slice records one and they differ (a head's 4 mm base and
    # 7 mm top): two 7 mm slices 7 mm apart leave no gap, whatever the median
    own = (
        thicknesses
        if len(thicknesses) == len(keep) and max(thicknesses) - min(thicknesses) > _POSITION_TOL_MM
        else None
    )
    geometry = SliceGeometry.normalized(
        origins, row_axis, col_axis, first.pixel_spacing_mm, thickness, own
    )
    if len(keep) == 1:
        warn.append("single slice: no slice spacing can be measured")
    else:
        per_slice = [s.slice_thickness_mm for s in keep]
        warn += _spacing_warnings(
            geometry, origins, positions, normal, first.pixel_spacing_mm, per_slice, thickness
        )
    slopes = {(s.rescale_slope, s.rescale_intercept) for s in keep}
    if len(slopes) > 1:
        warn.append(
            f"rescale varies between slices ({len(slopes)} slope/intercept pairs); "
            "applied per slice"
        )
    return Assembly(keep, geometry, warn, dropped, error)


def _thickness_note(
    per_slice: Sequence[float | None], median_mm: float | None, part_step_mm: dict[float, float]
) -> list[str]:
    """A note where the slices' nominal thickness changes along the stack (a head reconstructed
    as 4 mm slices at the skull base and 7 mm ones above), with each part's step where it has
    one (``part_step_mm``): the detector models every slice with the median thickness, and tells
    a gap between two slices by their own."""
    known = [round(float(t), 3) for t in per_slice if t is not None]
    counts = Counter(known)
    if len(counts) < 2 or median_mm is None:
        return []
    parts = ", ".join(
        f"{t:.2f} mm ({n} slices"
        + (f", every {part_step_mm[t]:.2f} mm" if t in part_step_mm else "")
        + ")"
        for t, n in sorted(counts.items())
    )
    return [
        f"slice thickness changes along the stack: {parts}; the needle is measured with the "
        f"median thickness, {median_mm:.2f} mm (and gaps between slices told by their own)"
    ]


def _step_kinds(per_slice: Sequence[float | None]) -> list[float | str | None]:
    """For each step between neighbouring slices, the nominal thickness both slices share
    (None where neither records one), or ``"mixed"`` where the thickness changes there."""
    kinds: list[float | str | None] = []
    for a, b in itertools.pairwise(per_slice):
        same = (a is None and b is None) or (
            a is not None and b is not None and abs(a - b) <= _POSITION_TOL_MM
        )
        kinds.append((None if a is None else round(float(a), 3)) if same else "mixed")
    return kinds


def _spacing_warnings(
    geometry: SliceGeometry,
    origins: NDArray[np.float64],
    positions: NDArray[np.float64],
    normal: NDArray[np.float64],
    pixel_spacing_mm: tuple[float, float],
    thickness_per_slice_mm: Sequence[float | None] | None = None,
    median_thickness_mm: float | None = None,
) -> list[str]:
    """What is unusual about the spacing of two or more slices at ``positions`` along
    ``normal``: gaps, uneven steps, a gantry tilt, origins off one line.

    A gap is a step of more than 1.5 regular steps, told with how many slices it misses.  The
    regular step is that of the slices of the same nominal thickness
    (``thickness_per_slice_mm``): a stack reconstructed in two parts (4 mm slices every 4 mm,
    then 7 mm ones every 7 mm) has no gap where its step changes with its thickness.  Where the
    thickness changes between two slices, their step is a gap when it is over 1.5 times their
    mean thickness.  Uneven steps are warned of within a part of one thickness; a stack whose
    step changes only with its thickness, evenly within each part, is told as one note."""
    warn: list[str] = []
    steps = np.diff(positions)
    per_slice = (
        list(thickness_per_slice_mm)
        if thickness_per_slice_mm is not None and len(thickness_per_slice_mm) == len(positions)
        else [None] * len(positions)
    )
    kinds = _step_kinds(per_slice)
    # per kind of step, its regular step: the median of those within 1.5 of the smallest
    refs = np.zeros_like(steps)
    for kind in set(kinds):
        idx = np.array([k == kind for k in kinds])
        if kind == "mixed":
            for i in np.flatnonzero(idx):
                known = [float(t) for t in per_slice[i : i + 2] if t is not None]
                refs[i] = sum(known) / len(known)
            continue
        smallest = float(np.min(steps[idx]))
        refs[idx] = float(np.median(steps[idx][steps[idx] <= 1.5 * smallest]))
    gap = steps > 1.5 * refs
    for i in np.nonzero(gap)[0]:
        missing = max(1, round(float(steps[i]) / refs[i]) - 1)
        warn.append(
            f"gap of {steps[i]:.2f} mm between slices at {_fmt_mm(positions[i])} and "
            f"{_fmt_mm(positions[i + 1])} mm along the normal (spacing {refs[i]:.2f} mm, "
            f"about {missing} slice(s) missing)"
        )
    regular = steps[~gap]
    if regular.size == 0:
        regular = steps
    ref = float(np.median(regular))
    tol = max(_POSITION_TOL_MM, 0.01 * ref)
    # each part of one thickness: even within itself?
    part_step: dict[float, float] = {}
    parts_even = True
    for kind in set(kinds) - {"mixed", None}:
        assert isinstance(kind, float)
        idx = np.array([k == kind for k in kinds]) & ~gap
        if idx.any():
            part_ref = float(np.median(steps[idx]))
            part_step[kind] = part_ref
            part_tol = max(_POSITION_TOL_MM, 0.01 * part_ref)
            parts_even &= bool(np.all(np.abs(steps[idx] - part_ref) <= part_tol))
    in_parts = len(part_step) >= 2 and parts_even and None not in kinds
    warn += _thickness_note(per_slice, median_thickness_mm, part_step if parts_even else {})
    uneven = np.abs(regular - ref) > tol
    if uneven.any() and not in_parts:
        warn.append(
            f"uneven slice spacing: steps from {float(regular.min()):.3f} to "
            f"{float(regular.max()):.3f} mm"
        )
    tilt = geometry.gantry_tilt_deg
    if tilt > 0.01:
        warn.append(
            f"gantry tilt of {tilt:.2f} deg (slice origins sheared against the "
            "image normal; coordinates in mm stay exact)"
        )
    # origins should lie on one line (a tilt is a linear shear)
    idx = np.arange(len(positions), dtype=np.float64)
    design = np.stack([idx, np.ones_like(idx)], axis=1)
    ortho = origins - np.outer(positions, normal)
    coef, *_ = np.linalg.lstsq(design, ortho, rcond=None)
    resid = ortho - design @ coef
    # rough check, only meaningful when positions are evenly spaced
    if geometry.uniform_spacing and float(np.max(np.linalg.norm(resid, axis=1))) > 0.5 * min(
        pixel_spacing_mm
    ):
        warn.append(
            "slice origins do not lie on a line (in-plane offsets vary between "
            "slices); per-slice origins are used"
        )
    return warn


def _folder_of(path: str) -> str:
    """The folder of a file path from the walk (a string operation: building a Path for each of
    them cost a third of indexing's own time)."""
    return os.path.dirname(path)  # noqa: PTH120


def _common_folder(files: Iterable[str]) -> str:
    dirs = sorted({_folder_of(f) for f in files})
    if not dirs:
        return ""
    return os.path.commonpath(dirs)


def _series_info(
    uid: str,
    slices: list[SliceHeader],
    meta: dict[str, Any],
    notes: list[SkippedFile],
    beside: Sequence[SkippedFile] = (),
) -> tuple[SeriesInfo, list[SkippedFile]]:
    geom = assemble(slices)
    warn: list[str] = []
    dropped_all = [*notes, *geom.dropped]
    if dropped_all:
        reasons = Counter(_short_reason(d.reason) for d in dropped_all)
        listing = "; ".join(f"{n} {r}" for r, n in reasons.most_common())
        names = _name_files(d.file for d in dropped_all)
        warn.append(f"skipped {len(dropped_all)} file(s) of this series: {listing} ({names})")
    if beside:
        listing = "; ".join(f"{d.file}: {d.reason}" for d in beside[:3])
        more = f"; and {len(beside) - 3} more" if len(beside) > 3 else ""
        warn.append(
            f"{len(beside)} unusable file(s) beside this series' slices (its own slices?): "
            f"{listing}{more}"
        )
    warn += geom.warnings
    n_lossy = sum(1 for h in geom.slices if h.lossy)
    if n_lossy:
        syntaxes = sorted({h.transfer_syntax for h in geom.slices if h.lossy})
        warn.append(
            f"{n_lossy} of {len(geom.slices)} slices were lossy-compressed (LossyImageCompression "
            f"01 or transfer syntax {', '.join(syntaxes)}): their HU are approximate, and the "
            "compression's artefacts around the needle can bias its sub-voxel position and "
            "clipping; measure from the scanner's lossless images where they exist"
        )
    # over every slice of the series, dropped ones too (a slice turned by another position
    # than the rest no longer lines up with them, and is dropped for its orientation)
    positions = sorted({h.patient_position for h in slices if h.patient_position})
    notes_pp = [n for n in map(patient_position_note, positions) if n is not None]
    if len(positions) > 1:
        warn.append(
            f"the slices of this series give different PatientPosition values "
            f"({', '.join(positions)}); each slice is turned into the scanner's frame by its own"
        )
    warn += notes_pp
    sn = meta.get("series_number")
    try:
        series_number = int(sn) if sn is not None else None
    except (TypeError, ValueError):
        series_number = None
    info = SeriesInfo(
        series_uid=uid,
        series_number=series_number,
        frame_of_reference_uid=(
            str(meta["frame_of_reference_uid"]) if meta.get("frame_of_reference_uid") else None
        ),
        folder=_common_folder(s.file for s in geom.slices),
        description=str(meta.get("description", "")),
        modality=str(meta.get("modality", "")),
        files=tuple(s.file for s in geom.slices),
        frames=tuple(s.frame for s in geom.slices),
        rows=geom.slices[0].rows,
        columns=geom.slices[0].columns,
        geometry=geom.geometry,
        warnings=tuple(warn),
        error=geom.error,
        slice_headers=tuple(geom.slices),
        patient_position=positions[0] if len(positions) == 1 else None,
        acquisition_date=meta.get("acquisition_date"),
    )
    return info, geom.dropped


def _short_reason(reason: str) -> str:
    return reason.split(" (")[0]


#: Skip reasons of files that are not (attributable) DICOM images and need no warning.
_BENIGN_SKIP_REASONS = (
    "not a DICOM file",
    "directory/vendor index file",
    "DICOMDIR",
    "symbolic link",
    "localizer/scout",
    "derived secondary",
    "not a CT image",  # a readable DICOM object of another kind (a report, a structure set)
)

#: The non-DICOM files a study holds by name (:func:`index_headers` lists them apart).
STUDY_COMPANIONS: dict[str, str] = {
    MANIFEST_NAME: "the study's manifest",
    "truth.json": "the synthetic phantom's ground truth, from needlect synth",
}


def _name_files(files: Iterable[str], n: int = 5) -> str:
    names = sorted(set(files))
    more = f" and {len(names) - n} more" if len(names) > n else ""
    return ", ".join(names[:n]) + more


def index_headers(
    root: str,
    files: Sequence[str],
    headers: Sequence[FileHeader],
    skipped: Sequence[SkippedFile] = (),
) -> SeriesIndex:
    """The :class:`SeriesIndex` of ``files`` (in walk order) from their ``headers``
    (:func:`read_headers`, one per file); ``skipped`` are files the walk already set aside."""
    skipped = list(skipped)
    companions: list[SkippedFile] = []
    by_series: dict[str, list[SliceHeader]] = {}
    meta: dict[str, dict[str, Any]] = {}
    notes: dict[str, list[SkippedFile]] = {}
    # DICOM files that cannot be attributed to a series (e.g. a corrupt header) are reported in
    # the warnings of every series with slices in the same folder: they may be its slices
    orphans: dict[str, list[SkippedFile]] = {}
    for f, res in zip(files, headers, strict=True):
        if res.skip is not None:
            what = STUDY_COMPANIONS.get(Path(f).name)
            if what is not None and res.skip.startswith(NOT_DICOM_PREFIX):
                companions.append(SkippedFile(f, what))
                continue
            sk = SkippedFile(f, res.skip)
            skipped.append(sk)
            if res.series_uid is not None:
                notes.setdefault(res.series_uid, []).append(sk)
            elif not res.skip.startswith(_BENIGN_SKIP_REASONS):
                orphans.setdefault(_folder_of(f), []).append(sk)
            continue
        assert res.series_uid is not None
        by_series.setdefault(res.series_uid, []).extend(res.slices)
        meta.setdefault(res.series_uid, res.meta)

    series: list[SeriesInfo] = []
    for uid, slices in by_series.items():
        dirs = sorted({_folder_of(s.file) for s in slices})
        beside = [sk for d in dirs for sk in orphans.get(d, [])]
        info, dropped = _series_info(uid, slices, meta[uid], notes.get(uid, []), beside)
        series.append(info)
        skipped.extend(dropped)
    series.sort(key=lambda s: (s.series_number is None, s.series_number or 0, s.series_uid))
    skipped.sort(key=lambda s: s.file)
    return SeriesIndex(
        root=root, series=tuple(series), skipped=tuple(skipped), companions=tuple(companions)
    )
