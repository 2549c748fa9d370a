"""A study's needles as a DICOM Comprehensive 3D SR (``calibration.sr.dcm``,
``verification.sr.dcm``; ``--sr``, see docs/pacs.md), written with highdicom.

The document is a TID 1500 measurement report.  Per measured scan it holds two planar ROI
groups (TID 1410): the needle's axis as a 3D POLYLINE from its root to its tip, with the
measured length (mm), the eq. 24 angle error (deg, where the study gives an ideal direction),
the needle's z (``z_ct_mm``, mm) and for a verification the eq. 25 position error (mm) as
numeric measurements; and its tip as a 3D POINT.  The measurements reference the source images
the needle was measured in (the scan's ``needle_slices``) by SOP Class and SOP Instance UID.  A
scan without a measurement has no group.  A calibration's θ_r is a study-level measurement
(TID 1501).

**Codes** (:data:`MEASUREMENTS`).  Every measurement is named by a standard concept where one
exists, SNOMED CT's *Length* and *Angle*, DICOM's *Distance*, in UCUM units, and where what it
measures needs saying beyond that (the angle is to the ideal direction, the distance to the
commanded tip, the angle is θ_r) by a *Measurement Method* (TID 300) from needlect's private
coding scheme :data:`SCHEME`; the needle's z in the scanner's frame has no standard concept
and is that scheme's own.  The scheme is declared in the CodingSchemeIdentificationSequence.

**Frame.** The coordinates are in the series' FrameOfReferenceUID and its own patient
coordinates (LPS, mm): for a series not acquired head first supine they are turned back from
needlect's scanner frame, as the Slicer markups are (:func:`needlect.outputs.markups.
patient_from_scanner`).  DICOM stores them as 32-bit floats (SCOORD3D GraphicData is FL): within
a few µm of ``root_mm`` / ``tip_mm``; the numeric measurements (DS) keep their digits.

**No patient data is invented.** The Patient, General Study and Patient Study modules are
copied from the header of the first file of the first measured scan's series (of the first
scan with a series when none was measured): every attribute of :data:`COPIED_KEYWORDS` it
holds, as it holds it (a de-identified source's PatientIdentityRemoved too).  Of
:data:`PATIENT_STUDY_KEYWORDS` (type 2 in an SR) one it lacks is present and empty; nothing
else is added.  The series and SOP instance UIDs are new.

highdicom is an optional dependency (``pip install 'needlect[sr]'``): :func:`require_highdicom`
says so before anything is measured.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from needlect import __version__
from needlect.errors import InvalidInputError
from needlect.outputs.markups import patient_from_scanner
from needlect.results import (
    AnyResult,
    CalibrationResult,
    MountCalibrationResult,
    ScanResult,
    VerificationResult,
    scan_id,
)

if TYPE_CHECKING:
    from pydicom.dataset import Dataset

#: what ``--sr`` needs, and how to get it
INSTALL_HINT = "--sr needs highdicom: pip install 'needlect[sr]' (or pip install highdicom)"

#: the patient and study attributes the SR copies from its source series (PS3.3 C.7.1.1, C.7.2.1)
PATIENT_STUDY_KEYWORDS = (
    "PatientName",
    "PatientID",
    "PatientBirthDate",
    "PatientSex",
    "StudyInstanceUID",
    "StudyDate",
    "StudyTime",
    "AccessionNumber",
    "ReferringPhysicianName",
    "StudyID",
)

#: the Patient (PS3.3 C.7.1.1), General Study (C.7.2.1) and Patient Study (C.7.2.2) modules'
#: attributes, copied from the source when it holds them
COPIED_KEYWORDS = (
    # Patient
    *[
        "PatientName",
        "PatientID",
        "IssuerOfPatientID",
        "IssuerOfPatientIDQualifiersSequence",
        "TypeOfPatientID",
        "PatientBirthDate",
        "PatientBirthTime",
        "PatientBirthDateInAlternativeCalendar",
        "PatientDeathDateInAlternativeCalendar",
        "PatientAlternativeCalendar",
        "PatientSex",
        "QualityControlSubject",
        "ReferencedPatientPhotoSequence",
        "ReferencedPatientSequence",
        "OtherPatientIDsSequence",
        "OtherPatientNames",
        "EthnicGroup",
        "EthnicGroupCodeSequence",
        "PatientComments",
        "PatientSpeciesDescription",
        "PatientSpeciesCodeSequence",
        "PatientBreedDescription",
        "PatientBreedCodeSequence",
        "BreedRegistrationSequence",
        "StrainDescription",
        "StrainNomenclature",
        "StrainCodeSequence",
        "StrainAdditionalInformation",
        "StrainStockSequence",
        "GeneticModificationsSequence",
        "ResponsiblePerson",
        "ResponsiblePersonRole",
        "ResponsibleOrganization",
        "PatientIdentityRemoved",
        "DeidentificationMethod",
        "DeidentificationMethodCodeSequence",
        "SourcePatientGroupIdentificationSequence",
        "GroupOfPatientsIdentificationSequence",
    ],
    # General Study
    *[
        "StudyInstanceUID",
        "StudyDate",
        "StudyTime",
        "ReferringPhysicianName",
        "ReferringPhysicianIdentificationSequence",
        "ConsultingPhysicianName",
        "ConsultingPhysicianIdentificationSequence",
        "StudyID",
        "AccessionNumber",
        "IssuerOfAccessionNumberSequence",
        "StudyDescription",
        "PhysiciansOfRecord",
        "PhysiciansOfRecordIdentificationSequence",
        "NameOfPhysiciansReadingStudy",
        "PhysiciansReadingStudyIdentificationSequence",
        "RequestingServiceCodeSequence",
        "ReferencedStudySequence",
        "ProcedureCodeSequence",
        "ReasonForPerformedProcedureCodeSequence",
    ],
    # Patient Study
    *[
        "AdmittingDiagnosesDescription",
        "AdmittingDiagnosesCodeSequence",
        "PatientAge",
        "PatientSize",
        "PatientWeight",
        "PatientBodyMassIndex",
        "MeasuredAPDimension",
        "MeasuredLateralDimension",
        "PatientSizeCodeSequence",
        "MedicalAlerts",
        "Allergies",
        "SmokingStatus",
        "PregnancyStatus",
        "LastMenstrualDate",
        "PatientState",
        "AdmissionID",
        "IssuerOfAdmissionIDSequence",
        "ServiceEpisodeID",
        "ServiceEpisodeDescription",
        "IssuerOfServiceEpisodeIDSequence",
        "PatientSexNeutered",
        "Occupation",
        "AdditionalPatientHistory",
        "ReasonForVisit",
        "ReasonForVisitCodeSequence",
    ],
)

#: needlect's private coding scheme (a "99" designator, PS3.16 8.2), declared in the SR
SCHEME = "99NEEDLECT"
SCHEME_NAME = "needlect measurement concepts"
SCHEME_ORGANIZATION = "needlect developers"
#: the standard codes the measurements use: (scheme, value) -> meaning (PS3.16)
STANDARD_CODES = {
    ("SCT", "410668003"): "Length",
    ("SCT", "1483009"): "Angle",
    ("DCM", "121206"): "Distance",
}
#: needlect's own codes: value -> meaning (CodeMeaning: at most 64 characters)
PRIVATE_CODES = {
    "ANGLE-TO-IDEAL": "Angle of measured to ideal needle direction (eq. 24)",
    "TIP-TO-COMMANDED": "Distance of measured to commanded needle tip (eq. 25)",
    "Z-CT": "Needle z in the CT scanner frame",
    "THETA-R": "Robot installation offset theta_r (offset sweep fit)",
}
#: each measurement by needlect's key: (concept name, measurement method or None, unit), as
#: (scheme, value) pairs (UCUM units)
MEASUREMENTS = {
    "length": (("SCT", "410668003"), None, "mm"),
    "angle_error": (("SCT", "1483009"), (SCHEME, "ANGLE-TO-IDEAL"), "deg"),
    "z_ct": ((SCHEME, "Z-CT"), None, "mm"),
    "position_error": (("DCM", "121206"), (SCHEME, "TIP-TO-COMMANDED"), "mm"),
    "theta_r": (("SCT", "1483009"), (SCHEME, "THETA-R"), "deg"),
}
#: the SR's series number (a series of its own in the study)
SR_SERIES_NUMBER = 9900


def sr_name(name: str) -> str:
    """The SR of a study kind's result ``NAME.json``: ``NAME.sr.dcm``."""
    return f"{name}.sr.dcm"


