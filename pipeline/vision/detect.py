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

import dataclasses
from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np

from usvs.pipeline.vision.refine import (AMBIGUOUS_DIP_FACTOR, HWHM_PER_SIGMA, MIN_GRAIN_PX, BlobParams, _dip_depth,
                                         _valley_grey, arc_centroid, refine_blob)

__all__ = ["Detection", "DetectorConfig", "Grain", "detect_blobs", "estimate_grain", "estimate_grain_px", "estimate_arc_grain",
           "DEFAULT_GRAIN_PX"]

#: a normal distribution's standard deviation over its median absolute deviation, 1 / Phi^-1(3/4)
#: (to the 4 decimals the detector was tuned with)
MAD_TO_SIGMA = 1.4826
#: log compression narrows the autocovariance of fully developed speckle by about 20 % (measured
#: on rendered speckle)
_LOG_NARROWING = 0.8
#: the grain estimate: high-pass by the image minus its box mean over this many px ...
_GRAIN_BOX_PX = 31
#: ... on the pixels whose local mean is mid-grey (speckle neither black nor saturated) ...
_GRAIN_MID_GREY = (40, 215)
#: ... unless fewer than this many pixels are: then on all of them (a noise floor) ...
_GRAIN_MIN_PIXELS = 2000
#: ... clipped at this many robust standard deviations (bright echoes do not count) ...
_GRAIN_CLIP_SIGMA = 2.5
#: ... the autocovariance taken to this lag (px); grain sigmas clipped to [MIN_GRAIN_PX, this]
_GRAIN_MAX_LAG = 30
MAX_GRAIN_PX = 6.0
_GRAIN_FLAT_PX = 1.0  # the grain of an image with no speckle variance at all
#: the grain of a frame with neither speckle nor echoes (px): a typical PSF sigma at 0.1-0.2 mm pixels
DEFAULT_GRAIN_PX = (2.0, 2.0)
#: the echoes' grain (_echo_grain): the image smoothed at this sigma (px) against quantisation ...
_ECHO_SMOOTH_PX = 1.0
#: ... the maxima standing this far over the region's median (dB) ...
_ECHO_OVER_FLOOR_DB = 12.0
#: ... the brightest this many, at least _ECHO_MIN_PEAKS of them with a measurable width ...
_ECHO_PEAKS = 20
_ECHO_MIN_PEAKS = 3
#: ... measured down to this below the peak (an amplitude's half maximum), within this many px
_HALF_MAX_DB = 20.0 * np.log10(2.0)
_ECHO_MAX_HALF_PX = 30
_MIN_SPREAD_GREY = 1e-3  # floor of the grain estimate's robust spread (grey levels)
#: the polar grain (estimate_arc_grain) is measured at these steps along the arc (px at the mid
#: range), the next while it is no speckle's or comes out this close to MAX_GRAIN_PX (the cap)
_ARC_GRAIN_STEPS_PX = (1, 4, 16)
_ARC_GRAIN_CAPPED = 0.95
#: a solid black region (outside a sector scan) is black over this opening (px), not scattered zeros
_BLACK_OPENING_PX = 7
#: the speckle spread is at least one grey level (an 8-bit image quantises it)
_MIN_SPREAD_SD_GREY = 1.0
#: the strongest maxima of a crop that are a candidate's rivals: this many per candidate (and at
#: least this many candidates' worth)
_RIVALS_PER_CANDIDATE = 4
#: candidates refined: this many times the candidates kept (refinement rejects some)
_REFINED_PER_KEPT = 2
#: two maxima are two blobs when the filtered image dips by this between them (dB)
_DIP_DB = 1.0
#: the axial valley that cuts a long blob, and a comet tail's decay (dB)
_AXIAL_STEP_DB = 3.0
#: rivals count within this many blob windows of a candidate
_RIVAL_REACH_WINDOWS = 2
#: a search window's crop: a background window and a blob window around it, plus this (px)
_CROP_SLACK_PX = 2
#: the clutter density's tail (see _clutter_density) is fitted on at least this many maxima, its
#: scale taken no finer than this (grey levels)
_TAIL_MIN_MAXIMA = 8
_MIN_TAIL_SCALE_GREY = 0.5
#: the speckle's pull on a blob's peak (refine.py's log-peak fit) across the beam, over the pull
#: along it in grains (measured on the rendered 10 dB echoes of ``usvs bench track``: 0.62 px RMS,
#: claimed 1.06 px with the second moments' part, which dominates)
_LATERAL_PULL = 0.4
#: two maxima on a convex array's arc are one echo's within this many beam grains in range and
#: arc grains along the arc (a wire's arc spans a few; two wires farther apart are resolved)
_ARC_MERGE_BEAM_GRAINS = 2.0
_ARC_MERGE_ARC_GRAINS = 2.0
#: local medians over windows this wide (px) or wider are taken on the image decimated by 2
_DECIMATED_MEDIAN_PX = 15


