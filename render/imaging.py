"""Per-pixel image-formation kernels (numba): reflector echoes through the PSF, and the final
gain / noise / envelope / log-compression pass."""
from __future__ import annotations

import numba as nb
import numpy as np

__all__ = ["add_point_echoes", "form_image", "log_table"]


@nb.njit(cache=True)
def add_point_echoes(iq, map_u, map_v, px, py, pu, pv, amp, inv_su, inv_sv, half_win_px):
    """Add point echoes, imaged through the Gaussian PSF, to the output IQ image ``iq`` (H, W, 2).

    Here ``iq`` is a real (H, W) image of echo amplitude.  ``px, py``: pixel position of each point; ``pu, pv``: its beam-grid coordinates; ``amp``: real
    amplitude; ``map_u, map_v``: beam-grid coordinates of every output pixel; ``inv_su, inv_sv``:
    1 / PSF sigma in beam-grid samples; ``half_win_px``: (2,) half window in pixels (cols, rows).
    """
    h = iq.shape[0]
    w = iq.shape[1]
    for i in range(px.shape[0]):
        c0 = max(int(px[i] - half_win_px[0]), 0)
        c1 = min(int(px[i] + half_win_px[0]) + 1, w)
        r0 = max(int(py[i] - half_win_px[1]), 0)
        r1 = min(int(py[i] + half_win_px[1]) + 1, h)
        a = amp[i]
        for r in range(r0, r1):
            for c in range(c0, c1):
                du = (map_u[r, c] - pu[i]) * inv_su
                dv = (map_v[r, c] - pv[i]) * inv_sv
                q = du * du + dv * dv
                if q < 18.0:
                    iq[r, c] += a * np.exp(-0.5 * q)
    return iq


def log_table(scale: float, offset: float) -> np.ndarray:
    """8-bit log compression as a table over the top 16 bits of a float32 intensity ``e2``.

    ``gray = clip(scale/2 ln(e2) + offset, 0, 255)``; 7 mantissa bits leave a relative step of
    2^-7 in e2, i.e. 0.034 dB: far below one gray level for any dynamic range over 9 dB.
    """
    bits = (np.arange(1 << 16, dtype=np.uint32) << 16) | np.uint32(0x8000)  # bucket centres
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        e2 = bits.view(np.float32).astype(np.float64)
        g = 0.5 * scale * np.log(np.where(np.isfinite(e2) & (e2 > 0), e2, 1e-45)) + offset
    return np.clip(np.round(g), 0, 255).astype(np.uint8)


@nb.njit(parallel=True, fastmath=True, cache=True)
def form_image(grid_iq, grid_en, energy_mean, map_u, map_v, speckle_level, shadow, refl, echo_gain,
               noise, noise_gain, fov, table, out_e2, out_bits, out_img):
    """Everything from the filtered beam grid to the 8-bit frame, one pass over the output pixels.

    Per pixel (r, c) at beam-grid coordinates ``(map_u, map_v)[r, c]``:
    1. the four neighbouring grid samples of the PSF-filtered speckle ``grid_iq`` are normalised by
       ``sqrt(energy_mean / grid_en)``: conditional on the scatterer positions the echo is circular
       Gaussian with variance ``grid_en`` (the w^2-weighted scatterer count seen through |PSF|^2),
       so this leaves fully developed (Rayleigh) speckle of constant variance whatever the
       scatterer density, with the grain and the world-fixed pattern unchanged;
    2. bilinear interpolation, times ``speckle_level * shadow`` (interpolation gain and acoustic
       shadows), plus the reflector echoes ``refl`` (reset to 0 as read);
    3. ``echo * echo_gain + noise * noise_gain`` (attenuation, TGC, electronic noise);
    4. ``out_e2 = |echo|^2`` and ``out_img = table[bits(out_e2) >> 16]`` (log compression, see
       :func:`log_table`; ``out_bits`` is the uint32 view of ``out_e2``), 0 outside ``fov``.
    """
    n_rows = grid_iq.shape[0]
    n_cols = grid_iq.shape[1]
    floor = 1e-3 * energy_mean
    for r in nb.prange(out_img.shape[0]):
        for c in range(out_img.shape[1]):
            rf = refl[r, c]
            refl[r, c] = 0.0
            u = map_u[r, c]
            v = map_v[r, c]
            sre = 0.0
            sim = 0.0
            c0 = int(np.floor(u))
            r0 = int(np.floor(v))
            if c0 >= 0 and r0 >= 0 and c0 < n_cols - 1 and r0 < n_rows - 1:
                du = u - c0
                dv = v - r0
                for k in range(4):
                    rr = r0 + (k >> 1)
                    cc = c0 + (k & 1)
                    wgt = (du if (k & 1) else 1.0 - du) * (dv if (k >> 1) else 1.0 - dv)
                    g = wgt * np.sqrt(energy_mean / max(grid_en[rr, cc], floor))
                    sre += g * grid_iq[rr, cc, 0]
                    sim += g * grid_iq[rr, cc, 1]
            gs = speckle_level * shadow[r, c]
            eg = echo_gain[r, c]
            ng = noise_gain[r, c]
            re = (sre * gs + rf) * eg + noise[r, c, 0] * ng
            im = sim * gs * eg + noise[r, c, 1] * ng
            out_e2[r, c] = re * re + im * im
        for c in range(out_img.shape[1]):
            out_img[r, c] = table[out_bits[r, c] >> 16] if fov[r, c] else 0
    return out_img
