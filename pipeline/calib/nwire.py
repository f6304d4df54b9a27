"""N-wire dots in a B-mode frame: the blob detector, then the pattern step that finds each N's three
collinear dots, and the middle wire's point in the phantom frame from the dots' distance ratio.

The image plane cuts each N in three dots on one line; the N's of an fCal phantom lie in parallel
planes, so their lines are parallel in the image.  The pattern step keeps every triple of dots
whose middle one lies on the line through the outer two (within ``collinear_px``) and whose outer
span is at least the N's wire separation; then it picks, among the sets of one disjoint triple per
N whose lines are parallel (within ``max_angle_deg``), the one that is most collinear, most parallel
and whose spans are most nearly proportional to the N's wire separations, so missing dots and spurious
blobs (the tank floor, reverberations, a dot split in two) do not form an N.  Lines come out sorted
across the image (by their offset along the common normal, top first) and dots along each line
(by x); which line is which N and which end is wire 1 is decided once per recording
(:func:`usvs.pipeline.calib.solve.calibrate_nwire`).
"""
from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np

from usvs.pipeline.vision.detect import DetectorConfig, detect_blobs

__all__ = ["PatternConfig", "find_dots", "find_lines", "middle_alpha", "pattern_config_for", "DOT_DETECTOR"]

#: the detector on a clean phantom image: small dots, no speckle to estimate a grain from
DOT_DETECTOR = DetectorConfig(grain_px=(2.0, 2.0), max_candidates=30)
#: blobs closer than this (px, at fCal 2.0's 0.078 mm/px) are one wire's echo (its closest dots are ~60 px apart)
MERGE_PX = 15.0
#: ... and side by side when their rows differ by at most this (px)
SPLIT_ROWS_PX = 4.0
#: at most this many candidate lines enter the search for one line per N
MAX_CANDIDATE_LINES = 60


@dataclass(frozen=True)
class PatternConfig:
    """Pattern-step tolerances.

    Attributes
    ----------
    collinear_px : float
        Largest distance of the middle dot from the outer dots' line (px).
    alpha_range : (float, float)
        Accepted range of the middle dot's position between the outer ones (:func:`middle_alpha`).
    max_angle_deg : float
        Lines of different N's further from parallel are not one pattern (deg).
    pixel_size_mm : float
        Approximate pixel size, for the wire separations (mm/px).
    span_tolerance : float
        An N's outer dots may be this fraction closer than its wire separation.
    span_weight : float
        Weight of the spans' mismatch in the choice of lines.
    """

    collinear_px: float = 8.0
    alpha_range: tuple[float, float] = (0.0, 1.0)
    max_angle_deg: float = 10.0
    pixel_size_mm: float = 0.078
    span_tolerance: float = 0.15
    span_weight: float = 1.0


def find_dots(image: np.ndarray, config: DetectorConfig = DOT_DETECTOR, merge_px: float = MERGE_PX) -> np.ndarray:
    """Sub-pixel centres of the bright dots of a B-mode frame.

    A blob within ``merge_px`` of a stronger one is not a dot of its own: side by side (rows
    within ``SPLIT_ROWS_PX``) it is the same echo broken in two, and both become one dot at their
    mean weighted by echo amplitude; above or below it is a reverberation or tail, and is dropped.

    Parameters
    ----------
    image : ndarray, shape (rows, cols)
        The frame (grey levels).
    config : DetectorConfig, optional
        The blob detector's settings.
    merge_px : float, optional
        (px).

    Returns
    -------
    ndarray, shape (n, 2)
        Dot centres (x column, y row; px), strongest first.
    """
    dots: list[list] = []  # [sum of w x, sum of w y, sum of w, x, y] per dot, strongest first
    for d in detect_blobs(image, config, config.grain_px):
        w = 10.0 ** (d.contrast_db / 20.0)
        near = [q for q in dots if (q[3] - d.x) ** 2 + (q[4] - d.y) ** 2 < merge_px**2]
        if not near:
            dots.append([w * d.x, w * d.y, w, d.x, d.y])
        elif abs(near[0][4] - d.y) <= SPLIT_ROWS_PX:
            q = near[0]
            q[0], q[1], q[2] = q[0] + w * d.x, q[1] + w * d.y, q[2] + w
            q[3], q[4] = q[0] / q[2], q[1] / q[2]
    return np.array([(q[3], q[4]) for q in dots], dtype=np.float64).reshape(-1, 2)


def _candidate_triples(dots: np.ndarray, min_span_px: float, cfg: PatternConfig):
    """Every (i, m, k, residual_px, angle_rad) with dot m between i and k on their line."""
    out = []
    for i, k in itertools.combinations(range(len(dots)), 2):
        a, c = dots[i], dots[k]
        v = c - a
        span = float(np.hypot(*v))
        if span < min_span_px:
            continue
        u = v / span
        rel = dots - a
        along = rel @ u
        off = np.abs(rel[:, 0] * u[1] - rel[:, 1] * u[0])
        lo, hi = cfg.alpha_range[0] * span, cfg.alpha_range[1] * span
        inside = ((along > lo) & (along < hi)) | ((span - along > lo) & (span - along < hi))
        for m in np.nonzero((off < cfg.collinear_px) & inside)[0]:
            if m != i and m != k:
                ang = float(np.arctan2(u[1], u[0]) % np.pi)
                out.append((i, int(m), k, float(off[m]), ang))
    out.sort(key=lambda t: t[3])
    return out[:MAX_CANDIDATE_LINES]


