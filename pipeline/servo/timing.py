"""Time in the loop: the scenario tables ``[timing]`` and ``[safety]`` (pydantic v2), and the timed loop.

Both servo scenarios (probe, instrument) read them; absent, ``[timing]`` is the lock step of the
papers' simulations (one image per control period, acquired and measured at once, one command per
image) and ``[safety]`` the task's clinical limits (:data:`PROBE_LIMITS`, :data:`INSTRUMENT_LIMITS`).
Errors are one line naming the table and field (``usvs.render.schema.validate``).
"""
from __future__ import annotations

import math
import time
import zlib
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from usvs.control.safety import (CLINICAL_INSTRUMENT_LIMITS, CLINICAL_PROBE_LIMITS, SafetyLimits, Watchdog,
                                 saturate_twist)
from usvs.pipeline.servo.loop import SERVO_STATES, SpeedStats, keep_record

__all__ = ["TimingTable", "SafetyTable", "PROBE_LIMITS", "INSTRUMENT_LIMITS", "TimedLoop", "Tick",
           "frame_digest", "GATE_PX", "ROBOT_COMMAND_TIMEOUT_S"]

PROBE_LIMITS = CLINICAL_PROBE_LIMITS
INSTRUMENT_LIMITS = CLINICAL_INSTRUMENT_LIMITS
#: the tables are strict: a value of the wrong type (``true`` for a rate, ``"3"`` for a number) is an error
_STRICT = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False, strict=True)


class TimingTable(BaseModel):
    """``[timing]``: when images are acquired, when their features reach the loop, when the robot
    takes commands (s, Hz; the loop's clock starts at the first image)."""

    model_config = _STRICT

    image_rate_hz: float | None = Field(None, gt=0, le=10000, description="images per second (absent: 1 / period_s)")
    latency_s: float = Field(0.0, ge=0, le=10, description="acquisition to features, fixed part (s)")
    jitter_s: float = Field(0.0, ge=0, le=10, description="plus a uniform random part in [0, jitter_s] (s)")
    seed: int = Field(0, ge=0, description="seed of the jitter")
    command_rate_hz: float | None = Field(None, gt=0, le=10000,
                                          description="robot commands per second (absent: one per image)")
    between_images: Literal["hold", "interpolate"] = Field(
        "hold", description="the twist between images: held, or interpolated toward the newest command")
    predict: Literal["none", "model"] = Field(
        "model", description="predict the features to the time the command takes effect (the model's motion)")

    def lock_step(self, period_s: float) -> bool:
        """Whether this is the papers' lock step at ``period_s`` (s): no latency, one image and one
        command per period."""
        image_hz = self.image_hz(period_s)
        return (self.latency_s == 0 and self.jitter_s == 0 and abs(image_hz * period_s - 1.0) < 1e-12
                and abs(self.command_hz(period_s) - image_hz) < 1e-9)

    def image_hz(self, period_s: float) -> float:
        """Images per second (the control period's rate when absent)."""
        return float(self.image_rate_hz) if self.image_rate_hz is not None else 1.0 / period_s

    def command_hz(self, period_s: float) -> float:
        """Robot commands per second (the image rate when absent)."""
        return float(self.command_rate_hz) if self.command_rate_hz is not None else self.image_hz(period_s)


class SafetyTable(BaseModel):
    """``[safety]``: the limits every command is saturated to (:class:`usvs.control.safety.SafetyLimits`);
    a field left out takes the task's clinical default.  An acceleration limit of 0 disables it."""

    model_config = _STRICT

    max_linear_m_s: float | None = Field(None, gt=0, le=10, description="linear speed limit (m/s)")
    max_angular_rad_s: float | None = Field(None, gt=0, le=100, description="angular speed limit (rad/s)")
    max_linear_acc_m_s2: float | None = Field(None, ge=0, le=1000, description="linear acceleration limit (m/s^2; 0: none)")
    max_angular_acc_rad_s2: float | None = Field(None, ge=0, le=10000,
                                                 description="angular acceleration limit (rad/s^2; 0: none)")
    watchdog_timeout_s: float | None = Field(None, gt=0, le=60,
                                             description="hold still after this long without valid features (s)")

    def limits(self, default: SafetyLimits) -> SafetyLimits:
        """The limits: this table's fields over ``default``'s (0 acceleration: no limit)."""
        vals = {k: getattr(default, k) for k in SafetyLimits.__dataclass_fields__}
        vals.update({k: v for k, v in self.model_dump().items() if v is not None})
        for k in ("max_linear_acc_m_s2", "max_angular_acc_rad_s2"):
            if vals[k] == 0:
                vals[k] = None
        return SafetyLimits(**vals)


