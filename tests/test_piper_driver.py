"""Tests for drivers.piper.driver (PiperArm) and drivers.piper.config, end to end against
sim.virtual_piper (VirtualPiper) on a python-can virtual channel, backed by the real MuJoCo arm:
what the tests check is what the simulated joints do, read from the physics, not what the
virtual device reports."""

from __future__ import annotations

import contextlib
import itertools
import math
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import can
import numpy as np
import pydantic
import pytest

from controller.config import LoadedRobot, load_robot_config
from drivers import ArmLifecycle, ArmSpec, JointCommand, JointLimits
from drivers.errors import DriverInitError, DriverStateError, DriverTimeout, LimitViolation
from drivers.piper import (
    ArmStatusCode,
    CtrlMode,
    FrameKind,
    MoveMode,
    PiperArm,
    PiperConfig,
    RejectReason,
    open_bus,
)
from drivers.piper import device as dev
from drivers.piper import protocol as proto
from sim.mujoco_arm import MujocoArm
from sim.mujoco_sim import MujocoSim
from sim.virtual_piper import VirtualPiper

CONFIG = Path(__file__).resolve().parents[1] / "config" / "robots" / "piper.yaml"
RATE_HZ = 200
_channels = itertools.count()


@pytest.fixture(scope="module")
def robot() -> LoadedRobot:
    return load_robot_config(CONFIG)


def _channel() -> str:
    return f"piper-driver-test-{next(_channels)}"


