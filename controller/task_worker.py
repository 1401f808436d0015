"""Assisted execution of queued tasks: claim, run in ASSIST, keep the lease, report.

A robot service runs one :class:`TaskWorker`. It claims the oldest task for its robot from the
queue (the local SQLite file or the fleet's over zenoh), loads the task's intent (a recorded
intent id from the service's :class:`~controller.intent_store.IntentStore`), and hands every arm
to a :class:`~controller.chunk_executor.ChunkExecutor` whose policy is the Adaptor model
(in-process or a remote policy server). The executor's commands go through the same safety
monitor as teleop. While the task runs the worker renews its lease every ``heartbeat_s``; it
stops at once (arms handed back, holding) when the lease is lost, the operator cancels, the
safety monitor stops the robot, or ``max_task_s`` passes. Success is the task's check in
simulation (``success_check``), or the operator's confirmation on hardware
(``RobotService.confirm``); without either the task fails when its time is up.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from drivers import AdaptorError, JointState
from safety import EngagementRefused, StopCategory

from .chunk_executor import ChunkExecutor, Observation, layout_for
from .config import AssistConfig
from .task_queue import LeaseLost, Task, TaskQueueAPI, TaskQueueError

__all__ = ["AdaptorChunkPolicy", "TaskOutcome", "TaskWorker"]

_log = logging.getLogger(__name__)

ChunkFn = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
"""``policy(state, intent, intent_times_s) -> (H, D)`` in the ALOHA layout (normalised grippers)."""


class AdaptorChunkPolicy:
    """Adapts a 14-D ALOHA-layout policy (``policies.Policy`` or a remote one) to the executor:
    measured joints + normalised gripper in, joint targets + gripper openings [m] out.

    Args:
        policy: the chunk function.
        arms: arm order of the action vector.
        gripper_ranges_m: per arm (closed, open) opening [m], to (de)normalise the grippers.
    """

    def __init__(self, policy: ChunkFn, arms: list[str], gripper_ranges_m: dict[str, tuple[float, float]]) -> None:
        self.policy = policy
        self.arms = arms
        self.ranges = gripper_ranges_m
        self.intent = np.zeros((1, 0))
        self.intent_times_s = np.zeros(1)
        self.calls = 0

    def state(self, states: dict[str, JointState]) -> np.ndarray:
        row: list[float] = []
        for arm in self.arms:
            lo, hi = self.ranges[arm]
            s = states[arm]
            row += [*s.position_rad, (s.gripper_position_m - lo) / max(hi - lo, 1e-9)]
        return np.array(row)

    def __call__(self, obs: Observation) -> np.ndarray:
        self.calls += 1
        chunk = np.array(self.policy(self.state(obs.states), self.intent, self.intent_times_s), dtype=float)
        i = 0
        for arm in self.arms:
            n = obs.states[arm].position_rad.shape[0]
            lo, hi = self.ranges[arm]
            chunk[:, i + n] = lo + np.clip(chunk[:, i + n], 0.0, 1.0) * (hi - lo)
            i += n + 1
        return chunk


@dataclass(frozen=True)
class TaskOutcome:
    """How one task ended."""

    task_id: int
    success: bool
    reason: str
    seconds: float
    chunks: int


class _NothingToDo(Exception):
    """The task's outcome is known before it runs (its success check already passes)."""


