"""Tracking a known number of points with one constant-velocity Kalman filter each (filterpy).

State per point ``[x, y, vx, vy]`` (px, px/frame); measurement ``[x, y]`` with the detection's
centroid covariance as ``R``.  Association: each detection is gated by its Mahalanobis distance
to each track's prediction (chi-square quantile ``gate_chi2``, 2 dof); the gated pairs are
assigned at least total negative log-likelihood ``d^2 + ln det S`` (a wide, coasting gate does
not steal a sharp track's blob) with ``scipy.optimize.linear_sum_assignment``.

Track state, per point and frame (explicit, never guessed):
- ``tentative``: seen fewer than ``confirm_hits`` times in a row since it started (a seeded
  point is confirmed by its first detection, as far as that blob bears out the click: see
  :mod:`usvs.pipeline.vision.evidence`), or without the evidence that it follows its echo;
- ``confirmed``: updated by a measurement this frame;
- ``coasting``: no measurement this frame, prediction only (covariance grows as for a
  ``coast_accel_factor`` times stronger acceleration: the point may be manoeuvring; its velocity
  decays by ``coast_velocity_decay`` per frame, since a stale velocity extrapolated through a
  bounded motion such as a heart beat runs away from where the point turns back); a coasting
  point takes a blob in its grown gate only where the blob is likelier the point than clutter (the
  clutter density being the gate's count of blobs the points seen last frame do not take, over its
  area), so it does not jump onto speckle; re-acquired after 2+ unseen frames, its velocity restarts;
  while the caller holds the probe still (``update(still=True)``) its echo has not moved since the
  last frame, and the point (or a ``tentative`` one) searches its whole search window instead of
  its gate, taking the one blob there likelier its echo than clutter by the blob's own clutter
  density and contrast (:meth:`Tracker._reacquire_still`);
- ``merged``: two points share one blob: neither is updated by it (the midpoint is never
  reported as both points); the pair keeps its relative motion from before the merge while the
  blob moves its midpoint (and, without a caller's motion, bounds both gates), until the blobs
  separate;
- ``fitted``: measured by the caller (:meth:`Tracker.resolve`): two overlapping echoes told apart
  by a joint fit of their shapes (:mod:`usvs.pipeline.vision.pair_tracker`) where the detector sees one blob;
- ``lost``: coasting for more than ``max_coast`` frames; re-acquired by the one clear detection
  within ``reacquire_px`` of the last estimate (two or more there: still lost, never a guess; held
  still: the one there likelier its echo than clutter, as a coasting point);
- ``missing``: no usable frame (set by the caller for unreadable frames).

Identities: seeded tracks keep the seed order; automatic initialisation numbers the points by
their column (x) in the first frame where ``n_points`` detections are found.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter
from scipy.optimize import linear_sum_assignment

from usvs.pipeline.vision.detect import Detection
from usvs.pipeline.vision.evidence import EchoEvidence, EvidenceConfig, association_llr

__all__ = ["TrackerConfig", "PointEstimate", "Tracker", "STATES", "FREEHAND_STEP_PX", "FREEHAND_MIN_SIGMA_PX",
           "FREEHAND_CONTRAST_DROP_DB", "freehand_config"]

STATES = ("tentative", "confirmed", "coasting", "merged", "fitted", "lost", "missing")
_BIG = 1e12  # the assignment cost of a pair outside the gate
#: a point's velocity variance ((px / frame)^2) where its motion is given (a commanded motion, a
#: scene model's position): the velocity is known to be zero
_FIXED_VELOCITY_VAR = 1e-6
#: a point's blob contrast is a running mean: this of the last mean plus _CONTRAST_GAIN of the new
#: blob's (written out: 1 - 0.2 in floating point is not 0.8)
_CONTRAST_KEEP = 0.8
_CONTRAST_GAIN = 0.2
#: a point re-acquired after this many frames unseen restarts its velocity (stale: its jump is no speed)
_RESTART_AFTER_UNSEEN = 2
#: a hand-held probe (:func:`freehand_config`): its step per frame (px, sigma), the floor of a
#: centroid's sigma (px) and how much fainter than its own a point's blob may be (dB).  On PLUS's
#: fCal 2.0 sweep (820 x 616 px) the dots move up to 9 px a frame (median 3.5 px), a centroid wanders
#: by about a pixel as the echo changes shape, and a middle wire's echo fades by 12 dB within a few
#: frames as its incidence changes; 0 identity switches there for steps from 3 to 8 px
FREEHAND_STEP_PX = 5.0
FREEHAND_MIN_SIGMA_PX = 1.0
FREEHAND_CONTRAST_DROP_DB = 20.0
#: search windows span this many predicted sigmas around a point's prediction, plus _SEARCH_SLACK_PX
_SEARCH_SIGMAS = 4.0
_SEARCH_SLACK_PX = 4.0
#: a seed's click: the standard deviation (px, per axis) of its echo about it in the frame it was
#: clicked on, in that frame's evidence (a click on the echo's brightest pixel; over the 16 speckle
#: seeds of ``usvs bench track``'s 5 dB condition, 2 px let 3 of them confirm a blob 3-4 px from
#: the click, a speckle grain beside the echo, for the whole run)
_SEED_SIGMA_PX = 1.0
#: the search windows' half sizes are clamped to this range (px)
_MIN_HALF_PX = 16.0
_MAX_HALF_PX = 64.0


@dataclass(frozen=True)
class TrackerConfig:
    """Tracker settings (px and frames; a frame is one call of :meth:`Tracker.update`).

    Attributes
    ----------
    n_points : int
        Points tracked (strings, jaws).
    kalman : bool
        Smooth with the constant-velocity Kalman filter (False: the associated raw detections).
    accel_std_px, coast_accel_factor, coast_velocity_decay : float
        Process noise (px / frame^2), its factor while a point is unseen, and the decay of an unseen
        point's velocity per frame.
    gate_chi2, contrast_drop_db, merge_px : float
        The association gate (chi-square, 2 dof), how much fainter than its own a blob may be,
        and below which predicted distance two points may share one blob (px).
    confirm_hits, max_coast : int
        Hits to confirm a new track; frames a point may coast before it is lost.
    reacquire_px, init_search_px, init_speed_px, min_r_px2 : float
        Re-acquisition radius, seed capture radius (px), a new track's speed prior (px / frame),
        the measurement variance's floor (px^2).
    motion_noise, motion_noise_px : float
        The relative and absolute error of a commanded image motion (``update(motion_px=...)``).
    random_walk_px : float
        0 (default): the constant-velocity model.  > 0: a hand-held probe (freehand sweeps), whose
        image motion has no velocity to extrapolate: each point is predicted where it was, with a
        step of this standard deviation (px / frame) per axis.
    """

    n_points: int = 2
    kalman: bool = True  # False: report the associated raw detections (no smoothing)
    accel_std_px: float = 1.0  # process noise: white acceleration, px / frame^2 (heart motion ~1)
    coast_accel_factor: float = 3.0  # a point unseen may be manoeuvring: this times accel_std_px
    coast_velocity_decay: float = 0.5  # an unseen point's velocity is multiplied by this each frame
    gate_chi2: float = 13.8  # 99.9 % quantile of chi-square with 2 dof
    confirm_hits: int = 3
    max_coast: int = 15
    reacquire_px: float = 60.0
    contrast_drop_db: float = 10.0  # a point ignores blobs this much fainter than its own
    init_search_px: float = 6.0  # seeded tracks: a seed is taken by a detection this close
    min_r_px2: float = 0.0025  # floor of the measurement variance (0.05 px)^2
    init_speed_px: float = 5.0  # prior std of the speed of a new track, px / frame
    merge_px: float = 5.0  # two points predicted closer than this share one blob unless two are seen
    motion_noise: float = 0.5  # relative error of a commanded image motion (update(motion_px=...))
    motion_noise_px: float = 0.5
    random_walk_px: float = 0.0  # > 0: no velocity, a step of this sigma per frame (a hand-held probe)
    evidence: EvidenceConfig = EvidenceConfig()  # the confirmed state's evidence (echo, not speckle)

    def __post_init__(self):
        if int(self.n_points) < 1:
            raise ValueError(f"tracker n_points: must be >= 1, got {self.n_points}")
        if not self.gate_chi2 > 0:
            raise ValueError(f"tracker gate_chi2: must be > 0, got {self.gate_chi2}")
        if not self.random_walk_px >= 0:
            raise ValueError(f"tracker random_walk_px: must be >= 0, got {self.random_walk_px}")
        if not 0.0 <= self.coast_velocity_decay <= 1.0:
            raise ValueError(f"tracker coast_velocity_decay: must be in [0, 1], got {self.coast_velocity_decay}")


def freehand_config(n_points: int, step_px: float = FREEHAND_STEP_PX, **kwargs) -> "TrackerConfig":
    """Tracker settings for a hand-held probe (a freehand sweep): no velocity (a random walk of
    ``step_px`` px per frame), centroids trusted to ``FREEHAND_MIN_SIGMA_PX`` px, blobs up to
    ``FREEHAND_CONTRAST_DROP_DB`` fainter than a point's own; ``kwargs``: other fields."""
    return TrackerConfig(n_points=n_points, random_walk_px=step_px, min_r_px2=FREEHAND_MIN_SIGMA_PX**2,
                         contrast_drop_db=FREEHAND_CONTRAST_DROP_DB, **kwargs)


