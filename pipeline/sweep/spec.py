"""The sweep SPEC file: its schema (pydantic v2) and its expansion into runs.

A spec is TOML: ``name``, ``description``, ``seed`` and one or more ``[[study]]`` tables.  A study
names its ``task`` (see :data:`usvs.pipeline.sweep.tasks.TASKS`), its parameters fixed for every run
(``[study.set]``), the axes whose every combination is run (``[study.grid]``: lists), seeded random
samples (``[study.random]``: ``samples = N`` and one distribution per axis: ``{ uniform = [lo, hi] }``,
``{ integers = [lo, hi] }`` (both ends included) or ``{ choice = [...] }``) and ``repetitions``.
Parameter names are the task's own (``features``, ``perturb.rotation_deg``, ...) or any field of the
task's scenario TOML by its dotted name (``task.gain``, ``timing.latency_s``), so a table a scenario
gains is an axis without a change here.

Runs are the grid's combinations x the random samples x the repetitions; each has a ``seed`` drawn
from the spec's seed and its position (so more samples or repetitions keep the runs already
there, and a re-run adds only the new ones), and an id that hashes its task, parameters and seed: the same
spec gives the same runs (a re-run resumes), and a row of the results table reproduces its run.
"""
from __future__ import annotations

import hashlib
import itertools
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

__all__ = ["SweepSpec", "Study", "Distribution", "Run", "load_spec", "expand", "builtin_specs", "SPEC_DIR",
           "TASK_NAMES", "MAX_RUNS", "run_id", "validation_message"]

SPEC_DIR = Path(__file__).parent / "specs"
TASK_NAMES = ("probe", "instrument", "calibration", "track")
MAX_RUNS = 10_000_000  # a spec expanding to more runs than this is refused (a typo, not a study)
_SEED_MODULUS = 2**31  # run seeds are drawn in [0, 2**31)
Scalar = bool | int | float | str


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Distribution(_Strict):
    """One random axis: exactly one of ``uniform`` (floats in [lo, hi)), ``integers`` ([lo, hi],
    both included) or ``choice`` (one of the values, equally likely)."""

    uniform: tuple[float, float] | None = None
    integers: tuple[int, int] | None = None
    choice: list[Scalar] | None = Field(default=None, min_length=1)

    @model_validator(mode="after")
    def _one_kind(self):
        given = [k for k in ("uniform", "integers", "choice") if getattr(self, k) is not None]
        if len(given) != 1:
            raise ValueError(f"give exactly one of uniform, integers, choice (got {given or 'none'})")
        bounds = self.uniform or self.integers
        if bounds is not None and not (math.isfinite(bounds[0]) and math.isfinite(bounds[1])
                                       and bounds[0] <= bounds[1]):
            raise ValueError(f"bounds must be finite with lo <= hi, got {list(bounds)}")
        return self

    def draw(self, rng: np.random.Generator):
        """One value (a Python scalar)."""
        if self.uniform is not None:
            return float(rng.uniform(*self.uniform))
        if self.integers is not None:
            return int(rng.integers(self.integers[0], self.integers[1] + 1))
        return self.choice[int(rng.integers(len(self.choice)))]


class RandomAxes(_Strict):
    """``samples`` draws of every axis (``axes``: dotted parameter name -> distribution)."""

    samples: int = Field(ge=1, le=MAX_RUNS)
    axes: dict[str, Distribution] = Field(min_length=1)

    @model_validator(mode="before")
    @classmethod
    def _split(cls, data):
        if isinstance(data, dict) and "axes" not in data:  # TOML form: samples beside the axes
            rest = {k: v for k, v in data.items() if k != "samples"}
            return {"samples": data.get("samples"), "axes": _flatten(rest, leaf=_is_distribution)}
        return data


