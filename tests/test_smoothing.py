"""Tests for controller.smoothing: Ruckig output stays within the velocity, acceleration and
jerk limits for arbitrary streamed targets, reaches targets, stops in a controlled way, and
survives invalid input."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.smoothing import JointSmoother, SmootherStatus
from drivers import JointLimits
from safety.limits import JointLimitFilter

LIMITS = JointLimits(
    position_min_rad=np.full(6, -3.0),
    position_max_rad=np.full(6, 3.0),
    velocity_max_rad_s=np.array([3.0, 3.0, 3.0, 4.0, 4.0, 4.0]),
    acceleration_max_rad_s2=np.array([5.0, 5.0, 5.0, 8.0, 8.0, 8.0]),
    jerk_max_rad_s3=np.array([50.0, 50.0, 50.0, 80.0, 80.0, 80.0]),
)
DT = 0.005
TOL = 1e-6  # relative slack for floating-point round-off


def _check_within_limits(positions: np.ndarray, velocities: np.ndarray, accels: np.ndarray) -> None:
    lim = LIMITS
    assert np.all(np.abs(velocities) <= lim.velocity_max_rad_s * (1 + TOL))
    assert np.all(np.abs(accels) <= lim.acceleration_max_rad_s2 * (1 + TOL))
    jerk = np.diff(accels, axis=0) / DT
    assert np.all(np.abs(jerk) <= lim.jerk_max_rad_s3 * (1 + 1e-4))
    assert np.all(positions >= lim.position_min_rad - 1e-9) and np.all(positions <= lim.position_max_rad + 1e-9)
    # The commanded positions are consistent with the commanded velocities (no teleporting).
    step = np.abs(np.diff(positions, axis=0))
    assert np.all(step <= lim.velocity_max_rad_s * DT * (1 + TOL))


@settings(max_examples=60, deadline=None, derandomize=True)
@given(seed=st.integers(0, 2**32 - 1), jumpiness=st.floats(0.0, 3.0))
def test_output_within_limits_for_random_target_streams(seed, jumpiness):
    """Targets that drift, jump, reverse and leave the position range: every emitted state
    respects v, a, j (jerk from consecutive accelerations) and the position limits."""
    rng = np.random.default_rng(seed)
    smoother = JointSmoother(LIMITS, DT)
    smoother.reset(rng.uniform(-1, 1, 6))
    target = rng.uniform(-1, 1, 6)
    pos, vel, acc = [], [], []
    for _ in range(400):
        if rng.uniform() < 0.05:
            target = rng.uniform(-3.5, 3.5, 6) * min(1.0, jumpiness)
        target = np.clip(target + rng.normal(0, 0.01, 6), -3.0, 3.0)
        status = smoother.step(target)
        assert status is not SmootherStatus.ERROR
        pos.append(smoother.state.position_rad.copy())
        vel.append(smoother.state.velocity_rad_s.copy())
        acc.append(smoother.state.acceleration_rad_s2.copy())
    _check_within_limits(np.array(pos), np.array(vel), np.array(acc))


def test_reaches_a_fixed_target_and_reports_it():
    smoother = JointSmoother(LIMITS, DT)
    smoother.reset(np.zeros(6))
    target = np.array([0.5, -0.3, 0.2, 1.0, -1.0, 0.0])
    for _ in range(1000):
        if smoother.step(target) is SmootherStatus.REACHED:
            break
    np.testing.assert_allclose(smoother.state.position_rad, target, atol=1e-9)
    np.testing.assert_allclose(smoother.state.velocity_rad_s, 0.0, atol=1e-9)


def test_time_optimal_duration_matches_the_limits():
    """0 -> 1 rad on a joint limited to 3 rad/s, 5 rad/s^2, 50 rad/s^3 takes what the limits allow."""
    lim = JointLimits([-3.0], [3.0], [3.0], [5.0], [50.0])
    smoother = JointSmoother(lim, DT)
    smoother.reset(np.zeros(1))
    ticks = 0
    while smoother.step(np.array([1.0])) is not SmootherStatus.REACHED:
        ticks += 1
    # Acceleration-limited triangle with jerk ramps: 2 * sqrt(1 / 5) + 5 / 50 ~= 0.994 s.
    assert ticks * DT == pytest.approx(2 * np.sqrt(1 / 5) + 5 / 50, abs=0.03)


def test_stop_decelerates_within_limits_and_comes_to_rest():
    smoother = JointSmoother(LIMITS, DT)
    smoother.reset(np.zeros(6))
    for _ in range(150):
        smoother.step(np.full(6, 2.5))
    assert np.abs(smoother.state.velocity_rad_s).max() > 1.0
    pos, vel, acc = [], [], []
    for _ in range(400):
        smoother.stop()
        pos.append(smoother.state.position_rad.copy())
        vel.append(smoother.state.velocity_rad_s.copy())
        acc.append(smoother.state.acceleration_rad_s2.copy())
    _check_within_limits(np.array(pos), np.array(vel), np.array(acc))
    np.testing.assert_allclose(vel[-1], 0.0, atol=1e-9)


def test_invalid_target_holds_instead_of_raising():
    smoother = JointSmoother(LIMITS, DT)
    smoother.reset(np.full(6, 0.1))
    before = smoother.state.position_rad.copy()
    assert smoother.step(np.array([np.nan, 0, 0, 0, 0, 0])) is SmootherStatus.ERROR
    np.testing.assert_array_equal(smoother.state.position_rad, before)
    assert smoother.step(np.zeros(6)) is SmootherStatus.MOVING


def test_step_before_reset_is_refused():
    with pytest.raises(RuntimeError, match="reset"):
        JointSmoother(LIMITS, DT).step(np.zeros(6))
    with pytest.raises(ValueError):
        JointSmoother(LIMITS, 0.0)


def test_reset_clips_measured_velocity_to_the_limits():
    smoother = JointSmoother(LIMITS, DT)
    smoother.reset(np.zeros(6), np.full(6, 10.0))
    assert np.all(smoother.state.velocity_rad_s <= LIMITS.velocity_max_rad_s)
    assert smoother.step(np.zeros(6)) is not SmootherStatus.ERROR


@pytest.mark.parametrize("name", ["piper", "realman"])
def test_a_smoother_restarted_from_the_filters_continuation_passes_the_filter(robots, name):
    """The loop restarts teleop's smoother from the safety filter's state whenever the monitor
    changed a command. From the backward differences (``v`` half a step old, ``a`` a step old)
    Ruckig's next sample had a third difference ``a / (2 dt)`` too large: the filter limited it
    again, the loop restarted the smoother again, and a Realman crept 30 cm from the hand. From
    :meth:`JointLimitFilter.continuation` the next sample passes."""
    robot = robots[name]
    spec, dt = robot.arm_specs["left"], robot.config.dt_s
    home = np.array(robot.config.home_rad)
    target = home + 0.8 * np.resize([1.0, -1.0], len(home))
    limited = {"differences": 0, "continuation": 0}
    restarts = range(5, 80, 5)  # during the acceleration, at speed and while braking
    for how in limited:
        for k_restart in restarts:
            f = JointLimitFilter(spec.limits, dt, position_margin_rad=0.02)
            sm = JointSmoother(spec.limits, dt)
            f.reset(home)
            sm.reset(home)
            for _ in range(k_restart):
                sm.step(target)
                f.step(sm.state.position_rad)
            sm.reset(*(f.continuation() if how == "continuation" else (f.q_rad, f.v_rad_s, f.a_rad_s2)))
            sm.step(target)
            limited[how] += f.step(sm.state.position_rad).limited
    assert limited["differences"] == len(restarts)  # the old restart: every time
    assert limited["continuation"] <= 2, limited  # (Realman: 2 of 15, at jerk changes)
