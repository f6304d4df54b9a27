"""Sub-pixel refinement of one blob (numba kernels behind :func:`pipeline.detect.detect_blobs`).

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
def _dips(s, x0, y0, x1, y1, dip) -> bool:
    """True when ``s`` falls by at least ``dip`` below the lower of two maxima somewhere on the
    segment between them (they are two blobs, not one)."""
    n = max(abs(x1 - x0), abs(y1 - y0))
    if n < 2:
        return False
    lo = min(s[y0, x0], s[y1, x1]) - dip
    for k in range(n + 1):
        if s[y0 + (k * (y1 - y0) + n // 2) // n, x0 + (k * (x1 - x0) + n // 2) // n] < lo:
            return True
    return False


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
def refine_blob(f, s, mu, xc, yc, rivals_x, rivals_y, win, region_grey, gx, gy, step_grey, dynamic_range_db, dip_grey):
    """Weighted centroid of the blob at the maximum (xc, yc) of ``s``.

    Its pixels: within ``region_grey`` of the peak in the window ``xc +- win``, ``yc +- win``,
    8-connected to it; pixels nearer (in grain units ``gx, gy``) to a rival maximum
    (``rivals_x, rivals_y``: the strongest maxima around) that ``s`` separates from this one by a
    dip of ``dip_grey`` belong to the rival's blob.  A blob longer along the beam than 6 grains is
    cut at an axial valley of ``step_grey`` below its peak (another echo stacked under it), and a
    comet tail (brightest in its top third, ``step_grey`` dimmer in its bottom third) is cut to its
    first echo.  Weights: the linearised amplitude minus the background.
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
    for k in range(rivals_x.shape[0]):
        if _dips(s, xc, yc, rivals_x[k], rivals_y[k], dip_grey):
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
    if row_hi - row_lo > long_len:
        # axial profile: the brightest raw pixel of the region in each row
        n = row_hi - row_lo + 1
        prof = np.full(n, -np.inf)
        for r in range(row_lo, row_hi + 1):
            for c in range(pw):
                if region[r, c] and f[y0 + r, x0 + c] > prof[r - row_lo]:
                    prof[r - row_lo] = f[y0 + r, x0 + c]
        seg_lo, seg_hi = _axial_segment(prof, yc - y0 - row_lo, step_grey)
        if seg_lo > 0 or seg_hi < n:  # another echo below (or above): keep this maximum's part
            for r in range(ph):
                if r < row_lo + seg_lo or r >= row_lo + seg_hi:
                    region[r, :] = False
            prof = prof[seg_lo:seg_hi]
            row_lo, row_hi = row_lo + seg_lo, row_lo + seg_hi - 1
        n = prof.shape[0]
        if row_hi - row_lo > long_len:
            third = max(n // 3, 1)
            decays = np.mean(prof[:third]) - np.mean(prof[n - third:]) >= step_grey
            if np.argmax(prof) < third and decays:  # a comet tail: its first echo, half-maximum wide
                best = 0
                for i in range(1, n):
                    if prof[i] > prof[best]:
                        best = i
                    elif prof[i] < prof[best] - step_grey:
                        break
                first = row_lo + best
                half = max(1.1774 * gy, 1.0)
                keep_lo = max(int(np.floor(first - half)), 0)
                keep_hi = int(np.ceil(first + half)) + 1
                for r in range(ph):
                    if r < keep_lo or r >= keep_hi:
                        region[r, :] = False
    per_neper = dynamic_range_db / 255.0 / 20.0 * np.log(10.0)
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
    return (True, mx, my, cxx / tot / n_eff + q, cxy / tot / n_eff, cyy / tot / n_eff + q, area,
            raw_max >= 254.5, contrast_db)
