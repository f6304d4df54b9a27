"""Spatial calibration: the off-line solve on exactly known poses, plan conditioning, and the
servo-driven calibration end to end (ideal features)."""
import json

import numpy as np
import pinocchio as pin
import pytest

from usvs.control.calibration import image_point_in_world, plan_conditioning, solve_calibration
from usvs.pipeline.servo.calibration import CalibrationSettings, make_plan, run_calibration
from usvs.pipeline.cli import main
from usvs.pipeline.servo.probe import load_probe_scenario

CENTER = (360.0, 288.0)
NMS_TRUE = pin.SE3(pin.exp3(np.array([0.02, -0.03, 0.05])), np.array([0.05, 0.003, -0.002]))
S_TRUE = (0.0005, 0.00052)
P_TRUE = np.array([0.01, -0.02, 0.003])


def _synthetic_plan(n=12, seed=0, spread_px=150.0, rot_std=0.5):
    rng = np.random.default_rng(seed)
    poses, pxs = [], []
    for _ in range(n):
        R = pin.exp3(rng.normal(0, rot_std, 3))
        p = np.array(CENTER) + rng.uniform(-spread_px, spread_px, 2)
        ps = np.array([S_TRUE[0] * (p[0] - CENTER[0]), S_TRUE[1] * (p[1] - CENTER[1]), 0.0])
        wMs = pin.SE3(R, P_TRUE - R @ ps)  # the plane through P* with P* at pixel p
        poses.append(wMs * NMS_TRUE.inverse())
        pxs.append(p)
    return poses, np.array(pxs)


def _assumed():
    return pin.SE3(pin.exp3(np.radians([5.0, 5.0, 5.0])) @ NMS_TRUE.rotation, NMS_TRUE.translation + [-0.005, -0.005, 0.005]), (0.00045, 0.00047)


def test_solve_recovers_exact_parameters():
    poses, pxs = _synthetic_plan()
    nMs0, s0 = _assumed()
    sol = solve_calibration(poses, pxs, CENTER, nMs0, s0)
    assert np.max(np.abs(sol.nMs.translation - NMS_TRUE.translation)) < 1e-9  # m (1e-6 mm)
    assert np.linalg.norm(pin.log3(sol.nMs.rotation.T @ NMS_TRUE.rotation)) < 1e-6
    assert np.max(np.abs(np.array(sol.pixel_size_m) / S_TRUE - 1)) < 1e-6
    assert np.max(np.abs(sol.P - P_TRUE)) < 1e-9
    assert sol.rms_residual_m < 1e-9
    assert sol.condition_number < 100 and not sol.unobservable
    # the model itself: every recorded pixel maps back onto P*
    for w, p in zip(poses, pxs):
        assert np.allclose(image_point_in_world(w, NMS_TRUE, S_TRUE, p, CENTER)[0], P_TRUE, atol=1e-12)


def test_solve_with_noise_reports_consistent_uncertainty():
    poses, pxs = _synthetic_plan(n=30, seed=3)
    rng = np.random.default_rng(1)
    nMs0, s0 = _assumed()
    sol = solve_calibration(poses, pxs + rng.normal(0, 0.3, pxs.shape), CENTER, nMs0, s0)
    err_t = np.abs(sol.nMs.translation - NMS_TRUE.translation)
    assert np.all(err_t < 4 * sol.sigma_translation_m + 1e-6)
    assert 0.02e-3 < sol.rms_residual_m < 0.5e-3


def test_degenerate_plans_are_reported():
    poses, pxs = _synthetic_plan()
    at_center = plan_conditioning(poses, np.tile(CENTER, (len(poses), 1)), CENTER, NMS_TRUE, S_TRUE)
    assert at_center["poor"] and at_center["condition_number"] == float("inf")
    assert {"S_x", "S_y"} <= set(at_center["unobservable"])
    poses_small, pxs_small = _synthetic_plan(rot_std=0.002)  # ~0.1 deg of rotation: translation ill-posed
    small = plan_conditioning(poses_small, pxs_small, CENTER, NMS_TRUE, S_TRUE)
    assert small["poor"] and small["condition_number"] > 1e3
    good = plan_conditioning(poses, pxs, CENTER, NMS_TRUE, S_TRUE)
    assert not good["poor"] and good["condition_number"] < 100


def test_bad_input_is_named():
    poses, pxs = _synthetic_plan()
    nMs0, s0 = _assumed()
    pxs[3, 1] = np.nan
    with pytest.raises(ValueError, match="pose 3"):
        solve_calibration(poses, pxs, CENTER, nMs0, s0)
    with pytest.raises(ValueError, match="at least 4 poses"):
        solve_calibration(poses[:3], pxs[:3], CENTER, nMs0, s0)


