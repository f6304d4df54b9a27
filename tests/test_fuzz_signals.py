"""SIGINT and SIGTERM on the commands that came after the hardening: ``usvs sweep``, ``usvs
calibrate --from``, ``usvs serve`` and ``usvs track`` on a PLUS recording.

Each command runs in a real process; once it is working (a row, a line or its URL written) the
signal is sent.  Promised: exit status 130 (SIGINT) or 143 (SIGTERM), the last stderr line
``usvs: interrupted; everything written so far is kept``, what was written complete (every CSV
line whole, the sweep's table readable with its rows, no half-written result file) and no traceback.
"""
from __future__ import annotations

import csv
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from usvs.pipeline.cli import INTERRUPTED_MESSAGE
from usvs.pipeline.io.plus_write import PlusSequenceWriter

DATA = Path(__file__).parent / "data" / "plus"
#: seconds a command may take to start working, and to stop after the signal
START_S, STOP_S = 120.0, 30.0
EXIT = {signal.SIGINT: 130, signal.SIGTERM: 143}


def _sigint_default():
    """In the child: SIGINT back to its default action (see tests/test_interrupt.py)."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def interrupt(argv: list[str], working, sig, tmp_path: Path) -> list[str]:
    """Run ``usvs ARGV`` until ``working()`` is true, send ``sig``; the checked stderr lines."""
    err_path = tmp_path / "stderr.txt"
    with open(err_path, "w") as err:
        proc = subprocess.Popen([sys.executable, "-m", "usvs.pipeline.cli", *argv], stdout=subprocess.DEVNULL,
                                stderr=err, preexec_fn=_sigint_default)
    try:
        deadline = time.monotonic() + START_S
        while not working() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert proc.poll() is None, err_path.read_text()[-2000:]
        assert working(), f"not working after {START_S} s: {err_path.read_text()[-2000:]}"
        proc.send_signal(sig)
        rc = proc.wait(timeout=STOP_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    text = err_path.read_text()
    lines = [line.split("\r")[-1] for line in text.strip().splitlines()]
    assert "Traceback" not in text, text[-3000:]
    assert rc == EXIT[sig], (rc, lines[-5:])
    assert lines[-1] == INTERRUPTED_MESSAGE, lines[-5:]
    return lines


def _csv_rows(path: Path) -> list[dict]:
    """Every row of a CSV, each with all its columns (a torn last line would have fewer)."""
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert rows and all(None not in r and all(v is not None for v in r.values()) for r in rows), rows[-1:]
    return rows


def _long_plus(path: Path, frames: int = 3000) -> Path:
    """A long compressed recording of a moving dot: long enough to be interrupted while tracked."""
    rng = np.random.default_rng(3)
    with PlusSequenceWriter(path, (0.2, 0.2)) as w:
        for k in range(frames):
            img = rng.integers(0, 40, (64, 80)).astype(np.uint8)
            x = 20 + (k % 40)
            img[30:34, x:x + 4] = 250
            w.append(img, {"ProbeToTracker": np.eye(4)}, 0.03 * k)
    return path


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_track_on_a_plus_recording(tmp_path, sig):
    rec = _long_plus(tmp_path / "long.igs.mha")
    out = tmp_path / "t.csv"

    def working():
        return out.exists() and out.stat().st_size > 2000

    interrupt(["track", str(rec), "--out", str(out), "--points", "1", "--seed", "22,32"], working, sig, tmp_path)
    rows = _csv_rows(out)
    assert int(rows[-1]["frame"]) < 2999  # stopped before the end


SWEEP_SPEC = """name = "long"
seed = 0
[[study]]
name = "a"
task = "probe"
set = { scenario = "paper-1", features = "ideal", steps = 300 }
random = { samples = 400, "perturb.translation_mm" = { uniform = [0, 5] } }
"""


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_sweep(tmp_path, sig):
    from usvs.pipeline.sweep.table import read_rows

    spec = tmp_path / "long.toml"
    spec.write_text(SWEEP_SPEC)
    out = tmp_path / "s.csv"
    journal = tmp_path / "s.csv.journal.jsonl"

    def working():
        return journal.exists() and journal.read_text().count("\n") >= 2

    interrupt(["sweep", str(spec), "--workers", "1", "--out", str(out)], working, sig, tmp_path)
    rows = read_rows(out)
    assert 2 <= len(rows) < 400 and not journal.exists()  # the table holds the rows; the journal was taken in
    assert {r["run_id"] for r in _csv_rows(out)} == {r["run_id"] for r in rows}


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_calibrate_from_a_recording(tmp_path, sig):
    out, xml = tmp_path / "c.json", tmp_path / "c.xml"
    err = tmp_path / "stderr.txt"

    def working():  # the progress bar is counting frames
        return err.exists() and "N-wire dots" in err.read_text() and "/293" in err.read_text()

    interrupt(["calibrate", "--from", str(DATA / "fCal_Test_Calibration_3NWires_fCal2.0.igs.mha"), "--validation",
               str(DATA / "fCal_Test_Validation_3NWires_fCal2.0.igs.mha"), "--phantom",
               str(DATA / "PlusDeviceSet_fCal_Sim_SpatialCalibration_2.0.xml"), "--out", str(out),
               "--plus-xml", str(xml)], working, sig, tmp_path)
    assert not out.exists() and not xml.exists()  # no half result: nothing was solved yet


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_serve(tmp_path, sig):
    err = tmp_path / "stderr.txt"

    def working():
        return err.exists() and "igtl://" in err.read_text()

    interrupt(["serve", "--port", "0", "--rate", "50"], working, sig, tmp_path)
