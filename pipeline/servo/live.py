"""The servo loops closed on a live scanner, and the simulated scanner and robot that serve one.

:class:`LiveProbeLoop` and :class:`LiveInstrumentLoop` are :class:`~usvs.pipeline.servo.loop.ClosedLoop`
s whose measurement is the newest image received from a source (:class:`usvs.pipeline.io.igtl.IgtlSource`:
``usvs serve``, a PLUS Server) with the pose that came with it, tracked by the same sensors as the
simulated loops on images (:class:`~usvs.pipeline.servo.probe_sensing.ImageSensor`,
:class:`~usvs.pipeline.servo.instrument_sensing.JawImageSensor`).  After each step the command goes
back (:class:`Command`: the commanded pose, the twist).  A
:class:`~usvs.control.safety.Watchdog` decides, from the arrivals, whether the loop holds still: no
image for its timeout (a stalled stream), the same image again (a frozen one), a lost link.  A lost
link is reconnected (the source's bounded retries); when that fails the run ends (:class:`LinkGaveUp`).

:class:`ProbeScanner` and :class:`InstrumentScanner` are what ``usvs serve`` simulates: the world of
the simulated loops (:class:`~usvs.pipeline.servo.probe_sensing.ProbeWorld`,
:class:`~usvs.pipeline.servo.instrument_sensing.InstrumentWorld`) and a position-controlled robot that
reaches each commanded pose by the next frame.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np
import pinocchio as pin

from usvs.control import metric_from_pixel
from usvs.control.safety import Watchdog
from usvs.pipeline.servo.instrument import InstrumentServo
from usvs.pipeline.servo.instrument_sensing import InstrumentWorld, JawImageSensor
from usvs.pipeline.servo.loop import ClosedLoop, Measurement, keep_record
from usvs.pipeline.servo.probe import ProbeServo
from usvs.pipeline.servo.probe_sensing import ImageSensor, ProbeWorld
from usvs.pipeline.servo.timing import frame_digest

__all__ = ["Command", "LinkGaveUp", "LiveProbeLoop", "LiveInstrumentLoop", "LiveRunStats", "ProbeScanner",
           "InstrumentScanner", "SimulatedFrame", "latency_figures"]


class LinkGaveUp(ConnectionError):
    """The link was lost and could not be reconnected within the source's retries."""


@dataclass
class Command:
    """What the loop sends back after a step.

    Attributes
    ----------
    seq : int
        The command's number (the step index).
    task : str
        ``probe`` or ``instrument``.
    pose_m : ndarray (4, 4)
        The commanded pose in F_0 (translation in m): the probe holder ``^0T_n`` or the
        instrument frame ``F_I``.
    twist : dict
        The command as velocities: ``{"v_probe": [v; w]}`` (m/s, rad/s, in F_s) or ``{"u": [w_y,
        d_dot, w_x, w_z], "u_T": [...]}`` (rad/s, m/s; Vitrani et al. eq. 5, 19).
    period_s : float
        The period the twist is held for.
    image_timestamp_s : float
        The acquisition time of the image it answers.
    held : str or None
        Why the loop holds still (a zero twist; the pose is the measured one), or None.
    tracked_px : ndarray (n, 2) or None
        The tracked points of the image (px).
    """

    seq: int
    task: str
    pose_m: np.ndarray
    twist: dict
    period_s: float
    image_timestamp_s: float
    held: str | None
    tracked_px: np.ndarray | None


def latency_figures(values_s) -> dict | None:
    """Median, 95th percentile and maximum (ms) of latencies in s, with their count; None if empty."""
    v = np.asarray(values_s, dtype=np.float64) * 1e3
    if v.size == 0:
        return None
    return {"median_ms": float(np.median(v)), "p95_ms": float(np.percentile(v, 95)), "max_ms": float(v.max()),
            "min_ms": float(v.min()), "count": int(v.size)}


