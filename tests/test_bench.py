"""The benchmarks behind ``usvs bench``: what they report, on a few iterations."""
import io
import json

import pytest

from usvs.pipeline.bench import machine
from usvs.pipeline.cli import main


def test_cpu_steal_is_a_fraction_of_the_machine_time(monkeypatch):
    """The steal share comes from two readings of /proc/stat's cpu line (steal: its 8th column)."""
    lines = iter(["cpu  100 0 50 800 0 0 0 50 0 0\n", "cpu  200 0 100 1500 0 0 0 200 0 0\n"])
    monkeypatch.setattr("builtins.open", lambda *a, **k: io.StringIO(next(lines)))
    with machine.CpuSteal() as steal:
        pass
    assert steal.fraction == pytest.approx(150 / 1000)  # steal 50 -> 200 of a total 1000 -> 2000


def test_cpu_steal_is_none_without_a_steal_column(monkeypatch):
    monkeypatch.setattr("builtins.open", lambda *a, **k: io.StringIO("cpu  100 0 50 800\n"))
    with machine.CpuSteal() as steal:
        pass
    assert steal.fraction is None


def test_resident_memory_is_some_megabytes():
    assert 1.0 < machine.rss_mb() < 1e5


def test_bench_servo_rates_and_their_ratios(capsys):
    from usvs.pipeline.bench.servo import SERVO_TARGET_HZ

    assert main(["bench", "servo", "--steps", "2", "--json", "--no-progress"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["bench"] == "servo" and res["steps"] == 2 and res["target_hz"] == SERVO_TARGET_HZ
    rates = {"probe_loop": "probe_paper1_loop_hz", "probe_paper2_loop": "probe_paper2_loop_hz",
             "instrument_loop": "instrument_heartbeat_loop_hz",
             "instrument_controller": "instrument_heartbeat_controller_hz"}
    for ratio, rate in rates.items():
        assert res[rate] > 0 and res["ratios_to_target"][ratio] == pytest.approx(res[rate] / SERVO_TARGET_HZ)
    # the controller alone is faster than the loop that also renders
    assert res["instrument_heartbeat_controller_hz"] > res["instrument_heartbeat_loop_hz"]
    assert main(["bench", "servo", "--steps", "2", "--no-progress"]) == 0
    assert capsys.readouterr().out.startswith("servo bench (2 iterations each")


def test_an_unknown_track_condition_is_named_before_anything_runs():
    from usvs.pipeline.bench.track import CONDITIONS, select_conditions

    assert select_conditions(None) == list(CONDITIONS)
    assert [c.name for c in select_conditions(["dropout", "default"])] == ["default", "dropout"]
    with pytest.raises(ValueError, match="unknown condition.*nosuch"):
        select_conditions(["default", "nosuch"])
