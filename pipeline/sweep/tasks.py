"""What a sweep runs: one function per task, from a run's parameters and seed to its table row.

Tasks and their parameters (each validated by a pydantic model; lengths mm, angles deg):

- ``probe`` (:func:`usvs.run_probe_servo`): ``scenario`` (default ``paper-1``), ``features``
  (``ideal``/``images``), ``steps``, ``robot``, ``render_seed``, ``perturb.translation_mm`` and
  ``perturb.rotation_deg`` (the start pose ``^0T_s`` moved by that much in the probe frame, along a
  direction and about an axis drawn from the run's seed), ``calibration_error.pixel_size_pct``
  (signed), ``.translation_mm``, ``.rotation_deg`` (the assumed ``^nT_s`` and pixel size: the true
  ones off by that much, directions from the seed; any one given replaces the scenario's assumed).
- ``instrument`` (:func:`usvs.run_instrument_servo`): ``scenario`` (``rotate180``), ``source``,
  ``features``, ``gain_adaptation``, ``fulcrum``, ``steps``, ``render_seed``,
  ``perturb.rotation_deg`` (the start ZXY angles moved by that norm, direction from the seed) and
  ``perturb.translation_mm`` (the start depth, sign from the seed); targets relative to the start
  image (``rotate180``, image shifts) follow the perturbed start.
- ``calibration`` (:func:`usvs.pipeline.servo.calibration.run_calibration`): ``scenario``
  (``paper-2``), ``features``, ``poses``, ``noise_px``, ``pose_noise_mm``, ``pose_noise_deg``,
  ``max_steps``, ``tilt_deg``, ``spread``, ``robot``, ``trial_seed`` (the plan's, speckle's and
  noise's seed, as ``usvs calibrate --seed``; default: the run's seed) and the
  ``calibration_error.*`` of ``probe`` (the solve's start).
- ``track`` (one condition of ``usvs bench track``): ``condition`` (a name of the matrix), any field
  of :class:`usvs.pipeline.bench.track.Condition` to change it, ``frames``.

Any other dotted name of ``probe``, ``instrument`` and ``calibration`` is a field of the scenario
TOML (``task.gain``, ``task.feature_noise_px``, ``[timing]``/``[faults]`` fields once the loops
have them), set before the scenario is built and checked by its loader.
"""
from __future__ import annotations

import dataclasses
import json
import os
import socket
import time
import traceback
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from usvs.pipeline.sweep.spec import validation_message

__all__ = ["TASKS", "execute", "TIMING_FIGURES", "OUTCOMES", "differing_figures", "check_params", "check_scenario"]

#: figures that measure the machine, not the run: left out when a row is checked against a re-run
TIMING_FIGURES = frozenset({"loop_hz", "controller_hz", "fps", "latency_ms_median", "latency_ms_p99"})
OUTCOMES = ("converged", "not_converged", "held", "failed", "ok", "error")
_MAX_LIST = 6  # lists of numbers up to this long go into a row (as JSON text); longer ones are left out
_MM, _DEG = 1e-3, np.pi / 180


class _Params(BaseModel):
    """Parameters of one run; other dotted names are scenario TOML fields (``model_extra``)."""

    model_config = ConfigDict(extra="allow", frozen=True, populate_by_name=False)

    @model_validator(mode="after")
    def _scenario_fields(self):
        bad = [k for k in (self.model_extra or {}) if "." not in k or k.startswith(("perturb.", "calibration_error."))]
        if bad:
            raise ValueError(f"unknown parameter(s) {', '.join(sorted(bad))}")
        return self


class _CalibrationError(_Params):
    cal_pixel_pct: float | None = Field(None, ge=-90, le=900, alias="calibration_error.pixel_size_pct")
    cal_translation_mm: float | None = Field(None, ge=0, le=1000, alias="calibration_error.translation_mm")
    cal_rotation_deg: float | None = Field(None, ge=0, le=180, alias="calibration_error.rotation_deg")


