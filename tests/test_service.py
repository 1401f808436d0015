"""The robot service over real zenoh: an operator session and the service's session on
127.0.0.1, the PIPER on its virtual CAN devices. Teleop over zenoh moves the simulated arm;
recording yields an intent with keyframes and a readable HDF5 file; commands answer JSON with
clear errors; malformed payloads are counted and survived; SIGTERM shuts ``adaptor serve`` down
cleanly."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import h5py
import numpy as np
import pinocchio as pin
import pytest
import yaml
import zenoh

from controller.intent_store import IntentStore
from controller.ros_msgs import JoyInput, decode_joint_state, encode_joy, encode_pose_stamped
from controller.service import RobotService
from drivers import Pose
from policies.transport import peer_config

REPO = Path(__file__).resolve().parents[1]


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def served(robots, service, tmp_path):
    """A running PIPER service and an operator zenoh session connected to it."""
    port = _port()
    svc = service.model_copy(update={
        "zenoh": service.zenoh.model_copy(update={"listen": [f"tcp/127.0.0.1:{port}"], "status_period_s": 0.2}),
        "storage": service.storage.model_copy(update={"data_dir": str(tmp_path / "data")}),
        "safety_log_dir": str(tmp_path / "safety"),
    })  # fmt: skip
    loaded = robots["piper"]
    # the shared 2-core host stalls now and then: the fault-suite bounds (see tests/faults), and
    # test_service_demo's feedback-loss bound (a stall starves the virtual CAN devices' threads:
    # 53 % of the feedback missing over 0.5 s once e-stopped an assisted task here)
    safety = loaded.config.safety.model_copy(update={"feedback_timeout_s": 0.1, "max_missed_deadlines": 60,
                                                     "max_feedback_loss": 0.9})  # fmt: skip
    loaded = type(loaded)(loaded.path, loaded.config.model_copy(update={"safety": safety}), loaded.description,
                          loaded.arm_specs, loaded.buses)  # fmt: skip
    # Opened before the service's loop runs: zenoh.open holds the interpreter for ~0.2 s, which
    # a running 200 Hz loop in this same process would see as stale feedback.
    op_port = _port()
    operator = zenoh.open(peer_config(listen=[f"tcp/127.0.0.1:{op_port}"]))
    svc = svc.model_copy(update={"zenoh": svc.zenoh.model_copy(update={"connect": [f"tcp/127.0.0.1:{op_port}"]})})
    node = RobotService(svc, loaded, devices="virtual")
    node.start()
    time.sleep(0.3)  # the sessions meet
    yield node, operator
    operator.close()
    node.stop()


def test_the_loop_and_the_threads_feeding_it_run_real_time(served, fifo_granted):
    """service.yaml's loop.realtime (SCHED_FIFO 50): the loop's thread gets it, and the threads
    that carry the arms' feedback to it get 49 (the drivers' receive threads, and the
    simulation that plays the arms: the virtual devices and the physics); no other thread of
    the process does (zenoh's, the task worker, the publishers); status says what it got.
    Without the grant they all run normally and status says why (the refused case in detail:
    tests/test_realtime.py)."""
    node, _ = served
    loop = next(t for t in threading.enumerate() if t.name == f"adaptor-loop-{node.name}")
    assert loop.native_id is not None
    deadline = time.monotonic() + 5.0
    while node.loop.ticks == 0 and time.monotonic() < deadline:  # the thread sets itself, then ticks
        time.sleep(0.01)
    reported = node.status()["loop"]["realtime"]
    feeding = sorted((t.name, t.native_id) for t in threading.enumerate()
                     if t.name.startswith(("piper-rx-", "virtual-piper-", "mujoco-physics")))  # fmt: skip
    # each driver's receive thread, each virtual PIPER's rx and tx, the physics
    assert [n for n, _ in feeding] == ["mujoco-physics", "piper-rx-left", "piper-rx-right", "virtual-piper-rx",
                                       "virtual-piper-rx", "virtual-piper-tx", "virtual-piper-tx"], feeding  # fmt: skip
    tids = {tid for _, tid in feeding if tid is not None}
    if fifo_granted:
        assert os.sched_getscheduler(loop.native_id) == os.SCHED_FIFO
        assert os.sched_getparam(loop.native_id).sched_priority == 50
        assert reported == {"policy": "fifo", "priority": 50, "process_priority": 0, "cpus": [], "memory_locked": False,
                            "drivers_priority": 49, "simulation_priority": 49, "problems": []}  # fmt: skip
        assert {tid: (os.sched_getscheduler(tid), os.sched_getparam(tid).sched_priority) for tid in tids} \
            == {tid: (os.SCHED_FIFO, 49) for tid in tids}  # one below the loop: its tick preempts them
        loops = {t.native_id for t in threading.enumerate() if t.name.startswith("adaptor-loop-")}
        others = [int(tid) for tid in os.listdir("/proc/self/task") if int(tid) not in loops | tids]
        assert len(others) > 5  # zenoh's runtime, the task worker, the publishers, this one
        assert [tid for tid in others if os.sched_getscheduler(tid) != os.SCHED_OTHER] == []
        assert node.loop.clock.late_sleep_s == pytest.approx(0.1 * node.loop.period_s)  # an overrun yields
    else:
        assert os.sched_getscheduler(loop.native_id) == os.SCHED_OTHER
        assert node.loop.clock.late_sleep_s == 0.0
        assert reported["policy"] == "other" and "LimitRTPRIO=50" in reported["problems"][0]
        assert reported["drivers_priority"] == reported["simulation_priority"] == 0
        assert all(os.sched_getscheduler(tid) == os.SCHED_OTHER for tid in tids)
    assert node.loop.ticks > 0 and node.loop_error is None


def test_a_start_that_fails_lets_go_of_what_it_started(robots, service, tmp_path):
    """The right arm reads out of its range at start-up: the error names it, and the left arm
    (already enabled), the zenoh session and the devices are let go before it is raised."""
    from drivers import ArmLifecycle
    from safety import ImplausibleFeedback

    svc = service.model_copy(update={
        "zenoh": service.zenoh.model_copy(update={"listen": [f"tcp/127.0.0.1:{_port()}"]}),
        "storage": service.storage.model_copy(update={"data_dir": str(tmp_path / "data")}),
        "safety_log_dir": str(tmp_path / "safety"),
    })  # fmt: skip
    node = RobotService(svc, robots["piper"], devices="virtual")
    node.runtime.virtual.devices["right"].set_joint_reading(2, -9.0)
    with pytest.raises(ImplausibleFeedback, match="arm 'right': joint 1 reads -9.0000 rad"):
        node.start()
    assert node._session is None  # zenoh closed
    assert all(arm.lifecycle is not ArmLifecycle.ACTIVE for arm in node.runtime.arms.values())
    assert not node.runtime.virtual.devices["left"].motors_enabled[0]  # the left arm's motors are off

def _ask(session: zenoh.Session, request: object, raw: bytes | None = None) -> dict:
    payload = raw if raw is not None else json.dumps(request).encode()
    for reply in session.get("adaptor/piper/command", payload=payload, timeout=5.0):
        assert reply.ok is not None, reply.err.payload.to_bytes()
        return json.loads(reply.ok.payload.to_bytes())
    raise AssertionError("no reply")


def _tcp(node: RobotService, arm: str) -> np.ndarray:
    """The simulated arm's TCP, by the test's own Pinocchio data (the channel's belongs to the loop thread)."""
    q = node.runtime.virtual.devices[arm].backend.read(0.0).position_rad
    p = node.robot.description.pinocchio_arm(arm)
    data = p.model.createData()
    pin.forwardKinematics(p.model, data, np.asarray(q, dtype=float))
    return pin.updateFramePlacement(p.model, data, p.tcp_frame_id).translation.copy()


def _stream(session: zenoh.Session, arm: str, seconds: float, rise_m: float, deadman: bool = True,
            clock_offset_s: float = 0.0) -> None:
    """Operator: deadman held, the hand rising ``rise_m`` over ``seconds`` at 60 Hz; its stamps
    come from a clock ``clock_offset_s`` off the robot's."""
    pose_pub = session.declare_publisher(f"adaptor/piper/teleop/{arm}/pose")
    joy_pub = session.declare_publisher(f"adaptor/piper/teleop/{arm}/joy")
    start = np.array([0.3, 0.2, 1.0])  # the hand's own frame: the clutch maps it onto the TCP
    t0 = time.monotonic()
    while (t := time.monotonic() - t0) < seconds:
        p = start + [0.0, 0.0, rise_m * min(t / seconds, 1.0)]
        joy_pub.put(encode_joy(JoyInput(time.time(), (0.0,), (1 if deadman else 0, 0))))
        pose_pub.put(encode_pose_stamped(Pose(p, np.array([1.0, 0.0, 0.0, 0.0]), time.time() + clock_offset_s)))
        time.sleep(1 / 60)
    pose_pub.undeclare()
    joy_pub.undeclare()


def test_teleop_over_zenoh_moves_the_simulated_arm_and_joint_states_are_published(served):
    node, op = served
    states, statuses = [], []
    sub_j = op.declare_subscriber("adaptor/piper/joint_states", lambda s: states.append(s.payload.to_bytes()))
    sub_s = op.declare_subscriber("adaptor/piper/status", lambda s: statuses.append(json.loads(s.payload.to_bytes())))
    before, right = _tcp(node, "left"), _tcp(node, "right")
    _stream(op, "left", 1.5, 0.05)
    time.sleep(0.4)
    after = _tcp(node, "left")
    assert after[2] - before[2] > 0.035  # the simulated arm went up with the hand
    assert np.linalg.norm(_tcp(node, "right") - right) < 1e-3  # the other arm was not engaged
    assert node.counters.poses > 60 and node.counters.rejected_poses == 0
    assert any(s["mode"] == "teleop" for s in statuses) and statuses[-1]["robot"] == "piper"
    assert statuses[-1]["loop"]["window_rate_hz"] > 0 and statuses[-1]["loop"]["ticks"] > 200
    js = decode_joint_state(states[-1])
    assert len(js.names) == 12 and js.names[0] == "left/joint1" and np.all(np.isfinite(js.position_rad))
    sub_j.undeclare()
    sub_s.undeclare()


def test_poses_are_timed_by_the_operators_stamps_on_any_clock(served):
    node, op = served
    before = _tcp(node, "left")
    _stream(op, "left", 1.0, 0.03, clock_offset_s=-5000.0)  # an operator PC whose clock is far off
    time.sleep(0.4)
    assert _tcp(node, "left")[2] - before[2] > 0.02  # followed all the same
    # A pose stamped before the last one is out of order, whatever order it arrived in: the
    # filter rejects it instead of taking it as the newest hand.
    flt = node.runtime.channels["left"].filter
    rejected = flt.counters.rejected_out_of_order
    pub = op.declare_publisher("adaptor/piper/teleop/left/pose")
    now = time.time()
    for stamp in (now, now - 0.05):
        pub.put(encode_pose_stamped(Pose(np.array([0.3, 0.2, 1.03]), np.array([1.0, 0.0, 0.0, 0.0]), stamp)))
        time.sleep(0.02)
    time.sleep(0.1)
    assert flt.counters.rejected_out_of_order == rejected + 1
    pub.undeclare()


def test_recording_yields_an_intent_with_keyframes_and_a_readable_episode(served):
    node, op = served
    assert _ask(op, {"cmd": "record", "action": "start", "instruction": "lift the left hand"})["ok"]
    _stream(op, "left", 1.2, 0.04)
    reply = _ask(op, {"cmd": "record", "action": "stop"})
    assert reply["ok"], reply
    intent = reply["intent"]
    assert intent["samples"] > 150 and 2 <= intent["keyframes"] < intent["samples"]
    stored = IntentStore(node.data_dir / "intents.sqlite").get(intent["id"])
    assert stored.instruction == "lift the left hand" and stored.keyframe_indices[0] == 0
    with h5py.File(intent["episode"]) as f:
        assert f["/observations/qpos"].shape == (stored.n_samples, 14) == f["/action"].shape
        assert f["/observations/qvel"].shape == (stored.n_samples, 14)
    assert not list(Path(intent["episode"]).parent.glob("*.tmp*"))


def test_commands_answer_with_clear_errors_and_malformed_payloads_are_counted(served, caplog):
    node, op = served
    caplog.set_level("WARNING", logger="controller.service")
    assert _ask(op, {"cmd": "status"})["status"]["mode"] == "idle"
    bad = {
        "unknown command 'fly'": {"cmd": "fly"},
        "'pressed' must be bool": {"cmd": "clutch", "arm": "left", "pressed": "yes"},
        "unknown arm 'middle'": {"cmd": "clutch", "arm": "middle", "pressed": True},
        "nothing to reset": {"cmd": "reset"},
        "already enabled": {"cmd": "enable"},
        "not recording": {"cmd": "record", "action": "stop"},
        "a command is a JSON object": [1, 2],
    }
    for expected, request in bad.items():
        reply = _ask(op, request)
        assert not reply["ok"] and expected in reply["error"], reply
    assert "not JSON" in _ask(op, None, raw=b"\xff{")["error"]
    pub = op.declare_publisher("adaptor/piper/teleop/left/pose")
    for junk in (b"", b"\x00\x01", b"garbage" * 10):
        pub.put(junk)
    time.sleep(0.3)
    assert node.counters.rejected_poses == 3 and node.counters.rejected_commands == len(bad) + 1
    assert node.status()["counters"]["rejected_poses"] == 3
    # logged by the status thread (the tick that rejects a pose does no I/O)
    assert any("pose payload(s) so far" in r.getMessage() for r in caplog.records)
    assert node.loop_error is None and node.mode.value == "idle"  # survived all of it
    pub.undeclare()


def test_estop_then_reset_and_disable_then_enable(served):
    node, op = served
    assert _ask(op, {"cmd": "estop", "reason": "test"})["ok"]
    time.sleep(1.0)  # controlled stop, then disable
    assert node.mode.value == "estop" and not node.active_arms
    refused = _ask(op, {"cmd": "mode", "mode": "teleop"})
    assert not refused["ok"] and "not allowed in estop" in refused["error"]
    assert _ask(op, {"cmd": "reset"})["ok"]
    assert node.mode.value == "idle" and node.active_arms == ["left", "right"]
    assert _ask(op, {"cmd": "disable"})["ok"]
    assert node.mode.value == "disabled" and not node.active_arms
    assert _ask(op, {"cmd": "enable"})["ok"]
    assert node.mode.value == "idle" and node.active_arms == ["left", "right"]


def test_adaptor_serve_stops_cleanly_on_sigterm_and_tells_systemd(tmp_path):
    port = _port()
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(tmp_path / "notify"))
    notify.settimeout(30.0)
    env = {**os.environ, "NOTIFY_SOCKET": str(tmp_path / "notify")}
    # -X faulthandler: if it does not exit, SIGABRT makes it print every thread's stack
    proc = subprocess.Popen([sys.executable, "-X", "faulthandler", "-m", "controller.cli", "serve", "--listen",
                             f"tcp/127.0.0.1:{port}", "--data-dir", str(tmp_path / "data")], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)  # fmt: skip
    try:
        messages = []
        while not any("READY=1" in m for m in messages):
            messages.append(notify.recv(4096).decode())
        proc.send_signal(signal.SIGTERM)
        try:
            out, _ = proc.communicate(timeout=45)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGABRT)
            out, _ = proc.communicate(timeout=15)
            raise AssertionError(f"adaptor serve did not exit 45 s after SIGTERM; its threads:\n{out}") from None
    finally:
        if proc.poll() is None:
            proc.kill()
        notify.close()
    assert proc.returncode == 0, out
    assert "stopped (arms at rest and disabled" in out


