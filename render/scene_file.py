"""The schema of a render scene file (``render/scenes/*.toml``): every table and field, with its
type, range and unit, and the bounds that keep one frame within memory and time.

The bounds are physical plausibility (a pixel between 1 um and 1 cm, a probe between 100 kHz and
100 MHz, ...) plus three costs estimated from the probe and the medium before anything is
allocated: the frame's pixels (:data:`MAX_FRAME_PIXELS`, raised by ``context={"max_frame_pixels":
N}``: ``usvs render --max-frame-pixels``), the beam grid's samples (the PSF sampled at its Nyquist
rate over the image: a PSF far smaller than the pixel makes it huge) and the scatterer cells one
frame visits (:data:`MAX_CELLS_PER_FRAME`: a thin slice or a dense medium makes them many).
"""
from __future__ import annotations

from dataclasses import fields
from typing import Literal

import numpy as np
from pydantic import ValidationInfo, field_validator, model_validator

from usvs.render.probe import FWHM_PER_SIGMA, Probe
from usvs.render.schema import FileModel, integer, number, vector

__all__ = ["SceneFile", "ProbeTable", "PeriodicMotionTable", "MAX_FRAME_PIXELS", "MAX_CELLS_PER_FRAME", "MAX_GRID_SAMPLES",
           "frame_costs", "LENGTH_LIMIT_M"]

#: pixels of one frame above which a scene is refused unless the limit is raised (about 170 MB of buffers)
MAX_FRAME_PIXELS = 2048 * 2048
#: beam-grid samples (24 bytes each over its four buffers): 240 MB
MAX_GRID_SAMPLES = 10_000_000
#: scatterer cells one frame visits: ~1 s per frame on 2 loaded cores (the default scenes visit ~3e5)
MAX_CELLS_PER_FRAME = 20_000_000
#: the world coordinates a scene may use (m)
LENGTH_LIMIT_M = 10.0
#: slab half thickness in elevation sigmas (as usvs.render.bmode) and the grid margin in PSF sigmas
_SLAB_SIGMA, _MARGIN_SIGMA = 2.0, 3.0

_P = {f.name: f.default for f in fields(Probe)}
Vec3 = vector(3, -LENGTH_LIMIT_M, LENGTH_LIMIT_M)
Angles3 = vector(3, -720.0, 720.0)


class ProbeTable(FileModel):
    """``[probe]``: the probe, the scanner's settings and the image format (``usvs.Probe``)."""

    geometry: Literal["linear", "convex"] = _P["geometry"]
    width_px: int = integer(8, 16384, doc="image columns", default=_P["width_px"])
    height_px: int = integer(8, 16384, doc="image rows", default=_P["height_px"])
    pixel_size_m: vector(2, 1e-6, 1e-2) = list(_P["pixel_size_m"])
    center_px: vector(2, -1e5, 1e5) | None = None
    center_frequency_hz: float = number(1e5, 1e8, default=_P["center_frequency_hz"])
    fractional_bandwidth: float = number(0.05, 1.5, doc="-6 dB bandwidth / centre frequency",
                                         default=_P["fractional_bandwidth"])
    f_number: float = number(0.5, 20.0, doc="lateral F-number (linear arrays)", default=_P["f_number"])
    aperture_m: float = number(1e-3, 0.2, doc="active aperture (convex arrays)", default=_P["aperture_m"])
    convex_radius_m: float = number(1e-3, 1.0, default=_P["convex_radius_m"])
    sector_deg: float = number(gt=0.0, lt=180.0, doc="sector opening (convex arrays)", default=_P["sector_deg"])
    elevation_fwhm_m: float = number(1e-5, 0.05, doc="slice thickness", default=_P["elevation_fwhm_m"])
    sound_speed_m_s: float = number(1000.0, 2000.0, default=_P["sound_speed_m_s"])
    tgc_db_cm_mhz: float = number(0.0, 5.0, default=_P["tgc_db_cm_mhz"])
    dynamic_range_db: float = number(10.0, 120.0, default=_P["dynamic_range_db"])
    gain_db: float = number(-100.0, 100.0, default=_P["gain_db"])
    noise_db: float = number(-200.0, 60.0, doc="noise rms vs the tissue speckle rms", default=_P["noise_db"])
    grid_step_sigma: float = number(0.25, 1.2, doc="beam-grid step in PSF sigmas", default=_P["grid_step_sigma"])


