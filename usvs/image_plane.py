"""The image plane's metric model (Krupa & Chaumette 2006, eq. 6), shared by the world and the brain.

``usvs.render`` (which images the world) and ``usvs.control`` (which servoes on the image) both map
between a pixel ``(x_p, y_p)`` (column, row) and the probe-plane point ``(x, y)`` in metres; neither
layer imports the other, so the one mapping lives below both and each re-exports it.
"""
from __future__ import annotations

import numpy as np

__all__ = ["metric_from_pixel", "pixel_from_metric"]


def metric_from_pixel(xy_px, center_px, pixel_size_m) -> np.ndarray:
    """Eq. (6): ``x = (x_p - x_c) S_x``, ``y = (y_p - y_c) S_y``.

    Parameters
    ----------
    xy_px : array_like, shape (..., 2)
        Pixel column, row.
    center_px : array_like, shape (2,)
        Image centre ``(x_c, y_c)`` (px), where the probe frame's origin projects.
    pixel_size_m : array_like, shape (2,) or float
        ``(S_x, S_y)`` (m/px).

    Returns
    -------
    ndarray, shape (..., 2)
        ``(x, y)`` in the probe (image) frame, metres.
    """
    xy = np.asarray(xy_px, dtype=np.float64)
    return (xy - np.asarray(center_px, dtype=np.float64)) * np.asarray(pixel_size_m, dtype=np.float64)


def pixel_from_metric(xy_m, center_px, pixel_size_m) -> np.ndarray:
    """Inverse of eq. (6): ``x_p = x / S_x + x_c``, ``y_p = y / S_y + y_c``.

    Parameters
    ----------
    xy_m : array_like, shape (..., 2)
        ``(x, y)`` in the probe (image) frame F_s (m).
    center_px : array_like, shape (2,)
        Image centre ``(x_c, y_c)`` (px), where the probe frame's origin projects.
    pixel_size_m : array_like, shape (2,) or float
        ``(S_x, S_y)`` (m/px).

    Returns
    -------
    ndarray, shape (..., 2)
        Pixel column, row (px).
    """
    xy = np.asarray(xy_m, dtype=np.float64)
    return xy / np.asarray(pixel_size_m, dtype=np.float64) + np.asarray(center_px, dtype=np.float64)
