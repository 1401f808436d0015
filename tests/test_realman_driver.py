"""Tests of ``drivers.realman`` link and driver (``RealmanLink``, ``RealmanArm``) end to end against
``sim.virtual_realman.VirtualRealman`` in front of the real MuJoCo arm, over loopback TCP and UDP.

What the arm does is read from the physics (``MujocoArm.read``), not from the device's reports.
Error paths the virtual controller never takes (refused power, joints that never enable, no
push, wrong model) use a small scripted controller on a real socket.
"""

from __future__ import annotations

import json
import math
import socket
import threading
import time

import numpy as np
import pytest

from controller.config import load_robot_config
from drivers import DriverInitError, DriverIOError, DriverStateError, DriverTimeout, JointCommand, LimitViolation
from drivers.realman import ArmCurrentStatus, RealmanArm, RealmanConfig, RealmanLink
from drivers.realman import protocol as P
from sim.mujoco_arm import MujocoArm
from sim.mujoco_sim import MujocoSim
from sim.virtual_realman import VirtualRealman

CONFIG = "config/robots/realman.yaml"
RATE_HZ = 200.0
TRACKING_BOUND_RAD = 0.03  # 95 % of the time within 1.7° of the commanded target at up to 54°/s
# (a percentile, not the max: a loaded 2-core host stalls one of the five threads now and then)


@pytest.fixture(scope="module")
def rig():
    """The robot's physics in real time and its left arm (shared by the tests of this module)."""
    from pathlib import Path

    robot = load_robot_config(Path(__file__).resolve().parents[1] / CONFIG)
    sim = MujocoSim(robot.description, np.asarray(robot.config.home_rad))
    sim.start_realtime()
    spec = robot.arm_specs["left"]
    backend = MujocoArm(spec, sim, robot.description.arms["left"])
    backend.connect()
    try:
        yield spec, backend
    finally:
        backend.close()
        sim.stop()


@pytest.fixture
def device(rig):
    spec, backend = rig
    if backend.lifecycle.value == "active":
        backend.disable()
    vr = VirtualRealman(backend)
    vr.start()
    try:
        yield vr
    finally:
        vr.stop()


def _config(vr: VirtualRealman, **kw) -> RealmanConfig:
    # feedback_timeout_s 0.3 s rather than 0.1 s: a loaded 2-core test host starves the push thread now and then
    return RealmanConfig(
        port=vr.port, udp_port=0, reconnect_backoff_initial_s=0.05, reconnect_backoff_max_s=0.4, feedback_timeout_s=0.3, **kw
    )


@pytest.fixture
def arm(rig, device):
    spec, _ = rig
    drv = RealmanArm.from_config(spec, _config(device))
    try:
        yield drv
    finally:
        drv.close()


def _stream(arm: RealmanArm, backend: MujocoArm, q0: np.ndarray, duration_s: float, amp_rad: float = 0.3, grip=None):
    """Stream a 0.5 Hz sine on joints 1, 2 and 6 at RATE_HZ; return (p95 tracking error [rad], frames).

    The sine advances one period per frame, as the control loop's commands do, not with the wall
    clock: a sender stalled by a loaded host then sends its next frame late, not a longer step
    (which the controller would judge too fast for its period, and refuse)."""
    t0 = time.perf_counter()
    errors, k = [], 0
    while True:
        now = time.perf_counter()
        if now - t0 > duration_s:
            break
        q = q0.copy()
        s = amp_rad * math.sin(math.pi * k / RATE_HZ)
        q[[0, 1, 5]] += [s, 0.5 * s, -s]
        arm.write(JointCommand(now, q, np.zeros(q.size), grip), now)
        if now - t0 > 0.2:
            errors.append(np.max(np.abs(backend.read(now).position_rad - q)))
        k += 1
        time.sleep(max(0.0, t0 + k / RATE_HZ - time.perf_counter()))
    return (float(np.percentile(errors, 95)) if errors else 0.0), k


def _hold(arm: RealmanArm, q: np.ndarray, duration_s: float) -> None:
    t_end = time.perf_counter() + duration_s
    while (now := time.perf_counter()) < t_end:
        arm.write(JointCommand(now, q, np.zeros(q.size)), now)
        time.sleep(1.0 / RATE_HZ)


