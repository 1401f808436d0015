"""Faults on the bus and in the arm, injected into the virtual PIPERs (what the real arm or its
CAN bus would do wrong): feedback loss, frame loss, corrupted frames, an arm error status, a
motor over-temperature. Each reaction is read off the simulated arm."""

from __future__ import annotations

import can
import numpy as np
import pytest

from drivers import ArmLifecycle
from drivers.piper import ArmStatusCode, DriverFlag
from controller.robot import build_runtime
from safety import ImplausibleFeedback, ResetRefused, StopCategory

from .conftest import moving


def _teleop(rig, velocity=(0.0, 0.0, 0.04), check_moving=True):  # noqa: ANN001, ANN202
    """Both arms follow a hand moving slowly up; returns once they move."""
    hands = {}
    for arm in ("left", "right"):
        p, quat = rig.home_tcp(arm)
        hands[arm] = moving(p, quat, np.array(velocity), until_s=3.0)
    rig.engage(hands)
    rig.wait(0.6)
    if check_moving:
        assert rig.physics_speed("left", 0.1) > 1e-3


def _stopped_and_disabled(rig) -> bool:  # noqa: ANN001
    arms = rig.runtime.arms.values()
    return all(a.lifecycle is ArmLifecycle.INACTIVE for a in arms)


def test_feedback_loss_is_an_estop_that_stops_and_disables_the_arms(make_rig):
    rig = make_rig()
    _teleop(rig)
    t_fault = rig.now()
    rig.runtime.virtual.devices["left"].silence(True)  # the arm still obeys, but says nothing
    assert rig.wait_until(lambda: _stopped_and_disabled(rig), 3.0)
    monitor = rig.runtime.monitor
    fault = monitor.book.faults["stale_feedback:left"]
    timeout = monitor.config.feedback_timeout_s
    assert fault.category is StopCategory.ESTOP and fault.event.limit == timeout
    assert fault.event.stamp_s - t_fault < timeout + 0.05  # noticed within the timeout + a few ticks
    rig.wait(0.2)
    assert rig.physics_speed("left", 0.1) < 1e-3 and rig.physics_speed("right", 0.1) < 1e-3
    with pytest.raises(ResetRefused, match="stale_feedback:left"):  # still silent
        rig.runtime.loop.reset_faults()
    rig.runtime.virtual.devices["left"].silence(False)
    assert rig.wait_until(lambda: not any(f.active for f in monitor.book.faults.values()), 2.0)
    rig.runtime.loop.reset_faults()
    assert all(a.lifecycle is ArmLifecycle.ACTIVE for a in rig.runtime.arms.values())
    rig.assert_nothing_unsafe_was_sent()


def test_ten_percent_frame_loss_is_tolerated_and_counted(make_rig):
    rig = make_rig()
    before = rig.runtime.arms["left"].counters.frames_received
    rig.runtime.virtual.devices["left"].inject(drop_fraction=0.1, seed=1)
    _teleop(rig)
    rig.wait(1.5)
    assert rig.runtime.monitor.book.category is StopCategory.NONE, rig.runtime.monitor.status().describe()
    assert rig.physics_speed("left", 0.2) > 1e-3  # still tracking the hand
    received = rig.runtime.arms["left"].counters.frames_received - before
    assert received > 0
    rig.assert_nothing_unsafe_was_sent()


@pytest.mark.parametrize("mode", ["payload", "dlc", "random_id"])
def test_corrupted_frames_are_rejected_counted_and_survived(make_rig, mode):
    rig = make_rig()
    _teleop(rig, check_moving=False)  # engaged first: a stopped robot refuses to engage
    rig.runtime.virtual.devices["left"].inject(corrupt_fraction=0.05, corrupt_mode=mode, seed=2)
    rig.wait(1.5)
    counters = rig.runtime.arms["left"].counters
    assert counters.frames_rejected > 0  # seen, counted, not decoded
    state = rig.runtime.loop.states["left"]
    assert np.isfinite(state.position_rad).all() and (np.abs(state.position_rad) < 2 * np.pi).all()
    # A corrupted payload that still decodes can carry an alarming status or a joint angle no
    # arm can have (the CAN CRC makes that a faulty node on a real bus): then the robot stops,
    # for a reason it names, from its own commands (a corrupted angle once became the anchor of
    # an engagement ramp, and the driver refused the next command: the loop died).
    for fault in rig.runtime.monitor.book.faults.values():
        assert fault.code.startswith(("piper.", "feedback_out_of_range:left")) and fault.event.detail, fault
    rig.assert_nothing_unsafe_was_sent()  # and the loop survived it


