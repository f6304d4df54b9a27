"""The renderer's set-up (:class:`~usvs.render.bmode.Renderer` inherits it): the beam grid and its
PSF kernels, the buffers, the output pixel maps (scan conversion for a convex probe), the gains
(attenuation, TGC), the speckle's calibration to a unit tissue level and the electronic-noise bank.
Everything here runs once per renderer (or when its scene changes), nothing per frame."""
from __future__ import annotations

import numpy as np
import pinocchio as pin

from usvs.render.imaging import log_table
from usvs.render.probe import FWHM_PER_SIGMA

__all__ = ["RendererSetup", "SPLAT_STRIPS"]

_DB_PER_NEPER = 20.0 / np.log(10.0)
_NOISE_BANK_FACTOR = 4  # the noise bank holds 4 frames' worth of samples per channel
#: the beam grid reaches this many PSF sigmas beyond the image (the PSF's tails)
_GRID_MARGIN_SIGMA = 3
#: a grid kernel's sigma is at least this many grid steps (after narrowing for bilinear splatting
#: and resampling)
_MIN_KERNEL_STEPS = 0.3
#: the speckle calibration's reference poses: rotation vector (a, 0.7 a, 0.2 - a) rad and
#: translation (0.37 a, -0.21 a, 0.05 a) m, for each a here; measured inside the beam grid less
#: 1 / _CALIBRATION_BORDER of it on each side
_CALIBRATION_POSES = (0.3, 1.1, 2.0, 2.7)
_CALIBRATION_BORDER = 8
#: the beam grid's row strips that the scatter kernel fills in parallel (each with an overflow row
#: for the splats that reach the next strip): a constant, not a multiple of the thread count, so
#: that a frame is bit-identical on any machine (the sums at the strips' edges, and the slab's
#: edge test of a scatterer, depend on the split); 16 keeps up to 16 threads busy
SPLAT_STRIPS = 16


def _gaussian_kernel(sigma_samples: float) -> np.ndarray:
    half = max(1, int(np.ceil(3.0 * sigma_samples)))
    x = np.arange(-half, half + 1, dtype=np.float64)
    return np.exp(-0.5 * (x / sigma_samples) ** 2).astype(np.float32)