def _angle_spread(angles) -> float:
    """Largest difference (rad) between line angles (mod pi)."""
    a = np.asarray(angles)
    d = np.abs(a[:, None] - a[None, :]) % np.pi
    return float(np.max(np.minimum(d, np.pi - d)))


def _span_mismatch(dots: np.ndarray, combo, separations_mm) -> float:
    """How far the lines' outer spans are from proportional to their N's wire separations (the
    one plane cuts every N's parallel wires at the same angle), over the N orders: relative spread."""
    spans = np.array([np.linalg.norm(dots[t[2]] - dots[t[0]]) for t in combo])
    best = np.inf
    for perm in itertools.permutations(separations_mm):
        ratio = spans / np.asarray(perm)
        best = min(best, float((ratio.max() - ratio.min()) / ratio.mean()))
    return best


def _ordered(dots: np.ndarray, chosen) -> np.ndarray:
    """The chosen triples as (n_lines, 3, 2): lines by offset along their normal, dots by x."""
    mean_ang = np.angle(np.mean(np.exp(2j * np.array([t[4] for t in chosen])))) / 2
    normal = np.array([-np.sin(mean_ang), np.cos(mean_ang)])
    normal = normal if normal[1] >= 0 else -normal
    lines = [dots[[t[0], t[1], t[2]]] for t in chosen]
    lines = [ln[np.argsort(ln[:, 0])] for ln in lines]
    lines.sort(key=lambda ln: float(ln.mean(axis=0) @ normal))
    return np.array(lines)


def find_lines(dots: np.ndarray, separations_mm, cfg: PatternConfig = PatternConfig()):
    """One line of three dots per N, or the reason there is none.

    Parameters
    ----------
    dots : ndarray (n, 2)
        Dot centres, px.
    separations_mm : sequence of float
        The outer-wire separation of each N (mm), for the shortest span a line may have.

    Returns
    -------
    (ndarray (n_nwires, 3, 2) or None, str)
        The lines (see :func:`_ordered`), or None and why.
    """
    n = len(separations_mm)
    if len(dots) < 3 * n:
        return None, f"{len(dots)} dots found, {3 * n} needed"
    min_span = min(separations_mm) * (1 - cfg.span_tolerance) / cfg.pixel_size_mm
    cands = _candidate_triples(dots, min_span, cfg)
    best, best_cost = None, np.inf
    max_spread = np.radians(cfg.max_angle_deg)
    for combo in itertools.combinations(cands, n):
        used = [j for t in combo for j in t[:3]]
        if len(set(used)) != len(used):
            continue
        spread = _angle_spread([t[4] for t in combo])
        if spread > max_spread:
            continue
        cost = (sum(t[3] for t in combo) / cfg.collinear_px + spread / max_spread
                + cfg.span_weight * _span_mismatch(dots, combo, separations_mm) / cfg.span_tolerance)
        if cost < best_cost:
            best, best_cost = combo, cost
    if best is None:
        return None, (f"no {n} parallel lines of 3 collinear dots among {len(dots)} dots "
                      f"({len(cands)} collinear triples)")
    return _ordered(dots, best), "ok"


def middle_alpha(line: np.ndarray) -> float:
    """``|p2 - p1| / |p3 - p1|`` of a line's dots (p1 the first wire's): where the middle dot lies
    between the outer ones (PlusLib ``vtkPlusProbeCalibrationAlgo``).

    Parameters
    ----------
    line : ndarray, shape (3, 2)
        The three dots (px), the first wire's first.

    Returns
    -------
    float
        0 at p1, 1 at p3.
    """
    return float(np.linalg.norm(line[1] - line[0]) / np.linalg.norm(line[2] - line[0]))


#: a middle dot lies this close to its outer dots' line (mm; PLUS's CollinearPointsMaxDistanceFromLineMm)
COLLINEAR_MM = 0.6
#: the middle dot may lie this far (fraction of the span) outside its wires' end points
ALPHA_MARGIN = 0.05


def pattern_config_for(phantom, pixel_size_mm: float = PatternConfig.pixel_size_mm) -> PatternConfig:
    """A :class:`PatternConfig` for a phantom and frames of about ``pixel_size_mm``: the middle dots'
    range from its middle wires' end points (either end first), ``ALPHA_MARGIN`` wider; the
    collinearity tolerance ``COLLINEAR_MM``.

    Parameters
    ----------
    phantom : NWirePhantom
    pixel_size_mm : float, optional
        (mm/px).

    Returns
    -------
    PatternConfig
    """
    ranges = [nw.alpha_range for nw in phantom.nwires]
    lo = min(min(a, 1 - b) for a, b in ranges) - ALPHA_MARGIN
    hi = max(max(b, 1 - a) for a, b in ranges) + ALPHA_MARGIN
    return PatternConfig(collinear_px=COLLINEAR_MM / pixel_size_mm, alpha_range=(max(lo, 0.0), min(hi, 1.0)),
                         pixel_size_mm=pixel_size_mm)
