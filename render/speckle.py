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
point-spread function is applied afterwards by separable filtering (see ``usvs.render.bmode``).
A second, real channel accumulates ``w^2`` (the conditional variance of the echo before filtering),
used to normalise the local scatterer-density fluctuations so that the speckle is fully developed.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
import numba as nb

from usvs.render.slab import SlabCells, column_coefficients, column_ranges, hull_segments, row_range

__all__ = ["BeamGrid", "ScattererField", "splat_scatterers"]


class ScattererField(NamedTuple):
    """The world-fixed scatterer field and the slab of it a frame sees.

    Attributes
    ----------
    cell_m : float
        Side of the cubic cells (m).
    seed : int
        Hashed with the cell indices into each cell's scatterers.
    half_thickness_m : float
        The slab ``|z_s| < half_thickness_m`` (m).
    inv_two_sigma_el2 : float
        The elevation weight is ``exp(-z_s^2 inv_two_sigma_el2)`` (1/m^2).
    region_params : ndarray, shape (n, 8)
        Ellipsoids in F_0 of other echogenicity: centre (3, m), semi-axes (3, m), amplitude factor, 0.
    """

    cell_m: float
    seed: int
    half_thickness_m: float
    inv_two_sigma_el2: float
    region_params: np.ndarray


class BeamGrid(NamedTuple):
    """The beam grid the scatterers splat onto.

    Attributes
    ----------
    grid_kind : int
        0 linear (u = x, v = y, m), 1 sector (u = beam angle about ``(0, apex_y_m)``, rad; v = range, m).
    grid_origin : ndarray, shape (2,)
        ``(u, v)`` of sample (col, row) = (0, 0).
    grid_inv_step : ndarray, shape (2,)
        Samples per unit of u and v: sample ``(u, v) = grid_origin + (col, row) / grid_inv_step``.
    apex_y_m : float
        Probe-frame y of the sector's apex (m).
    two_k : float
        The two-way wavenumber (rad/m).
    cross_uv : ndarray, shape (2,)
        The kernels' cross factors C (see :func:`splat_scatterers`).
    """

    grid_kind: int
    grid_origin: np.ndarray
    grid_inv_step: np.ndarray
    apex_y_m: float
    two_k: float
    cross_uv: np.ndarray


class _Batch(NamedTuple):
    """A strip's batch of cells and what :func:`_generate` makes of them (see there), for :func:`_scatter`."""

    cells: np.ndarray  # (3, _BATCH + _LANES) int32
    tmp: np.ndarray  # (7, _BATCH) float32 scratch
    k0: np.ndarray
    k1: np.ndarray
    dc: np.ndarray
    dr: np.ndarray
    re: np.ndarray
    im: np.ndarray
    w2: np.ndarray


_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_K1 = np.uint64(0x9E3779B97F4A7C15)
_K2 = np.uint64(0xC2B2AE3D27D4EB4F)
_K3 = np.uint64(0x165667B19E3779F9)
_MASK16 = np.uint64(0xFFFF)
_INV16 = 1.0 / 65536.0


@nb.njit(inline="always")
def _mix(h):
    h = (h ^ (h >> np.uint64(30))) * _M1
    h = (h ^ (h >> np.uint64(27))) * _M2
    return h ^ (h >> np.uint64(31))


_K4 = np.uint64(0xD6E8FEB86659FD93)
_MASK32 = np.uint64(0xFFFFFFFF)
_BYTES_EVEN = np.uint64(0x00FF00FF00FF00FF)
_PAIRS_EVEN = np.uint64(0x0000FFFF0000FFFF)
_BATCH = 2048
#: cells a column adds to the batch at a time (written as whole vectors; longer columns loop)
_LANES = 8
#: ``k0`` of a scatterer that splats nothing (outside the slab, or off its strip)
_SKIP = np.uint32(0xFFFFFFFF)
#: Irwin-Hall(4) of bytes: sum of 4 bytes has mean 510 and std sqrt(4 (256^2 - 1) / 12) = 147.8;
#: scaled so that each of re, im has variance 1/2 (unit complex variance)
_IH_SCALE = 1.0 / (147.80167 * np.sqrt(2.0))


