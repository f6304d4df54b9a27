"""The live link over OpenIGTLink: messages through real sockets, and ``usvs serve`` + ``usvs servo
--source igtl://`` as two processes on localhost (a free port each time)."""
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from usvs.pipeline.io import igtl
from usvs.pipeline.servo.probe import SCENARIO_DIR

URL_WAIT_S = 60.0  # a loaded machine imports slowly


def _near_target_scenario(tmp_path: Path) -> Path:
    """paper-1 started a few mm and 1 deg from where it converges, gain 6: 5 px after ~9 steps."""
    text = (SCENARIO_DIR / "paper-1.toml").read_text()
    text = text.replace("translation_m = [-0.12, -0.08, 0.1]\nrxyz_deg = [-60.0, -160.0, 90.0]",
                        "translation_m = [0.004, -0.003, 0.002]\nrxyz_deg = [-41.0, -119.0, 129.0]")
    text = text.replace("gain = 0.8 ", "gain = 6.0 ").replace("steps = 800", "steps = 40")
    text = text.replace("soft_start_steps = 25", "soft_start_steps = 5")
    text = text[:text.index("[[task.references]]\nfrom_step = 400")] + text[text.index("[estimator]"):]
    path = tmp_path / "near.toml"
    path.write_text(text)
    return path


