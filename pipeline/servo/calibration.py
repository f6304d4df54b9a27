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

from usvs.pipeline.servo.probe import ProbeServo, ProbeServoScenario

__all__ = ["PlanEntry", "make_plan", "run_calibration", "calibration_errors"]


@dataclass(frozen=True)
class PlanEntry:
    rotation: np.ndarray  # ^0R_s* (3, 3)
    target_px: np.ndarray  # (2,) the crossing's target pixel (x, y)


def _base_rotation(line_dirs) -> np.ndarray:
    """A probe orientation whose plane normal is equally inclined to the phantom's lines and whose
    lateral axis points down (as the paper's start pose)."""
    z = -np.sum([d / np.linalg.norm(d) for d in line_dirs], axis=0)
    z = z / np.linalg.norm(z) + np.array([0.0, 0.0, -0.4])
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
    if n_poses < 4:
        raise ValueError(f"calibration plan: 11 unknowns need at least 4 poses, got {n_poses}")
    rng = np.random.default_rng(seed)
    base = _base_rotation(line_dirs)
    w, h = image_size_px
    out = []
    tries = 0
    while len(out) < n_poses:
        tries += 1
        if tries > 200 * n_poses:
            raise ValueError(f"calibration plan: cannot find {n_poses} orientations with |u_z| >= {min_uz}")
        if not out:
            R, t = base, np.asarray(center_px, dtype=np.float64)
        else:
            a = np.radians(np.r_[rng.uniform(-tilt_deg, tilt_deg, 2), rng.uniform(-1.5 * tilt_deg, 1.5 * tilt_deg)])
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
    gx, gy = np.meshgrid(np.linspace(0.1 * w, 0.9 * w, 5), np.linspace(0.1 * h, 0.9 * h, 5))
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


def crossing_rates_px(loop: ProbeServo, rotation: np.ndarray) -> np.ndarray | None:
    """How fast each string crossing moves in the image (n, 2) px per metre when the probe, with
    orientation ``rotation`` (``^0R_s``, as the controller knows it), translates along its normal:
    ``u_xy / u_z / S`` for each line's estimated direction ``u`` in that frame (eqs. 1-4, 33; the
    line's point at elevation z images z u_xy / u_z away).  None before the lines are estimated or
    for a line nearly parallel to the plane."""
    if any(r.n < 3 for r in loop.rls):
        return None
    out = []
    for r in loop.rls:
        u = rotation.T @ (loop.wMf.rotation @ r.direction_f())
        if abs(u[2]) < 0.1:
            return None
        out.append(u[:2] / u[2] / np.asarray(loop.sc.pixel_assumed_m))
    return np.array(out)


def apart_targets(loop: ProbeServo, rotation: np.ndarray, target_px, offset_m: float) -> np.ndarray | None:
    """Image targets (n, 2) px of the string crossings when the probe has orientation ``rotation``
    and its plane is ``offset_m`` along its normal from the crossing ``^0P*`` seen at ``target_px``:
    ``s_i* = s* + offset * rate_i`` (:func:`crossing_rates_px`)."""
    rates = crossing_rates_px(loop, rotation)
    return None if rates is None else np.asarray(target_px) + offset_m * rates