class TaskWorker:
    """Claims and runs this robot's tasks (see the module docstring).

    Args:
        service: the robot service (its loop, intents and mode).
        queue: where tasks come from.
        policy: the chunk policy (``AdaptorChunkPolicy``).
        config: lease, heartbeat, re-planning and time limits.
        owner: this worker's name in the queue (default: ``<robot>@<pid>``).
        success_check: returns True once the task has succeeded (simulation); None on hardware.
        poll_s: how often an idle worker looks for a task.
    """

    def __init__(
        self, service: Any, queue: TaskQueueAPI, policy: AdaptorChunkPolicy, config: AssistConfig, *,
        owner: str | None = None, success_check: Callable[[], bool] | None = None, poll_s: float = 0.2,
        action_dt_s: float = 0.02,
    ) -> None:  # fmt: skip
        self.service = service
        self.queue = queue
        self.policy = policy
        self.config = config
        self.owner = owner or f"{service.name}@{os.getpid()}"
        self.success_check = success_check
        self.poll_s = poll_s
        self.action_dt_s = action_dt_s
        self.current: Task | None = None
        self.outcomes: list[TaskOutcome] = []
        self._confirm: bool | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self.run, name=f"adaptor-tasks-{self.owner}", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=timeout_s)

    def confirm(self, success: bool) -> None:
        """The operator's verdict on the running task (hardware has no success check)."""
        if self.current is None:
            raise AdaptorError("no task is running")
        self._confirm = success

    def run(self) -> None:
        """Claim and run tasks until :meth:`stop`."""
        while not self._stop.is_set():
            if self.service.mode.value != "idle":
                self._stop.wait(self.poll_s)
                continue
            try:
                task = self.queue.claim(self.owner, self.service.name, self.config.lease_s)
            except TaskQueueError as err:
                _log.warning("task queue: claim failed: %s", err)
                task = None
            if task is None:
                self._stop.wait(self.poll_s)
                continue
            outcome = self.execute(task)
            self.outcomes.append(outcome)

    def execute(self, task: Task) -> TaskOutcome:
        """Run one claimed task to its end and report it (unless the lease was lost)."""
        t0 = time.monotonic()
        self.current, self._confirm = task, None
        loop = self.service.loop
        executor: ChunkExecutor | None = None
        success, reason, report = False, "", True
        try:
            self.queue.start(task.id, self.owner)
            if self.success_check is not None and self.success_check():
                # A scene left as the last task ended it (scenes are not reset between tasks):
                # reporting a success would credit the policy with what it never did.
                raise _NothingToDo("the task's success check passed before the policy moved: the scene needs "
                                   "a reset (nothing was run)")  # fmt: skip
            intent = self._intent(task)
            self.policy.intent, self.policy.intent_times_s = intent
            arms = self.policy.arms
            n = loop.arms[arms[0]].spec.n_joints
            executor = ChunkExecutor(self.policy, layout_for(arms, n), self.action_dt_s,
                                     execute_steps=self.config.replan_steps, ensemble_m=self.config.ensemble_m)  # fmt: skip
            for arm, source in executor.sources().items():
                loop.set_source(arm, source)
            next_beat = time.monotonic() + self.config.heartbeat_s
            passing_since: float | None = None  # since when the success check has passed unbroken
            while True:
                if self._stop.is_set():
                    # Not a failure of the task: stop renewing the lease and report nothing, so
                    # the lease lapses (lease_s) and the queue gives the task to the next robot
                    # (or to this one when it is back), as after a crash but without the stop.
                    reason, report = "the service is shutting down: its lease is left to lapse", False
                    break
                if loop.monitor.book.category >= StopCategory.PROTECTIVE_STOP:
                    reason = f"safety stop: {', '.join(loop.monitor.book.faults)}"
                    break
                if self.success_check is not None:
                    now = time.monotonic()
                    passing_since = (passing_since or now) if self.success_check() else None
                    if passing_since is not None and now - passing_since >= self.config.success_hold_s:
                        success, reason = True, f"the task's success check passed for {self.config.success_hold_s:g} s"
                        break
                if self._confirm is not None:
                    success, reason = self._confirm, "confirmed by the operator"
                    break
                if time.monotonic() - t0 > self.config.max_task_s:
                    reason = f"no success within max_task_s = {self.config.max_task_s:g} s"
                    break
                if time.monotonic() >= next_beat:
                    beat = self.queue.heartbeat(task.id, self.owner, self.config.lease_s)
                    if not beat.lease_held:
                        reason, report = "the lease was lost", False
                        break
                    if beat.cancel_requested:
                        reason = "cancelled by the operator"
                        break
                    next_beat += self.config.heartbeat_s
                time.sleep(0.02)
        except LeaseLost as err:
            reason, report = f"the lease was lost: {err}", False
        except _NothingToDo as err:
            reason = str(err)
        except (AdaptorError, EngagementRefused, ValueError, KeyError, RuntimeError) as err:
            reason = f"{type(err).__name__}: {err}"
        finally:
            for arm in self.policy.arms:
                try:
                    loop.set_source(arm, None)  # hand back: the arm holds where it is
                except (RuntimeError, TimeoutError) as err:  # the loop has stopped
                    _log.warning("task %d: could not hand %s back: %s", task.id, arm, err)
            if executor is not None:
                # A policy call still in flight on the planner thread must end before the
                # process does: torch inside a daemon thread at interpreter exit aborts it.
                executor.wait_idle(5.0)
            self.current = None
        seconds = time.monotonic() - t0
        chunks = executor.chunks_planned if executor is not None else 0
        if report:
            try:
                self.queue.finish(task.id, self.owner, success, {"reason": reason, "seconds": seconds, "chunks": chunks,
                                                                 "robot": self.service.name})  # fmt: skip
            except TaskQueueError as err:
                _log.warning("task %d: could not report the outcome: %s", task.id, err)
        _log.info("task %d %s after %.1f s: %s", task.id, "succeeded" if success else "failed", seconds, reason)
        return TaskOutcome(task.id, success, reason, seconds, chunks)

    def _intent(self, task: Task) -> tuple[np.ndarray, np.ndarray]:
        """The task's intent as (trajectory (T, D), times (T,)): a recorded intent's id, or an
        inline ``{"trajectory": [[...]], "times_s": [...]}``."""
        spec = task.intent
        if isinstance(spec, dict) and "intent_id" in spec:
            spec = spec["intent_id"]
        if isinstance(spec, int):
            rec = self.service.intents.get(spec)
            return np.asarray(rec.joint_traj, dtype=float), np.asarray(rec.times_s, dtype=float) - rec.times_s[0]
        if isinstance(spec, dict) and "trajectory" in spec:
            traj = np.asarray(spec["trajectory"], dtype=float)
            times = np.asarray(spec.get("times_s", np.arange(len(traj)) * self.action_dt_s), dtype=float)
            return traj, times
        raise ValueError(f"task {task.id} has no usable intent ({spec!r}): give a recorded intent id")
