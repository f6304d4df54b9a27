"""Random access into one zlib or gzip stream without inflating it whole.

PLUS compresses all frames of a sequence as ONE deflate stream (``CompressedData = True`` in a
MetaImage, ``encoding: gzip`` in a NRRD), so frame ``k`` starts at byte ``k * frame_bytes`` of the
inflated stream and is only reached by inflating everything before it.  :class:`InflatedStream`
inflates forward in small pieces, keeps nothing it has passed, and stores a checkpoint (a copy of
the zlib state, about 40 kB) every ``checkpoint_every`` bytes; reading backwards restarts from the
nearest checkpoint before the wanted byte.  Memory is bounded by one read plus the checkpoints
(a 1000-frame 820x616 recording keeps about 1000/16 x 40 kB = 2.5 MB of them), and a sequential
pass costs one inflation of the stream.
"""
from __future__ import annotations

import bisect
import zlib
from typing import BinaryIO

__all__ = ["InflatedStream", "StreamEnded", "ZLIB", "GZIP"]

ZLIB = zlib.MAX_WBITS  # a zlib stream (RFC 1950), as PLUS's MetaImage writer makes it
GZIP = zlib.MAX_WBITS | 16  # a gzip member (RFC 1952), as NRRD's ``encoding: gzip`` is
INPUT_CHUNK = 1 << 16  # compressed bytes read from the file at a time
SKIP_CHUNK = 1 << 20  # inflated bytes produced (and dropped) at a time while seeking forward


class StreamEnded(ValueError):
    """The compressed stream ended (or its bytes ran out) before the wanted byte.

    Parameters
    ----------
    inflated : int
        Inflated bytes produced before the end (kept as ``inflated``).
    """

    def __init__(self, inflated: int):
        super().__init__(f"the compressed data ends after {inflated} inflated bytes")
        self.inflated = inflated


class InflatedStream:
    """Read byte ranges of the inflated content of ``size`` compressed bytes at ``offset`` in ``fh``.

    Parameters
    ----------
    fh : binary file
        Opened for reading (kept open by the caller).
    offset : int
        Where the compressed bytes start in the file (bytes).
    size : int or None
        How many there are; None: up to the end.
    wbits : int
        :data:`ZLIB` or :data:`GZIP`.
    checkpoint_every : int
        Inflated bytes between two checkpoints (the caller passes the frame size times a frame
        count, so that checkpoints fall on frame starts).
    """

    def __init__(self, fh: BinaryIO, offset: int, size: int | None, wbits: int, checkpoint_every: int):
        self._fh, self._offset, self._size, self._wbits = fh, offset, size, wbits
        self._every = max(1, int(checkpoint_every))
        self._marks: list[int] = []  # inflated positions of the checkpoints, ascending
        self._states: list[tuple] = []  # (zlib state copy, compressed bytes consumed, pending input)
        self._restart()

    def _restart(self):
        self._z = zlib.decompressobj(self._wbits)
        self._consumed = 0  # compressed bytes taken from the file
        self._pending = b""  # compressed bytes taken but not yet fed to zlib
        self._pos = 0  # inflated bytes produced so far

    def _checkpoint(self):
        if self._pos % self._every == 0 and (not self._marks or self._pos > self._marks[-1]):
            self._marks.append(self._pos)
            self._states.append((self._z.copy(), self._consumed, self._pending))

    def _jump(self, target: int):
        """Continue from the last checkpoint at or before ``target`` (or from the start)."""
        i = bisect.bisect_right(self._marks, target) - 1
        if i < 0:
            self._restart()
            return
        z, consumed, pending = self._states[i]
        self._z, self._consumed, self._pending, self._pos = z.copy(), consumed, pending, self._marks[i]

    def _more_input(self) -> bytes:
        want = INPUT_CHUNK if self._size is None else min(INPUT_CHUNK, self._size - self._consumed)
        if want <= 0:
            return b""
        self._fh.seek(self._offset + self._consumed)
        data = self._fh.read(want)
        self._consumed += len(data)
        return data

    def _inflate(self, n: int) -> bytes:
        """Up to ``n`` (> 0) more inflated bytes; raises :class:`StreamEnded` at the end."""
        while True:
            if not self._pending:
                if self._z.eof:
                    raise StreamEnded(self._pos)
                self._pending = self._more_input()
                if not self._pending:
                    raise StreamEnded(self._pos)
            out = self._z.decompress(self._pending, n)
            self._pending = self._z.unconsumed_tail
            if self._z.eof:
                self._pending = b""
            if out:
                self._pos += len(out)
                return out

    def _advance(self, target: int, keep: bool) -> bytes:
        """Inflate up to position ``target``; the bytes when ``keep``."""
        parts = []
        while self._pos < target:
            self._checkpoint()
            boundary = (self._pos // self._every + 1) * self._every
            step = min(target, boundary) - self._pos
            out = self._inflate(step if keep else min(step, SKIP_CHUNK))
            if keep:
                parts.append(out)
        self._checkpoint()
        return b"".join(parts)

    def read(self, start: int, length: int) -> bytes:
        """The inflated bytes ``[start, start + length)``.

        Parameters
        ----------
        start, length : int
            (bytes of the inflated stream).

        Returns
        -------
        bytes

        Raises
        ------
        StreamEnded
            If the stream stops short (a ValueError).
        zlib.error
            If the compressed bytes are corrupt.
        """
        i = bisect.bisect_right(self._marks, start) - 1
        if start < self._pos or (i >= 0 and self._marks[i] > self._pos):
            self._jump(start)
        self._advance(start, keep=False)
        return self._advance(start + length, keep=True)