@dataclass(frozen=True)
class DetectorConfig:
    """Detector parameters (pixels and dB; ``dynamic_range_db`` is the scanner's log compression).

    Attributes
    ----------
    grain_px : tuple of float or None
        The speckle grain sigma (x, y) px; None: estimated from the image.
    min_sigma, min_contrast_db : float
        A whole-frame blob stands this many robust standard deviations and dB over its background
        (``gate_*``: the lower thresholds inside the tracker's search windows).
    metal_echoes : bool
        Blobs are metal echoes with comet tails: cut at the first echo's leading edge.
    """

    grain_px: tuple[float, float] | None = None  # speckle grain sigma (x, y); None = estimate
    background_px: int = 41
    min_sigma: float = 3.0  # whole-frame search
    min_contrast_db: float = 6.0
    gate_min_sigma: float = 1.5  # inside the tracker's search windows, where the gate rules out clutter
    gate_min_contrast_db: float = 3.0
    max_per_gate: int = 2  # strongest candidates refined per search window
    gate_background_px: int = 25  # background median window inside search windows
    region_db: float = 6.0
    taper_db: float = 6.0  # a blob pixel's weight ramps up from 0 over this much above the region's edge
    window_px: int = 12
    min_distance_px: float = 3.0
    max_candidates: int = 12
    dynamic_range_db: float = 60.0
    interference_db: float = 6.0  # contrast at which speckle moves a blob's centroid by one grain
    metal_echoes: bool = False  # the features are metal (jaws): a comet tail's first echo by its leading edge
    #: a convex array's apex (x, y) px (above the image: y < 0): a blob standing ``arc_region_db``
    #: plus ``interference_db`` over its background is centred in the array's polar geometry, over
    #: its region down to ``arc_region_db`` below its peak (refine.arc_centroid: an echo smeared
    #: along its arc is centred on the echo); fainter blobs (speckle would enter so wide a region)
    #: have their peak fitted in that geometry over the arc's grain (refine._polar_peak_fit), and
    #: maxima of one arc are one detection (_one_arc)
    apex_px: tuple[float, float] | None = None
    arc_region_db: float = 20.0
    #: with ``apex_px``: the speckle grain sigma along the arc (rad) and along the beam (px)
    #: (:func:`estimate_arc_grain`; None: estimated on each frame searched): every blob's peak is
    #: fitted in the polar geometry over a window of that grain (refine._polar_peak_fit)
    arc_grain: tuple[float, float] | None = None

    @property
    def grey_per_neper(self) -> float:
        """Grey levels per neper of echo amplitude under the log compression (255 grey levels
        span ``dynamic_range_db``)."""
        return 255.0 / (self.dynamic_range_db / 20.0 * np.log(10.0))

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
    #: maxima of the blob's neighbourhood (the search window's crop, or the frame) at least as bright
    #: as it, other than itself, per px^2: the density of clutter that could be taken for it
    clutter_density: float = 0.0


class Grain(NamedTuple):
    """A grain estimate: sigma along x (columns) and y (rows), px, and what it was measured on:
    ``speckle`` (the image's autocorrelation), ``echoes`` (the bright echoes' own half widths: no
    speckle, e.g. a water phantom) or ``default`` (neither: :data:`DEFAULT_GRAIN_PX`)."""

    x: float
    y: float
    source: str


def estimate_grain_px(image: np.ndarray, mask: np.ndarray | None = None) -> tuple[float, float]:
    """Speckle grain sigma (x, y) in pixels from the image's autocorrelation.

    Parameters
    ----------
    image : ndarray (rows, cols) uint8
        A B-mode frame with speckle.
    mask : ndarray (rows, cols) bool, optional
        The imaging region (:mod:`usvs.pipeline.vision.mask`): only pixels inside count.

    Returns
    -------
    tuple of float
        The grain's Gaussian sigma along x (columns) and y (rows), px (:func:`estimate_grain`
        says what it was measured on).

    Example
    -------
    >>> import numpy as np, usvs
    >>> setup = usvs.load_scene("strings")
    >>> frame = usvs.Renderer(setup.probe, setup.scene).render(setup.start, 0)
    >>> [round(float(g), 2) for g in usvs.estimate_grain_px(frame.image)]
    [0.53, 0.53]
    """
    g = estimate_grain(image, mask)
    return g.x, g.y