@dataclass(frozen=True)
class PointEstimate:
    """One point in one frame: estimate (px), its covariance (px^2), state, raw detection."""

    point: int
    state: str
    x: float
    y: float
    cov: np.ndarray  # (2, 2)
    det: Detection | None
    evidence: float = float("nan")  # the running mean log-likelihood ratio echo vs speckle (nepers)


def _window_half(p: np.ndarray, min_half_px: float = _MIN_HALF_PX, max_half_px: float = _MAX_HALF_PX) -> np.ndarray:
    """A search window's half sizes (x, y) px for a point of position covariance ``p`` (its top
    left 2 x 2, px^2): ``_SEARCH_SIGMAS`` sigmas plus ``_SEARCH_SLACK_PX``, clamped."""
    sd = np.sqrt(np.maximum(np.diag(p)[:2], 0.0))
    return np.clip(_SEARCH_SIGMAS * sd + _SEARCH_SLACK_PX, min_half_px, max_half_px)


def _searching(t: "_Track") -> bool:
    """Whether a point held still searches its window for its echo: unseen last frame, lost, or on
    a blob without the evidence of its echo (``tentative``: a speckle grain it drifted onto)."""
    return t.unseen > 0 or t.lost or not t.evidence.confirmed


def _new_filter(x: float, y: float, r: np.ndarray, q: float, p_vel: float) -> KalmanFilter:
    kf = KalmanFilter(dim_x=4, dim_z=2)
    kf.F = np.array([[1.0, 0, 1, 0], [0, 1, 0, 1], [0, 0, 1, 0], [0, 0, 0, 1]])
    kf.H = np.array([[1.0, 0, 0, 0], [0, 1, 0, 0]])
    # white acceleration: per axis [[1/4, 1/2], [1/2, 1]] q^2 (dt = 1 frame)
    g = np.array([[0.25, 0.5], [0.5, 1.0]]) * q * q
    kf.Q = np.zeros((4, 4))
    for ax in (0, 1):
        idx = [ax, ax + 2]
        kf.Q[np.ix_(idx, idx)] = g
    kf.x = np.array([x, y, 0.0, 0.0])
    kf.P = np.diag([r[0, 0], r[1, 1], p_vel, p_vel])
    kf.R = r
    return kf


