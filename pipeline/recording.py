"""Rerun recordings of usvs runs (rerun-sdk 0.41).

Entity layout: ``world/...`` 3-D scene in F_0 (probe pose, image-plane outline, strings/jaws,
crossings), ``image/bmode`` the B-mode frame (JPEG), ``image/truth`` true crossings (Points2D),
``plots/...`` scalar series.  Timeline ``frame`` (sequence index).
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import rerun as rr

__all__ = ["Recorder"]

_COLORS = [(255, 80, 80), (80, 160, 255), (80, 220, 120), (250, 200, 60)]


class Recorder:
    """Write a ``.rrd`` file.  ``deterministic=True`` drops wall-clock time (for tests)."""

    def __init__(self, path: str | Path, application_id: str = "usvs", deterministic: bool = False,
                 jpeg_quality: int = 90):
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ValueError(f"recording {self.path}: cannot create its folder ({exc.strerror})") from None
        self.rec = rr.RecordingStream(application_id, recording_id="usvs-run" if deterministic else None)
        if deterministic:
            self.rec.set_log_time_enabled(False)
        self.rec.save(str(self.path))
        self.jpeg_quality = int(jpeg_quality)

    def log_scene(self, probe, scene):
        """Static 3-D context: the reflector lines (clipped to +-0.3 m) and the image-plane outline."""
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        strips, labels = [], []
        for refl in scene.reflectors:
            ln = refl.line
            a, b = (0.0, ln.length_m) if ln.length_m is not None else (-0.3, 0.3)
            strips.append([ln.point + a * ln.direction, ln.point + b * ln.direction])
            labels.append(refl.name)
        if strips:
            self.rec.log("world/reflectors", rr.LineStrips3D(np.array(strips), labels=labels,
                                                             colors=[_COLORS[i % 4] for i in range(len(strips))]),
                         static=True)
        x0, x1, y0, y1 = probe.extent_m
        outline = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0], [x0, y0, 0]])
        self.rec.log("world/probe/plane", rr.LineStrips3D([outline], colors=[(200, 200, 200)]), static=True)

    def log_frame(self, frame, probe):
        """One rendered frame: pose, B-mode image, true crossings (2-D and 3-D), their coordinates."""
        self.rec.set_time("frame", sequence=int(frame.index))
        self.rec.log("world/probe", rr.Transform3D(translation=frame.wMs.translation, mat3x3=frame.wMs.rotation))
        ok, buf = cv2.imencode(".jpg", frame.image, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if not ok:
            raise ValueError(f"frame {frame.index}: JPEG encoding failed")
        self.rec.log("image/bmode", rr.EncodedImage(contents=buf.tobytes(), media_type="image/jpeg"))
        vis = [t for t in frame.truth if t.visible]
        self.rec.log("image/truth", rr.Points2D([[t.x_px, t.y_px] for t in vis], radii=3.0,
                                                labels=[t.name for t in vis],
                                                colors=[_COLORS[i % 4] for i, _ in enumerate(vis)]) if vis else rr.Clear(recursive=False))
        pts = [frame.wMs.act(np.array([t.x_m, t.y_m, 0.0])) for t in vis]
        self.rec.log("world/crossings", rr.Points3D(pts, radii=0.002, labels=[t.name for t in vis]) if vis
                     else rr.Clear(recursive=False))
        for t in frame.truth:
            if t.visible:
                self.rec.log(f"plots/truth/{t.name}/x_px", rr.Scalars(t.x_px))
                self.rec.log(f"plots/truth/{t.name}/y_px", rr.Scalars(t.y_px))

    def close(self):
        self.rec.flush()
        self.rec.disconnect()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
