"""Krupa & Chaumette's crossed-string calibration from a recording (``--phantom crossed-strings``).

A recording of ``usvs calibrate --record`` (or of a real robot run): frames, the flange pose
``^0T_n`` per frame as ``ProbeToTracker`` (mm) and, from usvs, the tracked crossings per frame
(``CrossingPointsPx`` = ``x1 y1 x2 y2``, ``CrossingPointStates``).  The sweeps are found in the poses:
runs of frames where the flange translates along one direction without turning (how the live
calibration sweeps its plane through the crossing).  In each, the two crossings' pixels are lines
in the sweep offset and meet where the plane contains the crossing
(:func:`usvs.pipeline.servo.calibration.meet_sweep`, as live); the poses and pixels there give
``^0T_n ^nT_s [S_x (x - x_c), S_y (y - y_c), 0, 1] = ^0P*`` (eq. 6 + 1), solved by
:func:`usvs.control.calibration.solve_calibration` from the recording's assumed calibration.
Without the tracked-point fields (another program's recording) the two strongest blobs of each
frame are taken as the crossings.
"""
from __future__ import annotations

import numpy as np
import pinocchio as pin

from usvs.control.calibration import image_to_probe_from_nts, solve_calibration
from usvs.pipeline.io.plus import field_numbers
from usvs.pipeline.io.plus_record import pose_mm
from usvs.pipeline.servo.calibration import MIN_SOLVE_POSES, SWEEP_SEP_PX, SWEEP_STATES, meet_sweep

__all__ = ["CrossedRunRecorder", "find_sweeps", "crossed_result", "POINTS_FIELD", "STATES_FIELD", "ASSUMED_FIELD"]

POINTS_FIELD, STATES_FIELD = "CrossingPointsPx", "CrossingPointStates"
#: global fields: the calibration the run assumed (the solve's start) and the image centre
ASSUMED_FIELD, CENTER_FIELD = "UsvsAssumedImageToProbe", "UsvsImageCenterPx"
#: a sweep step turns the flange less than this (rad) and moves it at least this far (m) ...
SWEEP_MAX_TURN_RAD, SWEEP_MIN_STEP_M = 1e-4, 2e-5
#: ... within this angle of the sweep's first step (rad)
SWEEP_MAX_BEND_RAD = np.radians(5.0)
#: a sweep has at least this many frames
MIN_SWEEP_RUN = 10
MM_PER_M = 1000.0


class CrossedRunRecorder:
    """A sink (``log_probe_step``) that writes a calibration run as a PLUS sequence: every step's
    frame (blank, ``ImageStatus`` INVALID, when the run has no images), ``ProbeToTracker`` = ^0T_n
    (mm), the true ``ImageToProbe`` of the simulator, and the tracked crossings; the assumed
    calibration and the image centre as global fields.

    Parameters
    ----------
    path : str or pathlib.Path
        The ``.igs.mha`` / ``.igs.nrrd`` file to write.
    probe : usvs.render.Probe
        Image size, pixel size and centre ``(x_c, y_c)`` (px).
    true_nMs : pinocchio.SE3
        The simulator's ``^nT_s`` (m).
    true_pixel_m : (float, float)
        Its ``(S_x, S_y)`` (m/px).
    assumed_nMs, assumed_pixel_m : pinocchio.SE3, (float, float)
        The calibration the run assumed (m, m/px): the solve's start.
    """

    def __init__(self, path, probe, true_nMs: pin.SE3, true_pixel_m, assumed_nMs: pin.SE3, assumed_pixel_m):
        from usvs.pipeline.io.plus_write import PlusSequenceWriter

        center = probe.center_px
        assumed = image_to_probe_from_nts(assumed_nMs, assumed_pixel_m, center)
        self._true = image_to_probe_from_nts(true_nMs, true_pixel_m, center)
        self._blank = np.zeros((probe.height_px, probe.width_px), dtype=np.uint8)
        self._writer = PlusSequenceWriter(path, tuple(v * MM_PER_M for v in probe.pixel_size_m), fields={
            ASSUMED_FIELD: " ".join(f"{v:.10g}" for v in assumed.ravel()),
            CENTER_FIELD: f"{center[0]:.10g} {center[1]:.10g}"})

    def log_probe_step(self, rec):
        """Append one servo step (a probe step record): its frame, ``^0T_n`` and tracked crossings.

        Parameters
        ----------
        rec : StepRecord
            Reads ``frame``, ``wMn``, ``t_s`` (s), ``s_px`` (2, 2) (px) and ``states``.
        """
        pts = " ".join(f"{v:.6f}" for v in np.asarray(rec.s_px, dtype=np.float64).ravel())
        image = rec.frame.image if rec.frame is not None else self._blank
        self._writer.append(image, {"ProbeToTracker": pose_mm(rec.wMn), "ImageToProbe": self._true}, float(rec.t_s),
                            fields={POINTS_FIELD: pts, STATES_FIELD: " ".join(rec.states)},
                            image_ok=rec.frame is not None)

    def close(self):
        """Finish the file (the frame count and the data are written)."""
        self._writer.close()


