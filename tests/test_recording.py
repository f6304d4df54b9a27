"""What a user sees: the Rerun recording (layout, names, units), live viewing, the viewer's
screenshot, and the --plots figures."""
import json
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import needs_vulkan
from rerun.chunk import RrdReader

from usvs.pipeline.cli import build_parser, main
from usvs.pipeline.io.layouts import SERIES_VIEWS, TARGET_COLOR
from usvs.pipeline.io.live import DEFAULT_URL

#: every command that records, with its required arguments
RECORDING_COMMANDS = (["render", "--out", "o"], ["track", "in", "--out", "t.csv"], ["servo", "probe"],
                      ["servo", "instrument"], ["calibrate"], ["demo"])


def _chunks(rrd):
    return RrdReader(str(rrd)).stream().to_chunks()


def _column(chunk, component: str):
    """The values of ``component`` (e.g. ``SeriesLines:names``) in ``chunk``, one per row."""
    rb = chunk.to_record_batch()
    for i, f in enumerate(rb.schema):
        if f.metadata and f.metadata.get(b"rerun:component", b"").decode() == component:
            return rb.column(i).to_pylist()
    return []


@pytest.mark.parametrize("argv", RECORDING_COMMANDS, ids=lambda a: " ".join(a[:2]))
def test_every_recording_command_takes_the_rerun_options(argv):
    parser = build_parser()
    assert parser.parse_args(argv + ["--save", "a.rrd"]).rrd == "a.rrd"
    assert parser.parse_args(argv + ["--rrd", "b.rrd"]).rrd == "b.rrd"  # --rrd is --save
    args = parser.parse_args(argv + ["--connect", "--spawn", "--serve"])
    assert args.connect == DEFAULT_URL and args.spawn and args.serve
    assert parser.parse_args(argv + ["--connect", "rerun+http://127.0.0.1:1/proxy"]).connect.endswith(":1/proxy")
    default = parser.parse_args(argv).rrd
    assert default == ("usvs-demo.rrd" if argv == ["demo"] else None)


def test_probe_recording_names_units_and_layout(tmp_path, capsys):
    rrd = tmp_path / "p.rrd"
    assert main(["servo", "probe", "--features", "ideal", "--steps", "3", "--save", str(rrd), "--no-progress"]) == 0
    assert "never within 5 px" in capsys.readouterr().out  # not "5 px at iteration None"
    chunks = _chunks(rrd)
    assert RrdReader(str(rrd)).blueprints(), "the layout is sent as a blueprint"
    timelines = {n for c in chunks for n in c.timeline_names}
    assert timelines == {"iteration", "time", "log_time"}  # as the recording's docstring says
    paths = {c.entity_path for c in chunks}
    for entity in ("/world/probe/body", "/world/probe/axes", "/world/probe/plane", "/world/strings/string1/label",
                   "/world/strings/string2/label", "/image/target", "/image/tracks"):
        assert entity in paths, entity
    series = sorted(p for p in paths if p.startswith("/plots/"))
    origins = [o for o, _ in SERIES_VIEWS["probe"]]
    assert all(any(p.startswith(f"/{o}/") for o in origins) for p in series)  # every series is in a view
    assert all(n.endswith(")") and "(" in n for _, n in SERIES_VIEWS["probe"])  # each view has its unit
    names = {c.entity_path: _column(c, "SeriesLines:names")[-1][0] for c in chunks if c.entity_path in series}
    assert names["/plots/features/P1/x_px"] == "P1 x (px)" and names["/plots/w/z"] == "w_z (rad/s)"
    assert names["/plots/theta_u_deg/true"] == "|theta u| true (deg)"
    labels = [c for c in chunks if c.entity_path == "/image/tracks"][0]
    assert _column(labels, "Points2D:labels")[-1] == ["P1", "P2"]  # the state is the colour, not text
    layout = [c for c in chunks if c.entity_path == "/__properties/usvs"][0]
    assert _column(layout, "layout")[-1] == ["probe"]
    eye = np.array(_column(layout, "eye_position")[-1]), np.array(_column(layout, "eye_target")[-1])
    from usvs.pipeline.servo.probe import load_probe_scenario

    sc = load_probe_scenario("paper-1")
    x0, x1, y0, y1 = sc.render_scenario().probe.extent_m
    half_diagonal = 0.5 * np.hypot(x1 - x0, y1 - y0) * sc.pixel_true_m[0] / sc.render_scenario().probe.pixel_size_m[0]
    assert np.linalg.norm(eye[1] - sc.start.translation) < 0.2 * half_diagonal  # looking at the image plane
    assert half_diagonal < np.linalg.norm(eye[0] - eye[1]) < 4 * half_diagonal  # from where it fills the view


