"""``usvs bench track``: tracker accuracy over a matrix of rendered conditions, with baselines.

Every condition is a seeded sequence rendered with ground truth (720 x 576, 5 MHz cardiac probe,
0.15 mm pixels, tissue speckle); all trackers run on the same frames:
- ``usvs``: blob detection + Kalman tracking (the project's tracker),
- ``usvs-raw``: the same detections and association, no Kalman smoothing,
- ``simpleblob``: ``cv2.SimpleBlobDetector`` (bright blobs) with nearest-neighbour association.
The ``convex`` conditions image two wires 25 degrees either side of a convex array's axis (their
echoes smeared along the arc); there ``usvs-noapex`` is the usvs tracker without the array's apex
(the plain Cartesian centroid and peak fit), and each tracker's errors are also split along and
across the arc (``along_arc_rmse_px``, ``across_arc_rmse_px`` and their biases).
Scores are against the echo centre of each truth point (see ``usvs.render.bmode.TruthPoint``).
"""
from __future__ import annotations

import dataclasses
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import pinocchio as pin

from usvs.render import Line, Probe, Renderer, Scene, tissue
from usvs.render.scene import Reflector

from usvs.pipeline.bench.machine import CpuSteal
from usvs.pipeline.vision.detect import DetectorConfig, detect_blobs, estimate_arc_grain, estimate_grain_px
from usvs.pipeline.io.jsonout import json_text
from usvs.pipeline.vision.tracker import Tracker, TrackerConfig

__all__ = ["Condition", "CONDITIONS", "bench_track", "run_condition", "select_conditions", "table", "MATCH_PX",
           "TRACK_TARGETS", "TRACKERS"]

MATCH_PX = 3.0  # a reported point within this distance of its truth is a hit
#: the tissue's speckle realisation (``usvs.render.tissue(seed=...)``) of every condition unless
#: ``--seed`` says otherwise: the figures the README quotes
SPECKLE_SEED = 11
#: targets of the usvs tracker on the default condition (identity switches: over the whole matrix)
TRACK_TARGETS = {"rmse_px": 0.3, "p95_px": 0.7, "detection_rate": 0.995, "id_switches": 0, "fps": 500,
                 "baseline_ratio": 2.0}
TRACKERS = ("usvs", "usvs-raw", "simpleblob")  # the tracker under test, it unsmoothed, the baseline
_CHUNK = 30  # frames rendered ahead of the trackers
_SIMPLEBLOB_GATE_PX = 15.0  # the baseline keeps a point's nearest blob within this distance
_DROPOUT_DIMMING = 8  # a dropout frame: the image divided by this (probe contact lost, shadowed)
_TRAJECTORY_MARGIN_PX = 40  # the trajectory plot shows the truth's extent and this much around it
_SPECKLE_MEAN_OVER_RMS_DB = 20 * np.log10(np.sqrt(np.pi) / 2)  # Rayleigh mean / rms = 0.886


@dataclass(frozen=True)
class Condition:
    """One cell of the matrix: blob contrast over the speckle mean (dB), separation of the two
    crossings (px), motion, out-of-plane decorrelation amplitude (mm), metal (comet tails and
    shadows), dropout frames (every ``dropout_every`` frames, ``dropout_len`` blank frames), the
    tissue's speckle realisation (``seed``)."""

    name: str
    contrast_db: float = 20.0
    separation_px: float = 40.0
    motion: str = "slow"  # static | slow | ramp | periodic | crossing
    decorrelation_mm: float = 0.0
    metal: bool = False
    dropout_every: int = 0
    dropout_len: int = 3
    seed: int = SPECKLE_SEED
    #: ``convex``: the two reflectors at the image centre's range from a convex array's apex,
    #: ``off_axis_deg`` either side of its axis (their echoes smeared along the arc; see
    #: :data:`_CONVEX_PROBE`)
    geometry: str = "linear"
    off_axis_deg: float = 25.0


