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

import warnings
from pathlib import Path

import numpy as np

from usvs.pipeline.io.notices import warn

__all__ = ["dicom_source", "ultrasound_pixel_size_mm", "frame_times_s", "UNITS_CM", "SPATIAL_2D", "TISSUE"]

UNITS_CM = 3  # PhysicalUnitsX/YDirection code for centimetres
SPATIAL_2D = 1  # RegionSpatialFormat: 2-D (tissue or flow) image
TISSUE = 1  # RegionDataType: tissue
MM_PER_CM = 10.0
MAX_PIXEL_CM = 10.0  # a larger pixel (cm) is no ultrasound image
MAX_FRAME_TIME_MS = 3.6e6  # an hour between two frames
MAX_FRAME_RATE_HZ = 1e5


def _number(ds, tag: str, where: str, lo: float, hi: float, default=None) -> float | None:
    """``tag`` of ``ds`` as a finite number in [lo, hi] (``default`` when absent); ValueError naming
    the file, the tag, the value and the range otherwise."""
    value = getattr(ds, tag, None)
    if value is None or value == "":
        return default
    try:
        number = float(value)
    except (TypeError, ValueError):
        number = float("nan")
    if not lo <= number <= hi:
        raise ValueError(f"{where}: {tag} = {str(value)[:40]!r} (allowed: {lo:g} to {hi:g})")
    return number


def _whole(ds, tag: str, where: str, lo: int, hi: int, default: int) -> int:
    """``tag`` as a whole number in [lo, hi]; ValueError naming the tag otherwise."""
    number = _number(ds, tag, where, lo, hi, default)
    if number != int(number):
        raise ValueError(f"{where}: {tag} = {number:g} (allowed: a whole number, {lo} to {hi})")
    return int(number)


def ultrasound_pixel_size_mm(ds, where: str) -> tuple[float, float] | None:
    """Pixel size from the dataset's ultrasound region (or ``PixelSpacing``).

    A region in other units (a Doppler strip in cm/s and s, say) is passed over; when no region
    qualifies a warning says why.

    Parameters
    ----------
    ds : pydicom.Dataset
    where : str
        Begins error and warning lines (the file).

    Returns
    -------
    (float, float) or None
        ``(x, y)`` (mm/px: column, row spacing), None when unknown.

    Raises
    ------
    ValueError
        A delta or spacing that is not a number in (0, :data:`MAX_PIXEL_CM`] cm, naming the tag.
    """
    regions = list(getattr(ds, "SequenceOfUltrasoundRegions", None) or [])
    spatial = [r for r in regions if _number(r, "RegionSpatialFormat", where, 0, 2**16, SPATIAL_2D) == SPATIAL_2D]
    spatial.sort(key=lambda r: _number(r, "RegionDataType", where, 0, 2**16, TISSUE) != TISSUE)
    for reg in spatial:
        ux, uy = getattr(reg, "PhysicalUnitsXDirection", None), getattr(reg, "PhysicalUnitsYDirection", None)
        if ux == UNITS_CM and uy == UNITS_CM:
            dx = _number(reg, "PhysicalDeltaX", where, -MAX_PIXEL_CM, MAX_PIXEL_CM, 0.0)
            dy = _number(reg, "PhysicalDeltaY", where, -MAX_PIXEL_CM, MAX_PIXEL_CM, 0.0)
            if dx and dy:
                return abs(dx) * MM_PER_CM, abs(dy) * MM_PER_CM
    if regions:
        units = [(getattr(r, "PhysicalUnitsXDirection", None), getattr(r, "PhysicalUnitsYDirection", None))
                 for r in regions]
        warn(f"{where}: no 2-D ultrasound region in cm (region units X/Y: {units}; 3 = cm): pixel size unknown")
    spacing = getattr(ds, "PixelSpacing", None)
    if spacing is None:
        return None
    values = list(spacing) if isinstance(spacing, (list, tuple)) or hasattr(spacing, "__len__") \
        and not isinstance(spacing, str) else [spacing]
    try:
        row, col = (float(v) for v in values)
    except (TypeError, ValueError):
        row = col = float("nan")
    if not (0 < row <= MAX_PIXEL_CM * MM_PER_CM and 0 < col <= MAX_PIXEL_CM * MM_PER_CM):
        raise ValueError(f"{where}: PixelSpacing = {str(spacing)[:60]!r} (allowed: two sizes > 0 and "
                         f"<= {MAX_PIXEL_CM * MM_PER_CM:g} mm)")
    return col, row  # PixelSpacing is (row spacing, column spacing)


