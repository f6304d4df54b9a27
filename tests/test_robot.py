import numpy as np
import pinocchio as pin
import pytest

from usvs.control import Robot, integration_rate


@pytest.fixture(scope="module")
def robot():
    return Robot(wMb=pin.SE3(np.eye(3), np.array([-0.45, -0.1, -0.1])))


Q0 = np.array([0.3, -1.2, 1.5, -1.9, -1.57, 0.4])


def test_jacobian_matches_finite_differences(robot):
    h = 1e-6
    J = robot.jacobian(Q0)
    M0 = robot.placement(Q0)
    num = np.zeros((6, robot.model.nv))
    for j in range(robot.model.nv):
        dq = np.zeros(robot.model.nv)
        dq[j] = h
        plus = pin.log6(M0.inverse() * robot.placement(pin.integrate(robot.model, Q0, dq))).vector
        minus = pin.log6(M0.inverse() * robot.placement(pin.integrate(robot.model, Q0, -dq))).vector
        num[:, j] = (plus - minus) / (2 * h)
    np.testing.assert_allclose(J, num, atol=1e-7)


def test_velocity_step_achieves_the_twist(robot):
    robot.q = Q0.copy()
    twist = np.array([0.02, -0.01, 0.015, 0.05, -0.02, 0.03])
    M0 = robot.placement()
    st = robot.step(twist, 1e-3)
    assert st.stopped is None
    np.testing.assert_allclose(st.twist, twist, atol=1e-9)
    moved = pin.log6(M0.inverse() * robot.placement()).vector / 1e-3
    np.testing.assert_allclose(moved, twist, atol=1e-4)


def test_a_long_step_ends_where_the_twist_takes_the_flange(robot):
    """A 40 ms step of a fast rotation (0.7 rad/s, as the probe servo's theta-u task commands):
    the joint step ends at ^0T_n exp(twist dt) to 1e-9, where a first-order step q + dq dt is off
    by O(|w|^2 dt^2 r), ~1e-4 m here."""
    robot.q = Q0.copy()
    twist = np.array([0.01, -0.02, 0.005, 0.4, -0.3, 0.5])
    dt = 0.04
    M0 = robot.placement()
    target = M0 * pin.exp6(pin.Motion(twist * dt))
    dq = np.linalg.solve(robot.jacobian(Q0), twist)  # far from singular: no damping
    first = robot.placement(pin.integrate(robot.model, Q0, dq * dt))
    assert np.linalg.norm(pin.log6(first.inverse() * target).vector) > 1e-5  # what a first-order step misses
    st = robot.step(twist, dt)
    assert st.stopped is None
    assert np.linalg.norm(pin.log6(robot.placement().inverse() * target).vector) < 1e-9
    np.testing.assert_allclose(pin.log6(M0.inverse() * robot.placement()).vector / dt, twist, atol=1e-8)


def test_first_order_integration_converges_to_the_exact_step():
    """Vitrani et al.'s Fig. 6 (inverse Jacobian, numerical integration): once per period the step
    is the plain first-order one and misses ``exp(twist dt)``; integrated 10x faster the miss falls
    about tenfold (first order in the integration step); no rate: exact."""
    twist = np.array([0.01, -0.02, 0.005, 0.4, -0.3, 0.5])
    dt = 0.04
    miss = {}
    for hz in (25.0, 250.0, None):
        arm = Robot(wMb=pin.SE3(np.eye(3), np.array([-0.45, -0.1, -0.1])), integration_hz=hz)
        arm.q = Q0.copy()
        target = arm.placement() * pin.exp6(pin.Motion(twist * dt))
        if hz == 25.0:
            dq = np.linalg.solve(arm.jacobian(Q0), twist)
            first = arm.placement(pin.integrate(arm.model, Q0, dq * dt))
        assert arm.step(twist, dt).stopped is None
        miss[hz] = np.linalg.norm(pin.log6(arm.placement().inverse() * target).vector)
    np.testing.assert_allclose(miss[25.0], np.linalg.norm(pin.log6(first.inverse() * target).vector), rtol=1e-9)
    assert miss[25.0] > 1e-5 and 6.0 < miss[25.0] / miss[250.0] < 15.0 and miss[None] < 1e-9


@pytest.mark.parametrize("bad", [0.0, -25.0, float("nan"), float("inf"), "fast"])
def test_integration_rate_must_be_a_positive_rate(bad):
    with pytest.raises(ValueError, match="robot.integration_hz"):
        integration_rate(bad)
    assert integration_rate(None) is None and integration_rate(125) == 125.0


def test_joint_velocity_limits_scale_the_step(robot):
    robot.q = Q0.copy()
    st = robot.step(np.array([0, 0, 0, 40.0, 0, 0]), 1e-3)  # far beyond what the wrist can do
    assert st.stopped is None
    assert np.all(np.abs(st.dq) <= robot.model.velocityLimit + 1e-9)
    assert np.isclose(np.max(np.abs(st.dq) / robot.model.velocityLimit), 1.0)
    twist_dir = st.twist / np.linalg.norm(st.twist)
    assert twist_dir[3] > 0.999  # direction kept


def test_position_limit_and_singularity_stop_the_arm(robot):
    q = Q0.copy()
    q[3] = robot.model.upperPositionLimit[3] - 0.021  # wrist 1 next to its limit (the elbow's is singular)
    robot.q = q
    J = robot.jacobian()
    push = J @ np.eye(6)[3]  # the twist that moves wrist 1 up
    st = robot.step(push, 0.1)
    assert st.stopped and "position limit" in st.stopped and np.allclose(robot.q, q)
    q = Q0.copy()
    q[4] = 0.0  # wrist singularity of the UR5: joints 4 and 6 aligned
    robot.q = q
    st = robot.step(np.array([0.01, 0, 0, 0, 0, 0]), 0.01)
    assert st.stopped and "singularity" in st.stopped and np.all(st.dq == 0)


def test_inverse_kinematics_and_unreachable_pose(robot):
    target = robot.placement(Q0)
    q = robot.inverse_kinematics(target, Q0 + 0.1)
    assert np.linalg.norm(pin.log6(robot.placement(q).inverse() * target).vector) < 1e-4
    with pytest.raises(ValueError, match="unreachable pose"):
        robot.inverse_kinematics(pin.SE3(np.eye(3), np.array([3.0, 0, 0])), Q0)


def test_probe_servo_through_the_ur5():
    from usvs.pipeline.servo.probe import load_probe_scenario, run_probe_servo

    res, _ = run_probe_servo(load_probe_scenario("paper-1"), "ideal", robot="ur5")
    assert res["robot"] == "ur5" and res["converged"] and res["final_error_px"] <= 0.5
    assert res["stopped_reason"] is None
