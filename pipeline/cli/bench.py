"""``usvs bench render|track|servo|memory|latency|faults|real``: benchmarks that print figures and their ratios to targets."""
from __future__ import annotations

from usvs.pipeline.cli.common import (add_output_options, announce_kernel_compilation, nonnegative_int, positive_int,
                                      print_result, show_help, whole_number_at_least)

__all__ = ["add_parser", "run"]

RENDER_FRAMES = 200  # default timed frames of bench render
TRACK_FRAMES = 120  # default frames per condition of bench track
MAX_FRAMES = 100_000  # --frames, --steps: beyond this a benchmark is a typo (hours), refused
bounded_count = whole_number_at_least(1, MAX_FRAMES)


def add_parser(subparsers):
    from usvs.pipeline.bench.servo import SERVO_BENCH_STEPS

    p = subparsers.add_parser("bench", help="benchmarks that print figures and ratios to their targets",
                              description="Benchmarks. Each prints a summary, or one JSON object with --json.")
    p.set_defaults(command_parser=p)
    benches = p.add_subparsers(dest="bench", metavar="BENCH")
    b = benches.add_parser("render", help="renderer speed, speckle statistics and memory",
                           description="Render the default 720x576 string scene with a tissue speckle background "
                                       "and report frames per second (median over frames, single process), "
                                       "ms per frame, speckle SNR, the speckle's measured shift under a (7, 5) px "
                                       "in-plane probe motion (phase correlation), and memory growth. "
                                       "Target: 200 frames/s.")
    b.add_argument("--frames", type=bounded_count, default=RENDER_FRAMES,
                   help=f"timed frames (default: {RENDER_FRAMES})")
    b.add_argument("--scene", default="strings", metavar="NAME|PATH", help="scenario (default: strings)")
    add_output_options(b)
    b = benches.add_parser("track", help="tracker accuracy over a matrix of rendered conditions, with baselines",
                           description="Render seeded sequences with ground truth over a matrix of conditions "
                                       "(contrast 5/10/20 dB over the speckle mean, separation down to merging, "
                                       "static/slow/ramp/heartbeat motion, speckle decorrelation, reverberation, "
                                       "dropout frames, a convex array's wires off axis at 10/20/30 dB) and score the "
                                       "usvs tracker with and without Kalman smoothing (on convex frames also without "
                                       "the array's apex, 'usvs-noapex', with errors along and across the arc) and a "
                                       "cv2.SimpleBlobDetector baseline on the same frames.")
    b.add_argument("--frames", type=bounded_count, default=TRACK_FRAMES,
                   help=f"frames per condition (default: {TRACK_FRAMES})")
    b.add_argument("--conditions", nargs="+", default=None, metavar="NAME",
                   help="run only these conditions (default: all)")
    b.add_argument("--report", default=None, metavar="DIR",
                   help="write the table (Markdown, JSON) and PNG plots (error CDF, trajectories, error over time)")
    b.add_argument("--seed", type=nonnegative_int, nargs="+", default=None, metavar="N",
                   help="the tissue's speckle realisation of every condition (default: the one the README's figures "
                        "come from); several: each condition on each, its figures over all their frames")
    _add_workers_options(b)
    add_output_options(b)
    b = benches.add_parser("servo", help="closed-loop rates on rendered and tracked images, against 100 iterations/s",
                           description="Run the closed loops on rendered and tracked images (the probe on paper-1 "
                                       "and on paper-2, whose assumed calibration is ~10 % off, the instrument on "
                                       "heartbeat) and print their rates: the whole loop (rendering "
                                       "the frame included) and the controller alone (tracking, control, robot: what "
                                       "runs against a real scanner), with their ratios to 100 iterations/s.")
    b.add_argument("--steps", type=bounded_count, default=SERVO_BENCH_STEPS,
                   help=f"iterations per loop (default: {SERVO_BENCH_STEPS})")
    add_output_options(b)
    _add_memory_parser(benches)
    _add_latency_parser(benches)
    _add_faults_parser(benches)
    _add_real_parser(benches)


