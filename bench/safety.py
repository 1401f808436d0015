"""Safety benchmark: monitor cost per tick, and e-stop reaction of the simulated arm, per robot.

    python bench/safety.py [--seconds 60] [--robots piper realman aloha]

1. **Monitor cost.** Bimanual teleop, lock-step with the MuJoCo physics (``build_runtime(...,
   realtime=False)``, in-process arms): two simulated operators (expert preset, 72 Hz, jittered)
   draw squares with both hands, as bench/loop.py does. The monitor (both arms: watchdogs,
   lookahead, singularity, proximity between and within the arms, workspace where a robot
   configures one, the P/V/A/J limit filter, events) is timed per tick as the loop calls it:
   ``SafetyMonitor.observe`` after the reads plus ``SafetyMonitor.limit`` before the writes.
   A second run with the same seeds times its parts: ``filters[arm].step`` and ``_lookahead``
   (per arm per call), each scale provider's ``scales`` (both arms per call), and the rest
   (check minus its parts, per tick; the part medians need not add up to the total's).
   Reference point, timed in the first run on the same commands every tick (order
   alternating with the monitor's): a *naive clip monitor* (what a minimal teleop stack does:
   ``np.clip`` the position into the envelope, clip the step to ``v_max dt``, build the
   commands) - no acceleration or jerk limit, no geometry, no watchdogs. It is not a competitor
   with the same guarantees (no pip-installable MoveIt Servo here); it is the floor.
2. **E-stop reaction.** Lock-step, left arm. An assisted source (``loop.set_source``) commands
   J1 (the base yaw: the most TCP travel per rad) to its far end; once the command stream is at
   the velocity limit and the simulated joint within 2 % of it (its mean speed over the last
   tick: the servo target steps once a tick, so ``qvel`` ripples), ``loop.estop("bench")`` is called
   just before a tick (so no waiting for the next tick is included). From there, sampled every
   physics step (2 ms): time and ticks until the simulated joint's velocity (MuJoCo ``qvel``)
   is below 0.01 rad/s for good (1.5 s watched), joint travel [rad] and TCP path length [mm]
   (forward kinematics of the physics' joints) until then. Beside it: the command stream's stop
   (ticks until ``monitor.filters[arm].at_rest()``; the loop disables the arm then, the
   in-process arm's brakes hold it where it is), the exact discrete jerk-limited stop
   (a fresh ``JointLimitFilter`` reset to the stream's state at the e-stop, stepped with
   ``stop_step`` to rest) and the closed form from rest acceleration, ``v/A + A/J`` and
   ``v^2/2A + vA/2J``.

Lock-step timing: the loop is driven to absolute deadlines ``t0 + k dt`` (as ``ControlLoop.run``
does). Physics steps are 2 ms, so a 5 ms tick lasts 4 or 6 ms of simulated time, 5 ms on
average; ``sleep_until(now + dt)`` instead would make every 5 ms tick 6 ms long (the arms
would move 20 % more simulated time per tick than the controller plans for).

Writes bench/results/safety.json: monitor_us_p50/p99 (PIPER, the default robot) and
monitor_us_p50_<robot>/p99_<robot>, naive_clip_us_*, parts; per robot estop_ms_, estop_mm_,
estop_ticks_, estop_rad_, estop_theory_ms_ (+ command-stream, exact and closed-form figures).
"""

from __future__ import annotations

import argparse
import functools
import json
import logging
import os
import platform
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import mujoco  # noqa: E402

from controller.config import load_robot_config, load_service_config  # noqa: E402
from controller.robot import RobotRuntime, build_runtime  # noqa: E402
from controller.teleop import OperatorInput  # noqa: E402
from drivers import ArmLifecycle, JointCommand, JointState  # noqa: E402
from safety.limits import JointLimitFilter  # noqa: E402
from sim.mujoco_sim import PHYSICS_DT_S  # noqa: E402
from sim.operator import OperatorProficiency, SimulatedOperator, square_path  # noqa: E402

