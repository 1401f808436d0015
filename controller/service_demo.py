"""The main demo through the service: ``adaptor serve`` in its own process, an operator over zenoh.

This is the whole shared-autonomy flow on the embedded default, the way it runs on a robot PC
(``adaptor demo``; the end-to-end test asserts on the same report):

1. start the arms: with ``devices: virtual`` (the default) ``adaptor sim`` in a process of its
   own, the virtual CAN devices (MuJoCo PIPERs) on 127.0.0.1, as a robot PC's arms are hardware
   outside its service; then ``adaptor serve --devices external`` with a loopback zenoh
   endpoint and a fresh data folder, and wait for it to say it is serving. Run in the
   service's process, the devices' ~6,000 frames/s of Python threads kept that process's
   interpreter busy nearly all the time (80-90 % of a core) while the second core stood idle:
   their threads then went 50 ms without a turn now and then, and the service rightly
   e-stopped on stale feedback;
2. **teleop + record**: the operator starts a recording, holds the deadman and traces a square
   with the left hand-controller (a :class:`sim.operator.SimulatedOperator` stream of
   PoseStamped + Joy at 72 Hz), releases the deadman and stops the recording: the service
   stores an intent (keyframes) and writes its HDF5 episode;
3. **queue**: the operator queues a task for this robot with that intent (the local SQLite
   queue the service shares);
4. **assist**: the service claims it, runs it in ASSIST with its policy (``assist.policy``; the
   default is the intent-replay baseline) through the chunk executor and the safety monitor;
   the operator watches ``joint_states`` and confirms success over the command queryable once
   the arm has repeated the motion (the hardware path: no simulator judges it);
5. SIGTERM; the service stops cleanly.

What is measured comes from the service's own publications (``joint_states``, ``status``) and
files (the intent store, the task queue), read the way an operator's tools would read them.
The run is OK only if the arm went round the square while teleoperated and again in ASSIST
(:attr:`ServiceDemoReport.problems` says what was missing): a task "repeated" by an arm that
never moved is no success.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pinocchio as pin
import zenoh

from drivers import Pose
from policies.transport import peer_config
from sim.devices import free_base_port
from sim.expert_path import square_path
from sim.operator import OperatorProficiency, SimulatedOperator

from .config import LoadedRobot, load_service_config
from .intent_store import IntentStore, RecordedIntent
from .ros_msgs import JoyInput, decode_joint_state, encode_joy, encode_pose_stamped
from .task_queue import TaskQueue

__all__ = ["ServiceDemoReport", "format_service_report", "run_service_demo"]

_ARM = "left"
_HAND_START_M = np.array([0.3, 0.2, 1.0])  # the hand-controller's own frame; the clutch maps it onto the TCP


@dataclass
class ServiceDemoReport:
    """What the flow did, step by step (lengths in [m], times in [s])."""

    robot: str
    side_m: float
    poses_sent: int = 0
    poses_counted: int = 0
    poses_rejected: int = 0
    square_deviation_p95_m: float = float("nan")
    square_deviation_max_m: float = float("nan")
    square_extent_m: float = 0.0
    """The smaller of the TCP path's two extents in the square's plane while teleoperated (an
    arm that stayed put: 0; one that went round the square: about ``side_m``)."""
    devices: str = "virtual CAN devices"
    """Where the arms were: the devices' own process (``adaptor sim``), or the service's."""
    recordings: int = 0
    """Demonstrations recorded: 2 when a stop interrupted the first and the operator redid it."""
    intent: dict = field(default_factory=dict)
    task_id: int = -1
    claim_after_s: float = float("nan")
    task_state: str = ""
    task_result: dict = field(default_factory=dict)
    replay_deviation_p95_m: float = float("nan")
    replay_deviation_max_m: float = float("nan")
    replay_extent_m: float = 0.0
    """Largest extent of the TCP's path during the assisted task (an arm that stayed put: 0)."""
    end_error_rad: float = float("nan")
    """Largest joint difference of the arm from the intent's last sample when the task ended."""
    loop: dict = field(default_factory=dict)
    safety: dict = field(default_factory=dict)
    mode_trace: list[str] = field(default_factory=list)
    resets: list[str] = field(default_factory=list)
    """Protective stops the operator read and reset (before starting, or to queue a task again)."""
    exit_code: int | None = None
    log_tail: str = ""

    @property
    def problems(self) -> list[str]:
        """Why the run is not OK (empty when it is): the flow's steps, and the arm's motion
        behind them, since a task can be "confirmed" by an arm that never left its start."""
        out = []
        if self.square_extent_m < 0.8 * self.side_m:
            out.append(f"the arm did not go round the square while teleoperated (TCP path {self.square_extent_m * 100:.1f} "
                       f"cm across, the square {self.side_m * 100:.0f} cm)")  # fmt: skip
        if self.intent.get("keyframes", 0) < 2:
            out.append(f"the intent has {self.intent.get('keyframes', 0)} keyframes (at least 2 expected)")
        if self.task_state != "succeeded":
            out.append(f"the task ended {self.task_state or 'unknown'}")
        elif self.replay_extent_m < 0.8 * self.side_m:
            out.append(f"the arm did not repeat the square in ASSIST (TCP path {self.replay_extent_m * 100:.1f} cm across)")
        if self.exit_code != 0:
            out.append(f"adaptor serve exited with {self.exit_code}")
        return out

    @property
    def ok(self) -> bool:
        return not self.problems


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_devices(service_path: Path, work: Path, n_arms: int, timeout_s: float) -> tuple[subprocess.Popen, int]:
    """``adaptor sim`` for the service file's robot in its own process, its log in ``work``;
    returns once it says it is ready (its base port with it)."""
    base = free_base_port(n_arms)
    cmd = [sys.executable, "-m", "controller.cli", "sim", "--config", str(service_path), "--base-port", str(base),
           "--link-dir", str(work)]  # fmt: skip
    log_path = work / "sim.log"
    with open(log_path, "w") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env={**os.environ, "PYTHONUNBUFFERED": "1"},
                                cwd=Path(__file__).resolve().parents[1])  # fmt: skip
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        text = log_path.read_text(errors="replace")
        if "adaptor sim: ready" in text:
            return proc, base
        if proc.poll() is not None:
            break
        time.sleep(0.1)
    _terminate(proc, 5.0)
    raise RuntimeError(f"adaptor sim did not start within {timeout_s:g} s; its log ends:\n"
                       + "".join(log_path.read_text(errors="replace").splitlines(keepends=True)[-15:]))  # fmt: skip


