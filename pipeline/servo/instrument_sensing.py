"""What the instrument loop sees: the simulated heart and scanner, and the measurement of the jaws.

- :class:`InstrumentWorld` is the simulator's side: the probe pose of each frame (static or a
  cardiac and respiratory motion, the trocar moving with it), the exact jaw/plane crossings of the
  instrument where the robot holds it (Vitrani et al. eq. 1) and, for image features, the rendered
  B-mode frame (heart-wall tissue, a blood pool, metal jaws with comet tails and shadows) with its
  ground truth.
- :class:`IdealJawSensor` measures the exact crossings.
- :class:`JawImageSensor` tracks the two jaw echoes in images, any scanner's (blob detection and one
  Kalman track per jaw, :mod:`usvs.pipeline.vision`), seeded on the first frame (the user's click)
  and predicted by the image motion the last command should cause.
"""
from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
import pinocchio as pin

from usvs.control import metric_from_pixel
from usvs.control.instrument import InstrumentPose, crossings
from usvs.pipeline.servo.loop import Measurement, Prediction
from usvs.pipeline.vision.detect import DetectorConfig, detect_blobs, estimate_grain_px
from usvs.pipeline.vision.tracker import Tracker, TrackerConfig
from usvs.render import Renderer
from usvs.render.motion import Motion
from usvs.render.scene import Instrument, instrument_scene

__all__ = ["InstrumentWorld", "IdealJawSensor", "JawImageSensor", "JAW_DETECTOR", "MIN_SHAFT_DEPTH_M"]

JAW_DETECTOR = DetectorConfig(metal_echoes=True)  # the features are the metal jaws' echoes
#: the rendered shaft reaches at least this far back from the apex (m)
MIN_SHAFT_DEPTH_M = 1e-3


class InstrumentWorld:
    """The simulated probe motion and, with images, the scanner rendering the instrument.

    Parameters
    ----------
    sc : InstrumentScenario
    images : bool
        Render B-mode frames (the scenario's render scene; its world is the probe frame at the
        start, placed in F_0 by the scenario's probe pose).
    """

    def __init__(self, sc, images: bool):
        self.sc = sc
        m = dict(sc.motion)
        self.motion = Motion(m.pop("kind", "static"), sc.wMp, frame_rate_hz=1.0 / sc.period_s, **m)
        self.render_s = 0.0  # wall time spent rendering (the simulated scanner's, not the controller's)
        self.renderer = self.probe = self.medium = None
        if images:
            rs = sc.render_scenario()
            self.probe = rs.probe
            med = rs.scene.medium  # its world is the probe frame at the start: regions into F_0
            self.medium = replace(med, regions=tuple(replace(r, center_m=tuple(sc.wMp.act(np.asarray(r.center_m))))
                                                     for r in med.regions))
            self.instrument_spec = rs.scene.instrument
            start = sc.start_pose()
            self.renderer = Renderer(self.probe, self._scene(sc.wMp * pin.SE3(start.R, start.apex), sc.start_depth_m))

    def probe_pose(self, k: int) -> pin.SE3:
        """The probe (and the trocar fixed in its frame) at frame ``k``, F_0."""
        return self.motion.pose(k)

    def _scene(self, wMi: pin.SE3, depth_m: float):
        """The render scene with the instrument where the robot holds it (F_0), its shaft ``depth_m``
        back from the apex (to the trocar)."""
        spec = self.instrument_spec
        k = wMi.rotation[:, 2]
        d = max(float(depth_m), MIN_SHAFT_DEPTH_M)
        ins = Instrument(tuple(wMi.translation - d * k), wMi.rotation, d, np.degrees(self.sc.phi), spec.jaw_length_m,
                         spec.jaw_diameter_m, spec.shaft_diameter_m, spec.echo_db)
        return instrument_scene(ins, self.medium)

    def render(self, k: int, wMp: pin.SE3, wMi: pin.SE3, depth_m: float):
        """Frame ``k`` seen from ``wMp`` with the instrument at ``wMi``: (frame, true jaw echoes
        (2, 2) px, NaN where a jaw is not seen)."""
        t0 = time.perf_counter()
        self.renderer.scene = self._scene(wMi, depth_m)
        frame = self.renderer.render(wMp, k)
        self.render_s += time.perf_counter() - t0
        jaws = [t for t in frame.truth if t.name.startswith("jaw")]
        return frame, np.array([[t.echo_x_px, t.echo_y_px] if t.visible else [np.nan, np.nan] for t in jaws])

    def in_plane(self, px: np.ndarray) -> np.ndarray:
        """(2, 3) points of the image plane in F_P (m) at pixels ``px`` (2, 2) (eq. 6)."""
        return np.column_stack([metric_from_pixel(px, self.probe.center_px, self.probe.pixel_size_m), np.zeros(2)])


class IdealJawSensor:
    """The exact jaw/plane crossings of the instrument pose as the measurement."""

    def measure(self, k: int, pose: InstrumentPose, wMp: pin.SE3) -> Measurement:
        """The measurement of frame ``k``: the crossings (2, 3) in F_P, or a hold when a jaw does not
        cross the image plane."""
        try:
            M, _ = crossings(pose)
        except ValueError as exc:
            return Measurement(k, None, (), f"{exc}: holding still", probe_pose=wMp, hold_persistent=True)
        return Measurement(k, None, (), None, points_m=M, probe_pose=wMp)


class JawImageSensor:
    """The two jaw echoes tracked in B-mode images, seeded on the first image showing both.

    ``in_plane``: maps (2, 2) px to (2, 3) image-plane points in F_P (m), the scanner's pixel size.
    """

    def __init__(self, in_plane):
        self.in_plane = in_plane
        self.tracker = None
        self.grain = None

    @property
    def seeded(self) -> bool:
        """The tracker has its seeds."""
        return self.tracker is not None

    def seed(self, image: np.ndarray, seeds_px) -> bool:
        """Seed the tracker on ``image`` with each jaw's echo ``seeds_px`` (2, 2) px (the user's
        click); refused (False) while a jaw is not in the image (NaN)."""
        if seeds_px is None or not np.all(np.isfinite(seeds_px)):
            return False
        self.tracker = Tracker(TrackerConfig(2), seeds=np.asarray(seeds_px, dtype=np.float64))
        self.grain = estimate_grain_px(image)
        return True

    def measure(self, k: int, image: np.ndarray, prediction: Prediction | None = None) -> Measurement:
        """Detect and track the jaws in frame ``k`` (a hold until the tracker is seeded)."""
        if self.tracker is None:
            return Measurement(k, np.full((2, 2), np.nan), (),
                               "a jaw is not in the first image: nothing to seed the tracker", prediction=prediction)
        dets = detect_blobs(image, JAW_DETECTOR, self.grain, self.tracker.search_regions())
        est = self.tracker.update(dets, prediction.motion_px if prediction is not None else None)
        s_px = np.array([[e.x, e.y] for e in est])
        return Measurement(k, s_px, tuple(e.state for e in est), points_m=self.in_plane(s_px), prediction=prediction,
                           detections=tuple((d.x, d.y) for d in dets))
