"""Echoes smeared along a convex array's arc: the polar peak fit, one detection per arc, the apex
of a sector cut by the frame (usvs's renderer, the convex conditions of ``usvs bench track``)."""
import dataclasses

import cv2
import numpy as np
from usvs.pipeline.bench import track as bt
from usvs.pipeline.vision.detect import Detection, DetectorConfig, _one_arc, detect_blobs, estimate_arc_grain, estimate_grain_px
from usvs.pipeline.vision.mask import sector_apex

#: the convex bench condition's wires, 25 degrees either side of the axis
CONVEX = next(c for c in bt.CONDITIONS if c.name == "convex")


def _arc_split(apex, tx, ty, x, y):
    """Error (px) of (x, y) from the truth (tx, ty): along the arc (positive away from the axis) and
    across it (along the beam)."""
    t = np.arctan2(tx - apex[0], ty - apex[1])
    dx, dy = x - tx, y - ty
    return (dx * np.cos(t) - dy * np.sin(t)) * np.sign(t), dx * np.sin(t) + dy * np.cos(t)


def _frames(cond, n, step=4, cache=bt._RENDERERS):
    """``n`` frames of ``cond`` (every ``step``-th of its motion), its apex and grains (the
    calibrated renderer kept in ``cache``: the bench's, once per process)."""
    r = bt._renderer(cond, cache)
    apex = bt._apex_px(cond)
    frames = [r.render(bt._pose(cond, k * step), k * step) for k in range(n)]
    return frames, apex, estimate_grain_px(frames[0].image), estimate_arc_grain(frames[0].image, apex)


def _on_arc(dets, apex, t, along_px):
    """The detections on truth point ``t``'s arc: within 4 px of its range, ``along_px`` along it
    (as (along, across) errors)."""
    out = [_arc_split(apex, t.echo_x_px, t.echo_y_px, d.x, d.y) for d in dets]
    return [(a, c) for a, c in out if abs(c) < 4 and abs(a) < along_px]


def test_the_polar_peak_fit_centres_a_speckled_arc_better_than_the_plain_one():
    """A 20 dB wire in speckle 25 degrees off axis (sigma_theta 0.022 rad: 12 px along the arc):
    the plain (Cartesian) peak fit's error along the arc is mostly the speckle's pull over a window
    that is a Cartesian grain wide; fitted in polar coordinates over half the arc's own grain it
    falls by a third or more (measured 1.24 -> 0.78 px RMS over 2 seeds x 2 angles x 4 frames),
    across the arc it stays ~0.1 px."""
    frames, apex, grain, arc_grain = _frames(CONVEX, 6)
    errs = {}
    for name, cfg in (("plain", DetectorConfig()), ("polar", DetectorConfig(apex_px=apex, arc_grain=arc_grain))):
        e = []
        for fr in frames:
            regions = [(t.echo_x_px - 15, t.echo_y_px - 15, t.echo_x_px + 16, t.echo_y_px + 16) for t in fr.truth]
            dets = detect_blobs(fr.image, cfg, grain, regions)
            for t in fr.truth:
                near = _on_arc(dets, apex, t, 3.0)
                e.append(min(near, key=lambda ac: np.hypot(*ac)) if near else (3.0, 3.0))
        errs[name] = np.array(e)
    rms = {k: np.sqrt(np.mean(v**2, axis=0)) for k, v in errs.items()}
    assert rms["polar"][0] < 0.75 * rms["plain"][0]
    assert rms["polar"][1] < 0.3


def test_a_long_arc_gives_one_detection_on_it_and_two_wires_at_one_depth_stay_two(monkeypatch):
    """A 2 mm aperture (sigma_theta 0.062 rad: 35 px along the arc at the wires' range), 30 dB:
    the plain detector splits each wire's arc into several blobs up to 34 px apart along it and
    none need be on the wire; with the apex each wire gives one detection within 2.5 px of it.
    Wires 14 and 11 degrees apart at one depth (3.9 and 3.1 arc sigmas) stay two."""
    monkeypatch.setattr(bt, "_CONVEX_PROBE", dataclasses.replace(bt._CONVEX_PROBE, aperture_m=2e-3))
    for off_axis in (7.0, 5.5):
        cond = dataclasses.replace(CONVEX, contrast_db=30.0, off_axis_deg=off_axis)
        frames, apex, grain, arc_grain = _frames(cond, 2, step=3, cache={})  # not the bench's: another probe
        assert 30.0 < arc_grain[0] * 555 < 45.0  # the arc's grain measured (px at the wires' range)
        for fr in frames:
            plain = detect_blobs(fr.image, DetectorConfig(), grain)
            polar = detect_blobs(fr.image, DetectorConfig(apex_px=apex, arc_grain=arc_grain), grain)
            for t in fr.truth:
                if off_axis == 7.0:
                    pieces = _on_arc(plain, apex, t, 50.0)
                    assert len(pieces) > 1 or min(abs(a) for a, _ in pieces) > 2.5
                ours = _on_arc(polar, apex, t, 50.0)
                assert len(ours) == 1 and np.hypot(*ours[0]) < 2.5 + (off_axis < 6.0)


