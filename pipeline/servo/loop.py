"""What both servo loops share: the measurement, the hold rules, identity scoring, the skeleton.

A loop iteration is measure -> features -> law -> robot -> record (:mod:`usvs.pipeline.servo.probe`,
:mod:`usvs.pipeline.servo.instrument`): a :class:`Measurement` goes into a servo's ``step``, which
returns the record the sinks read.  The rules here decide, from the tracker's states, whether the
measurement may be servoed on; :func:`count_id_switches` scores a finished run's identities
against the truth; :class:`ClosedLoop` is the simulated loops' skeleton and :func:`run_loop` runs it.
"""
from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from usvs.control.safety import twist_speeds
from usvs.pipeline.vision.tracker import STATES as TRACKER_STATES

__all__ = ["COAST_FRAMES", "SERVO_STATES", "POINT_STATES", "robot_hold", "robot_points_w", "hold_reason", "count_id_switches", "IdSwitches", "SpeedStats",
           "ID_SWITCH_MARGIN_PX",
           "ID_UNDEFINED_BELOW_PX", "command_speeds", "Prediction", "Measurement", "run_loop", "keep_record", "ClosedLoop"]

#: frames in a row a point may go unmeasured (coasting: prediction only) before the loop holds still
COAST_FRAMES = 3
#: track states that are a measurement of the point this frame
SERVO_STATES = ("confirmed", "fitted", "ideal")
#: every state a measured point may have: the tracker's (:data:`usvs.pipeline.vision.tracker.STATES`) and
#: ``ideal`` (exact features)
POINT_STATES = (*TRACKER_STATES, "ideal")
#: a tracked point is counted as another's when nearer that one's truth by more than this (px)
ID_SWITCH_MARGIN_PX = 3.0
#: true points closer than this (px, about two blob radii) have no identity to switch
ID_UNDEFINED_BELOW_PX = 6.0


def hold_reason(states, coasting: list, max_coast: int = COAST_FRAMES, merged_ok: bool = False,
                name: str = "point") -> str | None:
    """Why a servo loop closed on these tracked points must hold still this frame, or None.

    Parameters
    ----------
    states : sequence of str
        The tracker's state of each point this frame.
    coasting : list of int
        Per-point count of frames since the point was last measured (a state the loop servos
        on), updated in place: a point coasting again after a ``tentative`` frame is still
        predicted from that last measurement, not fresh.
    max_coast : int
        Frames a point may coast on its prediction before the loop holds still.
    merged_ok : bool
        A merged pair is still a measurement (the probe task joins its two points) or not (two
        jaws must be seen apart).
    name : str
        What a point is called in the reason ("point", "jaw").
    """
    measured = [st in SERVO_STATES or (st == "merged" and merged_ok) for st in states]
    for i, ok in enumerate(measured):
        coasting[i] = 0 if ok else coasting[i] + 1
    for i, st in enumerate(states):
        if measured[i] or (st == "coasting" and coasting[i] <= max_coast):
            continue
        if st == "merged":
            return "the two blobs merged in the image: only one point is measured, holding still"
        why = f" for {coasting[i]} frames" if st == "coasting" else ""
        return f"{name} {i + 1} is {st}{why}: tracking lost, holding still"
    return None


def robot_hold(robot_stopped: str | None) -> str | None:
    """The loop's reason to hold still when the robot refused a step (a joint limit, a
    singularity; :class:`usvs.control.Robot`), or None."""
    return f"robot: {robot_stopped}; holding still" if robot_stopped else None


def robot_points_w(robot, tip_w: np.ndarray) -> np.ndarray:
    """The robot's joint origins in F_0 and its tool point ``tip_w`` (nj + 1, 3), for drawing."""
    return np.array([(robot.wMb * robot.data.oMi[j]).translation for j in range(robot.model.njoints)]
                    + [np.asarray(tip_w, dtype=np.float64)])