def _terminate(proc: subprocess.Popen, timeout_s: float) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ab = b - a
    t = np.clip(((points - a) @ ab) / max(float(ab @ ab), 1e-12), 0.0, 1.0)
    return np.linalg.norm(points - (a + t[:, None] * ab), axis=1)


def _polyline_distance(points: np.ndarray, line: np.ndarray) -> np.ndarray:
    """Distance of each point to the polyline ``line`` (M, 3)."""
    if len(line) == 1:
        return np.linalg.norm(points - line[0], axis=1)
    return np.min([_segment_distance(points, line[i], line[i + 1]) for i in range(len(line) - 1)], axis=0)


class _Operator:
    """The operator's zenoh session: commands, pose/joy publishers, joint_states and status."""

    def __init__(self, robot: LoadedRobot, name: str, endpoint: str) -> None:
        self.robot = robot
        self.name = name
        self.session = zenoh.open(peer_config(connect=[endpoint]))
        self.states: list[tuple[float, np.ndarray]] = []  # (receive time, the arm's joints)
        self.statuses: list[dict] = []
        names = robot.arm_specs[_ARM].joint_names
        self._index: list[int] | None = None
        self._names = [f"{_ARM}/{n}" if "/" not in n else n for n in names]

        def on_joints(sample: zenoh.Sample) -> None:
            js = decode_joint_state(sample.payload.to_bytes())
            if self._index is None:
                index = {n: i for i, n in enumerate(js.names)}
                self._index = [index[n] for n in self._names]
            self.states.append((time.monotonic(), np.array(js.position_rad[self._index])))

        self._subs = [
            self.session.declare_subscriber(f"adaptor/{self.name}/joint_states", on_joints),
            self.session.declare_subscriber(f"adaptor/{self.name}/status",
                                            lambda s: self.statuses.append(json.loads(s.payload.to_bytes()))),
        ]  # fmt: skip
        self.pose_pub = self.session.declare_publisher(f"adaptor/{self.name}/teleop/{_ARM}/pose")
        self.joy_pub = self.session.declare_publisher(f"adaptor/{self.name}/teleop/{_ARM}/joy")
        p = robot.description.pinocchio_arm(_ARM)
        self._fk = (p, p.model.createData())

    def ask(self, request: dict, timeout_s: float = 5.0) -> dict:
        for reply in self.session.get(f"adaptor/{self.name}/command", payload=json.dumps(request).encode(),
                                      timeout=timeout_s):  # fmt: skip
            if reply.ok is None:
                raise RuntimeError(f"command {request}: {reply.err.payload.to_bytes().decode(errors='replace')}")
            return json.loads(reply.ok.payload.to_bytes())
        raise RuntimeError(f"command {request}: no reply from adaptor serve within {timeout_s:g} s")

    def wait_for_service(self, timeout_s: float) -> dict:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            try:
                return self.ask({"cmd": "status"}, timeout_s=1.0)["status"]
            except RuntimeError:
                time.sleep(0.2)
        raise RuntimeError(f"adaptor serve did not answer on adaptor/{self.name}/command within {timeout_s:g} s")

    def tcp(self, q: np.ndarray) -> np.ndarray:
        p, data = self._fk
        pin.forwardKinematics(p.model, data, np.asarray(q, dtype=float))
        return pin.updateFramePlacement(p.model, data, p.tcp_frame_id).translation.copy()

    def send(self, pose: Pose, gripper: float, deadman: bool) -> None:
        self.joy_pub.put(encode_joy(JoyInput(time.time(), (1.0 - gripper,), (1 if deadman else 0, 0))))
        self.pose_pub.put(encode_pose_stamped(pose))

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()
        self.pose_pub.undeclare()
        self.joy_pub.undeclare()
        self.session.close()