# the server, stopped by a signal, leaves its --save file without the footer a closed file has
@pytest.mark.filterwarnings("ignore:RRD file has no footer")
def test_live_connect_streams_the_run(tmp_path):
    """--connect: the run arrives, step by step, at a Rerun server (here one saving what it gets)."""
    exe = str(Path(sys.executable).parent / "rerun")
    from usvs.pipeline.io.screenshot import free_port, stop_process_group

    port = free_port()
    live = tmp_path / "live.rrd"
    server = subprocess.Popen([exe, "--port", str(port), "--bind", "127.0.0.1", "--save", str(live)],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        time.sleep(1.0)
        assert main(["servo", "probe", "--features", "ideal", "--steps", "4", "--no-progress",
                     "--connect", f"rerun+http://127.0.0.1:{port}/proxy"]) == 0
        time.sleep(1.0)
    finally:
        stop_process_group(server)
    rows = sum(c.num_rows for c in _chunks(live) if c.entity_path == "/world/probe")
    assert rows == 4


def test_probe_plots_and_contact_sheet(tmp_path):
    import usvs
    from usvs.pipeline.io.plots import probe_theta_u_deg, write_probe_plots

    sc = usvs.load_probe_scenario("paper-2")
    _, recs = usvs.run_probe_servo(sc, "ideal", steps=20)
    est, true = probe_theta_u_deg(recs, sc)  # the components agree with the controller's norms
    assert np.allclose(np.linalg.norm(est, axis=1), [r.theta_u_deg for r in recs], atol=1e-6)
    assert np.allclose(np.linalg.norm(true, axis=1), [r.theta_u_true_deg for r in recs], atol=1e-6)
    assert abs(np.linalg.norm(true[-1]) - np.linalg.norm(est[-1])) > 1.0  # paper-2: the two differ
    lines = [r.line for r in sc.render_scenario().scene.reflectors]
    out = write_probe_plots(tmp_path, recs, sc, lines)
    assert [p.name for p in out] == ["coordinates_theta_u.png", "trajectories.png", "line_directions.png", "index.png"]
    sheet = cv2.imread(str(out[-1]))
    assert sheet.shape[0] > 800 and sheet.shape[1] > 1000


def test_instrument_plot_titles_and_fulcrum_bound():
    from usvs.pipeline.io.plots import _instrument_title

    base = {"scenario": "rotate180", "gain_adaptation": True, "fulcrum": "closed", "robot_integration_hz": None}
    assert "gain adaptation" not in _instrument_title(base | {"features": "s1"})  # it acts on s2's delta only
    assert "gain adaptation on" in _instrument_title(base | {"features": "s2"})
    assert "25 Hz" in _instrument_title(base | {"features": "s2", "robot_integration_hz": 25.0})


@needs_vulkan
def test_view_screenshot_shows_the_answer(tmp_path, capsys):
    """What a user must see: the target's colour at the target pixel, the feature series drawn,
    the image plane in the 3-D view; at the last iteration, after the whole file has loaded."""
    rrd = tmp_path / "run.rrd"
    assert main(["servo", "probe", "--steps", "30", "--rrd", str(rrd), "--no-progress"]) == 0
    capsys.readouterr()
    shot = tmp_path / "shot.png"
    assert main(["view", str(rrd), "--screenshot", str(shot), "--each-view", "--window-size", "1280x800"]) == 0
    assert "at iteration 29" in capsys.readouterr().out
    image = cv2.imread(str(tmp_path / "shot_image_px.png"))
    content = np.argwhere(image.max(axis=2) > 60)  # the B-mode frame's extent in the view
    (y0, x0), (y1, x1) = content.min(axis=0), content.max(axis=0)
    green = np.argwhere((image[..., 1] > 200) & (image[..., 2] < 90) & (image[..., 0] < 90))
    assert len(green) > 20
    gy, gx = green.mean(axis=0)
    target = ((gx - x0) / (x1 - x0) * 720, (gy - y0) / (y1 - y0) * 576)
    assert np.hypot(target[0] - 360, target[1] - 288) < 15, target  # paper-1's target (360, 288)
    assert TARGET_COLOR == (0, 255, 0)
    plot = cv2.imread(str(tmp_path / "shot_image_coordinates_px.png"))
    hsv = cv2.cvtColor(plot, cv2.COLOR_BGR2HSV)
    assert int(((hsv[..., 1] > 120) & (hsv[..., 2] > 120)).sum()) > 500  # the coloured series lines
    scene = cv2.imread(str(tmp_path / "shot_scene_f_0_m.png")).astype(int)
    outline = (np.abs(scene - 200) < 20).all(axis=2).sum()  # the image plane's outline
    assert outline > 100
    shown = json.dumps(sorted(p.name for p in tmp_path.iterdir()))
    assert "shot.png" in shown
