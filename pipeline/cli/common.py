"""What the commands share: the progress bar, argparse types and option groups, printing a result."""
from __future__ import annotations

import argparse
import sys

import numpy as np

from usvs.pipeline.io.jsonout import json_text

__all__ = ["progress", "whole_number_at_least", "positive_int", "nonnegative_int", "positive_float",
           "add_output_options", "print_result", "warn", "show_help"]


def progress(total: int, desc: str, enabled: bool, unit: str = "frame"):
    """A tqdm progress bar on stderr (cleared when done), or a silent one when not ``enabled``."""
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, unit=unit, disable=not enabled, file=sys.stderr, leave=False)


def whole_number_at_least(minimum: int):
    """An argparse type: a whole number >= ``minimum``."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
        if v < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {v}")
        return v
    return parse


positive_int = whole_number_at_least(1)
nonnegative_int = whole_number_at_least(0)


def positive_float(text: str) -> float:
    """An argparse type: a finite number > 0."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (v > 0 and np.isfinite(v)):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, got {text}")
    return v


def add_output_options(p: argparse.ArgumentParser, progress: bool = True):
    """``--json`` (and ``--no-progress`` for a command that shows a progress bar)."""
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the summary")
    if progress:
        p.add_argument("--no-progress", action="store_true", help="hide the progress bar")


def print_result(res: dict, as_json: bool, summary) -> int:
    """Print ``res`` as one JSON object (``as_json``) or as ``summary(res)``; returns exit status 0."""
    print(json_text(res) if as_json else summary(res))
    return 0


def warn(message: str):
    """One line ``usvs: warning: ...`` on stderr."""
    print(f"usvs: warning: {message}", file=sys.stderr)


def show_help(parser: argparse.ArgumentParser):
    """Print a command's help on stdout and exit 0 (a command group given without its subcommand)."""
    parser.print_help()
    parser.exit()
