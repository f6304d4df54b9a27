"""``usvs bench latency``: how the acquisition-to-feature latency moves the stability limit.

Each task runs on exact features in the timed loop (:mod:`usvs.pipeline.servo.timing`) over a grid
of latency x gain, with the twist held between images, without prediction (a pure delay) and with
the model's prediction to the time the command takes effect (a Smith-predictor-like correction).
Each run is **converged** (the visual error's final band within the task's tolerance), **slow**
(still decreasing at the end, outside the tolerance),
**diverged** (the error ends above where it started, is not finite, or the loop had to hold still:
a point left the image, the robot met a limit) or **oscillating** (neither).  The reference line is
the continuous-time bound of a first-order loop with a pure delay ``tau``, ``e' = -lambda e(t -
tau)``: stable iff ``lambda tau < pi / 2``.
"""
from __future__ import annotations

import dataclasses
import sys

import numpy as np

__all__ = ["bench_latency", "GRID", "DENSE_GRID", "classify_errors", "delay_bound_gain"]

#: (latencies s, gains 1/s) per task; the dense grid behind ``--dense``
GRID = {"paper-1": ((0.0, 0.1, 0.2, 0.4), (0.4, 0.8, 1.6, 3.2, 6.4)),
        "rotate180": ((0.0, 0.1, 0.2, 0.4), (1.0, 2.0, 4.0, 8.0, 16.0))}
DENSE_GRID = {"paper-1": (tuple(np.round(np.linspace(0.0, 0.6, 13), 3)), tuple(np.round(np.geomspace(0.2, 12.8, 13), 3))),
              "rotate180": (tuple(np.round(np.linspace(0.0, 0.6, 13), 3)), tuple(np.round(np.geomspace(0.5, 32, 13), 3)))}
#: images per run (paper-1: its first reference, 12 s at 25 frames/s; rotate180: 6 s at 100 frames/s)
STEPS = {"paper-1": 300, "rotate180": 600}
#: the error's final band is the last this fraction of the run
BAND_FRACTION = 0.1
PREDICT_MODES = ("none", "model")


def delay_bound_gain(tau_s):
    """The largest stable gain (1/s) of ``e' = -lambda e(t - tau)``: ``pi / (2 tau)``."""
    return np.pi / (2.0 * np.asarray(tau_s, dtype=np.float64))


def classify_errors(errors, tolerance: float, held: bool) -> str:
    """``converged``, ``slow`` (still decreasing at the end, outside the tolerance), ``oscillating``
    or ``diverged`` from a run's error series (any unit) and whether it had to hold still."""
    e = np.asarray(errors, dtype=np.float64)
    if held or e.size == 0 or not np.all(np.isfinite(e)):
        return "diverged"
    band = e[-max(1, int(len(e) * BAND_FRACTION)):]
    if band.max() <= tolerance:
        return "converged"
    if band.max() > e[0]:
        return "diverged"
    return "slow" if np.all(np.diff(band) <= 1e-9 * max(1.0, band[0])) else "oscillating"


