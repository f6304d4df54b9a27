"""``usvs track``: detect and track bright blobs through an image sequence into a CSV (and Rerun)."""
from __future__ import annotations

import argparse

import numpy as np

from usvs.pipeline.cli.common import (add_output_options, add_recording_options, announce_kernel_compilation, positive_float,
                                      positive_int, print_result, progress, warn)
from usvs.pipeline.io.layouts import point_name

__all__ = ["add_parser", "run"]

DEFAULT_POINTS = 2
#: the skipped frames' errors the result lists at most
MAX_SKIPPED_LISTED = 20


def add_parser(subparsers):
    from usvs.pipeline.vision.mask import MASK_SAMPLE_FRAMES
    from usvs.pipeline.vision.tracker import FREEHAND_CONTRAST_DROP_DB, FREEHAND_MIN_SIGMA_PX, FREEHAND_STEP_PX

    p = subparsers.add_parser("track", help="track bright blobs through an image sequence (CSV, optional Rerun)",
                              description="Detect and track a known number of bright points (string crossings, jaw "
                                          "echoes) through an image sequence: a folder of PNG/JPEG/TIFF frames "
                                          "(natural sort), a multi-page TIFF, a video (mp4/avi/mov/mkv), a DICOM "
                                          "cine loop, a PLUS / 3D Slicer tracked recording (.igs.mha, .seq.mha, .mhd, "
                                          ".seq.nrrd; timestamps and probe poses per frame), or a folder written by "
                                          "`usvs render` (then the truth is in the CSV and the summary scores the "
                                          "tracker). Rows are written as frames are processed.")
    p.add_argument("input", metavar="INPUT", help="folder, TIFF, video, DICOM or PLUS sequence file")
    p.add_argument("--out", required=True, metavar="CSV", help="tracks CSV to write (one row per frame and point)")
    p.add_argument("--format", choices=("csv", "mot"), default="csv",
                   help="csv: usvs's columns (default); mot: MOTChallenge-style rows (frame, id, bb_left, bb_top, "
                        "bb_width, bb_height, conf, x, y, z; 1-based, no header)")
    p.add_argument("--mm", action="store_true",
                   help="also give each point in mm: x_mm, y_mm in the image (needs a pixel size: the input's or "
                        "--pixel-size) and, for a tracked recording with ImageToProbe and ProbeToTracker, "
                        "tracker_x_mm, tracker_y_mm, tracker_z_mm in the tracker frame (MOT: x, y, z)")
    add_recording_options(p, "the tracking")
    p.add_argument("--points", type=positive_int, default=DEFAULT_POINTS,
                   help=f"number of points to track (default: {DEFAULT_POINTS})")
    p.add_argument("--pixel-size", type=float, nargs="+", default=None, metavar="MM",
                   help="pixel size in mm (one value, or x and y), adds x_mm, y_mm columns; default: from the "
                        "input when it has one (usvs sequence, DICOM ultrasound region, PLUS ImageToProbe or "
                        "element spacing)")
    p.add_argument("--seed", action="append", default=None, metavar="X,Y",
                   help="initial position of a point in pixels (column,row); give it once per point, in "
                        "identity order (default: automatic initialisation, points numbered by column)")
    p.add_argument("--on-error", choices=("stop", "skip"), default="stop",
                   help="an unreadable or mismatched frame stops the run (default) or becomes rows with state "
                        "'missing'")
    p.add_argument("--no-kalman", action="store_true", help="report the raw associated detections (no smoothing)")
    p.add_argument("--grain", type=positive_float, nargs=2, default=None, metavar=("SX", "SY"),
                   help="speckle grain sigma in pixels (default: estimated from the first frame)")
    p.add_argument("--accel", type=positive_float, default=None, metavar="PX",
                   help="process noise of the constant-velocity Kalman filter: white acceleration in px per "
                        "frame^2 (default 1.0); raise it for fast motion such as a beating heart at a high zoom")
    p.add_argument("--freehand", type=positive_float, nargs="?", const=FREEHAND_STEP_PX, default=None, metavar="PX",
                   help="a hand-held probe (a freehand sweep): no constant velocity to extrapolate, each point "
                        "predicted where it was with a step of PX (sigma, px per frame; default "
                        f"{FREEHAND_STEP_PX:g}), "
                        f"each centroid trusted to no better than {FREEHAND_MIN_SIGMA_PX:g} px (a real echo's "
                        f"shape changes between frames), blobs up to {FREEHAND_CONTRAST_DROP_DB:g} dB fainter than a "
                        "point's own taken (a wire's echo fades as its incidence changes)")
    p.add_argument("--metal", action=argparse.BooleanOptionalAction, default=None,
                   help="the points are metal echoes (instrument jaws): a reverberation tail's first echo is "
                        "located by its leading edge, which the tail does not pull down the beam (default: on "
                        "for a usvs sequence whose reflectors are metal, off for any other input)")
    p.add_argument("--mask", default="auto", metavar="auto|none|FILE",
                   help="the imaging region the points are searched in: auto (default: found from the first "
                        f"{MASK_SAMPLE_FRAMES} frames, the pixels that vary over them, burned-in text, rulers and "
                        "colour bars left out), none (the whole frame), or an image file (PNG; non-zero = inside)")
    p.add_argument("--apex", default=None, metavar="X,Y|none",
                   help="a convex array's apex (px, column,row; above the image: a negative row): every echo's "
                        "peak is fitted in the array's polar geometry (echoes smeared along their arc), the maxima "
                        "of one arc are one detection (default: a usvs sequence's convex probe's, else the "
                        "automatic mask's sector apex, else none; none: off)")
    p.add_argument("--roi", default=None, metavar="X,Y,W,H",
                   help="search only this rectangle (px: top-left column and row, width, height); with --mask, "
                        "their intersection")
    add_output_options(p)