def _until(predicate: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.perf_counter() + timeout_s
    while time.perf_counter() < deadline:
        if predicate():
            return True
        time.sleep(0.002)
    return predicate()


@dataclass
class Rig:
    sim: MujocoSim
    backend: MujocoArm
    device: VirtualPiper
    arm: PiperArm
    channel: str
    spy: can.BusABC  # a third node on the bus: injects frames and sees the driver's

    def sim_q(self) -> np.ndarray:
        """Joint angles straight from the physics [rad]."""
        return self.backend.read(0.0).position_rad

    def drain_spy(self) -> list[can.Message]:
        out = []
        while (m := self.spy.recv(0)) is not None:
            out.append(m)
        return out

    def stream(self, target: Callable[[float], np.ndarray], duration_s: float, gripper_m: float | None = None) -> float:
        """Write ``target(t)`` at 200 Hz for ``duration_s``; return the worst |sim - command| [rad]."""
        worst = 0.0
        t0 = time.perf_counter()
        for k in range(int(duration_s * RATE_HZ)):
            t = k / RATE_HZ
            q = target(t)
            self.arm.write(JointCommand(t, q, np.zeros(6), gripper_m), t0 + t)
            worst = max(worst, float(np.abs(self.sim_q() - q).max()))
            time.sleep(max(0.0, t0 + (k + 1) / RATE_HZ - time.perf_counter()))
        return worst


@contextlib.contextmanager
def _make_rig(robot: LoadedRobot, config: PiperConfig | None = None, **device_kwargs: object) -> Iterator[Rig]:
    channel = _channel()
    sim = MujocoSim(robot.description, np.asarray(robot.config.home_rad))
    spec = robot.arm_specs["left"]
    backend = MujocoArm(spec, sim, robot.description.arms["left"])
    backend.connect()
    dev_bus = can.Bus(interface="virtual", channel=channel)
    arm_bus = can.Bus(interface="virtual", channel=channel)
    spy = can.Bus(interface="virtual", channel=channel, rx_queue_size=20000)
    device = VirtualPiper(backend, dev_bus, **device_kwargs)  # type: ignore[arg-type]
    arm = PiperArm(spec, arm_bus, config or PiperConfig(interface="virtual", channel=channel), owns_bus=True)
    sim.start_realtime()
    device.start()
    try:
        yield Rig(sim, backend, device, arm, channel, spy)
    finally:
        arm.close()
        device.stop()
        sim.stop()
        dev_bus.shutdown()
        spy.shutdown()


@pytest.fixture
def rig(robot: LoadedRobot) -> Iterator[Rig]:
    with _make_rig(robot) as r:
        yield r


@pytest.fixture
def enabled(rig: Rig) -> Rig:
    rig.arm.connect(timeout_s=1.0)
    rig.arm.enable(timeout_s=1.0)
    return rig


def _home(robot: LoadedRobot) -> np.ndarray:
    return np.asarray(robot.config.home_rad, dtype=float)


# -- configuration -----------------------------------------------------------------------------------
def test_config_defaults_and_validation():
    cfg = PiperConfig()
    assert (cfg.interface, cfg.channel, cfg.bitrate, cfg.speed_percent) == ("socketcan", "can0", 1_000_000, 100)
    assert (cfg.mode_resend_period_s, cfg.enable_timeout_s, cfg.feedback_timeout_s) == (0.0, 2.0, 0.05)
    assert PiperConfig(mode_resend_period_s=1).mode_resend_period_s == 1.0  # an int where a float goes
    for bad in ({"bitrate": 500_000}, {"speed_percent": 101}, {"speed_percent": "100"}, {"feedback_timeout_s": 0},
                {"mode_resend_period_s": -0.1}, {"gripper_effort_nm": 6.0}, {"channel": ""}, {"bogus": 1}):  # fmt: skip
        with pytest.raises(pydantic.ValidationError):
            PiperConfig(**bad)


def test_open_bus_opens_the_configured_bus_and_explains_failures():
    bus = open_bus(PiperConfig(interface="virtual", channel=_channel()))
    try:
        assert isinstance(bus, can.BusABC)
    finally:
        bus.shutdown()
    with pytest.raises(DriverInitError, match="no-such-interface:can9") as err:
        open_bus(PiperConfig(interface="no-such-interface", channel="can9"))
    assert "ip link" not in str(err.value)
    with pytest.raises(DriverInitError, match="ip link set can9 up type can bitrate 1000000"):
        open_bus(PiperConfig(interface="socketcan", channel="can9"))  # no such interface on this host


def test_spec_must_have_six_joints(robot):
    lim = JointLimits(*(np.ones(5) * k for k in (-1, 1, 1, 1, 1)))
    spec = ArmSpec("x", tuple(f"j{k}" for k in range(5)), lim, None, "tcp")
    with pytest.raises(ValueError, match="6 joints"):
        PiperArm(spec, can.Bus(interface="virtual", channel=_channel()), owns_bus=True)


# -- lifecycle -----------------------------------------------------------------------------------------
def test_connect_without_an_arm_raises_init_error_naming_the_channel(robot):
    channel = _channel()
    bus = can.Bus(interface="virtual", channel=channel)
    arm = PiperArm(robot.arm_specs["left"], bus, PiperConfig(interface="virtual", channel=channel))
    with pytest.raises(DriverInitError, match=f"virtual:{channel}.*powered"):
        arm.connect(timeout_s=0.2)
    assert arm.lifecycle is ArmLifecycle.UNCONFIGURED
    assert not [t for t in threading.enumerate() if t.name == "piper-rx-left"]
    arm.close()
    bus.send(can.Message(arbitration_id=0x100, data=b"", is_extended_id=False))  # not owned: still open
    bus.shutdown()


def _feed_without_enabling(bus: can.BusABC, stop: threading.Event) -> None:
    """A scripted arm: joint and low-speed feedback at 200 Hz, drivers never enabled."""
    frames = [*dev.encode_joint_feedback([0.0, 1.4, -1.0, 0.0, 0.4, 0.0])]
    frames += [dev.encode_low_speed(m, 24.0, 30, 30, 0) for m in range(1, 7)]
    while not stop.is_set():
        for f in frames:
            bus.send(can.Message(arbitration_id=f.arbitration_id, data=f.data, is_extended_id=False))
        stop.wait(0.005)


def test_enable_times_out_naming_the_joints_and_what_was_awaited(robot):
    channel = _channel()
    feeder_bus = can.Bus(interface="virtual", channel=channel)
    spy = can.Bus(interface="virtual", channel=channel, rx_queue_size=5000)
    stop = threading.Event()
    feeder = threading.Thread(target=_feed_without_enabling, args=(feeder_bus, stop), daemon=True)
    feeder.start()
    arm = PiperArm(robot.arm_specs["left"], can.Bus(interface="virtual", channel=channel),
                   PiperConfig(interface="virtual", channel=channel, enable_timeout_s=5.0), owns_bus=True)  # fmt: skip
    try:
        arm.connect(timeout_s=1.0)
        t0 = time.perf_counter()
        with pytest.raises(DriverTimeout, match=r"joints \[1, 2, 3, 4, 5, 6\].*0x261-0x266.*0x471") as err:
            arm.enable(timeout_s=0.35)  # the shorter of the call's and the config's bound
        assert 0.3 < time.perf_counter() - t0 < 2.0
        assert isinstance(err.value, TimeoutError)
        sent = [m for m in iter(lambda: spy.recv(0), None) if m.arbitration_id == 0x471]
        assert len(sent) >= 3 and all(bytes(m.data) == bytes.fromhex("0702000000000000") for m in sent)  # re-sent
        assert arm.lifecycle is ArmLifecycle.INACTIVE
        with pytest.raises(DriverTimeout, match="firmware"):
            arm.query_firmware(timeout_s=0.05)
        with pytest.raises(DriverTimeout, match=r"no 0x473 from motors \[1, 2, 3, 4, 5, 6\]"):
            arm.query_limits(timeout_s=0.05)
    finally:
        arm.close()
        stop.set()
        feeder.join()
        feeder_bus.shutdown()
        spy.shutdown()


def test_enable_confirms_on_the_drivers_bits(rig):
    arm = rig.arm
    arm.connect(timeout_s=1.0)
    assert not arm.read(time.perf_counter()).enabled
    with pytest.raises(DriverStateError, match="enable"):
        arm.write(JointCommand(0.0, rig.sim_q(), np.zeros(6)), 0.0)
    arm.enable(timeout_s=1.0)
    assert arm.lifecycle is ArmLifecycle.ACTIVE
    assert arm.read(time.perf_counter()).enabled and all(rig.device.motors_enabled)
    assert all(arm.device_status.motors_enabled)
    assert rig.backend.lifecycle is ArmLifecycle.ACTIVE or _until(lambda: rig.backend.lifecycle is ArmLifecycle.ACTIVE, 1.0)


def test_disable_powers_the_motors_down(enabled):
    enabled.arm.disable()
    assert enabled.arm.lifecycle is ArmLifecycle.INACTIVE
    assert _until(lambda: not enabled.arm.read(time.perf_counter()).enabled, 1.0)
    assert _until(lambda: enabled.backend.lifecycle is ArmLifecycle.INACTIVE, 1.0)
    assert not any(enabled.device.motors_enabled)


def test_close_is_idempotent_stops_the_thread_and_shuts_an_owned_bus(enabled):
    arm = enabled.arm
    arm.close()
    arm.close()
    assert arm.lifecycle is ArmLifecycle.UNCONFIGURED
    assert not [t for t in threading.enumerate() if t.name == "piper-rx-left"]
    with pytest.raises(can.CanOperationError):  # owns_bus=True: shut down
        arm._bus.send(can.Message(arbitration_id=0x100, data=b"", is_extended_id=False))
    with pytest.raises(DriverStateError, match="closed"):
        arm.connect()
    assert not any(enabled.device.motors_enabled)  # close() disabled the arm first


# -- streaming ---------------------------------------------------------------------------------------------
def test_streamed_targets_are_followed_by_the_simulated_arm(robot, enabled):
    arm, home = enabled.arm, _home(robot)
    amplitude = np.array([0.2, 0.1, -0.1, 0.2, 0.1, 0.3])

    def target(t: float) -> np.ndarray:
        return home + amplitude * math.sin(2 * math.pi * 0.5 * t)

    before = arm.counters
    t0 = time.perf_counter()
    worst = enabled.stream(target, 1.0, gripper_m=0.03)
    final = target(1.0 - 1 / RATE_HZ)
    assert worst < 0.05, f"tracking error {worst:.4f} rad"  # ~10 ms of lag at <= 0.95 rad/s
    assert _until(lambda: np.abs(enabled.sim_q() - final).max() < 2e-3, 0.5)
    assert _until(lambda: abs(enabled.backend.read(0.0).gripper_position_m - 0.03) < 1e-3, 0.5)
    time.sleep(0.2)  # settled: the feedback (<= 5 ms old) equals the physics
    state = arm.read(time.perf_counter())
    assert state.position_rad == pytest.approx(enabled.sim_q(), abs=2e-4)  # 0.001 deg + one period
    assert state.gripper_position_m == pytest.approx(0.03, abs=1e-3)
    assert arm.feedback_age_s(time.perf_counter()) < 0.03 and arm.feedback_ok()
    status = arm.device_status
    assert status.arm.ctrl_mode is CtrlMode.CAN_CTRL and status.arm.mode_feed is MoveMode.MOVE_J
    assert status.arm.arm_status is ArmStatusCode.NORMAL and not status.faults
    assert status.end_pose_xyz_m is not None and status.gripper.enabled
    c = arm.counters
    elapsed = time.perf_counter() - t0
    assert c.commands_written - before.commands_written == 200 and c.commands_refused == 0
    for fid in (0x151, 0x155, 0x156, 0x157, 0x159):  # default: the mode goes out with every command
        assert c.frames_sent_by_id[fid] - before.frames_sent_by_id.get(fid, 0) >= 200
    received = c.frames_received - before.frames_received
    assert 0.75 * 3040 * elapsed < received < 1.15 * 3040 * elapsed, f"{received} frames in {elapsed:.2f} s"
    assert c.frames_rejected == 0 and c.send_errors == 0 and c.receive_errors == 0
    kinds = c.frames_decoded_by_kind
    assert kinds[FrameKind.HIGH_SPEED] == pytest.approx(6 * kinds[FrameKind.STATUS], rel=0.05)
    assert kinds[FrameKind.LOW_SPEED] == pytest.approx(6 / 5 * kinds[FrameKind.STATUS], rel=0.1)


def test_velocity_and_effort_come_from_the_high_speed_frames(robot, enabled):
    home = _home(robot)
    seen: list[tuple[float, float]] = []  # (driver's J6 velocity, the physics' J6 velocity) per tick

    def ramp(t: float) -> np.ndarray:
        seen.append((enabled.arm.read(time.perf_counter()).velocity_rad_s[5], enabled.backend.read(0.0).velocity_rad_s[5]))
        return home + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.5 * t])

    enabled.stream(ramp, 0.4)
    reported, simulated = np.array(seen[10:]).T  # after the start-up transient
    # Medians: a loaded host may delay a few ticks, and the arm then catches up faster.
    assert np.median(reported) == pytest.approx(0.5, abs=0.15)  # 0.001 rad/s on the wire
    # the arm's own velocity, at most a period or two old: the physics' velocity jitters from tick
    # to tick (PD servo), so compare at the best of those lags, not sample against sample
    lag_error = [np.median(np.abs(reported[k:] - simulated[: len(simulated) - k])) for k in range(3)]
    assert min(lag_error) < 0.15, lag_error
    state = enabled.arm.read(time.perf_counter())
    assert np.abs(state.effort_nm).max() > 0.0  # gravity load through current x torque constant


