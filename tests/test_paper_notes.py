"""The two departures from the papers that README states, checked numerically.

1. Krupa & Chaumette 2006, eq. (22): the secondary task of law (20) reduces the orientation error when
   ``theta u`` is taken from ``^{s*}R_s`` (desired to current); from ``^sR_{s*}`` as printed it turns
   the probe away from the desired orientation.
2. Vitrani et al. 2007, appendix: the printed ``J_1`` is the exact Jacobian of the model (eq. 5's
   command ``u = [w_y, d_dot, w_x, w_z]``) times ``diag(-1, 1, -1, 1)`` at every configuration; the
   printed ``J_2`` agrees with the exact one except five entries: two of opposite sign, three with
   other terms.  The exact Jacobian (``usvs.control.instrument.jacobian``) is checked against central
   finite differences of the model in tests/test_instrument.py.
"""
import itertools

import numpy as np
import pinocchio as pin
import pytest

from usvs.control import redundancy_law, stacked_interaction, theta_u
from usvs.control.instrument import (InstrumentPose, crossings, features, jacobian, jacobian_simplified,
                                     rotation_R, rotation_zxy)
from usvs.render.geometry import pose_from_rxyz_deg, rotation_from_rxyz_deg

# ----------------------------------------------------------------------------------------------------
# 1. The theta-u sign of Krupa & Chaumette eq. (22)


def _eq22(r: np.ndarray) -> np.ndarray:
    """Eq. (22) as printed: theta u from the coefficients r_ij of a rotation matrix."""
    th = np.arccos(np.clip((np.trace(r) - 1.0) / 2.0, -1.0, 1.0))
    return np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (2.0 * np.sinc(th / np.pi))


def _crossings(wMs: pin.SE3, lines):
    """Eqs. (1)-(4): each line's crossing (x, y) with the image plane and its direction, probe frame."""
    sMw = wMs.inverse()
    pts, dirs = [], []
    for m0, u0 in lines:
        m, u = sMw.act(np.asarray(m0, float)), sMw.rotation @ np.asarray(u0, float)
        pts.append((m + (-m[2] / u[2]) * u)[:2])
        dirs.append(u)
    return np.array(pts), dirs


def _orientation_error_deg(desired_to_current: bool, steps: int = 12):
    """Law (20) on the paper's string phantom, from its start pose, the two crossings already at their
    targets (e_1 = 0: only the secondary task moves the probe, in the null space of L_s).  The secondary
    task's theta u is taken from ^{s*}R_s (``desired_to_current``) or from ^sR_{s*} as printed in
    eq. (22).  The probe screw is integrated for ``steps`` control periods (rotation by ``pin.exp3``);
    returns the angle between the current and the desired orientation (deg) at every step and the
    largest main-task error on the way (m)."""
    lines = [((0.0, 0.0, 0.0), (1.0, 0.0, 0.0)), ((0.0, 0.0, 0.0), (0.0, 1.0, 0.0))]
    wMs = pose_from_rxyz_deg([-0.12, -0.08, 0.1], [-60.0, -160.0, 90.0])  # section 4's start pose
    wRd = rotation_from_rxyz_deg([-40.0, -120.0, 130.0])  # its first desired orientation ^0R_s*
    gain, dt = 0.8, 0.04  # lambda and the control period of section 4
    target = _crossings(wMs, lines)[0].ravel()
    angles, worst_e1 = [], 0.0
    for _ in range(steps + 1):
        s_R_d = wMs.rotation.T @ wRd  # ^sR_{s*} = ^0R_s^T ^0R_{s*}, as eq. (22) is stated
        rot = s_R_d.T if desired_to_current else s_R_d  # ^{s*}R_s, or ^sR_{s*} as printed
        tu = theta_u(rot)
        np.testing.assert_allclose(tu, _eq22(rot), atol=1e-12)  # usvs.control.theta_u is eq. (22)
        angles.append(np.degrees(np.linalg.norm(tu)))
        pts, dirs = _crossings(wMs, lines)
        e1 = pts.ravel() - target
        worst_e1 = max(worst_e1, float(np.abs(e1).max()))
        v = redundancy_law(stacked_interaction(pts, dirs), e1, gain, tu).v
        step = pin.exp6(pin.Motion(v * dt))  # the screw held for one period, in the probe frame
        np.testing.assert_allclose(step.rotation, pin.exp3(v[3:] * dt), atol=1e-14)  # the rotation: exp3(w dt)
        wMs = wMs * step
    return np.array(angles), worst_e1


