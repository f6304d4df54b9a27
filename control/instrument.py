"""A two-jaw instrument through a trocar seen by a 2-D probe (Vitrani, Mitterhofer, Morel & Bonnet 2007).

Frames (section II-A): ``F_P`` probe, ``k_P`` normal to the image plane ``z = 0``; ``F_I`` instrument,
origin the jaws' apex ``I``, ``k_I`` along the shaft towards the tip; ``^P R_I`` by ZXY Euler angles
``(theta, alpha, beta)``.  The trocar (fulcrum) point ``T`` is fixed in ``F_P``; ``d_TI = d k_I``; jaw
``i`` leaves ``I`` along ``^I t_i = [(-1)^i sin phi, 0, cos phi]`` (eq. 1) and crosses the plane at
``M_i = I + l_i t_i``.  Lengths in m, angles in rad.

Command (eq. 5): ``u = [w_y, d_dot, w_x, w_z]``, ``w = ^I Omega_{I/P}`` the instrument's angular
velocity in ``F_I`` (it pivots about ``T``) and ``d_dot`` its insertion speed along ``k_I``.
Features (eq. 2): ``s1 = [x_M1, x_M2, y_M1, y_M2]``, ``s2 = [x_Mbar, delta, y_Mbar, theta_img]``
(``theta_img`` the angle from ``i_P`` to ``M1 M2``).

Image Jacobians (eqs. 4, 6): :func:`jacobian` gives the exact ``J_si`` of the geometric model in
vector form: a point ``X`` of the instrument moves at ``V(X) = Omega x (X - T) + d_dot k_I``; the
crossing slides along its jaw so that it stays in the plane, ``M_i_dot = V(M_i) - V_z(M_i) t_i / t_iz``;
``delta_dot = i_M . (M2_dot - M1_dot)``, ``theta_dot = j_M . (M2_dot - M1_dot) / delta``.  It is
checked against central finite differences of the model (tests), and ``J_i = R_i(theta)^T J_si``
is block triangular as the paper states.  :func:`jacobian_simplified` gives eqs. 7-8, exact at
``(alpha, beta) = (pi, 0)``.  The printed appendix scalar forms differ from the exact Jacobian
(checked in ``tests/test_paper_notes.py``): the printed ``J_1`` is the exact one times
``diag(-1, 1, -1, 1)`` everywhere (its ``w_y`` and ``w_x`` columns have the opposite sign, so at
``(pi, 0)`` it is eq. 7 with those two columns reversed); the printed ``J_2`` differs in five
entries (``J_Px``'s ``w_z`` and ``J_theta``'s ``w_x`` by sign; ``J_Px``'s ``w_x``, ``J_delta``'s
``w_y`` and ``J_Py``'s ``w_x`` by other terms; at ``(pi, 0)`` only ``J_Py``'s ``w_x``).  The law uses
eqs. 7-8, property P1 (``usvs analyse p1``) the exact Jacobian.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

__all__ = ["rotation_zxy", "zxy_angles", "InstrumentPose", "crossings", "features", "image_angle", "jacobian",
           "jacobian_simplified", "rotation_R", "control_law", "p1_property", "gain_adaptation",
           "fulcrum_error", "trocar_twist", "p1_grid", "FEATURE_SETS"]

FEATURE_SETS = ("s1", "s2")


def rotation_zxy(theta: float, alpha: float, beta: float) -> np.ndarray:
    """``^P R_I = Rz(theta) Rx(alpha) Ry(beta)`` (Vitrani et al. section II-A).

    Parameters
    ----------
    theta, alpha, beta : float
        ZXY Euler angles (rad).

    Returns
    -------
    ndarray, shape (3, 3)
        The instrument frame F_I's orientation in the probe frame F_P.
    """
    return pin.rpy.rpyToMatrix(0.0, 0.0, theta) @ pin.rpy.rpyToMatrix(alpha, 0.0, 0.0) @ pin.rpy.rpyToMatrix(0.0, beta, 0.0)


def zxy_angles(R: np.ndarray) -> tuple[float, float, float]:
    """The ZXY angles of a rotation, on the branch ``alpha`` in [pi/2, 3 pi/2].

    ``cos alpha <= 0``: the instrument points through the plane from the ``+k_P`` side, the paper's
    configurations around ``alpha = pi``.  Row 3 of R is ``[-cos a sin b, sin a, cos a cos b]``,
    column 2 is ``Rz(theta) [0, cos a, sin a]``; at gimbal lock all of ``theta + beta`` goes to theta.

    Parameters
    ----------
    R : ndarray, shape (3, 3)
        ``^P R_I``.

    Returns
    -------
    tuple of float
        ``(theta, alpha, beta)`` (rad) with ``R = Rz(theta) Rx(alpha) Ry(beta)``.
    """
    alpha = float(np.pi - np.arcsin(np.clip(R[2, 1], -1.0, 1.0)))
    ca = np.cos(alpha)
    if abs(ca) < 1e-9:  # gimbal lock: theta and beta mix; put it all in theta
        return float(np.arctan2(R[1, 0], R[0, 0])), alpha, 0.0
    sg = np.sign(ca)
    beta = float(np.arctan2(-R[2, 0] * sg, R[2, 2] * sg))
    theta = float(np.arctan2(-R[0, 1] * sg, R[1, 1] * sg))
    return theta, alpha, beta


@dataclass(frozen=True)
class InstrumentPose:
    """The instrument in the probe frame ``F_P`` (Vitrani et al. section II-A).

    Parameters
    ----------
    T : ndarray (3,)
        The trocar (fulcrum) point in ``F_P`` (m).
    R : ndarray (3, 3)
        ``^P R_I``, the instrument's orientation (ZXY angles ``(theta, alpha, beta)``: :func:`rotation_zxy`).
    d : float
        Depth: the apex ``I = T + d k_I`` (m).
    phi : float
        The jaws' half opening (rad).

    Example
    -------
    >>> import numpy as np, usvs
    >>> from usvs.control.instrument import rotation_zxy
    >>> pose = usvs.InstrumentPose(np.array([0, 0, 0.04]), rotation_zxy(0.0, np.pi, 0.0), 0.03, np.radians(15))
    >>> np.round(pose.apex * 1e3, 3) + 0.0  # mm, F_P
    array([ 0.,  0., 10.])
    """

    T: np.ndarray
    R: np.ndarray
    d: float
    phi: float

    @property
    def apex(self) -> np.ndarray:
        """The jaws' apex ``I = T + d k_I`` in F_P (m), shape (3,)."""
        return np.asarray(self.T, dtype=np.float64) + self.d * self.R[:, 2]

    def jaw_directions(self) -> np.ndarray:
        """The jaw directions ``^P t_i = ^P R_I [(-1)^i sin phi, 0, cos phi]`` (eq. 1).

        Returns
        -------
        ndarray, shape (2, 3)
            Unit directions of jaws 1 and 2 in F_P.
        """
        s, c = np.sin(self.phi), np.cos(self.phi)
        return np.array([self.R @ [-s, 0.0, c], self.R @ [s, 0.0, c]])

    def moved(self, u, dt: float) -> "InstrumentPose":
        """The pose after applying a command for ``dt``: rotation about ``T`` by ``exp(w dt)`` in F_I,
        insertion by ``d_dot dt``.

        Parameters
        ----------
        u : array_like, shape (4,)
            ``(w_y, d_dot, w_x, w_z)`` (eq. 5): rad/s about F_I's axes, m/s along the shaft.
        dt : float
            Duration (s).

        Returns
        -------
        InstrumentPose
        """
        wy, dd, wx, wz = (float(v) for v in u)
        return InstrumentPose(self.T, self.R @ pin.exp3(np.array([wx, wy, wz]) * dt), self.d + dd * dt, self.phi)