def test_mode_resend_period_thins_out_the_mode_frames(robot):
    with _make_rig(robot, PiperConfig(interface="virtual", channel="unused", mode_resend_period_s=0.1)) as rig:
        rig.arm.connect(1.0)
        rig.arm.enable(1.0)
        home = _home(robot)
        rig.stream(lambda t: home, 1.0)
        c = rig.arm.counters
        assert c.frames_sent_by_id[0x155] == 200
        assert 9 <= c.mode_frames_sent <= 11 and c.frames_sent_by_id[0x151] == c.mode_frames_sent


def test_speed_percent_limits_how_fast_the_arm_moves(robot):
    with _make_rig(robot, PiperConfig(interface="virtual", channel="unused", speed_percent=10)) as rig:
        rig.arm.connect(1.0)
        rig.arm.enable(1.0)
        q0 = rig.sim_q().copy()
        target = q0 + np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.5])
        rig.stream(lambda t: target, 0.5)  # 10 % of 3 rad/s = 0.3 rad/s: about 0.15 rad in 0.5 s
        moved = rig.sim_q()[5] - q0[5]
        assert 0.08 < moved < 0.2, f"moved {moved:.3f} rad"


def test_out_of_limit_commands_are_refused_before_anything_is_sent(robot, enabled):
    arm, home = enabled.arm, _home(robot)
    spec = arm.spec
    enabled.drain_spy()
    for j, value in ((2, 0.01), (0, spec.limits.position_max_rad[0] + 1e-6), (5, -3.0)):
        q = home.copy()
        q[j] = value
        with pytest.raises(LimitViolation) as err:
            arm.write(JointCommand(0.0, q, np.zeros(6), 0.02), time.perf_counter())
        assert err.value.index == j and err.value.quantity == "position_rad"
        assert "nothing was sent" in "".join(err.value.__notes__)
    with pytest.raises(ValueError, match="non-finite"):
        arm.write(JointCommand(0.0, np.full(6, np.nan), np.zeros(6)), 0.0)
    assert not [m for m in enabled.drain_spy() if m.arbitration_id in (0x151, 0x155, 0x156, 0x157, 0x159)]
    assert arm.counters.commands_refused == 3 and arm.counters.commands_written == 0
    q_sim = enabled.sim_q().copy()
    time.sleep(0.05)
    assert np.abs(enabled.sim_q() - q_sim).max() < 1e-3


