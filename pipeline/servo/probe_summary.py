"""The summary of a probe-guidance run (``usvs servo probe``'s result and ``--json``), computed as
the run goes: one record at a time, none kept (memory flat in the number of steps).

Converged: the tracked *and* the true crossings within ``CONVERGED_PX`` of their targets, theta-u
within ``CONVERGED_THETA_U_DEG`` and the loop not holding at the end (Krupa & Chaumette 2006, section 5).
"""
from __future__ import annotations

import numpy as np

from usvs.pipeline.servo.loop import IdSwitches, SpeedStats
from usvs.pipeline.servo.probe import (CONVERGED_PX, CONVERGED_THETA_U_DEG, REACHED_PX, WAITING_FOR_LINES,
                                       StepRecord)
from usvs.pipeline.servo.probe_scenario import ProbeServoScenario

__all__ = ["ProbeRunStats", "summarize_probe_run"]


class ProbeRunStats:
    """The running figures of a probe run (what :func:`summarize_probe_run` reports), fed one
    record at a time (:meth:`add`, a loop's sink): memory does not grow with the run.

    Parameters
    ----------
    sc : ProbeServoScenario
        The scenario the servo ran (its targets, safety limits).
    true_dirs : ndarray (n, 3)
        The true line directions (F_0, unit).
    """

    #: the records (0-based, in order) whose line directions the summary scores: after 2 and after 10
    SCORED = {1: "after_2", 9: "after_10"}

    def __init__(self, sc: ProbeServoScenario, true_dirs):
        self.sc, self.true_dirs = sc, np.asarray(true_dirs, dtype=np.float64)
        self.count, self.last, self.reached_5px = 0, None, None
        self.dir_err = {name: None for name in self.SCORED.values()}
        self.stopped_steps, self.lost_frames, self.last_stop = 0, 0, None
        self.ids, self.speeds = IdSwitches(), SpeedStats()

    def add(self, r: StepRecord) -> None:
        """One iteration's record."""
        if self.count in self.SCORED and np.any(r.u0_hat):
            self.dir_err[self.SCORED[self.count]] = [float(np.degrees(np.arccos(np.clip(abs(a @ b), -1.0, 1.0))))
                                                     for a, b in zip(r.u0_hat, self.true_dirs)]
        self.count += 1
        self.last = _final_fields(r)
        if self.reached_5px is None and r.error_px < REACHED_PX:
            self.reached_5px = r.k
        if r.stopped:
            self.stopped_steps += 1
            self.lost_frames += r.stopped != WAITING_FOR_LINES  # a wait for the lines loses no frame
            self.last_stop = r.stopped
        self.ids.add(r.s_px, r.true_px, r.states)
        self.speeds.add(r.v, r.saturated)

    log_probe_step = add  # a sink of the loop (Tee, run_probe_servo)

    def summary(self, features: str, robot: str, render_seed, pair_fits: dict, busy_s: float) -> dict:
        """The JSON summary (``busy_s``: the loop's own wall time, s); ValueError before any record."""
        if self.last is None:
            raise ValueError("a probe run of no step has no summary")
        sc, last = self.sc, self.last

        def final(px):  # the largest coordinate error at the end (px), inf when not measured
            return float(np.max(np.abs(px - sc.target_px))) if np.all(np.isfinite(px)) else float("inf")

        # the simulator knows where the crossings really are: a loop that reaches its target on
        # tracked points that are not the crossings has not converged
        final_px, final_true_px = final(last.s_px), final(last.true_px)
        return {
            "scenario": sc.name, "features": features, "robot": robot,
            "robot_integration_hz": sc.robot_integration_hz if robot != "none" else None,
            "render_seed": render_seed, "steps": self.count,
            "converged": bool(final_px <= CONVERGED_PX and final_true_px <= CONVERGED_PX
                              and last.theta_u_deg <= CONVERGED_THETA_U_DEG and not last.stopped),
            "final_error_px": final_px, "final_true_error_px": final_true_px,
            "iterations_to_5px": self.reached_5px,
            "theta_u_final_deg": last.theta_u_deg, "theta_u_true_final_deg": last.theta_u_true_deg,
            "line_direction_error_deg": dict(self.dir_err),
            "loop_hz": self.count / busy_s if busy_s > 0 else None,
            "lost_frames": self.lost_frames,
            "id_switches": self.ids.switches,
            "stopped_reason": self.last_stop, "stopped_steps": self.stopped_steps,
            # frames the pair near the join was measured by the two-template fit (tried, taken)
            "pair_fits": pair_fits,
            **self.speeds.figures(sc.safety),
        }


def _final_fields(r: StepRecord) -> StepRecord:
    """What the summary reads of the last record: the record without its image, estimates and poses."""
    return StepRecord(r.k, r.s_px, r.true_px, r.error_px, r.theta_u_deg, r.theta_u_true_deg, r.v, r.u0_hat,
                      r.u_s_hat, r.rank, r.secondary, r.states, r.stopped)


def summarize_probe_run(recs: list, sc: ProbeServoScenario, features: str, robot: str, render_seed, true_dirs,
                        pair_fits: dict, busy_s: float) -> dict:
    """The JSON summary of a probe run from its records (``true_dirs``: (n, 3) the true line
    directions; ``busy_s``: the loop's own wall time, s): :class:`ProbeRunStats` fed ``recs``."""
    stats = ProbeRunStats(sc, true_dirs)
    for r in recs:
        stats.add(r)
    return stats.summary(features, robot, render_seed, pair_fits, busy_s)