def estimate_grain(image: np.ndarray, mask: np.ndarray | None = None) -> Grain:
    """The grain sigma (x, y) px of a B-mode frame, and what it was measured on (:class:`Grain`).

    Notes
    -----
    **Speckle**: the image is high-passed (minus its 31 px box mean: organs, pools and shadows do
    not count) and clipped at 2.5 robust standard deviations (nor do bright echoes); only pixels
    inside ``mask`` whose local mean is mid-gray (speckle neither black nor saturated) enter,
    through a masked autocovariance (solid black regions, outside a sector, and the box's width
    around them left out).  The half-width at half maximum along each axis is divided by
    ``HWHM_PER_SIGMA`` (a Gaussian's HWHM / sigma) and by ``_LOG_NARROWING`` (0.8), because log
    compression narrows the autocovariance of fully developed speckle by about 20 % (measured on
    rendered speckle); clipped to [0.5, 6] px.  With fewer than 2000 mid-grey pixels, every pixel
    inside enters (a water tank's noise floor has a grain too).  **Echoes**: where the
    autocovariance does not fall to half within 30 px or most pixels equal their local mean (no
    speckle and no noise: a black frame with bright echoes, as PLUS's fCal recordings), the grain
    is the echoes' point-spread function: the median half width at -6 dB of the brightest maxima
    standing 12 dB over the floor (:func:`_echo_grain`).  **Default**: neither
    (no echo either): :data:`DEFAULT_GRAIN_PX`.
    """
    img = np.asarray(image, dtype=np.float32)
    inside = np.ones(img.shape, bool) if mask is None else np.asarray(mask, bool)
    speckle = inside
    black = cv2.erode((img == 0).astype(np.uint8), np.ones((_BLACK_OPENING_PX, _BLACK_OPENING_PX), np.uint8))
    if black.any() and not black.all():  # solid black (outside a sector) is no speckle, nor is its edge
        speckle = inside & (cv2.dilate(black, np.ones((_GRAIN_BOX_PX, _GRAIN_BOX_PX), np.uint8)) == 0)
    local = cv2.boxFilter(img, -1, (_GRAIN_BOX_PX, _GRAIN_BOX_PX), borderType=cv2.BORDER_REFLECT)
    hp = img - local
    sel = ((local > _GRAIN_MID_GREY[0]) & (local < _GRAIN_MID_GREY[1]) & speckle).astype(np.float32)
    if sel.sum() < _GRAIN_MIN_PIXELS:
        sel = speckle.astype(np.float32)  # no mid-grey speckle: the noise floor's own grain
    mad = float(np.median(np.abs(hp[sel > 0]))) if sel.any() else 0.0
    if sel.sum() >= _GRAIN_MIN_PIXELS and mad > 0:  # MAD 0: most pixels flat (black): no speckle, no noise
        spread = max(MAD_TO_SIGMA * mad, _MIN_SPREAD_GREY)
        hp = np.clip(hp, -_GRAIN_CLIP_SIGMA * spread, _GRAIN_CLIP_SIGMA * spread) * sel
        hp -= sel * (hp.sum() / sel.sum())
        gx, gy = _grain_along(hp, sel, 1), _grain_along(hp, sel, 0)
        if gx is not None and gy is not None:
            return Grain(gx, gy, "speckle")
    echo = _echo_grain(img, inside)
    return echo if echo is not None else Grain(*DEFAULT_GRAIN_PX, "default")


def _echo_grain(img: np.ndarray, inside: np.ndarray) -> Grain | None:
    """The echoes' point-spread sigma (x, y) px: at each of the ``_ECHO_PEAKS`` brightest maxima
    (of the image smoothed at ``_ECHO_SMOOTH_PX``) inside the region standing ``_ECHO_OVER_FLOOR_DB``
    over its median (the floor), the half width along the row and the column down to 6 dB below
    the peak (an amplitude's half maximum, log compression at the default 60 dB), the smoothing
    taken out in quadrature; the median over the maxima, clipped to [0.5, 6] px.  None without
    ``_ECHO_MIN_PEAKS`` such maxima."""
    s = cv2.GaussianBlur(img, (0, 0), _ECHO_SMOOTH_PX)
    per_db = 255.0 / DetectorConfig.dynamic_range_db
    floor = float(np.median(img[inside])) if inside.any() else 0.0
    peaks = (s >= cv2.dilate(s, np.ones((7, 7), np.uint8))) & inside & (s > floor + _ECHO_OVER_FLOOR_DB * per_db)
    ys, xs = np.nonzero(peaks)
    order = np.argsort(-s[ys, xs])[:_ECHO_PEAKS]
    half = _HALF_MAX_DB * per_db
    widths = [(_half_width(s[y], x, half), _half_width(s[:, x], y, half)) for y, x in zip(ys[order], xs[order])]
    widths = np.array([w for w in widths if w[0] is not None and w[1] is not None], dtype=np.float64).reshape(-1, 2)
    if len(widths) < _ECHO_MIN_PEAKS:
        return None
    sig = np.sqrt(np.maximum((np.median(widths, axis=0) / HWHM_PER_SIGMA) ** 2 - _ECHO_SMOOTH_PX**2, 0.0))
    gx, gy = np.clip(sig, MIN_GRAIN_PX, MAX_GRAIN_PX)
    return Grain(float(gx), float(gy), "echoes")


def _half_width(profile: np.ndarray, at: int, drop: float) -> float | None:
    """Half the width (px, interpolated) of the run of ``profile`` around its peak ``at`` that stays
    within ``drop`` of the peak; None when it reaches the profile's end or ``_ECHO_MAX_HALF_PX``."""
    level = profile[at] - drop
    sides = []
    for step in (-1, 1):
        k = at
        while 0 <= k + step < profile.size and profile[k + step] >= level and abs(k - at) < _ECHO_MAX_HALF_PX:
            k += step
        if not 0 <= k + step < profile.size or abs(k - at) >= _ECHO_MAX_HALF_PX:
            return None
        a, b = profile[k], profile[k + step]
        sides.append(abs(k - at) + (a - level) / max(a - b, 1e-6))
    return 0.5 * (sides[0] + sides[1])


