"""Instrument guidance through a trocar (Vitrani et al. 2007): features -> control -> UR5 -> instrument.

One iteration (:meth:`InstrumentServo.step`):
1. the world: the instrument frame ``F_I`` of the UR5 (a tool frame added to the model on
   ``tool0``: the jaws' apex ``I`` at ``tool_length_m`` along the flange's z axis, flange axes) by
   forward kinematics, in the probe frame (the probe, and the trocar fixed in its frame, may move
   with a physiological motion); the two jaw/plane crossings ``M_i`` (``ideal``: exact; ``images``:
   the two jaw echoes tracked in the rendered B-mode frame, the tracker told the image motion the
   last command should cause, ``R_1 J_1(pi,0) u dt``) give ``s1`` or ``s2`` (eq. 2);
2. ``u = -lambda J_i(pi,0)^-1 R_i(theta)^T (s - s_d)`` (eq. 9) from the measured ``delta`` and the
   depth ``d`` the robot model and the recorded trocar give; with gain adaptation, ``u`` is blended
   with the ``delta``-only command (eqs. 13-16);
3. the fulcrum correction ``u_T = lambda_T eps_T`` (eq. 19, closed loop) or ``0`` (open loop);
4. the instrument twist at ``T`` (eqs. 17-18) is moved to the instrument frame (``pin.SE3.act``) and
   the UR5 follows it by damped least squares on that frame's Jacobian and integration of its
   joint positions (Fig. 6); joint
   limits and singularities stop it with a reason (``usvs.control.robot``).
The loop holds still, saying why, when the two blobs merge (``delta`` below ``merge_below_mm``), a
jaw leaves the plane, or the robot stops.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pinocchio as pin

from usvs.control import Robot, integration_rate, metric_from_pixel
from usvs.control.instrument import (InstrumentPose, control_law, crossings, feature_error, features, fulcrum_error,
                                gain_adaptation, jacobian_simplified, rotation_R, rotation_zxy, trocar_twist)
from usvs.render import Renderer, load_scenario, pose_from_rxyz_deg
from usvs.render.motion import Motion
from usvs.render.scene import Instrument, instrument_scene
from usvs.render.presets import take_fields

from usvs.pipeline.vision.detect import DetectorConfig, detect_blobs, estimate_grain_px
from usvs.pipeline.servo.scenarios import load_scenario_file
from usvs.pipeline.servo.loop import COAST_FRAMES, count_id_switches, hold_reason
from usvs.pipeline.vision.tracker import Tracker, TrackerConfig

__all__ = ["InstrumentScenario", "load_instrument_scenario", "InstrumentServo", "run_instrument_servo",
           "INSTRUMENT_SCENARIO_DIR"]

INSTRUMENT_SCENARIO_DIR = Path(__file__).parent / "scenarios" / "instrument"
_DETECTOR = DetectorConfig(metal_echoes=True)  # the features are the metal jaws' echoes


@dataclass(frozen=True)
class InstrumentScenario:
    name: str
    wMp: pin.SE3  # probe pose in F_0
    trocar_p: np.ndarray  # T in F_P (m)
    phi: float  # rad
    tool_length_m: float
    start_zxy: tuple  # rad
    start_depth_m: float
    targets: tuple  # ((from_step, s_d dict of feature sets -> 4-vector), ...)
    features: str
    gain: float
    period_s: float
    steps: int
    gain_adaptation: bool
    eps0_m: float
    eps_max_m: float
    fulcrum: str  # closed | open
    fulcrum_gain: float
    merge_below_m: float
    converge_m: float
    converge_rad: float
    robot_base: pin.SE3
    robot_q0: tuple

    alternate_every_steps: int = 0  # > 0: the targets take turns, each this many steps (back and forth)
    target_specs: tuple = ()  # the [[targets]] tables as written (image targets re-anchored on a tracked image)
    band_steps: int = 0  # the final band of the error is taken over these last steps (0: the last 10 %)
    render: str = "instrument"  # --source images: the render scenario (probe, medium; its world = F_P at start)
    source: str = "ideal"  # the scenario's feature source (--source overrides): ideal or images
    motion: dict = field(default_factory=dict)  # the probe's (and trocar's) physiological motion, render.Motion fields
    robot_integration_hz: float | None = None  # None: exact joint steps; a rate: Fig. 6's first-order integration
    render_seed: int | None = None  # --source images: seed of the scatterer field and noise (None: the render scenario's)

    def render_scenario(self):
        """The render scenario of ``--source images`` (``render``, its seed replaced by ``render_seed``)."""
        return load_scenario(self.render, seed=self.render_seed)

    def target(self, k: int) -> dict:
        if self.alternate_every_steps > 0:
            return self.targets[(k // self.alternate_every_steps) % len(self.targets)][1]
        cur = self.targets[0][1]
        for start, t in self.targets:
            if k >= start:
                cur = t
        return cur


def _angles(v, where) -> tuple:
    a = np.radians(np.asarray(v, dtype=np.float64))
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{where}: expected three finite angles (deg), got {v}")
    return tuple(a)


def load_instrument_scenario(name_or_path: str) -> InstrumentScenario:
    """An instrument-servo scenario: built-in name (``rotate180``, ``large-displacement``,
    ``fulcrum``, ``heartbeat``) or a TOML file."""
    return load_scenario_file(name_or_path, INSTRUMENT_SCENARIO_DIR, "instrument scenario", _build)


def _targets_from(cfg_targets, start_pose: InstrumentPose, phi, M0=None) -> tuple:
    """Each target: ``from_step`` and one of: ``rotate180 = true`` (the start image rotated by 180
    deg about (Mbar, k_P): M1 and M2 swap); ``image_shift_mm = [dx, dy]`` and/or
    ``image_rotation_deg`` (the start image moved and turned about Mbar, delta kept: a clicked
    target); an instrument configuration ``zxy_deg``, ``depth_m`` whose image is the target.  As s1
    and s2 (m, rad).  ``M0``: the start image's crossings as measured (a tracked image: the echoes,
    not the model's crossings), which the image-relative targets refer to."""
    if M0 is None:
        M0, _ = crossings(start_pose)
    out = []
    for i, t in enumerate(cfg_targets):
        take_fields(t, {"from_step", "rotate180", "zxy_deg", "depth_m", "image_shift_mm", "image_rotation_deg"},
                    f"targets[{i}]")
        if t.get("rotate180"):
            M = M0[::-1]
        elif "image_shift_mm" in t or "image_rotation_deg" in t:
            shift = np.asarray(t.get("image_shift_mm", (0.0, 0.0)), dtype=np.float64) * 1e-3
            a = np.radians(float(t.get("image_rotation_deg", 0.0)))
            mid = 0.5 * (M0[0, :2] + M0[1, :2]) + shift
            rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
            half = rot @ (0.5 * (M0[1, :2] - M0[0, :2]))
            M = np.array([[*(mid - half), 0.0], [*(mid + half), 0.0]])
        else:
            pose = InstrumentPose(start_pose.T, rotation_zxy(*_angles(t["zxy_deg"], f"targets[{i}].zxy_deg")),
                                  float(t.get("depth_m", start_pose.d)), phi)
            M, _ = crossings(pose)
        out.append((int(t.get("from_step", 0)), {fs: features(M, fs) for fs in ("s1", "s2")}))
    if not out:
        raise ValueError("targets: at least one target is needed")
    return tuple(sorted(out, key=lambda x: x[0]))