def require_highdicom() -> None:
    """:class:`InvalidInputError` (exit 2) with the install hint when highdicom is missing."""
    try:
        import highdicom  # noqa: F401
    except ImportError:
        raise InvalidInputError(INSTALL_HINT) from None


def _code(scheme: str, value: str) -> Any:
    from highdicom.sr import CodedConcept

    meaning = PRIVATE_CODES[value] if scheme == SCHEME else STANDARD_CODES[(scheme, value)]
    return CodedConcept(value=value, scheme_designator=scheme, meaning=meaning)


def _unit(ucum: str) -> Any:
    from pydicom.sr.codedict import codes

    return {"mm": codes.UCUM.Millimeter, "deg": codes.UCUM.Degree}[ucum]


def concepts() -> dict[str, tuple[Any, Any, Any]]:
    """Each measurement's concept name, method (None: none) and unit (by needlect's key)."""
    return {
        key: (_code(*name), None if method is None else _code(*method), _unit(unit))
        for key, (name, method, unit) in MEASUREMENTS.items()
    }


def coding_schemes() -> list[Any]:
    """The CodingSchemeIdentificationSequence's item declaring :data:`SCHEME`."""
    from highdicom.coding_schemes import CodingSchemeIdentificationItem

    return [
        CodingSchemeIdentificationItem(
            designator=SCHEME, name=SCHEME_NAME, responsible_organization=SCHEME_ORGANIZATION
        )
    ]


