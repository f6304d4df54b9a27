"""Automatic spatial calibration (Krupa & Chaumette 2006, section 1): the probe-guidance task at
many orientations and image targets, then the off-line solve (``control.calibration``).

1. A plan: orientations ``^0R_s*(k)`` (the theta-u secondary task's references, eqs. 22-24) and
   image targets ``s*(k)`` (both string crossings on one pixel, i.e. the image plane through the
   crossing ``^0P*``), spread over the image so that ``S_x, S_y`` are observable, and rotated enough
   that the translation is; every orientation keeps both strings crossing the plane steeply
   (``|u_z| >= min_uz``), so that their echoes stay compact (an oblique string smears along the image,
   eq. 1-4 integrated over the elevation beam).  Its conditioning is reported before anything runs.
2. For each entry, the loop of ``pipeline.servo_probe`` runs (starting where the last entry ended)
   until the crossing sits on the target (``converge_px``, ``converge_deg`` held for ``settle_steps``),
   then records ``^0T_n`` and the tracked crossing averaged over ``still_frames`` frames; an entry
   that does not converge within ``max_steps`` is skipped and reported.
3. The solve, the errors against the simulator's truth, and the reconstruction error of held-out
   image points (a grid over the image at every recorded pose) with the estimated versus the
   assumed parameters.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from control import theta_u
from control.calibration import image_point_in_world, plan_conditioning, solve_calibration

from .servo_probe import ProbeServo, ProbeServoScenario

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
              spin_deg: float = 30.0, spread: float = 0.3, min_uz: float = 0.45) -> list[PlanEntry]:
    """``n_poses`` plan entries: orientations tilted up to ``tilt_deg`` about the image axes and
    spun up to ``spin_deg`` about the normal from a base orientation, keeping ``|u_z| >= min_uz``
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
            a = np.radians(np.r_[rng.uniform(-tilt_deg, tilt_deg, 2), rng.uniform(-spin_deg, spin_deg)])
            R = base @ pin.exp3(a)
            t = np.asarray(center_px) + rng.uniform(-0.5, 0.5, 2) * spread * np.array([w, h])
        uz = [abs(R[:, 2] @ (d / np.linalg.norm(d))) for d in line_dirs]
        if min(uz) >= min_uz:
            out.append(PlanEntry(R, np.asarray(t, dtype=np.float64)))
    return out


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


def run_calibration(sc: ProbeServoScenario, n_poses: int = 12, features: str = "images", seed: int = 0,
                    pose_noise=(0.0, 0.0), max_steps: int = 600, settle_steps: int = 5, still_frames: int = 5,
                    converge_px: float = 0.5, converge_deg: float = 0.3, progress=None, recorder=None) -> dict:
    """The whole calibration on one scenario; returns a JSON-ready dict (see the module docstring).

    ``recorder``: a ``pipeline.recording.Recorder`` that gets every iteration (as the servo's).
    ``pose_noise``: (mm, deg) Gaussian noise on each recorded ``^0T_n`` (the robot's or tracker's
    pose error).  ``features``: ``images`` (rendered and tracked) or ``ideal`` (exact crossings,
    plus the scenario's ``feature_noise_px``).
    """
    rng = np.random.default_rng(seed)
    loop = ProbeServo(dataclasses.replace(sc, noise_seed=seed), features)
    probe = loop.probe
    size, center = (probe.width_px, probe.height_px), probe.center_px
    plan = make_plan(n_poses, [ln.direction for ln in loop.lines], size, center, seed)
    # the plan's conditioning at the assumed parameters, the crossing at its targets
    plan_poses = []
    for e in plan:
        ps = np.array([sc.pixel_assumed_m[0] * (e.target_px[0] - center[0]),
                       sc.pixel_assumed_m[1] * (e.target_px[1] - center[1]), 0.0])
        wMs = pin.SE3(e.rotation, -e.rotation @ ps)  # the crossing at the world origin, for the planning only
        plan_poses.append(wMs * sc.nMs_assumed.inverse())
    cond_plan = plan_conditioning(plan_poses, [e.target_px for e in plan], center, sc.nMs_assumed, sc.pixel_assumed_m)
    poses, pixels, failed, entries = [], [], [], []
    for k, entry in enumerate(plan):
        loop.sc = dataclasses.replace(sc, target_px=np.tile(entry.target_px, (len(loop.lines), 1)),
                                      references=((0, entry.rotation),), soft_start_steps=0 if k else sc.soft_start_steps)
        settled, steps, reason = 0, 0, None
        while steps < max_steps:
            rec = loop.step()
            steps += 1
            if recorder is not None:
                recorder.log_servo_step(rec, loop.sc, loop)
            if rec.stopped:
                reason = rec.stopped
            err = float(np.max(np.abs(rec.s_px - loop.sc.target_px))) if np.all(np.isfinite(rec.s_px)) else np.inf
            settled = settled + 1 if (err <= converge_px and rec.theta_u_deg <= converge_deg and not rec.stopped) else 0
            if settled >= settle_steps:
                break
        if settled < settle_steps:
            failed.append({"entry": k, "steps": steps, "reason": reason or f"not converged in {max_steps} steps"})
            entries.append({"entry": k, "converged": False, "steps": steps})
            if progress is not None:
                progress.update(1)
            continue
        seen, wMn = [], None
        for _ in range(still_frames):
            wMn = loop.wMn.copy()
            rec = loop.step()
            if recorder is not None:
                recorder.log_servo_step(rec, loop.sc, loop)
            seen.append(rec.s_px.mean(axis=0))
        px = np.mean(seen, axis=0)
        true_px = rec.true_px.mean(axis=0)
        if pose_noise[0] > 0 or pose_noise[1] > 0:
            wMn = wMn * pin.SE3(pin.exp3(np.radians(rng.normal(0, pose_noise[1], 3))), rng.normal(0, pose_noise[0] * 1e-3, 3))
        poses.append(wMn)
        pixels.append(px)
        entries.append({"entry": k, "converged": True, "steps": steps, "pixel": px.tolist(),
                        "true_pixel": true_px.tolist(), "target_px": entry.target_px.tolist(),
                        "theta_u_true_deg": float(np.degrees(np.linalg.norm(theta_u(entry.rotation.T @ rec.wMs.rotation))))})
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
