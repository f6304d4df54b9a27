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
           "POOR_CONDITION"]

#: condition number (unit-norm columns) above which a plan is reported as poor
POOR_CONDITION = 1e3


def image_point_in_world(wMn: pin.SE3, nMs: pin.SE3, pixel_size_m, px, center_px) -> np.ndarray:
    """World position (m) of image pixel(s) ``px`` (..., 2) at end-effector pose ``wMn``."""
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
    """Singular values and condition number of the solve's Jacobian (unit-norm columns) for a plan
    of poses and pixels, at the parameters given; ``unobservable`` lists zero columns."""
    px, center = _check(wMn_list, px, center_px)
    if P is None:
        P = np.mean([image_point_in_world(w, nMs, pixel_size_m, p, center)[0] for w, p in zip(wMn_list, px)], axis=0)
    theta = np.r_[nMs.translation, np.zeros(3), pixel_size_m, P]
    sv, cond, dead = _conditioning(_jacobian(theta, nMs.rotation, wMn_list, px, center))
    return {"singular_values": sv.tolist(), "condition_number": cond, "unobservable": dead,
            "poor": bool(cond > POOR_CONDITION)}


@dataclass(frozen=True)
class CalibrationSolution:
    """The solve's result: ``nMs`` (SE3), pixel size (m), ``P`` (m, F_0), 1-sigma uncertainties
    (translation m, rotation rad as a rotation vector, pixel size m, P m), residuals per pose (m),
    the conditioning."""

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
    """Estimate ``^nT_s``, ``S_x, S_y`` and ``^0P*`` from poses ``wMn_list`` (SE3, F_0) and the pixel
    ``px[k]`` (x, y) of the fixed point at each, starting from ``nMs0``, ``pixel_size0_m``
    (the assumed calibration).  ``loss``/``f_scale_m``: robust loss of least_squares (residual
    scale in m)."""
    px, center = _check(wMn_list, px, center_px)
    s0 = np.asarray(pixel_size0_m, dtype=np.float64)
    if s0.shape != (2,) or not np.all(s0 > 0):
        raise ValueError(f"calibration: initial pixel size must be two positive numbers, got {pixel_size0_m}")
    if P0 is None:
        P0 = np.mean([image_point_in_world(w, nMs0, s0, p, center)[0] for w, p in zip(wMn_list, px)], axis=0)
    R0 = nMs0.rotation.copy()
    theta0 = np.r_[nMs0.translation, np.zeros(3), s0, P0]
    x_scale = np.r_[np.full(3, 1e-3), np.full(3, 1e-2), s0 * 0.01, np.full(3, 1e-3)]
    res = least_squares(_residuals, theta0, args=(R0, wMn_list, px, center), loss=loss, f_scale=f_scale_m,
                        x_scale=x_scale, xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=2000)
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
