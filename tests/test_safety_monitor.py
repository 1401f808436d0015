"""Tests for safety.monitor on synthetic states: what it emits for each kind of request and
each watchdog, how faults latch and reset, and what it writes out. The whole-system reactions,
watched on the simulated arms, are in tests/faults/."""

from __future__ import annotations

import json

import numpy as np
import pytest

from drivers import ArmSpec, DeviceFault, FaultSeverity, GripperSpec, JointCommand, JointLimits, JointState
from safety import (
    EngageConfig,
    EngagementRefused,
    ImplausibleFeedback,
    ResetRefused,
    SafetyConfig,
    SafetyEventKind,
    SafetyMonitor,
    StopCategory,
)

LIMITS = JointLimits(np.full(3, -1.0), np.full(3, 1.0), np.full(3, 2.0), np.full(3, 5.0), np.full(3, 50.0))
SPEC = ArmSpec("left", ("a", "b", "c"), LIMITS, GripperSpec(0.0, 0.07, 0.1), "tcp")
DT = 0.01


def _monitor(tmp_path=None, **config) -> SafetyMonitor:
    monitor = SafetyMonitor({"left": SPEC}, DT, SafetyConfig(position_margin_rad=0.0, **config), dump_dir=tmp_path)
    monitor.reset("left", JointState(0.0, np.zeros(3), np.zeros(3), gripper_position_m=0.02))
    return monitor


def _cmd(q, t=0.0, g=None) -> JointCommand:
    return JointCommand(t, np.asarray(q, dtype=float), np.zeros(3), g)


def _state(t, q=(0.0, 0.0, 0.0)) -> JointState:
    return JointState(t, np.asarray(q, dtype=float), np.zeros(3))


def _run(monitor, targets, t0=0.0, faults=None, fresh=True):
    """Feed ``targets`` (one per tick), with fresh feedback each tick; return the emitted positions."""
    out = []
    for k, q in enumerate(targets):
        t = t0 + k * DT
        state = _state(t if fresh else t0)
        cmd = monitor.check({"left": state}, {"left": _cmd(q, t, 0.03)}, t, faults)["left"]
        out.append(cmd.position_rad)
    return np.array(out)


def _within_limits(q: np.ndarray, q0: np.ndarray) -> None:
    seq = np.vstack([q0, q0, q0, q])  # the stream continues from rest at q0
    v = np.diff(seq, axis=0) / DT
    a = np.diff(v, axis=0) / DT
    j = np.diff(a, axis=0) / DT
    tol = 1e-6
    assert np.all(q <= 1.0 + tol) and np.all(q >= -1.0 - tol)
    assert np.abs(v).max() <= 2.0 * (1 + tol) and np.abs(a).max() <= 5.0 * (1 + tol) and np.abs(j).max() <= 50.0 * (1 + tol)


def test_a_smooth_request_passes_unchanged():
    monitor = _monitor()
    targets = [[0.5 * 0.5 * 5.0 * (k * DT) ** 2 * 0.01, 0.0, 0.0] for k in range(20)]  # gentle
    out = _run(monitor, targets)
    np.testing.assert_array_equal(out, np.array(targets))
    assert not monitor.events


def test_a_jump_is_replaced_by_the_nearest_command_within_every_limit():
    monitor = _monitor()
    out = _run(monitor, [[0.8, -0.8, 0.0]] * 150)
    _within_limits(out, np.zeros(3))
    assert np.abs(out[-1] - [0.8, -0.8, 0.0]).max() < 1e-3  # it gets there, within the limits
    kinds = {e.kind for e in monitor.events}
    assert kinds & {SafetyEventKind.JERK_LIMIT, SafetyEventKind.ACCELERATION_LIMIT, SafetyEventKind.VELOCITY_LIMIT}
    assert monitor.book.category is StopCategory.NONE  # limiting is not a stop


