"""The robot layer: a UR5 arm (pinocchio model from the ``example-robot-data`` wheel).

Frames: ``F_0`` world, ``F_b`` robot base (``wMb``), ``F_n`` end-effector = URDF frame ``tool0``, or
a tool frame added on it (``tool``: an instrument's tip).
Twists are ``[v; w]`` (pinocchio order), expressed in ``F_n`` (``LOCAL``).  Joint velocities come
from the end-effector twist by damped least squares, with a damping that grows near singularities
(Nakamura & Hanafusa / Chiaverini); joint velocity limits are met by scaling the whole step, and a
step that would cross a joint position limit or come too close to a singularity is refused: the
arm holds still and the reason is returned.

How a step turns the twist into joint motion (``integration_hz``):
- ``None`` (default): an ideal Cartesian velocity controller.  The step's constant joint velocities
  end exactly where the twist, held for the period, takes the end-effector (``^0T_n exp(v dt)``),
  as an arm whose controller follows the Cartesian command at its own, much faster servo rate does.
- a rate (Hz): the scheme of Vitrani et al. 2007, Fig. 6: the twist goes through the inverse
  Jacobian into joint velocities, integrated numerically (first order) into the joint position
  set-point, ``round(dt * integration_hz)`` times per period, the Jacobian re-evaluated each time.
  The integration error, O(|w|^2 h^2 r) per integration step h, is what makes the fulcrum drift
  when u_T = 0 (their Sec. IV-A, Fig. 7b); it vanishes as the rate grows.
"""
from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

__all__ = ["ur5_urdf_path", "integration_rate", "Robot", "RobotStep"]

_URDF = "cmeel.prefix/share/example-robot-data/robots/ur_description/urdf/ur5_robot.urdf"
#: Newton iterations that make a joint step end exactly where its twist takes the end-effector
_STEP_NEWTON_ITERS = 3


def ur5_urdf_path() -> Path:
    """Where the ``example-robot-data`` wheel put the UR5 URDF.

    Returns
    -------
    pathlib.Path

    Raises
    ------
    ValueError
        If the wheel is not installed.
    """
    for base in sys.path:
        p = Path(base) / _URDF
        if p.is_file():
            return p
    raise ValueError("UR5 model not found: pip install example-robot-data (it ships the URDF)")


def integration_rate(value) -> float | None:
    """A robot's ``integration_hz`` (a scenario's ``[robot]`` field), checked.

    Parameters
    ----------
    value : float, str or None
        The field's value; None when absent.

    Returns
    -------
    float or None
        The rate (Hz), or None for exact steps.

    Raises
    ------
    ValueError
        If the value is not a finite positive number.
    """
    if value is None:
        return None
    try:
        hz = float(value)
    except (TypeError, ValueError):
        hz = float("nan")
    if not (np.isfinite(hz) and hz > 0):
        raise ValueError(f"robot.integration_hz: must be a positive rate (Hz) or absent, got {value!r}")
    return hz


@dataclass(frozen=True)
class RobotStep:
    """One control period of :meth:`Robot.step`.

    Attributes
    ----------
    dq : ndarray, shape (nv,)
        Joint velocities over the period (rad/s); zero when stopped.
    twist : ndarray, shape (6,)
        The end-effector twist ``[v; w]`` they achieve, in F_n (m/s, rad/s).
    stopped : str or None
        Why the arm held still, or None.
    sigma_min : float
        Smallest singular value of the Jacobian at the start of the step.
    """

    dq: np.ndarray
    twist: np.ndarray
    stopped: str | None
    sigma_min: float


