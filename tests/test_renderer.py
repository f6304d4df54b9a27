import dataclasses

import numpy as np
import pinocchio as pin
import pytest
from scipy import stats

from usvs.render import Line, Medium, Probe, Renderer, Scene, load_scenario, string_phantom, tissue, water
from usvs.render.scene import Reflector

from conftest import autocov_fwhm


def _corr(a, b):
    a = a.astype(np.float64).ravel() - a.mean()
    b = b.astype(np.float64).ravel() - b.mean()
    return float(a @ b / np.sqrt((a @ a) * (b @ b)))


def test_same_pose_same_frame(tissue_renderer, paper_pose):
    a = tissue_renderer.render(paper_pose, 4, with_envelope=True)
    b = tissue_renderer.render(paper_pose, 4, with_envelope=True)
    assert np.array_equal(a.image, b.image)
    assert np.array_equal(a.envelope, b.envelope)


def test_speckle_is_fully_developed_rayleigh(tissue_renderer):
    # envelope before log compression, homogeneous region: mean/std = 1.91 +- 0.05, KS <= 0.05
    for k in range(3):
        pose = pin.SE3(pin.exp3(np.array([0.4 * k, 1.0, -0.3])), np.array([0.05 * k, 0.01, -0.02]))
        env = tissue_renderer.render(pose, 0, with_envelope=True).envelope[40:-40, 40:-40].ravel().astype(np.float64)
        snr = env.mean() / env.std()
        assert abs(snr - 1.913) <= 0.05, snr
        sigma = np.sqrt(np.mean(env**2) / 2.0)
        ks = stats.kstest(env, "rayleigh", args=(0.0, sigma)).statistic
        assert ks <= 0.05, ks


@pytest.mark.parametrize("pixel_m", [0.1e-3, 0.25e-3])
def test_speckle_stays_fully_developed_at_other_pixel_sizes(pixel_m):
    probe = Probe(width_px=400, height_px=400, pixel_size_m=(pixel_m, pixel_m), noise_db=-300, tgc_db_cm_mhz=0)
    r = Renderer(probe, Scene("tissue", Medium("tissue", 0.0, 0.0, (), 1.0, 5)))
    env = r.render(pin.SE3(pin.exp3(np.array([0.2, 0.3, 0.1])), np.zeros(3)), 0, with_envelope=True).envelope
    env = env[20:-20, 20:-20].ravel().astype(np.float64)
    assert abs(env.mean() / env.std() - 1.913) <= 0.05


def test_speckle_grain_follows_psf():
    # pixels finer than the PSF: intensity autocovariance FWHM = configured FWHM within 20 %
    px = 0.1e-3
    probe = Probe(width_px=512, height_px=512, pixel_size_m=(px, px), noise_db=-300, tgc_db_cm_mhz=0)
    r = Renderer(probe, Scene("tissue", Medium("tissue", 0.0, 0.0, (), 1.0, 3)))
    ax, lat = [], []
    for k in range(3):
        pose = pin.SE3(pin.exp3(np.array([0.3 * k, 0.5, 0.1])), np.array([0.01 * k, 0.02, 0.03]))
        inten = r.render(pose, 0, with_envelope=True).envelope.astype(np.float64) ** 2
        ax.append(autocov_fwhm(inten, 0) * px)
        lat.append(autocov_fwhm(inten, 1) * px)
    assert np.mean(ax) == pytest.approx(probe.axial_fwhm_m, rel=0.2)
    assert np.mean(lat) == pytest.approx(probe.lateral_fwhm_m, rel=0.2)


@pytest.mark.parametrize("axis,k", [(0, 7), (1, 5)])
def test_in_plane_shift_moves_speckle_with_the_tissue(tissue_renderer, axis, k):
    p = tissue_renderer.probe
    pose = pin.SE3(pin.exp3(np.array([0.3, -0.2, 0.9])), np.array([0.01, 0.02, 0.0]))
    step = np.zeros(3)
    step[axis] = k * p.pixel_size_m[axis]
    moved = pose * pin.SE3(np.eye(3), step)  # probe moved by +k px in its own frame
    a = tissue_renderer.render(pose, 0).image.astype(np.float64)
    b = tissue_renderer.render(moved, 0).image.astype(np.float64)
    # the tissue appears shifted by -k px in the moved image
    if axis == 0:
        c = _corr(a[50:-50, 50 + k:-50], b[50:-50, 50:-50 - k])
    else:
        c = _corr(a[50 + k:-50, 50:-50], b[50:-50 - k, 50:-50])
    assert c >= 0.9, c