def test_a_target_beyond_the_envelope_stops_at_its_edge():
    monitor = _monitor()
    out = _run(monitor, [[1.5, 0.0, 0.0]] * 200)
    _within_limits(out, np.zeros(3))
    assert out[-1][0] == pytest.approx(1.0, abs=1e-6)
    assert any(e.kind is SafetyEventKind.POSITION_LIMIT and e.joint == 0 for e in monitor.events)


def test_non_finite_request_holds_and_is_logged_once_per_episode():
    monitor = _monitor()
    out = _run(monitor, [[0.0, 0.0, 0.0]] * 2 + [[np.nan, 0.0, 0.0]] * 5)
    np.testing.assert_array_equal(out[-1], np.zeros(3))
    assert monitor.counts[SafetyEventKind.NON_FINITE_COMMAND] == 1


def test_the_gripper_is_clamped_to_its_range():
    monitor = _monitor()
    cmd = monitor.check({"left": _state(0.0)}, {"left": _cmd([0, 0, 0], 0.0, 0.5)}, 0.0)["left"]
    assert cmd.gripper_position_m == pytest.approx(0.07)


def _moving(monitor, ticks=40):
    """Drive joint 0 to speed; returns the last time."""
    targets = [[min(0.6, 0.5 * 5.0 * (k * DT) ** 2), 0.0, 0.0] for k in range(ticks)]
    _run(monitor, targets)
    return (ticks - 1) * DT


def test_stale_feedback_latches_an_estop_that_decelerates_within_limits_then_disables(tmp_path):
    monitor = _monitor(tmp_path)
    t = _moving(monitor)
    assert abs(monitor.filters["left"].v_rad_s[0]) > 0.5
    emitted = []
    for k in range(1, 200):  # the feedback stamp stays at t: it goes stale after 50 ms
        now = t + k * DT
        cmd = monitor.check({"left": _state(t)}, {"left": _cmd([0.6, 0, 0], now)}, now)["left"]
        emitted.append(cmd.position_rad)
        if monitor.should_disable("left"):
            monitor.mark_disabled("left", now)
            break
    assert monitor.book.category is StopCategory.ESTOP
    fault = next(iter(monitor.book.faults.values()))
    assert fault.code == "stale_feedback:left" and fault.event.value > 0.05 and fault.event.limit == 0.05
    assert "left" in monitor.disabled_arms and monitor.filters["left"].at_rest()
    q = np.array(emitted)
    v = np.diff(q[:, 0]) / DT
    assert np.abs(np.diff(v) / DT).max() <= 5.0 * (1 + 1e-6)  # a controlled, limited deceleration
    # the ring buffer went to disk when the fault latched
    monitor.book.flush()
    dump = sorted(tmp_path.glob("safety-*-stale_feedback-*.jsonl"))  # (feedback_loss follows later)
    assert len(dump) == 1
    lines = [json.loads(line) for line in dump[0].read_text().splitlines()]
    assert lines[-1]["kind"] == "stale_feedback" and lines[-1]["category"] == "ESTOP"


def test_reset_is_refused_while_the_cause_persists_then_succeeds():
    monitor = _monitor()
    _run(monitor, [[0, 0, 0]] * 3)
    for k in range(10):
        monitor.check({"left": _state(0.0)}, {"left": _cmd([0, 0, 0], 0.1 + k * DT)}, 0.1 + k * DT)
    with pytest.raises(ResetRefused, match="stale_feedback:left"):
        monitor.reset_faults(0.3)
    assert monitor.book.category is StopCategory.ESTOP
    monitor.check({"left": _state(0.31)}, {"left": _cmd([0, 0, 0], 0.31)}, 0.31)  # fresh feedback again
    status = monitor.status()
    assert status.resettable and not status.faults[0].active
    assert "cleared, reset to resume" in status.describe()[0]
    monitor.reset_faults(0.32)
    assert monitor.book.category is StopCategory.NONE and monitor.status().faults == ()


