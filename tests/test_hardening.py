"""Issue 23's cases: schemas (one line naming file, field, value, range), safe file reading,
outputs that never destroy inputs, interruption, honest outputs."""
from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from usvs.pipeline.cli import main
from usvs.pipeline.cli.schema_docs import schema_markdown
from usvs.pipeline.servo.instrument_scenario import INSTRUMENT_SCENARIO_DIR, load_instrument_scenario
from usvs.pipeline.servo.probe_scenario import SCENARIO_DIR, load_probe_scenario
from usvs.render import load_scenario
from usvs.render.presets import SCENE_DIR

REPO = Path(__file__).resolve().parents[1]

#: (render scene edit, what the one error line must name): issue 23's lists 2, 3, 4 and 7
SCENE_CASES = [
    ("gain_db = -20.0", "gain_db = -1e9", r"probe.gain_db = -1000000000.0: out of range \(allowed: a finite number in \[-100, 100\]\)"),
    ("gain_db = -20.0", 'gain_db = "loud"', r"probe.gain_db = 'loud': not a number"),
    ("noise_db = -15.0", "noise_db = 1e300", r"probe.noise_db = 1e\+300: out of range"),
    ("width_px = 720", "width_px = 100000", r"probe.width_px = 100000: out of range"),
    ("width_px = 720\nheight_px = 576", "width_px = 8000\nheight_px = 8000", r"64000000 pixels, more than the 4194304"),
    ("pixel_size_m = [0.0005, 0.0005]", "pixel_size_m = [1.0, 1.0]", r"probe.pixel_size_m\[0\] = 1.0: out of range \(allowed: 2 numbers, each in"),
    ("pixel_size_m = [0.0005, 0.0005]", "pixel_size_m = [0.01, 0.01]", r"probe: the PSF is too small for the image"),
    ("f_number = 3.0", "f_number = 0.01", r"probe.f_number = 0.01: out of range"),
    ("elevation_fwhm_m = 0.004", "elevation_fwhm_m = 1e-12", r"probe.elevation_fwhm_m = 1e-12: out of range"),
    ('kind = "water"', 'kind = "tissue"\nscatterers_per_cell = 1e9', r"medium.scatterers_per_cell = 1000000000.0"),
    ('kind = "water"', 'kind = "tissue"\nscatterers_per_cell = nan', r"medium.scatterers_per_cell = nan: not a finite"),
    ('kind = "water"', 'kind = "tissue"\nscatterers_per_cell = -1.0', r"medium.scatterers_per_cell = -1.0: out of range"),
    ('kind = "water"', 'kind = "tissue"\nbackground_db = nan', r"medium.background_db = nan: not a finite"),
    ('kind = "water"', 'kind = "tissue"\nscatterers_per_cell = 100.0\n[probe.x]',
     r"not valid TOML|probe.x"),
    ("echo_db = 30.0", "echo_db = nan", r"strings.echo_db = nan: not a finite"),
    ("tank_floor_z_m = -0.15", "tank_floor_z_m = nan", r"strings.tank_floor_z_m = nan: not a finite"),
    ("frames_per_segment = 30", "frames_per_segment = 1.5", r"motion.frames_per_segment = 1.5: not a whole number"),
    ('kind = "water"', 'kind = "water"\ncolour = 3', r"medium.colour: unknown field \(allowed: fields attenuation_db"),
    ('geometry = "linear"', 'geometry = "convex"\nsector_deg = 1e9', r"probe.sector_deg = 1000000000.0: out of range"),
]


def _edited(tmp_path, source: Path, old: str, new: str, name: str = "bad.toml") -> Path:
    text = source.read_text()
    assert old in text, old
    path = tmp_path / name
    path.write_text(text.replace(old, new, 1))
    return path


@pytest.mark.parametrize("old,new,message", SCENE_CASES)
def test_render_scene_errors_name_file_field_value_range(tmp_path, old, new, message):
    path = _edited(tmp_path, SCENE_DIR / "strings.toml", old, new)
    with pytest.raises(ValueError, match=r"^render scene file .*bad.toml: ") as info:
        load_scenario(str(path))
    assert "\n" not in str(info.value)
    assert __import__("re").search(message, str(info.value)), str(info.value)


def test_frame_size_limit_is_raised_by_the_caller(tmp_path):
    path = _edited(tmp_path, SCENE_DIR / "strings.toml", "width_px = 720\nheight_px = 576",
                   "width_px = 2200\nheight_px = 2000")
    with pytest.raises(ValueError, match="4400000 pixels"):
        load_scenario(str(path))
    assert load_scenario(str(path), max_frame_pixels=5_000_000).probe.width_px == 2200


