"""The one way usvs runs many independent things: Dask distributed.

:func:`open_client` gives a ``distributed.Client`` on a ``LocalCluster`` of N worker processes of
one thread each (numba, OpenMP, MKL and OpenBLAS limited to one thread in them, so N runs use N
cores without oversubscribing them), or on an existing scheduler by address: the same code path
for one machine and a cluster.  :func:`run_many` maps a function over arguments (serially in this
process when no client is given); :func:`run_sweep` runs a sweep's runs and writes each row as it
finishes.  A worker that dies (killed, out of memory) has its runs rescheduled by the scheduler on
the others (``distributed.scheduler.allowed-failures`` times, then the run is an error row).
"""
from __future__ import annotations

import contextlib
import logging
import signal
import time
import warnings

__all__ = ["THREAD_ENV", "open_client", "run_many", "run_sweep", "rerun", "error_row", "RETRIES", "ROW_COLUMNS"]

#: set in every local worker process before it imports numpy or numba
THREAD_ENV = {"NUMBA_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
              "OPENBLAS_NUM_THREADS": "1"}
#: a run whose task raised outside the run function (deserialisation on a worker, ...) is retried
#: this many times; a run function's own exception is an error row at once (it would raise again)
RETRIES = 1


@contextlib.contextmanager
def open_client(workers: int | None = None, scheduler: str | None = None):
    """A ``distributed.Client``: on the scheduler at ``scheduler`` (``tcp://HOST:8786``), else on a
    new ``LocalCluster`` of ``workers`` single-threaded processes (default: one per core), closed
    on exit."""
    from distributed import Client, LocalCluster

    if scheduler:
        try:
            client = Client(scheduler, timeout="10s")
        except (OSError, TimeoutError) as exc:
            raise ValueError(f"--scheduler {scheduler}: cannot connect ({exc})") from None
        with client:
            yield client
        return
    with warnings.catch_warnings():  # another cluster on this machine: its HTTP port moves, nothing to say
        warnings.filterwarnings("ignore", message="Port .* is already in use")
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, env=dict(THREAD_ENV),
                               dashboard_address=None, silence_logs=logging.ERROR)
    with cluster, Client(cluster) as client:
        client.run(_leave_ctrl_c_to_the_sweep)
        yield client


def _leave_ctrl_c_to_the_sweep():
    """In a local worker: ignore SIGINT (a Ctrl-C reaches the whole process group), which the
    sweep handles by closing the cluster and keeping its table, instead of a traceback per worker."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)


def run_many(fn, arglist: list[tuple], client=None, progress=None) -> list:
    """``[fn(*args) for args in arglist]``, on the client's workers when one is given (in any
    order, returned in order; the first exception is raised as the serial loop would)."""
    if client is None:
        out = []
        for args in arglist:
            out.append(fn(*args))
            if progress is not None:
                progress.update(1)
        return out
    from distributed import as_completed

    futures = [client.submit(fn, *args, pure=False, retries=RETRIES) for args in arglist]
    index = {f.key: i for i, f in enumerate(futures)}
    out = [None] * len(futures)
    for fut in as_completed(futures):
        out[index[fut.key]] = fut.result()
        if progress is not None:
            progress.update(1)
    return out


def error_row(message: str) -> dict:
    """The row of a run that produced none (its worker died too often, the task could not run)."""
    return {"outcome": "error", "reason": None, "error": message, "run_s": None, "worker": None}


#: the columns of a row that are not parameters or figures (``result.*``)
ROW_COLUMNS = ("run_id", "spec", "study", "index", "task", "seed", "outcome", "reason", "error", "run_s", "worker")


def _identity(run) -> dict:
    return {"run_id": run.run_id, "spec": run.spec, "study": run.study, "index": run.index, "task": run.task,
            "seed": run.seed} | run.params


def rerun(row: dict) -> dict:
    """Run a results table's row again, here and now, from the row alone (its task, seed and
    parameters: the columns that are neither :data:`ROW_COLUMNS` nor ``result.*`` nor empty)."""
    from usvs.pipeline.sweep.tasks import execute

    params = {k: v for k, v in row.items() if k not in ROW_COLUMNS and not k.startswith("result.") and v is not None}
    return {k: row[k] for k in ("run_id", "spec", "study", "index", "task", "seed")} | params \
        | execute(row["task"], params, row["seed"])


def run_sweep(runs: list, table, client, progress=None, on_row=None) -> dict:
    """Run the ``runs`` not in ``table`` yet on ``client``'s workers (None when there are none); every row goes to
    ``table.append`` as its run finishes (``on_row(row)`` after).

    Returns ``{"runs", "skipped", "ran", "errors", "wall_s", "busy_s"}``: the runs of the spec, those
    already in the table, those run now, their error rows, the wall time and the runs' own time (s).
    """
    from distributed import as_completed

    from usvs.pipeline.sweep.tasks import execute

    todo = [r for r in runs if r.run_id not in table.done]
    t0 = time.perf_counter()
    if not todo:
        return {"runs": len(runs), "skipped": len(runs), "ran": 0, "errors": 0, "wall_s": 0.0, "busy_s": 0.0}
    futures = [client.submit(execute, r.task, r.params, r.seed, key=f"usvs-run-{r.run_id}", pure=False,
                             retries=RETRIES) for r in todo]
    by_key = {f.key: r for f, r in zip(futures, todo)}
    errors, busy = 0, 0.0
    try:
        for fut in as_completed(futures):
            run = by_key[fut.key]
            try:
                row = fut.result()
            except Exception as exc:  # noqa: BLE001 -- KilledWorker and the like: the run is an error row
                row = error_row(f"{type(exc).__name__}: {exc}")
            row = _identity(run) | row
            table.append(row)
            fut.release()
            errors += row["outcome"] == "error"
            busy += row["run_s"] or 0.0
            if progress is not None:
                progress.update(1)
            if on_row is not None:
                on_row(row)
    finally:
        for f in futures:
            f.cancel()
    return {"runs": len(runs), "skipped": len(runs) - len(todo), "ran": len(todo), "errors": errors,
            "wall_s": time.perf_counter() - t0, "busy_s": busy}
