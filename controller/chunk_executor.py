"""Assisted execution: a policy's action chunks turned into per-tick joint commands.

The contract between the controller and a policy (the Adaptor model, or a remote policy
server): given an observation, the policy returns a chunk of ``H`` future actions spaced
``action_dt_s`` apart (joint targets and gripper openings of every arm, in the robot's arm
order). The executor runs it receding-horizon, as ACT and pi0 deployments do:

* it executes ``execute_steps`` (n) of the H actions, then plans again from the newest
  observation; planning runs in a background thread while the rest of the current chunk
  is executed, so the control loop never waits for the model;
* optionally it blends overlapping chunks by temporal ensembling (ACT: the action for time t
  is the weighted mean of every chunk's prediction for t, weights ``exp(-m i)`` with i = 0 for
  the oldest prediction);
* between two actions it interpolates linearly, so a 50 Hz policy can drive a 200 Hz loop;
* when it has nothing valid for ``now`` (the first chunk is late, planning fell behind past
  the end of the chunk, the policy raised) it returns ``None`` and the loop holds the arm
  (the safety monitor's ``policy_timeout_s`` does the rest).

Each arm gets a :class:`ChunkSource` view for ``ControlLoop.set_source``.
"""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from drivers import JointCommand, JointState

__all__ = ["ArmSlice", "ChunkExecutor", "ChunkSource", "Observation", "layout_for"]

_log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Observation:
    """What the policy sees: the time and every arm's newest state (the caller adds images or
    language in ``extras``)."""

    stamp_s: float
    states: dict[str, JointState]
    extras: dict[str, object]


@dataclass(frozen=True)
class ArmSlice:
    """Where an arm's joints and gripper sit in an action vector."""

    joints: slice
    gripper: int | None


PolicyFn = Callable[[Observation], np.ndarray]
"""Observation -> (H, action_dim) chunk, action 0 being for the observation's time."""


@dataclass
class _Chunk:
    t0_s: float
    actions: np.ndarray  # (H, D)


