"""The robot service (``adaptor serve``): the control loop with its drivers and safety monitor,
the zenoh interface of DESIGN §6, the modes of §7 and intent recording.

Key space (``<robot>`` is the robot file's ``robot`` name):

=====================================  ===========================================================
``adaptor/<robot>/teleop/<arm>/pose``  subscribed: ``geometry_msgs/msg/PoseStamped`` (CDR), the hand
``adaptor/<robot>/teleop/<arm>/joy``   subscribed: ``sensor_msgs/msg/Joy`` (CDR): trigger = gripper,
                                       deadman = clutch, record button toggles recording
``adaptor/<robot>/joint_states``       published: ``sensor_msgs/msg/JointState`` (CDR), every n-th tick
``adaptor/<robot>/status``             published: JSON, on every mode change and at least every 0.5 s
``adaptor/<robot>/command``            queryable: JSON ``{"cmd": ..., ...}`` -> ``{"ok": ..., ...}``
=====================================  ===========================================================

Commands: ``enable``, ``disable``, ``estop`` (``reason``), ``reset``, ``mode`` (``mode``: idle |
teleop, ``arms``), ``clutch`` (``arm``, ``pressed``), ``record`` (``action``: start | stop |
cancel, ``instruction``), ``status``. An unknown command, a wrong type or a command the current
mode does not allow is answered ``{"ok": false, "error": "..."}`` and counted; so is a malformed
pose or joy payload (counted, logged once per hundred, never raised into zenoh).

Threads: poses wait in zenoh's own queue and the loop drains them at each tick
(:mod:`controller.teleop_intake`: no callback has to wait for the interpreter on the way in);
joy and commands are delivered in zenoh's threads; everything that touches the arms' command state
goes through the loop's own tick (:meth:`ControlLoop._call`), and the service's mode is guarded
by one lock. The clutch is the loop's: a deadman press engages the arm, whose channel takes the
hand-to-TCP offset at the next fresh pose; motion scaling is applied to the hand stream about
the hand pose at that press, so the clutch sees an already-scaled hand.
"""

from __future__ import annotations

import enum
import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from drivers import AdaptorError, ArmLifecycle, ConfigError, JointCommand, JointState, Pose
from safety import EngagementRefused, ResetRefused, StopCategory

from policies import keyframes
from policies.intent_replay import IntentReplay
from policies.policy import Policy
from policies.server import RemotePolicy

from . import realtime
from .chunk_executor import layout_for
from .config import LoadedRobot, ServiceConfig
from .fleet import RemoteTaskQueue
from .intent_store import IntentStore
from .loop import LATE_SLEEP_FRACTION, ControlLoop, MonotonicClock
from .recorder import IntentRecorder, RecordingTap
from .robot import RobotRuntime, build_runtime
from .ros_msgs import (
    JoyInput,
    MessageError,
    decode_joy,
    decode_pose_stamped,
    encode_joint_state,
    encode_joy,
    encode_pose_stamped,
    map_joy,
)
from .systemd import LoopHealthWatchdog, Notifier, watchdog_interval_s
from .task_queue import TaskQueue, TaskQueueAPI
from .task_worker import AdaptorChunkPolicy, TaskWorker
from .teleop import OperatorInput, TeleopState
from .teleop_intake import OperatorClock, PolledInbox
from .zenoh_session import open_session

__all__ = ["CommandError", "Mode", "RobotService", "ServiceCounters"]

_log = logging.getLogger(__name__)


class Mode(enum.Enum):
    """DESIGN §7's modes, as ``status`` reports them."""

    DISABLED = "disabled"
    IDLE = "idle"
    TELEOP = "teleop"
    RECORD = "record"
    ASSIST = "assist"
    PROTECTIVE_STOP = "protective_stop"
    ESTOP = "estop"


class CommandError(AdaptorError, ValueError):
    """A command that is unknown, malformed or not allowed now (the reply's ``error``)."""