@pytest.mark.parametrize(
    ("severity", "category"),
    [(FaultSeverity.EMERGENCY, StopCategory.ESTOP), (FaultSeverity.PROTECTIVE, StopCategory.PROTECTIVE_STOP),
     (FaultSeverity.WARNING, StopCategory.NONE)],  # fmt: skip
)
def test_device_faults_map_onto_stop_categories(severity, category):
    monitor = _monitor()
    fault = DeviceFault("piper.motor2.over_temperature", "motor 2 at 81 C", severity, joint=1)
    _run(monitor, [[0, 0, 0]] * 3, faults={"left": (fault,)})
    assert monitor.book.category is category
    event = [e for e in monitor.events if e.kind is SafetyEventKind.DEVICE_FAULT]
    assert len(event) == 1 and event[0].joint == 1 and "81 C" in event[0].detail


def test_a_protective_stop_holds_with_power_and_never_disables():
    monitor = _monitor()
    t = _moving(monitor)
    fault = DeviceFault("piper.arm_status.target_over_limit", "target over limit", FaultSeverity.PROTECTIVE)
    for k in range(1, 150):
        monitor.check({"left": _state(t + k * DT)}, {"left": _cmd([0.6, 0, 0], t + k * DT)}, t + k * DT, {"left": (fault,)})
        assert not monitor.should_disable("left")
    assert monitor.filters["left"].at_rest()


def test_loop_overrun_streak_is_a_protective_stop():
    monitor = _monitor(max_missed_deadlines=3)
    for k in range(3):
        monitor.deadline(True, k * DT)
        monitor.check({"left": _state(k * DT)}, {"left": _cmd([0, 0, 0], k * DT)}, k * DT)
    assert monitor.book.category is StopCategory.PROTECTIVE_STOP
    assert monitor.book.faults["loop_overrun"].event.value == 3


def test_lost_feedback_fraction_latches_an_estop():
    monitor = _monitor(feedback_window_s=0.2, max_feedback_loss=0.5)
    stamp = 0.0
    for k in range(60):  # a new state only every third tick: 67 % missing
        now = k * DT
        if k % 3 == 0:
            stamp = now
        monitor.check({"left": _state(stamp)}, {"left": _cmd([0, 0, 0], now)}, now)
    fault = monitor.book.faults["feedback_loss:left"]
    assert fault.event.value == pytest.approx(2 / 3, abs=0.05) and fault.category is StopCategory.ESTOP


def _counted(t: float, updates: int) -> JointState:
    return JointState(t, np.zeros(3), np.zeros(3), enabled=True, updates=updates)


def test_feedback_on_its_own_timer_is_counted_not_sampled():
    """Device and loop both at 100 Hz with jitter: ticks see alternately no new state and two
    (the newest shown). Sampled per tick that reads as 50 % loss; the driver's count says none."""
    monitor = _monitor(feedback_window_s=0.2, max_feedback_loss=0.4)
    updates, stamp = 0, 0.0
    for k in range(80):
        now = k * DT
        if k % 2 == 0:
            updates, stamp = updates + 2, now - 0.001
        monitor.check({"left": _counted(stamp, updates)}, {"left": _cmd([0, 0, 0], now)}, now)
    assert "feedback_loss:left" not in monitor.book.faults
    assert monitor.book.category is StopCategory.NONE


def test_counted_feedback_loss_latches_an_estop():
    monitor = _monitor(feedback_window_s=0.2, max_feedback_loss=0.5)
    updates, stamp = 0, 0.0
    for k in range(60):  # one update every third tick arrives: 67 % missing
        now = k * DT
        if k % 3 == 0:
            updates, stamp = updates + 1, now
        monitor.check({"left": _counted(stamp, updates)}, {"left": _cmd([0, 0, 0], now)}, now)
    fault = monitor.book.faults["feedback_loss:left"]
    assert fault.event.value == pytest.approx(2 / 3, abs=0.05) and fault.category is StopCategory.ESTOP


def test_explicit_estop_latches_and_resets_once_released():
    monitor = _monitor()
    monitor.request_estop("operator pressed stop")
    _run(monitor, [[0, 0, 0]] * 3)
    assert monitor.book.category is StopCategory.ESTOP
    monitor.reset_faults(1.0)
    assert monitor.book.category is StopCategory.NONE