class _LiveLoop(ClosedLoop):
    """What both live loops share: waiting for images, the watchdog, reconnecting, the link's figures."""

    task = ""

    def _init_link(self, source, watchdog_timeout_s: float, notify):
        self.source = source
        self.watchdog = Watchdog(watchdog_timeout_s)
        self.notify = notify or (lambda message: None)
        self._seen = 0
        self.frame = None  # the newest frame taken
        self.latencies_s, self.processing_s = [], []
        self.held_steps, self.holds = 0, []
        self.gave_up = None
        self._last_seq = None  # the last command sent
        self._no_image = False  # this step had no image (stalled, link lost)
        self.imageless = set()  # the steps that had none (held still)
        self.steps_run = _StepFigures()  # the steps run so far, counted as they ran

    def _first_frame(self):
        """Wait for the first image (the tracker's seeds come with it); ConnectionError if none."""
        deadline = time.monotonic() + max(10 * self.watchdog.timeout_s, 5.0)
        while time.monotonic() < deadline:
            frame, self._seen = self.source.next_frame(self._seen, self.watchdog.timeout_s)
            if frame is not None:
                self._take(frame)
                return frame
        raise ConnectionError(f"{self.source.url}: connected, but no image arrived")

    def _take(self, frame):
        self.frame = frame
        self.latencies_s.append(frame.latency_s)

    def _await_frame(self):
        """The next image within the watchdog's timeout, or None (stalled, or the link was lost
        and reconnected: the loop holds still this step); LinkGaveUp when it cannot reconnect."""
        deadline = time.monotonic() + self.watchdog.timeout_s
        try:
            while True:
                frame, self._seen = self.source.next_frame(self._seen, max(deadline - time.monotonic(), 0.0))
                if frame is None or self._shows_last_command(frame):
                    break
        except ConnectionError as exc:
            self._link_lost(str(exc))
            return None
        if frame is not None:
            self._take(frame)
        return frame

    def _shows_last_command(self, frame) -> bool:
        """The frame was acquired after the server applied the loop's last command (its FrameInfo
        says so), or the server does not say (a PLUS Server: the newest frame is taken)."""
        applied = frame.info.get("command")
        return not isinstance(applied, int) or self._last_seq is None or applied >= self._last_seq

    def _link_lost(self, why: str):
        self.watchdog.update(time.time(), None, link_ok=False)
        self.notify(f"link lost at step {self.servo.k} ({why}): holding still, reconnecting")
        if not self.source.reconnect():
            self.gave_up = f"link lost ({why}); no reconnection after {self.source.retries} attempts"
            self.notify(f"{self.gave_up}: the loop stops, holding still")
            return
        self._seen, self._last_seq = 0, None
        self.notify(f"reconnected to {self.source.url} at step {self.servo.k}")

    def _verdict(self, frame, features_ok: bool) -> str | None:
        """The watchdog's reason to hold on this arrival (None: no image arrived, the timeout runs)."""
        if frame is None:
            return self.watchdog.update(time.time(), None, link_ok=self.source.connected)
        return self.watchdog.update(time.time(), features_ok, frame_digest(frame.image), frame.timestamp_s)

    def step(self):
        """One iteration: the newest image measured, the servo's step, the command sent back."""
        pending = self.servo._motion_px  # the image motion the last command should cause
        self._no_image = False
        rec = super().step()
        if self._no_image:  # held without an image: the last command's motion is still to be seen
            self.servo._motion_px = pending
            self.imageless.add(rec.k)
        self.steps_run.add(rec, self._command_vector(rec))
        if rec.stopped:
            self.held_steps += 1
            if not self.holds or self.holds[-1] != rec.stopped:
                self.holds.append(rec.stopped)
        if self.frame is not None and self.source.connected:
            try:
                self.source.send_command(self._command(rec), self.frame)
                self._last_seq = rec.k
                self.processing_s.append(time.time() - self.frame.received_s)
            except ConnectionError:
                pass  # the next wait sees the lost link
        return rec

    def run(self, n_steps: int, on_step=None, progress=None, keep=None) -> tuple[list, float]:
        """Run up to ``n_steps`` iterations (fewer when the link is given up); (records, wall s).
        ``on_step``, ``keep``: as :func:`~usvs.pipeline.servo.loop.run_loop`'s (``keep=False``: none kept)."""
        kept, t0 = [], time.perf_counter()

        def sink(rec):
            keep_record(kept, rec, keep)
            if on_step is not None:
                on_step(rec)
            if self.gave_up:  # this step held still; no link to go on with
                raise LinkGaveUp(self.gave_up)
        try:
            super().run(n_steps, sink, progress)
        except LinkGaveUp:
            pass
        return kept, time.perf_counter() - t0

    def link_summary(self, wall_s: float, records: list | None = None) -> dict:
        """The link's figures: images, latencies, holds, reconnections (the summary's ``link``);
        ``max_command_while_held``: the largest command norm of a held step (0: it held still),
        over ``records`` (default: every step this loop ran, counted as it ran)."""
        src, steps = self.source, self.steps_run
        if records is not None:
            steps = _StepFigures()
            for r in records:
                steps.add(r, self._command_vector(r))
        return {"source": src.url, "images_received": len(self.latencies_s),
                "iterations_per_s": steps.count / wall_s if wall_s > 0 else None,
                "max_command_while_held": steps.max_command_held,
                "held_at_end": steps.held_at_end,
                "image_latency": latency_figures(self.latencies_s),
                "processing": latency_figures(self.processing_s),
                "command_round_trip": latency_figures(src.round_trips_s),
                "command_to_image": latency_figures(src.command_to_image_s),
                "held_steps": self.held_steps, "steps_without_image": len(self.imageless), "hold_reasons": self.holds[-5:], "drops": src.drops,
                "reconnects": src.reconnects, "gave_up": self.gave_up}


