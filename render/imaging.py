"""Per-pixel image-formation kernels (numba): reflector echoes through the PSF, and the final
gain / noise / envelope / log-compression pass."""
from __future__ import annotations

from typing import NamedTuple

import numba as nb
import numpy as np

__all__ = ["BModeOutput", "EchoPoints", "EchoTails", "EchoView", "PixelGains", "PixelMaps", "ReflectorLines",
           "add_point_echoes", "beam_direction", "echo_box", "echo_windows", "form_bmode", "form_bmode_linear",
           "line_echo_points", "log_table", "mean_range_phase", "psf_filter"]


@nb.njit(inline="always")
def _gaussian_run(out, k0, k1, d0, step, scale):
    """``out[k] = scale exp(-(d0 + (k - k0) step)^2 / 2)`` for k in [k0, k1) by the recurrence
    g_{k+1} = g_k a_k, a_{k+1} = a_k q (three exponentials instead of one per sample)."""
    g = scale * np.exp(-0.5 * d0 * d0)
    ak = np.exp(-d0 * step - 0.5 * step * step)
    q = np.exp(-step * step)
    for k in range(k0, k1):
        out[k] = g
        g *= ak
        ak *= q


class EchoPoints(NamedTuple):
    """Point echoes for :func:`add_point_echoes`, one entry per point: ``px, py`` its pixel
    position; ``pu, pv`` its beam-grid coordinates; ``amp`` its real amplitude and ``phase`` its
    carrier phase (rad; ``-2 k r``, as the speckle's, so that an echo keeps its interference with
    the world-fixed speckle around it as the probe moves); ``half_win_px`` (n, 2) its half window
    in pixels (cols, rows)."""

    px: np.ndarray
    py: np.ndarray
    pu: np.ndarray
    pv: np.ndarray
    amp: np.ndarray
    phase: np.ndarray
    half_win_px: np.ndarray


class EchoTails(NamedTuple):
    """Each point echo's comet tail down the beam (the rows, linear array): ``n`` echoes spaced by
    ``px`` pixels (``v`` beam-grid samples), each ``ratio`` of the one above and ``phase`` (rad)
    further in phase."""

    n: np.ndarray
    px: np.ndarray
    v: np.ndarray
    ratio: np.ndarray
    phase: np.ndarray


#: a point echo's PSF is evaluated out to exp(-q / 2) for q under this (6 sigma: below any dynamic range)
_PSF_EXTENT_SIGMA2 = 18.0


