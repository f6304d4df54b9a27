"""The imaging mask, the grain estimate on real-like frames, and the detector inside a mask (issue 21)."""
import json
import time
from pathlib import Path

import cv2
import numpy as np
import pinocchio as pin
import pytest

from usvs.pipeline.cli import main
from usvs.pipeline.vision.detect import DEFAULT_GRAIN_PX, DetectorConfig, detect_blobs, estimate_grain
from usvs.pipeline.vision.mask import imaging_mask, parse_roi, read_mask, roi_mask, sector_apex
from usvs.render import Line, Probe, Renderer, Scene, tissue
from usvs.render.scene import Reflector

DATA = Path(__file__).parent / "data" / "plus"
FIRST12 = DATA / "fCal_Test_Calibration_3NWires_fCal2.0.first12.igs.mha"
SEGMENTED = DATA / "FreehandCalibration3NWires_fCal2.0.segmented.csv"
#: the convex probe of these tests: 3.5 MHz, 60 degree sector, 0.4 mm pixels
PROBE = Probe(geometry="convex", width_px=320, height_px=256, pixel_size_m=(4e-4, 4e-4), center_frequency_hz=3.5e6,
              convex_radius_m=0.04, sector_deg=60.0)
FRAMES = 6
STEP_M = 3e-4  # the probe's in-plane step between frames


