"""Instrument guidance through a trocar (Vitrani et al. 2007): measure -> features -> law -> UR5.

:class:`InstrumentServo` is the controller; one :meth:`InstrumentServo.step` takes one measurement
of the two jaw/plane crossings ``M_i`` (points of the image plane in ``F_P``, m: exact, or the two
jaw echoes tracked in a B-mode frame) and returns an :class:`InstrumentStep`:

1. the instrument frame ``F_I`` of the UR5 (a tool frame on ``tool0``: the jaws' apex ``I`` at
   ``tool_length_m`` along the flange's z axis) by forward kinematics, in the probe frame of this
   frame (the probe, and the trocar fixed in its frame, may move with a physiological motion);
   the crossings give ``s1`` or ``s2`` (eq. 2);
2. ``u = -lambda J_i(pi,0)^-1 R_i(theta)^T (s - s_d)`` (eq. 9) from the measured ``delta`` and the
   depth ``d`` the robot model and the recorded trocar give; with gain adaptation, ``u`` is blended
   with the ``delta``-only command (eqs. 13-16);
3. the fulcrum correction ``u_T = lambda_T eps_T`` (eq. 19, closed loop) or ``0`` (open loop);
4. the instrument twist at ``T`` (eqs. 17-18) is moved to the instrument frame (``pin.SE3.act``) and
   the UR5 follows it by damped least squares on that frame's Jacobian (Fig. 6); joint limits and
   singularities stop it with a reason (``usvs.control.robot``).

The loop holds still, saying why, from then on when the two blobs merge (``delta`` below
``merge_below_mm``), a jaw leaves the plane or the robot stops; and while a tracked jaw is lost
(until it is tracked again).  :class:`InstrumentLoop` closes the loop in simulation
(:mod:`usvs.pipeline.servo.instrument_sensing`: the world renders the frame, a sensor measures it).
"""
from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pinocchio as pin

from usvs.control import Robot
from usvs.control.safety import saturate_twist
from usvs.control.instrument import (InstrumentPose, control_law, crossings, feature_error, features, fulcrum_error,
                                     gain_adaptation, image_angle, jacobian_simplified, rotation_R, trocar_twist)
from usvs.pipeline.servo.instrument_scenario import (INSTRUMENT_SCENARIO_DIR, InstrumentScenario,
                                                     load_instrument_scenario, targets_from)
from usvs.pipeline.servo.instrument_sensing import IdealJawSensor, InstrumentWorld, JawImageSensor
from usvs.pipeline.servo.timing import TimedLoop, timed_summary
from usvs.pipeline.servo.loop import (COAST_FRAMES, ClosedLoop, Measurement, Prediction,
                                      hold_reason, robot_hold, robot_points_w)

__all__ = ["InstrumentScenario", "load_instrument_scenario", "InstrumentServo", "InstrumentStep", "InstrumentLoop",
           "run_instrument_servo", "instrument_runner", "INSTRUMENT_SCENARIO_DIR"]


@dataclass
class InstrumentStep:
    """One instrument-servo iteration, as the sinks (Rerun, plots, JSON) read it.

    Attributes
    ----------
    k, t_s : int, float
        Iteration and the frame's time since the start (s).
    s, s_d, error : ndarray (4,)
        Features, target and ``s - s_d`` (m, rad; ``s1``: x_M1, x_M2, y_M1, y_M2; ``s2``: x_Mbar,
        delta, y_Mbar, theta), of the set ``features``.
    M, M_true : ndarray (2, 3) or None
        Measured and true crossings in ``F_P`` (m).
    delta, rho, fulcrum_error_m : float
        ``|M1 M2|`` (m), the gain adaptation's blend (eq. 16), ``|eps_T|`` (m).
    u, u_T : ndarray (4,), (2,)
        The command ``(w_y, d_dot, w_x, w_z)`` (rad/s, m/s) and the fulcrum correction (m/s).
    stopped, lost : str or None, bool
        Why the loop held still; whether this frame's tracked jaws could not be servoed on.
    wMi, wMp : pinocchio.SE3
        The instrument and the probe in ``F_0``.
    s_px, true_px, target_px : ndarray (2, 2) or None
        Tracked, true and target jaw echoes (px; image features).
    states, frame, q, joints_w, target_s1, prediction
        The jaws' states, the image, the robot's joint angles (rad) and joint origins in ``F_0``
        (m), the target as ``s1``, the prediction the image was tracked with.
    twist, saturated : ndarray (6,), bool
        The tool twist sent at the jaws' apex (``F_I``, ``[v; w]`` m/s, rad/s) after the safety layer
        (the scenario's ``[safety]``), and whether that layer changed it (``u``, ``u_T``: as sent).
    """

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
    features: str = "s2"  # the feature set of s, s_d and error
    t_s: float = 0.0  # time of the frame since the start (s)
    q: np.ndarray | None = None  # the robot's joint angles after the step (rad)
    target_px: np.ndarray | None = None  # (2, 2) the target points in px (image features)
    prediction: Prediction | None = None  # what the image was tracked with
    twist: np.ndarray | None = None  # the tool twist sent at the jaws' apex (F_I, [v; w]), after the safety layer
    saturated: bool = False  # the safety layer changed the command