@nb.njit(cache=True)
def add_point_echoes(iq, map_u, map_v, inv_sigma, points, tails, separable):
    """Add point echoes ``points`` (:class:`EchoPoints`), imaged through the Gaussian PSF, to the
    complex echo image ``iq`` ((H, 2W) float32: I and Q interleaved).

    ``map_u, map_v``: beam-grid coordinates of every output pixel; ``inv_sigma = (inv_su,
    inv_sv)``: 1 / PSF sigma in beam-grid samples.  ``separable``: the maps are separable (linear
    array: u depends on the column only, v on the row only), so the PSF factors into one row and
    one column of exponentials per point; each point then also has its comet tail ``tails``
    (:class:`EchoTails`) down the beam (the rows): one lateral profile for the whole tail.  (Not
    separable: tails come as points, ``tails.n`` 0.)  The tuples may be plain (numba dispatches one
    3x faster than a named tuple); they are unpacked once, here (an array read out of a tuple in
    the loop over the points costs a reference count each time).  One loop: split into a helper
    per point (inlined, its arguments in tuples) it ran up to a tenth slower.
    """
    px, py, pu, pv, amp, phase, half_win_px = points
    tail_n, tail_px, tail_v, tail_ratio, tail_phase = tails
    inv_su, inv_sv = inv_sigma
    h = iq.shape[0]
    w = iq.shape[1] // 2
    fu = np.empty(w)
    fv_re = np.empty(h)
    fv_im = np.empty(h)
    run = np.empty(h)
    for i in range(px.shape[0]):
        n_t = tail_n[i] if separable else 0
        hw_c = half_win_px[i, 0]
        hw_r = half_win_px[i, 1]
        c0 = max(int(px[i] - hw_c), 0)
        c1 = min(int(px[i] + hw_c) + 1, w)
        r0 = max(int(py[i] - hw_r), 0)
        r1 = min(int(py[i] + n_t * tail_px[i] + hw_r) + 1, h)
        if c0 >= c1 or r0 >= r1:
            continue
        a_re = amp[i] * np.cos(phase[i])
        a_im = amp[i] * np.sin(phase[i])
        if separable:
            du = (map_u[r0, c0] - pu[i]) * inv_su
            _gaussian_run(fu, c0, c1, du, (map_u[r0, c0 + 1] - map_u[r0, c0]) * inv_su if c1 > c0 + 1 else 0.0, 1.0)
            dv_step = (map_v[r0 + 1, c0] - map_v[r0, c0]) * inv_sv if r1 > r0 + 1 else 0.0
            for r in range(r0, r1):
                fv_re[r] = 0.0
                fv_im[r] = 0.0
            s_re, s_im = a_re, a_im
            t_re = tail_ratio[i] * np.cos(tail_phase[i])
            t_im = tail_ratio[i] * np.sin(tail_phase[i])
            for j in range(n_t + 1):  # the echo, then its tail
                yj = py[i] + j * tail_px[i]
                rj0 = max(int(yj - hw_r), r0)
                rj1 = min(int(yj + hw_r) + 1, r1)
                if rj0 < rj1:
                    dv = (map_v[rj0, c0] - pv[i] - j * tail_v[i]) * inv_sv
                    _gaussian_run(run, rj0, rj1, dv, dv_step, 1.0)
                    for r in range(rj0, rj1):
                        fv_re[r] += s_re * run[r]
                        fv_im[r] += s_im * run[r]
                s_re, s_im = s_re * t_re - s_im * t_im, s_re * t_im + s_im * t_re
            for r in range(r0, r1):
                g_re = fv_re[r]
                g_im = fv_im[r]
                for c in range(c0, c1):
                    iq[r, 2 * c] += g_re * fu[c]
                    iq[r, 2 * c + 1] += g_im * fu[c]
        else:
            for r in range(r0, r1):
                for c in range(c0, c1):
                    du = (map_u[r, c] - pu[i]) * inv_su
                    dv = (map_v[r, c] - pv[i]) * inv_sv
                    q = du * du + dv * dv
                    if q < _PSF_EXTENT_SIGMA2:
                        e = np.exp(-0.5 * q)
                        iq[r, 2 * c] += a_re * e
                        iq[r, 2 * c + 1] += a_im * e
    return iq


@nb.njit(cache=True)
def echo_windows(xs, ys, linear, apex_y_m, sigma_lat, sigma_ax, n_sigma, pixel_m):
    """Half sizes (n, 2: columns, rows; px) of the windows holding the PSF of echo points at
    probe-plane ``xs, ys`` (m) to ``n_sigma`` sigmas: the bounding box of the PSF ellipse (axial
    ``sigma_ax`` m; lateral ``sigma_lat``: m for a linear array, rad for a convex one, whose PSF
    the beam angle tilts and the range widens).  ``pixel_m``: (S_x, S_y)."""
    n = xs.shape[0]
    out = np.empty((n, 2))
    for i in range(n):
        if linear:
            sx, sy = sigma_lat, sigma_ax
        else:
            dy = ys[i] - apex_y_m
            theta = np.arctan2(xs[i], dy)
            s_lat = sigma_lat * np.hypot(xs[i], dy)
            c, s = np.cos(theta), np.sin(theta)
            sx, sy = np.hypot(s_lat * c, sigma_ax * s), np.hypot(s_lat * s, sigma_ax * c)
        out[i, 0] = n_sigma * sx / pixel_m[0] + 1.0
        out[i, 1] = n_sigma * sy / pixel_m[1] + 1.0
    return out


@nb.njit(cache=True)
def echo_box(px, py, half, tail_n, tail_px, h, w, box):
    """``box`` (4,) := rows r0:r1, columns c0:c1 of the image that echo points at pixels
    ``px, py`` with half windows ``half`` (n, 2) and comet tails (``tail_n`` echoes ``tail_px``
    apart down the rows) can touch, clipped to the (h, w) image."""
    lo_c, lo_r, hi_c, hi_r = np.inf, np.inf, -np.inf, -np.inf
    for i in range(px.shape[0]):
        lo_c = min(lo_c, px[i] - half[i, 0])
        hi_c = max(hi_c, px[i] + half[i, 0])
        lo_r = min(lo_r, py[i] - half[i, 1])
        hi_r = max(hi_r, py[i] + tail_n[i] * tail_px[i] + half[i, 1])
    box[0] = min(max(int(np.floor(lo_r)) - 1, 0), h)
    box[1] = min(max(int(np.floor(hi_r)) + 2, 0), h)
    box[2] = min(max(int(np.floor(lo_c)) - 1, 0), w)
    box[3] = min(max(int(np.floor(hi_c)) + 2, 0), w)


