"""The summary of an instrument-guidance run (``usvs servo instrument``'s result and ``--json``),
computed as the run goes: one record at a time; only the final band's errors are kept.

Converged (Vitrani et al. 2007, section IV): over the final band the 95th percentile of the
feature error stays within the scenario's tolerances plus the tracker's own jitter, and the loop
does not hold at the end.
"""
from __future__ import annotations

import numpy as np

from usvs.control.instrument import feature_error, features
from usvs.pipeline.servo.instrument import InstrumentStep
from usvs.pipeline.servo.instrument_scenario import InstrumentScenario
from usvs.pipeline.servo.loop import IdSwitches, SpeedStats

__all__ = ["InstrumentRunStats", "summarize_instrument_run", "DEFAULT_BAND_MAX_STEPS"]


def _true_features(r: InstrumentStep, fs: str) -> np.ndarray | None:
    """The features of a step's true jaw echoes, or None when a jaw is not seen."""
    if r.M_true is None or not np.all(np.isfinite(r.M_true)):
        return None
    return features(r.M_true, fs)


def _error_norms(e: np.ndarray, fs: str) -> tuple[float, float]:
    """(linear part in mm, inf when not measured; angle in rad, 0 for s1) of a feature error."""
    ang = 3 if fs == "s2" else None
    lin = [i for i in range(4) if i != ang]
    mm = float(np.linalg.norm(e[lin]) * 1e3) if np.all(np.isfinite(e[lin])) else float("inf")
    rad = float(abs(e[ang])) if ang is not None and np.isfinite(e[ang]) else 0.0
    return mm, rad


def _p95(pairs) -> dict:
    """95th percentiles of (mm, rad) pairs (a sequence of pairs or an (n, 2) array); inf when some
    step has no error (a jaw not seen, the loop held from the start)."""
    v = np.asarray(pairs, dtype=np.float64).reshape(-1, 2)

    def one(x):
        return float(np.percentile(x, 95)) if np.all(np.isfinite(x)) else float("inf")
    return {"mm": one(v[:, 0]), "rad": one(v[:, 1])}


def _tracking_figures(diff: np.ndarray, true_norms: np.ndarray, fs: str):
    """On tracked images, over the final band: the tracker's jitter and bias against the true
    echoes (``diff`` (m, 4): the tracked-minus-true feature differences of the band's steps that
    have both), and the band of the true echoes' error (``true_norms`` (m, 2): their (mm, rad)
    error norms); (None, None) where no step has both."""
    if not len(diff):
        return None, None
    bias = diff.mean(axis=0)
    if fs == "s2":  # the mean of a wrapped angle difference: about its circular mean
        bias[3] = float(np.arctan2(np.sin(diff[:, 3]).mean(), np.cos(diff[:, 3]).mean()))
    jitter = _p95([_error_norms(feature_error(d, bias, fs), fs) for d in diff])
    bias_mm, bias_rad = _error_norms(bias, fs)
    tracking = {"jitter_mm": jitter["mm"], "jitter_rad": jitter["rad"], "bias_mm": bias_mm, "bias_rad": bias_rad,
                "over_steps": len(diff)}
    return tracking, _p95(true_norms)


#: without ``band_steps`` the final band is the last 10 % of the run, at most this many steps (the
#: 10 % of the former 200,000-step limit: every run possible before keeps its figures)
DEFAULT_BAND_MAX_STEPS = 20_000


