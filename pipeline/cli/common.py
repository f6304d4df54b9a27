"""What the commands share: the progress bar, argparse types and option groups, printing a result,
and the notice that numba is about to compile the kernels."""
from __future__ import annotations

import argparse
import importlib
import sys

import numpy as np

from usvs.pipeline.io.jsonout import json_text
from usvs.pipeline.io.notices import warn

__all__ = ["EXIT_FAILED", "progress", "end_progress_line", "connect_url", "whole_number_at_least", "positive_int", "nonnegative_int", "positive_float",
           "add_output_options", "add_recording_options", "print_result", "warn", "show_help", "KERNEL_MODULES", "COMPILING_MESSAGE",
           "kernels_cached", "announce_kernel_compilation", "warm_kernels"]


#: the exit status of a run that did its work and failed (a calibration not solved; its result is printed)
EXIT_FAILED = 1


#: whether a progress bar has drawn on stderr since the last :func:`end_progress_line`
_bar_drawn = [False]


def progress(total: int, desc: str, enabled: bool, unit: str = "frame"):
    """A tqdm progress bar on stderr (cleared when done), or a silent one when not ``enabled``."""
    from tqdm import tqdm

    _bar_drawn[0] = _bar_drawn[0] or enabled
    return tqdm(total=total, desc=desc, unit=unit, disable=not enabled, file=sys.stderr, leave=False)


def end_progress_line():
    """Before a final message on stderr: end the line a progress bar left (a terminal clears it;
    a file keeps its text), so that ``usvs: error: ...`` starts a line of its own."""
    if _bar_drawn[0] and not sys.stderr.isatty():
        sys.stderr.write("\n")
    _bar_drawn[0] = False


def connect_url(text: str) -> str:
    """An argparse type: a Rerun viewer's gRPC url (``rerun+http://HOST:PORT/proxy``)."""
    scheme, sep, rest = text.partition("://")
    if not sep or scheme not in ("rerun", "rerun+http", "rerun+https") or not rest.split("/")[0]:
        raise argparse.ArgumentTypeError(f"not a Rerun url (rerun+http://HOST:PORT/proxy): {text!r}")
    return text


def whole_number_at_least(minimum: int, maximum: int | None = None):
    """An argparse type: a whole number >= ``minimum`` (and <= ``maximum`` when given)."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
        if v < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {v}")
        if maximum is not None and v > maximum:
            raise argparse.ArgumentTypeError(f"must be <= {maximum}, got {v}")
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


def add_recording_options(p: argparse.ArgumentParser, what: str = "the run"):
    """The Rerun options of a command that records (Rerun's standard flags, ``rr.script_add_args``):
    ``--save FILE`` (alias ``--rrd FILE``, the same option), ``--spawn``, ``--connect [URL]``,
    ``--serve``.  The file's path is ``args.rrd``; :meth:`usvs.pipeline.io.recording.Recorder.from_args`
    opens what was asked."""
    from usvs.pipeline.io.live import DEFAULT_URL

    g = p.add_argument_group("Rerun recording and live viewing")
    g.add_argument("--save", "--rrd", dest="rrd", default=None, metavar="FILE",
                   help=f"write a Rerun recording of {what} to FILE (.rrd; --rrd is the same option)")
    g.add_argument("--spawn", action="store_true", help="watch the run live in a newly started Rerun viewer")
    g.add_argument("--connect", nargs="?", const=DEFAULT_URL, default=None, metavar="URL", type=connect_url,
                   help=f"stream the run live to a running Rerun viewer (default URL: {DEFAULT_URL})")
    g.add_argument("--serve", action="store_true",
                   help="serve the run live: its data on 127.0.0.1 (gRPC port 9876), the web viewer's static files on port "
                        "9090 (Rerun binds that one to every interface); keeps serving "
                        "after the run until Ctrl-C")


def print_result(res: dict, as_json: bool, summary) -> int:
    """Print ``res`` as one JSON object (``as_json``) or as ``summary(res)``; returns exit status 0."""
    print(json_text(res) if as_json else summary(res))
    return 0


def show_help(parser: argparse.ArgumentParser):
    """Print a command's help on stdout and exit 0 (a command group given without its subcommand)."""
    parser.print_help()
    parser.exit()


#: the modules of numba kernels (``cache=True``) that a part of usvs compiles on its first call, by
#: part; ``usvs.pipeline.vision.pairfit`` is left out: only a pair of merging points calls it, and
#: its kernels compile in seconds
KERNEL_MODULES = {
    "render": ("usvs.render.imaging", "usvs.render.echoes", "usvs.render.speckle", "usvs.render.slab",
               "usvs.render.geometry"),
    "vision": ("usvs.pipeline.vision.refine",),
}
COMPILING_MESSAGE = "usvs: compiling the kernels (first run only, up to a minute)..."


def kernels_cached(parts) -> bool:
    """True when numba's cache holds machine code for every kernel module of ``parts`` (keys of
    :data:`KERNEL_MODULES`), compiled from the current source by this numba."""
    return all(_module_cached(importlib.import_module(name)) for part in parts for name in KERNEL_MODULES[part])


def _module_cached(module) -> bool:
    """Whether at least one of ``module``'s cached kernels has an entry in numba's cache index.

    The index is where numba itself looks (the ``__pycache__`` folder beside the source, or the
    user-wide cache folder when that one is read-only, or ``NUMBA_CACHE_DIR``); an index written
    for another version of the source file or of numba counts as empty.  When numba's cache
    internals cannot be read, the module counts as cached: the notice is left out, the work goes on.
    """
    try:
        from numba.core.caching import FunctionCache
        from numba.core.dispatcher import Dispatcher

        caches = [obj._cache for obj in vars(module).values()
                  if isinstance(obj, Dispatcher) and obj.py_func.__module__ == module.__name__
                  and isinstance(obj._cache, FunctionCache)]
        return not caches or any(cache._cache_file._load_index() for cache in caches)
    except (ImportError, AttributeError, OSError):
        return True


def announce_kernel_compilation(parts, notify=None, warm=None) -> bool:
    """Before a long command starts its work: when the kernels of ``parts`` are not cached yet, say
    on stderr (or through ``notify(message)``) that they are compiled, and compile them then, by
    one small render and detection (``warm``: what does it, default :func:`warm_kernels`), so that
    no progress bar shows the compilation as its first tick.

    Returns whether the notice was given.  numba caches the kernels for the next runs.
    """
    if not parts or kernels_cached(parts):
        return False
    (notify or _print_to_stderr)(COMPILING_MESSAGE)
    (warm or warm_kernels)(parts)
    return True


def warm_kernels(parts) -> None:
    """Compile the kernels of ``parts`` by calling them once: render the built-in string scene's
    first frame (``render``) and detect its blobs, whole frame and in a window (``vision``)."""
    from usvs.render import Renderer, load_scenario

    setup = load_scenario("strings")
    frame = Renderer(setup.probe, setup.scene).render(setup.start, 0)
    if "vision" in parts:
        from usvs.pipeline.vision.detect import DetectorConfig, detect_blobs

        for config in (DetectorConfig(), DetectorConfig(metal_echoes=True)):
            detect_blobs(frame.image, config)
            detect_blobs(frame.image, config, regions=[(500, 430, 580, 650)])


def _print_to_stderr(message: str):
    print(message, file=sys.stderr, flush=True)