def crossings(pose: InstrumentPose) -> tuple[np.ndarray, np.ndarray]:
    """Where the two jaws cut the image plane (Vitrani et al. eq. 1): ``M_i = I + l_i t_i``.

    Parameters
    ----------
    pose : InstrumentPose

    Returns
    -------
    M : ndarray (2, 3)
        The crossings in ``F_P`` (m, ``z = 0``).
    l : ndarray (2,)
        Each crossing's distance from the apex along its jaw (m).

    Raises
    ------
    ValueError
        A jaw parallel to the image plane, or crossing it behind the apex (``l_i <= 0``).

    Example
    -------
    >>> import numpy as np, usvs
    >>> from usvs.control.instrument import rotation_zxy
    >>> pose = usvs.InstrumentPose(np.array([0, 0, 0.04]), rotation_zxy(0.0, np.pi, 0.0), 0.03, np.radians(15))
    >>> M, l = usvs.instrument_crossings(pose)
    >>> np.round(M[:, 0] * 1e3, 3), np.round(l * 1e3, 3)  # x of M1, M2 and l (mm)
    (array([-2.679,  2.679]), array([10.353, 10.353]))
    """
    I = pose.apex
    t = pose.jaw_directions()
    out, ls = [], []
    for i in range(2):
        if abs(t[i, 2]) < 1e-9:
            raise ValueError(f"instrument jaw {i + 1} is parallel to the image plane (t_z = {t[i, 2]:.2e})")
        li = -I[2] / t[i, 2]
        if not li > 0:
            raise ValueError(f"instrument jaw {i + 1} crosses the image plane behind its apex (l = {li * 1e3:.2f} mm)")
        out.append(I + li * t[i])
        ls.append(li)
    return np.array(out), np.array(ls)


