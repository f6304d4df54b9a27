"""Image features of Krupa & Chaumette 2006: points where straight lines cut the US plane.

Frames: ``F_s`` the probe (image) frame, x-y the image plane; velocity screw ``v = (v, w)`` of
the probe w.r.t. the base, expressed in ``F_s`` (m/s, rad/s).
"""
from __future__ import annotations

import numpy as np

__all__ = ["point_interaction", "stacked_interaction", "metric_from_pixel", "pixel_from_metric"]

#: |u_z| below this makes the interaction matrix undefined (line parallel to the plane)
MIN_UZ = 1e-6


def metric_from_pixel(xy_px, center_px, pixel_size_m) -> np.ndarray:
    """Eq. (6): ``x = (x_p - x_c) S_x``, ``y = (y_p - y_c) S_y`` (m); accepts (..., 2) arrays."""
    return (np.asarray(xy_px, dtype=np.float64) - np.asarray(center_px, dtype=np.float64)) * np.asarray(
        pixel_size_m, dtype=np.float64)


def pixel_from_metric(xy_m, center_px, pixel_size_m) -> np.ndarray:
    """Inverse of eq. (6)."""
    return np.asarray(xy_m, dtype=np.float64) / np.asarray(pixel_size_m, dtype=np.float64) + np.asarray(
        center_px, dtype=np.float64)


def point_interaction(p_xy, u_s) -> np.ndarray:
    """Interaction matrix ``L_p`` (2 x 6) of the point p = (x, y) (m) where a line of direction
    ``^su = (u_x, u_y, u_z)`` cuts the image plane: ``p_dot = L_p v`` (Krupa & Chaumette 2006,
    eq. 15).  Raises ValueError when the line is (nearly) parallel to the plane (u_z = 0)."""
    x, y = (float(c) for c in p_xy)
    ux, uy, uz = (float(c) for c in u_s)
    if not np.isfinite([x, y, ux, uy, uz]).all():
        raise ValueError(f"point_interaction: non-finite input p={p_xy}, u={u_s}")
    if abs(uz) < MIN_UZ:
        raise ValueError(f"point_interaction: line parallel to the image plane (u_z = {uz:.2e})")
    a, b = ux / uz, uy / uz
    return np.array([[-1.0, 0.0, a, a * y, -a * x, y],
                     [0.0, -1.0, b, b * y, -b * x, -x]])


def stacked_interaction(points_xy, directions_s) -> np.ndarray:
    """``L_s`` (2n x 6) of the features ``s = (x_1, y_1, ..., x_n, y_n)`` (eq. 17)."""
    return np.vstack([point_interaction(p, u) for p, u in zip(points_xy, directions_s)])
