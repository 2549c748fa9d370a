"""Rotations of the robot's mount (pure): its angles in the doctor frame, small rotation
vectors, the symmetric shear of axes that are not square, and the angle between two rotations.

``doctor_from_world = Rz(θ_r) · Ry(tilt_y) · Rx(tilt_x)`` with Σ_D's axes (X_D along the table
towards the head, Y_D to the patient's right, Z_D up); at zero tilts it is eq. 19's ``Rz(θ_r)``
(:func:`needlect.frames.doctor_from_world`).  See docs/mount.md.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from needlect import frames

FloatArray = NDArray[np.float64]


def rot_x(angle_rad: float) -> FloatArray:
    """Active rotation about +x by ``angle_rad``."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(angle_rad: float) -> FloatArray:
    """Active rotation about +y by ``angle_rad``."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def doctor_from_world_mount(theta_r_rad: float, tilt_x_rad: float, tilt_y_rad: float) -> FloatArray:
    """``Rz(θ_r) · Ry(tilt_y) · Rx(tilt_x)``: robot world to doctor frame."""
    return frames.rot_z(theta_r_rad) @ rot_y(tilt_y_rad) @ rot_x(tilt_x_rad)


def ct_from_world_mount(theta_r_rad: float, tilt_x_rad: float, tilt_y_rad: float) -> FloatArray:
    """Robot world to CT (LPS) for a tilted mount: ``ct_from_doctor · doctor_from_world``."""
    return frames.ct_from_doctor() @ doctor_from_world_mount(theta_r_rad, tilt_x_rad, tilt_y_rad)


def mount_angles(doctor_from_world: ArrayLike) -> tuple[float, float, float]:
    """``(θ_r, tilt_x, tilt_y)`` in radians of ``Rz(θ_r)·Ry(tilt_y)·Rx(tilt_x)``.

    The inverse of :func:`doctor_from_world_mount` for ``|tilt_y| < 90°``.
    """
    m = np.asarray(doctor_from_world, dtype=np.float64)
    theta = math.atan2(m[1, 0], m[0, 0])
    tilt_y = -math.asin(max(-1.0, min(1.0, float(m[2, 0]))))
    tilt_x = math.atan2(m[2, 1], m[2, 2])
    return theta, tilt_x, tilt_y


def rotvec_matrix(omega: ArrayLike) -> FloatArray:
    """``exp([ω]×)`` (Rodrigues)."""
    w = np.asarray(omega, dtype=np.float64).reshape(3)
    angle = float(np.linalg.norm(w))
    if angle < 1e-15:
        return np.eye(3)
    k = w / angle
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * kx + (1.0 - math.cos(angle)) * (kx @ kx)


def shear_matrix(pairs: Sequence[tuple[int, int]], gamma_rad: ArrayLike) -> FloatArray:
    """The robot's unit axes (columns, in a square frame) where each axis pair ``(j, k)`` in
    ``pairs`` leans together by half of its ``gamma`` each, so that the angle between them is
    ``90° + gamma``: a symmetric shear, whose nearest rotation is the identity."""
    g = np.asarray(gamma_rad, dtype=np.float64).reshape(-1)
    a = np.eye(3)
    for (j, k), gamma in zip(pairs, g, strict=True):
        a[k, j] -= math.sin(gamma / 2.0)
        a[j, k] -= math.sin(gamma / 2.0)
    return np.asarray(a / np.linalg.norm(a, axis=0), dtype=np.float64)


def rotation_error_deg(estimated: ArrayLike, truth: ArrayLike) -> float:
    """The angle (deg) of the rotation taking ``estimated`` to ``truth`` (both 3x3)."""
    rel = np.asarray(truth, dtype=np.float64) @ np.asarray(estimated, dtype=np.float64).T
    cos = (float(np.trace(rel)) - 1.0) / 2.0
    axis = np.array([rel[2, 1] - rel[1, 2], rel[0, 2] - rel[2, 0], rel[1, 0] - rel[0, 1]])
    return math.degrees(math.atan2(0.5 * float(np.linalg.norm(axis)), cos))