class Robot:
    """A serial arm driven in end-effector velocity (frames and stepping: module docstring).

    Parameters
    ----------
    urdf : str or pathlib.Path, optional
        The arm's URDF; default the UR5 of ``example-robot-data``.
    ee_frame : str, optional
        The URDF frame of the flange.
    wMb : pinocchio.SE3, optional
        Base pose ``^0T_b`` in the world F_0 (m); default identity.
    damping : float, optional
        Largest damping factor of the damped least squares (reached as the smallest singular value of
        the Jacobian falls to 0).
    sigma_warn, sigma_stop : float, optional
        Smallest singular value below which the damping starts, and below which a step is refused.
    limit_margin_rad : float, optional
        A step ending closer than this to a joint position limit is refused (rad).
    tool : (str, pinocchio.SE3), optional
        Name and placement in ``ee_frame`` (m) of a tool frame added on the flange (an instrument's
        tip): it becomes the controlled frame F_n.
    integration_hz : float, optional
        None for exact steps, or the rate of the first-order joint integration (Hz).

    Attributes
    ----------
    q : ndarray, shape (nq,)
        The current configuration (rad), neutral at start.
    model, data : pinocchio.Model, pinocchio.Data
        The kinematic model and its work buffer.

    Raises
    ------
    ValueError
        If ``ee_frame`` is not in the URDF, ``integration_hz`` is not a positive rate, or the URDF
        is absent (no ``urdf`` and no ``example-robot-data``).
    """

    def __init__(self, urdf: str | Path | None = None, ee_frame: str = "tool0", wMb: pin.SE3 | None = None,
                 damping: float = 0.05, sigma_warn: float = 0.08, sigma_stop: float = 0.01,
                 limit_margin_rad: float = 0.02, tool: tuple[str, pin.SE3] | None = None,
                 integration_hz: float | None = None):
        """Build the model (parameters: the class docstring)."""
        self.integration_hz = integration_rate(integration_hz)
        path = Path(urdf) if urdf is not None else ur5_urdf_path()
        self.urdf_path = path
        self.model = pin.buildModelFromUrdf(str(path))
        self.data = self.model.createData()
        fid = self.model.getFrameId(ee_frame)
        if fid >= self.model.nframes:
            raise ValueError(f"robot {path.name}: no frame named {ee_frame!r}")
        self.ee = fid
        if tool is not None:
            name, fMt = tool
            parent = self.model.frames[fid]
            self.ee = self.model.addFrame(pin.Frame(name, parent.parentJoint, fid, parent.placement * fMt,
                                                    pin.FrameType.OP_FRAME))
            self.data = self.model.createData()
        self.wMb = pin.SE3.Identity() if wMb is None else wMb
        self.damping, self.sigma_warn, self.sigma_stop = damping, sigma_warn, sigma_stop
        self.margin = limit_margin_rad
        self.q = pin.neutral(self.model)

    # --- kinematics -----------------------------------------------------------------------------
    def placement(self, q: np.ndarray | None = None) -> pin.SE3:
        """The end-effector pose ``^0T_n``.

        Parameters
        ----------
        q : ndarray, shape (nq,), optional
            Configuration (rad); default the current one.

        Returns
        -------
        pinocchio.SE3
            F_n in the world F_0 (m).
        """
        q = self.q if q is None else q
        pin.framesForwardKinematics(self.model, self.data, q)
        return self.wMb * self.data.oMf[self.ee].copy()

    def jacobian(self, q: np.ndarray | None = None) -> np.ndarray:
        """The Jacobian of the end-effector twist in F_n (``LOCAL``), rows ``[v; w]``.

        Parameters
        ----------
        q : ndarray, shape (nq,), optional
            Configuration (rad); default the current one.

        Returns
        -------
        ndarray, shape (6, nv)
            (m/rad in the first three rows, 1 in the last three).
        """
        q = self.q if q is None else q
        return pin.computeFrameJacobian(self.model, self.data, q, self.ee, pin.LOCAL)

    def inverse_kinematics(self, wMn: pin.SE3, q0: np.ndarray | None = None, iters: int = 500,
                           tol: float = 1e-9) -> np.ndarray:
        """A configuration placing the end-effector at ``wMn`` (closed-loop IK, damped least squares).

        Parameters
        ----------
        wMn : pinocchio.SE3
            The target ``^0T_n`` (m).
        q0 : array_like, shape (nq,), optional
            Start configuration (rad); default neutral.
        iters : int, optional
            Iterations at most.
        tol : float, optional
            Convergence on the squared norm of the pose error (``log6``, m and rad).

        Returns
        -------
        ndarray, shape (nq,)
            The configuration (rad), within the joint limits.

        Raises
        ------
        ValueError
            If the pose is out of reach within the joint limits.
        """
        q = pin.neutral(self.model) if q0 is None else np.array(q0, dtype=np.float64)
        for _ in range(iters):
            err = pin.log6(self.placement(q).inverse() * wMn).vector
            if err @ err < tol:
                if np.any(q < self.model.lowerPositionLimit) or np.any(q > self.model.upperPositionLimit):
                    break
                return q
            J = self.jacobian(q)
            dq = J.T @ np.linalg.solve(J @ J.T + 1e-6 * np.eye(6), err)
            q = pin.integrate(self.model, q, dq)
        raise ValueError(f"unreachable pose for the robot: translation {np.round(wMn.translation, 4).tolist()} m "
                         f"(residual {np.linalg.norm(pin.log6(self.placement(q).inverse() * wMn).vector):.2e})")

    # --- velocity control -----------------------------------------------------------------------
    def step(self, twist_n: np.ndarray, dt: float) -> RobotStep:
        """Move for ``dt`` toward an end-effector twist; updates ``q`` (unless stopped).

        Parameters
        ----------
        twist_n : array_like, shape (6,)
            The end-effector twist ``[v; w]`` in F_n (m/s, rad/s).
        dt : float
            The control period (s).

        Returns
        -------
        RobotStep
            The joint velocities, the twist achieved, and why the arm held still (near a singularity, a
            joint at its limit), if it did.

        Raises
        ------
        ValueError
            If the twist is not 6 finite numbers.
        """
        v = np.asarray(twist_n, dtype=np.float64)
        if v.shape != (6,) or not np.all(np.isfinite(v)):
            raise ValueError(f"robot step: expected a finite 6-vector twist, got {twist_n}")
        J = self.jacobian()
        s = np.linalg.svd(J, compute_uv=False)
        smin = float(s[-1])
        zero = np.zeros(self.model.nv)
        if smin < self.sigma_stop:
            return RobotStep(zero, np.zeros(6), f"near a singularity (smallest singular value {smin:.4f})", smin)
        lam2 = 0.0 if smin >= self.sigma_warn else self.damping**2 * (1.0 - (smin / self.sigma_warn) ** 2)
        dq = self._joint_velocities(J, lam2, v)
        if self.integration_hz is None:
            q_next = self._exact_step(dq, dt, J, lam2)
        else:
            q_next = self._integrated_step(dq, dt, lam2, v)
        lo = self.model.lowerPositionLimit + self.margin
        hi = self.model.upperPositionLimit - self.margin
        bad = np.nonzero((q_next < lo) | (q_next > hi))[0]
        if bad.size:
            j = int(bad[0])
            name = self.model.names[j + 1]
            return RobotStep(zero, np.zeros(6), f"joint {name} at its position limit ({self.q[j]:.3f} rad)", smin)
        dq_step = pin.difference(self.model, self.q, q_next) / dt
        self.q = q_next
        return RobotStep(dq_step, J @ dq, None, smin)

    def _joint_velocities(self, J: np.ndarray, lam2: float, v: np.ndarray) -> np.ndarray:
        """Damped least-squares joint velocities of the twist ``v``, scaled as a whole to meet every
        joint's velocity limit (the direction kept)."""
        dq = J.T @ np.linalg.solve(J @ J.T + lam2 * np.eye(6), v)
        ratio = np.max(np.abs(dq) / self.model.velocityLimit)
        return dq / ratio if ratio > 1.0 else dq

    def _integrated_step(self, dq: np.ndarray, dt: float, lam2: float, v: np.ndarray) -> np.ndarray:
        """The configuration after ``dt`` s of first-order integration of the inverse-Jacobian joint
        velocities at ``integration_hz`` (Vitrani et al. 2007, Fig. 6): ``n = round(dt *
        integration_hz)`` (>= 1) steps of ``dt / n``, the twist ``v`` held in ``F_n``, the Jacobian
        re-evaluated after the first (``dq``: the first step's joint velocities)."""
        n = max(1, int(round(dt * self.integration_hz)))
        h = dt / n
        q = pin.integrate(self.model, self.q, dq * h)
        for _ in range(n - 1):
            q = pin.integrate(self.model, q, self._joint_velocities(self.jacobian(q), lam2, v) * h)
        return q

    def _exact_step(self, dq: np.ndarray, dt: float, J: np.ndarray, lam2: float) -> np.ndarray:
        """The configuration after ``dt`` s, at constant joint velocities ending where the twist
        ``J dq``, held for ``dt``, takes the end-effector: ``^0T_n exp(J dq dt)`` (Newton on the pose
        error from the first-order ``q + dq dt``, which is off by O(|w|^2 dt^2 r), 1.7e-4 m on a 40 ms
        step of a 0.7 rad/s rotation: the probe servo's theta-u task, turning about the string
        crossing, drifted the crossing by 0.6-0.9 px through the arm and never settled).  Falls back
        to the first-order step when the correction would exceed a joint velocity limit."""
        first = pin.integrate(self.model, self.q, dq * dt)
        target = self.placement() * pin.exp6(pin.Motion(J @ dq * dt))
        q = first
        for _ in range(_STEP_NEWTON_ITERS):
            err = pin.log6(self.placement(q).inverse() * target).vector
            if np.linalg.norm(err) < 1e-12:
                break
            Jq = self.jacobian(q)
            q = pin.integrate(self.model, q, Jq.T @ np.linalg.solve(Jq @ Jq.T + lam2 * np.eye(6), err))
        speed = np.abs(pin.difference(self.model, self.q, q) / dt) / self.model.velocityLimit
        return q if np.max(speed) <= 1.0 + 1e-9 else first
