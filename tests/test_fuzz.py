"""Fuzz: broken files of every kind through every command that reads them.

Each case takes a valid file (a built-in render scene, probe or instrument scenario, a written
sequence) and breaks one field: a wrong type, NaN, infinity, a negative or a huge number, the field
missing, an unknown field beside it.  The command must end with exit status 0, or with exactly one
line ``usvs: error: ...`` and status 2: never a traceback, never a hang (each call has a deadline).
The default suite runs a seeded sample of the cases in-process (``usvs.pipeline.cli.main``) and one
in a real process; ``pytest -m slow`` runs them all.
"""
from __future__ import annotations

import json
import random
import re
import signal
import subprocess
import sys
import tomllib
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np
import pytest

from usvs.pipeline.cli import main
from usvs.pipeline.servo.instrument_scenario import INSTRUMENT_SCENARIO_DIR
from usvs.pipeline.servo.probe_scenario import SCENARIO_DIR
from usvs.render.presets import SCENE_DIR

#: what replaces a field's value (TOML text), or "missing" / "unknown"
BREAKS = ('"text"', "nan", "inf", "-inf", "-1", "1e300", "-1e300", "0", "[1, 2]", "{ a = 1 }", "true", "missing",
          "unknown")
#: seconds one command may take before the case counts as a hang
DEADLINE_S = 60
#: cases per file kind in the default suite (all of them with -m slow)
SAMPLE = 5

#: file kind -> (valid file, the command that reads it: FILE and OUT are filled in)
KINDS = {
    "render scene": (SCENE_DIR / "strings.toml", ["render", "--scene", "FILE", "--frames", "1", "--out", "OUT"]),
    "probe scenario": (SCENARIO_DIR / "paper-1.toml",
                       ["servo", "probe", "--scenario", "FILE", "--features", "ideal", "--steps", "2"]),
    "instrument scenario": (INSTRUMENT_SCENARIO_DIR / "rotate180.toml",
                            ["servo", "instrument", "--scenario", "FILE", "--source", "ideal", "--steps", "2"]),
}


def _leaves(table: dict, prefix=()):
    """Every scalar or list field of a parsed TOML document, as a key path."""
    for key, value in table.items():
        path = prefix + (key,)
        if isinstance(value, dict):
            yield from _leaves(value, path)
        elif isinstance(value, list) and value and isinstance(value[0], dict):
            yield from _leaves(value[0], path + (0,))
        else:
            yield path


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    return repr(float(v)) if isinstance(v, float) else str(v)


def _dump(doc: dict, prefix="") -> str:
    """A small TOML writer for the built-in files' shapes (tables, arrays of tables, inline values)."""
    lines, tables = [], []
    for key, value in doc.items():
        if isinstance(value, dict):
            tables.append((f"[{prefix}{key}]", value, f"{prefix}{key}."))
        elif isinstance(value, list) and value and all(isinstance(v, dict) for v in value):
            tables.extend((f"[[{prefix}{key}]]", v, f"{prefix}{key}.") for v in value)
        else:
            lines.append(f"{key} = {value}" if isinstance(value, _Raw) else f"{key} = {_toml_value(value)}")
    for header, table, sub in tables:
        lines += ["", header, _dump(table, sub)]
    return "\n".join(lines)


class _Raw(str):
    """A value written into the TOML as it is (the break's text)."""


def _broken(source: Path, path: tuple, how: str) -> str:
    doc = tomllib.loads(source.read_text())
    table = doc
    for key in path[:-1]:
        table = table[key]
    if how == "missing":
        del table[path[-1]]
    elif how == "unknown":
        table["no_such_field"] = 1
    else:
        table[path[-1]] = _Raw(how)
    return _dump(doc)


def _cases():
    out = []
    for kind, (source, _) in KINDS.items():
        for path in _leaves(tomllib.loads(source.read_text())):
            out += [(kind, path, how) for how in BREAKS]
    return out


ALL_CASES = _cases()
SAMPLED = [c for kind in KINDS for c in random.Random(23).sample([c for c in ALL_CASES if c[0] == kind], SAMPLE)]


@contextmanager
def _deadline(seconds: int, what: str):
    def hang(signum, frame):
        raise AssertionError(f"{what}: still running after {seconds} s (a hang)")

    previous = signal.signal(signal.SIGALRM, hang)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)


def assert_exit_0_or_one_error_line(argv: list[str], capsys):
    """Run ``usvs ARGV`` in-process: exit 0, or exactly one ``usvs: error:`` line and exit 2."""
    with _deadline(DEADLINE_S, " ".join(argv)):
        rc = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc in (0, 2), (rc, err)
    if rc == 2:
        assert len(err) == 1 and err[0].startswith("usvs: error: "), err


def _run_case(tmp_path, capsys, kind, path, how):
    source, argv = KINDS[kind]
    bad = tmp_path / f"broken-{kind.replace(' ', '-')}.toml"
    bad.write_text(_broken(source, path, how))
    assert_exit_0_or_one_error_line([str(bad) if a == "FILE" else str(tmp_path / "out") if a == "OUT" else a
                                     for a in argv] + ["--no-progress"], capsys)


