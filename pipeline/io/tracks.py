"""``usvs track``: frames -> blob detection -> Kalman tracking -> CSV rows (+ Rerun), frame by frame.

The CSV has one row per frame and point, written and flushed as each frame is processed:
``frame, timestamp_s, point, state, x_px, y_px, var_x_px2, var_y_px2, cov_xy_px2, det_x_px, det_y_px,
det_contrast_db`` (``timestamp_s`` empty when the input has no time; + ``x_mm, y_mm`` when the pixel
size is known; + ``tracker_x_mm, tracker_y_mm, tracker_z_mm``, the point carried by the frame's
``ImageToProbe`` and ``ProbeToTracker`` into the tracker frame, when asked for and the recording has
both; + ``true_x_px, true_y_px`` when the input is a usvs sequence with ground truth).

``fmt="mot"`` writes MOTChallenge-style rows instead (no header): ``frame, id, bb_left, bb_top,
bb_width, bb_height, conf, x, y, z`` with 1-based frame and id, a :data:`MOT_BOX_PX` box centred
on each tracked point, ``conf`` from the point's state and ``x, y, z`` the tracker-frame point (mm)
where known, else -1.  Unusable frames are rows with state ``missing``
(``--on-error skip``) or stop the run with one line naming the frame (``--on-error stop``).
"""
from __future__ import annotations

import csv
import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from usvs.pipeline.vision.detect import DetectorConfig, Grain, detect_blobs, estimate_arc_grain, estimate_grain
from usvs.pipeline.io.sources import Source
from usvs.pipeline.vision.tracker import PointEstimate, Tracker

__all__ = ["TrackWriter", "TrackRunResult", "run_tracking", "CSV_COLUMNS", "MOT_BOX_PX", "MOT_CONFIDENCE",
           "point_in_tracker_mm"]

CSV_COLUMNS = ["frame", "timestamp_s", "point", "state", "x_px", "y_px", "var_x_px2", "var_y_px2", "cov_xy_px2",
               "det_x_px", "det_y_px", "det_contrast_db"]
TRACKER_COLUMNS = ["tracker_x_mm", "tracker_y_mm", "tracker_z_mm"]
#: side of the box a MOTChallenge row gives around a tracked point (px)
MOT_BOX_PX = 10.0
#: MOTChallenge ``conf`` of a point by its state; other states (lost, missing) give no row
MOT_CONFIDENCE = {"confirmed": 1.0, "coasting": 0.5, "tentative": 0.25}


def _fmt(v) -> str:
    return "" if v is None or (isinstance(v, float) and not math.isfinite(v)) else f"{v:.4f}"


def point_in_tracker_mm(x_px: float, y_px: float, transforms: dict | None):
    """An image point in the tracker frame through the frame's ``ImageToProbe`` and ``ProbeToTracker``
    (PLUS's chain).

    Parameters
    ----------
    x_px, y_px : float
        Column, row (px).
    transforms : dict or None
        The frame's transforms, name -> 4x4 (mm).

    Returns
    -------
    ndarray, shape (3,), or None
        The point (mm, tracker frame); None when either transform is missing or the point is not finite.
    """
    if not transforms or "ImageToProbe" not in transforms or "ProbeToTracker" not in transforms:
        return None
    if not (math.isfinite(x_px) and math.isfinite(y_px)):
        return None
    p = transforms["ProbeToTracker"] @ transforms["ImageToProbe"] @ np.array([x_px, y_px, 0.0, 1.0])
    return p[:3]


