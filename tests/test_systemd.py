"""Tests for ``controller/systemd.py``: sd_notify datagrams, the watchdog interval, and the
loop-health watchdog that stops petting systemd when the control loop stalls.

A real ``AF_UNIX``/``SOCK_DGRAM`` socket (in ``tmp_path``, and in the abstract namespace) plays
systemd's part; ``NOTIFY_SOCKET`` is set with monkeypatch.
"""

from __future__ import annotations

import configparser
import logging
import os
import socket
import threading
import time
from pathlib import Path

import pytest

import controller.systemd as systemd_module
from controller.config import load_service_config
from controller.systemd import (
    LoopHealthWatchdog,
    Notifier,
    NotifySocketError,
    WatchdogVerdict,
    watchdog_interval_s,
)
from drivers.errors import AdaptorError

ROOT = Path(__file__).resolve().parents[1]
UNIT = ROOT / "config" / "systemd" / "adaptor@.service"


# ------------------------------------------------------------------------------- helpers
class FakeSystemd:
    """The receiving end of ``$NOTIFY_SOCKET``: a bound datagram socket."""

    def __init__(self, address: str) -> None:
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(address)
        self.sock.settimeout(1.0)

    def receive(self) -> str:
        return self.sock.recv(4096).decode()

    def drain(self) -> list[str]:
        """Every datagram waiting now, without blocking."""
        self.sock.setblocking(False)
        out = []
        try:
            while True:
                out.append(self.sock.recv(4096).decode())
        except BlockingIOError:
            pass
        finally:
            self.sock.settimeout(1.0)
        return out

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def fake_systemd(tmp_path, monkeypatch):
    path = str(tmp_path / "notify.sock")
    if len(path) >= 108:  # sun_path limit; pytest's tmp_path is normally far shorter
        pytest.skip("tmp_path too long for an AF_UNIX socket path")
    server = FakeSystemd(path)
    monkeypatch.setenv("NOTIFY_SOCKET", path)
    yield server
    server.close()


def wait_for_pets(server: FakeSystemd, count: int, timeout_s: float) -> bool:
    """Receive until ``count`` WATCHDOG=1 datagrams arrived, or ``timeout_s`` [s] passed
    (a deadline rather than a fixed sleep: the test machine may be busy)."""
    deadline = time.monotonic() + timeout_s
    seen = 0
    while seen < count and time.monotonic() < deadline:
        seen += server.drain().count("WATCHDOG=1")
        time.sleep(0.01)
    return seen >= count


class FakeClock:
    def __init__(self) -> None:
        self.t_s = 100.0

    def __call__(self) -> float:
        return self.t_s