CONDITIONS = (
    Condition("default"),
    Condition("contrast-10dB", contrast_db=10.0),
    Condition("contrast-5dB", contrast_db=5.0),
    Condition("static", motion="static"),
    Condition("ramp", motion="ramp"),
    Condition("heartbeat", motion="periodic"),
    Condition("decorrelation", motion="slow", decorrelation_mm=1.5),
    Condition("separation-8px", separation_px=8.0),
    Condition("crossing", motion="crossing"),
    Condition("reverberation", metal=True),
    Condition("dropout", dropout_every=25),
    Condition("convex", geometry="convex"),
    Condition("convex-10dB", contrast_db=10.0, geometry="convex"),
    Condition("convex-30dB", contrast_db=30.0, geometry="convex"),
)

_PROBE = Probe(width_px=720, height_px=576, pixel_size_m=(1.5e-4, 1.5e-4), center_frequency_hz=5e6,
               fractional_bandwidth=0.6, f_number=2.0, elevation_fwhm_m=2.5e-3, tgc_db_cm_mhz=0.5,
               noise_db=-90.0, gain_db=-8.0)
#: the convex conditions' probe: the same scanner with a 6 mm aperture (sigma_theta 0.022 rad,
#: ~12 px along the arc at the image centre's range) and a 40 mm face, its 75 degree sector cut by
#: the image's sides
_CONVEX_PROBE = dataclasses.replace(_PROBE, geometry="convex", aperture_m=6e-3, convex_radius_m=0.04, sector_deg=75.0)


def _probe(cond: Condition) -> Probe:
    """The probe the condition is rendered with."""
    return _CONVEX_PROBE if cond.geometry == "convex" else _PROBE


def _apex_px(cond: Condition) -> tuple[float, float] | None:
    """A convex condition's apex (x, y) px (None for a linear array)."""
    if cond.geometry != "convex":
        return None
    p = _CONVEX_PROBE
    return p.center_px[0], p.center_px[1] + p.apex_y_m / p.pixel_size_m[1]


def _scene(cond: Condition, echo_offset_db: float = 0.0) -> Scene:
    """The condition's two reflectors in tissue; ``echo_offset_db`` corrects their echo level (see
    :func:`_calibrated_renderer`)."""
    sx = _PROBE.pixel_size_m[0]
    half = 0.5 * cond.separation_px * sx
    if cond.motion == "crossing":  # lines leaning opposite ways: their crossings meet as the probe moves in z
        dirs = ([0.25, 0.0, 1.0], [-0.25, 0.0, 1.0])
        pts = ([-0.003, 0.0, 0.0], [0.003, 0.0, 0.0])
    elif cond.geometry == "convex":
        dirs = ([0.05, 0.1, 1.0], [-0.05, 0.1, 1.0])
        r, a = _CONVEX_PROBE.apex_to_center_m, np.radians(cond.off_axis_deg)
        pts = ([-r * np.sin(a), _CONVEX_PROBE.apex_y_m + r * np.cos(a), 0.0],
               [r * np.sin(a), _CONVEX_PROBE.apex_y_m + r * np.cos(a), 0.0])
    else:
        dirs = ([0.05, 0.1, 1.0], [-0.05, 0.1, 1.0])
        pts = ([-half, 0.0, 0.0], [half, 0.0, 0.0])
    echo = cond.contrast_db - _SPECKLE_MEAN_OVER_RMS_DB + echo_offset_db
    refl = tuple(Reflector(Line(p, d, f"p{i}"), "jaw" if cond.metal else "string", echo,
                           1e-3 if cond.metal else 2e-4, metal=cond.metal)
                 for i, (p, d) in enumerate(zip(pts, dirs)))
    return Scene("bench", tissue(seed=cond.seed), refl)


