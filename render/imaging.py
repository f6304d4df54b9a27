"""Image-formation kernels (numba): the in-plane PSF filter of the splatted speckle, and the final
per-pixel gain / noise / reflector echo / envelope / log-compression pass (the echoes themselves:
``usvs.render.echoes``)."""
from __future__ import annotations

from typing import NamedTuple

import numba as nb
import numpy as np

__all__ = ["BModeOutput", "PixelGains", "PixelMaps", "form_bmode", "form_bmode_linear", "log_table", "psf_filter"]


#: psf_filter: the energy a sample's speckle is normalised by is at least this of the mean
_ENERGY_FLOOR = 1e-3
#: psf_filter's rows are split into this many chunks (threads take chunks)
_PSF_CHUNKS = 32


def log_table(scale: float, offset: float) -> np.ndarray:
    """8-bit log compression as a table over the top 16 bits of a float32 intensity ``e2``.

    ``gray = clip(scale/2 ln(e2) + offset, 0, 255)``; 7 mantissa bits leave a relative step of
    2^-7 in e2, i.e. 0.034 dB: far below one gray level for any dynamic range over 9 dB.

    Parameters
    ----------
    scale : float
        Gray levels per neper of amplitude (255 / dynamic range, in nepers).
    offset : float
        Gray level of ``e2 = 1``.

    Returns
    -------
    ndarray, shape (65536,), uint8
        Indexed by ``bits(e2) >> 16``.
    """
    bits = (np.arange(1 << 16, dtype=np.uint32) << 16) | np.uint32(0x8000)  # bucket centres
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        e2 = bits.view(np.float32).astype(np.float64)
        g = 0.5 * scale * np.log(np.where(np.isfinite(e2) & (e2 > 0), e2, 1e-45)) + offset
    return np.clip(np.round(g), 0, 255).astype(np.uint8)


@nb.njit(inline="always")
def _taps(k, x, offset, stride):
    """``sum_t k[t] x[offset + stride t]`` for a kernel tuple ``k`` (unrolled: its length is a
    compile-time constant)."""
    s = np.float32(0.0)
    for t in range(len(k)):
        s += k[t] * x[offset + stride * t]
    return s


@nb.njit(inline="always")
def _axial(k, src, r0, out, offset):
    """``out[offset + q] = sum_t k[t] src[r0 + t, q]`` for every column ``q`` of ``src``: the axial
    taps, one tap (one contiguous grid row) at a time (each a plain vectorised multiply-add; summing
    each sample's taps in turn, across rows, was ~15 % slower here)."""
    n = src.shape[1]
    o = out[offset:offset + n]
    row = src[r0]
    k0 = k[0]
    for q in range(n):
        o[q] = k0 * row[q]
    for t in range(1, len(k)):
        row = src[r0 + t]
        kt = k[t]
        for q in range(n):
            o[q] += kt * row[q]


