"""Synthetic studies: scan plans (needle poses + manifest fields) and writing them as a study.

A *scan plan* (:class:`ScanPlan`) lists, per scan, the scan geometry, the needle pose(s) in CT
(LPS mm), the manifest fields of its ``[[scan]]`` entry and extra truth.  Any experiment is a
function that builds a plan (:func:`offset_sweep_plan` here; the digital-twin verification kinds
add their own); :func:`write_study` renders every scan, writes it as its own DICOM series and
writes ``study.toml`` and ``truth.json``.

The offset sweep (paper §IV.B, §V.A)
------------------------------------
Frames (the same as :mod:`needlect.frames`): CT = DICOM LPS mm; doctor frame X_D = +z_CT,
Y_D = -x_CT, Z_D = -y_CT (up for a supine patient); robot world frame with
``p_D = Rz(θ_r) p_W``.  The robot stands rotated by θ_r about the vertical axis and holds the
needle vertical (root above, tip below: root->tip = -Z_W = +y_CT = ``(0, 1, 0)``).  It moves along
y_W from 0 to 200 mm in 20 mm steps, so a step Δy_W moves the needle by

    Δz_CT = -sin θ_r · Δy_W,     Δx_CT = -cos θ_r · Δy_W,

consistent with eq. 18 (θ_r = -asin(Δz_CT / Δy_W)).  The needle at y_W = 0 sits at
``x_CT = 100 cos θ_r`` (so the sweep is centred in the field of view), ``z_CT = z0_mm`` and its tip
``insertion_depth_mm`` below the body's top surface; its root stays inside the field of view.
Each scan covers ``n_slices`` around the needle starting at a random (seeded) table position, so
the slice phase relative to the needle differs from scan to scan.

Truth
-----
``truth.json`` records θ_r and, per scan, the needle's true ``z_ct_mm`` (z of the axis midway
between root and tip), ``tip_mm``, ``root_mm``, ``direction`` (unit, root->tip), ``y_w_mm`` and
every generation parameter.  Nothing in needlect's pipeline reads it; ``study.toml`` is complete
without it.
"""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Literal

import numpy as np

from needlect import __version__
from needlect.errors import InvalidInputError
from needlect.synth.phantom import (
    Clutter,
    Needle,
    ScanGeometry,
    Sphere,
    body_clutter,
    gauge_diameter_mm,
)
from needlect.synth.render import RenderOptions, render_volume
from needlect.volume import SeriesIdentity

ManifestValue = str | int | float | list[float]
Layout = Literal["folders", "flat"]
FlatKey = Literal["series_uid", "series_number"]

#: Folder (inside the study) holding every series' files in the flat layout.
FLAT_FOLDER = "dicom"

DEFAULT_Y_W_MM: tuple[float, ...] = tuple(float(v) for v in range(0, 201, 20))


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


@dataclass(frozen=True)
class WrittenStudy:
    """What :func:`write_study` wrote."""

    root: Path
    manifest: Path
    truth: Path
    series_files: tuple[tuple[Path, ...], ...]


# --------------------------------------------------------------------------- plans
def default_body(geometry: ScanGeometry, *, specks: tuple[Sphere, ...] = ()) -> Clutter:
    """A torso scaled to the field of view, lying on the bed, with bone and bed clutter."""
    fov_h, fov_w = geometry.fov_mm
    cx, cy = geometry.center_xy_mm
    return body_clutter(
        (cx, cy + 0.05 * fov_h),
        0.38 * fov_w,
        0.27 * fov_h,
        fat_mm=min(15.0, 0.08 * fov_h),
        specks=specks,
    )


def _seed_int(*parts: int) -> int:
    return int(np.random.SeedSequence([abs(int(p)) for p in parts]).generate_state(1)[0])


