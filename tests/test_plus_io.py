"""PLUS sequence files: PLUS's own recordings read right, usvs's files round-trip and open in
independent readers (SimpleITK for MetaImage, pynrrd for NRRD), bad files give one clear line."""
from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np
import pytest

from usvs.pipeline.io.plus import PlusFormatError, read_plus_sequence
from usvs.pipeline.io.plus_write import PlusSequenceWriter, write_plus_sequence

DATA = Path(__file__).parent / "data" / "plus"
PLUS_OWN = DATA / "NwirePhantomFreehand.igs.mha"  # bytes exactly as PLUS wrote them
TRIMMED = DATA / "fCal_Test_Calibration_3NWires_fCal2.0.first12.igs.mha"  # re-written by usvs


@pytest.fixture(scope="module")
def plus_own_sitk():
    sitk = pytest.importorskip("SimpleITK")
    img = sitk.ReadImage(str(PLUS_OWN))
    return img, sitk.GetArrayFromImage(img)


def test_plus_own_file_header(plus_own_sitk):
    img, _ = plus_own_sitk
    seq = read_plus_sequence(PLUS_OWN)
    assert len(seq) == img.GetSize()[2] == 97
    assert seq.frame_shape == (img.GetSize()[1], img.GetSize()[0]) == (616, 820)
    assert seq.pixel_type == np.uint8 and seq.compressed and seq.orientation == "MFA"
    assert seq.spacing_mm == tuple(img.GetSpacing()[:2])
    assert seq.transform_names == ["ProbeToTracker", "ReferenceToTracker", "StylusToTracker"]


def test_plus_own_file_transforms_and_timestamps(plus_own_sitk):
    img, _ = plus_own_sitk
    seq = read_plus_sequence(PLUS_OWN)
    for k in (0, 41, 96):
        expected = np.array(img.GetMetaData(f"Seq_Frame{k:04d}_ProbeToTrackerTransform").split(), float)
        np.testing.assert_array_equal(seq.transform("ProbeToTracker", k), expected.reshape(4, 4))
        assert seq.timestamp(k) == float(img.GetMetaData(f"Seq_Frame{k:04d}_Timestamp"))
        assert seq.image_ok(k)
    # the stylus is INVALID in this recording: no pose, but the raw field is kept
    assert img.GetMetaData("Seq_Frame0000_StylusToTrackerTransformStatus") == "INVALID"
    assert seq.transform("StylusToTracker", 0) is None
    assert seq.fields(0)["StylusToTrackerTransformStatus"] == "INVALID"
    assert seq.transform("ProbeToTracker", 0)[0, 3] == -190.886  # by hand from the header text


def test_plus_own_file_pixels_in_any_order(plus_own_sitk):
    _, arr = plus_own_sitk
    seq = read_plus_sequence(PLUS_OWN)
    for k in (96, 0, 95, 17, 17, 60):  # backwards, forwards, repeated: the lazy inflater restarts
        np.testing.assert_array_equal(seq.image(k), arr[k])
    assert seq.image(60)[300, 400] == arr[60, 300, 400]


def test_trimmed_fcal_recording():
    sitk = pytest.importorskip("SimpleITK")
    img = sitk.ReadImage(str(TRIMMED))
    arr = sitk.GetArrayFromImage(img)
    seq = read_plus_sequence(TRIMMED)
    assert len(seq) == 12 and seq.frame_shape == (616, 820)
    np.testing.assert_array_equal(seq.image(11), arr[11])
    m = seq.transform("ReferenceToTracker", 0)
    assert m[0, 3] == 338.572 and m[2, 2] == 0.188285  # fCal file, frame 0, by hand
    assert seq.timestamp(11) == 2573.765657  # frame 11 of the original, by hand