class InstrumentRunStats:
    """The running figures of an instrument run (what :func:`summarize_instrument_run` reports), fed
    one record at a time (:meth:`add`, a loop's sink).  Memory does not grow with the run: the final
    band's figures (95th percentiles, the tracker's bias) keep the last steps' error norms and
    differences only (``band_steps``, or the last 10 % of ``planned_steps``, at most
    :data:`DEFAULT_BAND_MAX_STEPS`).

    Parameters
    ----------
    sc : InstrumentScenario
        The scenario the servo ran (features, band, thresholds).
    source : str
        ``ideal`` or ``images`` (the tracker's figures).
    planned_steps : int
        The iterations the run may take at most (the band's length without ``band_steps``).
    """

    def __init__(self, sc: InstrumentScenario, source: str, planned_steps: int):
        self.sc, self.source = sc, source
        cap = sc.band_steps if sc.band_steps > 0 else min(max(planned_steps // 10, 1), DEFAULT_BAND_MAX_STEPS)
        # the last steps, a ring of rows: error norms (mm, rad), tracked - true (4; NaN: not both), true norms (2)
        self._tail = np.empty((cap, 8))
        self.count, self.last = 0, None
        self.min_delta = self.delta_start = self.fulcrum_max = None
        self.lost_frames = self.stopped_steps = 0
        self.first_stop, self.stop_merged = None, False
        self.ids, self.speeds = IdSwitches(), SpeedStats()

    def add(self, r: InstrumentStep) -> None:
        """One iteration's record."""
        fs = self.sc.features
        self.count += 1
        self.last = (r.error, r.stopped)
        tracked = self._tracked(r) if self.source == "images" else None
        row = (*_error_norms(r.error, fs), *(np.full(6, np.nan) if tracked is None else (*tracked[0], *tracked[1])))
        self._tail[(self.count - 1) % len(self._tail)] = row
        if np.isfinite(r.delta):
            self.delta_start = r.delta if self.delta_start is None else self.delta_start
            self.min_delta = r.delta if self.min_delta is None or r.delta < self.min_delta else self.min_delta
        if self.fulcrum_max is None or r.fulcrum_error_m > self.fulcrum_max:
            self.fulcrum_max = r.fulcrum_error_m
        self.lost_frames += bool(r.lost)
        if r.stopped:
            self.stopped_steps += 1
            self.first_stop = r.stopped if self.first_stop is None else self.first_stop
            self.stop_merged = self.stop_merged or "merged" in r.stopped
        self.ids.add(r.s_px, r.true_px, r.states)
        self.speeds.add(r.twist if r.twist is not None else np.zeros(6), r.saturated)

    log_instrument_step = add  # a sink of the loop (Tee, run_instrument_servo)

    def _tracked(self, r: InstrumentStep):
        """(tracked - true features, the true echoes' error norms) of a step, or None without both."""
        if not np.all(np.isfinite(r.s)):
            return None
        st = _true_features(r, self.sc.features)
        if st is None:
            return None
        fs = self.sc.features
        return feature_error(r.s, st, fs), _error_norms(feature_error(st, r.s_d, fs), fs)

    def band(self) -> tuple[dict, dict | None, dict | None]:
        """The final band's figures: (band, tracking, band_true), see :func:`summarize_instrument_run`."""
        n_band = self.sc.band_steps if self.sc.band_steps > 0 else max(self.count // 10, 1)
        cap = len(self._tail)
        n = min(n_band, self.count, cap)
        tail = self._tail[(np.arange(n) + self.count - n) % cap]  # in order, oldest first
        band = _p95(tail[:, :2]) | {"over_last_steps": n}
        if self.source != "images":
            return band, None, None
        tracked = tail[~np.isnan(tail[:, 2])]
        return (band, *_tracking_figures(tracked[:, 2:6], tracked[:, 6:], self.sc.features))

    def summary(self, busy_s: float, render_seed=None, render_s: float = 0.0) -> dict:
        """The JSON summary (see :func:`summarize_instrument_run`); ValueError before any record."""
        if self.last is None:
            raise ValueError("an instrument run of no step has no summary")
        sc, fs, n = self.sc, self.sc.features, self.count
        final_mm, final_rad = _error_norms(self.last[0], fs)
        band, tracking, band_true = self.band()
        allow_mm, allow_rad = sc.converge_m * 1e3, sc.converge_rad
        if tracking is not None:
            allow_mm, allow_rad = allow_mm + tracking["jitter_mm"], allow_rad + tracking["jitter_rad"]
        md = self.min_delta
        return {
            "scenario": sc.name, "features": fs, "source": self.source, "gain_adaptation": sc.gain_adaptation,
            "fulcrum": sc.fulcrum, "robot_integration_hz": sc.robot_integration_hz, "render_seed": render_seed,
            "steps": n,
            "converged": bool(self.last[1] is None and band["mm"] <= allow_mm and band["rad"] <= allow_rad),
            "final_error": {"mm": final_mm, "rad": final_rad},
            "band": band, "band_allowed": {"mm": allow_mm, "rad": allow_rad},
            "band_true": band_true, "tracking": tracking,
            "min_delta_mm": float(md * 1e3) if md is not None else None,
            "delta_start_mm": float(self.delta_start * 1e3) if md is not None else None,
            "points_merged": bool(md is not None and md < sc.merge_below_m) or self.stop_merged,
            "fulcrum_error_max_mm": float(self.fulcrum_max * 1e3),
            "loop_hz": n / busy_s if busy_s > 0 else None,
            # without the simulated scanner's rendering: tracking, control and the robot, what a real loop runs
            "controller_hz": n / (busy_s - render_s) if busy_s - render_s > 0 else None,
            "lost_frames": self.lost_frames,
            "id_switches": self.ids.switches,
            "stopped_reason": self.first_stop, "stopped_steps": self.stopped_steps,
            **self.speeds.figures(sc.safety),
        }


def summarize_instrument_run(recs: list, sc: InstrumentScenario, source: str, render_seed, busy_s: float,
                             render_s: float = 0.0) -> dict:
    """Results of a run from its records (:class:`InstrumentRunStats` fed ``recs``).  Converged: not
    held still at the end, and over the final band (the last ``band_steps``; without them the last
    10 % of the run, at most :data:`DEFAULT_BAND_MAX_STEPS`) the 95th percentile of the error stays
    within ``converge_mm`` / ``converge_rad``.  On tracked images the loop can hold its measured
    error no closer than the tracker's own jitter, so the criterion there is ``converge + jitter``:
    jitter the 95th percentile, over the same steps, of the tracked-minus-true feature difference
    with its mean (the steady localisation bias) removed.  The band on the true echoes
    (``band_true``) and that bias are reported too.  ``busy_s``: the loop's wall time, ``render_s``
    of it the rendering (s)."""
    stats = InstrumentRunStats(sc, source, len(recs))
    for r in recs:
        stats.add(r)
    return stats.summary(busy_s, render_seed, render_s)
