"""Which scatterer cells an image's elevation slab meets, per strip of the beam grid (numba).

The world is cut into cubic cells of side ``cell_m`` (``usvs.render.speckle``); for one frame only
the cells that meet the slab ``|z_s| < half_thickness_m`` of the image plane are visited.
:func:`slab_cells` sets up, per strip's probe-frame box, the world axes along which its cells are
enumerated; :func:`column_coefficients`, :func:`column_ranges`, :func:`hull_segments` and
:func:`row_range` give the splatting kernel the columns and rows of cells inside a box's hull.
"""
from __future__ import annotations

from typing import NamedTuple

import numba as nb
import numpy as np

__all__ = ["SlabCells", "column_coefficients", "column_ranges", "hull_segments", "row_range", "slab_cells"]

class SlabCells(NamedTuple):
    """The cells to visit, per strip of the beam grid (S strips).

    Attributes
    ----------
    boxes : ndarray, shape (S, 3, 2)
        Each strip's probe-frame box ``[[x0, x1], [y0, y1], [z0, z1]]`` (m).
    axes, lo, hi, corners : ndarray
        :func:`slab_cells`'s results for them.
    """

    boxes: np.ndarray
    axes: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    corners: np.ndarray


@nb.njit(cache=True)
def slab_cells(rot, trans, cell_m, boxes):
    """Lattice bounds of the cells that can hold a scatterer inside each probe-frame box.

    Cells are enumerated as columns along the world axis ``axes[0]`` most normal to the image plane
    (then ``axes[1]``, ``axes[2]``).  :func:`row_range` clips each row of columns to the box's
    projection, :func:`column_ranges` each column.

    Parameters
    ----------
    rot, trans : ndarray, shape (3, 3) and (3,)
        World to probe frame, ``p_s = rot p_0 + trans`` (m).
    cell_m : float
        The lattice's cell side (m).
    boxes : ndarray, shape (S, 3, 2)
        Probe-frame bounds ``[[x0, x1], [y0, y1], [z0, z1]]`` (m), one per strip.

    Returns
    -------
    axes : ndarray of int, shape (3,)
        World axes: the columns', then the rows' and the cells'.
    lo, hi : ndarray of int, shape (S, 3)
        Per strip, the integer cell bounds along the world axes (inclusive).
    corners : ndarray, shape (S, 8, 3)
        Each box's corners in the world frame (m).
    """
    k = 0
    for i in range(1, 3):
        if abs(rot[2, i]) > abs(rot[2, k]):
            k = i
    axes = np.empty(3, np.int64)
    axes[0] = k
    j = 1
    for i in range(3):
        if i != k:
            axes[j] = i
            j += 1
    n = boxes.shape[0]
    corners = np.empty((n, 8, 3))
    lo = np.empty((n, 3), np.int64)
    hi = np.empty((n, 3), np.int64)
    for s in range(n):
        for c in range(8):  # p_0 = rot^T (p_s - trans)
            px = boxes[s, 0, (c >> 2) & 1] - trans[0]
            py = boxes[s, 1, (c >> 1) & 1] - trans[1]
            pz = boxes[s, 2, c & 1] - trans[2]
            for ax in range(3):
                corners[s, c, ax] = rot[0, ax] * px + rot[1, ax] * py + rot[2, ax] * pz
        for ax in range(3):
            cmin = corners[s, 0, ax]
            cmax = cmin
            for c in range(1, 8):
                cmin = min(cmin, corners[s, c, ax])
                cmax = max(cmax, corners[s, c, ax])
            lo[s, ax] = np.int64(np.floor(cmin / cell_m))
            hi[s, ax] = np.int64(np.floor(cmax / cell_m))
    return axes, lo, hi, corners


@nb.njit(inline="always")
def column_coefficients(rot, trans, c, box, axes):
    """Per-strip constants of :func:`column_ranges`, one row per probe axis ``row``: ``rot[row, a],
    rot[row, b], trans[row]``, the least and greatest offsets of a cell's square ``rot[row, a] [0, c]
    + rot[row, b] [0, c]``, the box bounds, and ``1 / (c rot[row, k])`` (0 when the column runs
    parallel to that face of the box).

    Parameters
    ----------
    rot, trans : ndarray, shape (3, 3) and (3,)
        World to probe frame (m).
    c : float
        Cell side (m).
    box : ndarray, shape (3, 2)
        The strip's probe-frame box (m).
    axes : ndarray of int, shape (3,)
        :func:`slab_cells`'s ``(k, a, b)``.

    Returns
    -------
    ndarray, shape (3, 8)
    """
    k = axes[0]
    a = axes[1]
    b = axes[2]
    coef = np.empty((3, 8))
    for row in range(3):
        ra = rot[row, a]
        rb = rot[row, b]
        nk = rot[row, k]
        coef[row, 0] = ra
        coef[row, 1] = rb
        coef[row, 2] = trans[row]
        coef[row, 3] = min(ra * c, 0.0) + min(rb * c, 0.0)
        coef[row, 4] = max(ra * c, 0.0) + max(rb * c, 0.0)
        coef[row, 5] = box[row, 0]
        coef[row, 6] = box[row, 1]
        coef[row, 7] = 1.0 / (c * nk) if abs(nk) >= 1e-9 else 0.0
    return coef


