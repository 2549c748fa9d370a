"""The robot's whole mount from needle scans: the rotation CT ← robot world (pure).

The offset sweep (eqs. 17-18) gives one angle, θ_r about the vertical.  A mount sweep moves the
robot's linear axes (q3 along −x_W, q2 along y_W, q1 along z_W, eq. 6) to commanded world
positions ``p_i`` with the needle's posture unchanged, so the needle moves without turning and
its tip in the CT is

    q_i = c + R · p_i + e_i,        R = ct_from_world,

where ``c`` is where the commanded origin puts the tip.  From scans along two or three axes the
rotation ``R`` is the weighted least-squares (orthogonal Procrustes) solution: started from the
SVD solution of the centred displacements (Kabsch), then refined with each displacement split
into its part across the needle (where the fitted axis places it to a few hundredths of a
millimetre) and its part along the needle (where only the tip end says where it is, to a few
tenths).  The two scatters are estimated from the residuals (each with the degrees of freedom its
rows leave), so the weights and the uncertainty come from the sweep itself.

Each moved axis' direction is also fitted freely (``q_i = c + Σ_k p_ik m_k``): the angles
between the measured axes, less 90°, are the robot's squareness.  Where the fit with each pair's
squareness free (a symmetric shear) finds a pair not square, the mount is that fit's rotation,
the nearest one to the axes.  Where every scan has one regular slice grid, the slices' sampling
bias of the scans' z is fitted too when an F test finds it.

Frames and angles (docs/mount.md, :mod:`needlect.calibrate.rotations`):
``doctor_from_world = Rz(θ_r) · Ry(tilt_y) · Rx(tilt_x)`` with Σ_D's axes (X_D along the table
towards the head, Y_D to the patient's right, Z_D up): θ_r about the vertical as in eq. 19,
``tilt_y > 0`` dips the robot's +x_W axis (towards −Z_D), ``tilt_x > 0`` raises its +y_W axis
(towards +Z_D).  At zero tilts ``ct_from_world`` is :func:`needlect.frames.ct_from_world` of
θ_r.  A rotation's error is the small rotation vector ``δω`` (doctor frame, radians) with
``doctor_from_world_true = exp([δω]×) · doctor_from_world_estimated``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from needlect import frames
from needlect.calibrate.rotations import (
    mount_angles,
    rotvec_matrix,
    shear_matrix,
)
from needlect.errors import InvalidInputError
from needlect.tdist import f_sf, t_quantile

FloatArray = NDArray[np.float64]

#: The robot's linear axes, in the order of a commanded position's components.
AXIS_NAMES: tuple[str, str, str] = ("x_w", "y_w", "z_w")
#: An axis counts as moved when its commanded values span at least this (mm).
MIN_AXIS_TRAVEL_MM = 1.0
#: Scatter floors (mm): the weights never claim more than this of a measurement.
MIN_SIGMA_ACROSS_MM = 0.002
MIN_SIGMA_ALONG_MM = 0.01
#: Starting scatters (mm) before the sweep's own residuals say better.
PRIOR_SIGMA_ACROSS_MM = 0.05
PRIOR_SIGMA_ALONG_MM = 0.5
#: The axes count as not square when a pair's angle departs from 90° by more than this many
#: of its standard errors and by more than SQUARENESS_MIN_DEG
SQUARENESS_SIGMAS = 3.0
SQUARENESS_MIN_DEG = 0.01
#: Fewest scans a mount sweep needs (3 residuals each, 6 parameters).
MIN_MOUNT_SCANS = 4
#: Samples of the rotation error's distribution behind ``rotation_ci95_deg`` (fixed seed).
ROTATION_BOUND_SAMPLES = 40_000


@dataclass(frozen=True)
class MountAxis:
    """One moved robot axis, fitted freely: its direction in CT and its scale."""

    name: str  # "x_w", "y_w" or "z_w"
    direction_ct: FloatArray  # unit, LPS
    #: angle between the free direction and the fitted rotation's image of the axis (deg)
    off_rotation_deg: float
    #: CT mm per commanded mm (1 for a robot that moves as far as it is told)
    scale: float
    scale_se: float
    travel_mm: float


@dataclass(frozen=True)
class AxisPairSquareness:
    """The angle between two measured robot axes, less 90° (deg), with its standard error."""

    axes: tuple[str, str]
    deviation_deg: float
    se_deg: float


@dataclass(frozen=True)
class MountFit:
    """The mount rotation fitted to a mount sweep.

    ``ct_from_world`` maps a displacement in robot-world mm to CT (LPS) mm.  Angles in degrees;
    intervals are two-sided 95 % Student-t intervals with ``dof`` degrees of freedom.
    """

    ct_from_world: FloatArray
    doctor_from_world: FloatArray
    theta_r_deg: float
    tilt_x_deg: float
    tilt_y_deg: float
    theta_r_se_deg: float
    tilt_x_se_deg: float
    tilt_y_se_deg: float
    theta_r_ci95_deg: tuple[float, float]
    tilt_x_ci95_deg: tuple[float, float]
    tilt_y_ci95_deg: tuple[float, float]
    #: covariance of the rotation error vector δω in the doctor frame (rad²)
    rotation_cov_doctor_rad2: FloatArray
    #: the rotation's error angle |δω| is below this with 95 % confidence (deg)
    rotation_ci95_deg: float
    #: where the commanded origin puts the tip (LPS mm)
    origin_ct_mm: FloatArray
    needle_direction_ct: FloatArray
    sigma_across_mm: float
    sigma_along_mm: float
    dof: int
    residuals_ct_mm: FloatArray  # (n, 3): observed minus fitted tip
    residual_across_mm: FloatArray  # (n,): the residual's length across the needle
    residual_along_mm: FloatArray  # (n,): its signed part along the needle (root -> tip)
    axes: tuple[MountAxis, ...]
    squareness: tuple[AxisPairSquareness, ...]
    #: the axes' squareness was fitted with the rotation (the axes are not square: the
    #: rotation is the nearest one to them), else they were taken as square
    squareness_fitted: bool = False
    #: the slices' sampling bias of the scans' z fitted with the rotation, ``Σ b_m sin(2π m φ)``
    #: (:func:`needlect.calibrate.slice_phase_correction`'s model): its ``b_m`` in mm, or empty
    #: where it was not fitted (no regular slice grid, or not significant)
    phase_harmonics_mm: tuple[float, ...] = ()

    @property
    def squareness_deg(self) -> float | None:
        """The largest |deviation from 90°| between two measured axes, or None with one pair
        of axes not measured."""
        if not self.squareness:
            return None
        return max(abs(s.deviation_deg) for s in self.squareness)


# --------------------------------------------------------------------------- the fit


def _as_rows(values: ArrayLike, n: int | None, name: str) -> FloatArray:
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3 or (n is not None and arr.shape[0] != n):
        want = f"({n}, 3)" if n is not None else "(n, 3)"
        raise InvalidInputError(f"{name}: expected shape {want}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InvalidInputError(f"{name}: contains non-finite values")
    return arr


def _kabsch(p: FloatArray, q: FloatArray) -> FloatArray:
    """The rotation R minimising Σ|(q_i − q̄) − R (p_i − p̄)|² (proper, det +1)."""
    pc = p - p.mean(axis=0)
    qc = q - q.mean(axis=0)
    u, _, vt = np.linalg.svd(qc.T @ pc)
    d = np.sign(np.linalg.det(u @ vt)) or 1.0
    return np.asarray(u @ np.diag([1.0, 1.0, d]) @ vt, dtype=np.float64)


def _needle_basis(direction: FloatArray) -> FloatArray:
    """Rows: two unit vectors across the needle, then the needle's own direction."""
    u = direction / np.linalg.norm(direction)
    helper = np.eye(3)[int(np.argmin(np.abs(u)))]
    e1 = np.cross(u, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(u, e1)
    return np.vstack([e1, e2, u])


def _moved_axes(p: FloatArray) -> tuple[list[int], list[float]]:
    travel = (p.max(axis=0) - p.min(axis=0)).tolist()
    moved = [k for k in range(3) if travel[k] >= MIN_AXIS_TRAVEL_MM]
    return moved, travel


def design_problems(positions_w_mm: ArrayLike) -> list[str]:
    """Why commanded positions cannot give a mount rotation, whatever the scans show: fewer
    than :data:`MIN_MOUNT_SCANS` scans, fewer than two robot axes moved, or axes that always
    move together.  Empty when they can."""
    p = _as_rows(positions_w_mm, None, "commanded positions")
    problems = []
    if p.shape[0] < MIN_MOUNT_SCANS:
        problems.append(
            f"a mount sweep needs at least {MIN_MOUNT_SCANS} scans (three residuals each for six "
            f"parameters), got {p.shape[0]}"
        )
    moved, _ = _moved_axes(p)
    if len(moved) < 2:
        names = ", ".join(AXIS_NAMES[k] for k in moved) or "none"
        problems.append(
            "a mount sweep needs scans along at least two robot axes (each moved by at least "
            f"{MIN_AXIS_TRAVEL_MM:g} mm); moved here: {names}"
        )
    elif p.shape[0] >= 2:
        centred = p[:, moved] - p[:, moved].mean(axis=0)
        sv = np.linalg.svd(centred, compute_uv=False)
        if sv[-1] < 1e-6 * max(float(sv[0]), 1.0):
            problems.append(
                "a mount sweep's commanded positions must move the axes independently: here "
                + " and ".join(AXIS_NAMES[k] for k in moved)
                + " always move together (every position lies on one line)"
            )
    return problems


@dataclass(frozen=True)
class _Problem:
    """One weighted fit: commanded positions, observed points, the weights' rows, and the axis
    pairs whose squareness is fitted (none: square axes)."""

    p: FloatArray
    q: FloatArray
    weights: FloatArray
    pairs: tuple[tuple[int, int], ...] = ()
    #: ``(n, H)``: the slice-phase sines of each scan's z (none: no slice-phase term)
    phase: FloatArray | None = None

    @property
    def n_extra(self) -> int:
        return len(self.pairs) + (0 if self.phase is None else self.phase.shape[1])

    def model(self, x: FloatArray, r0: FloatArray) -> FloatArray:
        """The CT displacement per commanded mm (columns) for ``x = (δω in CT, c, γ..., b...)``."""
        return rotvec_matrix(x[:3]) @ r0 @ shear_matrix(self.pairs, x[6 : 6 + len(self.pairs)])

    def residuals(self, x: FloatArray, r0: FloatArray) -> FloatArray:
        """Whitened residuals about the rotation ``r0``."""
        res = self.q - x[3:6] - self.p @ self.model(x, r0).T
        if self.phase is not None:
            res[:, 2] -= self.phase @ x[6 + len(self.pairs) :]
        return np.asarray((res @ self.weights.T).ravel(), dtype=np.float64)


def _solve_rotation(
    prob: _Problem, r0: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Weighted least squares for ``(δω, c, γ)`` around ``r0``: returns the rotation, c, the
    squareness angles (rad) and the whitened Jacobian at the solution."""
    from scipy.optimize import least_squares

    c0 = prob.q.mean(axis=0) - r0 @ prob.p.mean(axis=0)
    x0 = np.concatenate([np.zeros(3), c0, np.zeros(prob.n_extra)])
    sol = least_squares(prob.residuals, x0, args=(r0,), method="lm", xtol=1e-15, ftol=1e-15)
    rot = rotvec_matrix(sol.x[:3]) @ r0
    # the Jacobian about the solution itself (δω = 0 there), for the covariance
    x1 = np.concatenate([np.zeros(3), sol.x[3:]])
    jac = _numeric_jacobian(lambda x: prob.residuals(x, rot), x1)
    return rot, np.asarray(sol.x[3:6]), np.asarray(sol.x[6:]), jac


def _numeric_jacobian(fun: Callable[[FloatArray], FloatArray], x: FloatArray) -> FloatArray:
    """Central differences of ``fun`` at ``x``, one column per parameter."""
    cols = []
    for k in range(x.size):
        h = 1e-7 * max(1.0, abs(float(x[k])))
        dx = np.zeros_like(x)
        dx[k] = h
        cols.append((fun(x + dx) - fun(x - dx)) / (2.0 * h))
    return np.column_stack(cols)


def _group_scatter(res_w: FloatArray, jac: FloatArray) -> tuple[float | None, float | None]:
    """How far the whitened residuals ``res_w`` (needle basis: across, across, along) scatter
    in each group, each over the degrees of freedom its rows leave (its rows less the hat
    matrix's trace over them); None where a group leaves less than half a degree."""
    jtj_inv = np.linalg.pinv(jac.T @ jac)
    hat = np.einsum("ij,jk,ik->i", jac, jtj_inv, jac).reshape(-1, 3)
    n = res_w.shape[0]
    out: list[float | None] = []
    for cols in ([0, 1], [2]):
        left = len(cols) * n - float(hat[:, cols].sum())
        out.append(math.sqrt(float((res_w[:, cols] ** 2).sum()) / left) if left >= 0.5 else None)
    return out[0], out[1]


def _t95(dof: int) -> float:
    return t_quantile(0.975, dof)


def _rotation_bound_deg(cov: FloatArray, dof: int) -> float:
    """The 95 % quantile of |δω| for δω a multivariate Student t (covariance ``cov``, ``dof``)."""
    rng = np.random.default_rng(20240101)
    # |δω| depends on the covariance's eigenvalues only
    vals = np.linalg.eigvalsh(0.5 * (cov + cov.T))
    z = rng.standard_normal((ROTATION_BOUND_SAMPLES, 3)) * np.sqrt(np.clip(vals, 0.0, None))
    w = rng.chisquare(dof, ROTATION_BOUND_SAMPLES) / dof
    norms = np.linalg.norm(z, axis=1) / np.sqrt(w)
    return math.degrees(float(np.quantile(norms, 0.95)))


def _angle_deg(a: ArrayLike, b: ArrayLike) -> float:
    """The angle between two vectors (deg)."""
    va, vb = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    cos = float(va @ vb) / float(np.linalg.norm(va) * np.linalg.norm(vb))
    return math.degrees(math.acos(max(-1.0, min(1.0, cos))))


def _free_axes(
    p: FloatArray, q: FloatArray, weights: FloatArray, moved: list[int], rot: FloatArray
) -> tuple[tuple[MountAxis, ...], tuple[AxisPairSquareness, ...]]:
    """Each moved axis' CT displacement per commanded mm, fitted freely (weighted, linear),
    and the angles between them."""
    n = p.shape[0]
    k = len(moved)
    design = np.zeros((3 * n, 3 + 3 * k))
    for i in range(n):
        design[3 * i : 3 * i + 3, :3] = weights
        for j, ax in enumerate(moved):
            design[3 * i : 3 * i + 3, 3 + 3 * j : 6 + 3 * j] = p[i, ax] * weights
    rhs = (q @ weights.T).ravel()
    sol, *_ = np.linalg.lstsq(design, rhs, rcond=None)
    cov = np.linalg.pinv(design.T @ design)
    travel = p.max(axis=0) - p.min(axis=0)
    axes = []
    vecs = []
    for j, ax in enumerate(moved):
        m = sol[3 + 3 * j : 6 + 3 * j]
        cm = cov[3 + 3 * j : 6 + 3 * j, 3 + 3 * j : 6 + 3 * j]
        scale = float(np.linalg.norm(m))
        unit = m / scale
        ideal = rot[:, ax]
        off = _angle_deg(unit, ideal)
        axes.append(
            MountAxis(
                name=AXIS_NAMES[ax],
                direction_ct=unit,
                off_rotation_deg=off,
                scale=scale,
                scale_se=math.sqrt(max(0.0, float(unit @ cm @ unit))),
                travel_mm=float(travel[ax]),
            )
        )
        vecs.append((3 + 3 * j, m))
    pairs = []
    for a in range(k):
        for b in range(a + 1, k):
            (ia, ma), (ib, mb) = vecs[a], vecs[b]
            idx = list(range(ia, ia + 3)) + list(range(ib, ib + 3))
            x = np.asarray(np.concatenate([ma, mb]), dtype=np.float64)
            grad = _numeric_jacobian(lambda v: np.array([_angle_deg(v[:3], v[3:])]), x)[0]
            sub = cov[np.ix_(idx, idx)]
            pairs.append(
                AxisPairSquareness(
                    axes=(AXIS_NAMES[moved[a]], AXIS_NAMES[moved[b]]),
                    deviation_deg=_angle_deg(ma, mb) - 90.0,
                    se_deg=math.sqrt(max(0.0, float(grad @ sub @ grad))),
                )
            )
    return tuple(axes), tuple(pairs)


def fit_mount(
    positions_w_mm: ArrayLike,
    tips_ct_mm: ArrayLike,
    directions_ct: ArrayLike,
    *,
    axis_points_ct_mm: ArrayLike | None = None,
    square_axes: bool | None = None,
    slice_grids: Sequence[tuple[float, float] | None] | None = None,
) -> MountFit:
    """Fit the mount rotation to a mount sweep.

    Parameters
    ----------
    positions_w_mm:
        ``(n, 3)`` commanded robot-world positions ``(x_W, y_W, z_W)`` of the scans (mm).
    tips_ct_mm:
        ``(n, 3)`` measured needle tips (LPS mm): they say where the needle is along itself.
    directions_ct:
        ``(n, 3)`` measured needle directions (root -> tip); their mean is the needle's.
    axis_points_ct_mm:
        ``(n, 3)`` points on each scan's fitted axis where it is placed best (the measurement's
        ``axis_point_mm``): they say where the needle is across itself.  Default: the tips.
    square_axes:
        True: the robot's axes are square (the rotation alone is fitted); False: each moved
        pair's squareness is fitted with it (a symmetric shear, so that the rotation is the
        nearest one to the axes); None (default): square unless the fit with the squareness
        free finds them not square (:data:`SQUARENESS_SIGMAS`).
    slice_grids:
        per scan ``(z of the first slice plane, slice spacing)`` of a regular axial stack (the
        measurement's ``slice_grid_z_mm``), or None: where every scan has one of the same
        spacing, the slices' sampling bias of the scans' z is fitted with the rotation when an
        F test finds it significant (p < 0.05).

    Raises
    ------
    InvalidInputError
        for fewer than :data:`MIN_MOUNT_SCANS` scans, fewer than two moved axes, or positions
        that move the axes together.
    """
    p = _as_rows(positions_w_mm, None, "positions_w_mm")
    n = p.shape[0]
    if problems := design_problems(p):
        raise InvalidInputError("; ".join(problems))
    tips = _as_rows(tips_ct_mm, n, "tips_ct_mm")
    dirs = _as_rows(directions_ct, n, "directions_ct")
    across = tips if axis_points_ct_mm is None else _as_rows(axis_points_ct_mm, n, "axis_points")
    moved, _ = _moved_axes(p)

    dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    dirs = dirs * np.sign(dirs @ dirs[0])[:, None]
    u = dirs.mean(axis=0)
    u /= np.linalg.norm(u)
    basis = _needle_basis(u)
    # the tip's place along the needle with the axis' place across it
    q = across - np.outer((across - tips) @ u, u)

    rigid = _fit_weighted(p, q, basis)
    all_pairs = tuple((j, k) for i, j in enumerate(moved) for k in moved[i + 1 :])
    sheared = _fit_weighted(p, q, basis, all_pairs) if square_axes is not True else None
    pairs: tuple[tuple[int, int], ...] = ()
    fitted = rigid
    if sheared is not None and (square_axes is False or _not_square(sheared, len(all_pairs))):
        pairs, fitted = all_pairs, sheared
    phase = _phase_basis(q[:, 2], slice_grids)
    if phase is not None and _phase_significant(p, q, basis, pairs, phase, fitted):
        fitted = _fit_weighted(p, q, basis, pairs, phase)
    else:
        phase = None
    rot, c, extra, jac, sigma = fitted
    weights = np.diag([1 / sigma[0], 1 / sigma[0], 1 / sigma[1]]) @ basis
    axes, squareness = _free_axes(p, q, weights, moved, rot)
    gamma, harmonics = extra[: len(pairs)], extra[len(pairs) :]
    dof = 3 * n - 6 - len(extra)
    cov_full = np.linalg.pinv(jac.T @ jac)
    d_from_ct = frames.doctor_from_ct()
    cov_rot_d = d_from_ct @ cov_full[:3, :3] @ d_from_ct.T
    d_from_w = d_from_ct @ rot
    deg, se_deg = _angles_with_se(d_from_w, cov_rot_d)
    t95 = _t95(dof)
    residuals = q - c - p @ (rot @ shear_matrix(pairs, gamma)).T
    if phase is not None:
        residuals[:, 2] -= phase @ harmonics
    res_b = residuals @ basis.T
    return MountFit(
        ct_from_world=rot,
        doctor_from_world=d_from_w,
        theta_r_deg=float(deg[0]),
        tilt_x_deg=float(deg[1]),
        tilt_y_deg=float(deg[2]),
        theta_r_se_deg=float(se_deg[0]),
        tilt_x_se_deg=float(se_deg[1]),
        tilt_y_se_deg=float(se_deg[2]),
        theta_r_ci95_deg=_interval(deg[0], se_deg[0], t95),
        tilt_x_ci95_deg=_interval(deg[1], se_deg[1], t95),
        tilt_y_ci95_deg=_interval(deg[2], se_deg[2], t95),
        rotation_cov_doctor_rad2=cov_rot_d,
        rotation_ci95_deg=_rotation_bound_deg(cov_rot_d, dof),
        origin_ct_mm=c,
        needle_direction_ct=u,
        sigma_across_mm=float(sigma[0]),
        sigma_along_mm=float(sigma[1]),
        dof=dof,
        residuals_ct_mm=residuals,
        residual_across_mm=np.hypot(res_b[:, 0], res_b[:, 1]),
        residual_along_mm=res_b[:, 2].copy(),
        axes=axes,
        squareness=squareness,
        squareness_fitted=bool(pairs),
        phase_harmonics_mm=tuple(float(b) for b in harmonics),
    )


#: a weighted fit: rotation, origin, extra parameters, whitened Jacobian, (σ_across, σ_along)
_WeightedFit = tuple[FloatArray, FloatArray, FloatArray, FloatArray, tuple[float, float]]


def _fit_weighted(
    p: FloatArray,
    q: FloatArray,
    basis: FloatArray,
    pairs: tuple[tuple[int, int], ...] = (),
    phase: FloatArray | None = None,
) -> _WeightedFit:
    """The rotation, origin, extra parameters (squareness angles in rad, then slice-phase
    harmonics in mm) and whitened Jacobian, with the across and along scatters re-estimated
    from the residuals until they settle."""
    r0 = _kabsch(p, q)
    sigma = (PRIOR_SIGMA_ACROSS_MM, PRIOR_SIGMA_ALONG_MM)
    for _ in range(8):
        scale = np.array([sigma[0], sigma[0], sigma[1]])
        prob = _Problem(p, q, np.diag(1.0 / scale) @ basis, pairs, phase)
        rot, c, gamma, jac = _solve_rotation(prob, r0)
        res_w = prob.residuals(np.concatenate([np.zeros(3), c, gamma]), rot).reshape(-1, 3)
        s_across, s_along = _group_scatter(res_w, jac)
        new = (
            max(MIN_SIGMA_ACROSS_MM, sigma[0] * s_across) if s_across is not None else sigma[0],
            max(MIN_SIGMA_ALONG_MM, sigma[1] * s_along) if s_along is not None else sigma[1],
        )
        r0 = rot
        settled = abs(new[0] / sigma[0] - 1) < 1e-3 and abs(new[1] / sigma[1] - 1) < 1e-3
        sigma = new
        if settled:
            break
    scale = np.array([sigma[0], sigma[0], sigma[1]])
    prob = _Problem(p, q, np.diag(1.0 / scale) @ basis, pairs, phase)
    rot, c, extra, jac = _solve_rotation(prob, r0)
    return rot, c, extra, jac, sigma


def _angles_with_se(
    doctor_from_world: FloatArray, cov_rot_d: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """``(θ_r, tilt_x, tilt_y)`` and their standard errors (deg), propagated from the rotation
    error's covariance (doctor frame) through :func:`mount_angles`."""

    def angles_after(dw: FloatArray) -> FloatArray:
        return np.array(mount_angles(rotvec_matrix(dw) @ doctor_from_world))

    grad = _numeric_jacobian(angles_after, np.zeros(3))
    cov = grad @ cov_rot_d @ grad.T
    deg = np.degrees(np.array(mount_angles(doctor_from_world)))
    return deg, np.degrees(np.sqrt(np.clip(np.diag(cov), 0.0, None)))


def _phase_basis(
    z_mm: FloatArray, grids: Sequence[tuple[float, float] | None] | None
) -> FloatArray | None:
    """The slice-phase sines ``sin(2π m φ_i)`` of each scan's z (one harmonic below 10 scans,
    two from 10), or None without a regular slice grid of one spacing on every scan."""
    if grids is None or len(grids) != len(z_mm) or any(g is None for g in grids):
        return None
    spacings = [g[1] for g in grids if g is not None]
    if max(spacings) - min(spacings) > 1e-6 * max(spacings):
        return None
    z0 = np.array([g[0] for g in grids if g is not None])
    phase = np.mod((z_mm - z0) / spacings[0], 1.0)
    harmonics = 1 if len(z_mm) < 10 else 2
    return np.column_stack([np.sin(2 * math.pi * m * phase) for m in range(1, harmonics + 1)])


def _phase_significant(
    p: FloatArray,
    q: FloatArray,
    basis: FloatArray,
    pairs: tuple[tuple[int, int], ...],
    phase: FloatArray,
    base: _WeightedFit,
) -> bool:
    """A nested-model F test (p < 0.05) of the slice-phase term against ``base`` (the fit
    without it, of the same axis pairs), both weighted alike."""
    rot, c, extra, _, sigma = base
    weights = np.diag([1 / sigma[0], 1 / sigma[0], 1 / sigma[1]]) @ basis
    x0 = np.concatenate([np.zeros(3), c, extra])
    rss0 = float(np.sum(_Problem(p, q, weights, pairs).residuals(x0, rot) ** 2))
    full = _Problem(p, q, weights, pairs, phase)
    rot1, c1, extra1, _ = _solve_rotation(full, rot)
    rss1 = float(np.sum(full.residuals(np.concatenate([np.zeros(3), c1, extra1]), rot1) ** 2))
    h = phase.shape[1]
    dof1 = 3 * p.shape[0] - 6 - len(pairs) - h
    if dof1 <= 0 or rss1 <= 0.0:
        return False
    f = ((rss0 - rss1) / h) / (rss1 / dof1)
    return f > 0 and f_sf(f, h, dof1) < 0.05


def _not_square(sheared: _WeightedFit, n_pairs: int) -> bool:
    """Whether the fit with each pair's squareness free finds a pair that is not square: its
    angle off 90° by more than :data:`SQUARENESS_SIGMAS` of its standard errors (that fit's,
    whose scatter a bent rigid fit does not inflate) and by more than SQUARENESS_MIN_DEG."""
    _, _, gamma, jac, _ = sheared
    cov = np.linalg.pinv(jac.T @ jac)
    se = np.sqrt(np.clip(np.diag(cov)[6 : 6 + n_pairs], 0.0, None))
    return any(
        abs(math.degrees(g)) > max(SQUARENESS_SIGMAS * math.degrees(e), SQUARENESS_MIN_DEG)
        for g, e in zip(gamma, se, strict=True)
    )


def _interval(value: float, se: float, t95: float) -> tuple[float, float]:
    return (float(value - t95 * se), float(value + t95 * se))
