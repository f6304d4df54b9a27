"""``usvs sweep SPEC`` and ``usvs sweep report TABLE``: many independent runs on Dask distributed."""
from __future__ import annotations

import argparse
import contextlib
import os
import tempfile
from pathlib import Path

from usvs.pipeline.cli.common import (add_output_options, announce_kernel_compilation, positive_int, print_result,
                                      progress, whole_number_at_least)

__all__ = ["add_parser", "run", "add_workers_options", "engine_client"]

BENCH_RUNS = 8  # --bench-scaling: runs of the spec timed on 1 and on 2 workers
IMAGE_PARTS = ("render", "vision")
MAX_LOCAL_WORKERS = 256  # --workers: worker processes of a local cluster (one per core is the sense)


def add_workers_options(p: argparse.ArgumentParser, default_workers: int | None = 1):
    """``--workers N`` and ``--scheduler ADDRESS`` (one or the other)."""
    g = p.add_mutually_exclusive_group()
    g.add_argument("--workers", type=whole_number_at_least(1, MAX_LOCAL_WORKERS), default=default_workers,
                   help="run on a local Dask cluster of this many single-threaded worker processes (default: "
                        + ("one per core" if default_workers is None else f"{default_workers}, in this process")
                        + ")")
    g.add_argument("--scheduler", default=None, metavar="tcp://HOST:8786",
                   help="run on the workers of a running Dask scheduler (`dask scheduler`, `dask worker` on the "
                        "machines, usvs installed on each)")


def engine_client(args, serial_when_one: bool = True):
    """A context giving the ``distributed.Client`` of ``--workers`` / ``--scheduler``, or None (run in
    this process) for ``--workers 1`` when ``serial_when_one``."""
    from usvs.pipeline.sweep.engine import open_client

    if args.scheduler is None and serial_when_one and args.workers == 1:
        return contextlib.nullcontext(None)
    return open_client(args.workers, args.scheduler)


def add_parser(subparsers):
    p = subparsers.add_parser(
        "sweep", help="a study of many runs (convergence domain, Monte Carlo, benchmark matrix) on Dask",
        description="Run a sweep SPEC (a built-in name: convergence-paper-1, calibration-errors, seeds; or a TOML "
                    "file) on a local Dask cluster or an existing one, one row per run written as runs finish to a "
                    "Parquet or CSV table; a re-run with the same --out resumes. `usvs sweep report TABLE --out DIR` "
                    "draws the convergence domain and error distributions and writes a Markdown table.")
    p.add_argument("spec", metavar="SPEC|report", help="sweep spec (built-in name or TOML file), or `report`")
    p.add_argument("table", nargs="?", default=None, metavar="TABLE", help="report: the results table")
    add_workers_options(p, default_workers=None)
    p.add_argument("--out", default=None, metavar="FILE|DIR",
                   help="the results table, .parquet or .csv (default: sweep-NAME.parquet); report: the folder")
    p.add_argument("--limit", type=positive_int, default=None, help="run only the spec's first N runs")
    p.add_argument("--bench-scaling", action="store_true",
                   help="time the spec's first --runs runs on 1 and on 2 workers, side by side (nothing kept)")
    p.add_argument("--runs", type=positive_int, default=BENCH_RUNS,
                   help=f"--bench-scaling: runs timed (default {BENCH_RUNS})")
    add_output_options(p)


def run(args) -> int:
    if args.spec == "report":
        return _run_report(args)
    if args.table is not None:
        raise ValueError(f"sweep: unexpected argument {args.table!r} (only `sweep report` takes a table)")
    from usvs.pipeline.sweep.spec import expand, load_spec

    spec = load_spec(args.spec)
    runs = expand(spec)[: args.limit]
    _check_runs(runs, args.spec)
    if any(_uses_images(r) for r in runs):
        announce_kernel_compilation(IMAGE_PARTS)
    if args.bench_scaling:
        return print_result(bench_scaling(runs[: args.runs], not args.no_progress), args.json, _scaling_line)
    return print_result(_run_spec(args, spec, runs), args.json, _sweep_line)


def _check_runs(runs, spec_name: str):
    """Every run's parameters, and each study's first scenario, before anything runs (errors name
    the spec file first: the scenario file they quote is where the spec's values were set)."""
    from usvs.pipeline.sweep.tasks import check_params, check_scenario

    first = {}
    for r in runs:
        try:
            check_params(r.task, r.params)
            if r.study not in first:
                first[r.study] = check_scenario(r.task, r.params, r.seed)
        except ValueError as exc:
            raise ValueError(f"sweep spec {spec_name}, study {r.study}, run {r.index}: {exc}") from None


def _uses_images(r) -> bool:
    return r.task == "track" or "images" in (r.params.get("features"), r.params.get("source")) or (
        r.task in ("probe", "calibration") and r.params.get("features", "images") == "images")