class ChunkExecutor:
    """Receding-horizon execution of action chunks for a set of arms.

    Args:
        policy: observation -> chunk (see :data:`PolicyFn`); called from a worker thread.
        layout: arm name -> its slice of the action vector.
        action_dt_s: time between two actions of a chunk [s].
        execute_steps: actions executed before planning again (n <= H).
        ensemble_m: temporal-ensembling weight ``m`` (ACT uses 0.01 per step); ``None`` = off.
        observe: returns the extras (images, language) to add to each observation.
    """

    def __init__(
        self,
        policy: PolicyFn,
        layout: dict[str, ArmSlice],
        action_dt_s: float,
        *,
        execute_steps: int,
        ensemble_m: float | None = None,
        observe: Callable[[], dict[str, object]] | None = None,
    ) -> None:
        if execute_steps < 1:
            raise ValueError(f"execute_steps must be >= 1, got {execute_steps}")
        if action_dt_s <= 0:
            raise ValueError(f"action_dt_s must be > 0, got {action_dt_s}")
        self.policy = policy
        self.layout = layout
        self.action_dt_s = action_dt_s
        self.execute_steps = execute_steps
        self.ensemble_m = ensemble_m
        self.observe = observe
        self._lock = threading.Lock()
        self._chunks: list[_Chunk] = []
        self._states: dict[str, JointState] = {}
        self._state_tick_s: dict[str, float] = {}  # the tick each arm's newest state came with
        self._planning = False
        self._next_plan_s = -np.inf
        self._thread: threading.Thread | None = None
        # The planner thread is started from the loop's tick, and a Linux thread inherits the
        # scheduling of the thread that starts it: without this the policy's inference would run
        # at the loop's SCHED_FIFO priority, taking a core from everything but the loop for each
        # chunk (~25 ms of every 50 on a 2-core PC). It runs as the thread that built the
        # executor does (the task worker: the normal scheduler, or process_priority).
        self._plan_scheduling = (os.sched_getscheduler(0), os.sched_getparam(0))
        self.chunks_planned = 0
        self.plan_errors = 0
        self.last_error: str | None = None

    def sources(self) -> dict[str, ChunkSource]:
        """One command source per arm, for ``ControlLoop.set_source``."""
        return {arm: ChunkSource(self, arm) for arm in self.layout}

    # -- planning ------------------------------------------------------------------------------
    def _maybe_plan(self, now_s: float) -> None:
        """Start planning when the executed part of the newest chunk is used up (never twice),
        once every arm has given its state of this tick: the loop asks the arms in turn, and a
        plan started at the first arm's call would see the others one tick late. An arm the loop
        stops asking (disabled) therefore stops the planning, and the other arms hold."""
        with self._lock:
            if self._planning or now_s < self._next_plan_s:
                return
            if len(self._states) < len(self.layout) or any(t != now_s for t in self._state_tick_s.values()):
                return
            self._planning = True
            obs = Observation(now_s, dict(self._states), self.observe() if self.observe else {})
        self._thread = threading.Thread(target=self._plan, args=(obs,), name="chunk-planner", daemon=True)
        self._thread.start()

    def _plan(self, obs: Observation) -> None:
        policy, param = self._plan_scheduling
        if (os.sched_getscheduler(0), os.sched_getparam(0)) != (policy, param):
            os.sched_setscheduler(0, policy, param)  # lower than the loop's: always allowed
        try:
            actions = np.asarray(self.policy(obs), dtype=np.float64)
            if actions.ndim != 2 or actions.shape[0] < self.execute_steps:
                raise ValueError(f"policy returned shape {actions.shape}; expected (H >= {self.execute_steps}, D)")
            with self._lock:
                self._chunks.append(_Chunk(obs.stamp_s, actions))
                horizon = actions.shape[0] * self.action_dt_s
                # Chunks that no longer cover anything ahead are dropped.
                self._chunks = [c for c in self._chunks if c.t0_s + c.actions.shape[0] * self.action_dt_s > obs.stamp_s]
                if self.ensemble_m is None:
                    self._chunks = self._chunks[-1:]
                self._next_plan_s = obs.stamp_s + min(self.execute_steps * self.action_dt_s, horizon)
                self.chunks_planned += 1
        except Exception as err:  # noqa: BLE001 - a failing policy makes the arms hold, it never kills the loop
            with self._lock:
                self.plan_errors += 1
                self.last_error = f"{type(err).__name__}: {err}"
                self._next_plan_s = obs.stamp_s + self.action_dt_s
            _log.error("policy failed: %s", self.last_error)
        finally:
            with self._lock:
                self._planning = False

    def wait_idle(self, timeout_s: float = 5.0) -> None:
        """Wait for a planning call in flight (tests, shutdown)."""
        thread = self._thread
        if thread is not None:
            thread.join(timeout_s)

    # -- execution -----------------------------------------------------------------------------
    def action_at(self, t_s: float) -> np.ndarray | None:
        """The (interpolated, ensembled) action for time ``t_s``, or None if no chunk covers it."""
        with self._lock:
            chunks = list(self._chunks)
        values, weights = [], []
        for i, chunk in enumerate(chunks):  # oldest first: ACT gives the oldest the largest weight
            x = (t_s - chunk.t0_s) / self.action_dt_s
            h = chunk.actions.shape[0]
            if x < 0.0 or x > h - 1:
                continue
            k = min(int(x), h - 2) if h > 1 else 0
            frac = x - k if h > 1 else 0.0
            a = chunk.actions[k] if h == 1 else (1.0 - frac) * chunk.actions[k] + frac * chunk.actions[k + 1]
            values.append(a)
            weights.append(1.0 if self.ensemble_m is None else float(np.exp(-self.ensemble_m * len(weights))))
        if not values:
            return None
        if self.ensemble_m is None:
            return values[-1]
        w = np.asarray(weights)
        return np.tensordot(w / w.sum(), np.asarray(values), axes=1)

    def command(self, arm: str, now_s: float, state: JointState) -> JointCommand | None:
        with self._lock:
            self._states[arm] = state
            self._state_tick_s[arm] = now_s
        self._maybe_plan(now_s)
        action = self.action_at(now_s)
        if action is None:
            return None
        # A non-finite action is passed on as it is: the safety monitor holds the arm and says why.
        sl = self.layout[arm]
        q = action[sl.joints]
        gripper = float(action[sl.gripper]) if sl.gripper is not None else None
        return JointCommand(now_s, q, np.zeros_like(q), gripper)


class ChunkSource:
    """One arm's view of a :class:`ChunkExecutor` (a ``controller.loop.CommandSource``)."""

    def __init__(self, executor: ChunkExecutor, arm: str) -> None:
        self.executor = executor
        self.arm = arm

    def command(self, now_s: float, state: JointState) -> JointCommand | None:
        return self.executor.command(self.arm, now_s, state)


def layout_for(arm_names: Sequence[str], n_joints: int, gripper: bool = True) -> dict[str, ArmSlice]:
    """The ALOHA action layout: per arm its joints then its gripper, arms in order."""
    out, i = {}, 0
    for arm in arm_names:
        out[arm] = ArmSlice(slice(i, i + n_joints), i + n_joints if gripper else None)
        i += n_joints + (1 if gripper else 0)
    return out
