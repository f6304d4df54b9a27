"""World-fixed scatterer field and its splatting onto the probe's beam grid.

The tissue is a field of point scatterers fixed in the world frame F_0: the world is cut into cubic
cells of side ``cell_m`` and each cell holds one scatterer at a hashed (jittered) position with a
hashed complex Gaussian amplitude.  Nothing is stored: a cell's scatterer is recomputed from its
integer indices and the field seed, so the field is unbounded, identical for every pose, and costs
no memory.  For one frame only the cells that meet the elevation slab ``|z_s| < half_thickness_m``
of the image plane are visited.

Each scatterer is weighted by the two-way elevation beam profile ``exp(-z_s^2 / (2 sigma_el^2))``,
rotated by its carrier phase ``exp(-2j k r)`` (k = 2 pi f0 / c, r its range from the transducer) and
splatted bilinearly onto the beam grid (rows: range samples, columns: beam lines).  The in-plane
point-spread function is applied afterwards by separable filtering (see ``render.bmode``).
A second, real channel accumulates ``w^2`` (the conditional variance of the echo before filtering),
used to normalise the local scatterer-density fluctuations so that the speckle is fully developed.
"""
from __future__ import annotations

import numpy as np
import numba as nb

__all__ = ["splat_scatterers", "strip_columns", "gaussian_table", "AMPLITUDE_TABLE_SIZE"]

AMPLITUDE_TABLE_SIZE = 1 << 14

_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_K1 = np.uint64(0x9E3779B97F4A7C15)
_K2 = np.uint64(0xC2B2AE3D27D4EB4F)
_K3 = np.uint64(0x165667B19E3779F9)
_MASK16 = np.uint64(0xFFFF)
_INV16 = 1.0 / 65536.0


def gaussian_table(seed: int) -> np.ndarray:
    """Table of ``AMPLITUDE_TABLE_SIZE`` unit-variance circular complex Gaussian amplitudes, shape (N, 2)."""
    rng = np.random.default_rng([int(seed), 0x5EC1E])
    return (rng.standard_normal((AMPLITUDE_TABLE_SIZE, 2)) * np.sqrt(0.5)).astype(np.float64)


@nb.njit(inline="always")
def _mix(h):
    h = (h ^ (h >> np.uint64(30))) * _M1
    h = (h ^ (h >> np.uint64(27))) * _M2
    return h ^ (h >> np.uint64(31))


def strip_columns(rot, trans, cell_m, boxes):
    """Cells of the world lattice that can hold a scatterer inside each probe-frame box.

    ``boxes``: (S, 3, 2) probe-frame bounds [[x0, x1], [y0, y1], [z0, z1]] (m), one per strip.
    Cells are enumerated as columns along the world axis ``k`` most normal to the image plane; for
    each column (a, b) the range of k is clipped by the three linear constraints of the box.
    Returns ``k, a, b, a_lo (S,), b_lo (S,), k_lo (S, NA, NB), k_hi (S, NA, NB)``; unused
    entries have ``k_hi < k_lo``.
    """
    rot = np.ascontiguousarray(rot, dtype=np.float64)
    trans = np.ascontiguousarray(trans, dtype=np.float64)
    boxes = np.ascontiguousarray(boxes, dtype=np.float64)
    k = int(np.argmax(np.abs(rot[2])))
    a, b = [i for i in range(3) if i != k]
    c = float(cell_m)
    signs = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)])
    lo = np.empty((len(boxes), 3), np.int64)
    hi = np.empty((len(boxes), 3), np.int64)
    for i, box in enumerate(boxes):
        corners_s = np.where(signs == 0, box[:, 0], box[:, 1])
        corners_w = (corners_s - trans) @ rot
        lo[i] = np.floor(corners_w.min(0) / c)
        hi[i] = np.floor(corners_w.max(0) / c)
    na = int((hi[:, a] - lo[:, a]).max()) + 1
    nbb = int((hi[:, b] - lo[:, b]).max()) + 1
    k_lo = np.zeros((len(boxes), na, nbb), np.int64)
    k_hi = np.full((len(boxes), na, nbb), -1, np.int64)
    _column_ranges(rot, trans, c, boxes, k, a, b, lo, hi, k_lo, k_hi)
    return k, a, b, lo[:, a].copy(), lo[:, b].copy(), k_lo, k_hi


