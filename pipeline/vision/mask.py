"""The imaging region of a scanner's frames: where the B-mode image is, burned-in graphics left out.

A scanner's video output carries more than the image: text (patient, settings, a clock), a depth
ruler, a grey or colour bar, logos, and outside a convex array's sector nothing at all.  The
detector must not take a ruler's tick or a letter for an echo.  :func:`imaging_mask` finds the
region from a stack of frames' statistics:

1. **varying**: a pixel whose grey level spans at least :data:`VARYING_GREY` over the frames (speckle,
   moving echoes, noise); components smaller than :data:`MIN_COMPONENT_PX` (a clock's digits, a
   blinking cursor) do not count;
2. **region**: the convex hull of the varying pixels (a convex array's sector, a linear array's
   rectangle, the extent of a water phantom's echoes), grown by :data:`HULL_MARGIN_PX` (echoes that
   move beyond where the sampled frames had them);
3. **graphics**: pixels outside the hull of step 2 (before it grows) that do not change at all over
   the frames and are brighter than :data:`GRAPHICS_MIN_GREY` (burned-in text, ruler, grey bar,
   logo), and coloured pixels anywhere (channels differing by :data:`COLOUR_GREY`: colour bars,
   coloured markers, Doppler), grown by :data:`GRAPHICS_MARGIN_PX`, are left out.  Inside the hull
   a pixel that does not change is kept: a saturated echo under a probe held still does not change
   either (a graphic drawn inside the image, a cursor, needs ``--mask``).

When fewer than :data:`MIN_VARYING_FRACTION` of the pixels vary (one frame, a frozen or rendered
static sequence) the statistics say nothing: the region is then the hull of the pixels that are not
solid black, graphics not told apart (a warning says so).  ``--roi X,Y,W,H`` and ``--mask FILE``
(a PNG, non-zero = inside) give the region by hand (:func:`roi_mask`, :func:`read_mask`).

Masks are (rows, cols) bool arrays, True inside; pixel (x, y) = (column, row).
"""
from __future__ import annotations

import dataclasses
import itertools
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

__all__ = ["ImagingMask", "imaging_mask", "roi_mask", "read_mask", "parse_roi", "mask_for_source", "sector_apex",
           "MASK_SAMPLE_FRAMES"]

#: frames of a run sampled for the automatic mask (its first ones)
MASK_SAMPLE_FRAMES = 32
#: a pixel varies when its grey level spans at least this over the frames (8-bit quantisation noise
#: of a static graphic in a lossy video is 1-2 levels)
VARYING_GREY = 3
#: connected varying regions smaller than this (px) are not image (changing text, a cursor)
MIN_COMPONENT_PX = 200
#: the hull grows by this (px): echoes of a freehand sweep move beyond where the first frames had them
#: (measured on PLUS's fCal 2.0 recording: its 9 dots stay within 20 px of the first 32 frames' hull)
HULL_MARGIN_PX = 32
#: a constant pixel at least this bright is a burned-in graphic (text, ruler, bar, logo)
GRAPHICS_MIN_GREY = 16
#: a pixel whose colour channels differ by at least this (grey levels) is a coloured graphic
COLOUR_GREY = 16
#: graphics grow by this (px): anti-aliased edges of text and ticks
GRAPHICS_MARGIN_PX = 3
#: fewer varying pixels than this fraction of the frame: the stack says nothing about the region
MIN_VARYING_FRACTION = 0.005
#: a solid black region is black over this opening (px), as the detector's
_BLACK_OPENING_PX = 7


