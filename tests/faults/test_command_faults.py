"""Faults in what the controller is asked to do: operator input, unreachable and dangerous
targets, policy chunks, loop stalls, an e-stop in fast motion. Each reaction is read off the
simulated arm; every test ends by checking nothing outside the limits was sent."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers import ArmLifecycle, JointCommand
from safety import SafetyEventKind, StopCategory
from safety.geometry import ProximityMonitor, SingularityMonitor

from .conftest import moving, still


class JointPath:
    """An assisted-execution source that commands ``q(t)`` (t since it was set); None = silent."""

    def __init__(self, rig, fn) -> None:  # noqa: ANN001
        self.rig, self.fn = rig, fn
        self.t0 = rig.now()

    def command(self, now_s: float, state) -> JointCommand | None:  # noqa: ANN001
        q = self.fn(now_s - self.t0)
        return None if q is None else JointCommand(now_s, np.asarray(q, dtype=float), np.zeros(len(q)))


def _time_to_rest(samples, arm: str, window_s: float = 0.05, tol_rad: float = 1e-3) -> float:
    """When the simulated arm stopped: the first sample after which it moves less than
    ``tol_rad`` over the next ``window_s``."""
    t = np.array([s.t_s for s in samples])
    q = np.array([s.q_rad[arm] for s in samples])
    for i in range(len(t)):
        ahead = (t >= t[i]) & (t <= t[i] + window_s)
        if t[-1] >= t[i] + window_s and np.abs(q[ahead] - q[i]).max() < tol_rad:
            return float(t[i])
    raise AssertionError(f"arm {arm} never came to rest")


def _home(rig, arm="left") -> np.ndarray:
    return rig.physics_q(arm)


# -- operator input ------------------------------------------------------------------------------
def test_stale_pose_stream_stops_the_arm_and_resumes_on_fresh_input(make_rig):
    rig = make_rig()
    p, quat = rig.home_tcp("left")
    path = moving(p, quat, [0.0, 0.0, 0.08])
    rig.engage({"left": lambda t: path(t) if not 1.0 <= t < 2.0 else None})
    rig.wait_until(lambda: rig.now() - rig.t0_s > 1.0, 3.0)
    moving_tcp = rig.tcp("left")
    assert moving_tcp[2] - p[2] > 0.04  # it was tracking
    rig.wait(0.4)  # 100 ms to notice, then a jerk-limited stop
    assert rig.wait_until(lambda: rig.physics_speed("left") < 0.02, 0.5)
    held = rig.tcp("left")
    assert held[2] - moving_tcp[2] < 0.03  # stopped within a short distance
    event = next(e for e in rig.runtime.monitor.events if e.kind is SafetyEventKind.STALE_INPUT)
    assert event.arm == "left" and event.value > 0.1 and event.limit == 0.1 and event.category is StopCategory.HOLD
    rig.wait_until(lambda: rig.now() - rig.t0_s > 2.6, 3.0)  # input back at t = 2 s: re-clutched, tracks again
    assert rig.tcp("left")[2] - held[2] > 0.02
    assert rig.runtime.monitor.book.category is StopCategory.NONE  # a hold, nothing latched
    rig.assert_nothing_unsafe_was_sent()


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_poses_are_rejected_and_never_move_the_arm(make_rig, bad):
    rig = make_rig()
    p, quat = rig.home_tcp("left")
    path = moving(p, quat, [0.0, 0.0, 0.05])
    poison = np.array([bad, 0.0, 0.0])
    rig.engage({"left": lambda t: (path(t)[0] + poison, quat) if 0.5 <= t < 0.8 else path(t)})
    rig.wait(1.5)
    assert rig.runtime.channels["left"].filter.counters.rejected_nonfinite > 0
    assert rig.tcp("left")[2] - p[2] > 0.03  # carried on once the stream was clean again
    rig.assert_nothing_unsafe_was_sent()


def test_a_pose_teleport_is_rejected_and_the_arm_does_not_jump(make_rig):
    rig = make_rig()
    p, quat = rig.home_tcp("left")
    jump = np.array([0.0, -0.5, 0.0])
    teleported = []

    def hand(t: float):  # noqa: ANN202 - one sample 50 cm away, the first sent from t = 0.5 s
        if t >= 0.5 and not teleported:  # (a time window can fall between two 72 Hz samples)
            teleported.append(t)
            return p + jump, quat
        return p, quat

    rig.engage({"left": hand})
    rig.wait(1.2)
    assert rig.runtime.channels["left"].filter.counters.rejected_jump >= 1
    travel = max(np.linalg.norm(rig.tcp("left", s.q_rad["left"]) - p) for s in rig.samples)
    assert travel < 0.005
    rig.assert_nothing_unsafe_was_sent()


def test_an_unreachable_target_ends_at_the_edge_of_reach_within_the_limits(make_rig):
    rig = make_rig()
    p, quat = rig.home_tcp("left")
    rig.engage({"left": moving(p, quat, [0.5, 0.0, 0.0], until_s=2.0)})  # 1 m forward: far out of reach
    rig.wait(2.0)  # the target stops moving
    counts = rig.runtime.channels["left"].ik_status_counts
    assert sum(n for s, n in counts.items() if s.value in ("unreachable", "limited", "near_singular")) > 0
    # It comes to rest at the edge (how long the last creep along the edge of reach takes
    # varies from run to run) and then stays there instead of oscillating. Rest is no joint
    # moving more than 0.01 rad in 0.8 s: on its way the arm rises and then falls along the
    # edge, and at the top of that swing it is still for a few ticks (a loaded host that slows
    # the loop delays the swing past the target's stop; CI once took that turning point for the
    # rest). A fresh-clone run took a 0.3 s pause for it too, at joint 2 = 2.727 rad, which
    # a quiet run passes at 0.1 rad/s on its way to rest at 2.741 by 2.9 s.
    assert rig.wait_until(lambda: rig.physics_speed("left", window_s=0.8) < 0.01 / 0.8, 6.0)
    rest_q = rig.physics_q("left")
    rig.wait(0.5)
    assert np.abs(rig.physics_q("left") - rest_q).max() < 0.01
    assert rig.runtime.monitor.book.category is StopCategory.NONE
    rig.assert_nothing_unsafe_was_sent()


@pytest.mark.parametrize("robot", ["piper", "realman"])
def test_after_reaching_out_of_range_the_arm_follows_the_hand_back(make_rig, robot):
    """The hand goes 1 m out in front (far out of reach) and comes back to where it started.
    The IK once reached through the PIPER's stretched-elbow singularity (J3 = -2.756 rad) to
    the mirror elbow, at J3's limit, from where it could not come back: the arm stayed at its
    workspace wall, 29 cm from the hand (this test fails without the robot file's bound).
    The Realman did the same in lock-step; in real time it then sometimes crept, its smoother
    and the monitor's jerk filter undoing each other every tick (fixed; the mechanism's own
    test is in tests/test_smoothing.py).

    The hand is still for 0.3 s before it goes: the clutch captures the hand at its first
    filtered pose, and a hand already moving at 0.5 m/s then is ~5 mm on (the Realman came
    back 4-6 mm short of home when the hand left at once: the clutch offset, not the arm)."""
    rig = make_rig(robot)
    p, quat = rig.home_tcp("left")
    x = np.array([1.0, 0.0, 0.0])

    def out_and_back(t: float) -> tuple[np.ndarray, np.ndarray]:
        t -= 0.3  # still, then out 2 s, hold 1 s, back 2 s
        s = 0.5 * min(max(t, 0.0), 2.0) - 0.5 * min(max(t - 3.0, 0.0), 2.0)
        return p + s * x, quat

    rig.engage({"left": out_and_back})
    rig.wait(5.3)
    assert rig.wait_until(lambda: np.linalg.norm(rig.tcp("left", rig.physics_q("left")) - p) < 0.001, 4.0), (
        f"TCP {np.round(rig.tcp('left', rig.physics_q('left')) - p, 3)} m from the hand; q {np.round(rig.physics_q('left'), 3)}, "
        f"IK {np.round(rig.runtime.channels['left'].q_target, 3)}, events "
        f"{sorted({e.kind.value for e in rig.runtime.monitor.events})}")
    joint, stretched = {"piper": (2, -2.756), "realman": (3, 0.0)}[robot]  # home bends the elbow above these
    bent = [s.q_rad["left"][joint] for s in rig.samples]
    assert min(bent) > stretched, f"elbow joint {joint} reached {min(bent):.3f} rad"  # never past it
    assert rig.runtime.monitor.book.category is StopCategory.NONE
    rig.assert_nothing_unsafe_was_sent()


def test_a_hand_leaving_the_workspace_box_halts_the_tcp_at_its_wall(make_rig, robots):
    from safety import WorkspaceConfig

    spec = robots["piper"]
    home_z = 0.204  # PIPER's home TCP height [m]
    box = {"left": WorkspaceConfig(min_xyz_m=(-0.15, -0.25, 0.0), max_xyz_m=(0.70, 0.75, home_z + 0.03)),
           "right": spec.config.safety.workspace["right"]}  # fmt: skip
    rig = make_rig(safety={"workspace": box})
    p, quat = rig.home_tcp("left")
    rig.engage({"left": moving(p, quat, [0.0, 0.0, 0.08], until_s=1.5)})  # 12 cm up: 9 cm beyond the wall
    rig.wait(2.2)
    z = [rig.tcp("left", s.q_rad["left"])[2] for s in rig.samples]
    assert max(z) <= home_z + 0.03 + 0.005  # at the wall, within tracking and braking
    assert max(z) > home_z + 0.02  # it did go up to it
    walls = [e for e in rig.runtime.monitor.events if e.kind is SafetyEventKind.WORKSPACE and e.arm == "left"]
    # Held at the wall the TCP is halted on one tick and free on the next, which once recorded
    # an event per tick (57 here); now a new event only after 0.1 s free: the halt, and a few
    # renewed pushes after the arm came to rest.
    assert 1 <= len(walls) <= 8, [round(e.stamp_s, 3) for e in walls]
    rig.assert_nothing_unsafe_was_sent()


# -- dangerous joint targets (an assisted source asks for them) ----------------------------------
def test_approach_to_a_singular_configuration_is_slowed_and_halted(make_rig, robots):
    mon = SingularityMonitor(robots["piper"].description)  # built before the loop runs
    rig = make_rig()
    q0 = _home(rig)
    target = q0.copy()
    target[4] = 0.0  # PIPER J5 = 0 aligns J4 and J6
    rig.runtime.loop.set_source("left", JointPath(rig, lambda t: target), target_rad=q0)
    rig.wait(3.0)
    kappa = [mon.measure("left", s.q_rad["left"]) for s in rig.samples]
    assert max(kappa) < mon.hard * 1.1  # halted at the hard threshold (plus tracking lag)
    assert abs(rig.physics_q("left")[4]) > 0.03
    assert any(e.kind is SafetyEventKind.SINGULARITY for e in rig.runtime.monitor.events)
    rig.assert_nothing_unsafe_was_sent()


def test_full_speed_approach_to_a_joint_limit_stops_at_the_margin(make_rig):
    rig = make_rig(safety={"workspace": {}})  # J1 swings the TCP out of its box long before the limit
    q0 = _home(rig)
    lim = rig.runtime.robot.arm_specs["left"].limits
    margin = rig.runtime.monitor.config.position_margin_rad
    target = q0.copy()
    target[0] = lim.position_max_rad[0] + 0.5  # beyond J1's limit
    rig.runtime.loop.set_source("left", JointPath(rig, lambda t: target), target_rad=q0)
    rig.wait(3.0)
    peak_speed = max(abs(s.commands["left"].velocity_rad_s[0]) for s in rig.samples if "left" in s.commands)
    assert peak_speed > 2.5  # it did go at (nearly) full speed
    j1 = [s.q_rad["left"][0] for s in rig.samples]
    assert max(j1) <= lim.position_max_rad[0] - margin + 0.01  # the physics overshoots by tracking lag at most
    assert rig.physics_q("left")[0] == pytest.approx(lim.position_max_rad[0] - margin, abs=0.01)
    rig.assert_nothing_unsafe_was_sent()


def test_two_arms_driven_into_each_other_halt_before_the_stop_distance(make_rig, robots):
    prox = ProximityMonitor(robots["piper"].description)  # built first: building it would stall the running loop
    rig = make_rig()
    targets = {}
    for arm, sign in (("left", -1.0), ("right", 1.0)):  # J1 turns each arm towards the other
        q = _home(rig, arm)
        t = q.copy()
        t[0] = sign * 1.5
        targets[arm] = t
        rig.runtime.loop.set_source(arm, JointPath(rig, lambda _t, t=t: t), target_rad=q)
    rig.wait(4.0)
    clearance = [prox.distances(s.q_rad).inter_arm_clearance_m for s in rig.samples]
    stop = rig.runtime.monitor.config.stop_distance_m
    assert min(clearance) >= stop - 0.005
    assert clearance[-1] < rig.runtime.monitor.config.slow_distance_m  # they did get close
    assert any(e.kind is SafetyEventKind.PROXIMITY for e in rig.runtime.monitor.events)
    rig.assert_nothing_unsafe_was_sent()


# -- policy chunks ----------------------------------------------------------------------------------
@pytest.mark.parametrize("fault", ["nan", "out_of_limits", "huge_jump", "silent"])
def test_a_bad_policy_chunk_never_reaches_the_arm(make_rig, fault):
    rig = make_rig(safety={"workspace": {}})  # the 2 rad jump of J1 would leave the TCP box
    q0 = _home(rig)
    lim = rig.runtime.robot.arm_specs["left"].limits

    def chunk(t: float):  # noqa: ANN202
        q = q0.copy()
        q[1] += 0.1 * math.sin(2.0 * t)  # a gentle motion, then the fault from t = 0.5 s
        if t < 0.5:
            return q
        if fault == "nan":
            q[2] = math.nan
        elif fault == "out_of_limits":
            q[3] = lim.position_max_rad[3] + 1.0  # J4 (J3's far end is the stretched-elbow singularity)
        elif fault == "huge_jump":
            q[0] += 2.0
        else:
            return None
        return q

    rig.runtime.loop.set_source("left", JointPath(rig, chunk), target_rad=q0)
    rig.wait(2.5)
    q = rig.physics_q("left")
    monitor = rig.runtime.monitor
    if fault in ("nan", "silent"):
        assert rig.physics_speed("left") < 0.02  # holds
        kind = SafetyEventKind.NON_FINITE_COMMAND if fault == "nan" else SafetyEventKind.STALE_POLICY
        assert any(e.kind is kind for e in monitor.events)
    elif fault == "out_of_limits":
        margin = monitor.config.position_margin_rad
        assert q[3] == pytest.approx(lim.position_max_rad[3] - margin, abs=0.01)
    else:
        assert q[0] == pytest.approx(q0[0] + 2.0, abs=0.02)  # got there, within the limits
    rig.assert_nothing_unsafe_was_sent()


# -- the loop and the stop ---------------------------------------------------------------------------
def test_a_loop_stall_is_a_protective_stop_that_resets(make_rig):
    rig = make_rig(safety={"max_missed_deadlines": 60})
    q0 = _home(rig)
    rig.runtime.loop.set_source("left", JointPath(rig, lambda t: q0 + np.r_[0.3 * math.sin(t), 0, 0, 0, 0, 0]),
                                target_rad=q0)  # fmt: skip
    rig.wait(0.5)
    inner = rig.runtime.loop.on_tick
    stalled = []

    def stall(now_s, states, commands):  # noqa: ANN001, ANN202
        inner(now_s, states, commands)
        if not stalled:
            stalled.append(now_s)
            import time

            time.sleep(0.5)  # 100 periods at 200 Hz (the rig allows 60)

    rig.runtime.loop.on_tick = stall
    rig.wait(1.0)
    monitor = rig.runtime.monitor
    assert monitor.book.category is StopCategory.PROTECTIVE_STOP
    assert "loop_overrun" in monitor.book.faults
    assert rig.physics_speed("left") < 0.02  # holds, powered
    assert rig.runtime.arms["left"].lifecycle is ArmLifecycle.ACTIVE
    rig.runtime.loop.set_source("left", None)
    rig.runtime.loop.reset_faults()
    assert monitor.book.category is StopCategory.NONE
    rig.assert_nothing_unsafe_was_sent()


def test_estop_during_fast_motion_stops_within_the_bound_then_disables(make_rig):
    rig = make_rig()
    q0 = _home(rig)
    lim = rig.runtime.robot.arm_specs["left"].limits
    target = q0.copy()
    target[0] = lim.position_min_rad[0] + 0.1
    rig.runtime.loop.set_source("left", JointPath(rig, lambda t: target), target_rad=q0)
    assert rig.wait_until(lambda: rig.physics_speed("left", 0.02) > 2.5, 3.0)  # at (nearly) full speed
    t_stop = rig.now()
    q_stop = rig.physics_q("left")
    rig.runtime.loop.estop("test: e-stop in fast motion")
    assert rig.wait_until(lambda: rig.runtime.arms["left"].lifecycle is ArmLifecycle.INACTIVE, 3.0)
    rig.wait(0.2)  # samples of the arm at rest, to see that it stays there
    stop_time = _time_to_rest(rig.since(t_stop), "left") - t_stop
    stop_distance = abs(rig.physics_q("left")[0] - q_stop[0])
    v, a, j = lim.velocity_max_rad_s[0], lim.acceleration_max_rad_s2[0], lim.jerk_max_rad_s3[0]
    bound_time = v / a + a / j + 0.15  # the jerk-limited stop + detection + tracking lag
    bound_distance = v * v / (2 * a) + v * a / j + v * 0.05
    print(f"\nPIPER e-stop from {v:.1f} rad/s: {stop_time * 1e3:.0f} ms, {stop_distance:.3f} rad "
          f"(bounds {bound_time * 1e3:.0f} ms, {bound_distance:.3f} rad)")
    assert stop_time < bound_time and stop_distance < bound_distance
    assert rig.runtime.monitor.book.category is StopCategory.ESTOP
    assert "estop_request" in rig.runtime.monitor.book.faults
    rig.assert_nothing_unsafe_was_sent()