@nb.njit(parallel=True, fastmath=True, cache=True)
def psf_filter(g_iq, g_en, k_lat, k_ax, k_lat2, k_ax2, energy_mean, normalise, f_iq, f_en, row_lo, row_hi):
    """In-plane PSF of the splatted beam grid, and the speckle normalisation, of the grid rows
    ``row_lo .. row_hi - 1`` (rows are independent: the caller goes through a large grid in parts,
    so that it sees signals between them).

    ``f = k_ax (x) k_lat * g`` (separable, zero outside the grid; lateral kernel along the columns,
    axial along the rows) for the echo, the squared kernels for the energy.  Normalising,
    ``f_iq *= sqrt(energy_mean / f_en)``: conditional on the scatterer positions the filtered echo
    is circular Gaussian with variance ``f_en``; dividing by its square root leaves fully developed
    (Rayleigh) speckle of constant variance whatever the scatterer density, with the grain and the
    world-fixed pattern unchanged.  Kernels as tuples (the tap loops unroll).

    Parameters
    ----------
    g_iq, g_en : ndarray, float32, shapes (rows, 2 cols) and (rows, cols)
        The splatted grid: complex echo (I, Q interleaved) and energy.
    k_lat, k_ax : tuple of float32
        Lateral and axial kernel taps (odd lengths).
    k_lat2, k_ax2 : tuple of float32
        Their squares, for the energy.
    energy_mean : float
        Mean energy the speckle is normalised to.
    normalise : bool
        Normalise the echo; else write the filtered energy to ``f_en`` (the renderer's calibration
        of the mean energy reads it).
    f_iq, f_en : ndarray, float32, shapes as ``g_iq``, ``g_en``
        Outputs, written in place.
    row_lo, row_hi : int
        The grid rows to filter.

    Returns
    -------
    ndarray
        ``f_iq``.
    """
    rows, cols = g_en.shape
    hl = len(k_lat) // 2
    ha = len(k_ax) // 2
    sm = np.float32(np.sqrt(energy_mean))
    floor = np.float32(_ENERGY_FLOOR * energy_mean)
    n_part = row_hi - row_lo
    n_chunks = min(n_part, _PSF_CHUNKS)
    for ch in nb.prange(n_chunks):
        v_iq = np.zeros(2 * (cols + 2 * hl), np.float32)  # one row after the axial pass, zero-padded
        v_en = np.zeros(cols + 2 * hl, np.float32)
        s_en = np.empty(cols, np.float32)  # the energy row when only the normalised echo is kept
        # rows near the grid's ends read a zero-padded copy of their axial neighbourhood
        pad_iq = np.zeros((2 * ha + 1, 2 * cols), np.float32)
        pad_en = np.zeros((2 * ha + 1, cols), np.float32)
        for r in range(row_lo + (ch * n_part) // n_chunks, row_lo + ((ch + 1) * n_part) // n_chunks):
            if ha <= r < rows - ha:
                src_iq, src_en, r0 = g_iq, g_en, r - ha
            else:
                for t in range(2 * ha + 1):
                    rr = r + t - ha
                    inside = 0 <= rr < rows
                    for q in range(2 * cols):
                        pad_iq[t, q] = g_iq[rr, q] if inside else 0.0
                    for q in range(cols):
                        pad_en[t, q] = g_en[rr, q] if inside else 0.0
                src_iq, src_en, r0 = pad_iq, pad_en, 0
            _axial(k_ax, src_iq, r0, v_iq, 2 * hl)
            _axial(k_ax2, src_en, r0, v_en, hl)
            o_iq = f_iq[r]
            o_en = s_en if normalise else f_en[r]
            for q in range(2 * cols):
                o_iq[q] = _taps(k_lat, v_iq, q, 2)
            for q in range(cols):
                o_en[q] = _taps(k_lat2, v_en, q, 1)
            if normalise:
                for c in range(cols):
                    g = sm / np.sqrt(max(o_en[c], floor))
                    o_iq[2 * c] *= g
                    o_iq[2 * c + 1] *= g
    return f_iq


class PixelMaps(NamedTuple):
    """Where each output pixel reads the beam grid (all (H, W) for :func:`form_bmode`; for
    :func:`form_bmode_linear` the rows' (H,) and the columns' (W,)).

    Attributes
    ----------
    row0, col0 : ndarray of int
        The upper left grid sample.
    frac_row, frac_col : ndarray, float32
        The fractional offsets from it (0 to 1).
    """

    row0: np.ndarray
    col0: np.ndarray
    frac_row: np.ndarray
    frac_col: np.ndarray


class PixelGains(NamedTuple):
    """Per-pixel gains of :func:`form_bmode` (float32, (H, W); ``echo, noise`` (H,) for
    :func:`form_bmode_linear`), linear amplitude factors.

    Attributes
    ----------
    speckle : ndarray
        The interpolation gain times acoustic shadows.
    echo : ndarray
        Attenuation and TGC.
    noise : ndarray
        TGC on the electronic noise.
    """

    speckle: np.ndarray
    echo: np.ndarray
    noise: np.ndarray


class BModeOutput(NamedTuple):
    """What :func:`form_bmode` writes, and how.

    Attributes
    ----------
    table : ndarray, shape (65536,), uint8
        :func:`log_table`.
    fov : ndarray, shape (H, W), uint8
        1 inside the field of view, 0 outside.
    img : ndarray, shape (H, W), uint8
        The B-mode image ``= table[bits(e2) >> 16] * fov``.
    e2 : ndarray, shape (H, W), float32
        The intensity ``|echo|^2``.
    """

    table: np.ndarray
    fov: np.ndarray
    img: np.ndarray
    e2: np.ndarray


@nb.njit(inline="always")
def _pixel_echo(f_iq, r, c, row0, col0, frac_row, frac_col, level, speckle_gain, echo_gain, noise_re, noise_im,
                noise_gain, refl_re, refl_im):
    """The echo (I, Q) of output pixel (r, c) for :func:`form_bmode`, ``refl_*`` its reflector echo.

    Its arguments stay flat (the fields of :func:`form_bmode`'s tuples): passed as tuples into the
    parallel loop, they changed the instructions LLVM chose and a few pixels' last bits."""
    one = np.float32(1.0)
    i = row0[r, c]
    q = 2 * col0[r, c]
    a = frac_col[r, c]
    b = frac_row[r, c]
    sre = (one - b) * ((one - a) * f_iq[i, q] + a * f_iq[i, q + 2]) + b * ((one - a) * f_iq[i + 1, q] + a * f_iq[i + 1, q + 2])
    sim = (one - b) * ((one - a) * f_iq[i, q + 1] + a * f_iq[i, q + 3]) + b * ((one - a) * f_iq[i + 1, q + 1] + a * f_iq[i + 1, q + 3])
    eg = echo_gain[r, c]
    ng = noise_gain[r, c]
    g = level * speckle_gain[r, c] * eg
    return sre * g + refl_re * eg + noise_re[r, c] * ng, sim * g + refl_im * eg + noise_im[r, c] * ng


@nb.njit(parallel=True, fastmath=True, cache=True)
def form_bmode(f_iq, maps, level, gains, noise, refl, refl_box, out, row_lo, row_hi):
    """Scan conversion, gains, noise, envelope and log compression in one pass over the output pixels.

    Per output pixel the speckle is read bilinearly where ``maps`` say;
    ``echo = (speckle level gains.speckle + refl) gains.echo + noise gains.noise``,
    ``out.e2 = |echo|^2`` and ``out.img`` its log compression, 0 outside the field of view.  The
    tuples (plain or named) are unpacked before the parallel loop (see :func:`_pixel_echo`).

    Parameters
    ----------
    f_iq : ndarray, shape (rows, 2 cols), float32
        The filtered, normalised beam grid, I and Q interleaved.
    maps : PixelMaps
        (H, W) each, C-contiguous.
    level : float
        The medium's scatterer level (linear amplitude).
    gains : PixelGains
    noise : (ndarray, ndarray)
        The electronic noise ``(re, im)``, (H, W) float32.
    refl : ndarray, shape (H, 2W), float32
        Complex reflector echoes, I and Q interleaved; non-zero only inside ``refl_box``, reset to
        0 as read.
    refl_box : ndarray of int, shape (4,)
        ``(r0, r1, c0, c1)``.
    out : BModeOutput
        Written in place.
    row_lo, row_hi : int
        The output rows to form (each row is independent: the caller goes in parts).

    Returns
    -------
    ndarray, shape (H, W), uint8
        ``out.img``.
    """
    row0, col0, frac_row, frac_col = maps
    speckle_gain, echo_gain, noise_gain = gains
    noise_re, noise_im = noise
    table, fov, out_img, out_e2 = out
    w = out_img.shape[1]
    bits = out_e2.view(np.uint32)
    level = np.float32(level)
    zero = np.float32(0.0)
    for r in nb.prange(row_lo, row_hi):
        for c in range(w):
            x, y = _pixel_echo(f_iq, r, c, row0, col0, frac_row, frac_col, level, speckle_gain, echo_gain, noise_re,
                               noise_im, noise_gain, zero, zero)
            out_e2[r, c] = x * x + y * y
        if refl_box[0] <= r < refl_box[1]:  # reflector echoes: add them before the envelope
            for c in range(refl_box[2], refl_box[3]):
                if refl[r, 2 * c] != 0.0 or refl[r, 2 * c + 1] != 0.0:
                    x, y = _pixel_echo(f_iq, r, c, row0, col0, frac_row, frac_col, level, speckle_gain, echo_gain,
                                       noise_re, noise_im, noise_gain, refl[r, 2 * c], refl[r, 2 * c + 1])
                    refl[r, 2 * c] = 0.0
                    refl[r, 2 * c + 1] = 0.0
                    out_e2[r, c] = x * x + y * y
        for c in range(w):
            out_img[r, c] = table[bits[r, c] >> 16] * fov[r, c]
    return out_img


@nb.njit(inline="always")
def _linear_pixel_e2(l_iq, r, c, col0, frac_col, level_gain, speckle_gain, noise_re, noise_im, noise_gain, refl_re,
                     refl_im):
    """``|echo|^2`` of output pixel (r, c) for :func:`form_bmode_linear`: ``l_iq`` its row of the
    grid (I, Q interleaved), ``level_gain`` the medium level x the row's echo gain, ``refl_*`` the
    reflector echo there (with its echo gain).  Flat arguments, as :func:`_pixel_echo`'s."""
    q = 2 * col0[c]
    a = frac_col[c]
    g = level_gain * speckle_gain[r, c]
    x = ((np.float32(1.0) - a) * l_iq[q] + a * l_iq[q + 2]) * g + refl_re + noise_re[r, c] * noise_gain
    y = ((np.float32(1.0) - a) * l_iq[q + 1] + a * l_iq[q + 3]) * g + refl_im + noise_im[r, c] * noise_gain
    return x * x + y * y


@nb.njit(parallel=True, fastmath=True, cache=True)
def form_bmode_linear(f_iq, maps, level, gains, noise, refl, refl_box, out, row_lo, row_hi):
    """:func:`form_bmode` for a linear array, whose maps and gains are separable.

    The grid row and the gains depend on the pixel row only (``maps.row0, maps.frac_row,
    gains.echo, gains.noise``: (H,)), the grid column on the pixel column only (``maps.col0,
    maps.frac_col``: (W,)); each output row first interpolates its two grid rows.  The tuples are
    unpacked before the parallel loop (read inside it, they made the kernel 1.3x slower).

    Parameters
    ----------
    f_iq, maps, level, gains, noise, refl, refl_box, out, row_lo, row_hi
        As :func:`form_bmode`, with the separable shapes above.

    Returns
    -------
    ndarray, shape (H, W), uint8
        ``out.img``.
    """
    row0, col0, frac_row, frac_col = maps
    speckle_gain, echo_gain, noise_gain = gains
    noise_re, noise_im = noise
    table, fov, out_img, out_e2 = out
    w = out_img.shape[1]
    n_iq = f_iq.shape[1]
    bits = out_e2.view(np.uint32)
    level = np.float32(level)
    zero = np.float32(0.0)
    for r in nb.prange(row_lo, row_hi):
        i = row0[r]
        b = frac_row[r]
        eg = echo_gain[r]
        ng = noise_gain[r]
        l_iq = np.empty(n_iq, np.float32)  # the two grid rows interpolated to this pixel row
        for q in range(n_iq):
            l_iq[q] = (np.float32(1.0) - b) * f_iq[i, q] + b * f_iq[i + 1, q]
        for c in range(w):
            out_e2[r, c] = _linear_pixel_e2(l_iq, r, c, col0, frac_col, level * eg, speckle_gain, noise_re, noise_im,
                                            ng, zero, zero)
        if refl_box[0] <= r < refl_box[1]:  # recompute the pixels under reflector echoes with them added
            for c in range(refl_box[2], refl_box[3]):
                if refl[r, 2 * c] != 0.0 or refl[r, 2 * c + 1] != 0.0:  # (the box is mostly empty)
                    out_e2[r, c] = _linear_pixel_e2(l_iq, r, c, col0, frac_col, level * eg, speckle_gain, noise_re,
                                                    noise_im, ng, refl[r, 2 * c] * eg, refl[r, 2 * c + 1] * eg)
                    refl[r, 2 * c] = 0.0
                    refl[r, 2 * c + 1] = 0.0
        for c in range(w):
            out_img[r, c] = table[bits[r, c] >> 16] * fov[r, c]
    return out_img
