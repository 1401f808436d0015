"""Deadline misses of N robot services on one host: is this PC fast enough for a fleet?

    python bench/fleet.py [--robots 1 2 3] [--seconds 15] [--fault-bounds] [--policy RUN|replay|off]

For each N in ``--robots``, N ``adaptor serve --config <tmp service.yaml>`` processes run side by
side, each with the PIPER of config/robots/piper.yaml on ``devices: virtual`` (the real CAN
driver on python-can ``virtual`` channels, in the service's process) at the robot's control rate
(200 Hz), with the product's safety bounds (``--fault-bounds``: the looser ones tests/test_fleet.py
uses on a 2-core host, feedback timeout 0.1 s and 60 missed deadlines in a row; the feedback-loss
share is not relaxed).
Each service has its own data dir (so its own intents.sqlite and, for a local queue, its own
tasks.sqlite), its own safety log dir and its own zenoh peer listening on
tcp/127.0.0.1:<free port>; multicast and gossip scouting are off, no service connects to another.
The task queue: each service has its own (``queue: local`` is ``<data dir>/tasks.sqlite``, and the
data dirs are separate), nothing is queued, so each loop serves teleop only while its idle task
worker polls its empty queue, as an idle fleet member's would. ``assist`` is taken from
config/service.yaml (``--policy`` overrides its ``policy``: a run folder, ``replay``, or ``off``
for no task worker and no queue at all); the header line says which.

Each service has its own name, ``piper-1`` .. ``piper-N`` (``service.yaml`` ``name``), as the
robots of a fleet must: its keys are ``adaptor/piper-<i>/...``. One operator zenoh session (peer,
scouting off, connected to every service's endpoint) streams 60 Hz PoseStamped + Joy to every
robot's left arm (deadman held: each loop does real teleop work, filter, IK, Ruckig, as
bench/latency.py does for one) and samples each robot's ``{"cmd": "status"}`` on its own
command key.

Measured, after a warm-up (``--warmup``, 2 s) with the stream running: per robot, between two
status samples ``--seconds`` apart, the ticks run and the deadlines missed (``loop.ticks``,
``loop.missed_deadlines``: a deadline is missed when a tick starts a whole period or more late;
the loop then skips it, so ``deadline_miss_pct = missed / (ticks + missed) * 100`` is the share of
the periods in which no tick ran), the tick rate over the window, and the loop's own period and
compute-time p99 at the second sample (its window is the last ``loop.statistics_window`` ticks,
10 s at 200 Hz). A stop latched before the window (the start-up of N processes at once, the
operator connecting) is reset and the deadman pressed again, up to three warm-ups, so the window
starts with every left arm tracking. Whether it stays so is part of the result: the share of
status samples (every 0.5 s) in the window with the left arm tracking, and the mode and teleop
state at the end (with the product bounds, 5 deadlines missed in a row latch a protective stop and
late or missing arm feedback an emergency stop, either of which ends that robot's teleop work; a
stop in the window is reported, not reset). No timing is asserted.

Writes bench/results/fleet.json (flat): robots (the largest N), deadline_miss_pct (all robots at
that N), deadline_miss_pct_n<N>, period_p99_ms_n<N> and compute_p99_ms_n<N> (worst robot),
stopped_n<N> (robots not tracking at the end), tracked_pct_n<N> (mean share of the window the left
arms tracked the operator), cpu_count, seconds, control_rate_hz, fault_bounds.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import zenoh  # noqa: E402

from controller.ros_msgs import JoyInput, encode_joy, encode_pose_stamped  # noqa: E402
from drivers import Pose  # noqa: E402
from policies.transport import peer_config  # noqa: E402

ROBOT_FILE = ROOT / "config" / "robots" / "piper.yaml"
NAME = "piper-{}"  # robot i's name (1-based)
ARM = "left"
TELEOP_HZ = 60.0
STOPS = ("protective_stop", "estop")
TRACK_SAMPLE_S = 0.5
WARMUP_TRIES = 3
STOP_TIMEOUT_S = 20.0
TERM_REPEAT_S = 5.0  # a clean stop takes about a second (settle 0.5 s, threads joined, arms disabled)


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@dataclass
class Service:
    """One ``adaptor serve`` process of the run."""

    index: int
    name: str
    endpoint: str
    config: Path
    log_path: Path
    proc: subprocess.Popen[bytes] | None = None
    log: TextIO | None = None

    def log_tail(self, lines: int = 30) -> str:
        try:
            return "".join(self.log_path.read_text(errors="replace").splitlines(keepends=True)[-lines:])
        except OSError:
            return "(no log)"


def _assist(policy: str | None) -> dict[str, Any]:
    """config/service.yaml's ``assist``, with ``policy`` overriding (``off``: no worker) and a
    relative run folder made absolute (the service files are written elsewhere)."""
    assist = dict(yaml.safe_load((ROOT / "config" / "service.yaml").read_text()).get("assist") or {})
    if policy == "off":
        return {"policy": None, "queue": "off"}
    if policy is not None:
        assist["policy"] = policy
    run = assist.get("policy")
    if run not in (None, "replay") and not Path(run).expanduser().is_absolute():
        # from the command line: relative to the working directory; from service.yaml: to its folder
        assist["policy"] = str((Path.cwd() if policy is not None else ROOT / "config") / run)
    return assist


def _assist_text(assist: dict[str, Any]) -> str:
    policy = assist.get("policy") or assist.get("remote_policy")
    if assist.get("queue") == "off" or policy is None:
        return "off"
    queue = assist.get("queue", "local")
    return f"{Path(policy).name}, {queue} queue{' per service' if queue == 'local' else ''}"


def _write_service(tmp: Path, n: int, i: int, fault_bounds: bool, policy: str | None) -> Service:
    """A service file like tests/test_fleet.py's: config/service.yaml with its own endpoints and dirs."""
    cfg = yaml.safe_load((ROOT / "config" / "service.yaml").read_text())
    robot_path = ROBOT_FILE
    if fault_bounds:
        robot = yaml.safe_load(ROBOT_FILE.read_text())
        robot["safety"].update({"feedback_timeout_s": 0.1, "max_missed_deadlines": 60})
        robot_path = tmp / f"robot-{i}.yaml"
        robot_path.write_text(yaml.safe_dump(robot))
    name = NAME.format(i + 1)
    endpoint = f"tcp/127.0.0.1:{_port()}"
    cfg["robot_config"] = str(robot_path)
    cfg["name"] = name
    cfg["devices"] = "virtual"
    cfg["zenoh"] = {"listen": [endpoint], "connect": [], "mode": "peer", "multicast_scouting": False,
                    "gossip_scouting": False}  # fmt: skip
    cfg["virtual"] = {"base_port": 20000 + _port() % 20000}  # unused by the in-process PIPER; unique anyway
    cfg["storage"] = {"data_dir": str(tmp / f"data-{i}")}
    cfg["safety_log_dir"] = str(tmp / f"safety-{i}")
    cfg["assist"] = _assist(policy)
    path = tmp / f"service-{i}.yaml"
    path.write_text(yaml.safe_dump(cfg))
    return Service(i, name, endpoint, path, tmp / f"serve-{i}.log")