def _add_real_parser(benches):
    b = benches.add_parser("real", help="the tracker on a real PLUS recording against PLUS fCal's own segmentation",
                           description="Track every frame of a real PLUS N-wire recording as `usvs track REC --points "
                                       "N --freehand` does (automatic mask, grain, seeding) and compare each tracked "
                                       "point with fCal's SegmentedPoints of the same frame (frames by index, checked "
                                       "on their time stamps; points by position): matched dots, identity switches, "
                                       "RMSE, p95 and bias (px), the point-frames that differ by more than 2 px.")
    b.add_argument("--recording", required=True, metavar="REC", help="the PLUS recording (.igs.mha, ...)")
    b.add_argument("--plus-results", required=True, metavar="XML|CSV",
                   help="fCal's results XML or the CSV extracted from it")
    b.add_argument("--section", choices=("CalibrationData", "ValidationData"), default="CalibrationData",
                   help="which recording of the results XML REC is (default: CalibrationData)")
    b.add_argument("--points", type=positive_int, default=None, help="points to track (default: PLUS's dots per frame)")
    b.add_argument("--report", default=None, metavar="DIR",
                   help="write tracks.csv, real.json, frame.png (a frame with both point sets) and errors.png")
    add_output_options(b)


def _add_memory_parser(benches):
    from usvs.pipeline.bench.memory import MEMORY_BENCH_STEPS, MEMORY_TASKS

    b = benches.add_parser("memory", help="a servo run's memory for N and 10 N steps, records streamed or kept",
                           description="Run the probe loop on paper-1 (or the instrument on rotate180) with exact "
                                       "features for N and 10 N steps as usvs servo runs it (each step's record to "
                                       "the sinks, none kept), then keeping every record, and print each run's "
                                       "peak traced memory (tracemalloc) and RSS growth with the 10 N / N ratio. "
                                       "Target: a streamed ratio near 1.")
    b.add_argument("--steps", type=bounded_count, default=MEMORY_BENCH_STEPS,
                   help=f"N, the short run's steps (default: {MEMORY_BENCH_STEPS}; the long run is 10 N)")
    b.add_argument("--task", choices=tuple(MEMORY_TASKS), default="probe", help="the loop (default: probe)")
    add_output_options(b)


def _add_latency_parser(benches):
    b = benches.add_parser("latency", help="latency x gain stability map of paper-1 and rotate180",
                           description="Sweep the acquisition-to-feature latency and the gain on paper-1 (probe) and "
                                       "rotate180 (instrument), exact features in the timed loop, without and with "
                                       "the model's prediction; each run converged, oscillating or diverged, against "
                                       "the continuous-time bound lambda * tau < pi/2 of a first-order loop with a "
                                       "pure delay.")
    b.add_argument("--dense", action="store_true", help="a 13 x 13 grid per task (minutes more)")
    b.add_argument("--predict", choices=("none", "model", "both"), default="both",
                   help="without prediction (a pure delay), with the model's, or both (default)")
    b.add_argument("--report", default=None, metavar="DIR", help="write latency.json and the map latency.png")
    add_output_options(b)


def _add_faults_parser(benches):
    from usvs.pipeline.bench.faults import FAULT_CASES

    b = benches.add_parser("faults", help="fault-injection matrix on both tasks: converged, held safely or unsafe",
                           description="Run paper-1 (probe) and rotate180 (instrument) on rendered, tracked images "
                                       "under each fault (dropped frames and bursts, a frozen stream, a latency "
                                       "spike, an acoustic shadow, a spurious blob, swapped and jumping points, lost "
                                       "robot commands) and classify each case: converged, held still safely (with "
                                       "the reason) or unsafe (a command beyond the limits, motion while blind "
                                       "beyond the watchdog time, a NaN, acting on swapped or wrong points). "
                                       "Invariant: 0 unsafe.")
    b.add_argument("--cases", nargs="+", default=None, metavar="NAME",
                   help=f"run only these cases (default: all: {', '.join(FAULT_CASES)})")
    b.add_argument("--report", default=None, metavar="DIR", help="write faults.json and faults.md")
    add_output_options(b)