def run_service_demo(
    service_path: Path, robot: LoadedRobot, *, side_m: float = 0.08, square_s: float = 6.0, seed: int = 0,
    work_dir: Path | None = None, startup_timeout_s: float = 90.0,
) -> ServiceDemoReport:  # fmt: skip
    """Run the flow of the module docstring against ``adaptor serve --config service_path``."""
    work = Path(work_dir) if work_dir is not None else Path(tempfile.mkdtemp(prefix="adaptor-demo-"))
    work.mkdir(parents=True, exist_ok=True)
    data = work / "data"
    port = _port()
    endpoint = f"tcp/127.0.0.1:{port}"
    service = load_service_config(service_path)[0]
    name = service.name or robot.config.robot
    report = ServiceDemoReport(name, side_m)
    log_path = work / "serve.log"
    cmd = [sys.executable, "-m", "controller.cli", "serve", "--config", str(service_path), "--listen", endpoint,
           "--data-dir", str(data)]  # fmt: skip
    sim: subprocess.Popen | None = None
    if service.devices == "virtual" and service.virtual.task is None:  # a task scene's check reads the physics
        sim, base = _start_devices(service_path, work, len(robot.arm_specs), startup_timeout_s)
        cmd += ["--devices", "external", "--base-port", str(base), "--link-dir", str(work)]
        report.devices = "virtual CAN devices in their own process (adaptor sim)"
    else:
        report.devices = f"{service.devices} devices"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    with open(log_path, "w") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env,
                                cwd=Path(__file__).resolve().parents[1])  # fmt: skip
    op: _Operator | None = None
    try:
        op = _Operator(robot, name, endpoint)
        status = op.wait_for_service(startup_timeout_s)
        if proc.poll() is not None:
            raise RuntimeError(f"adaptor serve exited with {proc.returncode}")
        report.mode_trace.append(status["mode"])
        _clear_protective_stop(op, report)
        for attempt in range(2):  # a demonstration a stop cut short is redone, once
            report.recordings += 1
            if not _teleop_and_record(op, report, side_m, square_s, seed + attempt, keep_if_stopped=attempt == 1):
                break
            time.sleep(1.0)  # the arm comes to rest in the stop
            _clear_protective_stop(op, report)
        _queue_and_assist(op, report, data)
        final = op.ask({"cmd": "status"})["status"]
        report.loop, report.safety = final["loop"], final["safety"]
        report.poses_counted, report.poses_rejected = final["counters"]["poses"], final["counters"]["rejected_poses"]
    finally:
        if op is not None:
            op.close()
        _terminate(proc, 30.0)
        if sim is not None:  # after the service: it brought the arms to rest on them
            _terminate(sim, 15.0)
        report.exit_code = proc.returncode
        report.log_tail = "".join(log_path.read_text(errors="replace").splitlines(keepends=True)[-15:])
    return report


