"""DICOM ultrasound as a frame source: the pixel size from the ultrasound region calibration, the
frame times, and a cine decoded one frame at a time.

- Pixel size: of ``SequenceOfUltrasoundRegions`` (PS3.3 C.8.5.5) the first region that is 2-D
  (``RegionSpatialFormat`` 1, or absent), tissue (``RegionDataType`` 1) before any other, whose
  ``PhysicalUnitsXDirection`` and ``PhysicalUnitsYDirection`` are both 3 (cm): its
  ``PhysicalDeltaX``/``Y`` (cm per pixel) x 10 = mm per pixel.  Without such a region,
  ``PixelSpacing`` (mm; row spacing first) when present, else unknown.
- Frame times (s): ``FrameTimeVector`` (ms between frames, the first 0) summed, else
  ``FrameTime`` (ms per frame) x index, else ``CineRate`` / ``RecommendedDisplayFrameRate``
  (frames/s), else unknown.
- Frames: the header is read without the pixel data and ``pydicom.pixels.iter_pixels`` decodes one
  frame at a time, so a long cine never sits in memory whole.
"""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

__all__ = ["dicom_source", "ultrasound_pixel_size_mm", "frame_times_s", "UNITS_CM", "SPATIAL_2D", "TISSUE"]

UNITS_CM = 3  # PhysicalUnitsX/YDirection code for centimetres
SPATIAL_2D = 1  # RegionSpatialFormat: 2-D (tissue or flow) image
TISSUE = 1  # RegionDataType: tissue
MM_PER_CM = 10.0


def _warn(message: str):
    print(f"usvs: warning: {message}", file=sys.stderr)


def ultrasound_pixel_size_mm(ds, where: str) -> tuple[float, float] | None:
    """(x, y) mm per pixel from the dataset's ultrasound region (or ``PixelSpacing``); None when
    unknown.  A region in other units (a Doppler strip in cm/s and s, say) is passed over; when
    no region qualifies a warning says why."""
    regions = list(getattr(ds, "SequenceOfUltrasoundRegions", None) or [])
    spatial = [r for r in regions if int(getattr(r, "RegionSpatialFormat", SPATIAL_2D)) == SPATIAL_2D]
    spatial.sort(key=lambda r: int(getattr(r, "RegionDataType", TISSUE)) != TISSUE)
    for reg in spatial:
        ux, uy = getattr(reg, "PhysicalUnitsXDirection", None), getattr(reg, "PhysicalUnitsYDirection", None)
        dx, dy = getattr(reg, "PhysicalDeltaX", None), getattr(reg, "PhysicalDeltaY", None)
        if ux == UNITS_CM and uy == UNITS_CM and dx and dy:
            return abs(float(dx)) * MM_PER_CM, abs(float(dy)) * MM_PER_CM
    if regions:
        units = [(getattr(r, "PhysicalUnitsXDirection", None), getattr(r, "PhysicalUnitsYDirection", None))
                 for r in regions]
        _warn(f"{where}: no 2-D ultrasound region in cm (region units X/Y: {units}; 3 = cm): pixel size unknown")
    spacing = getattr(ds, "PixelSpacing", None)
    if spacing is not None and len(spacing) == 2 and float(spacing[0]) > 0 and float(spacing[1]) > 0:
        return float(spacing[1]), float(spacing[0])  # PixelSpacing is (row spacing, column spacing)
    return None


def frame_times_s(ds, count: int, where: str) -> list[float] | None:
    """Acquisition time of each frame since the first (s), None when the file does not say."""
    vector = getattr(ds, "FrameTimeVector", None)
    if vector is not None:
        ms = np.asarray([float(v) for v in vector], dtype=np.float64)
        if ms.size == count:
            return (np.cumsum(ms) / 1e3).tolist()
        _warn(f"{where}: FrameTimeVector has {ms.size} values for {count} frames; using FrameTime")
    frame_time = getattr(ds, "FrameTime", None)
    if frame_time is not None and float(frame_time) > 0:
        return [k * float(frame_time) / 1e3 for k in range(count)]
    for rate_tag in ("CineRate", "RecommendedDisplayFrameRate"):
        rate = getattr(ds, rate_tag, None)
        if rate is not None and float(rate) > 0:
            return [k / float(rate) for k in range(count)]
    return None


def _to_8bit(img: np.ndarray, bits_stored: int, rgb: bool) -> np.ndarray:
    """One frame as 8-bit grey: colour to grey, more than 8 stored bits scaled by one constant
    (the stored range to 0..255), so brightness compares across the cine."""
    import cv2

    if rgb and img.ndim == 3:
        img = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2GRAY)
    if img.dtype != np.uint8:
        top = float(2 ** max(bits_stored, 8) - 1)
        img = np.clip(img.astype(np.float32) * (255.0 / top), 0, 255).astype(np.uint8)
    return img


def dicom_source(path: Path):
    """A DICOM file as a :class:`usvs.pipeline.io.sources.Source` (kind ``dicom``)."""
    from usvs.pipeline.io.sources import Source, SourceFrame, _checked

    try:
        import pydicom
        from pydicom.pixels import iter_pixels
    except ImportError:
        raise ValueError(f"{path}: reading DICOM needs pydicom >= 3: pip install 'usvs[dicom]'") from None
    try:
        ds = pydicom.dcmread(str(path), stop_before_pixels=True)
        count = int(getattr(ds, "NumberOfFrames", 1) or 1)
        rows, cols = int(ds.Rows), int(ds.Columns)
    except Exception as exc:  # pydicom raises many types for corrupt files
        raise ValueError(f"{path}: not a readable DICOM image ({exc})") from None
    rgb = int(getattr(ds, "SamplesPerPixel", 1)) == 3
    bits = int(getattr(ds, "BitsStored", 8) or 8)
    times = frame_times_s(ds, count, str(path))

    def gen():
        try:
            for i, img in enumerate(iter_pixels(str(path))):
                t = times[i] if times is not None else None
                yield SourceFrame(i, f"{path.name}[{i}]", _to_8bit(np.asarray(img), bits, rgb), timestamp=t)
        except Exception as exc:  # a decoder error part-way: the frames before it are kept
            raise ValueError(f"{path}: not a readable DICOM image ({exc})") from None

    header = {"dicom": {"rows": rows, "cols": cols, "frames": count}}
    return Source("dicom", _checked(gen()), count, ultrasound_pixel_size_mm(ds, str(path)), header)