@dataclass(frozen=True)
class SourceImage:
    """One source image as the SR references it (a frame of it for a multi-frame file)."""

    file: str
    sop_class_uid: str
    sop_instance_uid: str
    frame_number: int | None  # 1-based, DICOM's, for a multi-frame file


def _header(path: str) -> Dataset:
    import pydicom

    try:
        return pydicom.dcmread(path, stop_before_pixels=True)
    except (OSError, pydicom.errors.InvalidDicomError) as exc:
        raise InvalidInputError(f"{path}: cannot be read again for the SR: {exc}") from None


def _sop_class(ds: Dataset) -> str:
    meta = getattr(ds, "file_meta", None)
    return str(ds.get("SOPClassUID", "") or getattr(meta, "MediaStorageSOPClassUID", "") or "")


def scan_sources(s: ScanResult, headers: dict[str, Dataset]) -> list[SourceImage]:
    """The images the scan's needle was measured in (its ``needle_slices``), read from their
    files' headers (``headers`` caches them by file)."""
    series, m = s.series, s.measurement
    if series is None or m is None:
        return []
    out: list[SourceImage] = []
    for i in sorted(set(m.needle_slices)):
        if not 0 <= i < len(series.files):
            continue
        file, frame = series.files[i], series.frames[i]
        ds = headers.get(file)
        if ds is None:
            ds = headers[file] = _header(file)
        out.append(
            SourceImage(
                file,
                _sop_class(ds),
                str(ds.SOPInstanceUID),
                None if frame is None else frame + 1,
            )
        )
    return out


