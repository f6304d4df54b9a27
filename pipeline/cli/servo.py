"""``usvs servo probe`` and ``usvs servo instrument``: the closed visual-servoing loops."""
from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from usvs.pipeline.cli.common import (add_output_options, add_recording_options, announce_kernel_compilation, nonnegative_int,
                                      positive_int, print_result, progress, show_help)
from usvs.pipeline.io.paths import check_outputs

__all__ = ["add_parser", "run", "run_servo_probe", "servo_line"]

RENDER_SEED_HELP = ("seed of the rendered scatterer field and electronic noise (default: the render scenario's): "
                    "another seed, another speckle realisation")
RECORD_HELP = ("write the loop's frames and poses as a PLUS / 3D Slicer tracked recording (.igs.mha, .seq.mha, .mhd, "
               ".seq.nrrd): ProbeToTracker, the true ImageToProbe calibration, timestamps; needs image frames")
#: the parts of usvs whose kernels a loop on rendered and tracked images compiles
IMAGE_PARTS = ("render", "vision")
#: what a servo recording keeps: every iteration's tracks and series, every 2nd frame image (JPEG 70)
RECORDING_OPTIONS = {"jpeg_quality": 70, "image_every": 2}


def add_parser(subparsers):
    p = subparsers.add_parser("servo", help="closed visual-servoing loops", description="Closed visual-servoing loops.")
    p.set_defaults(command_parser=p)
    loops = p.add_subparsers(dest="servo", metavar="LOOP")
    _add_probe_parser(loops)
    _add_instrument_parser(loops)


def _add_probe_parser(loops):
    q = loops.add_parser("probe", help="probe guidance on a crossed-string phantom (Krupa & Chaumette 2006)",
                         description="A 6-DOF robot moves the probe so that the two string crossings reach their "
                                     "image targets while a theta-u secondary task orients the probe (redundancy "
                                     "formalism), the line directions estimated on line by recursive least squares.")
    q.add_argument("--scenario", default="paper-1", metavar="paper-1|paper-2|PATH",
                   help="servo scenario (default: paper-1; paper-2 has the spatial parameters ~10 %% off)")
    q.add_argument("--features", choices=("ideal", "images"), default="images",
                   help="exact geometric crossings (the paper's simulation) or rendered B-mode frames tracked "
                        "by the blob tracker (default)")
    q.add_argument("--robot", choices=("none", "ur5"), default="none",
                   help="none: integrate the end-effector screw over SE3 (the paper's simulator); ur5: drive a UR5 "
                        "arm in joint velocity (damped least squares, joint limits; base placement from the scenario)")
    q.add_argument("--steps", type=positive_int, default=None, help="iterations (default: the scenario's)")
    add_recording_options(q)
    q.add_argument("--plots", default=None, metavar="DIR", help="write the paper's figures for the run as PNG")
    q.add_argument("--record", default=None, metavar="FILE", help=RECORD_HELP)
    q.add_argument("--seed", type=nonnegative_int, default=None, help=RENDER_SEED_HELP)
    q.add_argument("--source", type=_probe_source, default=None, metavar="igtl://HOST:PORT",
                   help="close the loop on a live OpenIGTLink scanner (usvs serve, PLUS Server) instead of the "
                        "simulator; the command goes back over the same link (README: Live link)")
    _add_faults_option(q)
    add_output_options(q)


def _add_instrument_parser(loops):
    q = loops.add_parser("instrument", help="instrument guidance through a trocar (Vitrani et al. 2007) with a UR5",
                         description="A UR5 moves a two-jaw instrument through a trocar so that the two jaw/plane "
                                     "crossings reach their image target: features s1 or s2, the simplified "
                                     "Jacobians J_i(pi,0) (eqs. 7-9), gain adaptation on delta (eqs. 12-16), the "
                                     "6-DOF mapping through the trocar (eqs. 17-18) with or without the fulcrum "
                                     "correction (eqs. 19-21).")
    q.add_argument("--scenario", default="rotate180", metavar="NAME|PATH",
                   help="rotate180, large-displacement, fulcrum, heartbeat, or a scenario TOML file "
                        "(default: rotate180)")
    q.add_argument("--features", choices=("s1", "s2"), default=None, help="feature set (default: the scenario's)")
    q.add_argument("--gain-adaptation", choices=("on", "off"), default=None,
                   help="gain adaptation on delta, eqs. 12-16 (default: the scenario's)")
    q.add_argument("--fulcrum", choices=("closed", "open"), default=None,
                   help="fulcrum correction u_T = lambda eps_T (closed, eq. 19) or u_T = 0 (open)")
    q.add_argument("--source", type=_instrument_source, default=None, metavar="ideal|images|igtl://HOST:PORT",
                   help="ideal: the exact jaw/plane crossings; images: B-mode frames rendered (the scenario's render "
                        "scene: tissue, blood pool, metal jaws) and the two jaw echoes tracked (default: the "
                        "scenario's; heartbeat: images); igtl://HOST:PORT: a live OpenIGTLink scanner")
    q.add_argument("--steps", type=positive_int, default=None, help="iterations (default: the scenario's)")
    add_recording_options(q, "the run (the UR5 from its URDF)")
    q.add_argument("--plots", default=None, metavar="DIR", help="write image trajectories and errors as PNG")
    q.add_argument("--record", default=None, metavar="FILE", help=RECORD_HELP + " (--source images)")
    q.add_argument("--seed", type=nonnegative_int, default=None, help="--source images: " + RENDER_SEED_HELP)
    _add_faults_option(q)
    add_output_options(q)


