"""The loop's real-time scheduling when the operating system refuses it (controller/realtime.py).

Each case runs in a child process that cannot have SCHED_FIFO, as the unprivileged service user
without ``LimitRTPRIO`` cannot: its ``RLIMIT_RTPRIO`` is 0 and, when the tests run as root, the
child re-executes itself with ``CAP_SYS_NICE`` dropped from its bounding set (root's capabilities
after ``execve`` are the bounding set; without ``CAP_SETPCAP`` to drop it, as user nobody), so the
kernel answers EPERM as it would on a robot PC.
The granted cases are tests/test_service.py::test_only_the_control_loop_thread_runs_real_time and
the last one here (``process_priority``), which check what a refused grant leaves where the tests
are not allowed it.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]

# Runs `python <args>` unable to get SCHED_FIFO. prctl(PR_CAPBSET_DROP=24, CAP_SYS_NICE=23).
_DROP = textwrap.dedent("""
    import ctypes, os, resource, sys
    resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
    if os.geteuid() == 0 and ctypes.CDLL(None, use_errno=True).prctl(24, 23, 0, 0, 0) != 0:
        os.setgid(65534)  # no CAP_SETPCAP to drop it with: become nobody instead
        os.setuid(65534)
    os.execv(sys.executable, [sys.executable] + sys.argv[1:])