def find_sweeps(poses) -> list[list[int]]:
    """Runs of frames where the flange translates along one direction without turning.

    Parameters
    ----------
    poses : sequence of pinocchio.SE3 or None
        Flange poses ``^0T_n`` per frame (m); None where unknown.

    Returns
    -------
    list of list of int
        Frame indices of each run, runs of at least ``MIN_SWEEP_RUN`` frames.
    """
    runs, run, first_dir = [], [], None
    for k in range(1, len(poses)):
        a, b = poses[k - 1], poses[k]
        ok = a is not None and b is not None
        if ok:
            d = a.inverse() * b
            step = float(np.linalg.norm(d.translation))
            ok = np.linalg.norm(pin.log3(d.rotation)) < SWEEP_MAX_TURN_RAD and step > SWEEP_MIN_STEP_M
            u = d.translation / step if ok else None
            if ok and run and np.arccos(np.clip(u @ first_dir, -1, 1)) > SWEEP_MAX_BEND_RAD:
                ok = False
        if ok and not run:
            run, first_dir = [k - 1, k], u
        elif ok:
            run.append(k)
        else:
            if len(run) >= MIN_SWEEP_RUN:
                runs.append(run)
            run = []
    if len(run) >= MIN_SWEEP_RUN:
        runs.append(run)
    return runs


def _points(seq, k: int):
    """Frame k's two crossings (2, 2) px and their states: the recorded tracks, else the two
    strongest blobs of the frame (state ``detected``), else None."""
    fields = seq.fields(k)
    if POINTS_FIELD in fields:
        px = field_numbers(fields[POINTS_FIELD], seq, f"frame {k}, {POINTS_FIELD}", per=2).reshape(-1, 2)
        return px, fields.get(STATES_FIELD, "").split()
    if not seq.image_ok(k):
        return None, []
    from usvs.pipeline.vision.detect import detect_blobs

    blobs = detect_blobs(seq.image(k))[:2]
    if len(blobs) < 2:
        return None, []
    return np.array(sorted((b.x, b.y) for b in blobs)), ["detected", "detected"]


def _sweep_measurement(seq, frames, poses):
    """(pose ^0T_n, pixel, diagnostics) where one sweep's plane contains the crossing, or (None,
    None, diagnostics with the reason)."""
    w0 = poses[frames[0]]
    d = (w0.inverse() * poses[frames[-1]]).translation
    d = d / np.linalg.norm(d)
    rows = []
    for k in frames:
        px, states = _points(seq, k)
        if px is None or len(px) != 2 or not np.all(np.isfinite(px)):
            continue
        if all(s in SWEEP_STATES + ("detected",) for s in states) and np.hypot(*(px[0] - px[1])) >= SWEEP_SEP_PX:
            rows.append((float((w0.inverse() * poses[k]).translation @ d), px, poses[k]))
    return meet_sweep(rows)


def _assumed(seq):
    """The solve's start: the recording's assumed calibration (or its ImageToProbe) as ^nT_s (m),
    S_x, S_y (m/px) and the image centre (px)."""
    rows, cols = seq.frame_shape
    center = field_numbers(seq.header.get(CENTER_FIELD, f"{cols / 2} {rows / 2}"), seq, CENTER_FIELD, 2)
    if ASSUMED_FIELD in seq.header:
        M = field_numbers(seq.header[ASSUMED_FIELD], seq, ASSUMED_FIELD, 16).reshape(4, 4)
    elif "ImageToProbe" in seq.transform_names and seq.transform("ImageToProbe", 0) is not None:
        M = seq.transform("ImageToProbe", 0)
    else:
        raise ValueError(f"{seq.path}: no {ASSUMED_FIELD} field nor ImageToProbeTransform: the crossed-string "
                         "solve needs a first guess of the calibration")
    s_mm = np.linalg.norm(M[:3, :2], axis=0)
    R = M[:3, :3] / np.linalg.norm(M[:3, :3], axis=0)
    U, _, Vt = np.linalg.svd(R)
    R = U @ Vt
    t_mm = M[:3, 3] + M[:3, :2] @ center
    return pin.SE3(R, t_mm / MM_PER_M), s_mm / MM_PER_M, center


