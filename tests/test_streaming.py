"""Step records streamed to their sinks, not kept (issue 23): the running summaries against the
list-based ones they replaced, memory flat in the number of steps, the plots' bounded history."""
from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
import threading
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pinocchio as pin

from usvs.control.instrument import feature_error, features
from usvs.pipeline.cli import main
from usvs.pipeline.io.history import DecimatedSeries, InstrumentPlotHistory, ProbePlotHistory
from usvs.pipeline.io.plots import write_instrument_plots, write_probe_plots
from usvs.pipeline.servo.instrument import load_instrument_scenario, run_instrument_servo
from usvs.pipeline.servo.instrument_summary import summarize_instrument_run
from usvs.pipeline.servo.loop import command_speeds, count_id_switches, run_loop
from usvs.pipeline.servo.probe import StepRecord, load_probe_scenario, run_probe_servo
from usvs.pipeline.servo.probe_summary import ProbeRunStats
from usvs.pipeline.servo.probe_scenario import MAX_STEPS

INTERRUPTED_MESSAGE = "usvs: interrupted; everything written so far is kept"


# --- the list-based summaries as they were before streaming: the reference ------------------------

def _list_probe_summary(recs, sc, true_dirs) -> dict:
    """The figures of ``summarize_probe_run`` computed from the whole list, as before streaming."""
    last = recs[-1]

    def final(px):
        return float(np.max(np.abs(px - sc.target_px))) if np.all(np.isfinite(px)) else float("inf")

    def dir_err(k):
        if k >= len(recs) or not np.any(recs[k].u0_hat):
            return None
        return [float(np.degrees(np.arccos(np.clip(abs(a @ b), -1.0, 1.0)))) for a, b in zip(recs[k].u0_hat, true_dirs)]

    stops = [r.stopped for r in recs if r.stopped]
    return {"steps": len(recs), "final_error_px": final(last.s_px), "final_true_error_px": final(last.true_px),
            "iterations_to_5px": next((r.k for r in recs if r.error_px < 5.0), None),
            "theta_u_final_deg": last.theta_u_deg, "line_direction_error_deg": {"after_2": dir_err(1), "after_10": dir_err(9)},
            "lost_frames": sum(1 for r in stops if not r.startswith("line directions known from one")),
            "id_switches": count_id_switches((r.s_px, r.true_px, r.states) for r in recs),
            "stopped_reason": stops[-1] if stops else None, "stopped_steps": len(stops),
            **command_speeds([r.v for r in recs], [r.saturated for r in recs], sc.safety)}


def _norms(e, fs):
    lin = [0, 1, 2] if fs == "s2" else [0, 1, 2, 3]
    mm = float(np.linalg.norm(e[lin]) * 1e3) if np.all(np.isfinite(e[lin])) else float("inf")
    return mm, (float(abs(e[3])) if fs == "s2" and np.isfinite(e[3]) else 0.0)


def _p95(pairs):
    def one(v):
        return float(np.percentile(v, 95)) if np.all(np.isfinite(v)) else float("inf")
    return {"mm": one([t[0] for t in pairs]), "rad": one([t[1] for t in pairs])}