ROBOTS = ("piper", "realman", "aloha")
WARMUP = 50  # samples dropped from each series (first calls: caches)
REST_RAD_S = 0.01  # "zero velocity" of the simulated joint
WATCH_S = 1.5  # how long after the e-stop the physics is watched


def _runtime(robot: str, workspace: bool = True) -> RobotRuntime:
    """The robot's service runtime in lock-step; ``workspace=False`` drops its TCP boxes (the
    e-stop run swings J1 at full speed, which carries the TCP out of its box: the box would
    slow it first, and the stop measured would not be one from full speed)."""
    service, _ = load_service_config(ROOT / "config" / "service.yaml")
    loaded = load_robot_config(ROOT / "config" / "robots" / f"{robot}.yaml")
    if not workspace:
        safety = loaded.config.safety.model_copy(update={"workspace": {}})
        loaded = type(loaded)(loaded.path, loaded.config.model_copy(update={"safety": safety}), loaded.description,
                              loaded.arm_specs, loaded.buses)  # fmt: skip
    return build_runtime(service, loaded, realtime=False)


def _operators(runtime: RobotRuntime, start_s: float, seconds: float) -> dict[str, SimulatedOperator]:
    ops = {}
    for i, (name, channel) in enumerate(runtime.channels.items()):
        tcp = channel.ik.forward(channel.q_target)
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, tcp.rotation.reshape(9))
        squares = int(np.ceil(seconds / 6.0)) + 1  # one square every 6 s, longer than the run (hesitations)
        path = square_path(tcp.translation + np.array([0.05, 0.0, 0.05]), quat, side_m=0.1, plane="xz",
                           duration_s=6.0 * squares, hold_s=0.3)
        ops[name] = SimulatedOperator(path, OperatorProficiency.expert(), seed=i, start_s=start_s)
    return ops


class NaiveClipMonitor:
    """The reference point: clip each position into the envelope and each step to ``v_max dt``."""

    def __init__(self, runtime: RobotRuntime) -> None:
        margin = runtime.monitor.config.position_margin_rad
        self.dt_s = runtime.loop.period_s
        self.lo = {a: s.limits.position_min_rad + margin for a, s in runtime.robot.arm_specs.items()}
        self.hi = {a: s.limits.position_max_rad - margin for a, s in runtime.robot.arm_specs.items()}
        self.step = {a: s.limits.velocity_max_rad_s * self.dt_s for a, s in runtime.robot.arm_specs.items()}
        self.q = {a: f.q_rad for a, f in runtime.monitor.filters.items()}

    def check(self, commands: dict[str, JointCommand]) -> dict[str, JointCommand]:
        out = {}
        for arm, cmd in commands.items():
            prev = self.q[arm]
            step = self.step[arm]
            q = prev + np.clip(np.clip(cmd.position_rad, self.lo[arm], self.hi[arm]) - prev, -step, step)
            self.q[arm] = q
            out[arm] = JointCommand(cmd.stamp_s, q, (q - prev) / self.dt_s, cmd.gripper_position_m)
        return out


def _wrap(owner: object, name: str, sink: list[float], tick_sum: list[float]) -> None:
    original = getattr(owner, name)

    @functools.wraps(original)
    def timed(*args, **kwargs):  # noqa: ANN002, ANN003, ANN202
        t0 = time.perf_counter()
        result = original(*args, **kwargs)
        dt = time.perf_counter() - t0
        sink.append(dt)
        tick_sum[0] += dt
        return result

    setattr(owner, name, timed)


