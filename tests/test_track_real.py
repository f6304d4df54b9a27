"""The tracker on PLUS's real fCal 2.0 recording against fCal's own dot segmentation (issue 21)."""
import json
from pathlib import Path

import numpy as np
import pytest

from usvs.pipeline.bench.real import (bench_real, compare_with_plus, read_plus_segmentation, write_segmented_csv)
from usvs.pipeline.cli import main

DATA = Path(__file__).parent / "data" / "plus"
FULL = DATA / "fCal_Test_Calibration_3NWires_fCal2.0.igs.mha"
FIRST12 = DATA / "fCal_Test_Calibration_3NWires_fCal2.0.first12.igs.mha"
SEGMENTED = DATA / "FreehandCalibration3NWires_fCal2.0.segmented.csv"
TRIMMED_XML = DATA / "FreehandCalibration3NWires_fCal2.0.results.trimmed.xml"
#: a tracked point within this of fCal's dot (px) is on that wire's echo: usvs centres the first
#: echo, fCal's blob takes in the reverberation below it (see the whole recording's test)
ECHO_PX = 5.0


def test_the_segmented_csv_is_fcals_xml_and_matches_the_recording_by_index(tmp_path):
    """The committed CSV holds what fCal's results XML says (checked on the trimmed XML's frames
    0-11), a round trip through the writer is exact, and its frame numbers are the recording's:
    the time stamps of the same index agree."""
    from usvs.pipeline.io.plus import read_plus_sequence

    csv_seg = read_plus_segmentation(SEGMENTED)
    assert len(csv_seg.points) == 184 and csv_seg.failed == [98, 99, 100, 101, 104, 149]
    assert len(csv_seg.wires) == 9 and csv_seg.wires[0] == "7:G1_g1"
    xml_seg = read_plus_segmentation(TRIMMED_XML)
    for k, pts in xml_seg.points.items():
        np.testing.assert_array_equal(pts, csv_seg.points[k])
    write_segmented_csv(csv_seg, tmp_path / "again.csv")
    again = read_plus_segmentation(tmp_path / "again.csv")
    assert again.failed == csv_seg.failed and all(np.array_equal(again.points[k], v) for k, v in csv_seg.points.items())
    seq = read_plus_sequence(FIRST12)
    for k in range(len(seq)):
        assert abs(seq.timestamp(k) - csv_seg.timestamps[k]) < 1e-6


def test_comparison_counts_switches_bias_and_differences():
    """A hand-made case: track 0 follows wire 0 offset by (1, -2) px, track 1 follows wire 1 then
    jumps to wire 2 (one switch), wire 2's track is lost in frame 1."""
    from usvs.pipeline.bench.real import Segmentation

    plus = {0: np.array([[10.0, 10], [50, 10], [90, 10]]), 1: np.array([[12.0, 10], [52, 10], [92, 10]])}
    seg = Segmentation(plus, ["a", "b", "c"], {0: 0.0, 1: 0.1}, [2])
    est = {0: np.array([[11.0, 8], [50, 10], [90, 10]]), 1: np.array([[13.0, 8], [92, 10], [np.nan, np.nan]])}
    out = compare_with_plus(est, est, {k: ["tentative"] * 3 for k in est}, {0: 0.0, 1: 0.1}, seg)
    assert out["matched_points"] == 5 and out["plus_points"] == 6
    assert out["id_switches"] == 1 and out["switches"][0] == {"frame": 1, "point": 1, "from_wire": "b", "to_wire": "c"}
    assert out["per_wire"]["a"]["bias_px"] == [1.0, -2.0]
    assert out["differ_count"] == 2 and {d["wire"] for d in out["differ"]} == {"a"}
    assert out["max_timestamp_diff_s"] == 0.0


