"""Instrument-guidance scenarios (Vitrani et al. 2007, section IV): TOML data to a frozen scenario.

A scenario holds the probe pose, the trocar ``T`` in the probe frame, the instrument (jaw half
opening ``phi``, tool length), the start configuration, the targets (an instrument configuration
whose image is the target, the start image rotated by 180 deg, or the start image moved and turned:
a clicked target), the law's settings (features ``s1``/``s2``, gain, period, gain adaptation,
fulcrum correction), the robot's base and the physiological motion.  Built-in: ``rotate180``,
``large-displacement``, ``fulcrum``, ``heartbeat`` (``scenarios/instrument/*.toml``).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import pinocchio as pin
from pydantic import Field, model_validator

from usvs.control import SafetyLimits
from usvs.control.instrument import InstrumentPose, crossings, features, rotation_zxy
from usvs.pipeline.servo.faults import NO_FAULTS, FaultsTable
from usvs.pipeline.servo.probe_scenario import MAX_STEPS, LoopTables, RobotTable, check_render_scene
from usvs.pipeline.servo.timing import INSTRUMENT_LIMITS, TimingTable
from usvs.render import load_scenario, pose_from_rxyz_deg
from usvs.render.presets import load_toml_scenario
from usvs.render.scene_file import Angles3, PeriodicMotionTable, Vec3
from usvs.render.schema import FileModel, flag, integer, number, vector

__all__ = ["InstrumentScenario", "load_instrument_scenario", "targets_from", "INSTRUMENT_SCENARIO_DIR",
           "InstrumentScenarioFile", "MAX_BAND_STEPS"]

#: the longest final band (steps): the summary keeps its steps' error figures (64 B each: 13 MB)
MAX_BAND_STEPS = 200_000

INSTRUMENT_SCENARIO_DIR = Path(__file__).parent / "scenarios" / "instrument"


@dataclass(frozen=True)
class InstrumentScenario:
    """An instrument-guidance task (lengths m, angles rad; ``F_P`` the probe frame, ``F_0`` the world).

    ``targets`` holds each target as the feature vectors ``{"s1": ..., "s2": ...}`` from its step;
    ``target_specs`` the tables as written, re-anchored on the first tracked image
    (:func:`targets_from`).  ``motion`` moves the probe, and the trocar fixed in its frame
    (``usvs.render.Motion`` fields).
    """

    name: str
    wMp: pin.SE3  # probe pose in F_0
    trocar_p: np.ndarray  # T in F_P (m)
    phi: float  # rad
    tool_length_m: float
    start_zxy: tuple  # rad
    start_depth_m: float
    targets: tuple  # ((from_step, s_d dict of feature sets -> 4-vector), ...)
    features: str
    gain: float
    period_s: float
    steps: int
    gain_adaptation: bool
    eps0_m: float
    eps_max_m: float
    fulcrum: str  # closed | open
    fulcrum_gain: float
    merge_below_m: float
    converge_m: float
    converge_rad: float
    robot_base: pin.SE3
    robot_q0: tuple

    alternate_every_steps: int = 0  # > 0: the targets take turns, each this many steps (back and forth)
    target_specs: tuple = ()  # the [[targets]] tables as written (image targets re-anchored on a tracked image)
    band_steps: int = 0  # the final band of the error is taken over these last steps (0: the last 10 %)
    render: str = "instrument"  # --source images: the render scenario (probe, medium; its world = F_P at start)
    source: str = "ideal"  # the scenario's feature source (--source overrides): ideal or images
    motion: dict = field(default_factory=dict)  # the probe's (and trocar's) physiological motion, render.Motion fields
    robot_integration_hz: float | None = None  # None: exact joint steps; a rate: Fig. 6's first-order integration
    render_seed: int | None = None  # --source images: seed of the scatterer field and noise (None: the render scenario's)
    faults: FaultsTable = NO_FAULTS  # [faults]: faults injected into the run (default: none)
    timing: TimingTable = TimingTable()  # [timing]: image rate, latency, command rate (default: lock step)
    safety: SafetyLimits = INSTRUMENT_LIMITS  # [safety]: the tool twist's limits (at the jaws' apex) and the watchdog

    def start_pose(self) -> InstrumentPose:
        """The instrument's start configuration in ``F_P`` (ZXY angles, depth)."""
        return InstrumentPose(self.trocar_p, rotation_zxy(*self.start_zxy), self.start_depth_m, self.phi)

    def render_scenario(self):
        """The render scenario of ``--source images`` (``render``, its seed replaced by ``render_seed``)."""
        return load_scenario(self.render, seed=self.render_seed)

    def target(self, k: int) -> dict:
        if self.alternate_every_steps > 0:
            return self.targets[(k // self.alternate_every_steps) % len(self.targets)][1]
        cur = self.targets[0][1]
        for start, t in self.targets:
            if k >= start:
                cur = t
        return cur


def _angles(v, where) -> tuple:
    a = np.radians(np.asarray(v, dtype=np.float64))
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{where}: expected three finite angles (deg), got {v}")
    return tuple(a)


def load_instrument_scenario(name_or_path: str, edit=None) -> InstrumentScenario:
    """An instrument-servo scenario: a built-in name (``rotate180``, ``large-displacement``,
    ``fulcrum``, ``heartbeat``) or a TOML file.

    Parameters
    ----------
    name_or_path : str
        A built-in name (``usvs scenes`` lists them) or the path of a TOML file of the same fields.
    edit : callable, optional
        ``edit(data)`` changes the parsed TOML tables before validation (a sweep's overrides).

    Returns
    -------
    InstrumentScenario

    Raises
    ------
    ValueError
        One line naming the file and the field that is wrong.

    Example
    -------
    >>> import usvs
    >>> sc = usvs.load_instrument_scenario("heartbeat")
    >>> sc.features, sc.source, sc.motion["kind"]
    ('s2', 'images', 'periodic')
    """
    return load_toml_scenario(name_or_path, INSTRUMENT_SCENARIO_DIR, "instrument scenario", _build,
                              InstrumentScenarioFile, edit=edit)


def targets_from(cfg_targets, start_pose: InstrumentPose, phi, M0=None) -> tuple:
    """Each target: ``from_step`` and one of: ``rotate180 = true`` (the start image rotated by 180
    deg about (Mbar, k_P): M1 and M2 swap); ``image_shift_mm = [dx, dy]`` and/or
    ``image_rotation_deg`` (the start image moved and turned about Mbar, delta kept: a clicked
    target); an instrument configuration ``zxy_deg``, ``depth_m`` whose image is the target.  As s1
    and s2 (m, rad).  ``M0``: the start image's crossings as measured (a tracked image: the echoes,
    not the model's crossings), which the image-relative targets refer to."""
    if M0 is None:
        M0, _ = crossings(start_pose)
    out = []
    for i, t in enumerate(cfg_targets):
        if t.get("rotate180"):
            M = M0[::-1]
        elif "image_shift_mm" in t or "image_rotation_deg" in t:
            shift = np.asarray(t.get("image_shift_mm", (0.0, 0.0)), dtype=np.float64) * 1e-3
            a = np.radians(float(t.get("image_rotation_deg", 0.0)))
            mid = 0.5 * (M0[0, :2] + M0[1, :2]) + shift
            rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
            half = rot @ (0.5 * (M0[1, :2] - M0[0, :2]))
            M = np.array([[*(mid - half), 0.0], [*(mid + half), 0.0]])
        else:
            pose = InstrumentPose(start_pose.T, rotation_zxy(*_angles(t["zxy_deg"], f"targets[{i}].zxy_deg")),
                                  float(t.get("depth_m", start_pose.d)), phi)
            M, _ = crossings(pose)
        out.append((int(t.get("from_step", 0)), {fs: features(M, fs) for fs in ("s1", "s2")}))
    if not out:
        raise ValueError("targets: at least one target is needed")
    return tuple(sorted(out, key=lambda x: x[0]))


class InstrumentRobotTable(RobotTable):
    """``[robot]``: the UR5's base in ``F_0``, its first IK guess and joint integration."""

    base_m: Vec3 = [0.0, 0.0, 0.0]
    q0_rad: vector(6, -2 * np.pi, 2 * np.pi) = [0.0, -1.57, 1.57, -1.57, -1.57, 0.0]


class ProbePoseTable(FileModel):
    """``[probe]``: ``^0T_P``, the image plane ``z_P = 0``."""

    translation_m: Vec3 = [0.45, 0.0, 0.1]
    rxyz_deg: Angles3 = [0.0, 0.0, 0.0]


class InstrumentPartTable(FileModel):
    """``[instrument]``: the trocar ``T`` in ``F_P``, the jaws' half opening ``phi``, the tool length."""

    trocar_m: vector(3, -1.0, 1.0) = [0.0, 0.0, 0.04]
    half_opening_deg: float = number(gt=0.0, lt=90.0, default=15.0)
    tool_length_m: float = number(gt=0.0, hi=2.0, default=0.2)


class InstrumentStartTable(FileModel):
    """``[start]``: the start configuration, ZXY angles ``(theta, alpha, beta)`` and depth ``d``."""

    zxy_deg: Angles3 = [0.0, 180.0, 0.0]
    depth_m: float = number(gt=0.0, hi=1.0, default=0.03)


class TargetTable(FileModel):
    """``[[targets]]``: from a step on, one of ``rotate180``, ``image_shift_mm`` / ``image_rotation_deg``
    (a clicked target), or ``zxy_deg`` + ``depth_m`` (a configuration's image)."""

    from_step: int = integer(0, MAX_STEPS, default=0)
    rotate180: bool = flag(default=False)
    zxy_deg: Angles3 | None = None
    depth_m: float | None = number(gt=0.0, hi=1.0, default=None)
    image_shift_mm: vector(2, -1e3, 1e3) | None = None
    image_rotation_deg: float | None = number(-720.0, 720.0, default=None)

    @model_validator(mode="after")
    def _one_kind(self):
        image = self.image_shift_mm is not None or self.image_rotation_deg is not None
        config = self.zxy_deg is not None or self.depth_m is not None
        if self.rotate180 + image + config != 1:
            raise ValueError("give one of rotate180 = true, image_shift_mm / image_rotation_deg, or zxy_deg "
                             "(+ depth_m)")
        return self


class InstrumentTaskTable(FileModel):
    """``[task]``: features, law (Vitrani et al. 2007, eq. 9), gain adaptation (eqs. 12-16), fulcrum
    correction (eqs. 17-19) and the convergence band."""

    features: Literal["s1", "s2"] = "s2"
    source: Literal["ideal", "images"] = "ideal"
    gain: float = number(gt=0.0, hi=100.0, doc="lambda (1/s)", default=1.0)
    period_s: float = number(gt=0.0, hi=10.0, default=0.01)
    steps: int = integer(1, MAX_STEPS, default=1000)
    gain_adaptation: bool = flag(default=True)
    eps0_mm: float = number(gt=0.0, hi=100.0, default=0.5)
    eps_delta_max_mm: float = number(gt=0.0, hi=100.0, default=1.5)
    fulcrum: Literal["closed", "open"] = "closed"
    fulcrum_gain: float = number(gt=0.0, hi=1000.0, default=1.0)
    merge_below_mm: float = number(gt=0.0, hi=100.0, default=1.0)
    converge_mm: float = number(gt=0.0, hi=1000.0, default=0.05)
    converge_rad: float = number(gt=0.0, hi=np.pi, default=0.005)
    alternate_every_steps: int = integer(0, MAX_STEPS, default=0)
    band_steps: int = integer(0, MAX_BAND_STEPS, default=0)


class InstrumentMotionTable(PeriodicMotionTable):
    """``[motion]``: the probe's (and the trocar's) physiological motion (``usvs.render.Motion``)."""

    kind: Literal["static", "periodic"] = "static"


class InstrumentScenarioFile(LoopTables):
    """An instrument-servo scenario file (``pipeline/servo/scenarios/instrument/*.toml``)."""

    render: str = Field("instrument", description="the render scene of --source images (an instrument scene)")
    probe: ProbePoseTable = ProbePoseTable()
    instrument: InstrumentPartTable = InstrumentPartTable()
    start: InstrumentStartTable = InstrumentStartTable()
    targets: list[TargetTable] = Field(min_length=1)
    task: InstrumentTaskTable = InstrumentTaskTable()
    robot: InstrumentRobotTable = InstrumentRobotTable()
    motion: InstrumentMotionTable = InstrumentMotionTable()


def _build(cfg: InstrumentScenarioFile, path: Path) -> InstrumentScenario:
    check_render_scene(cfg.render, "instrument")
    task, rob = cfg.task, cfg.robot
    phi = np.radians(cfg.instrument.half_opening_deg)
    trocar = np.asarray(cfg.instrument.trocar_m, dtype=np.float64)
    start_zxy = tuple(np.radians(cfg.start.zxy_deg))
    start_pose = InstrumentPose(trocar, rotation_zxy(*start_zxy), cfg.start.depth_m, phi)
    try:
        crossings(start_pose)  # the start must image both jaws
    except ValueError as exc:
        raise ValueError(f"start (zxy_deg {cfg.start.zxy_deg}, depth_m {cfg.start.depth_m}): {exc}") from None
    specs = tuple(t.model_dump(exclude_none=True, exclude_defaults=True) | {"from_step": t.from_step}
                  for t in cfg.targets)
    return InstrumentScenario(
        name=path.stem, wMp=pose_from_rxyz_deg(cfg.probe.translation_m, cfg.probe.rxyz_deg),
        trocar_p=trocar, phi=phi, tool_length_m=cfg.instrument.tool_length_m, start_zxy=start_zxy,
        start_depth_m=cfg.start.depth_m, targets=targets_from(specs, start_pose, phi), features=task.features,
        gain=task.gain, period_s=task.period_s, steps=task.steps, gain_adaptation=task.gain_adaptation,
        eps0_m=task.eps0_mm * 1e-3, eps_max_m=task.eps_delta_max_mm * 1e-3, fulcrum=task.fulcrum,
        fulcrum_gain=task.fulcrum_gain, merge_below_m=task.merge_below_mm * 1e-3,
        converge_m=task.converge_mm * 1e-3, converge_rad=task.converge_rad,
        robot_base=pose_from_rxyz_deg(rob.base_m, rob.base_rxyz_deg), robot_q0=tuple(rob.q0_rad),
        alternate_every_steps=task.alternate_every_steps, target_specs=specs, band_steps=task.band_steps,
        render=cfg.render, source=task.source, motion=cfg.motion.model_dump(exclude_unset=True),
        robot_integration_hz=rob.integration_hz, timing=cfg.timing, faults=cfg.faults,
        safety=cfg.safety.limits(INSTRUMENT_LIMITS))
