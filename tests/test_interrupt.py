"""The render kernels work in parts, so that Ctrl-C / SIGTERM act within a second (issue 23)."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

import usvs.render.bmode as bmode
import usvs.render.speckle as speckle
from usvs.render import load_scenario
from usvs.render.bmode import Renderer
from usvs.render.presets import SCENE_DIR

INTERRUPTED_MESSAGE = "usvs: interrupted; everything written so far is kept"
#: a frame above the default size limit (2048 x 2048), in dense tissue (~7e6 scatterer cells)
LARGE_SCENE_EDITS = {"width_px = 720": "width_px = 2200", "height_px = 576": "height_px = 2000",
                     "pixel_size_m = [0.0005, 0.0005]": "pixel_size_m = [0.00016, 0.00016]",
                     'kind = "water"': 'kind = "tissue"\nscatterers_per_cell = 30.0'}
LARGE_FRAME_PIXELS = 2200 * 2000
#: the issue's bound on the time from the signal to the exit
LATENCY_S = 1.5


def _sigint_default():
    """In the child before exec: SIGINT back to its default action, so that Python installs its
    KeyboardInterrupt handler even when the test runner was started with SIGINT ignored (a
    background job of a non-interactive shell, as some CI runners start it)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _large_scene(tmp_path: Path) -> Path:
    text = (SCENE_DIR / "strings.toml").read_text()
    for old, new in LARGE_SCENE_EDITS.items():
        assert old in text
        text = text.replace(old, new)
    path = tmp_path / "large.toml"
    path.write_text(text)
    return path


def test_sigint_during_a_large_frame_ends_the_render_within_a_second(tmp_path):
    scene = _large_scene(tmp_path)
    err_path = tmp_path / "stderr.txt"
    first = tmp_path / "out" / "frame_000000.png"
    with open(err_path, "w") as err:
        proc = subprocess.Popen([sys.executable, "-m", "usvs.pipeline.cli", "render", "--scene", str(scene),
                                 "--frames", "200", "--max-frame-pixels", str(LARGE_FRAME_PIXELS),
                                 "--out", str(tmp_path / "out")], stdout=subprocess.DEVNULL, stderr=err,
                                preexec_fn=_sigint_default)
    try:
        deadline = time.monotonic() + 60.0
        while not first.exists() and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.02)  # the first frame written: the render loop is running
        assert proc.poll() is None, err_path.read_text()
        time.sleep(0.2)  # inside the next frame's kernels
        sent = time.monotonic()
        proc.send_signal(signal.SIGINT)
        rc = proc.wait(timeout=30)
        latency = time.monotonic() - sent
    finally:
        if proc.poll() is None:
            proc.kill()
    lines = err_path.read_text().strip().splitlines()
    assert rc == 130, lines[-3:]
    assert lines[-1] == INTERRUPTED_MESSAGE
    assert latency < LATENCY_S, f"{latency:.2f} s from SIGINT to exit"
    assert first.stat().st_size > 0


def test_kernels_in_small_parts_give_the_same_frame(monkeypatch):
    """Splat, PSF filter and scan conversion called in many small parts: the same bits as in one."""
    sc = load_scenario("strings", medium="tissue", geometry="convex")
    renderer = Renderer(sc.probe, sc.scene)
    pose = sc.start
    whole = renderer.render(pose, frame_index=1).image.copy()
    monkeypatch.setattr(speckle, "SPLAT_CELLS_PER_CALL", 3000)
    monkeypatch.setattr(bmode, "PART_SAMPLES", 5000)
    parts = renderer.render(pose, frame_index=1).image
    assert whole.any()
    np.testing.assert_array_equal(parts, whole)