#: a tracked point further than this (px) from where its last accepted position and the commanded
#: image motion since put it is not trusted (an identity swap, a jump onto another blob)
GATE_PX = 12.0
#: plus this fraction of the image motion the model expects between the two frames (its error)
GATE_MODEL_FRACTION = 1.0
#: the gate is armed once the model has predicted an image motion of at least this (px) within GATE_PX
GATE_ARM_MOTION_PX = 1.0
#: the robot goes on with the last command it received for at most this long (s) when no new one
#: comes (a lost command), then stops by itself (URScript ``speedl``'s time argument)
ROBOT_COMMAND_TIMEOUT_S = 0.05
#: the holds a timed run's summary lists (the first ones)
HOLDS_LISTED = 20


@dataclass
class Tick:
    """One robot command period of a timed run.

    Attributes
    ----------
    t_s : float
        Its start (s, the loop's clock).
    sent, executed : ndarray (6,)
        The twist sent (after the safety layer) and the one the robot executed (the last one it
        received when this one was lost), m/s and rad/s (the probe's in ``F_s``; the tool's at its
        apex, ``F_I``).
    reason : str or None
        Why the loop held still this period (watchdog, gate), or None.
    blind_s : float
        Time since the last valid features arrived (s).
    lost : bool
        The command did not reach the robot.
    """

    t_s: float
    sent: np.ndarray
    executed: np.ndarray
    reason: str | None
    blind_s: float
    lost: bool = False


@dataclass
class _Pending:
    """An acquired frame on its way to the loop."""

    arrival_s: float
    k: int
    t_acq_s: float
    frame_id: object
    acquired: object = None  # what the loop's ``acquire`` returned (None for the first frame)
    first: object = None  # the first frame's measurement, made when the loop was built


def frame_digest(image: np.ndarray | None, k: int | None = None):
    """A frame's id for the watchdog's frozen-stream check (simulated and live loops): the CRC-32
    of its pixels (a frozen scanner sends the same pixels again under a new index and timestamp),
    or ``k`` without an image."""
    return k if image is None else zlib.crc32(np.ascontiguousarray(image).data)


