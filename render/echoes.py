"""Reflector echoes (numba): strings, jaws and points sampled along their lines, each echo's PSF
added at every pixel of its window, with comet tails; the beam's direction and the carrier phase
at probe-plane points (linear and convex arrays).  The speckle background is ``usvs.render.speckle``
and the final per-pixel pass ``usvs.render.imaging``."""
from __future__ import annotations

from typing import NamedTuple

import numba as nb
import numpy as np

__all__ = ["EchoPoints", "EchoTails", "EchoView", "ReflectorLines", "add_point_echoes", "beam_direction", "echo_box",
           "echo_windows", "line_echo_points", "mean_range_phase"]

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
    """Point echoes for :func:`add_point_echoes`, one entry per point (arrays of shape (n,) unless said).

    Attributes
    ----------
    px, py : ndarray
        Pixel position (column, row; px).
    pu, pv : ndarray
        Beam-grid coordinates (samples).
    amp : ndarray
        Real amplitude.
    phase : ndarray
        Carrier phase (rad; ``-2 k r``, as the speckle's, so that an echo keeps its interference with
        the world-fixed speckle around it as the probe moves).
    half_win_px : ndarray, shape (n, 2)
        Half window (columns, rows; px).
    """

    px: np.ndarray
    py: np.ndarray
    pu: np.ndarray
    pv: np.ndarray
    amp: np.ndarray
    phase: np.ndarray
    half_win_px: np.ndarray


class EchoTails(NamedTuple):
    """Each point echo's comet tail down the beam (the rows, linear array), arrays of shape (n,).

    Attributes
    ----------
    n : ndarray of int
        Echoes in the tail.
    px, v : ndarray
        Their spacing in pixels (px) and in beam-grid samples.
    ratio : ndarray
        Each one's amplitude over the one above.
    phase : ndarray
        Each one's phase step from the one above (rad).
    """

    n: np.ndarray
    px: np.ndarray
    v: np.ndarray
    ratio: np.ndarray
    phase: np.ndarray


#: a point echo's PSF is evaluated out to exp(-q / 2) for q under this (6 sigma: below any dynamic range)
_PSF_EXTENT_SIGMA2 = 18.0


