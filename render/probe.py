"""Physical model of the ultrasound probe and scanner: resolution, beam geometry, image format.

All lengths in metres, frequencies in Hz, unless a name says otherwise.  The two-way (pulse-echo)
point-spread function is modelled as a separable Gaussian:
- axial FWHM ``c * 0.8825 / (2 B)`` with B the -6 dB bandwidth (Gaussian pulse, time-bandwidth
  product 4 ln2 / pi);
- lateral FWHM ``lambda * F#`` for a linear array with dynamic focusing (constant F-number), or an
  angular FWHM ``lambda / aperture`` for a convex array (fixed aperture: the lateral width in mm
  grows with depth);
- elevation FWHM ``elevation_fwhm_m`` (the slice thickness set by the elevation lens).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numpy as np

__all__ = ["Probe", "FWHM_PER_SIGMA"]

FWHM_PER_SIGMA = 2.0 * np.sqrt(2.0 * np.log(2.0))
_TIME_BANDWIDTH = 4.0 * np.log(2.0) / np.pi


@dataclass(frozen=True)
class Probe:
    """Probe, scanner settings and image format.

    The image frame F_s has its origin at ``center_px`` (default the image centre, Krupa & Chaumette
    2006 eq. 6); the transducer face is the top row of the image (linear) or an arc of radius
    ``convex_radius_m`` above it whose apex lies on the image's vertical centre line (convex).

    Attributes
    ----------
    geometry : str
        ``linear`` or ``convex``.
    width_px, height_px : int
        The image (columns, rows).
    pixel_size_m : tuple of float
        ``(S_x, S_y)`` (m per pixel).
    center_px : tuple of float or None
        The image point of F_s's origin (px; None: the image centre).
    center_frequency_hz, f_number, elevation_fwhm_m, gain_db, ...
        The scanner and beam: every field below, with its unit in its name.
    """

    geometry: str = "linear"  # "linear" or "convex"
    width_px: int = 720
    height_px: int = 576
    pixel_size_m: tuple[float, float] = (0.0005, 0.0005)  # (S_x, S_y)
    center_px: tuple[float, float] | None = None  # (x_c, y_c); None = (width/2, height/2)
    center_frequency_hz: float = 2.5e6
    fractional_bandwidth: float = 0.5  # -6 dB bandwidth / centre frequency
    f_number: float = 3.0  # lateral, linear arrays
    aperture_m: float = 0.04  # convex arrays: active aperture, sets the angular resolution
    convex_radius_m: float = 0.05  # convex arrays: radius of curvature of the face
    sector_deg: float = 60.0  # convex arrays: opening angle of the sector
    elevation_fwhm_m: float = 4e-3
    sound_speed_m_s: float = 1540.0
    tgc_db_cm_mhz: float = 0.5  # time-gain compensation slope (two-way dB per cm per MHz / 2)
    dynamic_range_db: float = 60.0
    gain_db: float = 0.0  # tissue speckle mean maps to (1 - 20/DR) of full scale at 0 dB
    noise_db: float = -90.0  # electronic noise rms relative to the unattenuated tissue speckle rms, before TGC
    grid_step_sigma: float = 1.2  # beam-grid sample step in units of the PSF sigma (<= 1.2)

    def __post_init__(self):
        if self.geometry not in ("linear", "convex"):
            raise ValueError(f"probe.geometry: must be 'linear' or 'convex', got {self.geometry!r}")
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in ("geometry", "center_px", "pixel_size_m"):
                continue
            if not np.isfinite(v):
                raise ValueError(f"probe.{f.name}: not a finite number: {v}")
        for name in ("width_px", "height_px"):
            if int(getattr(self, name)) < 8:
                raise ValueError(f"probe.{name}: must be at least 8, got {getattr(self, name)}")
        positive = ("center_frequency_hz", "fractional_bandwidth", "f_number", "aperture_m",
                    "convex_radius_m", "sector_deg", "elevation_fwhm_m", "sound_speed_m_s",
                    "dynamic_range_db", "grid_step_sigma")
        for name in positive:
            if getattr(self, name) <= 0:
                raise ValueError(f"probe.{name}: must be > 0, got {getattr(self, name)}")
        if not 0.05 <= self.fractional_bandwidth <= 1.5:
            raise ValueError(f"probe.fractional_bandwidth: must be in [0.05, 1.5], got {self.fractional_bandwidth}")
        if self.grid_step_sigma > 1.2:
            raise ValueError(f"probe.grid_step_sigma: must be <= 1.2 (Nyquist), got {self.grid_step_sigma}")
        sx, sy = (float(v) for v in self.pixel_size_m)
        if not (sx > 0 and sy > 0 and np.isfinite(sx) and np.isfinite(sy)):
            raise ValueError(f"probe.pixel_size_m: must be two positive numbers, got {self.pixel_size_m}")
        object.__setattr__(self, "pixel_size_m", (sx, sy))
        object.__setattr__(self, "width_px", int(self.width_px))
        object.__setattr__(self, "height_px", int(self.height_px))
        if self.center_px is None:
            object.__setattr__(self, "center_px", (self.width_px / 2.0, self.height_px / 2.0))
        else:
            cx, cy = (float(v) for v in self.center_px)
            object.__setattr__(self, "center_px", (cx, cy))

    # --- derived quantities -------------------------------------------------------------------
    @property
    def wavelength_m(self) -> float:
        return self.sound_speed_m_s / self.center_frequency_hz

    @property
    def axial_fwhm_m(self) -> float:
        """Two-way axial resolution: FWHM of the echo envelope in depth (m)."""
        bandwidth = self.fractional_bandwidth * self.center_frequency_hz
        return self.sound_speed_m_s * _TIME_BANDWIDTH / (2.0 * bandwidth)

    @property
    def lateral_fwhm_m(self) -> float:
        """Two-way lateral resolution (m); for a convex probe, at the depth of the image centre."""
        if self.geometry == "linear":
            return self.wavelength_m * self.f_number
        return self.angular_fwhm_rad * (self.apex_to_center_m)

    @property
    def angular_fwhm_rad(self) -> float:
        """Convex probe: two-way angular resolution ``lambda / aperture`` (rad)."""
        return self.wavelength_m / self.aperture_m

    @property
    def sigma_elevation_m(self) -> float:
        return self.elevation_fwhm_m / FWHM_PER_SIGMA

    @property
    def top_y_m(self) -> float:
        """Probe-frame y of the top image row (the transducer face of a linear probe)."""
        return (-0.5 - self.center_px[1]) * self.pixel_size_m[1]

    @property
    def extent_m(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the image area in F_s, pixel edges included (m)."""
        sx, sy = self.pixel_size_m
        cx, cy = self.center_px
        return ((-0.5 - cx) * sx, (self.width_px - 0.5 - cx) * sx, (-0.5 - cy) * sy, (self.height_px - 0.5 - cy) * sy)

    @property
    def apex_y_m(self) -> float:
        """Probe-frame y of the range origin: the transducer face (linear) or the arc's apex (convex)."""
        if self.geometry == "linear":
            return self.top_y_m
        return self.top_y_m - self.convex_radius_m

    @property
    def apex_to_center_m(self) -> float:
        return -self.apex_y_m

    @property
    def depth_m(self) -> float:
        """Imaged depth below the transducer face (m)."""
        return self.height_px * self.pixel_size_m[1]

    def in_field_of_view(self, x_m, y_m) -> np.ndarray:
        """Where probe-plane points lie inside the imaged region (rectangle or sector).

        Parameters
        ----------
        x_m, y_m : array_like
            Points ``(x, y)`` in the image plane of F_s (m), broadcast together.

        Returns
        -------
        ndarray of bool
            True inside, with the broadcast shape.
        """
        x = np.asarray(x_m, dtype=np.float64)
        y = np.asarray(y_m, dtype=np.float64)
        x0, x1, y0, y1 = self.extent_m
        inside = (x >= x0) & (x < x1) & (y >= y0) & (y < y1)
        if self.geometry == "convex":
            dy = y - self.apex_y_m
            r = np.hypot(x, dy)
            ang = np.arctan2(x, dy)
            inside &= (r >= self.convex_radius_m) & (np.abs(ang) <= np.deg2rad(self.sector_deg) / 2.0)
        return inside

    def to_dict(self) -> dict:
        """The fields as a JSON-ready dict (``pixel_size_m`` and ``center_px`` as lists).

        Returns
        -------
        dict
        """
        d = asdict(self)
        d["pixel_size_m"] = list(self.pixel_size_m)
        d["center_px"] = list(self.center_px)
        return d

    def resolution_summary(self) -> dict:
        """The wavelength and the three two-way FWHM resolutions.

        Returns
        -------
        dict
            ``wavelength_m``, ``axial_fwhm_m``, ``lateral_fwhm_m``, ``elevation_fwhm_m`` (m).
        """
        return {
            "wavelength_m": self.wavelength_m,
            "axial_fwhm_m": self.axial_fwhm_m,
            "lateral_fwhm_m": self.lateral_fwhm_m,
            "elevation_fwhm_m": self.elevation_fwhm_m,
        }
