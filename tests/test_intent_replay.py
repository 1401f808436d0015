"""The intent-replay baseline: approaches the intent's start at a bounded speed, then repeats
the recorded trajectory at its timing, and never runs ahead of an arm that lags."""

from __future__ import annotations

import numpy as np
import pytest

from policies.intent_replay import IntentReplay

DT = 0.02


def _intent(n: int = 101) -> tuple[np.ndarray, np.ndarray]:
    t = np.linspace(0.0, 2.0, n)
    traj = np.zeros((n, 14))
    traj[:, 0] = 0.4 * np.sin(np.pi * t / 2.0)  # 0 -> 0.4 rad and back over 2 s
    traj[:, 2] = 0.2 + 0.1 * t
    traj[:, 6] = np.clip(t - 1.0, 0.0, 1.0)  # gripper opens in the second second
    return traj, t


def _execute(policy: IntentReplay, state: np.ndarray, intent, times, steps: int, calls: int, lag: float = 1.0):
    """A tracker that reaches ``lag`` of the way to each action; ``steps`` actions per chunk."""
    visited = [state.copy()]
    for _ in range(calls):
        chunk = policy(state, intent, times)
        assert chunk.shape == (policy.horizon, 14)
        for action in chunk[:steps]:
            state = state + lag * (action - state)
            visited.append(state.copy())
    return state, np.array(visited)


def test_it_approaches_the_start_slowly_then_repeats_the_intent_to_its_end():
    intent, times = _intent()
    start = intent[0].copy()
    start[0] = -0.6  # 0.6 rad from the intent's start on joint 0
    policy = IntentReplay(horizon=50, action_dt_s=DT, approach_speed_rad_s=0.5)
    end, visited = _execute(policy, start, intent, times, steps=10, calls=40)
    speeds = np.abs(np.diff(visited, axis=0)).max(axis=1) / DT
    approach = visited[: int(1.2 / DT) + 1]  # 0.6 rad at 0.5 rad/s: 1.2 s
    assert speeds[: len(approach) - 1].max() <= 0.5 * np.pi / 2 + 1e-9  # cosine blend peaks at pi/2 x mean
    assert np.abs(approach[-1] - intent[0]).max() < 1e-9
    assert np.abs(end - intent[-1]).max() < 1e-9 and policy.done(end)
    # the replay part follows the recording: its joint-0 peak is the intent's, at 0.4 rad
    assert visited[:, 0].max() == pytest.approx(0.4, abs=1e-3)
    assert visited[-1, 6] == pytest.approx(1.0)


def test_a_lagging_arm_is_not_left_behind():
    intent, times = _intent()
    policy = IntentReplay(horizon=50, action_dt_s=DT, execute_steps=10, max_lead=15)
    start = intent[0].copy()
    start[0] = -0.5  # a 1 s approach, 50 actions
    state, _ = _execute(policy, start, intent, times, steps=10, calls=6, lag=0.01)  # held back hard
    chunk = policy(state, intent, times)
    plan = policy.plan
    at = int(np.argmin(np.abs(plan - state).max(axis=1)))  # where the arm is along the plan
    starts = int(np.argmin(np.abs(plan - chunk[0]).max(axis=1)))  # where the chunk starts
    assert at < 20 and starts <= at + 15 + 1  # 60 actions were asked for; it waits instead
    assert not policy.done(state)


def _grasp_intent(n: int = 151) -> tuple[np.ndarray, np.ndarray]:
    """Joint 0 moves all along; the gripper (column 6) closes from 1 to 0 between 1 and 1.5 s."""
    t = np.linspace(0.0, 3.0, n)
    traj = np.zeros((n, 14))
    traj[:, 0] = 0.3 * t
    traj[:, 6] = np.clip(1.0 - 2.0 * (t - 1.0), 0.0, 1.0)
    return traj, t


def _execute_holding(policy: IntentReplay, state: np.ndarray, intent, times, calls: int, held: float):
    """A perfect tracker whose gripper stops at ``held`` (it closes on an object)."""
    for _ in range(calls):
        for action in policy(state, intent, times)[:10]:
            state = action.copy()
            state[6] = max(action[6], held)
    return state


def test_a_gripper_held_open_by_an_object_does_not_stop_the_replay():
    intent, times = _grasp_intent()
    # Told which column is the gripper, it follows the joints through the grasp to the end.
    policy = IntentReplay(horizon=50, action_dt_s=DT, gripper_dims=(6, 13))
    end = _execute_holding(policy, intent[0].copy(), intent, times, calls=25, held=0.6)
    assert end[0] == pytest.approx(0.9, abs=1e-6) and end[6] == 0.6
    # Counting the gripper, every sample after the grasp is 0.6 away (the held gripper), so
    # the progress measure no longer sees the joints: the replay falls over 1 s behind.
    pinned = IntentReplay(horizon=50, action_dt_s=DT)
    stuck = _execute_holding(pinned, intent[0].copy(), intent, times, calls=25, held=0.6)
    assert stuck[0] < end[0] - 0.3


def test_a_new_intent_is_planned_from_where_the_arm_stands():
    intent, times = _intent()
    policy = IntentReplay(horizon=20, action_dt_s=DT)
    end, _ = _execute(policy, intent[0].copy(), intent, times, steps=10, calls=30)
    other = intent[::-1].copy()
    chunk = policy(end, other, times)
    assert np.abs(chunk[0] - end).max() < 0.02  # a smooth start from the arm's pose
    assert np.abs(policy.plan[-1] - other[-1]).max() < 1e-12


@pytest.mark.parametrize("bad", ["shape", "times", "nan"])
def test_a_malformed_intent_is_refused(bad):
    intent, times = _intent()
    state = intent[0].copy()
    if bad == "shape":
        intent = intent[:, :7]
    elif bad == "times":
        times = times[:-1]
    else:
        intent = intent.copy()
        intent[3, 2] = np.nan
    with pytest.raises(ValueError):
        IntentReplay()(state, intent, times)


def test_an_arm_that_trails_its_commands_still_replays_at_the_recorded_pace():
    intent, times = _intent()  # 2 s: 100 actions at 20 ms, after a 0.5 s approach (25)
    policy = IntentReplay(horizon=50, action_dt_s=DT, execute_steps=10)
    # each action is only 60 % reached before the next: the arm trails by a sample or two
    state, _ = _execute(policy, intent[0].copy(), intent, times, steps=10, calls=13, lag=0.6)
    assert np.abs(state - intent[-1]).max() < 0.01  # done on time: 13 chunks = 130 actions
