"""Fuzz, part 2: the file kinds and commands that came after ``test_fuzz.py``.

PLUS sequences (``.igs.mha``, ``.seq.mha``, ``.mhd`` + ``.raw`` / ``.zraw``, ``.igs.nrrd``,
``.seq.nrrd``) through ``usvs track`` and ``usvs calibrate --from``; PLUS device-set XML through
``usvs calibrate --phantom``; DICOM through ``usvs track``; sweep specs through ``usvs sweep``;
``--faults`` and the ``[timing]`` / ``[safety]`` / ``[faults]`` tables of a scenario through
``usvs servo``; bad arguments of ``serve``, ``--source igtl://``, ``view``, ``analyse`` and ``bench``.
Each case is generated from a valid file with one thing broken (a wrong type, NaN, infinity, a
negative or huge number, a field missing or unknown, a lie about a size, truncation, an XML bomb)
and must end with exit status 0 (1 where a command defines it: a calibration not solved), or with
exactly one line ``usvs: error: ...`` and status 2; never a traceback, never a hang (a deadline per
case), never a huge allocation (the cases meant to allocate gigabytes run in a process whose address
space is limited).  The default suite runs a seeded sample; ``pytest -m slow`` runs them all.
"""
from __future__ import annotations

import gzip
import json
import random
import resource
import subprocess
import sys
import tomllib
import warnings
import zlib
from pathlib import Path

import numpy as np
import pytest

from test_fuzz import BREAKS, _broken, _deadline, _dump, _leaves
from usvs.pipeline.cli import main
from usvs.pipeline.io.plus_write import write_plus_sequence
from usvs.pipeline.servo.probe_scenario import SCENARIO_DIR
from usvs.pipeline.sweep.spec import SPEC_DIR

DATA = Path(__file__).parent / "data" / "plus"
DEVICE_SET = DATA / "PlusDeviceSet_fCal_Sim_SpatialCalibration_2.0.xml"
#: seconds one command may take before the case counts as a hang
DEADLINE_S = 60
#: cases per kind in the default suite
SAMPLE = 3
#: address space (bytes) of the processes that run the cases meant to allocate gigabytes
MEMORY_LIMIT = 3 << 30


#: warnings Python does not show by default
HIDDEN_WARNINGS = (DeprecationWarning, PendingDeprecationWarning, ImportWarning, ResourceWarning)


def check_outcome(rc: int, err: str, allowed=(0, 2)):
    """Exit 0 (or another defined status), or exactly one ``usvs: error:`` line and exit 2."""
    lines = [line.split("\r")[-1] for line in err.strip().split("\n")]  # a progress bar's last state per line
    lines = [line for line in lines if line.strip()]
    assert "Traceback" not in err, err
    assert rc in allowed, (rc, lines)
    if rc == 2 and lines and lines[0].startswith("usage: "):  # argparse: its usage, then one error line
        assert lines[-1].startswith("usvs ") and ": error: argument " in lines[-1], lines
    elif rc == 2:
        errors = [line for line in lines if not line.startswith("usvs: warning: ")]
        assert len(errors) == 1 and errors[0].startswith("usvs: error: "), lines


def run_in_process(argv: list[str], capsys, allowed=(0, 2)) -> str:
    """``usvs ARGV`` in this process under a deadline; the outcome checked; its stderr.  A Python
    warning (numpy's overflow...) counts as an extra stderr line the user would see."""
    with _deadline(DEADLINE_S, " ".join(argv)), warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            rc = main(argv)
        except SystemExit as exc:  # argparse refused an option's value
            rc = exc.code
    err = capsys.readouterr().err
    check_outcome(rc, err, allowed)
    shown = [f"{w.category.__name__}: {w.message}" for w in caught if not issubclass(w.category, HIDDEN_WARNINGS)]
    assert not shown, shown
    return err


def assert_error(err: str, expected: str | None):
    """When a fixed case says what the error line must contain: it does."""
    if expected is not None:
        assert f"usvs: error: " in err and expected in err, err


def _limit_memory():
    resource.setrlimit(resource.RLIMIT_AS, (MEMORY_LIMIT, MEMORY_LIMIT))


def run_in_process_limited(argv: list[str], allowed=(0, 2), timeout=DEADLINE_S) -> str:
    """``usvs ARGV`` in a child process with at most :data:`MEMORY_LIMIT` of address space."""
    r = subprocess.run([sys.executable, "-m", "usvs.pipeline.cli", *argv], capture_output=True, text=True,
                       timeout=timeout, preexec_fn=_limit_memory)
    check_outcome(r.returncode, r.stderr, allowed)
    return r.stderr


# --- PLUS sequences --------------------------------------------------------------------------------

#: name -> (file name, compressed)
PLUS_FORMATS = {"igs.mha zlib": ("rec.igs.mha", True), "seq.mha raw": ("rec.seq.mha", False),
                "mhd zraw": ("rec.mhd", True), "mhd raw": ("rec.mhd", False),
                "igs.nrrd gzip": ("rec.igs.nrrd", True), "seq.nrrd raw": ("rec.seq.nrrd", False)}
PLUS_FRAMES, PLUS_SHAPE = 5, (32, 40)


def _write_plus(folder: Path, fmt: str) -> Path:
    """A small valid tracked recording: noise with one bright dot, ProbeToTracker, ImageToProbe."""
    name, compress = PLUS_FORMATS[fmt]
    rng = np.random.default_rng(5)
    frames = []
    for k in range(PLUS_FRAMES):
        img = rng.integers(0, 50, PLUS_SHAPE).astype(np.uint8)
        img[14:18, 10 + 2 * k:14 + 2 * k] = 250
        frames.append(img)
    poses = [np.array([[1, 0, 0, k], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], float) for k in range(PLUS_FRAMES)]
    return write_plus_sequence(folder / name, frames, {"ProbeToTracker": poses, "ReferenceToTracker": [np.eye(4)] * PLUS_FRAMES,
                                                        "ImageToProbe": np.diag([0.5, 0.5, 0.5, 1.0])},
                               [0.1 * k for k in range(PLUS_FRAMES)], (0.5, 0.5), compress=compress)


