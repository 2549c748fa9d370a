"""A study on a real background written: every scan's needle rendered into a copy of the real
series (:mod:`needlect.synth.background`), with new UIDs, ``truth.json`` and ``study.toml``.  The
plan is an offset sweep's (:mod:`needlect.synth.background_sweep`) or a verification study's
(:mod:`needlect.synth.background_checks`); the study's kind is the plan's.

Truth
-----
``truth.json`` has the phantom's keys of the same kind (an offset sweep's ``theta_r_deg``, and
per scan ``z_ct_mm``, ``tip_mm``, ``root_mm``, ``direction``, ``y_w_mm``; a verification
study's twin, exact errors and per scan command and pose; ``geometry`` as the loader reads the
series) in the frame
needlect reads the series in (the patient's LPS mm for a head-first-supine series; see
docs/frames.md), plus the background (the source series and its geometry) and per scan where the
needle enters the skin (``entry_mm``), the background HU at its tip (``tip_background_hu``),
whether its tip lies in bone (``tip_in_bone``) and whether it crosses bone (``crosses_bone``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from needlect import __version__
from needlect.errors import InvalidInputError
from needlect.synth.background import (
    Background,
    BackgroundRender,
    FloatArray,
    add_to_stored,
    default_kernel_sigma_mm,
    needle_excess_hu,
)
from needlect.synth.background_sweep import BackgroundPlan, BackgroundScan
from needlect.synth.phantom import Needle
from needlect.volume import CTVolume


@dataclass(frozen=True)
class BackgroundWriteOptions:
    """How :func:`write_background_study` renders and writes."""

    render: BackgroundRender = field(default_factory=BackgroundRender)
    seed: int = 0
    force: bool = False


@dataclass(frozen=True)
class WrittenBackgroundStudy:
    root: Path
    manifest: Path
    truth: Path
    series_files: tuple[tuple[Path, ...], ...]
    transfer_syntaxes: tuple[str, ...]


def check_destination(series_dir: str | Path, out_dir: str | Path) -> None:
    """Refuse to write a study inside the background's folder or around it.

    Raises
    ------
    InvalidInputError
        when ``out_dir`` lies inside ``series_dir`` or holds it.
    """
    src_root, dest = Path(series_dir).resolve(), Path(out_dir).resolve()
    if _inside(dest, src_root) or _inside(src_root, dest):
        where = "inside" if _inside(dest, src_root) else "around"
        raise InvalidInputError(
            f"{out_dir}: the study would be written {where} the background series "
            f"{series_dir}, which is never modified; choose another folder"
        )


def _inside(child: Path, parent: Path) -> bool:
    try:
        child.relative_to(parent)
    except ValueError:
        return False
    return True


def _output_syntax(source: str) -> str:
    """The transfer syntax a slice with a needle is written in: the source's where it is
    uncompressed or a lossless syntax the writer encodes, else Explicit VR Little Endian (a
    lossy source is not compressed again)."""
    from needlect.synth import dicom_encode as dw

    lossless = {
        dw.DEFLATED_EXPLICIT_VR_LITTLE_ENDIAN,
        dw.RLE_LOSSLESS,
        dw.JPEG_LS_LOSSLESS,
        dw.JPEG_2000_LOSSLESS,
        dw.JPEG_LOSSLESS_SV1,
        dw.JPEG_LOSSLESS,
        dw.HTJ2K_LOSSLESS,
    }
    if source in ("1.2.840.10008.1.2", dw.EXPLICIT_VR_LITTLE_ENDIAN):
        return source
    if source in lossless:
        from pydicom.uid import UID

        try:
            dw.check_encoder(UID(source))
        except InvalidInputError:
            return dw.EXPLICIT_VR_LITTLE_ENDIAN
        return source
    return dw.EXPLICIT_VR_LITTLE_ENDIAN


def _stored_pixels(header: Any) -> NDArray[Any]:
    """A slice's stored integers, read as the loader reads them."""
    from needlect.io.pixels import stored_pixels

    kind = "i" if header.pixel_representation == 1 else "u"
    return np.asarray(stored_pixels(header)).astype(f"{kind}2")


def _truth_geometry(volume: CTVolume, thickness: FloatArray) -> dict[str, Any]:
    return {
        "rows": volume.shape[1],
        "cols": volume.shape[2],
        "n_slices": volume.n_slices,
        "pixel_mm": [float(v) for v in volume.pixel_spacing_mm],
        "slice_thickness_mm": float(volume.slice_thickness_mm or 0.0),
        "slice_thickness_per_slice_mm": [float(v) for v in thickness],
        "gantry_tilt_deg": float(volume.gantry_tilt_deg),
        "uniform_spacing": bool(volume.uniform_spacing),
        "row_axis": [float(v) for v in volume.row_axis],
        "col_axis": [float(v) for v in volume.col_axis],
        "slice_normal": [float(v) for v in volume.slice_normal],
        "slice_origins_mm": [[float(v) for v in o] for o in volume.slice_origins_mm],
        "slice_positions_mm": [float(v) for v in volume.slice_positions_mm],
    }


