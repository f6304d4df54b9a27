"""``usvs bench real``: the tracker on a real PLUS recording against PLUS's own dot segmentation.

The recording (an N-wire phantom's freehand sweep, e.g. PLUS's
``fCal_Test_Calibration_3NWires_fCal2.0.igs.mha``) is tracked as ``usvs track REC --points N
--freehand`` does (automatic imaging mask, grain and seeding; a hand-held probe's motion model), and
every tracked point is compared with fCal's ``SegmentedPoints`` of the same frame (its results XML,
or the CSV :func:`write_segmented_csv` extracts from it):

- frames are matched by index (fCal's ``Frame Index`` is the recording's frame number) and the
  match is checked on their time stamps (``max_timestamp_diff_s``);
- points are matched by position in each frame (least total distance, pairs within
  :data:`MATCH_PX`); a track matched to another wire than before is an identity switch (an event);
- RMSE, p95 and bias (x, y: usvs minus PLUS, px) over the matched point-frames, per wire too, for
  the tracked estimates and for the raw detections they were updated with; the point-frames that
  differ by more than :data:`DIFFER_PX`; frames fCal could not segment (``Failed``) are counted, not
  compared; PLUS's frames beyond the recording (a trimmed copy) are left out.
"""
from __future__ import annotations

import csv
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import linear_sum_assignment

__all__ = ["Segmentation", "read_plus_segmentation", "write_segmented_csv", "compare_with_plus", "bench_real",
           "summary_line", "MATCH_PX", "DIFFER_PX", "SEGMENTED_COLUMNS"]

#: a tracked point and a PLUS dot further apart than this (px) are not the same dot
MATCH_PX = 10.0
#: point-frames whose tracked point and PLUS dot differ by more than this (px) are listed
DIFFER_PX = 2.0
#: a point reported ``confirmed`` further than this (px) from PLUS's dot is confirmed wrong (as
#: ``usvs bench track``'s ``MATCH_PX``)
CONFIRMED_WRONG_PX = 3.0
#: the differing point-frames listed at most (largest first)
MAX_LISTED = 25
#: the CSV of PLUS's segmentation (one row per frame and dot; a failed frame: one row, no dot)
SEGMENTED_COLUMNS = ["frame", "timestamp_s", "status", "wire", "x_px", "y_px"]
#: fCal's results XML: the section holding the segmentation of the calibration recording
CALIBRATION_SECTION = "CalibrationData"
#: time stamps of a frame in the recording and in the results agree to within this (s)
TIMESTAMP_TOLERANCE_S = 1e-3


@dataclass
class Segmentation:
    """PLUS's dots per frame: ``points[k]`` (n_wires, 2) px (column, row) of frame k in wire order,
    ``wires`` their names, ``timestamps[k]`` s (where known), ``failed`` the frames fCal could not
    segment."""

    points: dict
    wires: list
    timestamps: dict
    failed: list


def read_plus_segmentation(path: str | Path, section: str = CALIBRATION_SECTION) -> Segmentation:
    """fCal's segmented dots from its results XML (``ErrorReport/<section>/Frame``) or from the CSV
    :func:`write_segmented_csv` wrote (:data:`SEGMENTED_COLUMNS`)."""
    p = Path(path)
    if not p.is_file():
        raise ValueError(f"--plus-results {p}: no such file")
    if p.suffix.lower() == ".csv":
        return _read_csv(p)
    try:
        root = ET.parse(p).getroot()
    except ET.ParseError as exc:
        raise ValueError(f"--plus-results {p}: not XML ({exc})") from None
    frames = root.findall(f"ErrorReport/{section}/Frame")
    if not frames:
        raise ValueError(f"--plus-results {p}: no ErrorReport/{section}/Frame (not an fCal results file?)")
    seg = Segmentation({}, [], {}, [])
    for fr in frames:
        k = int(fr.get("Index"))
        stamp = fr.find("TrackedFrame/CustomFrameField[@Name='Timestamp']")
        if stamp is not None:
            seg.timestamps[k] = float(stamp.get("Value"))
        dots = fr.findall("SegmentedPoints/Point")
        if fr.get("SegmentationStatus") != "OK" or not dots:
            seg.failed.append(k)
            continue
        seg.wires = seg.wires or [d.get("WireName") for d in dots]
        seg.points[k] = np.array([[float(v) for v in d.get("Position").split()[:2]] for d in dots])
    return seg