class _StepFigures:
    """What a live run's link figures count of its steps: how many, the largest command norm of a
    held one, whether the last one held."""

    def __init__(self):
        self.count, self.max_command_held, self.held_at_end = 0, 0.0, False

    def add(self, rec, command) -> None:
        self.count += 1
        self.held_at_end = bool(rec.stopped)
        if rec.stopped:
            self.max_command_held = max(self.max_command_held, float(np.linalg.norm(command)))


class LiveRunStats:
    """A live run's running task figures (a sink of :meth:`_LiveLoop.run`): the task's summary
    (``make_stats()``: a :class:`~usvs.pipeline.servo.probe_summary.ProbeRunStats` or
    :class:`~usvs.pipeline.servo.instrument_summary.InstrumentRunStats`) over the steps that had an image,
    and over every step for a run where none had."""

    def __init__(self, loop, make_stats):
        self.loop, self.measured, self.every = loop, make_stats(), make_stats()

    def add(self, rec) -> None:
        self.every.add(rec)
        if rec.k not in self.loop.imageless:  # the others held still without a measurement
            self.measured.add(rec)

    @property
    def task(self):
        """The task's figures the summary reports."""
        return self.measured if self.measured.count else self.every


def _se3(M) -> pin.SE3:
    """A 4 x 4 pose (m) received in float32 as a pinocchio SE3, its rotation re-orthonormalised."""
    M = np.asarray(M, dtype=np.float64)
    U, _, Vt = np.linalg.svd(M[:3, :3])
    return pin.SE3(U @ Vt, M[:3, 3].copy())


def _check_image(frame, probe, url: str) -> None:
    """The received image has the scenario's probe's size; ValueError naming both otherwise."""
    if frame.image.shape != (probe.height_px, probe.width_px):
        raise ValueError(f"{url}: image of {frame.image.shape[1]} x {frame.image.shape[0]} px, the scenario's probe "
                         f"has {probe.width_px} x {probe.height_px} px")


def _seeds(frame, n: int, url: str) -> np.ndarray:
    """The tracker's seeds (n, 2) px from the first frame's POINT list; ValueError if there are none."""
    seeds = frame.points_px()
    if seeds is None or len(seeds) != n or not np.all(np.isfinite(seeds)):
        raise ValueError(f"{url}: the first image came without {n} seed points (a POINT list named TruthPoints "
                         "or Seeds, in Reference mm: click them in 3D Slicer and send them): nothing to seed the "
                         "tracker with")
    return seeds


