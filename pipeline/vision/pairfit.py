"""Two crossing echoes that overlap in the image, measured jointly (a two-template fit).

Near the join of the crossed-string task (Krupa & Chaumette 2006, section 4: the two crossings
are driven to one image point) the two strings' echoes overlap and a blob detector sees one
blob; where each crossing lies inside it is then unobserved, and a scene model made with a wrong
assumed calibration places them several pixels off.  Each string's echo has a known shape,
though: the in-plane PSF stretched along the string's in-plane direction by the elevation beam
profile (a string crossing the slab obliquely, eqs. 1-4: its echo runs over
``sigma_el u_xy / u_z`` along ``u_xy``).  Two differently shaped templates summed coherently
tell the two crossings apart down to a fraction of a pixel, and which is which.

Model of the linearised intensity ``I = exp(2 g / G)`` (``g`` the grey level, ``G`` grey levels
per neper of amplitude; 1 at grey level 255) over a window around the pair::

    I(x) = c1 t1(x)^2 + c2 t2(x)^2 + c3 t1(x) t2(x) + b,   t_i(x) = exp(-(x - p_i)^T S_i^-1 (x - p_i) / 2)

(``c3 = 2 rho sqrt(c1 c2)``: the two echoes interfere with an unknown phase, |rho| <= 1; ``b`` the
noise floor).  Positions ``p_i`` and shapes ``S_i`` are found by Levenberg-Marquardt from a
starting guess, the shapes held near a prior (the model's, or the last frame's fit: a faint echo
under a bright one does not tell its shape); the amplitudes are free.  Saturated pixels are left
out.  All positions in pixels (x column, y row, pixel centres at integers).
"""
from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np

__all__ = ["PairFit", "echo_covariance_px", "fit_pair"]

#: an echo's fitted peak intensity may exceed the window's brightest pixel by this factor at most
#: (two echoes out of phase make a dimmer sum); more is two large templates cancelling each other
MAX_AMPLITUDE = 3.0
#: |c3| <= 2 RHO_TOLERANCE sqrt(c1 c2) + CROSS_FLOOR: |rho| <= 1 up to noise (a faint echo's rho is
#: poorly determined: the floor, in units of the window's peak intensity)
RHO_TOLERANCE = 1.25
CROSS_FLOOR = 0.02
#: each echo's peak intensity at least this many times the fitted floor (6 dB)
MIN_CONTRAST = 4.0
#: Levenberg-Marquardt: the damping starts at this, grows by _LM_DAMPING_UP on a rejected step
#: (at most _LM_TRIES a iteration) and shrinks by _LM_DAMPING_DOWN on an accepted one (not under
#: _LM_DAMPING_MIN); converged when the cost falls by under _CONVERGED_REL of itself or the points
#: move by under _CONVERGED_PX (a thousandth of a pixel)
_LM_DAMPING_START = 1e-3
_LM_DAMPING_UP = 4.0
_LM_DAMPING_DOWN = 3.0
_LM_DAMPING_MIN = 1e-9
_LM_TRIES = 10
_CONVERGED_REL = 1e-10
_CONVERGED_PX = 1e-3
#: pixels within this many sigmas of either start carry the echoes' shapes and positions; of the
#: rest, which only tell the floor, every _FAR_STRIDE-th is fitted
_NEAR_SIGMA = 4.0
_FAR_STRIDE = 4
#: a fit needs at least this many unsaturated pixels
_MIN_PIXELS = 30


def echo_covariance_px(u_s, lateral_sigma_m: float, axial_sigma_m: float, elevation_sigma_m: float,
                       pixel_size_m, beam_angle_rad: float = 0.0) -> np.ndarray:
    """Amplitude covariance (px^2, (2, 2)) of the echo of a line with probe-frame unit direction
    ``u_s``: the PSF (amplitude sigmas, m; axial along the beam, which makes ``beam_angle_rad``
    with the image's y axis: 0 for a linear array) plus the elevation streak
    ``sigma_el u_xy / u_z`` along the line's in-plane direction (eqs. 1-4: the line crosses the
    slab ``|z| < sigma_el`` over that in-plane run)."""
    sx, sy = pixel_size_m
    b = np.array([np.sin(beam_angle_rad) / sx, np.cos(beam_angle_rad) / sy])  # along the beam, px per m
    lat = np.array([np.cos(beam_angle_rad) / sx, -np.sin(beam_angle_rad) / sy])
    cov = lateral_sigma_m**2 * np.outer(lat, lat) + axial_sigma_m**2 * np.outer(b, b)
    u = np.asarray(u_s, dtype=np.float64)
    if abs(u[2]) > 1e-9:
        t = elevation_sigma_m * np.array([u[0] / sx, u[1] / sy]) / u[2]
        cov = cov + np.outer(t, t)
    return cov


