"""The tracker's confirmed state: evidence over frames that a point follows its echo, not speckle."""
import cv2
import numpy as np
import pytest
from scipy.stats import multivariate_normal

from usvs.pipeline.vision.detect import Detection, DetectorConfig, detect_blobs
from usvs.pipeline.vision.evidence import MAX_FRAME_LLR, EchoEvidence, EvidenceConfig, association_llr
from usvs.pipeline.vision.tracker import Tracker, TrackerConfig


def test_association_llr_is_the_log_ratio_of_the_gaussian_to_the_clutter_density():
    nu, s, lam, p_d = np.array([1.2, -0.7]), np.array([[2.0, 0.3], [0.3, 0.8]]), 2e-3, 0.9
    want = np.log(p_d) + multivariate_normal(np.zeros(2), s).logpdf(nu) - np.log(lam)
    assert association_llr(nu, s, lam, p_d) == pytest.approx(want, rel=1e-9)
    assert association_llr(nu, s, 0.0, p_d) == MAX_FRAME_LLR  # nothing as bright around
    assert association_llr(nu, s, 0.0, p_d, clip=False) == np.inf
    assert association_llr(nu, s, 1e-9, p_d, clip=False) == pytest.approx(want + np.log(lam / 1e-9), rel=1e-9)
    with pytest.raises(ValueError, match="keep_llr"):
        EvidenceConfig(confirm_llr=2.0, keep_llr=3.0)
    with pytest.raises(ValueError, match="detection_prob"):
        EvidenceConfig(detection_prob=1.0)


def test_evidence_hysteresis_and_unseen_frames():
    cfg = EvidenceConfig()
    ev = EchoEvidence(cfg, vouched=True)
    assert ev.confirmed and ev.mean == pytest.approx(cfg.confirm_llr)
    ev.unseen()
    assert ev.confirmed and ev.mean == pytest.approx(cfg.confirm_llr)  # nothing observed: mean kept
    s = np.eye(2) * 4.0
    weak = 1.0 / (2 * np.pi * 4.0) * 0.9 / np.exp(2.0)  # a density giving z = 2 for nu = 0
    for _ in range(6):
        ev.taken([0.0, 0.0], s, weak, 8.0)
    assert not ev.confirmed and ev.mean == pytest.approx(2.0, abs=0.3)
    mid = weak / np.exp(2.0)  # z = 4: above keep_llr, below confirm_llr: not enough to confirm again
    for _ in range(10):
        ev.taken([0.0, 0.0], s, mid, 8.0)
    assert not ev.confirmed and ev.mean == pytest.approx(4.0, abs=0.05)
    fresh = EchoEvidence(cfg)
    assert np.isnan(fresh.mean) and not fresh.confirmed
    fresh.taken([0.0, 0.0], s, 0.0, 8.0)
    assert fresh.confirmed and fresh.mean == MAX_FRAME_LLR  # the mean of the frames it has had


def _det(x, y, var, density):
    return Detection(x, y, np.eye(2) * var, 8.0, 30, False, False, density)


def test_a_point_on_a_grain_as_bright_as_its_gate_is_not_confirmed():
    """Two seeded points: one takes a sharp blob nothing around rivals (confirmed throughout), the
    other a blob as faint as the speckle maxima of its gate (a grain among grains: 10 per 1000 px^2),
    measured to 1.5 px: within a few frames it is tentative, and stays so while that lasts."""
    tr = Tracker(TrackerConfig(n_points=2), seeds=[(100.0, 100.0), (200.0, 100.0)])
    states = []
    for k in range(12):
        est = tr.update([_det(100.0, 100.0, 0.01, 0.0), _det(200.0 + 0.3 * np.sin(k), 100.0, 2.25, 1e-2)])
        states.append((est[0].state, est[1].state))
        assert np.isfinite(est[1].evidence)
    assert all(a == "confirmed" for a, _ in states)
    assert [b for _, b in states[4:]] == ["tentative"] * 8


def _speckle(shape, rng, grain=(1.5, 0.8)):
    """Log-compressed fully developed speckle (60 dB over 255 grey levels), mean grey ~ 120."""
    field = rng.normal(size=shape) + 1j * rng.normal(size=shape)
    k = (0, 0)
    env = np.abs(cv2.GaussianBlur(field.real, k, grain[0], sigmaY=grain[1])
                 + 1j * cv2.GaussianBlur(field.imag, k, grain[0], sigmaY=grain[1]))
    return env / np.mean(env)


def test_clutter_density_tells_a_bright_echo_from_the_speckle_maxima():
    """A 20 dB echo in speckle: the density of maxima at least as bright around it is orders of
    magnitude below that of the brightest speckle maxima (the fitted tail), and both are positive."""
    rng = np.random.default_rng(4)
    env = _speckle((160, 200), rng)
    yy, xx = np.mgrid[:160, :200]
    env = env + 10.0 * np.exp(-0.5 * (((xx - 100.3) / 1.5) ** 2 + ((yy - 80.6) / 0.8) ** 2))  # +20 dB
    grey = np.clip(255.0 / 60.0 * 20.0 * np.log10(env) + 150.0, 0, 255).astype(np.uint8)
    dets = detect_blobs(grey, DetectorConfig(), (1.5, 0.8), [(84, 64, 117, 97)])
    echo = min(dets, key=lambda d: np.hypot(d.x - 100.3, d.y - 80.6))
    assert np.hypot(echo.x - 100.3, echo.y - 80.6) < 1.0
    others = [d.clutter_density for d in dets if d is not echo]
    assert 0.0 < echo.clutter_density < 1e-6
    assert others and min(others) > 1e3 * echo.clutter_density


