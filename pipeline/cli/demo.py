"""``usvs demo``: the main job on built-in defaults, the probe-guidance loop on rendered and
tracked images (scenario paper-1), written to a Rerun recording."""
from __future__ import annotations

from usvs.pipeline.cli.common import add_output_options, add_recording_options, positive_int, print_result
from usvs.pipeline.cli.servo import run_servo_probe, servo_line

__all__ = ["add_parser", "run"]

DEMO_SCENARIO = "paper-1"
DEMO_RECORDING = "usvs-demo.rrd"


def add_parser(subparsers):
    p = subparsers.add_parser("demo", help="main job on built-in defaults: the closed probe-guidance loop (paper-1 on "
                                           "rendered and tracked images), written to a Rerun recording",
                              description="Run the main job on built-in defaults: Krupa & Chaumette's probe guidance "
                                          "(scenario paper-1), each iteration rendering the B-mode frame, tracking "
                                          "the two string crossings and servoing on them; writes a Rerun recording "
                                          "(open it with `usvs view FILE`; --spawn watches it live).")
    add_recording_options(p, f"the run (default: {DEMO_RECORDING})")
    p.set_defaults(rrd=DEMO_RECORDING)
    p.add_argument("--steps", type=positive_int, default=None, help="iterations (default: the scenario's, 800)")
    add_output_options(p)


def run(args) -> int:
    res = run_servo_probe(DEMO_SCENARIO, "images", args.steps, args, None, not args.no_progress)
    return print_result(res, args.json, lambda r: "demo: " + servo_line(r) + f" (open it with: usvs view {r['rrd']})")