def test_gripper_targets_are_clamped_to_the_spec(robot, enabled):
    home = _home(robot)
    enabled.stream(lambda t: home, 0.3, gripper_m=0.5)
    assert _until(lambda: abs(enabled.backend.read(0.0).gripper_position_m - 0.07) < 1e-3, 1.0)


# -- the device's own stop, errors and queries -------------------------------------------------------------
def test_stop_freezes_the_arm_and_resume_needs_a_new_enable(robot, enabled):
    arm, home = enabled.arm, _home(robot)
    enabled.stream(lambda t: home + np.array([0.4 * t, 0, 0, 0, 0, 0]), 0.25)
    arm.stop()
    assert _until(lambda: arm.device_status.emergency_stopped, 1.0)
    time.sleep(0.05)
    frozen = enabled.sim_q().copy()
    enabled.stream(lambda t: home + np.array([0.1 + 0.4 * t, 0, 0, 0, 0, 0]), 0.3)  # ignored by the arm
    assert np.abs(enabled.sim_q() - frozen).max() < 2e-3
    arm.resume()
    assert arm.lifecycle is ArmLifecycle.INACTIVE
    assert _until(lambda: not arm.read(time.perf_counter()).enabled, 1.0)
    assert _until(lambda: arm.device_status.arm.arm_status is ArmStatusCode.NORMAL, 1.0)
    assert arm.device_status.arm.ctrl_mode is CtrlMode.STANDBY
    arm.enable(1.0)
    q = enabled.sim_q().copy()
    q[0] += 0.05
    enabled.stream(lambda t: q, 0.3)
    assert abs(enabled.sim_q()[0] - q[0]) < 3e-3