def _referenced(sources: Sequence[SourceImage]) -> list[Any]:
    from highdicom.sr import SourceImageForMeasurement

    by_uid: dict[tuple[str, str], list[int]] = {}
    for src in sources:
        frames = by_uid.setdefault((src.sop_class_uid, src.sop_instance_uid), [])
        if src.frame_number is not None:
            frames.append(src.frame_number)
    return [
        SourceImageForMeasurement(cls, uid, frames or None) for (cls, uid), frames in by_uid.items()
    ]


def _measurement(key: str, value: float, sources: Sequence[SourceImage]) -> Any:
    from highdicom.sr import Measurement

    name, method, unit = concepts()[key]
    return Measurement(
        name=name,
        value=float(value),
        unit=unit,
        method=method,
        referenced_images=_referenced(sources) or None,
    )


def scan_groups(
    s: ScanResult,
    sources: Sequence[SourceImage],
    position_error_mm: float | None = None,
    algorithm: Any = None,
) -> list[Any]:
    """The needle's two planar ROI groups (axis and tip) of one scan; none without a
    measurement or a frame of reference (see the module docstring)."""
    from highdicom.sr import (
        GraphicTypeValues3D,
        ImageRegion3D,
        PlanarROIMeasurementsAndQualitativeEvaluations,
        TrackingIdentifier,
    )
    from highdicom.uid import UID
    from pydicom.sr.codedict import codes

    m = s.measurement
    frame_uid = getattr(s.series, "frame_of_reference_uid", None)
    if m is None or not frame_uid:
        return []
    turn = patient_from_scanner(s)
    root = turn @ np.asarray(m.root_mm, dtype=np.float64)
    tip = turn @ np.asarray(m.tip_mm, dtype=np.float64)
    measurements = [_measurement("length", m.length_mm, sources)]
    if s.angle_error_deg is not None:
        measurements.append(_measurement("angle_error", s.angle_error_deg, sources))
    measurements.append(_measurement("z_ct", m.z_ct_mm, sources))
    if position_error_mm is not None:
        measurements.append(_measurement("position_error", position_error_mm, sources))
    sid = scan_id(s.scan)
    axis = PlanarROIMeasurementsAndQualitativeEvaluations(
        tracking_identifier=TrackingIdentifier(uid=UID(), identifier=f"needle {sid}"),
        referenced_region=ImageRegion3D(
            graphic_type=GraphicTypeValues3D.POLYLINE,
            graphic_data=np.stack([root, tip]),
            frame_of_reference_uid=frame_uid,
        ),
        finding_type=codes.SCT.NeedleDevice,
        algorithm_id=algorithm,
        measurements=measurements,
    )
    tip_group = PlanarROIMeasurementsAndQualitativeEvaluations(
        tracking_identifier=TrackingIdentifier(uid=UID(), identifier=f"needle tip {sid}"),
        referenced_region=ImageRegion3D(
            graphic_type=GraphicTypeValues3D.POINT,
            graphic_data=tip.reshape(1, 3),
            frame_of_reference_uid=frame_uid,
        ),
        finding_type=codes.SCT.NeedleDevice,
        algorithm_id=algorithm,
    )
    return [axis, tip_group]


def _patient_and_study(first_file: str, headers: dict[str, Dataset]) -> Dataset:
    """The first source file's header, with the patient and study attributes it lacks empty
    (type 2 in an SR: present, and nothing invented)."""
    ds = headers.get(first_file)
    if ds is None:
        ds = headers[first_file] = _header(first_file)
    for keyword in PATIENT_STUDY_KEYWORDS:
        if keyword not in ds:
            if keyword == "StudyInstanceUID":
                raise InvalidInputError(f"{first_file}: no StudyInstanceUID: cannot write the SR")
            setattr(ds, keyword, "")
    return ds


def _evidence(ds: Dataset) -> Dataset:
    """What highdicom records of a source instance as evidence."""
    from pydicom.dataset import Dataset as PydicomDataset

    out = PydicomDataset()
    out.SOPClassUID = _sop_class(ds)
    out.SOPInstanceUID = ds.SOPInstanceUID
    out.StudyInstanceUID = ds.StudyInstanceUID
    out.SeriesInstanceUID = ds.SeriesInstanceUID
    return out


