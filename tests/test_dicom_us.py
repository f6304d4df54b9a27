"""DICOM ultrasound input: the pixel size of the right ultrasound region (cm -> mm), frame times,
a cine decoded one frame at a time."""
from __future__ import annotations

import csv
import json

import numpy as np
import pytest

pydicom = pytest.importorskip("pydicom")

from usvs.pipeline.cli import main  # noqa: E402
from usvs.pipeline.io.sources import open_source  # noqa: E402


def _region(spatial, dtype, ux, uy, dx, dy):
    from pydicom.dataset import Dataset

    r = Dataset()
    r.RegionSpatialFormat, r.RegionDataType = spatial, dtype
    r.PhysicalUnitsXDirection, r.PhysicalUnitsYDirection = ux, uy
    r.PhysicalDeltaX, r.PhysicalDeltaY = dx, dy
    return r


def write_cine(path, frames, regions=(), bits=8, **timing):
    """A multi-frame US DICOM (explicit VR little endian) with the given regions and timing tags."""
    from pydicom.dataset import Dataset, FileMetaDataset
    from pydicom.uid import ExplicitVRLittleEndian, generate_uid

    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = "1.2.840.10008.5.1.4.1.1.3.1"  # US multi-frame image storage
    meta.MediaStorageSOPInstanceUID = generate_uid()
    meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds = Dataset()
    ds.file_meta = meta
    ds.SOPClassUID, ds.SOPInstanceUID, ds.Modality = meta.MediaStorageSOPClassUID, meta.MediaStorageSOPInstanceUID, "US"
    arr = np.stack(frames).astype(np.uint8 if bits == 8 else np.uint16)
    ds.NumberOfFrames = arr.shape[0]
    ds.Rows, ds.Columns = arr.shape[1:]
    ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
    ds.BitsAllocated = 8 if bits == 8 else 16
    ds.BitsStored, ds.HighBit, ds.PixelRepresentation = bits, bits - 1, 0
    if regions:
        ds.SequenceOfUltrasoundRegions = list(regions)
    for tag, value in timing.items():
        setattr(ds, tag, value)
    ds.PixelData = arr.tobytes()
    ds.save_as(str(path), enforce_file_format=True)
    return path


def _frames(n=4, shape=(40, 50)):
    return [np.full(shape, 20 * k, np.uint8) for k in range(n)]


def test_region_chosen_by_type_and_units(tmp_path):
    doppler = _region(3, 3, 4, 7, 0.01, 2.5)  # a spectral strip: seconds and cm/s, not a pixel size
    tissue = _region(1, 1, 3, 3, 0.02, 0.03)  # 2-D tissue, cm per pixel
    src = open_source(write_cine(tmp_path / "a.dcm", _frames(), [doppler, tissue]))
    assert src.pixel_size_mm == pytest.approx((0.2, 0.3))


def test_region_not_in_cm_gives_no_pixel_size(tmp_path, capsys):
    path = write_cine(tmp_path / "b.dcm", _frames(), [_region(1, 1, 0, 0, 1.0, 1.0)])
    assert open_source(path).pixel_size_mm is None
    assert "no 2-D ultrasound region in cm" in capsys.readouterr().err
    assert main(["track", str(path), "--out", str(tmp_path / "t.csv"), "--mm", "--no-progress"]) == 2
    assert "--mm:" in capsys.readouterr().err


@pytest.mark.parametrize("timing,expected", [
    ({"FrameTimeVector": [0, 33.0, 34.0, 33.0]}, [0.0, 0.033, 0.067, 0.100]),
    ({"FrameTime": 40.0}, [0.0, 0.04, 0.08, 0.12]),
    ({"CineRate": 25}, [0.0, 0.04, 0.08, 0.12]),
    ({}, [None] * 4),
])
def test_frame_times(tmp_path, timing, expected):
    src = open_source(write_cine(tmp_path / "c.dcm", _frames(), **timing))
    got = [f.timestamp for f in src.frames]
    assert got == [pytest.approx(t) if t is not None else None for t in expected]


def test_16_bit_cine_is_scaled_by_stored_bits(tmp_path):
    frames = [np.full((30, 40), v, np.uint16) for v in (0, 2048, 4095)]
    src = open_source(write_cine(tmp_path / "d.dcm", frames, bits=12))
    assert [int(f.image[0, 0]) for f in src.frames] == [0, 127, 255]


def test_cine_is_decoded_frame_by_frame(tmp_path):
    import tracemalloc

    frames = [np.full((256, 256), k % 256, np.uint8) for k in range(200)]  # 13 MB of pixels
    path = write_cine(tmp_path / "e.dcm", frames, [_region(1, 1, 3, 3, 0.01, 0.01)], FrameTime=20.0)
    del frames
    tracemalloc.start()
    src = open_source(path)
    first = [next(src.frames) for _ in range(3)]
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert [int(f.image[0, 0]) for f in first] == [0, 1, 2] and first[2].timestamp == pytest.approx(0.04)
    assert peak < 3 * 2 ** 20, f"peak {peak / 2 ** 20:.1f} MB while reading 3 of 200 frames"


def _blob_frame(centres, seed, shape=(160, 200)):
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[: shape[0], : shape[1]]
    img = rng.normal(30, 6, shape)
    for cx, cy in centres:
        img += 200 * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * 2.5 ** 2))
    return np.clip(img, 0, 255).astype(np.uint8)


def test_track_dicom_csv_has_times_and_mm(tmp_path, capsys):
    frames = [_blob_frame([(60 + k, 80), (150 - k, 110)], k) for k in range(5)]
    path = write_cine(tmp_path / "f.dcm", frames, [_region(1, 1, 3, 3, 0.015, 0.02)], FrameTime=50.0)
    out = tmp_path / "t.csv"
    assert main(["track", str(path), "--out", str(out), "--mm", "--json", "--no-progress"]) == 0
    assert json.loads(capsys.readouterr().out)["frames"] == 5
    row = next(r for r in csv.DictReader(open(out)) if r["frame"] == "4" and r["x_px"])
    assert float(row["timestamp_s"]) == pytest.approx(0.2)
    assert float(row["x_mm"]) == pytest.approx(float(row["x_px"]) * 0.15, abs=1e-3)
    assert float(row["y_mm"]) == pytest.approx(float(row["y_px"]) * 0.2, abs=1e-3)