def run(args) -> int:
    from usvs.pipeline.io.paths import check_outputs
    from usvs.pipeline.io.recording import Recorder
    from usvs.pipeline.io.sources import open_source
    from usvs.pipeline.io.tracks import TrackWriter, run_tracking
    from usvs.pipeline.vision.detect import DetectorConfig
    from usvs.pipeline.vision.mask import mask_for_source
    from usvs.pipeline.vision.tracker import Tracker, TrackerConfig, freehand_config

    check_outputs([args.input], files={"--out": args.out, "--rrd": args.rrd})
    src = open_source(args.input)
    src, mask = mask_for_source(src, args.mask, args.roi)
    pixel = _pixel_size(args.pixel_size, src.pixel_size_mm)
    if args.mm and pixel is None:
        raise ValueError(f"--mm: {args.input} has no pixel size (no DICOM ultrasound region, not a usvs or PLUS "
                         "sequence); give it with --pixel-size MM [MM]")
    motion = {} if args.accel is None else {"accel_std_px": args.accel}
    config = (TrackerConfig(n_points=args.points, kalman=not args.no_kalman, **motion) if args.freehand is None
              else freehand_config(args.points, args.freehand, kalman=not args.no_kalman, **motion))
    tracker = Tracker(config, seeds=_parse_seeds(args.seed, args.points))
    metal = _metal_echoes(args.metal, src)
    detector = DetectorConfig(grain_px=tuple(args.grain) if args.grain else None, metal_echoes=metal,
                              apex_px=_apex(args.apex, src, mask))
    if args.mm and not args.pixel_size and src.kind == "plus" and tuple(pixel) == (1.0, 1.0):
        warn(f"{args.input}: ElementSpacing is 1 1 (PLUS's default) and there is no ImageToProbe: x_mm, y_mm "
             "are pixels unless you give --pixel-size")
    writer = TrackWriter(args.out, pixel, with_truth=src.kind == "usvs-sequence", fmt=args.format,
                         tracker_mm=args.mm and src.kind == "plus")
    recorder = Recorder.from_args(args, "track")
    announce_kernel_compilation(("vision",))
    try:
        with progress(src.count or 0, "track", not args.no_progress) as bar:
            res = run_tracking(src, tracker, detector, writer, args.on_error, recorder, bar,
                               mask=None if mask is None else mask.inside)
    finally:
        writer.close()
        if recorder:
            recorder.close()
    out = _result(args, src, metal, res, pixel) | {"mask": None if mask is None else mask.summary(),
                                                   "grain_px": None if res.grain is None else
                                                   [round(res.grain.x, 3), round(res.grain.y, 3)],
                                                   "grain_source": None if res.grain is None else res.grain.source}
    if mask is not None and mask.warning:
        warn(mask.warning)
    return print_result(out, args.json, lambda o: _summary(o, res))


