"""Probe guidance by visual servoing (Krupa & Chaumette 2006): measure -> features -> law -> robot.

:class:`ProbeServo` is the controller; one :meth:`ProbeServo.step` takes one measurement of the two
string crossings (pixels, from any source: :mod:`usvs.pipeline.servo.probe_sensing` in simulation,
a lab's own tracker on its scanner) and returns a :class:`StepRecord`:

1. pixels -> metres with the *assumed* pixel size (eq. 6); the estimated probe pose
   ``^0T_n ^nT_s`` (assumed calibration) places the measured points in ``F_f = F_s(t=0)`` for the
   RLS estimate of each line direction (eqs. 25-33), expressed back in ``F_s`` (eq. 33);
2. ``L_s`` from the measured points and estimated directions (eq. 17), rank 3 once the points join;
   the redundancy law with the theta-u secondary task once the visual error is below
   ``secondary_below_px`` (eqs. 19-24);
3. the probe screw -> end-effector screw with the assumed ``^nT_s`` (eq. 21); the end effector moves
   by integrating it over SE3 for one period (``pin.exp6``), as in the paper's simulator, or, with a
   robot, through the UR5's joint velocities (damped least squares, limits; ``usvs.control.robot``).

A measurement that may not be servoed on (a point lost, or unmeasured for more than
``COAST_FRAMES`` frames, or coasting on a line not estimated yet; a line not crossing the image)
gives a zero screw and the reason in the record.  :meth:`ProbeServo.prediction` says what an image
should show (the image motion since the last tracked image, the estimated lines), for the tracker,
at the pose the image was acquired at (under a latency the probe has moved on since).
:class:`ProbeLoop` closes the loop in simulation:
the world renders the frame at the true pose, a sensor measures it, the servo steps.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import pinocchio as pin

from usvs.control import (LineRLS, Robot, ee_screw_from_probe_screw, metric_from_pixel, pixel_from_metric,
                          redundancy_law,
                          stacked_interaction, theta_u)
from usvs.control.safety import saturate_twist
from usvs.pipeline.servo.loop import (COAST_FRAMES, ClosedLoop, Measurement, Prediction,
                                      hold_reason, robot_hold, robot_points_w)
from usvs.pipeline.servo.probe_scenario import SCENARIO_DIR, ProbeServoScenario, load_probe_scenario
from usvs.pipeline.servo.probe_sensing import MODEL_AFTER, IdealSensor, ImageSensor, LineModel, ProbeWorld
from usvs.pipeline.servo.timing import TimedLoop, timed_summary

__all__ = ["ProbeServoScenario", "load_probe_scenario", "ProbeServo", "ProbeLoop", "StepRecord", "SCENARIO_DIR",
           "run_probe_servo", "probe_runner", "MODEL_AFTER"]

#: final error (px, on the tracked and on the true crossings) and theta-u (deg) of a converged run
CONVERGED_PX = 1.5
CONVERGED_THETA_U_DEG = 0.5
#: states whose point is fed to its line's estimate: measured alone (no prediction, no shared blob, no pair fit)
LINE_FEED_STATES = ("confirmed", "ideal")
#: the summary's "iterations to" threshold (px)
REACHED_PX = 5.0
#: two acquisition poses are distinct (for the line estimates) when ``|log6(T_a^-1 T_b)|`` exceeds this (m, rad)
DISTINCT_POSE = 1e-9
#: why a timed step holds the visual law while the lines are known from one pose only (eqs. 25-33)
WAITING_FOR_LINES = ("line directions known from one probe pose only: waiting for an image acquired "
                     "after the probe moved")


@dataclass
class StepRecord:
    """One probe-servo iteration, as the sinks (Rerun, plots, calibration, JSON) read it.

    Attributes
    ----------
    k, t_s : int, float
        Iteration and the frame's time since the start (s).
    s_px, true_px, target_px : ndarray (n, 2)
        Measured, true (NaN where unknown) and target crossings (px, column and row).
    error_px : float
        ``|s - s*|`` (px).
    theta_u_deg, theta_u_true_deg : float
        The orientation error to the reference as the controller sees it (estimated pose) and
        truly (NaN where the true pose is unknown), deg.
    v : ndarray (6,)
        The probe screw ``[v; w]`` in ``F_s`` (m/s, rad/s).
    u0_hat, u_s_hat : ndarray (n, 3)
        The estimated line directions in ``F_0`` and ``F_s`` (unit; zero while held).
    rank, secondary : int, bool
        The rank of ``L_s`` used; whether the theta-u task was on.
    states, stopped : list of str, str or None
        The points' states; why the servo held still (None: it moved).
    wMn, wMn_next, wMs, wMs_hat : pinocchio.SE3
        The end-effector pose the frame was taken at and the one commanded, the true probe pose
        (None on real data) and the estimated one (``F_0``).
    line_counts : tuple of int
        Points each line estimate has been fed after this step.
    frame, detections, joints_w, prediction
        The image (images mode), raw detections (px), the robot's joint origins in ``F_0`` (m),
        the prediction the image was tracked with.
    v_requested, saturated : ndarray (6,), bool
        The law's screw before the safety layer (``usvs.control.safety``, the scenario's
        ``[safety]``), and whether that layer changed it (``v`` is what was sent).
    """

    k: int
    s_px: np.ndarray  # (n, 2) measured
    true_px: np.ndarray  # (n, 2) truth (echo centres); NaN where unknown
    error_px: float  # norm of s - s* (px)
    theta_u_deg: float  # orientation error as the controller sees it (estimated pose), deg
    theta_u_true_deg: float  # true orientation error (differs by the calibration error), deg; NaN unknown
    v: np.ndarray  # probe screw (6)
    u0_hat: np.ndarray  # (n, 3) estimated world directions
    u_s_hat: np.ndarray  # (n, 3) estimated probe-frame directions
    rank: int
    secondary: bool
    states: list
    stopped: str | None
    frame: object = None  # the image (images mode)
    wMs: pin.SE3 | None = None  # the true probe pose ^0T_s (simulation; None on real data)
    detections: list = field(default_factory=list)  # raw detections of the frame (px)
    joints_w: np.ndarray | None = None  # robot joint origins in F_0 (robot runs), (nj + 1, 3)
    target_px: np.ndarray | None = None  # (n, 2) the image targets of this step
    t_s: float = 0.0  # time of the frame since the start (s)
    wMn: pin.SE3 | None = None
    wMn_next: pin.SE3 | None = None
    line_counts: tuple = ()  # points each line estimate has been fed, after this step
    prediction: Prediction | None = None  # what the image was tracked with
    wMs_hat: pin.SE3 | None = None  # the probe pose ^0T_s as the controller knows it (assumed calibration)
    v_requested: np.ndarray | None = None  # the law's screw before the safety layer (6), m/s, rad/s
    saturated: bool = False  # the safety layer changed the screw


class ProbeServo:
    """The probe-guidance controller of one scenario (features in, end-effector motion out).

    Parameters
    ----------
    sc : ProbeServoScenario
        The task (targets, gain, period, references) and the *assumed* calibration it runs with.
    probe : usvs.render.Probe
        The scanner's declared geometry (centre pixel, PSF) for the line model's echo shapes.
    n_lines : int
        Number of strings (crossings) servoed on.
    robot : str
        ``none`` (the end effector integrated exactly over SE3) or ``ur5`` (through the arm's joints).
    soft_start : bool
        Ramp the gain up over the scenario's ``soft_start_steps`` (image features: the line
        directions settle before the image moves fast).

    Example
    -------
    One step on the exact crossings of the start pose (a lab passes its tracked points instead):

    >>> import numpy as np, usvs
    >>> sc = usvs.load_probe_scenario("paper-1")
    >>> scene = usvs.load_scene(sc.render)
    >>> servo = usvs.ProbeServo(sc, scene.probe, n_lines=2)
    >>> frame = usvs.Renderer(scene.probe, scene.scene).render(sc.start, 0)
    >>> s_px = np.array([[t.x_px, t.y_px] for t in frame.truth])
    >>> record = servo.step(usvs.Measurement(0, s_px, ("confirmed", "confirmed")))
    >>> record.stopped is None, record.v.shape, round(record.error_px)
    (True, (6,), 418)
    """

    def __init__(self, sc: ProbeServoScenario, probe, n_lines: int, robot: str = "none", soft_start: bool = False):
        if robot not in ("none", "ur5"):
            raise ValueError(f"robot: must be none or ur5, got {robot!r}")
        if sc.target_px.shape[0] != n_lines:
            raise ValueError(f"task.target_px: {sc.target_px.shape[0]} targets for {n_lines} lines of '{sc.render}'")
        self.sc, self.probe, self.n, self.soft_start = sc, probe, n_lines, soft_start
        self.wMn = sc.start * sc.nMs_true.inverse()  # the robot's (exactly measured) end-effector pose
        self.robot = None
        if robot == "ur5":  # the end-effector screw goes through the arm: joint velocities, limits
            self.robot = Robot(wMb=sc.robot_base, integration_hz=sc.robot_integration_hz)
            self.robot.q = self.robot.inverse_kinematics(self.wMn, np.array(sc.robot_q0))
            self.wMn = self.robot.placement()
        self.wMf = self.wMn * sc.nMs_assumed  # F_f = F_s(t=0), as the controller knows it
        self.rls = [LineRLS(sc.theta0, sc.f0) for _ in range(n_lines)]
        self.k = 0
        self._motion_px = None  # image motion the last command should cause by the next frame
        self._coasting = [0] * n_lines
        self._v_prev = np.zeros(6)  # the last screw sent (the safety layer's acceleration limit)
        self.timed = False  # True: the timed loop moves the robot (actuate), step only commands
        self.predict = True  # timed: predict the features to the pose the command starts from
        self._robot_stopped = None  # timed: the robot refused a command since the last step
        self._last_t = None  # the last measurement's acquisition time (s)
        self._first_fed = [None] * n_lines  # the probe pose each line was first fed from (F_0)
        self._two_poses = [False] * n_lines  # each line has been fed from two distinct acquisition poses

    def set_task(self, target_px=None, reference: np.ndarray | None = None, soft_start_steps: int | None = None):
        """Change the task from the next step on: image targets (n, 2) px, one orientation
        reference ``^0R_s*`` (3, 3) for every step, the soft-start length (steps)."""
        changes = {"target_px": None if target_px is None else np.asarray(target_px, dtype=np.float64),
                   "references": None if reference is None else ((0, np.asarray(reference)),),
                   "soft_start_steps": soft_start_steps}
        self.sc = replace(self.sc, **{k: v for k, v in changes.items() if v is not None})

    def line_directions_world(self) -> tuple[tuple, np.ndarray]:
        """The estimated line directions now: (points each was fed, (n, 3) unit ``^0u`` in F_0)."""
        return tuple(r.n for r in self.rls), np.array([self.wMf.rotation @ r.direction_f() for r in self.rls])

    def estimated_pose(self) -> pin.SE3:
        """``^0T_s`` as the controller knows it: the end-effector pose and the assumed calibration."""
        return self.wMn * self.sc.nMs_assumed

    def prediction(self, wMn: pin.SE3 | None = None, last=None) -> Prediction:
        """What an image should show: the image motion since the last tracked image and the estimated
        lines cut by the image plane.

        Parameters
        ----------
        wMn : pinocchio.SE3, optional
            The end-effector pose the image was acquired at (default: now; the lock step, where the
            image is acquired where the last command left the probe).  Under a latency the probe
            has moved on since: the model's crossings are those of the image's own pose.
        last : tuple (ndarray (n, 2), pinocchio.SE3), optional
            The last tracked image's points (px) and acquisition pose: the motion is then the image
            motion between the two acquisition poses (``L_s xi``, eq. 14, with the estimated lines),
            whatever was commanded since; default (or lines not estimated yet) the image motion the
            last command causes over one period (``L_s v dt``).
        """
        wMn = self.wMn if wMn is None else wMn
        model = LineModel(tuple(r.theta.copy() for r in self.rls), tuple(r.n for r in self.rls), self.wMf,
                          wMn * self.sc.nMs_assumed, self.probe, tuple(self.sc.pixel_assumed_m))
        motion = self._motion_px
        if last is not None:
            s_last = np.asarray(last[0], dtype=np.float64)
            moved = self._seen_from(s_last, last[1], wMn)
            if np.all(np.isfinite(moved)):
                motion = moved - s_last
        return Prediction(motion, model)

    def step(self, m: Measurement, commanded: np.ndarray | None = None) -> StepRecord:
        """One iteration: the measurement of frame ``self.k`` in, the end effector moved one period.

        Parameters
        ----------
        m : Measurement
            Frame ``self.k``'s crossings ``m.s_px`` (n, 2) px (column, row) with their states (see
            :class:`~usvs.pipeline.servo.loop.Measurement`); ``m.true_pose`` (simulation) scores it.
        commanded : array_like (6,), optional
            A probe screw ``[v; w]`` (m/s, rad/s, in ``F_s`` as the controller knows it) applied
            instead of the law (a scripted motion such as the calibration's sweep); the frame is
            measured and the lines estimated as usual.

        Returns
        -------
        StepRecord
            The features, errors, estimated lines, screw and the reason the servo held still (or
            None); ``wMn`` the pose the frame was taken at, ``wMn_next`` the pose commanded.

        Raises
        ------
        ValueError
            A measurement of another frame, of the wrong shape or with an unknown state.
        """
        sc, k = self.sc, self.k
        m = m.checked(k, self.n, self._last_t)
        self._last_t = m.t_s
        if m.s_px is None or len(m.states) != self.n:
            raise ValueError(f"measurement {k}: the probe task needs s_px (n, 2) px and one state per point")
        s_px, states = np.asarray(m.s_px, dtype=np.float64), list(m.states)
        tracking = (hold_reason(states, self._coasting, COAST_FRAMES, merged_ok=True)
                    or self._coasting_on_a_guess(states))
        stopped = m.hold or tracking
        if commanded is not None and all(np.all(np.isfinite(p)) for p in s_px):
            stopped = None  # a scripted motion does not depend on the features: it goes on (states tell)
        wMs_hat = self.estimated_pose()
        wMs_acq = wMs_hat if m.robot_pose is None else m.robot_pose * sc.nMs_assumed  # where the image was taken
        u0_hat, u_s_hat = np.zeros((self.n, 3)), np.zeros((self.n, 3))
        v, rank, secondary = np.zeros(6), 0, False
        L, v_req, saturated = None, np.zeros(6), False
        if stopped is None:
            p_m = metric_from_pixel(s_px, self.probe.center_px, sc.pixel_assumed_m)  # eq. (6), assumed S_x, S_y
            u0_hat, u_s_hat = self._estimate_lines(p_m, states, wMs_acq, wMs_hat)
            stopped = None if commanded is not None else self._lines_unobserved(m, wMs_acq, wMs_hat)
        if stopped is None:
            if m.robot_pose is not None and self.predict:  # Smith-like: the image at the pose the command starts from
                p_m, s_px_law = self._predicted(p_m, u_s_hat, wMs_acq, wMs_hat)
            else:
                s_px_law = s_px
            v_req, rank, secondary, L, stopped = self._command(s_px_law, p_m, u_s_hat, wMs_hat, commanded)
            v, saturated, stopped = self._safe(v_req, stopped)
        # image motion this command should cause by the next frame: L v dt (eq. 14), in px
        self._motion_px = ((L @ v).reshape(self.n, 2) * sc.period_s / np.asarray(sc.pixel_assumed_m)
                           if stopped is None else np.zeros((self.n, 2)))
        self._v_prev = v
        wMn = self.wMn
        if self.timed:  # the timed loop moves the robot command period by command period (actuate)
            stopped, self._robot_stopped = stopped or self._robot_stopped, None
        else:
            stopped = self._move(ee_screw_from_probe_screw(v, sc.nMs_assumed), stopped)
        self.k += 1
        tu_seen = np.degrees(np.linalg.norm(theta_u(sc.reference(k).T @ wMs_hat.rotation)))
        tu_true = (np.degrees(np.linalg.norm(theta_u(sc.reference(k).T @ m.true_pose.rotation)))
                   if m.true_pose is not None else np.nan)
        joints = robot_points_w(self.robot, self.wMn.translation) if self.robot is not None else None
        return StepRecord(k, s_px, m.true_px if m.true_px is not None else np.full_like(s_px, np.nan),
                          float(np.linalg.norm(s_px - sc.target_px)), float(tu_seen), float(tu_true), v, u0_hat,
                          u_s_hat, rank, bool(secondary), states, stopped, m.frame, m.true_pose, list(m.detections),
                          joints, sc.target_px.copy(), k * sc.period_s, wMn, self.wMn,
                          tuple(r.n for r in self.rls), m.prediction, wMs_hat, v_req, saturated)

    def _coasting_on_a_guess(self, states) -> str | None:
        """Why to hold still: a point coasting on a line fed fewer than ``MODEL_AFTER`` points.  Its
        prediction is the commanded motion through a line direction not estimated yet, which slides
        its crossing by up to several times the out-of-plane motion unseen (paper-1's first string
        on render seed 2: 3 px a frame); moving on it moves the true crossing further off."""
        for i, st in enumerate(states):
            if st == "coasting" and self.rls[i].n < MODEL_AFTER:
                return (f"point {i + 1} is coasting on a line not estimated yet ({self.rls[i].n} of "
                        f"{MODEL_AFTER} points): holding still")
        return None

    def _safe(self, v_req: np.ndarray, stopped: str | None):
        """The law's screw through the safety layer (the scenario's limits, the change from the last
        screw sent over one period): (screw to send, saturated, reason to hold or None)."""
        if stopped is not None:
            return np.zeros(6), False, stopped
        try:
            out = saturate_twist(v_req, self.sc.safety, self._v_prev, self.sc.period_s)
        except ValueError as exc:
            return np.zeros(6), False, f"safety: {exc}; holding still"
        return out.twist, out.saturated, None

    def actuate(self, v: np.ndarray, dt: float) -> None:
        """The timed loop's robot command: the probe screw ``v`` (F_s, already through the safety
        layer) for ``dt`` s; a robot's refusal holds the next step."""
        stopped = self._move(ee_screw_from_probe_screw(v, self.sc.nMs_assumed), None, dt)
        self._robot_stopped = self._robot_stopped or stopped

    def expected_px(self, s_px: np.ndarray, wMn_ref: pin.SE3, wMn_new: pin.SE3, m: Measurement | None = None) -> np.ndarray:
        """Where the points ``s_px`` (n, 2) px seen from ``wMn_ref`` should be seen from ``wMn_new``
        (end-effector poses): ``s + L_s xi`` with the estimated lines (first order, eq. 14); None
        while a line has been fed fewer than two points (its direction not estimated yet)."""
        if any(r.n < 2 for r in self.rls):
            return None
        return self._seen_from(s_px, wMn_ref, wMn_new)

    def _seen_from(self, s_px: np.ndarray, wMn_ref: pin.SE3, wMn_new: pin.SE3) -> np.ndarray:
        """:meth:`expected_px` with the line estimates as they are (the initial guess before any
        point was fed), (n, 2) px."""
        wMs_ref = wMn_ref * self.sc.nMs_assumed
        p_m = metric_from_pixel(s_px, self.probe.center_px, self.sc.pixel_assumed_m)
        u_s = np.array([wMs_ref.rotation.T @ (self.wMf.rotation @ r.direction_f()) for r in self.rls])
        return self._predicted(p_m, u_s, wMs_ref, wMn_new * self.sc.nMs_assumed)[1]

    def _predicted(self, p_m, u_s_hat, wMs_acq: pin.SE3, wMs_hat: pin.SE3):
        """The measured points ``p_m`` (n, 2) m moved to the pose the command starts from: ``p + L_s
        xi`` with ``xi`` the estimated probe displacement since the image was acquired (first order,
        eq. 14); (points m, points px)."""
        xi = pin.log6(wMs_acq.inverse() * wMs_hat).vector
        try:
            p = p_m + (stacked_interaction(p_m, u_s_hat) @ xi).reshape(self.n, 2)
        except ValueError:
            p = p_m
        return p, pixel_from_metric(p, self.probe.center_px, self.sc.pixel_assumed_m)

    def _lines_unobserved(self, m: Measurement, wMs_acq: pin.SE3, wMs_hat: pin.SE3) -> str | None:
        """Why the visual law is held in a timed run (a latency): a line has been fed from one
        acquisition pose only, so its direction is still the RLS's initial guess, and the probe has
        moved since this image was taken (acting on it would drive the probe with that guess for the
        whole latency); None otherwise.  The lock step never holds: there each image is taken where
        the last command left the probe (the papers' start: one command on the initial guess)."""
        if m.robot_pose is None or all(self._two_poses):
            return None
        return WAITING_FOR_LINES if _distinct(wMs_acq, wMs_hat) else None

    def _estimate_lines(self, p_m, states, wMs_acq: pin.SE3, wMs_hat: pin.SE3):
        """Feed each measured point ``p_m`` (n, 2) m in the image plane, taken at ``wMs_acq``, to its
        line's RLS (eqs. 25-31); the estimated directions in ``F_0`` and in ``F_s`` at ``wMs_hat``
        (eqs. 32-33), (n, 3) each."""
        fMs = self.wMf.inverse() * wMs_acq
        u0_hat, u_s_hat = np.zeros((self.n, 3)), np.zeros((self.n, 3))
        for i in range(self.n):
            if states[i] in LINE_FEED_STATES:
                self.rls[i].update(fMs.act(np.array([p_m[i, 0], p_m[i, 1], 0.0])))
                if self._first_fed[i] is None:
                    self._first_fed[i] = wMs_acq
                self._two_poses[i] = self._two_poses[i] or _distinct(self._first_fed[i], wMs_acq)
            u0_hat[i] = self.wMf.rotation @ self.rls[i].direction_f()
            u_s_hat[i] = wMs_hat.rotation.T @ u0_hat[i]  # eq. (33)
        return u0_hat, u_s_hat

    def _command(self, s_px, p_m, u_s_hat, wMs_hat: pin.SE3, commanded):
        """The probe screw: the redundancy law (eqs. 19-24) or ``commanded``; (v, rank, secondary,
        the interaction matrix ``L_s`` it was computed with (eq. 17), reason to hold still or None)."""
        sc, k = self.sc, self.k
        e1 = (p_m - metric_from_pixel(sc.target_px, self.probe.center_px, sc.pixel_assumed_m)).ravel()
        joined = self.n == 2 and np.linalg.norm(s_px[0] - s_px[1]) < sc.join_below_px
        secondary = np.linalg.norm(s_px - sc.target_px) < sc.secondary_below_px
        tu = theta_u(sc.reference(k).T @ wMs_hat.rotation) if secondary else None
        try:
            L = stacked_interaction(p_m, u_s_hat)
        except ValueError as exc:
            return np.zeros(6), 0, secondary, None, f"estimated line direction unusable ({exc}): holding still"
        gain = sc.gain
        if self.soft_start and sc.soft_start_steps > 0:
            gain *= min(1.0, (k + 1) / sc.soft_start_steps)  # the line directions settle before the image moves fast
        rank = 0
        if commanded is None:
            res = redundancy_law(L, e1, gain, tu, rank=3 if joined else None)
            v, rank = res.v, res.rank
        else:
            v = np.asarray(commanded, dtype=np.float64).reshape(6)
        return v, rank, secondary, L, None

    def _move(self, v_n: np.ndarray, stopped: str | None, dt: float | None = None) -> str | None:
        """The end effector follows the screw ``v_n`` (F_n) for ``dt`` s (default one period); the
        reason to hold."""
        dt = self.sc.period_s if dt is None else dt
        if self.robot is None:
            self.wMn = self.wMn * pin.exp6(pin.Motion(v_n * dt))
            return stopped
        rs = self.robot.step(v_n, dt)
        self.wMn = self.robot.placement()
        return stopped or robot_hold(rs.stopped)