@nb.njit(inline="always")
def _hash_pass(cells, n, seed, rot, trans, field, tmp, w2):
    """Pass 1 of :func:`_generate`: each cell's scatterer (hashed position and amplitude) and its
    elevation weight: ``tmp[0:3]`` its position relative to the batch origin (the first cell),
    ``tmp[3:5]`` probe-frame x and y, ``tmp[5:7]`` the weighted real and imaginary amplitude,
    ``w2`` the weight squared; returns the batch origin (world, m)."""
    f32 = np.float32
    cell_m = field.cell_m
    # batch origin: world position o of cell cells[:, 0]; p_s = rot (o + d) + trans
    ox = cells[0, 0] * cell_m
    oy = cells[1, 0] * cell_m
    oz = cells[2, 0] * cell_m
    r00, r01, r02 = f32(rot[0, 0]), f32(rot[0, 1]), f32(rot[0, 2])
    r10, r11, r12 = f32(rot[1, 0]), f32(rot[1, 1]), f32(rot[1, 2])
    r20, r21, r22 = f32(rot[2, 0]), f32(rot[2, 1]), f32(rot[2, 2])
    t0 = f32(rot[0, 0] * ox + rot[0, 1] * oy + rot[0, 2] * oz + trans[0])
    t1 = f32(rot[1, 0] * ox + rot[1, 1] * oy + rot[1, 2] * oz + trans[1])
    t2 = f32(rot[2, 0] * ox + rot[2, 1] * oy + rot[2, 2] * oz + trans[2])
    c0x, c0y, c0z = cells[0, 0], cells[1, 0], cells[2, 0]
    c = f32(cell_m)
    inv16 = f32(_INV16)
    T2 = f32(field.half_thickness_m * field.half_thickness_m)
    q_scale = f32(field.inv_two_sigma_el2 * 0.25)
    ih = f32(_IH_SCALE)
    one = f32(1.0)
    zero = f32(0.0)
    for i in range(n):
        cx = cells[0, i]
        cy = cells[1, i]
        cz = cells[2, i]
        h = _mix(np.uint64(cx) * _K1 ^ np.uint64(cy) * _K2 ^ np.uint64(cz) * _K3 ^ seed)
        g = _mix(h ^ _K4)
        # byte sums of g's two halves, four bytes each, without unpacking them one by one
        g = (g & _BYTES_EVEN) + ((g >> np.uint64(8)) & _BYTES_EVEN)
        g = (g & _PAIRS_EVEN) + ((g >> np.uint64(16)) & _PAIRS_EVEN)
        dx = (f32(cx - c0x) + f32(h & _MASK16) * inv16) * c
        dy = (f32(cy - c0y) + f32((h >> np.uint64(16)) & _MASK16) * inv16) * c
        dz = (f32(cz - c0z) + f32((h >> np.uint64(32)) & _MASK16) * inv16) * c
        zs = r20 * dx + r21 * dy + r22 * dz + t2
        # elevation weight exp(-z^2 / 2 sigma^2) = (exp(-q))^4, q <= T^2 / (8 sigma^2) = 0.5 at T = 2 sigma
        q = zs * zs * q_scale
        e = one - q * (one - q * (f32(0.5) - q * (f32(1.0 / 6.0) - q * (f32(1.0 / 24.0) - q * f32(1.0 / 120.0)))))
        e = e * e
        w = e * e if zs * zs <= T2 else zero
        ga = (f32(g & _MASK32) - f32(510.0)) * ih
        gb = (f32(g >> np.uint64(32)) - f32(510.0)) * ih
        tmp[0, i] = dx
        tmp[1, i] = dy
        tmp[2, i] = dz
        tmp[3, i] = r00 * dx + r01 * dy + r02 * dz + t0
        tmp[4, i] = r10 * dx + r11 * dy + r12 * dz + t1
        tmp[5, i] = w * ga
        tmp[6, i] = w * gb
        w2[i] = w * w
    return ox, oy, oz


