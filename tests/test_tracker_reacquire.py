"""Re-acquiring a point lost while the servo holds still, and a commanded motion's honest noise.

The probe loop on rendered images (paper-1, render seed 2) lost a crossing in its first frames: the
commanded motion, computed through line directions not estimated yet, predicted the crossing 5 px
from where it went (its gate 0.6 px wide), the loop moved three frames on the prediction and then,
held still, never took the echo back although it stood 12 px off, unrivalled."""
import dataclasses

import numpy as np
import pytest

from usvs.pipeline.vision.detect import Detection
from usvs.pipeline.vision.tracker import Tracker, TrackerConfig

ECHO_DB, GRAIN_DB = 18.5, 9.0  # paper-1's string echo and a bright speckle grain (dB)
ECHO_DENSITY, GRAIN_DENSITY = 1e-9, 1e-4  # maxima at least as bright around them (per px^2)


def _blob(x, y, contrast_db, density, var=0.05):
    return Detection(x, y, np.eye(2) * var, contrast_db, 30, False, True, density)


def _coasting_off_its_echo():
    """A seeded point confirmed on its echo for 4 frames, then commanded to stay while its echo
    jumps 6 px a frame down (the prediction is wrong): after 2 frames it coasts 12 px above it."""
    tr = Tracker(TrackerConfig(n_points=1), seeds=[(100.0, 100.0)])
    for _ in range(4):
        assert tr.update([_blob(100.0, 100.0, ECHO_DB, ECHO_DENSITY)], np.zeros((1, 2)))[0].state == "confirmed"
    echo = np.array([100.0, 100.0])
    for _ in range(2):
        echo = echo + (0.0, 6.0)
        est = tr.update([_blob(*echo, ECHO_DB, ECHO_DENSITY)], np.full((1, 2), 0.1))[0]
    assert est.state == "coasting" and np.hypot(est.x - echo[0], est.y - echo[1]) > 10.0
    return tr, echo


def test_a_point_lost_while_the_probe_holds_still_takes_its_echo_back():
    """Held still, the point searches its whole window: the echo (unrivalled, its own contrast) is
    taken at once 12 px off the estimate, not the grain (9 dB: likelier clutter) beside the
    estimate, and the point is confirmed on it; without ``still`` it is never taken back."""
    for still in (True, False):
        tr, echo = _coasting_off_its_echo()
        grain_at = (tr.tracks[0].kf.x[0] + 1.5, tr.tracks[0].kf.x[1] + 1.0)
        states = []
        for _ in range(6):
            est = tr.update([_blob(*echo, ECHO_DB, ECHO_DENSITY), _blob(*grain_at, GRAIN_DB, GRAIN_DENSITY)],
                            np.zeros((1, 2)), still=still)[0]
            states.append(est.state)
        on_echo = np.hypot(est.x - echo[0], est.y - echo[1]) < 0.5
        if still:
            assert states == ["confirmed"] * 6 and on_echo, states
        else:
            assert not on_echo and "confirmed" not in states, states


def test_held_still_two_echo_like_blobs_are_no_reacquisition():
    """Two unrivalled blobs of the echo's contrast in the window: ambiguous, the point keeps
    coasting (never a guess) until one of them goes."""
    tr, echo = _coasting_off_its_echo()
    twin = (echo[0] + 8.0, echo[1] - 6.0)
    for _ in range(3):
        est = tr.update([_blob(*echo, ECHO_DB, ECHO_DENSITY), _blob(*twin, ECHO_DB, ECHO_DENSITY)],
                        np.zeros((1, 2)), still=True)[0]
        assert est.state == "coasting"
    est = tr.update([_blob(*echo, ECHO_DB, ECHO_DENSITY)], np.zeros((1, 2)), still=True)[0]
    assert est.state == "confirmed" and np.hypot(est.x - echo[0], est.y - echo[1]) < 0.5


def test_held_still_without_one_echo_in_the_window_the_ordinary_gate_applies():
    """A point unseen for one frame, held still, its echo back where predicted and a twin as bright
    8 px off (outside its gate): no single candidate in the window, so the ordinary gate's rules
    apply and the point takes its echo, as it would moving."""
    tr = Tracker(TrackerConfig(n_points=1), seeds=[(100.0, 100.0)])
    for _ in range(3):
        tr.update([_blob(100.0, 100.0, ECHO_DB, ECHO_DENSITY)], np.zeros((1, 2)))
    assert tr.update([], np.zeros((1, 2)), still=True)[0].state == "coasting"
    est = tr.update([_blob(100.0, 100.0, ECHO_DB, ECHO_DENSITY), _blob(108.0, 100.0, ECHO_DB, ECHO_DENSITY)],
                    np.zeros((1, 2)), still=True)[0]
    assert est.state == "confirmed" and abs(est.x - 100.0) < 0.1