@dataclass(frozen=True)
class PairFit:
    """Result of :func:`fit_pair`: ``ok`` (converged to a physical fit inside the window), the two
    positions (px), their shapes, the echo intensities ``c1, c2`` (1: grey level 255), the
    interference ``rho`` and the relative residual (rms over the brighter echo's intensity)."""

    ok: bool
    p1: np.ndarray
    p2: np.ndarray
    cov1: np.ndarray  # fitted shapes: amplitude covariances (px^2)
    cov2: np.ndarray
    c1: float
    c2: float
    rho: float
    residual: float
    why: str = ""
    floor: float = np.nan  # the fitted noise floor (intensity)
    var1: np.ndarray | None = None  # the positions' covariances (px^2; least squares with independent
    # pixels: an underestimate, the noise is correlated over the PSF)
    var2: np.ndarray | None = None


@nb.njit(cache=True)
def _window(image, x0, y0, x1, y1, grey_per_neper):
    """The window's unsaturated pixels: coordinates (px) and intensities (1 at grey level 255)."""
    n = (y1 - y0) * (x1 - x0)
    xs = np.empty(n)
    ys = np.empty(n)
    obs = np.empty(n)
    k = 0
    for r in range(y0, y1):
        for c in range(x0, x1):
            g = image[r, c]
            if g >= 255:  # saturated pixels carry no shape
                continue
            xs[k] = c
            ys[k] = r
            obs[k] = np.exp(2.0 * (g - 255.0) / grey_per_neper)
            k += 1
    return xs[:k], ys[:k], obs[:k]


@nb.njit(cache=True)
def _templates(xs, ys, theta):
    """Templates t1, t2 at the window's pixels for the parameters ``theta`` = (x1, y1, x2, y2,
    P1_xx, P1_xy, P1_yy, P2_xx, P2_xy, P2_yy, ...) (P: the precision, inverse covariance, px^-2)."""
    n = xs.shape[0]
    t1 = np.empty(n)
    t2 = np.empty(n)
    for i in range(n):
        ax, ay = xs[i] - theta[0], ys[i] - theta[1]
        bx, by = xs[i] - theta[2], ys[i] - theta[3]
        t1[i] = np.exp(-0.5 * (theta[4] * ax * ax + 2.0 * theta[5] * ax * ay + theta[6] * ay * ay))
        t2[i] = np.exp(-0.5 * (theta[7] * bx * bx + 2.0 * theta[8] * bx * by + theta[9] * by * by))
    return t1, t2


@nb.njit(cache=True)
def _residual(xs, ys, obs, theta, prior, prior_w):
    """Data residuals (model - observed intensity), then the shape prior's
    ``prior_w (P - P_prior)`` per precision entry (theta[4:10])."""
    n = xs.shape[0]
    t1, t2 = _templates(xs, ys, theta)
    r = np.empty(n + 6)
    for i in range(n):
        r[i] = theta[10] * t1[i] * t1[i] + theta[11] * t2[i] * t2[i] + theta[12] * t1[i] * t2[i] + theta[13] - obs[i]
    for k in range(6):
        r[n + k] = prior_w[k] * (theta[4 + k] - prior[k])
    return r


@nb.njit(cache=True)
def _jacobian(xs, ys, theta, prior_w, jac):
    n = xs.shape[0]
    t1, t2 = _templates(xs, ys, theta)
    c1, c2, c3 = theta[10], theta[11], theta[12]
    jac[:] = 0.0
    for i in range(n):
        ax, ay = xs[i] - theta[0], ys[i] - theta[1]
        bx, by = xs[i] - theta[2], ys[i] - theta[3]
        g1 = (2.0 * c1 * t1[i] + c3 * t2[i]) * t1[i]  # d I / d t1, times t1 (d t = t d(-q/2))
        g2 = (2.0 * c2 * t2[i] + c3 * t1[i]) * t2[i]
        jac[i, 0] = g1 * (theta[4] * ax + theta[5] * ay)  # d t / d p = t P (x - p)
        jac[i, 1] = g1 * (theta[5] * ax + theta[6] * ay)
        jac[i, 2] = g2 * (theta[7] * bx + theta[8] * by)
        jac[i, 3] = g2 * (theta[8] * bx + theta[9] * by)
        jac[i, 4] = -0.5 * g1 * ax * ax  # d t / d P = -t/2 d d^T (off-diagonal counted twice)
        jac[i, 5] = -g1 * ax * ay
        jac[i, 6] = -0.5 * g1 * ay * ay
        jac[i, 7] = -0.5 * g2 * bx * bx
        jac[i, 8] = -g2 * bx * by
        jac[i, 9] = -0.5 * g2 * by * by
        jac[i, 10] = t1[i] * t1[i]
        jac[i, 11] = t2[i] * t2[i]
        jac[i, 12] = t1[i] * t2[i]
        jac[i, 13] = 1.0
    for k in range(6):
        jac[n + k, 4 + k] = prior_w[k]