def _read_csv(p: Path) -> Segmentation:
    seg = Segmentation({}, [], {}, [])
    rows: dict = {}
    with open(p, newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        if reader.fieldnames != SEGMENTED_COLUMNS:
            raise ValueError(f"--plus-results {p}: columns {reader.fieldnames}, expected {SEGMENTED_COLUMNS}")
        for r in reader:
            k = int(r["frame"])
            if r["timestamp_s"]:
                seg.timestamps[k] = float(r["timestamp_s"])
            if r["status"] != "OK":
                seg.failed.append(k)
                continue
            rows.setdefault(k, []).append((r["wire"], float(r["x_px"]), float(r["y_px"])))
    for k, dots in rows.items():
        seg.wires = seg.wires or [w for w, _, _ in dots]
        seg.points[k] = np.array([[x, y] for _, x, y in dots])
    return seg


def write_segmented_csv(seg: Segmentation, path: str | Path) -> None:
    """``seg`` as a CSV of :data:`SEGMENTED_COLUMNS` (frames in order; a failed frame one row)."""
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(SEGMENTED_COLUMNS)
        for k in sorted(set(seg.points) | set(seg.failed)):
            t = f"{seg.timestamps[k]:.6f}" if k in seg.timestamps else ""
            if k in seg.failed:
                w.writerow([k, t, "Failed", "", "", ""])
                continue
            for name, (x, y) in zip(seg.wires, seg.points[k]):
                w.writerow([k, t, "OK", name, f"{x:g}", f"{y:g}"])


def _read_tracks(path: Path, n_points: int):
    """The tracks CSV of ``usvs track``: per frame the estimates (n, 2), raw detections (n, 2) px,
    states (n,) and time stamp."""
    est, det, states, stamps = {}, {}, {}, {}
    with open(path, newline="", encoding="utf-8") as fh:
        for r in csv.DictReader(fh):
            k, i = int(r["frame"]), int(r["point"])
            est.setdefault(k, np.full((n_points, 2), np.nan))[i] = [_num(r["x_px"]), _num(r["y_px"])]
            det.setdefault(k, np.full((n_points, 2), np.nan))[i] = [_num(r["det_x_px"]), _num(r["det_y_px"])]
            states.setdefault(k, [""] * n_points)[i] = r["state"]
            if r["timestamp_s"]:
                stamps[k] = float(r["timestamp_s"])
    return est, det, states, stamps


def _num(text: str) -> float:
    return float(text) if text else float("nan")


def _match(ours: np.ndarray, theirs: np.ndarray):
    """Pairs (track, wire, distance px) of least total distance within :data:`MATCH_PX`."""
    d = np.hypot(ours[:, None, 0] - theirs[None, :, 0], ours[:, None, 1] - theirs[None, :, 1])
    d = np.where(np.isfinite(d), d, 1e9)
    rows, cols = linear_sum_assignment(d)
    return [(int(a), int(b), float(d[a, b])) for a, b in zip(rows, cols) if d[a, b] <= MATCH_PX]


def _stats(diffs: list) -> dict:
    """RMSE, p95 (px) and bias (x, y px) of a list of (dx, dy)."""
    if not diffs:
        return {"rmse_px": None, "p95_px": None, "bias_px": None, "n": 0}
    v = np.array(diffs, dtype=np.float64)
    e = np.hypot(v[:, 0], v[:, 1])
    return {"rmse_px": round(float(np.sqrt(np.mean(e**2))), 3), "p95_px": round(float(np.percentile(e, 95)), 3),
            "bias_px": [round(float(b), 3) for b in v.mean(axis=0)], "n": int(len(v))}


def compare_with_plus(est: dict, det: dict, states: dict, stamps: dict, seg: Segmentation) -> dict:
    """The comparison (see the module) of tracks (:func:`_read_tracks`) with PLUS's dots."""
    owner, switches, diffs, raw, per_wire, differ, unmatched = {}, [], [], [], {}, [], 0
    confirmed, wrong, point_frames = 0, 0, 0
    dt = [abs(stamps[k] - seg.timestamps[k]) for k in seg.points if k in stamps and k in seg.timestamps]
    frames = [k for k in sorted(seg.points) if k in est]  # PLUS's frames the recording has
    for k in frames:
        theirs = seg.points[k]
        pairs = _match(est[k], theirs)
        unmatched += len(theirs) - len(pairs)
        near = {i: dist <= CONFIRMED_WRONG_PX for i, _, dist in pairs}
        conf = [i for i, state in enumerate(states[k]) if state == "confirmed"]
        point_frames += len(states[k])
        confirmed += len(conf)
        wrong += sum(not near.get(i, False) for i in conf)
        for i, j, dist in pairs:
            if owner.setdefault(i, j) != j:
                switches.append({"frame": k, "point": i, "from_wire": seg.wires[owner[i]], "to_wire": seg.wires[j]})
                owner[i] = j
            dx, dy = est[k][i] - theirs[j]
            diffs.append((dx, dy))
            per_wire.setdefault(j, []).append((dx, dy))
            if np.all(np.isfinite(det[k][i])):
                raw.append(tuple(det[k][i] - theirs[j]))
            if dist > DIFFER_PX:
                differ.append({"frame": k, "wire": seg.wires[j], "point": i, "state": states[k][i],
                               "dx_px": round(float(dx), 2), "dy_px": round(float(dy), 2), "dist_px": round(dist, 2)})
    n_plus = sum(len(seg.points[k]) for k in frames)
    differ.sort(key=lambda d: -d["dist_px"])
    return {"plus_frames": len(frames), "plus_failed_frames": sorted(k for k in seg.failed if k in est),
            "plus_points": n_plus,
            "matched_points": n_plus - unmatched, "id_switches": len(switches), "switches": switches[:MAX_LISTED],
            "max_timestamp_diff_s": round(max(dt), 6) if dt else None,
            "tracked": _stats(diffs), "detections": _stats(raw),
            "confirmed_rate": round(confirmed / point_frames, 4) if point_frames else None,
            "confirmed_wrong_rate": round(wrong / point_frames, 4) if point_frames else None,
            "confirmed_wrong_px": CONFIRMED_WRONG_PX,
            "per_wire": {seg.wires[j]: _stats(v) for j, v in sorted(per_wire.items())},
            "differ_count": len(differ), "differ_px": DIFFER_PX, "differ": differ[:MAX_LISTED]}


def bench_real(recording: str, plus_results: str, n_points: int | None = None, report: str | None = None,
               progress=None, section: str = CALIBRATION_SECTION) -> dict:
    """Track ``recording`` (every frame; ``n_points``: default PLUS's dots per frame) as ``usvs track
    --freehand`` does and compare with ``plus_results`` (:func:`compare_with_plus`; ``section``: the
    results XML's part for this recording).  ``report``:
    a folder for ``tracks.csv``, ``real.json``, ``frame.png`` and ``errors.png``."""
    from usvs.pipeline.io.jsonout import json_text
    from usvs.pipeline.io.sources import open_source
    from usvs.pipeline.io.tracks import TrackWriter, run_tracking
    from usvs.pipeline.vision.detect import DetectorConfig
    from usvs.pipeline.vision.mask import mask_for_source
    from usvs.pipeline.vision.tracker import Tracker, freehand_config

    seg = read_plus_segmentation(plus_results, section)
    n = n_points or len(seg.wires)
    src = open_source(recording)
    if src.kind != "plus":
        raise ValueError(f"--recording {recording}: not a PLUS sequence (.igs.mha, .seq.mha, .mhd, .nrrd)")
    src, mask = mask_for_source(src, "auto")
    if progress is not None and src.count:
        progress.total = src.count
    tracker = Tracker(freehand_config(n))
    with tempfile.TemporaryDirectory(prefix="usvs-bench-real-") as scratch:
        out_dir = Path(report) if report else Path(scratch)
        out_dir.mkdir(parents=True, exist_ok=True)
        writer = TrackWriter(out_dir / "tracks.csv")
        try:
            res = run_tracking(src, tracker, DetectorConfig(), writer, "skip", None, progress,
                               mask=None if mask is None else mask.inside)
        finally:
            writer.close()
        tracks = _read_tracks(out_dir / "tracks.csv", n)
    out = {"recording": str(recording), "plus_results": str(plus_results), "frames": res.frames, "points": n,
           "fps": round(res.frames / res.track_seconds, 1) if res.track_seconds > 0 else None,
           "ms_per_frame": round(1e3 * res.track_seconds / max(res.frames, 1), 2),
           "mask": None if mask is None else mask.summary(),
           "states": {str(k): v for k, v in sorted(res.states.items())}} | compare_with_plus(*tracks, seg)
    if report:
        from usvs.pipeline.bench.real_plots import plot_errors, plot_frame

        (out_dir / "real.json").write_text(json_text(out) + "\n", encoding="utf-8")
        plot_frame(recording, tracks, seg, out, out_dir / "frame.png")
        plot_errors(tracks, seg, out_dir / "errors.png")
        out["report"] = str(out_dir)
    return out


def summary_line(out: dict) -> str:
    """The bench's one-paragraph human summary."""
    t, d = out["tracked"], out["detections"]
    return (f"{out['frames']} frames, {out['points']} points at {out['fps']} frames/s "
            f"({out['ms_per_frame']} ms/frame): "
            f"{out['matched_points']}/{out['plus_points']} of PLUS's dots matched within {MATCH_PX:g} px, "
            f"{out['id_switches']} identity switches; tracked vs PLUS RMSE {t['rmse_px']} px, p95 {t['p95_px']} px, "
            f"bias {t['bias_px']} px (detections: RMSE {d['rmse_px']} px, bias {d['bias_px']} px); "
            f"{out['differ_count']} point-frames differ by > {DIFFER_PX:g} px; confirmed "
            f"{_percent(out['confirmed_rate'])} of point-frames, {_percent(out['confirmed_wrong_rate'])} "
            f"confirmed > {CONFIRMED_WRONG_PX:g} px from PLUS's dot; PLUS failed on "
            f"{len(out['plus_failed_frames'])} frames")


def _percent(rate: float | None) -> str:
    return "n/a" if rate is None else f"{100.0 * rate:.1f} %"
