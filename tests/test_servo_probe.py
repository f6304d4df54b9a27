"""The probe-guidance loop (Krupa & Chaumette 2006, section 4) end to end."""
import json

import numpy as np
import pytest


def test_paper1_ideal_reproduces_section4():
    from usvs.pipeline.servo.probe import load_probe_scenario, run_probe_servo

    res, recs = run_probe_servo(load_probe_scenario("paper-1"), "ideal")
    assert res["converged"] and res["final_error_px"] <= 0.5
    assert res["theta_u_final_deg"] <= 0.1
    assert max(res["line_direction_error_deg"]["after_2"]) <= 1.0  # "after two iterations"
    # exponential convergence: the error shrinks by about exp(-lambda dt) per iteration once the
    # line directions are known (between iterations 20 and 100, before the secondary task)
    e20, e100 = recs[20].error_px, recs[100].error_px
    assert e100 / e20 == pytest.approx(np.exp(-0.8 * 0.04 * 80), rel=0.35)
    # the theta-u task waits for the visual task (5 px), then decreases without disturbing it
    k5 = res["iterations_to_5px"]
    assert recs[k5 - 5].theta_u_deg > 40 and recs[399].theta_u_deg < 0.5
    assert max(r.error_px for r in recs[k5 + 20:400]) < 5.0


def test_paper2_ideal_converges_with_directions_off():
    from usvs.pipeline.servo.probe import load_probe_scenario, run_probe_servo

    res, _ = run_probe_servo(load_probe_scenario("paper-2"), "ideal")
    assert res["converged"] and res["final_error_px"] <= 1.0
    assert max(res["line_direction_error_deg"]["after_10"]) > 1.0  # "not exactly the same as the real one"
    assert res["theta_u_true_final_deg"] > 5.0  # the true orientation differs by the calibration error


# paper-2: the assumed calibration ~10 % off puts the estimated lines' crossings several pixels
# off once the probe turns; the pair tracker (two-template fit near the join, predicted by the
# lines' motion only) must still bring the true crossings to the target
@pytest.mark.parametrize("scenario", ["paper-1", "paper-2"])
def test_closed_loop_on_rendered_and_tracked_images(scenario, tmp_path):
    from usvs.pipeline.cli import main
    import json
    import contextlib
    import io

    rrd = tmp_path / "run.rrd"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(["servo", "probe", "--scenario", scenario, "--rrd", str(rrd), "--json", "--no-progress"]) == 0
    res = json.loads(buf.getvalue())
    assert res["converged"] and res["final_error_px"] <= 1.5 and res["final_true_error_px"] <= 1.5
    assert res["id_switches"] == 0 and res["lost_frames"] == 0
    assert res["pair_fits"]["taken"] > 0.9 * res["pair_fits"]["tried"] > 0  # the join was tracked as a pair
    from rerun.chunk import RrdReader

    rows = {}
    for chunk in RrdReader(str(rrd)).store().stream().to_chunks():
        rows[str(chunk.entity_path)] = rows.get(str(chunk.entity_path), 0) + chunk.num_rows
    assert rows["/world/probe"] == 800 and rows["/image/tracks"] == 800 and rows["/image/bmode"] == 400
    assert rows["/image/detections"] == 800 and rows["/plots/track_state/P1"] == 800
    assert rows["/world/probe/plane/image"] == 16  # the frame on the image plane (full resolution), every 50th iteration


def test_servo_scenario_errors_name_the_field(tmp_path):
    from usvs.pipeline.servo.probe import load_probe_scenario

    bad = tmp_path / "bad.toml"
    bad.write_text('render = "strings"\n[task]\ngain = -1\n')
    with pytest.raises(ValueError, match="task.gain"):
        load_probe_scenario(str(bad))
    bad.write_text('[task]\ntarget_px = [[1, 2, 3]]\n')
    with pytest.raises(ValueError, match="task.target_px"):
        load_probe_scenario(str(bad))
    bad.write_text('[tsk]\n')
    with pytest.raises(ValueError, match="unknown field"):
        load_probe_scenario(str(bad))
    bad.write_text('[robot]\nintegration_hz = 0\n')
    with pytest.raises(ValueError, match=r"bad.toml: robot.integration_hz"):
        load_probe_scenario(str(bad))
    with pytest.raises(ValueError, match="not a file"):
        load_probe_scenario("paper-9")


