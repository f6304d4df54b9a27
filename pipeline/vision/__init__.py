"""Image in, points out: blob detection and Kalman tracking of echoes in B-mode frames.

- :mod:`~usvs.pipeline.vision.detect`: bright-blob detection (OpenCV), the speckle grain estimate;
- :mod:`~usvs.pipeline.vision.refine`: sub-pixel refinement of one blob (numba), metal tails;
- :mod:`~usvs.pipeline.vision.tracker`: one constant-velocity Kalman filter per point (filterpy),
  association, the track states; :mod:`~usvs.pipeline.vision.evidence`: the evidence over frames
  behind ``confirmed``;
- :mod:`~usvs.pipeline.vision.pairfit` / :mod:`~usvs.pipeline.vision.pair_tracker`: two overlapping
  echoes measured jointly.

It imports neither ``usvs.render`` nor ``usvs.control``: it works on any scanner's frames.
"""