PROBE_CASES = [
    ("gain = 0.8", "gain = inf", r"task.gain = inf: not a finite number"),
    ("period_s = 0.04", "period_s = inf", r"task.period_s = inf: not a finite number"),
    ("steps = 800", "steps = 1.5", r"task.steps = 1.5: not a whole number"),
    ("steps = 800", "steps = inf", r"task.steps = inf: not a whole number"),
    ("steps = 800", "steps = 1000000000", r"task.steps = 1000000000: out of range"),
    ('render = "strings"', 'render = "instrument"', r"render = 'instrument': a instrument scene"),
    ("noise_seed = 0", "noise_seed = -3", r"task.noise_seed = -3: out of range"),
    ("target_px = [[360.0, 288.0], [360.0, 288.0]]", "target_px = [[360.0, 288.0]]",
     r"task.target_px: 1 targets for the 2 strings of render = 'strings'"),
]


INSTRUMENT_CASES = [
    ("gain_adaptation = true", 'gain_adaptation = "no"', r"task.gain_adaptation = 'no': not true or false"),
    ("converge_mm = 2.5", "converge_mm = inf", r"task.converge_mm = inf: not a finite number"),
    ("cardiac_hz = 1.2", "cardiac_hz = nan", r"motion.cardiac_hz = nan: not a finite number"),
    ("depth_m = 0.03", "depth_m = -0.01", r"start.depth_m = -0.01: out of range"),
    ('render = "instrument"', 'render = "strings"', r"render = 'strings': a strings scene, this scenario needs"),
    ("image_rotation_deg = 30.0", "image_rotation_deg = 30.0\nrotate180 = true", r"targets\[0\]: give one of"),
]


SERVO_CASES = ([(SCENARIO_DIR / "paper-2.toml", load_probe_scenario, "probe", *c) for c in PROBE_CASES]
               + [(INSTRUMENT_SCENARIO_DIR / "heartbeat.toml", load_instrument_scenario, "instrument", *c)
                  for c in INSTRUMENT_CASES])


@pytest.mark.parametrize("source,load,kind,old,new,message", SERVO_CASES)
def test_servo_scenario_errors(tmp_path, source, load, kind, old, new, message):
    path = _edited(tmp_path, source, old, new)
    with pytest.raises(ValueError, match=rf"^{kind} scenario file .*bad.toml: " + message):
        load(str(path))


def test_scenario_files_read_only_when_regular_and_small(tmp_path):
    fifo = tmp_path / "pipe.toml"
    os.mkfifo(fifo)
    big = tmp_path / "big.toml"
    big.write_text("# " + "x" * (1 << 20) + "\n")
    empty = tmp_path / "empty.toml"
    empty.write_text("# nothing\n")
    for path, message in ((fifo, "not a regular file"), ("/dev/zero", "not a regular file"),
                          (big, "larger than the 1048576"), (empty, "empty")):
        with pytest.raises(ValueError, match=message):
            load_probe_scenario(str(path))