@nb.njit(inline="always")
def column_ranges(coef, lo_k, hi_k, xa0, cb0, n, c, k0s, k1s):
    """First and last cell index along ``axes[0]`` of a row of columns that can meet the box.

    The three constraints ``box[row, 0] <= rot[row] . p + trans[row] <= box[row, 1]`` are linear in
    the position along the column.  A row of columns at a time, so that the loop vectorises (3.3x
    faster than one column per call).

    Parameters
    ----------
    coef : ndarray, shape (3, 8)
        :func:`column_coefficients`.
    lo_k, hi_k : int
        The strip's cell bounds along ``axes[0]``.
    xa0 : float
        The columns' squares start at ``(xa0, (cb0 + j) c)`` (m), j < n.
    cb0 : int
        Cell index of the first column along ``axes[2]``.
    n : int
        Columns in the row.
    c : float
        Cell side (m).
    k0s, k1s : ndarray of int, shape (>= n,)
        Outputs: first and last index per column (``k1 < k0``: none), written in place.
    """
    for j in range(n):
        xb0 = (cb0 + j) * c
        klo = float(lo_k)
        khi = float(hi_k) + 1.0
        empty = False
        for row in range(3):
            s0 = coef[row, 0] * xa0 + coef[row, 1] * xb0 + coef[row, 2]
            smin = s0 + coef[row, 3]
            smax = s0 + coef[row, 4]
            blo = coef[row, 5]
            bhi = coef[row, 6]
            inv = coef[row, 7]
            if inv == 0.0:  # the column runs parallel to this face pair: all in or all out
                empty = empty or smax < blo or smin > bhi
            else:
                e1 = (blo - smax) * inv
                e2 = (bhi - smin) * inv
                klo = max(klo, min(e1, e2))
                khi = min(khi, max(e1, e2))
        k0 = np.int64(np.floor(klo))
        k0s[j] = k0
        k1s[j] = k0 - 1 if empty else np.int64(np.floor(khi))


@nb.njit(inline="always")
def hull_segments(corners, aa, ab):
    """The 28 segments between a box's 8 world corners, projected along the column axis, for
    :func:`row_range`.

    Parameters
    ----------
    corners : ndarray, shape (8, 3)
        The box's corners in the world frame (m).
    aa, ab : int
        The world axes x_a and x_b of the projection.

    Returns
    -------
    seg : ndarray, shape (28, 4)
        Rows ``(x_a, x_b, 1 / dx_a, dx_b)`` of their first end (m; ``1 / dx_a`` 0 when the segment
        is parallel to the x_b axis).
    ends : ndarray, shape (8, 2)
        The corners' ``(x_a, x_b)`` (m).
    """
    seg = np.empty((28, 4))
    ends = np.empty((8, 2))
    n = 0
    for p in range(8):
        xa = corners[p, aa]
        xb = corners[p, ab]
        ends[p, 0] = xa
        ends[p, 1] = xb
        for q in range(p + 1, 8):
            dxa = corners[q, aa] - xa
            seg[n, 0] = xa
            seg[n, 1] = xb
            seg[n, 2] = 1.0 / dxa if dxa != 0.0 else 0.0
            seg[n, 3] = corners[q, ab] - xb
            n += 1
    return seg, ends


@nb.njit(inline="always")
def row_range(seg, ends, xa0, xa1, c, lo_b, hi_b):
    """Cells ``cb`` along axis ``ab`` whose squares [xa0, xa1] x [cb c, (cb + 1) c] can meet the
    convex hull of a box projected along the column axis.

    The range of x_b over the hull inside the band x_a in [xa0, xa1]: its corners in the band, and
    its edges' crossings of the band's sides (all 28 segments between the corners cover the edges).

    Parameters
    ----------
    seg, ends : ndarray
        :func:`hull_segments`.
    xa0, xa1 : float
        The band (m).
    c : float
        Cell side (m).
    lo_b, hi_b : int
        The strip's cell bounds along ``ab``.

    Returns
    -------
    (int, int)
        First and last ``cb``; ``(1, 0)`` when none.
    """
    bmin = np.inf
    bmax = -np.inf
    for p in range(8):
        if xa0 <= ends[p, 0] <= xa1:
            bmin = min(bmin, ends[p, 1])
            bmax = max(bmax, ends[p, 1])
    for i in range(28):
        inv = seg[i, 2]
        if inv == 0.0:
            continue
        for side in (xa0, xa1):
            t = (side - seg[i, 0]) * inv
            if 0.0 <= t <= 1.0:
                v = seg[i, 1] + t * seg[i, 3]
                bmin = min(bmin, v)
                bmax = max(bmax, v)
    if bmin > bmax:
        return np.int64(1), np.int64(0)
    return max(np.int64(np.floor(bmin / c)) - 1, lo_b), min(np.int64(np.floor(bmax / c)), hi_b)