def _start(svc: Service, bound_s: float) -> None:
    svc.log = svc.log_path.open("w")
    cmd = [sys.executable, "-m", "controller.cli", "serve", "--config", str(svc.config), "--seconds", f"{bound_s:.0f}"]
    # Own session: a Ctrl-C reaches only this script, which then stops the services in order.
    env = {**os.environ, "PYTHONFAULTHANDLER": "1"}
    svc.proc = subprocess.Popen(cmd, cwd=ROOT, stdout=svc.log, stderr=subprocess.STDOUT, start_new_session=True,
                                env=env)  # fmt: skip


def _wait_ready(services: list[Service], timeout_s: float) -> None:
    """Until every service printed its start line (after ``RobotService.start``: loop running, zenoh declared)."""
    end = time.monotonic() + timeout_s
    pending = list(services)
    while pending:
        for svc in list(pending):
            assert svc.proc is not None
            if svc.proc.poll() is not None:
                raise RuntimeError(f"service {svc.index + 1} exited with {svc.proc.returncode} while starting:\n"
                                   f"{svc.log_tail()}")  # fmt: skip
            if f"adaptor serve: {svc.name} " in svc.log_path.read_text(errors="replace"):
                pending.remove(svc)
        if pending and time.monotonic() > end:
            raise RuntimeError(f"services {[s.index + 1 for s in pending]} not ready after {timeout_s:.0f} s:\n"
                               f"{pending[0].log_tail()}")  # fmt: skip
        time.sleep(0.1)