def _run_spec(args, spec, runs) -> dict:
    from usvs.pipeline.sweep.engine import open_client, run_sweep
    from usvs.pipeline.sweep.table import ResultTable

    out = Path(args.out or f"sweep-{spec.name}.parquet")
    table = ResultTable(out)
    done = sum(r.run_id in table.done for r in runs)
    try:  # a sweep whose runs are all in the table starts no cluster
        with (open_client(args.workers, args.scheduler) if done < len(runs) else contextlib.nullcontext()) as client, \
                progress(len(runs), f"sweep {spec.name}", not args.no_progress, unit="run") as bar:
            bar.update(done)
            workers = len(client.scheduler_info().get("workers", {})) if client else 0
            stats = run_sweep(runs, table, client, bar)
    finally:
        table.close()
    ids = {r.run_id for r in runs}
    outcomes = {}
    for row in table.rows:
        if row["run_id"] in ids:
            outcomes[row["outcome"]] = outcomes.get(row["outcome"], 0) + 1
    return {"spec": spec.name, "out": str(out), "workers": workers, "outcomes": outcomes,
            "runs_per_s": stats["ran"] / stats["wall_s"] if stats["ran"] and stats["wall_s"] > 0 else None, **stats}


def _sweep_line(res: dict) -> str:
    outcomes = ", ".join(f"{v} {k}" for k, v in sorted(res["outcomes"].items()))
    rate = f", {res['runs_per_s']:.2f} runs/s" if res["runs_per_s"] else ""
    return (f"sweep {res['spec']}: {res['runs']} runs ({res['skipped']} already in the table, {res['ran']} run on "
            f"{res['workers']} workers in {res['wall_s']:.1f} s{rate}): {outcomes}; table {res['out']}")


def bench_scaling(runs: list, show_progress: bool = True) -> dict:
    """The same runs on a LocalCluster of 1 and of 2 workers (each worker warmed by one run first):
    runs/s of each, the speedup, and the dispatch overhead per run (wall time x workers minus the
    runs' own time, over the runs), also as a share of a 1 s run."""
    from usvs.pipeline.bench.machine import CpuSteal
    from usvs.pipeline.sweep.engine import open_client, run_sweep
    from usvs.pipeline.sweep.table import ResultTable

    res = {"bench": "sweep-scaling", "runs": len(runs), "cpu_count": os.cpu_count(),
           "load_average_before": os.getloadavg()[0]}  # other processes on the machine: read the figures with it
    with CpuSteal() as steal:
        for n in (1, 2):
            with tempfile.TemporaryDirectory() as tmp, open_client(n) as client, \
                    progress(len(runs), f"{n} worker(s)", show_progress, unit="run") as bar:
                _warm(client, runs[0])
                with ResultTable(Path(tmp) / "bench.parquet") as table:
                    stats = run_sweep(runs, table, client, bar)
            res[f"runs_per_s_{n}"] = len(runs) / stats["wall_s"]
            res[f"mean_run_s_{n}"] = stats["busy_s"] / len(runs)
            res[f"dispatch_overhead_s_{n}"] = (stats["wall_s"] * n - stats["busy_s"]) / len(runs)
            res[f"errors_{n}"] = stats["errors"]
    res["speedup"] = res["runs_per_s_2"] / res["runs_per_s_1"]
    res["dispatch_overhead_pct_of_1s_run"] = 100.0 * res["dispatch_overhead_s_1"]
    res["cpu_steal_fraction"] = steal.fraction
    res["load_average_after"] = os.getloadavg()[0]
    return res


def _warm(client, run):
    """One run on every worker (imports, numba's cached kernels, scenario files), not timed."""
    from distributed import wait

    from usvs.pipeline.sweep.tasks import execute

    workers = list(client.scheduler_info()["workers"])
    wait([client.submit(execute, run.task, run.params, run.seed, workers=[w], allow_other_workers=False,
                        pure=False) for w in workers])


def _scaling_line(res: dict) -> str:
    from usvs.pipeline.cli.bench import _steal_note

    return (f"sweep scaling over {res['runs']} runs: 1 worker {res['runs_per_s_1']:.3f} runs/s, 2 workers "
            f"{res['runs_per_s_2']:.3f} runs/s, speedup {res['speedup']:.2f}x; dispatch overhead "
            f"{res['dispatch_overhead_s_1'] * 1e3:.1f} ms per run ({res['dispatch_overhead_pct_of_1s_run']:.2f} % "
            f"of a 1 s run; mean run {res['mean_run_s_1']:.2f} s)"
            + _steal_note(res) + f"; load average {res['load_average_before']:.1f} before, "
            f"{res['load_average_after']:.1f} after (on {res['cpu_count']} cores: other processes move these figures)")


def _run_report(args) -> int:
    from usvs.pipeline.io.paths import check_outputs
    from usvs.pipeline.sweep.report import write_report
    from usvs.pipeline.sweep.table import read_rows

    if args.table is None or args.out is None:
        raise ValueError("sweep report: usage: usvs sweep report TABLE --out DIR")
    if not Path(args.table).is_file():
        raise ValueError(f"sweep report: {args.table}: no such file")
    check_outputs([args.table], folders={"--out": args.out})
    res = write_report(read_rows(args.table), args.out)
    res["table"] = args.table
    return print_result(res, args.json, _report_line)


def _report_line(res: dict) -> str:
    parts = [f"{label}: {g['runs']} runs" + (f", success rate {g['success_rate']:.2f}" if g["success_rate"] is not None
                                              else "") for label, g in res["groups"].items()]
    return (f"sweep report of {res['table']} ({res['runs']} runs): " + "; ".join(parts)
            + f"; wrote {', '.join(res['files'])}")
