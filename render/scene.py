"""What the probe looks at: media (water tank, tissue), strings, planes and the two-jaw instrument.

Everything here is in the world frame F_0 (metres).  A scene is a medium plus a list of reflectors;
the renderer (``usvs.render.bmode``) images them through one point-spread function.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from usvs.render.geometry import Line, check_vector

__all__ = ["Region", "Medium", "Reflector", "PlaneReflector", "Scene", "water", "tissue",
           "string_phantom", "Instrument", "instrument_scene"]


@dataclass(frozen=True)
class Region:
    """An ellipsoid of different echogenicity (e.g. a blood pool): centre and semi-axes (m), level (dB)."""

    center_m: tuple[float, float, float]
    semi_axes_m: tuple[float, float, float]
    level_db: float
    name: str = "region"

    def __post_init__(self):
        check_vector(self.center_m, 3, f"region '{self.name}' center_m")
        axes = check_vector(self.semi_axes_m, 3, f"region '{self.name}' semi_axes_m")
        if np.any(axes <= 0):
            raise ValueError(f"region '{self.name}' semi_axes_m: must be > 0, got {axes.tolist()}")


@dataclass(frozen=True)
class Medium:
    """Propagation medium and background scatterers.

    ``background_db`` is the scatterer level relative to tissue speckle (0 dB); ``None`` means no
    scatterers at all (clean water).  ``attenuation_db_cm_mhz`` is the one-way attenuation slope.
    """

    name: str = "tissue"
    background_db: float | None = 0.0
    attenuation_db_cm_mhz: float = 0.5
    regions: tuple[Region, ...] = ()
    scatterers_per_cell: float = 4.0  # per resolution cell (axial x lateral x elevation FWHM)
    seed: int = 0


def water(seed: int = 0) -> Medium:
    """A degassed water tank: anechoic (what is seen is the noise floor and the tank's echoes),
    negligible attenuation."""
    return Medium("water", background_db=None, attenuation_db_cm_mhz=0.0022, seed=seed)


def tissue(seed: int = 0, regions: tuple[Region, ...] = ()) -> Medium:
    """Tissue-mimicking background (fully developed speckle), 0.5 dB/cm/MHz."""
    return Medium("tissue", background_db=0.0, attenuation_db_cm_mhz=0.5, regions=tuple(regions), seed=seed)


@dataclass(frozen=True)
class Reflector:
    """A strong line reflector (string or metal jaw) imaged through the PSF.

    ``echo_db``: peak echo of the line crossing the plane at right angles, relative to the tissue
    speckle rms.  Metal (``metal=True``) adds a reverberation tail (echoes every
    ``reverb_spacing_m`` below it, each ``reverb_decay_db`` weaker) and an acoustic shadow
    (``shadow_db``) below it.
    """

    line: Line
    kind: str = "string"  # "string" | "jaw" | "shaft"
    echo_db: float = 30.0
    diameter_m: float = 3e-4
    metal: bool = False
    reverb_spacing_m: float = 3e-4
    reverb_decay_db: float = 2.0
    reverb_count: int = 14
    shadow_db: float = -18.0

    @property
    def name(self) -> str:
        return self.line.name


@dataclass(frozen=True)
class PlaneReflector:
    """A flat specular interface (tank floor): point on it and normal (world, m), echo level (dB)."""

    point_m: tuple[float, float, float]
    normal: tuple[float, float, float]
    echo_db: float = 25.0
    name: str = "tank_floor"


@dataclass(frozen=True)
class Scene:
    """A medium plus reflectors; ``kind`` names the scene for ground truth and recordings."""

    kind: str
    medium: Medium
    reflectors: tuple[Reflector, ...] = ()
    planes: tuple[PlaneReflector, ...] = ()
    instrument: "Instrument | None" = None


def string_phantom(lines=None, medium: Medium | None = None, diameter_m: float = 3e-4,
                   echo_db: float = 30.0, tank_floor_z_m: float | None = -0.15) -> Scene:
    """Crossed-string phantom (Krupa & Chaumette 2006, section 4): default two lines through the
    world origin along x and y, in a water tank whose floor is the plane z = ``tank_floor_z_m``."""
    if lines is None:
        lines = (Line((0, 0, 0), (1, 0, 0), "string1"), Line((0, 0, 0), (0, 1, 0), "string2"))
    if diameter_m <= 0:
        raise ValueError(f"string diameter_m: must be > 0, got {diameter_m}")
    medium = water() if medium is None else medium
    refl = tuple(Reflector(ln, "string", echo_db, diameter_m) for ln in lines)
    planes = () if tank_floor_z_m is None else (PlaneReflector((0, 0, tank_floor_z_m), (0, 0, 1)),)
    return Scene("strings", medium, refl, planes)


@dataclass(frozen=True)
class Instrument:
    """Two-jaw instrument through a trocar (Vitrani et al. 2007, section II, eq. 1).

    ``trocar_m``: fulcrum point T (world); ``wRi``: orientation of the instrument frame F_I
    (k_I along the shaft, towards the tip); ``depth_m``: d, distance from T to the jaw apex I;
    jaws start at I with directions ``^It_i = [(-1)^i sin(phi), 0, cos(phi)]`` (i = 1, 2).
    """

    trocar_m: tuple[float, float, float]
    wRi: np.ndarray
    depth_m: float = 0.06
    half_opening_deg: float = 15.0  # phi
    jaw_length_m: float = 0.015
    jaw_diameter_m: float = 1.0e-3
    shaft_diameter_m: float = 5e-3
    echo_db: float = 32.0

    def __post_init__(self):
        check_vector(self.trocar_m, 3, "instrument trocar_m")
        r = np.asarray(self.wRi, dtype=np.float64)
        if r.shape != (3, 3) or not np.allclose(r @ r.T, np.eye(3), atol=1e-6):
            raise ValueError("instrument wRi: must be a 3x3 rotation matrix")
        object.__setattr__(self, "wRi", r)
        if not self.depth_m > 0:
            raise ValueError(f"instrument depth_m: must be > 0, got {self.depth_m}")
        if not 0 < self.half_opening_deg < 90:
            raise ValueError(f"instrument half_opening_deg: must be in (0, 90), got {self.half_opening_deg}")

    @property
    def tip_m(self) -> np.ndarray:
        """Jaw apex I = T + d k_I (world, m)."""
        return np.asarray(self.trocar_m, dtype=np.float64) + self.depth_m * self.wRi[:, 2]

    def jaw_directions(self) -> np.ndarray:
        """(2, 3) world directions of jaws 1 and 2: ``wRi @ [(-1)^i sin phi, 0, cos phi]``."""
        phi = np.deg2rad(self.half_opening_deg)
        t = np.array([[-np.sin(phi), 0.0, np.cos(phi)], [np.sin(phi), 0.0, np.cos(phi)]])
        return t @ self.wRi.T

    def reflectors(self) -> tuple[Reflector, ...]:
        tip = self.tip_m
        jaws = tuple(
            Reflector(Line(tip, u, f"jaw{i + 1}", self.jaw_length_m), "jaw", self.echo_db,
                      self.jaw_diameter_m, metal=True)
            for i, u in enumerate(self.jaw_directions())
        )
        shaft = Reflector(Line(self.trocar_m, self.wRi[:, 2], "shaft", self.depth_m), "shaft",
                          self.echo_db, self.shaft_diameter_m, metal=True)
        return jaws + (shaft,)

    def with_depth(self, depth_m: float) -> "Instrument":
        return Instrument(self.trocar_m, self.wRi, depth_m, self.half_opening_deg, self.jaw_length_m,
                          self.jaw_diameter_m, self.shaft_diameter_m, self.echo_db)


def instrument_scene(instrument: Instrument, medium: Medium | None = None) -> Scene:
    """The instrument in a medium (default: heart-wall tissue speckle with a dark blood pool)."""
    if medium is None:
        pool = Region(tuple(instrument.tip_m + 0.01 * instrument.wRi[:, 2]), (0.02, 0.02, 0.02), -28.0, "blood_pool")
        medium = tissue(regions=(pool,))
    return Scene("instrument", medium, instrument.reflectors(), (), instrument)
