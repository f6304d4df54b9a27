"""``usvs bench memory``: a servo run's memory against its length, records streamed or kept.

The probe loop on ``paper-1`` (or the instrument on ``rotate180``) with exact features runs ``N``
and ``10 N`` steps the way ``usvs servo`` runs it (each record to the sinks: the plots' bounded
history and the running summary, none kept), then the same two runs keeping every record (the
library's default, ``keep_records=True``).  For each: the peak of the memory Python allocated
during the run (tracemalloc, MB) and the growth of the resident set (RSS, MB).  Target: the
streamed run's ``10 N / N`` peak ratio near 1 (memory flat in the number of steps).
"""
from __future__ import annotations

import gc
import os
import sys
import time
import tracemalloc

__all__ = ["bench_memory", "MEMORY_BENCH_STEPS", "MEMORY_RATIO_TARGET", "MEMORY_TASKS"]

MEMORY_BENCH_STEPS = 1000  # N: the short run's steps (the long one runs 10 N)
#: the streamed run's 10 N / N peak ratio it is measured against (flat: 1)
MEMORY_RATIO_TARGET = 1.1
#: the task and scenario each bench runs
MEMORY_TASKS = {"probe": "paper-1", "instrument": "rotate180"}
_LONG = 10  # the long run is this many times the short one
_WARMUP_STEPS = 20  # a first, unmeasured run: imports, caches and first-use allocations out of the figures
_MB = 1024.0 ** 2


def _rss_bytes() -> int:
    """The process's resident set now (bytes; 0 where /proc is not there)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return 0


def _run(task: str, steps: int, keep: bool, bar):
    """One run the way ``usvs servo`` runs it (sinks: the plots' history, the running summary)."""
    from usvs.pipeline.io.history import InstrumentPlotHistory, ProbePlotHistory

    if task == "probe":
        from usvs.pipeline.servo.probe import load_probe_scenario, run_probe_servo

        sc = load_probe_scenario(MEMORY_TASKS[task])
        sink = ProbePlotHistory(sc, len(sc.target_px))
        return run_probe_servo(sc, "ideal", steps, sink, bar, keep_records=keep)
    from usvs.pipeline.servo.instrument import load_instrument_scenario, run_instrument_servo

    sc = load_instrument_scenario(MEMORY_TASKS[task])
    return run_instrument_servo(sc, source="ideal", steps=steps, recorder=InstrumentPlotHistory(), progress=bar,
                                keep_records=keep)


def _measured(task: str, steps: int, keep: bool, bar) -> dict:
    """Peak traced memory and RSS growth (MB) of one run, and its wall time (s)."""
    gc.collect()
    rss0, (base, _) = _rss_bytes(), tracemalloc.get_traced_memory()
    tracemalloc.reset_peak()
    t0 = time.perf_counter()
    summary, records = _run(task, steps, keep, bar)
    wall = time.perf_counter() - t0
    peak = tracemalloc.get_traced_memory()[1] - base
    rss = _rss_bytes() - rss0
    del records
    return {"steps": summary["steps"], "peak_mb": peak / _MB, "rss_growth_mb": rss / _MB, "wall_s": wall}


def bench_memory(steps: int = MEMORY_BENCH_STEPS, task: str = "probe", progress: bool = True) -> dict:
    """Run ``task`` for ``steps`` and ``10 steps`` iterations, streamed and kept; the JSON-able result
    (MB, s; ratios long / short)."""
    from tqdm import tqdm

    if task not in MEMORY_TASKS:
        raise ValueError(f"task: one of {', '.join(MEMORY_TASKS)}, got {task!r}")
    long = _LONG * steps
    runs = {}
    _run(task, _WARMUP_STEPS, False, None)
    tracemalloc.start()
    try:
        with tqdm(total=2 * (steps + long), desc="memory bench", unit="step", disable=not progress,
                  file=sys.stderr, leave=False) as bar:
            for mode, keep in (("streamed", False), ("kept", True)):
                runs[mode] = {"short": _measured(task, steps, keep, bar), "long": _measured(task, long, keep, bar)}
    finally:
        tracemalloc.stop()
    ratios = {mode: r["long"]["peak_mb"] / r["short"]["peak_mb"] for mode, r in runs.items()}
    return {"bench": "memory", "task": task, "scenario": MEMORY_TASKS[task], "features": "exact",
            "steps": [steps, long], "target_ratio": MEMORY_RATIO_TARGET, "runs": runs,
            "peak_ratio_long_to_short": ratios,
            "streamed_flat": bool(ratios["streamed"] <= MEMORY_RATIO_TARGET)}
