"""The ``adaptor`` command line.

Subcommands:
  demo           the main job on the embedded default: adaptor serve (bimanual PIPER on its virtual
                 CAN devices) and a simulated operator over zenoh (teleop, record, queue, assist)
  serve          the robot service: loop, drivers, safety, zenoh interface, recording
  sim            run a robot's virtual devices on their own, for an ``adaptor`` in another process
                 (``devices: external``)
  collect        scripted-expert demonstrations of an ALOHA task, as HDF5 episodes
  train          train the Adaptor policy on HDF5 episodes
  eval           shared-autonomy evaluation of a trained policy on an ALOHA task
  queue          the operator's task queue (add, list, cancel, watch, serve)
  fleet          robots and tasks, live
  check-config   validate a service or robot YAML file and print what it describes
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
import time
from pathlib import Path

from drivers import AdaptorError, ConfigError

from .config import StorageConfig

__all__ = ["main", "default_config_path", "default_policy_path"]


def default_config_path() -> Path:
    """``config/service.yaml`` of this checkout (the package is installed in editable mode)."""
    return Path(__file__).resolve().parents[1] / "config" / "service.yaml"


def default_policy_path() -> Path:
    """The Transfer Cube policy shipped in the repository (``make policy`` rebuilds it)."""
    return Path(__file__).resolve().parents[1] / "policies" / "checkpoints" / "transfer_cube"


def _load(config: str | None, robot: str | None):  # type: ignore[no-untyped-def]
    from .config import load_robot_config, load_service_config

    service_path = Path(config) if config else default_config_path()
    service, loaded = load_service_config(service_path)
    if robot:
        robot_path = Path(robot)
        if not robot_path.suffix:
            robot_path = service_path.parent / "robots" / f"{robot}.yaml"
        loaded = load_robot_config(robot_path)
    return service, loaded


def _wait(stop: threading.Event, seconds: float | None) -> None:
    """Until ``stop`` is set (a signal handler) or ``seconds`` pass, in short waits: a SIGTERM the
    kernel hands to another thread (zenoh's, the loop's) runs its Python handler only when the
    main thread next runs Python code, so one long wait would sleep through it (until SIGKILL,
    with the arms never brought to rest)."""
    end = None if seconds is None else time.monotonic() + seconds
    while not stop.wait(0.2):
        if end is not None and time.monotonic() >= end:
            return


def _cmd_demo(args: argparse.Namespace) -> int:
    from sim.operator import OperatorProficiency

    from .demo import format_report, run_square_teleop

    service, robot = _load(args.config, args.robot)
    if not (args.in_process or args.fast or args.robot or args.devices):
        from .service_demo import format_service_report, run_service_demo

        report = run_service_demo(Path(args.config) if args.config else default_config_path(), robot,
                                  side_m=args.side_m, square_s=args.square_s, seed=args.seed)  # fmt: skip
        print(format_service_report(report), flush=True)
        if not report.ok:
            print("adaptor demo: the service flow did not complete; the service's log ends:\n" + report.log_tail,
                  file=sys.stderr)  # fmt: skip
            return 1
        return _assisted_demo(args.assist_episodes) if args.assist_episodes > 0 else 0
    presets = {"expert": OperatorProficiency.expert, "novice": OperatorProficiency.novice,
               "perfect": OperatorProficiency.perfect}  # fmt: skip
    if args.fast and args.devices not in (None, "direct"):
        print("adaptor: --fast (lock-step) drives the in-process arms only; drop --devices", file=sys.stderr)
        return 2
    report = run_square_teleop(
        service,
        robot,
        proficiency=presets[args.operator](),
        side_m=args.side_m,
        square_duration_s=args.square_s,
        seed=args.seed,
        realtime=not args.fast,
        devices=args.devices,
    )
    print(format_report(report))
    if args.assist_episodes > 0:
        return _assisted_demo(args.assist_episodes)
    return 0


def _assisted_demo(episodes: int) -> int:
    """The shared-autonomy half of the demo: on the ALOHA Transfer Cube scene a simulated
    operator starts each episode and the shipped policy finishes it."""
    from policies.policy import Policy
    from policies.train import CHECKPOINT

    from .config import load_robot_config
    from .evaluate import EvalConfig, evaluate, format_result

    folder = default_policy_path()
    if not (folder / CHECKPOINT).is_file():
        print(f"adaptor demo: assisted execution skipped: no policy in {folder} (`make policy` builds it)",
              file=sys.stderr)
        return 0
    robot = load_robot_config(default_config_path().parent / "robots" / "aloha.yaml")
    result = evaluate(Policy.from_run(folder), "transfer_cube", robot.description, robot.arm_specs,
                      EvalConfig(episodes=episodes))  # fmt: skip
    print(format_result(result))
    return 0


def _cmd_sim(args: argparse.Namespace) -> int:
    from sim.devices import start_virtual_robot

    from .realtime import feedback_priority, feedback_threads

    service, robot = _load(args.config, args.robot)
    cfg = robot.config
    drivers = {name: arm.driver for name, arm in cfg.arms.items()}
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    # The virtual arms stand for arms that compute on their own processors: their threads (the
    # physics, each device's and each connection's) run one below the loop's real-time priority,
    # as they do in the service's process with devices: virtual. At normal priority their
    # feedback fell 50 ms behind in cold-cache `make demo` runs while the service's loop ticked
    # on time and its receive threads waited in recv, and the stale_feedback watchdog stopped
    # the arms.
    with feedback_threads(service.loop.realtime) as priority:
        virtual = start_virtual_robot(robot, cross_process=True, base_port=args.base_port or service.virtual.base_port,
                                      link_dir=args.link_dir or service.virtual.link_dir)
    try:
        for name, endpoint in virtual.endpoints.items():
            where = ", ".join(f"{k}={v}" for k, v in endpoint.items() if v is not None)
            print(f"adaptor sim: {cfg.robot} arm {name} ({drivers[name]}): {where}", flush=True)
        print(f"adaptor sim: device and physics threads {f'SCHED_FIFO {priority}' if priority else 'at normal priority'}"
              + ("" if priority or service.loop.realtime.priority is None else
                 f" (SCHED_FIFO {feedback_priority(service.loop.realtime.priority)} refused)"), flush=True)
        print("adaptor sim: ready; run `adaptor` with devices: external (Ctrl-C stops)", flush=True)
        _wait(stop, args.seconds)
    finally:
        virtual.stop()
    print("adaptor sim: stopped", flush=True)
    return 0


def _cmd_collect(args: argparse.Namespace) -> int:
    from .collect import collect
    from .config import load_robot_config

    robot = load_robot_config(default_config_path().parent / "robots" / "aloha.yaml")
    result = collect(args.task, args.episodes, args.seed, args.out, robot.description, robot.arm_specs)
    print(f"adaptor collect: {len(result.paths)} {args.task} episodes in {args.out} "
          f"({result.success_rate:.0%} of {len(result.seeds_tried)} attempts kept, "
          f"{result.seconds_per_episode:.2f} s per attempt)")
    return 0 if len(result.paths) == args.episodes else 1


def _cmd_train(args: argparse.Namespace) -> int:
    from policies.dataset import DatasetConfig
    from policies.episodes import EpisodeIndex, read_episode
    from policies.train import TrainConfig, train

    paths = [info.path for info in EpisodeIndex(args.data)] if Path(args.data).is_dir() else []
    if not paths:
        print(f"adaptor train: no episodes in {args.data}", file=sys.stderr)
        return 2
    episodes = [read_episode(p, images=False) for p in paths]
    config = TrainConfig(steps=args.steps, batch_size=args.batch_size, learning_rate=args.lr, seed=args.seed,
                         save_dtype=args.save_dtype)  # fmt: skip
    lora = None
    if args.lora_rank:
        from policies.finetune import LoraSettings

        if not args.init_from:
            print("adaptor train: --lora-rank fine-tunes a pretrained model; give it --init-from", file=sys.stderr)
            return 2
        lora = LoraSettings(rank=args.lora_rank, alpha=2.0 * args.lora_rank)
    dataset = DatasetConfig(settle_probability=args.settle_prob)
    out = train(episodes, args.out, dataset_config=dataset, config=config, resume=args.resume,
                init_from=args.init_from, lora=lora)  # fmt: skip
    print(f"adaptor train: {len(episodes)} episodes -> {out} (checkpoint.safetensors, loss.csv, loss.png)")
    return 0


def _cmd_eval(args: argparse.Namespace) -> int:
    import json

    from policies.policy import Policy
    from policies.train import CHECKPOINT
    from sim.operator import OperatorProficiency

    from .config import load_robot_config
    from .evaluate import EvalConfig, evaluate, format_result

    if not (Path(args.policy) / CHECKPOINT).is_file():
        print(f"adaptor eval: no trained policy in {args.policy} (no {CHECKPOINT}); train one with "
              "`adaptor train` or rebuild the shipped one with `make policy`", file=sys.stderr)
        return 2
    robot = load_robot_config(default_config_path().parent / "robots" / "aloha.yaml")
    policy = Policy.from_run(args.policy)
    cfg = EvalConfig(episodes=args.episodes, seed=args.seed, handover_step=args.handover_step,
                     handover_pause_steps=args.handover_pause, replan_steps=args.replan_steps,
                     operator=getattr(OperatorProficiency, args.operator)())  # fmt: skip

    def report(ep) -> None:  # type: ignore[no-untyped-def]
        print(f"  seed {ep.seed}: {'success' if ep.success else 'failure'} (max reward {ep.max_reward})", flush=True)

    result = evaluate(policy, args.task, robot.description, robot.arm_specs, cfg, progress=report)
    print(format_result(result))
    summary = {**result.summary(), "policy": str(args.policy), "operator": args.operator}
    out = Path(args.out) if args.out else Path(__file__).resolve().parents[1] / "bench" / "results" / f"eval_{args.task}.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(summary, indent=1) + "\n")
    print(f"adaptor eval: {args.task}: {sum(e.success for e in result.episodes)}/{len(result.episodes)} succeeded "
          f"(success_rate {result.success_rate:.2f}); chunk {summary['chunk_ms_p50']:.1f} ms p50, "
          f"{summary['chunk_ms_p99']:.1f} ms p99; {result.seconds:.0f} s -> {out}")
    return 0


def _cmd_serve(args: argparse.Namespace) -> int:
    from .service import RobotService

    service_path = Path(args.config) if args.config else default_config_path()
    service, robot = _load(args.config, args.robot)
    if args.listen:
        service = service.model_copy(update={"zenoh": service.zenoh.model_copy(update={"listen": [args.listen]})})
    if args.data_dir:
        service = service.model_copy(update={"storage": service.storage.model_copy(update={"data_dir": args.data_dir})})
    virtual = {k: v for k, v in (("base_port", args.base_port), ("link_dir", args.link_dir)) if v is not None}
    if virtual:
        service = service.model_copy(update={"virtual": service.virtual.model_copy(update=virtual)})
    node = RobotService(service, robot, service_path=service_path, devices=args.devices)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    node.start()
    print(f"adaptor serve: {node.name} ({', '.join(node.arms)}) on {node.runtime.devices} devices; zenoh "
          f"{', '.join(service.zenoh.listen or service.zenoh.connect)}; data in {node.data_dir}", flush=True)
    try:
        _wait(stop, args.seconds)
    finally:
        node.stop()
        print("adaptor serve: stopped (arms at rest and disabled, recordings closed)", flush=True)
    return 1 if node.loop_error is not None else 0


def _cmd_check_config(args: argparse.Namespace) -> int:
    from .config import load_robot_config, load_service_config

    path = Path(args.file)
    if args.robot_file:
        robot = load_robot_config(path)
        print(f"{path}: robot {robot.config.robot} ({robot.config.description_name}), arms {', '.join(robot.arm_specs)}, "
              f"{robot.config.control_rate_hz:g} Hz: OK")
        return 0
    service, robot = load_service_config(path)
    print(f"{path}: OK; robot {robot.path}: {robot.config.robot} ({robot.config.description_name}), "
          f"arms {', '.join(robot.arm_specs)}, {robot.config.control_rate_hz:g} Hz: OK")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="adaptor", description="Shared-autonomy controller for bimanual arms")
    parser.add_argument("-v", "--verbose", action="store_true", help="log at DEBUG level")
    sub = parser.add_subparsers(dest="command", required=True)

    demo = sub.add_parser("demo", help="the whole flow through adaptor serve over zenoh: teleop, record, queue, "
                                       "assist (--in-process: teleop of a square only, in this process)")  # fmt: skip
    demo.add_argument("--in-process", action="store_true",
                      help="the in-process teleop demo (also implied by --robot, --devices or --fast)")
    demo.add_argument("--config", help="service YAML (default: config/service.yaml of this checkout)")
    demo.add_argument("--robot", help="robot name (piper, realman, aloha) or robot YAML path")
    demo.add_argument("--operator", choices=["expert", "novice", "perfect"], default="expert")
    demo.add_argument("--side-m", type=float, default=0.10, help="square side [m]")
    demo.add_argument("--square-s", type=float, default=6.0, help="time to draw the square [s]")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--fast", action="store_true", help="lock-step simulation instead of real time (devices: direct)")
    demo.add_argument("--devices", choices=["virtual", "external", "hardware", "direct"],
                      help="override the service's devices mode")
    demo.add_argument("--assist-episodes", type=int, default=3,
                      help="then this many ALOHA Transfer Cube hand-overs to the shipped policy (0: skip)")
    demo.set_defaults(func=_cmd_demo)

    srv = sub.add_parser("serve", help="the robot service: control loop, zenoh interface, recorder")
    srv.add_argument("--config", help="service YAML (default: config/service.yaml of this checkout)")
    srv.add_argument("--robot", help="robot name (piper, realman, aloha) or robot YAML path")
    srv.add_argument("--devices", choices=["virtual", "external", "hardware", "direct"],
                     help="override the service's devices mode")
    srv.add_argument("--listen", help="zenoh endpoint to listen on (overrides zenoh.listen), e.g. tcp/127.0.0.1:7447")
    srv.add_argument("--data-dir", help="where intents, episodes and the local queue live (overrides storage.data_dir)")
    srv.add_argument("--base-port", type=int,
                     help="devices: external: the first 127.0.0.1 port of `adaptor sim` (overrides virtual.base_port)")
    srv.add_argument("--link-dir", help="devices: external: folder of the ViperX pty links (overrides virtual.link_dir)")
    srv.add_argument("--seconds", type=float, help="stop after this long (default: until SIGTERM / Ctrl-C)")
    srv.set_defaults(func=_cmd_serve)

    sim = sub.add_parser("sim", help="run a robot's virtual devices for an adaptor in another process")
    sim.add_argument("--config", help="service YAML (default: config/service.yaml of this checkout)")
    sim.add_argument("--robot", help="robot name (piper, realman, aloha) or robot YAML path")
    sim.add_argument("--base-port", type=int, help="first 127.0.0.1 port (default: the service's virtual.base_port)")
    sim.add_argument("--link-dir", help="folder of the ViperX pty links (default: the service's virtual.link_dir)")
    sim.add_argument("--seconds", type=float, help="stop after this long (default: until Ctrl-C / SIGTERM)")
    sim.set_defaults(func=_cmd_sim)

    col = sub.add_parser("collect", help="scripted-expert demonstrations of an ALOHA task as HDF5 episodes")
    col.add_argument("--task", choices=["transfer_cube", "insertion"], default="transfer_cube")
    col.add_argument("--episodes", type=int, default=50)
    col.add_argument("--seed", type=int, default=0)
    col.add_argument("--out", required=True, help="folder for episode_<i>.hdf5")
    col.set_defaults(func=_cmd_collect)

    tr = sub.add_parser("train", help="train the Adaptor policy on HDF5 episodes")
    tr.add_argument("--data", required=True, help="folder of episode_<i>.hdf5")
    tr.add_argument("--out", required=True, help="run folder (checkpoint, loss curve)")
    tr.add_argument("--steps", type=int, default=2000)
    tr.add_argument("--batch-size", type=int, default=32)
    tr.add_argument("--lr", type=float, default=3e-4)
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--resume", action="store_true", help="continue the run in --out")
    tr.add_argument("--save-dtype", choices=["float32", "float16"], default="float32",
                    help="how checkpoint.safetensors stores the weights (float16: half the size)")
    tr.add_argument("--settle-prob", type=float, default=0.0,
                    help="share of samples whose state is the arms at rest on the previous action "
                         "(a hand-over through the service pauses first; DatasetConfig.settle_probability)")
    tr.add_argument("--init-from", help="start from a pretrained checkpoint (local file or run folder)")
    tr.add_argument("--lora-rank", type=int, default=0,
                    help="fine-tune --init-from with LoRA of this rank on the context encoder and Action Expert "
                         "(the Intention Expert trains in full); 0: train every weight")
    tr.set_defaults(func=_cmd_train)

    ev = sub.add_parser("eval", help="shared-autonomy evaluation: a simulated operator starts, the policy finishes")
    ev.add_argument("--task", choices=["transfer_cube", "insertion"], default="transfer_cube")
    ev.add_argument("--policy", default=str(default_policy_path()), help="run folder of the trained policy "
                    "(default: the checkpoint shipped in policies/checkpoints/transfer_cube)")
    ev.add_argument("--episodes", type=int, default=50)
    ev.add_argument("--seed", type=int, default=100_000, help="first seed (held out from collection's 0, 1, ...)")
    ev.add_argument("--handover-step", type=int, default=100, help="50 Hz ticks the operator drives first")
    ev.add_argument("--handover-pause", type=int, default=0,
                    help="50 Hz ticks the arms hold the operator's last command before the policy's first chunk "
                         "(the service's hand-over: the task is claimed, the first chunk inferred)")
    ev.add_argument("--replan-steps", type=int, default=10, help="actions executed per chunk")
    ev.add_argument("--operator", choices=["expert", "novice", "perfect"], default="expert")
    ev.add_argument("--out", help="result JSON (default: bench/results/eval_<task>.json)")
    ev.set_defaults(func=_cmd_eval)

    from .queue_cli import add_queue_commands

    add_queue_commands(sub, default_db=Path(StorageConfig().data_dir).expanduser() / "tasks.sqlite")

    check = sub.add_parser("check-config", help="validate a configuration file")
    check.add_argument("file")
    check.add_argument("--robot-file", action="store_true", help="the file is a robot YAML, not a service YAML")
    check.set_defaults(func=_cmd_check_config)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.WARNING,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args))
    except ConfigError as err:
        print(f"adaptor: configuration error: {err}", file=sys.stderr)
        return 2
    except AdaptorError as err:
        print(f"adaptor: {type(err).__name__}: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