def frame_times_s(ds, count: int, where: str) -> list[float] | None:
    """Acquisition time of each frame since the first (``FrameTimeVector``, ``FrameTime``,
    ``CineRate`` or ``RecommendedDisplayFrameRate``, in that order).

    Parameters
    ----------
    ds : pydicom.Dataset
    count : int
        Frames in the file.
    where : str
        Begins error and warning lines (the file).

    Returns
    -------
    list of float or None
        Times (s), None when the file does not say.

    Raises
    ------
    ValueError
        A time or rate that is not a finite number >= 0 in range, naming the tag.
    """
    vector = getattr(ds, "FrameTimeVector", None)
    if vector is not None:
        try:
            ms = np.asarray([float(v) for v in vector], dtype=np.float64)
        except (TypeError, ValueError):
            ms = np.array([np.nan])
        if not np.all(np.isfinite(ms) & (ms >= 0)):
            raise ValueError(f"{where}: FrameTimeVector = {str(vector)[:60]!r} (allowed: finite ms >= 0)")
        if ms.size == count:
            return (np.cumsum(ms) / 1e3).tolist()
        warn(f"{where}: FrameTimeVector has {ms.size} values for {count} frames; using FrameTime")
    frame_time = _number(ds, "FrameTime", where, 0, MAX_FRAME_TIME_MS)
    if frame_time:
        return [k * frame_time / 1e3 for k in range(count)]
    for rate_tag in ("CineRate", "RecommendedDisplayFrameRate"):
        rate = _number(ds, rate_tag, where, 0, MAX_FRAME_RATE_HZ)
        if rate:
            return [k / rate for k in range(count)]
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


def _image_layout(ds, rows: int, cols: int, where: str) -> tuple[int, int, bool]:
    """(frame count, bits stored, colour) checked: frames of at most ``MAX_FRAME_PIXELS`` pixels,
    at most ``MAX_FRAMES`` frames."""
    from usvs.pipeline.io.plus_header import MAX_FRAME_PIXELS, MAX_FRAMES

    if not (0 < rows and 0 < cols and rows * cols <= MAX_FRAME_PIXELS):
        raise ValueError(f"{where}: Rows x Columns = {rows} x {cols} (allowed: 1 to {MAX_FRAME_PIXELS} pixels)")
    count = _whole(ds, "NumberOfFrames", where, 1, MAX_FRAMES, 1)
    bits = _whole(ds, "BitsStored", where, 1, 32, 8)
    samples = _whole(ds, "SamplesPerPixel", where, 1, 4, 1)
    return count, bits, samples == 3


def dicom_source(path: Path):
    """A DICOM file (single frame or multi-frame cine) as a frame source, read lazily.

    Parameters
    ----------
    path : pathlib.Path

    Returns
    -------
    Source
        Kind ``dicom``; 8-bit grey frames with their times (s) and the pixel size (mm/px) if known.

    Raises
    ------
    ValueError
        Naming the file: pydicom absent, not a readable DICOM image, a bad tag (or, while reading,
        a frame that cannot be decoded: the frames before it are kept).
    """
    from usvs.pipeline.io.sources import Source, SourceFrame, _checked

    try:
        import pydicom
        from pydicom.pixels import iter_pixels
    except ImportError:
        raise ValueError(f"{path}: reading DICOM needs pydicom >= 3: pip install 'usvs[dicom]'") from None
    with warnings.catch_warnings(record=True) as said:  # pydicom's notes on odd values: said once, below
        warnings.simplefilter("always")
        try:
            ds = pydicom.dcmread(str(path), stop_before_pixels=True)
            rows, cols = int(ds.Rows), int(ds.Columns)
        except Exception as exc:  # pydicom raises many types for corrupt files
            raise ValueError(f"{path}: not a readable DICOM image ({' '.join(str(exc).split())})") from None
        count, bits, rgb = _image_layout(ds, rows, cols, str(path))
        times = frame_times_s(ds, count, str(path))
        pixel_size = ultrasound_pixel_size_mm(ds, str(path))
    for message in dict.fromkeys(" ".join(str(w.message).split()) for w in said):
        warn(f"{path}: {message}")

    def gen():
        i = 0
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # pydicom's notes on odd tags: the checks above said what matters
                for img in iter_pixels(str(path)):
                    if i >= count:
                        break
                    t = times[i] if times is not None else None
                    yield SourceFrame(i, f"{path.name}[{i}]", _to_8bit(np.asarray(img), bits, rgb), timestamp=t)
                    i += 1
        except Exception as exc:  # a decoder error part-way: the frames before it are kept
            raise ValueError(f"{path}: frame {i} of the {count} NumberOfFrames says: not decodable "
                             f"({' '.join(str(exc).split())})") from None

    header = {"dicom": {"rows": rows, "cols": cols, "frames": count}}
    return Source("dicom", _checked(gen()), count, pixel_size, header)
