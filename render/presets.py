"""Scenarios as data: TOML files giving the probe, the scene, the start pose and the motion.

Built-in scenarios live in ``render/scenes/*.toml`` (``strings``, ``instrument``); any other path
to a TOML file of the same form works.  A malformed file raises ``ValueError`` with one line
naming the file, the field, its value and the allowed range (``usvs.render.scene_file``: the schema).
"""
from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

import pinocchio as pin
from pydantic import BaseModel

from usvs.render.geometry import Line, pose_from_rxyz_deg, rotation_from_zxy_deg
from usvs.render.motion import Motion
from usvs.render.probe import Probe
from usvs.render.scene import Instrument, Medium, Region, Scene, instrument_scene, string_phantom
from usvs.render.scene_file import MediumTable, SceneFile
from usvs.render.schema import read_regular_file, validate

__all__ = ["Scenario", "load_scenario", "SCENE_DIR", "load_toml_scenario",
           "resolve_scenario_path", "read_toml"]

SCENE_DIR = Path(__file__).parent / "scenes"
_SCANNER_FOR_MEDIUM = {"water": dict(tgc_db_cm_mhz=0.0, noise_db=-15.0, gain_db=-20.0),
                       "tissue": dict(tgc_db_cm_mhz=0.5, noise_db=-90.0, gain_db=0.0)}
_MEDIA = {"water": dict(background_db=None, attenuation_db_cm_mhz=0.0022),
          "tissue": dict(background_db=0.0, attenuation_db_cm_mhz=0.5)}


@dataclass(frozen=True)
class Scenario:
    """A ready-to-render set-up (what :func:`load_scenario` returns).

    Attributes
    ----------
    name : str
        The file's stem (``strings``, ``instrument``, ...).
    probe : Probe
    scene : Scene
        In the world frame F_0 (m).
    start : pinocchio.SE3
        The probe's start pose ``wMs`` = ``^0T_s`` (m).
    motion : Motion
    source : str
        The TOML file it was read from.
    """

    name: str
    probe: Probe
    scene: Scene
    start: pin.SE3
    motion: Motion
    source: str


def resolve_scenario_path(name_or_path: str, directory: Path, what: str) -> Path:
    """A TOML file given by path, or the built-in ``directory/NAME.toml``.

    Parameters
    ----------
    name_or_path : str
        A path (ends in ``.toml`` or exists) or a built-in name.
    directory : pathlib.Path
        Where the built-in ones are.
    what : str
        The file kind, for error lines.

    Returns
    -------
    pathlib.Path

    Raises
    ------
    ValueError
        Naming the file if it is not found, or the built-in names if the name is none of them.
    """
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists() or p.is_symlink():
        if not p.exists():
            raise ValueError(f"{what} file {p}: not found")
        return p
    cand = directory / f"{name_or_path}.toml"
    if not cand.is_file():
        known = ", ".join(sorted(f.stem for f in directory.glob("*.toml")))
        raise ValueError(f"{what} {name_or_path!r}: not a file and not one of {known}")
    return cand


def load_toml_scenario(name_or_path: str, directory: Path, what: str, build, model: type[BaseModel],
                       context: dict | None = None, edit=None):
    """The one scenario loader (render scenes and servo scenarios): ``build(table, path)`` on a
    built-in scenario (``directory/NAME.toml``) or a TOML file, validated as ``model``.

    Parameters
    ----------
    name_or_path : str
        A built-in name or a path (a regular file of at most ``schema.MAX_SCENARIO_BYTES``).
    directory : Path
        Where the built-in ones are.
    what : str
        The file kind, for error lines (``"render scene"``).
    build : callable
        ``build(table, path)``: ``table`` the validated ``model`` instance.
    model : type of pydantic.BaseModel
        The file's schema (any pydantic v2 model; ``usvs.render.schema.FileModel`` forbids
        unknown fields and coercion from strings).
    context : dict, optional
        Passed to the model's validators.
    edit : callable, optional
        ``edit(data)`` changes the parsed TOML before validation (command-line overrides).

    Returns
    -------
    object
        What ``build`` returns.

    Raises
    ------
    ValueError
        One line naming the file, the field, its value and the allowed range.
    """
    path = resolve_scenario_path(name_or_path, directory, what)
    data = read_toml(path, what)
    if not data:
        raise ValueError(f"{what} file {path}: empty (no tables or fields)")
    if edit is not None:
        edit(data)
    table = validate(model, data, f"{what} file {path}", context)
    try:
        return build(table, path)
    except ValueError as exc:
        raise ValueError(f"{what} file {path}: {exc}") from None


