"""Tracked ultrasound recordings in the PLUS toolkit's sequence format (read lazily; write).

A PLUS sequence file (``.igs.mha`` / ``.seq.mha`` MetaImage, ``.mhd`` + ``.raw``/``.zraw``,
``.igs.nrrd`` / ``.seq.nrrd`` NRRD) holds N frames of one size as a 3-D image (columns, rows, N)
and, in its text header, every per-frame field ``Seq_FrameNNNN_<Name> = value``:
``<From>To<To>Transform`` (16 numbers, a row-major 4x4 in mm), ``<From>To<To>TransformStatus``
(``OK`` or ``INVALID``...), ``Timestamp`` (s) and ``ImageStatus``.  The format is PlusLib's
(``vtkPlusMetaImageSequenceIO``, ``vtkPlusNrrdSequenceIO``; documented as ``FileSequenceFile``).

:func:`read_plus_sequence` parses the header only, checks it (sizes, the data block's length, every
transform whose status is OK: finite, last row ``0 0 0 1`` and, for a tracker pose, a rotation
part that is a rotation) and reads each frame's bytes when asked; a compressed block (one zlib or
gzip stream for all frames, as PLUS writes it) is inflated piecewise with checkpoints
(:mod:`usvs.pipeline.io.inflate`), so memory stays bounded whatever the length.  Anything wrong
raises :class:`PlusFormatError`, one line naming the file and, where it applies, the frame and field.
"""
from __future__ import annotations

import re
import zlib
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np

from usvs.pipeline.io.inflate import GZIP, ZLIB, InflatedStream, StreamEnded
from usvs.pipeline.io.plus_header import PlusFormatError, parse_header

__all__ = ["PlusSequence", "PlusFormatError", "read_plus_sequence", "is_plus_sequence", "PLUS_SUFFIXES",
           "RIGID_TOLERANCE", "field_numbers"]

#: the file names a PLUS sequence has (``.igs.*``/``.seq.*`` are PLUS's and Slicer's conventions)
PLUS_SUFFIXES = (".mha", ".mhd", ".nrrd", ".nhdr")
#: largest |R^T R - I| entry accepted in the rotation part of a tracker pose (PLUS prints 6 digits)
RIGID_TOLERANCE = 1e-3
CHECKPOINT_FRAMES = 16  # frames between two checkpoints of the inflated stream
STATUS_OK = "OK"
_TRANSFORM_FIELD = re.compile(r"^(\w+?)Transform$")


def is_plus_sequence(path: str | Path) -> bool:
    """Whether a path is named like a PLUS sequence file (MetaImage or NRRD).

    Parameters
    ----------
    path : str or pathlib.Path

    Returns
    -------
    bool
    """
    return Path(path).suffix.lower() in PLUS_SUFFIXES


