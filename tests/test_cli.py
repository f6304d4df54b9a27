import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from usvs.pipeline.cli import build_parser, main
from usvs.pipeline.io.sequence import iter_sequence_frames, read_sequence_header
from usvs.render.bmode import STAGES


def test_help_for_every_command(capsys):
    parser = build_parser()
    for argv in (["--help"], ["demo", "--help"], ["render", "--help"], ["scenes", "--help"], ["bench", "--help"],
                 ["bench", "render", "--help"], ["bench", "track", "--help"], ["track", "--help"], ["servo", "--help"],
                 ["servo", "probe", "--help"], ["servo", "instrument", "--help"], ["analyse", "--help"],
                 ["analyse", "p1", "--help"], ["calibrate", "--help"], ["bench", "servo", "--help"], ["view", "--help"]):
        with pytest.raises(SystemExit) as exc:
            parser.parse_args(argv)
        assert exc.value.code == 0
        out = capsys.readouterr().out
        assert "usage: usvs" in out


def test_render_writes_frames_truth_and_recording(tmp_path, capsys):
    out = tmp_path / "seq"
    rrd = tmp_path / "run.rrd"
    code = main(["render", "--scene", "strings", "--frames", "4", "--out", str(out), "--rrd", str(rrd),
                 "--json", "--no-progress"])
    assert code == 0
    res = json.loads(capsys.readouterr().out)
    assert res["frames"] == 4 and res["scene"] == "strings"
    header = read_sequence_header(out)
    assert header["parameters"]["probe"]["width_px"] == 720
    frames = list(iter_sequence_frames(out))
    assert [f["index"] for f in frames] == [0, 1, 2, 3]
    img = cv2.imread(str(out / frames[0]["file"]), cv2.IMREAD_GRAYSCALE)
    assert img.shape == (576, 720)
    t = frames[0]["truth"][0]
    assert t["visible"] and abs(t["x_px"] - 613.2) < 0.5 and abs(t["y_px"] - 175.2) < 0.5
    # the recording holds every frame, the truth points and the probe poses
    from rerun.chunk import RrdReader

    rows = {}
    for chunk in RrdReader(str(rrd)).store().stream().to_chunks():
        rows[str(chunk.entity_path)] = rows.get(str(chunk.entity_path), 0) + chunk.num_rows
    for entity in ("/image/bmode", "/image/truth", "/world/probe", "/plots/truth/string1/x_px"):
        assert rows.get(entity) == 4, (entity, rows.get(entity))


def test_render_sequence_feeds_back_through_the_reader(tmp_path):
    out = tmp_path / "inst"
    assert main(["render", "--scene", "instrument", "--motion", "periodic", "--frames", "3", "--out", str(out),
                 "--no-progress"]) == 0
    recs = list(iter_sequence_frames(out))
    poses = [np.array(r["pose_wMs"]) for r in recs]
    assert not np.allclose(poses[0], poses[2])  # the heart moves
    assert {t["name"] for t in recs[0]["truth"]} == {"jaw1", "jaw2", "shaft"}


