"""Probe calibration from a tracked recording: N-wire phantom file, pattern step, solve, exports,
bad input (issue 18, part 2)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin
import pytest

from usvs.control.calibration import (image_to_probe_from_nts, image_to_probe_matrix, linear_image_to_probe,
                                      reprojection_errors_mm, solve_image_to_probe, trimmed_error_stats)
from usvs.pipeline.calib.export import RAS_TO_LPS, write_itk_transform, write_plus_xml
from usvs.pipeline.calib.nwire import find_lines, middle_alpha, pattern_config_for
from usvs.pipeline.calib.phantom import load_phantom, read_transform
from usvs.pipeline.calib.solve import MIN_FRAMES, FrameLines, calibrate_nwire

DATA = Path(__file__).parent / "data" / "plus"
DEVICE_SET = DATA / "PlusDeviceSet_fCal_Sim_SpatialCalibration_2.0.xml"
FCAL_RESULTS = DATA / "FreehandCalibration3NWires_fCal2.0.results.trimmed.xml"
IMAGE_SIZE = (820, 616)  # the fCal 2.0 frames, px (columns, rows)


@pytest.fixture(scope="module")
def phantom():
    return load_phantom(DEVICE_SET)


def _true_calibration():
    """A plausible ImageToProbe (like fCal 2.0's): rotation, origin (mm), pixel size (mm)."""
    R = pin.rpy.rpyToMatrix(0.02, -0.01, -np.pi / 2)
    return R, np.array([11.0, 48.5, -0.4]), (0.0803, 0.0744)


#: the image plane in the fCal 2.0 phantom's frame: image x along -x, image y (depth) along -z
IMAGE_AXES_IN_PHANTOM = np.array([[-1.0, 0, 0], [0, 0, -1], [0, -1, 0]]).T


def _image_to_phantom(rng, s):
    """An image plane across the phantom's wires, tilted a little and shifted, as in a freehand
    sweep: px -> phantom mm (with the pixel scales ``s``)."""
    tilt = pin.rpy.rpyToMatrix(*np.radians(rng.uniform(-12, 12, 3)))
    T = np.eye(4)
    T[:3, :3] = tilt @ IMAGE_AXES_IN_PHANTOM
    center = np.array([IMAGE_SIZE[0] / 2 * s[0], IMAGE_SIZE[1] / 2 * s[1], 0.0])
    T[:3, 3] = np.array([45 + rng.uniform(-3, 3), rng.uniform(10, 30), 10 + rng.uniform(-2, 2)]) - T[:3, :3] @ center
    return T @ np.diag([s[0], s[1], 0.5 * (s[0] + s[1]), 1.0])


def _simulated_frames(phantom, n, noise_px, rng, outliers=()):
    """FrameLines of ``n`` simulated frames (dots with Gaussian noise); the frames in ``outliers``
    get a 3 mm tracking error.  Returns the true ImageToProbe too."""
    R, t, s = _true_calibration()
    M = image_to_probe_matrix(R, t, s)
    frames = []
    while len(frames) < n:
        image_to_phantom = _image_to_phantom(rng, s)
        phantom_to_probe = M @ np.linalg.inv(image_to_phantom)
        lines = _dots_in_image(phantom, M, phantom_to_probe)
        if lines is None:
            continue
        dots = (lines + rng.normal(0, noise_px, lines.shape)).reshape(-1, 2)
        lines, _ = find_lines(rng.permutation(dots), [nw.outer_separation_mm for nw in phantom.nwires],
                              pattern_config_for(phantom))  # the pattern step orders them as in an image
        if len(frames) in outliers:
            phantom_to_probe = phantom_to_probe.copy()
            phantom_to_probe[:3, 3] += [3.0, 0.0, 0.0]
        frames.append(FrameLines(len(frames), lines, "ok", phantom_to_probe))
    return M, frames


def _dots_in_image(phantom, M, phantom_to_probe):
    """The 9 wire crossings' pixels of the image plane under ImageToProbe ``M``: (3, 3, 2) or None."""
    phantom_to_image = np.linalg.inv(M) @ phantom_to_probe
    lines = []
    for nw in phantom.nwires:
        line = []
        for w in nw.wires:
            a = phantom_to_image @ np.r_[w.front_mm, 1.0]
            b = phantom_to_image @ np.r_[w.back_mm, 1.0]
            u = a[2] / (a[2] - b[2])  # z = 0: the image plane
            if not 0 <= u <= 1:
                return None
            line.append((a + u * (b - a))[:2])
        lines.append(line)
    return np.array(lines)


def _rotation_error_deg(Ra, Rb):
    return float(np.degrees(np.linalg.norm(pin.log3(Ra.T @ Rb))))


def test_phantom_definition(phantom):
    assert len(phantom.nwires) == 3
    first = phantom.nwires[0]
    # wire 8 runs from (55, 0, 20) to (35, 40, 20): it meets x = 30 at y = 50 and x = 60 at y = -10
    assert np.allclose(first.w12_mm, [30, 50, 20]) and np.allclose(first.w32_mm, [60, -10, 20])
    assert [nw.outer_separation_mm for nw in phantom.nwires] == pytest.approx([30, 30, 25])
    assert phantom.phantom_to_reference[0, 3] == pytest.approx(15.6642)
    # the middle point at alpha: the wire 8 point whose x is 30 + 30 alpha
    assert first.middle_point_mm(0.5) == pytest.approx([45, 20, 20])


def test_pattern_step_missing_and_spurious_dots(phantom, rng=np.random.default_rng(3)):
    R, t, s = _true_calibration()
    M = image_to_probe_matrix(R, t, s)
    truth = _dots_in_image(phantom, M, M @ np.linalg.inv(_image_to_phantom(rng, s)))
    cfg = pattern_config_for(phantom)
    seps = [nw.outer_separation_mm for nw in phantom.nwires]
    dots = truth.reshape(-1, 2)
    spurious = np.array([[dots[6, 0] + 9.0, dots[6, 1] - 1.0],  # a dot split in two
                         [400.0, 580.0], [120.0, 60.0]])  # the tank floor, a reverberation
    found, why = find_lines(np.vstack([rng.permutation(dots), spurious]), seps, cfg)
    assert why == "ok"
    got = {tuple(np.round(p, 6)) for p in found.reshape(-1, 2)}
    assert got == {tuple(np.round(p, 6)) for p in dots}
    # each line's dots are the truth's (sorted by x), lines top first
    for line in found:
        match = [t for t in truth if np.allclose(np.sort(t[:, 0]), line[:, 0])]
        assert len(match) == 1
    missing, why = find_lines(dots[1:], seps, cfg)
    assert missing is None and "8 dots found, 9 needed" in why
    broken, why = find_lines(np.vstack([np.delete(dots, 4, axis=0), [[10.0, 10.0]]]), seps, cfg)
    assert broken is None and "no 3 parallel lines" in why


def test_middle_alpha_is_fcal_ratio():
    line = np.array([[0.0, 0.0], [3.0, 4.0], [10.0, 0.0]])
    assert middle_alpha(line) == pytest.approx(0.5)


def test_solve_recovers_known_calibration(phantom):
    """A simulated sweep (0.5 px dot noise, two frames with a 3 mm tracking error): ImageToProbe
    within 0.5 mm over the image, 0.5 deg, 0.5 %; the bad frames rejected as outliers."""
    M, frames = _simulated_frames(phantom, 60, 0.5, np.random.default_rng(0), outliers=(7, 31))
    res = calibrate_nwire(frames, phantom)
    sol = res["solution"]
    R, t, s = _true_calibration()
    corners = np.array([[0, 0, 0, 1], [IMAGE_SIZE[0], 0, 0, 1], [0, IMAGE_SIZE[1], 0, 1], [*IMAGE_SIZE, 0, 1]], float)
    assert np.max(np.linalg.norm((corners @ (sol.matrix - M).T)[:, :3], axis=1)) < 0.5
    assert _rotation_error_deg(sol.R, R) < 0.5
    assert np.max(np.abs(np.array(sol.scale_mm) / np.array(s) - 1)) < 0.005
    assert sorted(res["rejected"]) == [7, 31] and all("outlier" in r for r in res["rejected"].values())
    assert res["frames_used"] == 58
    # 3 sigma of the reported uncertainty covers the error in the image origin
    assert np.all(np.abs(sol.t_mm - t) < 3 * sol.sigma_t_mm + 1e-9)
    assert res["labelling"] == ((0, 1, 2), True)  # wire 1 at the larger image x, as in fCal's frames


def test_linear_solve_and_error_statistics():
    rng = np.random.default_rng(1)
    R, t, s = _true_calibration()
    M = image_to_probe_matrix(R, t, s)
    px = rng.uniform(0, 800, (50, 2))
    probe = px @ M[:3, :2].T + M[:3, 3]
    assert np.allclose(linear_image_to_probe(px, probe), M, atol=1e-9)
    assert np.allclose(reprojection_errors_mm(M, px, probe), 0, atol=1e-9)
    st = trimmed_error_stats(np.r_[np.ones(19), 100.0])  # the largest 5 % left out, as PLUS does
    assert st["mean"] == 1.0 and st["n"] == 19
    fid = np.repeat(np.arange(10), 5)
    sol = solve_image_to_probe(px, probe + rng.normal(0, 0.05, probe.shape), fid)
    assert np.allclose(sol.matrix, M, atol=0.05) and not sol.rejected


def test_too_few_frames_says_why(phantom):
    _, frames = _simulated_frames(phantom, 6, 0.3, np.random.default_rng(2))
    frames += [FrameLines(6 + k, None, "8 dots found, 9 needed", None) for k in range(5)]
    frames += [FrameLines(11, None, "ProbeToTrackerTransform status not OK", None)]
    with pytest.raises(ValueError, match=rf"6 usable frames of 12, at least {MIN_FRAMES} needed; rejected: "
                                         r"5 x 8 dots found, 9 needed, 1 x ProbeToTrackerTransform status not OK"):
        calibrate_nwire(frames, phantom)


@pytest.mark.parametrize("content, message", [
    (None, "no such phantom file"),
    ("<PlusConfiguration><DataCollection/></PlusConfiguration>", "no <PhantomDefinition>"),
    ("<PlusConfiguration><PhantomDefinition><Geometry><Pattern Type=\"CoplanarParallelWires\"/></Geometry>"
     "</PhantomDefinition></PlusConfiguration>", "no Pattern of Type=\"NWire\" \\(only CoplanarParallelWires\\)"),
    ("<PlusConfiguration><PhantomDefinition", "not a PLUS XML file"),
])
def test_bad_phantom_files(tmp_path, content, message):
    path = tmp_path / "phantom.xml"
    if content is not None:
        path.write_text(content)
    with pytest.raises(ValueError, match=message) as exc:
        load_phantom(path)
    assert str(path) in str(exc.value)


def test_phantom_without_registration(tmp_path):
    text = DEVICE_SET.read_text().replace('From="Phantom" To="Reference"', 'From="Phantom" To="Elsewhere"')
    (tmp_path / "p.xml").write_text(text)
    with pytest.raises(ValueError, match="no <Transform From=\"Phantom\" To=\"Reference\">"):
        load_phantom(tmp_path / "p.xml")


def test_plus_xml_export_reads_back(tmp_path):
    import xml.etree.ElementTree as ET

    R, t, s = _true_calibration()
    M = image_to_probe_matrix(R, t, s)
    write_plus_xml(tmp_path / "c.xml", M, {"mean_mm": 0.5, "std_mm": 0.2}, {"mean_mm": 0.6, "std_mm": 0.3})
    root = ET.parse(tmp_path / "c.xml").getroot()
    assert root.tag == "ProbeCalibrationResult"
    assert np.allclose(read_transform(root, "Image", "Probe", "c.xml"), M, atol=1e-8)
    stats = root.find("ErrorReport/ReprojectionError3DStatistics")
    assert float(stats.get("ValidationMeanMm")) == 0.6
    # fCal's own results file reads with the same code
    fcal = read_transform(ET.parse(FCAL_RESULTS).getroot(), "Image", "Probe", str(FCAL_RESULTS))
    assert fcal[1, 3] == pytest.approx(48.4162)


def test_itk_transform_reads_in_simpleitk(tmp_path):
    sitk = pytest.importorskip("SimpleITK")
    R, t, s = _true_calibration()
    M = image_to_probe_matrix(R, t, s)
    write_itk_transform(tmp_path / "ImageToProbe.tfm", M)
    tr = sitk.ReadTransform(str(tmp_path / "ImageToProbe.tfm"))
    # ITK maps (resampling direction, LPS) probe -> image: the pixel (100, 200) from its probe point
    probe_ras = M @ np.array([100.0, 200.0, 0.0, 1.0])
    probe_lps = RAS_TO_LPS @ probe_ras
    img_lps = np.array(tr.TransformPoint(tuple(probe_lps[:3])))
    assert np.allclose(RAS_TO_LPS[:3, :3] @ img_lps, [100.0, 200.0, 0.0], atol=1e-9)
    with pytest.raises(ValueError, match="must end in .tfm or .txt"):
        write_itk_transform(tmp_path / "x.h5", M)


#: our dots may give fCal's ImageToProbe this much more 3-D error than fCal's dots did (mm)
MATCHED_ERROR_SLACK_MM = 0.15
FIRST12 = DATA / "fCal_Test_Calibration_3NWires_fCal2.0.first12.igs.mha"
FCAL_CALIBRATION = DATA / "fCal_Test_Calibration_3NWires_fCal2.0.igs.mha"
FCAL_VALIDATION = DATA / "fCal_Test_Validation_3NWires_fCal2.0.igs.mha"


def _fcal_result():
    """fCal's ImageToProbe, its 3-D error statistics and its segmented dots of frames 0-11 (by wire)."""
    import xml.etree.ElementTree as ET

    root = ET.parse(FCAL_RESULTS).getroot()
    M = read_transform(root, "Image", "Probe", str(FCAL_RESULTS))
    stats = {k: float(v) for k, v in root.find("ErrorReport/ReprojectionError3DStatistics").attrib.items()}
    dots = {int(f.get("Index")): np.array([[float(v) for v in p.get("Position").split()[:2]]
                                           for p in f.find("SegmentedPoints")]).reshape(3, 3, 2)
            for f in root.find("ErrorReport/CalibrationData") if f.get("SegmentationStatus") == "OK"}
    return M, stats, dots


def test_real_frames_dots_and_fcal_matrix(phantom):
    """PLUS's own frames (the first 12 of fCal 2.0's calibration recording): every N found, each dot
    where fCal's segmentation put it (within 5 px, typically 1), and fCal's ImageToProbe maps our middle-wire points onto
    their probe-frame positions (from the tracker and phantom transforms) within fCal's own error."""
    from usvs.pipeline.calib.solve import _error_report, choose_labelling, segment_recording
    from usvs.pipeline.io.plus import read_plus_sequence

    M_fcal, _, fcal_dots = _fcal_result()
    import xml.etree.ElementTree as ET

    fcal_errors_mm = np.array([float(e.get("ErrorMm")) for e in ET.parse(FCAL_RESULTS).getroot().iter("ReprojectionError3D")])
    assert len(fcal_errors_mm) == 36
    with read_plus_sequence(FIRST12) as seq:
        frames = segment_recording(seq, phantom)
    assert all(f.lines is not None for f in frames)
    lab = choose_labelling(frames, phantom)
    assert lab == ((0, 1, 2), True)  # top line is the first N, wire 1 at the larger x (fCal's order)
    gaps = np.array([np.linalg.norm(np.array([f.lines[lab[0][j]][::-1] for j in range(3)])  # fCal's wire order
                                    - fcal_dots[f.index], axis=2) for f in frames])
    # fCal's centroid takes in more of an echo's tail (a few px deeper); a wrong dot would be >50 px off
    assert np.median(gaps) < 1.5 and np.max(gaps) < 5.0
    ours = _error_report(M_fcal, frames, phantom, lab)["untrimmed_mean_mm"]
    assert ours < fcal_errors_mm.mean() + MATCHED_ERROR_SLACK_MM  # fCal's own: 0.96 mm on these frames


def test_cli_calibrates_recording(tmp_path, capsys):
    import json

    from usvs.pipeline.cli import main

    out, xml, tfm = tmp_path / "c.json", tmp_path / "ImageToProbe.xml", tmp_path / "ImageToProbe.tfm"
    rc = main(["calibrate", "--from", str(FIRST12), "--phantom", str(DEVICE_SET), "--json", "--no-progress",
               "--out", str(out), "--plus-xml", str(xml), "--itk", str(tfm)])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    for key in ("image_to_probe", "frames_used", "frames_rejected", "calibration_pre3d_mean_mm",
                "validation_pre3d_mean_mm", "pixel_size_mm"):
        assert key in res
    assert res["validation_pre3d_mean_mm"] is None and res["frames_used"] + res["frames_rejected"] == 12
    assert np.asarray(res["image_to_probe"]).shape == (4, 4) and xml.exists() and tfm.exists()
    assert json.loads(out.read_text())["frames_used"] == res["frames_used"]
    M = np.asarray(res["image_to_probe"])
    nTs = np.asarray(res["usvs"]["nTs"])  # usvs's convention: the image centre, m
    center = np.r_[res["usvs"]["center_px"], 0.0, 1.0]
    assert np.allclose(nTs[:3, 3] * 1000, (M @ center)[:3])


@pytest.mark.parametrize("args, message", [
    (["--from", str(FIRST12), "--phantom", "nowhere.xml"], "nowhere.xml: no such phantom file"),
    (["--from", str(FIRST12)], "--from REC and --phantom PHANTOM go together"),
    (["--from", str(FIRST12), "--phantom", str(DEVICE_SET), "--itk", "x.h5"], "--itk x.h5: the file name must end in"),
    (["--from", "missing.igs.mha", "--phantom", str(DEVICE_SET)], "missing.igs.mha"),
])
def test_cli_bad_input(tmp_path, capsys, args, message):
    from usvs.pipeline.cli import main

    rc = main(["calibrate", *args, "--out", str(tmp_path / "c.json"), "--no-progress"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith("usvs: error: ") and message in err[0]
    assert not (tmp_path / "c.json").exists()


@pytest.mark.slow
def test_fcal_2_0_side_by_side(phantom):
    """The fCal 2.0 calibration and validation recordings: usvs's validation 3-D reprojection error
    (fCal's definition) no worse than fCal's own, and the two ImageToProbe map the image corners
    within 1.5 mm of each other."""
    from usvs.pipeline.calib.report import nwire_result
    from usvs.pipeline.io.plus import read_plus_sequence

    M_fcal, stats, _ = _fcal_result()
    with read_plus_sequence(FCAL_CALIBRATION) as cal, read_plus_sequence(FCAL_VALIDATION) as val:
        res = nwire_result(cal, phantom, val)
    M = np.asarray(res["image_to_probe"])
    w, h = cal.frame_shape[1] - 1, cal.frame_shape[0] - 1
    corners = np.array([[0, 0, 0, 1], [w, 0, 0, 1], [0, h, 0, 1], [w, h, 0, 1]], float)
    assert np.max(np.linalg.norm((corners @ (M - M_fcal).T)[:, :3], axis=1)) < 1.5
    assert res["validation_pre3d_mean_mm"] <= stats["ValidationMeanMm"]
    assert res["validation_errors"]["frames"] >= 100 and res["frames_used"] >= 180


#: the simulated scanner: a 7.5 MHz linear probe, 300 x 220 px of 0.17 x 0.15 mm (51 x 33 mm)
SIM_PROBE = dict(width_px=300, height_px=220, pixel_size_m=(1.7e-4, 1.5e-4), center_frequency_hz=7.5e6,
                 f_number=2.0, elevation_fwhm_m=1.0e-3, tgc_db_cm_mhz=0.0, noise_db=-15.0, gain_db=-20.0)
SIM_FRAMES = 24


def _render_nwire_recording(phantom, path, rng):
    """Render a freehand sweep over the fCal 2.0 phantom (its wires as 0.3 mm strings in water,
    the world = PLUS's Reference frame) with usvs's renderer and write it with the PLUS writer:
    ``ProbeToTracker`` = the flange pose ^0T_n, ``ReferenceToTracker`` = identity and the true
    calibration as ``ImageToProbe``.  Returns the true ImageToProbe (mm), ^nR_s and (S_x, S_y) mm."""
    from usvs.pipeline.io.plus_write import write_plus_sequence
    from usvs.render import Probe, Renderer
    from usvs.render.geometry import Line
    from usvs.render.scene import string_phantom

    P2R = phantom.phantom_to_reference
    lines = []
    for nw in phantom.nwires:
        for w in nw.wires:
            a, b = (P2R @ np.r_[w.front_mm, 1])[:3] / 1000, (P2R @ np.r_[w.back_mm, 1])[:3] / 1000
            lines.append(Line(a, b - a, w.name, float(np.linalg.norm(b - a))))
    probe = Probe(**SIM_PROBE)
    renderer = Renderer(probe, string_phantom(tuple(lines), tank_floor_z_m=None))
    R, t, _ = _true_calibration()
    s_mm = tuple(v * 1000 for v in probe.pixel_size_m)
    nMs = pin.SE3(R, t / 1000)  # ^nT_s: the image centre's frame in the flange frame
    images, flange = [], []
    for k in range(SIM_FRAMES):
        tilt = pin.rpy.rpyToMatrix(*np.radians(rng.uniform(-12, 12, 3)))
        centre_phantom = np.array([45 + rng.uniform(-2, 2), rng.uniform(12, 28), 10 + rng.uniform(-1.5, 1.5)])
        wMs = pin.SE3(P2R[:3, :3] @ tilt @ IMAGE_AXES_IN_PHANTOM, (P2R @ np.r_[centre_phantom, 1])[:3] / 1000)
        images.append(renderer.render(wMs, k).image)
        T = np.array((wMs * nMs.inverse()).homogeneous)  # ^0T_n, the tracker's probe pose
        T[:3, 3] *= 1000
        flange.append(T)
    center = np.asarray(probe.center_px)
    M = image_to_probe_matrix(R, t - R[:, :2] @ (np.asarray(s_mm) * center), s_mm)
    write_plus_sequence(path, images, {"ProbeToTracker": flange, "ReferenceToTracker": [np.eye(4)] * SIM_FRAMES,
                                       "ImageToProbe": M}, np.arange(SIM_FRAMES) * 0.05, s_mm)
    return M, R, s_mm


def test_rendered_recording_recovers_true_calibration(tmp_path, phantom):
    """usvs's renderer images the fCal 2.0 wires over a simulated freehand sweep, the PLUS writer
    writes it with the true calibration beside it; ``usvs calibrate --from`` gets it back within
    0.5 mm (the image corners), 0.5 deg and 0.5 %.  (Measured: 0.15 mm, the strings' radius: their
    echo comes from the surface facing the probe, in the renderer as in a real phantom.)"""
    import json

    from usvs.pipeline.cli import main
    from usvs.pipeline.io.plus import read_plus_sequence

    rec = tmp_path / "sweep.igs.mha"
    M_true, R, s_mm = _render_nwire_recording(phantom, rec, np.random.default_rng(5))
    with read_plus_sequence(rec) as seq:
        assert np.allclose(seq.transform("ImageToProbe", 0), M_true, atol=1e-6)  # what a user would compare
    out = tmp_path / "c.json"
    assert main(["calibrate", "--from", str(rec), "--phantom", str(DEVICE_SET), "--out", str(out), "--no-progress"]) == 0
    res = json.loads(out.read_text())
    M = np.asarray(res["image_to_probe"])
    w, h = SIM_PROBE["width_px"], SIM_PROBE["height_px"]
    corners = np.array([[0, 0, 0, 1], [w, 0, 0, 1], [0, h, 0, 1], [w, h, 0, 1]], float)
    assert np.max(np.linalg.norm((corners @ (M - M_true).T)[:, :3], axis=1)) < 0.5
    assert _rotation_error_deg(np.asarray(res["usvs"]["nTs"])[:3, :3], R) < 0.5
    assert np.max(np.abs(np.array(res["pixel_size_mm"]) / np.array(s_mm) - 1)) < 0.005
    assert res["frames_used"] >= SIM_FRAMES - 2


@pytest.mark.slow
def test_crossed_strings_recording_equals_live(tmp_path, capsys):
    """``usvs calibrate --record`` writes the live run as a PLUS sequence; ``--from REC --phantom
    crossed-strings`` finds its sweeps in the flange poses and gets the live solve's ^nT_s and
    S_x, S_y back, well within the live solve's 1-sigma uncertainty."""
    import json

    from usvs.pipeline.cli import main
    from usvs.pipeline.io.plus import read_plus_sequence

    rec, live, off = tmp_path / "run.igs.mha", tmp_path / "live.json", tmp_path / "off.json"
    assert main(["calibrate", "--features", "ideal", "--noise", "0.3", "--poses", "5", "--record", str(rec),
                 "--out", str(live), "--no-progress"]) == 0
    with read_plus_sequence(rec) as seq:
        assert "ProbeToTracker" in seq.transform_names and "ImageToProbe" in seq.transform_names
    assert main(["calibrate", "--from", str(rec), "--phantom", "crossed-strings", "--out", str(off),
                 "--no-progress", "--json"]) == 0
    a, b = json.loads(live.read_text()), json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert b["sweeps_used"] == a["poses_used"] == 5 and b["rejected"] == []
    sigma_t = np.array(a["sigma"]["translation_mm"]) / 1000
    assert np.all(np.abs(np.subtract(b["usvs"]["nts_m"], a["nts_m"])) < 0.1 * sigma_t)
    sigma_s = np.array(a["sigma"]["pixel_size_pct"]) / 100 * np.array(a["pixel_size_m"])
    assert np.all(np.abs(np.subtract(b["usvs"]["pixel_size_m"], a["pixel_size_m"])) < 0.1 * sigma_s)
    R_live, R_off = np.asarray(a["nTs"])[:3, :3], np.asarray(b["usvs"]["nTs"])[:3, :3]
    assert _rotation_error_deg(R_live, R_off) < 0.1 * max(a["sigma"]["rotation_deg"])


def test_crossed_strings_too_few_sweeps(tmp_path):
    from usvs.pipeline.calib.crossed import crossed_result
    from usvs.pipeline.io.plus import read_plus_sequence

    with read_plus_sequence(FIRST12) as seq, pytest.raises(ValueError, match="0 sweeps found in the ProbeToTracker poses"):
        crossed_result(seq)


def _dots_image(px, rng, shape=(576, 720), sigma_px=2.0):
    """A frame of two bright Gaussian echoes at ``px`` (2, 2) on a dark noisy background."""
    yy, xx = np.mgrid[0:shape[0], 0:shape[1]]
    img = rng.normal(10, 3, shape)
    for x, y in px:
        img += 200 * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * sigma_px**2))
    return np.clip(img, 0, 255).astype(np.uint8)


def _crossed_sweep_recording(path, rng, n_sweeps=6, noise_px=0.2, images=False):
    """A crossed-string run without the servo: sweeps of the probe along its plane normal through
    the crossing of two strings (along x and y through the origin) at several orientations, the
    tracked pixels the exact crossings plus noise, turns between sweeps; written as usvs's
    ``--record`` does, or (``images``) as frames of the two echoes without the tracked points, as
    another program's recording.  Returns the true ^nT_s and S_x, S_y (m/px)."""
    from usvs.control import pixel_from_metric
    from usvs.pipeline.calib.crossed import ASSUMED_FIELD, CENTER_FIELD, POINTS_FIELD, STATES_FIELD
    from usvs.pipeline.io.plus_record import pose_mm
    from usvs.pipeline.io.plus_write import PlusSequenceWriter
    from usvs.render import intersect_line_plane
    from usvs.render.geometry import Line

    lines = (Line((0, 0, 0), (1, 0, 0), "string1"), Line((0, 0, 0), (0, 1, 0), "string2"))
    nMs, pixel, center = pin.SE3(pin.rpy.rpyToMatrix(0.1, -0.05, 0.2), np.array([0.01, -0.02, 0.15])), (5e-4, 4.8e-4), (360.0, 288.0)
    assumed = image_to_probe_from_nts(pin.SE3(pin.rpy.rpyToMatrix(0.12, -0.03, 0.18), np.array([0.012, -0.018, 0.14])),
                                      (5.2e-4, 4.6e-4), center)
    base = pin.rpy.rpyToMatrix(np.radians(-120), 0.0, np.radians(45))  # normal inclined to both strings
    with PlusSequenceWriter(path, (0.5, 0.48), fields={ASSUMED_FIELD: " ".join(map(str, assumed.ravel())),
                                                      CENTER_FIELD: f"{center[0]} {center[1]}"}) as w:
        k = 0
        for _ in range(n_sweeps):
            R = base @ pin.exp3(np.radians(rng.uniform(-20, 20, 3)))
            target = np.array(center) + rng.uniform(-80, 80, 2)
            p_s = np.r_[(target - center) * pixel, 0.0]
            for step in range(-25, 30):  # 5 turning frames, then the sweep (0.15 mm a frame)
                lam = 0.15e-3 * max(step, -20)
                turn = pin.exp3(np.radians([0.2 * min(step + 20, 0), 0, 0]))
                wMs = pin.SE3(R @ turn, -(R @ turn) @ p_s + lam * (R @ turn)[:, 2])
                px = [pixel_from_metric(intersect_line_plane(ln, wMs).p_s[:2], center, pixel) for ln in lines]
                px = np.array(px) + rng.normal(0, noise_px, (2, 2))
                pose = {"ProbeToTracker": pose_mm(wMs * nMs.inverse())}
                if images:
                    w.append(_dots_image(px, rng), pose, 0.05 * k)
                else:
                    w.append(np.zeros((16, 16), np.uint8), pose, 0.05 * k, image_ok=False,
                             fields={POINTS_FIELD: " ".join(f"{v:.6f}" for v in px.ravel()),
                                     STATES_FIELD: "confirmed confirmed"})
                k += 1
    return nMs, pixel


@pytest.mark.parametrize("images", [False, pytest.param(True, marks=pytest.mark.slow)])
def test_crossed_strings_sweeps_from_poses(tmp_path, images):
    """Sweeps found from the flange poses alone, where the plane contains the crossing measured as
    live, and the solve recovers the true ^nT_s, S_x, S_y within 0.5 mm / 0.5 deg / 0.5 % (and within
    3 sigma of its uncertainty from usvs's tracked points); from usvs's tracked points or (slow) from
    the frames' two echoes, as another program's recording."""
    from usvs.pipeline.calib.crossed import crossed_result
    from usvs.pipeline.io.plus import read_plus_sequence

    nMs, pixel = _crossed_sweep_recording(tmp_path / "run.igs.mha", np.random.default_rng(4), images=images)
    with read_plus_sequence(tmp_path / "run.igs.mha") as seq:
        res = crossed_result(seq)
    assert res["sweeps_used"] == 6 and res["rejected"] == []
    t = np.asarray(res["usvs"]["nts_m"])
    if not images:  # the tracked points' noise is what the solve's uncertainty assumes
        assert np.all(np.abs(t - nMs.translation) * 1000 < 3 * np.asarray(res["sigma"]["translation_mm"]) + 1e-6)
    assert np.max(np.abs(t - nMs.translation)) < 0.5e-3  # measured: 0.07 mm from the frames' echoes
    assert _rotation_error_deg(np.asarray(res["usvs"]["nTs"])[:3, :3], nMs.rotation) < 0.5
    assert np.max(np.abs(np.asarray(res["usvs"]["pixel_size_m"]) / pixel - 1)) < 0.005
