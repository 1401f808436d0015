"""The virtual PIPER's motion when its own thread is scheduled badly: the test plays the
scheduler, calling ``VirtualPiper.receive`` and ``VirtualPiper.tick`` at chosen times between
steps of the real MuJoCo physics, and watches the simulated joint.

On a loaded host the motion thread wakes late and then runs a few ticks within a millisecond to
catch up. A target frame landing between two such ticks once made the servo's velocity
feed-forward a spurious full-speed value, held until the next late tick: the arm ran past the
targets it had been sent (up to 0.03 rad past the PIPER's J1 limit in the fault suite's
full-speed approach; 0.13 rad in this test's schedule).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import can
import numpy as np
import pytest

from controller.config import LoadedRobot, load_robot_config
from drivers.piper import protocol as proto
from sim.mujoco_arm import MujocoArm
from sim.mujoco_sim import PHYSICS_DT_S, MujocoSim
from sim.virtual_piper import VirtualPiper

CONFIG = Path(__file__).resolve().parents[1] / "config" / "robots" / "piper.yaml"
FRAME_PERIOD_S = 0.005  # the driver streams a target set at 200 Hz
SPEED_RAD_S, BRAKE_RAD_S2, CRUISE_S = 3.0, 5.0, 0.1  # the PIPER's joint speed and acceleration limits


@pytest.fixture(scope="module")
def robot() -> LoadedRobot:
    return load_robot_config(CONFIG)


def _approach(home: np.ndarray) -> tuple[Callable[[float], np.ndarray], np.ndarray]:
    """J1 at full speed, then braking at the acceleration limit to a stop: (target(t), end)."""
    brake_s = SPEED_RAD_S / BRAKE_RAD_S2
    end = home.copy()
    end[0] += SPEED_RAD_S * CRUISE_S + 0.5 * SPEED_RAD_S * brake_s

    def target(t: float) -> np.ndarray:
        q = home.copy()
        t = max(t, 0.0)
        if t < CRUISE_S:
            q[0] += SPEED_RAD_S * t
        else:
            tb = min(t - CRUISE_S, brake_s)
            q[0] += SPEED_RAD_S * (CRUISE_S + tb) - 0.5 * BRAKE_RAD_S2 * tb * tb
        return q

    return target, end


def _overshoot(robot: LoadedRobot, tick_times_s: list[float], channel: str) -> float:
    """Play the approach into a virtual PIPER whose motion ticks at ``tick_times_s``; return how
    far the simulated J1 went past the last target [rad] (negative: it never reached it)."""
    home = np.asarray(robot.config.home_rad, dtype=float)
    sim = MujocoSim(robot.description, home)
    backend = MujocoArm(robot.arm_specs["left"], sim, robot.description.arms["left"])
    backend.connect()
    bus = can.Bus(interface="virtual", channel=channel)
    device = VirtualPiper(backend, bus)
    try:

        def send(frame: proto.Frame, t_s: float) -> None:
            device.receive(can.Message(arbitration_id=frame.arbitration_id, data=frame.data, is_extended_id=False), t_s)

        send(proto.encode_mode(speed_percent=100), 0.0)
        send(proto.encode_motor_enable(), 0.0)
        target, end = _approach(home)
        start_s = 0.02
        events = [(start_s + FRAME_PERIOD_S * k + 0.00025, "frame") for k in range(200)]
        events += [(t, "tick") for t in tick_times_s]
        worst = -np.inf
        for t_s, kind in sorted(events):
            while sim.time_s + PHYSICS_DT_S <= t_s:
                sim.step_to(sim.time_s + PHYSICS_DT_S)
                worst = max(worst, float(backend.read(0.0).position_rad[0] - end[0]))
            if kind == "frame":
                for frame in proto.encode_joint_targets(target(t_s - start_s)):
                    send(frame, t_s)
            else:
                device.tick(t_s)
        assert device.stats.commands_applied >= 3 * 200  # it did execute the stream
        return worst
    finally:
        bus.shutdown()


def test_a_late_bursty_motion_thread_does_not_run_the_arm_past_its_targets(robot):
    regular = [FRAME_PERIOD_S * k for k in range(240)]
    # Woken 18.8 ms late every 20 ms, then three ticks 0.6 ms apart; a frame lands between the first two.
    bursty = sorted(0.02 * j + offset for j in range(60) for offset in (0.0, 0.0006, 0.0012))
    on_time = _overshoot(robot, regular, "virtual-piper-regular")
    late = _overshoot(robot, bursty, "virtual-piper-bursty")
    assert -0.002 < on_time < 0.005  # it arrives; past the stop by the servo's lag at most (3 mrad measured)
    assert -0.002 < late < 0.01  # 6 mrad measured; the spurious feed-forward gave 130 mrad