def run(args) -> int:
    handler = {"render": _run_render, "track": _run_track, "servo": _run_servo, "latency": _run_latency,
               "faults": _run_faults, "real": _run_real, "memory": _run_memory}.get(args.bench)
    if handler is None:
        show_help(args.command_parser)
    return handler(args)


def _run_render(args) -> int:
    from usvs.pipeline.bench.render import bench_render

    announce_kernel_compilation(("render",))
    res = bench_render(args.scene, args.frames, progress=not args.no_progress)
    return print_result(res, args.json, _render_summary)


def _render_summary(res: dict) -> str:
    return (f"render bench ({res['image_size'][0]}x{res['image_size'][1]}, {res['scene']}, "
            f"{res['threads']} threads): {res['fps']:.1f} frames/s median "
            f"({res['ms_per_frame']:.2f} ms/frame, fastest {res['ms_per_frame_min']:.2f}, p95 "
            f"{res['ms_per_frame_p95']:.2f} ms), "
            f"target {res['target_fps']} -> ratio {res['ratio_to_target']:.2f}; speckle SNR "
            f"{res['speckle_snr']:.3f} (Rayleigh 1.913); speckle shift under a (7, 5) px probe motion "
            f"({res['speckle_shift_px'][0]:.2f}, {res['speckle_shift_px'][1]:.2f}) px (tissue: (-7, -5)); "
            f"memory growth {res['memory_growth_mb']:.1f} MB over {res['frames']} frames{_steal_note(res)}\n"
            "  per stage, mean ms/frame: " + ", ".join(f"{k} {v:.2f}" for k, v in res["stage_ms_per_frame"].items()))


def _run_track(args) -> int:
    from usvs.pipeline.bench.track import SPECKLE_SEED, bench_track, select_conditions
    from usvs.pipeline.cli.sweep import engine_client
    from usvs.pipeline.io.paths import check_outputs

    select_conditions(args.conditions)  # an unknown name: the error, before anything runs
    check_outputs(folders={"--report": args.report})
    announce_kernel_compilation(("render", "vision"))
    with engine_client(args) as client:
        res = bench_track(args.frames, args.conditions, args.report, progress=not args.no_progress, client=client,
                          seed=SPECKLE_SEED if args.seed is None else args.seed)
    return print_result(res, args.json, _track_summary)


def _add_workers_options(b):
    """``--workers`` / ``--scheduler``: the conditions on Dask workers (``usvs sweep``'s engine; each
    tracker's latency then measured beside the other conditions' runs)."""
    from usvs.pipeline.cli.sweep import add_workers_options

    add_workers_options(b)


def _track_summary(res: dict) -> str:
    from usvs.pipeline.bench.track import table

    t = res["targets"]
    return (table(res) + "\n"
            f"default condition (speckle seed {', '.join(map(str, res['seeds']))}): RMSE {res['rmse_px']:.3f} px (target {t['rmse_px']:g}), p95 {res['p95_px']:.3f} px "
            f"({t['p95_px']:g}), detection rate {res['detection_rate']:.3f} ({t['detection_rate']:g}), identity "
            f"switches over the matrix {res['id_switches']} ({t['id_switches']:g}), {res['fps']:.0f} frames/s "
            f"({t['fps']:g}); SimpleBlobDetector RMSE {res['baseline_rmse_px']:.3f} px (ratio "
            f"{res['baseline_rmse_px'] / res['rmse_px']:.2f}, target {t['baseline_ratio']:g}){_steal_note(res)}")


def _run_servo(args) -> int:
    from usvs.pipeline.bench.servo import bench_servo

    announce_kernel_compilation(("render", "vision"))
    res = bench_servo(args.steps, progress=not args.no_progress)
    return print_result(res, args.json, _servo_summary)


def _servo_summary(res: dict) -> str:
    r = res["ratios_to_target"]
    return (f"servo bench ({res['steps']} iterations each, images rendered and tracked): probe paper-1 "
            f"{res['probe_paper1_loop_hz']:.0f} it/s (ratio {r['probe_loop']:.2f}), paper-2 "
            f"{res['probe_paper2_loop_hz']:.0f} it/s (ratio {r['probe_paper2_loop']:.2f}); instrument heartbeat "
            f"{res['instrument_heartbeat_loop_hz']:.0f} it/s (ratio {r['instrument_loop']:.2f}), controller alone "
            f"{res['instrument_heartbeat_controller_hz']:.0f} it/s (ratio {r['instrument_controller']:.2f}); target "
            f"{res['target_hz']:.0f} it/s{_steal_note(res)}")


