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

__all__ = ["Recorder", "default_blueprint", "instrument_blueprint"]

_COLORS = [(255, 80, 80), (80, 160, 255), (80, 220, 120), (250, 200, 60)]
#: track states as numbers for the time series: 0 confirmed, 1 merged, 2 coasting, 3 tentative, 4 lost, 5 fitted
_STATE_CODES = {"confirmed": 0, "merged": 1, "coasting": 2, "tentative": 3, "lost": 4, "fitted": 5, "ideal": 0}
#: the frame is drawn on the 3-D image plane every this many logged images
TEXTURE_EVERY = 10
#: length of each jaw as drawn in the 3-D view (m)
JAW_DRAWN_M = 0.02


def _layout(image_name: str, series, column_shares):
    """The usvs layout: the image on the left; on the right the 3-D scene over tabs of time series
    (``series``: (entity origin, tab name) pairs)."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial2DView(origin="image", name=image_name),
            rrb.Vertical(
                rrb.Spatial3DView(origin="world", name="scene (F_0)"),
                rrb.Tabs(*(rrb.TimeSeriesView(origin=o, name=n) for o, n in series)),
                row_shares=[1, 1],
            ),
            column_shares=column_shares,
        ),
        collapse_panels=True,
    )


def default_blueprint():
    """The layout a user sees on opening a usvs recording: the B-mode image with its overlays, the
    3-D scene, and the time series."""
    return _layout("B-mode", [("plots/features", "features (px)"), ("plots/errors", "errors (px, deg)"),
                              ("plots/screw", "screw (m/s, rad/s)"), ("plots/u0_hat", "estimated ^0u"),
                              ("plots/track_state", "track states"), ("plots/truth", "truth (px)"),
                              ("plots/track", "tracks (px)")], [3, 2])


def instrument_blueprint():
    """The layout of an instrument-servo recording: the image (px on images, mm in F_P on ideal
    features), the 3-D scene with the UR5, and the time series."""
    return _layout("image (px on images, mm in F_P on ideal)",
                   [("plots/errors", "errors (mm, rad)"), ("plots/features", "features (mm, rad)"),
                    ("plots/delta_mm", "delta (mm)"), ("plots/fulcrum_error_mm", "fulcrum error (mm)"),
                    ("plots/screw", "command u"), ("plots/rho", "rho")], [1, 1])


class Recorder:
    """Write a ``.rrd`` file.  ``deterministic=True`` drops wall-clock time (for tests)."""

    def __init__(self, path: str | Path | None, application_id: str = "usvs", deterministic: bool = False,
                 jpeg_quality: int = 90, blueprint=None, image_every: int = 1, spawn: bool = False,
                 connect: str | None = None):
        """Write ``path`` (an .rrd file) and/or stream live: ``spawn`` a viewer, or ``connect`` to one
        (its gRPC url, e.g. ``rerun+http://127.0.0.1:9876/proxy``)."""
        self.path = Path(path) if path is not None else None
        bp = blueprint if blueprint is not None else default_blueprint()
        self.rec = rr.RecordingStream(application_id, recording_id="usvs-run" if deterministic else None)
        if deterministic:
            self.rec.set_log_time_enabled(False)
        sinks = []
        if self.path is not None:
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise ValueError(f"recording {self.path}: cannot create its folder ({exc.strerror})") from None
            sinks.append(rr.FileSink(str(self.path)))
        if spawn:
            self.rec.spawn(connect=False, default_blueprint=bp)
            connect = connect or "rerun+http://127.0.0.1:9876/proxy"
        if connect:
            sinks.append(rr.GrpcSink(connect))
        if not sinks:
            raise ValueError("recorder: give a file, --spawn or --connect")
        self.rec.set_sinks(*sinks)
        self.rec.send_blueprint(bp)
        self.jpeg_quality = int(jpeg_quality)
        self.image_every = max(int(image_every), 1)  # servo runs: log every n-th frame image
        self._probe = None  # the probe of log_scene (the image-plane texture)
        self._instrument = None  # (tool length m, jaw half-opening rad) of log_instrument_scene

    def log_scene(self, probe, scene):
        """Static 3-D context: the reflector lines (clipped to +-0.3 m) and the image-plane outline;
        ``probe`` is kept for the image-plane texture of later steps."""
        self._probe = probe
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

    def _log_image(self, index: int, image: np.ndarray):
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if not ok:
            raise ValueError(f"frame {index}: JPEG encoding failed")
        self.rec.log("image/bmode", rr.EncodedImage(contents=buf.tobytes(), media_type="image/jpeg"))

    def log_frame(self, frame, probe):
        """One rendered frame: pose, B-mode image, true crossings (2-D and 3-D), their coordinates."""
        self.rec.set_time("frame", sequence=int(frame.index))
        self.rec.log("world/probe", rr.Transform3D(translation=frame.wMs.translation, mat3x3=frame.wMs.rotation))
        self._log_image(frame.index, frame.image)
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

    def log_tracking(self, index: int, image: np.ndarray, estimates, truth_xy=None):
        """One tracked frame: image, tracked points (label: point and state) with 3-sigma boxes of
        their covariance, raw detections, the truth when known, and per-point series."""
        self.rec.set_time("frame", sequence=int(index))
        self._log_image(index, image)
        good = [e for e in estimates if np.isfinite(e.x) and np.isfinite(e.y)]
        if good:
            self.rec.log("image/tracks", rr.Points2D([[e.x, e.y] for e in good], radii=2.5,
                                                     labels=[f"p{e.point} {e.state}" for e in good],
                                                     colors=[_COLORS[e.point % 4] for e in good]))
            self.rec.log("image/tracks/uncertainty", rr.Ellipses2D(
                centers=[[e.x, e.y] for e in good],
                half_sizes=[[3 * np.sqrt(max(e.cov[0, 0], 0)), 3 * np.sqrt(max(e.cov[1, 1], 0))] for e in good],
                colors=[_COLORS[e.point % 4] for e in good]))
        else:
            self.rec.log("image/tracks", rr.Clear(recursive=True))
        dets = [e.det for e in estimates if e.det is not None]
        self.rec.log("image/detections", rr.Points2D([[d.x, d.y] for d in dets], radii=1.0, colors=[(255, 255, 255)])
                     if dets else rr.Clear(recursive=False))
        if truth_xy:
            vis = [(x, y) for x, y, v in truth_xy if v]
            self.rec.log("image/truth", rr.Points2D(vis, radii=4.0, colors=[(255, 255, 0)]) if vis else rr.Clear(recursive=False))
        for e in good:
            self.rec.log(f"plots/track/p{e.point}/x_px", rr.Scalars(e.x))
            self.rec.log(f"plots/track/p{e.point}/y_px", rr.Scalars(e.y))
        for e in estimates:
            self.rec.log(f"plots/track/p{e.point}/state", rr.TextLog(e.state))

    def _log_plane_texture(self, image: np.ndarray, probe):
        """The frame drawn on the image plane in 3-D (``world/probe/plane/image``, probe frame),
        a quarter-resolution texture on a quad."""
        x0, x1, y0, y1 = probe.extent_m
        small = cv2.resize(image, (image.shape[1] // 4, image.shape[0] // 4), interpolation=cv2.INTER_AREA)
        rgb = np.repeat(small[..., None], 3, axis=2)
        self.rec.log("world/probe/plane/image", rr.Mesh3D(
            vertex_positions=[[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]],
            triangle_indices=[[0, 1, 2], [0, 2, 3]],
            vertex_texcoords=[[0, 0], [1, 0], [1, 1], [0, 1]],
            albedo_texture=rgb))

    def log_probe_step(self, rec):
        """One probe-servo iteration (a :class:`usvs.pipeline.servo.probe.StepRecord`): image with
        tracks, target and truth; probe pose; series of the feature errors, theta u, the velocity
        screw and the estimated line directions."""
        self.rec.set_time("iteration", sequence=int(rec.k))
        self.rec.set_time("time", duration=float(rec.t_s))
        wMs = rec.wMs if rec.wMs is not None else rec.wMs_hat  # the true pose where known, else the estimate
        self.rec.log("world/probe", rr.Transform3D(translation=wMs.translation, mat3x3=wMs.rotation))
        if rec.frame is not None and rec.k % self.image_every == 0:
            self._log_image(rec.k, rec.frame.image)
        if rec.frame is not None and rec.k % (TEXTURE_EVERY * self.image_every) == 0 and self._probe is not None:
            self._log_plane_texture(rec.frame.image, self._probe)
        good = [i for i in range(len(rec.s_px)) if np.all(np.isfinite(rec.s_px[i]))]
        if good:
            self.rec.log("image/tracks", rr.Points2D([rec.s_px[i] for i in good], radii=3.0,
                                                     labels=[f"P{i + 1} {rec.states[i]}" for i in good],
                                                     colors=[_COLORS[i % 4] for i in good]))
        self.rec.log("image/target", rr.Points2D(rec.target_px, radii=5.0, colors=[(60, 255, 60)]))
        self.rec.log("image/detections", rr.Points2D(rec.detections, radii=1.5, colors=[(255, 255, 255)])
                     if rec.detections else rr.Clear(recursive=False))
        for i, st in enumerate(rec.states):
            self.rec.log(f"plots/track_state/P{i + 1}", rr.Scalars(float(_STATE_CODES.get(st, -1))))
        if rec.joints_w is not None:
            self.rec.log("world/robot", rr.LineStrips3D([rec.joints_w], colors=[(230, 160, 60)], radii=0.01))
        for i in good:
            self.rec.log(f"plots/features/P{i + 1}/x_px", rr.Scalars(float(rec.s_px[i, 0])))
            self.rec.log(f"plots/features/P{i + 1}/y_px", rr.Scalars(float(rec.s_px[i, 1])))
        self.rec.log("plots/errors/feature_error_px", rr.Scalars(rec.error_px))
        self.rec.log("plots/errors/theta_u_deg", rr.Scalars(rec.theta_u_deg))
        for name, val in zip(("vx", "vy", "vz", "wx", "wy", "wz"), rec.v):
            self.rec.log(f"plots/screw/{name}", rr.Scalars(float(val)))
        for i, u in enumerate(rec.u0_hat):
            for ax, val in zip("xyz", u):
                self.rec.log(f"plots/u0_hat/line{i + 1}/{ax}", rr.Scalars(float(val)))
        if rec.stopped:
            self.rec.log("log", rr.TextLog(rec.stopped, level="WARN"))

    def log_robot_model(self, robot, entity: str = "world/robot"):
        """The robot drawn from its URDF (meshes embedded; ``package://`` paths resolved in the
        ``example-robot-data`` share folder), placed at its base ``wMb``; joints follow through
        :meth:`log_robot_joints`."""
        import os

        from rerun.urdf import UrdfTree

        path = robot.urdf_path
        share = Path(path).parents[4]  # .../share: package://example-robot-data/... lives here
        os.environ["ROS_PACKAGE_PATH"] = os.pathsep.join(p for p in (str(share), os.environ.get("ROS_PACKAGE_PATH")) if p)
        self.rec.log(entity, rr.Transform3D(translation=robot.wMb.translation, mat3x3=robot.wMb.rotation), static=True)
        self.rec.log_file_from_path(path, entity_path_prefix=entity, static=True)
        self._urdf_tree = UrdfTree.from_file_path(path)
        self._urdf_entity = entity

    def log_robot_joints(self, q):
        """The robot's joint angles (rad, pinocchio order = the URDF's revolute joints in order)."""
        joints = [j for j in self._urdf_tree.joints() if j.joint_type in ("revolute", "continuous")]
        for j, v in zip(joints, q):
            self.rec.log(f"{self._urdf_entity}/transforms", j.compute_transform(float(v), clamp=False))

    def log_instrument_scene(self, sc, robot, probe_extent_m=None):
        """Static 3-D context of an instrument run: the trocar point, the probe frame and image plane
        (``probe_extent_m``: x0, x1, y0, y1 in F_P), the UR5 from its URDF."""
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self.rec.log("world/trocar", rr.Points3D([sc.wMp.act(sc.trocar_p)], radii=0.003, colors=[(250, 200, 60)],
                                                 labels=["T"]), static=True)
        self.rec.log("world/probe", rr.Transform3D(translation=sc.wMp.translation, mat3x3=sc.wMp.rotation))
        x0, x1, y0, y1 = probe_extent_m or (-0.05, 0.05, -0.05, 0.05)
        outline = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0], [x0, y0, 0]])
        self.rec.log("world/probe/plane", rr.LineStrips3D([outline], colors=[(200, 200, 200)]), static=True)
        self.log_robot_model(robot)
        self._instrument = (sc.tool_length_m, sc.phi)

    def log_instrument_step(self, rec):
        """One instrument-servo iteration (a :class:`usvs.pipeline.servo.instrument.InstrumentStep`,
        after :meth:`log_instrument_scene`): the crossings and target in the image plane (px on
        images, mm otherwise), the instrument (shaft from the flange, jaws), the robot joints, and
        series of the features, errors, delta, rho, the command and the fulcrum error."""
        self.rec.set_time("iteration", sequence=int(rec.k))
        self.rec.set_time("time", duration=float(rec.t_s))
        self._log_instrument_image(rec)
        self._log_instrument_3d(rec)
        self.log_robot_joints(rec.q)
        names = ("x_M1", "x_M2", "y_M1", "y_M2") if rec.features == "s1" else ("x_Mbar", "delta", "y_Mbar", "theta")
        for i, n in enumerate(names):
            scale = 1.0 if n == "theta" else 1e3
            if np.isfinite(rec.s[i]):
                self.rec.log(f"plots/features/{n}", rr.Scalars(float(rec.s[i] * scale)))
            if np.isfinite(rec.error[i]):
                self.rec.log(f"plots/errors/{n}", rr.Scalars(float(rec.error[i] * scale)))
        if np.isfinite(rec.delta):
            self.rec.log("plots/delta_mm", rr.Scalars(float(rec.delta * 1e3)))
        self.rec.log("plots/rho", rr.Scalars(float(rec.rho)))
        self.rec.log("plots/fulcrum_error_mm", rr.Scalars(float(rec.fulcrum_error_m * 1e3)))
        for n, v in zip(("w_y", "d_dot", "w_x", "w_z"), rec.u):
            self.rec.log(f"plots/screw/{n}", rr.Scalars(float(v)))
        if rec.stopped:
            self.rec.log("log", rr.TextLog(rec.stopped, level="WARN"))

    def _log_instrument_image(self, rec):
        """The image panel of an instrument step: the B-mode frame, tracked and true echoes and the
        target in px (images), or the crossings and target in the image plane in mm (ideal)."""
        tgt = rec.target_s1
        tgt_m = np.array([[tgt[0], tgt[2]], [tgt[1], tgt[3]]])
        if rec.frame is not None:
            if rec.k % self.image_every == 0:
                self._log_image(rec.k, rec.frame.image)
            self.rec.log("image/crossings", rr.Points2D(rec.s_px, radii=3.0, colors=_COLORS[:2],
                                                       labels=[f"M{i + 1} {st}" for i, st in enumerate(rec.states)]))
            if rec.true_px is not None and np.all(np.isfinite(rec.true_px)):
                self.rec.log("image/truth", rr.Points2D(rec.true_px, radii=1.5, colors=[(255, 255, 0)]))
            self.rec.log("image/target", rr.Points2D(rec.target_px, radii=5.0, colors=[(60, 255, 60)],
                                                     labels=["M1*", "M2*"]))
            self.rec.log("world/probe", rr.Transform3D(translation=rec.wMp.translation, mat3x3=rec.wMp.rotation))
            return
        if rec.M is not None:
            self.rec.log("image/crossings", rr.Points2D(rec.M[:, :2] * 1e3, radii=0.4, labels=["M1", "M2"],
                                                       colors=_COLORS[:2]))
        self.rec.log("image/target", rr.Points2D(tgt_m * 1e3, radii=0.6, colors=[(60, 255, 60)], labels=["M1*", "M2*"]))

    def _log_instrument_3d(self, rec):
        """The instrument (shaft, jaws) and the crossings in 3-D, F_0."""
        tool_length_m, phi = self._instrument
        wMi = rec.wMi
        apex = wMi.translation
        k = wMi.rotation[:, 2]
        shaft = [apex - tool_length_m * k, apex]
        s, c = np.sin(phi), np.cos(phi)
        jaws = [[apex, apex + JAW_DRAWN_M * (wMi.rotation @ [-s, 0, c])],
                [apex, apex + JAW_DRAWN_M * (wMi.rotation @ [s, 0, c])]]
        self.rec.log("world/instrument", rr.LineStrips3D([shaft] + jaws, colors=[(180, 180, 180), _COLORS[0], _COLORS[1]],
                                                         radii=[0.0025, 0.0008, 0.0008]))
        if rec.M is not None:
            self.rec.log("world/crossings", rr.Points3D([rec.wMp.act(m) for m in rec.M], radii=0.0015,
                                                        colors=_COLORS[:2]))

    def close(self):
        self.rec.flush()
        self.rec.disconnect()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
