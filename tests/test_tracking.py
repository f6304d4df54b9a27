import csv
import json

import cv2
import numpy as np
import pytest

from usvs.pipeline.cli import main
from usvs.pipeline.vision.detect import Detection, DetectorConfig, detect_blobs, estimate_grain_px
from usvs.pipeline.vision.tracker import Tracker, TrackerConfig
from usvs.render import Renderer


def _gaussian_blob_image(centres, sigma=(1.5, 1.0), shape=(200, 240), seed=0, level=200, bg=40):
    rng = np.random.default_rng(seed)
    img = rng.normal(bg, 6, shape)
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    for cx, cy in centres:
        img = np.maximum(img, bg + (level - bg) * np.exp(-0.5 * (((xx - cx) / sigma[0]) ** 2 + ((yy - cy) / sigma[1]) ** 2)))
    return np.clip(img, 0, 255).astype(np.uint8)


def _det(x, y, var=0.01):
    return Detection(x, y, np.eye(2) * var, 20.0, 10, False)


def test_subpixel_centres_of_synthetic_blobs():
    rng = np.random.default_rng(3)
    errs = []
    for k in range(20):
        c = [(60 + rng.uniform(0, 1), 80 + rng.uniform(0, 1)), (170 + rng.uniform(0, 1), 120 + rng.uniform(0, 1))]
        dets = detect_blobs(_gaussian_blob_image(c, seed=k), DetectorConfig(), (1.0, 1.0))
        assert len(dets) >= 2
        for cx, cy in c:
            d = min(dets, key=lambda d: (d.x - cx) ** 2 + (d.y - cy) ** 2)
            errs.append(np.hypot(d.x - cx, d.y - cy))
    assert np.sqrt(np.mean(np.square(errs))) < 0.15


def test_detector_rejects_bad_input():
    with pytest.raises(ValueError, match="2-D grayscale"):
        detect_blobs(np.zeros((10, 10, 3), np.uint8))
    with pytest.raises(ValueError, match="8-bit"):
        detect_blobs(np.zeros((10, 10), np.uint16))
    assert detect_blobs(np.full((64, 64), 30, np.uint8)) == []


@pytest.mark.parametrize("pixel_m", [0.1e-3, 0.15e-3])
def test_grain_estimate_follows_the_psf(pixel_m):
    from usvs.render import Medium, Probe, Scene, pose_from_rxyz_deg

    probe = Probe(width_px=512, height_px=512, pixel_size_m=(pixel_m, pixel_m), noise_db=-300, tgc_db_cm_mhz=0)
    r = Renderer(probe, Scene("tissue", Medium("tissue", 0.0, 0.0, (), 1.0, 3)))
    gx, gy = estimate_grain_px(r.render(pose_from_rxyz_deg([0.01, 0.02, 0.03], [10, 20, 30]), 0).image)
    assert gx == pytest.approx(probe.lateral_fwhm_m / 2.3548 / pixel_m, rel=0.25)
    assert gy == pytest.approx(probe.axial_fwhm_m / 2.3548 / pixel_m, rel=0.25)


def test_kalman_has_no_lag_on_constant_velocity():
    tr = Tracker(TrackerConfig(n_points=1))
    rng = np.random.default_rng(0)
    lags = []
    for k in range(80):
        x, y = 100 + 1.7 * k, 50 + 0.8 * k
        est = tr.update([_det(x + rng.normal(0, 0.1), y + rng.normal(0, 0.1))])[0]
        if k > 30:
            lags.append(((x - est.x) / 1.7))  # along-track lag in frames
    assert est.state == "confirmed"
    assert abs(np.mean(lags)) < 0.1


def test_tracker_states_coast_lose_and_reacquire():
    tr = Tracker(TrackerConfig(n_points=1, max_coast=3))
    for k in range(5):
        assert tr.update([_det(50.0 + k, 60.0)])[0].state == ("confirmed" if k >= 2 else "tentative")
    covs = []
    states = []
    for k in range(5):
        e = tr.update([])[0]
        states.append(e.state)
        covs.append(e.cov[0, 0])
    assert states == ["coasting", "coasting", "coasting", "lost", "lost"]
    assert covs[0] < covs[1] < covs[2]  # prediction only: covariance grows
    e = tr.update([_det(57.0, 60.5)])[0]
    assert e.state in ("tentative", "confirmed") and abs(e.x - 57.0) < 1.0


