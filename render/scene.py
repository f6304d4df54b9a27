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
    """An ellipsoid of different echogenicity (e.g. a blood pool), world frame F_0.

    Parameters
    ----------
    center_m : (float, float, float)
        Centre (m, F_0).
    semi_axes_m : (float, float, float)
        Semi-axes along F_0's axes (m, > 0).
    level_db : float
        Scatterer level relative to the background (dB).
    name : str, optional

    Raises
    ------
    ValueError
        A centre or semi-axes not 3 finite numbers, or a semi-axis <= 0.
    """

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

    Parameters
    ----------
    name : str, optional
        ``tissue``, ``water`` or the scene file's name.
    background_db : float or None, optional
        Scatterer level relative to tissue speckle (0 dB); None: no scatterers at all (clean water).
    attenuation_db_cm_mhz : float, optional
        One-way attenuation slope (dB/cm/MHz).
    regions : tuple of Region, optional
        Ellipsoids of other echogenicity.
    scatterers_per_cell : float, optional
        Scatterer density per resolution cell (axial x lateral x elevation FWHM).
    seed : int, optional
        Seed of the world-fixed scatterer field.
    """

    name: str = "tissue"
    background_db: float | None = 0.0
    attenuation_db_cm_mhz: float = 0.5
    regions: tuple[Region, ...] = ()
    scatterers_per_cell: float = 4.0  # per resolution cell (axial x lateral x elevation FWHM)
    seed: int = 0


def water(seed: int = 0) -> Medium:
    """A degassed water tank: anechoic (what is seen is the noise floor and the tank's echoes),
    negligible attenuation (0.0022 dB/cm/MHz).

    Parameters
    ----------
    seed : int, optional
        Scatterer field seed (no scatterers: it seeds nothing visible).

    Returns
    -------
    Medium
    """
    return Medium("water", background_db=None, attenuation_db_cm_mhz=0.0022, seed=seed)


def tissue(seed: int = 0, regions: tuple[Region, ...] = ()) -> Medium:
    """Tissue-mimicking background (fully developed speckle), 0.5 dB/cm/MHz.

    Parameters
    ----------
    seed : int, optional
        Seed of the scatterer field.
    regions : tuple of Region, optional
        Ellipsoids of other echogenicity.

    Returns
    -------
    Medium
    """
    return Medium("tissue", background_db=0.0, attenuation_db_cm_mhz=0.5, regions=tuple(regions), seed=seed)


@dataclass(frozen=True)
class Reflector:
    """A strong line reflector (string or metal jaw) imaged through the PSF.

    Parameters
    ----------
    line : Line
        Its axis (F_0, m).
    kind : str, optional
        ``string``, ``jaw`` or ``shaft``.
    echo_db : float, optional
        Peak echo of the line crossing the plane at right angles, relative to the tissue speckle rms (dB).
    diameter_m : float, optional
        Its diameter (m).
    metal : bool, optional
        Adds a reverberation tail and an acoustic shadow below it.
    reverb_spacing_m, reverb_decay_db, reverb_count : float, float, int, optional
        The tail: an echo every ``reverb_spacing_m`` (m) below it, each ``reverb_decay_db`` (dB)
        weaker, ``reverb_count`` of them.
    shadow_db : float, optional
        The shadow's level below it (dB).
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
        """The line's name (ground truth, recordings)."""
        return self.line.name


@dataclass(frozen=True)
class PlaneReflector:
    """A flat specular interface (tank floor), world frame F_0.

    Parameters
    ----------
    point_m : (float, float, float)
        A point on it (m, F_0).
    normal : (float, float, float)
        Its normal (F_0).
    echo_db : float, optional
        Echo level (dB, relative to the tissue speckle rms).
    name : str, optional
    """

    point_m: tuple[float, float, float]
    normal: tuple[float, float, float]
    echo_db: float = 25.0
    name: str = "tank_floor"


@dataclass(frozen=True)
class Scene:
    """A medium plus reflectors, in the world frame F_0.

    Parameters
    ----------
    kind : str
        Names the scene for ground truth and recordings (``strings``, ``instrument``, a file's).
    medium : Medium
    reflectors : tuple of Reflector, optional
    planes : tuple of PlaneReflector, optional
    instrument : Instrument, optional
        The instrument its jaw and shaft reflectors come from, if any.
    """

    kind: str
    medium: Medium
    reflectors: tuple[Reflector, ...] = ()
    planes: tuple[PlaneReflector, ...] = ()
    instrument: "Instrument | None" = None


def string_phantom(lines=None, medium: Medium | None = None, diameter_m: float = 3e-4,
                   echo_db: float = 30.0, tank_floor_z_m: float | None = -0.15) -> Scene:
    """Crossed-string phantom (Krupa & Chaumette 2006, section 4) in a water tank.

    Parameters
    ----------
    lines : sequence of Line, optional
        The strings (F_0, m); default two lines through the world origin along x and y.
    medium : Medium, optional
        Default :func:`water`.
    diameter_m : float, optional
        String diameter (m).
    echo_db : float, optional
        String echo (dB).
    tank_floor_z_m : float or None, optional
        The tank floor is the plane z = ``tank_floor_z_m`` (m, F_0); None: no floor.

    Returns
    -------
    Scene

    Raises
    ------
    ValueError
        If ``diameter_m <= 0``.
    """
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

    Jaws start at the apex I with directions ``^It_i = [(-1)^i sin(phi), 0, cos(phi)]`` (i = 1, 2).

    Parameters
    ----------
    trocar_m : (float, float, float)
        The fulcrum point T (m, world F_0).
    wRi : ndarray, shape (3, 3)
        Orientation of the instrument frame F_I in F_0 (k_I along the shaft, towards the tip).
    depth_m : float, optional
        d, the distance from T to the jaw apex I (m, > 0).
    half_opening_deg : float, optional
        phi, the jaws' half opening (deg, in (0, 90)).
    jaw_length_m, jaw_diameter_m, shaft_diameter_m : float, optional
        (m).
    echo_db : float, optional
        Echo of the metal (dB).

    Raises
    ------
    ValueError
        A trocar not 3 finite numbers, ``wRi`` not a rotation, or a depth or opening out of range.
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
        """World directions of jaws 1 and 2: ``wRi @ [(-1)^i sin phi, 0, cos phi]``.

        Returns
        -------
        ndarray, shape (2, 3)
            Unit directions in F_0.
        """
        phi = np.deg2rad(self.half_opening_deg)
        t = np.array([[-np.sin(phi), 0.0, np.cos(phi)], [np.sin(phi), 0.0, np.cos(phi)]])
        return t @ self.wRi.T

    def reflectors(self) -> tuple[Reflector, ...]:
        """The jaws (segments from the apex) and the shaft (from T to the apex) as metal reflectors.

        Returns
        -------
        tuple of Reflector
            ``(jaw1, jaw2, shaft)``.
        """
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
        """The same instrument inserted to another depth.

        Parameters
        ----------
        depth_m : float
            d (m).

        Returns
        -------
        Instrument
        """
        return Instrument(self.trocar_m, self.wRi, depth_m, self.half_opening_deg, self.jaw_length_m,
                          self.jaw_diameter_m, self.shaft_diameter_m, self.echo_db)


def instrument_scene(instrument: Instrument, medium: Medium | None = None) -> Scene:
    """The instrument in a medium.

    Parameters
    ----------
    instrument : Instrument
    medium : Medium, optional
        Default: heart-wall tissue speckle with a dark blood pool (-28 dB, 2 cm semi-axes) beyond the apex.

    Returns
    -------
    Scene
    """
    if medium is None:
        pool = Region(tuple(instrument.tip_m + 0.01 * instrument.wRi[:, 2]), (0.02, 0.02, 0.02), -28.0, "blood_pool")
        medium = tissue(regions=(pool,))
    return Scene("instrument", medium, instrument.reflectors(), (), instrument)
