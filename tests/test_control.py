import numpy as np
import pinocchio as pin
import pytest

from usvs.control import (LineRLS, ee_screw_from_probe_screw, pinv_rank, point_interaction, redundancy_law,
                     stacked_interaction, theta_u)


def crossing(wMs: pin.SE3, m0, u0):
    """Eqs. (1)-(4): probe-frame (x, y) where the line (m0, u0) cuts the plane of the probe at wMs."""
    sMw = wMs.inverse()
    m = sMw.rotation @ m0 + sMw.translation
    u = sMw.rotation @ u0
    l = -m[2] / u[2]
    return (m + l * u)[:2], u


def _random_case(rng):
    wMs = pin.SE3(pin.exp3(rng.normal(size=3)), rng.normal(scale=0.1, size=3))
    # a line through a point of the plane, far from parallel to it
    p_s = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), 0.0])
    u_s = rng.normal(size=3)
    u_s[2] = np.sign(u_s[2] or 1.0) * max(abs(u_s[2]), 0.5)
    u_s /= np.linalg.norm(u_s)
    return wMs, wMs.act(p_s), wMs.rotation @ u_s


def test_point_interaction_matches_finite_differences():
    rng = np.random.default_rng(0)
    h = 1e-6
    worst = 0.0
    for _ in range(200):
        wMs, m0, u0 = _random_case(rng)
        p, u_s = crossing(wMs, m0, u0)
        L = point_interaction(p, u_s)
        num = np.zeros((2, 6))
        for k in range(6):
            dv = np.zeros(6)
            dv[k] = h
            pp, _ = crossing(wMs * pin.exp6(pin.Motion(dv)), m0, u0)
            pm, _ = crossing(wMs * pin.exp6(pin.Motion(-dv)), m0, u0)
            num[:, k] = (pp - pm) / (2 * h)
        worst = max(worst, np.max(np.abs(L - num)) / max(np.max(np.abs(num)), 1e-12))
    assert worst < 1e-6, worst


def test_stacked_interaction_and_parallel_line():
    L = stacked_interaction([(0.01, 0.02), (-0.03, 0.0)], [(1, 0, 1), (0, 1, 1)])
    assert L.shape == (4, 6)
    np.testing.assert_allclose(L[0], [-1, 0, 1, 0.02, -0.01, 0.02])
    with pytest.raises(ValueError, match="parallel"):
        point_interaction((0.0, 0.0), (1.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="non-finite"):
        point_interaction((np.nan, 0.0), (0.0, 0.0, 1.0))


def test_theta_u_is_eq22():
    rng = np.random.default_rng(1)
    for _ in range(50):
        w = rng.normal(size=3)
        w *= rng.uniform(0.01, 3.0) / np.linalg.norm(w)
        r = pin.exp3(w)
        th = np.arccos((np.trace(r) - 1) / 2)
        eq22 = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (2 * np.sinc(th / np.pi))
        np.testing.assert_allclose(theta_u(r), eq22, atol=1e-9)
        np.testing.assert_allclose(theta_u(r), w, atol=1e-9)


def test_pinv_rank_truncates():
    a = np.diag([3.0, 2.0, 1e-3, 0.0])
    p, r = pinv_rank(a, rank=2)
    assert r == 2
    np.testing.assert_allclose(p, np.diag([1 / 3, 1 / 2, 0, 0]))
    p, r = pinv_rank(a)
    assert r == 3


def test_redundancy_law_decreases_both_tasks():
    # exact model, one point on a line: the visual error and theta u both fall under the law
    rng = np.random.default_rng(4)
    wMs, m0, u0 = _random_case(rng)
    wMd = pin.SE3(pin.exp3(np.array([0.2, -0.1, 0.3])) @ wMs.rotation, wMs.translation)
    p0, _ = crossing(wMs, m0, u0)
    target = p0 + np.array([0.01, -0.005])
    dt = 0.02
    err0 = th0 = None
    for _ in range(400):
        p, u_s = crossing(wMs, m0, u0)
        e1 = p - target
        tu = theta_u(wMd.rotation.T @ wMs.rotation)
        res = redundancy_law(point_interaction(p, u_s), e1, 0.8, tu)
        wMs = wMs * pin.exp6(pin.Motion(res.v * dt))
        if err0 is None:
            err0, th0 = np.linalg.norm(e1), np.linalg.norm(tu)
    # first-order exponential decrease of the main task, e(t) = e(0) exp(-lambda t) (eq. 20)
    assert np.linalg.norm(e1) < 2.0 * np.exp(-0.8 * dt * 400) * err0
    assert np.linalg.norm(tu) < 0.7 * th0  # the secondary task progresses in the null space


def test_redundancy_law_input_checks():
    with pytest.raises(ValueError, match="must be"):
        redundancy_law(np.zeros((4, 5)), np.zeros(4), 1.0)
    with pytest.raises(ValueError, match="non-finite"):
        redundancy_law(np.full((2, 6), np.nan), np.zeros(2), 1.0)


def test_rls_recovers_a_line_from_two_points():
    u_true = np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])
    m = np.array([0.01, 0.02, 0.0])
    rls = LineRLS()
    for l in (0.0, 0.05):
        rls.update(m + l * u_true)
    angle = np.degrees(np.arccos(np.clip(rls.direction_f() @ u_true, -1, 1)))
    assert angle < 0.01


def test_screw_transform_is_the_rigid_velocity_relation():
    rng = np.random.default_rng(7)
    nMs = pin.SE3(pin.exp3(rng.normal(size=3)), rng.normal(scale=0.1, size=3))
    wMn = pin.SE3(pin.exp3(rng.normal(size=3)), rng.normal(size=3))
    v_s = rng.normal(size=6)
    v_n = ee_screw_from_probe_screw(v_s, nMs)
    dt = 1e-6
    # moving the end-effector by v_n moves the probe by v_s
    wMs_a = wMn * pin.exp6(pin.Motion(v_n * dt)) * nMs
    wMs_b = wMn * nMs * pin.exp6(pin.Motion(v_s * dt))
    np.testing.assert_allclose(wMs_a.homogeneous, wMs_b.homogeneous, atol=1e-10)


def test_control_never_imports_render_or_pipeline():
    import ast
    from pathlib import Path

    for path in (Path(__file__).resolve().parents[1] / "control").glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            assert not any(n.split(".")[0] in ("render", "pipeline") for n in names), (path.name, names)