class SpeedStats:
    """The running figures of what a run commanded (:func:`command_speeds`), one twist at a time:
    memory does not grow with the run."""

    def __init__(self):
        self.max_linear = self.max_angular = 0.0
        self.saturated = 0

    def add(self, twist, saturated: bool = False) -> None:
        """One command ``twist`` ``[v; w]`` (m/s, rad/s) and whether the safety layer changed it."""
        lin, ang = twist_speeds(twist)
        self.max_linear, self.max_angular = np.maximum(self.max_linear, lin), np.maximum(self.max_angular, ang)
        self.saturated += bool(saturated)

    def figures(self, limits) -> dict:
        """The JSON figures (see :func:`command_speeds`) with the limits
        (:class:`usvs.control.safety.SafetyLimits`)."""
        return {"max_linear_speed_m_s": float(self.max_linear), "max_angular_speed_rad_s": float(self.max_angular),
                "saturated_commands": int(self.saturated), "safety_limits": dataclasses.asdict(limits)}


def command_speeds(twists, saturated, limits) -> dict:
    """The JSON figures of what a run commanded: the largest linear (m/s) and angular (rad/s) speed
    of ``twists`` (each ``[v; w]``), how many commands the safety layer changed (``saturated``:
    one bool each) and the limits (:class:`usvs.control.safety.SafetyLimits`)."""
    stats = SpeedStats()
    for t in twists:
        stats.add(t)
    stats.saturated = int(sum(bool(x) for x in saturated))
    return stats.figures(limits)


class IdSwitches:
    """Identity switch events over a run, counted one iteration at a time (:func:`count_id_switches`)."""

    def __init__(self):
        self.switches, self._owner = 0, {}

    def add(self, s_px, true_px, states) -> None:
        """One iteration: ``(n, 2)`` measured and true pixels (NaN where not measured or not seen,
        either may be None) and the ``n`` states (may be empty)."""
        if s_px is None or true_px is None or not np.all(np.isfinite(true_px)):
            return
        n = len(true_px)
        if n > 1 and min(np.hypot(*(true_px[a] - true_px[b])) for a in range(n) for b in range(a)) < ID_UNDEFINED_BELOW_PX:
            return
        for i in range(len(s_px)):
            if (states and states[i] == "merged") or not np.all(np.isfinite(s_px[i])):
                continue
            d = np.hypot(*(true_px - s_px[i]).T)
            now = int(np.argmin(d)) if d.min() + ID_SWITCH_MARGIN_PX < d[i] else i
            if now != self._owner.get(i, i):
                self.switches += 1
            self._owner[i] = now


def count_id_switches(steps) -> int:
    """Identity switch events over a run: a measured point nearer another point's truth than its
    own (by more than ``ID_SWITCH_MARGIN_PX``), counted when its owner changes.

    ``steps``: ``(measured_px, true_px, states)`` per iteration, each ``(n, 2)`` pixels (NaN where
    not measured or not seen) and ``n`` state strings (may be empty).  Merged points share one blob
    and frames whose true points are within ``ID_UNDEFINED_BELOW_PX`` have no identity to switch.
    """
    counter = IdSwitches()
    for s_px, true_px, states in steps:
        counter.add(s_px, true_px, states)
    return counter.switches


@dataclass(frozen=True)
class Prediction:
    """What the loop expects the next image to show, given to the tracker with that image.

    Attributes
    ----------
    motion_px : ndarray (n, 2) or None
        Image motion (px, column and row) the last command should cause by the next frame: the
        interaction matrix times the command times the period; None when nothing was commanded.
    model : object or None
        A task-specific model of where the points are (the probe task: the estimated lines,
        :class:`usvs.pipeline.servo.probe.LineModel`); None when the task has none yet.
    """

    motion_px: np.ndarray | None = None
    model: object = None


