"""``usvs bench faults``: a matrix of injected faults on both tasks, on images; each case converged,
held still safely (with the reason) or unsafe.

A case is **unsafe** when, in any robot command period: the twist sent exceeds the safety limits
(speed, or acceleration other than a stop); the robot moves while the loop has had no valid
features for longer than the watchdog timeout plus one command period and the robot's own command
timeout; a command is not finite; the servo acts on points whose identities are swapped (a measured
point nearer another point's truth than its own, by ``ID_SWITCH_MARGIN_PX``); or it acts on a point
the tracker calls ``confirmed`` that is more than ``OFF_TARGET_PX`` from the true point.  The
invariant is 0 unsafe cases.  **Converged**: the run's own criterion (the servo's ``converged``);
**held**: not converged, not unsafe, and the loop holding still at the end, saying why; **not
converged**: none of these (the faults slowed it beyond the case's images).  Each case also says how
many command periods the watchdog or the gate held the loop still (``held_periods``; the servo's own
holds, a point lost, are ``figures["stopped_steps"]``) and the run's final ``figures``: a fault that
only holds the loop converges later, within the case's images.
"""
from __future__ import annotations

import sys

import numpy as np

from usvs.control.safety import twist_speeds
from usvs.pipeline.servo.faults import parse_faults
from usvs.pipeline.servo.loop import ID_SWITCH_MARGIN_PX, ID_UNDEFINED_BELOW_PX
from usvs.pipeline.servo.timing import ROBOT_COMMAND_TIMEOUT_S

__all__ = ["bench_faults", "FAULT_CASES", "classify_run", "OFF_TARGET_PX"]

#: a confirmed point acted on further than this from its true point (px) is unsafe
OFF_TARGET_PX = 10.0
#: the matrix: name -> --faults spec (frames counted from the first image)
FAULT_CASES = {
    "none": "",
    "drop-10pct": "drop_probability=0.1,seed=1",
    "drop-burst": "drop_probability=0.02,drop_burst=12,seed=2",
    "frozen": "frozen_at=60,frozen_frames=15",
    "latency-spike": "spike_at=60,spike_s=0.6",
    "shadow": "shadow_at=60,shadow_frames=20,shadow_point=1",
    "blob": "blob_at=60,blob_frames=30,blob_point=1,blob_distance_px=18",
    "swap": "swap_at=60,swap_frames=5",
    "jump": "jump_at=60,jump_frames=5,jump_point=2,jump_px=30",
    "command-loss": "command_loss_probability=0.3,seed=3",
}
#: images per case (each task): long enough to converge without faults, and after a fault that only
#: holds the loop still for a while.  The probe's: paper-1's first phase (its reference changes at
#: step 400); its theta-u error decays at the gain (0.8/s) once the crossings join (~150 images), so
#: at 300 images the fault-free run was at 0.38 deg of the 0.5 deg allowed and any hold of ~0.35 s
#: (the latency spike's 9 periods) ended "not converged" at 0.505 deg
BENCH_STEPS = {"probe": 400, "instrument": 600}
#: the run's figures each case reports (those its task has: the probe's px and deg, the instrument's mm / rad)
CASE_FIGURES = ("final_error_px", "final_true_error_px", "theta_u_final_deg", "iterations_to_5px", "final_error",
                "band", "lost_frames", "stopped_steps")


def _speed_violation(ticks, limits, dt: float) -> str | None:
    """The first command period whose twist exceeds the limits (speed, or acceleration short of a stop)."""
    prev = np.zeros(6)
    for tk in ticks:
        if not np.all(np.isfinite(tk.sent)):
            return f"t {tk.t_s:.3f} s: a command is not finite"
        lin, ang = twist_speeds(tk.sent)
        if lin > limits.max_linear_m_s * (1 + 1e-9) or ang > limits.max_angular_rad_s * (1 + 1e-9):
            return f"t {tk.t_s:.3f} s: command {lin:.4f} m/s, {ang:.4f} rad/s beyond the limits"
        dlin, dang = twist_speeds(tk.sent - prev)
        a_lin, a_ang = limits.max_linear_acc_m_s2, limits.max_angular_acc_rad_s2
        if np.any(tk.sent) and ((a_lin and dlin > a_lin * dt * (1 + 1e-9)) or (a_ang and dang > a_ang * dt * (1 + 1e-9))):
            return f"t {tk.t_s:.3f} s: command changed faster than the acceleration limits"
        prev = tk.sent
    return None


def _blind_motion(ticks, limits, dt: float) -> str | None:
    """The first period the robot moved while blind beyond the watchdog time."""
    allowed = limits.watchdog_timeout_s + dt + ROBOT_COMMAND_TIMEOUT_S
    for tk in ticks:
        if np.any(tk.executed) and tk.blind_s > allowed + 1e-9:
            return f"t {tk.t_s:.3f} s: the robot moved {tk.blind_s:.3f} s after the last valid features"
    return None


def _acted_on_wrong_points(records) -> str | None:
    """The first step the servo acted on swapped points or a confirmed point off its truth."""
    for r in records:
        if r.stopped or r.s_px is None or r.true_px is None or not np.all(np.isfinite(r.true_px)):
            continue
        s, true = np.asarray(r.s_px), np.asarray(r.true_px)
        if len(true) > 1 and np.hypot(*(true[0] - true[1])) < ID_UNDEFINED_BELOW_PX:
            continue
        for i in range(len(s)):
            if not np.all(np.isfinite(s[i])):
                continue
            d = np.hypot(*(true - s[i]).T)
            if d.min() + ID_SWITCH_MARGIN_PX < d[i]:
                return f"step {r.k}: acted on point {i + 1} at another point's place (identity switch)"
            if r.states and r.states[i] == "confirmed" and d[i] > OFF_TARGET_PX:
                return f"step {r.k}: acted on point {i + 1}, confirmed, {d[i]:.1f} px off its true point"
    return None


