"""The fixed-rate control loop of one robot: the only writer to its arms.

Each tick, for every arm: read the state, run the arm's teleop channel (filter, IK, Ruckig),
pass the command through the safety monitor, write it. The loop measures its own period (tick
start to tick start) and compute time (tick start to tick end) and counts overruns, so a
deployment can see when the PC cannot keep the rate.

Time comes from a :class:`Clock`: :class:`MonotonicClock` sleeps to wall-clock deadlines (a real
robot, or a simulation running in real time); :class:`SteppedClock` advances a simulation to each
deadline instead of sleeping (tests and benchmarks: deterministic, faster than real time).
"""

from __future__ import annotations

import gc
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from drivers import Arm, ArmLifecycle, DriverError, JointCommand, JointState, LimitViolation
from safety import ImplausibleFeedback, SafetyEvent, SafetyEventKind, SafetyMonitor, StopCategory

from .teleop import TeleopChannel, TeleopState

__all__ = ["LATE_SLEEP_FRACTION", "Clock", "CommandSource", "MonotonicClock", "SteppedClock", "LoopStatistics", "ControlLoop"]

_log = logging.getLogger(__name__)


class Clock(Protocol):
    def now(self) -> float:
        """Current time [s]."""
        ...

    def sleep_until(self, t_s: float) -> None:
        """Return at (or just after) ``t_s``."""
        ...


class MonotonicClock:
    """Wall-clock time from ``time.perf_counter``; sleeps, then spins for the last ``spin_s``.

    ``late_sleep_s``: how long to sleep when the deadline has already passed (a tick overran),
    instead of returning at once. A ``SCHED_FIFO`` loop that keeps overrunning would otherwise
    never give its CPU back: nothing of normal priority runs on that core, and the kernel's
    real-time throttling, which would leave it 5 %, is off on many real-time PCs
    (``kernel.sched_rt_runtime_us = -1``) and on this project's test host. The service sets it
    for a real-time loop (:data:`LATE_SLEEP_FRACTION` of the period).
    """

    def __init__(self, spin_s: float = 0.0002, late_sleep_s: float = 0.0) -> None:
        self.spin_s = spin_s
        self.late_sleep_s = late_sleep_s

    def now(self) -> float:
        return time.perf_counter()

    def sleep_until(self, t_s: float) -> None:
        remaining = t_s - time.perf_counter()
        if remaining <= 0.0:
            if self.late_sleep_s > 0.0:
                time.sleep(self.late_sleep_s)
            return
        if remaining > self.spin_s:
            time.sleep(remaining - self.spin_s)
        while time.perf_counter() < t_s:
            pass


LATE_SLEEP_FRACTION = 0.1
"""The part of its period a real-time loop sleeps after a tick that overran (at 200 Hz, 0.5 ms):
what the rest of its CPU keeps while the loop cannot keep its rate."""


class CommandSource(Protocol):
    """Something other than teleop that commands an arm (assisted execution: a policy's chunk
    executor). The loop asks it once per tick; ``None`` or a command older than the safety
    config's ``policy_timeout_s`` makes the arm hold."""

    def command(self, now_s: float, state: JointState) -> JointCommand | None: ...


class _Steppable(Protocol):
    @property
    def time_s(self) -> float: ...

    def step_to(self, t_s: float) -> int: ...


class SteppedClock:
    """Simulated time: ``sleep_until`` steps the simulation to the deadline."""

    def __init__(self, sim: _Steppable) -> None:
        self._sim = sim

    def now(self) -> float:
        return self._sim.time_s

    def sleep_until(self, t_s: float) -> None:
        self._sim.step_to(t_s)


