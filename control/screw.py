"""Velocity screw transforms between frames (pinocchio ``SE3.action``)."""
from __future__ import annotations

import numpy as np
import pinocchio as pin

__all__ = ["ee_screw_from_probe_screw"]


def ee_screw_from_probe_screw(v_s: np.ndarray, nMs: pin.SE3) -> np.ndarray:
    """Krupa & Chaumette 2006 eq. (21): ``v_n = [[^nR_s, [^nt_s]x ^nR_s], [0, ^nR_s]] v_s``, the
    end-effector screw (in ``F_n``) of the probe screw ``v_s = (v, w)`` (in ``F_s``) for the
    probe-to-end-effector transform ``^nT_s``."""
    v = np.asarray(v_s, dtype=np.float64)
    if v.shape != (6,) or not np.all(np.isfinite(v)):
        raise ValueError(f"ee_screw_from_probe_screw: expected 6 finite numbers, got {v_s}")
    return nMs.action @ v