def test_theta_u_from_desired_to_current_reduces_the_orientation_error():
    angles, worst_e1 = _orientation_error_deg(desired_to_current=True)
    assert np.all(np.diff(angles) < 0), angles  # every step turns the probe towards ^0R_s*
    assert angles[-1] < 0.9 * angles[0], angles  # 49.6 -> 33.7 deg in 12 periods
    # the crossings stay near their targets (the first step, from e_1 = 0, moves only in the null space)
    assert worst_e1 < 1e-3


def test_theta_u_from_eq22_as_printed_turns_the_probe_away():
    angles, worst_e1 = _orientation_error_deg(desired_to_current=False)
    assert np.all(np.diff(angles) > 0), angles  # every step turns the probe away from ^0R_s*
    assert angles[-1] > 1.05 * angles[0], angles  # 49.6 -> 72.3 deg in 12 periods
    assert worst_e1 < 2.5e-3  # the crossings within 5 px (0.5 mm pixels) of their targets


# ----------------------------------------------------------------------------------------------------
# 2. Vitrani et al. 2007, appendix: the printed image Jacobians

T = np.array([0.0, 0.0, 0.04])
PHI = np.radians(15.0)
#: column signs relating the printed J_1 to the exact one (u = [w_y, d_dot, w_x, w_z])
S = np.diag([-1.0, 1.0, -1.0, 1.0])
#: entries (row, column) of J_2 = [J_Px; J_delta; J_Py; J_theta] printed with the opposite sign ...
J2_NEGATED = {(0, 3), (3, 2)}  # J_Px's w_z entry, J_theta's w_x entry
#: ... and with other terms (J_Px's w_x entry, J_delta's w_y entry, J_Py's w_x entry)
J2_OTHER = {(0, 2), (1, 0), (2, 2)}


def printed_J1(alpha, beta, d, l, phi, d_sign=1.0, cos_sign=1.0):
    """The appendix's J_1 = [J_M1x; J_M2x; J_M1y; J_M2y] as printed.  ``d_sign`` and ``cos_sign`` replace
    D by ``d_sign * D`` and cos(alpha) by ``cos_sign * cos(alpha)`` (the fix once proposed: -1, -1)."""
    tz = np.cos(phi)
    ta, ca = np.tan(alpha), cos_sign * np.cos(alpha)
    rx, ry = [], []
    for i, li in ((1, l[0]), (2, l[1])):
        tix = (-1) ** i * np.sin(phi)
        N = tix * np.cos(beta) + tz * np.sin(beta)
        D = d_sign * (tix * np.sin(beta) - tz * np.cos(beta))
        rx.append([(li + d * tz) / D, tix / D, (li * tz + d) * N * ta / D, li * tix * N * ta / D])
        ry.append([0.0, 0.0, (li * tz + d) / ca, li * tix / ca])
    return np.array(rx + ry)