def test_a_joint_reading_out_of_its_range_is_an_estop_from_the_commands_sent(make_rig):
    rig = make_rig()
    _teleop(rig)
    device = rig.runtime.virtual.devices["left"]
    j5 = rig.runtime.robot.arm_specs["left"].limits.position_max_rad[4]
    device.set_joint_reading(5, 18.7)  # J5's encoder fails: the arm is nowhere near 18.7 rad
    assert rig.wait_until(lambda: _stopped_and_disabled(rig), 3.0)
    monitor = rig.runtime.monitor
    fault = monitor.book.faults["feedback_out_of_range:left"]
    assert fault.category is StopCategory.ESTOP and fault.event.joint == 4 and "reads 18.7000 rad" in fault.event.detail
    rig.wait(0.2)
    assert rig.physics_speed("left", 0.1) < 1e-3
    assert max(abs(s.q_rad["left"][4]) for s in rig.samples) < j5  # the stop never went after the reading
    with pytest.raises(ResetRefused, match="feedback_out_of_range:left"):
        rig.runtime.loop.reset_faults()
    device.set_joint_reading(5, None)
    assert rig.wait_until(lambda: not any(f.active for f in monitor.book.faults.values()), 2.0)
    rig.runtime.loop.reset_faults()
    assert monitor.book.category is StopCategory.NONE
    assert all(a.lifecycle is ArmLifecycle.ACTIVE for a in rig.runtime.arms.values())
    rig.assert_nothing_unsafe_was_sent()


def test_an_arm_reading_out_of_its_range_at_start_is_not_commanded(robots, service, tmp_path):
    svc = service.model_copy(update={"safety_log_dir": str(tmp_path / "safety")})
    runtime = build_runtime(svc, robots["piper"], devices="virtual")
    try:
        runtime.virtual.devices["right"].set_joint_reading(2, -9.0)
        with pytest.raises(ImplausibleFeedback, match=r"arm 'right': joint 1 reads -9.0000 rad"):
            runtime.loop.start()
        assert runtime.arms["right"].lifecycle is ArmLifecycle.INACTIVE  # enabled, then let go at once
        assert runtime.arms["right"].counters.commands_written == 0
        assert runtime.monitor.book.faults["feedback_out_of_range:right"].category is StopCategory.ESTOP
    finally:
        runtime.close()


def test_a_bad_reading_at_start_stays_the_error_when_letting_go_of_the_arm_fails_too(robots, service, tmp_path):
    """The CAN adapter refuses the disable frame (no real bus can be made to do that here, so
    the test makes ``send`` raise for it): the error raised still names the reading, with the
    failed disable added to it, not the other way round."""
    svc = service.model_copy(update={"safety_log_dir": str(tmp_path / "safety")})
    runtime = build_runtime(svc, robots["piper"], devices="virtual")
    try:
        runtime.virtual.devices["right"].set_joint_reading(2, -9.0)
        bus = runtime.arms["right"]._bus
        send = bus.send

        def refuse_disable(msg, timeout=None):  # noqa: ANN001, ANN202
            if msg.arbitration_id == 0x471 and msg.data[1] == 0x01:
                raise can.CanOperationError("transmit buffer full")
            return send(msg, timeout)

        bus.send = refuse_disable
        with pytest.raises(ImplausibleFeedback, match=r"arm 'right': joint 1 reads -9.0000 rad") as caught:
            runtime.loop.start()
        assert any("disabling arm 'right' after it also failed" in note for note in caught.value.__notes__)
        assert runtime.arms["right"].counters.commands_written == 0  # never commanded
        assert runtime.loop.driver_errors >= 1
        bus.send = send
    finally:
        runtime.close()


@pytest.mark.parametrize(
    "inject",
    [
        lambda dev: dev.set_arm_status(ArmStatusCode.COLLISION),
        lambda dev: dev.set_driver_status(3, DriverFlag.MOTOR_OVER_TEMP | DriverFlag.ENABLED, motor_temp_c=92.0),
    ],
    ids=["arm_error_frame", "driver_over_temperature"],
)
def test_an_arm_fault_report_is_an_estop_that_resets_once_cleared(make_rig, inject):
    rig = make_rig()
    _teleop(rig)
    device = rig.runtime.virtual.devices["left"]
    inject(device)
    assert rig.wait_until(lambda: _stopped_and_disabled(rig), 3.0)
    monitor = rig.runtime.monitor
    assert monitor.book.category is StopCategory.ESTOP
    fault = next(f for f in monitor.book.faults.values() if f.code.startswith("piper."))
    assert fault.event.arm == "left" and fault.active
    print(f"\n{fault.code}: {fault.event.detail}")
    rig.wait(0.2)
    assert rig.physics_speed("left", 0.1) < 1e-3
    with pytest.raises(ResetRefused):
        rig.runtime.loop.reset_faults()
    device.clear_injections()
    assert rig.wait_until(lambda: not any(f.active for f in monitor.book.faults.values()), 2.0)
    rig.runtime.loop.reset_faults()
    assert monitor.book.category is StopCategory.NONE
    rig.assert_nothing_unsafe_was_sent()