class InstrumentServo:
    """The instrument-guidance controller of one scenario, with its UR5.

    Parameters
    ----------
    sc : InstrumentScenario
    features_set, gain_adaptation, fulcrum : optional
        Override the scenario's feature set (``s1``/``s2``), gain adaptation (bool) and fulcrum
        correction (``closed``/``open``).
    image_geometry : tuple, optional
        ``(center_px, pixel_size_m)`` of the images the jaws are tracked in: the prediction of the
        image motion is then given in px.

    Example
    -------
    >>> import usvs
    >>> servo = usvs.InstrumentServo(usvs.load_instrument_scenario("rotate180"))
    >>> wMi, pose = servo.instrument_pose()
    >>> M, _ = usvs.instrument_crossings(pose)
    >>> record = servo.step(usvs.Measurement(0, None, (), points_m=M))
    >>> record.stopped is None, round(float(record.u[3]), 3)  # w_z turns the image
    (True, 6.283)
    """

    def __init__(self, sc: InstrumentScenario, features_set: str | None = None, gain_adaptation: bool | None = None,
                 fulcrum: str | None = None, image_geometry: tuple | None = None):
        self.sc = replace(sc, **{k: v for k, v in (("features", features_set), ("gain_adaptation", gain_adaptation),
                                                    ("fulcrum", fulcrum)) if v is not None})
        if self.sc.features not in ("s1", "s2"):
            raise ValueError(f"features: must be s1 or s2, got {self.sc.features!r}")
        if self.sc.fulcrum not in ("closed", "open"):
            raise ValueError(f"fulcrum: must be closed or open, got {self.sc.fulcrum!r}")
        self.image_geometry = image_geometry
        # the instrument: a tool frame on the flange, its apex I tool_length_m along the flange's z axis
        self.nMi = pin.SE3(np.eye(3), np.array([0.0, 0.0, sc.tool_length_m]))
        self.robot = Robot(wMb=sc.robot_base, tool=("instrument", self.nMi), integration_hz=sc.robot_integration_hz)
        start = sc.start_pose()
        self.robot.q = self.robot.inverse_kinematics(sc.wMp * pin.SE3(start.R, start.apex), np.array(sc.robot_q0))
        self.k = 0
        self.held = None  # a latched stop (merge, robot, geometry): the loop holds still from then on
        self.coasting = [0, 0]
        self._motion_px = None
        self._twist_prev = np.zeros(6)  # the last tool twist sent (the safety layer's acceleration limit)
        self.timed = False  # True: the timed loop moves the robot (actuate), step only commands
        self.predict = True  # timed: predict the crossings to the pose the command starts from
        self.gate_needs_motion = False  # expected_px is kinematic: the timed loop's gate trusts it at once
        self._last_t = None  # the last measurement's acquisition time (s)

    def anchor_targets(self, M0: np.ndarray) -> None:
        """The image targets were clicked on the image whose crossings are ``M0`` (2, 3) in F_P:
        re-anchor them there (:func:`~usvs.pipeline.servo.instrument_scenario.targets_from`)."""
        sc = self.sc
        self.sc = replace(sc, targets=targets_from(sc.target_specs, sc.start_pose(), sc.phi, M0=M0))

    def instrument_pose(self, wMp: pin.SE3 | None = None, wMi: pin.SE3 | None = None) -> tuple[pin.SE3, InstrumentPose]:
        """The instrument (``wMi``, default the robot's now) in F_0 and in the probe frame ``wMp``
        (its shaft point nearest T as 'T')."""
        wMi = self.robot.placement() if wMi is None else wMi
        pMi = (self.sc.wMp if wMp is None else wMp).inverse() * wMi
        R, apex = pMi.rotation, pMi.translation
        d = float((apex - self.sc.trocar_p) @ R[:, 2])
        return wMi, InstrumentPose(apex - d * R[:, 2], R, d, self.sc.phi)

    def prediction(self) -> Prediction:
        """The image motion the last command should cause by the next frame (px; None before any)."""
        return Prediction(self._motion_px)

    def step(self, m: Measurement) -> InstrumentStep:
        """One iteration: the measurement of frame ``self.k`` in, the instrument moved one period.

        Parameters
        ----------
        m : Measurement
            Frame ``self.k``'s two crossings ``m.points_m`` (2, 3) in F_P (m; None when not
            measured), with, from a tracker, the jaw echoes ``m.s_px`` (2, 2) px and their states;
            ``m.probe_pose`` this frame's probe pose ``^0T_P`` (default: the scenario's).  A hold
            (``m.hold``, or a tracked jaw lost) holds this frame only; with ``m.hold_persistent``
            (a jaw left the plane), a merge of the two blobs or a robot stop, from then on.

        Returns
        -------
        InstrumentStep
            The features, errors, command ``u``, fulcrum correction and the reason the loop held
            still (or None).

        Raises
        ------
        ValueError
            A measurement of another frame, of the wrong shape or with an unknown state.
        """
        sc, k = self.sc, self.k
        m = m.checked(k, 2, self._last_t)
        self._last_t = m.t_s
        wMp = m.probe_pose if m.probe_pose is not None else sc.wMp
        wMi, pose = self.instrument_pose(wMp)
        M_meas = m.points_m
        if m.robot_pose is not None and self.predict and M_meas is not None:
            M_meas = self._predicted(M_meas, wMp, m.robot_pose, pose)
        s_d = sc.target(k)[sc.features]
        eps_T = fulcrum_error(sc.trocar_p, pose.apex, pose.R)
        tracking = hold_reason(m.states, self.coasting, COAST_FRAMES, merged_ok=False, name="jaw") if m.states else None
        why = (None if m.hold_persistent else m.hold) or tracking  # holds this frame only
        stopped = self.held or why or (m.hold if m.hold_persistent else None)
        M, s, delta = M_meas, np.full(4, np.nan), float("nan")
        if M is not None:
            s = features(M, sc.features)
            delta = float(np.hypot(*(M[1, :2] - M[0, :2])))
            if delta < sc.merge_below_m and stopped is None:
                stopped = (f"the two blobs merged (delta {delta * 1e3:.2f} mm < {sc.merge_below_m * 1e3:.2f} mm): "
                           "only one point is measured, holding still")
        err = feature_error(s, s_d, sc.features) if M is not None else np.full(4, np.nan)
        u, u_T, rho, twist, saturated = np.zeros(4), np.zeros(2), 1.0, np.zeros(6), False
        if stopped is None:
            u, u_T, rho, twist, saturated, stopped = self._command(M, err, delta, pose, eps_T, wMi, wMp)
        if stopped is not None:
            if stopped != why:
                self.held = stopped
            u, u_T, twist = np.zeros(4), np.zeros(2), np.zeros(6)
        self._twist_prev = twist
        self._motion_px = self._image_motion_px(M, delta, pose.d, u) if stopped is None else None
        self.k += 1
        return InstrumentStep(k, s, s_d, err, M, delta, u, u_T, rho, float(np.hypot(*eps_T)), stopped, wMi,
                              robot_points_w(self.robot, wMi.translation), wMp, m.s_px, m.true_px, tuple(m.states), m.frame,
                              sc.target(k)["s1"], why is not None, m.true_points_m, sc.features, k * sc.period_s,
                              self.robot.q.copy(), self._target_px(sc.target(k)["s1"]), m.prediction, twist,
                              saturated)

    def _command(self, M, err, delta, pose: InstrumentPose, eps_T, wMi: pin.SE3, wMp: pin.SE3):
        """The law (eq. 9, gain adaptation eqs. 13-16), the fulcrum correction (eq. 19), the twist at T
        (eqs. 17-18) moved to the jaws' apex and through the safety layer, and the robot's step on it:
        (u, u_T as sent, rho, the twist sent, saturated, reason to hold or None)."""
        sc = self.sc
        theta_img = image_angle(M)
        u = control_law(sc.features, err, theta_img, delta, pose.d, sc.phi, sc.gain)
        rho = 1.0
        if sc.gain_adaptation and sc.features == "s2":
            u, rho = gain_adaptation(u, err[1], delta, sc.phi, sc.gain, sc.eps0_m, sc.eps_max_m)
        u_T = sc.fulcrum_gain * eps_T if sc.fulcrum == "closed" else np.zeros(2)
        # the twist at T (F_I axes) -> the instrument frame the robot controls (F_I at the apex)
        wMt = pin.SE3(wMi.rotation, wMp.act(sc.trocar_p))
        iMt = wMi.inverse() * wMt
        try:
            out = saturate_twist(iMt.act(trocar_twist(u, u_T)).vector, sc.safety, self._twist_prev, sc.period_s)
        except ValueError as exc:
            return u, u_T, rho, np.zeros(6), False, f"safety: {exc}; holding still"
        if out.saturated:  # the command as sent: the twist at T back into (u, u_T) (eqs. 17-18 inverted)
            at_T = iMt.actInv(pin.Motion(out.twist))
            (vx, vy, dd), (wx, wy, wz) = at_T.linear, at_T.angular
            u, u_T = np.array([wy, dd, wx, wz]), np.array([vx, vy])
        if self.timed:  # the timed loop moves the robot command period by command period (actuate)
            return u, u_T, rho, out.twist, out.saturated, None
        return u, u_T, rho, out.twist, out.saturated, robot_hold(self.robot.step(out.twist, sc.period_s).stopped)

    def actuate(self, twist: np.ndarray, dt: float) -> None:
        """The timed loop's robot command: the tool twist ``twist`` (F_I at the apex, already through
        the safety layer) for ``dt`` s; a robot's refusal holds the loop from then on."""
        stopped = robot_hold(self.robot.step(np.asarray(twist, dtype=np.float64), dt).stopped)
        self.held = self.held or stopped

    def expected_px(self, s_px: np.ndarray, wMi_ref: pin.SE3, wMi_new: pin.SE3, m: Measurement | None = None):
        """Where the jaw echoes ``s_px`` (2, 2) px seen with the instrument at ``wMi_ref`` should be
        seen with it at ``wMi_new`` (the model's crossings moved; the probe pose of ``m``); ``s_px``
        without image geometry."""
        if self.image_geometry is None:
            return s_px
        center, pixel = (np.asarray(v, dtype=np.float64) for v in self.image_geometry)
        wMp = m.probe_pose if m is not None and m.probe_pose is not None else self.sc.wMp
        M = np.column_stack([(s_px - center) * pixel, np.zeros(2)])
        moved = self._predicted(M, wMp, wMi_ref, self.instrument_pose(wMp, wMi_new)[1])
        return moved[:, :2] / pixel + center

    def _predicted(self, M: np.ndarray, wMp: pin.SE3, wMi_acq: pin.SE3, pose_now: InstrumentPose) -> np.ndarray:
        """The measured crossings ``M`` (2, 3) moved to the pose the command starts from, by the model
        (a Smith predictor): ``M + M_model(now) - M_model(acquired)``; ``M`` where a model crossing
        does not exist."""
        try:
            return M + crossings(pose_now)[0] - crossings(self.instrument_pose(wMp, wMi_acq)[1])[0]
        except ValueError:
            return M

    def _image_motion_px(self, M, delta: float, depth_m: float, u: np.ndarray):
        """The image motion (2, 2) px the command ``u`` should cause by the next frame:
        ``R_1 J_1(pi,0) u dt`` (eqs. 7, 9); None without image geometry or crossings."""
        if self.image_geometry is None or M is None or not delta > 0:
            return None
        ds = rotation_R("s1", image_angle(M)) @ jacobian_simplified("s1", delta, depth_m, self.sc.phi) @ u * self.sc.period_s
        return np.array([[ds[0], ds[2]], [ds[1], ds[3]]]) / np.asarray(self.image_geometry[1])

    def _target_px(self, target_s1: np.ndarray):
        """The two target points (2, 2) px in the tracked images, None without image geometry."""
        if self.image_geometry is None:
            return None
        center, pixel = self.image_geometry
        tgt_m = np.array([[target_s1[0], target_s1[2]], [target_s1[1], target_s1[3]]])
        return tgt_m / np.asarray(pixel) + np.asarray(center)