def test_a_blob_brighter_than_the_echo_is_no_likelier_the_echo_than_the_echo_was():
    """A confirmed point whose echo had z = 4 (contrast 6 dB) loses it and takes a blob 3 dB
    brighter that nothing around rivals (z = 8 alone): its ratio counts as the echo's own (4, less
    the appearance penalty), so the mean never climbs back to confirm_llr; a fainter blob's ratio
    is not capped (the echo's own fluctuations down keep what they have)."""
    cfg = EvidenceConfig()
    s = np.eye(2) * 4.0
    z4 = 1.0 / (2 * np.pi * 4.0) * 0.9 / np.exp(4.0)  # the density giving z = 4 at nu = 0
    ev = EchoEvidence(cfg, vouched=True)
    for _ in range(10):
        ev.taken([0.0, 0.0], s, z4, 6.0)
    assert ev.confirmed and ev.ref_llr == pytest.approx(4.0, abs=1e-9)
    grain = EchoEvidence(cfg, vouched=True)
    grain.__dict__.update({k: v for k, v in ev.__dict__.items() if k != "cfg"})
    for _ in range(4):  # the echo fades: z = 1, tentative
        grain.taken([0.0, 0.0], s, z4 * np.exp(3.0), 6.0)
    assert not grain.confirmed
    for _ in range(20):
        grain.taken([0.0, 0.0], s, 0.0, 9.0)
    assert grain.ref_llr < 4.0  # the fading frames still confirmed lowered it
    assert not grain.confirmed and grain.mean == pytest.approx(grain.ref_llr + grain.appearance_llr(9.0), abs=0.05)
    fainter = z4 * np.exp(-2.0)  # z = 6, a blob 1 dB fainter: kept
    ev.taken([0.0, 0.0], s, fainter, 5.0)
    assert ev.mean > 4.0


def test_a_tracked_speckle_grain_is_not_confirmed_while_an_echo_in_the_same_speckle_is():
    """Detected, not hand-made, blobs: speckle translating 1 px per frame (it moves with the
    tissue, so a grain moves exactly as predicted), one point seeded on a bright speckle grain and
    one on a 20 dB echo moving with it.  The grain (4-6 dB, as bright as the maxima of its gate) has clutter as bright around it (the speckle
    maxima of its search window), and not counting the blob as its own clutter does not make it
    the echo: the grain's point turns tentative within 5 frames and stays so, the echo's stays
    confirmed."""
    rng = np.random.default_rng(7)
    field = _speckle((160, 260), rng)
    yy, xx = np.mgrid[:160, :260]
    field = field + 10.0 * np.exp(-0.5 * (((xx - 150.3) / 1.5) ** 2 + ((yy - 80.6) / 0.8) ** 2))  # +20 dB
    grey = np.clip(255.0 / 60.0 * 20.0 * np.log10(field) + 150.0, 0, 255).astype(np.uint8)
    frames = [np.ascontiguousarray(grey[:, 40 - k: 240 - k]) for k in range(16)]  # moves +1 px / frame
    window = (34, 84, 67, 117)  # speckle only, 60 px from the echo (x = 110.3 in frame 0)
    grain = min(detect_blobs(frames[0], DetectorConfig(), (1.5, 0.8), [window]),
                key=lambda d: np.hypot(d.x - 50.0, d.y - 100.0))  # an ordinary grain, as bright as its gate
    assert 3.0 < grain.contrast_db < 8.0
    tracker = Tracker(TrackerConfig(n_points=2), seeds=[(grain.x, grain.y), (110.3, 80.6)])
    states = []
    for img in frames:
        est = tracker.update(detect_blobs(img, DetectorConfig(), (1.5, 0.8), tracker.search_regions()))
        states.append((est[0].state, est[1].state))
    assert all(e == "confirmed" for _, e in states), states
    assert all(g != "confirmed" for g, _ in states[5:]), states


