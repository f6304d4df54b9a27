"""The two-template fit of overlapping string echoes, and the pair tracker built on it."""
import numpy as np
import pinocchio as pin
import pytest

from usvs.pipeline.vision.detect import DetectorConfig, detect_blobs, estimate_grain_px
from usvs.pipeline.vision.pair_tracker import PairConfig, PairTracker
from usvs.pipeline.vision.pairfit import echo_covariance_px, fit_pair
from usvs.pipeline.servo.probe import ProbeLoop, load_probe_scenario
from usvs.render.probe import FWHM_PER_SIGMA

GREY_PER_NEPER = DetectorConfig().grey_per_neper


@pytest.fixture(scope="module")
def near_join():
    """paper-2's pose where the ideal loop has joined the two crossings, a renderer, and a
    function rendering the frame with the image plane moved out of plane by dz (m): the
    crossings (px), the frame and the two echoes' true shapes."""
    sc = load_probe_scenario("paper-2")
    ideal = ProbeLoop(sc, "ideal")
    for _ in range(300):
        ideal.step()
    wMs = ideal.servo.wMn * sc.nMs_true
    loop = ProbeLoop(sc, "images").world
    p = loop.probe

    def frame(dz, index=0):
        M = wMs * pin.SE3(np.eye(3), np.array([0.0, 0.0, dz]))
        f = loop.renderer.render(M, index)
        truth = np.array([[t.echo_x_px, t.echo_y_px] for t in f.truth])
        shapes = [echo_covariance_px(M.rotation.T @ ln.direction, p.lateral_fwhm_m / FWHM_PER_SIGMA,
                                     p.axial_fwhm_m / FWHM_PER_SIGMA, p.sigma_elevation_m, p.pixel_size_m)
                  for ln in loop.lines]
        return truth, f.image, shapes

    return frame


@pytest.mark.parametrize("dz_mm", [-0.5, 0.0, 0.25, 0.5])
def test_fit_measures_both_crossings_inside_one_blob(near_join, dz_mm):
    truth, image, shapes = near_join(dz_mm * 1e-3, index=int(10 * dz_mm) + 8)
    sep = np.hypot(*(truth[0] - truth[1]))
    assert 0.3 < sep < 5.0  # closer than the detector's merge distance: one blob or two touching
    off = np.array([0.7, -0.7])
    fit = fit_pair(image, truth[0] + off, truth[1] - off, *shapes, GREY_PER_NEPER, shape_prior=3.0)
    assert fit.ok, fit.why
    # the compact bright echo to a tenth of a pixel, the faint streak under it to half a pixel
    # (24 noise realisations at these four separations: 0.09 and 0.42 px at most)
    assert np.hypot(*(fit.p1 - truth[0])) < 0.15 and np.hypot(*(fit.p2 - truth[1])) < 0.5
    assert np.all(np.linalg.eigvalsh(fit.var1) > 0) and np.sqrt(np.linalg.eigvalsh(fit.var2).max()) < 1.0


def test_the_detector_sees_one_blob_where_the_fit_sees_two(near_join):
    truth, image, shapes = near_join(-0.5e-3, index=7)
    mid = truth.mean(axis=0)
    dets = detect_blobs(image, DetectorConfig(), estimate_grain_px(image))
    assert sum(np.hypot(d.x - mid[0], d.y - mid[1]) < 6.0 for d in dets) == 1
    fit = fit_pair(image, mid + 0.3, mid - 0.3, *shapes, GREY_PER_NEPER, shape_prior=3.0)
    assert fit.ok and np.hypot(*(fit.p1 - truth[0])) < 0.15 and np.hypot(*(fit.p2 - truth[1])) < 0.5


def test_identity_comes_from_the_echo_shapes(near_join):
    """Started the wrong way round, the fit still puts each string's point at its own crossing:
    one echo is compact, the other stretched along its string."""
    truth, image, shapes = near_join(0.0, index=11)
    assert np.hypot(*(truth[0] - truth[1])) < 2.5
    fit = fit_pair(image, truth[1], truth[0], *shapes, GREY_PER_NEPER, shape_prior=3.0)
    assert fit.ok and np.hypot(*(fit.p1 - truth[0])) < 0.15 and np.hypot(*(fit.p2 - truth[1])) < 0.5


def test_echo_shape_is_psf_plus_elevation_streak():
    u = np.array([0.6, 0.0, 0.8])  # tilted in x: the streak runs along x
    cov = echo_covariance_px(u, 1e-3, 0.2e-3, 2e-3, (0.5e-3, 0.5e-3))
    streak = 2e-3 * 0.6 / 0.8 / 0.5e-3
    np.testing.assert_allclose(cov, np.diag([(1e-3 / 0.5e-3) ** 2 + streak**2, (0.2e-3 / 0.5e-3) ** 2]), atol=1e-12)
    # a convex probe's beam turned by 30 deg: the axial sigma lies along the beam
    cov = echo_covariance_px([0.0, 0.0, 1.0], 1e-3, 0.2e-3, 2e-3, (1e-3, 1e-3), np.radians(30.0))
    beam = np.array([np.sin(np.radians(30.0)), np.cos(np.radians(30.0))])
    assert beam @ cov @ beam == pytest.approx(0.2**2)


def test_bad_input_is_a_failed_fit_not_a_crash(near_join):
    truth, image, shapes = near_join(0.0)
    assert fit_pair(image, [np.nan, 1.0], truth[1], *shapes, GREY_PER_NEPER).why == "no starting positions"
    assert fit_pair(image, [3.0, 3.0], [4.0, 4.0], *shapes, GREY_PER_NEPER).why == "window outside the image"
    with pytest.raises(ValueError, match="2-D grey-level frame"):
        fit_pair(np.dstack([image] * 3), truth[0], truth[1], *shapes, GREY_PER_NEPER)
    blank = np.full_like(image, 20)  # no echo at all
    blank[::3, ::2] = 24
    assert not fit_pair(blank, truth[0], truth[1], *shapes, GREY_PER_NEPER).ok


def test_pair_tracker_follows_the_model_then_gives_up_and_hands_back(near_join):
    truth, image, shapes = near_join(0.0)
    pt = PairTracker(GREY_PER_NEPER, PairConfig(max_misses=5))
    pt.start(truth, shapes)
    got = pt.step(image, np.zeros((2, 2)), [np.zeros((2, 2))] * 2)
    assert got.states == ["fitted", "fitted"] and np.max(np.hypot(*(got.xy - truth).T)) < 0.5
    blank = np.full_like(image, 20)
    states = [pt.step(blank, np.full((2, 2), 0.1), [np.zeros((2, 2))] * 2).states[0] for _ in range(6)]
    assert states == ["merged"] * 5 + ["lost"] and not pt.active  # coasted on the model's motion, then gave up
    pt.start(truth, shapes)
    assert pt.step(image, np.array([[-30.0, 0.0], [30.0, 0.0]]), [np.zeros((2, 2))] * 2) is None  # apart: done
    assert not pt.active