def _list_instrument_summary(recs, sc) -> dict:
    """The band, tracking and run figures of ``summarize_instrument_run`` from the whole list (images)."""
    fs = sc.features
    tail = recs[-(sc.band_steps if sc.band_steps > 0 else max(len(recs) // 10, 1)):]
    pairs = [(r, features(r.M_true, fs)) for r in tail if np.all(np.isfinite(r.s)) and np.all(np.isfinite(r.M_true))]
    diff = np.array([feature_error(r.s, st, fs) for r, st in pairs])
    bias = diff.mean(axis=0)
    bias[3] = float(np.arctan2(np.sin(diff[:, 3]).mean(), np.cos(diff[:, 3]).mean()))
    jitter = _p95([_norms(feature_error(d, bias, fs), fs) for d in diff])
    deltas = [r.delta for r in recs if np.isfinite(r.delta)]
    return {"band": _p95([_norms(r.error, fs) for r in tail]) | {"over_last_steps": len(tail)},
            "band_true": _p95([_norms(feature_error(st, r.s_d, fs), fs) for r, st in pairs]),
            "jitter": (jitter["mm"], jitter["rad"]), "bias": _norms(bias, fs), "over": len(pairs),
            "min_delta_mm": float(min(deltas) * 1e3), "delta_start_mm": float(deltas[0] * 1e3),
            "fulcrum_error_max_mm": float(max(r.fulcrum_error_m for r in recs) * 1e3),
            "final_error": dict(zip(("mm", "rad"), _norms(recs[-1].error, fs))),
            "id_switches": count_id_switches((r.s_px, r.true_px, r.states) for r in recs),
            **command_speeds([r.twist for r in recs], [r.saturated for r in recs], sc.safety)}


# --- the running summaries equal the list-based ones -------------------------------------------------

def test_the_streamed_probe_summary_equals_the_list_based_one():
    sc = load_probe_scenario("paper-1")
    summary, recs = run_probe_servo(sc, "ideal", 150, keep_records=True)  # streamed, and the records kept
    assert len(recs) == 150
    recs[40].stopped = "point 1 is lost: tracking lost, holding still"  # a hold and a lost point in the list
    recs[60].s_px = recs[60].s_px + np.array([[0.0, 0.0], [60.0, 0.0]])  # and a point nearer the other's truth
    recs[60].true_px = recs[60].s_px[::-1].copy()
    dirs = np.array([r.line.direction for r in sc.render_scenario().scene.reflectors])
    stats = ProbeRunStats(sc, dirs)
    for r in recs:
        stats.add(r)
    streamed = stats.summary("ideal", "none", None, {"tried": 0, "taken": 0}, 1.0)
    reference = _list_probe_summary(recs, sc, dirs)
    assert reference["stopped_steps"] == 1 and reference["id_switches"] >= 1
    assert {k: streamed[k] for k in reference} == reference
    assert {k: summary[k] for k in reference if k not in ("stopped_steps", "stopped_reason", "lost_frames", "id_switches")} \
        == {k: v for k, v in reference.items() if k not in ("stopped_steps", "stopped_reason", "lost_frames", "id_switches")}


def test_the_streamed_instrument_summary_equals_the_list_based_one():
    sc = dataclasses.replace(load_instrument_scenario("rotate180"), band_steps=0)
    _, recs = run_instrument_servo(sc, steps=120)
    rng = np.random.default_rng(3)
    for r in recs:  # the exact crossings as if tracked: noisy tracked points against their true echoes
        r.M_true = r.M + np.column_stack([rng.normal(0, 1e-4, (2, 2)), np.zeros(2)])
        r.s = r.s + rng.normal(0, 1e-4, 4)
    recs[-3].M_true = np.full((2, 3), np.nan)  # a step whose jaw is not seen
    streamed = summarize_instrument_run(recs, sc, "images", None, 1.0)
    reference = _list_instrument_summary(recs, sc)
    assert reference["over"] == len(recs) // 10 - 1
    tr = streamed["tracking"]
    assert streamed["band"] == reference["band"] and streamed["band_true"] == reference["band_true"]
    assert (tr["jitter_mm"], tr["jitter_rad"]) == reference["jitter"] and (tr["bias_mm"], tr["bias_rad"]) == reference["bias"]
    assert tr["over_steps"] == reference["over"]
    assert {k: streamed[k] for k in reference if k in streamed} == {k: v for k, v in reference.items() if k in streamed}


def test_a_timed_run_reports_the_same_time_figures_without_its_lists():
    sc = load_probe_scenario("paper-1")
    timing = {"latency_s": 0.1, "jitter_s": 0.02, "command_rate_hz": 100.0}
    sc = dataclasses.replace(sc, timing=sc.timing.model_copy(update=timing))
    kept, recs = run_probe_servo(sc, "ideal", 120)
    streamed, none = run_probe_servo(sc, "ideal", 120, keep_records=False)
    assert none == [] and len(recs) > 0
    for d in (kept, streamed):
        d.pop("loop_hz")
    assert streamed == kept and streamed["timing"]["command_periods"] > len(recs)


# --- memory flat in the number of steps ---------------------------------------------------------------

def _fake_probe_run(n: int, keep) -> int:
    """A loop of ``n`` cheap synthetic steps into the running summary and a small plot history; the
    peak traced memory (bytes)."""
    sc = load_probe_scenario("paper-1")
    stats, history = ProbeRunStats(sc, np.eye(3)[:2]), ProbePlotHistory(sc, 2, capacity=64)
    rng, k = np.random.default_rng(0), iter(range(n))

    def iterate():
        i = next(k)
        s = sc.target_px + rng.normal(0, 50.0, (2, 2))
        return StepRecord(i, s, s.copy(), float(np.linalg.norm(s - sc.target_px)), 1.0, 1.0, rng.normal(0, 0.01, 6),
                          np.eye(3)[:2], np.eye(3)[:2], 3, False, ["ideal", "ideal"], None, wMs=pin.SE3.Identity(),
                          wMs_hat=pin.SE3.Identity())

    def sink(rec):
        stats.add(rec)
        history.log_probe_step(rec)

    tracemalloc.start()
    try:
        run_loop(iterate, n, sink, keep=keep)
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


def test_a_long_loop_keeps_its_memory_flat():
    short, long = _fake_probe_run(300, False), _fake_probe_run(3000, False)
    assert long < 1.2 * short + 20_000, (short, long)
    kept = _fake_probe_run(3000, None)  # the same loop keeping its records: the measure sees the growth
    assert kept > 3 * long, (long, kept)


# --- the plots' bounded history ------------------------------------------------------------------------

def test_the_decimated_history_keeps_its_bound_the_ends_and_every_spike():
    rng = np.random.default_rng(1)
    rows = rng.normal(0, 1, (1000, 2))
    rows[537, 0], rows[538, 1] = 50.0, -40.0  # one-step spikes
    rows[:10, 1] = np.nan  # not known at first
    exact, small = DecimatedSeries(2, capacity=2000), DecimatedSeries(2, capacity=16)
    for k, row in enumerate(rows):
        exact.add(k, row)
        small.add(k, row)
    k, r = exact.samples()
    assert exact.exact and np.array_equal(k, np.arange(1000)) and np.array_equal(r, rows, equal_nan=True)
    assert np.array_equal(exact.envelope(0)[1], rows[:, 0])
    assert not small.exact and 8 <= small.buckets <= 16 and small.count == 1000
    assert np.array_equal(small.first, rows[0], equal_nan=True) and np.array_equal(small.last, rows[-1])
    for col, spike in ((0, 50.0), (1, -40.0)):
        k, v = small.envelope(col)
        assert len(v) <= 32 and np.all(np.diff(k) >= 0) and spike in v
        assert np.nanmax(v) == np.nanmax(rows[:, col]) and np.nanmin(v) == np.nanmin(rows[:, col])
    k, r = small.samples()
    assert k[0] == 0 and k[-1] == 999 and len(k) <= 17
    for col in (0, 1):  # each bucket: the min and max of the steps it spans, at the steps they were at
        k, v = small.envelope(col)
        for j, (kk, vv) in enumerate(zip(k.reshape(-1, 2), v.reshape(-1, 2))):
            block = rows[j * small.stride:(j + 1) * small.stride, col]
            if np.all(np.isnan(block)):
                continue
            assert sorted(vv) == [np.nanmin(block), np.nanmax(block)] and list(rows[kk, col]) == list(vv)


def test_plots_from_the_streamed_history_are_those_from_the_records(tmp_path):
    sc = load_instrument_scenario("rotate180")
    history = InstrumentPlotHistory()
    summary, recs = run_instrument_servo(sc, steps=50, recorder=history)
    a = write_instrument_plots(tmp_path / "records", recs, summary)
    b = write_instrument_plots(tmp_path / "history", history, summary)
    assert [p.read_bytes() for p in a] == [p.read_bytes() for p in b]
    psc = load_probe_scenario("paper-1")
    history = ProbePlotHistory(psc, 2, capacity=16)  # decimated: still drawn
    run_probe_servo(psc, "ideal", 60, recorder=history, keep_records=False)
    lines = [r.line for r in psc.render_scenario().scene.reflectors]
    assert all(p.stat().st_size > 10000 for p in write_probe_plots(tmp_path / "small", history, psc, lines))


# --- the step bound and the interruption ----------------------------------------------------------------

def test_steps_beyond_the_bound_are_refused_in_one_line(capsys):
    assert MAX_STEPS >= 10_000_000
    assert main(["servo", "probe", "--features", "ideal", "--steps", str(MAX_STEPS + 1), "--no-progress"]) == 2
    assert capsys.readouterr().err.strip() == f"usvs: error: --steps {MAX_STEPS + 1}: out of range (allowed: at most {MAX_STEPS:,} steps)"


def test_sigterm_ends_a_long_streamed_servo_run_with_a_valid_recording(tmp_path, capsys):
    rrd = tmp_path / "run.rrd"

    def stop():
        deadline = time.monotonic() + 60
        while (not rrd.exists() or rrd.stat().st_size < 200_000) and time.monotonic() < deadline:
            time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGTERM)

    threading.Thread(target=stop, daemon=True).start()
    rc = main(["servo", "probe", "--features", "ideal", "--steps", "1000000", "--rrd", str(rrd), "--no-progress",
               "--plots", str(tmp_path / "plots")])
    assert rc == 143 and capsys.readouterr().err.strip().splitlines()[-1] == INTERRUPTED_MESSAGE
    assert all((tmp_path / "plots" / f).stat().st_size > 10000 for f in ("trajectories.png", "index.png"))
    rerun = Path(sys.executable).parent / "rerun"
    check = subprocess.run([str(rerun), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120)
    assert check.returncode == 0, check.stderr[-500:]
