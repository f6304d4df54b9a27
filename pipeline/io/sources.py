"""Frame sources for ``usvs track``: image folders, multi-page TIFF, video, DICOM cine, usvs sequences,
PLUS tracked recordings (``.igs.mha``, ``.seq.mha``, ``.mhd``, ``.seq.nrrd``...).

Every source yields :class:`SourceFrame` items in order; a PLUS recording's frames carry their
timestamp and tracked poses (mm), a DICOM cine's its frame time.  A frame that cannot be used carries an
``error`` (one sentence naming the file or frame and the reason) instead of an image, so that the
caller decides between stopping and skipping; nothing before it is lost.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np

from usvs.pipeline.io.native_stderr import captured
from usvs.pipeline.io.notices import warn
from usvs.pipeline.io.plus import is_plus_sequence, read_plus_sequence
from usvs.pipeline.io.sequence import SEQUENCE_FILE, iter_sequence_frames, read_sequence_header

__all__ = ["SourceFrame", "open_source", "IMAGE_EXTENSIONS", "VIDEO_EXTENSIONS"]

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
VIDEO_EXTENSIONS = (".mp4", ".avi", ".mov", ".mkv", ".wmv")


@dataclass
class SourceFrame:
    """One input frame.

    Attributes
    ----------
    index : frame number in the input (0-based)
    name : a short label (file name, ``file[k]``)
    image : 8-bit grey (rows, cols), None when unusable (then ``error`` says why)
    truth : ground truth records when the source is a usvs sequence
    timestamp : acquisition time, s (PLUS ``Timestamp``, DICOM frame time), None when unknown
    transforms : the frame's tracked transforms whose status is OK, name (``ProbeToTracker``,
        ``ImageToProbe``...) -> 4x4 in mm (PLUS recordings), else None
    """

    index: int
    name: str
    image: np.ndarray | None
    error: str | None = None
    truth: list | None = None
    timestamp: float | None = None
    transforms: dict | None = None

    @property
    def pose(self) -> np.ndarray | None:
        """``ProbeToTracker`` (4x4, mm) of a tracked frame, None when untracked or not OK."""
        return (self.transforms or {}).get("ProbeToTracker")


@dataclass
class Source:
    """An opened input: its kind, frame iterator, optional frame count and pixel size (mm)."""

    kind: str
    frames: Iterator[SourceFrame]
    count: int | None
    pixel_size_mm: tuple[float, float] | None = None
    header: dict | None = None


def _natural_key(path: Path):
    return [int(tok) if tok.isdigit() else tok.lower() for tok in re.split(r"(\d+)", path.name)]


def _to_gray8(img: np.ndarray, where: str) -> np.ndarray:
    if img.ndim == 3 and img.shape[2] in (3, 4):
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    if img.ndim != 2:
        raise ValueError(f"{where}: not a 2-D image (shape {img.shape})")
    if img.dtype != np.uint8:
        raise ValueError(f"{where}: {img.dtype} pixels; usvs tracks 8-bit B-mode frames")
    return img


def _checked(frames: Iterator[SourceFrame]) -> Iterator[SourceFrame]:
    """All frames must share the first good frame's size."""
    shape = None
    for fr in frames:
        if fr.image is not None:
            if shape is None:
                shape = fr.image.shape
            elif fr.image.shape != shape:
                fr = SourceFrame(fr.index, fr.name, None,
                                 f"frame {fr.index} ({fr.name}): size {fr.image.shape[1]}x{fr.image.shape[0]}, "
                                 f"the sequence is {shape[1]}x{shape[0]}", fr.truth, fr.timestamp, fr.transforms)
        yield fr


def _folder_frames(files: list[Path], truth: list | None = None) -> Iterator[SourceFrame]:
    for i, path in enumerate(files):
        where = f"frame {i} ({path.name})"
        with captured() as said:
            img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        t = truth[i] if truth is not None else None
        if img is None:
            yield SourceFrame(i, path.name, None, f"{where}: unreadable or not an image{said.suffix()}", t)
            continue
        try:
            yield SourceFrame(i, path.name, _to_gray8(img, where), None, t)
        except ValueError as exc:
            yield SourceFrame(i, path.name, None, str(exc), t)


def _sequence(folder: Path) -> Source:
    header = read_sequence_header(folder)
    recs = list(iter_sequence_frames(folder))
    files = [folder / r["file"] for r in recs]
    truth = [r["truth"] for r in recs]
    sx, sy = header["parameters"]["probe"]["pixel_size_m"]
    return Source("usvs-sequence", _checked(_folder_frames(files, truth)), len(files), (sx * 1e3, sy * 1e3), header)


def _multipage_tiff(path: Path) -> Source:
    with captured() as said:
        count = cv2.imcount(str(path), cv2.IMREAD_UNCHANGED)
    if count < 1:
        raise ValueError(f"{path}: unreadable TIFF{said.suffix()}")

    def gen():  # one page at a time: the pages are decoded as they are used
        for i in range(count):
            with captured() as said:
                ok, page = cv2.imreadmulti(str(path), start=i, count=1, flags=cv2.IMREAD_UNCHANGED)
            if not ok or not page:
                yield SourceFrame(i, f"{path.name}[{i}]", None, f"frame {i} of {path.name}: unreadable{said.suffix()}")
                continue
            try:
                yield SourceFrame(i, f"{path.name}[{i}]", _to_gray8(page[0], f"frame {i} of {path.name}"))
            except ValueError as exc:
                yield SourceFrame(i, f"{path.name}[{i}]", None, str(exc))

    return Source("tiff", _checked(gen()), count)