@nb.njit(inline="always")
def _region_pass(n, region_params, ox, oy, oz, tmp):
    """Pass 2 of :func:`_generate`: the amplitudes ``tmp[5:7]`` of the scatterers inside each
    ellipsoid region times its echogenicity (``tmp[0:3]``: positions relative to ``(ox, oy, oz)``)."""
    f32 = np.float32
    one = f32(1.0)
    for r in range(region_params.shape[0]):
        cxr = f32(region_params[r, 0] - ox)
        cyr = f32(region_params[r, 1] - oy)
        czr = f32(region_params[r, 2] - oz)
        ix, iy, iz = f32(1.0 / region_params[r, 3]), f32(1.0 / region_params[r, 4]), f32(1.0 / region_params[r, 5])
        level = f32(region_params[r, 6])
        for i in range(n):
            ex = (tmp[0, i] - cxr) * ix
            ey = (tmp[1, i] - cyr) * iy
            ez = (tmp[2, i] - czr) * iz
            inside = ex * ex + ey * ey + ez * ez <= one
            tmp[5, i] = tmp[5, i] * level if inside else tmp[5, i]
            tmp[6, i] = tmp[6, i] * level if inside else tmp[6, i]


@nb.njit(inline="always")
def _sector_pass(n, apex_y_m, tmp):
    """Pass 3 of :func:`_generate` for a sector grid: probe-frame ``tmp[3], tmp[4]`` := the beam
    angle and the range from the apex (plus ``apex_y_m``)."""
    apex = np.float32(apex_y_m)
    for i in range(n):
        ddy = tmp[4, i] - apex
        xs = tmp[3, i]
        tmp[3, i] = np.arctan2(xs, ddy)
        tmp[4, i] = np.sqrt(xs * xs + ddy * ddy) + apex


@nb.njit(inline="always")
def _grid_pass(n, grid, strip, batch):
    """Pass 4 of :func:`_generate`: grid position (``batch.k0, k1, dc, dr``) and the echo
    ``batch.re, im`` rotated by its carrier phase -2 k r, in turns reduced to [-1/4, 1/4]."""
    f32 = np.float32
    r_begin, r_end, n_cols, ov_row = strip
    tmp, w2 = batch.tmp, batch.w2
    k0, k1, dc, dr, re, im = batch.k0, batch.k1, batch.dc, batch.dr, batch.re, batch.im
    apex_y_m = grid.apex_y_m
    apex = f32(apex_y_m)
    u0 = f32(grid.grid_origin[0])
    v0 = f32(grid.grid_origin[1] + apex_y_m if grid.grid_kind == 1 else grid.grid_origin[1])
    iu = f32(grid.grid_inv_step[0])
    iv = f32(grid.grid_inv_step[1])
    tpm = f32(grid.two_k / (2.0 * np.pi))  # turns per metre
    two_pi = f32(2.0 * np.pi)
    one = f32(1.0)
    zero = f32(0.0)
    half = f32(0.5)
    quarter = f32(0.25)
    c_max = f32(n_cols - 1)
    rb = f32(r_begin)
    rend = f32(r_end)
    for i in range(n):
        gu = tmp[3, i]
        gv = tmp[4, i]
        t = (gv - apex) * tpm
        t = t - np.floor(t + half)
        at = abs(t)
        flip = at > quarter
        tt = (half - at if t > zero else at - half) if flip else t
        x = two_pi * tt
        x2 = x * x
        sn = x * (one - x2 * (f32(1.0 / 6.0) - x2 * (f32(1.0 / 120.0) - x2 * (f32(1.0 / 5040.0) - x2 * f32(1.0 / 362880.0)))))
        cs = one - x2 * (half - x2 * (f32(1.0 / 24.0) - x2 * (f32(1.0 / 720.0) - x2 * (f32(1.0 / 40320.0) - x2 * f32(1.0 / 3628800.0)))))
        cs = -cs if flip else cs
        a = tmp[5, i]
        b = tmp[6, i]
        f_c = (gu - u0) * iu
        f_r = (gv - v0) * iv
        inside = (w2[i] > zero) & (f_c >= zero) & (f_c < c_max) & (f_r >= rb) & (f_r < rend)
        f_c = min(max(f_c, zero), c_max)  # clamped: the conversions below stay defined when skipped
        f_r = min(max(f_r, rb), rend)
        col = np.int32(f_c)
        row = np.int32(f_r)
        dc[i] = f_c - f32(col)
        dr[i] = f_r - f32(row)
        k = row * n_cols + col
        k0[i] = np.uint32(k) if inside else _SKIP
        k1[i] = np.uint32(k + n_cols if row + 1 < r_end else ov_row * n_cols + col)
        re[i] = a * cs + b * sn
        im[i] = b * cs - a * sn


