"""usvs sweep: the spec schema, the results table, the Dask engine (a 2-worker LocalCluster),
resume, error rows, a killed worker, reproducing a row, the report."""
from __future__ import annotations

import os
import signal

import numpy as np
import pytest

from usvs.pipeline.cli import main
from usvs.pipeline.sweep.engine import open_client, rerun, run_sweep
from usvs.pipeline.sweep.spec import SweepSpec, builtin_specs, expand, load_spec
from usvs.pipeline.sweep.table import ResultTable, read_rows
from usvs.pipeline.sweep.tasks import differing_figures, execute

#: a small sweep: probe guidance on exact crossings, few steps, from perturbed starts, two gains,
#: and one run that cannot start (its scenario's gain is negative)
SMALL = {
    "name": "small", "seed": 4,
    "study": [
        {"name": "probe", "task": "probe", "set": {"features": "ideal", "steps": 40},
         "grid": {"task.gain": [0.8, 1.6]},
         "random": {"samples": 3, "perturb.translation_mm": {"uniform": [0.0, 20.0]},
                    "perturb.rotation_deg": {"uniform": [0.0, 10.0]}}},
        {"name": "bad-start", "task": "probe", "set": {"features": "ideal", "task.gain": -1.0}},
    ],
}


def _spec(d: dict) -> SweepSpec:
    return SweepSpec.model_validate(d)


