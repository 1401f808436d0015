"""The chunk executor: receding-horizon execution, interpolation, temporal ensembling, and what
the loop does when the policy is late or fails. The policy here is a plain function of the
observation (what a trained model computes is the policy tests' business); the arms are the
simulated ALOHA arms driven by the real loop in lock-step."""

from __future__ import annotations

import time

import numpy as np
import pytest

from controller.chunk_executor import ChunkExecutor, Observation, layout_for
from controller.robot import build_runtime
from drivers import JointState
from safety import SafetyEventKind

H = 20
DT = 0.02


def _toward(target: np.ndarray, step_rad: float = 0.01):  # noqa: ANN202
    """A policy that plans H actions moving each arm's joints toward ``target`` (14-D)."""

    def policy(obs: Observation) -> np.ndarray:
        q = np.concatenate([np.r_[obs.states[a].position_rad, 0.08] for a in ("left", "right")])
        chunk = np.empty((H, q.size))
        for i in range(H):
            q = q + np.clip(target - q, -step_rad, step_rad)
            chunk[i] = q
        return chunk

    return policy


def _runtime(robots, service):  # noqa: ANN001, ANN202
    return build_runtime(service, robots["aloha"], realtime=False)


def _run(runtime, seconds: float) -> None:  # noqa: ANN001
    loop = runtime.loop
    deadline = loop.clock.now()
    for _ in range(int(seconds / loop.period_s)):
        loop.tick(loop.clock.now())
        deadline += loop.period_s
        loop.clock.sleep_until(deadline)


def _wait_planned(executor, n: int, timeout_s: float = 5.0) -> None:  # noqa: ANN001
    end = time.perf_counter() + timeout_s
    while executor.chunks_planned < n and time.perf_counter() < end:
        time.sleep(0.005)


def test_receding_horizon_drives_both_arms_to_the_policy_target(robots, service):
    runtime = _runtime(robots, service)
    try:
        loop = runtime.loop
        loop.start()
        home = np.concatenate([np.r_[loop.states[a].position_rad, 0.08] for a in ("left", "right")])
        target = home.copy()
        target[0] += 0.3  # left waist
        target[7] -= 0.3  # right waist
        executor = ChunkExecutor(_toward(target), layout_for(["left", "right"], 6), DT, execute_steps=5)
        for arm, source in executor.sources().items():
            loop.set_source(arm, source)
        # This policy plans from the measured joints, which trail the command by the servos'
        # tracking lag (a median 0.035 rad at 0.5 rad/s on the waist): each re-plan starts behind the last
        # command, so the arms get there at about a quarter of the planned speed. 5 s, lock-step;
        # the planner thread gets its turn between ticks.
        ticks = 250
        for _ in range(ticks):
            _run(runtime, DT)
            executor.wait_idle()
        assert loop.states["left"].position_rad[0] == pytest.approx(target[0], abs=0.02)
        assert loop.states["right"].position_rad[0] == pytest.approx(target[7], abs=0.02)
        assert executor.chunks_planned >= ticks * DT / (5 * DT) * 0.8  # re-planned every 5 actions
        assert executor.plan_errors == 0
    finally:
        runtime.close()


def test_interpolation_and_ensembling_between_chunks():
    layout = layout_for(["a"], 1, gripper=False)
    calls = []

    def policy(obs: Observation) -> np.ndarray:
        calls.append(obs.stamp_s)
        offset = 10.0 * len(calls)  # each chunk predicts a different constant level + a ramp
        return offset + np.arange(H, dtype=float)[:, None]

    ex = ChunkExecutor(policy, layout, DT, execute_steps=4, ensemble_m=0.5)
    state = JointState(0.0, np.zeros(1), np.zeros(1))
    ex.command("a", 0.0, state)
    ex.wait_idle()
    assert ex.action_at(0.01)[0] == pytest.approx(10.5)  # halfway between actions 0 and 1
    ex.command("a", 4 * DT, state)  # the executed part is used up: a second chunk is planned
    ex.wait_idle()
    a = ex.action_at(4 * DT)[0]
    w = np.exp(-0.5 * np.arange(2))
    assert a == pytest.approx((w[0] * (10 + 4) + w[1] * (20 + 0)) / w.sum())  # the oldest weighs most