def test_a_blob_is_not_its_own_clutter():
    """Two equal Gaussian echoes on a black (noise-free) background: in a search window holding one
    of them the density of other maxima as bright is 0 (counted with itself it was 1 / the crop's
    area); in one holding both, the brighter is the fainter's clutter.  And a track whose echo stands alone
    stays confirmed through a 12 dB change of its contrast (the appearance term weighs a contrast
    against clutter only where there is some), which a rivalled one does not."""
    yy, xx = np.mgrid[:120, :200]
    img = np.zeros((120, 200))
    for x0 in (60.3, 75.4):
        img += 180.0 * np.exp(-0.5 * (((xx - x0) / 2.0) ** 2 + ((yy - 60.2) / 1.2) ** 2))
    img = np.clip(img + 20.0, 0, 255).astype(np.uint8)
    alone = detect_blobs(img, DetectorConfig(), (2.0, 1.2), [(50, 50, 68, 71)])
    both = detect_blobs(img, DetectorConfig(), (2.0, 1.2), [(50, 44, 86, 77)])
    assert len(alone) == 1 and abs(alone[0].x - 60.3) < 0.5 and alone[0].clutter_density == 0.0
    assert len(both) == 2 and min(both, key=lambda d: d.contrast_db).clutter_density > 0  # the other is as bright
    s = np.eye(2) * 25.0
    for density, stays in ((0.0, True), (1e-4, False)):
        ev = EchoEvidence(EvidenceConfig(), vouched=True)
        for c in [30.0] * 4 + [36.0, 42.0] * 4:
            ev.taken([1.0, 0.0], s, density, c)
        assert ev.confirmed is stays and ev.ref_alone == (1.0 if stays else 0.0)


def test_a_click_vouches_for_one_frame_not_a_history():
    """A vouched point's prior is one frame at ``confirm_llr``: frames with ``z = 1`` (a blob no
    likelier the echo than a grain) leave it tentative from the second of them (a full window at
    ``confirm_llr`` kept it confirmed through three: inherited, not earned)."""
    cfg = EvidenceConfig()
    ev = EchoEvidence(cfg, vouched=True)
    s = np.eye(2) * 4.0
    z1 = 1.0 / (2 * np.pi * 4.0) * 0.9 / np.exp(1.0)  # the density giving z = 1 at nu = 0
    states = []
    for _ in range(3):
        ev.taken([0.0, 0.0], s, z1, 8.0)
        states.append(ev.confirmed)
    assert states == [True, False, False]


def test_a_seeds_point_confirms_again_only_with_its_echos_reference():
    """A seed's point that never had a confirmed blob (no reference of its echo) is not confirmed
    by strong frames alone, where a point started automatically is; once it has had one it can be."""
    cfg = EvidenceConfig()
    s = np.eye(2) * 0.5
    sharp = 1.0 / (2 * np.pi * 0.5) * 0.9 / np.exp(6.0)  # z = 6 at nu = 0
    seeded, free = EchoEvidence(cfg, seeded=True), EchoEvidence(cfg)
    for _ in range(10):
        seeded.taken([0.0, 0.0], s, sharp, 8.0)
        free.taken([0.0, 0.0], s, sharp, 8.0)
    assert not seeded.confirmed and seeded.ref_db is None and seeded.mean == pytest.approx(6.0)
    assert free.confirmed
    echo = EchoEvidence(cfg, vouched=True)
    echo.taken([0.0, 0.0], s, sharp, 8.0)  # confirmed on its echo: a reference
    for _ in range(4):
        echo.taken([0.0, 0.0], s, sharp * np.exp(6.0), 8.0)  # z = 0: lost it
    assert not echo.confirmed and echo.ref_db == pytest.approx(8.0)
    for _ in range(6):
        echo.taken([0.0, 0.0], s, sharp, 8.0)
    assert echo.confirmed


def _run(seeds, frames):
    tracker = Tracker(TrackerConfig(n_points=len(seeds)), seeds=seeds)
    return [[e.state for e in tracker.update(dets)] for dets in frames]


def test_a_seeded_point_whose_first_blob_is_off_its_click_is_not_confirmed():
    """Two seeds; the first frame's blobs: one on its click, one 5 px from it, both sharp (0.5 px)
    and rarely rivalled (z ~ 5.6 a frame once tracked; a speckle grain beside a faint echo in
    ``usvs bench track``'s 5 dB condition looks so).  The click vouches for its echo at the click:
    the first point is confirmed throughout, the second never (its blob has no reference of the
    clicked echo; a full window of vouched evidence confirmed it for the whole run)."""
    frames = [[_det(100.2 + 0.1 * k, 100.0, 0.25, 1e-3), _det(205.0 + 0.1 * k, 100.0, 0.25, 1e-3)] for k in range(20)]
    states = _run([(100.0, 100.0), (200.0, 100.0)], frames)
    assert all(a == "confirmed" for a, _ in states), states
    assert all(b == "tentative" for _, b in states), states


def test_a_click_goes_stale_while_the_tracker_waits_for_blobs():
    """Seeds whose first frames have no blob: the tracker waits.  A blob on the click one frame
    later is still vouched for (the echo can have moved little), ten frames later it is not (it may
    have moved 50 px under the tracker's motion prior: a blob near a stale click names no echo;
    in the 5 dB condition the first blobs near the clicks came 39-42 frames late, 13-20 px from
    their echoes, and were confirmed)."""
    for late, want in ((1, "confirmed"), (10, "tentative")):
        frames = [[]] * late + [[_det(100.3, 100.0, 0.25, 1e-4)] for _ in range(20)]
        states = [s for (s,) in _run([(100.0, 100.0)], frames)]
        assert states[:late] == ["tentative"] * late
        assert set(states[late:]) == {want}, (late, states)