@dataclass
class PlusSequence:
    """An opened PLUS sequence (:func:`read_plus_sequence`): the header parsed, the frames read on demand.

    Attributes
    ----------
    path : pathlib.Path
        The header file.
    frame_shape : (int, int)
        (rows, cols) of every frame (px).
    pixel_type : numpy.dtype
        Of a pixel (uint8, uint16, int16...).
    spacing_mm : (float, float)
        ``(sx, sy)`` pixel size along columns and rows (mm/px, ``ElementSpacing``).
    orientation : str
        ``UltrasoundImageOrientation`` as written (``MF``, ``MFA``, ``UF``...).
    image_type : str
        ``UltrasoundImageType`` (``BRIGHTNESS`` when absent).
    header : dict
        The global fields, as written (name -> raw string).
    """

    path: Path
    frame_shape: tuple[int, int]
    pixel_type: np.dtype
    spacing_mm: tuple[float, float]
    orientation: str
    image_type: str
    header: dict
    _frames: list[dict] = field(repr=False)
    _data_path: Path = field(repr=False)
    _data_offset: int = field(repr=False)
    _data_size: int | None = field(repr=False)
    _wbits: int | None = field(repr=False)
    _stream: InflatedStream | None = field(default=None, repr=False)
    _fh: object = field(default=None, repr=False)

    def __len__(self) -> int:
        return len(self._frames)

    @property
    def frame_bytes(self) -> int:
        rows, cols = self.frame_shape
        return rows * cols * self.pixel_type.itemsize

    @property
    def compressed(self) -> bool:
        return self._wbits is not None

    @cached_property
    def transform_names(self) -> list[str]:
        """Names of the transforms in the file (``ProbeToTracker``...), in the order first met."""
        names: dict[str, None] = {}
        for fields in self._frames:
            for key in fields:
                m = _TRANSFORM_FIELD.match(key)
                if m:
                    names[m.group(1)] = None
        return list(names)

    def fields(self, k: int) -> dict:
        """Every per-frame field of a frame.

        Parameters
        ----------
        k : int
            Frame index.

        Returns
        -------
        dict
            Name without ``Seq_FrameNNNN_`` -> raw string.

        Raises
        ------
        IndexError
            ``k`` out of range.
        """
        return dict(self._frames[self._index(k)])

    def timestamp(self, k: int) -> float | None:
        """``Timestamp`` of a frame.

        Parameters
        ----------
        k : int
            Frame index.

        Returns
        -------
        float or None
            (s), None when the file has none.

        Raises
        ------
        PlusFormatError
            Not a number.
        """
        raw = self._frames[self._index(k)].get("Timestamp")
        return None if raw is None else _number(raw, self, k, "Timestamp")

    def image_ok(self, k: int) -> bool:
        """Whether a frame's image status is OK (or absent, as PLUS reads it): ``ImageStatus`` in a
        MetaImage, ``Status`` in a PLUS NRRD.

        Parameters
        ----------
        k : int
            Frame index.

        Returns
        -------
        bool
        """
        fields = self._frames[self._index(k)]
        return fields.get("ImageStatus", fields.get("Status", STATUS_OK)).upper() == STATUS_OK

    def transform_ok(self, name: str, k: int) -> bool:
        """Whether ``<name>Transform`` is in a frame with status OK (or no status field).

        Parameters
        ----------
        name : str
            ``ProbeToTracker``, ``ImageToProbe``, ...
        k : int
            Frame index.

        Returns
        -------
        bool
        """
        fields = self._frames[self._index(k)]
        return f"{name}Transform" in fields and \
            fields.get(f"{name}TransformStatus", STATUS_OK).upper() == STATUS_OK

    def transform(self, name: str, k: int) -> np.ndarray | None:
        """``<name>Transform`` of a frame.

        The matrix maps ``From`` coordinates to ``To`` coordinates (``ProbeToTracker``: a point in the
        probe frame, mm, to the tracker frame, mm).  The header check has already rejected a
        non-finite or non-rigid OK transform (see :func:`read_plus_sequence`).

        Parameters
        ----------
        name : str
            ``ProbeToTracker``, ``ImageToProbe``, ...
        k : int
            Frame index.

        Returns
        -------
        ndarray, shape (4, 4), or None
            float64 (mm; ``Image`` ones carry mm/px in their first columns); None when absent or its
            status not OK.
        """
        if not self.transform_ok(name, k):
            return None
        return _matrix(self._frames[k][f"{name}Transform"], self, k, f"{name}Transform")

    def image(self, k: int, oriented: bool = True) -> np.ndarray:
        """A frame's pixels.

        Frames whose :meth:`image_ok` is False are read too (PLUS stores a blank frame there): the
        caller skips them.

        Parameters
        ----------
        k : int
            Frame index.
        oriented : bool, optional
            Flip into PLUS's ``MF`` orientation (marked side left, far side at the bottom: row 0 is
            nearest the transducer), the orientation PLUS's B-mode frames and its ``ImageToProbe``
            calibrations use; else as stored.

        Returns
        -------
        ndarray, shape (rows, cols)
            Of :attr:`pixel_type`, native byte order.

        Raises
        ------
        PlusFormatError
            The data block ends inside the frame, or its compressed data is short or corrupt.
        """
        k = self._index(k)
        raw = self._frame_bytes(k)
        img = np.frombuffer(raw, dtype=self.pixel_type).reshape(self.frame_shape)
        if oriented:
            img = _to_mf(img, self.orientation)
        return img.astype(self.pixel_type.newbyteorder("="), copy=True)

    def _frame_bytes(self, k: int) -> bytes:
        size = self.frame_bytes
        if self._fh is None:
            self._fh = open(self._data_path, "rb")
        if self._wbits is None:
            self._fh.seek(self._data_offset + k * size)
            raw = self._fh.read(size)
            if len(raw) != size:
                raise self.error(f"frame {k}: the data block ends inside it")
            return raw
        if self._stream is None:
            self._stream = InflatedStream(self._fh, self._data_offset, self._data_size, self._wbits,
                                          CHECKPOINT_FRAMES * size)
        try:
            return self._stream.read(k * size, size)
        except StreamEnded as exc:
            raise self.error(f"frame {k}: the compressed data block holds only {exc.inflated // size} "
                             f"whole frames, the header says {len(self)}") from None
        except zlib.error as exc:
            raise self.error(f"frame {k}: corrupt compressed data ({exc})") from None

    def close(self):
        """Close the data file (it reopens on the next read)."""
        if self._fh is not None:
            self._fh.close()
        self._fh, self._stream = None, None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def error(self, what: str) -> PlusFormatError:
        """A :class:`PlusFormatError` ``FILE: what`` for this sequence.

        Parameters
        ----------
        what : str

        Returns
        -------
        PlusFormatError
        """
        return PlusFormatError(f"{self.path}: {what}")

    def _index(self, k: int) -> int:
        if not 0 <= k < len(self._frames):
            raise IndexError(f"{self.path}: frame {k} out of range (0..{len(self._frames) - 1})")
        return k