@dataclass(frozen=True)
class ImagingMask:
    """An imaging region: ``inside`` (rows, cols) bool, how it was found (``source``: ``auto``,
    ``auto-nonblack`` (the stack did not vary), ``none``, ``file``, with ``+roi``), from how many
    ``frames``, a convex array's ``apex`` (x, y) px when the region is a sector (:func:`sector_apex`
    of the varying pixels' hull), the fraction of the frame inside and the bounding box
    ``(x, y, w, h)`` px."""

    inside: np.ndarray
    source: str
    frames: int = 0  # frames the automatic mask was found from
    apex: tuple[float, float] | None = None  # a convex array's apex (x, y) px (sector_apex), if a sector

    @property
    def warning(self) -> str | None:
        """What a user should know: two or more frames that did not vary (the region is then the
        non-black part, graphics not told apart); None otherwise (a single frame cannot vary)."""
        if self.source != "auto-nonblack" or self.frames < 2:
            return None
        return (f"the first {self.frames} frames do not vary: the imaging region is the non-black part of the "
                "frame, burned-in graphics not told apart (give --roi or --mask FILE)")

    @property
    def fraction(self) -> float:
        return float(self.inside.mean())

    @property
    def bbox(self) -> tuple[int, int, int, int]:
        x, y, w, h = cv2.boundingRect(self.inside.astype(np.uint8))
        return int(x), int(y), int(w), int(h)

    def summary(self) -> dict:
        """JSON-able description (the mask itself is not)."""
        return {"source": self.source, "inside_fraction": round(self.fraction, 4), "bbox_px": list(self.bbox),
                "apex_px": None if self.apex is None else [round(v, 2) for v in self.apex]}


def _hull(points_mask: np.ndarray, margin_px: int) -> np.ndarray:
    """The convex hull of the True pixels of ``points_mask``, grown by ``margin_px`` (bool)."""
    ys, xs = np.nonzero(points_mask)
    out = np.zeros(points_mask.shape, np.uint8)
    if xs.size == 0:
        return out.astype(bool)
    hull = cv2.convexHull(np.stack([xs, ys], axis=1).astype(np.int32))
    cv2.fillConvexPoly(out, hull, 1)
    if margin_px > 0:
        out = cv2.dilate(out, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * margin_px + 1, 2 * margin_px + 1)))
    return out.astype(bool)


def _large_components(mask: np.ndarray, min_px: int) -> np.ndarray:
    """The 8-connected components of ``mask`` of at least ``min_px`` pixels."""
    n, lab, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    big = 1 + np.nonzero(stats[1:, cv2.CC_STAT_AREA] >= min_px)[0]
    return np.isin(lab, big)


def imaging_mask(frames, hull_margin_px: int = HULL_MARGIN_PX) -> ImagingMask:
    """The imaging region of a stack of frames, burned-in graphics left out (see the module).

    Parameters
    ----------
    frames : sequence of ndarray
        Frames of one run, (rows, cols) grey or (rows, cols, 3) colour, 8-bit; a few dozen spread
        over the run are enough.
    hull_margin_px : int
        How far (px) the region grows beyond the hull of the pixels that varied.

    Returns
    -------
    ImagingMask

    Example
    -------
    >>> import numpy as np
    >>> rng = np.random.default_rng(0)
    >>> frames = [np.zeros((100, 120), np.uint8) for _ in range(4)]
    >>> for f in frames:
    ...     f[20:90, 30:100] = rng.integers(20, 200, (70, 70))   # the image: speckle that changes
    ...     f[5:12, 2:40] = 255                                   # burned-in text: constant
    >>> m = imaging_mask(frames, hull_margin_px=0)
    >>> bool(m.inside[50, 60]), bool(m.inside[8, 20]), m.bbox
    (True, False, (30, 20, 70, 70))
    """
    stack = [np.asarray(f) for f in frames]
    if not stack:
        raise ValueError("imaging_mask: no frames")
    grey = [f if f.ndim == 2 else cv2.cvtColor(f, cv2.COLOR_BGR2GRAY) for f in stack]
    lo, hi = grey[0].copy(), grey[0].copy()
    coloured = np.zeros(grey[0].shape, bool)
    for g, f in zip(grey, stack):
        if g.shape != grey[0].shape:
            raise ValueError(f"imaging_mask: frames of different sizes, {g.shape} and {grey[0].shape}")
        np.minimum(lo, g, out=lo)
        np.maximum(hi, g, out=hi)
        if f.ndim == 3:
            coloured |= (f.max(axis=2).astype(np.int16) - f.min(axis=2)) >= COLOUR_GREY
    span = hi.astype(np.int16) - lo
    varying = _large_components(span >= VARYING_GREY, MIN_COMPONENT_PX)
    if varying.mean() < MIN_VARYING_FRACTION:
        black = cv2.erode((hi == 0).astype(np.uint8), np.ones((_BLACK_OPENING_PX, _BLACK_OPENING_PX), np.uint8))
        return ImagingMask(_hull(black == 0, 0) & ~coloured, "auto-nonblack")
    core = _hull(varying, 0)  # a still echo inside it (a probe held still) is image, not a graphic
    graphics = ((span == 0) & (lo >= GRAPHICS_MIN_GREY) & ~core) | coloured
    if graphics.any():
        k = 2 * GRAPHICS_MARGIN_PX + 1
        graphics = cv2.dilate(graphics.astype(np.uint8), np.ones((k, k), np.uint8)).astype(bool)
    return ImagingMask(_hull(varying, hull_margin_px) & ~graphics, "auto", apex=sector_apex(varying))