def monitor_cost(robot: str, seconds: float, parts: bool) -> tuple[dict[str, list[float]], dict[str, int]]:
    """Per-tick times [s] of the monitor (and the naive clip, or the parts) over a teleop
    run, and the safety events the run raised (kind -> count)."""
    runtime = _runtime(robot)
    loop, monitor = runtime.loop, runtime.monitor
    series: dict[str, list[float]] = defaultdict(list)
    in_parts = [0.0]
    try:
        loop.start()
        naive = NaiveClipMonitor(runtime)
        if parts:
            for f in monitor.filters.values():
                _wrap(f, "step", series["filter step (one arm)"], in_parts)
            for p in monitor.scale_providers:
                label = type(p).__name__.removesuffix("Scale").lower()
                _wrap(p, "scales", series[f"{label} (both arms)"], in_parts)
            _wrap(monitor, "_lookahead", series["lookahead (one arm)"], in_parts)
        # The loop calls the monitor twice a tick: observe (the watchdogs, right after the
        # reads) and limit (the commands); a tick's monitor time is the sum.
        observe, limit = monitor.observe, monitor.limit
        observed = [0.0]

        def timed_observe(states, now_s, device_faults=None):  # noqa: ANN001, ANN202
            in_parts[0] = 0.0
            t0 = time.perf_counter()
            observe(states, now_s, device_faults)
            observed[0] = time.perf_counter() - t0

        def timed_limit(commands, now_s):  # noqa: ANN001, ANN202
            first_naive = not parts and monitor.ticks % 2 == 1
            if first_naive:
                t0 = time.perf_counter()
                naive.check(commands)
                series["naive"].append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            out = limit(commands, now_s)
            total = observed[0] + time.perf_counter() - t0
            series["monitor"].append(total)
            if parts:
                series["rest"].append(total - in_parts[0])
            elif not first_naive:
                t0 = time.perf_counter()
                naive.check(commands)
                series["naive"].append(time.perf_counter() - t0)
            return out

        monitor.observe, monitor.limit = timed_observe, timed_limit
        ops = _operators(runtime, loop.clock.now() + 0.1, seconds)
        loop.engage()
        deadline = loop.clock.now()
        for _ in range(int(seconds / loop.period_s)):
            now = loop.clock.now()
            for name, op in ops.items():
                for sample in op.due(now):
                    runtime.channels[name].inbox.push(OperatorInput(sample.pose, sample.gripper))
            loop.tick(now)
            deadline += loop.period_s  # absolute deadlines, as loop.run: see the note at the top
            loop.clock.sleep_until(deadline)
        events = {kind.value: n for kind, n in monitor.counts.items()}
    finally:
        runtime.close()
    return series, events


class _FixedTarget:
    """An assisted source that asks for one joint configuration every tick."""

    def __init__(self, target_rad: np.ndarray) -> None:
        self.target_rad = target_rad

    def command(self, now_s: float, state: JointState) -> JointCommand:
        return JointCommand(now_s, self.target_rad, np.zeros_like(self.target_rad))