class TrackWriter:
    """Tracked points, flushed per frame: a CSV with one row per frame and point (``fmt="csv"``) or
    MOTChallenge-style rows (``fmt="mot"``).

    Parameters
    ----------
    path : str or pathlib.Path
        The file to write.
    pixel_size_mm : (float, float), optional
        ``(sx, sy)`` (mm/px): adds ``x_mm, y_mm``; None: unknown.
    with_truth : bool, optional
        Add the usvs sequence's true points.
    fmt : str, optional
        ``csv`` or ``mot``.
    tracker_mm : bool, optional
        Add the point in the tracker frame (mm) where the frame's transforms allow it.

    Raises
    ------
    ValueError
        The file cannot be written.
    """

    def __init__(self, path: str | Path, pixel_size_mm=None, with_truth: bool = False, fmt: str = "csv",
                 tracker_mm: bool = False):
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = open(self.path, "w", newline="", encoding="utf-8")
        except OSError as exc:
            raise ValueError(f"output {self.path}: cannot write ({exc.strerror})") from None
        self.pixel_size_mm, self.with_truth, self.fmt, self.tracker_mm = pixel_size_mm, with_truth, fmt, tracker_mm
        self._w = csv.writer(self._fh)
        if fmt == "csv":
            cols = list(CSV_COLUMNS)
            if pixel_size_mm is not None:
                cols += ["x_mm", "y_mm"]
            if tracker_mm:
                cols += TRACKER_COLUMNS
            if with_truth:
                cols += ["true_x_px", "true_y_px", "true_visible"]
            self._w.writerow(cols)

    def write(self, frame: int, estimates: list[PointEstimate], truth_xy=None, timestamp: float | None = None,
              transforms: dict | None = None):
        """The rows of one frame.

        Parameters
        ----------
        frame : int
            The frame's index.
        estimates : list of PointEstimate
            The tracker's points (px).
        truth_xy : list of (float, float, bool), optional
            The true points (px) and visibility, in the points' order.
        timestamp : float, optional
            (s).
        transforms : dict, optional
            The frame's transforms, name -> 4x4 (mm).
        """
        for e in estimates:
            world = point_in_tracker_mm(e.x, e.y, transforms) if self.tracker_mm else None
            if self.fmt == "mot":
                self._mot_row(frame, e, world)
            else:
                self._w.writerow(self._csv_row(frame, e, truth_xy, timestamp, world))
        self._fh.flush()

    def _csv_row(self, frame: int, e: PointEstimate, truth_xy, timestamp, world) -> list:
        d = e.det
        row = [frame, "" if timestamp is None else f"{timestamp:.6f}", e.point, e.state, _fmt(e.x), _fmt(e.y),
               _fmt(float(e.cov[0, 0])), _fmt(float(e.cov[1, 1])), _fmt(float(e.cov[0, 1])),
               _fmt(d.x if d else None), _fmt(d.y if d else None), _fmt(d.contrast_db if d else None)]
        if self.pixel_size_mm is not None:
            row += [_fmt(e.x * self.pixel_size_mm[0]), _fmt(e.y * self.pixel_size_mm[1])]
        if self.tracker_mm:
            row += [_fmt(float(v)) for v in world] if world is not None else ["", "", ""]
        if self.with_truth:
            t = truth_xy[e.point] if truth_xy is not None and e.point < len(truth_xy) else None
            row += [_fmt(t[0]) if t else "", _fmt(t[1]) if t else "", int(bool(t and t[2]))]
        return row

    def _mot_row(self, frame: int, e: PointEstimate, world):
        conf = MOT_CONFIDENCE.get(e.state)
        if conf is None or not (math.isfinite(e.x) and math.isfinite(e.y)):
            return
        half = MOT_BOX_PX / 2
        xyz = [_fmt(float(v)) for v in world] if world is not None else ["-1", "-1", "-1"]
        self._w.writerow([frame + 1, e.point + 1, _fmt(e.x - half), _fmt(e.y - half), _fmt(MOT_BOX_PX),
                          _fmt(MOT_BOX_PX), f"{conf:g}", *xyz])

    def close(self):
        """Close the file (every row already flushed)."""
        if not self._fh.closed:
            self._fh.close()


@dataclass
class TrackRunResult:
    """Counts of a tracking run (:func:`run_tracking`), and its accuracy when ground truth exists.

    Attributes
    ----------
    frames, missing : int
        Frames processed, and unusable ones among them.
    states : dict
        Point -> {state: frame count}.
    errors : list of str
        The unusable frames' errors.
    seconds, track_seconds : float
        Wall time of the run, and of detection and tracking alone (s).
    errors_px : list of float
        Tracked - true distance of confirmed points, where both exist (px).
    id_switches : int
        Times a point came 3 px nearer to another true point than to its own (or went back).
    owner : dict
        Point -> the truth index it was last nearest to.
    grain : Grain or None
        The speckle grain the frames were detected with (px) and what it was measured on.
    """
    frames: int = 0
    missing: int = 0
    states: dict = field(default_factory=dict)  # point -> {state: count}
    errors: list = field(default_factory=list)
    seconds: float = 0.0
    track_seconds: float = 0.0
    errors_px: list = field(default_factory=list)  # tracked - true distance where both exist
    id_switches: int = 0
    owner: dict = field(default_factory=dict)  # point -> truth index it was last nearest to
    grain: Grain | None = None  # the grain the frames were detected with (px) and what it was measured on


def _truth_points(truth):
    """(x, y, visible) per truth entry (echo centre), ordered as given (every reflector: the
    points are matched to them by position); None without truth."""
    if truth is None:
        return None
    out = []
    for t in truth:
        x = t.get("echo_x_px", t.get("x_px"))
        y = t.get("echo_y_px", t.get("y_px"))
        out.append((x if x is not None else float("nan"), y if y is not None else float("nan"), bool(t.get("visible"))))
    return out