class InstrumentLoop(ClosedLoop):
    """The instrument loop closed in simulation: world (probe motion, frame) -> sensor -> servo.

    Parameters
    ----------
    sc : InstrumentScenario
    features_set, gain_adaptation, fulcrum : optional
        Overrides of the scenario's (see :class:`InstrumentServo`).
    source : str, optional
        ``ideal`` (exact crossings) or ``images`` (rendered, tracked); default the scenario's.

    Example
    -------
    >>> import usvs
    >>> loop = usvs.InstrumentLoop(usvs.load_instrument_scenario("rotate180"))
    >>> [loop.step().k for _ in range(3)]
    [0, 1, 2]
    """

    def __init__(self, sc: InstrumentScenario, features_set: str | None = None, gain_adaptation: bool | None = None,
                 fulcrum: str | None = None, source: str | None = None):
        source = sc.source if source is None else source
        if source not in ("ideal", "images"):
            raise ValueError(f"source: must be ideal or images, got {source!r}")
        self.source = source
        self.world = InstrumentWorld(sc, images=source == "images")
        geometry = (self.world.probe.center_px, self.world.probe.pixel_size_m) if source == "images" else None
        self.servo = InstrumentServo(sc, features_set, gain_adaptation, fulcrum, image_geometry=geometry)
        self.sensor = JawImageSensor(self.world.in_plane) if source == "images" else IdealJawSensor()
        first = self.start()  # the first frame: the tracker is seeded and the image targets anchored on it
        if source == "images":
            if first.hold is None:
                self.servo.anchor_targets(first.points_m)
            self.world.render_s = 0.0  # the rendering time of the steps only, as their busy time

    def acquire(self, k: int):
        """Frame ``k`` acquired now: the probe pose, the instrument where the robot holds it, and the
        exact crossings' measurement or the rendered frame: ``(wMp, wMi, measurement or None, frame,
        truth_px)``, to be measured by :meth:`measured`."""
        wMp = self.world.probe_pose(k)
        wMi, pose = self.servo.instrument_pose(wMp)
        if self.source == "ideal":
            return wMp, wMi, self.sensor.measure(k, pose, wMp), None, None
        return wMp, wMi, None, *self.world.render(k, wMp, wMi, pose.d)

    def image_of(self, acquired):
        """The image of an acquired frame (None: exact features)."""
        return None if acquired[3] is None else acquired[3].image

    def with_image(self, acquired, image):
        """An acquired frame with its image replaced (a fault injected)."""
        return (*acquired[:3], replace(acquired[3], image=image), acquired[4])

    def truth_of(self, acquired):
        """The true jaw echoes (2, 2) px of an acquired frame (None: exact features)."""
        return acquired[4]

    def robot_pose_of(self, acquired) -> pin.SE3:
        """The instrument ``^0T_I`` when the frame was acquired (the robot's timestamped state)."""
        return acquired[1]

    def robot_pose_now(self) -> pin.SE3:
        """The instrument ``^0T_I`` now."""
        return self.servo.robot.placement()

    def measured(self, k: int, acquired) -> Measurement:
        """The measurement of an acquired frame (:meth:`acquire`): the exact crossings, or the jaws
        tracked now (the tracker's prediction now)."""
        servo = self.servo
        wMp, _, exact, frame, truth = acquired
        if exact is not None:
            return exact
        if not self.sensor.seeded:
            self.sensor.seed(frame.image, truth)  # the user's click on each jaw, once both are seen
        m = self.sensor.measure(k, frame.image, servo.prediction())
        return replace(m, frame=frame, true_px=truth, true_points_m=self.world.in_plane(truth), probe_pose=wMp)


