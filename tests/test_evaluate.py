"""Shared-autonomy evaluation: the simulated operator that starts each episode, the hand-over
to a policy inside the lock-step episode, the scoring, and ``adaptor eval``."""

from __future__ import annotations

import json

import numpy as np
import pytest

from controller.cli import main
from controller.evaluate import EvalConfig, evaluate
from policies.intent_tokens import _reduce
from policies.keyframes_kernels import drop_flattest
from sim.aloha_tasks import make_task
from sim.operator import OperatorProficiency
from sim.operator_expert import OperatorExpert
from sim.scripted_experts import EXPERTS, make_rig, run_episode

TASK = "transfer_cube"
SEED = 100_000


@pytest.fixture(scope="module")
def aloha(robots):
    return robots["aloha"]


def _run(aloha, expert, seed=SEED, takeover=None):  # noqa: ANN001, ANN202
    task = make_task(TASK)
    sim, arms = make_rig(task, aloha.description, aloha.arm_specs)
    return run_episode(task, expert, sim, arms, np.random.RandomState(seed), seed=seed, takeover=takeover)


@pytest.fixture(scope="module")
def scripted(aloha):
    return _run(aloha, EXPERTS[TASK]())


def test_the_simulated_operator_deviates_like_a_person_and_still_does_the_task(aloha, scripted):
    operated = _run(aloha, OperatorExpert(EXPERTS[TASK](), OperatorProficiency.expert(), seed=SEED))
    assert operated.success and scripted.success
    gap = np.abs(operated.action - scripted.action)[:, [0, 1, 2, 3, 4, 5, 7, 8, 9, 10, 11, 12]]
    assert gap.max() > 0.01  # late, shaky, drifting: not the scripted path
    assert np.median(gap) < 0.05  # but the same motion
    again = _run(aloha, OperatorExpert(EXPERTS[TASK](), OperatorProficiency.expert(), seed=SEED))
    np.testing.assert_array_equal(again.action, operated.action)  # a seed is a reproducible operator


def test_a_takeover_replaces_the_expert_from_its_first_action(aloha, scripted):
    seen = []

    def hold_after_50(step, qpos, executed):  # noqa: ANN001, ANN202
        if step < 50:
            return None
        seen.append((step, qpos.copy(), executed.copy()))
        return seen[0][2][-1]  # keep sending the last action the expert sent

    ep = _run(aloha, EXPERTS[TASK](), takeover=hold_after_50)
    np.testing.assert_array_equal(ep.action[:50], scripted.action[:50])
    assert np.all(ep.action[50:] == scripted.action[49])
    step, qpos, executed = seen[0]
    assert step == 50 and executed.shape == (50, 14) and qpos.shape == (14,)
    np.testing.assert_array_equal(executed, scripted.action[:50])
    assert not ep.success  # the cube was never reached


class _Replay:
    """A "policy" that plays a recorded action sequence chunk by chunk (from the hand-over)."""

    def __init__(self, actions: np.ndarray, start: int, replan: int, horizon: int = 50) -> None:
        self.actions, self.start, self.replan, self.horizon = actions, start, replan, horizon
        self.calls: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def __call__(self, state, intent, times):  # noqa: ANN001, ANN204
        k = self.start + len(self.calls) * self.replan
        self.calls.append((state, intent, times))
        chunk = self.actions[k : k + self.horizon]
        return np.concatenate([chunk, np.repeat(chunk[-1:], self.horizon - len(chunk), axis=0)])


