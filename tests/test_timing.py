"""Time in the loop (usvs.pipeline.servo.timing): the [timing] table, the timed loop against the lock
step, latency as measured, the prediction, the command rate, and the latency bench's classes."""
import dataclasses

import numpy as np
import pytest

from usvs.pipeline.bench.latency import classify_errors, delay_bound_gain
from usvs.pipeline.servo.instrument import instrument_runner, load_instrument_scenario
from usvs.pipeline.servo.probe import load_probe_scenario, probe_runner, run_probe_servo
from usvs.pipeline.servo.timing import TimingTable
from usvs.render.schema import validate

STEPS = 60


def _probe(timing=None, steps=STEPS, **changes):
    sc = dataclasses.replace(load_probe_scenario("paper-1"), **changes)
    if timing is not None:
        sc = dataclasses.replace(sc, timing=timing)
    loop, runner = probe_runner(sc, "ideal", timed=True)
    recs, _ = runner.run(steps)
    return recs, runner


def test_timed_loop_at_lock_step_is_the_lock_step_loop():
    _, lock = probe_runner(load_probe_scenario("paper-1"), "ideal")
    ref, _ = lock.run(STEPS)
    recs, runner = _probe()
    assert len(recs) == STEPS and len(runner.ticks) == STEPS
    for a, b in zip(ref, recs):
        np.testing.assert_allclose(b.s_px, a.s_px, atol=1e-9)
        np.testing.assert_allclose(b.v, a.v, atol=1e-12)


def test_latency_is_measured_and_the_prediction_beats_the_pure_delay():
    tau, gain = 0.4, 6.4  # lambda tau = 2.56 > pi / 2: the pure delay oscillates; the prediction converges
    recs_none, run_none = _probe(TimingTable(latency_s=tau, predict="none"), 150, gain=gain)
    recs_model, run_model = _probe(TimingTable(latency_s=tau, predict="model"), 150, gain=gain)
    dt = run_none.dt  # each image arrived tau after its acquisition, at the next command period
    assert all(tau - 1e-9 <= a <= tau + dt + 1e-9 for a in run_none.ages + run_model.ages)
    assert recs_model[-1].error_px < 1.5 < recs_none[-1].error_px


def test_jitter_is_seeded_and_bounded_and_the_command_rate_is_kept():
    t = TimingTable(latency_s=0.05, jitter_s=0.03, seed=4, command_rate_hz=125, between_images="interpolate")
    _, a = _probe(t, 20)
    _, b = _probe(t, 20)
    assert a.ages == b.ages and min(a.ages) >= 0.05 - 1e-9 and max(a.ages) <= 0.08 + 1.0 / 125 + 1e-9
    assert len(set(np.round(a.ages, 6))) > 3
    dts = np.diff([tk.t_s for tk in a.ticks])
    assert np.allclose(dts, 1.0 / 125)
    sent = np.array([tk.sent for tk in a.ticks])
    assert len({tuple(np.round(s, 12)) for s in sent[40:60]}) > 5  # interpolated between images, not held


def test_instrument_under_latency_converges_with_its_prediction():
    sc = dataclasses.replace(load_instrument_scenario("rotate180"), timing=TimingTable(latency_s=0.1, image_rate_hz=30))
    _, runner = instrument_runner(sc)
    recs, _ = runner.run(120)
    assert abs(recs[-1].error[3]) < 0.01 and all(0.1 - 1e-9 <= a <= 0.1 + runner.dt + 1e-9 for a in runner.ages)


def test_timing_table_errors_name_the_field():
    for bad, field in (({"latency_s": -1}, "timing: latency_s = -1"), ({"rate": 3}, "timing: rate"),
                       ({"jitter_s": float("nan")}, "timing: jitter_s = nan"),
                       ({"between_images": "x"}, "timing: between_images = 'x'"),
                       ({"command_rate_hz": True}, "timing: command_rate_hz = True")):  # strict: not 1.0
        with pytest.raises(ValueError, match=field):
            validate(TimingTable, bad, "timing")
    assert TimingTable().lock_step(0.04) and not TimingTable(latency_s=0.01).lock_step(0.04)


def test_latency_bench_classes_and_bound():
    assert classify_errors([10, 5, 1, 0.1] * 3 + [0.1] * 20, 1.0, False) == "converged"
    assert classify_errors([10, 20, 40, 80], 1.0, False) == "diverged"
    assert classify_errors(list(np.linspace(10, 5, 40)), 1.0, False) == "slow"
    assert classify_errors([10] + [5, -5] * 20, 1.0, False) == "oscillating"
    assert classify_errors([10, 1, 0.1], 1.0, True) == "diverged"
    assert np.isclose(delay_bound_gain(0.1) * 0.1, np.pi / 2)


