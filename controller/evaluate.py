"""Shared-autonomy evaluation on the simulated ALOHA tasks (``adaptor eval``).

One evaluation episode is one hand-over, as in the service: a simulated operator
(:class:`sim.operator_expert.OperatorExpert`: the scripted expert's waypoints with a person's
delay, tremor, drift and overshoot) tele-operates both arms from the start; at
``handover_step`` the operator lets go, and what the robot executed so far becomes the intent.
From then on the policy drives: every ``replan_steps`` ticks it is given the measured ALOHA
``qpos`` and the intent and returns an action chunk, whose first ``replan_steps`` actions are
executed (receding horizon). With ``handover_pause_steps`` the arms first hold the operator's
last command for that many ticks, as they do through the service while the task is claimed and
the first chunk inferred. An episode succeeds when the task reward reaches its maximum at any
tick (ACT's criterion).

Seeds start at ``seed`` (default 100,000: far from collection's 0, 1, 2, ...), and each draws
the object poses with gym-aloha's ``RandomState(seed)`` sampler, so evaluation episodes are
held out from the training episodes and the same command gives the same numbers.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from pydantic import Field

from drivers import ArmSpec, ConfigModel
from drivers.description import RobotDescription
from sim.aloha_tasks import make_task
from sim.operator import OperatorProficiency
from sim.operator_expert import OperatorExpert
from sim.scripted_experts import DT_S, EPISODE_STEPS, EXPERTS, make_rig, run_episode

__all__ = ["ChunkPolicy", "EvalConfig", "EvalEpisode", "EvalResult", "evaluate", "format_result"]

ChunkPolicy = Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]
"""``policy(state (14,), intent (K, 14), intent_times_s (K,)) -> chunk (H, 14)``: :class:`policies.Policy`."""


class EvalConfig(ConfigModel):
    """How an evaluation runs."""

    episodes: int = Field(50, ge=1)
    seed: int = Field(100_000, ge=0)
    """First seed; episode ``i`` uses ``seed + i``."""
    handover_step: int = Field(100, ge=1)
    """Ticks (at 50 Hz) the operator drives before the policy takes over."""
    handover_pause_steps: int = Field(0, ge=0)
    """Ticks the arms hold the operator's last command before the policy's first chunk. A
    hand-over through the service has such a pause (the task is claimed, the first chunk
    inferred) and the arms come to rest in it; 0 is the lock-step hand-over of ACT's setting."""
    replan_steps: int = Field(10, ge=1)
    """Actions of each chunk executed before the next chunk is asked for."""
    operator: OperatorProficiency = OperatorProficiency.expert()
    n_steps: int = Field(EPISODE_STEPS, ge=2)


@dataclass(frozen=True)
class EvalEpisode:
    """One evaluation episode: its seed, whether it succeeded, the best reward reached."""

    seed: int
    success: bool
    max_reward: int
    chunk_calls: int


@dataclass(frozen=True)
class EvalResult:
    """All episodes of one evaluation, and the policy's call times [s]."""

    task: str
    config: EvalConfig
    episodes: tuple[EvalEpisode, ...]
    chunk_times_s: tuple[float, ...] = field(repr=False)
    seconds: float

    @property
    def success_rate(self) -> float:
        return sum(e.success for e in self.episodes) / len(self.episodes)

    def summary(self) -> dict[str, float | int | str]:
        """The flat figures ``bench/results/eval_<task>.json`` holds."""
        ms = np.array(self.chunk_times_s) * 1e3 if self.chunk_times_s else np.array([np.nan])
        return {
            "task": self.task, "episodes": len(self.episodes), "success_rate": self.success_rate,
            "handover_step": self.config.handover_step, "handover_s": self.config.handover_step * DT_S,
            "handover_pause_steps": self.config.handover_pause_steps,
            "replan_steps": self.config.replan_steps, "first_seed": self.config.seed,
            "chunk_ms_p50": float(np.percentile(ms, 50)), "chunk_ms_p99": float(np.percentile(ms, 99)),
            "seconds": self.seconds,
        }  # fmt: skip