def features(M: np.ndarray, feature_set: str) -> np.ndarray:
    """The features of Vitrani et al. eq. (2) from the two crossings.

    Parameters
    ----------
    M : array_like (2, >=2)
        The crossings ``M_1, M_2`` in ``F_P`` (m).
    feature_set : str
        ``s1`` = ``(x_M1, x_M2, y_M1, y_M2)`` (m) or ``s2`` = ``(x_Mbar, delta, y_Mbar, theta)`` (m, m,
        m, rad; ``theta`` the angle from ``i_P`` to ``M1 M2``).

    Returns
    -------
    ndarray (4,)

    Raises
    ------
    ValueError
        An unknown feature set.

    Example
    -------
    >>> import numpy as np, usvs
    >>> np.round(usvs.instrument_features([[-0.002, 0.0, 0.0], [0.002, 0.0, 0.0]], "s2"), 4)
    array([0.   , 0.004, 0.   , 0.   ])
    """
    M = np.asarray(M, dtype=np.float64)
    if feature_set == "s1":
        return np.array([M[0, 0], M[1, 0], M[0, 1], M[1, 1]])
    if feature_set == "s2":
        v = M[1, :2] - M[0, :2]
        m = 0.5 * (M[0, :2] + M[1, :2])
        return np.array([m[0], float(np.hypot(*v)), m[1], float(np.arctan2(v[1], v[0]))])
    raise ValueError(f"feature set: must be s1 or s2, got {feature_set!r}")


def feature_error(s: np.ndarray, s_d: np.ndarray, feature_set: str) -> np.ndarray:
    """The feature error ``s - s_d`` (Vitrani et al. eq. 9's), the angle of ``s2`` wrapped to [-pi, pi).

    Parameters
    ----------
    s, s_d : array_like (4,)
        Features and target of the set ``feature_set`` (:func:`features`; m, rad).
    feature_set : str
        ``s1`` or ``s2``.

    Returns
    -------
    ndarray (4,)

    Example
    -------
    >>> import numpy as np, usvs
    >>> e = usvs.instrument_feature_error([0.0, 0.005, 0.0, 0.1], [0.0, 0.005, 0.0, np.pi], "s2")
    >>> round(float(e[3]), 4)  # the short way round
    -3.0416
    """
    e = np.asarray(s, dtype=np.float64) - np.asarray(s_d, dtype=np.float64)
    if feature_set == "s2":
        e[3] = (e[3] + np.pi) % (2 * np.pi) - np.pi
    return e


def _crossing_velocities(pose: InstrumentPose) -> np.ndarray:
    """(4 commands, 2 points, 2) in-plane velocity of each crossing per unit of each command."""
    M, _ = crossings(pose)
    t = pose.jaw_directions()
    T = np.asarray(pose.T, dtype=np.float64)
    out = np.zeros((4, 2, 2))
    axes = {0: ("w", 1), 2: ("w", 0), 3: ("w", 2), 1: ("d", None)}
    for k, (kind, ax) in axes.items():
        for i in range(2):
            if kind == "w":
                V = np.cross(pose.R[:, ax], M[i] - T)  # unit rotation about R e_ax through T
            else:
                V = pose.R[:, 2].copy()
            out[k, i] = V[:2] - V[2] * t[i, :2] / t[i, 2]
    return out