def test_hold_decelerates_one_arm_and_releases():
    monitor = _monitor()
    t = _moving(monitor)
    monitor.hold("left", "operator input stale", t)
    for k in range(1, 120):
        monitor.check({"left": _state(t + k * DT)}, {"left": _cmd([0.6, 0, 0], t + k * DT)}, t + k * DT)
    assert monitor.filters["left"].at_rest() and monitor.book.category is StopCategory.NONE
    assert monitor.counts[SafetyEventKind.STALE_INPUT] == 1
    monitor.hold("left", None, 2.0)
    out = _run(monitor, [[0.6, 0, 0]] * 100, t0=2.0)
    assert out[-1][0] == pytest.approx(0.6, abs=1e-3)


def test_engagement_guard_ramps_or_refuses_a_large_mismatch():
    monitor = _monitor()
    far = _state(0.0, (0.3, 0.0, 0.0))  # measured 0.3 rad away from the command stream
    assert monitor.engage("left", _state(0.0, (0.01, 0, 0)), 0.0) is False
    assert monitor.engage("left", far, 0.0) is True
    assert monitor.filters["left"].q_rad[0] == pytest.approx(0.3)  # restarts at the measured state
    assert monitor.counts[SafetyEventKind.ENGAGE_RAMP] == 1
    # the ramp: the speed scale grows from 0 over ramp_s (1.5 s)
    monitor.check({"left": _state(0.3, (0.3, 0, 0))}, {"left": _cmd([0.3, 0, 0], 0.3)}, 0.3)
    assert monitor.status().arms["left"].speed_scale == pytest.approx(0.2, abs=1e-6)
    strict = _monitor(engage=EngageConfig(action="refuse"))
    with pytest.raises(EngagementRefused, match="mismatch 0.3000 > 0.0500"):
        strict.engage("left", far, 0.0)


def test_engaging_while_stopped_is_refused():
    monitor = _monitor()
    monitor.request_estop("test")
    _run(monitor, [[0, 0, 0]])
    with pytest.raises(EngagementRefused, match="ESTOP"):
        monitor.engage("left", _state(0.0), 0.0)


def test_a_reading_out_of_range_latches_an_estop_and_nothing_is_anchored_on_it():
    bad = _state(0.0, (0.2, 18.7, 0.0))  # joint 1: a corrupted frame, a failed encoder
    idle = _monitor()  # range [-1, 1], tolerance 0.05 rad
    with pytest.raises(EngagementRefused, match="joint 1 reads 18.7000 rad"):  # (ramp would anchor on it)
        idle.engage("left", bad, 0.0)
    assert idle.filters["left"].q_rad.tolist() == [0.0, 0.0, 0.0] and idle.book.category is StopCategory.ESTOP
    monitor = _monitor()
    t = _moving(monitor)
    q_sent = monitor.filters["left"].q_rad.copy()
    out = monitor.check({"left": bad}, {"left": _cmd([0.6, 0, 0], t + DT)}, t + DT)["left"]
    fault = monitor.book.faults["feedback_out_of_range:left"]
    assert fault.category is StopCategory.ESTOP and fault.event.joint == 1 and fault.event.value == pytest.approx(18.7)
    assert "joint 1 reads 18.7000 rad, 17.7000 rad outside its range [-1.0000, 1.0000]" in fault.event.detail
    # the stop continues from what was sent, not from the reading
    assert np.abs(out.position_rad - q_sent).max() <= 2.0 * DT + 1e-9
    with pytest.raises(ImplausibleFeedback, match="joint 1 reads 18.7000 rad"):
        monitor.reset("left", bad, t + DT)
    with pytest.raises(ImplausibleFeedback, match="joint 2 reads -3.0000 rad"):  # this reading's, not the latched one's
        monitor.reset("left", _state(t + DT, (0.2, 0.0, -3.0)), t + DT)
    assert np.abs(monitor.filters["left"].q_rad - out.position_rad).max() < 1e-12  # not re-anchored
    with pytest.raises(ResetRefused, match="feedback_out_of_range:left"):
        monitor.reset_faults(t + DT)
    monitor.check({"left": _state(t + 2 * DT, out.position_rad)}, {"left": _cmd([0.6, 0, 0], t + 2 * DT)}, t + 2 * DT)
    monitor.reset_faults(t + 2 * DT)  # a sane reading again: the cause is gone
    assert monitor.book.category is StopCategory.NONE