def test_identities_survive_a_crossing_and_merge_is_reported():
    tr = Tracker(TrackerConfig(n_points=2), seeds=[(20.0, 50.0), (80.0, 50.0)])
    states = []
    for k in range(61):
        a, b = 20.0 + k, 80.0 - k  # they meet at k = 30
        dets = [_det(a, 50.0), _det(b, 50.0)] if abs(a - b) > 3.0 else [_det(0.5 * (a + b), 50.0)]
        est = tr.update(dets)
        states.append((est[0].state, est[1].state))
        if est[0].state == "merged":
            assert abs(a - b) < TrackerConfig().merge_px + 2.0  # only when they cannot be told apart
        elif k > 3:
            assert abs(est[0].x - a) < 1.0 and abs(est[1].x - b) < 1.0, (k, est[0].x, est[1].x)
    assert ("merged", "merged") in states
    assert abs(est[0].x - 80.0) < 1.0 and abs(est[1].x - 20.0) < 1.0  # point 0 crossed to the right


def test_a_long_merge_keeps_the_gates_a_blob_wide_and_ignores_clutter():
    """Two points merged for many frames (a slow crossing): the blob measures the pair, so the
    gates do not grow; bright clutter 40 px away is not taken when they separate (it used to be:
    the gates had grown to 129 px)."""
    tr = Tracker(TrackerConfig(n_points=2), seeds=[(40.0, 50.0), (60.0, 50.0)])
    clutter = Detection(100.0, 90.0, np.eye(2) * 0.01, 25.0, 10, False)
    for k in range(81):
        a, b = 40.0 + 0.25 * k, 60.0 - 0.25 * k  # they meet at k = 40 and stay within 5 px for ~20 frames
        dets = [_det(a, 50.0), _det(b, 50.0)] if abs(a - b) > 3.0 else [_det(0.5 * (a + b), 50.0)]
        est = tr.update(dets + ([clutter] if k > 30 else []))
        if est[0].state == "merged":
            assert all(np.sqrt(e.cov[0, 0]) < 4.0 for e in est)  # a blob wide, not growing
    assert [e.state for e in est] == ["confirmed", "confirmed"]
    assert abs(est[0].x - 60.0) < 1.0 and abs(est[1].x - 40.0) < 1.0  # crossed, each on its side


def test_a_coasting_point_does_not_jump_onto_clutter():
    """After its blob fades, a point coasts: in a gate crowded with blobs, none far from the
    prediction is taken (likelier clutter than the point); its own blob, back, is taken."""
    tr = Tracker(TrackerConfig(n_points=1), seeds=[(100.0, 100.0)])
    for k in range(6):
        tr.update([_det(100.0, 100.0)])
    clutter = [Detection(100.0 + dx, 100.0 + dy, np.eye(2) * 0.01, 20.0, 10, False)
               for dx, dy in ((9, 7), (-10, 8), (11, -9), (-8, -10))]
    states = [tr.update(clutter)[0].state for _ in range(4)]
    assert states == ["coasting"] * 4
    est = tr.update(clutter + [_det(100.2, 99.9)])[0]
    assert est.state == "confirmed" and abs(est.x - 100.2) < 0.5


def test_a_blob_another_point_takes_is_not_clutter_to_a_coasting_one():
    """A point coasts beside a confirmed one until the neighbour's blob enters its grown gate: that
    blob is the other point's, not clutter, so the coasting point takes its own blob back where a
    lone blob would be taken (it used to count the neighbour's blob as clutter and keep coasting);
    its velocity restarts (the jump back is no speed)."""
    import copy

    tr = Tracker(TrackerConfig(n_points=2), seeds=[(100.0, 100.0), (112.0, 100.0)])
    for _ in range(6):
        tr.update([_det(100.0, 100.0), _det(112.0, 100.0)])

    def next_gate():  # point 2's predicted position and innovation covariance inverse next frame
        kf = copy.deepcopy(tr.tracks[1].kf)
        kf.predict()
        return kf.x[:2], np.linalg.inv(kf.P[:2, :2] + np.eye(2) * 0.01)

    for _ in range(40):  # coast until the neighbour's blob is inside point 2's gate next frame
        x, inv = next_gate()
        nu = np.array([100.0, 100.0]) - x
        if nu @ inv @ nu < 13.8:
            break
        assert [e.state for e in tr.update([_det(100.0, 100.0)])] == ["confirmed", "coasting"]
    else:
        raise AssertionError("the coasting gate never grew")
    d = np.sqrt(3.2 / inv[1, 1])  # m2 = 3.2 along y: a lone blob there is taken, one of two would not be
    est = tr.update([_det(100.0, 100.0), _det(x[0], x[1] + d)])
    assert [e.state for e in est] == ["confirmed", "confirmed"]
    assert abs(est[1].y - (x[1] + d)) < 0.5 and np.allclose(tr.tracks[1].kf.x[2:], 0.0)