class LiveProbeLoop(_LiveLoop):
    """The probe loop (Krupa & Chaumette 2006) closed on a live source's images and probe poses.

    Parameters
    ----------
    sc : ProbeServoScenario
        The task and the assumed calibration; its render scene declares the probe (image size,
        PSF) and the number of strings.
    source : IgtlSource
        Connected; gives frames with ``ProbeToReference`` (``^0T_n``) and, with the first, the seeds.
    watchdog_timeout_s : float, optional
        Longest time without valid features before the loop holds still (s); default the
        scenario's ``[safety] watchdog_timeout_s``.
    notify : callable, optional
        Called with each message about the link (lost, reconnected).
    """

    task = "probe"

    def __init__(self, sc, source, watchdog_timeout_s: float | None = None, notify=None):
        self._init_link(source, watchdog_timeout_s or sc.safety.watchdog_timeout_s, notify)
        rs = sc.render_scenario()
        self.probe = replace(rs.probe, pixel_size_m=tuple(sc.pixel_assumed_m))
        self.n = len(rs.scene.reflectors)
        first = self._first_frame()
        _check_image(first, self.probe, source.url)
        self.servo = ProbeServo(sc, self.probe, self.n, soft_start=True)
        self.sensor = ImageSensor(first.image, _seeds(first, self.n, source.url))
        self.start(self._measured(first))

    def measure(self, k: int) -> Measurement:
        """The newest image's measurement, or a hold (no image in time, the link lost)."""
        frame = self._await_frame()
        if frame is None:
            self._no_image = True
            return Measurement(k, np.full((self.n, 2), np.nan), ("missing",) * self.n, self._verdict(None, False))
        return self._measured(frame)

    def _measured(self, frame) -> Measurement:
        """Track the crossings in ``frame``, the servo's end effector set to its pose."""
        k, pose = self.servo.k, frame.pose_m("probe")
        if pose is not None:
            self.servo.wMn = _se3(pose)
        m = self.sensor.measure(k, frame.image, self.servo.prediction())
        ok = pose is not None and m.hold is None and bool(np.all(np.isfinite(m.s_px)))
        hold = m.hold or self._verdict(frame, ok) or (None if pose is not None else "no probe pose with the image")
        return replace(m, hold=hold, true_px=frame.truth_px(), t_s=frame.timestamp_s)

    @staticmethod
    def _command_vector(rec) -> np.ndarray:
        return rec.v

    def _command(self, rec) -> Command:
        return Command(rec.k, self.task, self.servo.wMn.homogeneous, {"v_probe": rec.v.tolist()},
                       self.servo.sc.period_s, self.frame.timestamp_s, rec.stopped, rec.s_px)


class LiveInstrumentLoop(_LiveLoop):
    """The instrument loop (Vitrani et al. 2007) closed on a live source's images and poses.

    Parameters
    ----------
    sc : InstrumentScenario
    source : IgtlSource
        Connected; gives frames with ``ToolToReference`` (``F_I``), ``ProbeToReference``
        (``^0T_P``, optional: default the scenario's) and, with the first, the two jaws' seeds.
    features_set, gain_adaptation, fulcrum : optional
        Overrides of the scenario's (:class:`~usvs.pipeline.servo.instrument.InstrumentServo`).
    watchdog_timeout_s, notify
        As :class:`LiveProbeLoop`.
    """

    task = "instrument"

    def __init__(self, sc, source, features_set=None, gain_adaptation=None, fulcrum=None,
                 watchdog_timeout_s: float | None = None, notify=None):
        self._init_link(source, watchdog_timeout_s or sc.safety.watchdog_timeout_s, notify)
        self.probe = sc.render_scenario().probe
        self.servo = InstrumentServo(sc, features_set, gain_adaptation, fulcrum,
                                     image_geometry=(self.probe.center_px, self.probe.pixel_size_m))
        self.sensor = JawImageSensor(self.in_plane)
        first = self._first_frame()
        _check_image(first, self.probe, source.url)
        self.sensor.seed(first.image, _seeds(first, 2, source.url))
        m = self.start(self._measured(first))
        if m.hold is None:
            self.servo.anchor_targets(m.points_m)  # the image targets are clicked on the first image

    def in_plane(self, px: np.ndarray) -> np.ndarray:
        """(n, 3) image-plane points in F_P (m) at pixels ``px`` (n, 2), the scenario's pixel size."""
        xy = metric_from_pixel(np.asarray(px).reshape(-1, 2), self.probe.center_px, self.probe.pixel_size_m)
        return np.column_stack([xy, np.zeros(len(xy))])

    def measure(self, k: int) -> Measurement:
        """The newest image's measurement, or a hold (no image in time, the link lost)."""
        frame = self._await_frame()
        if frame is None:
            self._no_image = True
            return Measurement(k, np.full((2, 2), np.nan), (), self._verdict(None, False))
        return self._measured(frame)

    def _measured(self, frame) -> Measurement:
        """Track the jaws in ``frame``, the servo's robot set to the received instrument pose."""
        k, wMi, wMp = self.servo.k, frame.pose_m("instrument"), frame.pose_m("probe")
        why = None if wMi is not None else "no instrument pose with the image"
        if wMi is not None:
            try:
                self.servo.robot.q = self.servo.robot.inverse_kinematics(_se3(wMi), self.servo.robot.q)
            except ValueError as exc:
                why = f"received instrument pose: {exc}"
        m = self.sensor.measure(k, frame.image, self.servo.prediction())
        ok = why is None and m.hold is None and bool(np.all(np.isfinite(m.s_px)))
        hold = m.hold or self._verdict(frame, ok) or why
        truth = frame.truth_px()
        return replace(m, hold=hold, true_px=truth, true_points_m=None if truth is None else self.in_plane(truth),
                       probe_pose=None if wMp is None else _se3(wMp), t_s=frame.timestamp_s)

    @staticmethod
    def _command_vector(rec) -> np.ndarray:
        return np.concatenate([rec.u, rec.u_T])

    def _command(self, rec) -> Command:
        return Command(rec.k, self.task, self.servo.robot.placement().homogeneous,
                       {"u": rec.u.tolist(), "u_T": rec.u_T.tolist()}, self.servo.sc.period_s,
                       self.frame.timestamp_s, rec.stopped, rec.s_px)