def _video(path: Path) -> Source:
    with captured() as said:
        cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise ValueError(f"{path}: cannot open as a video{said.suffix()}")
    count = int(cap.get(cv2.CAP_PROP_FRAME_COUNT)) or None

    def gen():  # decoded one frame at a time
        i = 0
        try:
            while True:
                with captured() as said:
                    ok, img = cap.read()
                if not ok:
                    break
                yield SourceFrame(i, f"{path.name}#{i}", _to_gray8(img, f"frame {i} of {path.name}"))
                i += 1
        finally:
            cap.release()
        if count is not None and i < count:  # the header promised more: a truncated or damaged file
            yield SourceFrame(i, f"{path.name}#{i}", None, f"{path}: the header says {count} frames, only {i} could "
                              f"be decoded (truncated or damaged){said.suffix()}")

    return Source("video", _checked(gen()), count)


def _dicom(path: Path) -> Source:
    """A DICOM image or cine (:mod:`usvs.pipeline.io.dicom`: region pixel size, frame times, lazy)."""
    from usvs.pipeline.io.dicom import dicom_source

    return dicom_source(path)


def _plus_pixel_size(seq) -> tuple[float, float]:
    """mm per pixel: the columns of a constant ``ImageToProbe`` when the recording has one (PLUS
    files often keep ``ElementSpacing = 1 1 1`` and the scale in the calibration), else the
    element spacing."""
    for k in range(len(seq)):
        m = seq.transform("ImageToProbe", k)
        if m is not None:
            return float(np.linalg.norm(m[:3, 0])), float(np.linalg.norm(m[:3, 1]))
    return seq.spacing_mm


def _plus_frames(seq, scale: float | None) -> Iterator[SourceFrame]:
    """The OK frames of a PLUS recording with their timestamps and transforms; a frame whose image
    status is not OK is reported on stderr and left out."""
    names = seq.transform_names
    try:
        for k in range(len(seq)):
            label = f"{seq.path.name}[{k}]"
            if not seq.image_ok(k):
                warn(f"{seq.path}: frame {k}: image status "
                     f"{seq.fields(k).get('ImageStatus', seq.fields(k).get('Status'))}, not used")
                continue
            img = seq.image(k)
            if scale is not None:
                img = np.clip(img.astype(np.float32) * scale, 0, 255).astype(np.uint8)
            poses = {n: m for n in names if (m := seq.transform(n, k)) is not None}
            yield SourceFrame(k, label, img, None, None, seq.timestamp(k), poses)
    finally:
        seq.close()


def _plus(path: Path) -> Source:
    """A PLUS tracked recording, read lazily.  16-bit frames are mapped to 8 bits by one scale for
    the whole recording (the first OK frame's maximum to 255), so brightness stays comparable."""
    seq = read_plus_sequence(path)
    ok = [k for k in range(len(seq)) if seq.image_ok(k)]
    scale = None
    if seq.pixel_type != np.uint8 and ok:
        scale = 255.0 / max(float(seq.image(ok[0]).max()), 1.0)
    return Source("plus", _checked(_plus_frames(seq, scale)), len(ok), _plus_pixel_size(seq),
                  {"plus": {"file": str(path), "frames": len(seq), "transforms": seq.transform_names}})


def open_source(path: str | Path) -> Source:
    """Open a path as a frame source: a folder of frames or a usvs sequence, a PLUS recording, a
    multi-page TIFF, a video, a DICOM file or one image.

    Parameters
    ----------
    path : str or pathlib.Path

    Returns
    -------
    Source
        Frames read lazily, with their kind, count, pixel size (mm/px) and times (s) when known.

    Raises
    ------
    ValueError
        One line naming the file if it cannot be used.
    """
    p = Path(path)
    if not p.exists():
        raise ValueError(f"input {p}: no such file or folder")
    if p.is_dir():
        if (p / SEQUENCE_FILE).is_file():
            return _sequence(p)
        files = sorted((f for f in p.iterdir() if f.is_file() and f.suffix.lower() in IMAGE_EXTENSIONS), key=_natural_key)
        if not files:
            raise ValueError(f"input folder {p}: no PNG, JPEG, TIFF or BMP frames in it")
        return Source("folder", _checked(_folder_frames(files)), len(files))
    suffix = p.suffix.lower()
    if is_plus_sequence(p):
        return _plus(p)
    if suffix in (".tif", ".tiff"):
        return _multipage_tiff(p)
    if suffix in VIDEO_EXTENSIONS:
        return _video(p)
    with open(p, "rb") as fh:
        head = fh.read(132)
    if suffix == ".dcm" or head[128:132] == b"DICM":
        return _dicom(p)
    if suffix in IMAGE_EXTENSIONS:
        return Source("image", _checked(_folder_frames([p])), 1)
    raise ValueError(f"input {p}: not a folder of frames, a TIFF, a video (mp4/avi/mov/mkv), a DICOM file or a "
                     "PLUS recording (.mha/.mhd/.nrrd)")
