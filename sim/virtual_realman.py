"""A virtual Realman arm controller: a JSON/TCP server on 127.0.0.1 in front of a MuJoCo arm.

It speaks the controller's protocol (as the vendor library ``robotic-arm`` 1.1.6 and our
``RealmanArm`` use it, see ``drivers/realman``) and moves a :class:`~sim.mujoco_arm.MujocoArm`:

* answers every query the vendor library sends while connecting (software info, push
  configuration, frames, joint limits, DH table) and the ones our driver uses;
* ``movej_canfd`` pass-through, only while powered: follows each frame's joint targets, with
  velocity feed-forward estimated from the frame period; a frame that moves a joint more than
  10° from the previous frame, or faster than 180°/s (judged over ``max(interval, smoothed
  period)`` so frames that arrive in a burst are not mistaken for overspeed) is ignored and
  reported: the joint's error code gets 0x4000 "position command step warning" (step) or the
  controller error list gets 0x1009 "speed out of limit" (speed), for ``reject_report_s``;
* pushes ``realtime_arm_joint_state`` over UDP to the configured ip:port every cycle × 5 ms
  (loopback targets only: a push configured to another address is counted, not sent);
* ``set_arm_power``, ``set_arm_stop`` (quick stop: hold where it is), ``set_arm_slow_stop``,
  ``set_arm_emergency_stop``, ``clear_system_err``, the gripper (``set_gripper_position``,
  ``get_gripper_state``);
* fault injection for tests (thread-safe, on the wire): :meth:`set_error` /
  :meth:`set_joint_error` latch controller / joint error codes, reported in the push (``err``,
  ``joint_err_code``) and in the replies that carry them (``get_current_arm_state``,
  ``get_joint_err_flag``, ``get_controller_state``) until ``clear_system_err`` or
  :meth:`clear_injections`; :meth:`set_gripper_error` sets ``get_gripper_state``'s ``error``;
  :meth:`inject` drops a random fraction of the pushes, :meth:`silence_push` stops them (TCP
  keeps working); :meth:`stop` / :meth:`start` kill and restore the link;
* survives garbage, partial and overlong lines (bounded buffer) and client disconnects (counted),
  and serves clients that reconnect.

Not modelled: trajectory_mode 1/2 smoothing and low follow (both are executed as plain
pass-through), planned moves (movej/movel), force sensing, real joint currents (reported as the
simulated joint torque × 1 A/(N·m)), temperatures (constant 30 °C) and voltages (constant 24 V).
:meth:`stop` models the controller dropping off the network: sockets close, the arm holds its
target, and the state (power, push configuration) survives for :meth:`start`.
"""

from __future__ import annotations

import math
import random
import socket
import threading
import time
from collections import Counter, deque
from types import MappingProxyType

import mujoco
import numpy as np

from drivers import ArmLifecycle, JointCommand
from drivers.realman import device_codec as D
from drivers.realman import protocol as P
from drivers.realman.codes import JOINT_ERR_POSITION_STEP, SYSERR_SPEED_LIMIT, ArmCurrentStatus
from drivers.realman.feedback import RealmanPush, Rejected
from drivers.realman.replies import REPLY_KEYS, PushConfig

from .mujoco_arm import MujocoArm

__all__ = ["VirtualRealman"]

_STREAM_TIMEOUT_S = 0.03  # no frame for this long: the pass-through stream has ended


