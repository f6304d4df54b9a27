"""Write a tracked recording as a PLUS sequence file that PLUS, SimpleITK, pynrrd and 3D Slicer read.

The header follows PlusLib's writers (``vtkPlusMetaImageSequenceIO::WriteInitialImageHeader``,
``AppendImagesToHeader``, ``FinalizeHeader``; ``vtkPlusNrrdSequenceIO``): for MetaImage
``ObjectType``, ``NDims = 3``, ..., ``DimSize = cols rows N``, ``Kinds = domain domain list``,
``ElementSpacing = sx sy 1`` (mm), ``UltrasoundImageOrientation = MF``, then per frame
``Seq_FrameNNNN_<Name>Transform`` / ``...TransformStatus`` / ``Timestamp`` / ``ImageStatus`` and last
``ElementDataFile``; the pixels of all frames as one zlib stream (``CompressedData = True``) or raw.
A NRRD is written as Slicer's volume sequence (``dimension: 4``, ``sizes: cols rows 1 N``, ``kinds:
domain domain domain list``, the timestamps as ``axis 3 index values``) with PLUS's per-frame
``Seq_FrameNNNN_...:=`` fields beside them, so Slicer's Sequences module and PLUS/IGSIO both read it.

Frames stream to a temporary data file as they come (constant memory); :meth:`close` writes the
header and moves the result into place, so an existing file is replaced only by a complete one.
"""
from __future__ import annotations

import os
import zlib
from pathlib import Path

import numpy as np

from usvs.pipeline.io.inflate import GZIP, ZLIB

__all__ = ["PlusSequenceWriter", "write_plus_sequence", "NUMBER_FORMAT"]

NUMBER_FORMAT = ".10g"  # transforms and spacing: 10 significant digits (PLUS prints 6)
_MET_TYPES = {np.dtype("u1"): "MET_UCHAR", np.dtype("u2"): "MET_USHORT", np.dtype("i2"): "MET_SHORT"}
_NRRD_TYPES = {np.dtype("u1"): "uint8", np.dtype("u2"): "uint16", np.dtype("i2"): "int16"}
COPY_CHUNK = 1 << 20


def _num(v: float) -> str:
    return format(float(v), NUMBER_FORMAT)


def _matrix_text(m) -> str:
    return " ".join(_num(v) for v in np.asarray(m, dtype=np.float64).reshape(16))