def _clear_protective_stop(op: _Operator, report: ServiceDemoReport) -> None:
    """What the operator does on seeing a resettable stop (on this shared machine, usually a
    burst of missed deadlines or a stalled virtual device): read the fault, reset, and after an
    e-stop (which disabled the arms at rest) enable them again; then carry on."""
    status = op.ask({"cmd": "status"})["status"]
    if status["mode"] in ("protective_stop", "estop") and status["safety"]["resettable"]:
        report.resets.append("; ".join(status["safety"]["faults"]) or status["mode"])
        op.ask({"cmd": "reset"})
        if status["mode"] == "estop":
            op.ask({"cmd": "enable"}, timeout_s=15.0)
        # Until a status published after the reset arrives (every 0.5 s), the newest one still
        # shows the stop, and the demonstration that follows would take it for a new one.
        end = time.monotonic() + 2.0
        while _stopped(op) and time.monotonic() < end:
            time.sleep(0.02)
        _trace(op, report)


def _trace(op: _Operator, report: ServiceDemoReport) -> None:
    """Note the service's mode when its newest status shows a change."""
    mode = op.statuses[-1].get("mode") if op.statuses else None
    if mode and mode != report.mode_trace[-1]:
        report.mode_trace.append(mode)


_STOPPED = ("protective_stop", "estop")


def _stopped(op: _Operator) -> bool:
    """The service's newest status shows a stop."""
    return bool(op.statuses) and op.statuses[-1].get("mode") in _STOPPED