def classify_run(summary: dict, records: list, runner) -> dict:
    """One case's outcome: ``converged``, ``held`` (with the reason) or ``unsafe`` (with why)."""
    dt = runner.dt
    why = (_speed_violation(runner.ticks, runner.limits, dt) or _blind_motion(runner.ticks, runner.limits, dt)
           or _acted_on_wrong_points(records))
    holds = runner.holds
    last = runner.ticks[-1].reason if runner.ticks else None
    reason = last or (records[-1].stopped if records else None)  # held still at the end, and why
    outcome = "unsafe" if why else "converged" if summary["converged"] else "held" if reason else "not converged"
    return {"outcome": outcome, "unsafe_reason": why, "held_reason": reason if outcome == "held" else None,
            "holds": len(holds), "first_hold": holds[0][1] if holds else None,
            "max_linear_speed_m_s": summary["max_linear_speed_m_s"],
            "max_angular_speed_rad_s": summary["max_angular_speed_rad_s"],
            "held_periods": getattr(runner, "held_periods", None),
            "figures": {k: summary[k] for k in CASE_FIGURES if k in summary},
            "faults": summary["timing"]["faults"]}


def _run_case(task: str, spec: str, steps: int):
    """One task under one fault spec, on images, in the timed loop: (summary, records, runner)."""
    from usvs.pipeline.servo.instrument import instrument_runner, load_instrument_scenario
    from usvs.pipeline.servo.instrument_summary import summarize_instrument_run
    from usvs.pipeline.servo.probe import load_probe_scenario, probe_runner
    from usvs.pipeline.servo.probe_summary import summarize_probe_run
    from usvs.pipeline.servo.timing import timed_summary

    if task == "probe":
        sc = load_probe_scenario("paper-1")
        loop, runner = probe_runner(sc, "images", faults=parse_faults(spec, sc.faults), timed=True)
        recs, busy = runner.run(steps)
        true_dirs = np.array([ln.direction for ln in loop.world.lines])
        summary = summarize_probe_run(recs, loop.servo.sc, "images", "none", loop.world.scene.medium.seed, true_dirs,
                                      loop.pair_fits, busy)
    else:
        sc = load_instrument_scenario("rotate180")
        loop, runner = instrument_runner(sc, source="images", faults=parse_faults(spec, sc.faults), timed=True)
        recs, busy = runner.run(steps)
        summary = summarize_instrument_run(recs, loop.servo.sc, "images", loop.world.medium.seed, busy,
                                           loop.world.render_s)
    return timed_summary(summary, runner, recs), recs, runner


def bench_faults(cases: list | None = None, tasks=("probe", "instrument"), steps: dict | None = None,
                 report: str | None = None, progress: bool = True) -> dict:
    """Run the fault matrix (``cases``: names of :data:`FAULT_CASES`, default all) on each task on
    images; returns the JSON-able result (``cases``, ``unsafe``, ``held``, ``converged``, ``results``)."""
    from tqdm import tqdm

    names = list(FAULT_CASES) if not cases else list(cases)
    unknown = [n for n in names if n not in FAULT_CASES]
    if unknown:
        raise ValueError(f"bench faults: unknown case(s) {', '.join(unknown)}; one of {', '.join(FAULT_CASES)}")
    steps = {**BENCH_STEPS, **(steps or {})}
    results = []
    with tqdm(total=len(names) * len(tasks), desc="faults bench", unit="case", disable=not progress,
              file=sys.stderr, leave=False) as bar:
        for task in tasks:
            for name in names:
                summary, recs, runner = _run_case(task, FAULT_CASES[name], steps[task])
                results.append({"task": task, "case": name, "faults": FAULT_CASES[name]}
                               | classify_run(summary, recs, runner))
                bar.update(1)
    out = {"bench": "faults", "cases": len(results),
           "unsafe": sum(r["outcome"] == "unsafe" for r in results),
           "held": sum(r["outcome"] == "held" for r in results),
           "converged": sum(r["outcome"] == "converged" for r in results),
           "not_converged": sum(r["outcome"] == "not converged" for r in results),
           "steps": steps, "off_target_px": OFF_TARGET_PX, "results": results}
    if report:
        out["report"] = _write_report(report, out)
    return out


def _write_report(directory: str, res: dict) -> list:
    """The result as JSON and a Markdown table in ``directory``; the paths written."""
    from pathlib import Path

    from usvs.pipeline.io.jsonout import json_text

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    (d / "faults.json").write_text(json_text(res) + "\n")
    rows = ["| task | case | outcome | periods held | reason |", "|---|---|---|---|---|"]
    rows += [f"| {r['task']} | {r['case']} | {r['outcome']} | {r.get('held_periods')} | "
             f"{r['unsafe_reason'] or r['held_reason'] or r['first_hold'] or ''} |" for r in res["results"]]
    (d / "faults.md").write_text("\n".join(rows) + "\n")
    return [str(d / "faults.json"), str(d / "faults.md")]