def test_a_plan_sees_every_arm_in_the_same_tick():
    """The loop asks the arms in turn; a re-plan due at the first arm's call waits for the
    second's state of that tick instead of planning from its previous one."""
    seen: list[dict[str, float]] = []

    def policy(obs: Observation) -> np.ndarray:
        seen.append({arm: float(s.position_rad[0]) for arm, s in obs.states.items()})
        return np.zeros((H, 2))

    ex = ChunkExecutor(policy, layout_for(["left", "right"], 1, gripper=False), DT, execute_steps=4)
    for tick in range(13):  # each arm's state is its tick number
        for arm in ("left", "right"):
            ex.command(arm, tick * DT, JointState(tick * DT, np.array([float(tick)]), np.zeros(1)))
            ex.wait_idle()
    assert len(seen) == 4  # ticks 0, 4, 8, 12
    assert all(obs["left"] == obs["right"] for obs in seen), seen


def test_a_late_or_failing_policy_makes_the_arms_hold(robots, service):
    runtime = _runtime(robots, service)
    try:
        loop = runtime.loop
        loop.start()

        def broken(obs: Observation) -> np.ndarray:
            raise RuntimeError("model crashed")

        executor = ChunkExecutor(broken, layout_for(["left", "right"], 6), DT, execute_steps=5)
        for arm, source in executor.sources().items():
            loop.set_source(arm, source)
        q0 = loop.states["left"].position_rad.copy()
        for _ in range(30):
            _run(runtime, DT)
            executor.wait_idle()
        assert executor.plan_errors > 0 and "model crashed" in executor.last_error
        # held where it was (the gym-aloha servos sag ~0.01 rad under gravity when holding)
        np.testing.assert_allclose(loop.states["left"].position_rad, q0, atol=0.02)
        assert any(e.kind is SafetyEventKind.STALE_POLICY for e in runtime.monitor.events)
    finally:
        runtime.close()


def test_a_policy_gets_the_timeout_for_its_first_chunk_and_no_longer(robots, service):
    """A model call takes time: the arms hold quietly while the first chunk is computed (up to
    ``policy_timeout_s``), and a source that stays silent past it is reported as stale, with
    how long it was silent."""
    runtime = _runtime(robots, service)
    try:
        loop = runtime.loop
        loop.start()
        timeout = runtime.monitor.config.policy_timeout_s
        slow_start = _toward(np.zeros(14))
        calls = []

        def slow(obs: Observation) -> np.ndarray:
            calls.append(obs.stamp_s)
            if len(calls) == 1:  # the first call: lock-step time does not pass while it runs
                _run(runtime, 0.6 * timeout)
            return slow_start(obs)

        executor = ChunkExecutor(slow, layout_for(["left", "right"], 6), DT, execute_steps=5)
        for arm, source in executor.sources().items():
            loop.set_source(arm, source)
        for _ in range(20):
            _run(runtime, DT)
            executor.wait_idle()
        assert executor.chunks_planned >= 2
        assert not [e for e in runtime.monitor.events if e.kind is SafetyEventKind.STALE_POLICY]
        for arm in ("left", "right"):
            loop.set_source(arm, None)

        def silent(obs: Observation) -> np.ndarray:
            raise RuntimeError("never answers")

        executor = ChunkExecutor(silent, layout_for(["left", "right"], 6), DT, execute_steps=5)
        for arm, source in executor.sources().items():
            loop.set_source(arm, source)
        _run(runtime, 0.9 * timeout)
        assert not [e for e in runtime.monitor.events if e.kind is SafetyEventKind.STALE_POLICY]
        _run(runtime, 0.2 * timeout + 2 * DT)
        stale = [e for e in runtime.monitor.events if e.kind is SafetyEventKind.STALE_POLICY]
        assert {e.arm for e in stale} == {"left", "right"}
        assert all(timeout < e.value < timeout + 3 * DT and "since it took the arm" in e.detail for e in stale)
    finally:
        runtime.close()