def _pose(cond: Condition, k: int) -> pin.SE3:
    """Probe pose (image centre at the world origin, plane z = 0) at frame k."""
    t = np.zeros(3)
    sx = _PROBE.pixel_size_m[0]
    if cond.motion == "slow":
        t[:2] = 0.3 * sx * k * np.array([1.0, 0.5])  # 0.34 px / frame
    elif cond.motion == "ramp":
        t[:2] = 2.0 * sx * k * np.array([1.0, 0.5])  # 2.2 px / frame
    elif cond.motion == "periodic":  # cardiac 1.2 Hz + respiration 0.25 Hz at 25 frames/s, in plane
        w, r = 2 * np.pi * 1.2 * k / 25.0, 2 * np.pi * 0.25 * k / 25.0
        t[:2] = [0.0015 * np.sin(w), 0.002 * np.sin(w) + 0.003 * np.sin(r)]
    elif cond.motion == "crossing":
        t[2] = -0.018 + 0.036 * k / 119.0  # crossings at x = +-3 mm -+ 0.25 z: they meet at z = 0
    if cond.decorrelation_mm:
        t[2] += 1e-3 * cond.decorrelation_mm * np.sin(2 * np.pi * k / 30.0)
    return pin.SE3(np.eye(3), -t)  # the scene moves by +t in the image


@dataclass
class _Score:
    errors: list = field(default_factory=list)
    dxy: list = field(default_factory=list)
    at: list = field(default_factory=list)  # the truth (x, y) of each hit
    hits: int = 0
    gt: int = 0
    confirmed_wrong: int = 0  # point-frames reported confirmed more than MATCH_PX from their truth
    fp: int = 0
    id_switches: int = 0
    losses: int = 0
    reacquire: list = field(default_factory=list)
    latency: list = field(default_factory=list)
    series: list = field(default_factory=list)  # (frame, point, error) for the plots
    tracks: list = field(default_factory=list)  # (frame, point, x, y)
    truths: list = field(default_factory=list)  # (frame, point, x, y) of visible truth
    evidence: list = field(default_factory=list)  # (frame, point, evidence, error px) of the usvs tracker


class _SimpleBlob:
    """``cv2.SimpleBlobDetector`` + nearest-neighbour association to the previous positions."""

    def __init__(self, n_points: int, seeds):
        p = cv2.SimpleBlobDetector_Params()
        p.filterByColor, p.blobColor = True, 255
        p.filterByArea, p.minArea, p.maxArea = True, 3, 400
        p.filterByCircularity = p.filterByConvexity = p.filterByInertia = False
        p.minThreshold, p.maxThreshold, p.thresholdStep = 120, 255, 10
        self.det = cv2.SimpleBlobDetector_create(p)
        self.pos = np.array(seeds, dtype=np.float64)

    def update(self, image):
        kps = self.det.detect(image)
        pts = np.array([k.pt for k in kps]) if kps else np.zeros((0, 2))
        out = []
        used = set()
        for i, (x, y) in enumerate(self.pos):
            if len(pts):
                d = np.hypot(pts[:, 0] - x, pts[:, 1] - y)
                for j in used:
                    d[j] = np.inf
                j = int(np.argmin(d))
                if d[j] < _SIMPLEBLOB_GATE_PX:
                    used.add(j)
                    self.pos[i] = pts[j]
                    out.append(("confirmed", pts[j][0], pts[j][1]))
                    continue
            out.append(("coasting", x, y))
        return out


def _calibrated_renderer(cond: Condition) -> Renderer:
    """A renderer whose echoes peak ``cond.contrast_db`` above the speckle mean, as measured.

    The nominal echo level is that of a point on the plane; an oblique string's echo is smeared
    over the elevation beam and peaks lower (~1.6 dB for these lines).  The echo alone (the scene
    in water) and the speckle alone (the tissue without reflectors) are rendered at the first
    pose, and the echo level is corrected by the difference."""
    scene = _scene(cond)
    pose = _pose(cond, 0)
    probe = _probe(cond)
    water = Renderer(probe, dataclasses.replace(scene, medium=dataclasses.replace(scene.medium, background_db=None)))
    echo = water.render(pose, 0, with_envelope=True)
    tissue_only = Renderer(probe, dataclasses.replace(scene, reflectors=()))
    speckle = tissue_only.render(pose, 0, with_envelope=True).envelope
    peaks, means = [], []
    for t in echo.truth:
        x, y = int(round(t.echo_x_px)), int(round(t.echo_y_px))
        peaks.append(float(echo.envelope[max(y - 3, 0): y + 4, max(x - 4, 0): x + 5].max()))
        means.append(float(speckle[max(y - 40, 0): y + 41].mean()))
    measured_db = 20 * np.log10(np.mean(peaks) / np.mean(means))
    return Renderer(probe, _scene(cond, cond.contrast_db - measured_db))


