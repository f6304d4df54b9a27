"""Automatic spatial calibration (Krupa & Chaumette 2006, section 1): the probe-guidance task at
many orientations and image targets, then the off-line solve (``usvs.control.calibration``).

1. A plan: orientations ``^0R_s*(k)`` (the theta-u secondary task's references, eqs. 22-24) and
   image targets ``s*(k)`` of the crossing ``^0P*``, spread over the image so that ``S_x, S_y`` are
   observable and rotated enough that the translation is; every orientation keeps both strings
   crossing the plane steeply (``|u_z| >= min_uz``).  Its conditioning is reported before anything
   runs (``plan_condition_number``).
2. For each entry, the loop of ``usvs.pipeline.servo.probe`` (from where the last entry ended) brings
   the probe to the entry's orientation with its plane a few mm along its normal from ``^0P*``:
   the targets are the two crossings' pixels there, ``s* + offset u_xy / u_z / S`` from the
   estimated lines, so the two echoes stay apart and are tracked as two blobs.
3. A sweep along the normal through the crossing measures where the plane contains ``^0P*``:
   each crossing's pixel is exactly linear in the sweep offset (eqs. 1-4 under a pure flange
   translation), the two fitted lines meet at that offset, and the pose ``^0T_n`` there and the
   meeting pixel are recorded.  Only frames where the two echoes are tracked apart count: two
   echoes fused into one blob say nothing about their separation, and a join held by the servo
   on such a blob can sit millimetres off the crossing (what a wrong assumed calibration makes the
   line model predict).  Entries that do not converge, or whose lines do not meet, are skipped
   and reported.
4. The solve, the errors against the simulator's truth, and the reconstruction error of held-out
   image points (a 5 x 5 grid over the image at every recorded pose) with the estimated versus the
   assumed parameters.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from usvs.control import pixel_from_metric
from usvs.render import intersect_line_plane
from usvs.control.calibration import POOR_CONDITION, image_point_in_world, plan_conditioning, solve_calibration

from usvs.pipeline.servo.probe import ProbeLoop, ProbeServo, ProbeServoScenario

__all__ = ["PlanEntry", "CalibrationSettings", "make_plan", "run_calibration", "run_trials", "calibration_errors",
           "meet_sweep"]

#: the crossing rates need line estimates fed this many points; the entry's offset is chosen after this many
RATES_AFTER, OFFSET_AFTER = 3, 10
#: the sweep's frames count where both points are measured alone and at least SWEEP_SEP_PX apart
SWEEP_STATES, SWEEP_SEP_PX = ("confirmed", "ideal"), 10.0
#: a line steeper than this (|u_z|) to the plane gives a usable crossing rate
MIN_RATE_UZ = 0.1
#: the servo's targets are re-aimed every this many steps
RETARGET_EVERY = 10
#: theta-u counts as stalled when it moved less than STALL_DEG over STALL_STEPS steps
STALL_STEPS = 10
STALL_DEG = 0.1
#: the plane offset of an entry (m), at least and at most
MIN_OFFSET_M, MAX_OFFSET_M = 0.5e-3, 6e-3
#: the sweep goes this many times as far as the estimated offset of the crossing
SWEEP_REACH = 2.4
#: sweep steps: at least this many, and about this far each (m)
MIN_SWEEP_STEPS, SWEEP_STEP_M = 40, 0.15e-3
#: the sweep's fit needs this many frames with both crossings apart, and must fit within (px)
MIN_SWEEP_FRAMES, MAX_SWEEP_FIT_PX = 8, 1.0
#: the solve needs this many poses (11 unknowns, 3 equations a pose)
MIN_SOLVE_POSES = 4
#: the plan's base normal leans this far towards -z (down into the tank), before normalising
BASE_DOWN_LEAN = 0.4
#: orientations drawn per planned pose before the plan gives up
PLAN_TRIES_PER_POSE = 200
#: the spin about the normal ranges over this many times the tilt
SPIN_PER_TILT = 1.5
#: held-out image points of the reconstruction error: a GRID x GRID grid over this fraction of the image
RECON_GRID, RECON_MARGIN = 5, 0.1


@dataclass(frozen=True)
class PlanEntry:
    rotation: np.ndarray  # ^0R_s* (3, 3)
    target_px: np.ndarray  # (2,) the crossing's target pixel (x, y)


def _base_rotation(line_dirs) -> np.ndarray:
    """A probe orientation whose plane normal is equally inclined to the phantom's lines and whose
    lateral axis points down (as the paper's start pose)."""
    z = -np.sum([d / np.linalg.norm(d) for d in line_dirs], axis=0)
    z = z / np.linalg.norm(z) + np.array([0.0, 0.0, -BASE_DOWN_LEAN])
    z /= np.linalg.norm(z)
    x = np.array([0.0, 0.0, -1.0]) - z * z[2] * -1.0
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def make_plan(n_poses: int, line_dirs, image_size_px, center_px, seed: int = 0, tilt_deg: float = 20.0,
              spread: float = 0.3, min_uz: float = 0.45) -> list[PlanEntry]:
    """``n_poses`` plan entries: orientations tilted up to ``tilt_deg`` about the image axes and
    spun up to 1.5 ``tilt_deg`` about the normal from a base orientation, keeping ``|u_z| >= min_uz``
    for every line; targets uniform over the central ``spread`` fraction of the image, the first
    at the centre."""
    if n_poses < MIN_SOLVE_POSES:
        raise ValueError(f"calibration plan: 11 unknowns need at least {MIN_SOLVE_POSES} poses, got {n_poses}")
    rng = np.random.default_rng(seed)
    base = _base_rotation(line_dirs)
    w, h = image_size_px
    out = []
    tries = 0
    while len(out) < n_poses:
        tries += 1
        if tries > PLAN_TRIES_PER_POSE * n_poses:
            raise ValueError(f"calibration plan: cannot find {n_poses} orientations with |u_z| >= {min_uz}")
        if not out:
            R, t = base, np.asarray(center_px, dtype=np.float64)
        else:
            a = np.radians(np.r_[rng.uniform(-tilt_deg, tilt_deg, 2), rng.uniform(-SPIN_PER_TILT * tilt_deg, SPIN_PER_TILT * tilt_deg)])
            R = base @ pin.exp3(a)
            t = np.asarray(center_px) + rng.uniform(-0.5, 0.5, 2) * spread * np.array([w, h])
        uz = [abs(R[:, 2] @ (d / np.linalg.norm(d))) for d in line_dirs]
        if min(uz) >= min_uz:
            out.append(PlanEntry(R, np.asarray(t, dtype=np.float64)))
    return out


def _crossing(lines) -> np.ndarray:
    """The point nearest to all lines (their common point for a crossed-string phantom), F_0."""
    A, b = np.zeros((3, 3)), np.zeros(3)
    for ln in lines:
        u = ln.direction / np.linalg.norm(ln.direction)
        P = np.eye(3) - np.outer(u, u)
        A += P
        b += P @ ln.point
    return np.linalg.solve(A, b)


def _reconstruction_error_mm(poses, nMs_a, s_a, nMs_b, s_b, image_size_px, center_px) -> dict:
    w, h = image_size_px
    lo, hi = RECON_MARGIN, 1.0 - RECON_MARGIN
    gx, gy = np.meshgrid(np.linspace(lo * w, hi * w, RECON_GRID), np.linspace(lo * h, hi * h, RECON_GRID))
    grid = np.column_stack([gx.ravel(), gy.ravel()])
    d = np.concatenate([np.linalg.norm(image_point_in_world(p, nMs_a, s_a, grid, center_px)
                                       - image_point_in_world(p, nMs_b, s_b, grid, center_px), axis=1) for p in poses])
    return {"mean": float(d.mean() * 1e3), "max": float(d.max() * 1e3)}


def calibration_errors(sol, sc: ProbeServoScenario, poses, image_size_px, center_px) -> dict:
    """Errors of a solution against the scenario's true calibration (mm, deg, %)."""
    t_err = float(np.linalg.norm(sol.nMs.translation - sc.nMs_true.translation) * 1e3)
    r_err = float(np.degrees(np.linalg.norm(pin.log3(sol.nMs.rotation.T @ sc.nMs_true.rotation))))
    s_err = float(max(abs(a / b - 1.0) for a, b in zip(sol.pixel_size_m, sc.pixel_true_m)) * 100)
    est = _reconstruction_error_mm(poses, sol.nMs, sol.pixel_size_m, sc.nMs_true, sc.pixel_true_m, image_size_px, center_px)
    ass = _reconstruction_error_mm(poses, sc.nMs_assumed, sc.pixel_assumed_m, sc.nMs_true, sc.pixel_true_m,
                                   image_size_px, center_px)
    return {"translation_error_mm": t_err, "rotation_error_deg": r_err, "scale_error_pct": s_err,
            "reconstruction_error_mm": est["mean"], "reconstruction_error_max_mm": est["max"],
            "reconstruction_error_assumed_mm": ass["mean"],
            "reconstruction_improvement": ass["mean"] / max(est["mean"], 1e-12)}


def crossing_rates_px(servo: ProbeServo, rotation: np.ndarray) -> np.ndarray | None:
    """How fast each string crossing moves in the image (n, 2) px per metre when the probe, with
    orientation ``rotation`` (``^0R_s``, as the controller knows it), translates along its normal:
    ``u_xy / u_z / S`` for each line's estimated direction ``u`` in that frame (eqs. 1-4, 33; the
    line's point at elevation z images z u_xy / u_z away).  None before the lines are estimated or
    for a line nearly parallel to the plane."""
    counts, u0 = servo.line_directions_world()
    if any(n < RATES_AFTER for n in counts):
        return None
    out = []
    for u_w in u0:
        u = rotation.T @ u_w
        if abs(u[2]) < MIN_RATE_UZ:
            return None
        out.append(u[:2] / u[2] / np.asarray(servo.sc.pixel_assumed_m))
    return np.array(out)


def apart_targets(servo: ProbeServo, rotation: np.ndarray, target_px, offset_m: float) -> np.ndarray | None:
    """Image targets (n, 2) px of the string crossings when the probe has orientation ``rotation``
    and its plane is ``offset_m`` along its normal from the crossing ``^0P*`` seen at ``target_px``:
    ``s_i* = s* + offset * rate_i`` (:func:`crossing_rates_px`)."""
    rates = crossing_rates_px(servo, rotation)
    return None if rates is None else np.asarray(target_px) + offset_m * rates


def _sweep_frames(loop: ProbeLoop, sc, recorder, travel_m: float, frames: int, min_sep_px: float):
    """The sweep's frames: the probe moved along its normal (as the controller knows it) by
    ``travel_m`` in ``frames`` steps; (rows of (offset m, both pixels (2, 2), pose ^0T_n) where both
    points are tracked apart, the last record, a reason it stopped or None)."""
    d_n = sc.nMs_assumed.rotation[:, 2]  # the plane normal in F_n, as the controller knows it
    rows, rec, wMn0 = [], None, None
    for dv in [travel_m / frames] * frames:
        v = np.zeros(6)
        v[2] = dv / sc.period_s  # probe-frame z velocity: this frame's step of the sweep
        rec = loop.step(commanded=v)
        wMn0 = rec.wMn if wMn0 is None else wMn0
        lam = float((wMn0.inverse() * rec.wMn).translation @ d_n)  # the offset the frame was measured at
        if recorder is not None:
            recorder.log_probe_step(rec)
        if rec.stopped:
            return rows, rec, f"sweep: {rec.stopped}"
        if all(st in SWEEP_STATES for st in rec.states) and np.hypot(*(rec.s_px[0] - rec.s_px[1])) >= min_sep_px:
            rows.append((lam, rec.s_px.copy(), rec.wMn.copy()))
    return rows, rec, None


def _meeting_point(rows):
    """Fit each crossing's pixel as a straight line of the sweep offset (both identity assignments
    through the join: the one the lines agree with); (rms px, fitted coefficients (a, b) per point)."""
    lams = np.array([r[0] for r in rows])
    A = np.column_stack([np.ones_like(lams), lams])
    best = None
    for swap_far in (False, True):  # identities through the join: the assignment the lines agree with
        p = np.array([r[1] for r in rows])
        far = (lams - lams[0]) / (lams[-1] - lams[0]) > 0.5  # the side of the sweep's end
        if swap_far:
            p[far] = p[far][:, ::-1]
        coef = [np.linalg.lstsq(A, p[:, i, :], rcond=None)[0] for i in range(2)]  # rows (a, b), cols (x, y)
        res = np.concatenate([p[:, i, :] - A @ coef[i] for i in range(2)])
        rms = float(np.sqrt(np.mean(res**2)))
        if best is None or rms < best[0]:
            best = (rms, coef)
    return best


def _sweep(loop: ProbeLoop, sc, recorder, travel_m: float, frames: int, min_sep_px: float = SWEEP_SEP_PX):
    """Measure where the image plane passes through the string crossing by a sweep of the probe
    along its normal (as the controller knows it) by ``travel_m`` in ``frames`` frames, from a plane
    offset where the two crossings are seen apart, through the crossing, to where they are apart
    again on the other side.  The robot's displacement is a pure flange translation along a fixed
    direction, so each crossing's pixel is exactly linear in the sweep offset (a straight line cut
    by a translated plane, eqs. 1-4): the two fitted lines meet at the offset where the plane
    contains the crossing.  Only frames where both points are tracked apart (``confirmed``, >=
    ``min_sep_px``) enter, so a merged blob is never taken for the crossing.  Returns (pose ^0T_n at
    the meeting offset, its pixel, diagnostics, the last step's record) or (None, None,
    diagnostics with the reason, the last record)."""
    rows, rec, reason = _sweep_frames(loop, sc, recorder, travel_m, frames, min_sep_px)
    if reason is not None:
        return None, None, {"reason": reason}, rec
    wMn, px, diag = meet_sweep(rows)
    if "sweep_frames_used" in diag:
        diag["sweep_travel_mm"] = travel_m * 1e3
    return wMn, px, diag, rec


def meet_sweep(rows):
    """Where a sweep's plane contains the crossing (see :func:`_sweep`), from its frames' rows
    ``(offset m, both crossings' pixels (2, 2), pose ^0T_n)``: (pose ^0T_n at the meeting offset,
    its pixel, diagnostics) or (None, None, diagnostics with the reason)."""
    if len(rows) < MIN_SWEEP_FRAMES:
        return None, None, {"reason": f"sweep: only {len(rows)} frames with both crossings apart"}
    lams = np.array([r[0] for r in rows])
    rms, (c1, c2) = _meeting_point(rows)
    da, db = c1[0] - c2[0], c1[1] - c2[1]
    lam_star = float(-(da @ db) / (db @ db))
    p1, p2 = c1[0] + lam_star * c1[1], c2[0] + lam_star * c2[1]
    miss = float(np.hypot(*(p1 - p2)))
    diag = {"sweep_frames_used": len(rows), "sweep_fit_rms_px": rms, "lines_miss_px": miss,
            "plane_offset_mm": lam_star * 1e3}
    if not (lams.min() < lam_star < lams.max()):
        return None, None, dict(diag, reason="sweep: the crossing is outside the swept range")
    if rms > MAX_SWEEP_FIT_PX or miss > MAX_SWEEP_FIT_PX:
        return None, None, dict(diag, reason=f"sweep: the crossings' lines do not meet (rms {rms:.2f} px, "
                                             f"miss {miss:.2f} px)")
    # the pose at the meeting offset: the recorded poses interpolated there (a pure translation along
    # d_n without a robot; with an arm, what its joints achieved)
    poses = [r[2] for r in rows]
    j = int(np.searchsorted(lams, lam_star)) if np.all(np.diff(lams) > 0) else int(np.argmin(np.abs(lams - lam_star)))
    j = min(max(j, 1), len(rows) - 1)
    a, b = poses[j - 1], poses[j]
    w = (lam_star - lams[j - 1]) / (lams[j] - lams[j - 1]) if lams[j] != lams[j - 1] else 0.0
    return a * pin.exp6(w * pin.log6(a.inverse() * b)), 0.5 * (p1 + p2), diag


@dataclass(frozen=True)
class CalibrationSettings:
    """How a calibration runs (see :func:`run_calibration`).

    Attributes
    ----------
    n_poses : int
        Plan entries (orientations and image targets).
    features : str
        ``images`` (rendered and tracked) or ``ideal`` (exact crossings, plus the scenario's
        ``feature_noise_px``).
    seed : int
        Seeds the plan, the rendered speckle and noise, and the pose noise.
    pose_noise : tuple of float
        (mm, deg) Gaussian noise on each recorded ``^0T_n`` (the robot's or tracker's pose error).
    max_steps, settle_steps : int
        An entry counts as reached after ``settle_steps`` steps within ``converge_px`` and
        ``converge_deg`` (or theta-u stalled), within ``max_steps``.
    converge_px, converge_deg : float
    sweep_sep_px : float
        The crossings' separation at the sweep's start (px).
    tilt_deg, spread : float
        The plan's rotation range and target spread (:func:`make_plan`).
    robot : str
        ``none`` (the end-effector pose integrated exactly, the paper's simulator) or ``ur5`` (the
        arm driven in joint velocity; ``^0T_n`` read from its forward kinematics).
    """

    n_poses: int = 12
    features: str = "images"
    seed: int = 0
    pose_noise: tuple = (0.0, 0.0)
    max_steps: int = 600
    settle_steps: int = 5
    converge_px: float = 1.0
    converge_deg: float = 0.3
    sweep_sep_px: float = 60.0
    tilt_deg: float = 20.0
    spread: float = 0.3
    robot: str = "none"


def _apart_offset(servo: ProbeServo, entry: PlanEntry, sweep_sep_px: float, rec) -> float | None:
    """The plane offset (m, signed: the side the crossings are on now, so they never cross on the
    way) at which the two crossings are ``sweep_sep_px / 2`` apart; None before the lines are known."""
    rates = crossing_rates_px(servo, entry.rotation)
    if rates is None:
        return None
    r = rates[0] - rates[1]  # px of separation per m of offset
    offset = float(np.clip(0.5 * sweep_sep_px / max(np.hypot(*r), 1e-9), MIN_OFFSET_M, MAX_OFFSET_M))
    d_now = rec.s_px[0] - rec.s_px[1] if rec is not None else None
    if d_now is not None and np.all(np.isfinite(d_now)) and r @ d_now < 0:
        offset = -offset
    return offset


def _servo_to_entry(loop: ProbeLoop, k: int, entry: PlanEntry, sc, st: CalibrationSettings, recorder, rec):
    """Step 1 of an entry: the probe to the entry's orientation with its plane offset from the
    crossing (the two crossings apart around the target: tracked as two blobs, never through a
    merge).  Returns (settled, steps, reason it held or None, theta-u history deg, last record)."""
    servo = loop.servo
    settled, steps, reason, tu_hist = 0, 0, None, []
    targets = np.tile(entry.target_px, (len(loop.world.lines), 1))
    offset = None
    while steps < st.max_steps:
        if steps % RETARGET_EVERY == 0:
            if offset is None and all(n >= OFFSET_AFTER for n in servo.line_directions_world()[0]):
                offset = _apart_offset(servo, entry, st.sweep_sep_px, rec)
            if offset is not None:
                t = apart_targets(servo, entry.rotation, entry.target_px, offset)
                targets = t if t is not None else targets
            servo.set_task(target_px=targets, reference=entry.rotation, soft_start_steps=0 if k else sc.soft_start_steps)
        rec = loop.step()
        steps += 1
        if recorder is not None:
            recorder.log_probe_step(rec)
        if rec.stopped:
            reason = rec.stopped
        err = float(np.max(np.abs(rec.s_px - rec.target_px))) if np.all(np.isfinite(rec.s_px)) else np.inf
        tu_hist.append(rec.theta_u_deg)
        # theta-u goes to 0 when the estimated lines are exact; otherwise it stalls where the
        # primary task allows: settled when it no longer moves
        still = len(tu_hist) > STALL_STEPS and abs(tu_hist[-1] - tu_hist[-STALL_STEPS - 1]) < STALL_DEG
        ok = offset is not None and err <= st.converge_px and (rec.theta_u_deg <= st.converge_deg or still)
        settled = settled + 1 if ok and not rec.stopped else 0
        if settled >= st.settle_steps:
            break
    return settled >= st.settle_steps, steps, reason, tu_hist, rec


def _calibrate_entry(loop: ProbeLoop, k: int, entry: PlanEntry, sc, st: CalibrationSettings, recorder, rec, truth):
    """One plan entry: servo to it, then the sweep through the crossing.  Returns (the entry's
    row, its failure row or None, (pose ^0T_n, pixel) or None, the last record); ``truth(wMn)``
    gives the simulator's true pixel of the crossing and plane-to-crossing distance (mm) there."""
    ok, steps, reason, tu_hist, rec = _servo_to_entry(loop, k, entry, sc, st, recorder, rec)
    if not ok:
        return {"entry": k, "converged": False, "steps": steps}, \
            {"entry": k, "steps": steps, "reason": reason or f"not converged in {st.max_steps} steps"}, None, rec
    # 2. the sweep through the crossing measures the pose and pixel where the plane contains it;
    # where the crossings would meet, from their separation now and the estimated lines: the
    # sweep goes SWEEP_REACH times as far (the estimated rate can be off by the calibration error)
    e_now = crossing_rates_px(loop.servo, loop.servo.estimated_pose().rotation)
    if e_now is None:
        return {"entry": k, "converged": False, "steps": steps}, \
            {"entry": k, "steps": steps, "reason": "a line is nearly parallel to the image plane"}, None, rec
    d_now, rate = rec.s_px[0] - rec.s_px[1], e_now[0] - e_now[1]  # px, px per m along the normal
    travel = SWEEP_REACH * (-float(d_now @ rate) / float(rate @ rate))
    wMn, px, diag, rec = _sweep(loop, sc, recorder, travel, max(MIN_SWEEP_STEPS, int(abs(travel) / SWEEP_STEP_M)))
    diag["theta_u_deg"] = float(tu_hist[-1])
    if wMn is None:
        return {"entry": k, "converged": False, "steps": steps, **diag}, \
            {"entry": k, "steps": steps, "reason": diag["reason"]}, None, rec
    true_px, plane_mm = truth(wMn)
    return {"entry": k, "converged": True, "steps": steps, "pixel": px.tolist(), "true_pixel": true_px.tolist(),
            "target_px": entry.target_px.tolist(), "plane_to_crossing_mm": plane_mm, **diag}, None, (wMn, px), rec


def _plan_condition(plan, sc, center, warn) -> dict:
    """The plan's conditioning at the assumed parameters (the crossing at its targets); ``warn``
    gets one line when it is poor."""
    plan_poses = []
    for e in plan:
        ps = np.array([sc.pixel_assumed_m[0] * (e.target_px[0] - center[0]),
                       sc.pixel_assumed_m[1] * (e.target_px[1] - center[1]), 0.0])
        wMs = pin.SE3(e.rotation, -e.rotation @ ps)  # the crossing at the world origin, for the planning only
        plan_poses.append(wMs * sc.nMs_assumed.inverse())
    cond = plan_conditioning(plan_poses, [e.target_px for e in plan], center, sc.nMs_assumed, sc.pixel_assumed_m)
    if cond["poor"] and warn is not None:
        dead = f"; unobservable: {', '.join(cond['unobservable'])}" if cond["unobservable"] else ""
        warn(f"poor calibration plan: condition number {cond['condition_number']:.3g} "
             f"(> {POOR_CONDITION:.0f}){dead}; spread the targets (--spread) or rotate more (--tilt-deg)")
    return cond


def run_calibration(sc: ProbeServoScenario, settings: CalibrationSettings = CalibrationSettings(), progress=None,
                    recorder=None, warn=None) -> dict:
    """The whole calibration on one scenario: the plan, the servo and sweep at every entry, the solve.

    Parameters
    ----------
    sc : ProbeServoScenario
        The probe task and its assumed calibration (the solve's start).
    settings : CalibrationSettings
    progress : optional
        Anything with ``update(1)``, once per plan entry.
    recorder : optional
        A sink with ``log_probe_step(record)`` that gets every iteration (as the servo's).
    warn : callable, optional
        Called with a one-line message when the plan is poorly conditioned.

    Returns
    -------
    dict
        JSON-ready: the plan and its entries, the solution with its uncertainties, and the errors
        against the simulator's truth (see the module docstring); ``error`` when too few poses converged.
    """
    st = settings
    seed, features = st.seed, st.features
    rng = np.random.default_rng(seed)
    loop = ProbeLoop(dataclasses.replace(sc, noise_seed=seed, render_seed=seed), features, robot=st.robot,
                     merge_model=False)
    probe = loop.world.probe
    size, center = (probe.width_px, probe.height_px), probe.center_px
    plan = make_plan(st.n_poses, [ln.direction for ln in loop.world.lines], size, center, seed,
                     tilt_deg=st.tilt_deg, spread=st.spread)
    cond_plan = _plan_condition(plan, sc, center, warn)

    def truth(wMn):  # the simulator's truth at the measured pose
        wMs_true = wMn * sc.nMs_true
        cr = [intersect_line_plane(ln, wMs_true) for ln in loop.world.lines]
        return (np.mean([pixel_from_metric(c.p_s[:2], center, probe.pixel_size_m) for c in cr], axis=0),
                float(abs(wMs_true.inverse().act(_crossing(loop.world.lines))[2]) * 1e3))

    poses, pixels, failed, entries = [], [], [], []
    rec = None
    for k, entry in enumerate(plan):
        row, failure, measured, rec = _calibrate_entry(loop, k, entry, sc, st, recorder, rec, truth)
        if measured is not None:
            wMn, px = measured
            if st.pose_noise[0] > 0 or st.pose_noise[1] > 0:
                wMn = wMn * pin.SE3(pin.exp3(np.radians(rng.normal(0, st.pose_noise[1], 3))),
                                    rng.normal(0, st.pose_noise[0] * 1e-3, 3))
            poses.append(wMn)
            pixels.append(px)
        if failure is not None:
            failed.append(failure)
        entries.append(row)
        if progress is not None:
            progress.update(1)
    out = {"scenario": sc.name, "features": features, "seed": seed, "poses_planned": len(plan),
           "poses_used": len(poses), "poses_failed": len(failed), "failed": failed,
           "plan_condition_number": cond_plan["condition_number"], "plan_poor": cond_plan["poor"],
           "plan_unobservable": cond_plan["unobservable"], "entries": entries,
           # the simulator's check of the measurements themselves: tracked crossing vs the true one
           "tracked_vs_true_px_max": max((float(np.hypot(*(np.subtract(e["pixel"], e["true_pixel"]))))
                                          for e in entries if e["converged"]), default=None)}
    if len(poses) < MIN_SOLVE_POSES:
        out["error"] = f"only {len(poses)} poses converged: the solve needs at least {MIN_SOLVE_POSES}"
        return out
    return _solve(out, poses, pixels, sc, size, center)


def _solve(out: dict, poses, pixels, sc, size, center) -> dict:
    """The off-line solve and its errors against the simulator's truth, added to ``out``."""
    sol = solve_calibration(poses, pixels, center, sc.nMs_assumed, sc.pixel_assumed_m)
    out.update({
        "nTs": np.asarray(sol.nMs.homogeneous).tolist(), "nts_m": sol.nMs.translation.tolist(),
        "nRs_rotation_vector_rad": pin.log3(sol.nMs.rotation).tolist(), "pixel_size_m": list(sol.pixel_size_m),
        "P_m": sol.P.tolist(),
        "sigma": {"translation_mm": (sol.sigma_translation_m * 1e3).tolist(),
                  "rotation_deg": np.degrees(sol.sigma_rotation_rad).tolist(),
                  "pixel_size_pct": (sol.sigma_pixel_size_m / np.asarray(sol.pixel_size_m) * 100).tolist(),
                  "P_mm": (sol.sigma_P_m * 1e3).tolist()},
        "residuals_mm": (np.linalg.norm(sol.residuals_m, axis=1) * 1e3).tolist(),
        "rms_residual_mm": sol.rms_residual_m * 1e3, "condition_number": sol.condition_number,
        "singular_values": sol.singular_values.tolist(), "unobservable": sol.unobservable,
        "solver_success": sol.success,
    })
    out.update(calibration_errors(sol, sc, poses, size, center))
    return out


def run_trials(sc: ProbeServoScenario, trials: int, settings: CalibrationSettings = CalibrationSettings(),
               progress=None, warn=None, client=None) -> dict:
    """Monte-Carlo over seeds ``settings.seed .. settings.seed + trials - 1`` (scatterers, noise,
    plan): mean and 95th percentile of each error, plus every trial's figures.  ``client``: a
    ``distributed.Client`` whose workers run the trials (:mod:`usvs.pipeline.sweep.engine`; default:
    one after another in this process, where ``warn`` is called)."""
    from usvs.pipeline.sweep.engine import run_many

    seed = settings.seed
    runs = run_many(run_calibration, [(sc, dataclasses.replace(settings, seed=seed + t), None, None,
                                       warn if client is None else None) for t in range(trials)], client, progress)
    keys = ("translation_error_mm", "rotation_error_deg", "scale_error_pct", "reconstruction_error_mm",
            "rms_residual_mm", "condition_number", "poses_used", "poses_failed")
    stats = {}
    for k in keys:
        v = np.array([r[k] for r in runs if k in r], dtype=np.float64)
        if v.size:
            stats[k] = {"mean": float(v.mean()), "p95": float(np.percentile(v, 95)), "max": float(v.max())}
    return {"scenario": sc.name, "trials": trials, "seed": seed, "stats": stats,
            "failed_trials": sum(1 for r in runs if "error" in r),
            "runs": [{k: r.get(k) for k in keys + ("seed",)} for r in runs]}