def test_plan_keeps_strings_steep_and_spreads_targets():
    plan = make_plan(12, [np.array([1.0, 0, 0]), np.array([0, 1.0, 0])], (720, 576), CENTER, seed=2)
    assert len(plan) == 12 and np.allclose(plan[0].target_px, CENTER)
    for e in plan:
        assert abs(e.rotation[:, 2] @ [1, 0, 0]) >= 0.45 and abs(e.rotation[:, 2] @ [0, 1, 0]) >= 0.45
    t = np.array([e.target_px for e in plan])
    assert np.ptp(t[:, 0]) > 50 and np.ptp(t[:, 1]) > 40


def test_servo_calibration_ideal_recovers_the_truth():
    sc = load_probe_scenario("paper-2")
    out = run_calibration(sc, CalibrationSettings(n_poses=8, features="ideal", seed=0))
    assert out["poses_used"] == 8 and out["poses_failed"] == 0
    # exact crossings and exact robot poses: the sweep finds the crossing exactly, so does the solve
    assert out["translation_error_mm"] < 1e-6 and out["rotation_error_deg"] < 1e-6 and out["scale_error_pct"] < 1e-6
    assert out["tracked_vs_true_px_max"] < 1e-6
    assert out["condition_number"] < 1e3 and not out["plan_poor"]


def test_servo_calibration_on_rendered_and_tracked_images():
    """The issue's acceptance: from the paper-2 assumed parameters (~10 % off), images rendered and
    tracked in the loop: <= 0.5 mm, 0.5 deg, 0.5 %, reconstruction >= 5x better than assumed."""
    sc = load_probe_scenario("paper-2")
    out = run_calibration(sc, CalibrationSettings(n_poses=6, features="images", seed=0))
    assert out["poses_used"] == 6 and out["poses_failed"] == 0
    assert out["translation_error_mm"] <= 0.5 and out["rotation_error_deg"] <= 0.5 and out["scale_error_pct"] <= 0.5
    assert out["reconstruction_improvement"] >= 5
    assert out["tracked_vs_true_px_max"] < 0.5  # every measured crossing is the real one
    assert all(e["plane_to_crossing_mm"] < 0.1 for e in out["entries"])


def test_cli_calibrate_json(tmp_path, capsys):
    out = tmp_path / "calib.json"
    assert main(["calibrate", "--features", "ideal", "--poses", "5", "--json", "--no-progress", "--out", str(out)]) == 0
    res = json.loads(capsys.readouterr().out)
    for key in ("translation_error_mm", "rotation_error_deg", "scale_error_pct", "reconstruction_error_mm",
                "rms_residual_mm", "condition_number", "poses_used", "poses_failed"):
        assert key in res
    assert np.array(res["nTs"]).shape == (4, 4)
    assert json.loads(out.read_text())["poses_used"] == res["poses_used"]
    assert main(["calibrate", "--pose-noise", "x", "--no-progress", "--out", str(out)]) == 2
    assert "--pose-noise" in capsys.readouterr().err


def test_cli_calibrate_monte_carlo(tmp_path, capsys):
    out = tmp_path / "mc.json"
    assert main(["calibrate", "--features", "ideal", "--poses", "5", "--trials", "2", "--json", "--no-progress",
                 "--out", str(out)]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["trials"] == 2 and len(res["runs"]) == 2 and res["runs"][0]["seed"] != res["runs"][1]["seed"]
    st = res["stats"]["translation_error_mm"]
    assert st["mean"] <= st["p95"] <= st["max"]


def test_cli_calibrate_warns_on_a_poor_plan_and_records(tmp_path, capsys):
    rrd = tmp_path / "cal.rrd"
    assert main(["calibrate", "--features", "ideal", "--poses", "4", "--spread", "0", "--no-progress", "--json",
                 "--out", str(tmp_path / "c.json"), "--rrd", str(rrd)]) == 0
    cap = capsys.readouterr()
    res = json.loads(cap.out)
    assert res["plan_poor"] and {"S_x", "S_y"} <= set(res["plan_unobservable"])
    assert "usvs: warning: poor calibration plan" in cap.err
    from rerun.chunk import RrdReader

    rows = {}
    for chunk in RrdReader(str(rrd)).store().stream().to_chunks():
        rows[str(chunk.entity_path)] = rows.get(str(chunk.entity_path), 0) + chunk.num_rows
    assert rows.get("/world/probe", 0) > 100  # every iteration of the servo and the sweeps


def test_calibration_through_the_ur5():
    """The plan driven through the arm's joints (damped least squares): ^0T_n read from its forward
    kinematics at the sweep's meeting offset; exact crossings recover the calibration."""
    out = run_calibration(load_probe_scenario("paper-2"), CalibrationSettings(n_poses=6, features="ideal", robot="ur5"))
    assert out["poses_used"] == 6
    assert out["translation_error_mm"] < 1e-3 and out["rotation_error_deg"] < 1e-3 and out["scale_error_pct"] < 1e-3
