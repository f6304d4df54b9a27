"""Bright-blob detection in B-mode frames (OpenCV), with sub-pixel refinement.

Pixel coordinates: ``x`` column, ``y`` row, pixel centres at integers (as the renderer's truth).

1. Pre-filter: Gaussian blur matched to the speckle grain (estimated from the image's own
   autocorrelation unless given), which is the matched filter for a PSF-sized echo in speckle.
2. Candidates: local maxima of the filtered image whose contrast to the local background (median
   over ``background_px``) exceeds ``min_sigma`` robust standard deviations of the filtered
   speckle and ``min_contrast_db`` (lower thresholds inside the tracker's search windows).
3. Refinement: weighted centroid of the linearised amplitude ``10^(gray DR / (255 * 20))`` minus
   the local background, over the pixels within ``region_db`` of the peak that are connected to it.
   A blob that extends along the beam further than an echo (a reverberation comet tail below a
   metal jaw) is cut to its first (proximal) echo.  The centroid's covariance is the weighted
   second moment divided by the effective number of pixels.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["Detection", "DetectorConfig", "detect_blobs", "estimate_grain_px"]

_LOG_NARROWING = 0.8


@dataclass(frozen=True)
class DetectorConfig:
    """Detector parameters (pixels and dB; ``dynamic_range_db`` is the scanner's log compression)."""

    grain_px: tuple[float, float] | None = None  # speckle grain sigma (x, y); None = estimate
    background_px: int = 41
    min_sigma: float = 3.0  # whole-frame search
    min_contrast_db: float = 6.0
    gate_min_sigma: float = 1.5  # inside the tracker's search windows, where the gate rules out clutter
    gate_min_contrast_db: float = 3.0
    max_per_gate: int = 2  # strongest candidates refined per search window
    gate_background_px: int = 25  # background median window inside search windows
    region_db: float = 6.0
    window_px: int = 12
    min_distance_px: float = 3.0
    max_candidates: int = 12
    dynamic_range_db: float = 60.0

    def __post_init__(self):
        if self.background_px < 5 or self.background_px % 2 == 0:
            raise ValueError(f"detector background_px: must be odd and >= 5, got {self.background_px}")
        for name in ("min_sigma", "region_db", "dynamic_range_db", "min_distance_px"):
            if not getattr(self, name) > 0:
                raise ValueError(f"detector {name}: must be > 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class Detection:
    """A detected blob: sub-pixel centre (px), centroid covariance (px^2), contrast (dB), size."""

    x: float
    y: float
    cov: np.ndarray  # (2, 2) [[var_x, cov_xy], [cov_xy, var_y]]
    contrast_db: float
    area_px: int
    saturated: bool
    strong: bool = True  # passes the whole-frame thresholds (else found only inside a search window)


def estimate_grain_px(image: np.ndarray) -> tuple[float, float]:
    """Speckle grain sigma (x, y) in pixels from the image's autocorrelation.

    The image is high-passed (minus its 31 px box mean: organs, pools and shadows do not count)
    and clipped at 2.5 robust standard deviations (nor do bright echoes); only pixels whose local
    mean is mid-gray (speckle neither black nor saturated) enter, through a masked
    autocovariance.  The half-width at half maximum along each axis is divided by 1.1774 (a
    Gaussian's HWHM / sigma) and by 0.8, because log compression narrows the autocovariance of
    fully developed speckle by about 20 % (measured on rendered speckle); clipped to [0.5, 6] px.
    """
    img = np.asarray(image, dtype=np.float32)
    local = cv2.boxFilter(img, -1, (31, 31), borderType=cv2.BORDER_REFLECT)
    hp = img - local
    mask = ((local > 40) & (local < 215)).astype(np.float32)
    if mask.sum() < 2000:
        mask[:] = 1.0
    spread = max(1.4826 * float(np.median(np.abs(hp[mask > 0]))), 1e-3)
    hp = np.clip(hp, -2.5 * spread, 2.5 * spread) * mask
    hp -= mask * (hp.sum() / mask.sum())
    out = []
    for axis in (1, 0):
        n = hp.shape[axis]
        f = np.fft.rfft(hp, n=2 * n, axis=axis)
        fm = np.fft.rfft(mask, n=2 * n, axis=axis)
        num = np.fft.irfft(np.abs(f) ** 2, axis=axis).sum(axis=1 - axis)[:30]
        den = np.fft.irfft(np.abs(fm) ** 2, axis=axis).sum(axis=1 - axis)[:30]
        ac = num / np.maximum(den, 1.0)
        if not ac[0] > 0:
            out.append(1.0)
            continue
        ac = ac / ac[0]
        below = np.nonzero(ac < 0.5)[0]
        if below.size == 0:
            out.append(6.0)
            continue
        k = int(below[0])
        hwhm = k - 1 + (ac[k - 1] - 0.5) / max(ac[k - 1] - ac[k], 1e-9)
        out.append(float(np.clip(hwhm / 1.1774 / _LOG_NARROWING, 0.5, 6.0)))
    return out[0], out[1]


def detect_blobs(image: np.ndarray, config: DetectorConfig = DetectorConfig(),
                 grain_px: tuple[float, float] | None = None, regions=None) -> list[Detection]:
    """Detect bright blobs in an 8-bit B-mode ``image`` (rows, cols); strongest first.

    ``regions``: optional list of search windows ``(x0, y0, x1, y1)`` (px, inclusive-exclusive);
    each is processed with a margin for the background statistics and only blobs centred inside
    it are kept (the tracker's gates once its points are confirmed).
    """
    img = np.asarray(image)
    if img.ndim != 2:
        raise ValueError(f"detect_blobs: expected a 2-D grayscale image, got shape {img.shape}")
    if img.dtype != np.uint8:
        raise ValueError(f"detect_blobs: expected 8-bit pixels, got {img.dtype}")
    grain = grain_px or config.grain_px or estimate_grain_px(img)
    if regions is None:
        return _detect(img, config, grain, config.min_sigma, config.min_contrast_db, config.max_candidates)
    h, w = img.shape
    margin = config.gate_background_px // 2 + config.window_px + 2
    out: list[Detection] = []
    for x0, y0, x1, y1 in regions:
        x0, y0 = max(int(np.floor(x0)), 0), max(int(np.floor(y0)), 0)
        x1, y1 = min(int(np.ceil(x1)), w), min(int(np.ceil(y1)), h)
        if x1 <= x0 or y1 <= y0:
            continue
        cx0, cy0 = max(x0 - margin, 0), max(y0 - margin, 0)
        crop = img[cy0: min(y1 + margin, h), cx0: min(x1 + margin, w)]
        inner = (x0 - cx0, y0 - cy0, x1 - cx0, y1 - cy0)
        for d in _detect(crop, config, grain, config.gate_min_sigma, config.gate_min_contrast_db, config.max_per_gate,
                         inner, config.gate_background_px):
            x, y = d.x + cx0, d.y + cy0
            if x0 <= x < x1 and y0 <= y < y1 and not any((x - o.x) ** 2 + (y - o.y) ** 2 < config.min_distance_px**2 for o in out):
                strong = d.contrast_db >= config.min_contrast_db and d.strong
                out.append(Detection(x, y, d.cov, d.contrast_db, d.area_px, d.saturated, strong))
    out.sort(key=lambda d: -d.contrast_db)
    return out


def _detect(img: np.ndarray, config: DetectorConfig, grain: tuple[float, float], min_sigma: float,
            min_contrast_db: float, max_candidates: int, inner=None, background_px=None) -> list[Detection]:
    """Candidates of ``img`` (maxima inside ``inner`` = (x0, y0, x1, y1) only, when given)."""
    gx, gy = grain
    f = img.astype(np.float32)
    s = cv2.GaussianBlur(f, (0, 0), sigmaX=max(gx, 0.5), sigmaY=max(gy, 0.5), borderType=cv2.BORDER_REFLECT)
    # robust background: local median (blobs, pools and shadows do not inflate it) and one robust
    # spread of the filtered speckle around it (1.4826 MAD over the frame)
    ksize = min(background_px or config.background_px, (min(img.shape) - 1) | 1)
    mu = _local_median(np.clip(s + 0.5, 0, 255).astype(np.uint8), max(ksize, 3))
    dev = s - mu
    sd = max(1.4826 * float(np.median(np.abs(dev[::2, ::2]))), 1.0)
    per_db = 255.0 / config.dynamic_range_db
    strong = (dev > min_sigma * sd) & (dev > min_contrast_db * per_db)
    if not strong.any():
        return []
    r = max(1, int(round(config.min_distance_px)))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    peaks = (s >= cv2.dilate(s, kernel)) & strong
    # a solid black region (outside a sector scan, an acoustic shadow in a blood pool; not the
    # scattered zeros of a noise floor) has no background statistics: a maximum whose background
    # window reaches into it takes its background from the rest of the window only
    outside = cv2.erode((img == 0).astype(np.uint8), np.ones((7, 7), np.uint8))
    if outside.any():
        frac = cv2.boxFilter(outside.astype(np.float32), -1, (ksize, ksize), borderType=cv2.BORDER_REFLECT)
        h, w = img.shape
        half = ksize // 2
        for y, x in zip(*np.nonzero(peaks & (frac >= 0.05))):
            win = (slice(max(y - half, 0), min(y + half + 1, h)), slice(max(x - half, 0), min(x + half + 1, w)))
            inside = s[win][outside[win] == 0]
            mu[y, x] = float(np.median(inside)) if inside.size else 255.0
            dev[y, x] = s[y, x] - mu[y, x]
            peaks[y, x] = bool(dev[y, x] > min_sigma * sd and dev[y, x] > min_contrast_db * per_db)
    ays, axs = np.nonzero(peaks)  # the strongest maxima anywhere: the rivals of a candidate's blob
    top = np.argsort(-dev[ays, axs])[: 4 * max(max_candidates, 4)]
    ays, axs = ays[top], axs[top]
    if inner is not None:
        keep = np.zeros_like(peaks)
        keep[inner[1]: inner[3], inner[0]: inner[2]] = True
        peaks &= keep
    ys, xs = np.nonzero(peaks)
    score = dev[ys, xs]
    order = np.argsort(-score)[: 2 * max_candidates]
    nearest = -1  # inside a search window, the maximum nearest its centre (the prediction) is
    if inner is not None and len(xs):  # always a candidate, however many brighter ones surround it
        cx, cy = 0.5 * (inner[0] + inner[2] - 1), 0.5 * (inner[1] + inner[3] - 1)
        j = int(np.argmin((xs - cx) ** 2 + (ys - cy) ** 2))
        hit = np.nonzero(order == j)[0]
        if hit.size:
            nearest = int(hit[0])
        else:
            order, nearest = np.append(order, j), len(order)
    ys, xs = ys[order], xs[order]
    dip = 1.0 * per_db  # two maxima are two blobs when the filtered image dips >= 1 dB between them
    reach = 2 * config.window_px
    out: list[Detection] = []
    n_strongest = 0
    for i in range(len(xs)):
        if n_strongest >= max_candidates and i != nearest:
            continue
        xi, yi = int(xs[i]), int(ys[i])
        near = (np.abs(axs - xi) <= reach) & (np.abs(ays - yi) <= reach) & ((axs != xi) | (ays != yi))
        rivals = [(int(x), int(y)) for x, y in zip(axs[near], ays[near]) if _dips(s, xi, yi, int(x), int(y), dip)]
        det = _refine(f, s, mu, int(xs[i]), int(ys[i]), config, (gx, gy), rivals,
                      bool(dev[ys[i], xs[i]] > config.min_sigma * sd))
        if det is None:
            continue
        if any((det.x - o.x) ** 2 + (det.y - o.y) ** 2 < config.min_distance_px**2 for o in out):
            continue  # two maxima of the same blob
        out.append(det)
        n_strongest += i != nearest
    return out


def _axial_segment(prof: np.ndarray, at: int, step: float) -> tuple[int, int]:
    """The run ``[lo, hi)`` of an axial profile containing index ``at``, the profile cut at every
    valley it falls into by ``step`` from a peak and climbs out of by ``step`` (echoes stacked
    along the beam, each with its tail)."""
    cuts = []
    peak = valley = float(prof[0])
    valley_i = 0
    for i in range(1, len(prof)):
        v = float(prof[i])
        if v < valley:
            valley, valley_i = v, i
        if peak - valley >= step and v - valley >= step:  # fell and climbed back: a new echo starts
            cuts.append(valley_i)
            peak = valley = v
            valley_i = i
        elif v > peak and peak - valley < step:  # no valley of note yet: the peak moves up
            peak = valley = v
            valley_i = i
    bounds = [0] + cuts + [len(prof)]
    for lo, hi in zip(bounds[:-1], bounds[1:]):
        if lo <= at < hi:
            return lo, hi
    return 0, len(prof)


def _local_median(u8: np.ndarray, ksize: int) -> np.ndarray:
    """Median over a ``ksize`` window (float32).  Wide windows (>= 15 px) are taken on the image
    decimated by 2 and interpolated back: the background varies over far more than 2 px, and a
    wide median is the detector's most expensive step (4x less work)."""
    if ksize < 15 or min(u8.shape) < 2 * ksize:
        return cv2.medianBlur(u8, ksize).astype(np.float32)
    small = cv2.medianBlur(np.ascontiguousarray(u8[::2, ::2]), (ksize // 2) | 1)
    up = cv2.resize(small, (u8.shape[1] + u8.shape[1] % 2, u8.shape[0] + u8.shape[0] % 2),
                    interpolation=cv2.INTER_LINEAR)
    return up[: u8.shape[0], : u8.shape[1]].astype(np.float32)


def _dips(s, x0, y0, x1, y1, dip) -> bool:
    """True when the filtered image falls by at least ``dip`` below the lower of two maxima
    somewhere on the segment between them (they are two blobs, not one)."""
    n = max(abs(x1 - x0), abs(y1 - y0))
    if n < 2:
        return False
    k = np.arange(n + 1)
    vals = s[(y0 + (k * (y1 - y0) + n // 2) // n), (x0 + (k * (x1 - x0) + n // 2) // n)]
    return bool(vals.min() < min(vals[0], vals[-1]) - dip)


def _refine(f, s, mu, xc, yc, cfg: DetectorConfig, grain, rivals=(), strong=True) -> Detection | None:
    """Weighted centroid of the blob at the maximum (xc, yc); pixels nearer (in grain units) to a
    rival maximum, separated from this one by a dip, belong to the rival's blob."""
    grain_y = grain[1]
    h, w = f.shape
    win = cfg.window_px
    x0, x1 = max(xc - win, 0), min(xc + win + 1, w)
    y0, y1 = max(yc - win, 0), min(yc + win + 1, h)
    patch = s[y0:y1, x0:x1]
    peak = float(s[yc, xc])
    mask = patch >= peak - cfg.region_db * 255.0 / cfg.dynamic_range_db
    xx1 = np.arange(x0, x1, dtype=np.float64)[None, :]
    yy1 = np.arange(y0, y1, dtype=np.float64)[:, None]
    if rivals:
        gx_, gy_ = max(grain[0], 0.5), max(grain[1], 0.5)
        own = ((xx1 - xc) / gx_) ** 2 + ((yy1 - yc) / gy_) ** 2
        for rx, ry in rivals:
            mask &= own <= ((xx1 - rx) / gx_) ** 2 + ((yy1 - ry) / gy_) ** 2
    mask = mask.astype(np.uint8)
    n, labels = cv2.connectedComponents(mask, connectivity=8)
    lab = labels[yc - y0, xc - x0]
    if lab == 0:
        return None
    region = labels == lab
    # proximal echo: a blob longer along the beam than an echo, brightest in its top third and
    # at least 3 dB dimmer in its bottom third (a comet tail of decaying echoes below a metal jaw)
    # is cut to its first echo; a smooth streak (an oblique string) is kept whole
    raw = f[y0:y1, x0:x1]
    rows = np.nonzero(region.any(axis=1))[0]
    long_blob = rows.size and rows[-1] - rows[0] > 6.0 * max(grain_y, 0.5)
    if long_blob:
        prof = np.where(region, raw, -np.inf)[rows[0]: rows[-1] + 1].max(axis=1)  # axial profile
        # a second echo below a comet tail (another jaw): the axial profile falls by >= 3 dB along the
        # tail and rises again by >= 3 dB; the blob is cut at that valley and this maximum keeps its part
        seg_lo, seg_hi = _axial_segment(prof, yc - y0 - rows[0], 3.0 * 255.0 / cfg.dynamic_range_db)
        if seg_lo > 0 or seg_hi < len(prof):
            keep = np.zeros_like(region)
            keep[rows[0] + seg_lo: rows[0] + seg_hi] = True
            region &= keep
            rows = np.nonzero(region.any(axis=1))[0]
            prof = prof[seg_lo:seg_hi]
            long_blob = rows[-1] - rows[0] > 6.0 * max(grain_y, 0.5)
    if long_blob:
        third = max(len(prof) // 3, 1)
        decays = prof[:third].mean() - prof[-third:].mean() >= 3.0 * 255.0 / cfg.dynamic_range_db
        if int(np.argmax(prof)) < third and decays:
            # first local maximum of the raw axial profile from the top, then its half-maximum width
            step = 3.0 * 255.0 / cfg.dynamic_range_db
            best = 0
            for i in range(1, len(prof)):
                if prof[i] > prof[best]:
                    best = i
                elif prof[i] < prof[best] - step:
                    break
            first = int(rows[0]) + best
            half = max(1.1774 * grain_y, 1.0)
            keep = np.zeros_like(region)
            keep[max(int(np.floor(first - half)), 0): int(np.ceil(first + half)) + 1] = True
            region &= keep
    per_neper = cfg.dynamic_range_db / 255.0 / 20.0 * np.log(10.0)
    bg = np.exp(mu[yc, xc] * per_neper)
    wgt = np.where(region, np.maximum(np.exp(raw * per_neper) - bg, 0.0), 0.0)
    tot = wgt.sum()
    if not tot > 0:
        return None
    mx = float((wgt * xx1).sum() / tot)
    my = float((wgt * yy1).sum() / tot)
    n_eff = tot**2 / max(float((wgt**2).sum()), 1e-30)
    dx, dy = xx1 - mx, yy1 - my
    cov = np.array([[(wgt * dx * dx).sum(), (wgt * dx * dy).sum()],
                    [(wgt * dx * dy).sum(), (wgt * dy * dy).sum()]]) / tot / n_eff
    cov += np.eye(2) * (1.0 / 12.0) / n_eff  # pixel quantisation
    contrast_db = (peak - float(mu[yc, xc])) * cfg.dynamic_range_db / 255.0
    return Detection(mx, my, cov, contrast_db, int(region.sum()), bool(raw[region].max() >= 254.5), strong)