class TestStreaming:
    def test_connect_enable_and_follow_at_200_hz(self, rig, device, arm):
        _, backend = rig
        arm.connect(timeout_s=2.0)
        state = arm.read(time.perf_counter())
        assert not state.enabled
        np.testing.assert_allclose(state.position_rad, backend.read(0.0).position_rad, atol=2e-3)
        arm.enable(timeout_s=2.0)
        q0 = arm.read(time.perf_counter()).position_rad.copy()
        err, frames = _stream(arm, backend, q0, 1.0)
        assert err < TRACKING_BOUND_RAD, f"arm lagged the stream by {err:.4f} rad"
        assert frames >= 0.55 * RATE_HZ  # >= 110 Hz (the controller needs >= 100 Hz) even on a loaded host
        assert arm.counters.frames_sent == frames
        # The device parses the socket on its own thread: the last frame may still be in flight.
        deadline = time.perf_counter() + 1.0
        while device.counters.get("frames_accepted", 0) < frames and time.perf_counter() < deadline:
            time.sleep(0.005)
        c = device.counters
        assert c["frames_accepted"] == frames, {k: v for k, v in c.items() if k.startswith(("frames", "lines"))}
        assert c.get("frames_rejected_step", 0) == c.get("frames_rejected_speed", 0) == 0
        status = arm.device_status
        assert status.link_ok and not status.faults and status.arm_status is ArmCurrentStatus.MOVE_THROUGH_JOINT
        assert arm.counters.push_rate_hz > 150.0 and device.push_rate_hz() > 150.0
        # read() is the newest push, stamped with its arrival on perf_counter
        t = time.perf_counter()
        state = arm.read(t)
        assert 0.0 <= t - state.stamp_s < 0.05
        # The age of the newest push: this state's, or a newer one's that arrived since the read.
        assert arm.feedback_age_s(t) <= t - state.stamp_s + 1e-9
        np.testing.assert_allclose(state.position_rad, backend.read(t).position_rad, atol=0.02)
        assert state.enabled

    def test_guard_refuses_frames_the_controller_would_ignore(self, rig, device, arm):
        _, backend = rig
        arm.connect()
        arm.enable()
        q0 = arm.read(time.perf_counter()).position_rad.copy()
        _hold(arm, q0, 0.1)
        sent = arm.counters.frames_sent
        jump = q0.copy()
        jump[2] += math.radians(11.0)
        now = time.perf_counter()
        with pytest.raises(LimitViolation) as info:
            arm.write(JointCommand(now, jump, np.zeros(7)), now)
        assert info.value.quantity == "movej_canfd step_deg" and info.value.index == 2
        fast = q0.copy()
        fast[0] += math.radians(3.0)  # 3° in 5 ms = 600°/s
        with pytest.raises(LimitViolation) as info:
            arm.write(JointCommand(now + 0.005, fast, np.zeros(7)), now + 0.005)
        assert info.value.quantity == "movej_canfd speed_deg_s" and info.value.index == 0
        assert arm.counters.frames_sent == sent and arm.counters.frames_refused == 2
        assert "joint 0" in arm.device_status.last_guard_rejection
        time.sleep(0.1)
        np.testing.assert_allclose(backend.read(0.0).position_rad, q0, atol=5e-3)  # nothing reached the arm
        _hold(arm, q0, 0.05)  # streaming goes on after a refusal
        assert arm.counters.frames_sent > sent

    def test_device_ignores_and_reports_frames_that_break_the_rule(self, rig, device, arm):
        _, backend = rig
        arm.connect()
        arm.enable()
        q0_deg = np.degrees(backend.read(0.0).position_rad)
        with socket.create_connection(("127.0.0.1", device.port), timeout=1.0) as raw:  # bypasses our guard
            bad = q0_deg.copy()
            bad[3] += 15.0
            raw.sendall(P.movej_canfd(bad.tolist(), True))
            deadline = time.perf_counter() + 1.0
            while device.counters.get("frames_rejected_step", 0) == 0 and time.perf_counter() < deadline:
                time.sleep(0.005)
        assert device.counters["frames_rejected_step"] == 1
        time.sleep(0.05)
        status = arm.device_status
        assert status.joint_err_codes[3] & 0x4000
        assert any("joint 4 error 0x4000: position command step warning" in f for f in status.faults)
        np.testing.assert_allclose(np.degrees(backend.read(0.0).position_rad), q0_deg, atol=0.3)

    def test_gripper_follows_the_command(self, rig, device, arm):
        _, backend = rig
        arm.connect()
        arm.enable()
        q0 = arm.read(time.perf_counter()).position_rad.copy()
        t_end = time.perf_counter() + 1.0
        while (now := time.perf_counter()) < t_end:
            arm.write(JointCommand(now, q0, np.zeros(7), 0.05), now)
            arm.read(now)  # polls the gripper state
            time.sleep(1.0 / RATE_HZ)
        assert backend.read(0.0).gripper_position_m == pytest.approx(0.05, abs=0.004)
        assert arm.read(time.perf_counter()).gripper_position_m == pytest.approx(0.05, abs=0.005)
        assert arm.counters.gripper_commands == 1  # sent once: the target did not change
        assert arm.device_status.gripper.position > 600

    def test_quick_stop_holds_and_disable_removes_power(self, rig, device, arm):
        _, backend = rig
        arm.connect()
        arm.enable()
        q0 = arm.read(time.perf_counter()).position_rad.copy()
        _stream(arm, backend, q0, 0.4, amp_rad=0.5)
        arm.stop()
        time.sleep(0.3)
        held = backend.read(0.0).position_rad.copy()
        time.sleep(0.3)
        np.testing.assert_allclose(backend.read(0.0).position_rad, held, atol=2e-3)
        assert arm.device_status.arm_status is ArmCurrentStatus.STOP
        assert device.counters["cmd:set_arm_stop"] == 1
        arm.disable()
        time.sleep(0.05)
        assert not arm.read(time.perf_counter()).enabled and not device.powered
        with pytest.raises(DriverStateError):
            arm.write(JointCommand(0.0, held, np.zeros(7)), 0.0)

    def test_error_codes_are_decoded_and_block_enable_until_cleared(self, rig, device, arm):
        arm.connect()
        device.inject_system_error(0x1009)
        device.inject_joint_error(2, 0x0800)
        time.sleep(0.05)
        faults = arm.device_status.faults
        assert "controller error 0x1009 speed out of limit" in faults
        assert "joint 3 error 0x0800: position tracking error" in faults
        with pytest.raises(DriverStateError, match="clear_errors"):
            arm.enable()
        arm.clear_errors()
        time.sleep(0.05)
        assert not arm.device_status.faults
        arm.enable()


