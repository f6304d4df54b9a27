import numpy as np
import pinocchio as pin
import pytest

from usvs.render.geometry import intersect_lines_plane
from usvs.render import (Line, intersect_line_plane, metric_from_pixel, pixel_from_metric, pose_from_rxyz_deg,
                    rotation_from_rxyz_deg, rotation_from_zxy_deg, rxyz_deg_from_rotation)


def _rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def test_rxyz_is_visp_convention_and_inverts():
    a, b, c = np.deg2rad([-60.0, -160.0, 90.0])
    np.testing.assert_allclose(rotation_from_rxyz_deg([-60, -160, 90]), _rx(a) @ _ry(b) @ _rz(c), atol=1e-12)
    rng = np.random.default_rng(1)
    for _ in range(50):
        ang = rng.uniform([-180, -89, -180], [180, 89, 180])
        np.testing.assert_allclose(rxyz_deg_from_rotation(rotation_from_rxyz_deg(ang)), ang, atol=1e-9)


def test_zxy_euler_of_vitrani():
    t, a, b = np.deg2rad([20.0, 180.0, 10.0])
    np.testing.assert_allclose(rotation_from_zxy_deg([20, 180, 10]), _rz(t) @ _rx(a) @ _ry(b), atol=1e-12)


def test_paper_initial_pose_puts_crossings_in_image():
    # Krupa & Chaumette 2006 section 4; DESIGN.md: about (613, 175) and (541, 543) px.
    pose = pose_from_rxyz_deg([-0.12, -0.08, 0.1], [-60, -160, 90])
    got = []
    for u in ([1, 0, 0], [0, 1, 0]):
        cr = intersect_line_plane(Line([0, 0, 0], u), pose)
        assert cr.valid
        got.append(pixel_from_metric(cr.p_s[:2], (360, 288), (0.0005, 0.0005)))
    np.testing.assert_allclose(got[0], [613, 175], atol=1.0)
    np.testing.assert_allclose(got[1], [541, 543], atol=1.0)


def test_crossing_lies_on_line_and_plane():
    rng = np.random.default_rng(0)
    for _ in range(100):
        pose = pin.SE3.Random()
        line = Line(rng.normal(size=3), rng.normal(size=3))
        cr = intersect_line_plane(line, pose)
        p_w = pose.act(cr.p_s)
        # on the plane: z_s = 0 (eq. 3); on the line: P = M + l u (eq. 1)
        assert abs((pose.inverse().act(p_w))[2]) < 1e-9
        np.testing.assert_allclose(p_w, line.point + cr.l_m * line.direction, atol=1e-9)
        np.testing.assert_allclose(cr.u_s, pose.rotation.T @ line.direction, atol=1e-12)


def test_lines_at_once_lie_on_their_lines_and_the_plane():
    """The vectorised crossing (the renderer's ground truth): infinite lines, segments that do and
    do not reach the plane, and a line parallel to it, in one call."""
    rng = np.random.default_rng(1)
    for _ in range(50):
        pose = pin.SE3.Random()
        sMw = pose.inverse()
        pts = rng.normal(size=(5, 3))
        dirs = rng.normal(size=(5, 3))
        dirs /= np.linalg.norm(dirs, axis=1)[:, None]
        dirs[4] = np.cross(pose.rotation[:, 2], rng.normal(size=3))  # parallel to the image plane
        dirs[4] /= np.linalg.norm(dirs[4])
        lengths = np.array([np.nan, np.nan, 1e3, 1e-3, np.nan])
        p_s, l, u_s, valid = intersect_lines_plane(pts, dirs, lengths, sMw.rotation, sMw.translation)
        for i in range(4):
            np.testing.assert_allclose(pose.act(p_s[i]), pts[i] + l[i] * dirs[i], atol=1e-9)  # eq. 1
            assert p_s[i, 2] == 0.0  # eq. 3
            reaches = np.isnan(lengths[i]) or 0.0 <= l[i] <= lengths[i]
            assert valid[i] == reaches
        np.testing.assert_allclose(u_s, dirs @ pose.rotation, atol=1e-12)
        assert not valid[4] and np.all(np.isnan(p_s[4])) and np.isnan(l[4])


def test_parallel_line_is_not_visible_and_finite_safe():
    pose = pin.SE3.Identity()
    cr = intersect_line_plane(Line([0, 0, 0.01], [1, 0, 0]), pose)
    assert not cr.valid and np.all(np.isnan(cr.p_s))


def test_segment_that_does_not_reach_the_plane():
    cr = intersect_line_plane(Line([0, 0, 0.05], [0, 0, -1], length_m=0.02), pin.SE3.Identity())
    assert not cr.valid
    cr = intersect_line_plane(Line([0, 0, 0.05], [0, 0, -1], length_m=0.06), pin.SE3.Identity())
    assert cr.valid and abs(cr.l_m - 0.05) < 1e-12


def test_pixel_metric_round_trip_eq6():
    xy = np.array([[0.0, 0.0], [719.0, 575.0], [360.0, 288.0]])
    m = metric_from_pixel(xy, (360, 288), (0.0005, 0.00045))
    np.testing.assert_allclose(m[2], [0, 0])
    np.testing.assert_allclose(m[0], [-0.18, -288 * 0.00045])
    np.testing.assert_allclose(pixel_from_metric(m, (360, 288), (0.0005, 0.00045)), xy)


@pytest.mark.parametrize("bad", [[1, 2], [np.nan, 0, 0], [0, 0, np.inf]])
def test_bad_vectors_get_one_line_errors(bad):
    with pytest.raises(ValueError, match="line 'x' direction"):
        Line([0, 0, 0], bad, "x")


def test_zero_direction_rejected():
    with pytest.raises(ValueError, match="zero vector"):
        Line([0, 0, 0], [0, 0, 0], "x")