@dataclass
class SimulatedFrame:
    """One frame of the simulated scanner: the image, the image plane's pose ``^0T_s`` (4 x 4, m),
    the poses it streams by task (4 x 4, m), the true feature points (n, 2) px (NaN: not seen) and
    the image geometry (centre px, pixel size m)."""

    image: np.ndarray
    wMs: np.ndarray
    poses_m: dict
    truth_px: np.ndarray
    center_px: tuple
    pixel_size_m: tuple


class ProbeScanner:
    """The simulated scanner on a robot for ``usvs serve --task probe``: the probe loop's world
    (true calibration, rendered frames) and a holder that reaches each commanded ``^0T_n``."""

    task = "probe"

    def __init__(self, sc):
        self.sc = sc
        self.world = ProbeWorld(sc, images=True)
        self.wMn = sc.start * sc.nMs_true.inverse()

    def acquire(self, k: int) -> SimulatedFrame:
        """Frame ``k`` at the holder's pose now."""
        wMs = self.world.true_pose(self.wMn)
        frame, truth = self.world.acquire(wMs, k)
        p = self.world.probe
        return SimulatedFrame(frame.image, wMs.homogeneous, {"probe": self.wMn.homogeneous}, truth, p.center_px,
                              p.pixel_size_m)

    def command(self, pose_m) -> None:
        """Move the holder to the commanded pose ``^0T_n`` (4 x 4, m) by the next frame."""
        self.wMn = _se3(pose_m)


class InstrumentScanner:
    """The simulated scanner and instrument robot for ``usvs serve --task instrument``: the
    instrument loop's world (probe motion, rendered jaws) and a tool that reaches each commanded ``F_I``."""

    task = "instrument"

    def __init__(self, sc):
        self.sc = sc
        self.world = InstrumentWorld(sc, images=True)
        start = sc.start_pose()
        self.wMi = sc.wMp * pin.SE3(start.R, start.apex)

    def acquire(self, k: int) -> SimulatedFrame:
        """Frame ``k``: the probe where the motion has it, the instrument where the robot holds it."""
        wMp = self.world.probe_pose(k)
        pMi = wMp.inverse() * self.wMi
        depth = float((pMi.translation - self.sc.trocar_p) @ pMi.rotation[:, 2])  # apex back to the trocar
        frame, truth = self.world.render(k, wMp, self.wMi, depth)
        p = self.world.probe
        poses = {"probe": wMp.homogeneous, "instrument": self.wMi.homogeneous}
        return SimulatedFrame(frame.image, wMp.homogeneous, poses, truth, p.center_px, p.pixel_size_m)

    def command(self, pose_m) -> None:
        """Move the instrument to the commanded ``F_I`` (4 x 4, m) by the next frame."""
        self.wMi = _se3(pose_m)
