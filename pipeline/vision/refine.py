"""Sub-pixel refinement of one blob (numba kernels behind :func:`usvs.pipeline.vision.detect.detect_blobs`).

All positions in pixels of the (cropped) frame: ``x`` column, ``y`` row, pixel centres at integers.
``f``: the 8-bit frame as float32, ``s``: it Gaussian-filtered at the speckle grain, ``mu``: the
local background (median of ``s``), all (rows, cols).  Gray levels map to dB through the
scanner's log compression: ``dynamic_range_db / 255`` dB per gray level.
"""
from __future__ import annotations

from typing import NamedTuple

import cv2
import numba as nb
import numpy as np

__all__ = ["BlobParams", "refine_blob", "arc_centroid", "HWHM_PER_SIGMA", "MIN_GRAIN_PX", "ARC_WINDOW_FACTOR"]

#: a Gaussian's half width at half maximum over its sigma, sqrt(2 ln 2) (to the 4 decimals the
#: detector was tuned with)
HWHM_PER_SIGMA = 1.1774
#: floor of the speckle grain sigma (px): a grain is never taken finer than this
MIN_GRAIN_PX = 0.5
#: a blob longer along the beam than this many grains may be echoes stacked along it (or a tail)
LONG_BLOB_GRAINS = 6.0
#: an echo's half width at half maximum along the beam is taken at least this (px)
MIN_HALF_WIDTH_PX = 1.0
#: a rival behind a dip under this many times ``dip_grey``, as bright as the blob, is another
#: maximum of the same echo
AMBIGUOUS_DIP_FACTOR = 2.0
#: the variance of a uniform distribution of width d is d^2 / 12 (pixel quantisation, an extent
#: known only to lie within d)
UNIFORM_VARIANCE_DIVISOR = 12.0
#: an axial valley from noise along a bright echo: 5 sigma of its dB wander (8.7 eps dB, eps the
#: background's amplitude over the echo's) ...
VALLEY_NOISE_DB = 43.4
#: ... taken up to this (a contrast of 17 dB); fainter blobs' valleys are the background's own
VALLEY_MAX_DB = 6.0
#: a comet tail's first echo rises within this many half widths (tails measured <= 3.5, a string
#: lying along the beam >= 4): below it the leading edge places the echo, fully at one half width less
TAIL_RISE_HALF_WIDTHS = 4.0
#: a blob whose brightest raw pixel reaches this grey level is saturated
SATURATED_GREY = 254.5
#: the peak fit's window: a Gaussian this many speckle grains wide (sigma) per axis around the
#: centroid (measured on ``usvs bench track``'s 20 dB echoes over 30 speckle seeds: 0.147 px RMS
#: at 0.5 against 0.185 at 0.75, 0.226 at 1 and 0.253 for the tapered centroid alone; the nearer
#: the peak, the more the echo outshines the speckle under it)
PEAK_FIT_GRAINS = 0.5
#: the fitted peak is taken within this many px of the centroid (farther: a flat or saddle-shaped
#: top, e.g. a string's crest lying in the plane: the centroid stays)
PEAK_FIT_MAX_SHIFT_PX = 1.0
#: pixels of the peak fit: the window's centre +- this many px per axis (beyond 4 window sigmas
#: at 0.5 grain of a grain <= 2 px, a weight under 3e-4)
_PEAK_FIT_REACH_PX = 4
#: the polar peak fit (:func:`_polar_peak_fit`) takes the pixels within this many window sigmas,
#: at most this far (px) ...
_POLAR_FIT_REACH_SIGMAS = 4.0
_POLAR_FIT_MAX_REACH_PX = 40
#: ... and its maximum within this many window sigmas of the centroid
_POLAR_SHIFT_PER_SIGMA = 1.0
#: guard against a division by zero
_TINY = 1e-30


class BlobParams(NamedTuple):
    """Parameters of :func:`refine_blob` (pixels and grey levels; see its docstring)."""

    reach: int  # rival maxima within this many px in x and y count
    win: int  # half size of the blob's window (px)
    region_grey: float  # a blob's pixels are within this of its peak
    gx: float  # speckle grain sigma (x, y), px
    gy: float
    step_grey: float  # the axial valley that cuts a long blob, and a tail's decay
    dynamic_range_db: float  # the scanner's log compression over 255 grey levels
    dip_grey: float  # a dip this deep between two maxima makes them two blobs
    metal: bool  # the features are metal echoes (comet tails: the first echo by its leading edge)
    taper_grey: float  # a pixel's weight ramps up from 0 over this much above the region's edge
    apex_x: float = np.nan  # a convex array's apex (x, y) px: the peak fit in its polar geometry (NaN: none)
    apex_y: float = np.nan
    arc_grain_rad: float = np.nan  # its speckle grain sigma along the arc (rad) and along the beam (px)
    beam_grain_px: float = np.nan


