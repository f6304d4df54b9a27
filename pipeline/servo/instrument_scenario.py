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

import numpy as np
import pinocchio as pin

from usvs.control import SafetyLimits, integration_rate
from usvs.control.instrument import InstrumentPose, crossings, features, rotation_zxy
from usvs.render import load_scenario, pose_from_rxyz_deg
from usvs.pipeline.servo.timing import INSTRUMENT_LIMITS, SafetyTable, TimingTable, read_table
from usvs.pipeline.servo.faults import NO_FAULTS, FaultsTable
from usvs.render.presets import load_toml_scenario, take_fields

__all__ = ["InstrumentScenario", "load_instrument_scenario", "targets_from", "INSTRUMENT_SCENARIO_DIR"]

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


def load_instrument_scenario(name_or_path: str) -> InstrumentScenario:
    """An instrument-servo scenario: a built-in name (``rotate180``, ``large-displacement``,
    ``fulcrum``, ``heartbeat``) or a TOML file.

    Parameters
    ----------
    name_or_path : str
        A built-in name (``usvs scenes`` lists them) or the path of a TOML file of the same fields.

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
    return load_toml_scenario(name_or_path, INSTRUMENT_SCENARIO_DIR, "instrument scenario", _build)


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
        take_fields(t, {"from_step", "rotate180", "zxy_deg", "depth_m", "image_shift_mm", "image_rotation_deg"},
                    f"targets[{i}]")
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


def _build(cfg: dict, path: Path) -> InstrumentScenario:
    take_fields(cfg, {"render", "probe", "instrument", "start", "targets", "task", "robot", "motion", "timing",
                      "safety", "faults"}, "top level")
    motion = take_fields(cfg.get("motion", {}), {"kind", "cardiac_hz", "cardiac_amplitude_m", "cardiac_rotation_deg",
                                                 "respiration_hz", "respiration_amplitude_m"}, "motion")
    if motion.get("kind", "static") not in ("static", "periodic"):
        raise ValueError(f"motion.kind: must be static or periodic, got {motion.get('kind')!r}")
    pr = take_fields(cfg.get("probe", {}), {"translation_m", "rxyz_deg"}, "probe")
    ins = take_fields(cfg.get("instrument", {}), {"trocar_m", "half_opening_deg", "tool_length_m"}, "instrument")
    st = take_fields(cfg.get("start", {}), {"zxy_deg", "depth_m"}, "start")
    task = take_fields(cfg.get("task", {}), {"features", "gain", "period_s", "steps", "gain_adaptation", "eps0_mm",
                                             "eps_delta_max_mm", "fulcrum", "fulcrum_gain", "merge_below_mm",
                                             "converge_mm", "converge_rad", "alternate_every_steps", "band_steps",
                                             "source"},
                     "task")
    rob = take_fields(cfg.get("robot", {}), {"base_m", "base_rxyz_deg", "q0_rad", "integration_hz"}, "robot")
    phi = np.radians(float(ins.get("half_opening_deg", 15.0)))
    trocar = np.asarray(ins.get("trocar_m", (0.0, 0.0, 0.04)), dtype=np.float64)
    start_zxy = _angles(st.get("zxy_deg", (0.0, 180.0, 0.0)), "start.zxy_deg")
    depth = float(st.get("depth_m", 0.03))
    start_pose = InstrumentPose(trocar, rotation_zxy(*start_zxy), depth, phi)
    crossings(start_pose)  # the start must image both jaws
    fs = str(task.get("features", "s2"))
    if fs not in ("s1", "s2"):
        raise ValueError(f"task.features: must be s1 or s2, got {fs!r}")
    source = str(task.get("source", "ideal"))
    if source not in ("ideal", "images"):
        raise ValueError(f"task.source: must be ideal or images, got {source!r}")
    fulcrum = str(task.get("fulcrum", "closed"))
    if fulcrum not in ("closed", "open"):
        raise ValueError(f"task.fulcrum: must be closed or open, got {fulcrum!r}")
    vals = {k: float(task.get(k, dflt)) for k, dflt in (("gain", 1.0), ("period_s", 0.01), ("eps0_mm", 0.5),
                                                          ("eps_delta_max_mm", 1.5), ("fulcrum_gain", 1.0),
                                                          ("merge_below_mm", 1.0), ("converge_mm", 0.05),
                                                          ("converge_rad", 0.005))}
    for k, v in vals.items():
        if not v > 0:
            raise ValueError(f"task.{k}: must be > 0, got {v}")
    steps = int(task.get("steps", 1000))
    if steps < 1:
        raise ValueError(f"task.steps: must be >= 1, got {steps}")
    return InstrumentScenario(
        name=path.stem,
        wMp=pose_from_rxyz_deg(pr.get("translation_m", (0.45, 0.0, 0.1)), pr.get("rxyz_deg", (0, 0, 0))),
        trocar_p=trocar, phi=phi, tool_length_m=float(ins.get("tool_length_m", 0.2)), start_zxy=start_zxy,
        start_depth_m=depth, targets=targets_from(cfg.get("targets", []), start_pose, phi), features=fs,
        gain=vals["gain"], period_s=vals["period_s"], steps=steps, gain_adaptation=bool(task.get("gain_adaptation", True)),
        eps0_m=vals["eps0_mm"] * 1e-3, eps_max_m=vals["eps_delta_max_mm"] * 1e-3, fulcrum=fulcrum,
        fulcrum_gain=vals["fulcrum_gain"], merge_below_m=vals["merge_below_mm"] * 1e-3,
        converge_m=vals["converge_mm"] * 1e-3, converge_rad=vals["converge_rad"],
        robot_base=pose_from_rxyz_deg(rob.get("base_m", (0.0, 0.0, 0.0)), rob.get("base_rxyz_deg", (0, 0, 0))),
        robot_q0=tuple(float(v) for v in rob.get("q0_rad", (0.0, -1.57, 1.57, -1.57, -1.57, 0.0))),
        alternate_every_steps=int(task.get("alternate_every_steps", 0)),
        target_specs=tuple(dict(t) for t in cfg.get("targets", [])), band_steps=int(task.get("band_steps", 0)),
        render=str(cfg.get("render", "instrument")), source=source, motion=dict(motion),
        robot_integration_hz=integration_rate(rob.get("integration_hz")),
        timing=read_table(TimingTable, cfg.get("timing"), "timing"),
        faults=read_table(FaultsTable, cfg.get("faults"), "faults"),
        safety=read_table(SafetyTable, cfg.get("safety"), "safety").limits(INSTRUMENT_LIMITS))