@nb.njit(cache=True)
def _normal(jac, r):
    """``J^T J`` and ``J^T r`` by explicit loops (compiles much faster than numba's matmul)."""
    m, k = jac.shape
    jtj = np.zeros((k, k))
    jtr = np.zeros(k)
    for i in range(m):
        for a in range(k):
            ja = jac[i, a]
            if ja == 0.0:
                continue
            jtr[a] += ja * r[i]
            for b in range(a, k):
                jtj[a, b] += ja * jac[i, b]
    for a in range(k):
        for b in range(a):
            jtj[a, b] = jtj[b, a]
    return jtj, jtr


@nb.njit(cache=True)
def _levenberg_marquardt(xs, ys, obs, q0, prior, prior_w, iterations):
    """Least squares in (p1, p2, P1, P2, c1, c2, c3, b) by Levenberg-Marquardt with the analytic
    Jacobian, the shapes held near ``prior`` (P1, P2) with weights ``prior_w``; returns the parameters, the data's sum of squares and J^T J at the solution."""
    n = xs.shape[0]
    theta = np.zeros(14)
    theta[:4] = q0
    theta[4:10] = prior[:6]
    t1, t2 = _templates(xs, ys, theta)
    btb = np.zeros((4, 4))  # linear amplitudes for the start: normal equations of the 4 bases
    bto = np.zeros(4)
    basis = np.empty(4)
    for i in range(n):
        basis[0] = t1[i] * t1[i]
        basis[1] = t2[i] * t2[i]
        basis[2] = t1[i] * t2[i]
        basis[3] = 1.0
        for a in range(4):
            bto[a] += basis[a] * obs[i]
            for b in range(4):
                btb[a, b] += basis[a] * basis[b]
    for a in range(4):
        btb[a, a] += 1e-12 * (btb[a, a] + 1.0)
    theta[10:] = np.linalg.solve(btb, bto)
    r = _residual(xs, ys, obs, theta, prior, prior_w)
    cost = np.dot(r, r)
    lam = _LM_DAMPING_START
    jac = np.empty((n + 6, 14))
    for _ in range(iterations):
        _jacobian(xs, ys, theta, prior_w, jac)
        jtj, jtr = _normal(jac, r)
        improved = False
        for _ in range(_LM_TRIES):
            a = jtj.copy()
            for k in range(14):
                a[k, k] += lam * (jtj[k, k] + 1e-12)
            step = np.linalg.solve(a, -jtr)
            trial = theta + step
            if trial[4] <= 0 or trial[6] <= 0 or trial[7] <= 0 or trial[9] <= 0 \
                    or trial[4] * trial[6] <= trial[5] ** 2 or trial[7] * trial[9] <= trial[8] ** 2:
                lam *= _LM_DAMPING_UP  # a precision must stay positive definite
                continue
            r_new = _residual(xs, ys, obs, trial, prior, prior_w)
            c_new = np.dot(r_new, r_new)
            if c_new < cost:
                moved = np.max(np.abs(step[:4]))
                theta, r, lam = trial, r_new, max(lam / _LM_DAMPING_DOWN, _LM_DAMPING_MIN)
                # converged: the points moved by under a thousandth of a pixel
                improved = cost - c_new > _CONVERGED_REL * cost and moved > _CONVERGED_PX
                cost = c_new
                break
            lam *= _LM_DAMPING_UP
        if not improved:
            break
    _jacobian(xs, ys, theta, prior_w, jac)
    data = r[:n]
    return theta, np.dot(data, data), _normal(jac, r)[0]