def _to_mf(img: np.ndarray, orientation: str) -> np.ndarray:
    """Flip an image stored in ``orientation`` (``MF``, ``UF``, ``MN``, ``UN``; a third letter
    for 3-D is ignored) into ``MF``, as PLUS's ``GetFlipAxes`` does for B-mode frames."""
    o = orientation.upper()
    if len(o) >= 2 and o[0] == "U":
        img = img[:, ::-1]
    if len(o) >= 2 and o[1] == "N":
        img = img[::-1, :]
    return img


def _number(raw: str, seq: PlusSequence | None, k: int, name: str) -> float:
    try:
        return float(raw)
    except ValueError:
        raise PlusFormatError(f"{seq.path if seq else ''}: frame {k}, {name}: not a number: {raw!r}") from None


def field_numbers(raw: str, seq: PlusSequence, where: str, count: int | None = None, per: int = 1,
                  finite: bool = True) -> np.ndarray:
    """The numbers of a header or per-frame field.

    Parameters
    ----------
    raw : str
        The field's text.
    seq : PlusSequence
        For the error line.
    where : str
        Names the field (``frame 3, ImageToProbe``).
    count : int, optional
        How many there must be; else any multiple of ``per``.
    per : int, optional
    finite : bool, optional
        All must be finite.

    Returns
    -------
    ndarray, shape (n,)

    Raises
    ------
    PlusFormatError
        Naming the file and the field: not numbers, a wrong count, or not finite.
    """
    try:
        values = np.array([float(v) for v in raw.split()], dtype=np.float64)
    except ValueError:
        raise seq.error(f"{where}: not numbers: {raw[:60]!r}") from None
    if (count is not None and values.size != count) or values.size % per:
        want = count if count is not None else f"a multiple of {per}"
        raise seq.error(f"{where}: {values.size} numbers, expected {want}")
    if finite and not np.all(np.isfinite(values)):
        raise seq.error(f"{where}: not finite: {raw[:60]!r}")
    return values


def _matrix(raw: str, seq: PlusSequence, k: int, name: str) -> np.ndarray:
    """A per-frame 4x4 transform (a NaN is left to :func:`check_transform`, which says so)."""
    return field_numbers(raw, seq, f"frame {k}, {name}", 16, finite=False).reshape(4, 4)


def check_transform(m: np.ndarray, seq: PlusSequence, k: int, name: str, rigid: bool):
    """Raise :class:`PlusFormatError` unless ``m`` is finite with last row 0 0 0 1 and, when
    ``rigid``, a rotation part R with |R^T R - I| <= :data:`RIGID_TOLERANCE` and det R > 0."""
    if not np.all(np.isfinite(m)):
        raise seq.error(f"frame {k}, {name}: not finite (NaN or infinity)")
    if not np.allclose(m[3], (0, 0, 0, 1), atol=1e-9):
        raise seq.error(f"frame {k}, {name}: last row {m[3].tolist()}, a transform has 0 0 0 1")
    if rigid:
        r = m[:3, :3]
        err = float(np.abs(r.T @ r - np.eye(3)).max())
        if err > RIGID_TOLERANCE or np.linalg.det(r) <= 0:
            raise seq.error(f"frame {k}, {name}: the rotation part is not a rotation "
                            f"(|R^T R - I| = {err:.3g}, det {np.linalg.det(r):.4g})")


def _check_transforms(seq: PlusSequence):
    """Every OK transform of every frame parses and is a transform; tracker poses are rigid.

    A transform from ``Image`` (``ImageToProbe``...) carries the pixel size (mm/px) in its
    columns, so only its finiteness and last row are checked.
    """
    names = seq.transform_names
    for k in range(len(seq)):
        for name in names:
            m = seq.transform(name, k)
            if m is not None:
                check_transform(m, seq, k, f"{name}Transform", rigid=not name.lower().startswith("image"))


def read_plus_sequence(path: str | Path) -> PlusSequence:
    """Open a PLUS sequence file: parse and check the header; no pixel is read.

    Parameters
    ----------
    path : str or pathlib.Path
        A ``.mha`` / ``.mhd`` / ``.nrrd`` / ``.nhdr`` file.

    Returns
    -------
    PlusSequence

    Raises
    ------
    PlusFormatError
        one line ``FILE: what is wrong`` (frame and field when relevant): not a MetaImage/NRRD,
        a bad header line, an unsupported pixel type, a missing ``ElementDataFile`` or data file,
        a data block shorter or longer than the header says, fewer frames' fields than
        ``DimSize`` says, a non-finite or non-rigid transform.
    """
    h = parse_header(Path(path))
    seq = PlusSequence(h.path, h.frame_shape, h.dtype, h.spacing_mm, h.orientation, h.image_type,
                       h.fields, h.frames, h.data_path, h.data_offset, h.data_size,
                       {None: None, "zlib": ZLIB, "gzip": GZIP}[h.compression])
    _check_transforms(seq)
    return seq
