"""Scenarios as data: TOML files giving the probe, the scene, the start pose and the motion.

Built-in scenarios live in ``render/scenes/*.toml`` (``strings``, ``instrument``); any other path
to a TOML file of the same form works.  A malformed file raises ``ValueError`` with one line
naming the file and the field.
"""
from __future__ import annotations

import tomllib
from dataclasses import dataclass, fields
from pathlib import Path

import pinocchio as pin

from usvs.render.geometry import Line, pose_from_rxyz_deg, rotation_from_zxy_deg
from usvs.render.motion import Motion
from usvs.render.probe import Probe
from usvs.render.scene import Instrument, Medium, Region, Scene, instrument_scene, string_phantom

__all__ = ["Scenario", "load_scenario", "builtin_scenarios", "take_fields", "SCENE_DIR", "load_toml_scenario",
           "resolve_scenario_path"]

SCENE_DIR = Path(__file__).parent / "scenes"
_SCANNER_FOR_MEDIUM = {"water": dict(tgc_db_cm_mhz=0.0, noise_db=-15.0, gain_db=-20.0),
                       "tissue": dict(tgc_db_cm_mhz=0.5, noise_db=-90.0, gain_db=0.0)}
_MEDIA = {"water": dict(background_db=None, attenuation_db_cm_mhz=0.0022),
          "tissue": dict(background_db=0.0, attenuation_db_cm_mhz=0.5)}


@dataclass(frozen=True)
class Scenario:
    """A ready-to-render set-up: probe, scene, probe start pose ``wMs`` and motion."""

    name: str
    probe: Probe
    scene: Scene
    start: pin.SE3
    motion: Motion
    source: str


def builtin_scenarios() -> list[str]:
    return sorted(p.stem for p in SCENE_DIR.glob("*.toml"))


