"""Every script in examples/ runs and does what its docstring says, through the public API only."""
import ast
import re
import subprocess
import sys
from pathlib import Path

import cv2
import pytest

import usvs

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"
#: an example is a short script
MAX_EXAMPLE_LINES = 40


def _run(*args: str, cwd: Path) -> str:
    r = subprocess.run([sys.executable, *args], cwd=cwd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    return r.stdout


@pytest.mark.parametrize("script", sorted(EXAMPLES.glob("*.py")), ids=lambda p: p.name)
def test_examples_are_short_and_use_only_the_api(script):
    text = script.read_text()
    assert len(text.splitlines()) <= MAX_EXAMPLE_LINES
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("usvs"):
            pytest.fail(f"{script.name} imports from {node.module}: examples use the top-level API")
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "usvs":
            assert node.attr in usvs.__all__, f"{script.name}: usvs.{node.attr} is not in the public API"


def test_render_and_track(tmp_path):
    out = _run(str(EXAMPLES / "render_and_track.py"), "12", cwd=tmp_path)
    median, worst = (float(v) for v in re.search(r"median ([\d.]+) px, max ([\d.]+) px", out).groups())
    assert median < 0.5 and worst < 1.5  # sub-pixel on the rendered truth


def test_probe_loop_converges_on_its_targets(tmp_path):
    out = _run(str(EXAMPLES / "probe_loop.py"), "400", cwd=tmp_path)
    error = float(re.search(r"feature error ([\d.]+) px", out).group(1))
    assert error < 2.0 and "held still 0 times" in out


def test_track_folder_plots_the_tracks(tmp_path):
    from usvs.pipeline.cli import main

    assert main(["render", "--scene", "strings", "--frames", "6", "--out", str(tmp_path / "seq"), "--no-progress"]) == 0
    out = _run(str(EXAMPLES / "track_folder.py"), str(tmp_path / "seq"), "613,175", "541,543", "--plot",
               str(tmp_path / "t.png"), cwd=tmp_path)
    assert out.count("over 6 frames") == 2
    plot = cv2.imread(str(tmp_path / "t.png"))
    assert plot is not None and plot.std() > 10  # a picture, not a blank


def test_instrument_step_turns_the_image(tmp_path):
    out = _run(str(EXAMPLES / "instrument_step.py"), cwd=tmp_path)
    law = [float(v) for v in re.search(r"law \(eq. 9\): u = w_y (\S+), d_dot (\S+), w_x (\S+), w_z (\S+)", out).groups()]
    servo = [float(v) for v in re.search(r"servo step:  u = (\S+), (\S+), (\S+), (\S+) ", out).groups()]
    assert abs(law[3]) > 1.0 and max(abs(v) for v in law[:3]) < 1e-6  # a pure turn about the beam axis
    assert servo == pytest.approx(law, abs=1e-4)  # the servo's step is the law's (rho = 1: delta is at its target)
