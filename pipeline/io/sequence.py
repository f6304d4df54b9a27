"""Rendered sequences on disk: ``frame_NNNNNN.png`` files plus one ``sequence.jsonl``.

``sequence.jsonl`` line 1 is a header ``{"type": "header", "format": "usvs-sequence", "version": 1,
"parameters": {...}}`` (everything needed to re-render); each following line is one frame
``{"type": "frame", "index": i, "file": "frame_000000.png", "pose_wMs": 4x4, "truth": [...]}``.
Lines are written and flushed as frames are produced, so memory stays constant over any length and
an interrupted run keeps every frame written before it stopped.
"""
from __future__ import annotations

import json
import os
import re
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
from pydantic import ConfigDict, Field

from usvs.render.schema import FileModel, integer, number, validate, vector

__all__ = ["SequenceWriter", "read_sequence_header", "iter_sequence_frames", "SEQUENCE_FILE", "SequenceHeader",
           "FrameRecord", "TruthRecord"]

SEQUENCE_FILE = "sequence.jsonl"
#: present in a sequence folder while it is being written
LOCK_FILE = ".usvs-writing"
#: the longest line of a sequence file read (a frame record is ~1 kB; the header ~3 kB)
MAX_LINE_BYTES = 1 << 20
_FRAME_NAME = r"^[A-Za-z0-9_.-]+\.(png|PNG)$"


class SequenceProbe(FileModel):
    """The header's ``parameters.probe``: what a reader needs (the rest is kept, not checked)."""

    model_config = ConfigDict(extra="allow", frozen=True)
    pixel_size_m: vector(2, 1e-6, 1e-2)
    width_px: int = integer(8, 1 << 16)
    height_px: int = integer(8, 1 << 16)


class SequenceParameters(FileModel):
    """The header's ``parameters``: everything needed to re-render (only ``probe`` is checked)."""

    model_config = ConfigDict(extra="allow", frozen=True)
    probe: SequenceProbe


class SequenceHeader(FileModel):
    """Line 1 of ``sequence.jsonl``."""

    type: Literal["header"]
    format: Literal["usvs-sequence"]
    version: Literal[1]
    parameters: SequenceParameters


class TruthRecord(FileModel):
    """One reflector's ground truth in a frame record (``usvs.render.TruthPoint.to_dict``)."""

    name: str
    kind: str
    visible: bool = Field(strict=True)
    reason: str | None
    x_px: float | None = number(-1e6, 1e6)
    y_px: float | None = number(-1e6, 1e6)
    x_m: float | None = number(-1e3, 1e3)
    y_m: float | None = number(-1e3, 1e3)
    echo_x_px: float | None = number(-1e6, 1e6)
    echo_y_px: float | None = number(-1e6, 1e6)


class FrameRecord(FileModel):
    """A frame line of ``sequence.jsonl``: its index, its PNG (a file name in the folder), ``^0T_s``, truth."""

    type: Literal["frame"]
    index: int = integer(0, 1 << 40)
    file: str = Field(pattern=_FRAME_NAME, description="a PNG file name in the sequence folder, no path")
    pose_wMs: list[vector(4, -1e6, 1e6)] = Field(min_length=4, max_length=4)
    truth: list[TruthRecord]