def estop_reaction(robot: str, arm: str = "left", joint: int = 0) -> dict[str, float]:
    runtime = _runtime(robot, workspace=False)
    loop, monitor, sim = runtime.loop, runtime.monitor, runtime.sim
    spec = runtime.robot.arm_specs[arm]
    lim = spec.limits
    qadr = np.array([sim.model.joint(n).qposadr[0] for n in spec.joint_names])
    dof = int(sim.model.joint(spec.joint_names[joint]).dofadr[0])
    ik = runtime.channels[arm].ik
    v_max, a_max, j_max = (float(x[joint]) for x in (lim.velocity_max_rad_s, lim.acceleration_max_rad_s2,
                                                     lim.jerk_max_rad_s3))  # fmt: skip
    dt = loop.period_s
    try:
        loop.start()
        f = monitor.filters[arm]
        q0 = sim.data.qpos[qadr].copy()
        target = q0.copy()
        target[joint] = f.position_max_rad[joint] - 0.05  # left arm, +yaw: away from the other arm
        loop.set_source(arm, _FixedTarget(target), target_rad=q0)
        deadline = loop.clock.now()
        for _ in range(int(5.0 / dt)):  # run up to full speed
            now = loop.clock.now()
            loop.tick(now)
            q_before = float(sim.data.qpos[qadr[joint]])
            deadline += dt
            loop.clock.sleep_until(deadline)
            # The servo target steps once per tick, so qvel ripples within a tick: judge the mean.
            v_phys = (float(sim.data.qpos[qadr[joint]]) - q_before) / (sim.time_s - now)
            if abs(f.v_rad_s[joint]) >= 0.999 * v_max and abs(v_phys) >= 0.98 * v_max:
                break
        else:
            raise RuntimeError(f"{robot}: J{joint + 1} never reached its velocity limit {v_max} rad/s")
        t_e = loop.clock.now()
        v_cmd = float(f.v_rad_s[joint])
        theory = JointLimitFilter(lim, dt, position_margin_rad=monitor.config.position_margin_rad)
        theory.reset(f.q_rad, f.v_rad_s, f.a_rad_s2)
        loop.estop("bench")
        t, q, qd = [t_e], [sim.data.qpos[qadr].copy()], [float(sim.data.qvel[dof])]
        cmd_ticks = disabled_tick = None
        for k in range(1, int(WATCH_S / dt) + 1):
            now = loop.clock.now()
            loop.tick(now)
            if cmd_ticks is None and f.at_rest():
                cmd_ticks, q_cmd_rest = k, f.q_rad[joint]
            if disabled_tick is None and runtime.arms[arm].lifecycle is not ArmLifecycle.ACTIVE:
                disabled_tick = k
            deadline += dt
            while sim.time_s + 0.5 * PHYSICS_DT_S < deadline:
                sim.step_to(sim.time_s + PHYSICS_DT_S)
                t.append(sim.time_s)
                q.append(sim.data.qpos[qadr].copy())
                qd.append(float(sim.data.qvel[dof]))
        moving = np.flatnonzero(np.abs(qd) >= REST_RAD_S)
        rest = int(moving[-1]) + 1 if moving.size else 0
        if rest >= len(t):
            raise RuntimeError(f"{robot}: J{joint + 1} still moving {WATCH_S} s after the e-stop")
        tcp = np.array([ik.forward(qi).translation for qi in q[: rest + 1]])
        travel = np.array(q)[:, joint] - q[0][joint]
        theory_ticks, q_th0 = 0, theory.q_rad[joint]
        while not theory.at_rest():
            theory.stop_step()
            theory_ticks += 1
        stop_ms = (t[rest] - t_e) * 1e3
        return {
            "v_cmd": v_cmd, "v_phys": v_phys,
            "ms": stop_ms, "ticks": float(np.ceil(stop_ms / (dt * 1e3) - 1e-6)),
            "rad": float(abs(travel[rest])),
            "mm": float(np.linalg.norm(np.diff(tcp, axis=0), axis=1).sum() * 1e3),
            "overshoot_rad": float(np.max(np.abs(travel)) - abs(travel[rest])),
            "cmd_ticks": float(cmd_ticks), "cmd_ms": cmd_ticks * dt * 1e3, "cmd_rad": float(abs(q_cmd_rest - q_th0)),
            "disabled_tick": float(disabled_tick),
            "theory_ticks": float(theory_ticks), "theory_ms": theory_ticks * dt * 1e3,
            "theory_rad": float(abs(theory.q_rad[joint] - q_th0)),
            "closed_ms": (v_cmd / a_max + a_max / j_max) * 1e3 if v_cmd >= a_max**2 / j_max else float("nan"),
            "closed_rad": v_cmd**2 / (2 * a_max) + v_cmd * a_max / (2 * j_max),
            "dt_ms": dt * 1e3, "v_max": v_max, "a_max": a_max, "j_max": j_max,
        }  # fmt: skip
    finally:
        runtime.close()