class PlusFile:
    """A PLUS file split into its header lines (text) and its data bytes, to break and write back."""

    def __init__(self, path: Path):
        self.path = path
        raw = path.read_bytes()
        self.nrrd = raw.startswith(b"NRRD")
        if path.suffix == ".mhd":
            end = len(raw)
        elif self.nrrd:
            end = raw.index(b"\n\n") + 2
        else:
            end = raw.index(b"\n", raw.index(b"ElementDataFile")) + 1
        self.lines = raw[:end - 2 if self.nrrd else end].decode("ascii").splitlines()  # NRRD: without the blank line
        self.data = raw[end:]
        data_name = self.get("ElementDataFile")
        self.external = path.parent / data_name if path.suffix == ".mhd" else None

    def _key(self, line: str) -> str:
        sep = ":" if self.nrrd else "="
        return line.split(sep, 1)[0].strip().lower()

    def get(self, name: str):
        for line in self.lines:
            if self._key(line) == name.lower():
                return line.split(":=" if ":=" in line else (":" if self.nrrd else "="), 1)[1].strip()
        return None

    def set(self, name: str, value: str | None):
        """Replace (value None: delete) the field ``name``; NRRD key-value pairs keep ``:=``."""
        for i, line in enumerate(self.lines):
            if self._key(line) == name.lower():
                sep = ":=" if ":=" in line else (": " if self.nrrd else " = ")
                if value is None:
                    del self.lines[i]
                else:
                    self.lines[i] = f"{line.split(sep.strip(), 1)[0].rstrip()}{sep}{value}"
                return
        raise KeyError(name)

    def frame_field(self, k: int, name: str) -> str:
        return f"Seq_Frame{k:04d}_{name}"

    def write(self):
        header = "\n".join(self.lines) + ("\n\n" if self.nrrd else "\n")
        if self.path.suffix == ".mhd":
            self.path.write_text(header)
        else:
            self.path.write_bytes(header.encode("ascii") + self.data)

    def data_bytes(self) -> bytes:
        return self.external.read_bytes() if self.external else self.data

    def set_data(self, data: bytes):
        if self.external:
            self.external.write_bytes(data)
        else:
            self.data = data


@pytest.mark.parametrize("fmt", sorted(PLUS_FORMATS))
def test_an_unbroken_plus_file_is_written_back_byte_for_byte(tmp_path, fmt):
    """The harness itself: a break changes only what it breaks (a NRRD's blank line once counted
    twice, and every raw NRRD case tested a mis-sized block instead of its break)."""
    path = _write_plus(tmp_path, fmt)
    before = path.read_bytes()
    PlusFile(path).write()
    assert path.read_bytes() == before


def _sizes_field(f: PlusFile) -> str:
    return "sizes" if f.nrrd else "DimSize"


def _set_sizes(f: PlusFile, cols, rows, frames):
    f.set(_sizes_field(f), f"{cols} {rows} 1 {frames}" if f.nrrd else f"{cols} {rows} {frames}")


def _spacing(x: str, y: str):
    """A break setting the pixel size to (x, y): ``ElementSpacing`` or NRRD ``space directions``."""
    def edit(f: PlusFile):
        if f.nrrd:
            f.set("space directions", f"({x},0,0) (0,{y},0) (0,0,1) none")
        else:
            f.set("ElementSpacing", f"{x} {y} 1")
    return edit


def _transform(f, k, value, name="ProbeToTrackerTransform"):
    f.set(f.frame_field(k, name), value)