class ProbeParams(_CalibrationError):
    scenario: str = "paper-1"
    features: Literal["ideal", "images"] = "images"
    steps: int | None = Field(None, ge=1, le=10_000_000)
    robot: Literal["none", "ur5"] = "none"
    render_seed: int | None = Field(None, ge=0)
    perturb_mm: float = Field(0.0, ge=0, le=1000, alias="perturb.translation_mm")
    perturb_deg: float = Field(0.0, ge=0, le=180, alias="perturb.rotation_deg")


class InstrumentParams(_Params):
    scenario: str = "rotate180"
    source: Literal["ideal", "images"] | None = None
    features: Literal["s1", "s2"] | None = None
    gain_adaptation: bool | None = None
    fulcrum: Literal["closed", "open"] | None = None
    steps: int | None = Field(None, ge=1, le=10_000_000)
    render_seed: int | None = Field(None, ge=0)
    perturb_mm: float = Field(0.0, ge=0, le=1000, alias="perturb.translation_mm")
    perturb_deg: float = Field(0.0, ge=0, le=180, alias="perturb.rotation_deg")


class CalibrationParams(_CalibrationError):
    scenario: str = "paper-2"
    features: Literal["ideal", "images"] = "images"
    poses: int = Field(12, ge=1, le=1000)
    noise_px: float | None = Field(None, ge=0, le=1000)
    pose_noise_mm: float = Field(0.0, ge=0, le=1000)
    pose_noise_deg: float = Field(0.0, ge=0, le=180)
    max_steps: int = Field(600, ge=1, le=1_000_000)
    tilt_deg: float = Field(20.0, ge=0, le=60)
    spread: float = Field(0.3, ge=0, le=0.9)
    robot: Literal["none", "ur5"] = "none"
    trial_seed: int | None = Field(None, ge=0)  # seeds plan, speckle and noise (default: the run's seed)