class PlusSequenceWriter:
    """Append frames with their transforms; :meth:`close` finishes the file.

    Parameters
    ----------
    path : str or pathlib.Path
        ``*.mha`` (pixels in the file), ``*.mhd`` (pixels in ``*.raw``/``*.zraw`` beside it) or
        ``*.nrrd`` (``.seq.nrrd``/``.igs.nrrd``).
    spacing_mm : (float, float)
        ``(sx, sy)`` pixel size along columns and rows (mm/px).
    compress : bool, optional
        One zlib (MetaImage) / gzip (NRRD) stream for all frames, as PLUS writes it.
    fields : dict, optional
        Extra global header fields (name -> text).

    Raises
    ------
    ValueError
        Another suffix, or the file cannot be written.
    """

    def __init__(self, path: str | Path, spacing_mm, compress: bool = True, fields: dict | None = None):
        self.path = Path(path)
        suffix = self.path.suffix.lower()
        if suffix not in (".mha", ".mhd", ".nrrd"):
            raise ValueError(f"{self.path}: a PLUS sequence is written as .mha, .mhd or .nrrd "
                             "(e.g. rec.igs.mha, rec.seq.nrrd)")
        self.nrrd = suffix == ".nrrd"
        self.spacing_mm = tuple(float(v) for v in spacing_mm)
        self.compress, self.extra = compress, dict(fields or {})
        self.frames: list[dict] = []
        self.timestamps: list[float] = []
        self.shape = self.dtype = None
        self._data_path = self.path.with_name(self.path.name + ".part")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._fh = open(self._data_path, "wb")
        except OSError as exc:
            raise ValueError(f"{self.path}: cannot write ({exc.strerror})") from None
        self._z = zlib.compressobj(wbits=GZIP if self.nrrd else ZLIB) if compress else None
        self._compressed_bytes = 0

    def append(self, image: np.ndarray, transforms: dict, timestamp: float, fields: dict | None = None,
               image_ok: bool = True):
        """Add one frame.

        Parameters
        ----------
        image : ndarray, shape (rows, cols)
            uint8, uint16 or int16, the same for every frame.
        transforms : dict
            Name (``ProbeToTracker``) -> 4x4 (mm), or None for a transform whose status is not OK.
        timestamp : float
            (s).
        fields : dict, optional
            Extra per-frame fields (name -> value, written as text).
        image_ok : bool, optional
            False: the frame's image status is INVALID.

        Raises
        ------
        ValueError
            A frame of another type or shape than the first.
        """
        img = np.ascontiguousarray(image)
        if self.shape is None:
            if img.ndim != 2 or img.dtype not in _MET_TYPES:
                raise ValueError(f"{self.path}: frames must be 2-D uint8/uint16/int16, got {img.dtype} {img.shape}")
            self.shape, self.dtype = img.shape, img.dtype
        elif img.shape != self.shape or img.dtype != self.dtype:
            raise ValueError(f"{self.path}: frame {len(self.frames)} is {img.dtype} {img.shape}, "
                             f"the sequence is {self.dtype} {self.shape}")
        self._write(img.astype(img.dtype.newbyteorder("<"), copy=False).tobytes())
        record = {}
        for name, m in transforms.items():
            record[f"{name}Transform"] = _matrix_text(np.eye(4) if m is None else m)
            record[f"{name}TransformStatus"] = "OK" if m is not None else "INVALID"
        record["Timestamp"] = f"{float(timestamp):.6f}"
        record.update({k: str(v) for k, v in (fields or {}).items()})
        record["Status" if self.nrrd else "ImageStatus"] = "OK" if image_ok else "INVALID"
        self.frames.append(record)
        self.timestamps.append(float(timestamp))

    def _write(self, raw: bytes, flush: bool = False):
        if self._z is not None:
            raw = self._z.flush() if flush else self._z.compress(raw)
            self._compressed_bytes += len(raw)
        self._fh.write(raw)

    def close(self) -> Path:
        """Write the header and move the file into place (through a temporary file).

        Returns
        -------
        pathlib.Path
            The file.

        Raises
        ------
        ValueError
            No frames were added, or the file cannot be written.
        """
        if self._fh.closed:
            return self.path
        if self._z is not None:
            self._write(b"", flush=True)
        self._fh.close()
        if not self.frames:
            self._data_path.unlink(missing_ok=True)
            raise ValueError(f"{self.path}: no frames to write")
        header = (self._nrrd_header() if self.nrrd else self._metaimage_header()).encode("ascii")
        if self.path.suffix.lower() == ".mhd":
            os.replace(self._data_path, self._mhd_data_path())
            _write_atomic(self.path, header, None)
        else:
            _write_atomic(self.path, header, self._data_path)
            self._data_path.unlink(missing_ok=True)
        return self.path

    def _mhd_data_path(self) -> Path:
        return self.path.with_suffix(".zraw" if self.compress else ".raw")

    def _frame_lines(self, sep: str) -> list[str]:
        return [f"Seq_Frame{k:04d}_{name}{sep}{value}"
                for k, record in enumerate(self.frames) for name, value in record.items()]

    def _metaimage_header(self) -> str:
        rows, cols = self.shape
        sx, sy = self.spacing_mm
        lines = ["ObjectType = Image", "NDims = 3", "AnatomicalOrientation = RAI", "BinaryData = True",
                 "BinaryDataByteOrderMSB = False", "CenterOfRotation = 0 0 0",
                 f"CompressedData = {'True' if self.compress else 'False'}"]
        if self.compress:
            lines.append(f"CompressedDataSize = {self._compressed_bytes}")
        lines += [f"DimSize = {cols} {rows} {len(self.frames)}", "ElementNumberOfChannels = 1",
                  "Kinds = domain domain list", f"ElementSpacing = {_num(sx)} {_num(sy)} 1",
                  f"ElementType = {_MET_TYPES[self.dtype]}", "Offset = 0 0 0",
                  "TransformMatrix = 1 0 0 0 1 0 0 0 1", "UltrasoundImageOrientation = MF",
                  "UltrasoundImageType = BRIGHTNESS"]
        lines += [f"{k} = {v}" for k, v in self.extra.items()]
        lines += self._frame_lines(" = ")
        data = self._mhd_data_path().name if self.path.suffix.lower() == ".mhd" else "LOCAL"
        lines.append(f"ElementDataFile = {data}")
        return "\n".join(lines) + "\n"

    def _nrrd_header(self) -> str:
        rows, cols = self.shape
        sx, sy = self.spacing_mm
        lines = ["NRRD0004", "# Complete NRRD file format specification at:",
                 "# http://teem.sourceforge.net/nrrd/format.html", "# written by usvs",
                 f"type: {_NRRD_TYPES[self.dtype]}", "dimension: 4", "space: left-posterior-superior",
                 f"sizes: {cols} {rows} 1 {len(self.frames)}",
                 f"space directions: ({_num(sx)},0,0) (0,{_num(sy)},0) (0,0,1) none",
                 "kinds: domain domain domain list", 'labels: "" "" "" "time"', "endian: little",
                 f"encoding: {'gzip' if self.compress else 'raw'}", "space origin: (0,0,0)",
                 "axis 3 index type:=numeric",
                 "axis 3 index values:=" + " ".join(f"{t:.6f}" for t in self.timestamps),
                 "DataNodeClassName:=vtkMRMLScalarVolumeNode",
                 "ultrasound image orientation:=MF", "ultrasound image type:=BRIGHTNESS"]
        lines += [f"{k}:={v}" for k, v in self.extra.items()]
        lines += self._frame_lines(":=")
        return "\n".join(lines) + "\n\n"

    def abort(self):
        """Drop the partial data (nothing at ``path`` is touched)."""
        if not self._fh.closed:
            self._fh.close()
        self._data_path.unlink(missing_ok=True)

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *exc):
        if exc_type is None:
            self.close()
        elif exc_type is KeyboardInterrupt and self.frames:
            self.close()  # keep what was recorded before the interruption
        else:
            self.abort()