class RendererSetup:
    """Set-up methods of :class:`~usvs.render.bmode.Renderer` (a mixin: they read and set its
    attributes; ``_speckle`` and ``_form`` are the renderer's own)."""

    def _build_beam_grid(self):
        """The beam grid (rows: range, columns: beam lines, or beam angles for a convex probe)
        covering the image and ``_GRID_MARGIN_SIGMA`` PSF sigmas around it: ``grid_step``,
        ``grid_origin`` (m or rad, m), ``grid_shape``, ``sigma_grid`` (the PSF's sigmas along
        its axes) and the PSF kernels ``_psf_taps``, ``_cross_uv``."""
        probe = self.probe
        g = probe.grid_step_sigma
        x0, x1, y0, y1 = probe.extent_m
        m = _GRID_MARGIN_SIGMA
        if probe.geometry == "linear":
            sig_lat = probe.lateral_fwhm_m / FWHM_PER_SIGMA
            step = np.array([g * sig_lat, g * self.sigma_ax])
            lo = np.array([x0 - m * sig_lat, y0 - m * self.sigma_ax])
            hi = np.array([x1 + m * sig_lat, y1 + m * self.sigma_ax])
            self.sigma_grid = np.array([sig_lat, self.sigma_ax])
        else:
            sig_th = probe.angular_fwhm_rad / FWHM_PER_SIGMA
            half = np.deg2rad(probe.sector_deg) / 2.0
            corners = np.array([[x0, y0], [x1, y0], [x0, y1], [x1, y1]])
            r_max = np.max(np.hypot(corners[:, 0], corners[:, 1] - probe.apex_y_m))
            step = np.array([g * sig_th, g * self.sigma_ax])
            lo = np.array([-half - m * sig_th, probe.convex_radius_m - m * self.sigma_ax])
            hi = np.array([half + m * sig_th, r_max + m * self.sigma_ax])
            self.sigma_grid = np.array([sig_th, self.sigma_ax])
        self.grid_step = step
        self.grid_origin = lo
        self.grid_shape = (int(np.ceil((hi[1] - lo[1]) / step[1])) + 2, int(np.ceil((hi[0] - lo[0]) / step[0])) + 2)
        # Gaussian kernels, narrowed by the variance step^2/6 that bilinear splatting adds and the
        # ~step^2/6 that bilinear resampling to the output pixels adds.
        sig_k = np.sqrt(np.maximum(self.sigma_grid**2 - step**2 / 3.0, (_MIN_KERNEL_STEPS * step) ** 2)) / step
        self._cross_uv = np.exp(-1.0 / (4.0 * sig_k**2))  # k(m) k(m-1) = C k(m - 1/2)^2
        k_lat, k_ax = _gaussian_kernel(sig_k[0]), _gaussian_kernel(sig_k[1])
        # psf_filter's taps: float32 tuples (the echo's kernels, then their squares for the energy)
        self._psf_taps = tuple(tuple(np.float32(v) for v in k) for k in
                               (k_lat, k_ax, k_lat**2, k_ax**2))

    def _allocate_buffers(self):
        """The beam grid's strips (:data:`SPLAT_STRIPS`, whatever the thread count) and their
        probe-frame boxes, the grids' and the output's buffers."""
        probe = self.probe
        rows, cols = self.grid_shape
        n_strips = SPLAT_STRIPS
        self._strip_rows = np.linspace(0, rows - 1, n_strips + 1).round().astype(np.int64)
        # beam grid: splatted (_g, then one overflow row per strip) and PSF-filtered (_f): the
        # complex echo and the scatterer energy
        self._g = [np.zeros((rows + n_strips, cols), np.complex64), np.zeros((rows + n_strips, cols), np.float32)]
        self._f = [np.zeros((rows, cols), np.complex64), np.zeros((rows, cols), np.float32)]
        h, w = probe.height_px, probe.width_px
        self._zero_noise = [np.zeros((h, w), np.float32) for _ in range(2)]
        self._refl = np.zeros((h, 2 * w), np.float32)  # complex reflector echoes, I and Q interleaved
        self._refl_box = np.zeros(4, np.int64)  # rows r0:r1, cols c0:c1 where _refl may be non-zero
        self._e2 = np.zeros((h, w), np.float32)
        self._speckle_gain = np.ones((h, w), np.float32)
        self._shadow = np.ones((h, w), np.float32)  # speckle gain x acoustic shadows of this frame
        self._boxes = self._strip_boxes()  # pose-independent (probe frame)

    def _calibrate(self):
        """The speckle's calibration (``energy_mean``, ``tissue_rms``), then the noise bank and the
        log-compression table, which depend on it."""
        probe = self.probe
        self._noise_bank = None
        self.energy_mean = 1.0
        self.tissue_rms = 1.0
        self._log_table = np.zeros(1 << 16, np.uint8)  # replaced once tissue_rms is known
        self.tissue_rms = self._calibrate_tissue_rms()
        self._build_noise_bank()
        ref = self.tissue_rms * 10 ** ((20.0 - probe.gain_db) / 20.0)
        scale = 255.0 / probe.dynamic_range_db * _DB_PER_NEPER
        self._log_table = log_table(scale, 255.0 - scale * np.log(ref))

    def _build_output_maps(self):
        p = self.probe
        sx, sy = p.pixel_size_m
        cx, cy = p.center_px
        xs = (np.arange(p.width_px) - cx) * sx
        ys = (np.arange(p.height_px) - cy) * sy
        X, Y = np.meshgrid(xs, ys)
        if p.geometry == "linear":
            U, V = X, Y
        else:
            dy = Y - p.apex_y_m
            U, V = np.arctan2(X, dy), np.hypot(X, dy)
        self.map_u = ((U - self.grid_origin[0]) / self.grid_step[0]).astype(np.float32)
        self.map_v = ((V - self.grid_origin[1]) / self.grid_step[1]).astype(np.float32)
        rows, cols = self.grid_shape
        self._col0 = np.clip(np.floor(self.map_u), 0, cols - 2).astype(np.int32)
        self._row0 = np.clip(np.floor(self.map_v), 0, rows - 2).astype(np.int32)
        self._frac_col = np.clip(self.map_u - self._col0, 0.0, 1.0).astype(np.float32)
        self._frac_row = np.clip(self.map_v - self._row0, 0.0, 1.0).astype(np.float32)
        self.fov_mask = p.in_field_of_view(X, Y)
        self._fov_u8 = self.fov_mask.astype(np.uint8)
        self.range_m = (Y - p.apex_y_m) if p.geometry == "linear" else np.hypot(X, Y - p.apex_y_m)

    def _build_row_gains(self):
        """Per-pixel two-way attenuation of echoes and the TGC gain (linear amplitude factors)."""
        p = self.probe
        f_mhz = p.center_frequency_hz / 1e6
        depth_cm = np.maximum(self.range_m - (p.convex_radius_m if p.geometry == "convex" else 0.0), 0.0) * 100.0
        att_db = 2.0 * self.scene.medium.attenuation_db_cm_mhz * f_mhz * depth_cm
        tgc_db = 2.0 * p.tgc_db_cm_mhz * f_mhz * depth_cm
        self.echo_gain = (10 ** ((tgc_db - att_db) / 20.0)).astype(np.float32)
        self.noise_gain = (10 ** (tgc_db / 20.0)).astype(np.float32)

    def _calibrate_tissue_rms(self) -> float:
        """RMS of the unit-level, unattenuated tissue speckle IQ, measured on reference slabs.

        Sets ``energy_mean`` first: the mean local scatterer energy, used to normalise the speckle.
        """
        saved_regions = self.regions
        self.regions = np.zeros((0, 8))
        poses = []
        for a in _CALIBRATION_POSES:
            sMw = pin.SE3(pin.exp3(np.array([a, 0.7 * a, 0.2 - a])), np.array([0.37 * a, -0.21 * a, 0.05 * a])).inverse()
            poses.append((np.ascontiguousarray(sMw.rotation), np.ascontiguousarray(sMw.translation)))
        rows, cols = self.grid_shape
        b_r, b_c = rows // _CALIBRATION_BORDER, cols // _CALIBRATION_BORDER
        inner = (slice(b_r, rows - b_r), slice(b_c, cols - b_c))
        energy, rho = [], []
        for pose in poses:
            self._speckle(*pose, normalise=False)
            energy.append(np.mean(self._f[1][inner]))
        self.energy_mean = float(np.mean(energy))
        for pose in poses:
            self._speckle(*pose)
            z = self._f[0][inner].astype(np.complex128)
            p0 = np.mean(np.abs(z) ** 2)
            rho.append([np.real(np.mean(z[:, 1:] * np.conj(z[:, :-1]))) / p0,
                        np.real(np.mean(z[1:, :] * np.conj(z[:-1, :]))) / p0])
        self._set_interpolation_gain(np.mean(rho, axis=0))
        power = []
        for pose in poses:
            self._speckle(*pose)
            self._form(1.0, 0, calibrating=True)
            power.append(np.mean(self._e2[self.fov_mask]))
        self.regions = saved_regions
        return float(np.sqrt(np.mean(power)))

    def _set_interpolation_gain(self, rho_uv):
        """Per-pixel gain undoing the variance dip of bilinear resampling between beam-grid samples.

        A pixel at fractional offsets (d_u, d_v) from the grid mixes correlated samples (lag-1
        correlations ``rho_uv``); its variance is ``prod_i (1-d_i)^2 + d_i^2 + 2 d_i (1-d_i) rho_i``.
        """
        du, dv = self._frac_col, self._frac_row
        var = 1.0
        for d, r in ((du, rho_uv[0]), (dv, rho_uv[1])):
            var = var * ((1 - d) ** 2 + d**2 + 2 * d * (1 - d) * r)
        self._speckle_gain = (1.0 / np.sqrt(var)).astype(np.float32)
        self._shadow = self._speckle_gain.copy()

    def _build_noise_bank(self):
        p = self.probe
        rng = np.random.default_rng([self.scene.medium.seed, 0xA015E])
        rms = self.tissue_rms * 10 ** (p.noise_db / 20.0)
        shape = (2, p.height_px * p.width_px * _NOISE_BANK_FACTOR)
        self._noise_bank = (rng.standard_normal(shape) * (rms / np.sqrt(2.0))).astype(np.float32)