def test_evaluation_scores_a_policy_that_finishes_the_task_and_one_that_does_not(aloha, scripted):
    cfg = EvalConfig(episodes=1, seed=SEED, handover_step=100, replan_steps=10)
    good = _Replay(scripted.action, 100, 10)
    result = evaluate(good, TASK, aloha.description, aloha.arm_specs, cfg)
    assert result.success_rate == 1.0 and result.episodes[0].max_reward == 4
    assert len(good.calls) == 30 == result.episodes[0].chunk_calls  # (400 - 100) / 10 re-plans
    state, intent, times = good.calls[0]
    assert state.shape == (14,) and intent.shape == (100, 14)
    np.testing.assert_allclose(np.diff(times), 0.02)
    assert np.abs(intent - scripted.action[:100]).max() > 0.005  # the operator's intent, not the script
    assert all(np.array_equal(c[1], intent) for c in good.calls)  # the intent stays the operator's part

    frozen = _Replay(np.repeat(scripted.action[99:100], 400, axis=0), 0, 10)
    result = evaluate(frozen, TASK, aloha.description, aloha.arm_specs, cfg)
    assert result.success_rate == 0.0
    summary = result.summary()
    assert summary["success_rate"] == 0.0 and summary["episodes"] == 1 and summary["handover_s"] == 2.0


def test_a_handover_pause_holds_the_arms_on_the_operators_last_command(aloha):
    """``handover_pause_steps``: the service's hand-over, where the arms come to rest on the
    operator's last command before the policy's first chunk, which then sees them settled."""
    seen = {}
    for pause in (0, 25):
        policy = _Replay(np.zeros((400, 14)), 0, 10)
        cfg = EvalConfig(episodes=1, seed=SEED, handover_step=100, handover_pause_steps=pause, replan_steps=10)
        result = evaluate(policy, TASK, aloha.description, aloha.arm_specs, cfg)
        assert result.episodes[0].chunk_calls == len(policy.calls) == int(np.ceil((300 - pause) / 10))
        state, intent, _ = policy.calls[0]
        assert intent.shape == (100, 14)  # the operator's part only, not the held commands
        joints = [*range(6), *range(7, 13)]
        seen[pause] = np.abs(state[joints] - intent[-1][joints]).max()  # arm vs the last command
    assert seen[25] < 0.01 < seen[0]  # at rest on it after 0.5 s; trailing it without a pause
    assert result.summary()["handover_pause_steps"] == 25


def test_a_handover_past_the_episode_end_is_refused(aloha):
    with pytest.raises(ValueError, match="handover_step"):
        evaluate(lambda *a: None, TASK, aloha.description, aloha.arm_specs, EvalConfig(handover_step=400))


def test_the_compiled_token_budget_reduction_matches_the_greedy_rule():
    rng = np.random.default_rng(0)
    for _ in range(200):
        n, m = int(rng.integers(3, 160)), int(rng.integers(2, 40))
        x = np.cumsum(rng.normal(size=(n, 14)), axis=0)
        keep = drop_flattest(x, m)
        assert keep[0] == 0 and keep[-1] == n - 1 and len(keep) == min(n, m)
        # the rule spelled out: delete the interior point nearest its neighbours' segment
        ref = list(range(n))
        while len(ref) > m:
            d = []
            for j in range(1, len(ref) - 1):
                a, p, b = x[ref[j - 1]], x[ref[j]], x[ref[j + 1]]
                s = np.clip(np.dot(p - a, b - a) / max(np.dot(b - a, b - a), 1e-300), 0.0, 1.0)
                d.append(np.linalg.norm(p - a - s * (b - a)))
            del ref[int(np.argmin(d)) + 1]
        np.testing.assert_array_equal(keep, ref)
        np.testing.assert_array_equal(_reduce(x, m), ref[:] if n > m else np.arange(n))


def test_adaptor_eval_writes_the_success_rate(tmp_path, aloha):
    from tests.test_training import TINY, _config, _episodes
    from policies.train import TrainConfig, train

    run = train(_episodes(), tmp_path / "run", model_config=TINY, dataset_config=_config(),
                config=TrainConfig(steps=2, batch_size=4, warmup_steps=1), progress=False)  # fmt: skip
    out = tmp_path / "eval.json"
    assert main(["eval", "--policy", str(run), "--episodes", "1", "--handover-step", "380", "--out", str(out)]) == 0
    result = json.loads(out.read_text())
    assert result["episodes"] == 1 and result["success_rate"] in (0.0, 1.0) and result["task"] == TASK
    assert result["chunk_ms_p50"] > 0
    assert main(["eval", "--policy", str(tmp_path / "missing"), "--episodes", "1", "--out", str(out)]) != 0
