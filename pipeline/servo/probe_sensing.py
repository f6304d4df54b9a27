"""What the probe loop sees: the simulated scanner, and the measurement of the two string crossings.

- :class:`ProbeWorld` is the simulator's side: the true probe pose ``^0T_s = ^0T_n ^nT_s`` (true
  calibration) gives the exact crossings (Krupa & Chaumette eqs. 1-6) and, for image features, the
  rendered B-mode frame with its ground truth.
- :class:`IdealSensor` measures the exact crossings (plus the scenario's seeded pixel noise).
- :class:`ImageSensor` tracks them in images, any scanner's: blob detection and one Kalman track per
  crossing (:mod:`usvs.pipeline.vision`), predicted by the image motion the last command should
  cause and, once the lines are estimated, by each estimated line's crossing with the estimated
  image plane (:class:`LineModel`).  Closer than ``enter_px`` the two crossings are tracked as a pair
  through their join (:mod:`usvs.pipeline.vision.pair_tracker`), predicted by the estimated lines'
  *motion* since the last frame (with a wrong assumed calibration their absolute crossings are
  several pixels off, their motion is right to a fraction of it).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pinocchio as pin

from usvs.control import metric_from_pixel, pixel_from_metric
from usvs.control.estimation import direction_from_theta
from usvs.pipeline.servo.loop import Measurement, Prediction
from usvs.pipeline.vision.detect import DetectorConfig, detect_blobs, estimate_grain_px
from usvs.pipeline.vision.pair_tracker import PairTracker
from usvs.pipeline.vision.pairfit import echo_covariance_px
from usvs.pipeline.vision.tracker import Tracker, TrackerConfig
from usvs.render import Renderer, intersect_line_plane
from usvs.render.probe import FWHM_PER_SIGMA

__all__ = ["LineModel", "ProbeWorld", "IdealSensor", "ImageSensor", "MODEL_AFTER", "DETECTOR"]

#: the estimated lines predict the tracked points once each has been fed this many points
MODEL_AFTER = 10
#: a line this close to parallel to the image plane (|u_z| / |u|) has no crossing to predict
PARALLEL_LINE = 1e-6
#: the standard deviation of the slope ``|u_xy| / |u_z|`` (in the probe frame) of a line whose
#: direction is not estimated yet (fed fewer than ``MODEL_AFTER`` points): its crossing slides by
#: this times the image plane's out-of-plane displacement there in a way the commanded motion does
#: not predict (paper-1's first string has slope 2.75 at the start, the RLS's first guess sqrt 2; on
#: render seed 2 the first commands moved its crossing 3.1 times the displacement off the prediction)
UNESTIMATED_SLOPE = 3.0
DETECTOR = DetectorConfig()


@dataclass(frozen=True)
class LineModel:
    """The controller's estimated lines at one frame, frozen: where they cut an image plane.

    Attributes
    ----------
    thetas : tuple of ndarray (4,)
        Each line's RLS parameters ``(a, b, c, d)`` in ``F_f`` (eqs. 25-32).
    counts : tuple of int
        Points each estimate has been fed (the estimates change only when fed).
    wMf : pinocchio.SE3
        ``F_f = F_s(t=0)`` in ``F_0`` as the controller knows it.
    wMs_hat : pinocchio.SE3
        The estimated probe pose of this frame (``^0T_n ^nT_s`` with the assumed calibration).
    probe : usvs.render.Probe
        The scanner's declared geometry and resolution (centre pixel, PSF, elevation beam).
    pixel_m : tuple of float
        The assumed pixel size ``(S_x, S_y)`` (m).
    """

    thetas: tuple
    counts: tuple
    wMf: pin.SE3
    wMs_hat: pin.SE3
    probe: object
    pixel_m: tuple

    @property
    def ready(self) -> bool:
        """Every line estimated from at least ``MODEL_AFTER`` points."""
        return all(n >= MODEL_AFTER for n in self.counts)

    def directions_f(self) -> list:
        """Each line's unit direction ``^fu = (a, b, 1) / |(a, b, 1)|`` (eq. 32)."""
        return [direction_from_theta(t) for t in self.thetas]

    def crossings_px(self, wMs_hat: pin.SE3 | None = None) -> np.ndarray:
        """Where each line fed ``MODEL_AFTER`` points cuts the image plane at ``wMs_hat`` (default:
        this frame's), (n, 2) px with the assumed pixel size; NaN where unknown."""
        sMf = (self.wMs_hat if wMs_hat is None else wMs_hat).inverse() * self.wMf
        out = np.full((len(self.thetas), 2), np.nan)
        for i, (n, (a, b, c, d)) in enumerate(zip(self.counts, self.thetas)):
            if n < MODEL_AFTER:
                continue
            m = sMf.act(np.array([c, d, 0.0]))
            u = sMf.rotation @ np.array([a, b, 1.0])
            if abs(u[2]) < PARALLEL_LINE * np.linalg.norm(u):
                continue
            out[i] = pixel_from_metric((m - m[2] / u[2] * u)[:2], self.probe.center_px, self.pixel_m)
        return out

    def out_of_plane_px(self, wMs_from: pin.SE3, xy_px: np.ndarray) -> np.ndarray:
        """How far each image point ``xy_px`` (n, 2) px of this frame's plane (at ``wMs_hat``) has
        moved along the plane's normal since the probe was at ``wMs_from`` (n,) px (the assumed
        pixel size ``S_x``): what slides a crossing along its line."""
        fromMs = wMs_from.inverse() * self.wMs_hat
        xy_m = metric_from_pixel(np.asarray(xy_px, dtype=np.float64).reshape(-1, 2), self.probe.center_px,
                                 self.pixel_m)
        return np.array([fromMs.act(np.array([x, y, 0.0]))[2] for x, y in xy_m]) / self.pixel_m[0]

    def echo_shapes_px(self, wMs_hat: pin.SE3, xy_px: np.ndarray) -> list:
        """Each line's echo shape (2, 2) px^2 at its point ``xy_px`` (n, 2) seen from ``wMs_hat``
        (:func:`~usvs.pipeline.vision.pairfit.echo_covariance_px`: the PSF, along the beam there for a
        convex probe, and the elevation beam; the assumed pixel size)."""
        sRf = wMs_hat.rotation.T @ self.wMf.rotation
        p = self.probe
        out = []
        for u_f, xy in zip(self.directions_f(), np.asarray(xy_px, dtype=np.float64).reshape(-1, 2)):
            lateral, angle = p.lateral_fwhm_m, 0.0
            if p.geometry != "linear":  # the beam through the point, and the lateral width at its range
                x, y = metric_from_pixel(xy, p.center_px, self.pixel_m)
                angle = float(np.arctan2(x, y - p.apex_y_m))
                lateral = p.angular_fwhm_rad * float(np.hypot(x, y - p.apex_y_m))
            out.append(echo_covariance_px(sRf @ u_f, lateral / FWHM_PER_SIGMA, p.axial_fwhm_m / FWHM_PER_SIGMA,
                                          p.sigma_elevation_m, self.pixel_m, angle))
        return out