def _stop(services: list[Service]) -> None:
    """SIGTERM all, wait (the service brings its arms to rest and closes), kill what is left.

    A SIGTERM the kernel hands to one of a service's other threads does not wake its main
    thread's ``stop.wait`` (controller/cli.py; CPython runs the handler only when the main thread
    next runs bytecode), so one not stopping within ``TERM_REPEAT_S`` is sent SIGTERM again.
    """
    for svc in services:
        if svc.proc is not None and svc.proc.poll() is None:
            svc.proc.send_signal(signal.SIGTERM)
    end = time.monotonic() + STOP_TIMEOUT_S
    for svc in services:
        if svc.proc is None:
            continue
        terms = 1
        while True:
            try:
                svc.proc.wait(timeout=max(0.1, min(TERM_REPEAT_S, end - time.monotonic())))
                break
            except subprocess.TimeoutExpired:
                if time.monotonic() >= end:
                    break
                svc.proc.send_signal(signal.SIGTERM)
                terms += 1
        if svc.proc.poll() is None:
            # SIGABRT first: faulthandler (PYTHONFAULTHANDLER) writes every thread's stack to the log
            svc.proc.send_signal(signal.SIGABRT)
            try:
                svc.proc.wait(timeout=3.0)
            except subprocess.TimeoutExpired:
                svc.proc.kill()
                svc.proc.wait(timeout=5.0)
            print(f"  service {svc.index + 1} did not stop in {STOP_TIMEOUT_S:.0f} s after {terms} SIGTERMs: "
                  f"aborted; its threads (log {svc.log_path}):\n{svc.log_tail(60)}", flush=True)  # fmt: skip
        elif terms > 1:
            print(f"  service {svc.index + 1} stopped after {terms} SIGTERMs (the first did not wake it)", flush=True)
        if svc.log is not None:
            svc.log.close()
            svc.log = None


def _command_all(op: zenoh.Session, services: list[Service], request: dict[str, Any],
                 timeout_s: float = 3.0) -> dict[int, dict[str, Any]]:
    """Send ``request`` to every service's command key; service index -> reply (those that answered)."""
    pending = {s.index: op.get(f"adaptor/{s.name}/command", payload=json.dumps(request).encode(), timeout=timeout_s)
               for s in services}  # fmt: skip
    out: dict[int, dict[str, Any]] = {}
    for index, replies in pending.items():
        for reply in replies:
            if reply.ok is not None:
                out[index] = json.loads(reply.ok.payload.to_bytes())
    return out


def _status_all(op: zenoh.Session, services: list[Service], timeout_s: float) -> dict[int, dict[str, Any]]:
    """Every service's ``status`` (retried until all answered or ``timeout_s``)."""
    got: dict[int, dict[str, Any]] = {}
    end = time.monotonic() + timeout_s
    while True:
        missing = [s for s in services if s.index not in got]
        for index, reply in _command_all(op, missing, {"cmd": "status"}).items():
            if reply.get("ok"):
                got[index] = reply["status"]
        if len(got) == len(services) or time.monotonic() > end:
            break
        time.sleep(0.1)
    missing_names = [s.name for s in services if s.index not in got]
    if missing_names:
        raise RuntimeError(f"no status from {missing_names}; peers seen: {[str(z) for z in op.info.peers_zid()]}")
    return got