@pytest.fixture(scope="module")
def convex_run():
    """Six rendered convex-probe frames in tissue (usvs's renderer) with two string echoes, the probe
    stepping sideways, and the same frames with a scanner's burned-in overlays drawn in the black
    corners outside the sector: text (cv2.putText), a depth ruler with ticks and a grey bar; the
    overlays' pixels; the sector's pixels (the probe's field of view)."""
    lines = [Reflector(Line(np.array([x, y, 0.0]), np.array([0.0, 0.0, 1.0]), f"s{i}"), "string", 25.0)
             for i, (x, y) in enumerate([(-0.012, 0.004), (0.02, 0.018)])]
    renderer = Renderer(PROBE, Scene("convex", tissue(seed=4), tuple(lines)))
    frames = [renderer.render(pin.SE3(np.eye(3), np.array([k * STEP_M, 0.0, 0.0])), k) for k in range(FRAMES)]
    overlay = np.zeros((PROBE.height_px, PROBE.width_px), np.uint8)
    cv2.putText(overlay, "US 3.5MHz", (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, 255, 1, cv2.LINE_AA)
    cv2.putText(overlay, "12:03", (262, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, 230, 1, cv2.LINE_AA)
    cv2.line(overlay, (307, 20), (307, 100), 200, 1)  # the depth ruler
    for y in range(20, 101, 10):
        cv2.line(overlay, (300, y), (307, y), 255, 1)
    overlay[20:100, 4:12] = np.linspace(255, 30, 80, dtype=np.uint8)[:, None]  # the grey bar
    drawn = [np.where(overlay > 0, overlay, f.image) for f in frames]
    cols, rows = np.meshgrid(np.arange(PROBE.width_px), np.arange(PROBE.height_px))
    cx, cy = PROBE.center_px
    sector = PROBE.in_field_of_view((cols - cx) * PROBE.pixel_size_m[0], (rows - cy) * PROBE.pixel_size_m[1])
    assert not (sector & (overlay > 0)).any()  # the overlays are outside the sector, as on a scanner
    return frames, drawn, overlay > 0, sector


def test_the_mask_keeps_the_sector_and_leaves_out_burned_in_graphics(convex_run):
    frames, drawn, graphics, sector = convex_run
    m = imaging_mask(drawn)
    assert m.source == "auto"
    assert not (m.inside & graphics).any()
    assert (m.inside & sector).sum() / sector.sum() > 0.99
    # and a colour bar: coloured pixels are graphics wherever they are
    bgr = [cv2.cvtColor(d, cv2.COLOR_GRAY2BGR) for d in drawn]
    for b in bgr:
        b[20:80, 286:292] = (0, 0, 255)  # a red bar, beside the ruler
    mc = imaging_mask(bgr)
    assert not mc.inside[20:80, 286:292].any() and not (mc.inside & graphics).any()


def test_the_sector_gives_the_convex_arrays_apex_and_a_rectangle_none(convex_run):
    """Where the sector's straight sides meet: within 1.5 px of the probe's true apex (160, -100.5);
    PLUS's linear-array water-phantom frames and a rectangle have none."""
    from usvs.pipeline.io.plus import read_plus_sequence

    frames, drawn, graphics, sector = convex_run
    apex = imaging_mask(drawn).apex
    true = (PROBE.center_px[0], PROBE.center_px[1] + PROBE.apex_y_m / PROBE.pixel_size_m[1])
    assert apex is not None and np.hypot(apex[0] - true[0], apex[1] - true[1]) < 1.5
    seq = read_plus_sequence(FIRST12)
    assert imaging_mask([seq.image(k) for k in range(len(seq))]).apex is None
    assert sector_apex(np.pad(np.ones((100, 200), bool), 20)) is None


def test_detection_inside_the_mask_finds_the_echoes_and_nothing_on_the_overlays(convex_run):
    frames, drawn, graphics, sector = convex_run
    m = imaging_mask(drawn).inside
    near_graphics = cv2.dilate(graphics.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    unmasked_on_graphics = 0
    for fr, img in zip(frames, drawn):
        grain = estimate_grain(img, m)
        dets = detect_blobs(img, DetectorConfig(), grain[:2], mask=m)
        assert not any(near_graphics[int(round(d.y)), int(round(d.x))] for d in dets)
        for t in fr.truth:
            assert min(np.hypot(d.x - t.echo_x_px, d.y - t.echo_y_px) for d in dets[:4]) < 1.5
        unmasked = detect_blobs(img, DetectorConfig(), grain[:2])
        unmasked_on_graphics += sum(near_graphics[int(round(d.y)), int(round(d.x))] for d in unmasked)
    assert unmasked_on_graphics > 0  # what the mask is for: without it the ruler and text are blobs


def test_the_grain_is_the_speckles_inside_the_mask(convex_run):
    """On the framed speckle the estimate with the mask is the one on the sector's interior alone
    (the overlays, the black corners and the sector's edge do not count: before the edge was left
    out, it made this estimate 24 % / 38 % coarser)."""
    frames, drawn, graphics, sector = convex_run
    m = imaging_mask(drawn).inside
    with_overlays = estimate_grain(drawn[0], m)
    interior = cv2.erode(sector.astype(np.uint8), np.ones((31, 31), np.uint8)) > 0
    clean = estimate_grain(frames[0].image, interior)
    assert with_overlays.source == clean.source == "speckle"
    assert abs(with_overlays.x - clean.x) < 0.05 * clean.x and abs(with_overlays.y - clean.y) < 0.05 * clean.y


def test_on_a_water_phantom_the_grain_is_the_echoes_and_detection_is_fast():
    """PLUS's fCal frames: black (0) nearly everywhere, no speckle and no noise to measure a grain
    on.  The grain is the dots' own half width (not the 6 px cap the speckle estimate ran into),
    the detector with the mask finds fCal's 9 dots of frame 0 within 4 px of its segmentation, and
    takes well under 100 ms on the 820 x 616 frame (measured ~13 ms on a shared 2-core machine)."""
    from usvs.pipeline.bench.real import read_plus_segmentation
    from usvs.pipeline.io.plus import read_plus_sequence

    seq = read_plus_sequence(FIRST12)
    images = [seq.image(k) for k in range(len(seq))]
    m = imaging_mask(images).inside
    grain = estimate_grain(images[0], m)
    assert grain.source == "echoes" and 1.0 < grain.x < 4.0 and 0.5 <= grain.y < 3.0
    detect_blobs(images[0], DetectorConfig(), grain[:2], mask=m)  # compiled
    times = []
    for img in images[:5]:
        t0 = time.perf_counter()
        dets = detect_blobs(img, DetectorConfig(), grain[:2], mask=m)
        times.append(time.perf_counter() - t0)
    assert np.median(times) < 0.1
    plus = read_plus_segmentation(SEGMENTED).points[4]
    for px, py in plus:
        assert min(np.hypot(d.x - px, d.y - py) for d in dets) < 4.0


def test_a_frame_without_speckle_or_echoes_gets_the_documented_default():
    g = estimate_grain(np.zeros((200, 300), np.uint8))
    assert (g.x, g.y, g.source) == (*DEFAULT_GRAIN_PX, "default")


def test_frames_that_do_not_vary_give_the_non_black_part():
    img = np.zeros((100, 120), np.uint8)
    img[30:80, 40:90] = 100
    m = imaging_mask([img, img.copy()])
    assert m.source == "auto-nonblack" and m.inside[50, 60] and not m.inside[5, 5]


def test_a_still_saturated_echo_inside_the_image_is_kept():
    """Under a probe held still a saturated echo does not change either: inside the image's hull
    it is image, not a burned-in graphic (text beside the image still is)."""
    rng = np.random.default_rng(1)
    frames = []
    for _ in range(5):
        f = np.zeros((120, 160), np.uint8)
        f[20:110, 30:130] = rng.integers(10, 120, (90, 100))
        f[60:64, 75:85] = 255  # the still echo
        f[5:12, 135:158] = 255  # text
        frames.append(f)
    m = imaging_mask(frames, hull_margin_px=0)
    assert m.inside[62, 80] and not m.inside[8, 145]


def test_roi_and_mask_file_on_usvs_track(tmp_path, capsys):
    """``--roi`` and ``--mask FILE``: only the dots inside are tracked; bad values are one error line."""
    top = np.zeros((616, 820), np.uint8)
    top[100:250, :] = 255  # fCal's top row of dots
    mask_png = tmp_path / "top.png"
    cv2.imwrite(str(mask_png), top)
    for option in (["--mask", str(mask_png)], ["--roi", "0,100,820,150"]):
        out = tmp_path / "t.csv"
        assert main(["track", str(FIRST12), "--points", "3", "--freehand", "--out", str(out), "--json",
                     "--no-progress", *option]) == 0
        res = json.loads(capsys.readouterr().out)
        assert res["mask"]["bbox_px"][1] >= 100
        ys = [float(r.split(",")[5]) for r in out.read_text().splitlines()[1:] if r.split(",")[5]]
        assert ys and all(100 <= y < 250 for y in ys)
    for option, message in ((["--mask", str(tmp_path / "none.png")], "--mask"), (["--roi", "1,2,3"], "--roi"),
                            (["--roi", "900,0,10,10"], "outside the 820 x 616 frame")):
        assert main(["track", str(FIRST12), "--out", str(tmp_path / "x.csv"), "--no-progress", *option]) == 2
        err = capsys.readouterr().err
        assert err.startswith("usvs: error:") and message in err
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.ones((10, 10), np.uint8))
    with pytest.raises(ValueError, match="10 x 10 px"):
        read_mask(small, (616, 820))
    assert parse_roi("1,2,3,4") == (1, 2, 3, 4) and roi_mask((5, 6), (1, 1, 2, 2)).sum() == 4


def _arc_frame(medium, echo_db: float):
    """A rendered 640 x 480 convex frame (3.5 MHz, 8 mm aperture: sigma_theta = 0.023 rad, 12 px
    along the arc at 500 px from the apex) with string echoes at -28, +28 and 15 deg off axis, and
    the apex (px)."""
    probe = Probe(geometry="convex", width_px=640, height_px=480, pixel_size_m=(3e-4, 3e-4), center_frequency_hz=3.5e6,
                  aperture_m=0.008, convex_radius_m=0.05, sector_deg=70.0)
    apex = (probe.center_px[0], probe.center_px[1] + probe.apex_y_m / probe.pixel_size_m[1])
    refl = []
    for i, (deg, r) in enumerate([(-28, 0.15), (28, 0.15), (15, 0.12)]):
        a = np.deg2rad(deg)
        p = np.array([r * np.sin(a), probe.apex_y_m + r * np.cos(a), 0.0])
        refl.append(Reflector(Line(p, np.array([0.0, 0.0, 1.0]), f"d{i}"), "string", echo_db))
    return Renderer(probe, Scene("arc", medium, tuple(refl))).render(pin.SE3.Identity(), 0), apex


def _errors(frame, config):
    """Per truth point: (error, radial error) px of the nearest detection; radial from ``apex``."""
    dets = detect_blobs(frame.image, config, estimate_grain(frame.image)[:2])
    out = []
    for t in frame.truth:
        d = min(dets, key=lambda d: np.hypot(d.x - t.echo_x_px, d.y - t.echo_y_px))
        out.append(np.hypot(d.x - t.echo_x_px, d.y - t.echo_y_px))
    return np.array(out)


def test_an_arc_shaped_echo_far_off_axis_is_centred_on_the_echo():
    """A convex array's echo in water, smeared along its arc.  The plain centroid of its -6 dB
    region lies 0.9 px from the truth at 28 degrees off axis (along the arc toward the axis: where
    the -6 dB edge of a flat-topped arc falls; the arc's curvature itself, r sigma_w^2 / 2 over the
    region's spread, is 0.05 px).  With the apex the centroid is taken in polar coordinates over the
    arc down to 20 dB (the region's edges on the arc's steep flanks): measured 0.01-0.05 px from
    truth at every start within 2 px; bound 0.15 px (three times the curvature term).  In tissue a
    25 dB echo does not stand 26 dB over its speckle: its peak is fitted in polar coordinates over
    the arc's grain instead (tests/test_arc.py): worst of the three 0.91 px, plain 2.99 px."""
    import dataclasses

    water = dataclasses.replace(tissue(seed=3), background_db=None)
    frame, apex = _arc_frame(water, 25.0)
    plain = _errors(frame, DetectorConfig())
    polar = _errors(frame, DetectorConfig(apex_px=apex))
    assert plain[:2].min() > 0.5  # the off-axis ones, without the apex
    assert polar.max() < 0.15
    tissue_frame, apex = _arc_frame(tissue(seed=3), 25.0)
    assert _errors(tissue_frame, DetectorConfig(apex_px=apex)).max() < 0.5 * _errors(tissue_frame, DetectorConfig()).max()