def estimate_arc_grain(image: np.ndarray, apex: tuple[float, float], mask: np.ndarray | None = None) -> tuple[float, float]:
    """The speckle grain of a convex array's frame in its polar geometry about ``apex`` (x, y) px:
    sigma along the arc (rad: the lateral PSF is an angle) and along the beam (px).

    The frame is resampled (bilinear) on a polar grid covering it (1 px steps in range, the arc's
    1 px at the mid range in angle; black outside the frame or ``mask``) and its grain taken by
    :func:`estimate_grain` there (the speckle's, or the echoes' in a water phantom): a Cartesian
    grain mixes the arc and the beam wherever the beams are tilted.  A wide beam's grain along the
    arc is longer than the estimate measures (:data:`MAX_GRAIN_PX`): the arc is then sampled at 4
    and 16 px steps (``_ARC_GRAIN_STEPS_PX``) until it is measured (a 2 mm aperture at 5 MHz,
    PSF sigma_theta 0.062 rad: measured 0.062-0.067 rad on rendered frames).
    """
    img = np.asarray(image, dtype=np.float32)
    if mask is not None:
        img = np.where(np.asarray(mask, bool), img, np.float32(0.0))
    h, w = img.shape
    ax, ay = apex
    cx, cy = np.array([0.0, w - 1.0, 0.0, w - 1.0]), np.array([0.0, 0.0, h - 1.0, h - 1.0])
    near_x, near_y = min(max(ax, 0.0), w - 1.0), min(max(ay, 0.0), h - 1.0)  # the frame's point nearest the apex
    r_lo, r_hi = float(np.hypot(near_x - ax, near_y - ay)), float(np.hypot(cx - ax, cy - ay).max())
    t = np.arctan2(cx - ax, cy - ay)
    r_mid = max(0.5 * (r_lo + r_hi), 1.0)
    first = None
    for step in _ARC_GRAIN_STEPS_PX:  # coarser steps along the arc while its grain is too long to measure
        rr, tt = np.meshgrid(np.arange(r_lo, r_hi + 1.0), np.arange(t.min(), t.max(), step / r_mid), indexing="ij")
        polar = cv2.remap(img, (ax + rr * np.sin(tt)).astype(np.float32), (ay + rr * np.cos(tt)).astype(np.float32),
                          cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0.0)
        g = estimate_grain(np.clip(polar + 0.5, 0, 255).astype(np.uint8))
        first = first or g  # the beam's grain is measured at 1 px steps
        if g.source == "speckle" and g.x < _ARC_GRAIN_CAPPED * MAX_GRAIN_PX:
            return g.x * step / r_mid, (first if first.source == "speckle" else g).y
    return first.x / r_mid, first.y  # no speckle (a water phantom: the echoes' grain), or too long at every step


def _grain_along(hp: np.ndarray, mask: np.ndarray, axis: int) -> float | None:
    """Grain sigma (px) along ``axis`` of the masked high-passed image ``hp``: the half width at
    half maximum of its masked autocovariance (see :func:`estimate_grain`), clipped to
    [``MIN_GRAIN_PX``, ``MAX_GRAIN_PX``]; None when it does not fall to half within ``_GRAIN_MAX_LAG``
    (not speckle)."""
    n = hp.shape[axis]
    f = np.fft.rfft(hp, n=2 * n, axis=axis)
    fm = np.fft.rfft(mask, n=2 * n, axis=axis)
    num = np.fft.irfft(np.abs(f) ** 2, axis=axis).sum(axis=1 - axis)[:_GRAIN_MAX_LAG]
    den = np.fft.irfft(np.abs(fm) ** 2, axis=axis).sum(axis=1 - axis)[:_GRAIN_MAX_LAG]
    ac = num / np.maximum(den, 1.0)
    if not ac[0] > 0:
        return _GRAIN_FLAT_PX
    ac = ac / ac[0]
    below = np.nonzero(ac < 0.5)[0]
    if below.size == 0:
        return None  # no speckle: its autocovariance does not fall to half within _GRAIN_MAX_LAG
    k = int(below[0])
    hwhm = k - 1 + (ac[k - 1] - 0.5) / max(ac[k - 1] - ac[k], 1e-9)
    return float(np.clip(hwhm / HWHM_PER_SIGMA / _LOG_NARROWING, MIN_GRAIN_PX, MAX_GRAIN_PX))