def _recording(dtype, n=6, shape=(30, 40), seed=0):
    rng = np.random.default_rng(seed)
    top = 250 if dtype == np.uint8 else 60000
    frames = [rng.integers(0, top, shape).astype(dtype) for _ in range(n)]
    poses = []
    for k in range(n):
        c, s = np.cos(0.1 * k), np.sin(0.1 * k)
        m = np.eye(4)
        m[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
        m[:3, 3] = [10.0 * k, -2.5, 1e3 / 3]
        poses.append(m)
    poses[2] = None  # a frame whose tracker pose is INVALID
    return frames, poses, [100.0 + 0.05 * k for k in range(n)]


FORMATS = [("rec.igs.mha", True), ("rec.seq.mha", False), ("rec.mhd", True), ("rec.mhd", False),
           ("rec.seq.nrrd", True), ("rec.igs.nrrd", False)]


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
@pytest.mark.parametrize("name,compress", FORMATS)
def test_round_trip(tmp_path, name, compress, dtype):
    frames, poses, stamps = _recording(dtype)
    calib = np.diag([0.2, 0.3, 1.0, 1.0])
    calib[:3, 3] = [-20, 0, 5]
    path = write_plus_sequence(tmp_path / name, frames, {"ProbeToTracker": poses, "ImageToProbe": calib},
                               stamps, (0.2, 0.3), compress=compress)
    seq = read_plus_sequence(path)
    assert len(seq) == 6 and seq.pixel_type == dtype and seq.spacing_mm == (0.2, 0.3)
    assert seq.compressed == compress
    for k in (5, 0, 3):
        np.testing.assert_array_equal(seq.image(k), frames[k])
    for k in (0, 1, 3, 5):
        np.testing.assert_allclose(seq.transform("ProbeToTracker", k), poses[k], rtol=1e-9, atol=1e-12)
    assert seq.transform("ProbeToTracker", 2) is None
    np.testing.assert_array_equal(seq.transform("ImageToProbe", 4), calib)
    assert [seq.timestamp(k) for k in range(6)] == pytest.approx(stamps, abs=1e-6)
    _independent_read(path, frames, poses)


def _independent_read(path: Path, frames, poses):
    """The file as another program sees it: same pixels, spacing and per-frame fields."""
    if path.suffix == ".nrrd":
        nrrd = pytest.importorskip("nrrd")
        data, header = nrrd.read(str(path))
        assert data.shape == (40, 30, 1, 6) and header["kinds"] == ["domain"] * 3 + ["list"]
        np.testing.assert_array_equal(data[:, :, 0, 4].T, frames[4])
        np.testing.assert_allclose(np.diag(header["space directions"][:3]), [0.2, 0.3, 1.0])
        text = header["Seq_Frame0003_ProbeToTrackerTransform"]
    else:
        sitk = pytest.importorskip("SimpleITK")
        img = sitk.ReadImage(str(path))
        np.testing.assert_array_equal(sitk.GetArrayFromImage(img)[4], frames[4])
        assert img.GetSpacing()[:2] == (0.2, 0.3)
        text = img.GetMetaData("Seq_Frame0003_ProbeToTrackerTransform")
    np.testing.assert_allclose(np.array(text.split(), float).reshape(4, 4), poses[3], rtol=1e-9, atol=1e-12)


def test_writer_replaces_a_file_only_when_complete(tmp_path):
    path = tmp_path / "rec.igs.mha"
    path.write_bytes(b"previous recording")
    with pytest.raises(RuntimeError):
        with PlusSequenceWriter(path, (1, 1)) as w:
            w.append(np.zeros((4, 4), np.uint8), {}, 0.0)
            raise RuntimeError("the run failed")
    assert path.read_bytes() == b"previous recording"
    assert list(tmp_path.iterdir()) == [path]


def test_large_recording_is_read_lazily(tmp_path):
    """300 frames of 256x256 (20 MB inflated): reading the last then the first frame never holds
    more than a frame plus the inflater's checkpoints."""
    shape, n = (256, 256), 300
    with PlusSequenceWriter(tmp_path / "big.igs.mha", (0.1, 0.1)) as w:
        for k in range(n):
            w.append(np.full(shape, k % 251, np.uint8), {"ProbeToTracker": np.eye(4)}, 0.01 * k)
    import tracemalloc
    seq = read_plus_sequence(tmp_path / "big.igs.mha")
    tracemalloc.start()
    assert seq.image(n - 1)[0, 0] == (n - 1) % 251 and seq.image(0)[5, 5] == 0
    assert seq.image(200)[1, 1] == 200 % 251
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 4 * 2 ** 20, f"peak {peak / 2 ** 20:.1f} MB for 20 MB of frames"


# --- bad input: one line naming the file and what is wrong ---------------------------------------

def _small(tmp_path, name="rec.igs.mha", compress=False, n=4):
    frames, poses, stamps = _recording(np.uint8, n=n, shape=(8, 10))
    return write_plus_sequence(tmp_path / name, frames, {"ProbeToTracker": poses}, stamps, (0.5, 0.5),
                               compress=compress)


def _edit(path: Path, old: str, new: str):
    """Replace text in the header of ``path`` (the pixels after it are kept)."""
    raw = path.read_bytes()
    end = raw.index(b"ElementDataFile")
    end = raw.index(b"\n", end) + 1
    header = raw[:end].decode("ascii")
    assert old in header
    path.write_bytes(header.replace(old, new, 1).encode("ascii") + raw[end:])


def _set_first_number(path: Path, field: str, value: str):
    raw = path.read_bytes()
    start = raw.index(field.encode()) + len(field) + 3
    end = raw.index(b" ", start)
    path.write_bytes(raw[:start] + value.encode() + raw[end:])


def _error(path) -> str:
    with pytest.raises(PlusFormatError) as exc:
        seq = read_plus_sequence(path)
        for k in range(len(seq)):
            seq.image(k)
    message = str(exc.value)
    assert "\n" not in message and str(path) in message
    return message


def test_truncated_raw_block(tmp_path):
    path = _small(tmp_path)
    path.write_bytes(path.read_bytes()[:-30])
    assert "truncated data block: 290 bytes, 4 frames of 10x8 uint8 need 320 (3 whole frames" in _error(path)


def test_mis_sized_raw_block(tmp_path):
    path = _small(tmp_path)
    path.write_bytes(path.read_bytes() + b"\0" * 80)
    assert "mis-sized data block: 400 bytes" in _error(path)


def test_truncated_compressed_block(tmp_path):
    path = _small(tmp_path, compress=True)
    path.write_bytes(path.read_bytes()[:-20])
    assert "truncated data block: CompressedDataSize =" in _error(path)


def test_corrupt_compressed_block(tmp_path):
    path = _small(tmp_path, compress=True)
    raw = bytearray(path.read_bytes())
    start = raw.index(b"\n", raw.index(b"ElementDataFile")) + 1
    raw[start:start + 2] = b"\xff\xff"  # the zlib stream's header
    path.write_bytes(bytes(raw))
    assert "corrupt compressed data" in _error(path)


def test_fewer_frames_than_dimsize(tmp_path):
    path = _small(tmp_path)
    _edit(path, "DimSize = 10 8 4", "DimSize = 10 8 6")
    assert "fields for 4 frames, the header says 6 (frame 4 has none)" in _error(path)


def test_compressed_stream_shorter_than_dimsize(tmp_path):
    path = _small(tmp_path, compress=True, n=6)
    raw = path.read_bytes()
    frames, _, _ = _recording(np.uint8, n=6, shape=(8, 10))
    short = zlib.compress(b"".join(f.tobytes() for f in frames[:4]))
    end = raw.index(b"\n", raw.index(b"ElementDataFile")) + 1
    size = raw[:end].decode().split("CompressedDataSize = ")[1].split("\n")[0]
    path.write_bytes(raw[:end].replace(f"CompressedDataSize = {size}".encode(),
                                       f"CompressedDataSize = {len(short)}".encode()) + short)
    assert "frame 4: the compressed data block holds only 4 whole frames, the header says 6" in _error(path)


def test_missing_element_data_file_line(tmp_path):
    path = _small(tmp_path)
    _edit(path, "ElementDataFile = LOCAL\n", "")
    assert "ElementDataFile" in _error(path)


def test_missing_data_file(tmp_path):
    path = _small(tmp_path, name="rec.mhd")
    (tmp_path / "rec.raw").unlink()
    assert "data file rec.raw: not found beside the header" in _error(path)


def test_nan_transform(tmp_path):
    path = _small(tmp_path)
    _set_first_number(path, "Seq_Frame0003_ProbeToTrackerTransform", "nan")
    assert "frame 3, ProbeToTrackerTransform: not finite" in _error(path)


def test_non_rigid_transform(tmp_path):
    path = _small(tmp_path)
    _set_first_number(path, "Seq_Frame0001_ProbeToTrackerTransform", "1.2")
    assert "frame 1, ProbeToTrackerTransform: the rotation part is not a rotation" in _error(path)


def test_bad_header_line(tmp_path):
    path = _small(tmp_path)
    _edit(path, "Offset = 0 0 0\n", "Offset 0 0 0\n")
    assert "header line 13: not 'Name = value'" in _error(path)


def test_not_a_sequence(tmp_path):
    path = tmp_path / "x.mha"
    path.write_text("hello\n")
    assert "not a MetaImage" in _error(path)


# --- usvs runs as PLUS recordings, PLUS recordings as frame sources ------------------------------

def _line_distance_mm(p_mm, line) -> float:
    d = p_mm / 1e3 - line.point
    return float(np.linalg.norm(d - np.dot(d, line.direction) * line.direction) * 1e3)


def test_rendered_run_carries_poses_and_true_calibration(tmp_path):
    """The true crossing pixel, carried by ImageToProbe and ProbeToTracker, lands on the string in
    the world (mm): the recording's transforms are the renderer's geometry (eq. 6)."""
    from usvs.pipeline.io.plus_record import RenderedRunWriter
    from usvs.render import Renderer, load_scenario

    sc = load_scenario("strings")
    renderer = Renderer(sc.probe, sc.scene)
    w = RenderedRunWriter(tmp_path / "run.igs.mha", sc.probe, sc.motion.frame_rate_hz)
    frames = [renderer.render(sc.motion.pose(i), i) for i in (0, 5)]
    for f in frames:
        w.add(f)
    w.close()
    seq = read_plus_sequence(tmp_path / "run.igs.mha")
    assert len(seq) == 2 and seq.spacing_mm == tuple(v * 1e3 for v in sc.probe.pixel_size_m)
    lines = {r.name: r.line for r in sc.scene.reflectors}
    for k, f in enumerate(frames):
        np.testing.assert_array_equal(seq.image(k), f.image)
        assert seq.timestamp(k) == pytest.approx(f.index / sc.motion.frame_rate_hz, abs=1e-6)
        chain = seq.transform("ProbeToTracker", k) @ seq.transform("ImageToProbe", k)
        for t in f.truth:
            p = (chain @ [t.x_px, t.y_px, 0, 1])[:3]
            np.testing.assert_allclose(p, f.wMs.act(np.array([t.x_m, t.y_m, 0.0])) * 1e3, atol=1e-6)
            assert _line_distance_mm(p, lines[t.name]) < 1e-5


def test_probe_record_sink_flange_pose_and_calibration(tmp_path):
    """A probe-servo record: ProbeToTracker is the flange ^0T_n, ImageToProbe = ^nT_s S (mm)."""
    import pinocchio as pin
    from types import SimpleNamespace

    from usvs.pipeline.io.plus_record import PlusRecordSink

    nMs = pin.SE3(pin.utils.rpyToMatrix(0.1, -0.2, 0.3), np.array([0.05, 0.01, -0.02]))
    sink = PlusRecordSink(tmp_path / "loop.igs.mha", (0.0005, 0.0004), (100.0, 0.0), nMs)
    wMn = [pin.SE3(pin.utils.rpyToMatrix(0.0, 0.1 * k, 0.0), np.array([0.1 * k, 0.2, 0.3])) for k in range(3)]
    for k in range(3):
        img = np.full((20, 30), 10 * k, np.uint8)
        sink.log_probe_step(SimpleNamespace(k=k, t_s=0.04 * k, wMn=wMn[k], wMs=wMn[k] * nMs,
                                            frame=SimpleNamespace(image=img)))
    sink.log_probe_step(SimpleNamespace(k=3, t_s=0.12, wMn=wMn[0], wMs=None, frame=None))
    sink.close()
    seq = read_plus_sequence(tmp_path / "loop.igs.mha")
    assert len(seq) == 3 and sink.skipped == 1 and seq.spacing_mm == (0.5, 0.4)
    x_px, y_px = 130.0, 50.0  # (30 S_x, 50 S_y) = (15, 20) mm from F_s's origin
    for k in range(3):
        p = seq.transform("ProbeToTracker", k) @ seq.transform("ImageToProbe", k) @ [x_px, y_px, 0, 1]
        np.testing.assert_allclose(p[:3], (wMn[k] * nMs).act(np.array([0.015, 0.020, 0.0])) * 1e3, atol=1e-6)
        assert seq.image(k)[0, 0] == 10 * k and seq.timestamp(k) == pytest.approx(0.04 * k)


def test_render_to_plus_then_track_in_mm(tmp_path, capsys):
    import csv
    import json

    from usvs.pipeline.cli import main

    rec = tmp_path / "r.seq.nrrd"
    assert main(["render", "--frames", "3", "--out", str(rec), "--json", "--no-progress"]) == 0
    assert json.loads(capsys.readouterr().out)["format"] == "plus"
    out = tmp_path / "t.csv"
    assert main(["track", str(rec), "--out", str(out), "--mm", "--json", "--no-progress"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["kind"] == "plus" and res["frames"] == 3 and res["pixel_size_mm"] == [0.5, 0.5]
    rows = list(csv.DictReader(open(out)))
    seq = read_plus_sequence(rec)
    row = next(r for r in rows if r["frame"] == "2" and r["x_px"])
    assert float(row["timestamp_s"]) == pytest.approx(seq.timestamp(2), abs=1e-6)
    assert float(row["x_mm"]) == pytest.approx(float(row["x_px"]) * 0.5, abs=1e-3)
    chain = seq.transform("ProbeToTracker", 2) @ seq.transform("ImageToProbe", 2)
    p = chain @ [float(row["x_px"]), float(row["y_px"]), 0, 1]
    assert [float(row[f"tracker_{a}_mm"]) for a in "xyz"] == pytest.approx(p[:3].tolist(), abs=1e-3)
    mot = tmp_path / "t.mot.txt"
    assert main(["track", str(rec), "--out", str(mot), "--format", "mot", "--mm", "--no-progress"]) == 0
    first = next(csv.reader(open(mot)))
    assert first[:2] == ["1", "1"] and len(first) == 10 and float(first[4]) == 10.0


def test_track_skips_invalid_frames_with_a_warning(tmp_path, capsys):
    import csv

    from usvs.pipeline.cli import main

    path = tmp_path / "rec.igs.mha"
    rng = np.random.default_rng(1)
    with PlusSequenceWriter(path, (0.2, 0.2)) as w:
        for k in range(4):
            w.append(rng.integers(0, 60, (60, 80)).astype(np.uint8), {"ProbeToTracker": np.eye(4)}, 0.1 * k,
                     image_ok=k != 1)
    assert main(["track", str(path), "--out", str(tmp_path / "t.csv"), "--no-progress"]) == 0
    assert f"{path}: frame 1: image status INVALID, not used" in capsys.readouterr().err
    assert sorted({r["frame"] for r in csv.DictReader(open(tmp_path / "t.csv"))}) == ["0", "2", "3"]


@pytest.mark.parametrize("case", ["nan", "truncated"])
def test_track_bad_plus_file_exits_2(tmp_path, capsys, case):
    from usvs.pipeline.cli import main

    path = _small(tmp_path)
    if case == "nan":
        _set_first_number(path, "Seq_Frame0003_ProbeToTrackerTransform", "nan")
    else:
        path.write_bytes(path.read_bytes()[:-5])
    assert main(["track", str(path), "--out", str(tmp_path / "t.csv"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"usvs: error: {path}: ")
    assert ("frame 3, ProbeToTrackerTransform: not finite" if case == "nan" else "truncated data block") in err[0]


def test_servo_record_needs_images(tmp_path, capsys):
    from usvs.pipeline.cli import main

    rec = tmp_path / "loop.igs.mha"
    assert main(["servo", "probe", "--features", "ideal", "--steps", "2", "--record", str(rec)]) == 2
    assert "--record" in capsys.readouterr().err and not rec.exists()


def test_orientation_flipped_into_mf(tmp_path):
    path = _small(tmp_path)
    _edit(path, "UltrasoundImageOrientation = MF", "UltrasoundImageOrientation = UN")
    frames, _, _ = _recording(np.uint8, n=4, shape=(8, 10))
    seq = read_plus_sequence(path)
    np.testing.assert_array_equal(seq.image(1, oriented=False), frames[1])
    np.testing.assert_array_equal(seq.image(1), frames[1][::-1, ::-1])


def test_plus_style_nrrd(tmp_path):
    """A NRRD laid out as PlusLib's vtkPlusNrrdSequenceIO writes it (2 space dimensions, ``:=``
    per-frame fields, the image status as ``Status``), gzip-encoded."""
    import gzip

    frames = [np.arange(12, dtype=np.uint16).reshape(3, 4) * (k + 1) for k in range(3)]
    lines = ["NRRD0004", "# Complete NRRD file format specification at:", "# http://teem.sourceforge.net/nrrd/format.html",
             "dimension: 3", "encoding: gz", "endian: little", "kinds: domain domain list", "sizes: 4 3 3",
             "space dimension: 2", "space directions: (0.25,0) (0,0.5) none", "space origin: (0,0)",
             "type: unsigned short", "ultrasound image orientation:=MF", "ultrasound image type:=BRIGHTNESS"]
    for k in range(3):
        lines += [f"Seq_Frame{k:04d}_ProbeToTrackerTransform:=1 0 0 {k} 0 1 0 0 0 0 1 0 0 0 0 1",
                  f"Seq_Frame{k:04d}_ProbeToTrackerTransformStatus:=OK", f"Seq_Frame{k:04d}_Timestamp:={k * 0.5}",
                  f"Seq_Frame{k:04d}_Status:={'INVALID' if k == 1 else 'OK'}"]
    path = tmp_path / "plus.igs.nrrd"
    path.write_bytes(("\n".join(lines) + "\n\n").encode() + gzip.compress(b"".join(f.tobytes() for f in frames)))
    seq = read_plus_sequence(path)
    assert len(seq) == 3 and seq.pixel_type == np.uint16 and seq.spacing_mm == (0.25, 0.5)
    assert [seq.image_ok(k) for k in range(3)] == [True, False, True]
    np.testing.assert_array_equal(seq.image(2), frames[2])
    assert seq.transform("ProbeToTracker", 2)[0, 3] == 2.0 and seq.timestamp(2) == 1.0


def test_probe_servo_record_end_to_end(tmp_path):
    """``--record`` on the probe loop: each frame's true crossings, carried by the file's
    ImageToProbe and ProbeToTracker (the flange pose), land on the phantom's strings."""
    from usvs.pipeline.cli.servo import _plus_sink
    from usvs.pipeline.servo.probe import load_probe_scenario, run_probe_servo

    sc = load_probe_scenario("paper-1")
    rs = sc.render_scenario()
    sink = _plus_sink(str(tmp_path / "loop.igs.mha"), True, "", rs.probe, sc.pixel_true_m, sc.nMs_true)
    _, recs = run_probe_servo(sc, "images", 3, sink)
    sink.close()
    seq = read_plus_sequence(tmp_path / "loop.igs.mha")
    lines = [r.line for r in rs.scene.reflectors]
    assert len(seq) == 3
    for k, rec in enumerate(recs):
        np.testing.assert_allclose(seq.transform("ProbeToTracker", k)[:3, 3], rec.wMn.translation * 1e3, atol=1e-6)
        chain = seq.transform("ProbeToTracker", k) @ seq.transform("ImageToProbe", k)
        for (x, y), line in zip(rec.true_px, lines):
            assert _line_distance_mm((chain @ [x, y, 0, 1])[:3], line) < 1e-4


def test_big_endian_16_bit_and_its_8_bit_source(tmp_path):
    from usvs.pipeline.io.sources import open_source

    frames = [np.full((6, 8), v, np.uint16) for v in (1000, 500, 250)]
    path = write_plus_sequence(tmp_path / "be.igs.mha", frames, {}, [0, 1, 2], (1, 1), compress=False)
    raw = path.read_bytes()
    end = raw.index(b"\n", raw.index(b"ElementDataFile")) + 1
    swapped = b"".join(f.astype(">u2").tobytes() for f in frames)
    path.write_bytes(raw[:end].replace(b"BinaryDataByteOrderMSB = False", b"BinaryDataByteOrderMSB = True") + swapped)
    seq = read_plus_sequence(path)
    assert seq.image(1)[0, 0] == 500 and seq.image(1).dtype == np.uint16
    # usvs tracks 8-bit frames: one scale for the whole recording, the first frame's maximum to 255
    assert [int(f.image[0, 0]) for f in open_source(path).frames] == [255, 127, 63]


def test_field_numbers_name_the_file_and_the_field():
    from usvs.pipeline.io.plus import field_numbers

    seq = read_plus_sequence(DATA / "NwirePhantomFreehand.igs.mha")
    assert field_numbers("1 2 3 4", seq, "frame 0, UsvsTrackedPoints", per=2).tolist() == [1, 2, 3, 4]
    for raw, kw, message in (("1 x", {}, "not numbers"), ("1 2 3", {"per": 2}, "3 numbers, expected a multiple of 2"),
                             ("1 nan", {}, "not finite"), ("1 2", {"count": 16}, "2 numbers, expected 16")):
        with pytest.raises(PlusFormatError, match=rf"NwirePhantomFreehand.igs.mha: frame 0, F: {message}"):
            field_numbers(raw, seq, "frame 0, F", **kw)