def _build(cfg: dict, path: Path) -> InstrumentScenario:
    take_fields(cfg, {"render", "probe", "instrument", "start", "targets", "task", "robot", "motion"}, "top level")
    motion = take_fields(cfg.get("motion", {}), {"kind", "cardiac_hz", "cardiac_amplitude_m", "cardiac_rotation_deg",
                                                 "respiration_hz", "respiration_amplitude_m"}, "motion")
    if motion.get("kind", "static") not in ("static", "periodic"):
        raise ValueError(f"motion.kind: must be static or periodic, got {motion.get('kind')!r}")
    pr = take_fields(cfg.get("probe", {}), {"translation_m", "rxyz_deg"}, "probe")
    ins = take_fields(cfg.get("instrument", {}), {"trocar_m", "half_opening_deg", "tool_length_m"}, "instrument")
    st = take_fields(cfg.get("start", {}), {"zxy_deg", "depth_m"}, "start")
    task = take_fields(cfg.get("task", {}), {"features", "gain", "period_s", "steps", "gain_adaptation", "eps0_mm",
                                             "eps_delta_max_mm", "fulcrum", "fulcrum_gain", "merge_below_mm",
                                             "converge_mm", "converge_rad", "alternate_every_steps", "band_steps",
                                             "source"},
                     "task")
    rob = take_fields(cfg.get("robot", {}), {"base_m", "base_rxyz_deg", "q0_rad", "integration_hz"}, "robot")
    phi = np.radians(float(ins.get("half_opening_deg", 15.0)))
    trocar = np.asarray(ins.get("trocar_m", (0.0, 0.0, 0.04)), dtype=np.float64)
    start_zxy = _angles(st.get("zxy_deg", (0.0, 180.0, 0.0)), "start.zxy_deg")
    depth = float(st.get("depth_m", 0.03))
    start_pose = InstrumentPose(trocar, rotation_zxy(*start_zxy), depth, phi)
    crossings(start_pose)  # the start must image both jaws
    fs = str(task.get("features", "s2"))
    if fs not in ("s1", "s2"):
        raise ValueError(f"task.features: must be s1 or s2, got {fs!r}")
    source = str(task.get("source", "ideal"))
    if source not in ("ideal", "images"):
        raise ValueError(f"task.source: must be ideal or images, got {source!r}")
    fulcrum = str(task.get("fulcrum", "closed"))
    if fulcrum not in ("closed", "open"):
        raise ValueError(f"task.fulcrum: must be closed or open, got {fulcrum!r}")
    vals = {k: float(task.get(k, dflt)) for k, dflt in (("gain", 1.0), ("period_s", 0.01), ("eps0_mm", 0.5),
                                                          ("eps_delta_max_mm", 1.5), ("fulcrum_gain", 1.0),
                                                          ("merge_below_mm", 1.0), ("converge_mm", 0.05),
                                                          ("converge_rad", 0.005))}
    for k, v in vals.items():
        if not v > 0:
            raise ValueError(f"task.{k}: must be > 0, got {v}")
    steps = int(task.get("steps", 1000))
    if steps < 1:
        raise ValueError(f"task.steps: must be >= 1, got {steps}")
    return InstrumentScenario(
        path.stem, pose_from_rxyz_deg(pr.get("translation_m", (0.45, 0.0, 0.1)), pr.get("rxyz_deg", (0, 0, 0))),
        trocar, phi, float(ins.get("tool_length_m", 0.2)), start_zxy, depth,
        _targets_from(cfg.get("targets", []), start_pose, phi), fs, vals["gain"], vals["period_s"], steps,
        bool(task.get("gain_adaptation", True)), vals["eps0_mm"] * 1e-3, vals["eps_delta_max_mm"] * 1e-3, fulcrum,
        vals["fulcrum_gain"], vals["merge_below_mm"] * 1e-3, vals["converge_mm"] * 1e-3, vals["converge_rad"],
        pose_from_rxyz_deg(rob.get("base_m", (0.0, 0.0, 0.0)), rob.get("base_rxyz_deg", (0, 0, 0))),
        tuple(float(v) for v in rob.get("q0_rad", (0.0, -1.57, 1.57, -1.57, -1.57, 0.0))),
        int(task.get("alternate_every_steps", 0)), tuple(dict(t) for t in cfg.get("targets", [])),
        int(task.get("band_steps", 0)),
        str(cfg.get("render", "instrument")), source, dict(motion), integration_rate(rob.get("integration_hz")))