def _renderer_key(cond: Condition) -> tuple:
    """Conditions with the same scene share one renderer."""
    key = cond.contrast_db, cond.separation_px, cond.metal, cond.motion == "crossing", cond.seed
    return key if cond.geometry == "linear" else key + (cond.geometry, cond.off_axis_deg)


#: this process's renderers, by :func:`_renderer_key` (a worker running several conditions of one
#: scene calibrates its renderer once)
_RENDERERS: dict = {}


def _renderer(cond: Condition, renderer_cache: dict) -> Renderer:
    """The calibrated renderer of ``cond`` from ``renderer_cache`` (made and kept there if absent)."""
    key = _renderer_key(cond)
    if key not in renderer_cache:
        renderer_cache[key] = _calibrated_renderer(cond)
    return renderer_cache[key]


def run_condition(cond: Condition, frames: int) -> dict:
    """Every tracker's scores on ``frames`` frames of ``cond`` (and each one's ``_score``)."""
    return _run_condition(cond, frames, _RENDERERS)


def _run_condition(cond: Condition, frames: int, renderer_cache: dict) -> dict:
    """Render ``frames`` frames of ``cond`` and run every tracker on them; scores per tracker."""
    renderer = _renderer(cond, renderer_cache)
    first = renderer.render(_pose(cond, 0), 0)
    seeds = [(t.echo_x_px, t.echo_y_px) for t in first.truth]
    runs = {"usvs": _TrackerRun(Tracker(TrackerConfig(2, kalman=True), seeds)),
            "usvs-raw": _TrackerRun(Tracker(TrackerConfig(2, kalman=False), seeds)),
            "simpleblob": _TrackerRun(_SimpleBlob(2, seeds))}
    grain = estimate_grain_px(first.image)
    det_cfg = DetectorConfig(metal_echoes=cond.metal)  # as a user tracking instrument jaws would set it
    apex = _apex_px(cond)
    if apex is not None:  # the tracker with the convex array's apex, and without it (the plain centroid)
        runs = {"usvs": runs["usvs"], "usvs-noapex": _TrackerRun(Tracker(TrackerConfig(2, kalman=True), seeds),
                                                                 det_cfg)} | runs
        det_cfg = dataclasses.replace(det_cfg, apex_px=apex, arc_grain=estimate_arc_grain(first.image, apex))
    # frames are rendered a chunk ahead, then each tracker runs through the chunk on its own: the
    # latency is the tracker's alone, not that of the renderer or another tracker evicting its caches
    for k0 in range(0, frames, _CHUNK):
        chunk = _render_chunk(cond, renderer, first, range(k0, min(k0 + _CHUNK, frames)))
        for run in runs.values():
            run.track(chunk, det_cfg, grain)
    return {name: _summary(run.score) | _arc_scores(run.score, apex) | {"_score": run.score}
            for name, run in runs.items()}


