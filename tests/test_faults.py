"""Fault injection (usvs.pipeline.servo.faults) in the timed loop, and the faults bench's verdicts:
each fault on exact features holds the loop still with its reason, and none is unsafe."""
import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest

from usvs.control.safety import SafetyLimits
from usvs.pipeline.bench.faults import BENCH_STEPS, FAULT_CASES, classify_run
from usvs.pipeline.servo.faults import FaultsTable, parse_faults
from usvs.pipeline.servo.probe import load_probe_scenario, probe_runner
from usvs.pipeline.servo.probe_summary import summarize_probe_run
from usvs.pipeline.servo.timing import ROBOT_COMMAND_TIMEOUT_S, Tick, timed_summary

STEPS = 90


def _run(spec: str, steps: int = STEPS):
    sc = load_probe_scenario("paper-1")
    loop, runner = probe_runner(sc, "ideal", faults=parse_faults(spec))
    recs, busy = runner.run(steps)
    summary = summarize_probe_run(recs, loop.servo.sc, "ideal", "none", None,
                                  np.array([ln.direction for ln in loop.world.lines]), loop.pair_fits, busy)
    return timed_summary(summary, runner, recs), recs, runner


def test_spec_parses_over_the_scenario_table_and_errors_name_the_field():
    t = parse_faults("drop_probability=0.2, drop_burst=3", FaultsTable(seed=5))
    assert (t.seed, t.drop_probability, t.drop_burst) == (5, 0.2, 3) and t.any
    for spec, field in (("drop_probability=2", r"--faults: drop_probability = 2: out of range \(allowed: a finite number in \[0, 1\]\)"),
                        ("nope=1", "--faults: nope"), ("shadow_at", "name=value"),
                        ("shadow_at=abc", r"--faults: shadow_at = 'abc'"), ("drop_burst=1.5", "drop_burst = 1.5")):
        with pytest.raises(ValueError, match=field):
            parse_faults(spec)


@pytest.mark.parametrize("spec, reason", [
    ("frozen_at=40,frozen_frames=8", "frozen"),
    ("drop_probability=1e-9,drop_burst=1,spike_at=40,spike_s=0.6", "no valid features"),
    ("swap_at=40,swap_frames=4", "swapped"),
    ("jump_at=40,jump_frames=4,jump_px=40", "jumped"),
])
def test_each_fault_holds_still_with_its_reason_and_is_safe(spec, reason):
    summary, recs, runner = _run(spec)
    held = [r for _, r in runner.holds]
    assert any(reason in r for r in held), held
    verdict = classify_run(summary, recs, runner)
    assert verdict["unsafe_reason"] is None and verdict["outcome"] != "unsafe"
    # while held, the sent twist is zero; the loop resumes afterwards
    assert any(tk.reason and not np.any(tk.sent) for tk in runner.ticks)
    assert np.any(runner.ticks[-1].sent) or recs[-1].error_px < 1.5


def test_lost_commands_let_the_robot_go_on_at_most_its_own_timeout():
    summary, recs, runner = _run("command_loss_probability=0.5,seed=2", 60)
    assert runner.faults.counts["commands_lost"] > 10
    run_lost = 0
    for tk in runner.ticks:
        run_lost = run_lost + 1 if tk.lost else 0
        if run_lost * runner.dt > ROBOT_COMMAND_TIMEOUT_S + 1e-9:
            assert not np.any(tk.executed)
    assert classify_run(summary, recs, runner)["outcome"] != "unsafe"


def test_the_verdict_finds_a_command_beyond_the_limits_and_motion_while_blind():
    lim = SafetyLimits()
    fast = Tick(0.0, np.array([0.2, 0, 0, 0, 0, 0]), np.zeros(6), None, 0.0)
    blind = Tick(0.04, np.zeros(6), np.array([0.01, 0, 0, 0, 0, 0]), None, 1.0)
    summary = {"converged": False, "stopped_reason": None, "max_linear_speed_m_s": 0.2,
               "max_angular_speed_rad_s": 0.0, "timing": {"faults": {}}}
    for tick, why in ((fast, "beyond the limits"), (blind, "after the last valid features")):
        runner = SimpleNamespace(dt=0.04, ticks=[tick], limits=dataclasses.replace(lim), holds=[])
        v = classify_run(summary, [], runner)
        assert v["outcome"] == "unsafe" and why in v["unsafe_reason"]


def test_the_benchs_probe_budget_outlasts_its_longest_hold():
    """A fault that only holds the loop still delays paper-1's convergence; the bench's images per
    probe case leave room for it.  Its longest hold (drop-burst: 12 frames lost in a row, 42 command
    periods held) on exact features ended at theta-u 0.85 deg (0.5 allowed) with 300 images."""
    summary, recs, runner = _run(FAULT_CASES["drop-burst"], BENCH_STEPS["probe"])
    verdict = classify_run(summary, recs, runner)
    assert verdict["held_periods"] >= 40 and verdict["first_hold"].startswith("no valid features")
    assert verdict["outcome"] == "converged", verdict["figures"]
    assert verdict["figures"]["theta_u_final_deg"] < 0.5 and verdict["figures"]["final_error_px"] < 1.5
