"""Sub-pixel refinement of one blob (numba kernels behind :func:`usvs.pipeline.vision.detect.detect_blobs`).

All positions in pixels of the (cropped) frame: ``x`` column, ``y`` row, pixel centres at integers.
``f``: the 8-bit frame as float32, ``s``: it Gaussian-filtered at the speckle grain, ``mu``: the
local background (median of ``s``), all (rows, cols).  Gray levels map to dB through the
scanner's log compression: ``dynamic_range_db / 255`` dB per gray level.
"""
from __future__ import annotations

import numba as nb
import numpy as np

__all__ = ["refine_blob"]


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
            return y + 1 - (a_hi - half) / max(a_hi - a, 1e-30)
        a_hi = a
    return -1.0


@nb.njit(cache=True)
def refine_blob(f, s, mu, xc, yc, rivals_x, rivals_y, reach, win, region_grey, gx, gy, step_grey,
                dynamic_range_db, dip_grey, metal):
    """Weighted centroid of the blob at the maximum (xc, yc) of ``s``.

    Its pixels: within ``region_grey`` of the peak in the window ``xc +- win``, ``yc +- win``,
    8-connected to it; pixels nearer (in grain units ``gx, gy``) to a rival maximum
    (``rivals_x, rivals_y``: the strongest maxima around; those within ``reach`` in x and y count)
    that ``s`` separates from this one by a dip of ``dip_grey`` (but under ``2 dip_grey`` when the
    rival is as bright as the blob: see below) belong to the rival's blob.  A blob longer along the
    beam than 6 grains is cut at an axial valley (another echo stacked under it) of ``step_grey``
    below its peak, or deeper on a bright echo (below), and a comet tail (brightest in its top
    third, ``step_grey`` dimmer in its bottom third) is cut to its first echo.  ``metal``: the
    features are metal echoes (instrument jaws), whose reverberation pulls a centroid down the
    beam: a long blob brightest in its top third (rounded up; a tail may decay by less than
    ``step_grey`` within the blob) is a tail whose first echo's row is its leading edge at half
    maximum plus a half width (see :func:`_tail_edge`), unless it rises too slowly for an echo (a
    string lying along the beam).  Weights: the linearised amplitude minus the background.
    Returns ``ok, x, y, var_x, cov_xy, var_y, area_px, saturated, contrast_db``.
    """
    h, w = f.shape
    x0, x1 = max(xc - win, 0), min(xc + win + 1, w)
    y0, y1 = max(yc - win, 0), min(yc + win + 1, h)
    ph, pw = y1 - y0, x1 - x0
    peak = s[yc, xc]
    gxx, gyy = max(gx, 0.5), max(gy, 0.5)
    rx = np.empty(rivals_x.shape[0], np.int64)
    ry = np.empty(rivals_x.shape[0], np.int64)
    n_riv = 0
    # a rival behind a shallow dip (under 2 dip) and as bright as this blob's region is another
    # maximum of the same echo (noise bumps along a long echo, or two echoes touching): its pixels
    # stay in the blob, whose extent towards it is uncertain: the centroid's covariance grows by
    # (d^2 / 12) u u^T, d the distance to it along u
    ambig_xx = ambig_xy = ambig_yy = 0.0
    for k in range(rivals_x.shape[0]):
        dx_k, dy_k = rivals_x[k] - xc, rivals_y[k] - yc
        if abs(dx_k) > reach or abs(dy_k) > reach or (dx_k == 0 and dy_k == 0):
            continue  # too far to matter, or this maximum itself
        depth = _dip_depth(s, xc, yc, rivals_x[k], rivals_y[k])
        if depth < dip_grey:
            continue
        if depth < 2.0 * dip_grey and s[rivals_y[k], rivals_x[k]] >= peak - region_grey:
            ux, uy = float(rivals_x[k] - xc), float(rivals_y[k] - yc)
            ambig_xx += ux * ux / 12.0
            ambig_xy += ux * uy / 12.0
            ambig_yy += uy * uy / 12.0
            continue
        rx[n_riv] = rivals_x[k]
        ry[n_riv] = rivals_y[k]
        n_riv += 1
    mask = np.zeros((ph, pw), np.bool_)
    for r in range(ph):
        for c in range(pw):
            if s[y0 + r, x0 + c] < peak - region_grey:
                continue
            own = ((x0 + c - xc) / gxx) ** 2 + ((y0 + r - yc) / gyy) ** 2
            ok = True
            for k in range(n_riv):
                if own > ((x0 + c - rx[k]) / gxx) ** 2 + ((y0 + r - ry[k]) / gyy) ** 2:
                    ok = False
                    break
            mask[r, c] = ok
    # the 8-connected component of the peak
    region = np.zeros((ph, pw), np.bool_)
    stack = np.empty(ph * pw, np.int64)
    top = 0
    start = (yc - y0) * pw + (xc - x0)
    if not mask[yc - y0, xc - x0]:
        return False, 0.0, 0.0, 0.0, 0.0, 0.0, 0, False, 0.0
    region[yc - y0, xc - x0] = True
    stack[0] = start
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
    row_lo, row_hi = ph, -1
    for r in range(ph):
        for c in range(pw):
            if region[r, c]:
                row_lo = min(row_lo, r)
                row_hi = max(row_hi, r)
                break
    long_len = 6.0 * max(gy, 0.5)
    hw = max(1.1774 * gy, 1.0)  # an echo's half width at half maximum along the beam (>= 1 px)
    per_neper = dynamic_range_db / 255.0 / 20.0 * np.log(10.0)
    grey_per_db = 255.0 / dynamic_range_db
    edge_y = -1.0  # a comet tail's first echo: its leading edge (row), once found, and its weight
    edge_w = 0.0
    if row_hi - row_lo > long_len:
        # axial profile: the brightest raw pixel of the region in each row
        n = row_hi - row_lo + 1
        prof = np.full(n, -np.inf)
        for r in range(row_lo, row_hi + 1):
            for c in range(pw):
                if region[r, c] and f[y0 + r, x0 + c] > prof[r - row_lo]:
                    prof[r - row_lo] = f[y0 + r, x0 + c]
        # along a bright echo, a valley deeper than its background (noise, speckle) makes: 5 sigma
        # of 8.7 eps dB, eps the background's amplitude over the echo's, up to 6 dB (a contrast of
        # 17 dB); a fainter blob (eps larger) is cut at step_grey again by 12 dB - that: its valleys
        # are the background's own, and a long faint blob is an echo merged with speckle grains
        wander = 43.4 * np.exp(-(peak - mu[yc, xc]) * per_neper)
        valley = max(step_grey, (wander if wander <= 6.0 else 12.0 - wander) * grey_per_db)
        seg_lo, seg_hi = _axial_segment(prof, yc - y0 - row_lo, valley)
        if seg_lo > 0 or seg_hi < n:  # another echo below (or above): keep this maximum's part
            for r in range(ph):
                if r < row_lo + seg_lo or r >= row_lo + seg_hi:
                    region[r, :] = False
            prof = prof[seg_lo:seg_hi]
            row_lo, row_hi = row_lo + seg_lo, row_lo + seg_hi - 1
        n = prof.shape[0]
        if row_hi - row_lo > long_len:
            third = max(n // 3, 1)
            n_top = (n + 2) // 3 if metal else third  # metal: the top third rounded up
            decays = metal or np.mean(prof[:third]) - np.mean(prof[n - third:]) >= step_grey
            if np.argmax(prof) < n_top and decays:  # a comet tail
                best = 0  # its first echo
                for i in range(1, n):
                    if prof[i] > prof[best]:
                        best = i
                    elif prof[i] < prof[best] - step_grey:
                        break
                first = row_lo + best
                cut = not metal
                if metal:
                    xb = xc  # the first echo's brightest column
                    for c in range(pw):
                        if region[first, c] and f[y0 + first, x0 + c] > f[y0 + first, xb]:
                            xb = x0 + c
                    edge = _tail_edge(f, xb, y0 + first, np.exp(mu[yc, xc] * per_neper), per_neper, win)
                    # an echo rises to its peak within a few half widths (the first of a tail too);
                    # a string lying along the beam rises as slowly as it falls: no tail, left
                    # whole.  Measured: tails' first echoes <= 3.5 hw, strings along the beam
                    # >= 4 hw; in between the two estimates are blended (no jump between frames)
                    rise = y0 + first - edge
                    if edge >= 0.0 and rise < 4.0 * hw:
                        edge_y = edge
                        edge_w = min((4.0 * hw - rise) / hw, 1.0)
                        cut = True
                if cut:  # half-maximum wide around the first echo
                    keep_lo = max(int(np.floor(first - hw)), 0)
                    keep_hi = int(np.ceil(first + hw)) + 1
                    for r in range(ph):
                        if r < keep_lo or r >= keep_hi:
                            region[r, :] = False
    bg = np.exp(mu[yc, xc] * per_neper)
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
            wgt = max(np.exp(v * per_neper) - bg, 0.0)
            tot += wgt
            sx += wgt * (x0 + c)
            sy += wgt * (y0 + r)
            sw2 += wgt * wgt
    if not tot > 0:
        return False, 0.0, 0.0, 0.0, 0.0, 0.0, 0, False, 0.0
    mx, my = sx / tot, sy / tot
    if edge_y >= 0.0:  # a comet tail's first echo
        my = edge_w * (edge_y + 1.1774 * max(gy, 0.5)) + (1.0 - edge_w) * my
    cxx = cxy = cyy = 0.0
    for r in range(ph):
        for c in range(pw):
            if region[r, c]:
                wgt = max(np.exp(f[y0 + r, x0 + c] * per_neper) - bg, 0.0)
                dx, dy = x0 + c - mx, y0 + r - my
                cxx += wgt * dx * dx
                cxy += wgt * dx * dy
                cyy += wgt * dy * dy
    n_eff = tot * tot / max(sw2, 1e-30)
    q = 1.0 / 12.0 / n_eff  # pixel quantisation
    contrast_db = (peak - mu[yc, xc]) * dynamic_range_db / 255.0
    return (True, mx, my, cxx / tot / n_eff + q + ambig_xx, cxy / tot / n_eff + ambig_xy,
            cyy / tot / n_eff + q + ambig_yy, area, raw_max >= 254.5, contrast_db)