def test_out_of_plane_motion_decorrelates_over_the_beam_width(tissue_renderer):
    p = tissue_renderer.probe
    pose = pin.SE3(pin.exp3(np.array([0.3, -0.2, 0.9])), np.array([0.01, 0.02, 0.0]))
    a = tissue_renderer.render(pose, 0, with_envelope=True).envelope

    def corr_at(dz):
        b = tissue_renderer.render(pose * pin.SE3(np.eye(3), np.array([0, 0, dz])), 0, with_envelope=True).envelope
        return _corr(a[20:-20, 20:-20], b[20:-20, 20:-20])

    fwhm = p.elevation_fwhm_m
    assert corr_at(fwhm) < 0.3
    # ... and gradually, over the beam width, not at once
    assert corr_at(0.2 * fwhm) > 0.6
    assert corr_at(0.2 * fwhm) > corr_at(0.5 * fwhm) > corr_at(fwhm)


def _blob_stats(image, x, y, half=40, thresh=0.5):
    r0, c0 = int(round(y)) - half, int(round(x)) - half
    patch = image[max(r0, 0): r0 + 2 * half, max(c0, 0): c0 + 2 * half].astype(np.float64)
    m = patch > thresh * patch.max()
    rr, cc = np.nonzero(m)
    w = patch[m]
    cy, cx = (rr * w).sum() / w.sum() + max(r0, 0), (cc * w).sum() / w.sum() + max(c0, 0)
    cov = np.cov(np.stack([cc, rr]), aweights=w)
    return cx, cy, cov


def test_strings_in_water_are_bright_blobs_at_the_true_crossing():
    sc = load_scenario("strings")
    r = Renderer(sc.probe, sc.scene)
    f = r.render(sc.start, 0, with_envelope=True)
    assert [t.visible for t in f.truth] == [True, True]
    floor = np.median(f.image)
    assert floor < 60  # the tank is nearly anechoic
    per_db = 255.0 / sc.probe.dynamic_range_db
    for t in f.truth:
        cx, cy, _ = _blob_stats(f.envelope, t.x_px, t.y_px)
        assert abs(cx - t.x_px) < 1.5 and abs(cy - t.y_px) < 2.5, (t.name, cx, cy, t.x_px, t.y_px)
        r_, c_ = int(round(t.y_px)), int(round(t.x_px))
        assert f.image[r_ - 1: r_ + 2, c_ - 1: c_ + 2].max() > floor + 20 * per_db  # >= 20 dB above the floor


def test_oblique_string_echo_is_stretched_by_beam_thickness_times_tan_tilt():
    probe = Probe(width_px=400, height_px=400, pixel_size_m=(1e-4, 1e-4), noise_db=-200, tgc_db_cm_mhz=0)
    lengths = {}
    for tilt_deg in (0.0, 30.0):
        t = np.deg2rad(tilt_deg)
        line = Line([0, 0, 0], [np.sin(t), 0, np.cos(t)], "s")  # tilted towards the lateral axis
        scene = string_phantom([line], medium=Medium("water", None, 0.0), tank_floor_z_m=None)
        f = Renderer(probe, scene).render(pin.SE3.Identity(), 0, with_envelope=True)
        _, _, cov = _blob_stats(f.envelope, 200, 200, half=80, thresh=0.5)
        lengths[tilt_deg] = np.sqrt(cov[0, 0]) * 1e-4  # lateral spread, m (std over the half-max blob)
    # half-max extent along the projection ~ elevation FWHM * tan(tilt); a uniform segment of length
    # L has std L / sqrt(12); the PSF adds its own lateral spread in quadrature
    expected = probe.elevation_fwhm_m * np.tan(np.deg2rad(30.0)) / np.sqrt(12.0)
    stretch = np.sqrt(max(lengths[30.0] ** 2 - lengths[0.0] ** 2, 0.0))
    assert stretch == pytest.approx(expected, rel=0.35), (stretch, expected)