def test_a_lost_point_reacquires_only_an_unambiguous_blob():
    tr = Tracker(TrackerConfig(n_points=1, max_coast=2), seeds=[(100.0, 100.0)])
    for k in range(4):
        tr.update([_det(100.0, 100.0)])
    for k in range(4):
        assert tr.update([])[0].state in ("coasting", "lost")
    two = [_det(120.0, 100.0), _det(80.0, 110.0)]
    assert tr.update(two)[0].state == "lost"  # two blobs within reach: which one is a guess
    est = tr.update([_det(112.0, 104.0)])[0]
    assert est.state != "lost" and abs(est.x - 112.0) < 1.0


def test_the_blob_nearest_a_prediction_is_a_candidate_among_brighter_ones():
    # a faint blob at the window's centre, three bright ones around it: the faint one is found too
    img = _gaussian_blob_image([(120, 100)], level=110, seed=4)
    bright = _gaussian_blob_image([(104, 88), (136, 112), (104, 114)], level=230, seed=5)
    img = np.maximum(img, bright)
    dets = detect_blobs(img, DetectorConfig(max_per_gate=2), (1.0, 1.0), regions=[(96, 80, 145, 121)])
    assert any(abs(d.x - 120) < 0.5 and abs(d.y - 100) < 0.5 for d in dets)
    assert sum(d.contrast_db > 15 for d in dets) == 2  # and the two strongest


def test_overlapping_search_windows_share_one_pass():
    from usvs.pipeline.vision.detect import _overlapping

    wins = [((10, 10, 20, 20), (0, 0, 40, 40)), ((30, 10, 40, 20), (20, 0, 60, 40)), ((200, 10, 210, 20), (180, 0, 230, 40))]
    groups = _overlapping(wins)
    assert sorted(len(g) for g in groups) == [1, 2]
    # two blobs whose windows' crops overlap: each is found in its own window, as when alone
    c = [(60.3, 80.6), (92.7, 84.2)]
    img = _gaussian_blob_image(c, seed=9)
    both = detect_blobs(img, DetectorConfig(), (1.0, 1.0), regions=[(50, 70, 71, 91), (82, 74, 103, 95)])
    for (cx, cy), region in zip(c, [(50, 70, 71, 91), (82, 74, 103, 95)]):
        alone = detect_blobs(img, DetectorConfig(), (1.0, 1.0), regions=[region])
        d = min(both, key=lambda d: (d.x - cx) ** 2 + (d.y - cy) ** 2)
        assert np.hypot(d.x - cx, d.y - cy) < 0.15
        assert min(np.hypot(a.x - d.x, a.y - d.y) for a in alone) < 1e-6


def test_seeds_are_checked():
    with pytest.raises(ValueError, match="seeds"):
        Tracker(TrackerConfig(n_points=2), seeds=[(1.0, 2.0)])


