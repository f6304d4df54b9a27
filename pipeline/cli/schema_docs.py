"""The file formats' documentation, generated from their schemas: ``docs/file-formats.md``.

Regenerate it after changing a schema (a test checks that it is current)::

    python -m usvs.pipeline.cli.schema_docs docs/file-formats.md

Each file kind is a pydantic model (:data:`FILE_SCHEMAS`); every field is listed with its type,
allowed range and default, table by table.
"""
from __future__ import annotations

import sys
from pathlib import Path

from pydantic import BaseModel

from usvs.pipeline.io.sequence import FrameRecord, SequenceHeader
from usvs.pipeline.servo.instrument_scenario import InstrumentScenarioFile
from usvs.pipeline.servo.probe_scenario import ProbeScenarioFile
from usvs.pipeline.sweep.spec import SweepSpec
from usvs.render.scene_file import MAX_CELLS_PER_FRAME, MAX_FRAME_PIXELS, MAX_GRID_SAMPLES, SceneFile
from usvs.render.schema import MAX_SCENARIO_BYTES, _unwrap, describe_field

__all__ = ["FILE_SCHEMAS", "schema_markdown", "main"]

#: (title, where such files are, model): the file kinds usvs reads, in the order documented
FILE_SCHEMAS = [
    ("Render scene", "`render/scenes/*.toml`, `usvs render --scene FILE`", SceneFile),
    ("Probe-servo scenario", "`pipeline/servo/scenarios/*.toml`, `usvs servo probe --scenario FILE`",
     ProbeScenarioFile),
    ("Instrument-servo scenario", "`pipeline/servo/scenarios/instrument/*.toml`, "
     "`usvs servo instrument --scenario FILE`", InstrumentScenarioFile),
    ("Sequence header", "line 1 of `sequence.jsonl` (`usvs render --out`)", SequenceHeader),
    ("Sequence frame record", "each further line of `sequence.jsonl`", FrameRecord),
    ("Sweep spec", "`pipeline/sweep/specs/*.toml`, `usvs sweep SPEC`", SweepSpec),
]

_INTRO = f"""# File formats

Generated from the schemas (`python -m usvs.pipeline.cli.schema_docs docs/file-formats.md`); do not edit.

Every field is checked when a file is read: its type (a string is never read as a number, `1.5` never
as a whole number, `"no"` never as true), that it is finite, and its range; an unknown field is an
error. The error is one line naming the file, the field, its value and the allowed range. A scenario
file is read only when it is a regular file of at most {MAX_SCENARIO_BYTES} bytes. A render scene is
also refused when one frame would cost too much: more than {MAX_FRAME_PIXELS} pixels (`usvs render
--max-frame-pixels` raises it), a beam grid of more than {MAX_GRID_SAMPLES:.0e} samples (a PSF far
smaller than the pixel) or more than {MAX_CELLS_PER_FRAME:.0e} scatterer cells (a thin slice in a
dense medium).
"""


def _doc(obj) -> str:
    return " ".join((obj.__doc__ or "").split()).replace("``", "`")


def _default(info) -> str:
    if info.is_required():
        return "required"
    value = info.get_default(call_default_factory=True)
    if isinstance(value, BaseModel):
        return "(table)"
    return "absent" if value is None else f"`{value!r}`".replace("'", '"')


def _rows(model: type[BaseModel], prefix: str = ""):
    for name, info in model.model_fields.items():
        inner = _unwrap(info.annotation)
        path = prefix + name
        if inner is not None:
            many = "list" in str(info.annotation)
            yield (f"`[[{path}]]`" if many else f"`[{path}]`", _doc(inner), "", "")
            yield from _rows(inner, path + ".")
            continue
        allowed = describe_field(model, (name,)) or str(info.annotation)
        yield f"`{path}`", info.description or "", allowed, _default(info)


def schema_markdown() -> str:
    """The whole ``docs/file-formats.md``."""
    parts = [_INTRO]
    for title, where, model in FILE_SCHEMAS:
        parts.append(f"\n## {title}\n\n{where}. {_doc(model)}\n\n| field | meaning | allowed | default |\n"
                     "|---|---|---|---|\n")
        parts.extend(f"| {' | '.join(cells)} |\n" for cells in _rows(model))
    return "".join(parts)


def main(argv: list[str] | None = None) -> int:
    """Write the documentation to the path given (default: stdout)."""
    argv = sys.argv[1:] if argv is None else argv
    text = schema_markdown()
    if argv:
        Path(argv[0]).write_text(text, encoding="utf-8")
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
