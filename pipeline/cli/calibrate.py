"""``usvs calibrate``: spatial calibration of the probe (Krupa & Chaumette 2006, section 1)."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from usvs.pipeline.cli.common import (add_output_options, add_recording_options, announce_kernel_compilation, nonnegative_int,
                                      positive_int, print_result, progress, warn)
from usvs.pipeline.io.jsonout import json_text

__all__ = ["add_parser", "run"]

DEFAULT_OUT = "calib.json"
MAX_SPREAD = 0.9  # --spread: fraction of the image the targets may cover
MAX_TILT_DEG = 60.0  # --tilt-deg: tilt of the plan's orientations about the image axes
#: recording of a calibration run: every 4th frame image (JPEG 70)
RECORDING_OPTIONS = {"jpeg_quality": 70, "image_every": 4}


def add_parser(subparsers):
    p = subparsers.add_parser("calibrate", help="spatial calibration of the probe: the servo task at many "
                                                "orientations, then the off-line solve of ^nT_s and the pixel size",
                              description="Automatic spatial calibration (Krupa & Chaumette 2006, section 1): the "
                                          "probe guidance loop brings the string crossing to a plan of image targets "
                                          "at a plan of probe orientations, records the end-effector pose and the "
                                          "tracked crossing at each, then solves ^0T_n ^nT_s [S_x(x-x_c), S_y(y-y_c), "
                                          "0, 1] = ^0P* by robust nonlinear least squares. Reports the estimate, its "
                                          "uncertainties, the residuals and, against the simulator's truth, the "
                                          "errors.")
    p.add_argument("--scenario", default="paper-2", metavar="paper-1|paper-2|PATH",
                   help="probe-servo scenario: true and assumed calibration, start pose (default: paper-2, "
                        "assumed parameters ~10 %% off)")
    p.add_argument("--poses", type=positive_int, default=12, help="plan entries (orientations and targets; default 12)")
    p.add_argument("--features", choices=("ideal", "images"), default="images",
                   help="rendered and tracked B-mode frames (default) or exact crossings")
    p.add_argument("--noise", type=float, default=None, metavar="PX",
                   help="--features ideal: Gaussian noise on the crossings, px (default: the scenario's)")
    p.add_argument("--pose-noise", default="0,0", metavar="MM,DEG",
                   help="Gaussian noise on each recorded end-effector pose: translation mm, rotation deg (default 0,0)")
    p.add_argument("--seed", type=nonnegative_int, default=0, help="seed of the plan, scatterers and noise (default 0)")
    p.add_argument("--trials", type=positive_int, default=1,
                   help="Monte-Carlo: this many runs over seeds seed, seed+1, ...; reports mean and 95th percentile")
    p.add_argument("--max-steps", type=positive_int, default=600,
                   help="iterations allowed per plan entry (default 600)")
    p.add_argument("--robot", choices=("none", "ur5"), default="none",
                   help="none: the end-effector pose integrated exactly (the paper's simulator); ur5: a UR5 arm in "
                        "joint velocity, ^0T_n from its forward kinematics")
    p.add_argument("--tilt-deg", type=float, default=20.0,
                   help="plan: orientations tilted up to this about the image axes (and spun 1.5x about the normal)")
    p.add_argument("--spread", type=float, default=0.3,
                   help="plan: targets spread over this fraction of the image (0: all at the centre, which leaves "
                        "S_x, S_y unobservable; default 0.3)")
    p.add_argument("--out", default=None, metavar="FILE", help=f"write the result as JSON (default: {DEFAULT_OUT}; "
                                                             "with --trials, the statistics)")
    add_recording_options(p, "the run (single trial)")
    add_output_options(p)


def run(args) -> int:
    from usvs.pipeline.servo.probe import load_probe_scenario

    sc = load_probe_scenario(args.scenario)
    if args.noise is not None:
        if not (args.noise >= 0 and np.isfinite(args.noise)):
            raise ValueError(f"--noise: must be finite and >= 0, got {args.noise}")
        sc = dataclasses.replace(sc, feature_noise_px=float(args.noise))
    if not (0 <= args.spread <= MAX_SPREAD and 0 <= args.tilt_deg <= MAX_TILT_DEG):
        raise ValueError(f"--spread must be in [0, {MAX_SPREAD}] and --tilt-deg in [0, {MAX_TILT_DEG:g}], "
                         f"got {args.spread}, {args.tilt_deg}")
    from usvs.pipeline.servo.calibration import CalibrationSettings

    settings = CalibrationSettings(n_poses=args.poses, features=args.features, seed=args.seed,
                                   pose_noise=_parse_pose_noise(args.pose_noise), max_steps=args.max_steps,
                                   tilt_deg=args.tilt_deg, spread=args.spread, robot=args.robot)
    out_path = Path(args.out or DEFAULT_OUT)
    res = _run_trials(args, sc, settings) if args.trials > 1 else _run_single(args, sc, settings)
    out_path.write_text(json_text(res, indent=1))
    res["out"] = str(out_path)
    return print_result(res, args.json, _summary)


def _parse_pose_noise(text: str) -> tuple[float, float]:
    """``--pose-noise MM,DEG``: translation (mm) and rotation (deg) noise, both finite and >= 0."""
    try:
        mm, deg = (float(v) for v in text.split(","))
    except ValueError:
        raise ValueError(f"--pose-noise: expected MM,DEG (two numbers), got {text!r}") from None
    if mm < 0 or deg < 0 or not np.isfinite(mm + deg):
        raise ValueError(f"--pose-noise: must be finite and >= 0, got {text!r}")
    return mm, deg


def _parts(features: str) -> tuple[str, ...]:
    """The parts of usvs whose kernels the calibration compiles (see ``announce_kernel_compilation``)."""
    return ("render", "vision") if features == "images" else ()


def _run_trials(args, sc, settings) -> dict:
    from usvs.pipeline.servo.calibration import run_trials

    announce_kernel_compilation(_parts(args.features))
    with progress(args.trials, "calibration trials", not args.no_progress, unit="trial") as bar:
        return run_trials(sc, args.trials, settings, bar, warn=warn)


def _run_single(args, sc, settings) -> dict:
    from usvs.pipeline.servo.calibration import run_calibration

    from usvs.pipeline.io.recording import Recorder

    recorder = Recorder.from_args(args, "probe", **RECORDING_OPTIONS)
    if recorder:
        rs = dataclasses.replace(sc, render_seed=args.seed).render_scenario()
        recorder.log_scene(rs.probe, rs.scene, sc.start)
    announce_kernel_compilation(_parts(args.features))
    try:
        with progress(args.poses, f"calibration {sc.name}", not args.no_progress, unit="pose") as bar:
            res = run_calibration(sc, settings, progress=bar, recorder=recorder, warn=warn)
    finally:
        if recorder:
            recorder.close()
    res["rrd"] = args.rrd
    return res


def _summary(res: dict) -> str:
    out_path = res["out"]
    if "stats" in res:
        return (f"calibration {res['scenario']}, {res['trials']} trials: "
                + ", ".join(f"{k} mean {v['mean']:.3g} / p95 {v['p95']:.3g}" for k, v in res["stats"].items())
                + f"; written to {out_path}")
    if "error" in res:
        return (f"calibration {res['scenario']}: FAILED: {res['error']} ({res['poses_failed']} entries did not "
                f"converge: {[f['reason'] for f in res['failed']]}); written to {out_path}")
    warn_poor = " (POOR PLAN: ill-conditioned)" if res["plan_poor"] else ""
    return (f"calibration {res['scenario']} ({res['features']}): {res['poses_used']} poses used, "
            f"{res['poses_failed']} failed; condition number {res['condition_number']:.1f}{warn_poor}; "
            f"rms residual {res['rms_residual_mm']:.3f} mm; errors: translation {res['translation_error_mm']:.3f} mm, "
            f"rotation {res['rotation_error_deg']:.3f} deg, scale {res['scale_error_pct']:.3f} %, reconstruction "
            f"{res['reconstruction_error_mm']:.3f} mm (assumed parameters: "
            f"{res['reconstruction_error_assumed_mm']:.2f} mm, {res['reconstruction_improvement']:.3g}x better); "
            f"tracked crossings up to {res['tracked_vs_true_px_max']:.2f} px from the true ones; written to {out_path}")
