"""Two crossings tracked through their join by the two-template fit (:mod:`usvs.pipeline.vision.pairfit`).

The probe task of Krupa & Chaumette 2006 (section 4) drives the two string crossings to one image
point; there their echoes overlap, a blob detector sees one blob, and a scene model made with a
wrong assumed calibration places the two points several pixels off.  Closer than ``enter_px``
the pair is tracked as a pair instead:

- prediction: each point moved by its estimated line's crossing motion since the last frame (the
  model's motion, whose error is a fraction of the motion, not its absolute position); each echo's
  shape moved by the model's change of it;
- measurement: the two-template fit started at the prediction, the shapes held loosely while the
  echoes are apart (they are learnt there: the model's shapes are biased like its positions) and
  firmly once they overlap; a fit is taken when physical and within ``max_jump_px`` of the
  prediction (plus 3 sigma of the prediction's random walk, ``predicted_sigma_px`` a frame, over
  the frames the pair went unmeasured: a faint echo whose fits drifted is taken back), combined
  with the prediction by their covariances;
- no fit taken: the points go on with the prediction (``merged``) for at most ``max_misses``
  frames, then the pair is given up (``lost`` that frame: the caller holds still) and handed
  back to the caller's tracker.

Positions in pixels, shapes as amplitude covariances in px^2.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from usvs.pipeline.vision.pairfit import fit_pair

__all__ = ["PairConfig", "PairTracker"]

#: the fit window's half size (px): half the pair's separation plus this (both echoes and their
#: tails), clipped to [_MIN_WINDOW_HALF_PX, _MAX_WINDOW_HALF_PX]
_WINDOW_MARGIN_PX = 12.0
_MIN_WINDOW_HALF_PX = 16
_MAX_WINDOW_HALF_PX = 28
#: a fit is taken this many sigmas of the prediction's random walk beyond max_jump_px
_JUMP_SIGMAS = 3.0
#: a plausible echo shape's least variance (px^2)
_MIN_SHAPE_VAR_PX2 = 0.05


@dataclass(frozen=True)
class PairConfig:
    enter_px: float = 20.0  # the pair is tracked as a pair closer than this...
    exit_px: float = 26.0  # ...and until farther than this
    overlap_px: float = 8.0  # closer than this the echoes overlap: shapes held firmly
    shape_prior_apart: float = 0.03  # relative weight of the shape prior (usvs.pipeline.vision.pairfit.fit_pair)
    shape_prior_overlap: float = 3.0
    predicted_sigma_px: float = 1.0  # std of the prediction, per axis, per frame
    max_jump_px: float = 4.0  # a fit farther than this (+ 3 predicted_sigma_px sqrt(misses)) from the prediction is not taken
    max_misses: int = 30  # frames in a row without a fit before the pair is given up
    min_fit_sigma_px: float = 0.2  # floor of a fitted position's std (least squares: overconfident)


@dataclass
class PairState:
    """What the pair tracker reports for one frame: positions (2, 2) px and the state per point
    (``fitted``, ``merged`` or ``lost``)."""

    xy: np.ndarray
    states: list


class PairTracker:
    """State: the two points (px), their covariances, the echo shapes (px^2); active between
    :meth:`start` and the pair moving apart (:meth:`step` returns None then)."""

    def __init__(self, grey_per_neper: float, config: PairConfig = PairConfig()):
        self.cfg = config
        self.grey_per_neper = float(grey_per_neper)
        self.active = False
        self.xy = None
        self.cov = None
        self.shapes = None
        self.misses = 0
        self.fits = 0  # fits tried, and taken
        self.fits_taken = 0

    def start(self, xy_px, shapes) -> None:
        """Track the pair from ``xy_px`` ((2, 2) px, e.g. the tracker's points, apart and
        reliable) with the model's echo shapes ``shapes`` (two (2, 2) px^2)."""
        self.active = True
        self.xy = np.array(xy_px, dtype=np.float64).reshape(2, 2)
        self.cov = [np.eye(2) * self.cfg.predicted_sigma_px**2 for _ in range(2)]
        self.shapes = [np.array(s, dtype=np.float64) for s in shapes]
        self.misses = 0

    def step(self, image: np.ndarray, motion_px, shape_change) -> PairState | None:
        """One frame: ``motion_px`` (2, 2) the model's motion of each crossing since the last
        frame (px), ``shape_change`` the model's change of each shape (two (2, 2) px^2).  Returns
        the pair's state, or None (and deactivates) once the prediction is ``exit_px`` apart."""
        cfg = self.cfg
        pred = self.xy + np.asarray(motion_px, dtype=np.float64).reshape(2, 2)
        pred_cov = [c + np.eye(2) * cfg.predicted_sigma_px**2 for c in self.cov]
        shapes = [_positive(s + d, s) for s, d in zip(self.shapes, shape_change)]
        sep = float(np.hypot(*(pred[0] - pred[1])))
        if sep > cfg.exit_px:
            self.active = False
            return None
        overlap = sep < cfg.overlap_px
        half = int(np.clip(0.5 * sep + _WINDOW_MARGIN_PX, _MIN_WINDOW_HALF_PX, _MAX_WINDOW_HALF_PX))
        prior = cfg.shape_prior_overlap if overlap else cfg.shape_prior_apart
        fit = fit_pair(image, pred[0], pred[1], *shapes, self.grey_per_neper, half_px=half, shape_prior=prior)
        if not fit.ok and overlap:  # the shapes may have gone stale in a long overlap: learn them again
            fit = fit_pair(image, pred[0], pred[1], *shapes, self.grey_per_neper, half_px=half,
                           shape_prior=cfg.shape_prior_apart)
        self.fits += 1
        # unmeasured, the prediction walks by predicted_sigma_px a frame: a fit that far off 3 sigma is taken
        jump = cfg.max_jump_px + _JUMP_SIGMAS * cfg.predicted_sigma_px * np.sqrt(self.misses)
        taken = fit.ok and max(np.hypot(*(fit.p1 - pred[0])), np.hypot(*(fit.p2 - pred[1]))) <= jump
        if taken:
            self.fits_taken += 1
            self.misses = 0
            self.shapes = [fit.cov1, fit.cov2]
            floor = np.eye(2) * cfg.min_fit_sigma_px**2
            xy, cov = [], []
            for q, P, m, R in zip(pred, pred_cov, (fit.p1, fit.p2), (fit.var1, fit.var2)):
                R = R + floor if np.all(np.isfinite(R)) else np.eye(2) * cfg.max_jump_px**2
                gain = P @ np.linalg.inv(P + R)
                xy.append(q + gain @ (m - q))
                cov.append((np.eye(2) - gain) @ P)
            self.xy, self.cov = np.array(xy), cov
            return PairState(self.xy.copy(), ["fitted", "fitted"])
        self.misses += 1
        self.xy, self.cov, self.shapes = pred, pred_cov, shapes
        if self.misses > cfg.max_misses:  # given up: the caller's tracker takes over from here
            self.active = False
            return PairState(self.xy.copy(), ["lost", "lost"])
        return PairState(self.xy.copy(), ["merged", "merged"])


def _positive(cov: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    """``cov`` if a plausible echo shape (positive definite, >= 0.05 px^2), else ``fallback``."""
    return cov if np.all(np.linalg.eigvalsh(0.5 * (cov + cov.T)) > _MIN_SHAPE_VAR_PX2) else fallback
