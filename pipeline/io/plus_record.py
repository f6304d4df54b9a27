"""Rendered and servoed runs as PLUS tracked recordings (``usvs render --out rec.igs.mha``,
``usvs servo probe|instrument --record rec.igs.mha``).

Per frame the file holds the image, ``Timestamp`` (s since the start), ``ProbeToTracker`` (the pose
that carries the image: the probe ``^0T_s`` of a rendered run, the robot flange ``^0T_n`` of a probe
servo, the probe ``^0T_P`` of an instrument servo; mm, the robot base / world frame as "Tracker"),
the constant true calibration ``ImageToProbe`` (pixel (column, row) -> probe frame, mm: PLUS's
convention, the pixel size in its columns), and for the instrument loop ``InstrumentToTracker``
(``^0T_I``, mm).  In usvs's terms ``ImageToProbe = ^nT_s S`` with ``S`` the image-to-plane map of
Krupa & Chaumette 2006 eq. 6: ``(x_p, y_p) -> (S_x (x_p - x_c), S_y (y_p - y_c), 0)``.
"""
from __future__ import annotations

import numpy as np
import pinocchio as pin

from usvs.control.calibration import image_to_probe_from_nts
from usvs.pipeline.io.plus_write import PlusSequenceWriter

__all__ = ["pose_mm", "image_to_probe_mm", "PlusRecordSink", "RenderedRunWriter", "Tee", "MM_PER_M"]

MM_PER_M = 1e3


def pose_mm(pose) -> np.ndarray:
    """A rigid pose as a 4x4 in mm (PLUS's unit).

    Parameters
    ----------
    pose : pinocchio.SE3 or array_like, shape (4, 4)
        (m).

    Returns
    -------
    ndarray, shape (4, 4)
        The translation in mm.
    """
    m = np.array(pose.homogeneous if hasattr(pose, "homogeneous") else pose, dtype=np.float64)
    m[:3, 3] *= MM_PER_M
    return m


def image_to_probe_mm(nMs, pixel_size_m, center_px) -> np.ndarray:
    """PLUS's ``ImageToProbe``: pixel (column, row, 0, 1) -> probe frame F_n (mm), as fCal writes it
    (:func:`usvs.control.calibration.image_to_probe_from_nts`).

    Parameters
    ----------
    nMs : pinocchio.SE3, array_like (4, 4) or None
        ``^nT_s``, the image frame F_s in the probe frame (m); None: they coincide.
    pixel_size_m : (float, float)
        ``(S_x, S_y)`` (m/px).
    center_px : (float, float)
        ``(x_c, y_c)``, the pixel of F_s's origin (px).

    Returns
    -------
    ndarray, shape (4, 4)
        (mm; mm/px in its first two columns).
    """
    if nMs is None:
        nMs = pin.SE3.Identity()
    elif not isinstance(nMs, pin.SE3):
        nMs = pin.SE3(np.asarray(nMs, dtype=np.float64))
    return image_to_probe_from_nts(nMs, pixel_size_m, center_px)


class _PlusRun:
    """A PLUS sequence being written frame by frame; ``close`` finishes it (or, when no frame came,
    leaves nothing behind)."""

    def __init__(self, path, pixel_size_m):
        self.writer = PlusSequenceWriter(path, tuple(v * MM_PER_M for v in pixel_size_m))
        self.count = 0

    def close(self):
        if self.count:
            self.writer.close()
        else:
            self.writer.abort()


class RenderedRunWriter(_PlusRun):
    """``usvs render --out rec.igs.mha``: each rendered frame with its probe pose ``^0T_s`` as
    ``ProbeToTracker`` (mm), ``ImageToProbe`` (probe frame = image frame F_s), and the frame's time
    ``index / frame_rate_hz`` (s).

    Parameters
    ----------
    path : str or pathlib.Path
        The sequence file.
    probe : usvs.render.Probe
        Its pixel size and centre.
    frame_rate_hz : float
        (Hz).
    """

    def __init__(self, path, probe, frame_rate_hz: float):
        super().__init__(path, probe.pixel_size_m)
        self.calib = image_to_probe_mm(None, probe.pixel_size_m, probe.center_px)
        self.rate = float(frame_rate_hz)

    def add(self, frame):
        """Append a rendered frame.

        Parameters
        ----------
        frame : usvs.render.Frame
            Its image, ``wMs`` (m) and index.
        """
        self.writer.append(frame.image, {"ProbeToTracker": pose_mm(frame.wMs), "ImageToProbe": self.calib},
                           frame.index / self.rate)
        self.count += 1


class PlusRecordSink(_PlusRun):
    """A loop sink (``log_probe_step`` / ``log_instrument_step``) writing every record's frame and
    poses to a PLUS sequence; records without an image are skipped (counted in ``skipped``).

    Parameters
    ----------
    path : str or pathlib.Path
        The sequence file.
    pixel_size_m : (float, float)
        The image's true ``(S_x, S_y)`` (m/px).
    center_px : (float, float)
        Its origin pixel ``(x_c, y_c)`` (px, the rendered probe's).
    nMs : pinocchio.SE3, optional
        The true calibration ``^nT_s`` (image frame in the flange frame, m) of a probe loop; None:
        taken from the first record as ``wMn^-1 wMs`` (the simulator's truth), or identity for the
        instrument loop.
    """

    def __init__(self, path, pixel_size_m, center_px, nMs=None):
        super().__init__(path, pixel_size_m)
        self.pixel_size_m, self.center_px, self.nMs = pixel_size_m, center_px, nMs
        self.skipped = 0
        self._calib = None

    def _calibration(self, nMs):
        if self._calib is None:
            self._calib = image_to_probe_mm(nMs, self.pixel_size_m, self.center_px)
        return self._calib

    def log_probe_step(self, rec):
        """One probe-servo record: ``ProbeToTracker`` = the flange pose ``^0T_n`` the frame was taken at (mm).

        Parameters
        ----------
        rec : StepRecord
        """
        if rec.frame is None:
            self.skipped += 1
            return
        nMs = self.nMs
        if nMs is None and rec.wMs is not None:
            nMs = rec.wMn.inverse() * rec.wMs
        transforms = {"ProbeToTracker": pose_mm(rec.wMn), "ImageToProbe": self._calibration(nMs)}
        self.writer.append(rec.frame.image, transforms, rec.t_s)
        self.count += 1

    def log_instrument_step(self, rec):
        """One instrument-servo record: ``ProbeToTracker`` = the probe ``^0T_P``, ``InstrumentToTracker``
        = ``^0T_I`` (mm).

        Parameters
        ----------
        rec : InstrumentStep
        """
        if rec.frame is None or rec.wMp is None:
            self.skipped += 1
            return
        transforms = {"ProbeToTracker": pose_mm(rec.wMp), "InstrumentToTracker": pose_mm(rec.wMi),
                      "ImageToProbe": self._calibration(self.nMs)}
        self.writer.append(rec.frame.image, transforms, rec.t_s)
        self.count += 1


class Tee:
    """Pass each ``log_*`` call to several sinks (a Rerun recorder and a PLUS record, say).

    Parameters
    ----------
    *sinks : object or None
        The sinks (None ones left out).
    """

    def __init__(self, *sinks):
        self.sinks = [s for s in sinks if s is not None]

    def __getattr__(self, name):
        if not name.startswith("log_"):
            raise AttributeError(name)

        def call(*args, **kwargs):
            for s in self.sinks:
                getattr(s, name)(*args, **kwargs)
        return call
