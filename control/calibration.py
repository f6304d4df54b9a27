"""Spatial calibration of a 2-D probe from a fixed point imaged at many poses (off-line solve).

The model (Krupa & Chaumette 2006, section 1; Detmer et al., their reference [2]): a crossing
``^0P*`` fixed in the world, brought into the image at pixel ``(x_p, y_p)`` at robot poses
``^0T_n(k)``, satisfies for every k

    ^0T_n(k) . ^nT_s . [S_x (x_p - x_c), S_y (y_p - y_c), 0, 1]^T = ^0P*           (eq. 6 + 1)

Unknowns (11): ``^nT_s`` (translation t, m; rotation R = R_0 exp(r), r a rotation vector about
the initial guess R_0), the pixel size ``S_x, S_y`` (m/px) and ``^0P*`` (m).  Solved by
``scipy.optimize.least_squares`` (robust soft-L1 loss); parameter uncertainties from the Jacobian
at the solution, ``cov = s^2 (J^T J)^-1``.  Observability is judged from the singular values of
the Jacobian with unit-norm columns (scale-free): a plan that never moves the crossing off the
image centre leaves ``S_x, S_y`` unobservable (a zero column), one with too little rotation
leaves the translation ill-conditioned.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from scipy.optimize import least_squares

__all__ = ["CalibrationSolution", "image_point_in_world", "solve_calibration", "plan_conditioning",
           "POOR_CONDITION", "ImageToProbeSolution", "linear_image_to_probe", "solve_image_to_probe",
           "image_to_probe_matrix", "image_to_probe_from_nts", "reprojection_errors_mm", "trimmed_error_stats", "PLUS_ERROR_CONFIDENCE"]

#: condition number (unit-norm columns) above which a plan is reported as poor
POOR_CONDITION = 1e3
#: median absolute deviation to standard deviation (Gaussian)
MAD_SCALE = 1.4826
#: least_squares' parameter scales (``x_scale``): translation of ``^nT_s`` (m), its rotation vector
#: (rad), the pixel size (fraction of the initial one) and ``^0P*`` (m): the sizes of a plausible error
_SCALE_T_M, _SCALE_R_RAD, _SCALE_PIXEL_FRACTION, _SCALE_P_M = 1e-3, 1e-2, 0.01, 1e-3
#: least_squares' tolerances (``xtol, ftol, gtol``) and evaluation budget: the solve runs to
#: machine precision (the residuals' noise, not the tolerance, sets the result)
_SOLVE_TOL, _SOLVE_MAX_EVALUATIONS = 1e-15, 2000


def image_point_in_world(wMn: pin.SE3, nMs: pin.SE3, pixel_size_m, px, center_px) -> np.ndarray:
    """World position of image pixel(s) at an end-effector pose (eq. 6 carried by ``^0T_n ^nT_s``).

    Parameters
    ----------
    wMn : pinocchio.SE3
        End-effector pose ``^0T_n`` (F_n in the world F_0, m).
    nMs : pinocchio.SE3
        Calibration ``^nT_s`` (probe frame F_s in F_n, m).
    pixel_size_m : array_like, shape (2,)
        ``(S_x, S_y)`` (m/px).
    px : array_like, shape (2,) or (n, 2)
        Pixel column, row ``(x_p, y_p)`` (px).
    center_px : array_like, shape (2,)
        Image centre ``(x_c, y_c)`` (px), the origin of F_s.

    Returns
    -------
    ndarray, shape (n, 3)
        The points in F_0 (m).
    """
    p = np.atleast_2d(np.asarray(px, dtype=np.float64))
    sx, sy = pixel_size_m
    ps = np.column_stack([sx * (p[:, 0] - center_px[0]), sy * (p[:, 1] - center_px[1]), np.zeros(len(p))])
    wMs = wMn * nMs
    return (wMs.rotation @ ps.T).T + wMs.translation


def _unpack(theta, R0):
    nMs = pin.SE3(R0 @ pin.exp3(theta[3:6]), theta[0:3].copy())
    return nMs, (float(theta[6]), float(theta[7])), theta[8:11]


def _residuals(theta, R0, wMn_list, px, center):
    nMs, s, P = _unpack(theta, R0)
    out = np.empty((len(wMn_list), 3))
    for k, wMn in enumerate(wMn_list):
        out[k] = image_point_in_world(wMn, nMs, s, px[k], center)[0] - P
    return out.ravel()


def _jacobian(theta, R0, wMn_list, px, center, eps=1e-7):
    f0 = _residuals(theta, R0, wMn_list, px, center)
    J = np.empty((f0.size, theta.size))
    for i in range(theta.size):
        h = eps * max(1.0, abs(theta[i])) if i < 6 or i > 7 else eps * abs(theta[i])
        d = np.zeros_like(theta)
        d[i] = h
        J[:, i] = (_residuals(theta + d, R0, wMn_list, px, center) - _residuals(theta - d, R0, wMn_list, px, center)) / (2 * h)
    return J


def _conditioning(J):
    norms = np.linalg.norm(J, axis=0)
    Js = J / np.where(norms > 0, norms, 1.0)
    sv = np.linalg.svd(Js, compute_uv=False)
    cond = float(sv[0] / sv[-1]) if sv[-1] > 1e-12 * sv[0] and np.all(norms > 0) else float("inf")
    names = ["t_x", "t_y", "t_z", "r_x", "r_y", "r_z", "S_x", "S_y", "P_x", "P_y", "P_z"]
    dead = [n for n, v in zip(names, norms) if not v > 0]
    return sv, cond, dead


def _check(wMn_list, px, center):
    px = np.asarray(px, dtype=np.float64)
    if px.ndim != 2 or px.shape[1] != 2 or len(px) != len(wMn_list):
        raise ValueError(f"calibration: need one (x, y) pixel per pose, got {px.shape} for {len(wMn_list)} poses")
    if not np.all(np.isfinite(px)):
        bad = int(np.nonzero(~np.all(np.isfinite(px), axis=1))[0][0])
        raise ValueError(f"calibration: pixel of pose {bad} is not finite ({px[bad].tolist()})")
    if len(px) < 4:
        raise ValueError(f"calibration: 11 unknowns need at least 4 poses (12 equations), got {len(px)}")
    return px, np.asarray(center, dtype=np.float64)


def plan_conditioning(wMn_list, px, center_px, nMs: pin.SE3, pixel_size_m, P=None) -> dict:
    """Conditioning of the solve's Jacobian (unit-norm columns) for a plan of poses and pixels.

    Parameters
    ----------
    wMn_list : sequence of pinocchio.SE3
        End-effector poses ``^0T_n(k)`` (F_n in F_0, m).
    px : array_like, shape (n, 2)
        The fixed point's pixel at each pose (px).
    center_px : array_like, shape (2,)
        Image centre ``(x_c, y_c)`` (px).
    nMs : pinocchio.SE3
        ``^nT_s`` at which the Jacobian is evaluated (m).
    pixel_size_m : array_like, shape (2,)
        ``(S_x, S_y)`` (m/px).
    P : array_like, shape (3,), optional
        ``^0P*`` (m, F_0); default: the mean of the mapped points.

    Returns
    -------
    dict
        ``singular_values`` (list), ``condition_number`` (inf if rank-deficient), ``unobservable``
        (names of zero columns: ``t_x`` ... ``P_z``), ``poor`` (condition above ``POOR_CONDITION``).

    Raises
    ------
    ValueError
        If ``px`` is not one finite pixel per pose, or fewer than 4 poses are given.
    """
    px, center = _check(wMn_list, px, center_px)
    if P is None:
        P = np.mean([image_point_in_world(w, nMs, pixel_size_m, p, center)[0] for w, p in zip(wMn_list, px)], axis=0)
    theta = np.r_[nMs.translation, np.zeros(3), pixel_size_m, P]
    sv, cond, dead = _conditioning(_jacobian(theta, nMs.rotation, wMn_list, px, center))
    return {"singular_values": sv.tolist(), "condition_number": cond, "unobservable": dead,
            "poor": bool(cond > POOR_CONDITION)}


@dataclass(frozen=True)
class CalibrationSolution:
    """The result of :func:`solve_calibration`.

    Attributes
    ----------
    nMs : pinocchio.SE3
        Estimated ``^nT_s`` (probe frame F_s in the end-effector frame F_n, m).
    pixel_size_m : tuple of float
        ``(S_x, S_y)`` (m/px).
    P : ndarray, shape (3,)
        The fixed point ``^0P*`` (m, F_0).
    sigma_translation_m, sigma_rotation_rad : ndarray, shape (3,)
        1-sigma of ``^nT_s``'s translation (m) and rotation vector about the estimate (rad).
    sigma_pixel_size_m : ndarray, shape (2,)
        1-sigma of ``S_x, S_y`` (m/px).
    sigma_P_m : ndarray, shape (3,)
        1-sigma of ``^0P*`` (m).
    residuals_m : ndarray, shape (n, 3)
        Mapped point minus ``^0P*`` per pose (m, F_0).
    rms_residual_m : float
        RMS of the residual norms (m).
    singular_values : ndarray, shape (11,)
        Of the Jacobian with unit-norm columns.
    condition_number : float
        Their ratio (inf if rank-deficient).
    unobservable : list of str
        Parameters whose Jacobian column is zero.
    success : bool
        ``least_squares``' convergence flag.
    message : str
        Its message.
    """

    nMs: pin.SE3
    pixel_size_m: tuple[float, float]
    P: np.ndarray
    sigma_translation_m: np.ndarray
    sigma_rotation_rad: np.ndarray
    sigma_pixel_size_m: np.ndarray
    sigma_P_m: np.ndarray
    residuals_m: np.ndarray  # (n, 3)
    rms_residual_m: float
    singular_values: np.ndarray
    condition_number: float
    unobservable: list
    success: bool
    message: str


def solve_calibration(wMn_list, px, center_px, nMs0: pin.SE3, pixel_size0_m, P0=None, loss: str = "soft_l1",
                      f_scale_m: float = 1e-3) -> CalibrationSolution:
    """Estimate ``^nT_s``, ``S_x, S_y`` and ``^0P*`` by robust least squares on the model of the
    module docstring (Krupa & Chaumette 2006, eq. 6 carried to the world by ``^0T_n ^nT_s``).

    Parameters
    ----------
    wMn_list : sequence of pinocchio.SE3
        End-effector poses ``^0T_n(k)`` (F_n in the world F_0, m).
    px : array_like, (n, 2)
        The fixed point's pixel ``(x_p, y_p)`` at each pose (px).
    center_px : array_like, (2,)
        Image centre ``(x_c, y_c)`` (px).
    nMs0 : pinocchio.SE3
        Initial ``^nT_s`` (the assumed calibration; its rotation is the linearisation point).
    pixel_size0_m : array_like, (2,)
        Initial ``(S_x, S_y)`` (m/px).
    P0 : array_like, (3,), optional
        Initial ``^0P*`` (m); default: the mean of the points mapped with the initial calibration.
    loss, f_scale_m : str, float
        ``least_squares``' robust loss and its residual scale (m).

    Returns
    -------
    CalibrationSolution
        The estimate, its standard deviations, residuals (m) and the plan's conditioning.

    Raises
    ------
    ValueError
        If ``px`` is not one finite pixel per pose, fewer than 4 poses are given, or the initial
        pixel size is not two positive numbers.
    """
    px, center = _check(wMn_list, px, center_px)
    s0 = np.asarray(pixel_size0_m, dtype=np.float64)
    if s0.shape != (2,) or not np.all(s0 > 0):
        raise ValueError(f"calibration: initial pixel size must be two positive numbers, got {pixel_size0_m}")
    if P0 is None:
        P0 = np.mean([image_point_in_world(w, nMs0, s0, p, center)[0] for w, p in zip(wMn_list, px)], axis=0)
    R0 = nMs0.rotation.copy()
    theta0 = np.r_[nMs0.translation, np.zeros(3), s0, P0]
    x_scale = np.r_[np.full(3, _SCALE_T_M), np.full(3, _SCALE_R_RAD), s0 * _SCALE_PIXEL_FRACTION, np.full(3, _SCALE_P_M)]
    res = least_squares(_residuals, theta0, args=(R0, wMn_list, px, center), loss=loss, f_scale=f_scale_m,
                        x_scale=x_scale, xtol=_SOLVE_TOL, ftol=_SOLVE_TOL, gtol=_SOLVE_TOL,
                        max_nfev=_SOLVE_MAX_EVALUATIONS)
    theta = res.x
    nMs, s, P = _unpack(theta, R0)
    r = _residuals(theta, R0, wMn_list, px, center)
    J = _jacobian(theta, R0, wMn_list, px, center)
    sv, cond, dead = _conditioning(J)
    dof = max(r.size - theta.size, 1)
    s2 = float(r @ r) / dof
    try:
        cov = np.linalg.inv(J.T @ J) * s2
        sig = np.sqrt(np.maximum(np.diag(cov), 0.0))
    except np.linalg.LinAlgError:
        sig = np.full(theta.size, np.inf)
    rr = r.reshape(-1, 3)
    return CalibrationSolution(nMs, s, np.asarray(P), sig[0:3], sig[3:6], sig[6:8], sig[8:11], rr,
                               float(np.sqrt(np.mean(np.sum(rr**2, axis=1)))), sv, cond, dead,
                               bool(res.success), str(res.message))


# ---------------------------------------------------------------------------------------------
# ImageToProbe from points known in both the image (px) and the probe frame (mm): the N-wire solve.
#
#     p_probe = R [S_x u, S_y v, 0]^T + t         (u, v: column and row of the pixel, PLUS's Image frame)
#
# PLUS fCal (PlusLib vtkPlusProbeCalibrationAlgo) solves the 3x3 affine part of this by linear least
# squares, row by row, and completes the z column with the cross product of the x and y columns
# scaled to their mean length; the same completion gives the 4x4 here.

#: PLUS reports its reprojection-error mean and std over the smallest 95 % of the errors
PLUS_ERROR_CONFIDENCE = 0.95
#: residuals of a frame larger than this many robust standard deviations reject the frame
OUTLIER_SIGMAS = 5.0
#: ... but never below this (mm)
OUTLIER_FLOOR_MM = 1.0
#: outlier rejection passes at most
OUTLIER_PASSES = 6


def image_to_probe_matrix(R: np.ndarray, t_mm: np.ndarray, scale_mm: tuple[float, float]) -> np.ndarray:
    """PLUS's ImageToProbe 4x4 from a rotation, a translation and the pixel scales.

    Parameters
    ----------
    R : ndarray, shape (3, 3)
        Rotation of the Image frame in the probe frame.
    t_mm : ndarray, shape (3,)
        Position of pixel (0, 0) in the probe frame (mm).
    scale_mm : tuple of float
        ``(S_x, S_y)`` (mm/px).

    Returns
    -------
    ndarray, shape (4, 4)
        Columns ``S_x R_x``, ``S_y R_y``, ``R_z`` scaled to their mean length, ``t_mm`` (mm).
    """
    M = np.eye(4)
    M[:3, 0] = R[:, 0] * scale_mm[0]
    M[:3, 1] = R[:, 1] * scale_mm[1]
    M[:3, 2] = R[:, 2] * 0.5 * (scale_mm[0] + scale_mm[1])
    M[:3, 3] = t_mm
    return M


def image_to_probe_from_nts(nMs: pin.SE3, pixel_size_m, center_px) -> np.ndarray:
    """PLUS's ImageToProbe of usvs's calibration:
    ``M [u, v, 0, 1] = ^nT_s [S_x (u - x_c), S_y (v - y_c), 0, 1]`` (mm).

    Parameters
    ----------
    nMs : pinocchio.SE3
        ``^nT_s`` (m; F_s's origin at ``center_px``).
    pixel_size_m : array_like, shape (2,)
        ``(S_x, S_y)`` (m/px).
    center_px : array_like, shape (2,)
        Image centre ``(x_c, y_c)`` (px).

    Returns
    -------
    ndarray, shape (4, 4)
        The ImageToProbe matrix (mm, pixel (0, 0) the origin).
    """
    s_mm = np.asarray(pixel_size_m, dtype=np.float64) * 1e3
    R = nMs.rotation
    return image_to_probe_matrix(R, nMs.translation * 1e3 - R[:, :2] @ (s_mm * np.asarray(center_px, float)), s_mm)


def linear_image_to_probe(px: np.ndarray, probe_mm: np.ndarray) -> np.ndarray:
    """fCal's linear solve: the affine ImageToProbe by least squares, z column completed.

    Parameters
    ----------
    px : ndarray, shape (n, 2)
        Pixel column, row ``(u, v)`` (px).
    probe_mm : ndarray, shape (n, 3)
        The same points in the probe frame (mm).

    Returns
    -------
    ndarray, shape (4, 4)
        The affine ImageToProbe (mm).
    """
    A = np.column_stack([px[:, 0], px[:, 1], np.ones(len(px))])
    X, *_ = np.linalg.lstsq(A, probe_mm, rcond=None)  # rows: u, v, 1 -> columns of the map
    M = np.eye(4)
    M[:3, 0], M[:3, 1], M[:3, 3] = X[0], X[1], X[2]
    z = np.cross(X[0], X[1])
    M[:3, 2] = z / np.linalg.norm(z) * 0.5 * (np.linalg.norm(X[0]) + np.linalg.norm(X[1]))
    return M


def reprojection_errors_mm(M: np.ndarray, px: np.ndarray, probe_mm: np.ndarray) -> np.ndarray:
    """3-D reprojection errors ``|M [u, v, 0, 1] - p_probe|`` per point (PLUS's PRE3D).

    Parameters
    ----------
    M : ndarray, shape (4, 4)
        ImageToProbe (mm).
    px : ndarray, shape (n, 2)
        Pixel column, row (px).
    probe_mm : ndarray, shape (n, 3)
        The points in the probe frame (mm).

    Returns
    -------
    ndarray, shape (n,)
        Errors (mm).
    """
    mapped = px @ M[:3, :2].T + M[:3, 3]
    return np.linalg.norm(mapped - probe_mm, axis=1)


def trimmed_error_stats(errors, keep: float = PLUS_ERROR_CONFIDENCE) -> dict:
    """Mean, std (population) and max of the smallest ``keep`` of ``errors`` (igsioMath::ComputePercentile).

    Parameters
    ----------
    errors : array_like, shape (n,)
        Errors (any unit; the result has the same).
    keep : float, optional
        Fraction kept (default PLUS's 0.95).

    Returns
    -------
    dict
        ``mean``, ``std``, ``max`` and ``n`` (errors kept).
    """
    e = np.sort(np.asarray(errors, dtype=np.float64))
    n = int(np.floor(len(e) * keep + 0.5))
    e = e[:max(n, 1)]
    return {"mean": float(e.mean()), "std": float(e.std()), "max": float(e[-1]), "n": int(len(e))}


@dataclass(frozen=True)
class ImageToProbeSolution:
    """The rigid-plus-scales ImageToProbe of :func:`solve_image_to_probe`.

    Attributes
    ----------
    R : ndarray, shape (3, 3)
        Rotation of the Image frame in the probe frame.
    t_mm : ndarray, shape (3,)
        The Image origin, pixel (0, 0), in the probe frame (mm).
    scale_mm : tuple of float
        ``(S_x, S_y)`` (mm/px).
    sigma_t_mm, sigma_rotation_rad, sigma_scale_mm : ndarray
        1-sigma of ``t_mm`` (3,) (mm), of the rotation vector (3,) (rad) and of the scales (2,) (mm/px).
    matrix : ndarray, shape (4, 4)
        PLUS's ImageToProbe (mm).
    inliers : ndarray of bool, shape (n_frames,)
        Frames kept, in the order of the sorted frame ids.
    rejected : dict
        ``{frame id: reason}`` of the frames rejected as outliers.
    errors_mm : ndarray
        Residual norms of the inlier points (mm).
    """

    R: np.ndarray
    t_mm: np.ndarray
    scale_mm: tuple[float, float]
    sigma_t_mm: np.ndarray
    sigma_rotation_rad: np.ndarray
    sigma_scale_mm: np.ndarray
    matrix: np.ndarray
    inliers: np.ndarray
    rejected: dict
    errors_mm: np.ndarray


def _rigid_residuals(theta, R0, px, probe_mm):
    R = R0 @ pin.exp3(theta[3:6])
    ps = np.column_stack([theta[6] * px[:, 0], theta[7] * px[:, 1], np.zeros(len(px))])
    return (ps @ R.T + theta[0:3] - probe_mm).ravel()


def _rigid_start(px, probe_mm):
    """R0, theta0 from the linear solve (its x, y columns orthonormalised by SVD)."""
    M = linear_image_to_probe(px, probe_mm)
    sx, sy = np.linalg.norm(M[:3, 0]), np.linalg.norm(M[:3, 1])
    U, _, Vt = np.linalg.svd(np.column_stack([M[:3, 0] / sx, M[:3, 1] / sy, M[:3, 2] / np.linalg.norm(M[:3, 2])]))
    R0 = U @ Vt
    return R0, np.r_[M[:3, 3], np.zeros(3), sx, sy]


def _rigid_fit(px, probe_mm, loss: str, f_scale_mm: float):
    R0, theta0 = _rigid_start(px, probe_mm)
    res = least_squares(_rigid_residuals, theta0, args=(R0, px, probe_mm), loss=loss, f_scale=f_scale_mm,
                        x_scale=np.r_[np.ones(3), np.full(3, 1e-2), theta0[6:8] * 1e-2], xtol=1e-12, ftol=1e-12)
    th = res.x
    r = _rigid_residuals(th, R0, px, probe_mm)
    J = res.jac
    dof = max(r.size - th.size, 1)
    try:
        sig = np.sqrt(np.maximum(np.diag(np.linalg.inv(J.T @ J)) * float(r @ r) / dof, 0.0))
    except np.linalg.LinAlgError:
        sig = np.full(th.size, np.inf)
    return R0 @ pin.exp3(th[3:6]), th, sig, np.linalg.norm(r.reshape(-1, 3), axis=1)


def solve_image_to_probe(px, probe_mm, frame_of_point, loss: str = "soft_l1", f_scale_mm: float = 1.0,
                         min_frames: int = 10) -> ImageToProbeSolution:
    """ImageToProbe (rotation, translation, S_x, S_y) from points known in the image and in the probe
    frame, robust to outlier frames.

    Fits with ``loss`` reject whole frames whose largest residual exceeds ``OUTLIER_SIGMAS`` robust
    sigmas (``OUTLIER_FLOOR_MM`` at least) until none is left; the result is the plain least-squares
    fit on the inlier frames (on the fCal 2.0 data the robust loss's own minimum fits the
    calibration frames closer but validates worse).

    Parameters
    ----------
    px : array_like, shape (n, 2)
        Pixel column, row (px).
    probe_mm : array_like, shape (n, 3)
        The same points in the probe frame (mm).
    frame_of_point : array_like, shape (n,)
        Frame id of each point.
    loss : str, optional
        ``least_squares``' robust loss of the rejection passes.
    f_scale_mm : float, optional
        Its residual scale (mm).
    min_frames : int, optional
        Fewest inlier frames accepted.

    Returns
    -------
    ImageToProbeSolution

    Raises
    ------
    ValueError
        If fewer than ``min_frames`` frames are left after outlier rejection.
    """
    px, probe_mm = np.asarray(px, float), np.asarray(probe_mm, float)
    frames = np.asarray(frame_of_point)
    ids = np.unique(frames)
    keep = np.ones(len(ids), dtype=bool)
    rejected: dict = {}
    for _ in range(OUTLIER_PASSES):
        if keep.sum() < min_frames:
            raise ValueError(f"calibration: {keep.sum()} frames left after outlier rejection, {min_frames} needed")
        sel = np.isin(frames, ids[keep])
        R, th, sig, err = _rigid_fit(px[sel], probe_mm[sel], loss, f_scale_mm)
        all_err = np.linalg.norm(px @ np.diag(th[6:8]) @ R[:, :2].T + th[0:3] - probe_mm, axis=1)
        med = float(np.median(err))
        limit = max(med + OUTLIER_SIGMAS * MAD_SCALE * float(np.median(np.abs(err - med))), OUTLIER_FLOOR_MM)
        worst = np.array([all_err[frames == f].max() for f in ids])
        new = keep & (worst <= limit)
        if np.array_equal(new, keep):
            break
        for f in ids[keep & ~new]:
            rejected[int(f)] = f"outlier: reprojection error {worst[ids == f][0]:.2f} mm > {limit:.2f} mm"
        keep = new
    sel = np.isin(frames, ids[keep])  # the final fit: plain least squares on the inlier frames
    R, th, sig, err = _rigid_fit(px[sel], probe_mm[sel], "linear", f_scale_mm)
    return ImageToProbeSolution(R, th[0:3], (float(th[6]), float(th[7])), sig[0:3], sig[3:6], sig[6:8],
                                image_to_probe_matrix(R, th[0:3], (th[6], th[7])), keep, rejected, err)
