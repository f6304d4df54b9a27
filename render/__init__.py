"""usvs.render: the world.  Geometry of phantoms, instruments and probe, and B-mode image formation.

It knows nothing of tracking or control; every frame comes with its ground truth.
"""
from usvs.render.geometry import (Crossing, Line, intersect_line_plane, metric_from_pixel, pixel_from_metric,
                       pose_from_rxyz_deg, rotation_from_rxyz_deg, rotation_from_zxy_deg,
                       rxyz_deg_from_rotation)
from usvs.render.probe import Probe
from usvs.render.scene import (Instrument, Medium, PlaneReflector, Reflector, Region, Scene, instrument_scene,
                    string_phantom, tissue, water)
from usvs.render.bmode import Frame, Renderer, TruthPoint
from usvs.render.motion import Motion
from usvs.render.presets import Scenario, load_scenario

__all__ = [
    "Crossing", "Line", "intersect_line_plane", "metric_from_pixel", "pixel_from_metric",
    "pose_from_rxyz_deg", "rotation_from_rxyz_deg", "rxyz_deg_from_rotation", "Probe", "Instrument",
    "Medium", "PlaneReflector", "Reflector", "Region", "Scene", "instrument_scene", "string_phantom",
    "tissue", "water", "Frame", "Renderer", "TruthPoint", "Motion", "Scenario",
    "load_scenario", "rotation_from_zxy_deg",
]
