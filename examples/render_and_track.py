"""Render a B-mode frame of the crossed-string phantom and track its two crossings over a sweep.

    python examples/render_and_track.py [FRAMES]
"""
import sys

import numpy as np
import pinocchio as pin

import usvs

frames = int(sys.argv[1]) if len(sys.argv) > 1 else 20
setup = usvs.load_scene("strings")  # probe, phantom, start pose ^0T_s
renderer = usvs.Renderer(setup.probe, setup.scene)
first = renderer.render(setup.start, 0)
seeds = np.array([[t.echo_x_px, t.echo_y_px] for t in first.truth])  # a user's click on each crossing (px)
tracker = usvs.Tracker(usvs.TrackerConfig(n_points=2), seeds=seeds)
grain = usvs.estimate_grain_px(first.image)  # speckle grain (px): sizes the detector's matched filter
config = usvs.DetectorConfig()
errors = []
for k in range(frames):
    # the probe slides 0.1 mm a frame along its image x axis (F_s)
    wMs = setup.start * pin.SE3(np.eye(3), np.array([1e-4 * k, 0.0, 0.0]))
    frame = renderer.render(wMs, k)
    detections = usvs.detect_blobs(frame.image, config, grain, tracker.search_regions())
    for est, truth in zip(tracker.update(detections), frame.truth):
        errors.append(np.hypot(est.x - truth.echo_x_px, est.y - truth.echo_y_px))
print(f"{frames} frames, 2 crossings: tracking error median {np.median(errors):.2f} px, "
      f"max {np.max(errors):.2f} px")