def test_a_reading_just_past_the_range_anchors_inside_it():
    """A stop can overshoot the range a little: the stream starts at its edge, which a driver
    accepts, and no fault latches."""
    monitor = _monitor()
    monitor.reset("left", _state(0.0, (1.03, -1.01, 0.0)))
    assert monitor.filters["left"].q_rad.tolist() == [1.0, -1.0, 0.0]
    assert monitor.engage("left", _state(0.0, (1.04, -1.0, 0.6)), 0.0) is True  # ramps from the clamped reading
    assert monitor.filters["left"].q_rad.tolist() == [1.0, -1.0, 0.6]
    assert not monitor.book.faults


class _Boom(Exception):
    pass


def test_a_write_that_fails_is_an_estop_even_when_reads_work():
    monitor = _monitor()
    _run(monitor, [[0, 0, 0]] * 2)
    monitor.driver_error("left", _Boom("bus down"), "write")
    monitor.driver_error("left", None, "read")  # the next tick's read works: the write fault stays
    _run(monitor, [[0, 0, 0]], t0=0.02)
    fault = monitor.book.faults["driver_error:left:write"]
    assert fault.category is StopCategory.ESTOP and "write failed: _Boom: bus down" in fault.event.detail


def _lookahead_reference(q_now, q_request, v, a, max_step, a_max, j_max, dt):
    """The look-ahead in closed form, as numpy: one step towards the request at the speed the
    arm can have next tick, then the jerk-limited braking distance from it; (rest, step)."""
    reach = np.minimum(max_step, (np.abs(v) + a_max * dt) * dt)
    step = np.clip(q_request - q_now, -reach, reach)
    direction = np.sign(step)
    w = np.abs(step) / dt
    acc = np.maximum(a * direction, 0.0)
    t1 = acc / j_max
    d1 = w * t1 + 0.5 * acc * t1 * t1 - j_max * t1**3 / 6.0
    w1 = w + acc * acc / (2.0 * j_max)
    rest = q_now + step + direction * (d1 + w1 * w1 / (2.0 * a_max) + w1 * a_max / (2.0 * j_max))
    return rest, q_now + step