def test_device_refuses_an_out_of_limit_frame_and_clear_errors_resets_it(robot, enabled):
    """A raw frame from another node (the driver itself never sends one) sets arm_status 0x04."""
    arm, home = enabled.arm, _home(robot)
    enabled.stream(lambda t: home, 0.05)  # CAN control + MOVE J
    q_before = enabled.sim_q().copy()
    bad = proto.encode_joint_targets_mdeg([170_000, 90_000, 0, 0, 0, 0])  # J1 at 170 deg, beyond 150
    enabled.spy.send(can.Message(arbitration_id=0x155, data=bad[0].data, is_extended_id=False))
    assert _until(lambda: arm.device_status.arm.arm_status is ArmStatusCode.TARGET_EXCEEDS_LIMIT, 1.0)
    assert arm.device_status.arm.joint_angle_limit == (True, False, False, False, False, False)
    assert "joint 1 angle limit" in arm.device_status.faults
    time.sleep(0.05)
    assert np.abs(enabled.sim_q() - q_before).max() < 1e-3  # neither J1 nor J2 moved
    arm.clear_errors()
    assert _until(lambda: arm.device_status.arm.arm_status is ArmStatusCode.NORMAL, 1.0)
    # The 0x476 response to the 0x475 clear and the next 0x2A1 status travel as separate frames.
    assert _until(lambda: arm.device_status.last_response.instruction_index == 0x75, 1.0)


def test_queries_return_the_firmware_and_the_spec_limits(robot):
    with _make_rig(robot, firmware="S-V1.8-2") as rig:
        rig.arm.connect(1.0)
        assert rig.arm.query_firmware(timeout_s=0.5) == "S-V1.8-2"
        assert rig.arm.device_status.firmware == "S-V1.8-2"
        limits = rig.arm.query_limits(timeout_s=0.5)
        spec = rig.arm.spec.limits
        assert limits.min_angle_rad == pytest.approx(spec.position_min_rad, abs=math.radians(0.05))
        assert limits.max_angle_rad == pytest.approx(spec.position_max_rad, abs=math.radians(0.05))
        assert limits.max_speed_rad_s == pytest.approx(spec.velocity_max_rad_s)
        assert limits.max_acc_rad_s2 == pytest.approx(spec.acceleration_max_rad_s2)
        with pytest.raises(ValueError):
            limits.max_speed_rad_s[0] = 1.0  # read-only