class _HandOver:
    """The ``takeover`` hook of one episode: records the operator's part, then asks the policy."""

    def __init__(self, policy: ChunkPolicy, config: EvalConfig) -> None:
        self.policy = policy
        self.config = config
        self.chunk: np.ndarray | None = None
        self.chunk_start = 0
        self.calls: list[float] = []

    def __call__(self, step: int, qpos: np.ndarray, executed: np.ndarray) -> np.ndarray | None:
        cfg = self.config
        if step < cfg.handover_step:
            return None  # the operator drives
        if step < cfg.handover_step + cfg.handover_pause_steps:
            return np.array(executed[cfg.handover_step - 1])  # the arms hold the operator's last command
        k = step - self.chunk_start
        if self.chunk is None or k >= min(cfg.replan_steps, len(self.chunk)):
            intent = np.array(executed[: cfg.handover_step])  # what the operator commanded
            t0 = time.perf_counter()
            self.chunk = np.asarray(self.policy(qpos, intent, np.arange(len(intent)) * DT_S))
            self.calls.append(time.perf_counter() - t0)
            self.chunk_start, k = step, 0
        return self.chunk[k]


def evaluate(
    policy: ChunkPolicy, task_name: str, description: RobotDescription, arm_specs: dict[str, ArmSpec],
    config: EvalConfig | None = None, progress: Callable[[EvalEpisode], None] | None = None,
) -> EvalResult:  # fmt: skip
    """Run ``config.episodes`` hand-over episodes of ``task_name`` with ``policy`` finishing each.

    Raises:
        KeyError: unknown task name.
        ValueError: a hand-over step at or past the episode's end.
    """
    cfg = config or EvalConfig()
    if cfg.handover_step >= cfg.n_steps:
        raise ValueError(f"handover_step {cfg.handover_step} leaves the policy nothing to do in {cfg.n_steps} steps")
    task = make_task(task_name)
    expert_cls = EXPERTS[task_name]
    results: list[EvalEpisode] = []
    times: list[float] = []
    t0 = time.perf_counter()
    for i in range(cfg.episodes):
        seed = cfg.seed + i
        sim, arms = make_rig(task, description, arm_specs)
        operator = OperatorExpert(expert_cls(), cfg.operator, seed=seed)
        hand = _HandOver(policy, cfg)

        ep = run_episode(task, operator, sim, arms, np.random.RandomState(seed), seed=seed, n_steps=cfg.n_steps,
                         takeover=hand)  # fmt: skip
        result = EvalEpisode(seed, ep.success, int(ep.reward.max()), len(hand.calls))
        results.append(result)
        times += hand.calls
        if progress is not None:
            progress(result)
    return EvalResult(task_name, cfg, tuple(results), tuple(times), time.perf_counter() - t0)


def format_result(result: EvalResult) -> str:
    """The summary table ``adaptor eval`` and ``adaptor demo`` print."""
    cfg = result.config
    s = result.summary()
    ok = sum(e.success for e in result.episodes)
    lines = [
        f"Assisted execution: {result.task}, {len(result.episodes)} episode(s), seeds {cfg.seed}..{cfg.seed + len(result.episodes) - 1}",
        f"  operator drives the first {cfg.handover_step * DT_S:.1f} s, "
        + (f"the arms hold for {cfg.handover_pause_steps * DT_S:.2f} s, " if cfg.handover_pause_steps else "")
        + f"then the policy (re-plans every {cfg.replan_steps} ticks)",
        f"  succeeded        {ok}/{len(result.episodes)}  (success_rate {result.success_rate:.2f})",
        f"  chunk latency    {s['chunk_ms_p50']:.1f} ms p50, {s['chunk_ms_p99']:.1f} ms p99 ({len(result.chunk_times_s)} chunks)",
        f"  wall time        {result.seconds:.1f} s (lock-step simulation)",
    ]  # fmt: skip
    return "\n".join(lines)