def run_tracking(source: Source, tracker: Tracker, detector: DetectorConfig, writer: TrackWriter,
                 on_error: str = "stop", recorder=None, progress=None, mask=None) -> TrackRunResult:
    """Detect and track every frame of a source, writing each frame's rows as it goes.

    Parameters
    ----------
    source : Source
    tracker : Tracker
        Seeded; its seeds are checked against the first image.
    detector : DetectorConfig
        Its ``grain_px`` None: the grain is estimated on the first image.
    writer : TrackWriter
    on_error : str, optional
        ``stop`` (an unusable frame ends the run) or ``skip`` (rows with state ``missing``).
    recorder : Recorder, optional
        Rerun sink (``log_tracking``).
    progress : tqdm, optional
        Advanced per frame.
    mask : ndarray of bool, shape (rows, cols), optional
        The imaging region (:mod:`usvs.pipeline.vision.mask`).

    Returns
    -------
    TrackRunResult

    Raises
    ------
    ValueError
        An unusable frame with ``on_error="stop"`` (naming the frame), or seeds outside the image.
    """
    res = TrackRunResult()
    grain = detector.grain_px
    if grain is not None:
        res.grain = Grain(float(grain[0]), float(grain[1]), "given")
    matched = None  # truth index of each point, fixed at its first confident match
    t0 = time.perf_counter()
    n = tracker.cfg.n_points
    for fr in source.frames:
        truth_xy = _truth_points(fr.truth) if fr.truth is not None else None
        if fr.image is None:
            if on_error == "stop":
                raise ValueError(fr.error)
            res.errors.append(fr.error)
            res.missing += 1
            est = [PointEstimate(i, "missing", float("nan"), float("nan"), np.full((2, 2), np.nan), None) for i in range(n)]
        else:
            t1 = time.perf_counter()
            if res.frames == res.missing:  # the first image (only missing frames before it)
                tracker.check_seeds(fr.image.shape, f"frame {fr.index}: {fr.name}")
            if grain is None:
                res.grain = estimate_grain(fr.image, mask)
                grain = res.grain[:2]
            if detector.apex_px is not None and detector.arc_grain is None:  # a convex array's, once
                detector = dataclasses.replace(detector, arc_grain=estimate_arc_grain(fr.image, detector.apex_px, mask))
            dets = detect_blobs(fr.image, detector, grain, tracker.search_regions(), mask)
            est = tracker.update(dets)
            res.track_seconds += time.perf_counter() - t1
        if truth_xy is not None:
            matched = _score(est, truth_xy, matched, res)
            # truth in the points' identity order, once matched by position (none before)
            truth_xy = None if matched is None else [truth_xy[matched[i]] for i in range(len(est))]
        writer.write(fr.index, est, truth_xy, fr.timestamp, fr.transforms)
        if recorder is not None and fr.image is not None:
            recorder.log_tracking(fr.index, fr.image, est, truth_xy)
        for e in est:
            res.states.setdefault(e.point, {}).setdefault(e.state, 0)
            res.states[e.point][e.state] += 1
        res.frames += 1
        if progress is not None:
            progress.update(1)
    res.seconds = time.perf_counter() - t0
    return res


def _score(est, truth_xy, matched, res):
    """Distance of each confirmed point to the truth it belongs to; an identity switch is the event
    of a point coming 3 px nearer to another truth point than to its own (or going back)."""
    tr = np.array([[x, y] for x, y, v in truth_xy], dtype=np.float64)
    vis = np.array([v for _, _, v in truth_xy])
    if matched is None:
        conf = [e for e in est if e.state in ("confirmed", "tentative") and np.isfinite(e.x)]
        if len(conf) == len(est) and vis[: len(est)].all() and len(tr) >= len(est):
            d = np.array([[np.hypot(e.x - t[0], e.y - t[1]) for t in tr] for e in est])
            from scipy.optimize import linear_sum_assignment

            r, c = linear_sum_assignment(d)
            matched = dict(zip(r.tolist(), c.tolist()))
        else:
            return None
    owner = res.owner
    for e in est:
        j = matched.get(e.point)
        if j is None or not vis[j] or e.state not in ("confirmed", "coasting") or not np.isfinite(e.x):
            continue
        dists = np.hypot(tr[:, 0] - e.x, tr[:, 1] - e.y)
        own = dists[j]
        now = j
        others = [k for k in range(len(tr)) if k != j and vis[k]]
        if others:
            k = min(others, key=lambda k: dists[k])
            if dists[k] + 3.0 < own:
                now = k
        if now != owner.get(e.point, j):  # an identity switch is an event, not every frame after it
            res.id_switches += 1
        owner[e.point] = now
        if e.state == "confirmed":
            res.errors_px.append(float(own))
    return matched