def _apex(text: str | None, src, mask):
    """``--apex X,Y`` (px; ``none``: no polar centroid), else the apex of a usvs sequence's convex
    probe, else the automatic mask's sector apex, else None."""
    if text == "none":
        return None
    if text:
        try:
            x, y = (float(v) for v in text.split(","))
        except ValueError:
            raise ValueError(f"--apex {text!r}: expected X,Y in pixels, e.g. --apex 360,-100.5") from None
        if not (np.isfinite(x) and np.isfinite(y)):
            raise ValueError(f"--apex {text!r}: not finite")
        return x, y
    probe = ((src.header or {}).get("parameters") or {}).get("probe") or {}
    if src.kind != "usvs-sequence" or probe.get("geometry") != "convex":
        return None if mask is None else mask.apex
    from usvs.render import Probe

    p = Probe(**{k: tuple(v) if isinstance(v, list) else v for k, v in probe.items()})
    return float(p.center_px[0]), float(p.center_px[1] + p.apex_y_m / p.pixel_size_m[1])


def _pixel_size(given: list[float] | None, from_input):
    """``--pixel-size`` (mm, one value or x and y) as (x, y), else the input's own."""
    if not given:
        return from_input
    if len(given) > 2 or any(not (v > 0 and np.isfinite(v)) for v in given):
        raise ValueError(f"--pixel-size: one or two finite positive numbers (mm), got {given}")
    return given[0], given[-1]


def _parse_seeds(seeds: list[str] | None, n_points: int) -> list[tuple[float, float]] | None:
    """``--seed X,Y`` (px), one per point, as (x, y) tuples; None when not given."""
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


def _result(args, src, metal: bool, res, pixel) -> dict:
    """The JSON-able result of a run; against the truth of a usvs sequence, the scores (px)."""
    errs = np.array(res.errors_px)
    out = {"input": str(args.input), "kind": src.kind, "frames": res.frames, "missing_frames": res.missing,
           "points": args.points, "states": {point_name(k): v for k, v in sorted(res.states.items())},
           "fps": round(res.frames / res.track_seconds, 1) if res.track_seconds > 0 else None,
           "metal_echoes": metal, "out": str(args.out), "format": args.format,
           "pixel_size_mm": list(pixel) if pixel else None, "rrd": args.rrd, "skipped": res.errors[:MAX_SKIPPED_LISTED]}
    if src.kind == "usvs-sequence":
        out |= {"rmse_px": float(np.sqrt(np.mean(errs**2))) if errs.size else None,
                "p95_px": float(np.percentile(errs, 95)) if errs.size else None,
                "scored_estimates": int(errs.size), "id_switches": res.id_switches}
    return out


def _summary(out: dict, res) -> str:
    conf = ", ".join(f"{point_name(k)}: {v.get('confirmed', 0)}/{res.frames} confirmed"
                     for k, v in sorted(res.states.items()))
    line = (f"tracked {res.frames} frames ({out['kind']}{', metal echoes' if out['metal_echoes'] else ''}) at "
            f"{out['fps']} frames/s: {conf}; rows in {out['out']}")
    if res.missing:
        line += f"; {res.missing} frames skipped (first: {res.errors[0]})"
    if out.get("rmse_px") is not None:
        line += (f"; vs truth: RMSE {out['rmse_px']:.3f} px, p95 {out['p95_px']:.3f} px, "
                 f"{res.id_switches} identity switches")
    return line