def resolve_scenario_path(name_or_path: str, directory: Path, what: str) -> Path:
    """A TOML file given by path, or the built-in ``directory/NAME.toml``; ValueError naming it if neither."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.is_file():
            raise ValueError(f"{what} file {p}: not found")
        return p
    cand = directory / f"{name_or_path}.toml"
    if not cand.is_file():
        known = ", ".join(sorted(f.stem for f in directory.glob("*.toml")))
        raise ValueError(f"{what} {name_or_path!r}: not a file and not one of {known}")
    return cand


def load_toml_scenario(name_or_path: str, directory: Path, what: str, build):
    """The one scenario loader (render scenes and servo scenarios): ``build(cfg, path)`` on a
    built-in scenario (``directory/NAME.toml``) or a TOML file.

    Every error is one ValueError naming the file and, from ``build``, the field: an unreadable or
    invalid file, an unknown, missing or badly typed field.
    """
    path = resolve_scenario_path(name_or_path, directory, what)
    try:
        cfg = tomllib.loads(path.read_text())
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{what} file {path}: cannot read ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{what} file {path}: not valid TOML ({exc})") from None
    try:
        return build(cfg, path)
    except ValueError as exc:
        raise ValueError(f"{what} file {path}: {exc}") from None
    except KeyError as exc:
        raise ValueError(f"{what} file {path}: missing field {exc}") from None
    except TypeError as exc:  # wrong value type deep in a constructor
        raise ValueError(f"{what} file {path}: bad value ({exc})") from None


def take_fields(table: dict, allowed: set[str], where: str) -> dict:
    """``table`` if all its keys are in ``allowed``, else ValueError naming ``where`` and the keys."""
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ValueError(f"{where}: unknown field(s) {', '.join(unknown)}")
    return dict(table)


def load_scenario(name_or_path: str, medium: str | None = None, seed: int | None = None,
                  motion: str | None = None, geometry: str | None = None) -> Scenario:
    """Load a render scene: a built-in one by name (``strings``, ``instrument``) or a TOML file.

    Parameters
    ----------
    name_or_path : str
        A built-in name or the path of a TOML file (README: scenario TOML fields).
    medium : str, optional
        ``water`` or ``tissue`` instead of the file's (with the operator's settings for it).
    seed : int, optional
        The scatterer field's and the noise's seed instead of the file's.
    motion : str, optional
        ``static``, ``path`` or ``periodic`` instead of the file's.
    geometry : str, optional
        ``linear`` or ``convex`` probe instead of the file's.

    Returns
    -------
    Scenario
        ``probe``, ``scene``, ``start`` (the pose ``^0T_s``) and ``motion``.

    Raises
    ------
    ValueError
        One line naming the file and the field that is wrong.

    Example
    -------
    >>> import usvs
    >>> setup = usvs.load_scene("strings", medium="tissue")
    >>> setup.probe.width_px, setup.probe.height_px, [r.name for r in setup.scene.reflectors]
    (720, 576, ['string1', 'string2'])
    """
    return load_toml_scenario(name_or_path, SCENE_DIR, "scenario",
                              lambda cfg, path: _build(cfg, path, medium, seed, motion, geometry))


def _build(cfg, path, medium_override, seed, motion_kind, geometry) -> Scenario:
    take_fields(cfg, {"probe", "medium", "strings", "instrument", "pose", "motion"}, "top level")
    probe_cfg = take_fields(cfg.get("probe", {}), {f.name for f in fields(Probe)}, "probe")
    if geometry is not None:
        probe_cfg["geometry"] = geometry
    if medium_override is not None:  # the operator's settings follow the medium
        probe_cfg.update(_SCANNER_FOR_MEDIUM[medium_override] if medium_override in _SCANNER_FOR_MEDIUM else {})
    for key in ("pixel_size_m", "center_px"):
        if key in probe_cfg:
            probe_cfg[key] = tuple(probe_cfg[key])
    probe = Probe(**probe_cfg)

    med_cfg = take_fields(cfg.get("medium", {}), {"kind", "regions", "seed", "scatterers_per_cell",
                                             "background_db", "attenuation_db_cm_mhz"}, "medium")
    kind = medium_override or med_cfg.get("kind", "tissue")
    if kind not in _MEDIA:
        raise ValueError(f"medium.kind: must be water or tissue, got {kind!r}")
    regions = tuple(Region(**take_fields(r, {"name", "center_m", "semi_axes_m", "level_db"}, f"medium.regions[{i}]"))
                    for i, r in enumerate(med_cfg.get("regions", [])))
    base = dict(_MEDIA[kind])
    for key in ("background_db", "attenuation_db_cm_mhz"):
        if key in med_cfg and medium_override is None:
            base[key] = med_cfg[key]
    medium = Medium(kind, regions=regions if kind == "tissue" else (),
                    scatterers_per_cell=float(med_cfg.get("scatterers_per_cell", 1.0)),
                    seed=int(seed if seed is not None else med_cfg.get("seed", 0)), **base)

    if "strings" in cfg and "instrument" in cfg:
        raise ValueError("give either [strings] or [instrument], not both")
    if "strings" in cfg:
        s = take_fields(cfg["strings"], {"diameter_m", "echo_db", "tank_floor_z_m", "lines"}, "strings")
        lines = []
        for i, ln in enumerate(s.get("lines", [])):
            ln = take_fields(ln, {"name", "point_m", "direction"}, f"strings.lines[{i}]")
            lines.append(Line(ln.get("point_m", (0.0, 0.0, 0.0)), ln.get("direction", (0.0, 0.0, 1.0)),
                              ln.get("name", f"string{i + 1}")))
        scene = string_phantom(lines or None, medium, s.get("diameter_m", 3e-4), s.get("echo_db", 30.0),
                               s.get("tank_floor_z_m") if kind == "water" else None)
    elif "instrument" in cfg:
        i = take_fields(cfg["instrument"], {"trocar_m", "euler_zxy_deg", "depth_m", "half_opening_deg", "jaw_length_m",
                                      "jaw_diameter_m", "shaft_diameter_m", "echo_db"}, "instrument")
        wRi = rotation_from_zxy_deg(i.pop("euler_zxy_deg", (0.0, 180.0, 0.0)))
        inst = Instrument(tuple(i.pop("trocar_m", (0.0, -0.02, 0.05))), wRi, **i)
        scene = instrument_scene(inst, medium)
    else:
        raise ValueError("needs a [strings] or an [instrument] table")

    pose_cfg = take_fields(cfg.get("pose", {}), {"translation_m", "rxyz_deg"}, "pose")
    start = pose_from_rxyz_deg(pose_cfg.get("translation_m", (0.0, 0.0, 0.0)), pose_cfg.get("rxyz_deg", (0.0, 0.0, 0.0)))
    mot_cfg = dict(cfg.get("motion", {"kind": "static"}))
    if motion_kind is not None:
        mot_cfg["kind"] = motion_kind
    motion = Motion.from_config(mot_cfg, start)
    return Scenario(path.stem, probe, scene, start, motion, str(path))