def test_parallel_line_and_outside_crossing_are_reported_not_visible():
    lines = [Line([0, 0, 0.0], [1, 0, 0], "in_plane"), Line([1.0, 0, 0], [0, 0, 1], "far_away")]
    scene = string_phantom(lines, medium=water(), tank_floor_z_m=None)
    f = Renderer(Probe(width_px=200, height_px=160), scene).render(pin.SE3.Identity(), 0)
    by = {t.name: t for t in f.truth}
    assert not by["in_plane"].visible and "parallel" in by["in_plane"].reason
    assert not by["far_away"].visible and "field of view" in by["far_away"].reason
    assert np.isfinite(f.image).all()


def test_convex_probe_scan_converts_to_a_sector():
    sc = load_scenario("strings", geometry="convex", medium="tissue")
    r = Renderer(sc.probe, sc.scene)
    f = r.render(sc.start, 0)
    assert f.image[0, 0] == 0 and f.image[0, -1] == 0  # outside the sector
    assert f.image[sc.probe.height_px - 20, sc.probe.width_px // 2] > 0
    assert not f.truth[0].visible and f.truth[0].reason == "outside the field of view"
    assert r.fov_mask.mean() < 0.9


def test_instrument_jaws_reverberate_and_shadow():
    sc = load_scenario("instrument")
    r = Renderer(sc.probe, sc.scene)
    f = r.render(sc.start, 0)
    jaws = [t for t in f.truth if t.kind == "jaw"]
    assert all(t.visible for t in jaws)
    img = f.image.astype(np.float64)
    per_db = 255.0 / sc.probe.dynamic_range_db
    for t in jaws:
        c, row = int(round(t.echo_x_px)), int(round(t.echo_y_px))
        above = img[row - 30: row - 10, c - 1: c + 2].mean()  # heart wall above the jaw
        assert img[row - 1: row + 2, c - 1: c + 2].max() > above + 20 * per_db  # >= 20 dB echo
        tail = img[row + 5: row + 15, c - 1: c + 2].mean()  # comet tail right below the jaw
        assert tail > above + 40
    # shadow: deep below each jaw, darker than tissue beside them at the same depth
    deep = slice(sc.probe.height_px - 60, sc.probe.height_px - 10)
    for t in jaws:
        c = int(round(t.x_px))
        assert img[deep, c - 1: c + 2].mean() < img[deep, c + 60: c + 100].mean() - 20


def test_tissue_scene_has_dark_blood_pool():
    sc = load_scenario("instrument")
    f = Renderer(sc.probe, sc.scene).render(sc.start, 0)
    img = f.image.astype(np.float64)
    assert img[300:340, 250:330].mean() < img[30:70, 250:330].mean() - 40  # pool vs heart wall


def test_noise_changes_with_frame_index_echoes_do_not():
    sc = load_scenario("strings")  # water: the noise floor is what is seen
    r = Renderer(sc.probe, sc.scene)
    a, b = r.render(sc.start, 0, with_envelope=True), r.render(sc.start, 1, with_envelope=True)
    assert not np.array_equal(a.image, b.image)
    for t in a.truth:  # string echoes >= 20 dB above the noise: they change by less than 10 %
        rr, cc = int(round(t.echo_y_px)), int(round(t.echo_x_px))
        ea, eb = a.envelope[rr, cc], b.envelope[rr, cc]
        assert abs(ea - eb) < 0.1 * ea


def test_rendering_runs_in_constant_memory(tissue_renderer):
    import tracemalloc

    pose = pin.SE3(pin.exp3(np.array([0.3, -0.2, 0.9])), np.array([0.01, 0.02, 0.0]))
    for i in range(3):
        tissue_renderer.render(pose, i)
    tracemalloc.start()
    base = tracemalloc.get_traced_memory()[0]
    for i in range(30):
        tissue_renderer.render(pose, i)
    grown = tracemalloc.get_traced_memory()[0] - base
    tracemalloc.stop()
    assert grown < 2e6, grown  # bytes: nothing accumulates per frame


def test_probe_parameters_are_checked():
    with pytest.raises(ValueError, match="probe.geometry"):
        Probe(geometry="phased")
    with pytest.raises(ValueError, match="probe.center_frequency_hz"):
        Probe(center_frequency_hz=-1)
    with pytest.raises(ValueError, match="probe.pixel_size_m"):
        Probe(pixel_size_m=(0.0, 1e-4))


def test_probe_resolution_formulas():
    p = Probe(center_frequency_hz=5e6, fractional_bandwidth=0.6, f_number=2.0)
    assert p.wavelength_m == pytest.approx(1540 / 5e6)
    assert p.axial_fwhm_m == pytest.approx(1540 * 4 * np.log(2) / np.pi / (2 * 3e6))
    assert p.lateral_fwhm_m == pytest.approx(2 * 1540 / 5e6)


def test_tank_floor_echo_where_the_plane_cuts_it():
    # probe looking straight down (depth +y_s along world -z) at a floor 0.06 m below its centre
    probe = Probe(width_px=200, height_px=300, pixel_size_m=(5e-4, 5e-4), noise_db=-35, tgc_db_cm_mhz=0)
    scene = string_phantom([], medium=water(), tank_floor_z_m=-0.06)
    wMs = pin.SE3(np.array([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]]), np.zeros(3))  # y_s -> -z_0
    f = Renderer(probe, scene).render(wMs, 0)
    row = 150 + 0.06 / 5e-4  # image centre row + depth of the floor
    profile = f.image[:, 50:150].mean(axis=1)
    assert abs(int(np.argmax(profile)) - row) <= 2
    assert profile.max() > np.median(profile) + 100


