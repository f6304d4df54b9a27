"""Per-pixel image-formation kernels (numba): reflector echoes through the PSF, and the final
gain / noise / envelope / log-compression pass."""
from __future__ import annotations

import numba as nb
import numpy as np

__all__ = ["add_point_echoes", "compose_intensity", "log_compress", "log_table", "normalise_speckle",
           "resample_bilinear"]


@nb.njit(inline="always")
def _gaussian_run(out, k0, k1, d0, step, scale):
    """``out[k] = scale exp(-(d0 + (k - k0) step)^2 / 2)`` for k in [k0, k1) by the recurrence
    g_{k+1} = g_k a_k, a_{k+1} = a_k q (three exponentials instead of one per sample)."""
    g = scale * np.exp(-0.5 * d0 * d0)
    ak = np.exp(-d0 * step - 0.5 * step * step)
    q = np.exp(-step * step)
    for k in range(k0, k1):
        out[k] = g
        g *= ak
        ak *= q


@nb.njit(cache=True)
def add_point_echoes(iq, map_u, map_v, px, py, pu, pv, amp, inv_su, inv_sv, half_win_px, separable):
    """Add point echoes, imaged through the Gaussian PSF, to the real echo image ``iq`` (H, W).

    ``px, py``: pixel position of each point; ``pu, pv``: its beam-grid coordinates; ``amp``: real
    amplitude; ``map_u, map_v``: beam-grid coordinates of every output pixel; ``inv_su, inv_sv``:
    1 / PSF sigma in beam-grid samples; ``half_win_px``: (2,) half window in pixels (cols, rows).
    ``separable``: the maps are separable (linear array: u depends on the column only, v on the
    row only), so the PSF factors into one row and one column of exponentials per point.
    """
    h = iq.shape[0]
    w = iq.shape[1]
    fu = np.empty(w)
    fv = np.empty(h)
    for i in range(px.shape[0]):
        c0 = max(int(px[i] - half_win_px[0]), 0)
        c1 = min(int(px[i] + half_win_px[0]) + 1, w)
        r0 = max(int(py[i] - half_win_px[1]), 0)
        r1 = min(int(py[i] + half_win_px[1]) + 1, h)
        if c0 >= c1 or r0 >= r1:
            continue
        a = amp[i]
        if separable:
            du = (map_u[r0, c0] - pu[i]) * inv_su
            _gaussian_run(fu, c0, c1, du, (map_u[r0, c0 + 1] - map_u[r0, c0]) * inv_su if c1 > c0 + 1 else 0.0, 1.0)
            dv = (map_v[r0, c0] - pv[i]) * inv_sv
            _gaussian_run(fv, r0, r1, dv, (map_v[r0 + 1, c0] - map_v[r0, c0]) * inv_sv if r1 > r0 + 1 else 0.0, a)
            for r in range(r0, r1):
                g = fv[r]
                for c in range(c0, c1):
                    iq[r, c] += g * fu[c]
        else:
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
def normalise_speckle(re, im, energy, energy_mean):
    """``re, im *= sqrt(energy_mean / energy)`` in place (beam grid, float32 (rows, cols) each).

    Conditional on the scatterer positions the PSF-filtered echo is circular Gaussian with variance
    ``energy`` (the w^2-weighted scatterer count seen through |PSF|^2); dividing by its square root
    leaves circular Gaussian speckle of constant variance: fully developed (Rayleigh) speckle
    whatever the scatterer density, with the grain and the world-fixed pattern unchanged.
    """
    sm = np.float32(np.sqrt(energy_mean))
    floor = np.float32(1e-3 * energy_mean)
    for r in nb.prange(re.shape[0]):
        for c in range(re.shape[1]):
            g = sm / np.sqrt(max(energy[r, c], floor))
            re[r, c] *= g
            im[r, c] *= g
    return re


@nb.njit(parallel=True, fastmath=True, cache=True)
def compose_intensity(re, im, level, speckle_gain, refl, echo_gain, noise_re, noise_im, noise_gain, out_e2):
    """Echo intensity per output pixel (float32 (H, W) arrays).

    ``echo = (speckle * level * speckle_gain + refl) * echo_gain + noise * noise_gain`` with the
    speckle ``re + j im`` (normalised, resampled), ``level`` the medium's scatterer level (linear),
    ``speckle_gain`` = interpolation gain x acoustic shadows, ``refl`` the reflector echoes (reset to 0 as read), ``echo_gain``
    attenuation and TGC, ``noise_gain`` TGC on the electronic noise; ``out_e2 = |echo|^2``.
    """
    for r in nb.prange(re.shape[0]):
        for c in range(re.shape[1]):
            eg = echo_gain[r, c]
            ng = noise_gain[r, c]
            g = level * speckle_gain[r, c] * eg
            x = re[r, c] * g + refl[r, c] * eg + noise_re[r, c] * ng
            y = im[r, c] * g + noise_im[r, c] * ng
            refl[r, c] = 0.0
            out_e2[r, c] = x * x + y * y
    return out_e2


@nb.njit(parallel=True, cache=True)
def log_compress(e2_bits, table, fov, out_img):
    """8-bit log compression: ``out_img = table[e2_bits >> 16]`` (uint32 view of the float32
    intensity, see :func:`log_table`), 0 outside ``fov``."""
    for r in nb.prange(e2_bits.shape[0]):
        for c in range(e2_bits.shape[1]):
            out_img[r, c] = table[e2_bits[r, c] >> 16] * fov[r, c]
    return out_img


@nb.njit(parallel=True, fastmath=True, cache=True)
def resample_bilinear(src_a, src_b, row0, col0, frac_col, frac_row, out_a, out_b):
    """Bilinear resampling of two beam-grid planes to the output pixels (scan conversion).

    Output pixel (r, c) reads grid samples ``row0[r, c] + {0, 1}``, ``col0[r, c] + {0, 1}`` with
    fractional offsets ``frac_row``, ``frac_col`` (precomputed from the pixel -> grid map; indices
    already clipped inside the grid).
    """
    for r in nb.prange(out_a.shape[0]):
        for c in range(out_a.shape[1]):
            i = row0[r, c]
            j = col0[r, c]
            a = frac_col[r, c]
            b = frac_row[r, c]
            w00 = (1 - a) * (1 - b)
            w01 = a * (1 - b)
            w10 = (1 - a) * b
            w11 = a * b
            out_a[r, c] = w00 * src_a[i, j] + w01 * src_a[i, j + 1] + w10 * src_a[i + 1, j] + w11 * src_a[i + 1, j + 1]
            out_b[r, c] = w00 * src_b[i, j] + w01 * src_b[i, j + 1] + w10 * src_b[i + 1, j] + w11 * src_b[i + 1, j + 1]
    return out_a
