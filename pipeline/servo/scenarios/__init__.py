"""Built-in servo scenarios (TOML data files) and the one loader they share."""
from __future__ import annotations

import tomllib
from pathlib import Path

__all__ = ["load_scenario_file"]


def load_scenario_file(name_or_path: str, directory: Path, what: str, build):
    """``build(cfg, path)`` on a built-in scenario (``directory/NAME.toml``) or a TOML file; every
    error is one ValueError naming the file (and, from ``build``, the field)."""
    p = Path(name_or_path)
    if not (p.suffix == ".toml" or p.exists()):
        p = directory / f"{name_or_path}.toml"
        if not p.is_file():
            known = ", ".join(sorted(f.stem for f in directory.glob("*.toml")))
            raise ValueError(f"{what} {name_or_path!r}: not a file and not one of {known}")
    try:
        cfg = tomllib.loads(p.read_text())
    except OSError as exc:
        raise ValueError(f"{what} {p}: cannot read ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{what} {p}: not valid TOML ({exc})") from None
    try:
        return build(cfg, p)
    except (ValueError, TypeError, KeyError) as exc:
        raise ValueError(f"{what} {p}: {exc}") from None