@nb.njit(cache=True)
def mean_range_phase(xs, ys, amps, linear, apex_y_m, two_k):
    """Carrier phase ``-2 k r`` (rad) of echo points at probe-frame ``xs, ys`` (m): ``r`` their
    amplitude-weighted mean range (``y`` from the transducer for a linear array, the distance from
    the apex for a convex one: as the scatterers' phase in ``usvs.render.speckle``)."""
    wsum = 0.0
    wr = 0.0
    rsum = 0.0
    for i in range(xs.shape[0]):
        dy = ys[i] - apex_y_m
        r = dy if linear else np.hypot(xs[i], dy)
        wsum += amps[i]
        wr += amps[i] * r
        rsum += r
    r_mean = wr / wsum if wsum > 0.0 else rsum / max(xs.shape[0], 1)
    return -two_k * r_mean


@nb.njit(inline="always")
def _beam_dir(x, y, linear, apex_y_m):
    """Unit beam direction (x, y) at a probe-plane point: down the columns (linear array), away
    from the apex (convex)."""
    if linear:
        return 0.0, 1.0
    dy = y - apex_y_m
    r = max(np.hypot(x, dy), 1e-9)
    return x / r, dy / r


@nb.njit(cache=True)
def beam_direction(xs, ys, linear, apex_y_m):
    """Unit beam directions (bx, by) at probe-plane points ``xs, ys`` (m, 1-D float64)."""
    bx = np.empty_like(xs)
    by = np.empty_like(ys)
    for i in range(xs.shape[0]):
        bx[i], by[i] = _beam_dir(xs[i], ys[i], linear, apex_y_m)
    return bx, by


#: line samples' spacing in PSF sigmas (in the plane and in elevation; 1.25 would be as flat, 7e-6,
#: and 35 % cheaper, but moves the linear probe's string echoes by up to 1e-4 of their amplitude,
#: which was enough for `usvs calibrate --robot ur5` to lose its pose 11 to a merged sweep)
_LINE_STEP_SIGMA = 0.8
#: at most this many samples per line
_MAX_LINE_SAMPLES = 20000.0
#: psf_filter: the energy a sample's speckle is normalised by is at least this of the mean
_ENERGY_FLOOR = 1e-3
#: psf_filter's rows are split into this many chunks (threads take chunks)
_PSF_CHUNKS = 32


class ReflectorLines(NamedTuple):
    """Straight reflectors (strings, jaws) as arrays, one entry per line (world frame F_0, m).

    Line ``i``: through ``points[i]`` along the unit ``dirs[i]``, a segment of ``lengths[i]`` (NaN:
    infinite), echo amplitude factor ``amp[i]`` (per metre of line at the beam's centre), echo
    offset ``offsets[i]`` up the beam (a thick cylinder's proximal surface), ``metal[i]`` with
    ``reverb_count[i]`` comet-tail echoes ``reverb_spacing[i]`` (m) apart, each ``reverb_ratio[i]``
    of the one above."""

    points: np.ndarray  # (n, 3)
    dirs: np.ndarray  # (n, 3)
    lengths: np.ndarray  # (n,)
    amp: np.ndarray  # (n,)
    offsets: np.ndarray  # (n,)
    metal: np.ndarray  # (n,) bool
    reverb_count: np.ndarray  # (n,) int64
    reverb_spacing: np.ndarray  # (n,)
    reverb_ratio: np.ndarray  # (n,)


class EchoView(NamedTuple):
    """What of a line :func:`line_echo_points` samples, and how: the slab ``|z_s| <
    half_thickness``, the image ``extent`` (x0, x1, y0, y1) plus ``margin`` (m), the in-plane and
    elevation PSF scales ``sigma_ip, sigma_el`` (m), the array (``linear``, else convex with its
    apex at ``(0, apex_y_m)``) and the two-way wavenumber ``two_k`` (rad / m)."""

    half_thickness: float
    extent: np.ndarray
    margin: float
    sigma_ip: float
    sigma_el: float
    linear: bool
    apex_y_m: float
    two_k: float