def _distinct(a: pin.SE3, b: pin.SE3) -> bool:
    """Whether two poses differ (by more than :data:`DISTINCT_POSE`, m and rad together)."""
    return float(np.linalg.norm(pin.log6(a.inverse() * b).vector)) > DISTINCT_POSE


class ProbeLoop(ClosedLoop):
    """The probe loop closed in simulation: world (true pose, frame) -> sensor -> servo.

    Parameters
    ----------
    sc : ProbeServoScenario
    features : str
        ``ideal`` (the exact crossings) or ``images`` (rendered B-mode frames, tracked).
    robot : str
        ``none`` or ``ur5``.
    merge_model : bool
        The tracker is predicted by the estimated lines (identities through a held join); off,
        by the commanded image motion only (:class:`~usvs.pipeline.servo.probe_sensing.ImageSensor`).

    Example
    -------
    >>> import usvs
    >>> loop = usvs.ProbeLoop(usvs.load_probe_scenario("paper-1"), features="ideal")
    >>> records = [loop.step() for _ in range(3)]
    >>> [r.k for r in records], records[0].states
    ([0, 1, 2], ['ideal', 'ideal'])
    """

    def __init__(self, sc: ProbeServoScenario, features: str = "images", robot: str = "none",
                 merge_model: bool = True):
        if features not in ("ideal", "images"):
            raise ValueError(f"features: must be ideal or images, got {features!r}")
        self.features = features
        self._last_tracked = None  # the last tracked frame's points (n, 2) px and acquisition pose ^0T_n
        self.world = ProbeWorld(sc, images=features == "images")
        self.servo = ProbeServo(sc, self.world.probe, len(self.world.lines), robot, soft_start=features == "images")
        wMs = self.world.true_pose(self.servo.wMn)
        frame, truth = self.world.acquire(wMs, 0)  # the first frame: the tracker is seeded on it
        if features == "images":
            self.sensor = ImageSensor(frame.image, truth, use_model=merge_model)  # the user's click on each crossing
        else:
            self.sensor = IdealSensor(self.world.probe, sc.feature_noise_px, sc.noise_seed)
        self.start(self._measured(0, wMs, frame, truth))

    def acquire(self, k: int):
        """Frame ``k`` at the true pose now (``^0T_n`` of the robot now, the true calibration):
        ``(wMs, frame, truth_px, wMn)``, to be measured by :meth:`measured`."""
        wMs = self.world.true_pose(self.servo.wMn)
        return (wMs, *self.world.acquire(wMs, k), self.servo.wMn)

    def measured(self, k: int, acquired) -> Measurement:
        """The sensor's measurement of an acquired frame (:meth:`acquire`), with the simulator's truth;
        the tracker predicted at the frame's acquisition pose (a latency: the probe has moved since)."""
        wMs, frame, truth, wMn = acquired
        return self._measured(k, wMs, frame, truth, wMn)

    def image_of(self, acquired):
        """The image of an acquired frame (None: exact features)."""
        return None if acquired[1] is None else acquired[1].image

    def with_image(self, acquired, image):
        """An acquired frame with its image replaced (a fault injected)."""
        return (acquired[0], replace(acquired[1], image=image), *acquired[2:])

    def truth_of(self, acquired) -> np.ndarray:
        """The true crossings (n, 2) px of an acquired frame."""
        return acquired[2]

    def robot_pose_of(self, acquired) -> pin.SE3:
        """The end effector ``^0T_n`` when the frame was acquired (the robot's timestamped state)."""
        return acquired[3]

    def robot_pose_now(self) -> pin.SE3:
        """The end effector ``^0T_n`` now."""
        return self.servo.wMn

    def _measured(self, k: int, wMs: pin.SE3, frame, truth: np.ndarray, wMn: pin.SE3 | None = None) -> Measurement:
        """The sensor's measurement of a frame acquired at the end-effector pose ``wMn`` (default: now),
        with the simulator's truth.  Timed, the tracker is predicted at that pose, and by the image
        motion since the last frame it tracked (from the two acquisition poses)."""
        wMn = self.servo.wMn if wMn is None else wMn
        prediction = self.servo.prediction(wMn, self._last_tracked if self.servo.timed else None)
        if frame is None:
            m = replace(self.sensor.measure(k, truth, prediction), true_pose=wMs)
        else:
            m = replace(self.sensor.measure(k, frame.image, prediction), frame=frame, true_px=truth, true_pose=wMs)
        if m.s_px is not None and np.all(np.isfinite(m.s_px)):
            self._last_tracked = (np.array(m.s_px, dtype=np.float64), wMn)
        elif self._last_tracked is not None:  # the tracker moved on a frame: the motion counts from this pose
            self._last_tracked = (self._last_tracked[0], wMn)
        return m

    def step(self, commanded: np.ndarray | None = None) -> StepRecord:
        """One iteration (see :meth:`ProbeServo.step` for ``commanded``)."""
        return super().step(commanded=commanded)

    @property
    def pair_fits(self) -> dict:
        """Frames the pair near the join was fitted (images): tried, taken."""
        return self.sensor.pair_fits if isinstance(self.sensor, ImageSensor) else {"tried": 0, "taken": 0}