def run_instrument_servo(sc: InstrumentScenario, features_set=None, gain_adaptation=None, fulcrum=None,
                         source: str | None = None, steps: int | None = None, recorder=None, progress=None,
                         faults=None, keep_records: bool = True):
    """Run the instrument loop in simulation (:class:`InstrumentLoop`) and summarise it.

    Parameters
    ----------
    sc : InstrumentScenario
    features_set, gain_adaptation, fulcrum, source : optional
        Overrides of the scenario's (see :class:`InstrumentLoop`).
    steps : int, optional
        Iterations (default: the scenario's).
    recorder : optional
        A sink with ``log_instrument_step(record)`` (:class:`usvs.pipeline.io.recording.Recorder`).
    progress : optional
        Anything with ``update(1)``.
    faults : FaultsTable, optional
        Faults to inject (default: the scenario's ``[faults]``); with them, or a ``[timing]`` other
        than the lock step, the loop runs in time (:class:`~usvs.pipeline.servo.timing.TimedLoop`).
    keep_records : bool
        Return every record (without its image); False: each goes to the ``recorder`` and the
        running summary (:class:`~usvs.pipeline.servo.instrument_summary.InstrumentRunStats`) as it is made and is not kept (memory flat in
        ``steps``; what ``usvs servo instrument`` does).

    Returns
    -------
    summary : dict
        What ``usvs servo instrument --json`` prints.
    records : list of InstrumentStep
        Empty with ``keep_records=False``.

    Example
    -------
    >>> import usvs
    >>> summary, records = usvs.run_instrument_servo(usvs.load_instrument_scenario("rotate180"))
    >>> summary["converged"], summary["points_merged"]
    (True, False)
    """
    loop, runner = instrument_runner(sc, features_set, gain_adaptation, fulcrum, source, faults,
                                     keep_history=keep_records)
    n_steps = int(steps or sc.steps)
    from usvs.pipeline.servo.instrument_summary import InstrumentRunStats  # it reads this module's records

    stats = InstrumentRunStats(loop.servo.sc, loop.source, n_steps)

    def sink(rec):  # the recorder and the running summary get each whole record as it is made
        if recorder:
            recorder.log_instrument_step(rec)
        stats.add(rec)

    # the kept records drop their image (~1 kB a step, not a frame)
    recs, busy = runner.run(n_steps, sink, progress, (lambda rec: replace(rec, frame=None)) if keep_records else False)
    seed = loop.world.medium.seed if loop.source == "images" else None
    return timed_summary(stats.summary(busy, seed, loop.world.render_s), runner), recs


def instrument_runner(sc: InstrumentScenario, features_set=None, gain_adaptation=None, fulcrum=None,
                      source: str | None = None, faults=None, timed: bool = False, keep_history: bool = True):
    """The instrument loop and what runs it: ``(loop, runner)``, the runner the loop itself (lock
    step) or a :class:`~usvs.pipeline.servo.timing.TimedLoop` (the scenario's ``[timing]``, or
    ``faults``, default the scenario's ``[faults]``, or ``timed``; ``keep_history``: its lists of
    command periods, see there)."""
    faults = sc.faults if faults is None else faults
    timed = timed or not sc.timing.lock_step(sc.period_s) or faults.any
    if timed:  # the servo's period is the image period
        sc = replace(sc, period_s=1.0 / sc.timing.image_hz(sc.period_s))
    loop = InstrumentLoop(sc, features_set, gain_adaptation, fulcrum, source)
    if not timed:
        return loop, loop
    pixel = loop.world.probe.pixel_size_m[0] if loop.world.probe is not None else 1e-4
    return loop, TimedLoop(loop, sc.timing, sc.safety, faults, lambda r: r.twist, pixel, keep_history=keep_history)