@pytest.mark.parametrize("kind,path,how", SAMPLED, ids=[f"{k}:{'.'.join(map(str, p))}={h}" for k, p, h in SAMPLED])
def test_broken_scenario_files(tmp_path, capsys, kind, path, how):
    _run_case(tmp_path, capsys, kind, path, how)


@pytest.mark.slow
@pytest.mark.parametrize("kind,path,how", ALL_CASES,
                         ids=[f"{k}:{'.'.join(map(str, p))}={h}" for k, p, h in ALL_CASES])
def test_broken_scenario_files_all(tmp_path, capsys, kind, path, how):
    _run_case(tmp_path, capsys, kind, path, how)


# --- sequences ---------------------------------------------------------------------------------------

def _write_sequence(folder: Path, frame_line) -> Path:
    """A 2-frame usvs sequence of small PNGs whose second frame record is ``frame_line``."""
    folder.mkdir()
    header = {"type": "header", "format": "usvs-sequence", "version": 1,
              "parameters": {"probe": {"pixel_size_m": [5e-4, 5e-4], "width_px": 64, "height_px": 64}}}
    rng = np.random.default_rng(0)
    lines = [json.dumps(header)]
    for i in range(2):
        img = rng.integers(0, 60, (64, 64)).astype(np.uint8)
        cv2.circle(img, (20 + 20 * i, 32), 3, 255, -1)
        cv2.imwrite(str(folder / f"frame_{i:06d}.png"), img)
    truth = [{"name": "s", "kind": "string", "visible": True, "reason": None, "x_px": 20.0, "y_px": 32.0,
              "x_m": 0.0, "y_m": 0.0, "echo_x_px": 20.0, "echo_y_px": 32.0}]
    good = {"type": "frame", "index": 0, "file": "frame_000000.png", "pose_wMs": np.eye(4).tolist(), "truth": truth}
    lines.append(json.dumps(good))
    lines.append(frame_line(dict(good, index=1, file="frame_000001.png")))
    (folder / "sequence.jsonl").write_text("\n".join(lines) + "\n")
    return folder


SEQUENCE_BREAKS = {
    "int": lambda rec: "5", "list": lambda rec: "[1, 2]", "string": lambda rec: '"frame"', "garbage": lambda rec: "{",
    "no file": lambda rec: json.dumps({k: v for k, v in rec.items() if k != "file"}),
    "no truth": lambda rec: json.dumps({k: v for k, v in rec.items() if k != "truth"}),
    "truth text": lambda rec: json.dumps(rec | {"truth": "x"}),
    "truth nan": lambda rec: json.dumps(rec | {"truth": [rec["truth"][0] | {"x_px": "nan"}]}),
    "path out": lambda rec: json.dumps(rec | {"file": "../../../etc/hostname"}),
    "pose short": lambda rec: json.dumps(rec | {"pose_wMs": [[1, 0]]}),
    "index negative": lambda rec: json.dumps(rec | {"index": -1}),
    "unknown": lambda rec: json.dumps(rec | {"colour": 1}),
    "missing frame": lambda rec: json.dumps(rec | {"file": "frame_000099.png"}),
}


@pytest.mark.parametrize("name", sorted(SEQUENCE_BREAKS))
def test_broken_sequences(tmp_path, capsys, name):
    seq = _write_sequence(tmp_path / "seq", SEQUENCE_BREAKS[name])
    assert_exit_0_or_one_error_line(["track", str(seq), "--out", str(tmp_path / "t.csv"), "--points", "1",
                                     "--no-progress"], capsys)


# --- in a real process: no traceback, no block ---------------------------------------------------------

def _usvs(*argv, timeout=DEADLINE_S) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "usvs.pipeline.cli", *argv], capture_output=True, text=True,
                          timeout=timeout)


def test_a_fifo_as_scenario_does_not_block(tmp_path):
    import os

    fifo = tmp_path / "scene.toml"
    os.mkfifo(fifo)
    r = _usvs("render", "--scene", str(fifo), "--out", str(tmp_path / "o"), "--no-progress")
    assert r.returncode == 2 and r.stderr.strip() == f"usvs: error: render scene file {fifo}: not a regular file"


@pytest.mark.slow
@pytest.mark.parametrize("argv", [["servo", "probe", "--scenario", "/dev/zero"],
                                  ["render", "--scene", "/dev/zero", "--out", "{tmp}/o"],
                                  ["servo", "probe", "--features", "ideal", "--steps", "2", "--connect", "foo"],
                                  ["view", "/etc/hostname", "--screenshot", "{tmp}/k.png"],
                                  ["track", "/etc/hostname", "--out", "{tmp}/t.csv"],
                                  ["analyse", "p1", "--alpha-deg", "0:1e9:1e-3"]])
def test_bad_arguments_in_a_real_process(tmp_path, argv):
    r = _usvs(*[a.format(tmp=tmp_path) for a in argv])
    assert r.returncode == 2 and "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    if lines[0].startswith("usage: "):  # an option's value refused by argparse: its usage, then one error line
        assert re.match(r"^usvs [a-z ]+: error: argument ", lines[-1]), lines
    else:
        assert len(lines) == 1 and lines[0].startswith("usvs: error: "), lines