def _run(task: str, latency: float, gain: float, predict: str, steps: int) -> dict:
    """One run of the grid: its class and figures."""
    from usvs.pipeline.servo.instrument import instrument_runner, load_instrument_scenario
    from usvs.pipeline.servo.probe import CONVERGED_PX, load_probe_scenario, probe_runner
    from usvs.pipeline.servo.timing import TimingTable

    timing = TimingTable(latency_s=latency, predict=predict)
    if task == "paper-1":
        sc = dataclasses.replace(load_probe_scenario(task), gain=gain, timing=timing)
        _, runner = probe_runner(sc, "ideal", timed=True)
        recs, _ = runner.run(steps)
        errors, tol = [r.error_px for r in recs], CONVERGED_PX
    else:
        sc = dataclasses.replace(load_instrument_scenario(task), gain=gain, timing=timing)
        _, runner = instrument_runner(sc, timed=True)
        recs, _ = runner.run(steps)
        errors = [float(np.linalg.norm(r.error[[0, 1, 2]]) * 1e3 + abs(r.error[3]) * 1e3) for r in recs]
        tol = sc.converge_m * 1e3 + sc.converge_rad * 1e3  # mm + mrad
    held = any(r.stopped for r in recs[len(recs) // 10:])
    return {"task": task, "latency_s": latency, "gain": gain, "predict": predict, "lambda_tau": gain * latency,
            "class": classify_errors(errors, tol, held), "final_error": float(errors[-1]) if errors else None,
            "error_unit": "px" if task == "paper-1" else "mm+mrad", "held": next((r.stopped for r in recs if r.stopped), None)}


def bench_latency(dense: bool = False, predict=PREDICT_MODES, report: str | None = None, progress: bool = True) -> dict:
    """Run the latency x gain grid (``dense``: :data:`DENSE_GRID`) on paper-1 and rotate180 for each
    mode of ``predict``; returns the JSON-able result, and with ``report`` writes
    ``latency.json`` and ``latency.png`` there."""
    from tqdm import tqdm

    grid = DENSE_GRID if dense else GRID
    runs = [(task, lat, g, p) for p in predict for task, (lats, gains) in grid.items() for lat in lats for g in gains]
    results = []
    with tqdm(total=len(runs), desc="latency bench", unit="run", disable=not progress, file=sys.stderr,
              leave=False) as bar:
        for task, lat, g, p in runs:
            results.append(_run(task, float(lat), float(g), p, STEPS[task]))
            bar.update(1)
    counts = {p: {c: sum(1 for r in results if r["predict"] == p and r["class"] == c)
                  for c in ("converged", "slow", "oscillating", "diverged")} for p in predict}
    out = {"bench": "latency", "grid": {t: {"latency_s": list(map(float, l)), "gain": list(map(float, g))}
                                        for t, (l, g) in grid.items()},
           "steps": STEPS, "counts": counts, "bound": "lambda * tau < pi / 2 (first-order loop, pure delay)",
           "beyond_bound_converged": {p: sum(1 for r in results if r["predict"] == p and r["class"] == "converged"
                                             and r["lambda_tau"] >= np.pi / 2) for p in predict},
           "results": results}
    if report:
        out["report"] = _write_report(report, out)
    return out


def _write_report(directory: str, res: dict) -> list:
    """``latency.json`` and the map ``latency.png`` (one panel per task and prediction mode)."""
    from pathlib import Path

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from usvs.pipeline.io.jsonout import json_text

    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    (d / "latency.json").write_text(json_text(res) + "\n")
    tasks, modes = list(res["grid"]), sorted({r["predict"] for r in res["results"]})
    fig, axes = plt.subplots(len(modes), len(tasks), figsize=(5.5 * len(tasks), 4.2 * len(modes)), squeeze=False)
    style = {"converged": ("o", "tab:green"), "slow": ("^", "tab:blue"), "oscillating": ("s", "tab:orange"), "diverged": ("x", "tab:red")}
    for i, mode in enumerate(modes):
        for j, task in enumerate(tasks):
            ax = axes[i][j]
            for cls, (marker, colour) in style.items():
                pts = [(r["latency_s"], r["gain"]) for r in res["results"]
                       if r["task"] == task and r["predict"] == mode and r["class"] == cls]
                if pts:
                    ax.scatter(*zip(*pts), marker=marker, c=colour, label=cls, s=45)
            taus = np.linspace(0.02, max(res["grid"][task]["latency_s"]) * 1.05, 200)
            ax.plot(taus, delay_bound_gain(taus), "k--", lw=1, label="lambda tau = pi/2")
            ax.set_yscale("log")
            ax.set_ylim(min(res["grid"][task]["gain"]) / 1.5, max(res["grid"][task]["gain"]) * 1.5)
            ax.set_xlabel("latency tau (s)")
            ax.set_ylabel("gain lambda (1/s)")
            ax.set_title(f"{task}, prediction {mode}")
            ax.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    fig.savefig(d / "latency.png", dpi=110)
    plt.close(fig)
    return [str(d / "latency.json"), str(d / "latency.png")]