def jacobian(pose: InstrumentPose, feature_set: str) -> np.ndarray:
    """Exact image Jacobian ``J_si`` (eq. 4) of ``s1`` or ``s2`` with respect to ``u`` at ``pose``.

    Parameters
    ----------
    pose : InstrumentPose
    feature_set : str
        ``s1`` or ``s2``.

    Returns
    -------
    ndarray, shape (4, 4)
        ``ds/du``, ``u = (w_y, d_dot, w_x, w_z)`` (rad/s, m/s); rows in the units of ``s`` (m, rad).

    Raises
    ------
    ValueError
        An unknown feature set, a jaw not crossing the plane in front of the apex, or (s2) the two
        crossings coinciding.
    """
    dv = _crossing_velocities(pose)  # (k, i, xy)
    if feature_set == "s1":
        return np.array([dv[:, 0, 0], dv[:, 1, 0], dv[:, 0, 1], dv[:, 1, 1]])
    if feature_set != "s2":
        raise ValueError(f"feature set: must be s1 or s2, got {feature_set!r}")
    M, _ = crossings(pose)
    v = M[1, :2] - M[0, :2]
    delta = float(np.hypot(*v))
    if delta < 1e-12:
        raise ValueError("instrument: the two crossings coincide (delta = 0): s2 is not defined")
    i_m = v / delta
    j_m = np.array([-i_m[1], i_m[0]])
    mid = 0.5 * (dv[:, 0, :] + dv[:, 1, :])
    rel = dv[:, 1, :] - dv[:, 0, :]
    return np.array([mid[:, 0], rel @ i_m, mid[:, 1], rel @ j_m / delta])


def rotation_R(feature_set: str, theta: float) -> np.ndarray:
    """``R_1(theta)`` or ``R_2(theta)`` of the appendix: ``J_si = R_i J_i``.

    Parameters
    ----------
    feature_set : str
        ``s1`` or ``s2``.
    theta : float
        The image angle of ``M1 M2`` (rad).

    Returns
    -------
    ndarray, shape (4, 4)

    Raises
    ------
    ValueError
        An unknown feature set.
    """
    c, s = np.cos(theta), np.sin(theta)
    if feature_set == "s1":
        return np.array([[c, 0, -s, 0], [0, c, 0, -s], [s, 0, c, 0], [0, s, 0, c]])
    if feature_set == "s2":
        return np.array([[c, 0, -s, 0], [0, 1, 0, 0], [s, 0, c, 0], [0, 0, 0, 1]])
    raise ValueError(f"feature set: must be s1 or s2, got {feature_set!r}")


def jacobian_simplified(feature_set: str, delta: float, d: float, phi: float) -> np.ndarray:
    """``J_1(pi, 0)`` (eq. 7) or ``J_2(pi, 0)`` (eq. 8), with ``l = delta / (2 sin phi)``.

    Parameters
    ----------
    feature_set : str
        ``s1`` or ``s2``.
    delta : float
        The image distance ``M1 M2`` (m).
    d : float
        The apex's depth from the trocar (m).
    phi : float
        The jaws' half opening (rad).

    Returns
    -------
    ndarray, shape (4, 4)

    Raises
    ------
    ValueError
        An unknown feature set.
    """
    c, s = np.cos(phi), np.sin(phi)
    l = delta / (2.0 * s)
    if feature_set == "s1":
        return np.array([[(l + d * c) / c, s / c, 0, 0], [(l + d * c) / c, -s / c, 0, 0],
                         [0, 0, l * c + d, l * s], [0, 0, l * c + d, -l * s]])
    if feature_set == "s2":
        return np.diag([(l + d * c) / c, -2.0 * np.tan(phi), d + l * c, -1.0])
    raise ValueError(f"feature set: must be s1 or s2, got {feature_set!r}")


