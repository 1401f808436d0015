"""The last gate before every driver: turns each tick's requested joint commands into safe ones.

Per tick (:meth:`SafetyMonitor.check`), for the whole robot:

1. **Watchdogs and device reports** — arm feedback older than ``feedback_timeout_s`` or too much
   of it missing, a measured joint outside its range by more than
   ``feedback_position_tolerance_rad`` (never believed: no stream is anchored on it), a driver
   error, a device-reported fault (:class:`drivers.DeviceFault`), a loop overrun streak or an
   explicit e-stop request raise a latched :class:`~safety.events.Fault` with its stop category
   (table in the README, "Safety").
2. **Stops** — while a fault calls for PROTECTIVE_STOP or ESTOP, every arm's command is the
   jerk-limited fastest stop from its last command (:meth:`JointLimitFilter.stop_step`), then a
   hold; an ESTOP then asks the loop to disable the arms through their drivers.
3. **Command checks** — otherwise each request passes through the arm's
   :class:`~safety.limits.JointLimitFilter` (position with margin, velocity, acceleration, jerk,
   so also the step per tick), with a speed scale that is the minimum of: the engagement ramp,
   the singularity band, the proximity band (between the arms and within each), and the
   workspace box. A request that fails is *replaced* by the nearest safe command, never passed
   on and never dropped; a non-finite request, a stale operator or a stale policy makes that
   arm hold.

What comes out of :meth:`check` is what the drivers send; nothing reaches a bus around it.
"""

from __future__ import annotations

import math
from collections import Counter, deque
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np

from drivers import AdaptorError, ArmSpec, DeviceFault, FaultSeverity, JointCommand, JointState

from .config import SafetyConfig
from .events import Fault, FaultBook, ResetRefused, SafetyEvent, SafetyEventKind, StopCategory
from .limits import FilterReason, JointLimitFilter
from .limits_kernels import lookahead_rest

__all__ = ["ArmSafety", "EngagementRefused", "ImplausibleFeedback", "SafetyMonitor", "SafetyStatus", "ScaleProvider"]

_EPISODE_RELEASE_S = 0.1
"""How long a condition must stay off before its episode ends and a new start is a new event."""
_BRAKING_SAMPLES = 6
"""Configurations along a braking path the workspace check judges (each one forward kinematics)."""
_BRAKING_TICKS = 400
"""The longest braking path followed [ticks] (2 s at 200 Hz; a PIPER stops from 3 rad/s in 0.8 s)."""
_SEVERITY = {FaultSeverity.PROTECTIVE: StopCategory.PROTECTIVE_STOP, FaultSeverity.EMERGENCY: StopCategory.ESTOP}
_REASON_KIND = (
    (FilterReason.POSITION, SafetyEventKind.POSITION_LIMIT),
    (FilterReason.VELOCITY, SafetyEventKind.VELOCITY_LIMIT),
    (FilterReason.ACCELERATION, SafetyEventKind.ACCELERATION_LIMIT),
    (FilterReason.JERK, SafetyEventKind.JERK_LIMIT),
)


class EngagementRefused(RuntimeError):
    """Engaging was refused: the command is too far from the measured arm (``engage.action: refuse``)."""


class ImplausibleFeedback(AdaptorError, RuntimeError):
    """A measured joint lies outside its range by more than ``feedback_position_tolerance_rad``:
    no command stream may start from it (the emergency stop is latched too)."""


class ScaleProvider(Protocol):
    """A check that slows or halts motion (singularity, proximity, workspace).

    ``scales`` gets every arm's current command and requested next command and returns, per
    arm it has an opinion on, ``(scale in [0, 1], kind, value, limit, detail)``. A provider with
    a true ``cartesian_only`` attribute is asked only about arms driven by Cartesian commands
    (teleop's IK), not about arms a joint-space source drives (:meth:`SafetyMonitor.set_joint_space`).
    One with a true ``uses_step`` attribute also gets ``q_step``, each arm's configuration after
    this tick's step towards its request, before braking (``q_next`` is where braking ends), and
    ``braking_path(arm)``, configurations (k, n) sampled along the path braking from that step
    takes (computed when asked: it costs a braking simulation).
    """

    def scales(
        self, q_now: Mapping[str, np.ndarray], q_next: Mapping[str, np.ndarray]
    ) -> dict[str, tuple[float, SafetyEventKind, float, float, str]]: ...