@nb.njit(cache=True)
def _dip_depth(s, x0, y0, x1, y1) -> float:
    """How far ``s`` falls below the lower of two maxima on the segment between them (>= 0): by
    ``dip`` or more, they are two blobs, not one."""
    n = max(abs(x1 - x0), abs(y1 - y0))
    if n < 2:
        return 0.0
    top = min(s[y0, x0], s[y1, x1])
    lo = top
    for k in range(n + 1):
        lo = min(lo, s[y0 + (k * (y1 - y0) + n // 2) // n, x0 + (k * (x1 - x0) + n // 2) // n])
    return top - lo


@nb.njit(cache=True)
def _axial_segment(prof, at, step):
    """The run ``[lo, hi)`` of an axial profile containing index ``at``, the profile cut at every
    valley it falls into by ``step`` from a peak and climbs out of by ``step`` (echoes stacked
    along the beam, each with its tail)."""
    lo = 0
    peak = valley = prof[0]
    valley_i = 0
    for i in range(1, prof.shape[0]):
        v = prof[i]
        if v < valley:
            valley, valley_i = v, i
        if peak - valley >= step and v - valley >= step:  # fell and climbed back: a new echo starts
            if valley_i > at:
                return lo, valley_i
            lo = valley_i
            peak = valley = v
            valley_i = i
        elif v > peak and peak - valley < step:  # no valley of note yet: the peak moves up
            peak = valley = v
            valley_i = i
    return lo, prof.shape[0]


@nb.njit(cache=True)
def _tail_edge(f, x, y_first, bg, per_neper, reach):
    """Row of the leading edge of a comet tail's first echo (at row ``y_first`` of column ``x``),
    or -1: up the column the linear amplitude over the background ``bg`` falls through half its
    value at ``y_first``.  The echoes under the first would pull a centroid down the beam; the
    edge plus one echo half width is the first echo's centre."""
    half = 0.5 * (np.exp(f[y_first, x] * per_neper) - bg)
    if not half > 0.0:
        return -1.0
    a_hi = 2.0 * half
    for y in range(y_first - 1, max(y_first - reach, 0) - 1, -1):
        a = np.exp(f[y, x] * per_neper) - bg
        if a < half:
            return y + 1 - (a_hi - half) / max(a_hi - a, _TINY)
        a_hi = a
    return -1.0


@nb.njit(cache=True)
def _separating_rivals(s, xc, yc, rivals_x, rivals_y, p):
    """The rival maxima (``rx, ry``) that ``s`` separates from the blob at (xc, yc) by a dip of
    ``p.dip_grey`` (and, when as bright as the blob's region, of ``AMBIGUOUS_DIP_FACTOR`` times
    that), and the covariance ``(xx, xy, yy)`` that the rivals behind a shallower dip add: another
    maximum of the same echo (noise bumps along a long echo, or two echoes touching), whose pixels
    stay in the blob and whose extent towards it is uncertain: ``(d^2 / 12) u u^T``, d the distance
    to it along u."""
    peak = s[yc, xc]
    rx = np.empty(rivals_x.shape[0], np.int64)
    ry = np.empty(rivals_x.shape[0], np.int64)
    n_riv = 0
    ambig_xx = ambig_xy = ambig_yy = 0.0
    for k in range(rivals_x.shape[0]):
        dx_k, dy_k = rivals_x[k] - xc, rivals_y[k] - yc
        if abs(dx_k) > p.reach or abs(dy_k) > p.reach or (dx_k == 0 and dy_k == 0):
            continue  # too far to matter, or this maximum itself
        depth = _dip_depth(s, xc, yc, rivals_x[k], rivals_y[k])
        if depth < p.dip_grey:
            continue
        if depth < AMBIGUOUS_DIP_FACTOR * p.dip_grey and s[rivals_y[k], rivals_x[k]] >= peak - p.region_grey:
            ux, uy = float(rivals_x[k] - xc), float(rivals_y[k] - yc)
            ambig_xx += ux * ux / UNIFORM_VARIANCE_DIVISOR
            ambig_xy += ux * uy / UNIFORM_VARIANCE_DIVISOR
            ambig_yy += uy * uy / UNIFORM_VARIANCE_DIVISOR
            continue
        rx[n_riv] = rivals_x[k]
        ry[n_riv] = rivals_y[k]
        n_riv += 1
    return rx[:n_riv], ry[:n_riv], (ambig_xx, ambig_xy, ambig_yy)


@nb.njit(cache=True)
def _blob_mask(s, xc, yc, box, region_grey, grain, rx, ry):
    """Pixels of the window ``box = (x0, y0, rows, cols)`` within ``region_grey`` of the peak
    (xc, yc) of ``s`` and nearer to it, in grain units ``grain = (gx, gy)``, than to any rival
    ``rx, ry``."""
    x0, y0, ph, pw = box
    gxx, gyy = grain
    peak = s[yc, xc]
    mask = np.zeros((ph, pw), np.bool_)
    for r in range(ph):
        for c in range(pw):
            if s[y0 + r, x0 + c] < peak - region_grey:
                continue
            own = ((x0 + c - xc) / gxx) ** 2 + ((y0 + r - yc) / gyy) ** 2
            ok = True
            for k in range(rx.shape[0]):
                if own > ((x0 + c - rx[k]) / gxx) ** 2 + ((y0 + r - ry[k]) / gyy) ** 2:
                    ok = False
                    break
            mask[r, c] = ok
    return mask


@nb.njit(cache=True)
def _connected_component(mask, r_start, c_start):
    """The 8-connected component of ``mask`` holding (r_start, c_start) (a pixel of it)."""
    ph, pw = mask.shape
    region = np.zeros((ph, pw), np.bool_)
    stack = np.empty(ph * pw, np.int64)
    region[r_start, c_start] = True
    stack[0] = r_start * pw + c_start
    top = 1
    while top > 0:
        top -= 1
        q = stack[top]
        r0, c0 = q // pw, q % pw
        for dr in range(-1, 2):
            for dc in range(-1, 2):
                r, c = r0 + dr, c0 + dc
                if 0 <= r < ph and 0 <= c < pw and mask[r, c] and not region[r, c]:
                    region[r, c] = True
                    stack[top] = r * pw + c
                    top += 1
    return region


@nb.njit(cache=True)
def _row_span(region):
    """First and last row of ``region`` holding a pixel of it."""
    ph, pw = region.shape
    row_lo, row_hi = ph, -1
    for r in range(ph):
        for c in range(pw):
            if region[r, c]:
                row_lo = min(row_lo, r)
                row_hi = max(row_hi, r)
                break
    return row_lo, row_hi


@nb.njit(cache=True)
def _keep_rows(region, lo, hi):
    """Clear the rows of ``region`` outside ``[lo, hi)``."""
    for r in range(region.shape[0]):
        if r < lo or r >= hi:
            region[r, :] = False


@nb.njit(cache=True)
def _axial_profile(f, region, x0, y0, row_lo, row_hi):
    """The brightest raw pixel of ``region`` (window at column ``x0``, row ``y0`` of ``f``) in each
    of its rows ``row_lo .. row_hi``."""
    pw = region.shape[1]
    prof = np.full(row_hi - row_lo + 1, -np.inf)
    for r in range(row_lo, row_hi + 1):
        for c in range(pw):
            if region[r, c] and f[y0 + r, x0 + c] > prof[r - row_lo]:
                prof[r - row_lo] = f[y0 + r, x0 + c]
    return prof


@nb.njit(cache=True)
def _valley_grey(contrast_grey, per_neper, grey_per_db, step_grey):
    """The axial valley (grey levels) that cuts a long blob ``contrast_grey`` over its background: along a
    bright echo, a valley deeper than its background (noise, speckle) makes (``VALLEY_NOISE_DB``
    eps, eps the background's amplitude over the echo's, up to ``VALLEY_MAX_DB``); a fainter blob
    (eps larger) is cut at ``step_grey`` again by ``2 VALLEY_MAX_DB`` - that: its valleys are the
    background's own, and a long faint blob is an echo merged with speckle grains."""
    wander = VALLEY_NOISE_DB * np.exp(-contrast_grey * per_neper)
    return max(step_grey, (wander if wander <= VALLEY_MAX_DB else 2.0 * VALLEY_MAX_DB - wander) * grey_per_db)


@nb.njit(cache=True)
def _first_echo(prof, step_grey):
    """Index in an axial profile of a comet tail's first echo: its maximum before the profile first
    falls ``step_grey`` below it."""
    best = 0
    for i in range(1, prof.shape[0]):
        if prof[i] > prof[best]:
            best = i
        elif prof[i] < prof[best] - step_grey:
            break
    return best


@nb.njit(cache=True)
def _metal_edge(f, mu, region, centre, origin, first, hw, per_neper, win):
    """A metal comet tail's first echo (row ``first`` of the window at ``origin = (x0, y0)``, the
    blob's maximum at ``centre = (xc, yc)``) by its leading edge: the edge row and its weight (0 to
    1), or (-1, 0) when it rises too slowly for an echo (a string lying along the beam: left
    whole).  An echo rises to its peak within a few half widths ``hw`` (tails' first echoes
    measured <= 3.5 hw, strings along the beam >= 4 hw); between ``TAIL_RISE_HALF_WIDTHS - 1``
    and ``TAIL_RISE_HALF_WIDTHS`` of them the two estimates are blended (no jump between frames)."""
    xc, yc = centre
    x0, y0 = origin
    xb = xc  # the first echo's brightest column
    for c in range(region.shape[1]):
        if region[first, c] and f[y0 + first, x0 + c] > f[y0 + first, xb]:
            xb = x0 + c
    edge = _tail_edge(f, xb, y0 + first, np.exp(mu[yc, xc] * per_neper), per_neper, win)
    rise = y0 + first - edge
    if edge >= 0.0 and rise < TAIL_RISE_HALF_WIDTHS * hw:
        return edge, min((TAIL_RISE_HALF_WIDTHS * hw - rise) / hw, 1.0)
    return -1.0, 0.0


@nb.njit(cache=True)
def _cut_long_blob(f, s, mu, region, xc, yc, x0, y0, p):
    """Cut a blob longer along the beam than ``LONG_BLOB_GRAINS`` grains (``region``, in place) at
    an axial valley (another echo stacked under it) and, a comet tail, to its first echo; returns
    a metal tail's leading edge (row) and its weight, or (-1, 0) (see :func:`refine_blob`)."""
    row_lo, row_hi = _row_span(region)
    long_len = LONG_BLOB_GRAINS * max(p.gy, MIN_GRAIN_PX)
    hw = max(HWHM_PER_SIGMA * p.gy, MIN_HALF_WIDTH_PX)  # an echo's half width at half maximum along the beam
    per_neper = p.dynamic_range_db / 255.0 / 20.0 * np.log(10.0)
    grey_per_db = 255.0 / p.dynamic_range_db
    edge_y, edge_w = -1.0, 0.0
    if not row_hi - row_lo > long_len:
        return edge_y, edge_w
    prof = _axial_profile(f, region, x0, y0, row_lo, row_hi)
    n = prof.shape[0]
    valley = _valley_grey(s[yc, xc] - mu[yc, xc], per_neper, grey_per_db, p.step_grey)
    seg_lo, seg_hi = _axial_segment(prof, yc - y0 - row_lo, valley)
    if p.metal:  # a metal tail's reverberations are echoes stacked under its first: never split from it
        seg_lo, seg_hi = 0, n
    if seg_lo > 0 or seg_hi < n:  # another echo below (or above): keep this maximum's part
        _keep_rows(region, row_lo + seg_lo, row_lo + seg_hi)
        prof = prof[seg_lo:seg_hi]
        row_lo, row_hi = row_lo + seg_lo, row_lo + seg_hi - 1
    n = prof.shape[0]
    if not row_hi - row_lo > long_len:
        return edge_y, edge_w
    third = max(n // 3, 1)
    n_top = (n + 2) // 3 if p.metal else third  # metal: the top third rounded up
    decays = p.metal or np.mean(prof[:third]) - np.mean(prof[n - third:]) >= p.step_grey
    if np.argmax(prof) < n_top and decays:  # a comet tail
        first = row_lo + _first_echo(prof, p.step_grey)
        cut = not p.metal
        if p.metal:
            edge_y, edge_w = _metal_edge(f, mu, region, (xc, yc), (x0, y0), first, hw, per_neper, p.win)
            cut = edge_y >= 0.0
        if cut:  # half-maximum wide around the first echo
            _keep_rows(region, max(int(np.floor(first - hw)), 0), int(np.ceil(first + hw)) + 1)
    return edge_y, edge_w


@nb.njit(cache=True)
def _taper(s_val, lo, taper_grey):
    """A pixel's share of its weight: 0 at the region's edge ``lo`` (grey levels of ``s``), rising
    linearly to 1 at ``taper_grey`` above it (a pixel enters a blob without a jump of its centroid)."""
    if not taper_grey > 0.0:
        return 1.0
    return min(max((s_val - lo) / taper_grey, 0.0), 1.0)


@nb.njit(cache=True)
def _weighted_moments(f, s, region, origin, bg, per_neper, lo, taper_grey):
    """Weighted centroid of ``region`` (window at ``origin = (x0, y0)``; weights: the linearised
    amplitude minus the background ``bg``, >= 0, tapered by :func:`_taper` of ``s`` over the
    region's edge ``lo``): total weight, centroid (x, y) (0 when the total is 0), the weights' sum
    of squares, the area (px) and the brightest raw pixel."""
    x0, y0 = origin
    ph, pw = region.shape
    tot = sx = sy = sw2 = 0.0
    area = 0
    raw_max = -1.0
    for r in range(ph):
        for c in range(pw):
            if not region[r, c]:
                continue
            v = f[y0 + r, x0 + c]
            area += 1
            raw_max = max(raw_max, v)
            wgt = max(np.exp(v * per_neper) - bg, 0.0) * _taper(s[y0 + r, x0 + c], lo, taper_grey)
            tot += wgt
            sx += wgt * (x0 + c)
            sy += wgt * (y0 + r)
            sw2 += wgt * wgt
    if not tot > 0:
        return tot, 0.0, 0.0, sw2, area, raw_max
    return tot, sx / tot, sy / tot, sw2, area, raw_max


@nb.njit(cache=True)
def _second_moments(f, s, region, origin, bg, per_neper, lo, taper_grey, mx, my):
    """Weighted second moments ``(xx, xy, yy)`` (px^2, not normalised) of ``region`` about (mx, my),
    with the weights of :func:`_weighted_moments`."""
    x0, y0 = origin
    ph, pw = region.shape
    cxx = cxy = cyy = 0.0
    for r in range(ph):
        for c in range(pw):
            if region[r, c]:
                wgt = max(np.exp(f[y0 + r, x0 + c] * per_neper) - bg, 0.0) * _taper(s[y0 + r, x0 + c], lo, taper_grey)
                dx, dy = x0 + c - mx, y0 + r - my
                cxx += wgt * dx * dx
                cxy += wgt * dx * dy
                cyy += wgt * dy * dy
    return cxx, cxy, cyy


@nb.njit(cache=True)
def _add_sample(ata, atb, a, u, v, wgt, val):
    """Add one sample ``val`` at offsets (u, v) with weight ``wgt`` to the normal equations
    ``ata, atb`` of a 2-D quadratic ``c0 + c1 u + c2 v + c3 u^2 + c4 u v + c5 v^2`` (``a``: scratch, 6)."""
    a[0], a[1], a[2], a[3], a[4], a[5] = 1.0, u, v, u * u, u * v, v * v
    for i in range(6):
        atb[i] += wgt * a[i] * val
        for j in range(6):
            ata[i, j] += wgt * a[i] * a[j]


@nb.njit(cache=True)
def _quadratic_peak(ata, atb, max_shift):
    """The maximum (u, v) of the quadratic of the normal equations ``ata, atb`` (see
    :func:`_add_sample`): ``ok, u, v``; not ok when the fitted Hessian is not negative definite or
    the maximum lies outside the ellipse of half axes ``max_shift = (su, sv)``."""
    for i in range(6):  # a relative ridge: the system stays solvable where a direction has no data
        ata[i, i] += 1e-9 * ata[i, i] + _TINY
    coef = np.linalg.solve(ata, atb)
    hxx, hxy, hyy = 2.0 * coef[3], coef[4], 2.0 * coef[5]
    det = hxx * hyy - hxy * hxy
    if not (hxx < 0.0 and det > 0.0):
        return False, 0.0, 0.0
    ox = -(hyy * coef[1] - hxy * coef[2]) / det
    oy = -(hxx * coef[2] - hxy * coef[1]) / det
    if not (ox / max_shift[0]) ** 2 + (oy / max_shift[1]) ** 2 <= 1.0:
        return False, 0.0, 0.0
    return True, ox, oy


@nb.njit(cache=True)
def _log_peak_fit(f, centre, window):
    """The peak of a quadratic fitted to the log-compressed frame ``f`` (grey levels: a Gaussian
    echo's log is a quadratic) by least squares weighted by a Gaussian ``window = (wx, wy)`` px
    (sigma) around ``centre = (cx, cy)`` (the centroid), over the pixels within
    ``_PEAK_FIT_REACH_PX`` of it: continuous in the image as the centroid is (the weights, not a
    region's edge, bound the fit).  Returns ``ok, x, y`` (not ok: no maximum, i.e. the fitted
    Hessian is not negative definite, or a peak farther than ``PEAK_FIT_MAX_SHIFT_PX``)."""
    h, w = f.shape
    cx, cy = centre
    wx, wy = window
    ata = np.zeros((6, 6))
    atb = np.zeros(6)
    a = np.empty(6)
    for y in range(max(int(np.floor(cy)) - _PEAK_FIT_REACH_PX, 0), min(int(np.ceil(cy)) + _PEAK_FIT_REACH_PX + 1, h)):
        for x in range(max(int(np.floor(cx)) - _PEAK_FIT_REACH_PX, 0), min(int(np.ceil(cx)) + _PEAK_FIT_REACH_PX + 1, w)):
            dx, dy = x - cx, y - cy
            _add_sample(ata, atb, a, dx, dy, np.exp(-0.5 * ((dx / wx) ** 2 + (dy / wy) ** 2)), f[y, x])
    ok, ox, oy = _quadratic_peak(ata, atb, (PEAK_FIT_MAX_SHIFT_PX, PEAK_FIT_MAX_SHIFT_PX))
    if not ok:
        return False, cx, cy
    return True, cx + ox, cy + oy


@nb.njit(cache=True)
def _arc_window(p, x, y):
    """The polar peak fit's window (along the arc, along the beam; px sigma) at (x, y) px: the
    polar grain of ``p`` (:class:`BlobParams`: ``arc_grain_rad`` times the range from the apex,
    ``beam_grain_px``) times ``PEAK_FIT_GRAINS`` (measured on ``usvs bench track``'s convex frames,
    20 and 30 dB: 0.78 / 0.28 px RMS along the arc at 0.5 grain, 0.78 / 0.29 at 0.35, 1.08 / 0.48
    at 1)."""
    r = np.hypot(x - p.apex_x, y - p.apex_y)
    return PEAK_FIT_GRAINS * max(r * p.arc_grain_rad, MIN_GRAIN_PX), PEAK_FIT_GRAINS * max(p.beam_grain_px, MIN_GRAIN_PX)


@nb.njit(cache=True)
def _polar_peak_fit(f, centre, window, apex):
    """:func:`_log_peak_fit` in a convex array's polar geometry about ``apex`` (x, y) px: the
    quadratic in the arc length ``u = r0 (theta - theta0)`` and the range ``v = r - r0`` from the
    centroid ``centre`` (r0, theta0), where an echo is a Gaussian in both (the lateral PSF is an
    angle) and its log a quadratic, weighted by a Gaussian ``window = (wu, wv)`` px (along the arc,
    along the beam) over the pixels within ``_POLAR_FIT_REACH_SIGMAS`` window sigmas per axis (at
    most ``_POLAR_FIT_MAX_REACH_PX`` px).  Its maximum is taken within ``_POLAR_SHIFT_PER_SIGMA`` window
    sigmas (at least ``PEAK_FIT_MAX_SHIFT_PX``) per axis and mapped back.  Returns ``ok, x, y`` px."""
    h, w = f.shape
    cx, cy = centre
    ax, ay = apex
    wu, wv = window
    r0, t0 = np.hypot(cx - ax, cy - ay), np.arctan2(cx - ax, cy - ay)
    reach = min(int(np.ceil(_POLAR_FIT_REACH_SIGMAS * max(wu, wv))), _POLAR_FIT_MAX_REACH_PX)
    ata = np.zeros((6, 6))
    atb = np.zeros(6)
    a = np.empty(6)
    for y in range(max(int(np.floor(cy)) - reach, 0), min(int(np.ceil(cy)) + reach + 1, h)):
        for x in range(max(int(np.floor(cx)) - reach, 0), min(int(np.ceil(cx)) + reach + 1, w)):
            v = np.hypot(x - ax, y - ay) - r0
            if abs(v) > _POLAR_FIT_REACH_SIGMAS * wv:
                continue  # beyond the window along the beam (a thin arc of the square)
            u = r0 * (np.arctan2(x - ax, y - ay) - t0)
            if abs(u) > _POLAR_FIT_REACH_SIGMAS * wu:
                continue
            _add_sample(ata, atb, a, u, v, np.exp(-0.5 * ((u / wu) ** 2 + (v / wv) ** 2)), f[y, x])
    shift = (max(PEAK_FIT_MAX_SHIFT_PX, wu * _POLAR_SHIFT_PER_SIGMA), max(PEAK_FIT_MAX_SHIFT_PX, wv * _POLAR_SHIFT_PER_SIGMA))
    ok, ou, ov = _quadratic_peak(ata, atb, shift)
    if not ok:
        return False, cx, cy
    t, r = t0 + ou / r0, r0 + ov
    return True, ax + r * np.sin(t), ay + r * np.cos(t)


@nb.njit(cache=True)
def refine_blob(f, s, mu, xc, yc, rivals_x, rivals_y, params):
    """Weighted centroid of the blob at the maximum (xc, yc) of ``s``; ``params``: the fields of
    :class:`BlobParams` as a plain tuple (numba dispatches one 3x faster than a named tuple: a
    microsecond per blob).

    Its pixels: within ``region_grey`` of the peak in the window ``xc +- win``, ``yc +- win``,
    8-connected to it; pixels nearer (in grain units ``gx, gy``) to a rival maximum
    (``rivals_x, rivals_y``: the strongest maxima around; those within ``reach`` in x and y count)
    that ``s`` separates from this one by a dip of ``dip_grey`` (but under ``2 dip_grey`` when the
    rival is as bright as the blob: see :func:`_separating_rivals`) belong to the rival's blob.  A
    blob longer along the beam than 6 grains is cut at an axial valley (another echo stacked under
    it) of ``step_grey`` below its peak, or deeper on a bright echo (:func:`_valley_grey`), and a
    comet tail (brightest in its top third, ``step_grey`` dimmer in its bottom third) is cut to its
    first echo.  ``metal``: the features are metal echoes (instrument jaws), whose reverberation
    pulls a centroid down the beam: a long blob brightest in its top third (rounded up; a tail may
    decay by less than ``step_grey`` within the blob) is a tail whose first echo's row is its
    leading edge at half maximum plus a half width (see :func:`_tail_edge`), unless it rises too
    slowly for an echo (a string lying along the beam, :func:`_metal_edge`).  Weights: the
    linearised amplitude minus the background, tapered from 0 at the region's edge over
    ``taper_grey`` (:func:`_taper`: the centroid is continuous as pixels enter the region).
    The echo's peak is then fitted around the centroid (:func:`_log_peak_fit`), with a convex
    array's apex (``apex_x``, ``apex_y`` not NaN) in its polar geometry over its polar grain
    (:func:`_polar_peak_fit`, :func:`_arc_window`).
    Returns ``ok, x, y, var_x, cov_xy, var_y, area_px, saturated, contrast_db``.
    """
    p = BlobParams(*params)
    h, w = f.shape
    x0, x1 = max(xc - p.win, 0), min(xc + p.win + 1, w)
    y0, y1 = max(yc - p.win, 0), min(yc + p.win + 1, h)
    rx, ry, (ambig_xx, ambig_xy, ambig_yy) = _separating_rivals(s, xc, yc, rivals_x, rivals_y, p)
    mask = _blob_mask(s, xc, yc, (x0, y0, y1 - y0, x1 - x0), p.region_grey,
                      (max(p.gx, MIN_GRAIN_PX), max(p.gy, MIN_GRAIN_PX)), rx, ry)
    if not mask[yc - y0, xc - x0]:
        return False, 0.0, 0.0, 0.0, 0.0, 0.0, 0, False, 0.0
    region = _connected_component(mask, yc - y0, xc - x0)
    edge_y, edge_w = _cut_long_blob(f, s, mu, region, xc, yc, x0, y0, p)
    per_neper = p.dynamic_range_db / 255.0 / 20.0 * np.log(10.0)
    bg = np.exp(mu[yc, xc] * per_neper)
    lo = s[yc, xc] - p.region_grey
    tot, mx, my, sw2, area, raw_max = _weighted_moments(f, s, region, (x0, y0), bg, per_neper, lo, p.taper_grey)
    if not tot > 0:
        return False, 0.0, 0.0, 0.0, 0.0, 0.0, 0, False, 0.0
    if edge_y >= 0.0:  # a comet tail's first echo
        my = edge_w * (edge_y + HWHM_PER_SIGMA * max(p.gy, MIN_GRAIN_PX)) + (1.0 - edge_w) * my
    cxx, cxy, cyy = _second_moments(f, s, region, (x0, y0), bg, per_neper, lo, p.taper_grey, mx, my)
    if edge_y < 0.0 and PEAK_FIT_GRAINS > 0.0 and p.apex_y == p.apex_y:  # a convex array's: along its arc
        fitted, fx, fy = _polar_peak_fit(f, (mx, my), _arc_window(p, mx, my), (p.apex_x, p.apex_y))
        if fitted:
            mx, my = fx, fy
    elif edge_y < 0.0 and PEAK_FIT_GRAINS > 0.0:  # not a comet tail's leading edge: the echo's peak
        window = (PEAK_FIT_GRAINS * max(p.gx, MIN_GRAIN_PX), PEAK_FIT_GRAINS * max(p.gy, MIN_GRAIN_PX))
        fitted, fx, fy = _log_peak_fit(f, (mx, my), window)
        if fitted:
            mx, my = fx, fy
    n_eff = tot * tot / max(sw2, _TINY)
    q = 1.0 / UNIFORM_VARIANCE_DIVISOR / n_eff  # pixel quantisation
    contrast_db = (s[yc, xc] - mu[yc, xc]) * p.dynamic_range_db / 255.0
    return (True, mx, my, cxx / tot / n_eff + q + ambig_xx, cxy / tot / n_eff + ambig_xy,
            cyy / tot / n_eff + q + ambig_yy, area, raw_max >= SATURATED_GREY, contrast_db)


#: the polar grid of :func:`arc_centroid` spans this many times its range half width along the arc
ARC_WINDOW_FACTOR = 3


def arc_centroid(f, s, mu, x, y, apex, half_px, region_grey, dynamic_range_db):
    """The centroid of the blob at (x, y) px taken in a convex array's polar geometry (px).

    An echo is smeared along its arc (the lateral PSF is an angle: its width grows with depth); a
    flat-topped arc's -6 dB region in a square window falls unevenly along it, and its Cartesian
    centroid lies inside the arc.  Here ``f`` (the frame), ``s`` (filtered) are resampled (bilinear)
    on a polar grid of 1 px steps about ``apex`` (x, y) px: ranges ``r0 +- half_px``, arc lengths
    ``+- ARC_WINDOW_FACTOR half_px`` (the arc becomes a row); the region is the grid's pixels within
    ``region_grey`` of the peak of ``s`` (its maximum within ``half_px`` of (x, y) along the arc),
    connected to it; the weights the linearised amplitude minus the background ``mu`` at (x, y)
    (``dynamic_range_db`` over 255 grey levels); the mean range and arc position are mapped back.
    Returns (x, y) px, or None off the frame or without weight.
    """
    ax, ay = apex
    r0, t0 = float(np.hypot(x - ax, y - ay)), float(np.arctan2(x - ax, y - ay))
    if not r0 > half_px:
        return None
    dr = np.arange(-half_px, half_px + 1, dtype=np.float64)
    ds = np.arange(-ARC_WINDOW_FACTOR * half_px, ARC_WINDOW_FACTOR * half_px + 1, dtype=np.float64)
    rr, tt = np.meshgrid(r0 + dr, t0 + ds / r0, indexing="ij")  # rows: range, columns: along the arc
    maps = ((ax + rr * np.sin(tt)).astype(np.float32), (ay + rr * np.cos(tt)).astype(np.float32))
    fp, sp = (cv2.remap(np.ascontiguousarray(a, dtype=np.float32), *maps, cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=-1.0) for a in (f, s))
    c0 = (ARC_WINDOW_FACTOR - 1) * half_px
    mid = sp[:, c0: c0 + 2 * half_px + 1]
    peak = np.unravel_index(int(np.argmax(mid)), mid.shape)
    centre = (int(peak[0]), int(peak[1]) + c0)
    region = ((sp >= sp[centre] - region_grey) & (fp >= 0)).astype(np.uint8)
    _, labels = cv2.connectedComponents(region, connectivity=8)
    per_neper = dynamic_range_db / 255.0 / 20.0 * np.log(10.0)
    yc, xc = min(max(int(round(y)), 0), f.shape[0] - 1), min(max(int(round(x)), 0), f.shape[1] - 1)
    wgt = np.maximum(np.exp(fp * per_neper) - np.exp(mu[yc, xc] * per_neper), 0.0) * (labels == labels[centre])
    tot = float(wgt.sum())
    if not tot > 0:
        return None
    r_mean = r0 + float((wgt * dr[:, None]).sum()) / tot
    t_mean = t0 + float((wgt * ds[None, :]).sum()) / tot / r0
    return ax + r_mean * np.sin(t_mean), ay + r_mean * np.cos(t_mean)
