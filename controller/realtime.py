"""Real-time scheduling for the control loop's thread: SCHED_FIFO, CPU affinity, locked memory.

A control loop at normal (CFS) priority shares its CPU with whatever else the robot PC runs: the
zenoh threads, the driver receive threads, a browser, a rosbag. Under load it is preempted in the
middle of a tick, and the tick's commands go out late. ros2_control's controller manager asks for
``SCHED_FIFO`` for its update thread (``thread_priority``, default 50), optionally pins it
(``cpu_affinity``) and locks the process's memory (``lock_memory``); this module does the same for
the thread that runs :meth:`ControlLoop.run`, and for the threads that feed it the arms' state
(:func:`feedback_threads`), which ros2_control would read in its update thread itself. Python
adds one thing ros2_control does not have to think about: the loop needs the interpreter lock,
which the service's other threads (zenoh's callbacks, the task worker) take for moments at a
time. When another program loads the CPUs, such a thread can be preempted while it holds the
lock, and the real-time loop then waits behind it. ``process_priority`` puts every other thread
of the service on ``SCHED_RR`` below the loop and its feedback threads for that case (off by default: a real-time process
that computes takes its CPUs from everything else).

The operating system decides whether the service may do this. Unprivileged, Linux refuses
``SCHED_FIFO`` unless ``RLIMIT_RTPRIO`` allows the priority (systemd: ``LimitRTPRIO=``; a login:
``/etc/security/limits.d``) or the process has ``CAP_SYS_NICE``. :func:`check` tries the request
on the calling thread and puts the thread back, so ``adaptor serve`` knows before it touches an
arm; with ``required: true`` a refusal is a start error that names the key, otherwise a warning
and the service's ``status`` say the loop runs without it.
"""

from __future__ import annotations

import ctypes
import logging
import os
import resource
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

from drivers import ConfigError

from .config import RealtimeConfig

__all__ = ["RealtimeReport", "apply", "apply_process", "check", "feedback_priority", "feedback_threads"]

_log = logging.getLogger(__name__)

_MCL_CURRENT, _MCL_FUTURE = 1, 2  # <sys/mman.h> on Linux
_KEY = "loop.realtime"
_HOW = ("grant it with LimitRTPRIO={p} in the systemd unit (config/systemd/adaptor@.service), "
        "or an rtprio limit in /etc/security/limits.d for a login")  # fmt: skip


@dataclass
class RealtimeReport:
    """What the loop's thread got: reported in ``status`` (``loop.realtime``) and in the log."""

    policy: str = "other"
    """``fifo`` when the request was granted, ``other`` (the normal scheduler) otherwise."""
    priority: int = 0
    process_priority: int = 0
    """``SCHED_RR`` priority of the service's other threads (0: the normal scheduler)."""
    cpus: list[int] = field(default_factory=list)
    """The loop thread's CPUs (empty: not pinned)."""
    memory_locked: bool = False
    drivers_priority: int = 0
    """``SCHED_FIFO`` priority of the drivers' receive threads (:func:`feedback_threads`; 0: the
    normal scheduler)."""
    simulation_priority: int = 0
    """``SCHED_FIFO`` priority of the in-process simulation's threads, the virtual devices' and
    the physics' (:func:`feedback_threads`; 0: the normal scheduler, or no simulation)."""
    problems: list[str] = field(default_factory=list)
    """Each part of the request the operating system refused, with the reason and the fix."""

    def as_dict(self) -> dict[str, object]:
        return {"policy": self.policy, "priority": self.priority, "process_priority": self.process_priority,
                "cpus": list(self.cpus), "memory_locked": self.memory_locked,
                "drivers_priority": self.drivers_priority, "simulation_priority": self.simulation_priority,
                "problems": list(self.problems)}  # fmt: skip


def check(cfg: RealtimeConfig, file: str) -> list[str]:
    """Whether the request can be granted, tried on the calling thread, which is then put back
    as it was. Call it before anything touches an arm. With ``lock_memory`` the process's memory
    is locked here (there is no trying it without doing it).

    Returns:
        the refusals (empty: everything can be granted).

    Raises:
        ConfigError: ``cpus`` names a CPU this process may not run on (always), or the operating
            system refused part of the request and ``required`` is set.
    """
    allowed = os.sched_getaffinity(0)
    missing = sorted(set(cfg.cpus) - allowed)
    if missing:
        raise ConfigError(file, f"{_KEY}.cpus", f"CPUs this process may run on ({sorted(allowed)}), got {missing}")
    problems: list[str] = []
    for policy, priority in ((os.SCHED_FIFO, cfg.priority), (os.SCHED_RR, cfg.process_priority)):
        if priority is None:
            continue
        saved = os.sched_getscheduler(0), os.sched_getparam(0)
        try:
            os.sched_setscheduler(0, policy, os.sched_param(priority))
        except OSError as err:
            problems.append(_refused(policy, priority, err, cfg.priority))
        else:
            os.sched_setscheduler(0, *saved)  # lowering one's own priority is always allowed
    if cfg.lock_memory:
        err = _mlockall()
        if err:
            problems.append(f"mlockall refused ({err}): grant it with LimitMEMLOCK=infinity in the systemd unit")
    if problems and cfg.required:
        raise ConfigError(file, f"{_KEY}.required",
                          "the real-time scheduling the loop asks for; the operating system refused: "
                          + "; ".join(problems) + " (or set required: false to run without it)")  # fmt: skip
    return problems