# ------------------------------------------------------------------------------- Notifier
class TestNotifier:
    def test_messages_arrive(self, fake_systemd):
        with Notifier.from_environment() as notifier:
            assert notifier.enabled
            assert notifier.ready()
            assert fake_systemd.receive() == "READY=1"
            assert notifier.status("teleop, 2 arms")
            assert fake_systemd.receive() == "STATUS=teleop, 2 arms"
            assert notifier.watchdog()
            assert fake_systemd.receive() == "WATCHDOG=1"
            assert notifier.extend_timeout(2.5)
            assert fake_systemd.receive() == "EXTEND_TIMEOUT_USEC=2500000"
            assert notifier.stopping()
            assert fake_systemd.receive() == "STOPPING=1"

    def test_abstract_socket(self, monkeypatch):
        name = f"adaptor-test-{os.getpid()}-{time.monotonic_ns()}"
        server = FakeSystemd("\0" + name)
        try:
            monkeypatch.setenv("NOTIFY_SOCKET", "@" + name)
            with Notifier.from_environment() as notifier:
                assert notifier.ready()
                assert server.receive() == "READY=1"
        finally:
            server.close()

    def test_status_cannot_inject_assignments(self, fake_systemd):
        with Notifier.from_environment() as notifier:
            notifier.status("fault on left arm\nREADY=1\r\nWATCHDOG=1")
            assert fake_systemd.receive() == "STATUS=fault on left arm READY=1 WATCHDOG=1"

    def test_no_op_without_notify_socket(self, monkeypatch):
        monkeypatch.delenv("NOTIFY_SOCKET", raising=False)
        notifier = Notifier.from_environment()
        assert not notifier.enabled
        assert not any([notifier.ready(), notifier.status("x"), notifier.watchdog(), notifier.stopping()])
        assert Notifier.from_environment({"NOTIFY_SOCKET": ""}).enabled is False

    def test_send_failure_returns_false_and_logs_once(self, tmp_path, caplog):
        notifier = Notifier(str(tmp_path / "nobody-listens.sock"))
        with caplog.at_level(logging.DEBUG, logger="controller.systemd"):
            assert not notifier.ready()
            assert not notifier.watchdog()
        warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
        assert len(warnings) == 1 and "nobody-listens.sock" in warnings[0].getMessage()

    def test_full_queue_never_blocks(self, fake_systemd):
        """systemd not reading: sends fail fast (False) instead of blocking the caller."""
        with Notifier.from_environment() as notifier:
            results = [notifier.watchdog() for _ in range(2000)]
        assert results[0] and not results[-1]
        assert fake_systemd.receive() == "WATCHDOG=1"

    def test_close_is_idempotent_and_silences(self, fake_systemd):
        notifier = Notifier.from_environment()
        assert notifier.ready()
        fake_systemd.receive()
        notifier.close()
        notifier.close()
        assert not notifier.watchdog()
        assert fake_systemd.drain() == []

    def test_constructor_does_no_io(self, tmp_path):
        notifier = Notifier(str(tmp_path / "absent.sock"))
        assert notifier._sock is None  # noqa: SLF001 -- the socket is made on first use

    @pytest.mark.parametrize("address", ["relative/path.sock", "@", "vsock:2:1234"])
    def test_unsupported_address(self, address):
        with pytest.raises(NotifySocketError, match="NOTIFY_SOCKET") as err:
            Notifier(address)
        assert err.value.address == address
        assert isinstance(err.value, AdaptorError) and isinstance(err.value, ValueError)


# ------------------------------------------------------------------------------- interval
class TestWatchdogInterval:
    @pytest.mark.parametrize(("env", "expected"), [
        ({}, None),
        ({"WATCHDOG_USEC": "2000000"}, 2.0),
        ({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid())}, 2.0),
        ({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid() + 1)}, None),
        ({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "abc"}, None),
        ({"WATCHDOG_USEC": "two"}, None),
        ({"WATCHDOG_USEC": "0"}, None),
        ({"WATCHDOG_USEC": "-5"}, None),
    ])
    def test_from_environment(self, env, expected):
        assert watchdog_interval_s(env) == expected

    def test_reads_os_environ(self, monkeypatch):
        monkeypatch.setenv("WATCHDOG_USEC", "500000")
        monkeypatch.delenv("WATCHDOG_PID", raising=False)
        assert watchdog_interval_s() == 0.5

    def test_explicit_pid(self):
        assert watchdog_interval_s({"WATCHDOG_USEC": "1", "WATCHDOG_PID": "77"}, pid=77) == 1e-6