def _arc_scores(sc: _Score, apex) -> dict:
    """A convex condition's errors (px) split along the arc through the truth point (positive away
    from the axis) and across it (along the beam, positive away from the apex ``apex`` (x, y) px):
    RMSE and bias of each; {} without an apex."""
    if apex is None:
        return {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        at = np.array(sc.at, dtype=np.float64).reshape(-1, 2)
        d = np.array(sc.dxy, dtype=np.float64).reshape(-1, 2)
        t = np.arctan2(at[:, 0] - apex[0], at[:, 1] - apex[1])
        along = (d[:, 0] * np.cos(t) - d[:, 1] * np.sin(t)) * np.sign(t)
        across = d[:, 0] * np.sin(t) + d[:, 1] * np.cos(t)
        return {"along_arc_rmse_px": float(np.sqrt(np.mean(along**2))), "along_arc_bias_px": float(np.mean(along)),
                "across_arc_rmse_px": float(np.sqrt(np.mean(across**2))), "across_arc_bias_px": float(np.mean(across))}


def _render_chunk(cond: Condition, renderer: Renderer, first, ks) -> list:
    """Frames ``ks`` as (index, image, [(echo x, echo y, visible)]), dropout frames blanked."""
    chunk = []
    for k in ks:
        frame = first if k == 0 else renderer.render(_pose(cond, k), k)
        image = frame.image
        dropped = cond.dropout_every and k > 0 and k % cond.dropout_every < cond.dropout_len
        if dropped:  # probe contact lost: a blank (shadowed) frame
            image = (image // _DROPOUT_DIMMING).astype(np.uint8)
        chunk.append((k, image, [(t.echo_x_px, t.echo_y_px, t.visible and not dropped) for t in frame.truth]))
    return chunk


class _TrackerRun:
    """One tracker through one condition: its score and the state the scoring carries over frames."""

    def __init__(self, tracker, det_cfg: DetectorConfig | None = None):
        self.tracker = tracker
        self.det_cfg = det_cfg  # this run's own detector settings (default: the condition's)
        self.score = _Score()
        self.lost_since: dict = {}
        self.prev_state: dict = {}
        self.owner: dict = {}

    def track(self, chunk: list, det_cfg: DetectorConfig, grain):
        """Run the tracker through ``chunk`` (see :func:`_render_chunk`), timing each update."""
        tr = self.tracker
        for k, image, truth in chunk:
            t0 = time.perf_counter()
            if isinstance(tr, _SimpleBlob):
                est = tr.update(image)
            else:
                dets = detect_blobs(image, self.det_cfg or det_cfg, grain, tr.search_regions())
                points = tr.update(dets)
                est = [(e.state, e.x, e.y) for e in points]
            self.score.latency.append(time.perf_counter() - t0)
            if not isinstance(tr, _SimpleBlob):
                self.score.evidence.extend((k, e.point, e.evidence, float(np.hypot(e.x - truth[e.point][0],
                                                                                  e.y - truth[e.point][1])))
                                           for e in points)
            _score_frame(self.score, k, est, truth, self.lost_since, self.prev_state, self.owner)


def _score_frame(sc: _Score, k, est, truth, lost_since, prev_state, owner):
    """Hits, misses, false positives; an identity switch is the event of a point taking another
    truth point's place (nearest to it, 3 px nearer than to its own) or giving it back."""
    tr = np.array([[x, y] for x, y, _ in truth])
    vis = [v for _, _, v in truth]
    for i, (tx, ty, v) in enumerate(truth):
        if v:
            sc.truths.append((k, i, tx, ty))
    for i, (state, x, y) in enumerate(est):
        if state == "lost" and prev_state.get(i) != "lost":
            sc.losses += 1
            lost_since[i] = k
        if state == "confirmed" and i in lost_since:
            sc.reacquire.append(k - lost_since.pop(i))
        prev_state[i] = state
        reported = state == "confirmed" and np.isfinite(x)
        if reported:
            sc.tracks.append((k, i, x, y))
        if not vis[i]:
            if reported:
                sc.fp += 1
            continue
        sc.gt += 1
        if not reported:
            continue
        d = np.hypot(tr[:, 0] - x, tr[:, 1] - y)
        others = [j for j in range(len(tr)) if j != i and vis[j]]
        now = i
        if others:
            j = min(others, key=lambda j: d[j])
            if d[j] + MATCH_PX < d[i]:
                now = j
        if now != owner.get(i, i):
            sc.id_switches += 1
        owner[i] = now
        if d[i] <= MATCH_PX:
            sc.hits += 1
            sc.errors.append(float(d[i]))
            sc.dxy.append((x - tr[i, 0], y - tr[i, 1]))
            sc.at.append((tr[i, 0], tr[i, 1]))
            sc.series.append((k, i, float(d[i])))
        else:
            sc.fp += 1
            sc.confirmed_wrong += 1


def _summary(sc: _Score) -> dict:
    """Scores of one tracker on one condition (NaN where it never hit a truth point)."""
    with warnings.catch_warnings():  # a tracker that never hit: NaN scores, not numpy's warnings
        warnings.simplefilter("ignore", RuntimeWarning)
        return _scores(sc)


def _scores(sc: _Score) -> dict:
    e = np.array(sc.errors) if sc.errors else np.array([np.nan])
    dxy = np.array(sc.dxy) if sc.dxy else np.full((1, 2), np.nan)
    px_mm = _PROBE.pixel_size_m[0] * 1e3
    misses = sc.gt - sc.hits
    lat = np.array(sc.latency)
    return {
        "rmse_px": float(np.sqrt(np.nanmean(e**2))), "mean_px": float(np.nanmean(e)),
        "median_px": float(np.nanmedian(e)), "p95_px": float(np.nanpercentile(e, 95)), "max_px": float(np.nanmax(e)),
        "rmse_mm": float(np.sqrt(np.nanmean(e**2)) * px_mm), "p95_mm": float(np.nanpercentile(e, 95) * px_mm),
        "bias_x_px": float(np.nanmean(dxy[:, 0])), "bias_y_px": float(np.nanmean(dxy[:, 1])),
        "detection_rate": sc.hits / sc.gt if sc.gt else float("nan"), "false_positives": sc.fp,
        "confirmed_wrong_rate": sc.confirmed_wrong / sc.gt if sc.gt else float("nan"),
        "id_switches": sc.id_switches, "track_losses": sc.losses,
        "reacquire_frames": float(np.mean(sc.reacquire)) if sc.reacquire else None,
        "mota": 1.0 - (misses + sc.fp + sc.id_switches) / sc.gt if sc.gt else float("nan"),
        "motp_px": float(np.nanmean(e)),
        "latency_ms_median": float(np.median(lat) * 1e3), "latency_ms_p99": float(np.percentile(lat, 99) * 1e3),
        "fps": float(1.0 / np.mean(lat)),
    }


def bench_track(frames: int = 120, conditions=None, report: str | Path | None = None, progress: bool = True,
                client=None, seed: int | Sequence[int] = SPECKLE_SEED) -> dict:
    """Run the matrix; returns the JSON-able result (and writes ``report`` when given).  ``client``:
    a ``distributed.Client`` whose workers run the conditions (:mod:`usvs.pipeline.sweep.engine`;
    default: one after another in this process); each tracker's latency is then measured beside
    the other conditions' runs.  ``seed``: the tissue's speckle realisation of every condition, or
    several: every condition is run on each, and its figures are over all their frames (a
    condition's two points are two draws of the speckle's pull on an echo: one seed's figure is
    that seed's luck)."""
    from tqdm import tqdm

    from usvs.pipeline.sweep.engine import run_many

    seeds = [int(s) for s in np.atleast_1d(seed)]
    conds = [dataclasses.replace(c, seed=seeds[0]) for c in select_conditions(conditions)]
    runs = [dataclasses.replace(c, seed=s) for c in conds for s in seeds]
    rows = []
    raw = {}
    with CpuSteal() as steal, tqdm(total=len(runs), desc="bench track", unit="condition", disable=not progress,
                                   leave=False) as bar:
        results = run_many(run_condition, [(cond, frames) for cond in runs], client, bar)
    for i, cond in enumerate(conds):
        res = _pooled(results[i * len(seeds): (i + 1) * len(seeds)])
        raw[cond.name] = res
        for name, r in res.items():
            rows.append({"condition": cond.name, "tracker": name} | {k: v for k, v in r.items() if k != "_score"})
    out = _headline(rows, conds, frames) | {"seed": seeds[0] if len(seeds) == 1 else seeds, "seeds": seeds,
                                            "cpu_steal_fraction": steal.fraction, "targets": dict(TRACK_TARGETS),
                                            "conditions": rows}
    if report is not None:
        _write_report(Path(report), out, raw, _RENDERERS, conds)
    return out


def _pooled(results: list[dict]) -> dict:
    """One condition's :func:`run_condition` results on several speckle seeds as one: each
    tracker's scores over all their frames (the per-frame lists joined, the counts summed)."""
    if len(results) == 1:
        return results[0]
    out = {}
    for name in results[0]:
        scores = [r[name]["_score"] for r in results]
        sc = _Score(**{f.name: (sum((getattr(s, f.name) for s in scores), []) if isinstance(getattr(scores[0], f.name), list)
                                else sum(getattr(s, f.name) for s in scores)) for f in dataclasses.fields(_Score)})
        out[name] = _summary(sc) | {"_score": sc}
    return out


def select_conditions(names) -> list[Condition]:
    """The conditions named (all when ``names`` is None); an unknown name is a ValueError."""
    unknown = set(names or ()) - {c.name for c in CONDITIONS}
    if unknown:
        raise ValueError(f"bench track: unknown condition(s) {', '.join(sorted(unknown))}; "
                         f"known: {', '.join(c.name for c in CONDITIONS)}")
    return [c for c in CONDITIONS if names is None or c.name in names]


def _headline(rows: list[dict], conds: list[Condition], frames: int) -> dict:
    """The figures quoted against the targets: the usvs tracker on the default condition (the first
    condition run when the default is not), identity switches summed over the matrix."""
    by = {(r["condition"], r["tracker"]): r for r in rows}
    default = "default" if ("default", "usvs") in by else conds[0].name
    ours = by[(default, "usvs")]
    return {
        "bench": "track", "frames_per_condition": frames, "image_size": [_PROBE.width_px, _PROBE.height_px],
        "rmse_px": ours["rmse_px"], "p95_px": ours["p95_px"], "detection_rate": ours["detection_rate"],
        "confirmed_wrong_rate": ours["confirmed_wrong_rate"],
        "id_switches": int(sum(r["id_switches"] for r in rows if r["tracker"] == "usvs")),
        "fps": ours["fps"], "baseline_rmse_px": by[(default, "simpleblob")]["rmse_px"],
        "raw_rmse_px": by[(default, "usvs-raw")]["rmse_px"],
    }


def table(result: dict) -> str:
    """The result as one Markdown table."""
    cols = ["condition", "tracker", "rmse_px", "p95_px", "max_px", "bias_x_px", "bias_y_px", "detection_rate",
            "false_positives", "id_switches", "track_losses", "mota", "motp_px", "latency_ms_median", "fps"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in result["conditions"]:
        cells = []
        for c in cols:
            v = r[c]
            cells.append(f"{v:.3f}" if isinstance(v, float) else str(v))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _write_report(folder: Path, out: dict, raw: dict, cache: dict, conds: list[Condition]):
    """The table (Markdown, JSON) and the PNG plots into ``folder`` (``conds``: the conditions run)."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise ValueError("bench track --report needs matplotlib: pip install 'usvs[bench]'") from None
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "track_bench.md").write_text(table(out) + "\n")
    (folder / "track_bench.json").write_text(json_text(out, indent=1))
    _plot_error_cdf(plt, folder / "error_cdf.png", raw)
    cname = "heartbeat" if "heartbeat" in raw else next(iter(raw))
    _plot_trajectories(plt, folder / "trajectories.png", raw, cache, next(c for c in conds if c.name == cname))
    _plot_error_over_time(plt, folder / "error_over_time.png", raw["default" if "default" in raw else cname])
    _plot_evidence(plt, folder / "evidence.png", raw)


def _plot_error_cdf(plt, path: Path, raw: dict):
    """The usvs tracker's error CDF (px), one curve per condition."""
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for cname, res in raw.items():
        e = np.sort(res["usvs"]["_score"].errors)
        if e.size:
            ax.plot(e, np.arange(1, e.size + 1) / e.size, label=cname)
    _finish(plt, fig, ax, path, "usvs tracker: error CDF per condition", "error (px)", "fraction of tracked points")


def _plot_trajectories(plt, path: Path, raw: dict, cache: dict, cond: Condition):
    """True and tracked trajectories (px) of condition ``cond`` over its first frame."""
    cname = cond.name
    frame = _renderer(cond, cache).render(_pose(cond, 0), 0)
    fig, ax = plt.subplots(figsize=(8, 6.4))
    ax.imshow(frame.image, cmap="gray")
    truths = np.array(raw[cname]["usvs"]["_score"].truths)
    for i in (0, 1):
        sel = truths[truths[:, 1] == i] if truths.size else truths
        if sel.size:
            ax.plot(sel[:, 2], sel[:, 3], "-", lw=1.0, color="yellow", label="truth" if i == 0 else None)
    for name, color in (("usvs", "tab:orange"), ("simpleblob", "tab:blue")):
        tr = np.array(raw[cname][name]["_score"].tracks)
        for i in (0, 1):
            if tr.size:
                sel = tr[tr[:, 1] == i]
                ax.plot(sel[:, 2], sel[:, 3], ".", ms=2, color=color, label=f"{name} p{i}")
    if truths.size:
        margin = _TRAJECTORY_MARGIN_PX
        ax.set_xlim(truths[:, 2].min() - margin, truths[:, 2].max() + margin)
        ax.set_ylim(truths[:, 3].max() + margin, truths[:, 3].min() - margin)
    _finish(plt, fig, ax, path, f"true and tracked trajectories, condition '{cname}' (first frame behind)", grid=False)


def _plot_error_over_time(plt, path: Path, res: dict):
    """Each tracker's error (px) over the frames of one condition (the default)."""
    fig, ax = plt.subplots(figsize=(8, 3.5))
    for name in TRACKERS:
        s = np.array(res[name]["_score"].series)
        if s.size:
            ax.plot(s[:, 0], s[:, 2], ".", ms=2, label=name)
    _finish(plt, fig, ax, path, "error over time, default condition", "frame", "error (px)")


def _plot_evidence(plt, path: Path, raw: dict):
    """The confirmed state's evidence (running mean log-likelihood ratio echo vs speckle, nepers)
    over the frames of two tracks of the usvs tracker: the one longest on its echo (within
    ``MATCH_PX``) and the one longest off it (a speckle track), with the thresholds."""
    from usvs.pipeline.vision.evidence import EvidenceConfig

    tracks = []  # (frames on the echo, frames off it, condition, point, series)
    for cname, res in raw.items():
        ev = np.array(res["usvs"]["_score"].evidence, dtype=np.float64).reshape(-1, 4)
        for i in np.unique(ev[:, 1]).astype(int):
            sel = ev[ev[:, 1] == i]
            tracks.append((int((sel[:, 3] <= MATCH_PX).sum()), int((sel[:, 3] > MATCH_PX).sum()), cname, i, sel))
    fig, ax = plt.subplots(figsize=(8, 3.8))
    picks = []
    if tracks:
        picks.append(("true echo", max(tracks, key=lambda t: (t[0] - t[1], t[0]))))
        off = max(tracks, key=lambda t: (t[1], -t[0]))
        if off[1] > 0:
            picks.append(("speckle track", off))
    for label, (_, _, cname, i, sel) in picks:
        on = sel[:, 3] <= MATCH_PX
        line, = ax.plot(sel[:, 0], sel[:, 2], "-", lw=1.0, label=f"{label}: {cname} p{i}")
        ax.plot(sel[~on, 0], sel[~on, 2], "x", ms=3, color=line.get_color())
    cfg = EvidenceConfig()
    ax.axhline(cfg.confirm_llr, color="k", ls="--", lw=0.8, label="confirm")
    ax.axhline(cfg.keep_llr, color="k", ls=":", lw=0.8, label="keep")
    _finish(plt, fig, ax, path, "confirmed state's evidence (x: more than 3 px off the echo)", "frame",
            "mean log-likelihood ratio (nepers)")


def _finish(plt, fig, ax, path: Path, title: str, xlabel: str | None = None, ylabel: str | None = None,
            grid: bool = True):
    """Title, axis labels, legend (and grid) of a one-axes figure, written as PNG."""
    ax.set_title(title)
    if xlabel:
        ax.set_xlabel(xlabel)
    if ylabel:
        ax.set_ylabel(ylabel)
    if grid:
        ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
