"""The blob's sub-pixel position: the peak of a quadratic fitted to the log-compressed image."""
import numpy as np
import pytest

from usvs.pipeline.vision.detect import DetectorConfig, detect_blobs

GRAIN = (1.8, 0.68)  # px: the bench's speckle grain (sigma x, y)


def _echo(x0, y0, contrast_db=30.0, dr_db=60.0, size=48, noise=None):
    """An 8-bit log-compressed frame of a Gaussian echo (amplitude sigma = the grain) at (x0, y0)
    on a flat background (plus ``noise``, a linear amplitude field, when given)."""
    yy, xx = np.mgrid[:size, :size].astype(float)
    amp = 10 ** (contrast_db / 20) * np.exp(-0.5 * (((xx - x0) / GRAIN[0]) ** 2 + ((yy - y0) / GRAIN[1]) ** 2)) + 1.0
    if noise is not None:
        amp = np.abs(amp + noise)
    grey = 20 * np.log10(amp) * 255 / dr_db + 40.0
    return np.clip(np.round(grey), 0, 255).astype(np.uint8)


def _locate(img, x0, y0):
    dets = detect_blobs(img, DetectorConfig(), GRAIN, [(x0 - 8, y0 - 8, x0 + 9, y0 + 9)])
    d = min(dets, key=lambda d: np.hypot(d.x - x0, d.y - y0))
    return d.x, d.y


def test_the_peak_is_unbiased_across_the_pixel_and_continuous():
    """A Gaussian echo (the bench's grain, 30 dB, 8 bits over 60 dB) moved across a pixel in steps
    of 0.05 px: the detection follows within 0.03 px on both axes (the tapered centroid alone was
    pulled 0.086 px towards the pixel centres along the beam, where the echo spans 3 rows) and
    between steps its error changes by under 0.04 px (no jump as a pixel enters or leaves the
    blob; what is left is the 8-bit quantisation)."""
    offsets = np.arange(0.0, 1.0001, 0.05)
    err = []
    for f in offsets:
        x0, y0 = 24.0 + f, 24.0 + 0.6 * f
        x, y = _locate(_echo(x0, y0), x0, y0)
        err.append((x - x0, y - y0))
    err = np.array(err)
    assert np.abs(err).max() < 0.03, err
    assert np.abs(np.diff(err, axis=0)).max() < 0.04


def test_the_peak_outdoes_the_centroid_under_speckle():
    """An echo 20 dB over a speckle of the same grain (a complex Gaussian field filtered to the
    grain, 40 realisations, the echo anywhere in its pixel): the log-peak fit's error is 0.148 px
    RMS; the tapered centroid's, on the same frames, was 0.204 px (and on the bench's default
    condition over 30 speckle seeds 0.253 px against the fit's 0.147)."""
    import cv2

    rng = np.random.default_rng(3)
    err = []
    for _ in range(40):
        field = rng.normal(size=(2, 48, 48))
        sm = [cv2.GaussianBlur(f, (0, 0), GRAIN[0] / np.sqrt(2), sigmaY=GRAIN[1] / np.sqrt(2)) for f in field]
        speckle = (sm[0] + 1j * sm[1]) / np.sqrt(np.mean(sm[0] ** 2 + sm[1] ** 2))
        x0, y0 = 24.0 + rng.random(), 24.0 + rng.random()
        err.append(np.subtract(_locate(_echo(x0, y0, contrast_db=20.0, noise=speckle), x0, y0), (x0, y0)))
    rms = float(np.sqrt(np.mean(np.sum(np.square(err), axis=1))))
    assert rms < 0.175, rms