def test_a_motion_the_caller_cannot_predict_widens_the_gate():
    """``motion_sigma_px`` adds to the commanded motion's noise: an echo 5 px off the commanded
    motion is taken with 3 px of it, and not without (the gate of a sharp track is 1 px)."""
    for extra, taken in ((None, False), (np.array([3.0]), True)):
        tr = Tracker(TrackerConfig(n_points=1), seeds=[(100.0, 100.0)])
        tr.update([_blob(100.0, 100.0, ECHO_DB, ECHO_DENSITY)], np.zeros((1, 2)))
        est = tr.update([_blob(100.0, 105.0, ECHO_DB, ECHO_DENSITY)], np.full((1, 2), 0.3), motion_sigma_px=extra)[0]
        assert (est.state == "confirmed") == taken and (abs(est.y - 105.0) < 0.5) == taken


def test_paper1_seed2_keeps_its_crossings_through_the_first_frames():
    """paper-1 on images, render seed 2, the first 6 frames (where main lost crossing 1 at frame
    2, the loop holding from frame 5): both crossings confirmed every frame within 1.5 px of their
    echoes, the loop never held."""
    from usvs.pipeline.servo.probe import ProbeLoop, load_probe_scenario

    loop = ProbeLoop(dataclasses.replace(load_probe_scenario("paper-1"), render_seed=2), "images")
    for _ in range(6):
        r = loop.step()
        assert r.states == ["confirmed", "confirmed"] and r.stopped is None, (r.k, r.states, r.stopped)
        assert np.max(np.hypot(*(r.s_px - r.true_px).T)) < 1.5


def test_on_rendered_images_a_crossing_lost_while_held_is_taken_back(monkeypatch):
    """The same run with the commanded motion's noise as on main (no unpredicted part): crossing 1
    coasts at frame 2, 4 px off its echo; the loop holds (its line is not estimated yet), and held
    still the crossing is re-acquired on its echo the next frame and the loop moves again."""
    from usvs.pipeline.servo import probe_sensing
    from usvs.pipeline.servo.probe import ProbeLoop, load_probe_scenario

    monkeypatch.setattr(probe_sensing, "UNESTIMATED_SLOPE", 0.0)
    loop = ProbeLoop(dataclasses.replace(load_probe_scenario("paper-1"), render_seed=2), "images")
    recs = [loop.step() for _ in range(6)]
    assert recs[2].states[0] == "coasting" and "not estimated yet" in recs[2].stopped
    assert np.hypot(*(recs[2].s_px[0] - recs[2].true_px[0])) > 3.0
    for r in recs[3:]:
        assert r.states == ["confirmed", "confirmed"] and r.stopped is None, (r.k, r.states, r.stopped)
        assert np.max(np.hypot(*(r.s_px - r.true_px).T)) < 1.0


def test_the_probe_loop_holds_on_a_point_coasting_on_a_line_not_estimated_yet():
    """A coasting point is servoed on for ``COAST_FRAMES`` frames only once its line is estimated
    (``MODEL_AFTER`` points); before, its prediction is a guess and the loop holds, and a
    ``tentative`` frame does not restart the coasting allowance."""
    from usvs.pipeline.servo.loop import Measurement, hold_reason
    from usvs.pipeline.servo.probe import ProbeServo, load_probe_scenario
    from usvs.render import load_scenario

    sc = load_probe_scenario("paper-1")
    servo = ProbeServo(sc, load_scenario(sc.render).probe, n_lines=2)
    s = np.array([[613.2, 175.2], [540.5, 543.4]])
    assert servo.step(Measurement(0, s, ("confirmed", "confirmed"))).stopped is None
    rec = servo.step(Measurement(1, s, ("coasting", "confirmed")))
    assert "not estimated yet" in rec.stopped and not np.any(rec.v)
    coasting = [0]
    reasons = [hold_reason([st], coasting) for st in ["coasting", "coasting", "tentative", "coasting", "confirmed"]]
    assert reasons[:2] == [None, None] and "tentative" in reasons[2]
    assert reasons[3] == "point 1 is coasting for 4 frames: tracking lost, holding still"
    assert reasons[4] is None and coasting == [0]


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["paper-1", "paper-2"])
@pytest.mark.parametrize("seed", range(1, 9))
def test_the_probe_loops_on_images_converge_over_render_seeds(scenario, seed):
    """paper-1 and paper-2 on images, render seeds 1-8 (main: paper-1 seed 2 lost crossing 1 for
    784 frames with 5 identity switches; seeds 1 and 4 lost one for 17 and 37 frames): converged on
    the true crossings, no frame lost, no identity switch."""
    from usvs.pipeline.servo.probe import load_probe_scenario, run_probe_servo

    res, _ = run_probe_servo(dataclasses.replace(load_probe_scenario(scenario), render_seed=seed), "images",
                             keep_records=False)
    assert res["converged"] and res["final_true_error_px"] <= 1.5, res
    assert res["lost_frames"] == 0 and res["id_switches"] == 0, res