def image_angle(M) -> float:
    """The image angle of ``M1 M2`` from ``i_P``, eq. (2)'s ``theta``.

    Parameters
    ----------
    M : array_like, shape (2, >=2)
        The crossings ``M_1, M_2`` in F_P (m).

    Returns
    -------
    float
        The angle (rad), in (-pi, pi].
    """
    v = np.asarray(M)[1, :2] - np.asarray(M)[0, :2]
    return float(np.arctan2(v[1], v[0]))


def control_law(feature_set: str, error: np.ndarray, theta_img: float, delta: float, d: float, phi: float,
                gain: float) -> np.ndarray:
    """The control law of Vitrani et al. eq. (9): ``u = -lambda J_i(pi,0)^-1 R_i(theta)^T (s - s_d)``.

    Parameters
    ----------
    feature_set : str
        ``s1`` or ``s2``.
    error : array_like (4,)
        ``s - s_d`` (m, rad; the angle wrapped to (-pi, pi]).
    theta_img : float
        The measured image angle of ``M1 M2`` (rad).
    delta : float
        The measured distance ``M1 M2`` (m).
    d : float
        The depth of the apex from the trocar (m), from the robot and the recorded trocar.
    phi : float
        The jaws' half opening (rad).
    gain : float
        ``lambda`` (1/s).

    Returns
    -------
    ndarray (4,)
        ``u = (w_y, d_dot, w_x, w_z)`` (eq. 5): rad/s about ``F_I``'s axes, m/s along the shaft.

    Raises
    ------
    ValueError
        The simplified Jacobian is singular (``delta = 0``: the two blobs are one).

    Example
    -------
    >>> import numpy as np, usvs
    >>> u = usvs.instrument_control_law("s2", [0.001, 0.0, 0.0, 0.0], 0.0, 0.00536, 0.03, np.radians(15), 1.0)
    >>> np.round(u, 5)  # 1 mm too far along x_P: a turn about y_I
    array([-0.02456,  0.     , -0.     ,  0.     ])
    """
    J = jacobian_simplified(feature_set, delta, d, phi)
    if abs(np.linalg.det(J)) < 1e-18:
        raise ValueError(f"simplified Jacobian singular (delta = {delta * 1e3:.3f} mm)")
    return -gain * np.linalg.solve(J, rotation_R(feature_set, theta_img).T @ np.asarray(error, dtype=np.float64))


def p1_property(pose: InstrumentPose, feature_set: str) -> dict:
    """Property P1 at ``pose``: ``A = J_si J_si_hat^-1`` with the controller's estimate ``R_i J_i(pi,0)``
    (measured delta, known d and phi).

    Parameters
    ----------
    pose : InstrumentPose
    feature_set : str
        ``s1`` or ``s2``.

    Returns
    -------
    dict
        ``det`` (det A), ``eigenvalues`` (ndarray (4,), complex), ``holds`` (det A != 0 and every
        eigenvalue with a positive real part: local stability of eq. 11), ``real`` (all real).
    """
    M, _ = crossings(pose)
    delta = float(np.hypot(*(M[1, :2] - M[0, :2])))
    J = jacobian(pose, feature_set)
    J_hat = rotation_R(feature_set, image_angle(M)) @ jacobian_simplified(feature_set, delta, pose.d, pose.phi)
    A = J @ np.linalg.inv(J_hat)
    ev = np.linalg.eigvals(A)
    det = float(np.linalg.det(A))
    # P1 (local stability of eq. 11): det A != 0 and every eigenvalue with a positive real part;
    # ``real`` tells whether they are also real, as the paper's proof (trace/det of 2x2 blocks) has them
    return {"det": det, "eigenvalues": ev, "holds": bool(abs(det) > 1e-9 and np.all(ev.real > 0)),
            "real": bool(np.all(np.abs(ev.imag) <= 1e-9 * np.maximum(np.abs(ev.real), 1.0)))}


