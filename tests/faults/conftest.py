"""The fault-injection rig: the whole service loop on wall time, through the real drivers, on the
virtual devices (``devices: virtual``), with a spy on every PIPER CAN bus.

Each test injects one fault and asserts the reaction by watching the *simulated arm* (the
MuJoCo physics behind the virtual device), and the rig checks afterwards that nothing outside
the limits was handed to a driver (positions, velocity, acceleration, jerk of the command
stream) or reached a bus (joint targets decoded from the CAN frames: inside the envelope, steps
within the velocity limit).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

import can
import numpy as np
import pinocchio as pin
import pytest

from controller.robot import RobotRuntime, build_runtime
from controller.teleop import OperatorInput
from drivers import JointCommand, Pose
from drivers.piper.commands import JointTargetCommand, decode_command

HandPath = Callable[[float], tuple[np.ndarray, np.ndarray] | None]
"""Time since engagement [s] -> (position (3,), quaternion wxyz (4,)) of the operator's hand, or None (no sample)."""


@dataclass
class Sample:
    t_s: float
    q_rad: dict[str, np.ndarray]
    """The simulated arms' joint positions (the physics, not the driver's report)."""
    commands: dict[str, JointCommand]


@dataclass
class Rig:
    runtime: RobotRuntime
    samples: list[Sample] = field(default_factory=list)
    bus_targets: dict[str, list[tuple[float, np.ndarray]]] = field(default_factory=dict)
    hands: dict[str, HandPath] = field(default_factory=dict)
    t0_s: float = 0.0
    _stop: threading.Event = field(default_factory=threading.Event)
    _threads: list[threading.Thread] = field(default_factory=list)
    _spies: list[can.BusABC] = field(default_factory=list)
    loop_error: list[BaseException] = field(default_factory=list)
    _fk: dict[str, tuple] = field(default_factory=dict)

    # -- views of the simulated arms -----------------------------------------------------------
    def physics_q(self, arm: str) -> np.ndarray:
        return self.runtime.virtual.devices[arm].backend.read(0.0).position_rad.copy()

    def _forward(self, arm: str, q: np.ndarray) -> pin.SE3:
        """TCP placement by the test's own Pinocchio data: the teleop channel's IK data belongs
        to the loop thread, and reading it from here races with the loop (a torn result)."""
        if arm not in self._fk:
            p = self.runtime.robot.description.pinocchio_arm(arm)
            self._fk[arm] = (p, p.model.createData())
        p, data = self._fk[arm]
        pin.forwardKinematics(p.model, data, np.asarray(q, dtype=float))
        return pin.updateFramePlacement(p.model, data, p.tcp_frame_id)

    def tcp(self, arm: str, q: np.ndarray | None = None) -> np.ndarray:
        q = self.physics_q(arm) if q is None else q
        return self._forward(arm, q).translation.copy()

    def home_tcp(self, arm: str) -> tuple[np.ndarray, np.ndarray]:
        """The arm's TCP position and orientation (wxyz) now."""
        import mujoco

        pose = self._forward(arm, self.physics_q(arm))
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, np.ascontiguousarray(pose.rotation).reshape(9))
        return pose.translation.copy(), quat

    def physics_speed(self, arm: str, window_s: float = 0.05) -> float:
        """How fast the simulated arm moved over the last ``window_s`` [rad/s]: the largest
        joint's range of positions over the window's time span. NaN (which passes no
        comparison) while the window holds fewer than two samples: a stalled loop has seen
        neither motion nor rest.

        Not the largest step over its own time: a sample is stamped with its tick's time but
        reads the physics when the tick ends, and on a loaded host two ticks can end within a
        millisecond, so a step of a settling servo's last 1e-7 rad read as 1e-3 rad/s."""
        now = self.now()
        recent = [s for s in self.samples[-200:] if s.t_s >= now - window_s]
        if len(recent) < 2 or recent[-1].t_s <= recent[0].t_s:
            return float("nan")
        q = np.array([s.q_rad[arm] for s in recent])
        return float(np.ptp(q, axis=0).max() / (recent[-1].t_s - recent[0].t_s))

    def since(self, t_s: float) -> list[Sample]:
        return [s for s in self.samples if s.t_s >= t_s]

    # -- driving -------------------------------------------------------------------------------
    def now(self) -> float:
        return self.runtime.loop.clock.now()

    def wait(self, seconds: float) -> None:
        end = time.perf_counter() + seconds
        while time.perf_counter() < end:
            if self.loop_error:
                raise self.loop_error[0]
            time.sleep(0.005)

    def wait_until(self, condition: Callable[[], bool], timeout_s: float) -> bool:
        end = time.perf_counter() + timeout_s
        while time.perf_counter() < end:
            if condition():
                return True
            self.wait(0.01)
        return condition()

    def engage(self, hands: dict[str, HandPath]) -> None:
        """Give each arm an operator hand path and engage it."""
        self.hands = hands
        self.t0_s = self.now()
        for arm in hands:
            self.runtime.loop.engage(arm)

    def _feed(self) -> None:
        period = 1.0 / 72.0
        next_t = time.perf_counter()
        while not self._stop.is_set():
            now = self.now()
            for arm, hand in list(self.hands.items()):
                pose = hand(now - self.t0_s)
                if pose is not None:
                    p, quat = pose
                    self.runtime.channels[arm].inbox.push(OperatorInput(Pose(p, quat, now), None))
            next_t += period
            time.sleep(max(0.0, next_t - time.perf_counter()))

    def _on_tick(self, now_s: float, states, commands) -> None:  # noqa: ANN001
        q = {arm: dev.backend.read(0.0).position_rad.copy() for arm, dev in self.runtime.virtual.devices.items()}
        self.samples.append(Sample(now_s, q, {a: c for a, c in commands.items()}))

    def _spy(self, arm: str, bus: can.BusABC) -> None:
        targets = self.bus_targets.setdefault(arm, [])
        current = np.full(6, np.nan)
        while not self._stop.is_set():
            msg = bus.recv(0.05)
            if msg is None or msg.arbitration_id not in (0x155, 0x156, 0x157):
                continue
            cmd = decode_command(msg.arbitration_id, msg.data)
            if isinstance(cmd, JointTargetCommand):
                j = cmd.first_joint
                current[j : j + 2] = np.radians(np.array(cmd.position_mdeg) / 1000.0)
                if msg.arbitration_id == 0x157:
                    targets.append((time.perf_counter(), current.copy()))

    def start(self) -> None:
        rt = self.runtime
        rt.loop.on_tick = self._on_tick
        for arm, endpoint in rt.virtual.endpoints.items():
            if endpoint.get("interface") == "virtual":
                spy = can.Bus(interface="virtual", channel=endpoint["channel"])
                self._spies.append(spy)
                self._threads.append(threading.Thread(target=self._spy, args=(arm, spy), daemon=True))
        rt.loop.start()

        def run() -> None:
            try:
                rt.loop.run(stop=self._stop)
            except BaseException as err:  # noqa: BLE001 - surfaced by wait()
                self.loop_error.append(err)

        self._threads.append(threading.Thread(target=run, name="fault-loop", daemon=True))
        self._threads.append(threading.Thread(target=self._feed, name="fault-operator", daemon=True))
        for t in self._threads:
            t.start()

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(timeout=5.0)
        for spy in self._spies:
            spy.shutdown()
        self.runtime.close()

    # -- the invariant ------------------------------------------------------------------------
    def assert_nothing_unsafe_was_sent(self) -> None:
        """Every command handed to a driver respects the limits (finite differences of the
        stream), and every joint target on a PIPER bus lies in the envelope and moves at most
        a velocity-limited step from the one before."""
        assert not self.loop_error, self.loop_error
        margin = self.runtime.monitor.config.position_margin_rad
        for arm, spec in self.runtime.robot.arm_specs.items():
            lim = spec.limits
            # One stream per stretch the arm was commanded without a break (a disabled arm is
            # not commanded; after a reset its stream restarts from where it stands).
            segments: list[list[np.ndarray]] = [[]]
            for sample in self.samples:
                if arm in sample.commands:
                    segments[-1].append(sample.commands[arm].position_rad)
                elif segments[-1]:
                    segments.append([])
            assert any(segments), f"no command was sent to {arm}"
            dt = self.runtime.loop.period_s
            tol = 1 + 1e-6
            for seg in segments:
                if not seg:
                    continue
                q = np.array(seg)
                assert np.isfinite(q).all()
                assert (q >= lim.position_min_rad + margin - 1e-9).all() and (q <= lim.position_max_rad - margin + 1e-9).all()
                v = np.diff(q, axis=0) / dt
                a = np.diff(v, axis=0) / dt
                j = np.diff(a, axis=0) / dt
                assert (np.abs(v) <= lim.velocity_max_rad_s * tol + 1e-9).all(), np.abs(v).max(axis=0)
                assert (np.abs(a) <= lim.acceleration_max_rad_s2 * tol + 1e-6).all(), np.abs(a).max(axis=0)
                assert (np.abs(j) <= lim.jerk_max_rad_s3 * tol + 1e-3).all(), np.abs(j).max(axis=0)
            frames = self.bus_targets.get(arm)
            if frames:
                b = np.array([p for _, p in frames])
                t = np.array([ts for ts, _ in frames])
                quantum = np.radians(0.001)
                assert (b >= lim.position_min_rad - quantum).all() and (b <= lim.position_max_rad + quantum).all()
                # Consecutive frames of one commanded stretch: a disabled arm gets no frames, and
                # after a reset its stream restarts from where it stands (which gravity may have
                # moved while it was off), so a gap in the frames starts a new stretch.
                steps = np.abs(np.diff(b, axis=0))[np.diff(t) < 3.0 * dt]
                assert (steps <= lim.velocity_max_rad_s * dt * tol + 2 * quantum).all(), steps.max(axis=0)


