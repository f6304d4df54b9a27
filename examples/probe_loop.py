"""The probe-guidance loop of Krupa & Chaumette 2006 written out: render -> track -> servo -> robot.

A lab replaces the two simulated lines (the renderer at the true pose) by its scanner's frame and
its robot's pose; the servo's input is one ``usvs.Measurement`` per image.

    python examples/probe_loop.py [STEPS]
"""
import dataclasses
import sys

import numpy as np

import usvs

steps = int(sys.argv[1]) if len(sys.argv) > 1 else 400
sc = usvs.load_probe_scenario("paper-1")  # start pose, calibration, targets, gain, period
setup = usvs.load_scene(sc.render)
probe = dataclasses.replace(setup.probe, pixel_size_m=sc.pixel_true_m)  # the world's true pixel size
renderer = usvs.Renderer(probe, setup.scene)
servo = usvs.ProbeServo(sc, probe, n_lines=2, soft_start=True)  # the gain ramps up: lines settle first
# two targets apart (px), so that the echoes stay apart (the paper joins them: usvs.ProbeLoop
# tracks the pair through the join)
servo.set_task(target_px=[[330.0, 288.0], [390.0, 288.0]])
first = renderer.render(sc.start, 0)
tracker = usvs.Tracker(usvs.TrackerConfig(n_points=2), seeds=[[t.echo_x_px, t.echo_y_px] for t in first.truth])
grain, config = usvs.estimate_grain_px(first.image), usvs.DetectorConfig()
held = 0  # iterations the servo held still (a point lost), with the reason in record.stopped
for k in range(steps):
    frame = renderer.render(servo.wMn * sc.nMs_true, k)  # the simulator: the image at the true pose
    # the image motion the last command should cause, and where the estimated lines cut the plane
    prediction = servo.prediction()
    detections = usvs.detect_blobs(frame.image, config, grain, tracker.search_regions())
    tracks = tracker.update(detections, prediction.motion_px, prediction.model.crossings_px())
    m = usvs.Measurement(k, np.array([[t.x, t.y] for t in tracks]), tuple(t.state for t in tracks),
                         prediction=prediction)
    record = servo.step(m)  # features -> law (eqs. 19-24) -> end-effector motion (eq. 21)
    held += record.stopped is not None
print(f"after {steps} iterations: feature error {record.error_px:.2f} px, theta-u {record.theta_u_deg:.2f} deg, "
      f"screw |v| {np.linalg.norm(record.v[:3]) * 1e3:.3f} mm/s, held still {held} times")