def test_robot_is_drawn_in_the_recording(tmp_path):
    from rerun.chunk import RrdReader

    from usvs.pipeline.cli import main

    rrd = tmp_path / "ur5.rrd"
    assert main(["servo", "probe", "--robot", "ur5", "--features", "ideal", "--steps", "20", "--rrd", str(rrd),
                 "--no-progress"]) == 0
    rows = {}
    for chunk in RrdReader(str(rrd)).store().stream().to_chunks():
        rows[str(chunk.entity_path)] = rows.get(str(chunk.entity_path), 0) + chunk.num_rows
    assert rows["/world/robot"] == 20


def test_user_scenario_with_feature_noise(tmp_path):
    from usvs.pipeline.servo.probe import SCENARIO_DIR, load_probe_scenario, run_probe_servo

    text = (SCENARIO_DIR / "paper-1.toml").read_text()
    assert "feature_noise_px = 0.0" in text and "noise_seed = 0" in text
    text = text.replace("feature_noise_px = 0.0", "feature_noise_px = 0.3").replace("noise_seed = 0", "noise_seed = 4")
    user = tmp_path / "noisy.toml"
    user.write_text(text)
    sc = load_probe_scenario(str(user))
    assert sc.feature_noise_px == 0.3
    res, recs = run_probe_servo(sc, "ideal")
    assert res["final_error_px"] < 2.0 and res["theta_u_final_deg"] < 1.0  # still converges, to the noise level
    clean, _ = run_probe_servo(load_probe_scenario("paper-1"), "ideal")
    assert res["final_error_px"] > clean["final_error_px"]  # and the noise is really there


def test_plots_write_the_papers_figures(tmp_path, capsys):
    import cv2

    from usvs.pipeline.cli import main

    assert main(["servo", "probe", "--features", "ideal", "--steps", "120", "--plots", str(tmp_path), "--json",
                 "--no-progress"]) == 0
    import json

    res = json.loads(capsys.readouterr().out)
    names = sorted(p.rsplit("/", 1)[-1] for p in res["plots"])
    assert names == ["coordinates_theta_u.png", "index.png", "line_directions.png", "trajectories.png"]  # index: the sheet
    for n in names:
        img = cv2.imread(str(tmp_path / n))
        assert img is not None and img.shape[0] > 300 and img.std() > 5  # a figure, not a blank page


def test_seed_renders_another_speckle_realisation(capsys):
    """``--seed`` replaces the render scenario's scatterer and noise seed: another speckle, the same
    strings; the loops report the seed they rendered with."""
    import dataclasses

    from usvs.pipeline.cli import main
    from usvs.pipeline.servo.probe import ProbeLoop, load_probe_scenario

    sc = load_probe_scenario("paper-1")
    frames = {}
    for seed in (None, 3):
        loop = ProbeLoop(dataclasses.replace(sc, render_seed=seed))
        frames[seed] = loop.world.renderer.render(sc.start, 0).image.astype(np.int16)
        assert loop.world.scene.medium.seed == (0 if seed is None else 3)
    assert np.mean(np.abs(frames[None] - frames[3])) > 10.0  # the speckle differs everywhere
    assert main(["servo", "probe", "--steps", "3", "--seed", "3", "--json", "--no-progress"]) == 0
    assert json.loads(capsys.readouterr().out)["render_seed"] == 3
    assert main(["servo", "instrument", "--scenario", "heartbeat", "--steps", "3", "--seed", "5", "--json",
                 "--no-progress"]) == 0
    assert json.loads(capsys.readouterr().out)["render_seed"] == 5


def test_a_faint_echo_at_the_join_is_fitted_again_after_the_prediction_drifts():
    """paper-2 with render seed 8: near the join one string's echo is cancelled by the speckle
    under it (14-16 dB under the other); two fits drift with it and the next are refused, while the
    prediction walks off the echo. The jump a fit may make grows with the frames the pair went
    unmeasured (``PairTracker``), so the echo is taken back; with a fixed 4 px the pair was lost
    (32 px final error, 60 identity switches)."""
    import dataclasses

    from usvs.pipeline.servo.probe import load_probe_scenario, run_probe_servo

    sc = dataclasses.replace(load_probe_scenario("paper-2"), render_seed=8)
    res, _ = run_probe_servo(sc, "images")
    assert res["converged"] and res["final_true_error_px"] <= 1.5
    assert res["id_switches"] == 0 and res["lost_frames"] == 0