class ProbeWorld:
    """The simulated scanner: the true calibration, the phantom's lines and (images) the renderer.

    Parameters
    ----------
    sc : ProbeServoScenario
        The scenario; its render scenario gives the probe (with the scenario's true pixel size) and
        the scene.
    images : bool
        Render B-mode frames (else only the exact crossings).
    """

    def __init__(self, sc, images: bool):
        rs = sc.render_scenario()
        if tuple(rs.probe.pixel_size_m) != tuple(sc.pixel_true_m):
            rs = replace(rs, probe=replace(rs.probe, pixel_size_m=tuple(sc.pixel_true_m)))
        self.nMs_true = sc.nMs_true
        self.probe = rs.probe
        self.scene = rs.scene
        self.lines = [r.line for r in rs.scene.reflectors]
        self.renderer = Renderer(self.probe, self.scene) if images else None

    def true_pose(self, wMn: pin.SE3) -> pin.SE3:
        """``^0T_s = ^0T_n ^nT_s`` with the true calibration."""
        return wMn * self.nMs_true

    def crossings_px(self, wMs: pin.SE3) -> np.ndarray:
        """The exact crossings (n, 2) px (true pixel size), NaN where a line misses the plane."""
        out = []
        for ln in self.lines:
            cr = intersect_line_plane(ln, wMs)
            out.append(pixel_from_metric(cr.p_s[:2], self.probe.center_px, self.probe.pixel_size_m)
                       if cr.valid else (np.nan, np.nan))
        return np.array(out, dtype=np.float64)

    def acquire(self, wMs: pin.SE3, k: int):
        """Frame ``k`` at the true pose ``wMs``: ``(frame, truth_px)``; the frame is None without
        images, the truth the exact crossings then, else the frame's echo centres."""
        if self.renderer is None:
            return None, self.crossings_px(wMs)
        frame = self.renderer.render(wMs, k)
        return frame, np.array([[t.echo_x_px, t.echo_y_px] for t in frame.truth])


class IdealSensor:
    """The exact crossings as the measurement, with seeded Gaussian pixel noise (std ``noise_px``)."""

    def __init__(self, probe, noise_px: float = 0.0, seed: int = 0):
        self.probe = probe
        self.noise_px = float(noise_px)
        self.rng = np.random.default_rng(seed)

    def measure(self, k: int, truth_px: np.ndarray, prediction: Prediction | None = None) -> Measurement:
        """The measurement of frame ``k`` from the exact crossings ``truth_px`` (n, 2) px."""
        seen = truth_px + self.rng.normal(0.0, self.noise_px, truth_px.shape) if self.noise_px > 0 else truth_px
        p = self.probe
        vis = p.in_field_of_view(*metric_from_pixel(truth_px, p.center_px, p.pixel_size_m).T)
        bad = [i for i, ok in enumerate(np.atleast_1d(vis)) if not ok or not np.all(np.isfinite(truth_px[i]))]
        hold = f"line {bad[0] + 1} does not cross the image" if bad else None
        return Measurement(k, seen, ("ideal",) * len(truth_px), hold, prediction=prediction, true_px=truth_px)


