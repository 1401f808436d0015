"""The virtual devices in an ALOHA task's scene (``virtual.task``), and the scene judging a task."""

from __future__ import annotations

import time
from pathlib import Path

import mujoco
import numpy as np
import pytest

from controller.chunk_executor import Observation
from controller.config import load_robot_config, load_service_config
from controller.recorder import RecordingLayout
from controller.robot import build_runtime
from controller.service import RobotService
from controller.task_worker import AdaptorChunkPolicy
from drivers import ConfigError, JointState
from safety.scales import ProximityScale
from sim.aloha_tasks import START_ARM_POSE_RAD, make_task
from sim.devices import start_virtual_robot
from sim.operator_expert import PlayedCommands, expert_hand_streams
from sim.scripted_experts import EXPERTS, gripper_opening_m, make_rig, normalise_gripper, run_episode

ROOT = Path(__file__).resolve().parents[1]
SEED = 3


@pytest.fixture(scope="module")
def aloha():
    return load_robot_config(ROOT / "config" / "robots" / "aloha.yaml")


def _success_state(robot, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Physics (qpos, qvel, ctrl) of the first tick at which the scripted expert has handed
    the cube over (reward 4), in a lock-step sim of the same scene."""
    task = make_task("transfer_cube")
    sim, arms = make_rig(task, robot.description, robot.arm_specs)
    found: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def watch(step, qpos, executed):  # noqa: ANN001, ANN202
        if not found and task.success(sim):
            found.append((sim.data.qpos.copy(), sim.data.qvel.copy(), sim.data.ctrl.copy()))
        return None

    episode = run_episode(task, EXPERTS["transfer_cube"](), sim, arms, np.random.RandomState(seed), takeover=watch)
    assert episode.success and found
    return found[0]


def test_the_virtual_devices_hold_the_tasks_scene_and_judge_it(aloha):
    qpos, qvel, ctrl = _success_state(aloha, SEED)
    robot = start_virtual_robot(aloha, task="transfer_cube", seed=SEED)
    try:
        sim, task = robot.sim, robot.task
        assert task is not None and task.name == "transfer_cube"
        # The cube where gym-aloha's sampler puts it for this seed; the arms in the task's start pose.
        drawn = task.sample_object_poses(np.random.RandomState(SEED))["box"]
        assert np.allclose(task.object_poses(sim)["box"].xyz_m, drawn.xyz_m, atol=2e-3)
        joints = ("waist", "shoulder", "elbow", "forearm_roll", "wrist_angle", "wrist_rotate")
        for arm in ("left", "right"):
            with sim.lock:
                q = [sim.data.qpos[sim.model.joint(f"vx300s_{arm}/{j}").qposadr[0]] for j in joints]
            assert np.allclose(q, START_ARM_POSE_RAD, atol=0.02)
        assert not robot.task_succeeded()  # the cube lies on the table
        with sim.lock:  # the physics of a handed-over cube: the scene says so
            sim.data.qpos[:], sim.data.qvel[:], sim.data.ctrl[:] = qpos, qvel, ctrl
            mujoco.mj_forward(sim.model, sim.data)
            assert robot.task_succeeded()
    finally:
        robot.stop()


def test_a_service_with_a_task_scene_is_judged_by_it_and_needs_the_aloha_robot(tmp_path, aloha):
    service, robot = load_service_config(ROOT / "config" / "aloha-sim.yaml")
    assert service.virtual.task == "transfer_cube" and robot.config.robot == "aloha"
    service = service.model_copy(update={"storage": service.storage.model_copy(update={"data_dir": str(tmp_path)})})
    node = RobotService(service, robot, service_path=ROOT / "config" / "aloha-sim.yaml")
    try:  # the task worker gets the scene's check (no operator confirmation needed)
        assert node.success_check == node.runtime.virtual.task_succeeded and not node.success_check()
    finally:
        node.runtime.close()
        node.intents.close()
    with pytest.raises(ValueError, match="virtual.task 'transfer_cube' needs devices: virtual"):
        build_runtime(service, robot, devices="direct")  # no scene to judge by: refused, not ignored
    bad = tmp_path / "service.yaml"
    bad.write_text(f"robot_config: {ROOT / 'config' / 'robots' / 'piper.yaml'}\nvirtual:\n  task: transfer_cube\n")
    with pytest.raises(ConfigError, match=r"service.yaml:3.*virtual.task.*ALOHA robot"):
        load_service_config(bad)


def test_the_simulated_operator_streams_both_hands_from_the_arms_start(aloha):
    streams = expert_hand_streams("transfer_cube", aloha.description, aloha.arm_specs, SEED)
    assert set(streams) == {"left", "right"}
    task = make_task("transfer_cube")
    sim, arms = make_rig(task, aloha.description, aloha.arm_specs)
    task.reset(sim, np.random.RandomState(SEED))
    for arm, stream in streams.items():
        assert np.all(np.diff(stream.stamps_s) > 0) and stream.stamps_s[-1] > 7.0  # the whole episode
        assert np.linalg.norm(stream.position_m[0] - arms[arm].tcp_pose()[0]) < 0.01  # starts at the TCP
        assert np.allclose(np.linalg.norm(stream.quat_wxyz, axis=1), 1.0)
        assert 0.0 <= stream.gripper.min() and stream.gripper.max() > 0.9  # it opens the gripper
    # The right hand goes down to the cube: its lowest point is within reach of the cube's top.
    cube = task.object_poses(sim)["box"].xyz_m
    low = streams["right"].position_m[np.argmin(streams["right"].position_m[:, 2])]
    assert np.linalg.norm(low[:2] - cube[:2]) < 0.05 and low[2] < cube[2] + 0.06


def _aloha_service(tmp_path: Path, aloha, **assist: object) -> tuple:  # noqa: ANN001
    """``config/aloha-sim.yaml`` writing into ``tmp_path`` (15 s per task, ``assist`` overrides),
    and the scripted expert's successful lock-step episode of its scene's seed."""
    path = ROOT / "config" / "aloha-sim.yaml"
    service, robot = load_service_config(path)
    task = make_task("transfer_cube")
    sim0, arms0 = make_rig(task, aloha.description, aloha.arm_specs)
    demo = run_episode(task, EXPERTS["transfer_cube"](), sim0, arms0, np.random.RandomState(service.virtual.seed))
    assert demo.success
    service = service.model_copy(update={
        "storage": service.storage.model_copy(update={"data_dir": str(tmp_path)}),
        "safety_log_dir": str(tmp_path / "safety"),
        "assist": service.assist.model_copy(update={"max_task_s": 15.0, **assist}),
    })  # fmt: skip
    return path, service, robot, demo


def test_assisted_tasks_are_judged_by_the_scene_a_replayed_demonstration_succeeds(tmp_path, aloha):
    """The whole assisted path on the Transfer Cube scene, judged by its physics: the scripted
    expert's demonstration (a lock-step episode of the same seed) queued as an inline intent and
    replayed by ``assist.policy: replay`` through the chunk executor, the limit filter, the
    proximity check (the grippers' allowed contact) and the virtual DYNAMIXEL servos. A replay of
    its first 1.5 s never reaches the cube: failed when ``max_task_s`` runs out. The whole of it
    hands the cube over: succeeded by the scene's own check, not by an operator."""
    path, service, robot, demo = _aloha_service(tmp_path, aloha, policy="replay")
    def intent(steps: int) -> dict:
        return {"trajectory": demo.action[:steps].tolist(), "times_s": (np.arange(steps) * demo.dt_s).tolist()}

    def run(node: RobotService, steps: int) -> tuple:
        """Queue a replay of the demonstration's first ``steps`` commands; its end and the cube's
        highest point on the way."""
        sim, scene, queue = node.runtime.virtual.sim, node.runtime.virtual.task, node.worker.queue
        t = queue.add(robot.config.robot, "hand the cube to the left gripper", intent=intent(steps))
        lifted = 0.0
        while (current := queue.get(t.id)).state.value not in ("succeeded", "failed", "cancelled"):
            with sim.lock:
                lifted = max(lifted, float(scene.object_poses(sim)["box"].xyz_m[2]))
            time.sleep(0.05)
        return current, lifted

    node = RobotService(service, robot, service_path=path)
    node.start()
    try:
        short, lifted = run(node, 75)  # 1.5 s: the right gripper has not reached the cube
        assert short.state.value == "failed" and short.result["reason"] == "no success within max_task_s = 15 s"
        assert lifted < 0.03  # the cube (2 cm half-size) stayed on the table
    finally:
        node.stop()
    # The whole replay, on a fresh scene. A real-time replay on a loaded 2-core host now and
    # then fumbles the hand-over (the cube slips from the closing left gripper), so it gets up
    # to three tries, each on a new service and scene; one of them must succeed.
    outcomes = []
    for _ in range(3):
        node = RobotService(service, robot, service_path=path)
        node.start()
        try:
            full, lifted = run(node, len(demo.action))
            outcomes.append((full.result["reason"], round(lifted, 3)))
            if full.state.value != "succeeded":
                continue
            assert full.result["reason"] == "the task's success check passed for 0.5 s" and full.attempts == 1
            assert lifted > 0.08  # up off the table, held by the left gripper for 0.5 s unbroken
            assert node.loop.monitor.book.category.name == "NONE"  # no stop on the way
            # Only the three allowed contacts went unchecked on the way; every other pair was watched.
            proximity = next(p.monitor for p in node.loop.monitor.scale_providers if isinstance(p, ProximityScale))
            assert len(proximity.model.allowed_pairs) == 3 and len(proximity.model.pairs) >= 70
            break
        finally:
            node.stop()
    else:
        pytest.fail(f"the full replay never succeeded: {outcomes}")


def test_the_aloha_gripper_is_normalised_the_way_the_policys_data_is(aloha):
    """The shipped policy learned from lock-step episodes, whose grippers are gym-aloha's
    normalised finger positions. The service's policy adapter and its recorder must read and
    write the gripper with that convention (``gripper.normalised_m``), not over the fingers'
    travel: a closed gripper is 0.065, not 0, in that data."""
    arms = ["left", "right"]
    ranges = {a: aloha.arm_specs[a].gripper.normalised_range_m for a in arms}
    layout = RecordingLayout.from_specs(aloha.arm_specs, arms)
    spec = aloha.arm_specs["left"].gripper
    for finger in (0.021, 0.033, 0.057):  # the fingers' travel: closed, between, open
        opening = 2.0 * finger
        states = {a: JointState(0.0, np.zeros(6), np.zeros(6), gripper_position_m=opening) for a in arms}
        seen = []
        adapter = AdaptorChunkPolicy(lambda s, i, t: seen.append(s) or np.tile(s, (3, 1)), arms, ranges)
        chunk = adapter(Observation(0.0, states, {}))
        assert seen[0][6] == pytest.approx(normalise_gripper(finger)) == pytest.approx(seen[0][13])
        assert layout.normalised_gripper(0, opening) == pytest.approx(normalise_gripper(finger))
        assert chunk[0, 6] == pytest.approx(gripper_opening_m(normalise_gripper(finger)))  # and back to metres
    assert normalise_gripper(0.021) == pytest.approx(0.0647, abs=1e-4)
    # Commanding normalised 0 asks for less than the fingers can close: the monitor clamps it.
    assert spec.clamp(gripper_opening_m(0.0)) == spec.min_m == 0.042


def test_the_shipped_policy_finishes_a_hand_over_through_the_service_and_the_arms_keep_the_cube(tmp_path, aloha):
    """The learned Transfer Cube policy in ``adaptor serve``'s real-time path (the chunk
    executor with ensembling, the safety monitor, the virtual DYNAMIXEL servos): the operator
    drives both arms for the expert's first 0.8 s in joint space and lets go; the task is queued
    with those commands as its intent, and the policy hands the cube over (the scene's check,
    held 0.5 s). After the task the arms are handed back and hold: the cube stays up in the left
    gripper and the arms stay where the policy left them (a hand-back used to send an arm toward
    teleop's stale target and its gripper to teleop's old opening)."""
    path, service, robot, demo = _aloha_service(tmp_path, aloha)
    part = demo.action[:40]
    outcomes = []
    for _ in range(2):  # bench/assist.py: 20 of 20; a second try covers a stall of a loaded host
        node = RobotService(service, robot, service_path=path)
        node.start()
        try:
            loop, queue = node.loop, node.worker.queue
            sim, scene = node.runtime.virtual.sim, node.runtime.virtual.task
            sources = {"left": PlayedCommands(part, slice(0, 6), 6), "right": PlayedCommands(part, slice(7, 13), 13)}
            for arm, source in sources.items():
                loop.set_source(arm, source, target_rad=part[0][source.joints])
            while not all(s.finished(loop.clock.now()) for s in sources.values()):
                time.sleep(0.01)
            for arm in sources:
                loop.set_source(arm, None)
            intent = {"trajectory": part.tolist(), "times_s": (np.arange(len(part)) * 0.02).tolist()}
            t = queue.add(robot.config.robot, "hand the cube to the left gripper", intent=intent)
            while (current := queue.get(t.id)).state.value not in ("succeeded", "failed", "cancelled"):
                time.sleep(0.05)
            outcomes.append(current.result["reason"])
            if current.state.value != "succeeded":
                continue
            assert current.result["reason"] == "the task's success check passed for 0.5 s"
            assert current.result["chunks"] > 10 and node.loop.monitor.book.category.name == "NONE"
            assert node.worker.current is None and not loop.sources  # handed back
            sent = {arm: loop.commands[arm].position_rad.copy() for arm in sources}
            time.sleep(1.0)
            with sim.lock:
                held = scene.success(sim)
                z = float(scene.object_poses(sim)["box"].xyz_m[2])
            assert held and z > 0.08, (held, z)  # still up in the left gripper a second later
            for arm in sources:  # and the arms stay where the policy left them
                moved = np.abs(loop.commands[arm].position_rad - sent[arm]).max()
                assert moved < 0.02, f"{arm} arm moved {moved:.3f} rad after the hand-back"
            break
        finally:
            node.stop()
    else:
        pytest.fail(f"the policy never finished the hand-over: {outcomes}")