def _instrument_source(text: str) -> str:
    """An argparse type: ideal, images or an igtl:// URL."""
    if text in ("ideal", "images") or text.startswith("igtl://"):
        return text
    raise argparse.ArgumentTypeError(f"must be ideal, images or igtl://HOST:PORT, got {text!r}")


def _probe_source(text: str) -> str:
    """An argparse type: an igtl:// URL (the probe's simulated frames are chosen by ``--features``)."""
    if text.startswith("igtl://"):
        return text
    hint = " (the simulator's frames: --features ideal|images)" if text in ("ideal", "images") else ""
    raise argparse.ArgumentTypeError(f"must be igtl://HOST:PORT, a live scanner, got {text!r}{hint}")


def _add_faults_option(q):
    q.add_argument("--faults", default=None, metavar="SPEC",
                   help="inject faults: [faults] fields as name=value pairs separated by commas, over the "
                        "scenario's, e.g. drop_probability=0.1,drop_burst=3 or shadow_at=60,shadow_frames=20 "
                        "(the loop then runs in time: see [timing])")


def run(args) -> int:
    from usvs.pipeline.cli.serve import is_live_source, run_live_servo

    if args.servo in ("probe", "instrument") and is_live_source(args.source):
        return run_live_servo(args, args.servo)
    if args.servo == "instrument":
        return _run_instrument(args)
    if args.servo != "probe":
        show_help(args.command_parser)
    res = run_servo_probe(args.scenario, args.features, args.steps, args, args.plots, not args.no_progress,
                          args.robot, args.seed, args.record, args.faults)
    return print_result(res, args.json, servo_line)


def run_servo_probe(scenario: str, features: str, steps: int | None, recording, plots, show_progress: bool,
                    robot: str = "none", seed: int | None = None, record: str | None = None,
                    faults: str | None = None) -> dict:
    """Run the probe loop (``recording``: the parsed Rerun options of
    :func:`usvs.pipeline.cli.common.add_recording_options`; plots, the PLUS ``record`` and the
    ``--faults`` spec as asked); returns its summary dict.  Each step's record goes to the sinks
    (recording, PLUS record, the plots' bounded history, the running summary) and is not kept."""
    from usvs.pipeline.io.history import ProbePlotHistory
    from usvs.pipeline.io.plots import write_probe_plots
    from usvs.pipeline.io.recording import Recorder
    from usvs.pipeline.servo.faults import parse_faults
    from usvs.pipeline.servo.probe import load_probe_scenario, run_probe_servo

    sc = dataclasses.replace(load_probe_scenario(scenario), render_seed=seed)
    _check_steps(steps)
    check_outputs([scenario], files={"--rrd": recording.rrd, "--record": record}, folders={"--plots": plots})
    sc = dataclasses.replace(sc, faults=parse_faults(faults, sc.faults))
    recorder = Recorder.from_args(recording, "probe", **RECORDING_OPTIONS)
    if recorder:
        rs = sc.render_scenario()  # the probe as the world renders it: the scenario's true pixel size
        recorder.log_scene(dataclasses.replace(rs.probe, pixel_size_m=tuple(sc.pixel_true_m)), rs.scene, sc.start)
    sink = _plus_sink(record, features == "images", "--features images", sc.render_scenario().probe,
                      sc.pixel_true_m, sc.nMs_true)
    lines = [r.line for r in sc.render_scenario().scene.reflectors]
    history = ProbePlotHistory(sc, len(lines)) if plots else None
    announce_kernel_compilation(IMAGE_PARTS if features == "images" else ())
    try:
        with progress(int(steps or sc.steps), f"servo {sc.name}", show_progress) as bar:
            summary, _ = run_probe_servo(sc, features, steps, _tee(recorder, sink, history), bar, robot=robot,
                                         keep_records=False)
    except KeyboardInterrupt:  # Ctrl-C, SIGTERM: the figures of the steps run so far are written too
        if history is not None and history.series.count:
            write_probe_plots(plots, history, sc, lines)
        raise
    finally:
        _close(recorder, sink)
    if plots:
        summary["plots"] = [str(p) for p in write_probe_plots(plots, history, sc, lines)]
    summary["rrd"] = recording.rrd
    summary["record"] = str(record) if record else None
    return summary