@dataclass(frozen=True)
class Measurement:
    """One image's measurement of the feature points: the explicit input of a servo ``step``.

    Attributes
    ----------
    k : int
        Iteration (frame) index.
    s_px : ndarray (n, 2) or None
        Measured points (px: column, row; NaN where not measured); None where the features are
        not pixels (the instrument task's exact crossings).
    states : tuple of str
        Each point's state, one of :data:`POINT_STATES`: ``confirmed`` (measured alone this frame:
        a lab's own tracker gives this for a good point), ``fitted`` (measured by the pair fit),
        ``merged`` (two points in one blob), ``coasting`` (predicted only; servoed on for at most
        ``COAST_FRAMES`` frames), ``tentative``, ``lost``, ``missing`` (the loop holds still) and
        ``ideal`` (exact features).  Only ``confirmed`` and ``ideal`` points feed the probe task's
        line estimates.  Empty for exact instrument crossings (``points_m``).
    hold : str or None
        Why this measurement may not be servoed on, said by the sensor (a line that does not cross
        the image, a jaw not in the first image); None when it may.  It holds the loop this frame
        only, unless ``hold_persistent``.
    hold_persistent : bool
        The hold lasts from this frame on (the geometry forbids going on: a jaw left the plane).
    t_s : float or None
        The image's acquisition time (s, the loop's clock: the scanner's timestamp).  None: the
        servo's lock step (frame ``k`` acquired at ``k`` periods).
    frame_id : hashable or None
        The scanner's frame id (index, or a digest of the image): the watchdog's frozen-stream check.
    robot_pose : pinocchio.SE3 or None
        The robot's controlled frame in ``F_0`` when the image was acquired (its timestamped state:
        the probe's end effector ``^0T_n``, the instrument's ``^0T_I``); None: the robot now (lock step).
    points_m : ndarray (n, 3) or None
        The points in the probe frame (m, image plane z = 0) where the sensor knows the pixel size
        (the instrument task); None where the controller converts ``s_px`` itself.
    prediction : Prediction or None
        The prediction the image was tracked with.
    frame : object
        The image (:class:`usvs.render.Frame` in simulation), kept for the sinks; may be None.
    true_px : ndarray (n, 2) or None
        Ground truth of the points (px) where known (simulation), for scoring only.
    true_points_m : ndarray (n, 3) or None
        Ground truth of the points in the probe frame (m) where known.
    detections : tuple
        Raw detections of the frame, ``(x_px, y_px)`` each.
    probe_pose : pinocchio.SE3 or None
        The probe pose ``^0T_P`` of the frame where it is known apart from the robot (a probe moving
        with the heart, a tracked probe); None: the task's fixed probe.
    true_pose : pinocchio.SE3 or None
        The true probe pose ``^0T_s`` where known (simulation), for scoring only.
    """

    k: int
    s_px: np.ndarray | None
    states: tuple
    hold: str | None = None
    points_m: np.ndarray | None = None
    prediction: Prediction | None = None
    frame: object = None
    true_px: np.ndarray | None = None
    true_points_m: np.ndarray | None = None
    detections: tuple = ()
    probe_pose: object = None
    true_pose: object = None
    hold_persistent: bool = False
    t_s: float | None = None
    frame_id: object = None
    robot_pose: object = None

    def checked(self, k: int, n_points: int, last_t_s: float | None = None) -> "Measurement":
        """This measurement, after checking it is newer than the last one the servo took (acquired
        after ``last_t_s``, s; a measurement without a timestamp counts as frame ``k``'s) and has
        ``n_points`` points with known states; ValueError naming what is wrong."""
        if self.t_s is not None and last_t_s is not None and not self.t_s > last_t_s:
            raise ValueError(f"measurement {self.k} acquired at {self.t_s:.6f} s, not after the last one "
                             f"({last_t_s:.6f} s): one measurement per image")
        if self.t_s is None and self.k != k:
            raise ValueError(f"measurement of frame {self.k} given at iteration {k} without a timestamp (t_s): "
                             "one measurement per period")
        if self.s_px is not None and np.shape(self.s_px) != (n_points, 2):
            raise ValueError(f"measurement {k}: s_px must be ({n_points}, 2) px, got shape {np.shape(self.s_px)}")
        if self.points_m is not None and np.shape(self.points_m) != (n_points, 3):
            raise ValueError(f"measurement {k}: points_m must be ({n_points}, 3) m, got shape {np.shape(self.points_m)}")
        if self.states and len(self.states) != n_points:
            raise ValueError(f"measurement {k}: {len(self.states)} states for {n_points} points")
        unknown = sorted(set(self.states) - set(POINT_STATES))
        if unknown:
            raise ValueError(f"measurement {k}: unknown point state(s) {', '.join(map(repr, unknown))}; "
                             f"one of {', '.join(POINT_STATES)}")
        return self