def test_echo_comes_from_the_proximal_surface_of_a_thick_string():
    probe = Probe(width_px=200, height_px=200, pixel_size_m=(5e-5, 5e-5), noise_db=-200, tgc_db_cm_mhz=0,
                  center_frequency_hz=7.5e6)
    rows = {}
    for d in (1e-4, 2e-3):
        scene = string_phantom([Line([0, 0, 0], [0, 0, 1], "s")], medium=Medium("water", None, 0.0),
                               diameter_m=d, tank_floor_z_m=None)
        f = Renderer(probe, scene).render(pin.SE3.Identity(), 0, with_envelope=True)
        rows[d] = np.argmax(f.envelope[:, 100])
    # the 2 mm string's echo is ~ (2 - 0.1) / 2 mm = 19 px higher (towards the probe)
    assert rows[1e-4] - rows[2e-3] == pytest.approx(0.95e-3 / 5e-5, abs=1.5)


def test_echo_keeps_its_interference_with_the_speckle_as_the_probe_moves():
    """A string and the tissue are both fixed in the world: moving the probe a quarter wavelength
    along its beam (half a carrier turn, round trip) moves both, and the echo's interference with
    the speckle under it is unchanged.  (An echo without the carrier phase of its range beat with
    the speckle every half wavelength of axial motion: its energy changed by >= 40 % here.)"""
    base = Probe(width_px=320, height_px=320, center_frequency_hz=5e6, fractional_bandwidth=0.6, f_number=2.0,
                 elevation_fwhm_m=2.5e-3, tgc_db_cm_mhz=0.0, noise_db=-200.0)
    lam = base.wavelength_m
    probe = dataclasses.replace(base, pixel_size_m=(lam / 4, lam / 4))  # the quarter wavelength: one pixel
    scene = Scene("echo in tissue", tissue(seed=5), (Reflector(Line([0, 0, 0], [0, 0, 1.0], "s"), "string", 3.0, 2e-4),))
    r = Renderer(probe, scene)
    for k in range(4):
        energy = []
        for dy in (0.0, lam / 4):
            f = r.render(pin.SE3(np.eye(3), np.array([0.0, -k * 0.37 * lam - dy, 0.0])), 0, with_envelope=True)
            t = f.truth[0]
            y, x = int(round(t.echo_y_px)), int(round(t.echo_x_px))
            energy.append(float((f.envelope[y - 2: y + 3, x - 3: x + 4] ** 2).sum()))
        assert max(energy) / min(energy) < 1.1, (k, energy)