def test_cli_scenario_error_is_one_line_exit_2(tmp_path, capsys):
    path = _edited(tmp_path, SCENE_DIR / "strings.toml", "echo_db = 30.0", "echo_db = nan")
    assert main(["render", "--scene", str(path), "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("usvs: error: render scene file") and "strings.echo_db" in err[0]


def test_sequence_records_are_checked(tmp_path):
    from usvs.pipeline.io.sequence import iter_sequence_frames

    header = {"type": "header", "format": "usvs-sequence", "version": 1,
              "parameters": {"probe": {"pixel_size_m": [5e-4, 5e-4], "width_px": 64, "height_px": 64}}}
    frame = {"type": "frame", "index": 0, "file": "frame_000000.png", "pose_wMs": [[1, 0, 0, 0]] * 4, "truth": []}
    cases = [("5", "not a table"), ("[1, 2]", "not a table"),
             (json.dumps({k: v for k, v in frame.items() if k != "file"}), "file: missing"),
             (json.dumps(frame | {"truth": "x"}), "truth = 'x': not a list"),
             (json.dumps(frame | {"file": "../../etc/passwd.png"}), "file = '../../etc/passwd.png'"),
             (json.dumps(frame | {"truth": [{"name": "a"}]}), r"truth\[0\].kind: missing")]
    for line, message in cases:
        (tmp_path / "sequence.jsonl").write_text(json.dumps(header) + "\n" + line + "\n")
        with pytest.raises(ValueError, match=r"sequence.jsonl:2 \(frame record\): " + message):
            list(iter_sequence_frames(tmp_path))


def test_file_format_docs_are_generated_from_the_schemas():
    # regenerate with: python -m usvs.pipeline.cli.schema_docs docs/file-formats.md
    assert (REPO / "docs" / "file-formats.md").read_text(encoding="utf-8") == schema_markdown()


# --- outputs never destroy inputs (issue 23, list 1) ------------------------------------------------

@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    """A 2-frame rendered sequence (water tank: fast)."""
    out = tmp_path_factory.mktemp("seq") / "seq"
    assert main(["render", "--frames", "2", "--out", str(out), "--no-progress"]) == 0
    return out


def _snapshot(folder: Path) -> dict:
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


@pytest.mark.parametrize("out", ["{seq}/sequence.jsonl", "{seq}/frame_000001.png", "{seq}", "{seq}/../seq/x.csv"])
def test_track_refuses_an_output_inside_its_input(sequence, out, capsys):
    before = _snapshot(sequence)
    assert main(["track", str(sequence), "--out", out.format(seq=sequence), "--no-progress"]) == 2
    assert "an output never replaces an input" in capsys.readouterr().err
    assert _snapshot(sequence) == before


def test_track_refuses_its_input_file_as_output_even_through_a_symlink(sequence, tmp_path, capsys):
    image = tmp_path / "in.png"
    image.write_bytes((sequence / "frame_000000.png").read_bytes())
    (tmp_path / "link.csv").symlink_to(image)
    for out in (image, tmp_path / "link.csv"):
        assert main(["track", str(image), "--out", str(out), "--no-progress"]) == 2
    assert image.read_bytes() == (sequence / "frame_000000.png").read_bytes()
    assert capsys.readouterr().err.count("usvs: error:") == 2


def test_render_refuses_a_non_empty_folder_and_a_recording_over_its_sequence(sequence, tmp_path, capsys):
    before = _snapshot(sequence)
    assert main(["render", "--frames", "1", "--out", str(sequence), "--no-progress"]) == 2
    assert "not empty" in capsys.readouterr().err
    assert main(["render", "--frames", "1", "--out", str(sequence), "--overwrite", "--rrd",
                 str(sequence / "sequence.jsonl"), "--no-progress"]) == 2
    assert "a file the sequence in --out" in capsys.readouterr().err
    assert _snapshot(sequence) == before


def test_render_overwrite_removes_old_frames_and_follows_no_symlink(tmp_path):
    out, victim = tmp_path / "out", tmp_path / "victim.png"
    victim.write_bytes(b"keep me")
    out.mkdir()
    for i in range(3):
        (out / f"frame_{i:06d}.png").write_bytes(b"old")
    (out / "frame_000000.png").unlink()
    (out / "frame_000000.png").symlink_to(victim)
    assert main(["render", "--frames", "1", "--out", str(out), "--overwrite", "--no-progress"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["frame_000000.png", "sequence.jsonl"]
    assert not (out / "frame_000000.png").is_symlink() and victim.read_bytes() == b"keep me"


def test_a_second_writer_into_the_same_folder_is_refused(tmp_path):
    from usvs.pipeline.io.sequence import SequenceWriter

    with SequenceWriter(tmp_path / "s", {"probe": {}}):
        with pytest.raises(ValueError, match="another usvs is writing into it"):
            SequenceWriter(tmp_path / "s", {"probe": {}}, overwrite=True)
    assert not (tmp_path / "s" / ".usvs-writing").exists()


@pytest.mark.parametrize("argv", [["render", "--frames", "1", "--out", "{tmp}/o", "--rrd", "/proc/x.rrd"],
                                  ["servo", "probe", "--features", "ideal", "--steps", "2", "--plots", "/proc/p"],
                                  ["analyse", "p1", "--alpha-deg", "170:190:10", "--plot", "/proc/p1.png"],
                                  ["calibrate", "--features", "ideal", "--out", "/proc/c.json"]])
def test_output_targets_are_checked_before_the_run(tmp_path, argv, capsys):
    assert main([a.format(tmp=tmp_path) for a in argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot write in /proc" in err[0]
    assert not (tmp_path / "o").exists()


# --- interruption (issue 23, lists 2 and 6) ---------------------------------------------------------

def _interrupt_render(tmp_path, sig, capsys) -> tuple:
    """A long ``usvs render`` with a recording (in this process), stopped by ``sig`` sent to this
    process once a few frames are written."""
    import signal
    import threading
    import time

    out, rrd = tmp_path / "seq", tmp_path / "run.rrd"
    sent = []

    def stop():
        deadline = time.monotonic() + 120
        while not (out / "frame_000002.png").exists() and time.monotonic() < deadline:
            time.sleep(0.02)
        sent.append(time.monotonic())
        os.kill(os.getpid(), getattr(signal, sig))

    # Python's KeyboardInterrupt handler even when the runner was started with SIGINT ignored
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    threading.Thread(target=stop, daemon=True).start()
    try:
        rc = main(["render", "--frames", "100000", "--out", str(out), "--rrd", str(rrd), "--no-progress"])
    finally:
        signal.signal(signal.SIGINT, previous)
    return rc, capsys.readouterr().err, time.monotonic() - sent[0], out, rrd


def _assert_kept(out: Path, rrd: Path):
    import subprocess
    import sys

    from usvs.pipeline.io.sequence import iter_sequence_frames

    records = list(iter_sequence_frames(out))  # every line complete and valid
    assert len(records) >= 2 and all((out / r["file"]).is_file() for r in records)
    assert not (out / ".usvs-writing").exists()
    rerun = Path(sys.executable).parent / "rerun"
    check = subprocess.run([str(rerun), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120)
    assert check.returncode == 0, check.stderr[-500:]


def test_sigterm_stops_a_render_cleanly(tmp_path, capsys):
    rc, err, latency_s, out, rrd = _interrupt_render(tmp_path, "SIGTERM", capsys)
    assert rc == 143 and err.strip().splitlines()[-1] == "usvs: interrupted; everything written so far is kept"
    assert latency_s < 10  # a frame, then the files closed (a loaded machine: generous)
    _assert_kept(out, rrd)


@pytest.mark.slow
def test_sigint_stops_a_render_cleanly(tmp_path, capsys):
    rc, err, _, out, rrd = _interrupt_render(tmp_path, "SIGINT", capsys)
    assert rc == 130 and err.strip().splitlines()[-1] == "usvs: interrupted; everything written so far is kept"
    _assert_kept(out, rrd)


# --- honest outputs (issue 23, list 4) ----------------------------------------------------------------

def test_one_point_is_scored_against_the_reflector_it_tracks(sequence, tmp_path, capsys):
    csv = tmp_path / "t.csv"
    assert main(["track", str(sequence), "--out", str(csv), "--points", "1", "--seed", "541,543", "--json",
                 "--no-progress"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["scored_estimates"] == 2 and res["rmse_px"] < 1.0  # string2's crossing, not string1's
    import csv as csvlib

    rows = list(csvlib.DictReader(csv.open()))
    assert all(abs(float(r["true_x_px"]) - float(r["x_px"])) < 1.0 for r in rows)


def test_a_truncated_video_is_reported(tmp_path, capsys):
    import cv2
    import numpy as np

    video = tmp_path / "v.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 64), False)
    for i in range(10):
        img = np.zeros((64, 64), np.uint8)
        cv2.circle(img, (20 + 2 * i, 30), 3, 255, -1)
        writer.write(img)
    writer.release()
    data = video.read_bytes()
    video.write_bytes(data[: int(len(data) * 0.8)])
    assert main(["track", str(video), "--out", str(tmp_path / "t.csv"), "--points", "1", "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "the header says 10 frames, only" in err[0]
    decoded = int(err[0].split("only ")[1].split()[0])
    assert len((tmp_path / "t.csv").read_text().splitlines()) == 1 + decoded  # the frames before it are kept


def test_view_refuses_a_file_that_is_not_a_recording(tmp_path, capsys):
    text = tmp_path / "hostname"
    text.write_text("not a recording\n")
    assert main(["view", str(text), "--screenshot", str(tmp_path / "k.png")]) == 2
    assert "not a Rerun recording" in capsys.readouterr().err and not (tmp_path / "k.png").exists()


def test_a_failed_calibration_exits_non_zero_and_writes_no_file_unasked(tmp_path, monkeypatch, capsys):
    import usvs.pipeline.servo.calibration as calibration

    failed = {"scenario": "paper-2", "error": "too few poses converged", "poses_failed": 12, "failed": [],
              "rrd": None}
    monkeypatch.setattr(calibration, "run_calibration", lambda *a, **k: dict(failed))
    monkeypatch.chdir(tmp_path)
    assert main(["calibrate", "--features", "ideal", "--no-progress"]) == 1
    assert "FAILED: too few poses converged" in capsys.readouterr().out and not list(tmp_path.iterdir())


def test_the_error_line_does_not_share_the_progress_bar_line(tmp_path, capsys, monkeypatch):
    import usvs.pipeline.io.tracks as tracks

    seq = tmp_path / "frames"
    seq.mkdir()
    (seq / "a.png").write_bytes(b"not a png")

    def failing(*args, **kwargs):
        args[-1].update(1)  # the bar has drawn
        raise ValueError("frame 0 (a.png): unreadable or not an image")

    monkeypatch.setattr(tracks, "run_tracking", failing)
    assert main(["track", str(seq), "--out", str(tmp_path / "t.csv")]) == 2
    err = capsys.readouterr().err  # not a terminal: the bar's text stays, the error starts a line
    assert "\nusvs: error: frame 0 (a.png)" in err or err.startswith("usvs: error:")


def test_track_refuses_an_infinite_pixel_size(sequence, tmp_path, capsys):
    assert main(["track", str(sequence), "--out", str(tmp_path / "t.csv"), "--pixel-size", "inf"]) == 2
    assert "--pixel-size: one or two finite positive numbers" in capsys.readouterr().err
