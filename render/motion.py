"""Probe motions for rendered sequences: static, a scripted path of poses, periodic (beating heart).

A motion maps a frame index to the probe pose ``wMs`` (probe frame F_s -> world F_0).  Path
interpolation is geodesic on SE3 (``pin.log6`` / ``pin.exp6``).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from usvs.render.geometry import check_vector

__all__ = ["Motion", "MOTION_KINDS"]

MOTION_KINDS = ("static", "path", "periodic")


@dataclass(frozen=True)
class Motion:
    """How the probe moves over a sequence.

    - ``static``: always ``start``.
    - ``path``: through ``waypoints`` (the first leg from ``start``), ``frames_per_segment`` frames
      per leg, then held at the last waypoint.
    - ``periodic``: ``start`` displaced in its own frame by ``cardiac_amplitude_m * sin(2 pi f_c t)
      + respiration_amplitude_m * sin(2 pi f_r t)`` and rotated by ``cardiac_rotation_deg *
      sin(2 pi f_c t)`` (rotation vector, deg), t = frame / frame_rate_hz.

    Parameters
    ----------
    kind : str
        ``static``, ``path`` or ``periodic``.
    start : pinocchio.SE3
        The first probe pose ``wMs`` (F_s in the world F_0, m).
    frame_rate_hz : float, optional
        Frames per second (Hz).
    waypoints : tuple of pinocchio.SE3, optional
        The path's poses after ``start`` (F_0, m).
    frames_per_segment : int, optional
        Frames per leg of the path.
    cardiac_hz, respiration_hz : float, optional
        f_c and f_r (Hz).
    cardiac_amplitude_m, respiration_amplitude_m : (float, float, float), optional
        Displacement amplitudes in the probe frame (m).
    cardiac_rotation_deg : (float, float, float), optional
        Rotation-vector amplitude (deg).

    Raises
    ------
    ValueError
        An unknown kind, a rate <= 0, a path without waypoints, ``frames_per_segment < 1``, or an
        amplitude that is not 3 finite numbers.
    """

    kind: str
    start: pin.SE3
    frame_rate_hz: float = 20.0
    waypoints: tuple[pin.SE3, ...] = ()
    frames_per_segment: int = 30
    cardiac_hz: float = 1.2
    cardiac_amplitude_m: tuple[float, float, float] = (0.002, 0.003, 0.001)
    cardiac_rotation_deg: tuple[float, float, float] = (0.0, 0.0, 1.0)
    respiration_hz: float = 0.25
    respiration_amplitude_m: tuple[float, float, float] = (0.0, 0.004, 0.0)

    def __post_init__(self):
        if self.kind not in MOTION_KINDS:
            raise ValueError(f"motion.kind: must be one of {', '.join(MOTION_KINDS)}, got {self.kind!r}")
        if not self.frame_rate_hz > 0:
            raise ValueError(f"motion.frame_rate_hz: must be > 0, got {self.frame_rate_hz}")
        if self.kind == "path" and len(self.waypoints) < 1:
            raise ValueError("motion.waypoints: a path needs at least one waypoint after the start pose")
        if int(self.frames_per_segment) < 1:
            raise ValueError(f"motion.frames_per_segment: must be >= 1, got {self.frames_per_segment}")
        for name in ("cardiac_amplitude_m", "cardiac_rotation_deg", "respiration_amplitude_m"):
            object.__setattr__(self, name, tuple(check_vector(getattr(self, name), 3, f"motion.{name}")))

    def pose(self, frame_index: int) -> pin.SE3:
        """The probe pose at a frame (paths geodesic on SE3).

        Parameters
        ----------
        frame_index : int
            0-based.

        Returns
        -------
        pinocchio.SE3
            ``wMs`` (F_s in the world F_0, m).
        """
        k = int(frame_index)
        if self.kind == "static":
            return self.start.copy()
        if self.kind == "path":
            poses = (self.start,) + tuple(self.waypoints)
            seg, rem = divmod(k, int(self.frames_per_segment))
            if seg >= len(poses) - 1:
                return poses[-1].copy()
            a, b = poses[seg], poses[seg + 1]
            s = rem / float(self.frames_per_segment)
            return a * pin.exp6(s * pin.log6(a.inverse() * b))
        t = k / self.frame_rate_hz
        wc, wr = 2 * np.pi * self.cardiac_hz * t, 2 * np.pi * self.respiration_hz * t
        shift = np.asarray(self.cardiac_amplitude_m) * np.sin(wc) + np.asarray(self.respiration_amplitude_m) * np.sin(wr)
        rot = pin.exp3(np.deg2rad(np.asarray(self.cardiac_rotation_deg)) * np.sin(wc))
        return self.start * pin.SE3(rot, shift)

    def n_frames_hint(self) -> int:
        """A natural sequence length: the whole path, or two cardiac cycles, or 1 frame.

        Returns
        -------
        int
        """
        if self.kind == "path":
            return len(self.waypoints) * int(self.frames_per_segment) + 1
        if self.kind == "periodic":
            return int(np.ceil(2.0 * self.frame_rate_hz / self.cardiac_hz))
        return 1