def printed_J2(alpha, beta, d, l, phi):
    """The appendix's J_2 = [J_Px; J_delta; J_Py; J_theta] as printed."""
    l1, l2 = l
    cp, sp = np.cos(phi), np.sin(phi)
    cP, cM, sP, sM = np.cos(phi + beta), np.cos(phi - beta), np.sin(phi + beta), np.sin(phi - beta)
    ta, ca = np.tan(alpha), np.cos(alpha)
    j_px = np.array([(l1 + d * cp) * cP + (l2 + d * cp) * cM, sp * (cP - cM),
                     ta * ((l2 + d * cp) * cM * sP - (l1 + d * cp) * cP * sM),
                     ta * sp * (l1 * sM * cP + l2 * sP * cM)]) / (2 * cP * cM)
    j_delta = np.array([d * cp * (cM - cP), -sp * (cP + cM),
                        ta * ((l2 * cp + d) * sP * cM + (l1 * cp + d) * cP * sM),
                        ta * sp * (l1 * sM * cP - l2 * sP * cM)]) / (cP * cM)
    j_py = np.array([0.0, 0.0, -(l1 + l2) * cp + 2 * d, sp * (l2 - l1)]) / (2 * ca)
    j_theta = np.array([0.0, 0.0, np.sin(beta), np.cos(beta)]) / ca
    return np.array([j_px, j_delta, j_py, j_theta])


def exact_J2_other_entries(alpha, beta, d, l, phi):
    """The exact values of the J2_OTHER entries, written as the appendix writes its terms."""
    l1, l2 = l
    cp = np.cos(phi)
    cP, cM, sP, sM = np.cos(phi + beta), np.cos(phi - beta), np.sin(phi + beta), np.sin(phi - beta)
    return {(0, 2): np.tan(alpha) * ((l2 * cp + d) * cM * sP - (l1 * cp + d) * cP * sM) / (2 * cP * cM),
            (1, 0): ((l2 + d * cp) * cM - (l1 + d * cp) * cP) / (cP * cM),
            (2, 2): -((l1 + l2) * cp + 2 * d) / (2 * np.cos(alpha))}


def _exact(theta, alpha, beta, d):
    """Exact J_1, J_2 (= R_i(theta_img)^T J_si) and the jaw lengths l_i at a configuration."""
    pose = InstrumentPose(T, rotation_zxy(theta, alpha, beta), d, PHI)
    M, l = crossings(pose)
    th = features(M, "s2")[3]
    return rotation_R("s1", th).T @ jacobian(pose, "s1"), rotation_R("s2", th).T @ jacobian(pose, "s2"), l