def detect_blobs(image: np.ndarray, config: DetectorConfig = DetectorConfig(),
                 grain_px: tuple[float, float] | None = None, regions=None, mask=None) -> list[Detection]:
    """Detect bright blobs in an 8-bit B-mode image, with sub-pixel centroids; strongest first.

    Parameters
    ----------
    image : ndarray (rows, cols) uint8
        A B-mode frame (any scanner's).
    config : DetectorConfig
    grain_px : tuple of float, optional
        The speckle grain sigma (x, y) px (:func:`estimate_grain_px`; default: estimated here).
    regions : list of tuple, optional
        Search windows ``(x0, y0, x1, y1)`` (px, inclusive-exclusive; :meth:`Tracker.search_regions`);
        each is processed with a margin for the background statistics and only blobs centred
        inside it are kept.
    mask : ndarray (rows, cols) bool, optional
        The imaging region (:func:`usvs.pipeline.vision.mask.imaging_mask`): pixels outside are
        black to the detector (no blob, no background statistics there: burned-in text, rulers).

    Returns
    -------
    list of Detection
        ``x``, ``y`` (px, column and row), ``cov`` (2, 2) px^2, ``contrast_db``, ``area_px``, ...

    Example
    -------
    >>> import usvs
    >>> setup = usvs.load_scene("strings")
    >>> frame = usvs.Renderer(setup.probe, setup.scene).render(setup.start, 0)
    >>> blobs = usvs.detect_blobs(frame.image)
    >>> sorted((round(b.x), round(b.y)) for b in blobs[:2])  # the two string echoes (px)
    [(541, 543), (613, 176)]
    """
    img = np.asarray(image)
    if img.ndim != 2:
        raise ValueError(f"detect_blobs: expected a 2-D grayscale image, got shape {img.shape}")
    if img.dtype != np.uint8:
        raise ValueError(f"detect_blobs: expected 8-bit pixels, got {img.dtype}")
    if mask is not None:
        inside = np.asarray(mask, bool)
        if inside.shape != img.shape:
            raise ValueError(f"detect_blobs: mask of shape {inside.shape} for an image of shape {img.shape}")
        img = np.where(inside, img, np.uint8(0))
    grain = grain_px or config.grain_px or estimate_grain_px(img, mask)
    config = _with_arc_grain(config, img, mask)
    if regions is None and mask is not None:  # the whole frame: the region's bounding box is enough
        x, y, w, h = cv2.boundingRect(inside.astype(np.uint8))
        if w == 0 or h == 0:
            return []
        found = _detect(img[y:y + h, x:x + w], _in_crop(config, x, y), grain, config.min_sigma, config.min_contrast_db,
                        config.max_candidates)
        return [dataclasses.replace(d, x=d.x + x, y=d.y + y) for d in found]
    if regions is None:
        return _detect(img, config, grain, config.min_sigma, config.min_contrast_db, config.max_candidates)
    h, w = img.shape
    margin = config.gate_background_px // 2 + config.window_px + _CROP_SLACK_PX
    wins = []  # the windows, clipped to the frame, and their crops with the background margin
    for x0, y0, x1, y1 in regions:
        x0, y0 = max(int(np.floor(x0)), 0), max(int(np.floor(y0)), 0)
        x1, y1 = min(int(np.ceil(x1)), w), min(int(np.ceil(y1)), h)
        if x1 > x0 and y1 > y0:
            wins.append(((x0, y0, x1, y1), (max(x0 - margin, 0), max(y0 - margin, 0), min(x1 + margin, w),
                                            min(y1 + margin, h))))
    out: list[Detection] = []
    for group in _overlapping(wins):  # windows whose crops overlap share one pass over their union
        cx0, cy0 = min(c[0] for _, c in group), min(c[1] for _, c in group)
        cx1, cy1 = max(c[2] for _, c in group), max(c[3] for _, c in group)
        shifted = [tuple((x0 - cx0, y0 - cy0, x1 - cx0, y1 - cy0) for x0, y0, x1, y1 in pair) for pair in group]
        found = _detect(img[cy0:cy1, cx0:cx1], _in_crop(config, cx0, cy0), grain, config.gate_min_sigma, config.gate_min_contrast_db,
                        config.max_per_gate, shifted, config.gate_background_px)
        for ((x0, y0, x1, y1), _), dets in zip(group, found):
            for d in dets:
                x, y = d.x + cx0, d.y + cy0
                if x0 <= x < x1 and y0 <= y < y1 and not any((x - o.x) ** 2 + (y - o.y) ** 2 < config.min_distance_px**2
                                                             for o in out):
                    strong = d.contrast_db >= config.min_contrast_db and d.strong
                    out.append(Detection(x, y, d.cov, d.contrast_db, d.area_px, d.saturated, strong, d.clutter_density))
    out.sort(key=lambda d: -d.contrast_db)
    return out


def _with_arc_grain(config: DetectorConfig, img: np.ndarray, mask) -> DetectorConfig:
    """``config`` with its convex array's grain (:func:`estimate_arc_grain` of the frame ``img``)
    when it has an apex and no grain yet."""
    if config.apex_px is None or config.arc_grain is not None:
        return config
    return dataclasses.replace(config, arc_grain=estimate_arc_grain(img, config.apex_px, mask))


def _in_crop(config: DetectorConfig, x0: int, y0: int) -> DetectorConfig:
    """``config`` for a crop whose top-left pixel is (x0, y0) of the frame (the apex in its pixels)."""
    if config.apex_px is None:
        return config
    return dataclasses.replace(config, apex_px=(config.apex_px[0] - x0, config.apex_px[1] - y0))


def _overlapping(wins):
    """The windows grouped so that crops that overlap (directly or through others) are together."""
    groups = []
    for win in wins:
        joined = [g for g in groups if any(win[1][0] < c[2] and c[0] < win[1][2] and win[1][1] < c[3] and c[1] < win[1][3]
                                           for _, c in g)]
        merged = [win] + [x for g in joined for x in g]
        groups = [g for g in groups if not any(g is j for j in joined)] + [merged]
    return groups


class _Planes(NamedTuple):
    """The planes of a frame (or crop) the candidates are refined on, (rows, cols) float32: ``f``
    the frame, ``s`` it Gaussian-filtered at the grain, ``mu`` the local background (median of
    ``s``), ``dev = s - mu``."""

    f: np.ndarray
    s: np.ndarray
    mu: np.ndarray
    dev: np.ndarray