def _det(x, y, contrast_db=20.0):
    return Detection(x, y, np.eye(2), contrast_db, 10, False)


def test_two_maxima_are_one_arc_only_along_it_and_without_a_valley_between():
    """:func:`_one_arc` on a drawn arc of radius 200 px about (100, -100): maxima 20 px apart along
    it with a 1 dB dip between are one echo; with a 10 dB valley (two wires) or 5 px apart in range,
    two."""
    cfg = DetectorConfig(apex_px=(100.0, -100.0), arc_grain=(0.06, 1.0))
    yy, xx = np.mgrid[0:200, 0:200].astype(np.float64)
    r, t = np.hypot(xx - 100, yy + 100), np.arctan2(xx - 100, yy + 100)
    per_db = 255.0 / cfg.dynamic_range_db
    ridge = np.exp(-0.5 * ((r - 200.0) / 2.0) ** 2)
    a, b = _det(100 + 200 * np.sin(-0.05), -100 + 200 * np.cos(-0.05)), _det(100 + 200 * np.sin(0.05), -100 + 200 * np.cos(0.05))
    for dip_db, one in ((1.0, True), (10.0, False)):
        s = 100.0 + ridge * (80.0 - dip_db * per_db * np.exp(-0.5 * (t / 0.01) ** 2))
        assert _one_arc(s.astype(np.float32), a, b, cfg) is one
    s = (100.0 + 80.0 * ridge).astype(np.float32)
    far = _det(100 + 205 * np.sin(0.05), -100 + 205 * np.cos(0.05))
    assert _one_arc(s, a, b, cfg) and not _one_arc(s, a, far, cfg)


def test_the_apex_of_a_sector_cut_by_the_frames_sides():
    """The convex bench frame's 75 degree sector runs off the frame's sides and bottom (its far arc
    unseen): its apex from the two visible sides, within 0.5 px of the probe's (360, -267.17); the
    same outline drawn by scattered echoes only (a water tank's hull: chords, no sector edge) gives
    none, nor does a rectangle cut by the sides."""
    frame = bt._renderer(CONVEX, bt._RENDERERS).render(bt._pose(CONVEX, 0), 0)
    apex = sector_apex(frame.image > 0)
    true = bt._apex_px(CONVEX)
    assert apex is not None and np.hypot(apex[0] - true[0], apex[1] - true[1]) < 0.5
    outline = np.array([[0, 575], [0, 202], [155, 0], [565, 0], [719, 201], [719, 575]], np.int32)
    filled = np.zeros((576, 720), np.uint8)
    cv2.fillConvexPoly(filled, outline, 1)
    assert sector_apex(filled > 0) is not None
    dots = np.zeros((576, 720), np.uint8)
    for x, y in outline:
        cv2.circle(dots, (int(x), int(y)), 3, 1, -1)
    assert sector_apex(dots > 0) is None
    assert sector_apex(np.pad(np.ones((500, 720), bool), ((0, 76), (0, 0)))) is None


def test_the_apex_of_a_sector_wider_than_the_frame_from_its_far_arc():
    """A 160 degree sector about (240, -100.5) px, ranges 150-400 px, in a 480 x 360 frame: its
    straight sides never enter the frame, its far arc crosses it from side to side: the apex is the
    arc's centre (measured 0.24 px off: the lowest pixel per column lies inside the arc).  A
    rectangle spanning the frame (a straight bottom) and scattered dots touching both sides give
    none."""
    yy, xx = np.mgrid[0:360, 0:480]
    r, t = np.hypot(xx - 240, yy + 100.5), np.degrees(np.arctan2(xx - 240, yy + 100.5))
    apex = sector_apex((r >= 150) & (r <= 400) & (np.abs(t) < 80))
    assert apex is not None and np.hypot(apex[0] - 240.0, apex[1] + 100.5) < 0.5
    rect = np.zeros((360, 480), bool)
    rect[:300] = True
    assert sector_apex(rect) is None
    rng = np.random.default_rng(0)
    dots = np.zeros((360, 480), bool)
    for x, y in zip(rng.integers(0, 480, 40), rng.integers(0, 300, 40)):
        dots[max(y - 2, 0):y + 3, max(x - 2, 0):x + 3] = True
    dots[150:155, :5] = dots[150:155, -5:] = True
    assert sector_apex(dots) is None