def _rows(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def test_track_rendered_strings_end_to_end(tmp_path, capsys):
    seq = tmp_path / "seq"
    assert main(["render", "--frames", "40", "--out", str(seq), "--no-progress"]) == 0
    capsys.readouterr()
    out = tmp_path / "t.csv"
    assert main(["track", str(seq), "--out", str(out), "--rrd", str(tmp_path / "t.rrd"), "--json", "--no-progress"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["id_switches"] == 0
    assert res["rmse_px"] < 0.35
    rows = _rows(out)
    assert len(rows) == 80 and rows[0].keys() >= {"frame", "point", "x_px", "y_px", "var_x_px2", "state", "det_x_px"}
    assert sum(r["state"] == "confirmed" for r in rows) >= 70


def test_track_rendered_jaws_with_the_metal_option(tmp_path, capsys):
    """The instrument scene (jaws with comet tails in heart-wall tissue) end to end: with --metal the
    tracked points sit on the proximal echoes; a usvs sequence of metal jaws turns it on by itself."""
    seq = tmp_path / "jaws"
    assert main(["render", "--scene", "instrument", "--frames", "30", "--out", str(seq), "--no-progress"]) == 0
    capsys.readouterr()
    rmse, used = {}, {}
    for flag in ("--metal", "--no-metal", None):
        args = ["track", str(seq), "--out", str(tmp_path / "j.csv"), "--json", "--no-progress"]
        assert main(args + ([flag] if flag else [])) == 0
        res = json.loads(capsys.readouterr().out)
        assert res["id_switches"] == 0
        rmse[flag], used[flag] = res["rmse_px"], res["metal_echoes"]
    assert used == {"--metal": True, "--no-metal": False, None: True}
    assert rmse["--metal"] < 0.5 and rmse["--metal"] < rmse["--no-metal"] and rmse[None] == rmse["--metal"]
    # the heart moves the jaws faster than a small process noise allows: --accel sets it
    coasting = {}
    for accel in ("0.1", "2.0"):
        out = tmp_path / f"j{accel}.csv"
        assert main(["track", str(seq), "--out", str(out), "--no-progress", "--metal", "--accel", accel]) == 0
        coasting[accel] = sum(r["state"] in ("coasting", "lost") for r in _rows(out))
    assert coasting["2.0"] < coasting["0.1"]
    for option in (["--accel", "0"], ["--grain", "0", "1"]):  # argparse refuses them before anything runs
        with pytest.raises(SystemExit):
            main(["track", str(seq), "--out", str(out), "--no-progress", *option])
        assert f"argument {option[0]}: must be a finite number > 0, got 0" in capsys.readouterr().err
    for grain in ([], ["--grain", "2", "1"]):  # a seed no frame can hold: one line naming it, nothing tracked
        args = ["track", str(seq), "--out", str(out), "--no-progress", "--seed", "900,100", "--seed", "300,200"]
        assert main(args + grain) == 2
        assert "seed 900,100: outside the 720 x 576 image (frame 0: frame_000000.png)" in capsys.readouterr().err


def test_track_folder_with_a_corrupt_frame(tmp_path, capsys):
    folder = tmp_path / "frames"
    folder.mkdir()
    for k in range(6):
        img = _gaussian_blob_image([(60 + k, 80), (170 - k, 120)], seed=k)
        cv2.imwrite(str(folder / f"img{k + 1}.png"), img)  # natural sort: img1 ... img6 (not img10 first)
    (folder / "img3.png").write_bytes(b"not a png")
    out = tmp_path / "t.csv"
    code = main(["track", str(folder), "--out", str(out), "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "img3.png" in err and err.count("\n") == 0
    assert {r["frame"] for r in _rows(out)} == {"0", "1"}  # frames before the failure are kept
    assert main(["track", str(folder), "--out", str(out), "--on-error", "skip", "--json", "--no-progress"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["missing_frames"] == 1
    rows = _rows(out)
    assert [r["state"] for r in rows if r["frame"] == "2"] == ["missing", "missing"]
    assert len(rows) == 12


def test_track_rejects_mismatched_frame_size_and_bad_inputs(tmp_path, capsys):
    folder = tmp_path / "f"
    folder.mkdir()
    cv2.imwrite(str(folder / "a.png"), _gaussian_blob_image([(60, 80), (170, 120)]))
    cv2.imwrite(str(folder / "b.png"), np.zeros((50, 50), np.uint8))
    assert main(["track", str(folder), "--out", str(tmp_path / "x.csv"), "--no-progress"]) == 2
    assert "b.png" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["track", str(empty), "--out", str(tmp_path / "x.csv")]) == 2
    assert "no PNG" in capsys.readouterr().err
    assert main(["track", str(tmp_path / "nope"), "--out", str(tmp_path / "x.csv")]) == 2
    assert "no such file" in capsys.readouterr().err
    txt = tmp_path / "notes.txt"
    txt.write_text("hello")
    assert main(["track", str(txt), "--out", str(tmp_path / "x.csv")]) == 2
    assert "not a folder of frames" in capsys.readouterr().err
    assert main(["track", str(folder), "--out", str(tmp_path / "x.csv"), "--seed", "1,2"]) == 2
    assert "one per point" in capsys.readouterr().err


def test_track_multipage_tiff_and_video(tmp_path, capsys):
    frames = [_gaussian_blob_image([(60 + k, 80), (170 - k, 120)], seed=k) for k in range(8)]
    tif = tmp_path / "cine.tif"
    assert cv2.imwritemulti(str(tif), frames)
    assert main(["track", str(tif), "--out", str(tmp_path / "a.csv"), "--json", "--no-progress"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["kind"] == "tiff" and res["frames"] == 8
    rows = _rows(tmp_path / "a.csv")
    last = [r for r in rows if r["frame"] == "7"]
    assert abs(float(last[0]["x_px"]) - 67) < 1.0 and abs(float(last[1]["x_px"]) - 163) < 1.0
    vid = tmp_path / "cine.avi"
    w = cv2.VideoWriter(str(vid), cv2.VideoWriter_fourcc(*"MJPG"), 10, (240, 200), False)
    for f in frames:
        w.write(f)
    w.release()
    assert main(["track", str(vid), "--out", str(tmp_path / "b.csv"), "--json", "--no-progress"]) == 0
    assert json.loads(capsys.readouterr().out)["frames"] == 8


def test_bench_track_report_and_json(tmp_path, capsys):
    report = tmp_path / "rep"
    assert main(["bench", "track", "--frames", "12", "--conditions", "default", "separation-8px", "--report",
                 str(report), "--json", "--no-progress"]) == 0
    res = json.loads(capsys.readouterr().out)
    for key in ("rmse_px", "p95_px", "detection_rate", "id_switches", "fps", "baseline_rmse_px", "conditions",
                "cpu_steal_fraction", "confirmed_wrong_rate"):
        assert key in res
    assert res["confirmed_wrong_rate"] == 0.0 and all(0.0 <= r["confirmed_wrong_rate"] <= 1.0 for r in res["conditions"])
    names = {(r["condition"], r["tracker"]) for r in res["conditions"]}
    assert names == {(c, t) for c in ("default", "separation-8px") for t in ("usvs", "usvs-raw", "simpleblob")}
    assert res["rmse_px"] < 0.5 and res["detection_rate"] > 0.9
    assert res["baseline_rmse_px"] > 2 * res["rmse_px"]
    for name in ("track_bench.md", "track_bench.json", "error_cdf.png", "trajectories.png", "error_over_time.png",
                 "evidence.png"):
        assert (report / name).stat().st_size > 0
    assert main(["bench", "track", "--conditions", "nosuch", "--frames", "2"]) == 2
    assert "unknown condition" in capsys.readouterr().err


def _write_us_dicom(path, frames, delta_cm=(0.015, 0.015)):
    """A US cine with one 2-D tissue region of ``delta_cm`` (cm per pixel) (tests/test_dicom_us.py)."""
    from test_dicom_us import _region, write_cine

    write_cine(path, frames, regions=[_region(1, 1, 3, 3, *delta_cm)])


def test_track_dicom_cine_with_region_calibration(tmp_path, capsys):
    frames = [_gaussian_blob_image([(60 + k, 80), (170 - k, 120)], seed=k) for k in range(6)]
    dcm = tmp_path / "cine.dcm"
    _write_us_dicom(dcm, frames)
    out = tmp_path / "d.csv"
    assert main(["track", str(dcm), "--out", str(out), "--json", "--no-progress"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["kind"] == "dicom" and res["frames"] == 6
    rows = _rows(out)
    last = [r for r in rows if r["frame"] == "5"]
    assert abs(float(last[0]["x_px"]) - 65) < 1.0
    # pixel spacing from the ultrasound region calibration: 0.015 cm = 0.15 mm per pixel
    assert float(last[0]["x_mm"]) == pytest.approx(float(last[0]["x_px"]) * 0.15, abs=1e-4)  # CSV: 4 decimals
    bad = tmp_path / "broken.dcm"
    bad.write_bytes(b"\0" * 128 + b"DICM" + b"garbage")
    assert main(["track", str(bad), "--out", str(out)]) == 2
    assert "not a readable DICOM" in capsys.readouterr().err


def test_sector_border_is_not_a_blob():
    # a convex scan: tissue-like noise inside a sector, black outside.  Near the border the local
    # background window is half black: the border must not make the tissue beside it look like
    # blobs (a naive local median does: 17x the interior density of maxima, up to 30 dB)
    rng = np.random.default_rng(2)
    img = np.clip(rng.normal(120, 25, (300, 400)), 1, 255).astype(np.uint8)
    yy, xx = np.mgrid[:300, :400]
    inside = (np.abs(np.arctan2(xx - 200, yy + 40)) < 0.6) & (np.hypot(xx - 200, yy + 40) < 330)
    img[~inside] = 0
    dets = detect_blobs(img, DetectorConfig(max_candidates=200), (1.0, 1.0))
    edge = cv2.dilate((~inside).astype(np.uint8), np.ones((15, 15), np.uint8)).astype(bool) & inside
    interior = inside & ~edge
    assert not any(not inside[int(round(d.y)), int(round(d.x))] for d in dets)
    on_edge = [d for d in dets if edge[int(round(d.y)), int(round(d.x))]]
    within = [d for d in dets if interior[int(round(d.y)), int(round(d.x))]]
    assert within  # the noise's own maxima, the reference
    assert len(on_edge) / edge.sum() <= 3.0 * len(within) / interior.sum()
    assert max((d.contrast_db for d in on_edge), default=0.0) <= max(d.contrast_db for d in within) + 1.0


def test_a_metal_jaw_is_located_at_its_first_echo_not_down_its_tail():
    """Two metal jaws in water with reverberation tails: told the features are metal, the detector
    puts each at its first echo (by its leading edge); a centroid is pulled down the tail."""
    import pinocchio as pin

    from usvs.render import Line, Probe, Scene, water
    from usvs.render.scene import Reflector

    probe = Probe(width_px=320, height_px=320, pixel_size_m=(1.5e-4, 1.5e-4), center_frequency_hz=5e6,
                  fractional_bandwidth=0.6, f_number=2.0, elevation_fwhm_m=2.5e-3, tgc_db_cm_mhz=0.0,
                  noise_db=-200.0, gain_db=-8.0)
    jaws = tuple(Reflector(Line(p, d, f"j{i}"), "jaw", 25.0, 1e-3, metal=True)
                 for i, (p, d) in enumerate((([-0.003, 0, 0], [0.05, 0.1, 1.0]), ([0.003, 0, 0], [-0.05, 0.1, 1.0]))))
    r = Renderer(probe, Scene("jaws", water(), jaws))
    dy = {True: [], False: []}
    for k in range(8):
        f = r.render(pin.SE3(np.eye(3), -np.array([0.3e-4 * k, 0.6e-4 * k, 0.0])), k)
        for t in f.truth:
            win = [(t.echo_x_px - 12, t.echo_y_px - 12, t.echo_x_px + 13, t.echo_y_px + 13)]
            for metal in (True, False):
                dets = detect_blobs(f.image, DetectorConfig(metal_echoes=metal), (1.8, 0.7), win)
                d = min(dets, key=lambda d: np.hypot(d.x - t.echo_x_px, d.y - t.echo_y_px))
                dy[metal].append(d.y - t.echo_y_px)
    assert np.max(np.abs(dy[True])) < 0.5
    assert abs(np.mean(dy[True])) < np.mean(dy[False]) - 0.2  # the tail's pull, removed


def test_low_contrast_blobs_report_the_speckle_pull_in_their_covariance():
    """At 10 dB over the speckle the speckle under an echo pulls its centroid by up to a grain: the
    detection's covariance says so (error / claimed sigma between 0.5 and 2 on both axes), so
    that the Kalman filter does not take the pull for motion."""
    from usvs.pipeline.bench.track import CONDITIONS, _calibrated_renderer, _pose

    cond = next(c for c in CONDITIONS if c.name == "contrast-10dB")
    r = _calibrated_renderer(cond)
    err, var = [], []
    for k in range(0, 60, 2):
        f = r.render(_pose(cond, k), k)
        for t in f.truth:
            win = [(t.echo_x_px - 16, t.echo_y_px - 16, t.echo_x_px + 17, t.echo_y_px + 17)]
            dets = detect_blobs(f.image, DetectorConfig(), (1.8, 0.68), win)
            d = min(dets, key=lambda d: np.hypot(d.x - t.echo_x_px, d.y - t.echo_y_px), default=None)
            if d is not None and np.hypot(d.x - t.echo_x_px, d.y - t.echo_y_px) < 4.0:
                err.append((d.x - t.echo_x_px, d.y - t.echo_y_px))
                var.append(np.diag(d.cov))
    err, var = np.array(err), np.array(var)
    assert len(err) >= 40
    ratio = np.sqrt(np.mean(err**2, axis=0) / np.mean(var, axis=0))
    assert np.all((ratio > 0.5) & (ratio < 2.0)), ratio


def test_a_point_that_manoeuvres_is_found_again_while_it_coasts():
    """A blob that suddenly speeds up (a heart beat) leaves the constant-velocity gate; while the
    point coasts, its prediction grows as for a stronger acceleration (``coast_accel_factor``), so
    the blob is found again within a few frames (with the plain process noise it runs away)."""
    def run(factor):
        tr = Tracker(TrackerConfig(n_points=1, coast_accel_factor=factor), seeds=[(100.0, 100.0)])
        x, unseen = 100.0, 0
        for k in range(40):
            x += 0.2 if k < 10 else 4.0  # from 0.2 to 4 px per frame at frame 10
            est = tr.update([_det(x, 100.0)])[0]
            unseen += est.state != "confirmed"
        return unseen, est

    unseen_plain, _ = run(1.0)
    unseen, est = run(TrackerConfig().coast_accel_factor)
    assert unseen <= 3 and est.state == "confirmed" and abs(est.x - (100.0 + 10 * 0.2 + 30 * 4.0)) < 1.0
    assert unseen_plain > unseen


def test_a_coasting_point_does_not_run_on_along_a_stale_velocity():
    """A blob in bounded periodic motion (a heart beat: 12 px, 30 frames) unseen for 7 frames across
    its turn-around: the point's velocity decays while it coasts (``coast_velocity_decay``), so its
    prediction stays within half the amplitude of the blob (a constant velocity overshoots by more
    than the amplitude), and the blob is taken back at once."""
    def run(decay):
        tr = Tracker(TrackerConfig(n_points=1, coast_velocity_decay=decay), seeds=[(100.0, 100.0)])
        errs, states = [], []
        for k in range(20):
            y = 100.0 + 12.0 * np.sin(2 * np.pi * k / 30.0)
            est = tr.update([] if 6 <= k <= 12 else [_det(100.0, y)])[0]
            errs.append(abs(est.y - y))
            states.append(est.state)
        return max(errs[6:13]), states

    err, states = run(TrackerConfig().coast_velocity_decay)
    err_constant, _ = run(1.0)
    assert err < 6.5 and err_constant > 12.0
    assert states[6:13] == ["coasting"] * 7 and states[13] == "confirmed"


def test_a_metal_tails_reverberations_stay_with_its_first_echo():
    """Jaw 2 at rotate180's end pose (an 80 x 80 crop of the rendered frame, true echo at (40.131,
    40.121)): its comet tail alternates bright and dim rows 2 px apart and the filtered maximum falls
    on a dim one; the blob is not split there, and the first echo is placed by its leading edge,
    within 0.3 px of the truth (it was 1.43 px down the beam)."""
    from pathlib import Path

    crop = np.load(Path(__file__).parent / "data" / "tracker_jaw_end_pose.npy")
    tx, ty = 40.131, 40.121
    dets = detect_blobs(crop, DetectorConfig(metal_echoes=True), (2.2185, 0.8536), [(tx - 16, ty - 16, tx + 17, ty + 17)])
    d = min(dets, key=lambda d: np.hypot(d.x - tx, d.y - ty))
    assert abs(d.x - tx) < 0.3 and abs(d.y - ty) <= 0.3
