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

from usvs.control import SafetyLimits, integration_rate
from usvs.render import load_scenario, pose_from_rxyz_deg, rotation_from_rxyz_deg
from usvs.pipeline.servo.timing import PROBE_LIMITS, SafetyTable, TimingTable, read_table
from usvs.pipeline.servo.faults import NO_FAULTS, FaultsTable
from usvs.render.presets import load_toml_scenario, take_fields

__all__ = ["ProbeServoScenario", "load_probe_scenario", "SCENARIO_DIR"]

SCENARIO_DIR = Path(__file__).parent / "scenarios"


def _pose(t, rxyz, where) -> pin.SE3:
    try:
        return pose_from_rxyz_deg(t, rxyz)
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from None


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


def load_probe_scenario(name_or_path: str) -> ProbeServoScenario:
    """A probe-servo scenario: a built-in name (``paper-1``, ``paper-2``) or a TOML file.

    Parameters
    ----------
    name_or_path : str
        A built-in name (``usvs scenes`` lists them) or the path of a TOML file of the same fields.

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
    return load_toml_scenario(name_or_path, SCENARIO_DIR, "servo scenario", _build)


def _build(cfg: dict, path: Path) -> ProbeServoScenario:
    take_fields(cfg, {"render", "start", "true_calibration", "assumed_calibration", "task", "estimator", "robot",
                      "timing", "safety", "faults"}, "top level")
    rob = take_fields(cfg.get("robot", {}), {"base_m", "base_rxyz_deg", "q0_rad", "integration_hz"}, "robot")
    start = take_fields(cfg.get("start", {}), {"translation_m", "rxyz_deg"}, "start")
    cal = {}
    for key in ("true_calibration", "assumed_calibration"):
        c = take_fields(cfg.get(key, {}), {"nts_m", "nRs_rxyz_deg", "pixel_size_m"}, key)
        sx, sy = (float(v) for v in c.get("pixel_size_m", (0.0005, 0.0005)))
        if not (sx > 0 and sy > 0):
            raise ValueError(f"{key}.pixel_size_m: must be positive, got {[sx, sy]}")
        cal[key] = (_pose(c.get("nts_m", (0.05, 0, 0)), c.get("nRs_rxyz_deg", (0, 0, 0)), key), (sx, sy))
    task = take_fields(cfg.get("task", {}), {"target_px", "gain", "period_s", "steps", "secondary_below_px",
                                       "join_below_px", "references", "soft_start_steps", "feature_noise_px",
                                       "noise_seed"}, "task")
    target = np.asarray(task.get("target_px", [[360.0, 288.0], [360.0, 288.0]]), dtype=np.float64)
    if target.ndim != 2 or target.shape[1] != 2 or not np.all(np.isfinite(target)):
        raise ValueError(f"task.target_px: expected a list of [x, y] pixel pairs, got {task.get('target_px')}")
    refs = []
    for i, r in enumerate(task.get("references", [{"from_step": 0, "rxyz_deg": start.get("rxyz_deg", (0, 0, 0))}])):
        take_fields(r, {"from_step", "rxyz_deg"}, f"task.references[{i}]")
        refs.append((int(r.get("from_step", 0)), rotation_from_rxyz_deg(r["rxyz_deg"])))
    refs.sort(key=lambda x: x[0])
    est = take_fields(cfg.get("estimator", {}), {"theta0", "f0"}, "estimator")
    gain, period, steps = float(task.get("gain", 0.8)), float(task.get("period_s", 0.04)), int(task.get("steps", 800))
    for name, v in (("task.gain", gain), ("task.period_s", period), ("task.steps", steps)):
        if not v > 0:
            raise ValueError(f"{name}: must be > 0, got {v}")
    true_pose, true_pixel = cal["true_calibration"]
    assumed_pose, assumed_pixel = cal["assumed_calibration"]
    return ProbeServoScenario(
        name=path.stem, render=str(cfg.get("render", "strings")),
        start=_pose(start.get("translation_m", (0, 0, 0)), start.get("rxyz_deg", (0, 0, 0)), "start"),
        nMs_true=true_pose, nMs_assumed=assumed_pose, pixel_true_m=true_pixel, pixel_assumed_m=assumed_pixel,
        target_px=target, gain=gain, period_s=period, steps=steps,
        secondary_below_px=float(task.get("secondary_below_px", 5.0)),
        join_below_px=float(task.get("join_below_px", 5.0)), references=tuple(refs),
        theta0=tuple(est.get("theta0", (1.0, 1.0, 1.0, 1.0))), f0=float(est.get("f0", 1e8)),
        soft_start_steps=int(task.get("soft_start_steps", 0)),
        feature_noise_px=float(task.get("feature_noise_px", 0.0)), noise_seed=int(task.get("noise_seed", 0)),
        robot_base=_pose(rob.get("base_m", (-0.45, -0.1, -0.1)), rob.get("base_rxyz_deg", (0, 0, 0)), "robot"),
        robot_q0=tuple(float(v) for v in rob.get("q0_rad", (0.0, -1.2, 1.5, -1.9, -1.57, 0.0))),
        robot_integration_hz=integration_rate(rob.get("integration_hz")),
        timing=read_table(TimingTable, cfg.get("timing"), "timing"),
        faults=read_table(FaultsTable, cfg.get("faults"), "faults"),
        safety=read_table(SafetyTable, cfg.get("safety"), "safety").limits(PROBE_LIMITS))