class TestLinkFailures:
    def test_server_killed_mid_stream_then_reconnects_with_backoff(self, rig, device, arm):
        _, backend = rig
        arm.connect()
        arm.enable()
        q0 = arm.read(time.perf_counter()).position_rad.copy()
        _stream(arm, backend, q0, 0.3)
        device.stop()
        deadline = time.perf_counter() + 1.0
        with pytest.raises(DriverIOError) as info:
            while time.perf_counter() < deadline:
                _hold(arm, arm.read(time.perf_counter()).position_rad, 0.01)
        assert "down" in str(info.value) and "reconnecting with backoff" in str(info.value)
        assert not arm.link.link_ok
        status = arm.device_status
        assert not status.link_ok and "down" in status.faults[0]
        time.sleep(0.5)  # a few failed attempts while the controller is away
        assert arm.link.state().reconnect_attempts >= 2
        assert arm.device_status.feedback_stale and "no state push for more than 0.3 s" in arm.device_status.faults
        device.start()  # same port
        deadline = time.perf_counter() + 2.0
        while not arm.link.link_ok and time.perf_counter() < deadline:
            time.sleep(0.01)
        assert arm.link.link_ok and arm.link.counters().connects == 2
        held = backend.read(0.0).position_rad.copy()
        _hold(arm, held, 0.1)  # the guard restarted from the measured position
        err, frames = _stream(arm, backend, held, 0.5)
        assert err < TRACKING_BOUND_RAD and frames > 50  # (100 at 200 Hz; a loaded host sends fewer)
        assert device.counters["cmd:set_realtime_push"] == 2  # session re-sent on reconnect
        deadline = time.perf_counter() + 1.0  # the state push is back (a loaded host may delay it)
        while arm.feedback_age_s(time.perf_counter()) >= 0.05 and time.perf_counter() < deadline:
            time.sleep(0.01)
        assert arm.feedback_age_s(time.perf_counter()) < 0.05, (device.counters, arm.link.counters())

    def test_server_survives_garbage_and_serves_the_next_client(self, rig, device, arm):
        with socket.create_connection(("127.0.0.1", device.port), timeout=1.0) as raw:
            raw.sendall(b"hello\r\n\xff\xfe\r\n[1,2]\r\n{\"command\":\"movej_canfd\",\"joint\":\"x\"}\r\n")
            raw.sendall(b"{\"command\":\"no_such_command\"}\r\n{\"command\":\"set_arm_po")
            raw.sendall(b"A" * 200_000 + b"\r\n")  # longer than the line bound
        deadline = time.perf_counter() + 2.0
        while device.counters.get("clients_disconnected", 0) < 1 and time.perf_counter() < deadline:
            time.sleep(0.01)
        c = device.counters
        assert c["lines_rejected"] == 4 and c["commands_unknown"] == 1 and c["lines_too_long"] == 1
        assert c["clients_disconnected"] == 1
        arm.connect()
        arm.enable()
        assert arm.device_status.link_ok and device.counters["clients_accepted"] == 2