def _detect(img: np.ndarray, config: DetectorConfig, grain: tuple[float, float], min_sigma: float,
            min_contrast_db: float, max_candidates: int, windows=None, background_px=None):
    """Candidates of ``img``: a list of detections; with ``windows`` (pairs of a search window and
    its crop, (x0, y0, x1, y1) each, in ``img``'s pixels) one list per window, of the maxima inside
    it (``max_candidates`` per window), the speckle spread taken over the window's own crop."""
    gx, gy = grain
    f = img.astype(np.float32)
    s = cv2.GaussianBlur(f, (0, 0), sigmaX=max(gx, MIN_GRAIN_PX), sigmaY=max(gy, MIN_GRAIN_PX),
                         borderType=cv2.BORDER_REFLECT)
    # robust background: local median (blobs, pools and shadows do not inflate it) and one robust
    # spread of the filtered speckle around it (MAD_TO_SIGMA MAD over the frame or the crop)
    ksize = min(background_px or config.background_px, (min(img.shape) - 1) | 1)
    # a solid black region (outside a sector scan, an acoustic shadow in a blood pool; not the
    # scattered zeros of a noise floor) holds no background: it is left out of every window
    outside = cv2.erode((img == 0).astype(np.uint8), np.ones((_BLACK_OPENING_PX, _BLACK_OPENING_PX), np.uint8))
    mu = _local_median(np.clip(s + 0.5, 0, 255).astype(np.uint8), max(ksize, 3), outside if outside.any() else None)
    planes = _Planes(f, s, mu, s - mu)
    r = max(1, int(round(config.min_distance_px)))
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    maxima = s >= cv2.dilate(s, kernel)
    per_db = 255.0 / config.dynamic_range_db
    h, w = img.shape
    out = []
    for inner, crop in windows or [(None, (0, 0, w, h))]:
        sd = _speckle_spread(planes.dev, outside, crop)
        x0, y0, x1, y1 = crop
        sub = (slice(y0, y1), slice(x0, x1))
        dev = planes.dev
        ays, axs = np.nonzero(maxima[sub] & (dev[sub] > min_sigma * sd) & (dev[sub] > min_contrast_db * per_db))
        ays, axs = ays + y0, axs + x0  # the maxima of the crop (row-major order)
        if inner is not None:
            keep = (axs >= inner[0]) & (axs < inner[2]) & (ays >= inner[1]) & (ays < inner[3])
            ys, xs = ays[keep], axs[keep]
        else:
            ys, xs = ays, axs
        # the strongest: a candidate's rivals
        top = np.argsort(-dev[ays, axs])[: _RIVALS_PER_CANDIDATE * max(max_candidates, _RIVALS_PER_CANDIDATE)]
        area = float((x1 - x0) * (y1 - y0) - (outside[sub].sum() if outside.any() else 0))
        levels = dev[ays, axs]
        order = np.argsort(levels)
        clutter = (levels[order], max(area, 1.0), axs[order].astype(np.int64), ays[order].astype(np.int64))
        out.append(_refine_candidates(planes, sd, (xs, ys), (axs[top].astype(np.int64), ays[top].astype(np.int64)),
                                      inner, config, grain, max_candidates, clutter) if len(xs) else [])
    return out[0] if windows is None else out


def _speckle_spread(dev: np.ndarray, outside: np.ndarray, crop) -> float:
    """Robust standard deviation (grey levels, >= ``_MIN_SPREAD_SD_GREY``) of the filtered speckle
    around its background, ``dev``, over the ``crop`` (x0, y0, x1, y1) on every other pixel, solid
    black regions (``outside`` non-zero) left out."""
    x0, y0, x1, y1 = crop
    spread = np.abs(dev[y0:y1:2, x0:x1:2])
    if outside.any():
        spread = spread[outside[y0:y1:2, x0:x1:2] == 0]
    return max(MAD_TO_SIGMA * _median(spread.ravel()), _MIN_SPREAD_SD_GREY) if spread.size else _MIN_SPREAD_SD_GREY