def test_probe_under_latency_waits_for_its_lines_then_converges():
    """paper-1 at 0.2 s latency and the paper's gain: the first images (all from the start pose) leave
    the RLS lines at their initial guess; the law is held until an image taken after the probe moved
    arrives (without this a line leaves the image), then the loop converges with the prediction."""
    from usvs.pipeline.servo.probe import WAITING_FOR_LINES

    tau = 0.2
    sc = load_probe_scenario("paper-1")
    recs, runner = _probe(TimingTable(latency_s=tau, predict="model"), 300)
    waiting = [r for r in recs if r.stopped == WAITING_FOR_LINES]
    assert waiting and max(r.t_s for r in waiting) <= tau + 2 * sc.period_s + 1e-9  # held for one latency only
    assert not any(r.stopped for r in recs if r.stopped != WAITING_FOR_LINES)
    assert recs[-1].error_px < 1.5 and recs[-1].theta_u_deg < 0.5 and sc.gain == 0.8
    summary, _ = run_probe_servo(dataclasses.replace(sc, timing=TimingTable(latency_s=tau)), "ideal", steps=300)
    assert summary["converged"] and summary["lost_frames"] == 0 and summary["stopped_steps"] == len(waiting)


def test_the_trackers_prediction_under_latency_is_made_at_each_images_acquisition_pose():
    """paper-1 at 0.1 s latency, 30 images/s: an image arrives 3 images after it was acquired, and
    the probe has moved on since.  The tracker is predicted at the image's own pose: the model's
    crossings are the image's true crossings, and the image motion it is given is the one between
    this and the last tracked image's acquisition poses (not the last command's over one period)."""
    from usvs.pipeline.servo.probe_sensing import MODEL_AFTER

    recs, runner = _probe(TimingTable(latency_s=0.1, image_rate_hz=30.0), 40)
    assert min(runner.ages) >= 0.1 - 1e-9
    model_off, motion_off, moved, pair_off = [], [], [], []
    for prev, r in zip(recs, recs[1:]):
        model = r.prediction.model
        if model.ready:
            model_off.append(np.max(np.hypot(*(model.crossings_px() - r.true_px).T)))
        if model.ready and prev.prediction.model.ready:  # the pair tracker's motion: the model at the two poses
            pair_motion = model.crossings_px() - model.crossings_px(prev.prediction.model.wMs_hat)
            pair_off.append(np.max(np.hypot(*(pair_motion - (r.true_px - prev.true_px)).T)))
        if r.k > MODEL_AFTER:
            true_motion = r.true_px - prev.true_px
            motion_off.append(np.max(np.hypot(*(r.prediction.motion_px - true_motion).T)))
            moved.append(np.max(np.hypot(*true_motion.T)))
    assert len(model_off) > 20 and min(moved) > 3.0  # the probe moves > 3 px an image: > 9 px within the latency
    assert max(model_off) < 0.05  # the crossings at the pose "now" are 10-23 px off
    assert max(motion_off) < 0.02  # the last command's L v dt is 0.3-0.6 px off
    assert max(pair_off) < 0.02  # between the two poses "now": 0.3-0.6 px off


@pytest.mark.slow
def test_the_probe_on_images_under_latency_tracks_without_coasting():
    """paper-1 on images at 0.1 s latency, 30 images/s: predicted at the pose "now", the tracker's
    gates were centred 10-23 px from the points and 72 point-frames of the first 60 coasted (25
    frames lost over the run); predicted at each image's acquisition pose none does."""
    sc = dataclasses.replace(load_probe_scenario("paper-1"), timing=TimingTable(latency_s=0.1, image_rate_hz=30.0))
    summary, recs = run_probe_servo(sc, "images", steps=90)
    assert sum(r.states.count("coasting") for r in recs) == 0
    assert summary["lost_frames"] == 0 and summary["id_switches"] == 0
    assert max(np.max(np.hypot(*(r.s_px - r.true_px).T)) for r in recs) < 2.0

def test_the_gate_takes_no_reference_from_a_coasting_point():
    """A tracked point coasts away from its echo (the tracker's prediction drifting, 4 px a frame)
    and is then found again on it: the gate must not call that a jump from the coasted position and
    hold the loop for good (render seed 1 of paper-1 at 0.1 s latency stayed held at 245 px); a
    point measured at the reference is still judged (the faults bench's jump and swap cases)."""
    sc = load_probe_scenario("paper-1")
    loop, runner = probe_runner(sc, "ideal", timed=True)
    measure = loop.sensor.measure

    def drifting(k, truth_px, prediction=None):
        m = measure(k, truth_px, prediction)
        if 20 <= k < 28:
            s = m.s_px.copy()
            s[0] += 4.0 * (k - 19)
            return dataclasses.replace(m, s_px=s, states=("coasting", "ideal"))
        return m

    loop.sensor.measure = drifting
    recs, _ = runner.run(80)
    assert any(r.stopped and "coasting" in r.stopped for r in recs)  # the servo held on the coast
    assert not [r for _, r in runner.holds if "jumped" in r]
    assert recs[-1].k == 79 and recs[-1].stopped is None and recs[-1].error_px < 0.5 * recs[19].error_px