@dataclass
class InstrumentStep:
    k: int
    s: np.ndarray  # features (m, rad)
    s_d: np.ndarray
    error: np.ndarray  # s - s_d
    M: np.ndarray | None  # (2, 3) crossings in F_P
    delta: float
    u: np.ndarray  # (4,)
    u_T: np.ndarray  # (2,)
    rho: float
    fulcrum_error_m: float
    stopped: str | None
    wMi: pin.SE3
    joints_w: np.ndarray | None = None
    wMp: pin.SE3 | None = None  # the probe pose of this frame
    s_px: np.ndarray | None = None  # (2, 2) tracked jaw echoes (images), px
    true_px: np.ndarray | None = None  # (2, 2) true jaw echoes, px
    states: tuple = ()
    frame: object = None
    target_s1: np.ndarray | None = None  # the target as s1 (the two target points), for plots
    lost: bool = False  # this frame's tracked points could not be servoed on (images)
    M_true: np.ndarray | None = None  # (2, 3) the true jaw echoes in F_P (images; NaN where not seen)


class InstrumentServo:
    """The closed loop of one instrument scenario."""

    def __init__(self, sc: InstrumentScenario, features_set: str | None = None, gain_adaptation: bool | None = None,
                 fulcrum: str | None = None, source: str | None = None):
        source = sc.source if source is None else source
        if source not in ("ideal", "images"):
            raise ValueError(f"--source: must be ideal or images, got {source!r}")
        self.source = source
        self.sc = replace(sc, **{k: v for k, v in (("features", features_set), ("gain_adaptation", gain_adaptation),
                                                    ("fulcrum", fulcrum)) if v is not None})
        if self.sc.features not in ("s1", "s2"):
            raise ValueError(f"--features: must be s1 or s2, got {self.sc.features!r}")
        if self.sc.fulcrum not in ("closed", "open"):
            raise ValueError(f"--fulcrum: must be closed or open, got {self.sc.fulcrum!r}")
        # the instrument: a tool frame on the flange, its apex I tool_length_m along the flange's z axis
        self.nMi = pin.SE3(np.eye(3), np.array([0.0, 0.0, sc.tool_length_m]))
        start = InstrumentPose(sc.trocar_p, rotation_zxy(*sc.start_zxy), sc.start_depth_m, sc.phi)
        wMi0 = sc.wMp * pin.SE3(start.R, start.apex)
        self.robot = Robot(wMb=sc.robot_base, tool=("instrument", self.nMi), integration_hz=sc.robot_integration_hz)
        self.robot.q = self.robot.inverse_kinematics(wMi0, np.array(sc.robot_q0))
        self.k = 0
        self.held = None  # a latched stop (merge, robot, geometry): the loop holds still from then on
        m = dict(sc.motion)
        self.motion = Motion(m.pop("kind", "static"), sc.wMp, frame_rate_hz=1.0 / sc.period_s, **m)
        self.coasting = [0, 0]
        self.render_s = 0.0
        self.expected_px = None
        self.renderer = self.tracker = None
        if source == "images":
            rs = sc.render_scenario()
            self.probe = rs.probe
            med = rs.scene.medium  # its world is the probe frame at the start: regions into F_0
            self.medium = replace(med, regions=tuple(replace(r, center_m=tuple(sc.wMp.act(np.asarray(r.center_m))))
                                                     for r in med.regions))
            self.instrument_spec = rs.scene.instrument
            self.renderer = Renderer(self.probe, self._scene(wMi0, sc.start_depth_m))

    def _scene(self, wMi: pin.SE3, depth_m: float):
        """The render scene with the instrument where the robot holds it (F_0), its shaft ``depth_m``
        back from the apex (to the trocar)."""
        spec = self.instrument_spec
        k = wMi.rotation[:, 2]
        d = max(float(depth_m), 1e-3)
        ins = Instrument(tuple(wMi.translation - d * k), wMi.rotation, d, np.degrees(self.sc.phi), spec.jaw_length_m,
                         spec.jaw_diameter_m, spec.shaft_diameter_m, spec.echo_db)
        return instrument_scene(ins, self.medium)

    def _measure_images(self, wMp: pin.SE3, wMi: pin.SE3, depth_m: float):
        """Render the frame, track the two jaw echoes: crossings (2, 3) in F_P (m), px, truth px,
        states, frame, a reason to hold still (or None)."""
        t0 = time.perf_counter()
        self.renderer.scene = self._scene(wMi, depth_m)
        frame = self.renderer.render(wMp, self.k)
        self.render_s += time.perf_counter() - t0  # the simulated scanner's time, not the controller's
        jaws = [t for t in frame.truth if t.name.startswith("jaw")]
        truth = np.array([[t.echo_x_px, t.echo_y_px] if t.visible else [np.nan, np.nan] for t in jaws])
        if self.tracker is None:  # seeded on the first frame: the user's click on each jaw
            if not np.all(np.isfinite(truth)):
                return None, None, truth, (), frame, "a jaw is not in the first image: nothing to seed the tracker"
            self.tracker = Tracker(TrackerConfig(2), seeds=truth)
            self.grain = estimate_grain_px(frame.image)
        dets = detect_blobs(frame.image, _DETECTOR, self.grain, self.tracker.search_regions())
        est = self.tracker.update(dets, self.expected_px)
        s_px = np.array([[e.x, e.y] for e in est])
        states = tuple(e.state for e in est)
        reason = hold_reason(states, self.coasting, COAST_FRAMES, merged_ok=False, name="jaw")
        return self._in_plane(s_px), s_px, truth, states, frame, reason

    def _in_plane(self, px: np.ndarray) -> np.ndarray:
        """(2, 3) points of the image plane in F_P (m) at pixels ``px`` (2, 2) (eq. 6)."""
        return np.column_stack([metric_from_pixel(px, self.probe.center_px, self.probe.pixel_size_m), np.zeros(2)])

    def instrument_pose(self, wMp: pin.SE3 | None = None) -> tuple[pin.SE3, InstrumentPose]:
        """The instrument in F_0 and in the probe frame (its shaft point nearest T as 'T')."""
        wMi = self.robot.placement()
        pMi = (self.sc.wMp if wMp is None else wMp).inverse() * wMi
        R, apex = pMi.rotation, pMi.translation
        k = R[:, 2]
        d = float((apex - self.sc.trocar_p) @ k)
        return wMi, InstrumentPose(apex - d * k, R, d, self.sc.phi)

    def step(self) -> InstrumentStep:
        sc, k = self.sc, self.k
        wMp = self.motion.pose(k)  # the probe (and the trocar fixed in its frame) this frame
        wMi, pose = self.instrument_pose(wMp)
        s_d = sc.target(k)[sc.features]
        eps_T = fulcrum_error(sc.trocar_p, pose.apex, pose.R)
        u, u_T, rho = np.zeros(4), np.zeros(2), 1.0
        stopped, M, delta = self.held, None, float("nan")
        s = np.full(4, np.nan)
        s_px = truth = frame = None
        states = ()
        lost = False
        why = None  # a tracking loss: holds this frame only, the loop goes on once the jaws are tracked again
        if self.source == "images":
            M, s_px, truth, states, frame, why = self._measure_images(wMp, wMi, pose.d)
            lost = why is not None
            stopped = stopped or why
            if k == 0 and M is not None:  # the targets were clicked on this image: anchor them on its echoes
                start = InstrumentPose(sc.trocar_p, rotation_zxy(*sc.start_zxy), sc.start_depth_m, sc.phi)
                self.sc = sc = replace(sc, targets=_targets_from(sc.target_specs, start, sc.phi, M0=M))
                s_d = sc.target(k)[sc.features]
        else:
            try:
                M, _ = crossings(pose)
            except ValueError as exc:
                stopped = stopped or f"{exc}: holding still"
        if M is not None:
            s = features(M, sc.features)
            delta = float(np.hypot(*(M[1, :2] - M[0, :2])))
            if delta < sc.merge_below_m and stopped is None:
                stopped = (f"the two blobs merged (delta {delta * 1e3:.2f} mm < {sc.merge_below_m * 1e3:.2f} mm): "
                           "only one point is measured, holding still")
        err = feature_error(s, s_d, sc.features) if M is not None else np.full(4, np.nan)
        if stopped is None:
            theta_img = float(np.arctan2(*(M[1, :2] - M[0, :2])[::-1]))
            u = control_law(sc.features, err, theta_img, delta, pose.d, sc.phi, sc.gain)
            if sc.gain_adaptation and sc.features == "s2":
                u, rho = gain_adaptation(u, err[1], delta, sc.phi, sc.gain, sc.eps0_m, sc.eps_max_m)
            if sc.fulcrum == "closed":
                u_T = sc.fulcrum_gain * eps_T
            # the twist at T (F_I axes) -> the instrument frame the robot controls (F_I at the apex)
            wMt = pin.SE3(wMi.rotation, wMp.act(sc.trocar_p))
            twist_n = (wMi.inverse() * wMt).act(trocar_twist(u, u_T)).vector
            rs = self.robot.step(twist_n, sc.period_s)
            if rs.stopped:
                stopped = f"robot: {rs.stopped}; holding still"
        if stopped is not None:
            if stopped != why:
                self.held = stopped
            u, u_T = np.zeros(4), np.zeros(2)
        if self.source == "images":  # the image motion this command should cause: R_1 J_1(pi,0) u dt, px
            self.expected_px = None
            if M is not None and stopped is None and delta > 0:
                th = float(np.arctan2(*(M[1, :2] - M[0, :2])[::-1]))
                ds = rotation_R("s1", th) @ jacobian_simplified("s1", delta, pose.d, sc.phi) @ u * sc.period_s
                self.expected_px = np.array([[ds[0], ds[2]], [ds[1], ds[3]]]) / np.asarray(self.probe.pixel_size_m)
        self.k += 1
        joints = np.array([(self.robot.wMb * self.robot.data.oMi[j]).translation
                           for j in range(self.robot.model.njoints)] + [wMi.translation])
        return InstrumentStep(k, s, s_d, err, M, delta, u, u_T, rho, float(np.hypot(*eps_T)), stopped, wMi, joints,
                              wMp, s_px, truth, states, frame, sc.target(k)["s1"], lost,
                              None if truth is None else self._in_plane(truth))


