"""``usvs calibrate``: spatial calibration of the probe (Krupa & Chaumette 2006, section 1)."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from usvs.pipeline.cli.common import (EXIT_FAILED, add_output_options, add_recording_options, announce_kernel_compilation, nonnegative_int,
                                      positive_int, print_result, progress, warn)
from usvs.pipeline.io.jsonout import json_text
from usvs.pipeline.io.paths import check_outputs

__all__ = ["add_parser", "run"]

MAX_SPREAD = 0.9  # --spread: fraction of the image the targets may cover
MAX_TILT_DEG = 60.0  # --tilt-deg: tilt of the plan's orientations about the image axes
#: ``--phantom`` value of Krupa & Chaumette's crossed-string phantom
CROSSED_STRINGS = "crossed-strings"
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
    p.add_argument("--out", default=None, metavar="FILE", help="write the result as JSON, e.g. calib.json (default: "
                                                             "no file; with --trials, the statistics)")
    add_recording_options(p, "the run (single trial)")
    _add_from_recording_options(p)
    _add_workers_options(p)
    add_output_options(p)


def _add_from_recording_options(p):
    """Calibration from a tracked recording (``--from``) and its exports."""
    g = p.add_argument_group("calibration from a recording (PLUS sequence)")
    g.add_argument("--from", dest="from_rec", default=None, metavar="REC",
                   help="calibrate from this tracked recording (.igs.mha / .seq.nrrd ...) instead of running the "
                        "simulator: needs --phantom")
    g.add_argument("--validation", default=None, metavar="REC2",
                   help="a second recording of the same set-up: the 3-D reprojection error on it")
    g.add_argument("--phantom", default=None, metavar="FILE.xml|crossed-strings",
                   help="a PLUS device-set XML with an N-wire PhantomDefinition and its Phantom-to-Reference "
                        "transform (fCal phantoms), or crossed-strings (Krupa & Chaumette's phantom)")
    g.add_argument("--plus-xml", default=None, metavar="FILE.xml",
                   help="write ImageToProbe and the errors as PLUS fCal's results XML")
    g.add_argument("--record", default=None, metavar="FILE.igs.mha",
                   help="(simulated run) also write the run's frames, flange poses ^0T_n, tracked crossings and the "
                        "assumed and true calibrations as a PLUS sequence, for --from ... --phantom crossed-strings")
    g.add_argument("--itk", default=None, metavar="FILE.tfm",
                   help="write ImageToProbe as an ITK transform file (.tfm or .txt) that 3D Slicer loads")


def _add_workers_options(p):
    """``--workers`` / ``--scheduler``: the trials on Dask workers (``usvs sweep``'s engine)."""
    from usvs.pipeline.cli.sweep import add_workers_options

    add_workers_options(p)


def run(args) -> int:
    if args.from_rec or args.phantom or args.validation:
        return _run_recording(args)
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

    if args.record and args.trials > 1:
        raise ValueError("--record: records one run, not --trials")
    settings = CalibrationSettings(n_poses=args.poses, features=args.features, seed=args.seed,
                                   pose_noise=_parse_pose_noise(args.pose_noise), max_steps=args.max_steps,
                                   tilt_deg=args.tilt_deg, spread=args.spread, robot=args.robot)
    check_outputs([args.scenario], files={"--out": args.out, "--rrd": args.rrd})
    res = _run_trials(args, sc, settings) if args.trials > 1 else _run_single(args, sc, settings)
    if args.out:
        Path(args.out).write_text(json_text(res, indent=1))
    res["out"] = args.out
    print_result(res, args.json, _summary)
    return EXIT_FAILED if "error" in res else 0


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

    from usvs.pipeline.cli.sweep import engine_client

    announce_kernel_compilation(_parts(args.features))
    with engine_client(args) as client, \
            progress(args.trials, "calibration trials", not args.no_progress, unit="trial") as bar:
        return run_trials(sc, args.trials, settings, bar, warn=warn, client=client)


def _run_single(args, sc, settings) -> dict:
    from usvs.pipeline.io.plus_record import Tee
    from usvs.pipeline.servo.calibration import run_calibration

    from usvs.pipeline.io.recording import Recorder

    recorder = Recorder.from_args(args, "probe", **RECORDING_OPTIONS)
    if recorder:
        rs = dataclasses.replace(sc, render_seed=args.seed).render_scenario()
        recorder.log_scene(rs.probe, rs.scene, sc.start)
    plus = _plus_record(args, sc)
    announce_kernel_compilation(_parts(args.features))
    try:
        with progress(args.poses, f"calibration {sc.name}", not args.no_progress, unit="pose") as bar:
            res = run_calibration(sc, settings, progress=bar, recorder=Tee(recorder, plus) if plus else recorder,
                                  warn=warn)
    finally:
        for sink in (recorder, plus):
            if sink:
                sink.close()
    res["rrd"] = args.rrd
    res["record"] = args.record
    return res


def _plus_record(args, sc):
    """``--record FILE``: the sink that writes the run as a PLUS sequence (None without it)."""
    if not args.record:
        return None
    from usvs.pipeline.calib.crossed import CrossedRunRecorder

    probe = dataclasses.replace(sc, render_seed=args.seed).render_scenario().probe
    return CrossedRunRecorder(args.record, probe, sc.nMs_true, sc.pixel_true_m, sc.nMs_assumed, sc.pixel_assumed_m)


def _written(res: dict) -> str:
    """Where the result went, for the summary line."""
    return f"; written to {res['out']}" if res["out"] else "; no file written (--out FILE keeps it)"


def _summary(res: dict) -> str:
    written = _written(res)
    if "stats" in res:
        return (f"calibration {res['scenario']}, {res['trials']} trials: "
                + ", ".join(f"{k} mean {v['mean']:.3g} / p95 {v['p95']:.3g}" for k, v in res["stats"].items())
                + f"{written}")
    if "error" in res:
        return (f"calibration {res['scenario']}: FAILED: {res['error']} ({res['poses_failed']} entries did not "
                f"converge: {[f['reason'] for f in res['failed']]}){written}")
    warn_poor = " (POOR PLAN: ill-conditioned)" if res["plan_poor"] else ""
    return (f"calibration {res['scenario']} ({res['features']}): {res['poses_used']} poses used, "
            f"{res['poses_failed']} failed; condition number {res['condition_number']:.1f}{warn_poor}; "
            f"rms residual {res['rms_residual_mm']:.3f} mm; errors: translation {res['translation_error_mm']:.3f} mm, "
            f"rotation {res['rotation_error_deg']:.3f} deg, scale {res['scale_error_pct']:.3f} %, reconstruction "
            f"{res['reconstruction_error_mm']:.3f} mm (assumed parameters: "
            f"{res['reconstruction_error_assumed_mm']:.2f} mm, {res['reconstruction_improvement']:.3g}x better); "
            f"tracked crossings up to {res['tracked_vs_true_px_max']:.2f} px from the true ones{written}")


def _run_recording(args) -> int:
    """``usvs calibrate --from REC --phantom P``: calibration from a tracked recording."""
    if not args.from_rec or not args.phantom:
        raise ValueError("--from REC and --phantom PHANTOM go together (calibration from a recording)")
    for opt in ("plus_xml", "itk"):
        if getattr(args, opt) and Path(getattr(args, opt)).suffix.lower() not in _EXPORT_SUFFIXES[opt]:
            raise ValueError(f"--{opt.replace('_', '-')} {getattr(args, opt)}: the file name must end in "
                             f"{' or '.join(_EXPORT_SUFFIXES[opt])}")
    inputs = [args.from_rec, args.validation, None if args.phantom == CROSSED_STRINGS else args.phantom]
    check_outputs(inputs, files={"--out": args.out, "--plus-xml": args.plus_xml, "--itk": args.itk})
    res = _crossed_result(args) if args.phantom == CROSSED_STRINGS else _nwire_result(args)
    _write_exports(res, args)
    if args.out:
        Path(args.out).write_text(json_text(res, indent=1))
    res["out"] = args.out
    return print_result(res, args.json, _recording_summary)


def _crossed_result(args) -> dict:
    """The crossed-string calibration of ``--from`` (a recording of ``usvs calibrate --record`` or
    of a robot run)."""
    from usvs.pipeline.calib.crossed import crossed_result
    from usvs.pipeline.io.plus import read_plus_sequence

    if args.validation:
        raise ValueError("--validation: only with an N-wire --phantom file (the crossed-string solve has no "
                         "independent points to validate on)")
    seq = read_plus_sequence(args.from_rec)
    with progress(len(seq), "crossed-string sweeps", not args.no_progress) as bar:
        return crossed_result(seq, bar)


def _nwire_result(args) -> dict:
    """The N-wire calibration of ``--from`` (and ``--validation``) on the ``--phantom`` file."""
    from usvs.pipeline.calib.phantom import load_phantom
    from usvs.pipeline.calib.report import nwire_result
    from usvs.pipeline.io.plus import read_plus_sequence

    phantom = load_phantom(args.phantom)
    cal = read_plus_sequence(args.from_rec)
    val = read_plus_sequence(args.validation) if args.validation else None
    total = len(cal) + (len(val) if val is not None else 0)
    announce_kernel_compilation(("vision",))
    with progress(total, "N-wire dots", not args.no_progress) as bar:
        return nwire_result(cal, phantom, val, bar)


_EXPORT_SUFFIXES = {"plus_xml": (".xml",), "itk": (".tfm", ".txt")}


def _write_exports(res: dict, args):
    """The PLUS XML and the ITK transform, when asked for."""
    from usvs.pipeline.calib.export import write_itk_transform, write_plus_xml

    M = np.asarray(res["image_to_probe"])
    if args.plus_xml:
        write_plus_xml(args.plus_xml, M, res["calibration_errors"], res["validation_errors"])
        res["plus_xml"] = args.plus_xml
    if args.itk:
        write_itk_transform(args.itk, M)
        res["itk"] = args.itk


def _recording_summary(res: dict) -> str:
    val = res["validation_pre3d_mean_mm"]
    sx, sy = res["pixel_size_mm"]
    return (f"calibration of {res['recording']} ({res['phantom']}): {res['frames_used']} frames used, "
            f"{res['frames_rejected']} rejected; pixel size {sx:.5f} x {sy:.5f} mm; 3-D reprojection error "
            f"{res['calibration_pre3d_mean_mm']:.3f} +- {res['calibration_pre3d_std_mm']:.3f} mm"
            + (f", validation {val:.3f} +- {res['validation_pre3d_std_mm']:.3f} mm" if val is not None else "")
            + _written(res))
