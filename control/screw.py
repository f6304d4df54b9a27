"""Velocity screw transforms between frames (pinocchio ``SE3.action``)."""
from __future__ import annotations

import numpy as np
import pinocchio as pin

__all__ = ["ee_screw_from_probe_screw"]


def ee_screw_from_probe_screw(v_s: np.ndarray, nMs: pin.SE3) -> np.ndarray:
    """Krupa & Chaumette 2006 eq. (21): the end-effector screw of the probe screw,
    ``v_n = [[^nR_s, [^nt_s]x ^nR_s], [0, ^nR_s]] v_s``.

    Parameters
    ----------
    v_s : array_like, shape (6,)
        The probe screw ``(v, w)`` in F_s (m/s, rad/s).
    nMs : pinocchio.SE3
        ``^nT_s``, the probe frame F_s in the end-effector frame F_n (m).

    Returns
    -------
    ndarray, shape (6,)
        The screw in F_n (m/s, rad/s).

    Raises
    ------
    ValueError
        If ``v_s`` is not 6 finite numbers.
    """
    v = np.asarray(v_s, dtype=np.float64)
    if v.shape != (6,) or not np.all(np.isfinite(v)):
        raise ValueError(f"ee_screw_from_probe_screw: expected 6 finite numbers, got {v_s}")
    return nMs.action @ v
