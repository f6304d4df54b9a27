"""The live link over OpenIGTLink: messages through real sockets, and ``usvs serve`` + ``usvs servo
--source igtl://`` as two processes on localhost (a free port each time)."""
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from usvs.pipeline.io import igtl
from usvs.pipeline.servo.probe import SCENARIO_DIR

URL_WAIT_S = 60.0  # a loaded machine imports slowly


def _near_target_scenario(tmp_path: Path) -> Path:
    """paper-1 started a few mm and 1 deg from where it converges, gain 4: 5 px after ~11 steps."""
    text = (SCENARIO_DIR / "paper-1.toml").read_text()
    text = text.replace("translation_m = [-0.12, -0.08, 0.1]\nrxyz_deg = [-60.0, -160.0, 90.0]",
                        "translation_m = [0.004, -0.003, 0.002]\nrxyz_deg = [-41.0, -119.0, 129.0]")
    text = text.replace("gain = 0.8 ", "gain = 4.0 ").replace("steps = 800", "steps = 80")
    text = text.replace("soft_start_steps = 25", "soft_start_steps = 5")
    text = text[:text.index("[[task.references]]\nfrom_step = 400")] + text[text.index("[estimator]"):]
    path = tmp_path / "near.toml"
    path.write_text(text)
    return path


def _serve(scenario: Path) -> tuple[subprocess.Popen, str]:
    """Start ``usvs serve`` on a free port; (process, its igtl:// URL read from its first line)."""
    proc = subprocess.Popen([sys.executable, "-m", "usvs.pipeline.cli", "serve", "--scenario", str(scenario),
                             "--port", "0", "--rate", "50"], stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + URL_WAIT_S
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if "igtl://" in line:
            return proc, next(w for w in line.split() if w.startswith("igtl://"))
        if proc.poll() is not None:
            break
    proc.kill()
    pytest.fail(f"usvs serve did not start: {line!r}")


def _servo(scenario: Path, url: str, steps: int) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "usvs.pipeline.cli", "servo", "probe", "--scenario", str(scenario),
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
        run = _servo(scenario, url, 80)  # the loop in its own process
        out, err = run.communicate(timeout=120)
        assert run.returncode == 0, err
        res = json.loads(out)
        link = res["link"]
        # on target and oriented; the true crossings within the tracker's bias where the two echoes
        # join (1.2 px in the simulated loop on this scenario, 1-3 px seen live: other frames, other speckle)
        assert res["final_error_px"] < 1.5 and res["theta_u_final_deg"] < 0.5 and not res["stopped_reason"], res
        assert res["final_true_error_px"] < 5.0, res
        assert link["images_received"] >= 80 and link["drops"] == 0 and link["iterations_per_s"] > 0
        for key in ("image_latency", "command_round_trip", "command_to_image"):
            fig = link[key]  # measured on the socket: finite, positive, below a second on localhost
            assert fig["count"] >= 60 and 0 < fig["min_ms"] <= fig["median_ms"] < 1000, (key, fig)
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