""")


def _unprivileged(*args: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", _DROP, *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout_s)  # fmt: skip


def test_the_child_really_cannot_have_sched_fifo():
    """The premise of the other cases: the kernel refuses the child."""
    out = _unprivileged("-c", "import os; os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))")
    assert out.returncode != 0 and "PermissionError" in out.stderr, out.stderr


def test_refused_without_required_the_loop_runs_normally_and_says_why():
    code = textwrap.dedent("""
        import json, logging, os, threading
        logging.basicConfig(level=logging.WARNING)
        from controller.config import RealtimeConfig
        from controller import realtime
        cfg = RealtimeConfig(priority=50)
        problems = realtime.check(cfg, "svc.yaml")
        assert os.sched_getscheduler(0) == os.SCHED_OTHER
        out = {}
        def loop_thread():
            out["report"] = realtime.apply(cfg).as_dict()
            out["policy"] = os.sched_getscheduler(0)
        t = threading.Thread(target=loop_thread, name="adaptor-loop-test")
        t.start(); t.join()
        with realtime.feedback_threads(cfg) as sim_priority:  # refused too: the devices start normally
            out["sim_policy"] = os.sched_getscheduler(0)
        print(json.dumps({"problems": problems, "report": out["report"], "policy": out["policy"],
                          "sim": [sim_priority, out["sim_policy"]]}))
    """)
    out = _unprivileged("-c", code)
    assert out.returncode == 0, out.stderr
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert len(got["problems"]) == 1 and "LimitRTPRIO=50" in got["problems"][0]
    assert got["policy"] == 0  # SCHED_OTHER: the thread runs on, at normal priority
    assert got["sim"] == [0, 0]
    report = got["report"]
    assert report["policy"] == "other" and report["priority"] == 0
    assert "SCHED_FIFO priority 50 refused" in report["problems"][0] and "LimitRTPRIO=50" in report["problems"][0]
    assert "'adaptor-loop-test'" in out.stderr and "the loop runs without it" in out.stderr  # the warning


def test_threads_started_for_the_feedback_run_just_below_the_loop(fifo_granted):
    """What ``feedback_threads`` relies on: a thread started in the block, and a thread that
    one starts after the block ended (a device's per-connection thread), run one below the
    loop's priority; the calling thread is put back."""
    from controller import realtime
    from controller.config import RealtimeConfig

    def sched() -> tuple[int, int]:
        return os.sched_getscheduler(0), os.sched_getparam(0).sched_priority

    seen: dict[str, tuple[int, int]] = {}
    block_over = threading.Event()

    def device() -> None:
        seen["device"] = sched()
        block_over.wait(10.0)
        t = threading.Thread(target=lambda: seen.__setitem__("connection", sched()))
        t.start()
        t.join()

    before = sched()
    with realtime.feedback_threads(RealtimeConfig(priority=50)) as granted:
        started = threading.Thread(target=device)
        started.start()
    assert sched() == before
    block_over.set()
    started.join(10.0)
    expected = (os.SCHED_FIFO, 49) if fifo_granted else before
    assert granted == (49 if fifo_granted else 0)
    assert seen == {"device": expected, "connection": expected}
    with realtime.feedback_threads(RealtimeConfig(priority=None)) as granted:
        assert granted == 0 and sched() == before



def _sim_command(base_port: int, seconds: float) -> list[str]:
    return ["-m", "controller.cli", "sim", "--robot", "piper", "--base-port", str(base_port), "--seconds", str(seconds)]


def test_adaptor_sim_runs_the_virtual_arms_just_below_the_loop(fifo_granted):
    """``adaptor sim`` (the demo's and ``devices: external``'s arms) starts its physics, its
    devices and their connection threads at the feedback priority (SCHED_FIFO 49), as the
    service does for ``devices: virtual``: the virtual arms stand for arms with processors of
    their own, which the PC's load never starves. At normal priority, cold-cache ``make demo``
    runs stopped on stale feedback while the service's receive threads sat waiting in ``recv``."""
    import can

    from sim.devices import free_base_port

    base = free_base_port(2)
    proc = subprocess.Popen([sys.executable, *_sim_command(base, 60)], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)  # fmt: skip
    lines: list[str] = []
    try:
        assert proc.stdout is not None
        while line := proc.stdout.readline():
            lines.append(line)
            if "ready" in line:
                break
        assert lines and "ready" in lines[-1], "".join(lines)
        before = _policies(proc.pid)
        bus = can.Bus(interface="canlink", channel=f"127.0.0.1:{base}")  # the driver's connection
        try:
            deadline = time.monotonic() + 10.0
            while len(after := _policies(proc.pid)) == len(before) and time.monotonic() < deadline:
                time.sleep(0.02)
        finally:
            bus.shutdown()
    finally:
        proc.terminate()
        out, _ = proc.communicate(timeout=20)
    assert proc.returncode == 0, "".join(lines) + out
    new = {tid: p for tid, p in after.items() if tid not in before}
    assert len(new) == 1, (before, after)  # the hub's thread for this connection
    if fifo_granted:
        assert "device and physics threads SCHED_FIFO 49" in "".join(lines)
        # the physics, and per arm the device's and the hub's threads: every one at 49; the
        # main thread (it only waits) and those started at import stay normal
        assert sorted(before.values()).count((os.SCHED_FIFO, 49)) >= 5, before
        assert set(before.values()) == {(os.SCHED_FIFO, 49), (os.SCHED_OTHER, 0)}, before
        assert list(new.values()) == [(os.SCHED_FIFO, 49)]
    else:
        assert set(after.values()) == {(os.SCHED_OTHER, 0)}, after


def test_adaptor_sim_refused_real_time_runs_normally_and_says_so():
    """Where the OS refuses SCHED_FIFO, ``adaptor sim`` serves its arms at normal priority and
    says what was refused."""
    from sim.devices import free_base_port

    out = _unprivileged(*_sim_command(free_base_port(2), 1))
    assert out.returncode == 0, out.stdout + out.stderr
    assert "device and physics threads at normal priority (SCHED_FIFO 49 refused)" in out.stdout, out.stdout
    assert "adaptor sim: ready" in out.stdout and "adaptor sim: stopped" in out.stdout, out.stdout


def test_required_and_refused_is_a_start_error_before_any_arm_is_touched(tmp_path):
    """``adaptor serve`` on hardware that is not there: the real-time refusal is what it reports,
    naming the file and key, so it came before the first bus was opened."""
    cfg = {"robot_config": str(REPO / "config" / "robots" / "piper.yaml"), "devices": "hardware",
           "loop": {"realtime": {"priority": 50, "required": True}},
           "storage": {"data_dir": str(tmp_path / "data")}, "assist": {"queue": "off"},
           "safety_log_dir": str(tmp_path / "safety")}  # fmt: skip
    path = tmp_path / "service.yaml"
    path.write_text(yaml.safe_dump(cfg))
    out = _unprivileged("-m", "controller.cli", "serve", "--config", str(path), "--seconds", "2")
    assert out.returncode == 2, out.stderr + out.stdout
    assert f"{path}: loop.realtime.required:" in out.stderr, out.stderr
    assert "SCHED_FIFO priority 50 refused" in out.stderr and "LimitRTPRIO=50" in out.stderr
    assert "can0" not in out.stderr  # the PIPER's bus was never opened


def test_pinning_to_a_cpu_the_process_cannot_use_is_a_config_error(tmp_path):
    cfg = {"robot_config": str(REPO / "config" / "robots" / "piper.yaml"), "devices": "hardware",
           "loop": {"realtime": {"cpus": [4096]}}, "storage": {"data_dir": str(tmp_path / "data")},
           "assist": {"queue": "off"}, "safety_log_dir": str(tmp_path / "safety")}  # fmt: skip
    path = tmp_path / "service.yaml"
    path.write_text(yaml.safe_dump(cfg))
    out = subprocess.run([sys.executable, "-m", "controller.cli", "serve", "--config", str(path), "--seconds", "2"],
                         cwd=REPO, capture_output=True, text=True, timeout=120)  # fmt: skip
    assert out.returncode == 2, out.stderr + out.stdout
    assert f"{path}: loop.realtime.cpus: CPUs this process may run on" in out.stderr and "[4096]" in out.stderr
    assert "can0" not in out.stderr


def _policies(pid: int) -> dict[int, tuple[int, int]]:
    """Each thread of process ``pid``: (scheduling policy, priority)."""
    out = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            out[int(tid)] = (os.sched_getscheduler(int(tid)), os.sched_getparam(int(tid)).sched_priority)
        except ProcessLookupError:  # ended meanwhile
            continue
    return out


def test_process_priority_puts_every_other_thread_of_the_service_below_the_loop(tmp_path, fifo_granted):
    """``process_priority: 40``: in a running ``adaptor serve`` the loop's thread is SCHED_FIFO 50,
    the threads that carry the arms' feedback SCHED_FIFO 49 (tests/test_service.py), and every
    other thread (zenoh's runtime, the task worker, the status publisher) SCHED_RR 40, so none
    of them waits behind another program's load while holding the interpreter lock the loop
    needs."""
    port = socket.socket()
    port.bind(("127.0.0.1", 0))
    cfg = {"robot_config": str(REPO / "config" / "robots" / "piper.yaml"), "devices": "virtual",
           "loop": {"realtime": {"priority": 50, "process_priority": 40}},
           "zenoh": {"listen": [f"tcp/127.0.0.1:{port.getsockname()[1]}"]},
           "storage": {"data_dir": str(tmp_path / "data")}, "assist": {"queue": "off"},
           "safety_log_dir": str(tmp_path / "safety")}  # fmt: skip
    port.close()
    path = tmp_path / "service.yaml"
    path.write_text(yaml.safe_dump(cfg))
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(tmp_path / "notify"))
    notify.settimeout(60.0)
    env = {**os.environ, "NOTIFY_SOCKET": str(tmp_path / "notify")}
    proc = subprocess.Popen([sys.executable, "-m", "controller.cli", "serve", "--config", str(path)], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)  # fmt: skip
    try:
        while "READY=1" not in notify.recv(4096).decode():
            pass
        deadline = time.monotonic() + 10.0
        while True:  # until the loop's thread has set itself (it does so as it starts ticking)
            policies = _policies(proc.pid)
            if not fifo_granted or (os.SCHED_FIFO, 50) in policies.values() or time.monotonic() > deadline:
                break
            time.sleep(0.05)
    finally:
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=60)
        notify.close()
    assert proc.returncode == 0, out
    assert len(policies) > 5, policies
    if fifo_granted:
        # the loop's thread; one below it the drivers' two receive threads and the simulation's
        # five (each virtual PIPER's rx and tx, the physics)
        assert sorted(policies.values()).count((os.SCHED_FIFO, 50)) == 1, policies
        assert sorted(policies.values()).count((os.SCHED_FIFO, 49)) == 7, policies
        others = [p for p in policies.values() if p[0] != os.SCHED_FIFO]
        assert set(others) == {(os.SCHED_RR, 40)}, policies
    else:
        assert set(policies.values()) == {(os.SCHED_OTHER, 0)}, policies
        assert "SCHED_RR priority 40 refused" in out and "SCHED_FIFO priority 50 refused" in out, out


def _voluntary_switches() -> int:
    """How often this thread has blocked in the kernel (slept, waited) so far."""
    with open("/proc/thread-self/status", encoding="ascii") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("voluntary_ctxt_switches"))


def test_a_late_real_time_loop_still_gives_its_cpu_away():
    """A tick that overran leaves the next deadline in the past. With ``late_sleep_s`` (the
    service sets it for a SCHED_FIFO loop) the clock still sleeps in the kernel each time, so a
    loop that keeps overrunning leaves its core to the rest of the PC; without it, it never
    blocks."""
    from controller.loop import MonotonicClock

    for clock, blocked in ((MonotonicClock(late_sleep_s=0.0005), True), (MonotonicClock(), False)):
        before = _voluntary_switches()
        for _ in range(20):
            clock.sleep_until(clock.now() - 0.001)
        switches = _voluntary_switches() - before
        assert (switches >= 20) if blocked else (switches < 20), (clock.late_sleep_s, switches)