def _corrupt_middle(f: PlusFile):
    data = bytearray(f.data_bytes())
    for i in range(len(data) // 3, len(data) // 3 + 8):
        data[i] ^= 0xA5
    f.set_data(bytes(data))


def _truncate_stream(f: PlusFile, keep: float = 0.5):
    """The data cut short; a MetaImage's CompressedDataSize told the truth about the cut stream."""
    data = f.data_bytes()
    f.set_data(data[:int(len(data) * keep)])
    if f.get("CompressedDataSize") is not None:
        f.set("CompressedDataSize", str(int(len(data) * keep)))


def _stream_of_more_frames(f: PlusFile, frames: int, compress_level: int = 1):
    """A valid compressed stream of ``frames`` zero frames (a large DimSize that is true)."""
    rows, cols = PLUS_SHAPE
    zero = bytes(rows * cols * frames)
    data = gzip.compress(zero, compress_level) if f.nrrd else zlib.compress(zero, compress_level)
    f.set_data(data)
    if f.get("CompressedDataSize") is not None:
        f.set("CompressedDataSize", str(len(data)))


#: break name -> function(PlusFile) (some apply to one container or encoding only: see _applies)
PLUS_BREAKS = {
    "sizes text": lambda f: f.set(_sizes_field(f), "a b c"),
    "sizes negative": lambda f: _set_sizes(f, 40, 32, -5),
    "sizes nan": lambda f: f.set(_sizes_field(f), "nan 32 5"),
    "sizes missing": lambda f: f.set(_sizes_field(f), None),
    "sizes zero": lambda f: _set_sizes(f, 0, 0, 5),
    "sizes fewer frames": lambda f: _set_sizes(f, 40, 32, 4),
    "sizes more frames": lambda f: _set_sizes(f, 40, 32, 6),
    "sizes absurd frame": lambda f: _set_sizes(f, 200000, 200000, 5),
    "sizes absurd count": lambda f: _set_sizes(f, 40, 32, 2_000_000_000),
    "sizes absurd count no fields": lambda f: (_set_sizes(f, 40, 32, 900_000_000),
                                               [f.lines.remove(line) for line in list(f.lines) if line.startswith("Seq_")]),
    "sizes two": lambda f: f.set(_sizes_field(f), "40 32"),
    "sizes float": lambda f: _set_sizes(f, 40.5, 32, 5),
    "type unknown": lambda f: f.set("type" if f.nrrd else "ElementType", "MET_COMPLEX" if not f.nrrd else "complex"),
    "type wider": lambda f: f.set("type" if f.nrrd else "ElementType", "double" if f.nrrd else "MET_DOUBLE"),
    "type float": lambda f: f.set("type" if f.nrrd else "ElementType", "float" if f.nrrd else "MET_FLOAT"),
    "type missing": lambda f: f.set("type" if f.nrrd else "ElementType", None),
    "channels 3": lambda f: f.set("ElementNumberOfChannels", "3"),
    "channels text": lambda f: f.set("ElementNumberOfChannels", "x"),
    "msb": lambda f: f.set("BinaryDataByteOrderMSB", "True"),
    "binary false": lambda f: f.set("BinaryData", "False"),
    "object type": lambda f: f.set("ObjectType", "Mesh"),
    "kinds vector": lambda f: f.set("kinds" if f.nrrd else "Kinds", "vector domain domain list" if f.nrrd
                                    else "vector domain list"),
    "kinds short": lambda f: f.set("kinds" if f.nrrd else "Kinds", "domain"),
    **{f"spacing {name}": _spacing(x, y) for name, (x, y) in {
        "nan": ("nan", "0.5"), "inf": ("inf", "0.5"), "zero": ("0", "0.5"), "negative": ("-0.5", "0.5"),
        "text": ("a", "b"), "huge": ("1e300", "1e300")}.items()},
    "orientation": lambda f: f.set("ultrasound image orientation" if f.nrrd else "UltrasoundImageOrientation", "XQ"),
    "compressed size larger": lambda f: f.set("CompressedDataSize", str(int(f.get("CompressedDataSize")) + 1000)),
    "compressed size smaller": lambda f: f.set("CompressedDataSize", str(int(f.get("CompressedDataSize")) // 2)),
    "compressed size zero": lambda f: f.set("CompressedDataSize", "0"),
    "compressed size negative": lambda f: f.set("CompressedDataSize", "-10"),
    "compressed size nan": lambda f: f.set("CompressedDataSize", "nan"),
    "compressed size missing": lambda f: f.set("CompressedDataSize", None),
    "compressed size huge": lambda f: f.set("CompressedDataSize", "99999999999999999999"),
    "compressed flag on raw": lambda f: f.set("CompressedData", "True"),
    "encoding unknown": lambda f: f.set("encoding", "bzip2"),
    "data file missing": lambda f: f.set("ElementDataFile", "nowhere.raw"),
    "data file dev zero": lambda f: f.set("ElementDataFile", "/dev/zero"),
    "data file folder": lambda f: f.set("ElementDataFile", "."),
    "data file list": lambda f: f.set("ElementDataFile", "LIST"),
    "data file line missing": lambda f: f.set("ElementDataFile", None),
    "data truncated": _truncate_stream,
    "data truncated little": lambda f: _truncate_stream(f, 0.95),
    "data corrupt": _corrupt_middle,
    "data longer": lambda f: f.set_data(f.data_bytes() + b"\0" * 999),
    "data empty": lambda f: f.set_data(b""),
    "stream of absurd frames": lambda f: (_set_sizes(f, 40, 32, 400_000), _stream_of_more_frames(f, 400_000)),
    "transform nan": lambda f: _transform(f, 2, "nan 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1"),
    "transform inf": lambda f: _transform(f, 2, "1 0 0 inf 0 1 0 0 0 0 1 0 0 0 0 1"),
    "transform non-rigid": lambda f: _transform(f, 2, "2 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1"),
    "transform mirrored": lambda f: _transform(f, 2, "-1 0 0 0 0 1 0 0 0 0 1 0 0 0 0 1"),
    "transform last row": lambda f: _transform(f, 2, "1 0 0 0 0 1 0 0 0 0 1 0 1 0 0 1"),
    "transform 15 numbers": lambda f: _transform(f, 2, "1 0 0 0 0 1 0 0 0 0 1 0 0 0 0"),
    "transform text": lambda f: _transform(f, 2, "identity"),
    "transform missing": lambda f: _transform(f, 2, None),
    "transform status bad": lambda f: _transform(f, 2, "BROKEN", "ProbeToTrackerTransformStatus"),
    "transforms all invalid": lambda f: [_transform(f, k, "INVALID", "ProbeToTrackerTransformStatus")
                                         for k in range(PLUS_FRAMES)],
    "image to probe nan": lambda f: _transform(f, 0, "nan 0 0 0 0 0.5 0 0 0 0 0.5 0 0 0 0 1", "ImageToProbeTransform"),
    "image to probe zero": lambda f: [_transform(f, k, "0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 1", "ImageToProbeTransform")
                                      for k in range(PLUS_FRAMES)],
    "timestamp nan": lambda f: f.set(f.frame_field(1, "Timestamp"), "nan"),
    "timestamp inf": lambda f: f.set(f.frame_field(1, "Timestamp"), "inf"),
    "timestamp text": lambda f: f.set(f.frame_field(1, "Timestamp"), "noon"),
    "timestamp backwards": lambda f: f.set(f.frame_field(3, "Timestamp"), "-100"),
    "timestamp missing": lambda f: f.set(f.frame_field(1, "Timestamp"), None),
    "image status all invalid": lambda f: [f.set(f.frame_field(k, "Status" if f.nrrd else "ImageStatus"), "INVALID")
                                           for k in range(PLUS_FRAMES)],
    "frame fields missing": lambda f: [f.set(line.split("=" if not f.nrrd else ":=", 1)[0].strip(), None)
                                       for line in list(f.lines) if line.startswith("Seq_Frame0003")],
    "frame number out of range": lambda f: f.lines.insert(len(f.lines) - 2, "Seq_Frame0099_Timestamp" +
                                                          (":=1" if f.nrrd else " = 1")),
    "frame field without number": lambda f: f.lines.insert(len(f.lines) - 2, "Seq_FrameX_Timestamp" +
                                                           (":=1" if f.nrrd else " = 1")),
    "header line garbage": lambda f: f.lines.insert(3, "this is not a field"),
    "header binary": lambda f: f.lines.insert(3, "\x00\x01" * 10),
    "header line huge": lambda f: f.lines.insert(3, "Comment = " + "x" * 200_000),
    "header empty": lambda f: f.lines.clear(),
}

#: breaks that only make sense for one container / encoding
_ONLY = {"compressed size": ("mha", True), "compressed flag on raw": ("mha", False), "channels": ("mha", None),
         "msb": ("mha", None), "binary false": ("mha", None), "object type": ("mha", None),
         "encoding": ("nrrd", None), "data file": ("mha-file", None), "stream of absurd frames": (None, True),
         "data file line missing": ("mha", None)}


def _applies(fmt: str, how: str) -> bool:
    name, compress = PLUS_FORMATS[fmt]
    for prefix, (container, compressed) in _ONLY.items():
        if how.startswith(prefix):
            if container == "mha" and not name.endswith((".mha", ".mhd")):
                return False
            if container == "mha-file" and not name.endswith(".mhd"):
                return False
            if container == "nrrd" and not name.endswith(".nrrd"):
                return False
            if compressed is not None and compressed != compress:
                return False
    return True


PLUS_CASES = [(fmt, how) for fmt in PLUS_FORMATS for how in PLUS_BREAKS if _applies(fmt, how)]
#: cases whose file lies about a size meant to allocate gigabytes: run with a memory limit
PLUS_HUGE = ("sizes absurd", "stream of absurd", "compressed size huge")
#: the commands that read a PLUS file: (argv with FILE, OUT; exit statuses allowed)
PLUS_COMMANDS = {
    "track": (["track", "FILE", "--out", "OUT/t.csv", "--mm", "--no-progress"], (0, 2)),
    "calibrate crossed": (["calibrate", "--from", "FILE", "--phantom", "crossed-strings", "--no-progress"], (0, 1, 2)),
    "calibrate nwire": (["calibrate", "--from", "FILE", "--phantom", str(DEVICE_SET), "--no-progress"], (0, 1, 2)),
}
PLUS_ALL = [(cmd, fmt, how) for cmd in PLUS_COMMANDS for fmt, how in PLUS_CASES]
#: the failures this fuzz found, fixed (regression tests), and the cases the issue names
PLUS_REGRESSIONS = [("track", "igs.mha zlib", "sizes zero"), ("calibrate nwire", "igs.nrrd gzip", "sizes zero"),
                    ("track", "seq.nrrd raw", "spacing huge"), ("track", "igs.mha zlib", "sizes absurd count no fields"),
                    ("track", "igs.nrrd gzip", "data truncated"), ("calibrate nwire", "mhd zraw", "transform non-rigid")]
PLUS_SAMPLED = random.Random(23).sample(PLUS_ALL, 2 * SAMPLE) + PLUS_REGRESSIONS


#: what the error line of a fixed case says
PLUS_EXPECTED = {"sizes zero": "a frame needs at least 1 x 1 pixel", "spacing huge": "<= 1000 mm",
                 "sizes absurd count no fields": "frames (allowed: at most 1000000)",
                 "sizes absurd frame": "pixels a frame)", "transform non-rigid": "not a rotation"}


def _run_plus(tmp_path, capsys, cmd, fmt, how):
    path = _write_plus(tmp_path, fmt)
    f = PlusFile(path)
    PLUS_BREAKS[how](f)
    f.write()
    argv, allowed = PLUS_COMMANDS[cmd]
    argv = [str(path) if a == "FILE" else a.replace("OUT", str(tmp_path)) for a in argv]
    if how.startswith(PLUS_HUGE):
        err = run_in_process_limited(argv, allowed)
    else:
        err = run_in_process(argv, capsys, allowed)
    assert_error(err, PLUS_EXPECTED.get(how))





# --- PLUS device-set XML (--phantom) ---------------------------------------------------------------

FIRST12 = DATA / "fCal_Test_Calibration_3NWires_fCal2.0.first12.igs.mha"
_WIRE1 = 'EndPointFront="30.0 0.0 20.0" EndPointBack="30.0 40.0 20.0"'
_PHANTOM_MATRIX = '-0.0167397  -0.0153548  -0.999742  15.6642'
_LAUGHS = ('<?xml version="1.0"?>\n<!DOCTYPE lolz [<!ENTITY lol "lol">'
           + "".join(f'<!ENTITY lol{i} "{("&lol" + (str(i - 1) if i > 1 else "") + ";") * 10}">' for i in range(1, 10))
           + ']>\n<PlusConfiguration><PhantomDefinition><Description Name="&lol9;"/></PhantomDefinition>'
           + '</PlusConfiguration>\n')


def _replace(old: str, new: str):
    def edit(text: str) -> str:
        assert old in text, old
        return text.replace(old, new, 1)
    return edit


#: name -> function(device-set text) -> broken text
PHANTOM_BREAKS = {
    "malformed": lambda t: t[:len(t) // 2],
    "not xml": lambda t: "PhantomDefinition = yes\n",
    "empty": lambda t: "",
    "binary": lambda t: "\x00\x01\x02" * 100,
    "no phantom definition": lambda t: t.replace("PhantomDefinition", "SomethingElse"),
    "no nwire pattern": lambda t: t.replace('Type="NWire"', 'Type="ZWire"'),
    "two wires": lambda t: t.replace('<Wire Name="9:M1_m1" EndPointFront="60.0 0.0 20.0" EndPointBack="60.0 40.0 20.0" />', ""),
    "four wires": _replace('<Wire Name="9:M1_m1"', '<Wire Name="x" EndPointFront="1 2 3" EndPointBack="1 5 3" /><Wire Name="9:M1_m1"'),
    "not parallel": _replace(_WIRE1, 'EndPointFront="30.0 0.0 20.0" EndPointBack="40.0 40.0 20.0"'),
    "not coplanar": _replace(_WIRE1, 'EndPointFront="30.0 0.0 25.0" EndPointBack="30.0 40.0 25.0"'),
    "wire nan": _replace(_WIRE1, 'EndPointFront="nan 0.0 20.0" EndPointBack="30.0 40.0 20.0"'),
    "wire inf": _replace(_WIRE1, 'EndPointFront="inf 0.0 20.0" EndPointBack="30.0 40.0 20.0"'),
    "wire huge": _replace(_WIRE1, 'EndPointFront="1e300 0.0 20.0" EndPointBack="1e300 40.0 20.0"'),
    "wire text": _replace(_WIRE1, 'EndPointFront="a b c" EndPointBack="30.0 40.0 20.0"'),
    "wire two numbers": _replace(_WIRE1, 'EndPointFront="30.0 0.0" EndPointBack="30.0 40.0 20.0"'),
    "wire missing end": _replace(_WIRE1, 'EndPointFront="30.0 0.0 20.0"'),
    "wire zero length": _replace(_WIRE1, 'EndPointFront="30.0 0.0 20.0" EndPointBack="30.0 0.0 20.0"'),
    "middle wire parallel": _replace('EndPointFront="55.0 0.0 20.0" EndPointBack="35.0 40.0 20.0"',
                                     'EndPointFront="45.0 0.0 20.0" EndPointBack="45.0 40.0 20.0"'),
    "outer wires equal": _replace('EndPointFront="60.0 0.0 20.0" EndPointBack="60.0 40.0 20.0"',
                                  'EndPointFront="30.0 0.0 20.0" EndPointBack="30.0 40.0 20.0"'),
    "phantom matrix nan": _replace(_PHANTOM_MATRIX, 'nan  -0.0153548  -0.999742  15.6642'),
    "phantom matrix text": _replace(_PHANTOM_MATRIX, 'x'),
    "phantom matrix non-rigid": _replace(_PHANTOM_MATRIX, '-5.0167397  -0.0153548  -0.999742  15.6642'),
    "phantom transform missing": lambda t: t.replace('From="Phantom" To="Reference"', 'From="Phantom" To="Elsewhere"'),
    "spacing nan": _replace('ApproximateSpacingMmPerPixel="0.078"', 'ApproximateSpacingMmPerPixel="nan"'),
    "spacing negative": _replace('ApproximateSpacingMmPerPixel="0.078"', 'ApproximateSpacingMmPerPixel="-1"'),
    "spacing huge": _replace('ApproximateSpacingMmPerPixel="0.078"', 'ApproximateSpacingMmPerPixel="1e300"'),
    "spacing tiny": _replace('ApproximateSpacingMmPerPixel="0.078"', 'ApproximateSpacingMmPerPixel="1e-300"'),
    "billion laughs": lambda t: _LAUGHS,
    "external entity": lambda t: ('<?xml version="1.0"?>\n<!DOCTYPE p [<!ENTITY x SYSTEM "file:///etc/passwd">]>\n'
                                  '<PlusConfiguration><PhantomDefinition><Description Name="&x;"/>'
                                  '</PhantomDefinition></PlusConfiguration>\n'),
    "quadratic blowup": lambda t: ('<?xml version="1.0"?>\n<!DOCTYPE p [<!ENTITY a "' + "x" * 100_000 + '">]>\n<p>'
                                   + "&a;" * 10_000 + "</p>\n"),
    "unknown attribute": _replace('<Wire Name="7:G1_g1"', '<Wire Colour="red" Name="7:G1_g1"'),
}
PHANTOM_SPECIAL = {"folder": lambda tmp: tmp, "dev zero": lambda tmp: Path("/dev/zero"),
                   "missing": lambda tmp: tmp / "none.xml"}
PHANTOM_ALL = sorted(PHANTOM_BREAKS) + sorted(PHANTOM_SPECIAL)
PHANTOM_EXPECTED = {"billion laughs": "refused: the XML declares entities", "external entity": "refused: the XML",
                    "quadratic blowup": "refused: the XML", "outer wires equal": "wires 1 and 3 coincide",
                    "spacing tiny": "(allowed: 0.001 to 10 mm per pixel)", "phantom matrix non-rigid": "not a rotation",
                    "dev zero": "not a regular file"}
PHANTOM_SAMPLED = ["billion laughs", "external entity", "not parallel", "wire nan", "no phantom definition",
                   "outer wires equal", "spacing tiny", "phantom matrix non-rigid"]


def _run_phantom(tmp_path, capsys, how):
    if how in PHANTOM_SPECIAL:
        bad = PHANTOM_SPECIAL[how](tmp_path)
    else:
        bad = tmp_path / "devset.xml"
        bad.write_text(PHANTOM_BREAKS[how](DEVICE_SET.read_text()))
    err = run_in_process(["calibrate", "--from", str(FIRST12), "--phantom", str(bad), "--no-progress"], capsys,
                         allowed=(0, 1, 2))
    if how in ("billion laughs", "external entity", "quadratic blowup"):
        assert "lollol" not in err and "root:" not in err, err
    assert_error(err, PHANTOM_EXPECTED.get(how))



# --- DICOM -----------------------------------------------------------------------------------------

def _dicom_base(tmp_path: Path, **tags):
    """A valid 4-frame US cine with a tissue region in cm, then ``tags`` set over it (no check)."""
    from pydicom import config, dcmread
    from test_dicom_us import _region, write_cine

    frames = [np.full((40, 50), 20 * k, np.uint8) for k in range(4)]
    path = write_cine(tmp_path / "cine.dcm", frames, [_region(1, 1, 3, 3, 0.02, 0.03)], FrameTime=40.0)
    if not tags:
        return path
    previous = config.settings.writing_validation_mode, config.settings.reading_validation_mode
    config.settings.writing_validation_mode = config.settings.reading_validation_mode = config.IGNORE
    raw = {}  # values pydicom will not hold: written as digits of the same length, then replaced
    try:
        ds = dcmread(str(path))
        for tag, value in tags.items():
            target = ds.SequenceOfUltrasoundRegions[0] if tag.startswith("Physical") else ds
            if value is None:
                delattr(target, tag)
                continue
            try:
                setattr(target, tag, value)
            except (TypeError, ValueError):
                text = "\\".join(value) if isinstance(value, list) else value
                text += " " * (len(text) % 2)
                placeholder = str(7 * 10 ** (len(text) - 1) + len(raw))
                setattr(target, tag, placeholder)
                raw[placeholder.encode()] = text.encode()
        ds.save_as(str(path))
    finally:
        config.settings.writing_validation_mode, config.settings.reading_validation_mode = previous
    data = path.read_bytes()
    for placeholder, text in raw.items():
        assert data.count(placeholder) == 1
        data = data.replace(placeholder, text)
    path.write_bytes(data)
    return path


def _dicom_bytes(edit):
    def make(tmp_path):
        path = _dicom_base(tmp_path)
        path.write_bytes(edit(path.read_bytes()))
        return path
    return make


DICOM_BREAKS = {
    "frames text": {"NumberOfFrames": "many"}, "frames negative": {"NumberOfFrames": "-3"},
    "frames zero": {"NumberOfFrames": "0"}, "frames more": {"NumberOfFrames": "9"}, "frames fewer": {"NumberOfFrames": "2"},
    "frames absurd": {"NumberOfFrames": "2000000000"}, "frames nan": {"NumberOfFrames": "nan"},
    "rows absurd": {"Rows": 65535, "Columns": 65535}, "rows zero": {"Rows": 0},
    "bits 0": {"BitsStored": 0}, "bits 99": {"BitsStored": 99}, "bits allocated 12": {"BitsAllocated": 12},
    "samples 3": {"SamplesPerPixel": 3}, "samples 0": {"SamplesPerPixel": 0},
    "photometric": {"PhotometricInterpretation": "NOPE"},
    "delta nan": {"PhysicalDeltaX": float("nan")}, "delta inf": {"PhysicalDeltaX": float("inf")},
    "delta negative": {"PhysicalDeltaX": -0.02}, "delta zero": {"PhysicalDeltaX": 0.0},
    "delta huge": {"PhysicalDeltaX": 1e300}, "units text": {"PhysicalUnitsXDirection": 99},
    "frame time nan": {"FrameTime": "nan"}, "frame time inf": {"FrameTime": "inf"},
    "frame time negative": {"FrameTime": "-40"}, "frame time text": {"FrameTime": "soon"},
    "frame time vector short": {"FrameTimeVector": ["0", "40"]},
    "frame time vector nan": {"FrameTimeVector": ["0", "nan", "40", "40"]},
    "frame time vector text": {"FrameTimeVector": ["0", "x", "40", "40"]},
    "cine rate nan": {"FrameTime": None, "CineRate": "nan"},
    "pixel spacing text": {"SequenceOfUltrasoundRegions": None, "PixelSpacing": ["a", "b"]},
    "pixel spacing nan": {"SequenceOfUltrasoundRegions": None, "PixelSpacing": ["nan", "0.1"]},
    "pixel spacing one": {"SequenceOfUltrasoundRegions": None, "PixelSpacing": ["0.1"]},
    "no pixel data": {"PixelData": None},
    "pixel data short": {"PixelData": b"\0" * 100},
    "truncated": _dicom_bytes(lambda b: b[:len(b) - 3000]),
    "truncated header": _dicom_bytes(lambda b: b[:300]),
    "not dicom": _dicom_bytes(lambda b: b"hello" * 100),
    "empty": _dicom_bytes(lambda b: b""),
    "transfer syntax unknown": _dicom_bytes(lambda b: b.replace(b"1.2.840.10008.1.2.1", b"1.2.840.99999.1.2.1")),
}
DICOM_EXPECTED = {"frames absurd": "NumberOfFrames = '2000000000' (allowed: 1 to 1e+06)",
                  "frames text": "NumberOfFrames = 'many'", "frames zero": "NumberOfFrames = '0'",
                  "frame time text": "FrameTime = 'soon'", "frame time vector text": "FrameTimeVector",
                  "pixel spacing one": "PixelSpacing", "cine rate nan": "CineRate = 'nan'",
                  "frames more": "frame 4 of the 9 NumberOfFrames says"}
DICOM_SAMPLED = ["frames more", "delta nan", "truncated", "frames absurd", "frames text", "frame time text",
                 "pixel spacing one", "frames zero"]


def _run_dicom(tmp_path, capsys, how):
    make = DICOM_BREAKS[how]
    path = make(tmp_path) if callable(make) else _dicom_base(tmp_path, **make)
    err = run_in_process(["track", str(path), "--out", str(tmp_path / "t.csv"), "--mm", "--no-progress"], capsys)
    assert_error(err, DICOM_EXPECTED.get(how))



# --- TOML: a sweep spec; the [timing], [safety], [faults] tables of both servo scenarios ---------------

SWEEP_SPEC = """name = "fuzz"
description = "a small spec to break"
seed = 0

[[study]]
name = "a"
task = "probe"
repetitions = 1
set = { scenario = "paper-1", features = "ideal", steps = 2 }
grid = { "task.gain" = [0.4, 0.8] }
random = { samples = 2, "perturb.translation_mm" = { uniform = [0, 5] } }
"""
TABLES = """
[timing]
image_rate_hz = 30.0
latency_s = 0.05
jitter_s = 0.01
seed = 1
command_rate_hz = 60.0
between_images = "interpolate"
predict = "model"

[safety]
max_linear_m_s = 0.5
max_angular_rad_s = 5.0
max_linear_acc_m_s2 = 5.0
max_angular_acc_rad_s2 = 50.0
watchdog_timeout_s = 0.5

[faults]
seed = 2
drop_probability = 0.1
drop_burst = 2
frozen_at = 3
frozen_frames = 2
spike_at = 2
spike_s = 0.1
shadow_at = 1
shadow_frames = 2
blob_at = 2
blob_distance_px = 10.0
swap_at = 4
jump_at = 5
jump_px = 20.0
command_loss_probability = 0.1
"""


def _with_tables(source: Path) -> str:
    """The scenario with every field of the three tables set (over its own ``[safety]``)."""
    doc = tomllib.loads(source.read_text())
    for name, table in tomllib.loads(TABLES).items():
        doc[name] = doc.get(name, {}) | table
    return _dump(doc)


#: TOML kind -> (valid text, the top-level tables broken (None: every field), argv with FILE / OUT)
TOML_KINDS = {
    "sweep spec": (lambda: SWEEP_SPEC, None,
                   ["sweep", "FILE", "--workers", "1", "--limit", "1", "--out", "OUT/s.csv"]),
    "probe tables": (lambda: _with_tables(SCENARIO_DIR / "paper-1.toml"), ("timing", "safety", "faults"),
                     ["servo", "probe", "--scenario", "FILE", "--features", "ideal", "--steps", "8"]),
    "instrument tables": (lambda: _with_tables(SCENARIO_DIR / "instrument" / "rotate180.toml"),
                          ("timing", "safety", "faults"),
                          ["servo", "instrument", "--scenario", "FILE", "--source", "ideal", "--steps", "8"]),
}


def _toml_cases():
    out = []
    for kind, (text, tables, _) in TOML_KINDS.items():
        doc = tomllib.loads(text())
        for path in _leaves(doc):
            if tables is None or path[0] in tables:
                out += [(kind, path, how) for how in BREAKS]
    return out


TOML_ALL = _toml_cases()
TOML_SAMPLED = [c for kind in TOML_KINDS for c in random.Random(23).sample([c for c in TOML_ALL if c[0] == kind], 2)] + [
    ("probe tables", ("timing", "command_rate_hz"), "1"), ("probe tables", ("timing", "command_rate_hz"), "true")]


def _run_toml(tmp_path, capsys, kind, path, how):
    text, _, argv = TOML_KINDS[kind]
    source = tmp_path / "valid.toml"
    source.write_text(text())
    bad = tmp_path / "broken.toml"
    bad.write_text(_broken(source, path, how))
    err = run_in_process([str(bad) if a == "FILE" else a.replace("OUT", str(tmp_path)) for a in argv]
                         + ["--no-progress"], capsys)
    if (path, how) == (("timing", "command_rate_hz"), "1"):  # 1 command/s: no image reaches the servo in 8
        assert_error(err, "no image of the 8 reached the servo")
    if (path, how) == (("timing", "command_rate_hz"), "true"):  # the tables are strict: true is not 1.0
        assert_error(err, "timing.command_rate_hz = True: not a number")





# --- arguments: --faults, serve, --source igtl://, view, analyse, bench ----------------------------------

SERVO = ["servo", "probe", "--features", "ideal", "--steps", "3", "--no-progress"]
#: name -> argv (TMP is the case's folder); every one ends with exit 0, 1 (a live link lost) or one error line;
#: run in this process, but ``usvs serve`` in its own (with SIGTERM once it listens)
ARGUMENTS = {
    **{f"faults {spec}": SERVO + ["--faults", spec] for spec in (
        "shadow_at=nan", "shadow_at=-1", "shadow_at=1e300", "drop_probability=2", "drop_probability=inf",
        "drop_burst=1000000000", "no_such_fault=1", "=", ",,,", "shadow_at", "shadow_at=1=2", "jump_px=0",
        "spike_s=1e9", "seed=-5", "blob_point=3", "frozen_at=0", "drop_probability=nan", "swap_at=x")},
    **{f"serve {' '.join(a)}": ["serve", *a] for a in (
        ["--port", "-1"], ["--port", "70000"], ["--port", "abc"], ["--port", "1e3"], ["--port", "nan"],
        ["--host", "256.1.1.1", "--port", "0"], ["--host", "no.such.host.invalid", "--port", "0"],
        ["--host", "", "--port", "0"], ["--rate", "0", "--port", "0"], ["--rate", "-1", "--port", "0"],
        ["--rate", "nan", "--port", "0"], ["--rate", "inf", "--port", "0"], ["--rate", "1e12", "--port", "0"],
        ["--frames", "0", "--port", "0"], ["--frames", "-1", "--port", "0"], ["--frames", "1e9", "--port", "0"],
        ["--port", "0", "--frames", "3"], ["--scenario", "TMP/none.toml"],
        ["--scenario", "/dev/zero"], ["--task", "robot"])},
    **{f"source {url}": ["servo", "probe", "--steps", "3", "--no-progress", "--source", url] for url in (
        "igtl://", "igtl://127.0.0.1:abc", "igtl://127.0.0.1:70000", "igtl://127.0.0.1:-5", "igtl://[::1",
        "http://127.0.0.1:18944", "igtl://127.0.0.1:1", "igtl://no.such.host.invalid:18944", "igtl://:18944",
        "igtl://127.0.0.1:18944/path?x=1", "igtl://" + "a" * 300 + ":1")},
    **{f"source instrument {url}": ["servo", "instrument", "--steps", "3", "--no-progress", "--source", url]
       for url in ("igtl://", "igtl://127.0.0.1:abc", "igtl://127.0.0.1:1")},
    **{f"view {' '.join(a)}": ["view", *a] for a in (
        ["TMP/none.rrd", "--screenshot", "TMP/s.png"], ["TMP", "--screenshot", "TMP/s.png"],
        ["/dev/zero", "--screenshot", "TMP/s.png"], ["TMP/empty.rrd", "--screenshot", "TMP/s.png"],
        ["TMP/junk.rrd", "--screenshot", "TMP/s.png"], ["TMP/junk.rrd", "--screenshot", "TMP/junk.rrd"],
        ["TMP/junk.rrd", "--screenshot", "TMP/s.png", "--time", "nan"],
        ["TMP/junk.rrd", "--screenshot", "TMP/s.png", "--time", "-1"],
        ["TMP/junk.rrd", "--screenshot", "TMP/s.png", "--window-size", "0x0"],
        ["TMP/junk.rrd", "--screenshot", "TMP/s.png", "--window-size", "100000x100000"],
        ["TMP/junk.rrd", "--screenshot", "TMP/s.png", "--window-size", "axb"],
        ["TMP/junk.rrd", "--screenshot", "/proc/x.png"])},
    **{f"analyse {' '.join(a)}": ["analyse", "p1", *a] for a in (
        ["--alpha-deg", "nan:1:1"], ["--alpha-deg", "1:0:1"], ["--alpha-deg", "a:b:c"], ["--alpha-deg", "0:10:0"],
        ["--alpha-deg", "0:10:-1"], ["--alpha-deg", "0:inf:1"], ["--alpha-deg", "5"], ["--beta-deg", "0:1e300:1e-300"],
        ["--depth-mm", "nan"], ["--depth-mm", "-5"], ["--depth-mm", "0"], ["--depth-mm", "1e300"], ["--depth-mm", ""],
        ["--depth-mm", ",".join(["20"] * 100000)], ["--trocar-height-mm", "nan"], ["--trocar-height-mm", "-1e300"],
        ["--phi-deg", "nan"], ["--phi-deg", "90"], ["--phi-deg", "-15"], ["--phi-deg", "1e9"],
        ["--image-mm", "nan,1"], ["--image-mm", "-1,2"], ["--image-mm", "0,0"], ["--image-mm", "x"],
        ["--image-mm", "1e300,1e300"], ["--plot", "/proc/p.png"], ["--plot", "TMP"])},
    **{f"bench {' '.join(a)}": ["bench", *a] for a in (
        ["render", "--frames", "0"], ["render", "--frames", "-1"], ["render", "--frames", "1e9"],
        ["render", "--frames", "1000000000000"], ["render", "--scene", "TMP/none.toml"],
        ["track", "--frames", "0"], ["track", "--frames", "1000000000000"], ["track", "--conditions", "nope"],
        ["track", "--workers", "0"], ["track", "--workers", "100000"], ["track", "--scheduler", "nonsense"],
        ["servo", "--steps", "0"], ["servo", "--steps", "1000000000000"],
        ["latency", "--predict", "maybe"], ["latency", "--report", "/proc/lat"],
        ["faults", "--cases", "nope"], ["faults", "--report", "/proc/f"])},
}
ARGUMENTS_SAMPLED = ["faults shadow_at=nan", "faults no_such_fault=1", "source igtl://127.0.0.1:abc",
                     "analyse --alpha-deg 1:0:1", "analyse --beta-deg 0:1e300:1e-300", "bench render --frames 1000000000000",
                     "bench latency --report /proc/lat", "view TMP/junk.rrd --screenshot TMP/s.png"]


def _run_arguments(tmp_path, capsys, name):
    (tmp_path / "empty.rrd").write_bytes(b"")
    (tmp_path / "junk.rrd").write_bytes(b"RRF2" + bytes(range(256)) * 4)
    argv = [a.replace("TMP", str(tmp_path)) for a in ARGUMENTS[name]]
    if argv[0] == "serve":  # a server thread and a socket: in its own process
        _run_serve(argv)
    else:
        run_in_process(argv, capsys, allowed=(0, 1, 2))


def _run_serve(argv: list[str]):
    """``usvs serve ARGV``: refused with one line, or listening (then stopped by SIGTERM: exit 143)."""
    import signal
    import threading

    proc = subprocess.Popen([sys.executable, "-m", "usvs.pipeline.cli", *argv], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, preexec_fn=_limit_memory)
    hang = threading.Timer(DEADLINE_S, proc.kill)  # neither listening nor ended: a hang
    hang.start()
    try:
        err = ""
        while (line := proc.stderr.readline()) and " on igtl://" not in line:
            err += line
        if line:  # listening: the options were valid
            proc.send_signal(signal.SIGTERM)
            err += line + proc.stderr.read()
        proc.wait()
    finally:
        hang.cancel()
    assert proc.returncode != -signal.SIGKILL, f"usvs {' '.join(argv)}: a hang ({err[-500:]})"
    if line:
        assert proc.returncode == 143 and err.strip().endswith("everything written so far is kept"), err
    else:
        check_outcome(proc.returncode, err, (0, 2))


# --- the tests: a sample by default, every case with -m slow ------------------------------------------

#: kind -> (what runs a case, the default sample, every case)
SUITES = {"plus": (_run_plus, PLUS_SAMPLED, PLUS_ALL), "phantom": (_run_phantom, PHANTOM_SAMPLED, PHANTOM_ALL),
          "dicom": (_run_dicom, DICOM_SAMPLED, sorted(DICOM_BREAKS)), "toml": (_run_toml, TOML_SAMPLED, TOML_ALL),
          "arguments": (_run_arguments, ARGUMENTS_SAMPLED, sorted(ARGUMENTS))}


def _params(which: int):
    cases = [(kind, c if isinstance(c, tuple) else (c,)) for kind, suite in SUITES.items() for c in suite[which]]
    ids = [f"{kind}:" + ":".join(".".join(map(str, x)) if isinstance(x, tuple) else str(x) for x in c)
           for kind, c in cases]
    return pytest.mark.parametrize("kind,case", cases, ids=ids)


@_params(1)
def test_broken_inputs(tmp_path, capsys, kind, case):
    SUITES[kind][0](tmp_path, capsys, *case)


@pytest.mark.slow
@_params(2)
def test_broken_inputs_all(tmp_path, capsys, kind, case):
    SUITES[kind][0](tmp_path, capsys, *case)