def test_bad_scenario_file_gives_one_line_error(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text("[probe]\nwidth_pix = 3\n[strings]\n")
    assert main(["render", "--scene", str(bad), "--frames", "1", "--out", str(tmp_path / "o"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "bad.toml" in err and "width_pix" in err
    broken = tmp_path / "broken.toml"
    broken.write_text("[probe\n")
    assert main(["render", "--scene", str(broken), "--frames", "1", "--out", str(tmp_path / "o")]) == 2
    assert "not valid TOML" in capsys.readouterr().err
    assert main(["render", "--scene", "nosuchscene", "--frames", "1", "--out", str(tmp_path / "o")]) == 2
    assert "nosuchscene" in capsys.readouterr().err


@pytest.mark.parametrize("cmd", [["render", "--out", "o"], ["servo", "probe"], ["servo", "instrument"], ["calibrate"]])
def test_a_negative_seed_is_refused_before_anything_runs(cmd, capsys):
    with pytest.raises(SystemExit) as exc:
        main(cmd + ["--seed", "-1", "--no-progress"])
    assert exc.value.code == 2 and "argument --seed: must be >= 0, got -1" in capsys.readouterr().err


def test_bad_value_in_scenario_names_the_field(tmp_path, capsys):
    bad = tmp_path / "neg.toml"
    bad.write_text("[probe]\ncenter_frequency_hz = -3\n[strings]\n")
    assert main(["render", "--scene", str(bad), "--frames", "1", "--out", str(tmp_path / "o")]) == 2
    assert "probe.center_frequency_hz" in capsys.readouterr().err


def test_user_scenario_with_three_strings(tmp_path, capsys):
    src = Path(__file__).resolve().parents[1] / "render" / "scenes" / "strings.toml"
    text = src.read_text() + '\n[[strings.lines]]\nname = "string3"\npoint_m = [0.0, 0.0, 0.0]\ndirection = [0.0, 0.7071, 0.7071]\n'
    user = tmp_path / "three.toml"
    user.write_text(text)
    out = tmp_path / "o"
    assert main(["render", "--scene", str(user), "--frames", "1", "--out", str(out), "--no-progress"]) == 0
    names = [t["name"] for t in next(iter_sequence_frames(out))["truth"]]
    assert names == ["string1", "string2", "string3"]


def test_demo_and_bench_json(tmp_path, capsys):
    rrd = tmp_path / "demo.rrd"
    assert main(["demo", "--steps", "5", "--rrd", str(rrd), "--json", "--no-progress"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["steps"] == 5 and res["features"] == "images" and rrd.exists()
    assert main(["bench", "render", "--frames", "5", "--json", "--no-progress"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["ms_per_frame_min"] <= res["ms_per_frame"] <= res["ms_per_frame_p95"]
    for key in ("fps", "ms_per_frame", "speckle_snr", "image_size", "ratio_to_target", "memory_growth_mb"):
        assert key in res
    assert res["image_size"] == [720, 576] and res["fps"] > 0
    assert abs(res["speckle_snr"] - 1.913) < 0.1
    assert res["speckle_shift_error_px"] < 0.2  # the speckle moved with the tissue, measured to sub-pixel
    steal = res["cpu_steal_fraction"]  # the host's share of the CPU while it ran (None off Linux)
    assert steal is None or 0.0 <= steal <= 1.0
    stages = res["stage_ms_per_frame"]  # where a frame's time goes: every stage timed, within the frame
    assert tuple(stages) == STAGES
    assert all(v > 0 for v in stages.values()) and sum(stages.values()) < 5 * res["ms_per_frame"]


def test_console_script_runs():
    r = subprocess.run([sys.executable, "-m", "usvs.pipeline.cli", "scenes", "--json"], capture_output=True, text=True)
    assert r.returncode == 0
    listing = json.loads(r.stdout)
    assert set(listing["render"]["scenarios"]) >= {"strings", "instrument"}
    assert set(listing["servo probe"]["scenarios"]) >= {"paper-1", "paper-2"}
    assert set(listing["servo instrument"]["scenarios"]) >= {"rotate180", "large-displacement", "fulcrum", "heartbeat"}


class _Noticed(Exception):
    """Raised in place of the compilation notice: the command stops before its work."""


def _tiny_sequence(folder: Path) -> Path:
    """Two 80 x 64 PNG frames with two bright blobs, one of them moving."""
    folder.mkdir()
    for k in range(2):
        img = np.zeros((64, 80), np.uint8)
        img[30:33, 20 + k: 23 + k] = img[30:33, 50: 53] = 220
        cv2.imwrite(str(folder / f"f{k}.png"), img)
    return folder


IMAGES = ("render", "vision")


@pytest.mark.parametrize("argv, parts", [
    (["render", "--out", "seq"], ("render",)),
    (["servo", "probe"], IMAGES),
    (["servo", "instrument", "--source", "images"], IMAGES),
    (["servo", "instrument", "--scenario", "heartbeat"], IMAGES),  # its source: images
    (["track", "frames", "--out", "t.csv"], ("vision",)),
    (["calibrate"], IMAGES),
    (["bench", "render"], ("render",)),
    (["bench", "track"], IMAGES),
    (["bench", "servo"], IMAGES),
])
def test_a_long_command_says_first_when_the_kernels_are_not_compiled_yet(argv, parts, monkeypatch, tmp_path):
    from usvs.pipeline.cli import common

    monkeypatch.chdir(tmp_path)
    _tiny_sequence(tmp_path / "frames")
    asked = []
    monkeypatch.setattr(common, "kernels_cached", lambda p: asked.append(tuple(p)) or False)

    def stop(message):
        raise _Noticed(message)

    monkeypatch.setattr(common, "_print_to_stderr", stop)
    with pytest.raises(_Noticed, match="compiling the kernels"):
        main(argv + ["--no-progress"])
    assert asked == [parts]


def test_the_compilation_notice_is_one_line_on_stderr_and_only_when_not_cached(monkeypatch, tmp_path, capsys):
    from usvs.pipeline.cli import common

    monkeypatch.setattr(common, "kernels_cached", lambda parts: False)
    assert main(["render", "--frames", "1", "--out", str(tmp_path / "a"), "--json", "--no-progress"]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out)["frames"] == 1  # stdout: the JSON object alone
    assert err == common.COMPILING_MESSAGE + "\n"
    monkeypatch.setattr(common, "kernels_cached", lambda parts: True)
    assert main(["render", "--frames", "1", "--out", str(tmp_path / "b"), "--no-progress"]) == 0
    assert capsys.readouterr().err == ""
    # exact crossings compile no kernel worth a notice: the cache is not even looked at
    monkeypatch.setattr(common, "kernels_cached", lambda parts: pytest.fail("looked at the cache"))
    assert main(["servo", "probe", "--features", "ideal", "--steps", "1", "--json", "--no-progress"]) == 0
    assert capsys.readouterr().err == ""


def test_the_cache_check_reads_numbas_own_index(tmp_path, monkeypatch):
    """A kernel module counts as cached once numba has written machine code for one of its kernels."""
    import importlib

    from usvs.pipeline.cli import common

    (tmp_path / "usvs_cache_probe.py").write_text(
        "import numba\n\n\n@numba.njit(cache=True)\ndef add_one(x):\n    return x + 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    module = importlib.import_module("usvs_cache_probe")
    assert not common._module_cached(module)
    assert module.add_one(1) == 2
    assert common._module_cached(importlib.reload(module))


def test_unreadable_cache_internals_give_no_notice(monkeypatch):
    """Where numba's cache index cannot be read (its internals moved), the work goes on unannounced."""
    from numba.core.caching import IndexDataCacheFile

    import usvs.render.imaging
    from usvs.pipeline.cli import common

    def moved(self):
        raise AttributeError("moved")

    monkeypatch.setattr(IndexDataCacheFile, "_load_index", moved)
    assert common._module_cached(usvs.render.imaging)


def test_every_kernel_module_named_holds_cached_kernels():
    import importlib

    from numba.core.caching import FunctionCache
    from numba.core.dispatcher import Dispatcher

    from usvs.pipeline.cli.common import KERNEL_MODULES

    for name in (n for names in KERNEL_MODULES.values() for n in names):
        module = importlib.import_module(name)
        kernels = [v for v in vars(module).values() if isinstance(v, Dispatcher)]
        assert any(isinstance(k._cache, FunctionCache) for k in kernels), name


def test_the_kernels_are_compiled_after_the_notice_before_the_work(monkeypatch):
    """No progress bar's first tick holds the compilation: the notice compiles them right away."""
    from usvs.pipeline.cli import common

    events = []
    monkeypatch.setattr(common, "kernels_cached", lambda parts: False)
    assert common.announce_kernel_compilation(("render", "vision"), notify=events.append,
                                              warm=lambda parts: events.append(("warm", tuple(parts))))
    assert events == [common.COMPILING_MESSAGE, ("warm", ("render", "vision"))]
    monkeypatch.setattr(common, "kernels_cached", lambda parts: True)
    assert not common.announce_kernel_compilation(("render",), notify=events.append, warm=pytest.fail)
    common.warm_kernels(("render", "vision"))  # runs: a small render and detection