def read_toml(path: Path, what: str) -> dict:
    """The parsed TOML of a regular file under the size limit.

    Parameters
    ----------
    path : pathlib.Path
    what : str
        The file kind, for error lines.

    Returns
    -------
    dict

    Raises
    ------
    ValueError
        One line if the file is missing, not regular, too large, not UTF-8 or not valid TOML.
    """
    text = read_regular_file(path, what)
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{what} file {path}: not valid TOML ({exc})") from None


def load_scenario(name_or_path: str, medium: str | None = None, seed: int | None = None,
                  motion: str | None = None, geometry: str | None = None,
                  max_frame_pixels: int | None = None) -> Scenario:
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
    max_frame_pixels : int, optional
        The frame-size limit instead of ``scene_file.MAX_FRAME_PIXELS``.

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
    def overrides(data: dict):
        probe_cfg = data.setdefault("probe", {}) if isinstance(data.get("probe", {}), dict) else {}
        if geometry is not None:
            probe_cfg["geometry"] = geometry
        if medium in _SCANNER_FOR_MEDIUM:  # the operator's settings follow the medium
            probe_cfg.update(_SCANNER_FOR_MEDIUM[medium])
            if isinstance(data.get("medium", {}), dict):
                data.setdefault("medium", {})["kind"] = medium
        if seed is not None and isinstance(data.get("medium", {}), dict):
            data.setdefault("medium", {})["seed"] = seed
        if motion is not None and isinstance(data.get("motion", {}), dict):
            data.setdefault("motion", {})["kind"] = motion

    return load_toml_scenario(name_or_path, SCENE_DIR, "render scene",
                              lambda table, path: _build(table, path, medium is not None), SceneFile,
                              context=None if max_frame_pixels is None else {"max_frame_pixels": max_frame_pixels},
                              edit=overrides)


def _medium(table: MediumTable, overridden: bool) -> Medium:
    """The medium of the scene: the file's levels, or the medium's own when ``--medium`` overrides."""
    given = table.model_dump(exclude_unset=True)
    base = dict(_MEDIA[table.kind])
    for key in ("background_db", "attenuation_db_cm_mhz"):
        if key in given and not overridden:
            base[key] = given[key]
    regions = tuple(Region(tuple(r.center_m), tuple(r.semi_axes_m), r.level_db, r.name) for r in table.regions)
    return Medium(table.kind, regions=regions if table.kind == "tissue" else (),
                  scatterers_per_cell=table.scatterers_per_cell, seed=table.seed, **base)


def _scene(table: SceneFile, medium: Medium) -> Scene:
    if table.strings is not None:
        s = table.strings
        lines = [Line(ln.point_m, ln.direction, ln.name or f"string{i + 1}") for i, ln in enumerate(s.lines)]
        return string_phantom(lines or None, medium, s.diameter_m, s.echo_db,
                              s.tank_floor_z_m if medium.name == "water" else None)
    i = table.instrument.model_dump()
    wRi = rotation_from_zxy_deg(i.pop("euler_zxy_deg"))
    return instrument_scene(Instrument(tuple(i.pop("trocar_m")), wRi, **i), medium)


def _build(table: SceneFile, path: Path, medium_overridden: bool) -> Scenario:
    probe = Probe(**table.probe.model_dump(exclude_unset=True))
    medium = _medium(table.medium, medium_overridden)
    start = pose_from_rxyz_deg(table.pose.translation_m or (0.0, 0.0, 0.0), table.pose.rxyz_deg)
    m = table.motion.model_dump(exclude={"waypoints"})
    waypoints = tuple(pose_from_rxyz_deg(w.translation_m if w.translation_m is not None else start.translation,
                                         w.rxyz_deg) for w in table.motion.waypoints)
    motion = Motion(start=start, waypoints=waypoints, **m)
    return Scenario(path.stem, probe, _scene(table, medium), start, motion, str(path))
