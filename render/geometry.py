"""Rigid-body geometry of the probe, its image plane and straight lines (SE3 through pinocchio).

Frames and names (Krupa & Chaumette 2006, section 2.1):
- ``F_0`` world / robot base frame, ``F_s`` probe (image) frame whose x-y plane is the US plane
  ``P_pi`` and whose origin is the image centre pixel (x_c, y_c), ``F_n`` the robot end-effector.
- A pose ``wMs`` (pinocchio ``SE3``) maps probe coordinates to world: ``p_0 = wMs * p_s``.
- Image coordinates: ``x = (x_p - x_c) S_x``, ``y = (y_p - y_c) S_y`` (eq. 6), x_p the column and
  y_p the row in pixels, x lateral and y depth in metres.
"""
from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np
import pinocchio as pin

from usvs.image_plane import metric_from_pixel, pixel_from_metric

__all__ = [
    "Line",
    "Crossing",
    "rotation_from_rxyz_deg",
    "rxyz_deg_from_rotation",
    "rotation_from_zxy_deg",
    "pose_from_rxyz_deg",
    "intersect_line_plane",
    "intersect_lines_plane",
    "metric_from_pixel",
    "pixel_from_metric",
    "check_vector",
]

#: |u_z| below this (line direction in the probe frame) counts as parallel to the plane.
PARALLEL_TOL = 1e-9


def check_vector(value, size: int, name: str) -> np.ndarray:
    """``value`` as a finite float64 vector of ``size`` entries, or a one-line ValueError.

    Parameters
    ----------
    value : array_like
        The input.
    size : int
        Entries expected.
    name : str
        What it is (starts the error message: a field or argument name).

    Returns
    -------
    ndarray, shape (size,)

    Raises
    ------
    ValueError
        On another shape, or a NaN or infinity.
    """
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (size,):
        raise ValueError(f"{name}: expected {size} numbers, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains NaN or infinity: {arr.tolist()}")
    return arr


def rotation_from_rxyz_deg(angles_deg) -> np.ndarray:
    """Rotation ``Rx(a) Ry(b) Rz(c)`` from ViSP's Rxyz angles.

    This is the "pitch-roll-yaw (alpha, beta, gamma)" convention of Krupa & Chaumette 2006, section 4.

    Parameters
    ----------
    angles_deg : array_like, shape (3,)
        ``(a, b, c)`` (deg).

    Returns
    -------
    ndarray, shape (3, 3)

    Raises
    ------
    ValueError
        Unless three finite numbers.
    """
    a, b, c = np.deg2rad(check_vector(angles_deg, 3, "rxyz angles (deg)"))
    return pin.exp3(np.array([a, 0.0, 0.0])) @ pin.exp3(np.array([0.0, b, 0.0])) @ pin.exp3(
        np.array([0.0, 0.0, c])
    )


def rotation_from_zxy_deg(angles_deg) -> np.ndarray:
    """Rotation ``Rz(theta) Rx(alpha) Ry(beta)`` from ZXY Euler angles.

    The parameterisation of the instrument orientation ``^P R_I`` in Vitrani et al. 2007, section II.

    Parameters
    ----------
    angles_deg : array_like, shape (3,)
        ``(theta, alpha, beta)`` (deg).

    Returns
    -------
    ndarray, shape (3, 3)

    Raises
    ------
    ValueError
        Unless three finite numbers.
    """
    t, a, b = np.deg2rad(check_vector(angles_deg, 3, "zxy angles (deg)"))
    return pin.exp3(np.array([0.0, 0.0, t])) @ pin.exp3(np.array([a, 0.0, 0.0])) @ pin.exp3(np.array([0.0, b, 0.0]))