class VirtualRealman:
    """The controller of one simulated Realman arm.

    Args:
        backend: the simulated arm (connected here if it is not yet).
        host, port: where the JSON server listens (port 0 picks a free port, see :attr:`port`).
        model: product name reported by ``get_arm_software_info`` (RM75-B: 7 joints, RM65-B: 6).
        push_ip, push_port, push_period_ms: initial UDP push target and period (multiple of 5).
        powered: whether the arm starts powered (joints enabled).
        max_line_bytes: longest command line accepted; longer ones are discarded.
        reject_report_s: how long a refused frame stays reported in the push [s].
        base_xyz_m, base_quat_wxyz: the arm base in the world; poses are reported in that frame.
    """

    def __init__(
        self,
        backend: MujocoArm,
        host: str = "127.0.0.1",
        port: int = 0,
        model: str = "RM75-B",
        *,
        push_ip: str = "127.0.0.1",
        push_port: int = 8089,
        push_period_ms: int = 5,
        powered: bool = False,
        max_line_bytes: int = 16384,
        reject_report_s: float = 0.5,
        base_xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
        base_quat_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0),
    ) -> None:
        dh = D.dh_table(model)
        if dh is None or len(dh) != backend.spec.n_joints:
            raise ValueError(f"model {model!r} does not fit arm {backend.spec.name!r} ({backend.spec.n_joints} joints); use RM75-B or RM65-B")
        if push_period_ms % P.PUSH_CYCLE_UNIT_MS or push_period_ms <= 0:
            raise ValueError(f"push_period_ms must be a positive multiple of 5, got {push_period_ms}")
        self.backend, self.host, self.model = backend, host, model
        self._port = port
        self.n = backend.spec.n_joints
        self.max_line_bytes, self.reject_report_s = max_line_bytes, reject_report_s
        custom = {k: False for k in P.PUSH_CUSTOM_KEYS}
        self.push_config = PushConfig(push_period_ms // P.PUSH_CYCLE_UNIT_MS, True, push_port, push_ip, MappingProxyType(custom))
        self._base_pos = np.asarray(base_xyz_m, dtype=np.float64)
        base_mat = np.zeros(9)
        mujoco.mju_quat2Mat(base_mat, np.asarray(base_quat_wxyz, dtype=np.float64))
        self._base_rot = base_mat.reshape(3, 3)
        self._lock = threading.RLock()
        self._powered, self._estop = powered, False
        self._status = ArmCurrentStatus.IDLE
        self._ref_deg: list[float] | None = None
        self._target: np.ndarray | None = None
        self._ff = np.zeros(self.n)
        self._period = P.PeriodEstimator()
        self._last_frame_t = -math.inf
        self._errors: set[int] = set()
        self._joint_errors: dict[int, int] = {}
        self._speed_warn_until = -math.inf
        self._step_warn_until = np.full(self.n, -math.inf)
        self._grip_pos = 1000
        self._grip_error = 0
        self._rng = random.Random()
        self._drop_push_fraction = 0.0
        self._push_silenced = False
        self._grip_wait: tuple[_Client, float] | None = None
        self._n: Counter[str] = Counter()
        self._push_stamps: deque[float] = deque(maxlen=400)
        self.recent_lines: deque[bytes] = deque(maxlen=256)
        """The newest command lines received (raw, terminators removed), for tests."""
        self.last_rejection = ""
        self._stop = threading.Event()
        self._server: socket.socket | None = None
        self._udp: socket.socket | None = None
        self._clients: list[_Client] = []
        self._threads: list[threading.Thread] = []

    # -- lifecycle ----------------------------------------------------------------------------
    @property
    def port(self) -> int:
        """The TCP port (the chosen one after :meth:`start` with ``port=0``)."""
        return self._port

    @property
    def running(self) -> bool:
        return self._server is not None

    def start(self) -> None:
        """Listen, and start pushing. Idempotent; after :meth:`stop` it serves again (same port)."""
        if self._server is not None:
            return
        if self.backend.lifecycle is ArmLifecycle.UNCONFIGURED:
            self.backend.connect()
        if self._powered and self.backend.lifecycle is ArmLifecycle.INACTIVE:
            self.backend.enable()
        srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        srv.bind((self.host, self._port))
        srv.listen(4)
        srv.settimeout(0.05)
        self._port = srv.getsockname()[1]
        self._server, self._udp = srv, socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._stop.clear()
        for name, target in (("accept", self._run_accept), ("push", self._run_push)):
            t = threading.Thread(target=target, name=f"virtual-realman-{name}-{self._port}", daemon=True)
            t.start()
            self._threads.append(t)

    def stop(self) -> None:
        """Close the server and every connection and stop pushing (idempotent)."""
        self._stop.set()
        srv, self._server = self._server, None
        if srv is not None:
            srv.close()
        for c in list(self._clients):
            c.close()
        for t in list(self._threads):
            t.join(timeout=2.0)
        self._threads.clear()
        if self._udp is not None:
            self._udp.close()
            self._udp = None
        with self._lock:
            self._end_stream()

    def __enter__(self) -> VirtualRealman:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- diagnostics and test hooks -------------------------------------------------------------
    @property
    def counters(self) -> MappingProxyType:
        """Event counts: ``lines``, ``lines_rejected``, ``lines_too_long``, ``cmd:<name>``,
        ``commands_unknown``, ``frames_accepted``, ``frames_rejected_step``/``_speed``,
        ``frames_ignored`` (unpowered or e-stopped), ``clients_accepted``, ``clients_disconnected``,
        ``pushes_sent``, ``push_errors``, ``push_overruns``, ``pushes_dropped`` / ``pushes_silenced``
        (fault injection)."""
        return MappingProxyType(dict(self._n))

    @property
    def powered(self) -> bool:
        return self._powered

    @property
    def arm_status(self) -> ArmCurrentStatus:
        return self._status

    def push_rate_hz(self) -> float:
        """Achieved push rate over the newest (up to 400) pushes [Hz]."""
        s = list(self._push_stamps)
        return 0.0 if len(s) < 2 or s[-1] <= s[0] else (len(s) - 1) / (s[-1] - s[0])

    # -- fault injection ----------------------------------------------------------------------------
    def set_error(self, code: int) -> None:
        """Latch controller error ``code`` (1..0xFFFF), as the controller does on a fault: it is
        reported in the push's ``err`` list and the ``get_current_arm_state`` /
        ``get_controller_state`` replies until ``clear_system_err`` or :meth:`clear_injections`.
        The arm keeps following frames (the controller's own reaction to a code is not modelled).

        Raises:
            ValueError: ``code`` is not 1..0xFFFF.
        """
        code = _code("controller error code", code, 1)
        with self._lock:
            self._errors.add(code)

    def set_joint_error(self, joint_index: int, code: int) -> None:
        """Report ``code`` (bits: :data:`~drivers.realman.codes.JOINT_ERROR_BITS`) as joint
        ``joint_index``'s (0-based) ``joint_err_code`` in the push and ``get_joint_err_flag``,
        until ``clear_system_err`` or :meth:`clear_injections`; 0 removes it.

        Raises:
            ValueError: ``joint_index`` is not a joint, or ``code`` is not 0..0xFFFF.
        """
        if isinstance(joint_index, bool) or not isinstance(joint_index, int) or not 0 <= joint_index < self.n:
            raise ValueError(f"joint_index must be 0..{self.n - 1}, got {joint_index!r}")
        code = _code("joint error code", code, 0)
        with self._lock:
            if code:
                self._joint_errors[joint_index] = code
            else:
                self._joint_errors.pop(joint_index, None)

    inject_system_error = set_error
    """Older name of :meth:`set_error`."""
    inject_joint_error = set_joint_error
    """Older name of :meth:`set_joint_error`."""

    def set_gripper_error(self, code: int) -> None:
        """Report ``code`` (0..0xFFFF; 0 = none) as ``get_gripper_state``'s ``error``.

        Raises:
            ValueError: ``code`` is not 0..0xFFFF.
        """
        code = _code("gripper error code", code, 0)
        with self._lock:
            self._grip_error = code

    def inject(self, *, drop_push_fraction: float = 0.0, seed: int | None = None) -> None:
        """Drop each UDP push with probability ``drop_push_fraction`` from now on (a lossy
        network; replaces the previous fraction). ``seed`` reseeds the random choices
        (``None`` keeps the current generator).

        Raises:
            ValueError: the fraction is not in [0, 1].
        """
        if not (isinstance(drop_push_fraction, (int, float)) and math.isfinite(drop_push_fraction)
                and 0.0 <= drop_push_fraction <= 1.0):
            raise ValueError(f"drop_push_fraction must be a number in [0, 1], got {drop_push_fraction!r}")
        with self._lock:
            self._drop_push_fraction = float(drop_push_fraction)
            if seed is not None:
                self._rng = random.Random(seed)

    def silence_push(self, on: bool = True) -> None:
        """Stop (``True``) or resume (``False``) the UDP push; TCP commands and replies go on."""
        with self._lock:
            self._push_silenced = bool(on)

    def clear_injections(self) -> None:
        """Undo every injection: no dropped or silenced pushes, no injected controller, joint or
        gripper errors. (The pass-through warnings the controller raises itself expire as usual.)"""
        with self._lock:
            self._drop_push_fraction = 0.0
            self._push_silenced = False
            self._errors.clear()
            self._joint_errors.clear()
            self._grip_error = 0

    # -- network threads ------------------------------------------------------------------------
    def _run_accept(self) -> None:
        srv = self._server
        while not self._stop.is_set():
            try:
                sock, _addr = srv.accept()
            except socket.timeout:
                continue
            except OSError:
                return
            self._n["clients_accepted"] += 1
            client = _Client(sock)
            self._clients.append(client)
            t = threading.Thread(target=self._serve, args=(client,), name=f"virtual-realman-client-{self._port}", daemon=True)
            t.start()
            self._threads.append(t)

    def _serve(self, client: _Client) -> None:
        splitter = P.LineSplitter(self.max_line_bytes)
        try:
            try:
                client.sock.settimeout(0.1)
            except OSError:  # stop() closed the socket before this thread first ran
                return
            while not self._stop.is_set():
                try:
                    data = client.sock.recv(65536)
                except socket.timeout:
                    continue
                except OSError:
                    break
                if not data:
                    break
                overflows = splitter.overflows
                for line in splitter.feed(data):
                    reply = self._handle(line, client)
                    if reply:
                        client.send(reply)
                self._n["lines_too_long"] += splitter.overflows - overflows
        finally:
            self._n["clients_disconnected"] += 1
            client.close()
            if client in self._clients:
                self._clients.remove(client)
            with self._lock:
                self._end_stream()

    def _run_push(self) -> None:
        next_t = time.perf_counter()
        while not self._stop.is_set():
            period = self.push_config.cycle * P.PUSH_CYCLE_UNIT_MS / 1000.0
            next_t += period
            delay = next_t - time.perf_counter()
            if delay > 0:
                if self._stop.wait(delay):
                    return
            elif -delay > period:
                self._n["push_overruns"] += 1
                next_t = time.perf_counter()
            now = time.perf_counter()
            with self._lock:
                if self._target is not None and now - self._last_frame_t > _STREAM_TIMEOUT_S:
                    self._end_stream()
                cfg = self.push_config
                payload = D.encode_push(self._snapshot(now, cfg.custom)) if cfg.enable else None
                self._check_gripper_arrival(now)
                silenced, drop, rng = self._push_silenced, self._drop_push_fraction, self._rng
            if payload is None:
                continue
            if silenced:
                self._n["pushes_silenced"] += 1
                continue
            if drop and rng.random() < drop:
                self._n["pushes_dropped"] += 1
                continue
            if not cfg.ip.startswith("127."):  # a virtual device never sends off this host
                self._n["pushes_refused_not_loopback"] += 1
                continue
            try:
                self._udp.sendto(payload, (cfg.ip, cfg.port))
                self._n["pushes_sent"] += 1
                self._push_stamps.append(now)
            except OSError:
                self._n["push_errors"] += 1

    # -- state -----------------------------------------------------------------------------------
    def _snapshot(self, now: float, custom) -> RealmanPush:
        js = self.backend.read(now)
        codes = np.zeros(self.n, dtype=np.int64)
        codes[self._step_warn_until > now] |= JOINT_ERR_POSITION_STEP
        for j, code in self._joint_errors.items():
            codes[j] |= code
        errors = sorted(self._errors | ({SYSERR_SPEED_LIMIT} if self._speed_warn_until > now else set()))
        pos, rpy, quat = self._tcp_in_base()
        return RealmanPush(
            position_rad=js.position_rad,
            enabled=(self._powered,) * self.n,
            joint_err_codes=tuple(int(c) for c in codes),
            system_errors=tuple(errors),
            velocity_rad_s=js.velocity_rad_s if custom.get("joint_speed") else None,
            current_a=js.effort_nm,
            temperature_c=np.full(self.n, 30.0),
            voltage_v=np.full(self.n, 24.0),
            arm_status=self._status if custom.get("arm_current_status") else None,
            tcp_position_m=pos,
            tcp_euler_rad=rpy,
            tcp_quat_wxyz=quat,
        )

    def _tcp_in_base(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        pos_w, rot_w = self.backend.tcp_pose()
        rot = self._base_rot.T @ rot_w
        pos = self._base_rot.T @ (pos_w - self._base_pos)
        rpy = D.rotation_to_rpy(rot)
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, rot.reshape(9))
        return pos, rpy, quat

    def _end_stream(self) -> None:
        """The pass-through stream stopped: hold the last target without feed-forward."""
        if self._target is not None and self.backend.lifecycle is ArmLifecycle.ACTIVE:
            self.backend.write(JointCommand(0.0, self._target, np.zeros(self.n)), 0.0)
        self._target, self._ref_deg = None, None
        self._period.reset()
        if self._status is ArmCurrentStatus.MOVE_THROUGH_JOINT:
            self._status = ArmCurrentStatus.IDLE

    def _measured_deg(self) -> list[float]:
        return np.degrees(self.backend.read(time.perf_counter()).position_rad).tolist()

    def _gripper_opening(self, pos: int) -> float:
        g = self.backend.spec.gripper
        return 0.0 if g is None else P.gripper_opening_from_position(pos, g.min_m, g.max_m)

    def _gripper_actpos(self) -> int:
        g = self.backend.spec.gripper
        opening = self.backend.read(time.perf_counter()).gripper_position_m
        return 0 if g is None else P.gripper_position_from_opening(opening, g.min_m, g.max_m)

    def _check_gripper_arrival(self, now: float) -> None:
        if self._grip_wait is None:
            return
        client, deadline = self._grip_wait
        if abs(self._gripper_actpos() - self._grip_pos) <= 20 or now > deadline:
            self._grip_wait = None
            client.send(D.state_reply("current_trajectory_state", trajectory_state=now <= deadline, device=1, trajectory_connect=0))

    # -- commands ------------------------------------------------------------------------------
    def _handle(self, line: bytes, client: _Client) -> bytes | None:
        self._n["lines"] += 1
        self.recent_lines.append(line)
        cmd = D.parse_command(line)
        if isinstance(cmd, Rejected):
            self._n["lines_rejected"] += 1
            self.last_rejection = cmd.reason
            return None
        self._n[f"cmd:{cmd.name}"] += 1
        handler = getattr(self, f"_cmd_{cmd.name}", None)
        with self._lock:
            if handler is not None:
                return handler(cmd, client)
            reply = self._queries(cmd.name)
        if reply is None:
            self._n["commands_unknown"] += 1
        return reply

    def _cmd_movej_canfd(self, cmd: D.Command, client: _Client) -> None:
        frame = D.parse_movej_canfd(cmd, self.n)
        if isinstance(frame, Rejected):
            self._n["lines_rejected"] += 1
            self.last_rejection = frame.reason
            return None
        if not self._powered or self._estop:
            self._n["frames_ignored"] += 1
            return None
        now = time.perf_counter()
        interval = self._period.update(now)
        dt = None if interval is None else max(interval, self._period.period_s or P.HIGH_FOLLOW_MAX_PERIOD_S)
        new_deg = frame.joint_deg
        ref = self._ref_deg if self._ref_deg is not None else self._measured_deg()
        check = P.check_passthrough_step(ref, new_deg, dt)
        if not check.ok:
            self._n[f"frames_rejected_{check.limit}"] += 1
            self.last_rejection = check.reason
            if check.limit == "step":
                self._step_warn_until[check.joint_index] = now + self.reject_report_s
            else:
                self._speed_warn_until = now + self.reject_report_s
            return None
        target = np.radians(new_deg)
        if dt is not None and self._target is not None:
            limit = math.radians(P.PASSTHROUGH_MAX_SPEED_DEG_S)
            self._ff = np.clip((target - self._target) / dt, -limit, limit)
        else:
            self._ff = np.zeros(self.n)
        grip = self._gripper_opening(self._grip_pos) if self.backend.spec.gripper is not None else None
        self.backend.write(JointCommand(now, target, self._ff, grip), now)
        self._target, self._ref_deg, self._last_frame_t = target, new_deg, now
        self._status = ArmCurrentStatus.MOVE_THROUGH_JOINT
        self._n["frames_accepted"] += 1
        return None

    def _cmd_set_arm_power(self, cmd: D.Command, client: _Client) -> bytes:
        on = D.parse_flag(cmd, "arm_power")
        if isinstance(on, Rejected):
            return D.set_reply("set_arm_power", False)
        self._end_stream()
        if on and self.backend.lifecycle is ArmLifecycle.INACTIVE:
            self.backend.enable()
        elif not on and self.backend.lifecycle is ArmLifecycle.ACTIVE:
            self.backend.disable()
        self._powered = on
        return D.set_reply("set_arm_power", True)

    def _quick_stop(self, status: ArmCurrentStatus) -> None:
        self._end_stream()
        if self.backend.lifecycle is not ArmLifecycle.UNCONFIGURED:
            self.backend.stop()
        self._status = status

    def _cmd_set_arm_stop(self, cmd: D.Command, client: _Client) -> bytes:
        self._quick_stop(ArmCurrentStatus.STOP)
        return D.set_reply(cmd.name, True)

    _cmd_set_arm_slow_stop = _cmd_set_arm_stop  # no trajectory to slow down along: same hold

    def _cmd_set_arm_emergency_stop(self, cmd: D.Command, client: _Client) -> bytes:
        on = D.parse_flag(cmd, "emergency_stop")
        if isinstance(on, Rejected):
            return D.set_reply("set_arm_emergency_stop", False)
        if on:
            self._quick_stop(ArmCurrentStatus.STOP)
        self._estop = on
        return D.set_reply("set_arm_emergency_stop", True)

    def _cmd_clear_system_err(self, cmd: D.Command, client: _Client) -> bytes:
        self._errors.clear()
        self._joint_errors.clear()
        self._speed_warn_until = -math.inf
        self._step_warn_until[:] = -math.inf
        return D.set_reply("clear_system_err", True)

    def _cmd_set_realtime_push(self, cmd: D.Command, client: _Client) -> bytes:
        cfg = D.parse_push_command(cmd)
        if isinstance(cfg, Rejected):
            self.last_rejection = cfg.reason
            return D.set_reply("set_realtime_push", False)
        custom = {**self.push_config.custom, **{k: v for k, v in cfg.custom.items() if k in P.PUSH_CUSTOM_KEYS}}
        self.push_config = PushConfig(cfg.cycle, cfg.enable, cfg.port, cfg.ip, MappingProxyType(custom))
        return D.set_reply("set_realtime_push", True)

    def _cmd_get_realtime_push(self, cmd: D.Command, client: _Client) -> bytes:
        c = self.push_config
        return D.encode_line({"command": "get_realtime_push", "cycle": c.cycle, "enable": c.enable, "port": c.port,
                              "ip": c.ip, "force_coordinate": -1, "custom": dict(c.custom)})

    def _cmd_set_gripper_position(self, cmd: D.Command, client: _Client) -> bytes:
        parsed = D.parse_gripper_command(cmd)
        if isinstance(parsed, Rejected) or not self._powered or self.backend.spec.gripper is None:
            return D.set_reply("set_gripper_position", False)
        self._grip_pos, block = parsed
        target = self._target if self._target is not None else np.radians(self._measured_deg())
        self.backend.write(JointCommand(0.0, target, self._ff, self._gripper_opening(self._grip_pos)), 0.0)
        if block:
            self._grip_wait = (client, time.perf_counter() + 3.0)
        return D.set_reply("set_gripper_position", True)

    def _cmd_get_gripper_state(self, cmd: D.Command, client: _Client) -> bytes:
        return D.state_reply(REPLY_KEYS["get_gripper_state"], enable=self._powered, status=1, error=self._grip_error,
                             mode=1, current_force=0, temperature=30, actpos=self._gripper_actpos())

    def _cmd_get_current_arm_state(self, cmd: D.Command, client: _Client) -> bytes:
        pos, rpy, _quat = self._tcp_in_base()
        pose = np.rint(np.concatenate([pos * 1e6, rpy * 1e3])).astype(int).tolist()
        errors = sorted(self._errors) or [0]
        return D.state_reply("current_arm_state", arm_state={"joint": D.rad_to_mdeg(np.radians(self._measured_deg())), "pose": pose, "err": errors})

    def _queries(self, name: str) -> bytes | None:
        """Replies to the state queries that change nothing."""
        if name == "get_arm_power_state":
            return D.state_reply("arm_power_state", power_state=int(self._powered))
        if name == "get_joint_en_state":
            return D.state_reply("joint_en_state", en_state=[int(self._powered)] * self.n)
        if name == "get_joint_err_flag":
            codes = list(self._snapshot(time.perf_counter(), {}).joint_err_codes)
            return D.state_reply("joint_err_flag", err_flag=codes, brake_state=[int(not self._powered)] * self.n)
        if name == "get_controller_state":
            return D.state_reply("controller_state", voltage=24000, current=1000, temperature=30000, err_flag=min(self._errors, default=0))
        return D.configuration_reply(name, self.model, self.backend.spec.limits)


def _code(name: str, value: object, lowest: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not lowest <= value <= 0xFFFF:
        raise ValueError(f"{name} must be an integer {lowest:#x}..0xffff, got {value!r}")
    return int(value)


class _Client:
    """One TCP connection; sends are serialised (the push thread reports gripper arrival)."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self._lock = threading.Lock()
        self.closed = False

    def send(self, data: bytes) -> None:
        with self._lock:
            if self.closed:
                return
            try:
                self.sock.sendall(data)
            except OSError:
                pass  # the reader notices the broken connection

    def close(self) -> None:
        with self._lock:
            if self.closed:
                return
            self.closed = True
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self.sock.close()