def fit_pair(image: np.ndarray, p1, p2, cov1: np.ndarray, cov2: np.ndarray, grey_per_neper: float,
             half_px: int = 16, iterations: int = 40, max_residual: float = 0.02, shape_prior: float = 0.03) -> PairFit:
    """Fit the two echo templates to the 8-bit ``image`` around the midpoint of the starting
    positions ``p1, p2`` (px): positions, shapes (amplitude covariances, px^2, started at
    ``cov1, cov2`` and held near them with relative weight ``shape_prior`` per entry of their
    inverses; e.g. last frame's fit, or :func:`echo_covariance_px`), the two echo intensities,
    the interference and the floor.  Intensities are in units of the brightest grey level's, so that
    they compare between frames.  ``grey_per_neper``: grey levels per neper of amplitude (255 /
    dynamic range in nepers).  Not ok (with ``why``) when the window leaves the image, a point
    leaves the window, the amplitudes are not physical (negative; an echo brighter than
    ``MAX_AMPLITUDE`` times the window's brightest pixel: two large templates cancelling each
    other; or an interference term over ``2 sqrt(c1 c2)`` by more than noise makes it), the
    rms residual exceeds ``max_residual`` of the brighter echo (a wrong local minimum: the fits
    that find both echoes leave a few 1e-3), or an echo is under ``MIN_CONTRAST`` times the
    floor (no echo there)."""
    if image.ndim != 2:
        raise ValueError(f"fit_pair: expected a 2-D grey-level frame, got shape {image.shape}")
    p1 = np.asarray(p1, dtype=np.float64)
    p2 = np.asarray(p2, dtype=np.float64)
    start = np.r_[p1, p2]
    nan = np.full((2, 2), np.nan)
    if not np.all(np.isfinite(start)):
        return PairFit(False, p1, p2, nan, nan, np.nan, np.nan, np.nan, np.nan, "no starting positions")
    h, w = image.shape
    xc, yc = (int(round(v)) for v in 0.5 * (p1 + p2))
    x0, x1, y0, y1 = xc - half_px, xc + half_px + 1, yc - half_px, yc + half_px + 1
    if x0 < 0 or y0 < 0 or x1 > w or y1 > h:
        return PairFit(False, p1, p2, nan, nan, np.nan, np.nan, np.nan, np.nan, "window outside the image")
    xs, ys, obs = _window(image, x0, y0, x1, y1, float(grey_per_neper))
    prec = [np.linalg.inv(np.asarray(c, dtype=np.float64)) for c in (cov1, cov2)]
    # the pixels the echoes cover (within _NEAR_SIGMA sigmas of either start) carry their shapes
    # and positions; of the rest, which only tell the floor, every _FAR_STRIDE-th is enough
    near = np.zeros(xs.shape[0], bool)
    for P, q in zip(prec, (p1, p2)):
        dx, dy = xs - q[0], ys - q[1]
        near |= P[0, 0] * dx * dx + 2.0 * P[0, 1] * dx * dy + P[1, 1] * dy * dy < _NEAR_SIGMA**2
    sel = near | (np.arange(xs.shape[0]) % _FAR_STRIDE == 0)
    xs, ys, obs = xs[sel], ys[sel], obs[sel]
    if obs.size < _MIN_PIXELS:
        return PairFit(False, p1, p2, nan, nan, np.nan, np.nan, np.nan, np.nan, "window saturated")
    peak = float(obs.max())
    prior = np.array([prec[0][0, 0], prec[0][0, 1], prec[0][1, 1], prec[1][0, 0], prec[1][0, 1], prec[1][1, 1]])
    weights = np.array([shape_prior / np.sqrt(abs(P[0, 0] * P[1, 1])) for P in prec for _ in range(3)])
    theta, cost, jtj = _levenberg_marquardt(xs, ys, obs / peak, start, prior, weights, iterations)
    q1, q2 = theta[:2].copy(), theta[2:4].copy()
    dof = max(obs.size - 14, 1)
    try:  # the positions' covariance: (J^T J)^-1 sigma^2, sigma^2 the data's residual variance
        pos_cov = np.linalg.inv(jtj)[:4, :4] * (cost / dof)
    except np.linalg.LinAlgError:
        pos_cov = np.full((4, 4), np.inf)
    covs = [np.linalg.inv(np.array([[theta[4 + 3 * k], theta[5 + 3 * k]], [theta[5 + 3 * k], theta[6 + 3 * k]]]))
            for k in range(2)]
    c1, c2, c3, b = (float(v) * peak for v in theta[10:14])
    rho = c3 / (2.0 * np.sqrt(c1 * c2)) if c1 > 0 and c2 > 0 else np.nan
    residual = float(np.sqrt(cost / obs.size)) * peak / max(c1, c2, 1e-300)
    inside = all(x0 <= q[0] < x1 - 1 and y0 <= q[1] < y1 - 1 for q in (q1, q2))
    why = ""
    if not inside:
        why = "a point left the fit window"
    elif not (0 < c1 <= MAX_AMPLITUDE * peak and 0 < c2 <= MAX_AMPLITUDE * peak
              and abs(c3) <= 2.0 * RHO_TOLERANCE * np.sqrt(c1 * c2) + CROSS_FLOOR * peak):
        why = "amplitudes not physical"
    elif residual > max_residual:
        why = f"residual {residual:.3g} of the brighter echo: not the two echoes"
    elif min(c1, c2) < MIN_CONTRAST * max(b, 1e-300):
        why = "an echo does not stand out from the floor"
    return PairFit(not why, q1, q2, covs[0], covs[1], c1, c2, float(rho), residual, why, b,
                   pos_cov[:2, :2].copy(), pos_cov[2:, 2:].copy())
