"""B-mode image formation: world-fixed speckle + reflectors -> PSF -> gains -> envelope -> log -> scan conversion.

One frame (``Renderer.render``):
1. every scatterer of the elevation slab is splatted, with its elevation weight and carrier phase,
   onto the *beam grid* (rows: range, columns: beam lines) sampled at the PSF's Nyquist rate, not
   at the output pixel size (``usvs.render.speckle``);
2. the in-plane PSF is applied by separable Gaussian filtering (``psf_filter``) to the complex echo, the
   local scatterer energy with the squared kernel, and the speckle is normalised by it (fully
   developed at any scatterer density);
3. the echo is resampled to the output pixels (bilinear; scan conversion for a convex probe);
   strings, jaws and the tank floor are added there through the same Gaussian PSF, evaluated at
   each pixel (``usvs.render.echoes.add_point_echoes``), with comet tails and acoustic shadows;
4. attenuation, electronic noise and time-gain compensation per pixel, envelope ``|echo|``, log
   compression over ``dynamic_range_db`` by table, 8-bit output.
The ground truth (true sub-pixel crossing of every line with the plane, Krupa & Chaumette 2006
eqs. 1-4 and 6) comes with every frame.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from usvs.render.geometry import intersect_lines_plane, pixel_from_metric
from usvs.render.probe import FWHM_PER_SIGMA, Probe
from usvs.render.scene import Reflector, Scene
from usvs.render.echoes import (EchoPoints, EchoTails, EchoView, ReflectorLines, add_point_echoes, beam_direction,
                                echo_box, echo_windows, line_echo_points, mean_range_phase)
from usvs.render.imaging import BModeOutput, PixelGains, PixelMaps, form_bmode, form_bmode_linear, psf_filter
from usvs.render.slab import SlabCells, slab_cells
from usvs.render.speckle import BeamGrid, ScattererField, splat_scatterers
from usvs.render.bmode_setup import RendererSetup

__all__ = ["Renderer", "Frame", "TruthPoint"]

#: echo points are imaged this many PSF sigmas around them (beyond it the PSF is under the display's
#: dynamic range: a 6-sigma window moved 1-2 pixels by one grey level in the default string scenes)
_ECHO_WINDOW_SIGMA = 3.2
_REFLECTOR_MARGIN_M = 0.005  # reflectors are followed this far beyond the image area (their PSF tails)
#: samples (grid or pixels) the per-row kernels go through per call (about 30 ms on 2 cores), so
#: that a signal (Ctrl-C, SIGTERM) is raised between calls within a fraction of a second
PART_SAMPLES = 1 << 22


def _row_parts(rows: int, cols: int):
    """Row ranges ``(r0, r1)`` of at most :data:`PART_SAMPLES` samples (one row at least) covering
    ``0 .. rows - 1``, for the kernels that take a row range (``psf_filter``, ``form_bmode``)."""
    step = max(1, PART_SAMPLES // max(cols, 1))
    return [(r0, min(r0 + step, rows)) for r0 in range(0, rows, step)]


#: the stages of a frame that :meth:`Renderer.render` times (``Renderer.stage_seconds``)
STAGES = ("splat", "psf_filter", "ground_truth", "reflectors", "per_pixel")
#: speckle slab |z_s| < this many sigma_el: beyond it lies 0.5 % of the elevation energy (1 - erf 2)
_SPECKLE_SLAB_SIGMA = 2.0
#: reflectors are followed further, to this many sigma_el, as they fade out of the slab
_REFLECTOR_SLAB_SIGMA = 3.0
#: a flat interface (tank floor) is sampled at cuts at this many elevations across the reflector slab
_PLANE_CUTS = 7
#: ... along its line at this many lateral PSF sigmas (a continuous line: under one suffices) ...
_PLANE_STEP_SIGMA = 0.8
#: ... at most this far apart (m)
_PLANE_MAX_STEP_M = 2e-3
#: a flat interface's echo per sample: its level times the sample's elevation and lateral extent
#: over the axial PSF sigma, over this (the floor's brightness, as set when it was introduced)
_PLANE_ECHO_DIVISOR = 2.5
#: a smooth floor echoes where it faces the beam: |cos(incidence)| to this power
_SPECULAR_POWER = 4
#: an acoustic shadow spans this many half widths (half the reflector plus half the lateral FWHM)
#: either side of the crossing, its edges a super-Gaussian of this power
_SHADOW_HALF_WIDTHS = 3
_SHADOW_EDGE_POWER = 4


@dataclass(frozen=True)
class TruthPoint:
    """Ground truth of one line/plane crossing in one frame.

    Attributes
    ----------
    name, kind : str
        The reflector's name and kind (``string``, ``jaw``, ...) from the scene.
    x_px, y_px : float
        Sub-pixel image position of the crossing (column, row; px).
    x_m, y_m : float
        The same point in the probe frame F_s (m), eq. (6) of Krupa & Chaumette 2006.
    visible : bool
        The crossing exists and lies inside the field of view.
    reason : str or None
        Why it is not visible.
    echo_x_px, echo_y_px : float
        Centre of the echo (px): the proximal surface of a reflector thicker than a wavelength lies
        half a diameter up the beam from its axis; else the crossing itself.
    """

    name: str
    kind: str
    x_px: float
    y_px: float
    x_m: float
    y_m: float
    visible: bool
    reason: str | None
    echo_x_px: float = float("nan")
    echo_y_px: float = float("nan")

    def to_dict(self) -> dict:
        d = {k: getattr(self, k) for k in ("name", "kind", "visible", "reason")}
        for k in ("x_px", "y_px", "x_m", "y_m", "echo_x_px", "echo_y_px"):
            v = getattr(self, k)
            d[k] = None if not np.isfinite(v) else float(v)
        return d


@dataclass
class Frame:
    """A rendered frame, what :meth:`Renderer.render` returns.

    Attributes
    ----------
    index : int
        Frame index (seeds the electronic noise only).
    image : ndarray, (rows, cols) uint8
        The B-mode image after TGC, noise, envelope and log compression.
    truth : list of TruthPoint
        Ground truth of every string / jaw / plane crossing of the scene, in order.
    wMs : pinocchio.SE3
        The probe pose ``^0T_s`` (probe frame F_s in the world frame F_0, m).
    envelope : ndarray, (rows, cols) float32, optional
        Linear envelope after TGC, before log compression (``with_envelope=True`` only).
    """

    index: int
    image: np.ndarray
    truth: list[TruthPoint]
    wMs: pin.SE3
    envelope: np.ndarray | None = None


def _hash64(*keys: int) -> int:
    """SplitMix64 of integer keys: a cheap, well-mixed 64-bit hash (the noise bank's offset per frame)."""
    h = 0x9E3779B97F4A7C15
    for k in keys:
        h = (h ^ (k & 0xFFFFFFFFFFFFFFFF)) + 0x9E3779B97F4A7C15 & 0xFFFFFFFFFFFFFFFF
        h = ((h ^ (h >> 30)) * 0xBF58476D1CE4E5B9) & 0xFFFFFFFFFFFFFFFF
        h = ((h ^ (h >> 27)) * 0x94D049BB133111EB) & 0xFFFFFFFFFFFFFFFF
        h ^= h >> 31
    return h


class Renderer(RendererSetup):
    """Speckle-based B-mode renderer of a :class:`~usvs.render.scene.Scene` seen by a :class:`~usvs.render.probe.Probe`.

    The same ``(wMs, frame_index)`` always gives the same frame, bit for bit, whatever the machine's
    thread count; ``frame_index`` only seeds the electronic noise, so that noise changes from frame
    to frame while the speckle does not.

    Parameters
    ----------
    probe : Probe
        The probe, scanner settings and image format.
    scene : Scene
        The phantom or instrument and the medium, in the world frame ``F_0`` (m).

    Example
    -------
    >>> import usvs
    >>> setup = usvs.load_scene("strings")
    >>> frame = usvs.Renderer(setup.probe, setup.scene).render(setup.start, 0)  # at ^0T_s, frame 0
    >>> frame.image.shape, frame.image.dtype, [(round(t.x_px), round(t.y_px)) for t in frame.truth]
    ((576, 720), dtype('uint8'), [(613, 175), (541, 543)])
    """

    def __init__(self, probe: Probe, scene: Scene):
        self.probe = probe
        self.scene = scene
        self.reset_stage_times()  # the calibration below splats too; its time is dropped at the end
        medium = scene.medium
        self.two_k = 4.0 * np.pi / probe.wavelength_m
        self.sigma_ax = probe.axial_fwhm_m / FWHM_PER_SIGMA
        self.sigma_el = probe.sigma_elevation_m
        self.half_thickness = _SPECKLE_SLAB_SIGMA * self.sigma_el
        self.reflector_half_thickness = _REFLECTOR_SLAB_SIGMA * self.sigma_el
        self._build_beam_grid()
        # Scatterer density: `scatterers_per_cell` per resolution cell (FWHM box).
        res_cell = probe.axial_fwhm_m * probe.lateral_fwhm_m * probe.elevation_fwhm_m
        self.cell_m = float((res_cell / medium.scatterers_per_cell) ** (1.0 / 3.0))
        self.regions = np.array(
            [list(r.center_m) + list(r.semi_axes_m) + [10 ** (r.level_db / 20.0), 0.0] for r in medium.regions],
            dtype=np.float64,
        ).reshape(-1, 8)
        self._allocate_buffers()
        self._sigma_ip = min(self.sigma_ax, probe.lateral_fwhm_m / FWHM_PER_SIGMA)  # line samples' in-plane scale
        # the kernels' grouped arguments go as plain tuples of the named tuples' fields: numba
        # dispatches a plain tuple 3x faster (a microsecond or two per call)
        self._echo_view = tuple(EchoView(self.reflector_half_thickness, np.asarray(probe.extent_m, dtype=np.float64),
                                         _REFLECTOR_MARGIN_M, self._sigma_ip, self.sigma_el,
                                         probe.geometry == "linear", probe.apex_y_m, self.two_k))
        self._build_output_maps()
        self._build_row_gains()
        if probe.geometry == "linear":  # separable maps and gains: one value per pixel row or column
            self._form_args = (form_bmode_linear,
                               tuple(PixelMaps(self._row0[:, 0].copy(), self._col0[0].copy(),
                                               self._frac_row[:, 0].copy(), self._frac_col[0].copy())),
                               (self.echo_gain[:, 0].copy(), self.noise_gain[:, 0].copy()))
        else:
            self._form_args = (form_bmode, tuple(PixelMaps(self._row0, self._col0, self._frac_row, self._frac_col)),
                               (self.echo_gain, self.noise_gain))
        self._calibrate()
        self.reset_stage_times()

    def reset_stage_times(self):
        """Zero ``stage_seconds``: wall time spent in each of :data:`STAGES` (s, summed over the
        frames rendered since), for a benchmark's breakdown of where a frame's time goes."""
        self.stage_seconds = dict.fromkeys(STAGES, 0.0)

    # --- per frame --------------------------------------------------------------------------------
    @property
    def scene(self) -> Scene:
        return self._scene

    @scene.setter
    def scene(self, scene: Scene):
        """A new scene (a servo moves the instrument's jaws every frame): its lines' arrays follow.
        The medium (speckle calibration, noise bank) is the renderer's own: a scene in another
        medium needs a new Renderer."""
        old = getattr(self, "_scene", None)
        if old is not None and scene.medium is not old.medium and scene.medium != old.medium:
            raise ValueError(f"Renderer.scene: the new scene's medium {scene.medium.name!r} differs from the one this "
                             f"renderer was calibrated for ({old.medium.name!r}): build a new Renderer")
        self._scene = scene
        self._line_params = self._reflector_line_params()

    def _reflector_line_params(self) -> ReflectorLines:
        """The scene's lines as arrays for :func:`~usvs.render.echoes.line_echo_points` (the echo
        amplitude factor ``10^(dB/20)`` without the tissue level, calibrated later)."""
        refls = self.scene.reflectors
        return ReflectorLines(np.array([r.line.point for r in refls], dtype=np.float64).reshape(-1, 3),
                              np.array([r.line.direction for r in refls], dtype=np.float64).reshape(-1, 3),
                              np.array([np.nan if r.line.length_m is None else r.line.length_m for r in refls],
                                       dtype=np.float64),
                              np.array([10 ** (r.echo_db / 20.0) for r in refls], dtype=np.float64),
                              np.array([self._echo_offset_m(r) for r in refls], dtype=np.float64),
                              np.array([r.metal for r in refls], dtype=np.bool_),
                              np.array([r.reverb_count for r in refls], dtype=np.int64),
                              np.array([r.reverb_spacing_m for r in refls], dtype=np.float64),
                              np.array([10 ** (-r.reverb_decay_db / 20.0) for r in refls], dtype=np.float64))

    def _strip_boxes(self) -> np.ndarray:
        """Probe-frame boxes (S, 3, 2) bounding each strip of beam-grid rows and the slab."""
        p = self.probe
        T = self.half_thickness
        cols = self.grid_shape[1]
        u0, v0 = self.grid_origin
        du, dv = self.grid_step
        boxes = []
        for r0, r1 in zip(self._strip_rows[:-1], self._strip_rows[1:]):
            # rows r0..r1-1 own the scatterers with r0 <= v / dv < r1; u / du in [0, cols - 1)
            v_lo, v_hi = v0 + r0 * dv, v0 + r1 * dv
            u_lo, u_hi = u0, u0 + (cols - 1) * du
            if p.geometry == "linear":
                boxes.append([[u_lo, u_hi], [v_lo, v_hi], [-T, T]])
            else:
                th = min(max(abs(u_lo), abs(u_hi)), np.pi / 2)
                boxes.append([[-v_hi * np.sin(th), v_hi * np.sin(th)],
                              [p.apex_y_m + max(v_lo, 0.0) * np.cos(th), p.apex_y_m + v_hi], [-T, T]])
        return np.array(boxes, dtype=np.float64)

    def _speckle(self, R: np.ndarray, t: np.ndarray, normalise: bool = True):
        """Tissue speckle of the slab seen from ``p_s = R p_0 + t`` (``^sR_0``, ``^st_0``, contiguous),
        on the beam grid in ``_f``.

        Splat (``_g``), PSF filtering (``_f``: echo with the kernel, energy with the kernel
        squared), normalisation (skipped when calibrating the energy)."""
        clock = time.perf_counter
        t0 = clock()
        boxes = self._boxes
        axes, lo, hi, corners = slab_cells(R, t, self.cell_m, boxes)
        field = tuple(ScattererField(self.cell_m, np.int64(self.scene.medium.seed * 7919 + 17), self.half_thickness,
                               1.0 / (2.0 * self.sigma_el**2), self.regions))
        grid = tuple(BeamGrid(0 if self.probe.geometry == "linear" else 1, self.grid_origin, 1.0 / self.grid_step,
                        self.probe.apex_y_m, self.two_k, self._cross_uv))
        splat_scatterers(*self._g, self._strip_rows, R, t, field, grid, tuple(SlabCells(boxes, axes, lo, hi, corners)))
        t1 = clock()
        rows = self.grid_shape[0]
        for r0, r1 in _row_parts(rows, self.grid_shape[1]):
            psf_filter(self._g[0][:rows].view(np.float32), self._g[1][:rows], *self._psf_taps, self.energy_mean,
                       normalise, self._f[0].view(np.float32), self._f[1], r0, r1)
        self.stage_seconds["splat"] += t1 - t0
        self.stage_seconds["psf_filter"] += clock() - t1

    def _form(self, speckle_level: float, frame_index: int, calibrating: bool = False) -> np.ndarray:
        """Scan conversion of the speckle in ``_f``, gains, noise, reflectors and log compression;
        returns the 8-bit frame and leaves the intensity in ``_e2``.  ``calibrating``: no noise,
        unit echo gain."""
        nz = self._zero_noise if calibrating else self._noise(frame_index)
        kernel, maps, (echo_gain, noise_gain) = self._form_args
        if calibrating:
            echo_gain = np.ones_like(echo_gain)
        img = np.empty((self.probe.height_px, self.probe.width_px), np.uint8)
        gains = tuple(PixelGains(self._shadow, echo_gain, noise_gain))
        out = tuple(BModeOutput(self._log_table, self._fov_u8, img, self._e2))
        for r0, r1 in _row_parts(*img.shape):
            kernel(self._f[0].view(np.float32), maps, speckle_level, gains, (nz[0], nz[1]), self._refl, self._refl_box,
                   out, r0, r1)
        self._refl_box[:] = 0
        return img

    def render(self, wMs: pin.SE3, frame_index: int = 0, with_envelope: bool = False) -> Frame:
        """Render the B-mode frame seen by the probe at pose ``wMs``.

        Parameters
        ----------
        wMs : pinocchio.SE3
            ``^0T_s``: the probe (image) frame F_s in the world frame F_0 (m).
        frame_index : int
            Seeds the electronic noise only: the speckle is the world's and does not change with it.
        with_envelope : bool
            Also return the linear envelope before log compression (``Frame.envelope``).

        Returns
        -------
        Frame
            The 8-bit image (rows, cols), its ground truth (each crossing in px and m, visible or
            why not), the pose and the frame index.
        """
        sMw = wMs.inverse()
        R = np.ascontiguousarray(sMw.rotation)
        t = np.ascontiguousarray(sMw.translation)
        medium = self.scene.medium
        clock, times = time.perf_counter, self.stage_seconds
        t0 = clock()
        truth = self.ground_truth(wMs, sMw)
        touched = self._apply_shadows(truth)
        t1 = clock()
        self._add_reflectors(R, t)
        t2 = clock()
        if medium.background_db is not None:
            self._speckle(R, t)
            level = 10 ** (medium.background_db / 20.0)
        else:
            level = 0.0
        t3 = clock()
        img = self._form(level, frame_index)
        times["ground_truth"] += t1 - t0
        times["reflectors"] += t2 - t1
        times["per_pixel"] += clock() - t3
        for window in touched:
            self._shadow[window] = self._speckle_gain[window]
        env = None
        if with_envelope:
            env = np.sqrt(self._e2)
            env[~self.fov_mask] = 0.0
        return Frame(int(frame_index), img, truth, wMs.copy(), env)

    def _noise(self, frame_index: int) -> np.ndarray:
        """Electronic noise of frame ``frame_index``: (H, W) C-contiguous windows of the flat noise bank
        at a random offset (contiguous, so that the per-pixel pass vectorises)."""
        p = self.probe
        n = p.height_px * p.width_px
        off = _hash64(self.scene.medium.seed, 0x401CE, int(frame_index)) % (self._noise_bank.shape[1] - n + 1)
        return [self._noise_bank[k, off:off + n].reshape(p.height_px, p.width_px) for k in range(2)]

    # --- reflectors -----------------------------------------------------------------------------
    def _grid_coords(self, xs, ys):
        if self.probe.geometry == "linear":
            u, v = xs, ys
        else:
            dy = ys - self.probe.apex_y_m
            u, v = np.arctan2(xs, dy), np.hypot(xs, dy)
        return (u - self.grid_origin[0]) / self.grid_step[0], (v - self.grid_origin[1]) / self.grid_step[1]

    def _beam_direction(self, xs, ys):
        """Unit beam directions at probe-plane points (:func:`~usvs.render.echoes.beam_direction`)."""
        return beam_direction(np.ascontiguousarray(xs, np.float64), np.ascontiguousarray(ys, np.float64),
                              self.probe.geometry == "linear", self.probe.apex_y_m)

    def _reflector_points(self, R, t):
        """All reflector echo points of the frame: probe-frame x, y (m), real amplitudes, carrier
        phases (rad), and each point's comet tail down the beam (count, spacing (m), amplitude
        ratio per echo).  Lines (strings, jaws): :func:`~usvs.render.echoes.line_echo_points`; with a
        linear array the beam runs down the columns and the tails are left to the echo kernel,
        otherwise they are expanded into points (count 0).  Planes (a tank floor):
        :meth:`_plane_samples`.

        Phase: each reflector's echo carries the carrier phase ``-2 k r`` of its echo's mean range
        ``r``, as a scatterer there does (``usvs.render.speckle``): a world-fixed echo then keeps its
        interference with the world-fixed speckle as the probe moves, instead of beating with it
        every half wavelength of axial motion.  One phase per reflector: its elevation samples
        are summed as an envelope (the beam's elevation wavefront is not modelled)."""
        xs, ys, amps, phases, tails = [], [], [], [], []
        if self.scene.reflectors:
            level = self.tissue_rms / (np.sqrt(2.0 * np.pi) * self.sigma_el)  # per metre of line
            got = line_echo_points(R, t, tuple(self._line_params), level, self._echo_view)
            if len(got[0]):
                for lst, arr in zip((xs, ys, amps, phases, tails), got):
                    lst.append(arr)
        for plane in self.scene.planes:
            got = self._plane_samples(plane, R, t)
            if got is not None:
                xs.append(got[0]), ys.append(got[1]), amps.append(got[2]), tails.append(np.zeros((len(got[0]), 3)))
                phases.append(np.full(len(got[0]), self._carrier_phase(*got)))
        if not xs:
            return None
        return (np.concatenate(xs), np.concatenate(ys), np.concatenate(amps), np.concatenate(phases),
                np.concatenate(tails))

    def _carrier_phase(self, xs, ys, amps) -> float:
        """Carrier phase ``-2 k r`` (rad) of echo points (:func:`~usvs.render.echoes.mean_range_phase`)."""
        return float(mean_range_phase(np.asarray(xs, np.float64), np.asarray(ys, np.float64),
                                      np.asarray(amps, np.float64), self.probe.geometry == "linear",
                                      self.probe.apex_y_m, self.two_k))

    def _echo_offset_m(self, refl: Reflector) -> float:
        """Distance up the beam from a reflector's axis to where its echo is centred (m)."""
        return 0.5 * refl.diameter_m if refl.diameter_m > self.probe.wavelength_m else 0.0

    def _add_reflectors(self, R, t):
        got = self._reflector_points(R, t)
        if got is None:
            return
        x, y, amp, phase, tail = got
        p = self.probe
        px = pixel_from_metric(np.stack([x, y], axis=1), p.center_px, p.pixel_size_m)
        tail_n = tail[:, 0].astype(np.int64)
        tail_px, tail_v = tail[:, 1] / p.pixel_size_m[1], tail[:, 1] / self.grid_step[1]  # down the rows (linear)
        pu, pv = self._grid_coords(x, y)
        linear = p.geometry == "linear"
        # each point's PSF window, to _ECHO_WINDOW_SIGMA sigmas (a convex array tilts the PSF)
        sigma_lat = (p.lateral_fwhm_m if linear else p.angular_fwhm_rad) / FWHM_PER_SIGMA
        half = echo_windows(x, y, linear, p.apex_y_m, sigma_lat, self.sigma_ax, _ECHO_WINDOW_SIGMA,
                            np.asarray(p.pixel_size_m, dtype=np.float64))
        inv = self.grid_step / self.sigma_grid
        px_x, px_y = px[:, 0].copy(), px[:, 1].copy()
        add_point_echoes(self._refl, self.map_u, self.map_v, (inv[0], inv[1]),
                         tuple(EchoPoints(px_x, px_y, pu, pv, amp.astype(np.float64), phase, half)),
                         tuple(EchoTails(tail_n, tail_px, tail_v, tail[:, 2].copy(), -self.two_k * tail[:, 1])), linear)
        echo_box(px_x, px_y, half, tail_n, tail_px, p.height_px, p.width_px, self._refl_box)

    def _plane_samples(self, plane, R, t):
        """A flat interface: its cuts at several elevations z_j, weighted by the beam profile, each
        sampled along its in-plane line inside the image area only (lateral PSF steps)."""
        n = R @ np.asarray(plane.normal, dtype=np.float64)
        n /= np.linalg.norm(n)
        d = float(n @ (R @ np.asarray(plane.point_m, dtype=np.float64) + t))
        inplane = np.hypot(n[0], n[1])
        if inplane < 1e-6:
            return None
        x0, x1, y0, y1 = self.probe.extent_m
        margin = _REFLECTOR_MARGIN_M
        zs = np.linspace(-self.reflector_half_thickness, self.reflector_half_thickness, _PLANE_CUTS)
        dz = zs[1] - zs[0]
        direction = np.array([-n[1], n[0]]) / inplane
        lateral = self.sigma_grid[0] if self.probe.geometry == "linear" else self.sigma_ax * 4
        step = _PLANE_STEP_SIGMA * min(lateral, _PLANE_MAX_STEP_M)
        level = self.tissue_rms * 10 ** (plane.echo_db / 20.0) / (np.sqrt(2 * np.pi) * self.sigma_el)
        out_x, out_y, out_a = [], [], []
        for z in zs:
            foot = n[:2] * (d - n[2] * z) / inplane**2
            s_lo, s_hi = -np.inf, np.inf  # clip foot + s direction to the image rectangle
            for axis, (lo, hi) in ((0, (x0 - margin, x1 + margin)), (1, (y0 - margin, y1 + margin))):
                if abs(direction[axis]) > 1e-12:
                    a1, a2 = (lo - foot[axis]) / direction[axis], (hi - foot[axis]) / direction[axis]
                    s_lo, s_hi = max(s_lo, min(a1, a2)), min(s_hi, max(a1, a2))
                elif not lo <= foot[axis] <= hi:
                    s_lo, s_hi = 1.0, 0.0
            if not s_hi > s_lo:
                continue
            s = np.arange(s_lo, s_hi, step)
            pts = foot[None, :] + s[:, None] * direction[None, :]
            bx, by = self._beam_direction(pts[:, 0], pts[:, 1])
            specular = np.abs(n[0] * bx + n[1] * by) ** _SPECULAR_POWER  # a smooth floor echoes where it faces the beam
            out_x.append(pts[:, 0]), out_y.append(pts[:, 1])
            out_a.append(level * specular * np.exp(-z * z / (2 * self.sigma_el**2)) * dz * step / self.sigma_ax
                         / _PLANE_ECHO_DIVISOR)
        if not out_x:
            return None
        return np.concatenate(out_x), np.concatenate(out_y), np.concatenate(out_a)

    def _apply_shadows(self, truth: list[TruthPoint]) -> list:
        """Acoustic shadow below each visible metal crossing: the tissue echoes behind it are
        attenuated by ``shadow_db``.  Writes ``_shadow``; returns the windows to reset."""
        p = self.probe
        sx, sy = p.pixel_size_m
        touched = []
        for refl, tp in zip(self.scene.reflectors, truth):
            if not (refl.metal and tp.visible):
                continue
            half_w = 0.5 * refl.diameter_m + 0.5 * p.lateral_fwhm_m
            c_lo = max(int(np.floor(tp.x_px - _SHADOW_HALF_WIDTHS * half_w / sx)), 0)
            c_hi = min(int(np.ceil(tp.x_px + _SHADOW_HALF_WIDTHS * half_w / sx)) + 1, p.width_px)
            r_lo = max(int(np.ceil(tp.y_px + (refl.diameter_m + p.axial_fwhm_m) / sy)), 0)
            if c_lo >= c_hi or r_lo >= p.height_px:
                continue
            cols = (np.arange(c_lo, c_hi) - tp.x_px) * sx
            depth = 10 ** (refl.shadow_db / 20.0)
            profile = 1.0 - (1.0 - depth) * np.exp(-0.5 * (cols / max(half_w, 1e-6)) ** _SHADOW_EDGE_POWER)
            window = (slice(r_lo, None), slice(c_lo, c_hi))
            self._shadow[window] *= profile[None, :].astype(np.float32)
            touched.append(window)
        return touched

    # --- ground truth ---------------------------------------------------------------------------
    def ground_truth(self, wMs: pin.SE3, sMw: pin.SE3 | None = None) -> list[TruthPoint]:
        """True crossing of every reflector line with the image plane (Krupa & Chaumette 2006,
        eqs. 1-4, 6), all lines at once; ``sMw``: ``wMs.inverse()`` when the caller has it."""
        refls = self.scene.reflectors
        if not refls:
            return []
        p = self.probe
        if sMw is None:
            sMw = wMs.inverse()
        pts, dirs, lengths, _, offsets = self._line_params[:5]
        p_s, l, _, valid = intersect_lines_plane(pts, dirs, lengths, sMw.rotation, sMw.translation)
        finite = np.isfinite(l)
        xy = np.where(finite[:, None], p_s[:, :2], 0.0)
        xs, ys = xy[:, 0], xy[:, 1]
        in_fov = p.in_field_of_view(xs, ys)
        bx, by = self._beam_direction(xs, ys)
        px = pixel_from_metric(xy, p.center_px, p.pixel_size_m)
        echo = pixel_from_metric(xy - offsets[:, None] * np.stack([bx, by], axis=1), p.center_px, p.pixel_size_m)
        out = []
        for i, refl in enumerate(refls):
            if not finite[i]:
                out.append(TruthPoint(refl.name, refl.kind, np.nan, np.nan, np.nan, np.nan, False, "parallel to the image plane"))
                continue
            if not valid[i]:
                reason = "segment does not reach the image plane"
            elif not in_fov[i]:
                reason = "outside the field of view"
            else:
                reason = None
            out.append(TruthPoint(refl.name, refl.kind, float(px[i, 0]), float(px[i, 1]), float(xs[i]), float(ys[i]),
                                  reason is None, reason, float(echo[i, 0]), float(echo[i, 1])))
        return out

    def parameters(self) -> dict:
        """Everything needed to reproduce a frame, as plain JSON-able values."""
        return {
            "probe": self.probe.to_dict(),
            "resolution": self.probe.resolution_summary(),
            "scene": self.scene.kind,
            "medium": {"name": self.scene.medium.name, "background_db": self.scene.medium.background_db,
                       "attenuation_db_cm_mhz": self.scene.medium.attenuation_db_cm_mhz,
                       "scatterers_per_cell": self.scene.medium.scatterers_per_cell,
                       "seed": self.scene.medium.seed,
                       "regions": [r.__dict__ for r in self.scene.medium.regions]},
            "reflectors": [{"name": r.name, "kind": r.kind, "point_m": r.line.point.tolist(),
                            "direction": r.line.direction.tolist(), "length_m": r.line.length_m,
                            "echo_db": r.echo_db, "diameter_m": r.diameter_m, "metal": r.metal}
                           for r in self.scene.reflectors],
            "planes": [p.__dict__ for p in self.scene.planes],
            "beam_grid": {"shape": list(self.grid_shape), "step": self.grid_step.tolist(),
                          "cell_m": self.cell_m, "half_thickness_m": self.half_thickness},
        }
