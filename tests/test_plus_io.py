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
