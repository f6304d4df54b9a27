"""The safety layer (usvs.control.safety): twist saturation keeping the direction, acceleration
limits, and the watchdog's reasons to hold still."""
import numpy as np
import pytest

from usvs.control.safety import SafetyLimits, Watchdog, saturate_twist, twist_speeds

RNG = np.random.default_rng(19)


def test_speed_saturation_keeps_the_direction_and_meets_both_limits():
    lim = SafetyLimits(max_linear_acc_m_s2=None, max_angular_acc_rad_s2=None)
    for _ in range(200):
        v = RNG.normal(size=6) * RNG.choice([0.01, 1.0, 100.0])
        out = saturate_twist(v, lim)
        lin, ang = twist_speeds(out.twist)
        assert lin <= lim.max_linear_m_s * (1 + 1e-12) and ang <= lim.max_angular_rad_s * (1 + 1e-12)
        # the same direction: parallel 6-vectors, one limit reached when scaled
        assert np.allclose(out.twist, out.speed_scale * v)
        assert out.speed_scale == 1.0 or np.isclose(lin, lim.max_linear_m_s) or np.isclose(ang, lim.max_angular_rad_s)


def test_acceleration_limit_bounds_the_change_within_the_speed_limits():
    lim = SafetyLimits()
    dt = 0.04
    prev = np.zeros(6)
    for _ in range(300):
        out = saturate_twist(RNG.normal(size=6), lim, prev, dt)
        if np.any(out.twist):
            dlin, dang = twist_speeds(out.twist - prev)
            assert dlin <= lim.max_linear_acc_m_s2 * dt * (1 + 1e-9)
            assert dang <= lim.max_angular_acc_rad_s2 * dt * (1 + 1e-9)
        lin, ang = twist_speeds(out.twist)
        assert lin <= lim.max_linear_m_s * (1 + 1e-9) and ang <= lim.max_angular_rad_s * (1 + 1e-9)
        prev = out.twist


def test_a_stop_passes_at_once_and_a_nan_is_refused():
    lim = SafetyLimits()
    out = saturate_twist(np.zeros(6), lim, np.array([0.05, 0, 0, 0, 0, 0.5]), 0.01)
    assert not np.any(out.twist)
    with pytest.raises(ValueError, match="not finite"):
        saturate_twist([np.nan, 0, 0, 0, 0, 0], lim)
    with pytest.raises(ValueError, match="max_linear_m_s"):
        SafetyLimits(max_linear_m_s=-1.0)


def test_watchdog_timeout_frozen_stale_link_and_resume_on_fresh_features():
    wd = Watchdog(0.1, max_age_s=0.2)
    assert wd.update(0.0, True, 0, 0.0) is None
    assert wd.update(0.05, None) is None  # no frame this period, within the timeout
    assert "no valid features" in wd.update(0.15, None)
    assert "no valid features" in wd.update(0.17, False, 1, 0.16)  # invalid features do not resume
    assert wd.update(0.2, True, 2, 0.19) is None  # fresh and valid: resume
    assert "frozen" in wd.update(0.24, True, 2, 0.19)  # the same frame again
    assert "frozen" in wd.update(0.28, True, 3, 0.19)  # a new id, the same timestamp
    assert "stale" in wd.update(0.6, True, 4, 0.3)  # 0.3 s old on arrival
    assert wd.update(0.64, True, 5, 0.62) is None
    assert "link" in wd.update(0.66, True, 6, 0.65, link_ok=False)
    assert wd.update(0.7, True, 7, 0.69) is None