class RegionTable(FileModel):
    """``[[medium.regions]]``: an ellipsoid of another echogenicity (a blood pool)."""

    name: str = "region"
    center_m: Vec3
    semi_axes_m: vector(3, 1e-6, LENGTH_LIMIT_M)
    level_db: float = number(-100.0, 60.0, doc="relative to the tissue speckle")


class MediumTable(FileModel):
    """``[medium]``: water (anechoic) or tissue speckle."""

    kind: Literal["water", "tissue"] = "tissue"
    seed: int = integer(0, 2**31 - 1, default=0)
    scatterers_per_cell: float = number(0.01, 100.0, doc="per resolution cell", default=1.0)
    background_db: float = number(-100.0, 60.0, doc="tissue level (default 0)", default=0.0)
    attenuation_db_cm_mhz: float = number(0.0, 10.0, doc="default: the medium's", default=0.5)
    regions: list[RegionTable] = []


class LineTable(FileModel):
    """``[[strings.lines]]``: a string, a point on it and its direction (world)."""

    name: str | None = None
    point_m: Vec3 = [0.0, 0.0, 0.0]
    direction: vector(3, -1e3, 1e3) = [0.0, 0.0, 1.0]

    @field_validator("direction")
    @classmethod
    def _nonzero(cls, v):
        if not np.linalg.norm(v) > 0:
            raise ValueError("the direction is the zero vector")
        return v


class StringsTable(FileModel):
    """``[strings]``: the crossed-string phantom in its water tank."""

    diameter_m: float = number(gt=0.0, hi=0.05, default=3e-4)
    echo_db: float = number(-60.0, 100.0, default=30.0)
    tank_floor_z_m: float | None = number(-LENGTH_LIMIT_M, LENGTH_LIMIT_M, doc="water only; omit for none",
                                          default=None)
    lines: list[LineTable] = []


class InstrumentTable(FileModel):
    """``[instrument]``: the two-jaw instrument through its trocar (Vitrani et al. 2007, eq. 1)."""

    trocar_m: Vec3 = [0.0, -0.02, 0.05]
    euler_zxy_deg: Angles3 = [0.0, 180.0, 0.0]
    depth_m: float = number(gt=0.0, hi=1.0, default=0.06)
    half_opening_deg: float = number(gt=0.0, lt=90.0, default=15.0)
    jaw_length_m: float = number(gt=0.0, hi=0.2, default=0.015)
    jaw_diameter_m: float = number(gt=0.0, hi=0.02, default=1e-3)
    shaft_diameter_m: float = number(gt=0.0, hi=0.05, default=5e-3)
    echo_db: float = number(-60.0, 100.0, default=32.0)


class PoseTable(FileModel):
    """``[pose]``, a waypoint: ``^0T_s`` as a translation (m) and ViSP Rxyz angles (deg)."""

    translation_m: Vec3 | None = None
    rxyz_deg: Angles3 = [0.0, 0.0, 0.0]


class PeriodicMotionTable(FileModel):
    """The fields of a periodic motion (``usvs.render.Motion``): heart beat and breathing.

    Attributes
    ----------
    cardiac_hz, respiration_hz : float
        f_c in [0, 20] and f_r in [0, 5] (Hz).
    cardiac_amplitude_m, respiration_amplitude_m : list of 3 float
        Displacement amplitudes in the probe frame (m): each entry within 0.1 (cardiac), 0.2 m.
    cardiac_rotation_deg : list of 3 float
        Rotation-vector amplitude (deg), each within 90.
    """

    cardiac_hz: float = number(0.0, 20.0, default=1.2)
    cardiac_amplitude_m: vector(3, -0.1, 0.1) = [0.002, 0.003, 0.001]
    cardiac_rotation_deg: vector(3, -90.0, 90.0) = [0.0, 0.0, 1.0]
    respiration_hz: float = number(0.0, 5.0, default=0.25)
    respiration_amplitude_m: vector(3, -0.2, 0.2) = [0.0, 0.004, 0.0]


class MotionTable(PeriodicMotionTable):
    """``[motion]``: static, a path through waypoints, or periodic (beating heart)."""

    kind: Literal["static", "path", "periodic"] = "static"
    frame_rate_hz: float = number(gt=0.0, hi=10000.0, default=20.0)
    frames_per_segment: int = integer(1, 1_000_000, default=30)
    waypoints: list[PoseTable] = []