@dataclass(frozen=True)
class _ScanSeries:
    """Where one scan's series is written and what identifies it: its folder, its scan's name,
    its number and UID, the UIDs of the study and the frame of reference (every scan's), and the
    seed the UIDs derive from."""

    folder: Path
    name: str
    series_number: int
    series_uid: str
    study_uid: str
    frame_uid: str
    seed: int
    kind: str


@dataclass(frozen=True)
class _WrittenSlice:
    """A slice written: its file, the transfer syntax it is stored in, and the highest HU of the
    pixels the needle changed in it (-inf where it changed none)."""

    path: Path
    transfer_syntax: str
    peak_hu: float


def _needle_pixels(
    h: Any,
    hu: NDArray[Any],
    excess_hu: FloatArray,
    stored: NDArray[Any],
) -> tuple[NDArray[Any], float]:
    """A slice's stored integers ``stored`` (header ``h``, HU ``hu``) with the needle's
    ``excess_hu`` added (:func:`add_to_stored`, off the padding range), and the highest HU of
    the pixels it changed (-inf where it changed none)."""
    padding = None
    if h.padding_value is not None:
        lim = h.padding_limit if h.padding_limit is not None else h.padding_value
        padding = (min(h.padding_value, lim), max(h.padding_value, lim))
    new = add_to_stored(
        stored,
        hu,
        excess_hu,
        slope=h.rescale_slope,
        intercept=h.rescale_intercept,
        bits_stored=h.bits_stored,
        pixel_representation=h.pixel_representation,
        padding=padding,
    )
    changed = new != stored
    peak = -math.inf
    if changed.any():
        peak = float(new[changed].max()) * h.rescale_slope + h.rescale_intercept
    return new, peak


def _write_slice(
    series: _ScanSeries,
    k: int,
    h: Any,
    volume: CTVolume,
    excess: dict[int, FloatArray],
    stored_cache: dict[int, NDArray[Any]],
    src_folder: Path,
) -> _WrittenSlice:
    """Writes slice ``k`` of the background (header ``h``) into the scan's series, under the
    same relative path: the source's headers with the series' UIDs, number and description,
    and the needle's pixels where it adds to them (a big-endian source is written again in
    the writer's syntax).  ``stored_cache`` keeps each slice's stored integers across scans."""
    from pydicom import dcmread
    from pydicom.uid import UID

    from needlect.outputs.write import atomic_path
    from needlect.synth.dicom_encode import set_pixels
    from needlect.synth.study import seeded_uid

    ds = dcmread(h.file)
    ds.StudyInstanceUID = series.study_uid
    ds.SeriesInstanceUID = series.series_uid
    ds.FrameOfReferenceUID = series.frame_uid
    sop_uid = seeded_uid("background-instance", series.seed, series.series_uid, k)
    ds.SOPInstanceUID = sop_uid
    ds.file_meta.MediaStorageSOPInstanceUID = UID(sop_uid)
    ds.SeriesNumber = series.series_number
    description = f"needlect {series.kind} {series.name}"
    src_desc = str(ds.get("SeriesDescription", "") or "")
    ds.SeriesDescription = (f"{description} on {src_desc}" if src_desc else description)[:64]
    ds.DerivationDescription = "needlect synth --background: a rendered needle added"
    syntax, peak = h.transfer_syntax, -math.inf
    if k in excess or h.transfer_syntax == "1.2.840.10008.1.2.2":
        if k not in stored_cache:
            stored_cache[k] = _stored_pixels(h)
        stored, peak = _needle_pixels(
            h, volume.hu[k], excess.get(k, np.zeros(volume.shape[1:])), stored_cache[k]
        )
        syntax = _output_syntax(h.transfer_syntax)
        if "PixelData" in ds:
            del ds.PixelData
        set_pixels(ds, stored, UID(syntax))
        if not UID(syntax).is_compressed:
            ds["PixelData"].VR = "OW"
        if syntax != h.transfer_syntax:
            ds.file_meta.TransferSyntaxUID = UID(syntax)
    rel = Path(h.file).resolve().relative_to(src_folder.resolve())
    path = series.folder / rel
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        ds.save_as(tmp, enforce_file_format=True)
    return _WrittenSlice(path, syntax, peak)


def _write_scan(
    background: Background,
    scan: BackgroundScan,
    series: _ScanSeries,
    render: BackgroundRender,
    geometry: dict[str, Any],
    stored_cache: dict[int, NDArray[Any]],
) -> tuple[tuple[_WrittenSlice, ...], dict[str, Any]]:
    """Renders ``scan``'s needle into the background and writes every slice as the scan's
    series; the slices written and the scan's truth."""
    volume = background.volume
    thickness = background.thickness_per_slice_mm
    excess = needle_excess_hu(volume, [scan.needle], thickness, render)
    src_folder = Path(background.info.folder)
    written = tuple(
        _write_slice(series, k, h, volume, excess, stored_cache, src_folder)
        for k, h in enumerate(background.info.slice_headers)
    )
    record: dict[str, Any] = {
        "name": scan.name,
        "path": scan.name,
        "series_uid": series.series_uid,
        "series_number": series.series_number,
        **scan.truth,
        **_needle_record(scan.needle),
        "needles": [_needle_record(scan.needle)],
        "needle_peak_hu": max((w.peak_hu for w in written), default=-math.inf),
        "slices_with_needle": sorted(excess),
        "geometry": geometry,
    }
    return written, record


