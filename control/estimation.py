"""On-line estimation of a line's direction by recursive least squares (Krupa & Chaumette 2006,
eqs. 25-33).

In a frame ``F_f`` fixed to the scene (the probe frame frozen at the start, ``F_f = F_s(t=0)``)
the line is ``x = a z + c``, ``y = b z + d`` (eq. 25); each measured point ``^fP = (x, y, z)`` gives
``Y = (x, y) = Phi^T theta`` with ``Phi^T = [[z, 0, 1, 0], [0, z, 0, 1]]`` (eqs. 26-27).
"""
from __future__ import annotations

import numpy as np

__all__ = ["LineRLS", "direction_from_theta"]


class LineRLS:
    """Recursive least squares of one line's parameters (Krupa & Chaumette eqs. 25-33).

    The line ``x = a z + c``, ``y = b z + d`` in the frame ``F_f`` (the probe frame at the start,
    fixed) is estimated from points of it, ``theta = (a, b, c, d)`` (eqs. 30-31), its direction
    ``^fu = (a, b, 1) / |(a, b, 1)|`` (eq. 32).

    Parameters
    ----------
    theta0 : array_like (4,)
        The initial estimate.
    f0 : float
        The initial covariance ``F_0 = f0 I`` (large: little trust in ``theta0``).

    Raises
    ------
    ValueError
        ``theta0`` not 4 finite numbers, or ``f0 <= 0``.

    Example
    -------
    >>> import numpy as np, usvs
    >>> rls = usvs.LineRLS()
    >>> for z in (0.0, 0.01, 0.02):  # points of the line x = 0.5 z + 0.001, y = 0.002 (m, F_f)
    ...     _ = rls.update([0.5 * z + 0.001, 0.002, z])
    >>> np.round(rls.direction_f(), 4), rls.n
    (array([0.4472, 0.    , 0.8944]), 3)
    """

    def __init__(self, theta0=(1.0, 1.0, 1.0, 1.0), f0: float = 1e8):
        self.theta = np.asarray(theta0, dtype=np.float64).copy()
        if self.theta.shape != (4,) or not np.all(np.isfinite(self.theta)):
            raise ValueError(f"LineRLS theta0: expected 4 finite numbers, got {theta0}")
        if not f0 > 0:
            raise ValueError(f"LineRLS f0: must be > 0, got {f0}")
        self.F = np.eye(4) * float(f0)
        self.n = 0

    def update(self, p_f) -> np.ndarray:
        """Add a point of the line and update ``theta`` (eqs. 30-31).

        ``theta_k = theta_{k-1} + F_k Phi (Y - Phi^T theta_{k-1})`` with
        ``F_k^-1 = F_{k-1}^-1 + Phi Phi^T``, written with the matrix inversion lemma.

        Parameters
        ----------
        p_f : array_like, shape (3,)
            A point ``^fP = (x, y, z)`` of the line in F_f (m).

        Returns
        -------
        ndarray, shape (4,)
            The new ``theta = (a, b, c, d)`` (a, b dimensionless; c, d m).

        Raises
        ------
        ValueError
            If the point is not finite.
        """
        x, y, z = (float(c) for c in p_f)
        if not np.isfinite([x, y, z]).all():
            raise ValueError(f"LineRLS.update: non-finite point {p_f}")
        phi = np.array([[z, 0.0], [0.0, z], [1.0, 0.0], [0.0, 1.0]])  # Phi (4 x 2)
        Y = np.array([x, y])
        S = np.eye(2) + phi.T @ self.F @ phi
        K = self.F @ phi @ np.linalg.inv(S)
        self.F = self.F - K @ phi.T @ self.F
        self.F = 0.5 * (self.F + self.F.T)
        # F_k Phi (Y - Phi^T theta) with F_k = F_{k-1} - K Phi^T F_{k-1}  equals  K (Y - Phi^T theta)
        self.theta = self.theta + K @ (Y - phi.T @ self.theta)
        self.n += 1
        return self.theta

    def direction_f(self) -> np.ndarray:
        """The line's unit direction ``^fu = (a, b, 1) / |(a, b, 1)|`` in F_f (eq. 32).

        Returns
        -------
        ndarray, shape (3,)
        """
        return direction_from_theta(self.theta)


def direction_from_theta(theta) -> np.ndarray:
    """The unit direction ``^fu = (a, b, 1) / |(a, b, 1)|`` of line parameters (eq. 32).

    Parameters
    ----------
    theta : array_like, shape (4,)
        ``(a, b, c, d)`` of the line ``x = a z + c``, ``y = b z + d`` in F_f (eq. 25).

    Returns
    -------
    ndarray, shape (3,)
        ``^fu``, unit, in F_f.
    """
    u = np.array([theta[0], theta[1], 1.0])
    return u / np.linalg.norm(u)