def offset_sweep_plan(
    theta_r_deg: float = -10.08,
    *,
    rows: int = 512,
    cols: int = 512,
    pixel_mm: float = 0.8,
    thickness_mm: float = 2.5,
    spacing_mm: float | None = None,
    n_slices: int = 16,
    tilt_deg: float = 0.0,
    y_w_mm: Sequence[float] = DEFAULT_Y_W_MM,
    z0_mm: float = 0.0,
    gauge: int = 18,
    needle_length_mm: float = 120.0,
    insertion_depth_mm: float = 30.0,
    n_specks: int = 0,
    clutter: bool = True,
    seed: int = 0,
) -> ScanPlan:
    """The paper's installation-offset sweep as a plan (see the module docstring).

    Raises
    ------
    InvalidInputError
        when the sweep leaves the field of view or a parameter is out of range.
    """
    from needlect.frames import ct_from_world

    if not -45.0 < theta_r_deg < 45.0:
        raise InvalidInputError(f"theta_r_deg must be within (-45, 45) degrees, got {theta_r_deg}")
    if len(y_w_mm) < 2:
        raise InvalidInputError("an offset sweep needs at least two y_W positions")
    spacing = float(spacing_mm if spacing_mm is not None else thickness_mm)
    try:
        base_geometry = ScanGeometry(
            rows=rows,
            cols=cols,
            pixel_mm=(pixel_mm, pixel_mm),
            slice_thickness_mm=thickness_mm,
            slice_spacing_mm=spacing,
            n_slices=n_slices,
            gantry_tilt_deg=tilt_deg,
        )
        diameter = gauge_diameter_mm(gauge)
    except ValueError as exc:
        raise InvalidInputError(f"needlect synth: {exc}") from exc
    theta = math.radians(theta_r_deg)
    rng = np.random.default_rng(_seed_int(seed, 1))
    fov_h, fov_w = base_geometry.fov_mm
    cx, cy = base_geometry.center_xy_mm
    specks = tuple(
        Sphere(
            (
                float(cx + rng.uniform(-0.3, 0.3) * fov_w),
                float(cy + rng.uniform(-0.1, 0.25) * fov_h),
                float(z0_mm + rng.uniform(-10.0, 45.0)),
            ),
            float(rng.uniform(0.4, 1.2)),
        )
        for _ in range(int(n_specks))
    )
    scene = default_body(base_geometry, specks=specks) if clutter else Clutter()
    body_top = scene.body_top_y_mm if scene.body_top_y_mm is not None else cy - 0.22 * fov_h
    tip_y = body_top + insertion_depth_mm
    fov_top = cy - 0.5 * fov_h
    root_y = max(tip_y - needle_length_mm, fov_top + 0.03 * fov_h)
    if root_y >= tip_y - 10.0:
        raise InvalidInputError(
            f"the needle does not fit in the field of view ({fov_h:.1f} mm tall): "
            f"tip at y={tip_y:.1f} mm, field of view from y={fov_top:.1f} mm"
        )
    ct_w = ct_from_world(theta)
    y_w = np.asarray(y_w_mm, dtype=np.float64)
    y_mid = 0.5 * (float(y_w.min()) + float(y_w.max()))
    down_ct = ct_w @ np.array([0.0, 0.0, -1.0])  # the needle points down: -Z_W
    x_half = 0.5 * fov_w - 2.0 * diameter - 2.0
    scans: list[PlannedScan] = []
    extent = (n_slices - 1) * spacing
    tan_tilt = math.tan(math.radians(tilt_deg))
    for i, yw in enumerate(y_w):
        offset = ct_w @ np.array([0.0, float(yw) - y_mid, 0.0])
        x = cx + float(offset[0])
        z = z0_mm + float((ct_w @ np.array([0.0, float(yw), 0.0]))[2])
        if abs(x - cx) > x_half:
            raise InvalidInputError(
                f"at y_W = {yw:g} mm the needle (x = {x:.1f} mm) leaves the "
                f"{fov_w:.1f} mm field of view; use more columns or larger pixels"
            )
        tip = np.array([x, tip_y, z])
        root = np.array([x, root_y, z])
        needle = Needle(
            (float(tip[0]), float(tip[1]), float(tip[2])),
            (float(root[0]), float(root[1]), float(root[2])),
            diameter,
        )
        # table position: the slice whose plane holds the needle's midpoint lands at a random
        # fraction of the stack (so the slice phase differs per scan)
        y_needle_mid = 0.5 * (tip_y + root_y)
        z_plane_mid = z - (y_needle_mid - cy) * tan_tilt
        frac = float(rng.uniform(0.35, 0.65)) if n_slices > 1 else 0.0
        geometry = replace(base_geometry, z_start_mm=float(z_plane_mid - frac * extent))
        name = f"scan_{i:02d}"
        manifest: dict[str, ManifestValue] = {
            "y_w_mm": float(yw),
            "ideal_direction_ct": [float(v) for v in down_ct],
        }
        truth: dict[str, object] = {"y_w_mm": float(yw)}
        scans.append(PlannedScan(name, geometry, (needle,), manifest, truth))
    params = {
        "theta_r_deg": float(theta_r_deg),
        "rows": rows,
        "cols": cols,
        "pixel_mm": float(pixel_mm),
        "thickness_mm": float(thickness_mm),
        "spacing_mm": spacing,
        "n_slices": int(n_slices),
        "tilt_deg": float(tilt_deg),
        "y_w_mm": [float(v) for v in y_w],
        "z0_mm": float(z0_mm),
        "gauge": int(gauge),
        "diameter_mm": diameter,
        "needle_length_mm": float(tip_y - root_y),
        "insertion_depth_mm": float(insertion_depth_mm),
        "n_specks": int(n_specks),
        "clutter": bool(clutter),
        "seed": int(seed),
    }
    return ScanPlan(
        kind="offset-sweep",
        scans=tuple(scans),
        clutter=scene,
        truth={"theta_r_deg": float(theta_r_deg), "plan": params},
        description=f"needlect synthetic offset sweep, theta_r = {theta_r_deg:g} deg",
    )


# --------------------------------------------------------------------------- writing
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


