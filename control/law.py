"""Redundancy-formalism control law of Krupa & Chaumette 2006 (eqs. 19-24).

``v = -lambda (L^+ e_1 + (I - L^+ L) g)`` (eqs. 19-20 with ``dg/dt = 0``), ``L`` the estimated
interaction matrix, ``e_1 = s - s*`` (eq. 18), ``g = (0, 0, 0, theta u)`` the gradient of the
secondary cost ``h = |theta u|^2 / 2`` (eqs. 23-24).  Sign: the law reduces ``theta u`` when it is
the rotation vector of ``^{s*}R_s = ^0R_{s*}^T ^0R_s`` (desired to current); with the paper's
``^sR_{s*}`` as printed in eq. (22) the secondary task would push the probe away from the desired
orientation (checked numerically in the tests).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

__all__ = ["LawResult", "redundancy_law", "theta_u", "pinv_rank"]


def theta_u(rot: np.ndarray) -> np.ndarray:
    """The rotation vector ``theta u`` of a rotation matrix (Krupa & Chaumette eq. 22; pinocchio's log3).

    Parameters
    ----------
    rot : array_like (3, 3)
        A rotation matrix; for the secondary task ``^{s*}R_s = ^0R_{s*}^T ^0R_s`` (desired to current).

    Returns
    -------
    ndarray (3,)
        ``theta u`` (rad), ``|theta| <= pi``.

    Raises
    ------
    ValueError
        Not a finite 3x3 matrix.

    Example
    -------
    >>> import numpy as np, pinocchio as pin, usvs
    >>> np.round(usvs.theta_u(pin.exp3(np.array([0.0, 0.0, 0.3]))), 6)
    array([0. , 0. , 0.3])
    """
    r = np.asarray(rot, dtype=np.float64)
    if r.shape != (3, 3) or not np.all(np.isfinite(r)):
        raise ValueError("theta_u: expected a finite 3x3 rotation matrix")
    return pin.log3(r)


def pinv_rank(mat: np.ndarray, rank: int | None = None, rcond: float = 1e-9) -> tuple[np.ndarray, int]:
    """Moore-Penrose pseudo-inverse keeping at most ``rank`` singular values.

    Parameters
    ----------
    mat : ndarray, shape (m, n)
        The matrix (here ``L``, (m, 6)).
    rank : int, optional
        Keep at most this many singular values; None: all above ``rcond * s_max``.
    rcond : float, optional
        Relative cut-off of the singular values.

    Returns
    -------
    pinv : ndarray, shape (n, m)
        The pseudo-inverse.
    rank : int
        Singular values kept.
    """
    u, s, vt = np.linalg.svd(mat, full_matrices=False)
    keep = s > rcond * (s[0] if s.size else 0.0)
    if rank is not None:
        keep &= np.arange(s.size) < rank
    inv_s = np.where(keep, 1.0 / np.where(keep, s, 1.0), 0.0)
    return (vt.T * inv_s) @ u.T, int(keep.sum())


@dataclass(frozen=True)
class LawResult:
    """One control step of :func:`redundancy_law` (Krupa & Chaumette eq. 20).

    Attributes
    ----------
    v : ndarray, shape (6,)
        The probe screw ``(v, w)`` in F_s (m/s, rad/s).
    e1 : ndarray, shape (m,)
        The visual error ``s - s*`` (m).
    L : ndarray, shape (m, 6)
        The interaction matrix used.
    L_pinv : ndarray, shape (6, m)
        Its pseudo-inverse ``L^+``.
    rank : int
        Singular values of ``L`` kept.
    projector : ndarray, shape (6, 6)
        ``I - L^+ L``.
    secondary : bool
        Whether the secondary task (``theta u``) was active.
    """

    v: np.ndarray
    e1: np.ndarray
    L: np.ndarray
    L_pinv: np.ndarray
    rank: int
    projector: np.ndarray
    secondary: bool


def redundancy_law(L: np.ndarray, e1: np.ndarray, gain: float, theta_u_err: np.ndarray | None = None,
                   rank: int | None = None) -> LawResult:
    """The redundancy law of Krupa & Chaumette eq. (20): ``v = -gain (L^+ e1 + (I - L^+ L) g)``.

    Parameters
    ----------
    L : array_like (m, 6)
        The (estimated) interaction matrix of the features (eq. 17).
    e1 : array_like (m,)
        The visual error ``s - s*`` (eq. 18), in the units of ``L``'s rows (m).
    gain : float
        ``lambda`` (1/s).
    theta_u_err : array_like (3,), optional
        The secondary task's ``theta u`` (rad, eqs. 22-24): ``g = (0, 0, 0, theta u)``; None: no
        secondary task (``g = 0``).
    rank : int, optional
        Keep at most this many singular values of ``L`` (3 once the two points join, section 4).

    Returns
    -------
    LawResult
        ``v`` the probe screw (6,) in ``F_s`` (m/s, rad/s), with ``L^+``, the rank used and the
        projector ``I - L^+ L``.

    Raises
    ------
    ValueError
        ``L`` not (m, 6) or ``e1`` not (m,), or a non-finite entry.

    Example
    -------
    >>> import numpy as np, usvs
    >>> L = usvs.stacked_interaction([[0.01, 0.02], [-0.01, 0.0]], [[0, 0.6, 0.8], [0.6, 0, 0.8]])
    >>> res = usvs.redundancy_law(L, np.array([0.001, 0.0, 0.0, 0.001]), gain=0.8)
    >>> res.rank, np.round(res.v[:3] * 1e3, 3)  # mm/s
    (4, array([0.799, 0.799, 1.065]))
    """
    L = np.asarray(L, dtype=np.float64)
    e1 = np.asarray(e1, dtype=np.float64)
    if L.ndim != 2 or L.shape[1] != 6 or e1.shape != (L.shape[0],):
        raise ValueError(f"redundancy_law: L must be (m, 6) and e1 (m,), got {L.shape} and {e1.shape}")
    if not (np.all(np.isfinite(L)) and np.all(np.isfinite(e1))):
        raise ValueError("redundancy_law: non-finite interaction matrix or error")
    L_pinv, r = pinv_rank(L, rank)
    proj = np.eye(6) - L_pinv @ L
    g = np.zeros(6)
    if theta_u_err is not None:
        g[3:] = theta_u_err
    v = -gain * (L_pinv @ e1 + proj @ g)
    return LawResult(v, e1, L, L_pinv, r, proj, theta_u_err is not None)
