"""``usvs render``: a B-mode sequence to PNG frames plus ground truth, or to a PLUS tracked recording
(and a Rerun recording)."""
from __future__ import annotations

import argparse
import time
from pathlib import Path

from usvs.pipeline.cli.common import (add_output_options, add_recording_options, announce_kernel_compilation, nonnegative_int,
                                      positive_int, print_result, progress)

__all__ = ["add_parser", "run", "add_scene_options"]


def add_scene_options(p: argparse.ArgumentParser, default_scene: str = "strings"):
    """The render scenario and its overrides: ``--scene``, ``--medium``, ``--geometry``, ``--motion``, ``--seed``."""
    p.add_argument("--scene", default=default_scene, metavar="NAME|PATH",
                   help=f"built-in scenario (strings, instrument) or a scenario TOML file (default: {default_scene})")
    p.add_argument("--medium", choices=("water", "tissue"), default=None,
                   help="override the scenario's medium: water tank (nearly anechoic) or tissue speckle")
    p.add_argument("--geometry", choices=("linear", "convex"), default=None,
                   help="override the probe geometry: linear array or convex (sector) array with scan conversion")
    p.add_argument("--motion", choices=("static", "path", "periodic"), default=None,
                   help="override the probe motion: static pose, the scenario's scripted path, or periodic "
                        "beating-heart-like motion")
    p.add_argument("--seed", type=nonnegative_int, default=None,
                   help="seed of the scatterer field and noise (default: scenario's)")


def add_parser(subparsers):
    p = subparsers.add_parser("render", help="render a B-mode sequence to PNG frames plus ground truth",
                              description="Render a sequence of B-mode frames. Writes DIR/frame_NNNNNN.png and "
                                          "DIR/sequence.jsonl (render parameters, then one line per frame with the "
                                          "probe pose and the true sub-pixel crossings); with --out REC.igs.mha "
                                          "(.seq.mha, .mhd, .seq.nrrd, .igs.nrrd) a PLUS / 3D Slicer tracked "
                                          "recording instead: the frames, ProbeToTracker (the probe pose, mm), the "
                                          "true ImageToProbe calibration and the timestamps.")
    add_scene_options(p)
    p.add_argument("--frames", type=positive_int, default=None,
                   help="number of frames (default: the scenario motion's natural length)")
    p.add_argument("--out", required=True, metavar="DIR|FILE",
                   help="output folder, or a PLUS sequence file (.mha, .mhd, .nrrd)")
    add_recording_options(p, "the frames")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the sequence in a non-empty --out folder (default: refuse it)")
    p.add_argument("--max-frame-pixels", type=positive_int, default=None, metavar="N",
                   help="raise the frame-size limit (default 2048 x 2048 pixels)")
    add_output_options(p)


def run(args) -> int:
    return print_result(_render_sequence(args), args.json, _summary)


def _summary(res: dict) -> str:
    vis = ", ".join(f"{k} visible in {v}" for k, v in res["visible_frames"].items())
    return (f"rendered {res['frames']} frames of '{res['scenario']}' ({res['medium']}, {res['geometry']}, "
            f"{res['motion']}) at {res['frames_per_second']} frames/s into {res['out']}"
            f"{'' if res['format'] == 'plus' else '/'} ({vis})"
            + (f"; recording {res['rrd']}" if res["rrd"] else ""))


def _render_sequence(args) -> dict:
    """Render the scenario of ``args`` into the usvs sequence ``args.out`` (and the recording
    ``args.rrd``); returns the summary dict (seconds of wall time)."""
    from usvs.render import Renderer, load_scenario

    from usvs.pipeline.io.plus import is_plus_sequence
    from usvs.pipeline.io.plus_record import RenderedRunWriter
    from usvs.pipeline.io.recording import Recorder
    from usvs.pipeline.io.sequence import SequenceWriter

    from usvs.pipeline.io.paths import check_outputs

    sc = load_scenario(args.scene, medium=args.medium, seed=args.seed, motion=args.motion, geometry=args.geometry,
                       max_frame_pixels=args.max_frame_pixels)
    check_outputs([sc.source], files={"--rrd": args.rrd}, folders={"--out": args.out})
    announce_kernel_compilation(("render",))
    renderer = Renderer(sc.probe, sc.scene)
    n = args.frames or sc.motion.n_frames_hint()
    params = renderer.parameters() | {"scenario": sc.name, "scenario_file": sc.source, "motion": sc.motion.kind,
                                      "frame_rate_hz": sc.motion.frame_rate_hz, "frames": n}
    out_dir = Path(args.out)
    plus = is_plus_sequence(out_dir)
    writer = (RenderedRunWriter(out_dir, sc.probe, sc.motion.frame_rate_hz) if plus
              else SequenceWriter(out_dir, params, overwrite=args.overwrite))
    recorder = Recorder.from_args(args, "render")
    if recorder:
        recorder.log_scene(sc.probe, sc.scene, sc.start)
    t0 = time.perf_counter()
    try:
        with progress(n, "render", not args.no_progress) as bar:
            done, visible = _render_frames(renderer, sc, n, writer, recorder, bar)
    finally:
        writer.close()
        if recorder:
            recorder.close()
    elapsed = time.perf_counter() - t0
    return {"scenario": sc.name, "scene": sc.scene.kind, "medium": sc.scene.medium.name,
            "geometry": sc.probe.geometry, "motion": sc.motion.kind, "frames": done,
            "image_size": [sc.probe.width_px, sc.probe.height_px], "seconds": round(elapsed, 3),
            "frames_per_second": round(done / elapsed, 2) if elapsed > 0 else None,
            "visible_frames": visible, "out": str(out_dir), "format": "plus" if plus else "usvs-sequence", "rrd": str(args.rrd) if args.rrd else None}


def _render_frames(renderer, sc, n: int, writer, recorder, bar) -> tuple[int, dict]:
    """Render frames 0..n-1 along the scenario's motion into ``writer`` (and ``recorder``);
    returns the frames done and, per reflector, the frames it was visible in."""
    visible = {r.name: 0 for r in sc.scene.reflectors}
    done = 0
    for i in range(n):
        frame = renderer.render(sc.motion.pose(i), i)
        writer.add(frame)
        if recorder:
            recorder.log_frame(frame, sc.probe)
        for t in frame.truth:
            visible[t.name] += bool(t.visible)
        done += 1
        bar.update(1)
    return done, visible