@nb.njit(cache=True)
def _column_ranges(rot, trans, c, boxes, k, a, b, lo, hi, k_lo, k_hi):
    for s in range(boxes.shape[0]):
        for ia in range(hi[s, a] - lo[s, a] + 1):
            xa0 = (lo[s, a] + ia) * c
            for ib in range(hi[s, b] - lo[s, b] + 1):
                xb0 = (lo[s, b] + ib) * c
                klo = float(lo[s, k])
                khi = float(hi[s, k]) + 1.0
                empty = False
                for row in range(3):  # box[row, 0] <= rot[row] . p + trans[row] <= box[row, 1]
                    na_ = rot[row, a]
                    nb_ = rot[row, b]
                    nk = rot[row, k]
                    sa0 = na_ * xa0
                    sa1 = na_ * (xa0 + c)
                    sb0 = nb_ * xb0
                    sb1 = nb_ * (xb0 + c)
                    smin = min(sa0, sa1) + min(sb0, sb1) + trans[row]
                    smax = max(sa0, sa1) + max(sb0, sb1) + trans[row]
                    blo = boxes[s, row, 0]
                    bhi = boxes[s, row, 1]
                    if abs(nk) < 1e-9:
                        if smax < blo or smin > bhi:
                            empty = True
                        continue
                    e1 = (blo - smax) / nk
                    e2 = (bhi - smin) / nk
                    klo = max(klo, min(e1, e2) / c)
                    khi = min(khi, max(e1, e2) / c)
                k0 = np.int64(np.floor(klo))
                k1 = np.int64(np.floor(khi))
                if empty:
                    k1 = k0 - 1
                k_lo[s, ia, ib] = k0
                k_hi[s, ia, ib] = k1


