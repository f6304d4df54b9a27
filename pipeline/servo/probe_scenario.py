"""Probe-guidance scenarios (Krupa & Chaumette 2006, section 5): TOML data to a frozen scenario.

A scenario holds the start pose, the true calibration the world is rendered with and the assumed
one the controller uses (``^nT_s``, pixel size), the image targets, the law's gain and period, the
theta-u references, the RLS settings and where the robot stands.  Built-in: ``paper-1``,
``paper-2`` (``scenarios/*.toml``); any TOML file of the same fields.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin
from pydantic import Field

from usvs.control import SafetyLimits
from usvs.pipeline.servo.faults import NO_FAULTS, FaultsTable
from usvs.pipeline.servo.timing import PROBE_LIMITS, SafetyTable, TimingTable
from usvs.render import load_scenario, pose_from_rxyz_deg, rotation_from_rxyz_deg
from usvs.render.presets import load_toml_scenario
from usvs.render.scene_file import Angles3, Vec3
from usvs.render.schema import FileModel, integer, number, vector

__all__ = ["ProbeServoScenario", "load_probe_scenario", "SCENARIO_DIR", "ProbeScenarioFile", "RobotTable", "LoopTables",
           "MAX_STEPS", "check_render_scene"]

SCENARIO_DIR = Path(__file__).parent / "scenarios"
#: the longest run a scenario (or ``--steps``) may ask for: a bound on time, not memory (the records
#: are streamed to their sinks, the summary and plots keep bounded figures).  10 million steps are a
#: day of a 100 Hz loop, ~2 h of the exact-feature simulation at ~1,500 steps/s and months of the
#: rendered one: beyond that a value is a typo (``steps = 1e9``), not a run anyone waits for
MAX_STEPS = 10_000_000


@dataclass(frozen=True)
class ProbeServoScenario:
    """A probe-guidance task (poses ``^0T_s``, ``^nT_s`` in m and rad; pixels column, row).

    ``nMs_true`` / ``pixel_true_m`` render the world, ``nMs_assumed`` / ``pixel_assumed_m`` are what
    the controller uses; ``references`` are ``(from_step, ^0R_s*)`` of the theta-u task.
    """

    name: str
    render: str
    start: pin.SE3  # true ^0T_s at k = 0
    nMs_true: pin.SE3
    nMs_assumed: pin.SE3
    pixel_true_m: tuple[float, float]
    pixel_assumed_m: tuple[float, float]
    target_px: np.ndarray  # (n, 2)
    gain: float
    period_s: float
    steps: int
    secondary_below_px: float
    join_below_px: float
    references: tuple  # ((from_step, rotation), ...)
    theta0: tuple
    f0: float
    soft_start_steps: int = 0  # images: the gain ramps up linearly over these first steps
    feature_noise_px: float = 0.0  # ideal features: Gaussian measurement noise (std, px), seeded
    noise_seed: int = 0
    robot_base: pin.SE3 = pin.SE3(np.eye(3), np.array([-0.45, -0.1, -0.1]))  # UR5 base in F_0
    robot_q0: tuple = (0.0, -1.2, 1.5, -1.9, -1.57, 0.0)  # IK initial guess (rad)
    robot_integration_hz: float | None = None  # None: exact joint steps; a rate: first-order integration (usvs.control.robot)
    render_seed: int | None = None  # seed of the rendered scatterer field and noise (None: the render scenario's)
    faults: FaultsTable = NO_FAULTS  # [faults]: faults injected into the run (default: none)
    timing: TimingTable = TimingTable()  # [timing]: image rate, latency, command rate (default: lock step)
    safety: SafetyLimits = PROBE_LIMITS  # [safety]: the probe screw's limits and the watchdog

    def render_scenario(self):
        """The render scenario the images come from (``render``, its seed replaced by ``render_seed``)."""
        return load_scenario(self.render, seed=self.render_seed)

    def reference(self, k: int) -> np.ndarray:
        rot = self.references[0][1]
        for start, r in self.references:
            if k >= start:
                rot = r
        return rot


def load_probe_scenario(name_or_path: str, edit=None) -> ProbeServoScenario:
    """A probe-servo scenario: a built-in name (``paper-1``, ``paper-2``) or a TOML file.

    Parameters
    ----------
    name_or_path : str
        A built-in name (``usvs scenes`` lists them) or the path of a TOML file of the same fields.
    edit : callable, optional
        ``edit(data)`` changes the parsed TOML tables before validation (a sweep's overrides).

    Returns
    -------
    ProbeServoScenario

    Raises
    ------
    ValueError
        One line naming the file and the field that is wrong.

    Example
    -------
    >>> import usvs
    >>> sc = usvs.load_probe_scenario("paper-2")
    >>> sc.gain, sc.period_s, sc.target_px.tolist()
    (0.8, 0.04, [[360.0, 288.0], [360.0, 288.0]])
    """
    return load_toml_scenario(name_or_path, SCENARIO_DIR, "probe scenario", _build, ProbeScenarioFile, edit=edit)


Pixel2 = vector(2, -1e5, 1e5)


class RobotTable(FileModel):
    """``[robot]``: where the arm stands in ``F_0`` and how its joints follow (``--robot ur5``)."""

    base_m: Vec3 = [-0.45, -0.1, -0.1]
    base_rxyz_deg: Angles3 = [0.0, 0.0, 0.0]
    q0_rad: vector(6, -2 * np.pi, 2 * np.pi) = [0.0, -1.2, 1.5, -1.9, -1.57, 0.0]
    integration_hz: float | None = number(gt=0.0, hi=1e5, doc="absent: exact joint steps", default=None)


class StartTable(FileModel):
    """``[start]``: the probe's start pose ``^0T_s``."""

    translation_m: Vec3 = [0.0, 0.0, 0.0]
    rxyz_deg: Angles3 = [0.0, 0.0, 0.0]


class CalibrationTable(FileModel):
    """``[true_calibration]`` / ``[assumed_calibration]``: ``^nT_s`` and the pixel size."""

    nts_m: vector(3, -1.0, 1.0) = [0.05, 0.0, 0.0]
    nRs_rxyz_deg: Angles3 = [0.0, 0.0, 0.0]
    pixel_size_m: vector(2, 1e-6, 1e-2) = [0.0005, 0.0005]


class ReferenceTable(FileModel):
    """``[[task.references]]``: a desired orientation ``^0R_s*`` from a step on."""

    from_step: int = integer(0, MAX_STEPS, default=0)
    rxyz_deg: Angles3


class ProbeTaskTable(FileModel):
    """``[task]``: targets, law and schedule (Krupa & Chaumette 2006, eqs. 19-20)."""

    target_px: list[Pixel2] = Field([[360.0, 288.0], [360.0, 288.0]], min_length=1, max_length=8)
    gain: float = number(gt=0.0, hi=100.0, doc="lambda", default=0.8)
    period_s: float = number(gt=0.0, hi=10.0, default=0.04)
    steps: int = integer(1, MAX_STEPS, default=800)
    secondary_below_px: float = number(0.0, 1e5, default=5.0)
    join_below_px: float = number(0.0, 1e5, default=5.0)
    soft_start_steps: int = integer(0, MAX_STEPS, default=0)
    feature_noise_px: float = number(0.0, 100.0, default=0.0)
    noise_seed: int = integer(0, 2**31 - 1, default=0)
    references: list[ReferenceTable] | None = None


class EstimatorTable(FileModel):
    """``[estimator]``: the RLS of the line directions (eqs. 25-33)."""

    theta0: vector(4, -1e6, 1e6) = [1.0, 1.0, 1.0, 1.0]
    f0: float = number(gt=0.0, hi=1e15, default=1e8)


class LoopTables(FileModel):
    """The tables both servo scenarios share: ``[timing]``, ``[safety]``, ``[faults]``
    (:mod:`usvs.pipeline.servo.timing`, :mod:`usvs.pipeline.servo.faults`)."""

    timing: TimingTable = TimingTable()
    safety: SafetyTable = SafetyTable()
    faults: FaultsTable = FaultsTable()


class ProbeScenarioFile(LoopTables):
    """A probe-servo scenario file (``pipeline/servo/scenarios/*.toml``)."""

    render: str = Field("strings", description="the render scene (a strings scene: name or path)")
    start: StartTable = StartTable()
    true_calibration: CalibrationTable = CalibrationTable()
    assumed_calibration: CalibrationTable = CalibrationTable()
    task: ProbeTaskTable = ProbeTaskTable()
    estimator: EstimatorTable = EstimatorTable()
    robot: RobotTable = RobotTable()


def check_render_scene(name: str, kind: str):
    """The render scene ``name`` (a :class:`~usvs.render.scene.Scene`); ValueError naming ``render``
    when it cannot be loaded or is not a ``kind`` scene."""
    try:
        scene = load_scenario(name).scene
    except ValueError as exc:
        raise ValueError(f"render = {name!r}: {exc}") from None
    if scene.kind != kind:
        raise ValueError(f"render = {name!r}: a {scene.kind} scene, this scenario needs a {kind} scene")
    return scene


def _build(cfg: ProbeScenarioFile, path: Path) -> ProbeServoScenario:
    scene = check_render_scene(cfg.render, "strings")
    task, est, rob, start = cfg.task, cfg.estimator, cfg.robot, cfg.start
    if len(task.target_px) != len(scene.reflectors):
        raise ValueError(f"task.target_px: {len(task.target_px)} targets for the {len(scene.reflectors)} strings of "
                         f"render = {cfg.render!r} (one target per string)")
    refs = task.references or [ReferenceTable(from_step=0, rxyz_deg=start.rxyz_deg)]
    refs = sorted(((r.from_step, rotation_from_rxyz_deg(r.rxyz_deg)) for r in refs), key=lambda x: x[0])
    cal = {key: (pose_from_rxyz_deg(c.nts_m, c.nRs_rxyz_deg), tuple(c.pixel_size_m))
           for key, c in (("true", cfg.true_calibration), ("assumed", cfg.assumed_calibration))}
    return ProbeServoScenario(
        name=path.stem, render=cfg.render, start=pose_from_rxyz_deg(start.translation_m, start.rxyz_deg),
        nMs_true=cal["true"][0], nMs_assumed=cal["assumed"][0], pixel_true_m=cal["true"][1],
        pixel_assumed_m=cal["assumed"][1], target_px=np.asarray(task.target_px, dtype=np.float64),
        gain=task.gain, period_s=task.period_s, steps=task.steps, secondary_below_px=task.secondary_below_px,
        join_below_px=task.join_below_px, references=tuple(refs), theta0=tuple(est.theta0), f0=est.f0,
        soft_start_steps=task.soft_start_steps, feature_noise_px=task.feature_noise_px, noise_seed=task.noise_seed,
        robot_base=pose_from_rxyz_deg(rob.base_m, rob.base_rxyz_deg), robot_q0=tuple(rob.q0_rad),
        robot_integration_hz=rob.integration_hz, timing=cfg.timing, faults=cfg.faults,
        safety=cfg.safety.limits(PROBE_LIMITS))
