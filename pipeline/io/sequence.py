"""Rendered sequences on disk: ``frame_NNNNNN.png`` files plus one ``sequence.jsonl``.

``sequence.jsonl`` line 1 is a header ``{"type": "header", "format": "usvs-sequence", "version": 1,
"parameters": {...}}`` (everything needed to re-render); each following line is one frame
``{"type": "frame", "index": i, "file": "frame_000000.png", "pose_wMs": 4x4, "truth": [...]}``.
Lines are written and flushed as frames are produced, so memory stays constant over any length and
an interrupted run keeps every frame written before it stopped.
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

__all__ = ["SequenceWriter", "read_sequence_header", "iter_sequence_frames", "SEQUENCE_FILE"]

SEQUENCE_FILE = "sequence.jsonl"


class SequenceWriter:
    """Write frames of a sequence to ``out_dir`` (created if needed; existing frames are replaced)."""

    def __init__(self, out_dir: str | Path, parameters: dict):
        self.out_dir = Path(out_dir)
        try:
            self.out_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ValueError(f"output folder {self.out_dir}: cannot create ({exc.strerror})") from None
        self._fh = open(self.out_dir / SEQUENCE_FILE, "w", encoding="utf-8")
        self._write({"type": "header", "format": "usvs-sequence", "version": 1, "parameters": parameters})
        self.count = 0

    def _write(self, obj: dict):
        self._fh.write(json.dumps(obj, separators=(",", ":")) + "\n")
        self._fh.flush()

    def add(self, frame) -> Path:
        name = f"frame_{frame.index:06d}.png"
        path = self.out_dir / name
        if not cv2.imwrite(str(path), frame.image):
            raise ValueError(f"frame {frame.index}: cannot write {path}")
        self._write({"type": "frame", "index": frame.index, "file": name,
                     "pose_wMs": np.round(frame.wMs.homogeneous, 12).tolist(),
                     "truth": [t.to_dict() for t in frame.truth]})
        self.count += 1
        return path

    def close(self):
        if not self._fh.closed:
            self._fh.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def read_sequence_header(folder: str | Path) -> dict:
    """The header of a sequence written by :class:`SequenceWriter`."""
    path = Path(folder) / SEQUENCE_FILE
    try:
        with open(path, encoding="utf-8") as fh:
            header = json.loads(fh.readline())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a usvs sequence ({exc})") from None
    if header.get("format") != "usvs-sequence":
        raise ValueError(f"{path}: not a usvs sequence (no usvs-sequence header)")
    return header


def iter_sequence_frames(folder: str | Path):
    """Yield the frame records of a sequence, one at a time (constant memory)."""
    path = Path(folder) / SEQUENCE_FILE
    read_sequence_header(folder)
    with open(path, encoding="utf-8") as fh:
        next(fh)
        for lineno, line in enumerate(fh, start=2):
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                raise ValueError(f"{path}:{lineno}: corrupt frame record") from None
            if rec.get("type") == "frame":
                yield rec
