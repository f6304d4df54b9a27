"""``usvs scenes``: the built-in scenario files (render scenes, probe and instrument servo tasks)."""
from __future__ import annotations

from usvs.pipeline.cli.common import add_output_options
from usvs.pipeline.io.jsonout import json_text

__all__ = ["add_parser", "run"]


def add_parser(subparsers):
    p = subparsers.add_parser("scenes", help="list the built-in scenarios (render scenes, probe and instrument servo "
                                             "tasks)",
                              description="List the built-in scenario files shipped with usvs.")
    add_output_options(p, progress=False)


def run(args) -> int:
    from usvs.render.presets import SCENE_DIR

    from usvs.pipeline.servo.instrument import INSTRUMENT_SCENARIO_DIR
    from usvs.pipeline.servo.probe import SCENARIO_DIR

    groups = {"render": SCENE_DIR, "servo probe": SCENARIO_DIR, "servo instrument": INSTRUMENT_SCENARIO_DIR}
    # each file's first line (a comment) describes it
    listing = {kind: {path.stem: path.read_text().splitlines()[0].lstrip("# ")
                      for path in sorted(folder.glob("*.toml"))} for kind, folder in groups.items()}
    if args.json:
        print(json_text({kind: {"folder": str(groups[kind]), "scenarios": sorted(v)} for kind, v in listing.items()}))
        return 0
    for kind, items in listing.items():
        print(f"{kind} ({groups[kind]}):")
        for name, first in items.items():
            print(f"  {name:20s} {first}")
    return 0
