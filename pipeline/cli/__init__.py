"""The ``usvs`` command line.

Every command prints a short human summary (or, with ``--json``, exactly one JSON object on
stdout), shows a progress bar on stderr for long runs, and turns bad input into one line
``usvs: error: ...`` with exit status 2, keeping whatever was already written.  Each command is a
module of this package with ``add_parser(subparsers)`` and ``run(args) -> int``.
"""
from __future__ import annotations

import argparse
import signal
import sys
from contextlib import contextmanager

import usvs
from usvs.pipeline.cli import analyse, bench, calibrate, demo, render, scenes, serve, servo, sweep, track, view
from usvs.pipeline.cli.common import end_progress_line

__all__ = ["main", "build_parser", "COMMANDS"]

#: the commands, in the order ``usvs --help`` lists them
COMMANDS = {"demo": demo, "render": render, "servo": servo, "analyse": analyse, "calibrate": calibrate,
            "track": track, "view": view, "scenes": scenes, "bench": bench, "sweep": sweep, "serve": serve}
EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130  # 128 + SIGINT
EXIT_TERMINATED = 143  # 128 + SIGTERM
INTERRUPTED_MESSAGE = "usvs: interrupted; everything written so far is kept"


class Terminated(KeyboardInterrupt):
    """SIGTERM, handled as Ctrl-C: the same clean stop (files closed, the recording's footer written)."""


def _raise_terminated(signum, frame):
    raise Terminated()


@contextmanager
def _sigterm_as_interrupt():
    """While a command runs, SIGTERM raises :class:`Terminated` (in the main thread only)."""
    try:
        previous = signal.signal(signal.SIGTERM, _raise_terminated)
    except ValueError:  # not the main thread: leave the signal alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="usvs",
        description="usvs: visual servoing on 2-D ultrasound images. Render speckle B-mode sequences with "
                    "ground truth, record runs to Rerun, benchmark.",
    )
    parser.add_argument("--version", action="version", version=f"usvs {usvs.__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for command in COMMANDS.values():
        command.add_parser(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return EXIT_BAD_INPUT
    try:
        with _sigterm_as_interrupt():
            return _run_command(args)
    except (ValueError, OSError) as exc:
        end_progress_line()
        print(f"usvs: error: {_one_line(exc)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt as exc:
        end_progress_line()
        print(INTERRUPTED_MESSAGE, file=sys.stderr)
        return EXIT_TERMINATED if isinstance(exc, Terminated) else EXIT_INTERRUPTED


def _run_command(args) -> int:
    """The command of ``args``; a signal that arrived while a numba kernel returned (CPython then
    reports a SystemError whose cause is the KeyboardInterrupt) re-raised as that interrupt."""
    try:
        return COMMANDS[args.command].run(args)
    except SystemError as exc:
        if isinstance(exc.__cause__, KeyboardInterrupt):
            raise exc.__cause__ from None
        raise


def _one_line(exc: BaseException) -> str:
    """The error's text on one line (an OSError without a message: its type)."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text


if __name__ == "__main__":
    sys.exit(main())
