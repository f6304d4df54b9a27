"""``usvs bench servo``: closed-loop rates on rendered and tracked images, against 100 iterations/s.

Three loops run on images (render, track, control, robot): the probe on ``paper-1`` and on
``paper-2`` (assumed calibration ~10 % off), the instrument on ``heartbeat``.  The instrument
loop also reports its controller alone (tracking, control, robot: what runs against a real
scanner, without the rendering).
"""
from __future__ import annotations

import sys

from usvs.pipeline.bench.machine import CpuSteal

__all__ = ["bench_servo", "SERVO_TARGET_HZ", "SERVO_BENCH_STEPS"]

SERVO_TARGET_HZ = 100.0  # iterations per second a loop is measured against
SERVO_BENCH_STEPS = 300  # default iterations per loop
_LOOPS = 3  # loops run one after the other, on one progress bar


def bench_servo(steps: int = SERVO_BENCH_STEPS, progress: bool = True) -> dict:
    """Run the three loops for ``steps`` iterations each; returns the JSON-able result.

    Rates are in iterations per second of wall time, ratios against :data:`SERVO_TARGET_HZ`.
    """
    from tqdm import tqdm

    from usvs.pipeline.servo.instrument import load_instrument_scenario, run_instrument_servo
    from usvs.pipeline.servo.probe import load_probe_scenario, run_probe_servo

    target = SERVO_TARGET_HZ
    with tqdm(total=_LOOPS * steps, desc="servo bench", unit="frame", disable=not progress, file=sys.stderr,
              leave=False) as bar, CpuSteal() as steal:
        probe, _ = run_probe_servo(load_probe_scenario("paper-1"), "images", steps, progress=bar, keep_records=False)
        probe2, _ = run_probe_servo(load_probe_scenario("paper-2"), "images", steps, progress=bar, keep_records=False)
        ins, _ = run_instrument_servo(load_instrument_scenario("heartbeat"), source="images", steps=steps,
                                      progress=bar, keep_records=False)
    return {"bench": "servo", "steps": steps, "target_hz": target, "cpu_steal_fraction": steal.fraction,
            "probe_paper1_loop_hz": probe["loop_hz"], "probe_paper2_loop_hz": probe2["loop_hz"],
            "instrument_heartbeat_loop_hz": ins["loop_hz"], "instrument_heartbeat_controller_hz": ins["controller_hz"],
            "ratios_to_target": {"probe_loop": probe["loop_hz"] / target,
                                 "probe_paper2_loop": probe2["loop_hz"] / target,
                                 "instrument_loop": ins["loop_hz"] / target,
                                 "instrument_controller": ins["controller_hz"] / target}}
