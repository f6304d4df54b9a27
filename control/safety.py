"""The safety layer every command goes through, whatever drives the robot, and the loop's watchdog.

- :class:`SafetyLimits` bounds a Cartesian twist ``[v; w]`` (m/s, rad/s) and its change per
  command period (m/s^2, rad/s^2).  Defaults are those of a clinical robot holding a probe on a
  patient (0.05 m/s, 0.5 rad/s; 0.5 m/s^2, 5 rad/s^2); :data:`CLINICAL_INSTRUMENT_LIMITS` those of
  an intracardiac instrument's tip.
- :func:`saturate_twist` applies them: the twist is first scaled as a whole so that neither its
  linear nor its angular part exceeds its limit (the direction kept, as ViSP's
  ``vpRobot::saturateVelocities`` does), then its change from the last command is cut back along
  the segment between the two (both ends within the speed limits, so is every point between) so
  that neither part changes faster than its acceleration limit.  A zero twist (a hold, a stop)
  passes at once: braking is the robot's own.
- :class:`Watchdog` turns what the loop knows about its input (valid features or not, the frame's
  id and acquisition time, the link) into a reason to hold still: no valid features for longer
  than ``timeout_s``, a frozen stream (the same frame id or a timestamp that does not increase),
  a NaN, a lost link.  The hold lasts until fresh valid features arrive.

Numbers in, numbers out: no usvs import (``control`` is the bottom layer).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["SafetyLimits", "SaturatedTwist", "saturate_twist", "twist_speeds", "Watchdog", "CLINICAL_PROBE_LIMITS", "CLINICAL_INSTRUMENT_LIMITS",
           "DEFAULT_WATCHDOG_TIMEOUT_S"]

#: no valid features for longer than this (s) and the loop holds still
DEFAULT_WATCHDOG_TIMEOUT_S = 0.25


@dataclass(frozen=True)
class SafetyLimits:
    """Bounds on a commanded Cartesian twist ``[v; w]`` (the probe's, or the tool's at its tip).

    Attributes
    ----------
    max_linear_m_s, max_angular_rad_s : float
        Speed limits of the linear and angular parts (norms).
    max_linear_acc_m_s2, max_angular_acc_rad_s2 : float or None
        Limits on how fast each part may change from one command to the next; None: unlimited.
    watchdog_timeout_s : float
        No valid features for longer than this and the loop holds still (:class:`Watchdog`).
    """

    max_linear_m_s: float = 0.05
    max_angular_rad_s: float = 0.5
    max_linear_acc_m_s2: float | None = 0.5
    max_angular_acc_rad_s2: float | None = 5.0
    watchdog_timeout_s: float = DEFAULT_WATCHDOG_TIMEOUT_S

    def __post_init__(self):
        for name in ("max_linear_m_s", "max_angular_rad_s", "max_linear_acc_m_s2", "max_angular_acc_rad_s2",
                     "watchdog_timeout_s"):
            v = getattr(self, name)
            if v is not None and not (np.isfinite(v) and v > 0):
                raise ValueError(f"safety.{name}: must be a finite number > 0, got {v}")


#: a probe on a patient's skin
CLINICAL_PROBE_LIMITS = SafetyLimits()
#: an instrument's tip through a trocar, inside the heart (the twist at the jaws' apex): 5 cm/s, and
#: 1 rad/s (a jaw 1 cm from the apex then moves at most 1 cm/s by rotation)
CLINICAL_INSTRUMENT_LIMITS = SafetyLimits(max_linear_m_s=0.05, max_angular_rad_s=1.0, max_linear_acc_m_s2=0.5,
                                          max_angular_acc_rad_s2=10.0)


@dataclass(frozen=True)
class SaturatedTwist:
    """What :func:`saturate_twist` made of a requested twist.

    Attributes
    ----------
    twist : ndarray (6,)
        The twist to send (m/s, rad/s).
    speed_scale : float
        The factor the requested twist was scaled by to meet the speed limits (1: not saturated).
    acc_scale : float
        The fraction of the change from the last command kept to meet the acceleration limits.
    """

    twist: np.ndarray
    speed_scale: float
    acc_scale: float

    @property
    def saturated(self) -> bool:
        """Whether a limit changed the twist."""
        return self.speed_scale < 1.0 or self.acc_scale < 1.0


def twist_speeds(twist) -> tuple[float, float]:
    """The norms of a twist's linear and angular parts.

    Parameters
    ----------
    twist : array_like, shape (6,)
        ``[v; w]`` (m/s, rad/s).

    Returns
    -------
    tuple of float
        ``(|v|, |w|)`` (m/s, rad/s).
    """
    t = np.asarray(twist, dtype=np.float64).reshape(6)
    return float(np.linalg.norm(t[:3])), float(np.linalg.norm(t[3:]))


def _bound_scale(norm: float, bound: float | None) -> float:
    """The largest factor <= 1 that keeps ``norm`` within ``bound`` (1 when unbounded)."""
    return 1.0 if bound is None or norm <= bound else bound / norm


def saturate_twist(v, limits: SafetyLimits, v_prev=None, dt: float | None = None) -> SaturatedTwist:
    """The twist ``v`` (6, ``[v; w]``, m/s and rad/s) within ``limits``.

    Parameters
    ----------
    v : array_like (6,)
        The requested twist.  A non-finite one is refused (ValueError): the caller holds still.
    limits : SafetyLimits
    v_prev : array_like (6,), optional
        The last command sent; with ``dt``, the change is limited by the acceleration limits.
    dt : float, optional
        The command period (s).

    Returns
    -------
    SaturatedTwist
        The twist, and the factors the speed and acceleration limits applied.

    Raises
    ------
    ValueError
        A non-finite twist (the caller holds still).

    Example
    -------
    >>> import numpy as np
    >>> out = saturate_twist([0.1, 0, 0, 0, 0, 0.2], SafetyLimits())
    >>> out.twist.round(3).tolist(), out.speed_scale
    ([0.05, 0.0, 0.0, 0.0, 0.0, 0.1], 0.5)
    """
    v = np.asarray(v, dtype=np.float64).reshape(6)
    if not np.all(np.isfinite(v)):
        raise ValueError(f"commanded twist is not finite: {v.tolist()}")
    lin, ang = twist_speeds(v)
    c = min(_bound_scale(lin, limits.max_linear_m_s), _bound_scale(ang, limits.max_angular_rad_s))
    out = v * c
    if v_prev is None or dt is None or not np.any(out):
        return SaturatedTwist(out, c, 1.0)
    prev = np.asarray(v_prev, dtype=np.float64).reshape(6)
    dlin, dang = twist_speeds(out - prev)
    a_lin = None if limits.max_linear_acc_m_s2 is None else limits.max_linear_acc_m_s2 * dt
    a_ang = None if limits.max_angular_acc_rad_s2 is None else limits.max_angular_acc_rad_s2 * dt
    s = min(_bound_scale(dlin, a_lin), _bound_scale(dang, a_ang))
    return SaturatedTwist(prev + s * (out - prev) if s < 1.0 else out, c, s)


class Watchdog:
    """Decides, from what the loop knows about its input, whether it must hold still and why.

    Parameters
    ----------
    timeout_s : float
        Longest time (s) without valid features before the loop holds still.
    max_age_s : float, optional
        Features acquired longer ago than this (s) when they arrive are not valid (stale); None:
        no limit on their age.

    Raises
    ------
    ValueError
        ``timeout_s`` not a finite number > 0.

    Notes
    -----
    :meth:`update` is called once per command period.  Once it has given a reason the loop holds
    still until a fresh valid measurement arrives: a new frame id, a timestamp later than the last
    one, features valid and the link up.

    Example
    -------
    >>> wd = Watchdog(0.1)
    >>> wd.update(0.0, True, 0, 0.0) is None, wd.update(0.04, True, 0, 0.0)
    (True, 'image stream frozen: frame 0 (acquired at 0.000 s) received again; holding still')
    >>> wd.update(0.08, True, 2, 0.08) is None
    True
    """

    def __init__(self, timeout_s: float = DEFAULT_WATCHDOG_TIMEOUT_S, max_age_s: float | None = None):
        if not (np.isfinite(timeout_s) and timeout_s > 0):
            raise ValueError(f"watchdog timeout must be a finite number > 0 (s), got {timeout_s}")
        self.timeout_s, self.max_age_s = float(timeout_s), max_age_s
        self.last_id = None
        self.last_stamp = -np.inf
        self.last_valid_t = None  # when the last valid features arrived (s)
        self.reason: str | None = None  # the latched reason to hold, or None

    def start(self, t: float) -> None:
        """The loop starts at ``t``: the timeout counts from here until the first valid features.

        Parameters
        ----------
        t : float
            Now (s, the loop's clock).
        """
        self.last_valid_t = float(t)

    def update(self, t: float, features_ok: bool | None, frame_id=None, timestamp: float | None = None,
               link_ok: bool = True) -> str | None:
        """The reason to hold still at time ``t``, or None to go on.

        Parameters
        ----------
        t : float
            Now (s, the loop's clock).
        features_ok : bool or None
            Whether the measurement that arrived now is valid (finite, tracked, consistent); None
            when none arrived this period.
        frame_id : hashable, optional
            The arrived frame's id (index or content digest); None when none arrived.
        timestamp : float, optional
            Its acquisition time (s, the loop's clock).
        link_ok : bool
            The link to the scanner and the robot is up.

        Returns
        -------
        str or None
            The latched reason (lost link, frozen stream, stale features, timeout), or None.
        """
        if self.last_valid_t is None:
            self.start(t)
        arrived = frame_id is not None
        if not link_ok:
            self.reason = "link to the scanner lost; holding still"
        elif arrived:
            self._arrival(t, bool(features_ok), frame_id, timestamp)
        if self.reason is None and t - self.last_valid_t > self.timeout_s + 1e-9:
            self.reason = (f"no valid features for {t - self.last_valid_t:.3f} s (watchdog timeout "
                           f"{self.timeout_s:.3f} s); holding still")
        return self.reason

    def _arrival(self, t: float, features_ok: bool, frame_id, timestamp) -> None:
        """A measurement arrived: frozen, stale, invalid or fresh (which clears the hold)."""
        stamp = -np.inf if timestamp is None else float(timestamp)
        if frame_id == self.last_id or stamp <= self.last_stamp:
            self.reason = (f"image stream frozen: frame {frame_id} (acquired at {stamp:.3f} s) received again; "
                           "holding still")
            return
        self.last_id, self.last_stamp = frame_id, stamp
        if self.max_age_s is not None and t - stamp > self.max_age_s + 1e-9:
            self.reason = (f"stale features: frame {frame_id} is {t - stamp:.3f} s old (limit {self.max_age_s:.3f} s); "
                           "holding still")
        elif features_ok:  # invalid features clear nothing: the timeout runs on
            self.last_valid_t, self.reason = float(t), None