class Operator(threading.Thread):
    """60 Hz left-arm poses and joy to every robot (a put per robot), deadman held after a few
    released frames (a press edge engages; after a stop only a new press moves the arm)."""

    def __init__(self, session: zenoh.Session, services: list[Service]) -> None:
        super().__init__(name="fleet-operator", daemon=True)
        self.pose_pubs = [session.declare_publisher(f"adaptor/{s.name}/teleop/{ARM}/pose") for s in services]
        self.joy_pubs = [session.declare_publisher(f"adaptor/{s.name}/teleop/{ARM}/joy") for s in services]
        self.stop_event = threading.Event()
        self.sent = 0
        self._release_until = 5  # frames sent with the deadman released

    def _joy(self, pressed: bool) -> None:
        payload = encode_joy(JoyInput(time.time(), (0.0,), (1 if pressed else 0, 0)))
        for pub in self.joy_pubs:
            pub.put(payload)

    def run(self) -> None:
        base = np.array([0.3, 0.2, 1.0])  # the hand's own frame: the clutch maps it onto the TCP
        quat = np.array([1.0, 0.0, 0.0, 0.0])
        t0 = time.monotonic()
        k = 0
        while not self.stop_event.is_set():
            t = time.monotonic() - t0
            self._joy(k >= self._release_until)
            p = base + 0.02 * np.array([np.sin(0.5 * t), 0.0, 1.0 - np.cos(0.5 * t)])  # gentle circle
            payload = encode_pose_stamped(Pose(p, quat, time.time()))
            for pub in self.pose_pubs:
                pub.put(payload)
            k += 1
            self.sent = k
            self.stop_event.wait(max(0.0, t0 + k / TELEOP_HZ - time.monotonic()))
        for _ in range(3):  # let go: the arms disengage and come to rest before the SIGTERM
            self._joy(False)
            time.sleep(1.0 / TELEOP_HZ)

    def reclutch(self) -> None:
        """Release the deadman for a few frames, then press it again (after a stop is reset)."""
        self._release_until = self.sent + 5

    def close(self) -> None:
        self.stop_event.set()
        if self.is_alive():
            self.join(timeout=5.0)
        for pub in (*self.pose_pubs, *self.joy_pubs):
            pub.undeclare()


def _faults(status: dict[str, Any]) -> str:
    """``ESTOP stale_feedback:left: newest ...`` -> ``ESTOP stale_feedback:left``, comma-joined."""
    kinds = [" ".join(f.split(" ", 2)[:2]).rstrip(":") for f in status["safety"]["faults"]]
    return ", ".join(kinds) or "none"


def _finite(x: float) -> float | None:
    return x if isinstance(x, (int, float)) and math.isfinite(x) else None


def run_fleet(n: int, seconds: float, warmup_s: float, start_timeout_s: float, fault_bounds: bool,
              policy: str | None, tmp: Path) -> list[dict[str, Any]]:  # fmt: skip
    """N services, one operator; one row per robot."""
    folder = tmp / f"n{n}"
    folder.mkdir()
    services = [_write_service(folder, n, i, fault_bounds, policy) for i in range(n)]
    bound_s = start_timeout_s + warmup_s + seconds + 60.0  # a service left behind stops by itself
    op: zenoh.Session | None = None
    operator: Operator | None = None
    try:
        for svc in services:
            _start(svc, bound_s)
        t_start = time.monotonic()
        _wait_ready(services, start_timeout_s)
        print(f"  N={n}: {n} service(s) ready in {time.monotonic() - t_start:.1f} s", flush=True)
        op = zenoh.open(peer_config(connect=[s.endpoint for s in services]))
        first = _status_all(op, services, 10.0)
        if any(st["mode"] in STOPS for st in first.values()):
            # start-up load (N processes importing at once) can latch a stop before any operator input
            print("  start-up stops (reset): " + "; ".join(f"robot {i + 1} {st['mode']} ({_faults(st)})"
                                                           for i, st in sorted(first.items()) if st["mode"] in STOPS),
                  flush=True)  # fmt: skip
            _command_all(op, services, {"cmd": "reset"})
            time.sleep(0.5)
        operator = Operator(op, services)
        operator.start()
        for attempt in range(1, WARMUP_TRIES + 1):
            time.sleep(warmup_s)
            s0 = _status_all(op, services, 5.0)
            lost = {i: st for i, st in s0.items() if st["arms"][ARM]["teleop"] != "tracking"}
            if not lost or attempt == WARMUP_TRIES:
                break
            # A stop in the warm-up (the operator's connection, the other services' start-up):
            # reset, press the deadman again and warm up again, so the window measures teleop work.
            print(f"  warm-up {attempt}: not tracking: " + "; ".join(
                f"robot {i + 1} {st['mode']}/{st['arms'][ARM]['teleop']} ({_faults(st)})" for i, st in sorted(lost.items())
            ) + ": reset, clutch again", flush=True)  # fmt: skip
            if any(st["mode"] in STOPS for st in lost.values()):
                _command_all(op, services, {"cmd": "reset"})
                time.sleep(0.3)
            operator.reclutch()
        end = time.monotonic() + seconds
        tracked = {s.index: [0, 0] for s in services}  # samples tracking, samples
        while time.monotonic() < end:
            for svc in services:
                assert svc.proc is not None
                if svc.proc.poll() is not None:
                    raise RuntimeError(f"service {svc.index + 1} exited with {svc.proc.returncode} while measured:\n"
                                       f"{svc.log_tail()}")  # fmt: skip
            time.sleep(min(TRACK_SAMPLE_S, max(0.0, end - time.monotonic())))
            if end - time.monotonic() > 0.1:  # how much of the window each left arm followed the operator
                for i, st in _status_all(op, services, 1.0).items():
                    tracked[i][0] += st["arms"][ARM]["teleop"] == "tracking"
                    tracked[i][1] += 1
        s1 = _status_all(op, services, 5.0)
    finally:
        if operator is not None:
            operator.close()
            time.sleep(0.3)
        if op is not None:
            op.close()
        _stop(services)
    rows = []
    for svc in services:
        a, b = s0[svc.index], s1[svc.index]
        ticks = b["loop"]["ticks"] - a["loop"]["ticks"]
        missed = b["loop"]["missed_deadlines"] - a["loop"]["missed_deadlines"]
        dt = b["time_s"] - a["time_s"]
        assert svc.proc is not None
        rows.append({
            "n": n, "robot": svc.index + 1, "rate_hz": ticks / dt if dt > 0 else float("nan"),
            "ticks": ticks, "missed": missed,
            "miss_pct": 100.0 * missed / (ticks + missed) if ticks + missed else float("nan"),
            "period_p99_ms": b["loop"]["period_p99_ms"], "compute_p99_ms": b["loop"]["compute_p99_ms"],
            "mode": b["mode"], "teleop": b["arms"][ARM]["teleop"], "poses": b["counters"]["poses"],
            "tracking_at_start": a["arms"][ARM]["teleop"] == "tracking",
            "tracked_pct": 100.0 * tracked[svc.index][0] / tracked[svc.index][1] if tracked[svc.index][1] else float("nan"),
            "faults": _faults({"safety": {"faults": [f for f in b["safety"]["faults"] if f not in a["safety"]["faults"]]}}),
            "returncode": svc.proc.returncode,
        })  # fmt: skip
    return rows