def _write_atomic(path: Path, header: bytes, data_path: Path | None):
    """``header`` (then the bytes of ``data_path``) into ``path`` through a temporary file."""
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as out:
            out.write(header)
            if data_path is not None:
                with open(data_path, "rb") as src:
                    while chunk := src.read(COPY_CHUNK):
                        out.write(chunk)
        os.replace(tmp, path)
    except OSError as exc:
        tmp.unlink(missing_ok=True)
        raise ValueError(f"{path}: cannot write ({exc.strerror})") from None


def write_plus_sequence(path: str | Path, frames, transforms: dict, timestamps, spacing_mm,
                        extra_fields: dict | None = None, frame_fields=None, compress: bool = True) -> Path:
    """Write a whole recording at once.

    Parameters
    ----------
    path : str or pathlib.Path
        As :class:`PlusSequenceWriter`.
    frames : iterable of ndarray
        (rows, cols) images (uint8/uint16/int16).
    transforms : dict
        Name -> one 4x4 (constant, e.g. ``ImageToProbe``) or a sequence of 4x4 / None per frame (mm).
    timestamps : sequence of float
        Per frame (s).
    spacing_mm : (float, float)
        ``(sx, sy)`` (mm/px).
    extra_fields : dict, optional
        Global header fields.
    frame_fields : sequence of dict or None, optional
        Per frame, extra fields.
    compress : bool, optional

    Returns
    -------
    pathlib.Path
    """
    const = {n: m for n, m in transforms.items() if isinstance(m, np.ndarray) and m.shape == (4, 4)}
    with PlusSequenceWriter(path, spacing_mm, compress=compress, fields=extra_fields) as w:
        for k, (img, t) in enumerate(zip(frames, timestamps)):
            poses = {n: (const[n] if n in const else m[k]) for n, m in transforms.items()}
            w.append(img, poses, t, frame_fields[k] if frame_fields else None)
    return Path(path)