def test_spec_schema_names_the_field(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n[[study]]\ntask = "probe"\nrepetitions = 0\n')
    with pytest.raises(ValueError, match=r"bad.toml: study\[0\]\.repetitions = 0: out of range \(allowed: a whole number in \[1, "):
        load_spec(str(bad))
    bad.write_text('name = "x"\ncolour = 1\n[[study]]\ntask = "probe"\n')
    with pytest.raises(ValueError, match=r"bad.toml: colour: unknown field \(allowed: fields description, name, seed, study\)"):
        load_spec(str(bad))
    with pytest.raises(ValueError, match="lo <= hi"):
        _spec({"name": "x", "study": [{"task": "probe", "random": {"samples": 2, "a.b": {"uniform": [3, 1]}}}]})
    with pytest.raises(ValueError, match="more than one of set, grid, random"):
        _spec({"name": "x", "study": [{"task": "probe", "set": {"steps": 5}, "grid": {"steps": [1, 2]}}]})


def test_expansion_is_reproducible_and_extends():
    runs = expand(_spec(SMALL))
    assert [r.run_id for r in runs] == [r.run_id for r in expand(_spec(SMALL))]
    assert len(runs) == 2 * 3 + 1 and len({r.run_id for r in runs}) == len(runs)
    more = dict(SMALL, study=[dict(SMALL["study"][0], random=dict(SMALL["study"][0]["random"], samples=5))])
    grown = {r.run_id for r in expand(_spec(more))}
    assert {r.run_id for r in runs if r.study == "probe"} < grown  # more samples keep the runs there are
    for name in ("convergence-paper-1", "calibration-errors", "seeds"):
        assert name in builtin_specs() and expand(load_spec(name))


def test_table_keeps_a_killed_sweeps_rows(tmp_path):
    for suffix in (".parquet", ".csv"):
        path = tmp_path / f"t{suffix}"
        t = ResultTable(path)
        t.append({"run_id": "a", "outcome": "converged", "x": 1.5, "n": 3, "ok": True, "s": None})
        t.append({"run_id": "b", "outcome": "error", "x": float("inf"), "n": 4, "ok": False, "s": "why"})
        # no close(): a sweep killed outright; its journal holds the rows
        assert {r["run_id"] for r in read_rows(path)} == {"a", "b"}
        t.close()
        assert not path.with_name(path.name + ".journal.jsonl").exists()
        rows = {r["run_id"]: r for r in read_rows(path)}
        assert rows["b"]["x"] == float("inf") and rows["a"]["n"] == 3 and rows["b"]["ok"] is False
        assert rows["a"]["s"] is None and rows["b"]["s"] == "why"
    with pytest.raises(ValueError, match="cannot write the results table here"):
        ResultTable("/proc/no/such/t.parquet")
    with pytest.raises(ValueError, match="must end in .parquet or .csv"):
        ResultTable(tmp_path / "t.json")


def test_a_failing_run_is_an_error_row():
    row = execute("probe", {"features": "ideal", "task.gain": -1.0}, seed=1)
    assert row["outcome"] == "error" and "task.gain = -1.0: out of range" in row["error"]
    row = execute("probe", {"features": "sideways"}, seed=1)
    assert row["outcome"] == "error" and "features" in row["error"]


def test_cli_bad_spec_is_one_line(tmp_path, capsys):
    assert main(["sweep", str(tmp_path / "none.toml")]) == 2
    assert capsys.readouterr().err.startswith("usvs: error: sweep spec")
    spec = tmp_path / "s.toml"
    spec.write_text('name = "s"\n[[study]]\ntask = "probe"\nset = { "task.colour" = 1 }\n')
    assert main(["sweep", str(spec), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert f"sweep spec {spec}, study probe-0, run 0: " in err  # the user's file first, then the scenario's
    assert "task.colour: unknown field (allowed: fields " in err


@pytest.fixture(scope="module")
def client():
    with open_client(workers=2) as c:
        yield c


@pytest.fixture(scope="module")
def small_table(client, tmp_path_factory):
    """The small sweep, interrupted after 2 rows, then resumed: (table path, both runs' stats)."""
    path = tmp_path_factory.mktemp("sweep") / "small.parquet"
    runs = expand(_spec(SMALL))

    def interrupt(row, seen=[]):
        seen.append(row)
        if len(seen) == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt), ResultTable(path) as table:
        run_sweep(runs, table, client, on_row=interrupt)
    first = {r["run_id"] for r in read_rows(path)}
    with ResultTable(path) as table:
        stats = run_sweep(runs, table, client)
    return path, runs, first, stats


def test_small_sweep_resumes_without_loss_or_repeat(small_table):
    path, runs, first, stats = small_table
    rows = read_rows(path)
    assert len(first) == 2 and stats["skipped"] == 2 and stats["ran"] == len(runs) - 2
    assert sorted(r["run_id"] for r in rows) == sorted(r.run_id for r in runs)  # each run once
    by_study = {s: [r for r in rows if r["study"] == s] for s in ("probe", "bad-start")}
    assert all(r["outcome"] in ("converged", "not_converged") for r in by_study["probe"])
    assert [r["outcome"] for r in by_study["bad-start"]] == ["error"]
    assert "task.gain = -1.0: out of range" in by_study["bad-start"][0]["error"]


def test_a_random_row_reruns_serially_to_the_same_figures(small_table):
    path, *_ = small_table
    rows = [r for r in read_rows(path) if r["outcome"] != "error"]
    row = rows[np.random.default_rng().integers(len(rows))]
    again = rerun(row)
    assert again["outcome"] == row["outcome"] and again["result.steps"] == row["steps"] == 40
    assert differing_figures(row, again) == []
    nudged = dict(again, **{"result.final_error_px": again["result.final_error_px"] + 1e-9})
    assert differing_figures(row, nudged) == ["result.final_error_px"]  # the check can fail


def test_report_draws_the_domain(small_table, tmp_path):
    path, *_ = small_table
    assert main(["sweep", "report", str(path), "--out", str(tmp_path / "rep"), "--json"]) == 0
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "success rate over |perturb.translation_mm|" in md and "bad-start" in md
    assert (tmp_path / "rep" / "convergence_domain.png").stat().st_size > 10_000
    assert (tmp_path / "rep" / "error_distributions.png").exists()
    before = path.read_bytes()
    assert main(["sweep", "report", str(path), "--out", str(path)]) == 2  # never over the table it reads
    assert path.read_bytes() == before


def test_an_existing_scheduler_by_address_runs_the_same_way(client, tmp_path, capsys):
    spec = tmp_path / "two.toml"
    spec.write_text('name = "two"\n[[study]]\ntask = "probe"\nset = { features = "ideal", steps = 20 }\n'
                    'grid = { "task.gain" = [0.5, 1.0] }\n')
    out = tmp_path / "two.csv"
    args = ["sweep", str(spec), "--scheduler", client.scheduler.address, "--out", str(out), "--json", "--no-progress"]
    assert main(args) == 0
    assert '"ran": 2' in capsys.readouterr().out and len(read_rows(out)) == 2
    assert main(args) == 0 and '"skipped": 2' in capsys.readouterr().out  # resumed: nothing to run


def test_a_killed_worker_loses_no_run(client, tmp_path):
    spec = _spec({"name": "kill", "seed": 9, "study": [
        {"task": "probe", "set": {"features": "ideal", "steps": 200}, "repetitions": 4}]})
    runs = expand(spec)
    pids = client.run(os.getpid)

    def kill_the_other(row, done=[]):
        if not done:
            mine = int(row["worker"].rsplit(":", 1)[1])
            victim = next(p for p in pids.values() if p != mine)
            os.kill(victim, signal.SIGKILL)
            done.append(victim)

    with ResultTable(tmp_path / "kill.csv") as table:
        stats = run_sweep(runs, table, client, on_row=kill_the_other)
    rows = read_rows(tmp_path / "kill.csv")
    assert stats["errors"] == 0 and sorted(r["run_id"] for r in rows) == sorted(r.run_id for r in runs)
    assert all(r["outcome"] in ("converged", "not_converged") for r in rows)


def test_parameters_reach_the_scenario():
    from usvs.pipeline.sweep.tasks import CalibrationParams, ProbeParams, _instrument_scenario, InstrumentParams
    from usvs.pipeline.sweep.tasks import _probe_scenario

    p = ProbeParams.model_validate({"scenario": "paper-1", "task.gain": 0.5, "calibration_error.pixel_size_pct": 10.0,
                                    "calibration_error.translation_mm": 4.0})
    sc = _probe_scenario(p, seed=3)
    assert sc.gain == 0.5 and np.allclose(sc.pixel_assumed_m, np.multiply(sc.pixel_true_m, 1.1))
    off = (sc.nMs_true.inverse() * sc.nMs_assumed)
    assert np.isclose(np.linalg.norm(off.translation), 4e-3) and np.allclose(off.rotation, np.eye(3))
    assert _probe_scenario(CalibrationParams.model_validate({"scenario": "paper-2"}), 3).nMs_assumed != sc.nMs_true
    q = InstrumentParams.model_validate({"scenario": "large-displacement", "perturb.rotation_deg": 4.0,
                                         "perturb.translation_mm": 2.0})
    base, moved = _instrument_scenario(q, 5, perturb=False), _instrument_scenario(q, 5)
    assert np.isclose(np.degrees(np.linalg.norm(np.subtract(moved.start_zxy, base.start_zxy))), 4.0)
    assert np.isclose(abs(moved.start_depth_m - base.start_depth_m), 2e-3)
    with pytest.raises(ValueError, match="unknown parameter"):
        ProbeParams.model_validate({"perturb.colour": 1.0})


def test_instrument_task_row():
    row = execute("instrument", {"steps": 30, "perturb.rotation_deg": 2.0}, seed=2)
    assert row["outcome"] in ("converged", "not_converged", "held") and row["error"] is None
    assert row["result.steps"] == 30 and np.isfinite(row["result.band.mm"])


@pytest.mark.slow
def test_calibration_and_track_tasks_and_their_commands_on_workers(tmp_path, capsys):
    row = execute("calibration", {"features": "ideal", "poses": 6, "trial_seed": 1}, seed=0)
    assert row["outcome"] == "converged" and row["result.translation_error_mm"] < 0.5
    row = execute("track", {"condition": "static", "frames": 10}, seed=0)
    assert row["outcome"] == "ok" and row["result.usvs.rmse_px"] < 1.0
    args = ["calibrate", "--features", "ideal", "--poses", "5", "--trials", "2", "--json", "--no-progress"]
    assert main(args + ["--out", str(tmp_path / "serial.json")]) == 0
    serial = capsys.readouterr().out
    assert main(args + ["--out", str(tmp_path / "workers.json"), "--workers", "2"]) == 0
    import json

    a, b = json.loads(serial), json.loads(capsys.readouterr().out)
    assert a["runs"] == b["runs"] and a["stats"] == b["stats"]  # the trials on workers: the same figures


@pytest.mark.slow
def test_bench_scaling_reports_both_rates(tmp_path, capsys):
    spec = tmp_path / "s.toml"
    spec.write_text('name = "s"\n[[study]]\ntask = "probe"\nset = { features = "ideal", steps = 400 }\n'
                    'repetitions = 6\n')
    assert main(["sweep", str(spec), "--bench-scaling", "--runs", "6", "--json", "--no-progress"]) == 0
    import json

    res = json.loads(capsys.readouterr().out)
    assert res["runs_per_s_1"] > 0 and res["runs_per_s_2"] > 0
    assert res["speedup"] == pytest.approx(res["runs_per_s_2"] / res["runs_per_s_1"])
    assert res["errors_1"] == res["errors_2"] == 0 and res["dispatch_overhead_s_1"] < 0.25