# ------------------------------------------------------------------------------- LoopHealthWatchdog
class TestLoopHealthWatchdog:
    def make(self, fake_systemd) -> tuple[LoopHealthWatchdog, FakeClock]:
        clock = FakeClock()
        return LoopHealthWatchdog(Notifier.from_environment(), interval_s=2.0, clock=clock), clock

    def test_defaults_are_half_the_interval(self, fake_systemd):
        wd, _ = self.make(fake_systemd)
        assert (wd.stall_timeout_s, wd.pet_period_s) == (1.0, 1.0)

    def test_no_pet_before_the_first_beat(self, fake_systemd):
        wd, _ = self.make(fake_systemd)
        assert wd.check().verdict is WatchdogVerdict.NO_BEAT
        assert fake_systemd.drain() == []

    def test_stalled_loop_stops_pets_and_resumed_loop_restarts_them(self, fake_systemd):
        wd, clock = self.make(fake_systemd)
        verdicts, received = [], []
        for _ in range(20):  # 200 Hz loop, checked every 50 ms: pets
            for _ in range(10):
                clock.t_s += 0.005
                wd.beat()
            verdicts.append(wd.check().verdict)
            received += fake_systemd.drain()  # the kernel queues only a few datagrams
        assert verdicts == [WatchdogVerdict.PETTED] * 20
        assert received == ["WATCHDOG=1"] * 20
        # The loop hangs: checks go on, beats do not.
        last_beat_s = clock.t_s
        stalled, received = [], []
        for k in [*range(1, 20), *range(21, 41)]:  # k = 20 is the boundary: age == stall timeout
            clock.t_s = last_beat_s + 0.05 * k
            stalled.append(wd.check())
            received += fake_systemd.drain()
        assert [r.verdict for r in stalled[:19]] == [WatchdogVerdict.PETTED] * 19  # within 1 s
        assert {r.verdict for r in stalled[19:]} == {WatchdogVerdict.STALLED}
        assert stalled[-1].beat_age_s == pytest.approx(2.0)
        assert received == ["WATCHDOG=1"] * 19  # and none after the timeout
        # The loop recovers: the very next check pets again.
        wd.beat()
        assert wd.check().verdict is WatchdogVerdict.PETTED
        assert fake_systemd.drain() == ["WATCHDOG=1"]
        assert wd.pets == 40

    def test_unhealthy_beats_do_not_pet(self, fake_systemd):
        wd, clock = self.make(fake_systemd)
        wd.beat(healthy=False)
        assert wd.check().verdict is WatchdogVerdict.UNHEALTHY
        wd.beat(healthy=True)
        assert wd.check().verdict is WatchdogVerdict.PETTED
        assert fake_systemd.drain() == ["WATCHDOG=1"]

    def test_explicit_times(self, fake_systemd):
        wd, _ = self.make(fake_systemd)
        wd.beat(now_s=10.0)
        assert wd.check(now_s=10.9).verdict is WatchdogVerdict.PETTED
        report = wd.check(now_s=11.5)
        assert report.verdict is WatchdogVerdict.STALLED and report.beat_age_s == pytest.approx(1.5)

    def test_on_tick_adapter_beats(self, fake_systemd):
        wd, _ = self.make(fake_systemd)
        wd.on_tick(123456.0, {}, {})  # the loop's (maybe simulated) time is not used
        assert wd.check().verdict is WatchdogVerdict.PETTED

    def test_send_failure_is_reported(self, tmp_path):
        clock = FakeClock()
        wd = LoopHealthWatchdog(Notifier(str(tmp_path / "gone.sock")), 2.0, clock=clock)
        wd.beat()
        assert wd.check().verdict is WatchdogVerdict.SEND_FAILED
        disabled = LoopHealthWatchdog(Notifier(None), 2.0, clock=clock)
        disabled.beat()
        assert disabled.check().verdict is WatchdogVerdict.SEND_FAILED

    def test_stall_is_logged_once(self, fake_systemd, caplog):
        wd, clock = self.make(fake_systemd)
        wd.beat()
        wd.check()
        with caplog.at_level(logging.ERROR, logger="controller.systemd"):
            for _ in range(5):
                clock.t_s += 1.0
                wd.check()
        assert len(caplog.records) == 1 and "stalled" in caplog.records[0].getMessage()

    @pytest.mark.parametrize("kwargs", [dict(interval_s=0.0), dict(interval_s=1.0, stall_timeout_s=-1.0),
                                        dict(interval_s=1.0, pet_period_s=0.0)])
    def test_invalid_arguments(self, kwargs):
        with pytest.raises(ValueError, match="must be positive"):
            LoopHealthWatchdog(Notifier(None), **kwargs)

    def test_thread_follows_a_real_loop(self, fake_systemd):
        """Real time, real threads: a 200 Hz "loop" thread beats, stalls for 0.6 s, resumes."""
        wd = LoopHealthWatchdog(Notifier.from_environment(), interval_s=0.2)  # pets every 0.1 s
        running, stalled = threading.Event(), threading.Event()
        running.set()

        def loop() -> None:
            while running.is_set():
                if not stalled.is_set():
                    wd.beat()
                time.sleep(0.005)

        thread = threading.Thread(target=loop, daemon=True)
        thread.start()
        try:
            with wd:
                assert wait_for_pets(fake_systemd, 3, timeout_s=3.0)
                stalled.set()
                time.sleep(0.25)  # pets may continue for stall_timeout_s (0.1 s) + one period
                fake_systemd.drain()
                time.sleep(0.35)
                assert fake_systemd.drain() == []
                assert wd.last_report is not None and wd.last_report.verdict is WatchdogVerdict.STALLED
                stalled.clear()
                assert wait_for_pets(fake_systemd, 2, timeout_s=3.0)
            pets = wd.pets
            time.sleep(0.25)
            assert wd.pets == pets  # stop() ends the pets
        finally:
            running.clear()
            thread.join(1.0)
        wd.stop()  # idempotent