@nb.njit(cache=True)
def add_point_echoes(iq, map_u, map_v, inv_sigma, points, tails, separable):
    """Add point echoes, imaged through the Gaussian PSF, to the complex echo image (in one loop).

    Parameters
    ----------
    iq : ndarray, shape (H, 2W), float32
        The echo image, I and Q interleaved; added to in place.
    map_u, map_v : ndarray, shape (H, W)
        Beam-grid coordinates of every output pixel (samples).
    inv_sigma : (float, float)
        1 / PSF sigma in beam-grid samples, ``(inv_su, inv_sv)``.
    points, tails : EchoPoints, EchoTails
        The echoes and their comet tails down the rows (separable only); plain tuples are faster.
    separable : bool
        u depends on the column only, v on the row only (linear array): the PSF factors per point.

    Returns
    -------
    ndarray
        ``iq``.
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
    """Half sizes of the windows holding the PSF of echo points to ``n_sigma`` sigmas: the bounding
    box of the PSF ellipse (a convex array's is tilted by the beam angle and widened by the range).

    Parameters
    ----------
    xs, ys : ndarray, shape (n,)
        Probe-plane positions in F_s (m).
    linear : bool
        Linear array, else convex.
    apex_y_m : float
        Probe-frame y of the convex array's apex (m).
    sigma_lat : float
        Lateral PSF sigma: m for a linear array, rad for a convex one.
    sigma_ax : float
        Axial PSF sigma (m).
    n_sigma : float
        Window half size in sigmas.
    pixel_m : (float, float)
        ``(S_x, S_y)`` (m/px).

    Returns
    -------
    ndarray, shape (n, 2)
        Half sizes (columns, rows; px).
    """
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
    """Rows and columns of the image that echo points can touch, clipped to the image.

    Parameters
    ----------
    px, py : ndarray, shape (n,)
        Pixel positions (column, row; px).
    half : ndarray, shape (n, 2)
        Half windows (columns, rows; px).
    tail_n, tail_px : ndarray, shape (n,)
        Comet tails: ``tail_n`` echoes ``tail_px`` (px) apart down the rows.
    h, w : int
        Image rows and columns.
    box : ndarray of int, shape (4,)
        Output: ``r0, r1, c0, c1`` (written in place).
    """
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
    """Carrier phase ``-2 k r`` of echo points, ``r`` their amplitude-weighted mean range (``y`` from
    the transducer for a linear array, the distance from the apex for a convex one: as the
    scatterers' phase in ``usvs.render.speckle``).

    Parameters
    ----------
    xs, ys : ndarray, shape (n,)
        Probe-frame positions (m).
    amps : ndarray, shape (n,)
        Amplitudes (the weights).
    linear : bool
        Linear array, else convex.
    apex_y_m : float
        Probe-frame y of the range origin (m).
    two_k : float
        Two-way wavenumber ``2 k = 4 pi / lambda`` (rad/m).

    Returns
    -------
    float
        The phase (rad).
    """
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
    """Unit beam directions at probe-plane points: down the columns (linear), away from the apex (convex).

    Parameters
    ----------
    xs, ys : ndarray, shape (n,), float64
        Probe-plane positions in F_s (m).
    linear : bool
        Linear array, else convex.
    apex_y_m : float
        Probe-frame y of the convex array's apex (m).

    Returns
    -------
    bx, by : ndarray, shape (n,)
    """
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


class ReflectorLines(NamedTuple):
    """Straight reflectors (strings, jaws) as arrays, one entry per line (world frame F_0, m).

    Attributes
    ----------
    points, dirs : ndarray, shape (n, 3)
        A point of each line (m) and its unit direction.
    lengths : ndarray, shape (n,)
        Segment lengths (m; NaN: infinite).
    amp : ndarray, shape (n,)
        Echo amplitude factor (per metre of line at the beam's centre).
    offsets : ndarray, shape (n,)
        Echo offset up the beam (m; a thick cylinder's proximal surface).
    metal : ndarray of bool, shape (n,)
    reverb_count, reverb_spacing, reverb_ratio : ndarray, shape (n,)
        Metal's comet tail: echoes (int64), their spacing (m), each one's amplitude over the one above.
    """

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
    """What of a line :func:`line_echo_points` samples, and how.

    Attributes
    ----------
    half_thickness : float
        The slab ``|z_s| < half_thickness`` (m).
    extent : ndarray, shape (4,)
        The image ``(x0, x1, y0, y1)`` in F_s (m).
    margin : float
        Added around it (m).
    sigma_ip, sigma_el : float
        In-plane and elevation PSF scales (m).
    linear : bool
        Linear array, else convex with its apex at ``(0, apex_y_m)``.
    apex_y_m : float
        (m).
    two_k : float
        Two-way wavenumber (rad/m).
    """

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
    """Echo points of straight reflectors seen from the probe pose ``p_s = rot p_0 + trans``.

    Each line is sampled inside the slab ``|z_s| < half_thickness`` and the image ``extent`` plus
    ``margin`` (:func:`_line_span`), at steps whose images are <= 0.8 ``sigma_ip`` apart in the
    plane and whose elevations are <= 0.8 ``sigma_el`` apart (a sum of Gaussians spaced by 0.8
    sigma is flat to ~1e-13, Poisson summation); each sample weighs its length, the elevation
    profile and the directivity of a thin cylinder.  Each line's echo carries one carrier phase,
    that of its mean range (:func:`mean_range_phase`).

    Parameters
    ----------
    rot, trans : ndarray, shape (3, 3) and (3,)
        ``^sR_0``, ``^st_0`` (m): world to probe frame.
    lines : ReflectorLines
        Or a plain tuple of its fields (numba dispatches one 3x faster).
    amp_scale : float
        Multiplies every line's amplitude.
    view : EchoView
        Or a plain tuple of its fields.

    Returns
    -------
    xs, ys, amps, phases : ndarray, shape (n,)
        Probe-frame positions (m), amplitudes and carrier phases (rad).
    tails : ndarray, shape (n, 3)
        Per point its tail (count, spacing (m), ratio): left to :func:`add_point_echoes` for a linear
        array; expanded into points (count 0) for a convex one.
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