def _refine_candidates(planes: _Planes, sd: float, candidates, rivals, inner, config: DetectorConfig, grain,
                       max_candidates: int, clutter) -> list[Detection]:
    """Refined blobs at the strongest ``max_candidates`` of the maxima ``candidates = (xs, ys)``
    (and, inside a search window ``inner``, at the maximum nearest its centre); ``rivals = (axs,
    ays)``: the strongest maxima of the whole crop, the rivals of a candidate's blob; ``sd``: the
    speckle spread (grey levels); ``clutter = (levels, area)``: the crop's maxima (their ``dev``,
    sorted) and its area (px^2), for each blob's :attr:`Detection.clutter_density`."""
    gx, gy = grain
    xs, ys = candidates
    order, nearest = _candidate_order(planes.dev[ys, xs], xs, ys, inner, max_candidates)
    ys, xs = ys[order], xs[order]
    per_db = 255.0 / config.dynamic_range_db
    params = tuple(BlobParams(_RIVAL_REACH_WINDOWS * config.window_px, config.window_px, config.region_db * per_db,
                        float(gx), float(gy), _AXIAL_STEP_DB * per_db, config.dynamic_range_db, _DIP_DB * per_db,
                        config.metal_echoes, config.taper_db * per_db, *_arc_params(config)))  # plain: see refine_blob
    out: list[Detection] = []
    n_strongest = 0
    for i in range(len(xs)):
        if n_strongest >= max_candidates and i != nearest:
            continue
        xi, yi = int(xs[i]), int(ys[i])
        ok, x, y, vxx, vxy, vyy, area, saturated, contrast_db = refine_blob(
            planes.f, planes.s, planes.mu, xi, yi, rivals[0], rivals[1], params)
        if not ok:
            continue
        if config.apex_px is not None and contrast_db >= config.arc_region_db + config.interference_db:
            polar = arc_centroid(planes.f, planes.s, planes.mu, x, y, config.apex_px, config.window_px,
                                 config.arc_region_db * per_db, config.dynamic_range_db)
            x, y = polar if polar is not None else (x, y)
        # the speckle under the echo pulls its centroid by about a grain times the speckle-to-echo
        # ratio: measured on rendered echoes, sigma ~ grain 10^((6 dB - contrast) / 10) per axis
        # (along the beam; across it the peak is pulled _LATERAL_PULL times that)
        k = 10.0 ** ((config.interference_db - contrast_db) / 10.0)
        kx = _LATERAL_PULL * k
        det = Detection(x, y, np.array([[vxx + (kx * gx) ** 2, vxy], [vxy, vyy + (k * gy) ** 2]]), contrast_db, area,
                        saturated, bool(planes.dev[yi, xi] > config.min_sigma * sd),
                        _clutter_density(clutter, float(planes.dev[yi, xi]), config.region_db * per_db,
                                         _same_echo(planes.s, xi, yi, clutter, float(planes.dev[yi, xi]),
                                                    config.region_db * per_db, _DIP_DB * per_db), (xi, yi)))
        if any((det.x - o.x) ** 2 + (det.y - o.y) ** 2 < config.min_distance_px**2 for o in out):
            continue  # two maxima of the same blob
        if config.apex_px is not None and any(_one_arc(planes.s, det, o, config) for o in out):
            continue  # two maxima of one echo smeared along a convex array's arc: the stronger stays
        out.append(det)
        n_strongest += i != nearest
    return out


def _arc_params(config: DetectorConfig) -> tuple:
    """The convex array's fields of refine.BlobParams: apex (x, y) px, arc grain (rad, px); NaN
    without an apex (the Cartesian peak fit)."""
    if config.apex_px is None:
        return (np.nan,) * 4
    return (*config.apex_px, *config.arc_grain)


def _one_arc(s: np.ndarray, a: Detection, b: Detection, config: DetectorConfig) -> bool:
    """Whether detections ``a`` and ``b`` are two maxima of one echo smeared along a convex array's
    arc (``config.apex_px``, ``config.arc_grain``): at the same range to ``_ARC_MERGE_BEAM_GRAINS``
    beam grains, within ``_ARC_MERGE_ARC_GRAINS`` arc grains of each other along the arc, and the
    filtered image ``s`` along the arc between them nowhere as far below the weaker's peak as a
    valley that cuts a blob along the beam (refine._valley_grey: the noise's wander on an echo of
    that contrast, at least 3 dB; two wires at one depth: the background between them)."""
    ax, ay = config.apex_px
    sig_t, g_beam = config.arc_grain
    ra, rb = np.hypot(a.x - ax, a.y - ay), np.hypot(b.x - ax, b.y - ay)
    ta, tb = np.arctan2(a.x - ax, a.y - ay), np.arctan2(b.x - ax, b.y - ay)
    r = 0.5 * (ra + rb)
    if abs(ra - rb) > _ARC_MERGE_BEAM_GRAINS * max(g_beam, MIN_GRAIN_PX) or \
            abs(ta - tb) * r > _ARC_MERGE_ARC_GRAINS * max(r * sig_t, MIN_GRAIN_PX):
        return False
    k = np.linspace(0.0, 1.0, max(int(np.ceil(abs(ta - tb) * r)), 1) + 1)
    rr, tt = ra + k * (rb - ra), ta + k * (tb - ta)
    h, w = s.shape
    cols = np.clip(np.rint(ax + rr * np.sin(tt)).astype(int), 0, w - 1)
    rows = np.clip(np.rint(ay + rr * np.cos(tt)).astype(int), 0, h - 1)
    along = s[rows, cols]
    grey_per_db = 255.0 / config.dynamic_range_db
    dip = _valley_grey(min(a.contrast_db, b.contrast_db) * grey_per_db, 1.0 / config.grey_per_neper, grey_per_db,
                       _AXIAL_STEP_DB * grey_per_db)
    return bool(along.min() > min(along[0], along[-1]) - dip)


def _same_echo(s: np.ndarray, xc: int, yc: int, clutter, level: float, span: float, dip_grey: float) -> int:
    """The maxima of ``clutter`` (see :func:`_clutter_density`) from ``level`` to ``span`` above
    it that are of the same echo as the blob's maximum (xc, yc) of ``s``, other than it: ``s``
    dips by less than ``AMBIGUOUS_DIP_FACTOR dip_grey`` between them (the crest of a string lying
    in the plane)."""
    levels, _, xs, ys = clutter
    same = 0
    for k in range(int(np.searchsorted(levels, level, side="left")),
                   int(np.searchsorted(levels, level + span, side="right"))):
        other = (xs[k], ys[k]) != (xc, yc)
        if other and _dip_depth(s, xc, yc, int(xs[k]), int(ys[k])) < AMBIGUOUS_DIP_FACTOR * dip_grey:
            same += 1
    return same


