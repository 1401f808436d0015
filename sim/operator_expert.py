"""A scripted expert's waypoints as a simulated VR operator traces them.

Evaluation needs demonstrations that look like a person's, not like ACT's perfect open-loop
waypoints: late, with tremor, drift and overshoot. :class:`OperatorExpert` wraps a
:class:`~sim.scripted_experts.ScriptedPolicy`: at step 0 it asks the expert for its waypoints,
turns each arm's into an :class:`~sim.expert_path.ExpertPath` and hands that to a
:class:`~sim.operator.SimulatedOperator`; afterwards every step returns, per arm, the latest hand
sample the operator's stream has produced by then (zero-order hold between its 60-90 Hz samples,
as a teleop receiver sees it). The mocap frame stands in for the hand, so the operator's noise
lands on the gripper the way a hand controller's would.

It is a :class:`ScriptedPolicy`, so :func:`sim.scripted_experts.run_episode` runs it unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from drivers import ArmSpec, JointCommand, JointState
from drivers.description import RobotDescription

from .aloha_tasks import make_task
from .expert_path import ExpertPath
from .operator import OperatorProficiency, SimulatedOperator
from .scripted_experts import (DT_S, EXPERTS, ExpertObservation, ScriptedPolicy, Waypoint, _Rig, gripper_opening_m,
                               make_rig)

__all__ = ["OperatorExpert", "HandStream", "PlayedCommands", "expert_hand_streams"]


class OperatorExpert(ScriptedPolicy):
    """``expert``'s waypoints, traced by a simulated operator of the given proficiency.

    Args:
        expert: the scripted policy whose waypoints the operator follows.
        proficiency: how the operator deviates (default: :meth:`OperatorProficiency.expert`).
        seed: the operator's seed; each arm's hand gets its own stream from it.
        dt_s: the control tick, to turn waypoint steps into path time [s].
    """

    def __init__(
        self, expert: ScriptedPolicy, proficiency: OperatorProficiency | None = None, seed: int = 0,
        dt_s: float = DT_S,
    ) -> None:  # fmt: skip
        super().__init__()
        self.expert = expert
        self.proficiency = proficiency or OperatorProficiency.expert()
        self.seed = seed
        self.dt_s = dt_s
        self._streams: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}

    def generate_trajectory(self, obs: ExpertObservation) -> dict[str, list[Waypoint]]:
        return self.expert.generate_trajectory(obs)

    def act(self, obs: ExpertObservation) -> dict[str, Waypoint]:
        if obs.step == 0 or not self._streams:
            self.trajectory = self.generate_trajectory(obs)
            self._streams = {arm: self._stream(points, i) for i, (arm, points) in enumerate(self.trajectory.items())}
        now_s = obs.step * self.dt_s
        out: dict[str, Waypoint] = {}
        for arm, (stamps, pos, quat, grip) in self._streams.items():
            i = max(0, int(np.searchsorted(stamps, now_s, side="right")) - 1)  # before the first sample: the start pose
            out[arm] = Waypoint(obs.step, pos[i], quat[i], float(grip[i]))
        return out

    def _stream(self, points: list[Waypoint], index: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        path = ExpertPath(
            np.array([p.t for p in points], dtype=np.float64) * self.dt_s,
            np.array([p.xyz_m for p in points]), np.array([p.quat_wxyz for p in points]),
            np.clip(np.array([p.gripper for p in points], dtype=np.float64), 0.0, 1.0),
        )  # fmt: skip
        seed = int(np.random.SeedSequence((self.seed, index)).generate_state(1)[0])
        samples = SimulatedOperator(path, self.proficiency, seed).samples()
        return (
            np.array([s.stamp_s for s in samples]), np.array([s.pose.position_m for s in samples]),
            np.array([s.pose.quat_wxyz for s in samples]), np.array([s.gripper for s in samples]),
        )  # fmt: skip


@dataclass(frozen=True)
class HandStream:
    """One hand's samples as a teleop receiver gets them: stamps [s] from the stream's start,
    the TCP target in the world frame (position (N, 3) [m], quaternion ``wxyz`` (N, 4)) and the
    gripper opening 0 closed .. 1 open (N,)."""

    stamps_s: np.ndarray
    position_m: np.ndarray
    quat_wxyz: np.ndarray
    gripper: np.ndarray


def expert_hand_streams(
    task_name: str, description: RobotDescription, arm_specs: dict[str, ArmSpec], seed: int,
    proficiency: OperatorProficiency | None = None,
) -> dict[str, HandStream]:  # fmt: skip
    """What a simulated operator streams to tele-operate one episode of an ALOHA task, per arm.

    The operator sees the scene the virtual devices build from the same ``seed`` (gym-aloha's
    object sampler) and traces the task's scripted expert from the arms' start pose with the
    delays and noise of ``proficiency`` (:class:`OperatorExpert`, ``adaptor eval``'s operator),
    each sample mapped from the expert's mocap frame to the TCP, the frame the service's
    clutch and IK work in.

    Raises:
        KeyError: an unknown task.
    """
    task = make_task(task_name)
    sim, arms = make_rig(task, description, arm_specs)
    try:
        poses = task.reset(sim, np.random.RandomState(seed))
        rig = _Rig(sim, arms)
        start = {a: rig.tcp_to_mocap(a, *arms[a].tcp_pose(), 0.0) for a in arms}
        operator = OperatorExpert(EXPERTS[task_name](), proficiency, seed=seed)
        operator.act(ExpertObservation(0, poses, start))  # draws the operator's streams
        out: dict[str, HandStream] = {}
        for arm, (stamps, pos, quat, grip) in operator._streams.items():
            tcp_p, tcp_q = np.empty_like(pos), np.empty_like(quat)
            for i in range(len(stamps)):
                p, rot = rig.mocap_to_tcp(arm, Waypoint(0, pos[i], quat[i], float(grip[i])))
                tcp_p[i] = p
                mujoco.mju_mat2Quat(tcp_q[i], rot.reshape(9))
            out[arm] = HandStream(stamps, tcp_p, tcp_q, np.clip(grip, 0.0, 1.0))
        return out
    finally:
        for arm in arms.values():
            arm.close()


class PlayedCommands:
    """An operator's part in joint space: one arm's columns of recorded 50 Hz ALOHA-layout
    commands (normalised gripper), played from the first tick it is asked at their own rate,
    the last one held. A ``controller.loop.CommandSource`` for ``ControlLoop.set_source``: the
    hand-over to a policy without Cartesian teleop (which the ViperX wrist singularity halts).

    Args:
        actions: (T, 14) commands, e.g. a scripted episode's ``action``.
        joints: the arm's joint columns.
        gripper: the arm's gripper column.
    """

    def __init__(self, actions: np.ndarray, joints: slice, gripper: int) -> None:
        self.actions, self.joints, self.gripper = actions, joints, gripper
        self.t0_s: float | None = None

    def finished(self, now_s: float) -> bool:
        """Whether the last command's tick has passed."""
        return self.t0_s is not None and now_s - self.t0_s >= len(self.actions) * DT_S

    def command(self, now_s: float, state: JointState) -> JointCommand:
        if self.t0_s is None:
            self.t0_s = now_s
        row = self.actions[min(int((now_s - self.t0_s) / DT_S), len(self.actions) - 1)]
        q = row[self.joints]
        return JointCommand(now_s, q, np.zeros_like(q), gripper_opening_m(float(row[self.gripper])))