def gain_adaptation(u: np.ndarray, eps_delta: float, delta: float, phi: float, gain: float, eps0: float,
                    eps_max: float) -> tuple[np.ndarray, float]:
    """Eqs. (13)-(16): blend ``u`` (eq. 9) with ``u' = [0, -lambda J_2,22^-1 eps_delta, 0, 0]``
    (``J_2,22 = -2 tan phi``, eq. 8) by ``rho`` (1 below ``eps0``, 0 above ``eps_max``, linear between).

    Parameters
    ----------
    u : ndarray, shape (4,)
        The law's command (eq. 9): ``(w_y, d_dot, w_x, w_z)`` (rad/s, m/s).
    eps_delta : float
        The error on ``delta`` (m).
    delta : float
        The measured ``delta`` (m); unused by the blend.
    phi : float
        The jaws' half opening (rad).
    gain : float
        ``lambda`` (1/s).
    eps0, eps_max : float
        The blend's bounds on ``|eps_delta|`` (m).

    Returns
    -------
    u : ndarray, shape (4,)
        The blended command.
    rho : float
        The weight of ``u`` (0 to 1).

    Raises
    ------
    ValueError
        Unless ``0 < eps0 < eps_max``.
    """
    if not 0 < eps0 < eps_max:
        raise ValueError(f"gain adaptation: need 0 < eps0 < eps_delta_max, got {eps0}, {eps_max}")
    a = abs(eps_delta)
    rho = 1.0 if a < eps0 else (0.0 if a > eps_max else (eps_max - a) / (eps_max - eps0))
    u_prime = np.array([0.0, -gain * eps_delta / (-2.0 * np.tan(phi)), 0.0, 0.0])
    return rho * np.asarray(u, dtype=np.float64) + (1.0 - rho) * u_prime, rho


def fulcrum_error(T: np.ndarray, apex: np.ndarray, R: np.ndarray) -> np.ndarray:
    """``eps_T`` (Fig. 7a): the vector from the shaft axis to ``T``, perpendicular to the shaft.

    Parameters
    ----------
    T : ndarray, shape (3,)
        The trocar point in F_P (m).
    apex : ndarray, shape (3,)
        The jaws' apex in F_P (m).
    R : ndarray, shape (3, 3)
        ``^P R_I``; the shaft runs through the apex along ``R e_z``.

    Returns
    -------
    ndarray, shape (2,)
        Its x, y components in F_I (m).
    """
    k = R[:, 2]
    w = np.asarray(T, dtype=np.float64) - np.asarray(apex, dtype=np.float64)
    perp = w - (w @ k) * k
    return (R.T @ perp)[:2]


def trocar_twist(u: np.ndarray, u_T: np.ndarray) -> pin.Motion:
    """Eqs. (17)-(18): the instrument twist at the trocar point ``T``, in F_I's axes.

    The end-effector twist is its transform by the rigid displacement (``pin.SE3.act``).

    Parameters
    ----------
    u : ndarray, shape (4,)
        ``(w_y, d_dot, w_x, w_z)`` (eq. 5; rad/s, m/s).
    u_T : ndarray, shape (2,)
        ``(v_x, v_y)``, the trocar's lateral correction (m/s, F_I).

    Returns
    -------
    pinocchio.Motion
        Angular ``[w_x, w_y, w_z]`` (rad/s), linear ``[v_x, v_y, d_dot]`` (m/s).
    """
    wy, dd, wx, wz = (float(v) for v in u)
    vx, vy = (float(v) for v in u_T)
    return pin.Motion(np.array([vx, vy, dd]), np.array([wx, wy, wz]))


def _p1_cell(T, alpha_deg, beta_deg, depths_m, thetas, phi, feature_set, image_extent_m) -> dict:
    """P1 at the (d, theta) samples of one (alpha, beta) cell of :func:`p1_grid`."""
    cell = {"samples": 0, "imaged": 0, "holds": 0, "real": 0, "margin": np.inf, "fails": []}
    for d in depths_m:
        for th in thetas:
            cell["samples"] += 1
            pose = InstrumentPose(T, rotation_zxy(th, np.radians(alpha_deg), np.radians(beta_deg)), float(d), phi)
            try:
                if image_extent_m is not None and not _in_image(crossings(pose)[0], image_extent_m):
                    continue
                r = p1_property(pose, feature_set)
            except (ValueError, np.linalg.LinAlgError):
                continue
            cell["imaged"] += 1
            cell["holds"] += r["holds"]
            cell["real"] += r["real"]
            cell["margin"] = min(cell["margin"], float(np.min(r["eigenvalues"].real)))
            if not r["holds"]:
                cell["fails"].append([float(alpha_deg), float(beta_deg), float(d * 1e3)])
    return cell