def test_the_look_ahead_is_the_rest_point_after_one_step_and_a_jerk_limited_brake():
    from safety.limits_kernels import lookahead_rest

    rng = np.random.default_rng(7)
    n = 7
    a_max, j_max = rng.uniform(2.0, 20.0, n), rng.uniform(50.0, 3000.0, n)
    max_step = rng.uniform(1.0, 3.0, n) * DT
    out, step = np.empty(n), np.empty(n)
    for _ in range(500):
        q_now = rng.uniform(-2.0, 2.0, n)
        q_request = q_now + rng.choice([0.0, 1e-4, 0.01, 1.0], n) * rng.choice([-1.0, 1.0], n)
        v, a = rng.uniform(-3.0, 3.0, n), rng.uniform(-20.0, 20.0, n)
        lookahead_rest(q_now, q_request, v, a, max_step, a_max, j_max, DT, out, step)
        rest_ref, step_ref = _lookahead_reference(q_now, q_request, v, a, max_step, a_max, j_max, DT)
        np.testing.assert_allclose(out, rest_ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(step, step_ref, rtol=0, atol=1e-15)
    # A request where the arm stands is judged where it stands; a step further out brakes further.
    lookahead_rest(q_now, q_now, v, a, max_step, a_max, j_max, DT, out, step)
    np.testing.assert_array_equal(out, q_now)
    np.testing.assert_array_equal(step, q_now)
    monitor = _monitor()
    near, near_step = monitor._lookahead("left", np.zeros(3), np.full(3, 0.0002))  # within a step from rest
    far, far_step = monitor._lookahead("left", np.zeros(3), np.full(3, 1.0))
    assert np.all(0.0002 < near) and np.all(near < far)
    assert np.all(0.0 < far_step) and np.all(far_step < far)  # the step stops short of the rest point


def test_a_velocity_limit_event_reports_the_speed_the_request_asked_for():
    """The event's value is the request's speed from where the arm was (what the filter judged),
    not the gap left after the limited step, which understated it by the arm's own speed."""
    monitor = _monitor()
    q, v, targets = 0.0, 0.0, []
    for _ in range(60):  # accelerating at 2 rad/s^2 towards 3 rad/s, over the 2 rad/s limit
        v = min(3.0, v + 2.0 * DT)
        q += v * DT
        targets.append([q, 0.0, 0.0])
    out = _run(monitor, targets)
    events = [e for e in monitor.events if e.kind is SafetyEventKind.VELOCITY_LIMIT]
    assert events, [e.kind.value for e in monitor.events]
    k = round(events[0].stamp_s / DT)
    asked = (targets[k][0] - out[k - 1][0]) / DT
    assert events[0].joint == 0 and events[0].limit == 2.0
    assert events[0].value == pytest.approx(asked, rel=1e-9), (events[0], asked)


@pytest.mark.parametrize("speed_m_s", [0.08, 0.15, 0.25])
def test_the_commanded_tcp_stops_at_the_workspace_wall_braking_included(robots, service, speed_m_s):
    """Lock-step PIPER, its left TCP's box 3 cm above home, the hand going 12 cm up: the
    commanded TCP stays within 1 mm of the wall. Each joint brakes on its own and stops at its
    own time, so the TCP's path to a rest point at the wall bulged past it: judging the rest
    point and the step alone, the commanded TCP went 0.7, 2.9 and 1.2 mm past at these speeds;
    with points along the braking path judged too, 0.1-0.3 mm."""
    import mujoco
    import pinocchio as pin

    from controller.robot import build_runtime
    from controller.teleop import OperatorInput
    from drivers import Pose
    from safety import WorkspaceConfig

    loaded = robots["piper"]
    wall_z = 0.204 + 0.03
    box = {"left": WorkspaceConfig(min_xyz_m=(-0.15, -0.25, 0.0), max_xyz_m=(0.70, 0.75, wall_z)),
           "right": loaded.config.safety.workspace["right"]}  # fmt: skip
    cfg = loaded.config.model_copy(update={"safety": loaded.config.safety.model_copy(update={"workspace": box})})
    rt = build_runtime(service, type(loaded)(loaded.path, cfg, loaded.description, loaded.arm_specs, loaded.buses),
                       realtime=False)  # fmt: skip
    arm = loaded.description.pinocchio_arm("left")
    data = arm.model.createData()

    def tcp(q: np.ndarray) -> pin.SE3:
        pin.forwardKinematics(arm.model, data, np.asarray(q, dtype=float))
        return pin.updateFramePlacement(arm.model, data, arm.tcp_frame_id)

    loop = rt.loop
    try:
        loop.start()
        home = tcp(rt.arms["left"].read(0.0).position_rad)
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, np.ascontiguousarray(home.rotation).reshape(9))
        t0 = t = loop.clock.now()
        loop.engage("left")
        z = []
        for _ in range(int(2.5 / loop.period_s)):
            up = min(t - t0, 1.5) * speed_m_s
            rt.channels["left"].inbox.push(OperatorInput(Pose(home.translation + [0.0, 0.0, up], quat, t), None))
            loop.tick(t)
            z.append(tcp(loop.commands["left"].position_rad).translation[2])
            t += loop.period_s
            loop.clock.sleep_until(t)
    finally:
        rt.close()
    assert max(z) > wall_z - 0.002  # it went up to the wall
    assert max(z) - wall_z < 0.001, f"{(max(z) - wall_z) * 1e3:.2f} mm past the wall"
    assert any(e.kind is SafetyEventKind.WORKSPACE for e in rt.monitor.events)