def run_probe_servo(sc: ProbeServoScenario, features: str = "images", steps: int | None = None, recorder=None,
                    progress=None, keep_frames: bool = False, robot: str = "none", faults=None,
                    keep_records: bool = True) -> tuple[dict, list]:
    """Run the probe loop in simulation (:class:`ProbeLoop`) and summarise it.

    Parameters
    ----------
    sc : ProbeServoScenario
    features : str
        ``images`` (rendered, tracked) or ``ideal`` (exact crossings).
    steps : int, optional
        Iterations (default: the scenario's).
    recorder : optional
        A sink with ``log_probe_step(record)`` (:class:`usvs.pipeline.io.recording.Recorder`).
    progress : optional
        Anything with ``update(1)`` (a tqdm bar).
    keep_frames : bool
        Keep each record's image (memory: one frame per step).
    robot : str
        ``none`` or ``ur5``.
    faults : FaultsTable, optional
        Faults to inject (default: the scenario's ``[faults]``); with them, or a ``[timing]`` other
        than the lock step, the loop runs in time (:class:`~usvs.pipeline.servo.timing.TimedLoop`).
    keep_records : bool
        Return every record (without its image unless ``keep_frames``); False: each goes to the
        ``recorder`` and the running summary (:class:`~usvs.pipeline.servo.probe_summary.ProbeRunStats`) as it is made and is not kept
        (memory flat in ``steps``; what ``usvs servo probe`` does).

    Returns
    -------
    summary : dict
        What ``usvs servo probe --json`` prints (``converged``, ``final_error_px``, ...).
    records : list of StepRecord
        Empty with ``keep_records=False``.

    Example
    -------
    >>> import usvs
    >>> summary, records = usvs.run_probe_servo(usvs.load_probe_scenario("paper-1"), features="ideal")
    >>> summary["converged"], len(records), summary["final_error_px"] < 1e-3
    (True, 800, True)
    """
    loop, runner = probe_runner(sc, features, robot, faults, keep_history=keep_records)
    from usvs.pipeline.servo.probe_summary import ProbeRunStats  # it reads this module's records

    stats = ProbeRunStats(loop.servo.sc, np.array([ln.direction for ln in loop.world.lines]))

    def sink(rec):
        if recorder:
            recorder.log_probe_step(rec)
        stats.add(rec)

    def drop_frame(rec):
        if not keep_frames:
            rec.frame = None
        return rec

    recs, busy = runner.run(int(steps or sc.steps), sink, progress, drop_frame if keep_records else False)
    summary = stats.summary(features, robot if loop.servo.robot else "none",
                            loop.world.scene.medium.seed if features == "images" else None, loop.pair_fits, busy)
    return timed_summary(summary, runner), recs


def probe_runner(sc: ProbeServoScenario, features: str = "images", robot: str = "none", faults=None,
                 timed: bool = False, keep_history: bool = True):
    """The probe loop and what runs it: ``(loop, runner)``, the runner the loop itself (lock step) or a
    :class:`~usvs.pipeline.servo.timing.TimedLoop` (the scenario's ``[timing]``, or ``faults``: a
    :class:`~usvs.pipeline.servo.faults.FaultsTable`, default the scenario's ``[faults]``, or ``timed``;
    ``keep_history``: its lists of command periods, see there)."""
    faults = sc.faults if faults is None else faults
    timed = timed or not sc.timing.lock_step(sc.period_s) or faults.any
    if timed:  # the servo's period is the image period
        sc = replace(sc, period_s=1.0 / sc.timing.image_hz(sc.period_s))
    loop = ProbeLoop(sc, features, robot)
    if not timed:
        return loop, loop
    return loop, TimedLoop(loop, sc.timing, sc.safety, faults, lambda r: r.v, sc.pixel_true_m[0], keep_history)
