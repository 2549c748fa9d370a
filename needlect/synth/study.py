"""Synthetic studies: scan plans (needle poses + manifest fields) and writing them as a study.

A *scan plan* (:class:`ScanPlan`) lists, per scan, the scan geometry, the needle pose(s) in CT
(LPS mm), the manifest fields of its ``[[scan]]`` entry and extra truth.  Any experiment is a
function that builds a plan (:func:`~needlect.synth.sweep.offset_sweep_plan` for the offset
sweep, :mod:`needlect.synth.checks` for the digital-twin verification kinds);
:func:`write_study` renders every scan, writes it as its own DICOM series and writes
``study.toml`` and ``truth.json``.

The records a plan is made of and the writer's helpers (:func:`manifest_text`,
:func:`seeded_uid`, :func:`needle_truth`, :func:`prepare_out_dir`) are shared with the study
written on a real background (:mod:`needlect.synth.background_study`).
"""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Literal

import numpy as np

from needlect import __version__
from needlect.errors import InvalidInputError
from needlect.io.study import DEFAULT_NEEDLE_DIAMETER_MM
from needlect.synth.phantom import Clutter, Needle
from needlect.synth.render import RenderOptions, render_volume
from needlect.synth.scan_geometry import ScanGeometry
from needlect.volume import SeriesIdentity

ManifestValue = str | int | float | list[float]
Layout = Literal["folders", "flat"]
FlatKey = Literal["series_uid", "series_number"]

#: Folder (inside the study) holding every series' files in the flat layout.
FLAT_FOLDER = "dicom"


@dataclass(frozen=True)
class PlannedScan:
    """One scan of a plan: where the scanner looks, what it sees, and its manifest entry."""

    name: str
    geometry: ScanGeometry
    needles: tuple[Needle, ...]
    manifest: dict[str, ManifestValue] = field(default_factory=dict)
    truth: dict[str, object] = field(default_factory=dict)


@dataclass(frozen=True)
class ScanPlan:
    """A whole synthetic experiment: its kind, scans, clutter and top-level truth."""

    kind: str
    scans: tuple[PlannedScan, ...]
    clutter: Clutter = field(default_factory=Clutter)
    truth: dict[str, object] = field(default_factory=dict)
    description: str = ""
    #: top-level ``study.toml`` keys besides kind and description (e.g. the needle's bevel)
    manifest_top: dict[str, ManifestValue] = field(default_factory=dict)


def with_bevel(plan: ScanPlan, bevel_deg: float) -> ScanPlan:
    """``plan`` with every needle's tip bevelled at ``bevel_deg`` (90: cut square) and the
    manifest saying so (``needle_bevel_deg``, ``needle_diameter_mm``), as a lab that knows its
    needle would write it."""
    try:
        scans = tuple(
            replace(s, needles=tuple(replace(n, bevel_deg=bevel_deg) for n in s.needles))
            for s in plan.scans
        )
    except ValueError as exc:
        raise InvalidInputError(f"needlect synth: {exc}") from exc
    diameters = {n.diameter_mm for s in scans for n in s.needles}
    top: dict[str, ManifestValue] = {"needle_bevel_deg": float(bevel_deg)}
    if len(diameters) == 1:
        top["needle_diameter_mm"] = float(next(iter(diameters)))
    return replace(
        plan,
        scans=scans,
        truth={**plan.truth, "bevel_deg": float(bevel_deg)},
        manifest_top={**plan.manifest_top, **top},
    )


def needle_manifest_keys(bevel_deg: float, diameter_mm: float) -> dict[str, ManifestValue]:
    """The study.toml keys that describe the needle, as a lab that knows it writes them: a
    bevel with the diameter, or a diameter that is not the manifest's default."""
    if bevel_deg < 90.0:
        return {"needle_bevel_deg": float(bevel_deg), "needle_diameter_mm": diameter_mm}
    if abs(diameter_mm - DEFAULT_NEEDLE_DIAMETER_MM) > 1e-9:
        return {"needle_diameter_mm": diameter_mm}
    return {}


def _manifest_top(plan: ScanPlan) -> dict[str, ManifestValue]:
    """``plan``'s top-level study.toml keys, with the needle's diameter where every needle has
    the same one and the plan does not say it (:func:`needle_manifest_keys`: a 20 G sweep says
    it is 0.908 mm)."""
    diameters = {float(n.diameter_mm) for s in plan.scans for n in s.needles}
    if "needle_diameter_mm" in plan.manifest_top or len(diameters) != 1:
        return dict(plan.manifest_top)
    return {**plan.manifest_top, **needle_manifest_keys(90.0, next(iter(diameters)))}


@dataclass(frozen=True)
class StudyWriteOptions:
    """How :func:`write_study` lays a plan out on disk."""

    render: RenderOptions = field(default_factory=RenderOptions)
    layout: Layout = "folders"
    flat_key: FlatKey = "series_uid"
    scouts: bool = False
    transfer_syntax: str = "1.2.840.10008.1.2.1"
    seed: int = 0
    force: bool = False
    #: the scans' acquisition date (DICOM ``YYYYMMDD``; see DicomWriteOptions.acquisition_date)
    acquisition_date: str | None = None


