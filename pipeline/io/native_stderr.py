"""What C libraries (libpng, libtiff, ffmpeg inside OpenCV) print on the process's stderr, caught.

Their lines go straight to file descriptor 2, past Python; :func:`captured` sends that descriptor
to a temporary file while a read runs, so that a failed read reports their words inside its one
error line and a successful one stays quiet.
"""
from __future__ import annotations

import os
import sys
import tempfile
from contextlib import contextmanager

__all__ = ["captured", "Captured"]

#: characters of the libraries' text kept in an error line
MAX_CHARS = 200


class Captured:
    """The text caught by :func:`captured` (``text``: its lines joined by "; ", cut to :data:`MAX_CHARS`)."""

    def __init__(self):
        self.text = ""

    def suffix(self) -> str:
        """The end of an error line: `` (the library said: ...)`` when something was caught, else ``""``.

        Returns
        -------
        str
        """
        return f" (the library said: {self.text})" if self.text else ""


@contextmanager
def captured():
    """Redirect file descriptor 2 to a temporary file while the block runs (left alone when there is
    no real descriptor 2, as in an embedding host).

    Yields
    ------
    Captured
        Its ``text`` is set when the block ends.
    """
    cap = Captured()
    try:
        sys.stderr.flush()
        saved = os.dup(2)
    except (OSError, ValueError):  # no real descriptor 2 (an embedding host): leave it alone
        yield cap
        return
    with tempfile.TemporaryFile(mode="w+b") as tmp:
        os.dup2(tmp.fileno(), 2)
        try:
            yield cap
        finally:
            os.dup2(saved, 2)
            os.close(saved)
            tmp.seek(0)
            lines = tmp.read(4 * MAX_CHARS).decode("utf-8", "replace").split("\n")
            cap.text = "; ".join(" ".join(ln.split()) for ln in lines if ln.strip())[:MAX_CHARS]
