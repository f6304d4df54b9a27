"""The ``usvs`` command line.

Every command prints a short human summary (or, with ``--json``, exactly one JSON object on
stdout), shows a progress bar on stderr for long runs, and turns bad input into one line
``usvs: error: ...`` with exit status 2, keeping whatever was already written.
"""
from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

import usvs

from usvs.pipeline.io.jsonout import json_text

__all__ = ["main", "build_parser"]


def _progress(total: int, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit="frame", disable=not enabled, file=sys.stderr, leave=False)


def _whole_number_at_least(minimum: int):
    """An argparse type: a whole number >= ``minimum``."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
        if v < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {v}")
        return v
    return parse


_positive_int = _whole_number_at_least(1)
_nonnegative_int = _whole_number_at_least(0)


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (v > 0 and np.isfinite(v)):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return v


def _add_output_options(p: argparse.ArgumentParser, progress: bool = True):
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the summary")
    if progress:
        p.add_argument("--no-progress", action="store_true", help="hide the progress bar")


_RENDER_SEED_HELP = ("seed of the rendered scatterer field and electronic noise (default: the render scenario's): "
                     "another seed, another speckle realisation")


def _add_scene_options(p: argparse.ArgumentParser, default_scene: str = "strings"):
    p.add_argument("--scene", default=default_scene, metavar="NAME|PATH",
                   help=f"built-in scenario (strings, instrument) or a scenario TOML file (default: {default_scene})")
    p.add_argument("--medium", choices=("water", "tissue"), default=None,
                   help="override the scenario's medium: water tank (nearly anechoic) or tissue speckle")
    p.add_argument("--geometry", choices=("linear", "convex"), default=None,
                   help="override the probe geometry: linear array or convex (sector) array with scan conversion")
    p.add_argument("--motion", choices=("static", "path", "periodic"), default=None,
                   help="override the probe motion: static pose, the scenario's scripted path, or periodic "
                        "beating-heart-like motion")
    p.add_argument("--seed", type=_nonnegative_int, default=None, help="seed of the scatterer field and noise (default: scenario's)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="usvs",
        description="usvs: visual servoing on 2-D ultrasound images. Render speckle B-mode sequences with "
                    "ground truth, record runs to Rerun, benchmark.",
    )
    parser.add_argument("--version", action="version", version=f"usvs {usvs.__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("demo", help="main job on built-in defaults: the closed probe-guidance loop (paper-1 on "
                                    "rendered and tracked images), written to a Rerun recording",
                       description="Run the main job on built-in defaults: Krupa & Chaumette's probe guidance "
                                   "(scenario paper-1), each iteration rendering the B-mode frame, tracking the two "
                                   "string crossings and servoing on them; writes a Rerun recording (open it with "
                                   "`rerun FILE`).")
    p.add_argument("--rrd", default="usvs-demo.rrd", help="recording to write (default: usvs-demo.rrd)")
    p.add_argument("--steps", type=_positive_int, default=None, help="iterations (default: the scenario's, 800)")
    _add_output_options(p)

    p = sub.add_parser("render", help="render a B-mode sequence to PNG frames plus ground truth",
                       description="Render a sequence of B-mode frames. Writes DIR/frame_NNNNNN.png and "
                                   "DIR/sequence.jsonl (render parameters, then one line per frame with the "
                                   "probe pose and the true sub-pixel crossings).")
    _add_scene_options(p)
    p.add_argument("--frames", type=_positive_int, default=None,
                   help="number of frames (default: the scenario motion's natural length)")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--rrd", default=None, metavar="FILE", help="also write a Rerun recording")
    _add_output_options(p)

    p = sub.add_parser("servo", help="closed visual-servoing loops", description="Closed visual-servoing loops.")
    ssub = p.add_subparsers(dest="servo", metavar="LOOP")
    q = ssub.add_parser("probe", help="probe guidance on a crossed-string phantom (Krupa & Chaumette 2006)",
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
    q.add_argument("--steps", type=_positive_int, default=None, help="iterations (default: the scenario's)")
    q.add_argument("--rrd", default=None, metavar="FILE", help="write a Rerun recording of the run")
    q.add_argument("--spawn", action="store_true", help="also stream the run live to a newly spawned Rerun viewer")
    q.add_argument("--connect", default=None, metavar="URL",
                   help="also stream the run live to a running viewer, e.g. rerun+http://127.0.0.1:9876/proxy")
    q.add_argument("--plots", default=None, metavar="DIR", help="write the paper's figures for the run as PNG")
    q.add_argument("--seed", type=_nonnegative_int, default=None, help=_RENDER_SEED_HELP)
    _add_output_options(q)

    q = ssub.add_parser("instrument", help="instrument guidance through a trocar (Vitrani et al. 2007) with a UR5",
                        description="A UR5 moves a two-jaw instrument through a trocar so that the two jaw/plane "
                                    "crossings reach their image target: features s1 or s2, the simplified "
                                    "Jacobians J_i(pi,0) (eqs. 7-9), gain adaptation on delta (eqs. 12-16), the "
                                    "6-DOF mapping through the trocar (eqs. 17-18) with or without the fulcrum "
                                    "correction (eqs. 19-21).")
    q.add_argument("--scenario", default="rotate180", metavar="NAME|PATH",
                   help="rotate180, large-displacement, fulcrum, heartbeat, or a scenario TOML file (default: rotate180)")
    q.add_argument("--features", choices=("s1", "s2"), default=None, help="feature set (default: the scenario's)")
    q.add_argument("--gain-adaptation", choices=("on", "off"), default=None,
                   help="gain adaptation on delta, eqs. 12-16 (default: the scenario's)")
    q.add_argument("--fulcrum", choices=("closed", "open"), default=None,
                   help="fulcrum correction u_T = lambda eps_T (closed, eq. 19) or u_T = 0 (open)")
    q.add_argument("--source", choices=("ideal", "images"), default=None,
                   help="ideal: the exact jaw/plane crossings; images: B-mode frames rendered (the scenario's render "
                        "scene: tissue, blood pool, metal jaws) and the two jaw echoes tracked (default: the "
                        "scenario's; heartbeat: images)")
    q.add_argument("--steps", type=_positive_int, default=None, help="iterations (default: the scenario's)")
    q.add_argument("--rrd", default=None, metavar="FILE", help="write a Rerun recording (UR5 from its URDF)")
    q.add_argument("--plots", default=None, metavar="DIR", help="write image trajectories and errors as PNG")
    q.add_argument("--seed", type=_nonnegative_int, default=None, help="--source images: " + _RENDER_SEED_HELP)
    _add_output_options(q)

    p = sub.add_parser("analyse", help="analyses of the control laws",
                       description="Analyses of the control laws over configuration grids.")
    asub = p.add_subparsers(dest="analysis", metavar="WHAT")
    q = asub.add_parser("p1", help="property P1 of Vitrani et al.: where A = J_s J_s_hat^-1 is regular with "
                                   "positive eigenvalues",
                        description="Property P1 (Vitrani et al. 2007, section III-B and appendix): det A != 0 and "
                                    "all eigenvalues of A = J_s (R_i J_i(pi,0))^-1 positive, A computed with the "
                                    "exact image Jacobian, over a grid of (alpha, beta), depths and image "
                                    "orientations, for s1 and s2.")
    q.add_argument("--alpha-deg", default="100:260:5", metavar="LO:HI:STEP", help="alpha grid (default 100:260:5)")
    q.add_argument("--beta-deg", default="-60:60:5", metavar="LO:HI:STEP", help="beta grid (default -60:60:5)")
    q.add_argument("--depth-mm", default="20,30,40", help="depths d (default 20,30,40)")
    q.add_argument("--trocar-height-mm", type=float, default=40.0, help="T above the image plane (default 40)")
    q.add_argument("--phi-deg", type=float, default=15.0, help="jaw half opening (default 15)")
    q.add_argument("--plot", default=None, metavar="PNG", help="write the (alpha, beta) map of P1 as PNG")
    _add_output_options(q, progress=False)

    p = sub.add_parser("calibrate", help="spatial calibration of the probe: the servo task at many orientations, "
                                         "then the off-line solve of ^nT_s and the pixel size",
                       description="Automatic spatial calibration (Krupa & Chaumette 2006, section 1): the probe "
                                   "guidance loop brings the string crossing to a plan of image targets at a plan of "
                                   "probe orientations, records the end-effector pose and the tracked crossing at "
                                   "each, then solves ^0T_n ^nT_s [S_x(x-x_c), S_y(y-y_c), 0, 1] = ^0P* by robust "
                                   "nonlinear least squares. Reports the estimate, its uncertainties, the residuals "
                                   "and, against the simulator's truth, the errors.")
    p.add_argument("--scenario", default="paper-2", metavar="paper-1|paper-2|PATH",
                   help="probe-servo scenario: true and assumed calibration, start pose (default: paper-2, "
                        "assumed parameters ~10 %% off)")
    p.add_argument("--poses", type=_positive_int, default=12, help="plan entries (orientations and targets; default 12)")
    p.add_argument("--features", choices=("ideal", "images"), default="images",
                   help="rendered and tracked B-mode frames (default) or exact crossings")
    p.add_argument("--noise", type=float, default=None, metavar="PX",
                   help="--features ideal: Gaussian noise on the crossings, px (default: the scenario's)")
    p.add_argument("--pose-noise", default="0,0", metavar="MM,DEG",
                   help="Gaussian noise on each recorded end-effector pose: translation mm, rotation deg (default 0,0)")
    p.add_argument("--seed", type=_nonnegative_int, default=0, help="seed of the plan, scatterers and noise (default 0)")
    p.add_argument("--trials", type=_positive_int, default=1,
                   help="Monte-Carlo: this many runs over seeds seed, seed+1, ...; reports mean and 95th percentile")
    p.add_argument("--max-steps", type=_positive_int, default=600, help="iterations allowed per plan entry (default 600)")
    p.add_argument("--robot", choices=("none", "ur5"), default="none",
                   help="none: the end-effector pose integrated exactly (the paper's simulator); ur5: a UR5 arm in "
                        "joint velocity, ^0T_n from its forward kinematics")
    p.add_argument("--tilt-deg", type=float, default=20.0,
                   help="plan: orientations tilted up to this about the image axes (and spun 1.5x about the normal)")
    p.add_argument("--spread", type=float, default=0.3,
                   help="plan: targets spread over this fraction of the image (0: all at the centre, which leaves "
                        "S_x, S_y unobservable; default 0.3)")
    p.add_argument("--out", default=None, metavar="FILE", help="write the result as JSON (default: calib.json; "
                                                             "with --trials, the statistics)")
    p.add_argument("--rrd", default=None, metavar="FILE", help="write a Rerun recording of the run (single trial)")
    _add_output_options(p)

    p = sub.add_parser("track", help="track bright blobs through an image sequence (CSV, optional Rerun)",
                       description="Detect and track a known number of bright points (string crossings, jaw "
                                   "echoes) through an image sequence: a folder of PNG/JPEG/TIFF frames (natural "
                                   "sort), a multi-page TIFF, a video (mp4/avi/mov/mkv), a DICOM cine loop, or a "
                                   "folder written by `usvs render` (then the truth is in the CSV and the summary "
                                   "scores the tracker). Rows are written as frames are processed.")
    p.add_argument("input", metavar="INPUT", help="folder, TIFF, video or DICOM file")
    p.add_argument("--out", required=True, metavar="CSV", help="tracks CSV to write (one row per frame and point)")
    p.add_argument("--rrd", default=None, metavar="FILE", help="also write a Rerun recording")
    p.add_argument("--points", type=_positive_int, default=2, help="number of points to track (default: 2)")
    p.add_argument("--pixel-size", type=float, nargs="+", default=None, metavar="MM",
                   help="pixel size in mm (one value, or x and y), adds x_mm, y_mm columns; default: from the "
                        "input when it has one (usvs sequence, DICOM ultrasound region)")
    p.add_argument("--seed", action="append", default=None, metavar="X,Y",
                   help="initial position of a point in pixels (column,row); give it once per point, in "
                        "identity order (default: automatic initialisation, points numbered by column)")
    p.add_argument("--on-error", choices=("stop", "skip"), default="stop",
                   help="an unreadable or mismatched frame stops the run (default) or becomes rows with state "
                        "'missing'")
    p.add_argument("--no-kalman", action="store_true", help="report the raw associated detections (no smoothing)")
    p.add_argument("--grain", type=_positive_float, nargs=2, default=None, metavar=("SX", "SY"),
                   help="speckle grain sigma in pixels (default: estimated from the first frame)")
    p.add_argument("--accel", type=_positive_float, default=None, metavar="PX",
                   help="process noise of the constant-velocity Kalman filter: white acceleration in px per "
                        "frame^2 (default 1.0); raise it for fast motion such as a beating heart at a high zoom")
    p.add_argument("--metal", action=argparse.BooleanOptionalAction, default=None,
                   help="the points are metal echoes (instrument jaws): a reverberation tail's first echo is "
                        "located by its leading edge, which the tail does not pull down the beam (default: on "
                        "for a usvs sequence whose reflectors are metal, off for any other input)")
    _add_output_options(p)

    p = sub.add_parser("view", help="open a Rerun recording (native viewer, web viewer, or a headless screenshot)",
                       description="Open a usvs recording in the Rerun viewer bundled with rerun-sdk. Without "
                                   "options: the native viewer (needs a display). --web serves the web viewer on "
                                   "127.0.0.1. --screenshot renders the recording headless to a PNG (needs a "
                                   "Vulkan driver; Debian's mesa-vulkan-drivers gives a software one).")
    p.add_argument("recording", metavar="RUN.rrd", help="recording to open")
    p.add_argument("--web", action="store_true", help="serve the web viewer on 127.0.0.1 instead")
    p.add_argument("--screenshot", default=None, metavar="OUT.png", help="render headless to this PNG and exit")
    p.add_argument("--window-size", default="1600x1000", metavar="WxH", help="screenshot size (default: 1600x1000)")

    p = sub.add_parser("scenes", help="list the built-in scenarios (render scenes, probe and instrument servo tasks)",
                       description="List the built-in scenario files shipped with usvs.")
    _add_output_options(p, progress=False)

    p = sub.add_parser("bench", help="benchmarks that print figures and ratios to their targets",
                       description="Benchmarks. Each prints a summary, or one JSON object with --json.")
    bsub = p.add_subparsers(dest="bench", metavar="BENCH")
    b = bsub.add_parser("render", help="renderer speed, speckle statistics and memory",
                        description="Render the default 720x576 string scene with a tissue speckle background "
                                    "and report frames per second (median over frames, single process), "
                                    "ms per frame, speckle SNR, the speckle's measured shift under a (7, 5) px "
                                    "in-plane probe motion (phase correlation), and memory growth. "
                                    "Target: 200 frames/s.")
    b.add_argument("--frames", type=_positive_int, default=200, help="timed frames (default: 200)")
    b.add_argument("--scene", default="strings", metavar="NAME|PATH", help="scenario (default: strings)")
    _add_output_options(b)
    b = bsub.add_parser("track", help="tracker accuracy over a matrix of rendered conditions, with baselines",
                        description="Render seeded sequences with ground truth over a matrix of conditions "
                                    "(contrast 5/10/20 dB over the speckle mean, separation down to merging, "
                                    "static/slow/ramp/heartbeat motion, speckle decorrelation, reverberation, "
                                    "dropout frames) and score the usvs tracker with and without Kalman smoothing "
                                    "and a cv2.SimpleBlobDetector baseline on the same frames.")
    b.add_argument("--frames", type=_positive_int, default=120, help="frames per condition (default: 120)")
    b.add_argument("--conditions", nargs="+", default=None, metavar="NAME",
                   help="run only these conditions (default: all)")
    b.add_argument("--report", default=None, metavar="DIR",
                   help="write the table (Markdown, JSON) and PNG plots (error CDF, trajectories, error over time)")
    _add_output_options(b)
    b = bsub.add_parser("servo", help="closed-loop rates on rendered and tracked images, against 100 iterations/s",
                        description="Run the closed loops on rendered and tracked images (the probe on paper-1 "
                                    "and on paper-2, whose assumed calibration is ~10 % off, the instrument on "
                                    "heartbeat) and print their rates: the whole loop (rendering "
                                    "the frame included) and the controller alone (tracking, control, robot: what "
                                    "runs against a real scanner), with their ratios to 100 iterations/s.")
    b.add_argument("--steps", type=_positive_int, default=300, help="iterations per loop (default: 300)")
    _add_output_options(b)
    return parser


def _render_sequence(args, out_dir, rrd, n_frames, progress_desc):
    from usvs.render import Renderer, load_scenario

    from usvs.pipeline.io.recording import Recorder
    from usvs.pipeline.io.sequence import SequenceWriter

    sc = load_scenario(args.scene, medium=getattr(args, "medium", None), seed=getattr(args, "seed", None),
                       motion=getattr(args, "motion", None), geometry=getattr(args, "geometry", None))
    renderer = Renderer(sc.probe, sc.scene)
    n = n_frames or sc.motion.n_frames_hint()
    params = renderer.parameters() | {"scenario": sc.name, "scenario_file": sc.source, "motion": sc.motion.kind,
                                      "frame_rate_hz": sc.motion.frame_rate_hz, "frames": n}
    writer = SequenceWriter(out_dir, params) if out_dir is not None else None
    recorder = Recorder(rrd) if rrd is not None else None
    if recorder:
        recorder.log_scene(sc.probe, sc.scene)
    visible = {r.name: 0 for r in sc.scene.reflectors}
    t0 = time.perf_counter()
    done = 0
    try:
        with _progress(n, progress_desc, not args.no_progress) as bar:
            for i in range(n):
                frame = renderer.render(sc.motion.pose(i), i)
                if writer:
                    writer.add(frame)
                if recorder:
                    recorder.log_frame(frame, sc.probe)
                for t in frame.truth:
                    visible[t.name] += bool(t.visible)
                done += 1
                bar.update(1)
    finally:
        if writer:
            writer.close()
        if recorder:
            recorder.close()
    elapsed = time.perf_counter() - t0
    return {"scenario": sc.name, "scene": sc.scene.kind, "medium": sc.scene.medium.name,
            "geometry": sc.probe.geometry, "motion": sc.motion.kind, "frames": done,
            "image_size": [sc.probe.width_px, sc.probe.height_px], "seconds": round(elapsed, 3),
            "frames_per_second": round(done / elapsed, 2) if elapsed > 0 else None,
            "visible_frames": visible, "out": str(out_dir) if out_dir else None,
            "rrd": str(rrd) if rrd else None}


def _cmd_render(args) -> int:
    res = _render_sequence(args, Path(args.out), args.rrd, args.frames, "render")
    if args.json:
        print(json_text(res))
    else:
        vis = ", ".join(f"{k} visible in {v}" for k, v in res["visible_frames"].items())
        print(f"rendered {res['frames']} frames of '{res['scenario']}' ({res['medium']}, {res['geometry']}, "
              f"{res['motion']}) at {res['frames_per_second']} frames/s into {res['out']}/ ({vis})"
              + (f"; recording {res['rrd']}" if res["rrd"] else ""))
    return 0


def _run_servo_probe(scenario, features, steps, rrd, plots, progress, robot="none", spawn=False, connect=None,
                     seed=None):
    from usvs.pipeline.io.recording import Recorder
    from usvs.pipeline.io.plots import write_probe_plots
    from usvs.pipeline.servo.probe import load_probe_scenario, run_probe_servo

    sc = dataclasses.replace(load_probe_scenario(scenario), render_seed=seed)
    # a servo recording keeps every iteration's tracks and series, every 2nd frame image (JPEG 70)
    recorder = (Recorder(rrd, jpeg_quality=70, image_every=2, spawn=spawn, connect=connect)
                if (rrd or spawn or connect) else None)
    if recorder:
        rs = sc.render_scenario()
        recorder.log_scene(rs.probe, rs.scene)
    try:
        with _progress(int(steps or sc.steps), f"servo {sc.name}", progress) as bar:
            summary, recs = run_probe_servo(sc, features, steps, recorder, bar, robot=robot)
    finally:
        if recorder:
            recorder.close()
    if plots:
        summary["plots"] = [str(p) for p in write_probe_plots(plots, recs, sc, [r.line for r in sc.render_scenario().scene.reflectors])]
    summary["rrd"] = str(rrd) if rrd else None
    return summary


def _servo_line(res) -> str:
    d = res["line_direction_error_deg"]
    line = (f"{res['scenario']} ({res['features']}): {'converged' if res['converged'] else 'NOT converged'} after "
            f"{res['steps']} iterations, final error {res['final_error_px']:.3f} px (true crossings: "
            f"{res['final_true_error_px']:.3f} px; 5 px at iteration "
            f"{res['iterations_to_5px']}), theta-u {res['theta_u_final_deg']:.4f} deg, line directions off by "
            f"{', '.join(f'{v:.2f}' for v in d['after_10'] or [])} deg after 10 iterations, {res['loop_hz']:.0f} "
            f"iterations/s, {res['lost_frames']} lost frames, {res['id_switches']} identity switches")
    fits = res.get("pair_fits") or {}
    if fits.get("tried"):
        line += f", the pair near its join fitted in {fits['taken']} of {fits['tried']} frames"
    if res.get("stopped_reason"):
        line += f"; held still {res['stopped_steps']} times (last: {res['stopped_reason']})"
    if res.get("rrd"):
        line += f"; recording {res['rrd']}"
    return line


def _cmd_servo(args) -> int:
    if args.servo == "instrument":
        return _cmd_servo_instrument(args)
    if args.servo != "probe":
        build_parser().parse_args(["servo", "--help"])
        return 2
    res = _run_servo_probe(args.scenario, args.features, args.steps, args.rrd, args.plots, not args.no_progress,
                           args.robot, args.spawn, args.connect, args.seed)
    print(json_text(res) if args.json else _servo_line(res))
    return 0


def _cmd_servo_instrument(args) -> int:
    from usvs.pipeline.servo.instrument import load_instrument_scenario, run_instrument_servo
    from usvs.pipeline.io.plots import write_instrument_plots

    sc = dataclasses.replace(load_instrument_scenario(args.scenario), render_seed=args.seed)
    ga = None if args.gain_adaptation is None else args.gain_adaptation == "on"
    recorder = None
    if args.rrd:
        from usvs.control import Robot

        from usvs.pipeline.io.recording import Recorder, instrument_blueprint

        recorder = Recorder(args.rrd, blueprint=instrument_blueprint(), jpeg_quality=70, image_every=2)
        recorder.log_instrument_scene(sc, Robot(wMb=sc.robot_base))
    try:
        with _progress(int(args.steps or sc.steps), f"servo {sc.name}", not args.no_progress) as bar:
            bar.unit = "it"
            res, recs = run_instrument_servo(sc, args.features, ga, args.fulcrum, args.source, args.steps, recorder, bar)
    finally:
        if recorder:
            recorder.close()
    if args.plots:
        res["plots"] = [str(p) for p in write_instrument_plots(args.plots, recs, res)]
    res["rrd"] = args.rrd
    if args.json:
        print(json_text(res))
    else:
        fe = res["final_error"]
        line = (f"{res['scenario']} ({res['features']} on {res['source']} features, gain adaptation "
                f"{'on' if res['gain_adaptation'] else 'off'}, "
                f"fulcrum {res['fulcrum']}"
                + (f", joints integrated at {res['robot_integration_hz']:g} Hz" if res["robot_integration_hz"] else "")
                + f"): {'converged' if res['converged'] else 'NOT converged'} after "
                f"{res['steps']} iterations, "
                + (f"final error {fe['mm']:.4f} mm / {fe['rad']:.5f} rad, " if np.isfinite(fe["mm"])
                   else "final error not measured, ")
                + (f"delta {res['delta_start_mm']:.2f} mm at start, {res['min_delta_mm']:.2f} mm at least"
                   if res["delta_start_mm"] is not None else "delta never measured")
                + f"{' (the blobs merged)' if res['points_merged'] else ''}, fulcrum error at most "
                f"{res['fulcrum_error_max_mm']:.4f} mm, {res['loop_hz']:.0f} iterations/s"
                + (f" ({res['controller_hz']:.0f} without rendering)" if res["source"] == "images" else "")
                + (f", error band {res['band']['mm']:.3f} mm / {res['band']['rad']:.4f} rad over the last "
                   f"{res['band']['over_last_steps']} iterations (allowed {res['band_allowed']['mm']:.3f} mm / "
                   f"{res['band_allowed']['rad']:.4f} rad)" if res["source"] == "images" else "")
                + (f", tracked jaws off the true echoes by {tr['bias_mm']:.3f} mm / {tr['bias_rad']:.4f} rad "
                   f"(jitter {tr['jitter_mm']:.3f} mm / {tr['jitter_rad']:.4f} rad)" if (tr := res["tracking"]) else "")
                + (f", {res['lost_frames']} lost frames, {res['id_switches']} identity switches"
                   if res["source"] == "images" else ""))
        if res["stopped_reason"]:
            line += f"; held still: {res['stopped_reason']}"
        if args.rrd:
            line += f"; recording {args.rrd}"
        print(line)
    return 0


def _grid(text: str, name: str) -> np.ndarray:
    try:
        if ":" in text:
            lo, hi, step = (float(v) for v in text.split(":"))
            if not step > 0 or hi < lo:
                raise ValueError
            return np.arange(lo, hi + 0.5 * step, step)
        return np.array([float(v) for v in text.split(",")])
    except ValueError:
        raise ValueError(f"{name}: expected LO:HI:STEP or a comma list of numbers, got {text!r}") from None


def _cmd_analyse(args) -> int:
    if args.analysis != "p1":
        build_parser().parse_args(["analyse", "--help"])
        return 2
    from usvs.control.instrument import p1_grid

    res = p1_grid(_grid(args.alpha_deg, "--alpha-deg"), _grid(args.beta_deg, "--beta-deg"),
                  _grid(args.depth_mm, "--depth-mm") * 1e-3, args.trocar_height_mm * 1e-3, np.radians(args.phi_deg))
    if args.plot:
        from usvs.pipeline.io.plots import write_p1_map

        res["plot"] = str(write_p1_map(args.plot, res))
    if args.json:
        print(json_text(res))
    else:
        for fs in ("s1", "s2"):
            r = res[fs]
            print(f"P1 with {fs}: holds at {r['holds']} of {r['configurations']} configurations where both jaws cross "
                  f"the plane ({r['not_imaged']} more do not image both); fails at {len(r['fails'])}"
                  + (f", e.g. alpha, beta = {r['fails'][0][:2]} deg" if r["fails"] else "")
                  + f"; eigenvalues real at {r['real']}")
    return 0


def _parse_pose_noise(text: str) -> tuple[float, float]:
    try:
        mm, deg = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--pose-noise: expected MM,DEG (two numbers), got {text!r}") from None
    if mm < 0 or deg < 0 or not np.isfinite(mm + deg):
        raise ValueError(f"--pose-noise: must be finite and >= 0, got {text!r}")
    return mm, deg


def _cmd_calibrate(args) -> int:
    from usvs.pipeline.servo.calibration import run_calibration, run_trials
    from usvs.pipeline.servo.probe import load_probe_scenario

    sc = load_probe_scenario(args.scenario)
    if args.noise is not None:
        if not (args.noise >= 0 and np.isfinite(args.noise)):
            raise ValueError(f"--noise: must be finite and >= 0, got {args.noise}")
        sc = dataclasses.replace(sc, feature_noise_px=float(args.noise))
    if not (0 <= args.spread <= 0.9 and 0 <= args.tilt_deg <= 60):
        raise ValueError(f"--spread must be in [0, 0.9] and --tilt-deg in [0, 60], got {args.spread}, {args.tilt_deg}")
    kw = {"n_poses": args.poses, "features": args.features, "pose_noise": _parse_pose_noise(args.pose_noise),
          "max_steps": args.max_steps, "tilt_deg": args.tilt_deg, "spread": args.spread, "robot": args.robot,
          "warn": lambda msg: print(f"usvs: warning: {msg}", file=sys.stderr)}
    out_path = Path(args.out or "calib.json")
    if args.trials > 1:
        with _progress(args.trials, "calibration trials", not args.no_progress) as bar:
            bar.unit = "trial"
            res = run_trials(sc, args.trials, args.seed, bar, **kw)
    else:
        recorder = None
        if args.rrd:
            from usvs.pipeline.io.recording import Recorder

            recorder = Recorder(args.rrd, jpeg_quality=70, image_every=4)
            rs = dataclasses.replace(sc, render_seed=args.seed).render_scenario()
            recorder.log_scene(rs.probe, rs.scene)
        try:
            with _progress(args.poses, f"calibration {sc.name}", not args.no_progress) as bar:
                bar.unit = "pose"
                res = run_calibration(sc, seed=args.seed, progress=bar, recorder=recorder, **kw)
        finally:
            if recorder:
                recorder.close()
        res["rrd"] = args.rrd
    out_path.write_text(json_text(res, indent=1))
    res["out"] = str(out_path)
    if args.json:
        print(json_text(res))
    elif args.trials > 1:
        st = res["stats"]
        print(f"calibration {res['scenario']}, {res['trials']} trials: " + ", ".join(
            f"{k} mean {v['mean']:.3g} / p95 {v['p95']:.3g}" for k, v in st.items()) + f"; written to {out_path}")
    elif "error" in res:
        print(f"calibration {res['scenario']}: FAILED: {res['error']} ({res['poses_failed']} entries did not "
              f"converge: {[f['reason'] for f in res['failed']]}); written to {out_path}")
    else:
        warn = " (POOR PLAN: ill-conditioned)" if res["plan_poor"] else ""
        print(f"calibration {res['scenario']} ({res['features']}): {res['poses_used']} poses used, "
              f"{res['poses_failed']} failed; condition number {res['condition_number']:.1f}{warn}; "
              f"rms residual {res['rms_residual_mm']:.3f} mm; errors: translation {res['translation_error_mm']:.3f} mm, "
              f"rotation {res['rotation_error_deg']:.3f} deg, scale {res['scale_error_pct']:.3f} %, reconstruction "
              f"{res['reconstruction_error_mm']:.3f} mm (assumed parameters: {res['reconstruction_error_assumed_mm']:.2f} "
              f"mm, {res['reconstruction_improvement']:.3g}x better); tracked crossings up to "
              f"{res['tracked_vs_true_px_max']:.2f} px from the true ones; written to {out_path}")
    return 0


def _cmd_demo(args) -> int:
    res = _run_servo_probe("paper-1", "images", args.steps, args.rrd, None, not args.no_progress)
    if args.json:
        print(json_text(res))
    else:
        print("demo: " + _servo_line(res) + f" (open it with: rerun {res['rrd']})")
    return 0


def _parse_seeds(seeds, n_points):
    if not seeds:
        return None
    pts = []
    for s in seeds:
        try:
            x, y = (float(v) for v in s.split(","))
        except ValueError:
            raise ValueError(f"--seed {s!r}: expected X,Y in pixels, e.g. --seed 612.5,175") from None
        pts.append((x, y))
    if len(pts) != n_points:
        raise ValueError(f"--seed: got {len(pts)} seeds for --points {n_points}; give one per point")
    return pts


def _metal_echoes(flag: bool | None, src) -> bool:
    """``--metal`` / ``--no-metal`` as given; unset: whether a usvs sequence's reflectors are metal
    (its render parameters say so), else off."""
    if flag is not None:
        return flag
    header = src.header or {}
    return any(r.get("metal") for r in header.get("parameters", {}).get("reflectors", []))


def _cmd_track(args) -> int:
    from usvs.pipeline.vision.detect import DetectorConfig
    from usvs.pipeline.io.recording import Recorder
    from usvs.pipeline.io.sources import open_source
    from usvs.pipeline.vision.tracker import Tracker, TrackerConfig
    from usvs.pipeline.io.tracks import TrackWriter, run_tracking

    src = open_source(args.input)
    pixel = src.pixel_size_mm
    if args.pixel_size:
        if len(args.pixel_size) > 2 or any(not v > 0 for v in args.pixel_size):
            raise ValueError(f"--pixel-size: one or two positive numbers (mm), got {args.pixel_size}")
        pixel = (args.pixel_size[0], args.pixel_size[-1])
    motion = {} if args.accel is None else {"accel_std_px": args.accel}
    tracker = Tracker(TrackerConfig(n_points=args.points, kalman=not args.no_kalman, **motion),
                      seeds=_parse_seeds(args.seed, args.points))
    metal = _metal_echoes(args.metal, src)
    detector = DetectorConfig(grain_px=tuple(args.grain) if args.grain else None, metal_echoes=metal)
    writer = TrackWriter(args.out, pixel, with_truth=src.kind == "usvs-sequence")
    recorder = Recorder(args.rrd) if args.rrd else None
    try:
        with _progress(src.count or 0, "track", not args.no_progress) as bar:
            res = run_tracking(src, tracker, detector, writer, args.on_error, recorder, bar)
    finally:
        writer.close()
        if recorder:
            recorder.close()
    errs = np.array(res.errors_px)
    out = {"input": str(args.input), "kind": src.kind, "frames": res.frames, "missing_frames": res.missing,
           "points": args.points, "states": {f"p{k}": v for k, v in sorted(res.states.items())},
           "fps": round(res.frames / res.track_seconds, 1) if res.track_seconds > 0 else None,
           "metal_echoes": metal, "out": str(args.out), "rrd": args.rrd, "skipped": res.errors[:20]}
    if src.kind == "usvs-sequence":
        out |= {"rmse_px": float(np.sqrt(np.mean(errs**2))) if errs.size else None,
                "p95_px": float(np.percentile(errs, 95)) if errs.size else None,
                "scored_estimates": int(errs.size), "id_switches": res.id_switches}
    if args.json:
        print(json_text(out))
    else:
        conf = ", ".join(f"p{k}: {v.get('confirmed', 0)}/{res.frames} confirmed" for k, v in sorted(res.states.items()))
        line = (f"tracked {res.frames} frames ({src.kind}{', metal echoes' if metal else ''}) at {out['fps']} "
                f"frames/s: {conf}; rows in {args.out}")
        if res.missing:
            line += f"; {res.missing} frames skipped (first: {res.errors[0]})"
        if out.get("rmse_px") is not None:
            line += f"; vs truth: RMSE {out['rmse_px']:.3f} px, p95 {out['p95_px']:.3f} px, {res.id_switches} identity switches"
        print(line)
    return 0


def _rerun_exe() -> str:
    import shutil

    exe = Path(sys.executable).parent / "rerun"
    if exe.is_file():
        return str(exe)
    found = shutil.which("rerun")
    if not found:
        raise ValueError("the rerun viewer executable was not found (it comes with rerun-sdk)")
    return found


def image_panel_shows_content(png: Path) -> bool:
    """True when the left image panel of a screenshot of the default layout is not blank."""
    import cv2

    img = cv2.imread(str(png), cv2.IMREAD_GRAYSCALE)
    if img is None:
        return False
    h, w = img.shape
    panel = img[int(0.1 * h): int(0.75 * h), int(0.02 * w): int(0.5 * w)]
    return float(panel.std()) >= 10.0


def _cmd_view(args) -> int:
    import os
    import subprocess

    rrd = Path(args.recording)
    if not rrd.is_file():
        raise ValueError(f"recording {rrd}: no such file")
    exe = _rerun_exe()
    if args.screenshot:
        out = Path(args.screenshot)
        out.parent.mkdir(parents=True, exist_ok=True)
        # the headless viewer sometimes captures before the recording has loaded: try again until
        # the image panel (the left part of the default layout) shows something
        for attempt in range(6):
            if out.exists():
                out.unlink()
            r = subprocess.run([exe, "--headless", "--screenshot-to", str(out), "--window-size", args.window_size,
                                str(rrd)], capture_output=True, text=True, timeout=300)
            if r.returncode != 0 or not out.is_file():
                tail = (r.stderr or r.stdout).strip().splitlines()[-1:] or ["no output"]
                raise ValueError(f"headless screenshot failed (a Vulkan driver is needed, e.g. Debian's "
                                 f"mesa-vulkan-drivers): {tail[0][:200]}")
            if image_panel_shows_content(out):
                break
        else:
            print(f"usvs: warning: the image panel of {out} still looks empty after 6 tries", file=sys.stderr)
        print(f"screenshot of {rrd} written to {out}")
        return 0
    if args.web:
        print(f"serving the web viewer for {rrd} on 127.0.0.1 (Ctrl-C to stop)", file=sys.stderr)
        return subprocess.call([exe, "--web-viewer", "--bind", "127.0.0.1", str(rrd)])
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise ValueError("no display for the native viewer: use --web (browser) or --screenshot OUT.png")
    return subprocess.call([exe, str(rrd)])


def _cmd_scenes(args) -> int:
    from usvs.render.presets import SCENE_DIR

    from usvs.pipeline.servo.instrument import INSTRUMENT_SCENARIO_DIR
    from usvs.pipeline.servo.probe import SCENARIO_DIR

    groups = {"render": SCENE_DIR, "servo probe": SCENARIO_DIR, "servo instrument": INSTRUMENT_SCENARIO_DIR}
    listing = {}
    for kind, folder in groups.items():
        listing[kind] = {}
        for path in sorted(folder.glob("*.toml")):
            first = path.read_text().splitlines()[0].lstrip("# ")
            listing[kind][path.stem] = first
    if args.json:
        print(json_text({kind: {"folder": str(groups[kind]), "scenarios": sorted(v)} for kind, v in listing.items()}))
    else:
        for kind, items in listing.items():
            print(f"{kind} ({groups[kind]}):")
            for n, first in items.items():
                print(f"  {n:20s} {first}")
    return 0


def _cmd_bench(args) -> int:
    if args.bench == "track":
        from usvs.pipeline.bench.track import bench_track, table

        res = bench_track(args.frames, args.conditions, args.report, progress=not args.no_progress)
        if args.json:
            print(json_text(res))
        else:
            print(table(res))
            print(f"default condition: RMSE {res['rmse_px']:.3f} px (target 0.3), p95 {res['p95_px']:.3f} px "
                  f"(0.7), detection rate {res['detection_rate']:.3f} (0.995), identity switches over the matrix "
                  f"{res['id_switches']} (0), {res['fps']:.0f} frames/s (500); SimpleBlobDetector RMSE "
                  f"{res['baseline_rmse_px']:.3f} px (ratio {res['baseline_rmse_px'] / res['rmse_px']:.2f}, target 2)"
                  f"{_steal_note(res)}")
        return 0
    if args.bench == "servo":
        return _bench_servo(args)
    if args.bench != "render":
        build_parser().parse_args(["bench", "--help"])
        return 2
    from usvs.pipeline.bench.render import bench_render

    res = bench_render(args.scene, args.frames, progress=not args.no_progress)
    if args.json:
        print(json_text(res))
    else:
        print(f"render bench ({res['image_size'][0]}x{res['image_size'][1]}, {res['scene']}, "
              f"{res['threads']} threads): {res['fps']:.1f} frames/s median "
              f"({res['ms_per_frame']:.2f} ms/frame, fastest {res['ms_per_frame_min']:.2f}, p95 "
              f"{res['ms_per_frame_p95']:.2f} ms), "
              f"target {res['target_fps']} -> ratio {res['ratio_to_target']:.2f}; speckle SNR "
              f"{res['speckle_snr']:.3f} (Rayleigh 1.913); speckle shift under a (7, 5) px probe motion "
              f"({res['speckle_shift_px'][0]:.2f}, {res['speckle_shift_px'][1]:.2f}) px (tissue: (-7, -5)); "
              f"memory growth {res['memory_growth_mb']:.1f} MB over {res['frames']} frames{_steal_note(res)}")
        print("  per stage, mean ms/frame: " + ", ".join(f"{k} {v:.2f}" for k, v in res["stage_ms_per_frame"].items()))
    return 0


def _steal_note(res: dict) -> str:
    """The CPU steal during a benchmark, for its summary (rates on a shared host move with it)."""
    f = res.get("cpu_steal_fraction")
    return "" if f is None else f"; CPU steal during the run {100 * f:.0f} % (time the host gave other guests)"


def _bench_servo(args) -> int:
    from usvs.pipeline.servo.instrument import load_instrument_scenario, run_instrument_servo
    from usvs.pipeline.servo.probe import load_probe_scenario, run_probe_servo

    from usvs.pipeline.bench.machine import CpuSteal

    target = 100.0
    with _progress(3 * args.steps, "servo bench", not args.no_progress) as bar, CpuSteal() as steal:
        probe, _ = run_probe_servo(load_probe_scenario("paper-1"), "images", args.steps, progress=bar)
        probe2, _ = run_probe_servo(load_probe_scenario("paper-2"), "images", args.steps, progress=bar)
        ins, _ = run_instrument_servo(load_instrument_scenario("heartbeat"), source="images", steps=args.steps,
                                      progress=bar)
    res = {"bench": "servo", "steps": args.steps, "target_hz": target, "cpu_steal_fraction": steal.fraction,
           "probe_paper1_loop_hz": probe["loop_hz"], "probe_paper2_loop_hz": probe2["loop_hz"],
           "instrument_heartbeat_loop_hz": ins["loop_hz"], "instrument_heartbeat_controller_hz": ins["controller_hz"],
           "ratios_to_target": {"probe_loop": probe["loop_hz"] / target, "probe_paper2_loop": probe2["loop_hz"] / target,
                                "instrument_loop": ins["loop_hz"] / target,
                                "instrument_controller": ins["controller_hz"] / target}}
    if args.json:
        print(json_text(res))
    else:
        r = res["ratios_to_target"]
        print(f"servo bench ({args.steps} iterations each, images rendered and tracked): probe paper-1 "
              f"{probe['loop_hz']:.0f} it/s (ratio {r['probe_loop']:.2f}), paper-2 {probe2['loop_hz']:.0f} it/s (ratio "
              f"{r['probe_paper2_loop']:.2f}); instrument heartbeat {ins['loop_hz']:.0f} "
              f"it/s (ratio {r['instrument_loop']:.2f}), controller alone {ins['controller_hz']:.0f} it/s (ratio "
              f"{r['instrument_controller']:.2f}); target {target:.0f} it/s{_steal_note(res)}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    handler = {"render": _cmd_render, "demo": _cmd_demo, "servo": _cmd_servo, "track": _cmd_track,
               "calibrate": _cmd_calibrate, "analyse": _cmd_analyse,
               "view": _cmd_view, "scenes": _cmd_scenes, "bench": _cmd_bench}[args.command]
    try:
        return handler(args)
    except (ValueError, OSError) as exc:
        print(f"usvs: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("usvs: interrupted; everything written so far is kept", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