def _all_row(rows: list[dict[str, Any]]) -> dict[str, Any]:
    ticks = sum(r["ticks"] for r in rows)
    missed = sum(r["missed"] for r in rows)
    stopped = sum(r["teleop"] != "tracking" or r["mode"] in STOPS for r in rows)
    return {
        "n": rows[0]["n"], "robot": "all", "rate_hz": float(np.mean([r["rate_hz"] for r in rows])),
        "ticks": ticks, "missed": missed, "miss_pct": 100.0 * missed / (ticks + missed) if ticks + missed else float("nan"),
        "period_p99_ms": max(r["period_p99_ms"] for r in rows), "compute_p99_ms": max(r["compute_p99_ms"] for r in rows),
        "mode": f"{len(rows) - stopped}/{len(rows)} tracking", "teleop": "", "stopped": stopped,
        "tracked_pct": float(np.mean([r["tracked_pct"] for r in rows])),
        "poses": sum(r["poses"] for r in rows),
    }  # fmt: skip


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--robots", type=int, nargs="+", default=[1, 2, 3], help="fleet sizes to run, in turn")
    parser.add_argument("--seconds", type=float, default=15.0, help="measured window per fleet size")
    parser.add_argument("--warmup", type=float, default=2.0, help="teleop streaming before the first sample [s]")
    parser.add_argument("--start-timeout", type=float, default=120.0, help="for all services to start [s]")
    parser.add_argument("--fault-bounds", action="store_true",
                        help="the fault suite's safety bounds (feedback 0.1 s, 60 missed deadlines) instead of the product's")
    parser.add_argument("--policy", help="assist.policy of every service: a run folder, replay, or off "
                        "(no task worker, no queue); default: config/service.yaml's")
    parser.add_argument("--keep", action="store_true", help="keep the temporary folder (service files, logs)")
    args = parser.parse_args()
    if any(n < 1 for n in args.robots) or args.seconds <= 0:
        parser.error("--robots must be >= 1 and --seconds > 0")
    # SIGTERM to this script: unwind through the finally blocks, so no service is left behind.
    signal.signal(signal.SIGTERM, _interrupt)
    rate = yaml.safe_load(ROBOT_FILE.read_text())["control_rate_hz"]
    cpus = os.cpu_count() or 0
    assist_text = _assist_text(_assist(args.policy))
    tmp = Path(tempfile.mkdtemp(prefix="adaptor-fleet-"))
    print(f"Fleet: N x adaptor serve (PIPER, virtual CAN, {rate:g} Hz, "
          f"{'fault-suite' if args.fault_bounds else 'product'} safety bounds, assist {assist_text}), "
          f"60 Hz teleop to every left arm "
          f"over zenoh tcp/127.0.0.1; {args.seconds:g} s after {args.warmup:g} s warm-up; "
          f"cpu_count {cpus}, load average {os.getloadavg()[0]:.2f} at start "
          f"({platform.machine()}, Python {platform.python_version()})", flush=True)  # fmt: skip
    results: dict[int, list[dict[str, Any]]] = {}
    ok = False
    try:
        for n in args.robots:
            rows = run_fleet(n, args.seconds, args.warmup, args.start_timeout, args.fault_bounds, args.policy, tmp)
            results[n] = rows + [_all_row(rows)]
            for r in rows:
                if r["returncode"] not in (0, None):
                    print(f"  N={n} robot {r['robot']}: adaptor serve exited with {r['returncode']}", flush=True)
                if r["faults"] != "none":
                    print(f"  N={n} robot {r['robot']}: latched in the window: {r['faults']}", flush=True)
                if not r["tracking_at_start"]:
                    print(f"  N={n} robot {r['robot']}: not tracking at the window's start "
                          f"(after {WARMUP_TRIES} warm-ups)", flush=True)  # fmt: skip
        ok = True
    except KeyboardInterrupt:
        print("interrupted: services stopped", file=sys.stderr)
    except RuntimeError as err:
        print(f"bench/fleet.py: {err}", file=sys.stderr)
    finally:
        failed = any(r.get("returncode") not in (0, None) for rows in results.values() for r in rows)
        if ok and not args.keep and not failed:
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            print(f"service files and logs kept in {tmp}", file=sys.stderr)
    if not results:
        raise SystemExit(1)

    head = (f"{'N':>3s} {'robot':>5s} {'rate Hz':>8s} {'ticks':>7s} {'missed':>7s} {'miss %':>7s} "
            f"{'period p99 ms':>14s} {'compute p99 ms':>15s} {'tracked %':>9s}  {'mode at end':<16s}{'left arm':<10s}")  # fmt: skip
    print(head)
    print("-" * len(head))
    for rows in results.values():
        for r in rows:
            print(f"{r['n']:3d} {r['robot']!s:>5s} {r['rate_hz']:8.1f} {r['ticks']:7d} {r['missed']:7d} "
                  f"{r['miss_pct']:7.2f} {r['period_p99_ms']:14.2f} {r['compute_p99_ms']:15.2f} {r['tracked_pct']:9.0f}  "
                  f"{r['mode']:<16s}{r['teleop']:<10s}")  # fmt: skip
    print(f"cpu_count {cpus}; miss % = missed / (ticks + missed) * 100; p99s: each loop's last statistics "
          f"window; tracked %: status samples ({TRACK_SAMPLE_S:g} s apart) in the window with the left arm "
          f"tracking the operator; left arm: its teleop state at the end")  # fmt: skip

    if not ok:
        raise SystemExit(1)  # an incomplete run does not replace bench/results/fleet.json
    largest = max(results)
    out_d: dict[str, Any] = {"robots": largest, "deadline_miss_pct": _finite(results[largest][-1]["miss_pct"]),
                             "cpu_count": cpus, "seconds": args.seconds, "control_rate_hz": rate,
                             "fault_bounds": args.fault_bounds, "assist": assist_text}  # fmt: skip
    for n, rows in results.items():
        total = rows[-1]
        out_d[f"deadline_miss_pct_n{n}"] = _finite(total["miss_pct"])
        out_d[f"period_p99_ms_n{n}"] = _finite(total["period_p99_ms"])
        out_d[f"compute_p99_ms_n{n}"] = _finite(total["compute_p99_ms"])
        out_d[f"stopped_n{n}"] = total["stopped"]
        out_d[f"tracked_pct_n{n}"] = _finite(total["tracked_pct"])
    out = ROOT / "bench" / "results" / "fleet.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(out_d, indent=1) + "\n")
    print(f"wrote {out.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