def rxyz_deg_from_rotation(rot: np.ndarray) -> np.ndarray:
    """Inverse of :func:`rotation_from_rxyz_deg`.

    Parameters
    ----------
    rot : array_like, shape (3, 3)
        A rotation matrix.

    Returns
    -------
    ndarray, shape (3,)
        ``(a, b, c)`` (deg), b in [-90, 90].
    """
    r = np.asarray(rot, dtype=np.float64)
    b = np.arcsin(np.clip(r[0, 2], -1.0, 1.0))
    a = np.arctan2(-r[1, 2], r[2, 2])
    c = np.arctan2(-r[0, 1], r[0, 0])
    return np.rad2deg([a, b, c])


def pose_from_rxyz_deg(translation_m, angles_deg) -> pin.SE3:
    """A rigid pose from a translation and ViSP's Rxyz angles ``R = Rx(a) Ry(b) Rz(c)``.

    Parameters
    ----------
    translation_m : array_like (3,)
        The translation (m).
    angles_deg : array_like (3,)
        ``(a, b, c)`` (deg).

    Returns
    -------
    pinocchio.SE3

    Example
    -------
    >>> import numpy as np, usvs
    >>> M = usvs.pose_from_rxyz_deg([0.0, 0.0, 0.1], [0, 0, 90])
    >>> np.round(M.rotation, 3) + 0.0, M.translation
    (array([[ 0., -1.,  0.],
           [ 1.,  0.,  0.],
           [ 0.,  0.,  1.]]), array([0. , 0. , 0.1]))
    """
    return pin.SE3(rotation_from_rxyz_deg(angles_deg), check_vector(translation_m, 3, "translation (m)"))


@dataclass(frozen=True)
class Line:
    """A straight line ``D`` in the world frame F_0.

    Parameters
    ----------
    point : array_like, shape (3,)
        A point ``^0M`` of it (m).
    direction : array_like, shape (3,)
        Its direction ``^0u`` (any length; stored unit).
    name : str, optional
        Identifies it in ground truth.
    length_m : float, optional
        Bounds it to the segment ``[point, point + length_m * direction]`` (m; instrument jaws);
        None: infinite (strings).

    Raises
    ------
    ValueError
        A point or direction that is not 3 finite numbers, or a zero direction.
    """

    point: np.ndarray
    direction: np.ndarray
    name: str = "line"
    length_m: float | None = None

    def __post_init__(self):
        p = check_vector(self.point, 3, f"line '{self.name}' point")
        u = check_vector(self.direction, 3, f"line '{self.name}' direction")
        n = np.linalg.norm(u)
        if n < 1e-12:
            raise ValueError(f"line '{self.name}' direction: zero vector")
        object.__setattr__(self, "point", p)
        object.__setattr__(self, "direction", u / n)


@dataclass(frozen=True)
class Crossing:
    """Where a line meets the image plane (Krupa & Chaumette 2006, eqs. 1-4).

    Attributes
    ----------
    p_s : ndarray, shape (3,)
        The point in the probe frame F_s (m; z = 0 up to rounding).
    l_m : float
        Its distance from ``^0M`` along ``^0u`` (m).
    u_s : ndarray, shape (3,)
        The line direction ``^su`` in F_s.
    valid : bool
        False when the line is parallel to the plane (``u_z = 0``) or off its segment.
    """

    p_s: np.ndarray  # (3,) point in F_s, z = 0 up to rounding
    l_m: float  # distance from ^0M along ^0u (eq. 1 and 4)
    u_s: np.ndarray  # (3,) line direction in F_s
    valid: bool  # False when the line is parallel to the plane (u_z = 0) or off its segment