def apply_process(cfg: RealtimeConfig) -> list[str]:
    """``SCHED_RR`` at ``process_priority`` for every thread of the process, the calling one
    included, so the threads started later (zenoh's, the drivers') inherit it. Call it before
    they start, after :func:`check`; the loop's thread then raises itself with :func:`apply`.

    Returns:
        what was refused (logged as a warning too).
    """
    if cfg.process_priority is None:
        return []
    problems: list[str] = []
    param = os.sched_param(cfg.process_priority)
    for tid in _threads():
        try:
            os.sched_setscheduler(tid, os.SCHED_RR, param)
        except ProcessLookupError:  # ended meanwhile
            continue
        except OSError as err:
            problems.append(_refused(os.SCHED_RR, cfg.process_priority, err, cfg.priority) + f" (thread {tid})")
            break
    for problem in problems:
        _log.warning("adaptor serve: %s; the service's threads run without it", problem)
    return problems


def apply(cfg: RealtimeConfig, process_problems: list[str] | None = None) -> RealtimeReport:
    """Give the calling thread (the control loop's) what ``cfg`` asks for, as far as the
    operating system allows; log what it refused. Memory locking and the other threads'
    priority are the process's (:func:`check`, :func:`apply_process`, whose refusals
    ``process_problems`` are); this reports them."""
    report = RealtimeReport()
    if cfg.process_priority is not None and not process_problems:
        report.process_priority = cfg.process_priority
    refused: list[str] = []  # this thread's; the process's were logged by apply_process
    if cfg.cpus:
        try:
            os.sched_setaffinity(0, cfg.cpus)
            report.cpus = sorted(cfg.cpus)
        except OSError as err:
            refused.append(f"CPU affinity {cfg.cpus} refused ({err.strerror})")
    if cfg.priority is not None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(cfg.priority))
            report.policy, report.priority = "fifo", cfg.priority
        except OSError as err:
            refused.append(_refused(os.SCHED_FIFO, cfg.priority, err))
    if cfg.lock_memory:
        report.memory_locked = _memory_locked()
        if not report.memory_locked:
            refused.append("memory is not locked (mlockall refused): LimitMEMLOCK=infinity in the systemd unit")
    for problem in refused:
        _log.warning("control loop thread %r: %s; the loop runs without it", threading.current_thread().name, problem)
    report.problems = [*(process_problems or []), *refused]
    if report.policy == "fifo":
        _log.info("control loop thread %r: SCHED_FIFO priority %d%s", threading.current_thread().name,
                  report.priority, f", CPUs {report.cpus}" if report.cpus else "")  # fmt: skip
    return report


@contextmanager
def feedback_threads(cfg: RealtimeConfig) -> Iterator[int]:
    """Threads started inside the block run ``SCHED_FIFO`` one below the loop's priority
    (:func:`feedback_priority`): the threads that carry the arms' feedback to the loop. The
    service connects its drivers in such a block (their receive threads), and starts the
    in-process simulation that plays the arms in one (the virtual devices, the physics).

    ros2_control reads its hardware in the real-time thread itself; here each driver decodes
    its bus in a thread of its own, and the loop judges the arm by what that thread stored. A
    real-time loop whose receive threads run at normal priority takes their CPU when the PC is
    overloaded: the feedback goes stale and the safety monitor stops the arms (two services on
    a 2-core host did, in 2 of 8 runs of tests/test_fleet.py; 0 of 11 with this). The simulation stands for arms
    that compute on their own processors and are never starved by the PC. The threads mostly
    wait on their bus; each frame's work is short. Linux threads inherit the scheduling of the
    thread that starts them (a device's per-connection threads, a driver's reconnect), so the
    calling thread is raised for the block and put back after it.

    Yields:
        the priority granted (0: none was asked for, or the operating system refused it).
    """
    if cfg.priority is None:
        yield 0
        return
    priority = feedback_priority(cfg.priority)
    saved = os.sched_getscheduler(0), os.sched_getparam(0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except OSError:  # refused: check() and apply() report it for the loop's thread
        yield 0
        return
    try:
        yield priority
    finally:
        os.sched_setscheduler(0, *saved)  # lowering one's own priority is always allowed


def feedback_priority(loop_priority: int) -> int:
    """The feedback threads' priority: one below the loop's (never below 1), so the loop's
    thread preempts them when its tick is due, and they preempt everything else."""
    return max(1, loop_priority - 1)


def _refused(policy: int, priority: int, err: OSError, grant: int | None = None) -> str:
    """The refusal, and the limit that would grant it (``grant``: the highest priority asked)."""
    name = "SCHED_FIFO" if policy == os.SCHED_FIFO else "SCHED_RR"
    return f"{name} priority {priority} refused ({err.strerror}): " + _HOW.format(p=grant or priority)


def _threads() -> list[int]:
    """The native ids of this process's threads."""
    return [int(t) for t in os.listdir("/proc/self/task")]


def _mlockall() -> str:
    """Lock the process's pages now and later (``mlockall(MCL_CURRENT | MCL_FUTURE)``), so a
    page fault never stalls a tick; the error text, or "" when granted."""
    soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    if os.geteuid() != 0 and soft != resource.RLIM_INFINITY:
        # With MCL_FUTURE every later allocation must fit the limit, or it fails: refuse up front.
        return f"RLIMIT_MEMLOCK is {soft} bytes, not unlimited"
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) != 0:
        return os.strerror(ctypes.get_errno())
    return ""


def _memory_locked() -> bool:
    """Whether the process's memory is locked (``VmLck`` in ``/proc/self/status`` is non-zero)."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("VmLck:"):
                    return int(line.split()[1]) > 0
    except OSError:
        pass
    return False