@nb.njit(parallel=True, fastmath=True, error_model="numpy", cache=True)
def splat_scatterers(iq, energy, overflow_iq, overflow_en, strip_rows, rot, trans, cell_m, seed,
                     half_thickness_m, inv_two_sigma_el2, grid_kind, grid_origin, grid_inv_step,
                     apex_y_m, two_k, cross_uv, amp_table, phase_table, axis_k, axis_a, axis_b,
                     a_lo, b_lo, k_lo, k_hi, region_params):
    """Zero the beam grid and splat every scatterer of the slab onto it (bilinear).

    Grid: ``iq`` (rows, cols, 2) and ``energy`` (rows, cols) float32, rows = range samples.  Each
    scatterer adds ``w a exp(-2j k r)`` to ``iq`` (w: elevation weight, a: complex Gaussian
    amplitude, r: range) with bilinear weights b, and ``w^2`` to ``energy`` with the weights
    ``b - d (1 - d) (1 - C)`` per axis (d: fractional offset, ``C = cross_uv``): filtered by
    |kernel|^2, ``energy`` is then the conditional variance of the filtered echo, because for a
    Gaussian kernel ``k(m) k(m-1) = C k(m - 1/2)^2`` and the bilinear cross term
    ``2 d (1-d) k0 k1`` splits evenly onto the two corners.  The speckle normalisation needs it.

    Strip ``s`` owns rows ``strip_rows[s] .. strip_rows[s+1]-1`` and is filled by one thread from
    its own cells (``k_lo[s], k_hi[s]``, see :func:`strip_columns`); a splat onto the first row of
    the next strip goes to ``overflow_*[s]`` and is added after the parallel loop, so the result
    does not depend on thread scheduling.  Frames: ``p_s = rot @ p_0 + trans`` (``^sR_0``, ``^st_0``); ``grid_kind``
    0 linear (u = x, v = y), 1 sector (u = beam angle about (0, apex_y_m), v = range).
    ``region_params``: (n, 8) ellipsoids in F_0: centre (3), semi-axes (3), amplitude factor, 0.
    """
    n_cols = iq.shape[1]
    n_strips = strip_rows.shape[0] - 1
    n_reg = region_params.shape[0]
    amp_mask = np.uint64(amp_table.shape[0] - 1)
    phase_mask = np.int64(phase_table.shape[0] - 1)
    phase_scale = phase_table.shape[0] / (2.0 * np.pi)
    for s in nb.prange(n_strips):
        r_begin = strip_rows[s]
        r_end = strip_rows[s + 1]
        for r in range(r_begin, r_end):
            for c in range(n_cols):
                iq[r, c, 0] = 0.0
                iq[r, c, 1] = 0.0
                energy[r, c] = 0.0
        for c in range(n_cols):
            overflow_iq[s, c, 0] = 0.0
            overflow_iq[s, c, 1] = 0.0
            overflow_en[s, c] = 0.0
        for ia in range(k_lo.shape[1]):
            for ib in range(k_lo.shape[2]):
                k0 = k_lo[s, ia, ib]
                k1 = k_hi[s, ia, ib]
                ca = ia + a_lo[s]
                cb = ib + b_lo[s]
                for ck in range(k0, k1 + 1):
                    if axis_k == 0:
                        cx, cy, cz = ck, ca, cb
                    elif axis_k == 1:
                        cx, cy, cz = ca, ck, cb
                    else:
                        cx, cy, cz = ca, cb, ck
                    h = _mix(np.uint64(cx) * _K1 ^ np.uint64(cy) * _K2 ^ np.uint64(cz) * _K3
                             ^ np.uint64(seed))
                    px = (cx + (h & _MASK16) * _INV16) * cell_m
                    py = (cy + ((h >> np.uint64(16)) & _MASK16) * _INV16) * cell_m
                    pz = (cz + ((h >> np.uint64(32)) & _MASK16) * _INV16) * cell_m
                    zs = rot[2, 0] * px + rot[2, 1] * py + rot[2, 2] * pz + trans[2]
                    if zs > half_thickness_m or zs < -half_thickness_m:
                        continue
                    xs = rot[0, 0] * px + rot[0, 1] * py + rot[0, 2] * pz + trans[0]
                    ys = rot[1, 0] * px + rot[1, 1] * py + rot[1, 2] * pz + trans[1]
                    if grid_kind == 0:
                        gu = xs
                        gv = ys
                        rng_m = ys - apex_y_m
                    else:
                        dy = ys - apex_y_m
                        rng_m = np.sqrt(xs * xs + dy * dy)
                        gu = np.arctan2(xs, dy)
                        gv = rng_m
                    fc = (gu - grid_origin[0]) * grid_inv_step[0]
                    fr = (gv - grid_origin[1]) * grid_inv_step[1]
                    if fc < 0.0 or fc >= n_cols - 1 or fr < r_begin or fr >= r_end:
                        continue
                    amp = 1.0
                    for r in range(n_reg):
                        dx = (px - region_params[r, 0]) / region_params[r, 3]
                        dyy = (py - region_params[r, 1]) / region_params[r, 4]
                        dz = (pz - region_params[r, 2]) / region_params[r, 5]
                        if dx * dx + dyy * dyy + dz * dz <= 1.0:
                            amp = region_params[r, 6]
                    w = np.exp(-zs * zs * inv_two_sigma_el2)
                    ip = np.int64(two_k * rng_m * phase_scale) & phase_mask
                    cph = phase_table[ip, 0]
                    sph = phase_table[ip, 1]
                    ai = np.int64((h >> np.uint64(48)) & amp_mask)
                    are = amp_table[ai, 0]
                    aim = amp_table[ai, 1]
                    wa = w * amp
                    re = wa * (are * cph + aim * sph)
                    im = wa * (aim * cph - are * sph)
                    w2 = w * w
                    c0 = int(fc)
                    r0 = int(fr)
                    dc = fc - c0
                    dr = fr - r0
                    bu0 = 1.0 - dc
                    bv0 = 1.0 - dr
                    xu = dc * bu0 * (1.0 - cross_uv[0])
                    xv = dr * bv0 * (1.0 - cross_uv[1])
                    eu0 = w2 * (bu0 - xu)
                    eu1 = w2 * (dc - xu)
                    ev0 = bv0 - xv
                    ev1 = dr - xv
                    iq[r0, c0, 0] += re * bu0 * bv0
                    iq[r0, c0, 1] += im * bu0 * bv0
                    iq[r0, c0 + 1, 0] += re * dc * bv0
                    iq[r0, c0 + 1, 1] += im * dc * bv0
                    energy[r0, c0] += eu0 * ev0
                    energy[r0, c0 + 1] += eu1 * ev0
                    if r0 + 1 < r_end:
                        iq[r0 + 1, c0, 0] += re * bu0 * dr
                        iq[r0 + 1, c0, 1] += im * bu0 * dr
                        iq[r0 + 1, c0 + 1, 0] += re * dc * dr
                        iq[r0 + 1, c0 + 1, 1] += im * dc * dr
                        energy[r0 + 1, c0] += eu0 * ev1
                        energy[r0 + 1, c0 + 1] += eu1 * ev1
                    else:
                        overflow_iq[s, c0, 0] += re * bu0 * dr
                        overflow_iq[s, c0, 1] += im * bu0 * dr
                        overflow_iq[s, c0 + 1, 0] += re * dc * dr
                        overflow_iq[s, c0 + 1, 1] += im * dc * dr
                        overflow_en[s, c0] += eu0 * ev1
                        overflow_en[s, c0 + 1] += eu1 * ev1
    n_rows = iq.shape[0]
    for s in range(n_strips):
        r = strip_rows[s + 1]
        if r >= n_rows:
            continue
        if s == n_strips - 1:  # the last grid row is owned by no strip: it holds only overflow
            for c in range(n_cols):
                iq[r, c, 0] = overflow_iq[s, c, 0]
                iq[r, c, 1] = overflow_iq[s, c, 1]
                energy[r, c] = overflow_en[s, c]
        else:
            for c in range(n_cols):
                iq[r, c, 0] += overflow_iq[s, c, 0]
                iq[r, c, 1] += overflow_iq[s, c, 1]
                energy[r, c] += overflow_en[s, c]
    return iq
