"""usvs: visual servoing on 2-D ultrasound images.

The objects a script needs, from the three layers:

- the world (``usvs.render``): :class:`Renderer` renders a speckle B-mode frame of a scene at a
  probe pose, with its ground truth; :func:`load_scene` loads a scene (``strings``,
  ``instrument`` or a TOML file); :class:`Probe`; :func:`pose_from_rxyz_deg`;
- the eyes (``usvs.pipeline.vision``): :func:`detect_blobs`, :class:`Tracker` (one
  constant-velocity Kalman filter per point), :class:`DetectorConfig`, :class:`TrackerConfig`,
  :func:`estimate_grain_px`;
- the brain (``usvs.control``): :func:`point_interaction`, :func:`stacked_interaction` (Krupa &
  Chaumette eqs. 15, 17), :func:`redundancy_law` (eqs. 19-24), :func:`theta_u`, :class:`LineRLS`
  (eqs. 25-33); :class:`InstrumentPose`, :func:`instrument_crossings`, :func:`instrument_features`,
  :func:`instrument_feature_error`, :func:`instrument_control_law` (Vitrani et al. eqs. 1-2, 9);
- the loops (``usvs.pipeline.servo``): :class:`ProbeServo` and :class:`InstrumentServo` take one
  :class:`Measurement` per image and return a step record (:class:`StepRecord`,
  :class:`InstrumentStep`: the seam for a lab's own scanner and tracker); :class:`ProbeLoop`, :class:`InstrumentLoop`, :func:`run_probe_servo` and
  :func:`run_instrument_servo` close them in simulation; :func:`load_probe_scenario`,
  :func:`load_instrument_scenario`.

Example
-------
>>> import usvs
>>> sc = usvs.load_scene("strings")
>>> frame = usvs.Renderer(sc.probe, sc.scene).render(sc.start, 0)
>>> [(round(t.x_px), round(t.y_px)) for t in frame.truth]  # the two string crossings (px)
[(613, 175), (541, 543)]

Names load on first use, so ``import usvs`` stays light.
"""
from __future__ import annotations

import importlib
from importlib.metadata import PackageNotFoundError, version
from typing import TYPE_CHECKING

try:
    __version__ = version("usvs")
except PackageNotFoundError:  # not installed (a source tree on sys.path)
    __version__ = "0+unknown"

#: public name -> (module, attribute)
_API = {
    "Renderer": ("usvs.render", "Renderer"),
    "Probe": ("usvs.render", "Probe"),
    "load_scene": ("usvs.render", "load_scenario"),
    "pose_from_rxyz_deg": ("usvs.render", "pose_from_rxyz_deg"),
    "DetectorConfig": ("usvs.pipeline.vision.detect", "DetectorConfig"),
    "detect_blobs": ("usvs.pipeline.vision.detect", "detect_blobs"),
    "estimate_grain_px": ("usvs.pipeline.vision.detect", "estimate_grain_px"),
    "Tracker": ("usvs.pipeline.vision.tracker", "Tracker"),
    "TrackerConfig": ("usvs.pipeline.vision.tracker", "TrackerConfig"),
    "LineRLS": ("usvs.control", "LineRLS"),
    "point_interaction": ("usvs.control", "point_interaction"),
    "stacked_interaction": ("usvs.control", "stacked_interaction"),
    "redundancy_law": ("usvs.control", "redundancy_law"),
    "theta_u": ("usvs.control", "theta_u"),
    "InstrumentPose": ("usvs.control.instrument", "InstrumentPose"),
    "instrument_crossings": ("usvs.control.instrument", "crossings"),
    "instrument_features": ("usvs.control.instrument", "features"),
    "instrument_feature_error": ("usvs.control.instrument", "feature_error"),
    "instrument_control_law": ("usvs.control.instrument", "control_law"),
    "Measurement": ("usvs.pipeline.servo.loop", "Measurement"),
    "StepRecord": ("usvs.pipeline.servo.probe", "StepRecord"),
    "InstrumentStep": ("usvs.pipeline.servo.instrument", "InstrumentStep"),
    "Prediction": ("usvs.pipeline.servo.loop", "Prediction"),
    "load_probe_scenario": ("usvs.pipeline.servo.probe", "load_probe_scenario"),
    "ProbeServo": ("usvs.pipeline.servo.probe", "ProbeServo"),
    "ProbeLoop": ("usvs.pipeline.servo.probe", "ProbeLoop"),
    "run_probe_servo": ("usvs.pipeline.servo.probe", "run_probe_servo"),
    "load_instrument_scenario": ("usvs.pipeline.servo.instrument", "load_instrument_scenario"),
    "InstrumentServo": ("usvs.pipeline.servo.instrument", "InstrumentServo"),
    "InstrumentLoop": ("usvs.pipeline.servo.instrument", "InstrumentLoop"),
    "run_instrument_servo": ("usvs.pipeline.servo.instrument", "run_instrument_servo"),
}

__all__ = ["__version__", *_API]
#: the three layers, importable as attributes too (``usvs.render`` after ``import usvs``)
_LAYERS = ("render", "control", "pipeline")


def __getattr__(name: str):
    """Load a public name on first use (PEP 562)."""
    if name in _LAYERS:
        return importlib.import_module(f"usvs.{name}")
    try:
        module, attr = _API[name]
    except KeyError:
        raise AttributeError(f"module 'usvs' has no attribute {name!r}") from None
    value = getattr(importlib.import_module(module), attr)
    globals()[name] = value
    return value


def __dir__():
    return sorted(__all__)


if TYPE_CHECKING:  # the same names for type checkers and IDEs
    from usvs.control import LineRLS, point_interaction, redundancy_law, stacked_interaction, theta_u
    from usvs.control.instrument import InstrumentPose
    from usvs.control.instrument import control_law as instrument_control_law
    from usvs.control.instrument import crossings as instrument_crossings
    from usvs.control.instrument import feature_error as instrument_feature_error
    from usvs.control.instrument import features as instrument_features
    from usvs.pipeline.servo.instrument import (InstrumentLoop, InstrumentServo, load_instrument_scenario,
                                                run_instrument_servo)
    from usvs.pipeline.servo.instrument import InstrumentStep
    from usvs.pipeline.servo.loop import Measurement, Prediction
    from usvs.pipeline.servo.probe import StepRecord
    from usvs.pipeline.servo.probe import ProbeLoop, ProbeServo, load_probe_scenario, run_probe_servo
    from usvs.pipeline.vision.detect import DetectorConfig, detect_blobs, estimate_grain_px
    from usvs.pipeline.vision.tracker import Tracker, TrackerConfig
    from usvs.render import Probe, Renderer, pose_from_rxyz_deg
    from usvs.render import load_scenario as load_scene