class TimedLoop:
    """A simulated closed loop run in time: images at their rate and latency, commands at the robot's
    rate, the watchdog, the safety layer at every command period, and faults.

    Parameters
    ----------
    loop : ClosedLoop
        A :class:`~usvs.pipeline.servo.probe.ProbeLoop` or
        :class:`~usvs.pipeline.servo.instrument.InstrumentLoop` built on the scenario with
        ``period_s`` = the image period; its first frame measured (acquired at t = 0).
    timing : TimingTable
    limits : SafetyLimits
    faults : FaultsTable or None
    twist_of : callable
        The twist a servo record sent (the probe's ``v``, the instrument's ``twist``).
    pixel_m : float
        The image's pixel width (m): a jumped point's metric crossing moves with it.
    keep_history : bool
        Keep every command period (``ticks``), feature age (``ages``) and hold (``holds``) in lists
        (tests, the fault bench); False: only the running figures :meth:`timing_summary` reports
        (memory flat in the run's length; ``holds`` keeps the first :data:`HOLDS_LISTED`).
    """

    def __init__(self, loop, timing: TimingTable, limits: SafetyLimits, faults, twist_of, pixel_m: float = 1e-4,
                 keep_history: bool = True):
        from usvs.pipeline.servo.faults import NO_FAULTS, FaultInjector

        self.loop, self.timing, self.limits, self.twist_of, self.pixel_m = loop, timing, limits, twist_of, pixel_m
        self.image_period = loop.servo.sc.period_s
        self.dt = 1.0 / timing.command_hz(self.image_period)
        self.faults = FaultInjector(faults or NO_FAULTS)
        self.rng = np.random.default_rng(timing.seed)
        loop.servo.timed, loop.servo.predict = True, timing.predict == "model"
        self.watchdog = Watchdog(limits.watchdog_timeout_s,
                                 max_age_s=timing.latency_s + timing.jitter_s + limits.watchdog_timeout_s)
        self.watchdog.start(timing.latency_s + timing.jitter_s)  # no image can arrive before its latency
        self.records, self.ticks, self.ages, self.holds = [], [], [], []
        self.steps = 0  # records made (kept in ``records`` or streamed)
        self.keep_history, self._last_hold = keep_history, None
        self.executed = SpeedStats()  # what the robot executed, period by period
        self.command_periods = self.held_periods = 0
        self._age_partials, self._age_count, self._age_max = [], 0, -math.inf  # feature ages: exact running sum
        self._pending, self._next_k, self._last_arrival = [], 0, -np.inf
        self._last_image, self._last_fid = None, None
        self._target, self._from, self._t_target = np.zeros(6), np.zeros(6), 0.0
        self._sent, self._exec, self._t_received = np.zeros(6), np.zeros(6), -np.inf
        # of the last accepted measurement: (s_px, robot pose, gate armed, per point whether it was
        # measured, a servo state, rather than the tracker's prediction)
        self._gate_ref = None
        self._first_pose = loop.robot_pose_now()  # the first frame was acquired at the start

    def run(self, n_images: int, on_step=None, progress=None, keep=None) -> tuple[list, float]:
        """Run until ``n_images`` images have been acquired and the last has arrived; returns (the
        servo's records, busy seconds).  ``self.ticks``: every command period."""
        t0 = time.perf_counter()
        n = 0
        while self._next_k < n_images or self._pending:
            t = n * self.dt
            self._acquire_due(t, n_images)
            reason, arrived = None, False
            for p in self._arrivals_due(t):
                arrived = True
                rec, reason = self._take(t, p)
                if rec is not None:
                    self.steps += 1
                    if on_step is not None:
                        on_step(rec)
                    keep_record(self.records, rec, keep)
                if progress is not None:
                    progress.update(1)
            if not arrived and (reason := self.watchdog.update(t, None)) is not None:
                self._hold(t, reason)
            self._send(t, reason)
            n += 1
        if not self.steps:  # every image dropped, frozen or stale: no step to summarise
            raise ValueError(f"no image of the {n_images} reached the servo (dropped, frozen or overtaken between "
                             "two commands: more steps, a higher [timing] command_rate_hz or fewer [faults])")
        return self.records, time.perf_counter() - t0

    def _acquire_due(self, t: float, n_images: int) -> None:
        """Acquire the frames due by ``t`` (at the robot's pose now), with their faults, and queue them."""
        while self._next_k < n_images and self._next_k * self.image_period <= t + 1e-9:
            k = self._next_k
            self._next_k += 1
            f = self.faults
            if k == 0:
                first = self.loop._next
                self.loop._next = None
                self._last_image = first.frame.image if first.frame is not None else None
                self._last_fid = frame_digest(self._last_image, 0)
                self._queue(_Pending(0.0, 0, t, self._last_fid, first=first))
                continue
            acq = self.loop.acquire(k)
            if f.dropped(k):
                continue
            frozen = f.frozen(k)  # the scanner sends its last image again
            image = self.loop.image_of(acq)
            if image is not None:
                image = self._last_image if frozen else f.image(k, image, self.loop.truth_of(acq))
                acq = self.loop.with_image(acq, image)
            fid = frame_digest(image, k) if (image is not None or not frozen) else self._last_fid
            self._last_image, self._last_fid = image, fid
            self._queue(_Pending(0.0, k, t, fid, acquired=acq), f.extra_latency_s(k))

    def _queue(self, p: _Pending, extra_s: float = 0.0) -> None:
        """Queue a frame: it arrives after the latency (fixed, jitter, spike), in order (FIFO)."""
        lat = self.timing.latency_s + self.timing.jitter_s * self.rng.random() + extra_s
        p.arrival_s = max(p.t_acq_s + lat, self._last_arrival)
        self._last_arrival = p.arrival_s
        self._pending.append(p)

    def _arrivals_due(self, t: float) -> list:
        due = [p for p in self._pending if p.arrival_s <= t + 1e-9]
        self._pending = self._pending[len(due):]
        return due

    def _take(self, t: float, p: _Pending):
        """A frame arrived at ``t``: frozen (not tracked), else measured, its faults, the gate, the
        watchdog, and the servo's step; (record or None, reason to hold or None)."""
        wd = self.watchdog
        if p.frame_id == wd.last_id or p.t_acq_s <= wd.last_stamp:
            return None, self._hold(t, wd.update(t, False, p.frame_id, p.t_acq_s))
        m = p.first if p.first is not None else self.loop.measured(p.k, p.acquired)
        s_px, points_m = self.faults.points(p.k, m.s_px, m.points_m, self.pixel_m)
        m = replace(m, s_px=s_px, points_m=points_m, t_s=p.t_acq_s, frame_id=p.frame_id,
                    robot_pose=self._first_pose if p.first is not None else self.loop.robot_pose_of(p.acquired))
        self._add_age(t - p.t_acq_s)
        jumped = self._gate(m)
        finite = all(x is None or np.all(np.isfinite(x)) for x in (m.s_px, m.points_m))
        reason = wd.update(t, finite and m.hold is None and jumped is None, p.frame_id, p.t_acq_s)
        if reason is not None or jumped is not None:
            return None, self._hold(t, reason or jumped)
        rec = self.loop.servo.step(m)
        self._accept(t, m, rec)
        return rec, None

    def _gate(self, m) -> str | None:
        """Why the tracked points are not trusted (one moved further from where the last accepted
        measurement and the commanded image motion since put it than the gate), or None."""
        if self._gate_ref is None or m.s_px is None:
            return None
        s_ref, pose_ref, armed, measured = self._gate_ref
        expected = self.loop.servo.expected_px(s_ref, pose_ref, m.robot_pose, m)
        if expected is None or not armed:  # the model cannot tell (yet): its last prediction was off
            return None
        apart = len(expected) == 2 and np.hypot(*(expected[0] - expected[1])) > 2 * GATE_PX  # else no identity
        if apart and np.all(np.isfinite(m.s_px)):
            straight = np.hypot(*(m.s_px - expected).T).sum()
            if np.hypot(*(m.s_px - expected[::-1]).T).sum() < straight:
                return "the two points swapped places (identities unsure): holding still"
        jump = np.hypot(*(m.s_px - expected).T)
        allowed = GATE_PX + GATE_MODEL_FRACTION * np.hypot(*(expected - s_ref).T)
        # a point whose reference was the tracker's prediction (coasting, lost, tentative, merged)
        # and is now measured on its echo has nothing to be judged by: its coasted position may
        # have drifted any distance from the echo (held still, the reference would never move)
        unjudged = [not measured[i] and m.states[i] in SERVO_STATES for i in range(len(jump))] \
            if len(measured) == len(m.states) == len(jump) else [False] * len(jump)
        bad = [i for i in range(len(jump)) if np.isfinite(jump[i]) and jump[i] > allowed[i] and not unjudged[i]]
        if not bad:
            return None
        i = bad[0]
        return (f"point {i + 1} jumped {jump[i]:.1f} px from where it was expected (gate {allowed[i]:.1f} px): "
                "identity unsure, holding still")

    def _accept(self, t: float, m, rec) -> None:
        """The servo stepped on ``m`` at ``t``: the new command target, the gate's reference."""
        twist = self.twist_of(rec)
        self._from, self._t_target = self._command(t), t
        self._target = np.zeros(6) if rec.stopped or twist is None else np.asarray(twist, dtype=np.float64)
        if m.s_px is not None and np.all(np.isfinite(m.s_px)):
            armed = False  # the gate is armed once the model predicted this measurement from the last one
            if self._gate_ref is not None:
                expected = self.loop.servo.expected_px(self._gate_ref[0], self._gate_ref[1], m.robot_pose, m)
                moved = float(np.max(np.hypot(*(expected - self._gate_ref[0]).T))) > GATE_ARM_MOTION_PX \
                    if expected is not None else False
                # a model from estimates (the probe's lines) is trusted once it predicted a motion; a
                # kinematic one (the instrument's) at once; either stays armed while it predicts right
                armed = (expected is not None and bool(np.all(np.hypot(*(m.s_px - expected).T) < GATE_PX))
                         and (moved or self._gate_ref[2] or not getattr(self.loop.servo, "gate_needs_motion", True)))
            self._gate_ref = (np.asarray(m.s_px, dtype=np.float64), m.robot_pose, armed,
                              tuple(st in SERVO_STATES for st in m.states))

    def _hold(self, t: float, reason: str) -> str:
        """Hold still from now: the command target is zero; the reason is logged."""
        self._target, self._from = np.zeros(6), np.zeros(6)
        if self._last_hold is None or self._last_hold.split(":")[0] != reason.split(":")[0]:  # one entry per kind of hold
            self._last_hold = reason
            if self.keep_history or len(self.holds) < HOLDS_LISTED:
                self.holds.append((t, reason))
        return reason

    def _add_age(self, age_s: float) -> None:
        """A measurement's feature age (s): into the running mean (an exact sum, Shewchuk's partials)
        and maximum, and the list with ``keep_history``."""
        if self.keep_history:
            self.ages.append(age_s)
        self._age_count += 1
        self._age_max = max(self._age_max, age_s)
        x, i = age_s, 0
        for y in self._age_partials:
            if abs(x) < abs(y):
                x, y = y, x
            hi = x + y
            lo = y - (hi - x)
            if lo:
                self._age_partials[i] = lo
                i += 1
            x = hi
        self._age_partials[i:] = [x]

    def _command(self, t: float) -> np.ndarray:
        """The twist wanted at ``t``: the newest command held, or interpolated toward it over one image period."""
        if self.timing.between_images == "hold":
            return self._target
        a = min(1.0, max(0.0, (t - self._t_target) / self.image_period))
        return self._from + a * (self._target - self._from)

    def _send(self, t: float, reason: str | None) -> None:
        """This command period: the wanted twist through the safety layer to the robot (or lost)."""
        want = np.zeros(6) if reason is not None else self._command(t)
        try:
            sent = saturate_twist(want, self.limits, self._sent, self.dt).twist
        except ValueError as exc:
            sent, reason = np.zeros(6), self._hold(t, f"safety: {exc}; holding still")
        lost = self.faults.command_lost()
        if not lost:
            self._exec, self._t_received = sent, t
        elif t - self._t_received >= ROBOT_COMMAND_TIMEOUT_S - 1e-9:
            self._exec = np.zeros(6)  # the robot's own timeout: it stops
        self._sent = sent
        self.loop.servo.actuate(self._exec, self.dt)
        blind = t - self.watchdog.last_valid_t if self.watchdog.last_valid_t is not None else 0.0
        self.command_periods += 1
        self.held_periods += bool(reason)
        self.executed.add(self._exec)
        if self.keep_history:
            self.ticks.append(Tick(t, sent, self._exec.copy(), reason, blind, lost))

    def timing_summary(self) -> dict:
        """The JSON figures of the run's time: rates, latency as measured, holds."""
        n = self._age_count
        mean, top = (math.fsum(self._age_partials) / n, self._age_max) if n else (0.0, 0.0)
        return {"image_rate_hz": 1.0 / self.image_period, "command_rate_hz": 1.0 / self.dt,
                "latency_s": self.timing.latency_s, "jitter_s": self.timing.jitter_s,
                "between_images": self.timing.between_images, "predict": self.timing.predict,
                "feature_age_s": {"mean": float(mean), "max": float(top)},
                "command_periods": self.command_periods, "held_periods": self.held_periods,
                "holds": [{"t_s": t, "reason": r} for t, r in self.holds[:HOLDS_LISTED]],
                "faults": dict(self.faults.counts)}


def timed_summary(summary: dict, runner, records: list | None = None) -> dict:
    """A run's JSON summary, for a timed run (``runner`` a :class:`TimedLoop`) with what the robot
    executed period by period (the speeds; ``saturated_commands`` stays the servo's count: that of
    ``records`` when given, else the summary's) and the run's time figures (``timing``)."""
    if not isinstance(runner, TimedLoop):
        return summary
    saturated = summary["saturated_commands"] if records is None else sum(bool(r.saturated) for r in records)
    summary.update(runner.executed.figures(runner.limits) | {"saturated_commands": saturated})
    summary["timing"] = runner.timing_summary()
    return summary
