"""The instrument through a trocar (Vitrani et al. 2007): model, Jacobians, P1, control law, and the
paper's scenarios reproduced in closed loop with the UR5 (ideal features)."""
import json

import numpy as np
import pinocchio as pin
import pytest

from usvs.control.instrument import (FEATURE_SETS, InstrumentPose, control_law, crossings, feature_error, features,
                                fulcrum_error, gain_adaptation, jacobian, jacobian_simplified, p1_grid, p1_property,
                                rotation_R, rotation_zxy, trocar_twist, zxy_angles)
from usvs.pipeline.cli import main
from usvs.pipeline.servo.instrument import load_instrument_scenario, run_instrument_servo

T = np.array([0.0, 0.0, 0.04])
PHI = np.radians(15.0)


def _fd(pose, fs, h=1e-6):
    J = np.zeros((4, 4))
    for k in range(4):
        e = np.zeros(4)
        e[k] = 1.0
        a = features(crossings(pose.moved(e, h))[0], fs)
        b = features(crossings(pose.moved(-e, h))[0], fs)
        J[:, k] = feature_error(a, b, fs) / (2 * h)
    return J


def _random_poses(n=150, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        R = rotation_zxy(rng.uniform(-np.pi, np.pi), np.radians(rng.uniform(110, 250)), np.radians(rng.uniform(-40, 40)))
        pose = InstrumentPose(T, R, rng.uniform(0.02, 0.035), PHI)
        try:
            M, _ = crossings(pose)
        except ValueError:
            continue
        if np.hypot(*(M[1, :2] - M[0, :2])) > 1e-3:
            out.append(pose)
    return out


@pytest.mark.parametrize("fs", FEATURE_SETS)
def test_image_jacobian_matches_finite_differences(fs):
    worst = 0.0
    for pose in _random_poses():
        Ja, Jn = jacobian(pose, fs), _fd(pose, fs)
        worst = max(worst, float(np.abs(Ja - Jn).max() / np.abs(Jn).max()))
        # J_si = R_i(theta) J_i with J_i block triangular (the appendix's structure)
        theta = features(crossings(pose)[0], "s2")[3]
        Ji = rotation_R(fs, theta).T @ Ja
        assert np.abs(Ji[2:, :2]).max() < 1e-9 * np.abs(Ji).max()
    assert worst < 1e-6


@pytest.mark.parametrize("fs", FEATURE_SETS)
def test_simplified_jacobians_are_exact_at_perpendicular(fs):
    """Eqs. 7 and 8: at (alpha, beta) = (pi, 0), R_i J_i(pi,0) from phi, delta and d alone is the
    exact Jacobian, for any theta and depth."""
    for theta, d in ((0.0, 0.03), (0.7, 0.025), (-2.0, 0.035)):
        pose = InstrumentPose(T, rotation_zxy(theta, np.pi, 0.0), d, PHI)
        M, _ = crossings(pose)
        delta = np.hypot(*(M[1, :2] - M[0, :2]))
        J_hat = rotation_R(fs, theta) @ jacobian_simplified(fs, delta, d, PHI)
        assert np.allclose(J_hat, jacobian(pose, fs), atol=1e-12)
    p = InstrumentPose(T, rotation_zxy(0.0, np.radians(110), np.radians(20)), 0.03, PHI)
    M, _ = crossings(p)
    J_hat = rotation_R(fs, features(M, "s2")[3]) @ jacobian_simplified(fs, np.hypot(*(M[1, :2] - M[0, :2])), 0.03, PHI)
    assert np.abs(J_hat - jacobian(p, fs)).max() > 1e-3  # and only an approximation elsewhere


def test_p1_holds_over_the_grid_the_paper_claims():
    res = p1_grid(np.arange(110, 251, 10), np.arange(-40, 41, 10), [0.02, 0.03, 0.04], 0.04, PHI)
    for fs in FEATURE_SETS:
        assert res[fs]["configurations"] > 700
        assert res[fs]["holds"] == res[fs]["configurations"], res[fs]["fails"][:5]
    # and the property is a real test: a wrong estimate (the sign of J_2,22 flipped) breaks it
    pose = _random_poses(1)[0]
    M, _ = crossings(pose)
    J = jacobian(pose, "s2")
    bad = rotation_R("s2", features(M, "s2")[3]) @ jacobian_simplified("s2", np.hypot(*(M[1, :2] - M[0, :2])), pose.d, PHI)
    bad[:, 1] *= -1
    assert not np.all(np.linalg.eigvals(J @ np.linalg.inv(bad)).real > 0)
    assert p1_property(pose, "s2")["holds"]


def test_control_law_decreases_the_error_and_refuses_merged_blobs():
    pose = InstrumentPose(T, rotation_zxy(0.2, np.radians(170), np.radians(5)), 0.03, PHI)
    target = features(crossings(InstrumentPose(T, rotation_zxy(0.0, np.pi, 0.0), 0.03, PHI))[0], "s2")
    for _ in range(700):  # 14 time constants of lambda = 2 /s at 10 ms
        M, _ = crossings(pose)
        s = features(M, "s2")
        e = feature_error(s, target, "s2")
        u = control_law("s2", e, s[3], s[1], pose.d, PHI, 2.0)
        pose = pose.moved(u, 0.01)
    assert np.abs(feature_error(features(crossings(pose)[0], "s2"), target, "s2")).max() < 1e-4
    with pytest.raises(ValueError, match="singular"):
        control_law("s1", np.ones(4), 0.0, 0.0, 0.03, PHI, 1.0)


def test_gain_adaptation_blend():
    u = np.array([1.0, 2.0, 3.0, 4.0])
    assert np.allclose(gain_adaptation(u, 0.0002, 5e-3, PHI, 1.0, 5e-4, 1.5e-3)[0], u)  # |eps| < eps0: eq. 9
    u2, rho = gain_adaptation(u, 0.002, 5e-3, PHI, 1.0, 5e-4, 1.5e-3)  # beyond eps_max: eq. 13 only
    assert rho == 0.0 and u2[0] == u2[2] == u2[3] == 0.0
    assert u2[1] * 0.002 / (-2 * np.tan(PHI)) < 0  # d_dot J_22 eps < 0: delta error shrinks (eq. 14)
    _, rho = gain_adaptation(u, 0.001, 5e-3, PHI, 1.0, 5e-4, 1.5e-3)
    assert rho == pytest.approx(0.5)
    with pytest.raises(ValueError):
        gain_adaptation(u, 0.0, 5e-3, PHI, 1.0, 2e-3, 1e-3)


def test_fulcrum_error_and_trocar_twist():
    R = rotation_zxy(0.3, np.radians(160), np.radians(10))
    apex = T + 0.03 * R[:, 2] + R @ np.array([0.001, -0.002, 0.0])  # the shaft 2.2 mm off T
    e = fulcrum_error(T, apex, R)
    assert np.allclose(e, [-0.001, 0.002])
    tw = trocar_twist([0.1, 0.2, 0.3, 0.4], [0.5, 0.6])
    assert np.allclose(tw.angular, [0.3, 0.1, 0.4]) and np.allclose(tw.linear, [0.5, 0.6, 0.2])


def test_zxy_angles_round_trip_and_jaw_parallel_is_named():
    for a in ((0.3, np.radians(110), np.radians(20)), (-2.0, np.radians(200), np.radians(-25))):
        assert np.allclose(zxy_angles(rotation_zxy(*a)), a)
    flat = InstrumentPose(T, rotation_zxy(0.0, np.pi / 2, 0.0) @ pin.exp3(np.array([0.0, PHI, 0.0])), 0.03, PHI)
    with pytest.raises(ValueError, match="parallel to the image plane"):
        crossings(flat)


def test_rotate180_s1_merges_and_stops_s2_turns_about_mbar():
    sc = load_instrument_scenario("rotate180")
    s1, _ = run_instrument_servo(sc, "s1")
    assert s1["points_merged"] and not s1["converged"] and "merged" in s1["stopped_reason"]
    s2, recs = run_instrument_servo(sc, "s2")
    assert s2["converged"] and not s2["points_merged"]
    d = np.array([r.delta for r in recs])
    mid = np.array([0.5 * (r.M[0, :2] + r.M[1, :2]) for r in recs])
    assert np.ptp(d) < 1e-5 and np.abs(mid - mid[0]).max() < 1e-5  # delta and Mbar constant (Fig. 4b)
    M0, M1 = recs[0].M, recs[-1].M
    assert np.allclose(M0[0, :2], M1[1, :2], atol=1e-6) and np.allclose(M0[1, :2], M1[0, :2], atol=1e-6)


def test_large_displacement_needs_gain_adaptation():
    sc = load_instrument_scenario("large-displacement")
    off, _ = run_instrument_servo(sc, "s2", False)
    on, _ = run_instrument_servo(sc, "s2", True)
    assert off["points_merged"] and off["min_delta_mm"] < 0.02 * off["delta_start_mm"]  # delta collapses (Fig. 5a)
    assert on["converged"] and not on["points_merged"] and on["min_delta_mm"] > 2.5  # bounded away from 0 (Fig. 5b)


def test_fulcrum_open_loop_drifts_closed_loop_holds():
    """Sec. IV-A, Fig. 7: with the robot's first-order joint integration (Fig. 6), u_T = 0 lets the
    shaft drift off T, further every cycle and past the 0.25 mm that eq. 19 then keeps it within."""
    sc = load_instrument_scenario("fulcrum")
    assert sc.robot_integration_hz == 25.0
    op, r_open = run_instrument_servo(sc, fulcrum="open", steps=3000)
    cl, _ = run_instrument_servo(sc, fulcrum="closed", steps=3000)
    fe = np.array([r.fulcrum_error_m for r in r_open])
    per_cycle = fe[: 3000 // 300 * 300].reshape(-1, 300).max(axis=1)
    assert np.all(np.diff(per_cycle) > 0) and per_cycle[-1] > 5 * per_cycle[0]  # grows with the cycles (Fig. 7b)
    assert op["fulcrum_error_max_mm"] > 0.25 and op["robot_integration_hz"] == 25.0
    assert cl["fulcrum_error_max_mm"] <= 0.25 and cl["fulcrum_error_max_mm"] < 0.1 * op["fulcrum_error_max_mm"]


def test_cli_servo_instrument_and_analyse(tmp_path, capsys):
    rrd = tmp_path / "i.rrd"
    assert main(["servo", "instrument", "--scenario", "rotate180", "--steps", "120", "--json", "--no-progress",
                 "--rrd", str(rrd), "--plots", str(tmp_path / "figs")]) == 0
    res = json.loads(capsys.readouterr().out)
    for key in ("converged", "final_error", "min_delta_mm", "points_merged", "fulcrum_error_max_mm", "loop_hz",
                "lost_frames", "id_switches", "stopped_reason"):
        assert key in res
    assert len(res["plots"]) == 3 and res["plots"][-1].endswith("index.png") and all((tmp_path / "figs" / p.split("/")[-1]).stat().st_size > 10000 for p in res["plots"])
    from rerun.chunk import RrdReader

    rows = {}
    for chunk in RrdReader(str(rrd)).store().stream().to_chunks():
        rows[str(chunk.entity_path)] = rows.get(str(chunk.entity_path), 0) + chunk.num_rows
    assert rows["/world/instrument"] == 120 and rows["/image/crossings"] == 120
    assert any(p.startswith("/world/robot/ur5/visual_geometries/") for p in rows)  # the UR5 from its URDF
    assert rows["/world/robot/transforms"] >= 6 * 120  # its joints, every iteration
    assert main(["analyse", "p1", "--alpha-deg", "160:200:20", "--beta-deg=-10:10:10", "--json",
                 "--plot", str(tmp_path / "p1.png")]) == 0
    p1 = json.loads(capsys.readouterr().out)
    assert p1["s2"]["holds"] == p1["s2"]["configurations"] > 0 and (tmp_path / "p1.png").stat().st_size > 5000
    assert main(["servo", "instrument", "--scenario", "nope", "--no-progress"]) == 2
    assert "not a file and not one of" in capsys.readouterr().err


def test_heartbeat_on_rendered_and_tracked_images():
    """The in vivo case simulated: the probe and trocar move with the heart, the jaws are rendered in
    tissue with a blood pool and tracked; the loop stays in a band around the clicked target, with
    the same band as on exact crossings (the heart motion, not the imaging, sets it), no identity
    switch and no lost frame."""
    sc = load_instrument_scenario("heartbeat")
    img, recs = run_instrument_servo(sc, source="images", steps=400)
    ideal, _ = run_instrument_servo(sc, source="ideal", steps=400)
    assert img["id_switches"] == 0 and img["lost_frames"] == 0 and img["stopped_reason"] is None
    assert img["converged"] and img["band"]["mm"] <= 2.5
    assert abs(img["band"]["mm"] - ideal["band"]["mm"]) < 0.5
    err = np.array([np.hypot(*(r.s_px - r.true_px).T).max() for r in recs])
    assert np.percentile(err, 95) < 4.0  # tracked echoes follow the true ones (px)
    assert img["min_delta_mm"] > 4.0


def test_a_transient_tracking_loss_holds_still_only_while_it_lasts():
    """heartbeat on images with an acoustic shadow over jaw 1 for 15 frames (``[faults]``): the
    tracker loses that jaw, the loop holds still while it is lost, only inside the shadow, goes on
    once the jaw is tracked again and ends in the band of the default realisation."""
    import dataclasses

    from usvs.pipeline.servo.faults import parse_faults

    at, frames = 100, 15
    sc = load_instrument_scenario("heartbeat")
    sc = dataclasses.replace(sc, faults=parse_faults(f"shadow_at={at},shadow_frames={frames},shadow_point=1"))
    res, recs = run_instrument_servo(sc, source="images")
    held = [r.k for r in recs if r.stopped]
    assert res["lost_frames"] > 0 and res["stopped_steps"] == res["lost_frames"] == len(held)
    assert all(at <= k < at + frames for k in held), held
    assert res["converged"] and res["band"]["mm"] <= 2.5 and res["id_switches"] == 0


def test_cli_bench_servo_prints_rates_and_ratios(capsys):
    assert main(["bench", "servo", "--steps", "15", "--json", "--no-progress"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["target_hz"] == 100.0
    for key in ("probe_paper1_loop_hz", "probe_paper2_loop_hz", "instrument_heartbeat_loop_hz",
                "instrument_heartbeat_controller_hz"):
        assert res[key] > 0
    # the controller alone (no simulated rendering) is faster than the whole loop
    assert res["instrument_heartbeat_controller_hz"] > res["instrument_heartbeat_loop_hz"]
    assert res["ratios_to_target"]["instrument_loop"] == pytest.approx(res["instrument_heartbeat_loop_hz"] / 100.0)


def test_rotate180_s2_on_images_keeps_both_jaws():
    """On rendered frames the jaws pass one above the other along the beam during the half turn:
    jaw 2's echo sits under jaw 1's comet tail, and the detector cuts the tail at the valley before
    jaw 2's echo (it used to take jaw 1's echo for it and lose jaw 2)."""
    sc = load_instrument_scenario("rotate180")
    res, recs = run_instrument_servo(sc, "s2", source="images")
    assert res["lost_frames"] == 0 and res["id_switches"] == 0 and res["converged"]
    assert res["final_error"]["mm"] < 0.1 and res["final_error"]["rad"] < 0.02


def test_on_images_the_band_criterion_allows_the_trackers_own_jitter(tmp_path):
    """rotate180 on the render seed 3's speckle: the loop holds the tracked error within the
    tracker's jitter (the 0.05 mm of exact crossings cannot be met by a measured error that
    jitters by more), so converged is judged on ``converge + jitter``; the true echoes settle at
    the tracker's steady bias off the target.  Mid-turn (200 steps) the same criterion says no."""
    import dataclasses

    sc = dataclasses.replace(load_instrument_scenario("rotate180"), render_seed=3)
    res, recs = run_instrument_servo(sc, "s2", source="images")
    tr, band, allowed = res["tracking"], res["band"], res["band_allowed"]
    assert allowed["mm"] == pytest.approx(sc.converge_m * 1e3 + tr["jitter_mm"])
    assert allowed["rad"] == pytest.approx(sc.converge_rad + tr["jitter_rad"])
    assert res["converged"] and band["mm"] <= allowed["mm"] and band["rad"] <= allowed["rad"]
    # (the jaws' jitter on this seed fell from 0.02-0.2 mm to < 0.001 mm with issue 21's metal fix)
    assert tr["jitter_mm"] < 0.2 and tr["over_steps"] == band["over_last_steps"]
    # the measured error is the jitter; the true echoes stay at the bias (within the jitter)
    assert abs(res["band_true"]["mm"] - tr["bias_mm"]) < tr["jitter_mm"]
    # the true echoes in F_P (eq. 6 on their pixels), plotted dotted beside the tracked points
    probe = sc.render_scenario().probe
    from usvs.control.features import pixel_from_metric

    px = pixel_from_metric(recs[-1].M_true[:, :2], probe.center_px, probe.pixel_size_m)
    assert np.allclose(px, recs[-1].true_px, atol=1e-9) and np.all(recs[-1].M_true[:, 2] == 0.0)
    from usvs.pipeline.io.plots import write_instrument_plots

    assert all(p.stat().st_size > 10000 for p in write_instrument_plots(tmp_path, recs, res))
    mid, _ = run_instrument_servo(sc, "s2", source="images", steps=200)
    assert not mid["converged"] and mid["band"]["rad"] > 2 * mid["band_allowed"]["rad"]


def test_a_loop_that_never_sees_both_jaws_reports_it_in_strict_json(capsys):
    """large-displacement starts 70 deg off the normal: on images a jaw does not cross the plane,
    so the tracker has nothing to seed and the loop holds still; the summary says why, and
    ``--json`` stays strict JSON (null, not Infinity, for what was never measured)."""
    args = ["servo", "instrument", "--scenario", "large-displacement", "--source", "images", "--steps", "3",
            "--no-progress"]
    assert main(args) == 0
    line = capsys.readouterr().out
    assert "NOT converged" in line and "final error not measured" in line and "delta never measured" in line
    assert "held still: a jaw is not in the first image" in line
    assert main(args + ["--json"]) == 0

    def refuse(name):
        raise AssertionError(f"not strict JSON: {name}")

    res = json.loads(capsys.readouterr().out, parse_constant=refuse)
    assert res["final_error"]["mm"] is None and res["band"]["mm"] is None and res["tracking"] is None
    assert not res["converged"] and res["lost_frames"] == 3


def test_instrument_scenario_errors_name_the_file_and_field(tmp_path):
    from usvs.pipeline.servo.instrument import INSTRUMENT_SCENARIO_DIR

    good = (INSTRUMENT_SCENARIO_DIR / "fulcrum.toml").read_text()
    bad = tmp_path / "bad.toml"
    for old, new, what in (("integration_hz = 25.0", 'integration_hz = "fast"', "robot.integration_hz"),
                           ("integration_hz = 25.0", "integration_hz = 0.0", "robot.integration_hz"),
                           ("gain = 2.0 ", "gain = -2.0 ", "task.gain"),
                           ("\n[robot]\n", "\n[robot]\nspeed = 1\n", "robot.speed: unknown field")):
        assert old in good
        bad.write_text(good.replace(old, new, 1))
        with pytest.raises(ValueError, match=f"bad.toml: {what}"):
            load_instrument_scenario(str(bad))
    bad.write_text(good)
    assert load_instrument_scenario(str(bad)).robot_integration_hz == 25.0