class ImageSensor:
    """The crossings tracked in B-mode images, seeded on the first frame (the user's click).

    Parameters
    ----------
    first_image : ndarray (rows, cols) uint8
        The first frame; its speckle grain sizes the detector.
    seeds_px : ndarray (n, 2)
        Each crossing in the first frame (px).
    use_model : bool
        Predict from the estimated lines (their crossings; their motion through the join); off, from
        the commanded image motion only (a scripted sweep through the join and out, as the
        calibration's: a model from a wrong calibration would pull the points off their blobs).
    """

    def __init__(self, first_image: np.ndarray, seeds_px: np.ndarray, use_model: bool = True):
        self.tracker = Tracker(TrackerConfig(len(seeds_px)), seeds=np.asarray(seeds_px, dtype=np.float64))
        self.grain = estimate_grain_px(first_image)
        self.pair = PairTracker(DETECTOR.grey_per_neper)
        self.use_model = use_model
        self._pair_model = None  # last frame's (RLS counts, estimated pose, model crossings, echo shapes)
        self._last_pose = None  # the last frame's estimated probe pose (the model's)

    def measure(self, k: int, image: np.ndarray, prediction: Prediction | None = None) -> Measurement:
        """Detect and track the crossings in frame ``k``; ``prediction`` from the servo."""
        model = prediction.model if (prediction is not None and self.use_model) else None
        motion = prediction.motion_px if prediction is not None else None
        predicted = model.crossings_px() if model is not None else None
        dets = detect_blobs(image, DETECTOR, self.grain, self.tracker.search_regions())
        still = motion is not None and not np.any(np.asarray(motion))  # the servo held still: the echoes did not move
        est = self.tracker.update(dets, motion, predicted, motion_sigma_px=self._unpredicted_px(prediction),
                                  still=still)
        s = np.array([[e.x, e.y] for e in est])
        states = [e.state for e in est]
        if model is not None and len(est) == 2:
            pair = self._track_pair(image, s, states, model, predicted)
            if pair is not None:
                s, states = pair.xy, pair.states
        return Measurement(k, s, tuple(states), prediction=prediction, detections=tuple((d.x, d.y) for d in dets))

    def _unpredicted_px(self, prediction: Prediction | None):
        """Per point, the standard deviation (px) of the image motion since the last frame the
        commanded motion does not predict: the slide of its crossing along a line not estimated
        yet (``UNESTIMATED_SLOPE`` times the out-of-plane displacement at the point); 0 for a line
        the model predicts.  None without a model or before the second frame."""
        model = prediction.model if prediction is not None else None
        last, self._last_pose = self._last_pose, (model.wMs_hat if model is not None else None)
        if model is None or last is None or not self.tracker.tracks:
            return None
        xy = np.array([t.kf.x[:2] for t in self.tracker.tracks])
        unknown = np.array([n < MODEL_AFTER for n in model.counts])
        return np.where(unknown, UNESTIMATED_SLOPE * np.abs(model.out_of_plane_px(last, xy)), 0.0)

    def _track_pair(self, image: np.ndarray, s_px: np.ndarray, states: list, model: LineModel, model_px):
        """The two crossings near their join, tracked as a pair from where the tracker had them
        apart; the model's motion and echo shapes from this frame's estimated lines at this and the
        last frame's estimated pose.  Returns the pair's state (and sets the tracker's points to it),
        or None where the tracker's points stand."""
        if not model.ready:
            return None
        pt = self.pair
        prev, now = self._pair_model, None
        if pt.active or float(np.hypot(*(s_px[0] - s_px[1]))) < pt.cfg.enter_px:
            at = pt.xy if pt.active else s_px
            now = (model.counts, model.wMs_hat, model_px, model.echo_shapes_px(model.wMs_hat, at))
        self._pair_model = now
        if now is None:
            return None
        if not pt.active:
            if states == ["confirmed", "confirmed"]:
                pt.start(s_px, now[3])
            return None
        if prev is None or prev[0] != model.counts:  # the same lines at the last pose
            pose = prev[1] if prev is not None else model.wMs_hat
            prev = (model.counts, pose, model.crossings_px(pose), model.echo_shapes_px(pose, pt.xy))
        motion = now[2] - prev[2]
        got = pt.step(image, np.where(np.isfinite(motion), motion, 0.0), [a - b for a, b in zip(now[3], prev[3])])
        if got is not None:
            self.tracker.resolve(got.xy)
        return got

    @property
    def pair_fits(self) -> dict:
        """Frames the pair near the join was measured by the two-template fit: tried, taken."""
        return {"tried": self.pair.fits, "taken": self.pair.fits_taken}