@nb.njit(cache=True)
def _line_in_probe(rot, trans, point, direction):
    """A line's ``point`` and unit ``direction`` (world) in the probe frame (``p_s = rot p_0 + trans``)."""
    m = np.empty(3)
    u = np.empty(3)
    for a in range(3):
        m[a] = rot[a, 0] * point[0] + rot[a, 1] * point[1] + rot[a, 2] * point[2] + trans[a]
        u[a] = rot[a, 0] * direction[0] + rot[a, 1] * direction[1] + rot[a, 2] * direction[2]
    return m, u


@nb.njit(cache=True)
def _line_span(m, u, length, view):
    """The run ``[lo, hi]`` (m along the line from ``m``, direction ``u``, probe frame) inside the
    slab and the image area plus the margin, and the segment ``[0, length]`` (NaN: infinite);
    ``hi <= lo``: none."""
    lo, hi = -np.inf, np.inf
    if abs(u[2]) > 1e-12:
        s1 = (-view.half_thickness - m[2]) / u[2]
        s2 = (view.half_thickness - m[2]) / u[2]
        lo, hi = min(s1, s2), max(s1, s2)
    elif abs(m[2]) > view.half_thickness:
        return 1.0, 0.0
    for a in range(2):  # clip to the image area plus a margin (a line lying in the slab is seen where it lies)
        b_lo = view.extent[2 * a] - view.margin
        b_hi = view.extent[2 * a + 1] + view.margin
        if abs(u[a]) > 1e-12:
            a1 = (b_lo - m[a]) / u[a]
            a2 = (b_hi - m[a]) / u[a]
            lo, hi = max(lo, min(a1, a2)), min(hi, max(a1, a2))
        elif not b_lo <= m[a] <= b_hi:
            return 1.0, 0.0
    if not np.isnan(length):
        lo, hi = max(lo, 0.0), min(hi, length)
    return lo, hi


@nb.njit(cache=True)
def _sample_line(m, u, run, amp, offset, view, xs, ys, amps):
    """Samples ``k = 0 .. n - 1`` of a line's run ``run = (lo, hi, n)`` (m along the line from
    ``m``, direction ``u``: :func:`_line_in_probe`)
    into ``xs, ys, amps`` (probe-frame m; amplitude ``amp`` per metre times the sample's length,
    the elevation profile and the directivity), each moved ``offset`` up the beam; returns the
    beam directions at the samples."""
    lo, hi, n = run
    span = hi - lo
    ds = span / n
    bx = np.empty(n)
    by = np.empty(n)
    for j in range(n):
        s = lo + ((j + 0.5) * span) / n
        x = m[0] + s * u[0]
        y = m[1] + s * u[1]
        z = m[2] + s * u[2]
        bx[j], by[j] = _beam_dir(x, y, view.linear, view.apex_y_m)
        directivity = np.sqrt(max(1.0 - (u[0] * bx[j] + u[1] * by[j]) ** 2, 0.0))
        amps[j] = amp * ds * np.exp(-z**2 / (2 * view.sigma_el**2)) * directivity
        xs[j] = x - offset * bx[j]
        ys[j] = y - offset * by[j]
    return bx, by


