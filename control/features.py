"""Image features of Krupa & Chaumette 2006: points where straight lines cut the US plane.

Frames: ``F_s`` the probe (image) frame, x-y the image plane; velocity screw ``v = (v, w)`` of
the probe w.r.t. the base, expressed in ``F_s`` (m/s, rad/s).
"""
from __future__ import annotations

import numpy as np

from usvs.image_plane import metric_from_pixel, pixel_from_metric

__all__ = ["point_interaction", "stacked_interaction", "metric_from_pixel", "pixel_from_metric"]

#: |u_z| below this makes the interaction matrix undefined (line parallel to the plane)
MIN_UZ = 1e-6


def point_interaction(p_xy, u_s) -> np.ndarray:
    """Interaction matrix of a point where a line cuts the image plane (Krupa & Chaumette eq. 15).

    Parameters
    ----------
    p_xy : array_like (2,)
        The point ``(x, y)`` in the image plane, ``F_s`` (m).
    u_s : array_like (3,)
        The line's direction ``^su = (u_x, u_y, u_z)`` in ``F_s`` (any length).

    Returns
    -------
    ndarray (2, 6)
        ``L_p`` with ``p_dot = L_p v`` for the probe's screw ``v = (v, w)`` in ``F_s`` (m/s, rad/s).

    Raises
    ------
    ValueError
        A non-finite input, or a line (nearly) parallel to the plane (``|u_z| < MIN_UZ``).

    Example
    -------
    >>> import numpy as np, usvs
    >>> np.round(usvs.point_interaction([0.01, 0.02], [0.0, 0.6, 0.8]), 4)
    array([[-1.    ,  0.    ,  0.    ,  0.    , -0.    ,  0.02  ],
           [ 0.    , -1.    ,  0.75  ,  0.015 , -0.0075, -0.01  ]])
    """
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
    """The interaction matrix ``L_s`` of ``s = (x_1, y_1, ..., x_n, y_n)`` (Krupa & Chaumette eq. 17).

    Parameters
    ----------
    points_xy : array_like (n, 2)
        The crossings in the image plane, ``F_s`` (m).
    directions_s : array_like (n, 3)
        Each line's direction in ``F_s``.

    Returns
    -------
    ndarray (2n, 6)
        :func:`point_interaction` of each point, stacked.

    Example
    -------
    >>> import usvs
    >>> usvs.stacked_interaction([[0.01, 0.02], [-0.01, 0.0]], [[0, 0.6, 0.8], [0.6, 0, 0.8]]).shape
    (4, 6)
    """
    return np.vstack([point_interaction(p, u) for p, u in zip(points_xy, directions_s)])