def _serve(scenario, task: str = "probe", *options: str) -> tuple[subprocess.Popen, str]:
    """Start ``usvs serve`` on a free port; (process, its igtl:// URL read from its first line)."""
    proc = subprocess.Popen([sys.executable, "-m", "usvs.pipeline.cli", "serve", "--task", task, "--scenario",
                             str(scenario), "--port", "0", "--rate", "50", *options], stderr=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    deadline = time.monotonic() + URL_WAIT_S
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if "igtl://" in line:
            return proc, next(w for w in line.split() if w.startswith("igtl://"))
        if proc.poll() is not None:
            break
    proc.kill()
    pytest.fail(f"usvs serve did not start: {line!r}")


def _servo(scenario, url: str, steps: int, task: str = "probe") -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "usvs.pipeline.cli", "servo", task, "--scenario", str(scenario),
                             "--source", url, "--steps", str(steps), "--json", "--no-progress"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def test_messages_cross_a_real_socket_both_ways():
    server = igtl.IgtlServer("127.0.0.1", 0)
    source = igtl.IgtlSource(server.url, retries=3, backoff_s=0.05)
    try:
        source.connect()
        while server.clients == 0:
            time.sleep(0.01)
        image = np.random.default_rng(0).integers(0, 255, (40, 60), dtype=np.uint8)
        wMs = np.eye(4)
        wMs[:3, 3] = [0.01, -0.02, 0.03]
        M = igtl.image_to_reference_mm(wMs, (30.0, 0.0), (0.0005, 0.0004))
        truth_px = np.array([[10.0, 5.0], [50.5, 30.25]])
        t = time.time()
        server.broadcast([igtl.transform_message("ProbeToReference", igtl.matrix_mm(wMs), t),
                          igtl.points_message(igtl.TRUTH_DEVICE, igtl.reference_mm_from_pixels(M, truth_px), t),
                          igtl.string_message(igtl.FRAME_INFO_DEVICE, {"frame": 0, "command": None}, t),
                          igtl.image_message(image, M, t)])
        frame, seen = source.next_frame(0, 5.0)
        assert seen == 1 and np.array_equal(frame.image, image)
        # pixel (i, j) -> mm: column 0 is S_x along x, the origin at the centre pixel's offset
        assert np.allclose(frame.image_to_reference_mm, M, atol=1e-4)
        assert np.allclose(M[:3, 0], [0.5, 0, 0]) and np.allclose(M[:3, 3], [10 - 15, -20, 30])
        assert np.allclose(frame.pose_m("probe"), wMs, atol=1e-6)
        assert np.allclose(frame.truth_px(), truth_px, atol=1e-3)
        assert 0 < frame.latency_s < 1.0
        assert source.next_frame(seen, 0.05) == (None, seen)  # no new image: none returned
    finally:
        source.close()
        server.close()


def test_a_url_that_is_not_igtl_is_refused():
    with pytest.raises(ValueError, match="igtl://HOST:PORT"):
        igtl.parse_igtl_url("tcp://127.0.0.1:18944")
    assert igtl.parse_igtl_url("igtl://localhost") == ("localhost", igtl.DEFAULT_PORT)


def test_live_probe_loop_converges_and_holds_still_when_the_server_is_killed(tmp_path):
    from usvs.pipeline.servo.live import LiveProbeLoop
    from usvs.pipeline.servo.probe import load_probe_scenario

    scenario = _near_target_scenario(tmp_path)
    server, url = _serve(scenario)
    try:
        run = _servo(scenario, url, 40)  # the loop in its own process
        out, err = run.communicate(timeout=120)
        assert run.returncode == 0, err
        res = json.loads(out)
        link = res["link"]
        # the loop converged on what it measures: on target and oriented, not holding.  The true
        # crossings are not checked here: where the two echoes join, the tracker's bias is 3-6.5 px
        # in the simulated loop on this scenario too (by speckle seed); the slow instrument test
        # checks the full criterion, truth included
        assert res["final_error_px"] < 1.5 and res["theta_u_final_deg"] < 0.5 and not link["held_at_end"], res
        # every step had its image, or held still without one (a slow server under load); most had one
        assert link["images_received"] + link["steps_without_image"] >= 40 and link["steps_without_image"] <= 10
        assert link["drops"] == 0 and link["iterations_per_s"] > 0
        for key in ("image_latency", "command_round_trip", "command_to_image"):
            fig = link[key]  # measured on the socket: finite, positive, below a second on localhost
            assert fig["count"] >= 30 and 0 < fig["min_ms"] <= fig["median_ms"] < 1000, (key, fig)
        # the same server, killed under a loop: the loop says so, holds still, retries, stops
        messages = []
        source = igtl.IgtlSource(url, retries=3, backoff_s=0.05)
        source.connect()
        loop = LiveProbeLoop(load_probe_scenario(scenario), source, notify=messages.append)
        before = [loop.step() for _ in range(3)]
        server.kill()
        server.wait()
        recs, _ = loop.run(50)
    finally:
        server.kill()
        server.wait()
    assert [r.k for r in before] == [0, 1, 2] and source.round_trips_s  # commands went and were acknowledged
    assert len(recs) <= 2 and loop.gave_up and "no reconnection after 3 attempts" in loop.gave_up
    assert recs[-1].stopped == "link to the scanner lost; holding still" and not np.any(recs[-1].v)
    assert messages[0].startswith("link lost at step 3") and "holding still, reconnecting" in messages[0]
    assert loop.link_summary(1.0, before + recs)["drops"] == 1


def _streaming(scanner, port: int):
    """An in-process ``usvs serve`` loop on ``port`` (0: a free one): (server, stop event, thread)."""
    from usvs.pipeline.cli.serve import _stream

    server, stop = igtl.IgtlServer("127.0.0.1", port), threading.Event()
    thread = threading.Thread(target=_stream, args=(server, scanner, 50.0, None, {"frames_sent": 0,
                                                                                  "commands_applied": 0}, stop),
                              daemon=True)
    thread.start()
    return server, stop, thread


def test_a_stalled_stream_and_a_lost_link_hold_still_then_the_loop_goes_on(tmp_path):
    from usvs.pipeline.servo.live import LiveProbeLoop, ProbeScanner
    from usvs.pipeline.servo.probe import load_probe_scenario

    sc = load_probe_scenario(_near_target_scenario(tmp_path))
    scanner = ProbeScanner(sc)
    server, stop, thread = _streaming(scanner, 0)
    source = igtl.IgtlSource(server.url, retries=5, backoff_s=0.1)
    messages = []
    try:
        source.connect()
        loop = LiveProbeLoop(sc, source, notify=messages.append)
        moving = [loop.step() for _ in range(3)]
        stop.set()  # the stream stalls, the link stays up
        thread.join()
        stalled = [loop.step() for _ in range(2)]
        server.close()  # the server goes, and comes back on the same port
        server, stop, thread = _streaming(scanner, server.port)
        resumed = [loop.step() for _ in range(6)]
    finally:
        stop.set()
        server.close()
        source.close()
    assert all(r.stopped is None for r in moving) and np.any(moving[-1].v)
    for r in stalled:
        assert r.stopped.startswith("no valid features for") and "watchdog timeout 0.250 s" in r.stopped
        assert not np.any(r.v)
    assert messages[0].startswith("link lost at step") and messages[1].startswith("reconnected to")
    lost = [r for r in resumed if r.stopped == "link to the scanner lost; holding still"]
    assert lost and not any(np.any(r.v) for r in lost)
    assert resumed[-1].stopped is None and np.any(resumed[-1].v)  # fresh images: it goes on
    assert source.drops == 1 and source.reconnects == 1


@pytest.mark.slow
def test_live_instrument_loop_converges_as_the_simulated_one():
    # rotate180 on images: the simulated loop converges in its 600 steps; so must the live one
    server, url = _serve("rotate180", task="instrument")
    try:
        run = _servo("rotate180", url, 600, task="instrument")
        out, err = run.communicate(timeout=900)
    finally:
        server.kill()
        server.wait()
    assert run.returncode == 0, err
    res = json.loads(out)
    assert res["converged"] and res["id_switches"] == 0, res
    assert res["link"]["drops"] == 0 and res["link"]["command_round_trip"]["median_ms"] > 0


@pytest.mark.parametrize("argv, message", [
    (["--source", "igtl://127.0.0.1:1", "--rrd", "x.rrd"], "--rrd is an option of the simulated loop"),
    (["--source", "igtl://127.0.0.1:1"], "igtl://127.0.0.1:1: no OpenIGTLink server answers (after 5 attempts)"),
    (["--source", "igtl://:18944"], "expected igtl://HOST:PORT"),
])
def test_a_live_source_that_cannot_be_used_is_one_error_line(argv, message, capsys):
    from usvs.pipeline.cli import main

    assert main(["servo", "probe", *argv, "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("usvs: error: ") and message in err[0], err


@pytest.mark.parametrize("source, message", [
    ("http://x", "argument --source: must be igtl://HOST:PORT, a live scanner, got 'http://x'"),
    ("images", "(the simulator's frames: --features ideal|images)"),
])
def test_the_probes_source_is_a_live_link_or_refused(source, message, capsys):
    # a mistyped link must not fall through to the simulator and report "converged"
    from usvs.pipeline.cli import main

    with pytest.raises(SystemExit) as stop:
        main(["servo", "probe", "--source", source, "--no-progress"])
    assert stop.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[0].startswith("usage: ") and message in err[-1], err


def test_serve_stopped_by_a_signal_still_prints_its_json():
    # a server's normal end is Ctrl-C or SIGTERM: --json must still give its one object
    import signal

    proc, url = _serve("paper-1", "probe", "--json")
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 143, err
    res = json.loads(out)
    assert res["interrupted"] is True and res["url"] == url and res["frames_sent"] == 0 and res["wall_s"] > 0
    assert err.strip().splitlines()[-1] == "usvs: interrupted; everything written so far is kept"