@pytest.fixture
def make_rig(robots, service, tmp_path) -> Iterator[Callable[..., Rig]]:
    """``make_rig(robot="piper", **service_overrides)`` -> a started rig (stopped after the test)."""
    rigs: list[Rig] = []

    def make(robot: str = "piper", safety: dict | None = None) -> Rig:
        loaded = robots[robot]
        # A shared 2-core CI host stalls the whole process now and then (200-550 ms in one go
        # seen); the product defaults (50 ms, 5 deadlines) would turn that into stops no test
        # injected. Tests of those stops ask for tighter values and inject longer faults.
        safety = {"feedback_timeout_s": 0.1, "max_missed_deadlines": 200, **(safety or {})}
        cfg = loaded.config.model_copy(update={"safety": loaded.config.safety.model_copy(update=safety)})
        loaded = type(loaded)(loaded.path, cfg, loaded.description, loaded.arm_specs, loaded.buses)
        svc = service.model_copy(update={"safety_log_dir": str(tmp_path / "safety")})
        rig = Rig(build_runtime(svc, loaded, devices="virtual"))
        rigs.append(rig)
        rig.start()
        return rig

    yield make
    for rig in rigs:
        rig.stop()


def still(p: np.ndarray, quat: np.ndarray) -> HandPath:
    """A hand held still at ``p``."""
    return lambda t: (p, quat)


def moving(p: np.ndarray, quat: np.ndarray, velocity_m_s: np.ndarray, until_s: float = np.inf) -> HandPath:
    """A hand moving at constant velocity from ``p`` (then still after ``until_s``)."""
    v = np.asarray(velocity_m_s, dtype=float)
    return lambda t: (p + v * min(t, until_s), quat)