def _stats(values: list[float]) -> tuple[float, float]:
    a = np.asarray(values[WARMUP:] if len(values) > 4 * WARMUP else values) * 1e6
    return float(np.median(a)), float(np.percentile(a, 99))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=60.0, help="simulated teleop seconds per run")
    parser.add_argument("--robots", nargs="+", default=list(ROBOTS), choices=ROBOTS)
    args = parser.parse_args()
    logging.getLogger("safety").setLevel(logging.ERROR)  # the e-stop's "fault latched" warning: expected
    costs, stops = {}, {}
    for robot in args.robots:
        monitor_cost(robot, 1.0, parts=False)  # warm-up: numba caches, imports
        plain, events = monitor_cost(robot, args.seconds, parts=False)
        costs[robot] = (plain, events, monitor_cost(robot, args.seconds, parts=True)[0])
        stops[robot] = estop_reaction(robot)

    result: dict[str, float] = {}
    print(f"\nSafety monitor cost per tick, bimanual teleop (squares, expert operators at 72 Hz), {args.seconds:g} s "
          f"simulated per robot, lock-step\n({platform.machine()}, {os.cpu_count()} CPUs, "
          f"Python {platform.python_version()})")
    print(f"{'robot':<8} {'stage':<50} {'median us':>10} {'p99 us':>9} {'calls':>7}")
    for robot, (plain, events, parts) in costs.items():
        rows = [("monitor observe + limit (both arms)", "monitor", plain["monitor"])]
        rows += [(f"  {k}", k.split(" ")[0], v) for k, v in parts.items() if k not in ("monitor", "rest")]
        rows += [("  rest (watchdogs, event book, commands)", "rest", parts["rest"]),
                 ("reference: naive clip monitor (pos + v step)", "naive_clip", plain["naive"])]  # fmt: skip
        for title, key, values in rows:
            p50, p99 = _stats(values)
            result[f"{key}_us_p50_{robot}"], result[f"{key}_us_p99_{robot}"] = p50, p99
            print(f"{robot:<8} {title:<50} {p50:10.1f} {p99:9.1f} {len(values):7d}")
        print(f"{'':<8} safety events in the run: {', '.join(f'{k} {n}' for k, n in events.items()) or 'none'}")
    default = "piper" if "piper" in costs else args.robots[0]
    result["monitor_us_p50"] = result[f"monitor_us_p50_{default}"]
    result["monitor_us_p99"] = result[f"monitor_us_p99_{default}"]

    print(f"\nE-stop from full J1 speed, lock-step, left arm. arm: the simulated joint until |qvel| < {REST_RAD_S} "
          "rad/s for good (2 ms samples);\nstream: the monitor's command until at rest (then disabled); exact: "
          "JointLimitFilter.stop_step from the same state; closed form: v/A + A/J, v^2/2A + vA/2J")
    print(f"{'':<15} {'speed at e-stop':>17} | {'arm':^29} | {'stream':^18} | {'exact':^18} | {'closed form':^12}")
    print(f"{'robot':<8} {'tick':>6} {'cmd':>8} {'arm':>8} | {'ticks':>5} {'ms':>5} {'rad':>6} {'TCP mm':>8} | "
          f"{'ticks':>5} {'ms':>5} {'rad':>6} | {'ticks':>5} {'ms':>5} {'rad':>6} | {'ms':>5} {'rad':>6}")
    for robot, s in stops.items():
        print(f"{robot:<8} {s['dt_ms']:4.0f}ms {s['v_cmd']:8.3f} {s['v_phys']:8.3f} | {s['ticks']:5.0f} {s['ms']:5.0f} "
              f"{s['rad']:6.3f} {s['mm']:8.1f} | {s['cmd_ticks']:5.0f} {s['cmd_ms']:5.0f} {s['cmd_rad']:6.3f} | "
              f"{s['theory_ticks']:5.0f} {s['theory_ms']:5.0f} {s['theory_rad']:6.3f} | {s['closed_ms']:5.0f} "
              f"{s['closed_rad']:6.3f}")
        for key in ("ms", "mm", "ticks", "rad", "theory_ms", "theory_ticks", "theory_rad", "cmd_ms", "cmd_ticks",
                    "closed_ms", "closed_rad", "overshoot_rad", "disabled_tick"):  # fmt: skip
            result[f"estop_{key}_{robot}"] = round(s[key], 6)
        result[f"estop_v0_rad_s_{robot}"] = round(s["v_phys"], 6)
    out = ROOT / "bench" / "results" / "safety.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"\nwrote {out.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
