"""Probe guidance by visual servoing (Krupa & Chaumette 2006): render -> track -> control -> robot.

One iteration, top to bottom in :meth:`ProbeServo.step`:
1. the true probe pose ``^0T_s = ^0T_n ^nT_s`` (true calibration) gives the frame: the exact
   crossings (``ideal`` features) or a rendered B-mode frame tracked by the blob tracker
   (``images``), in pixels; the tracker's prediction is the image motion the last command should
   cause, then, once the line estimates have settled, each estimated line's crossing with the
   estimated image plane.  Closer than 20 px the two crossings are tracked as a pair through
   their join (:mod:`usvs.pipeline.vision.pair_tracker`): a two-template fit of their overlapping echoes,
   predicted by the estimated lines' motion (not their absolute crossings: with a wrong assumed
   calibration those are several pixels off), measures both points and tells which is which;
2. pixels -> metres with the *assumed* pixel size (eq. 6); the estimated probe pose
   ``^0T_n ^nT_s`` (assumed calibration) places the points in ``F_f = F_s(t=0)`` for the RLS
   estimate of each line direction (eqs. 25-33), expressed back in ``F_s`` (eq. 33);
3. ``L_s`` from the measured points and estimated directions (eq. 17), rank 3 once the points
   join; the redundancy law with the theta-u secondary task once the visual error is below
   ``secondary_below_px`` (eqs. 19-24);
4. the probe screw -> end-effector screw with the assumed ``^nT_s`` (eq. 21); the end-effector
   moves by integrating it over SE3 for one period (``pin.exp6``), as in the paper's simulator, or,
   with a robot, through the UR5's joint velocities (damped least squares, limits; ``usvs.control.robot``).
If the tracker loses a point (lost, or coasting more than ``COAST_FRAMES`` frames), the commanded
screw is zero and the reason is recorded; ``lost_frames`` counts those frames.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin

from usvs.control import (LineRLS, Robot, ee_screw_from_probe_screw, integration_rate, metric_from_pixel, pixel_from_metric,
                     redundancy_law, stacked_interaction, theta_u)
from usvs.render import Renderer, intersect_line_plane, load_scenario, pose_from_rxyz_deg, rotation_from_rxyz_deg
from usvs.render.probe import FWHM_PER_SIGMA
from usvs.render.presets import take_fields

from usvs.pipeline.vision.detect import DetectorConfig, detect_blobs, estimate_grain_px
from usvs.pipeline.vision.pair_tracker import PairTracker
from usvs.pipeline.vision.pairfit import echo_covariance_px
from usvs.pipeline.servo.scenarios import load_scenario_file
from usvs.pipeline.servo.loop import COAST_FRAMES, count_id_switches, hold_reason
from usvs.pipeline.vision.tracker import Tracker, TrackerConfig

__all__ = ["ProbeServoScenario", "load_probe_scenario", "ProbeServo", "SCENARIO_DIR", "run_probe_servo"]

SCENARIO_DIR = Path(__file__).parent / "scenarios"
#: the estimated lines predict the tracked points once each has been fed this many points
MODEL_AFTER = 10
DETECTOR = DetectorConfig()


def _pose(t, rxyz, where) -> pin.SE3:
    try:
        return pose_from_rxyz_deg(t, rxyz)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None


@dataclass(frozen=True)
class ProbeServoScenario:
    name: str
    render: str
    start: pin.SE3  # true ^0T_s at k = 0
    nMs_true: pin.SE3
    nMs_assumed: pin.SE3
    pixel_true_m: tuple[float, float]
    pixel_assumed_m: tuple[float, float]
    target_px: np.ndarray  # (n, 2)
    gain: float
    period_s: float
    steps: int
    secondary_below_px: float
    join_below_px: float
    references: tuple  # ((from_step, rotation), ...)
    theta0: tuple
    f0: float
    soft_start_steps: int = 0  # images: the gain ramps up linearly over these first steps
    feature_noise_px: float = 0.0  # ideal features: Gaussian measurement noise (std, px), seeded
    noise_seed: int = 0
    robot_base: pin.SE3 = pin.SE3(np.eye(3), np.array([-0.45, -0.1, -0.1]))  # UR5 base in F_0
    robot_q0: tuple = (0.0, -1.2, 1.5, -1.9, -1.57, 0.0)  # IK initial guess (rad)
    robot_integration_hz: float | None = None  # None: exact joint steps; a rate: first-order integration (usvs.control.robot)
    render_seed: int | None = None  # seed of the rendered scatterer field and noise (None: the render scenario's)

    def render_scenario(self):
        """The render scenario the images come from (``render``, its seed replaced by ``render_seed``)."""
        return load_scenario(self.render, seed=self.render_seed)

    def reference(self, k: int) -> np.ndarray:
        rot = self.references[0][1]
        for start, r in self.references:
            if k >= start:
                rot = r
        return rot


def load_probe_scenario(name_or_path: str) -> ProbeServoScenario:
    """A probe-servo scenario: built-in name (``paper-1``, ``paper-2``) or a TOML file."""
    return load_scenario_file(name_or_path, SCENARIO_DIR, "servo scenario", _build)


def _build(cfg: dict, path: Path) -> ProbeServoScenario:
    take_fields(cfg, {"render", "start", "true_calibration", "assumed_calibration", "task", "estimator", "robot"}, "top level")
    rob = take_fields(cfg.get("robot", {}), {"base_m", "base_rxyz_deg", "q0_rad", "integration_hz"}, "robot")
    start = take_fields(cfg.get("start", {}), {"translation_m", "rxyz_deg"}, "start")
    cal = {}
    for key in ("true_calibration", "assumed_calibration"):
        c = take_fields(cfg.get(key, {}), {"nts_m", "nRs_rxyz_deg", "pixel_size_m"}, key)
        sx, sy = (float(v) for v in c.get("pixel_size_m", (0.0005, 0.0005)))
        if not (sx > 0 and sy > 0):
            raise ValueError(f"{key}.pixel_size_m: must be positive, got {[sx, sy]}")
        cal[key] = (_pose(c.get("nts_m", (0.05, 0, 0)), c.get("nRs_rxyz_deg", (0, 0, 0)), key), (sx, sy))
    task = take_fields(cfg.get("task", {}), {"target_px", "gain", "period_s", "steps", "secondary_below_px",
                                       "join_below_px", "references", "soft_start_steps", "feature_noise_px",
                                       "noise_seed"}, "task")
    target = np.asarray(task.get("target_px", [[360.0, 288.0], [360.0, 288.0]]), dtype=np.float64)
    if target.ndim != 2 or target.shape[1] != 2 or not np.all(np.isfinite(target)):
        raise ValueError(f"task.target_px: expected a list of [x, y] pixel pairs, got {task.get('target_px')}")
    refs = []
    for i, r in enumerate(task.get("references", [{"from_step": 0, "rxyz_deg": start.get("rxyz_deg", (0, 0, 0))}])):
        take_fields(r, {"from_step", "rxyz_deg"}, f"task.references[{i}]")
        refs.append((int(r.get("from_step", 0)), rotation_from_rxyz_deg(r["rxyz_deg"])))
    refs.sort(key=lambda x: x[0])
    est = take_fields(cfg.get("estimator", {}), {"theta0", "f0"}, "estimator")
    gain, period, steps = float(task.get("gain", 0.8)), float(task.get("period_s", 0.04)), int(task.get("steps", 800))
    for name, v in (("task.gain", gain), ("task.period_s", period), ("task.steps", steps)):
        if not v > 0:
            raise ValueError(f"{name}: must be > 0, got {v}")
    return ProbeServoScenario(
        path.stem, str(cfg.get("render", "strings")),
        _pose(start.get("translation_m", (0, 0, 0)), start.get("rxyz_deg", (0, 0, 0)), "start"),
        cal["true_calibration"][0], cal["assumed_calibration"][0], cal["true_calibration"][1],
        cal["assumed_calibration"][1], target, gain, period, steps, float(task.get("secondary_below_px", 5.0)),
        float(task.get("join_below_px", 5.0)), tuple(refs), tuple(est.get("theta0", (1.0, 1.0, 1.0, 1.0))),
        float(est.get("f0", 1e8)), int(task.get("soft_start_steps", 0)), float(task.get("feature_noise_px", 0.0)),
        int(task.get("noise_seed", 0)),
        _pose(rob.get("base_m", (-0.45, -0.1, -0.1)), rob.get("base_rxyz_deg", (0, 0, 0)), "robot"),
        tuple(float(v) for v in rob.get("q0_rad", (0.0, -1.2, 1.5, -1.9, -1.57, 0.0))),
        integration_rate(rob.get("integration_hz")))


@dataclass
class StepRecord:
    k: int
    s_px: np.ndarray  # (n, 2) measured
    true_px: np.ndarray  # (n, 2) truth (echo centres)
    error_px: float  # norm of s - s* (px)
    theta_u_deg: float  # orientation error as the controller sees it (estimated pose), deg
    theta_u_true_deg: float  # true orientation error (differs by the calibration error), deg
    v: np.ndarray  # probe screw (6)
    u0_hat: np.ndarray  # (n, 3) estimated world directions
    u_s_hat: np.ndarray  # (n, 3) estimated probe-frame directions
    rank: int
    secondary: bool
    states: list
    stopped: str | None
    frame: object = None  # the rendered Frame (images mode)
    wMs: pin.SE3 | None = None
    detections: list = field(default_factory=list)  # raw detections of the frame (px)
    joints_w: np.ndarray | None = None  # robot joint origins in F_0 (robot runs), (nj + 1, 3)


class ProbeServo:
    """The closed loop of one scenario; ``features`` is ``ideal`` or ``images``."""

    def __init__(self, sc: ProbeServoScenario, features: str = "images", robot: str = "none",
                 merge_model: bool = True):
        """``merge_model``: the tracker's prediction comes from the estimated lines' crossings once
        they are estimated (identities through a held join); off, from the commanded image motion
        only (a scripted motion that passes through the join and out, as the calibration's sweep:
        a model from a wrong calibration would pull the points off their blobs)."""
        if features not in ("ideal", "images"):
            raise ValueError(f"--features: must be ideal or images, got {features!r}")
        if robot not in ("none", "ur5"):
            raise ValueError(f"--robot: must be none or ur5, got {robot!r}")
        self.sc = sc
        self.features = features
        rs = sc.render_scenario()
        if tuple(rs.probe.pixel_size_m) != tuple(sc.pixel_true_m):
            import dataclasses

            rs = dataclasses.replace(rs, probe=dataclasses.replace(rs.probe, pixel_size_m=tuple(sc.pixel_true_m)))
        self.probe = rs.probe
        self.scene = rs.scene
        self.lines = [r.line for r in rs.scene.reflectors]
        n = len(self.lines)
        if sc.target_px.shape[0] != n:
            raise ValueError(f"task.target_px: {sc.target_px.shape[0]} targets for {n} lines of '{sc.render}'")
        self.renderer = Renderer(self.probe, self.scene) if features == "images" else None
        self.wMn = sc.start * sc.nMs_true.inverse()  # the robot's (exactly measured) end-effector pose
        self.robot = None
        if robot == "ur5":  # the end-effector screw goes through the arm: joint velocities, limits
            self.robot = Robot(wMb=sc.robot_base, integration_hz=sc.robot_integration_hz)
            self.robot.q = self.robot.inverse_kinematics(self.wMn, np.array(sc.robot_q0))
            self.wMn = self.robot.placement()
        self.wMf = self.wMn * sc.nMs_assumed  # F_f = F_s(t=0), as the controller knows it
        self.rls = [LineRLS(sc.theta0, sc.f0) for _ in self.lines]
        self.tracker = None
        self.grain = None
        self._expected_motion_px = None  # image motion the last command should cause (tracker input)
        self._coasting = [0] * len(self.lines)
        self._pair_model = None  # last frame's (RLS counts, estimated pose, model crossings, echo shapes)
        self.pair_tracker = PairTracker(DETECTOR.grey_per_neper)
        self._detections = []
        self._rng = np.random.default_rng(sc.noise_seed)
        self.k = 0
        self.merge_model = merge_model

    def _truth_px(self, wMs: pin.SE3) -> np.ndarray:
        out = []
        for ln in self.lines:
            cr = intersect_line_plane(ln, wMs)
            out.append(pixel_from_metric(cr.p_s[:2], self.probe.center_px, self.probe.pixel_size_m)
                       if cr.valid else (np.nan, np.nan))
        return np.array(out, dtype=np.float64)

    def _measure(self, wMs: pin.SE3):
        """Feature positions (px), truth (px), track states, frame, reason to stop (or None)."""
        truth = self._truth_px(wMs)
        if self.features == "ideal":
            if self.sc.feature_noise_px > 0:
                truth_seen = truth + self._rng.normal(0.0, self.sc.feature_noise_px, truth.shape)
            else:
                truth_seen = truth
            vis = self.probe.in_field_of_view(*metric_from_pixel(truth, self.probe.center_px, self.probe.pixel_size_m).T)
            bad = [i for i, ok in enumerate(np.atleast_1d(vis)) if not ok or not np.all(np.isfinite(truth[i]))]
            reason = f"line {bad[0] + 1} does not cross the image" if bad else None
            return truth_seen, truth, ["ideal"] * len(truth), None, reason
        frame = self.renderer.render(wMs, self.k)
        truth = np.array([[t.echo_x_px, t.echo_y_px] for t in frame.truth])
        if self.tracker is None:  # seeded from the first frame (the user's click on each crossing)
            self.tracker = Tracker(TrackerConfig(len(self.lines)), seeds=truth)
            self.grain = estimate_grain_px(frame.image)
        predicted = self._model_prediction_px(self.wMn * self.sc.nMs_assumed) if self.merge_model else None
        dets = detect_blobs(frame.image, DETECTOR, self.grain, self.tracker.search_regions())
        self._detections = [(d.x, d.y) for d in dets]
        est = self.tracker.update(dets, self._expected_motion_px, predicted)
        s = np.array([[e.x, e.y] for e in est])
        states = [e.state for e in est]
        if self.merge_model and len(est) == 2:
            pair = self._track_pair(frame.image, s, states, predicted)
            if pair is not None:
                s, states = pair.xy, pair.states
        reason = hold_reason(states, self._coasting, COAST_FRAMES, merged_ok=True)
        return s, truth, states, frame, reason

    def _track_pair(self, image: np.ndarray, s_px: np.ndarray, states: list, model_px: np.ndarray):
        """The two crossings near their join, tracked as a pair (:mod:`usvs.pipeline.vision.pair_tracker`)
        from where the tracker had them apart; the model's motion and echo shapes come from the
        estimated lines at this frame's (``model_px``: their crossings, px) and the last frame's
        estimated pose.  Returns the pair's state (and sets the tracker's points to it), or None
        where the tracker's points stand."""
        if any(r.n < MODEL_AFTER for r in self.rls):
            return None
        pt = self.pair_tracker
        wMs_hat = self.wMn * self.sc.nMs_assumed
        lines = tuple(r.n for r in self.rls)  # the estimates change only when the RLS is fed
        prev, now = self._pair_model, None
        if pt.active or float(np.hypot(*(s_px[0] - s_px[1]))) < pt.cfg.enter_px:
            at = pt.xy if pt.active else s_px
            now = (lines, wMs_hat, model_px, self._echo_shapes_px(wMs_hat, at))
        self._pair_model = now
        if now is None:
            return None
        if not pt.active:
            if states == ["confirmed", "confirmed"]:
                pt.start(s_px, now[3])
            return None
        if prev is None or prev[0] != lines:  # the same lines at the last pose
            pose = prev[1] if prev is not None else wMs_hat
            prev = (lines, pose, self._model_prediction_px(pose), self._echo_shapes_px(pose, pt.xy))
        motion = now[2] - prev[2]
        got = pt.step(image, np.where(np.isfinite(motion), motion, 0.0), [a - b for a, b in zip(now[3], prev[3])])
        if got is not None:
            self.tracker.resolve(got.xy)
        return got

    def _echo_shapes_px(self, wMs_hat: pin.SE3, xy_px: np.ndarray) -> list:
        """Each estimated line's echo shape (px^2) at ``xy_px`` (its point, px) seen from the
        estimated pose ``wMs_hat`` (:func:`~usvs.pipeline.vision.pairfit.echo_covariance_px`: the probe's PSF,
        along the beam there for a convex probe, and elevation beam; the assumed pixel size)."""
        sRf = wMs_hat.rotation.T @ self.wMf.rotation
        p = self.probe
        out = []
        for r, xy in zip(self.rls, np.asarray(xy_px, dtype=np.float64).reshape(-1, 2)):
            lateral, angle = p.lateral_fwhm_m, 0.0
            if p.geometry != "linear":  # the beam through the point, and the lateral width at its range
                x, y = metric_from_pixel(xy, p.center_px, self.sc.pixel_assumed_m)
                angle = float(np.arctan2(x, y - p.apex_y_m))
                lateral = p.angular_fwhm_rad * float(np.hypot(x, y - p.apex_y_m))
            out.append(echo_covariance_px(sRf @ r.direction_f(), lateral / FWHM_PER_SIGMA, p.axial_fwhm_m / FWHM_PER_SIGMA,
                                          p.sigma_elevation_m, self.sc.pixel_assumed_m, angle))
        return out

    def _model_prediction_px(self, wMs_hat: pin.SE3):
        """Where each estimated line (RLS, once fed ``MODEL_AFTER`` points) cuts the estimated image
        plane, in pixels with the assumed pixel size; NaN where unknown."""
        out = np.full((len(self.lines), 2), np.nan)
        sMf = wMs_hat.inverse() * self.wMf
        for i, rls in enumerate(self.rls):
            if rls.n < MODEL_AFTER:
                continue
            a, b, c, d = rls.theta
            m = sMf.act(np.array([c, d, 0.0]))
            u = sMf.rotation @ np.array([a, b, 1.0])
            if abs(u[2]) < 1e-6 * np.linalg.norm(u):
                continue
            p = m - m[2] / u[2] * u
            out[i] = pixel_from_metric(p[:2], self.probe.center_px, self.sc.pixel_assumed_m)
        return out

    def step(self, commanded: np.ndarray | None = None) -> StepRecord:
        """One iteration.  ``commanded``: a probe screw ``[v; w]`` (6, m/s and rad/s, in ``F_s`` as
        the controller knows it) applied instead of the control law (a scripted motion, such as
        the calibration's sweep); the frame is measured and the lines estimated as usual."""
        sc, k = self.sc, self.k
        wMs = self.wMn * sc.nMs_true  # 1. the world
        s_px, true_px, states, frame, stopped = self._measure(wMs)
        if commanded is not None and all(np.all(np.isfinite(p)) for p in s_px):
            stopped = None  # a scripted motion does not depend on the features: it goes on (states tell)
        wMs_hat = self.wMn * sc.nMs_assumed  # 2. what the controller believes
        center = self.probe.center_px
        n = len(self.lines)
        u_s_hat = np.zeros((n, 3))
        u0_hat = np.zeros((n, 3))
        err_px = s_px - sc.target_px
        v = np.zeros(6)
        rank, secondary = 0, False
        if stopped is None:
            p_m = metric_from_pixel(s_px, center, sc.pixel_assumed_m)
            fMs = self.wMf.inverse() * wMs_hat
            for i in range(n):
                if states[i] in ("confirmed", "ideal"):  # measured points only: no prediction, no shared blob
                    self.rls[i].update(fMs.act(np.array([p_m[i, 0], p_m[i, 1], 0.0])))
                u_f = self.rls[i].direction_f()
                u0_hat[i] = self.wMf.rotation @ u_f
                u_s_hat[i] = wMs_hat.rotation.T @ u0_hat[i]  # eq. (33)
            e1 = (p_m - metric_from_pixel(sc.target_px, center, sc.pixel_assumed_m)).ravel()
            joined = n == 2 and np.linalg.norm(s_px[0] - s_px[1]) < sc.join_below_px
            secondary = np.linalg.norm(err_px) < sc.secondary_below_px
            tu = theta_u(sc.reference(k).T @ wMs_hat.rotation) if secondary else None
            try:
                L = stacked_interaction(p_m, u_s_hat)
            except ValueError as exc:
                stopped = f"estimated line direction unusable ({exc}): holding still"
            else:
                gain = sc.gain
                if self.features == "images" and sc.soft_start_steps > 0:
                    # soft start: the line directions (RLS) settle before the image moves fast
                    gain *= min(1.0, (k + 1) / sc.soft_start_steps)
                if commanded is None:
                    res = redundancy_law(L, e1, gain, tu, rank=3 if joined else None)
                    v, rank = res.v, res.rank
                else:
                    v = np.asarray(commanded, dtype=np.float64).reshape(6)
                # image motion this command should cause by the next frame: L v dt (eq. 14), in px
                self._expected_motion_px = (L @ v).reshape(n, 2) * sc.period_s / np.asarray(sc.pixel_assumed_m)
        if stopped is not None:
            self._expected_motion_px = np.zeros((n, 2))
        v_n = ee_screw_from_probe_screw(v, sc.nMs_assumed)  # 4. the robot moves
        if self.robot is None:
            self.wMn = self.wMn * pin.exp6(pin.Motion(v_n * sc.period_s))
        else:
            rs = self.robot.step(v_n, sc.period_s)
            if rs.stopped and stopped is None:
                stopped = f"robot: {rs.stopped}; holding still"
            self.wMn = self.robot.placement()
        self.k += 1
        tu_seen = np.degrees(np.linalg.norm(theta_u(sc.reference(k).T @ wMs_hat.rotation)))
        tu_true = np.degrees(np.linalg.norm(theta_u(sc.reference(k).T @ wMs.rotation)))
        joints = None
        if self.robot is not None:
            joints = np.array([(self.robot.wMb * self.robot.data.oMi[j]).translation
                               for j in range(self.robot.model.njoints)] + [self.wMn.translation])
        return StepRecord(k, s_px, true_px, float(np.linalg.norm(err_px)), float(tu_seen), float(tu_true), v, u0_hat,
                          u_s_hat, rank, bool(secondary), states, stopped, frame, wMs, list(self._detections), joints)


