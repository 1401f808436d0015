"""Teleop latency through the service: a zenoh pose publish to the first CAN frame out.

    python bench/latency.py [--seconds 15] [--rate-hz 72.1] [--devices virtual|external]
                            [--realtime off|loop|process] [--cpu-load N] [--in-service-probe]

``adaptor serve``'s ``RobotService`` runs the PIPER on its virtual CAN devices (the real driver,
python-can ``virtual`` channels; ``--devices external``: an ``adaptor sim`` process) with the
product's safety defaults and its loop thread's scheduling (``loop.realtime``: SCHED_FIFO 50 when
the OS grants it, its feedback threads 49; ``--realtime off``: the normal scheduler;
``process``: the other threads SCHED_RR 40 as well), optionally under other programs' CPU load (``--cpu-load N`` busy
processes). The operator is its own process, as a headset PC is: a zenoh peer on
127.0.0.1 streaming PoseStamped (CDR) for the left arm at 72.1 Hz (a Quest's display rate, see below;
``--rate-hz``) with the deadman held. Per pose:

* ``pose -> bus``: operator ``put`` -> the first joint-target frame (0x155) the driver hands to
  the arm's CAN bus (python-can ``send``) in the tick that drained the pose from zenoh's queue.
  It includes the wait for the next tick (uniform in [0, period)), the tick's compute up to
  that frame (both arms' filter, IK, Ruckig, the safety monitor) and the frames before it;
* ``zenoh hop``, the competitor figure: the same ``put`` -> a plain zenoh callback subscriber
  in the service's process, i.e. what a callback-fed service would start from before its
  tick. Both clocks are ``perf_counter`` (CLOCK_MONOTONIC, shared by every process).

Why 72.1 Hz: both processes sleep on the same CLOCK_MONOTONIC, so the operator's phase against
the loop's 5 ms ticks only moves as far as the two rates make it. A headset's poses are not tied
to the robot PC's clock (their own clock, the compositor, the radio), so each pose waits a
uniformly spread share of a period for its tick. At exactly 72 Hz (13.89 ms = 2 7/9 periods)
poses land at only nine phases 0.56 ms apart, placed at random when the run starts, and the p99
sits on the last of them: the wait's p99 is then anything from 0.89 to 0.97 of a period by that
draw alone, where evenly spread poses give 0.99. 72.1 Hz, a Quest's rate 0.14 % off ours, steps
the phase by 0.774 of a period per pose and covers the period evenly within half a second
(the wait's p99 within 0.985-0.99 of a period for any start; 60 Hz, three phases, was worse).

The floor: before the service runs, the same operator stream is drained by a loop that does
nothing else (``_floor``: one thread at the loop's scheduling and rate, draining a zenoh
RingChannel subscriber, as the service's inbox does). Its put -> drained figure is what any
fixed-rate loop fed by zenoh gets on this host before it computes anything; the service's
``put -> drained`` row is the same figure with the service running.

Writes bench/results/latency.json: pose_to_bus_ms_p50, pose_to_bus_ms_p99, control_period_ms,
zenoh_hop_ms_p50, zenoh_hop_ms_p99, floor_put_to_drain_ms_p50, floor_put_to_drain_ms_p99,
poses, matched, target_ms (= one period + 0.5 ms),
operator_rate_hz, loop_scheduling (what the loop's thread got), process_priority,
cpu_load_processes, and the
split of each pose's latency at the drain: put_to_drain_ms_* (transport + the wait for the tick)
and drain_to_bus_ms_* (the tick's compute up to the frame); and how cold this host leaves a
tick's code: ik_back_to_back_us_* and ik_one_period_apart_us_* (one IK step timed right after the
last, and after a busy wait of one period; see ``_cache_probe``). ``--in-service-probe`` also
times the loop's own IK steps against the same step repeated at once (service_ik_first_us_p50,
service_ik_again_us_p50); it adds that repeat to every tick, so such a run's latency is not
the product's, and it writes bench/results/latency_probe.json instead.
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import zenoh  # noqa: E402

from controller import realtime  # noqa: E402
from controller.config import RealtimeConfig, VirtualDevicesConfig, load_service_config  # noqa: E402
from controller.ik import DifferentialIK, IKOutput  # noqa: E402
from controller.loop import LATE_SLEEP_FRACTION, MonotonicClock  # noqa: E402
from controller.ros_msgs import JoyInput, encode_joy, encode_pose_stamped  # noqa: E402
from controller.service import RobotService  # noqa: E402
from drivers import Pose  # noqa: E402
from policies.transport import peer_config  # noqa: E402
from sim.devices import free_base_port  # noqa: E402

JOINT_TARGET_IDS = (0x155,)


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_sim(robot: str, virtual: VirtualDevicesConfig) -> subprocess.Popen:
    """``adaptor sim`` in its own process, as on a robot PC whose arms are hardware: the
    service process then holds only the loop, the drivers and zenoh."""
    cmd = [sys.executable, "-m", "controller.cli", "sim", "--robot", robot, "--base-port", str(virtual.base_port),
           "--link-dir", str(virtual.link_dir), "--seconds", "600"]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    assert proc.stdout is not None
    lines = []
    while line := proc.stdout.readline():
        lines.append(line)
        if "ready" in line:
            return proc
    proc.kill()
    raise SystemExit("bench/latency.py: adaptor sim did not start:\n" + "".join(lines))


def _operator(op_port: int, seconds: float, prefix: str, rate_hz: float) -> None:
    """The operator (``--operator``): its own process, as a headset PC is. Streams the left hand
    at ``rate_hz`` with the deadman held once told to go, then prints its put times (perf_counter:
    CLOCK_MONOTONIC, one clock for every process on the machine)."""
    session = zenoh.open(peer_config(listen=[f"tcp/127.0.0.1:{op_port}"]))
    pose_pub = session.declare_publisher(f"{prefix}/teleop/left/pose")
    joy_pub = session.declare_publisher(f"{prefix}/teleop/left/joy")
    print("ready", flush=True)
    sys.stdin.readline()  # go
    puts: list[float] = []
    t0 = time.monotonic()
    k = 0
    base = np.array([0.3, 0.2, 1.0])
    while (t := time.monotonic() - t0) < seconds:
        p = base + 0.02 * np.array([np.sin(0.5 * t), 0.0, 1.0 - np.cos(0.5 * t)])  # gentle circle
        joy_pub.put(encode_joy(JoyInput(time.time(), (0.0,), (1, 0))))
        payload = encode_pose_stamped(Pose(p, np.array([1.0, 0.0, 0.0, 0.0]), time.time()))
        puts.append(time.perf_counter())
        pose_pub.put(payload)
        k += 1
        time.sleep(max(0.0, t0 + k / rate_hz - time.monotonic()))
    time.sleep(0.3)
    pose_pub.undeclare()
    joy_pub.undeclare()
    session.close()
    print(json.dumps(puts), flush=True)


def _start_operator(op_port: int, seconds: float, prefix: str, rate_hz: float) -> subprocess.Popen:
    """The operator process (:func:`_operator`), started and ready; write ``go`` to start it."""
    operator = subprocess.Popen([sys.executable, __file__, "--operator", str(op_port), "--seconds", str(seconds),
                                 "--prefix", prefix, "--rate-hz", str(rate_hz)], cwd=ROOT, stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, text=True)  # fmt: skip
    assert operator.stdin is not None and operator.stdout is not None
    if "ready" not in operator.stdout.readline():
        operator.kill()
        raise SystemExit("bench/latency.py: the operator process did not start")
    return operator


def _operator_puts(operator: subprocess.Popen, seconds: float) -> list[float]:
    """The put times the operator prints when its stream ends."""
    out, _ = operator.communicate(timeout=seconds + 30)
    return json.loads(out.strip().splitlines()[-1])


def _floor(seconds: float, rate_hz: float, period_s: float, rt: RealtimeConfig, inbox_size: int) -> dict[str, float]:
    """The floor of ``put -> drained``: the operator's stream drained by a loop that does nothing
    else. One thread with the service loop's scheduling (``loop.realtime``, its clock and its
    late sleep) wakes every period and empties a zenoh RingChannel subscriber of the pose key,
    as the service's polled inbox does, stamping each pose when it leaves the queue. No service
    runs meanwhile. What this figure adds to the wait for the tick (uniform in [0, period)) is
    zenoh's transport and this host's scheduling: no design with a fixed-rate tick does better
    on the same host."""
    op_port = _port()
    prefix = "adaptor/latency-floor"
    operator = _start_operator(op_port, seconds, prefix, rate_hz)
    session = zenoh.open(peer_config(connect=[f"tcp/127.0.0.1:{op_port}"]))
    sub = session.declare_subscriber(f"{prefix}/teleop/left/pose", zenoh.handlers.RingChannel(inbox_size))
    drains: list[float] = []
    stop = threading.Event()

    def loop() -> None:
        report = realtime.apply(rt)
        clock = MonotonicClock(late_sleep_s=LATE_SLEEP_FRACTION * period_s if report.policy == "fifo" else 0.0)
        deadline = clock.now()
        while not stop.is_set():
            deadline += period_s
            clock.sleep_until(deadline)
            while sub.try_recv() is not None:
                drains.append(time.perf_counter())

    thread = threading.Thread(target=loop, name="latency-floor", daemon=True)
    thread.start()
    time.sleep(1.0)  # as the service run: the subscription is known to the operator's session
    assert operator.stdin is not None
    operator.stdin.write("go\n")
    operator.stdin.flush()
    puts = _operator_puts(operator, seconds)
    stop.set()
    thread.join()
    sub.undeclare()
    session.close()
    if len(drains) != len(puts):  # at 72 Hz into a queue drained every 5 ms none is lost
        raise SystemExit(f"bench/latency.py: the floor loop drained {len(drains)} of {len(puts)} poses")
    wait_ms = (np.array(drains) - np.array(puts)) * 1e3
    return {"floor_put_to_drain_ms_p50": float(np.percentile(wait_ms, 50)),
            "floor_put_to_drain_ms_p99": float(np.percentile(wait_ms, 99))}  # fmt: skip


def _cache_probe(robot, period_s: float, samples: int = 400) -> dict[str, float]:  # noqa: ANN001 - a LoadedRobot
    """How much colder a tick's code runs on this host than the same code run back to back.

    One IK step of the left arm (the loop's, same config) is timed right after the previous
    one, and again after a busy wait of one control period minus 0.5 ms, i.e. where the next
    tick would call it. The thread never sleeps, so its own scheduling plays no part: what
    the second figure adds is what the host did to the caches in between (on a shared VM,
    presumably other tenants of the same physical core). On a robot PC with the loop on an
    isolated core the two should be close; the loop's tick, which runs once a period, pays the
    second.
    """
    spec = robot.arm_specs["left"]
    ik = DifferentialIK(robot.description.pinocchio_arm("left"), spec.limits, robot.config.ik)
    out = IKOutput(spec.n_joints)
    q = np.asarray(robot.config.home_rad, dtype=float)
    tcp = ik.forward(q)

    def timed(gap_s: float) -> np.ndarray:
        out_s = []
        for i in range(samples):
            end = time.perf_counter() + gap_s
            while time.perf_counter() < end:
                pass
            t0 = time.perf_counter()
            ik.solve(tcp.translation + 1e-3 * np.sin(i), tcp.rotation, q, period_s, out)
            out_s.append(time.perf_counter() - t0)
        return np.array(out_s) * 1e6

    warm, spaced = timed(0.0), timed(max(0.0, period_s - 5e-4))
    return {"ik_back_to_back_us_p50": float(np.median(warm)), "ik_one_period_apart_us_p50": float(np.median(spaced)),
            "ik_back_to_back_us_p99": float(np.percentile(warm, 99)),
            "ik_one_period_apart_us_p99": float(np.percentile(spaced, 99))}  # fmt: skip


def _repeat_ik(node: RobotService) -> tuple[list[float], list[float]]:
    """``--in-service-probe``: every IK step of the left arm's teleop is run a second time at
    once on a copy of its seed, into a scratch output. Returns the lists the two durations go
    to [s]: the first is the tick's own (cold) call, the second the same work warm."""
    ik = node.runtime.channels["left"].ik
    solve, first, again = ik.solve, [], []
    scratch = IKOutput(node.runtime.arms["left"].spec.n_joints)

    def solve_twice(target_p, target_r, q_seed, dt_s, out, q_reference_rad=None):  # noqa: ANN001, ANN202
        seed = q_seed.copy()
        t0 = time.perf_counter()
        status = solve(target_p, target_r, q_seed, dt_s, out, q_reference_rad)
        t1 = time.perf_counter()
        solve(target_p, target_r, seed, dt_s, scratch, q_reference_rad)
        first.append(t1 - t0)
        again.append(time.perf_counter() - t1)
        return status

    ik.solve = solve_twice  # type: ignore[method-assign]
    return first, again


def run(seconds: float, stagger: bool | None = None, devices: str = "virtual", rate_hz: float = 72.1,
        realtime: str | None = None, cpu_load: int = 0, in_service_probe: bool = False) -> dict[str, float]:
    service, robot = load_service_config(ROOT / "config" / "service.yaml")
    if stagger is not None:
        service = service.model_copy(update={"loop": service.loop.model_copy(update={"stagger_input": stagger})})
    if realtime is not None:  # off: the normal scheduler; loop: the loop's thread; process: every thread
        rt = service.loop.realtime.model_copy(update={"priority": None if realtime == "off" else 50,
                                                      "process_priority": 40 if realtime == "process" else None})
        service = service.model_copy(update={"loop": service.loop.model_copy(update={"realtime": rt})})
    host = _cache_probe(robot, robot.config.dt_s)  # before anything else runs in this process
    # Other programs' CPU load (a browser, a rosbag): busy processes at normal priority, for the
    # floor and the service alike, which end by themselves after the run in any case.
    hogs = [subprocess.Popen([sys.executable, "-c", f"import time\ne = time.monotonic() + {2 * seconds + 90}\n"
                              "while time.monotonic() < e: pass"]) for _ in range(cpu_load)]  # fmt: skip
    try:
        floor = _floor(seconds, rate_hz, robot.config.dt_s, service.loop.realtime, service.teleop.inbox_size)
    except BaseException:
        for hog in hogs:
            hog.kill()
        raise
    tmp = Path(tempfile.mkdtemp(prefix="adaptor-latency-"))
    port, op_port = _port(), _port()
    service = service.model_copy(update={
        "zenoh": service.zenoh.model_copy(update={"listen": [f"tcp/127.0.0.1:{port}"],
                                                  "connect": [f"tcp/127.0.0.1:{op_port}"]}),
        "storage": service.storage.model_copy(update={"data_dir": str(tmp)}),
        "safety_log_dir": str(tmp / "safety"),
    })  # fmt: skip
    sim = None
    if devices == "external":
        base = free_base_port(len(robot.arm_specs))
        service = service.model_copy(update={"virtual": service.virtual.model_copy(
            update={"base_port": base, "link_dir": str(tmp)})})  # fmt: skip
        sim = _start_sim(robot.config.robot, service.virtual)
    prefix = f"adaptor/{service.name or robot.config.robot}"
    operator = _start_operator(op_port, seconds, prefix, rate_hz)
    # The competitor figure: zenoh's own hop to a callback subscriber in this (loaded) process.
    observer = zenoh.open(peer_config(connect=[f"tcp/127.0.0.1:{op_port}"]))
    hops: list[float] = []
    watch = observer.declare_subscriber(f"{prefix}/teleop/left/pose", lambda _s: hops.append(time.perf_counter()))
    node = RobotService(service, robot, devices=devices)
    # "Out" is the moment the driver hands the frame to its bus (python-can ``send``): a listener
    # thread on the channel would add its own wait for the interpreter to the figure.
    bus = node.runtime.arms["left"]._bus
    frames: list[float] = []
    send = bus.send

    def timed_send(msg, timeout=None):  # noqa: ANN001, ANN202
        if msg.arbitration_id in JOINT_TARGET_IDS:
            frames.append(time.perf_counter())
        return send(msg, timeout)

    bus.send = timed_send  # type: ignore[method-assign]
    probe = _repeat_ik(node) if in_service_probe else None
    node.start()  # declares the polled pose inbox
    inbox = node.runtime.channels["left"].inbox
    drains: list[tuple[float, int]] = []  # (time, poses drained), in the loop's tick
    drain = inbox.drain

    def timed_drain():  # noqa: ANN202
        items = drain()
        if items:
            drains.append((time.perf_counter(), len(items)))
        return items

    inbox.drain = timed_drain  # type: ignore[method-assign]
    time.sleep(1.0)
    operator.stdin.write("go\n")
    operator.stdin.flush()
    puts = _operator_puts(operator, seconds)
    st = node.loop.statistics()
    events = [e.kind.value for e in node.loop.monitor.events]
    granted = node.realtime
    loop_sched = f"{granted.policy} {granted.priority}" if granted.policy == "fifo" else granted.policy
    for hog in hogs:
        hog.kill()
        hog.wait()
    watch.undeclare()
    observer.close()
    node.stop()
    if sim is not None:
        sim.terminate()
        sim.communicate(timeout=20)
    shutil.rmtree(tmp, ignore_errors=True)

    n = min(len(puts), len(hops))
    hop = (np.array(hops[:n]) - np.array(puts[:n])) * 1e3
    # The loop drains poses in the order they were put (none is lost at 72 Hz): pose i left
    # the inbox in the first drain whose running count passes i; its frame is the first 0x155
    # sent after that drain.
    drained = np.cumsum([c for _, c in drains])
    drain_t = np.array([d for d, _ in drains])
    frame_t = np.array(frames)
    lat, waits, computes = [], [], []
    for i in range(min(len(puts), int(drained[-1]) if drained.size else 0)):
        j = int(np.searchsorted(drained, i + 1))
        f = np.searchsorted(frame_t, drain_t[j])
        if f < len(frame_t):
            lat.append((frame_t[f] - puts[i]) * 1e3)
            waits.append((drain_t[j] - puts[i]) * 1e3)  # transport + the wait for the tick
            computes.append((frame_t[f] - drain_t[j]) * 1e3)  # the tick, from the drain to the frame
    if not lat or not n:
        raise SystemExit(f"bench/latency.py: no pose could be matched to a bus frame ({len(puts)} sent, "
                         f"{len(hops)} observed, {len(drains)} drains, {len(frames)} frames)")
    lat_a = np.array(lat)
    period_ms = node.loop.period_s * 1e3
    return {
        "pose_to_bus_ms_p50": float(np.percentile(lat_a, 50)), "pose_to_bus_ms_p99": float(np.percentile(lat_a, 99)),
        "control_period_ms": period_ms, "target_ms": period_ms + 0.5, "devices": devices, "operator_rate_hz": rate_hz,
        "zenoh_hop_ms_p50": float(np.percentile(hop, 50)), "zenoh_hop_ms_p99": float(np.percentile(hop, 99)),
        "put_to_drain_ms_p50": float(np.percentile(waits, 50)), "put_to_drain_ms_p99": float(np.percentile(waits, 99)),
        "drain_to_bus_ms_p50": float(np.percentile(computes, 50)), "drain_to_bus_ms_p99": float(np.percentile(computes, 99)),
        "poses": len(puts), "received": node.counters.poses, "matched": len(lat),
        "loop_period_p99_ms": st.period_p99_s * 1e3, "loop_compute_p99_ms": st.compute_p99_s * 1e3,
        "missed_deadlines": st.missed_deadlines, "safety_events": len(events), "loop_scheduling": loop_sched,
        "process_priority": granted.process_priority, "cpu_load_processes": cpu_load,
        "safety_event_kinds": ",".join(sorted(set(events))), **floor, **host,
        **({} if probe is None else {
            "service_ik_first_us_p50": float(np.median(probe[0]) * 1e6),
            "service_ik_again_us_p50": float(np.median(probe[1]) * 1e6)}),
    }  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=15.0)
    parser.add_argument("--rate-hz", type=float, default=72.1,
                        help="the operator's pose rate (72.1: a Quest's 72 Hz, its phase spread over the period)")
    parser.add_argument("--stagger", choices=("on", "off"), help="override service.yaml's loop.stagger_input")
    parser.add_argument("--devices", choices=("virtual", "external"), default="virtual",
                        help="virtual: devices in the service process; external: an adaptor sim process")
    parser.add_argument("--realtime", choices=("off", "loop", "process"),
                        help="instead of service.yaml's loop.realtime: off (the normal scheduler), loop (the loop's "
                             "thread SCHED_FIFO 50, its feedback threads 49), process (and every other thread "
                             "SCHED_RR 40)")
    parser.add_argument("--cpu-load", type=int, default=0, metavar="N",
                        help="N busy processes at normal priority during the run (another program's load)")
    parser.add_argument("--switch-interval-ms", type=float, help="sys.setswitchinterval for this run")
    parser.add_argument("--in-service-probe", action="store_true",
                        help="run every left-arm IK step of the loop twice and report both durations (the tick's "
                             "cold call, the same work warm); adds one IK step to each tick, so the latency figures "
                             "of such a run are not the product's")
    parser.add_argument("--operator", type=int, metavar="PORT", help=argparse.SUPPRESS)  # the child process
    parser.add_argument("--prefix", default="adaptor/piper", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.operator is not None:
        _operator(args.operator, args.seconds, args.prefix, args.rate_hz)
        return
    if args.switch_interval_ms is not None:
        sys.setswitchinterval(args.switch_interval_ms / 1e3)
    if not args.rate_hz > 0:
        parser.error(f"--rate-hz must be > 0, got {args.rate_hz}")
    r = run(args.seconds, None if args.stagger is None else args.stagger == "on", args.devices, args.rate_hz,
            args.realtime, args.cpu_load, args.in_service_probe)
    print(f"Teleop latency through adaptor serve: PIPER, virtual CAN, zenoh on 127.0.0.1, {args.rate_hz:g} Hz poses, "
          f"devices {args.devices}, loop thread {r['loop_scheduling']}, other threads "
          f"{'rr ' + str(r['process_priority']) if r['process_priority'] else 'other'}, {args.cpu_load} busy processes, "
          f"{args.seconds:g} s "
          f"({platform.machine()}, Python {platform.python_version()})")  # fmt: skip
    print(f"{'stage':44s}{'median ms':>10s}{'p99 ms':>10s}")
    print(f"{'zenoh hop (put -> a callback in this process)':44s}{r['zenoh_hop_ms_p50']:10.3f}{r['zenoh_hop_ms_p99']:10.3f}")
    print(f"{'floor: put -> drained by a loop doing nothing':44s}{r['floor_put_to_drain_ms_p50']:10.3f}"
          f"{r['floor_put_to_drain_ms_p99']:10.3f}")
    print(f"{'pose put -> first CAN joint frame (0x155)':44s}{r['pose_to_bus_ms_p50']:10.3f}{r['pose_to_bus_ms_p99']:10.3f}")
    print(f"{'  of which put -> drained by a tick':44s}{r['put_to_drain_ms_p50']:10.3f}{r['put_to_drain_ms_p99']:10.3f}")
    print(f"{'  of which drained -> frame (tick compute)':44s}{r['drain_to_bus_ms_p50']:10.3f}{r['drain_to_bus_ms_p99']:10.3f}")
    print(f"{'host: one IK step back to back (us)':44s}{r['ik_back_to_back_us_p50']:10.1f}{r['ik_back_to_back_us_p99']:10.1f}")
    print(f"{'host: the same IK step one period apart (us)':44s}{r['ik_one_period_apart_us_p50']:10.1f}"
          f"{r['ik_one_period_apart_us_p99']:10.1f}")
    if "service_ik_first_us_p50" in r:
        print(f"{'in the service: IK step in the tick (us)':44s}{r['service_ik_first_us_p50']:10.1f}")
        print(f"{'in the service: the same step again (us)':44s}{r['service_ik_again_us_p50']:10.1f}")
    print(f"control period {r['control_period_ms']:.1f} ms; target p99 <= {r['target_ms']:.1f} ms; "
          f"{r['matched']}/{r['poses']} poses matched; loop period p99 {r['loop_period_p99_ms']:.2f} ms, "
          f"compute p99 {r['loop_compute_p99_ms']:.2f} ms, missed deadlines {r['missed_deadlines']}, "
          f"safety events {r['safety_events']} ({r['safety_event_kinds'] or 'none'})")  # fmt: skip
    # A probed run's latency is not the product's: it must not stand in latency.json.
    out = ROOT / "bench" / "results" / ("latency_probe.json" if args.in_service_probe else "latency.json")
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(r, indent=1) + "\n")
    print(f"wrote {out.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
