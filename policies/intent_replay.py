"""Intent replay: the non-learned baseline policy that repeats a recorded intent.

A robot with no trained Adaptor model (the default PIPER has no task scene to train one on)
can still run queued tasks through the whole assisted path — queue lease, ASSIST mode, chunk
executor, Ruckig and the safety monitor — with this policy: it brings the arm from where it
stands to the intent's first sample at a bounded joint speed, then plays the recorded
trajectory back at its recorded timing, as receding-horizon action chunks. It is the
replay baseline of the imitation-learning literature, not the Adaptor method: it cannot
adapt to a moved object. Its chunks have the same form as :class:`policies.policy.Policy`'s,
so a trained model replaces it by changing one line of ``service.yaml`` (``assist.policy``).

Each chunk starts ``execute_steps`` actions after the previous one (the executor runs that
many before it asks again), so the replay keeps the recorded timing although the measured
arm always trails its commands a little. It is held back by the measured state: a chunk
never starts more than ``max_lead`` actions ahead of the plan sample nearest to where the
arm is, so an arm slowed or held by the safety monitor is waited for, not left behind.
"""

from __future__ import annotations

import numpy as np

__all__ = ["IntentReplay"]


class IntentReplay:
    """``replay(state, intent, intent_times_s) -> (H, D)`` action chunks that repeat the intent.

    Args:
        horizon: actions per chunk (H).
        action_dt_s: time between actions [s] (the executor's ``action_dt_s``).
        approach_speed_rad_s: the fastest joint's speed on the way to the intent's start.
        min_approach_s: shortest approach (a smooth start even from nearby).
        execute_steps: actions the executor runs from each chunk before it asks again.
        max_lead: how far [actions] a chunk may start ahead of the measured arm's progress.
        lookahead: plan samples searched ahead of the last progress point.
        gripper_dims: indices of the state's gripper columns, left out of the progress
            measure: a gripper closed on an object stops at the object, never where its
            command is, so counting it would pin the progress to the sample at which the
            closing command passed the held opening (the replay would then loop there).
    """

    def __init__(self, horizon: int = 50, action_dt_s: float = 0.02, approach_speed_rad_s: float = 0.5,
                 min_approach_s: float = 0.5, execute_steps: int = 10, max_lead: int = 15,
                 lookahead: int = 25, gripper_dims: tuple[int, ...] = ()) -> None:  # fmt: skip
        if min(horizon, execute_steps, max_lead, lookahead) < 1 or action_dt_s <= 0 or approach_speed_rad_s <= 0:
            raise ValueError("horizon, action_dt_s, approach_speed_rad_s, execute_steps, max_lead and lookahead "
                             "must be positive")
        self.horizon = horizon
        self.action_dt_s = action_dt_s
        self.approach_speed_rad_s = approach_speed_rad_s
        self.min_approach_s = min_approach_s
        self.execute_steps = execute_steps
        self.max_lead = max_lead
        self.lookahead = lookahead
        self.gripper_dims = tuple(gripper_dims)
        self._key: tuple[int, tuple[int, ...], float] | None = None
        self._plan = np.zeros((0, 0))
        self._progress = 0  # plan sample nearest to the measured state
        self._cursor = -1  # plan index the last chunk started after (-1: no chunk yet)

    @property
    def plan(self) -> np.ndarray:
        """(N, D) the current plan: approach, then the intent resampled at ``action_dt_s``."""
        return self._plan

    def done(self, state: np.ndarray, tol: float = 0.02) -> bool:
        """Whether the state has reached the plan's last sample (max abs difference <= ``tol``)."""
        return len(self._plan) > 0 and float(np.abs(np.asarray(state) - self._plan[-1]).max()) <= tol

    def __call__(self, state: np.ndarray, intent: np.ndarray, intent_times_s: np.ndarray) -> np.ndarray:
        state = np.asarray(state, dtype=float)
        intent = np.asarray(intent, dtype=float)
        times = np.asarray(intent_times_s, dtype=float)
        if intent.ndim != 2 or intent.shape[1] != state.shape[0] or len(times) != len(intent) or len(intent) < 1:
            raise ValueError(f"intent {intent.shape} with {len(times)} times does not match a state of {state.shape}")
        if not (np.isfinite(intent).all() and np.isfinite(times).all() and np.isfinite(state).all()):
            raise ValueError("intent replay: non-finite state or intent")
        key = (id(intent), intent.shape, float(intent.sum()))
        if key != self._key:  # a new task: plan from where the arm stands
            self._key, self._plan, self._progress, self._cursor = key, self._make_plan(state, intent, times), 0, -1
        plan = self._plan
        window = plan[self._progress : self._progress + self.lookahead + 1]
        gap = np.abs(window - state)
        if self.gripper_dims:
            gap[:, list(self.gripper_dims)] = 0.0
        d = gap.max(axis=1)
        # where the arm is: the nearest sample; through a hold (many samples equally near) the
        # arm may be at any of them, so the lead counts from the furthest
        near = self._progress + int(np.argmin(d))
        far = self._progress + int(np.flatnonzero(d <= d.min() + 1e-4)[-1])
        self._progress = far  # the next search starts here: a hold never traps it
        on_time = 0 if self._cursor < 0 else self._cursor + self.execute_steps
        self._cursor = min(max(on_time, near), far + self.max_lead, len(plan) - 1)
        idx = np.minimum(np.arange(self._cursor + 1, self._cursor + 1 + self.horizon), len(plan) - 1)
        return plan[idx].copy()

    def _make_plan(self, state: np.ndarray, intent: np.ndarray, times: np.ndarray) -> np.ndarray:
        dt = self.action_dt_s
        gap = intent[0] - state
        approach_s = max(self.min_approach_s, float(np.abs(gap).max()) / self.approach_speed_rad_s)
        s = np.arange(1, int(np.ceil(approach_s / dt)) + 1) * dt / approach_s
        blend = (1.0 - np.cos(np.pi * np.clip(s, 0.0, 1.0))) / 2.0  # zero speed at both ends
        approach = state + blend[:, None] * gap
        t = times - times[0]
        if len(intent) > 1 and t[-1] > 0:
            grid = np.arange(0.0, t[-1] + 1e-9, dt)
            replay = np.stack([np.interp(grid, t, intent[:, d]) for d in range(intent.shape[1])], axis=1)
        else:
            replay = intent[-1:].copy()
        return np.vstack([state[None], approach, replay])