def test_bad_arguments_are_refused():
    with pytest.raises(ValueError, match="execute_steps"):
        ChunkExecutor(lambda o: np.zeros((H, 1)), layout_for(["a"], 1, False), DT, execute_steps=0)
    ex = ChunkExecutor(lambda o: np.zeros(3), layout_for(["a"], 1, False), DT, execute_steps=2)
    ex.command("a", 0.0, JointState(0.0, np.zeros(1), np.zeros(1)))
    ex.wait_idle()
    assert ex.plan_errors == 1 and "shape" in ex.last_error


def test_an_arm_handed_back_holds_where_the_source_left_it(robots, service):
    """Handing an arm back to teleop (a task's end, the operator letting go) keeps it where the
    source left it, gripper included. It used to continue from teleop's stale smoother state and
    old gripper target: the arm moved on its own (the waist 17 mrad here), and a gripper could
    open on what it held."""
    runtime = _runtime(robots, service)
    try:
        loop = runtime.loop
        loop.start()
        home = {a: loop.states[a].position_rad.copy() for a in ("left", "right")}
        grip0 = loop.states["left"].gripper_position_m
        target = np.concatenate([np.r_[home[a], 0.0] for a in ("left", "right")])
        target[0] += 0.4  # left waist
        target[6] = target[13] = grip0 + 0.03  # both grippers opening by 3 cm

        def policy(obs: Observation) -> np.ndarray:
            return np.tile(target, (H, 1))

        executor = ChunkExecutor(policy, layout_for(["left", "right"], 6), DT, execute_steps=5)
        for arm, source in executor.sources().items():
            loop.set_source(arm, source)
        for _ in range(100):  # 2 s: there, and at rest
            _run(runtime, DT)
            executor.wait_idle()
        there = loop.states["left"].position_rad.copy()
        assert there[0] == pytest.approx(target[0], abs=0.02)
        grip_there = loop.states["left"].gripper_position_m
        assert grip_there == pytest.approx(target[6], abs=0.005)
        for arm in ("left", "right"):
            loop.set_source(arm, None)
        _run(runtime, 1.0)
        assert np.abs(loop.states["left"].position_rad - there).max() < 0.01
        assert loop.states["left"].gripper_position_m == pytest.approx(grip_there, abs=0.003)
    finally:
        runtime.close()


def test_the_planner_never_runs_at_the_loops_real_time_priority(fifo_granted):
    """The loop's tick starts the planner thread, and Linux threads inherit the scheduling of
    the thread that starts them: the policy would have run at the loop's SCHED_FIFO 50, taking a
    core from everything but the loop for each chunk. It runs as the thread that built the
    executor (here the test's, at the normal scheduler)."""
    import os
    import threading

    from drivers import JointState

    seen: list[tuple[int, int]] = []

    def policy(obs: Observation) -> np.ndarray:
        seen.append((os.sched_getscheduler(0), os.sched_getparam(0).sched_priority))
        return np.zeros((H, 2))

    built_as = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
    executor = ChunkExecutor(policy, layout_for(["a", "b"], 1, gripper=False), DT, execute_steps=4)
    caller: list[tuple[int, int]] = []

    def tick() -> None:  # a real-time loop's tick asking each arm's source
        if fifo_granted:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
        caller.append((os.sched_getscheduler(0), os.sched_getparam(0).sched_priority))
        state = JointState(1.0, np.zeros(1), np.zeros(1), np.zeros(1), 0.0, True)
        for source in executor.sources().values():
            source.command(1.0, state)

    t = threading.Thread(target=tick)
    t.start()
    t.join(5.0)
    executor.wait_idle(5.0)
    assert caller == [(os.SCHED_FIFO, 50) if fifo_granted else built_as]
    assert seen == [built_as] and built_as[0] != os.SCHED_FIFO
    assert executor.chunks_planned == 1