class SceneFile(FileModel):
    """A render scene file: ``[probe]``, ``[medium]``, ``[strings]`` or ``[instrument]``,
    ``[pose]``, ``[motion]``."""

    probe: ProbeTable = ProbeTable()
    medium: MediumTable = MediumTable()
    strings: StringsTable | None = None
    instrument: InstrumentTable | None = None
    pose: PoseTable = PoseTable()
    motion: MotionTable = MotionTable()

    @model_validator(mode="after")
    def _one_scene_within_limits(self, info: ValidationInfo):
        if (self.strings is None) == (self.instrument is None):
            raise ValueError("give either a [strings] or an [instrument] table" if self.strings is None
                             else "give either [strings] or [instrument], not both")
        limit = int((info.context or {}).get("max_frame_pixels", MAX_FRAME_PIXELS))
        check_frame_costs(self.probe, self.medium.scatterers_per_cell if self.medium.kind == "tissue" else 0.0,
                          limit)
        return self


def frame_costs(probe: ProbeTable, scatterers_per_cell: float) -> dict:
    """What one frame of ``probe`` costs before it is rendered.

    Parameters
    ----------
    probe : ProbeTable
    scatterers_per_cell : float
        The medium's density per resolution cell; 0 without scatterers (water).

    Returns
    -------
    dict
        ``pixels``, ``grid_samples`` (the beam grid, as ``Renderer._build_beam_grid``) and ``cells``
        (scatterer cells in the slab, as ``Renderer.__init__``; 0 without scatterers).
    """
    p = Probe(**probe.model_dump(exclude_none=True))
    sig_ax = p.axial_fwhm_m / FWHM_PER_SIGMA
    x0, x1, y0, y1 = p.extent_m
    if p.geometry == "linear":
        sig_lat = p.lateral_fwhm_m / FWHM_PER_SIGMA
        cols = (x1 - x0 + 2 * _MARGIN_SIGMA * sig_lat) / (p.grid_step_sigma * sig_lat)
        rows = (y1 - y0 + 2 * _MARGIN_SIGMA * sig_ax) / (p.grid_step_sigma * sig_ax)
    else:
        sig_th = p.angular_fwhm_rad / FWHM_PER_SIGMA
        r_max = np.max(np.hypot([x0, x1, x0, x1], np.array([y0, y0, y1, y1]) - p.apex_y_m))
        cols = (np.deg2rad(p.sector_deg) + 2 * _MARGIN_SIGMA * sig_th) / (p.grid_step_sigma * sig_th)
        rows = (r_max - p.convex_radius_m + 2 * _MARGIN_SIGMA * sig_ax) / (p.grid_step_sigma * sig_ax)
    cells = 0.0
    if scatterers_per_cell > 0:
        cell = (p.axial_fwhm_m * p.lateral_fwhm_m * p.elevation_fwhm_m / scatterers_per_cell) ** (1.0 / 3.0)
        thickness = 2 * _SLAB_SIGMA * p.sigma_elevation_m + 2 * cell
        cells = (x1 - x0 + 2 * cell) * (y1 - y0 + 2 * cell) * thickness / cell**3
    return {"pixels": p.width_px * p.height_px, "grid_samples": float(rows * cols), "cells": float(cells)}


def check_frame_costs(probe: ProbeTable, scatterers_per_cell: float, max_pixels: int = MAX_FRAME_PIXELS):
    """ValueError naming the field to change when a frame of ``probe`` exceeds a limit."""
    c = frame_costs(probe, scatterers_per_cell)
    if c["pixels"] > max_pixels:
        raise ValueError(f"probe.width_px x height_px = {probe.width_px} x {probe.height_px}: {c['pixels']} pixels, "
                         f"more than the {max_pixels} allowed (raise it with --max-frame-pixels)")
    if c["grid_samples"] > MAX_GRID_SAMPLES:
        raise ValueError(f"probe: the PSF is too small for the image (pixel_size_m {probe.pixel_size_m}, "
                         f"f_number {probe.f_number}, center_frequency_hz {probe.center_frequency_hz:g}): the "
                         f"beam grid would have {c['grid_samples']:.3g} samples (allowed: <= {MAX_GRID_SAMPLES:.3g})")
    if c["cells"] > MAX_CELLS_PER_FRAME:
        raise ValueError(f"medium.scatterers_per_cell = {scatterers_per_cell:g} with probe.elevation_fwhm_m = "
                         f"{probe.elevation_fwhm_m:g}: a frame would visit {c['cells']:.3g} scatterer cells "
                         f"(allowed: <= {MAX_CELLS_PER_FRAME:.3g}; fewer scatterers or a thicker slice)")