# -- robustness ----------------------------------------------------------------------------------------
def test_garbage_on_the_bus_is_counted_and_never_corrupts_the_state(enabled):
    arm = enabled.arm
    junk = [
        can.Message(arbitration_id=0x2A5, data=bytes(3), is_extended_id=False),
        can.Message(arbitration_id=0x2A5, data=bytes(8), is_extended_id=True),
        can.Message(arbitration_id=0x2A5, is_remote_frame=True, is_extended_id=False),
        can.Message(arbitration_id=0x2A6, data=(3_000_001).to_bytes(4, "big") * 2, is_extended_id=False),
        can.Message(arbitration_id=0x3FF, data=bytes(8), is_extended_id=False),
        can.Message(arbitration_id=0x155, data=bytes(8), is_extended_id=False),  # a foreign commander
    ]
    for _ in range(20):
        for m in junk:
            enabled.spy.send(m)
    assert _until(lambda: arm.counters.frames_rejected >= 100, 0.5)
    c = arm.counters
    r = c.frames_rejected_by_reason
    assert (r[RejectReason.TOO_SHORT], r[RejectReason.EXTENDED_ID], r[RejectReason.REMOTE_FRAME]) == (20, 20, 20)
    assert (r[RejectReason.IMPLAUSIBLE_VALUE], r[RejectReason.UNKNOWN_ID]) == (20, 20)
    assert c.frames_decoded_by_kind[FrameKind.FOREIGN_COMMAND] == 20
    time.sleep(0.02)
    assert arm.read(time.perf_counter()).position_rad == pytest.approx(enabled.sim_q(), abs=1e-3)


def test_lost_feedback_shows_as_stale_and_is_counted(robot, enabled):
    arm = enabled.arm
    enabled.device.stop()
    time.sleep(0.1)
    now = time.perf_counter()
    assert arm.feedback_age_s(now) > 0.09 and not arm.feedback_ok(now)
    assert now - arm.read(now).stamp_s > 0.09  # the loop judges staleness from stamp_s
    arm.write(JointCommand(0.0, _home(robot), np.zeros(6)), now)
    assert arm.counters.writes_with_stale_feedback == 1


def test_read_never_waits_on_the_bus(enabled):
    """read() returns the receiver thread's newest state; with the arm silent it still returns at
    once (the state's stamp tells its age) instead of waiting for a frame. Its cost is in bench/bus.py."""
    before = enabled.arm.read(time.perf_counter())
    enabled.device.stop()
    time.sleep(0.05)
    t0 = time.perf_counter()
    states = [enabled.arm.read(time.perf_counter()) for _ in range(1000)]
    assert time.perf_counter() - t0 < 1.0  # a read that waited for a frame would take the feedback timeout
    assert all(s.stamp_s == states[0].stamp_s for s in states) and states[0].stamp_s >= before.stamp_s


def test_virtual_piper_feedback_rate_matches_the_real_arm(enabled):
    stats0 = enabled.device.stats
    time.sleep(1.0)
    stats = enabled.device.stats
    rate = (stats.feedback_frames_sent - stats0.feedback_frames_sent) / (stats.elapsed_s - stats0.elapsed_s)
    print(f"\nVirtualPiper feedback: {rate:.0f} frames/s (target 3040)")
    assert 0.8 * 3040 < rate < 1.05 * 3040  # the device keeps its schedule (a loaded host costs it a little)
    assert stats.send_errors == 0 and stats.frames_rejected == 0


def test_the_state_counts_complete_joint_feedback_updates(enabled):
    """``JointState.updates`` counts the 0x2A5-0x2A7 groups that arrived (the safety monitor's
    feedback-loss check counts with it): it grows while the arm streams and stops with it.
    (The stream's rate is checked by test_virtual_piper_feedback_rate_matches_the_real_arm.)"""
    s0 = enabled.arm.read(time.perf_counter())
    time.sleep(0.5)
    s1 = enabled.arm.read(time.perf_counter())
    assert s0.updates >= 0 and s1.updates > s0.updates
    enabled.device.stop()
    time.sleep(0.05)
    s2 = enabled.arm.read(time.perf_counter())
    time.sleep(0.1)
    assert enabled.arm.read(time.perf_counter()).updates == s2.updates