@nb.njit(fastmath=True, cache=True)
def _generate(batch, n, rot, trans, field, grid, strip):
    """Scatterers of the ``n`` cells of ``batch`` (:class:`_Batch`; ``cells[:, :n]`` = x, y, z
    indices) of ``field`` (:class:`ScattererField`): where they splat on ``grid``
    (:class:`BeamGrid`), their complex echo ``w a exp(-2j k r)`` and energy ``w^2``.

    Splat position on the flattened beam grid (``strip = (r_begin, r_end, n_cols, ov_row)``,
    ``n_cols`` columns): ``k0`` the index of the upper left of the four grid samples
    (:data:`_SKIP` for a scatterer outside the slab or off the rows ``r_begin .. r_end - 1`` and
    columns of this strip), ``k1`` that of the lower left (the next row, or row ``ov_row`` when the
    next row is the following strip's), ``dc, dr`` the fractional offsets (columns, rows).
    Computed here, in vectorised passes (:func:`_hash_pass`, :func:`_region_pass`,
    :func:`_sector_pass`, :func:`_grid_pass`, inlined), so that :func:`_scatter` is left with the
    scattered writes.

    Written as branch-free float32 passes so that they vectorise: ``exp`` and ``sincos`` are short
    polynomials (relative error < 1e-5 on the ranges used), the amplitude a sum of hashed bytes.
    Positions are taken relative to the first cell of the batch (float32 keeps < 0.1 um there).
    """
    ox, oy, oz = _hash_pass(batch.cells, n, np.uint64(field.seed), rot, trans, field, batch.tmp, batch.w2)
    _region_pass(n, field.region_params, ox, oy, oz, batch.tmp)
    if grid.grid_kind == 1:
        _sector_pass(n, grid.apex_y_m, batch.tmp)
    _grid_pass(n, grid, strip, batch)


@nb.njit(fastmath=True, cache=True)
def _scatter(batch, n, cross_u, cross_v, g, energy):
    """Bilinear splat of the ``n`` generated scatterers of ``batch`` (:func:`_generate`: ``k0, k1,
    dc, dr``) onto the flattened grid planes ``g`` (complex64) and ``energy`` (float32).

    Float32 arithmetic with flat unsigned indices, the echo one complex store per corner: mixing in
    float64, 2-D indexing or separate real and imaginary planes made this loop 2-3x slower; the
    grid positions computed in the vectorised generation pass instead of here: 1.4x faster."""
    k0, k1, dc, dr, re, im, w2 = batch.k0, batch.k1, batch.dc, batch.dr, batch.re, batch.im, batch.w2
    one = np.float32(1.0)
    xu_f = one - cross_u
    xv_f = one - cross_v
    u1 = np.uint64(1)
    for i in range(n):
        k = k0[i]
        if k == _SKIP:
            continue
        e2 = w2[i]
        d_c = dc[i]
        d_r = dr[i]
        bu0 = one - d_c
        bv0 = one - d_r
        xu = d_c * bu0 * xu_f
        xv = d_r * bv0 * xv_f
        eu0 = e2 * (bu0 - xu)
        eu1 = e2 * (d_c - xu)
        ev0 = bv0 - xv
        ev1 = d_r - xv
        z = np.complex64(complex(re[i], im[i]))
        ka = np.uint64(k)
        g[ka] += z * (bu0 * bv0)
        energy[ka] += eu0 * ev0
        g[ka + u1] += z * (d_c * bv0)
        energy[ka + u1] += eu1 * ev0
        kb = np.uint64(k1[i])
        g[kb] += z * (bu0 * d_r)
        energy[kb] += eu0 * ev1
        g[kb + u1] += z * (d_c * d_r)
        energy[kb + u1] += eu1 * ev1


@nb.njit(inline="always")
def _zero_strip(g, energy, r_begin, r_end, ov_row):
    """Zero a strip's rows ``r_begin .. r_end - 1`` of the grid and its overflow row ``ov_row``."""
    n_cols = g.shape[1]
    for r in range(r_begin, r_end):
        for c in range(n_cols):
            g[r, c] = 0.0
            energy[r, c] = 0.0
    for c in range(n_cols):
        g[ov_row, c] = 0.0
        energy[ov_row, c] = 0.0