@dataclass
class ServiceCounters:
    """What came in over zenoh, and what was refused."""

    poses: int = 0
    joys: int = 0
    commands: int = 0
    rejected_poses: int = 0
    rejected_joys: int = 0
    rejected_commands: int = 0
    last_rejection: str = ""


@dataclass
class _Hand:
    """One arm's operator-side state: the latest trigger and the scaling anchor."""

    gripper: float | None = None
    deadman: bool = False
    record_button: bool = False
    anchor_m: np.ndarray | None = None  # hand position at the clutch press


class RobotService:
    """One robot PC's service.

    Args:
        service: the validated service file.
        robot: the validated robot file.
        service_path: where the service file lives (relative paths resolve against it).
        devices: overrides ``service.devices``.
        notifier: systemd notifications (default: from ``$NOTIFY_SOCKET``; a no-op without it).
    """

    def __init__(
        self, service: ServiceConfig, robot: LoadedRobot, *, service_path: str | Path | None = None,
        devices: str | None = None, notifier: Notifier | None = None,
    ) -> None:  # fmt: skip
        self.config = service
        self.robot = robot
        self.name = service.name or robot.config.robot
        self.base_dir = Path(service_path).parent if service_path is not None else Path.cwd()
        self._service_file = str(service_path) if service_path is not None else "service.yaml"
        # Before any arm is touched: a required real-time grant the OS refuses is a start error.
        realtime.check(service.loop.realtime, self._service_file)
        # The other threads' priority is inherited: set before the drivers' and zenoh's start.
        self._process_rt_problems = realtime.apply_process(service.loop.realtime)
        self.realtime = realtime.RealtimeReport()
        self._drivers_priority = 0  # the drivers' receive threads' (realtime.feedback_threads, at start)
        """What the loop's thread was granted (:func:`controller.realtime.apply`, at its start)."""
        self.prefix = f"adaptor/{self.name}"
        keyframes.warm_up()  # compiled now, not when the first recording is saved beside the running loop
        self.runtime: RobotRuntime = build_runtime(service, robot, devices=devices)  # type: ignore[arg-type]
        self.loop: ControlLoop = self.runtime.loop
        self.arms = list(robot.arm_specs)
        self.counters = ServiceCounters()
        self.notifier = notifier or Notifier.from_environment()
        data_dir = Path(service.storage.data_dir).expanduser()
        self.data_dir = data_dir if data_dir.is_absolute() else self.base_dir / data_dir
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.intents = IntentStore(self.data_dir / "intents.sqlite")
        self.recorder = IntentRecorder(self.name, robot.arm_specs, robot.config.dt_s, self.intents,
                                       self.data_dir / "episodes", service.recording,
                                       simulated=self.runtime.devices != "hardware")  # fmt: skip
        self._tap = RecordingTap(self.recorder, self.runtime.channels)
        interval = watchdog_interval_s()
        self.watchdog = LoopHealthWatchdog(self.notifier, interval) if interval else None
        self._lock = threading.RLock()
        self._disabled = False
        self._hands = {arm: _Hand() for arm in self.arms}
        self._operator_clocks = {arm: OperatorClock() for arm in self.arms}
        self._poses_logged = 0  # rejected poses at the last log line
        self._mode = Mode.IDLE
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._session: zenoh.Session | None = None
        self._declared: list[Any] = []
        self._joint_pub: Any = None
        self._status_pub: Any = None
        self._tick = 0
        self._joint_slot: tuple[float, np.ndarray, np.ndarray] | None = None
        self._joint_ready = threading.Event()
        self._joint_names = [j for spec in robot.arm_specs.values() for j in spec.joint_names]
        self.loop_error: BaseException | None = None
        self.last_intent: dict[str, Any] | None = None
        self.worker: TaskWorker | None = None
        virtual = self.runtime.virtual
        self.success_check: Callable[[], bool] | None = (
            virtual.task_succeeded if virtual is not None and virtual.task is not None else None
        )
        """Judges assisted tasks: the simulated task's own check (``virtual.task``); None: the
        operator confirms, as on hardware."""

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        """Start the loop (arms enabled, holding), open zenoh and declare the interface; then
        tell systemd READY. When a step fails (a taken name, an arm that does not answer or
        reads out of its range) everything started so far is let go, arms disabled and closed,
        before the error is raised.
        """
        try:
            self._start()
        except BaseException:
            try:
                self.stop(settle_s=0.0)
            except Exception:  # noqa: BLE001 - the start error is the one to report
                _log.exception("adaptor serve: cleaning up after a failed start failed too")
            raise

    def _start(self) -> None:
        # zenoh first: opening a session holds the interpreter for a few hundred ms, which a
        # running loop would count as missed deadlines (a protective stop).
        self._session = open_session(self.config.zenoh, self.base_dir)
        s = self._session
        self._claim_name(s)
        size = self.config.teleop.inbox_size
        for arm in self.arms:
            # Poses wait in zenoh's own queue (filled without the interpreter) until the loop
            # drains it at its next tick: no hand-off to a Python callback on the way in.
            sub = s.declare_subscriber(f"{self.prefix}/teleop/{arm}/pose", zenoh.handlers.RingChannel(size))
            self._declared.append(sub)
            self.runtime.channels[arm].inbox = PolledInbox(size, lambda a=arm, sub=sub: self._poll_poses(a, sub))
            self._declared.append(s.declare_subscriber(f"{self.prefix}/teleop/{arm}/joy",
                                                       lambda sample, a=arm: self._on_joy(a, sample)))  # fmt: skip
        self._declared.append(s.declare_queryable(f"{self.prefix}/command", self._on_command))
        self._joint_pub = s.declare_publisher(f"{self.prefix}/joint_states")
        self._status_pub = s.declare_publisher(f"{self.prefix}/status")
        self.worker = self._task_worker()  # loads the policy (torch): also before the loop runs
        # The first CDR encode builds rosbags' typestore (~0.1 s holding the interpreter): here,
        # not in the loop's first joint_states publish.
        zero = np.zeros(len(self._joint_names))
        encode_joint_state(time.time(), self._joint_names, zero, zero)
        decode_pose_stamped(encode_pose_stamped(Pose(np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), 0.0)))
        decode_joy(encode_joy(JoyInput(0.0, (0.0,), (0,))))
        self.loop.on_tick = self._on_tick
        with realtime.feedback_threads(self.config.loop.realtime) as self._drivers_priority:
            self.loop.start()  # connects the drivers: their receive threads carry the feedback
        loop_thread = threading.Thread(target=self._run_loop, name=f"adaptor-loop-{self.name}", daemon=True)
        loop_thread.start()
        self._threads.append(loop_thread)
        for target, name in ((self._status_loop, "adaptor-status"), (self._joint_states_loop, "adaptor-joint-states")):
            thread = threading.Thread(target=target, name=name, daemon=True)
            thread.start()
            self._threads.append(thread)
        if self.watchdog is not None:
            self.watchdog.start()
        if self.worker is not None:
            self.worker.start()
        self.notifier.ready()
        self.notifier.status(f"{self.name}: {self.mode.value}")
        _log.info("adaptor serve: %s on %s (%s), zenoh %s", self.name, ", ".join(self.arms), self.runtime.devices,
                  self.config.zenoh.listen or self.config.zenoh.connect)  # fmt: skip

    def _claim_name(self, session: zenoh.Session) -> None:
        """Refuse to start when another service already holds this robot's name on the zenoh
        network (its liveliness token ``adaptor/<name>/alive``): two services with one name
        would share the command key, and a query (an e-stop) would reach only one of them.

        Raises:
            ConfigError: the name is taken (the session is closed).
        """
        key = f"{self.prefix}/alive"
        taken = [r for r in session.liveliness().get(key, timeout=1.0) if r.ok is not None]
        if taken:
            session.close()
            self._session = None
            raise ConfigError(self._service_file, "name",
                              f"a name no other service on this zenoh network uses; another adaptor serve already "
                              f"runs as {self.name!r} ({key} is alive): give each robot its own `name`")  # fmt: skip
        self._declared.append(session.liveliness().declare_token(key))

    def _task_worker(self) -> TaskWorker | None:
        """The assisted-execution worker, when the service has a queue and a policy."""
        cfg = self.config.assist
        if cfg.queue == "off" or (cfg.policy is None and cfg.remote_policy is None):
            return None
        queue: TaskQueueAPI
        if cfg.queue == "local":
            queue = TaskQueue(self.data_dir / "tasks.sqlite")
        else:
            queue = RemoteTaskQueue(self._session, timeout_s=2.0)
        fn: Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
        if cfg.remote_policy is not None:
            remote = RemotePolicy(self._session, cfg.remote_policy, timeout_s=2.0)
            fn = lambda state, intent, times: remote({"state": state, "intent": intent, "intent_times_s": times})  # noqa: E731
        elif cfg.policy == "replay":
            layout = layout_for(self.arms, self.robot.arm_specs[self.arms[0]].n_joints)  # the worker's layout
            grippers = tuple(s.gripper for s in layout.values() if s.gripper is not None)
            fn = IntentReplay(horizon=max(50, cfg.replan_steps), execute_steps=cfg.replan_steps, gripper_dims=grippers)
        else:
            path = Path(cfg.policy).expanduser()
            fn = Policy.from_run(path if path.is_absolute() else self.base_dir / path)
            if fn.horizon < cfg.replan_steps:
                raise ConfigError(self._service_file, "assist.replan_steps",
                                  f"at most the policy's horizon {fn.horizon} ({path}), got {cfg.replan_steps}: "
                                  "a chunk has only H actions to execute")  # fmt: skip
        ranges = {a: spec.gripper.normalised_range_m for a, spec in self.robot.arm_specs.items()}
        policy = AdaptorChunkPolicy(fn, self.arms, ranges)
        return TaskWorker(self, queue, policy, cfg, success_check=self.success_check)

    def _run_loop(self) -> None:
        try:
            report = realtime.apply(self.config.loop.realtime, self._process_rt_problems)  # this thread only
            report.simulation_priority = self.runtime.simulation_priority
            report.drivers_priority = self._drivers_priority
            if report.policy == "fifo" and isinstance(self.loop.clock, MonotonicClock):
                self.loop.clock.late_sleep_s = LATE_SLEEP_FRACTION * self.loop.period_s  # overran: yield
            self.realtime = report
            self.loop.run(stop=self._stop)
        except BaseException as err:  # noqa: BLE001 - reported in status and by stop()
            self.loop_error = err
            _log.exception("control loop stopped by an error")

    def stop(self, settle_s: float = 0.5) -> None:
        """Clean shutdown (SIGTERM): save a running recording, let go of the arms and bring
        them to rest, stop the loop, disable and close the arms, close zenoh."""
        self.notifier.stopping()
        if self.worker is not None:
            self.worker.stop()
        with self._lock:
            if self.recorder.recording:
                try:
                    self._record_stop()
                except AdaptorError as err:
                    _log.error("the recording could not be saved at shutdown: %s", err)
        try:
            self.loop.disengage()
            for arm in self.arms:
                self.loop.set_source(arm, None)
        except (RuntimeError, TimeoutError) as err:
            _log.warning("shutdown: the loop did not take the disengage: %s", err)
        end = time.monotonic() + settle_s
        while time.monotonic() < end and not self.loop.arms_at_rest() and self.loop_error is None:
            time.sleep(0.01)
        self._stop.set()
        for t in self._threads:
            t.join(timeout=5.0)
        if self.watchdog is not None:
            self.watchdog.stop()
        for d in self._declared:
            d.undeclare()
        self._declared.clear()
        for pub in (self._joint_pub, self._status_pub):
            if pub is not None:
                pub.undeclare()
        if self._session is not None:
            self._session.close()
            self._session = None
        self.loop.shutdown(settle_ticks=0)
        self.runtime.close()
        self.intents.close()
        self.notifier.close()

    # -- modes --------------------------------------------------------------------------------
    @property
    def mode(self) -> Mode:
        category = self.loop.monitor.book.category
        if category >= StopCategory.ESTOP:
            return Mode.ESTOP
        if category >= StopCategory.PROTECTIVE_STOP:
            return Mode.PROTECTIVE_STOP
        if self._disabled:
            return Mode.DISABLED
        if self.loop.sources:
            return Mode.ASSIST
        engaged = any(ch.state is not TeleopState.IDLE for ch in self.runtime.channels.values())
        if self.recorder.recording:
            return Mode.RECORD
        return Mode.TELEOP if engaged else Mode.IDLE

    def status(self) -> dict[str, Any]:
        """What ``adaptor/<robot>/status`` carries."""
        st = self.loop.statistics()
        safety = self.loop.monitor.status()
        return {
            "robot": self.name, "mode": self.mode.value, "time_s": time.time(),
            "arms": {name: {"lifecycle": arm.lifecycle.value,
                            "teleop": self.runtime.channels[name].state.value,
                            "deadman": self._hands[name].deadman}
                     for name, arm in self.runtime.arms.items()},
            "safety": {"category": safety.category.name.lower(), "faults": safety.describe(),
                       "resettable": safety.resettable},
            "loop": {"rate_hz": st.rate_hz, "window_rate_hz": st.window_rate_hz, "period_p99_ms": st.period_p99_s * 1e3, "compute_p99_ms": st.compute_p99_s * 1e3,
                     "missed_deadlines": st.missed_deadlines, "overruns": st.overruns, "ticks": st.ticks,
                     "error": None if self.loop_error is None else str(self.loop_error),
                     "realtime": self.realtime.as_dict()},
            "recording": {"active": self.recorder.recording, "samples": self.recorder.n_samples,
                          "state": self.recorder.state.value},
            "counters": dict(self.counters.__dict__),
            "task": None if self.worker is None or self.worker.current is None else
                    {"id": self.worker.current.id, "instruction": self.worker.current.instruction},
        }  # fmt: skip

    def _status_loop(self) -> None:
        period = self.config.zenoh.status_period_s
        last_mode: Mode | None = None
        next_s = 0.0
        while not self._stop.wait(0.02):
            self._log_rejected_poses()
            mode = self.mode
            now = time.monotonic()
            if mode is not last_mode or now >= next_s:
                self._publish_status()
                if mode is not last_mode:
                    self.notifier.status(f"{self.name}: {mode.value}")
                last_mode, next_s = mode, now + period

    def _publish_status(self) -> None:
        if self._status_pub is not None:
            try:
                self._status_pub.put(json.dumps(self.status()).encode())
            except Exception as err:  # noqa: BLE001 - a closed session at shutdown
                _log.debug("status not published: %s", err)

    # -- the tick -----------------------------------------------------------------------------
    def _on_tick(self, now_s: float, states: dict[str, JointState], commands: dict[str, JointCommand]) -> None:
        self._tap(now_s, states, commands)
        if self.watchdog is not None:
            self.watchdog.beat(healthy=self.loop_error is None)
        self._tick += 1
        if self._joint_pub is not None and self._tick % self.config.zenoh.joint_states_decimation == 0:
            try:
                q = np.concatenate([states[a].position_rad for a in self.arms])
                v = np.concatenate([states[a].velocity_rad_s for a in self.arms])
            except KeyError:  # a missing state at start-up
                return
            # ROS stamps are wall-clock time; the loop's clock is monotonic. The loop only
            # leaves the newest sample: encoding and the zenoh put (which can block on a new
            # route or a slow peer) happen on the publisher thread.
            self._joint_slot = (time.time(), q, v)
            self._joint_ready.set()

    def _joint_states_loop(self) -> None:
        """Publish the newest joint sample the loop left (a slow network drops samples, never ticks)."""
        while not self._stop.is_set():
            if not self._joint_ready.wait(0.1):
                continue
            self._joint_ready.clear()
            slot, self._joint_slot = self._joint_slot, None
            if slot is None or self._joint_pub is None:
                continue
            try:
                self._joint_pub.put(encode_joint_state(slot[0], self._joint_names, slot[1], slot[2]))
            except Exception as err:  # noqa: BLE001 - a MessageError, or a closed session at shutdown
                _log.debug("joint_states not published: %s", err)

    # -- operator input -----------------------------------------------------------------------
    def _reject(self, what: str, err: Exception, log: bool = True) -> None:
        """Note a rejection; ``log=False`` in the control tick (the status thread logs poses)."""
        err = str(err)  # type: ignore[assignment]  # no traceback (and no zenoh query) kept alive
        self.counters.last_rejection = f"{what}: {err}"
        n = self.counters.rejected_poses + self.counters.rejected_joys + self.counters.rejected_commands
        if log and (n == 1 or n % 100 == 0):
            _log.warning("rejected %s (%d rejections so far): %s", what, n, err)

    def _log_rejected_poses(self) -> None:
        """Log the tick's pose rejections from the status thread: the first, then every hundredth."""
        n = self.counters.rejected_poses
        if n and (self._poses_logged == 0 or n // 100 > self._poses_logged // 100):
            _log.warning("rejected %d pose payload(s) so far; the last rejection: %s", n, self.counters.last_rejection)
            self._poses_logged = n

    def _poll_poses(self, arm: str, sub: Any) -> list[OperatorInput]:
        """The poses for ``arm`` that zenoh received since the last tick (runs in the loop's tick)."""
        items: list[OperatorInput] = []
        now = None
        while True:
            try:
                sample = sub.try_recv()
            except zenoh.ZError:  # undeclared at shutdown: no more input (the arm holds)
                return items
            if sample is None:
                return items
            if now is None:
                now = self.loop.clock.now()
            item = self._pose_input(arm, sample.payload.to_bytes(), now)
            if item is not None:
                items.append(item)

    def _pose_input(self, arm: str, payload: bytes, received_s: float) -> OperatorInput | None:
        """One PoseStamped payload as the arm's input, or ``None`` (counted) when malformed."""
        try:
            stamped = decode_pose_stamped(payload)
        except MessageError as err:
            self.counters.rejected_poses += 1
            self._reject(f"pose for {arm}", err, log=False)  # no logging inside the control tick
            return None
        self.counters.poses += 1
        hand = self._hands[arm]
        p = np.asarray(stamped.pose.position_m, dtype=float)
        scale = self.config.teleop.motion_scale
        if scale != 1.0:
            if hand.anchor_m is None:
                hand.anchor_m = p.copy()
            p = hand.anchor_m + scale * (p - hand.anchor_m)
        # The loop's filter works on its own clock: the operator's stamp, mapped onto it.
        stamp_s = self._operator_clocks[arm].to_local(stamped.pose.stamp_s, received_s)
        return OperatorInput(Pose(p, np.asarray(stamped.pose.quat_wxyz, dtype=float), stamp_s), hand.gripper)

    def _on_joy(self, arm: str, sample: zenoh.Sample) -> None:
        try:
            cmd = map_joy(decode_joy(sample.payload.to_bytes()), self.config.teleop.joy)
        except MessageError as err:
            self.counters.rejected_joys += 1
            self._reject(f"joy for {arm}", err)
            return
        self.counters.joys += 1
        hand = self._hands[arm]
        hand.gripper = cmd.gripper
        try:
            if cmd.deadman_pressed != hand.deadman:
                self._clutch(arm, cmd.deadman_pressed)
            if cmd.record_pressed and not hand.record_button:  # a press toggles recording
                with self._lock:
                    if self.recorder.recording:
                        self._record_stop()
                    else:
                        self._record_start("")
        except (CommandError, EngagementRefused, AdaptorError) as err:
            self.counters.rejected_joys += 1
            self._reject(f"joy for {arm}", err)
        finally:
            hand.record_button = cmd.record_pressed

    def _clutch(self, arm: str, pressed: bool) -> None:
        hand = self._hands[arm]
        with self._lock:
            mode = self.mode
            if pressed:
                if mode not in (Mode.IDLE, Mode.TELEOP, Mode.RECORD):
                    hand.deadman = True  # held: nothing moves until it is released and pressed again
                    raise CommandError(f"clutch refused: the robot is in {mode.value}")
                hand.anchor_m = None
                self.loop.engage(arm)
            else:
                self.loop.disengage(arm)
            hand.deadman = pressed

    # -- commands -----------------------------------------------------------------------------
    def _on_command(self, query: zenoh.Query) -> None:
        self.counters.commands += 1
        try:
            payload = query.payload
            if payload is None:
                raise CommandError('empty request; send JSON like {"cmd": "status"}')
            try:
                request = json.loads(payload.to_bytes())
            except (UnicodeDecodeError, json.JSONDecodeError) as err:
                raise CommandError(f"the request is not JSON: {err}") from err
            reply = {"ok": True, **self.command(request)}
        except (CommandError, EngagementRefused, ResetRefused, AdaptorError, RuntimeError, TimeoutError) as err:
            self.counters.rejected_commands += 1
            self._reject("command", err)
            reply = {"ok": False, "error": str(err), "error_type": type(err).__name__, "mode": self.mode.value}
        # zenoh ends a query when the Query object is dropped; a log record holding the error
        # (and through its traceback this frame) would keep it open until the client times out.
        query.reply(query.key_expr, json.dumps(reply).encode())
        query.drop()

    def command(self, request: object) -> dict[str, Any]:
        """Run one command (what the queryable does with a decoded request).

        Raises:
            CommandError: unknown command, wrong argument, or not allowed in this mode.
        """
        if not isinstance(request, dict):
            raise CommandError(f"a command is a JSON object, got {type(request).__name__}")
        name = request.get("cmd")
        handlers = {"enable": self._cmd_enable, "disable": self._cmd_disable, "estop": self._cmd_estop,
                    "reset": self._cmd_reset, "mode": self._cmd_mode, "clutch": self._cmd_clutch,
                    "record": self._cmd_record, "task": self._cmd_task,
                    "status": lambda r: {"status": self.status()}}  # fmt: skip
        if not isinstance(name, str) or name not in handlers:
            raise CommandError(f"unknown command {name!r}; commands: {', '.join(sorted(handlers))}")
        with self._lock:
            out = handlers[name](request)
        return {"cmd": name, "mode": self.mode.value, **out}

    @staticmethod
    def _arg(request: dict[str, Any], key: str, kind: type | tuple[type, ...], default: object = ...) -> Any:
        if key not in request:
            if default is ...:
                raise CommandError(f"{request.get('cmd')}: missing {key!r}")
            return default
        value = request[key]
        if not isinstance(value, kind) or (kind is not bool and isinstance(value, bool)):
            names = kind.__name__ if isinstance(kind, type) else " or ".join(k.__name__ for k in kind)
            raise CommandError(f"{request.get('cmd')}: {key!r} must be {names}, got {type(value).__name__} {value!r}")
        return value

    def _cmd_enable(self, request: dict[str, Any]) -> dict[str, Any]:
        if not self._disabled:
            raise CommandError(f"enable: the arms are already enabled (mode {self.mode.value})")
        self.loop.enable_arms()
        self._disabled = False
        return {}

    def _cmd_disable(self, request: dict[str, Any]) -> dict[str, Any]:
        if self.recorder.recording:
            self._record_stop()
        self.loop.disengage()
        for arm in self.arms:
            self.loop.set_source(arm, None)
        end = time.monotonic() + 2.0
        while time.monotonic() < end and not self.loop.arms_at_rest():
            time.sleep(0.01)
        self.loop.disable_arms()
        self._disabled = True
        return {}

    def _cmd_estop(self, request: dict[str, Any]) -> dict[str, Any]:
        reason = self._arg(request, "reason", str, "emergency stop requested over zenoh")
        self.loop.estop(reason)
        for hand in self._hands.values():
            hand.deadman = False
        return {}

    def _cmd_reset(self, request: dict[str, Any]) -> dict[str, Any]:
        if self.loop.monitor.book.category < StopCategory.PROTECTIVE_STOP:
            raise CommandError(f"reset: nothing to reset (mode {self.mode.value})")
        self.loop.reset_faults()
        return {}

    def _arms_arg(self, request: dict[str, Any]) -> list[str]:
        arms = self._arg(request, "arms", list, list(self.arms))
        unknown = [a for a in arms if a not in self.arms]
        if unknown:
            raise CommandError(f"{request.get('cmd')}: unknown arm(s) {unknown}; arms: {', '.join(self.arms)}")
        return arms

    def _cmd_mode(self, request: dict[str, Any]) -> dict[str, Any]:
        target = self._arg(request, "mode", str)
        arms = self._arms_arg(request)
        mode = self.mode
        if target == "idle":
            if self.recorder.recording:
                self._record_stop()
            for arm in arms:
                self.loop.disengage(arm)
                self.loop.set_source(arm, None)
            return {}
        if target == "teleop":
            if mode not in (Mode.IDLE, Mode.TELEOP, Mode.RECORD):
                raise CommandError(f"mode teleop: not allowed in {mode.value}")
            for arm in arms:
                self._hands[arm].anchor_m = None
                self.loop.engage(arm)
            return {}
        raise CommandError(f"mode: {target!r} is not a mode to ask for; ask for idle or teleop "
                           "(assist runs queued tasks; stops come from estop and the safety monitor)")  # fmt: skip

    def _cmd_clutch(self, request: dict[str, Any]) -> dict[str, Any]:
        arm = self._arg(request, "arm", str)
        if arm not in self.arms:
            raise CommandError(f"clutch: unknown arm {arm!r}; arms: {', '.join(self.arms)}")
        self._clutch(arm, self._arg(request, "pressed", bool))
        return {}

    def _cmd_record(self, request: dict[str, Any]) -> dict[str, Any]:
        action = self._arg(request, "action", str)
        if action == "start":
            self._record_start(self._arg(request, "instruction", str, ""))
            return {}
        if action == "stop":
            if not self.recorder.recording:
                raise CommandError("record stop: not recording")
            return {"intent": self._record_stop()}
        if action == "cancel":
            return {"cancelled": self.recorder.cancel()}
        raise CommandError(f"record: action must be start, stop or cancel, got {action!r}")

    def _cmd_task(self, request: dict[str, Any]) -> dict[str, Any]:
        action = self._arg(request, "action", str)
        if action != "confirm":
            raise CommandError(f"task: action must be confirm, got {action!r}")
        if self.worker is None or self.worker.current is None:
            raise CommandError(f"task confirm: no task is running (mode {self.mode.value})")
        task_id = self.worker.current.id
        self.worker.confirm(self._arg(request, "success", bool))
        return {"task": task_id}

    def _record_start(self, instruction: str) -> None:
        mode = self.mode
        if mode not in (Mode.IDLE, Mode.TELEOP):
            raise CommandError(f"record start: not allowed in {mode.value}")
        self.recorder.start(instruction, self.loop.clock.now())

    def _record_stop(self) -> dict[str, Any]:
        intent = self.recorder.stop(self.loop.clock.now())
        self.last_intent = {"id": intent.id, "samples": intent.n_samples, "keyframes": int(len(intent.keyframe_indices)),
                            "duration_s": intent.duration_s, "episode": intent.episode_path, "eta": intent.eta,
                            "instruction": intent.instruction}  # fmt: skip
        return self.last_intent

    # -- helpers for tests and the CLI ---------------------------------------------------------
    def wait_stopped(self) -> None:
        self._stop.wait()

    @property
    def active_arms(self) -> list[str]:
        return [n for n, a in self.runtime.arms.items() if a.lifecycle is ArmLifecycle.ACTIVE]
