"""What the service adds to a lock-step hand-over, one difference at a time (Transfer Cube).

    python bench/assist_ablation.py [--seeds 20] [--first-seed 100000] [--handover-step 40]

``bench/assist.py`` finds the shipped policy weaker through ``RobotService`` than in
``adaptor eval``'s lock-step hand-over. This script puts the service's differences into the
lock-step episode (deterministic, faster than real time) so each one's cost can be read off:

* the safety monitor's limit filter (``safety.JointLimitFilter`` at the loop's 50 Hz) between
  the commands and the arms, at the robot file's ViperX limits or at the earlier 30 rad/s² and
  600 rad/s³; with ``op`` also on the operator's part;
* temporal ensembling of overlapping chunks (``assist.ensemble_m``);
* a pause at the hand-over (the claim and the first inference: ~0.24 s through the service);
* the first actions of every chunk skipped (its inference time: ~60 ms, 3 actions);
* a command delay of whole ticks.

The operator's part is the scripted expert's own commands (``bench/assist.py`` plays the same
ones into the service). For every condition: successes, and the share of policy ticks whose
command the filter changed, and the 90th percentile of the change over all its ticks [rad].

Writes bench/results/assist_ablation.json: per condition ``<key>_success_rate``,
``<key>_clamped_share``; and seeds, handover_step, policy_jerk_rad_s3_p50 (the unfiltered
policy's commands: the largest joint's jerk per tick, median).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from controller.config import load_service_config  # noqa: E402
from drivers import JointLimits  # noqa: E402
from policies.policy import Policy  # noqa: E402
from safety.limits import JointLimitFilter  # noqa: E402
from sim.aloha_tasks import make_task  # noqa: E402
from sim.scripted_experts import DT_S, EXPERTS, make_rig, run_episode  # noqa: E402

SERVICE = ROOT / "config" / "aloha-sim.yaml"
JOINTS = {"left": slice(0, 6), "right": slice(7, 13)}
REPLAN_STEPS = 10


@dataclass(frozen=True)
class Condition:
    key: str
    label: str
    limits: str | None = None  # None: no filter; "robot": the robot file's; "legacy": 30 / 600
    filter_operator: bool = False
    ensemble_m: float | None = None
    pause_steps: int = 0
    skip_steps: int = 0
    delay_ticks: int = 0


CONDITIONS = (
    Condition("lockstep", "lock-step (adaptor eval's hand-over)"),
    Condition("skip3", "3 actions of each chunk skipped (60 ms inference)", skip_steps=3),
    Condition("legacy_filter", "limit filter at 30 rad/s², 600 rad/s³", limits="legacy"),
    Condition("legacy_filter_ens", "limit filter at 30 / 600, ensembling 0.01", limits="legacy", ensemble_m=0.01),
    Condition("filter", "limit filter at the robot's limits", limits="robot"),
    Condition("filter_ens", "limit filter at the robot's limits, ensembling 0.01", limits="robot", ensemble_m=0.01),
    Condition("service_like", "all: filter (operator too), ensembling, 0.24 s pause, skip 3, 1-tick delay",
              limits="robot", filter_operator=True, ensemble_m=0.01, pause_steps=12, skip_steps=3, delay_ticks=1),
)  # fmt: skip


class _Takeover:
    """``run_episode``'s takeover hook for one condition: the expert's commands, then the policy."""

    def __init__(self, cond: Condition, policy: Policy, demo: np.ndarray, handover: int,
                 limits: dict[str, JointLimits] | None) -> None:  # fmt: skip
        self.cond, self.policy, self.demo, self.handover = cond, policy, demo, handover
        self.filters = {a: JointLimitFilter(lim, DT_S) for a, lim in limits.items()} if limits else {}
        self.chunks: list[tuple[int, np.ndarray]] = []  # (step of action 0, actions)
        self.next_plan = handover + cond.pause_steps
        self.delayed: list[np.ndarray] = []
        self.clamped: list[float] = []  # per policy tick: the largest change the filter made [rad]

    def _policy_action(self, step: int, qpos: np.ndarray, executed: np.ndarray) -> np.ndarray:
        cond = self.cond
        if step >= self.next_plan:
            intent = np.array(executed[: self.handover])
            chunk = np.asarray(self.policy(qpos, intent, np.arange(len(intent)) * DT_S))
            # Action 0 is for the observation's time; inference makes the first ones past.
            self.chunks.append((step - cond.skip_steps, chunk))
            self.next_plan = step + REPLAN_STEPS
        live = [(s0, c) for s0, c in self.chunks if 0 <= step - s0 < len(c)]
        if cond.ensemble_m is None:
            s0, c = live[-1]
            return c[step - s0]
        w = np.exp(-cond.ensemble_m * np.arange(len(live)))  # ACT: the oldest weighs most
        return np.tensordot(w / w.sum(), np.array([c[step - s0] for s0, c in live]), axes=1)

    def __call__(self, step: int, qpos: np.ndarray, executed: np.ndarray) -> np.ndarray | None:
        cond, policy_phase = self.cond, step >= self.handover
        if not policy_phase and not (self.filters and cond.filter_operator):
            return None  # the expert drives, unfiltered
        if step < self.handover:
            action = self.demo[step].copy()
        elif step < self.handover + cond.pause_steps:
            action = np.array(executed[self.handover - 1])  # the arms hold the operator's last command
        else:
            action = self._policy_action(step, qpos, executed).copy()
        for arm, sl in JOINTS.items():
            f = self.filters.get(arm)
            if f is None:
                continue
            if not f.ready:
                f.reset(np.array(executed[step - 1])[sl] if step else action[sl])
            requested = action[sl].copy()
            f.step(requested)
            action[sl] = f.q_rad
            if step >= self.handover + cond.pause_steps:
                self.clamped.append(float(np.abs(requested - f.q_rad).max()))
        if policy_phase and cond.delay_ticks:
            self.delayed.append(action)
            return self.delayed.pop(0) if len(self.delayed) > cond.delay_ticks else np.array(executed[step - 1])
        return action


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--first-seed", type=int, default=100_000)
    parser.add_argument("--handover-step", type=int, default=40)
    parser.add_argument("--policy", default=str(ROOT / "policies" / "checkpoints" / "transfer_cube"))
    args = parser.parse_args()
    _, robot = load_service_config(SERVICE)
    policy = Policy.from_run(args.policy)
    task = make_task("transfer_cube")
    robot_limits = {a: robot.arm_specs[a].limits for a in JOINTS}
    legacy = {a: dataclasses.replace(lim, acceleration_max_rad_s2=np.full(lim.n_joints, 30.0),
                                     jerk_max_rad_s3=np.full(lim.n_joints, 600.0))
              for a, lim in robot_limits.items()}  # fmt: skip
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    demos = {}
    for seed in seeds:
        sim, arms = make_rig(task, robot.description, robot.arm_specs)
        demos[seed] = run_episode(task, EXPERTS["transfer_cube"](), sim, arms, np.random.RandomState(seed), seed=seed)
    res: dict[str, object] = {"seeds": args.seeds, "first_seed": args.first_seed, "handover_step": args.handover_step}
    print(f"Transfer Cube, lock-step, hand-over at step {args.handover_step}, seeds {seeds[0]}..{seeds[-1]}, "
          f"robot limits: {robot_limits['left'].acceleration_max_rad_s2[0]:g} rad/s², "
          f"{robot_limits['left'].jerk_max_rad_s3[0]:g} rad/s³")
    print(f"{'condition':<76} {'succeeded':>9} {'clamped':>8} {'p90 rad':>8}")
    jerks: list[float] = []
    for cond in CONDITIONS:
        ok, clamped = 0, []
        for seed in seeds:
            limits = {"robot": robot_limits, "legacy": legacy, None: None}[cond.limits]
            hook = _Takeover(cond, policy, demos[seed].action, args.handover_step, limits)
            sim, arms = make_rig(task, robot.description, robot.arm_specs)
            ep = run_episode(task, EXPERTS["transfer_cube"](), sim, arms, np.random.RandomState(seed), seed=seed,
                             takeover=hook)  # fmt: skip
            ok += ep.success
            clamped += hook.clamped
            if cond.key == "lockstep":  # how jerky the policy's own commands are
                q = ep.action[args.handover_step:, np.r_[JOINTS["left"], JOINTS["right"]]]
                jerks += list(np.abs(np.diff(q, 3, axis=0)).max(axis=1) / DT_S**3)
        c = np.array(clamped) if clamped else np.zeros(1)
        share = float(np.mean(c > 1e-9)) if clamped else float("nan")  # nan: no filter
        res[f"{cond.key}_success_rate"] = ok / args.seeds
        res[f"{cond.key}_clamped_share"] = share
        print(f"{cond.label:<76} {ok:>5}/{args.seeds:<3} {share:>8.2f} {np.percentile(c, 90):>8.4f}", flush=True)
    res["policy_jerk_rad_s3_p50"] = float(np.median(jerks))
    print(f"the policy's commands (lock-step, no filter): jerk {np.median(jerks):.0f} rad/s³ median, "
          f"{np.percentile(jerks, 90):.0f} p90 (the largest joint's, per tick)")
    out = ROOT / "bench" / "results" / "assist_ablation.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1) + "\n")
    print(f"clamped: share of the policy's ticks whose command the filter changed; p90: of the change over all "
          f"of them [rad]\nwrote {out.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