def _run_memory(args) -> int:
    from usvs.pipeline.bench.memory import bench_memory

    res = bench_memory(args.steps, args.task, progress=not args.no_progress)
    return print_result(res, args.json, _memory_summary)


def _memory_summary(res: dict) -> str:
    def run(r):
        return f"{r['peak_mb']:.2f} MB peak (RSS +{r['rss_growth_mb']:.1f} MB, {r['wall_s']:.1f} s)"

    n, n10 = res["steps"]
    lines = [f"memory bench ({res['task']} {res['scenario']}, exact features, {n} and {n10} steps):"]
    for mode, r in res["runs"].items():
        lines.append(f"  records {mode}: {n} steps {run(r['short'])}, {n10} steps {run(r['long'])}: "
                     f"ratio {res['peak_ratio_long_to_short'][mode]:.2f}")
    lines.append(f"  target: streamed ratio <= {res['target_ratio']:.2f} -> "
                 f"{'flat' if res['streamed_flat'] else 'NOT flat'}")
    return "\n".join(lines)


def _run_latency(args) -> int:
    from usvs.pipeline.bench.latency import PREDICT_MODES, bench_latency

    from usvs.pipeline.io.paths import check_outputs

    check_outputs(folders={"--report": args.report})
    modes = PREDICT_MODES if args.predict == "both" else (args.predict,)
    res = bench_latency(args.dense, modes, args.report, progress=not args.no_progress)
    return print_result(res, args.json, _latency_summary)


def _latency_summary(res: dict) -> str:
    parts = [f"{mode}: " + ", ".join(f"{n} {c}" for c, n in counts.items()) for mode, counts in res["counts"].items()]
    line = (f"latency bench ({len(res['results'])} runs on exact features, paper-1 and rotate180): prediction "
            + "; prediction ".join(parts) + "; converged beyond lambda tau = pi/2: "
            + ", ".join(f"{m} {n}" for m, n in res["beyond_bound_converged"].items()))
    return line + (f"; report {', '.join(res['report'])}" if res.get("report") else "")


def _run_faults(args) -> int:
    from usvs.pipeline.bench.faults import bench_faults
    from usvs.pipeline.io.paths import check_outputs

    check_outputs(folders={"--report": args.report})
    if args.cases:
        bench_faults(args.cases, tasks=())  # an unknown case: the error, before anything runs
    announce_kernel_compilation(("render", "vision"))
    res = bench_faults(args.cases, report=args.report, progress=not args.no_progress)
    return print_result(res, args.json, _faults_summary)


def _faults_summary(res: dict) -> str:
    lines = [f"{r['task']:<10} {r['case']:<14} {r['outcome']:<13} {r['unsafe_reason'] or r['held_reason'] or ''}"
             for r in res["results"]]
    return "\n".join(lines + [f"faults bench: {res['unsafe']} unsafe of {res['cases']} cases ({res['converged']} "
                              f"converged, {res['held']} held still safely, {res['not_converged']} not converged)"])


def _run_real(args) -> int:
    from usvs.pipeline.bench.real import bench_real, summary_line
    from usvs.pipeline.cli.common import progress
    from usvs.pipeline.io.paths import check_outputs

    check_outputs([args.recording, args.plus_results], folders={"--report": args.report})
    announce_kernel_compilation(("vision",))
    with progress(0, "bench real", not args.no_progress) as bar:
        res = bench_real(args.recording, args.plus_results, args.points, args.report, bar, args.section)
    return print_result(res, args.json, summary_line)


def _steal_note(res: dict) -> str:
    """The CPU steal during a benchmark, for its summary (rates on a shared host move with it)."""
    f = res.get("cpu_steal_fraction")
    return "" if f is None else f"; CPU steal during the run {100 * f:.0f} % (time the host gave other guests)"