@dataclass
class ServoResult:
    records: list = field(default_factory=list)
    seconds: float = 0.0


def run_probe_servo(sc: ProbeServoScenario, features: str = "images", steps: int | None = None, recorder=None,
                    progress=None, keep_frames: bool = False, robot: str = "none") -> tuple[dict, list]:
    """Run the loop; returns (summary dict, step records)."""
    loop = ProbeServo(sc, features, robot)
    n_steps = int(steps or sc.steps)
    recs = []
    busy = 0.0
    for _ in range(n_steps):
        t0 = time.perf_counter()
        rec = loop.step()
        busy += time.perf_counter() - t0
        if recorder is not None:
            recorder.log_servo_step(rec, sc, loop)
        if not keep_frames:
            rec.frame = None
        recs.append(rec)
        if progress is not None:
            progress.update(1)
    return _summary(recs, loop, busy), recs


def _summary(recs, loop: ProbeServo, busy: float) -> dict:
    sc = loop.sc
    last = recs[-1]
    final_px = float(np.max(np.abs(last.s_px - sc.target_px))) if np.all(np.isfinite(last.s_px)) else float("inf")
    # the simulator knows where the crossings really are: a loop that reaches its target on
    # tracked points that are not the crossings has not converged
    final_true_px = float(np.max(np.abs(last.true_px - sc.target_px))) if np.all(np.isfinite(last.true_px)) else float("inf")
    to5 = next((r.k for r in recs if r.error_px < 5.0), None)
    u_true = np.array([ln.direction for ln in loop.lines])

    def dir_err(k):
        if k >= len(recs) or not np.any(recs[k].u0_hat):
            return None
        return [float(np.degrees(np.arccos(np.clip(abs(a @ b), -1.0, 1.0)))) for a, b in zip(recs[k].u0_hat, u_true)]

    lost = sum(1 for r in recs if r.stopped)
    switches = count_id_switches((r.s_px, r.true_px, r.states) for r in recs)
    stops = [r.stopped for r in recs if r.stopped]
    pt = loop.pair_tracker
    return {
        "scenario": sc.name, "features": loop.features, "robot": "ur5" if loop.robot else "none",
        "robot_integration_hz": sc.robot_integration_hz if loop.robot else None,
        "render_seed": loop.scene.medium.seed if loop.features == "images" else None, "steps": len(recs),
        "converged": bool(final_px <= 1.5 and final_true_px <= 1.5 and last.theta_u_deg <= 0.5 and not last.stopped),
        "final_error_px": final_px, "final_true_error_px": final_true_px, "iterations_to_5px": to5, "theta_u_final_deg": last.theta_u_deg,
        "theta_u_true_final_deg": last.theta_u_true_deg,
        "line_direction_error_deg": {"after_2": dir_err(1), "after_10": dir_err(9)},
        "loop_hz": len(recs) / busy if busy > 0 else None, "lost_frames": lost, "id_switches": switches,
        "stopped_reason": stops[-1] if stops else None, "stopped_steps": len(stops),
        # frames the pair near the join was measured by the two-template fit (tried, taken)
        "pair_fits": {"tried": pt.fits, "taken": pt.fits_taken},
    }