def _uid(*parts: object) -> str:
    from pydicom.uid import generate_uid

    return str(generate_uid(entropy_srcs=["needlect-synth", *map(str, parts)]))


def _needle_truth(needle: Needle) -> dict[str, object]:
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


def _prepare_out_dir(root: Path, force: bool, names: Sequence[str]) -> None:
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


def write_study(plan: ScanPlan, out_dir: str | Path, options: StudyWriteOptions) -> WrittenStudy:
    """Render every scan of ``plan`` and write the study (DICOM, study.toml, truth.json).

    Deterministic for ``options.seed``: the same plan and options give the same bytes.

    Raises
    ------
    InvalidInputError
        when ``out_dir`` is a non-empty folder and ``options.force`` is False, or the options
        are invalid.
    """
    from needlect.synth.dicom_writer import (
        JPEG_EXTENDED_12BIT,
        DicomWriteOptions,
        write_ct_series,
        write_scout,
    )

    if options.layout not in ("folders", "flat"):
        raise InvalidInputError(f"layout must be 'folders' or 'flat', got {options.layout!r}")
    if options.flat_key not in ("series_uid", "series_number"):
        raise InvalidInputError(
            f"flat_key must be 'series_uid' or 'series_number', got {options.flat_key!r}"
        )
    root = Path(out_dir)
    _prepare_out_dir(root, options.force, [s.name for s in plan.scans])
    seed = int(options.seed)
    study_uid = _uid("study", seed, plan.kind)
    frame_uid = _uid("frame", seed, plan.kind)
    entries: list[dict[str, ManifestValue]] = []
    truth_scans: list[dict[str, object]] = []
    all_files: list[tuple[Path, ...]] = []
    for i, scan in enumerate(plan.scans):
        series_number = i + 1
        series_uid = _uid("series", seed, plan.kind, i)
        folder = root / (scan.name if options.layout == "folders" else FLAT_FOLDER)
        render_opts = replace(options.render, seed=_seed_int(seed, options.render.seed, i, 2))
        identity = SeriesIdentity(
            series_uid=series_uid,
            series_number=series_number,
            frame_of_reference_uid=frame_uid,
            folder=str(folder),
            description=f"{plan.kind} {scan.name}",
        )
        volume = render_volume(scan.geometry, scan.needles, plan.clutter, render_opts, identity)
        dicom_opts = DicomWriteOptions(
            series_number=series_number,
            series_uid=series_uid,
            study_uid=study_uid,
            frame_of_reference_uid=frame_uid,
            series_description=f"needlect {plan.kind} {scan.name}",
            seed=seed,
            transfer_syntax=options.transfer_syntax,
        )
        if options.transfer_syntax == JPEG_EXTENDED_12BIT:
            # 12-bit unsigned samples (a 12-bit scanner's -1024..3071 HU)
            dicom_opts = replace(dicom_opts, storage="uint16", bits_stored=12)
        files = write_ct_series(volume, folder, dicom_opts)
        del volume
        if options.scouts:
            files = [*files, write_scout(folder, files[0])]
        all_files.append(tuple(files))
        entry: dict[str, ManifestValue] = {}
        if options.layout == "folders":
            entry["path"] = scan.name
        elif options.flat_key == "series_uid":
            entry["series_uid"] = series_uid
        else:
            entry["series_number"] = series_number
        entry.update(scan.manifest)
        entries.append(entry)
        g = scan.geometry
        needles = [_needle_truth(nd) for nd in scan.needles]
        record: dict[str, object] = {
            "name": scan.name,
            **({"path": scan.name} if options.layout == "folders" else {}),
            "series_uid": series_uid,
            "series_number": series_number,
            **scan.truth,
            **(needles[0] if len(needles) == 1 else {}),
            "needles": needles,
            "geometry": {
                **asdict(g),
                "slice_positions_mm": [float(v) for v in g.slice_origins_mm @ g.normal],
            },
        }
        truth_scans.append(record)

    manifest = root / "study.toml"
    manifest.write_text(
        manifest_text(plan.kind, entries, plan.description, plan.manifest_top), encoding="utf-8"
    )
    truth = {
        "kind": plan.kind,
        **plan.truth,
        "needlect_version": __version__,
        "study_uid": study_uid,
        "frame_of_reference_uid": frame_uid,
        "write": {
            "layout": options.layout,
            "flat_key": options.flat_key if options.layout == "flat" else None,
            "scouts": options.scouts,
            "transfer_syntax": options.transfer_syntax,
            "seed": seed,
            "render": asdict(options.render),
        },
        "clutter": {
            "shapes": [{"type": type(s).__name__, **asdict(s)} for s in plan.clutter.shapes],
            "specks": [asdict(s) for s in plan.clutter.specks],
            "background_hu": plan.clutter.background_hu,
        },
        "scans": truth_scans,
    }
    truth_path = root / "truth.json"
    truth_path.write_text(json.dumps(truth, indent=2) + "\n", encoding="utf-8")
    return WrittenStudy(root, manifest, truth_path, tuple(all_files))
