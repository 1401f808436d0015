"""A learned policy finishing Transfer Cube through the service, against the same policy in lock-step.

    python bench/assist.py [--seeds 4] [--first-seed 100000] [--handover-step 40] [--policy RUN]

For each seed, ``RobotService`` serves the ALOHA of ``config/aloha-sim.yaml`` on its virtual
DYNAMIXEL devices in the Transfer Cube scene drawn from that seed, in real time (50 Hz), with
the policy in-process (``assist.policy``; default the shipped checkpoint). The operator's part
is the scripted expert's first ``--handover-step`` commands for that seed (a lock-step episode
computed first), played into the loop as a joint-space source at 50 Hz, through the limit
filter and the safety monitor like any source. When it ends the arms are handed back and hold
where they are, and the task is queued with those commands as its inline intent. The task worker claims it
and runs the policy receding-horizon until the scene's success check has passed for
``assist.success_hold_s`` or ``max_task_s`` (15 s) runs out. That is the service's hand-over,
pause included: the claim (the worker polls every 0.2 s) and the first chunk's inference.

The reference (the competitor figure) is the same policy and seeds under ``adaptor eval``'s
lock-step hand-over with a perfect operator (the expert's own commands), no pause: the number
the policy's training and evaluation stand on.

Writes bench/results/assist.json: seeds, handover_step, service_success_rate,
lockstep_success_rate, service_task_s_p50 (queued -> finished), first_chunk_s_p50 (queued ->
first chunk planned).
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from controller.config import load_service_config  # noqa: E402
from controller.evaluate import EvalConfig, evaluate  # noqa: E402
from controller.service import RobotService  # noqa: E402
from policies.policy import Policy  # noqa: E402
from sim.aloha_tasks import make_task  # noqa: E402
from sim.operator import OperatorProficiency  # noqa: E402
from sim.operator_expert import PlayedCommands  # noqa: E402
from sim.scripted_experts import DT_S, EXPERTS, make_rig, run_episode  # noqa: E402

SERVICE = ROOT / "config" / "aloha-sim.yaml"
TERMINAL = ("succeeded", "failed", "cancelled")


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _through_service(seed: int, demo: np.ndarray, handover: int, policy: str, data: Path) -> dict[str, object]:
    service, robot = load_service_config(SERVICE)
    service = service.model_copy(update={
        "virtual": service.virtual.model_copy(update={"seed": seed}),
        "zenoh": service.zenoh.model_copy(update={"listen": [f"tcp/127.0.0.1:{_port()}"]}),
        "storage": service.storage.model_copy(update={"data_dir": str(data)}),
        "safety_log_dir": str(data / "safety"),
        "assist": service.assist.model_copy(update={"policy": policy, "max_task_s": 15.0}),
    })  # fmt: skip
    node = RobotService(service, robot, service_path=SERVICE)
    node.start()
    try:
        loop, queue = node.loop, node.worker.queue
        part = demo[:handover]
        sources = {"left": PlayedCommands(part, slice(0, 6), 6), "right": PlayedCommands(part, slice(7, 13), 13)}
        for arm, source in sources.items():
            loop.set_source(arm, source, target_rad=part[0][sources[arm].joints])
        while not all(s.finished(loop.clock.now()) for s in sources.values()):
            time.sleep(0.01)
        for arm in sources:  # the operator lets go: the arms hold where they are, the service is idle
            loop.set_source(arm, None)
        intent = {"trajectory": part.tolist(), "times_s": (np.arange(handover) * DT_S).tolist()}
        t_queued = time.monotonic()
        task = queue.add(robot.config.robot, "hand the cube to the left gripper", intent=intent)
        first_chunk_s = None
        while (current := queue.get(task.id)).state.value not in TERMINAL:
            if first_chunk_s is None and node.worker.current is not None and _planned(node) > 0:
                first_chunk_s = time.monotonic() - t_queued
            time.sleep(0.005)
        return {"seed": seed, "success": current.state.value == "succeeded", "reason": current.result.get("reason"),
                "task_s": time.monotonic() - t_queued, "first_chunk_s": first_chunk_s,
                "stop": loop.monitor.book.category.name}  # fmt: skip
    finally:
        node.stop()


def _planned(node: RobotService) -> int:
    """Chunks the running task's executor has planned (0 before its first)."""
    source = next(iter(node.loop.sources.values()), None)
    executor = getattr(source, "executor", None)
    return 0 if executor is None else executor.chunks_planned


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=4)
    parser.add_argument("--first-seed", type=int, default=100_000)
    parser.add_argument("--handover-step", type=int, default=40, help="50 Hz commands the operator's part lasts")
    parser.add_argument("--policy", default=str(ROOT / "policies" / "checkpoints" / "transfer_cube"))
    args = parser.parse_args()
    args.policy = str(Path(args.policy).resolve())  # the service file resolves relative paths against itself
    service, robot = load_service_config(SERVICE)
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    task = make_task("transfer_cube")
    rows = []
    with tempfile.TemporaryDirectory(prefix="adaptor-assist-") as tmp:
        for seed in seeds:
            sim, arms = make_rig(task, robot.description, robot.arm_specs)
            demo = run_episode(task, EXPERTS["transfer_cube"](), sim, arms, np.random.RandomState(seed), seed=seed)
            if not demo.success:
                raise RuntimeError(f"seed {seed}: the scripted expert itself failed; pick other seeds")
            rows.append(_through_service(seed, demo.action, args.handover_step, args.policy, Path(tmp) / str(seed)))
            r = rows[-1]
            print(f"  seed {seed}: {'success' if r['success'] else 'failure'} after {r['task_s']:.1f} s "
                  f"(first chunk {r['first_chunk_s'] or float('nan'):.2f} s; {r['reason']})", flush=True)
    policy = Policy.from_run(args.policy)
    cfg = EvalConfig(episodes=args.seeds, seed=args.first_seed, handover_step=args.handover_step,
                     operator=OperatorProficiency.perfect())  # fmt: skip
    lockstep = evaluate(policy, "transfer_cube", robot.description, robot.arm_specs, cfg)
    service_ok = sum(bool(r["success"]) for r in rows)
    lock_ok = sum(e.success for e in lockstep.episodes)
    firsts = [r["first_chunk_s"] for r in rows if r["first_chunk_s"] is not None]
    res = {
        "seeds": args.seeds, "first_seed": args.first_seed, "handover_step": args.handover_step,
        "service_success_rate": service_ok / len(rows), "lockstep_success_rate": lock_ok / len(rows),
        "service_task_s_p50": float(np.median([r["task_s"] for r in rows])),
        "first_chunk_s_p50": float(np.median(firsts)) if firsts else float("nan"),
        "policy": str(args.policy),
    }  # fmt: skip
    print(f"\nTransfer Cube, hand-over after {args.handover_step * DT_S:.2f} s of the expert's commands, "
          f"seeds {seeds[0]}..{seeds[-1]}, policy {args.policy}")
    print(f"{'path':<52} {'succeeded':>10}")
    print(f"{'through the service (real time, safety, pause)':<52} {service_ok:>5}/{len(rows)}")
    print(f"{'lock-step hand-over, no pause (reference)':<52} {lock_ok:>5}/{len(rows)}")
    print(f"queued -> first chunk p50 {res['first_chunk_s_p50']:.2f} s; queued -> finished p50 "
          f"{res['service_task_s_p50']:.1f} s")
    out = ROOT / "bench" / "results" / "assist.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1) + "\n")
    print(f"wrote {out.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