def crossed_result(seq, progress=None) -> dict:
    """The crossed-string calibration of a recording (see the module notes), JSON-ready.

    Parameters
    ----------
    seq : PlusSequence
        The recording (``ProbeToTracker`` = ^0T_n in mm per frame).
    progress : tqdm, optional
        Advanced by each sweep's frame count.

    Returns
    -------
    dict
        ``image_to_probe`` (4x4, mm), ``pixel_size_mm``, ``usvs`` (``^nT_s`` in m, ``S_x, S_y``
        m/px, centre px, ``^0P*`` m), ``sigma``, the sweeps used and rejected, the errors (mm) per
        sweep and the conditioning.

    Raises
    ------
    ValueError
        Naming the file: too few sweeps, or sweeps through the crossing, or no assumed calibration.
    """
    poses = [None if (T := seq.transform("ProbeToTracker", k)) is None else
             pin.SE3(T[:3, :3], T[:3, 3] / MM_PER_M) for k in range(len(seq))]
    sweeps = find_sweeps(poses)
    if len(sweeps) < MIN_SOLVE_POSES:
        raise ValueError(f"{seq.path}: {len(sweeps)} sweeps found in the ProbeToTracker poses (runs of at least "
                         f"{MIN_SWEEP_RUN} frames translating along one direction without turning), at least "
                         f"{MIN_SOLVE_POSES} needed")
    nMs0, s0, center = _assumed(seq)
    measured, rejected = [], []
    for i, run in enumerate(sweeps):
        wMn, px, diag = _sweep_measurement(seq, run, poses)
        if progress is not None:
            progress.update(len(run))
        if wMn is None:
            rejected.append({"sweep": i, "frames": [run[0], run[-1]], "reason": diag["reason"]})
        else:
            measured.append((wMn, px, {"sweep": i, "frames": [run[0], run[-1]], **diag}))
    if len(measured) < MIN_SOLVE_POSES:
        raise ValueError(f"{seq.path}: {len(measured)} sweeps through the crossing found, at least {MIN_SOLVE_POSES} "
                         f"needed ({len(rejected)} rejected: {[r['reason'] for r in rejected]})")
    sol = solve_calibration([m[0] for m in measured], [m[1] for m in measured], center, nMs0, tuple(s0))
    return _crossed_report(seq, sol, center, measured, rejected)


def _crossed_report(seq, sol, center, measured, rejected) -> dict:
    M = image_to_probe_from_nts(sol.nMs, sol.pixel_size_m, center)
    err = np.linalg.norm(sol.residuals_m, axis=1) * MM_PER_M
    return {
        "recording": str(seq.path), "validation": None, "phantom": "crossed-strings",
        "image_to_probe": M.tolist(), "pixel_size_mm": [v * MM_PER_M for v in sol.pixel_size_m],
        "usvs": {"nTs": np.asarray(sol.nMs.homogeneous).tolist(), "nts_m": sol.nMs.translation.tolist(),
                 "nRs_rotation_vector_rad": pin.log3(sol.nMs.rotation).tolist(),
                 "pixel_size_m": list(sol.pixel_size_m), "center_px": list(map(float, center)), "P_m": sol.P.tolist()},
        "sigma": {"translation_mm": (sol.sigma_translation_m * MM_PER_M).tolist(),
                  "rotation_deg": np.degrees(sol.sigma_rotation_rad).tolist(),
                  "pixel_size_pct": (sol.sigma_pixel_size_m / np.asarray(sol.pixel_size_m) * 100).tolist(),
                  "P_mm": (sol.sigma_P_m * MM_PER_M).tolist()},
        "frames_total": len(seq), "frames_used": int(sum(m[2]["sweep_frames_used"] for m in measured)),
        "sweeps_used": len(measured), "sweeps": [m[2] for m in measured],
        "frames_rejected": int(sum(r["frames"][1] - r["frames"][0] + 1 for r in rejected)),
        "sweeps_rejected": len(rejected), "rejected": rejected,
        "calibration_pre3d_mean_mm": float(err.mean()), "calibration_pre3d_std_mm": float(err.std()),
        "calibration_errors": {"mean_mm": float(err.mean()), "std_mm": float(err.std()), "per_sweep_mm": err.tolist()},
        "validation_pre3d_mean_mm": None, "validation_pre3d_std_mm": None, "validation_errors": None,
        "condition_number": sol.condition_number, "unobservable": sol.unobservable,
        "error_definition": "|^0T_n ^nT_s [S_x(x-x_c), S_y(y-y_c), 0, 1] - ^0P*| per sweep (mm)",
    }