def test_cell_enumeration_keeps_every_cell_that_meets_the_slab():
    """The splat visits, per strip, the rows of cell columns clipped to the box's projection and
    each column clipped to the box: every cell whose cube meets the box must be visited (sampled
    points of random boxes, at random poses, all fall in enumerated cells)."""
    from usvs.render.slab import column_coefficients, column_ranges, hull_segments, row_range, slab_cells

    rng = np.random.default_rng(11)
    c = 0.0016
    for trial in range(30):
        R = np.ascontiguousarray(pin.exp3(rng.normal(size=3)))
        t = rng.normal(size=3) * 0.05
        lo_box = rng.uniform(-0.02, 0.0, size=3)
        box = np.stack([lo_box, lo_box + rng.uniform(0.002, 0.03, size=3)], axis=1)[None]  # (1, 3, 2)
        axes, lo, hi, corners = slab_cells(R, t, c, box)
        ka, aa, ab = axes
        seg, ends = hull_segments(corners[0], aa, ab)
        coef = column_coefficients(R, t, c, box[0], axes)
        # points inside the box, in the world frame: p_0 = R^T (p_s - t)
        p_s = box[0, :, 0] + rng.uniform(size=(4000, 3)) * (box[0, :, 1] - box[0, :, 0])
        cells = np.floor(((p_s - t) @ R) / c).astype(np.int64)
        for cell in cells[:400]:
            ca, cb, ck = cell[aa], cell[ab], cell[ka]
            cb0, cb1 = row_range(seg, ends, ca * c, (ca + 1) * c, c, lo[0, ab], hi[0, ab])
            assert cb0 <= cb <= cb1, (trial, cell)
            k0, k1 = np.empty(3, np.int64), np.empty(3, np.int64)  # the column and its two neighbours
            column_ranges(coef, lo[0, ka], hi[0, ka], ca * c, cb - 1, 3, c, k0, k1)
            assert k0[1] <= ck <= k1[1], (trial, cell)


def test_a_new_scene_moves_the_echoes():
    """A servo replaces the renderer's scene every frame (the jaws move): the frame must be the
    new scene's, as a fresh renderer of it draws it."""
    sc = load_scenario("strings")
    moved = string_phantom([Line((0.0, 0.004, 0.0), (1, 0, 0), "string1"), Line((0.003, 0, 0), (0, 1, 0), "string2")],
                           sc.scene.medium)
    r = Renderer(sc.probe, sc.scene)
    before = r.render(sc.start, 0).image
    r.scene = moved
    after = r.render(sc.start, 0).image
    fresh = Renderer(sc.probe, moved).render(sc.start, 0).image
    assert np.array_equal(after, fresh)
    assert np.abs(after.astype(int) - before.astype(int)).max() > 100  # the string echoes moved
    with pytest.raises(ValueError, match="medium"):  # the speckle calibration belongs to the medium
        r.scene = string_phantom(None, tissue())


def test_frames_do_not_depend_on_the_thread_count(paper_pose):
    """The scatter kernel fills SPLAT_STRIPS row strips of the beam grid in parallel whatever the
    thread count, so that a frame is bit-identical on any machine (with two strips per thread, 1,
    2 or 3 threads gave grids differing at the strips' edges, and calibrations of the same seed
    that converged on one machine and lost a crossing on another)."""
    import numba as nb

    from usvs.render.bmode_setup import SPLAT_STRIPS

    probe = Probe(width_px=240, height_px=200)
    scene = string_phantom(medium=tissue())
    threads = sorted({1, nb.config.NUMBA_NUM_THREADS})
    images, grids = [], []
    saved = nb.get_num_threads()
    try:
        for n in threads:
            nb.set_num_threads(n)
            r = Renderer(probe, scene)
            assert len(r._strip_rows) == SPLAT_STRIPS + 1
            images.append(r.render(paper_pose, 3).image)
            grids.append(r._g[0][: r.grid_shape[0]].copy())
    finally:
        nb.set_num_threads(saved)
    assert np.abs(grids[0]).max() > 0
    for g, im in zip(grids[1:], images[1:]):
        assert np.array_equal(g, grids[0])
        assert np.array_equal(im, images[0])


def test_convex_echo_window_holds_the_tilted_psf(monkeypatch):
    """A convex array's PSF is tilted by the beam angle: each echo point is imaged in a window
    holding its tilted ellipse (rendering with a window twice as wide changes no grey level by more
    than 2; the axial-only window used before changed string echoes by up to 49)."""
    import usvs.render.bmode as bmode

    sc = load_scenario("strings", geometry="convex", medium="water")
    r = Renderer(sc.probe, sc.scene)
    pose = sc.motion.pose(30)
    assert any(t.visible for t in r.ground_truth(pose))
    default = r.render(pose, 0).image.astype(int)
    monkeypatch.setattr(bmode, "_ECHO_WINDOW_SIGMA", 2.0 * bmode._ECHO_WINDOW_SIGMA)
    wider = r.render(pose, 0).image.astype(int)
    assert np.abs(default - wider).max() <= 2