def _sweep(loop: ProbeServo, recorder, travel_m: float, frames: int, min_sep_px: float = 10.0):
    """Measure where the image plane passes through the string crossing by a sweep of the probe
    along its normal (as the controller knows it) by ``travel_m`` in ``frames`` frames, from a plane
    offset where the two crossings are seen apart, through the crossing, to where they are apart
    again on the other side.  The robot's displacement is a pure flange
    translation along a fixed direction, so each crossing's pixel is exactly linear in the sweep
    offset (a straight line cut by a translated plane, eqs. 1-4): the two fitted lines meet at
    the offset where the plane contains the crossing.  Only frames where both points are tracked
    apart (``confirmed``, >= ``min_sep_px``) enter, so a merged blob is never taken for the
    crossing.  Returns (pose ^0T_n at the meeting offset, its pixel, diagnostics, the last step's
    record) or (None, None, diagnostics with the reason, the last record)."""
    sc = loop.sc
    d_n = sc.nMs_assumed.rotation[:, 2]  # the plane normal in F_n, as the controller knows it
    wMn0 = loop.wMn.copy()
    schedule = [travel_m / frames] * frames
    rows = []
    for dv in schedule:
        pose_before = loop.wMn.copy()  # the frame of this step is measured at this pose
        lam = float((wMn0.inverse() * pose_before).translation @ d_n)
        v = np.zeros(6)
        v[2] = dv / sc.period_s  # probe-frame z velocity: this frame's step of the sweep
        rec = loop.step(commanded=v)
        if recorder is not None:
            recorder.log_servo_step(rec, sc, loop)
        if rec.stopped:
            return None, None, {"reason": f"sweep: {rec.stopped}"}, rec
        if all(st in ("confirmed", "ideal") for st in rec.states) and np.hypot(*(rec.s_px[0] - rec.s_px[1])) >= min_sep_px:
            rows.append((lam, rec.s_px.copy(), pose_before))
    lams = np.array([r[0] for r in rows])
    if len(rows) < 8:
        return None, None, {"reason": f"sweep: only {len(rows)} frames with both crossings apart"}, rec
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
    rms, (c1, c2) = best
    da, db = c1[0] - c2[0], c1[1] - c2[1]
    lam_star = float(-(da @ db) / (db @ db))
    p1, p2 = c1[0] + lam_star * c1[1], c2[0] + lam_star * c2[1]
    miss = float(np.hypot(*(p1 - p2)))
    diag = {"sweep_travel_mm": travel_m * 1e3, "sweep_frames_used": len(rows), "sweep_fit_rms_px": rms,
            "lines_miss_px": miss, "plane_offset_mm": lam_star * 1e3}
    if not (lams.min() < lam_star < lams.max()):
        return None, None, dict(diag, reason="sweep: the crossing is outside the swept range"), rec
    if rms > 1.0 or miss > 1.0:
        return None, None, dict(diag, reason=f"sweep: the crossings' lines do not meet (rms {rms:.2f} px, "
                                             f"miss {miss:.2f} px)"), rec
    # the pose at the meeting offset: the recorded poses interpolated there (a pure translation along
    # d_n without a robot; with an arm, what its joints achieved)
    poses = [r[2] for r in rows]
    j = int(np.searchsorted(lams, lam_star)) if np.all(np.diff(lams) > 0) else int(np.argmin(np.abs(lams - lam_star)))
    j = min(max(j, 1), len(rows) - 1)
    a, b = poses[j - 1], poses[j]
    w = (lam_star - lams[j - 1]) / (lams[j] - lams[j - 1]) if lams[j] != lams[j - 1] else 0.0
    wMn_star = a * pin.exp6(w * pin.log6(a.inverse() * b))
    return wMn_star, 0.5 * (p1 + p2), diag, rec