def _in_image(M: np.ndarray, extent_m) -> bool:
    """Whether both crossings ``M`` (2, 3) lie in the image ``(x_min, x_max, y_min, y_max)`` (m, F_P)."""
    x0, x1, y0, y1 = extent_m
    return bool(np.all((M[:, 0] >= x0) & (M[:, 0] <= x1) & (M[:, 1] >= y0) & (M[:, 1] <= y1)))


def p1_grid(alphas_deg, betas_deg, depths_m, trocar_height_m: float, phi: float,
            thetas=(0.0, 1.0), image_extent_m=None) -> dict:
    """Property P1 (Vitrani et al. section III-B, appendix) over a grid, instrument through
    ``T = (0, 0, trocar_height_m)``.

    Each (alpha, beta) cell holds ``len(depths_m) * len(thetas)`` samples (d, theta); a sample is
    imaged when both jaws cross the plane in front of the apex and, given ``image_extent_m``, inside
    the image.

    Parameters
    ----------
    alphas_deg, betas_deg : sequence of float
        The grid's ZXY angles alpha and beta (deg).
    depths_m : sequence of float
        Apex depths d from the trocar (m).
    trocar_height_m : float
        The trocar's height above the image plane, z in F_P (m).
    phi : float
        The jaws' half opening (rad).
    thetas : sequence of float, optional
        ZXY angles theta sampled per cell (rad).
    image_extent_m : (float, float, float, float), optional
        ``(x_min, x_max, y_min, y_max)`` of the image (m, F_P); None: the whole plane.

    Returns
    -------
    dict
        The grid (``alpha_deg``, ``beta_deg``, ``depth_mm``, ``trocar_height_mm``, ``phi_deg``,
        ``image_extent_mm`` or None) and, for s1 and s2: ``configurations`` (imaged samples),
        ``holds``, ``real`` (eigenvalues real), ``not_imaged``, ``fails`` ([alpha, beta deg, d mm]);
        per cell, [alpha][beta], None where no sample is imaged: ``map`` the fraction of imaged
        samples where P1 holds, ``margin_map`` the P1 margin, the smallest real part of an
        eigenvalue of ``A`` over them (dimensionless: the slowest error mode of eq. 11 decays at
        ``lambda * margin``; P1 holds where it is > 0, 1 for an exact Jacobian estimate); and
        ``imaged_map`` the fraction of the cell's samples imaged (0 to 1, never None);
        ``margin_min`` the smallest margin of the grid.
    """
    T = np.array([0.0, 0.0, float(trocar_height_m)])
    out = {"alpha_deg": [float(a) for a in alphas_deg], "beta_deg": [float(b) for b in betas_deg],
           "depth_mm": [float(d * 1e3) for d in depths_m], "trocar_height_mm": float(trocar_height_m * 1e3),
           "phi_deg": float(np.degrees(phi)),
           "image_extent_mm": None if image_extent_m is None else [round(float(v) * 1e3, 6) for v in image_extent_m]}
    for fs in FEATURE_SETS:
        cells = [[_p1_cell(T, a, b, depths_m, thetas, phi, fs, image_extent_m) for b in betas_deg] for a in alphas_deg]
        flat = [c for row in cells for c in row]
        imaged = [c for c in flat if c["imaged"]]
        out[fs] = {"configurations": sum(c["imaged"] for c in flat), "holds": sum(c["holds"] for c in flat),
                   "real": sum(c["real"] for c in flat), "not_imaged": sum(c["samples"] - c["imaged"] for c in flat),
                   "fails": [f for c in flat for f in c["fails"]],
                   "map": [[c["holds"] / c["imaged"] if c["imaged"] else None for c in row] for row in cells],
                   "margin_map": [[c["margin"] if c["imaged"] else None for c in row] for row in cells],
                   "imaged_map": [[c["imaged"] / c["samples"] if c["samples"] else 0.0 for c in row] for row in cells],
                   "margin_min": min((c["margin"] for c in imaged), default=None)}
    return out