class SequenceWriter:
    """Write frames of a sequence to ``out_dir``, a new or empty folder.

    A folder that already holds files is refused unless ``overwrite``: then the old sequence's
    files (``frame_NNNNNN.png``, ``sequence.jsonl``) are removed first (symlinks unlinked, never
    followed), so no old frame stays beside the new ones.  While writing, the folder holds the
    lock file ``.usvs-writing`` (created exclusively: a second writer is refused); every file is
    created new (``O_EXCL | O_NOFOLLOW``), so nothing is written through a symlink out of the folder.

    Parameters
    ----------
    out_dir : str or pathlib.Path
        Created if absent.
    parameters : dict
        The header's ``parameters`` (``Renderer.parameters()``).
    overwrite : bool, optional
        Replace an old sequence in the folder.

    Raises
    ------
    ValueError
        The folder cannot be created or written, another writer holds it, or it holds files
        (without ``overwrite``).
    """

    def __init__(self, out_dir: str | Path, parameters: dict, overwrite: bool = False):
        self.out_dir = Path(out_dir)
        try:
            self.out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ValueError(f"output folder {self.out_dir}: cannot create ({exc.strerror})") from None
        self._lock = self.out_dir / LOCK_FILE
        try:
            os.close(os.open(self._lock, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o644))
        except FileExistsError:
            raise ValueError(f"output folder {self.out_dir}: another usvs is writing into it (or a killed run "
                             f"left {LOCK_FILE}: remove it)") from None
        except OSError as exc:
            raise ValueError(f"output folder {self.out_dir}: cannot write ({exc.strerror})") from None
        try:
            self._clear(overwrite)
            self._fh = os.fdopen(_create_new(self.out_dir / SEQUENCE_FILE), "w", encoding="utf-8")
        except BaseException:
            self._lock.unlink(missing_ok=True)
            raise
        self._write({"type": "header", "format": "usvs-sequence", "version": 1, "parameters": parameters})
        self.count = 0

    def _clear(self, overwrite: bool):
        """Refuse a folder with files in it, or (``overwrite``) remove the old sequence's files."""
        others = [e for e in os.scandir(self.out_dir) if e.name != LOCK_FILE]
        if others and not overwrite:
            raise ValueError(f"output folder {self.out_dir}: not empty ({len(others)} entries); give --overwrite "
                             "to replace the sequence in it, or choose a new folder")
        for entry in others:
            if entry.name == SEQUENCE_FILE or re.fullmatch(r"frame_\d+\.png", entry.name):
                if entry.is_dir(follow_symlinks=False):
                    raise ValueError(f"output folder {self.out_dir}: {entry.name} is a folder")
                os.unlink(entry.path)

    def _write(self, obj: dict):
        self._fh.write(json.dumps(obj, separators=(",", ":")) + "\n")
        self._fh.flush()

    def add(self, frame) -> Path:
        """Write one frame's PNG and its line (pose ``^0T_s``, truth).

        Parameters
        ----------
        frame : usvs.render.Frame

        Returns
        -------
        pathlib.Path
            The PNG.

        Raises
        ------
        ValueError
            The PNG cannot be encoded or written, or a file appeared at its path.
        """
        name = f"frame_{frame.index:06d}.png"
        path = self.out_dir / name
        ok, png = cv2.imencode(".png", frame.image)
        if not ok:
            raise ValueError(f"frame {frame.index}: cannot encode {path}")
        try:
            with os.fdopen(_create_new(path), "wb") as fh:
                fh.write(png.tobytes())
        except OSError as exc:
            raise ValueError(f"frame {frame.index}: cannot write {path} ({exc.strerror})") from None
        self._write({"type": "frame", "index": frame.index, "file": name,
                     "pose_wMs": np.round(frame.wMs.homogeneous, 12).tolist(),
                     "truth": [t.to_dict() for t in frame.truth]})
        self.count += 1
        return path

    def close(self):
        """Close ``sequence.jsonl`` (every line already flushed) and release the folder's lock."""
        if not self._fh.closed:
            self._fh.close()
            self._lock.unlink(missing_ok=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _create_new(path: Path) -> int:
    """A new file's descriptor; FileExistsError (a symlink or a file put there meanwhile) is refused."""
    try:
        return os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o644)
    except FileExistsError:
        raise ValueError(f"{path}: appeared while writing (a file or symlink put there); not followed") from None


def _json_line(line: str, where: str):
    if len(line) > MAX_LINE_BYTES:
        raise ValueError(f"{where}: a line of more than {MAX_LINE_BYTES} bytes")
    try:
        return json.loads(line)
    except (json.JSONDecodeError, RecursionError) as exc:
        raise ValueError(f"{where}: not JSON ({exc})") from None


def read_sequence_header(folder: str | Path) -> dict:
    """The header of a sequence written by :class:`SequenceWriter`, checked (:class:`SequenceHeader`).

    Parameters
    ----------
    folder : str or pathlib.Path

    Returns
    -------
    dict

    Raises
    ------
    ValueError
        Naming the file: unreadable, not JSON, or not a usvs sequence header.
    """
    path = Path(folder) / SEQUENCE_FILE
    try:
        with open(path, encoding="utf-8") as fh:
            line = fh.readline(MAX_LINE_BYTES + 1)
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: not a usvs sequence ({exc})") from None
    header = _json_line(line, f"{path}:1")
    if not (isinstance(header, dict) and header.get("format") == "usvs-sequence"):
        raise ValueError(f"{path}: not a usvs sequence (line 1 is not a usvs-sequence header)")
    validate(SequenceHeader, header, f"{path}:1 (header)")
    return header


def iter_sequence_frames(folder: str | Path):
    """The frame records of a sequence, one at a time (constant memory).

    Parameters
    ----------
    folder : str or pathlib.Path

    Yields
    ------
    dict
        A frame record, checked as :class:`FrameRecord`.

    Raises
    ------
    ValueError
        One line naming the file and line: a bad header or frame line.
    """
    path = Path(folder) / SEQUENCE_FILE
    read_sequence_header(folder)
    with open(path, encoding="utf-8") as fh:
        fh.readline(MAX_LINE_BYTES + 1)
        for lineno, line in enumerate(iter(lambda: fh.readline(MAX_LINE_BYTES + 1), ""), start=2):
            if not line.strip():
                continue
            rec = _json_line(line, f"{path}:{lineno}")
            if isinstance(rec, dict) and rec.get("type") == "header":
                continue
            validate(FrameRecord, rec, f"{path}:{lineno} (frame record)")
            yield rec
