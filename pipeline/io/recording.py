"""Rerun recordings of usvs runs (rerun-sdk 0.41), written to a file and/or streamed live.

Timelines: ``iteration`` (sequence) and ``time`` (duration since the start, s) in a servo or
calibration run; ``frame`` (sequence index) in a render or track run; and Rerun's own ``log_time``
(wall clock) unless ``deterministic``.

Entities: ``image/bmode`` the B-mode frame (JPEG), ``image/tracks`` the tracked points (colour: the
track state, label ``P1``, ``P2``, ...), ``image/target`` the target (green crosses),
``image/truth`` the true points (yellow), ``image/detections`` the raw blobs (white);
``world/...`` the 3-D scene in F_0: ``world/probe`` (pose, axes, body, image plane with the frame
as its texture at full resolution, the points in the plane), ``world/strings/<name>`` or
``world/instrument`` and ``world/trocar``, ``world/robot`` (the UR5); ``plots/...`` the time
series, one unit per view (:data:`usvs.pipeline.io.layouts.SERIES_VIEWS`), each series named with
its unit (``P1 x (px)``).  The layout is sent with :mod:`rerun.blueprint` and recorded as the
recording property ``usvs`` (``layout``, ``eye_position``, ``eye_target``) for ``usvs view``.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import rerun as rr

from usvs.pipeline.io.layouts import (DETECTION_COLOR, STATE_CODES, TARGET_COLOR, TRUTH_COLOR, blueprint, eye_for,
                                      point_name, state_color)
from usvs.pipeline.io.live import LiveOptions

__all__ = ["Recorder", "TEXTURE_EVERY", "JAW_DRAWN_M"]

_IDENTITY_COLORS = [(255, 80, 80), (80, 160, 255), (80, 220, 120), (250, 200, 60)]
#: the frame is drawn on the 3-D image plane every this many logged images
TEXTURE_EVERY = 25
#: length of each jaw as drawn in the 3-D view (m)
JAW_DRAWN_M = 0.02
#: the probe drawn as a box above its image (m): along the array beyond the image, height, thickness
PROBE_BODY_MARGIN_M, PROBE_BODY_HEIGHT_M, PROBE_BODY_THICKNESS_M = 0.005, 0.035, 0.014
PROBE_AXES_M = 0.02
STRING_HALF_LENGTH_M = 0.3  # strings drawn this far either side of their point
TARGET_ARM_PX = 9.0  # half length of the target's cross arms
MM_PANEL_SCALE = 0.1  # marker sizes on the mm image panel of ideal instrument runs, per px size
_ON_TOP = 100.0  # draw order of the target over the tracks


class Recorder:
    """A Rerun recording of one usvs run.

    Parameters
    ----------
    path : str or Path or None
        The ``.rrd`` file to write (None: none).
    layout : str
        ``probe``, ``instrument``, ``track`` or ``render`` (:data:`usvs.pipeline.io.layouts.LAYOUTS`).
    deterministic : bool
        Fixed recording id and no wall-clock timeline (tests).
    live : LiveOptions, optional
        Stream the run live as well (``--spawn``, ``--connect``, ``--serve``).
    jpeg_quality, image_every : int
        JPEG quality of the frames; servo runs log every ``image_every``-th frame image.

    Raises
    ------
    ValueError
        No file and no live sink asked for, or the file's folder cannot be created.
    """

    def __init__(self, path: str | Path | None, layout: str = "probe", application_id: str = "usvs",
                 deterministic: bool = False, jpeg_quality: int = 90, image_every: int = 1,
                 live: LiveOptions | None = None):
        self.path = Path(path) if path is not None else None
        self.layout = layout
        self.live = live or LiveOptions()
        self.rec = rr.RecordingStream(application_id, recording_id="usvs-run" if deterministic else None)
        if deterministic:
            self.rec.set_log_time_enabled(False)
        sinks = self.live.sinks(self.rec)
        if self.path is not None:
            try:
                self.path.parent.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise ValueError(f"recording {self.path}: cannot create its folder ({exc.strerror})") from None
            sinks.append(rr.FileSink(str(self.path)))
        if not sinks:
            raise ValueError("recorder: give a file (--save/--rrd), --spawn, --connect or --serve")
        self.rec.set_sinks(*sinks)
        self.live.started()
        self.jpeg_quality = int(jpeg_quality)
        self.image_every = max(int(image_every), 1)  # servo runs: log every n-th frame image
        self._probe = None  # the probe of log_scene (pixels to metres, the image-plane texture)
        self._instrument = None  # (tool length m, jaw half-opening rad) of log_instrument_scene
        self._layout_sent = False
        if layout in ("track",):
            self._send_layout(None)

    @classmethod
    def from_args(cls, args, layout: str, **options) -> "Recorder | None":
        """The recording a command's Rerun options ask for (``--save``/``--rrd``, ``--spawn``,
        ``--connect``, ``--serve``: :func:`usvs.pipeline.cli.common.add_recording_options`).

        Parameters
        ----------
        args : argparse.Namespace
        layout : str
            As the constructor's.
        **options
            The constructor's other options.

        Returns
        -------
        Recorder or None
            None when no option asks for one.
        """
        live = LiveOptions.from_args(args)
        path = getattr(args, "rrd", None)
        if path is None and not live.any():
            return None
        return cls(path, layout=layout, live=live, **options)

    def _send_layout(self, eye):
        """Send the blueprint of this recording's layout (3-D view framed by ``eye``) and record it."""
        self.rec.send_blueprint(blueprint(self.layout, eye))
        props = {"layout": self.layout}
        if eye is not None:
            props |= {"eye_position": np.asarray(eye[0], np.float64), "eye_target": np.asarray(eye[1], np.float64)}
        self.rec.send_property("usvs", rr.AnyValues(**props))
        self._layout_sent = True

    def _set_step_time(self, k: int, t_s: float):
        if not self._layout_sent:
            self._send_layout(None)
        self.rec.set_time("iteration", sequence=int(k))
        self.rec.set_time("time", duration=float(t_s))

    def _log_series(self, path: str, value: float, name: str):
        """One value of the series ``plots/path``, named ``name`` (with its unit; in the same row, so
        that a live viewer joining late has it too)."""
        if np.isfinite(value):
            self.rec.log(f"plots/{path}", rr.Scalars(float(value)), rr.SeriesLines(names=[name]))

    # -- the 3-D scene -------------------------------------------------------------------------

    def _log_probe_body(self, probe, plane_extent_m=None):
        """The probe in its frame (``world/probe``): axes, a box above the image, the image plane's
        outline; ``probe`` (a :class:`usvs.render.Probe`) or only ``plane_extent_m`` (x0, x1, y0, y1)."""
        x0, x1, y0, y1 = probe.extent_m if probe is not None else plane_extent_m
        top = probe.top_y_m if probe is not None else y0
        self.rec.log("world/probe/axes", rr.TransformAxes3D(PROBE_AXES_M), static=True)
        half = [(x1 - x0) / 2 + PROBE_BODY_MARGIN_M, PROBE_BODY_HEIGHT_M / 2, PROBE_BODY_THICKNESS_M / 2]
        self.rec.log("world/probe/body", rr.Boxes3D(centers=[[(x0 + x1) / 2, top - half[1], 0.0]], half_sizes=[half],
                                                    colors=[(150, 150, 170)], fill_mode="Solid", labels=["probe"]),
                     static=True)
        outline = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0], [x0, y0, 0]])
        self.rec.log("world/probe/plane", rr.LineStrips3D([outline], colors=[(200, 200, 200)]), static=True)
        return np.array([[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]])

    def log_scene(self, probe, scene, pose=None):
        """Static 3-D context of a string phantom: each string (labelled), the probe (axes, body, image
        plane).

        Parameters
        ----------
        probe : usvs.render.Probe
            Kept for the points in the plane and the plane's texture.
        scene : usvs.render.Scene
            The strings (F_0, m).
        pose : pinocchio.SE3, optional
            ``^0T_s`` at the start: the 3-D view is framed on the image plane and the strings.
        """
        self._probe = probe
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        corners = self._log_probe_body(probe)
        framed = []
        for i, refl in enumerate(scene.reflectors):
            ln = refl.line
            a, b = (0.0, ln.length_m) if ln.length_m is not None else (-STRING_HALF_LENGTH_M, STRING_HALF_LENGTH_M)
            ends = np.array([ln.point + a * ln.direction, ln.point + b * ln.direction])
            color = _IDENTITY_COLORS[i % 4]
            self.rec.log(f"world/strings/{refl.name}", rr.LineStrips3D([ends], colors=[color], radii=0.001), static=True)
            self.rec.log(f"world/strings/{refl.name}/label", rr.Points3D([ends[1]], radii=0.0005, colors=[color],
                                                                        labels=[refl.name], show_labels=True),
                         static=True)
            framed.append(ln)
        if pose is not None:
            corners_w = [pose.act(c) for c in corners]
            centre = np.mean(corners_w, axis=0)  # each string framed where it passes the image plane
            near = [ln.point + ((centre - ln.point) @ ln.direction) * ln.direction for ln in framed]
            self._send_layout(eye_for(corners_w + near, pose.rotation))

    def log_instrument_scene(self, sc, robot, probe=None):
        """Static 3-D context of an instrument run: the trocar T, the probe (axes, body, image plane), the
        UR5 from its URDF; the 3-D view framed on the image plane, the trocar and the instrument.

        Parameters
        ----------
        sc : InstrumentScenario
            Its probe pose ``^0T_P`` (``wMp``, m), trocar (F_P, m), tool length (m) and ``phi`` (rad).
        robot : usvs.control.Robot
        probe : usvs.render.Probe, optional
            The render scene's probe; else a 10 cm square plane is drawn.
        """
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        trocar_w = sc.wMp.act(sc.trocar_p)
        self.rec.log("world/trocar", rr.Points3D([trocar_w], radii=0.003, colors=[(250, 200, 60)], labels=["trocar T"],
                                                 show_labels=True), static=True)
        corners = self._log_probe_body(probe, (-0.05, 0.05, -0.05, 0.05))  # its pose: every step
        self._probe = probe
        self.log_robot_model(robot)
        self._instrument = (sc.tool_length_m, sc.phi)
        framed = [sc.wMp.act(c) for c in corners] + [trocar_w]
        self._send_layout(eye_for(framed, sc.wMp.rotation))

    def log_robot_model(self, robot, entity: str = "world/robot"):
        """The robot drawn from its URDF (meshes embedded; ``package://`` paths resolved in the
        ``example-robot-data`` share folder), placed at its base ``^0T_b``; joints follow through
        :meth:`log_robot_joints`.

        Parameters
        ----------
        robot : usvs.control.Robot
        entity : str, optional
            The Rerun entity path.
        """
        import os

        from rerun.urdf import UrdfTree

        path = robot.urdf_path
        share = Path(path).parents[4]  # .../share: package://example-robot-data/... lives here
        os.environ["ROS_PACKAGE_PATH"] = os.pathsep.join(p for p in (str(share), os.environ.get("ROS_PACKAGE_PATH")) if p)
        self.rec.log(entity, rr.Transform3D(translation=robot.wMb.translation, mat3x3=robot.wMb.rotation), static=True)
        self.rec.log_file_from_path(path, entity_path_prefix=entity, static=True)
        self._urdf_tree = UrdfTree.from_file_path(path)
        self._urdf_entity = entity
        # the URDF's links are named frames: its root link is the entity frame of ``entity`` (at wMb)
        self.rec.log(f"{entity}/urdf_root", rr.Transform3D(parent_frame=f"tf#/{entity}",
                                                           child_frame=self._urdf_tree.root_link().name), static=True)

    def log_robot_joints(self, q):
        """The robot's joint angles.

        Parameters
        ----------
        q : array_like, shape (nq,)
            (rad, pinocchio order = the URDF's revolute joints in order).
        """
        joints = [j for j in self._urdf_tree.joints() if j.joint_type in ("revolute", "continuous")]
        for j, v in zip(joints, q):
            self.rec.log(f"{self._urdf_entity}/transforms", j.compute_transform(float(v), clamp=False))

    # -- the image panel -----------------------------------------------------------------------

    def _log_image(self, index: int, image: np.ndarray):
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        if not ok:
            raise ValueError(f"frame {index}: JPEG encoding failed")
        self.rec.log("image/bmode", rr.EncodedImage(contents=buf.tobytes(), media_type="image/jpeg"))

    def _log_points(self, entity: str, xy, states, indices=None, scale: float = 1.0):
        """Tracked points in the image: colour = state, label = the point's name; ``scale``: the
        image panel's unit in px (the mm panel of an instrument run on ideal features: 0.1)."""
        indices = list(range(len(xy))) if indices is None else list(indices)
        self.rec.log(entity, rr.Points2D(np.asarray(xy, np.float64).reshape(-1, 2), radii=4.0 * scale,
                                         colors=[state_color(s) for s in states],
                                         labels=[point_name(i) for i in indices], show_labels=True))

    def _log_target(self, target_px, scale: float = 1.0):
        """The target points as green crosses, drawn over the tracks (``scale`` as in :meth:`_log_points`)."""
        a = TARGET_ARM_PX * scale
        crosses = []
        for x, y in np.asarray(target_px, np.float64).reshape(-1, 2):
            crosses += [[[x - a, y], [x + a, y]], [[x, y - a], [x, y + a]]]
        self.rec.log("image/target", rr.LineStrips2D(crosses, radii=1.2 * scale, colors=[TARGET_COLOR],
                                                     draw_order=_ON_TOP))

    def _log_truth(self, xy):
        """The true points (px; rows with a NaN left out), or a clear when none is known."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2) if xy is not None else np.zeros((0, 2))
        xy = xy[np.all(np.isfinite(xy), axis=1)]
        self.rec.log("image/truth", rr.Points2D(xy, radii=1.8, colors=[TRUTH_COLOR]) if len(xy)
                     else rr.Clear(recursive=False))

    def _log_detections(self, xy):
        self.rec.log("image/detections", rr.Points2D(xy, radii=1.2, colors=[DETECTION_COLOR]) if len(xy)
                     else rr.Clear(recursive=False))

    def _log_plane_texture(self, image: np.ndarray, probe):
        """The frame drawn on the image plane in 3-D (``world/probe/plane/image``, probe frame), at
        full resolution (Rerun's textures are RGB)."""
        x0, x1, y0, y1 = probe.extent_m
        self.rec.log("world/probe/plane/image", rr.Mesh3D(
            vertex_positions=[[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]],
            triangle_indices=[[0, 1, 2], [0, 2, 3]],
            vertex_texcoords=[[0, 0], [1, 0], [1, 1], [0, 1]],
            albedo_texture=np.repeat(image[..., None], 3, axis=2)))

    def _points_in_plane(self, xy_px, colors):
        """Image points drawn in the 3-D image plane (``world/probe/points``, probe frame)."""
        p = self._probe
        xy = np.asarray(xy_px, np.float64).reshape(-1, 2)
        keep = np.all(np.isfinite(xy), axis=1)
        if p is None or not keep.any():
            return
        (sx, sy), (cx, cy) = p.pixel_size_m, p.center_px
        pts = np.column_stack([(xy[keep, 0] - cx) * sx, (xy[keep, 1] - cy) * sy, np.zeros(int(keep.sum()))])
        self.rec.log("world/probe/points", rr.Points3D(pts, radii=0.0015, colors=[c for c, k in zip(colors, keep) if k]))

    # -- render and track ----------------------------------------------------------------------

    def log_frame(self, frame, probe):
        """One rendered frame: pose, B-mode image, true crossings (2-D, 3-D, series).

        Parameters
        ----------
        frame : usvs.render.Frame
            Its image, truth (px) and probe pose ``^0T_s`` (m).
        probe : usvs.render.Probe
        """
        if not self._layout_sent:
            self._send_layout(None)
        self.rec.set_time("frame", sequence=int(frame.index))
        self.rec.log("world/probe", rr.Transform3D(translation=frame.wMs.translation, mat3x3=frame.wMs.rotation))
        self._log_image(frame.index, frame.image)
        self._log_truth([[t.x_px, t.y_px] if t.visible else [np.nan, np.nan] for t in frame.truth])
        self._points_in_plane([[t.x_px, t.y_px] if t.visible else [np.nan, np.nan] for t in frame.truth],
                              [TRUTH_COLOR] * len(frame.truth))
        for t in frame.truth:
            if t.visible:
                self._log_series(f"truth/{t.name}/x_px", t.x_px, f"{t.name} x (px)")
                self._log_series(f"truth/{t.name}/y_px", t.y_px, f"{t.name} y (px)")

    def log_tracking(self, index: int, image: np.ndarray, estimates, truth_xy=None):
        """One tracked frame: image, tracked points (colour: state) with 3-sigma ellipses of their
        covariance, raw detections, the truth when known, and per-point series.

        Parameters
        ----------
        index : int
            The frame's index (the ``frame`` timeline).
        image : ndarray, shape (rows, cols), uint8
        estimates : sequence of PointEstimate
            The tracker's points (px) and states.
        truth_xy : array_like, shape (n, 2), optional
            The true points (px).
        """
        self.rec.set_time("frame", sequence=int(index))
        self._log_image(index, image)
        good = [e for e in estimates if np.isfinite(e.x) and np.isfinite(e.y)]
        if good:
            self._log_points("image/tracks", [[e.x, e.y] for e in good], [e.state for e in good], [e.point for e in good])
            self.rec.log("image/tracks/uncertainty", rr.Ellipses2D(
                centers=[[e.x, e.y] for e in good],
                half_sizes=[[3 * np.sqrt(max(e.cov[0, 0], 0)), 3 * np.sqrt(max(e.cov[1, 1], 0))] for e in good],
                colors=[state_color(e.state) for e in good]))
        else:
            self.rec.log("image/tracks", rr.Clear(recursive=True))
        self._log_detections([[e.det.x, e.det.y] for e in estimates if e.det is not None])
        if truth_xy:
            self._log_truth([[x, y] if v else [np.nan, np.nan] for x, y, v in truth_xy])
            for i, (x, y, v) in enumerate(truth_xy):
                if v:
                    self._log_series(f"truth/{point_name(i)}/x_px", x, f"{point_name(i)} true x (px)")
                    self._log_series(f"truth/{point_name(i)}/y_px", y, f"{point_name(i)} true y (px)")
        for e in good:
            self._log_series(f"track/{point_name(e.point)}/x_px", e.x, f"{point_name(e.point)} x (px)")
            self._log_series(f"track/{point_name(e.point)}/y_px", e.y, f"{point_name(e.point)} y (px)")

    # -- servo loops ---------------------------------------------------------------------------

    def log_probe_step(self, rec):
        """One probe-servo iteration: image with tracks, target and truth; probe pose and the points in
        its plane; series of the image coordinates, the feature error, theta-u (estimated and true),
        the screw and the estimated line directions.

        Parameters
        ----------
        rec : StepRecord
            A :class:`usvs.pipeline.servo.probe.StepRecord`.
        """
        self._set_step_time(rec.k, rec.t_s)
        wMs = rec.wMs if rec.wMs is not None else rec.wMs_hat  # the true pose where known, else the estimate
        self.rec.log("world/probe", rr.Transform3D(translation=wMs.translation, mat3x3=wMs.rotation))
        if rec.frame is not None and rec.k % self.image_every == 0:
            self._log_image(rec.k, rec.frame.image)
        if rec.frame is not None and rec.k % (TEXTURE_EVERY * self.image_every) == 0 and self._probe is not None:
            self._log_plane_texture(rec.frame.image, self._probe)
        good = [i for i in range(len(rec.s_px)) if np.all(np.isfinite(rec.s_px[i]))]
        if good:
            self._log_points("image/tracks", rec.s_px[good], [rec.states[i] for i in good], good)
            self._points_in_plane(rec.s_px[good], [state_color(rec.states[i]) for i in good])
        self._log_target(rec.target_px)
        self._log_truth(rec.true_px)
        self._log_detections(rec.detections)
        if rec.joints_w is not None:
            self.rec.log("world/robot", rr.LineStrips3D([rec.joints_w], colors=[(230, 160, 60)], radii=0.01))
        self._log_probe_series(rec, good)
        if rec.stopped:
            self.rec.log("log", rr.TextLog(rec.stopped, level="WARN"))

    def _log_probe_series(self, rec, good):
        for i, st in enumerate(rec.states):
            self._log_series(f"track_state/{point_name(i)}", STATE_CODES.get(st, -1), f"{point_name(i)} state (code)")
        for i in good:
            for ax, val in zip("xy", rec.s_px[i]):
                self._log_series(f"features/{point_name(i)}/{ax}_px", val, f"{point_name(i)} {ax} (px)")
        self._log_series("error_px/measured", rec.error_px, "|s - s*| (px)")
        self._log_series("theta_u_deg/estimated", rec.theta_u_deg, "|theta u| estimated (deg)")
        self._log_series("theta_u_deg/true", rec.theta_u_true_deg, "|theta u| true (deg)")
        for n, val in zip(("x", "y", "z"), rec.v[:3]):
            self._log_series(f"v/{n}", val, f"v_{n} (m/s)")
        for n, val in zip(("x", "y", "z"), rec.v[3:]):
            self._log_series(f"w/{n}", val, f"w_{n} (rad/s)")
        for i, u in enumerate(rec.u0_hat):
            for ax, val in zip("xyz", u):
                self._log_series(f"u0_hat/line{i + 1}/{ax}", val, f"string {i + 1} ^0u_{ax} (1)")

    def log_instrument_step(self, rec):
        """One instrument-servo iteration (after :meth:`log_instrument_scene`): the crossings and target in
        the image plane (px on images, mm otherwise), the instrument (shaft from the flange, jaws), the
        robot joints, and series of the features, errors, delta, rho, the command and the fulcrum error.

        Parameters
        ----------
        rec : InstrumentStep
            A :class:`usvs.pipeline.servo.instrument.InstrumentStep`.
        """
        self._set_step_time(rec.k, rec.t_s)
        self._log_instrument_image(rec)
        self._log_instrument_3d(rec)
        self.log_robot_joints(rec.q)
        names = ("x_P1", "x_P2", "y_P1", "y_P2") if rec.features == "s1" else ("x_Pbar", "delta", "y_Pbar", "theta")
        for n, s, e in zip(names, rec.s, rec.error):
            if n == "theta":
                self._log_series("features_rad/theta", s, "theta (rad)")
                self._log_series("errors_rad/theta", e, "theta - theta* (rad)")
            else:
                self._log_series(f"features_mm/{n}", s * 1e3, f"{n} (mm)")
                self._log_series(f"errors_mm/{n}", e * 1e3, f"{n} - {n}* (mm)")
        self._log_series("delta_mm/delta", rec.delta * 1e3, "delta (mm)")
        self._log_series("rho/rho", rec.rho, "rho (1)")
        self._log_series("fulcrum_error_mm/eps_T", rec.fulcrum_error_m * 1e3, "|eps_T| (mm)")
        for n, v in zip(("w_y", "d_dot", "w_x", "w_z"), rec.u):
            self._log_series("d_dot/d_dot" if n == "d_dot" else f"w/{n}", v, f"{n} ({'m/s' if n == 'd_dot' else 'rad/s'})")
        for i, st in enumerate(rec.states or ()):
            self._log_series(f"track_state/{point_name(i)}", STATE_CODES.get(st, -1), f"{point_name(i)} state (code)")
        if rec.stopped:
            self.rec.log("log", rr.TextLog(rec.stopped, level="WARN"))

    def _log_instrument_image(self, rec):
        """The image panel of an instrument step: the B-mode frame, tracked and true echoes and the
        target in px (images), or the crossings and target in the image plane in mm (ideal)."""
        tgt = rec.target_s1
        if rec.frame is not None:
            if rec.k % self.image_every == 0:
                self._log_image(rec.k, rec.frame.image)
            self._log_points("image/crossings", rec.s_px, rec.states)
            self._log_truth(rec.true_px)
            self._log_target(rec.target_px)
            if self._probe is not None and rec.k % (TEXTURE_EVERY * self.image_every) == 0:
                self._log_plane_texture(rec.frame.image, self._probe)
            return
        if rec.M is not None:
            self._log_points("image/crossings", rec.M[:, :2] * 1e3, ["ideal", "ideal"], scale=MM_PANEL_SCALE)
        self._log_target(np.array([[tgt[0], tgt[2]], [tgt[1], tgt[3]]]) * 1e3, scale=MM_PANEL_SCALE)

    def _log_instrument_3d(self, rec):
        """The probe's pose, the instrument (shaft, jaws) and the crossings in 3-D, F_0."""
        self.rec.log("world/probe", rr.Transform3D(translation=rec.wMp.translation, mat3x3=rec.wMp.rotation))
        tool_length_m, phi = self._instrument
        wMi = rec.wMi
        apex = wMi.translation
        k = wMi.rotation[:, 2]
        shaft = [apex - tool_length_m * k, apex]
        s, c = np.sin(phi), np.cos(phi)
        jaws = [[apex, apex + JAW_DRAWN_M * (wMi.rotation @ [-s, 0, c])],
                [apex, apex + JAW_DRAWN_M * (wMi.rotation @ [s, 0, c])]]
        self.rec.log("world/instrument", rr.LineStrips3D([shaft] + jaws, colors=[(180, 180, 180), _IDENTITY_COLORS[0],
                                                                                 _IDENTITY_COLORS[1]],
                                                         radii=[0.0025, 0.0008, 0.0008], labels=["instrument", "", ""]))
        if rec.M is not None:
            self.rec.log("world/crossings", rr.Points3D([rec.wMp.act(m) for m in rec.M], radii=0.0015,
                                                        colors=_IDENTITY_COLORS[:2],
                                                        labels=[point_name(0), point_name(1)]))

    def close(self):
        """Flush and close the sinks; with ``--serve``, keep serving until Ctrl-C."""
        self.rec.flush()
        self.live.finished()
        self.rec.disconnect()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