class ScriptedController:
    """A minimal controller on a real socket: answers the driver's setup commands as scripted."""

    def __init__(self, product="RM75-B", power_ok=True, enable_joints=True, push=True) -> None:
        self.product, self.power_ok, self.enable_joints, self.push = product, power_ok, enable_joints, push
        self.srv = socket.create_server(("127.0.0.1", 0))
        self.srv.settimeout(0.05)
        self.port = self.srv.getsockname()[1]
        self._stop = threading.Event()
        self._powered = False
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        udp, target, conn = socket.socket(socket.AF_INET, socket.SOCK_DGRAM), None, None
        splitter = P.LineSplitter()
        while not self._stop.is_set():
            if conn is None:
                try:
                    conn, _ = self.srv.accept()
                    conn.settimeout(0.01)
                except socket.timeout:
                    continue
            try:
                data = conn.recv(4096)
            except socket.timeout:
                data = None
            for line in splitter.feed(data or b""):
                cmd = json.loads(line)
                name = cmd["command"]
                if name == "get_arm_software_info":
                    conn.sendall(b'{"state":"arm_software_info","Product_version":"%s"}\r\n' % self.product.encode())
                elif name == "set_realtime_push":
                    target = (cmd["ip"], cmd["port"])
                    conn.sendall(b'{"command":"set_realtime_push","state":true}\r\n')
                elif name == "set_arm_power":
                    self._powered = self.power_ok and cmd["arm_power"] == 1
                    conn.sendall(b'{"command":"set_arm_power","arm_power":%s}\r\n' % (b"true" if self.power_ok else b"false"))
            if target is not None and self.push:
                flag = int(self._powered and self.enable_joints)
                udp.sendto(json.dumps({"joint_status": {"joint_position": [0] * 7, "joint_en_flag": [flag] * 7,
                                                        "joint_err_code": [0] * 7}, "err": [0]}).encode(), target)
        udp.close()
        if conn is not None:
            conn.close()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.srv.close()


@pytest.fixture
def scripted(request):
    ctl = ScriptedController(**getattr(request, "param", {}))
    try:
        yield ctl
    finally:
        ctl.close()


def _scripted_arm(rig, ctl) -> RealmanArm:
    spec, _ = rig
    return RealmanArm.from_config(spec, RealmanConfig(port=ctl.port, udp_port=0, request_timeout_s=0.3))


class TestErrorPaths:
    def test_no_controller(self, rig):
        spec, _ = rig
        with socket.create_server(("127.0.0.1", 0)) as s:
            port = s.getsockname()[1]  # a port nobody listens on once closed
        with RealmanArm.from_config(spec, RealmanConfig(port=port, udp_port=0)) as drv:
            with pytest.raises(DriverInitError, match=f"127.0.0.1:{port}"):
                drv.connect(timeout_s=0.5)

    def test_push_port_in_use(self, rig, device):
        spec, _ = rig
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
            taken.bind(("127.0.0.1", 0))
            cfg = RealmanConfig(port=device.port, udp_port=taken.getsockname()[1])
            with RealmanArm.from_config(spec, cfg) as drv, pytest.raises(DriverInitError, match="free udp_port"):
                drv.connect()

    @pytest.mark.parametrize("scripted", [{"product": "RM65-B"}], indirect=True)
    def test_wrong_model(self, rig, scripted):
        with _scripted_arm(rig, scripted) as drv, pytest.raises(DriverInitError, match="RM65-B"):
            drv.connect(timeout_s=1.0)

    @pytest.mark.parametrize("scripted", [{"push": False}], indirect=True)
    def test_no_push(self, rig, scripted):
        with _scripted_arm(rig, scripted) as drv, pytest.raises(DriverInitError, match="no UDP state push"):
            drv.connect(timeout_s=0.3)

    @pytest.mark.parametrize("scripted", [{"power_ok": False}], indirect=True)
    def test_power_refused(self, rig, scripted):
        with _scripted_arm(rig, scripted) as drv:
            drv.connect(timeout_s=1.0)
            with pytest.raises(DriverIOError, match="refused set_arm_power"):
                drv.enable(timeout_s=0.5)

    @pytest.mark.parametrize("scripted", [{"enable_joints": False}], indirect=True)
    def test_joints_never_enable(self, rig, scripted):
        with _scripted_arm(rig, scripted) as drv:
            drv.connect(timeout_s=1.0)
            with pytest.raises(DriverTimeout, match="joint_en_flag"):
                drv.enable(timeout_s=0.3)

    def test_close_is_idempotent_and_link_ownership(self, rig, device):
        spec, _ = rig
        link = RealmanLink.from_config(_config(device), spec.n_joints)
        drv = RealmanArm(spec, link, _config(device))
        drv.connect()
        drv.close()
        drv.close()
        assert link.link_ok  # the caller owns the link
        with pytest.raises(DriverStateError):
            drv.connect()
        link.close()
        link.close()
        assert not link.link_ok
        with pytest.raises(DriverIOError, match="closed"):
            link.send(P.simple_command("set_arm_stop"))
        with pytest.raises(ValueError):
            RealmanArm(spec, RealmanLink("127.0.0.1", 1, 6), _config(device))
