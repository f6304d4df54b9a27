"""The text header of a PLUS sequence file (MetaImage or NRRD): parsed and checked.

MetaImage: ``Name = value`` lines from ``ObjectType = Image`` to ``ElementDataFile = LOCAL`` (the
pixels follow in the same file) or ``= name.raw`` (beside the header).  NRRD: ``NRRD000N``, then
``field: value`` and ``key:=value`` lines up to a blank line (pixels follow) or a ``data file:``
field.  Per-frame fields are ``Seq_FrameNNNN_<Name>`` in both (PlusLib's
``vtkPlusMetaImageSequenceIO::ReadImageHeader`` and ``vtkPlusNrrdSequenceIO::ReadImageHeader``).
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["PlusFormatError", "PlusHeader", "parse_header", "MET_TYPES", "NRRD_TYPES"]

MAX_HEADER_LINE = 1 << 16  # bytes; a longer "line" is binary data, not header text
#: largest frame read (pixels): 4096 x 4096; a larger DimSize is a lie, not an ultrasound frame
MAX_FRAME_PIXELS = 1 << 24
#: most frames a sequence may declare (9 h at 30 frames/s); more is a lie about DimSize
MAX_FRAMES = 1_000_000
#: largest pixel size accepted (mm): 1 m per pixel is no ultrasound image
MAX_SPACING_MM = 1000.0
#: MetaImage ``ElementType`` -> numpy dtype (little-endian; byte order applied after)
MET_TYPES = {"MET_UCHAR": "u1", "MET_CHAR": "i1", "MET_USHORT": "u2", "MET_SHORT": "i2",
             "MET_UINT": "u4", "MET_INT": "i4", "MET_FLOAT": "f4", "MET_DOUBLE": "f8"}
#: NRRD ``type`` -> numpy dtype
NRRD_TYPES = {"uchar": "u1", "unsigned char": "u1", "uint8": "u1", "uint8_t": "u1",
              "signed char": "i1", "int8": "i1", "int8_t": "i1",
              "ushort": "u2", "unsigned short": "u2", "unsigned short int": "u2", "uint16": "u2",
              "uint16_t": "u2", "short": "i2", "short int": "i2", "signed short": "i2",
              "signed short int": "i2", "int16": "i2", "int16_t": "i2",
              "float": "f4", "double": "f8"}
_FRAME_FIELD = re.compile(r"^Seq_Frame(\d+)_(.+)$", re.IGNORECASE)


class PlusFormatError(ValueError):
    """A PLUS sequence file usvs cannot use; the message is one line ``FILE: what is wrong``."""


@dataclass
class PlusHeader:
    """A PLUS sequence file's header, parsed and checked (:func:`parse_header`).

    Attributes
    ----------
    path : pathlib.Path
        The header file.
    fields : dict
        Global fields, raw strings.
    frames : list of dict
        Per frame: {field name without ``Seq_FrameNNNN_``: raw string}.
    frame_shape : (int, int)
        (rows, cols) of a frame (px).
    dtype : numpy.dtype
        Of a pixel, with the file's byte order.
    spacing_mm : (float, float)
        Pixel size along columns and rows (mm/px).
    orientation : str
        ``UltrasoundImageOrientation``.
    image_type : str
        ``UltrasoundImageType``.
    data_path : pathlib.Path
        The file holding the pixels.
    data_offset : int
        Where they start in it (bytes).
    data_size : int or None
        Compressed bytes (None: to the end of the file).
    compression : str or None
        None, ``zlib`` or ``gzip``.
    """
    path: Path
    fields: dict  # global fields, raw strings
    frames: list  # per frame: {field name: raw string}
    frame_shape: tuple
    dtype: np.dtype
    spacing_mm: tuple
    orientation: str
    image_type: str
    data_path: Path
    data_offset: int
    data_size: int | None  # compressed bytes (None: to the end of the file)
    compression: str | None  # None, "zlib" or "gzip"


def _fail(path: Path, what: str):
    raise PlusFormatError(f"{path}: {what}")


def _text(path: Path, lineno: int, raw: bytes) -> str:
    try:
        return raw.decode("ascii").strip("\r\n")
    except UnicodeDecodeError:
        _fail(path, f"header line {lineno}: binary bytes before the end of the header "
                    "(no ElementDataFile line / blank line before the data?)")


def _read_lines(path: Path, fh, metaimage: bool):
    """(lines, offset after the header, data file field or None); the header's last line is
    ``ElementDataFile`` (MetaImage) or a blank line / EOF after ``data file`` (NRRD)."""
    lines = []
    while True:
        raw = fh.readline(MAX_HEADER_LINE)
        if not raw:
            if metaimage:
                _fail(path, "no ElementDataFile line: the header does not say where the pixels are")
            return lines, fh.tell()
        if len(raw) == MAX_HEADER_LINE and not raw.endswith(b"\n"):
            _fail(path, f"header line {len(lines) + 1}: longer than {MAX_HEADER_LINE} bytes (binary data?)")
        text = _text(path, len(lines) + 1, raw)
        if not metaimage and text == "":
            return lines, fh.tell()
        lines.append(text)
        if metaimage and text.split("=", 1)[0].strip().lower() == "elementdatafile":
            return lines, fh.tell()


def _split(path: Path, lineno: int, text: str, metaimage: bool):
    if metaimage:
        if "=" not in text:
            _fail(path, f"header line {lineno}: not 'Name = value': {text[:60]!r}")
        name, value = text.split("=", 1)
        return name.strip(), value.strip()
    if lineno == 1 or text.startswith("#"):
        return None, None
    m = re.match(r"^([^:]+):=?(.*)$", text)
    if not m:
        _fail(path, f"header line {lineno}: not 'field: value' or 'key:=value': {text[:60]!r}")
    return m.group(1).strip(), m.group(2).strip()


def _collect(path: Path, lines: list, metaimage: bool):
    """Global fields and per-frame fields {frame: {name: value}}."""
    fields, frames = {}, {}
    for lineno, text in enumerate(lines, start=1):
        name, value = _split(path, lineno, text, metaimage)
        if name is None:
            continue
        m = _FRAME_FIELD.match(name)
        if m:
            frames.setdefault(int(m.group(1)), {})[m.group(2)] = value
        elif name.lower().startswith("seq_frame"):
            _fail(path, f"header line {lineno}: frame field without a frame number: {name!r}")
        else:
            fields[name] = value
    return fields, frames


def _get(fields: dict, name: str):
    for key, value in fields.items():
        if key.lower() == name.lower():
            return value
    return None


def _ints(path: Path, raw: str | None, name: str) -> list[int]:
    try:
        values = [int(v) for v in (raw or "").split()]
    except ValueError:
        _fail(path, f"{name}: not whole numbers: {raw!r}")
    if not values or any(v < 0 for v in values):
        _fail(path, f"{name}: missing or negative: {raw!r}")
    return values


def _layout(path: Path, sizes: list[int], kinds: list[str] | None, sizes_name: str):
    """(rows, cols, frame count) from the sizes and kinds (``domain``... then ``list``/``time``)."""
    kinds = kinds or ["domain"] * (len(sizes) - 1) + ["list"] if len(sizes) >= 3 else ["domain"] * len(sizes)
    if len(kinds) != len(sizes):
        _fail(path, f"{sizes_name} has {len(sizes)} sizes, kinds has {len(kinds)}")
    domain = [s for s, k in zip(sizes, kinds) if k.lower() in ("domain", "space")]
    frames = [s for s, k in zip(sizes, kinds) if k.lower() in ("list", "time")]
    other = [k for k in kinds if k.lower() not in ("domain", "space", "list", "time")]
    if other:
        _fail(path, f"kinds {' '.join(other)}: usvs reads single-channel frames (no vector/colour axis)")
    if len(domain) < 2 or any(s != 1 for s in domain[2:]):
        _fail(path, f"{sizes_name} {' '.join(map(str, sizes))}: usvs reads 2-D frames (a third size of 1)")
    count = frames[0] if frames else 1
    if domain[0] == 0 or domain[1] == 0:
        _fail(path, f"{sizes_name} {' '.join(map(str, sizes))}: a frame needs at least 1 x 1 pixel")
    if domain[0] * domain[1] > MAX_FRAME_PIXELS:
        _fail(path, f"{sizes_name} {' '.join(map(str, sizes))}: frames of {domain[0]} x {domain[1]} pixels "
                    f"(allowed: at most {MAX_FRAME_PIXELS} pixels a frame)")
    if count > MAX_FRAMES:
        _fail(path, f"{sizes_name} {' '.join(map(str, sizes))}: {count} frames (allowed: at most {MAX_FRAMES})")
    return domain[1], domain[0], count


def _frame_list(path: Path, frames: dict, count: int) -> list:
    if frames and max(frames) >= count:
        _fail(path, f"frame fields up to Seq_Frame{max(frames):04d}, the header says {count} frames")
    if frames and len(frames) < count:
        missing = next(k for k in range(count) if k not in frames)
        _fail(path, f"fields for {len(frames)} frames, the header says {count} (frame {missing} has none)")
    none: dict = {}  # frames without fields share one empty mapping (read only)
    return [frames.get(k, none) for k in range(count)]


def parse_header(path: Path) -> PlusHeader:
    """Parse and check the header of a PLUS sequence file (MetaImage or NRRD).

    Parameters
    ----------
    path : pathlib.Path

    Returns
    -------
    PlusHeader

    Raises
    ------
    PlusFormatError
        One line ``FILE: what is wrong`` (a ValueError).
    """
    if not path.is_file():
        _fail(path, "no such file")
    with open(path, "rb") as fh:
        first = fh.readline(MAX_HEADER_LINE)
        fh.seek(0)
        if first.startswith(b"NRRD"):
            lines, offset = _read_lines(path, fh, metaimage=False)
            return _nrrd(path, lines, offset)
        if first.split(b"=", 1)[0].strip().lower() != b"objecttype":
            _fail(path, "not a MetaImage (no 'ObjectType = Image' first line) nor a NRRD (no 'NRRD000N')")
        lines, offset = _read_lines(path, fh, metaimage=True)
    return _metaimage(path, lines, offset)


def _metaimage(path: Path, lines: list, offset: int) -> PlusHeader:
    fields, frames = _collect(path, lines, metaimage=True)
    if (_get(fields, "ObjectType") or "").lower() != "image":
        _fail(path, f"ObjectType = {_get(fields, 'ObjectType')}, a PLUS sequence is an Image")
    if (_get(fields, "BinaryData") or "True").lower() != "true":
        _fail(path, "BinaryData = False: usvs reads binary pixel data only (as PLUS does)")
    etype = (_get(fields, "ElementType") or "").upper()
    if etype not in MET_TYPES:
        _fail(path, f"ElementType {etype or '(missing)'}: usvs reads {', '.join(MET_TYPES)}")
    channels = _ints(path, _get(fields, "ElementNumberOfChannels") or "1", "ElementNumberOfChannels")[0]
    if channels != 1:
        _fail(path, f"ElementNumberOfChannels = {channels}: usvs reads single-channel (grey) frames")
    msb = (_get(fields, "BinaryDataByteOrderMSB") or _get(fields, "ElementByteOrderMSB") or "False").lower() == "true"
    dtype = np.dtype(MET_TYPES[etype]).newbyteorder(">" if msb else "<")
    kinds = (_get(fields, "Kinds") or "").split() or None
    rows, cols, count = _layout(path, _ints(path, _get(fields, "DimSize"), "DimSize"), kinds, "DimSize")
    spacing = _floats(path, _get(fields, "ElementSpacing") or "1 1", "ElementSpacing")
    data_file = _get(fields, "ElementDataFile")
    compressed = (_get(fields, "CompressedData") or "False").lower() == "true"
    csize = _ints(path, _get(fields, "CompressedDataSize"), "CompressedDataSize")[0] if compressed else None
    data_path, data_offset = _data_location(path, data_file, offset, local="LOCAL")
    h = PlusHeader(path, fields, _frame_list(path, frames, count), (rows, cols), dtype,
                   (spacing[0], spacing[1]), _get(fields, "UltrasoundImageOrientation") or "MF",
                   _get(fields, "UltrasoundImageType") or "BRIGHTNESS", data_path, data_offset, csize,
                   "zlib" if compressed else None)
    _check_data_size(h, count)
    return h


def _nrrd(path: Path, lines: list, offset: int) -> PlusHeader:
    fields, frames = _collect(path, lines, metaimage=False)
    ntype = (_get(fields, "type") or "").lower()
    if ntype not in NRRD_TYPES:
        _fail(path, f"type {ntype or '(missing)'}: usvs reads {', '.join(sorted(set(NRRD_TYPES)))}")
    for skip in ("line skip", "byte skip"):
        if (_get(fields, skip) or "0").strip() != "0":
            _fail(path, f"{skip}: {_get(fields, skip)}: usvs reads NRRD data that starts right after the header")
    encoding = (_get(fields, "encoding") or "").lower()
    if encoding not in ("raw", "gz", "gzip"):
        _fail(path, f"encoding {encoding or '(missing)'}: usvs reads raw and gzip NRRD data")
    big = (_get(fields, "endian") or "little").lower() == "big"
    dtype = np.dtype(NRRD_TYPES[ntype]).newbyteorder(">" if big else "<")
    kinds = (_get(fields, "kinds") or "").split() or None
    rows, cols, count = _layout(path, _ints(path, _get(fields, "sizes"), "sizes"), kinds, "sizes")
    spacing = _nrrd_spacing(path, fields)
    data_path, data_offset = _data_location(path, _get(fields, "data file") or _get(fields, "datafile"),
                                            offset, local=None)
    h = PlusHeader(path, fields, _frame_list(path, frames, count), (rows, cols), dtype, spacing,
                   _get(fields, "ultrasound image orientation") or "MF",
                   _get(fields, "ultrasound image type") or "BRIGHTNESS", data_path, data_offset, None,
                   "gzip" if encoding != "raw" else None)
    _check_data_size(h, count)
    return h


def _floats(path: Path, raw: str, name: str) -> list[float]:
    try:
        values = [float(v) for v in raw.split()]
    except ValueError:
        _fail(path, f"{name}: not numbers: {raw!r}")
    if len(values) < 2 or not all(_spacing_ok(v) for v in values[:2]):
        _fail(path, f"{name}: {raw!r} (allowed: two pixel sizes > 0 and <= {MAX_SPACING_MM:g} mm)")
    return values


def _spacing_ok(v: float) -> bool:
    return bool(np.isfinite(v) and 0 < v <= MAX_SPACING_MM)


def _nrrd_spacing(path: Path, fields: dict) -> tuple[float, float]:
    """Pixel size (mm) from ``space directions`` (the vectors' lengths) or ``spacings``."""
    directions = _get(fields, "space directions")
    if directions:
        vectors = re.findall(r"\(([^)]*)\)", directions)
        try:
            vecs = [np.array([float(v) for v in vec.split(",")]) for vec in vectors[:2]]
        except ValueError:
            _fail(path, f"space directions: not numeric vectors: {directions!r}")
        if len(vecs) == 2 and all(np.all(np.abs(v) <= MAX_SPACING_MM) for v in vecs):
            lengths = [float(np.linalg.norm(v)) for v in vecs]
            if all(_spacing_ok(v) for v in lengths):
                return lengths[0], lengths[1]
        _fail(path, f"space directions: {directions!r} (allowed: two vectors of length > 0 and "
                    f"<= {MAX_SPACING_MM:g} mm)")
    spacings = _get(fields, "spacings")
    values = _floats(path, " ".join(v for v in (spacings or "1 1").split() if v.lower() != "nan"), "spacings")
    return values[0], values[1]


def _data_location(path: Path, data_file: str | None, offset: int, local: str | None):
    """(file holding the pixels, byte offset of the data block in it)."""
    if data_file is None or (local is not None and data_file.upper() == local):
        if data_file is None and local is not None:
            _fail(path, "no ElementDataFile line")
        return path, offset
    if "%" in data_file or data_file.upper().startswith("LIST"):
        _fail(path, f"data file {data_file!r}: a list of files per frame is not supported (one data file)")
    data_path = Path(data_file) if os.path.isabs(data_file) else path.parent / data_file
    if not data_path.is_file():
        _fail(path, f"data file {data_file}: not found beside the header ({data_path})")
    return data_path, 0


def _check_data_size(h: PlusHeader, count: int):
    """The data block holds exactly ``count`` frames (raw) or its compressed bytes are all there."""
    available = h.data_path.stat().st_size - h.data_offset
    frame_bytes = h.frame_shape[0] * h.frame_shape[1] * h.dtype.itemsize
    where = "" if h.data_path == h.path else f" ({h.data_path.name})"
    if h.compression == "zlib":
        if h.data_size > available:
            _fail(h.path, f"truncated data block{where}: CompressedDataSize = {h.data_size} bytes, "
                          f"the file holds {available}")
        return
    if h.compression == "gzip":
        if available <= 0:
            _fail(h.path, f"no data block{where} after the header")
        return
    expected = count * frame_bytes
    if available < expected:
        whole = available // frame_bytes if frame_bytes else 0
        _fail(h.path, f"truncated data block{where}: {available} bytes, {count} frames of "
                      f"{h.frame_shape[1]}x{h.frame_shape[0]} {h.dtype.name} need {expected} "
                      f"({whole} whole frames there)")
    if available > expected:
        _fail(h.path, f"mis-sized data block{where}: {available} bytes, {count} frames of "
                      f"{h.frame_shape[1]}x{h.frame_shape[0]} {h.dtype.name} are {expected} "
                      "(wrong DimSize or ElementType?)")