# ------------------------------------------------------------------------------- the unit file
@pytest.fixture(scope="module")
def unit() -> configparser.ConfigParser:
    parser = configparser.ConfigParser(strict=False, interpolation=None, delimiters=("=",))
    parser.optionxform = str  # keys are case-sensitive
    parser.read(UNIT)
    return parser


class TestUnitFile:
    @pytest.mark.parametrize(("key", "value"), [
        ("Type", "notify"), ("NotifyAccess", "main"), ("WatchdogSec", "2"), ("Restart", "on-failure"),
        ("RestartSec", "2"), ("KillSignal", "SIGTERM"), ("TimeoutStopSec", "10"),
        ("StandardOutput", "journal"), ("User", "adaptor"), ("SupplementaryGroups", "dialout"),
        ("ExecStart", "/opt/adaptor/.venv/bin/adaptor serve --config /etc/adaptor/%i.yaml"),
    ])
    def test_service_settings(self, unit, key, value):
        assert unit["Service"][key] == value

    def test_keeps_devices_reachable(self, unit):
        service = unit["Service"]
        for key in ("PrivateDevices", "PrivateNetwork", "DevicePolicy"):
            assert key not in service
        assert "AF_CAN" in service["RestrictAddressFamilies"].split()
        assert "AF_UNIX" in service["RestrictAddressFamilies"].split()

    def test_grants_the_loops_realtime_priority_and_no_more(self, unit):
        """The unit lets the service user have the SCHED_FIFO priority the shipped service file's
        loop asks for, and does not make the whole process real-time (zenoh's threads too)."""
        service_cfg, _ = load_service_config(ROOT / "config" / "service.yaml")
        asked = service_cfg.loop.realtime.priority
        assert asked is not None
        assert int(unit["Service"]["LimitRTPRIO"]) >= asked
        assert "CPUSchedulingPolicy" not in unit["Service"] and "CPUSchedulingPriority" not in unit["Service"]
        text = UNIT.read_text()
        assert "#LimitMEMLOCK=infinity" in text  # documented for loop.realtime.lock_memory
        assert text.startswith("#")  # the install notes come first


def test_all_names_exist():
    missing = [name for name in systemd_module.__all__ if not hasattr(systemd_module, name)]
    assert not missing and len(set(systemd_module.__all__)) == len(systemd_module.__all__)
