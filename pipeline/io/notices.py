"""The one form of a warning: a line ``usvs: warning: ...`` on stderr (the run goes on)."""
from __future__ import annotations

import sys

__all__ = ["warn"]


def warn(message: str) -> None:
    """One line ``usvs: warning: MESSAGE`` on stderr.

    Parameters
    ----------
    message : str
        Names the file, field or frame and what is odd.
    """
    print(f"usvs: warning: {message}", file=sys.stderr)
