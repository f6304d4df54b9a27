"""Per-pixel image-formation kernels (numba): reflector echoes through the PSF, and the final
gain / noise / envelope / log-compression pass."""
from __future__ import annotations

import numba as nb
import numpy as np

__all__ = ["add_point_echoes", "compose_bmode", "normalise_speckle"]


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


@nb.njit(parallel=True, fastmath=True, cache=True)
def compose_bmode(iq, speckle_level, shadow, refl, echo_gain, noise, noise_gain,
                  fov, scale, offset, out_img, out_env, want_env):
    """Final pass over the output pixels (all arrays (H, W[, 2]) float32 unless noted).

    ``speckle = iq * speckle_level * shadow`` (``iq`` normalised by :func:`normalise_speckle`);
    ``echo = (speckle + refl) * echo_gain +
    noise * noise_gain``; ``env = |echo|``; ``img = clip(scale ln(env) + offset, 0, 255)`` (uint8,
    0 outside ``fov``).  ``refl`` is reset to 0 as it is read, ready for the next frame.
    """
    h = iq.shape[0]
    w = iq.shape[1]
    for r in nb.prange(h):
        for c in range(w):
            rf = refl[r, c]
            refl[r, c] = 0.0
            if not fov[r, c]:
                out_img[r, c] = 0
                if want_env:
                    out_env[r, c] = 0.0
                continue
            g = speckle_level * shadow[r, c]
            eg = echo_gain[r, c]
            ng = noise_gain[r, c]
            re = (iq[r, c, 0] * g + rf) * eg + noise[r, c, 0] * ng
            im = iq[r, c, 1] * g * eg + noise[r, c, 1] * ng
            e2 = re * re + im * im
            if want_env:
                out_env[r, c] = np.sqrt(e2)
            v = 0.5 * scale * np.log(max(e2, 1e-37)) + offset
            if v < 0.0:
                v = 0.0
            elif v > 255.0:
                v = 255.0
            out_img[r, c] = np.uint8(v + 0.5)
    return out_img


@nb.njit(parallel=True, fastmath=True, cache=True)
def normalise_speckle(iq, energy, energy_mean):
    """``iq *= sqrt(energy_mean / energy)`` in place (beam grid, (rows, cols, 2) and (rows, cols)).

    Conditional on the scatterer positions the filtered echo is circular Gaussian with variance
    ``energy`` (the w^2-weighted local scatterer count seen through |PSF|^2); dividing by its square
    root leaves circular Gaussian speckle of constant variance: fully developed (Rayleigh) speckle
    whatever the scatterer density, while the grain and the world-fixed pattern are unchanged.
    """
    floor = 1e-3 * energy_mean
    for r in nb.prange(iq.shape[0]):
        for c in range(iq.shape[1]):
            g = np.sqrt(energy_mean / max(energy[r, c], floor))
            iq[r, c, 0] *= g
            iq[r, c, 1] *= g
    return iq