def run_calibration(sc: ProbeServoScenario, n_poses: int = 12, features: str = "images", seed: int = 0,
                    pose_noise=(0.0, 0.0), max_steps: int = 600, settle_steps: int = 5, converge_px: float = 1.0,
                    converge_deg: float = 0.3, sweep_sep_px: float = 60.0, tilt_deg: float = 20.0,
                    spread: float = 0.3, robot: str = "none", progress=None, recorder=None, warn=None) -> dict:
    """The whole calibration on one scenario; returns a JSON-ready dict (see the module docstring).

    ``recorder``: a ``usvs.pipeline.io.recording.Recorder`` that gets every iteration (as the servo's);
    ``warn``: called with a one-line message when the plan is poorly conditioned.  ``tilt_deg``,
    ``spread``: the plan's rotation range and target spread (:func:`make_plan`).  ``robot``: ``none``
    (the end-effector pose integrated exactly, the paper's simulator) or ``ur5`` (the arm driven in
    joint velocity; ``^0T_n`` read from its forward kinematics).
    ``pose_noise``: (mm, deg) Gaussian noise on each recorded ``^0T_n`` (the robot's or tracker's
    pose error).  ``features``: ``images`` (rendered and tracked) or ``ideal`` (exact crossings,
    plus the scenario's ``feature_noise_px``).
    """
    rng = np.random.default_rng(seed)
    loop = ProbeServo(dataclasses.replace(sc, noise_seed=seed, render_seed=seed), features, robot=robot, merge_model=False)
    probe = loop.probe
    size, center = (probe.width_px, probe.height_px), probe.center_px
    plan = make_plan(n_poses, [ln.direction for ln in loop.lines], size, center, seed, tilt_deg=tilt_deg, spread=spread)
    # the plan's conditioning at the assumed parameters, the crossing at its targets
    plan_poses = []
    for e in plan:
        ps = np.array([sc.pixel_assumed_m[0] * (e.target_px[0] - center[0]),
                       sc.pixel_assumed_m[1] * (e.target_px[1] - center[1]), 0.0])
        wMs = pin.SE3(e.rotation, -e.rotation @ ps)  # the crossing at the world origin, for the planning only
        plan_poses.append(wMs * sc.nMs_assumed.inverse())
    cond_plan = plan_conditioning(plan_poses, [e.target_px for e in plan], center, sc.nMs_assumed, sc.pixel_assumed_m)
    if cond_plan["poor"] and warn is not None:
        dead = f"; unobservable: {', '.join(cond_plan['unobservable'])}" if cond_plan["unobservable"] else ""
        warn(f"poor calibration plan: condition number {cond_plan['condition_number']:.3g} "
             f"(> {POOR_CONDITION:.0f}){dead}; spread the targets (--spread) or rotate more (--tilt-deg)")
    poses, pixels, failed, entries = [], [], [], []
    rec = None
    for k, entry in enumerate(plan):
        # 1. the probe to the entry's orientation with its plane `offset` from the crossing (the two
        #    crossings apart around the target: tracked as two blobs, never through a merge)
        settled, steps, reason, tu_hist = 0, 0, None, []
        targets = np.tile(entry.target_px, (len(loop.lines), 1))
        offset = None
        while steps < max_steps:
            if steps % 10 == 0:
                if offset is None and all(r.n >= 10 for r in loop.rls):
                    rates = crossing_rates_px(loop, entry.rotation)
                    if rates is not None:
                        r = rates[0] - rates[1]  # px of separation per m of offset
                        offset = float(np.clip(0.5 * sweep_sep_px / max(np.hypot(*r), 1e-9), 0.5e-3, 6e-3))
                        d_now = rec.s_px[0] - rec.s_px[1] if rec is not None else None
                        if d_now is not None and np.all(np.isfinite(d_now)) and r @ d_now < 0:
                            offset = -offset  # the side the crossings are on now: they never cross on the way
                if offset is not None:
                    t = apart_targets(loop, entry.rotation, entry.target_px, offset)
                    targets = t if t is not None else targets
                loop.sc = dataclasses.replace(sc, target_px=targets, references=((0, entry.rotation),),
                                              soft_start_steps=0 if k else sc.soft_start_steps)
            rec = loop.step()
            steps += 1
            if recorder is not None:
                recorder.log_servo_step(rec, loop.sc, loop)
            if rec.stopped:
                reason = rec.stopped
            err = float(np.max(np.abs(rec.s_px - loop.sc.target_px))) if np.all(np.isfinite(rec.s_px)) else np.inf
            tu_hist.append(rec.theta_u_deg)
            # theta-u goes to 0 when the estimated lines are exact; otherwise it stalls where the
            # primary task allows: settled when it no longer moves
            still = len(tu_hist) > 10 and abs(tu_hist[-1] - tu_hist[-11]) < 0.1
            ok = offset is not None and err <= converge_px and (rec.theta_u_deg <= converge_deg or still)
            settled = settled + 1 if ok and not rec.stopped else 0
            if settled >= settle_steps:
                break
        if settled < settle_steps:
            failed.append({"entry": k, "steps": steps, "reason": reason or f"not converged in {max_steps} steps"})
            entries.append({"entry": k, "converged": False, "steps": steps})
            if progress is not None:
                progress.update(1)
            continue
        # 2. the sweep through the crossing measures the pose and pixel where the plane contains it
        # where the crossings would meet, from their separation now and the estimated lines: the
        # sweep goes 2.4x as far (the estimated rate can be off by the calibration error)
        e_now = crossing_rates_px(loop, (loop.wMn * sc.nMs_assumed).rotation)
        if e_now is None:
            failed.append({"entry": k, "steps": steps, "reason": "a line is nearly parallel to the image plane"})
            entries.append({"entry": k, "converged": False, "steps": steps})
            if progress is not None:
                progress.update(1)
            continue
        d_now, rate = rec.s_px[0] - rec.s_px[1], e_now[0] - e_now[1]  # px, px per m along the normal
        lam_est = -float(d_now @ rate) / float(rate @ rate)
        travel = 2.4 * lam_est
        wMn, px, diag, rec = _sweep(loop, recorder, travel, max(40, int(abs(travel) / 0.15e-3)))
        diag["theta_u_deg"] = float(tu_hist[-1])
        if wMn is None:
            failed.append({"entry": k, "steps": steps, "reason": diag["reason"]})
            entries.append({"entry": k, "converged": False, "steps": steps, **diag})
            if progress is not None:
                progress.update(1)
            continue
        wMs_true = wMn * sc.nMs_true
        cr = [intersect_line_plane(ln, wMs_true) for ln in loop.lines]  # truth at the measured pose
        true_px = np.mean([pixel_from_metric(c.p_s[:2], center, probe.pixel_size_m) for c in cr], axis=0)
        if pose_noise[0] > 0 or pose_noise[1] > 0:
            wMn = wMn * pin.SE3(pin.exp3(np.radians(rng.normal(0, pose_noise[1], 3))), rng.normal(0, pose_noise[0] * 1e-3, 3))
        poses.append(wMn)
        pixels.append(px)
        entries.append({"entry": k, "converged": True, "steps": steps, "pixel": px.tolist(),
                        "true_pixel": true_px.tolist(), "target_px": entry.target_px.tolist(),
                        "plane_to_crossing_mm": float(abs(wMs_true.inverse().act(_crossing(loop.lines))[2]) * 1e3),
                        **diag})
        if progress is not None:
            progress.update(1)
    out = {"scenario": sc.name, "features": features, "seed": seed, "poses_planned": len(plan),
           "poses_used": len(poses), "poses_failed": len(failed), "failed": failed,
           "plan_condition_number": cond_plan["condition_number"], "plan_poor": cond_plan["poor"],
           "plan_unobservable": cond_plan["unobservable"], "entries": entries,
           # the simulator's check of the measurements themselves: tracked crossing vs the true one
           "tracked_vs_true_px_max": max((float(np.hypot(*(np.subtract(e["pixel"], e["true_pixel"]))))
                                          for e in entries if e["converged"]), default=None)}
    if len(poses) < 4:
        out["error"] = f"only {len(poses)} poses converged: the solve needs at least 4"
        return out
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


def run_trials(sc: ProbeServoScenario, trials: int, seed: int = 0, progress=None, **kw) -> dict:
    """Monte-Carlo over seeds ``seed .. seed + trials - 1`` (scatterers, noise, plan): mean and
    95th percentile of each error, plus every trial's figures."""
    runs = []
    for t in range(trials):
        runs.append(run_calibration(dataclasses.replace(sc), seed=seed + t, **kw))
        if progress is not None:
            progress.update(1)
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