def run_instrument_servo(sc: InstrumentScenario, features_set=None, gain_adaptation=None, fulcrum=None,
                         source: str | None = None, steps: int | None = None, recorder=None, progress=None):
    """Run the loop; returns (summary dict, step records)."""
    loop = InstrumentServo(sc, features_set, gain_adaptation, fulcrum, source)
    recs, busy = [], 0.0
    for _ in range(int(steps or sc.steps)):
        t0 = time.perf_counter()
        rec = loop.step()
        busy += time.perf_counter() - t0
        if recorder is not None:
            recorder.log_instrument_step(rec, loop)
        recs.append(rec)
        if progress is not None:
            progress.update(1)
    return _summary(recs, loop, busy, loop.source), recs


def _true_features(r: InstrumentStep, fs: str) -> np.ndarray | None:
    """The features of a step's true jaw echoes, or None when a jaw is not seen."""
    if r.M_true is None or not np.all(np.isfinite(r.M_true)):
        return None
    return features(r.M_true, fs)


def _summary(recs, loop: InstrumentServo, busy: float, source: str) -> dict:
    """Results of a run.  Converged: not held still at the end, and over the final band (the last
    ``band_steps``) the 95th percentile of the error stays within ``converge_mm`` / ``converge_rad``.
    On tracked images the loop can hold its measured error no closer than the tracker's own jitter,
    so the criterion there is ``converge + jitter``: jitter the 95th percentile, over the same
    steps, of the tracked-minus-true feature difference with its mean (the steady localisation
    bias) removed.  The band on the true echoes (``band_true``) and that bias are reported too."""
    sc = loop.sc
    fs = sc.features
    ang = 3 if fs == "s2" else None
    lin_idx = [i for i in range(4) if i != ang]

    def norms(e):
        lin = float(np.linalg.norm(e[lin_idx]) * 1e3) if np.all(np.isfinite(e[lin_idx])) else float("inf")
        rad = float(abs(e[ang])) if ang is not None and np.isfinite(e[ang]) else 0.0
        return lin, rad

    def p95(pairs):  # inf when some step has no error (a jaw not seen, the loop held from the start)
        def one(v):
            return float(np.percentile(v, 95)) if np.all(np.isfinite(v)) else float("inf")
        return {"mm": one([t[0] for t in pairs]), "rad": one([t[1] for t in pairs])}

    final_mm, final_rad = norms(recs[-1].error)
    n_band = sc.band_steps if sc.band_steps > 0 else max(len(recs) // 10, 1)
    tail = recs[-n_band:]  # the band it stays in at the end
    band = p95([norms(r.error) for r in tail]) | {"over_last_steps": len(tail)}
    allow_mm, allow_rad = sc.converge_m * 1e3, sc.converge_rad
    tracking = band_true = None
    if source == "images":
        pairs = [(r, _true_features(r, fs)) for r in tail if np.all(np.isfinite(r.s))]
        pairs = [(r, st) for r, st in pairs if st is not None]
        if pairs:
            diff = np.array([feature_error(r.s, st, fs) for r, st in pairs])  # tracked - true
            bias = diff.mean(axis=0)
            if ang is not None:  # the mean of a wrapped angle difference: about its circular mean
                bias[ang] = float(np.arctan2(np.sin(diff[:, ang]).mean(), np.cos(diff[:, ang]).mean()))
            jitter = p95([norms(feature_error(d, bias, fs)) for d in diff])
            bias_mm, bias_rad = norms(bias)
            tracking = {"jitter_mm": jitter["mm"], "jitter_rad": jitter["rad"], "bias_mm": bias_mm,
                        "bias_rad": bias_rad, "over_steps": len(pairs)}
            band_true = p95([norms(feature_error(st, r.s_d, fs)) for r, st in pairs])
            allow_mm, allow_rad = allow_mm + jitter["mm"], allow_rad + jitter["rad"]
    deltas = [r.delta for r in recs if np.isfinite(r.delta)]
    stops = [r.stopped for r in recs if r.stopped]
    lost = sum(1 for r in recs if r.lost)
    return {
        "scenario": sc.name, "features": sc.features, "source": source, "gain_adaptation": sc.gain_adaptation,
        "fulcrum": sc.fulcrum, "robot_integration_hz": sc.robot_integration_hz,
        "render_seed": loop.medium.seed if source == "images" else None, "steps": len(recs),
        "converged": bool(recs[-1].stopped is None and band["mm"] <= allow_mm and band["rad"] <= allow_rad),
        "final_error": {"mm": final_mm, "rad": final_rad},
        "band": band, "band_allowed": {"mm": allow_mm, "rad": allow_rad},
        "band_true": band_true, "tracking": tracking,
        "min_delta_mm": float(min(deltas) * 1e3) if deltas else None,
        "delta_start_mm": float(deltas[0] * 1e3) if deltas else None,
        "points_merged": bool(deltas and min(deltas) < sc.merge_below_m) or any("merged" in s for s in stops),
        "fulcrum_error_max_mm": float(max(r.fulcrum_error_m for r in recs) * 1e3),
        "loop_hz": len(recs) / busy if busy > 0 else None,
        # without the simulated scanner's rendering: tracking, control and the robot, what a real loop runs
        "controller_hz": len(recs) / (busy - loop.render_s) if busy - loop.render_s > 0 else None,
        "lost_frames": lost, "id_switches": count_id_switches((r.s_px, r.true_px, r.states) for r in recs),
        "stopped_reason": stops[0] if stops else None, "stopped_steps": len(stops),
    }