@dataclass(frozen=True)
class WrittenStudy:
    """What :func:`write_study` wrote."""

    root: Path
    manifest: Path
    truth: Path
    series_files: tuple[tuple[Path, ...], ...]


def seed_int(*parts: int) -> int:
    return int(np.random.SeedSequence([abs(int(p)) for p in parts]).generate_state(1)[0])


def _toml_value(v: object) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"cannot write non-finite number {v!r} to TOML")
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # a JSON string is a TOML basic string
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def manifest_text(
    kind: str,
    entries: Sequence[dict[str, ManifestValue]],
    description: str,
    top: dict[str, ManifestValue] | None = None,
) -> str:
    """``study.toml`` text for ``kind`` (and the other top-level keys ``top``) with one
    ``[[scan]]`` table per entry."""
    lines = [
        "# Written by needlect synth. Ground truth is in truth.json (never read by needlect).",
        f"kind = {_toml_value(kind)}",
    ]
    if description:
        lines.append(f"description = {_toml_value(description)}")
    lines += [f"{key} = {_toml_value(value)}" for key, value in (top or {}).items()]
    for entry in entries:
        lines += ["", "[[scan]]"]
        lines += [f"{key} = {_toml_value(value)}" for key, value in entry.items()]
    return "\n".join(lines) + "\n"


def seeded_uid(*parts: object) -> str:
    from pydicom.uid import generate_uid

    return str(generate_uid(entropy_srcs=["needlect-synth", *map(str, parts)]))


def needle_truth(needle: Needle) -> dict[str, object]:
    return {
        "z_ct_mm": float(needle.midpoint_mm[2]),
        "tip_mm": [float(v) for v in needle.tip],
        "root_mm": [float(v) for v in needle.root],
        "midpoint_mm": [float(v) for v in needle.midpoint_mm],
        "direction": [float(v) for v in needle.direction],
        "diameter_mm": float(needle.diameter_mm),
        "bevel_deg": float(needle.bevel_deg),
        "length_mm": needle.length_mm,
        "hu": float(needle.hu),
    }


def prepare_out_dir(root: Path, force: bool, names: Sequence[str]) -> None:
    if root.exists() and not root.is_dir():
        raise InvalidInputError(f"{root}: exists and is not a folder")
    if root.exists() and any(root.iterdir()):
        if not force:
            raise InvalidInputError(
                f"{root}: folder is not empty; pass --force to overwrite a synthetic study there"
            )
        # remove only what a previous `needlect synth` wrote, so no stale series mix in
        for name in ("study.toml", "truth.json"):
            if (root / name).is_file():
                (root / name).unlink()
        for sub in (*names, FLAT_FOLDER):
            target = root / sub
            if target.is_dir() and not target.is_symlink():
                shutil.rmtree(target)
    root.mkdir(parents=True, exist_ok=True)


@dataclass(frozen=True)
class _SeriesIds:
    """What identifies one scan's series in a written study: its number and UID, and the UIDs
    of the study and of the frame of reference (every scan's)."""

    series_number: int
    series_uid: str
    study_uid: str
    frame_uid: str


def _check_layout(options: StudyWriteOptions) -> None:
    """Raises InvalidInputError for a layout or a flat key that is not one of the known."""
    if options.layout not in ("folders", "flat"):
        raise InvalidInputError(f"layout must be 'folders' or 'flat', got {options.layout!r}")
    if options.flat_key not in ("series_uid", "series_number"):
        raise InvalidInputError(
            f"flat_key must be 'series_uid' or 'series_number', got {options.flat_key!r}"
        )


def _write_scan_series(
    plan: ScanPlan, i: int, folder: Path, ids: _SeriesIds, options: StudyWriteOptions
) -> tuple[Path, ...]:
    """Renders scan ``i`` of ``plan`` and writes it as a DICOM series into ``folder`` (with a
    scout beside it where ``options.scouts``); its files."""
    from needlect.synth.dicom_encode import JPEG_EXTENDED_12BIT
    from needlect.synth.dicom_writer import DicomWriteOptions, write_ct_series, write_scout

    scan = plan.scans[i]
    seed = int(options.seed)
    render_opts = replace(options.render, seed=seed_int(seed, options.render.seed, i, 2))
    identity = SeriesIdentity(
        series_uid=ids.series_uid,
        series_number=ids.series_number,
        frame_of_reference_uid=ids.frame_uid,
        folder=str(folder),
        description=f"{plan.kind} {scan.name}",
    )
    volume = render_volume(scan.geometry, scan.needles, plan.clutter, render_opts, identity)
    dicom_opts = DicomWriteOptions(
        series_number=ids.series_number,
        series_uid=ids.series_uid,
        study_uid=ids.study_uid,
        frame_of_reference_uid=ids.frame_uid,
        series_description=f"needlect {plan.kind} {scan.name}",
        seed=seed,
        transfer_syntax=options.transfer_syntax,
        acquisition_date=options.acquisition_date,
    )
    if options.transfer_syntax == JPEG_EXTENDED_12BIT:
        # 12-bit unsigned samples (a 12-bit scanner's -1024..3071 HU)
        dicom_opts = replace(dicom_opts, storage="uint16", bits_stored=12)
    files = write_ct_series(volume, folder, dicom_opts)
    del volume
    if options.scouts:
        files = [*files, write_scout(folder, files[0])]
    return tuple(files)