class Study(_Strict):
    """One task over its axes (see the module docstring)."""

    name: str | None = None
    task: Literal["probe", "instrument", "calibration", "track"]
    set: dict[str, Scalar | list[Scalar] | list[list[float]]] = Field(default_factory=dict)
    grid: dict[str, list[Scalar]] = Field(default_factory=dict)
    random: RandomAxes | None = None
    repetitions: int = Field(default=1, ge=1, le=MAX_RUNS)

    @field_validator("set", "grid", mode="before")
    @classmethod
    def _flat(cls, v):
        return _flatten(v, leaf=lambda x: False) if isinstance(v, dict) else v

    @field_validator("grid")
    @classmethod
    def _non_empty(cls, v):
        for k, vals in v.items():
            if not vals:
                raise ValueError(f"grid axis {k!r} has no values")
        return v

    @model_validator(mode="after")
    def _disjoint(self):
        names = [set(self.set), set(self.grid), set(self.random.axes) if self.random else set()]
        twice = sorted(set.union(*(a & b for a, b in itertools.combinations(names, 2))))
        if twice:
            raise ValueError(f"parameter(s) {', '.join(twice)} given in more than one of set, grid, random")
        if "seed" in set.union(*names):
            raise ValueError("'seed' is the run's own (drawn from the spec's seed): not a parameter")
        return self

    def n_runs(self) -> int:
        return math.prod(len(v) for v in self.grid.values()) * (self.random.samples if self.random else 1) \
            * self.repetitions


class SweepSpec(_Strict):
    """A sweep: its name, what it is for, the seed of its random samples and run seeds, its studies."""

    name: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_.-]+$")
    description: str = ""
    seed: int = Field(default=0, ge=0, lt=_SEED_MODULUS)
    study: list[Study] = Field(min_length=1)

    @model_validator(mode="after")
    def _size(self):
        n = sum(s.n_runs() for s in self.study)
        if n > MAX_RUNS:
            raise ValueError(f"the spec expands to {n} runs, more than {MAX_RUNS}")
        return self


def _is_distribution(v) -> bool:
    return isinstance(v, dict) and bool(v) and set(v) <= {"uniform", "integers", "choice"}


def _flatten(d: dict, leaf, prefix: str = "") -> dict:
    """Nested TOML tables to dotted names (``{task = {gain = 1}}`` -> ``{"task.gain": 1}``)."""
    out = {}
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict) and not leaf(v):
            out.update(_flatten(v, leaf, name + "."))
        else:
            out[name] = v
    return out


@dataclass(frozen=True)
class Run:
    """One run of a sweep: everything needed to run it again (``task``, ``params``, ``seed``)."""

    run_id: str
    spec: str
    study: str
    index: int
    task: str
    params: dict
    seed: int


def run_id(task: str, params: dict, seed: int) -> str:
    """The run's identity: a hash of what it runs (16 hex digits)."""
    text = json.dumps({"task": task, "params": params, "seed": seed}, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def expand(spec: SweepSpec) -> list[Run]:
    """Every run of ``spec``, in a fixed order (see the module docstring)."""
    runs = []
    for i, study in enumerate(spec.study):
        label = study.name or f"{study.task}-{i}"
        axes = list(study.grid)
        rng = np.random.default_rng([spec.seed, i])  # per study: another study's change leaves this one
        samples = [{k: d.draw(rng) for k, d in study.random.axes.items()} for _ in range(study.random.samples)] \
            if study.random else [{}]
        combos = itertools.product(enumerate(itertools.product(*(study.grid[a] for a in axes))), enumerate(samples),
                                   range(study.repetitions))
        for (j, values), (k, sample), rep in combos:
            params = dict(study.set) | dict(zip(axes, values)) | sample
            # by position: more samples or repetitions keep the runs there are (a re-run adds the new ones)
            seed = int(np.random.default_rng([spec.seed, i, j, k, rep]).integers(_SEED_MODULUS))
            runs.append(Run(run_id(study.task, params, seed), spec.name, label, len(runs), study.task, params, seed))
    return runs


def builtin_specs() -> dict[str, Path]:
    """The built-in specs by name (``specs/*.toml``)."""
    return {p.stem: p for p in sorted(SPEC_DIR.glob("*.toml"))}


def load_spec(name_or_path: str) -> SweepSpec:
    """A sweep spec: a built-in name (:func:`builtin_specs`) or a TOML file.

    Raises
    ------
    ValueError
        One line naming the file, the field and what is wrong.
    """
    from usvs.render.presets import load_toml_scenario

    return load_toml_scenario(name_or_path, SPEC_DIR, "sweep spec", lambda table, path: table, SweepSpec)


def validation_message(exc: ValidationError) -> str:
    """pydantic's first error as one line ``field = value: problem (allowed: range)``
    (:func:`usvs.render.schema.error_line`)."""
    from usvs.render.schema import error_line

    return error_line(exc)