@nb.njit(cache=True)
def line_echo_points(rot, trans, lines, amp_scale, view):
    """Echo points of straight reflectors ``lines`` (:class:`ReflectorLines`, their amplitudes
    times ``amp_scale``) seen from ``p_s = rot p_0 + trans``; ``view``: :class:`EchoView`.  Both
    may be plain tuples of their fields (numba dispatches one 3x faster than a named tuple).

    Each line is sampled inside the slab ``|z_s| < half_thickness`` and the image ``extent`` plus
    ``margin`` (:func:`_line_span`), at steps whose images are <= 0.8 ``sigma_ip`` apart in the
    plane and whose elevations are <= 0.8 ``sigma_el`` apart (a sum of Gaussians spaced by 0.8
    sigma is flat to ~1e-13, Poisson summation); each sample weighs its length, the elevation
    profile and the directivity of a thin cylinder (the part of the beam normal to its axis).  Each
    line's echo carries one carrier phase, that of its mean range (:func:`mean_range_phase`).
    Returns probe-frame ``x, y`` (m), amplitudes, phases (rad) and per point its tail (count,
    spacing (m), ratio): left to :func:`add_point_echoes` for a linear array, expanded into points
    (count 0) for a convex one.
    """
    # the tuple's arrays read out once (see add_point_echoes)
    points, dirs, lengths, amp, offsets, metal, reverb_count, reverb_spacing, reverb_ratio = lines
    view = EchoView(*view)
    n_l = points.shape[0]
    s_lo = np.empty(n_l)
    s_hi = np.empty(n_l)
    n_s = np.zeros(n_l, np.int64)
    total = 0
    for i in range(n_l):
        m, u = _line_in_probe(rot, trans, points[i], dirs[i])
        lo, hi = _line_span(m, u, lengths[i], view)
        if not hi > lo:
            continue
        step = _LINE_STEP_SIGMA * min(view.sigma_ip / max(np.hypot(u[0], u[1]), 1e-9),
                                      view.sigma_el / max(abs(u[2]), 1e-9))
        n = int(min(max(np.ceil((hi - lo) / step), 1.0), _MAX_LINE_SAMPLES))
        s_lo[i], s_hi[i], n_s[i] = lo, hi, n
        total += n * (1 + (reverb_count[i] if metal[i] and not view.linear else 0))
    xs = np.empty(total)
    ys = np.empty(total)
    amps = np.empty(total)
    phases = np.empty(total)
    tails = np.zeros((total, 3))
    k = 0
    for i in range(n_l):
        n = n_s[i]
        if n == 0:
            continue
        m, u = _line_in_probe(rot, trans, points[i], dirs[i])
        bx, by = _sample_line(m, u, (s_lo[i], s_hi[i], n), amp_scale * amp[i], offsets[i], view,
                              xs[k:k + n], ys[k:k + n], amps[k:k + n])
        phase = mean_range_phase(xs[k:k + n], ys[k:k + n], amps[k:k + n], view.linear, view.apex_y_m, view.two_k)
        phases[k:k + n] = phase
        if metal[i] and view.linear:
            tails[k:k + n, 0] = reverb_count[i]
            tails[k:k + n, 1] = reverb_spacing[i]
            tails[k:k + n, 2] = reverb_ratio[i]
        base = k
        k += n
        if metal[i] and not view.linear:  # reverberation: a comet tail of echoes along the beam, below it
            for e in range(1, reverb_count[i] + 1):
                d = e * reverb_spacing[i]
                for j in range(n):
                    xs[k + j] = xs[base + j] + d * bx[j]
                    ys[k + j] = ys[base + j] + d * by[j]
                    amps[k + j] = amps[base + j] * reverb_ratio[i] ** e
                    phases[k + j] = phase - view.two_k * d
                k += n
    return xs, ys, amps, phases, tails


def log_table(scale: float, offset: float) -> np.ndarray:
    """8-bit log compression as a table over the top 16 bits of a float32 intensity ``e2``.

    ``gray = clip(scale/2 ln(e2) + offset, 0, 255)``; 7 mantissa bits leave a relative step of
    2^-7 in e2, i.e. 0.034 dB: far below one gray level for any dynamic range over 9 dB.
    """
    bits = (np.arange(1 << 16, dtype=np.uint32) << 16) | np.uint32(0x8000)  # bucket centres
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        e2 = bits.view(np.float32).astype(np.float64)
        g = 0.5 * scale * np.log(np.where(np.isfinite(e2) & (e2 > 0), e2, 1e-45)) + offset
    return np.clip(np.round(g), 0, 255).astype(np.uint8)


@nb.njit(inline="always")
def _taps(k, x, offset, stride):
    """``sum_t k[t] x[offset + stride t]`` for a kernel tuple ``k`` (unrolled: its length is a
    compile-time constant)."""
    s = np.float32(0.0)
    for t in range(len(k)):
        s += k[t] * x[offset + stride * t]
    return s


@nb.njit(inline="always")
def _axial(k, src, r0, out, offset):
    """``out[offset + q] = sum_t k[t] src[r0 + t, q]`` for every column ``q`` of ``src``: the axial
    taps, one tap (one contiguous grid row) at a time (each a plain vectorised multiply-add; summing
    each sample's taps in turn, across rows, was ~15 % slower here)."""
    n = src.shape[1]
    o = out[offset:offset + n]
    row = src[r0]
    k0 = k[0]
    for q in range(n):
        o[q] = k0 * row[q]
    for t in range(1, len(k)):
        row = src[r0 + t]
        kt = k[t]
        for q in range(n):
            o[q] += kt * row[q]


