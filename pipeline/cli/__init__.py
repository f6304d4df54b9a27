"""The ``usvs`` command line.

Every command prints a short human summary (or, with ``--json``, exactly one JSON object on
stdout), shows a progress bar on stderr for long runs, and turns bad input into one line
``usvs: error: ...`` with exit status 2, keeping whatever was already written.  Each command is a
module of this package with ``add_parser(subparsers)`` and ``run(args) -> int``.
"""
from __future__ import annotations

import argparse
import sys

import usvs
from usvs.pipeline.cli import analyse, bench, calibrate, demo, render, scenes, serve, servo, track, view
from usvs.pipeline.cli.view import image_panel_shows_content

__all__ = ["main", "build_parser", "image_panel_shows_content", "COMMANDS"]

#: the commands, in the order ``usvs --help`` lists them
COMMANDS = {"demo": demo, "render": render, "servo": servo, "analyse": analyse, "calibrate": calibrate,
            "track": track, "view": view, "scenes": scenes, "bench": bench, "serve": serve}
EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130  # 128 + SIGINT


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
        return COMMANDS[args.command].run(args)
    except (ValueError, OSError) as exc:
        print(f"usvs: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("usvs: interrupted; everything written so far is kept", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