def run_loop(iterate, n_steps: int, on_step=None, progress=None, keep=None) -> tuple[list, float]:
    """Run a closed loop: ``n_steps`` calls of ``iterate()`` (measure -> features -> law -> robot),
    each returning a step record.

    Parameters
    ----------
    iterate : callable
        One iteration; returns the step record.
    n_steps : int
        Iterations to run.
    on_step : callable, optional
        A sink called with each record (a Rerun recorder's ``log_*_step``).
    progress : object, optional
        Anything with ``update(1)`` (a tqdm bar).
    keep : callable or False, optional
        Maps each record to what is kept in the returned list (e.g. the record without its image);
        False: nothing is kept, the sinks (``on_step``) have had each record (memory flat in the
        number of steps).

    Returns
    -------
    records : list
        The kept records, in order (empty with ``keep=False``).
    busy_s : float
        Wall time spent in ``iterate`` (s), the sinks excluded.
    """
    records, busy = [], 0.0
    for _ in range(int(n_steps)):
        t0 = time.perf_counter()
        rec = iterate()
        busy += time.perf_counter() - t0
        if on_step is not None:
            on_step(rec)
        keep_record(records, rec, keep)
        if progress is not None:
            progress.update(1)
    return records, busy


def keep_record(records: list, rec, keep) -> None:
    """Append to ``records`` what a loop keeps of ``rec`` (see :func:`run_loop`'s ``keep``)."""
    if keep is not False:
        records.append(rec if keep is None else keep(rec))


class ClosedLoop:
    """The skeleton both simulated loops share: measure -> features -> law -> robot -> record.

    A subclass sets ``self.servo`` (a controller with ``k`` and ``step(measurement, ...)``) and
    gives :meth:`measure`; its constructor measures the first frame (:meth:`start`: where the
    tracker is seeded and image targets are clicked), which the first :meth:`step` uses.
    """

    servo = None
    _next: Measurement | None = None

    def acquire(self, k: int):
        """Frame ``k`` acquired now (the world at the robot's pose now), to be measured later."""
        raise NotImplementedError

    def measured(self, k: int, acquired) -> Measurement:
        """The sensor's measurement of an acquired frame, made now (the tracker's prediction now)."""
        raise NotImplementedError

    def measure(self, k: int) -> Measurement:
        """Frame ``k``'s measurement: the world's image at the robot's pose now, as the sensor sees it."""
        return self.measured(k, self.acquire(k))

    def start(self, first: Measurement | None = None) -> Measurement:
        """Measure the first frame now (or take ``first``); the first step uses it."""
        self._next = first if first is not None else self.measure(self.servo.k)
        return self._next

    def step(self, **servo_options):
        """One iteration: this frame's measurement into the servo's step; returns its record."""
        m = self._next if self._next is not None else self.measure(self.servo.k)
        self._next = None
        return self.servo.step(m, **servo_options)

    def run(self, n_steps: int, on_step=None, progress=None, keep=None) -> tuple[list, float]:
        """:func:`run_loop` on :meth:`step`: (records, busy seconds)."""
        return run_loop(self.step, n_steps, on_step, progress, keep)
