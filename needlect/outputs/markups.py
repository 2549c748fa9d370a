"""A study's needles as a 3D Slicer markups file (``calibration.mrk.json``,
``verification.mrk.json``; see docs/slicer.md).

:func:`markups_document` turns a result into the JSON document Slicer reads (its markups schema
v1.0.3, which ``tests/data/slicer/`` holds and the tests validate against): per measured scan a
Line markup from the needle's root to its tip, named by the scan, with its measurements (length,
eq. 24 angle error, z, and a verification's position error), and where the study gives an ideal
direction a second Line from the tip back along it, as long as the needle.  A scan without a
measurement has no line.  Pure: nothing is read or written here.

**Frame.** The points are in the series' own DICOM patient coordinates (LPS, mm), which is
where Slicer shows the series.  For a series acquired head first supine (HFS, or without
PatientPosition) that is needlect's CT frame as it is: the points are the result's ``root_mm``
and ``tip_mm``.  A series acquired in another standard position was turned into the scanner's
frame when it was read (:func:`needlect.frames.scanner_from_patient`); its points are turned
back here, so that the lines lie on the needle in Slicer whatever the position (their values
then differ from ``root_mm`` / ``tip_mm``, x and z reversed for feet first supine).  The
measurements are the result's own (``z_ct_mm`` is in the scanner's frame).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from needlect.frames import PATIENT_POSITIONS, scanner_from_patient
from needlect.results import (
    AnyResult,
    CalibrationResult,
    MountCalibrationResult,
    ScanResult,
    scan_id,
)

#: what Slicer writes as ``@schema`` and reads back: its reader accepts any ``@schema`` that ends
#: in ``markups-schema-v1.M.P.json`` (vtkMRMLMarkupsJsonStorageNode), which the ``$id`` inside the
#: schema file (``.../markups-v1.0.3-schema.json#``) does not
SCHEMA_URL = (
    "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/"
    "Resources/Schema/markups-schema-v1.0.3.json#"
)

#: the needle's line (yellow) and the ideal direction's (green, fainter)
NEEDLE_COLOR = (1.0, 0.85, 0.0)
IDEAL_COLOR = (0.2, 0.9, 0.3)


def markups_name(name: str) -> str:
    """The markups file of a study kind's result ``NAME.json``: ``NAME.mrk.json``."""
    return f"{name}.mrk.json"


def patient_from_scanner(s: ScanResult) -> np.ndarray:
    """The rotation from needlect's CT frame back to the series' patient LPS (identity for HFS,
    no PatientPosition, or a code needlect did not turn)."""
    position = getattr(s.series, "patient_position", None)
    if position in PATIENT_POSITIONS and position != "HFS":
        return scanner_from_patient(position).T
    return np.eye(3)


def _point(label: str, position: np.ndarray, description: str) -> dict[str, Any]:
    return {
        "id": label,
        "label": label,
        "description": description,
        "position": [float(v) for v in position],
        "selected": True,
        "locked": True,
        "visibility": True,
        "positionStatus": "defined",
    }


def _measurement(name: str, value: float, units: str, description: str) -> dict[str, Any]:
    return {
        "name": name,
        "enabled": True,
        "value": float(value),
        "units": units,
        "description": description,
        "printFormat": "%-#4.4g%s",
    }


def _line(
    name: str,
    ends: Sequence[tuple[str, np.ndarray, str]],
    measurements: list[dict[str, Any]],
    color: tuple[float, float, float],
    opacity: float,
) -> dict[str, Any]:
    return {
        "type": "Line",
        "name": name,
        "coordinateSystem": "LPS",
        "coordinateUnits": "mm",
        "locked": True,
        "fixedNumberOfControlPoints": True,
        "labelFormat": "%N-%d",
        "lastUsedControlPointNumber": len(ends),
        "controlPoints": [_point(*end) for end in ends],
        "measurements": measurements,
        "display": {
            "visibility": True,
            "opacity": opacity,
            "color": list(color),
            "selectedColor": list(color),
            "propertiesLabelVisibility": True,
            "pointLabelsVisibility": False,
        },
    }


def scan_markups(
    s: ScanResult, position_error_mm: float | None = None, kind: str = ""
) -> list[dict[str, Any]]:
    """The markups of one scan: none without a measurement; else its needle's line and, where
    it has an ideal direction, the ideal line (see the module docstring)."""
    m = s.measurement
    if m is None:
        return []
    turn = patient_from_scanner(s)
    root = np.asarray(m.root_mm, dtype=np.float64)
    tip = np.asarray(m.tip_mm, dtype=np.float64)
    sid = scan_id(s.scan)
    number = getattr(s.series, "series_number", None)
    where = " ".join(
        p
        for p in (
            f"scan {sid}",
            f"({s.scan.path})" if s.scan.path and s.scan.path not in sid else "",
            f"of the {kind}" if kind else "",
            f"series {number}" if number is not None else "",
        )
        if p
    )
    measurements = [
        _measurement("length", m.length_mm, "mm", "the needle's length, |tip - root|"),
    ]
    if s.angle_error_deg is not None:
        measurements.append(
            _measurement(
                "angle error",
                s.angle_error_deg,
                "deg",
                "eq. 24: the angle between the measured and the ideal direction",
            )
        )
    measurements.append(
        _measurement("z_ct", m.z_ct_mm, "mm", "the needle's z (z_ct_mm, the scanner's frame)")
    )
    if position_error_mm is not None:
        measurements.append(
            _measurement(
                "position error",
                position_error_mm,
                "mm",
                "eq. 25: |measured - commanded| tip position (position_error_mm)",
            )
        )
    lines = [
        _line(
            f"needle {sid}",
            [
                ("root", turn @ root, f"the needle's root, {where}"),
                ("tip", turn @ tip, f"the needle's tip, {where}"),
            ],
            measurements,
            NEEDLE_COLOR,
            1.0,
        )
    ]
    if s.ideal_direction is not None:
        ideal = np.asarray(s.ideal_direction, dtype=np.float64)
        ideal = ideal / np.linalg.norm(ideal)
        start = tip - float(np.linalg.norm(tip - root)) * ideal
        lines.append(
            _line(
                f"ideal {sid}",
                [
                    ("ideal", turn @ start, f"the ideal direction back from the tip, {where}"),
                    ("tip", turn @ tip, f"the needle's tip, {where}"),
                ],
                [],
                IDEAL_COLOR,
                0.6,
            )
        )
    return lines


def markups_document(result: AnyResult) -> dict[str, Any]:
    """The Slicer markups document of a calibration or a verification (one per study)."""
    markups: list[dict[str, Any]] = []
    if isinstance(result, CalibrationResult | MountCalibrationResult):
        kind = "calibration" if isinstance(result, CalibrationResult) else "mount calibration"
        for s in result.scans:
            markups.extend(scan_markups(s, kind=kind))
    else:
        for s, sv in zip(result.scans, result.scan_verifications(), strict=True):
            error = sv.position_error_mm if sv is not None else None
            markups.extend(scan_markups(s, error, kind=result.study.kind))
    return {"@schema": SCHEMA_URL, "markups": markups}