def _check_steps(steps: int | None) -> None:
    """``--steps`` within the scenarios' bound (:data:`~usvs.pipeline.servo.probe_scenario.MAX_STEPS`,
    a bound on time); ValueError otherwise."""
    from usvs.pipeline.servo.probe_scenario import MAX_STEPS

    if steps is not None and steps > MAX_STEPS:
        raise ValueError(f"--steps {steps}: out of range (allowed: at most {MAX_STEPS:,} steps)")


def _plus_sink(record: str | None, has_images: bool, needs: str, probe, pixel_size_m, nMs):
    """The PLUS recording sink of ``--record`` (None without it); needs a loop on images."""
    if not record:
        return None
    if not has_images:
        raise ValueError(f"--record {record}: a tracked recording needs image frames; run with {needs}")
    from usvs.pipeline.io.plus_record import PlusRecordSink

    return PlusRecordSink(record, pixel_size_m, probe.center_px, nMs)


def _tee(*sinks):
    """The loop's sink: the Rerun recorder, the PLUS record, the plots' history, some or none."""
    sinks = [s for s in sinks if s is not None]
    if len(sinks) < 2:
        return sinks[0] if sinks else None
    from usvs.pipeline.io.plus_record import Tee

    return Tee(*sinks)


def _close(*sinks):
    for s in sinks:
        if s is not None:
            s.close()


def servo_line(res: dict) -> str:
    """The one-line summary of a probe run."""
    d = res["line_direction_error_deg"]
    line = (f"{res['scenario']} ({res['features']}): {'converged' if res['converged'] else 'NOT converged'} after "
            f"{res['steps']} iterations, final error {res['final_error_px']:.3f} px (true crossings: "
            f"{res['final_true_error_px']:.3f} px; "
            f"{_reached_5px(res['iterations_to_5px'])}), theta-u {res['theta_u_final_deg']:.4f} deg, line directions off by "
            f"{', '.join(f'{v:.2f}' for v in d['after_10'] or [])} deg after 10 iterations, {res['loop_hz']:.0f} "
            f"iterations/s, {res['lost_frames']} lost frames, {res['id_switches']} identity switches")
    line += _speeds(res)
    fits = res.get("pair_fits") or {}
    if fits.get("tried"):
        line += f", the pair near its join fitted in {fits['taken']} of {fits['tried']} frames"
    if res.get("stopped_reason"):
        line += f"; held still {res['stopped_steps']} times (last: {res['stopped_reason']})"
    if res.get("rrd"):
        line += f"; recording {res['rrd']}"
    if res.get("record"):
        line += f"; tracked recording {res['record']}"
    return line


def _run_instrument(args) -> int:
    from usvs.pipeline.io.history import InstrumentPlotHistory
    from usvs.pipeline.io.plots import write_instrument_plots
    from usvs.pipeline.servo.instrument import load_instrument_scenario, run_instrument_servo

    from usvs.pipeline.servo.faults import parse_faults

    sc = dataclasses.replace(load_instrument_scenario(args.scenario), render_seed=args.seed)
    _check_steps(args.steps)
    check_outputs([args.scenario], files={"--rrd": args.rrd, "--record": args.record}, folders={"--plots": args.plots})
    sc = dataclasses.replace(sc, faults=parse_faults(args.faults, sc.faults))
    ga = None if args.gain_adaptation is None else args.gain_adaptation == "on"
    images = (args.source or sc.source) == "images"
    recorder = _instrument_recorder(args, sc)
    probe = sc.render_scenario().probe if args.record and images else None
    sink = _plus_sink(args.record, images, "--source images", probe, probe and probe.pixel_size_m, None)
    history = InstrumentPlotHistory() if args.plots else None
    announce_kernel_compilation(IMAGE_PARTS if images else ())
    try:
        with progress(int(args.steps or sc.steps), f"servo {sc.name}", not args.no_progress, unit="it") as bar:
            res, _ = run_instrument_servo(sc, args.features, ga, args.fulcrum, args.source, args.steps,
                                          _tee(recorder, sink, history), bar, keep_records=False)
    except KeyboardInterrupt:  # Ctrl-C, SIGTERM: the figures of the steps run so far are written too
        if history is not None and history.series.count:
            write_instrument_plots(args.plots, history, _plot_setup(sc, args, ga, images))
        raise
    finally:
        _close(recorder, sink)
    if args.plots:
        res["plots"] = [str(p) for p in write_instrument_plots(args.plots, history, res)]
    res["rrd"], res["record"] = args.rrd, args.record
    return print_result(res, args.json, _instrument_line)