def parse_roi(text: str) -> tuple[int, int, int, int]:
    """``X,Y,W,H`` (px: the top-left pixel's column and row, width, height) as ints."""
    try:
        x, y, w, h = (int(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--roi {text!r}: expected X,Y,W,H in whole pixels, e.g. --roi 100,40,600,500") from None
    if w <= 0 or h <= 0 or x < 0 or y < 0:
        raise ValueError(f"--roi {text!r}: X, Y must be >= 0 and W, H > 0")
    return x, y, w, h


def roi_mask(shape: tuple, roi: tuple[int, int, int, int]) -> np.ndarray:
    """The rectangle ``roi = (x, y, w, h)`` (px) of a frame of ``shape`` (rows, cols) as a mask;
    one that misses the frame is refused."""
    x, y, w, h = roi
    rows, cols = shape[:2]
    if x >= cols or y >= rows:
        raise ValueError(f"--roi {x},{y},{w},{h}: outside the {cols} x {rows} frame")
    out = np.zeros((rows, cols), bool)
    out[y:y + h, x:x + w] = True
    return out


def read_mask(path: str | Path, shape: tuple | None = None) -> np.ndarray:
    """A mask image (PNG or any format OpenCV reads; non-zero = inside), checked against the
    frames' ``shape`` (rows, cols)."""
    p = Path(path)
    img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED) if p.is_file() else None
    if img is None:
        raise ValueError(f"--mask {p}: not a readable image file")
    inside = (img if img.ndim == 2 else img.max(axis=2)) > 0
    if shape is not None and inside.shape != tuple(shape[:2]):
        raise ValueError(f"--mask {p}: {inside.shape[1]} x {inside.shape[0]} px, the frames are "
                         f"{shape[1]} x {shape[0]}")
    if not inside.any():
        raise ValueError(f"--mask {p}: no pixel is inside (all zero)")
    return inside


def mask_for_source(src, spec: str = "auto", roi_text: str | None = None):
    """The imaging region of a frame source (``usvs.pipeline.io.sources.Source``) from ``--mask``
    (``auto``: the first :data:`MASK_SAMPLE_FRAMES` frames' statistics, :func:`imaging_mask`;
    ``none``: the whole frame; else a mask image file, :func:`read_mask`) and ``--roi X,Y,W,H``
    (intersected).  Returns the source (the frames read ahead put back in front) and the
    :class:`ImagingMask`, or None for the whole frame (:attr:`ImagingMask.warning` says when the
    frames did not vary)."""
    roi = parse_roi(roi_text) if roi_text else None
    if spec == "none" and roi is None:
        return src, None
    head = list(itertools.islice(src.frames, MASK_SAMPLE_FRAMES))
    src = dataclasses.replace(src, frames=itertools.chain(head, src.frames))
    images = [fr.image for fr in head if fr.image is not None]
    if not images:
        return src, None  # no usable frame ahead: the run reports them
    shape = images[0].shape
    if spec == "auto":
        mask = dataclasses.replace(imaging_mask(images), frames=len(images))
    elif spec == "none":
        mask = ImagingMask(np.ones(shape[:2], bool), "none")
    else:
        mask = ImagingMask(read_mask(spec, shape), "file")
    if roi is not None:
        mask = dataclasses.replace(mask, inside=mask.inside & roi_mask(shape, roi), source=f"{mask.source}+roi")
    if not mask.inside.any():
        raise ValueError(f"--roi {roi_text}: no pixel of it is inside the imaging region (--mask {spec})")
    return src, mask


#: a sector's side is a hull edge at least this far from horizontal (deg) and this long (fraction
#: of the hull's height); sides within SIDE_PARALLEL_DEG of each other are a linear array's
SIDE_MIN_TILT_DEG = 20.0
SIDE_MIN_LENGTH = 0.3
SIDE_PARALLEL_DEG = 3.0
#: the far arc: the hull's vertices within FAR_ARC_BAND of the largest range from the apex must agree
#: to FAR_ARC_SPREAD (relative) and span FAR_ARC_SPAN of the angle between the sides
FAR_ARC_BAND = 0.1
FAR_ARC_SPREAD = 0.02
FAR_ARC_SPAN = 0.6
#: a sector wider than the frame, its sides unseen (_bottom_arc_apex): its far arc spans this
#: fraction of the frame's width off its bottom, within this RMS of a circle (px), bending by this
#: much over its span (px)
BOTTOM_ARC_MIN_SPAN = 0.5
BOTTOM_ARC_MAX_RMS_PX = 1.0
BOTTOM_ARC_MIN_SAGITTA_PX = 3.0
#: consecutive hull edges within this of one direction (deg) are one straight edge
SIDE_STRAIGHT_DEG = 3.0
#: a hull edge within this many px of the frame's edge is the frame's, not the sector's
BORDER_PX = 1.5
#: a sector cut by the frame's sides or bottom (no far arc to check): each side must be the region's
#: own straight edge, at least SIDE_MIN_FILL of the pixels SIDE_INSET_PX inside it in the region (a
#: hull's chord over scattered echoes has none); its far arc's visible vertices, when at least
#: FAR_ARC_MIN_VERTICES, must still agree to FAR_ARC_SPREAD
SIDE_MIN_FILL = 0.9
SIDE_INSET_PX = 3.0
FAR_ARC_MIN_VERTICES = 3


def _on_border(a: np.ndarray, b: np.ndarray, shape: tuple) -> bool:
    """Whether the hull edge a-b (x, y px) runs along the frame's edge (a sector cut by the frame)."""
    h, w = shape
    return any(abs(a[k] - edge) <= BORDER_PX and abs(b[k] - edge) <= BORDER_PX
               for k, edge in ((0, 0.0), (0, w - 1.0), (1, 0.0), (1, h - 1.0)))


def _cut_vertices(hull: np.ndarray, shape: tuple) -> np.ndarray:
    """Which hull vertices lie on the frame's left, right or bottom edge (a sector cut by the frame;
    its top, the probe's face, often is the frame's top row)."""
    h, w = shape
    return (hull[:, 0] <= BORDER_PX) | (hull[:, 0] >= w - 1 - BORDER_PX) | (hull[:, 1] >= h - 1 - BORDER_PX)


def _straight_runs(hull: np.ndarray) -> list:
    """The hull's edges, runs of consecutive edges within :data:`SIDE_STRAIGHT_DEG` of one direction
    joined (a straight side rasterised is several hull edges): (a, b) pairs of points."""
    edges = list(zip(hull, np.roll(hull, -1, axis=0)))
    angle = [np.arctan2(b[1] - a[1], b[0] - a[0]) for a, b in edges]
    runs = []
    for (a, b), t in zip(edges, angle):
        if runs and abs((t - runs[-1][2] + np.pi) % (2 * np.pi) - np.pi) < np.radians(SIDE_STRAIGHT_DEG):
            runs[-1] = (runs[-1][0], b, runs[-1][2])
        else:
            runs.append((a, b, t))
    return [(a, b) for a, b, _ in runs]


def _sector_sides(hull: np.ndarray, shape: tuple) -> dict:
    """The longest hull edges left and right of its centre (not along the frame's edge) tilted at
    least :data:`SIDE_MIN_TILT_DEG` from horizontal and :data:`SIDE_MIN_LENGTH` of its height long:
    ``{"left": (length, a, b), "right": ...}``."""
    height, cx = float(np.ptp(hull[:, 1])), float(hull[:, 0].mean())
    best = {}
    for a, b in _straight_runs(hull):
        d = b - a
        length = float(np.hypot(*d))
        tilt = np.degrees(np.arctan2(abs(d[1]), abs(d[0])))
        if tilt < SIDE_MIN_TILT_DEG or length < SIDE_MIN_LENGTH * height or _on_border(a, b, shape):
            continue
        side = "left" if (a[0] + b[0]) / 2 < cx else "right"
        if length > best.get(side, (0.0,))[0]:
            best[side] = (length, a, b)
    return best


def _side_filled(inside: np.ndarray, a: np.ndarray, b: np.ndarray, towards: float) -> bool:
    """Whether the pixels :data:`SIDE_INSET_PX` inside the side a-b (towards the column
    ``towards``) are at least :data:`SIDE_MIN_FILL` in the region."""
    d = (b - a) / max(float(np.hypot(*(b - a))), 1e-9)
    n = np.array([d[1], -d[0]])
    if (0.5 * (a[0] + b[0]) + n[0] - towards) * n[0] > 0:
        n = -n  # the normal pointing into the region
    k = np.linspace(0.1, 0.9, max(int(np.hypot(*(b - a))), 2))[:, None]
    pts = np.rint(a + k * (b - a) + SIDE_INSET_PX * n).astype(int)
    h, w = inside.shape
    ok = (pts[:, 0] >= 0) & (pts[:, 0] < w) & (pts[:, 1] >= 0) & (pts[:, 1] < h)
    return bool(ok.all() and inside[pts[:, 1], pts[:, 0]].mean() >= SIDE_MIN_FILL)


def _far_arc_agrees(hull: np.ndarray, apex: np.ndarray, angle_deg: float, sides, shape: tuple) -> bool:
    """Whether the hull's far vertices lie on one circle about ``apex`` (see :func:`sector_apex`)
    over :data:`FAR_ARC_SPAN` of the sides' angle; the sector cut by the frame, whether its visible
    far vertices (neither on the frame's edge nor on a side ``sides``: pairs of points (a, b)) do
    (none or too few to tell: agreed)."""
    pts = hull
    cut = _cut_vertices(hull, shape)
    if cut.any():
        on_side = np.zeros(len(hull), bool)
        for a, b in sides:
            d = (b - a) / max(float(np.hypot(*(b - a))), 1e-9)
            on_side |= np.abs((hull[:, 0] - a[0]) * d[1] - (hull[:, 1] - a[1]) * d[0]) <= SIDE_INSET_PX
        pts = hull[~cut & ~on_side]
        if len(pts) < FAR_ARC_MIN_VERTICES:
            return True
    r = np.hypot(pts[:, 0] - apex[0], pts[:, 1] - apex[1])
    far = pts[r >= (1.0 - FAR_ARC_BAND) * r.max()]
    rf = np.hypot(far[:, 0] - apex[0], far[:, 1] - apex[1])
    span = np.ptp(np.arctan2(far[:, 0] - apex[0], far[:, 1] - apex[1]))
    if np.std(rf) > FAR_ARC_SPREAD * rf.mean():
        return False
    return bool(cut.any()) or span >= FAR_ARC_SPAN * np.radians(angle_deg)


def _bottom_arc_apex(inside: np.ndarray) -> tuple[float, float] | None:
    """The apex (x, y) px of a sector wider than the frame (it spans the frame's sides, its straight
    sides unseen) from its far arc: the region's lowest pixel in each column, off the frame's
    bottom, fitted by a circle (least squares, algebraic), whose centre above the region is the
    apex; None unless the region touches both sides of the frame and the arc spans
    :data:`BOTTOM_ARC_MIN_SPAN` of its width, within :data:`BOTTOM_ARC_MAX_RMS_PX` of the circle,
    bending by :data:`BOTTOM_ARC_MIN_SAGITTA_PX` or more over that span (a straight bottom, a
    linear array's, gives none)."""
    h, w = inside.shape
    cols = np.nonzero(inside.any(axis=0))[0]
    if cols.size == 0 or cols[0] > BORDER_PX or cols[-1] < w - 1 - BORDER_PX:
        return None
    bottom = h - 1 - np.argmax(inside[::-1, cols], axis=0).astype(np.float64)
    keep = bottom < h - 1 - BORDER_PX
    x, y = cols[keep].astype(np.float64), bottom[keep]
    if x.size < BOTTOM_ARC_MIN_SPAN * w or np.ptp(x) < BOTTOM_ARC_MIN_SPAN * w:
        return None
    a = np.stack([2.0 * x, 2.0 * y, np.ones_like(x)], axis=1)
    (cx, cy, c), *_ = np.linalg.lstsq(a, x * x + y * y, rcond=None)
    radius = float(np.sqrt(max(c + cx * cx + cy * cy, 0.0)))
    rms = float(np.sqrt(np.mean((np.hypot(x - cx, y - cy) - radius) ** 2)))
    sagitta = radius - np.sqrt(max(radius**2 - (0.5 * np.ptp(x)) ** 2, 0.0))
    ys = np.nonzero(inside.any(axis=1))[0]
    if rms > BOTTOM_ARC_MAX_RMS_PX or sagitta < BOTTOM_ARC_MIN_SAGITTA_PX or not cy < ys[0]:
        return None
    return float(cx), float(cy)


def sector_apex(inside: np.ndarray) -> tuple[float, float] | None:
    """The apex (x, y) px of a convex array's sector from its imaging region (or the pixels that
    vary over the frames): where the sector's two straight sides meet (above the image), or None
    when the region is no sector (a linear array's rectangle: parallel sides; a water phantom's
    echoes: no straight sides, no far arc centred on the meeting point).  The sides are the longest
    edges of the region's convex hull left and right of its centre, tilted at least
    :data:`SIDE_MIN_TILT_DEG` from horizontal, :data:`SIDE_MIN_LENGTH` of its height long, not
    along the frame's edge (a sector cut by the frame's sides or bottom: the frame's edges are
    hull edges too).  A whole sector's far arc (the hull's vertices farthest from the apex) must lie
    on one circle about it (:data:`FAR_ARC_SPREAD`) over most of the sector (:data:`FAR_ARC_SPAN`);
    a sector cut by the frame has no whole far arc to check: there each side must be the region's
    own edge (:data:`SIDE_MIN_FILL` of the pixels just inside it in the region) and the far arc's
    visible vertices, if any, on one circle.  A sector wider than the frame, no side seen: the
    centre of its far arc (:func:`_bottom_arc_apex`)."""
    ys, xs = np.nonzero(inside)
    if xs.size == 0:
        return None
    hull = cv2.convexHull(np.stack([xs, ys], axis=1).astype(np.int32)).reshape(-1, 2).astype(np.float64)
    best = _sector_sides(hull, inside.shape)
    if len(best) < 2:
        return _bottom_arc_apex(inside)
    (_, a1, b1), (_, a2, b2) = best["left"], best["right"]
    d1, d2 = b1 - a1, b2 - a2
    cross = d1[0] * d2[1] - d1[1] * d2[0]
    angle = np.degrees(np.arcsin(min(abs(cross) / (np.hypot(*d1) * np.hypot(*d2)), 1.0)))
    if angle < SIDE_PARALLEL_DEG:
        return None  # parallel sides: a linear array
    t = ((a2[0] - a1[0]) * d2[1] - (a2[1] - a1[1]) * d2[0]) / cross
    apex = a1 + t * d1
    if not apex[1] < hull[:, 1].min() or not _far_arc_agrees(hull, apex, angle, ((a1, b1), (a2, b2)), inside.shape):
        return None
    if _cut_vertices(hull, inside.shape).any() and not all(_side_filled(inside, a, b, float(hull[:, 0].mean())) for _, a, b in (best["left"], best["right"])):
        return None
    return float(apex[0]), float(apex[1])