class _Track:
    def __init__(self, point: int, kf: KalmanFilter, confirmed: bool, evidence: EvidenceConfig):
        self.point = point
        self.evidence = EchoEvidence(evidence, vouched=confirmed)
        self.kf = kf
        self.hits = 1
        self.misses = 0
        self.unseen = 0  # frames in a row with no blob at all (coasting; a merged point is seen)
        self.confirmed = confirmed
        self.lost = False
        self.last_det: Detection | None = None
        self.raw_xy = kf.x[:2].copy()
        self.contrast_db: float | None = None  # running mean of the matched blobs' contrast


class Tracker:
    """Track ``config.n_points`` points through a sequence of detection lists (one Kalman filter each).

    Parameters
    ----------
    config : TrackerConfig
    seeds : array_like (n_points, 2), optional
        Initial positions (px, column and row), e.g. clicked or given on the command line; without
        them the tracker initialises itself on the first frame where it finds ``n_points`` detections.

    Example
    -------
    >>> import usvs
    >>> setup = usvs.load_scene("strings")
    >>> frame = usvs.Renderer(setup.probe, setup.scene).render(setup.start, 0)
    >>> tracker = usvs.Tracker(usvs.TrackerConfig(n_points=2), seeds=[[613, 176], [541, 543]])
    >>> grain = usvs.estimate_grain_px(frame.image)
    >>> points = tracker.update(usvs.detect_blobs(frame.image, usvs.DetectorConfig(), grain, tracker.search_regions()))
    >>> [(p.state, round(p.x), round(p.y)) for p in points]  # px
    [('confirmed', 613, 176), ('confirmed', 541, 543)]
    """

    def __init__(self, config: TrackerConfig = TrackerConfig(), seeds=None):
        self.cfg = config
        self.tracks: list[_Track] = []
        self._frames = 0  # calls of update so far
        self._seeds = None
        if seeds is not None:
            s = np.asarray(seeds, dtype=np.float64).reshape(-1, 2)
            if s.shape[0] != config.n_points or not np.all(np.isfinite(s)):
                raise ValueError(f"tracker seeds: need {config.n_points} finite (x, y) pairs, got {s.tolist()}")
            self._seeds = s

    def check_seeds(self, shape: tuple, where: str):
        """Refuse seeds outside an image of ``shape`` (rows, cols), naming the seed and ``where``
        (the first frame): such a point could never be found and the run would track nothing."""
        if self._seeds is None:
            return
        h, w = shape[:2]
        for x, y in self._seeds:
            if not (0.0 <= x < w and 0.0 <= y < h):
                raise ValueError(f"seed {x:g},{y:g}: outside the {w} x {h} image ({where})")

    # --- helpers ------------------------------------------------------------------------------
    def _r(self, det: Detection) -> np.ndarray:
        r = np.array(det.cov, dtype=np.float64)
        r[0, 0] = max(r[0, 0], self.cfg.min_r_px2)
        r[1, 1] = max(r[1, 1], self.cfg.min_r_px2)
        return r

    def _q(self, t: _Track) -> np.ndarray:
        """Process noise of ``t``'s next prediction: unseen, the point may be manoeuvring (a heart
        beat), and is given that of a ``coast_accel_factor`` times stronger acceleration."""
        return t.kf.Q * (self.cfg.coast_accel_factor**2 if t.unseen > 0 else 1.0)

    def _initialise(self, dets: list[Detection]) -> bool:
        n = self.cfg.n_points
        if self._seeds is not None:
            taken, picks = set(), []
            for sx, sy in self._seeds:
                best, best_d = None, self.cfg.init_search_px**2
                for j, d in enumerate(dets):
                    dd = (d.x - sx) ** 2 + (d.y - sy) ** 2
                    if j not in taken and dd <= best_d:
                        best, best_d = j, dd
                if best is None:
                    return False  # wait until every seed has a blob near it
                taken.add(best)
                picks.append(dets[best])
        else:
            if len(dets) < n:
                return False
            picks = sorted(dets[:n], key=lambda d: (d.x, d.y))  # strongest n, numbered by column
        q = self.cfg.accel_std_px
        self.tracks = []
        seeded = self._seeds is not None  # a seed vouches for the identity: confirmed at once
        for i, d in enumerate(picks):
            t = _Track(i, _new_filter(d.x, d.y, self._r(d), q, p_vel=self.cfg.init_speed_px**2), confirmed=seeded,
                       evidence=self.cfg.evidence)
            if seeded:  # ... and for its echo where it was clicked: the first blob is weighed against the click
                t.evidence.taken(np.array([d.x, d.y]) - self._seeds[i], self._r(d) + np.eye(2) * self._seed_var(),
                                 d.clutter_density, d.contrast_db)
            t.last_det = d
            t.raw_xy = np.array([d.x, d.y])
            t.contrast_db = d.contrast_db
            self.tracks.append(t)
        return True

    def _seed_var(self) -> float:
        """The variance (px^2, per axis) of a seed's echo about its click in this frame: the click's
        own (``_SEED_SIGMA_PX``) in the first frame, grown by the motion the tracker allows a new point
        over each frame since (``init_speed_px``, or ``random_walk_px`` for a hand-held probe): a
        click goes stale, and a blob near it frames later is no longer vouched for."""
        k = max(self._frames - 1, 0)  # frames since the seeds' frame
        cfg = self.cfg
        grown = k * cfg.random_walk_px**2 if cfg.random_walk_px > 0 else (k * cfg.init_speed_px) ** 2
        return _SEED_SIGMA_PX**2 + grown

    def resolve(self, xy_px, sigma_px: float = 0.5) -> None:
        """Set every point to ``xy_px`` ((n_points, 2), px) measured by the caller (the pair
        tracker, :mod:`usvs.pipeline.vision.pair_tracker`, where the detector sees the two echoes as one
        blob), standard deviation ``sigma_px``, seen this frame; velocities kept."""
        for t, xy in zip(self.tracks, np.asarray(xy_px, dtype=np.float64).reshape(-1, 2)):
            t.kf.x[:2] = xy
            t.kf.P[:2, :] = 0.0
            t.kf.P[:, :2] = 0.0
            t.kf.P[0, 0] = t.kf.P[1, 1] = sigma_px**2
            t.lost = False
            t.misses = 0
            t.unseen = 0
            t.confirmed = True

    # --- per frame ------------------------------------------------------------------------------
    def search_regions(self, min_half_px: float = _MIN_HALF_PX, max_half_px: float = _MAX_HALF_PX):
        """Windows ``(x0, y0, x1, y1)`` around each point's next predicted position, 4 sigma of the
        predicted covariance wide (clamped), once every point is confirmed or coasting, or around
        the seeds before the first frame; ``None`` (search the whole frame) while any point is
        tentative or lost."""
        if not self.tracks:
            if self._seeds is None:
                return None
            r = self.cfg.init_search_px
            return [(x - r, y - r, x + r + 1, y + r + 1) for x, y in self._seeds]
        if any(not t.confirmed or t.lost for t in self.tracks):
            return None
        out = []
        for t in self.tracks:
            x = t.kf.F @ t.kf.x
            half = _window_half(t.kf.F @ t.kf.P @ t.kf.F.T + self._q(t), min_half_px, max_half_px)
            out.append((x[0] - half[0], x[1] - half[1], x[0] + half[0] + 1, x[1] + half[1] + 1))
        return out

    def update(self, dets: list[Detection], motion_px=None, predicted_px=None,
               predicted_sigma_px: float = 2.0, motion_sigma_px=None, still: bool = False) -> list[PointEstimate]:
        """Advance one frame with this frame's detections; returns one estimate per point.

        ``motion_px``: optional (n_points, 2) image displacement expected since the last frame
        (a servo loop's commanded motion, ``L v dt``): it replaces the constant-velocity
        prediction (control input of the Kalman filter), with a prediction noise of
        ``motion_noise * |motion| + motion_noise_px`` per axis, and ``motion_sigma_px`` (optional,
        (n_points,) px) added in quadrature: a part of the motion the caller cannot predict (a
        crossing sliding along a line whose direction is not estimated yet).
        ``predicted_px``: optional (n_points, 2) positions predicted by a model of the scene (a
        servo loop's estimated lines): where finite, they replace the prediction, with standard
        deviation ``predicted_sigma_px`` (identities through merges follow the model).
        ``still``: the caller held the probe still since the last frame (a servo holding still on
        a point it lost): an unseen point's echo is where it was, and is re-acquired by a search
        of its whole window (:meth:`_reacquire_still`).
        """
        cfg = self.cfg
        self._frames += 1
        if not self.tracks:
            if not self._initialise(dets):
                return [PointEstimate(i, "tentative", np.nan, np.nan, np.full((2, 2), np.nan), None)
                        for i in range(cfg.n_points)]
            return [self._estimate(t, self._confirmed_or_tentative(t), t.last_det) for t in self.tracks]
        if motion_px is None and cfg.random_walk_px > 0:  # a hand-held probe: no motion to extrapolate
            motion_px = np.zeros((len(self.tracks), 2))
        if motion_px is not None:
            self._predict_by_motion(motion_px, cfg.random_walk_px if cfg.random_walk_px > 0 else cfg.motion_noise_px,
                                    motion_sigma_px)
        else:
            self._predict_constant_velocity()
        if predicted_px is not None:
            self._place_predictions(predicted_px, predicted_sigma_px)
        cost, in_gate, m2_all = self._gate(dets, still)
        self._rule_out_clutter(cost, in_gate, m2_all, dets if still else None)
        assigned = {}
        if len(dets):
            rows, cols = linear_sum_assignment(cost)
            assigned = {i: j for i, j in zip(rows, cols) if cost[i, j] < _BIG}
        merged = self._merged(in_gate, assigned)
        if merged:
            merged = self._move_merged(merged, in_gate, dets, bound_gates=motion_px is None and predicted_px is None)
        out = []
        for i, t in enumerate(self.tracks):
            if i in merged:
                out.append(self._hold_merged(t))
            elif i in assigned:
                out.append(self._take(t, dets[assigned[i]]))
            else:
                out.append(self._coast(t))
        return out

    # --- the steps of a frame -------------------------------------------------------------------
    def _predict_by_motion(self, motion_px, noise_px: float, extra_sigma_px=None) -> None:
        """Predict every point by the caller's commanded image motion ``motion_px`` ((n_points, 2)
        px; non-finite: 0) instead of its velocity (the control input of the Kalman filter), with a
        prediction noise of ``motion_noise * |motion| + noise_px`` per axis, plus ``extra_sigma_px``
        ((n_points,) px, non-finite: 0) in quadrature."""
        cfg = self.cfg
        motion = np.asarray(motion_px, dtype=np.float64).reshape(len(self.tracks), 2)
        extra = np.zeros(len(self.tracks)) if extra_sigma_px is None else np.asarray(extra_sigma_px, dtype=np.float64)
        extra = np.where(np.isfinite(extra), extra, 0.0).reshape(len(self.tracks))
        for t, m, e in zip(self.tracks, motion, extra):
            m = np.where(np.isfinite(m), m, 0.0)
            t.kf.x[2:] = 0.0  # the commanded motion, not a velocity, moves the point
            t.kf.P[2:, :] = 0.0
            t.kf.P[:, 2:] = 0.0
            t.kf.P[2:, 2:] = np.eye(2) * _FIXED_VELOCITY_VAR
            t.kf.predict()
            t.kf.x[:2] += m
            sig = cfg.motion_noise * float(np.hypot(*m)) + noise_px
            t.kf.P[:2, :2] += np.eye(2) * (sig * sig + e * e)

    def _predict_constant_velocity(self) -> None:
        """Predict every point by its velocity; an unseen point's velocity decays (stale: bounded
        motion, a heart's, turns back) and its process noise grows (:meth:`_q`)."""
        for t in self.tracks:
            if t.unseen > 0:  # its velocity is stale: bounded motion (a heart's) turns back
                t.kf.x[2:] *= self.cfg.coast_velocity_decay
            t.kf.predict(Q=self._q(t))

    def _place_predictions(self, predicted_px, sigma_px: float) -> None:
        """Replace the prediction by the scene model's ``predicted_px`` ((n_points, 2) px) where
        finite, standard deviation ``sigma_px``, velocity zero."""
        pred = np.asarray(predicted_px, dtype=np.float64).reshape(len(self.tracks), 2)
        for t, q in zip(self.tracks, pred):
            if np.all(np.isfinite(q)):
                t.kf.x[:2] = q
                t.kf.x[2:] = 0.0
                t.kf.P = np.diag([sigma_px**2, sigma_px**2, _FIXED_VELOCITY_VAR, _FIXED_VELOCITY_VAR])

    def _gate(self, dets: list[Detection], still: bool = False):
        """Gating of every (point, detection) pair: the assignment cost (``_BIG`` outside the
        gate), the gate (bool, (n_points, n_dets)) and each point's Mahalanobis distances to the
        blobs in its gate (one dict per point, detection index -> d^2).  ``still``: a coasting
        point's gate is its whole search window (its echo has not moved since the last frame)."""
        cfg = self.cfg
        n_t, n_d = len(self.tracks), len(dets)
        cost = np.full((n_t, n_d), _BIG)  # assignment cost; gated pairs stay _BIG
        in_gate = np.zeros((n_t, n_d), bool)
        m2_all = [{} for _ in range(n_t)]  # each point's Mahalanobis distances to its gated blobs
        for i, t in enumerate(self.tracks):
            hx = t.kf.x[:2]
            p = t.kf.P[:2, :2]
            m2s = m2_all[i]
            window = _window_half(p) if still and _searching(t) else None
            for j, d in enumerate(dets):
                if t.misses > 0 and not d.strong:
                    continue  # a coasting or lost point re-acquires only on a clear blob
                if t.contrast_db is not None and d.contrast_db < t.contrast_db - cfg.contrast_drop_db:
                    continue  # appearance gate: much fainter than this point's blob
                nu = np.array([d.x, d.y]) - hx
                if t.lost:
                    ok = nu @ nu <= cfg.reacquire_px**2
                    c = float(nu @ nu)
                else:
                    s = p + self._r(d)
                    det_s = s[0, 0] * s[1, 1] - s[0, 1] * s[1, 0]  # 2 x 2: closed-form inverse
                    m2 = float((s[1, 1] * nu[0] ** 2 - (s[0, 1] + s[1, 0]) * nu[0] * nu[1] + s[0, 0] * nu[1] ** 2)
                               / det_s)
                    ok = m2 <= cfg.gate_chi2 if window is None else bool(np.all(np.abs(nu) <= window))
                    c = m2 + float(np.log(det_s))  # negative log-likelihood: a wide gate
                    # (a coasting track) does not steal a detection from a sharp one
                    m2s[j] = m2
                if ok:
                    cost[i, j] = c
                    in_gate[i, j] = True
        return cost, in_gate, m2_all

    def _rule_out_clutter(self, cost: np.ndarray, in_gate: np.ndarray, m2_all: list,
                          still_dets: list[Detection] | None = None) -> None:
        """Take out of the gates (in place) what a point unseen should not take: a lost point's
        gate holding more than one unexplained blob (ambiguous), and a coasting point's blobs that
        are likelier clutter than the point.  The blobs the points seen last frame take (assigned
        among themselves) are explained: they are not clutter to a coasting or lost point.
        ``still_dets`` (the frame's detections, the probe held still): an unseen or tentative point
        keeps only the one blob of its window likelier its echo than clutter
        (:meth:`_reacquire_still`); without one such blob, its ordinary gate and these rules."""
        cfg = self.cfg
        n_t, n_d = cost.shape
        seen = [k for k, t in enumerate(self.tracks) if t.unseen == 0 and not t.lost]
        explained = np.zeros(n_d, bool)
        if seen and n_d and len(seen) < n_t:
            for a, b in zip(*linear_sum_assignment(cost[seen])):
                explained[b] |= cost[seen[a], b] < _BIG
        for i, t in enumerate(self.tracks):
            if still_dets is not None and _searching(t):
                if self._reacquire_still(t, cost[i], in_gate[i], still_dets, explained):
                    continue
                for j, m2 in m2_all[i].items():  # no one echo in the window: back to the chi-square gate
                    if m2 > cfg.gate_chi2:
                        cost[i, j], in_gate[i, j] = _BIG, False
            n_clutter = int((in_gate[i] & ~explained).sum())
            if t.lost and n_clutter > 1:
                cost[i], in_gate[i] = _BIG, False  # ambiguous: a lost point re-acquires only a lone blob
            elif t.unseen > 0 and in_gate[i].any():
                # a coasting point's gate has grown: a blob in it is taken only where it is likelier
                # the point than clutter, whose density is the gate's count of unexplained blobs over
                # its area (n of them, at least 1; N(nu; S) >= n / (pi chi2 sqrt det S) <=>
                # m2 <= 2 ln(chi2 / 2n))
                limit = 2.0 * np.log(cfg.gate_chi2 / (2.0 * max(n_clutter, 1)))
                for j, m2 in m2_all[i].items():
                    if in_gate[i, j] and m2 > limit:
                        cost[i, j], in_gate[i, j] = _BIG, False

    def _reacquire_still(self, t: _Track, cost: np.ndarray, in_gate: np.ndarray, dets: list[Detection],
                         explained: np.ndarray) -> bool:
        """An unseen point's gate (``cost``, ``in_gate``: its rows, in place) while the probe is held
        still: of the unexplained blobs in it, the one likelier the echo than clutter is kept, if it
        is the only one (returns True); otherwise nothing is changed and False returned (two
        candidates: never a guess).  A coasting point's
        prediction may have been a guess (made on a line not estimated yet: paper-1 on render seed
        2 coasted 12 px off its echo at sigma 2.5 px, the echo 18.5 dB and unrivalled around), so
        its echo is taken to be where predicted or anywhere in its window: the ratio is
        ``ln(P_D max(N(nu; S), 1 / A) / lambda)`` (``A`` the window's area, ``lambda`` the blob's
        own clutter density; :func:`~usvs.pipeline.vision.evidence.association_llr` for the
        Gaussian) plus the blob's contrast's likelihood as the echo's
        (``EchoEvidence.appearance_llr``): a speckle grain, as dense as the grains around and
        fainter than the echo, is not taken."""
        p_d = self.cfg.evidence.detection_prob
        half = _window_half(t.kf.P)
        area = float(np.prod(2.0 * half))
        keep, beyond = [], []
        for j in np.nonzero(in_gate & ~explained)[0]:
            d = dets[j]
            nu = np.array([d.x, d.y]) - t.kf.x[:2]
            z = association_llr(nu, t.kf.P[:2, :2] + self._r(d), d.clutter_density, p_d, clip=False)
            z_window = float(np.log(p_d / (area * d.clutter_density))) if d.clutter_density > 0 else np.inf
            if max(z, z_window) + t.evidence.appearance_llr(d.contrast_db) > 0.0:
                keep.append(j)
                beyond.append(z_window > z)
        if len(keep) != 1:
            return False
        for j in np.nonzero(in_gate)[0]:
            if j != keep[0]:
                cost[j], in_gate[j] = _BIG, False
        if beyond[0]:  # the window, not the prediction, places it: re-seed the point
            # on the window's uniform prior (its covariance, h^2 / 3 per axis), so that its update and
            # its evidence are those of a blob anywhere in the window, not of one many sigmas off
            t.kf.P[:2, :] = 0.0
            t.kf.P[:, :2] = 0.0
            t.kf.P[0, 0], t.kf.P[1, 1] = half**2 / 3.0
        return True

    def _merged(self, in_gate: np.ndarray, assigned: dict) -> set:
        """The points that share one blob: two points predicted closer than a blob (``merge_px``),
        or a point whose gate holds only a detection taken by another point that sees nothing else
        either (update neither: never report the midpoint as both)."""
        n_t = len(self.tracks)
        merged = set()
        for i in range(n_t):
            for k in range(i + 1, n_t):
                ti, tk = self.tracks[i], self.tracks[k]
                if ti.lost or tk.lost:
                    continue
                if np.hypot(*(ti.kf.x[:2] - tk.kf.x[:2])) < self.cfg.merge_px:
                    merged.update((i, k))  # closer than a blob: they cannot be told apart
        for i in range(n_t):
            if i in assigned or self.tracks[i].lost:
                continue
            gate = np.nonzero(in_gate[i])[0]
            for k, j in assigned.items():
                if len(gate) and set(gate) <= {j} and set(np.nonzero(in_gate[k])[0]) <= {j}:
                    merged.update((i, k))
        return merged

    def _move_merged(self, merged: set, in_gate: np.ndarray, dets: list[Detection], bound_gates: bool) -> set:
        """A merged pair keeps its relative motion from before the merge; the one blob it makes
        (the brightest in its gates) moves the pair's midpoint, so both come out of a crossing on
        their own side.  ``bound_gates`` (constant-velocity mode: nothing else bounds the pair's
        gates through the merge): the blob measures the pair's midpoint, so each point is known to
        the blob's accuracy plus half a blob (its unseen place inside the merged echo); a caller's
        commanded motion or scene model moves each point on its own instead.  Returns the merged
        points: none when no blob is where the pair is (both coast: never a merge on a prediction
        alone)."""
        blobs = [j for j in range(len(dets)) if any(in_gate[i, j] for i in merged)]
        if not blobs:
            return set()
        d = max((dets[j] for j in blobs), key=lambda d: d.contrast_db)
        mid = np.mean([self.tracks[i].kf.x[:2] for i in merged], axis=0)
        shift = np.array([d.x, d.y]) - mid
        for i in merged:
            self.tracks[i].kf.x[:2] += shift
        if bound_gates:
            r_pair = self._r(d) + np.eye(2) * (0.5 * self.cfg.merge_px) ** 2
            for i in merged:
                kf = self.tracks[i].kf
                kf.update(kf.x[:2].copy(), R=r_pair)
        return merged

    def _hold_merged(self, t: _Track) -> PointEstimate:
        """A merged point this frame: not updated, and not lost (it is seen)."""
        t.misses = min(t.misses + 1, self.cfg.max_coast)
        t.unseen = 0
        t.hits = 0
        return self._estimate(t, "merged", None)

    def _take(self, t: _Track, d: Detection) -> PointEstimate:
        """Update point ``t`` with its assigned detection ``d``."""
        cfg = self.cfg
        t.evidence.taken(np.array([d.x, d.y]) - t.kf.x[:2], t.kf.P[:2, :2] + self._r(d), d.clutter_density,
                          d.contrast_db)
        t.kf.update(np.array([d.x, d.y]), R=self._r(d))
        if t.lost or t.unseen >= _RESTART_AFTER_UNSEEN:  # re-acquired after frames unseen: restart the
            t.kf.x[2:] = 0.0  # velocity (a coasting point's is stale, its jump no speed)
            t.kf.P[2:, 2:] = np.eye(2) * cfg.init_speed_px**2
        t.lost = False
        t.misses = 0
        t.unseen = 0
        t.hits += 1
        t.last_det = d
        t.raw_xy = np.array([d.x, d.y])
        t.contrast_db = (d.contrast_db if t.contrast_db is None
                         else _CONTRAST_KEEP * t.contrast_db + _CONTRAST_GAIN * d.contrast_db)
        if t.hits >= cfg.confirm_hits:
            t.confirmed = True
        return self._estimate(t, self._confirmed_or_tentative(t), d)

    @staticmethod
    def _confirmed_or_tentative(t: _Track) -> str:
        """A point seen this frame is ``confirmed`` only with the evidence that it follows its echo
        (:mod:`usvs.pipeline.vision.evidence`)."""
        return "confirmed" if t.confirmed and t.evidence.confirmed else "tentative"

    def _coast(self, t: _Track) -> PointEstimate:
        """Point ``t`` without a detection this frame: coasting, lost after ``max_coast`` frames."""
        t.misses += 1
        t.unseen += 1
        t.evidence.unseen()
        t.hits = 0
        if t.misses > self.cfg.max_coast:
            t.lost = True
            t.kf.x[2:] = 0.0  # hold the last estimate rather than drifting away
        return self._estimate(t, "lost" if t.lost else "coasting", None)

    def _estimate(self, t: _Track, state: str, det: Detection | None) -> PointEstimate:
        if self.cfg.kalman:
            x, y = float(t.kf.x[0]), float(t.kf.x[1])
            cov = t.kf.P[:2, :2].copy()
        else:
            x, y = (float(t.raw_xy[0]), float(t.raw_xy[1]))
            cov = self._r(det) if det is not None else t.kf.P[:2, :2].copy()
        return PointEstimate(t.point, state, x, y, cov, det, t.evidence.mean)