def _clutter_density(clutter, level: float, span: float, same: int = 0, at: tuple[int, int] | None = None) -> float:
    """Density (per px^2) of the maxima of a neighbourhood as bright as ``level`` to ``span``
    above it (brighter ones do not look like the blob: another, brighter echo), but the blob's
    own maximum ``at`` (x, y) px and ``same`` others (its own echo's other maxima,
    :func:`_same_echo`), from ``clutter = (levels, area, xs, ys)``: its maxima's levels (sorted,
    grey levels over the background), its area (px^2) and the maxima's positions.  Counted up to
    their median, above it an exponential tail fitted to the excesses over the median (peaks over
    a threshold; the scale from their median excess, robust to the echo among them), which gives a
    blob brighter than every maximum around the density of speckle maxima that bright.  The blob
    is not its own clutter: counted with it, a blob alone in a noise-free neighbourhood (a wire in
    water) had one maximum per crop area, ~1e-3 /px^2 in a search window, as if a speckle grain as
    bright stood beside it in every frame; without it the density is 0 there (no clutter)."""
    levels, area = clutter[0], clutter[1]
    if at is not None:
        own = np.nonzero((clutter[2] == at[0]) & (clutter[3] == at[1]))[0]
        levels = np.delete(levels, own[:1])
    inside = _maxima_density(levels, area, level) - _maxima_density(levels, area, level + span)
    return max(inside - same / area, 0.0)


def _maxima_density(levels: np.ndarray, area: float, level: float) -> float:
    """See :func:`_clutter_density`: the density of the maxima at least as bright as ``level``."""
    n = levels.size
    if n < _TAIL_MIN_MAXIMA:
        return float(n - np.searchsorted(levels, level, side="left")) / area
    u = float(levels[n // 2])
    if level <= u:
        return float(n - np.searchsorted(levels, level, side="left")) / area
    excess = levels[n // 2 + 1:] - u
    scale = max(float(np.median(excess)) / np.log(2.0), _MIN_TAIL_SCALE_GREY)
    return float(n - n // 2 - 1) / area * float(np.exp(-(level - u) / scale))


def _candidate_order(score: np.ndarray, xs: np.ndarray, ys: np.ndarray, inner, max_candidates: int):
    """Indices of the candidates to refine, strongest ``score`` first (``_REFINED_PER_KEPT`` times
    ``max_candidates`` of them), and the position in it of the maximum nearest the centre of the
    search window ``inner`` (the prediction: always a candidate, however many brighter ones
    surround it; appended when not among the strongest), or -1 without a window."""
    order = np.argsort(-score)[: _REFINED_PER_KEPT * max_candidates]
    if inner is None or not len(xs):
        return order, -1
    cx, cy = 0.5 * (inner[0] + inner[2] - 1), 0.5 * (inner[1] + inner[3] - 1)
    j = int(np.argmin((xs - cx) ** 2 + (ys - cy) ** 2))
    hit = np.nonzero(order == j)[0]
    if hit.size:
        return order, int(hit[0])
    return np.append(order, j), len(order)


def _median(v: np.ndarray) -> float:
    """``np.median`` of a 1-D array by one partial sort (a third of its time on a search window)."""
    n = v.size
    k = n // 2
    if n % 2:
        return float(np.partition(v, k)[k])
    p = np.partition(v, [k - 1, k])
    return float(0.5 * (p[k - 1] + p[k]))


def _local_median(u8: np.ndarray, ksize: int, outside: np.ndarray | None = None) -> np.ndarray:
    """Median over a ``ksize`` window (float32).  Wide windows (>= 15 px) are taken on the image
    decimated by 2 and interpolated back: the background varies over far more than 2 px, and a
    wide median is the detector's most expensive step (4x less work).  ``outside`` (non-zero):
    pixels left out of every window, replaced by a checkerboard of 0 and 255 (as many below as
    above every other value: the median of the rest is unchanged, to within one pixel's rank)."""
    decimate = not (ksize < _DECIMATED_MEDIAN_PX or min(u8.shape) < 2 * ksize)
    src = np.ascontiguousarray(u8[::2, ::2]) if decimate else u8
    if outside is not None:
        mask = outside[::2, ::2] if decimate else outside
        board = ((np.add.outer(np.arange(src.shape[0]), np.arange(src.shape[1])) % 2) * 255).astype(np.uint8)
        src = np.where(mask > 0, board, src)
    if not decimate:
        return cv2.medianBlur(src, ksize).astype(np.float32)
    small = cv2.medianBlur(src, (ksize // 2) | 1)
    up = cv2.resize(small, (u8.shape[1] + u8.shape[1] % 2, u8.shape[0] + u8.shape[0] % 2),
                    interpolation=cv2.INTER_LINEAR)
    return up[: u8.shape[0], : u8.shape[1]].astype(np.float32)