def test_an_empty_braking_path_at_a_wall_is_judged_without_it(robots):
    """A step that leaves the arm at rest has no braking path: the workspace check then judges
    the step and the rest point alone (an empty path once raised IndexError inside the tick)."""
    from safety.geometry import WorkspaceBox
    from safety.scales import WorkspaceScale

    loaded = robots["piper"]
    q = np.asarray(loaded.config.home_rad[:6], dtype=float)
    arm = loaded.description.pinocchio_arm("left")
    import pinocchio as pin

    data = arm.model.createData()
    pin.forwardKinematics(arm.model, data, q)
    z = pin.updateFramePlacement(arm.model, data, arm.tcp_frame_id).translation[2]
    check = WorkspaceScale(loaded.description, {"left": WorkspaceBox((-1.0, -1.0, -1.0), (1.0, 1.0, z + 0.001))})
    found = check.scales({"left": q}, {"left": q}, {"left": q}, braking_path=lambda a: np.empty((0, 6)))
    assert found["left"][0] == 1.0  # at rest 1 mm under the wall: free


def test_the_workspace_check_decides_as_pinocchio_and_the_box_do(robots):
    """The compiled workspace check (TCPs and box distances in one call per arm) against the
    check it replaced: Pinocchio's forward kinematics, then ``WorkspaceBox.decide`` on the step,
    and near a wall on the braking path. Walls are drawn around the TCP, so most cases halt
    (stepping out, resting out, braking out) and many pass (inside, or out and moving back)."""
    import pinocchio as pin

    from safety.geometry import WorkspaceBox
    from safety.scales import WorkspaceScale

    loaded = robots["piper"]
    arm = loaded.description.pinocchio_arm("left")
    data = arm.model.createData()

    def tcp(q):
        pin.forwardKinematics(arm.model, data, q)
        return pin.updateFramePlacement(arm.model, data, arm.tcp_frame_id).translation.copy()

    rng = np.random.default_rng(7)
    home = np.asarray(loaded.config.home_rad[:6], dtype=float)
    halts = paths = 0
    for case in range(400):
        q_now = home + rng.normal(0.0, 0.3, 6)
        q_next = q_now + rng.normal(0.0, 0.04, 6)
        q_step = q_now + 0.3 * (q_next - q_now) + rng.normal(0.0, 0.002, 6)
        path = np.linspace(q_step, q_next, 6) + rng.normal(0.0, 0.01, (6, 6))
        p_now = tcp(q_now)
        lo = p_now - rng.uniform(-0.01, 0.04, 3) if case % 2 else p_now - 0.3  # odd: TCP now out at times
        box = WorkspaceBox(lo, np.maximum(lo + 0.005, p_now + rng.uniform(-0.01, 0.03, 3)))
        check = WorkspaceScale(loaded.description, {"left": box})
        got = check.scales({"left": q_now}, {"left": q_next}, {"left": q_step}, braking_path=lambda a: path)["left"]
        want = box.decide(p_now, tcp(q_next), tcp(q_step))
        near = box.inside_margin_m(p_now) <= check._reach_m["left"] * 1.5 * np.abs(q_next - q_now).sum() + 0.01
        if not want.halt and near:
            paths += 1
            want = box.decide(p_now, tcp(q_next), np.array([tcp(q) for q in path]))
        assert got[0] == want.scale, (case, got, want)
        assert got[2] == pytest.approx(want.value, abs=1e-12), (case, got, want)
        assert got[4] == want.detail or want.scale == 0.0, (case, got, want)
        halts += want.halt
    assert 50 < halts < 350 and paths > 50, (halts, paths)  # both outcomes, and the path, well covered