class TrackParams(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    condition: str = "default"
    frames: int = Field(120, ge=2, le=1_000_000)
    contrast_db: float | None = Field(None, ge=-20, le=60)
    separation_px: float | None = Field(None, ge=0, le=500)
    motion: Literal["static", "slow", "ramp", "periodic", "crossing"] | None = None
    decorrelation_mm: float | None = Field(None, ge=0, le=20)
    metal: bool | None = None
    dropout_every: int | None = Field(None, ge=0)
    dropout_len: int | None = Field(None, ge=0)


def _direction(seed: int, stream: int) -> np.ndarray:
    """A unit 3-vector drawn from the run's seed (``stream``: which perturbation it is for)."""
    v = np.random.default_rng([seed, stream]).normal(size=3)
    return v / np.linalg.norm(v)


def _offset(seed: int, stream: int, mm: float, deg: float):
    """``SE3``: ``mm`` along one seeded direction, ``deg`` about another."""
    import pinocchio as pin

    return pin.SE3(pin.exp3(_direction(seed, stream + 1) * deg * _DEG), _direction(seed, stream) * mm * _MM)


def _with_fields(cfg: dict, fields: dict) -> dict:
    """``cfg`` (a scenario's TOML tables) with the dotted ``fields`` set (tables made as needed)."""
    for name, value in fields.items():
        *tables, key = name.split(".")
        node = cfg
        for t in tables:
            node = node.setdefault(t, {})
            if not isinstance(node, dict):
                raise ValueError(f"{name}: {t} is not a table of the scenario")
        node[key] = value
    return cfg


def _scenario(load, name: str, fields: dict):
    """The scenario ``name`` loaded by ``load`` (probe or instrument) with its TOML ``fields`` set
    before validation."""
    return load(name, edit=lambda data: _with_fields(data, fields))


def _probe_scenario(p: ProbeParams | CalibrationParams, seed: int):
    """The probe scenario of a run: TOML fields set, then its calibration error applied."""
    from usvs.pipeline.servo.probe_scenario import load_probe_scenario

    sc = _scenario(load_probe_scenario, p.scenario, p.model_extra or {})
    if (p.cal_pixel_pct, p.cal_translation_mm, p.cal_rotation_deg) != (None, None, None):
        err = _offset(seed, 10, p.cal_translation_mm or 0.0, p.cal_rotation_deg or 0.0)
        scale = 1.0 + (p.cal_pixel_pct or 0.0) / 100
        sc = dataclasses.replace(sc, nMs_assumed=sc.nMs_true * err,
                                 pixel_assumed_m=tuple(float(v) * scale for v in sc.pixel_true_m))
    return sc


def run_probe(params: dict, seed: int) -> tuple[str, str | None, dict]:
    """A probe-servo run: (outcome, reason, summary)."""
    from usvs.pipeline.servo.probe import run_probe_servo

    p = ProbeParams.model_validate(params)
    sc = _probe_scenario(p, seed)
    sc = dataclasses.replace(sc, start=sc.start * _offset(seed, 0, p.perturb_mm, p.perturb_deg),
                             render_seed=p.render_seed)
    summary, _ = run_probe_servo(sc, p.features, p.steps, robot=p.robot, keep_records=False)
    return _servo_outcome(summary) + (summary,)


def run_instrument(params: dict, seed: int) -> tuple[str, str | None, dict]:
    """An instrument-servo run: (outcome, reason, summary)."""
    from usvs.pipeline.servo.instrument import run_instrument_servo

    p = InstrumentParams.model_validate(params)
    sc = dataclasses.replace(_instrument_scenario(p, seed), render_seed=p.render_seed)
    summary, _ = run_instrument_servo(sc, p.features, p.gain_adaptation, p.fulcrum, p.source, p.steps,
                                      keep_records=False)
    return _servo_outcome(summary) + (summary,)


def _instrument_scenario(p: InstrumentParams, seed: int, perturb: bool = True):
    """The instrument scenario of a run: TOML fields set, then (``perturb``) its start perturbed
    and the targets taken again from the perturbed start."""
    from usvs.pipeline.servo.instrument_scenario import load_instrument_scenario, targets_from

    sc = _scenario(load_instrument_scenario, p.scenario, p.model_extra or {})
    if perturb and (p.perturb_deg or p.perturb_mm):
        sign = 1.0 if np.random.default_rng([seed, 20]).random() < 0.5 else -1.0
        sc = dataclasses.replace(sc, start_zxy=tuple(np.add(sc.start_zxy, _direction(seed, 21) * p.perturb_deg * _DEG)),
                                 start_depth_m=sc.start_depth_m + sign * p.perturb_mm * _MM)
        sc = dataclasses.replace(sc, targets=targets_from(sc.target_specs, sc.start_pose(), sc.phi))
    return sc


def check_scenario(task: str, params: dict, seed: int):
    """Build the run's scenario with its TOML fields (unperturbed): ValueError naming the file and
    field when one is wrong."""
    if task == "instrument":
        return _instrument_scenario(InstrumentParams.model_validate(params), seed, perturb=False)
    if task in ("probe", "calibration"):
        return _probe_scenario(PARAMS[task].model_validate(params), seed)
    from usvs.pipeline.bench.track import select_conditions

    return select_conditions([params.get("condition", "default")])


def _servo_outcome(summary: dict) -> tuple[str, str | None]:
    if summary["converged"]:
        return "converged", None
    reason = summary.get("stopped_reason")
    return ("held", reason) if reason else ("not_converged", None)


def run_calibration_task(params: dict, seed: int) -> tuple[str, str | None, dict]:
    """A spatial calibration (its plan, speckle and noise seeded by the run's seed)."""
    from usvs.pipeline.servo.calibration import CalibrationSettings, run_calibration

    p = CalibrationParams.model_validate(params)
    sc = _probe_scenario(p, seed)
    if p.noise_px is not None:
        sc = dataclasses.replace(sc, feature_noise_px=p.noise_px)
    settings = CalibrationSettings(n_poses=p.poses, features=p.features,
                                   seed=seed if p.trial_seed is None else p.trial_seed,
                                   pose_noise=(p.pose_noise_mm, p.pose_noise_deg), max_steps=p.max_steps,
                                   tilt_deg=p.tilt_deg, spread=p.spread, robot=p.robot)
    res = run_calibration(sc, settings)
    if "error" in res:
        return "failed", res["error"], res
    return "converged", (f"{res['poses_failed']} plan entries did not converge" if res["poses_failed"] else None), res


def run_track(params: dict, seed: int) -> tuple[str, str | None, dict]:
    """One condition of the tracker bench, every tracker scored (``usvs.rmse_px``, ...)."""
    from usvs.pipeline.bench.track import run_condition, select_conditions

    p = TrackParams.model_validate(params)
    cond = select_conditions([p.condition])[0]
    changes = {k: v for k, v in p.model_dump().items() if v is not None and k not in ("condition", "frames")}
    res = run_condition(dataclasses.replace(cond, **changes), p.frames)
    return "ok", None, {name: {k: v for k, v in r.items() if k != "_score"} for name, r in res.items()}


PARAMS = {"probe": ProbeParams, "instrument": InstrumentParams, "calibration": CalibrationParams, "track": TrackParams}
TASKS = {"probe": run_probe, "instrument": run_instrument, "calibration": run_calibration_task, "track": run_track}


def check_params(task: str, params: dict) -> None:
    """ValueError naming the parameter when ``params`` are not ``task``'s (the scenario's own
    fields are checked when the run builds its scenario)."""
    try:
        PARAMS[task].model_validate(params)
    except ValidationError as exc:
        raise ValueError(validation_message(exc)) from None


def limit_threads():
    """One thread per worker process: numba's (unless ``NUMBA_NUM_THREADS`` says otherwise)."""
    if "NUMBA_NUM_THREADS" not in os.environ:
        import numba

        numba.set_num_threads(1)


def execute(task: str, params: dict, seed: int) -> dict:
    """Run one run and return its row (without its id): ``outcome``, ``reason``, ``error``, the
    figures as ``result.*`` (flattened), ``run_s`` and ``worker``.  A run that raises is an
    ``error`` row with the exception's one-line text (and its traceback's last frame)."""
    limit_threads()
    t0 = time.perf_counter()
    row = {"outcome": "error", "reason": None, "error": None}
    try:
        outcome, reason, figures = TASKS[task](params, seed)
        row |= {"outcome": outcome, "reason": reason} | flatten(figures, "result.")
    except ValidationError as exc:
        row["error"] = f"parameters: {validation_message(exc)}"
    except Exception as exc:  # noqa: BLE001 -- a run that fails is a row, not a lost sweep
        frame = traceback.extract_tb(exc.__traceback__)[-1]
        row["error"] = f"{type(exc).__name__}: {exc} ({os.path.basename(frame.filename)}:{frame.lineno})"
    return row | {"run_s": time.perf_counter() - t0, "worker": f"{socket.gethostname()}:{os.getpid()}"}


def flatten(d: dict, prefix: str = "") -> dict:
    """Nested figures to dotted columns; short lists of numbers as JSON text, other lists left out."""
    out = {}
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(flatten(v, name + "."))
        elif isinstance(v, (list, tuple)):
            if len(v) <= _MAX_LIST and all(isinstance(x, (int, float)) or x is None for x in v):
                out[name] = json.dumps(list(v))
        elif isinstance(v, (np.floating, np.integer, np.bool_)):
            out[name] = v.item()
        else:
            out[name] = v
    return out


def differing_figures(a: dict, b: dict) -> list[str]:
    """The ``result.*`` columns on which two rows differ (timing figures and NaN = NaN aside)."""
    keys = {k for k in a | b if k.startswith("result.") and k.rsplit(".", 1)[-1] not in TIMING_FIGURES}
    return sorted(k for k in keys if not _same(a.get(k), b.get(k)))


def _same(x, y) -> bool:
    if isinstance(x, float) and isinstance(y, float) and np.isnan(x) and np.isnan(y):
        return True
    return x == y