def test_track_the_first_frames_of_the_real_recording(tmp_path, capsys):
    """``usvs track REC --points 9 --freehand``: the automatic mask, grain and seeding find fCal's 9
    dots in the first frame and keep them through the 12 frames."""
    out = tmp_path / "t.csv"
    assert main(["track", str(FIRST12), "--points", "9", "--freehand", "--out", str(out), "--json",
                 "--no-progress"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["mask"]["source"] == "auto" and 0.2 < res["mask"]["inside_fraction"] < 0.6
    assert res["grain_source"] == "echoes" and res["mask"]["apex_px"] is None  # a linear array, in water
    from usvs.pipeline.bench.real import _read_tracks

    cmp = compare_with_plus(*_read_tracks(out, 9), read_plus_segmentation(SEGMENTED))
    assert cmp["plus_frames"] == 12 and cmp["matched_points"] == 108 and cmp["id_switches"] == 0


@pytest.mark.slow  # 3-8 s: the whole recording
def test_bench_real_on_the_whole_fcal_recording(tmp_path):
    """All 190 frames: every one of fCal's 1656 dots matched, 0 identity switches, and the positions
    within the measured agreement with fCal's segmentation: RMSE 2.05 px, bias (-0.19, -1.18) px.
    The difference is the two segmentations' definitions, not tracking noise (the raw detections
    give the same RMSE): usvs centres the -6 dB region around a dot's peak, the first echo; fCal
    takes the centroid of its thresholded blob, which includes the reverberation under each wire
    (hence the 1.2 px y bias) and the whole smear of an echo elongated along the array.  The
    log-peak sub-pixel fit (``refine.PEAK_FIT_GRAINS``) sits on a dot's peak, one step further
    from fCal's centroid than the tapered centroid alone (RMSE 1.89 px, y bias -1.11 px), while the
    calibration from these dots gets better (validation PRE3D 0.5385 -> 0.5368 mm, fCal 0.5399 mm):
    fCal's dots are another definition, not the truth.  Bounds: RMSE <= 2.15 px and |bias| <= 0.3
    px in x and 1.3 px in y (0.1 px above the measured, for other platforms' rounding), not the
    10 px matching radius."""
    out = bench_real(str(FULL), str(SEGMENTED), report=str(tmp_path / "rep"))
    assert out["frames"] == 190 and out["plus_frames"] == 184
    assert out["matched_points"] == out["plus_points"] == 1656
    assert out["id_switches"] == 0
    assert out["tracked"]["rmse_px"] <= 2.15
    bx, by = out["tracked"]["bias_px"]
    assert abs(bx) <= 0.3 and -1.3 <= by <= 0.0
    assert out["max_timestamp_diff_s"] < 1e-3
    # confirmed on the echo: 97.3 % of the point-frames measured (0 % before the clutter density
    # left the blob itself out); 10.2 % of them > 3 px from fCal's dot, as of all point-frames (11 %)
    assert out["confirmed_rate"] >= 0.95 and out["confirmed_wrong_rate"] <= 0.11
    for name in ("tracks.csv", "real.json", "frame.png", "errors.png"):
        assert (tmp_path / "rep" / name).stat().st_size > 0


def test_bench_real_cli_on_the_trimmed_recording_and_bad_input(tmp_path, capsys):
    assert main(["bench", "real", "--recording", str(FIRST12), "--plus-results", str(SEGMENTED), "--json",
                 "--no-progress"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["frames"] == 12 and res["id_switches"] == 0 and res["matched_points"] == 108
    assert {"rmse_px", "p95_px", "bias_px"} <= set(res["tracked"])
    assert 0.5 < res["confirmed_rate"] <= 1.0 and 0.0 <= res["confirmed_wrong_rate"] <= res["confirmed_rate"]
    bad = tmp_path / "bad.csv"
    bad.write_text("frame,x\n0,1\n")
    assert main(["bench", "real", "--recording", str(FIRST12), "--plus-results", str(bad), "--no-progress"]) == 2
    assert "usvs: error: --plus-results" in capsys.readouterr().err
    assert main(["bench", "real", "--recording", str(FIRST12), "--plus-results", str(tmp_path / "none.xml"),
                 "--no-progress"]) == 2
    assert "no such file" in capsys.readouterr().err


@pytest.mark.slow  # 2-5 s
def test_bench_real_on_the_validation_recording_held_out():
    """The freehand settings were chosen on the calibration recording; on the validation recording
    of the same set-up (103 frames, never used to choose them) the same holds: every dot matched, 0
    identity switches, RMSE 1.93 px, bias (-0.25, -1.17) px, within the bounds of the calibration
    recording's test."""
    out = bench_real(str(DATA / "fCal_Test_Validation_3NWires_fCal2.0.igs.mha"),
                     str(DATA / "FreehandCalibration3NWires_fCal2.0.validation-segmented.csv"))
    assert out["matched_points"] == out["plus_points"] == 927 and out["id_switches"] == 0
    assert out["tracked"]["rmse_px"] <= 2.15
    bx, by = out["tracked"]["bias_px"]
    assert abs(bx) <= 0.3 and -1.3 <= by <= 0.0


def test_the_tracked_dots_of_the_real_frames_are_confirmed_on_their_echo():
    """In water a wire's dot has no clutter as bright around it (the blob is not its own clutter,
    and its contrast, which changes by 10-20 dB over a freehand sweep, is only told from clutter
    where there is some): tracked as ``usvs track --freehand`` does, each of the 9 dots is
    ``confirmed`` within 4 frames of the first and stays so through the 12 frames, on its echo: within
    ``ECHO_PX`` of fCal's dot (the wires are >= 75 px apart; up to 4.7 px measured in these frames,
    the two segmentations' definitions) (before: all 108 point-frames ``tentative``, so a servo
    loop held still)."""
    from usvs.pipeline.io.sources import open_source
    from usvs.pipeline.vision.detect import DetectorConfig, detect_blobs, estimate_grain
    from usvs.pipeline.vision.mask import mask_for_source
    from usvs.pipeline.vision.tracker import Tracker, freehand_config

    seg = read_plus_segmentation(SEGMENTED)
    src, mask = mask_for_source(open_source(str(FIRST12)), "auto")
    tracker, grain, states = Tracker(freehand_config(9)), None, []
    for k, fr in enumerate(src.frames):
        grain = grain or estimate_grain(fr.image, mask.inside)[:2]
        est = tracker.update(detect_blobs(fr.image, DetectorConfig(), grain, tracker.search_regions(), mask.inside))
        states.append([e.state for e in est])
        d = np.hypot(*(np.array([[e.x, e.y] for e in est])[:, None, :] - seg.points[k][None, :, :]).transpose(2, 0, 1))
        for i, e in enumerate(est):  # on its own wire's echo (fCal's centroid takes in the reverberation below it)
            assert e.state != "confirmed" or d[i].min() <= ECHO_PX, f"frame {k} point {i} confirmed {d[i].min():.1f} px off"
    assert len(states) == 12
    assert all(s == "confirmed" for row in states[4:] for s in row), states