def _teleop_and_record(op: _Operator, report: ServiceDemoReport, side_m: float, square_s: float, seed: int,
                       *, keep_if_stopped: bool = True) -> bool:  # fmt: skip
    """Record while tracing a square with the deadman held; the TCP's deviation from it.

    Returns whether a stop interrupted the demonstration. Its recording is then cancelled
    rather than stored (a demonstration the arm did not follow is no intent), unless
    ``keep_if_stopped``."""
    path = square_path(_HAND_START_M + np.array([side_m / 2, 0.0, side_m / 2]), np.array([1.0, 0.0, 0.0, 0.0]),
                       side_m=side_m, plane="xz", duration_s=square_s, hold_s=0.3)  # fmt: skip
    start = {"cmd": "record", "action": "start", "instruction": f"trace a {side_m * 100:.0f} cm square"}
    reply = op.ask(start)
    if not reply.get("ok") and reply.get("mode") in _STOPPED:
        # A stop latched after the last reset (on this shared host, a stall of the devices or
        # the loop a moment before): reset it, as an operator would, and start again.
        _clear_protective_stop(op, report)
        reply = op.ask(start)
    if not reply.get("ok"):
        raise RuntimeError(f"record start refused: {reply}")
    start_s = time.monotonic() + 0.5  # the hand's clock starts with the recording, after any reset
    hand = SimulatedOperator(path, OperatorProficiency.expert(), seed=seed, start_s=start_s)
    quat = np.array([1.0, 0.0, 0.0, 0.0])
    while time.monotonic() < start_s:  # deadman pressed at the square's first corner: the clutch captures the offset
        op.send(Pose(_HAND_START_M, quat, time.time()), 1.0, True)
        report.poses_sent += 1
        time.sleep(1 / 72)
    tcp0: np.ndarray | None = None
    interrupted = False
    end_s = start_s + hand.duration_s + 0.3  # the expert's stream runs past the path's time (pauses, corrections)
    while (now := time.monotonic()) < end_s:
        for sample in hand.due(now):
            op.send(Pose(sample.pose.position_m, sample.pose.quat_wxyz, time.time()), sample.gripper, True)
            report.poses_sent += 1
        if tcp0 is None and op.states:
            tcp0 = op.tcp(op.states[-1][1])
        _trace(op, report)
        interrupted = interrupted or _stopped(op)
        time.sleep(0.004)
    t_square = (start_s, end_s)
    for _ in range(10):  # deadman released: the arm holds, the clutch lets go
        op.send(Pose(_HAND_START_M, quat, time.time()), 1.0, False)
        report.poses_sent += 1
        time.sleep(1 / 72)
    time.sleep(0.3)
    interrupted = interrupted or _stopped(op)
    if interrupted and not keep_if_stopped:
        reply = op.ask({"cmd": "record", "action": "cancel"})
        if not reply.get("ok"):
            raise RuntimeError(f"record cancel refused: {reply}")
        return True
    reply = op.ask({"cmd": "record", "action": "stop"})
    if not reply.get("ok"):
        raise RuntimeError(f"record stop refused: {reply}")
    report.intent = reply["intent"]
    if tcp0 is None:
        raise RuntimeError("no joint_states arrived from adaptor serve during teleop")
    corners = np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0, 0]], dtype=float) * side_m
    square = tcp0 + np.stack([corners[:, 0], np.zeros(5), corners[:, 1]], axis=1)  # x forward, z up
    tcps = np.array([op.tcp(q) for t, q in op.states if t_square[0] <= t <= t_square[1]])
    dev = _polyline_distance(tcps, square)
    report.square_deviation_p95_m = float(np.percentile(dev, 95))
    report.square_deviation_max_m = float(dev.max())
    extent = tcps.max(axis=0) - tcps.min(axis=0)
    report.square_extent_m = float(min(extent[0], extent[2]))  # x forward, z up: the square's plane
    return interrupted


def _queue_and_assist(op: _Operator, report: ServiceDemoReport, data: Path) -> None:
    """Queue a task with the recorded intent; watch it run; confirm when the motion is repeated.

    If a protective stop ends the task (on a loaded machine, a burst of missed deadlines), the
    operator does what one would: reads the fault, resets, and queues the task again, once."""
    intent = IntentStore(data / "intents.sqlite").get(int(report.intent["id"]))
    queue = TaskQueue(data / "tasks.sqlite")
    try:
        for attempt in range(2):
            _run_task(op, report, queue, intent)
            stopped = op.ask({"cmd": "status"})["status"]["mode"] in ("protective_stop", "estop")
            if report.task_state == "succeeded" or attempt == 1 or not stopped:
                return
            if report.task_state == "queued":  # never claimed: the robot was stopped
                queue.cancel(report.task_id)
            time.sleep(1.0)  # the arm comes to rest in the stop
            _clear_protective_stop(op, report)
    finally:
        queue.close()