def _study_truth(
    background: Background,
    plan: BackgroundPlan,
    options: BackgroundWriteOptions,
    uids: tuple[str, str],
    syntaxes: set[str],
    truth_scans: list[dict[str, Any]],
) -> dict[str, Any]:
    """``truth.json`` of the study: the plan's truth, the study's and the frame of reference's
    UIDs (``uids``), how it was written, the background series and every scan's truth."""
    from pydicom import dcmread

    info, volume = background.info, background.volume
    headers = list(info.slice_headers)
    src0 = dcmread(headers[0].file, stop_before_pixels=True)
    return {
        "kind": plan.kind,
        **plan.truth,
        "needlect_version": __version__,
        "study_uid": uids[0],
        "frame_of_reference_uid": uids[1],
        "write": {
            "layout": "folders",
            "seed": int(options.seed),
            "render": asdict(options.render),
            "kernel_sigma_mm": (
                options.render.kernel_sigma_mm
                if options.render.kernel_sigma_mm is not None
                else default_kernel_sigma_mm(volume.pixel_spacing_mm)
            ),
            "transfer_syntaxes": sorted(syntaxes),
        },
        "background": {
            "folder": str(background.path),
            "series_uid": info.series_uid,
            "series_description": info.description,
            "manufacturer": str(src0.get("Manufacturer", "") or ""),
            "model": str(src0.get("ManufacturerModelName", "") or ""),
            "convolution_kernel": str(src0.get("ConvolutionKernel", "") or ""),
            "patient_position": info.patient_position,
            "stored_range_hu": [[float(a), float(b)] for a, b in background.stored_range_hu],
            "files": [str(Path(h.file).name) for h in headers],
        },
        "scans": truth_scans,
    }


def write_background_study(
    background: Background,
    plan: BackgroundPlan,
    out_dir: str | Path,
    options: BackgroundWriteOptions | None = None,
    *,
    progress: Callable[[int, int, str], None] | None = None,
) -> WrittenBackgroundStudy:
    """Renders every scan's needle into a copy of ``background`` and writes the study: one
    folder per scan with the series' files (same names, the source's headers, new UIDs), then
    ``truth.json`` and ``study.toml`` (each written atomically, ``study.toml`` last).

    Deterministic for ``options.seed``.  The background's files are only read.  ``progress``
    is told ``(scans written, scans, the scan being written)`` before every scan and once at
    the end.

    Raises
    ------
    InvalidInputError
        when ``out_dir`` is a non-empty folder (without ``force``), lies inside the background's
        folder or holds it.
    """
    from needlect.outputs.write import write_json_atomic, write_text_atomic
    from needlect.synth.study import manifest_text, prepare_out_dir, seeded_uid

    opts = options or BackgroundWriteOptions()
    root = Path(out_dir)
    check_destination(background.path, root)
    prepare_out_dir(root, opts.force, [s.name for s in plan.scans])
    # (a verification study's UIDs differ from the offset sweep's on the same series and seed)
    source_uid = background.info.series_uid
    if plan.kind != "offset-sweep":
        source_uid = f"{source_uid}/{plan.kind}"
    seed = int(opts.seed)
    study_uid = seeded_uid("background-study", seed, source_uid)
    frame_uid = seeded_uid("background-frame", seed, source_uid)
    geometry = _truth_geometry(background.volume, background.thickness_per_slice_mm)
    stored_cache: dict[int, NDArray[Any]] = {}
    entries: list[dict[str, Any]] = []
    truth_scans: list[dict[str, Any]] = []
    all_files: list[tuple[Path, ...]] = []
    syntaxes: set[str] = set()
    for i, scan in enumerate(plan.scans):
        if progress is not None:
            progress(i, len(plan.scans), scan.name)
        series_uid = seeded_uid("background-series", seed, source_uid, i)
        series = _ScanSeries(
            root / scan.name, scan.name, i + 1, series_uid, study_uid, frame_uid, seed, plan.kind
        )
        written, record = _write_scan(background, scan, series, opts.render, geometry, stored_cache)
        all_files.append(tuple(w.path for w in written))
        syntaxes.update(w.transfer_syntax for w in written)
        truth_scans.append(record)
        entries.append({"path": scan.name, **scan.manifest})
    truth = _study_truth(background, plan, opts, (study_uid, frame_uid), syntaxes, truth_scans)
    truth_path = write_json_atomic(root / "truth.json", truth)
    manifest = write_text_atomic(
        root / "study.toml",
        manifest_text(plan.kind, entries, plan.description, plan.manifest_top),
    )
    if progress is not None:
        progress(len(plan.scans), len(plan.scans), "")
    return WrittenBackgroundStudy(
        root, manifest, truth_path, tuple(all_files), tuple(sorted(syntaxes))
    )


def _needle_record(needle: Needle) -> dict[str, Any]:
    from needlect.synth.study import needle_truth

    return needle_truth(needle)