def _configurations(n=200, seed=0):
    """(theta, alpha, beta, d) with both jaws imaged, the crossings over 1 mm apart; alpha 110-250 deg,
    beta -40..40 deg, theta anywhere, d 20-35 mm."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        c = (rng.uniform(-np.pi, np.pi), np.radians(rng.uniform(110, 250)), np.radians(rng.uniform(-40, 40)),
             rng.uniform(0.02, 0.035))
        try:
            M, _ = crossings(InstrumentPose(T, rotation_zxy(*c[:3]), c[3], PHI))
        except ValueError:
            continue
        if np.hypot(*(M[1, :2] - M[0, :2])) > 1e-3:
            out.append(c)
    return out


def test_printed_J1_is_the_exact_jacobian_with_w_y_and_w_x_reversed_everywhere():
    worst_s, worst_plain, worst_old_fix = 0.0, 0.0, 0.0
    for theta, alpha, beta, d in _configurations():
        J1, _, l = _exact(theta, alpha, beta, d)
        P = printed_J1(alpha, beta, d, l, PHI)
        scale = np.abs(J1).max()
        worst_s = max(worst_s, np.abs(P - J1 @ S).max() / scale)
        worst_plain = max(worst_plain, np.abs(P - J1).max() / scale)
        # the fix README once proposed (-D in J_Mix, -cos alpha in J_Miy) reverses every column
        old_fix = printed_J1(alpha, beta, d, l, PHI, d_sign=-1.0, cos_sign=-1.0)
        worst_old_fix = max(worst_old_fix, np.abs(old_fix - J1).max() / scale)
        np.testing.assert_allclose(old_fix, -(J1 @ S), atol=1e-12 * scale)
    assert worst_s < 1e-12  # printed J_1 = J_1 diag(-1, 1, -1, 1) at every configuration
    assert worst_plain > 0.5  # not without the column signs
    assert worst_old_fix > 0.5  # and the d_dot and w_z columns would then be wrong


def test_printed_J1_at_perpendicular_is_eq7_with_two_columns_reversed():
    """At (alpha, beta) = (pi, 0) the printed J_1 is eq. (7) times diag(-1, 1, -1, 1); eq. (7) itself is
    the exact Jacobian there (tests/test_instrument.py), so eq. (7) and the printed appendix disagree
    in the w_y and w_x columns."""
    for theta, d in ((0.0, 0.03), (0.7, 0.025), (-2.0, 0.035)):
        J1, _, l = _exact(theta, np.pi, 0.0, d)
        M, _ = crossings(InstrumentPose(T, rotation_zxy(theta, np.pi, 0.0), d, PHI))
        eq7 = jacobian_simplified("s1", float(np.hypot(*(M[1, :2] - M[0, :2]))), d, PHI)
        np.testing.assert_allclose(eq7, J1, atol=1e-12)
        P = printed_J1(np.pi, 0.0, d, l, PHI)
        np.testing.assert_allclose(P, eq7 @ S, atol=1e-12)
        assert np.abs(P[:, [0, 2]] - eq7[:, [0, 2]]).max() > 0.02  # columns w_y, w_x: opposite signs


def test_printed_J2_differs_from_the_exact_one_in_five_entries():
    agree = [(i, j) for i in range(4) for j in range(4) if (i, j) not in J2_NEGATED | J2_OTHER]
    differs = dict.fromkeys(sorted(J2_NEGATED | J2_OTHER), 0.0)
    for theta, alpha, beta, d in _configurations():
        _, J2, l = _exact(theta, alpha, beta, d)
        P = printed_J2(alpha, beta, d, l, PHI)
        scale = np.abs(J2).max()
        for ij in agree:
            assert abs(P[ij] - J2[ij]) < 1e-12 * scale, ij
        for ij in J2_NEGATED:
            assert abs(P[ij] + J2[ij]) < 1e-12 * scale, ij
        for ij, exact in exact_J2_other_entries(alpha, beta, d, l, PHI).items():
            assert abs(exact - J2[ij]) < 1e-12 * scale, ij
        for ij in differs:
            differs[ij] = max(differs[ij], abs(P[ij] - J2[ij]) / scale)
    # each of the five entries is really different somewhere on the grid (> 0.3 % of the matrix scale)
    assert min(differs.values()) > 3e-3, differs


def test_printed_J2_at_perpendicular_is_eq8_but_for_the_w_x_entry_of_J_Py():
    for theta, d in ((0.0, 0.03), (0.7, 0.025), (-2.0, 0.035)):
        _, J2, l = _exact(theta, np.pi, 0.0, d)
        M, _ = crossings(InstrumentPose(T, rotation_zxy(theta, np.pi, 0.0), d, PHI))
        eq8 = jacobian_simplified("s2", float(np.hypot(*(M[1, :2] - M[0, :2]))), d, PHI)
        np.testing.assert_allclose(eq8, J2, atol=1e-12)
        P = printed_J2(np.pi, 0.0, d, l, PHI)
        mask = np.ones((4, 4), bool)
        mask[2, 2] = False
        np.testing.assert_allclose(P[mask], eq8[mask], atol=1e-12)
        lc = l[0] * np.cos(PHI)
        assert P[2, 2] == pytest.approx(lc - d) and eq8[2, 2] == pytest.approx(lc + d)


def test_no_row_or_column_signs_reconcile_the_printed_J2():
    """Unlike J_1, the printed J_2 is not the exact one up to a sign convention of u or of s_2."""
    theta, alpha, beta, d = _configurations(1, seed=3)[0]
    _, J2, l = _exact(theta, alpha, beta, d)
    P = printed_J2(alpha, beta, d, l, PHI)
    signs = [np.diag(s) for s in itertools.product((1.0, -1.0), repeat=4)]
    best = min(np.abs(r @ J2 @ c - P).max() for r in signs for c in signs)
    assert best > 1e-3 * np.abs(J2).max()
