"""The three frames of needlect and the rotations between them.

* **CT / patient frame** (``ct``): DICOM patient coordinates, LPS millimetres (+x_CT to the
  patient's left, +y_CT posterior, +z_CT superior).  For a supine patient +y_CT points *down*.
* **Doctor frame** Σ_D (``doctor``): X_D = +z_CT (along the table, towards the head),
  Y_D = -x_CT (towards the patient's right), Z_D = -y_CT (up for a supine patient).  This is the
  paper's Figs. 8-9 (X_D ∥ Z_CT, Y_D opposite to X_CT), completed to a right-handed frame.
* **Robot world frame** Σ_W (``world``): the robot's base frame Σ_0 of Table I.  It differs from
  Σ_D by the installation angle θ_r about the common vertical axis, ``p_D = Rz(θ_r) · p_W``
  (eq. 19: ``W_T_D = Rz(θ_r)^-1``).

The rotations are plain 3x3 orthonormal matrices named by the frames they map
(``doctor_from_ct`` takes CT vectors to doctor vectors).  Σ_D and Σ_W share their origin (eq. 20
is a pure rotation); the origin of Σ_D inside the CT is whatever the caller says it is (see
:func:`points_to_frame`).

Needle direction angles (the *physical* convention, see docs/frames.md):

* the needle direction is the unit vector from root to tip;
* φ_A tilts the needle within the CT plane, towards +x_CT for φ_A > 0;
* φ_B is the gantry tilt of that plane, tilting the needle towards +z_CT for φ_B > 0;
* φ_A = φ_B = 0 is the vertical needle pointing down into a supine patient: +y_CT, i.e. -Z_D.

In CT coordinates ``n_CT = [sin φ_A, cos φ_A cos φ_B, cos φ_A sin φ_B]``; in the doctor frame
``n_D = [cos φ_A sin φ_B, -sin φ_A, -cos φ_A cos φ_B]``.  The world frame uses the doctor-frame
formula on its own axes (at θ_r = 0 the two frames coincide).  The robot's own eq. 3 angles are a
different parametrisation of the same vector (see :mod:`needlect.robot`).
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from needlect.errors import InvalidInputError

FloatArray = NDArray[np.float64]
Frame = Literal["ct", "doctor", "world"]

_DOCTOR_FROM_CT = np.array(
    [
        [0.0, 0.0, 1.0],  # X_D = +z_CT
        [-1.0, 0.0, 0.0],  # Y_D = -x_CT
        [0.0, -1.0, 0.0],  # Z_D = -y_CT
    ]
)

#: Below this ``cos`` of the angle from the downward vertical, φ_A/φ_B are undefined.
_MIN_DOWNWARD = 1e-9


def rot_z(angle_rad: float) -> FloatArray:
    """Active rotation about +z by ``angle_rad`` (right-handed): ``Rz(θ)`` of eq. 19."""
    c, s = float(np.cos(angle_rad)), float(np.sin(angle_rad))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def doctor_from_ct() -> FloatArray:
    """Rotation taking CT (LPS) vectors to doctor-frame vectors (a fresh, writable copy)."""
    return _DOCTOR_FROM_CT.copy()


def ct_from_doctor() -> FloatArray:
    """Rotation taking doctor-frame vectors to CT (LPS) vectors."""
    return _DOCTOR_FROM_CT.T.copy()


def doctor_from_world(theta_r_rad: float) -> FloatArray:
    """Rotation taking robot-world vectors to doctor-frame vectors: ``Rz(θ_r)`` (eq. 19)."""
    return rot_z(theta_r_rad)


def world_from_doctor(theta_r_rad: float) -> FloatArray:
    """Rotation taking doctor-frame vectors to robot-world vectors: ``Rz(-θ_r)`` (eqs. 19-21)."""
    return rot_z(-theta_r_rad)


def ct_from_world(theta_r_rad: float) -> FloatArray:
    """Rotation taking robot-world vectors to CT vectors: ``ct_from_doctor @ doctor_from_world``."""
    return ct_from_doctor() @ doctor_from_world(theta_r_rad)


def world_from_ct(theta_r_rad: float) -> FloatArray:
    """Rotation taking CT vectors to robot-world vectors."""
    return world_from_doctor(theta_r_rad) @ doctor_from_ct()


def _as_xyz(values: ArrayLike, name: str) -> FloatArray:
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim == 0 or arr.shape[-1] != 3:
        raise InvalidInputError(f"{name}: expected 3-vectors (shape (..., 3)), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{name}: contains non-finite values")
    return arr


def rotate_vectors(rotation: ArrayLike, vectors: ArrayLike) -> FloatArray:
    """Apply a 3x3 rotation to ``(..., 3)`` vectors (directions or displacements).

    The input is not modified; the result is a new array of the same shape.
    """
    r = np.asarray(rotation, dtype=np.float64)
    if r.shape != (3, 3):
        raise InvalidInputError(f"rotation: expected a 3x3 matrix, got {r.shape}")
    v = _as_xyz(vectors, "vectors")
    return np.asarray(v @ r.T, dtype=np.float64)


def points_to_frame(
    rotation: ArrayLike,
    points: ArrayLike,
    *,
    source_origin_in_target_mm: ArrayLike = (0.0, 0.0, 0.0),
) -> FloatArray:
    """Map ``(..., 3)`` points into another frame: ``p_target = origin + R · p_source``.

    Parameters
    ----------
    rotation:
        3x3 rotation ``target_from_source``.
    points:
        points in the source frame (mm).
    source_origin_in_target_mm:
        where the source frame's origin lies in the target frame (mm).  Zero for Σ_D <-> Σ_W
        (shared origin); for doctor -> CT it is the doctor origin in LPS mm.
    """
    origin = _as_xyz(source_origin_in_target_mm, "source_origin_in_target_mm").reshape(3)
    return rotate_vectors(rotation, points) + origin


def points_from_frame(
    rotation: ArrayLike,
    points: ArrayLike,
    *,
    source_origin_in_target_mm: ArrayLike = (0.0, 0.0, 0.0),
) -> FloatArray:
    """Inverse of :func:`points_to_frame`: ``p_source = R^T · (p_target - origin)``."""
    origin = _as_xyz(source_origin_in_target_mm, "source_origin_in_target_mm").reshape(3)
    r = np.asarray(rotation, dtype=np.float64)
    return rotate_vectors(r.T, _as_xyz(points, "points") - origin)


def direction_from_angles(
    phi_a_rad: float, phi_b_rad: float, frame: Frame = "doctor"
) -> FloatArray:
    """Unit needle direction (root -> tip) for the physical angles φ_A, φ_B, in ``frame``.

    ``frame`` is ``"doctor"`` or ``"world"`` (``[cos φ_A sin φ_B, -sin φ_A, -cos φ_A cos φ_B]``)
    or ``"ct"`` (``[sin φ_A, cos φ_A cos φ_B, cos φ_A sin φ_B]``, the same vector in LPS when the
    world frame is the doctor frame).
    """
    if not (math.isfinite(phi_a_rad) and math.isfinite(phi_b_rad)):
        raise InvalidInputError(f"needle angles must be finite, got ({phi_a_rad}, {phi_b_rad})")
    sa, ca = float(np.sin(phi_a_rad)), float(np.cos(phi_a_rad))
    sb, cb = float(np.sin(phi_b_rad)), float(np.cos(phi_b_rad))
    if frame in ("doctor", "world"):
        return np.array([ca * sb, -sa, -ca * cb])
    if frame == "ct":
        return np.array([sa, ca * cb, ca * sb])
    raise InvalidInputError(f"frame: expected 'ct', 'doctor' or 'world', got {frame!r}")


def angles_from_direction(direction: ArrayLike, frame: Frame = "doctor") -> tuple[float, float]:
    """Physical angles ``(φ_A, φ_B)`` in radians of a needle direction given in ``frame``.

    The inverse of :func:`direction_from_angles` (the vector need not be unit length):
    ``φ_A = asin(-n_Y)`` and ``φ_B = atan2(n_X, -n_Z)`` in the doctor/world frame, so
    ``φ_A ∈ [-90°, 90°]`` and ``φ_B ∈ (-90°, 90°)``.

    Raises
    ------
    InvalidInputError
        for a zero or non-finite vector, or one that does not point downwards (root -> tip)
        for a supine patient, where the angles are undefined.
    """
    v = _as_xyz(direction, "direction").reshape(3)
    norm = float(np.linalg.norm(v))
    if norm == 0.0:
        raise InvalidInputError("direction: zero-length vector has no angles")
    v = v / norm
    if frame == "ct":
        v = _DOCTOR_FROM_CT @ v
    elif frame not in ("doctor", "world"):
        raise InvalidInputError(f"frame: expected 'ct', 'doctor' or 'world', got {frame!r}")
    down = -float(v[2])
    if down <= _MIN_DOWNWARD:
        raise InvalidInputError(
            f"direction {v.round(6).tolist()} ({frame} frame) does not point downwards "
            "(root -> tip into a supine patient); φ_A/φ_B are undefined"
        )
    phi_a = float(np.arcsin(np.clip(-v[1], -1.0, 1.0)))
    phi_b = float(np.arctan2(v[0], down))
    return phi_a, phi_b


def is_rotation(matrix: ArrayLike, atol: float = 1e-9) -> bool:
    """True when ``matrix`` is a proper 3x3 rotation (orthonormal, determinant +1)."""
    m = np.asarray(matrix, dtype=np.float64)
    if m.shape != (3, 3):
        return False
    return bool(
        np.allclose(m @ m.T, np.eye(3), atol=atol) and abs(float(np.linalg.det(m)) - 1.0) < atol
    )


# --- Patient position --------------------------------------------------------------------------
#
# DICOM's patient coordinates turn with the patient.  The frames above are the paper's, fixed to
# the scanner (the robot stands on its floor): they are the LPS axes of a patient lying head
# first and supine (PatientPosition "HFS"): +x across the table, +y down, +z into the gantry.  A
# series acquired in another position is turned into those axes when it is read (the scanner
# made its LPS from the position entered on its console, so the same code turns it back,
# whatever the patient's real position); see docs/frames.md.

#: The eight standard PatientPosition codes (DICOM PS3.3 C.7.3.1.1.2): head/feet first into the
#: gantry, and supine (face up), prone (face down) or decubitus right/left (that side down).
PATIENT_POSITIONS: dict[str, str] = {
    "HFS": "head first, supine",
    "HFP": "head first, prone",
    "FFS": "feet first, supine",
    "FFP": "feet first, prone",
    "HFDR": "head first, lying on the right side",
    "HFDL": "head first, lying on the left side",
    "FFDR": "feet first, lying on the right side",
    "FFDL": "feet first, lying on the left side",
}


def scanner_from_patient(patient_position: str) -> FloatArray:
    """The rotation from a patient's LPS axes to the scanner's (the LPS axes of an HFS patient:
    +x across the table, +y down, +z into the gantry), for a standard PatientPosition code.

    Its columns are the patient's left, posterior and head directions in scanner axes: head
    first puts the head along +z, feet first along -z; supine puts the posterior down (+y),
    prone up; decubitus right puts the patient's right side down (left up, -y), decubitus left
    the left side down; the third axis follows from LPS being right-handed (L × P = H).
    """
    code = patient_position.strip().upper()
    if code not in PATIENT_POSITIONS:
        raise ValueError(f"unknown PatientPosition {patient_position!r}")
    head = np.array([0.0, 0.0, 1.0 if code.startswith("HF") else -1.0])
    lying = code[2:]
    down = np.array([0.0, 1.0, 0.0])
    if lying in ("S", "P"):
        posterior = down if lying == "S" else -down
        left = np.cross(posterior, head)  # L = P × H
    else:
        left = -down if lying == "DR" else down
        posterior = np.cross(head, left)  # P = H × L
    return np.stack([left, posterior, head], axis=1)


def patient_position_note(patient_position: str) -> str | None:
    """What reading a series of this PatientPosition does to its coordinates, or None for HFS.

    A standard code other than HFS: the series' coordinates are turned into the scanner's
    frame (:func:`scanner_from_patient`), and the note says how, in terms of the patient's LPS
    that the console shows.  Any other code cannot be turned and is warned of.
    """
    code = patient_position.strip().upper()
    if code == "HFS":
        return None
    if code not in PATIENT_POSITIONS:
        return (
            f"the series gives PatientPosition {patient_position!r}, not one of the standard "
            f"{', '.join(PATIENT_POSITIONS)}: its coordinates are the patient's LPS as they are, "
            "but needlect's frames are the scanner's (the LPS of a head first supine patient), "
            "so θ_r, the vertical and the doctor frame may be turned against the robot's"
        )
    m = scanner_from_patient(code)
    names = []
    for axis in range(3):
        k = int(np.argmax(np.abs(m[axis])))
        names.append(("-" if m[axis, k] < 0 else "") + "xyz"[k] + "_LPS")
    return (
        f"the series was acquired {PATIENT_POSITIONS[code]} (PatientPosition {code}): its "
        "coordinates are turned from the patient's LPS into the scanner's frame, the frame of "
        "the paper's head first supine set-up in which θ_r, the vertical and the doctor frame "
        f"are defined (x = {names[0]}, y = {names[1]}, z = {names[2]}), so tip_mm and the other "
        "coordinates differ from the console's (see docs/frames.md)"
    )