@nb.njit(inline="always")
def _new_batch(cells):
    """Buffers of one batch of cells (:class:`_Batch`) around ``cells`` (3, _BATCH + _LANES) int32
    (kept by the caller between calls of :func:`splat_part`); int32: the generation runs 8 float
    lanes wide, not 4."""
    return _Batch(cells, np.empty((7, _BATCH), np.float32),
                  np.empty(_BATCH, np.uint32), np.empty(_BATCH, np.uint32), np.empty(_BATCH, np.float32),
                  np.empty(_BATCH, np.float32), np.empty(_BATCH, np.float32), np.empty(_BATCH, np.float32),
                  np.empty(_BATCH, np.float32))


@nb.njit(cache=True)
def _add_overflow(g, energy, strip_rows):
    """Add each strip's overflow row (the splats onto the next strip's first row) to that row."""
    n_strips = strip_rows.shape[0] - 1
    n_rows = g.shape[0] - n_strips
    n_cols = g.shape[1]
    for s in range(n_strips):
        r = strip_rows[s + 1]
        if r >= n_rows:
            continue
        ov_row = n_rows + s
        if s == n_strips - 1:  # the last grid row is owned by no strip: it holds only overflow
            for c in range(n_cols):
                g[r, c] = g[ov_row, c]
                energy[r, c] = energy[ov_row, c]
        else:
            for c in range(n_cols):
                g[r, c] += g[ov_row, c]
                energy[r, c] += energy[ov_row, c]


#: cells one strip visits per call of :func:`splat_part` (about 0.1 s on one core), so that
#: :func:`splat_scatterers` returns to Python, and a pending signal is raised, several times a second
SPLAT_CELLS_PER_CALL = 1 << 20
#: :func:`splat_part`'s state of a strip: its next cell row ``ca``, the cells pending in its batch, its phase
_NEXT_ROW, _PENDING, _PHASE = 0, 1, 2
_NOT_STARTED, _RUNNING, _DONE = 0, 1, 2


def splat_scatterers(g, energy, strip_rows, rot, trans, field, grid, slab):
    """Zero the beam grid and splat every scatterer of the slab onto it (bilinear).

    Each scatterer adds ``w a exp(-2j k r)`` to ``g`` (w: elevation weight, a: complex amplitude,
    r: range) with bilinear weights b, and ``w^2`` to ``energy`` with the weights
    ``b - d (1 - d) (1 - C)`` per axis (d: fractional offset, ``C = grid.cross_uv``): filtered by
    |kernel|^2, ``energy`` is then the conditional variance of the filtered echo, because for a
    Gaussian kernel ``k(m) k(m-1) = C k(m - 1/2)^2``.  Strip ``s`` owns rows ``strip_rows[s] ..
    strip_rows[s+1]-1`` and is filled by one thread from its own cells, in calls of
    :func:`splat_part` of at most :data:`SPLAT_CELLS_PER_CALL` cells per strip, so that a signal
    (Ctrl-C, SIGTERM) is raised within a fraction of a second, with the same bits as in one call;
    a splat onto the next strip's first row goes to the strip's overflow row, added at the end, so
    the result does not depend on thread scheduling.

    Parameters
    ----------
    g : ndarray, shape (rows + strips, cols), complex64
        The echo: the beam grid's rows (range samples), then one overflow row per strip.
    energy : ndarray, same shape, float32
        The energy the speckle normalisation needs.
    strip_rows : ndarray of int, shape (strips + 1,)
        The strips' first rows, then the grid's row count.
    rot, trans : ndarray, shape (3, 3) and (3,)
        ``^sR_0``, ``^st_0``: ``p_s = rot @ p_0 + trans`` (m).
    field, grid, slab : ScattererField, BeamGrid, SlabCells
        Plain tuples of their fields are faster (numba dispatches them 3x faster than named ones).

    Returns
    -------
    ndarray
        ``g`` (``energy`` is filled in place too).
    """
    n_strips = strip_rows.shape[0] - 1
    state = np.zeros((n_strips, 3), np.int64)
    cells = np.empty((n_strips, 3, _BATCH + _LANES), np.int32)
    while not (state[:, _PHASE] == _DONE).all():
        splat_part(g, energy, strip_rows, rot, trans, field, grid, slab, state, cells, SPLAT_CELLS_PER_CALL)
    _add_overflow(g, energy, strip_rows)
    return g