def _run_task(op: _Operator, report: ServiceDemoReport, queue: TaskQueue, intent: RecordedIntent) -> None:
    n = len(op.robot.arm_specs[_ARM].joint_names)  # the left arm's joints come first in the intent's columns
    q_end = np.asarray(intent.joint_traj[-1][:n])
    recorded_tcp = np.array([op.tcp(q[:n]) for q in intent.joint_traj[::5]])
    duration_s = float(intent.times_s[-1] - intent.times_s[0])
    task = queue.add(report.robot, f"repeat: {intent.instruction}", intent=int(report.intent["id"]))
    report.task_id = task.id
    t_add = time.monotonic()
    t_claim: float | None = None
    deadline = t_add + duration_s + 30.0
    confirmed = False
    while time.monotonic() < deadline:
        current = queue.get(task.id)
        if current.state.value in ("succeeded", "failed", "cancelled"):
            break
        status = op.statuses[-1] if op.statuses else {}
        if t_claim is None and op.ask({"cmd": "status"})["status"]["mode"] in ("protective_stop", "estop"):
            break  # a stopped robot claims nothing (asked, not the last publication: it may predate a reset)
        if status.get("task") and t_claim is None:
            t_claim = time.monotonic()
            report.claim_after_s = t_claim - t_add
        _trace(op, report)
        if (t_claim is not None and not confirmed and time.monotonic() - t_claim > duration_s
                and np.abs(op.states[-1][1] - q_end).max() < 0.02):  # fmt: skip
            time.sleep(0.3)  # let it settle, then the operator's verdict
            op.ask({"cmd": "task", "action": "confirm", "success": True})
            confirmed = True
        time.sleep(0.05)
    report.end_error_rad = float(np.abs(op.states[-1][1] - q_end).max())
    current = queue.get(task.id)
    report.task_state, report.task_result = current.state.value, dict(current.result or {})
    if t_claim is not None:
        done_s = t_claim + float(report.task_result.get("seconds", duration_s))
        tcps = np.array([op.tcp(q) for t, q in op.states if t_claim + 0.6 <= t <= done_s])
        if len(tcps):
            dev = _polyline_distance(tcps, recorded_tcp)
            report.replay_deviation_p95_m = float(np.percentile(dev, 95))
            report.replay_deviation_max_m = float(dev.max())
            report.replay_extent_m = float(np.max(tcps.max(axis=0) - tcps.min(axis=0)))
    time.sleep(0.6)  # the last status after the task
    _trace(op, report)


def format_service_report(r: ServiceDemoReport) -> str:
    """The summary table ``adaptor demo`` prints."""
    mm = 1e3
    loop, safety = r.loop or {}, r.safety or {}
    res = r.task_result
    rows = [
        ("serve", f"adaptor serve: {r.robot}, {r.devices}, zenoh on 127.0.0.1; modes {' -> '.join(r.mode_trace)}"),
        ("teleop", f"left hand traced a {r.side_m * 100:.0f} cm square"
                   + (" (twice: a stop cut the first short)" if r.recordings > 1 else "")
                   + f": the TCP's path {r.square_extent_m * 100:.1f} cm across, off the square p95 "
                   f"{r.square_deviation_p95_m * mm:.1f} mm, max {r.square_deviation_max_m * mm:.1f} mm; "
                   f"{r.poses_sent} poses sent, {r.poses_counted} received, {r.poses_rejected} rejected"),
        ("record", f"intent #{r.intent.get('id')}: {r.intent.get('samples')} samples -> "
                   f"{r.intent.get('keyframes')} keyframes; episode {Path(str(r.intent.get('episode', '?'))).name}"),
        ("queue", f"task #{r.task_id} queued; claimed after {r.claim_after_s:.2f} s"),
        ("assist", f"{res.get('chunks', 0)} chunks in {res.get('seconds', float('nan')):.1f} s; TCP off the "
                   f"demonstrated path p95 {r.replay_deviation_p95_m * mm:.1f} mm, max {r.replay_deviation_max_m * mm:.1f} mm "
                   f"over a {r.replay_extent_m * 100:.1f} cm path; "
                   f"ended {r.end_error_rad * 1e3:.1f} mrad from its last pose"),
        ("task", f"{r.task_state or 'unknown'} ({res.get('reason', 'no result')})"),
        ("loop", f"{loop.get('rate_hz', float('nan')):.1f} Hz, period p99 {loop.get('period_p99_ms', float('nan')):.2f} ms, "
                 f"compute p99 {loop.get('compute_p99_ms', float('nan')):.2f} ms, "
                 f"missed deadlines {loop.get('missed_deadlines', '?')}"),
        ("safety", f"{safety.get('category', '?')}" + (f": {safety.get('faults')}" if safety.get("faults") else "")
                   + (f"; reset by the operator: {'; '.join(r.resets)}" if r.resets else "")),
        ("shutdown", f"SIGTERM -> exit {r.exit_code}"),
    ]  # fmt: skip
    width = max(len(k) for k, _ in rows)
    lines = ["adaptor demo: teleop, record, queue and assisted execution through adaptor serve over zenoh"]
    lines += [f"  {k:<{width}}  {v}" for k, v in rows]
    lines.append("  result: " + ("OK" if r.ok else "FAILED: " + "; ".join(r.problems)))
    return "\n".join(lines)