def _manifest_entry(
    scan: PlannedScan, ids: _SeriesIds, options: StudyWriteOptions
) -> dict[str, ManifestValue]:
    """The scan's ``[[scan]]`` entry: how it names its series (by folder, UID or number, as the
    layout asks), then its own fields."""
    entry: dict[str, ManifestValue] = {}
    if options.layout == "folders":
        entry["path"] = scan.name
    elif options.flat_key == "series_uid":
        entry["series_uid"] = ids.series_uid
    else:
        entry["series_number"] = ids.series_number
    entry.update(scan.manifest)
    return entry


def _scan_truth(
    scan: PlannedScan, ids: _SeriesIds, options: StudyWriteOptions
) -> dict[str, object]:
    """The scan's record in ``truth.json``: its series, its own truth, its needles and its
    geometry."""
    g = scan.geometry
    needles = [needle_truth(nd) for nd in scan.needles]
    return {
        "name": scan.name,
        **({"path": scan.name} if options.layout == "folders" else {}),
        "series_uid": ids.series_uid,
        "series_number": ids.series_number,
        **scan.truth,
        **(needles[0] if len(needles) == 1 else {}),
        "needles": needles,
        "geometry": {
            **asdict(g),
            "slice_positions_mm": [float(v) for v in g.slice_origins_mm @ g.normal],
        },
    }


def _study_truth(
    plan: ScanPlan,
    options: StudyWriteOptions,
    uids: tuple[str, str],
    truth_scans: list[dict[str, object]],
) -> dict[str, object]:
    """``truth.json`` of the study: the plan's truth, the study's and the frame of reference's
    UIDs (``uids``), how it was written, the clutter and every scan's truth."""
    return {
        "kind": plan.kind,
        **plan.truth,
        "needlect_version": __version__,
        "study_uid": uids[0],
        "frame_of_reference_uid": uids[1],
        "write": {
            "layout": options.layout,
            "flat_key": options.flat_key if options.layout == "flat" else None,
            "scouts": options.scouts,
            "transfer_syntax": options.transfer_syntax,
            "seed": int(options.seed),
            "render": asdict(options.render),
        },
        "clutter": {
            "shapes": [{"type": type(s).__name__, **asdict(s)} for s in plan.clutter.shapes],
            "specks": [asdict(s) for s in plan.clutter.specks],
            "background_hu": plan.clutter.background_hu,
            **({"solids": [asdict(r) for r in plan.clutter.solids]} if plan.clutter.solids else {}),
        },
        "scans": truth_scans,
    }


def write_study(
    plan: ScanPlan,
    out_dir: str | Path,
    options: StudyWriteOptions,
    *,
    progress: Callable[[int, int, str], None] | None = None,
) -> WrittenStudy:
    """Renders every scan of ``plan`` and writes the study (DICOM, study.toml, truth.json).

    Deterministic for ``options.seed``: the same plan and options give the same bytes.
    ``progress`` is told ``(scans written, scans, the scan being written)`` before every scan
    and once at the end.

    Raises
    ------
    InvalidInputError
        when ``out_dir`` is a non-empty folder and ``options.force`` is False, or the options
        are invalid.
    """
    _check_layout(options)
    root = Path(out_dir)
    prepare_out_dir(root, options.force, [s.name for s in plan.scans])
    seed = int(options.seed)
    study_uid = seeded_uid("study", seed, plan.kind)
    frame_uid = seeded_uid("frame", seed, plan.kind)
    entries: list[dict[str, ManifestValue]] = []
    truth_scans: list[dict[str, object]] = []
    all_files: list[tuple[Path, ...]] = []
    for i, scan in enumerate(plan.scans):
        if progress is not None:
            progress(i, len(plan.scans), scan.name)
        ids = _SeriesIds(i + 1, seeded_uid("series", seed, plan.kind, i), study_uid, frame_uid)
        folder = root / (scan.name if options.layout == "folders" else FLAT_FOLDER)
        all_files.append(_write_scan_series(plan, i, folder, ids, options))
        entries.append(_manifest_entry(scan, ids, options))
        truth_scans.append(_scan_truth(scan, ids, options))
    manifest = root / "study.toml"
    manifest.write_text(
        manifest_text(plan.kind, entries, plan.description, _manifest_top(plan)), encoding="utf-8"
    )
    truth = _study_truth(plan, options, (study_uid, frame_uid), truth_scans)
    truth_path = root / "truth.json"
    truth_path.write_text(json.dumps(truth, indent=2) + "\n", encoding="utf-8")
    if progress is not None:
        progress(len(plan.scans), len(plan.scans), "")
    return WrittenStudy(root, manifest, truth_path, tuple(all_files))