@nb.njit(parallel=True, fastmath=True, cache=True)
def psf_filter(g_iq, g_en, k_lat, k_ax, k_lat2, k_ax2, energy_mean, normalise, f_iq, f_en, row_lo, row_hi):
    """In-plane PSF of the splatted beam grid, and the speckle normalisation, of the grid rows
    ``row_lo .. row_hi - 1`` (each row is independent of the others: the caller goes through a
    large grid in parts, so that it sees signals between them).

    ``g_iq, f_iq``: the complex echo as interleaved float32 (rows, 2 cols) (a complex64 grid
    viewed as float32); ``g_en, f_en``: the energy, float32 (rows, cols).  Kernels: tuples of
    float32 taps (odd length), the squares ``k_*2`` for the energy.
    ``f = k_ax (x) k_lat * g`` (separable, zero outside the grid; lateral kernel along the
    columns, axial along the rows) for the echo; the energy with the squared kernels.
    ``normalise``: then ``f_iq *= sqrt(energy_mean / f_en)``: conditional on the scatterer
    positions the filtered echo is circular Gaussian with variance ``f_en`` (the w^2-weighted
    scatterer count seen through |PSF|^2); dividing by its square root leaves circular Gaussian
    speckle of constant variance: fully developed (Rayleigh) speckle whatever the scatterer
    density, with the grain and the world-fixed pattern unchanged.  The filtered energy is written
    to ``f_en`` only when not normalising (the renderer's calibration of the mean energy reads it).
    Kernels as tuples (the tap loops unroll); the lateral pass sums each sample's taps directly
    (accumulating one tap at a time over the row was 1.3x slower), the axial pass one grid row at a
    time (:func:`_axial`).
    """
    rows, cols = g_en.shape
    hl = len(k_lat) // 2
    ha = len(k_ax) // 2
    sm = np.float32(np.sqrt(energy_mean))
    floor = np.float32(_ENERGY_FLOOR * energy_mean)
    n_part = row_hi - row_lo
    n_chunks = min(n_part, _PSF_CHUNKS)
    for ch in nb.prange(n_chunks):
        v_iq = np.zeros(2 * (cols + 2 * hl), np.float32)  # one row after the axial pass, zero-padded
        v_en = np.zeros(cols + 2 * hl, np.float32)
        s_en = np.empty(cols, np.float32)  # the energy row when only the normalised echo is kept
        # rows near the grid's ends read a zero-padded copy of their axial neighbourhood
        pad_iq = np.zeros((2 * ha + 1, 2 * cols), np.float32)
        pad_en = np.zeros((2 * ha + 1, cols), np.float32)
        for r in range(row_lo + (ch * n_part) // n_chunks, row_lo + ((ch + 1) * n_part) // n_chunks):
            if ha <= r < rows - ha:
                src_iq, src_en, r0 = g_iq, g_en, r - ha
            else:
                for t in range(2 * ha + 1):
                    rr = r + t - ha
                    inside = 0 <= rr < rows
                    for q in range(2 * cols):
                        pad_iq[t, q] = g_iq[rr, q] if inside else 0.0
                    for q in range(cols):
                        pad_en[t, q] = g_en[rr, q] if inside else 0.0
                src_iq, src_en, r0 = pad_iq, pad_en, 0
            _axial(k_ax, src_iq, r0, v_iq, 2 * hl)
            _axial(k_ax2, src_en, r0, v_en, hl)
            o_iq = f_iq[r]
            o_en = s_en if normalise else f_en[r]
            for q in range(2 * cols):
                o_iq[q] = _taps(k_lat, v_iq, q, 2)
            for q in range(cols):
                o_en[q] = _taps(k_lat2, v_en, q, 1)
            if normalise:
                for c in range(cols):
                    g = sm / np.sqrt(max(o_en[c], floor))
                    o_iq[2 * c] *= g
                    o_iq[2 * c + 1] *= g
    return f_iq


class PixelMaps(NamedTuple):
    """Where each output pixel reads the beam grid: the upper left grid sample ``row0, col0`` and
    the fractional offsets ``frac_row, frac_col`` (all (H, W) for :func:`form_bmode`; for
    :func:`form_bmode_linear` the rows' (H,) and the columns' (W,))."""

    row0: np.ndarray
    col0: np.ndarray
    frac_row: np.ndarray
    frac_col: np.ndarray


class PixelGains(NamedTuple):
    """Per-pixel gains of :func:`form_bmode` (float32, (H, W); ``echo, noise`` (H,) for
    :func:`form_bmode_linear`): ``speckle`` the interpolation gain x acoustic shadows, ``echo``
    attenuation and TGC, ``noise`` TGC on the electronic noise."""

    speckle: np.ndarray
    echo: np.ndarray
    noise: np.ndarray


class BModeOutput(NamedTuple):
    """What :func:`form_bmode` writes, and how: ``img`` (H, W) uint8 ``= table[bits(e2) >> 16]``
    (see :func:`log_table`) inside ``fov`` (uint8 0 / 1), ``e2`` (H, W) float32 the intensity."""

    table: np.ndarray
    fov: np.ndarray
    img: np.ndarray
    e2: np.ndarray


@nb.njit(inline="always")
def _pixel_echo(f_iq, r, c, row0, col0, frac_row, frac_col, level, speckle_gain, echo_gain, noise_re, noise_im,
                noise_gain, refl_re, refl_im):
    """The echo (I, Q) of output pixel (r, c) for :func:`form_bmode`, ``refl_*`` its reflector echo.

    Its arguments stay flat (the fields of :func:`form_bmode`'s tuples): passed as tuples into the
    parallel loop, they changed the instructions LLVM chose and a few pixels' last bits."""
    one = np.float32(1.0)
    i = row0[r, c]
    q = 2 * col0[r, c]
    a = frac_col[r, c]
    b = frac_row[r, c]
    sre = (one - b) * ((one - a) * f_iq[i, q] + a * f_iq[i, q + 2]) + b * ((one - a) * f_iq[i + 1, q] + a * f_iq[i + 1, q + 2])
    sim = (one - b) * ((one - a) * f_iq[i, q + 1] + a * f_iq[i, q + 3]) + b * ((one - a) * f_iq[i + 1, q + 1] + a * f_iq[i + 1, q + 3])
    eg = echo_gain[r, c]
    ng = noise_gain[r, c]
    g = level * speckle_gain[r, c] * eg
    return sre * g + refl_re * eg + noise_re[r, c] * ng, sim * g + refl_im * eg + noise_im[r, c] * ng


@nb.njit(parallel=True, fastmath=True, cache=True)
def form_bmode(f_iq, maps, level, gains, noise, refl, refl_box, out, row_lo, row_hi):
    """Scan conversion, gains, noise, envelope and log compression in one pass over the output pixels.

    Per output pixel (r, c) (all maps (H, W), C-contiguous): the speckle ``f_iq`` (beam grid,
    normalised; interleaved I, Q float32 (rows, 2 cols)) is read bilinearly where ``maps``
    (:class:`PixelMaps`) say; ``echo = (speckle level gains.speckle + refl) gains.echo + noise
    gains.noise`` (:class:`PixelGains`) with ``level`` the medium's scatterer level (linear),
    ``noise = (re, im)`` the electronic noise, ``refl`` the complex reflector echoes ((H, 2W)
    float32, I and Q interleaved; non-zero only inside ``refl_box`` = (r0, r1, c0, c1), reset to
    0 as read); ``out.e2 = |echo|^2`` and ``out.img`` its log compression (:class:`BModeOutput`),
    0 outside the field of view; of the output rows ``row_lo .. row_hi - 1`` (each row is
    independent: the caller goes through a large frame in parts).  :func:`form_bmode_linear` is the same for a linear array, whose
    maps and gains are separable.  The tuples (plain or named) are unpacked before the parallel
    loop (see :func:`_pixel_echo`).
    """
    row0, col0, frac_row, frac_col = maps
    speckle_gain, echo_gain, noise_gain = gains
    noise_re, noise_im = noise
    table, fov, out_img, out_e2 = out
    w = out_img.shape[1]
    bits = out_e2.view(np.uint32)
    level = np.float32(level)
    zero = np.float32(0.0)
    for r in nb.prange(row_lo, row_hi):
        for c in range(w):
            x, y = _pixel_echo(f_iq, r, c, row0, col0, frac_row, frac_col, level, speckle_gain, echo_gain, noise_re,
                               noise_im, noise_gain, zero, zero)
            out_e2[r, c] = x * x + y * y
        if refl_box[0] <= r < refl_box[1]:  # reflector echoes: add them before the envelope
            for c in range(refl_box[2], refl_box[3]):
                if refl[r, 2 * c] != 0.0 or refl[r, 2 * c + 1] != 0.0:
                    x, y = _pixel_echo(f_iq, r, c, row0, col0, frac_row, frac_col, level, speckle_gain, echo_gain,
                                       noise_re, noise_im, noise_gain, refl[r, 2 * c], refl[r, 2 * c + 1])
                    refl[r, 2 * c] = 0.0
                    refl[r, 2 * c + 1] = 0.0
                    out_e2[r, c] = x * x + y * y
        for c in range(w):
            out_img[r, c] = table[bits[r, c] >> 16] * fov[r, c]
    return out_img


@nb.njit(inline="always")
def _linear_pixel_e2(l_iq, r, c, col0, frac_col, level_gain, speckle_gain, noise_re, noise_im, noise_gain, refl_re,
                     refl_im):
    """``|echo|^2`` of output pixel (r, c) for :func:`form_bmode_linear`: ``l_iq`` its row of the
    grid (I, Q interleaved), ``level_gain`` the medium level x the row's echo gain, ``refl_*`` the
    reflector echo there (with its echo gain).  Flat arguments, as :func:`_pixel_echo`'s."""
    q = 2 * col0[c]
    a = frac_col[c]
    g = level_gain * speckle_gain[r, c]
    x = ((np.float32(1.0) - a) * l_iq[q] + a * l_iq[q + 2]) * g + refl_re + noise_re[r, c] * noise_gain
    y = ((np.float32(1.0) - a) * l_iq[q + 1] + a * l_iq[q + 3]) * g + refl_im + noise_im[r, c] * noise_gain
    return x * x + y * y


@nb.njit(parallel=True, fastmath=True, cache=True)
def form_bmode_linear(f_iq, maps, level, gains, noise, refl, refl_box, out, row_lo, row_hi):
    """:func:`form_bmode` for a linear array: the grid row and the gains depend on the pixel row
    only (``maps.row0, maps.frac_row, gains.echo, gains.noise``: (H,)), the grid column on the
    pixel column only (``maps.col0, maps.frac_col``: (W,)); each output row first interpolates its
    two grid rows.  The tuples are unpacked before the parallel loop (read inside it, they made the
    kernel about 1.3x slower in an A/B run)."""
    row0, col0, frac_row, frac_col = maps
    speckle_gain, echo_gain, noise_gain = gains
    noise_re, noise_im = noise
    table, fov, out_img, out_e2 = out
    w = out_img.shape[1]
    n_iq = f_iq.shape[1]
    bits = out_e2.view(np.uint32)
    level = np.float32(level)
    zero = np.float32(0.0)
    for r in nb.prange(row_lo, row_hi):
        i = row0[r]
        b = frac_row[r]
        eg = echo_gain[r]
        ng = noise_gain[r]
        l_iq = np.empty(n_iq, np.float32)  # the two grid rows interpolated to this pixel row
        for q in range(n_iq):
            l_iq[q] = (np.float32(1.0) - b) * f_iq[i, q] + b * f_iq[i + 1, q]
        for c in range(w):
            out_e2[r, c] = _linear_pixel_e2(l_iq, r, c, col0, frac_col, level * eg, speckle_gain, noise_re, noise_im,
                                            ng, zero, zero)
        if refl_box[0] <= r < refl_box[1]:  # recompute the pixels under reflector echoes with them added
            for c in range(refl_box[2], refl_box[3]):
                if refl[r, 2 * c] != 0.0 or refl[r, 2 * c + 1] != 0.0:  # (the box is mostly empty)
                    out_e2[r, c] = _linear_pixel_e2(l_iq, r, c, col0, frac_col, level * eg, speckle_gain, noise_re,
                                                    noise_im, ng, refl[r, 2 * c] * eg, refl[r, 2 * c + 1] * eg)
                    refl[r, 2 * c] = 0.0
                    refl[r, 2 * c + 1] = 0.0
        for c in range(w):
            out_img[r, c] = table[bits[r, c] >> 16] * fov[r, c]
    return out_img