@nb.njit(inline="always")
def _fill_rows(s, ca, n, budget, batch, rot, trans, field, grid, slab, strip, gf, gf_en):
    """Generate and splat strip ``s``'s cells from cell row ``ca`` on (``n`` pending in ``batch``)
    until the strip's last row or until ``budget`` cells were visited; returns the next ``ca`` and
    the cells left pending (whole columns of cells at a time, in batches: a vectorised generation
    pass, then the scattered writes)."""
    cross_u = np.float32(grid.cross_uv[0])
    cross_v = np.float32(grid.cross_uv[1])
    cell_m = field.cell_m
    axes, lo, hi = slab.axes, slab.lo, slab.hi
    ka, aa, ab = axes[0], axes[1], axes[2]
    row_k = batch.cells[ka]
    row_a = batch.cells[aa]
    row_b = batch.cells[ab]
    coef = column_coefficients(rot, trans, cell_m, slab.boxes[s], axes)
    seg, ends = hull_segments(slab.corners[s], aa, ab)
    col_k0 = np.empty(max(hi[s, ab] - lo[s, ab] + 1, 1), np.int64)  # one row of columns
    col_k1 = np.empty_like(col_k0)
    visited = 0
    while ca <= hi[s, aa] and visited < budget:
        cb0, cb1 = row_range(seg, ends, ca * cell_m, (ca + 1) * cell_m, cell_m, lo[s, ab], hi[s, ab])
        if cb1 >= cb0:
            column_ranges(coef, lo[s, ka], hi[s, ka], ca * cell_m, cb0, cb1 - cb0 + 1, cell_m, col_k0, col_k1)
        for jb in range(cb1 - cb0 + 1):
            cb = cb0 + jb
            k0 = col_k0[jb]
            k1 = col_k1[jb]
            visited += max(k1 - k0 + 1, 0)
            while k0 <= k1:  # the column's cells, _LANES at a time (whole vector stores; one
                un = np.uint64(n)  # array per loop, else they do not vectorise)
                for j in range(_LANES):
                    row_k[un + np.uint64(j)] = k0 + j
                for j in range(_LANES):
                    row_a[un + np.uint64(j)] = ca
                for j in range(_LANES):
                    row_b[un + np.uint64(j)] = cb
                m = min(k1 - k0 + 1, _LANES)
                n += m
                k0 += m
                if n > _BATCH - _LANES:
                    _generate(batch, n, rot, trans, field, grid, strip)
                    _scatter(batch, n, cross_u, cross_v, gf, gf_en)
                    n = 0
        ca += 1
    return ca, n


@nb.njit(parallel=True, fastmath=True, cache=True)
def splat_part(g, energy, strip_rows, rot, trans, field, grid, slab, state, cells, budget):
    """One call of :func:`splat_scatterers`: each strip not done splats up to ``budget`` more
    cells.  ``state`` (strips, 3) int64: per strip the next cell row, the cells pending in its batch
    (``cells[s]``, (strips, 3, _BATCH + _LANES) int32) and its phase (0 not started: its rows are
    zeroed first; 1 running; 2 done: its last batch splatted)."""
    field = ScattererField(*field)
    grid = BeamGrid(*grid)
    slab = SlabCells(*slab)
    n_strips = strip_rows.shape[0] - 1
    n_rows = g.shape[0] - n_strips
    n_cols = g.shape[1]
    gf = g.reshape(-1)
    gf_en = energy.reshape(-1)
    cross_u = np.float32(grid.cross_uv[0])
    cross_v = np.float32(grid.cross_uv[1])
    for s in nb.prange(n_strips):
        if state[s, _PHASE] != _DONE:
            strip = (strip_rows[s], strip_rows[s + 1], n_cols, n_rows + s)
            if state[s, _PHASE] == _NOT_STARTED:
                _zero_strip(g, energy, strip[0], strip[1], strip[3])
                state[s, _NEXT_ROW] = slab.lo[s, slab.axes[1]]
                state[s, _PHASE] = _RUNNING
            batch = _new_batch(cells[s])
            ca, n = _fill_rows(s, state[s, _NEXT_ROW], state[s, _PENDING], budget, batch, rot, trans, field, grid,
                               slab, strip, gf, gf_en)
            state[s, _NEXT_ROW] = ca
            if ca > slab.hi[s, slab.axes[1]]:
                if n > 0:
                    _generate(batch, n, rot, trans, field, grid, strip)
                    _scatter(batch, n, cross_u, cross_v, gf, gf_en)
                n = 0
                state[s, _PHASE] = _DONE
            state[s, _PENDING] = n