@dataclass(frozen=True)
class LoopStatistics:
    """Loop timing over the last ``window`` ticks (all times in seconds)."""

    ticks: int
    rate_hz: float
    period_p50_s: float
    period_p99_s: float
    period_max_s: float
    compute_p50_s: float
    compute_p99_s: float
    compute_max_s: float
    overruns: int
    """Ticks whose compute time exceeded the period (since start)."""
    missed_deadlines: int
    """Ticks that started a whole period or more late (since start)."""
    window_rate_hz: float = float("nan")
    """Tick rate over the statistics window (``rate_hz`` counts from the first tick)."""


class _Ring:
    def __init__(self, size: int) -> None:
        self.data = np.zeros(size)
        self.n = 0

    def push(self, value: float) -> None:
        self.data[self.n % self.data.shape[0]] = value
        self.n += 1

    def values(self) -> np.ndarray:
        return self.data[: min(self.n, self.data.shape[0])]


class ControlLoop:
    """One robot's loop.

    Args:
        arms: arm name -> driver (connected and enabled by :meth:`start`).
        channels: arm name -> teleop channel.
        monitor: the safety monitor every command passes through.
        rate_hz: control rate.
        clock: time source.
        statistics_window: ticks kept for the percentiles.
        stagger_input: arms take turns filtering newly arrived poses, one arm per tick, so a
            tick's work never includes every hand's filter update (they arrive together, from
            one headset frame); a pose waits at most ``len(arms) - 1`` ticks.
        on_tick: optional callback ``(now_s, states, commands)`` after each tick (telemetry, tests);
            it runs inside the tick, so keep it short.
    """

    def __init__(
        self,
        arms: dict[str, Arm],
        channels: dict[str, TeleopChannel],
        monitor: SafetyMonitor,
        rate_hz: float,
        clock: Clock,
        statistics_window: int = 2000,
        stagger_input: bool = False,
        on_tick: Callable[[float, dict[str, JointState], dict[str, JointCommand]], None] | None = None,
    ) -> None:
        if set(arms) != set(channels):
            raise ValueError(f"arms {sorted(arms)} and channels {sorted(channels)} differ")
        self.arms = arms
        self.channels = channels
        self.monitor = monitor
        self.period_s = 1.0 / rate_hz
        self.clock = clock
        self.on_tick = on_tick
        self.stagger_input = stagger_input
        self._arm_names = list(arms)
        self._periods = _Ring(statistics_window)
        self._computes = _Ring(statistics_window)
        self._last_start: float | None = None
        self._first_start: float | None = None
        self.ticks = 0
        self.overruns = 0
        self.missed_deadlines = 0
        self._stale_seen = {name: 0 for name in arms}
        self.states: dict[str, JointState] = {}
        self.commands: dict[str, JointCommand] = {}
        self.sources: dict[str, CommandSource] = {}
        self._source_set_s: dict[str, float] = {}  # loop time each source was handed its arm
        self._source_heard: dict[str, float] = {}  # stamp of each source's newest command
        self._started = False
        self._late = 0  # deadlines the last tick missed
        self._running = False  # run() is ticking (in some thread)
        self._thread: threading.Thread | None = None
        self._pending: deque[tuple[Callable[[], object], Future[object]]] = deque()
        self.driver_errors = 0

    # -- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        """Connect and enable every arm and anchor its pipeline on the measured state."""
        # Everything built so far (models, configs, compiled kernels: hundreds of thousands of
        # objects) moves to the permanent generation, so a full collection during the run scans
        # only what the run allocates: ~100 ms pauses at start-up size become well under 1 ms.
        # First, while no feedback is being judged yet: the collection holds every thread.
        gc.collect()
        gc.freeze()
        self._started = True
        for name, arm in self.arms.items():
            arm.connect()
            arm.enable()
            self._anchor(name, arm)

    def _anchor(self, name: str, arm: Arm) -> None:
        """Start the just-enabled arm's command stream where it stands: the monitor first, as it
        refuses a reading no arm can have (then the arm is disabled again and the error raised),
        and teleop only from a reading the monitor took.

        Raises:
            safety.ImplausibleFeedback: a joint reads outside its range (the message says which).
        """
        now = self.clock.now()
        state = arm.read(now)
        self.states[name] = state
        try:
            self.monitor.reset(name, state, now)
        except ImplausibleFeedback as err:
            try:
                arm.disable()
            except DriverError as disable_err:  # the reading stays the error to report
                self.driver_errors += 1
                err.add_note(f"disabling arm {name!r} after it also failed: {disable_err}")
                _log.error("arm %r: disable after an implausible reading failed: %s", name, disable_err)
            self.monitor.mark_disabled(name, now)
            raise
        self.channels[name].anchor(state)

    def engage(self, arm: str | None = None) -> None:
        """Start teleop on one arm (or all): the clutch is taken at the next fresh pose.

        The safety monitor's engagement guard runs first: a command far from the measured arm
        is ramped (the pipeline restarts at the measured state) or refused.

        Raises:
            safety.EngagementRefused: refused by the guard, or the robot is stopped.
        """
        self._call(lambda: self._engage(arm))

    def _engage(self, arm: str | None) -> None:
        now = self.clock.now()
        for name in [arm] if arm else list(self.arms):
            state = self.arms[name].read(now)
            if self.monitor.engage(name, state, now):
                self.channels[name].anchor(state)
            self.channels[name].engage(state)

    def _call(self, fn: Callable[[], object], timeout_s: float = 2.0) -> object:
        """Run ``fn`` in the loop's own thread at the start of the next tick (the loop is the
        only one that touches the arms' command state while it runs); directly otherwise.
        Returns its result or raises its exception."""
        if not self._running or threading.current_thread() is self._thread:
            return fn()
        future: Future[object] = Future()
        self._pending.append((fn, future))
        return future.result(timeout=timeout_s)

    def set_source(self, arm: str, source: CommandSource | None, target_rad: np.ndarray | None = None) -> None:
        """Hand ``arm`` to an assisted-execution source (``None`` hands it back to teleop, idle).

        ``target_rad``: the source's first target, checked by the engagement guard.

        Raises:
            safety.EngagementRefused: see :meth:`engage`.
        """
        self._call(lambda: self._set_source(arm, source, target_rad))

    def _set_source(self, arm: str, source: CommandSource | None, target_rad: np.ndarray | None) -> None:
        now = self.clock.now()
        if source is None:
            if self.sources.pop(arm, None) is not None and self.monitor.filters[arm].ready:
                # Teleop's channel idled while the source drove; its smoother holds a state from
                # before (the hand-over, or the last tick the monitor changed the source's
                # command). Continue from what was sent last, gripper included, so the arm stays
                # where the source left it instead of moving back (and letting go of an object).
                f = self.monitor.filters[arm]
                channel = self.channels[arm]
                channel.smoother.reset(*f.continuation())  # the idle hold takes q_target from it
                sent = self.commands.get(arm)
                if sent is not None and sent.gripper_position_m is not None:
                    channel.gripper_target_m = sent.gripper_position_m
            self.monitor.set_joint_space(arm, False)
            self.monitor.hold(arm, None, now)
            return
        state = self.arms[arm].read(now)
        if self.monitor.engage(arm, state, now, target_rad):
            self.channels[arm].anchor(state)
        self.channels[arm].disengage()
        self.sources[arm] = source
        self._source_set_s[arm] = now
        self._source_heard.pop(arm, None)
        self.monitor.set_joint_space(arm, True)

    def estop(self, reason: str = "emergency stop requested") -> None:
        """Emergency stop (category 1) at the next tick: decelerate, then disable. Latched."""
        self.monitor.request_estop(reason)

    def reset_faults(self) -> None:
        """Clear latched safety faults and bring disabled arms back, holding where they are.

        Teleop and assisted sources stay disengaged: the operator engages again (through the
        engagement guard).

        Raises:
            safety.ResetRefused: a cause is still present (the message lists them).
            safety.ImplausibleFeedback: an arm read out of its range as it came back (it stays
                disabled; the emergency stop latches again).
        """
        self._call(self._reset_faults)

    def _reset_faults(self) -> None:
        now = self.clock.now()
        self.monitor.reset_faults(now)
        for name, arm in self.arms.items():
            channel = self.channels[name]
            if arm.lifecycle is ArmLifecycle.ACTIVE:
                # Held with power (a protective stop): the command stream goes on from where it
                # stopped, so it stays continuous; teleop restarts from that command.
                f = self.monitor.filters[name]
                channel.smoother.reset(f.q_rad)
                channel.q_target[:] = f.q_rad
                continue
            arm.enable()
            self._anchor(name, arm)

    def disengage(self, arm: str | None = None) -> None:
        for name in [arm] if arm else list(self.arms):
            self.channels[name].disengage()

    def disable_arms(self) -> None:
        """Operator's disable: teleop and sources let go, every active arm is disabled where it
        stands (the caller brings the arms to rest first). Not a fault: :meth:`enable_arms`
        brings them back without a reset."""
        self._call(self._disable_arms)

    def _disable_arms(self) -> None:
        now = self.clock.now()
        for name, arm in self.arms.items():
            self.channels[name].disengage()
            self.sources.pop(name, None)
            if arm.lifecycle is ArmLifecycle.ACTIVE:
                arm.disable()
                self.monitor.mark_disabled(name, now)

    def enable_arms(self) -> None:
        """Enable every disabled arm and hold it where it stands (refused while a fault is
        latched: that needs :meth:`reset_faults`).

        Raises:
            RuntimeError: a safety fault is latched.
            safety.ImplausibleFeedback: an arm read out of its range once enabled (it is
                disabled again; the emergency stop latches).
        """
        self._call(self._enable_arms, timeout_s=10.0)

    def _enable_arms(self) -> None:
        if self.monitor.book.category >= StopCategory.PROTECTIVE_STOP:
            raise RuntimeError(f"a safety stop is latched ({', '.join(self.monitor.book.faults)}): reset first")
        for name, arm in self.arms.items():
            if arm.lifecycle is ArmLifecycle.ACTIVE:
                continue
            arm.enable()
            self._anchor(name, arm)

    def arms_at_rest(self, tol_rad_s: float = 1e-3) -> bool:
        """Whether every arm's last command stream has come to rest."""
        return all(float(np.abs(self.monitor.filters[n].v_rad_s).max()) <= tol_rad_s for n in self.arms)

    def shutdown(self, settle_ticks: int = 0) -> None:
        """Disengage, let the arms decelerate for ``settle_ticks`` ticks, then disable and close."""
        self.disengage()
        deadline = self.clock.now()
        for _ in range(settle_ticks):
            deadline += self.period_s
            self.clock.sleep_until(deadline)
            self.tick(self.clock.now())
        for arm in self.arms.values():
            arm.close()
        self.release()

    def release(self) -> None:
        """Undo :meth:`start`'s ``gc.freeze()``, so the run's objects can be freed (idempotent)."""
        if self._started:
            gc.unfreeze()
        self._started = False

    # -- the tick ----------------------------------------------------------------------------
    def tick(self, now_s: float) -> None:
        """Run one tick for every arm at loop time ``now_s``: read, compute, check, write.

        A driver that raises is reported to the monitor (an emergency stop) and the tick goes
        on with the other arms: one failing bus never stops the loop from commanding the rest.
        """
        start = time.perf_counter()
        if self._last_start is not None:
            self._periods.push(start - self._last_start)
        else:
            self._first_start = start
        self._last_start = start
        while self._pending:  # requests from other threads (engage, sources, reset)
            fn, future = self._pending.popleft()
            try:
                future.set_result(fn())
            except BaseException as err:  # noqa: BLE001 - handed to the caller
                future.set_exception(err)
        monitor = self.monitor
        monitor.deadline(self._late, now_s)
        self._late = 0
        states = self.states
        for name, arm in self.arms.items():
            try:
                states[name] = arm.read(now_s)
                monitor.driver_error(name, None)
            except DriverError as err:  # the previous state stays: its stamp shows its age
                self.driver_errors += 1
                monitor.driver_error(name, err)
        # The watchdogs judge what was read before teleop drains the operator's poses: a pose
        # that has just arrived then waits only for the work that depends on it.
        monitor.observe(states, now_s, {name: arm.device_faults() for name, arm in self.arms.items()})
        self.step_teleop(now_s)
        requested: dict[str, JointCommand] = {}
        for name, arm in self.arms.items():
            if arm.lifecycle is not ArmLifecycle.ACTIVE:
                continue
            requested[name] = self._request(name, now_s)
        safe = monitor.limit(requested, now_s)
        stopped = monitor.book.category >= StopCategory.PROTECTIVE_STOP
        commands: dict[str, JointCommand] = {}  # this tick's: a disabled arm has none
        for name, command in safe.items():
            try:
                self.arms[name].write(command, now_s)
                monitor.driver_error(name, None, "write")
            except (DriverError, LimitViolation) as err:  # a refused command is no loop crash: it stops the robot
                self.driver_errors += 1
                monitor.driver_error(name, err, "write")
            commands[name] = command
            wanted = requested[name]
            if stopped or not np.array_equal(command.position_rad, wanted.position_rad):
                # What was sent is the truth: teleop's trajectory continues from it.
                channel = self.channels[name]
                if stopped and channel.state is not TeleopState.IDLE:
                    channel.disengage()
                channel.smoother.reset(*monitor.filters[name].continuation())
        self.commands = commands  # published whole: another thread never sees a tick's half
        for name, arm in self.arms.items():
            if monitor.should_disable(name):
                try:
                    arm.disable()
                except DriverError as err:
                    self.driver_errors += 1
                    _log.error("arm %r: disable after the emergency stop failed: %s", name, err)
                monitor.mark_disabled(name, now_s)
        if self.on_tick is not None:
            self.on_tick(now_s, states, self.commands)
        self.ticks += 1
        compute = time.perf_counter() - start
        self._computes.push(compute)
        if compute > self.period_s:
            self.overruns += 1

    def _request(self, name: str, now_s: float) -> JointCommand:
        """This tick's requested command for arm ``name``: its assisted source's, or teleop's."""
        source = self.sources.get(name)
        if source is not None:
            try:
                command = source.command(now_s, self.states[name])
            except Exception:  # noqa: BLE001 - a failing source makes the arm hold, never stops the loop
                _log.exception("assisted source of arm %r failed", name)
                command = None
            timeout = self.monitor.config.policy_timeout_s
            heard = self._source_heard.get(name)  # None: no command yet since the hand-over
            if command is None or now_s - command.stamp_s > timeout:
                f = self.monitor.filters[name]
                hold = JointCommand(now_s, f.q_rad.copy(), np.zeros_like(f.q_rad), None)
                if command is None and heard is None and now_s - self._source_set_s[name] <= timeout:
                    return hold  # the first chunk takes a model call: hold, quietly, up to the timeout
                if command is not None:
                    why = f"assisted source's newest command is {(now_s - command.stamp_s) * 1e3:.0f} ms old"
                    age = now_s - command.stamp_s
                elif heard is None:
                    age = now_s - self._source_set_s[name]
                    why = f"assisted source sent nothing in the {age * 1e3:.0f} ms since it took the arm"
                else:
                    age = now_s - heard
                    why = f"assisted source has no command for now ({age * 1e3:.0f} ms since its last)"
                self.monitor.hold(name, f"{why} (limit {timeout * 1e3:.0f} ms): holding", now_s,
                                  SafetyEventKind.STALE_POLICY, age, timeout)  # fmt: skip
                return hold
            self.monitor.hold(name, None, now_s)
            self._source_heard[name] = command.stamp_s
            return command
        smoothed = self.channels[name].smoother.state
        return JointCommand(
            stamp_s=now_s,
            position_rad=smoothed.position_rad,
            velocity_rad_s=smoothed.velocity_rad_s,
            gripper_position_m=self.channels[name].gripper_target_m,
        )

    def step_teleop(self, now_s: float) -> None:
        """The teleop pipeline of every arm (filter, IK, Ruckig); commands land in each
        channel's ``smoother.state``. With ``stagger_input`` one arm per tick, in turn,
        filters its newly arrived poses."""
        turn = self._arm_names[self.ticks % len(self._arm_names)]
        for name, channel in self.channels.items():
            channel.step(now_s, take_input=not self.stagger_input or name == turn)
            if channel.stale_events != self._stale_seen[name]:
                self._stale_seen[name] = channel.stale_events
                last = channel.filter.last_accepted_stamp_s or 0.0
                self.monitor.hold(name, f"operator input stale for {(now_s - last) * 1e3:.0f} ms "
                                  f"(limit {channel.stale_input_s * 1e3:.0f} ms): stopping, holding until it resumes",
                                  now_s, SafetyEventKind.STALE_INPUT, now_s - last, channel.stale_input_s)
            elif channel.state is TeleopState.TRACKING and name not in self.sources:
                self.monitor.hold(name, None, now_s)

    def run(self, duration_s: float | None = None, stop: threading.Event | None = None) -> None:
        """Tick at the fixed rate until ``duration_s`` has passed or ``stop`` is set.

        Deadlines are absolute (start + k * period), so jitter does not accumulate; after a
        stall the loop skips the deadlines it missed instead of bursting to catch up.
        """
        if not self._started:
            self.start()
        self._thread = threading.current_thread()
        self._running = True
        try:
            self._run(duration_s, stop)
        finally:
            self._running = False
            while self._pending:  # nobody will serve these now
                fn, future = self._pending.popleft()
                future.set_exception(RuntimeError("the control loop stopped"))

    def _run(self, duration_s: float | None, stop: threading.Event | None) -> None:
        t0 = self.clock.now()
        deadline = t0
        end = None if duration_s is None else t0 + duration_s
        while stop is None or not stop.is_set():
            self.tick(self.clock.now())
            deadline += self.period_s
            now = self.clock.now()
            if now > deadline + self.period_s:
                skipped = int((now - deadline) / self.period_s)
                self.missed_deadlines += skipped
                deadline += skipped * self.period_s
                self._late = skipped
            if end is not None and deadline > end + 1e-9:
                break
            self.clock.sleep_until(deadline)

    # -- reporting -----------------------------------------------------------------------
    def statistics(self) -> LoopStatistics:
        periods = self._periods.values()
        computes = self._computes.values()
        elapsed = (self._last_start - self._first_start) if self._first_start is not None and self._last_start else 0.0

        def pct(a: np.ndarray, q: float) -> float:
            return float(np.percentile(a, q)) if a.size else float("nan")

        return LoopStatistics(
            ticks=self.ticks,
            rate_hz=(self.ticks - 1) / elapsed if elapsed > 0 else float("nan"),
            period_p50_s=pct(periods, 50),
            period_p99_s=pct(periods, 99),
            period_max_s=float(periods.max()) if periods.size else float("nan"),
            compute_p50_s=pct(computes, 50),
            compute_p99_s=pct(computes, 99),
            compute_max_s=float(computes.max()) if computes.size else float("nan"),
            overruns=self.overruns,
            missed_deadlines=self.missed_deadlines,
            window_rate_hz=periods.size / float(periods.sum()) if periods.size and periods.sum() > 0 else float("nan"),
        )

    def teleop_states(self) -> dict[str, TeleopState]:
        return {name: ch.state for name, ch in self.channels.items()}
