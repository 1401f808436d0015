"""With ``safety.singularity_joint_space: false`` (the ALOHA file) the singularity band guards
Cartesian commands only; a joint-space source crosses a singular configuration within its joint
limits (gym-aloha's Transfer Cube motion crosses the ViperX wrist singularity, wrist_angle = 0).
Watched on the simulated arm, lock-step. The default, which also halts joint-space sources, is
``tests/faults/test_command_faults.py``'s."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from controller.config import ServiceConfig, load_robot_config
from controller.robot import build_runtime
from drivers import JointCommand, JointState

ROOT = Path(__file__).resolve().parents[1]
WRIST = 4  # wrist_angle


class _Ramp:
    """A joint-space source: the right wrist from -0.3 to +0.3 rad at 0.3 rad/s, the rest held."""

    def __init__(self, q0: np.ndarray, t0: float) -> None:
        self.q0, self.t0 = q0.copy(), t0

    def command(self, now_s: float, state: JointState) -> JointCommand:
        q = self.q0.copy()
        q[WRIST] = min(-0.3 + 0.3 * (now_s - self.t0), 0.3)
        return JointCommand(now_s, q, np.zeros_like(q), None)


def _runtime():
    robot = load_robot_config(ROOT / "config" / "robots" / "aloha.yaml")
    service = ServiceConfig(robot_config=str(ROOT / "config" / "robots" / "aloha.yaml"), devices="direct")
    runtime = build_runtime(service, robot, realtime=False)
    loop = runtime.loop
    loop.start()
    return runtime, loop


def _wrist(runtime) -> float:
    return float(runtime.arms["right"].read(runtime.loop.clock.now()).position_rad[WRIST])


def test_a_joint_space_source_crosses_the_wrist_singularity_the_band_would_halt():
    runtime, loop = _runtime()
    try:
        q0 = loop.arms["right"].read(loop.clock.now()).position_rad.copy()
        q0[WRIST] = -0.3
        loop.set_source("right", _Ramp(q0, loop.clock.now()))
        loop.run(duration_s=2.6)
        assert loop.monitor.joint_space == {"right"}
        crossed = _wrist(runtime)
        loop.set_source("right", None)
        assert loop.monitor.joint_space == set()  # handed back: teleop's band applies again
    finally:
        runtime.close()
    assert crossed > 0.15  # the simulated wrist went through wrist_angle = 0 and on


def test_the_band_still_halts_the_same_motion_when_it_is_not_marked_joint_space():
    runtime, loop = _runtime()
    try:
        q0 = loop.arms["right"].read(loop.clock.now()).position_rad.copy()
        q0[WRIST] = -0.3
        loop.set_source("right", _Ramp(q0, loop.clock.now()))
        loop.monitor.set_joint_space("right", False)  # as if the commands came from an IK
        loop.run(duration_s=2.6)
        stopped = _wrist(runtime)
        kinds = {e.kind.value for e in loop.monitor.events}
    finally:
        runtime.close()
    assert -0.15 < stopped < 0.0 and "singularity" in kinds  # halted short of the singular wrist