def _plot_setup(sc, args, gain_adaptation, images: bool) -> dict:
    """What the instrument figures' titles say of a run (its summary's setup fields), from the
    scenario and the options, for a run that was interrupted before its summary."""
    return {"scenario": sc.name, "features": args.features or sc.features, "source": "images" if images else "ideal",
            "gain_adaptation": sc.gain_adaptation if gain_adaptation is None else gain_adaptation,
            "fulcrum": args.fulcrum or sc.fulcrum, "robot_integration_hz": sc.robot_integration_hz}


def _instrument_recorder(args, sc):
    """The recording of the instrument loop the options ask for (or None), its scene logged: the
    UR5 from its URDF, the trocar, the probe with the render scene's image plane."""
    from usvs.control import Robot

    from usvs.pipeline.io.recording import Recorder

    recorder = Recorder.from_args(args, "instrument", **RECORDING_OPTIONS)
    if recorder:
        recorder.log_instrument_scene(sc, Robot(wMb=sc.robot_base), sc.render_scenario().probe)
    return recorder


def _reached_5px(k: int | None) -> str:
    """When the feature error first fell below 5 px, in words."""
    return "never within 5 px" if k is None else f"within 5 px from iteration {k}"


def _instrument_line(res: dict) -> str:
    """The one-line summary of an instrument run."""
    images = res["source"] == "images"
    line = f"{_instrument_setup(res)}: {_instrument_outcome(res)}"
    if images:
        line += f" ({res['controller_hz']:.0f} without rendering)" + _instrument_band(res)
    if tr := res["tracking"]:
        line += (f", tracked jaws off the true echoes by {tr['bias_mm']:.3f} mm / {tr['bias_rad']:.4f} rad "
                 f"(jitter {tr['jitter_mm']:.3f} mm / {tr['jitter_rad']:.4f} rad)")
    if images:
        line += f", {res['lost_frames']} lost frames, {res['id_switches']} identity switches"
    line += _speeds(res)
    if res["stopped_reason"]:
        line += f"; held still: {res['stopped_reason']}"
    if res["rrd"]:
        line += f"; recording {res['rrd']}"
    if res.get("record"):
        line += f"; tracked recording {res['record']}"
    return line


def _speeds(res: dict) -> str:
    """What was commanded at most, and how often the safety layer cut it."""
    return (f", commanded at most {res['max_linear_speed_m_s']:.4f} m/s and {res['max_angular_speed_rad_s']:.3f} rad/s "
            f"({res['saturated_commands']} commands saturated)")


def _instrument_setup(res: dict) -> str:
    """Scenario, features, source, gain adaptation, fulcrum (and the joint integration rate)."""
    text = (f"{res['scenario']} ({res['features']} on {res['source']} features, gain adaptation "
            f"{'on' if res['gain_adaptation'] else 'off'}, fulcrum {res['fulcrum']}")
    if res["robot_integration_hz"]:
        text += f", joints integrated at {res['robot_integration_hz']:g} Hz"
    return text + ")"


def _instrument_outcome(res: dict) -> str:
    """Convergence, final error, delta, fulcrum error and the loop rate."""
    fe = res["final_error"]
    text = f"{'converged' if res['converged'] else 'NOT converged'} after {res['steps']} iterations, "
    text += (f"final error {fe['mm']:.4f} mm / {fe['rad']:.5f} rad, " if np.isfinite(fe["mm"])
             else "final error not measured, ")
    text += (f"delta {res['delta_start_mm']:.2f} mm at start, {res['min_delta_mm']:.2f} mm at least"
             if res["delta_start_mm"] is not None else "delta never measured")
    if res["points_merged"]:
        text += " (the blobs merged)"
    return text + (f", fulcrum error at most {res['fulcrum_error_max_mm']:.4f} mm, "
                   f"{res['loop_hz']:.0f} iterations/s")


def _instrument_band(res: dict) -> str:
    """The error band over the last iterations against the one allowed (a loop on images)."""
    band, allowed = res["band"], res["band_allowed"]
    return (f", error band {band['mm']:.3f} mm / {band['rad']:.4f} rad over the last {band['over_last_steps']} "
            f"iterations (allowed {allowed['mm']:.3f} mm / {allowed['rad']:.4f} rad)")