def sr_document(result: AnyResult) -> Dataset | None:
    """The Comprehensive 3D SR of a calibration or a verification; None when no scan has a
    series (there is no source to copy the patient and study from)."""
    import highdicom
    from highdicom.sr import (
        AlgorithmIdentification,
        Comprehensive3DSR,
        DeviceObserverIdentifyingAttributes,
        MeasurementReport,
        MeasurementsAndQualitativeEvaluations,
        ObservationContext,
        ObserverContext,
        TrackingIdentifier,
    )
    from pydicom.sr.codedict import codes
    from pydicom.uid import generate_uid

    headers: dict[str, Dataset] = {}
    algorithm = AlgorithmIdentification(name="needlect", version=__version__)
    if isinstance(result, CalibrationResult | MountCalibrationResult):
        pairs: list[tuple[ScanResult, float | None]] = [(s, None) for s in result.scans]
    else:
        pairs = [
            (s, sv.position_error_mm if sv is not None else None)
            for s, sv in zip(result.scans, result.scan_verifications(), strict=True)
        ]
    groups: list[Any] = []
    sources: list[SourceImage] = []
    first_file: str | None = None
    for s, error in pairs:
        if s.series is None or not s.series.files:
            continue
        scan_src = scan_sources(s, headers)
        scan = scan_groups(s, scan_src, error, algorithm)
        if first_file is None or (scan and not groups):
            first_file = s.series.files[0]  # the first measured scan's, else the first scan's
        groups.extend(scan)
        sources.extend(scan_src)
    if first_file is None:
        return None
    theta_r_deg = (
        result.fit.theta_r_deg
        if isinstance(result, CalibrationResult) and result.fit is not None
        else result.mount.theta_r_deg
        if isinstance(result, MountCalibrationResult) and result.mount is not None
        else None
    )
    if theta_r_deg is not None:
        theta = MeasurementsAndQualitativeEvaluations(
            tracking_identifier=TrackingIdentifier(uid=highdicom.UID(), identifier="calibration"),
            algorithm_id=algorithm,
            measurements=[_measurement("theta_r", theta_r_deg, [])],
        )
        groups.append(theta)
    first = _patient_and_study(first_file, headers)
    evidence = [first, *(headers[src.file] for src in sources)]
    observer = ObserverContext(
        observer_type=codes.DCM.Device,
        observer_identifying_attributes=DeviceObserverIdentifyingAttributes(
            uid=generate_uid(entropy_srcs=["needlect"]),
            name="needlect",
            manufacturer_name="needlect developers",
            model_name="needlect",
            serial_number=__version__,
        ),
    )
    report = MeasurementReport(
        observation_context=ObservationContext(observer_device_context=observer),
        procedure_reported=codes.LN.CTUnspecifiedBodyRegion,
        imaging_measurements=groups,
    )
    kind = "verification" if isinstance(result, VerificationResult) else "calibration"
    sr = Comprehensive3DSR(
        evidence=[first, *(_evidence(ds) for ds in evidence[1:])],
        content=report[0],
        series_instance_uid=highdicom.UID(),
        series_number=SR_SERIES_NUMBER,
        sop_instance_uid=highdicom.UID(),
        instance_number=1,
        manufacturer="needlect",
        series_description=f"needlect {kind}",
        is_complete=True,
        coding_schemes=coding_schemes(),
    )
    for keyword in COPIED_KEYWORDS:  # the modules whole, beyond the attributes highdicom sets
        if keyword in first:
            sr[keyword] = copy.deepcopy(first[keyword])
    return sr


def write_sr(destination: str | Path, document: Dataset) -> Path:
    """Write the SR ``document`` to ``destination`` atomically (:mod:`needlect.outputs.write`)."""
    from needlect.outputs.write import atomic_path

    dest = Path(destination)
    with atomic_path(dest) as tmp:
        document.save_as(tmp, enforce_file_format=True)
    return dest