def test_a_second_service_with_the_same_name_is_refused_before_it_drives_anything(served, tmp_path):
    node, _ = served
    twin = {"robot_config": str(REPO / "config" / "robots" / "piper.yaml"), "devices": "direct",
            "zenoh": {"listen": [f"tcp/127.0.0.1:{_port()}"], "connect": list(node.config.zenoh.listen)},
            "storage": {"data_dir": str(tmp_path / "twin")}, "assist": {"queue": "off"},
            "safety_log_dir": str(tmp_path / "twin-safety")}  # fmt: skip
    path = tmp_path / "twin.yaml"
    path.write_text(yaml.safe_dump(twin))
    # its own process: opening zenoh and building arms would hold this process's interpreter
    out = subprocess.run([sys.executable, "-m", "controller.cli", "serve", "--config", str(path), "--seconds", "5"],
                         cwd=REPO, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert out.returncode != 0
    assert f"{path}: name:" in out.stderr and "already runs as 'piper'" in out.stderr, out.stderr + out.stdout
    assert "adaptor serve: piper" not in out.stdout  # it never started serving
    assert node.status()["mode"] == "idle" and node.loop_error is None  # the first one is unaffected


def _hold_task(node: RobotService) -> dict:
    """An inline intent that keeps both arms where they stand for 2 s (14-D: joints, gripper)."""
    row = []
    for arm in node.arms:
        state = node.loop.states[arm]
        spec = node.robot.arm_specs[arm].gripper
        closed, open_ = spec.normalised_range_m
        row += [*state.position_rad.tolist(), (state.gripper_position_m - closed) / (open_ - closed)]
    return {"trajectory": [row] * 100, "times_s": [0.02 * i for i in range(100)]}


def test_a_task_succeeds_only_once_its_success_check_has_held(served):
    """A simulated task's success check must pass ``assist.success_hold_s`` without a break: a
    check that flickers (a contact made and lost, a hand-over half done) never finishes a task,
    and one that passes before the task has run is no success at all."""
    node, _ = served
    worker = node.worker
    worker.config = worker.config.model_copy(update={"max_task_s": 2.0, "success_hold_s": 0.5})
    queue = worker.queue

    def run(check) -> object:  # noqa: ANN001
        worker.success_check = check
        task = queue.add(node.name, "hold still", intent=_hold_task(node))
        end = time.monotonic() + 10.0
        while (current := queue.get(task.id)).state.value not in ("succeeded", "failed") and time.monotonic() < end:
            time.sleep(0.05)
        return current

    asked = []

    def flickering() -> bool:  # not at the task's start; then passes 0.2 s of every 0.4 s
        asked.append(1)
        return len(asked) > 1 and int(time.monotonic() / 0.2) % 2 == 0

    flicker = run(flickering)
    assert flicker.state.value == "failed", flicker.result
    assert flicker.result["reason"] == "no success within max_task_s = 2 s"
    calls = []
    steady = run(lambda: bool(calls.append(1)) or len(calls) > 1)  # passes from its second call on
    assert steady.state.value == "succeeded", steady.result
    assert steady.result["reason"] == "the task's success check passed for 0.5 s"
    assert steady.result["seconds"] >= 0.5  # it did wait out the hold
    # A scene that already passes when the task starts (scenes are not reset between tasks) is
    # not a success of the policy: the task fails at once and says why; the arms never move.
    before = {arm: node.loop.states[arm].position_rad.copy() for arm in node.arms}
    done = run(lambda: True)
    assert done.state.value == "failed" and done.result["chunks"] == 0
    assert done.result["reason"].startswith("the task's success check passed before the policy moved")
    assert all(np.allclose(node.loop.states[a].position_rad, before[a], atol=1e-3) for a in node.arms)


def test_assist_ensemble_m_blends_overlapping_chunks_into_the_commands(served):
    """``assist.ensemble_m`` reaches the task's executor: a policy whose chunks disagree (each
    call's chunk sits 0.03 rad to the other side of where the arm started) drives the arm back
    and forth when the newest chunk alone is executed, and much less when overlapping chunks
    are averaged, as ACT's temporal ensembling does for a sampled policy's jitter."""
    node, _ = served
    worker = node.worker
    arm = node.arms[0]

    def span_rad(ensemble_m: float | None) -> float:
        worker.config = worker.config.model_copy(update={"max_task_s": 2.5, "ensemble_m": ensemble_m})
        base: list[np.ndarray] = []

        def alternating(state: np.ndarray, intent: np.ndarray, times_s: np.ndarray) -> np.ndarray:
            base.append(state.copy())
            row = base[0].copy()
            row[0] += 0.03 if len(base) % 2 else -0.03
            return np.tile(row, (50, 1))

        worker.policy.policy = alternating
        task = worker.queue.add(node.name, "dither", intent=_hold_task(node))
        seen, end = [], time.monotonic() + 10.0
        while worker.queue.get(task.id).state.value not in ("succeeded", "failed") and time.monotonic() < end:
            command = node.loop.commands.get(arm)
            if len(base) >= 3 and command is not None:  # past the first chunks' approach
                seen.append(float(command.position_rad[0]))
            time.sleep(0.005)
        assert len(base) >= 6, f"only {len(base)} chunks were planned"
        return max(seen) - min(seen)

    newest_only = span_rad(None)
    ensembled = span_rad(0.01)
    assert newest_only > 0.04, newest_only  # each re-plan swings it toward the other side
    assert ensembled < 0.5 * newest_only, (ensembled, newest_only)