def intersect_lines_plane(points, directions, lengths, sRw: np.ndarray, stw: np.ndarray):
    """Crossings of ``n`` lines with the image plane of a probe, vectorised (Krupa & Chaumette 2006,
    eqs. 1-4): ``^sP = ^st_0 + ^sR_0 (^0M + l ^0u)`` with
    ``l = -u_z^T (^st_0 + ^sR_0 ^0M) / (u_z^T ^sR_0 ^0u)``.

    Parameters
    ----------
    points, directions : array_like, shape (n, 3)
        ``^0M`` and unit ``^0u`` of each line (world frame F_0, m).
    lengths : array_like, shape (n,)
        Segment lengths (m; NaN: infinite line).
    sRw, stw : array_like, shape (3, 3) and (3,)
        The pose ``^sR_0``, ``^st_0`` (m) of the world in the probe frame (``wMs.inverse()``).

    Returns
    -------
    p_s : ndarray, shape (n, 3)
        The crossings in F_s (m; z = 0, NaN where the line is parallel, ``|u_z| < PARALLEL_TOL``).
    l : ndarray, shape (n,)
        Line parameters (m).
    u_s : ndarray, shape (n, 3)
        Directions in F_s.
    valid : ndarray of bool, shape (n,)
        Not parallel and, for a segment, ``0 <= l <= length``.
    """
    return _crossings(np.ascontiguousarray(points, dtype=np.float64).reshape(-1, 3),
                      np.ascontiguousarray(directions, dtype=np.float64).reshape(-1, 3),
                      np.ascontiguousarray(lengths, dtype=np.float64).reshape(-1),
                      np.ascontiguousarray(sRw, dtype=np.float64), np.ascontiguousarray(stw, dtype=np.float64))


@nb.njit(cache=True)
def _crossings(points, directions, lengths, sRw, stw):
    """The loop of :func:`intersect_lines_plane` (compiled: it runs for every rendered frame and
    servo iteration)."""
    n = points.shape[0]
    p_s = np.empty((n, 3))
    l = np.empty(n)
    u_s = np.empty((n, 3))
    valid = np.zeros(n, np.bool_)
    m = np.empty(3)
    for i in range(n):
        for a in range(3):
            m[a] = sRw[a, 0] * points[i, 0] + sRw[a, 1] * points[i, 1] + sRw[a, 2] * points[i, 2] + stw[a]
            u_s[i, a] = sRw[a, 0] * directions[i, 0] + sRw[a, 1] * directions[i, 1] + sRw[a, 2] * directions[i, 2]
        uz = u_s[i, 2]
        if abs(uz) < PARALLEL_TOL:
            l[i] = np.nan
            p_s[i, :] = np.nan
            continue
        li = -m[2] / uz
        l[i] = li
        p_s[i, 0] = m[0] + li * u_s[i, 0]
        p_s[i, 1] = m[1] + li * u_s[i, 1]
        p_s[i, 2] = 0.0
        valid[i] = np.isnan(lengths[i]) or 0.0 <= li <= lengths[i]
    return p_s, l, u_s, valid


def intersect_line_plane(line: Line, wMs: pin.SE3, sMw: pin.SE3 | None = None) -> Crossing:
    """Intersection ``P`` of one line with the image plane of a probe at pose ``wMs``
    (:func:`intersect_lines_plane`, eqs. 1-4).

    Parameters
    ----------
    line : Line
    wMs : pinocchio.SE3
        The probe pose ``^0T_s`` (F_s in the world F_0, m).
    sMw : pinocchio.SE3, optional
        ``wMs.inverse()`` when the caller already has it (several lines, one pose).

    Returns
    -------
    Crossing
        ``valid=False`` and NaNs for a line parallel to the plane (|u_z| < PARALLEL_TOL) or a
        segment that does not reach it.
    """
    if sMw is None:
        sMw = wMs.inverse()
    length = np.nan if line.length_m is None else line.length_m
    p_s, l, u_s, valid = intersect_lines_plane(line.point[None], line.direction[None], [length], sMw.rotation,
                                               sMw.translation)
    if not np.isfinite(l[0]):
        return Crossing(np.full(3, np.nan), float("nan"), u_s[0], False)
    return Crossing(p_s[0], float(l[0]), u_s[0], bool(valid[0]))


