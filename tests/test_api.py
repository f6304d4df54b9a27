"""The public API: every name of ``usvs`` loads, is documented in numpydoc form, and its docstring
example runs and prints what it says."""
import dataclasses
import doctest
import inspect
import re

import numpy as np
import pytest

import usvs

#: records and settings are documented by their attributes, not by an example
RECORDS = {"Measurement", "Prediction", "StepRecord", "InstrumentStep", "DetectorConfig", "TrackerConfig", "Probe"}


@pytest.mark.parametrize("name", sorted(usvs._API))
def test_every_api_name_is_documented(name):
    obj = getattr(usvs, name)
    doc = inspect.getdoc(obj) or ""
    assert len(doc.splitlines()) > 3, f"usvs.{name} has no docstring to speak of"
    if name in RECORDS:
        assert "Attributes" in doc or "Parameters" in doc, f"usvs.{name}: no Attributes/Parameters section"
        return
    assert "Parameters" in doc or not inspect.signature(obj).parameters, f"usvs.{name}: no Parameters section"
    assert "Example" in doc, f"usvs.{name}: no Example section"
    if inspect.isfunction(obj):
        assert "Returns" in doc, f"usvs.{name}: no Returns section"


@pytest.mark.parametrize("name", sorted(set(usvs._API) - RECORDS))
def test_api_examples_run(name):
    obj = getattr(usvs, name)
    tests = doctest.DocTestFinder(recurse=False).find(obj, f"usvs.{name}", globs={})
    assert tests and tests[0].examples, f"usvs.{name}: its example has no >>> lines"
    runner = doctest.DocTestRunner(optionflags=doctest.NORMALIZE_WHITESPACE | doctest.ELLIPSIS)
    for t in tests:
        runner.run(t)
    assert runner.failures == 0, f"usvs.{name}: its docstring example fails (run pytest -rA for doctest's report)"


def test_unknown_name_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no attribute 'nope'"):
        usvs.nope  # noqa: B018


def test_dir_lists_the_api():
    assert set(usvs._API) <= set(dir(usvs))


def test_layers_are_attributes():
    assert usvs.render.Renderer is usvs.Renderer and usvs.control.LineRLS is usvs.LineRLS


def _probe_servo():
    sc = usvs.load_probe_scenario("paper-1")
    setup = usvs.load_scene(sc.render)
    truth = usvs.Renderer(setup.probe, setup.scene).render(sc.start, 0).truth
    return usvs.ProbeServo(sc, setup.probe, n_lines=2), np.array([[t.x_px, t.y_px] for t in truth])


def test_a_labs_tracker_drives_the_probe_servo(tmp_path):
    """Points from anywhere, states from the documented vocabulary: the servo moves, the Rerun sink
    reads the record (no true pose: the estimated one is drawn)."""
    from usvs.pipeline.io.recording import Recorder

    servo, s_px = _probe_servo()
    with Recorder(tmp_path / "lab.rrd", deterministic=True) as rec_sink:
        for k in range(3):
            record = servo.step(usvs.Measurement(k, s_px, ("confirmed", "confirmed")))
            rec_sink.log_probe_step(record)
    assert record.stopped is None and np.linalg.norm(record.v) > 0 and record.wMs is None
    assert np.isnan(record.theta_u_true_deg) and (tmp_path / "lab.rrd").stat().st_size > 0


@pytest.mark.parametrize("change, message", [
    ({"states": ("tracked", "confirmed")}, "unknown point state"),
    ({"states": ("confirmed",)}, "1 states for 2 points"),
    ({"k": 5}, "measurement of frame 5 given at iteration 0"),
    ({"s_px": np.zeros((3, 2))}, "s_px must be (2, 2)"),
])
def test_a_bad_measurement_is_one_clear_error(change, message):
    servo, s_px = _probe_servo()
    m = dataclasses.replace(usvs.Measurement(0, s_px, ("confirmed", "confirmed")), **change)
    with pytest.raises(ValueError, match=re.escape(message)):
        servo.step(m)
    assert servo.k == 0  # nothing moved


def test_instrument_holds_for_a_frame_or_for_good():
    """A sensor's hold stops the instrument this frame only; a persistent one (a jaw left the plane)
    from then on."""
    for persistent, held_after in ((False, False), (True, True)):
        servo = usvs.InstrumentServo(usvs.load_instrument_scenario("rotate180"))
        M, _ = usvs.instrument_crossings(servo.instrument_pose()[1])
        first = servo.step(usvs.Measurement(0, None, (), "dropped frame", points_m=M, hold_persistent=persistent))
        assert first.stopped == "dropped frame" and not np.any(first.u)
        M, _ = usvs.instrument_crossings(servo.instrument_pose()[1])
        after = servo.step(usvs.Measurement(1, None, (), points_m=M))
        assert (after.stopped is not None) == held_after and bool(np.any(after.u)) != held_after


def test_the_package_docstring_example_runs():
    tests = doctest.DocTestFinder(recurse=False).find(usvs, "usvs", globs={})
    runner = doctest.DocTestRunner(optionflags=doctest.NORMALIZE_WHITESPACE)
    for t in tests:
        runner.run(t)
    assert runner.tries > 0 and runner.failures == 0