@dataclass(frozen=True)
class ArmSafety:
    """One arm's view in :class:`SafetyStatus`."""

    holding: bool
    at_rest: bool
    speed_scale: float
    limited: bool
    disabled: bool


@dataclass(frozen=True)
class SafetyStatus:
    """Everything a user needs to know why the robot does what it does.

    Attributes:
        category: the strongest reaction in force (NONE when running freely).
        faults: every latched fault: cause, measured value, limit, time, still present or not.
        arms: per arm view.
        resettable: a reset would succeed now (faults latched, none still present).
    """

    category: StopCategory
    faults: tuple[Fault, ...]
    arms: dict[str, ArmSafety]
    resettable: bool

    def describe(self) -> list[str]:
        """One line per fault, for logs and the CLI."""
        return [
            f"{f.category.name} {f.code}: {f.event.detail} (value {f.event.value:.4g}, limit {f.event.limit:.4g}, "
            f"t={f.event.stamp_s:.3f} s, {'present' if f.active else 'cleared, reset to resume'})"
            for f in self.faults
        ]


class SafetyMonitor:
    """The robot's safety monitor.

    Args:
        specs: arm name -> spec (limits).
        dt_s: control period [s].
        config: the robot's ``safety`` section.
        scale_providers: singularity / proximity / workspace checks (see :class:`ScaleProvider`).
        dump_dir: where the event ring buffer is written when a fault latches.
    """

    def __init__(
        self,
        specs: dict[str, ArmSpec],
        dt_s: float,
        config: SafetyConfig | None = None,
        *,
        scale_providers: tuple[ScaleProvider, ...] = (),
        dump_dir: str | Path | None = None,
    ) -> None:
        self.specs = specs
        self.dt_s = dt_s
        self.config = config or SafetyConfig()
        self.book = FaultBook(self.config.event_history, dump_dir)
        self.filters = {
            name: JointLimitFilter(spec.limits, dt_s, position_margin_rad=self.config.position_margin_rad)
            for name, spec in specs.items()
        }
        self.scale_providers = scale_providers
        self.joint_space: set[str] = set()
        """Arms whose commands come from a joint-space source (an assisted policy), not IK."""
        self._gripper: dict[str, float | None] = {name: None for name in specs}
        self._hold: dict[str, str | None] = {name: None for name in specs}  # reason the arm holds
        self._ramp_until: dict[str, float] = {name: -math.inf for name in specs}
        self._ramp_start: dict[str, float] = {name: -math.inf for name in specs}
        self._scale: dict[str, float] = {name: 1.0 for name in specs}
        self._max_step = {name: spec.limits.velocity_max_rad_s * dt_s for name, spec in specs.items()}
        self._path_buf = {name: np.empty((_BRAKING_TICKS, spec.n_joints)) for name, spec in specs.items()}
        tol = self.config.feedback_position_tolerance_rad
        self._believable = {name: (spec.limits.position_min_rad - tol, spec.limits.position_max_rad + tol)
                            for name, spec in specs.items()}  # fmt: skip
        self._limited: dict[str, bool] = {name: False for name in specs}
        self._episodes: dict[tuple[str, SafetyEventKind], float] = {}  # -> when last on [s]
        self._warned: dict[str, set[str]] = {name: set() for name in specs}
        self._disabled: set[str] = set()
        self._estop_request: str | None = None
        window = max(1, round(self.config.feedback_window_s / dt_s))
        self._fresh: dict[str, deque[float]] = {name: deque(maxlen=window) for name in specs}
        self._stamp_seen: dict[str, float] = {name: -math.inf for name in specs}
        self._updates_seen: dict[str, int] = {name: -1 for name in specs}
        self._watch_from: dict[str, float] = {name: -math.inf for name in specs}
        rate = self.config.feedback_rate_hz or 1.0 / dt_s
        self._expected_per_tick = min(1.0, rate * dt_s)  # a tick sees at most one new state...
        self._expected_updates_per_tick = rate * dt_s  # ...but a driver's counter sees them all
        self._missed_streak = 0
        self._driver_errors: dict[tuple[str, str], str] = {}
        self.ticks = 0
        self._warm_up()

    def _warm_up(self) -> None:
        """Compile/load the look-ahead kernel now, for a command's read-only positions and a
        writable array (numba specialises on both), not in the first tick. (The filters warm
        up the braking-path kernel themselves.)"""
        for arm, f in self.filters.items():
            frozen = f.q_rad
            frozen.flags.writeable = False
            self._lookahead(arm, f.q_rad, frozen)
            self._lookahead(arm, f.q_rad, f.q_rad)

    # -- compatibility views ---------------------------------------------------------------
    @property
    def events(self) -> deque[SafetyEvent]:
        """The ring buffer of recent events (the fault book's)."""
        return self.book.events

    @property
    def counts(self) -> Counter[SafetyEventKind]:
        """Events recorded so far, by kind."""
        return self.book.counts

    # -- anchoring -------------------------------------------------------------------------
    def reset(self, arm: str, measured: JointState, now_s: float | None = None) -> None:
        """Continue the command stream from the measured state (at rest) — on connect, enable, reset.

        ``now_s``: when the watchdogs start judging this arm's feedback (its age counts from
        the later of this and the state's stamp); default: the state's stamp.

        Raises:
            ImplausibleFeedback: a joint reads outside its range by more than the tolerance
                (nothing is anchored; the emergency stop latches).
        """
        anchor = self._anchor(arm, measured, measured.stamp_s if now_s is None else now_s)
        self._watch_from[arm] = measured.stamp_s if now_s is None else now_s
        self._fresh[arm].clear()
        self._updates_seen[arm] = -1
        self.filters[arm].reset(anchor)
        self._gripper[arm] = measured.gripper_position_m
        self._disabled.discard(arm)

    def record(self, event: SafetyEvent) -> None:
        """Log an event detected elsewhere."""
        self.book.record(event)

    # -- inputs from the loop ----------------------------------------------------------------
    def hold(self, arm: str, reason: str | None, now_s: float, kind: SafetyEventKind = SafetyEventKind.STALE_INPUT,
             value: float = 0.0, limit: float = 0.0) -> None:
        """Make ``arm`` stop and hold (``reason``) or release it (``None``): a stale operator or
        policy. The arm decelerates within its limits and holds with power; nothing latches."""
        if reason is not None and self._hold[arm] is None:
            self.book.record(SafetyEvent(now_s, arm, kind, -1, value, limit, reason, StopCategory.HOLD))
        self._hold[arm] = reason

    def deadline(self, missed: int, now_s: float) -> None:
        """The loop reports how many deadlines it missed before this tick (0: on time); a
        single stall of several periods counts as that many."""
        self._missed_streak = self._missed_streak + int(missed) if missed else 0

    def driver_error(self, arm: str, error: Exception | None, operation: str = "read") -> None:
        """The loop reports whether the arm's last ``operation`` (``read``, ``write``) raised
        (``None``: it worked). Either one raising is an emergency stop."""
        key = (arm, operation)
        if error is None:
            self._driver_errors.pop(key, None)
        else:
            self._driver_errors[key] = f"{operation} failed: {type(error).__name__}: {error}"

    def request_estop(self, reason: str) -> None:
        """An explicit emergency stop (operator button, service call); latched until reset."""
        self._estop_request = reason

    def engage(self, arm: str, measured: JointState, now_s: float, target_rad: np.ndarray | None = None) -> bool:
        """The engagement guard: call before teleop or assisted execution takes over ``arm``.

        Compares the command stream (or ``target_rad``, an assisted source's first target)
        with the measured joints. Within ``engage.max_mismatch_rad`` nothing happens. Beyond
        it, with ``action: ramp`` the stream restarts at the measured state and the speed scale
        ramps from 0 to 1 over ``ramp_s`` (returns True: the caller must re-anchor its own
        pipeline on the measured state too); with ``action: refuse`` it raises.

        Raises:
            EngagementRefused: mismatch too large and ``action: refuse``; or the robot is stopped.
        """
        if self.book.category >= StopCategory.PROTECTIVE_STOP:
            raise EngagementRefused(f"arm {arm!r}: the robot is stopped ({self.book.category.name}); reset first")
        try:
            anchor = self._anchor(arm, measured, now_s)
        except ImplausibleFeedback as err:
            raise EngagementRefused(str(err)) from err
        cfg = self.config.engage
        reference = self.filters[arm].q_rad if target_rad is None else np.asarray(target_rad, dtype=float)
        diff = np.abs(reference - measured.position_rad)
        j = int(np.argmax(diff))
        mismatch = float(diff[j])
        if mismatch <= cfg.max_mismatch_rad:
            return False
        detail = (f"joint {j} commanded {reference[j]:.4f} rad vs measured {measured.position_rad[j]:.4f} rad: "
                  f"mismatch {mismatch:.4f} > {cfg.max_mismatch_rad:.4f} rad")  # fmt: skip
        if cfg.action == "refuse":
            self.book.record(SafetyEvent(now_s, arm, SafetyEventKind.ENGAGE_REFUSED, j, mismatch, cfg.max_mismatch_rad,
                                         detail + "; refused"))  # fmt: skip
            raise EngagementRefused(f"arm {arm!r}: {detail}; move the arm closer or use engage.action: ramp")
        self.book.record(SafetyEvent(now_s, arm, SafetyEventKind.ENGAGE_RAMP, j, mismatch, cfg.max_mismatch_rad,
                                     detail + f"; ramping over {cfg.ramp_s:g} s"))  # fmt: skip
        self.filters[arm].reset(anchor)
        self._ramp_start[arm] = now_s
        self._ramp_until[arm] = now_s + cfg.ramp_s
        return True

    def set_joint_space(self, arm: str, on: bool) -> None:
        """Mark ``arm`` as driven by joint-space commands (``on``) or by teleop's IK again.

        A joint-space source moves every joint within its limits whatever the Jacobian, so a
        check that guards an inverted Jacobian may leave it alone (a ``cartesian_only``
        provider: the singularity band with ``safety.singularity_joint_space: false``); the
        proximity, workspace and joint-limit checks always apply.
        """
        if on:
            self.joint_space.add(arm)
        else:
            self.joint_space.discard(arm)

    # -- the tick ----------------------------------------------------------------------------
    def check(
        self,
        states: Mapping[str, JointState],
        commands: Mapping[str, JointCommand],
        now_s: float,
        device_faults: Mapping[str, tuple[DeviceFault, ...]] | None = None,
    ) -> dict[str, JointCommand]:
        """Return the commands to send, one per arm in ``commands``: :meth:`observe`, then
        :meth:`limit`.

        Args:
            states: every arm's newest measured state.
            commands: the requested command of each arm that is to be written this tick.
            now_s: loop time [s], on the clock the states are stamped with.
            device_faults: what each device reports about itself (``Arm.device_faults()``).
        """
        self.observe(states, now_s, device_faults)
        return self.limit(commands, now_s)

    def observe(
        self,
        states: Mapping[str, JointState],
        now_s: float,
        device_faults: Mapping[str, tuple[DeviceFault, ...]] | None = None,
    ) -> None:
        """This tick's watchdogs, on what was read: feedback age and loss, readings out of
        range, device faults, driver errors, missed deadlines, an e-stop request. Call it once
        per tick before :meth:`limit`. The control loop calls it right after the reads, before
        teleop drains the operator's poses, so a new pose waits only for what depends on it."""
        self.ticks += 1
        book = self.book
        book.begin_tick()
        for arm, state in states.items():
            self._watch_feedback(arm, state, now_s)
            self._disbelief(arm, state, now_s)  # every tick; a stream is anchored on a reading only when asked
            for fault in (device_faults or {}).get(arm, ()):
                self._device_fault(arm, fault, now_s)
            for (err_arm, operation), detail in self._driver_errors.items():
                if err_arm == arm:
                    book.raise_fault(f"driver_error:{arm}:{operation}", SafetyEvent(
                        now_s, arm, SafetyEventKind.DRIVER_ERROR, -1, 1.0, 0.0, detail, StopCategory.ESTOP))
        if self._missed_streak >= self.config.max_missed_deadlines:
            book.raise_fault("loop_overrun", SafetyEvent(
                now_s, "", SafetyEventKind.LOOP_OVERRUN, -1, float(self._missed_streak), float(self.config.max_missed_deadlines),
                f"{self._missed_streak} control deadlines missed in a row", StopCategory.PROTECTIVE_STOP))
        if self._estop_request is not None:
            book.raise_fault("estop_request", SafetyEvent(
                now_s, "", SafetyEventKind.ESTOP_REQUEST, -1, 1.0, 0.0, self._estop_request, StopCategory.ESTOP))
            self._estop_request = None
        book.end_tick()

    def limit(self, commands: Mapping[str, JointCommand], now_s: float) -> dict[str, JointCommand]:
        """The commands to send, one per arm in ``commands`` (the requested command of each arm
        that is to be written this tick): the stop's next samples while a stop is latched, the
        checked commands otherwise. :meth:`observe` must have run this tick."""
        if self.book.category >= StopCategory.PROTECTIVE_STOP:
            return {arm: self._stop(arm, now_s) for arm in commands}
        return self._checked(commands, now_s)

    def _stop(self, arm: str, now_s: float) -> JointCommand:
        """The arm's next sample of the fastest stop within its limits (a hold once at rest)."""
        res = self.filters[arm].stop_step()
        return JointCommand(now_s, res.position_rad, res.velocity_rad_s, self._gripper[arm])

    def _checked(self, commands: Mapping[str, JointCommand], now_s: float) -> dict[str, JointCommand]:
        q_now = {arm: f.q_rad for arm, f in self.filters.items()}  # every arm: the checks see the whole robot
        q_next: dict[str, np.ndarray] = {}
        q_step: dict[str, np.ndarray] = {}
        out: dict[str, JointCommand] = {}
        for arm, cmd in commands.items():
            if not cmd.is_finite():
                self._episode(arm, SafetyEventKind.NON_FINITE_COMMAND, True, now_s, -1, math.nan, 0.0,
                              "command contains NaN or Inf: holding")  # fmt: skip
                continue
            self._episode(arm, SafetyEventKind.NON_FINITE_COMMAND, False, now_s)
            if self._hold[arm] is None:
                q_next[arm], q_step[arm] = self._lookahead(arm, q_now[arm], cmd.position_rad)
        scales = {arm: self._ramp(arm, now_s) for arm in commands}
        if q_next:
            cartesian = {a: q for a, q in q_next.items() if a not in self.joint_space} if self.joint_space else q_next
            for provider in self.scale_providers:
                asked = cartesian if getattr(provider, "cartesian_only", False) else q_next
                if not asked:
                    continue
                found = provider.scales(q_now, asked, q_step, braking_path=lambda a: self._braking_samples(
                    a, q_now[a], q_step[a])) if getattr(provider, "uses_step", False) \
                    else provider.scales(q_now, asked)  # fmt: skip
                for arm, (scale, kind, value, limit, detail) in found.items():
                    if arm in scales:
                        slowed = scale < 1.0
                        self._episode(arm, kind, slowed, now_s, -1, value, limit, detail)
                        scales[arm] = min(scales[arm], scale)
        for arm, cmd in commands.items():
            f = self.filters[arm]
            self._scale[arm] = scales[arm]
            if arm not in q_next:  # non-finite, or holding
                out[arm] = self._stop(arm, now_s)
                continue
            res = f.step(cmd.position_rad, speed_scale=scales[arm])
            self._limited[arm] = res.limited
            if res.limited:
                self._limit_events(arm, cmd.position_rad, res.reasons, now_s, scales[arm])
            else:
                for _, kind in _REASON_KIND:
                    self._episode(arm, kind, False, now_s)
            gripper = self._clamp_gripper(arm, cmd.gripper_position_m)
            velocity = res.velocity_rad_s
            if not res.limited:
                # Passed through: keep the trajectory's own velocity as the feed-forward (the
                # exact derivative, where the filter's is a backward difference), within limits.
                vmax = self.specs[arm].limits.velocity_max_rad_s
                velocity = np.clip(cmd.velocity_rad_s, -vmax, vmax)
            out[arm] = JointCommand(now_s, res.position_rad, velocity, gripper)
        return out

    # -- helpers -----------------------------------------------------------------------------
    def _lookahead(self, arm: str, q_now: np.ndarray, q_request: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(rest, step): where the arm would come to rest if it took this tick's step towards
        the request and then braked, the configuration the singularity, proximity and workspace
        checks judge; and where that step alone takes it (the workspace check judges it too).

        Judging the far request itself (a policy's jump) would halt motion that is nowhere near
        a hazard; judging only the next step would start slowing too late to stop in the band.
        Per joint: one step towards the request at the speed the arm can have next tick (at
        most ``v_max``, at most ``|v| + a_max dt``), then the jerk-limited braking distance from
        that speed and acceleration (ramp the acceleration down, then ``v^2 / 2a + v a / 2j``).
        """
        lim = self.specs[arm].limits
        f = self.filters[arm]
        rest, step = np.empty_like(q_now), np.empty_like(q_now)
        lookahead_rest(q_now, q_request, f.v_rad_s, f.a_rad_s2, self._max_step[arm], lim.acceleration_max_rad_s2,
                       lim.jerk_max_rad_s3, self.dt_s, rest, step)  # fmt: skip
        return rest, step

    def _braking_samples(self, arm: str, q_now: np.ndarray, q_step: np.ndarray) -> np.ndarray:
        """(k <= 6, n): configurations along the path braking from this tick's step takes, its
        end included (each joint stops at its own time, so the tool's path can bulge beyond both
        ends: at a PIPER's workspace wall it rose 3-4 mm past its rest point). The step and the
        closed-form rest point are judged already."""
        f = self.filters[arm]
        lim = self.specs[arm].limits
        v_step = (q_step - q_now) / self.dt_s
        a_step = np.clip((v_step - f.v_rad_s) / self.dt_s, -lim.acceleration_max_rad_s2, lim.acceleration_max_rad_s2)
        buf = self._path_buf[arm]
        m = f.braking_path(q_step, v_step, a_step, buf)
        return buf[np.unique(np.linspace(0, m - 1, _BRAKING_SAMPLES).astype(np.int64))] if m > 0 else buf[:0]

    def _ramp(self, arm: str, now_s: float) -> float:
        if now_s >= self._ramp_until[arm]:
            return 1.0
        span = self._ramp_until[arm] - self._ramp_start[arm]
        return max(0.0, min(1.0, (now_s - self._ramp_start[arm]) / span)) if span > 0 else 1.0

    def _clamp_gripper(self, arm: str, value: float | None) -> float | None:
        grip = self.specs[arm].gripper
        if value is None or not math.isfinite(value):
            return self._gripper[arm]
        if grip is not None:
            value = grip.clamp(value)
        self._gripper[arm] = value
        return value

    def _limit_events(self, arm: str, requested: np.ndarray, reasons: np.ndarray, now_s: float, scale: float) -> None:
        lim = self.specs[arm].limits
        f = self.filters[arm]
        for bit, kind in _REASON_KIND:
            joints = np.flatnonzero(reasons & int(bit))
            if joints.size == 0:
                self._episode(arm, kind, False, now_s)
                continue
            j = int(joints[0])
            if kind is SafetyEventKind.POSITION_LIMIT:
                value, limit = float(requested[j]), float(lim.position_max_rad[j] if requested[j] > 0 else lim.position_min_rad[j])
                what = f"target {value:.4f} rad beyond the envelope (margin {self.config.position_margin_rad:g} rad)"
            elif kind is SafetyEventKind.VELOCITY_LIMIT:
                # From the position before this tick's step, q - v dt (after it, the difference
                # is what is left of the request, not its speed); the limit is the one in force
                # (lowered while a singularity, proximity or workspace check slows the arm).
                value = float((requested[j] - f.q_rad[j]) / self.dt_s + f.v_rad_s[j])
                limit = float(lim.velocity_max_rad_s[j] * scale)
                what = ("requested velocity, or what its acceleration would still add to it, over the limit"
                        + (f" (scaled by {scale:.2f})" if scale < 1.0 else ""))
            elif kind is SafetyEventKind.ACCELERATION_LIMIT:
                value, limit = float(f.a_rad_s2[j]), float(lim.acceleration_max_rad_s2[j])
                what = "requested acceleration over the limit"
            else:
                value, limit = math.nan, float(lim.jerk_max_rad_s3[j])
                what = "requested jerk over the limit"
            self._episode(arm, kind, True, now_s, j, value, limit, f"joint {j}: {what}; command limited")

    def _episode(self, arm: str, kind: SafetyEventKind, on: bool, now_s: float, joint: int = -1,
                 value: float = 0.0, limit: float = 0.0, detail: str = "") -> None:
        """Record an event when a condition starts (not every tick it lasts).

        An episode ends once the condition has stayed off for ``_EPISODE_RELEASE_S``: an arm held
        at a workspace wall or a band's edge is slowed on one tick and free on the next, and
        ending the episode on each free tick recorded one event per tick, pushing everything
        else out of the event ring."""
        key = (arm, kind)
        episodes = self._episodes
        if on:
            if key not in episodes:
                self.book.record(SafetyEvent(now_s, arm, kind, joint, value, limit, detail))
            episodes[key] = now_s
        elif key in episodes and now_s - episodes[key] > _EPISODE_RELEASE_S:
            del episodes[key]

    def _watch_feedback(self, arm: str, state: JointState, now_s: float) -> None:
        """Stale feedback, and the share of the expected feedback missing over the recent window.

        With a driver that counts its feedback updates (``JointState.updates``) the share is
        counted updates against the expected rate. Otherwise it is the share of ticks without a
        new state, which over-reports loss when the device's timer and the loop's run at the
        same rate: jitter then makes ticks see alternately none and two updates (one counted).
        """
        cfg = self.config
        age = now_s - max(state.stamp_s, self._watch_from[arm])
        if age > cfg.feedback_timeout_s:
            self.book.raise_fault(f"stale_feedback:{arm}", SafetyEvent(
                now_s, arm, SafetyEventKind.STALE_FEEDBACK, -1, age, cfg.feedback_timeout_s,
                f"newest feedback is {age * 1e3:.0f} ms old (limit {cfg.feedback_timeout_s * 1e3:.0f} ms)",
                StopCategory.ESTOP))
        fresh = self._fresh[arm]
        if state.updates >= 0:
            seen = self._updates_seen[arm]
            # the first tick after a reset, and a counter that restarted (a reconnect), count one
            fresh.append(1.0 if seen < 0 or state.updates < seen else float(state.updates - seen))
            self._updates_seen[arm] = state.updates
            expected = self._expected_updates_per_tick
        else:
            fresh.append(float(state.stamp_s != self._stamp_seen[arm]))
            expected = self._expected_per_tick
        self._stamp_seen[arm] = state.stamp_s
        if len(fresh) == fresh.maxlen:
            loss = 1.0 - sum(fresh) / (len(fresh) * expected)
            if loss > cfg.max_feedback_loss:
                self.book.raise_fault(f"feedback_loss:{arm}", SafetyEvent(
                    now_s, arm, SafetyEventKind.FEEDBACK_LOSS, -1, loss, cfg.max_feedback_loss,
                    f"{loss:.0%} of the expected feedback missing over {cfg.feedback_window_s:g} s",
                    StopCategory.ESTOP))

    def _anchor(self, arm: str, measured: JointState, now_s: float) -> np.ndarray:
        """Where a command stream may start from this reading: the measured joints clamped into
        their range (a stop can overshoot it a little, and a driver refuses any target outside
        it).

        Raises:
            ImplausibleFeedback: :meth:`_disbelief` rejects the reading (the message says why).
        """
        problem = self._disbelief(arm, measured, now_s)
        if problem is not None:
            raise ImplausibleFeedback(f"arm {arm!r}: {problem}")
        lim = self.specs[arm].limits
        return np.clip(measured.position_rad, lim.position_min_rad, lim.position_max_rad)

    def _disbelief(self, arm: str, measured: JointState, now_s: float) -> str | None:
        """Why this reading is not believed (None: every joint reads within its range plus the
        tolerance). A reading further out is no arm's position (a corrupted frame, a faulty
        encoder) or an arm moved past its limits by hand; either way it latches an emergency
        stop, whose commands come from the monitor's own last command, never from the reading."""
        q = measured.position_rad
        lo, hi = self._believable[arm]
        if (q >= lo).all() and (q <= hi).all():  # (NaN compares False)
            return None
        lim = self.specs[arm].limits
        tol = self.config.feedback_position_tolerance_rad
        j = int(np.argmax(~((q >= lo) & (q <= hi))))
        lo_j, hi_j = float(lim.position_min_rad[j]), float(lim.position_max_rad[j])
        excess = float(max(lo_j - q[j], q[j] - hi_j)) if math.isfinite(q[j]) else math.inf
        detail = (f"joint {j} reads {q[j]:.4f} rad, {excess:.4f} rad outside its range [{lo_j:.4f}, {hi_j:.4f}] "
                  f"(tolerance {tol:g} rad): a faulty reading, or an arm moved past its limits (move it back by hand)")
        self.book.raise_fault(f"feedback_out_of_range:{arm}", SafetyEvent(
            now_s, arm, SafetyEventKind.FEEDBACK_OUT_OF_RANGE, j, float(q[j]), tol, detail, StopCategory.ESTOP))
        return detail

    def _device_fault(self, arm: str, fault: DeviceFault, now_s: float) -> None:
        category = _SEVERITY.get(fault.severity)
        if category is None:  # a warning: report once per appearance
            if fault.code not in self._warned[arm]:
                self._warned[arm].add(fault.code)
                self.book.record(SafetyEvent(now_s, arm, SafetyEventKind.DEVICE_FAULT, fault.joint, 0.0, 0.0,
                                             f"{fault.code}: {fault.detail}"))  # fmt: skip
            return
        self.book.raise_fault(f"{fault.code}:{arm}", SafetyEvent(
            now_s, arm, SafetyEventKind.DEVICE_FAULT, fault.joint, 1.0, 0.0, f"{fault.code}: {fault.detail}", category))

    # -- after the tick ----------------------------------------------------------------------
    def should_disable(self, arm: str) -> bool:
        """ESTOP and this arm has come to rest: the loop disables it through its driver now."""
        return self.book.category is StopCategory.ESTOP and arm not in self._disabled and self.filters[arm].at_rest()

    def mark_disabled(self, arm: str, now_s: float) -> None:
        self._disabled.add(arm)
        self.book.record(SafetyEvent(now_s, arm, SafetyEventKind.STOPPED, -1, 0.0, 0.0,
                                     "at rest after the emergency stop: disabled", StopCategory.ESTOP))  # fmt: skip

    @property
    def disabled_arms(self) -> frozenset[str]:
        return frozenset(self._disabled)

    def reset_faults(self, now_s: float) -> list[Fault]:
        """Clear the latched faults (see :meth:`FaultBook.reset`); the loop then re-enables and re-anchors.

        Raises:
            ResetRefused: a cause is still present.
        """
        return self.book.reset(now_s)

    def status(self) -> SafetyStatus:
        faults = tuple(self.book.faults.values())
        arms = {
            arm: ArmSafety(
                holding=self._hold[arm] is not None or self.book.category >= StopCategory.PROTECTIVE_STOP,
                at_rest=f.at_rest(),
                speed_scale=self._scale[arm],
                limited=self._limited[arm],
                disabled=arm in self._disabled,
            )
            for arm, f in self.filters.items()
        }
        return SafetyStatus(self.book.category, faults, arms, bool(faults) and not any(f.active for f in faults))

